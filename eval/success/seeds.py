"""One StableNODE row over its training seeds: each seed's trials (a ``stablenode evaluate``
folder) beside its checkpoint, as one table with the mean and the spread of the success rates.

    python -m stablenode_policy.eval.success.seeds EVAL[=CHECKPOINT] ... [--out summary.md]

Each ``EVAL`` is an evaluation folder holding ``checkpoint/run.json`` and
``checkpoint/trials.jsonl``. Its checkpoint is the file its ``run.json`` names, or the one given
after ``=``: a shipped copy of a run's model, whose SHA-256 must then be the one the run
recorded (runs evaluated before the digest was kept are taken as given). Every folder must hold
the same trials (the same seeds and scene settings), so the rows differ only in the training
seed. A row gives the seed and training CPU-seconds its checkpoint records, the successes with
their 95% Wilson interval and the median steps to success.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from stablenode_policy.eval.success.evaluate import load_records
from stablenode_policy.eval.success.report import wilson_interval
from stablenode_policy.records import file_sha256

__all__ = ["main", "seed_rows", "seeds_table"]

#: ``run.json`` keys that name the policy evaluated, not the trials.
_POLICY_KEYS = {"policy", "checkpoint", "checkpoint_sha256", "gripper"}


def _parse(spec: str) -> tuple[Path, Path | None]:
    folder, _, checkpoint = spec.partition("=")
    return Path(folder), Path(checkpoint) if checkpoint else None


def seed_rows(specs: Sequence[str]) -> list[dict[str, Any]]:
    """One row per ``EVAL[=CHECKPOINT]`` (the module docstring), in training-seed order.

    Raises:
        ValueError: a folder without the checkpoint policy's records, a checkpoint that is
            missing or not the one evaluated, folders of different trials, or two checkpoints
            of one training seed.
    """
    from stablenode_policy.checkpoint import load_checkpoint

    rows, trials_of = [], None
    for spec in specs:
        folder, given = _parse(spec)
        run_json = folder / "checkpoint" / "run.json"
        if not run_json.exists():
            raise ValueError(f"{folder}: no checkpoint/run.json (a stablenode evaluate folder?)")
        run = json.loads(run_json.read_text())
        checkpoint = given or Path(run["checkpoint"])
        if not checkpoint.exists():
            raise ValueError(
                f"{folder}: its checkpoint {checkpoint} is not here; name a copy: {folder}=FILE"
            )
        digest = run.get("checkpoint_sha256")
        if digest is not None and file_sha256(checkpoint) != digest:
            raise ValueError(
                f"{folder}: {checkpoint} is not the checkpoint evaluated there (sha256 "
                f"{digest[:12]} recorded)"
            )
        records = load_records(folder / "checkpoint" / "trials.jsonl")
        trials = (
            {k: v for k, v in run.items() if k not in _POLICY_KEYS},
            [(r["trial"], r["seed"]) for r in records],
        )
        if trials_of is not None and trials != trials_of[1]:
            raise ValueError(f"{folder} holds other trials than {trials_of[0]}")
        trials_of = trials_of or (folder, trials)
        ckpt = load_checkpoint(checkpoint, kind="lift")
        k, n = sum(bool(r["success"]) for r in records), len(records)
        steps = [r["steps"] for r in records if r["success"]]
        rows.append(
            {
                "seed": int(ckpt["train_config"]["seed"]),
                "checkpoint": checkpoint.name,
                "folder": str(folder),
                "successes": k,
                "trials": n,
                "wilson95": list(wilson_interval(k, n)),
                "median_steps": float(np.median(steps)) if steps else None,
                "train_cpu_seconds": ckpt.get("train_cpu_seconds"),
                "train_seconds": ckpt.get("train_seconds"),
            }
        )
    seeds = [r["seed"] for r in rows]
    if len(set(seeds)) < len(seeds):
        raise ValueError(f"two checkpoints of one training seed: seeds {seeds}")
    return sorted(rows, key=lambda r: r["seed"])


def seeds_table(rows: Sequence[dict[str, Any]]) -> str:
    """The rows of :func:`seed_rows` as a markdown table, then the mean, lowest and highest
    success rate."""
    lines = [
        "| seed | checkpoint | success | 95% Wilson | median steps | training CPU-s |",
        "|---:|---|---:|---|---:|---:|",
    ]
    for r in rows:
        lo, hi = r["wilson95"]
        steps = "-" if r["median_steps"] is None else f"{r['median_steps']:.0f}"
        if r["train_cpu_seconds"] is not None:
            cost = f"{r['train_cpu_seconds']:.0f}"
        else:  # checkpoints trained before CPU-seconds were kept
            cost = "-" if r["train_seconds"] is None else f"{r['train_seconds']:.0f} (wall)"
        lines.append(
            f"| {r['seed']} | `{r['checkpoint']}` | {r['successes']}/{r['trials']} = "
            f"{r['successes'] / r['trials']:.2%} | {lo:.2%} - {hi:.2%} | {steps} | {cost} |"
        )
    rates = [r["successes"] / r["trials"] for r in rows]
    lines += [
        "",
        f"Mean success over the {len(rows)} seeds {np.mean(rates):.2%}, lowest "
        f"{min(rates):.2%}, highest {max(rates):.2%}.",
    ]
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m stablenode_policy.eval.success.seeds",
        description="one StableNODE row over its training seeds, from evaluate's records",
    )
    parser.add_argument(
        "evals",
        nargs="+",
        metavar="EVAL[=CHECKPOINT]",
        help="an evaluate folder, and the checkpoint it evaluated where run.json's is gone",
    )
    parser.add_argument("--out", type=Path, help="also write the table here (markdown)")
    args = parser.parse_args(argv)
    try:
        rows = seed_rows(args.evals)
    except ValueError as e:
        parser.error(str(e))
    table = seeds_table(rows)
    print(table, end="")
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(table)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
