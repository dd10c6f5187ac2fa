r"""``stablenode lasa-two``: one StableNODE with two attractors, trained on two LASA shapes (the
paper's Fig. 6), and the contours of its Lyapunov function with their critical points (Fig. 3a).

Both shapes are normalized as in :mod:`stablenode_policy.datasets.lasa` (each to its own scale,
ending at the origin); the second is then translated so that its demos end at
:math:`x^*_2 = [0, -0.2]`, the first ending at :math:`x^*_1 = [0, 0]` (the paper's values, in
normalized units). The Lyapunov function is the sigmoid blend of two convex ICNN candidates,
:class:`~stablenode_policy.lyapunov.SigmoidBlendLyapunov` with :math:`\gamma = 70` (the
library's exact-zero ``"harmonic"`` form by default; ``--form convex`` is the paper's formula).
Everything else is a LASA recipe with identity maps (``--variant no-flow``, the default
recipe's rates and multiple-shooting Euler windows, or ``paper``;
:func:`~stablenode_policy.eval.lasa.plane.fit_stablenode`), trained on the 14 demos together
(times in units of the longer mean demo duration).

Reported per demo: DTWD and discrete Frechet distance in mm against its own shape's demo (over
twice that shape's mean duration, by ``evaluate_lasa``), and the attractor it converges to:
the nearest one at the end of a solve from its initial point over ``SETTLE_HORIZON`` times the
longer mean duration, with both distances. Critical points of the trained ``V`` (other than
the attractors) are searched from starts around the segment between the attractors.

Choice of shapes: ``V`` is zero at both attractors and decreases along every generated path,
so no demo can be followed through the other attractor. With these attractors the second
shape should arrive from below and the first from above: ``Angle,Khamesh`` (the default) keeps
each shape on its own side of the sigmoid's switching line. ``Angle,Sine`` does not: Sine
arrives from straight above, and translated to :math:`x^*_2` its demos pass within 0.007 of
:math:`x^*_1`. The command reports these distances (``geometry`` in the record) and warns.

Output: ``OUT/A_B.json``, ``OUT/A_B_fields.png`` (the nominal and the stable field with demos
and reproductions, as Fig. 6) and ``OUT/A_B_lyapunov.png`` (V's contours, attractors in green,
critical points in red, as Fig. 3a).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from stablenode_policy.datasets.lasa import LasaShape, Normalization, load_shape
from stablenode_policy.eval.lasa.plane import add_recipe_arguments
from stablenode_policy.options import OPTIONS, add_options
from stablenode_policy.records import save_figure, write_json

__all__ = [
    "ATTRACTORS",
    "SETTLE_HORIZON",
    "add_arguments",
    "demo_geometry",
    "run",
    "run_two",
    "segment_starts",
    "translated",
]

ATTRACTORS: tuple[tuple[float, float], tuple[float, float]] = ((0.0, 0.0), (0.0, -0.2))
SETTLE_HORIZON = 10.0  # times the longer mean demo duration
CONVERGED_TOL = 0.02  # normalized units
CLEARANCE_WARN = 0.05  # normalized units


def demo_geometry(shapes: list[LasaShape]) -> list[dict[str, float]]:
    """For each shape (its demos end at :data:`ATTRACTORS` ``[k]``): the closest its demos come
    to the other attractor, and the fraction of their samples on the other attractor's side
    of the sigmoid's switching line (normalized units).

    ``V`` is zero at each attractor and must decrease along every generated path, so a demo
    that passes through the other attractor cannot be followed past it."""
    X = np.asarray(ATTRACTORS)
    n = (X[0] - X[1]) / np.linalg.norm(X[0] - X[1])
    out = []
    for k, shape in enumerate(shapes):
        pts = shape.normalized().reshape(-1, 2)
        side0 = (pts - X.mean(0)) @ n > 0
        out.append(
            {
                "min_distance_to_other_attractor": float(
                    np.linalg.norm(pts - X[1 - k], axis=-1).min()
                ),
                "fraction_on_other_side": float(np.mean(side0 if k == 1 else ~side0)),
            }
        )
    return out


def translated(shape: LasaShape, offset: tuple[float, float]) -> LasaShape:
    """The same demos with a normalization whose :meth:`~LasaShape.normalized` ends at
    ``offset`` instead of the origin (mm values and :meth:`Normalization.invert` unchanged)."""
    n = shape.normalization
    shifted = Normalization(scale=n.scale, offset=n.offset - np.asarray(offset) * n.scale)
    return LasaShape(shape.name, shape.positions, shape.times, shifted)


def segment_starts(
    a: np.ndarray, b: np.ndarray, n: int = 41, extend: float = 0.5, offsets: int = 2
) -> np.ndarray:
    """Starts for :func:`~stablenode_policy.eval.lyapunov_figures.critical_points`: ``n``
    points along the segment from ``a`` to ``b`` extended by ``extend`` of its length at each
    end, repeated on ``offsets`` parallel lines at each side (spaced 1/4 of its length)."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    axis = b - a
    normal = np.array([-axis[1], axis[0]])
    s = np.linspace(-extend, 1 + extend, n)[:, None]
    lines = [a + s * axis + 0.25 * k * normal for k in range(-offsets, offsets + 1)]
    return np.concatenate(lines)


