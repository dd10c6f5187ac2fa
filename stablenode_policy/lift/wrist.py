r"""The wrist camera's grasp correction (Square): from one ``robot0_eye_in_hand`` frame taken
above the plan's closing point, how far the hand must move and turn to grasp the handle, and
the plan bent by it.

A plan from the first 84x84 ``agentview`` frame closes a median 12.6 mm from Square's handle
site (one pixel there spans 7.5 mm) and 8 degrees off its heading; a grasp holds only within a
few millimetres. The wrist camera sees the nut from a few centimetres above it. A
:class:`WristCorrector` (the package's 4-layer :class:`~stablenode_policy.encoders.ConvEncoder`
with a linear head to four numbers) reads that frame and gives
:math:`(\Delta x, \Delta y, \cos\theta, \sin\theta)`: the handle site from the hand in the
hand's frame, and the handle's direction (from the nut's centre out to the site) from the
hand's heading, on the whole circle (its training views:
``stablenode_policy.datasets.wrist_views``). The hand turns by :math:`\theta` moved by half turns
into :math:`[-\pi/2, \pi/2)` to grasp along the handle, and the grasp is taken
:data:`GRASP_OUTWARD` beyond the site, away from the ring, where the finger pads have room on
both sides; the demonstrator grasps on the site, 2.25 mm from where the pads would touch the
ring.

The plan is then bent as the synthetic demos are (:func:`~.targets.bend_weights`): its
positions move by :math:`w(t)\,\Delta p` and its heading by :math:`w(t)\,\Delta\psi`, where
:math:`\Delta p` and :math:`\Delta\psi` take the plan's closing point and heading to the
corrected grasp, and :math:`w` rises from 0 where the frame is taken to 1 half-way to the closing
step, holds through the grasp and the lift, and falls back to 0 by where the carry arrives
over the goal (where it slows, not the plan's last waypoint: a plan goes on past the goal
towards its attractor). From the grasp on, the positions also move by
:math:`(1 - w(t))\,R(\psi_t)\,h`, the hold's offset :math:`h` from the demonstrator's (the
turned hand's frame, :math:`R(\psi_t)` the hand's heading along the plan), so the nut is turned
and lowered onto the peg as the plan places it. The descent's last half is vertical again.
"""

from __future__ import annotations

import math
import os
from typing import Any

import numpy as np
import torch
from torch import nn

from ..checks import check_int, check_number
from ..encoders import ConvEncoder, images_to_tensor
from .rotations import wrap
from .targets import bend_weights, smooth_step

__all__ = [
    "GRASP_OUTWARD",
    "WRIST_CAMERA",
    "WRIST_IMAGE",
    "WristCorrector",
    "bent_plan",
    "hand_frame",
    "load_wrist",
    "save_wrist",
    "train_wrist",
    "view_errors",
    "wrapped_turn",
]

#: robosuite's camera on the Panda's hand, and the observation key of its frame (robomimic's).
WRIST_CAMERA = "robot0_eye_in_hand"
WRIST_IMAGE = f"{WRIST_CAMERA}_image"


def hand_frame(offset: np.ndarray, yaw: np.ndarray | float) -> np.ndarray:
    """World-plane offsets ``(..., 2)`` in the frame of a hand of world heading ``yaw``;
    with ``-yaw``, back from it to the world's."""
    offset = np.asarray(offset, dtype=np.float64)
    c, s = np.cos(yaw), np.sin(yaw)
    x, y = offset[..., 0], offset[..., 1]
    return np.stack([c * x + s * y, -s * x + c * y], axis=-1)


