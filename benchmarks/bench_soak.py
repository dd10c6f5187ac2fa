"""Soak: does one evaluation worker stay flat over thousands of trials?

Run ``python benchmarks/bench_soak.py --out eval/results/soak``. One process runs
the trials of ``stablenode evaluate`` one after another through the same
:class:`~stablenode_policy.eval.success.trials.TrialRunner` a worker uses (the checkpoint's
policy, its simulator, trial ``i`` with seed ``i``): ``--soft`` trials with soft resets, then
``--hard`` trials with hard resets (a new MuJoCo model and render context each episode, where
offscreen renderers are known to leak). Every ``--every`` trials it samples the process's resident
memory (RSS), open file descriptors and threads. It writes ``OUT/soak.jsonl`` (one sample per line,
as they come), ``OUT/soak.json`` (the verdict) and ``OUT/soak.png`` (the curves), and prints, per
phase, the RSS growth from trial ``--settle`` to the end against the 50 MB target and the
change in descriptors and threads (target: none).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

__all__ = ["main", "soak"]

#: RSS growth allowed from the settled trial to the end of a phase, bytes.
RSS_TARGET = 50 * 2**20


def _sample(process: Any, phase: str, trial: int, t0: float) -> dict[str, Any]:
    return {
        "phase": phase,
        "trial": trial,
        "rss": process.memory_info().rss,
        "fds": process.num_fds(),
        "threads": process.num_threads(),
        "seconds": round(time.perf_counter() - t0, 2),
    }


def soak(
    out: str | Path,
    checkpoint: str = "checkpoints/lift120.pt",
    soft: int = 5000,
    hard: int = 1000,
    every: int = 100,
    settle: int = 500,
    progress: bool = True,
) -> dict[str, Any]:
    """Runs the soak; returns the verdict per phase (also written to ``OUT/soak.json``)."""
    import psutil
    import torch
    from tqdm.auto import tqdm

    from stablenode_policy.eval.success.scene import scene_of
    from stablenode_policy.eval.success.trials import TrialRunner

    torch.set_num_threads(1)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    process = psutil.Process()
    samples: list[dict[str, Any]] = []
    t0 = time.perf_counter()
    with (out / "soak.jsonl").open("w") as log:
        for phase, trials, distribution in (
            ("soft", soft, "checkpoint"),
            ("hard", hard, "robosuite"),
        ):
            if trials == 0:
                continue
            spec = {
                "policy": "checkpoint",
                "checkpoint": str(checkpoint),
                "gripper": None,
                "lift_config": scene_of(Path(checkpoint), distribution),
                "video": 0,
                "out": str(out),
            }
            runner = TrialRunner(spec)
            successes = 0
            for trial in tqdm(range(trials), desc=phase, disable=not progress):
                record = runner.run(trial, trial)
                successes += bool(record["success"])
                if (trial + 1) % every == 0 or trial == 0:
                    sample = _sample(process, phase, trial + 1, t0) | {"successes": successes}
                    samples.append(sample)
                    log.write(json.dumps(sample) + "\n")
                    log.flush()
            runner.close()
    verdict = _verdict(samples, settle)
    (out / "soak.json").write_text(json.dumps(verdict, indent=1) + "\n")
    _plot(samples, out / "soak.png", settle)
    return verdict


def _verdict(samples: list[dict[str, Any]], settle: int) -> dict[str, Any]:
    verdict = {}
    for phase in ("soft", "hard"):
        rows = [s for s in samples if s["phase"] == phase]
        if not rows:
            continue
        settled = next((s for s in rows if s["trial"] >= settle), rows[0])
        last = rows[-1]
        verdict[phase] = {
            "trials": last["trial"],
            "successes": last["successes"],
            "settled_at": settled["trial"],
            "rss_growth_mb": round((last["rss"] - settled["rss"]) / 2**20, 2),
            "rss_target_mb": RSS_TARGET / 2**20,
            "fds_change": last["fds"] - settled["fds"],
            "threads_change": last["threads"] - settled["threads"],
            "seconds": last["seconds"],
        }
        v = verdict[phase]
        v["flat"] = (
            v["rss_growth_mb"] * 2**20 < RSS_TARGET
            and v["fds_change"] <= 0
            and v["threads_change"] <= 0
        )
    return verdict


def _plot(samples: list[dict[str, Any]], path: Path, settle: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(12, 3.4))
    for phase, colour in (("soft", "tab:blue"), ("hard", "tab:red")):
        rows = [s for s in samples if s["phase"] == phase]
        if not rows:
            continue
        trials = [s["trial"] for s in rows]
        label = f"{phase} resets"
        axes[0].plot(trials, [s["rss"] / 2**20 for s in rows], color=colour, label=label)
        axes[1].plot(trials, [s["fds"] for s in rows], color=colour, label=label)
        axes[2].plot(trials, [s["threads"] for s in rows], color=colour, label=label)
    for ax, title in zip(axes, ("RSS (MB)", "open file descriptors", "threads"), strict=True):
        ax.axvline(settle, color="0.7", lw=0.8, ls="--")
        ax.set_xlabel("trial")
        ax.set_title(title)
    axes[0].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    from stablenode_policy.options import OPTIONS, HelpFormatter, integer

    p = argparse.ArgumentParser(
        prog="python benchmarks/bench_soak.py",
        description=__doc__.split("\n\n")[0],
        formatter_class=HelpFormatter,
    )
    p.add_argument("--checkpoint", default="checkpoints/lift120.pt", help="the policy")
    p.add_argument("--soft", type=integer(0), default=5000, help="soft-reset trials")
    p.add_argument("--hard", type=integer(0), default=1000, help="hard-reset trials")
    p.add_argument("--every", type=integer(1), default=100, help="trials between samples")
    p.add_argument("--settle", type=integer(0), default=500, help="growth is counted from here")
    OPTIONS["out"].add(p, default=Path("runs/soak"), help="folder for the records")
    OPTIONS["no_progress"].add(p)
    args = p.parse_args(argv)
    verdict = soak(
        args.out, args.checkpoint, args.soft, args.hard, args.every, args.settle,
        not args.no_progress,
    )  # fmt: skip
    for phase, v in verdict.items():
        print(
            f"{phase}: {v['trials']} trials ({v['successes']} lifted) in {v['seconds']:.0f} s; "
            f"RSS {v['rss_growth_mb']:+.1f} MB from trial {v['settled_at']} (target < "
            f"{v['rss_target_mb']:.0f}), descriptors {v['fds_change']:+d}, threads "
            f"{v['threads_change']:+d}: {'flat' if v['flat'] else 'GROWS'}"
        )
    return 0 if all(v["flat"] for v in verdict.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
