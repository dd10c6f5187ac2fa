import pytest
import torch

from stablenode_policy.lyapunov import (
    ConvexLyapunov,
    ProductLyapunov,
    SigmoidBlendLyapunov,
)
from stablenode_policy.nets import ICNN

pytestmark = pytest.mark.usefixtures("float64")


def _convex(dim, center, seed):
    torch.manual_seed(seed)
    return ConvexLyapunov(dim, torch.as_tensor(center, dtype=torch.float64))


def _candidates():
    torch.manual_seed(0)
    product_centers = torch.randn(5, 3)
    return {
        "convex": _convex(3, [0.5, -1.0, 2.0], 1),
        "blend": SigmoidBlendLyapunov(_convex(2, [0.0, 0.0], 2), _convex(2, [0.0, -0.2], 3)),
        "product": ProductLyapunov([_convex(3, c, 10 + i) for i, c in enumerate(product_centers)]),
        "product_raw": ProductLyapunov(
            [_convex(3, c, 20 + i) for i, c in enumerate(product_centers)], normalize=False
        ),
    }


@pytest.mark.parametrize("name", ["convex", "blend", "product", "product_raw"])
def test_zero_at_attractors_positive_elsewhere(name):
    V = _candidates()[name]
    X = V.attractors
    assert torch.all(V(X).abs() <= 1e-12), V(X)
    torch.manual_seed(5)
    x = 3 * torch.randn(4000, V.dim)
    far = torch.cdist(x, X).min(1).values > 1e-3
    assert torch.all(V(x)[far] > 0)
    # Points close to an attractor are positive too: V rises from its zero.
    near = X[0] + 1e-3 * torch.randn(200, V.dim)
    assert torch.all(V(near) > 0)


@pytest.mark.parametrize("name", ["convex", "blend", "product"])
def test_attractors_are_critical_points(name):
    V = _candidates()[name]
    X = V.attractors.clone().requires_grad_(True)
    (g,) = torch.autograd.grad(V(X).sum(), X)
    assert g.abs().max() < 1e-10


def test_icnn_is_convex_midpoint_inequality():
    torch.manual_seed(0)
    g = ICNN(4, (32, 32, 32))
    a, b = 5 * torch.randn(5000, 4), 5 * torch.randn(5000, 4)
    lam = torch.rand(5000, 1)
    lhs = g(lam * a + (1 - lam) * b)
    rhs = lam[:, 0] * g(a) + (1 - lam[:, 0]) * g(b)
    assert torch.all(lhs <= rhs + 1e-12)
    # and genuinely non-linear: the inequality is strict somewhere
    assert (rhs - lhs).max() > 1e-3


def test_icnn_hidden_weights_nonnegative_for_any_parameters():
    g = ICNN(2, (8, 8))
    with torch.no_grad():
        for p in g.U_raw:
            p.normal_(0, 10)
    a, b = torch.randn(1000, 2), torch.randn(1000, 2)
    assert torch.all(g(0.5 * (a + b)) <= 0.5 * (g(a) + g(b)) + 1e-9)


def test_convex_lyapunov_is_convex_with_single_minimum():
    V = _convex(2, [1.0, -1.0], 0)
    a, b = 4 * torch.randn(3000, 2), 4 * torch.randn(3000, 2)
    assert torch.all(V(0.5 * (a + b)) <= 0.5 * (V(a) + V(b)) + 1e-12)
    # V >= q |x - c|^2 (the Bregman part is non-negative)
    x = 4 * torch.randn(3000, 2)
    assert torch.all(V(x) >= V.q * ((x - V.center) ** 2).sum(-1) - 1e-12)


