"""Headless robosuite Lift as a Gymnasium env (the OSC waypoint tracker that drives it is the
task layer's, :mod:`stablenode_policy.lift.tracker`).

robosuite itself is imported only when an env is built, so importing this package is cheap.
"""

from .lift import STATE_KEYS, TABLE_HEIGHT, LiftConfig, LiftEnv, make_lift_env, render_frame

__all__ = [
    "STATE_KEYS",
    "TABLE_HEIGHT",
    "LiftConfig",
    "LiftEnv",
    "make_lift_env",
    "render_frame",
]
