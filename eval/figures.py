"""Figures drawn from trained models (matplotlib, headless Agg backend): vector fields and
streamlines of eq. (4), candidate Lyapunov functions as contours with their attractors and
critical points (the paper's Fig. 2 and 3), and the sampled trajectories of ``stablenode
verify``."""

from __future__ import annotations

import copy
import textwrap
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from stablenode_policy.dynamics import StableDynamics
from stablenode_policy.eval.certificate.subjects import Subject, output_attractors
from stablenode_policy.lyapunov import Lyapunov
from stablenode_policy.model import StableNODE
from stablenode_policy.records import save_figure
from stablenode_policy.solvers import integrate_each
from stablenode_policy.theorem1 import CriticalPoint, SettleResult

__all__ = [
    "draw_lyapunov",
    "draw_streamlines",
    "draw_verify",
    "lyapunov_grid",
    "plot_vector_fields",
]

_PLOTTED = 32  # box starts drawn in the verify figure
_PLOTTED_GRID = 49  # grid starts drawn


def _grid_terms(
    subject: StableDynamics | StableNODE, extent: tuple[float, float, float, float], n: int
):
    r"""The terms of eq. (4) on an ``n x n`` grid of the OUTPUT plane. A model with an output
    map :math:`\psi` is evaluated at :math:`x = \psi^{-1}(z)` and its fields are pushed
    forward, :math:`\dot z = J_\psi(x) \dot x`."""
    model = subject if isinstance(subject, StableNODE) else None
    dyn = subject.dynamics if model is not None else subject
    flow = None if model is None else model.flow
    xs = np.linspace(extent[0], extent[1], n)
    ys = np.linspace(extent[2], extent[3], n)
    X, Y = np.meshgrid(xs, ys)
    pts = torch.as_tensor(np.stack([X.ravel(), Y.ravel()], -1), dtype=torch.get_default_dtype())
    if model is not None:
        model.sync_attractors()
    with torch.no_grad(), dyn.lyapunov.cached():
        x = pts if flow is None else flow.inverse(pts)
        T = dyn.terms(x)
        f, f_hat = T.f, T.f_hat
        if flow is not None:
            f = torch.func.jvp(flow, (x,), (f,))[1]
            f_hat = torch.func.jvp(flow, (x,), (f_hat,))[1]
    shape = X.shape
    f = f.numpy().reshape(*shape, 2)
    f_hat = f_hat.numpy().reshape(*shape, 2)
    return X, Y, f, f_hat, T.L.numpy().reshape(shape), T.V.numpy().reshape(shape)


def plot_vector_fields(
    dyn: StableDynamics | StableNODE,
    demos: np.ndarray,
    reproductions: np.ndarray,
    path: str | Path,
    extent: tuple[float, float, float, float] = (-1.2, 1.2, -1.2, 1.2),
    title: str = "",
    grid: int = 120,
) -> Path:
    """The paper's Fig. 2 for a 2-D latent space: (a) the nominal field ``f``, (b) ``f + u``
    with the regions where ``L(x) > 0`` (the corrective term acts) shaded.

    Arguments:
        dyn: trained 2-D dynamics (identity maps), or a planar StableNODE, drawn in its
            output space (the fields pushed forward through its output map).
        demos: demonstrated trajectories ``(K, M, 2)`` (drawn solid red).
        reproductions: generated trajectories ``(K, T, 2)`` from the demos' initial points
            (drawn dashed white).
        path: output image file (``.png``).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    X, Y, f, f_hat, L, V = _grid_terms(dyn, extent, grid)
    fig, axes = plt.subplots(1, 2, figsize=(11, 5.2), constrained_layout=True)
    panels = (("(a) nominal field $f_\\theta$", f), ("(b) $\\hat f = f_\\theta + u$", f_hat))
    for ax, (label, field) in zip(axes, panels, strict=True):
        ax.set_facecolor("#1c2b39")
        if field is f_hat:
            ax.contourf(X, Y, (L > 0).astype(float), levels=[0.5, 1.5], colors=["#2e6b3a"])
        draw_streamlines(ax, X, Y, field)
        for k in range(len(demos)):
            ax.plot(demos[k, :, 0], demos[k, :, 1], color="#e8483b", lw=2.2)
            ax.plot(reproductions[k, :, 0], reproductions[k, :, 1], "--", color="white", lw=1.4)
        for c in _output_attractors(dyn):
            ax.plot(*c, marker="*", color="#7CFC00", ms=14, mec="k")
        ax.set(xlim=extent[:2], ylim=extent[2:], aspect="equal", title=label)
    if title:
        fig.suptitle(title + "  (dark green: L(x) > 0, where the corrective term acts)")
    return save_figure(fig, path)


def draw_streamlines(ax, X, Y, field, density: float = 1.3, width: float = 0.7) -> None:
    """Streamlines of ``field`` ``(n, n, 2)`` on the grid ``X, Y``, coloured by log speed."""
    speed = np.linalg.norm(field, axis=-1)
    ax.streamplot(
        X,
        Y,
        field[..., 0],
        field[..., 1],
        color=np.log10(speed + 1e-9),
        cmap="Blues",
        density=density,
        linewidth=width,
        arrowsize=width,
    )


def _output_attractors(subject: StableDynamics | StableNODE) -> np.ndarray:
    if isinstance(subject, StableNODE):
        return output_attractors(subject)
    return subject.lyapunov.attractors.detach().numpy()


def lyapunov_grid(
    lyapunov: Lyapunov, extent: tuple[float, float, float, float], n: int = 200
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``X, Y, V`` on an ``n`` by ``n`` grid over ``extent = (x0, x1, y0, y1)`` (2-D only)."""
    if lyapunov.dim != 2:
        raise ValueError(f"lyapunov_grid draws 2-D functions, got dim {lyapunov.dim}")
    X, Y = np.meshgrid(np.linspace(*extent[:2], n), np.linspace(*extent[2:], n))
    pts = torch.as_tensor(np.stack([X.ravel(), Y.ravel()], -1), dtype=torch.float64)
    V = copy.deepcopy(lyapunov).double().eval()
    with torch.no_grad(), V.cached():
        values = V(pts).numpy().reshape(X.shape)
    return X, Y, values


