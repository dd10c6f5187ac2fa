"""``stablenode demo``: train a StableNODE on one LASA shape and draw it (the core, end to end).

``--variant default`` (the package's LASA recipe) or ``--variant paper`` (the paper's LASA
settings: identity maps, average Hausdorff loss, dopri5, ``eps = 1e-5, alpha = 1e-3,
s = 20``); :data:`stablenode_policy.lasa_model.LASA_RECIPES` holds both. Training and scoring
are those of ``stablenode lasa`` (:func:`stablenode_policy.eval.lasa.training.train_lasa`), so the
two commands agree; reproductions are scored against the full 1000-sample demos in
millimetres.

Besides the figure (the fields drawn in output space) and the JSON record, the trained model is
saved as ``OUT/model.pt``, a checkpoint of kind ``"lasa"``
(:func:`stablenode_policy.lasa_model.build_lasa_model` restores it), for ``stablenode verify``.
Its ``latent_range`` is the per-dimension range of the demos' latent states.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from stablenode_policy.lasa_model import LASA_RECIPES
from stablenode_policy.options import OPTIONS, add_options

__all__ = ["add_arguments", "run"]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--shape", default="Angle", help="LASA shape name (default: Angle)")
    p.add_argument(
        "--variant",
        choices=tuple(LASA_RECIPES),
        default="default",
        help="StableNODE's LASA recipe (default: default)",
    )
    p.add_argument(
        "--steps", type=int, default=None, help="training steps (default: the recipe's, 400)"
    )
    p.add_argument(
        "--points", type=int, default=100, help="samples per demo used in training (default: 100)"
    )
    p.add_argument(
        "--lr", type=float, default=None, help="Adam learning rate (default: the recipe's, 5e-3)"
    )
    add_options(p, "seed", "no_progress")
    OPTIONS["out"].add(
        p, default=Path("runs/demo"), help="output folder for the figure, JSON and model.pt"
    )


def run(args: argparse.Namespace) -> int:
    from stablenode_policy.datasets.lasa import load_shape
    from stablenode_policy.eval.figures import plot_vector_fields
    from stablenode_policy.eval.lasa.training import evaluate_lasa, save_lasa_checkpoint, train_lasa

    if args.steps is not None and args.steps < 0:
        raise ValueError(f"--steps must be >= 0, got {args.steps}")
    shape = load_shape(args.shape)
    torch.set_num_threads(1)
    trained = train_lasa(
        "stablenode",
        shape,
        steps=args.steps,
        points=args.points,
        lr=args.lr,
        seed=args.seed,
        progress=not args.no_progress,
        variant=args.variant,
    )
    # Reproduce every demo from its initial point, for twice the demo's duration.
    repro_n, dtw, fd = evaluate_lasa(trained)
    repro_mm = shape.normalization.invert(repro_n)
    demos_n = shape.normalized()

    out = Path(args.out)
    fig = plot_vector_fields(
        trained.model,
        demos_n,
        repro_n,
        out / f"{args.shape}_fields.png",
        title=f"LASA {args.shape}",
    )
    losses = trained.losses
    record = {
        "shape": args.shape,
        "variant": args.variant,
        "steps": trained.settings["steps"],
        "train_seconds": round(trained.train_seconds, 2),
        "final_loss": losses[-1] if losses else None,
        "dtw_mm": dtw,
        "frechet_mm": fd,
        "median_dtw_mm": float(np.median(dtw)),
        "median_frechet_mm": float(np.median(fd)),
        "final_distance_to_attractor_mm": float(np.linalg.norm(repro_mm[:, -1], axis=-1).max()),
        "settings": trained.settings,
        "seed": args.seed,
    }
    (out / f"{args.shape}.json").write_text(json.dumps(record, indent=2))
    checkpoint = save_lasa_checkpoint(trained, out / "model.pt", seed=args.seed)
    print(
        f"{args.shape}: trained {trained.settings['steps']} steps in "
        f"{trained.train_seconds:.1f} s; median DTWD {record['median_dtw_mm']:.1f} mm, "
        f"median FD {record['median_frechet_mm']:.2f} mm; figure {fig}; checkpoint {checkpoint}"
    )
    return 0
