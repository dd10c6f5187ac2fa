"""``stablenode lasa-region``: a StableNODE confined to a region with an obstacle (the paper's
Fig. 3b and its forward-invariance remark), trained on one LASA shape.

The Lyapunov function is a :class:`~stablenode_policy.constraints.RegionLyapunov` around the
LASA settings' convex ICNN candidate: an outer disk around the demos with one disk obstacle
beside them, every wall at ``V = level``. Everything else is a LASA recipe without an output
map (the walls are drawn in the data plane), ``--variant no-flow`` (the default recipe's rates
and multiple-shooting Euler windows) or ``paper`` (average Hausdorff loss, dopri5,
``eps = 1e-5, alpha = 1e-3, s = 20``), see
:func:`~stablenode_policy.eval.lasa.plane.fit_stablenode`; demos normalized, attractor at the
origin. Reproductions are scored as in :mod:`stablenode_policy.eval.lasa.training` (DTWD
and discrete Frechet distance in mm, over twice the mean duration).

Then 1000 random starts, uniform in the region, are integrated (by the model's own solver,
1000 output samples over twice the mean demo duration) and every sample is checked against
the region. For
comparison the same starts are integrated with the same trained nominal field and the
trained base candidate alone (no walls). Output: ``OUT/SHAPE.json`` and ``OUT/SHAPE.png``
(V's contours, the region, its critical points, demos, reproductions, random-start paths).

Default region, in the normalized units: the outer disk is centred on the demos' bounding box
and 1.3 times as large as the farthest demo point from that centre. The obstacle has radius
0.12 R; its centre is a grid point at least 0.05 R clear of every demo sample (and farther
from the attractor), such that no demo passes behind it as seen from the attractor (where
``V`` has a saddle, see :class:`~stablenode_policy.constraints.RegionLyapunov`), and among
those the one closest to the demos, then to their centroid.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from stablenode_policy.datasets.lasa import LasaShape, load_shape
from stablenode_policy.eval.lasa.plane import add_recipe_arguments, fit_stablenode
from stablenode_policy.options import OPTIONS, add_options, integer, number
from stablenode_policy.records import save_figure, write_json

__all__ = [
    "Region",
    "add_arguments",
    "default_region",
    "run",
    "sample_region",
]

SHADOW_MARGIN = 0.15  # radians added to the obstacle's angular half-width
#: The wall layer's width times the base candidate's quadratic weight q. The region's V is
#: c / (1 + H / (width V0)) with V0 >= q |x|^2, so a fixed width * q keeps its shape across
#: recipes: on Angle (no-flow recipe, q = 1, seed 0) width 1 gave a median FD of 19.4 mm and
#: width 0.01 gave 3.9 mm.
WIDTH_TIMES_Q = 1e-2

Region = tuple[tuple[float, float], float, list[tuple[tuple[float, float], float]]]
"""``(outer_center, outer_radius, [(obstacle_center, obstacle_radius), ...])``."""


def default_region(demos_n: np.ndarray, grid: int = 61) -> Region:
    """The default region of the module docstring for normalized demos ``(K, T, 2)``."""
    pts = np.concatenate([demos_n.reshape(-1, 2), np.zeros((1, 2))])
    center = 0.5 * (pts.min(0) + pts.max(0))
    R = 1.3 * float(np.linalg.norm(pts - center, axis=-1).max())
    r, gap = 0.12 * R, 0.05 * R
    xs = np.linspace(-R, R, grid)
    cand = center + np.stack(np.meshgrid(xs, xs), -1).reshape(-1, 2)
    sub = pts[::5]
    clear = np.min(np.linalg.norm(cand[:, None] - sub[None], axis=-1), axis=1)
    dist = np.linalg.norm(cand, axis=-1)  # to the attractor, the origin
    ok = (clear >= r + gap) & (np.linalg.norm(cand - center, axis=-1) + r <= 0.9 * R)
    ok &= dist >= 2 * (r + gap)
    # No demo may pass behind the obstacle as seen from the attractor: V's saddle sits
    # there, and a field trained through it stalls (see RegionLyapunov).
    cos = (cand @ sub.T) / np.maximum(dist[:, None] * np.linalg.norm(sub, axis=-1), 1e-12)
    half = np.arcsin(np.clip((r + gap) / np.maximum(dist, 1e-12), 0.0, 1.0)) + SHADOW_MARGIN
    behind = (np.linalg.norm(sub, axis=-1)[None] > dist[:, None]) & (
        np.arccos(np.clip(cos, -1.0, 1.0)) < half[:, None]
    )
    ok &= ~behind.any(1)
    if not ok.any():
        raise ValueError("no room for an obstacle beside these demos; give --obstacle X,Y,R")
    # Beside the demos: the feasible point closest to them, then closest to their centroid.
    key = np.round(clear[ok] / (0.02 * R)) + np.linalg.norm(cand[ok] - pts.mean(0), axis=-1) / R
    c = cand[ok][np.argmin(key)]
    return (float(center[0]), float(center[1])), R, [((float(c[0]), float(c[1])), r)]


def sample_region(region: Any, n: int, seed: int = 0) -> Tensor:
    """``n`` points uniform in a :class:`RegionLyapunov`'s region (rejection from the outer
    disk's bounding box), shape ``(n, d)``, float32."""
    gen = torch.Generator().manual_seed(seed)
    o = region.outer_center.detach().float()
    R = region.outer_radius
    out: list[Tensor] = []
    while sum(len(x) for x in out) < n:
        x = o + R * (2 * torch.rand(4 * n + 16, region.dim, generator=gen) - 1)
        out.append(x[region.contains(x)])
    return torch.cat(out)[:n]


