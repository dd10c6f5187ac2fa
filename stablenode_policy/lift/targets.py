r"""A Lift (or task) StableNODE's training targets: each demo's learned segment resampled to
``samples`` points in model units (:mod:`.model`'s normalization), and where its approach ends.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from ..checks import check_int
from .model import GRASP_HEIGHT, LiftModelConfig, OutputNormalization

__all__ = [
    "DESCENT_STEP",
    "SIDEWAYS",
    "STILL",
    "approach_end",
    "bend_weights",
    "fit_normalization",
    "prepare_targets",
    "replan_starts",
    "smooth_step",
]

#: Metres a step the hand must still descend for the approach to go on past the close command
#: (:func:`approach_end`).
DESCENT_STEP = 1e-3


def approach_end(gripper: np.ndarray, height: np.ndarray | None = None) -> int:
    """Index of a demo's last approach step (``T - 1`` if the gripper never closes).

    Without ``height``: the last open-gripper step before the gripper first closes. With the
    hand's height ``height``: from there, on along the descent for as long as the hand still
    goes down by more than :data:`DESCENT_STEP` a step. The fingers take several steps to
    close, and a demonstrator may command them shut while the hand is still descending
    (centimetres above the grasp); the hand's lowest point is where the grasp is.

    Args:
        gripper: a demo's gripper actions (-1 open, +1 close), shape ``(T,)``.
        height: the end-effector's height, shape ``(T,)``.
    """
    closed = np.flatnonzero(np.asarray(gripper) > 0)
    if not len(closed):
        return len(gripper) - 1
    end = max(int(closed[0]) - 1, 0)
    if height is not None:
        z = np.asarray(height, dtype=np.float64)
        while end + 1 < len(z) and z[end + 1] < z[end] - DESCENT_STEP:
            end += 1
    return end


def _segment(config: LiftModelConfig, gripper: np.ndarray, pos: np.ndarray) -> int:
    """Number of steps of a demo the model learns."""
    if config.gripper != "privileged":
        return len(gripper)
    return approach_end(gripper, np.asarray(pos)[:, 2]) + 1


def fit_normalization(
    config: LiftModelConfig, eef_pos: Sequence[np.ndarray], gripper: Sequence[np.ndarray]
) -> OutputNormalization:
    """The normalization for ``config`` and these demos (velocity RMS ``config.velocity_rms``).

    Its origin: the rectangle's centre at grasp height, or with ``goals`` the middle of the
    box the demos' paths span."""
    (x0, x1), (y0, y1) = config.x_range, config.y_range
    offset = ((x0 + x1) / 2, (y0 + y1) / 2, GRASP_HEIGHT)
    if config.goals:
        every = np.concatenate([np.asarray(p, np.float64) for p in eef_pos])
        offset = tuple(float(v) for v in (every.min(0) + every.max(0)) / 2)
    lengths = [_segment(config, g, p) for g, p in zip(gripper, eef_pos, strict=True)]
    if min(lengths) < 2:
        raise ValueError(f"every demo needs >= 2 steps to learn; the shortest has {min(lengths)}")
    norm = OutputNormalization(offset, config.pos_scale, 1.0, float(np.mean(lengths) - 1))
    segments = zip(eef_pos, gripper, lengths, strict=True)
    vel = np.concatenate([_resample(p[:n], g[:n], config.samples)[1] for p, g, n in segments])
    rms = float(np.sqrt(np.mean((vel / config.pos_scale) ** 2)))
    return dataclasses.replace(norm, vel_scale=rms / config.velocity_rms if rms > 0 else 1.0)


