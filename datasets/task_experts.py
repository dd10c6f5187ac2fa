r"""Scripted demonstrators for Can and Square: phase by phase, each phase a minimum-jerk move of
the hand (position and yaw about the world's vertical) to a goal read from the scene when the
phase starts, tracked with the Lift tracker's control law
(:func:`~stablenode_policy.lift.tracker.tracking_action`).

- **Can**: above the can, down around it, close, up out of bin 1, over the can's quadrant of
  bin 2, down, open, up (the hand must end away from the can). The can is symmetric about its
  axis, so the hand keeps its start yaw.
- **Square**: turn the hand along the handle, down, close, up; turn the nut to the square
  peg's orientation with the handle to the side while carrying it
  over the peg, centred by the live nut position; down around the peg, open, up.

A demonstrator knows the true scene (the object's pose from the observation, the goal from the
simulator, as robomimic's human operators see it) and is seeded per episode for variety: each
phase's duration and the hover heights are drawn from small ranges.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from stablenode_policy.lift.rotations import levelled, quat_multiply, wrap, yaw_quat
from stablenode_policy.lift.tracker import TrackerConfig, tracking_action

__all__ = [
    "EXPERTS",
    "GRASP_YAW",
    "PLACED_YAW",
    "YAW_WINDOW",
    "Phase",
    "PhaseExpert",
    "can_phases",
    "grasp_turn",
    "placing_turn",
    "square_phases",
]

#: A phase's goal, read when it starts: ``(hand position (3,), hand yaw change from the start
#: orientation (radians))`` from the observation and the scene facts.
Goal = Callable[[Mapping[str, np.ndarray], Mapping[str, Any]], tuple[np.ndarray, float]]


@dataclass(frozen=True)
class Phase:
    """One move of a demonstration.

    Attributes:
        name: What the move does.
        steps: Its duration, control steps.
        goal: Where the hand goes (and how far it turns), read at the phase's first step.
        gripper: The gripper command through the phase (-1 open, +1 closed).
    """

    name: str
    steps: int
    goal: Goal
    gripper: float


class PhaseExpert:
    """Runs a list of phases: ``reset(phases, scene)``, then ``expert(obs) -> action``.

    Args:
        tracker_config: Gains of the tracking law; the default turns the hand faster than the
            Lift tracker's (orientation gain 2).
    """

    def __init__(self, tracker_config: TrackerConfig | None = None) -> None:
        self.config = tracker_config or TrackerConfig(orientation_gain=2.0)
        self.phases: list[Phase] = []
        self.scene: Mapping[str, Any] = {}

    def reset(self, phases: list[Phase], scene: Mapping[str, Any]) -> None:
        self.phases, self.scene = list(phases), scene
        self._index, self._k = -1, 0
        self._start_quat: np.ndarray | None = None
        self._from: tuple[np.ndarray, float] | None = None
        self._to: tuple[np.ndarray, float] | None = None

    @property
    def phase(self) -> str:
        """The current phase's name (``"done"`` after the last one)."""
        if 0 <= self._index < len(self.phases):
            return self.phases[self._index].name
        return "done" if self._index >= len(self.phases) else "start"

    def __call__(self, obs: Mapping[str, np.ndarray]) -> np.ndarray:
        eef = np.asarray(obs["robot0_eef_pos"], dtype=np.float64)
        quat = np.asarray(obs["robot0_eef_quat"], dtype=np.float64)
        if self._start_quat is None:
            self._start_quat = levelled(quat)
            self._to = (eef.copy(), 0.0)
        while self._index < len(self.phases) and (
            self._index < 0 or self._k >= self.phases[self._index].steps
        ):
            self._index += 1
            self._k = 0
            if self._index < len(self.phases):
                self._from = self._to
                self._to = self.phases[self._index].goal(obs, self.scene)
        if self._index >= len(self.phases):  # done: hold the last goal, gripper as it was
            target, yaw, grip = *self._to, self.phases[-1].gripper
        else:
            phase = self.phases[self._index]
            self._k += 1
            tau = self._k / phase.steps
            s = tau**3 * (10 - 15 * tau + 6 * tau**2)
            (a, ya), (b, yb) = self._from, self._to
            target, yaw, grip = a + s * (b - a), ya + s * (yb - ya), phase.gripper
        target_quat = quat_multiply(yaw_quat(yaw), self._start_quat)
        return tracking_action(eef, quat, target, target_quat, grip, self.config)


def _steps(rng: np.random.Generator, lo: int, hi: int) -> int:
    return int(rng.integers(lo, hi + 1))


