r"""Deep Stable Dynamics (Kolter and Manek 2019), as the paper's LASA comparison uses it.

The same model as StableNODE's LASA setting (identity maps, a feed-forward nominal field
:math:`f_\theta`, a convex ICNN Lyapunov function at the attractor) with the corrective term of
eq. (4) at :math:`\epsilon = 0`, which is exactly Kolter and Manek's projection

.. math::
    \hat f(x) = f_\theta(x) - \nabla V(x)\,
        \frac{\mathrm{ReLU}(\nabla V(x)^\top f_\theta(x) + \alpha V(x))}{|\nabla V(x)|^2},

solved with the explicit Euler method and trained with the mean squared error between
time-aligned generated and demonstrated samples (``TrainConfig(loss="mse")``), instead of
dopri5 and the average Hausdorff distance.

References:
    Kolter and Manek. Learning Stable Deep Dynamics Models. NeurIPS 2019.
    Sochopoulos, Gienger and Vijayakumar. Learning Deep Dynamical Systems using Stable Neural
    ODEs, section "Results on the LASA dataset".
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import torch
from torch import Tensor

from ..dynamics import StableDynamics
from ..lyapunov import ConvexLyapunov
from ..model import StableNODE
from ..nets import MLP
from ..train import TrainConfig, fit

__all__ = ["build_dsd", "fit_dsd"]


def build_dsd(
    dim: int = 2,
    attractor: Tensor | Sequence[float] | None = None,
    hidden: Sequence[int] = (64, 64),
    lyapunov_hidden: Sequence[int] = (64, 64),
    alpha: float = 1e-3,
    step_size: float | None = None,
) -> StableNODE:
    r"""A Deep Stable Dynamics model: a :class:`StableNODE` with ``eps = 0`` and Euler steps.

    Arguments:
        dim: state dimension :math:`d`.
        attractor: the attractor, shape ``(d,)``; the origin by default.
        hidden: hidden widths of the nominal MLP (the same as StableNODE's).
        lyapunov_hidden: hidden widths of the ICNN.
        alpha: decay rate :math:`\alpha` of the projection.
        step_size: Euler step; ``None`` steps on the requested output times.

    Returns:
        The untrained model; ``model(x0, t)`` maps ``(B, d)`` initial states to ``(B, T, d)``.
    """
    center = torch.zeros(dim) if attractor is None else torch.as_tensor(attractor)
    dyn = StableDynamics(
        MLP(dim, dim, hidden), ConvexLyapunov(dim, center, lyapunov_hidden), alpha=alpha, eps=0.0
    )
    return StableNODE(dyn, method="euler", step_size=step_size)


def fit_dsd(
    model: StableNODE,
    demos: Tensor,
    t: Tensor,
    config: TrainConfig,
    progress: bool = True,
    demo_mask: Tensor | None = None,
) -> list[float]:
    """Train ``model`` on demos sampled at the times ``t`` with the time-aligned MSE.

    Arguments:
        model: from :func:`build_dsd` (trained in place).
        demos: ``(N, T, d)``, sample ``i`` taken at ``t[i]``; ``demos[:, 0]`` are the initial
            states.
        t: ``(T,)`` sample times, starting at the initial time.
        config: optimization settings; its ``loss`` is replaced by ``"mse"``.
        progress: show a progress bar.
        demo_mask: optional bool ``(N, T)``: the times at which each demo has a sample (for
            demos sampled at different times, laid on the union of their times).

    Returns:
        The loss of every step.
    """
    if config.loss != "mse":
        config = dataclasses.replace(config, loss="mse")
    return fit(model, demos[:, 0], demos, t, config, demo_mask=demo_mask, progress=progress)
