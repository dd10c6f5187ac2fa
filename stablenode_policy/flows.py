r"""Output map :math:`\psi_\theta`: a stack of affine coupling layers, eq. (6).

.. math::
    \psi_k(x) = \begin{bmatrix} x^a \\ x^b \odot \exp(s_k(x^a)) + t_k(x^a) \end{bmatrix},
    \qquad
    \psi_k^{-1}(z) = \begin{bmatrix} z^a \\ (z^b - t_k(z^a)) \odot \exp(-s_k(z^a)) \end{bmatrix}

with :math:`x^a` the first :math:`\lfloor d/2 \rfloor` coordinates and :math:`x^b` the other
:math:`\lceil d/2 \rceil`; successive layers swap the roles of the two halves, so every
coordinate is transformed. Each layer, and so the stack, is a diffeomorphism with an exact
closed-form inverse, which is what lets attractors be set in output space:
:math:`X_e = \psi^{-1}(Z_e)`.

The math of the bijection (:class:`AffineCoupling`) is kept apart from the networks that give
:math:`s_k, t_k` (the *conditioner*, any module ``(B, a) -> (B, 2b)``), so a baseline can reuse
the same layer with another conditioner (Euclideanizing Flows uses random Fourier features).

References:
    Dinh, Sohl-Dickstein and Bengio. Density estimation using Real NVP. ICLR 2017.
    Sochopoulos, Gienger and Vijayakumar. Learning Deep Dynamical Systems using Stable Neural
    ODEs, eq. (6).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from torch import Tensor, nn

from .checks import check_int, check_widths

__all__ = ["AffineCoupling", "CouplingFlow", "FlowInverse", "mlp_conditioner"]

Conditioner = Callable[[int, int], nn.Module]


def mlp_conditioner(hidden: Sequence[int] = (64, 64)) -> Conditioner:
    """Factory of tanh MLP conditioners ``(B, n_in) -> (B, n_out)``.

    The last layer starts at zero, so a new flow is exactly the identity; tanh keeps
    :math:`s_k, t_k` bounded, so the flow stays bi-Lipschitz far from the data.

    Example:
        >>> import torch
        >>> from stablenode_policy import AffineCoupling, mlp_conditioner
        >>> make = mlp_conditioner(hidden=(16, 16))
        >>> make(2, 4)(torch.randn(5, 2)).shape  # a conditioner: (B, n_in) -> (B, n_out)
        torch.Size([5, 4])
        >>> layer = AffineCoupling(4, conditioner=make)  # 2 coordinates give [s, t] for 2
        >>> x = torch.randn(5, 4)
        >>> torch.equal(layer(x), x)  # its last layer starts at zero: a new layer is the identity
        True
    """
    widths = check_widths("hidden", hidden)

    def make(n_in: int, n_out: int) -> nn.Module:
        layers: list[nn.Module] = []
        for w_in, w_out in zip((n_in, *widths[:-1]), widths, strict=True):
            layers += [nn.Linear(w_in, w_out), nn.Tanh()]
        last = nn.Linear(widths[-1], n_out)
        nn.init.zeros_(last.weight)
        nn.init.zeros_(last.bias)
        return nn.Sequential(*layers, last)

    return make


class AffineCoupling(nn.Module):
    r"""One affine coupling layer :math:`\psi_k` of eq. (6).

    Arguments:
        dim: dimension :math:`d \ge 2`.
        swap: if ``True`` the last :math:`\lceil d/2 \rceil` coordinates condition and the
            first :math:`\lfloor d/2 \rfloor` are transformed (the "reversed order" layer).
        conditioner: factory ``(n_in, n_out) -> module``; the module returns
            :math:`[s_k, t_k]` concatenated, shape ``(B, 2 n_transformed)``.

    Example:
        >>> import torch
        >>> from stablenode_policy import AffineCoupling
        >>> layer = AffineCoupling(2)
        >>> x = torch.randn(4, 2)
        >>> torch.allclose(layer(x)[:, 0], x[:, 0])  # the first half passes through
        True
    """

    def __init__(self, dim: int, swap: bool = False, conditioner: Conditioner | None = None):
        super().__init__()
        dim = check_int("dim", dim, 2, what="an int with dim >= 2")
        self.dim, self.swap = dim, bool(swap)
        half = dim // 2
        self.n_cond, self.n_tr = (dim - half, half) if swap else (half, dim - half)
        self.net = (conditioner or mlp_conditioner())(self.n_cond, 2 * self.n_tr)

    def _split(self, x: Tensor) -> tuple[Tensor, Tensor]:
        if self.swap:
            x_tr, x_cond = x.split([self.n_tr, self.n_cond], dim=-1)
        else:
            x_cond, x_tr = x.split([self.n_cond, self.n_tr], dim=-1)
        return x_cond, x_tr

    def _join(self, x_cond: Tensor, x_tr: Tensor) -> Tensor:
        return torch.cat([x_tr, x_cond] if self.swap else [x_cond, x_tr], dim=-1)

    def _scale_shift(self, x_cond: Tensor) -> tuple[Tensor, Tensor]:
        log_s, t = self.net(x_cond).split([self.n_tr, self.n_tr], dim=-1)
        return log_s, t

    def forward(self, x: Tensor) -> Tensor:
        x_cond, x_tr = self._split(x)
        log_s, t = self._scale_shift(x_cond)
        return self._join(x_cond, x_tr * torch.exp(log_s) + t)

    def inverse(self, z: Tensor) -> Tensor:
        z_cond, z_tr = self._split(z)
        log_s, t = self._scale_shift(z_cond)
        return self._join(z_cond, (z_tr - t) * torch.exp(-log_s))

    def log_abs_det_jacobian(self, x: Tensor) -> Tensor:
        """:math:`\\log|\\det \\partial\\psi_k/\\partial x|` with shape ``(*,)``."""
        return self._scale_shift(self._split(x)[0])[0].sum(-1)


class CouplingFlow(nn.Module):
    r"""The output map :math:`\psi_\theta = \psi_1 \circ \dots \circ \psi_n` (eq. 6).

    ``forward(x) -> z`` and ``inverse(z) -> x`` act on the last dimension of tensors with shape
    ``(*, d)``; ``inverse`` is exact (closed form), not a numerical solve.

    Arguments:
        dim: dimension :math:`d \ge 2` (odd ``d`` is fine: the halves are floor and ceil).
        n_layers: number of coupling layers, alternating which half conditions.
        hidden: hidden widths of the default MLP conditioner.
        conditioner: a factory ``(n_in, n_out) -> module`` replacing the MLP.

    Example:
        >>> import torch
        >>> from stablenode_policy import CouplingFlow
        >>> psi = CouplingFlow(2, n_layers=3)
        >>> x = torch.randn(10, 2)
        >>> torch.allclose(psi.inverse(psi(x)), x, atol=1e-5)  # exactly invertible (eq. 6)
        True
    """

    def __init__(
        self,
        dim: int,
        n_layers: int = 3,
        hidden: Sequence[int] = (64, 64),
        conditioner: Conditioner | None = None,
    ) -> None:
        super().__init__()
        check_int("n_layers", n_layers, 1)
        make = conditioner or mlp_conditioner(hidden)
        self.dim = dim
        self.layers = nn.ModuleList(
            AffineCoupling(dim, swap=k % 2 == 1, conditioner=make) for k in range(n_layers)
        )

    def _check(self, x: Tensor, who: str) -> None:
        if not isinstance(x, Tensor) or x.ndim < 1 or x.shape[-1] != self.dim:
            shape = tuple(x.shape) if isinstance(x, Tensor) else type(x).__name__
            raise ValueError(f"CouplingFlow.{who} expects shape (*, {self.dim}), got {shape}")

    def forward(self, x: Tensor) -> Tensor:
        self._check(x, "forward")
        # psi = psi_1 o ... o psi_n: psi_n acts first.
        for layer in reversed(self.layers):
            x = layer(x)
        return x

    def inverse(self, z: Tensor) -> Tensor:
        self._check(z, "inverse")
        for layer in self.layers:
            z = layer.inverse(z)
        return z

    def log_abs_det_jacobian(self, x: Tensor) -> Tensor:
        """:math:`\\log|\\det \\partial\\psi/\\partial x|` with shape ``(*,)``."""
        self._check(x, "log_abs_det_jacobian")
        total = torch.zeros(x.shape[:-1], dtype=x.dtype, device=x.device)
        for layer in reversed(self.layers):
            total = total + layer.log_abs_det_jacobian(x)
            x = layer(x)
        return total


class FlowInverse(nn.Module):
    r""":math:`\psi^{-1}` of a :class:`CouplingFlow` as a module (the same weights, not a copy):
    an input map :math:`\phi = \psi^{-1}` makes a StableNODE start exactly where its output
    trajectory should, :math:`z(t_0) = \psi(\psi^{-1}(y)) = y`."""

    def __init__(self, flow: CouplingFlow) -> None:
        super().__init__()
        if not isinstance(flow, CouplingFlow):
            raise TypeError(f"FlowInverse needs a CouplingFlow, got {type(flow).__name__}")
        self.flow = flow

    def forward(self, y: Tensor) -> Tensor:
        return self.flow.inverse(y)
