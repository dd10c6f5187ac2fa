"""The reports of ``stablenode evaluate``: the policies compared over a run's trial records.

Holds :func:`wilson_interval` (the 95% interval of a success rate) and :func:`summarize`, which
writes ``OUT/summary.json``, ``OUT/summary.md``, ``OUT/success_map.png`` (outcomes over the
cube rectangle, or over where pushed cubes ended up), ``OUT/paths.png`` (planned against
executed end-effector paths) and, for trials that record the object's heading (Square's nut),
the success rate by that heading (``OUT/success_by_heading.png`` and a table). Reads the
records with :func:`~stablenode_policy.eval.success.evaluate.load_records` and takes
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

__all__ = ["heading_bins", "summarize", "wilson_interval"]


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """95% Wilson score interval of a binomial proportion (``(0, 1)`` for ``n = 0``)."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def summarize(
    out: str | Path, policies: Sequence[str], trials: int, by_heading: bool = False
) -> dict[str, Any]:
    """Writes ``summary.json``, ``summary.md`` and the figures; returns the summary.
    ``by_heading``: also the success rate by the object's recorded heading."""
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
        if by_heading and records and all("object_yaw" in r for r in records):
            rows[policy]["by_heading"] = heading_bins(records)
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
    headed = [policy for policy, row in rows.items() if "by_heading" in row]
    if headed:
        lines += [
            "",
            f"success by the object's heading ({HEADING_BIN} degree bins, successes/trials):",
            "",
        ]
        starts = range(-180, 180, HEADING_BIN)
        lines.append("| policy | " + " | ".join(f"{a}..{a + HEADING_BIN}" for a in starts) + " |")
        lines.append("|---|" + "---|" * len(starts))
        for policy in headed:
            cells = (f"{k}/{n}" for k, n in rows[policy]["by_heading"])
            lines.append(f"| {policy} | " + " | ".join(cells) + " |")
    (out / "summary.md").write_text("\n".join(lines) + "\n")
    _figures(out, policies, trials)
    if headed:
        _heading_figure(out, {policy: rows[policy]["by_heading"] for policy in headed})
    return rows


#: The width of :func:`heading_bins`'s bins, degrees (a divisor of 360).
HEADING_BIN = 30


def heading_bins(records: Sequence[dict[str, Any]], width: int = HEADING_BIN) -> list[list[int]]:
    """``[successes, trials]`` in each ``width``-degree bin of the records' ``object_yaw``
    (radians), from -180 degrees up."""
    counts = [[0, 0] for _ in range(360 // width)]
    for r in records:
        degrees = (math.degrees(r["object_yaw"]) + 180.0) % 360.0
        cell = counts[min(int(degrees // width), len(counts) - 1)]
        cell[0] += bool(r["success"])
        cell[1] += 1
    return counts


def _heading_figure(out: Path, rows: dict[str, list[list[int]]]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 3.4))
    for policy, counts in rows.items():
        width = 360 // len(counts)
        centres = np.arange(-180 + width / 2, 180, width)
        rate = np.array([k / n if n else np.nan for k, n in counts])
        bands = np.array([wilson_interval(k, n) for k, n in counts])
        ax.plot(centres, 100 * rate, "o-", ms=4, label=policy)
        ax.fill_between(centres, 100 * bands[:, 0], 100 * bands[:, 1], alpha=0.15)
    ax.set(xlabel="object heading at reset (degrees)", ylabel="success (%)", ylim=(0, 102))
    ax.set_xticks(range(-180, 181, 45))
    ax.set_title("success by the object's heading (95% Wilson bands)")
    ax.legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    save_figure(fig, out / "success_by_heading.png", dpi=120)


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
