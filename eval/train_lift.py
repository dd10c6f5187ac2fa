"""``stablenode train``: fit the image-to-trajectory StableNODE to Lift demonstrations.

Reads the first ``--demos`` demos of a robomimic HDF5 file (ours or robomimic's), builds the
paper's model (:mod:`stablenode_policy.lift.model`), trains it with eq. (10) and writes
``OUT/model.pt`` atomically every ``--checkpoint-every`` steps and at the end. A checkpoint holds
the weights, the optimizer state, the model and training configuration, the output
normalization, the dataset's ``env_args``, the code revision and the command line;
the per-dimension range of the training frames' latent initial states (``latent_range``);
``--resume`` continues a stopped run from its last checkpoint exactly as if it had not stopped
(batches are drawn per step from the seed). The cube rectangle the attractors are placed in is
read from the dataset (``env_args["stablenode"]``), the paper's when the file does not say.

``--device cuda`` trains on the GPU; checkpoints always hold CPU tensors, so a run resumes on
either device. Launched by ``torchrun --nproc-per-node N`` (``WORLD_SIZE`` > 1), the command
trains data-parallel (:func:`~stablenode_policy.train.fit`): the ``N`` processes split every
batch, with ``gloo`` on the CPU and ``nccl`` on the GPU (rank ``r`` on ``cuda:LOCAL_RANK``),
and only rank 0 writes the checkpoint and the TensorBoard log and prints.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import os
import shlex
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch

from stablenode_policy.checks import check_int, check_number
from stablenode_policy.train import rank_and_world

__all__ = ["CHECKPOINT_NAME", "add_arguments", "dataset_rectangle", "run", "train_lift"]

CHECKPOINT_NAME = "model.pt"


def dataset_rectangle(env_args: dict[str, Any]) -> dict[str, tuple[float, float]]:
    """The cube rectangle recorded by ``stablenode collect`` (empty for other files)."""
    config = env_args.get("stablenode", {}).get("lift_config", {})
    return {key: tuple(config[key]) for key in ("x_range", "y_range") if key in config}


def train_lift(
    dataset: str | Path,
    out: str | Path,
    n_demos: int,
    model_overrides: dict[str, Any] | None = None,
    train_config: Any = None,
    *,
    resume: bool = False,
    force: bool = False,
    checkpoint_every: int = 50,
    augment: int = 0,
    tensorboard: bool = False,
    progress: bool = True,
    command: str = "",
    device: str | torch.device = "cpu",
) -> Path:
    """Trains (or resumes) a Lift StableNODE; returns the checkpoint path.

    Args:
        dataset: robomimic HDF5 file.
        out: Output folder; the checkpoint is ``out/model.pt``.
        n_demos: Demos to train on (the file's first ``n_demos``).
        model_overrides: :class:`~stablenode_policy.lift.model.LiftModelConfig` fields.
        train_config: A :class:`~stablenode_policy.train.TrainConfig`.
        resume: Continue from ``out/model.pt``; its configuration must match.
        force: Start over even if ``out/model.pt`` exists.
        checkpoint_every: Steps between checkpoints.
        augment: Synthetic demos to add, the cube moved in real demos' first frames
            (:func:`~stablenode_policy.datasets.augment.augment_demos`, seeded by the train seed).
        tensorboard: Also log the loss to ``out/tensorboard``.
        progress: Show a progress bar.
        command: The command line, recorded in the checkpoint.
        device: Where to train; the checkpoint holds CPU tensors whatever it is.

    In an initialized ``torch.distributed`` group, call it on every rank with the same
    arguments: all ranks train (and read the checkpoint to resume), rank 0 alone writes.
    """
    from stablenode_policy.checkpoint import code_revision, load_checkpoint, save_checkpoint
    from stablenode_policy.datasets import load_demos
    from stablenode_policy.encoders import images_to_tensor
    from stablenode_policy.lift.model import (
        LiftModelConfig,
        OutputNormalization,
        build_lift_model,
        fit_normalization,
        prepare_targets,
    )
    from stablenode_policy.train import TrainConfig, fit

    rank = rank_and_world()[0]
    device = torch.device(device)
    n_demos = check_int("--demos", n_demos, 1)
    augment = check_int("--augment", augment, 0)
    checkpoint_every = check_int("--checkpoint-every", checkpoint_every, 1)
    train_config = train_config or TrainConfig(steps=1000, k=15.0, batch_size=120)
    out = Path(out)
    path = out / CHECKPOINT_NAME
    if resume and force:
        raise ValueError("give --resume or --force, not both")
    if path.exists() and not (resume or force):
        raise ValueError(
            f"{path} exists; pass --resume to continue that run or --force to start over"
        )

    demos = load_demos(dataset, max_demos=n_demos)
    if len(demos) < n_demos:
        raise ValueError(f"--demos {n_demos}, but {dataset} holds only {len(demos)} demos")
    real_names, rect = list(demos.names), dataset_rectangle(demos.env_args)
    if augment:
        from stablenode_policy.datasets.augment import augment_demos

        demos = augment_demos(demos, augment, rect, train_config.seed)
    config = LiftModelConfig(**{**rect, **(model_overrides or {})})
    norm = fit_normalization(config, demos.eef_pos, demos.gripper)
    targets = torch.as_tensor(
        prepare_targets(config, norm, demos.eef_pos, demos.gripper), dtype=torch.float32
    )
    images = images_to_tensor(demos.first_frames)
    t = torch.linspace(0.0, 1.0, config.samples)

    torch.manual_seed(train_config.seed)
    model = build_lift_model(config, norm)
    model.encoder.set_input_mean(images)
    model.to(device)
    images, targets, t = images.to(device), targets.to(device), t.to(device)
    optimizer = torch.optim.Adam(model.parameters(), lr=train_config.lr)
    losses: list[float] = []
    start_step, elapsed = 0, 0.0
    dataset_info = {
        "path": str(dataset),
        "names": real_names,
        "demos": n_demos,
        "augment": augment,
    }
    if resume and path.exists():
        ckpt = load_checkpoint(path, kind="lift", require=("optimizer", "step", "train_config"))
        # --steps may grow (train a finished run further); nothing else may change.
        saved = {
            "model_config": ckpt["model_config"],
            "train_config": {**ckpt["train_config"], "steps": None},
            "demos": ckpt["dataset"]["names"],
            "augment": ckpt["dataset"].get("augment", 0),
        }
        now = {
            "model_config": config.to_dict(),
            "train_config": {**dataclasses.asdict(train_config), "steps": None},
            "demos": real_names,
            "augment": augment,
        }
        changed = sorted(key for key in now if _jsonable(saved[key]) != _jsonable(now[key]))
        if changed:
            raise ValueError(f"{path} was trained with other {changed}; --force starts over")
        model.load_state_dict(ckpt["state_dict"])
        optimizer.load_state_dict(ckpt["optimizer"])
        norm = OutputNormalization.from_dict(ckpt["normalization"])
        start_step, losses = int(ckpt["step"]), list(ckpt["losses"])
        elapsed = float(ckpt.get("train_seconds", 0.0))
    # Every rank has read the checkpoint before rank 0 may replace it.
    _barrier()
    if start_step >= train_config.steps:
        if rank == 0:
            print(f"{path}: already trained for {start_step} steps")
        return path

    writer = _tensorboard_writer(out) if tensorboard and rank == 0 else None
    t_start = time.perf_counter()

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
            dataset=dataset_info,
            env_args=demos.env_args,
            revision=code_revision(),
            command=command,
        )

    def on_step(step: int, loss: float) -> None:
        losses.append(loss)
        if writer is not None:
            writer.add_scalar("loss", loss, step)
        if rank == 0 and ((step + 1) % checkpoint_every == 0 or step + 1 == train_config.steps):
            save(step + 1)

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
    )
    if writer is not None:
        writer.close()
    if start_step >= train_config.steps and rank == 0:  # nothing ran
        save(start_step)
    # The last checkpoint is written before any rank returns its path.
    _barrier()
    return path


def _barrier() -> None:
    if rank_and_world()[1] > 1:
        torch.distributed.barrier()


@contextlib.contextmanager
def _process_group(device: str) -> Iterator[torch.device]:
    """Joins the ``torchrun`` job that launched this process, if any (``WORLD_SIZE`` > 1),
    for the duration; yields the device this process trains on."""
    if device == "cuda" and not torch.cuda.is_available():
        raise ValueError(
            "--device cuda, but torch.cuda.is_available() is False: no usable GPU, or a "
            f"CPU-only torch build ({torch.__version__}); use --device cpu"
        )
    try:
        world = int(os.environ.get("WORLD_SIZE", "1"))
        local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    except ValueError:
        raise ValueError(
            f"WORLD_SIZE and LOCAL_RANK must be ints (torchrun sets them), got "
            f"{os.environ.get('WORLD_SIZE')!r} and {os.environ.get('LOCAL_RANK')!r}"
        ) from None
    dist = torch.distributed
    if world <= 1 or (dist.is_available() and dist.is_initialized()):  # one process, or joined
        yield torch.device(device)
        return
    if not dist.is_available():
        raise ValueError(f"WORLD_SIZE {world}, but this torch build has no torch.distributed")
    if device == "cuda":
        if local_rank >= torch.cuda.device_count():
            raise ValueError(
                f"LOCAL_RANK {local_rank}, but this machine has {torch.cuda.device_count()} "
                "GPUs: run at most one process per GPU (--nproc-per-node)"
            )
        torch.cuda.set_device(local_rank)
    torch.distributed.init_process_group("nccl" if device == "cuda" else "gloo")
    try:
        yield torch.device("cuda", local_rank) if device == "cuda" else torch.device("cpu")
    finally:
        torch.distributed.destroy_process_group()


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    return value


def _tensorboard_writer(out: Path) -> Any:
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        try:
            from tensorboardX import SummaryWriter
        except ImportError:
            raise ValueError(
                "--tensorboard needs the tensorboard (or tensorboardX) package installed"
            ) from None
    return SummaryWriter(str(out / "tensorboard"))


def add_arguments(p: argparse.ArgumentParser) -> None:
    from stablenode_policy.lift.model import GRIPPER_MODES

    p.add_argument("--dataset", type=Path, default=Path("datasets/lift_scripted.hdf5"))
    p.add_argument("--demos", type=int, default=120, help="demos to train on (file order)")
    p.add_argument("--out", type=Path, default=Path("runs/lift120"), help="output folder")
    p.add_argument("--gripper", choices=GRIPPER_MODES, default="privileged")
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--batch-size", type=int, default=120, help="demos per step (N_B)")
    p.add_argument("--samples", type=int, default=25, help="points per trajectory (N_S)")
    p.add_argument("--k", type=float, default=15.0, help="initial-point weight of eq. (10)")
    p.add_argument(
        "--k-end",
        type=float,
        default=0.0,
        help="weight of an end-point term |z(t_N) - z_d(t_N)|^2 (not in the paper; default 0)",
    )
    p.add_argument("--eps", type=float, default=1e-4)
    p.add_argument("--s", type=float, default=10.0)
    p.add_argument("--alpha", type=float, default=1.0)
    p.add_argument(
        "--encoder",
        choices=("linear", "keypoints"),
        default="linear",
        help="linear: the paper's plain CNN, stride 2, channels 32,32,64,64; keypoints: a "
        "spatial soft-argmax head, strides 2,2,1,1, 16 channels",
    )
    p.add_argument("--channels", type=int, nargs=4, help="the encoder's conv widths")
    p.add_argument("--hidden", type=int, nargs="+", help="nominal MLP widths (default 128 128)")
    p.add_argument("--icnn-hidden", type=int, nargs="+", help="ICNN widths (default 32 32)")
    p.add_argument("--flow-hidden", type=int, nargs="+", help="coupling widths (default 64 64)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.add_argument(
        "--device",
        choices=("cpu", "cuda"),
        default="cpu",
        help="where to train; under torchrun with cuda, each process uses cuda:LOCAL_RANK",
    )
    p.add_argument("--checkpoint-every", type=int, default=50)
    p.add_argument(
        "--augment",
        type=int,
        default=0,
        metavar="N",
        help="add N synthetic demos: the cube moved in real demos' first frames, their paths "
        "bent to reach it (for few-shot training)",
    )
    p.add_argument("--resume", action="store_true", help="continue OUT/model.pt")
    p.add_argument("--force", action="store_true", help="start over, replacing OUT/model.pt")
    p.add_argument("--tensorboard", action="store_true", help="log the loss to OUT/tensorboard")
    p.add_argument("--no-progress", action="store_true")


def run(args: argparse.Namespace) -> int:
    from stablenode_policy.train import TrainConfig

    if args.threads is not None:
        torch.set_num_threads(check_int("--threads", args.threads, 1))
    for name in ("eps", "s", "alpha", "lr"):
        check_number(f"--{name}", getattr(args, name), 0, strict=True, finite=True)
    for name in ("k", "k_end"):
        check_number(f"--{name.replace('_', '-')}", getattr(args, name), 0, finite=True)
    check_int("--batch-size", args.batch_size, 1)
    check_int("--steps", args.steps, 0)
    config = TrainConfig(
        steps=args.steps,
        lr=args.lr,
        batch_size=args.batch_size,
        k=args.k,
        k_end=args.k_end,
        seed=args.seed,
    )
    overrides = {
        "gripper": args.gripper,
        "samples": args.samples,
        "eps": args.eps,
        "s": args.s,
        "alpha": args.alpha,
        "encoder_head": args.encoder,
    }
    if args.encoder == "keypoints":
        overrides |= {"channels": (16, 16, 16, 16), "strides": (2, 2, 1, 1)}
    for flag, field in (
        ("channels", "channels"),
        ("hidden", "nominal_hidden"),
        ("icnn_hidden", "icnn_hidden"),
        ("flow_hidden", "flow_hidden"),
    ):
        widths = getattr(args, flag)
        if widths is not None:
            if min(widths) < 1:
                raise ValueError(f"--{flag.replace('_', '-')} widths must be >= 1, got {widths}")
            overrides[field] = tuple(widths)
    with _process_group(args.device) as device:
        path = train_lift(
            args.dataset,
            args.out,
            args.demos,
            overrides,
            config,
            resume=args.resume,
            force=args.force,
            checkpoint_every=args.checkpoint_every,
            augment=args.augment,
            tensorboard=args.tensorboard,
            progress=not args.no_progress,
            command=shlex.join(["stablenode", *getattr(args, "argv", sys.argv[1:])]),
            device=device,
        )
        if rank_and_world()[0] != 0:
            return 0
    from stablenode_policy.checkpoint import load_checkpoint

    ckpt = load_checkpoint(path, kind="lift")
    last = np.mean(ckpt["losses"][-20:]) if ckpt["losses"] else float("nan")
    print(
        f"wrote {path}: {ckpt['step']} steps in {ckpt['train_seconds']:.0f} s, "
        f"final loss {last:.4f}"
    )
    return 0