def draw_lyapunov(
    ax: Any,
    lyapunov: Lyapunov,
    extent: tuple[float, float, float, float],
    critical: Sequence[CriticalPoint] = (),
    mask: np.ndarray | None = None,
    levels: int = 24,
    grid: int = 200,
) -> Any:
    """Draw ``V`` as filled contours on a matplotlib axis, with the attractors (green stars)
    and ``critical`` points (red dots), as in the paper's Fig. 3.

    Contour levels are quantiles of ``V`` over the drawn grid, so functions that span many
    orders of magnitude (a barrier near a wall) still show their shape. ``mask`` (bool, the
    grid's shape, ``True`` = hide) blanks part of the plane, e.g. outside an allowed region.
    Returns the filled contour set (for a colour bar).
    """
    X, Y, V = lyapunov_grid(lyapunov, extent, grid)
    shown = V if mask is None else np.where(mask, np.nan, V)
    finite = shown[np.isfinite(shown)]
    lv = np.unique(np.quantile(finite, np.linspace(0.0, 1.0, levels + 1)))
    from matplotlib.colors import BoundaryNorm

    # One colour per band: quantile levels are uneven, a linear colour map would hide most.
    cs = ax.contourf(X, Y, shown, levels=lv, cmap="viridis", norm=BoundaryNorm(lv, 256))
    ax.contour(X, Y, shown, levels=lv, colors="k", linewidths=0.3, alpha=0.5)
    for c in lyapunov.attractors.detach().double().numpy():
        ax.plot(*c, marker="*", color="#7CFC00", ms=15, mec="k", zorder=5)
    for p in critical:
        ax.plot(*p.x, "o", color="#e8203b", ms=8, mec="k", zorder=5)
    ax.set(xlim=extent[:2], ylim=extent[2:], aspect="equal")
    return cs


def draw_verify(
    subject: Subject, detail: dict[str, Any], report: dict[str, Any], path: str | Path
) -> Path:
    """The figure of ``stablenode verify``: sampled trajectories in output space, each drawn
    until it entered the sublevel set of :math:`E` (or stopped) and then for ``subject.tail``
    more; workspace-grid starts on top, box starts below, one column per ``subject.panels``.

    Arguments:
        subject: the verified model and how to read its spaces.
        detail: the per-start arrays of
            :func:`~stablenode_policy.eval.certificate.verify.verify` with ``details=True``.
        report: its report (``box`` and ``verdict`` are drawn).
        path: output image file (``.png``).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    model: StableNODE = detail["model"]
    check: StableNODE = detail["check"]
    r: SettleResult = detail["result"]
    n_box, n_grid = len(detail["x_box"]), len(detail["x_grid"])
    pick_grid = np.unique(np.linspace(0, n_grid - 1, min(_PLOTTED_GRID, n_grid)).astype(int))
    rows = [
        ("workspace-grid starts", n_box + pick_grid),
        (f"starts in the box x{report['box']:g}", np.arange(min(_PLOTTED, n_box))),
    ]
    stop = torch.where(torch.isfinite(r.t_settled), r.t_settled, r.t_final).double()
    fig, axes = plt.subplots(
        2, len(subject.panels), figsize=(5.5 * len(subject.panels), 10), squeeze=False
    )
    x0_all = torch.cat([torch.as_tensor(detail["x_box"]).float(), detail["x_grid"]])
    for row, (label, idx) in enumerate(rows):
        if len(idx) == 0:
            for ax in axes[row]:
                ax.set_axis_off()
            continue
        idx_t = torch.as_tensor(idx)
        paths = integrate_each(model, x0_all[idx_t], stop[idx_t] + subject.tail, stiff=check)
        drawn = []
        for _, x in paths:
            with torch.no_grad():
                z = check.decode(x).numpy()
            if np.isfinite(z).all():
                drawn.append(subject.to_plot(z))
        t_max = float((stop[idx_t] + subject.tail).max())
        for ax, (i, j, xl, yl) in zip(axes[row], subject.panels, strict=True):
            for q in drawn:
                ax.plot(q[:, i], q[:, j], lw=0.8, color="#4878a8", alpha=0.8)
            if drawn:
                starts = np.array([q[0] for q in drawn])
                ends = np.array([q[-1] for q in drawn])
                ax.plot(starts[:, i], starts[:, j], "o", ms=3, color="#555555", label="start")
                ax.plot(ends[:, i], ends[:, j], "x", ms=5, color="#d62728", label="end")
            ax.plot(
                subject.attractors[:, i],
                subject.attractors[:, j],
                "*",
                ms=13,
                color="#7CFC00",
                mec="k",
                label="attractors",
            )
            ax.set(xlabel=xl, ylabel=yl, title=f"{label}, t up to {t_max:.3g}")
            ax.legend(loc="best", fontsize=8)
    fig.suptitle(textwrap.fill(report["verdict"], 60 * len(subject.panels)), fontsize=9)
    fig.tight_layout()
    return save_figure(fig, path)
