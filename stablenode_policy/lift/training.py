"""Training a Lift StableNODE: the paper's image-to-trajectory model fitted with eq. (10) to a
set of demonstrations, checkpointed and resumable.

:func:`train_lift` takes the demonstrations as arrays (a :class:`LiftTrainingData`, which
:func:`stablenode_policy.datasets.training_data.lift_training_data` reads from a robomimic
HDF5 file), builds the model (:mod:`stablenode_policy.lift.model`), trains it
(:func:`stablenode_policy.train.fit`) and writes ``OUT/model.pt`` atomically every
``checkpoint_every`` steps and at the end, with ``OUT/metrics.jsonl`` (the loss of every step
so far) beside it and, at the end, ``OUT/loss.png``. A checkpoint holds the weights, the
optimizer state, the model and training configuration, the output normalization, the
dataset's ``env_args`` and description, the code revision and the command line, and the
per-dimension range of the training frames' latent initial states (``latent_range``).
``resume`` continues a stopped run from its last checkpoint exactly as if it had not stopped
(batches are drawn per step from the seed).

In an initialized ``torch.distributed`` group, call it on every rank with the same
arguments: all ranks train (and read the checkpoint to resume), rank 0 alone writes.
"""

from __future__ import annotations

import dataclasses
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from stablenode_policy.train import TrainConfig, barrier, rank_and_world, tensorboard_writer

__all__ = [
    "CHECKPOINT_NAME",
    "LOSS_FIGURE_NAME",
    "METRICS_NAME",
    "ROBOSUITE_RECTANGLE",
    "LiftTrainingData",
    "check_out",
    "dataset_rectangle",
    "finished_step",
    "train_lift",
    "training_rectangle",
    "write_metrics",
]

CHECKPOINT_NAME = "model.pt"
METRICS_NAME = "metrics.jsonl"
LOSS_FIGURE_NAME = "loss.png"
#: robosuite's own Lift placement: the cube's centre uniform in +-3 cm on both axes.
ROBOSUITE_RECTANGLE = {"x_range": (-0.03, 0.03), "y_range": (-0.03, 0.03)}
# TrainConfig's fields as they were before any field was added, for checkpoints that predate it.
_TRAIN_DEFAULTS = dataclasses.asdict(TrainConfig())


@dataclasses.dataclass
class LiftTrainingData:
    """What a Lift model trains on.

    Attributes:
        frames: ``(N, 84, 84, 3)`` uint8 frames the plans start from: each whole demo's first
            frame, then (for a re-planning policy) later frames.
        eef_pos: ``N`` end-effector paths, ``(T_i, 3)``, the rest of each demo from its frame.
        gripper: ``N`` gripper channels, ``(T_i,)``.
        whole: How many of the entries are whole demos (the first ``whole``): the output
            normalization is fitted on those.
        shares: ``None``, or ``N`` fractions of the demo's ODE time each path spans (1 for a
            whole demo).
        rect: The cube rectangle the model's attractors are placed in
            (``{"x_range": ..., "y_range": ...}``, :func:`training_rectangle`).
        env_args: The dataset's ``env_args``, kept in the checkpoint.
        info: The dataset's description kept in the checkpoint (``path``, ``names`` of the real
            demos, ``demos``, ``filter_key``, ``augment`` and what else made the set); a resumed
            run must be given the same.
        goals: A task's attractors (:class:`~.model.LiftModelConfig`'s ``goals``), read from
            its demos; the model then also levels the hand, as the tasks' demonstrators do.
            Empty for Lift, whose attractors ``rect`` places.
        yaw: ``N`` headings, ``(T_i,)`` radians from each demo's first, for a task that turns
            the hand (the model then has the heading channel); ``None`` for the rest.
    """

    frames: np.ndarray
    eef_pos: list[np.ndarray]
    gripper: list[np.ndarray]
    whole: int
    shares: list[float] | None
    rect: dict[str, tuple[float, float]]
    env_args: dict[str, Any]
    info: dict[str, Any]
    goals: tuple[tuple[float, ...], ...] = ()
    yaw: list[np.ndarray] | None = None


