"""The Lift env, the waypoint tracker and the scripted expert, on the real simulator (headless).

One env is built per module (construction costs ~4 s); episodes use robosuite's soft reset.
Importing stablenode_policy (any submodule) selects headless OSMesa rendering first.
"""

from __future__ import annotations

import os
import subprocess
import sys
import warnings

import numpy as np
import pytest

from stablenode_policy.datasets.scripted import DemoStyle, ScriptedLiftExpert, plan_lift
from stablenode_policy.envs import LiftConfig, LiftEnv
from stablenode_policy.envs.lift import render_frame
from stablenode_policy.lift.rotations import quat_multiply, rotation_error
from stablenode_policy.lift.tracker import TrackerConfig, WaypointTracker, tracking_action

# ---------------------------------------------------------------------------------------------
# Helpers


def red_mask(frame: np.ndarray) -> np.ndarray:
    """Pixels of the red cube: strongly red, little green or blue."""
    f = frame.astype(np.int32)
    return (f[..., 0] > 90) & (f[..., 0] > 2 * f[..., 1]) & (f[..., 0] > 2 * f[..., 2])


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    x, y, z, w = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def rotvec_to_matrix(r: np.ndarray) -> np.ndarray:
    angle = np.linalg.norm(r)
    if angle < 1e-12:
        return np.eye(3)
    k = r / angle
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def run_episode(env, policy, obs, steps):
    """Steps ``policy`` for up to ``steps`` steps; returns the last obs, the flags and the
    actions taken."""
    actions, terminated, truncated, info = [], False, False, {}
    for _ in range(steps):
        action = policy(obs)
        actions.append(action)
        obs, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            break
    return obs, terminated, truncated, info, np.array(actions)


@pytest.fixture(scope="module")
def env():
    import gymnasium

    # Made through the registry so that it has a spec: check_env then also builds, renders
    # and closes sibling envs, and this one must keep rendering correctly afterwards.
    e = gymnasium.make("StableNODE/Lift-v0").unwrapped
    assert isinstance(e, LiftEnv)
    yield e
    e.close()


# ---------------------------------------------------------------------------------------------
# Tracker math (no simulator)


def test_rotation_error_closed_form_about_z():
    half = 0.15
    target = np.array([0.0, 0.0, np.sin(half), np.cos(half)])
    identity = np.array([0.0, 0.0, 0.0, 1.0])
    np.testing.assert_allclose(rotation_error(target, identity), [0.0, 0.0, 0.3], atol=1e-12)
    # -q is the same rotation as q: the error takes the short way either way.
    np.testing.assert_allclose(rotation_error(-target, identity), [0.0, 0.0, 0.3], atol=1e-12)
    np.testing.assert_allclose(rotation_error(target, target), 0.0, atol=1e-12)


def test_rotation_error_composes_to_target():
    rng = np.random.default_rng(0)
    for _ in range(20):
        q, target = rng.normal(size=4), rng.normal(size=4)
        r = rotation_error(target, q)
        assert np.linalg.norm(r) <= np.pi + 1e-9
        np.testing.assert_allclose(
            rotvec_to_matrix(r) @ quat_to_matrix(q), quat_to_matrix(target), atol=1e-9
        )


def testquat_multiply_matches_matrix_product():
    rng = np.random.default_rng(1)
    a, b = rng.normal(size=4), rng.normal(size=4)
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    np.testing.assert_allclose(
        quat_to_matrix(quat_multiply(a, b)), quat_to_matrix(a) @ quat_to_matrix(b), atol=1e-12
    )


