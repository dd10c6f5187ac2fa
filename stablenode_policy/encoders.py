r"""Input map :math:`\phi_\theta`: a 4-layer CNN from an RGB frame to the latent state ``x0``.

Two heads read the last feature map. ``"linear"`` (the plain reading of the paper's "4 layer
convolutional input network") flattens it into a linear layer. ``"keypoints"`` is a spatial
soft-argmax (Levine et al. 2016): each channel ``c`` becomes a probability map
:math:`p_c = \mathrm{softmax}(h_c / T)` over pixels and contributes its expected image
coordinates :math:`(\sum p_c u, \sum p_c v) \in [-1, 1]^2`; a linear layer maps the ``2C``
coordinates to ``x0``. Coordinates of an object move linearly with the object, so a few
frames pin down the map from image position to ``x0``; keep early strides at 1 so the map has
the resolution to see a few pixels of motion.

References:
    Sochopoulos, Gienger and Vijayakumar. Learning Deep Dynamical Systems using Stable Neural
    ODEs (section "Image-to-trajectory generation": "a 4 layer convolutional input network").
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor, nn

from .checks import check_int, check_number

__all__ = ["ConvEncoder", "ENCODER_HEADS", "images_to_tensor"]

ENCODER_HEADS = ("linear", "keypoints")


def images_to_tensor(images: np.ndarray | Tensor, dtype: torch.dtype | None = None) -> Tensor:
    """Convert uint8 HWC images to the float CHW tensor :class:`ConvEncoder` takes.

    Arguments:
        images: uint8 array or tensor with shape ``(H, W, 3)`` or ``(B, H, W, 3)``, values 0-255
            (robomimic's ``obs/agentview_image`` layout, upright).
        dtype: float dtype of the result (default: torch's default dtype).

    Returns:
        Tensor with shape ``(B, 3, H, W)``, values in ``[0, 1]``.

    Example:
        >>> import numpy as np
        >>> from stablenode_policy import images_to_tensor
        >>> images_to_tensor(np.zeros((5, 84, 84, 3), np.uint8)).shape  # HWC uint8 -> NCHW float
        torch.Size([5, 3, 84, 84])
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
    r"""Four convolutions (3x3, ReLU), then a head to :math:`\mathbb{R}^n` (module docstring).

    Input ``(B, 3, H, W)`` float in ``[0, 1]`` with ``H = W = image_size``; output ``(B, n)``.
    For uint8 ``(B, H, W, 3)`` frames use :func:`images_to_tensor` first.

    Arguments:
        latent_dim: :math:`n`, the dimension of the latent state ``x0``.
        image_size: side of the square input image (84 in the paper).
        channels: output channels of the four convolutions.
        strides: strides of the four convolutions.
        head: ``"linear"`` or ``"keypoints"``.
        input_scale: the convolutions see ``(y - input_mean) * input_scale``. ``input_mean``
            is a ``(3, H, W)`` buffer, zero until :meth:`set_input_mean` stores a mean image
            (saved with the weights). Subtracting the training frames' mean image leaves what
            differs between scenes (the cube, the arm's start pose) on a zero background.

    Example:
        >>> import torch
        >>> from stablenode_policy import ConvEncoder
        >>> ConvEncoder(latent_dim=7)(torch.zeros(2, 3, 84, 84)).shape
        torch.Size([2, 7])
    """

    def __init__(
        self,
        latent_dim: int,
        image_size: int = 84,
        channels: tuple[int, ...] = (32, 32, 64, 64),
        strides: tuple[int, ...] = (2, 2, 2, 2),
        head: str = "linear",
        input_scale: float = 1.0,
    ) -> None:
        super().__init__()
        check_int("latent_dim", latent_dim, 1)
        check_int("image_size", image_size, 1)
        if len(channels) != 4:
            raise ValueError(f"channels must list 4 conv widths, got {channels!r}")
        if len(strides) != 4 or any(isinstance(v, bool) or v not in (1, 2) for v in strides):
            raise ValueError(f"strides must list 4 strides of 1 or 2, got {strides!r}")
        if head not in ENCODER_HEADS:
            raise ValueError(f"head must be one of {ENCODER_HEADS}, got {head!r}")
        self.latent_dim, self.image_size, self.head_kind = latent_dim, image_size, head
        layers: list[nn.Module] = []
        c_in, side = 3, image_size
        for c_out, stride in zip(channels, strides, strict=True):
            layers += [nn.Conv2d(c_in, c_out, kernel_size=3, stride=stride), nn.ReLU()]
            c_in, side = c_out, (side - 3) // stride + 1
            if side < 1:
                raise ValueError(f"image_size {image_size} is too small for strides {strides}")
        self.conv = nn.Sequential(*layers)
        self.input_scale = check_number("input_scale", input_scale, 0, strict=True)
        self.register_buffer("input_mean", torch.zeros(3, image_size, image_size))
        if head == "linear":
            self.head = nn.Linear(c_in * side * side, latent_dim)
        else:
            self.log_temperature = nn.Parameter(torch.zeros(()))
            self.head = nn.Linear(2 * c_in, latent_dim)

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
        h = self.conv((y - self.input_mean) * self.input_scale)
        if self.head_kind == "linear":
            return self.head(h.flatten(1))
        return self.head(self.keypoints(h))

    def set_input_mean(self, images: Tensor) -> None:
        """Stores the mean of ``images`` ``(B, 3, H, W)`` (in ``[0, 1]``) as ``input_mean``."""
        if images.ndim != 4 or tuple(images.shape[1:]) != tuple(self.input_mean.shape):
            raise ValueError(
                f"images must have shape (B, {', '.join(map(str, self.input_mean.shape))}), "
                f"got {tuple(images.shape)}"
            )
        self.input_mean.copy_(images.mean(0))

    def keypoints(self, h: Tensor) -> Tensor:
        """Expected (u, v) image coordinates of each channel of feature maps ``h`` ``(B, C, S,
        S)``, shape ``(B, 2C)`` in ``[-1, 1]`` (u along columns, v along rows)."""
        b, c, side, _ = h.shape
        p = torch.softmax(h.flatten(2) / self.log_temperature.exp(), dim=-1).view(b, c, side, side)
        grid = torch.linspace(-1.0, 1.0, side, dtype=h.dtype, device=h.device)
        u = (p.sum(2) * grid).sum(-1)  # marginal over rows, then columns
        v = (p.sum(3) * grid).sum(-1)
        return torch.cat([u, v], dim=1)
