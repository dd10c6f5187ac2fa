"""Where an image-only plan closes the gripper, against where the cube is: a fast proxy for the
success rate of ``--gripper learned`` checkpoints.

Run ``python -m stablenode_policy.eval.success.plan_errors --checkpoint checkpoints/NAME.pt``. It
resets the evaluation's scenes (trial ``i`` with seed ``--seed + i``, the scene from
:func:`~stablenode_policy.eval.success.scene.scene_of`, so the same cubes as ``stablenode evaluate``
with the same options), plans from each first frame and takes the plan's closing point (its first
waypoint whose gripper channel is positive, the tracker's ``learned`` rule). It prints the closing
point's distance from the cube's centre in the table plane (lateral) and its height against the
cube's centre, and the share of plans that close within 10 and 15 mm laterally. No control step is
simulated: 1000 trials cost about a minute of one core with soft resets, against half an hour to run
them. With ``--trials-file`` (an evaluation's ``trials.jsonl`` on the same seeds) it also prints the
success rate per band of lateral error, and, where the trials recorded it (their ``grasp``), per
band of where the hand really was when the gripper closed (:func:`executed_grasps`).

With ``--dataset D`` it plans from the demos' own first frames instead and measures each
closing point against that demo's grasp (the hand at its last approach step,
:func:`~stablenode_policy.lift.targets.approach_end`), and, for a model with the heading
channel, the planned heading there against the demo's: how well a checkpoint fits what it was
trained on, for Lift and for the tasks (Can, Square) alike.

With ``--task can|square`` it resets that task's scenes (trial ``i`` with seed ``--seed + i``,
as ``stablenode evaluate --task`` does) and measures each closing point against where the
task's demonstrator aims its grasp in that scene (the can's centre; the nut's handle site once
the nut has landed from robosuite's drop at reset, the height against the site's) and, for
Square, the planned heading against the demonstrator's grasp heading, either way round along
the handle: how well a task checkpoint plans on scenes it was not trained on. With
``--trials-file`` it also gives Square's success per heading band and band along the handle
together (a plan must be right on both).

``--records FILE`` summarises the records an earlier run wrote (``--out``) instead of planning
again; no checkpoint is needed then.

Why one module: it is one command, and its records (one per plan) and its tables are one
format: the three planners write the records the tables read and ``--records`` reads them
back; outside it, only :mod:`~stablenode_policy.eval.success.mess_costs` calls a planner.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from stablenode_policy.lift.policy import closing_points

__all__ = ["closing_points", "demo_errors", "main", "plan_errors", "task_errors"]

#: Lateral error bands (mm) reported with their success rates.
BANDS = (0.0, 5.0, 10.0, 15.0, 20.0, np.inf)
#: Bands of Square's signed errors along and across the handle (mm), and of heading (degrees).
SIGNED_BANDS = (-np.inf, -15.0, -10.0, -5.0, 0.0, 5.0, 10.0, 15.0, np.inf)
HEADING_BANDS = (0.0, 5.0, 10.0, 20.0, 90.0)
#: The two-way table's bands: heading (degrees) by error along the handle (mm), where inward
#: of the site the fingers meet the nut's ring and outward the handle leaves room.
JOINT_BANDS = ((0.0, 5.0, 10.0, 90.0), (-np.inf, -5.0, 15.0, np.inf))


def plan_errors(
    checkpoint: str | Path,
    trials: int = 1000,
    seed: int = 0,
    distribution: str = "checkpoint",
    rect: tuple[float, float] | None = None,
    batch: int = 100,
    progress: bool = True,
) -> list[dict[str, Any]]:
    """One record per trial: ``trial``, ``seed``, ``cube`` (its centre), ``closing`` (the
    plan's closing point), ``lateral_mm`` and ``height_mm`` (closing point minus cube centre),
    ``closing_step`` (the plan's step of its closing point: how long it takes to get there)."""
    import torch
    from tqdm.auto import tqdm

    from stablenode_policy.envs.lift import LiftEnv
    from stablenode_policy.eval.success.scene import scene_of
    from stablenode_policy.lift.policy import StableNODEPolicy

    torch.set_num_threads(1)
    policy = StableNODEPolicy.load(checkpoint)
    if policy.config.gripper != "learned":
        raise ValueError(
            f"{checkpoint}: a --gripper learned checkpoint has a closing point; "
            f"this one is {policy.config.gripper!r}"
        )
    env = LiftEnv(**scene_of(Path(checkpoint), distribution, rect))
    frames, cubes = [], []
    try:
        for i in tqdm(range(trials), desc="scenes", disable=not progress):
            obs, _ = env.reset(seed=seed + i)
            frames.append(obs["agentview_image"])
            cubes.append(obs["cube_pos"].copy())
    finally:
        env.close()
    points = [
        closing_points(policy.plan(np.stack(frames[i : i + batch]), full=True))
        for i in range(0, trials, batch)
    ]
    closing = np.concatenate([c for c, _ in points])
    index = np.concatenate([k for _, k in points])
    cubes_a = np.array(cubes)
    lateral = np.linalg.norm(closing[:, :2] - cubes_a[:, :2], axis=1) * 1000
    height = (closing[:, 2] - cubes_a[:, 2]) * 1000
    return [
        {
            "trial": i,
            "seed": seed + i,
            "cube": np.round(cubes_a[i], 5).tolist(),
            "closing": np.round(closing[i], 5).tolist(),
            "lateral_mm": round(float(lateral[i]), 2),
            "height_mm": round(float(height[i]), 2),
            "closing_step": int(index[i]),
        }
        for i in range(trials)
    ]


def _closing_record(target: np.ndarray, closing: np.ndarray, index: int) -> dict[str, Any]:
    """A plan's closing point against ``target`` (world, metres): the record fields
    :func:`demo_errors` and :func:`task_errors` share."""
    return {
        "cube": np.round(target, 5).tolist(),
        "closing": np.round(closing, 5).tolist(),
        "lateral_mm": round(float(np.linalg.norm(closing[:2] - target[:2]) * 1000), 2),
        "height_mm": round(float((closing[2] - target[2]) * 1000), 2),
        "closing_step": int(index),
    }


def demo_errors(
    checkpoint: str | Path, dataset: str | Path, batch: int = 50
) -> list[dict[str, Any]]:
    """One record per demo of ``dataset``: ``demo``, ``cube`` (here: the demo's grasp point),
    ``closing``, ``lateral_mm``, ``height_mm``, ``closing_step`` as :func:`plan_errors` has
    them, and ``heading_deg`` (the planned heading at the closing point against the demo's
    heading at its grasp) for a model with the heading channel."""
    import torch

    from stablenode_policy.datasets import load_demos, load_headings
    from stablenode_policy.lift.policy import StableNODEPolicy
    from stablenode_policy.lift.targets import approach_end

    torch.set_num_threads(1)
    policy = StableNODEPolicy.load(checkpoint)
    if policy.config.gripper != "learned":
        raise ValueError(f"{checkpoint}: only a --gripper learned checkpoint has a closing point")
    demos = load_demos(dataset)
    frames = demos.first_frames
    plans = np.concatenate(
        [policy.plan(frames[i : i + batch], full=True) for i in range(0, len(frames), batch)]
    )
    closing, index = closing_points(plans)
    pairs = zip(demos.eef_pos, demos.gripper, strict=True)
    grasp = [approach_end(g, np.asarray(p)[:, 2]) for p, g in pairs]
    target = np.array([np.asarray(p)[k] for p, k in zip(demos.eef_pos, grasp, strict=True)])
    headings = load_headings(dataset, demos.names) if policy.config.yaw else None
    records = []
    for i, name in enumerate(demos.names):
        record = {"demo": name, **_closing_record(target[i], closing[i], index[i])}
        if headings is not None:
            error = plans[i, index[i], 7] - headings[i][grasp[i]]
            record["heading_deg"] = round(float(np.degrees(abs(error))), 2)
        records.append(record)
    return records


def task_errors(
    checkpoint: str | Path, task: str, trials: int = 1000, seed: int = 0, batch: int = 50
) -> list[dict[str, Any]]:
    """One record per scene of ``task`` (trial ``i`` on seed ``seed + i``): ``trial``, ``seed``,
    ``cube`` (here: where the demonstrator grasps, as it did for the checkpoint's demos: on
    Square at the handle site, or its ``grasp_outward`` along the handle from it),
    ``closing``, ``lateral_mm``, ``height_mm``, ``closing_step`` as :func:`plan_errors` has
    them, ``object_yaw`` (radians) and, for Square, ``along_mm`` and ``across_mm``: the
    closing point's offset from that grasp point along the
    handle (outward from the nut's centre positive) and across it (to the handle's left
    positive); for a model with the heading channel, ``heading_deg``: the planned heading at the
    closing point against the demonstrator's grasp heading, modulo half a turn (the hand is
    symmetric under it)."""
    import math

    import torch

    from stablenode_policy.checkpoint import load_checkpoint
    from stablenode_policy.datasets.collect_tasks import scene_facts
    from stablenode_policy.datasets.task_experts import grasp_turn, square_grasp
    from stablenode_policy.envs.tasks import TaskEnv
    from stablenode_policy.eval.success.scene import check_task_checkpoint
    from stablenode_policy.lift.policy import StableNODEPolicy
    from stablenode_policy.lift.rotations import wrap, yaw_of

    check_task_checkpoint(checkpoint, task)
    torch.set_num_threads(1)
    policy = StableNODEPolicy.load(checkpoint)
    if policy.config.gripper != "learned":
        raise ValueError(f"{checkpoint}: only a --gripper learned checkpoint has a closing point")
    # where the demonstrator that made the checkpoint's demos grasped (Square: along the handle)
    recorded = load_checkpoint(checkpoint, kind="lift").get("env_args", {}).get("stablenode", {})
    grasp_outward = float(recorded.get("grasp_outward", 0.0))
    env = TaskEnv(task=task)
    frames, grasps, headings, yaws, outward = [], [], [], [], []
    try:
        for i in range(trials):
            obs, _ = env.reset(seed=seed + i)
            frames.append(obs["agentview_image"])
            yaws.append(yaw_of(obs["object_quat"]))
            facts = scene_facts(task, env.sim_env, obs)
            if "handle" in facts:  # Square: the handle site, the hand along the handle
                handle = _settled(env.sim_env, facts["handle"], obs)
                radial = (handle - obs["object_pos"])[:2]
                want = math.atan2(radial[1], radial[0]) - facts["start_yaw"]
                grasps.append(square_grasp(handle, obs["object_pos"], grasp_outward))
                headings.append(grasp_turn(want))
                outward.append(radial / np.linalg.norm(radial))
            else:  # Can: the can's centre
                grasps.append(np.asarray(obs["object_pos"], dtype=np.float64))
    finally:
        env.close()
    plans = np.concatenate(
        [policy.plan(np.stack(frames[i : i + batch]), full=True) for i in range(0, trials, batch)]
    )
    closing, index = closing_points(plans)
    target = np.array(grasps)
    records = []
    for i in range(trials):
        record = {
            "trial": i,
            "seed": seed + i,
            **_closing_record(target[i], closing[i], index[i]),
            "object_yaw": round(float(yaws[i]), 6),
        }
        if outward:
            along, across = _along_across((closing[i] - target[i])[:2] * 1000, outward[i])
            record["along_mm"], record["across_mm"] = round(along, 2), round(across, 2)
        if policy.config.yaw and headings:
            error = wrap(float(plans[i, index[i], 7]) - headings[i], math.pi)
            record["heading_deg"] = round(math.degrees(abs(error)), 2)
        records.append(record)
    return records


#: Simulated seconds after reset by which robosuite's Square nut, dropped from 6 cm above the
#: table, has come to rest (it lands within 5 control steps, 0.25 s).
SETTLE_S = 0.5


def _settled(sim_env: Any, site: Any, obs: Any) -> np.ndarray:
    """Where ``site(obs)`` is once the scene's objects have come to rest: the physics stepped
    :data:`SETTLE_S` on from reset, the arm left to itself (the scene is not used after). The
    demonstrator reads the site live, so it grasps where the nut lies, not where it was dropped
    from (60 mm higher, within microns in the table plane)."""
    for _ in range(round(SETTLE_S / sim_env.sim.model.opt.timestep)):
        sim_env.sim.step()
    return np.array(site(obs))


def _summary(
    records: list[dict[str, Any]], outcomes: dict[int, bool] | None, target: str = "cube"
) -> str:
    """The printed summary; ``target`` names what ``cube`` holds (``"grasp"``: a demo's,
    ``"scene"``: the demonstrator's grasp in the scene)."""
    against = {"cube": "the cube's centre", "grasp": "the demo's grasp"}.get(
        target, "the demonstrator's grasp site"
    )
    target = "cube" if target == "cube" else "grasp"
    lateral = np.array([r["lateral_mm"] for r in records])
    height = np.array([r["height_mm"] for r in records])
    q = np.percentile(lateral, [50, 95, 99])
    lines = [
        f"{len(records)} plans: lateral error of the closing point median {q[0]:.1f} mm, "
        f"95th percentile {q[1]:.1f} mm, 99th {q[2]:.1f} mm, max {lateral.max():.1f} mm",
        f"within 10 mm: {np.mean(lateral <= 10):.1%}; within 15 mm: {np.mean(lateral <= 15):.1%}",
        f"height against {against}: median {np.median(height):+.1f} mm, "
        f"below -20 mm: {np.mean(height < -20):.1%}, above +20 mm: {np.mean(height > 20):.1%}",
    ]
    if all("heading_deg" in r for r in records):
        heading = np.array([r["heading_deg"] for r in records])
        lines.append(
            f"heading at the closing point: median {np.median(heading):.1f} degrees, "
            f"90th percentile {np.percentile(heading, 90):.1f}"
        )
    if all("closing_step" in r for r in records):
        steps = np.array([r["closing_step"] for r in records])
        lines.append(f"closing step of the plan: median {np.median(steps):.0f}, max {steps.max()}")
    cube = np.array([r["cube"] for r in records])
    closing = np.array([r["closing"] for r in records])
    for axis, name in ((0, "x"), (1, "y")):
        if np.ptp(cube[:, axis]) > 0:
            fit = np.polyfit(cube[:, axis], closing[:, axis], 1)
            spread = np.std(closing[:, axis] - np.polyval(fit, cube[:, axis])) * 1000
            lines.append(
                f"{name}: closing {name} = {fit[0]:.2f} {target} {name} {fit[1] * 1000:+.1f} mm, "
                f"scatter about it {spread:.1f} mm (a slope of 1: the plan follows the {target})"
            )
    if outcomes:
        lines += _success_by_band(records, outcomes, "lateral_mm", BANDS, "lateral band (mm)")
        for key, edges, title in (
            ("along_mm", SIGNED_BANDS, "along the handle, outward + (mm)"),
            ("across_mm", SIGNED_BANDS, "across the handle (mm)"),
            ("heading_deg", HEADING_BANDS, "heading band (degrees)"),
        ):
            if all(key in r for r in records):
                lines += _success_by_band(records, outcomes, key, edges, title)
        if all("heading_deg" in r and "along_mm" in r for r in records):
            lines += _success_by_two_bands(records, outcomes)
    return "\n".join(lines)


def _success_by_two_bands(records: list[dict[str, Any]], outcomes: dict[int, bool]) -> list[str]:
    """Lines of a table: trials and success rate per heading band (rows) and band along the
    handle (columns), :data:`JOINT_BANDS`."""
    headings, alongs = JOINT_BANDS
    columns = [(lo, hi) for lo, hi in zip(alongs[:-1], alongs[1:], strict=True)]
    lines = ["heading (degrees) by along the handle (mm)"]
    lines.append(f"{'':16s}" + "".join(f"{f'{lo:.0f} .. {hi:.0f}':>18s}" for lo, hi in columns))
    for lo, hi in zip(headings[:-1], headings[1:], strict=True):
        row = _in_band(records, outcomes, "heading_deg", lo, hi)
        cells = []
        for a, b in columns:
            rows = _in_band(row, outcomes, "along_mm", a, b)
            rate = f"{np.mean([outcomes[r['trial']] for r in rows]):8.1%}" if rows else f"{'-':>8s}"
            cells.append(f"{len(rows):7d} {rate}  ")
        lines.append((f"{lo:6.0f} .. {hi:<6.0f}" + "".join(cells)).rstrip())
    return lines


def _in_band(
    records: list[dict[str, Any]], outcomes: dict[int, bool], key: str, lo: float, hi: float
) -> list[dict[str, Any]]:
    """The records with an outcome whose ``record[key]`` lies in ``[lo, hi)``."""
    return [r for r in records if lo <= r[key] < hi and r["trial"] in outcomes]


def _success_by_band(
    records: list[dict[str, Any]],
    outcomes: dict[int, bool],
    key: str,
    edges: tuple[float, ...],
    title: str,
) -> list[str]:
    """Lines of a table: trials and success rate per band ``[lo, hi)`` of ``record[key]``."""
    lines = [f"{title:34s}  trials   success"]
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        rows = _in_band(records, outcomes, key, lo, hi)
        if rows:
            rate = np.mean([outcomes[r["trial"]] for r in rows])
            lines.append(f"{lo:6.0f} .. {hi:<6.0f}{'':20s}  {len(rows):6d}   {rate:7.1%}")
    return lines


#: Bands of the hand's height above the grasp target when it closed (mm).
HEIGHT_BANDS = (-np.inf, 0.0, 3.0, 6.0, 9.0, 12.0, np.inf)


def executed_grasps(trials: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Where the hand was when each trial's gripper first closed, against what the
    demonstrator grasps (the trial records' ``grasp``): ``lateral_mm`` in the table plane,
    ``height_mm`` above it, and for Square ``along_mm``/``across_mm`` as :func:`task_errors`
    measures plans. Trials whose gripper never closed are left out."""
    out = []
    for trial in trials:
        grasp = trial.get("grasp")
        if grasp is None:
            continue
        hand, target = np.array(grasp["hand"]), np.array(grasp["target"])
        d = (hand - target) * 1000
        row = {"trial": trial["trial"], "lateral_mm": float(np.hypot(*d[:2])), "height_mm": d[2]}
        if "object" in grasp:  # Square: along the handle, outward from the nut's centre
            radial = (target - np.array(grasp["object"]))[:2]
            row["along_mm"], row["across_mm"] = _along_across(
                d[:2], radial / np.linalg.norm(radial)
            )
        out.append(row)
    return out


def _along_across(offset: np.ndarray, outward: np.ndarray) -> tuple[float, float]:
    """An offset in the table plane split along the handle's unit vector ``outward`` and
    across it (to the handle's left positive)."""
    ux, uy = outward
    return float(offset @ (ux, uy)), float(offset @ (-uy, ux))


def _executed_summary(trials: list[dict[str, Any]]) -> list[str]:
    """Success per band of where the hand closed (:func:`executed_grasps`)."""
    rows = executed_grasps(trials)
    if not rows:
        return []
    outcomes = {t["trial"]: bool(t["success"]) for t in trials}
    lines = [f"where the hand closed, {len(rows)} trials of {len(trials)} (the trials file):"]
    lines += _success_by_band(rows, outcomes, "lateral_mm", BANDS, "hand, lateral (mm)")
    lines += _success_by_band(rows, outcomes, "height_mm", HEIGHT_BANDS, "hand, height above (mm)")
    if all("along_mm" in r for r in rows):
        lines += _success_by_band(rows, outcomes, "along_mm", SIGNED_BANDS, "hand, along (mm)")
        lines += _success_by_band(rows, outcomes, "across_mm", SIGNED_BANDS, "hand, across (mm)")
    return lines


def main(argv: list[str] | None = None) -> int:
    from stablenode_policy.eval.success.scene import add_scene_options
    from stablenode_policy.options import OPTIONS
    from stablenode_policy.records import read_jsonl

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    OPTIONS["checkpoint"].add(p, help="a Lift checkpoint (or a task's, with --task)")
    OPTIONS["trials"].add(p, help="scenes planned from")
    OPTIONS["seed"].add(p, help="trial i resets with seed SEED + i")
    add_scene_options(p)
    p.add_argument(
        "--trials-file",
        type=Path,
        default=None,
        help="an evaluation's trials.jsonl on the same seeds: success per error band",
    )
    p.add_argument(
        "--dataset",
        type=Path,
        default=None,
        help="plan from these demos' first frames, against their grasps (Lift or a task)",
    )
    p.add_argument(
        "--task",
        choices=("can", "square"),
        default=None,
        help="plan on this task's scenes, against where its demonstrator grasps",
    )
    p.add_argument("--out", type=Path, default=None, help="write the records here (JSONL)")
    p.add_argument(
        "--records",
        type=Path,
        default=None,
        help="summarise these records (an earlier --out) instead of planning again",
    )
    args = p.parse_args(argv)
    if args.dataset is not None and args.task is not None:
        p.error("--dataset and --task: one or the other")
    if (args.records is None) == (args.checkpoint is None):
        p.error("give --checkpoint (to plan) or --records (to summarise what was planned)")
    if args.records is not None:
        if not args.records.is_file():
            p.error(f"--records {args.records}: no such file")
        records = read_jsonl(args.records)
    elif args.dataset is not None:
        records = demo_errors(args.checkpoint, args.dataset)
    elif args.task is not None:
        records = task_errors(args.checkpoint, args.task, args.trials, args.seed)
    else:
        records = plan_errors(args.checkpoint, args.trials, args.seed, args.distribution, args.rect)
    outcomes = None
    if args.trials_file is not None:
        rows = read_jsonl(args.trials_file)
        outcomes = {
            r["trial"]: bool(r["success"]) for r in rows if r["seed"] == args.seed + r["trial"]
        }
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text("".join(json.dumps(r) + "\n" for r in records))
    target = "grasp" if args.dataset else "scene" if args.task else "cube"
    print(_summary(records, outcomes, target))
    if args.trials_file is not None:
        print("\n".join(_executed_summary([r for r in rows if r["trial"] in outcomes])))
    return 0


if __name__ == "__main__":
    sys.exit(main())
