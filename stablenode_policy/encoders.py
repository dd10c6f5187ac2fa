r"""Input map :math:`\phi_\theta`: a 4-layer CNN from an RGB frame to the latent state ``x0``.

References:
    Sochopoulos, Gienger and Vijayakumar. Learning Deep Dynamical Systems using Stable Neural
    ODEs (section "Image-to-trajectory generation": "a 4 layer convolutional input network").
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor, nn

__all__ = ["ConvEncoder", "images_to_tensor"]


def images_to_tensor(images: np.ndarray | Tensor, dtype: torch.dtype | None = None) -> Tensor:
    """Convert uint8 HWC images to the float CHW tensor :class:`ConvEncoder` takes.

    Arguments:
        images: uint8 array or tensor with shape ``(H, W, 3)`` or ``(B, H, W, 3)``, values 0-255
            (robomimic's ``obs/agentview_image`` layout, upright).
        dtype: float dtype of the result (default: torch's default dtype).

    Returns:
        Tensor with shape ``(B, 3, H, W)``, values in ``[0, 1]``.
    """
    x = torch.as_tensor(np.asarray(images) if not isinstance(images, Tensor) else images)
    if x.dtype != torch.uint8:
        raise ValueError(f"images must be uint8 (0-255), got dtype {x.dtype}")
    if x.ndim == 3:
        x = x.unsqueeze(0)
    if x.ndim != 4 or x.shape[-1] != 3:
        raise ValueError(f"images must have shape (H, W, 3) or (B, H, W, 3), got {tuple(x.shape)}")
    return x.permute(0, 3, 1, 2).to(dtype or torch.get_default_dtype()) / 255.0


class ConvEncoder(nn.Module):
    r"""Four convolutions (3x3, stride 2, ReLU), then a linear layer to :math:`\mathbb{R}^n`.

    Input ``(B, 3, H, W)`` float in ``[0, 1]`` with ``H = W = image_size``; output ``(B, n)``.
    For uint8 ``(B, H, W, 3)`` frames use :func:`images_to_tensor` first.

    Arguments:
        latent_dim: :math:`n`, the dimension of the latent state ``x0``.
        image_size: side of the square input image (84 in the paper).
        channels: output channels of the four convolutions.
    """

    def __init__(
        self, latent_dim: int, image_size: int = 84, channels: tuple[int, ...] = (32, 32, 64, 64)
    ) -> None:
        super().__init__()
        for name, v in (("latent_dim", latent_dim), ("image_size", image_size)):
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be a positive int, got {v!r}")
        if len(channels) != 4:
            raise ValueError(f"channels must list 4 conv widths, got {channels!r}")
        if image_size < 16:
            raise ValueError(f"image_size must be >= 16 for four stride-2 convs, got {image_size}")
        self.latent_dim, self.image_size = latent_dim, image_size
        layers: list[nn.Module] = []
        c_in, side = 3, image_size
        for c_out in channels:
            layers += [nn.Conv2d(c_in, c_out, kernel_size=3, stride=2), nn.ReLU()]
            c_in, side = c_out, (side - 3) // 2 + 1
        self.conv = nn.Sequential(*layers)
        self.head = nn.Linear(c_in * side * side, latent_dim)

    def forward(self, y: Tensor) -> Tensor:
        expected = f"(B, 3, {self.image_size}, {self.image_size}) float in [0, 1]"
        if not isinstance(y, Tensor):
            raise TypeError(f"ConvEncoder expects a tensor {expected}, got {type(y).__name__}")
        if y.ndim != 4 or tuple(y.shape[1:]) != (3, self.image_size, self.image_size):
            raise ValueError(f"ConvEncoder expects {expected}, got shape {tuple(y.shape)}")
        if not y.is_floating_point():
            raise ValueError(
                f"ConvEncoder expects {expected}, got dtype {y.dtype}; convert uint8 HWC frames "
                "with stablenode_policy.encoders.images_to_tensor"
            )
        if y.numel() and (y.min() < 0 or y.max() > 1):
            raise ValueError(
                f"ConvEncoder expects {expected}, got values in "
                f"[{y.min().item():g}, {y.max().item():g}]"
            )
        return self.head(self.conv(y).flatten(1))
