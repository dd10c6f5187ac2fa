"""Train and score one method on one LASA shape: the settings of ``stablenode lasa``.

Every method trains on the same normalized demos of :mod:`stablenode_policy.datasets.lasa`
(one shape at a time, attractor at the origin), reproduces each demo from its initial point and
is scored with DTWD and discrete Frechet distance in millimetres against the full 1000-sample
demos. Settings:

- ``stablenode``: a recipe of :data:`~stablenode_policy.lasa_model.LASA_RECIPES` (``variant``):
  ``default`` (output map, rates per mean demo duration, multiple-shooting Euler windows,
  reproductions by dopri5; the README argues each departure from the paper) or ``paper``
  (identity maps, MLP nominal field, convex ICNN Lyapunov at the origin, average Hausdorff
  loss, dopri5, ``eps = 1e-5, alpha = 1e-3, s = 20``, trained on ``points`` samples per demo
  and generated up to 1.5 times the mean demo duration, so the loss also sees that the motion
  stays at the attractor), and the ablations between them.
- ``dsd``: the paper's networks with ``eps = 0``, the time-aligned MSE loss and Euler steps.
  Each demo's ``points`` samples are placed at one common time grid (demos are rescaled to the
  mean duration) and padded with their end point to 1.5 times that duration; the Euler step is
  the grid spacing, in training and in reproduction.
- ``ef``: Euclideanizing Flows (10 coupling layers with random-Fourier-feature conditioners),
  regressing velocities from finite differences of demos resampled to 200 samples and smoothed
  with a Gaussian of 2 samples; reproductions use the closed-form solution, which the
  module's RK4 integrator matches (tests check it).

Reproductions run for twice the mean demo duration, with 1000 samples.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from stablenode_policy.checks import check_int
from stablenode_policy.datasets.lasa import (
    LasaShape,
    downsample,
    resample,
    subsample,
)
from stablenode_policy.lasa_model import LASA_RECIPES

__all__ = [
    "DEFAULT_LR",
    "DEFAULT_STEPS",
    "EVAL_HORIZON",
    "METHODS",
    "TRAIN_HORIZON",
    "TrainedLasa",
    "evaluate_lasa",
    "fit_recipe",
    "mean_duration",
    "save_lasa_checkpoint",
    "train_lasa",
]

METHODS: tuple[str, ...] = ("stablenode", "dsd", "ef")
#: Steps and learning rates of the baselines (StableNODE's are its recipe's).
DEFAULT_STEPS: dict[str, int] = {"dsd": 400, "ef": 600}
DEFAULT_LR: dict[str, float] = {"dsd": 5e-3, "ef": 1e-3}
TRAIN_HORIZON = 1.5  # generate (and train) up to this multiple of the mean demo duration
EVAL_HORIZON = 2.0
EVAL_SAMPLES = 1000
EF_SAMPLES, EF_SMOOTH, EF_BATCH = 200, 2.0, 256


@dataclasses.dataclass
class TrainedLasa:
    """A model trained on one LASA shape.

    Attributes:
        method: one of :data:`METHODS`.
        shape: the shape it was trained on.
        model: the trained module (a ``StableNODE`` or an ``EuclideanizingFlow``).
        reproduce: ``(x0, t) -> x``: normalized initial states ``(K, 2)`` and times ``(T,)`` to
            normalized trajectories ``(K, T, 2)`` (numpy).
        train_seconds: wall time of the training loop.
        losses: loss of every step.
        settings: everything needed to rerun it.
    """

    method: str
    shape: LasaShape
    model: nn.Module
    reproduce: Callable[[np.ndarray, np.ndarray], np.ndarray]
    train_seconds: float
    losses: list[float]
    settings: dict[str, Any]


def mean_duration(shape: LasaShape) -> float:
    """The mean duration of a shape's demos (seconds)."""
    return float((shape.times[:, -1] - shape.times[:, 0]).mean())


