import numpy as np
import pytest
import torch

from stablenode_policy import MLP, ConvexLyapunov, ProductLyapunov, StableDynamics

pytestmark = pytest.mark.usefixtures("float64")


def _field(seed=0, dim=2, gain=3.0):
    torch.manual_seed(seed)
    nominal = MLP(dim, dim, (32, 32))
    with torch.no_grad():
        nominal.net[-1].weight.mul_(gain)
        nominal.net[-1].bias.add_(torch.randn(dim))
    return nominal, ConvexLyapunov(dim, torch.zeros(dim))


def _dynamics_with_all_branches(alpha=1.0, eps=1e-2, seed=0, dim=2):
    """Dynamics whose soft band 0 < L < 1/s holds a good share of the sampled states."""
    nominal, V = _field(seed, dim)
    x = 2 * torch.randn(20000, dim)
    L = StableDynamics(nominal, V, alpha=alpha, eps=eps, s=1.0).terms(x).L.detach()
    s = 1.0 / L[L > 0].median().item()
    return StableDynamics(nominal, V, alpha=alpha, eps=eps, s=s), x


def _eq4_numpy(V, dV, f, alpha, eps, s):
    """Eq. (4) written branch by branch, independently of the implementation."""
    out = np.zeros_like(f)
    for i in range(len(V)):
        L = dV[i] @ f[i] + alpha * V[i]
        den = dV[i] @ dV[i] + eps
        if L <= 0:
            u = np.zeros_like(f[i])
        elif L < 1.0 / s:
            u = -(dV[i] * L + eps * s * L * f[i]) / den
        else:
            u = -(dV[i] * L + eps * f[i]) / den
        out[i] = f[i] + u
    return out


def test_corrective_term_matches_eq4_on_every_branch():
    dyn, x = _dynamics_with_all_branches()
    T = dyn.terms(x)
    L = T.L.detach()
    counts = [(L <= 0).sum().item(), ((L > 0) & (L < 1 / dyn.s)).sum().item()]
    counts.append((L >= 1 / dyn.s).sum().item())
    assert min(counts) > 1000, counts  # every branch is exercised
    ref = _eq4_numpy(
        T.V.detach().numpy(),
        T.grad_V.detach().numpy(),
        T.f.detach().numpy(),
        dyn.alpha,
        dyn.eps,
        dyn.s,
    )
    np.testing.assert_allclose(T.f_hat.detach().numpy(), ref, rtol=1e-12, atol=1e-12)


def test_grad_v_matches_finite_differences():
    dyn, x = _dynamics_with_all_branches()
    x = x[:50]
    T = dyn.terms(x)
    h = 1e-6
    for k in range(dyn.dim):
        e = torch.zeros(dyn.dim)
        e[k] = h
        fd = (dyn.lyapunov(x + e) - dyn.lyapunov(x - e)) / (2 * h)
        assert torch.allclose(T.grad_V[:, k], fd, atol=1e-7)


def test_branch_identities():
    dyn, x = _dynamics_with_all_branches()
    T = dyn.terms(x)
    V, dV, f, L = T.V, T.grad_V, T.f, T.L
    Vdot = (dV * T.f_hat).sum(-1)
    g2 = (dV * dV).sum(-1)
    # L <= 0: f_hat == f exactly
    off = L <= 0
    assert torch.equal(T.f_hat[off], f[off])
    # L >= 1/s: dV . f_hat == -alpha V |dV|^2 / (|dV|^2 + eps)
    hard = L >= 1 / dyn.s
    expected = -dyn.alpha * V * g2 / (g2 + dyn.eps)
    assert torch.allclose(Vdot[hard], expected[hard], rtol=1e-10, atol=1e-12)
    # 0 < L < 1/s: the identity of the appendix, and V decreases wherever V > 1/(s alpha)
    soft = (L > 0) & (L < 1 / dyn.s)
    gf = (dV * f).sum(-1)
    appendix = (dyn.eps - dyn.eps * dyn.s * L) / (g2 + dyn.eps) * gf - g2 / (
        g2 + dyn.eps
    ) * dyn.alpha * V
    assert torch.allclose(Vdot[soft], appendix[soft], rtol=1e-9, atol=1e-12)
    big = soft & (V > 1 / (dyn.s * dyn.alpha))
    assert big.sum() > 0 and torch.all(Vdot[big] < 0)
    # and everywhere: dV/dt <= -alpha V |dV|^2/(|dV|^2+eps) wherever L >= 0 ... or u = 0
    assert torch.all(Vdot[off] <= -dyn.alpha * V[off] + 1e-12)


