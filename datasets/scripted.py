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

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from stablenode_policy.checks import check_int, check_number
from stablenode_policy.lift.tracker import TrackerConfig, WaypointTracker

__all__ = ["MESS", "OPERATORS", "DemoStyle", "ScriptedLiftExpert", "plan_lift", "sample_operator"]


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
        slowdown: Multiplies the durations of every move (approach, slide, back-off,
            descents, lift); 2-3 for robomimic's slower operators.
        hesitations: Lengths of the stops made part-way along the approach, in steps, evenly
            spaced along it (an operator who hesitates twice: two entries).
        side_offset: Approach a point this far beside the hover point (perpendicular to the
            approach in the table plane, signed), then slide in to it: an approach from the side.
        back_off: After the hover pause, back off this far (up and towards the start), then come
            back to the hover point: a re-approach.
        early_close: Height above the grasp point at which a first grasp closes on nothing and
            opens again, before the real descent; 0 for none: a failed grasp, then a regrasp.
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
    slowdown: float = 1.0
    hesitations: tuple[int, ...] = ()
    side_offset: float = 0.0
    back_off: float = 0.0
    early_close: float = 0.0

    def __post_init__(self) -> None:
        for name in ("approach_steps", "descend_steps", "lift_steps", "hover_pause", "close_steps"):
            check_int(name, getattr(self, name), 0 if name in ("hover_pause", "close_steps") else 1)
        for name in ("hover_height", "lift_height", "noise_scale", "time_warp"):
            check_number(name, getattr(self, name), 0, strict=name == "time_warp", finite=True)
        if len(self.grasp_offset) != 3 or not np.isfinite(self.grasp_offset).all():
            raise ValueError(f"grasp_offset must be 3 finite numbers, got {self.grasp_offset!r}")
        check_number("slowdown", self.slowdown, 0, strict=True, finite=True)
        for name in ("back_off", "early_close"):
            check_number(name, getattr(self, name), 0, finite=True)
        check_number("side_offset", self.side_offset, finite=True)
        hesitations = tuple(check_int("hesitations", h, 1) for h in self.hesitations)
        object.__setattr__(self, "hesitations", hesitations)

    def steps(self, n: int) -> int:
        """A move of ``n`` steps at this operator's pace."""
        return max(1, round(n * self.slowdown))

    @property
    def mess(self) -> tuple[str, ...]:
        """The kinds of mess in this style (names of :data:`MESS`, "slow" from 1.5 times the
        plain durations), in plan order."""
        kinds = (
            ("slow", self.slowdown >= 1.5),
            ("hesitations", bool(self.hesitations)),
            ("side approach", self.side_offset != 0.0),
            ("re-approach", self.back_off > 0.0),
            ("regrasp", self.early_close > 0.0),
        )
        return tuple(name for name, present in kinds if present)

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


#: The kinds of mess a demonstrator regime can add to a demo (:attr:`DemoStyle.mess`).
MESS = ("slow", "hesitations", "side approach", "re-approach", "regrasp")

#: Operator proficiencies, after robomimic's multi-human ("MH") datasets, which pool operators
#: rated "better", "okay" and "worse": per kind of mess, the chance that a demo has it, and the
#: range of the slowdown. Set by hand: a "worse" demo is usually 2-3 times as long and often
#: hesitates, comes from the side, backs off or misses its first grasp.
OPERATORS: dict[str, dict[str, float | tuple[float, float]]] = {
    "better": {"slowdown": (1.0, 1.3), "hesitations": 0.1, "side approach": 0.1,
               "re-approach": 0.05, "regrasp": 0.05},
    "okay": {"slowdown": (1.3, 2.0), "hesitations": 0.4, "side approach": 0.25,
             "re-approach": 0.2, "regrasp": 0.15},
    "worse": {"slowdown": (2.0, 3.0), "hesitations": 0.7, "side approach": 0.4,
              "re-approach": 0.4, "regrasp": 0.35},
}  # fmt: skip


def sample_operator(rng: np.random.Generator, operator: str) -> DemoStyle:
    """A demo style of an operator of the given proficiency (:data:`OPERATORS`): a
    :meth:`DemoStyle.sample` style with that operator's mess added, all drawn from ``rng``."""
    if operator not in OPERATORS:
        raise ValueError(f"operator must be one of {tuple(OPERATORS)}, got {operator!r}")
    profile = OPERATORS[operator]
    base = DemoStyle.sample(rng)
    lo, hi = profile["slowdown"]
    draws = rng.uniform(size=4)
    hesitations: tuple[int, ...] = ()
    if draws[0] < profile["hesitations"]:
        hesitations = tuple(int(h) for h in rng.integers(3, 9, size=int(rng.integers(1, 3))))
    side = float(rng.choice([-1.0, 1.0]) * rng.uniform(0.04, 0.08))
    back_off = float(rng.uniform(0.03, 0.06))
    early_close = float(rng.uniform(0.03, 0.05))
    return dataclasses.replace(
        base,
        slowdown=float(rng.uniform(lo, hi)),
        hesitations=hesitations,
        side_offset=side if draws[1] < profile["side approach"] else 0.0,
        back_off=back_off if draws[2] < profile["re-approach"] else 0.0,
        early_close=early_close if draws[3] < profile["regrasp"] else 0.0,
    )


