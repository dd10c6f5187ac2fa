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

from .checks import check_int, check_number, check_widths
from .config import ConfigDict
from .dynamics import GRAD_V, StableDynamics
from .flows import CouplingFlow, FlowInverse
from .lyapunov import ConvexLyapunov
from .model import SolverConfig, StableNODE
from .nets import MLP

__all__ = [
    "LASA_RECIPES",
    "LasaModelConfig",
    "LasaRecipe",
    "build_lasa_model",
    "lasa_candidate",
    "lasa_nominal",
]


@dataclasses.dataclass(frozen=True, kw_only=True)
class LasaModelConfig(ConfigDict):
    r"""Everything that defines a LASA StableNODE (saved in its checkpoints).

    Attributes:
        dim: state dimension (2 for LASA).
        nominal_hidden: hidden widths of the nominal MLP :math:`f_\theta`.
        icnn_hidden: hidden widths of the Lyapunov function's ICNN.
        q: weight of the Lyapunov function's quadratic term.
        alpha, eps, s: eq. (4)'s :math:`\alpha`, :math:`\epsilon`, :math:`s`.
        method, rtol, atol: the ODE solver (:class:`SolverConfig`).
        step_size: the fixed step of ``"euler"`` and ``"rk4"`` (ODE time units); ``None``
            steps on the output times.
        flow_layers: coupling layers of the output map :math:`\psi_\theta` (eq. 6); 0 is the
            identity (the paper's LASA setting). With a flow the input map is
            :math:`\psi_\theta^{-1}`, so a reproduction starts exactly at its initial point,
            and the attractor stays at the origin of the output space.
        flow_hidden: hidden widths of the flow's MLP conditioners.
        grad_V: how training solves take :math:`\nabla V` (:class:`StableDynamics`).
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
    step_size: float | None = None
    flow_layers: int = 0
    flow_hidden: tuple[int, ...] = (64, 64)
    grad_V: str = "autograd"

    def __post_init__(self) -> None:
        object.__setattr__(self, "dim", check_int("dim", self.dim, 1))
        object.__setattr__(self, "flow_layers", check_int("flow_layers", self.flow_layers, 0))
        for name in ("nominal_hidden", "icnn_hidden", "flow_hidden"):
            object.__setattr__(self, name, check_widths(name, getattr(self, name)))
        for name in ("q", "alpha", "s"):
            check_number(name, getattr(self, name), 0, strict=True)
        check_number("eps", self.eps, 0)
        self.solver_config()  # validates the solver fields
        if self.grad_V not in GRAD_V:
            raise ValueError(f"grad_V must be one of {GRAD_V}, got {self.grad_V!r}")

    def solver_config(self) -> SolverConfig:
        """The :class:`SolverConfig` of ``method``, ``rtol``, ``atol`` and ``step_size``."""
        return SolverConfig(
            method=self.method, rtol=self.rtol, atol=self.atol, step_size=self.step_size
        )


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
        lasa_nominal(config),
        lasa_candidate(config),
        alpha=config.alpha,
        eps=config.eps,
        s=config.s,
        grad_V=config.grad_V,
    )
    solver = config.solver_config()
    if not config.flow_layers:
        return StableNODE(dynamics, solver=solver)
    flow = CouplingFlow(d, n_layers=config.flow_layers, hidden=config.flow_hidden)
    return StableNODE(
        dynamics, encoder=FlowInverse(flow), flow=flow, attractors=torch.zeros(1, d), solver=solver
    )


def lasa_nominal(config: LasaModelConfig) -> MLP:
    r"""The nominal field :math:`f_\theta` of a LASA StableNODE: an MLP of ``nominal_hidden``."""
    return MLP(config.dim, config.dim, config.nominal_hidden)


def lasa_candidate(config: LasaModelConfig, center: torch.Tensor | None = None) -> ConvexLyapunov:
    """The Lyapunov candidate of a LASA StableNODE: a :class:`ConvexLyapunov` of
    ``icnn_hidden`` and ``q``, zero at ``center`` (default the origin). The two-attractor and
    region-constrained models build theirs from it, so a recipe's ``q`` reaches them too."""
    center = torch.zeros(config.dim) if center is None else center
    return ConvexLyapunov(config.dim, center, config.icnn_hidden, q=config.q)