def _integrate(model: Any, x0: Tensor, t: Tensor) -> Tensor:
    with torch.no_grad():
        return model(x0, t)


def _parse_disk(text: str, flag: str) -> tuple[tuple[float, float], float]:
    try:
        x, y, r = (float(v) for v in text.split(","))
    except ValueError as e:
        raise ValueError(f"{flag} must be X,Y,R (three numbers), got {text!r}") from e
    if not (np.isfinite([x, y, r]).all() and r > 0):
        raise ValueError(f"{flag} must be finite with R > 0, got {text!r}")
    return (x, y), r


def train_region(
    shape: LasaShape,
    region: Region,
    steps: int | None,
    points: int = 100,
    lr: float | None = None,
    seed: int = 0,
    level: float = 1e3,
    width: float | None = None,
    progress: bool = True,
    variant: str = "no-flow",
) -> Any:
    """Train the region-constrained StableNODE on one shape; returns a
    :class:`~stablenode_policy.eval.lasa.training.TrainedLasa` (for ``evaluate_lasa``)."""
    from stablenode_policy.constraints import RegionLyapunov
    from stablenode_policy.eval.lasa.training import TRAIN_HORIZON, TrainedLasa, mean_duration
    from stablenode_policy.lasa_model import lasa_candidate

    demos_n = shape.normalized()
    (o, R, obstacles) = region

    def make_lyapunov(config: Any) -> Any:
        kappa = WIDTH_TIMES_Q / config.q if width is None else width
        V = RegionLyapunov(lasa_candidate(config), o, R, obstacles, level=level, width=kappa)
        inside = V.contains(torch.as_tensor(demos_n.reshape(-1, 2), dtype=torch.float32))
        if not bool(inside.all()):
            raise ValueError(
                f"{int((~inside).sum())} demo samples lie outside the region; move or shrink "
                "the obstacle, or enlarge the outer disk"
            )
        return V

    times = shape.times - shape.times[:, :1]
    model, losses, train_s = fit_stablenode(
        make_lyapunov,
        demos_n,
        times,
        TRAIN_HORIZON * mean_duration(shape),
        steps,
        points,
        lr,
        seed,
        progress,
        variant=variant,
    )

    def reproduce(x0: np.ndarray, t_eval: np.ndarray) -> np.ndarray:
        x0_t = torch.as_tensor(x0, dtype=torch.float32)
        return _integrate(model, x0_t, torch.as_tensor(t_eval, dtype=torch.float32)).numpy()

    dyn, solver = model.dynamics, model.solver
    settings = {
        "variant": variant,
        "steps": len(losses),
        "lr": lr,
        "seed": seed,
        "points": points,
        "alpha": dyn.alpha,
        "eps": dyn.eps,
        "s": dyn.s,
        "solver": solver.method,
        "rtol": solver.rtol,
        "atol": solver.atol,
        "step_size": solver.step_size,
        "level": level,
        "width": model.dynamics.lyapunov.width,
    }
    return TrainedLasa("stablenode", shape, model, reproduce, train_s, losses, settings)


