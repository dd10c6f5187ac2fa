r"""The paper's LASA StableNODE (section "Results on the LASA dataset"), rebuilt from its config.

Identity input and output maps, so latent, input and output spaces are one plane of
normalized coordinates (demos in :math:`[-1, 1]^2`, attractor at the origin); a feed-forward
nominal field :math:`f_\theta`; a :class:`ConvexLyapunov` ICNN anchored at the origin; eq. (4)
with :math:`\epsilon = 10^{-5}`, :math:`\alpha = 10^{-3}`, :math:`s = 20`; dopri5.

:func:`build_lasa_model` with the default :class:`LasaModelConfig` builds the same modules, in
the same order (so the same weights under one seed), as the ``stablenode`` method of
``stablenode lasa`` and ``stablenode demo``; their checkpoints (kind ``"lasa"``) store
:meth:`LasaModelConfig.to_dict` and restore through this builder.

References:
    Sochopoulos, Gienger and Vijayakumar. Learning Deep Dynamical Systems using Stable Neural
    ODEs, section "Results on the LASA dataset".
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import torch

from .checkpoint import ConfigDict
from .dynamics import StableDynamics
from .lyapunov import ConvexLyapunov
from .model import SolverConfig, StableNODE
from .nets import MLP

__all__ = ["LasaModelConfig", "build_lasa_model"]


@dataclasses.dataclass(frozen=True, kw_only=True)
class LasaModelConfig(ConfigDict):
    """Everything that defines a LASA StableNODE (saved in its checkpoints).

    Attributes:
        dim: state dimension (2 for LASA).
        nominal_hidden: hidden widths of the nominal MLP :math:`f_\\theta`.
        icnn_hidden: hidden widths of the Lyapunov function's ICNN.
        q: weight of the Lyapunov function's quadratic term.
        alpha, eps, s: eq. (4)'s :math:`\\alpha`, :math:`\\epsilon`, :math:`s`.
        method, rtol, atol: the ODE solver (:class:`SolverConfig`).
    """

    dim: int = 2
    nominal_hidden: tuple[int, ...] = (64, 64)
    icnn_hidden: tuple[int, ...] = (64, 64)
    q: float = 1e-2
    alpha: float = 1e-3
    eps: float = 1e-5
    s: float = 20.0
    method: str = "dopri5"
    rtol: float = 1e-4
    atol: float = 1e-5

    def __post_init__(self) -> None:
        if isinstance(self.dim, bool) or not isinstance(self.dim, int) or self.dim < 1:
            raise ValueError(f"dim must be a positive int, got {self.dim!r}")
        for name in ("nominal_hidden", "icnn_hidden"):
            object.__setattr__(self, name, tuple(int(w) for w in getattr(self, name)))
        for name in ("q", "alpha", "s"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0:
                raise ValueError(f"{name} must be a positive number, got {value!r}")
        if isinstance(self.eps, bool) or not isinstance(self.eps, (int, float)) or self.eps < 0:
            raise ValueError(f"eps must be a number >= 0, got {self.eps!r}")
        SolverConfig(method=self.method, rtol=self.rtol, atol=self.atol)


def build_lasa_model(config: LasaModelConfig | Mapping[str, Any] | None = None) -> StableNODE:
    """A fresh (untrained) LASA StableNODE; ``load_state_dict`` restores trained weights.

    Arguments:
        config: a :class:`LasaModelConfig`, its :meth:`~LasaModelConfig.to_dict`, or ``None``
            for the paper's settings.
    """
    if config is None:
        config = LasaModelConfig()
    elif isinstance(config, Mapping):
        config = LasaModelConfig.from_dict(config)
    elif not isinstance(config, LasaModelConfig):
        raise TypeError(f"config must be a LasaModelConfig or a dict, got {config!r}")
    d = config.dim
    dynamics = StableDynamics(
        MLP(d, d, config.nominal_hidden),
        ConvexLyapunov(d, torch.zeros(d), config.icnn_hidden, q=config.q),
        alpha=config.alpha,
        eps=config.eps,
        s=config.s,
    )
    return StableNODE(dynamics, method=config.method, rtol=config.rtol, atol=config.atol)
