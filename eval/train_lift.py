"""``stablenode train``: fit the image-to-trajectory StableNODE to Lift demonstrations.

Reads the first ``--demos`` demos of a robomimic HDF5 file (ours or robomimic's; of its
``mask/<--filter-key>`` if given), builds the
paper's model (:mod:`stablenode_policy.lift.model`), trains it with eq. (10) and writes
``OUT/model.pt`` atomically every ``--checkpoint-every`` steps and at the end, with
``OUT/metrics.jsonl`` (the loss of every step so far) beside it and, at the end,
``OUT/loss.png`` (the loss curve). A checkpoint holds
the weights, the optimizer state, the model and training configuration, the output
normalization, the dataset's ``env_args``, the code revision and the command line;
the per-dimension range of the training frames' latent initial states (``latent_range``);
``--resume`` continues a stopped run from its last checkpoint exactly as if it had not stopped
(batches are drawn per step from the seed). The cube rectangle the attractors are placed in is
read from the dataset (``env_args["stablenode"]``), else taken from ``--rect``, else
robosuite's default placement with a warning
(:func:`~stablenode_policy.eval.train_support.training_rectangle`).

``--device cuda`` trains on the GPU; checkpoints always hold CPU tensors, so a run resumes on
either device. Launched by ``torchrun --nproc-per-node N`` (``WORLD_SIZE`` > 1), the command
trains data-parallel (:func:`~stablenode_policy.train.fit`): the ``N`` processes split every
batch, with ``gloo`` on the CPU and ``nccl`` on the GPU (rank ``r`` on ``cuda:LOCAL_RANK``),
and only rank 0 writes the checkpoint and the TensorBoard log and prints.
"""

from __future__ import annotations

import argparse
import dataclasses
import shlex
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from stablenode_policy.checks import check_int, check_number
from stablenode_policy.eval.train_support import (
    LOSS_FIGURE_NAME,
    METRICS_NAME,
    barrier,
    jsonable,
    process_group,
    tensorboard_writer,
    training_rectangle,
    write_metrics,
)
from stablenode_policy.train import TrainConfig, rank_and_world

__all__ = [
    "CHECKPOINT_NAME",
    "LOSS_FIGURE_NAME",
    "METRICS_NAME",
    "add_arguments",
    "run",
    "train_lift",
    "write_metrics",
]

CHECKPOINT_NAME = "model.pt"