def can_phases(rng: np.random.Generator) -> list[Phase]:
    """The Can demonstration's phases, durations and heights drawn from ``rng``.

    The scene facts it reads: ``target`` (the centre of the can's quadrant of bin 2, ``(3,)``).
    """
    hover = rng.uniform(0.08, 0.12)
    carry = rng.uniform(1.02, 1.08)  # world height of the carry, clear of the bins' walls
    grasp_dz = rng.uniform(-0.005, 0.005)
    place = rng.uniform(0.0, 0.02)  # offset of the release point in the quadrant

    def can(obs):
        return np.asarray(obs["object_pos"], dtype=np.float64)

    def above_can(obs, scene):
        return can(obs) + [0, 0, hover], 0.0

    def at_can(obs, scene):
        return can(obs) + [0, 0, grasp_dz], 0.0

    def here(obs, scene):
        return np.asarray(obs["robot0_eef_pos"], dtype=np.float64), 0.0

    def up(obs, scene):
        return np.array([*obs["robot0_eef_pos"][:2], carry]), 0.0

    def over_target(obs, scene):
        t = np.asarray(scene["target"], dtype=np.float64)
        return np.array([t[0] + place, t[1] - place, carry]), 0.0

    def down_in_bin(obs, scene):
        t = np.asarray(scene["target"], dtype=np.float64)
        return np.array([t[0] + place, t[1] - place, t[2] + 0.14]), 0.0

    def away(obs, scene):
        return np.array([*obs["robot0_eef_pos"][:2], carry]), 0.0

    return [
        Phase("approach", _steps(rng, 45, 60), above_can, -1.0),
        Phase("descend", _steps(rng, 20, 28), at_can, -1.0),
        Phase("close", _steps(rng, 8, 12), here, 1.0),
        Phase("lift", _steps(rng, 20, 28), up, 1.0),
        Phase("carry", _steps(rng, 45, 60), over_target, 1.0),
        Phase("lower", _steps(rng, 15, 22), down_in_bin, 1.0),
        Phase("release", _steps(rng, 8, 12), here, -1.0),
        Phase("leave", _steps(rng, 12, 18), away, -1.0),
    ]


#: The hand's reachable heading changes from the reset pose, radians: the Panda's last joint
#: (limits +-2.9 rad) starts near 0.8 rad, and turning the hand by ``y`` about the vertical
#: turns it by about ``-y`` (measured: -1.8 and +3.8 reached, -2.2 and +4.0 not).
YAW_WINDOW = (-1.8, 3.8)


#: Square's hand heading once the nut is placed, radians from the reset heading: along a handle
#: that points to the side (the peg's orientations with the handle left or right of it).
PLACED_YAW = math.pi / 2

#: The middle of Square's grasp headings, radians from the reset heading: :func:`grasp_turn`
#: keeps within a quarter turn of it, so in ``[-0.57, 2.57)``. Measured with a rule that turned
#: the hand up to pi (234 trials): 8 of the 35 grasps with the hand turned more than 2.82 rad
#: missed (the handle pointing at the robot, the hand near the arm's base), none of the 199
#: below; the first rule's 1000 trials, turning it from -1.4 to 1.74, missed none.
GRASP_YAW = 1.0


def grasp_turn(want: float) -> float:
    """Square's turn of the hand from its reset heading, radians, to grasp a handle that lies
    ``want`` from that heading: along the handle either way round (the levelled hand is
    symmetric under half a turn), the one within a quarter turn of :data:`GRASP_YAW`.

    Of the rules that keep the hand where it grasps, this one changes its choice at the fewest
    nut headings (two, half a turn apart), and the carry then turns the nut at most
    ``pi - GRASP_YAW`` (to :data:`PLACED_YAW`)."""
    return wrap(want - GRASP_YAW, math.pi) + GRASP_YAW


def placing_turn(heading: float, yaw: float) -> float:
    """Square's turn of the held nut over the peg, radians: to the peg's orientation with the
    handle (world heading ``heading``) to the side, left or right, whichever leaves the hand
    (``yaw`` from its reset heading) nearest :data:`PLACED_YAW`. Never away from the robot
    (the hand could not reach beyond the peg); after :func:`grasp_turn` the hand ends at
    :data:`PLACED_YAW` (to the reset heading's yaw)."""
    turns = (wrap(goal - heading, 2 * math.pi) for goal in (math.pi / 2, -math.pi / 2))
    return min(turns, key=lambda d: abs(yaw + d - PLACED_YAW))