def test_tracking_action_is_proportional_then_saturates_along_the_error():
    quat = np.array([1.0, 0.0, 0.0, 0.0])
    config = TrackerConfig(gain=2.0)
    small = tracking_action(np.zeros(3), quat, [0.01, -0.005, 0.0], quat, -1.0, config)
    # 2 * 0.01 m / 0.05 m per unit = 0.4
    np.testing.assert_allclose(small, [0.4, -0.2, 0.0, 0, 0, 0, -1.0], atol=1e-6)
    big = tracking_action(np.zeros(3), quat, [0.3, 0.15, 0.0], quat, 0.5, config)
    np.testing.assert_allclose(big[:3], [1.0, 0.5, 0.0], atol=1e-6)  # direction kept
    assert big.dtype == np.float32 and big[6] == 0.5


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"gain": 0.0}, "gain"),
        ({"max_action": 1.5}, "max_action"),
        ({"close_steps": -1}, "close_steps"),
        ({"grasp_distance": float("nan")}, "grasp_distance"),
        ({"stall_steps": -1}, "stall_steps"),
        ({"stall_distance": 0.0}, "stall_distance"),
    ],
)
def test_tracker_config_rejects_bad_values(kwargs, match):
    with pytest.raises(ValueError, match=match):
        TrackerConfig(**kwargs)


def test_tracker_rejects_bad_plans_and_observations():
    with pytest.raises(ValueError, match="mode"):
        WaypointTracker("teleop")
    tracker = WaypointTracker("learned")
    with pytest.raises(ValueError, match="gripper is required"):
        tracker.reset(np.zeros((5, 3)))
    with pytest.raises(ValueError, match=r"shape \(T, 3\)"):
        tracker.reset(np.zeros((5, 2)), np.zeros(5))
    with pytest.raises(ValueError, match="finite"):
        tracker.reset(np.full((5, 3), np.nan), np.zeros(5))
    with pytest.raises(ValueError, match="gripper must have shape"):
        tracker.reset(np.zeros((5, 3)), np.zeros(4))
    with pytest.raises(ValueError, match=r"\[-1, 1\]"):
        tracker.reset(np.zeros((5, 3)), np.full(5, 2.0))
    privileged = WaypointTracker("privileged")
    with pytest.raises(RuntimeError, match="reset"):
        privileged({})
    privileged.reset(np.zeros((5, 3)))
    obs = {"robot0_eef_pos": np.zeros(3), "robot0_eef_quat": np.array([0, 0, 0, 1.0])}
    with pytest.raises(ValueError, match="cube_pos"):
        privileged(obs)


def test_plan_lift_shape_and_phases():
    style = DemoStyle(approach_steps=20, hover_pause=3, descend_steps=8, close_steps=6)
    start, cube = np.array([-0.1, 0.0, 1.0]), np.array([0.01, -0.01, 0.82])
    waypoints, gripper = plan_lift(start, cube, style)
    n_open = 1 + 20 + 3 + 8
    assert waypoints.shape == (n_open + 6 + style.lift_steps, 3)
    np.testing.assert_array_equal(waypoints[0], start)
    np.testing.assert_allclose(waypoints[n_open - 1], cube, atol=1e-12)  # at the grasp point
    np.testing.assert_allclose(waypoints[-1], cube + [0, 0, style.lift_height], atol=1e-12)
    assert np.all(gripper[:n_open] == -1) and np.all(gripper[n_open:] == 1)


def test_demo_style_and_expert_reject_bad_values():
    with pytest.raises(ValueError, match="approach_steps"):
        DemoStyle(approach_steps=0)
    with pytest.raises(ValueError, match="hover_height"):
        DemoStyle(hover_height=float("nan"))
    with pytest.raises(ValueError, match="cube_pos"):
        ScriptedLiftExpert().reset(np.zeros(2))
    with pytest.raises(RuntimeError, match="reset"):
        ScriptedLiftExpert()({})


def test_demo_styles_vary():
    rng = np.random.default_rng(0)
    styles = [DemoStyle.sample(rng) for _ in range(50)]
    start, cube = np.array([-0.1, 0.0, 1.0]), np.array([0.0, 0.0, 0.82])
    lengths = {len(plan_lift(start, cube, s)[0]) for s in styles}
    assert len(lengths) > 20  # different speed profiles and pauses
    hovers = np.array([s.hover_height for s in styles])
    assert hovers.min() < 0.05 and hovers.max() > 0.10
    assert min(s.curvature for s in styles) < -0.02 < 0.02 < max(s.curvature for s in styles)