def train_lift(
    dataset: str | Path,
    out: str | Path,
    n_demos: int | None,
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
    filter_key: str | None = None,
    rect: tuple[float, float] | None = None,
    augment_rect: tuple[float, float] | None = None,
    augment_map: str = "fitted",
    replan_every: int = 0,
    replan_data: str | Path | None = None,
) -> Path:
    """Trains (or resumes) a Lift StableNODE; returns the checkpoint path.

    Args:
        dataset: robomimic HDF5 file.
        out: Output folder; the checkpoint is ``out/model.pt``.
        n_demos: Demos to train on (the first ``n_demos`` of the file or of its mask);
            ``None``: all of them.
        model_overrides: :class:`~stablenode_policy.lift.model.LiftModelConfig` fields.
        train_config: A :class:`~stablenode_policy.train.TrainConfig`; ``None``: the default
            recipe, :data:`~stablenode_policy.lift.model.LIFT_TRAIN`.
        resume: Continue from ``out/model.pt``; its configuration must match.
        force: Start over even if ``out/model.pt`` exists.
        checkpoint_every: Steps between checkpoints.
        augment: Synthetic demos to add, the cube moved in real demos' first frames
            (:func:`~stablenode_policy.datasets.augment.augment_demos`, seeded by the train seed).
        tensorboard: Also log the loss to ``out/tensorboard``.
        progress: Show a progress bar.
        command: The command line, recorded in the checkpoint.
        device: Where to train; the checkpoint holds CPU tensors whatever it is.
        filter_key: Train on the demos of robomimic's ``mask/<filter_key>`` (e.g.
            ``"train"``); ``None``: every demo in ``data/``.
        rect: Cube rectangle half-widths for a dataset that does not record its own
            (:func:`~stablenode_policy.eval.train_support.training_rectangle`).
        augment_rect: Half-widths of the rectangle the synthetic demos' cubes are drawn from;
            ``None``: the training rectangle. The model's rectangle (its attractors, and the
            evaluation's default scene) stays the training rectangle.
        augment_map: Where a synthetic demo's cube is drawn: ``"fitted"``, an affine map
            fitted from the demos' grasp points to their cubes' pixels; ``"camera"``, the
            scene's calibrated camera (:func:`~stablenode_policy.envs.lift.camera_projection`
            of the scene the demos' ``env_args`` describe).
        replan_every: For a policy that re-plans from live frames
            (``StableNODEPolicy(replan_every=...)``): also train on pairs of a later frame and
            the rest of its demo, from every ``replan_every``-th step of each real demo while
            its gripper is open (:func:`~stablenode_policy.lift.model.replan_starts`); each
            rest spans its share of the demo's ODE time, so plans keep the demos' pace.
        replan_data: A second robomimic file whose demos give such pairs only, from the step
            each demo's cube was pushed on (``stablenode collect --push``) and every
            ``replan_every`` steps after: frames that show the cube moved while the arm heads
            for where it was, paired with the expert's re-planned rest.

    In an initialized ``torch.distributed`` group, call it on every rank with the same
    arguments: all ranks train (and read the checkpoint to resume), rank 0 alone writes.
    """
    from stablenode_policy.checkpoint import code_revision, load_checkpoint, save_checkpoint
    from stablenode_policy.datasets import load_demos, load_frames, push_steps
    from stablenode_policy.encoders import images_to_tensor
    from stablenode_policy.lift.model import (
        LIFT_TRAIN,
        LiftModelConfig,
        OutputNormalization,
        build_lift_model,
        fit_normalization,
        prepare_targets,
        replan_starts,
    )
    from stablenode_policy.train import fit

    rank = rank_and_world()[0]
    device = torch.device(device)
    n_demos = None if n_demos is None else check_int("--demos", n_demos, 1)
    augment = check_int("--augment", augment, 0)
    checkpoint_every = check_int("--checkpoint-every", checkpoint_every, 1)
    train_config = train_config or LIFT_TRAIN
    out = Path(out)
    path = out / CHECKPOINT_NAME
    if resume and force:
        raise ValueError("give --resume or --force, not both")
    if path.exists() and not (resume or force):
        raise ValueError(
            f"{path} exists; pass --resume to continue that run or --force to start over"
        )

    replan_every = check_int("--replan-every", replan_every, 0)
    if replan_data is not None and not replan_every:
        raise ValueError("--replan-data needs --replan-every N")
    demos = load_demos(dataset, filter_key=filter_key, max_demos=n_demos)
    if n_demos is not None and len(demos) < n_demos:
        which = "" if filter_key is None else f" in mask/{filter_key}"
        raise ValueError(f"--demos {n_demos}, but {dataset} holds only {len(demos)} demos{which}")
    real_names, real = list(demos.names), demos
    rect, warning = training_rectangle(demos.env_args, rect)
    if warning is not None and rank == 0:
        print(f"stablenode train: warning: {warning}", file=sys.stderr)
    if augment_rect is not None:
        if not augment:
            raise ValueError("--augment-rect needs --augment N")
        hx, hy = (check_number("--augment-rect", v, 0, 0.2, strict=True) for v in augment_rect)
        augment_rect = (hx, hy)
    if augment_map not in AUGMENT_MAPS:
        raise ValueError(f"--augment-map must be one of {AUGMENT_MAPS}, got {augment_map!r}")
    if augment_map != "fitted" and not augment:
        raise ValueError("--augment-map needs --augment N")
    if augment:
        from stablenode_policy.datasets.augment import augment_demos

        where = rect
        if augment_rect is not None:
            where = {"x_range": (-hx, hx), "y_range": (-hy, hy)}
        project = None
        if augment_map in ("camera", "camera-mean"):
            from stablenode_policy.envs.env_args import lift_config_from_env_args
            from stablenode_policy.envs.lift import LiftConfig, camera_projection

            fields, _ = lift_config_from_env_args(demos.env_args) if demos.env_args else ({}, [])
            project = camera_projection(LiftConfig(**fields))
        shared = augment_map == "camera-mean"
        demos = augment_demos(demos, augment, where, train_config.seed, project, shared)
    config = LiftModelConfig(**{**rect, **(model_overrides or {})})
    norm = fit_normalization(config, demos.eef_pos, demos.gripper)
    frames, eef_pos, gripper = demos.first_frames, list(demos.eef_pos), list(demos.gripper)
    shares = None
    replan_names: list[str] = []
    if replan_every:
        sources = [(dataset, real, [replan_every] * len(real))]
        if replan_data is not None:
            extra = load_demos(replan_data)
            replan_names = list(extra.names)
            sources.append((replan_data, extra, push_steps(replan_data, extra.names)))
        later, shares = [frames], [1.0] * len(frames)
        for source, some, firsts in sources:
            picks = []
            for name, pos, grip, first in zip(
                some.names, some.eef_pos, some.gripper, firsts, strict=True
            ):
                for k in replan_starts(grip, replan_every, first):
                    picks.append((name, k))
                    eef_pos.append(pos[k:])
                    gripper.append(grip[k:])
                    shares.append((len(pos) - 1 - k) / (len(pos) - 1))
            if picks:
                later.append(load_frames(source, picks))
        frames = np.concatenate(later)
    targets = torch.as_tensor(
        prepare_targets(config, norm, eef_pos, gripper, shares), dtype=torch.float32
    )
    images = images_to_tensor(frames)
    t = torch.linspace(0.0, 1.0, config.samples)

    torch.manual_seed(train_config.seed)
    model = build_lift_model(config, norm)
    model.encoder.set_input_mean(images)
    model.to(device)
    images, targets, t = images.to(device), targets.to(device), t.to(device)
    optimizer = torch.optim.Adam(model.parameters(), lr=train_config.lr)
    losses: list[float] = []
    start_step, elapsed, cpu_elapsed = 0, 0.0, 0.0
    dataset_info = {
        "path": str(dataset),
        "names": real_names,
        "demos": len(real_names),
        "filter_key": filter_key,
        "augment": augment,
    }
    if augment_rect is not None:  # recorded only when set, so earlier runs resume unchanged
        dataset_info["augment_rect"] = list(augment_rect)
    if augment_map != "fitted":
        dataset_info["augment_map"] = augment_map
    if replan_every:
        dataset_info["replan_every"] = replan_every
        dataset_info["pairs"] = len(frames)
    if replan_data is not None:
        dataset_info["replan_data"] = {"path": str(replan_data), "names": replan_names}
    if resume and path.exists():
        ckpt = load_checkpoint(path, kind="lift", require=("optimizer", "step", "train_config"))
        # --steps may grow (train a finished run further); nothing else may change.
        saved = {
            "model_config": ckpt["model_config"],
            # fields added since a checkpoint was written take their (old behaviour) defaults
            "train_config": {**_TRAIN_DEFAULTS, **ckpt["train_config"], "steps": None},
            "demos": ckpt["dataset"]["names"],
            "augment": ckpt["dataset"].get("augment", 0),
            "augment_rect": ckpt["dataset"].get("augment_rect"),
            "augment_map": ckpt["dataset"].get("augment_map", "fitted"),
            "replan_every": ckpt["dataset"].get("replan_every", 0),
            "replan_data": (ckpt["dataset"].get("replan_data") or {}).get("names"),
        }
        now = {
            "model_config": config.to_dict(),
            "train_config": {**dataclasses.asdict(train_config), "steps": None},
            "demos": real_names,
            "augment": augment,
            "augment_rect": dataset_info.get("augment_rect"),
            "augment_map": augment_map,
            "replan_every": replan_every,
            "replan_data": replan_names if replan_data is not None else None,
        }
        changed = sorted(key for key in now if jsonable(saved[key]) != jsonable(now[key]))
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
            write_metrics(out, losses, final=step + 1 == train_config.steps)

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


