r"""The models ``stablenode verify`` checks: a checkpoint restored into a :class:`Subject` (the
model, the latent box its starts are drawn from, its output workspace grid, its attractors in
output space).

- ``lift`` checkpoints (``stablenode train``): output :math:`z` = end-effector position and
  velocity (and gripper) in model units. Training latent range: the checkpoint's
  ``latent_range``; older checkpoints lack it, and the range of :math:`\psi^{-1}` over the
  output box (workspace positions, velocities in ``[-1, 1]`` model units, one RMS of the
  training velocities, gripper in ``[-1, 1]``) is used instead. Workspace: the box spanning the
  cube rectangle at the attractors' height and the demos' start region around the Panda's home
  end-effector position :data:`LIFT_HOME` (demos start within 3 cm of it), padded by 3 cm; the
  grid has zero velocity (and an open gripper).
- ``lasa`` checkpoints (``stablenode demo`` and ``stablenode lasa``): output = normalized
  position, latent = output for the paper's identity maps, :math:`\psi^{-1}` of it for the
  default recipe's flow; the workspace grid covers :math:`[-1.2, 1.2]^2` in normalized units,
  the default training range (when the checkpoint has none) :math:`[-1, 1]^2`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from stablenode_policy.model import StableNODE

__all__ = ["LIFT_HOME", "Subject", "load_subject", "output_attractors"]

#: World position (m) of the Panda's end effector at reset in Lift; demos start around it.
LIFT_HOME = (-0.11, 0.0, 1.01)
_LIFT_START_RADIUS = 0.03
_LIFT_PAD = 0.03
_LIFT_VEL_RANGE = 1.0
_LASA_WORKSPACE = 1.2


@dataclasses.dataclass
class Subject:
    """A model to verify and how to read its spaces.

    Attributes:
        kind: ``"lift"`` or ``"lasa"`` (or any label for a model built in code).
        model: the StableNODE.
        latent_low, latent_high: per-dimension range of latent states seen in training ``(d,)``.
        latent_source: where that range came from.
        grid_z: output-space workspace grid ``(M, d)``.
        to_plot: output ``(..., d)`` to plotted coordinates ``(..., P)``.
        panels: ``(i, j, x label, y label)`` per figure column: the plotted coordinates drawn.
        attractors: attractors in plotted coordinates ``(K, P)``.
        tail: ODE time each drawn path continues after it entered the sublevel set of
            :math:`E` (figure only).
    """

    kind: str
    model: StableNODE
    latent_low: np.ndarray
    latent_high: np.ndarray
    latent_source: str
    grid_z: np.ndarray
    to_plot: Callable[[np.ndarray], np.ndarray]
    panels: list[tuple[int, int, str, str]]
    attractors: np.ndarray
    tail: float = 1.0


def load_subject(path: str | Path, grid: int | None = None) -> Subject:
    """Restore a ``lift`` or ``lasa`` checkpoint and its workspace.

    Arguments:
        path: the checkpoint.
        grid: points per axis of the workspace grid; ``None`` for the kind's default.

    Raises:
        FileNotFoundError: no such file.
        CheckpointError: not a usable checkpoint, or of another kind.
    """
    from stablenode_policy.checkpoint import CheckpointError, load_checkpoint

    ckpt = load_checkpoint(path)
    kind = ckpt["kind"]
    if grid is not None and (isinstance(grid, bool) or grid < 0 or grid == 1):
        raise ValueError(f"--grid must be 0 (none) or >= 2 points per axis, got {grid}")
    try:
        if kind == "lift":
            subject = _lift_subject(ckpt, grid)
        elif kind == "lasa":
            subject = _lasa_subject(ckpt, grid)
        else:
            raise CheckpointError(f"{path}: cannot verify a {kind!r} checkpoint (lift or lasa)")
    except (KeyError, TypeError) as e:
        raise CheckpointError(f"{path}: bad model_config or normalization: {e}") from None
    except RuntimeError as e:
        raise CheckpointError(f"{path}: weights do not fit the model: {e}") from None
    subject.model.eval()
    return subject


def _latent_range(ckpt: dict[str, Any], d: int) -> tuple[np.ndarray, np.ndarray] | None:
    rng = ckpt.get("latent_range")
    if rng is None:
        return None
    low = np.asarray(rng["low"], dtype=np.float64)
    high = np.asarray(rng["high"], dtype=np.float64)
    if low.shape != (d,) or high.shape != (d,) or not np.all(np.isfinite(low) & (low <= high)):
        raise TypeError(f"latent_range must hold finite low <= high of length {d}")
    return low, high


def _lasa_subject(ckpt: dict[str, Any], grid: int | None) -> Subject:
    from stablenode_policy.lasa_model import build_lasa_model

    model = build_lasa_model(ckpt["model_config"])
    model.load_state_dict(ckpt["state_dict"])
    d = model.dim
    rng = _latent_range(ckpt, d)
    source = "checkpoint latent_range"
    if rng is None:
        rng, source = (-np.ones(d), np.ones(d)), "default [-1, 1] (normalized demos)"
    n = 30 if grid is None else grid
    axes = [np.linspace(-_LASA_WORKSPACE, _LASA_WORKSPACE, n)] * d
    grid_z = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, d) if n else None
    duration = float(ckpt.get("duration", 5.0))
    return Subject(
        kind="lasa",
        model=model,
        latent_low=rng[0],
        latent_high=rng[1],
        latent_source=source,
        grid_z=np.zeros((0, d)) if grid_z is None else grid_z,
        to_plot=lambda z: np.asarray(z)[..., :2],
        panels=[(0, 1, "x (normalized)", "y (normalized)")],
        attractors=output_attractors(model)[:, :2],
        tail=20.0 * duration,
    )


def output_attractors(model: StableNODE) -> np.ndarray:
    """The model's attractors in output space, :math:`\\psi(X_e)`, ``(K, d)`` (numpy)."""
    with torch.no_grad():
        return model.decode(model.latent_attractors()).numpy()


