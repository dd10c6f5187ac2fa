"""``stablenode collect --task can|square``: scripted Can and Square demonstrations, written in
robomimic's HDF5 schema (the reader of :mod:`.robomimic` and robomimic's own ``SequenceDataset``
load them as they load Lift's).

Each attempt resets the scene with its own seed (robosuite's own placement of the object) and
runs the task's demonstrator (:mod:`.task_experts`, its phases drawn from the attempt's seed)
until robosuite's success check holds or the horizon passes; failed attempts are discarded. A
successful demo goes on for a few steps after the success step while the hand leaves (robosuite
counts the object placed only once the hand is away from it), and is replayed from its recorded
MuJoCo states to render its frames, as Lift's are. The low-dimensional observations are
robomimic's keys (``object`` is robosuite's 14-value ``object-state``).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Mapping
from typing import Any

import numpy as np

from stablenode_policy.checks import check_int, check_number
from stablenode_policy.envs.gl import require_headless_gl
from stablenode_policy.envs.scene import seed_episode_rng
from stablenode_policy.envs.tasks import TASKS, TaskConfig
from stablenode_policy.lift.rotations import yaw_of

from .recording import (
    WRIST_CAMERA,
    Attempts,
    CollectSummary,
    low_dim,
    record_demos,
)
from .task_experts import EXPERTS, PhaseExpert

__all__ = ["collect_task_demos", "scene_facts", "task_env_args"]


def scene_facts(task: str, sim_env: Any, obs: Mapping[str, np.ndarray]) -> dict[str, Any]:
    """What a task's demonstrator is told of the scene at reset (the module docstring of
    :mod:`.task_experts`): Can's target quadrant; Square's live handle site, peg and the hand's
    reset heading."""
    if task == "can":
        return {"target": np.array(sim_env.target_bin_placements[sim_env.object_id])}
    site = sim_env.sim.model.site_name2id("SquareNut_handle_site")
    return {
        "handle": lambda _obs: np.array(sim_env.sim.data.site_xpos[site]),
        "peg": np.array(sim_env.sim.data.body_xpos[sim_env.peg1_body_id]),
        "start_yaw": yaw_of(obs["robot0_eef_quat"]),
    }


def _state(raw: Mapping[str, np.ndarray], name: str) -> dict[str, np.ndarray]:
    """The demonstrator's reading of a raw observation (the env's keys)."""
    return {
        "robot0_eef_pos": raw["robot0_eef_pos"],
        "robot0_eef_quat": raw["robot0_eef_quat"],
        "object_pos": raw[f"{name}_pos"],
        "object_quat": raw[f"{name}_quat"],
    }


#: Steps recorded after the success step (the hand going on away from the object).
AFTER_SUCCESS = 5


def run_task_attempt(
    sim_env: Any, task: str, seed: int, horizon: int, **expert_options: Any
) -> dict[str, Any] | None:
    """One scripted episode of ``task``; its record, or ``None`` if it did not succeed.
    ``expert_options`` go to the task's demonstrator (Square's ``grasp_outward``)."""
    seed_episode_rng(sim_env, np.random.default_rng(seed))
    sim_env.reset()
    # robosuite's reset leaves PickPlace's hand-relative object readings at zero; the first
    # step is recorded as a rollout (robomimic's agent, ours) reads it
    raw = sim_env._get_observations(force_update=True)
    name = TASKS[task].object
    expert = PhaseExpert()
    expert.reset(
        EXPERTS[task](np.random.default_rng([seed, 7]), **expert_options),
        scene_facts(task, sim_env, _state(raw, name)),
    )
    states, actions, rewards, obs = [], [], [], [low_dim(raw)]
    done_at = None
    for step in range(horizon):
        states.append(sim_env.sim.get_state().flatten())
        action = expert(_state(raw, name))
        raw, reward, _, _ = sim_env.step(action)
        actions.append(action)
        rewards.append(reward)
        obs.append(low_dim(raw))
        if done_at is None and sim_env._check_success():
            done_at = step
        if done_at is not None and (step - done_at >= AFTER_SUCCESS or step == horizon - 1):
            if not sim_env._check_success():  # it must still hold at the end
                return None
            return {
                "states": np.array(states),
                "final_state": sim_env.sim.get_state().flatten(),
                "actions": np.array(actions, dtype=np.float64),
                "rewards": np.array(rewards, dtype=np.float64),
                "obs": obs,
            }
    return None


class _TaskAttempts(Attempts):
    """A task's scripted attempts in one simulator."""

    def __init__(
        self, config: TaskConfig, cameras: tuple[str, ...], expert_options: dict[str, Any]
    ) -> None:
        from stablenode_policy.envs.tasks import make_task_env

        super().__init__(make_task_env(config), config, cameras)
        self.expert_options = expert_options

    def run(self, seed: int) -> dict[str, Any] | None:
        task, horizon = self.config.task, self.config.horizon
        return run_task_attempt(self.sim_env, task, seed, horizon, **self.expert_options)


