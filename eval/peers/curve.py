"""Success against training cost: peers' checkpoints along their training and StableNODE's
checkpoints, evaluated on the same seeded trials, in one figure.

``stablenode baseline curve --run runs/bc_rnn_image --stablenode checkpoints/lift120_image.pt``
picks, from each BC-RNN run (:mod:`stablenode_policy.baselines.bc_rnn`), the checkpoint nearest
after every ``--every-cpu-hours`` of training and the last one, runs ``--trials`` seeded trials
of each through :func:`~stablenode_policy.eval.success.evaluate.evaluate` (resumable: a
stopped curve picks up where it was), runs the same trials of each StableNODE checkpoint, and writes
``OUT/curve.json`` (one point per checkpoint: training CPU-seconds, successes, Wilson interval,
ms per control step), ``OUT/curve.md`` and ``OUT/curve.png``. A checkpoint evaluated here before
whose weights are gone is read back from its trial records, so ``--run`` may name a run's
committed records (``baseline bc-rnn --records``) and the curve is drawn again from ``OUT``'s
records alone, anywhere. ``--wrist`` evaluates the StableNODE checkpoints with a wrist-camera
grasp correction (Square's, ``stablenode wrist``), whose cost is added to theirs.

Training cost is CPU-seconds of the training process (all its threads): a BC-RNN run's
``models/*.json`` sidecars, a StableNODE checkpoint's ``train_cpu_seconds``; a checkpoint
trained before that was recorded gives its wall-clock ``train_seconds`` when its command line
says ``--threads 1`` (one thread: CPU time and wall time agree), and is left off otherwise.
A wrist corrector's cost is its fit's and its training views' (rendering them) CPU-seconds, both
in its checkpoint's metrics; one made before the views' were recorded leaves the point off.
"""

from __future__ import annotations

import itertools
import json
import shlex
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["pick_checkpoints", "stablenode_cost", "training_curve", "wrist_cost"]


def pick_checkpoints(
    run: Path, every_cpu_hours: float, done: Path | None = None
) -> list[tuple[Path, dict[str, Any]]]:
    """A BC-RNN run's checkpoints to evaluate: the first at or after each multiple of
    ``every_cpu_hours`` of training CPU time, and the last; with their sidecar records. Those
    with a folder in ``done`` (evaluated before, when another was the last) stay on the
    curve, their weights there or not: ``run`` may be a run's committed records alone
    (``meta.json`` and the ``models/*.json`` sidecars), the weights left behind on another
    machine."""
    saved = [
        (sidecar.with_suffix(".pth"), json.loads(sidecar.read_text()))
        for sidecar in sorted(run.glob("models/model_step_*.json"))
    ]
    present = [(path, meta) for path, meta in saved if path.exists()]
    evaluated = [(p, m) for p, m in saved if done is not None and (done / p.stem).is_dir()]
    if not present and not evaluated:
        raise ValueError(
            f"{run} holds no checkpoints (models/model_step_*.pth with .json)"
            + (f" and none was evaluated in {done}" if done is not None else "")
        )
    picked, mark = [], every_cpu_hours * 3600
    for path, meta in present:
        if meta["cpu_s"] >= mark:
            picked.append((path, meta))
            while mark <= meta["cpu_s"]:
                mark += every_cpu_hours * 3600
    if present and (not picked or picked[-1][0] != present[-1][0]):
        picked.append(present[-1])
    chosen = {path for path, _ in picked}
    picked += [(path, meta) for path, meta in evaluated if path not in chosen]
    picked.sort(key=lambda pm: pm[1]["cpu_s"])
    return picked


def stablenode_cost(checkpoint: Path) -> float | None:
    """A StableNODE checkpoint's training CPU-seconds (module docstring), or ``None``."""
    from stablenode_policy.checkpoint import load_checkpoint

    ckpt = load_checkpoint(checkpoint, kind="lift")
    if "train_cpu_seconds" in ckpt:
        return float(ckpt["train_cpu_seconds"])
    tokens = shlex.split(str(ckpt.get("command") or ""))
    one_thread = any(a == "--threads" and b == "1" for a, b in itertools.pairwise(tokens))
    return float(ckpt["train_seconds"]) if one_thread else None


def wrist_cost(wrist: Path) -> float | None:
    """A wrist corrector's training CPU-seconds (module docstring), or ``None``."""
    from stablenode_policy.checkpoint import load_checkpoint

    metrics = load_checkpoint(wrist, kind="wrist").get("metrics") or {}
    fit, views = metrics.get("train_cpu_seconds"), metrics.get("views_cpu_seconds")
    return None if fit is None or views is None else float(fit) + float(views)


