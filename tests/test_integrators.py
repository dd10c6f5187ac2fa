r"""One table of closed-form problems through every ODE integrator of the package.

In the manner of torchdiffeq's ``tests/problems.py``: each :class:`Problem` is a linear field
:math:`\hat f(x) = M x` with a known exact solution :math:`x(t) = e^{tM} x_0`, written as a
:class:`StableDynamics` (eq. 4) with :math:`V(x) = |x|^2` so that it can be handed to every
integrator's interface, and one parametrized test runs every (problem, integrator, dtype).

Problems (:data:`PROBLEMS`; 2-D, 4 seeded random starts each; all with :math:`\alpha = 1`,
:math:`\epsilon = 0`, :math:`s = 10^6`):

* ``decay``: :math:`f = \mathrm{diag}(-0.6, -2)\,x`.
  :math:`L = \nabla V^\top f + \alpha V < 0` away from the origin, so eq. (4)'s corrective
  term is 0 and :math:`\hat f = f`.
* ``spiral``: :math:`f = [[-0.6, -3], [3, -0.6]]\,x` (eigenvalues :math:`-0.6 \pm 3i`); again
  :math:`u = 0`.
* ``stiff``: :math:`f = \mathrm{diag}(-1, -1000)\,x`; :math:`u = 0`.
* ``lyapunov_spiral``: the corrective term acts everywhere. An expanding spiral
  :math:`f = [[a, -w], [w, a]]\,x` (:math:`a = 0.5, w = 2`): :math:`L = (2a + \alpha)|x|^2 > 0`,
  eq. (4) gives :math:`u = -(a + \alpha/2)\,x`, so
  :math:`\hat f = [[-\alpha/2, -w], [w, -\alpha/2]]\,x` and
  :math:`V(t) = V_0 e^{-\alpha t}` (the known Lyapunov decay of tests/test_verify.py).

Integrators (:data:`INTEGRATORS`), with their expected order:

* ``StableNODE.integrate`` for every ``SolverConfig.method`` (``model.SOLVERS``), each
  without and with ``adjoint``: torchdiffeq's ``dopri5`` (adaptive, 5),
  ``rk4`` (fixed step, 4; torchdiffeq's 3/8 rule) and ``euler`` (1): the model's own loop
  :meth:`~StableNODE._euler` without adjoint, torchdiffeq's Euler with it; and the
  ``torch.compile``'d Euler steps of :meth:`~StableNODE.compile_planning`.
* :func:`~stablenode_policy.solvers.integrate_each` (per-start dopri5, 5; the stepper of
  :func:`~stablenode_policy.theorem1.settle_each` too), and with ``stiff=`` a float64 copy of
  the model (switches stiff starts to ode23s, order 2).
* :func:`~stablenode_policy.integrators.odeint`'s ``"rk4-classic"`` (classical RK4, 4; the
  Euclideanizing Flows baseline's) on the
  plain field ``x -> f_hat(x)``.

Checks: adaptive solvers at tight rtol/atol meet a per-(integrator, dtype) bound on the
maximum error. Fixed-step solvers run at a per-problem step in their asymptotic regime; for a
linear field their error has the closed-form leading term
:math:`-c_p h^p\, t\, M^{p+1} e^{tM} x_0` (:math:`c_1 = 1/2`, :math:`c_4 = 1/120`), which the
measured error must match, and their states must equal the discrete propagator
:math:`R_p(hM)^n x_0` (the degree-``p`` Taylor polynomial of the exponential, the stability
function of every ``p``-stage order-``p`` explicit Runge-Kutta method, ``p <= 4``) to round-off.
Halving the step must divide the error by ~2 (Euler) and ~16 (RK4). On ``stiff`` the per-start
dopri5's steps must stay under its stability bound and the ode23s variant's exceed it (the
switch happened). The compiled Euler planner compiles once per dtype (~10-20 s on a cold
inductor cache, ~1-8 s warm): hence one model per dtype, given each problem's weights in place.

Exclusions (each asserted, not skipped):

* ``stiff`` with fixed steps runs at steps under the explicit stability limits
  (:math:`h < 2/1000` for Euler, :math:`h < 2.785/1000` for RK4);
  :func:`test_fixed_step_methods_blow_up_on_the_stiff_problem_above_their_stability_limit`
  asserts that at :math:`h = 1/256` they diverge. The convergence-order test leaves ``stiff``
  out: at a stable step :math:`h\lambda_{fast} \approx -1` is far from the asymptotic regime
  (the fast mode is not resolved, only damped), so the order is that of the slow mode alone,
  which the ``decay`` problem already measures.
* The grid solvers see ``stiff`` at outputs ``t = k/16``, after the fast transient
  (:math:`e^{-1000/16} \approx 10^{-27}`); the per-start solvers are checked at every
  accepted step, the transient included.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from collections.abc import Callable

import pytest
import torch
from torch import Tensor
from torchdiffeq._impl.odeint import SOLVERS as TORCHDIFFEQ_METHODS

from stablenode_policy import Lyapunov, StableDynamics, StableNODE
from stablenode_policy.integrators import SOLVERS as INTEGRATOR_METHODS
from stablenode_policy.integrators import odeint
from stablenode_policy.model import SOLVERS, SolverConfig
from stablenode_policy.solvers import integrate_each

DTYPES = (torch.float32, torch.float64)


#: eq. (4)'s constants, shared by every problem: the compiled Euler planner compiles once per
#: dtype (~10 s) and again for any new shape or constant, so its one model per dtype takes each
#: problem's nominal weights in place. eps = 0 makes the corrective term linear where it acts;
#: elsewhere u = 0 whatever eps and s are.
ALPHA, EPS_REG, S = 1.0, 0.0, 1e6


class _Quadratic(Lyapunov):
    """V(x) = |x|^2 with its gradient by hand (also inside ``torch.compile``); attractor 0."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.dim = dim
        self.register_buffer("origin", torch.zeros(1, dim))

    @property
    def attractors(self) -> Tensor:
        return self.origin

    def forward(self, x: Tensor) -> Tensor:
        return (x * x).sum(-1)

    def value_and_grad(self, x: Tensor) -> tuple[Tensor, Tensor]:
        return (x * x).sum(-1), 2 * x


