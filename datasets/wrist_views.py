r"""Square's wrist-camera views above the nut (``stablenode wrist``): the hand hovering a few
centimetres above the table, the nut put under it where the hand's grasp would miss the handle
by as much as a plan from the first frame does, rendered by ``robot0_eye_in_hand``.

A view starts from a scene's hand pose: a seeded reset, then the demonstrator's tracking law
moves the hand (open, straight down) to a heading and a place over where a handle site can lie
(the nut's placement region grown by the site's distance from the nut's centre), ``HEIGHTS``
above the handle site, and it settles there. The nut is then moved (its free joint
set, the simulation not stepped) so that robosuite's handle site, where Square's demonstrator
grasps, lies at :math:`(\Delta x, \Delta y)` from the hand in the hand's frame, drawn uniformly
in a disc of radius ``reach`` (``REACH`` by default), and the handle's heading is the hand's
plus :math:`\delta`, drawn uniformly within ``turn`` (``TURN`` by default; either way along the
handle: the levelled hand is symmetric under half a turn). The view's label is
:math:`(\Delta x, \Delta y, \cos\theta, \sin\theta)`: where the handle site lies from the
hand, and the handle's direction from the nut's centre out to the site, :math:`\theta` from the
hand's heading, on the whole circle. The hand turns by :math:`\delta`, :math:`\theta` moved by
half turns into :math:`[-\pi/2, \pi/2)`, to grasp along the handle; the direction also says on
which side of the site the nut's ring lies, and it has no jump where :math:`\delta` has one.
Many nut placements share one hand pose, so a view costs one render.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from stablenode_policy.checks import check_int, check_number
from stablenode_policy.lift.rotations import yaw_of, yaw_quat
from stablenode_policy.lift.wrist import WRIST_CAMERA, hand_frame

__all__ = ["HEIGHTS", "REACH", "TURN", "wrist_views"]

#: Heights of the hand above the handle site, metres (Square's demonstrator hovers 6-10 cm up).
HEIGHTS = (0.03, 0.10)
#: Largest distance of the handle site from the hand in the table plane, metres (the first
#: frame's plans close a median 12.6 mm from it, 95th percentile 36 mm).
REACH = 0.045
#: Largest turn of the handle from the hand's heading by default, radians: a quarter turn,
#: every heading (a plan from the first frame can be half a turn off beside the demonstrator's
#: jumps in grasp heading).
TURN = math.pi / 2
#: The hand's headings from the reset heading, radians (Square's grasps: ``grasp_turn``).
YAWS = (-0.57, 2.57)


def _settle_hand(sim_env: Any, target: np.ndarray, turn: float, steps: int) -> dict:
    """Moves the open hand to ``target`` turned ``turn`` from its reset heading, straight down,
    with the demonstrators' law; the last observation."""
    from stablenode_policy.datasets.task_experts import Phase, PhaseExpert

    def goal(_obs, _scene):
        return np.asarray(target, dtype=np.float64), turn

    expert = PhaseExpert()
    expert.reset([Phase("move", steps, goal, -1.0), Phase("hold", 15, goal, -1.0)], {})
    raw = sim_env._get_observations(force_update=True)
    for _ in range(steps + 15):
        state = {"robot0_eef_pos": raw["robot0_eef_pos"], "robot0_eef_quat": raw["robot0_eef_quat"]}
        raw, *_ = sim_env.step(expert(state))
    return raw


