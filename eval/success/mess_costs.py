"""What each kind of mess in multi-operator demos costs an image-only policy: one model trained
without each kind, against one trained on demos drawn from all of them.

Run ``python -m stablenode_policy.eval.success.mess_costs --dataset datasets/lift_mh.hdf5`` on a
file of
``stablenode collect --operators better,okay,worse`` demos. Each demo's style
(``attrs["stablenode_style"]``) names its kinds of mess (:attr:`DemoStyle.mess
<stablenode_policy.datasets.scripted.DemoStyle.mess>`). For each kind the script writes a
robomimic filter key ``mess_without_<kind>`` of ``--demos`` demos drawn (seeded) from those
without it, and ``mess_any`` of as many drawn from all demos; it trains the same recipe on each
(``stablenode train --filter-key``, resumable) and measures the plans with
:mod:`~stablenode_policy.eval.success.plan_errors` (closing point against the cube, and the plan's
closing step: its pace). A kind costs what its absence gains. Every model sees the same number
of real demos, so the comparison is of what is in them, not of how many there are.
Records: ``OUT/<mask>.json`` per model and ``OUT/summary.md``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["demo_mess", "main", "write_masks"]

#: The recipe every model here trains with: ``stablenode train``'s default (the headline).
RECIPE_NAME = "image"


def demo_mess(path: str | Path) -> dict[str, tuple[str, ...]]:
    """Each demo's kinds of mess, from its recorded style; a demo without one is an error."""
    import h5py

    from stablenode_policy.datasets.scripted import DemoStyle

    out = {}
    with h5py.File(path, "r") as f:
        for name in f["data"]:
            raw = f[f"data/{name}"].attrs.get("stablenode_style")
            if raw is None:
                raise ValueError(f"{path}: data/{name} records no stablenode_style")
            out[name] = DemoStyle(**json.loads(raw)).mess
    return out


def write_masks(
    path: str | Path, n: int, seed: int = 0, mess: dict[str, tuple[str, ...]] | None = None
) -> dict[str, list[str]]:
    """Writes ``mask/mess_any`` and one ``mask/mess_without_<kind>`` per kind (spaces as
    underscores) into ``path``: ``n`` demos each, drawn with ``seed`` (``mess``: the demos'
    kinds, :func:`demo_mess`, read from ``path`` if not given). Returns the masks."""
    import h5py

    from stablenode_policy.datasets.scripted import MESS

    mess = demo_mess(path) if mess is None else mess
    names = sorted(mess, key=lambda s: int(s.rpartition("_")[2]))
    rng = np.random.default_rng(seed)
    pools = {"mess_any": names}
    for kind in MESS:
        pools[f"mess_without_{kind.replace(' ', '_')}"] = [m for m in names if kind not in mess[m]]
    masks = {}
    for key, pool in pools.items():
        if len(pool) < n:
            raise ValueError(f"{key}: only {len(pool)} demos to draw {n} from")
        picked = rng.choice(len(pool), n, replace=False)
        masks[key] = sorted((pool[i] for i in picked), key=lambda s: int(s.rpartition("_")[2]))
    with h5py.File(path, "a") as f:
        for key, chosen in masks.items():
            if f"mask/{key}" in f:
                del f[f"mask/{key}"]
            f.create_dataset(f"mask/{key}", data=np.array(chosen, dtype="S"))
    return masks


