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

Why one module: the env and its scene in one place (configuration, reset, stepping, rendering,
the camera's projection, pushes): the only code that touches robosuite's Lift.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import gymnasium as gym
import numpy as np

from stablenode_policy.checks import SetupError, check_int, check_number

__all__ = [
    "SimulatorBuildError",
    "TESTED_SIMULATOR",
    "LiftConfig",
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

#: The simulator versions the package is tested with (constraints.txt) and the mujoco range
#: robosuite 1.5.2 was measured to work with (pyproject.toml says which failed and how).
TESTED_SIMULATOR = {"robosuite": "1.5.2", "mujoco": "3.3.7", "mujoco range": ">=3.3,<3.10"}


class SimulatorBuildError(SetupError):
    """robosuite could not build the scene with the simulator versions installed here: a
    pairing nobody tested. The message names the versions found and the tested ones."""


def _simulator_error(error: BaseException) -> SimulatorBuildError:
    import mujoco
    import robosuite

    tested = ", ".join(f"{k} {v}" for k, v in TESTED_SIMULATOR.items())
    return SimulatorBuildError(
        f"robosuite {robosuite.__version__} could not build Lift with mujoco "
        f"{mujoco.__version__} ({type(error).__name__}: {str(error)[:200] or 'no message'}); "
        f"tested: {tested}. Install a tested pairing, e.g. pip install 'mujoco>=3.3,<3.10'"
    )


#: World-frame height of the table top (robosuite's ``Lift.table_offset``), metres.
TABLE_HEIGHT = 0.8

#: Low-dimensional observation keys, all float64, with their shapes.
#: What :class:`LiftEnv` puts in ``agentview_image`` after the reset step.
LATER_FRAMES = ("repeat", "zeros", "live")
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
        # Stored as Python ints, NumPy ones too: collect writes the config into JSON env_args.
        object.__setattr__(self, "horizon", check_int("horizon", self.horizon, 1))
        object.__setattr__(self, "image_size", check_int("image_size", self.image_size, 8, 1024))
        check_number("control_freq", self.control_freq, 0, strict=True)
        if self.later_frames not in LATER_FRAMES:
            raise ValueError(
                f"later_frames must be one of {LATER_FRAMES}, got {self.later_frames!r}"
            )
        object.__setattr__(self, "frame_every", check_int("frame_every", self.frame_every, 1))
        if self.scene_seed is not None:
            seed = check_int("scene_seed", self.scene_seed, what="an int or None")
            object.__setattr__(self, "scene_seed", seed)

    def replace(self, **changes: Any) -> LiftConfig:
        """A copy with ``changes`` applied; an unknown field is a ``TypeError`` naming it."""
        unknown = sorted(set(changes) - {f.name for f in dataclasses.fields(self)})
        if unknown:
            fields = ", ".join(f.name for f in dataclasses.fields(self))
            raise TypeError(f"unknown LiftConfig option(s) {unknown}; expected some of: {fields}")
        return dataclasses.replace(self, **changes)

    def env_kwargs(self) -> dict[str, Any]:
        """Keyword arguments of ``robosuite.make("Lift", ...)`` for this scene, JSON-safe.

        The cube rectangle is not among them (robosuite takes it as a sampler object, which
        has no JSON form); :func:`make_lift_env` installs it.
        """
        from robosuite import load_composite_controller_config

        return {
            "robots": ["Panda"],
            # robosuite's default composite controller for the Panda: BASIC with an OSC_POSE arm.
            "controller_configs": load_composite_controller_config(robot="Panda"),
            "control_freq": self.control_freq,
            "horizon": self.horizon,
            "ignore_done": True,
            "hard_reset": self.hard_reset,
            "has_renderer": False,
            "has_offscreen_renderer": True,
            # Frames are rendered on demand (render_frame), never as per-step observations.
            "use_camera_obs": False,
            "use_object_obs": True,
            "reward_shaping": False,
            "camera_names": [self.camera],
            "camera_heights": self.image_size,
            "camera_widths": self.image_size,
            "camera_depths": False,
            # "mujoco" lets a hard reset free the old simulation and its GL context.
            "renderer": "mujoco",
        }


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
        raise _simulator_error(e) from e
    seed_episode_rng(env, rng)
    # robosuite hides its debugging sites (the gripper's green aiming line) only in reset();
    # hide them now so that a frame rendered before the first reset is a clean one too.
    env.visualize(vis_settings={vis: False for vis in env._visualizations})
    return env


def seed_episode_rng(sim_env: Any, rng: np.random.Generator) -> None:
    """Makes ``rng`` the one generator behind robosuite's per-reset randomness.

    robosuite draws the arm's start-pose noise (and, on hard resets, the cube's size) from
    ``env.rng`` but the cube placement from the sampler's own generator; sharing one makes a
    seeded reset reproducible.
    """
    sim_env.rng = rng
    sim_env.placement_initializer.rng = rng


def _make_gl_current(sim_env: Any) -> None:
    # robosuite renders into, and frees GL resources of, whichever GL context is current; with
    # several envs in one process (a second env, Gymnasium's check_env) that is the last one
    # built, and frames come out as noise. Every render and free goes through here first.
    sim = getattr(sim_env, "sim", None)
    context = None if sim is None else sim._render_context_offscreen
    if context is not None:
        context.gl_ctx.make_current()


def close_sim_env(sim_env: Any) -> None:
    """Closes a robosuite env without corrupting other envs' renderers in this process."""
    _make_gl_current(sim_env)
    sim_env.close()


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


def render_frame(sim_env: Any, camera: str = "agentview", size: int = 84) -> np.ndarray:
    """Renders the current scene of a robosuite env, upright.

    Args:
        sim_env: A robosuite env with an offscreen renderer (:func:`make_lift_env`).
        camera: Camera name.
        size: Side of the square frame, pixels.

    Returns:
        uint8 RGB frame with shape ``(size, size, 3)``, row 0 at the top (robomimic's
        orientation).
    """
    _make_gl_current(sim_env)
    frame = sim_env.sim.render(camera_name=camera, width=size, height=size)
    return np.ascontiguousarray(frame[::-1])


class LiftEnv(gym.Env):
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
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(
        self,
        config: LiftConfig | None = None,
        render_mode: str | None = None,
        render_size: int | None = None,
        **changes: Any,
    ) -> None:
        self.config = (config or LiftConfig()).replace(**changes)
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        self.render_size = self.config.image_size
        if render_size is not None:
            self.render_size = check_int("render_size", render_size, 8, 4096)
        self.metadata = {**self.metadata, "render_fps": self.config.control_freq}
        size = self.config.image_size
        self.observation_space = gym.spaces.Dict(
            {
                "agentview_image": gym.spaces.Box(0, 255, (size, size, 3), np.uint8),
                **{
                    key: gym.spaces.Box(-np.inf, np.inf, shape, np.float64)
                    for key, shape in STATE_KEYS.items()
                },
            }
        )
        self.action_space = gym.spaces.Box(-1.0, 1.0, (7,), np.float32)
        self.sim_env = make_lift_env(self.config)
        self._frame = np.zeros((size, size, 3), np.uint8)
        self._live = self._frame
        self._steps = 0

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        super().reset(seed=seed)
        if options:
            raise ValueError(f"LiftEnv.reset takes no options, got {options!r}")
        seed_episode_rng(self.sim_env, self.np_random)
        if self.config.hard_reset:
            _make_gl_current(self.sim_env)  # a hard reset frees this env's GL resources
        raw = self.sim_env.reset()
        self._steps = 0
        self._frame = render_frame(self.sim_env, self.config.camera, self.config.image_size)
        self._live = self._frame
        return self._observation(raw, self._frame.copy()), {"is_success": False}

    def step(
        self, action: np.ndarray
    ) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (7,) or not np.isfinite(action).all():
            raise ValueError(f"action must be a finite array of shape (7,), got {action!r}")
        raw, reward, _, _ = self.sim_env.step(action)
        self._steps += 1
        success = bool(self.sim_env._check_success())
        later = self.config.later_frames
        if later == "live" and self._steps % self.config.frame_every == 0:
            self._live = render_frame(self.sim_env, self.config.camera, self.config.image_size)
            frame = self._live.copy()
        elif later != "zeros":
            frame = self._live.copy()  # the reset frame, or the last live one
        else:
            frame = np.zeros_like(self._frame)
        truncated = self._steps >= self.config.horizon
        return (
            self._observation(raw, frame),
            float(reward),
            success,
            truncated,
            {"is_success": success},
        )

    def push_cube(self, dx: float, dy: float) -> np.ndarray:
        """Moves the cube by ``(dx, dy)`` metres on the table (:func:`push_cube`); returns its
        new centre, shape ``(3,)``. The frame in later observations is not changed
        (``later_frames`` decides that); ``cube_pos`` shows the new position from the next
        step on."""
        return push_cube(self.sim_env, dx, dy)

    def render(self) -> np.ndarray | None:
        """The current scene as an upright uint8 ``(R, R, 3)`` frame (``R = render_size``), in
        ``"rgb_array"`` mode."""
        if self.render_mode != "rgb_array":
            return None
        return render_frame(self.sim_env, self.config.camera, self.render_size)

    def close(self) -> None:
        if getattr(self, "sim_env", None) is not None:
            close_sim_env(self.sim_env)
            self.sim_env = None

    @property
    def first_frame(self) -> np.ndarray:
        """The frame rendered at the last reset, uint8 ``(S, S, 3)`` (a copy)."""
        return self._frame.copy()

    @staticmethod
    def _observation(raw: dict[str, np.ndarray], frame: np.ndarray) -> dict[str, np.ndarray]:
        obs = {"agentview_image": frame}
        for key in STATE_KEYS:
            obs[key] = np.array(raw[key], dtype=np.float64)
        return obs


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
