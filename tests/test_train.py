import dataclasses

import pytest
import torch

from stablenode_policy import MLP, ConvexLyapunov, StableDynamics, StableNODE
from stablenode_policy.train import TrainConfig, fit, learning_rate, shooting_windows


def _model() -> StableNODE:
    torch.manual_seed(0)
    dyn = StableDynamics(MLP(2, 2, (16,)), ConvexLyapunov(2, torch.zeros(2), (16,)))
    return StableNODE(dyn, method="euler")


def test_loss_option_is_checked():
    assert TrainConfig().loss == "ahd"
    with pytest.raises(ValueError, match="loss must be one of"):
        TrainConfig(loss="l1")
    # an end-point weight the mse loss would ignore is refused, not dropped
    with pytest.raises(ValueError, match="k_end=2.0 with loss='mse'"):
        TrainConfig(loss="mse", k_end=2.0)
    assert TrainConfig(loss="ahd", k_end=2.0).k_end == 2.0


def test_cosine_learning_rate_falls_from_lr_to_lr_end_and_resumes_exactly():
    config = TrainConfig(steps=11, lr=1e-2, lr_end=1e-4)
    rates = [learning_rate(config, k) for k in range(11)]
    assert rates[0] == pytest.approx(1e-2) and rates[-1] == pytest.approx(1e-4)
    assert rates[5] == pytest.approx((1e-2 + 1e-4) / 2)  # half way down the half cosine
    assert all(a > b for a, b in zip(rates, rates[1:], strict=False))
    assert learning_rate(dataclasses.replace(config, lr_end=None), 7) == 1e-2
    with pytest.raises(ValueError, match="lr_end"):
        TrainConfig(lr_end=0.0)
    # The rate is a function of the step alone: stopped after 4 steps and resumed, a run ends
    # where the uninterrupted one does.
    t = torch.linspace(0, 1, 6)
    x0 = torch.tensor([[0.8, -0.5], [-0.6, 0.7]])
    demos = x0[:, None, :] * torch.exp(-2 * t)[None, :, None]
    whole = _model()
    opt = torch.optim.Adam(whole.parameters(), lr=config.lr)
    fit(whole, x0, demos, t, config, progress=False, optimizer=opt)
    assert opt.param_groups[0]["lr"] == pytest.approx(1e-4)

    class Stop(Exception):
        pass

    def stop(step, loss):
        if step == 3:
            raise Stop

    parts = _model()
    opt = torch.optim.Adam(parts.parameters(), lr=config.lr)
    with pytest.raises(Stop):
        fit(parts, x0, demos, t, config, progress=False, optimizer=opt, on_step=stop)
    fit(parts, x0, demos, t, config, progress=False, optimizer=opt, start_step=4)
    for a, b in zip(whole.parameters(), parts.parameters(), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_mse_loss_needs_demos_at_the_output_times():
    demos = torch.zeros(2, 5, 2)
    with pytest.raises(ValueError, match="time-aligned"):
        fit(_model(), demos[:, 0], demos, torch.linspace(0, 1, 6), TrainConfig(loss="mse"))


def test_mse_training_reduces_the_time_aligned_error():
    t = torch.linspace(0, 1, 20)
    x0 = torch.tensor([[0.8, -0.5], [-0.6, 0.7]])
    demos = x0[:, None, :] * torch.exp(-3 * t)[None, :, None]  # dx/dt = -3x
    losses = fit(_model(), x0, demos, t, TrainConfig(steps=60, lr=1e-2, loss="mse"), progress=False)
    assert losses[-1] < 0.3 * losses[0]


def test_shooting_windows_start_at_every_sample_and_hold_the_end():
    demos = torch.arange(2 * 6 * 2, dtype=torch.float32).view(2, 6, 2)
    starts, targets = shooting_windows(demos, window=3, stride=2, hold=2)
    assert starts.shape == (2 * 8, 2) and targets.shape == (2 * 8, 4, 2)
    torch.testing.assert_close(targets[:, 0], starts)
    for k in range(2):
        padded = torch.cat([demos[k], demos[k, -1:].expand(2 + 3 * 2, 2)])
        for i in range(8):  # 6 samples and 2 windows that start at the end point
            want = padded[[i, i + 2, i + 4, i + 6]]
            torch.testing.assert_close(targets[8 * k + i], want)
    # the last windows of each demo rest at its end point
    assert (targets[7] == demos[0, -1]).all() and (targets[15] == demos[1, -1]).all()


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [({"window": 0}, "window"), ({"stride": 0}, "stride"), ({"hold": -1}, "hold")],
)
def test_shooting_windows_rejects_bad_sizes(kwargs, match):
    args = {"window": 2, "stride": 1, "hold": 0} | kwargs
    with pytest.raises(ValueError, match=match):
        shooting_windows(torch.zeros(1, 4, 2), **args)
    with pytest.raises(ValueError, match="demos"):
        shooting_windows(torch.zeros(4, 2), 2)


def test_windowed_training_learns_the_field_that_whole_solves_follow():
    """Short solves from every sample of dx/dt = -3x teach a field whose long solve from the
    first point follows the demo it never solved in one piece."""
    t = torch.linspace(0, 1, 41)
    x0 = torch.tensor([[0.8, -0.5], [-0.6, 0.7]])
    demos = x0[:, None, :] * torch.exp(-3 * t)[None, :, None]
    model = _model()
    model.solver = dataclasses.replace(model.solver, step_size=float(t[1] - t[0]))
    starts, targets = shooting_windows(demos, window=4, stride=1, hold=5)
    tw = (t[1] - t[0]) * torch.arange(5)
    before = (model(x0, t).detach() - demos).norm(dim=-1).max()
    fit(model, starts, targets, tw, TrainConfig(steps=150, lr=1e-2, loss="mse"), progress=False)
    with torch.no_grad():
        after = (model(x0, t) - demos).norm(dim=-1).max()
    assert after < 0.25 * before and after < 0.1
