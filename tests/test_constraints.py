import json
import math

import numpy as np
import pytest
import torch
from torch import nn

from stablenode_policy import ConvexLyapunov, StableDynamics, StableNODE
from stablenode_policy.cli import main
from stablenode_policy.constraints import RegionLyapunov
from stablenode_policy.eval.lasa.region import sample_region
from stablenode_policy.theorem1 import critical_points, level_of_E

OUTER = ([0.3, 0.0], 1.0)
OBSTACLES = [([-0.35, 0.3], 0.15), ([0.45, -0.4], 0.2)]


def _region(seed=0, obstacles=OBSTACLES, **kwargs):
    torch.manual_seed(seed)
    base = ConvexLyapunov(2, torch.zeros(2), hidden=(32, 32), q=0.1)
    return RegionLyapunov(base, *OUTER, obstacles, **kwargs)


def _circle(center, radius, n=720):
    a = torch.linspace(0, 2 * math.pi, n + 1)[:-1]
    return torch.as_tensor(center) + radius * torch.stack([a.cos(), a.sin()], -1)


def _walls(V):
    """Points on every wall, ``(N, 2)``, and the outward normal of the region there."""
    pts, normals = [_circle(*OUTER)], [_circle([0.0, 0.0], 1.0)]
    for c, r in OBSTACLES:
        pts.append(_circle(c, r))
        normals.append(-_circle([0.0, 0.0], 1.0))
    return torch.cat(pts), torch.cat(normals)


def _grad(V, x):
    x = x.clone().requires_grad_(True)
    (g,) = torch.autograd.grad(V(x).sum(), x)
    return g


@pytest.mark.usefixtures("float64")
def test_zero_only_at_the_attractor_and_positive_elsewhere():
    V = _region()
    assert V(V.attractors).item() == 0.0
    torch.manual_seed(1)
    x = 3 * torch.randn(20000, 2)
    x = x[x.norm(dim=-1) > 1e-4]
    assert torch.all(V(x) > 0)
    near = 1e-4 * torch.randn(100, 2)
    assert torch.all(V(near) > 0)
    assert _grad(V, V.attractors).abs().max() < 1e-12  # the attractor is a critical point


@pytest.mark.usefixtures("float64")
def test_region_is_the_sublevel_set_below_the_wall_level():
    V = _region()
    torch.manual_seed(2)
    x = 0.3 + torch.randn(50000, 2)
    inside = V.contains(x)
    assert 0.2 < inside.double().mean() < 0.8
    assert torch.all(V(x[inside]) < V.level) and torch.all(V(x[~inside]) > V.level)
    walls, _ = _walls(V)
    torch.testing.assert_close(V(walls), torch.full((len(walls),), V.level), rtol=1e-9, atol=0)
    assert V.level == 1e3
    assert V.guarantees_invariance(1.0 / (20.0 * 1e-3))  # 1/(s alpha) = 50 < 1000
    assert not V.guarantees_invariance(1.0 / (20.0 * 1e-5))


@pytest.mark.usefixtures("float64")
def test_finite_with_finite_gradient_everywhere():
    V = _region()
    walls, normals = _walls(V)
    far = torch.tensor([[1e3, 0.0], [0.0, -1e6], [-3e5, 4e5], [1e8, 1e8]])
    centres = torch.tensor([c for c, _ in OBSTACLES] + [OUTER[0]])
    x = torch.cat([walls, walls + 1e-9 * normals, walls - 1e-9 * normals, far, centres])
    x = torch.cat([x, 5 * torch.randn(5000, 2)])
    v, g = V(x), _grad(V, x)
    assert torch.isfinite(v).all() and torch.isfinite(g).all()
    assert torch.all(V(far) > V.level)


@pytest.mark.usefixtures("float64")
def test_continuously_differentiable_across_the_walls():
    """The two branches meet with equal value, gradient and Hessian, so the jump of grad V
    across a wall vanishes with the offset (linearly: grad V is continuous, with a bounded
    Hessian). V rises to the wall value within about width V0 / |grad H| (a few 1e-3 here)
    of a wall, so the offsets are far smaller."""
    V = _region()
    walls, normals = _walls(V)
    jumps = []
    for h in (1e-5, 1e-6):
        # Relative to |grad V| on the wall, about level |grad H| / (width V0): 1e4 to 1e6.
        jump = (_grad(V, walls + h * normals) - _grad(V, walls - h * normals)).norm(dim=-1)
        jumps.append((jump / _grad(V, walls).norm(dim=-1)).max().item())
    assert jumps[0] < 0.05 and jumps[1] < jumps[0] / 5


@pytest.mark.usefixtures("float64")
def test_gradients_reach_the_base_parameters():
    V = _region()
    torch.manual_seed(3)
    x = sample_region(V, 64).double().requires_grad_(True)
    (g,) = torch.autograd.grad(V(x).sum(), x, create_graph=True)
    (g * g).sum().backward()
    grads = [p.grad for p in V.base.parameters()]
    assert all(gr is not None and torch.isfinite(gr).all() for gr in grads)
    assert any(gr.abs().max() > 0 for gr in grads)


