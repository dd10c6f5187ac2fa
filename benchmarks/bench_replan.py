"""What re-planning from live frames costs per control step, and what each rate buys.

Run ``python benchmarks/bench_replan.py --checkpoint checkpoints/NAME.pt`` on a
checkpoint trained with ``--replan-every``. For the open-loop policy (one plan from the first
frame) and for each ``--rates`` value ``N`` (a live frame rendered and a plan made every ``N``
steps until the gripper closes), it runs the same seeded episodes, with the cube pushed as
``stablenode evaluate --push`` does, interleaved episode by episode so that load from other
processes hits every variant alike. It prints, per variant, the share lifted, the wall time per
control step, and for the re-planning ones the part of it spent rendering frames and planning
(``StableNODEPolicy.plan``), all with one torch thread. ``--out`` writes the figures as JSON.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

__all__ = ["main", "measure"]


class _Timed:
    """Wraps a callable and adds up the seconds spent in it."""

    def __init__(self, fn: Any) -> None:
        self.fn, self.seconds = fn, 0.0

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        t0 = time.perf_counter()
        try:
            return self.fn(*args, **kwargs)
        finally:
            self.seconds += time.perf_counter() - t0


def measure(
    checkpoint: str,
    rates: Sequence[int] = (1, 5, 10),
    trials: int = 50,
    push: tuple[int, float, float] | None = (10, 0.02, 0.04),
    seed: int = 0,
) -> list[dict[str, Any]]:
    """One row per variant (``rate`` ``None`` first: open loop); see the module docstring."""
    import torch

    import stablenode_policy.envs.lift as lift
    from stablenode_policy.envs.lift import LiftEnv
    from stablenode_policy.eval.success.scene import scene_of
    from stablenode_policy.eval.success.trials import LearnedPolicy, run_trial

    torch.set_num_threads(1)
    scene = scene_of(Path(checkpoint), "checkpoint", None, None)
    variants: list[dict[str, Any]] = []
    for rate in (None, *rates):
        live = {} if rate is None else {"later_frames": "live", "frame_every": rate}
        policy = LearnedPolicy(checkpoint, None, replan_every=rate)
        policy.policy.plan = _Timed(policy.policy.plan)
        env = LiftEnv(**scene, **live)
        variants.append({"rate": rate, "env": env, "policy": policy, "render_s": 0.0})
        variants[-1].update(steps=0, seconds=0.0, successes=0, replans=0)
    spec = None if push is None else {"step": push[0], "distance": list(push[1:])}
    render = lift.render_frame
    try:
        for i in range(trials):
            for v in variants:
                timed = _Timed(render)
                lift.render_frame = timed  # the env's per-step renders, and only those
                try:
                    t0 = time.perf_counter()
                    record = run_trial(v["env"], v["policy"], i, seed + i, False, push=spec)
                    v["seconds"] += time.perf_counter() - t0
                finally:
                    lift.render_frame = render
                v["render_s"] += timed.seconds
                v["steps"] += record["steps"]
                v["successes"] += record["success"]
                v["replans"] += record.get("replans", 0)
    finally:
        for v in variants:
            v["env"].close()
    rows = []
    for v in variants:
        steps = v["steps"]
        rows.append(
            {
                "rate": v["rate"],
                "trials": trials,
                "successes": v["successes"],
                "steps": steps,
                "replans": v["replans"],
                "ms_per_step": 1000 * v["seconds"] / steps,
                "render_ms_per_step": 1000 * v["render_s"] / steps,
                "plan_ms_per_step": 1000 * v["policy"].policy.plan.seconds / steps,
            }
        )
    return rows


def main(argv: Sequence[str] | None = None) -> int:
    from stablenode_policy.options import HelpFormatter, integer

    parser = argparse.ArgumentParser(
        prog="python benchmarks/bench_replan.py",
        description=__doc__.splitlines()[0],
        formatter_class=HelpFormatter,
    )
    parser.add_argument("--checkpoint", required=True)
    parser.add_argument("--rates", type=integer(1), nargs="+", default=[1, 5, 10])
    parser.add_argument("--trials", type=integer(1), default=50)
    parser.add_argument(
        "--push",
        type=float,
        nargs=3,
        default=[10, 0.02, 0.04],
        metavar=("STEP", "LOW", "HIGH"),
        help="as stablenode evaluate --push",
    )
    parser.add_argument("--no-push", action="store_true", help="episodes without a push")
    parser.add_argument("--out", type=Path, default=None, help="write the rows here (JSON)")
    args = parser.parse_args(argv)
    push = None if args.no_push else (int(args.push[0]), args.push[1], args.push[2])
    rows = measure(args.checkpoint, args.rates, args.trials, push)
    base = rows[0]["ms_per_step"]
    for r in rows:
        name = (
            "open loop (one plan)" if r["rate"] is None else f"re-plan every {r['rate']:>2} steps"
        )
        print(
            f"{name}: {r['successes']}/{r['trials']} lifted, {r['ms_per_step']:.1f} ms a step "
            f"({r['ms_per_step'] - base:+.1f} against open loop: rendering "
            f"{r['render_ms_per_step']:.1f}, planning {r['plan_ms_per_step']:.1f}), "
            f"{r['replans']} re-plans in {r['steps']} steps"
        )
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        meta = {"checkpoint": args.checkpoint, "push": push}
        args.out.write_text(json.dumps({**meta, "rows": rows}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
