"""Conformance suites, in the manner of zuko's: one battery of checks run over every implementation.

Lyapunov suite: every concrete :class:`~stablenode_policy.lyapunov.Lyapunov` of the package
(``ConvexLyapunov``, ``ProductLyapunov`` on both of its gradient paths and with and without
normalization, ``SigmoidBlendLyapunov`` in both forms, ``RegionLyapunov`` over a single- and a
multi-attractor base), built small and seeded, in dims 2 and 3. Each is checked for positive
definiteness, zeros and critical points at its ``attractors`` (the blend's ``"convex"`` form,
which its docstring says is *not* zero there, is checked for exactly the offset it documents),
``value_and_grad`` against autograd, batch shapes, dtypes, gradients reaching every parameter,
the graph contract of ``value_and_grad``, ``cached()``, the attractor setter (graph, deepcopy)
and a ``state_dict`` round trip. A coverage test fails when a concrete subclass has no factory.

Flow suite: ``AffineCoupling``, ``CouplingFlow`` (MLP and random-Fourier-feature conditioners,
dims 2, 3 and 6, 1 to 4 layers) and ``FlowInverse``, all perturbed away from their identity
initialization, checked for an exact inverse both ways, ``log_abs_det_jacobian`` against
autograd's Jacobian, ``(*, d)`` batch shapes, dtypes, gradients, and a ``state_dict`` round trip.
"""

from __future__ import annotations

import ast
import copy
import importlib
import importlib.util
import inspect
import io
import math
import pathlib
import pkgutil
from collections.abc import Callable
from dataclasses import dataclass

import pytest
import torch
from torch import Tensor, nn

import stablenode_policy
from stablenode_policy import flows as flows_module
from stablenode_policy.baselines.euclideanizing_flows import RandomFourierFeatures, rff_conditioner
from stablenode_policy.constraints import RegionLyapunov
from stablenode_policy.flows import AffineCoupling, CouplingFlow, FlowInverse, mlp_conditioner
from stablenode_policy.lyapunov import (
    ConvexLyapunov,
    Lyapunov,
    ProductLyapunov,
    SigmoidBlendLyapunov,
)

F64 = torch.float64
DIMS = (2, 3)


def _points(n: int, dim: int, seed: int, scale: float = 3.0) -> Tensor:
    g = torch.Generator().manual_seed(seed)
    return scale * torch.randn(n, dim, generator=g, dtype=F64)


def _assert_close(actual: Tensor, expected: Tensor, rtol: float, atol: float) -> None:
    torch.testing.assert_close(actual, expected, rtol=rtol, atol=atol)


# --------------------------------------------------------------------------------------------
# Lyapunov factories
# --------------------------------------------------------------------------------------------


def _ring(k: int, dim: int) -> Tensor:
    """``k`` well separated points on a circle of radius 1.2 (extra coordinates are offsets)."""
    t = torch.arange(k, dtype=torch.float32) * (2 * math.pi / k) + 0.3
    pts = torch.zeros(k, dim)
    pts[:, 0], pts[:, 1] = 1.2 * torch.cos(t), 1.2 * torch.sin(t)
    if dim > 2:
        pts[:, 2:] = 0.25 * torch.arange(1, k + 1, dtype=torch.float32).unsqueeze(-1)
    return pts


def _convex(dim: int, centre: Tensor, seed: int, hidden=(8, 8), q: float = 0.1) -> ConvexLyapunov:
    torch.manual_seed(seed)
    return ConvexLyapunov(dim, centre, hidden=hidden, q=q)


def _product(dim, seed, normalize=True, hiddens=((8, 8), (8, 8), (8, 8))):
    cs = _ring(len(hiddens), dim)
    vs = [
        _convex(dim, c, seed + i, hidden=h)
        for i, (c, h) in enumerate(zip(cs, hiddens, strict=True))
    ]
    return ProductLyapunov(vs, normalize=normalize)