# ---------------------------------------------------------------------------------------------
# The env


def test_lift_config_rejects_bad_values():
    with pytest.raises(ValueError, match="x_range"):
        LiftConfig(x_range=(0.05, -0.05))
    with pytest.raises(ValueError, match="y_range"):
        LiftConfig(y_range=(-1.0, 1.0))
    with pytest.raises(ValueError, match="horizon"):
        LiftConfig(horizon=0)
    with pytest.raises(ValueError, match="later_frames"):
        LiftConfig(later_frames="black")
    with pytest.raises(TypeError, match="x_rnage"):
        LiftConfig().replace(x_rnage=(0, 0))


def test_import_registers_without_simulator():
    code = (
        "import sys, gymnasium, stablenode_policy;"
        "assert 'StableNODE/Lift-v0' in gymnasium.registry;"
        "assert not {'robosuite', 'mujoco', 'h5py'} & set(sys.modules), sorted(sys.modules)"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


@pytest.mark.sim
def test_passes_gymnasium_env_checker(env):
    from gymnasium.utils.env_checker import check_env

    with warnings.catch_warnings():
        # Unbounded position boxes are deliberate: world coordinates have no natural bound.
        warnings.filterwarnings("ignore", message=".*infinity.*")
        check_env(env)


@pytest.mark.sim
def test_seeded_reset_reproduces_cube_frame_and_rollout(env):
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, size=(15, 7)).astype(np.float32)

    def rollout(seed):
        obs, _ = env.reset(seed=seed)
        first = {k: v.copy() for k, v in obs.items()}
        for a in actions:
            obs, *_ = env.step(a)
        return first, obs

    first_a, last_a = rollout(7)
    env.reset(seed=3)  # something else in between
    first_b, last_b = rollout(7)
    for key in first_a:
        np.testing.assert_array_equal(first_a[key], first_b[key], err_msg=key)
        np.testing.assert_array_equal(last_a[key], last_b[key], err_msg=key)
    other, _ = rollout(8)
    assert np.linalg.norm(other["cube_pos"][:2] - first_a["cube_pos"][:2]) > 1e-4


@pytest.mark.sim
def test_cube_spawns_in_the_rectangle_and_the_frame_shows_it_upright(env):
    xs, rows, cols, ys = [], [], [], []
    for seed in range(12):
        obs, _ = env.reset(seed=seed)
        x, y, _ = obs["cube_pos"]
        assert -0.03 <= x <= 0.03 and -0.02 <= y <= 0.02
        frame = obs["agentview_image"]
        assert frame.dtype == np.uint8 and frame.shape == (84, 84, 3)
        red = red_mask(frame)
        # A 4 cm cube seen from ~1.4 m covers a few dozen pixels: not zero, not a red smear.
        assert 8 <= red.sum() <= 150, red.sum()
        # Not noise and not black: a real frame is mostly smooth, and mostly bright table.
        smooth = np.abs(np.diff(frame.astype(np.int32), axis=1)).mean()
        assert smooth < 12 and frame.mean() > 80, (smooth, frame.mean())
        r, c = np.nonzero(red)
        xs.append(x), ys.append(y), rows.append(r.mean()), cols.append(c.mean())
    # Upright: the camera faces the robot from the far end of the table, so a cube nearer to
    # it (larger x) sits lower in the image, and the robot (dark) at the top, the table
    # (bright) at the bottom. An upside-down frame breaks all three.
    assert np.corrcoef(xs, rows)[0, 1] > 0.9
    assert abs(np.corrcoef(ys, cols)[0, 1]) > 0.9
    assert frame[:10].mean() < frame[-10:].mean()


