"""Training: one readable loop that fits a StableNODE to demonstrated trajectories.

The loss is eq. (10): the average Hausdorff distance between the generated and the
demonstrated trajectory plus ``k`` times the squared initial-point error (``k = 0`` for LASA,
where the initial point is given exactly by the identity input map). ``loss="mse"`` swaps the
Hausdorff term for the time-aligned mean squared error, which the Deep Stable Dynamics baseline
trains with.

Under ``torchrun`` (an initialized ``torch.distributed`` process group of ``W > 1`` ranks) the
same loop trains data-parallel: every rank draws the same batch and trains on its share of it,
and the steps equal those of one process up to float round-off.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import torch
from torch import Tensor
from tqdm.auto import tqdm

from .checks import check_int, check_number
from .losses import initial_point_loss, mse_trajectory_loss, trajectory_loss
from .model import StableNODE

__all__ = [
    "LOSSES",
    "TrainConfig",
    "at_shares",
    "barrier",
    "fit",
    "learning_rate",
    "process_group",
    "rank_and_world",
    "shooting_windows",
    "tensorboard_writer",
]

LOSSES = ("ahd", "mse")


@dataclasses.dataclass(frozen=True, kw_only=True)
class TrainConfig:
    r"""Optimization settings (saved beside the weights by the commands that train).

    Attributes:
        steps: optimizer steps.
        lr: Adam learning rate.
        lr_end: ``None``: ``lr`` throughout. A number: the rate falls from ``lr`` at the first
            step to ``lr_end`` at the last along a half cosine,
            :math:`\eta_k = \eta_{end} + (\eta - \eta_{end})(1 + \cos(\pi k / (K - 1))) / 2`
            for step ``k`` of ``K`` (:func:`learning_rate`).
        batch_size: demos per step (``N_B``); ``None`` uses all of them every step.
        k: weight of the initial-point term of eq. (10).
        k_end: weight of an end-point term of the ``"ahd"`` loss (not in the paper; see
            :func:`~stablenode_policy.losses.trajectory_loss`); ``"mse"`` refuses it.
        grad_clip: clip the global gradient norm to this value; ``None`` disables.
        seed: seed of the batch sampler.
        loss: ``"ahd"`` (eq. 8, time-invariant) or ``"mse"`` (time-aligned: the demos must
            be sampled at the output times ``t``).
    """

    steps: int = 1000
    lr: float = 1e-3
    lr_end: float | None = None
    batch_size: int | None = None
    k: float = 0.0
    k_end: float = 0.0
    grad_clip: float | None = 10.0
    seed: int = 0
    loss: str = "ahd"

    def __post_init__(self) -> None:
        object.__setattr__(self, "steps", check_int("steps", self.steps, 0))
        check_number("lr", self.lr, 0, strict=True)
        if self.lr_end is not None:
            check_number("lr_end", self.lr_end, 0, strict=True, what="None or a positive number")
        if self.batch_size is not None:
            batch = check_int("batch_size", self.batch_size, 1, what="None or an int >= 1")
            object.__setattr__(self, "batch_size", batch)
        for name in ("k", "k_end"):
            check_number(name, getattr(self, name), 0)
        if self.grad_clip is not None:
            what = "None or a positive number"
            check_number("grad_clip", self.grad_clip, 0, strict=True, what=what)
        if self.loss not in LOSSES:
            raise ValueError(f"loss must be one of {LOSSES}, got {self.loss!r}")
        if self.loss == "mse" and self.k_end:
            raise ValueError(
                f"k_end weights an end-point term of the 'ahd' loss; the time-aligned 'mse' loss "
                f"already matches the end point, got k_end={self.k_end!r} with loss='mse'"
            )


def learning_rate(config: TrainConfig, step: int) -> float:
    """The learning rate of step ``step`` (0-based) of ``config.steps`` (``TrainConfig.lr_end``)."""
    if config.lr_end is None or config.steps < 2:
        return config.lr
    phase = min(step, config.steps - 1) / (config.steps - 1)
    return config.lr_end + (config.lr - config.lr_end) * (1 + math.cos(math.pi * phase)) / 2


def fit(
    model: StableNODE,
    inputs: Tensor,
    demos: Tensor,
    t: Tensor,
    config: TrainConfig,
    demo_mask: Tensor | None = None,
    progress: bool = True,
    on_step: Callable[[int, float], None] | None = None,
    *,
    optimizer: torch.optim.Optimizer | None = None,
    start_step: int = 0,
    augment: Callable[[Tensor, torch.Generator], Tensor] | None = None,
    shares: Tensor | None = None,
) -> list[float]:
    """Fit ``model`` so that ``model(inputs[i], t)`` traces ``demos[i]``.

    Arguments:
        model: the StableNODE to train (in place).
        inputs: observations ``y``, ``(N, ...)``: initial states for an identity input map,
            images for an encoder.
        demos: demonstrated output trajectories, ``(N, M, d)`` (padded, see ``demo_mask``).
        t: output times of the generated trajectory, ``(T,)``.
        config: optimization settings.
        demo_mask: optional bool ``(N, M)`` marking the valid samples of padded demos.
        progress: show a progress bar with the running loss.
        on_step: called as ``on_step(step, loss)`` after every step.
        optimizer: an optimizer over ``model.parameters()`` (to resume with its state);
            default: a fresh Adam with ``config.lr``.
        start_step: first step to run (a resumed run passes the steps already done).
        augment: ``augment(inputs, generator) -> inputs`` applied to each batch's inputs.
        shares: optional ``(N,)`` in ``(0, 1]``: demo ``i`` spans only that share of
            ``t``'s span, and is compared with the trajectory generated at times
            ``t_0 + shares[i] (t - t_0)``, linear in time between the solve's outputs ``t`` as
            the Euler solver is between its steps (:func:`at_shares`). Default: every demo
            spans all of ``t``.

    Every step draws its batch (and augmentation) from a generator seeded by
    ``(config.seed, step)``, so a run resumed at any step continues exactly as the
    uninterrupted run would.

    In a ``torch.distributed`` process group of ``W > 1`` ranks (call ``fit`` on every rank,
    with the same model, data and config), each rank draws the same batch and augmentation,
    runs the model (wrapped in ``DistributedDataParallel``) on its shard ``idx[rank::W]`` and
    gets the gradient of the full-batch loss; ``on_step`` and the returned losses see the
    full-batch loss on every rank, and only rank 0 shows the progress bar.

    Returns:
        The loss of every step run.
    """
    n = demos.shape[0]
    if inputs.shape[0] != n:
        raise ValueError(f"inputs hold {inputs.shape[0]} demos but demos hold {n}")
    if config.loss == "mse" and demos.shape[1] != t.shape[0]:
        raise ValueError(
            f"loss='mse' compares time-aligned samples: demos hold {demos.shape[1]} samples "
            f"but t has {t.shape[0]} times"
        )
    if shares is not None:
        shares = torch.as_tensor(shares, dtype=t.dtype, device=t.device)
        if shares.shape != (n,) or not ((shares > 0) & (shares <= 1)).all():
            raise ValueError(f"shares must be ({n},) values in (0, 1], got {shares}")
    batch = n if config.batch_size is None else min(config.batch_size, n)
    check_int("start_step", start_step, 0)
    rank, world = rank_and_world()
    if world > 1 and world > batch:
        raise ValueError(
            f"{world} processes cannot share batches of {batch} demos: every process needs at "
            f"least one; use a batch size >= {world} or at most {batch} processes"
        )
    net = model if world == 1 else _data_parallel(model)
    opt = optimizer or torch.optim.Adam(model.parameters(), lr=config.lr)
    losses: list[float] = []
    model.train()
    bar = tqdm(
        range(start_step, config.steps),
        desc="train",
        disable=not progress or rank != 0,
        dynamic_ncols=True,
        initial=start_step,
        total=config.steps,
    )
    for step in bar:
        gen = torch.Generator().manual_seed(config.seed * 1_000_003 + step)
        idx = torch.randperm(n, generator=gen)[:batch] if batch < n else torch.arange(n)
        y = inputs[idx] if augment is None else augment(inputs[idx], gen)
        if world > 1:
            # The whole batch is drawn and augmented on every rank, so the random draws are
            # those of one process; each rank then trains on its share.
            idx, y = idx[rank::world], y[rank::world]
        z = net(y, t)
        if shares is not None:
            z = at_shares(z, t, shares[idx])
        mask = None if demo_mask is None else demo_mask[idx]
        if config.loss == "mse":
            loss = mse_trajectory_loss(z, demos[idx], demo_mask=mask)
            if config.k:
                loss = loss + config.k * initial_point_loss(z[:, 0], demos[idx, 0]).mean()
        else:
            loss = trajectory_loss(z, demos[idx], k=config.k, demo_mask=mask, k_end=config.k_end)
        if world == 1:
            objective, value = loss, loss.item()
        else:
            # Both losses are means over demos, so the full-batch loss is the sum over ranks of
            # share_r * (shard mean)_r with share_r = len(shard_r) / batch. DDP averages the
            # ranks' gradients, (1/W) sum_r grad(W share_r mean_r) = sum_r share_r grad(mean_r):
            # exactly the full-batch gradient, for any split (batch % W != 0 included).
            share = len(idx) / batch
            total = loss.detach() * share
            torch.distributed.all_reduce(total, op=torch.distributed.ReduceOp.SUM)
            objective, value = loss * (world * share), total.item()
        if not math.isfinite(value):  # the same value on every rank: all stop together
            raise FloatingPointError(f"loss became {value} at step {step}")
        opt.zero_grad(set_to_none=True)
        objective.backward()
        if config.lr_end is not None:  # a function of the step alone: resumes exactly
            for group in opt.param_groups:
                group["lr"] = learning_rate(config, step)
        if config.grad_clip is not None:
            torch.nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip)
        opt.step()
        losses.append(value)
        bar.set_postfix(loss=f"{losses[-1]:.4f}", nfe=model.nfe)
        if on_step is not None:
            on_step(step, losses[-1])
    model.eval()
    return losses


def at_shares(z: Tensor, t: Tensor, shares: Tensor) -> Tensor:
    r"""Trajectories ``z`` ``(B, T, d)`` at the times ``t`` ``(T,)``, read at
    :math:`t_0 + s_b (t - t_0)` for each row ``b``'s share :math:`s_b \in (0, 1]` ``(B,)``:
    linear interpolation between neighbouring outputs. Shape ``(B, T, d)``."""
    u = t[0] + shares[:, None] * (t - t[0])  # (B, T), within [t_0, t_end]
    i = torch.searchsorted(t, u.contiguous(), right=True).sub(1).clamp(0, len(t) - 2)
    w = ((u - t[i]) / (t[i + 1] - t[i])).unsqueeze(-1)
    rows = torch.arange(z.shape[0], device=z.device)[:, None]
    return z[rows, i] + w * (z[rows, i + 1] - z[rows, i])


def shooting_windows(
    demos: Tensor, window: int, stride: int = 1, hold: int = 0
) -> tuple[Tensor, Tensor]:
    r"""Multiple shooting: every sample of every demo starts a short trajectory of its own.

    The demos are sampled on one time grid of spacing :math:`\Delta`. Each is extended by
    copies of its last sample (a demo rests at its end point): ``hold`` of them start windows
    of their own, so the model also learns to stay at the attractor, and ``window * stride``
    more give the last windows their targets. The window starting at sample ``i`` holds samples
    ``i, i + stride, ..., i + window * stride``: a solve of ``window`` steps of
    ``stride`` :math:`\Delta` from sample ``i`` should pass through them. With
    ``fit(model, starts, targets, t, TrainConfig(loss="mse"))`` and
    ``t = stride * Delta * arange(window + 1)`` the time-aligned error of short solves from
    every sample replaces one long solve from each demo's first point: no long backpropagation
    through the solver, and no part of a demo the solve has not reached yet.

    Arguments:
        demos: ``(K, N, d)`` on a common time grid.
        window: solver steps per window, ``>= 1``.
        stride: grid samples per solver step, ``>= 1``.
        hold: extra windows per demo that start at its end point, ``>= 0``.

    Returns:
        ``(starts, targets)``: ``(K (N + hold), d)`` and ``(K (N + hold), window + 1, d)``
        (``targets[:, 0] == starts``).
    """
    if not isinstance(demos, Tensor) or demos.ndim != 3 or demos.shape[1] < 1:
        raise ValueError(f"demos must be a tensor (K, N, d), got {getattr(demos, 'shape', demos)}")
    window, stride = check_int("window", window, 1), check_int("stride", stride, 1)
    hold = check_int("hold", hold, 0)
    K, N, _ = demos.shape
    rest = demos[:, -1:].expand(K, hold + window * stride, demos.shape[2])
    padded = torch.cat([demos, rest], dim=1)
    first = torch.arange(N + hold)
    idx = first[:, None] + stride * torch.arange(window + 1)[None]  # (N + hold, window + 1)
    targets = padded[:, idx].reshape(K * (N + hold), window + 1, demos.shape[2])
    return targets[:, 0].clone(), targets


def rank_and_world() -> tuple[int, int]:
    """This process's rank and the world size of the ``torch.distributed`` group; ``(0, 1)``
    outside one."""
    dist = torch.distributed
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def barrier() -> None:
    """Waits for every rank of the ``torch.distributed`` group (nothing outside one)."""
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


def tensorboard_writer(out: Path) -> Any:
    """A TensorBoard ``SummaryWriter`` logging to ``out/tensorboard`` (torch's, else
    tensorboardX's)."""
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


def _data_parallel(model: StableNODE) -> torch.nn.parallel.DistributedDataParallel:
    device = next(model.parameters()).device
    # Buffers are synced from rank 0 once, here, not before every forward: none changes in
    # training except the Lyapunov attractors, which every solve recomputes (with a graph)
    # from the synced flow weights, and an in-place broadcast must leave alone.
    return torch.nn.parallel.DistributedDataParallel(
        model, device_ids=None if device.type == "cpu" else [device], forward_sync_buffers=False
    )
