"""What every robosuite scene of this package shares: the simulator versions it is tested
with, building and seeding a scene, rendering its frames headless, the shared fields of a scene
config, and :class:`FrameEnv`, the Gymnasium contract of one RGB frame per episode with OSC_POSE
actions and robosuite's own success test. :mod:`.lift` (Lift) and :mod:`.tasks` (Can, Square)
build on it.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import gymnasium as gym
import numpy as np

from stablenode_policy.checks import SetupError, check_int, check_number
from stablenode_policy.lift.wrist import WRIST_CAMERA, WRIST_IMAGE

__all__ = [
    "LATER_FRAMES",
    "TESTED_SIMULATOR",
    "FrameEnv",
    "SimulatorBuildError",
    "check_scene_fields",
    "close_sim_env",
    "render_frame",
    "replace_fields",
    "robosuite_kwargs",
    "seed_episode_rng",
]

#: The simulator versions the package is tested with (constraints.txt) and the mujoco range
#: robosuite 1.5.2 was measured to work with (pyproject.toml says which failed and how).
TESTED_SIMULATOR = {"robosuite": "1.5.2", "mujoco": "3.3.7", "mujoco range": ">=3.3,<3.10"}


class SimulatorBuildError(SetupError):
    """robosuite could not build the scene with the simulator versions installed here: a
    pairing nobody tested. The message names the versions found and the tested ones."""


def simulator_error(error: BaseException, task: str = "Lift") -> SimulatorBuildError:
    import mujoco
    import robosuite

    tested = ", ".join(f"{k} {v}" for k, v in TESTED_SIMULATOR.items())
    return SimulatorBuildError(
        f"robosuite {robosuite.__version__} could not build {task} with mujoco "
        f"{mujoco.__version__} ({type(error).__name__}: {str(error)[:200] or 'no message'}); "
        f"tested: {tested}. Install a tested pairing, e.g. pip install 'mujoco>=3.3,<3.10'"
    )


#: What a :class:`FrameEnv` puts in ``agentview_image`` after the reset step.
LATER_FRAMES = ("repeat", "zeros", "live")


def check_scene_fields(config: Any) -> None:
    """Checks (and stores as Python numbers) the fields every scene config shares: ``horizon``,
    ``image_size``, ``control_freq``, ``later_frames``, ``frame_every``, ``scene_seed``."""
    # Stored as Python ints, NumPy ones too: collect writes the config into JSON env_args.
    object.__setattr__(config, "horizon", check_int("horizon", config.horizon, 1))
    object.__setattr__(config, "image_size", check_int("image_size", config.image_size, 8, 1024))
    check_number("control_freq", config.control_freq, 0, strict=True)
    if config.later_frames not in LATER_FRAMES:
        raise ValueError(f"later_frames must be one of {LATER_FRAMES}, got {config.later_frames!r}")
    object.__setattr__(config, "frame_every", check_int("frame_every", config.frame_every, 1))
    if config.scene_seed is not None:
        seed = check_int("scene_seed", config.scene_seed, what="an int or None")
        object.__setattr__(config, "scene_seed", seed)


def replace_fields(config: Any, changes: dict[str, Any]) -> Any:
    """``dataclasses.replace`` for a scene config; an unknown field is a ``TypeError`` naming
    it and the fields there are."""
    unknown = sorted(set(changes) - {f.name for f in dataclasses.fields(config)})
    if unknown:
        fields = ", ".join(f.name for f in dataclasses.fields(config))
        name = type(config).__name__
        raise TypeError(f"unknown {name} option(s) {unknown}; expected some of: {fields}")
    return dataclasses.replace(config, **changes)


def robosuite_kwargs(config: Any) -> dict[str, Any]:
    """The keyword arguments of ``robosuite.make`` that every scene here shares, JSON-safe: the
    Panda with robosuite's default composite controller (an ``OSC_POSE`` arm), offscreen
    rendering only, object observations, sparse reward."""
    from robosuite import load_composite_controller_config

    return {
        "robots": ["Panda"],
        # robosuite's default composite controller for the Panda: BASIC with an OSC_POSE arm.
        "controller_configs": load_composite_controller_config(robot="Panda"),
        "control_freq": config.control_freq,
        "horizon": config.horizon,
        "ignore_done": True,
        "hard_reset": config.hard_reset,
        "has_renderer": False,
        "has_offscreen_renderer": True,
        # Frames are rendered on demand (render_frame), never as per-step observations.
        "use_camera_obs": False,
        "use_object_obs": True,
        "reward_shaping": False,
        "camera_names": [config.camera],
        "camera_heights": config.image_size,
        "camera_widths": config.image_size,
        "camera_depths": False,
        # "mujoco" lets a hard reset free the old simulation and its GL context.
        "renderer": "mujoco",
    }


def seed_episode_rng(sim_env: Any, rng: np.random.Generator) -> None:
    """Makes ``rng`` the one generator behind robosuite's per-reset randomness.

    robosuite draws the arm's start-pose noise (and, on hard resets, the cube's size) from
    ``env.rng`` but the cube placement from the sampler's own generator; sharing one makes a
    seeded reset reproducible.
    """
    sim_env.rng = rng
    sampler = sim_env.placement_initializer
    sampler.rng = rng
    for sub in getattr(sampler, "samplers", {}).values():  # a composite's (Can, Square)
        sub.rng = rng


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


class FrameEnv(gym.Env):
    """A robosuite scene as a Gymnasium env with one RGB frame per episode: the contract every
    env of this package keeps (:class:`LiftEnv`, :class:`~stablenode_policy.envs.tasks.TaskEnv`).

    A subclass names its low-dimensional observations (``state_keys``, float64 arrays read
    from robosuite's observation under ``raw_keys``) and builds its robosuite env
    (:meth:`_build`). The frame is rendered once, at reset; later steps repeat it, hold zeros
    or render a live frame (``config.later_frames``). Actions are the 7 OSC_POSE deltas; the
    reward is 1.0 on a step that ends in robosuite's own success check, else 0.0;
    ``terminated`` on success, ``truncated`` from the ``horizon``-th step on.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}
    #: Observation key -> shape, beyond ``agentview_image``.
    state_keys: dict[str, tuple[int, ...]] = {}
    #: Observation key -> robosuite's key for it (a key missing here is robosuite's own).
    raw_keys: dict[str, str] = {}

    def __init__(self, config: Any, render_mode: str | None, render_size: int | None) -> None:
        self.config = config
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
                    for key, shape in self.state_keys.items()
                },
            }
        )
        # A scene config with ``wrist_every`` (the tasks') may add the wrist camera's frame.
        self.wrist_every = int(getattr(self.config, "wrist_every", 0))
        if self.wrist_every:
            image = gym.spaces.Box(0, 255, (size, size, 3), np.uint8)
            self.observation_space = gym.spaces.Dict({**self.observation_space, WRIST_IMAGE: image})
        self.action_space = gym.spaces.Box(-1.0, 1.0, (7,), np.float32)
        self.sim_env = self._build(self.config)
        self._frame = np.zeros((size, size, 3), np.uint8)
        self._live = self._frame
        self._wrist = self._frame
        self._steps = 0

    def _build(self, config: Any) -> Any:
        """The robosuite env of ``config``."""
        raise NotImplementedError

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        super().reset(seed=seed)
        if options:
            raise ValueError(f"{type(self).__name__}.reset takes no options, got {options!r}")
        seed_episode_rng(self.sim_env, self.np_random)
        if self.config.hard_reset:
            _make_gl_current(self.sim_env)  # a hard reset frees this env's GL resources
        raw = self.sim_env.reset()
        self._steps = 0
        self._frame = render_frame(self.sim_env, self.config.camera, self.config.image_size)
        self._live = self._frame
        if self.wrist_every:
            self._wrist = render_frame(self.sim_env, WRIST_CAMERA, self.config.image_size)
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
        if self.wrist_every and self._steps % self.wrist_every == 0:
            self._wrist = render_frame(self.sim_env, WRIST_CAMERA, self.config.image_size)
        truncated = self._steps >= self.config.horizon
        return (
            self._observation(raw, frame),
            float(reward),
            success,
            truncated,
            {"is_success": success},
        )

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

    def _observation(self, raw: dict[str, np.ndarray], frame: np.ndarray) -> dict[str, np.ndarray]:
        obs = {"agentview_image": frame}
        if self.wrist_every:
            obs[WRIST_IMAGE] = self._wrist.copy()
        for key in self.state_keys:
            obs[key] = np.array(raw[self.raw_keys.get(key, key)], dtype=np.float64)
        return obs