@pytest.mark.sim
def test_frame_is_repeated_on_later_steps_and_stepping_rejects_bad_actions(env):
    obs, _ = env.reset(seed=1)
    first = obs["agentview_image"].copy()
    for _ in range(3):
        obs, reward, terminated, truncated, info = env.step(np.zeros(7, np.float32))
    np.testing.assert_array_equal(obs["agentview_image"], first)
    np.testing.assert_array_equal(env.first_frame, first)
    assert reward == 0.0 and not terminated and not truncated and info == {"is_success": False}
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(6))
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([np.nan] * 7))
    # the refused action never reached the simulator: the episode goes on from where it was
    before = env.sim_env.sim.get_state().flatten()
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([0, 0, np.inf, 0, 0, 0, 0]))
    np.testing.assert_array_equal(env.sim_env.sim.get_state().flatten(), before)
    obs, *_ = env.step(np.zeros(7, np.float32))
    assert np.isfinite(obs["robot0_eef_pos"]).all()


@pytest.mark.sim
def test_zeroed_later_frames_and_truncation_at_the_horizon():
    env = LiftEnv(horizon=4, later_frames="zeros", x_range=(0.05, 0.05), y_range=(0.0, 0.0))
    try:
        obs, _ = env.reset(seed=0)
        np.testing.assert_allclose(obs["cube_pos"][:2], [0.05, 0.0], atol=1e-9)
        assert red_mask(obs["agentview_image"]).sum() > 8
        flags = []
        for _ in range(4):
            obs, _, terminated, truncated, _ = env.step(np.zeros(7, np.float32))
            flags.append((terminated, truncated))
            assert not obs["agentview_image"].any()
        assert flags == [(False, False)] * 3 + [(False, True)]
    finally:
        env.close()


def test_registration_limits_episodes_to_the_default_horizon():
    import gymnasium

    spec = gymnasium.spec("StableNODE/Lift-v0")
    assert spec.max_episode_steps == LiftConfig().horizon == 200


@pytest.mark.sim
def test_live_frames_render_every_step_and_render_takes_its_own_size():
    import gymnasium

    env = gymnasium.make(
        "StableNODE/Lift-v0", later_frames="live", render_mode="rgb_array", render_size=128
    )
    try:
        assert type(env).__name__ == "TimeLimit" and env.spec.max_episode_steps == 200
        first, _ = env.reset(seed=0)
        up = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 0.0, -1.0], np.float32)
        frames = [first["agentview_image"]]
        for _ in range(6):  # the hand rises into view
            obs, *_ = env.step(up)
            frames.append(obs["agentview_image"])
        sim = env.unwrapped.sim_env
        np.testing.assert_array_equal(frames[-1], render_frame(sim, "agentview", 84))
        assert all(f.shape == (84, 84, 3) and f.dtype == np.uint8 for f in frames)
        assert np.abs(frames[-1].astype(int) - frames[0].astype(int)).sum() > 1000
        np.testing.assert_array_equal(env.unwrapped.first_frame, frames[0])
        assert env.render().shape == (128, 128, 3)
    finally:
        env.close()
    env = gymnasium.make("StableNODE/Lift-v0", horizon=300, max_episode_steps=300)
    assert env.spec.max_episode_steps == 300 and env.unwrapped.config.horizon == 300
    env.close()


@pytest.mark.sim
def test_tracker_reaches_a_fixed_waypoint_and_keeps_orientation(env):
    obs, _ = env.reset(seed=2)
    start, quat0 = obs["robot0_eef_pos"].copy(), obs["robot0_eef_quat"].copy()
    goal = start + np.array([0.08, 0.06, -0.05])  # ~11 cm away, far above the cube
    tracker = WaypointTracker("privileged")
    tracker.reset(goal[None])
    obs, terminated, _, _, actions = run_episode(env, tracker, obs, 40)
    assert np.linalg.norm(obs["robot0_eef_pos"] - goal) < 0.005
    assert np.linalg.norm(rotation_error(quat0, obs["robot0_eef_quat"])) < 0.03
    assert np.all(np.abs(actions) <= 1) and np.abs(actions[0, :3]).max() == pytest.approx(1.0)
    # Never within grasp_distance of the cube, so the gripper never closed.
    assert tracker.phase == "track" and np.all(actions[:, 6] == -1) and not terminated


