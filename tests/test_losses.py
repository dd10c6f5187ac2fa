import numpy as np
import pytest
import torch

from stablenode_policy.losses import average_hausdorff, initial_point_loss, trajectory_loss

pytestmark = pytest.mark.usefixtures("float64")


def _brute_force(a, b):
    """Eq. (8) with two plain loops, in NumPy."""

    def directed(p, q):
        total = 0.0
        for x in p:
            total += min(np.sqrt(((x - y) ** 2).sum()) for y in q)
        return total / len(p)

    return directed(a, b) + directed(b, a)


def test_matches_brute_force():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(3, 17, 3)), rng.normal(size=(3, 11, 3))
    got = average_hausdorff(torch.from_numpy(a), torch.from_numpy(b)).numpy()
    want = [_brute_force(a[i], b[i]) for i in range(3)]
    np.testing.assert_allclose(got, want, rtol=1e-12)


def test_masks_equal_slicing():
    rng = np.random.default_rng(1)
    a, b = (
        torch.from_numpy(rng.normal(size=(2, 20, 2))),
        torch.from_numpy(rng.normal(size=(2, 15, 2))),
    )
    n, m = [20, 12], [9, 15]
    pm = torch.arange(20)[None] < torch.tensor(n)[:, None]
    tm = torch.arange(15)[None] < torch.tensor(m)[:, None]
    got = average_hausdorff(a, b, pm, tm)
    for i in range(2):
        want = _brute_force(a[i, : n[i]].numpy(), b[i, : m[i]].numpy())
        assert abs(got[i].item() - want) < 1e-12


def test_zero_symmetric_and_rate_invariant():
    rng = np.random.default_rng(2)
    a, b = (
        torch.from_numpy(rng.normal(size=(4, 30, 2))),
        torch.from_numpy(rng.normal(size=(4, 25, 2))),
    )
    assert torch.all(average_hausdorff(a, a) == 0)
    assert torch.allclose(average_hausdorff(a, b), average_hausdorff(b, a))

    # One curve sampled at 1000 points and at 137, with a different timing: every point of
    # one set lies within half the other's largest chord of it, which bounds the loss.
    def curve(s):
        return torch.stack([torch.sin(3 * s), s**2], -1)[None]

    def half_gap(c):
        return (c[0, 1:] - c[0, :-1]).norm(dim=-1).max().item() / 2

    fine = curve(torch.linspace(0, 1, 1000))
    coarse = curve(torch.linspace(0, 1, 137) ** 2)
    d_same = average_hausdorff(fine, coarse).item()
    assert d_same <= half_gap(fine) + half_gap(coarse)
    assert d_same < 0.05 * average_hausdorff(fine, fine + torch.tensor([0.0, 0.2])).item()


def test_differentiable_even_where_points_coincide():
    torch.manual_seed(4)
    a = torch.randn(2, 10, 3, requires_grad=True)
    b = torch.cat([a.detach()[:, :5], torch.randn(2, 4, 3)], dim=1)
    loss = average_hausdorff(a, b).sum()
    (g,) = torch.autograd.grad(loss, a)
    assert torch.isfinite(g).all() and g.abs().sum() > 0
    assert torch.autograd.gradcheck(
        lambda p: average_hausdorff(p, b + 0.3), (a.detach().clone().requires_grad_(),)
    )


def test_trajectory_loss_is_eq10():
    z, zd = torch.randn(3, 25, 6), torch.randn(3, 40, 6)
    want = (average_hausdorff(z, zd) + 15.0 * ((z[:, 0] - zd[:, 0]) ** 2).sum(-1)).mean()
    assert torch.allclose(trajectory_loss(z, zd, k=15.0), want)
    assert torch.allclose(
        initial_point_loss(z[:, 0], zd[:, 0]), ((z[:, 0] - zd[:, 0]) ** 2).sum(-1)
    )


def test_bad_inputs():
    with pytest.raises(ValueError, match="pred"):
        average_hausdorff(torch.zeros(3, 2), torch.zeros(1, 3, 2))
    with pytest.raises(ValueError, match="share B and d"):
        average_hausdorff(torch.zeros(1, 3, 2), torch.zeros(1, 3, 3))
    with pytest.raises(ValueError, match="non-empty"):
        average_hausdorff(torch.zeros(1, 0, 2), torch.zeros(1, 3, 2))
    with pytest.raises(ValueError, match="target_mask"):
        average_hausdorff(torch.zeros(1, 3, 2), torch.zeros(1, 3, 2), target_mask=torch.ones(1, 2))
    with pytest.raises(ValueError, match="empty"):
        average_hausdorff(
            torch.zeros(1, 3, 2), torch.zeros(1, 3, 2), target_mask=torch.zeros(1, 3, dtype=bool)
        )


def test_mse_trajectory_loss_is_the_time_aligned_mean_squared_error():
    from stablenode_policy.losses import mse_trajectory_loss

    rng = np.random.default_rng(1)
    a, b = rng.normal(size=(3, 9, 2)), rng.normal(size=(3, 9, 2))
    got = mse_trajectory_loss(torch.from_numpy(a), torch.from_numpy(b)).item()
    np.testing.assert_allclose(got, ((a - b) ** 2).sum(-1).mean(), rtol=1e-12)
    # Time-aligned: reversing one trajectory changes the MSE (but not the Hausdorff distance).
    rev = torch.from_numpy(a[:, ::-1].copy())
    assert mse_trajectory_loss(rev, torch.from_numpy(b)).item() != pytest.approx(got)
    mask = torch.zeros(3, 9, dtype=torch.bool)
    mask[:, :4] = True
    masked = mse_trajectory_loss(torch.from_numpy(a), torch.from_numpy(b), demo_mask=mask).item()
    np.testing.assert_allclose(masked, ((a - b)[:, :4] ** 2).sum(-1).mean(), rtol=1e-12)
    with pytest.raises(ValueError, match="same shape"):
        mse_trajectory_loss(torch.zeros(1, 5, 2), torch.zeros(1, 6, 2))


def test_end_point_term_uses_each_demos_last_valid_sample():
    torch.manual_seed(0)
    z, demo = torch.randn(3, 5, 2), torch.randn(3, 4, 2)
    mask = torch.ones(3, 4, dtype=torch.bool)
    mask[1, 2:] = False  # demo 1 has two valid samples
    base = trajectory_loss(z, demo, demo_mask=mask)
    ends = torch.stack([demo[0, -1], demo[1, 1], demo[2, -1]])
    expected = base + 2.0 * ((z[:, -1] - ends) ** 2).sum(-1).mean()
    torch.testing.assert_close(trajectory_loss(z, demo, demo_mask=mask, k_end=2.0), expected)
    unmasked = trajectory_loss(z, demo) + 2.0 * ((z[:, -1] - demo[:, -1]) ** 2).sum(-1).mean()
    torch.testing.assert_close(trajectory_loss(z, demo, k_end=2.0), unmasked)