def _train(
    shapes: list[LasaShape],
    gamma: float,
    form: str,
    steps: int | None,
    points: int,
    lr: float | None,
    seed: int,
    progress: bool,
    variant: str,
) -> tuple[Any, list[float], float]:
    from stablenode_policy import SigmoidBlendLyapunov
    from stablenode_policy.eval.lasa.plane import fit_stablenode
    from stablenode_policy.eval.lasa.training import TRAIN_HORIZON, mean_duration
    from stablenode_policy.lasa_model import lasa_candidate

    def make_lyapunov(config: Any) -> Any:
        v1, v2 = (lasa_candidate(config, torch.tensor(c)) for c in ATTRACTORS)
        return SigmoidBlendLyapunov(v1, v2, gamma=gamma, form=form)

    demos_n = np.concatenate([s.normalized() for s in shapes])
    times = np.concatenate([s.times - s.times[:, :1] for s in shapes])
    horizon = TRAIN_HORIZON * max(mean_duration(s) for s in shapes)
    return fit_stablenode(
        make_lyapunov, demos_n, times, horizon, steps, points, lr, seed, progress, variant
    )


def _lyapunov_figure(V: Any, demos: np.ndarray, critical: list, path: Path, title: str) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from stablenode_policy.eval.figures import draw_lyapunov

    X = V.attractors.detach().double().numpy()
    mid, span = X.mean(0), float(np.linalg.norm(X[1] - X[0]))
    zoom = (mid[0] - 1.5 * span, mid[0] + 1.5 * span, mid[1] - 1.5 * span, mid[1] + 1.5 * span)
    fig, axes = plt.subplots(1, 2, figsize=(12, 5.6), constrained_layout=True)
    panels = (
        ("(a) V over the demos", (-1.2, 1.2, -1.2, 1.2)),
        ("(b) between the attractors", zoom),
    )
    for ax, (label, extent) in zip(axes, panels, strict=True):
        cs = draw_lyapunov(ax, V, extent, critical)
        for d in demos:
            ax.plot(d[:, 0], d[:, 1], color="#e8483b", lw=1.0, alpha=0.7)
        ax.set_title(label)
        fig.colorbar(cs, ax=ax, shrink=0.8, label="V (levels: quantiles)")
    kinds = ", ".join(p.kind for p in critical) or "none found"
    fig.suptitle(f"{title}: attractors (green), critical points of V (red: {kinds})")
    return save_figure(fig, path)


