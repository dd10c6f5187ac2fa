import numpy as np
import pytest
import torch

from stablenode_policy.baselines import (
    EuclideanizingFlow,
    RandomFourierFeatures,
    build_dsd,
    finite_difference_velocities,
    fit_dsd,
    fit_ef,
)
from stablenode_policy.integrators import odeint
from stablenode_policy.train import TrainConfig


def _random_ef(seed: int = 0, n_layers: int = 4) -> EuclideanizingFlow:
    """An EF with non-trivial weights (a new one is the identity map)."""
    torch.manual_seed(seed)
    ef = EuclideanizingFlow(2, n_layers=n_layers, n_features=20, lengthscale=1.0)
    with torch.no_grad():
        for layer in ef.psi.layers:
            layer.net.linear.weight.normal_(0, 0.03)
            layer.net.linear.bias.normal_(0, 0.1)
        ef.log_rate.fill_(0.3)
    return ef


# --- Deep Stable Dynamics ---


def test_dsd_is_stablenode_with_eps_zero_and_euler():
    model = build_dsd(2, step_size=0.05)
    assert model.dynamics.eps == 0.0
    assert model.solver.method == "euler" and model.solver.step_size == 0.05
    assert torch.equal(model.dynamics.lyapunov.attractors, torch.zeros(1, 2))


def test_dsd_projection_enforces_the_decrease_condition(float64):
    torch.manual_seed(1)
    dyn = build_dsd(2).dynamics
    T = dyn.terms(4 * torch.randn(500, 2))
    # Kolter and Manek's projection: grad V . f_hat <= -alpha V exactly (eps = 0).
    assert ((T.grad_V * T.f_hat).sum(-1) <= -dyn.alpha * T.V + 1e-9).all()


def test_dsd_training_reduces_the_mse():
    torch.manual_seed(0)
    t = torch.linspace(0, 1, 15)
    x0 = torch.tensor([[0.9, -0.4], [-0.5, 0.8], [0.3, 0.6]])
    demos = x0[:, None, :] * torch.exp(-2 * t)[None, :, None]
    model = build_dsd(2, hidden=(16,), lyapunov_hidden=(16,))
    losses = fit_dsd(model, demos, t, TrainConfig(steps=40, lr=1e-2), progress=False)
    assert losses[-1] < 0.3 * losses[0]


# --- Euclideanizing Flows ---


def test_rff_conditioner_is_fixed_features_then_a_zero_linear_layer():
    torch.manual_seed(0)
    rff = RandomFourierFeatures(1, 4, n_features=4000, lengthscale=0.25)
    assert {n for n, _ in rff.named_parameters()} == {"linear.weight", "linear.bias"}
    assert rff.W.std().item() == pytest.approx(1 / 0.25, rel=0.05)
    assert torch.equal(rff(torch.randn(7, 1)), torch.zeros(7, 4))
    ef = EuclideanizingFlow(2)
    x = torch.randn(5, 2)
    assert torch.equal(ef.psi(x), x)  # a new flow is the identity


def test_ef_flow_round_trip(float64):
    ef = _random_ef()
    x = 3 * torch.randn(100, 2)
    torch.testing.assert_close(ef.psi.inverse(ef.psi(x)), x, rtol=0, atol=1e-10)


def test_ef_field_is_the_pulled_back_linear_system(float64):
    ef = _random_ef()
    x = torch.randn(6, 2)
    got = ef(x)
    for b in range(6):
        J = torch.autograd.functional.jacobian(lambda v: ef.latent(v[None])[0], x[b])
        want = torch.linalg.solve(J, -torch.exp(ef.log_rate) * ef.latent(x[b : b + 1])[0])
        torch.testing.assert_close(got[b], want.detach(), rtol=1e-9, atol=1e-12)


def test_ef_field_is_exactly_zero_at_the_attractor():
    for center in ([0.0, 0.0], [0.3, -0.2]):
        ef = _random_ef()
        ef.x_star.copy_(torch.tensor(center))
        assert torch.equal(ef(torch.tensor([center])), torch.zeros(1, 2))
        assert ef(torch.tensor([[center[0] + 0.1, center[1]]])).abs().sum() > 0


def test_ef_trajectories_from_random_starts_converge(float64):
    ef = _random_ef()
    torch.manual_seed(3)
    x0 = 3 * (2 * torch.rand(32, 2) - 1)
    t = torch.linspace(0, 12, 61)
    with torch.no_grad():
        x = ef.rollout(x0, t, substeps=2)
        exact = ef.exact(x0, t)
    torch.testing.assert_close(x, exact, rtol=0, atol=5e-3)  # RK4 matches the closed form
    assert x[:, -1].norm(dim=-1).max() < 1e-5
    # The latent distance to the attractor decays monotonically (exactly e^{-kt}).
    y = ef.latent(x.reshape(-1, 2)).reshape(32, 61, 2).norm(dim=-1)
    assert (y[:, 1:] <= y[:, :-1] + 1e-9).all()


def test_rk4_is_fourth_order_on_a_linear_system(float64):
    t = torch.linspace(0, 2, 11)
    x0 = torch.tensor([[1.0, 0.0]])
    A = torch.tensor([[0.0, 1.0], [-1.0, -0.2]])

    def err(substeps: int) -> float:
        x = odeint(lambda _, v: v @ A.T, x0, t, "rk4-classic", substeps=substeps)[0, -1]
        return (x - torch.linalg.matrix_exp(2 * A) @ x0[0]).norm().item()

    assert err(1) / err(2) == pytest.approx(16, rel=0.2)