def wrist_views(
    scenes: int,
    per_scene: int,
    seed: int,
    image_size: int = 84,
    progress: Any = None,
    turn: float = TURN,
    reach: float = REACH,
) -> dict[str, np.ndarray]:
    """``scenes * per_scene`` wrist-camera views of Square's nut (the module docstring).

    Args:
        scenes: Hand poses (one seeded reset and move each).
        per_scene: Nut placements rendered under each.
        seed: Seeds the scenes, the hand poses and the placements.
        image_size: Side of the frames, pixels.
        progress: Called with the number of views made so far after each scene, or ``None``.
        turn: The largest turn of the handle from the hand's heading, radians (up to a
            quarter turn: every heading of the handle).
        reach: The largest distance of the handle site from the hand in the table plane,
            metres.

    Returns:
        ``{"frames": uint8 (N, S, S, 3), "labels": (N, 4) (dx, dy, cos theta, sin theta) in
        the hand's frame (metres; the handle's direction), "hand": (N, 4) the hand's world position
        and heading about the vertical, "height": (N,) the hand above the handle site,
        "ring": (N, 2) the unit vector from the handle site to the nut's centre in the hand's
        frame, "site" and "centre": (N, 3) the handle site and the nut's centre as the
        simulator puts them}``.
    """
    from stablenode_policy.envs.scene import close_sim_env, render_frame, seed_episode_rng
    from stablenode_policy.envs.tasks import TaskConfig, make_task_env, placement_region

    check_int("scenes", scenes, 1)
    check_int("per_scene", per_scene, 1)
    check_number("turn", turn, 0, math.pi / 2)
    check_number("reach", reach, 0, strict=True)
    sim_env = make_task_env(TaskConfig("square"))
    n = scenes * per_scene
    out = {
        "frames": np.empty((n, image_size, image_size, 3), np.uint8),
        "labels": np.empty((n, 4)),
        "hand": np.empty((n, 4)),
        "height": np.empty(n),
        "ring": np.empty((n, 2)),
        "site": np.empty((n, 3)),
        "centre": np.empty((n, 3)),
    }
    try:
        sim = sim_env.sim
        joint = "SquareNut_joint0"
        site = sim.model.site_name2id("SquareNut_handle_site")
        body = sim.model.body_name2id("SquareNut_main")
        i = 0
        for scene in range(scenes):
            rng = np.random.default_rng([seed, scene, 13])
            seed_episode_rng(sim_env, rng)
            sim_env.reset()
            for _ in range(5):  # robosuite drops the nut from 6 cm: let it land
                sim_env.step(np.zeros(7))
            qpos = np.array(sim.data.get_joint_qpos(joint))
            centre = np.array(sim.data.body_xpos[body])
            handle = np.array(sim.data.site_xpos[site])
            radius = float(np.linalg.norm((handle - centre)[:2]))
            nut_yaw = yaw_of(qpos[[4, 5, 6, 3]])
            site_offset = math.atan2(*(handle - centre)[1::-1]) - nut_yaw  # heading - body yaw
            arm = handle[2] - qpos[2]  # the site's height above the body's origin
            low, high = placement_region(sim_env)
            # over where the handle site can lie: the region grown by the site's radius
            low, high = np.asarray(low) - radius, np.asarray(high) + radius
            hand = np.array([*rng.uniform(low, high), handle[2] + rng.uniform(*HEIGHTS)])
            raw = _settle_hand(sim_env, hand, float(rng.uniform(*YAWS)), int(rng.integers(60, 80)))
            state = sim.get_state().flatten()
            eef = np.asarray(raw["robot0_eef_pos"], np.float64)
            psi = yaw_of(raw["robot0_eef_quat"])
            for _ in range(per_scene):
                r = reach * math.sqrt(rng.uniform())
                phi = rng.uniform(-math.pi, math.pi)
                local = np.array([r * math.cos(phi), r * math.sin(phi)])
                delta = float(rng.uniform(-turn, turn))
                heading = psi + delta + math.pi * int(rng.integers(2))
                grasp = eef[:2] + hand_frame(local, -psi)
                nut = qpos.copy()
                nut[:2] = grasp - radius * np.array([math.cos(heading), math.sin(heading)])
                quat = yaw_quat(heading - site_offset)
                nut[3:] = quat[[3, 0, 1, 2]]
                sim.set_state_from_flattened(state)
                sim.data.set_joint_qpos(joint, nut)
                sim.forward()
                out["frames"][i] = render_frame(sim_env, WRIST_CAMERA, image_size)
                ring = hand_frame(nut[:2] - grasp, psi) / radius
                theta = heading - psi  # the handle's direction, centre to site
                out["labels"][i] = [*local, math.cos(theta), math.sin(theta)]
                out["hand"][i] = [*eef, psi]
                out["height"][i] = eef[2] - (nut[2] + arm)
                out["ring"][i] = ring
                out["site"][i] = sim.data.site_xpos[site]  # as the simulator places them
                out["centre"][i] = sim.data.body_xpos[body]
                i += 1
            if progress is not None:
                progress(i)
    finally:
        close_sim_env(sim_env)
    return out
