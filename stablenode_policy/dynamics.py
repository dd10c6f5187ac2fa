r"""Stable latent dynamics :math:`\hat f = f_\theta + u` with the corrective term of eq. (4).

.. math::
    L(x) = \nabla V(x)^\top f(x) + \alpha V(x)

    u(x) = \begin{cases}
        0 & L \le 0 \\
        -\dfrac{\nabla V\, L + \epsilon s L f}{|\nabla V|^2 + \epsilon} & 0 < L < 1/s \\
        -\dfrac{\nabla V\, L + \epsilon f}{|\nabla V|^2 + \epsilon} & L \ge 1/s
    \end{cases}

``u`` is continuous: the middle branch is 0 at ``L = 0`` and equals the last at ``L = 1/s``.
With ``eps = 0`` this is the projection of Deep Stable Dynamics (Kolter and Manek 2019).
Theorem 1: solutions converge to :math:`E = \{V \le 1/(s\alpha)\} \cup X_c`.

References:
    Sochopoulos, Gienger and Vijayakumar. Learning Deep Dynamical Systems using Stable Neural
    ODEs, eq. (4) and Theorem 1.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import torch
from torch import Tensor, nn

from .checks import check_number
from .lyapunov import ConvexLyapunov, Lyapunov

__all__ = ["GRAD_V", "StableDynamics", "DynamicsTerms"]

GRAD_V = ("autograd", "analytic")


class DynamicsTerms(NamedTuple):
    """Every quantity of eq. (4) at a batch of states, each with batch dimension ``B`` first.

    Example:
        >>> import torch
        >>> from stablenode_policy import MLP, ConvexLyapunov, DynamicsTerms, StableDynamics
        >>> dyn = StableDynamics(MLP(2, 2), ConvexLyapunov(2), alpha=1.0, eps=1e-4, s=10.0)
        >>> t = dyn.terms(torch.randn(8, 2))
        >>> isinstance(t, DynamicsTerms), t._fields
        (True, ('V', 'grad_V', 'f', 'L', 'u', 'f_hat'))
        >>> t.V.shape, t.f_hat.shape, torch.allclose(t.f_hat, t.f + t.u)  # f_hat: f corrected by u
        (torch.Size([8]), torch.Size([8, 2]), True)
    """

    V: Tensor  # (B,)
    grad_V: Tensor  # (B, d)
    f: Tensor  # (B, d) nominal field
    L: Tensor  # (B,)
    u: Tensor  # (B, d) corrective term
    f_hat: Tensor  # (B, d) = f + u


class StableDynamics(nn.Module):
    r"""The StableNODE vector field :math:`\hat f(x) = f_\theta(x) + u(x)` of eq. (4).

    Callable as ``dyn(t, x)`` with ``x`` of shape ``(B, d)``, returning ``(B, d)`` (the
    torchdiffeq signature; the system is autonomous, ``t`` is ignored). :math:`\nabla V` is
    taken by autograd; whenever autograd is enabled at the call the graph is kept
    (``create_graph``), so a loss on the solution reaches the Lyapunov weights.

    Arguments:
        nominal: the nominal field :math:`f_\theta`, a module mapping ``(B, d)`` to ``(B, d)``.
        lyapunov: the candidate :math:`V_\theta`.
        alpha: decay rate :math:`\alpha > 0`.
        eps: regularizer :math:`\epsilon \ge 0`; 0 gives Deep Stable Dynamics.
        s: soft-band slope :math:`s > 0`; the soft branch covers :math:`0 < L < 1/s`.
        grad_V: how a solve that trains takes :math:`\nabla V`: ``"autograd"`` (any
            Lyapunov function; its graph kept by a double backward) or ``"analytic"`` (a
            :class:`ConvexLyapunov`'s hand-written gradient, built from differentiable
            operations: the same values to round-off, fewer and cheaper autograd nodes).
            Solves that do not train always use the hand-written gradient where there is one.

    Example:
        >>> import torch
        >>> from stablenode_policy import MLP, ConvexLyapunov, StableDynamics
        >>> dyn = StableDynamics(MLP(2, 2), ConvexLyapunov(2), alpha=1.0, eps=1e-4, s=10.0)
        >>> x = torch.randn(64, 2)
        >>> t = dyn.terms(x)  # V, grad V, f, L, u and f_hat = f + u at x
        >>> bool(((t.grad_V * t.f_hat).sum(-1) <= 1e-5).all())  # V never increases along f_hat
        True
    """

    def __init__(
        self,
        nominal: Callable[[Tensor], Tensor],
        lyapunov: Lyapunov,
        alpha: float = 1e-3,
        eps: float = 1e-5,
        s: float = 20.0,
        grad_V: str = "autograd",
    ) -> None:
        super().__init__()
        if not callable(nominal):
            raise TypeError(f"nominal must be callable (B, d) -> (B, d), got {nominal!r}")
        if not isinstance(lyapunov, Lyapunov):
            raise TypeError(f"lyapunov must be a stablenode_policy Lyapunov, got {lyapunov!r}")
        self.nominal = nominal
        self.lyapunov = lyapunov
        self.alpha = check_number("alpha", alpha, 0, strict=True, finite=True, type_error=True)
        self.eps = check_number("eps", eps, 0, finite=True, type_error=True)
        self.s = check_number("s", s, 0, strict=True, finite=True, type_error=True)
        if grad_V not in GRAD_V:
            raise ValueError(f"grad_V must be one of {GRAD_V}, got {grad_V!r}")
        if grad_V == "analytic" and not isinstance(lyapunov, ConvexLyapunov):
            raise ValueError(
                f"grad_V='analytic' needs a ConvexLyapunov, got {type(lyapunov).__name__}"
            )
        self.grad_V = grad_V
        self.nfe = 0  # evaluations since the last reset; the model resets it per solve

    @property
    def dim(self) -> int:
        return self.lyapunov.dim

    def terms(self, x: Tensor) -> DynamicsTerms:
        """All terms of eq. (4) at ``x`` with shape ``(B, d)``."""
        if not isinstance(x, Tensor) or x.ndim != 2 or x.shape[1] != self.dim:
            shape = tuple(x.shape) if isinstance(x, Tensor) else type(x).__name__
            raise ValueError(f"StableDynamics expects x with shape (B, {self.dim}), got {shape}")
        if torch.is_grad_enabled() and self.grad_V == "autograd":  # training, double backward
            with torch.enable_grad():
                x_ = x if x.requires_grad else x.detach().requires_grad_(True)
                V = self.lyapunov(x_)
                (grad_V,) = torch.autograd.grad(V.sum(), x_, create_graph=True)
        else:  # hand-written grad V: differentiable when training, no graph when planning
            V, grad_V = self.lyapunov.value_and_grad(x)
        f = self.nominal(x)
        L = (grad_V * f).sum(-1) + self.alpha * V
        L_ = L.unsqueeze(-1)
        denom = (grad_V * grad_V).sum(-1, keepdim=True) + self.eps
        # Where u = 0 the denominator may vanish (eps = 0 at an attractor); keep it away from 0
        # there so the unused branch cannot put NaN into the backward pass.
        denom = torch.where(L_ > 0, denom, torch.ones_like(denom))
        # The soft branch's f-coefficient, eps*s*L, rises from 0 at L=0 to eps at L=1/s.
        f_coef = self.eps * torch.clamp(self.s * L_, max=1.0)
        u = -(grad_V * L_ + f_coef * f) / denom
        u = torch.where(L_ > 0, u, torch.zeros_like(u))
        return DynamicsTerms(V, grad_V, f, L, u, f + u)

    def forward(self, t: Tensor, x: Tensor) -> Tensor:
        self.nfe += 1
        return self.terms(x).f_hat

    def extra_repr(self) -> str:
        grad = "" if self.grad_V == "autograd" else f", grad_V={self.grad_V}"
        return f"alpha={self.alpha:g}, eps={self.eps:g}, s={self.s:g}{grad}"
