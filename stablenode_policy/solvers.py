r"""Per-start adaptive solvers: every row of a batch with its own step size and error control.

torchdiffeq's solvers (what :meth:`~stablenode_policy.model.StableNODE.integrate` uses) control
one norm over the whole batch, so one start's local error may exceed the tolerance by up to
:math:`\sqrt{N d}`. The solvers here step each start on its own: dopri5 with Hairer's
stiffness test, and where a start's explicit steps are held by stability (trained fields are
stiff near the attractors, where the corrective term cancels a nominal field with
:math:`f(x^*) \ne 0`, and the Jacobian of :math:`\hat f` grows like :math:`|f| / |x - x^*|`),
a Rosenbrock method (ode23s) in float64, whose steps are not. :func:`integrate_rows` is the
stepping loop with a per-step callback (:func:`~stablenode_policy.theorem1.settle_each` stops
starts through it); :func:`integrate_each` returns the paths, for figures.

References:
    Dormand and Prince. A family of embedded Runge-Kutta formulae. J. Comp. Appl. Math., 1980.
    Hairer, Norsett and Wanner. Solving Ordinary Differential Equations I, sec. II.10
    (stiffness detection in dopri5).
    Shampine and Reichelt. The MATLAB ODE Suite. SIAM J. Sci. Comput., 1997 (ode23s).
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable

import torch
from torch import Tensor

from .model import StableNODE

__all__ = ["Field", "cached", "integrate_each", "integrate_rows", "nearest_attractor"]


# Dormand-Prince 5(4): stage rows (the last one holds the 5th-order weights) and the error
# weights, 5th minus embedded 4th order.
_DP_A = (
    (1 / 5,),
    (3 / 40, 9 / 40),
    (44 / 45, -56 / 15, 32 / 9),
    (19372 / 6561, -25360 / 2187, 64448 / 6561, -212 / 729),
    (9017 / 3168, -355 / 33, 46732 / 5247, 49 / 176, -5103 / 18656),
    (35 / 384, 0.0, 500 / 1113, 125 / 192, -2187 / 6784, 11 / 84),
)
_DP_B4 = (5179 / 57600, 0.0, 7571 / 16695, 393 / 640, -92097 / 339200, 187 / 2100, 1 / 40)
_DP_E = tuple(b - b4 for b, b4 in zip((*_DP_A[-1], 0.0), _DP_B4, strict=True))
# Hairer's stiffness test for dopri5: h |lambda| estimated above 3.25 on 15 accepted steps
# (6 below in a row reset the count) means the step is held by stability, not accuracy.
_STIFF_HLAMBDA, _STIFF_STEPS, _NONSTIFF_STEPS = 1.5, 15, 6
# ode23s (Shampine and Reichelt 1997): a Rosenbrock W-method of order 2 with an order-3 error
# estimate; L-stable, so its steps are not limited by the stiff eigenvalues.
_ROS_D = 1.0 / (2.0 + math.sqrt(2.0))
_ROS_E32 = 6.0 + math.sqrt(2.0)

Field = Callable[[Tensor], Tensor]


def _error_ratio(
    err: Tensor, x: Tensor, x_new: Tensor, rtol: float, atol: float, origin: Tensor
) -> Tensor:
    """Per row, max over components of ``|err| / (atol + rtol |x - origin|)`` (float64;
    ``inf`` where anything is not finite)."""
    tol = atol + rtol * torch.maximum((x - origin).abs(), (x_new - origin).abs())
    ratio = (err.abs() / tol).amax(-1).double()
    good = torch.isfinite(x_new).all(-1) & torch.isfinite(ratio)
    return torch.where(good, ratio, torch.full_like(ratio, math.inf))


def _dp_step(
    field: Field, x: Tensor, f: Tensor, h: Tensor, rtol: float, atol: float, origin: Tensor
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """One dopri5 step per row of ``x`` ``(B, d)`` with ``f = field(x)`` and steps ``h``
    ``(B,)`` (float64), errors relative to ``|x - origin|``. Returns the 5th-order states,
    the field there (first-same-as-last), each row's error ratio and its stiffness estimate
    ``h |lambda|``."""
    hx = h.to(x.dtype)[:, None]
    k, xs = [f], [x]
    for row in _DP_A:
        xs.append(x + hx * sum(a * kj for a, kj in zip(row, k, strict=True) if a))
        k.append(field(xs[-1]))
    err = hx * sum(e * kj for e, kj in zip(_DP_E, k, strict=True) if e)
    ratio = _error_ratio(err, x, xs[-1], rtol, atol, origin)
    ratio = torch.where(torch.isfinite(k[-1]).all(-1), ratio, torch.full_like(ratio, math.inf))
    # The last two stages sit at the same time: their difference quotient estimates |lambda|.
    h_lambda = h * ((k[-1] - k[-2]).norm(dim=-1) / (xs[-1] - xs[-2]).norm(dim=-1)).double()
    return xs[-1], k[-1], ratio, h_lambda.nan_to_num(0.0)


def _jacobian(field: Field, x: Tensor, f: Tensor) -> Tensor:
    """Forward-difference Jacobian ``(B, d, d)`` of ``field`` at ``x`` (one batched call)."""
    B, d = x.shape
    step = math.sqrt(torch.finfo(x.dtype).eps) * x.abs().clamp(min=1.0)  # (B, d)
    shifted = x[:, None, :] + torch.diag_embed(step)  # row j moved along axis j
    f_shift = field(shifted.reshape(B * d, d)).reshape(B, d, d)
    return ((f_shift - f[:, None, :]) / step[:, :, None]).transpose(1, 2)


def _ros_step(
    field: Field, x: Tensor, f: Tensor, h: Tensor, rtol: float, atol: float, origin: Tensor
) -> tuple[Tensor, Tensor, Tensor]:
    """One ode23s step per row (see :func:`_dp_step`; no stiffness estimate)."""
    hx = h.to(x.dtype)[:, None]
    J = _jacobian(field, x, f)
    eye = torch.eye(x.shape[1], dtype=x.dtype)
    lu, pivots = torch.linalg.lu_factor(eye - (h.to(x.dtype) * _ROS_D)[:, None, None] * J)

    def solve(b: Tensor) -> Tensor:
        return torch.linalg.lu_solve(lu, pivots, b.unsqueeze(-1)).squeeze(-1)

    k1 = solve(f)
    f1 = field(x + 0.5 * hx * k1)
    k2 = solve(f1 - k1) + k1
    x_new = x + hx * k2
    f_new = field(x_new)
    k3 = solve(f_new - _ROS_E32 * (k2 - f1) - 2.0 * (k1 - f))
    ratio = _error_ratio(hx / 6.0 * (k1 - 2.0 * k2 + k3), x, x_new, rtol, atol, origin)
    ratio = torch.where(torch.isfinite(f_new).all(-1), ratio, torch.full_like(ratio, math.inf))
    return x_new, f_new, ratio


def _next_step(h: Tensor, ratio: Tensor, order: int) -> Tensor:
    """Step-size control: grow by at most 5 (10 for dopri5), shrink by at most 10 (5), never
    grow after a rejected step."""
    lo, hi = (0.2, 10.0) if order == 5 else (0.1, 5.0)
    factor = (0.9 * ratio.clamp(min=1e-10) ** (-1.0 / order)).clamp(lo, hi)
    return h * torch.where(ratio <= 1.0, factor, factor.clamp(max=1.0))


def _fields(model: StableNODE, stiff: StableNODE | None) -> tuple[Field, Field | None, list[int]]:
    counter = [0, 0]  # batched calls, rows evaluated

    def field_of(m: StableNODE) -> Field:
        def field(x: Tensor) -> Tensor:
            counter[0] += 1
            counter[1] += x.shape[0]
            return m.dynamics(torch.zeros((), dtype=x.dtype), x)

        return field

    return field_of(model), None if stiff is None else field_of(stiff), counter


def integrate_rows(
    model: StableNODE,
    stiff: StableNODE | None,
    x0: Tensor,
    t_end: Tensor,
    rtol: float,
    atol: float,
    max_steps: int,
    on_step: Callable[[Tensor, Tensor, Tensor, Tensor], tuple[Tensor, Tensor]],
    progress: Callable[[float, int], None] | None = None,
) -> tuple[Tensor, Tensor, Tensor, list[int]]:
    """The per-start solver of :func:`~stablenode_policy.theorem1.settle_each` and
    :func:`integrate_each`.

    Starts ``x0`` ``(N, d)`` integrate to their ``t_end`` ``(N,)``: dopri5 with the model's
    field in ``x0``'s dtype, each step's error measured against ``atol + rtol |x - x^*|``
    with :math:`x^*` the latent attractor nearest to the start (:func:`nearest_attractor`);
    a start that turns stiff, or whose step overflows, continues with
    ode23s on ``stiff``'s field (float64) if given. Each step that passes the error control
    goes to ``on_step(rows, x, t, h)`` (new states as float64, new times, step sizes), which
    returns ``(stop, retry)`` masks over ``rows``: a retried step is undone and tried again 10
    times shorter; the others are taken, and ``stop`` ends those starts.

    Returns:
        Final states (float64), times, a mask of starts whose solve broke down (no finite step
        above ``1e-10 (1 + t)``) and the ``[calls, rows]`` evaluation counter.
    """
    field, field64, counter = _fields(model, stiff)
    dt = x0.dtype
    N = x0.shape[0]
    x = x0.detach().double().clone()
    origin = nearest_attractor(model, x)
    f = torch.zeros_like(x)
    t = torch.zeros(N, dtype=torch.float64)
    h = torch.zeros(N, dtype=torch.float64)
    steps = torch.zeros(N, dtype=torch.long)
    stiff_steps = torch.zeros(N, dtype=torch.long)
    nonstiff_steps = torch.zeros(N, dtype=torch.long)
    is_stiff = torch.zeros(N, dtype=torch.bool)
    broke = ~torch.isfinite(x).all(-1)
    active = (~broke & (t_end > 0)).nonzero().squeeze(-1)
    if active.numel():
        f[active] = field(x[active].to(dt)).double()
        time_scale = min(float(t_end[active].max()), 1.0 / model.dynamics.alpha)
        h[active] = _first_step(x[active] - origin[active], f[active], time_scale)
    rounds = 0
    while active.numel():
        done = torch.zeros(N, dtype=torch.bool)
        for stiff_mode in (False, True):
            rows = active[(is_stiff[active] == stiff_mode) & ~done[active]]
            if not rows.numel():
                continue
            ha = torch.minimum(h[rows], t_end[rows] - t[rows])
            if stiff_mode:
                x_new, f_new, ratio = _ros_step(
                    field64, x[rows], f[rows], ha, rtol, atol, origin[rows]
                )
                h[rows] = _next_step(ha, ratio, order=3)
            else:
                x_new, f_new, ratio, h_lambda = _dp_step(
                    field, x[rows].to(dt), f[rows].to(dt), ha, rtol, atol, origin[rows].to(dt)
                )
                x_new, f_new = x_new.double(), f_new.double()
                h[rows] = _next_step(ha, ratio, order=5)
            accept = ratio <= 1.0
            if accept.any():
                stop, retry = on_step(
                    rows[accept], x_new[accept], t[rows[accept]] + ha[accept], ha[accept]
                )
                again = torch.zeros_like(accept)
                again[accept] = retry
                h[rows[again]] = ha[again] / 10
                accept &= ~again
                done[rows[accept]] = stop[~retry]
            acc = rows[accept]
            x[acc], f[acc] = x_new[accept], f_new[accept]
            t[acc] += ha[accept]
            steps[acc] += 1
            done[acc] |= (t[acc] >= t_end[acc] * (1 - 1e-12)) | (steps[acc] >= max_steps)
            if not stiff_mode and field64 is not None:
                high = accept & (h_lambda > _STIFF_HLAMBDA)
                stiff_steps[rows[high]] += 1
                nonstiff_steps[rows[high]] = 0
                low = rows[accept & ~high]
                nonstiff_steps[low] += 1
                stiff_steps[low[nonstiff_steps[low] >= _NONSTIFF_STEPS]] = 0
            # A step that keeps failing far below the time scale: the solve broke down, unless
            # the float64 stiff solver has yet to try.
            failed = (ratio > 1.0) & (h[rows] < 1e-10 * (1.0 + t[rows]))
            if not stiff_mode and field64 is not None:
                stiff_now = (stiff_steps[rows] >= _STIFF_STEPS) | ~torch.isfinite(ratio) | failed
                switch = rows[stiff_now & ~done[rows]]
                if switch.numel():
                    is_stiff[switch] = True
                    f[switch] = field64(x[switch])
                failed = torch.zeros_like(failed)
            broke[rows[failed]] = True
            done[rows[failed]] = True
        active = active[~done[active]]
        rounds += 1
        if progress is not None and (rounds % 20 == 0 or not active.numel()):
            progress(float(t[active].min()) if active.numel() else float(t_end.max()), len(active))
    return x, t, broke, counter


def nearest_attractor(model: StableNODE, x: Tensor) -> Tensor:
    r"""Per row of ``x`` ``(N, d)``, the latent attractor of ``model`` nearest to it
    ``(N, d)`` (in ``x``'s dtype): the origin the per-start solvers measure relative errors
    from. The field is the same in any translated frame, so the error control should be too;
    relative to :math:`|x|` it is not, and a latent attractor far from the origin (where
    :math:`\psi^{-1}(0)` happens to land) makes ``rtol |x|`` swamp the motion near it."""
    X_e = model.latent_attractors().detach().to(x)
    return X_e[torch.cdist(x, X_e).argmin(-1)]


def _first_step(x: Tensor, f: Tensor, time_scale: float) -> Tensor:
    """1% of the time ``|x| / |f|`` takes, within ``[1e-9, 1] * time_scale``; float64."""
    h = 0.01 * (x.norm(dim=-1).clamp(min=1.0) / f.norm(dim=-1)).double()
    return h.nan_to_num(time_scale, posinf=time_scale).clamp(1e-9 * time_scale, time_scale)


def integrate_each(
    model: StableNODE,
    x0: Tensor,
    t_end: float | Tensor,
    rtol: float = 1e-4,
    atol: float = 1e-5,
    stiff: StableNODE | None = None,
    max_steps: int = 100_000,
) -> list[tuple[Tensor, Tensor]]:
    """Paths of ``model``'s latent field from ``x0`` ``(N, d)``, each to its own ``t_end``
    (a float or ``(N,)``), with :func:`integrate_rows`.

    Returns:
        Per start, the accepted times ``(n_i,)`` (float64, from 0) and states ``(n_i, d)``
        (float64); a start stops early where its solve broke down.
    """
    N = x0.shape[0]
    t_end = torch.as_tensor(t_end, dtype=torch.float64).expand(N).clone()
    rows, times, states = [torch.arange(N)], [torch.zeros(N, dtype=torch.float64)], [x0.double()]

    def on_step(acc: Tensor, x: Tensor, t: Tensor, h: Tensor) -> tuple[Tensor, Tensor]:
        rows.append(acc)
        times.append(t.clone())
        states.append(x.clone())
        no = torch.zeros(len(acc), dtype=torch.bool)
        return no, no

    with torch.no_grad(), model.dynamics.lyapunov.cached(), cached(stiff):
        model.sync_attractors()
        if stiff is not None:
            stiff.sync_attractors()
        integrate_rows(model, stiff, x0.detach(), t_end, rtol, atol, max_steps, on_step)
    row, time_, state = torch.cat(rows), torch.cat(times), torch.cat(states)
    order = torch.argsort(row, stable=True)
    counts = torch.bincount(row, minlength=N).tolist()
    return list(zip(time_[order].split(counts), state[order].split(counts), strict=True))


def cached(model: StableNODE | None) -> contextlib.AbstractContextManager:
    """``model``'s Lyapunov memo (:meth:`~.lyapunov.Lyapunov.cached`), or nothing for ``None``."""
    return contextlib.nullcontext() if model is None else model.dynamics.lyapunov.cached()
