r"""robomimic's next tasks after Lift, headless, with Lift's contract: robosuite's
``PickPlaceCan`` and ``NutAssemblySquare`` as Gymnasium envs with one RGB frame per episode.

- **Can** (``StableNODE/PickPlaceCan-v0``): a can placed at random in bin 1 (robosuite's own
  placement: its centre uniform over the bin's floor, any yaw); success when the can rests in
  its quadrant of bin 2 (about :math:`x \in (0.10, 0.295)`, :math:`y \in (0.28, 0.525)` m) with
  the hand away from it.
- **Square** (``StableNODE/NutAssemblySquare-v0``): a square nut on the table at a random
  position and yaw; success when it rests around the square peg (fixed at about
  :math:`(0.23, 0.10)` m), lower than 5 cm above the table, with the hand away from it.

Both keep :class:`~stablenode_policy.envs.scene.FrameEnv`'s contract: the reset frame (84x84
``agentview``, upright), OSC_POSE delta actions, robosuite's own success test as the sparse
reward. The observations are the frame, the proprio keys and the object's pose
(``object_pos``, ``object_quat``, xyzw), float64, world frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from stablenode_policy.checks import check_int

from .scene import (
    FrameEnv,
    check_scene_fields,
    replace_fields,
    robosuite_kwargs,
    seed_episode_rng,
    simulator_error,
)

__all__ = [
    "TASKS",
    "CanEnv",
    "SquareEnv",
    "Task",
    "TaskConfig",
    "TaskEnv",
    "make_task_env",
    "placement_region",
]


@dataclass(frozen=True)
class Task:
    """One robosuite task as this package runs it.

    Attributes:
        name: The package's name for it (``stablenode collect --task``).
        env_name: robosuite's environment class.
        object: The object's name in robosuite's observations (``<object>_pos``).
        horizon: Control steps per episode by default (robomimic's rollout horizon).
    """

    name: str
    env_name: str
    object: str
    horizon: int


#: The tasks beyond Lift, by name.
TASKS: dict[str, Task] = {
    "can": Task("can", "PickPlaceCan", "Can", 400),
    "square": Task("square", "NutAssemblySquare", "SquareNut", 400),
}

#: Low-dimensional observation keys of a task env, all float64, with their shapes.
STATE_KEYS: dict[str, tuple[int, ...]] = {
    "robot0_eef_pos": (3,),
    "robot0_eef_quat": (4,),
    "robot0_gripper_qpos": (2,),
    "object_pos": (3,),
    "object_quat": (4,),
}


@dataclass(frozen=True)
class TaskConfig:
    """Everything that defines a Can or Square scene and an episode.

    Attributes:
        task: ``"can"`` or ``"square"`` (:data:`TASKS`).
        horizon: Control steps per episode; ``None``: the task's (400).
        image_size: Side of the square RGB frame, pixels.
        camera: robosuite camera that renders the frame.
        control_freq: Control steps per second, Hz.
        later_frames: What ``agentview_image`` holds after the reset step, as for Lift.
        frame_every: With ``"live"``, a new frame every ``frame_every`` steps.
        wrist_every: ``0``: no wrist camera. ``N``: observations also hold the wrist camera's
            frame (``robot0_eye_in_hand_image``, uint8, upright, ``image_size`` square),
            rendered at reset and after every ``N``-th step (the last one in between).
        hard_reset: Rebuild the MuJoCo model at every reset instead of a soft reset.
        scene_seed: Seeds the scene built at construction; episodes are seeded by
            ``reset(seed=...)``.

    Example:
        >>> from stablenode_policy import TaskConfig
        >>> TaskConfig("square").horizon, TaskConfig("can", horizon=300).horizon
        (400, 300)
        >>> TaskConfig("cans")
        Traceback (most recent call last):
        ValueError: task must be one of ('can', 'square'), got 'cans'
    """

    task: Literal["can", "square"] = "can"
    horizon: int | None = None
    image_size: int = 84
    camera: str = "agentview"
    control_freq: float = 20.0
    later_frames: Literal["repeat", "zeros", "live"] = "repeat"
    frame_every: int = 1
    wrist_every: int = 0
    hard_reset: bool = False
    scene_seed: int | None = 0

    def __post_init__(self) -> None:
        if self.task not in TASKS:
            raise ValueError(f"task must be one of {tuple(TASKS)}, got {self.task!r}")
        if self.horizon is None:
            object.__setattr__(self, "horizon", TASKS[self.task].horizon)
        check_scene_fields(self)
        object.__setattr__(self, "wrist_every", check_int("wrist_every", self.wrist_every, 0))

    def replace(self, **changes: Any) -> TaskConfig:
        """A copy with ``changes`` applied; an unknown field is a ``TypeError`` naming it."""
        return replace_fields(self, changes)

    def env_kwargs(self) -> dict[str, Any]:
        """Keyword arguments of ``robosuite.make(TASKS[task].env_name, ...)``, JSON-safe
        (robosuite's own placement of the object)."""
        return robosuite_kwargs(self)


def placement_region(sim_env: Any) -> tuple[np.ndarray, np.ndarray]:
    """The low and high corners (world x, y) of the region where robosuite puts the centre of
    a task's object: its own sampler's ranges around the sampler's reference point, shrunk by
    the object's horizontal radius where the sampler keeps the whole object inside them
    (``ensure_object_boundary_in_range``, as for Can's bin; Square's nut is not held in)."""
    name = next((t.object for t in TASKS.values() if t.env_name == type(sim_env).__name__), None)
    if name is None:
        raise ValueError(f"{type(sim_env).__name__} is not one of the tasks {sorted(TASKS)}")
    for sampler in sim_env.placement_initializer.samplers.values():
        objects = {o.name: o for o in sampler.mujoco_objects}
        if name in objects:
            break
    else:
        raise ValueError(f"no placement sampler places {name!r}")
    ref = np.asarray(sampler.reference_pos, dtype=np.float64)[:2]
    low = ref + [sampler.x_range[0], sampler.y_range[0]]
    high = ref + [sampler.x_range[1], sampler.y_range[1]]
    if sampler.ensure_object_boundary_in_range:
        radius = float(objects[name].horizontal_radius)
        low, high = low + radius, high - radius
    return low, high


def make_task_env(config: TaskConfig | None = None, **changes: Any) -> Any:
    """Builds the bare robosuite env of ``config``'s task (Panda, OSC_POSE, offscreen
    rendering only; robosuite's own ``horizon`` ignored).

    Raises:
        SimulatorBuildError: robosuite failed to build the scene with the installed mujoco.
    """
    config = (config or TaskConfig()).replace(**changes)
    from .gl import require_headless_gl

    require_headless_gl()
    import robosuite

    task = TASKS[config.task]
    try:
        env = robosuite.make(task.env_name, seed=config.scene_seed, **config.env_kwargs())
    except (AssertionError, AttributeError, TypeError) as e:  # what untested pairings raised
        raise simulator_error(e, task.env_name) from e
    seed_episode_rng(env, np.random.default_rng(config.scene_seed))
    env.visualize(vis_settings={vis: False for vis in env._visualizations})
    return env


class TaskEnv(FrameEnv):
    """robosuite's Can or Square as a Gymnasium env with one RGB frame per episode.

    Observations (a ``Dict``): ``agentview_image`` (the reset frame, uint8, upright; later
    steps as ``TaskConfig.later_frames`` says), ``robot0_eef_pos`` ``(3,)``,
    ``robot0_eef_quat`` ``(4,)``, ``robot0_gripper_qpos`` ``(2,)``, ``object_pos`` ``(3,)``,
    ``object_quat`` ``(4,)``; with ``TaskConfig.wrist_every``, ``robot0_eye_in_hand_image``.
    Actions: ``Box(-1, 1, (7,))``, robosuite's OSC_POSE deltas.
    Reward 1.0 on a step that ends in robosuite's success check, ``terminated`` then;
    ``truncated`` from the ``horizon``-th step on. ``info["is_success"]`` is the check.

    Args:
        config: The scene; default ``TaskConfig()`` (Can).
        render_mode: ``None`` or ``"rgb_array"``.
        render_size: Side of :meth:`render`'s frames, pixels; default ``image_size``.
        changes: :class:`TaskConfig` field overrides.

    Example:
        >>> import numpy as np
        >>> from stablenode_policy import TaskEnv
        >>> env = TaskEnv(task="square", horizon=1)  # builds the simulator: a few seconds
        >>> obs, info = env.reset(seed=0)
        >>> obs["agentview_image"].shape, obs["object_pos"].shape
        ((84, 84, 3), (3,))
        >>> obs, reward, terminated, truncated, info = env.step(np.zeros(7))
        >>> reward, terminated, truncated  # the nut is not on its peg; the horizon is reached
        (0.0, False, True)
        >>> env.close()
    """

    state_keys = STATE_KEYS

    def __init__(
        self,
        config: TaskConfig | None = None,
        render_mode: str | None = None,
        render_size: int | None = None,
        **changes: Any,
    ) -> None:
        config = (config or TaskConfig()).replace(**changes)
        name = TASKS[config.task].object
        self.raw_keys = {"object_pos": f"{name}_pos", "object_quat": f"{name}_quat"}
        super().__init__(config, render_mode, render_size)

    def _build(self, config: TaskConfig) -> Any:
        return make_task_env(config)


class CanEnv(TaskEnv):
    """:class:`TaskEnv` on Can (``StableNODE/PickPlaceCan-v0``)."""

    def __init__(
        self, render_mode: str | None = None, render_size: int | None = None, **changes: Any
    ) -> None:
        super().__init__(TaskConfig("can"), render_mode, render_size, **changes)


class SquareEnv(TaskEnv):
    """:class:`TaskEnv` on Square (``StableNODE/NutAssemblySquare-v0``)."""

    def __init__(
        self, render_mode: str | None = None, render_size: int | None = None, **changes: Any
    ) -> None:
        super().__init__(TaskConfig("square"), render_mode, render_size, **changes)
