"""`stablenode verify`: the per-start solver against closed forms, the pointwise decrease check,
the certificate on healthy and broken models, and the command on LASA and Lift checkpoints."""

import copy
import json
import math

import numpy as np
import pytest
import torch

from stablenode_policy import Lyapunov, StableDynamics, StableNODE
from stablenode_policy.checkpoint import save_checkpoint
from stablenode_policy.cli import main
from stablenode_policy.eval.certificate.verify import verify
from stablenode_policy.lasa_model import LasaModelConfig, build_lasa_model
from stablenode_policy.lift.model import LiftModelConfig, OutputNormalization, build_lift_model
from stablenode_policy.solvers import integrate_each
from stablenode_policy.theorem1 import check_decrease, settle_each

REPORT_KEYS = {
    "pass",
    "verdict",
    "violations",
    "dim",
    "alpha",
    "eps",
    "s",
    "level",
    "samples",
    "box",
    "grid_points",
    "starts",
    "seed",
    "latent_box",
    "horizon",
    "critical_time",
    "solver",
    "in_E",
    "in_E_fraction",
    "in_E_at_start",
    "attractor_counts",
    "near_critical",
    "near_critical_fraction",
    "critical_points",
    "unsettled",
    "nonfinite",
    "dropped_for_rise",
    "float64_reruns",
    "max_V_initial",
    "max_V_final",
    "max_rise",
    "max_rise_relative",
    "max_rise_from_start",
    "rise_tol",
    "paths_with_rise",
    "t_settled_max",
    "t_settled_median",
    "decrease_condition",
    "nfe",
    "evaluations",
    "wall_seconds",
}


@pytest.fixture(autouse=True)
def _one_thread():
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


class _Quadratic(Lyapunov):
    """V(x) = |x|^2, attractor at the origin."""

    def __init__(self, dim):
        super().__init__()
        self.dim = dim

    @property
    def attractors(self):
        return torch.zeros(1, self.dim)

    def forward(self, x):
        return (x * x).sum(-1)


def _linear(A):
    f = torch.nn.Linear(A.shape[0], A.shape[0], bias=False, dtype=A.dtype)
    with torch.no_grad():
        f.weight.copy_(A)
    return f.requires_grad_(False)


def _lasa_like(seed=0, alpha=1.0, s=10.0):
    torch.manual_seed(seed)
    config = LasaModelConfig(nominal_hidden=(16, 16), icnn_hidden=(16,), alpha=alpha, eps=1e-4, s=s)
    model = build_lasa_model(config)
    with torch.no_grad():  # a nominal field that does not vanish at the attractor
        model.dynamics.nominal.net[-1].bias.copy_(torch.tensor([2.0, -1.0]))
    return config, model


def test_settle_each_matches_the_closed_form_spiral():
    # V = |x|^2, f = A x with an expanding spiral, eps = 0: where L >= 1/s eq. (4) gives
    # f_hat = (A - (a + alpha/2) I) x, a spiral decaying at alpha/2, so V(t) = V0 exp(-alpha t).
    a, w, alpha, s = 0.5, 3.0, 1.0, 1e6
    A = torch.tensor([[a, -w], [w, a]], dtype=torch.float64)
    dyn = StableDynamics(_linear(A), _Quadratic(2), alpha=alpha, eps=0.0, s=s)
    model = StableNODE(dyn)
    x0 = torch.tensor([[3.0, 0.0], [0.0, -1.0], [2.0, 2.0]], dtype=torch.float64)
    r = settle_each(model, x0, horizon=50.0, rtol=1e-8, atol=1e-10)
    level = 1 / (s * alpha)
    V0 = (x0 * x0).sum(-1)
    t_exact = torch.log(V0 / level) / alpha
    assert r.in_E.all() and r.finite.all() and not r.dropped.any()
    # t_settled is the first accepted step inside, so at most one step late.
    assert torch.all(r.t_settled >= t_exact - 1e-6)
    assert torch.all(r.t_settled <= t_exact + 0.5)
    t = r.t_final.double()
    rot = torch.stack([torch.cos(w * t), torch.sin(w * t)], -1)
    exact = torch.exp(-alpha * t / 2)[:, None] * torch.stack(
        [rot[:, 0] * x0[:, 0] - rot[:, 1] * x0[:, 1], rot[:, 1] * x0[:, 0] + rot[:, 0] * x0[:, 1]],
        -1,
    )
    assert torch.allclose(r.x_final, exact, rtol=1e-5, atol=1e-8)
    assert torch.all(r.max_climb_rel < 0)  # V fell on every step
    assert r.evaluations >= r.nfe > 0


