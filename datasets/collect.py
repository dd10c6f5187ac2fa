"""``stablenode collect``: scripted Lift demonstrations, written in robomimic's HDF5 schema.

Each attempt resets the scene with its own seed, draws a :class:`DemoStyle`, and runs the
:class:`ScriptedLiftExpert` until the cube is lifted (robosuite's success check) or the horizon
passes; failed attempts are discarded. A successful demo goes on recording until the scripted
lift is complete (its full ``lift_height``), so the whole grasp-and-lift is in it for a model
that learns the gripper (``--stop-at-success`` ends it at the success step instead, as
robomimic's human demos do; the steps before are the same either way). Stepping never
renders: a successful demo is replayed from its recorded MuJoCo states afterwards to render
one upright ``agentview`` frame per step (the same frames a rendering rollout would give), so
discarded attempts cost no rendering. ``--workers N`` runs attempts in N processes and writes
the same demos.

Example::

    stablenode collect --demos 120 --out runs/datasets/lift_scripted.hdf5 --seed 0
    stablenode collect --demos 120 --out runs/datasets/lift_wide.hdf5 --rect 0.08 0.08

Why one module: the command end to end, from one seeded attempt to the file (styles, pushes,
workers, replaying frames, writing), each step small and used only here.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from stablenode_policy.checks import check_int
from stablenode_policy.envs.env_args import env_args
from stablenode_policy.envs.gl import require_headless_gl
from stablenode_policy.envs.lift import (
    LiftConfig,
    draw_push_vector,
    push_cube,
    seed_episode_rng,
)
from stablenode_policy.options import OPTIONS, add_options

from .recording import (
    WRIST_CAMERA,
    Attempts,
    CollectSummary,
    low_dim,
    record_demos,
)
from .scripted import OPERATORS, DemoStyle, ScriptedLiftExpert, sample_operator

__all__ = ["CollectSummary", "add_arguments", "collect_demos", "draw_push", "run"]


def draw_push(seed: int, push: Sequence[float]) -> tuple[int, float, float]:
    """The push of the episode with seed ``seed`` under ``push = (first, last, low, high)``:
    ``(step, dx, dy)`` with the step uniform in ``first..last``, the distance uniform in
    ``[low, high]`` metres and the direction uniform in angle, from the seed's own stream."""
    first, last, low, high = push
    rng = np.random.default_rng([seed, 2])
    step = int(rng.integers(int(first), int(last) + 1))
    return (step, *draw_push_vector(rng, low, high))


def _run_attempt(
    sim_env: Any,
    expert: ScriptedLiftExpert,
    style: DemoStyle,
    seed: int,
    horizon: int,
    through_lift: bool = True,
    push: Sequence[float] | None = None,
) -> dict[str, Any] | None:
    """One scripted episode; its record, or ``None`` if the cube was not lifted.

    It ends at the success step, or with ``through_lift`` at the first success step at or
    after the end of the expert's plan (the top of the lift), within ``horizon`` steps.
    With ``push`` (:func:`draw_push`) the cube is pushed before its step, and the expert,
    which reads the live cube, re-plans; the record's ``push`` is ``[step, dx, dy]``."""
    seed_episode_rng(sim_env, np.random.default_rng(seed))
    raw = sim_env.reset()
    expert.reset(raw["cube_pos"], style)
    states, actions, rewards, obs = [], [], [], [low_dim(raw)]
    pushed = None if push is None else draw_push(seed, push)
    for step in range(horizon):
        if pushed is not None and step == pushed[0]:
            push_cube(sim_env, pushed[1], pushed[2])
            # The step's observation is the pushed scene's, as its state and frame are.
            raw = sim_env._get_observations(force_update=True)
            obs[-1] = low_dim(raw)
        states.append(sim_env.sim.get_state().flatten())
        action = expert(raw)
        raw, reward, _, _ = sim_env.step(action)
        actions.append(action)
        rewards.append(reward)
        obs.append(low_dim(raw))
        lifting = through_lift and expert.tracker.step_count < len(expert.plan[0])
        if sim_env._check_success() and not lifting:
            final_state = sim_env.sim.get_state().flatten()
            return {
                "states": np.array(states),
                "final_state": final_state,
                "actions": np.array(actions, dtype=np.float64),
                "rewards": np.array(rewards, dtype=np.float64),
                "obs": obs,
                **({} if pushed is None else {"push": [pushed[0], *pushed[1:]]}),
            }
    return None