def _linear(A: Tensor) -> torch.nn.Linear:
    f = torch.nn.Linear(A.shape[0], A.shape[0], bias=False, dtype=A.dtype)
    with torch.no_grad():
        f.weight.copy_(A)
    return f.requires_grad_(False)


def _exact_diagonal(rates: tuple[float, ...]) -> Callable[[Tensor, Tensor], Tensor]:
    """x(t) = x0 exp(rates t), componentwise."""

    def exact(x0: Tensor, t: Tensor) -> Tensor:
        r = torch.tensor(rates, dtype=torch.float64)
        return x0[:, None, :] * torch.exp(t[:, None] * r)[None]

    return exact


def _exact_spiral(sigma: float, omega: float) -> Callable[[Tensor, Tensor], Tensor]:
    """x(t) = exp(sigma t) R(omega t) x0 for M = [[sigma, -omega], [omega, sigma]]."""

    def exact(x0: Tensor, t: Tensor) -> Tensor:
        c, s = torch.cos(omega * t)[None], torch.sin(omega * t)[None]
        x, y = x0[:, 0:1], x0[:, 1:2]
        rot = torch.stack([c * x - s * y, s * x + c * y], -1)
        return torch.exp(sigma * t)[None, :, None] * rot

    return exact


@dataclasses.dataclass(frozen=True)
class Problem:
    """A linear problem: nominal matrix ``A``, the effective matrix ``M`` of
    :math:`\\hat f = M x` (eq. (4) with :data:`ALPHA`, :data:`EPS_REG`, :data:`S`), the closed-form
    solution, a time grid and fixed steps."""

    name: str
    A: tuple[tuple[float, ...], ...]  # nominal field f(x) = A x
    M: tuple[tuple[float, ...], ...]  # f_hat(x) = M x (u = (M - A) x)
    exact: Callable[[Tensor, Tensor], Tensor]  # (x0 (B, d), t (T,)) -> (B, T, d), float64
    t_end: float
    n_times: int
    steps: dict[int, float]  # fixed step per order (1: Euler, 4: RK4)
    corrective: bool  # whether eq. (4)'s u acts (L > 0 away from the origin)
    seed: int
    batch: int = 4

    @property
    def dim(self) -> int:
        return len(self.A)

    def matrix(self, which: str = "M") -> Tensor:
        return torch.tensor(getattr(self, which), dtype=torch.float64)

    def dynamics(self, dtype: torch.dtype) -> StableDynamics:
        """The field for ``StableNODE``: eq. (4) around the nominal ``A x``, ``V = |x|^2``."""
        dyn = StableDynamics(_linear(self.matrix("A")), _Quadratic(self.dim), ALPHA, EPS_REG, S)
        return dyn.to(dtype)

    def node(self, dtype: torch.dtype, solver: SolverConfig) -> StableNODE:
        """The field for ``StableNODE.integrate`` and ``integrate_each``."""
        return StableNODE(self.dynamics(dtype), solver=solver)

    def field(self, dtype: torch.dtype) -> Callable[[Tensor], Tensor]:
        """The field for the plain ``(B, d) -> (B, d)`` interface (EF's ``rk4``)."""
        dyn = self.dynamics(dtype)
        return lambda x: dyn(None, x)

    def start(self, dtype: torch.dtype) -> Tensor:
        """Seeded initial states ``(batch, d)``, uniform in [-2, 2]."""
        gen = torch.Generator().manual_seed(self.seed)
        x0 = torch.rand(self.batch, self.dim, generator=gen, dtype=torch.float64) * 4 - 2
        return x0.to(dtype)

    def times(self, dtype: torch.dtype) -> Tensor:
        """Output times, a multiple of every fixed step (no interpolation between steps)."""
        return torch.linspace(0, self.t_end, self.n_times, dtype=dtype)


