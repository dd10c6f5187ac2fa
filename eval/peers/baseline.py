"""``stablenode baseline``: train a peer agent with its own library's code (today robomimic's
BC-RNN, :mod:`stablenode_policy.baselines.bc_rnn`) on the demos a StableNODE trains on.

Example::

    stablenode baseline bc-rnn --dataset runs/datasets/lift_scripted.hdf5 --kind image \\
        --cpu-hours 3 --out runs/bc_rnn_image --resume

The run writes robomimic checkpoints under ``OUT/models/``, which ``stablenode evaluate
--checkpoint OUT/models/model_step_NNNNNNN.pth`` runs on the same seeded trials as a StableNODE
checkpoint.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from stablenode_policy.options import OPTIONS, HelpFormatter, add_options, integer, number

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from stablenode_policy.baselines.bc_rnn import KINDS

    sub = parser.add_subparsers(dest="agent", required=True, metavar="AGENT")
    p = sub.add_parser(
        "bc-rnn",
        formatter_class=HelpFormatter,
        help="robomimic's BC-RNN (LSTM-GMM) with its paper-config settings",
        description="robomimic's BC-RNN (LSTM-GMM), built and trained by robomimic's own code "
        "with its paper-config settings, measured in training CPU-hours",
    )
    p.add_argument("--dataset", type=Path, required=True, help="robomimic HDF5 demos")
    p.add_argument(
        "--kind",
        choices=KINDS,
        default="image",
        help="image: agentview and wrist frames with proprio (collect --wrist-camera); "
        "low_dim: proprio and the object state (privileged)",
    )
    p.add_argument("--cpu-hours", type=number(0, strict=True), help="stop at this training cost")
    p.add_argument("--steps", type=integer(1), help="stop after this many gradient steps")
    p.add_argument(
        "--save-minutes",
        type=number(0, strict=True),
        default=30.0,
        help="training minutes between checkpoints (and resume points)",
    )
    p.add_argument("--log-steps", type=integer(1), default=50, help="steps per log.jsonl line")
    p.add_argument(
        "--backbone",
        choices=("ResNet18Conv", "ShallowConv"),
        help="image backbone (default: ResNet18Conv where torchvision loads, else ShallowConv)",
    )
    p.add_argument("--filter-key", help="train on mask/FILTER_KEY demos only (default: all)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out")
    p.add_argument(
        "--records",
        type=Path,
        help="also copy the run's small records (log, config, checkpoint sidecars) here at "
        "every checkpoint, e.g. a folder under eval/results/ to commit",
    )
    OPTIONS["seed"].add(p, default=1, help="robomimic's train.seed")
    OPTIONS["threads"].add(p, default=1, help="torch CPU threads")
    OPTIONS["out"].add(p, default=Path("runs/bc_rnn"), help="run folder")
    add_options(p, "no_progress")
    p.set_defaults(_agent_run=_train)

    c = sub.add_parser(
        "curve",
        formatter_class=HelpFormatter,
        help="success against training CPU-time: peer runs' checkpoints beside StableNODE's",
        description="evaluate peer runs' checkpoints along their training, and StableNODE "
        "checkpoints, on the same seeded trials; write curve.json, curve.md and curve.png",
    )
    c.add_argument("--run", type=Path, action="append", default=[], help="a bc-rnn run folder")
    c.add_argument(
        "--stablenode", type=Path, action="append", default=[], help="a StableNODE checkpoint"
    )
    c.add_argument(
        "--every-cpu-hours",
        type=number(0, strict=True),
        default=1.0,
        help="evaluate a run's checkpoint after each this many training CPU-hours",
    )
    OPTIONS["task"].add(
        c,
        help="whose seeded trials: Lift's, or robomimic's Can or Square (the checkpoints "
        "trained on that task's demos)",
    )
    c.add_argument(
        "--horizon",
        type=integer(1),
        help="control steps per trial (default: the scene's or the task's own)",
    )
    c.add_argument(
        "--wrist",
        type=Path,
        metavar="PATH",
        help="a wrist-camera grasp correction (stablenode wrist) the --stablenode checkpoints "
        "run with (Square's); its training cost is added to theirs",
    )
    add_options(c, "trials", "workers", trials=50, workers=1)
    OPTIONS["out"].add(c, default=Path("runs/curve"), help="folder for records and the figure")
    c.set_defaults(_agent_run=_curve)


def run(args: argparse.Namespace) -> int:
    return args._agent_run(args)


def _curve(args: argparse.Namespace) -> int:
    from stablenode_policy.eval.peers.curve import training_curve

    if not args.run and not args.stablenode:
        raise ValueError("give at least one --run or --stablenode")
    training_curve(
        args.out,
        args.run,
        args.stablenode,
        trials=args.trials,
        every_cpu_hours=args.every_cpu_hours,
        workers=args.workers,
        task=args.task,
        horizon=args.horizon,
        wrist=args.wrist,
    )
    print((args.out / "curve.md").read_text(), end="")
    print(f"figure: {args.out / 'curve.png'}")
    return 0


def _train(args: argparse.Namespace) -> int:
    from stablenode_policy.baselines.bc_rnn import train_bc_rnn

    last = train_bc_rnn(
        args.dataset,
        args.out,
        args.kind,
        cpu_hours=args.cpu_hours,
        steps=args.steps,
        save_minutes=args.save_minutes,
        log_steps=args.log_steps,
        resume=args.resume,
        threads=args.threads,
        seed=args.seed,
        backbone=args.backbone,
        filter_key=args.filter_key,
        progress=not args.no_progress,
        records=args.records,
    )
    if last:
        print(
            f"bc-rnn {args.kind}: {last['step']} steps, {last['cpu_s'] / 3600:.2f} CPU-h; "
            f"checkpoints in {args.out / 'models'}"
        )
    else:
        print(f"bc-rnn {args.kind}: nothing to do, the run in {args.out} is complete")
    return 0
