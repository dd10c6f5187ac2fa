"""``stablenode lasa``: the paper's LASA comparison of StableNODE, DSD and EF (its Fig. 5).

Every method trains on the same normalized demos of :mod:`stablenode_policy.datasets.lasa`
(one shape at a time, attractor at the origin), reproduces each demo from its initial point and
is scored with DTWD and discrete Frechet distance in millimetres against the full 1000-sample
demos. Settings:

- ``stablenode``: the paper's (identity maps, MLP nominal field, convex ICNN Lyapunov at the
  origin, average Hausdorff loss, dopri5, ``eps = 1e-5, alpha = 1e-3, s = 20``). It trains on
  ``points`` samples per demo (downsampled from 1000) and generates up to 1.5 times the mean
  demo duration, so the loss also sees that the motion stays at the attractor.
- ``dsd``: the same networks with ``eps = 0``, the time-aligned MSE loss and Euler steps. Each
  demo's ``points`` samples are placed at one common time grid (demos are rescaled to the mean
  duration) and padded with their end point to 1.5 times that duration; the Euler step is the
  grid spacing, in training and in reproduction.
- ``ef``: Euclideanizing Flows (10 coupling layers with random-Fourier-feature conditioners),
  regressing velocities from finite differences of demos resampled to 200 samples and smoothed
  with a Gaussian of 2 samples; reproductions use the closed-form solution, which the
  module's RK4 integrator matches (tests check it).

Reproductions run for twice the mean demo duration, with 1000 samples. One JSON record per
(shape, method, seed) under ``OUT/METHOD/SHAPE.seedS.json``; one with a record is skipped on
re-run. ``--backend ray`` runs one Ray task per (shape, method, seed), each on one torch
thread like the local loop, so the records are the same; ``--seeds N`` adds the mean and
spread over seeds to the summary.
``summary.md`` and ``boxplots.png`` summarize every record in ``OUT``.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import math
import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from stablenode_policy.datasets.lasa import (
    SHAPES,
    SINGLE_SHAPES,
    LasaShape,
    downsample,
    load_shape,
    resample,
    subsample,
)
from stablenode_policy.lasa_model import LASA_RECIPES

__all__ = [
    "METHODS",
    "DEFAULT_STEPS",
    "TrainedLasa",
    "add_arguments",
    "evaluate_lasa",
    "mean_duration",
    "parse_names",
    "run",
    "run_benchmark",
    "run_pair",
    "write_record",
    "summarize",
    "summarize_sampling",
    "parse_sampling",
    "train_lasa",
]

METHODS: tuple[str, ...] = ("stablenode", "dsd", "ef")
#: Record folders in report order: the default StableNODE, its other recipes, the baselines.
RECORD_METHODS: tuple[str, ...] = (
    "stablenode",
    *(f"stablenode-{v}" for v in LASA_RECIPES if v != "default"),
    "dsd",
    "ef",
)
BACKENDS: tuple[str, ...] = ("local", "ray")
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
    from stablenode_policy.train import TrainConfig, fit, shooting_windows

    if method not in METHODS:
        raise ValueError(f"method must be one of {', '.join(METHODS)}; got {method!r}")
    if variant not in LASA_RECIPES:
        raise ValueError(f"variant must be one of {', '.join(LASA_RECIPES)}; got {variant!r}")
    recipe = LASA_RECIPES[variant]
    if steps is None:
        steps = recipe.steps if method == "stablenode" else DEFAULT_STEPS[method]
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 0:
        raise ValueError(f"steps must be an int >= 0, got {steps!r}")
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
            demos_t = torch.as_tensor(data_pos, dtype=f32)
            # Train past the demos' end: the extra points must stay at the attractor, so the
            # loss also penalizes overshoot (the demos stop there; AHD ignores timing otherwise).
            t = torch.linspace(0.0, TRAIN_HORIZON * duration, points)
            losses, stopped = _fit_until_stiff(model, demos_t, t, config, progress)
            if stopped is not None:
                settings["stopped_early"] = stopped
        else:
            # Demos laid on one grid of spacing T / (points - 1); short Euler solves of
            # `window` steps from every sample (and from the end point, where the demo rests).
            grid = torch.as_tensor(resample(data_pos, data_t, points), dtype=f32)
            starts, targets = shooting_windows(grid, recipe.window, recipe.stride, recipe.hold)
            t = model.solver.step_size * torch.arange(recipe.window + 1, dtype=f32)
            config = dataclasses.replace(config, loss="mse", batch_size=recipe.batch_size)
            losses = fit(model, starts, targets, t, config, progress=progress)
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
    from stablenode_policy.eval.metrics import dtw_distance, frechet_distance

    shape = trained.shape
    t_eval = np.linspace(0.0, EVAL_HORIZON * mean_duration(shape), EVAL_SAMPLES)
    repro_n = trained.reproduce(shape.normalized()[:, 0], t_eval)
    repro_mm = shape.normalization.invert(repro_n)
    dtw = [dtw_distance(r, d) for r, d in zip(repro_mm, shape.positions, strict=True)]
    fd = [frechet_distance(r, d) for r, d in zip(repro_mm, shape.positions, strict=True)]
    return repro_n, dtw, fd


def parse_names(text: str, valid: Sequence[str], what: str) -> list[str]:
    """``"all"`` or comma-separated names from ``valid`` (order kept, duplicates dropped)."""
    if text.strip() == "all":
        return list(valid)
    names = [n.strip() for n in text.split(",") if n.strip()]
    bad = [n for n in names if n not in valid]
    if bad or not names:
        raise ValueError(
            f"unknown {what} {', '.join(map(repr, bad)) or repr(text)}; valid: all, "
            f"{', '.join(valid)}"
        )
    return list(dict.fromkeys(names))


def method_label(method: str, variant: str = "default") -> str:
    """The name a record gives its method: ``stablenode`` for the default recipe,
    ``stablenode-VARIANT`` for another (``stablenode-paper``), the method's own otherwise."""
    return f"{method}-{variant}" if method == "stablenode" and variant != "default" else method


