r"""The package's ODE integrators on output grids, behind one interface and one registry.

:func:`odeint` solves :math:`\dot x = f(t, x)` from ``x0`` ``(B, d)`` and returns the states at
the output times ``t`` ``(T,)`` as ``(B, T, d)``; :data:`SOLVERS` maps each method's name to
its function (as torchdiffeq's ``SOLVERS`` does):

- ``"dopri5"``: torchdiffeq's adaptive Dormand-Prince 5(4), one error norm over the batch.
- ``"rk4"``: torchdiffeq's fixed-step RK4 (its 3/8 rule), steps of ``step_size`` or on ``t``.
- ``"euler"``: explicit Euler on torchdiffeq's grid with its linear interpolation at the
  outputs, operation for operation (the same numbers), as a plain loop without the solver's
  per-step machinery; :func:`euler_grid` is that grid (the compiled planner of
  :meth:`~stablenode_policy.model.StableNODE.compile_planning` steps on it too).
- ``"rk4-classic"``: the classical Runge-Kutta method, ``substeps`` equal steps between
  consecutive outputs (the Euclideanizing Flows baseline's integrator).

Every method takes ``adjoint_params`` (gradients by torchdiffeq's adjoint ODE instead of
autodiff through the steps) except ``"rk4-classic"``. The per-start adaptive solvers, which
step every row of a batch with its own step size and error control, are
:mod:`stablenode_policy.solvers`; ``tests/test_integrators.py`` runs one table of closed-form
problems through all of them.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import torch
import torchdiffeq
from torch import Tensor

from .checks import check_int

__all__ = ["ADJOINT_SOLVERS", "Field", "SOLVERS", "euler_grid", "odeint"]

#: A field ``f(t, x)``: time (a scalar tensor) and states ``(B, d)`` to ``(B, d)``.
Field = Callable[[Tensor, Tensor], Tensor]


def _torchdiffeq(method: str) -> Callable[..., Tensor]:
    def solve(
        field: Field,
        x0: Tensor,
        t: Tensor,
        *,
        rtol: float = 1e-5,
        atol: float = 1e-6,
        step_size: float | None = None,
        adjoint_params: Sequence[Tensor] | None = None,
    ) -> Tensor:
        options = {} if step_size is None else {"step_size": step_size}
        kwargs = dict(rtol=rtol, atol=atol, method=method, options=options)
        if adjoint_params is not None:
            x = torchdiffeq.odeint_adjoint(
                field, x0, t, adjoint_params=tuple(adjoint_params), **kwargs
            )
        else:
            x = torchdiffeq.odeint(field, x0, t, **kwargs)
        return x.transpose(0, 1)

    solve.__name__ = method
    solve.__doc__ = f"torchdiffeq's {method!r} (see the module docstring)."
    return solve


def euler_grid(t: Tensor, step_size: float | None) -> tuple[Tensor, list[tuple[int, int, int]]]:
    """torchdiffeq's Euler grid for output times ``t``, and where each output comes from.

    The grid runs from ``t[0]`` in steps of ``step_size`` (or is ``t`` itself), its last point
    moved to ``t[-1]``. Output ``j`` is read after step ``i`` (grid ``i`` to ``i + 1``) as
    ``(j, i, 0)`` grid point ``i``, ``(j, i, 1)`` grid point ``i + 1``, or ``(j, i, 2)`` linear
    interpolation between them; output 0 is the initial state."""
    h = step_size
    if h is None:
        grid = t
    else:
        n = int(torch.ceil((t[-1] - t[0]) / h + 1).item())
        grid = torch.arange(0, n, dtype=t.dtype, device=t.device) * h + t[0]
        grid[-1] = t[-1]
    grid_s, t_s = grid.tolist(), t.tolist()
    slots, j = [], 1
    for i in range(len(grid_s) - 1):
        t0, t1 = grid_s[i], grid_s[i + 1]
        while j < len(t_s) and t1 >= t_s[j]:
            slots.append((j, i, 0 if t_s[j] == t0 else 1 if t_s[j] == t1 else 2))
            j += 1
    return grid, slots


def _euler(
    field: Field,
    x0: Tensor,
    t: Tensor,
    *,
    step_size: float | None = None,
    adjoint_params: Sequence[Tensor] | None = None,
    **tolerances: float,
) -> Tensor:
    """Explicit Euler on :func:`euler_grid` (see the module docstring); the tolerances are
    accepted and unused, as torchdiffeq's fixed-step solvers do."""
    if adjoint_params is not None:
        return _torchdiffeq("euler")(
            field, x0, t, step_size=step_size, adjoint_params=adjoint_params, **tolerances
        )
    grid, slots = euler_grid(t, step_size)
    dts = (grid[1:] - grid[:-1]).unbind()
    # Filled in place, as torchdiffeq does, so that backward sums in the same order.
    out = torch.empty(len(t), *x0.shape, dtype=x0.dtype, device=x0.device)
    out[0] = x0
    k, y0 = 0, x0
    for i, dt in enumerate(dts):
        y1 = y0 + dt * field(grid[i], y0)
        while k < len(slots) and slots[k][1] == i:
            j, _, kind = slots[k]
            if kind == 0:
                out[j] = y0
            elif kind == 1:
                out[j] = y1
            else:
                out[j] = y0 + (t[j] - grid[i]) / (grid[i + 1] - grid[i]) * (y1 - y0)
            k += 1
        y0 = y1
    return out.transpose(0, 1)