def run_two(
    names: tuple[str, str],
    out: str | Path,
    steps: int | None = None,
    points: int = 100,
    lr: float | None = None,
    seed: int = 0,
    gamma: float = 70.0,
    form: str = "harmonic",
    progress: bool = True,
    variant: str = "no-flow",
) -> tuple[Path, dict[str, Any]]:
    """Train, score and draw; writes the three files of the module docstring."""
    from stablenode_policy.eval.figures import plot_vector_fields
    from stablenode_policy.eval.lasa.training import TrainedLasa, evaluate_lasa, mean_duration
    from stablenode_policy.theorem1 import critical_points

    wall0 = time.perf_counter()
    shapes = [translated(load_shape(n), c) for n, c in zip(names, ATTRACTORS, strict=True)]
    geometry = demo_geometry(shapes)
    for name, g, j in zip(names, geometry, (1, 0), strict=True):
        if g["min_distance_to_other_attractor"] < CLEARANCE_WARN:
            print(
                f"lasa-two: warning: {name}'s demos pass within "
                f"{g['min_distance_to_other_attractor']:.3f} of attractor {j}, where V = 0; "
                "no field along which V decreases can follow them past it"
            )
    model, losses, train_s = _train(shapes, gamma, form, steps, points, lr, seed, progress, variant)
    V = model.dynamics.lyapunov
    X = V.attractors.detach().double().numpy()

    def reproduce(x0: np.ndarray, t_eval: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            x = model(torch.as_tensor(x0, dtype=torch.float32), torch.as_tensor(t_eval))
        return x.numpy().astype(np.float64)

    settle_t = np.array([0.0, SETTLE_HORIZON * max(mean_duration(s) for s in shapes)], np.float32)
    per_shape, repro_all = [], []
    for k, shape in enumerate(shapes):
        trained = TrainedLasa("stablenode", shape, model, reproduce, train_s, losses, {})
        repro_n, dtw, fd = evaluate_lasa(trained)
        repro_all.append(repro_n)
        end = reproduce(shape.normalized()[:, 0], settle_t)[:, -1]  # (7, 2)
        dist = np.linalg.norm(end[:, None] - X[None], axis=-1)  # (7, 2)
        nearest = dist.argmin(1)
        demos = [
            {
                "demo": i,
                "dtw_mm": dtw[i],
                "frechet_mm": fd[i],
                "attractor": int(nearest[i]),
                "correct": bool(nearest[i] == k),
                "converged": bool(dist[i, nearest[i]] < CONVERGED_TOL),
                "distance_to_attractors": dist[i].tolist(),
                "end_of_reproduction_distance_mm": float(
                    np.linalg.norm(repro_n[i, -1] - X[k]) * shape.normalization.scale
                ),
            }
            for i in range(len(dtw))
        ]
        per_shape.append(
            {
                "shape": shape.name,
                "expected_attractor": k,
                "attractor_position": X[k].tolist(),
                "median_dtw_mm": float(np.median(dtw)),
                "median_frechet_mm": float(np.median(fd)),
                "correct_fraction": float(np.mean([d["correct"] for d in demos])),
                "geometry": geometry[k],
                "demos": demos,
            }
        )
    critical = critical_points(V, segment_starts(X[0], X[1]))
    stem = f"{names[0]}_{names[1]}"
    out = Path(out)
    demos_n = np.concatenate([s.normalized() for s in shapes])
    repro = np.concatenate(repro_all)
    title = f"LASA {names[0]} and {names[1]}, two attractors"
    fields = plot_vector_fields(
        model.dynamics, demos_n, repro, out / f"{stem}_fields.png", title=title
    )
    lyap = _lyapunov_figure(V, demos_n, critical, out / f"{stem}_lyapunov.png", title)
    record = {
        "shapes": list(names),
        "attractors": X.tolist(),
        "lyapunov": {"kind": "SigmoidBlendLyapunov", "gamma": gamma, "form": form},
        "per_shape": per_shape,
        "correct_fraction": float(np.mean([d["correct"] for s in per_shape for d in s["demos"]])),
        "critical_points": [p.to_json() for p in critical],
        "train_seconds": round(train_s, 3),
        "wall_seconds": round(time.perf_counter() - wall0, 3),
        "final_loss": losses[-1] if losses else None,
        "settle_horizon": float(settle_t[-1]),
        "converged_tol": CONVERGED_TOL,
        "settings": {
            "variant": variant,
            "steps": len(losses),
            "points": points,
            "lr": lr,
            "seed": seed,
            "alpha": model.dynamics.alpha,
            "s": model.dynamics.s,
            "eps": model.dynamics.eps,
            "solver": model.solver.method,
            "step_size": model.solver.step_size,
        },
        "figures": [fields.name, lyap.name],
        "finished_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    path = write_json(out / f"{stem}.json", record)
    return path, record


def _point(text: str, flag: str) -> tuple[float, float]:
    try:
        x, y = (float(v) for v in text.split(","))
    except ValueError as e:
        raise ValueError(f"{flag} must be X,Y, got {text!r}") from e
    return x, y


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--shapes", default="Angle,Khamesh", help="two LASA shapes (default: Angle,Khamesh)"
    )
    add_recipe_arguments(p)
    add_options(p, "seed")
    p.add_argument("--gamma", type=float, default=70.0, help="sigmoid scale (default: 70)")
    p.add_argument("--form", choices=("harmonic", "convex"), default="harmonic", help="blend form")
    OPTIONS["out"].add(p, default=Path("runs/lasa_two"), help="folder for JSON and PNGs")
    add_options(p, "no_progress")


def run(args: argparse.Namespace) -> int:
    from stablenode_policy.datasets.lasa import SHAPES
    from stablenode_policy.eval.lasa.records import parse_names

    names = parse_names(args.shapes, SHAPES, "shape(s)")
    if len(names) != 2:
        raise ValueError(f"--shapes needs two different shapes, got {args.shapes!r}")
    torch.set_num_threads(1)
    path, r = run_two(
        (names[0], names[1]),
        args.out,
        args.steps,
        args.points,
        args.lr,
        args.seed,
        args.gamma,
        args.form,
        progress=not args.no_progress,
        variant=args.variant,
    )
    print(
        f"lasa-two {names[0]},{names[1]}: trained {r['settings']['steps']} steps in "
        f"{r['train_seconds']:.1f} s"
    )
    for s in r["per_shape"]:
        ends = [d["attractor"] for d in s["demos"]]
        print(
            f"  {s['shape']} (attractor {s['expected_attractor']}): median DTWD "
            f"{s['median_dtw_mm']:.1f} mm, median FD {s['median_frechet_mm']:.2f} mm; "
            f"demos end at attractors {ends}"
        )
    kinds = ", ".join(
        f"{p['kind']} at {np.round(p['x'], 3).tolist()}" for p in r["critical_points"]
    )
    print(f"  critical points of V: {kinds or 'none found'}; {path}")
    return 0
