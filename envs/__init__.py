"""Headless robosuite Lift as a Gymnasium env, and the OSC waypoint tracker.

robosuite itself is imported only when an env is built, so importing this package is cheap.
"""

from .lift import STATE_KEYS, TABLE_HEIGHT, LiftConfig, LiftEnv, make_lift_env, render_frame
from .tracker import (
    POSITION_SCALE,
    ROTATION_SCALE,
    TrackerConfig,
    WaypointTracker,
    rotation_error,
    tracking_action,
)

__all__ = [
    "POSITION_SCALE",
    "ROTATION_SCALE",
    "STATE_KEYS",
    "TABLE_HEIGHT",
    "LiftConfig",
    "LiftEnv",
    "TrackerConfig",
    "WaypointTracker",
    "make_lift_env",
    "render_frame",
    "rotation_error",
    "tracking_action",
]
