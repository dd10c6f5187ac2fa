"""Where a robomimic agent's control step goes when `stablenode evaluate` runs it, and what
torch's oneDNN kernels cost it.

Run ``python benchmarks/bench_robomimic_agent.py --checkpoint runs/bc_rnn_image/models/FILE.pth``
(any checkpoint robomimic's ``TrainUtils.save_model`` wrote; ``stablenode baseline bc-rnn
--steps 2`` makes one in a minute). Prints, on one torch thread, the CPU milliseconds per
control step of the observation (the live renders robomimic's env would make), of robomimic's
policy with oneDNN on and with it off (as :class:`RobomimicAgent` acts), called alternately
from the same RNN state on the same observation so that load from other processes hits both
alike, and of the simulator's step; the ratio of the two policy figures; and the largest
difference between their actions (the two must act alike).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence

import numpy as np

__all__ = ["main", "measure"]


def measure(checkpoint: str, steps: int = 40, seed: int = 0) -> dict[str, float]:
    """Times the agent on one seeded episode; see the module docstring."""
    import torch

    from stablenode_policy.envs.lift import LiftEnv
    from stablenode_policy.envs.tasks import TASKS, TaskEnv
    from stablenode_policy.eval.peers.robomimic_agent import RobomimicAgent, onednn

    torch.set_num_threads(1)
    agent = RobomimicAgent(checkpoint)
    tasks = {task.env_name: name for name, task in TASKS.items()}
    env_name = agent.env_args.get("env_name")
    env = TaskEnv(task=tasks[env_name]) if env_name in tasks else LiftEnv()
    cpu = {"observation": 0.0, "policy, oneDNN on": 0.0, "policy, oneDNN off": 0.0, "env": 0.0}
    worst = 0.0
    try:
        obs, _ = env.reset(seed=seed)
        agent.bind(env)
        agent.reset(obs)
        for _ in range(steps):
            t0 = time.process_time()
            ob = agent.observation()
            cpu["observation"] += time.process_time() - t0
            state = agent.policy.policy._rnn_hidden_state
            counter = agent.policy.policy._rnn_counter
            actions = {}
            for enabled in (True, False):
                agent.policy.policy._rnn_hidden_state = state
                agent.policy.policy._rnn_counter = counter
                torch.manual_seed(0)
                t0 = time.process_time()
                with onednn(enabled):
                    actions[enabled] = np.asarray(agent.policy(ob=ob), dtype=np.float64)
                cpu[f"policy, oneDNN {'on' if enabled else 'off'}"] += time.process_time() - t0
            worst = max(worst, float(np.abs(actions[True] - actions[False]).max()))
            t0 = time.process_time()
            obs, _, terminated, truncated, _ = env.step(actions[False])
            cpu["env"] += time.process_time() - t0
            if terminated or truncated:
                obs, _ = env.reset(seed=seed + 1)
                agent.reset(obs)
    finally:
        env.close()
    out = {f"{key} ms": 1000.0 * value / steps for key, value in cpu.items()}
    out["oneDNN on / off"] = cpu["policy, oneDNN on"] / max(cpu["policy, oneDNN off"], 1e-12)
    out["largest action difference"] = worst
    return out


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", required=True, help="a robomimic .pth checkpoint")
    parser.add_argument("--steps", type=int, default=40, help="control steps timed")
    args = parser.parse_args(argv)
    for key, value in measure(args.checkpoint, args.steps).items():
        print(f"{key:>28}: {value:.6g}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
