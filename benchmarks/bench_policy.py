"""How fast a trained Lift policy plans and how close evaluation runs to the simulator's bound.

Run ``python benchmarks/bench_policy.py --checkpoint checkpoints/lift120.pt``.
Prints, on this machine, with one torch thread:

- planning latency for one image (median of repeated ``policy.plan``; target under 10 ms),
  eager and through the compiled Euler step (``compile=True``), interleaved call by call, with
  the time the first compiled plan takes;
- batched planning of 1000 images (total and per image), eager and compiled;
- evaluation throughput in trials/s: the same seeded episodes run by the policy and by a
  zero-cost policy (zero actions) for the same number of steps each, interleaved episode by
  episode so that load from other processes hits both alike, and their ratio (target >= 0.8).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence

import numpy as np

__all__ = ["main", "measure"]


def measure(checkpoint: str, trials: int = 20, repeats: int = 50) -> dict[str, float]:
    """Times the policy; see the module docstring."""
    import torch

    from stablenode_policy.checkpoint import load_checkpoint
    from stablenode_policy.envs.lift import LiftConfig, LiftEnv
    from stablenode_policy.eval.success.trials import LearnedPolicy, run_trial
    from stablenode_policy.lift.training import dataset_rectangle

    torch.set_num_threads(1)
    policy = LearnedPolicy(checkpoint, None)
    compiled = LearnedPolicy(checkpoint, None, compile=True).policy
    rect = dataset_rectangle(load_checkpoint(checkpoint, kind="lift").get("env_args", {}))
    env = LiftEnv(LiftConfig(**rect))
    obs, _ = env.reset(seed=0)
    image = obs["agentview_image"]
    policy.policy.plan(image)  # warm-up
    t0 = time.perf_counter()
    compiled.plan(image)
    compile_s = time.perf_counter() - t0
    latencies: dict[str, list[float]] = {"eager": [], "compiled": []}
    for _ in range(repeats):
        for name, planner in (("eager", policy.policy), ("compiled", compiled)):
            t0 = time.perf_counter()
            planner.plan(image)
            latencies[name].append(time.perf_counter() - t0)
    images = np.repeat(image[None], 1000, axis=0)
    batch_s = {}
    for name, planner in (("eager", policy.policy), ("compiled", compiled)):
        if name == "compiled":
            planner.plan(images)  # compiles for this batch size
        t0 = time.perf_counter()
        planner.plan(images)
        batch_s[name] = time.perf_counter() - t0

    policy_s, bare_s, successes = 0.0, 0.0, 0
    for i in range(trials):
        t0 = time.perf_counter()
        record = run_trial(env, policy, i, i, keep_path=False)
        policy_s += time.perf_counter() - t0
        successes += record["success"]
        # The same episode (seed) for the same number of steps at zero policy cost.
        t0 = time.perf_counter()
        env.reset(seed=i)
        for _ in range(record["steps"]):
            env.step(np.zeros(7))
        bare_s += time.perf_counter() - t0
    env.close()
    return {
        "plan_latency_ms": 1000 * float(np.median(latencies["eager"])),
        "plan_latency_compiled_ms": 1000 * float(np.median(latencies["compiled"])),
        "compile_s": compile_s,
        "batch_1000_s": batch_s["eager"],
        "batch_1000_compiled_s": batch_s["compiled"],
        "trials": trials,
        "successes": successes,
        "policy_trials_per_s": trials / policy_s,
        "bare_trials_per_s": trials / bare_s,
        "ratio": bare_s / policy_s,
    }


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", default="checkpoints/lift120.pt")
    parser.add_argument("--trials", type=int, default=20)
    parser.add_argument("--repeats", type=int, default=50)
    args = parser.parse_args(argv)
    r = measure(args.checkpoint, args.trials, args.repeats)
    eager, comp = r["plan_latency_ms"], r["plan_latency_compiled_ms"]
    print(f"planning latency, 1 image, 1 thread, eager:    {eager:.2f} ms (target < 10)")
    print(
        f"planning latency, 1 image, 1 thread, compiled: {comp:.2f} ms (target < 10); "
        f"{eager / comp:.2f}x faster; first compiled plan {r['compile_s']:.1f} s"
    )
    for name, key in (("eager", "batch_1000_s"), ("compiled", "batch_1000_compiled_s")):
        print(
            f"batched planning, 1000 images, {name + ':':9} {r[key]:.2f} s "
            f"({r[key]:.2f} ms per image)"
        )
    print(
        f"evaluation, {r['trials']} trials ({r['successes']} lifted): "
        f"{r['policy_trials_per_s']:.3f} trials/s with the policy, "
        f"{r['bare_trials_per_s']:.3f} trials/s zero-cost; ratio {r['ratio']:.3f} (target >= 0.8)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