def _bisect_boundary(dyn, a, b, level):
    """A point on the segment [a, b] where L = level (L(a) < level < L(b))."""
    lo, hi = 0.0, 1.0
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        L = dyn.terms((a + mid * (b - a))[None]).L.item()
        lo, hi = (mid, hi) if L < level else (lo, mid)
    return lo, hi


@pytest.mark.parametrize("which", ["zero", "one_over_s"])
def test_f_hat_is_continuous_across_branch_boundaries(which):
    dyn, x = _dynamics_with_all_branches()
    L = dyn.terms(x).L.detach()
    level = 0.0 if which == "zero" else 1.0 / dyn.s
    a = x[(L < level) & (L > level - 0.5 / dyn.s)][0]
    b = x[(L > level) & (L < level + 0.5 / dyn.s)][0]
    lo, hi = _bisect_boundary(dyn, a, b, level)
    assert dyn.terms((a + lo * (b - a))[None]).L.item() < level
    assert dyn.terms((a + hi * (b - a))[None]).L.item() >= level
    jumps = []
    for delta in (1e-3, 1e-5, 1e-7):
        left = dyn.terms((a + (lo - delta) * (b - a))[None]).f_hat
        right = dyn.terms((a + (hi + delta) * (b - a))[None]).f_hat
        jumps.append((left - right).norm().item())
    # A jump would stay put as delta shrinks; a continuous field's difference shrinks with it.
    assert jumps[2] < 1e-5 and jumps[2] < jumps[0] / 100, jumps


def test_eps_zero_is_deep_stable_dynamics():
    nominal, V = _field(1)
    dyn = StableDynamics(nominal, V, alpha=0.5, eps=0.0, s=10.0)
    x = 2 * torch.randn(2000, 2)
    T = dyn.terms(x)
    # Kolter & Manek: f_hat = f - grad V * relu(grad V . f + alpha V) / |grad V|^2
    g2 = (T.grad_V**2).sum(-1, keepdim=True)
    dsd = T.f - T.grad_V * torch.relu(T.L)[:, None] / g2
    assert torch.allclose(T.f_hat, dsd, rtol=1e-12, atol=1e-12)


def test_eps_zero_at_attractor_is_finite_with_finite_gradients():
    nominal, V = _field(1)
    dyn = StableDynamics(nominal, V, alpha=0.5, eps=0.0, s=10.0)
    x = torch.zeros(1, 2, requires_grad=True)
    out = dyn(0.0, x)
    out.sum().backward()
    assert torch.isfinite(out).all()
    assert all(torch.isfinite(p.grad).all() for p in nominal.parameters() if p.grad is not None)


def test_graph_is_kept_only_when_autograd_is_on():
    nominal, V = _field(2)
    dyn = StableDynamics(nominal, V, alpha=1.0, eps=1e-4, s=10.0)
    x = 3 * torch.randn(64, 2)
    with torch.no_grad():
        assert not dyn(0.0, x).requires_grad
    out = dyn(0.0, x).pow(2).sum()
    grads = torch.autograd.grad(out, list(V.parameters()), allow_unused=True)
    assert all(g is not None and g.abs().sum() > 0 for g in grads)


