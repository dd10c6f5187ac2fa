r"""Theorem 1, checked: the set :math:`E`, the decrease condition, critical points, settling.

Theorem 1: solutions of :math:`\dot x = \hat f(x)` (eq. 4) converge to
:math:`E = \{V \le 1/(s\alpha)\} \cup X_c`, :math:`X_c` the critical points of ``V`` other
than the attractors. This module holds what a certificate of that is made of:

- :func:`level_of_E`: the level :math:`1/(s\alpha)`; :func:`sublevel_radius`: how far the
  sublevel set reaches from the attractor in output space (a planar convex model).
- :func:`check_decrease`: the pointwise decrease condition. With :math:`G = |\nabla V|^2`,

  .. math:: \nabla V^\top \hat f \le -\alpha V \, G / (G + \epsilon)

  wherever :math:`L \ge 1/s` (where eq. 4 makes it an equality), and also where
  :math:`L \le 0` or :math:`V > 1/(s\alpha)` (the proof's other two cases give the same bound);
  only the soft band :math:`0 < L < 1/s` inside the sublevel set is exempt. ``\hat f`` is the
  field the model integrates (its ``forward``), so a model whose field is not eq. (4) fails.
- :func:`critical_points`: the points of :math:`X_c` that given starts lead to (the red points
  of the paper's Fig. 3).
- :func:`settle_each`: trajectories, each solved to its own tolerance, until they enter the
  sublevel set or sit at a critical point. The sublevel set is forward invariant (on its
  boundary :math:`\dot V < 0` in every branch of eq. 4), so a start that has entered it leaves
  the solve: what stays in the batch is only what has not settled yet, and the stiff motion
  inside :math:`E` is never integrated. Outside it :math:`\dot V \le 0`, so ``V`` may not
  climb above the lowest value it has reached; the climb is recorded.

``stablenode verify`` loads a checkpoint, runs these and draws the result.

Why one module: each function is one part of the same certificate, sharing its tolerances, and
``stablenode verify`` uses them together; a reader checks them against the theorem at once.

References:
    Sochopoulos, Gienger and Vijayakumar. Learning Deep Dynamical Systems using Stable Neural
    ODEs, Theorem 1 and its proof (Appendix A), Fig. 3.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from torch import Tensor

from .lyapunov import Lyapunov
from .model import StableNODE
from .solvers import cached, integrate_rows

__all__ = [
    "CriticalPoint",
    "SettleResult",
    "check_decrease",
    "critical_points",
    "level_of_E",
    "settle_each",
    "sublevel_radius",
]


def level_of_E(dynamics: torch.nn.Module) -> float:
    r""":math:`1/(s\alpha)`: Theorem 1's level, :math:`E = \{V \le 1/(s\alpha)\} \cup X_c`."""
    return 1.0 / (dynamics.s * dynamics.alpha)


def sublevel_radius(model: StableNODE, samples: int = 3600) -> tuple[float, float]:
    r"""How far :math:`\{V \le 1/(s\alpha)\}` reaches from the attractor: a bound from the
    Lyapunov function's quadratic floor, mapped to output space.

    A :class:`~stablenode_policy.lyapunov.ConvexLyapunov` is a Bregman divergence plus
    :math:`q|x - c|^2`, so :math:`V \ge q|x - c|^2` and the sublevel set lies in the latent
    disk :math:`|x - c| \le \rho = \sqrt{\text{level}/q}`. The output map :math:`\psi` is a
    homeomorphism, so the image of that disk is the region bounded by the image of its circle,
    and the distance from :math:`z^* = \psi(c)` (a convex function) is largest on that
    boundary: ``samples`` points on the circle give the output radius (to the sampling's
    resolution, :math:`\mathrm{Lip}(\psi)\, 2\pi\rho / \text{samples}`).

    Arguments:
        model: a StableNODE with one attractor and a ``ConvexLyapunov``, latent dimension 2.
        samples: points on the circle.

    Returns:
        ``(rho, radius)``: the latent radius and the output-space radius (model units).
    """
    from .lyapunov import ConvexLyapunov

    V_fn = model.dynamics.lyapunov
    if not isinstance(V_fn, ConvexLyapunov) or model.dim != 2:
        raise ValueError("sublevel_radius needs a planar model with a ConvexLyapunov")
    rho = math.sqrt(level_of_E(model.dynamics) / V_fn.q)
    with torch.no_grad():
        model.sync_attractors()
        c = V_fn.attractors[0]
        theta = torch.linspace(0.0, 2 * math.pi, samples + 1, dtype=c.dtype)[:-1]
        ring = c + rho * torch.stack([theta.cos(), theta.sin()], dim=-1)
        z_star = model.decode(c.unsqueeze(0))
        radius = (model.decode(ring) - z_star).norm(dim=-1).max().item()
    return rho, radius