class _Attempts(Attempts):
    """Lift's scripted attempts in one simulator."""

    def __init__(
        self,
        config: LiftConfig,
        through_lift: bool,
        push: Sequence[float] | None = None,
        cameras: Sequence[str] = ("agentview",),
    ) -> None:
        from stablenode_policy.envs.lift import make_lift_env

        super().__init__(make_lift_env(config), config, cameras)
        self.through_lift, self.push = through_lift, push
        self.expert = ScriptedLiftExpert()

    def run(self, attempt: tuple[int, DemoStyle]) -> dict[str, Any] | None:
        episode_seed, style = attempt
        return _run_attempt(
            self.sim_env,
            self.expert,
            style,
            episode_seed,
            self.config.horizon,
            self.through_lift,
            self.push,
        )


def collect_demos(
    out: str | os.PathLike[str],
    n_demos: int,
    *,
    seed: int = 0,
    config: LiftConfig | None = None,
    valid_fraction: float = 0.1,
    max_attempts: int | None = None,
    progress: bool = True,
    through_lift: bool = True,
    workers: int = 1,
    operators: Sequence[str] = (),
    push: Sequence[float] | None = None,
    wrist_camera: bool = False,
    resume: bool = False,
) -> CollectSummary:
    """Records ``n_demos`` successful scripted demos into ``out`` (robomimic schema).

    Args:
        out: Destination ``.hdf5``; written to a temporary file and renamed when complete.
        n_demos: Successful demos to keep.
        seed: Seeds the episodes, the styles and the train/valid split.
        config: The scene (cube rectangle, horizon, frame size); default ``LiftConfig()``.
        valid_fraction: Share of demos in ``mask/valid``.
        max_attempts: Give up after this many episodes; default ``2 * n_demos + 10``.
        progress: Show a tqdm progress bar.
        through_lift: Record each demo until the scripted lift is complete; ``False`` stops
            at the success step (the module docstring).
        workers: Processes running attempts, each with its own simulator. Attempt ``i`` has
            the same seed and style whatever the number, and demos are kept in attempt order,
            so the file's demos are the same for any ``workers`` (with the default fixed
            ``scene_seed``).
        operators: Operator proficiencies (names of
            :data:`~stablenode_policy.datasets.scripted.OPERATORS`), taken in turn by the
            attempts: attempt ``i`` is made by ``operators[i % len(operators)]``, with that
            operator's mess (slow moves, hesitations, side approaches, re-approaches,
            regrasps). Empty: the plain scripted styles. Each demo's ``attrs`` record its
            style (``stablenode_style``, JSON) and operator (``stablenode_operator``).
        push: ``(first, last, low, high)``: push each attempt's cube once, before a step
            uniform in ``first..last``, by a distance uniform in ``[low, high]`` metres in a
            direction uniform in angle (:func:`draw_push`, seeded by the attempt's seed); the
            expert re-plans on the live cube. Each demo's ``attrs["stablenode_push"]`` holds
            ``[step, dx, dy]`` (JSON): the frames from that step on show the pushed cube, so a
            re-planning policy can train on them (``stablenode train --replan-data``).
        wrist_camera: Also store robosuite's wrist camera (``robot0_eye_in_hand_image``, the
            same size, upright) beside ``agentview_image``: robomimic's standard image
            observations, so that its image agents train on the same demos.
        resume: Write to ``.<name>.partial`` beside ``out``, kept if the collection stops,
            and go on from an interrupted one with the same settings: the file is the one an
            uninterrupted collection writes (:func:`~.recording.record_demos`).

    Returns:
        :class:`CollectSummary`.
    """
    require_headless_gl()
    check_int("n_demos", n_demos, 1)
    check_int("workers", workers, 1)
    if not 0 <= valid_fraction < 1:  # checked now, not after an hour of collecting
        raise ValueError(f"valid_fraction must be in [0, 1), got {valid_fraction!r}")
    config = config or LiftConfig()
    max_attempts = 2 * n_demos + 10 if max_attempts is None else max_attempts
    if max_attempts < n_demos:
        raise ValueError(f"max_attempts must be >= n_demos = {n_demos}, got {max_attempts!r}")

    if push is not None:
        first, last, low, high = push
        if not (0 <= int(first) == first <= last == int(last)) or not 0 <= low <= high <= 0.2:
            raise ValueError(
                f"push must be (first, last, low, high) with 0 <= first <= last whole steps and "
                f"0 <= low <= high <= 0.2 m, got {tuple(push)}"
            )
    for operator in operators:
        if operator not in OPERATORS:
            raise ValueError(f"operators must be some of {', '.join(OPERATORS)}, got {operator!r}")
    rng = np.random.default_rng(seed)
    # Drawn in the order a one-by-one loop draws them: attempt i's seed, then its style.
    plan = []
    for i in range(max_attempts):
        episode_seed = int(rng.integers(2**31))
        if operators:
            plan.append((episode_seed, sample_operator(rng, operators[i % len(operators)])))
        else:
            plan.append((episode_seed, DemoStyle.sample(rng)))
    cameras = (config.camera, WRIST_CAMERA) if wrist_camera else (config.camera,)
    args = env_args(config, demonstrator="ScriptedLiftExpert", seed=seed, through_lift=through_lift)
    args["env_kwargs"]["camera_names"] = list(cameras)
    if operators:
        args["stablenode"]["operators"] = list(operators)
    if push is not None:
        args["stablenode"]["push"] = [int(push[0]), int(push[1]), float(push[2]), float(push[3])]

    def attrs_of(i: int, record: dict[str, Any]) -> dict[str, Any]:
        attrs = {"stablenode_style": json.dumps(dataclasses.asdict(plan[i][1]))}
        if operators:
            attrs["stablenode_operator"] = operators[i % len(operators)]
        if "push" in record:
            attrs["stablenode_push"] = json.dumps(record["push"])
        return attrs

    def shortfall(kept: int, tried: int) -> str:
        return (
            f"only {kept} of {tried} scripted attempts lifted the cube "
            f"(max_attempts={max_attempts}); is the rectangle x_range="
            f"{config.x_range}, y_range={config.y_range} within reach?"
        )

    return record_demos(
        out,
        args,
        plan,
        n_demos,
        (_Attempts, (config, through_lift, push, cameras)),
        workers=workers,
        attrs_of=attrs_of,
        valid_fraction=valid_fraction,
        seed=seed,
        progress=progress,
        shortfall=shortfall,
        resume=resume,
    )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``stablenode collect`` options."""
    OPTIONS["task"].add(
        parser,
        help="lift (the options below all apply), or robomimic's next tasks: can "
        "(PickPlaceCan), square (NutAssemblySquare), with robosuite's own placement",
    )
    parser.add_argument("--demos", type=int, default=120, help="successful demos to keep")
    OPTIONS["out"].add(parser, help="output .hdf5 (default: runs/datasets/TASK_scripted.hdf5)")
    OPTIONS["seed"].add(parser, help="seeds episodes, styles and split")
    OPTIONS["rect"].add(
        parser,
        help="cube rectangle as half-widths: x in [-HALF_X, HALF_X], y in [-HALF_Y, HALF_Y] "
        "(default: the paper's 0.03 0.02)",
    )
    parser.add_argument(
        "--x-range", type=float, nargs=2, metavar=("LOW", "HIGH"), help="cube x range, metres"
    )
    parser.add_argument(
        "--y-range", type=float, nargs=2, metavar=("LOW", "HIGH"), help="cube y range, metres"
    )
    parser.add_argument(
        "--operators",
        default="",
        metavar="LIST",
        help="comma-separated operator proficiencies, of better, okay, worse, taken in turn by "
        "the attempts: demos as robomimic's multi-human operators give them (slow moves, "
        "hesitations, side approaches, re-approaches, regrasps); default: the plain styles",
    )
    parser.add_argument(
        "--horizon",
        type=int,
        default=None,
        help="steps before an attempt fails (default: 200, or 500 with --operators, whose "
        "slowest demos take up to about 350 steps)",
    )
    parser.add_argument("--valid-fraction", type=float, default=0.1, help="share in mask/valid")
    parser.add_argument(
        "--stop-at-success",
        action="store_true",
        help="end each demo at the success step (default: record the scripted lift to its top)",
    )
    parser.add_argument(
        "--push",
        type=float,
        nargs=4,
        metavar=("FIRST", "LAST", "LOW", "HIGH"),
        help="push each cube once, before a step uniform in FIRST..LAST, by LOW to HIGH metres in "
        "a seeded direction; the expert re-plans on the live cube (demos for a re-planning "
        "policy, train --replan-data)",
    )
    parser.add_argument(
        "--wrist-camera",
        action="store_true",
        help="also store the wrist camera's frames (robot0_eye_in_hand_image), robomimic's "
        "standard image observations, so its image agents (stablenode baseline bc-rnn) train "
        "on the same demos",
    )
    parser.add_argument(
        "--grasp-outward",
        type=float,
        default=0.0,
        metavar="MM",
        help="square: grasp the handle this many mm outward of robosuite's handle site (10 mm "
        "outside the nut's ring; the handle's free length ends 25 mm beyond it)",
    )
    OPTIONS["workers"].add(parser, default=1, help="processes, one simulator each (same demos)")
    OPTIONS["force"].add(parser, help="replace an existing --out file")
    parser.add_argument(
        "--resume",
        action="store_true",
        help="keep the demos of a collection that stops (in .NAME.partial beside --out) and "
        "go on from them when run again with the same options: the same file as one "
        "uninterrupted run; run again once it is done, it keeps the file",
    )
    add_options(parser, "no_progress")


def run(args: argparse.Namespace) -> int:
    """Runs ``stablenode collect``; bad options raise ``ValueError``."""
    if args.out is None:
        args.out = Path(f"runs/datasets/{args.task}_scripted.hdf5")
    if args.force and args.resume:
        raise ValueError("--force replaces --out and --resume keeps it: pass one of them")
    if args.out.exists() and not args.force and not args.resume:
        raise ValueError(
            f"--out {args.out} exists; pass --force to replace it, or --resume to keep it "
            "if it holds these demos"
        )
    if args.out.suffix not in (".hdf5", ".h5"):
        raise ValueError(f"--out must end in .hdf5 or .h5, got {args.out}")
    if args.grasp_outward and args.task != "square":
        raise ValueError(f"--grasp-outward: Square's option, not {args.task}'s")
    if not -10 <= args.grasp_outward <= 25:  # the handle's free length, as the help says
        raise ValueError(
            f"--grasp-outward must be in [-10, 25] mm (the handle between the nut's ring and "
            f"its end), got {args.grasp_outward:g}"
        )
    if args.task != "lift":
        return _run_task(args)
    operators = tuple(name.strip() for name in args.operators.split(",") if name.strip())
    horizon = args.horizon if args.horizon is not None else 500 if operators else 200
    changes: dict[str, Any] = {"horizon": horizon}
    if args.rect is not None:
        if args.x_range is not None or args.y_range is not None:
            raise ValueError("give either --rect or --x-range/--y-range, not both")
        half_x, half_y = args.rect
        if half_x < 0 or half_y < 0:
            raise ValueError(f"--rect half-widths must be >= 0, got {args.rect}")
        changes |= {"x_range": (-half_x, half_x), "y_range": (-half_y, half_y)}
    if args.x_range is not None:
        changes["x_range"] = tuple(args.x_range)
    if args.y_range is not None:
        changes["y_range"] = tuple(args.y_range)
    config = LiftConfig().replace(**changes)
    summary = collect_demos(
        args.out,
        args.demos,
        seed=args.seed,
        config=config,
        valid_fraction=args.valid_fraction,
        progress=not args.no_progress,
        through_lift=not args.stop_at_success,
        workers=args.workers,
        operators=operators,
        push=args.push,
        wrist_camera=args.wrist_camera,
        resume=args.resume,
    )
    print(
        f"{'kept' if summary.kept else 'wrote'} {summary.demos} demos ({summary.total_samples} "
        f"steps) {'at' if summary.kept else 'to'} {summary.path}; "
        f"scripted success {summary.demos}/{summary.attempts} = {summary.success_rate:.1%}"
    )
    return 0


#: The options that shape Lift's scene or demonstrator alone, with their defaults.
_LIFT_ONLY = {
    "rect": None,
    "x_range": None,
    "y_range": None,
    "operators": "",
    "stop_at_success": False,
    "push": None,
}


def _run_task(args: argparse.Namespace) -> int:
    from stablenode_policy.envs.tasks import TaskConfig

    from .collect_tasks import collect_task_demos

    given = [k for k, default in _LIFT_ONLY.items() if getattr(args, k) != default]
    if given:
        flags = ", ".join("--" + k.replace("_", "-") for k in given)
        raise ValueError(f"{flags}: Lift's options, not {args.task}'s")
    config = TaskConfig(args.task, horizon=args.horizon)
    summary = collect_task_demos(
        args.out,
        args.demos,
        args.task,
        seed=args.seed,
        config=config,
        valid_fraction=args.valid_fraction,
        progress=not args.no_progress,
        workers=args.workers,
        wrist_camera=args.wrist_camera,
        grasp_outward=args.grasp_outward / 1000,
        resume=args.resume,
    )
    print(
        f"{'kept' if summary.kept else 'wrote'} {summary.demos} {args.task} demos "
        f"({summary.total_samples} steps) {'at' if summary.kept else 'to'} {summary.path}; "
        f"scripted success {summary.demos}/{summary.attempts} = "
        f"{summary.success_rate:.1%}"
    )
    return 0
