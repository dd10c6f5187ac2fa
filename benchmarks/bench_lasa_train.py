"""Benchmark of LASA training time: StableNODE (its default recipe, optionally the paper's)
against Deep Stable Dynamics and Euclideanizing Flows, on one torch thread.

Two sources, one table each (seconds per shape: median, max, and the median's ratio to
StableNODE's):

- ``--records OUT``: the training seconds that ``stablenode lasa`` measured for every record
  in ``OUT`` (each pair on one thread, two such jobs sharing this 2-core machine);
- ``--shapes A,B``: train every method on those shapes now, one after another in this process,
  and time them (the same code path as the records).

Run: ``python benchmarks/bench_lasa_train.py --records eval/results/lasa`` or
``... --shapes Angle,Sine --methods stablenode,dsd,ef``.
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Iterable
from pathlib import Path

import numpy as np
import torch

from stablenode_policy.eval.lasa.records import RECORD_METHODS, load_records
from stablenode_policy.eval.lasa.training import train_lasa

__all__ = ["main", "time_training", "train_seconds_table"]


def train_seconds_table(seconds: dict[str, list[float]]) -> str:
    """Markdown: per method, how many shapes, median and max seconds, and the median's ratio
    to StableNODE's (``stablenode`` first when present)."""
    ref = np.median(seconds["stablenode"]) if seconds.get("stablenode") else None
    lines = [
        "| method | shapes | median s | max s | median / stablenode |",
        "|---|---:|---:|---:|---:|",
    ]
    for method in [m for m in RECORD_METHODS if m in seconds]:
        s = np.asarray(seconds[method])
        ratio = "-" if ref is None else f"{np.median(s) / ref:.2f}"
        lines.append(f"| {method} | {len(s)} | {np.median(s):.1f} | {s.max():.1f} | {ratio} |")
    return "\n".join(lines) + "\n"


def time_training(
    shapes: Iterable[str],
    methods: Iterable[str],
    seed: int = 0,
    lines: list[str] | None = None,
    steps: int | None = None,
) -> dict[str, list[float]]:
    """Train every (method, shape) here on one thread; seconds per method. Each result is
    printed, and appended to ``lines`` as a markdown table row when given. ``steps``
    overrides every method's own number of steps (``None``: their settings)."""
    from stablenode_policy.datasets.lasa import load_shape

    torch.set_num_threads(1)
    seconds: dict[str, list[float]] = {}
    for name in shapes:
        shape = load_shape(name)
        for label in methods:
            method, _, variant = label.partition("-")
            t0 = time.perf_counter()
            trained = train_lasa(
                method, shape, steps, seed=seed, progress=False, variant=variant or "default"
            )
            wall = time.perf_counter() - t0
            seconds.setdefault(label, []).append(trained.train_seconds)
            print(f"{name:>18} {label:>17}: train {trained.train_seconds:7.1f} s (wall {wall:.1f})")
            if lines is not None:
                lines.append(f"| {name} | {label} | {trained.train_seconds:.1f} | {wall:.1f} |")
    return seconds


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--records", help="a stablenode lasa output folder: tabulate its timings")
    p.add_argument("--shapes", help="comma-separated shapes to train and time here")
    p.add_argument(
        "--methods",
        default="stablenode,dsd,ef",
        help="with --shapes: stablenode, stablenode-paper, dsd, ef (default: stablenode,dsd,ef)",
    )
    p.add_argument("--seed", type=int, default=0, help="with --shapes: the seed (default: 0)")
    p.add_argument(
        "--steps", type=int, help="with --shapes: every method's steps (default: its own)"
    )
    p.add_argument(
        "--out", help="with --shapes: also write the tables, per shape and summed up, to this file"
    )
    args = p.parse_args(argv)
    if not args.records and not args.shapes:
        p.error("give --records OUT or --shapes A,B")
    if args.records:
        seconds: dict[str, list[float]] = {}
        for r in load_records(args.records):
            if r.get("sampling") is None:
                seconds.setdefault(r["method"], []).append(r["train_seconds"])
        print(f"Training seconds per shape and seed in {args.records}:\n")
        print(train_seconds_table(seconds))
    if args.shapes:
        methods = [m.strip() for m in args.methods.split(",") if m.strip()]
        bad = [m for m in methods if m not in RECORD_METHODS]
        if bad:
            p.error(f"unknown method(s) {bad}; valid: {', '.join(RECORD_METHODS)}")
        rows = ["| shape | method | train s | wall s |", "|---|---|---:|---:|"]
        load = os.getloadavg()[0]
        seconds = time_training(args.shapes.split(","), methods, args.seed, rows, args.steps)
        table = train_seconds_table(seconds)
        print("\nTrained here, one after another on one thread:\n")
        print(table)
        if args.out:
            head = (
                f"Training seconds on one torch thread, seed {args.seed}, one method after "
                f"another in one process (`python benchmarks/bench_lasa_train.py "
                f"--shapes ... --methods {','.join(methods)}`); {os.cpu_count()} CPUs, load "
                f"average {load:.2f} at the start and {os.getloadavg()[0]:.2f} at the end.\n"
            )
            Path(args.out).write_text(f"{head}\n{table}\n" + "\n".join(rows) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