def _measure(
    dataset: Path,
    key: str,
    chosen: list[str],
    mess: dict[str, tuple[str, ...]],
    out: Path,
    runs: Path,
    trials: int,
) -> dict[str, Any]:
    import dataclasses

    from stablenode_policy.checkpoint import load_checkpoint
    from stablenode_policy.datasets.scripted import MESS
    from stablenode_policy.datasets.training_data import train_lift_from_file
    from stablenode_policy.eval.success.plan_errors import plan_errors
    from stablenode_policy.lift.model import LIFT_TRAIN
    from stablenode_policy.lift.recipes import LIFT_RECIPES

    record_path = out / f"{key}.json"
    if record_path.exists():
        return json.loads(record_path.read_text())
    recipe = LIFT_RECIPES[RECIPE_NAME].resolved()
    config = dataclasses.replace(LIFT_TRAIN, steps=recipe["steps"], lr_end=recipe["lr_end"])
    checkpoint = train_lift_from_file(
        dataset,
        runs / key,
        len(chosen),
        {"gripper": recipe["gripper"], "context_dims": recipe["context_dims"]},
        config,
        resume=True,
        augment=recipe["augment"],
        augment_rect=recipe["augment_rect"],
        augment_map=recipe["augment_map"],
        filter_key=key,
        progress=False,
        command=f"python -m stablenode_policy.eval.success.mess_costs (filter key {key})",
    )
    ckpt = load_checkpoint(checkpoint, kind="lift")
    records = plan_errors(checkpoint, trials, progress=False)
    lateral = np.array([r["lateral_mm"] for r in records])
    steps = np.array([r["closing_step"] for r in records])
    row = {
        "mask": key,
        "demos": chosen,
        "kinds": {k: sum(k in mess[m] for m in chosen) for k in MESS},
        "train_seconds": round(float(ckpt["train_seconds"]), 1),
        "final_loss": round(float(np.mean(ckpt["losses"][-20:])), 4),
        "trials": trials,
        "median_mm": round(float(np.median(lateral)), 2),
        "p95_mm": round(float(np.percentile(lateral, 95)), 2),
        "max_mm": round(float(lateral.max()), 2),
        "within_15mm": round(float(np.mean(lateral <= 15)), 4),
        "closing_step_median": float(np.median(steps)),
    }
    record_path.write_text(json.dumps(row, indent=1) + "\n")
    return row


def summary(rows: list[dict[str, Any]]) -> str:
    """The markdown table of :func:`main`'s rows (``mess_any`` first)."""
    lines = [
        "| model | demos with the kind | median error | 95th pct | within 15 mm | "
        "plan's closing step (median) | training |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        kind = r["mask"].removeprefix("mess_without_").replace("_", " ")
        label = "drawn from all demos" if r["mask"] == "mess_any" else f"without {kind}"
        counts = ", ".join(f"{k} {v}" for k, v in r["kinds"].items())
        lines.append(
            f"| {label} | {counts} | {r['median_mm']:.1f} mm | {r['p95_mm']:.1f} mm | "
            f"{r['within_15mm']:.1%} | {r['closing_step_median']:.0f} | "
            f"{r['train_seconds']:.0f} s |"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    from stablenode_policy.options import OPTIONS, HelpFormatter, integer

    p = argparse.ArgumentParser(
        prog="python -m stablenode_policy.eval.success.mess_costs",
        description=__doc__.split("\n\n")[0],
        formatter_class=HelpFormatter,
    )
    p.add_argument("--dataset", type=Path, default=Path("runs/datasets/lift_mh.hdf5"))
    p.add_argument("--demos", type=integer(2), default=50, help="real demos per model")
    OPTIONS["trials"].add(p, help="plans measured per model")
    OPTIONS["seed"].add(p, help="seeds the draws of the demos")
    p.add_argument("--only", default=None, help="comma-separated masks to run (default: all)")
    p.add_argument("--runs", type=Path, default=Path("runs/mess"), help="training folders")
    OPTIONS["out"].add(p, default=Path("runs/mess_costs"), help="folder for the records")
    args = p.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    mess = demo_mess(args.dataset)
    masks = write_masks(args.dataset, args.demos, args.seed, mess)
    keys = list(masks) if args.only is None else [k.strip() for k in args.only.split(",")]
    unknown = sorted(set(keys) - set(masks))
    if unknown:
        p.error(f"--only names unknown masks {unknown}; known: {sorted(masks)}")
    rows = []
    for key in keys:
        t0 = time.perf_counter()
        rows.append(_measure(args.dataset, key, masks[key], mess, args.out, args.runs,
                             args.trials))  # fmt: skip
        print(f"{key}: median {rows[-1]['median_mm']} mm ({time.perf_counter() - t0:.0f} s)")
    done = [json.loads((args.out / f"{k}.json").read_text()) for k in masks
            if (args.out / f"{k}.json").exists()]  # fmt: skip
    (args.out / "summary.md").write_text(summary(done))
    print(summary(done), end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