def test_checks_its_arguments():
    base = ConvexLyapunov(2, torch.zeros(2))
    with pytest.raises(ValueError, match="inside the outer ball"):
        RegionLyapunov(base, [0.0, 0.0], 1.0, [([0.9, 0.0], 0.2)])
    with pytest.raises(ValueError, match="overlap"):
        RegionLyapunov(base, [0.0, 0.0], 1.0, [([0.3, 0.0], 0.2), ([0.5, 0.0], 0.1)])
    with pytest.raises(ValueError, match="attractors must lie inside"):
        RegionLyapunov(base, [0.0, 0.0], 1.0, [([0.0, 0.0], 0.2)])
    with pytest.raises(ValueError, match="outer_center"):
        RegionLyapunov(base, [0.0, 0.0, 0.0], 1.0)
    with pytest.raises(ValueError, match=r"obstacles\[0\] center"):
        RegionLyapunov(base, [0.0, 0.0], 1.0, [([0.5, float("nan")], 0.1)])
    with pytest.raises(ValueError, match="outer_radius"):
        RegionLyapunov(base, [0.0, 0.0], -1.0)
    with pytest.raises(ValueError, match="level"):
        RegionLyapunov(base, [0.0, 0.0], 1.0, level=0.0)
    with pytest.raises(ValueError, match="width"):
        RegionLyapunov(base, [0.0, 0.0], 1.0, width=float("inf"))
    V = RegionLyapunov(base, [0.0, 0.0], 1.0, [([0.5, 0.0], 0.2)])
    with pytest.raises(ValueError, match="attractors must lie inside"):
        V.attractors = torch.tensor([[0.5, 0.1]])
    V.attractors = torch.tensor([[0.0, 0.5]])
    torch.testing.assert_close(V.base.attractors, torch.tensor([[0.0, 0.5]]))


class _Spiral(nn.Module):
    """A fast spiral into the origin: unconstrained, it leaves the outer disk and runs
    through both obstacles."""

    def __init__(self, omega: float) -> None:
        super().__init__()
        self.register_buffer("A", torch.tensor([[-1.0, -omega], [omega, -1.0]]))

    def forward(self, x):
        return x @ self.A.T


@pytest.mark.slow
@pytest.mark.usefixtures("float64")
def test_random_starts_never_leave_the_region_and_converge():
    V = _region()
    x0 = sample_region(V, 1000, seed=4).double()
    assert V.contains(x0).all()
    t = torch.linspace(0.0, 6.0, 1501)

    def solve(lyapunov):
        dyn = StableDynamics(_Spiral(8.0), lyapunov, alpha=0.5, eps=1e-5, s=20.0)
        assert not isinstance(lyapunov, RegionLyapunov) or lyapunov.guarantees_invariance(
            level_of_E(dyn)
        )
        with torch.no_grad():
            return StableNODE(dyn, rtol=1e-5, atol=1e-7)(x0, t)

    def inside(paths):  # (N, T) for every output sample
        flat = paths.reshape(-1, 2)
        ok = (flat - torch.tensor(OUTER[0])).norm(dim=-1) < OUTER[1]
        for c, r in OBSTACLES:
            ok &= (flat - torch.tensor(c)).norm(dim=-1) > r
        return ok.reshape(paths.shape[:2])

    free = solve(V.base)
    assert (~inside(free).all(1)).sum() > 500  # without the walls most starts leave
    paths = solve(V)
    assert torch.isfinite(paths).all()
    assert inside(paths).all(), f"{int((~inside(paths).all(1)).sum())} starts left the region"
    assert torch.all(V.contains(paths.reshape(-1, 2)))
    final = paths[:, -1].norm(dim=-1)
    assert final.max() < 0.02, final.max()
    # V never rises above max(V(x0), 1/(s alpha)) along the sampled paths (Theorem 1).
    Vs = V(paths.reshape(-1, 2)).reshape(paths.shape[:2])
    ceiling = torch.clamp(V(x0), min=1 / (20.0 * 0.5))
    assert torch.all(Vs <= ceiling[:, None] * (1 + 1e-4))


class _Zero(nn.Module):
    def forward(self, x):
        return torch.zeros_like(x)


def _segment_distance(a, b, c):
    """Distance from point ``c`` to each segment ``a[i] -> b[i]``."""
    ab = b - a
    u = np.clip(((c - a) * ab).sum(-1) / (ab * ab).sum(-1), 0.0, 1.0)
    return np.linalg.norm(a + u[:, None] * ab - c, axis=-1)


