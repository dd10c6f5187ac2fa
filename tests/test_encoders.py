import numpy as np
import pytest
import torch

from stablenode_policy.encoders import ConvEncoder, images_to_tensor


def test_output_shape_and_batch_independence():
    torch.manual_seed(0)
    enc = ConvEncoder(6)
    y = torch.rand(4, 3, 84, 84)
    x = enc(y)
    assert x.shape == (4, 6)
    assert torch.allclose(enc(y[2:3]), x[2:3], atol=1e-6)


def test_images_to_tensor_layout():
    img = np.zeros((2, 84, 84, 3), dtype=np.uint8)
    img[1, 10, 20, 0] = 255  # one red pixel in the second image, row 10, column 20
    t = images_to_tensor(img)
    assert t.shape == (2, 3, 84, 84) and t.dtype == torch.get_default_dtype()
    assert t[1, 0, 10, 20] == 1.0 and t.sum() == 1.0
    assert images_to_tensor(img[0]).shape == (1, 3, 84, 84)


@pytest.mark.parametrize(
    "y, match",
    [
        (torch.rand(2, 84, 84, 3), r"\(B, 3, 84, 84\)"),
        (torch.rand(3, 84, 84), r"\(B, 3, 84, 84\)"),
        (torch.rand(1, 3, 64, 64), r"got shape \(1, 3, 64, 64\)"),
        (torch.randint(0, 255, (1, 3, 84, 84), dtype=torch.uint8), "images_to_tensor"),
        (
            torch.full((1, 3, 84, 84), 0.5).index_put_(
                (torch.tensor([0]),) * 4, torch.tensor(200.0)
            ),
            r"got values in \[0\.5, 200\]",
        ),
    ],
)
def test_bad_images_name_the_expected_shape(y, match):
    with pytest.raises(ValueError, match=match):
        ConvEncoder(6)(y)


def test_bad_conversions_and_arguments():
    with pytest.raises(ValueError, match="uint8"):
        images_to_tensor(np.zeros((84, 84, 3), dtype=np.float32))
    with pytest.raises(ValueError, match=r"\(H, W, 3\)"):
        images_to_tensor(np.zeros((84, 84), dtype=np.uint8))
    with pytest.raises(ValueError, match="latent_dim"):
        ConvEncoder(0)
    with pytest.raises(TypeError, match="tensor"):
        ConvEncoder(6)(np.zeros((1, 3, 84, 84)))
