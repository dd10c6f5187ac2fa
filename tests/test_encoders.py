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


@pytest.mark.parametrize("head", ["linear", "keypoints"])
def test_input_mean_and_scale_normalize_what_the_convolutions_see(head):
    """With a stored mean image and a scale, the encoder reads (y - mean) * scale: the same
    output as an encoder with neither, fed that image; the mean is saved with the weights."""
    torch.manual_seed(0)
    # frames whose mean is 0.3 everywhere; inputs in [0.32, 0.68], so (y - mean) * 2.5 lies
    # in [0.05, 0.95], an image the plain encoder accepts
    frames = 0.3 + 0.1 * torch.tensor([1.0, -1.0]).repeat(4)[:, None, None, None].expand(
        8, 3, 84, 84
    )
    enc = ConvEncoder(6, head=head, input_scale=2.5)
    enc.set_input_mean(frames)
    torch.testing.assert_close(enc.input_mean, torch.full((3, 84, 84), 0.3))
    plain = ConvEncoder(6, head=head)
    plain.load_state_dict({k: v for k, v in enc.state_dict().items() if k != "input_mean"},
                          strict=False)  # fmt: skip
    y = 0.32 + 0.36 * torch.rand(3, 3, 84, 84)
    torch.testing.assert_close(enc(y), plain((y - 0.3) * 2.5))
    assert not torch.equal(enc(y), plain(y))  # the normalization does something
    restored = ConvEncoder(6, head=head, input_scale=2.5)
    restored.load_state_dict(enc.state_dict())
    torch.testing.assert_close(restored(y), enc(y), rtol=0, atol=0)
    with pytest.raises(ValueError, match=r"images must have shape \(B, 3, 84, 84\)"):
        enc.set_input_mean(torch.rand(8, 3, 64, 64))