def train_lasa(
    method: str,
    shape: LasaShape,
    steps: int | None = None,
    points: int = 100,
    lr: float | None = None,
    seed: int = 0,
    progress: bool = True,
    sampling: tuple[str, int] | None = None,
    variant: str = "default",
) -> TrainedLasa:
    """Train one method on one LASA shape with the settings of the module docstring.

    Arguments:
        method: one of :data:`METHODS`.
        shape: from :func:`~stablenode_policy.datasets.lasa.load_shape`.
        steps: optimizer steps; ``None`` uses :data:`DEFAULT_STEPS`.
        points: samples per demo for ``stablenode`` and ``dsd`` (``2 <= points <= 1000``).
        lr: Adam learning rate; ``None`` uses the method's default.
        seed: seeds the weights and the batch sampler.
        progress: show a training progress bar.
        sampling: ``(mode, n)``: every method trains on ``n`` samples per demo, uniformly
            spaced or at random times (``mode`` ``"uniform"`` or ``"irregular"``, see
            :func:`~stablenode_policy.datasets.lasa.subsample`); ``None``: ``stablenode`` and
            ``dsd`` train on ``points`` uniform samples and ``ef`` on the full demos.
        variant: StableNODE's recipe, a key of
            :data:`~stablenode_policy.lasa_model.LASA_RECIPES` (``"default"`` or ``"paper"``);
            the other methods have one.
    """
    from stablenode_policy.baselines import (
        EuclideanizingFlow,
        build_dsd,
        finite_difference_velocities,
        fit_dsd,
        fit_ef,
    )
    from stablenode_policy.lasa_model import build_lasa_model
    from stablenode_policy.train import TrainConfig

    if method not in METHODS:
        raise ValueError(f"method must be one of {', '.join(METHODS)}; got {method!r}")
    if variant not in LASA_RECIPES:
        raise ValueError(f"variant must be one of {', '.join(LASA_RECIPES)}; got {variant!r}")
    recipe = LASA_RECIPES[variant]
    if steps is None:
        steps = recipe.steps if method == "stablenode" else DEFAULT_STEPS[method]
    check_int("steps", steps, 0)
    if lr is None:
        lr = recipe.lr if method == "stablenode" else DEFAULT_LR[method]
    torch.manual_seed(seed)
    demos_n = shape.normalized()  # (7, 1000, 2) in [-1, 1]^2, attractor at 0
    times = shape.times - shape.times[:, :1]
    duration = mean_duration(shape)
    settings: dict[str, Any] = {"steps": steps, "lr": lr, "seed": seed}
    config = TrainConfig(steps=steps, lr=lr, seed=seed)
    f32 = torch.float32
    if sampling is None:
        data_pos, data_t = downsample(demos_n, times, points)
        ef_pos, ef_t = demos_n, times
    else:
        mode, n = sampling
        data_pos, data_t = subsample(demos_n, times, n, mode, seed)
        ef_pos, ef_t = data_pos, data_t
        settings["sampling"] = f"{mode}:{n}"

    t0 = time.perf_counter()
    if method == "stablenode":
        lasa_config = recipe.model_config(duration)
        model: nn.Module = build_lasa_model(lasa_config)
        settings.update(variant=variant, points=points, **lasa_config.to_dict())
        solver, model.solver = model.solver, recipe.train_solver(duration)
        settings["train_step_size"] = model.solver.step_size
        if recipe.objective == "ahd":
            demos = data_pos
        else:  # demos laid on one grid of spacing T / (points - 1)
            demos = resample(data_pos, data_t, points)
        losses, stopped = fit_recipe(
            model, recipe, demos, TRAIN_HORIZON * duration, config, progress
        )
        if stopped is not None:
            settings["stopped_early"] = stopped
        if recipe.objective != "ahd":
            # the recipe's other fields (its steps and lr are the ones run, set above)
            settings.update({k: v for k, v in recipe.to_dict().items() if k not in settings})
        model.solver = solver  # reproductions solve as the recipe says
    elif method == "dsd":
        n = data_pos.shape[1]
        dt = duration / (n - 1)
        extra = math.ceil((TRAIN_HORIZON - 1.0) * (n - 1))
        mask = None
        if sampling is None or sampling[0] == "uniform":
            pad = np.repeat(data_pos[:, -1:], extra, axis=1)
            demos_t = torch.as_tensor(np.concatenate([data_pos, pad], axis=1), dtype=f32)
            t = dt * torch.arange(n + extra, dtype=f32)
        else:
            demos_t, t, mask = _on_common_times(data_pos, data_t, duration, dt, extra)
        model = build_dsd(2, step_size=dt)
        losses = fit_dsd(model, demos_t, t, config, progress=progress, demo_mask=mask)
        settings.update(points=n, alpha=1e-3, eps=0.0, solver="euler", step_size=dt)
    else:
        x, x_dot = finite_difference_velocities(ef_pos, ef_t, n=EF_SAMPLES, smooth_sigma=EF_SMOOTH)
        model = EuclideanizingFlow(2)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", RuntimeWarning)
            losses = fit_ef(
                model,
                torch.as_tensor(x.reshape(-1, 2), dtype=f32),
                torch.as_tensor(x_dot.reshape(-1, 2), dtype=f32),
                steps=steps,
                lr=lr,
                batch_size=EF_BATCH,
                seed=seed,
                progress=progress,
            )
        if len(losses) < steps:  # training broke down; fit_ef kept the best weights so far
            settings["stopped_early"] = {
                "step": len(losses),
                "why": "; ".join(str(w.message) for w in caught) or "broke down",
            }
        settings.update(
            resample=EF_SAMPLES,
            smooth_sigma_samples=EF_SMOOTH,
            batch_size=EF_BATCH,
            n_layers=10,
            n_features=100,
            lengthscale=0.45,
            loss="smooth_l1",
            rollout="closed form",
        )
    train_s = time.perf_counter() - t0

    def reproduce(x0: np.ndarray, t_eval: np.ndarray) -> np.ndarray:
        x0_t = torch.as_tensor(x0, dtype=f32)
        t_t = torch.as_tensor(t_eval, dtype=f32)
        with torch.no_grad():
            out = model.exact(x0_t, t_t) if method == "ef" else model(x0_t, t_t)
        return out.numpy().astype(np.float64)

    return TrainedLasa(method, shape, model, reproduce, train_s, losses, settings)


