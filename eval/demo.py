"""``stablenode demo``: train a StableNODE on one LASA shape and draw it (the core, end to end).

The paper's LASA settings: identity input and output maps, a feed-forward nominal field, a
convex ICNN Lyapunov function at the attractor, the average Hausdorff loss, dopri5, and
``eps = 1e-5, alpha = 1e-3, s = 20``. Training uses every demo's first point as the initial
state and a downsampled copy of the demos; reproductions are scored against the full
1000-sample demos in millimetres. Training and scoring are those of ``stablenode lasa``
(:func:`stablenode_policy.eval.lasa_bench.train_lasa`), so the two commands agree.

Besides the figure and the JSON record, the trained model is saved as ``OUT/model.pt``, a
checkpoint of kind ``"lasa"`` (:func:`stablenode_policy.lasa_model.build_lasa_model` restores
it), for ``stablenode verify``. Its ``latent_range`` is the per-dimension range of the training
demos, which for LASA's identity maps is the range of latent states seen in training.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

__all__ = ["add_arguments", "run"]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--shape", default="Angle", help="LASA shape name (default: Angle)")
    p.add_argument("--steps", type=int, default=300, help="training steps (default: 300)")
    p.add_argument("--points", type=int, default=100, help="samples per demo used in training")
    p.add_argument("--lr", type=float, default=5e-3, help="Adam learning rate")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--out", default="runs/demo", help="output folder for the figure, JSON and model.pt"
    )
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")


def run(args: argparse.Namespace) -> int:
    from stablenode_policy.checkpoint import code_revision, save_checkpoint
    from stablenode_policy.datasets.lasa import downsample, load_shape
    from stablenode_policy.eval.figures import plot_vector_fields
    from stablenode_policy.eval.lasa_bench import evaluate_lasa, train_lasa
    from stablenode_policy.lasa_model import LasaModelConfig

    if args.steps < 0:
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
    )
    # Reproduce every demo from its initial point, for twice the demo's duration.
    repro_n, dtw, fd = evaluate_lasa(trained)
    repro_mm = shape.normalization.invert(repro_n)
    dyn = trained.model.dynamics
    demos_n = shape.normalized()

    out = Path(args.out)
    fig = plot_vector_fields(
        dyn, demos_n, repro_n, out / f"{args.shape}_fields.png", title=f"LASA {args.shape}"
    )
    losses = trained.losses
    record = {
        "shape": args.shape,
        "steps": args.steps,
        "train_seconds": round(trained.train_seconds, 2),
        "final_loss": losses[-1] if losses else None,
        "dtw_mm": dtw,
        "frechet_mm": fd,
        "median_dtw_mm": float(np.median(dtw)),
        "median_frechet_mm": float(np.median(fd)),
        "final_distance_to_attractor_mm": float(np.linalg.norm(repro_mm[:, -1], axis=-1).max()),
        "settings": {"alpha": dyn.alpha, "eps": dyn.eps, "s": dyn.s, "points": args.points},
        "seed": args.seed,
    }
    (out / f"{args.shape}.json").write_text(json.dumps(record, indent=2))
    train_pos, _ = downsample(demos_n, shape.times - shape.times[:, :1], args.points)
    checkpoint = save_checkpoint(
        out / "model.pt",
        "lasa",
        model_config=LasaModelConfig(
            alpha=dyn.alpha,
            eps=dyn.eps,
            s=dyn.s,
            rtol=trained.model.solver.rtol,
            atol=trained.model.solver.atol,
        ).to_dict(),
        state_dict=trained.model.state_dict(),
        latent_range={
            "low": train_pos.reshape(-1, 2).min(0).tolist(),
            "high": train_pos.reshape(-1, 2).max(0).tolist(),
        },
        shape=args.shape,
        # Mean demo duration (ODE time units): how long a reproduction takes.
        duration=float((shape.times[:, -1] - shape.times[:, 0]).mean()),
        normalization={
            "scale": shape.normalization.scale,
            "offset": shape.normalization.offset.tolist(),
        },
        steps=args.steps,
        points=args.points,
        lr=args.lr,
        seed=args.seed,
        losses=losses,
        train_seconds=trained.train_seconds,
        revision=code_revision(),
    )
    print(
        f"{args.shape}: trained {args.steps} steps in {trained.train_seconds:.1f} s; median DTWD "
        f"{record['median_dtw_mm']:.1f} mm, median FD {record['median_frechet_mm']:.2f} mm; "
        f"figure {fig}; checkpoint {checkpoint}"
    )
    return 0