def _blend(dim, seed, form, gamma=5.0):
    c1, c2 = _ring(2, dim)
    v1, v2 = _convex(dim, c1, seed), _convex(dim, c2, seed + 1, hidden=(6, 7))
    return SigmoidBlendLyapunov(v1, v2, gamma=gamma, form=form)


def _region(dim, base):
    o = torch.zeros(dim)
    obstacle = torch.zeros(dim)
    obstacle[:2] = torch.tensor([-1.5, -1.5])
    return RegionLyapunov(base, o, 4.0, obstacles=[(obstacle, 0.5)], level=10.0, width=1.0)


@dataclass(frozen=True)
class LyapCase:
    name: str
    build: Callable[[int, int], Lyapunov]  # (dim, seed) -> the function, in float32
    k: int  # number of attractors
    zero_at_attractors: bool = True  # what the class's docstring promises

    def make(self, dim: int, seed: int = 0, dtype: torch.dtype = F64) -> Lyapunov:
        return self.build(dim, seed).to(dtype)


LYAP_CASES = [
    LyapCase("convex", lambda d, s: _convex(d, _ring(1, d)[0], s), 1),
    LyapCase("convex_deep", lambda d, s: _convex(d, _ring(1, d)[0], s, (6, 5, 4), 0.01), 1),
    LyapCase("convex_one_layer", lambda d, s: _convex(d, torch.zeros(d), s, (8,)), 1),
    LyapCase("product", lambda d, s: _product(d, s), 3),
    LyapCase("product_raw", lambda d, s: _product(d, s, normalize=False), 3),
    LyapCase("product_mixed", lambda d, s: _product(d, s, hiddens=((8, 8), (5,), (4, 6))), 3),
    LyapCase("product_one", lambda d, s: _product(d, s, hiddens=((8, 8),)), 1),
    LyapCase(
        "product_of_regions",
        lambda d, s: ProductLyapunov(
            [_region(d, _convex(d, c, s + i)) for i, c in enumerate(_ring(2, d))]
        ),
        2,
    ),
    LyapCase("blend_harmonic", lambda d, s: _blend(d, s, "harmonic"), 2),
    LyapCase("blend_harmonic_default_gamma", lambda d, s: _blend(d, s, "harmonic", 70.0), 2),
    # The paper's literal formula: positive at both attractors (its docstring says so).
    LyapCase("blend_convex", lambda d, s: _blend(d, s, "convex"), 2, zero_at_attractors=False),
    LyapCase("region", lambda d, s: _region(d, _convex(d, _ring(1, d)[0], s)), 1),
    LyapCase("region_of_product", lambda d, s: _region(d, _product(d, s, hiddens=((8,), (8,)))), 2),
]
LYAP_PARAMS = [
    pytest.param(case, dim, id=f"{case.name}-d{dim}") for case in LYAP_CASES for dim in DIMS
]
ZERO_PARAMS = [p for p in LYAP_PARAMS if p.values[0].zero_at_attractors]


def _library_modules() -> list[str]:
    names = []
    for info in pkgutil.walk_packages(stablenode_policy.__path__, "stablenode_policy."):
        importlib.import_module(info.name)
        names.append(info.name)
    return names


def _all_subclasses(cls: type) -> set[type]:
    out = set()
    for sub in cls.__subclasses__():
        out |= {sub} | _all_subclasses(sub)
    return out


def _is_concrete(cls: type) -> bool:
    return (
        not inspect.isabstract(cls)
        and cls.forward is not Lyapunov.forward
        and cls.forward is not nn.Module.forward
        and cls.attractors is not Lyapunov.attractors
    )