def test_integrate_each_switches_to_the_stiff_solver_and_stays_accurate():
    # L <= 0 everywhere, so f_hat = f = diag(-1, -1000) x: stiff, exact solution known.
    A = torch.diag(torch.tensor([-1.0, -1000.0], dtype=torch.float64))
    dyn = StableDynamics(_linear(A), _Quadratic(2), alpha=1.0, eps=1e-4, s=10.0)
    model = StableNODE(dyn)
    x0 = torch.tensor([[1.0, 1.0], [-2.0, 0.5]], dtype=torch.float64)
    plain = integrate_each(model, x0, 2.0)
    stiff = integrate_each(model, x0, 2.0, stiff=copy.deepcopy(model))
    rates = torch.tensor([1.0, 1000.0], dtype=torch.float64)
    for (t, x), (t_s, x_s) in zip(plain, stiff, strict=True):
        assert abs(float(t[-1]) - 2.0) < 1e-9 and abs(float(t_s[-1]) - 2.0) < 1e-9
        assert torch.allclose(x, x[:1] * torch.exp(-t[:, None] * rates), rtol=1e-6, atol=1e-4)
        # The stiff method is of order 2: ~1e-4 per step, accumulated over its steps.
        exact = x_s[:1] * torch.exp(-t_s[:, None] * rates)
        assert torch.allclose(x_s, exact, rtol=1e-2, atol=1e-4)
        assert len(t_s) < len(t) / 5, (len(t_s), len(t))  # dopri5 is held at h < 3.3e-3


class _Shifted(Lyapunov):
    """V(x - c) of a Lyapunov function V with its attractor at the origin."""

    def __init__(self, base, c):
        super().__init__()
        self.base, self.dim = base, base.dim
        self.register_buffer("c", c)

    @property
    def attractors(self):
        return self.c[None]

    def forward(self, x):
        return self.base(x - self.c)

    def value_and_grad(self, x):
        return self.base.value_and_grad(x - self.c)


class _ShiftedField(torch.nn.Module):
    def __init__(self, f, c):
        super().__init__()
        self.f, self.c = f, c

    def forward(self, x):
        return self.f(x - self.c)


def _translated(model, c):
    dyn = model.dynamics
    V = _Shifted(dyn.lyapunov, c)
    return StableNODE(StableDynamics(_ShiftedField(dyn.nominal, c), V, dyn.alpha, dyn.eps, dyn.s))


def test_error_control_is_the_same_in_a_translated_frame():
    # The same field with its attractor at the origin and at c, far from it (where a flow's
    # psi^-1(0) may land): the per-start solver must take the same steps in both frames, and
    # settle the same starts into E. Relative to |x|, rtol |c| ~ 4e-3 would swamp the motion.
    _, model = _lasa_like()
    model = model.double()
    c = torch.tensor([-12.6, 36.3], dtype=torch.float64)
    here, far = _translated(model, torch.zeros(2, dtype=torch.float64)), _translated(model, c)
    x0 = torch.tensor([[0.3, -0.2], [-0.05, 0.02], [1.0, 1.0]], dtype=torch.float64)
    for (t, x), (t_c, x_c) in zip(
        integrate_each(here, x0, 3.0), integrate_each(far, x0 + c, 3.0), strict=True
    ):
        assert len(t) == len(t_c) > 5
        assert torch.allclose(t, t_c, rtol=1e-9, atol=1e-12)
        assert torch.allclose(x_c - c, x, rtol=0, atol=1e-9)
    a, b = settle_each(here, x0, horizon=50.0), settle_each(far, x0 + c, horizon=50.0)
    assert a.in_E.all() and b.in_E.all()
    assert torch.allclose(a.t_settled, b.t_settled, rtol=1e-6)