@dataclasses.dataclass(frozen=True, kw_only=True)
class LasaRecipe(ConfigDict):
    r"""How ``stablenode lasa`` builds and trains StableNODE on one shape (its ``--variant``).

    ODE time is in seconds for both variants, as in the data; the default recipe states its
    rates per mean demo duration ``T`` of the shape and converts them with :meth:`model_config`.

    Attributes:
        variant: ``"default"`` or ``"paper"``.
        objective: ``"ahd"``: one solve from each demo's first point, average Hausdorff loss
            (eq. 8), dopri5 (the paper's); ``"shooting"``: time-aligned squared error of
            short Euler solves from every demo sample (:func:`~.train.shooting_windows`).
        steps, lr, batch_size: Adam steps, learning rate, windows per step (``None``: all).
        points: samples per demo the model trains on (demos resampled linearly in time to
            this many for ``"shooting"``, kept every ``1000 / points``-th for ``"ahd"``).
        alpha_per_T: :math:`\alpha T`; ``None`` keeps the paper's 1e-3 per second.
        level: :math:`1/(s\alpha)`, the level of :math:`E`; ``None`` keeps the paper's s = 20.
        q: the Lyapunov function's quadratic weight: :math:`V \ge q|x - x^*|^2`, so
            :math:`E \subset \{|x - x^*| \le \sqrt{level / q}\}` in latent space.
        stride: resampled demo samples per Euler step (``"shooting"``): the step is
            ``stride * T / (points - 1)``.
        window: Euler steps per window.
        hold_per_T: windows that start at a demo's end point, per ``points - 1`` samples.
        flow_layers: coupling layers of :math:`\psi` (0: identity maps).
        method: how training solves the ODE: ``"dopri5"`` (the paper's) or ``"euler"``
            (fixed steps, see ``stride``).
        solver: how reproductions solve it (and so the checkpoint, ``stablenode demo`` and
            everything that loads the model): ``"dopri5"``, or ``None`` for ``method``.
            The certificate is Theorem 1's, about the ODE; an Euler-trained field solved with
            its training step need not settle (near the attractor the corrected field keeps
            the tangential part of a nominal field that does not vanish there, and the steps
            hop around the attractor), so the default recipe reproduces by dopri5.
        grad_V: how training solves take :math:`\nabla V` (the same numbers either way).
    """

    variant: str
    objective: str = "ahd"
    steps: int = 400
    lr: float = 5e-3
    batch_size: int | None = None
    points: int = 100
    alpha_per_T: float | None = None
    level: float | None = None
    q: float = 1e-2
    stride: int = 1
    window: int = 0
    hold_per_T: float = 0.5
    flow_layers: int = 0
    method: str = "dopri5"
    solver: str | None = None
    grad_V: str = "autograd"

    def __post_init__(self) -> None:
        for name in ("method", "solver"):
            value = getattr(self, name)
            if not (value is None and name == "solver"):
                SolverConfig(method=value)  # raises on an unknown solver

    def model_config(self, duration: float) -> LasaModelConfig:
        """The :class:`LasaModelConfig` for a shape whose mean demo duration is ``duration``
        seconds; its solver is the reproductions' (``solver``)."""
        _check_duration(duration)
        paper = LasaModelConfig()
        alpha = paper.alpha if self.alpha_per_T is None else self.alpha_per_T / duration
        method = self.method if self.solver is None else self.solver
        return LasaModelConfig(
            q=self.q,
            alpha=alpha,
            s=paper.s if self.level is None else 1.0 / (self.level * alpha),
            method=method,
            step_size=self._step(duration, method),
            flow_layers=self.flow_layers,
            grad_V=self.grad_V,
        )

    def train_solver(self, duration: float) -> SolverConfig:
        """How training solves the ODE for a shape of mean demo duration ``duration``
        (``method``; the fixed step ``stride * duration / (points - 1)``)."""
        _check_duration(duration)
        paper = LasaModelConfig()
        return SolverConfig(
            method=self.method,
            rtol=paper.rtol,
            atol=paper.atol,
            step_size=self._step(duration, self.method),
        )

    def _step(self, duration: float, method: str) -> float | None:
        return self.stride * duration / (self.points - 1) if method != "dopri5" else None

    @property
    def hold(self) -> int:
        """Windows per demo that start at its end point (``"shooting"``)."""
        return round(self.hold_per_T * (self.points - 1))


def _check_duration(duration: object) -> None:
    check_number("duration", duration, 0, strict=True, what="a positive number of seconds")


_DEFAULT = LasaRecipe(
    variant="default",
    objective="shooting",
    steps=400,
    lr=5e-3,
    batch_size=256,
    points=100,
    alpha_per_T=6.0,
    level=2.5e-5,
    q=1.0,
    stride=2,
    window=12,
    hold_per_T=0.5,
    flow_layers=4,
    method="euler",
    solver="dopri5",
    grad_V="analytic",
)

#: ``paper``: the paper's LASA settings as written (identity maps, alpha = 1e-3 per second,
#: s = 20, eps = 1e-5, dopri5, average Hausdorff loss). ``default``: what beats DSD and EF here;
#: the README's LASA section names and argues every departure. The others take one change
#: back from the default, for the ablation: ``paper-rates`` is the paper's with the default's
#: rates (alpha T = 6, level 2.5e-5, q = 1); ``no-flow`` the default with identity maps;
#: ``ahd`` the default trained by the paper's objective (one solve per demo, average
#: Hausdorff loss) instead of multiple shooting; ``euler`` the default reproduced with its
#: training Euler step instead of dopri5.
LASA_RECIPES: dict[str, LasaRecipe] = {
    "default": _DEFAULT,
    "paper": LasaRecipe(variant="paper"),
    "paper-rates": LasaRecipe(variant="paper-rates", alpha_per_T=6.0, level=2.5e-5, q=1.0),
    "no-flow": dataclasses.replace(_DEFAULT, variant="no-flow", flow_layers=0),
    "ahd": dataclasses.replace(_DEFAULT, variant="ahd", objective="ahd"),
    "euler": dataclasses.replace(_DEFAULT, variant="euler", solver=None),
}