@pytest.mark.slow
def test_random_starts_check_counts_the_free_paths_through_an_obstacle():
    """With a zero nominal field and V = q|x|^2, the field without walls is radial: each start
    runs straight to the origin, so the starts that enter an obstacle are those whose segment
    to the origin crosses it. With the walls, none do."""
    from stablenode_policy.eval.lasa.region import random_starts_check

    torch.manual_seed(0)
    base = ConvexLyapunov(2, torch.zeros(2), hidden=(8, 8), q=1.0)
    with torch.no_grad():
        for p in base.parameters():
            p.zero_()  # g is constant: V = |x|^2 exactly
    V = RegionLyapunov(base, *OUTER, OBSTACLES)
    model = StableNODE(StableDynamics(_Zero(), V, alpha=1.0, eps=1e-5, s=20.0))
    n = 400
    out = random_starts_check(model, n=n, horizon=20.0, samples=801, seed=3)
    x0 = out["x0"].astype(np.float64)
    assert np.allclose(x0, sample_region(V, n, seed=3).numpy())
    through = np.zeros(n, bool)  # deep crossings: surely seen in the samples
    near = np.zeros(n, bool)  # any crossing, grazing ones included
    for c, r in OBSTACLES:
        d = _segment_distance(x0, np.zeros_like(x0), np.asarray(c))
        through |= d < r - 0.02
        near |= d < r + 1e-3
    assert 20 < through.sum() < n / 2  # the check has something to find
    free = out["record"]["without_walls"]
    assert through.sum() <= free["entered_obstacle"] <= near.sum()
    assert free["left_outer_disk"] == 0  # the outer disk is convex and holds the origin
    left = n - round(free["stayed_inside_fraction"] * n)
    assert through.sum() <= left <= near.sum()
    walls = out["record"]["constrained"]
    assert walls["stayed_inside_fraction"] == 1.0 and walls["entered_obstacle"] == 0
    assert walls["within_0.05_of_attractor_fraction"] == 1.0


@pytest.mark.usefixtures("float64")
def test_a_critical_point_behind_the_obstacle():
    """Fig. 3b: V maximal on the walls has critical points besides the attractor."""
    V = _region(obstacles=OBSTACLES[:1])
    xs = np.linspace(-0.7, 1.3, 12)
    grid = np.stack(np.meshgrid(xs, xs - 1.0 + 0.0), -1).reshape(-1, 2)
    grid = grid[V.contains(torch.as_tensor(grid)).numpy()]
    found = critical_points(V, grid, keep=V.contains)
    assert len(found) >= 1
    c = np.asarray(OBSTACLES[0][0])
    behind = [p for p in found if p.kind == "saddle" and np.dot(p.x, c) > np.dot(c, c)]
    assert behind, [(p.x, p.kind) for p in found]


@pytest.fixture(scope="module")
def region_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("lasa_region")
    argv = ["lasa-region", "--shape", "Angle", "--steps", "3", "--points", "20"]
    argv += ["--starts", "100", "--out", str(out), "--seed", "1", "--no-progress"]
    assert main(argv) == 0
    return out


def test_lasa_region_smoke(region_run):
    r = json.loads((region_run / "Angle.json").read_text())
    assert r["shape"] == "Angle" and r["settings"]["steps"] == 3
    assert r["region"]["invariance_guaranteed"] and r["region"]["boundary_value_of_V"] == 1e3
    assert len(r["region"]["obstacles"]) == 1
    for key in ("dtw_mm", "frechet_mm"):
        assert len(r[key]) == 7 and all(np.isfinite(v) and v > 0 for v in r[key])
    assert all(f <= d for f, d in zip(r["frechet_mm"], r["dtw_mm"], strict=True))
    c = r["random_starts"]["constrained"]
    assert r["random_starts"]["n"] == 100 and c["finite"]
    # Guaranteed even for a barely trained field: every start stays inside.
    assert c["stayed_inside_fraction"] == 1.0 and c["min_clearance_H"] > 0
    assert c["left_outer_disk"] == 0 and c["entered_obstacle"] == 0
    w = r["random_starts"]["without_walls"]
    assert w["finite"] and set(w) == set(c) - {"min_clearance_H", "seconds"}
    o, R = np.array(r["region"]["outer_center"]), r["region"]["outer_radius"]
    assert r["critical_points"]  # an obstacle makes at least one (Fig. 3b)
    for p in r["critical_points"]:
        assert np.linalg.norm(np.array(p["x"]) - o) < R and p["grad_norm"] < 1e-6
    png = (region_run / "Angle.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 20_000


def test_lasa_region_rejects_an_obstacle_on_the_demos(tmp_path, capsys):
    argv = ["lasa-region", "--obstacle=-0.5,0.8,0.1", "--out", str(tmp_path), "--no-progress"]
    assert main(argv) == 2
    assert "outside the region" in capsys.readouterr().err
    assert main(["lasa-region", "--obstacle", "1,2", "--out", str(tmp_path)]) == 2
    assert "X,Y,R" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())