@pytest.mark.sim
def test_tracker_follows_a_moving_plan(env):
    obs, _ = env.reset(seed=3)
    start = obs["robot0_eef_pos"].copy()
    s = np.linspace(0, 1, 40)[:, None]
    waypoints = start + s * np.array([0.1, -0.05, -0.08])  # 3.4 mm per step
    tracker = WaypointTracker("learned")
    tracker.reset(waypoints, np.full(40, -1.0))
    errors = []
    for t in range(1, 40):
        obs, *_ = env.step(tracker(obs))
        errors.append(np.linalg.norm(obs["robot0_eef_pos"] - waypoints[t]))
    assert max(errors[5:]) < 0.01 and errors[-1] < 0.006, np.round(errors, 4)


@pytest.mark.sim
def test_privileged_tracker_grasps_and_lifts_on_a_plan_to_the_cube(env):
    obs, _ = env.reset(seed=4)
    cube = obs["cube_pos"] - np.array([0.0, 0.0, 0.01])  # where it rests after the drop
    waypoints, _ = plan_lift(obs["robot0_eef_pos"], cube, DemoStyle(close_steps=0, lift_steps=1))
    tracker = WaypointTracker("privileged")
    tracker.reset(waypoints[:-1])  # the plan ends at the grasp point: no lift in it
    obs, terminated, _, info, actions = run_episode(env, tracker, obs, 120)
    assert terminated and info["is_success"] and tracker.phase == "lift"
    closed = np.flatnonzero(actions[:, 6] == 1)
    assert closed.size and np.all(actions[closed[0] :, 6] == 1)  # closes once, stays closed


@pytest.mark.sim
def test_timed_tracker_ignores_the_cube_and_follows_the_gripper_channel_in_time(env):
    obs, _ = env.reset(seed=5)
    start = obs["robot0_eef_pos"].copy()
    waypoints = np.repeat(start[None], 10, axis=0)
    gripper = np.where(np.arange(10) < 5, -1.0, 1.0)
    tracker = WaypointTracker("timed")
    tracker.reset(waypoints, gripper)

    def eef_only(obs):  # no simulator state beyond the hand's pose
        return tracker({k: obs[k] for k in ("robot0_eef_pos", "robot0_eef_quat")})

    _, _, _, _, actions = run_episode(env, eef_only, obs, 10)
    np.testing.assert_array_equal(actions[:, 6], gripper)


@pytest.mark.sim
def test_scripted_expert_lifts_the_cube_in_varied_demos(env):
    rng = np.random.default_rng(0)
    expert = ScriptedLiftExpert()
    lengths, successes = [], 0
    for seed in range(6):
        obs, _ = env.reset(seed=100 + seed)
        expert.reset(obs["cube_pos"], DemoStyle.sample(rng))
        _, terminated, _, info, actions = run_episode(env, expert, obs, env.config.horizon)
        successes += bool(terminated and info["is_success"])
        lengths.append(len(actions))
    assert successes == 6, successes
    assert len(set(lengths)) >= 4, lengths


@pytest.mark.sim
def test_hard_reset_draws_a_new_cube_size_reproducibly():
    env = LiftEnv(hard_reset=True)

    def half_size():
        model = env.sim_env.sim.model  # rebuilt by every hard reset
        return model.geom_size[model.geom_name2id("cube_g0")].copy()

    try:
        first, _ = env.reset(seed=1)
        size_1 = half_size()
        env.reset(seed=2)
        size_2 = half_size()
        again, _ = env.reset(seed=1)
        assert np.all((0.02 <= size_1) & (size_1 <= 0.022)) and not np.allclose(size_1, size_2)
        np.testing.assert_array_equal(half_size(), size_1)
        for key in first:
            np.testing.assert_array_equal(first[key], again[key], err_msg=key)
        assert red_mask(again["agentview_image"]).sum() > 8
    finally:
        env.close()