def test_lyapunov_suite_covers_every_concrete_class():
    modules = _library_modules()
    assert "stablenode_policy.lyapunov" in modules and "stablenode_policy.constraints" in modules
    concrete = {
        cls
        for cls in _all_subclasses(Lyapunov)
        if cls.__module__.startswith("stablenode_policy") and _is_concrete(cls)
    }
    covered = {type(case.make(2)) for case in LYAP_CASES}
    assert concrete, "no concrete Lyapunov subclass found: the enumeration is broken"
    missing = sorted(c.__qualname__ for c in concrete - covered)
    assert not missing, f"concrete Lyapunov classes without a conformance factory: {missing}"
    assert {ConvexLyapunov, ProductLyapunov, SigmoidBlendLyapunov, RegionLyapunov} <= covered


def test_no_lyapunov_subclass_hides_in_the_application_packages():
    """envs/, datasets/ and eval/ are installed as subpackages but import simulators, so they are
    scanned by source: no class there may derive from a Lyapunov class."""
    names = {"Lyapunov"} | {cls.__name__ for cls in _all_subclasses(Lyapunov)}
    scanned, offenders = 0, []
    for sub in ("envs", "datasets", "eval"):
        spec = importlib.util.find_spec(f"stablenode_policy.{sub}")
        assert spec is not None and spec.submodule_search_locations
        for root in spec.submodule_search_locations:
            for path in sorted(pathlib.Path(root).rglob("*.py")):
                scanned += 1
                for node in ast.walk(ast.parse(path.read_text())):
                    if not isinstance(node, ast.ClassDef):
                        continue
                    bases = {getattr(b, "id", getattr(b, "attr", None)) for b in node.bases}
                    if bases & names:
                        offenders.append(f"{path.name}:{node.name}")
    assert scanned > 0
    assert not offenders, f"Lyapunov subclasses outside the suite: {offenders}"


def test_lyapunov_suite_covers_every_variant():
    built = [case.make(2) for case in LYAP_CASES]
    forms = {m.form for m in built if isinstance(m, SigmoidBlendLyapunov)}
    assert forms == {"harmonic", "convex"}
    products = [m for m in built if isinstance(m, ProductLyapunov)]
    assert {p.normalize for p in products} == {True, False}
    x = torch.zeros(1, 2, dtype=F64)
    # both gradient paths of ProductLyapunov.value_and_grad: stacked ICNNs and per factor
    assert {p._stacked(x) is None for p in products} == {True, False}
    assert {len(p.vs) for p in products} >= {1, 2, 3}
    regions = [m for m in built if isinstance(m, RegionLyapunov)]
    assert {r.attractors.shape[0] for r in regions} == {1, 2}


# --------------------------------------------------------------------------------------------
# Lyapunov suite
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("case, dim", LYAP_PARAMS)
def test_positive_definite(case, dim):
    lyap = case.make(dim)
    X = lyap.attractors
    assert X.shape == (case.k, dim)
    x = _points(2000, dim, seed=1)
    V = lyap(x)
    assert torch.isfinite(V).all()
    assert (V >= 0).all(), V.min()
    far = torch.cdist(x, X).min(1).values > 1e-3
    assert far.sum() > 1900
    assert (V[far] > 0).all(), V[far].min()
    # just off each attractor too: V rises from its minimum
    g = torch.Generator().manual_seed(2)
    for x_star in X:
        near = x_star + 1e-3 * torch.randn(50, dim, generator=g, dtype=F64)
        assert (lyap(near) > 0).all()


