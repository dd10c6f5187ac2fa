"""Gymnasium ids of the package's envs. ``register_envs()`` is idempotent and imports no
simulator: each entry point is a string, which gymnasium imports when the env is made."""

from __future__ import annotations

__all__ = ["ENV_IDS", "register_envs"]

#: id -> (entry point, max_episode_steps: the env's default horizon)
ENV_IDS = {
    # LiftConfig().horizon (tests/test_envs.py checks they agree)
    "StableNODE/Lift-v0": ("stablenode_policy.envs.lift:LiftEnv", 200),
    # TASKS[...].horizon (tests/test_tasks.py checks they agree)
    "StableNODE/PickPlaceCan-v0": ("stablenode_policy.envs.tasks:CanEnv", 400),
    "StableNODE/NutAssemblySquare-v0": ("stablenode_policy.envs.tasks:SquareEnv", 400),
}


def register_envs() -> None:
    from gymnasium.envs.registration import register, registry

    for env_id, (entry_point, steps) in ENV_IDS.items():
        if env_id not in registry:
            register(id=env_id, entry_point=entry_point, max_episode_steps=steps)