PROBLEMS = (
    Problem(
        name="decay",
        A=((-0.6, 0.0), (0.0, -2.0)),
        M=((-0.6, 0.0), (0.0, -2.0)),
        exact=_exact_diagonal((-0.6, -2.0)),
        t_end=2.0,
        n_times=9,
        steps={1: 1 / 64, 4: 1 / 8},
        corrective=False,
        seed=1,
    ),
    Problem(
        name="spiral",
        A=((-0.6, -3.0), (3.0, -0.6)),
        M=((-0.6, -3.0), (3.0, -0.6)),
        exact=_exact_spiral(-0.6, 3.0),
        t_end=2.0,
        n_times=9,
        steps={1: 1 / 64, 4: 1 / 8},
        corrective=False,
        seed=2,
    ),
    Problem(
        name="stiff",
        A=((-1.0, 0.0), (0.0, -1000.0)),
        M=((-1.0, 0.0), (0.0, -1000.0)),
        exact=_exact_diagonal((-1.0, -1000.0)),
        t_end=0.25,
        n_times=5,
        steps={1: 1 / 1024, 4: 1 / 512},  # under 2/1000 and 2.785/1000: stable
        corrective=False,
        seed=3,
    ),
    Problem(
        name="lyapunov_spiral",
        A=((0.5, -2.0), (2.0, 0.5)),
        M=((-0.5, -2.0), (2.0, -0.5)),  # A - (a + alpha/2) I
        exact=_exact_spiral(-0.5, 2.0),
        t_end=2.0,
        n_times=9,
        steps={1: 1 / 64, 4: 1 / 8},
        corrective=True,
        seed=4,
    ),
)

