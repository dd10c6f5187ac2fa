"""``StableNODEPolicy``: a trained Lift StableNODE as a drop-in Gymnasium policy.

.. code-block:: python

    policy = StableNODEPolicy.load("checkpoints/lift120.pt")
    obs, info = env.reset(seed=0)          # env = gymnasium.make("StableNODE/Lift-v0")
    policy.reset()
    while True:
        obs, reward, terminated, truncated, info = env.step(policy(obs))
        if terminated or truncated:
            break

On the first call after :meth:`reset` the policy plans a whole end-effector path from
``obs["agentview_image"]`` (the paper's one image of the initial scene); every call then returns
the :class:`~.tracker.WaypointTracker`'s OSC_POSE action along that plan. With
``replan_every=N`` it plans again from the observation's live frame every ``N`` steps while
the closing point is ahead (a pushed cube is followed; :meth:`StableNODEPolicy.__call__`). With a
:class:`~.wrist.WristCorrector` (``wrist=``) it reads the wrist camera's frame once, above the
plan's closing point, and bends the plan to the grasp it sees (:mod:`.wrist`). Planned
waypoints are the model's outputs at control-step times, ``tau_k = k / steps_per_time`` in ODE
time, for ``plan_steps`` steps; afterwards the tracker holds the last one. A ``"privileged"``
model (the paper's) closes the gripper near the cube from ``obs["cube_pos"]`` and lifts; a
``"learned"`` model closes it where its own gripper channel turns positive, once the hand is
there, and follows the rest of its plan (the tracker's ``"learned"`` mode), reading no
simulator state but the end-effector pose.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch

from ..checkpoint import load_checkpoint
from ..checks import check_int, check_number
from ..encoders import images_to_tensor
from ..model import StableNODE
from .model import LiftModelConfig, OutputNormalization, restore_lift_model
from .rotations import levelled, yaw_of
from .tracker import WaypointTracker
from .wrist import GRASP_OUTWARD, WRIST_IMAGE, bent_plan, hand_frame, load_wrist, wrapped_turn

__all__ = [
    "PLAN_HORIZON",
    "REPLAN_DISTANCE",
    "WRIST_ALIGN",
    "WRIST_HEIGHT",
    "StableNODEPolicy",
    "closing_points",
]

#: Default plan length in units of the demos' mean duration.
PLAN_HORIZON = 2.0
#: Metres a re-plan's goal must move for it to replace the plan being followed (half the
#: smallest push ``evaluate --push`` makes in the README's runs; grasps tolerate ~15 mm).
REPLAN_DISTANCE = 0.01
#: The wrist frame is read once the hand is at most this many metres above the plan's closing
#: point (the correction's training views: 3 to 10 cm above the handle) ...
WRIST_HEIGHT = 0.08
#: ... and at most this far from it in the table plane.
WRIST_ALIGN = 0.015


def closing_points(plans: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each plan's closing point and its index: the first waypoint whose gripper channel
    (``plans[..., 6]``) is positive, else the last waypoint.

    Args:
        plans: ``(B, T, 7)`` full plans (``StableNODEPolicy.plan(..., full=True)``).

    Returns:
        ``(B, 3)`` positions and ``(B,)`` indices.
    """
    plans = np.asarray(plans)
    if plans.ndim != 3 or plans.shape[-1] < 7:
        raise ValueError(f"plans must be (B, T, >=7) with a gripper channel, got {plans.shape}")
    closes = plans[..., 6] > 0
    index = np.where(closes.any(axis=1), closes.argmax(axis=1), plans.shape[1] - 1)
    return plans[np.arange(len(plans)), index, :3], index


