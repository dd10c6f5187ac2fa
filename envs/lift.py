r"""The paper's picking task: robosuite's ``Lift`` scene, headless, as a Gymnasium env.

A Franka Panda on a table, a red cube of half-size 20-22 mm placed uniformly at random in a
rectangle on the table, the arm driven by robosuite's operational-space controller
(``OSC_POSE``, delta actions). The paper feeds its model one 84x84 RGB image of the initial
scene, so the env renders exactly one ``agentview`` frame per episode, at reset; stepping never
renders (a rendered step costs ~45 ms against ~7 ms without).

Cube rectangle. The paper samples the cube "within a 0.03 by 0.02 rectangle" and places four
of its five attractors at :math:`(\pm 0.025, \pm 0.015)`. We read the two numbers as half-widths,
:math:`x \in [-0.03, 0.03]`, :math:`y \in [-0.02, 0.02]` (world frame, metres, relative to the
table centre), the only reading under which those attractors lie near the rectangle's edges.

Frames. MuJoCo's offscreen buffer is bottom-up, so robosuite's raw renders are upside down;
every frame here is flipped to the upright orientation robomimic stores in its datasets.

Resets. robosuite's hard reset rebuilds the whole MuJoCo model (0.17-1.3 s) and re-samples the
cube's size. The env uses the soft reset instead (``sim.reset`` then re-placing the robot and
the cube, ~3 ms), which keeps the scene, including the cube's size, fixed for the env's life;
the size is drawn once at construction from ``LiftConfig.scene_seed``. ``hard_reset=True``
restores robosuite's per-episode size draw.

The cube spawns 1 cm above the table and drops during the first control step, so the
``cube_pos`` of a reset observation (and the reset frame) shows it 1 cm above its resting height,
exactly as in robomimic's datasets.

References:
    Zhu et al., "robosuite: A Modular Simulation Framework and Benchmark for Robot Learning",
    2020. Mandlekar et al., "What Matters in Learning from Offline Human Demonstrations for
    Robot Manipulation" (robomimic), 2021.

What every scene shares (building, seeding, rendering, the env contract) is in :mod:`.scene`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from stablenode_policy.checks import check_number

from .scene import (
    LATER_FRAMES,
    TESTED_SIMULATOR,
    FrameEnv,
    SimulatorBuildError,
    check_scene_fields,
    close_sim_env,
    render_frame,
    replace_fields,
    robosuite_kwargs,
    seed_episode_rng,
    simulator_error,
)

__all__ = [
    "SimulatorBuildError",
    "TESTED_SIMULATOR",
    "LiftConfig",
    "FrameEnv",
    "LiftEnv",
    "make_lift_env",
    "close_sim_env",
    "render_frame",
    "camera_projection",
    "seed_episode_rng",
    "push_cube",
    "draw_push_vector",
    "LATER_FRAMES",
    "STATE_KEYS",
    "TABLE_HEIGHT",
]

#: World-frame height of the table top (robosuite's ``Lift.table_offset``), metres.
TABLE_HEIGHT = 0.8

#: Low-dimensional observation keys, all float64, with their shapes.
STATE_KEYS: dict[str, tuple[int, ...]] = {
    "robot0_eef_pos": (3,),
    "robot0_eef_quat": (4,),
    "robot0_gripper_qpos": (2,),
    "cube_pos": (3,),
}

# The table is 0.8 m square around the origin; a cube centred beyond this would hang off it.
_TABLE_HALF_EXTENT = 0.35


@dataclass(frozen=True)
class LiftConfig:
    r"""Everything that defines a Lift scene and an episode.

    Args:
        x_range: Cube centre's x range, world frame, metres (uniform). Default: the paper's
            rectangle read as half-widths (see the module docstring).
        y_range: Cube centre's y range, world frame, metres (uniform).
        yaw_range: Cube yaw range in radians (uniform), or ``None`` for robosuite's own
            draw, uniform over :math:`[0, 2\pi)`. ``(a, a)`` fixes the yaw.
        horizon: Control steps per episode; the step that reaches it is ``truncated``.
        image_size: Side of the square RGB frame, pixels.
        camera: robosuite camera that renders the frame.
        control_freq: Control steps per second, Hz.
        later_frames: What ``agentview_image`` holds after the reset step: ``"repeat"`` the
            reset frame (a policy that plans from the first frame can read it at any step),
            ``"zeros"``, or ``"live"``: a frame rendered at every step, for closed-loop
            policies (one render per step, ~40 ms at 84x84 against ~7 ms for the bare step).
        frame_every: With ``"live"``, render a new frame only after every ``frame_every``-th
            step (steps ``frame_every, 2 frame_every, ...`` after the reset) and repeat the
            last one in between: what a policy that re-plans at that rate reads, at a
            ``frame_every``-th of the rendering cost.
        hard_reset: Rebuild the MuJoCo model at every reset (new cube size, 0.17-1.3 s each)
            instead of robosuite's soft reset.
        scene_seed: Seeds the scene built at construction (the cube's size); ``None`` draws
            it from fresh entropy. Episode randomness is seeded by ``reset(seed=...)``.

    Example:
        >>> from stablenode_policy import LiftConfig
        >>> config = LiftConfig(x_range=(-0.08, 0.08))  # a wider cube rectangle
        >>> config.replace(horizon=300).horizon, config.y_range  # the rest keep their defaults
        (300, (-0.02, 0.02))
        >>> config.replace(horizn=300)
        Traceback (most recent call last):
        TypeError: unknown LiftConfig option(s) ['horizn']; expected some of: x_range, ...
    """

    x_range: tuple[float, float] = (-0.03, 0.03)
    y_range: tuple[float, float] = (-0.02, 0.02)
    yaw_range: tuple[float, float] | None = None
    horizon: int = 200
    image_size: int = 84
    camera: str = "agentview"
    control_freq: float = 20.0
    later_frames: Literal["repeat", "zeros", "live"] = "repeat"
    frame_every: int = 1
    hard_reset: bool = False
    scene_seed: int | None = 0

    def __post_init__(self) -> None:
        for name in ("x_range", "y_range"):
            lo, hi = _float_pair(name, getattr(self, name))
            if not (-_TABLE_HALF_EXTENT <= lo <= hi <= _TABLE_HALF_EXTENT):
                raise ValueError(
                    f"{name} must satisfy -{_TABLE_HALF_EXTENT} <= low <= high <= "
                    f"{_TABLE_HALF_EXTENT} (metres on the table), got {getattr(self, name)!r}"
                )
            object.__setattr__(self, name, (lo, hi))
        if self.yaw_range is not None:
            lo, hi = _float_pair("yaw_range", self.yaw_range)
            if lo > hi:
                raise ValueError(f"yaw_range must have low <= high, got {self.yaw_range!r}")
            object.__setattr__(self, "yaw_range", (lo, hi))
        check_scene_fields(self)

    def replace(self, **changes: Any) -> LiftConfig:
        """A copy with ``changes`` applied; an unknown field is a ``TypeError`` naming it."""
        return replace_fields(self, changes)

    def env_kwargs(self) -> dict[str, Any]:
        """Keyword arguments of ``robosuite.make("Lift", ...)`` for this scene, JSON-safe.

        The cube rectangle is not among them (robosuite takes it as a sampler object, which
        has no JSON form); :func:`make_lift_env` installs it.
        """
        return robosuite_kwargs(self)


def _float_pair(name: str, value: Any) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a (low, high) pair of numbers, got {value!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return lo, hi


def make_lift_env(config: LiftConfig | None = None, **changes: Any) -> Any:
    """Builds the bare robosuite ``Lift`` env for ``config``.

    Panda robot, robosuite's default composite controller with an ``OSC_POSE`` arm: 7-D delta
    actions in :math:`[-1, 1]`, ``[0:3]`` position (1.0 = 0.05 m, world axes), ``[3:6]``
    axis-angle rotation (1.0 = 0.5 rad), ``[6]`` gripper (-1 open, +1 close). No on-screen
    renderer, no camera observations; the offscreen renderer is available to
    :func:`render_frame`. robosuite's own ``horizon`` is ignored (``ignore_done``); episode
    length is :class:`LiftEnv`'s business.

    Args:
        config: The scene; default ``LiftConfig()``.
        changes: Field overrides applied to ``config``.

    Returns:
        The ``robosuite.environments.manipulation.lift.Lift`` instance. Its ``rng`` drives the
        cube placement and the arm's start-pose noise; replace it to seed an episode.

    Raises:
        SimulatorBuildError: robosuite failed to build the scene with the installed mujoco.
    """
    config = (config or LiftConfig()).replace(**changes)
    from .gl import require_headless_gl

    require_headless_gl()
    import robosuite
    from robosuite.utils.placement_samplers import UniformRandomSampler

    rng = np.random.default_rng(config.scene_seed)
    sampler = UniformRandomSampler(
        name="ObjectSampler",
        x_range=list(config.x_range),
        y_range=list(config.y_range),
        rotation=None if config.yaw_range is None else list(config.yaw_range),
        ensure_object_boundary_in_range=False,
        ensure_valid_placement=True,
        reference_pos=np.array((0.0, 0.0, TABLE_HEIGHT)),
        # robosuite's own spawn height: the cube drops 1 cm at the first step.
        z_offset=0.01,
        rng=rng,
    )
    try:
        env = robosuite.make(
            "Lift", placement_initializer=sampler, seed=config.scene_seed, **config.env_kwargs()
        )
    except (AssertionError, AttributeError, TypeError) as e:  # what untested pairings raised
        raise simulator_error(e) from e
    seed_episode_rng(env, rng)
    # robosuite hides its debugging sites (the gripper's green aiming line) only in reset();
    # hide them now so that a frame rendered before the first reset is a clean one too.
    env.visualize(vis_settings={vis: False for vis in env._visualizations})
    return env


def camera_projection(config: LiftConfig | None = None) -> Callable[[np.ndarray], np.ndarray]:
    """The calibrated camera of ``config``'s scene: world points to pixels of its frames.

    Built once from robosuite's camera matrix (intrinsics and pose, fixed for the scene), so it
    knows nothing of any episode's cube.

    Returns:
        ``project(points)``: world points ``(..., 3)`` (metres) to sub-pixel ``(column, row)``
        coordinates ``(..., 2)`` in the upright ``image_size`` frames :class:`LiftEnv` returns
        (row 0 at the top), unrounded.
    """
    from robosuite.utils.camera_utils import get_camera_transform_matrix

    config = config or LiftConfig()
    size = config.image_size
    sim_env = make_lift_env(config)
    try:
        matrix = get_camera_transform_matrix(sim_env.sim, config.camera, size, size)
    finally:
        close_sim_env(sim_env)

    def project(points: np.ndarray) -> np.ndarray:
        p = np.asarray(points, dtype=np.float64)
        h = np.concatenate([p, np.ones(p.shape[:-1] + (1,))], axis=-1) @ matrix.T
        col, row = h[..., 0] / h[..., 2], h[..., 1] / h[..., 2]
        return np.stack([col, row], axis=-1)

    return project


class LiftEnv(FrameEnv):
    r"""robosuite Lift as a Gymnasium env with one RGB frame per episode.

    Registered as ``StableNODE/Lift-v0``:
    ``gymnasium.make("stablenode_policy:StableNODE/Lift-v0", x_range=(-0.08, 0.08))``.

    Observations (a ``Dict``):
        ``agentview_image``: uint8 ``(S, S, 3)``, the frame rendered at reset, upright; later
        steps repeat it, hold zeros or render a live frame (``LiftConfig.later_frames``).
        ``robot0_eef_pos`` ``(3,)``, ``robot0_eef_quat`` ``(4,)`` (xyzw),
        ``robot0_gripper_qpos`` ``(2,)``, ``cube_pos`` ``(3,)``: float64, world frame, from
        the simulator at that step.

    Actions: ``Box(-1, 1, (7,))``, robosuite's OSC_POSE deltas (see :func:`make_lift_env`).

    Reward: sparse, 1.0 on a step that ends with the cube lifted (robosuite's success check:
    cube centre more than 4 cm above the table top), else 0.0. ``terminated`` on success,
    ``truncated`` from the ``horizon``-th step on (both flags may be set on that step).
    ``info["is_success"]`` is the success check.

    Args:
        config: The scene; default ``LiftConfig()``.
        render_mode: ``None`` or ``"rgb_array"`` (:meth:`render` renders the current scene,
            at the cost of one frame).
        render_size: Side of :meth:`render`'s frames, pixels; default ``image_size``.
        changes: :class:`LiftConfig` field overrides, e.g. ``horizon=300``.

    Registered with ``max_episode_steps=200`` (the default ``horizon``), so that
    ``gymnasium.make`` adds its ``TimeLimit``; with another ``horizon``, pass the same
    ``max_episode_steps`` too (``gymnasium.make(..., horizon=300, max_episode_steps=300)``):
    episodes end at the smaller of the two.

    Example:
        >>> import numpy as np
        >>> from stablenode_policy import LiftEnv
        >>> env = LiftEnv(horizon=1)  # builds the simulator: a few seconds
        >>> obs, info = env.reset(seed=0)
        >>> obs["agentview_image"].shape, obs["cube_pos"].shape
        ((84, 84, 3), (3,))
        >>> obs, reward, terminated, truncated, info = env.step(np.zeros(7))  # stay still
        >>> reward, terminated, truncated  # no lift; the horizon is reached
        (0.0, False, True)
        >>> env.close()
    """

    state_keys = STATE_KEYS

    def __init__(
        self,
        config: LiftConfig | None = None,
        render_mode: str | None = None,
        render_size: int | None = None,
        **changes: Any,
    ) -> None:
        super().__init__((config or LiftConfig()).replace(**changes), render_mode, render_size)

    def _build(self, config: LiftConfig) -> Any:
        return make_lift_env(config)

    def push_cube(self, dx: float, dy: float) -> np.ndarray:
        """Moves the cube by ``(dx, dy)`` metres on the table (:func:`push_cube`); returns its
        new centre, shape ``(3,)``. The frame in later observations is not changed
        (``later_frames`` decides that); ``cube_pos`` shows the new position from the next
        step on."""
        return push_cube(self.sim_env, dx, dy)


def push_cube(sim_env: Any, dx: float, dy: float) -> np.ndarray:
    """Moves a robosuite Lift env's cube by ``(dx, dy)`` metres on the table, at rest, between
    two steps (a perturbation for reactive policies); returns its new centre, shape ``(3,)``.

    The cube keeps its height and yaw; a push that would leave it off the table is a
    ``ValueError``.
    """
    for name, value in (("dx", dx), ("dy", dy)):
        check_number(name, value, finite=True)
    sim, joint = sim_env.sim, sim_env.cube.joints[0]
    qpos = np.array(sim.data.get_joint_qpos(joint), dtype=np.float64)
    qpos[:2] += (dx, dy)
    if np.any(np.abs(qpos[:2]) > _TABLE_HALF_EXTENT):
        raise ValueError(f"a push by ({dx}, {dy}) m would put the cube off the table")
    sim.data.set_joint_qpos(joint, qpos)
    sim.data.set_joint_qvel(joint, np.zeros(6))
    sim.forward()
    return qpos[:3].copy()


def draw_push_vector(rng: np.random.Generator, low: float, high: float) -> tuple[float, float]:
    """A push ``(dx, dy)`` in metres: direction uniform in angle, then length uniform in
    ``[low, high]``, drawn from ``rng`` in that order."""
    angle, distance = rng.uniform(0, 2 * math.pi), rng.uniform(low, high)
    return distance * math.cos(angle), distance * math.sin(angle)