class WristCorrector(nn.Module):
    """One wrist frame to the hand's move and turn to the grasp (the module docstring).

    Args:
        image_size: Side of the square frames, pixels.
        channels, strides, input_scale: The :class:`ConvEncoder`'s.
        scale: The outputs' units: the network's outputs times these are
            :math:`(\\Delta x, \\Delta y, \\cos\\theta, \\sin\\theta)` (metres, and the
            handle's direction); three of them, :math:`(\\Delta x, \\Delta y, \\delta)` (the
            turn alone, radians: a first corrector's).

    Example:
        >>> import numpy as np
        >>> from stablenode_policy.lift.wrist import WristCorrector
        >>> WristCorrector().predict(np.zeros((2, 84, 84, 3), np.uint8)).shape
        (2, 4)
    """

    def __init__(
        self,
        image_size: int = 84,
        channels: tuple[int, ...] = (32, 32, 64, 64),
        strides: tuple[int, ...] = (2, 2, 2, 2),
        input_scale: float = 4.0,
        scale: tuple[float, ...] = (0.02, 0.02, 1.0, 1.0),
    ) -> None:
        super().__init__()
        if len(scale) not in (3, 4):
            raise ValueError(f"scale must hold 3 or 4 units, got {len(scale)}")
        self.options = {
            "image_size": image_size,
            "channels": tuple(channels),
            "strides": tuple(strides),
            "input_scale": float(input_scale),
            "scale": tuple(float(v) for v in scale),
        }
        self.encoder = ConvEncoder(len(scale), image_size, channels, strides, "linear", input_scale)
        self.register_buffer("scale", torch.tensor(self.options["scale"]))

    @property
    def image_size(self) -> int:
        return self.encoder.image_size

    @property
    def sees_direction(self) -> bool:
        """Whether it gives the handle's direction (four outputs), not its turn alone."""
        return len(self.options["scale"]) == 4

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """``(B, 3, H, W)`` frames in ``[0, 1]`` to ``(B, 4)`` (or ``(B, 3)``) in the network's
        units."""
        return self.encoder(images)

    def predict(self, frames: np.ndarray) -> np.ndarray:
        """uint8 frames ``(H, W, 3)`` or ``(B, H, W, 3)`` to float64 ``(B, 4)``: the handle
        site from the hand in its frame (metres) and the handle's direction there
        :math:`(\\cos\\theta, \\sin\\theta)` (``(B, 3)``, the turn :math:`\\delta` in
        radians, for a corrector of three outputs)."""
        with torch.no_grad():
            out = self(images_to_tensor(frames, dtype=torch.float32)) * self.scale
        return out.double().numpy()

    def read(self, frame: np.ndarray) -> tuple[np.ndarray, float, np.ndarray | None]:
        """One frame's grasp: the handle site from the hand ``(2,)`` (metres, the hand's
        frame), the hand's turn to grasp along the handle (radians, in ``[-pi/2, pi/2)``) and
        the handle's unit direction from the nut's centre ``(2,)`` (``None`` for a corrector
        of three outputs)."""
        seen = self.predict(frame)[0]
        if not self.sees_direction:
            return seen[:2], wrapped_turn(float(seen[2])), None
        direction = seen[2:] / max(float(np.linalg.norm(seen[2:])), 1e-9)
        return seen[:2], wrapped_turn(math.atan2(direction[1], direction[0])), direction


def save_wrist(path: str | os.PathLike[str], corrector: WristCorrector, **fields) -> None:
    """Writes ``corrector`` as a ``"wrist"`` checkpoint (``fields``: what made it)."""
    from ..checkpoint import save_checkpoint

    save_checkpoint(
        path,
        "wrist",
        model_config=dict(corrector.options),
        state_dict=corrector.state_dict(),
        **fields,
    )


def load_wrist(path: str | os.PathLike[str]) -> WristCorrector:
    """Restores a :func:`save_wrist` checkpoint.

    Raises:
        FileNotFoundError: no such file.
        CheckpointError: not a wrist checkpoint, or its weights do not fit its options.
    """
    from ..checkpoint import CheckpointError, load_checkpoint

    ckpt = load_checkpoint(path, kind="wrist")
    try:
        corrector = WristCorrector(**ckpt["model_config"])
        corrector.load_state_dict(ckpt["state_dict"])
    except (KeyError, TypeError, ValueError, RuntimeError) as e:
        raise CheckpointError(f"{path}: bad wrist checkpoint: {type(e).__name__}: {e}") from None
    return corrector.eval()