def square_grasp(handle: np.ndarray, centre: np.ndarray, outward: float) -> np.ndarray:
    """Where Square's demonstrator grasps: the handle site ``handle`` moved ``outward`` metres
    along the handle, away from the nut's centre ``centre`` (in the table plane)."""
    radial = (np.asarray(handle, dtype=np.float64) - np.asarray(centre))[:2]
    return np.asarray(handle, dtype=np.float64) + [*(outward * radial / np.linalg.norm(radial)), 0]


def square_phases(rng: np.random.Generator, grasp_outward: float = 0.0) -> list[Phase]:
    """The Square demonstration's phases, durations and heights drawn from ``rng``.

    The scene facts it reads: ``handle`` (``handle(obs) -> (3,)``, the nut's handle site now),
    ``peg`` (the square peg's centre, ``(3,)``), ``start_yaw`` (the hand's heading at reset).
    The hand grasps the handle heading along it, ``grasp_outward`` metres outward of the
    handle site (:func:`square_grasp`; robosuite's site lies 10 mm outside the nut's ring, the
    handle's free length ends 25 mm beyond it); it turns first, in place, then moves.
    """
    hover = rng.uniform(0.06, 0.10)
    carry = rng.uniform(1.0, 1.05)
    grasp_dz = rng.uniform(-0.004, 0.004)
    state: dict[str, float] = {}

    def handle_heading(obs, scene):
        radial = (scene["handle"](obs) - np.asarray(obs["object_pos"]))[:2]
        return math.atan2(radial[1], radial[0])

    def turned(obs, scene):
        state["yaw"] = grasp_turn(handle_heading(obs, scene) - scene["start_yaw"])
        return np.asarray(obs["robot0_eef_pos"], dtype=np.float64), state["yaw"]

    def grasp(obs, scene):
        return square_grasp(scene["handle"](obs), obs["object_pos"], grasp_outward)

    def above_handle(obs, scene):
        return grasp(obs, scene) + [0, 0, hover], state["yaw"]

    def at_handle(obs, scene):
        return grasp(obs, scene) + [0, 0, grasp_dz], state["yaw"]

    def here(obs, scene):
        return np.asarray(obs["robot0_eef_pos"], dtype=np.float64), state["yaw"]

    def up(obs, scene):
        return np.array([*obs["robot0_eef_pos"][:2], carry]), state["yaw"]

    def over_peg(obs, scene):
        # turn the nut (with the hand) to the peg's orientation, then carry it over the peg
        dyaw = placing_turn(handle_heading(obs, scene), state["yaw"])
        offset = (np.asarray(obs["robot0_eef_pos"]) - np.asarray(obs["object_pos"]))[:2]
        c, s = math.cos(dyaw), math.sin(dyaw)
        offset = np.array([c * offset[0] - s * offset[1], s * offset[0] + c * offset[1]])
        state["yaw"] += dyaw
        peg = np.asarray(scene["peg"], dtype=np.float64)
        return np.array([*(peg[:2] + offset), carry]), state["yaw"]

    def centred(obs, scene):
        # correct what the carry left, still above the peg: the nut's centre over the peg's
        peg = np.asarray(scene["peg"], dtype=np.float64)
        miss = (peg - np.asarray(obs["object_pos"]))[:2]
        return np.array([*(obs["robot0_eef_pos"][:2] + miss), carry]), state["yaw"]

    def down_peg(obs, scene):
        # lower until the nut would sit 2 cm below the peg's centre: on the table
        drop = float(obs["object_pos"][2]) - (float(scene["peg"][2]) - 0.02)
        return np.asarray(obs["robot0_eef_pos"], dtype=np.float64) - [0, 0, drop], state["yaw"]

    def away(obs, scene):
        return np.array([*obs["robot0_eef_pos"][:2], carry]), state["yaw"]

    return [
        Phase("turn", _steps(rng, 40, 50), turned, -1.0),
        Phase("approach", _steps(rng, 45, 60), above_handle, -1.0),
        Phase("descend", _steps(rng, 18, 26), at_handle, -1.0),
        Phase("close", _steps(rng, 8, 12), here, 1.0),
        Phase("lift", _steps(rng, 18, 26), up, 1.0),
        Phase("carry", _steps(rng, 50, 65), over_peg, 1.0),
        Phase("centre", _steps(rng, 15, 20), centred, 1.0),
        Phase("recentre", _steps(rng, 10, 14), centred, 1.0),
        Phase("lower", _steps(rng, 18, 26), down_peg, 1.0),
        Phase("release", _steps(rng, 8, 12), here, -1.0),
        Phase("leave", _steps(rng, 12, 18), away, -1.0),
    ]


#: Task name -> its phases' builder.
EXPERTS = {"can": can_phases, "square": square_phases}