def check_decrease(model: StableNODE, x: Tensor, batch: int = 4096) -> dict[str, Tensor]:
    r"""The pointwise decrease condition at latent states ``x`` ``(B, d)`` (see the module
    docstring: where it applies, and the bound), evaluated in ``x``'s dtype; cast the model
    to it first.

    Returns:
        ``excess`` (``\dot V`` minus the bound, ``(B,)``), ``scale`` (size of the cancelling
        terms), ``checked`` (where the bound applies), ``hard`` (``L >= 1/s``) and ``finite``.
    """
    dyn = model.dynamics
    level = level_of_E(dyn)
    parts: dict[str, list[Tensor]] = {k: [] for k in ("excess", "scale", "checked", "hard")}
    parts["finite"] = []
    with torch.no_grad(), dyn.lyapunov.cached():
        model.sync_attractors()
        for xb in x.split(batch):
            T = dyn.terms(xb)
            f_hat = dyn(torch.zeros((), dtype=xb.dtype), xb)  # the field that is integrated
            G = (T.grad_V * T.grad_V).sum(-1)
            V_dot = (T.grad_V * f_hat).sum(-1)
            bound = -dyn.alpha * T.V * G / (G + dyn.eps)
            grad_norm = G.sqrt()
            scale = grad_norm * (T.f.norm(dim=-1) + (f_hat - T.f).norm(dim=-1)) + dyn.alpha * T.V
            hard = T.L >= 1.0 / dyn.s
            soft_inside = (T.L > 0) & ~hard & (T.V <= level)
            parts["excess"].append(V_dot - bound)
            parts["scale"].append(scale)
            parts["hard"].append(hard)
            parts["checked"].append(~soft_inside)
            parts["finite"].append(
                torch.isfinite(V_dot) & torch.isfinite(bound) & torch.isfinite(f_hat).all(-1)
            )
    return {k: torch.cat(v) for k, v in parts.items()}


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


@dataclasses.dataclass(frozen=True)
class SettleResult:
    """Outcome of :func:`settle_each` for ``N`` latent starts (tensors have leading size ``N``).

    Attributes:
        level: :math:`1/(s\alpha)`, the level of :math:`E`'s sublevel set.
        x_final: final states, ``(N, d)``.
        V_initial, V_final: ``V`` at the start and at the end, ``(N,)``.
        max_rise: largest ``V(x_n) - max(V(x0), level)`` over the steps, ``(N,)``.
        t_settled: time at which ``V <= level`` first held (``inf`` if never), ``(N,)``.
        in_E: ended with ``V <= level``.
        near_critical: ended outside that set with ``|grad V| <= critical_tol``
            (a point of :math:`X_c`).
        finite: no NaN or inf along the path, and the solve did not break down.
        nfe: right-hand-side evaluations (each on a batch).
        max_climb: largest ``V(x_n) - max(min_{k<n} V(x_k), level)`` over the steps, ``(N,)``,
            ``-inf`` where no step was taken: how far ``V`` climbed above the lowest value it
            had reached outside the sublevel set. Theorem 1 says it is ``<= 0``.
        max_climb_rel: the same divided by ``max(min_{k<n} V(x_k), level)``.
        dropped: left early because ``V`` climbed (``climb_tol``).
        t_final: time each start was integrated to, ``(N,)``.
        evaluations: right-hand-side evaluations summed over starts.
    """

    level: float
    x_final: Tensor
    V_initial: Tensor
    V_final: Tensor
    max_rise: Tensor
    t_settled: Tensor
    in_E: Tensor
    near_critical: Tensor
    finite: Tensor
    nfe: int
    max_climb: Tensor
    max_climb_rel: Tensor
    dropped: Tensor
    t_final: Tensor
    evaluations: int

    @property
    def unsettled(self) -> Tensor:
        """Neither in E nor near a critical point, or not finite: a violation."""
        return ~(self.in_E | self.near_critical) | ~self.finite