def task_env_args(config: TaskConfig, **extra: Any) -> dict[str, Any]:
    """robomimic's ``env_args`` for ``config``'s scenes: ``robosuite.make(env_name,
    **env_kwargs)`` rebuilds them, with camera observations on; ``env_args["stablenode"]``
    holds the full :class:`~stablenode_policy.envs.tasks.TaskConfig` and ``extra``."""
    import robosuite

    kwargs = config.env_kwargs()
    kwargs["use_camera_obs"] = True
    return {
        "env_name": TASKS[config.task].env_name,
        "type": 1,  # robomimic's EnvType.ROBOSUITE_TYPE
        "env_version": robosuite.__version__,
        "env_kwargs": kwargs,
        "stablenode": {"task": config.task, "task_config": dataclasses.asdict(config), **extra},
    }


def collect_task_demos(
    out: str | os.PathLike[str],
    n_demos: int,
    task: str,
    *,
    seed: int = 0,
    config: TaskConfig | None = None,
    valid_fraction: float = 0.1,
    max_attempts: int | None = None,
    progress: bool = True,
    workers: int = 1,
    wrist_camera: bool = False,
    grasp_outward: float = 0.0,
    resume: bool = False,
) -> CollectSummary:
    """Records ``n_demos`` successful scripted demos of ``task`` (``"can"`` or ``"square"``)
    into ``out``, robomimic's schema; the arguments as :func:`~.collect.collect_demos`'s.
    ``grasp_outward`` (Square only, metres): where along the handle its demonstrator grasps,
    outward of robosuite's handle site (:func:`.task_experts.square_phases`); the file's
    ``env_args["stablenode"]`` records it.

    Attempt ``i`` has the same seed whatever ``workers`` is, and demos are kept in attempt
    order, so the file's demos are the same for any ``workers``.
    """
    require_headless_gl()
    check_int("n_demos", n_demos, 1)
    check_int("workers", workers, 1)
    if not 0 <= valid_fraction < 1:
        raise ValueError(f"valid_fraction must be in [0, 1), got {valid_fraction!r}")
    config = (config or TaskConfig(task)).replace(task=task)
    options: dict[str, float] = {}
    if grasp_outward:  # on the handle's free length: 10 mm in to the ring, 25 mm out to its end
        if task != "square":
            raise ValueError(f"grasp_outward is Square's demonstrator's, not {task}'s")
        options["grasp_outward"] = check_number("grasp_outward", grasp_outward, -0.01, 0.025)
    if max_attempts is None:
        max_attempts = math.ceil(1.1 * n_demos) + 10
    if max_attempts < n_demos:
        raise ValueError(f"max_attempts must be >= n_demos = {n_demos}, got {max_attempts!r}")
    rng = np.random.default_rng(seed)
    seeds = [int(rng.integers(2**31)) for _ in range(max_attempts)]
    cameras = (config.camera, WRIST_CAMERA) if wrist_camera else (config.camera,)
    args = task_env_args(config, demonstrator=f"task_experts.{task}", seed=seed, **options)
    args["env_kwargs"]["camera_names"] = list(cameras)
    return record_demos(
        out,
        args,
        seeds,
        n_demos,
        (_TaskAttempts, (config, cameras, options)),
        workers=workers,
        attrs_of=lambda i, record: {"stablenode_seed": json.dumps(seeds[i])},
        valid_fraction=valid_fraction,
        seed=seed,
        progress=progress,
        desc=f"collect {task}",
        shortfall=lambda kept, tried: (
            f"only {kept} of {tried} scripted {task} attempts succeeded "
            f"(max_attempts={max_attempts})"
        ),
        resume=resume,
    )
