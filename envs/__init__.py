"""Headless robosuite Lift as a Gymnasium env (the OSC waypoint tracker that drives it is the
task layer's, :mod:`stablenode_policy.lift.tracker`).

robosuite itself is imported only when an env is built, so importing this package is cheap;
it registers the envs with Gymnasium (``StableNODE/Lift-v0``).
Importing it chooses MuJoCo's headless OpenGL backend (:mod:`.gl`) unless ``MUJOCO_GL`` is set.
"""

from .gl import choose_headless_gl, require_headless_gl

choose_headless_gl()

from stablenode_policy.registration import register_envs  # noqa: E402

from .lift import (  # noqa: E402
    STATE_KEYS,
    TABLE_HEIGHT,
    LiftConfig,
    LiftEnv,
    make_lift_env,
    render_frame,
)

register_envs()

__all__ = [
    "STATE_KEYS",
    "TABLE_HEIGHT",
    "LiftConfig",
    "LiftEnv",
    "make_lift_env",
    "choose_headless_gl",
    "render_frame",
    "require_headless_gl",
]
