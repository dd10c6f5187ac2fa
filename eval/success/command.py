"""``stablenode evaluate``'s command line: its flags and what runs them
(:func:`~stablenode_policy.eval.success.evaluate.evaluate` for each policy named, then the
report), for Lift and for robomimic's Can and Square (``--task``)."""

from __future__ import annotations

import argparse
from pathlib import Path

from stablenode_policy.eval.success.evaluate import POLICIES, STALL_STEPS, evaluate
from stablenode_policy.eval.success.scene import add_scene_options, scene_of
from stablenode_policy.lift.policy import REPLAN_DISTANCE
from stablenode_policy.options import OPTIONS, add_options, integer, number

__all__ = ["add_arguments", "run"]


def add_arguments(p: argparse.ArgumentParser) -> None:
    from stablenode_policy.lift.model import GRIPPER_MODES

    OPTIONS["checkpoint"].add(
        p,
        help="a `stablenode train` checkpoint, or any robomimic checkpoint (.pth, e.g. from "
        "`stablenode baseline bc-rnn`), run closed-loop on live frames",
    )
    p.add_argument(
        "--policy",
        default=None,
        help="comma-separated, of checkpoint, blind, expert (default: all three with "
        "--checkpoint, else blind,expert)",
    )
    add_options(p, "trials", "workers")
    OPTIONS["seed"].add(p, help="trial i uses seed SEED + i")
    p.add_argument("--gripper", choices=GRIPPER_MODES, help="default: the model's own mode")
    p.add_argument(
        "--push",
        type=float,
        nargs=3,
        metavar=("STEP", "LOW", "HIGH"),
        help="push the cube before control step STEP by a distance uniform in [LOW, HIGH] "
        "metres, in a direction uniform in angle, both seeded by the trial (e.g. 10 0.02 0.04)",
    )
    p.add_argument(
        "--replan",
        type=integer(1),
        default=None,
        metavar="N",
        help="the checkpoint policy re-plans from a live frame every N steps until its gripper "
        "closes (train it with --replan-every N); default: it plans once, from the first frame",
    )
    p.add_argument(
        "--replan-distance",
        type=number(0),
        default=REPLAN_DISTANCE,
        metavar="M",
        help="with --replan: a new plan replaces the current one only if its closing point "
        "lies more than M metres from the current one's",
    )
    p.add_argument(
        "--wrist",
        type=Path,
        default=None,
        metavar="PATH",
        help="a wrist-camera grasp correction (stablenode wrist) for a Square checkpoint: read "
        "once above the plan's closing point, it bends the plan to the grasp the wrist camera "
        "sees",
    )
    p.add_argument(
        "--stall-steps",
        type=integer(0),
        default=STALL_STEPS,
        help="learned gripper: close where the hand has come no closer (1 mm) to the plan's "
        "closing point in this many steps; 0: wait until within 2 cm, however long",
    )
    p.add_argument(
        "--compile",
        action="store_true",
        help="plan through a torch.compile'd Euler step (needs a C++ compiler; each worker "
        "compiles once, seconds)",
    )
    add_scene_options(p)
    OPTIONS["task"].add(
        p,
        help="lift, or robomimic's can (PickPlaceCan) or square (NutAssemblySquare), with "
        "robosuite's own placement: a checkpoint trained with stablenode train --task, and "
        "their blind and expert policies (the scripted demonstrator); a failed trial records "
        "how (missed grasp, not released, dropped, misplaced)",
    )
    p.add_argument(
        "--horizon",
        type=int,
        default=None,
        help="control steps per trial (default: the checkpoint's env_args horizon, else 200)",
    )
    p.add_argument("--video", type=int, default=0, metavar="N", help="mp4s of the first N trials")
    OPTIONS["out"].add(p, default=Path("runs/evaluate"), help="folder for records and tables")
    add_options(p, "backend", "address")
    p.add_argument("--trials-per-task", type=int, default=8, help="with --backend ray")
    add_options(p, "no_progress")


def run(args: argparse.Namespace) -> int:
    from stablenode_policy.eval.success.report import summarize

    names = args.policy or ("checkpoint,blind,expert" if args.checkpoint else "blind,expert")
    policies = [name.strip() for name in names.split(",") if name.strip()]
    bad = [name for name in policies if name not in POLICIES]
    if bad or not policies:
        raise ValueError(f"--policy must name some of {', '.join(POLICIES)}; got {names!r}")
    if args.wrist is not None and args.task == "lift":
        raise ValueError("--wrist applies to --task square (and can), not Lift")
    if args.task != "lift":
        return _run_task(args, policies)
    lift_config = scene_of(args.checkpoint, args.distribution, args.rect, args.horizon)
    push = None
    if args.push is not None:
        step, low, high = args.push
        if step != int(step) or step < 0 or not 0 <= low <= high <= 0.2:
            raise ValueError(f"--push needs STEP >= 0 and 0 <= LOW <= HIGH <= 0.2, got {args.push}")
        push = {"step": int(step), "distance": [low, high]}
    if "checkpoint" in policies and args.checkpoint is None:
        raise ValueError("--policy checkpoint needs --checkpoint PATH")
    for policy in policies:
        evaluate(
            args.out,
            policy,
            args.trials,
            seed=args.seed,
            workers=args.workers,
            lift_config=lift_config,
            checkpoint=None if args.checkpoint is None else str(args.checkpoint),
            gripper=args.gripper,
            stall_steps=args.stall_steps,
            push=push,
            replan=args.replan,
            replan_distance=args.replan_distance,
            compile=args.compile,
            video=args.video,
            progress=not args.no_progress,
            backend=args.backend,
            address=args.address,
            trials_per_task=args.trials_per_task,
        )
    rows = summarize(args.out, policies, args.trials)
    print((args.out / "summary.md").read_text(), end="")
    for policy, row in rows.items():
        lo, hi = row["wilson95"]
        print(f"{policy}: {row['successes']}/{row['trials']} lifted ({lo:.1%} - {hi:.1%})")
    print(f"figures: {args.out / 'success_map.png'}, {args.out / 'paths.png'}")
    return 0


def _run_task(args: argparse.Namespace, policies: list[str]) -> int:
    from stablenode_policy.eval.success.report import summarize

    if args.rect is not None or args.distribution != "checkpoint" or args.push is not None:
        raise ValueError(f"--rect, --distribution and --push are Lift's options, not {args.task}'s")
    for policy in policies:
        evaluate(
            args.out,
            policy,
            args.trials,
            seed=args.seed,
            workers=args.workers,
            checkpoint=None if args.checkpoint is None else str(args.checkpoint),
            stall_steps=args.stall_steps,
            replan=args.replan,
            replan_distance=args.replan_distance,
            wrist=None if args.wrist is None else str(args.wrist),
            video=args.video,
            progress=not args.no_progress,
            backend=args.backend,
            address=args.address,
            trials_per_task=args.trials_per_task,
            task=args.task,
            task_config={} if args.horizon is None else {"horizon": args.horizon},
        )
    # Square's nut has a heading that decides the grasp; Can's can is round
    rows = summarize(args.out, policies, args.trials, by_heading=args.task == "square")
    print((args.out / "summary.md").read_text(), end="")
    for policy, row in rows.items():
        lo, hi = row["wilson95"]
        print(f"{policy}: {row['successes']}/{row['trials']} succeeded ({lo:.1%} - {hi:.1%})")
    return 0