def dataset_rectangle(env_args: dict[str, Any]) -> dict[str, tuple[float, float]]:
    """The cube rectangle recorded by ``stablenode collect`` (empty for other files)."""
    config = env_args.get("stablenode", {}).get("lift_config", {})
    return {key: tuple(config[key]) for key in ("x_range", "y_range") if key in config}


def training_rectangle(
    env_args: dict[str, Any], rect: tuple[float, float] | None = None
) -> tuple[dict[str, tuple[float, float]], str | None]:
    """The cube rectangle a model trains for, and a warning when it is a guess.

    The dataset's own (``stablenode collect`` records it), else ``rect`` (half-widths, as
    ``--rect``), else robosuite's default placement (:data:`ROBOSUITE_RECTANGLE`) with a
    warning: robomimic's released files do not say where their cubes were placed. A ``rect``
    that contradicts the dataset's is an error.

    Example:
        >>> training_rectangle({}, rect=(0.05, 0.02))
        ({'x_range': (-0.05, 0.05), 'y_range': (-0.02, 0.02)}, None)
    """
    recorded = dataset_rectangle(env_args)
    given = None
    if rect is not None:
        hx, hy = (float(v) for v in rect)
        given = {"x_range": (-hx, hx), "y_range": (-hy, hy)}
    if recorded:
        if given is not None and any(
            key in recorded and not np.allclose(recorded[key], given[key]) for key in given
        ):
            raise ValueError(
                f"--rect {rect[0]:g} {rect[1]:g}, but the dataset records its cube rectangle "
                f"as {recorded}; leave --rect out"
            )
        return recorded, None
    if given is not None:
        return given, None
    lo, hi = ROBOSUITE_RECTANGLE["x_range"]
    return dict(ROBOSUITE_RECTANGLE), (
        f"the dataset does not record its cube rectangle (not written by stablenode collect) "
        f"and no --rect was given: training for robosuite's default placement, x and y in "
        f"[{lo:g}, {hi:g}] m"
    )


def write_metrics(out: Path, losses: list[float], final: bool = True) -> None:
    """``OUT/metrics.jsonl`` (one ``{"step", "loss"}`` line per step, replaced atomically) and,
    when ``final``, ``OUT/loss.png``, the loss curve."""
    tmp = out / ".metrics.jsonl.tmp"
    tmp.write_text("".join(f'{{"step": {i + 1}, "loss": {v!r}}}\n' for i, v in enumerate(losses)))
    os.replace(tmp, out / METRICS_NAME)
    if not final or not losses:
        return
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from stablenode_policy.records import save_figure

    fig, ax = plt.subplots(figsize=(6, 3.5))
    steps = np.arange(1, len(losses) + 1)
    ax.plot(steps, losses, lw=0.8, color="0.6", label="per step")
    window = min(20, len(losses))
    smooth = np.convolve(losses, np.ones(window) / window, mode="valid")
    ax.plot(steps[window - 1 :], smooth, lw=1.5, color="C0", label=f"mean of {window}")
    ax.set(xlabel="step", ylabel="loss (eq. 10)", yscale="log", title=f"{out.name}: training loss")
    ax.legend()
    fig.tight_layout()
    save_figure(fig, out / LOSS_FIGURE_NAME)


def check_out(out: str | Path, resume: bool, force: bool) -> Path:
    """The checkpoint path ``out/model.pt``, after checking that a run may write it."""
    path = Path(out) / CHECKPOINT_NAME
    if resume and force:
        raise ValueError("give --resume or --force, not both")
    if path.exists() and not (resume or force):
        raise ValueError(
            f"{path} exists; pass --resume to continue that run or --force to start over"
        )
    return path


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    return value


def _made_of(info: dict[str, Any]) -> dict[str, Any]:
    """What a resumed run's data must share with the checkpoint's (from its description)."""
    return {
        "demos": info["names"],
        "augment": info.get("augment", 0),
        "augment_rect": info.get("augment_rect"),
        "augment_map": info.get("augment_map", "fitted"),
        "augment_arm": info.get("augment_arm", False),
        "replan_every": info.get("replan_every", 0),
        "replan_data": (info.get("replan_data") or {}).get("names"),
    }


