"""Re-planning from live frames: time shares of a demo's rest, the training pairs, the
policy's re-plans, and on the real simulator the pushed demos, the env's frame rate and
`evaluate --replan`."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from test_lift_model import NORM, obs_for, tiny_checkpoint, train_argv, write_synthetic_file

from stablenode_policy.checkpoint import load_checkpoint
from stablenode_policy.cli import main as cli_main
from stablenode_policy.lift.model import LiftModelConfig
from stablenode_policy.lift.policy import StableNODEPolicy
from stablenode_policy.lift.targets import prepare_targets, replan_starts
from stablenode_policy.losses import trajectory_loss
from stablenode_policy.train import TrainConfig, at_shares, fit

ROOT = Path(__file__).resolve().parents[1]


def test_at_shares_reads_each_row_at_its_own_times():
    t = torch.linspace(0.0, 2.0, 9)
    a, b = torch.tensor([1.0, -2.0]), torch.tensor([0.5, 3.0])
    z = (a + b * t[:, None]).expand(3, 9, 2)  # linear in time: interpolation is exact
    shares = torch.tensor([1.0, 0.5, 0.13])
    out = at_shares(z, t, shares)
    for row, s in enumerate(shares):
        torch.testing.assert_close(out[row], a + b * (s * t)[:, None])
    torch.testing.assert_close(out[0], z[0])


def test_fit_compares_each_demo_with_its_own_share_of_the_solve():
    from stablenode_policy import MLP, ConvexLyapunov, StableDynamics, StableNODE

    torch.manual_seed(0)
    dynamics = StableDynamics(MLP(2, 2, (16,)), ConvexLyapunov(2, torch.zeros(2), (16,)))
    model = StableNODE(dynamics, method="euler", step_size=0.1)
    t = torch.linspace(0.0, 1.0, 11)
    starts = torch.randn(4, 2)
    demos = torch.randn(4, 11, 2)
    shares = torch.tensor([1.0, 0.4, 0.7, 0.25])
    config = TrainConfig(steps=1, lr=1e-12, k=2.0, k_end=3.0)
    with torch.no_grad():
        expected = trajectory_loss(at_shares(model(starts, t), t, shares), demos, k=2.0, k_end=3.0)
        plain = trajectory_loss(model(starts, t), demos, k=2.0, k_end=3.0)
    loss = fit(model, starts, demos, t, config, progress=False, shares=shares)[0]
    assert loss == pytest.approx(expected.item(), rel=1e-5)
    assert abs(loss - plain.item()) > 1e-3  # the shares change what is compared
    with pytest.raises(ValueError, match="shares"):
        fit(model, starts, demos, t, config, progress=False, shares=torch.tensor([1.0, 0, 1, 1]))


def test_replan_starts_every_n_steps_while_the_gripper_is_open():
    gripper = np.r_[-np.ones(12), np.ones(8)]
    assert replan_starts(gripper, 5) == [0, 5, 10]
    assert replan_starts(gripper, 5, first=3) == [3, 8]
    assert replan_starts(gripper, 4, first=13) == []  # pushed after the grasp: no pairs
    assert replan_starts(-np.ones(7), 3) == [0, 3]  # never closes: up to two steps from the end
    with pytest.raises(ValueError, match="every"):
        replan_starts(gripper, 0)


def test_the_rest_of_a_demo_keeps_its_pace():
    config = LiftModelConfig(gripper="learned", samples=9)
    T, k = 41, 16
    pos = np.array([-0.1, 0.0, 1.0]) + np.linspace(0, 1, T)[:, None] * [0.1, 0.02, -0.15]
    grip = -np.ones(T)
    share = (T - 1 - k) / (T - 1)
    full, rest = prepare_targets(config, NORM, [pos, pos[k:]], [grip, grip[k:]], [1.0, share])
    # a constant-velocity path: the rest, on its share of ODE time, moves as fast as the whole
    np.testing.assert_allclose(rest[:, 3:6], full[:, 3:6], rtol=1e-9)
    np.testing.assert_allclose(rest[0, :3], NORM.encode(pos[k], np.zeros(3))[:3], rtol=1e-9)
    stretched = prepare_targets(config, NORM, [pos[k:]], [grip[k:]])[0]
    np.testing.assert_allclose(stretched[:, 3:6], share * full[:, 3:6], rtol=1e-9)


def test_train_on_replan_pairs_records_them_and_resumes_only_with_them(tmp_path):
    data = write_synthetic_file(tmp_path / "demos.hdf5", 5)
    pushed = write_synthetic_file(tmp_path / "pushed.hdf5", 3, seed=1)
    out = tmp_path / "replan"
    argv = ("--gripper", "learned", "--replan-every", "7", "--replan-data", str(pushed))
    assert cli_main(train_argv(data, out, 2, *argv)) == 0
    ckpt = load_checkpoint(out / "model.pt", kind="lift")
    from stablenode_policy.datasets import load_demos

    real, extra = load_demos(data, max_demos=4), load_demos(pushed)
    later = sum(len(replan_starts(g, 7, 7)) for g in real.gripper)
    later += sum(len(replan_starts(g, 7, 0)) for g in extra.gripper)  # never pushed: from 0
    assert later > 8
    assert ckpt["dataset"]["pairs"] == 4 + later
    assert ckpt["dataset"]["replan_every"] == 7
    assert ckpt["dataset"]["replan_data"]["names"] == list(extra.names)
    assert cli_main(train_argv(data, out, 3, "--gripper", "learned", "--resume")) == 2
    assert cli_main(train_argv(data, out, 3, *argv, "--resume")) == 0
    bad = tmp_path / "bad"
    assert cli_main(train_argv(data, bad, 1, "--replan-data", str(pushed))) == 2


def test_the_policy_replans_from_live_frames_until_it_closes(tmp_path):
    tiny_checkpoint(tmp_path / "model.pt")  # privileged: the hand, far from the cube, tracks
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (8, 84, 84, 3), dtype=np.uint8)
    once = StableNODEPolicy.load(tmp_path / "model.pt")
    every = StableNODEPolicy.load(tmp_path / "model.pt", replan_every=3, replan_distance=0.0)
    keeps = StableNODEPolicy.load(tmp_path / "model.pt", replan_every=3, replan_distance=10.0)
    quat = np.array([0.0, 1.0, 0.0, 0.0])
    for policy in (once, every, keeps):
        policy.reset()
        for i in range(8):
            turned = quat if i == 0 else np.array([1.0, 0.0, 0.0, 0.0])
            policy({**obs_for(frames[i]), "robot0_eef_quat": turned})
    assert once.replans == 0
    np.testing.assert_allclose(once.last_plan, once.plan(frames[0], full=True)[0])
    assert every.tracker.phase == "track"
    assert every.replans == 2  # at calls 3 and 6, from those frames
    np.testing.assert_allclose(every.last_plan, every.plan(frames[6], full=True)[0])
    assert every.tracker.step_count == 2  # the tracker started over at call 6
    # plans whose goals stay within replan_distance of the current one are not taken
    assert keeps.plans == 3 and keeps.replans == 0 and keeps.tracker.step_count == 8
    np.testing.assert_allclose(keeps.last_plan, once.last_plan)
    np.testing.assert_allclose(every.tracker.orientation, quat)  # held through the re-plans
    every.reset()
    assert every.replans == 0
    with pytest.raises(ValueError, match="replan_every"):
        StableNODEPolicy.load(tmp_path / "model.pt", replan_every=0)


@pytest.mark.sim
def test_live_frames_at_a_chosen_rate():
    from stablenode_policy.envs import LiftEnv

    env = LiftEnv(later_frames="live", frame_every=3)
    try:
        obs, _ = env.reset(seed=0)
        frames = [obs["agentview_image"]]
        for _ in range(6):
            obs, *_ = env.step(np.r_[0.0, 0.5, 0.0, 0, 0, 0, -1])  # the arm moves: frames change
            frames.append(obs["agentview_image"])
    finally:
        env.close()
    same = [np.array_equal(frames[i], frames[i - 1]) for i in range(1, 7)]
    assert same == [True, True, False, True, True, False]


@pytest.mark.sim
def test_pushed_demos_record_the_push_and_the_moved_cube(tmp_path):
    from stablenode_policy.datasets import load_demos, push_steps
    from stablenode_policy.datasets.collect import draw_push

    out = tmp_path / "pushed.hdf5"
    argv = ["collect", "--demos", "1", "--seed", "4", "--push", "3", "5", "0.03", "0.03"]
    assert cli_main([*argv, "--out", str(out), "--no-progress"]) == 0
    import h5py

    with h5py.File(out, "r") as f:
        demo = f["data/demo_0"]
        step, dx, dy = json.loads(demo.attrs["stablenode_push"])
        cube = demo["obs/object"][:, :2]
        assert json.loads(f["data"].attrs["env_args"])["stablenode"]["push"] == [3, 5, 0.03, 0.03]
    assert 3 <= step <= 5 and np.hypot(dx, dy) == pytest.approx(0.03)
    np.testing.assert_allclose(cube[step] - cube[step - 1], [dx, dy], atol=1e-3)
    np.testing.assert_allclose(cube[-1] - cube[step], 0.0, atol=5e-3)  # lifted where it was put
    seed = int(np.random.default_rng(4).integers(2**31))  # the first attempt's seed
    assert draw_push(seed, (3, 5, 0.03, 0.03)) == pytest.approx((step, dx, dy))
    assert push_steps(out, load_demos(out).names) == [step]
    assert (
        cli_main([*argv[:-4], "--push", "5", "3", "0", "0.01", "--out", str(tmp_path / "b.hdf5")])
        == 2
    )


@pytest.mark.sim
def test_evaluate_replans_from_live_frames(tmp_path):
    checkpoint = ROOT / "checkpoints" / "lift120_image.pt"
    argv = ["evaluate", "--checkpoint", str(checkpoint), "--policy", "checkpoint", "--trials", "1"]
    argv += ["--replan", "5", "--out", str(tmp_path), "--no-progress"]
    assert cli_main(argv) == 0
    settings = json.loads((tmp_path / "checkpoint" / "run.json").read_text())
    assert settings["replan"] == 5
    assert settings["replan_distance"] == 0.01
    assert settings["lift_config"]["later_frames"] == "live"
    assert settings["lift_config"]["frame_every"] == 5
    record = json.loads((tmp_path / "checkpoint" / "trials.jsonl").read_text().splitlines()[0])
    assert record["plans"] >= 1 + record["replans"]
    assert cli_main([*argv[:-5], "--replan", "0", "--out", str(tmp_path / "b")]) == 2


def test_closing_points_are_each_plans_first_closing_waypoint():
    from stablenode_policy.eval.success.plan_errors import closing_points

    plans = np.zeros((2, 5, 7))
    plans[..., :3] = np.arange(5)[None, :, None]
    plans[..., 6] = -1.0
    plans[0, 3:, 6] = 1.0
    points, index = closing_points(plans)
    assert index.tolist() == [3, 4]  # the second never closes: its last waypoint
    np.testing.assert_array_equal(points, [[3, 3, 3], [4, 4, 4]])


def test_plan_error_summary_gives_success_per_band_of_each_error():
    from stablenode_policy.eval.success.plan_errors import _summary

    def record(trial, lateral, along, heading):
        across = (lateral**2 - along**2) ** 0.5
        return {"trial": trial, "lateral_mm": lateral, "height_mm": 0.0, "along_mm": along,
                "across_mm": across, "heading_deg": heading, "cube": [0.0, 0.0, 0.8],
                "closing": [0.0, 0.0, 0.8]}  # fmt: skip

    records = [record(0, 3.0, -3.0, 2.0), record(1, 7.0, 6.0, 2.0), record(2, 12.0, -12.0, 30.0)]
    records.append(record(3, 40.0, 0.0, 8.0))  # no outcome: left out of the bands
    lines = _summary(records, {0: True, 1: True, 2: False}).splitlines()

    def band(title, lo):
        start = next(i for i, line in enumerate(lines) if line.startswith(title))
        row = next(line for line in lines[start + 1 :] if line.split()[0] == lo)
        return row.split()[-2:]

    assert band("lateral band", "0") == ["1", "100.0%"]
    assert band("lateral band", "10") == ["1", "0.0%"]
    assert band("along the handle", "-15") == ["1", "0.0%"]  # -12 mm: inward, [-15, -10)
    assert band("along the handle", "5") == ["1", "100.0%"]
    assert band("heading band", "0") == ["2", "100.0%"]
    assert band("heading band", "20") == ["1", "0.0%"]
    # both together: heading rows by along-the-handle columns (inward of -5 mm, -5 to 15, beyond)
    start = lines.index("heading (degrees) by along the handle (mm)")
    rows = {line.split()[0]: line.split()[3:] for line in lines[start + 2 : start + 5]}
    assert rows["0"] == ["0", "-", "2", "100.0%", "0", "-"]  # trials 0 and 1: -3 and +6 mm
    assert rows["10"] == ["1", "0.0%", "0", "-", "0", "-"]  # trial 2: 30 degrees, -12 mm
    assert "band" not in _summary(records, None)  # no outcomes, no bands


def test_plan_errors_summarises_its_own_records_again_without_planning(tmp_path, capsys):
    from stablenode_policy.eval.success.plan_errors import main

    rows = [{"trial": i, "seed": i, "lateral_mm": 2.0 + i, "height_mm": -1.0, "closing_step": 9,
             "cube": [0.01 * i, -0.01 * i, 0.8], "closing": [0.01 * i, -0.01 * i, 0.8]}
            for i in range(3)]  # fmt: skip
    records = tmp_path / "errors.jsonl"
    records.write_text("".join(json.dumps(r) + "\n" for r in rows))
    assert main(["--records", str(records)]) == 0
    out = capsys.readouterr().out
    assert out.startswith("3 plans: lateral error of the closing point median 3.0 mm")
    for argv in ([], ["--records", str(records), "--checkpoint", "x.pt"]):  # one or the other
        with pytest.raises(SystemExit):
            main(argv)
    with pytest.raises(SystemExit):
        main(["--records", str(tmp_path / "none.jsonl")])
    assert "no such file" in capsys.readouterr().err


def test_where_the_hand_closed_is_measured_along_and_across_the_handle():
    from stablenode_policy.eval.success.plan_errors import _executed_summary, executed_grasps

    # the nut's centre at the origin, its handle site 54 mm out at 90 degrees (along +y)
    site, nut = [0.0, 0.054, 0.8255], [0.0, 0.0, 0.83]
    trials = [
        # 10 mm inward (towards the nut), 3 mm to the handle's left (-x), 9 mm above the site
        {"trial": 0, "success": False, "grasp": {"step": 100, "hand": [-0.003, 0.044, 0.8345],
                                                  "target": site, "object": nut}},
        {"trial": 1, "success": True, "grasp": {"step": 90, "hand": [0.0, 0.0595, 0.829],
                                                 "target": site, "object": nut}},
        {"trial": 2, "success": False},  # the gripper never closed
    ]  # fmt: skip
    rows = executed_grasps(trials)
    assert [r["trial"] for r in rows] == [0, 1]
    assert rows[0]["along_mm"] == pytest.approx(-10.0) and rows[0]["across_mm"] == pytest.approx(
        3.0
    )
    assert rows[0]["height_mm"] == pytest.approx(9.0) and rows[1]["along_mm"] == pytest.approx(5.5)
    assert rows[0]["lateral_mm"] == pytest.approx(109**0.5)
    lines = _executed_summary(trials)
    assert lines[0].startswith("where the hand closed, 2 trials of 3")
    height = lines.index(next(line for line in lines if line.startswith("hand, height")))
    assert [line.split()[-2:] for line in lines[height + 1 : height + 3]] == [
        ["1", "100.0%"],  # 3.5 mm above: [3, 6)
        ["1", "0.0%"],  # 9 mm above: [9, 12)
    ]
    assert not executed_grasps([{"trial": 0, "success": True}])  # records from before


def test_mess_masks_hold_equal_numbers_of_demos_without_each_kind(tmp_path):
    import dataclasses

    import h5py

    from stablenode_policy.datasets import RobomimicWriter
    from stablenode_policy.datasets.scripted import MESS, OPERATORS, sample_operator
    from stablenode_policy.eval.success.mess_costs import demo_mess, write_masks

    rng = np.random.default_rng(0)
    styles = [sample_operator(rng, list(OPERATORS)[i % 3]) for i in range(30)]
    path = tmp_path / "mh.hdf5"
    T = 3
    obs = {
        "agentview_image": np.zeros((T, 84, 84, 3), np.uint8),
        "robot0_eef_pos": np.zeros((T, 3)),
    }
    with RobomimicWriter(path, {"env_name": "Lift", "type": 1, "env_kwargs": {}}) as writer:
        for style in styles:
            attrs = {"stablenode_style": json.dumps(dataclasses.asdict(style))}
            writer.add_demo(
                actions=np.zeros((T, 7)),
                states=np.zeros((T, 3)),
                rewards=np.zeros(T),
                dones=np.zeros(T),
                obs=obs,
                next_obs=obs,
                model_file="<mujoco/>",
                attrs=attrs,
            )
        writer.close(valid_fraction=0.0)
    mess = demo_mess(path)
    assert [mess[f"demo_{i}"] for i in range(30)] == [s.mess for s in styles]
    masks = write_masks(path, 6, seed=1)
    assert sorted(masks) == sorted(
        ["mess_any", *(f"mess_without_{k.replace(' ', '_')}" for k in MESS)]
    )
    for key, names in masks.items():
        assert len(set(names)) == 6
        if key != "mess_any":
            kind = key.removeprefix("mess_without_").replace("_", " ")
            assert not any(kind in mess[name] for name in names)
    with h5py.File(path, "r") as f:  # robomimic's filter keys, which train --filter-key reads
        assert [n.decode() for n in f["mask/mess_any"][()]] == masks["mess_any"]
    assert write_masks(path, 6, seed=1) == masks  # rewritten the same
    with pytest.raises(ValueError, match="only"):
        write_masks(path, 29)


@pytest.mark.parametrize(("close_at", "replans"), [(50, 2), (2, 0)])
def test_a_hand_waiting_at_its_closing_step_keeps_its_plan(tmp_path, close_at, replans):
    tiny_checkpoint(tmp_path / "model.pt", gripper="learned")
    policy = StableNODEPolicy.load(tmp_path / "model.pt", replan_every=3)
    plans = []

    def plan(images, full=False):  # each plan's goal 5 cm beyond the last one's
        p = np.zeros((80, 7))
        p[:, :3] = [0.2 + 0.05 * len(plans), 0.0, 0.9]  # far: the hand never gets within 2 cm
        p[:, 6] = np.where(np.arange(80) >= close_at, 1.0, -1.0)
        plans.append(p)
        return p[None]

    policy.plan = plan
    policy.reset()
    obs = obs_for(np.zeros((84, 84, 3), np.uint8))
    for _ in range(8):
        policy(obs)
    assert policy.tracker.phase == "track" and policy.replans == replans
    assert policy.plans == 1 + replans


def test_the_success_map_puts_a_pushed_cube_where_it_was_grasped():
    from stablenode_policy.eval.success.report import _cube_xy

    assert _cube_xy({"cube": [0.01, 0.02, 0.83], "push": [0.03, -0.01]}) == pytest.approx(
        [0.04, 0.01]
    )
    assert _cube_xy({"cube": [0.01, 0.02, 0.83]}) == pytest.approx([0.01, 0.02])


def test_mess_costs_trains_the_default_recipe_as_train_would(monkeypatch, tmp_path):
    """mess_costs calls train_lift_from_file with what `stablenode train` with no recipe flags
    passes."""
    from stablenode_policy.cli import main as cli_main
    from stablenode_policy.datasets import training_data
    from stablenode_policy.eval.success import mess_costs

    calls = []

    def fake_train_lift(dataset, out, n_demos, overrides, config, **kwargs):
        calls.append((overrides, config, kwargs))
        raise StopIteration  # what was asked is all this test needs

    monkeypatch.setattr(training_data, "train_lift_from_file", fake_train_lift)
    with pytest.raises(StopIteration):
        cli_main(["train", "--dataset", str(tmp_path / "d.hdf5"), "--out", str(tmp_path / "x")])
    with pytest.raises(StopIteration):
        mess_costs._measure(tmp_path / "d.hdf5", "k", ["a"], {}, tmp_path, tmp_path, 1)
    (cli_overrides, cli_config, cli_kwargs), (mc_overrides, mc_config, mc_kwargs) = calls
    assert mc_config == cli_config
    assert {k: cli_overrides[k] for k in mc_overrides} == mc_overrides
    for key in ("augment", "augment_rect", "augment_map"):
        a, b = mc_kwargs[key], cli_kwargs[key]
        assert (list(a) if isinstance(a, tuple) else a) == b, key