def record_path(out: Path, shape: str, method: str, seed: int) -> Path:
    """``OUT/METHOD/SHAPE.seedS.json``, ``METHOD`` a :func:`method_label`."""
    return out / method / f"{shape}.seed{seed}.json"


def checkpoint_path(out: Path, shape: str, method: str, seed: int) -> Path:
    """Where a StableNODE record's checkpoint goes: ``OUT/checkpoints/METHOD/SHAPE.seedS.pt``."""
    return out / "checkpoints" / method / f"{shape}.seed{seed}.pt"


def run_pair(
    shape_name: str,
    method: str,
    steps: int | None = None,
    points: int = 100,
    seed: int = 0,
    progress: bool = False,
    sampling: tuple[str, int] | None = None,
    variant: str = "default",
    checkpoint: str | Path | None = None,
) -> dict[str, Any]:
    r"""Train and score one (shape, method, seed); its record (one Ray task, or one step of
    the local loop). It writes nothing but the StableNODE checkpoint, to ``checkpoint``
    when given: on a cluster the record comes back to the caller.

    Besides the scores the record holds how close each reproduction ends to the attractor
    (``end_distance_mm``, at twice the mean demo duration), the shape's extent (the largest
    distance of a demo point from the attractor) and, for StableNODE, how far Theorem 1's
    sublevel set :math:`\{V \le 1/(s\alpha)\}` reaches from the attractor
    (:func:`~stablenode_policy.theorem1.sublevel_radius`, ``certificate``)."""
    from stablenode_policy.theorem1 import level_of_E, sublevel_radius

    torch.set_num_threads(1)
    wall0 = time.perf_counter()
    shape = load_shape(shape_name)
    trained = train_lasa(
        method,
        shape,
        steps,
        points,
        seed=seed,
        progress=progress,
        sampling=sampling,
        variant=variant,
    )
    repro_n, dtw, fd = evaluate_lasa(trained)
    scale = shape.normalization.scale
    extent = float(np.linalg.norm(shape.normalized(), axis=-1).max() * scale)
    ends = np.linalg.norm(repro_n[:, -1], axis=-1) * scale
    certificate = None
    if method == "stablenode":
        rho, radius = sublevel_radius(trained.model)
        certificate = {
            "level": level_of_E(trained.model.dynamics),
            "latent_radius": rho,
            "radius_mm": radius * scale,
            "radius_over_extent": radius * scale / extent,
        }
        if checkpoint is not None:
            save_lasa_checkpoint(trained, checkpoint, seed=seed)
    record = {
        "shape": shape_name,
        "method": method_label(method, variant),
        "dtw_mm": dtw,
        "frechet_mm": fd,
        "median_dtw_mm": float(np.median(dtw)),
        "median_frechet_mm": float(np.median(fd)),
        "train_seconds": round(trained.train_seconds, 3),
        "wall_seconds": round(time.perf_counter() - wall0, 3),
        "final_loss": trained.losses[-1] if trained.losses else None,
        "end_distance_mm": ends.tolist(),
        "max_end_distance_mm": float(ends.max()),
        "extent_mm": extent,
        "certificate": certificate,
        "seed": seed,
        "sampling": None if sampling is None else f"{sampling[0]}:{sampling[1]}",
        "settings": trained.settings,
        "evaluation": {
            "horizon_x_mean_duration": EVAL_HORIZON,
            "samples": EVAL_SAMPLES,
            "against": "full 1000-sample demos, mm",
        },
        "finished_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    return record


def sampling_folder(out: Path, sampling: tuple[str, int] | None) -> Path:
    """Where the records of one ``--sampling`` go: ``OUT/MODE-N``, or ``OUT`` without one."""
    return out if sampling is None else out / f"{sampling[0]}-{sampling[1]}"


def parse_sampling(text: str) -> list[tuple[str, int]]:
    """``"uniform:20,irregular:50"`` to ``[("uniform", 20), ("irregular", 50)]``."""
    specs = []
    for item in filter(None, (i.strip() for i in text.split(","))):
        mode, _, n = item.partition(":")
        if mode not in ("uniform", "irregular") or not n.isdigit() or not 2 <= int(n) <= 1000:
            raise ValueError(
                f"--sampling takes uniform:N or irregular:N with 2 <= N <= 1000 (comma-"
                f"separated), got {item!r}"
            )
        specs.append((mode, int(n)))
    if not specs:
        raise ValueError(f"--sampling names no sampling: {text!r}")
    return list(dict.fromkeys(specs))


def write_record(out: Path, record: dict[str, Any]) -> Path:
    """Write ``record`` atomically to its :func:`record_path` (under its sampling's folder);
    returns the path."""
    sampling = record.get("sampling")
    if sampling is not None:
        mode, _, n = sampling.partition(":")
        out = sampling_folder(out, (mode, int(n)))
    path = record_path(out, record["shape"], record["method"], record["seed"])
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".{os.getpid()}.tmp")
    tmp.write_text(json.dumps(record, indent=2))
    os.replace(tmp, path)
    return path


