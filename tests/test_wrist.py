"""Square's wrist-camera grasp correction: the hand-frame geometry, the bent plan, the policy
reading the wrist frame once above its closing point, the env's wrist frames, and
``stablenode wrist`` (the simulator's views, checked against the simulator's own handle site)
then ``evaluate --wrist`` on the real simulator."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from stablenode_policy.lift.wrist import (
    GRASP_OUTWARD,
    WRIST_IMAGE,
    WristCorrector,
    bent_plan,
    hand_frame,
    load_wrist,
    save_wrist,
    wrapped_turn,
)


def test_hand_frame_turns_with_the_hand_and_back():
    assert np.allclose(hand_frame(np.array([0.0, 1.0]), math.pi / 2), [1.0, 0.0])
    rng = np.random.default_rng(0)
    offsets, yaws = rng.normal(size=(20, 2)), rng.uniform(-4, 4, size=20)
    local = hand_frame(offsets, yaws)
    assert np.allclose(np.linalg.norm(local, axis=1), np.linalg.norm(offsets, axis=1))
    assert np.allclose(hand_frame(local, -yaws), offsets)
    assert wrapped_turn(math.pi - 0.1) == pytest.approx(-0.1)
    assert wrapped_turn(0.2) == pytest.approx(0.2)


def _plan():
    """A pick-and-place plan: over the object, down, close, up, carry, lower over the goal,
    then on slowly past it (as a plan goes on towards its attractor); its closing step."""
    legs = [
        np.linspace([0.0, 0.0, 1.0], [0.1, 0.0, 0.9], 30),
        np.linspace([0.1, 0.0, 0.9], [0.1, 0.0, 0.83], 20),
        np.repeat([[0.1, 0.0, 0.83]], 6, axis=0),
        np.linspace([0.1, 0.0, 0.83], [0.1, 0.0, 1.0], 20),
        np.linspace([0.1, 0.0, 1.0], [0.3, 0.2, 1.0], 30),
        np.repeat([[0.3, 0.2, 1.0]], 10, axis=0),  # arrived (from index 106)
        np.linspace([0.3, 0.2, 1.0], [0.3, 0.2, 0.9], 15),
        np.linspace([0.3, 0.2, 0.9], [0.3, 0.23, 0.89], 60),
    ]
    pos = np.concatenate(legs)
    gripper = np.full(len(pos), -1.0)
    gripper[50:] = 1.0
    return pos, gripper, 50


def test_a_bent_plan_grasps_where_it_is_told_and_places_as_before():
    pos, gripper, close = _plan()
    yaw = np.linspace(0.0, 1.0, len(pos))
    start = 35  # in the descent
    bent, turned = bent_plan(pos, gripper, yaw, start, np.array([0.01, -0.02]), turn=0.1)
    np.testing.assert_array_equal(bent[: start + 1], pos[: start + 1])  # the past is kept
    np.testing.assert_allclose(bent[close], pos[close] + [0.01, -0.02, 0.0])
    np.testing.assert_allclose(bent[:, 2], pos[:, 2])  # heights are the plan's
    # the descent's last half is vertical, the lift too
    middle = math.ceil((start + close) / 2)
    vertical = bent[middle : close + 20, :2]
    np.testing.assert_allclose(vertical, np.broadcast_to(bent[close, :2], vertical.shape))
    # the plan's own from where the carry arrives, not from its last waypoint (3 cm on)
    np.testing.assert_allclose(bent[106:], pos[106:])
    assert turned[close] == pytest.approx(yaw[close] + 0.1)
    np.testing.assert_allclose(turned[106:], yaw[106:])
    assert np.all(np.abs(turned - yaw) <= 0.1 + 1e-12)
    assert bent_plan(pos, gripper, None, start, np.zeros(2))[1] is None
    # held 7.5 mm along the turned hand from the demonstrator's hold: the grasp and all before
    # it as without; from the carry's arrival on, that offset turned with the plan's heading
    held = np.array([0.0075, 0.0])
    moved, _ = bent_plan(pos, gripper, yaw, start, [0.01, -0.02], 0.1, held=held, heading=0.2)
    np.testing.assert_allclose(moved[: close + 1], bent[: close + 1])
    arrived = pos[106:] + np.c_[hand_frame(held, -(0.2 + yaw[106:])), np.zeros(len(pos) - 106)]
    np.testing.assert_allclose(moved[106:], arrived)
    with pytest.raises(ValueError, match="held needs"):
        bent_plan(pos, gripper, None, start, np.zeros(2), held=held)


def _constant_corrector(seen):
    """A corrector that sees ``seen`` in every frame (zero weights, the bias set)."""
    corrector = WristCorrector(scale=WristCorrector().options["scale"][: len(seen)])
    with torch.no_grad():
        for p in corrector.parameters():
            p.zero_()
        corrector.encoder.head.bias.copy_(torch.tensor(seen) / corrector.scale)
    return corrector


def test_a_corrector_checkpoint_reads_back(tmp_path):
    corrector = _constant_corrector([0.01, -0.005, 0.2])
    save_wrist(tmp_path / "wrist.pt", corrector, metrics={"views": 1})
    again = load_wrist(tmp_path / "wrist.pt")
    frame = np.random.default_rng(0).integers(0, 255, (84, 84, 3), dtype=np.uint8)
    np.testing.assert_allclose(again.predict(frame), [[0.01, -0.005, 0.2]], atol=1e-6)
    from stablenode_policy.checkpoint import CheckpointError

    with pytest.raises(CheckpointError, match="'wrist' model was expected"):
        load_wrist("checkpoints/square200_image.pt")
    # the handle's direction, read as the site, the turn along the handle and a unit vector
    site, turn, direction = _constant_corrector([0.01, -0.005, -1.8, -0.3]).read(frame)
    np.testing.assert_allclose(site, [0.01, -0.005], atol=1e-6)
    np.testing.assert_allclose(direction, np.array([-1.8, -0.3]) / math.hypot(1.8, 0.3), atol=1e-6)
    assert turn == pytest.approx(math.atan2(-0.3, -1.8) + math.pi, abs=1e-6)  # a half turn off
    assert again.read(frame)[1:] == (pytest.approx(0.2, abs=1e-6), None)


@pytest.mark.parametrize("theta", [None, 0.15, 0.15 - math.pi])
def test_the_policy_reads_the_wrist_frame_once_above_its_closing_point(theta):
    from stablenode_policy.lift.model import LiftModelConfig, OutputNormalization, build_lift_model
    from stablenode_policy.lift.policy import StableNODEPolicy
    from stablenode_policy.lift.rotations import yaw_quat

    config = LiftModelConfig(gripper="learned", yaw=True, level=True, goals=((0, 0, 1, 1, 0),))
    norm = OutputNormalization((0, 0, 0.82), 0.1, 1.0, 50.0)
    pos, gripper, close = _plan()
    # the handle site and the turn alone (a first corrector's), or the handle's direction
    # from the nut's centre (either way round: the same turn, the ring on the other side)
    seen = [0.012, -0.008] + ([0.15] if theta is None else [math.cos(theta), math.sin(theta)])
    policy = StableNODEPolicy(
        build_lift_model(config, norm), config, norm, wrist=_constant_corrector(seen)
    )
    full = np.zeros((len(pos), 8))
    full[:, :3], full[:, 6], full[:, 7] = pos, gripper, 0.3
    policy.plan = lambda images, full_=True, **_: full[None]  # the plan the model would make
    down = np.array([1.0, 0.0, 0.0, 0.0])  # straight down, reset heading 0

    def obs(eef, yaw=0.3):
        from stablenode_policy.lift.rotations import quat_multiply

        quat = quat_multiply(yaw_quat(yaw), down)
        image = np.zeros((84, 84, 3), np.uint8)
        return {"agentview_image": image, "robot0_eef_pos": np.asarray(eef, float),
                "robot0_eef_quat": quat, WRIST_IMAGE: image}  # fmt: skip

    policy(obs([0.0, 0.0, 1.0]))
    policy(obs([0.1, 0.0, 0.95]))  # 12 cm above the closing point: not yet
    assert policy.wrist_correction is None
    bare = obs([0.1, 0.0, 0.9])
    del bare[WRIST_IMAGE]
    with pytest.raises(ValueError, match=WRIST_IMAGE):
        policy(bare)
    policy(obs([0.1, 0.0, 0.9]))  # 7 cm above: the frame is read
    correction = policy.wrist_correction
    assert correction is not None and correction["step"] == 2  # the tracker's third step
    local = np.array(seen[:2])
    if theta is not None:  # GRASP_OUTWARD along the handle, away from the ring
        local += GRASP_OUTWARD * np.array([math.cos(theta), math.sin(theta)])
    grasp = np.array([0.1, 0.0]) + hand_frame(local, -0.3)
    np.testing.assert_allclose(policy.tracker.waypoints[close, :2], grasp, atol=1e-6)
    # the carry arrives where the plan's did, moved by the hold's offset (along the hand,
    # away from the ring) turned to the plan's heading there (0.3 + 0.3 in the world)
    away = 0.0 if theta is None else GRASP_OUTWARD * math.cos(theta - 0.15)  # +-7.5 mm
    end = pos[-1, :2] + away * np.array([math.cos(0.6), math.sin(0.6)])
    np.testing.assert_allclose(policy.tracker.waypoints[-1, :2], end, atol=1e-6)
    assert (correction["direction"] is None) == (theta is None)
    np.testing.assert_allclose(correction["shift"], grasp - [0.1, 0.0], atol=1e-6)
    # the grasp's heading: the hand's (0.3) and the handle's turn from it; the plan's there
    # was 0.3 from the held orientation, itself 0.3 from the world's x axis
    assert 0.3 + policy.tracker.yaw[close] == pytest.approx(0.3 + 0.15)
    policy(obs([0.1, 0.0, 0.88], yaw=0.0))  # once only
    assert policy.wrist_correction is correction
    policy.reset()
    assert policy.wrist_correction is None
    with pytest.raises(ValueError, match="replan_every"):
        StableNODEPolicy(
            build_lift_model(config, norm), config, norm, wrist=WristCorrector(), replan_every=5
        )


@pytest.mark.sim
def test_stablenode_wrist_trains_a_corrector_that_evaluate_reads_on_square(tmp_path, capsys):
    from stablenode_policy.cli import main as cli_main
    from stablenode_policy.eval.success.evaluate import load_records

    out = tmp_path / "wrist"
    small = ["--scenes", "2", "--views", "3", "--test-scenes", "1", "--steps", "20", "--turn", "45",
             "--reach", "30"]  # fmt: skip
    assert cli_main(["wrist", *small, "--out", str(out), "--no-progress"]) == 0
    assert "held-out views: grasp" in capsys.readouterr().out
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["train_views"] == 6 and metrics["held_out"]["views"] == 3
    assert metrics["turn_deg"] == 45 and metrics["reach_mm"] == 30
    # the corrector's cost: its fit and the rendering of its training views (the views file's)
    assert metrics["train_cpu_seconds"] > 0 and metrics["views_cpu_seconds"] > 0
    assert metrics["views_cpu_seconds"] == round(
        float(np.load(out / "views.npz")["cpu_seconds"]), 1
    )
    assert load_wrist(out / "wrist.pt").image_size == 84
    # its views (datasets/wrist_views.py): the nut moved under a hand pose, within the ranges
    from stablenode_policy.datasets.wrist_views import HEIGHTS

    views = dict(np.load(out / "views.npz"))
    assert views["frames"].shape == (6, 84, 84, 3)
    assert len({v.tobytes() for v in views["frames"]}) == 6  # the nut moved between them
    dx, dy, cos, sin = views["labels"].T
    np.testing.assert_allclose(np.hypot(cos, sin), 1.0)
    delta = (np.arctan2(sin, cos) + math.pi / 2) % math.pi - math.pi / 2  # the hand's turn
    assert np.all(np.hypot(dx, dy) <= 0.03) and np.all(np.abs(delta) <= math.radians(45))
    assert float(views["turn"]) == pytest.approx(math.radians(45))
    assert np.all((HEIGHTS[0] - 0.01 <= views["height"]) & (views["height"] <= HEIGHTS[1] + 0.01))
    # the simulator's own handle site lies at the labelled offset from the hand, in its frame,
    # and the handle (from the nut's centre out to the site) in the labelled direction
    site, centre, hand, psi = views["site"], views["centre"], views["hand"], views["hand"][:, 3]
    local = hand_frame((site - hand[:, :3])[:, :2], psi)
    np.testing.assert_allclose(local, views["labels"][:, :2], atol=1e-6)
    handle = hand_frame((site - centre)[:, :2], psi)
    handle /= np.linalg.norm(handle, axis=1)[:, None]
    np.testing.assert_allclose(handle, np.c_[cos, sin], atol=1e-6)
    assert np.allclose(site[:, 2], site[0, 2])  # the nut lies on the table in every view
    # the held-out views are other hand poses
    test = np.load(out / "test_views.npz")
    assert not np.isin(test["hand"][:, 0], views["hand"][:, 0]).any()
    # the shipped Square plan with it: the wrist frame is read once, above the closing point
    trials = tmp_path / "eval"
    run = ["evaluate", "--task", "square", "--policy", "checkpoint", "--checkpoint",
           "checkpoints/square200_image.pt", "--trials", "1", "--workers", "1",
           "--horizon", "140", "--wrist", str(out / "wrist.pt")]  # fmt: skip
    assert cli_main([*run, "--out", str(trials), "--no-progress"]) == 0
    settings = json.loads((trials / "checkpoint" / "run.json").read_text())
    assert settings["wrist"].endswith("wrist.pt")
    (record,) = load_records(trials / "checkpoint" / "trials.jsonl")
    assert record["error"] is None and record["wrist"]["step"] > 0
    assert len(record["wrist"]["shift"]) == 2 and len(record["wrist"]["direction"]) == 2
    lift = ["evaluate", "--task", "lift", "--wrist", str(out / "wrist.pt"), "--out", str(trials)]
    assert cli_main(lift) == 2
    assert "--wrist applies to --task square" in capsys.readouterr().err


@pytest.mark.sim
def test_a_task_env_with_the_wrist_camera_renders_it_every_n_steps():
    import warnings

    from gymnasium.utils.env_checker import check_env

    from stablenode_policy.envs.tasks import TaskEnv

    env = TaskEnv(task="square", wrist_every=3, horizon=20)
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=".*infinity.*")  # world coordinates
            check_env(env)
        obs, _ = env.reset(seed=0)
        assert obs[WRIST_IMAGE].shape == (84, 84, 3) and obs[WRIST_IMAGE].dtype == np.uint8
        frames = [obs[WRIST_IMAGE]]
        for _ in range(6):  # the hand goes down: what the wrist camera sees changes
            frames.append(env.step(np.array([0, 0, -1, 0, 0, 0, -1.0]))[0][WRIST_IMAGE])
        same = [np.array_equal(frames[k], frames[k - 1]) for k in range(1, 7)]
        assert same == [True, True, False, True, True, False]
    finally:
        env.close()


@pytest.mark.sim
def test_the_shipped_corrector_finds_the_handle_in_views_it_was_not_trained_on():
    from stablenode_policy.datasets.wrist_views import wrist_views
    from stablenode_policy.lift.wrist import view_errors

    corrector = load_wrist("checkpoints/square200_wrist.pt")
    assert corrector.sees_direction
    views = wrist_views(2, 4, seed=7)  # trained on seed 0, measured on 1 (stablenode wrist)
    errors = view_errors(corrector, views["frames"], views["labels"])
    # its held-out views: 3.2 mm and 3.3 degrees (medians), the ring's side on every view
    assert errors["grasp_mm"]["median"] < 8.0 and errors["heading_deg"]["median"] < 8.0
    assert errors["side_right"] == 1.0