def test_product_lyapunov_dynamics_finite_near_critical_points():
    torch.manual_seed(3)
    centers = torch.randn(5, 2)
    V = ProductLyapunov([ConvexLyapunov(2, c) for c in centers])
    dyn = StableDynamics(MLP(2, 2), V, alpha=1.0, eps=1e-4, s=10.0)
    x = (4 * torch.rand(20000, 2) - 2) * centers.abs().max()
    T = dyn.terms(x)
    assert torch.isfinite(T.f_hat).all()
    # The term alpha V grad V / (|grad V|^2 + eps) is bounded by alpha V / (2 sqrt(eps)).
    g = T.grad_V.norm(dim=-1)
    bound = dyn.alpha * T.V / (2 * dyn.eps**0.5)
    assert torch.all(dyn.alpha * T.V * g / (g**2 + dyn.eps) <= bound * (1 + 1e-9))


@pytest.mark.parametrize(
    "kwargs, exc, match",
    [
        (dict(alpha=0.0), ValueError, "alpha"),
        (dict(alpha=-1.0), ValueError, "alpha"),
        (dict(alpha=float("nan")), ValueError, "alpha"),
        (dict(s=0.0), ValueError, "s must"),
        (dict(eps=-1e-3), ValueError, "eps"),
        (dict(alpha="1"), TypeError, "alpha"),
        (dict(eps=None), TypeError, "eps"),
    ],
)
def test_bad_parameters(kwargs, exc, match):
    nominal, V = _field()
    with pytest.raises(exc, match=match):
        StableDynamics(nominal, V, **kwargs)


def test_bad_components_and_inputs():
    nominal, V = _field()
    with pytest.raises(TypeError, match="nominal"):
        StableDynamics(3, V)
    with pytest.raises(TypeError, match="lyapunov"):
        StableDynamics(nominal, nominal)
    with pytest.raises(ValueError, match=r"\(B, 2\)"):
        StableDynamics(nominal, V)(0.0, torch.zeros(3, 5))


def test_analytic_grad_v_trains_like_autograd():
    """grad_V="analytic" differentiates the hand-written grad V by first-order autograd: the
    field and the gradient of a loss through an Euler solve, with respect to the state and to
    every weight, equal autograd's double backward to float64 round-off, on every branch."""
    base, x = _dynamics_with_all_branches(seed=4)
    x = x[:256].clone()
    fields, grads = [], []
    for mode in ("autograd", "analytic"):
        dyn = StableDynamics(
            base.nominal, base.lyapunov, alpha=base.alpha, eps=base.eps, s=base.s, grad_V=mode
        )
        x0 = x.clone().requires_grad_(True)
        y, f0 = x0, dyn(0.0, x0)
        for _ in range(5):
            y = y + 0.05 * dyn(0.0, y)
        loss = (y**2).sum() + f0.pow(2).sum()
        params = [x0, *dyn.parameters()]
        grads.append(torch.autograd.grad(loss, params))
        fields.append(f0.detach())
    torch.testing.assert_close(fields[1], fields[0], rtol=1e-12, atol=1e-12)
    assert len(grads[0]) == len(grads[1]) == 1 + len(list(base.parameters()))
    for g_auto, g_analytic in zip(*grads, strict=True):
        assert g_auto.abs().sum() > 0
        torch.testing.assert_close(g_analytic, g_auto, rtol=1e-9, atol=1e-12)


def test_analytic_grad_v_needs_a_convex_lyapunov():
    V1, V2 = ConvexLyapunov(2, torch.zeros(2)), ConvexLyapunov(2, torch.ones(2))
    with pytest.raises(ValueError, match="ConvexLyapunov"):
        StableDynamics(MLP(2, 2), ProductLyapunov([V1, V2]), grad_V="analytic")
    with pytest.raises(ValueError, match="grad_V"):
        StableDynamics(MLP(2, 2), V1, grad_V="numeric")