def test_blend_orientation_and_paper_form():
    v1, v2 = _convex(2, [0.0, 0.0], 2), _convex(2, [0.0, -0.2], 3)
    blend = SigmoidBlendLyapunov(v1, v2, gamma=70.0)
    c1, c2 = blend.attractors
    # sigma -> 1 on v1's side, 1/2 on the midplane, -> 0 on v2's side
    s = blend.weight(torch.stack([c1 + torch.tensor([0.0, 0.2]), 0.5 * (c1 + c2), c2 - 0.2]))
    assert s[0] > 0.999 and abs(s[1] - 0.5) < 1e-12 and s[2] < 1e-3
    # Saturated: the blend follows v1 (resp. v2)
    x1 = c1 + torch.tensor([[0.5, 0.4]])
    assert torch.allclose(blend(x1), v1(x1), rtol=1e-6)
    x2 = c2 + torch.tensor([[0.3, -0.5]])
    assert torch.allclose(blend(x2), v2(x2), rtol=1e-6)
    # The paper's literal convex combination is not zero at its attractors.
    paper = SigmoidBlendLyapunov(v1, v2, gamma=70.0, form="convex")
    expected = (1 - paper.weight(c1[None])) * v2(c1[None])
    assert torch.allclose(paper(c1[None]), expected) and expected.item() > 0


def test_product_normalization_is_scale_free():
    torch.manual_seed(3)
    centers = torch.randn(4, 2)
    Vs = ProductLyapunov([_convex(2, c, i) for i, c in enumerate(centers)])
    D = Vs.scales()
    assert D.shape == (4,) and torch.all(D > 0)
    # Scaling every factor by 1000 leaves the normalized product unchanged.
    scaled = ProductLyapunov([_convex(2, c, i) for i, c in enumerate(centers)])
    for v in scaled.vs:
        v.q *= 1000.0
        with torch.no_grad():
            U = torch.nn.functional.softplus(v.g.U_raw[-1])
            v.g.U_raw[-1].copy_(torch.log(torch.expm1(1000.0 * U)))
    x = torch.randn(50, 2)
    assert torch.allclose(Vs(x), scaled(x), rtol=1e-8)


def test_attractors_setter_carries_gradient():
    V = _convex(2, [0.0, 0.0], 0)
    c = torch.tensor([0.3, 0.1], requires_grad=True)
    V.attractors = c[None] * 2.0
    assert torch.allclose(V.attractors, 2 * c.detach()[None])
    x = torch.randn(10, 2)
    V(x).sum().backward()
    assert c.grad is not None and c.grad.abs().sum() > 0


