"""``stablenode demo``: train a StableNODE on one LASA shape and draw it (the core, end to end).

The paper's LASA settings: identity input and output maps, a feed-forward nominal field, a
convex ICNN Lyapunov function at the attractor, the average Hausdorff loss, dopri5, and
``eps = 1e-5, alpha = 1e-3, s = 20``. Training uses every demo's first point as the initial
state and a downsampled copy of the demos; reproductions are scored against the full
1000-sample demos in millimetres.
"""

from __future__ import annotations

import argparse
import json
import time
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
    p.add_argument("--out", default="runs/demo", help="output folder for the figure and JSON")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")


def run(args: argparse.Namespace) -> int:
    from stablenode_policy import MLP, ConvexLyapunov, StableDynamics, StableNODE
    from stablenode_policy.datasets.lasa import downsample, load_shape
    from stablenode_policy.eval.figures import plot_vector_fields
    from stablenode_policy.eval.metrics import dtw_distance, frechet_distance
    from stablenode_policy.train import TrainConfig, fit

    if args.steps < 0:
        raise ValueError(f"--steps must be >= 0, got {args.steps}")
    shape = load_shape(args.shape)
    torch.manual_seed(args.seed)
    torch.set_num_threads(1)
    demos_n = shape.normalized()  # (7, 1000, 2) in [-1, 1]^2, attractor at 0
    times = shape.times - shape.times[:, :1]
    train_pos, _ = downsample(demos_n, times, args.points)
    duration = float(times[:, -1].mean())

    dyn = StableDynamics(
        MLP(2, 2, (64, 64)), ConvexLyapunov(2, torch.zeros(2)), alpha=1e-3, eps=1e-5, s=20.0
    )
    model = StableNODE(dyn, rtol=1e-4, atol=1e-5)
    demos_t = torch.as_tensor(train_pos, dtype=torch.float32)
    # Train past the demos' end: the extra points must stay at the attractor, so the loss also
    # penalizes overshoot (the demos stop there; AHD ignores timing otherwise).
    t = torch.linspace(0.0, 1.5 * duration, args.points)
    config = TrainConfig(steps=args.steps, lr=args.lr, seed=args.seed)
    t0 = time.perf_counter()
    losses = fit(model, demos_t[:, 0], demos_t, t, config, progress=not args.no_progress)
    train_s = time.perf_counter() - t0

    # Reproduce every demo from its initial point, for twice the demo's duration.
    t_eval = torch.linspace(0.0, 2 * duration, 1000)
    with torch.no_grad():
        repro_n = model(torch.as_tensor(demos_n[:, 0], dtype=torch.float32), t_eval).numpy()
    repro_mm = shape.normalization.invert(repro_n.astype(np.float64))
    dtw = [dtw_distance(repro_mm[k], shape.positions[k]) for k in range(len(repro_mm))]
    fd = [frechet_distance(repro_mm[k], shape.positions[k]) for k in range(len(repro_mm))]

    out = Path(args.out)
    fig = plot_vector_fields(
        dyn, demos_n, repro_n, out / f"{args.shape}_fields.png", title=f"LASA {args.shape}"
    )
    record = {
        "shape": args.shape,
        "steps": args.steps,
        "train_seconds": round(train_s, 2),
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
    print(
        f"{args.shape}: trained {args.steps} steps in {train_s:.1f} s; median DTWD "
        f"{record['median_dtw_mm']:.1f} mm, median FD {record['median_frechet_mm']:.2f} mm; "
        f"figure {fig}"
    )
    return 0
