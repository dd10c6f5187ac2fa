"""Where ``stablenode evaluate``'s trials take place: the scene a checkpoint's ``env_args``
describe, or robosuite's own Lift episodes (``--distribution``), with the rectangle and horizon
a user asks for. :func:`scene_of` gives the :class:`~stablenode_policy.envs.LiftConfig` fields;
the evaluation, the soak benchmark and the animated rollout all build their env from it.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from stablenode_policy.checks import check_int
from stablenode_policy.lift.training import ROBOSUITE_RECTANGLE

__all__ = [
    "DISTRIBUTIONS",
    "ROBOSUITE_EPISODES",
    "add_scene_options",
    "check_task_checkpoint",
    "scene_of",
]

#: Where the trials' scenes come from (``--distribution``).
DISTRIBUTIONS = ("checkpoint", "robosuite")
#: robosuite's own Lift episodes: its default placement (uniform in +-3 cm on both axes, any
#: yaw) and a hard reset, with a new cube size, every episode.
ROBOSUITE_EPISODES = {
    **{key: list(span) for key, span in ROBOSUITE_RECTANGLE.items()},
    "yaw_range": None,
    "hard_reset": True,
}


def add_scene_options(p: argparse.ArgumentParser) -> None:
    """``--distribution`` and ``--rect``, the arguments of :func:`scene_of` (one definition for
    ``stablenode evaluate`` and the plan-error proxy)."""
    from stablenode_policy.options import OPTIONS

    p.add_argument(
        "--distribution",
        choices=DISTRIBUTIONS,
        default="checkpoint",
        help="checkpoint: the scene the checkpoint's env_args describe, the cube in the "
        "rectangle the model was trained for; robosuite: robosuite's own Lift episodes, a hard "
        "reset (a new cube size) every episode and the cube uniform in +-3 cm on both axes",
    )
    OPTIONS["rect"].add(
        p,
        help="cube rectangle half-widths (default: the rectangle the checkpoint was trained "
        "for, else the paper's 0.03 0.02; robosuite's 0.03 0.03 with --distribution robosuite)",
    )


def scene_of(
    checkpoint: Path | None,
    distribution: str = "checkpoint",
    rect: tuple[float, float] | None = None,
    horizon: int | None = None,
) -> dict[str, Any]:
    """The :class:`~stablenode_policy.envs.LiftConfig` fields that the trials run in.

    In order, later ones winning: the scene the checkpoint's ``env_args`` describe (its
    controller rate, horizon, frame size and reset kind; a robomimic checkpoint's are its
    dataset's, with the rectangle; a key that this env cannot honour is printed, one line),
    the rectangle the model was trained for, :data:`ROBOSUITE_EPISODES`
    for ``distribution="robosuite"``, then ``rect`` (half-widths) and ``horizon``. Fields equal
    to the default ``LiftConfig`` are left out, except the rectangle and the horizon, so
    that records of the default scene keep their settings.
    """
    from stablenode_policy.checkpoint import load_checkpoint
    from stablenode_policy.envs.env_args import lift_config_from_env_args
    from stablenode_policy.envs.lift import LiftConfig
    from stablenode_policy.eval.peers.robomimic_agent import read_robomimic_checkpoint

    if distribution not in DISTRIBUTIONS:
        raise ValueError(f"--distribution must be one of {DISTRIBUTIONS}, got {distribution!r}")
    fields: dict[str, Any] = {}
    env_args, model_config = None, None
    robomimic = None if checkpoint is None else read_robomimic_checkpoint(checkpoint)
    if robomimic is not None:  # its env_args are its dataset's, which name the rectangle
        env_args = robomimic["env_metadata"]
    elif checkpoint is not None:
        saved = load_checkpoint(checkpoint, kind="lift")
        env_args, model_config = saved.get("env_args"), saved["model_config"]
    if env_args:
        fields, unhonoured = lift_config_from_env_args(env_args)
        if unhonoured:
            print(
                f"evaluate: {checkpoint}'s env_args ask for what this Lift env cannot "
                f"honour; it runs its own instead of: {'; '.join(unhonoured)}",
                file=sys.stderr,
            )
    if model_config is not None:
        fields |= {key: list(model_config[key]) for key in ("x_range", "y_range")}
    if distribution == "robosuite":
        fields |= ROBOSUITE_EPISODES
    if rect is not None:
        hx, hy = rect
        fields |= {"x_range": [-hx, hx], "y_range": [-hy, hy]}
    if horizon is not None:
        check_int("--horizon", horizon, 1)
        fields["horizon"] = horizon
    default = LiftConfig()
    config = default.replace(**fields)  # validates
    kept = {"x_range", "y_range", "horizon"}
    return {
        key: value
        for key, value in fields.items()
        if key in kept or getattr(config, key) != getattr(default, key)
    } | {"horizon": config.horizon}


def check_task_checkpoint(checkpoint: str | Path, task: str) -> None:
    """Refuses a checkpoint, StableNODE's or robomimic's, trained on another task's demos
    (the ``env_args`` it carries)."""
    from stablenode_policy.checkpoint import load_checkpoint
    from stablenode_policy.envs.tasks import TASKS
    from stablenode_policy.eval.peers.robomimic_agent import read_robomimic_checkpoint

    robomimic = read_robomimic_checkpoint(checkpoint)
    if robomimic is not None:
        env_name = (robomimic["env_metadata"] or {}).get("env_name")
    else:
        env_name = load_checkpoint(checkpoint, kind="lift").get("env_args", {}).get("env_name")
    if env_name != TASKS[task].env_name:
        raise ValueError(
            f"{checkpoint} was trained on {env_name or 'unnamed'} demos, not --task {task}'s "
            f"{TASKS[task].env_name}"
        )
