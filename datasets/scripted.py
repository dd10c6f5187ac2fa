r"""A scripted Lift demonstrator with human-like variety, usable as an expert policy.

Each demonstration draws a :class:`DemoStyle` (hover height, speed profile, lateral curvature,
pauses, grasp offset, path noise, lift height) and plans a path through four phases: approach a
hover point above the cube along a curved, time-warped minimum-jerk path; pause; descend;
close the gripper and wait; lift. :class:`ScriptedLiftExpert` tracks that plan with the same
control law as :class:`~stablenode_policy.lift.tracker.WaypointTracker` in ``"timed"`` mode (the
plan's own gripper channel, in time), so a demonstration looks like what a trained policy would
produce.

The expert knows the true cube position. It plans from the one given to ``reset`` and, while
observations carry ``cube_pos``, replans on the live reading until the gripper closes: the cube
spawns 1 cm above its resting height and drops at the first step, so heights must come from the
settled scene, not the spawn.

Minimum-jerk profile: :math:`s(\tau) = 10\tau^3 - 15\tau^4 + 6\tau^5`, evaluated at a warped
time :math:`\tau^\kappa` so that some demos accelerate early and others late.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from stablenode_policy.checks import check_int, check_number
from stablenode_policy.lift.tracker import TrackerConfig, WaypointTracker

__all__ = ["DemoStyle", "ScriptedLiftExpert", "plan_lift"]


@dataclass(frozen=True)
class DemoStyle:
    """How one demonstration goes; :meth:`sample` draws one.

    Lengths are metres, durations control steps (50 ms at 20 Hz).

    Args:
        hover_height: Height of the hover point above the grasp point.
        approach_steps: Duration of the approach from the start pose to the hover point.
        time_warp: Exponent :math:`\\kappa` of the approach's speed profile (<1 early, >1 late).
        curvature: Peak sideways bow of the approach path in the table plane (signed).
        hover_pause: Steps spent still at the hover point.
        descend_steps: Duration of the descent to the grasp point.
        grasp_offset: Grasp point minus cube centre, shape ``(3,)``.
        close_steps: Steps holding still with the gripper closing.
        lift_steps: Duration of the lift.
        lift_height: Height lifted.
        noise_scale: Standard deviation of the smooth wobble added to the approach.
        noise_seed: Seeds the wobble.
    """

    hover_height: float = 0.08
    approach_steps: int = 25
    time_warp: float = 1.0
    curvature: float = 0.0
    hover_pause: int = 2
    descend_steps: int = 10
    grasp_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    close_steps: int = 8
    lift_steps: int = 15
    lift_height: float = 0.1
    noise_scale: float = 0.0
    noise_seed: int = 0

    def __post_init__(self) -> None:
        for name in ("approach_steps", "descend_steps", "lift_steps", "hover_pause", "close_steps"):
            check_int(name, getattr(self, name), 0 if name in ("hover_pause", "close_steps") else 1)
        for name in ("hover_height", "lift_height", "noise_scale", "time_warp"):
            check_number(name, getattr(self, name), 0, strict=name == "time_warp", finite=True)
        if len(self.grasp_offset) != 3 or not np.isfinite(self.grasp_offset).all():
            raise ValueError(f"grasp_offset must be 3 finite numbers, got {self.grasp_offset!r}")

    @classmethod
    def sample(cls, rng: np.random.Generator) -> DemoStyle:
        """Draws a style. The ranges were set by hand for visible variety while keeping the
        grasp reliable; demos then last 40-75 steps (2-4 s at 20 Hz)."""
        return cls(
            hover_height=float(rng.uniform(0.03, 0.12)),
            approach_steps=int(rng.integers(16, 41)),
            time_warp=float(rng.uniform(0.7, 1.4)),
            curvature=float(rng.uniform(-0.04, 0.04)),
            hover_pause=int(rng.integers(0, 7)),
            descend_steps=int(rng.integers(6, 17)),
            grasp_offset=(
                float(rng.uniform(-0.004, 0.004)),
                float(rng.uniform(-0.004, 0.004)),
                float(rng.uniform(-0.004, 0.002)),
            ),
            close_steps=int(rng.integers(6, 11)),
            lift_steps=int(rng.integers(10, 21)),
            lift_height=float(rng.uniform(0.06, 0.14)),
            noise_scale=float(rng.uniform(0.0005, 0.002)),
            noise_seed=int(rng.integers(2**31)),
        )


def _min_jerk(n: int, warp: float = 1.0) -> np.ndarray:
    """Progress in [0, 1] at steps 1..n of an n-step move, shape (n,)."""
    tau = (np.arange(1, n + 1) / n) ** warp
    return tau**3 * (10 - 15 * tau + 6 * tau**2)


def plan_lift(
    start: np.ndarray, cube_pos: np.ndarray, style: DemoStyle
) -> tuple[np.ndarray, np.ndarray]:
    """The planned path of one demonstration.

    Args:
        start: End-effector position at the reset step, shape ``(3,)``.
        cube_pos: Cube centre at rest, shape ``(3,)``.
        style: The demonstration's style.

    Returns:
        ``(waypoints, gripper)``: positions at control-step times with shape ``(T, 3)``
        (``waypoints[0] == start``) and the gripper channel with shape ``(T,)`` (-1 open,
        +1 closed), where ``T = 1 + approach + pause + descend + close + lift`` steps.
    """
    start = np.asarray(start, dtype=np.float64)
    grasp = np.asarray(cube_pos, dtype=np.float64) + np.asarray(style.grasp_offset)
    hover = grasp + np.array([0.0, 0.0, style.hover_height])

    s = _min_jerk(style.approach_steps, style.time_warp)[:, None]
    approach = start + s * (hover - start)
    # Bow the path sideways in the table plane, zero at both ends.
    direction = (hover - start)[:2]
    norm = np.linalg.norm(direction)
    if norm > 1e-6:
        side = np.array([-direction[1], direction[0], 0.0]) / norm
        approach += style.curvature * np.sin(np.pi * s) * side
    if style.noise_scale > 0:
        # Smooth wobble: a random walk, low-passed, that fades out before the hover point.
        noise_rng = np.random.default_rng(style.noise_seed)
        walk = np.cumsum(noise_rng.normal(size=(style.approach_steps, 3)), axis=0)
        walk -= np.linspace(0.0, 1.0, style.approach_steps)[:, None] * walk[-1]
        walk *= style.noise_scale / max(np.std(walk), 1e-12)
        approach += walk * np.sin(np.pi * s)

    pause = np.repeat(hover[None], style.hover_pause, axis=0)
    descend = hover + _min_jerk(style.descend_steps)[:, None] * (grasp - hover)
    close = np.repeat(grasp[None], style.close_steps, axis=0)
    lift = grasp + _min_jerk(style.lift_steps)[:, None] * np.array([0.0, 0.0, style.lift_height])

    waypoints = np.concatenate([start[None], approach, pause, descend, close, lift])
    n_open = 1 + style.approach_steps + style.hover_pause + style.descend_steps
    gripper = np.where(np.arange(len(waypoints)) < n_open, -1.0, 1.0)
    return waypoints, gripper


class ScriptedLiftExpert:
    """A Lift policy that knows the cube's position: the scripted demonstrator.

    ``reset(cube_pos, style)`` starts an episode; ``expert(obs) -> action`` gives one
    OSC_POSE action per step.

    Args:
        tracker_config: Gains of the tracking law (shared with
            :class:`~stablenode_policy.lift.tracker.WaypointTracker`).
        replan_tolerance: Replan when the live cube reading moves this far (metres) from the
            position the plan was made for.
    """

    def __init__(
        self, tracker_config: TrackerConfig | None = None, replan_tolerance: float = 0.001
    ) -> None:
        self.tracker = WaypointTracker("timed", tracker_config)
        self.replan_tolerance = replan_tolerance
        self.style = DemoStyle()
        self._cube: np.ndarray | None = None
        self._start: np.ndarray | None = None
        self._n_open = 0

    def reset(self, cube_pos: np.ndarray, style: DemoStyle | None = None) -> None:
        """Starts an episode.

        Args:
            cube_pos: True cube centre, world frame, shape ``(3,)`` (the spawn position of a
                reset observation is fine: live ``obs["cube_pos"]`` readings supersede it).
            style: The demonstration's style; default ``DemoStyle()`` (no variety).
        """
        cube_pos = np.asarray(cube_pos, dtype=np.float64)
        if cube_pos.shape != (3,) or not np.isfinite(cube_pos).all():
            raise ValueError(f"cube_pos must be finite with shape (3,), got {cube_pos!r}")
        self.style = style or DemoStyle()
        self._cube = cube_pos
        self._start = None
        self._n_open = 1 + self.style.approach_steps + self.style.hover_pause
        self._n_open += self.style.descend_steps

    @property
    def plan(self) -> tuple[np.ndarray, np.ndarray]:
        """The current plan ``(waypoints (T, 3), gripper (T,))``."""
        return self.tracker.waypoints, self.tracker.gripper

    def __call__(self, obs: Mapping[str, np.ndarray]) -> np.ndarray:
        """The action for this step, float32 with shape ``(7,)``.

        ``obs`` needs ``robot0_eef_pos`` and ``robot0_eef_quat``; ``cube_pos`` is used when
        present.
        """
        if self._cube is None:
            raise RuntimeError("ScriptedLiftExpert.reset(cube_pos) must be called before use")
        if self._start is None:
            self._start = np.array(obs["robot0_eef_pos"], dtype=np.float64)
            self.tracker.reset(*plan_lift(self._start, self._cube, self.style))
        # Follow the cube until the gripper starts closing; afterwards it moves with the hand.
        if "cube_pos" in obs and self.tracker.step_count < self._n_open:
            live = np.asarray(obs["cube_pos"], dtype=np.float64)
            if np.linalg.norm(live - self._cube) > self.replan_tolerance:
                self._cube = live.copy()
                self.tracker.set_plan(*plan_lift(self._start, self._cube, self.style))
        return self.tracker(obs)
