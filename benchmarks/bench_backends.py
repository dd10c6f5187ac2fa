"""Evaluation throughput of the two backends of ``stablenode evaluate`` on this machine.

Run ``python benchmarks/bench_backends.py --checkpoint checkpoints/lift120.pt``.
The same seeded trials run with ``--backend local`` and ``--backend ray`` (a local Ray
instance on the loopback interface), with 1 and 2 workers each, into fresh folders. Prints
trials/s for each, wall time from the call to the last record (start-up included: process
spawn, or Ray's start plus its actors), and the ratio ray / processes at each worker count.
Each configuration runs once, one after another, so compare ratios measured in one run.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

__all__ = ["main", "measure"]


def measure(
    checkpoint: str | None, trials: int = 40, workers: Sequence[int] = (1, 2)
) -> dict[tuple[str, int], float]:
    """Trials/s of every (backend, workers); see the module docstring. Without a checkpoint
    the blind scripted policy runs (simulator cost only)."""
    from stablenode_policy.eval.success.evaluate import evaluate

    policy = "blind" if checkpoint is None else "checkpoint"
    rates: dict[tuple[str, int], float] = {}
    records: dict[tuple[str, int], list] = {}
    with tempfile.TemporaryDirectory() as root:
        for n in workers:
            for backend in ("local", "ray"):
                t0 = time.perf_counter()
                records[backend, n] = evaluate(
                    Path(root) / f"{backend}{n}",
                    policy,
                    trials,
                    workers=n,
                    checkpoint=checkpoint,
                    backend=backend,
                    progress=False,
                )
                rates[backend, n] = trials / (time.perf_counter() - t0)
    outcomes = {key: [r["success"] for r in rs] for key, rs in records.items()}
    if len({tuple(v) for v in outcomes.values()}) != 1:
        raise AssertionError(f"the backends disagree on the outcomes: {outcomes}")
    return rates


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", help="a Lift checkpoint (default: the blind policy)")
    p.add_argument("--trials", type=int, default=40)
    p.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    args = p.parse_args(argv)
    rates = measure(args.checkpoint, args.trials, args.workers)
    print(f"{args.trials} trials each, {'blind' if args.checkpoint is None else args.checkpoint}")
    print("| workers | processes trials/s | ray trials/s | ray / processes |")
    print("|---:|---:|---:|---:|")
    for n in args.workers:
        proc, ray = rates["local", n], rates["ray", n]
        print(f"| {n} | {proc:.3f} | {ray:.3f} | {ray / proc:.3f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