class StableNODEPolicy:
    """Plans from the first frame with a Lift StableNODE, then tracks the plan.

    Args:
        model: A Lift StableNODE (:func:`~stablenode_policy.lift.model.build_lift_model`).
        config: Its configuration.
        norm: Its output normalization.
        plan_steps: Waypoints per plan; default ``PLAN_HORIZON`` times the demos' mean length.
        tracker_config: Gains of the tracker
            (:class:`~.tracker.TrackerConfig`); default its defaults.
        gripper: ``"privileged"`` runs a ``"learned"`` model with the privileged grasp rule;
            default: the model's own mode.
        compile: Plan through a compiled Euler step
            (:meth:`~stablenode_policy.model.StableNODE.compile_planning`): the first plan per
            batch size takes seconds to compile, later ones run several times faster; plans
            agree with eager ones to float round-off.
        replan_every: ``None``: plan once, from the first frame (the paper's open loop).
            ``N``: plan again from ``obs["agentview_image"]`` after every ``N``-th step while
            the gripper is open and the plan's closing step is ahead; the env must render
            live frames at that rate (``LiftConfig(later_frames="live", frame_every=N)``),
            and the model should be trained for it (``stablenode train --replan-every N``).
        replan_distance: A new plan replaces the one being followed only if its goal (its
            closing point, or its last waypoint for a privileged model) lies more than this
            many metres from the current plan's: a moved cube is followed, while an unmoved
            scene keeps the plan and its clock (each plan starts from rest, as the demos do,
            so replacing it every few steps would keep the hand slow).
        wrist: A :class:`~.wrist.WristCorrector` (or its checkpoint's path) for a learned
            gripper's plans: on the first call whose observation holds a fresh wrist frame
            (``robot0_eye_in_hand_image``) with the hand within ``WRIST_HEIGHT`` above the
            plan's closing point and ``WRIST_ALIGN`` of it in the plane, the plan is bent to
            the grasp the frame shows (:func:`~.wrist.bent_plan`): ``GRASP_OUTWARD`` outward
            of the handle site along the handle (on the site for a corrector of the turn
            alone), the carry then arriving as far from the plan's arrival
            (turned with the hand) so the nut is placed as the plan places it. ``None``:
            never.
        wrist_every: The env renders the wrist frame every ``wrist_every`` steps
            (``TaskConfig(wrist_every=...)``): calls ``0, N, 2N, ...`` after :meth:`reset`
            see fresh frames.

    Example:
        A trained policy comes from :meth:`load`; an untrained model shows the shapes:

        >>> import numpy as np
        >>> from stablenode_policy import LiftModelConfig, StableNODEPolicy
        >>> from stablenode_policy.lift.model import OutputNormalization, build_lift_model
        >>> config, norm = LiftModelConfig(), OutputNormalization((0, 0, 0.82), 0.1, 1.0, 50.0)
        >>> policy = StableNODEPolicy(build_lift_model(config, norm), config, norm)
        >>> policy.plan(np.zeros((84, 84, 3), np.uint8)).shape  # (frames, waypoints, xyz)
        (1, 101, 3)
    """

    def __init__(
        self,
        model: StableNODE,
        config: LiftModelConfig,
        norm: OutputNormalization,
        plan_steps: int | None = None,
        tracker_config: Any = None,
        gripper: str | None = None,
        compile: bool = False,
        replan_every: int | None = None,
        replan_distance: float = REPLAN_DISTANCE,
        wrist: Any = None,
        wrist_every: int = 1,
    ) -> None:
        self.model = model.eval()
        if replan_every is not None:
            replan_every = check_int("replan_every", replan_every, 1)
        self.replan_every = replan_every
        self.replan_distance = check_number("replan_distance", replan_distance, 0, finite=True)
        if compile:
            self.model.compile_planning()
        self.config, self.norm = config, norm
        if plan_steps is None:
            plan_steps = math.ceil(PLAN_HORIZON * norm.steps_per_time)
        self.plan_steps = check_int("plan_steps", plan_steps, 1)
        if gripper == "learned" and config.gripper != "learned":
            raise ValueError("gripper='learned' needs a model trained with --gripper learned")
        self.tracker = WaypointTracker(gripper or config.gripper, tracker_config)
        if isinstance(wrist, (str, os.PathLike)):
            wrist = load_wrist(wrist)
        if wrist is not None and (self.tracker.mode != "learned" or replan_every is not None):
            raise ValueError("wrist needs a learned gripper's plans and no replan_every")
        self.wrist = wrist
        self.wrist_every = check_int("wrist_every", wrist_every, 1)
        #: The last correction: ``{"step", "shift" (2,), "turn", "seen" (3,)}``, or ``None``.
        self.wrist_correction: dict[str, Any] | None = None
        self.image_size = model.encoder.image_size
        self._planned = False
        self._calls = 0
        self.replans = 0
        self.plans = 0
        self.last_plan: np.ndarray | None = None

    @classmethod
    def load(
        cls,
        path: str | os.PathLike[str],
        plan_steps: int | None = None,
        tracker_config: Any = None,
        gripper: str | None = None,
        compile: bool = False,
        replan_every: int | None = None,
        replan_distance: float = REPLAN_DISTANCE,
        wrist: Any = None,
        wrist_every: int = 1,
    ) -> StableNODEPolicy:
        """Restores a policy from a ``stablenode train`` checkpoint.

        Raises:
            FileNotFoundError: no such file.
            CheckpointError: not a Lift checkpoint, truncated, missing keys or NaN weights.
        """
        from ..checkpoint import CheckpointError

        ckpt = load_checkpoint(path, kind="lift", require=("normalization",))
        what = "bad model_config or normalization"
        try:
            try:
                model, config, norm = restore_lift_model(ckpt)
            except RuntimeError:  # the weights (the rest is read before they are loaded)
                what = "weights do not fit the model"
                raise
            what = "weights do not fit the model"
            policy = cls(
                model,
                config,
                norm,
                plan_steps,
                tracker_config,
                gripper,
                compile,
                replan_every,
                replan_distance,
                wrist,
                wrist_every,
            )
            what = "its plan of a grey frame is not finite"
            policy.plan(np.full((policy.image_size, policy.image_size, 3), 128, np.uint8))
        except (KeyError, TypeError, ValueError, RuntimeError, ArithmeticError) as e:
            detail = "; ".join(line.strip() for line in str(e).splitlines() if line.strip())
            raise CheckpointError(f"{path}: {what}: {type(e).__name__}: {detail}") from None
        return policy

    @property
    def times(self) -> torch.Tensor:
        """ODE times of the waypoints, shape ``(plan_steps + 1,)``."""
        return torch.arange(self.plan_steps + 1, dtype=torch.float32) / self.norm.steps_per_time

    def _check_images(self, images: Any) -> np.ndarray:
        images = np.asarray(images)
        size = self.image_size
        if images.ndim == 3:
            images = images[None]
        if images.ndim != 4 or images.shape[1:] != (size, size, 3) or images.dtype != np.uint8:
            raise ValueError(
                f"images must be uint8 with shape ({size}, {size}, 3) or (B, {size}, {size}, 3), "
                f"got {images.dtype} {images.shape}"
            )
        return images

    def plan(self, images: Any, full: bool = False) -> np.ndarray:
        """Plans for a batch of first frames.

        Args:
            images: uint8 frames, ``(H, W, 3)`` or ``(B, H, W, 3)``, upright.
            full: Return every output channel instead of positions only.

        Returns:
            float64 ``(B, plan_steps + 1, 3)`` world-frame positions in metres; with ``full``,
            ``(B, plan_steps + 1, d)``: positions, velocities in metres per control step,
            (``"learned"``) the gripper channel and (``config.yaw``) the heading, radians.

        Raises:
            ValueError: a frame of the wrong shape or dtype.
            FloatingPointError: the model's output is not finite (never a NaN plan).
        """
        y = images_to_tensor(self._check_images(images), dtype=torch.float32)
        with torch.no_grad():
            z = self.model(y, self.times).double().numpy()
        if not np.isfinite(z).all():
            bad = int((~np.isfinite(z)).any(axis=(1, 2)).sum())
            raise FloatingPointError(
                f"the plan of {bad} of {len(z)} frame(s) holds NaN or inf: the latent state left "
                "the float range (a damaged checkpoint or a frame far from the training frames)"
            )
        pos = self.norm.positions(z)
        if not full:
            return pos
        vel = z[..., 3:6] * self.norm.vel_scale * self.norm.pos_scale / self.norm.steps_per_time
        rest = z[..., 6:].copy()
        if self.config.yaw:  # the heading in radians
            rest[..., 1] /= self.config.yaw_scale
        return np.concatenate([pos, vel, rest], axis=-1)

    def reset(self) -> None:
        """Forgets the plan; the next call plans from its observation's image."""
        self._planned = False
        self._calls = 0
        self.replans = 0
        self.plans = 0
        self.last_plan = None
        self.wrist_correction = None

    def __call__(self, obs: Mapping[str, Any]) -> np.ndarray:
        """The OSC_POSE action for this step, float32 ``(7,)``.

        Args:
            obs: A ``StableNODE/Lift-v0`` observation: ``agentview_image`` (read on the first
                call after :meth:`reset`, and with ``replan_every`` on every re-planning call),
                ``robot0_eef_pos``, ``robot0_eef_quat`` and, for a ``"privileged"`` model,
                ``cube_pos``.

        A re-plan (call ``N``, ``2N``, ... after :meth:`reset`, while the tracker has not begun
        to close and, for a learned gripper, the plan's closing step is still ahead) encodes
        the live frame to a new latent start, as the first plan encodes the first frame. If
        the new plan's goal is more than ``replan_distance`` from the current one's, the
        tracker starts over on it from this step, keeping the orientation it holds
        (``replans`` counts these; ``plans`` counts every plan made). A hand that has
        reached its plan's closing step and waits for the closing point keeps that plan, so
        the stall rule's count runs on.
        """
        if not isinstance(obs, Mapping):
            raise TypeError(f"obs must be a dict of arrays, got {type(obs).__name__}")
        tracker = self.tracker
        replan = (
            self._planned
            and self.replan_every is not None
            and self._calls % self.replan_every == 0
            and tracker.phase == "track"
            and (tracker.closing_index is None or tracker.step_count < tracker.closing_index)
        )
        if not self._planned or replan:
            if "agentview_image" not in obs:
                raise ValueError(
                    f"obs must contain 'agentview_image' to plan, got keys {sorted(obs)}"
                )
            plan = self.plan(obs["agentview_image"], full=True)[0]
            self.plans += 1
            moved = not replan or (
                np.linalg.norm(self._goal(plan) - self._goal(self.last_plan)) > self.replan_distance
            )
            if moved:
                gripper = None
                if tracker.mode == "learned":
                    gripper = np.where(plan[:, 6] > 0, 1.0, -1.0)
                held = tracker.orientation if replan else None
                if held is None and self.config.level:
                    held = levelled(np.asarray(obs["robot0_eef_quat"], dtype=np.float64))
                yaw = plan[:, 7] if self.config.yaw else None
                tracker.reset(plan[:, :3], gripper, held, yaw)
                self.last_plan, self._planned = plan, True
                self.replans += replan
        if self.wants_wrist(obs):
            self._correct(obs)
        self._calls += 1
        return tracker(obs)

    def wants_wrist(self, obs: Mapping[str, Any]) -> bool:
        """Whether this call reads the wrist frame (``wrist``): once per episode, on a call
        with a fresh frame (``wrist_every``) once the plan is made, the gripper open and the
        hand within ``WRIST_HEIGHT`` above the plan's closing point and ``WRIST_ALIGN`` of it
        in the plane. A caller that renders the frame itself renders it only then."""
        tracker = self.tracker
        if (
            self.wrist is None
            or self.wrist_correction is not None
            or not self._planned
            or self._calls % self.wrist_every
            or tracker.phase != "track"
            or tracker.closing_index is None
        ):
            return False
        point = tracker.waypoints[tracker.closing_index]
        eef = np.asarray(obs["robot0_eef_pos"], dtype=np.float64)
        return (
            eef[2] - point[2] <= WRIST_HEIGHT and np.linalg.norm((eef - point)[:2]) <= WRIST_ALIGN
        )

    def _correct(self, obs: Mapping[str, Any]) -> None:
        """Bends the plan to the grasp the wrist frame shows (``wrist``)."""
        tracker = self.tracker
        k = tracker.closing_index
        point = tracker.waypoints[k]
        eef = np.asarray(obs["robot0_eef_pos"], dtype=np.float64)
        if WRIST_IMAGE not in obs:
            raise ValueError(f"obs must contain {WRIST_IMAGE!r} for the wrist correction")
        site, delta, direction = self.wrist.read(obs[WRIST_IMAGE])
        psi = yaw_of(np.asarray(obs["robot0_eef_quat"], dtype=np.float64))
        local, held = site, None
        if direction is not None:  # grasp outward of the site, away from the ring
            local = site + GRASP_OUTWARD * direction
            held = GRASP_OUTWARD * hand_frame(direction, delta)  # in the turned hand's frame
        grasp = eef[:2] + hand_frame(local, -psi)
        yaw = tracker.yaw
        turn, heading = 0.0, yaw_of(tracker.orientation)
        if yaw is not None:  # the plan's world heading there, to the handle's
            turn = wrapped_turn(psi + delta - (heading + yaw[k]))
        shift = grasp - point[:2]
        waypoints, yaw = bent_plan(
            tracker.waypoints,
            tracker.gripper,
            yaw,
            tracker.step_count,
            shift,
            turn,
            held=None if yaw is None else held,
            heading=heading,
        )
        tracker.set_plan(waypoints, tracker.gripper, yaw)
        self.wrist_correction = {
            "step": tracker.step_count,
            "shift": shift,
            "turn": turn,
            "direction": direction,
        }

    def _goal(self, plan: np.ndarray) -> np.ndarray:
        """A full plan's closing point (:func:`closing_points`) for a learned gripper, else
        its last waypoint."""
        if self.tracker.mode == "learned":
            return closing_points(plan[None])[0][0]
        return plan[-1, :3]