def test_finite_difference_velocities_resample_smooth_and_keep_the_ends():
    times = np.stack([np.linspace(0, 2, 50), np.linspace(0, 4, 50)])
    pos = np.stack([np.stack([3 * t, -t], -1) for t in times])  # constant velocity per demo
    x, v = finite_difference_velocities(pos, times, n=30, smooth_sigma=0.0)
    assert x.shape == v.shape == (2, 30, 2)
    np.testing.assert_allclose(v[0], np.tile([3.0, -1.0], (30, 1)), atol=1e-12)
    xs, _ = finite_difference_velocities(pos, times, n=30, smooth_sigma=2.0)
    np.testing.assert_array_equal(xs[:, [0, -1]], pos[:, [0, -1]])
    with pytest.raises(ValueError):
        finite_difference_velocities(pos, times[:, :10])


def test_ef_training_reduces_the_velocity_loss_on_a_lasa_shape():
    from stablenode_policy.datasets.lasa import load_shape

    shape = load_shape("Angle")
    x, v = finite_difference_velocities(shape.normalized(), shape.times - shape.times[:, :1])
    torch.manual_seed(0)
    ef = EuclideanizingFlow(2, n_layers=4, n_features=50)
    losses = fit_ef(
        ef,
        torch.as_tensor(x.reshape(-1, 2), dtype=torch.float32),
        torch.as_tensor(v.reshape(-1, 2), dtype=torch.float32),
        steps=60,
        lr=3e-3,
        batch_size=256,
        progress=False,
    )
    assert np.mean(losses[-10:]) < 0.5 * np.mean(losses[:10])


@pytest.mark.slow
def test_ef_with_the_benchmark_recipe_does_not_diverge_on_snake():
    """Regression: with a squared-error loss EF's Snake loss jumped from 0.04 to 3e8 at step
    ~150 (a few points of a nearly singular J_psi own the gradient); the original's smooth L1
    loss bounds each point's pull."""
    from stablenode_policy.datasets.lasa import load_shape
    from stablenode_policy.eval.lasa.training import EF_BATCH, EF_SAMPLES, EF_SMOOTH

    shape = load_shape("Snake")
    times = shape.times - shape.times[:, :1]
    x, v = finite_difference_velocities(shape.normalized(), times, EF_SAMPLES, EF_SMOOTH)
    torch.manual_seed(0)
    ef = EuclideanizingFlow(2)
    losses = fit_ef(
        ef,
        torch.as_tensor(x.reshape(-1, 2), dtype=torch.float32),
        torch.as_tensor(v.reshape(-1, 2), dtype=torch.float32),
        steps=170,
        lr=1e-3,
        batch_size=EF_BATCH,
        progress=False,
    )
    assert max(losses) < 1.0 and losses[-1] < 0.2 * losses[0]
    with pytest.raises(ValueError, match="loss must be one of"):
        fit_ef(ef, torch.zeros(4, 2), torch.zeros(4, 2), steps=1, loss="l2")


@pytest.mark.slow
def test_ef_ends_with_the_weights_of_its_lowest_full_loss():
    """With the check every 5 steps, the model ends with the weights that had the lowest loss
    over all points among those after 5, 10, ..., 60 steps: the same as the lowest of 12 runs
    of 5, 10, ..., 60 steps without it (the check draws no random numbers, so each such run is
    a prefix of the checked one). The learning rate is too large, so the loss may climb late
    (it did on one machine: 0.63 at the best against 2855 at the end); the equality holds
    whether it does or not."""

    def trained(steps, keep):
        torch.manual_seed(0)
        x = torch.rand(300, 2) * 2 - 1
        v = -x + 0.3 * torch.sin(3 * x)
        ef = EuclideanizingFlow(2, n_layers=4, n_features=30)
        fit_ef(ef, x, v, steps=steps, lr=0.03, batch_size=64, progress=False, keep_best_every=keep)
        with torch.no_grad():
            return float(torch.nn.functional.smooth_l1_loss(ef(x), v))

    prefixes = [trained(steps, None) for steps in range(5, 61, 5)]
    assert trained(60, 5) == min(prefixes)
    with pytest.raises(ValueError, match="keep_best_every"):
        fit_ef(EuclideanizingFlow(2), torch.zeros(4, 2), torch.zeros(4, 2), 1, keep_best_every=0)


def test_ef_training_that_breaks_down_stops_with_a_warning_and_keeps_the_best_weights():
    # lr 1 without clipping: the first step blows a scale e^{s_k} up until J_psi is singular
    # in float32 at a batch point, or the loss overflows first (which of the two comes first
    # is the CPU's float32 round-off). With the best-weights check, training stops there,
    # warns, and the model keeps the initial weights (the identity flow, so x_dot = -x);
    # without it, the step raises.
    def run(keep):
        torch.manual_seed(0)
        x = torch.rand(300, 2) * 2 - 1
        ef = EuclideanizingFlow(2, n_layers=4, n_features=30)
        v = -x + 0.3 * torch.sin(3 * x)
        kw = dict(steps=50, lr=1.0, batch_size=64, progress=False, grad_clip=None, loss="mse")
        return ef, x, fit_ef(ef, x, v, keep_best_every=keep, **kw)

    stopped = "EF training stopped at step 1 of 50: (J_psi|the loss became inf)"
    with pytest.warns(RuntimeWarning, match=stopped):
        ef, x, losses = run(5)
    assert len(losses) == 1
    with torch.no_grad():
        assert torch.allclose(ef(x), -x, atol=1e-6)
    with pytest.raises(FloatingPointError, match="broke down at step 1"):
        run(None)
