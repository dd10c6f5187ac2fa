r"""The paper's image-to-trajectory StableNODE for the picking task (its training targets:
:mod:`.targets`).

Model (section "Image-to-trajectory generation"): a 4-layer :class:`ConvEncoder` maps the first
84x84 frame to :math:`x_0 \in \mathbb{R}^d`; a nominal MLP with a :class:`ProductLyapunov` of
five :class:`ConvexLyapunov` ICNNs evolves it (eq. 4); a 3-layer :class:`CouplingFlow` is
:math:`\psi`; the output :math:`z` is the end-effector position and velocity (:math:`d = 6`).

Attractors. The paper's five, :math:`z^*_0 = [0, 0, 0.82, 0, 0, 0]` and
:math:`z^*_i = [\pm 0.025, \pm 0.015, 0.82, 0, 0, 0]`, sit at grasp height at the centre and
near the corners of its :math:`0.06 \times 0.04` m cube rectangle. For another rectangle they
are placed at the same fractions of its half-widths (:math:`0.025/0.03` and :math:`0.015/0.02`)
around its centre, so the paper's rectangle gives the paper's attractors exactly.

A task whose plans end at one fixed place (robomimic's Can, the can set down in its quadrant
of bin 2) gives its attractors instead (``goals``): each a world position and the gripper's
state there, and the normalization's origin is then the middle of the demos' reach.

Two gripper variants:

- ``"privileged"`` (the paper's): attractors at grasp height; the model learns each demo's
  approach segment, from the first step to the grasp: the hand's lowest point once its gripper
  is commanded shut (:func:`approach_end`). Grasping is part of the transient; a privileged
  rule (the tracker's) closes the gripper near the cube and lifts.
- ``"learned"`` (image-only): a seventh output channel is the gripper command; the model learns
  whole demos (approach, grasp, lift) and its attractors sit ``lift_height`` above the
  rectangle with the gripper closed, so execution needs no simulator state.

Normalization. Outputs are in model units: position :math:`(p - o) / \sigma_p` with ``o`` the
rectangle's centre at grasp height and :math:`\sigma_p` = 0.1 m, velocity
:math:`(dp/d\tau) / \sigma_v` in those units per unit of ODE time :math:`\tau`, which runs
over :math:`[0, 1]` along each (resampled) demo. Attractors are mapped by the same formulae, so
they stay where the paper puts them. ``steps_per_time`` converts ODE time to control steps.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch

from ..checks import check_int, check_number, check_widths
from ..config import ConfigDict
from ..dynamics import StableDynamics
from ..encoders import ConvEncoder
from ..flows import CouplingFlow
from ..lyapunov import ConvexLyapunov, ProductLyapunov
from ..model import SolverConfig, StableNODE
from ..nets import MLP
from ..train import TrainConfig

__all__ = [
    "GRASP_HEIGHT",
    "GRIPPER_MODES",
    "LIFT_TRAIN",
    "LiftModelConfig",
    "OutputNormalization",
    "attractor_positions",
    "build_lift_model",
    "restore_lift_model",
]

#: World height of a resting cube's centre (table 0.8 m + half-size ~0.02 m): the paper's 0.82.
GRASP_HEIGHT = 0.82
GRIPPER_MODES = ("privileged", "learned")
# The paper's attractor offsets as fractions of its rectangle's half-widths.
_ATTRACTOR_FRACTIONS = (0.025 / 0.03, 0.015 / 0.02)


#: How ``stablenode train`` (and ``make run``) trains a Lift StableNODE by default: 1000 Adam
#: steps of learning rate 3e-3 on batches of 40 demos, eq. (10)'s initial-point weight
#: k = 15 and the same weight on the end-point term (without it, ``k_end = 0``, every plan
#: converges to one point, blind to the image).
LIFT_TRAIN = TrainConfig(steps=1000, lr=3e-3, batch_size=40, k=15.0, k_end=15.0)


#: The widest layer (hidden units, CNN channels) a Lift model config may ask for.
MAX_WIDTH = 4096


@dataclasses.dataclass(frozen=True, kw_only=True)
class LiftModelConfig(ConfigDict):
    """Everything that defines a Lift StableNODE (saved in its checkpoints).

    Attributes:
        gripper: ``"privileged"`` (6 outputs, attractors at grasp height) or ``"learned"``
            (7 outputs with the gripper channel, attractors at ``lift_height``).
        x_range, y_range: the cube rectangle (world frame, metres) the attractors are placed in.
        lift_height: height of the ``"learned"`` attractors above grasp height, metres.
        samples: points per training trajectory, :math:`N_S`.
        eps, s, alpha: eq. (4)'s :math:`\\epsilon`, :math:`s`, :math:`\\alpha`.
        nominal_hidden, icnn_hidden, flow_hidden: hidden widths of the nominal MLP, of each
            ICNN and of each coupling layer's conditioner.
        flow_layers: coupling layers in :math:`\\psi`.
        context_dims: latent coordinates beyond the outputs (``StableNODE(outputs=...)``):
            the latent state, the nominal MLP, the Lyapunov function and the flow have
            ``dim + context_dims`` coordinates, the attractors 0 in the extra ones. ``0`` is the
            paper's model, whose :math:`x_0` the bijective flow ties to the path's start: an
            image can move the path only through where it starts, and trained models there
            barely followed the cube's y.
        encoder_head, channels, strides, input_scale: the :class:`ConvEncoder`'s head,
            convolution widths, strides and input scale. Default: the paper's plain 4-layer CNN
            (stride 2, linear head) on frames minus the training frames' mean image, times 4.
            The cube moves by only ~6 pixels across the paper's rectangle in an 84x84 frame;
            on raw frames a CNN regressing the cube's position from 100 frames was still 15 mm
            off on held-out frames after 300 steps, on mean-subtracted ones 1.0 mm after 50.
            ``"keypoints"`` (spatial soft-argmax) is the alternative head.
        method, rtol, atol, step_size: the ODE solver (:class:`SolverConfig`). Default: Euler
            steps of 1/24 (the spacing of the 25 training samples), in training and planning
            alike: dopri5 grew stiff on this field during training (50 to 260 evaluations per
            solve within 100 steps, 4 s a step on this machine) while Euler costs 24.
        goals: The attractors given outright, for a task whose plans end at fixed places:
            ``(x, y, z, gripper)`` rows, world frame, the gripper channel there (-1 open,
            +1 closed; a ``"learned"`` gripper only). Empty (the default): the paper's five,
            placed in the cube rectangle.
        level: Hold the hand straight down at its reset heading, as the tasks' demonstrators
            do (:func:`~.rotations.levelled`), instead of the reset pose's orientation.
        yaw: An output channel for the hand's heading (radians about the world's vertical,
            from the reset heading) after the gripper's, for a task that turns the hand
            (Square); a goal then also gives it, ``(x, y, z, gripper, yaw)``.
        yaw_scale: Model units per radian of the heading channel (``yaw``). The average
            Hausdorff distance weighs all channels alike, and a model unit of position is
            ``pos_scale`` metres: at 1.0 a radian of heading weighs as much as 10 cm of the
            hand's path, so a demonstrator that turns the hand far makes the heading crowd
            the grasp's position out of the match.
        pos_scale: :math:`\\sigma_p`, metres per model unit.
        velocity_rms: RMS of the demos' velocity channels in model units (sets
            :math:`\\sigma_v`). The average Hausdorff distance weighs all channels alike; a
            small value lets position, which decides the grasp, dominate the match, so that a
            generated path that pauses at the hover point (zero velocity, like the demos'
            pause there) is not nearly as good as one that descends to the cube.

    Example:
        >>> from stablenode_policy import LiftModelConfig
        >>> config = LiftModelConfig(gripper="learned", context_dims=4)
        >>> config.dim, config.latent_dim  # 6 outputs and the gripper's; 4 context coordinates
        (7, 11)
        >>> LiftModelConfig.from_dict(config.to_dict()) == config  # as a checkpoint stores it
        True
    """

    gripper: str = "privileged"
    x_range: tuple[float, float] = (-0.03, 0.03)
    y_range: tuple[float, float] = (-0.02, 0.02)
    lift_height: float = 0.1
    samples: int = 25
    eps: float = 1e-4
    s: float = 10.0
    alpha: float = 1.0
    nominal_hidden: tuple[int, ...] = (128, 128)
    icnn_hidden: tuple[int, ...] = (32, 32)
    flow_hidden: tuple[int, ...] = (64, 64)
    flow_layers: int = 3
    context_dims: int = 0
    encoder_head: str = "linear"
    channels: tuple[int, ...] = (32, 32, 64, 64)
    strides: tuple[int, ...] = (2, 2, 2, 2)
    input_scale: float = 4.0
    method: str = "euler"
    rtol: float = 1e-3
    atol: float = 1e-4
    step_size: float | None = 1.0 / 24
    goals: tuple[tuple[float, float, float, float], ...] = ()
    level: bool = False
    yaw: bool = False
    yaw_scale: float = 1.0
    pos_scale: float = 0.1
    velocity_rms: float = 0.25

    def __post_init__(self) -> None:
        if self.gripper not in GRIPPER_MODES:
            raise ValueError(f"gripper must be one of {GRIPPER_MODES}, got {self.gripper!r}")
        for name in ("x_range", "y_range"):
            lo, hi = (float(v) for v in getattr(self, name))
            if not (np.isfinite(lo) and np.isfinite(hi) and lo < hi):
                raise ValueError(f"{name} must be a finite (low, high) with low < high")
            object.__setattr__(self, name, (lo, hi))
        # Bounded, so that a damaged checkpoint cannot make the model take all memory.
        for name in ("nominal_hidden", "icnn_hidden", "flow_hidden", "channels", "strides"):
            high = 8 if name == "strides" else MAX_WIDTH
            object.__setattr__(self, name, check_widths(name, getattr(self, name), high=high))
        object.__setattr__(self, "yaw", bool(self.yaw))
        if self.yaw and self.gripper != "learned":
            raise ValueError("yaw needs gripper='learned': the heading follows the plan")
        goals = tuple(tuple(float(v) for v in row) for row in self.goals)
        width, names = (5, "(x, y, z, gripper, yaw)") if self.yaw else (4, "(x, y, z, gripper)")
        for row in goals:
            if len(row) != width or not np.isfinite(row).all() or abs(row[3]) > 1:
                raise ValueError(f"a goal is {names} with |gripper| <= 1, got {row}")
        if len(goals) > 64:
            raise ValueError(f"at most 64 goals, got {len(goals)}")
        if goals and self.gripper != "learned":
            raise ValueError("goals need gripper='learned': a goal sets the gripper's state")
        object.__setattr__(self, "goals", goals)
        object.__setattr__(self, "level", bool(self.level))
        object.__setattr__(self, "samples", check_int("samples", self.samples, 2, 10_000))
        object.__setattr__(self, "flow_layers", check_int("flow_layers", self.flow_layers, 1, 64))
        context = check_int("context_dims", self.context_dims, 0, 64)
        object.__setattr__(self, "context_dims", context)
        positive = ("eps", "s", "alpha", "lift_height", "pos_scale", "velocity_rms", "input_scale")
        positive += ("yaw_scale",)
        for name in positive:
            check_number(name, getattr(self, name), 0, strict=True, finite=True)
        # Fail here, not at the first solve.
        SolverConfig(method=self.method, rtol=self.rtol, atol=self.atol, step_size=self.step_size)

    @property
    def dim(self) -> int:
        """Output dimension: 6, 7 with the learned gripper channel, 8 with the heading."""
        return (7 if self.gripper == "learned" else 6) + self.yaw

    @property
    def latent_dim(self) -> int:
        """Latent dimension: the outputs and the context coordinates."""
        return self.dim + self.context_dims


@dataclasses.dataclass(frozen=True)
class OutputNormalization:
    """World frame to model units and back (see the module docstring).

    Attributes:
        offset: world position of the model's origin, shape ``(3,)``.
        pos_scale: :math:`\\sigma_p`, metres per unit.
        vel_scale: :math:`\\sigma_v`, position units per unit of ODE time, per unit.
        steps_per_time: control steps per unit of ODE time.
    """

    offset: tuple[float, float, float]
    pos_scale: float
    vel_scale: float
    steps_per_time: float

    def __post_init__(self) -> None:
        offset = tuple(self.offset)
        if len(offset) != 3 or not np.isfinite(np.asarray(offset, dtype=float)).all():
            raise ValueError(f"offset must be three finite numbers, got {self.offset!r}")
        for name in ("pos_scale", "vel_scale", "steps_per_time"):
            check_number(name, getattr(self, name), 0, strict=True, finite=True)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> OutputNormalization:
        return cls(
            offset=tuple(float(v) for v in data["offset"]),
            pos_scale=float(data["pos_scale"]),
            vel_scale=float(data["vel_scale"]),
            steps_per_time=float(data["steps_per_time"]),
        )

    def positions(self, z: np.ndarray) -> np.ndarray:
        """World positions (metres) from model outputs ``(..., d)``: shape ``(..., 3)``."""
        return np.asarray(z)[..., :3] * self.pos_scale + np.asarray(self.offset)

    def encode(self, pos: np.ndarray, vel: np.ndarray) -> np.ndarray:
        """Model units from world positions and ODE-time velocities (both ``(..., 3)``)."""
        p = (np.asarray(pos) - np.asarray(self.offset)) / self.pos_scale
        return np.concatenate([p, np.asarray(vel) / self.pos_scale / self.vel_scale], axis=-1)


def attractor_positions(config: LiftModelConfig) -> np.ndarray:
    """World positions of the attractors, shape ``(n, 3)``: the ``goals``, else the paper's
    five, centre first, then corners."""
    if config.goals:
        return np.array([row[:3] for row in config.goals])
    (x0, x1), (y0, y1) = config.x_range, config.y_range
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    ax = _ATTRACTOR_FRACTIONS[0] * (x1 - x0) / 2
    ay = _ATTRACTOR_FRACTIONS[1] * (y1 - y0) / 2
    height = GRASP_HEIGHT + (config.lift_height if config.gripper == "learned" else 0.0)
    corners = [(cx + sx * ax, cy + sy * ay) for sx in (1, -1) for sy in (1, -1)]
    return np.array([(cx, cy, height), *((x, y, height) for x, y in corners)])


def _attractors_model_units(config: LiftModelConfig, norm: OutputNormalization) -> np.ndarray:
    pos = attractor_positions(config)
    z = norm.encode(pos, np.zeros_like(pos))
    if config.gripper == "learned":
        closed = np.ones((len(z), 1))  # the paper's attractors: lifted, the gripper closed
        grip = np.array([row[3:] for row in config.goals]) if config.goals else closed
        if config.yaw:  # a goal's heading, in the channel's units
            grip = grip * [1.0, config.yaw_scale]
        z = np.concatenate([z, grip], axis=1)
    return z


def build_lift_model(config: LiftModelConfig, norm: OutputNormalization) -> StableNODE:
    """A fresh (untrained) Lift StableNODE; ``load_state_dict`` restores trained weights.

    Training sets the encoder's input mean image (``model.encoder.set_input_mean``)."""
    d = config.latent_dim
    z_star = _attractors_model_units(config, norm)
    z_star = np.pad(z_star, ((0, 0), (0, config.context_dims)))  # context 0 at the attractors
    z_star = torch.as_tensor(z_star, dtype=torch.float32)
    factors = [ConvexLyapunov(d, torch.zeros(d), config.icnn_hidden) for _ in range(len(z_star))]
    dynamics = StableDynamics(
        MLP(d, d, config.nominal_hidden),
        ProductLyapunov(factors),
        alpha=config.alpha,
        eps=config.eps,
        s=config.s,
    )
    return StableNODE(
        dynamics,
        encoder=ConvEncoder(
            d,
            channels=config.channels,
            strides=config.strides,
            head=config.encoder_head,
            input_scale=config.input_scale,
        ),
        flow=CouplingFlow(d, n_layers=config.flow_layers, hidden=config.flow_hidden),
        attractors=z_star,
        outputs=config.dim,
        method=config.method,
        rtol=config.rtol,
        atol=config.atol,
        step_size=config.step_size,
    )


def restore_lift_model(
    ckpt: Mapping[str, Any], *, encoder: bool = True
) -> tuple[StableNODE, LiftModelConfig, OutputNormalization]:
    """The trained model a ``lift`` checkpoint holds, with its configuration and normalization.

    ``encoder=False`` loads every weight but the image encoder's, which plays no part in the
    certificate (a checkpoint from an older encoder layout still verifies).

    Raises:
        KeyError, TypeError, ValueError: a bad ``model_config`` or ``normalization``.
        RuntimeError: the weights do not fit the model.
    """
    config = LiftModelConfig.from_dict(ckpt["model_config"])
    norm = OutputNormalization.from_dict(ckpt["normalization"])
    model = build_lift_model(config, norm)
    missing, unexpected = model.load_state_dict(ckpt["state_dict"], strict=encoder)
    bad = [k for k in (*missing, *unexpected) if not k.startswith("encoder.")]
    if bad:
        raise RuntimeError(f"missing or unexpected weights {bad}")
    return model, config, norm
