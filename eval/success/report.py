"""The reports of ``stablenode evaluate``: the policies compared over a run's trial records.

Holds :func:`wilson_interval` (the 95% interval of a success rate) and :func:`summarize`, which
writes ``OUT/summary.json``, ``OUT/summary.md``, ``OUT/success_map.png`` (outcomes over the
cube rectangle, or over where pushed cubes ended up) and ``OUT/paths.png`` (planned against
executed end-effector paths). Reads the records with
:func:`~stablenode_policy.eval.success.evaluate.load_records` and takes
:data:`~stablenode_policy.eval.success.trials.PATH_TRIALS` from the worker side; matplotlib is
imported only when the figures are drawn.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from stablenode_policy.eval.success.evaluate import load_records
from stablenode_policy.eval.success.trials import PATH_TRIALS
from stablenode_policy.records import save_figure

__all__ = ["summarize", "wilson_interval"]


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """95% Wilson score interval of a binomial proportion (``(0, 1)`` for ``n = 0``)."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def summarize(out: str | Path, policies: Sequence[str], trials: int) -> dict[str, Any]:
    """Writes ``summary.json``, ``summary.md`` and the figures; returns the summary."""
    out = Path(out)
    rows = {}
    for policy in policies:
        records = [r for r in load_records(out / policy / "trials.jsonl") if r["trial"] < trials]
        n = len(records)
        k = sum(bool(r["success"]) for r in records)
        lo, hi = wilson_interval(k, n)
        steps = [r["steps"] for r in records if r["success"]]
        seconds = [r["seconds"] for r in records if "seconds" in r]
        policy_ms = [r["policy_ms"] for r in records if "policy_ms" in r]
        rows[policy] = {
            "trials": n,
            "successes": k,
            "success_rate": k / n if n else float("nan"),
            "wilson95": [lo, hi],
            "median_steps_to_success": float(np.median(steps)) if steps else None,
            "mean_seconds_per_trial": float(np.mean(seconds)) if seconds else None,
            "errors": sum(r.get("error") is not None for r in records),
            # the policy's own cost per control step (records made before it was kept: None)
            "policy_ms_per_step": float(np.mean(policy_ms)) if policy_ms else None,
        }
        failures = [r["failure"] for r in records if r.get("failure")]
        if failures:  # a task's trials (Can, Square) say how they failed
            rows[policy]["failures"] = {f: failures.count(f) for f in sorted(set(failures))}
    (out / "summary.json").write_text(json.dumps(rows, indent=1) + "\n")
    lines = [
        "| policy | trials | success | 95% Wilson | median steps to success | errors |",
        "|---|---|---|---|---|---|",
    ]
    for policy, row in rows.items():
        steps = row["median_steps_to_success"]
        lines.append(
            f"| {policy} | {row['trials']} | {row['success_rate']:.2%} | "
            f"{row['wilson95'][0]:.2%} - {row['wilson95'][1]:.2%} | "
            f"{'-' if steps is None else f'{steps:.0f}'} | {row['errors']} |"
        )
    for policy, row in rows.items():
        if "failures" in row:
            counts = ", ".join(f"{k} {v}" for k, v in row["failures"].items())
            lines.append(f"\n{policy}'s failures: {counts}")
    (out / "summary.md").write_text("\n".join(lines) + "\n")
    _figures(out, policies, trials)
    return rows


def _cube_xy(record: dict[str, Any]) -> list[float]:
    """Where a trial's cube sat on the table for its grasp: its start, moved by its push."""
    start = record.get("cube", record.get("object"))  # a task's trials: its object
    if start is None:
        return [np.nan, np.nan]
    x, y = start[:2]
    dx, dy = record.get("push", (0.0, 0.0))
    return [x + dx, y + dy]


def _figures(out: Path, policies: Sequence[str], trials: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(policies), figsize=(4 * len(policies), 3.6), squeeze=False)
    for ax, policy in zip(axes[0], policies, strict=True):
        records = [r for r in load_records(out / policy / "trials.jsonl") if r["trial"] < trials]
        cubes = np.array([_cube_xy(r) for r in records])
        pushed = any("push" in r for r in records)
        ok = np.array([bool(r["success"]) for r in records])
        task = any("object" in r for r in records)  # Can or Square: an object's start
        if len(records):
            won = "succeeded" if task else "lifted"
            ax.scatter(*cubes[ok].T * 100, s=6, c="tab:green", label=won)
            ax.scatter(*cubes[~ok].T * 100, s=10, c="tab:red", marker="x", label="failed")
        ax.set_title(f"{policy}: {ok.mean() if len(ok) else float('nan'):.1%} of {len(ok)}")
        where = "object" if task else "pushed cube" if pushed else "cube"
        ax.set_xlabel(f"{where} x (cm)")
        ax.set_ylabel(f"{where} y (cm)")
        ax.set_aspect("equal")
        ax.legend(loc="upper right", fontsize=7)
    fig.tight_layout()
    save_figure(fig, out / "success_map.png", dpi=120)

    shown = ["checkpoint"] if "checkpoint" in policies else list(policies)
    with_paths = [
        (policy, r)
        for policy in shown
        for r in load_records(out / policy / "trials.jsonl")
        if r.get("executed") and r.get("planned")
    ]
    if not with_paths:
        return
    fig, axes = plt.subplots(1, 2, figsize=(9, 4))
    for i, (policy, r) in enumerate(with_paths[: 2 * PATH_TRIALS]):
        color = f"C{i % 10}"
        planned, executed = np.array(r["planned"]), np.array(r["executed"])
        for ax, (a, b) in zip(axes, ((0, 2), (0, 1)), strict=True):
            ax.plot(planned[:, a], planned[:, b], "--", color=color, lw=1)
            ax.plot(executed[:, a], executed[:, b], "-", color=color, lw=1.2)
            cube = np.array(r.get("cube", r.get("object")), dtype=float)
            cube[:2] = _cube_xy(r)
            ax.plot(*cube[[a, b]], "s", color=color, ms=5)
        axes[0].plot([], [], "-", color=color, label=f"{policy} trial {r['trial']}")
    axes[0].set(xlabel="x (m)", ylabel="z (m)", title="side view: planned -- / executed -")
    axes[1].set(xlabel="x (m)", ylabel="y (m)", title="top view")
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, out / "paths.png", dpi=120)
