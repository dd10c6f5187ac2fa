r"""Empirical check of Theorem 1: do trajectories settle in :math:`E`?

Theorem 1: solutions of :math:`\dot x = \hat f(x)` converge to
:math:`E = \{V \le 1/(s\alpha)\} \cup X_c`, with :math:`X_c` the critical points of ``V`` other
than the attractors. The sublevel set :math:`\{V \le 1/(s\alpha)\}` is forward invariant (on its
boundary :math:`\dot V < 0` in every branch of eq. 4), so a trajectory that has entered it
can be dropped from the solve. That keeps long-horizon checks cheap: what stays in the batch
is only what has not settled yet, and the stiff motion that a nominal field with
:math:`f(x^*) \ne 0` produces inside :math:`E` is never integrated.

Outside that set :math:`\dot V \le 0` in every branch of eq. 4, so along a path ``V`` may not
climb above the lowest value it has reached until the path enters it. :func:`settle` solves the
batch with the model's own solver, whose error control is one norm over the whole batch
(torchdiffeq's RMS norm): one start's local error may then exceed the tolerance by up to
:math:`\sqrt{N d}`, enough to make ``V`` rise on an outlier near :math:`E`. :func:`settle_each`
is the same check with a step size and error control per start, batched: every start is
accurate to the tolerance on its own, takes only the steps it needs, and leaves the batch the
step it settles. Trained fields are stiff near the attractors (the corrective term cancels a
nominal field with :math:`f(x^*) \ne 0`, and the Jacobian of :math:`\hat f` grows like
:math:`|f| / |x - x^*|`), so a start whose explicit (dopri5) steps are held by stability
continues with a Rosenbrock method, whose steps are not. :func:`integrate_each` returns the
paths themselves, for figures.

References:
    Sochopoulos, Gienger and Vijayakumar. Learning Deep Dynamical Systems using Stable Neural
    ODEs, Theorem 1 and its proof (Appendix A).
    Dormand and Prince. A family of embedded Runge-Kutta formulae. J. Comp. Appl. Math., 1980.
    Hairer, Norsett and Wanner. Solving Ordinary Differential Equations I, sec. II.10
    (stiffness detection in dopri5).
    Shampine and Reichelt. The MATLAB ODE Suite. SIAM J. Sci. Comput., 1997 (ode23s).
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
from collections.abc import Callable

import torch
from torch import Tensor

from .lyapunov import Lyapunov
from .model import StableNODE

__all__ = [
    "SettleResult",
    "integrate_each",
    "level_of_E",
    "settle",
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
        nfe: right-hand-side evaluations over all chunks (each on a batch).
        max_climb: (:func:`settle_each`) largest ``V(x_n) - max(min_{k<n} V(x_k), level)``
            over the steps, ``(N,)``, ``-inf`` where no step was taken: how far ``V`` climbed
            above the lowest value it had reached outside the sublevel set. Theorem 1 says it
            is ``<= 0``.
        max_climb_rel: (:func:`settle_each`) the same divided by
            ``max(min_{k<n} V(x_k), level)``.
        dropped: (:func:`settle_each`) left early because ``V`` climbed (``climb_tol``).
        t_final: (:func:`settle_each`) time each start was integrated to, ``(N,)``.
        evaluations: (:func:`settle_each`) right-hand-side evaluations summed over starts.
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
    max_climb: Tensor | None = None
    max_climb_rel: Tensor | None = None
    dropped: Tensor | None = None
    t_final: Tensor | None = None
    evaluations: int | None = None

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
    level = level_of_E(dyn)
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


def _error_ratio(err: Tensor, x: Tensor, x_new: Tensor, rtol: float, atol: float) -> Tensor:
    """Per row, max over components of ``|err| / (atol + rtol |x|)`` (float64; ``inf`` where
    anything is not finite)."""
    tol = atol + rtol * torch.maximum(x.abs(), x_new.abs())
    ratio = (err.abs() / tol).amax(-1).double()
    good = torch.isfinite(x_new).all(-1) & torch.isfinite(ratio)
    return torch.where(good, ratio, torch.full_like(ratio, math.inf))


def _dp_step(
    field: Field, x: Tensor, f: Tensor, h: Tensor, rtol: float, atol: float
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """One dopri5 step per row of ``x`` ``(B, d)`` with ``f = field(x)`` and steps ``h``
    ``(B,)`` (float64). Returns the 5th-order states, the field there (first-same-as-last),
    each row's error ratio and its stiffness estimate ``h |lambda|``."""
    hx = h.to(x.dtype)[:, None]
    k, xs = [f], [x]
    for row in _DP_A:
        xs.append(x + hx * sum(a * kj for a, kj in zip(row, k, strict=True) if a))
        k.append(field(xs[-1]))
    err = hx * sum(e * kj for e, kj in zip(_DP_E, k, strict=True) if e)
    ratio = _error_ratio(err, x, xs[-1], rtol, atol)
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
    field: Field, x: Tensor, f: Tensor, h: Tensor, rtol: float, atol: float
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
    ratio = _error_ratio(hx / 6.0 * (k1 - 2.0 * k2 + k3), x, x_new, rtol, atol)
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