#: Tolerances of the adaptive solvers, per dtype: (rtol, atol).
TIGHT = {torch.float64: (1e-10, 1e-12), torch.float32: (1e-6, 1e-8)}
#: ode23s is of order 2: at rtol 1e-7 its accuracy-limited steps on ``stiff`` (~4e-3) are no
#: longer than dopri5's stability-held ones, so the switch would not show; at 1e-6 they reach
#: ~0.026. Its global error is then ~10 rtol (1.3e-5 on ``stiff``).
TIGHT_ODE23S = {torch.float64: (1e-6, 1e-9), torch.float32: (1e-6, 1e-8)}

Paths = list[tuple[Tensor, Tensor]]  # per start: times (n,) and states (n, d), float64
_COMPILED: dict[torch.dtype, StableNODE] = {}


def _grid_paths(x: Tensor, t: Tensor) -> Paths:
    return [(t.double(), xi.double()) for xi in x]


def _node(method: str, adjoint: bool = False) -> Callable[..., Paths]:
    def solve(problem: Problem, dtype: torch.dtype, h: float | None) -> Paths:
        if h is None:
            rtol, atol = TIGHT[dtype]
            cfg = SolverConfig(method=method, rtol=rtol, atol=atol, adjoint=adjoint)
        else:
            cfg = SolverConfig(method=method, step_size=h, adjoint=adjoint)
        model, t = problem.node(dtype, cfg), problem.times(dtype)
        with torch.no_grad():
            return _grid_paths(model.integrate(problem.start(dtype), t), t)

    return solve


def _euler_compiled(problem: Problem, dtype: torch.dtype, h: float | None) -> Paths:
    # One compiled model per dtype, kept (a new one compiles again, ~10 s on a cold cache), its
    # nominal weights set to the problem's in place, as an optimizer step would: the planner
    # follows new weights (tests/test_model.py) without recompiling.
    if dtype not in _COMPILED:
        model = problem.node(dtype, SolverConfig(method="euler", step_size=h))
        _COMPILED[dtype] = model.compile_planning()
    model, t = _COMPILED[dtype], problem.times(dtype)
    assert model.dim == problem.dim
    with torch.no_grad():
        model.dynamics.nominal.weight.copy_(problem.matrix("A"))
    model.solver = SolverConfig(method="euler", step_size=h)
    # Fail rather than fall back to eager if dynamo ever gives up recompiling.
    with torch._dynamo.config.patch(recompile_limit=64, fail_on_recompile_limit_hit=True):
        with torch.no_grad():
            assert model._compiled_steps is not None
            return _grid_paths(model.integrate(problem.start(dtype), t), t)


def _each(stiff: bool) -> Callable[..., Paths]:
    def solve(problem: Problem, dtype: torch.dtype, h: float | None) -> Paths:
        rtol, atol = (TIGHT_ODE23S if stiff else TIGHT)[dtype]
        model = problem.node(dtype, SolverConfig())
        stiff_model = copy.deepcopy(model).double() if stiff else None
        x0 = problem.start(dtype)
        paths = integrate_each(model, x0, problem.t_end, rtol, atol, stiff=stiff_model)
        for t, _ in paths:  # every start reached t_end (none broke down)
            assert abs(float(t[-1]) - problem.t_end) < 1e-9
        return paths

    return solve


def _ef_rk4(problem: Problem, dtype: torch.dtype, h: float | None) -> Paths:
    t = problem.times(dtype)
    substeps = round(problem.t_end / (problem.n_times - 1) / h)
    field = problem.field(dtype)
    with torch.no_grad():
        x = odeint(lambda _, x: field(x), problem.start(dtype), t, "rk4-classic", substeps=substeps)
        return _grid_paths(x, t)


