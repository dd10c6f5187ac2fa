r"""LASA StableNODEs in the data plane: identity input and output maps, so that a Lyapunov
function with walls (``lasa-region``) or two attractors (``lasa-two``) is drawn where the demos
are. :func:`fit_stablenode` trains one with any candidate ``V`` by one of the LASA recipes
without an output map (:data:`IDENTITY_MAP_VARIANTS`); :func:`add_recipe_arguments` is the
two commands' shared ``--variant``, ``--steps``, ``--points`` and ``--lr``.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from stablenode_policy.datasets.lasa import downsample
from stablenode_policy.options import integer, number

__all__ = ["IDENTITY_MAP_VARIANTS", "add_recipe_arguments", "fit_stablenode"]

#: LASA recipes without an output map (a constrained or two-attractor V lives in the data plane).
IDENTITY_MAP_VARIANTS: tuple[str, ...] = ("no-flow", "paper")


def fit_stablenode(
    make_lyapunov: Callable[[Any], Any],
    demos_n: np.ndarray,
    times: np.ndarray,
    horizon: float,
    steps: int | None,
    points: int = 100,
    lr: float | None = None,
    seed: int = 0,
    progress: bool = True,
    variant: str = "paper",
) -> tuple[Any, list[float], float]:
    """Train a StableNODE on LASA demos with a given Lyapunov function and one of the LASA
    recipes (identity maps: a constrained or multi-attractor ``V`` is drawn in the data plane).

    ``variant`` is a key of :data:`~stablenode_policy.lasa_model.LASA_RECIPES` without an
    output map: ``"paper"`` (alpha 1e-3, s 20, eps 1e-5, dopri5, the average Hausdorff loss
    on ``points`` samples per demo generated over ``[0, horizon]``) or ``"no-flow"`` (the
    default recipe's rates per mean duration ``T = horizon / 1.5``, its multiple-shooting
    Euler windows on demos resampled to a common spacing ``T / (points - 1)``, shorter demos
    resting at their end point).

    Arguments:
        make_lyapunov: builds the candidate ``V`` (any
            :class:`~stablenode_policy.lyapunov.Lyapunov`) from the recipe's
            :class:`~stablenode_policy.lasa_model.LasaModelConfig`, typically from
            :func:`~stablenode_policy.lasa_model.lasa_candidate`. It is called after the
            nominal field is built under ``seed``, the order ``build_lasa_model`` builds them
            in, so both start from the unconstrained LASA model's weights of that seed.
        demos_n: normalized demos ``(K, T, 2)``.
        times: their times ``(K, T)``, from 0.
        horizon: end of the generated time grid (1.5 times the longest mean duration).
        steps, lr: ``None`` takes the recipe's.
        points, seed, progress: as in ``lasa_train.train_lasa``.

    Returns:
        ``(model, losses, train_seconds)``.
    """

    from stablenode_policy import ConvexLyapunov, StableDynamics, StableNODE
    from stablenode_policy.datasets.lasa import resample
    from stablenode_policy.eval.lasa.training import TRAIN_HORIZON, fit_recipe
    from stablenode_policy.lasa_model import LASA_RECIPES, lasa_nominal
    from stablenode_policy.train import TrainConfig

    recipe = LASA_RECIPES[variant]
    if recipe.flow_layers:
        raise ValueError(f"variant {variant!r} has an output map; this model needs identity maps")
    duration = horizon / TRAIN_HORIZON
    c = recipe.model_config(duration)
    torch.manual_seed(seed)
    nominal = lasa_nominal(c)
    lyapunov = make_lyapunov(c)
    grad_V = c.grad_V if isinstance(lyapunov, ConvexLyapunov) else "autograd"
    dyn = StableDynamics(nominal, lyapunov, alpha=c.alpha, eps=c.eps, s=c.s, grad_V=grad_V)
    model = StableNODE(dyn, solver=recipe.train_solver(duration))
    config = TrainConfig(
        steps=recipe.steps if steps is None else steps,
        lr=recipe.lr if lr is None else lr,
        seed=seed,
    )
    t0 = time.perf_counter()
    if recipe.objective == "ahd":
        demos, _ = downsample(demos_n, times, points)
    else:
        # every demo on one grid of spacing T / (points - 1), shorter ones resting at the end
        dt = duration / (points - 1)
        n = [max(2, round(float(tk[-1] - tk[0]) / dt) + 1) for tk in times]
        grids = [
            resample(p[None], tk[None], nk)[0] for p, tk, nk in zip(demos_n, times, n, strict=True)
        ]
        width = max(n)
        demos = np.stack([np.concatenate([g, g[-1:].repeat(width - len(g), 0)]) for g in grids])
    # a solve that grows stiff keeps its last good weights (the losses say how far it got)
    losses, _ = fit_recipe(model, recipe, demos, horizon, config, progress)
    seconds = time.perf_counter() - t0
    # reproductions solve as the recipe says
    model.solver = c.solver_config()
    return model, losses, seconds


def add_recipe_arguments(p: argparse.ArgumentParser) -> None:
    """``--variant``, ``--steps``, ``--points``, ``--lr``: shared with ``lasa-two``."""
    p.add_argument(
        "--variant",
        choices=IDENTITY_MAP_VARIANTS,
        default="no-flow",
        help="the LASA recipe: 'no-flow' (the default recipe with identity maps: its rates and "
        "multiple-shooting Euler windows) or 'paper' (alpha 1e-3, s 20, dopri5, average "
        "Hausdorff loss) (default: no-flow)",
    )
    p.add_argument(
        "--steps", type=integer(0), default=None, help="training steps (default: the recipe's, 400)"
    )
    p.add_argument("--points", type=integer(2, 1000), default=100, help="training samples per demo")
    p.add_argument(
        "--lr",
        type=number(0, strict=True),
        default=None,
        help="Adam learning rate (default: the recipe's, 5e-3)",
    )