def run_benchmark(
    shapes: Sequence[str],
    methods: Sequence[str],
    out: str | Path,
    steps: int | None = None,
    points: int = 100,
    seeds: Sequence[int] = (0,),
    progress: bool = True,
    backend: str = "local",
    address: str | None = None,
    workers: int = 2,
    samplings: Sequence[tuple[str, int] | None] = (None,),
    variant: str = "default",
) -> list[Path]:
    """Train and score every (shape, method, seed) without a record yet; returns the records
    written now. Records are written atomically, so an interrupted run leaves none half-done.
    StableNODE's recipe is ``variant``; its checkpoints go to :func:`checkpoint_path`.

    ``backend="local"`` runs them one after another in this process; ``"ray"`` runs one Ray
    task per triple (on the cluster at ``address``, or on a local instance with ``workers``
    CPUs). Each task trains on one torch thread, so the records are the same either way.
    """
    from tqdm.auto import tqdm

    if backend not in BACKENDS:
        raise ValueError(f"--backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    if address is not None and backend != "ray":
        raise ValueError("--address only applies to --backend ray")
    out = Path(out)
    todo = [
        (s, m, seed, sampling)
        for sampling in samplings
        for seed in seeds
        for s in shapes
        for m in methods
        if not record_path(
            sampling_folder(out, sampling), s, method_label(m, variant), seed
        ).exists()
    ]

    def ckpt(shape_name: str, method: str, seed: int, sampling: Any) -> Path | None:
        if method != "stablenode":
            return None
        folder = sampling_folder(out, sampling)
        return checkpoint_path(folder, shape_name, method_label(method, variant), seed)

    bar = tqdm(total=len(todo), desc="lasa", disable=not progress, dynamic_ncols=True)
    written = []
    if backend == "local":
        for shape_name, method, seed, sampling in todo:
            bar.set_postfix(shape=shape_name, method=method, seed=seed)
            record = run_pair(
                shape_name,
                method,
                steps,
                points,
                seed,
                progress,
                sampling,
                variant,
                ckpt(shape_name, method, seed, sampling),
            )
            written.append(write_record(out, record))
            bar.update(1)
    else:
        from stablenode_policy.eval.cluster import ray_session

        with ray_session(address, workers) as ray:
            task = ray.remote(num_cpus=1)(run_pair)
            pending = [
                task.remote(
                    s, m, steps, points, seed, False, sampling, variant, ckpt(s, m, seed, sampling)
                )
                for s, m, seed, sampling in todo
            ]
            while pending:
                done, pending = ray.wait(pending, num_returns=1)
                written.append(write_record(out, ray.get(done[0])))
                bar.update(1)
    bar.close()
    return written


def load_records(out: str | Path) -> list[dict[str, Any]]:
    """Every record under ``out``, in :data:`METHODS` then shape order."""
    out = Path(out)
    records = []
    for method in RECORD_METHODS:
        for path in sorted((out / method).glob("*.seed*.json")):
            records.append(json.loads(path.read_text()))
    return records


def summarize(out: str | Path) -> tuple[Path, Path]:
    """Write ``summary.md`` (median and std of DTWD and FD per method, pooled over every demo
    of every shape done, and mean training seconds per shape) and ``boxplots.png``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out)
    records = load_records(out)
    by_method: dict[str, list[dict[str, Any]]] = {}
    for r in records:
        by_method.setdefault(r["method"], []).append(r)
    lines = [
        "# LASA benchmark",
        "",
        "DTWD and discrete Frechet distance (FD) in mm, pooled over every demo of every shape "
        "done (7 per shape).",
        "",
        "| method | shapes | median DTWD | std DTWD | median FD | std FD | train s / shape |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for method, rs in by_method.items():
        dtw = np.concatenate([r["dtw_mm"] for r in rs])
        fd = np.concatenate([r["frechet_mm"] for r in rs])
        train_s = np.mean([r["train_seconds"] for r in rs])
        lines.append(
            f"| {method} | {len(rs)} | {np.median(dtw):.1f} | {np.std(dtw):.1f} | "
            f"{np.median(fd):.2f} | {np.std(fd):.2f} | {train_s:.1f} |"
        )
    seeds = sorted({r["seed"] for r in records})
    if len(seeds) > 1:
        lines += [
            "",
            f"Over {len(seeds)} seeds ({', '.join(map(str, seeds))}): the pooled median of each "
            "seed, mean +- std over the seeds.",
            "",
            "| method | seeds | median DTWD | median FD |",
            "|---|---:|---:|---:|",
        ]
        for method, rs in by_method.items():
            per_seed = {}
            for seed in seeds:
                of_seed = [r for r in rs if r["seed"] == seed]
                if of_seed:
                    per_seed[seed] = [
                        np.median(np.concatenate([r[key] for r in of_seed]))
                        for key in ("dtw_mm", "frechet_mm")
                    ]
            dtw, fd = np.array(list(per_seed.values())).T
            lines.append(
                f"| {method} | {len(per_seed)} | {dtw.mean():.1f} +- {dtw.std():.1f} | "
                f"{fd.mean():.2f} +- {fd.std():.2f} |"
            )
    shapes = sorted({r["shape"] for r in records})
    lines += ["", f"Shapes: {', '.join(shapes) if shapes else '(none)'}", ""]
    md = out / "summary.md"
    out.mkdir(parents=True, exist_ok=True)
    md.write_text("\n".join(lines))

    fig, axes = plt.subplots(1, 2, figsize=(9, 4), constrained_layout=True)
    names = list(by_method)
    for ax, key, label in zip(
        axes, ("dtw_mm", "frechet_mm"), ("DTWD (mm)", "Frechet distance (mm)"), strict=True
    ):
        data = [np.concatenate([r[key] for r in by_method[m]]) for m in names]
        if data:
            ax.boxplot(data, tick_labels=names)
        ax.set(ylabel=label, title=label.split(" (")[0], yscale="log")
        ax.grid(axis="y", alpha=0.3)
    png = out / "boxplots.png"
    fig.savefig(png, dpi=110)
    plt.close(fig)
    return md, png


def summarize_sampling(out: str | Path, samplings: Sequence[tuple[str, int]]) -> tuple[Path, Path]:
    """Accuracy against samples per demo: ``OUT/sampling.md`` (each method's pooled median
    DTWD and FD for every sampling) and ``OUT/sampling.png`` (both against ``N``, uniform
    solid, irregular dashed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out)
    medians: dict[tuple[str, str, int], tuple[float, float, int]] = {}
    for mode, n in samplings:
        by_method: dict[str, list[dict[str, Any]]] = {}
        for r in load_records(sampling_folder(out, (mode, n))):
            by_method.setdefault(r["method"], []).append(r)
        for method, rs in by_method.items():
            dtw = np.median(np.concatenate([r["dtw_mm"] for r in rs]))
            fd = np.median(np.concatenate([r["frechet_mm"] for r in rs]))
            medians[method, mode, n] = (float(dtw), float(fd), len(rs))
    methods = [m for m in METHODS if any(k[0] == m for k in medians)]
    head = " | ".join(f"{m} DTWD" for m in methods) + " | " + " | ".join(f"{m} FD" for m in methods)
    lines = [
        "# LASA: accuracy against samples per demo",
        "",
        "Every method trained on N samples per demo (uniformly spaced, or at random sorted "
        "times), scored against the full 1000-sample demos: median DTWD and FD (mm) pooled "
        "over the demos of the shapes done (in brackets: how many shapes).",
        "",
        f"| sampling | N | {head} |",
        "|---|---:|" + "---:|" * (2 * len(methods)),
    ]
    for mode, n in sorted(samplings):
        cells = []
        for i in (0, 1):
            for m in methods:
                v = medians.get((m, mode, n))
                cells.append("-" if v is None else f"{v[i]:.{1 if i == 0 else 2}f} ({v[2]})")
        lines.append(f"| {mode} | {n} | " + " | ".join(cells) + " |")
    md = out / "sampling.md"
    out.mkdir(parents=True, exist_ok=True)
    md.write_text("\n".join(lines) + "\n")

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.8), constrained_layout=True)
    for ax, i, label in zip(axes, (0, 1), ("median DTWD (mm)", "median FD (mm)"), strict=True):
        for c, m in enumerate(methods):
            for mode, style in (("uniform", "-o"), ("irregular", "--s")):
                ns = sorted(n for (mm, md_, n) in medians if mm == m and md_ == mode)
                if ns:
                    ys = [medians[m, mode, n][i] for n in ns]
                    ax.plot(ns, ys, style, color=f"C{c}", label=f"{m} {mode}", ms=4)
        ax.set(xscale="log", yscale="log", xlabel="samples per demo N", ylabel=label)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    png = out / "sampling.png"
    fig.savefig(png, dpi=110)
    plt.close(fig)
    return md, png


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--shapes",
        default="all",
        help="'all' (30 shapes), 'single' (the 26 single patterns) or names, e.g. Angle,Sine",
    )
    p.add_argument(
        "--methods", default=",".join(METHODS), help=f"comma-separated: {', '.join(METHODS)}"
    )
    p.add_argument(
        "--steps",
        type=int,
        default=None,
        help="training steps of every method (default: "
        + ", ".join(f"{m} {n}" for m, n in DEFAULT_STEPS.items())
        + ")",
    )
    p.add_argument("--points", type=int, default=100, help="training samples per demo")
    p.add_argument("--out", default="eval/results/lasa", help="folder for records and summary")
    p.add_argument("--seed", type=int, default=0, help="first seed")
    p.add_argument(
        "--seeds", type=int, default=1, help="train every pair with seeds SEED .. SEED+N-1"
    )
    p.add_argument(
        "--backend",
        choices=BACKENDS,
        default="local",
        help="one pair after another here, or one Ray task per (shape, method, seed) "
        "(pip install 'stablenode-policy[ray]')",
    )
    p.add_argument(
        "--address",
        help="with --backend ray: the cluster to join (auto, HOST:PORT); default: start a "
        "local instance with --workers CPUs",
    )
    p.add_argument("--workers", type=int, default=2, help="CPUs of a local Ray instance")
    p.add_argument(
        "--variant",
        choices=tuple(LASA_RECIPES),
        default="default",
        help="StableNODE's recipe: 'default' (what wins here, records under OUT/stablenode), "
        "'paper' (the paper's LASA settings as written, under OUT/stablenode-paper) or an "
        "ablation that takes one change back (under OUT/stablenode-VARIANT) (default: default)",
    )
    p.add_argument(
        "--sampling",
        help="comma-separated uniform:N or irregular:N: every method trains on N samples per "
        "demo (evenly spaced, or at random times), records under OUT/MODE-N, and "
        "OUT/sampling.md and sampling.png compare them (default: the benchmark's settings)",
    )
    p.add_argument(
        "--no-verify",
        action="store_true",
        help="skip stablenode verify on the StableNODE checkpoints not verified yet (run by "
        "default; its verdict goes into each record and OUT/certificates.md)",
    )
    p.add_argument("--no-progress", action="store_true", help="hide the progress bars")