def _integrate_rows(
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
    """The per-start solver of :func:`settle_each` and :func:`integrate_each`.

    Starts ``x0`` ``(N, d)`` integrate to their ``t_end`` ``(N,)``: dopri5 with the model's
    field in ``x0``'s dtype; a start that turns stiff, or whose step overflows, continues with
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
        h[active] = _first_step(x[active], f[active], time_scale)
    rounds = 0
    while active.numel():
        done = torch.zeros(N, dtype=torch.bool)
        for stiff_mode in (False, True):
            rows = active[(is_stiff[active] == stiff_mode) & ~done[active]]
            if not rows.numel():
                continue
            ha = torch.minimum(h[rows], t_end[rows] - t[rows])
            if stiff_mode:
                x_new, f_new, ratio = _ros_step(field64, x[rows], f[rows], ha, rtol, atol)
                h[rows] = _next_step(ha, ratio, order=3)
            else:
                x_new, f_new, ratio, h_lambda = _dp_step(
                    field, x[rows].to(dt), f[rows].to(dt), ha, rtol, atol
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


def _first_step(x: Tensor, f: Tensor, time_scale: float) -> Tensor:
    """1% of the time ``|x| / |f|`` takes, within ``[1e-9, 1] * time_scale``; float64."""
    h = 0.01 * (x.norm(dim=-1).clamp(min=1.0) / f.norm(dim=-1)).double()
    return h.nan_to_num(time_scale, posinf=time_scale).clamp(1e-9 * time_scale, time_scale)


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
    ``atol + rtol |x|``) are per start. After every step ``V`` is evaluated; a start leaves
    the batch when ``V <= level (1 + rise_tol)`` (it entered :math:`E`'s sublevel set), when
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
        A :class:`SettleResult` with every optional field set; ``nfe`` counts batched calls.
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
        with dyn.lyapunov.cached(), _cached(stiff):
            x, t, broke, counter = _integrate_rows(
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
    (a float or ``(N,)``), with :func:`settle_each`'s per-start solver.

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

    with torch.no_grad(), model.dynamics.lyapunov.cached(), _cached(stiff):
        model.sync_attractors()
        if stiff is not None:
            stiff.sync_attractors()
        _integrate_rows(model, stiff, x0.detach(), t_end, rtol, atol, max_steps, on_step)
    row, time_, state = torch.cat(rows), torch.cat(times), torch.cat(states)
    order = torch.argsort(row, stable=True)
    counts = torch.bincount(row, minlength=N).tolist()
    return list(zip(time_[order].split(counts), state[order].split(counts), strict=True))


def _cached(model: StableNODE | None) -> contextlib.AbstractContextManager:
    return contextlib.nullcontext() if model is None else model.dynamics.lyapunov.cached()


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


def _grad_norm(V_fn: torch.nn.Module, x: Tensor) -> Tensor:
    with torch.enable_grad():
        xg = x.detach().clone().requires_grad_(True)
        (grad_V,) = torch.autograd.grad(V_fn(xg).sum(), xg)
    return grad_V.norm(dim=-1)