def bent_plan(
    waypoints: np.ndarray,
    gripper: np.ndarray,
    yaw: np.ndarray | None,
    start: int,
    shift: np.ndarray,
    turn: float = 0.0,
    held: np.ndarray | None = None,
    heading: float = 0.0,
) -> tuple[np.ndarray, np.ndarray | None]:
    """A plan bent from step ``start`` to move its grasp by ``shift`` and turn it by ``turn``
    (the module docstring).

    Args:
        waypoints: The plan's positions, ``(T, 3)``.
        gripper: Its gripper channel, ``(T,)`` (the closing step is its first positive value).
        yaw: Its heading channel, ``(T,)``, or ``None``.
        start: The step the correction is made at; earlier waypoints are kept.
        shift: The grasp's move in the table plane, metres, ``(2,)``.
        turn: The grasp's turn, radians.
        held: Where the hand holds the object from where the demonstrator's did, in the
            turned hand's frame, metres ``(2,)``, or ``None`` (the same place): the carry then
            arrives that far from the plan's arrival, turned with the hand (``yaw`` needed),
            so that the object is placed where the plan places it.
        heading: The world heading of the plan's ``yaw`` 0, radians (for ``held``).

    Returns:
        The bent positions ``(T, 3)`` and heading ``(T,)`` (``None`` without ``yaw``).
    """
    waypoints = np.asarray(waypoints, dtype=np.float64)
    gripper = np.asarray(gripper, dtype=np.float64)
    check_number("turn", turn, finite=True)
    if held is not None and yaw is None:
        raise ValueError("held needs the plan's heading (yaw)")
    closes = np.flatnonzero(gripper > 0)
    close = int(closes[0]) if len(closes) else len(waypoints) - 1
    steps = np.arange(len(waypoints), dtype=np.float64)
    middle = max((start + close) / 2.0, start + 1.0)
    rise = smooth_step((steps - start) / (middle - start))
    w = np.where(steps <= close, rise, bend_weights(waypoints, gripper, arrive="still"))
    bent = waypoints.copy()
    bent[:, :2] += w[:, None] * np.asarray(shift, dtype=np.float64)[:2]
    if yaw is None:
        return bent, None
    turned = np.asarray(yaw, dtype=np.float64) + w * turn
    if held is not None:  # after the grasp, the hold's offset turns with the hand
        after = steps > close
        offset = hand_frame(np.asarray(held, dtype=np.float64)[:2], -(heading + turned[after]))
        bent[after, :2] += (1.0 - w[after, None]) * offset
    return bent, turned


def wrapped_turn(angle: float) -> float:
    """``angle`` moved by half turns into ``[-pi/2, pi/2)`` (a levelled hand is the same
    under half a turn)."""
    return wrap(angle, math.pi)


#: Metres outward of the handle site, along the handle, where the corrected grasp closes (a
#: corrector of the handle's direction, which says where the ring is): the middle of the
#: handle's free length, so the finger pads (16 mm wide) clear the nut's ring by 9.75 mm and
#: the handle's end by as much
#: (robosuite's ``square-nut.xml``: the site 10 mm outside the ring, the handle 25.25 mm on).
GRASP_OUTWARD = 0.0075

#: How ``stablenode wrist`` trains a corrector: Adam steps, views a step, learning rate
#: (falling along a half cosine to 0).
WRIST_STEPS, WRIST_BATCH, WRIST_LR = 4000, 64, 1e-3