#: ``--augment-map`` choices.
AUGMENT_MAPS = ("fitted", "camera", "camera-mean")
# The flags that set TrainConfig and LiftModelConfig fields (the rest are train_lift's own).
_TRAIN_FIELDS = ("steps", "lr", "lr_end", "batch_size", "k", "k_end", "seed")
_TRAIN_DEFAULTS = dataclasses.asdict(TrainConfig())
_MODEL_FIELDS = (
    "gripper",
    "samples",
    "eps",
    "s",
    "alpha",
    "encoder_head",
    "channels",
    "nominal_hidden",
    "icnn_hidden",
    "flow_hidden",
    "context_dims",
)
_MODEL_FLAGS = {"encoder_head": "--encoder", "nominal_hidden": "--hidden"}


def add_arguments(p: argparse.ArgumentParser) -> None:
    from stablenode_policy.encoders import ENCODER_HEADS
    from stablenode_policy.lift.model import GRIPPER_MODES, LIFT_TRAIN, LiftModelConfig
    from stablenode_policy.options import OPTIONS, add_config_options, add_options, integer, number

    p.add_argument(
        "--dataset",
        type=Path,
        default=Path("runs/datasets/lift_scripted.hdf5"),
        help="robomimic HDF5 file of Lift demos (ours or robomimic's)",
    )
    from stablenode_policy.lift.recipes import DEFAULT_RECIPE, LIFT_RECIPES

    p.add_argument(
        "--recipe",
        choices=tuple(LIFT_RECIPES),
        default=DEFAULT_RECIPE,
        help="the named settings to train with; a flag given beside it overrides that one "
        "setting. "
        + "; ".join(f"{r.name}: {r.summary}" for r in LIFT_RECIPES.values())
        + f" (default: {DEFAULT_RECIPE})",
    )
    p.add_argument(
        "--show-recipe",
        action="store_true",
        help="print the recipe's settings as flags, with the overrides given, and exit",
    )
    p.add_argument(
        "--demos",
        type=integer(1),
        help="demos to train on, the first of the file or of --filter-key's split (default: "
        "the recipe's, else all of them)",
    )
    p.add_argument(
        "--filter-key",
        help="train on the demos of robomimic's mask/<KEY> (e.g. train); default: all of data/",
    )
    OPTIONS["rect"].add(
        p,
        help="cube rectangle half-widths for a dataset that does not record its own (robomimic's "
        "do not; default then: robosuite's +-0.03 +-0.03, with a warning)",
    )
    add_options(p, "out", out=Path("runs/lift120"))
    train_help = {
        "steps": "Adam steps",
        "lr_end": "the learning rate falls to this along a half cosine (default: --lr throughout)",
        "batch_size": "demos per step (N_B)",
        "k": "initial-point weight of eq. (10)",
        "k_end": "weight of an end-point term |z(t_N) - z_d(t_N)|^2 (not in the paper)",
        "seed": "seed of the weights and of the batch sampler",
    }
    add_config_options(p, LIFT_TRAIN, _TRAIN_FIELDS, help=train_help)
    model_help = {
        "encoder_head": "linear: the paper's plain CNN, stride 2, channels 32,32,64,64; "
        "keypoints: a spatial soft-argmax head, strides 2,2,1,1, 16 channels",
        "nominal_hidden": "hidden widths of the nominal MLP f_theta",
        "icnn_hidden": "hidden widths of each ICNN of the Lyapunov function",
        "flow_hidden": "hidden widths of each coupling layer's conditioner",
        "context_dims": "latent coordinates beyond the outputs, for what the image shows "
        "(0: the paper's model, whose latent start the flow ties to the path's start)",
        "channels": "the encoder's conv widths (default: 32 32 64 64, or 16 16 16 16 with "
        "--encoder keypoints)",
    }
    add_config_options(
        p,
        LiftModelConfig(),
        _MODEL_FIELDS,
        flags=_MODEL_FLAGS,
        help=model_help,
        choices={"gripper": GRIPPER_MODES, "encoder_head": ENCODER_HEADS},
        unset=("channels",),
    )
    add_options(p, "threads")
    p.add_argument(
        "--device",
        choices=("cpu", "cuda"),
        default="cpu",
        help="where to train; under torchrun with cuda, each process uses cuda:LOCAL_RANK",
    )
    p.add_argument(
        "--replan-every",
        type=integer(0),
        default=0,
        metavar="N",
        help="also train on later frames paired with the rest of their demo, every N steps "
        "while the gripper is open, for a policy that re-plans every N steps (evaluate "
        "--replan N); 0: first frames only",
    )
    p.add_argument(
        "--replan-data",
        type=Path,
        help="a file of pushed demos (collect --push) whose frames from the push on, every "
        "--replan-every steps, train re-planning too",
    )
    p.add_argument(
        "--checkpoint-every",
        type=integer(1),
        default=50,
        help="steps between checkpoints of OUT/model.pt",
    )
    p.add_argument(
        "--augment",
        type=integer(0),
        default=0,
        metavar="N",
        help="add N synthetic demos: the cube moved in real demos' first frames, their paths "
        "bent to reach it (for few-shot training)",
    )
    p.add_argument(
        "--augment-rect",
        type=number(0, strict=True),
        nargs=2,
        metavar=("HALF_X", "HALF_Y"),
        help="half-widths (m) of the rectangle the synthetic demos' cubes are drawn from "
        "(default: the training rectangle, which the model keeps either way)",
    )
    p.add_argument(
        "--augment-map",
        choices=AUGMENT_MAPS,
        default="fitted",
        help="where a synthetic demo's cube is drawn: fitted, an affine map from the demos' "
        "grasp points to their cubes' pixels; camera, the scene's calibrated camera, each "
        "demo's copies keeping its own grasp offset from the cube; camera-mean, the camera with "
        "the demos' mean grasp offset, so one cube image means one grasp point",
    )
    p.add_argument("--resume", action="store_true", help="continue OUT/model.pt")
    add_options(p, "force")
    p.add_argument("--tensorboard", action="store_true", help="log the loss to OUT/tensorboard")
    add_options(p, "no_progress")
    _defer_to_recipe(p)