@dataclasses.dataclass(frozen=True)
class Integrator:
    """One way the package solves an ODE. ``tol[dtype]`` bounds an adaptive solver's maximum
    error; for a fixed-step one it is the round-off allowance on top of its order's error."""

    name: str
    order: int
    solve: Callable[[Problem, torch.dtype, float | None], Paths]
    tol: dict[torch.dtype, float]
    fixed_step: bool = False
    method: str | None = None  # SolverConfig.method, for the StableNODE.integrate paths
    adjoint: bool = False
    compiled: bool = False


_FIXED_TOL = {torch.float64: 1e-12, torch.float32: 1e-5}

INTEGRATORS = (
    Integrator(
        "node-dopri5",
        5,
        _node("dopri5"),
        {torch.float64: 1e-9, torch.float32: 1e-5},
        method="dopri5",
    ),
    Integrator(
        "node-dopri5-adjoint",
        5,
        _node("dopri5", adjoint=True),
        {torch.float64: 1e-9, torch.float32: 1e-5},
        method="dopri5",
        adjoint=True,
    ),
    Integrator("node-rk4", 4, _node("rk4"), _FIXED_TOL, fixed_step=True, method="rk4"),
    Integrator(
        "node-rk4-adjoint",
        4,
        _node("rk4", adjoint=True),
        _FIXED_TOL,
        fixed_step=True,
        method="rk4",
        adjoint=True,
    ),
    Integrator("node-euler", 1, _node("euler"), _FIXED_TOL, fixed_step=True, method="euler"),
    Integrator(
        "node-euler-adjoint",
        1,
        _node("euler", adjoint=True),
        _FIXED_TOL,
        fixed_step=True,
        method="euler",
        adjoint=True,
    ),
    Integrator(
        "node-euler-compiled",
        1,
        _euler_compiled,
        _FIXED_TOL,
        fixed_step=True,
        method="euler",
        compiled=True,
    ),
    Integrator("each-dopri5", 5, _each(False), {torch.float64: 1e-9, torch.float32: 1e-5}),
    Integrator("each-ode23s", 2, _each(True), {torch.float64: 1e-4, torch.float32: 1e-4}),
    Integrator("ef-rk4", 4, _ef_rk4, _FIXED_TOL, fixed_step=True),
)
FIXED = tuple(i for i in INTEGRATORS if i.fixed_step)
_C = {1: 1 / 2, 4: 1 / 120}  # e^z - R_p(z) = c_p z^(p+1) + ...


def _errors(problem: Problem, dtype: torch.dtype, paths: Paths) -> Tensor:
    """Signed errors against the closed form, one row per start, concatenated ``(n, d)``."""
    x0 = problem.start(dtype).double()
    out = []
    for i, (t, x) in enumerate(paths):
        assert torch.isfinite(x).all()
        out.append(x - problem.exact(x0[i : i + 1], t)[0])
    return torch.cat(out)


def _leading_error(problem: Problem, dtype: torch.dtype, order: int, h: float) -> Tensor:
    """Leading term of a fixed-step method's global error at the output times, ``(B, T, d)``:
    :math:`-c_p h^p t M^{p+1} e^{tM} x_0`."""
    t = problem.times(dtype).double()
    exact = problem.exact(problem.start(dtype).double(), t)
    Mp = torch.linalg.matrix_power(problem.matrix(), order + 1)
    return -_C[order] * h**order * t[None, :, None] * (exact @ Mp.T)


def _propagated(problem: Problem, dtype: torch.dtype, order: int, h: float) -> Tensor:
    """The fixed-step solution of the linear field in float64: :math:`R_p(hM)^n x_0` at the
    output times, ``(B, T, d)``."""
    hM = h * problem.matrix()
    R = sum(torch.linalg.matrix_power(hM, k) / math.factorial(k) for k in range(order + 1))
    t = problem.times(dtype).double()
    n = torch.round(t / h).long()
    assert torch.equal(n.double() * h, t)  # outputs on the grid
    x, out, k = problem.start(dtype).double(), [], 0
    for n_j in n.tolist():
        while k < n_j:
            x, k = x @ R.T, k + 1
        out.append(x)
    return torch.stack(out, 1)