def _min_jerk(n: int, warp: float = 1.0) -> np.ndarray:
    """Progress in [0, 1] at steps 1..n of an n-step move, shape (n,)."""
    tau = (np.arange(1, n + 1) / n) ** warp
    return tau**3 * (10 - 15 * tau + 6 * tau**2)


def _move(a: np.ndarray, b: np.ndarray, n: int, warp: float = 1.0) -> np.ndarray:
    """Steps 1..n of a minimum-jerk move from ``a`` to ``b``, shape (n, 3)."""
    return a + _min_jerk(n, warp)[:, None] * (b - a)


def _hold(p: np.ndarray, n: int) -> np.ndarray:
    return np.repeat(p[None], n, axis=0)


def plan_lift(
    start: np.ndarray, cube_pos: np.ndarray, style: DemoStyle
) -> tuple[np.ndarray, np.ndarray]:
    """The planned path of one demonstration.

    Without mess: approach the hover point, pause, descend, close, lift. The mess fields of
    ``style`` add, in this order: stops part-way along the approach (``hesitations``), an
    approach to a point beside the hover point and a slide in (``side_offset``), a back-off and
    a re-approach after the pause (``back_off``), a first grasp that closes above the cube and
    opens again (``early_close``); ``slowdown`` stretches every move.

    Args:
        start: End-effector position at the reset step, shape ``(3,)``.
        cube_pos: Cube centre at rest, shape ``(3,)``.
        style: The demonstration's style.

    Returns:
        ``(waypoints, gripper)``: positions at control-step times with shape ``(T, 3)``
        (``waypoints[0] == start``) and the gripper channel with shape ``(T,)`` (-1 open,
        +1 closed); without mess ``T = 1 + approach + pause + descend + close + lift`` steps.
    """
    start = np.asarray(start, dtype=np.float64)
    grasp = np.asarray(cube_pos, dtype=np.float64) + np.asarray(style.grasp_offset)
    hover = grasp + np.array([0.0, 0.0, style.hover_height])
    side = np.zeros(3)
    direction = (hover - start)[:2]
    norm = np.linalg.norm(direction)
    if norm > 1e-6:
        side = np.array([-direction[1], direction[0], 0.0]) / norm
    target = hover + style.side_offset * side  # the hover point itself, unless from the side

    n = style.steps(style.approach_steps)
    s = _min_jerk(n, style.time_warp)[:, None]
    approach = start + s * (target - start)
    # Bow the path sideways in the table plane, zero at both ends.
    approach += style.curvature * np.sin(np.pi * s) * side
    if style.noise_scale > 0:
        # Smooth wobble: a random walk, low-passed, that fades out before the hover point.
        noise_rng = np.random.default_rng(style.noise_seed)
        walk = np.cumsum(noise_rng.normal(size=(n, 3)), axis=0)
        walk -= np.linspace(0.0, 1.0, n)[:, None] * walk[-1]
        walk *= style.noise_scale / max(np.std(walk), 1e-12)
        approach += walk * np.sin(np.pi * s)

    opened: list[np.ndarray] = [start[None]]  # segments with the gripper open, then closed
    cuts = [
        round(n * (k + 1) / (len(style.hesitations) + 1)) for k in range(len(style.hesitations))
    ]
    for lo, hi, stop in zip([0, *cuts], [*cuts, n], [*style.hesitations, 0], strict=True):
        opened += [approach[lo:hi], _hold(approach[hi - 1], stop)]
    if style.side_offset != 0.0:
        opened.append(_move(target, hover, style.steps(10)))
    opened.append(_hold(hover, style.hover_pause))
    if style.back_off > 0.0:
        away = np.array([*((start - hover)[:2] / max(norm, 1e-6)), 1.0])
        retreat = hover + style.back_off * away / np.linalg.norm(away)
        opened += [_move(hover, retreat, style.steps(8)), _move(retreat, hover, style.steps(8))]
    segments = [(np.concatenate(opened), -1.0)]
    top = hover
    if style.early_close > 0.0:  # closes on nothing above the cube, opens, goes on down
        miss = grasp + np.array([0.0, 0.0, style.early_close])
        segments += [
            (_move(hover, miss, style.steps(max(3, style.descend_steps // 2))), -1.0),
            (_hold(miss, style.close_steps), 1.0),
            (_hold(miss, 3), -1.0),
        ]
        top = miss
    up = np.array([0.0, 0.0, style.lift_height])
    lift = grasp + _min_jerk(style.steps(style.lift_steps))[:, None] * up
    segments += [
        (_move(top, grasp, style.steps(style.descend_steps)), -1.0),
        (_hold(grasp, style.close_steps), 1.0),
        (lift, 1.0),
    ]
    waypoints = np.concatenate([points for points, _ in segments])
    gripper = np.concatenate([np.full(len(points), g) for points, g in segments])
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
        self._n_open = 0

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
            waypoints, gripper = plan_lift(self._start, self._cube, self.style)
            self.tracker.reset(waypoints, gripper)
            self._n_open = int(np.argmax(gripper > 0))  # steps before the first close
        # Follow the cube until the gripper starts closing; afterwards it moves with the hand.
        if "cube_pos" in obs and self.tracker.step_count < self._n_open:
            live = np.asarray(obs["cube_pos"], dtype=np.float64)
            if np.linalg.norm(live - self._cube) > self.replan_tolerance:
                self._cube = live.copy()
                self.tracker.set_plan(*plan_lift(self._start, self._cube, self.style))
        return self.tracker(obs)