def _train_settings(saved: dict[str, Any] | TrainConfig) -> dict[str, Any]:
    """A run's training settings but its steps (which ``--resume`` may grow); a saved dict's
    fields added since it was written take their (old behaviour) defaults."""
    if isinstance(saved, TrainConfig):
        return {**dataclasses.asdict(saved), "steps": None}
    return {**_TRAIN_DEFAULTS, **saved, "steps": None}


def _saved_settings(ckpt: dict[str, Any]) -> dict[str, Any]:
    """What a checkpoint was trained with, as a resumed run must match it: the model and
    training configurations (through their classes, so fields added since take their
    defaults) and what its data was made of."""
    from stablenode_policy.lift.model import LiftModelConfig

    return {
        "model_config": LiftModelConfig.from_dict(ckpt["model_config"]).to_dict(),
        "train_config": _train_settings(ckpt["train_config"]),
        **_made_of(ckpt["dataset"]),
    }


def finished_step(
    path: str | Path,
    train_config: TrainConfig,
    dataset_info: dict[str, Any],
    model_overrides: dict[str, Any] | None = None,
) -> int | None:
    """The steps of the finished run at ``path`` when ``--resume`` has nothing to do, told
    without building its data (thousands of synthetic demos are rendered): ``train_config``'s
    steps reached, and the same training settings, model options and data description
    (``dataset_info``: the fields of a training set's ``info`` that name the file, its demos
    and what was made of them). ``None`` when any differs or cannot be told, leaving
    :func:`train_lift` to build the data and check it all (and refuse a changed run)."""
    from stablenode_policy.checkpoint import load_checkpoint

    ckpt = load_checkpoint(path, kind="lift")
    dataset = ckpt.get("dataset") or {}
    if not {"step", "train_config", "model_config"} <= set(ckpt) or "names" not in dataset:
        return None
    step, saved = int(ckpt["step"]), _saved_settings(ckpt)
    now = {"train_config": _train_settings(train_config), **_made_of(dataset_info)}
    same = (
        step >= train_config.steps
        and all(_jsonable(saved[k]) == _jsonable(now[k]) for k in now)
        and all(
            _jsonable(saved["model_config"].get(k)) == _jsonable(v)
            for k, v in (model_overrides or {}).items()
        )
        and all(dataset.get(k) == dataset_info.get(k) for k in ("path", "filter_key", "task"))
    )
    return step if same else None