def _lift_subject(ckpt: dict[str, Any], grid: int | None) -> Subject:
    from stablenode_policy.lift.model import (
        GRASP_HEIGHT,
        attractor_positions,
        restore_lift_model,
    )

    model, config, norm = restore_lift_model(ckpt, encoder=False)
    attractors = attractor_positions(config)
    height = GRASP_HEIGHT + (config.lift_height if config.gripper == "learned" else 0.0)
    home = np.asarray(LIFT_HOME)
    corners = np.array(
        [
            [config.x_range[0], config.y_range[0], height],
            [config.x_range[1], config.y_range[1], height],
            home - _LIFT_START_RADIUS,
            home + _LIFT_START_RADIUS,
        ]
    )
    if config.goals:  # a task: from the reset pose to the goal, and as far the other way
        offset = np.asarray(norm.offset)
        start = [home - _LIFT_START_RADIUS, home + _LIFT_START_RADIUS]
        corners = np.vstack([*start, attractors, 2 * offset - attractors])
    lo, hi = corners.min(0) - _LIFT_PAD, corners.max(0) + _LIFT_PAD

    def outputs(pos: np.ndarray, vel: np.ndarray, grip: np.ndarray) -> np.ndarray:
        z = norm.encode(pos, np.zeros_like(pos))
        z[:, 3:6] = vel
        if config.gripper == "learned":
            z = np.concatenate([z, grip[:, None]], 1)
        if config.yaw:  # the reset heading
            z = np.concatenate([z, np.zeros((len(z), 1))], 1)
        return np.pad(z, ((0, 0), (0, config.context_dims)))  # context coordinates 0

    n = 10 if grid is None else grid
    if n:
        axes = [np.linspace(lo[k], hi[k], n) for k in range(3)]
        pos = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
        grid_z = outputs(pos, np.zeros_like(pos), -np.ones(len(pos)))
    else:
        grid_z = np.zeros((0, config.latent_dim))
    rng = _latent_range(ckpt, config.latent_dim)
    source = "checkpoint latent_range"
    if rng is None:
        # psi^{-1} of the output box: random points and every corner.
        g = np.random.default_rng(0)
        n_rand = 20_000
        u = g.uniform(size=(n_rand, 7))
        box_corners = np.array(np.meshgrid(*[[0.0, 1.0]] * 7, indexing="ij")).reshape(7, -1).T
        u = np.concatenate([u, box_corners])
        pos = lo + (hi - lo) * u[:, :3]
        vel = _LIFT_VEL_RANGE * (2 * u[:, 3:6] - 1)
        z = outputs(pos, vel, 2 * u[:, 6] - 1)
        with torch.no_grad():
            x = model.flow.inverse(torch.as_tensor(z, dtype=torch.float32)).double().numpy()
        rng = x.min(0), x.max(0)
        source = (
            "flow inverse of the output box (workspace positions, velocities in "
            f"[-{_LIFT_VEL_RANGE:g}, {_LIFT_VEL_RANGE:g}] model units); the checkpoint has no "
            "latent_range"
        )
    return Subject(
        kind="lift",
        model=model,
        latent_low=rng[0],
        latent_high=rng[1],
        latent_source=source,
        grid_z=grid_z,
        to_plot=norm.positions,
        panels=[(0, 1, "x (m)", "y (m)"), (0, 2, "x (m)", "z (m)")],
        attractors=attractors,
        tail=1.0,
    )
