"""Theorem 1, empirically: from far-away random starts every trajectory ends in
E = {V <= 1/(s alpha)} or at a critical point of V, V never rises above max(V(x0), 1/(s alpha)),
and nothing diverges."""

import pytest
import torch

from stablenode_policy import (
    MLP,
    ConvexLyapunov,
    Lyapunov,
    ProductLyapunov,
    StableDynamics,
    StableNODE,
)
from stablenode_policy.theorem1 import settle_each

pytestmark = pytest.mark.usefixtures("float64")


def _random_nominal(dim, gain, seed):
    torch.manual_seed(seed)
    f = MLP(dim, dim, (32, 32))
    with torch.no_grad():
        f.net[-1].weight.mul_(gain)
        f.net[-1].bias.copy_(gain * torch.randn(dim))  # f(x*) != 0: the nominal is unstable
    return f


def _box(n, dim, half_width, seed):
    g = torch.Generator().manual_seed(seed)
    return (2 * torch.rand(n, dim, generator=g) - 1) * half_width


@pytest.mark.parametrize("dim", [2, 6])
def test_single_attractor_all_starts_enter_E(dim):
    f = _random_nominal(dim, 3.0, seed=dim)
    torch.manual_seed(100 + dim)
    V = ConvexLyapunov(dim, 0.5 * torch.randn(dim))
    model = StableNODE(StableDynamics(f, V, alpha=1.0, eps=1e-4, s=10.0), rtol=1e-5, atol=1e-6)
    # Data scale ~1; starts in a box 20 times larger.
    r = settle_each(model, _box(1000, dim, 20.0, seed=dim), horizon=60.0, rtol=1e-5, atol=1e-6)
    assert r.finite.all()
    assert r.in_E.all(), f"{(~r.in_E).sum()} of 1000 ended outside E, max V {r.V_final.max()}"
    assert torch.all(r.V_final <= r.level * (1 + 1e-6))
    assert torch.all(r.max_rise <= 1e-6 * r.V_initial.clamp(min=r.level))
    print(f"d={dim}: all 1000 in E by t={r.t_settled.max():.1f}, NFE {r.nfe}")


@pytest.mark.slow
@pytest.mark.parametrize("gain", [0.01, 3.0])
def test_product_of_five_never_rises_and_settles(gain):
    dim = 2
    f = _random_nominal(dim, gain, seed=7)
    torch.manual_seed(8)
    V = ProductLyapunov([ConvexLyapunov(dim, c, hidden=(32, 32)) for c in torch.randn(5, dim)])
    # s = 100 makes the sublevel part of E small (V <= 1e-2) next to the attractor spacing.
    dyn = StableDynamics(f, V, alpha=1.0, eps=1e-4, s=100.0)
    model = StableNODE(dyn, rtol=1e-5, atol=1e-6)
    r = settle_each(model, _box(1000, dim, 10.0, seed=9), horizon=150.0, rtol=1e-5, atol=1e-6)
    assert r.finite.all(), "NaN or inf along a path"
    assert torch.all(r.max_rise <= 1e-6 * r.V_initial.clamp(min=r.level)), r.max_rise.max()
    assert not r.unsettled.any(), f"{r.unsettled.sum()} trajectories neither in E nor at X_c"
    dist = torch.cdist(r.x_final, V.attractors).min(1).values
    print(
        f"gain {gain}: {r.in_E.sum()} in E (max distance to an attractor {dist[r.in_E].max():.3f}),"
        f" {r.near_critical.sum()} at critical points of V; NFE {r.nfe}"
    )


class _Dimple(Lyapunov):
    """V(x) = |x|^2 (1 - 0.9 exp(-|x - m|^2 / w^2)): zero only at 0, with a spurious local
    minimum near m (a point of X_c)."""

    def __init__(self, m):
        super().__init__()
        self.dim, self.m = 2, torch.as_tensor(m)

    @property
    def attractors(self):
        return torch.zeros(1, 2)

    def forward(self, x):
        bump = torch.exp(-((x - self.m) ** 2).sum(-1) / 0.7**2)
        return (x**2).sum(-1) * (1 - 0.9 * bump)


def test_trajectories_may_end_at_spurious_critical_points_without_blowing_up():
    V = _Dimple([3.0, 0.0])
    zero = lambda x: torch.zeros_like(x)  # noqa: E731
    dyn = StableDynamics(zero, V, alpha=1.0, eps=0.1, s=100.0)
    model = StableNODE(dyn, rtol=1e-6, atol=1e-8)
    x0 = torch.cat([V.m + 0.05 * torch.randn(50, 2), _box(200, 2, 5.0, seed=1)])
    r = settle_each(model, x0, horizon=60.0, rtol=1e-6, atol=1e-8, critical_time=1.0)
    assert r.finite.all() and not r.unsettled.any()
    assert r.near_critical[:50].all(), "starts inside the dimple's basin end at its minimum"
    assert torch.allclose(r.x_final[:50], r.x_final[:1].expand(50, 2), atol=1e-3)
    assert (r.x_final[0] - V.m).norm() < 0.1
    assert r.in_E[50:].sum() > 150  # most of the others reach the attractor
    print(f"dimple: {r.in_E.sum()} in E, {r.near_critical.sum()} at critical points, NFE {r.nfe}")
    # f_hat stays bounded at the critical point: eq. (4) gives f_hat = 0 there, not infinity.
    assert dyn.terms(r.x_final[:50]).f_hat.norm(dim=-1).max() < 1e-2