def random_starts_check(model: Any, n: int, horizon: float, samples: int, seed: int) -> dict:
    """Integrate ``n`` uniform starts in the model's region and check every output sample,
    with and without the walls. Returns the record's ``random_starts`` entry and the paths."""
    from stablenode_policy import StableDynamics, StableNODE

    V = model.dynamics.lyapunov
    x0 = sample_region(V, n, seed)
    t = torch.linspace(0.0, horizon, samples)
    wall0 = time.perf_counter()
    paths = _integrate(model, x0, t)
    seconds = time.perf_counter() - wall0
    dyn = model.dynamics
    free = StableNODE(
        StableDynamics(dyn.nominal, V.base, alpha=dyn.alpha, eps=dyn.eps, s=dyn.s),
        solver=model.solver,
    )
    free_paths = _integrate(free, x0, t)

    def stats(p: Tensor) -> dict[str, Any]:
        flat = p.reshape(-1, 2)
        inside = V.contains(flat).reshape(p.shape[:2])
        o = V.outer_center.to(flat)
        beyond = (((flat - o) ** 2).sum(-1) >= V.outer_radius**2).reshape(p.shape[:2])
        c, r = V.obstacle_centers.to(flat), V.obstacle_radii.to(flat)
        hit = torch.zeros_like(beyond)
        if len(r):
            hit = (torch.cdist(flat, c) <= r).any(-1).reshape(p.shape[:2])
        final = p[:, -1].norm(dim=-1)
        return {
            "stayed_inside_fraction": float(inside.all(1).float().mean()),
            "left_outer_disk": int(beyond.any(1).sum()),
            "entered_obstacle": int(hit.any(1).sum()),
            "finite": bool(torch.isfinite(p).all()),
            "median_final_distance": float(final.median()),
            "within_0.05_of_attractor_fraction": float((final < 0.05).float().mean()),
        }

    H_min = float(V.clearance(paths.reshape(-1, 2)).min())
    record = {
        "n": n,
        "seed": seed,
        "samples": samples,
        "horizon": horizon,
        "constrained": {**stats(paths), "min_clearance_H": H_min, "seconds": seconds},
        "without_walls": stats(free_paths),
    }
    return {"record": record, "x0": x0.numpy(), "paths": paths.numpy()}


