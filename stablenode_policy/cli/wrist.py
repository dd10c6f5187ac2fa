"""``stablenode wrist``: train Square's wrist-camera grasp correction
(:mod:`stablenode_policy.lift.wrist`).

The views come from the simulator (:func:`~stablenode_policy.datasets.wrist_views.wrist_views`):
``--scenes`` hand poses above Square's table, ``--views`` nut placements under each, and as
many held-out views (``--test-scenes``, another seed) to measure the fit on. Both are kept in
``OUT/views.npz`` and ``OUT/test_views.npz`` and read again by a later run. The corrector goes
to ``OUT/wrist.pt``; its errors on the held-out views to ``OUT/metrics.json``.

.. code-block:: bash

    stablenode wrist --out runs/square_wrist
    stablenode evaluate --task square --checkpoint checkpoints/square200_image.pt \\
        --wrist runs/square_wrist/wrist.pt
"""

from __future__ import annotations

import argparse
import json
import math
import shlex
import sys
import time
from pathlib import Path

import numpy as np

__all__ = ["add_arguments", "run"]


def add_arguments(p: argparse.ArgumentParser) -> None:
    from stablenode_policy.lift.wrist import WRIST_STEPS
    from stablenode_policy.options import OPTIONS, add_options, integer, number

    p.add_argument("--scenes", type=integer(1), default=500, help="hand poses to train on")
    p.add_argument("--views", type=integer(1), default=10, help="nut placements under each pose")
    p.add_argument(
        "--test-scenes", type=integer(1), default=60, help="held-out hand poses to measure on"
    )
    p.add_argument("--steps", type=integer(1), default=WRIST_STEPS, help="Adam steps")
    p.add_argument(
        "--turn",
        type=number(0, 90, strict=True),
        default=90.0,
        metavar="DEG",
        help="the views' largest turn of the handle from the hand's heading, degrees: the "
        "largest heading error of a plan the correction can see (90: every heading)",
    )
    p.add_argument(
        "--reach",
        type=number(0, 200, strict=True),
        default=45.0,
        metavar="MM",
        help="the views' largest distance of the handle site from the hand in the table plane, "
        "millimetres: the farthest plan the correction can see",
    )
    OPTIONS["seed"].add(p, help="seeds the views (the held-out ones SEED + 1) and the weights")
    OPTIONS["out"].add(p, default=Path("runs/square_wrist"), help="folder for the corrector")
    add_options(p, "threads", "no_progress")


#: The views files' layout (their ``labels`` as ``wrist_views`` gives them now: the handle's
#: direction); a file of another layout is made again.
VIEWS_LAYOUT = 2


def _views(
    path: Path, scenes: int, views: int, seed: int, turn: float, reach: float, progress: bool
) -> dict:
    from tqdm.auto import tqdm

    from stablenode_policy.datasets.wrist_views import wrist_views

    if path.exists():
        with np.load(path) as data:  # made with the same counts and turn: read again
            made = float(data["turn"]) if "turn" in data else math.radians(30.0)
            layout = int(data["layout"]) if "layout" in data else 1
            was = float(data["reach"]) if "reach" in data else 0.045
            same = len(data["labels"]) == scenes * views and abs(made - turn) < 1e-9
            same = same and abs(was - reach) < 1e-9
            if same and layout == VIEWS_LAYOUT:
                return dict(data)
    cpu0 = time.process_time()
    with tqdm(total=scenes * views, desc=path.stem, unit="view", disable=not progress) as bar:
        made = wrist_views(
            scenes, views, seed, progress=lambda n: bar.update(n - bar.n), turn=turn, reach=reach
        )
    made["cpu_seconds"] = np.array(time.process_time() - cpu0)
    made["turn"], made["reach"] = np.array(turn), np.array(reach)
    made["layout"] = np.array(VIEWS_LAYOUT)
    tmp = path.with_suffix(".tmp.npz")
    np.savez_compressed(tmp, **made)
    tmp.replace(path)
    return made


def run(args: argparse.Namespace) -> int:
    import torch
    from tqdm.auto import tqdm

    from stablenode_policy.lift.wrist import save_wrist, train_wrist, view_errors

    if args.threads is not None:
        torch.set_num_threads(args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    progress = not args.no_progress
    turn, reach = math.radians(args.turn), args.reach / 1000
    train = _views(out / "views.npz", args.scenes, args.views, args.seed, turn, reach, progress)
    test = _views(
        out / "test_views.npz", args.test_scenes, args.views, args.seed + 1, turn, reach, progress
    )
    t0, cpu0 = time.perf_counter(), time.process_time()
    with tqdm(total=args.steps, desc="wrist", disable=not progress) as bar:
        corrector, losses = train_wrist(
            train["frames"],
            train["labels"],
            args.steps,
            args.seed,
            progress=lambda step, loss: (bar.update(1), bar.set_postfix(loss=f"{loss:.4f}")),
        )
    seconds, cpu = time.perf_counter() - t0, time.process_time() - cpu0
    metrics = {
        "command": shlex.join(["stablenode", *getattr(args, "argv", sys.argv[1:])]),
        "train_views": len(train["labels"]),
        "turn_deg": args.turn,
        "reach_mm": args.reach,
        "steps": args.steps,
        "train_seconds": round(seconds, 1),
        "train_cpu_seconds": round(cpu, 1),
        # Making the training views (rendering them): part of the corrector's cost; unknown
        # (None) for views files made before they recorded it.
        "views_cpu_seconds": (
            round(float(train["cpu_seconds"]), 1) if "cpu_seconds" in train else None
        ),
        "final_loss": float(np.mean(losses[-50:])),
        "held_out": view_errors(corrector, test["frames"], test["labels"]),
        "training_views": view_errors(corrector, train["frames"][:1000], train["labels"][:1000]),
    }
    save_wrist(out / "wrist.pt", corrector, losses=losses, metrics=metrics)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    held = metrics["held_out"]
    side = held.get("side_right")
    print(
        f"wrote {out / 'wrist.pt'}: {args.steps} steps in {seconds:.0f} s; held-out views: "
        f"grasp {held['grasp_mm']['median']:.1f} mm (95th percentile "
        f"{held['grasp_mm']['p95']:.1f}), heading {held['heading_deg']['median']:.1f} degrees "
        f"({held['heading_deg']['p95']:.1f})"
        + ("" if side is None else f", the ring's side {100 * side:.1f}% right")
    )
    return 0
