r"""Synthetic demonstrations rendered by the simulator: the object moved in a real demo's first
scene and the demo's path bent to reach it. Can's and Square's (``stablenode train --task T
--augment N``), and Lift's with ``--augment-map render``.

A synthetic demo starts from a real one, demo :math:`j` with its object at :math:`c_j`, and a
new object position :math:`c'` drawn uniformly from robosuite's placement region for the
object (its sampler's ranges). Its first frame is the demo's first MuJoCo state with the
object's free joint moved to :math:`c'` (height and orientation kept), rendered from the
camera the model plans from. Its path moves the hand by the offset in the plane,

.. math:: p'(t) = p(t) + w(t)\,(c' - c_j)_{xy},

with :math:`w` rising from 0 at the start (the arm starts where it starts) to 1 where the
demo's hand stops moving sideways above the object (:math:`k_h`), 1 through the descent, the
grasp and the lift, and falling back to 0 by where the carry arrives over the goal
(:math:`k_e`), so the rest of the demo (the placement, the same for every object position) is
unchanged. Both ramps are minimum-jerk. The descent and the lift stay vertical, as the
demonstrator makes them. The gripper channel is the demo's own.

Square's nut is also turned about the vertical through its centre by :math:`\Delta`, drawn
uniformly within :data:`TURN`. The grasp point :math:`g_j` turns with it, so the offset is
that of the grasp, :math:`c' + R(\Delta)(g_j - c_j) - g_j`, and the heading is bent by the
same weight, :math:`\psi'(t) = \psi(t) + w(t)\,\Delta`: the hand grasps the handle turned by
:math:`\Delta` and is back on the demo's heading (the nut on the peg as in the demo) where the
carry arrives. A turn is kept only where the demonstrator would have chosen the same grasp and
the same placing turn for the turned nut (:func:`~.task_experts.grasp_turn`,
:func:`~.task_experts.placing_turn`), so that no synthetic demo contradicts a real one; else
it is drawn again, and after ten draws the nut is only moved.

With ``arm`` (``--augment-arm``; Lift and Can) the arm's start pose is drawn again too, as
robosuite's reset draws it (its joints' noise about their reset pose), so the synthetic
frames show the arm where new scenes show it and not only where the demos started: a model
trained on a few demos otherwise sees as many arm poses as demos. The hand then starts at
:math:`h'` instead of the demo's :math:`h_j = p(0)`, and the path starts there:

.. math:: p'(t) = p(t) + w(t)\,(c' - c_j)_{xy} + (1 - w(t))\,(h' - h_j).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from stablenode_policy.checks import check_int
from stablenode_policy.lift.rotations import quat_multiply, wrap, yaw_of, yaw_quat
from stablenode_policy.lift.targets import approach_end, bend_weights

__all__ = ["TURN", "arm_noise", "first_states", "task_augment"]

#: The largest turn of Square's nut in a synthetic demo, radians (30 degrees).
TURN = math.pi / 6


def _draw_turn(sim_env: Any, rng: np.random.Generator) -> float:
    """A turn of Square's nut in the scene ``sim_env`` holds (a demo's first state) that
    leaves the demonstrator's choices as they were (the module docstring); 0.0 if ten draws
    found none."""
    from stablenode_policy.datasets.task_experts import grasp_turn, placing_turn

    sim = sim_env.sim
    nut = np.array(sim.data.body_xpos[sim.model.body_name2id("SquareNut_main")])
    handle = np.array(sim.data.site_xpos[sim.model.site_name2id("SquareNut_handle_site")])
    heading = math.atan2(*(handle - nut)[1::-1])
    start = yaw_of(sim_env._get_observations(force_update=True)["robot0_eef_quat"])
    grasp = grasp_turn(heading - start)
    place = placing_turn(heading, grasp)
    for _ in range(10):
        turn = float(rng.uniform(-TURN, TURN))
        same_grasp = abs(grasp_turn(heading + turn - start) - (grasp + turn)) < 1e-9
        turned = placing_turn(heading + turn, grasp + turn)
        if same_grasp and abs(wrap(turned - (place - turn), 2 * math.pi)) < 1e-9:
            return turn
    return 0.0


def first_states(dataset: Any, names: Sequence[str]) -> list[np.ndarray]:
    """Each named demo's first flattened MuJoCo state (robomimic's ``data/<name>/states``)."""
    import h5py

    with h5py.File(dataset, "r") as f:
        return [f[f"data/{name}/states"][0] for name in names]


def arm_noise(sim_env: Any, rng: np.random.Generator) -> np.ndarray:
    """A draw of the arm's joint positions at reset, as robosuite's ``Robot.reset`` makes it:
    the reset pose plus its ``initialization_noise`` (gaussian or uniform, of its magnitude)."""
    robot = sim_env.robots[0]
    noise, qpos = robot.initialization_noise, np.array(robot.init_qpos, dtype=np.float64)
    if noise["type"] == "gaussian":
        return qpos + rng.standard_normal(len(qpos)) * noise["magnitude"]
    if noise["type"] == "uniform":
        return qpos + rng.uniform(-1.0, 1.0, len(qpos)) * noise["magnitude"]
    raise ValueError(f"robosuite's arm noise {noise['type']!r} is neither gaussian nor uniform")


def task_augment(
    task: str,
    first_states: Sequence[np.ndarray],
    eef_pos: Sequence[np.ndarray],
    gripper: Sequence[np.ndarray],
    n: int,
    seed: int,
    yaw: Sequence[np.ndarray] | None = None,
    *,
    arm: bool = False,
    lift_config: Any = None,
    region: tuple[Sequence[float], Sequence[float]] | None = None,
) -> dict[str, Any]:
    """``n`` synthetic demos of ``task`` made from real ones (the module docstring).

    Args:
        task: ``"lift"``, ``"can"`` or ``"square"``.
        first_states: Each real demo's first flattened MuJoCo state (the object's position is
            read from it).
        eef_pos: Each real demo's path, ``(T_i, 3)``.
        gripper: Each real demo's gripper actions, ``(T_i,)``.
        n: Synthetic demos to make.
        seed: Seeds the choice of demos and of object positions.
        yaw: Each real demo's heading (Square's: the nut is turned too), or ``None``.
        arm: Draw the arm's start pose again (Lift and Can).
        lift_config: Lift's scene (a :class:`~stablenode_policy.envs.lift.LiftConfig`, that
            of the demos' ``env_args``); default ``LiftConfig()``.
        region: Lift's: the low and high corners (world x, y) the cubes are drawn in;
            default: the scene's own rectangle.

    Returns:
        ``{"frames": uint8 (n, 84, 84, 3), "eef_pos": [...], "gripper": [...], "yaw": [...] or
        None, "source": (n,) real demo indices, "objects": (n, 2) new object positions,
        "turns": (n,) the nut's turns, radians (zeros without ``yaw``), "hands": (n, 3) where
        each hand starts}``.

    Raises:
        ValueError: a state that does not fit the task's simulator (another scene's demos).
    """
    from stablenode_policy.envs.lift import LiftConfig, make_lift_env
    from stablenode_policy.envs.scene import close_sim_env, render_frame
    from stablenode_policy.envs.tasks import TASKS, TaskConfig, make_task_env, placement_region

    n = check_int("--augment", n, 1)
    if task not in ("lift", *TASKS):
        raise ValueError(f"task must be 'lift' or one of {sorted(TASKS)}, got {task!r}")
    if arm and yaw is not None:
        raise ValueError("arm: a redrawn arm turns the hand's start heading, which yaw holds")
    if task == "lift":
        config = lift_config or LiftConfig()
        sim_env = make_lift_env(config)
    else:
        config = TaskConfig(task)
        sim_env = make_task_env(config)
    try:
        sim_env.reset()
        sim = sim_env.sim
        size = sim.get_state().flatten().size
        bad = [i for i, s in enumerate(first_states) if np.asarray(s).size != size]
        if bad:
            raise ValueError(
                f"demo {bad[0]}'s state has {np.asarray(first_states[bad[0]]).size} values; "
                f"{task}'s simulator has {size}: demos of another scene"
            )
        if task == "lift":
            if region is None:
                region = tuple(zip(config.x_range, config.y_range, strict=True))
            low, high = np.asarray(region[0], np.float64), np.asarray(region[1], np.float64)
            joint = sim_env.cube.joints[0]
        else:
            low, high = placement_region(sim_env)
            joint = f"{TASKS[task].object}_joint0"
        arm_rng = np.random.default_rng([seed, 13])  # its own stream: the rest draws as before
        arm_joints = sim_env.robots[0]._ref_joint_pos_indexes
        rng = np.random.default_rng([seed, 11])
        source = rng.integers(len(first_states), size=n)
        where = rng.uniform(low, high, size=(n, 2))
        frames = np.empty((n, config.image_size, config.image_size, 3), np.uint8)
        paths, grips, headings = [], [], []
        demos = list(zip(eef_pos, gripper, strict=True))
        weights = [bend_weights(p, g) for p, g in demos]
        grasps = [approach_end(g, np.asarray(p)[:, 2]) for p, g in demos]
        turns, hands = np.zeros(n), np.empty((n, 3))
        for i, (j, xy) in enumerate(zip(source, where, strict=True)):
            sim.set_state_from_flattened(np.asarray(first_states[j], dtype=np.float64))
            if arm:
                sim.data.qpos[arm_joints] = arm_noise(sim_env, arm_rng)
            sim.forward()
            qpos = np.array(sim.data.get_joint_qpos(joint))  # free joint: position, wxyz
            grasp = np.asarray(eef_pos[j], np.float64)[grasps[j], :2]
            lever = grasp - qpos[:2]  # the grasp point from the object's centre
            if yaw is not None:  # Square's nut turns about its centre, the grasp with it
                turns[i] = _draw_turn(sim_env, rng)
                c, s = math.cos(turns[i]), math.sin(turns[i])
                lever = np.array([[c, -s], [s, c]]) @ lever
                quat = quat_multiply(yaw_quat(turns[i]), qpos[[4, 5, 6, 3]])
                qpos[3:] = quat[[3, 0, 1, 2]]
            shift = np.zeros(3)
            shift[:2] = xy + lever - grasp  # where the grasp point is now, less where it was
            qpos[:2] = xy
            sim.data.set_joint_qpos(joint, qpos)
            sim.forward()
            frames[i] = render_frame(sim_env, config.camera, config.image_size)
            path = np.asarray(eef_pos[j], np.float64)
            # the hand starts where the (redrawn) arm holds it
            obs = sim_env._get_observations(force_update=True) if arm else None
            hands[i] = obs["robot0_eef_pos"] if arm else path[0]
            w = weights[j][:, None]
            paths.append(path + w * shift + (1.0 - w) * (hands[i] - path[0]))
            grips.append(np.asarray(gripper[j]))
            if yaw is not None:
                headings.append(np.asarray(yaw[j], np.float64) + weights[j] * turns[i])
    finally:
        close_sim_env(sim_env)
    return {
        "frames": frames,
        "eef_pos": paths,
        "gripper": grips,
        "yaw": headings if yaw is not None else None,
        "source": source,
        "objects": where,
        "turns": turns,
        "hands": hands,
    }
