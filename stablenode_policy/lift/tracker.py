r"""Turning a planned end-effector path into OSC_POSE actions.

The paper leaves low-level control out of scope: its model plans end-effector positions, and a
controller tracks them. Here that controller is saturated proportional tracking on top of
robosuite's operational-space controller, whose delta actions move the OSC goal by
``action * 0.05`` m (position) and ``action * 0.5`` rad (axis-angle) per control step:

.. math:: a_{0:3} = \operatorname{sat}\big(k_p (p_{t+h} - p) / 0.05\big), \qquad
          a_{3:6} = \operatorname{sat}\big(k_R \log(R^* R^\top) / 0.5\big)

with :math:`p` the end-effector position, :math:`p_{t+h}` the waypoint ``lookahead`` steps
ahead, :math:`R^*` the orientation held fixed for the episode, and ``sat`` scaling a vector
down so that its largest component is ``max_action`` (which keeps its direction).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Literal

import numpy as np

from ..checks import check_int, check_number
from .rotations import quat_multiply, rotation_error, yaw_quat

__all__ = [
    "POSITION_SCALE",
    "ROTATION_SCALE",
    "TRACKER_MODES",
    "TrackerConfig",
    "WaypointTracker",
    "tracking_action",
]

#: Metres of OSC goal motion per unit of position action (robosuite's OSC_POSE ``output_max``).
POSITION_SCALE = 0.05
#: Radians of OSC goal rotation per unit of rotation action.
ROTATION_SCALE = 0.5
#: How the gripper is commanded (:class:`WaypointTracker`).
TRACKER_MODES = ("privileged", "learned", "timed")


@dataclass(frozen=True)
class TrackerConfig:
    """Gains and the privileged grasp rule of :class:`WaypointTracker`.

    Args:
        gain: Position gain :math:`k_p`; 1.0 asks the OSC goal to jump onto the waypoint in one
            step. Above 1 compensates the OSC's lag behind its goal.
        orientation_gain: Rotation gain :math:`k_R`.
        max_action: Saturation of the position and rotation channels, in ``(0, 1]``.
        lookahead: Steps ahead of the current one whose waypoint is the target.
        grasp_distance: ``"privileged"`` mode closes the gripper once the end-effector is
            within this distance (metres) of the cube's centre. 2 cm matches the grasp's
            lateral tolerance (~15-17 mm): a plan that ends at the rectangle's centre, blind to
            the cube, then lifts it in ~70% of episodes.
        close_steps: Steps the gripper is given to close, still following the plan, before
            lifting.
        lift_height: How far (metres) ``"privileged"`` mode lifts after closing.
        stall_steps: ``"learned"`` mode's rule for a closing point out of reach: once the hand
            is at the closing point's step of the plan, if it has come no closer to that point
            by ``stall_distance`` over the last ``stall_steps`` steps, it closes where it is.
            The wait is then bounded (by ``stall_steps`` per ``stall_distance`` of the distance
            it started from). 0 turns the rule off: the tracker waits until the hand is
            within ``grasp_distance``, however long that takes (a plan that closes inside the
            table then never closes).
        stall_distance: Metres of progress that count as coming closer.

    Example:
        A target 1 cm ahead of the hand in x (the orientation on target) asks for
        ``gain * 0.01 / 0.05`` of the x action; 5 cm ahead asks for 2, saturated at
        ``max_action``.

        >>> import numpy as np
        >>> from stablenode_policy import TrackerConfig
        >>> from stablenode_policy.lift.tracker import tracking_action
        >>> q, config = np.array([0, 0, 0, 1.0]), TrackerConfig(gain=2.0, max_action=0.5)
        >>> tracking_action(np.zeros(3), q, np.array([0.01, 0, 0]), q, -1.0, config)
        array([ 0.4,  0. ,  0. ,  0. ,  0. ,  0. , -1. ], dtype=float32)
        >>> float(tracking_action(np.zeros(3), q, np.array([0.05, 0, 0]), q, -1.0, config)[0])
        0.5
    """

    gain: float = 3.0
    orientation_gain: float = 1.0
    max_action: float = 1.0
    lookahead: int = 1
    grasp_distance: float = 0.02
    close_steps: int = 8
    lift_height: float = 0.1
    stall_steps: int = 10
    stall_distance: float = 0.001

    def __post_init__(self) -> None:
        for name in ("gain", "orientation_gain", "grasp_distance", "lift_height", "stall_distance"):
            check_number(name, getattr(self, name), 0, strict=True, finite=True)
        check_number("max_action", self.max_action, 0, 1, strict=True)
        for name in ("lookahead", "close_steps", "stall_steps"):
            object.__setattr__(self, name, check_int(name, getattr(self, name), 0))


def _saturate(v: np.ndarray, limit: float) -> np.ndarray:
    peak = np.max(np.abs(v))
    return v * (limit / peak) if peak > limit else v


def tracking_action(
    eef_pos: np.ndarray,
    eef_quat: np.ndarray,
    target_pos: np.ndarray,
    target_quat: np.ndarray,
    gripper: float,
    config: TrackerConfig,
) -> np.ndarray:
    """One OSC_POSE action towards a target pose (the module's control law).

    Args:
        eef_pos: End-effector position, world frame, shape ``(3,)``.
        eef_quat: End-effector orientation, xyzw, shape ``(4,)``.
        target_pos: Target position, shape ``(3,)``.
        target_quat: Target orientation, xyzw, shape ``(4,)``.
        gripper: Gripper command in ``[-1, 1]`` (-1 open, +1 close).
        config: Gains and saturation.

    Returns:
        float32 action with shape ``(7,)``, every entry in ``[-1, 1]``.
    """
    action = np.empty(7, dtype=np.float32)
    position = config.gain * (np.asarray(target_pos) - np.asarray(eef_pos)) / POSITION_SCALE
    action[0:3] = _saturate(position, config.max_action)
    rotation = config.orientation_gain * rotation_error(target_quat, eef_quat) / ROTATION_SCALE
    action[3:6] = _saturate(rotation, config.max_action)
    action[6] = np.clip(gripper, -1.0, 1.0)
    return action


def _obs_array(obs: Mapping[str, np.ndarray], key: str, size: int) -> np.ndarray:
    if key not in obs:
        raise ValueError(f"obs must contain {key!r}, got keys {sorted(obs)}")
    value = np.asarray(obs[key], dtype=np.float64)
    if value.shape != (size,) or not np.isfinite(value).all():
        raise ValueError(f"obs[{key!r}] must be finite with shape ({size},), got {value!r}")
    return value


class WaypointTracker:
    r"""Tracks a planned end-effector path with OSC_POSE actions, orientation held fixed.

    ``reset(waypoints, gripper)`` loads a plan for one episode; each call
    ``tracker(obs) -> action`` advances one control step. The held orientation is the
    end-effector's at the first call after ``reset`` (or the one given to ``reset``).

    Gripper modes:
        ``"privileged"`` (the paper's): the gripper stays open while the path is tracked; once
        the end-effector is within ``grasp_distance`` of ``obs["cube_pos"]`` (the cube's
        position read from the simulator) the gripper closes while the path is still
        followed for ``close_steps`` steps, then the hand lifts straight up by
        ``lift_height`` from where it is. A plan's gripper channel is ignored.
        ``"learned"`` (image-only): the same rule with the plan's own closing point, the first
        waypoint whose gripper channel is positive, in place of the cube. The path is followed
        up to that point, and the tracker waits there until the end-effector is within
        ``grasp_distance`` of it (a plan learned with a time-free loss may run ahead of the
        arm), or, with ``stall_steps``, until it stops coming closer; the gripper closes and
        holds that point for ``close_steps`` steps, then the rest of the plan is followed
        from there with its gripper channel. A plan that never
        closes is followed in time. Only the end-effector pose is read.
        ``"timed"``: the gripper follows the plan's channel in time, ``gripper[t]`` at step
        ``t`` (a scripted plan whose timing is exact); only the end-effector pose is read.

        In every mode, after the plan's last step the tracker holds its last waypoint.

    Args:
        mode: ``"privileged"``, ``"learned"`` or ``"timed"``.
        config: Gains and the grasp rule.
    """

    def __init__(
        self,
        mode: Literal["privileged", "learned", "timed"] = "privileged",
        config: TrackerConfig | None = None,
    ) -> None:
        if mode not in TRACKER_MODES:
            raise ValueError(f"mode must be one of {TRACKER_MODES}, got {mode!r}")
        self.mode = mode
        self.config = config or TrackerConfig()
        self._waypoints: np.ndarray | None = None
        self._gripper: np.ndarray | None = None
        self._yaw: np.ndarray | None = None
        self._orientation: np.ndarray | None = None
        self._t = 0
        self._phase = "track"
        self._hold: np.ndarray | None = None
        self._closing = 0
        self._resume = 0
        self._distances: list[float] = []

    def reset(
        self,
        waypoints: np.ndarray,
        gripper: np.ndarray | None = None,
        orientation: np.ndarray | None = None,
        yaw: np.ndarray | None = None,
    ) -> None:
        """Starts an episode on a new plan.

        Args:
            waypoints: End-effector positions at control-step times, world frame, metres,
                shape ``(T, 3)``; ``waypoints[0]`` is the position at the reset step.
            gripper: Planned gripper channel in ``[-1, 1]``, shape ``(T,)``; required in
                ``"learned"`` and ``"timed"`` mode.
            orientation: xyzw quaternion to hold, shape ``(4,)``; default: the end-effector's
                orientation at the first call.
            yaw: The plan's heading channel, radians about the world's vertical from
                ``orientation``, shape ``(T,)``: the hand is turned by ``yaw[i]`` when it
                steers to waypoint ``i``. Default: the orientation is held.
        """
        self.set_plan(waypoints, gripper, yaw)
        if orientation is not None:
            orientation = np.asarray(orientation, dtype=np.float64)
            if orientation.shape != (4,) or not np.isfinite(orientation).all():
                raise ValueError(
                    f"orientation must be a finite xyzw quaternion of shape (4,), got "
                    f"{orientation!r}"
                )
            orientation = orientation / np.linalg.norm(orientation)
        self._orientation = orientation
        self._t = 0
        self._phase = "track"
        self._hold = None
        self._closing = 0
        self._resume = 0
        self._distances = []

    def set_plan(
        self,
        waypoints: np.ndarray,
        gripper: np.ndarray | None = None,
        yaw: np.ndarray | None = None,
    ) -> None:
        """Replaces the plan mid-episode, keeping the step count and the grasp phase.

        Shapes as in :meth:`reset`; a replanning policy calls this every step.
        """
        waypoints = np.asarray(waypoints, dtype=np.float64)
        if waypoints.ndim != 2 or waypoints.shape[1] != 3 or len(waypoints) == 0:
            raise ValueError(f"waypoints must have shape (T, 3), T >= 1, got {waypoints.shape}")
        if not np.isfinite(waypoints).all():
            raise ValueError("waypoints must be finite, got NaN or inf")
        if gripper is not None:
            gripper = np.asarray(gripper, dtype=np.float64)
            if gripper.shape != (len(waypoints),):
                raise ValueError(
                    f"gripper must have shape (T,) = ({len(waypoints)},) to match waypoints, "
                    f"got {gripper.shape}"
                )
            if not (np.isfinite(gripper).all() and np.all(np.abs(gripper) <= 1)):
                raise ValueError("gripper must hold finite values in [-1, 1]")
        elif self.mode != "privileged":
            raise ValueError(f"gripper is required in {self.mode!r} mode, got None")
        if yaw is not None:
            yaw = np.asarray(yaw, dtype=np.float64)
            if yaw.shape != (len(waypoints),) or not np.isfinite(yaw).all():
                raise ValueError(
                    f"yaw must be finite with shape (T,) = ({len(waypoints)},), got {yaw.shape}"
                )
            if self.mode == "privileged":
                raise ValueError("yaw needs a plan-following mode ('learned' or 'timed')")
        self._waypoints = waypoints
        self._gripper = gripper
        self._yaw = yaw
        closing = () if gripper is None else np.flatnonzero(gripper > 0)
        self._close_index = int(closing[0]) if len(closing) else None

    @property
    def waypoints(self) -> np.ndarray | None:
        """The plan's positions, shape ``(T, 3)``."""
        return self._waypoints

    @property
    def gripper(self) -> np.ndarray | None:
        """The plan's gripper channel, shape ``(T,)``, or ``None``."""
        return self._gripper

    @property
    def yaw(self) -> np.ndarray | None:
        """The plan's heading channel, shape ``(T,)``, or ``None``."""
        return self._yaw

    @property
    def phase(self) -> str:
        """``"track"``, then in ``"privileged"`` and ``"learned"`` mode ``"close"`` and
        ``"lift"``."""
        return self._phase

    @property
    def closing_index(self) -> int | None:
        """The plan's closing step, its first waypoint with a positive gripper channel
        (``"learned"`` and ``"timed"`` plans), or ``None``."""
        return self._close_index

    @property
    def orientation(self) -> np.ndarray | None:
        """The xyzw quaternion held, or ``None`` before the first call after :meth:`reset`."""
        return None if self._orientation is None else self._orientation.copy()

    @property
    def step_count(self) -> int:
        """Calls since the last :meth:`reset`."""
        return self._t

    def __call__(self, obs: Mapping[str, np.ndarray]) -> np.ndarray:
        """The action for this step.

        Args:
            obs: Needs ``robot0_eef_pos`` ``(3,)`` and ``robot0_eef_quat`` ``(4,)``; in
                ``"privileged"`` mode also ``cube_pos`` ``(3,)``.

        Returns:
            float32 OSC_POSE action with shape ``(7,)``.
        """
        if self._waypoints is None:
            raise RuntimeError("WaypointTracker.reset(waypoints) must be called before use")
        eef_pos = _obs_array(obs, "robot0_eef_pos", 3)
        eef_quat = _obs_array(obs, "robot0_eef_quat", 4)
        if self._orientation is None:
            self._orientation = eef_quat / np.linalg.norm(eef_quat)
        last = len(self._waypoints) - 1
        index = min(self._t + self.config.lookahead, last)
        target = self._waypoints[index]
        if self.mode == "privileged":
            target, gripper = self._grasp_rule(eef_pos, target, _obs_array(obs, "cube_pos", 3))
        elif self.mode == "learned" and self._close_index is not None:
            index, gripper = self._closing_point_rule(eef_pos)
            target = self._waypoints[index]
        else:
            gripper = float(self._gripper[min(self._t, last)])
        self._t += 1
        orientation = self._orientation
        if self._yaw is not None:  # the plan's heading at the waypoint steered to
            orientation = quat_multiply(yaw_quat(self._yaw[index]), orientation)
        return tracking_action(eef_pos, eef_quat, target, orientation, gripper, self.config)

    def _closing_point_rule(self, eef_pos: np.ndarray) -> tuple[int, float]:
        """The waypoint steered to (its index) and the gripper command."""
        k, last, ahead = self._close_index, len(self._waypoints) - 1, self.config.lookahead
        point = self._waypoints[k]
        if self._phase == "track":
            distance = float(np.linalg.norm(eef_pos - point))
            if self._t < k or (
                distance >= self.config.grasp_distance and not self._stalled(distance)
            ):
                return min(self._t + ahead, k), -1.0
            self._phase = "close"
        if self._phase == "close":
            self._closing += 1
            if self._closing <= self.config.close_steps:
                return k, 1.0
            # The rest of the plan starts from the closing point now, whatever the clock says.
            self._phase, self._resume = "lift", self._t - k
        i = self._t - self._resume
        return min(i + ahead, last), float(self._gripper[min(i, last)])

    def _stalled(self, distance: float) -> bool:
        """Whether the hand, waiting for the closing point, has stopped coming closer."""
        n = self.config.stall_steps
        if n == 0:
            return False
        self._distances.append(distance)
        if len(self._distances) <= n:
            return False
        return self._distances[-1 - n] - distance < self.config.stall_distance

    def _grasp_rule(
        self, eef_pos: np.ndarray, target: np.ndarray, cube_pos: np.ndarray
    ) -> tuple[np.ndarray, float]:
        if self._phase == "track":
            if np.linalg.norm(eef_pos - cube_pos) >= self.config.grasp_distance:
                return target, -1.0
            self._phase = "close"
        if self._phase == "close":
            self._closing += 1
            # Keep following the plan while the fingers close: the trigger can fire up to
            # grasp_distance above the cube, and the plan finishes the descent (holding the
            # trigger point instead drops success at 3 cm from 100% to 30% on exact plans).
            if self._closing <= self.config.close_steps:
                return target, 1.0
            self._phase, self._hold = "lift", eef_pos.copy()
        return self._hold + np.array([0.0, 0.0, self.config.lift_height]), 1.0