@pytest.mark.parametrize("case, dim", LYAP_PARAMS)
def test_zero_at_each_attractor(case, dim):
    lyap = case.make(dim)
    X = lyap.attractors
    V = lyap(X)
    assert V.shape == (case.k,)
    for i in range(case.k):  # alone as well as in a batch
        assert lyap(X[i : i + 1]).shape == (1,)
    if case.zero_at_attractors:
        assert V.abs().max() <= 1e-12, V
        for i in range(case.k):
            assert lyap(X[i : i + 1]).abs().item() <= 1e-12
    else:
        # SigmoidBlendLyapunov(form="convex"): V(x1*) = (1 - s(x1*)) V2(x1*) > 0 and
        # V(x2*) = s(x2*) V1(x2*) > 0, as its docstring says.
        s = lyap.weight(X)
        expected = torch.stack([(1 - s[0]) * lyap.v2(X[:1])[0], s[1] * lyap.v1(X[1:])[0]])
        assert (V > 1e-6).all(), V
        _assert_close(V, expected, rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("case, dim", LYAP_PARAMS)
def test_attractors_are_critical_points(case, dim):
    lyap = case.make(dim)
    X = lyap.attractors.detach().clone().requires_grad_(True)
    (grad,) = torch.autograd.grad(lyap(X).sum(), X)
    _, vg_grad = lyap.value_and_grad(X.detach())
    if case.zero_at_attractors:  # a zero of V >= 0 that is C^1 is a critical point
        assert grad.abs().max() < 1e-9, grad
        assert vg_grad.abs().max() < 1e-9, vg_grad
    else:  # the convex blend's minima sit off the attractors
        assert (torch.linalg.vector_norm(grad, dim=-1) > 1e-6).all(), grad


@pytest.mark.parametrize("case, dim", LYAP_PARAMS)
def test_value_and_grad_matches_autograd(case, dim):
    lyap = case.make(dim)
    X = lyap.attractors.detach()
    g = torch.Generator().manual_seed(3)
    x = torch.cat([_points(48, dim, seed=4), X, X + 1e-2 * torch.randn(X.shape, generator=g)])
    x_ = x.clone().requires_grad_(True)
    V_ref = lyap(x_)
    (grad_ref,) = torch.autograd.grad(V_ref.sum(), x_)
    V, grad = lyap.value_and_grad(x)
    assert V.shape == (x.shape[0],) and grad.shape == x.shape
    _assert_close(V, V_ref.detach(), rtol=1e-12, atol=1e-14)
    _assert_close(grad, grad_ref, rtol=1e-9, atol=1e-12)
    with torch.no_grad():  # the planning path, without autograd
        V_ng, grad_ng = lyap.value_and_grad(x)
    _assert_close(V_ng, V_ref.detach(), rtol=1e-12, atol=1e-14)
    _assert_close(grad_ng, grad_ref, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("batch", [1, 7])
@pytest.mark.parametrize("case, dim", LYAP_PARAMS)
def test_batch_shapes(case, dim, batch):
    lyap = case.make(dim)
    x = _points(batch, dim, seed=5)
    V = lyap(x)
    V_vg, grad = lyap.value_and_grad(x)
    assert V.shape == (batch,) and V_vg.shape == (batch,) and grad.shape == (batch, dim)
    rows = torch.cat([lyap(x[i : i + 1]) for i in range(batch)])
    _assert_close(V, rows, rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("case, dim", LYAP_PARAMS)
def test_rejects_inputs_not_shaped_batch_by_dim(case, dim):
    lyap = case.make(dim)
    for bad in (torch.zeros(dim, dtype=F64), torch.zeros(4, dim + 1, dtype=F64)):
        with pytest.raises(ValueError):
            lyap(bad)
    with pytest.raises(ValueError):
        lyap(torch.zeros(2, 3, dim, dtype=F64))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("case, dim", LYAP_PARAMS)
def test_dtype_in_is_dtype_out(case, dim, dtype):
    lyap = case.make(dim, dtype=dtype)
    assert all(p.dtype == dtype for p in lyap.parameters())
    x = _points(9, dim, seed=6).to(dtype)
    V = lyap(x)
    V_vg, grad = lyap.value_and_grad(x)
    assert V.dtype == V_vg.dtype == grad.dtype == dtype
    assert lyap.attractors.dtype == dtype
    assert torch.isfinite(V).all() and torch.isfinite(grad).all() and (V >= 0).all()
    # it agrees with the same weights in float64, to the precision of the dtype
    ref = copy.deepcopy(lyap).double()(x.double())
    _assert_close(V.double(), ref, rtol=1e-4 if dtype == torch.float32 else 1e-12, atol=1e-6)


@pytest.mark.parametrize("case, dim", LYAP_PARAMS)
def test_gradient_reaches_every_parameter(case, dim):
    lyap = case.make(dim)
    params = dict(lyap.named_parameters())
    assert params and all(p.requires_grad for p in params.values())
    lyap(_points(32, dim, seed=7)).log1p().sum().backward()
    missing = [n for n, p in params.items() if p.grad is None]
    assert not missing, f"no gradient reaches {missing}"
    dead = [n for n, p in params.items() if not bool(p.grad.abs().sum() > 0)]
    assert not dead, f"zero gradient for {dead}"
    assert all(torch.isfinite(p.grad).all() for p in params.values())


@pytest.mark.parametrize("case, dim", LYAP_PARAMS)
def test_value_and_grad_graph_contract(case, dim):
    """The base class returns no graph; ConvexLyapunov documents one that trains x and the
    weights by first-order autograd, equal to the double backward through forward."""
    lyap = case.make(dim)
    x = _points(16, dim, seed=8)
    params = list(lyap.parameters())
    x1 = x.clone().requires_grad_(True)
    V, grad = lyap.value_and_grad(x1)
    if not isinstance(lyap, ConvexLyapunov):
        assert not V.requires_grad and not grad.requires_grad
        return
    assert V.requires_grad and grad.requires_grad
    loss = (V + (grad**2).sum(-1)).sum()
    got = torch.autograd.grad(loss, [x1, *params])
    x2 = x.clone().requires_grad_(True)
    V2 = lyap(x2)
    (grad2,) = torch.autograd.grad(V2.sum(), x2, create_graph=True)
    want = torch.autograd.grad((V2 + (grad2**2).sum(-1)).sum(), [x2, *params])
    for a, b in zip(got, want, strict=True):
        _assert_close(a, b, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("case, dim", LYAP_PARAMS)
def test_cached_gives_the_uncached_values_and_gradients(case, dim):
    lyap = case.make(dim)
    parts = [m for m in lyap.modules() if isinstance(m, Lyapunov)]
    params = list(lyap.parameters())
    x = _points(20, dim, seed=9)
    V_plain = lyap(x)
    vg_plain = lyap.value_and_grad(x)
    grads_plain = torch.autograd.grad(lyap(x).sum(), params)
    with lyap.cached() as memo:
        assert len(memo) == len(parts)
        assert all(m._cache is not None for m in parts)
        first, second = lyap(x), lyap(x)  # the second reuses the memo
        assert any(memo), "nothing was memoized"
        vg_cached = lyap.value_and_grad(x)
        grads_cached = torch.autograd.grad(lyap(x).sum(), params)
    assert all(m._cache is None for m in parts)
    with lyap.cached():
        with torch.no_grad():  # terms memoized without a graph must not serve a backward
            lyap(x)
            lyap.value_and_grad(x)
        grads_after_no_grad = torch.autograd.grad(lyap(x).sum(), params)
    for V in (first, second):
        _assert_close(V, V_plain, rtol=1e-12, atol=1e-14)
    for a, b in zip(vg_cached, vg_plain, strict=True):
        _assert_close(a, b, rtol=1e-12, atol=1e-14)
    for grads in (grads_cached, grads_after_no_grad):
        for a, b in zip(grads, grads_plain, strict=True):
            _assert_close(a, b, rtol=1e-10, atol=1e-14)
    with lyap.cached(memo) as resumed:  # resuming the memo
        assert resumed is memo
        _assert_close(lyap(x), V_plain, rtol=1e-12, atol=1e-14)
    with pytest.raises(ValueError, match="memo"):
        with lyap.cached([*memo, {}]):
            pass


@pytest.mark.parametrize("case, dim", LYAP_PARAMS)
def test_attractor_setter(case, dim):
    lyap = case.make(dim)
    x = _points(24, dim, seed=10)
    before = lyap(x)
    new = lyap.attractors.detach() + 0.05
    lyap.attractors = new
    assert torch.equal(lyap.attractors, new)
    assert not torch.allclose(lyap(x), before)
    if case.zero_at_attractors:
        assert lyap(new).abs().max() <= 1e-12
    with pytest.raises(ValueError):
        lyap.attractors = torch.zeros(case.k + 1, dim, dtype=F64)
    with pytest.raises(ValueError):
        lyap.attractors = torch.zeros(case.k, dim + 1, dtype=F64)
    # an attractor tensor that carries a graph trains what produced it ...
    leaf = (new + 0.01).requires_grad_(True)
    lyap.attractors = 1.0 * leaf
    V = lyap(x)
    V.sum().backward()
    assert leaf.grad is not None and bool(leaf.grad.abs().sum() > 0)
    # ... and does not stop deepcopy (transient state is dropped, the buffers keep the values)
    clone = copy.deepcopy(lyap)
    _assert_close(clone(x), V.detach(), rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("case, dim", LYAP_PARAMS)
def test_lyapunov_state_dict_round_trip(case, dim):
    lyap = case.make(dim, seed=0)
    x = _points(16, dim, seed=11)
    buf = io.BytesIO()
    torch.save(lyap.state_dict(), buf)
    buf.seek(0)
    state = torch.load(buf, weights_only=True)
    fresh = case.make(dim, seed=123)
    assert not torch.allclose(fresh(x), lyap(x))  # a different initialization
    fresh.load_state_dict(state)
    assert torch.equal(fresh(x), lyap(x))
    assert torch.equal(fresh.attractors, lyap.attractors)
    for a, b in zip(fresh.value_and_grad(x), lyap.value_and_grad(x), strict=True):
        assert torch.equal(a, b)


# --------------------------------------------------------------------------------------------
# Flow suite
# --------------------------------------------------------------------------------------------

CONDITIONERS: dict[str, Callable[[], Callable[[int, int], nn.Module]]] = {
    "mlp": lambda: mlp_conditioner((16, 16)),
    "rff": lambda: rff_conditioner(n_features=16, lengthscale=0.8),
}
FLOW_DIMS = (2, 3, 6)


@dataclass(frozen=True)
class FlowCase:
    name: str
    dim: int
    conditioner: str
    build: Callable[[], nn.Module]  # seeded by make()

    def make(self, seed: int = 0, dtype: torch.dtype = F64, perturb: bool = True) -> nn.Module:
        torch.manual_seed(seed)
        flow = self.build().to(dtype)
        if perturb:  # the last layers start at zero: move away from the identity
            g = torch.Generator().manual_seed(1000 + seed)
            with torch.no_grad():
                for p in flow.parameters():
                    p.add_(0.15 * torch.randn(p.shape, generator=g, dtype=F64).to(p.dtype))
        return flow


def _fwd(flow: nn.Module, x: Tensor) -> Tensor:
    return flow(x)


def _inv(flow: nn.Module, z: Tensor) -> Tensor:
    return flow.flow(z) if isinstance(flow, FlowInverse) else flow.inverse(z)


def _logdet(flow: nn.Module, x: Tensor) -> Tensor:
    r""":math:`\log|\det \partial f/\partial x|` of the module's forward map; for
    :class:`FlowInverse` (no method of its own) it is :math:`-\log|\det J_\psi(\psi^{-1}(y))|`."""
    if isinstance(flow, FlowInverse):
        return -flow.flow.log_abs_det_jacobian(flow(x))
    return flow.log_abs_det_jacobian(x)


def _flow_cases() -> list[FlowCase]:
    cases = []
    for cond in CONDITIONERS:
        for d in FLOW_DIMS:
            for n in (1, 2, 4):
                cases.append(
                    FlowCase(
                        f"coupling_flow-{cond}-d{d}-L{n}",
                        d,
                        cond,
                        lambda d=d, n=n, c=cond: CouplingFlow(d, n, conditioner=CONDITIONERS[c]()),
                    )
                )
            cases.append(
                FlowCase(
                    f"flow_inverse-{cond}-d{d}-L3",
                    d,
                    cond,
                    lambda d=d, c=cond: FlowInverse(
                        CouplingFlow(d, 3, conditioner=CONDITIONERS[c]())
                    ),
                )
            )
        for d in (2, 3):
            for swap in (False, True):
                cases.append(
                    FlowCase(
                        f"affine_coupling-{cond}-d{d}-swap{int(swap)}",
                        d,
                        cond,
                        lambda d=d, s=swap, c=cond: AffineCoupling(d, s, CONDITIONERS[c]()),
                    )
                )
    # the default conditioner, as CouplingFlow builds it from ``hidden``
    cases.append(
        FlowCase("coupling_flow-default-d3-L3", 3, "mlp", lambda: CouplingFlow(3, 3, (8,)))
    )
    return cases


FLOW_CASES = _flow_cases()
FLOW_PARAMS = [pytest.param(case, id=case.name) for case in FLOW_CASES]


def test_flow_suite_covers_every_flow_and_conditioner():
    built = [case.make() for case in FLOW_CASES]
    types = {type(f) for f in built}
    exported = {
        obj
        for name in flows_module.__all__
        if isinstance(obj := getattr(flows_module, name), type) and issubclass(obj, nn.Module)
    }
    assert exported, "flows exports no module class: the enumeration is broken"
    assert exported <= types, f"flows without conformance cases: {exported - types}"
    assert {c.conditioner for c in FLOW_CASES} == set(CONDITIONERS)
    assert {c.dim for c in FLOW_CASES} == set(FLOW_DIMS)
    assert any(isinstance(m, RandomFourierFeatures) for f in built for m in f.modules())
    layer_counts = {len(f.layers) for f in built if isinstance(f, CouplingFlow)}
    assert {1, 2, 4} <= layer_counts


@pytest.mark.parametrize("case", FLOW_PARAMS)
def test_exact_inverse_both_ways(case):
    flow = case.make()
    x = _points(64, case.dim, seed=20, scale=2.0)
    z = _fwd(flow, x)
    assert (z - x).abs().max() > 1e-2, "the perturbed flow is still the identity"
    _assert_close(_inv(flow, z), x, rtol=0, atol=1e-10)
    z2 = _points(64, case.dim, seed=21, scale=2.0)
    _assert_close(_fwd(flow, _inv(flow, z2)), z2, rtol=0, atol=1e-10)


@pytest.mark.parametrize("case", FLOW_PARAMS)
def test_log_abs_det_jacobian_matches_autograd(case):
    flow = case.make()
    x = _points(5, case.dim, seed=22, scale=2.0)
    got = _logdet(flow, x)
    assert got.shape == (5,)
    assert got.abs().max() > 1e-3, "the perturbed flow is still volume preserving"
    for i in range(x.shape[0]):
        J = torch.autograd.functional.jacobian(lambda v: _fwd(flow, v), x[i])
        assert J.shape == (case.dim, case.dim)
        want = torch.linalg.slogdet(J).logabsdet
        _assert_close(got[i], want, rtol=1e-10, atol=1e-10)
    # torch.func agrees, through the batch dimension
    J_all = torch.func.vmap(torch.func.jacrev(lambda v: _fwd(flow, v)))(x)
    _assert_close(got, torch.linalg.slogdet(J_all).logabsdet, rtol=1e-10, atol=1e-10)


FLOW_BATCH_SHAPES = [(), (1,), (7,), (2, 5)]  # (*, d): a single point, 1-D and 2-D batches


@pytest.mark.parametrize("case", FLOW_PARAMS)
def test_flow_batch_shapes(case):
    flow = case.make()
    d = case.dim
    for shape in FLOW_BATCH_SHAPES:
        n = math.prod(shape)
        flat = _points(n, d, seed=23, scale=2.0)
        x = flat.reshape(*shape, d)
        z, back, ld = _fwd(flow, x), _inv(flow, x), _logdet(flow, x)
        assert z.shape == x.shape and back.shape == x.shape and ld.shape == shape, shape
        _assert_close(z.reshape(n, d), _fwd(flow, flat), rtol=1e-12, atol=1e-14)
        _assert_close(back.reshape(n, d), _inv(flow, flat), rtol=1e-12, atol=1e-14)
        _assert_close(ld.reshape(n), _logdet(flow, flat), rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("case", [p for p in FLOW_PARAMS if p.values[0].conditioner == "rff"])
def test_rff_flow_rows_are_bitwise_batch_independent(case):
    """RandomFourierFeatures avoids GEMMs so that a row's result does not depend on its batch
    (Euclideanizing Flows needs psi(x*) in a batch to equal psi(x*) alone, bit for bit)."""
    flow = case.make(dtype=torch.float32)
    x = _points(9, case.dim, seed=24, scale=2.0).float()
    z = _fwd(flow, x)
    for i in range(x.shape[0]):
        assert torch.equal(z[i : i + 1], _fwd(flow, x[i : i + 1])), i


@pytest.mark.parametrize("case", [p for p in FLOW_PARAMS if not p.id.startswith("affine")])
def test_flow_rejects_a_wrong_last_dimension(case):
    flow = case.make()
    with pytest.raises(ValueError, match=r"\(\*, \d\)"):
        _fwd(flow, torch.zeros(4, case.dim + 1, dtype=F64))
    with pytest.raises(ValueError, match=r"\(\*, \d\)"):
        _inv(flow, torch.zeros(4, case.dim + 1, dtype=F64))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("case", FLOW_PARAMS)
def test_flow_dtype_in_is_dtype_out(case, dtype):
    flow = case.make(dtype=dtype)
    x = _points(6, case.dim, seed=25, scale=2.0).to(dtype)
    z, back, ld = _fwd(flow, x), _inv(flow, x), _logdet(flow, x)
    assert z.dtype == back.dtype == ld.dtype == dtype
    # it agrees with the same weights in float64, to the precision of the dtype (float32 loses
    # up to ~3e-4 relative through 4 RFF layers in d = 6: a conditioning matter, exp(log_s))
    ref = copy.deepcopy(flow).double()
    tol = 2e-3 if dtype == torch.float32 else 1e-12
    _assert_close(z.double(), _fwd(ref, x.double()), rtol=tol, atol=tol)


@pytest.mark.parametrize("case", FLOW_PARAMS)
def test_flow_gradient_reaches_every_parameter(case):
    flow = case.make()
    params = dict(flow.named_parameters())
    assert params
    x = _points(16, case.dim, seed=26, scale=2.0)
    (_fwd(flow, x).pow(2).sum() + _logdet(flow, x).sum()).backward()
    missing = [n for n, p in params.items() if p.grad is None or not bool(p.grad.abs().sum() > 0)]
    assert not missing, f"no gradient reaches {missing}"


@pytest.mark.parametrize("case", FLOW_PARAMS)
def test_flow_state_dict_round_trip(case):
    flow = case.make(seed=0)
    x = _points(12, case.dim, seed=27, scale=2.0)
    buf = io.BytesIO()
    torch.save(flow.state_dict(), buf)
    buf.seek(0)
    state = torch.load(buf, weights_only=True)
    fresh = case.make(seed=7, perturb=False)  # the same config, another initialization
    assert not torch.allclose(_fwd(fresh, x), _fwd(flow, x))
    fresh.load_state_dict(state)
    assert torch.equal(_fwd(fresh, x), _fwd(flow, x))
    assert torch.equal(_inv(fresh, x), _inv(flow, x))
    assert torch.equal(_logdet(fresh, x), _logdet(flow, x))
