"""How much the Gymnasium Lift env costs on top of robosuite.

Run ``python benchmarks/bench_env.py``. Prints, on this machine:

- robosuite's bare step rate (the same Lift scene, zero actions, no rendering);
- :class:`~stablenode_policy.envs.LiftEnv`'s step rate with no policy (zero actions);
- the soft reset's time, and the one first-frame render's;
- a full episode (reset, first frame, ``horizon`` steps) against ``horizon`` bare steps, and
  their ratio. The target is an overhead within 10%: the frame is rendered once per episode,
  not per step.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable, Sequence

import numpy as np

__all__ = ["main", "measure"]


def _timed(fn: Callable[[], object]) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def measure(horizon: int = 200, episodes: int = 5) -> dict[str, float]:
    """Times the env; see the module docstring.

    Bare and wrapped episodes are timed alternately, each from a fresh reset, and the median
    of each is kept, so that load from other processes on a small machine hits both alike.

    Args:
        horizon: Steps per timed episode.
        episodes: Timed repetitions of each measurement.

    Returns:
        Seconds: ``bare_step``, ``env_step`` (per step), ``reset``, ``first_frame``,
        ``bare_episode`` (``horizon`` bare steps), ``env_episode`` (reset, first frame and
        ``horizon`` steps); and ``overhead`` = env_episode / bare_episode - 1.
    """
    from stablenode_policy.envs import LiftConfig, LiftEnv, render_frame

    env = LiftEnv(LiftConfig(horizon=horizon))
    sim = env.sim_env
    zero = np.zeros(7, dtype=np.float32)

    def bare_steps() -> None:
        for _ in range(horizon):
            sim.step(zero)

    def env_steps() -> None:
        for _ in range(horizon):
            env.step(zero)

    def env_episode() -> None:
        env.reset()
        env_steps()

    env.reset(seed=0)
    bare_steps()  # warm-up: robosuite compiles its numba kernels on the first steps
    bare, full, steps, reset, frame = [], [], [], [], []
    for i in range(episodes):
        env.reset(seed=i)
        bare.append(_timed(bare_steps))
        full.append(_timed(env_episode))
        env.reset(seed=i)
        steps.append(_timed(env_steps) / horizon)
        reset.append(_timed(sim.reset))
        frame.append(_timed(lambda: render_frame(sim, env.config.camera, env.config.image_size)))
    env.close()
    bare_episode, env_episode_s = float(np.median(bare)), float(np.median(full))
    return {
        "bare_step": bare_episode / horizon,
        "env_step": float(np.median(steps)),
        "reset": float(np.median(reset)),
        "first_frame": float(np.median(frame)),
        "bare_episode": bare_episode,
        "env_episode": env_episode_s,
        "overhead": env_episode_s / bare_episode - 1.0,
    }


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python benchmarks/bench_env.py")
    parser.add_argument("--horizon", type=int, default=200, help="steps per episode")
    parser.add_argument("--episodes", type=int, default=5, help="timed repetitions")
    args = parser.parse_args(argv)
    if args.horizon < 1 or args.episodes < 1:
        parser.error(f"--horizon and --episodes must be >= 1, got {args.horizon}, {args.episodes}")
    m = measure(args.horizon, args.episodes)
    rate = "{:7.2f} ms  ({:6.1f} steps/s)".format
    print("robosuite bare step     " + rate(m["bare_step"] * 1e3, 1 / m["bare_step"]))
    print("LiftEnv step, no policy " + rate(m["env_step"] * 1e3, 1 / m["env_step"]))
    print(f"soft reset              {m['reset'] * 1e3:7.2f} ms")
    print(f"first-frame render      {m['first_frame'] * 1e3:7.2f} ms")
    print(
        f"episode of {args.horizon} steps: LiftEnv {m['env_episode']:.3f} s vs bare "
        f"{m['bare_episode']:.3f} s; ratio {1 + m['overhead']:.3f} "
        f"(overhead {m['overhead']:+.1%}, target within 10%)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
