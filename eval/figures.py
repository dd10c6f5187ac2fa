"""Figures drawn from trained models (matplotlib, headless Agg backend)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from stablenode_policy.dynamics import StableDynamics
from stablenode_policy.model import StableNODE

__all__ = ["plot_vector_fields"]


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
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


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
        with torch.no_grad():
            return subject.decode(subject.latent_attractors()).numpy()
    return subject.lyapunov.attractors.detach().numpy()
