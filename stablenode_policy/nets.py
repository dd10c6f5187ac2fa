r"""The networks: :class:`MLP`, the nominal field :math:`f_\theta` (paper: "a feedforward
network" for LASA, "nominal MLP" for the picking task), and :class:`ICNN`, the input-convex
network inside every convex Lyapunov candidate.

References:
    Amos, Xu and Kolter. Input Convex Neural Networks. ICML 2017.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .checks import check_int, check_widths

__all__ = ["ICNN", "MLP"]

_ACTIVATIONS = {"tanh": nn.Tanh, "softplus": nn.Softplus, "silu": nn.SiLU, "elu": nn.ELU}


class MLP(nn.Module):
    """Feed-forward network ``(*, n_in) -> (*, n_out)`` with smooth activations.

    Smooth activations keep :math:`f_\\theta`, and so the ODE right-hand side, smooth, which
    adaptive solvers need to take long steps.

    Arguments:
        n_in: input width.
        n_out: output width.
        hidden: hidden layer widths.
        activation: one of ``"tanh"``, ``"softplus"``, ``"silu"``, ``"elu"``.

    Example:
        >>> import torch
        >>> from stablenode_policy import MLP
        >>> MLP(2, 3, hidden=(16,))(torch.zeros(5, 2)).shape
        torch.Size([5, 3])
    """

    def __init__(
        self, n_in: int, n_out: int, hidden: Sequence[int] = (64, 64), activation: str = "tanh"
    ) -> None:
        super().__init__()
        if activation not in _ACTIVATIONS:
            raise ValueError(
                f"activation must be one of {sorted(_ACTIVATIONS)}, got {activation!r}"
            )
        widths = (
            check_int("n_in", n_in, 1),
            *check_widths("hidden", hidden, allow_empty=True),
            check_int("n_out", n_out, 1),
        )
        layers: list[nn.Module] = []
        for w_in, w_out in zip(widths[:-2], widths[1:-1], strict=True):
            layers += [nn.Linear(w_in, w_out), _ACTIVATIONS[activation]()]
        layers.append(nn.Linear(widths[-2], widths[-1]))
        self.net = nn.Sequential(*layers)

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x)


class ICNN(nn.Module):
    r"""Input-convex neural network :math:`g: \mathbb{R}^d \to \mathbb{R}` (Amos et al. 2017).

    .. math::
        h_1 = \sigma(W_0 x + b_0), \quad
        h_{k+1} = \sigma(U_k h_k + W_k x + b_k), \quad
        g(x) = U_K h_K + W_K x + b_K

    with :math:`U_k \ge 0` elementwise and :math:`\sigma` = softplus (convex, non-decreasing and
    smooth, so :math:`\nabla g` is smooth too). Non-negativity is a reparameterization,
    :math:`U_k = \mathrm{softplus}(\tilde U_k)`, so every parameter value is a convex network.

    Arguments:
        dim: input dimension :math:`d`.
        hidden: widths of the hidden layers.
        affine_output: include the output skip :math:`W_K x + b_K`. An affine term cancels in
            a first-order anchored :class:`ConvexLyapunov`, which therefore leaves it out.

    Example:
        >>> import torch
        >>> from stablenode_policy import ICNN
        >>> g = ICNN(2, hidden=(8, 8))
        >>> x, y = torch.randn(2, 100, 2)
        >>> bool((g((x + y) / 2) <= (g(x) + g(y)) / 2 + 1e-6).all())  # convex
        True
    """

    def __init__(
        self, dim: int, hidden: Sequence[int] = (64, 64), affine_output: bool = True
    ) -> None:
        super().__init__()
        self.dim = check_int("dim", dim, 1, type_error=True)
        self.hidden = check_widths("hidden", hidden)
        widths = (*self.hidden, 1)
        # W_k: unconstrained skip connections from the input to every hidden layer.
        self.W = nn.ModuleList(nn.Linear(self.dim, w) for w in self.hidden)
        self.W_out = nn.Linear(self.dim, 1) if affine_output else None
        # U_k: raw hidden-to-hidden weights; softplus keeps them non-negative.
        self.U_raw = nn.ParameterList(
            nn.Parameter(self._init_raw(w_out, w_in))
            for w_in, w_out in zip(widths[:-1], widths[1:], strict=True)
        )

    @staticmethod
    def _init_raw(w_out: int, w_in: int) -> Tensor:
        # softplus(raw) ~ U(0, 2/w_in): non-negative with mean 1/w_in, so activations keep their
        # scale through the depth at initialization.
        u = torch.rand(w_out, w_in) * (2.0 / w_in) + 1e-6
        return torch.log(torch.expm1(u))

    def forward(self, x: Tensor) -> Tensor:
        r"""Evaluate :math:`g(x)`; ``x`` with shape ``(B, d)``, returns shape ``(B,)``."""
        # Index instead of slicing: slicing a ModuleList builds a new container on every call.
        W, U_raw = self.W, self.U_raw
        h = F.softplus(W[0](x))
        for k in range(1, len(W)):
            h = F.softplus(F.linear(h, F.softplus(U_raw[k - 1])) + W[k](x))
        out = F.linear(h, F.softplus(U_raw[len(W) - 1]))
        if self.W_out is not None:
            out = out + self.W_out(x)
        return out.squeeze(-1)

    def value_and_grad(self, x: Tensor) -> tuple[Tensor, Tensor]:
        r""":math:`g(x)` ``(B,)`` and :math:`\nabla g(x)` ``(B, d)`` by one hand-written
        backward pass (the chain rule through the layers; softplus' = sigmoid), a few matrix
        products instead of autograd's graph: what planning calls at every solver step."""
        W, U_raw = self.W, self.U_raw
        U = [F.softplus(u) for u in U_raw]
        pre = [W[0](x)]
        h = F.softplus(pre[0])
        for k in range(1, len(W)):
            pre.append(F.linear(h, U[k - 1]) + W[k](x))
            h = F.softplus(pre[-1])
        out = F.linear(h, U[-1]).squeeze(-1)
        delta = U[-1] * torch.sigmoid(pre[-1])  # d out / d pre_K, (B, w_K)
        grad = delta @ W[-1].weight
        for k in range(len(W) - 1, 0, -1):
            delta = (delta @ U[k - 1]) * torch.sigmoid(pre[k - 1])
            grad = grad + delta @ W[k - 1].weight
        if self.W_out is not None:
            out = out + self.W_out(x).squeeze(-1)
            grad = grad + self.W_out.weight
        return out, grad