def _max(x: Tensor) -> float:
    return float(x.abs().max())


CASES = [
    pytest.param(p, i, dtype, id=f"{p.name}-{i.name}-{str(dtype)[6:]}")
    for p in PROBLEMS
    for i in INTEGRATORS
    for dtype in DTYPES
]


@pytest.mark.parametrize(("problem", "integrator", "dtype"), CASES)
def test_integrator_matches_the_closed_form(problem, integrator, dtype):
    h = problem.steps[integrator.order] if integrator.fixed_step else None
    paths = integrator.solve(problem, dtype, h)
    assert len(paths) == problem.batch
    err = _max(_errors(problem, dtype, paths))
    tol = integrator.tol[dtype]
    if problem.name == "stiff" and integrator.name.startswith("each-"):
        # dopri5's steps are held by stability (h |lambda| <~ 3.3); after the switch, ode23s's
        # are not: the stiff solver was really used.
        h_max = max(float(torch.diff(t).max()) for t, _ in paths)
        assert h_max > 1e-2 if integrator.order == 2 else h_max < 5e-3, h_max
    if not integrator.fixed_step:
        assert err <= tol, (problem.name, integrator.name, dtype, err)
        return
    # Fixed step: the error is its order's leading term, and the states are R_p(hM)^n x0.
    x = torch.stack([x for _, x in paths])
    lead = _leading_error(problem, dtype, integrator.order, h)
    assert err <= 1.5 * _max(lead) + tol, (err, _max(lead))
    if _max(lead) > 100 * tol:  # the error is the method's, not round-off or a better method's
        assert err >= 0.5 * _max(lead), (err, _max(lead))
    x_exact = problem.exact(problem.start(dtype).double(), problem.times(dtype).double())
    assert _max(x - x_exact - lead) <= 0.5 * _max(lead) + tol
    assert _max(x - _propagated(problem, dtype, integrator.order, h)) <= tol


ORDER_CASES = [
    pytest.param(p, i, dtype, id=f"{p.name}-{i.name}-{str(dtype)[6:]}")
    for p in PROBLEMS
    if p.name != "stiff"  # h * 1000 ~ 1 at a stable step: not the asymptotic regime
    for i in FIXED
    for dtype in DTYPES
]


@pytest.mark.parametrize(("problem", "integrator", "dtype"), ORDER_CASES)
def test_halving_the_step_divides_the_error_by_two_to_the_order(problem, integrator, dtype):
    h = problem.steps[integrator.order]
    e1, e2 = (
        _max(_errors(problem, dtype, integrator.solve(problem, dtype, s))) for s in (h, h / 2)
    )
    expected = 2.0**integrator.order  # 2 for Euler, 16 for RK4
    assert 0.85 * expected <= e1 / e2 <= 1.25 * expected, (e1, e2, e1 / e2)


@pytest.mark.parametrize("dtype", DTYPES, ids=lambda d: str(d)[6:])
@pytest.mark.parametrize("integrator", FIXED, ids=lambda i: i.name)
def test_fixed_step_methods_blow_up_on_the_stiff_problem_above_their_stability_limit(
    integrator, dtype
):
    # h = 1/256: h * lambda = -3.9, outside Euler's |1 + z| <= 1 (|R| = 2.9) and RK4's
    # stability region (|R| = 4.5): the fast mode grows by |R| per step, 64 steps (> 1e29).
    (problem,) = (p for p in PROBLEMS if p.name == "stiff")
    h = 1 / 256
    z = -1000.0 * h
    growth = abs(sum(z**k / math.factorial(k) for k in range(integrator.order + 1)))
    assert growth**64 > 1e29
    paths = integrator.solve(problem, dtype, h)
    x_end = torch.stack([x[-1] for _, x in paths])
    assert not torch.isfinite(x_end).all() or _max(x_end) > 1e25
    # Where it stayed finite, it is the discrete propagator's blow-up (float64).
    if dtype == torch.float64:
        ref = _propagated(problem, dtype, integrator.order, h)[:, -1]
        torch.testing.assert_close(x_end, ref, rtol=1e-9, atol=0)