def test_product_setter_assigns_each_factor():
    P = ProductLyapunov([_convex(2, [0.0, 0.0], i) for i in range(3)])
    new = torch.arange(6.0).reshape(3, 2)
    P.attractors = new
    assert torch.equal(P.attractors, new)
    assert torch.all(P(new).abs() < 1e-12)


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: ICNN(0), "dim"),
        (lambda: ICNN(2, ()), "hidden"),
        (lambda: ICNN(2, (4, -1)), "hidden"),
        (lambda: ConvexLyapunov(2, q=0.0), "q"),
        (lambda: ConvexLyapunov(2, center=[1.0, 2.0, 3.0]), r"\(1, 2\)"),
        (lambda: ConvexLyapunov(2, center=[float("nan"), 0.0]), "finite"),
        (lambda: SigmoidBlendLyapunov(ConvexLyapunov(2), ConvexLyapunov(2), gamma=0), "gamma"),
        (lambda: SigmoidBlendLyapunov(ConvexLyapunov(2), ConvexLyapunov(3)), "dim"),
        (lambda: SigmoidBlendLyapunov(ConvexLyapunov(2), ConvexLyapunov(2), form="x"), "form"),
        (lambda: ProductLyapunov([]), "at least one"),
        (lambda: ProductLyapunov([ConvexLyapunov(2), ConvexLyapunov(3)]), "dim"),
    ],
)
def test_bad_arguments_raise_value_error(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_bad_types_raise_type_error():
    with pytest.raises(TypeError, match="dim"):
        ICNN(2.0)
    with pytest.raises(TypeError, match="v1"):
        SigmoidBlendLyapunov(ICNN(2), ConvexLyapunov(2))
    with pytest.raises(ValueError, match=r"\(B, 3\)"):
        ConvexLyapunov(3)(torch.zeros(4, 2))


def test_cached_terms_give_the_same_values_and_gradients():
    P = ProductLyapunov([_convex(2, c, i) for i, c in enumerate(torch.randn(3, 2))])
    x = torch.randn(40, 2)
    plain = P(x)
    grads_plain = torch.autograd.grad(plain.sum(), list(P.parameters()))
    with P.cached():
        a, b = P(x), P(x)  # the second call reuses the anchors and scales
        assert P._cache  # something was memoized
    assert torch.allclose(a, plain) and torch.allclose(b, plain)
    grads_cached = torch.autograd.grad((a + b).sum() / 2, list(P.parameters()))
    for g1, g2 in zip(grads_plain, grads_cached, strict=True):
        assert torch.allclose(g1, g2, rtol=1e-10, atol=1e-12)
    assert P._cache is None and all(v._cache is None for v in P.vs)


def _autograd_value_and_grad(fn, x):
    x_ = x.detach().requires_grad_(True)
    V = fn(x_)
    (grad,) = torch.autograd.grad(V.sum(), x_)
    return V.detach(), grad


@pytest.mark.parametrize("affine_output", [True, False])
def test_icnn_hand_written_gradient_equals_autograd(affine_output):
    torch.manual_seed(0)
    g = ICNN(3, (16, 8, 4), affine_output=affine_output).double()
    x = 3 * torch.randn(64, 3, dtype=torch.float64)
    value, grad = g.value_and_grad(x)
    want_value, want_grad = _autograd_value_and_grad(g, x)
    torch.testing.assert_close(value, want_value, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(grad, want_grad, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("normalize", [True, False])
def test_product_and_convex_hand_written_gradients_equal_autograd(normalize):
    """Away from and exactly at the attractors (where factors vanish), float64."""
    torch.manual_seed(1)
    centres = torch.randn(5, 6, dtype=torch.float64)
    vs = [ConvexLyapunov(6, c, (16, 16)).double() for c in centres]
    product = ProductLyapunov(vs, normalize=normalize).double()
    x = torch.cat([2 * torch.randn(40, 6, dtype=torch.float64), centres])
    for fn in (vs[0], product):
        value, grad = fn.value_and_grad(x)
        want_value, want_grad = _autograd_value_and_grad(fn, x)
        torch.testing.assert_close(value, want_value, rtol=1e-12, atol=1e-14)
        torch.testing.assert_close(grad, want_grad, rtol=1e-9, atol=1e-12)
    # zero at the attractors up to round-off (forward() is exactly zero there)
    assert product.value_and_grad(centres)[0].abs().max() < 1e-12


def test_a_solve_without_autograd_uses_the_same_field():
    from stablenode_policy import MLP, StableDynamics

    torch.manual_seed(2)
    vs = [ConvexLyapunov(2, c, (8, 8)) for c in torch.randn(3, 2)]
    dyn = StableDynamics(MLP(2, 2, (16,)), ProductLyapunov(vs), alpha=1.0, eps=1e-4, s=10.0)
    x = 2 * torch.randn(100, 2)
    with torch.no_grad():
        fast = dyn.terms(x)
    slow = dyn.terms(x.clone().requires_grad_(True))
    for a, b in zip(fast, slow, strict=True):
        torch.testing.assert_close(a, b.detach(), rtol=1e-9, atol=1e-12)
    assert (fast.L > 0).any() and (fast.L <= 0).any()  # both branches of u exercised


@pytest.mark.parametrize("name", ["product", "product_raw"])
def test_attractors_moved_inside_cached_take_effect_at_once(name):
    # A solve memoizes the terms that depend only on weights and attractors; moving the
    # attractors inside cached() must drop them (the product's scales and stacked anchors).
    V = _candidates()[name].double()
    moved = V.attractors.double() + 0.05
    x = torch.randn(16, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    with V.cached():
        V(x), V.value_and_grad(x)  # fill the memo at the old attractors
        V.attractors = moved
        inside = V(x), *V.value_and_grad(x), V(moved)
    expected = V(x), *V.value_and_grad(x), V(moved)
    for a, b in zip(inside, expected, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-15)
    assert inside[-1].abs().max() < 1e-12