def _point(
    out: Path,
    name: str,
    checkpoint: Path,
    trials: int,
    workers: int,
    task: str,
    horizon: int | None,
    wrist: Path | None = None,
) -> dict[str, Any]:
    from stablenode_policy.eval.success.evaluate import evaluate
    from stablenode_policy.eval.success.scene import scene_of

    if task == "lift":
        where: dict[str, Any] = {"lift_config": scene_of(checkpoint, horizon=horizon)}
    else:
        where = {"task": task, "task_config": {} if horizon is None else {"horizon": horizon}}
    records = evaluate(
        out / name,
        "checkpoint",
        trials,
        seed=0,
        workers=workers,
        checkpoint=str(checkpoint),
        progress=False,
        wrist=None if wrist is None else str(wrist),
        **where,
    )
    return _of_records(records, str(checkpoint), Path(checkpoint).stat().st_size)


def _of_records(records: list[dict[str, Any]], checkpoint: str, size: int | None) -> dict[str, Any]:
    """A curve point from a checkpoint's trial records (``size``: the file's bytes)."""
    from stablenode_policy.eval.success.report import wilson_interval

    k = sum(bool(r["success"]) for r in records)
    ms = [r["policy_ms"] for r in records if "policy_ms" in r]
    steps = sorted(r["steps"] for r in records if r["success"])
    return {
        "checkpoint": checkpoint,
        "trials": len(records),
        "successes": k,
        "wilson95": [round(v, 4) for v in wilson_interval(k, len(records))],
        "errors": sum(r.get("error") is not None for r in records),
        "policy_ms_per_step": round(sum(ms) / len(ms), 2) if ms else None,
        "median_steps": float(np.median(steps)) if steps else None,
        "checkpoint_mb": None if size is None else round(size / 1e6, 2),
    }


def _recorded_point(
    folder: Path, trials: int, sidecar: dict[str, Any], before: dict[str, Any] | None
) -> dict[str, Any]:
    """The point of a checkpoint whose weights are gone, from its trials in ``folder`` (where
    :func:`_point` evaluated it); its size from the sidecar, else from the curve's earlier
    ``curve.json`` point ``before``."""
    from stablenode_policy.eval.success.evaluate import load_records

    settings = json.loads((folder / "checkpoint" / "run.json").read_text())
    recorded, digest = settings.get("checkpoint_sha256"), sidecar.get("sha256")
    if recorded and digest and recorded != digest:
        raise ValueError(f"{folder}: its trials are another file's than step {sidecar['step']}'s")
    records = [
        r for r in load_records(folder / "checkpoint" / "trials.jsonl") if r["trial"] < trials
    ]
    if len(records) < trials:
        raise ValueError(
            f"{folder}: the checkpoint's weights are not here and only {len(records)} of its "
            f"{trials} trials are recorded"
        )
    size = sidecar.get("bytes")
    if size is None and before and before.get("checkpoint_mb") is not None:
        size = round(before["checkpoint_mb"] * 1e6)
    return _of_records(records, settings["checkpoint"], size)


def training_curve(
    out: str | Path,
    runs: Sequence[str | Path],
    stablenode: Sequence[str | Path] = (),
    *,
    trials: int = 50,
    every_cpu_hours: float = 1.0,
    workers: int = 1,
    task: str = "lift",
    horizon: int | None = None,
    wrist: str | Path | None = None,
) -> dict[str, Any]:
    """Evaluates (or resumes) the curve's points and writes its records and figure: on
    ``task``'s seeded trials (``"lift"``, ``"can"``, ``"square"``), each checkpoint refused
    unless trained on that task's demos; ``horizon`` shortens the episodes (default: the
    scene's or the task's own); ``wrist``, a corrector the StableNODE checkpoints run with."""
    wrist = None if wrist is None else Path(wrist)
    if wrist is not None and not stablenode:
        raise ValueError("wrist corrects StableNODE checkpoints' plans: give one (stablenode)")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    curve: dict[str, Any] = {"trials": trials, "seed": 0, "peers": {}, "stablenode": []}
    if task != "lift":  # recorded only off Lift, so Lift's curves read as they were
        curve["task"] = task
    before = {}  # the points of an earlier curve.json here, by run and checkpoint file
    if (out / "curve.json").exists():
        for name, peer in json.loads((out / "curve.json").read_text())["peers"].items():
            before |= {(name, Path(pt["checkpoint"]).name): pt for pt in peer["points"]}
    runs = [Path(run) for run in runs]
    names = [run.name for run in runs]
    if len(set(names)) < len(names):
        raise ValueError(f"two runs share a folder name ({names}): the curve keys runs by it")
    for run in runs:
        meta = json.loads((run / "meta.json").read_text())
        label = f"BC-RNN {meta['kind']}" + (f" ({meta['backbone']})" if meta["backbone"] else "")
        label = label.replace("low_dim", "low-dim (object state)")
        points = []
        for path, saved in pick_checkpoints(run, every_cpu_hours, out / run.name):
            name = f"{run.name}/{path.stem}"
            if path.exists():
                point = _point(out, name, path, trials, workers, task, horizon)
            else:
                point = _recorded_point(
                    out / name, trials, saved, before.get((run.name, path.name))
                )
            points.append({"step": saved["step"], "cpu_s": saved["cpu_s"], **point})
            print(f"{label} step {saved['step']}: {point['successes']}/{point['trials']}")
        curve["peers"][run.name] = {"label": label, "meta": meta, "points": points}
    labels = [peer["label"] for peer in curve["peers"].values()]
    for name, peer in curve["peers"].items():  # two runs of one agent: told apart by folder
        if labels.count(peer["label"]) > 1:
            peer["label"] += f", {name}"
    extra = 0.0 if wrist is None else wrist_cost(wrist)
    for checkpoint in map(Path, stablenode):
        cost = stablenode_cost(checkpoint)
        cost = None if cost is None or extra is None else cost + extra
        name = f"stablenode/{checkpoint.parent.name}_{checkpoint.stem}"
        name += "" if wrist is None else f"+{wrist.stem}"
        point = _point(out, name, checkpoint, trials, workers, task, horizon, wrist)
        if wrist is not None:
            point["wrist"] = str(wrist)
        curve["stablenode"].append({"cpu_s": cost, **point})
        print(f"StableNODE {checkpoint}: {point['successes']}/{point['trials']}")
    (out / "curve.json").write_text(json.dumps(curve, indent=1) + "\n")
    (out / "curve.md").write_text(_table(curve))
    _figure(curve, out / "curve.png")
    return curve


