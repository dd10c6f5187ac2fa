import json

import numpy as np
import pytest
import torch

from stablenode_policy.cli import main
from stablenode_policy.datasets.lasa import load_shape
from stablenode_policy.eval.lasa.two import ATTRACTORS, demo_geometry, segment_starts, translated
from stablenode_policy.lyapunov import Lyapunov, SigmoidBlendLyapunov
from stablenode_policy.theorem1 import critical_points


class _Quadratic(Lyapunov):
    def __init__(self, center):
        super().__init__()
        self.dim = 2
        self.register_buffer("c", torch.as_tensor(center, dtype=torch.float64))

    @property
    def attractors(self):
        return self.c[None]

    @attractors.setter
    def attractors(self, value):
        self.c = self._check_attractors(value, 1)[0].clone()

    def forward(self, x):
        return ((x - self.c.to(x)) ** 2).sum(-1)


@pytest.fixture(scope="module")
def two_run(once):
    def run(out):
        argv = ["lasa-two", "--shapes", "Angle,Khamesh", "--steps", "3", "--points", "20"]
        assert main([*argv, "--out", str(out), "--seed", "2", "--no-progress"]) == 0

    return once("lasa_two", run)


def test_record_per_demo_attractor_and_distances(two_run):
    r = json.loads((two_run / "Angle_Khamesh.json").read_text())
    assert r["shapes"] == ["Angle", "Khamesh"] and r["settings"]["steps"] == 3
    np.testing.assert_allclose(r["attractors"], ATTRACTORS, atol=1e-7)
    assert r["lyapunov"] == {"kind": "SigmoidBlendLyapunov", "gamma": 70.0, "form": "harmonic"}
    correct = []
    for k, s in enumerate(r["per_shape"]):
        assert s["shape"] == r["shapes"][k] and s["expected_attractor"] == k
        assert len(s["demos"]) == 7
        for d in s["demos"]:
            assert np.isfinite(d["dtw_mm"]) and 0 < d["frechet_mm"] <= d["dtw_mm"]
            dist = d["distance_to_attractors"]
            assert d["attractor"] == int(np.argmin(dist))
            assert d["correct"] == (d["attractor"] == k)
            assert d["converged"] == (min(dist) < r["converged_tol"])
            correct.append(d["correct"])
        assert s["median_dtw_mm"] == pytest.approx(np.median([d["dtw_mm"] for d in s["demos"]]))
        assert s["correct_fraction"] == pytest.approx(np.mean([d["correct"] for d in s["demos"]]))
    assert r["correct_fraction"] == pytest.approx(np.mean(correct))


def test_critical_point_between_the_attractors(two_run):
    r = json.loads((two_run / "Angle_Khamesh.json").read_text())
    X = np.array(r["attractors"])
    mid = X.mean(0)
    for p in r["critical_points"]:
        assert p["grad_norm"] < 1e-6 and np.linalg.norm(np.array(p["x"]) - X, axis=1).min() > 1e-4
    # V rises from each attractor and the sigmoid switches halfway: a saddle or maximum there.
    between = [p for p in r["critical_points"] if np.linalg.norm(np.array(p["x"]) - mid) < 0.05]
    assert between and between[0]["kind"] in ("saddle", "maximum")


def test_figures_written(two_run):
    for name in ("Angle_Khamesh_fields.png", "Angle_Khamesh_lyapunov.png"):
        png = (two_run / name).read_bytes()
        assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 20_000


def test_demo_geometry_flags_a_shape_through_the_other_attractor():
    angle, sine, khamesh = (load_shape(n) for n in ("Angle", "Sine", "Khamesh"))
    clean = demo_geometry([translated(angle, ATTRACTORS[0]), translated(khamesh, ATTRACTORS[1])])
    for g in clean:
        assert g["min_distance_to_other_attractor"] > 0.15 and g["fraction_on_other_side"] == 0
    bad = demo_geometry([translated(angle, ATTRACTORS[0]), translated(sine, ATTRACTORS[1])])
    assert bad[1]["min_distance_to_other_attractor"] < 0.01  # Sine runs through x1*
    assert bad[1]["fraction_on_other_side"] > 0.3


def test_translated_shape_ends_at_the_offset_and_maps_back():
    shape = load_shape("Sine")
    moved = translated(shape, (0.0, -0.2))
    x = moved.normalized()
    np.testing.assert_allclose(x[:, -1], np.tile([0.0, -0.2], (7, 1)), atol=1e-12)
    np.testing.assert_allclose(x, shape.normalized() + np.array([0.0, -0.2]), atol=1e-12)
    np.testing.assert_allclose(moved.normalization.invert(x), shape.positions, atol=1e-9)


@pytest.mark.usefixtures("float64")
def test_critical_points_of_a_symmetric_blend():
    """Two equal quadratics blended around y = -0.1: by symmetry the only critical point
    besides the attractors is the midpoint, a saddle (V rises sideways, falls towards both)."""
    V = SigmoidBlendLyapunov(_Quadratic([0.0, 0.0]), _Quadratic([0.0, -0.2]), gamma=70.0)
    starts = segment_starts(np.zeros(2), np.array([0.0, -0.2]))
    assert starts.shape == (41 * 5, 2)
    found = critical_points(V, starts)
    assert len(found) == 1
    p = found[0]
    np.testing.assert_allclose(p.x, [0.0, -0.1], atol=1e-8)
    assert p.kind == "saddle" and p.eigenvalues[0] < 0 < p.eigenvalues[1]
    assert p.V == pytest.approx(V(torch.tensor([[0.0, -0.1]])).item())


def test_needs_two_shapes(tmp_path, capsys):
    assert main(["lasa-two", "--shapes", "Angle", "--out", str(tmp_path), "--no-progress"]) == 2
    assert "two different shapes" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())


@pytest.mark.parametrize("variant", ["no-flow", "paper"])
def test_candidates_follow_the_recipe(variant):
    """Both models in the data plane build their nominal field and candidates from the
    recipe's model config: the recipe's q, and the weights of the one-shape model's seed."""
    from stablenode_policy.eval.lasa.region import default_region, train_region
    from stablenode_policy.eval.lasa.two import _train
    from stablenode_policy.lasa_model import LASA_RECIPES, LasaModelConfig, build_lasa_model

    shapes = [load_shape("Angle"), translated(load_shape("Khamesh"), ATTRACTORS[1])]
    two, _, _ = _train(shapes, 70.0, "harmonic", 0, 20, None, 5, False, variant)
    region = train_region(
        shapes[0],
        default_region(shapes[0].normalized()),
        0,
        20,
        seed=5,
        progress=False,
        variant=variant,
    ).model
    q = LASA_RECIPES[variant].q
    assert q == (1e-2 if variant == "paper" else 1.0)
    V2 = two.dynamics.lyapunov
    for V in (V2.v1, V2.v2, region.dynamics.lyapunov.base):
        assert V.q == q
    torch.manual_seed(5)
    single = build_lasa_model(LasaModelConfig(q=q))
    for model in (two, region):
        for a, b in zip(
            model.dynamics.nominal.parameters(), single.dynamics.nominal.parameters(), strict=True
        ):
            assert torch.equal(a, b)
    icnn = dict(single.dynamics.lyapunov.named_parameters())
    for name, p in region.dynamics.lyapunov.base.named_parameters():
        assert torch.equal(p, icnn[name])
