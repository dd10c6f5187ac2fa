"""What ``stablenode train`` trains a Lift model on, read from robomimic HDF5 files: the demos,
synthetic ones made from them (``--augment``) and, for a re-planning policy, pairs of a later
frame and the rest of its demo (``--replan-every``, ``--replan-data``).

:func:`lift_training_data` returns a :class:`~stablenode_policy.lift.training.LiftTrainingData`
for :func:`~stablenode_policy.lift.training.train_lift`.

Why one module: a finished run is told from its checkpoint by :func:`describe` alone, without
building its data again (thousands of synthetic demos are rendered), so the description and
the two readers that make what it describes (Lift's, the tasks') must agree option by option;
they are kept side by side, with :func:`train_lift_from_file`, which chooses between them.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from stablenode_policy.checks import check_int, check_number
from stablenode_policy.lift.training import LiftTrainingData, training_rectangle

__all__ = [
    "AUGMENT_MAPS",
    "describe",
    "lift_training_data",
    "task_training_data",
    "train_lift_from_file",
]

#: ``--augment-map`` choices.
AUGMENT_MAPS = ("fitted", "camera", "camera-mean", "render")


def describe(
    dataset: str | Path,
    names: Sequence[str],
    filter_key: str | None,
    augment: int,
    *,
    task: str = "lift",
    augment_rect: tuple[float, float] | None = None,
    augment_map: str = "fitted",
    augment_arm: bool = False,
    replan_every: int = 0,
    replan_data: str | Path | None = None,
    replan_names: Sequence[str] | None = None,
) -> dict[str, Any]:
    """A training set's description as checkpoints record it (``info``): the file, its demos'
    ``names``, the mask and what was made of them. Options at their defaults are left out, so a
    run that predates an option resumes unchanged; a re-planning set's ``pairs`` are added by
    its reader, which counts them."""
    info: dict[str, Any] = {
        "path": str(dataset),
        "names": list(names),
        "demos": len(names),
        "filter_key": filter_key,
    }
    if task != "lift":
        info["task"] = task
    info["augment"] = augment
    if augment_rect is not None:
        info["augment_rect"] = list(augment_rect)
    if augment_map != "fitted":
        info["augment_map"] = augment_map
    if augment_arm:
        info["augment_arm"] = True
    if replan_every:
        info["replan_every"] = replan_every
    if replan_data is not None:
        info["replan_data"] = {"path": str(replan_data), "names": list(replan_names or [])}
    return info


def lift_training_data(
    dataset: str | Path,
    n_demos: int | None = None,
    *,
    filter_key: str | None = None,
    rect: tuple[float, float] | None = None,
    augment: int = 0,
    augment_rect: tuple[float, float] | None = None,
    augment_map: str = "fitted",
    augment_arm: bool = False,
    seed: int = 0,
    replan_every: int = 0,
    replan_data: str | Path | None = None,
    warn: bool = True,
) -> LiftTrainingData:
    """Reads the training set of a Lift model.

    Args:
        dataset: robomimic HDF5 file.
        n_demos: Demos to train on (the first ``n_demos`` of the file or of its mask);
            ``None``: all of them.
        filter_key: Train on the demos of robomimic's ``mask/<filter_key>`` (e.g.
            ``"train"``); ``None``: every demo in ``data/``.
        rect: Cube rectangle half-widths for a dataset that does not record its own
            (:func:`~stablenode_policy.lift.training.training_rectangle`).
        augment: Synthetic demos to add, the cube moved in real demos' first frames
            (:func:`~stablenode_policy.datasets.augment.augment_demos`, seeded by ``seed``).
        augment_rect: Half-widths of the rectangle the synthetic demos' cubes are drawn from;
            ``None``: the training rectangle. The model's rectangle (its attractors, and the
            evaluation's default scene) stays the training rectangle.
        augment_map: Where a synthetic demo's cube is drawn: ``"fitted"``, an affine map
            fitted from the demos' grasp points to their cubes' pixels; ``"camera"``, the
            scene's calibrated camera (:func:`~stablenode_policy.envs.lift.camera_projection`
            of the scene the demos' ``env_args`` describe); ``"camera-mean"``, the camera with
            the demos' mean grasp offset; ``"render"``, the cube moved in the demo's first
            MuJoCo state and the scene rendered again, each demo keeping its own grasp offset
            (:func:`~stablenode_policy.datasets.augment_tasks.task_augment`, as Can's).
        augment_arm: With ``"render"``: the arm's start pose drawn again as robosuite's reset
            draws it, the path starting where the hand then is.
        seed: Seed of the synthetic demos (the training seed).
        replan_every: For a policy that re-plans from live frames
            (``StableNODEPolicy(replan_every=...)``): also train on pairs of a later frame and
            the rest of its demo, from every ``replan_every``-th step of each real demo while
            its gripper is open (:func:`~stablenode_policy.lift.targets.replan_starts`); each
            rest spans its share of the demo's ODE time, so plans keep the demos' pace.
        replan_data: A second robomimic file whose demos give such pairs only, from the step
            each demo's cube was pushed on (``stablenode collect --push``) and every
            ``replan_every`` steps after: frames that show the cube moved while the arm heads
            for where it was, paired with the expert's re-planned rest.
        warn: Print the rectangle's warning (a dataset that does not record its own) to stderr.
    """
    from stablenode_policy.datasets import load_demos, load_frames, push_steps
    from stablenode_policy.lift.targets import replan_starts

    n_demos = None if n_demos is None else check_int("--demos", n_demos, 1)
    augment = check_int("--augment", augment, 0)
    replan_every = check_int("--replan-every", replan_every, 0)
    if replan_data is not None and not replan_every:
        raise ValueError("--replan-data needs --replan-every N")
    demos = load_demos(dataset, filter_key=filter_key, max_demos=n_demos)
    if n_demos is not None and len(demos) < n_demos:
        which = "" if filter_key is None else f" in mask/{filter_key}"
        raise ValueError(f"--demos {n_demos}, but {dataset} holds only {len(demos)} demos{which}")
    real_names, real = list(demos.names), demos
    rect, warning = training_rectangle(demos.env_args, rect)
    if warning is not None and warn:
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
    if augment_arm and augment_map != "render":
        raise ValueError("--augment-arm needs --augment-map render (or --task can)")
    made = None
    if augment:
        where = rect if augment_rect is None else {"x_range": (-hx, hx), "y_range": (-hy, hy)}
        scene = None
        if augment_map != "fitted":  # the demos' scene: its camera, or its simulator
            from stablenode_policy.envs.env_args import lift_config_from_env_args
            from stablenode_policy.envs.lift import LiftConfig

            fields, _ = lift_config_from_env_args(demos.env_args) if demos.env_args else ({}, [])
            scene = LiftConfig(**fields)
        if augment_map == "render":
            from stablenode_policy.datasets.augment_tasks import first_states, task_augment

            states = first_states(dataset, demos.names)
            region = tuple(zip(where["x_range"], where["y_range"], strict=True))
            made = task_augment(
                "lift", states, demos.eef_pos, demos.gripper, augment, seed,
                arm=augment_arm, lift_config=scene, region=region,
            )  # fmt: skip
        else:
            from stablenode_policy.datasets.augment import augment_demos
            from stablenode_policy.envs.lift import camera_projection

            project = None if scene is None else camera_projection(scene)
            demos = augment_demos(
                demos, augment, where, seed, project, augment_map == "camera-mean"
            )
    frames, eef_pos, gripper = demos.first_frames, list(demos.eef_pos), list(demos.gripper)
    if made is not None:
        frames = np.concatenate([frames, made["frames"]])
        eef_pos, gripper = eef_pos + made["eef_pos"], gripper + made["gripper"]
    whole = len(eef_pos)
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
    info = describe(
        dataset,
        real_names,
        filter_key,
        augment,
        augment_rect=augment_rect,
        augment_map=augment_map,
        augment_arm=augment_arm,
        replan_every=replan_every,
        replan_data=replan_data,
        replan_names=replan_names,
    )
    if replan_every:
        info["pairs"] = len(frames)
    return LiftTrainingData(
        frames=frames,
        eef_pos=eef_pos,
        gripper=gripper,
        whole=whole,
        shares=shares,
        rect=rect,
        env_args=demos.env_args,
        info=info,
    )


def task_training_data(
    dataset: str | Path,
    task: str,
    n_demos: int | None = None,
    *,
    filter_key: str | None = None,
    augment: int = 0,
    augment_arm: bool = False,
    seed: int = 0,
    replan_every: int = 0,
) -> LiftTrainingData:
    """Reads the training set of a Can or Square model: each demo's first frame and its whole
    path (approach, grasp, carry, release, leave) with its gripper channel, and ``augment``
    synthetic demos made from them, the object moved and rendered again
    (:func:`~stablenode_policy.datasets.augment_tasks.task_augment`, seeded by ``seed``; with
    ``augment_arm``, Can's, the arm's start pose drawn again too).
    With ``replan_every``, also pairs of a later frame of each real demo and the demo's rest,
    every ``replan_every`` steps of the approach (before the first close), as for Lift
    (:func:`lift_training_data`); a rest's heading stays measured from the demo's first step,
    the orientation a re-planning policy keeps holding.

    The plans end where the demos end, so the model's one attractor (``goals``) is the demos'
    mean end point and gripper state: for Can, over the can's quadrant of bin 2, the gripper
    open; for Square, around the peg, at the demos' mean final heading (robosuite counts the
    nut placed once it is around the peg, still held, and a demo ends a few steps later).
    Square's model also learns the hand's heading
    (:func:`~stablenode_policy.datasets.robomimic.load_headings`).

    Raises:
        ValueError: the file holds another task's demos, or too few.
    """
    from stablenode_policy.datasets import load_demos, load_frames
    from stablenode_policy.envs.tasks import TASKS
    from stablenode_policy.lift.targets import replan_starts

    if task not in TASKS:
        raise ValueError(f"task must be one of {sorted(TASKS)}, got {task!r}")
    n_demos = None if n_demos is None else check_int("--demos", n_demos, 1)
    replan_every = check_int("--replan-every", replan_every, 0)
    augment = check_int("--augment", augment, 0)
    if augment_arm and not augment:
        raise ValueError("--augment-arm needs --augment N")
    demos = load_demos(dataset, filter_key=filter_key, max_demos=n_demos)
    env_name = demos.env_args.get("env_name")
    if env_name != TASKS[task].env_name:
        raise ValueError(
            f"--task {task} trains on {TASKS[task].env_name} demos, but {dataset} holds "
            f"{env_name or 'no env_name'} demos"
        )
    if n_demos is not None and len(demos) < n_demos:
        raise ValueError(f"--demos {n_demos}, but {dataset} holds only {len(demos)} demos")
    end = np.mean([np.asarray(p[-1], np.float64) for p in demos.eef_pos], axis=0)
    goal = [*end, float(np.mean([g[-1] for g in demos.gripper]))]
    yaw = None
    if task == "square":  # the hand turns to the handle, then the nut to the peg
        from stablenode_policy.datasets import load_headings

        yaw = load_headings(dataset, demos.names)
        goal.append(float(np.mean([h[-1] for h in yaw])))
    frames, eef_pos, gripper = demos.first_frames, list(demos.eef_pos), list(demos.gripper)
    if augment:
        from stablenode_policy.datasets.augment_tasks import first_states, task_augment

        states = first_states(dataset, demos.names)
        made = task_augment(task, states, eef_pos, gripper, augment, seed, yaw, arm=augment_arm)
        frames = np.concatenate([frames, made["frames"]])
        eef_pos, gripper = eef_pos + made["eef_pos"], gripper + made["gripper"]
        yaw = None if yaw is None else yaw + made["yaw"]
    whole, shares = len(eef_pos), None
    info = describe(
        dataset, demos.names, filter_key, augment, task=task, augment_arm=augment_arm,
        replan_every=replan_every,
    )  # fmt: skip
    if replan_every:
        picks, shares = [], [1.0] * whole
        rows = zip(demos.names, demos.eef_pos, demos.gripper, strict=True)  # the real demos
        for i, (name, pos, grip) in enumerate(rows):
            for k in replan_starts(grip, replan_every):
                if k == 0:
                    continue  # the first frame's pair is the whole demo, already in
                picks.append((name, k))
                eef_pos.append(pos[k:])
                gripper.append(grip[k:])
                shares.append((len(pos) - 1 - k) / (len(pos) - 1))
                if yaw is not None:
                    yaw.append(yaw[i][k:])
        if picks:
            frames = np.concatenate([frames, load_frames(dataset, picks)])
        info["pairs"] = len(frames)
    return LiftTrainingData(
        frames=frames,
        eef_pos=eef_pos,
        gripper=gripper,
        whole=whole,
        shares=shares,
        rect={},
        env_args=demos.env_args,
        info=info,
        goals=(tuple(round(float(v), 4) for v in goal),),
        yaw=yaw,
    )


def train_lift_from_file(
    dataset: str | Path,
    out: str | Path,
    n_demos: int | None = None,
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
    device: str | Any = "cpu",
    filter_key: str | None = None,
    rect: tuple[float, float] | None = None,
    augment_rect: tuple[float, float] | None = None,
    augment_map: str = "fitted",
    augment_arm: bool = False,
    replan_every: int = 0,
    replan_data: str | Path | None = None,
    task: str = "lift",
) -> Path:
    """What ``stablenode train`` does: reads ``dataset``'s training set
    (:func:`lift_training_data`, or :func:`task_training_data` for ``task`` ``"can"`` or
    ``"square"``) and trains on it (:func:`~stablenode_policy.lift.training.train_lift`);
    returns the checkpoint path.

    The arguments are those functions'; ``train_config``'s seed seeds the synthetic demos.
    """
    from stablenode_policy.datasets import load_demos
    from stablenode_policy.lift.model import LIFT_TRAIN
    from stablenode_policy.lift.training import check_out, finished_step, train_lift
    from stablenode_policy.train import rank_and_world

    path = check_out(out, resume, force)  # before the data is read
    if resume and path.exists():  # a finished run: said so before its data is built again
        n = None if n_demos is None else check_int("--demos", n_demos, 1)
        described = describe(
            dataset,
            load_demos(dataset, filter_key=filter_key, max_demos=n).names,
            filter_key,
            check_int("--augment", augment, 0),
            task=task,
            augment_rect=augment_rect,
            augment_map=augment_map,
            augment_arm=augment_arm,
            replan_every=replan_every,
            replan_data=replan_data,
            replan_names=None if replan_data is None else load_demos(replan_data).names,
        )
        step = finished_step(path, train_config or LIFT_TRAIN, described, model_overrides)
        if step is not None:
            if rank_and_world()[0] == 0:
                print(f"{path}: already trained for {step} steps")
            return path
    if task != "lift":
        lift_only = {
            "--augment-rect": augment_rect,
            "--augment-map": augment_map != "fitted",
            "--rect": rect,
            "--replan-data": replan_data,
        }
        given = [flag for flag, value in lift_only.items() if value]
        if given:
            raise ValueError(f"{', '.join(given)}: Lift's options, not --task {task}'s")
        data = task_training_data(
            dataset,
            task,
            n_demos,
            filter_key=filter_key,
            augment=augment,
            augment_arm=augment_arm,
            seed=(train_config or LIFT_TRAIN).seed,
            replan_every=replan_every,
        )
    else:
        data = lift_training_data(
            dataset,
            n_demos,
            filter_key=filter_key,
            rect=rect,
            augment=augment,
            augment_rect=augment_rect,
            augment_map=augment_map,
            augment_arm=augment_arm,
            seed=(train_config or LIFT_TRAIN).seed,
            replan_every=replan_every,
            replan_data=replan_data,
            warn=rank_and_world()[0] == 0,
        )
    return train_lift(
        data,
        out,
        model_overrides,
        train_config,
        resume=resume,
        force=force,
        checkpoint_every=checkpoint_every,
        tensorboard=tensorboard,
        progress=progress,
        command=command,
        device=device,
    )