def _defer_to_recipe(p: argparse.ArgumentParser) -> None:
    """Makes the options a recipe may set default to ``None`` (given, or the recipe's)."""
    from stablenode_policy.lift.recipes import BASE

    for action in p._actions:
        if action.dest in BASE:
            action.default = None
            if action.help and "(default" not in action.help:
                action.help += " (default: the recipe's)"


def apply_recipe(args: argparse.Namespace) -> dict[str, Any]:
    """Fills the recipe-covered options left unset with ``--recipe``'s values (in place);
    returns the effective settings."""
    from stablenode_policy.lift.recipes import LIFT_RECIPES

    settings = LIFT_RECIPES[args.recipe].resolved()
    for key in settings:
        value = getattr(args, key)
        if value is None:  # as argparse gives a multi-value flag: a list
            value = settings[key]
            setattr(args, key, list(value) if isinstance(value, tuple) else value)
        else:
            settings[key] = tuple(value) if isinstance(value, list) else value
    return settings


def run(args: argparse.Namespace) -> int:
    from stablenode_policy.lift.model import LIFT_TRAIN, LiftModelConfig
    from stablenode_policy.lift.recipes import LIFT_RECIPES, LiftRecipe
    from stablenode_policy.options import config_from_args

    settings = apply_recipe(args)
    if args.show_recipe:
        recipe = LIFT_RECIPES[args.recipe]
        base = recipe.resolved()
        changed = {k: v for k, v in settings.items() if v != base[k]}
        shown = LiftRecipe(args.recipe, "", {**recipe.settings, **changed})
        print(f"{args.recipe}: {shlex.join(shown.flags())}")
        return 0
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    config = config_from_args(args, LIFT_TRAIN, _TRAIN_FIELDS)
    base = LiftModelConfig()
    if args.encoder_head == "keypoints":
        base = dataclasses.replace(base, channels=(16, 16, 16, 16), strides=(2, 2, 1, 1))
    model = config_from_args(args, base, _MODEL_FIELDS, flags=_MODEL_FLAGS)
    overrides = {name: getattr(model, name) for name in (*_MODEL_FIELDS, "strides")}
    with process_group(args.device) as device:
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
            filter_key=args.filter_key,
            rect=args.rect,
            augment_rect=args.augment_rect,
            augment_map=args.augment_map,
            replan_every=args.replan_every,
            replan_data=args.replan_data,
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