def train_wrist(
    frames: np.ndarray,
    labels: np.ndarray,
    steps: int = WRIST_STEPS,
    seed: int = 0,
    progress: Any = None,
) -> tuple[WristCorrector, list[float]]:
    """Fits a :class:`WristCorrector` to wrist views and their labels.

    The loss is the smooth L1 (Huber, 0.1) of the outputs in the corrector's units, on
    ``WRIST_BATCH`` views a step; the encoder sees the views minus their mean image.

    Args:
        frames: uint8 ``(N, S, S, 3)`` wrist frames.
        labels: ``(N, 4)`` the handle site from the hand (metres) and the handle's direction
            :math:`(\\cos\\theta, \\sin\\theta)` (``(N, 3)``: the turn alone, radians).
        steps: Adam steps.
        seed: Seeds the weights and the batches.
        progress: Called with ``(step, loss)`` after each step, or ``None``.

    Returns:
        The corrector (in eval mode) and the loss of each step.
    """
    frames, labels = np.asarray(frames), np.asarray(labels, dtype=np.float64)
    if frames.ndim != 4 or labels.shape not in ((len(frames), 3), (len(frames), 4)):
        raise ValueError(
            "need frames (N, S, S, 3) and labels (N, 3) or (N, 4), got "
            f"{frames.shape} and {labels.shape}"
        )
    steps = check_int("steps", steps, 1)
    torch.manual_seed(seed)
    scale = WristCorrector().options["scale"][: labels.shape[1]]
    corrector = WristCorrector(image_size=frames.shape[1], scale=scale)
    x = images_to_tensor(frames, dtype=torch.float32)
    y = torch.as_tensor(labels, dtype=torch.float32) / corrector.scale
    corrector.encoder.set_input_mean(x)
    opt = torch.optim.Adam(corrector.parameters(), WRIST_LR)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    gen = torch.Generator().manual_seed(seed)
    losses = []
    corrector.train()
    for step in range(steps):
        batch = torch.randint(len(x), (min(WRIST_BATCH, len(x)),), generator=gen)
        loss = nn.functional.smooth_l1_loss(corrector(x[batch]), y[batch], beta=0.1)
        opt.zero_grad()
        loss.backward()
        opt.step()
        schedule.step()
        losses.append(float(loss.detach()))
        if progress is not None:
            progress(step + 1, losses[-1])
    return corrector.eval(), losses


def view_errors(corrector: WristCorrector, frames: np.ndarray, labels: np.ndarray) -> dict:
    """How far ``corrector`` is from ``labels`` on ``frames``: the handle site's distance (mm)
    and the turn's (degrees), median and 95th percentile; for a corrector of the handle's
    direction, also the share of views where it points the right way (within a quarter turn:
    the nut's ring on the right side of the site, ``side_right``)."""
    seen = np.concatenate(
        [corrector.predict(frames[i : i + 256]) for i in range(0, len(frames), 256)]
    )
    labels = np.asarray(labels, dtype=np.float64)
    if seen.shape[1] != labels.shape[1]:
        raise ValueError(f"a corrector of {seen.shape[1]} outputs, labels of {labels.shape[1]}")
    mm = 1000 * np.linalg.norm(seen[:, :2] - labels[:, :2], axis=1)

    def turns(v: np.ndarray) -> np.ndarray:
        if v.shape[1] == 3:
            return v[:, 2]
        return np.arctan2(v[:, 3], v[:, 2])

    degrees = np.degrees(np.abs(wrap(turns(seen) - turns(labels), math.pi)))  # half turns
    errors = {
        "views": len(frames),
        "grasp_mm": {"median": float(np.median(mm)), "p95": float(np.percentile(mm, 95))},
        "heading_deg": {
            "median": float(np.median(degrees)),
            "p95": float(np.percentile(degrees, 95)),
        },
    }
    if seen.shape[1] == 4:
        errors["side_right"] = float(np.mean(np.sum(seen[:, 2:] * labels[:, 2:], axis=1) > 0))
    return errors