def _figure(trained: Any, repro_n: np.ndarray, paths: np.ndarray, critical: list, path: Path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle

    from stablenode_policy.eval.figures import draw_lyapunov

    V = trained.model.dynamics.lyapunov
    o, R = V.outer_center.detach().double().numpy(), V.outer_radius
    m = 0.08 * R
    extent = (o[0] - R - m, o[0] + R + m, o[1] - R - m, o[1] + R + m)
    grid = 220
    gx, gy = np.meshgrid(np.linspace(*extent[:2], grid), np.linspace(*extent[2:], grid))
    pts = torch.as_tensor(np.stack([gx.ravel(), gy.ravel()], -1), dtype=torch.float32)
    outside = ~V.contains(pts).numpy().reshape(gx.shape)

    def walls(ax: Any) -> None:
        ax.add_patch(Circle(o, R, fill=False, color="k", lw=1.6))
        for c, r in zip(V.obstacle_centers.numpy(), V.obstacle_radii.numpy(), strict=True):
            ax.add_patch(Circle(c, r, color="#555555", zorder=4))

    demos = trained.shape.normalized()
    fig, axes = plt.subplots(1, 2, figsize=(12, 5.6), constrained_layout=True)
    cs = draw_lyapunov(axes[0], V, extent, critical, mask=outside, grid=grid)
    fig.colorbar(cs, ax=axes[0], shrink=0.8, label="V (levels: quantiles)")
    walls(axes[0])
    for k in range(len(demos)):
        axes[0].plot(demos[k, :, 0], demos[k, :, 1], color="#e8483b", lw=2.0)
        axes[0].plot(repro_n[k, :, 0], repro_n[k, :, 1], "--", color="white", lw=1.2)
    axes[0].set_title("(a) V (contours), region, critical points (red), demos, reproductions")
    ax = axes[1]
    walls(ax)
    for p in paths[:300]:
        ax.plot(p[:, 0], p[:, 1], color="#2c7fb8", lw=0.4, alpha=0.6)
    ax.plot(paths[:, 0, 0], paths[:, 0, 1], ".", color="k", ms=1.5)
    ax.plot(0, 0, marker="*", color="#7CFC00", ms=15, mec="k", zorder=5)
    ax.set(xlim=extent[:2], ylim=extent[2:], aspect="equal")
    ax.set_title(f"(b) {len(paths)} random starts (black), 300 of their paths")
    fig.suptitle(f"LASA {trained.shape.name}: StableNODE confined to a region")
    return save_figure(fig, path)


def run_region(
    shape_name: str,
    out: str | Path,
    steps: int | None,
    points: int = 100,
    lr: float | None = None,
    seed: int = 0,
    outer: tuple[tuple[float, float], float] | None = None,
    obstacles: Sequence[tuple[tuple[float, float], float]] | None = None,
    level: float = 1e3,
    width: float | None = None,
    starts: int = 1000,
    progress: bool = True,
    variant: str = "no-flow",
) -> tuple[Path, Path, dict[str, Any]]:
    """Train, score, check the random starts and write ``OUT/SHAPE.json`` and ``.png``."""
    from stablenode_policy.eval.lasa.training import (
        EVAL_HORIZON,
        EVAL_SAMPLES,
        evaluate_lasa,
        mean_duration,
    )
    from stablenode_policy.theorem1 import critical_points, level_of_E

    wall0 = time.perf_counter()
    shape = load_shape(shape_name)
    o_d, R_d, obs_d = default_region(shape.normalized())
    o, R = outer if outer is not None else (o_d, R_d)
    obs = list(obstacles) if obstacles is not None else obs_d
    region: Region = (tuple(o), float(R), [(tuple(c), float(r)) for c, r in obs])
    trained = train_region(shape, region, steps, points, lr, seed, level, width, progress, variant)
    repro_n, dtw, fd = evaluate_lasa(trained)
    model = trained.model
    V = model.dynamics.lyapunov
    horizon = EVAL_HORIZON * mean_duration(shape)
    check = random_starts_check(model, starts, horizon, EVAL_SAMPLES, seed)
    # Critical points: from a grid over the region (Fig. 3b marks one behind the obstacle).
    xs = np.linspace(-1, 1, 15) * R
    grid = np.asarray(o) + np.stack(np.meshgrid(xs, xs), -1).reshape(-1, 2)
    grid = grid[V.contains(torch.as_tensor(grid, dtype=torch.float32)).numpy()]
    critical = critical_points(V, grid, keep=V.contains)
    repro_inside = V.contains(torch.as_tensor(repro_n.reshape(-1, 2), dtype=torch.float32))

    out = Path(out)
    png = _figure(trained, repro_n, check["paths"], critical, out / f"{shape_name}.png")
    record = {
        "shape": shape_name,
        "region": {
            "units": "normalized",
            "outer_center": list(region[0]),
            "outer_radius": region[1],
            "obstacles": [{"center": list(c), "radius": r} for c, r in region[2]],
            "boundary_value_of_V": V.level,
            "width": V.width,
            "level_of_E": level_of_E(model.dynamics),
            "invariance_guaranteed": V.guarantees_invariance(level_of_E(model.dynamics)),
        },
        "dtw_mm": dtw,
        "frechet_mm": fd,
        "median_dtw_mm": float(np.median(dtw)),
        "median_frechet_mm": float(np.median(fd)),
        "reproductions_inside": bool(repro_inside.all()),
        "random_starts": check["record"],
        "critical_points": [p.to_json() for p in critical],
        "train_seconds": round(trained.train_seconds, 3),
        "wall_seconds": round(time.perf_counter() - wall0, 3),
        "final_loss": trained.losses[-1] if trained.losses else None,
        "settings": trained.settings,
        "finished_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    path = write_json(out / f"{shape_name}.json", record)
    return path, png, record


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--shape", default="Angle", help="LASA shape name (default: Angle)")
    add_recipe_arguments(p)
    add_options(p, "seed")
    p.add_argument(
        "--outer", default=None, help="outer disk X,Y,R in normalized units (default: automatic)"
    )
    p.add_argument(
        "--obstacle",
        action="append",
        default=None,
        help="obstacle disk X,Y,R in normalized units (write --obstacle=-0.5,0.2,0.1 when X is "
        "negative); repeat for several (default: one, placed beside the demos)",
    )
    p.add_argument("--level", type=float, default=1e3, help="V on the walls (default: 1000)")
    p.add_argument(
        "--width",
        type=number(0, strict=True),
        default=None,
        help=f"wall layer width per unit of V0 (default: {WIDTH_TIMES_Q:g} / q with q the "
        "recipe's quadratic weight of V0: 1 for paper, 0.01 for no-flow)",
    )
    p.add_argument("--starts", type=integer(1), default=1000, help="random starts in the region")
    OPTIONS["out"].add(p, default=Path("runs/lasa_region"), help="folder for JSON and PNG")
    add_options(p, "no_progress")


def run(args: argparse.Namespace) -> int:
    outer = None if args.outer is None else _parse_disk(args.outer, "--outer")
    obstacles = None
    if args.obstacle is not None:
        obstacles = [_parse_disk(text, "--obstacle") for text in args.obstacle]
    torch.set_num_threads(1)
    path, png, r = run_region(
        args.shape,
        args.out,
        args.steps,
        args.points,
        args.lr,
        args.seed,
        outer,
        obstacles,
        args.level,
        args.width,
        args.starts,
        progress=not args.no_progress,
        variant=args.variant,
    )
    c, w = r["random_starts"]["constrained"], r["random_starts"]["without_walls"]
    print(
        f"lasa-region {args.shape}: trained {r['settings']['steps']} steps in "
        f"{r['train_seconds']:.1f} s; "
        f"median DTWD {r['median_dtw_mm']:.1f} mm, median FD {r['median_frechet_mm']:.2f} mm; "
        f"{args.starts} random starts: {c['stayed_inside_fraction']:.3f} stayed inside "
        f"(without the walls: {w['stayed_inside_fraction']:.3f}), "
        f"{c['within_0.05_of_attractor_fraction']:.3f} ended within 0.05 of the attractor; "
        f"{len(r['critical_points'])} critical point(s); {path}, {png}"
    )
    return 0