def settle_each(
    model: StableNODE,
    x0: Tensor,
    horizon: float = 100.0,
    rtol: float = 1e-4,
    atol: float = 1e-5,
    critical_tol: float = 1e-3,
    critical_time: float = 1.0,
    rise_tol: float = 1e-6,
    *,
    stiff: StableNODE | None = None,
    lyapunov: Lyapunov | None = None,
    climb_tol: float | None = None,
    max_steps: int = 100_000,
    progress: Callable[[float, int], None] | None = None,
) -> SettleResult:
    """Integrate latent starts ``x0`` ``(N, d)`` of ``model``'s field, each with its own step.

    A batched dopri5 whose step size and error control (max norm of the error over
    ``atol + rtol |x - x^*|``, :math:`x^*` the start's nearest latent attractor) are per
    start (:func:`~stablenode_policy.solvers.integrate_rows`).
    After every step ``V`` is evaluated; a start leaves the batch when
    ``V <= level (1 + rise_tol)`` (it entered :math:`E`'s sublevel set), when
    ``|grad V| <= critical_tol`` has held for ``critical_time`` (it sits at a critical point)
    or at ``horizon``. A start whose step size underflows stops there and counts as not
    ``finite``; one that needs ``max_steps`` steps stops there.

    Arguments:
        model: its ``dynamics`` module (its ``forward``: what ``model.integrate`` solves) is
            integrated in the dtype of ``x0``.
        stiff: the same model in float64 (``copy.deepcopy(model).double()``): a start whose
            dopri5 steps are held by stability (the field is stiff near :math:`E`, where the
            corrective term cancels a large nominal field), or overflow, continues with a
            Rosenbrock method on it. ``None``: dopri5 throughout.
        lyapunov: the function ``V`` and ``|grad V|`` are evaluated with (for instance
            ``stiff``'s); ``None`` uses the model's own. States are cast to its dtype.
        climb_tol: a step on which ``V`` climbs above the lowest value it had reached by more
            than ``climb_tol * max(that value, level)`` is undone and tried again 10 times
            shorter, down to ``1e-6 min(horizon, 1/alpha)``: an overshoot of the solver goes
            away as the step shrinks, a rise of the true solution does not. A climb that
            remains at the shortest step is recorded, and the start leaves the batch
            (``dropped``). ``None``: climbs are only recorded.
        progress: called now and then with the smallest time reached by a start still in the
            batch and their number.

    Returns:
        A :class:`SettleResult`; ``nfe`` counts batched calls.
    """
    if not (horizon > 0 and rtol > 0 and atol > 0 and critical_time > 0 and max_steps >= 1):
        raise ValueError(
            f"need horizon, rtol, atol, critical_time > 0 and max_steps >= 1; got {horizon}, "
            f"{rtol}, {atol}, {critical_time}, {max_steps}"
        )
    dyn = model.dynamics
    V_fn = dyn.lyapunov if lyapunov is None else lyapunov
    level = level_of_E(dyn)
    h_floor = 1e-6 * min(horizon, 1.0 / dyn.alpha)
    vt = _dtype(V_fn, x0.dtype)
    N = x0.shape[0]
    with torch.no_grad():
        model.sync_attractors()
        if stiff is not None:
            stiff.sync_attractors()
        V0, _ = _V_and_grad_norm(V_fn, x0.detach().to(vt))
        V_low = V0.clone()  # the lowest V reached so far
        ceiling = torch.clamp(V0, min=level)
        neg_inf = torch.full((N,), -math.inf, dtype=vt)
        max_rise, climb, climb_rel = neg_inf.clone(), neg_inf.clone(), neg_inf.clone()
        t_settled = torch.full((N,), math.inf, dtype=vt)
        finite = torch.isfinite(x0).all(-1) & torch.isfinite(V0)
        in_set = V0 <= level * (1 + rise_tol)
        t_settled[in_set] = 0.0
        dropped = torch.zeros(N, dtype=torch.bool)
        crit_since = torch.full((N,), math.nan, dtype=torch.float64)

        def on_step(rows: Tensor, x: Tensor, t: Tensor, h: Tensor) -> tuple[Tensor, Tensor]:
            V_new, g_new = _V_and_grad_norm(V_fn, x.to(vt))
            floor = torch.clamp(V_low[rows], min=level)
            up = torch.where(torch.isfinite(V_new), V_new - floor, math.inf)
            high = torch.zeros_like(up, dtype=torch.bool)
            if climb_tol is not None:
                high = torch.isfinite(V_new) & (up / floor > climb_tol)
            retry = high & (h > h_floor)
            stop = torch.zeros_like(retry)
            k = (~retry).nonzero().squeeze(-1)  # the steps taken
            rows, V_new, g_new, up, floor, t = rows[k], V_new[k], g_new[k], up[k], floor[k], t[k]
            ok = torch.isfinite(V_new)
            climb[rows] = torch.maximum(climb[rows], up)
            climb_rel[rows] = torch.maximum(climb_rel[rows], up / floor)
            max_rise[rows] = torch.maximum(max_rise[rows], V_new - ceiling[rows])
            V_low[rows] = torch.where(ok, torch.minimum(V_low[rows], V_new), V_low[rows])
            finite[rows] &= ok
            newly = ok & (V_new <= level * (1 + rise_tol))
            t_settled[rows[newly]] = t[newly].to(vt)
            # A critical point of V outside E is an equilibrium of f_hat (u = -f there); a
            # start that stays at one for critical_time has settled in X_c.
            crit = ok & (g_new <= critical_tol)
            since = torch.where(crit & crit_since[rows].isnan(), t, crit_since[rows])
            since = torch.where(crit, since, torch.full_like(since, math.nan))
            crit_since[rows] = since
            stuck = crit & (t - since >= critical_time)
            rose = high[k]
            dropped[rows[rose]] = True
            stop[k] = newly | stuck | rose | ~ok
            return stop, retry

        start = finite & ~in_set
        t_end = torch.where(start, horizon, 0.0).double()
        with dyn.lyapunov.cached(), cached(stiff):
            x, t, broke, counter = integrate_rows(
                model, stiff, x0, t_end, rtol, atol, max_steps, on_step, progress
            )
        finite &= ~broke
        V_final, g_final = _V_and_grad_norm(V_fn, x.to(vt))
        in_E = V_final <= level * (1 + rise_tol)
        near_critical = ~in_E & (g_final <= critical_tol)
    return SettleResult(
        level=level,
        x_final=x.to(x0.dtype),
        V_initial=V0,
        V_final=V_final,
        max_rise=max_rise,
        t_settled=t_settled,
        in_E=in_E & finite,
        near_critical=near_critical & finite,
        finite=finite,
        nfe=counter[0],
        max_climb=climb,
        max_climb_rel=climb_rel,
        dropped=dropped,
        t_final=t.to(vt),
        evaluations=counter[1],
    )


def _dtype(module: torch.nn.Module, default: torch.dtype) -> torch.dtype:
    for tensor in (*module.parameters(), *module.buffers()):
        if tensor.is_floating_point():
            return tensor.dtype
    return default


def _V_and_grad_norm(V_fn: torch.nn.Module, x: Tensor) -> tuple[Tensor, Tensor]:
    with torch.enable_grad():
        xg = x.detach().clone().requires_grad_(True)
        V = V_fn(xg)
        (grad_V,) = torch.autograd.grad(V.sum(), xg)
    return V.detach(), grad_V.norm(dim=-1)
