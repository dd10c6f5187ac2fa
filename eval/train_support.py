"""What ``stablenode train`` reads and writes around its loop
(:func:`~stablenode_policy.eval.train_lift.train_lift`): the cube rectangle a model trains
for, the metrics and loss curve beside the checkpoint, TensorBoard, and the ``torchrun``
process group it joins.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch

from stablenode_policy.train import rank_and_world

__all__ = [
    "LOSS_FIGURE_NAME",
    "METRICS_NAME",
    "ROBOSUITE_RECTANGLE",
    "barrier",
    "dataset_rectangle",
    "jsonable",
    "process_group",
    "tensorboard_writer",
    "training_rectangle",
    "write_metrics",
]

METRICS_NAME = "metrics.jsonl"
LOSS_FIGURE_NAME = "loss.png"
#: robosuite's own Lift placement: the cube's centre uniform in +-3 cm on both axes.
ROBOSUITE_RECTANGLE = {"x_range": (-0.03, 0.03), "y_range": (-0.03, 0.03)}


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
    that contradicts the dataset's is an error."""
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

    from stablenode_policy.eval.figures import save_figure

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


def barrier() -> None:
    if rank_and_world()[1] > 1:
        torch.distributed.barrier()


@contextlib.contextmanager
def process_group(device: str) -> Iterator[torch.device]:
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


def jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    return value


def tensorboard_writer(out: Path) -> Any:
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
