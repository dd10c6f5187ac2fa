"""robomimic's ``env_args``, both ways: written for a :class:`LiftConfig`, read back into one.

robomimic stores, in every dataset's ``data.attrs["env_args"]``, what rebuilds the scene its
demos were recorded in: ``env_name``, ``type`` (1 = robosuite) and ``env_kwargs``, the keyword
arguments of ``robosuite.make``. :func:`env_args` writes them for our scenes;
:func:`lift_config_from_env_args` turns a file's (ours, or robomimic's released ones) into
:class:`LiftConfig` fields and names the keys this env cannot honour, so that ``stablenode
evaluate`` runs the scene a model was trained in and says where it cannot.

What is read:

- ``control_freq``, ``horizon`` and ``hard_reset`` (when absent, robosuite's default ``True``:
  robomimic's released files do not name it, and its rollouts hard-reset; in our own files,
  :class:`LiftConfig`'s);
- the ``agentview`` camera's square frame size, from ``camera_heights`` / ``camera_widths``
  (an int, or a list in ``camera_names`` order);
- the controller, which must be robosuite's default for the Panda (``OSC_POSE`` delta actions,
  its output ranges and gains), written robosuite 1.5's way (``BASIC`` with ``body_parts``) or
  1.4's (the arm's config itself);
- our own ``stablenode`` key, when present: the full :class:`LiftConfig` the file was collected
  with (the cube rectangle and yaw, which robosuite takes only as a sampler object, and the scene
  seed).

Keys that change only what robosuite computes but no trial sees here (on-screen and offscreen
renderer flags, camera observations, reward shaping, the GPU id) are ignored; any other key,
or a value above that this env cannot reproduce, is reported, unless it is robosuite's own
default for ``Lift`` (which the env uses).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import numpy as np

from .lift import LiftConfig

__all__ = ["IGNORED_KEYS", "env_args", "lift_config_from_env_args"]

#: ``env_kwargs`` that decide nothing a trial here sees: the env renders its own frames on demand,
#: reads the cube from the simulator, and ends episodes itself.
IGNORED_KEYS = frozenset(
    {
        "has_renderer",
        "has_offscreen_renderer",
        "use_camera_obs",
        "use_object_obs",
        "camera_depths",
        "camera_segmentations",
        "ignore_done",
        "reward_shaping",
        "reward_scale",
        "render_gpu_device_id",
        "render_camera",
        "render_collision_mesh",
        "render_visual_mesh",
        "renderer",
        "renderer_config",
    }
)

#: The camera the models plan from (their encoder reads ``agentview_image``).
CAMERA = "agentview"

# The parts of robosuite's default Panda arm controller that shape a trial's motion.
_CONTROLLER_KEYS = ("type", "input_max", "input_min", "output_max", "output_min", "kp")


def env_args(config: LiftConfig, **extra: Any) -> dict[str, Any]:
    """robomimic's ``env_args`` for scenes built from ``config``.

    ``env_kwargs`` rebuild the scene with ``robosuite.make("Lift", **env_kwargs)``, as
    robomimic does for rollouts, with camera observations on; robosuite takes the cube
    rectangle only as a sampler object, so it travels in ``env_args["stablenode"]`` with the
    full :class:`LiftConfig` and ``extra``.
    """
    import robosuite

    kwargs = config.env_kwargs()
    kwargs["use_camera_obs"] = True
    return {
        "env_name": "Lift",
        "type": 1,  # robomimic's EnvType.ROBOSUITE_TYPE
        "env_version": robosuite.__version__,
        "env_kwargs": kwargs,
        "stablenode": {"lift_config": dataclasses.asdict(config), **extra},
    }


def lift_config_from_env_args(env_args: Mapping[str, Any]) -> tuple[dict[str, Any], list[str]]:
    """The :class:`LiftConfig` fields that ``env_args`` describe, and what it cannot honour.

    Args:
        env_args: A dataset's (or a checkpoint's copy of its) ``env_args``.

    Returns:
        ``(fields, unhonoured)``: keyword arguments of :class:`LiftConfig` (only those the
        file sets), and one short phrase per ``env_kwargs`` key whose value this env cannot
        reproduce, e.g. ``"robots=['Sawyer'] (only the Panda)"``.

    Raises:
        ValueError: ``env_args`` is not a robosuite ``Lift`` scene.
    """
    name = env_args.get("env_name")
    if name != "Lift":
        raise ValueError(f"env_args describe the environment {name!r}; only 'Lift' can run here")
    kwargs = dict(env_args.get("env_kwargs") or {})
    defaults = _lift_defaults()  # the env builds with these, so a file that names them is met
    fields: dict[str, Any] = {}
    unhonoured: list[str] = []
    robots = kwargs.pop("robots", ["Panda"])
    if (robots if isinstance(robots, list) else [robots]) != ["Panda"]:
        unhonoured.append(f"robots={robots!r} (only the Panda)")
    controller = kwargs.pop("controller_configs", None)
    if controller is not None and not _default_controller(controller):
        unhonoured.append("controller_configs (only robosuite's default OSC_POSE delta controller)")
    for key in ("control_freq", "horizon"):
        if key in kwargs:
            fields[key] = kwargs.pop(key)
    ours = (env_args.get("stablenode") or {}).get("lift_config")
    # Absent, robosuite hard-resets; our own files are described by LiftConfig, which does not.
    hard_reset = True if ours is None else ours.get("hard_reset", LiftConfig.hard_reset)
    fields["hard_reset"] = bool(kwargs.pop("hard_reset", hard_reset))
    cameras = kwargs.pop("camera_names", CAMERA)
    cameras = cameras if isinstance(cameras, list) else [cameras]
    heights, widths = kwargs.pop("camera_heights", None), kwargs.pop("camera_widths", None)
    if CAMERA not in cameras:
        unhonoured.append(f"camera_names={cameras!r} (the models plan from {CAMERA!r})")
    elif heights is not None or widths is not None:
        index = cameras.index(CAMERA)
        height, width = (
            defaults[key] if v is None else v[index] if isinstance(v, list) else v
            for key, v in (("camera_heights", heights), ("camera_widths", widths))
        )
        if height != width:
            unhonoured.append(f"camera_heights/widths={height}x{width} (square frames only)")
        else:
            fields["image_size"] = height
    unhonoured += [
        f"{key}={value!r}"
        for key, value in sorted(kwargs.items())
        if key not in IGNORED_KEYS and not (key in defaults and _same(value, defaults[key]))
    ]
    for key in ("x_range", "y_range", "yaw_range", "scene_seed"):
        if key in (ours or {}):
            fields[key] = ours[key]
    LiftConfig(**fields)  # a value out of range is an error here, naming the field
    return fields, unhonoured


def _lift_defaults() -> dict[str, Any]:
    """robosuite ``Lift``'s own keyword defaults."""
    import inspect

    from robosuite.environments.manipulation.lift import Lift

    parameters = inspect.signature(Lift.__init__).parameters.values()
    return {p.name: p.default for p in parameters if p.default is not inspect.Parameter.empty}


def _default_controller(config: Mapping[str, Any]) -> bool:
    """Whether ``config`` (robosuite 1.5's composite form, or 1.4's arm config) is robosuite's
    default Panda controller in the parts that shape a trial's motion."""
    from robosuite import load_composite_controller_config

    default = load_composite_controller_config(robot="Panda")["body_parts"]["right"]
    if "body_parts" in config:
        if config.get("type", "BASIC") != "BASIC":
            return False
        config = config["body_parts"].get("right", {})
    delta = config.get("input_type", "delta") == "delta" and config.get("control_delta", True)
    return bool(delta) and all(
        _same(config.get(key, default[key]), default[key]) for key in _CONTROLLER_KEYS
    )


def _same(a: Any, b: Any) -> bool:
    """Equal values, a scalar standing for a list of it (robosuite accepts both for gains)."""
    try:
        x, y = np.atleast_1d(np.asarray(a, float)), np.atleast_1d(np.asarray(b, float))
    except (TypeError, ValueError):
        return a == b
    return (x.size == 1 or y.size == 1 or x.shape == y.shape) and bool(np.all(x == y))
