r"""Candidate Lyapunov functions drawn as contours, with their critical points (the paper's Fig. 3).

Theorem 1 lets solutions end at a critical point of :math:`V_\theta` other than the attractors
(the set :math:`X_c`); Fig. 3 of the paper marks them in red. :func:`critical_points` finds
them numerically and :func:`draw_lyapunov` draws ``V`` with attractors and critical points.

References:
    Sochopoulos, Gienger and Vijayakumar. Learning Deep Dynamical Systems using Stable Neural
    ODEs, Theorem 1 and Fig. 3.
"""

from __future__ import annotations

import copy
import dataclasses
from typing import Any

import numpy as np
import torch
from torch import Tensor

from stablenode_policy.lyapunov import Lyapunov

__all__ = ["CriticalPoint", "critical_points", "draw_lyapunov", "lyapunov_grid"]


@dataclasses.dataclass(frozen=True)
class CriticalPoint:
    """A point where :math:`\\nabla V = 0` that is not an attractor.

    Attributes:
        x: the point, shape ``(d,)``.
        V: ``V(x)``.
        grad_norm: :math:`|\\nabla V(x)|` (zero up to the solver's tolerance).
        eigenvalues: of the Hessian of ``V`` at ``x``, ascending, shape ``(d,)``.
        kind: ``"minimum"``, ``"maximum"``, ``"saddle"`` or ``"degenerate"``.
    """

    x: np.ndarray
    V: float
    grad_norm: float
    eigenvalues: np.ndarray
    kind: str

    def to_json(self) -> dict[str, Any]:
        return {
            "x": self.x.tolist(),
            "V": self.V,
            "grad_norm": self.grad_norm,
            "hessian_eigenvalues": self.eigenvalues.tolist(),
            "kind": self.kind,
        }


def _grad_hess(V: Lyapunov, x: Tensor) -> tuple[Tensor, Tensor]:
    """:math:`\\nabla V` ``(B, d)`` and the Hessian ``(B, d, d)``; the points are independent,
    so each row of the Hessian is one backward pass of a batch sum."""
    with torch.enable_grad():
        x = x.detach().requires_grad_(True)
        (g,) = torch.autograd.grad(V(x).sum(), x, create_graph=True)
        rows = [
            torch.autograd.grad(g[:, i].sum(), x, retain_graph=True)[0] for i in range(x.shape[1])
        ]
    return g.detach(), torch.stack(rows, dim=1).detach()


def critical_points(
    lyapunov: Lyapunov,
    starts: Tensor | np.ndarray,
    iters: int = 200,
    max_step: float = 0.02,
    tol: float = 1e-7,
    merge: float = 1e-4,
    keep: Any = None,
) -> list[CriticalPoint]:
    r"""Critical points of ``V`` other than its attractors, by minimizing :math:`|\nabla V|^2`.

    Levenberg-Marquardt on the residual :math:`r(x) = \nabla V(x)` (its Jacobian is the
    Hessian) from every start, in float64 on a copy of ``lyapunov``, with steps no longer than
    ``max_step``. A run counts when it ends with :math:`|\nabla V| \le` ``tol`` times the median
    :math:`|\nabla V|` over the starts, farther than ``merge`` from every attractor; runs that end
    within ``merge`` of each other are one point. Found points are those the starts lead to, not
    a proof that there are no others.

    Arguments:
        lyapunov: the candidate ``V``.
        starts: initial guesses ``(N, d)``, e.g. along the segment between two attractors.
        iters: iterations per start.
        max_step: longest step per iteration (in units of ``x``).
        tol: relative gradient tolerance (see above).
        merge: distance under which two points are the same.
        keep: optional ``(M, d) -> (M,)`` bool function: only points where it is true count
            (e.g. ``RegionLyapunov.contains``).

    Returns:
        The critical points, by increasing ``V``.
    """
    V = copy.deepcopy(lyapunov).double().eval()
    for p in V.parameters():
        p.requires_grad_(False)
    x = torch.as_tensor(np.asarray(starts), dtype=torch.float64).clone()
    if x.ndim != 2 or x.shape[1] != V.dim:
        raise ValueError(f"starts must have shape (N, {V.dim}), got {tuple(x.shape)}")
    g, _ = _grad_hess(V, x)
    scale = float(g.norm(dim=-1).median().clamp_min(1e-12))
    lam = torch.full((x.shape[0], 1, 1), 1e-3 * scale, dtype=x.dtype)
    eye = torch.eye(x.shape[1], dtype=x.dtype)
    for _ in range(iters):
        g, H = _grad_hess(V, x)
        # Damped Gauss-Newton step for min |g|^2: (H^T H + lam I) dx = -H^T g.
        HtH = H.transpose(1, 2) @ H
        step = -torch.linalg.solve(HtH + lam * eye, (H.transpose(1, 2) @ g[..., None]))[..., 0]
        n = step.norm(dim=-1, keepdim=True)
        step = step * torch.clamp(max_step / n.clamp_min(1e-300), max=1.0)
        x_new = x + step
        g_new, _ = _grad_hess(V, x_new)
        better = g_new.norm(dim=-1) < g.norm(dim=-1)
        x = torch.where(better[:, None], x_new, x)
        lam = torch.where(better[:, None, None], lam * 0.3, lam * 10.0).clamp(1e-30, 1e30)
    g, H = _grad_hess(V, x)
    with torch.no_grad():
        X = V.attractors.detach().to(x)
        found = (g.norm(dim=-1) <= tol * scale) & (torch.cdist(x, X).min(-1).values > merge)
        if keep is not None:
            found &= torch.as_tensor(keep(x), dtype=torch.bool)
        values = V(x)
    points: list[CriticalPoint] = []
    for i in torch.nonzero(found).flatten().tolist():
        xi = x[i].numpy()
        if any(np.linalg.norm(xi - p.x) <= merge for p in points):
            continue
        ev = np.linalg.eigvalsh(H[i].numpy())
        small = 1e-9 * max(1.0, float(np.abs(ev).max()))
        if np.all(ev > small):
            kind = "minimum"
        elif np.all(ev < -small):
            kind = "maximum"
        elif ev.min() < -small and ev.max() > small:
            kind = "saddle"
        else:
            kind = "degenerate"
        points.append(CriticalPoint(xi, float(values[i]), float(g[i].norm()), ev, kind))
    return sorted(points, key=lambda p: p.V)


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
    critical: list[CriticalPoint] = (),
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