@pytest.mark.sim
def test_learned_tracker_waits_for_the_hand_at_the_plans_closing_point_then_lifts(env):
    # A plan that reaches the cube in 6 steps, far faster than the arm, closes there (its
    # gripper channel turns positive) and then lifts. Timed, it would close in mid-air; the
    # learned rule waits until the hand is at the closing point, closes, holds, then lifts.
    obs, _ = env.reset(seed=6)
    start, cube = obs["robot0_eef_pos"].copy(), obs["cube_pos"] - np.array([0.0, 0.0, 0.01])
    down = start + np.linspace(0, 1, 7)[:, None] * (cube - start)
    up = cube + np.linspace(0, 1, 11)[1:, None] * np.array([0.0, 0.0, 0.1])
    waypoints = np.vstack([down, up])
    gripper = np.where(np.arange(len(waypoints)) < 6, -1.0, 1.0)
    tracker = WaypointTracker("learned", TrackerConfig(close_steps=8))
    tracker.reset(waypoints, gripper)

    def eef_only(obs):  # no simulator state beyond the hand's pose
        return tracker({k: obs[k] for k in ("robot0_eef_pos", "robot0_eef_quat")})

    hand, first_closed = [], None
    for t in range(120):
        hand.append(obs["robot0_eef_pos"].copy())
        action = eef_only(obs)
        if action[6] == 1 and first_closed is None:
            first_closed = t
        obs, _, terminated, _, info = env.step(action)
        if terminated:
            break
    assert terminated and info["is_success"] and tracker.phase == "lift"
    # It closed late (the plan closes at step 6) and only once the hand was at the point.
    assert first_closed > 6
    assert np.linalg.norm(hand[first_closed] - waypoints[6]) < tracker.config.grasp_distance
    assert np.linalg.norm(hand[first_closed - 1] - waypoints[6]) >= tracker.config.grasp_distance


@pytest.mark.sim
@pytest.mark.parametrize("stall_steps", [0, 10])
def test_a_closing_point_inside_the_table_waits_forever_unless_the_stall_rule_closes(
    env, stall_steps
):
    # The failure seen in replays: a learned plan that closes 5 cm below the cube's centre,
    # inside the table. The hand stops on the cube, more than grasp_distance from that point.
    obs, _ = env.reset(seed=6)
    start, cube = obs["robot0_eef_pos"].copy(), obs["cube_pos"] - np.array([0.0, 0.0, 0.01])
    low = cube - np.array([0.0, 0.0, 0.05])
    down = start + np.linspace(0, 1, 13)[:, None] * (low - start)
    up = low + np.linspace(0, 1, 16)[1:, None] * np.array([0.0, 0.0, 0.15])
    waypoints = np.vstack([down, up])
    gripper = np.where(np.arange(len(waypoints)) < 12, -1.0, 1.0)
    tracker = WaypointTracker("learned", TrackerConfig(stall_steps=stall_steps))
    tracker.reset(waypoints, gripper)
    closed_at = None
    for t in range(150):
        action = tracker({k: obs[k] for k in ("robot0_eef_pos", "robot0_eef_quat")})
        if action[6] == 1 and closed_at is None:
            closed_at = t
        obs, _, terminated, _, info = env.step(action)
        if terminated:
            break
    if stall_steps == 0:
        assert closed_at is None and tracker.phase == "track"  # still waiting at step 150
    else:
        # closed once the hand stopped coming closer, and then lifted the cube
        assert closed_at is not None and closed_at < 80, closed_at
        assert terminated and info["is_success"]