def fit_recipe(
    model: nn.Module,
    recipe: Any,
    demos: np.ndarray,
    horizon: float,
    config: Any,
    progress: bool = True,
) -> tuple[list[float], dict[str, Any] | None]:
    """Trains a LASA StableNODE by its recipe's objective; returns the losses and, if the
    solve grew stiff, what :func:`_fit_until_stiff` kept (else ``None``).

    ``recipe.objective == "ahd"``: the average Hausdorff loss between the demos ``(K, T, 2)``
    and solves from their first points over ``T`` times spread on ``[0, horizon]``; past the
    demos' end (``horizon`` beyond their duration) the extra points must stay at the
    attractor, so the loss also penalizes overshoot (the demos stop there; AHD ignores timing
    otherwise). Otherwise: the demos lie on the solver's grid, and short Euler solves of
    ``recipe.window`` steps start from every sample (and from the end point, where a demo
    rests), scored by mean squared error (:func:`~stablenode_policy.train.shooting_windows`).
    """
    from stablenode_policy.train import fit, shooting_windows

    f32 = torch.float32
    if recipe.objective == "ahd":
        demos_t = torch.as_tensor(demos, dtype=f32)
        t = torch.linspace(0.0, horizon, demos_t.shape[1])
        return _fit_until_stiff(model, demos_t, t, config, progress)
    grid = torch.as_tensor(demos, dtype=f32)
    starts, targets = shooting_windows(grid, recipe.window, recipe.stride, recipe.hold)
    t = model.solver.step_size * torch.arange(recipe.window + 1, dtype=f32)
    config = dataclasses.replace(config, loss="mse", batch_size=recipe.batch_size)
    return fit(model, starts, targets, t, config, progress=progress), None


