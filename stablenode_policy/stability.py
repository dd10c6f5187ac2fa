r"""Empirical check of Theorem 1: do trajectories settle in :math:`E`?

Theorem 1: solutions of :math:`\dot x = \hat f(x)` converge to
:math:`E = \{V \le 1/(s\alpha)\} \cup X_c`, with :math:`X_c` the critical points of ``V`` other
than the attractors. The sublevel set :math:`\{V \le 1/(s\alpha)\}` is forward invariant (on its
boundary :math:`\dot V < 0` in every branch of eq. 4), so a trajectory that has entered it
can be dropped from the solve. That keeps long-horizon checks cheap: what stays in the batch
is only what has not settled yet, and the stiff motion that a nominal field with
:math:`f(x^*) \ne 0` produces inside :math:`E` is never integrated.

References:
    Sochopoulos, Gienger and Vijayakumar. Learning Deep Dynamical Systems using Stable Neural
    ODEs, Theorem 1 and its proof (Appendix A).
"""

from __future__ import annotations

import dataclasses

import torch
from torch import Tensor

from .model import StableNODE

__all__ = ["SettleResult", "settle"]


@dataclasses.dataclass(frozen=True)
class SettleResult:
    """Outcome of :func:`settle` for ``N`` latent starts (all tensors have leading size ``N``).

    Attributes:
        level: :math:`1/(s\\alpha)`, the level of :math:`E`'s sublevel set.
        x_final: final states, ``(N, d)``.
        V_initial, V_final: ``V`` at the start and at the end, ``(N,)``.
        max_rise: largest ``V(x(t)) - max(V(x0), level)`` over the sampled times, ``(N,)``;
            Theorem 1 says it is ``<= 0`` (up to solver tolerance).
        t_settled: time at which ``V <= level`` first held (``inf`` if never), ``(N,)``.
        in_E: ended with ``V <= level``.
        near_critical: ended outside that set with ``|grad V| <= critical_tol``
            (a point of :math:`X_c`).
        finite: no NaN or inf along the sampled path.
        nfe: right-hand-side evaluations over all chunks.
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

    @property
    def unsettled(self) -> Tensor:
        """Neither in E nor near a critical point, or not finite: a violation."""
        return ~(self.in_E | self.near_critical) | ~self.finite


def settle(
    model: StableNODE,
    x0: Tensor,
    horizon: float = 100.0,
    chunk: float = 2.0,
    samples_per_chunk: int = 10,
    critical_tol: float = 1e-3,
    rise_tol: float = 1e-6,
) -> SettleResult:
    """Integrate latent starts ``x0`` ``(N, d)`` until each enters :math:`E` or ``horizon``.

    Integration runs in chunks of ``chunk`` time units; after each chunk the trajectories with
    ``V <= level`` leave the batch. ``V`` is sampled ``samples_per_chunk`` times per chunk for
    ``max_rise``. ``rise_tol`` (relative) is the solver-tolerance slack used to decide that a
    sampled ``V`` counts as "in E". A trajectory whose ``|grad V|`` stays below
    ``critical_tol`` over a whole chunk has settled at a critical point and leaves the batch
    too. Runs without autograd.
    """
    if not (horizon > 0 and chunk > 0 and samples_per_chunk >= 1):
        raise ValueError(
            f"need horizon > 0, chunk > 0, samples_per_chunk >= 1; got {horizon}, {chunk}, "
            f"{samples_per_chunk}"
        )
    dyn = model.dynamics
    V_fn = dyn.lyapunov
    level = 1.0 / (dyn.s * dyn.alpha)
    with torch.no_grad():
        model.sync_attractors()
        x = x0.detach().clone()
        N = x.shape[0]
        V0 = V_fn(x)
        ceiling = torch.clamp(V0, min=level)
        max_rise = torch.full((N,), -float("inf"), dtype=x.dtype)
        t_settled = torch.full((N,), float("inf"), dtype=x.dtype)
        finite = torch.isfinite(x).all(-1)
        done = (V0 <= level) | ~finite
        was_critical = torch.zeros(N, dtype=torch.bool)
        t_settled[V0 <= level] = 0.0
        nfe, t = 0, 0.0
        while t < horizon and not bool(done.all()):
            active = (~done).nonzero().squeeze(-1)
            ts = torch.linspace(t, min(t + chunk, horizon), samples_per_chunk + 1, dtype=x.dtype)
            path = model.integrate(x[active], ts)  # (A, S, d)
            nfe += model.nfe
            ok = torch.isfinite(path).flatten(1).all(-1)
            V_path = V_fn(path.flatten(0, 1)).reshape(path.shape[:2])
            V_path = torch.where(ok[:, None], V_path, torch.full_like(V_path, float("inf")))
            max_rise[active] = torch.maximum(
                max_rise[active], (V_path - ceiling[active, None]).max(1).values
            )
            x[active] = torch.where(ok[:, None], path[:, -1], x[active])
            finite[active] = ok
            hit = V_path <= level * (1 + rise_tol)
            first = torch.where(hit.any(1), hit.float().argmax(1), -1)
            newly = (first >= 0) & ok
            t_settled[active[newly]] = ts[first[newly]]
            # A critical point of V outside E is an equilibrium of f_hat (u = -f there), and
            # the field around it is stiff; a trajectory that sat at one for a whole chunk
            # has settled in X_c and leaves the batch.
            crit = _grad_norm(V_fn, x[active]) <= critical_tol
            stuck = crit & was_critical[active] & ok
            was_critical[active] = crit
            done[active[newly | stuck | ~ok]] = True
            t = float(ts[-1])
        V_final = V_fn(x)
        in_E = V_final <= level * (1 + rise_tol)
        near_critical = ~in_E & (_grad_norm(V_fn, x) <= critical_tol)
    return SettleResult(
        level=level,
        x_final=x,
        V_initial=V0,
        V_final=V_final,
        max_rise=max_rise,
        t_settled=t_settled,
        in_E=in_E & finite,
        near_critical=near_critical & finite,
        finite=finite,
        nfe=nfe,
    )


def _grad_norm(V_fn: torch.nn.Module, x: Tensor) -> Tensor:
    with torch.enable_grad():
        xg = x.detach().clone().requires_grad_(True)
        (grad_V,) = torch.autograd.grad(V_fn(xg).sum(), xg)
    return grad_V.norm(dim=-1)
