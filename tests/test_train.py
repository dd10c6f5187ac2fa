import pytest
import torch

from stablenode_policy import MLP, ConvexLyapunov, StableDynamics, StableNODE
from stablenode_policy.train import TrainConfig, fit


def _model() -> StableNODE:
    torch.manual_seed(0)
    dyn = StableDynamics(MLP(2, 2, (16,)), ConvexLyapunov(2, torch.zeros(2), (16,)))
    return StableNODE(dyn, method="euler")


def test_loss_option_is_checked():
    assert TrainConfig().loss == "ahd"
    with pytest.raises(ValueError, match="loss must be one of"):
        TrainConfig(loss="l1")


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
