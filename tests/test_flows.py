import pytest
import torch

from stablenode_policy.flows import AffineCoupling, CouplingFlow

pytestmark = pytest.mark.usefixtures("float64")


def _randomized(flow, seed=0, scale=0.15):
    torch.manual_seed(seed)
    with torch.no_grad():
        for p in flow.parameters():
            p.normal_(0, scale)
    return flow


@pytest.mark.parametrize("dim", [2, 3, 5, 6, 7])
@pytest.mark.parametrize("n_layers", [1, 3, 4])
def test_inverse_of_forward_is_identity(dim, n_layers):
    flow = _randomized(CouplingFlow(dim, n_layers))
    x = 3 * torch.randn(500, dim)
    z = flow(x)
    assert (z - x).abs().max() > 1e-2  # a genuine transformation, not the identity
    assert torch.allclose(flow.inverse(z), x, atol=1e-10, rtol=0)
    assert torch.allclose(flow(flow.inverse(x)), x, atol=1e-10, rtol=0)


@pytest.mark.parametrize("dim", [2, 3, 6])
def test_every_coordinate_is_transformed(dim):
    flow = _randomized(CouplingFlow(dim, 2))
    x = torch.randn(200, dim)
    assert torch.all((flow(x) - x).abs().max(0).values > 1e-3)


def test_new_flow_is_identity():
    flow = CouplingFlow(6)
    x = torch.randn(10, 6)
    assert torch.equal(flow(x), x) and torch.equal(flow.inverse(x), x)


def test_coupling_layer_is_eq6():
    layer = _randomized(AffineCoupling(5), seed=1)
    x = torch.randn(20, 5)
    xa, xb = x[:, :2], x[:, 2:]  # floor(5/2) = 2 condition, ceil = 3 transformed
    log_s, t = layer.net(xa).split([3, 3], dim=-1)
    expected = torch.cat([xa, xb * torch.exp(log_s) + t], dim=-1)
    assert torch.allclose(layer(x), expected)
    swapped = _randomized(AffineCoupling(5, swap=True), seed=2)
    z = swapped(x)
    assert torch.equal(z[:, 2:], x[:, 2:])  # the other half conditions in the next layer


@pytest.mark.parametrize("dim", [2, 3, 6])
def test_log_det_matches_autograd_jacobian(dim):
    flow = _randomized(CouplingFlow(dim, 3), seed=3)
    x = torch.randn(8, dim)
    for i in range(8):
        J = torch.autograd.functional.jacobian(lambda v: flow(v[None])[0], x[i])
        assert torch.allclose(
            flow.log_abs_det_jacobian(x[i : i + 1])[0], torch.linalg.slogdet(J)[1]
        )


def test_shapes_with_leading_dimensions():
    flow = _randomized(CouplingFlow(4))
    x = torch.randn(3, 7, 4)
    assert flow(x).shape == (3, 7, 4)
    assert torch.allclose(flow.inverse(flow(x)), x, atol=1e-10)


def test_bad_arguments():
    with pytest.raises(ValueError, match="dim >= 2"):
        CouplingFlow(1)
    with pytest.raises(ValueError, match="n_layers"):
        CouplingFlow(4, n_layers=0)
    with pytest.raises(ValueError, match="hidden"):
        CouplingFlow(4, hidden=())
    with pytest.raises(ValueError, match=r"\(\*, 4\)"):
        CouplingFlow(4)(torch.zeros(2, 3))