def _resample(
    pos: np.ndarray, grip: np.ndarray, n: int, share: float = 1.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``n`` samples uniform in time over a demo segment: positions, ODE-time velocities
    (central differences, the segment spanning ODE time ``[0, share]``) and the gripper
    channel."""
    steps = np.arange(len(pos), dtype=np.float64)
    tau = np.linspace(0.0, steps[-1], n)
    p = np.stack([np.interp(tau, steps, pos[:, k]) for k in range(3)], axis=-1)
    # dp/dtau with tau = share * step / (T - 1)
    v = np.gradient(pos, axis=0) * (len(pos) - 1) / share
    v = np.stack([np.interp(tau, steps, v[:, k]) for k in range(3)], axis=-1)
    g = np.interp(tau, steps, grip)
    return p, v, g


def prepare_targets(
    config: LiftModelConfig,
    norm: OutputNormalization,
    eef_pos: Sequence[np.ndarray],
    gripper: Sequence[np.ndarray],
    shares: Sequence[float] | None = None,
    yaw: Sequence[np.ndarray] | None = None,
) -> np.ndarray:
    """Training trajectories in model units, shape ``(N, samples, dim)``.

    Each demo's learned segment (see the module docstring) is resampled to ``samples``
    points uniform in time. ``shares`` (default all 1): the share of ODE time ``[0, 1]``
    each segment spans (a demo's rest from a later step, :func:`replan_starts`), which
    scales its velocities. ``yaw``: each demo's heading, radians, ``(T_i,)``, for a model
    with the heading channel (``config.yaw``), resampled as the gripper's is.
    """
    if config.yaw and (yaw is None or len(yaw) != len(eef_pos)):
        raise ValueError("a model with the heading channel needs each demo's yaw")
    out = []
    shares = [1.0] * len(eef_pos) if shares is None else shares
    for i, (pos, grip, share) in enumerate(zip(eef_pos, gripper, shares, strict=True)):
        n = _segment(config, grip, pos)
        if n < 2:
            raise ValueError(f"a demo has {n} step(s) to learn; need >= 2")
        pos, grip = np.asarray(pos[:n], np.float64), np.asarray(grip[:n])
        p, v, g = _resample(pos, grip, config.samples, float(share))
        z = norm.encode(p, v)
        if config.gripper == "learned":
            z = np.concatenate([z, g[:, None]], axis=-1)
        if config.yaw:
            heading = np.asarray(yaw[i][:n], np.float64)
            _, _, h = _resample(pos, heading, config.samples, float(share))
            z = np.concatenate([z, config.yaw_scale * h[:, None]], axis=-1)
        out.append(z)
    return np.stack(out)


def replan_starts(gripper: np.ndarray, every: int, first: int = 0) -> list[int]:
    """The steps from which a re-planning policy's training pairs start in one demo: ``first``
    (0, or the step a pushed demo's cube moved), then every ``every`` steps, while the gripper
    is still open (a policy re-plans only before it closes) and two steps remain.

    A pair is the frame at step ``k`` and the demo's rest from ``k``, which spans the share
    ``(T - 1 - k) / (T - 1)`` of the demo's ODE time (:func:`prepare_targets`'s ``shares``),
    so a plan from a later frame keeps the demo's pace instead of stretching what is left over
    a whole unit of time.
    """
    every = check_int("every", every, 1)
    closed = np.flatnonzero(np.asarray(gripper) > 0)
    end = min(int(closed[0]) if len(closed) else len(gripper), len(gripper) - 1)
    return list(range(int(first), end, every))


#: Metres of sideways distance that count as the hand moving in the plane (:func:`bend_weights`).
SIDEWAYS = 0.005
#: Metres a step below which a carry counts as arrived (:func:`bend_weights`, ``"still"``).
STILL = 0.001


def smooth_step(tau: np.ndarray) -> np.ndarray:
    """The minimum-jerk ramp from 0 (``tau <= 0``) to 1 (``tau >= 1``)."""
    tau = np.clip(tau, 0.0, 1.0)
    return tau**3 * (10 - 15 * tau + 6 * tau**2)


def bend_weights(pos: np.ndarray, gripper: np.ndarray, arrive: str = "end") -> np.ndarray:
    """The weight :math:`w(t)` of an object's offset along one demo (or plan), ``(T,)`` in
    ``[0, 1]``: rising from 0 at the start to 1 where the hand stops moving sideways above the
    object, 1 through the descent, the grasp and the lift, falling back to 0 by where the
    carry arrives over the goal; both ramps minimum-jerk (the synthetic task demos'
    :math:`w`, :mod:`stablenode_policy.datasets.augment_tasks`).

    Args:
        pos: The demo's end-effector path, ``(T, 3)``.
        gripper: Its gripper actions, ``(T,)``.
        arrive: Where the carry arrives: ``"end"``, within ``2 * SIDEWAYS`` of the path's last
            point in the plane (a demo ends over the goal it let go at); ``"still"``, where
            the carry first slows below :data:`STILL` a step after its fastest (a plan, whose
            waypoints go on past the goal towards the model's attractor).
    """
    if arrive not in ("end", "still"):
        raise ValueError(f"arrive must be 'end' or 'still', got {arrive!r}")
    pos = np.asarray(pos, dtype=np.float64)
    steps = np.arange(len(pos), dtype=np.float64)
    grasp = approach_end(gripper, pos[:, 2])
    xy = pos[:, :2]
    away = np.linalg.norm(xy - xy[grasp], axis=1) > SIDEWAYS
    before = np.flatnonzero(away[: grasp + 1])
    hover = int(before[-1]) if len(before) else 0  # the descent starts after it
    after = np.flatnonzero(away[grasp:])
    carry = grasp + int(after[0]) if len(after) else len(pos) - 1  # the carry starts here
    if arrive == "end":
        near_end = np.linalg.norm(xy - xy[-1], axis=1) < 2 * SIDEWAYS
        arrived = np.flatnonzero(near_end[carry:])
    else:
        speed = np.linalg.norm(np.diff(xy[carry:], axis=0), axis=1)
        fastest = int(np.argmax(speed)) if len(speed) else 0
        arrived = fastest + 1 + np.flatnonzero(speed[fastest:] < STILL)
    arrive_at = carry + int(arrived[0]) if len(arrived) else len(pos) - 1
    rise = smooth_step(steps / max(hover, 1))
    fall = 1.0 - smooth_step((steps - carry) / max(arrive_at - carry, 1))
    return np.where(steps <= grasp, rise, fall)
