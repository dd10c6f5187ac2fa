"""``stablenode train``: fit the image-to-trajectory StableNODE to Lift demonstrations.

The command's flags and named recipes (:mod:`stablenode_policy.lift.recipes`: a flag given
beside ``--recipe`` overrides that one setting); the work is
:func:`~stablenode_policy.datasets.training_data.train_lift_from_file`, which reads the
training set from a robomimic HDF5 file (ours or robomimic's; of its ``mask/<--filter-key>``
if given) and trains it with :func:`~stablenode_policy.lift.training.train_lift`, writing
``OUT/model.pt`` every ``--checkpoint-every`` steps and at the end, ``OUT/metrics.jsonl`` and
``OUT/loss.png``; ``--resume`` continues a stopped run exactly as if it had not stopped, and
on a finished run with the same settings says so before reading more than its demos' names
(:func:`~stablenode_policy.lift.training.finished_step`: its synthetic demos are not made
again, so ``make run`` and queued commands pass over it in seconds). The
cube rectangle the attractors are placed in is read from the dataset
(``env_args["stablenode"]``), else taken from ``--rect``, else robosuite's default placement
with a warning (:func:`~stablenode_policy.lift.training.training_rectangle`).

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
from pathlib import Path
from typing import Any

import numpy as np
import torch

from stablenode_policy.train import process_group, rank_and_world

__all__ = ["add_arguments", "apply_recipe", "run"]

# The flags that set TrainConfig and LiftModelConfig fields (the rest are
# train_lift_from_file's own).
_TRAIN_FIELDS = ("steps", "lr", "lr_end", "batch_size", "k", "k_end", "seed")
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
    "yaw_scale",
)
_MODEL_FLAGS = {"encoder_head": "--encoder", "nominal_hidden": "--hidden"}


def add_arguments(p: argparse.ArgumentParser) -> None:
    from stablenode_policy.datasets import training_data
    from stablenode_policy.encoders import ENCODER_HEADS
    from stablenode_policy.lift.model import GRIPPER_MODES, LIFT_TRAIN, LiftModelConfig
    from stablenode_policy.lift.recipes import LIFT_RECIPES, TASK_RECIPES
    from stablenode_policy.options import OPTIONS, add_config_options, add_options, integer, number

    OPTIONS["task"].add(
        p,
        default=None,
        help="lift, or robomimic's next tasks: can (PickPlaceCan) and square "
        "(NutAssemblySquare, the hand's heading learned too), whose model's one attractor is "
        "the demos' end point (default: --recipe's task, else lift)",
    )
    p.add_argument(
        "--dataset",
        type=Path,
        help="robomimic HDF5 file of the task's demos (ours or robomimic's) (default: "
        "runs/datasets/TASK_scripted.hdf5)",
    )
    p.add_argument(
        "--recipe",
        choices=tuple(LIFT_RECIPES),
        help="the named settings to train with; a flag given beside it overrides that one "
        "setting. "
        + "; ".join(f"{r.name}: {r.summary}" for r in LIFT_RECIPES.values())
        + " (default: "
        + ", ".join(f"{recipe} for {task}" for task, recipe in TASK_RECIPES.items())
        + ")",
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
    add_options(p, "out")
    p.set_defaults(out=None)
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
        "yaw_scale": "model units per radian of the heading channel (--task square); a unit "
        "of position is 10 cm, and the loss weighs every channel alike",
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
        choices=training_data.AUGMENT_MAPS,
        default="fitted",
        help="where a synthetic demo's cube is drawn: fitted, an affine map from the demos' "
        "grasp points to their cubes' pixels; camera, the scene's calibrated camera, each "
        "demo's copies keeping its own grasp offset from the cube; camera-mean, the camera with "
        "the demos' mean grasp offset, so one cube image means one grasp point; render, the "
        "cube moved in the demo's first simulator state and the scene rendered again, each "
        "demo keeping its own grasp offset (as Can's synthetic demos)",
    )
    p.add_argument(
        "--augment-arm",
        action="store_true",
        help="with --augment-map render (or --task can): the arm's start pose in each "
        "synthetic demo drawn again as robosuite's reset draws it, its path starting where the "
        "hand then is, so a few demos' frames show the arm in as many poses as new scenes do",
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
    """Fills the recipe-covered options left unset with ``--recipe``'s values (in place), and
    ``--recipe``, ``--dataset`` and ``--out`` with the task's defaults; returns the effective
    settings.

    Raises:
        ValueError: ``--recipe`` is another task's.
    """
    from stablenode_policy.lift.recipes import LIFT_RECIPES, TASK_RECIPES

    task = getattr(args, "task", None)
    if task is None:
        task = "lift" if args.recipe is None else LIFT_RECIPES[args.recipe].task
    args.task = task
    if args.recipe is None:
        args.recipe = TASK_RECIPES[task]
    if LIFT_RECIPES[args.recipe].task != task:
        raise ValueError(
            f"--recipe {args.recipe} trains {LIFT_RECIPES[args.recipe].task}, not --task {task}"
        )
    if getattr(args, "dataset", None) is None:
        args.dataset = Path(f"runs/datasets/{task}_scripted.hdf5")
    if getattr(args, "out", None) is None:
        args.out = Path("runs/lift120" if task == "lift" else f"runs/{task}_image")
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
    from stablenode_policy.datasets import training_data

    with process_group(args.device) as device:
        path = training_data.train_lift_from_file(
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
            augment_arm=args.augment_arm,
            replan_every=args.replan_every,
            replan_data=args.replan_data,
            task=args.task,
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