def test_pointwise_check_is_tight_on_eq4_and_catches_the_nominal_field():
    _, model = _lasa_like()
    model = model.double()
    x = (torch.rand(2000, 2, dtype=torch.float64) * 2 - 1) * 5
    dec = check_decrease(model, x)
    assert dec["finite"].all() and dec["hard"].sum() > 100
    assert torch.all(dec["excess"][dec["checked"]] <= 1e-12 * dec["scale"][dec["checked"]])
    broken = copy.deepcopy(model)
    broken.dynamics.__class__ = _NominalOnly
    dec = check_decrease(broken, x)
    assert (dec["excess"] > 1e-3 * dec["scale"]).sum() > 100


def test_verify_passes_on_a_small_lasa_style_model_and_reports_every_field():
    _, model = _lasa_like()
    axis = np.linspace(-1.2, 1.2, 5)
    grid = np.stack(np.meshgrid(axis, axis, indexing="ij"), -1).reshape(-1, 2)
    report = verify(model, -np.ones(2), np.ones(2), grid, samples=400, box=5.0, seed=1)
    assert REPORT_KEYS <= set(report), REPORT_KEYS - set(report)
    json.dumps(report, allow_nan=False)
    assert report["pass"], report["verdict"]
    assert report["verdict"].startswith("verify: PASS 425/425 in E (")
    assert report["starts"] == 425 and report["grid_points"] == 25
    assert report["in_E"] + report["near_critical"] == 425
    assert report["in_E_at_start"] < 425  # the check integrated something
    assert report["max_V_final"] <= report["level"] * (1 + 1e-6)
    assert report["max_rise"] == 0.0 and report["nonfinite"] == report["unsettled"] == 0
    dec = report["decrease_condition"]
    assert dec["violations"] == 0 and dec["holds"] == dec["checked"] > 300
    assert dec["max_relative_excess"] < 1e-12
    box = report["latent_box"]
    assert np.all(np.array(box["sample_low"]) >= -5.0) and np.all(np.array(box["sample_high"]) <= 5)
    assert model.dynamics.nominal.net[-1].bias.dtype == torch.float32  # left unchanged


class _Dimple(Lyapunov):
    """V(x) = |x|^2 (1 - 0.9 exp(-|x - m|^2 / 0.7^2)): zero only at 0, with a spurious local
    minimum near m (a point of X_c)."""

    def __init__(self):
        super().__init__()
        self.dim = 2
        self.register_buffer("m", torch.tensor([3.0, 0.0]))

    @property
    def attractors(self):
        return torch.zeros(1, 2, dtype=self.m.dtype)

    def forward(self, x):
        bump = torch.exp(-((x - self.m) ** 2).sum(-1) / 0.7**2)
        return (x**2).sum(-1) * (1 - 0.9 * bump)


class _Zero(torch.nn.Module):
    def forward(self, x):
        return torch.zeros_like(x)


def test_ending_at_a_critical_point_is_reported_not_a_violation():
    model = StableNODE(StableDynamics(_Zero(), _Dimple(), alpha=1.0, eps=0.1, s=100.0))
    low, high = np.array([2.9, -0.1]), np.array([3.1, 0.1])
    report = verify(model, low, high, samples=100, box=1.0, horizon=30.0)
    assert report["pass"], report["verdict"]
    assert report["near_critical"] == 100 and report["in_E"] == 0
    assert "100 near critical points" in report["verdict"]
    (point,) = report["critical_points"]  # one spurious minimum, near m
    assert point["count"] == 100 and np.linalg.norm(np.array(point["latent"]) - [3, 0]) < 0.1
    assert point["V"] > report["level"]


class _NominalOnly(StableDynamics):
    """The field without the corrective term: f_hat = f."""

    def forward(self, t, x):
        self.nfe += 1
        return self.nominal(x)


def _save_lasa(path, model, config):
    save_checkpoint(
        path,
        "lasa",
        model_config=config.to_dict(),
        state_dict=model.state_dict(),
        latent_range={"low": [-1.0, -1.0], "high": [1.0, 1.0]},
    )