def run(args: argparse.Namespace) -> int:
    if args.shapes.strip() == "single":
        shapes = list(SINGLE_SHAPES)
    else:
        shapes = parse_names(args.shapes, SHAPES, "shape(s)")
    methods = parse_names(args.methods, METHODS, "method(s)")
    if args.steps is not None and args.steps < 0:
        raise ValueError(f"--steps must be >= 0, got {args.steps}")
    if not 2 <= args.points <= 1000:
        raise ValueError(f"--points must be in [2, 1000], got {args.points}")
    samplings = [None] if args.sampling is None else parse_sampling(args.sampling)
    for name in ("seeds", "workers"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name} must be >= 1, got {getattr(args, name)}")
    torch.set_num_threads(1)
    written = run_benchmark(
        shapes,
        methods,
        args.out,
        steps=args.steps,
        points=args.points,
        seeds=range(args.seed, args.seed + args.seeds),
        progress=not args.no_progress,
        backend=args.backend,
        address=args.address,
        workers=args.workers,
        samplings=samplings,
        variant=args.variant,
    )
    if args.sampling is None:
        from stablenode_policy.eval.lasa_certify import certificate_table, certify
        from stablenode_policy.eval.lasa_report import (
            common_summary,
            per_shape_table,
            plot_seed_boxplots,
        )

        if not args.no_verify:
            certify(args.out, progress=not args.no_progress)
        md, png = summarize(args.out)
        out = Path(args.out)
        (out / "per_shape.md").write_text(per_shape_table(out))
        (out / "common.md").write_text(common_summary(out))
        plot_seed_boxplots(out, out / "boxplots_seeds.png")
        if any(r["method"] == "stablenode" for r in load_records(out)):
            (out / "certificates.md").write_text(certificate_table(out))
    else:
        for sampling in samplings:
            summarize(sampling_folder(Path(args.out), sampling))
        md, png = summarize_sampling(args.out, samplings)
    skipped = len(shapes) * len(methods) * args.seeds * len(samplings) - len(written)
    print(f"lasa: {len(written)} pair(s) trained, {skipped} already done; {md}, {png}")
    print(md.read_text())
    return 0