@pytest.mark.sim
def test_without_libosmesa_the_package_picks_egl_and_lift_still_renders():
    # A machine without libOSMesa: rendering must not fail inside PyOpenGL; the package picks
    # EGL (Mesa's, on a CPU machine) and the env's first frame renders.
    code = (
        "import ctypes.util, os\n"
        "find = ctypes.util.find_library\n"
        "ctypes.util.find_library = lambda name: None if name == 'OSMesa' else find(name)\n"
        "import stablenode_policy\n"
        "from stablenode_policy.envs import LiftEnv\n"
        "env = LiftEnv()\n"
        "obs, _ = env.reset(seed=0)\n"
        "img = obs['agentview_image']\n"
        "print(os.environ['MUJOCO_GL'], img.shape, img.dtype, int(img.std() > 5))\n"
        "env.close()\n"
    )
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().splitlines()[-1] == "egl (84, 84, 3) uint8 1", out.stdout


def test_without_any_headless_gl_library_commands_say_what_to_install(tmp_path):
    """Neither libEGL nor libOSMesa (hidden from the library lookup): `evaluate` and
    `collect` stop with one line naming the packages, before any simulator is built."""
    code = (
        "import ctypes.util, sys\n"
        "ctypes.util.find_library = lambda name: None\n"
        "from stablenode_policy.cli import main\n"
        "sys.exit(main(sys.argv[1:]))\n"
    )
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    for argv in (
        ["evaluate", "--policy", "blind", "--trials", "1", "--out", str(tmp_path / "e")],
        ["collect", "--demos", "1", "--out", str(tmp_path / "d.hdf5")],
    ):
        out = subprocess.run(
            [sys.executable, "-c", code, *argv],
            env=env,
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert out.returncode == 2, out.stderr[-2000:]
        lines = [line for line in out.stderr.splitlines() if line.strip()]
        assert len(lines) == 1 and "Traceback" not in out.stderr, out.stderr
        assert "libegl1" in lines[0] and "libosmesa6" in lines[0], lines[0]
        assert "MUJOCO_GL" not in out.stdout
    assert not (tmp_path / "e").exists() and not (tmp_path / "d.hdf5").exists()


def test_a_plans_heading_channel_turns_the_hand_about_the_vertical():
    # The hand pointing straight down; a plan that stays put and turns by 0.1 rad a step.
    down = np.array([1.0, 0.0, 0.0, 0.0])
    obs = {"robot0_eef_pos": np.zeros(3), "robot0_eef_quat": down}
    tracker = WaypointTracker("timed")
    yaw = np.linspace(0.0, 0.4, 5)
    tracker.reset(np.zeros((5, 3)), -np.ones(5), yaw=yaw)
    first = tracker(obs)  # steers to waypoint 1 (lookahead 1): 0.1 rad about world z
    from stablenode_policy.lift.tracker import ROTATION_SCALE

    np.testing.assert_allclose(first[3:6], [0.0, 0.0, 0.1 / ROTATION_SCALE], atol=1e-12)
    turned = quat_multiply(np.array([0.0, 0.0, np.sin(0.1), np.cos(0.1)]), down)  # 0.2 rad
    second = tracker({**obs, "robot0_eef_quat": turned})  # at 0.2 of the plan's 0.2: on target
    np.testing.assert_allclose(second[3:6], 0.0, atol=1e-12)
    tracker.reset(np.zeros((5, 3)), -np.ones(5))  # no heading channel: the orientation held
    np.testing.assert_allclose(tracker(obs)[3:6], 0.0, atol=1e-12)
    with pytest.raises(ValueError, match="yaw must be finite"):
        tracker.reset(np.zeros((5, 3)), -np.ones(5), yaw=np.zeros(4))
    with pytest.raises(ValueError, match="plan-following mode"):
        WaypointTracker("privileged").reset(np.zeros((5, 3)), yaw=yaw)