def _table(curve: dict[str, Any]) -> str:
    lines = [
        f"Success on trials 0-{curve['trials'] - 1} (seeds 0-{curve['trials'] - 1}) against "
        "training CPU time.",
        "",
        f"| agent | checkpoint | training CPU-h | success | 95% Wilson | median steps to "
        f"{'success' if 'task' in curve else 'lift'} | ms per step | checkpoint MB | errors |",
        "|---|---|---:|---:|---|---:|---:|---:|---:|",
    ]
    rows = [(p["label"], pt) for p in curve["peers"].values() for pt in p["points"]]
    rows += [("StableNODE", pt) for pt in curve["stablenode"]]
    for label, pt in rows:
        cpu = "-" if pt["cpu_s"] is None else f"{pt['cpu_s'] / 3600:.2f}"
        lo, hi = pt["wilson95"]
        ms = "-" if pt["policy_ms_per_step"] is None else f"{pt['policy_ms_per_step']:.1f}"
        steps = "-" if pt.get("median_steps") is None else f"{pt['median_steps']:.0f}"
        size = "-" if pt.get("checkpoint_mb") is None else f"{pt['checkpoint_mb']:.1f}"
        lines.append(
            f"| {label} | `{Path(pt['checkpoint']).name}` | {cpu} | "
            f"{pt['successes']}/{pt['trials']} | {lo:.1%} - {hi:.1%} | {steps} | {ms} | {size} "
            f"| {pt['errors']} |"
        )
    return "\n".join(lines) + "\n"


def _figure(curve: dict[str, Any], path: Path) -> None:
    import matplotlib
    import matplotlib.ticker

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from stablenode_policy.records import save_figure

    def bars(points: list[dict[str, Any]]) -> tuple[list[float], list[float], list[list[float]]]:
        x = [p["cpu_s"] / 3600 for p in points]
        y = [p["successes"] / p["trials"] for p in points]
        lo = [yy - p["wilson95"][0] for yy, p in zip(y, points, strict=True)]
        hi = [p["wilson95"][1] - yy for yy, p in zip(y, points, strict=True)]
        return x, y, [lo, hi]

    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for peer in curve["peers"].values():
        x, y, err = bars(peer["points"])
        ax.errorbar(x, y, yerr=err, marker="o", capsize=3, label=peer["label"])
    points = [p for p in curve["stablenode"] if p["cpu_s"] is not None]
    if points:
        x, y, err = bars(points)
        ax.errorbar(
            x, y, yerr=err, marker="*", markersize=12, ls="none", capsize=3, color="black",
            label="StableNODE (image only)",
        )  # fmt: skip
        # the yardstick: a peer given ten times StableNODE's mean training cost
        ax.axvline(10 * float(np.mean(x)), color="grey", ls="--", lw=1,
                   label="10x StableNODE's training")  # fmt: skip
    ax.set_xlabel("training CPU-hours (log scale)")
    ax.set_ylabel(f"success on {curve['trials']} seeded trials")
    ax.set_ylim(-0.03, 1.03)
    ax.set_xscale("log")
    ticks = [0.05, 0.1, 0.2, 0.5, 1, 2, 5, 10, 20, 50]
    ax.xaxis.set_major_locator(matplotlib.ticker.FixedLocator(ticks))
    ax.xaxis.set_major_formatter(matplotlib.ticker.FuncFormatter(lambda v, _: f"{v:g}"))
    ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
    ax.grid(alpha=0.3)
    ax.legend(loc="center left", fontsize="small")
    task = curve.get("task", "lift").capitalize()
    ax.set_title(f"{task}, same demos and trials: success against training cost")
    save_figure(fig, path)