def train_lift(
    data: LiftTrainingData,
    out: str | Path,
    model_overrides: dict[str, Any] | None = None,
    train_config: TrainConfig | None = None,
    *,
    resume: bool = False,
    force: bool = False,
    checkpoint_every: int = 50,
    tensorboard: bool = False,
    progress: bool = True,
    command: str = "",
    device: str | torch.device = "cpu",
) -> Path:
    """Trains (or resumes) a Lift StableNODE on ``data``; returns the checkpoint path.

    Args:
        data: The demonstrations.
        out: Output folder; the checkpoint is ``out/model.pt``.
        model_overrides: :class:`~stablenode_policy.lift.model.LiftModelConfig` fields.
        train_config: ``None``: the default recipe,
            :data:`~stablenode_policy.lift.model.LIFT_TRAIN`.
        resume: Continue from ``out/model.pt``; its configuration and data must match
            (``steps`` may grow).
        force: Start over even if ``out/model.pt`` exists.
        checkpoint_every: Steps between checkpoints.
        tensorboard: Also log the loss to ``out/tensorboard``.
        progress: Show a progress bar.
        command: The command line, recorded in the checkpoint.
        device: Where to train; the checkpoint holds CPU tensors whatever it is.
    """
    from stablenode_policy.checkpoint import code_revision, load_checkpoint, save_checkpoint
    from stablenode_policy.checks import check_int
    from stablenode_policy.encoders import images_to_tensor
    from stablenode_policy.lift.model import (
        LIFT_TRAIN,
        LiftModelConfig,
        OutputNormalization,
        build_lift_model,
    )
    from stablenode_policy.lift.targets import fit_normalization, prepare_targets
    from stablenode_policy.train import fit

    rank = rank_and_world()[0]
    device = torch.device(device)
    checkpoint_every = check_int("--checkpoint-every", checkpoint_every, 1)
    train_config = train_config or LIFT_TRAIN
    out = Path(out)
    path = check_out(out, resume, force)

    task = {"goals": data.goals, "level": True, "yaw": data.yaw is not None} if data.goals else {}
    config = LiftModelConfig(**{**data.rect, **task, **(model_overrides or {})})
    w = data.whole
    norm = fit_normalization(config, data.eef_pos[:w], data.gripper[:w])
    targets = torch.as_tensor(
        prepare_targets(config, norm, data.eef_pos, data.gripper, data.shares, data.yaw),
        dtype=torch.float32,
    )
    images = images_to_tensor(data.frames)
    t = torch.linspace(0.0, 1.0, config.samples)

    torch.manual_seed(train_config.seed)
    model = build_lift_model(config, norm)
    model.encoder.set_input_mean(images)
    model.to(device)
    images, targets, t = images.to(device), targets.to(device), t.to(device)
    optimizer = torch.optim.Adam(model.parameters(), lr=train_config.lr)
    losses: list[float] = []
    start_step, elapsed, cpu_elapsed = 0, 0.0, 0.0
    if resume and path.exists():
        ckpt = load_checkpoint(path, kind="lift", require=("optimizer", "step", "train_config"))
        # --steps may grow (train a finished run further); nothing else may change.
        saved = _saved_settings(ckpt)
        now = {
            "model_config": config.to_dict(),
            "train_config": _train_settings(train_config),
            **_made_of(data.info),
        }
        changed = sorted(key for key in now if _jsonable(saved[key]) != _jsonable(now[key]))
        if changed:
            raise ValueError(f"{path} was trained with other {changed}; --force starts over")
        model.load_state_dict(ckpt["state_dict"])
        optimizer.load_state_dict(ckpt["optimizer"])
        norm = OutputNormalization.from_dict(ckpt["normalization"])
        start_step, losses = int(ckpt["step"]), list(ckpt["losses"])
        elapsed = float(ckpt.get("train_seconds", 0.0))
        cpu_elapsed = float(ckpt.get("train_cpu_seconds", 0.0))
    # Every rank has read the checkpoint before rank 0 may replace it.
    barrier()
    if start_step >= train_config.steps:
        if rank == 0:
            print(f"{path}: already trained for {start_step} steps")
        return path

    writer = tensorboard_writer(out) if tensorboard and rank == 0 else None
    t_start, c_start = time.perf_counter(), time.process_time()

    def save(step: int) -> None:
        with torch.no_grad():
            x0 = model.encode(images)
        save_checkpoint(
            path,
            "lift",
            model_config=config.to_dict(),
            state_dict=model.state_dict(),
            optimizer=optimizer.state_dict(),
            normalization=norm.to_dict(),
            train_config=dataclasses.asdict(train_config),
            step=step,
            losses=losses,
            # The latent initial states of the training frames, per dimension.
            latent_range={"low": x0.min(0).values.tolist(), "high": x0.max(0).values.tolist()},
            train_seconds=elapsed + time.perf_counter() - t_start,
            # This process's CPU time in training (all threads): the peers' common currency.
            train_cpu_seconds=cpu_elapsed + time.process_time() - c_start,
            dataset=data.info,
            env_args=data.env_args,
            revision=code_revision(),
            command=command,
        )

    def on_step(step: int, loss: float) -> None:
        losses.append(loss)
        if writer is not None:
            writer.add_scalar("loss", loss, step)
        if rank == 0 and ((step + 1) % checkpoint_every == 0 or step + 1 == train_config.steps):
            save(step + 1)
            write_metrics(out, losses, final=step + 1 == train_config.steps)

    shares = data.shares
    fit(
        model,
        images,
        targets,
        t,
        train_config,
        progress=progress,
        on_step=on_step,
        optimizer=optimizer,
        start_step=start_step,
        shares=None if shares is None else torch.tensor(shares, dtype=torch.float32),
    )
    if writer is not None:
        writer.close()
    # The last checkpoint is written before any rank returns its path.
    barrier()
    return path