def _on_common_times(
    positions: np.ndarray, times: np.ndarray, duration: float, dt: float, extra: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Demos sampled at different times, for DSD's time-aligned loss: each demo's times
    rescaled to ``duration``, laid on the union of all of them plus ``extra`` steps of ``dt``
    past the end (where every demo holds its end point); a mask marks each demo's own times.
    Returns ``(demos (K, U, d), t (U,), mask (K, U))``."""
    # float32 first, so that times distinct here stay distinct as the solver's times
    tau = ((times - times[:, :1]) * (duration / (times[:, -1:] - times[:, :1]))).astype(np.float32)
    pad_t = (duration + dt * np.arange(1, extra + 1)).astype(np.float32)
    grid = np.union1d(tau.ravel(), pad_t)
    demos = np.zeros((positions.shape[0], grid.size, positions.shape[2]))
    mask = np.zeros((positions.shape[0], grid.size), dtype=bool)
    pad_cols = np.searchsorted(grid, pad_t)
    for k in range(positions.shape[0]):
        cols = np.searchsorted(grid, tau[k])
        demos[k, cols], mask[k, cols] = positions[k], True
        demos[k, pad_cols], mask[k, pad_cols] = positions[k, -1], True
    f32 = torch.float32
    return (
        torch.as_tensor(demos, dtype=f32),
        torch.as_tensor(grid, dtype=f32),
        torch.from_numpy(mask),
    )


def _fit_until_stiff(
    model: nn.Module, demos: torch.Tensor, t: torch.Tensor, config: Any, progress: bool
) -> tuple[list[float], dict[str, Any] | None]:
    """:func:`~stablenode_policy.train.fit` from each demo's first point. Training can make the
    field so stiff that dopri5's step underflows (its evaluations per solve climb from hundreds
    to thousands first). Then the model gets back the last weights whose solve succeeded and
    training stops there; the second value says at which step and why (``None`` if it ran to
    the end)."""
    from stablenode_policy.train import fit

    # (steps done, weights) of the last two steps: the next solve uses the last of them
    weights = [(0, copy.deepcopy(model.state_dict()))]
    losses: list[float] = []

    def keep(step: int, loss: float) -> None:
        losses.append(loss)
        weights.append((step + 1, copy.deepcopy(model.state_dict())))
        del weights[:-2]

    try:
        fit(model, demos[:, 0], demos, t, config, progress=progress, on_step=keep)
    except AssertionError as e:  # torchdiffeq: "underflow in dt"
        if "underflow" not in str(e) or len(weights) < 2:
            raise
        kept, state = weights[0]
        model.load_state_dict(state)
        model.eval()
        return losses, {"failed_at_step": len(losses), "kept_step": kept, "error": str(e)}
    return losses, None


def save_lasa_checkpoint(trained: TrainedLasa, path: str | Path, **extra: Any) -> Path:
    """Save a trained StableNODE as a ``"lasa"`` checkpoint (``stablenode verify`` reads it):
    its :class:`~stablenode_policy.lasa_model.LasaModelConfig`, weights, the latent range of
    its training demos, the shape's mean duration and normalization, and ``extra``."""
    from stablenode_policy.checkpoint import code_revision, save_checkpoint
    from stablenode_policy.lasa_model import LasaModelConfig

    if trained.method != "stablenode":
        raise ValueError(f"only StableNODE models have lasa checkpoints, not {trained.method!r}")
    shape, model = trained.shape, trained.model
    names = {f.name for f in dataclasses.fields(LasaModelConfig)}
    config = {k: v for k, v in trained.settings.items() if k in names}
    with torch.no_grad():
        demos = torch.as_tensor(shape.normalized().reshape(-1, 2), dtype=torch.float32)
        latent = model.encode(demos).numpy()
    return save_checkpoint(
        path,
        "lasa",
        model_config=LasaModelConfig.from_dict(config).to_dict(),
        state_dict=model.state_dict(),
        latent_range={"low": latent.min(0).tolist(), "high": latent.max(0).tolist()},
        shape=shape.name,
        # Mean demo duration (ODE time units): how long a reproduction takes.
        duration=mean_duration(shape),
        normalization={
            "scale": shape.normalization.scale,
            "offset": shape.normalization.offset.tolist(),
        },
        settings=trained.settings,
        losses=trained.losses,
        train_seconds=trained.train_seconds,
        revision=code_revision(),
        **extra,
    )


def evaluate_lasa(trained: TrainedLasa) -> tuple[np.ndarray, list[float], list[float]]:
    """Reproduce every demo from its initial point and score it in millimetres.

    Returns:
        ``(reproductions, dtw, frechet)``: normalized reproductions ``(7, 1000, 2)`` over twice
        the mean demo duration, and DTWD and discrete Frechet distance (mm) per demo against
        the full 1000-sample demos.
    """
    from stablenode_policy.eval.lasa.metrics import dtw_distance, frechet_distance

    shape = trained.shape
    t_eval = np.linspace(0.0, EVAL_HORIZON * mean_duration(shape), EVAL_SAMPLES)
    repro_n = trained.reproduce(shape.normalized()[:, 0], t_eval)
    repro_mm = shape.normalization.invert(repro_n)
    dtw = [dtw_distance(r, d) for r, d in zip(repro_mm, shape.positions, strict=True)]
    fd = [frechet_distance(r, d) for r, d in zip(repro_mm, shape.positions, strict=True)]
    return repro_n, dtw, fd