def test_a_model_without_the_corrective_term_fails_with_exit_status_1(
    tmp_path, monkeypatch, capsys
):
    config, model = _lasa_like()
    with torch.no_grad():  # f(x) ~ 3 tanh(x): pushes every state away from the attractor
        net = model.dynamics.nominal.net
        for layer in net[::2]:
            layer.weight.zero_()
            layer.bias.zero_()
        net[0].weight[:2].copy_(torch.eye(2))
        net[2].weight.copy_(torch.eye(16))
        net[4].weight[:, :2].copy_(3 * torch.eye(2))
    _save_lasa(tmp_path / "model.pt", model, config)
    monkeypatch.setattr(StableDynamics, "forward", _NominalOnly.forward)
    args = ["verify", "--checkpoint", str(tmp_path / "model.pt"), "--samples", "200"]
    rc = main([*args, "--grid", "4", "--horizon", "20", "--no-progress"])
    assert rc == 1
    verdict = capsys.readouterr().out.strip().splitlines()[-1]
    assert verdict.startswith("verify: FAIL")
    report = json.loads((tmp_path / "verify.json").read_text())
    assert not report["pass"]
    assert report["paths_with_rise"] > 100 and report["max_rise_relative"] > 1e-3
    assert report["decrease_condition"]["violations"] > 100
    assert any("rose" in v for v in report["violations"])


def test_lift_checkpoint_through_the_command(tmp_path, capsys):
    torch.manual_seed(0)
    config = LiftModelConfig(
        nominal_hidden=(16,), icnn_hidden=(8,), flow_hidden=(8,), channels=(4, 4, 4, 4)
    )
    norm = OutputNormalization((0.0, 0.0, 0.82), 0.1, 1.0, 40.0)
    model = build_lift_model(config, norm)
    save_checkpoint(
        tmp_path / "model.pt",
        "lift",
        model_config=config.to_dict(),
        state_dict=model.state_dict(),
        normalization=norm.to_dict(),
    )
    out = tmp_path / "report"
    args = ["verify", "--checkpoint", str(tmp_path / "model.pt"), "--samples", "200"]
    rc = main([*args, "--grid", "3", "--out", str(out), "--no-progress"])
    verdict = capsys.readouterr().out.strip().splitlines()[-1]
    assert rc == 0, verdict
    report = json.loads((out / "verify.json").read_text())
    assert report["kind"] == "lift" and report["dim"] == 6 and report["starts"] == 227
    assert report["verdict"] == verdict and verdict.startswith("verify: PASS")
    assert "flow inverse" in report["latent_box"]["source"]  # no latent_range in this file
    png = (out / "verify.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 20_000


@pytest.mark.parametrize(("variant", "level"), [("default", 2.5e-5), ("paper", 1 / (20.0 * 1e-3))])
def test_demo_writes_a_lasa_checkpoint_that_verifies(tmp_path, capsys, variant, level):
    args = ["demo", "--shape", "Sine", "--steps", "2", "--points", "20", "--no-progress"]
    assert main([*args, "--variant", variant, "--out", str(tmp_path)]) == 0
    args = ["verify", "--checkpoint", str(tmp_path / "model.pt"), "--samples", "300"]
    rc = main([*args, "--no-progress"])
    assert rc == 0, capsys.readouterr().out
    report = json.loads((tmp_path / "verify.json").read_text())
    assert report["kind"] == "lasa" and report["latent_box"]["source"] == "checkpoint latent_range"
    assert report["pass"] and report["starts"] == 300 + 30 * 30
    assert math.isclose(report["level"], level)  # 1 / (s alpha) of the recipe
    assert (tmp_path / "verify.png").exists()


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--samples", "0"], "--samples"),
        (["--box", "0"], "--box"),
        (["--box", "-2"], "--box"),
        (["--grid", "1"], "--grid"),
        (["--horizon", "0"], "--horizon"),
    ],
)
def test_bad_values_are_errors_with_exit_status_2(tmp_path, capsys, extra, message):
    config, model = _lasa_like()
    _save_lasa(tmp_path / "model.pt", model, config)
    rc = main(["verify", "--checkpoint", str(tmp_path / "model.pt"), *extra, "--no-progress"])
    assert rc == 2
    assert message in capsys.readouterr().err


def test_missing_checkpoint_is_exit_status_2(tmp_path, capsys):
    assert main(["verify", "--checkpoint", str(tmp_path / "nope.pt")]) == 2
    assert "nope.pt" in capsys.readouterr().err


def test_library_call_rejects_bad_arguments():
    _, model = _lasa_like()
    with pytest.raises(ValueError, match="--samples"):
        verify(model, -np.ones(2), np.ones(2), samples=0)
    with pytest.raises(ValueError, match="--box"):
        verify(model, -np.ones(2), np.ones(2), box=float("nan"))
    with pytest.raises(ValueError, match="shape"):
        verify(model, -np.ones(3), np.ones(3))