@pytest.mark.parametrize("problem", PROBLEMS, ids=lambda p: p.name)
def test_the_table_is_what_it_claims(problem):
    # f_hat(x) = M x with the corrective term on or off as stated; the closed form is e^{tM} x0.
    x = problem.start(torch.float64) * 3
    terms = problem.dynamics(torch.float64).terms(x)
    torch.testing.assert_close(terms.f_hat, x @ problem.matrix().T, rtol=1e-13, atol=1e-13)
    if problem.corrective:
        assert (terms.L > 0).all() and (terms.u.norm(dim=-1) > 0.1).all()
    else:
        assert (terms.L < 0).all() and (terms.u == 0).all()
    t = problem.times(torch.float64)
    x0 = problem.start(torch.float64)
    exact = problem.exact(x0, t)
    via_expm = torch.stack([x0 @ torch.linalg.matrix_exp(tk * problem.matrix()).T for tk in t], 1)
    torch.testing.assert_close(exact, via_expm, rtol=1e-12, atol=1e-14)
    if problem.corrective:  # the Lyapunov decay V(t) = V0 exp(-alpha t)
        V = (exact * exact).sum(-1)
        torch.testing.assert_close(V, V[:, :1] * torch.exp(-ALPHA * t), rtol=1e-12, atol=0)
    for h in problem.steps.values():  # outputs on every fixed-step grid
        assert torch.equal(torch.round(t / h) * h, t)


def test_the_table_covers_every_solver_the_model_accepts():
    # Every SolverConfig method, without and with adjoint, plus the compiled Euler planner, the
    # per-start solvers and EF's RK4: a new solver not added to the table fails here.
    node = {(i.method, i.adjoint, i.compiled) for i in INTEGRATORS if i.method is not None}
    assert {m for m, _, _ in node} == set(SOLVERS)
    both = {(m, a) for m in SOLVERS for a in (False, True)}
    assert {(m, adj) for m, adj, c in node if not c} == both
    assert ("euler", False, True) in node
    assert {i.name for i in INTEGRATORS} >= {"each-dopri5", "each-ode23s", "ef-rk4"}
    # The registry holds the model's methods and the classical RK4 of ef-rk4, nothing else.
    assert set(INTEGRATOR_METHODS) == set(SOLVERS) | {"rk4-classic"}
    # SOLVERS is exactly what SolverConfig's validation accepts among torchdiffeq's methods.
    for method in TORCHDIFFEQ_METHODS:
        if method in SOLVERS:
            SolverConfig(method=method)
        else:
            with pytest.raises(ValueError, match="method must be one of"):
                SolverConfig(method=method)
    assert len({i.name for i in INTEGRATORS}) == len(INTEGRATORS)
    assert all(set(i.tol) == set(DTYPES) for i in INTEGRATORS)
    assert all(set(p.steps) == {i.order for i in FIXED} for p in PROBLEMS)


def test_odeint_refuses_what_it_cannot_do():
    x0, t = torch.zeros(2, 2), torch.linspace(0, 1, 5)
    with pytest.raises(ValueError, match="method must be one of"):
        odeint(lambda _, x: -x, x0, t, "midpoint")
    with pytest.raises(ValueError, match="has no adjoint"):
        odeint(lambda _, x: -x, x0, t, "rk4-classic", adjoint_params=())
    with pytest.raises(ValueError, match="strictly increasing"):
        odeint(lambda _, x: -x, x0, t.flip(0), "euler")
    with pytest.raises(ValueError, match="substeps"):
        odeint(lambda _, x: -x, x0, t, "rk4-classic", substeps=0)