def _rk4_classic(
    field: Field, x0: Tensor, t: Tensor, *, substeps: int = 1, **tolerances: float
) -> Tensor:
    """Classical RK4, ``substeps`` equal steps between consecutive output times."""
    check_int("substeps", substeps, 1)
    xs, x = [x0], x0
    for t0, dt in zip(t[:-1].tolist(), (t[1:] - t[:-1]).tolist(), strict=True):
        h = dt / substeps
        for n in range(substeps):
            s = t0 + n * h
            k1 = field(s, x)
            k2 = field(s + 0.5 * h, x + 0.5 * h * k1)
            k3 = field(s + 0.5 * h, x + 0.5 * h * k2)
            k4 = field(s + h, x + h * k3)
            x = x + (h / 6) * (k1 + 2 * k2 + 2 * k3 + k4)
        xs.append(x)
    return torch.stack(xs, dim=1)


#: Method name to integrator, each ``(field, x0, t, **options) -> (B, T, d)``.
SOLVERS: dict[str, Callable[..., Tensor]] = {
    "dopri5": _torchdiffeq("dopri5"),
    "euler": _euler,
    "rk4": _torchdiffeq("rk4"),
    "rk4-classic": _rk4_classic,
}
#: The methods that take ``adjoint_params``.
ADJOINT_SOLVERS: tuple[str, ...] = ("dopri5", "euler", "rk4")


def odeint(field: Field, x0: Tensor, t: Tensor, method: str = "dopri5", **options: Any) -> Tensor:
    """Solve :math:`\\dot x = f(t, x)` from ``x0`` ``(B, d)`` at the strictly increasing
    output times ``t`` ``(T,)`` with :data:`SOLVERS` ``[method]``; returns ``(B, T, d)``
    (``[:, 0]`` is ``x0``).

    Options: ``rtol``, ``atol`` (``"dopri5"``), ``step_size`` (``"euler"``, ``"rk4"``;
    ``None`` steps on ``t``), ``substeps`` (``"rk4-classic"``), ``adjoint_params``
    (:data:`ADJOINT_SOLVERS`).
    """
    if method not in SOLVERS:
        raise ValueError(f"method must be one of {tuple(SOLVERS)}, got {method!r}")
    if options.get("adjoint_params") is not None and method not in ADJOINT_SOLVERS:
        raise ValueError(f"method {method!r} has no adjoint; use one of {ADJOINT_SOLVERS}")
    t = torch.as_tensor(t, dtype=x0.dtype, device=x0.device)
    if t.ndim != 1 or t.numel() < 1 or not bool((t[1:] > t[:-1]).all()):
        raise ValueError("t must be a 1-D strictly increasing tensor")
    return SOLVERS[method](field, x0, t, **options)
