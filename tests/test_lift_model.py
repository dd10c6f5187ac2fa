"""The Lift StableNODE: attractors, normalization, training targets, checkpoints, the policy,
and `stablenode train` with resume, on synthetic demonstrations (no simulator)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from stablenode_policy.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from stablenode_policy.cli import main as cli_main
from stablenode_policy.datasets import RobomimicWriter, plan_lift
from stablenode_policy.datasets.scripted import DemoStyle
from stablenode_policy.encoders import ConvEncoder
from stablenode_policy.lift.model import (
    LiftModelConfig,
    OutputNormalization,
    attractor_positions,
    build_lift_model,
)
from stablenode_policy.lift.policy import StableNODEPolicy
from stablenode_policy.lift.targets import (
    DESCENT_STEP,
    approach_end,
    fit_normalization,
    prepare_targets,
)

TINY = dict(nominal_hidden=(16,), icnn_hidden=(8,), flow_hidden=(8,), channels=(4, 4, 4, 4))
NORM = OutputNormalization((0.0, 0.0, 0.82), 0.1, 1.5, 40.0)

ROOT = Path(__file__).resolve().parents[1]


def synthetic_demos(n: int, seed: int = 0):
    """Scripted plans (the demonstrator's own paths) towards random cubes, with gripper."""
    rng = np.random.default_rng(seed)
    paths, grippers, cubes = [], [], []
    for _ in range(n):
        cube = np.array([rng.uniform(-0.03, 0.03), rng.uniform(-0.02, 0.02), 0.82])
        start = np.array([-0.1, 0.0, 1.0]) + rng.normal(0, 0.005, 3)
        pos, grip = plan_lift(start, cube, DemoStyle.sample(rng))
        paths.append(pos)
        grippers.append(grip)
        cubes.append(cube)
    return paths, grippers, np.array(cubes)


def write_synthetic_file(path, n: int, seed: int = 0):
    """A robomimic file whose frames mark the cube with a bright pixel block."""
    paths, grippers, cubes = synthetic_demos(n, seed)
    env_args = {
        "env_name": "Lift",
        "type": 1,
        "env_kwargs": {},
        "stablenode": {"lift_config": {"x_range": [-0.03, 0.03], "y_range": [-0.02, 0.02]}},
    }
    with RobomimicWriter(path, env_args) as writer:
        for pos, grip, cube in zip(paths, grippers, cubes, strict=True):
            T = len(pos)
            frame = np.full((84, 84, 3), 200, np.uint8)
            r, c = int(42 + 300 * cube[0]), int(42 + 300 * cube[1])
            frame[r - 3 : r + 3, c - 3 : c + 3] = (180, 30, 40)
            actions = np.zeros((T, 7))
            actions[:, 6] = grip
            obs = {"agentview_image": np.repeat(frame[None], T, 0), "robot0_eef_pos": pos}
            writer.add_demo(
                actions=actions,
                states=np.zeros((T, 3)),
                rewards=np.zeros(T),
                dones=np.zeros(T),
                obs=obs,
                next_obs=obs,
                model_file="<mujoco/>",
            )
        writer.close(valid_fraction=0.0)
    return path


# ------------------------------------------------------------------ attractors, normalization


def test_paper_rectangle_gives_the_papers_attractors():
    z = attractor_positions(LiftModelConfig())
    expected = [[0, 0, 0.82]] + [[sx * 0.025, sy * 0.015, 0.82] for sx in (1, -1) for sy in (1, -1)]
    np.testing.assert_allclose(z, expected, atol=1e-12)
    wide = attractor_positions(LiftModelConfig(x_range=(-0.08, 0.08), y_range=(0.0, 0.1)))
    np.testing.assert_allclose(wide[0], [0.0, 0.05, 0.82])
    np.testing.assert_allclose(np.abs(wide[1:, 0]), 0.08 * 0.025 / 0.03)
    learned = attractor_positions(LiftModelConfig(gripper="learned", lift_height=0.1))
    np.testing.assert_allclose(learned[:, 2], 0.92)


def test_normalization_round_trips_positions():
    rng = np.random.default_rng(1)
    pos = rng.uniform(-0.2, 1.0, (10, 3))
    z = NORM.encode(pos, np.zeros_like(pos))
    np.testing.assert_allclose(NORM.positions(z), pos, atol=1e-12)
    assert OutputNormalization.from_dict(NORM.to_dict()) == NORM


def test_model_puts_its_attractors_where_the_config_says():
    config = LiftModelConfig(**TINY)
    torch.manual_seed(0)
    model = build_lift_model(config, NORM)
    with torch.no_grad():
        for p in model.flow.parameters():  # a non-identity flow
            p.add_(0.1 * torch.randn_like(p))
        model.sync_attractors()  # as every solve does
        x_star = model.latent_attractors()
        z = model.decode(x_star).double().numpy()
        V = model.dynamics.lyapunov(x_star)
    np.testing.assert_allclose(NORM.positions(z), attractor_positions(config), atol=1e-5)
    np.testing.assert_allclose(z[:, 3:], 0.0, atol=1e-5)
    assert torch.all(V.abs() < 1e-4)  # float32 round-off; V is O(1) between attractors


def test_context_coordinates_widen_the_latent_state_not_the_outputs():
    config = LiftModelConfig(gripper="learned", context_dims=3, **TINY)
    assert (config.dim, config.latent_dim) == (7, 10)
    torch.manual_seed(0)
    model = build_lift_model(config, NORM)
    with torch.no_grad():
        for p in model.flow.parameters():
            p.add_(0.1 * torch.randn_like(p))
        model.sync_attractors()
        x_star = model.latent_attractors()
        z = model.decode(x_star).double().numpy()
        V = model.dynamics.lyapunov(x_star)
        plan = model(torch.rand(2, 3, 84, 84), torch.linspace(0, 1, 5))
    assert x_star.shape == (5, 10) and plan.shape == (2, 5, 7)
    np.testing.assert_allclose(NORM.positions(z), attractor_positions(config), atol=1e-5)
    np.testing.assert_allclose(z[:, 3:6], 0.0, atol=1e-5)  # at rest
    np.testing.assert_allclose(z[:, 6], 1.0, atol=1e-5)  # gripper closed
    np.testing.assert_allclose(z[:, 7:], 0.0, atol=1e-5)  # context 0 at the attractors
    assert torch.all(V.abs() < 1e-4)  # the Lyapunov function's zeros
    with pytest.raises(ValueError, match="context_dims"):
        LiftModelConfig(context_dims=-1)


def test_targets_cover_the_approach_segment():
    paths, grippers, _ = synthetic_demos(3)
    config = LiftModelConfig(samples=25)
    norm = fit_normalization(config, paths, grippers)
    targets = prepare_targets(config, norm, paths, grippers)
    assert targets.shape == (3, 25, 6)
    for z, pos, grip in zip(targets, paths, grippers, strict=True):
        end = approach_end(grip, pos[:, 2])
        assert grip[end + 1] > 0 and pos[end + 1, 2] >= pos[end, 2] - DESCENT_STEP
        np.testing.assert_allclose(norm.positions(z[[0, -1]]), pos[[0, end]], atol=1e-12)
    # the configured velocity RMS, and the mean approach length sets the time scale
    assert np.sqrt(np.mean(targets[..., 3:] ** 2)) == pytest.approx(config.velocity_rms, rel=1e-6)
    lengths = [approach_end(g, p[:, 2]) + 1 for g, p in zip(grippers, paths, strict=True)]
    assert norm.steps_per_time == pytest.approx(np.mean(lengths) - 1)

    learned = LiftModelConfig(gripper="learned", samples=40)
    z = prepare_targets(learned, fit_normalization(learned, paths, grippers), paths, grippers)
    assert z.shape == (3, 40, 7)
    np.testing.assert_allclose(z[:, 0, 6], -1.0)
    np.testing.assert_allclose(z[:, -1, 6], 1.0)


def test_the_approach_ends_at_the_grasp_not_at_the_close_command():
    # Commanded shut while still descending fast (the fingers take steps to close): the
    # approach follows the descent to the hand's lowest point, then stops.
    grip = np.array([-1, -1, -1, 1, 1, 1, 1, 1, 1], dtype=float)
    z = np.array([1.0, 0.95, 0.9, 0.86, 0.84, 0.83, 0.8295, 0.85, 0.9])
    assert approach_end(grip) == 2  # the last open step
    assert approach_end(grip, z) == 5  # 0.83 -> 0.8295 descends less than DESCENT_STEP
    assert approach_end(grip, np.full(9, 0.83)) == 2  # already down: ends where it closes
    assert approach_end(-np.ones(4), np.linspace(1, 0, 4)) == 3  # never closes: all of it


def test_a_demo_too_short_to_learn_is_an_error():
    with pytest.raises(ValueError, match=">= 2 steps"):
        fit_normalization(LiftModelConfig(), [np.zeros((3, 3))], [np.array([1.0, 1.0, 1.0])])


def test_config_checks_and_round_trips():
    config = LiftModelConfig(**TINY)
    assert LiftModelConfig.from_dict(config.to_dict()) == config
    with pytest.raises(TypeError, match="unknown"):
        LiftModelConfig.from_dict({**config.to_dict(), "bogus": 1})
    for bad in (dict(gripper="magic"), dict(alpha=0.0), dict(samples=1), dict(method="bdf")):
        with pytest.raises(ValueError):
            LiftModelConfig(**bad)


# ------------------------------------------------------------------ the keypoint encoder


def test_keypoints_find_a_peak():
    enc = ConvEncoder(6, strides=(2, 1, 1, 1), channels=(4, 4, 4, 2), head="keypoints")
    h = torch.full((1, 2, 9, 9), -50.0)
    h[0, 0, 2, 7] = 50.0  # row 2, column 7
    h[0, 1, 6, 1] = 50.0
    uv = enc.keypoints(h)[0]
    grid = torch.linspace(-1, 1, 9)
    torch.testing.assert_close(uv, torch.stack([grid[7], grid[1], grid[2], grid[6]]))
    assert enc(torch.rand(3, 3, 84, 84)).shape == (3, 6)


# ------------------------------------------------------------------ checkpoints


def tiny_checkpoint(path, gripper="privileged", config=None, norm=NORM, model=None):
    """Saves ``model`` (default: a fresh one of ``config``, default tiny) as a checkpoint."""
    config = config or LiftModelConfig(gripper=gripper, **TINY)
    if model is None:
        torch.manual_seed(0)
        model = build_lift_model(config, norm)
    save_checkpoint(
        path,
        "lift",
        model_config=config.to_dict(),
        state_dict=model.state_dict(),
        normalization=norm.to_dict(),
    )
    return model


def test_checkpoint_round_trip_and_atomic_write(tmp_path):
    path = tmp_path / "run" / "model.pt"
    model = tiny_checkpoint(path)
    ckpt = load_checkpoint(path, kind="lift")
    for name, value in model.state_dict().items():
        torch.testing.assert_close(ckpt["state_dict"][name], value)
    assert sorted(os.listdir(path.parent)) == ["model.pt"]  # no temp file left
    assert path.stat().st_mode & 0o044  # not private


def test_bad_checkpoints_name_the_problem(tmp_path):
    path = tmp_path / "model.pt"
    tiny_checkpoint(path)
    with pytest.raises(FileNotFoundError, match="nowhere"):
        load_checkpoint(tmp_path / "nowhere.pt")
    with pytest.raises(CheckpointError, match="'lasa' model was expected"):
        load_checkpoint(path, kind="lasa")
    with pytest.raises(CheckpointError, match="lacks \\['optimizer'\\]"):
        load_checkpoint(path, require=("optimizer",))
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(path.read_bytes()[:1000])
    with pytest.raises(CheckpointError, match="truncated"):
        load_checkpoint(truncated)
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(3)}, other)
    with pytest.raises(CheckpointError, match="not a stablenode-policy checkpoint"):
        load_checkpoint(other)
    ckpt = load_checkpoint(path)
    name = next(iter(ckpt["state_dict"]))
    ckpt["state_dict"][name] = torch.full_like(ckpt["state_dict"][name], float("nan"))
    fields = {k: v for k, v in ckpt.items() if k not in ("format", "version", "kind")}
    save_checkpoint(tmp_path / "nan.pt", "lift", **fields)
    with pytest.raises(CheckpointError, match=f"{name!r} holds NaN"):
        load_checkpoint(tmp_path / "nan.pt")
    assert cli_main(["evaluate", "--checkpoint", str(truncated), "--trials", "1"]) == 2


# ------------------------------------------------------------------ the policy


def obs_for(image):
    return {
        "agentview_image": image,
        "robot0_eef_pos": np.array([-0.1, 0.0, 1.0]),
        "robot0_eef_quat": np.array([1.0, 0.0, 0.0, 0.0]),
        "robot0_gripper_qpos": np.zeros(2),
        "cube_pos": np.array([0.0, 0.0, 0.83]),
    }


def test_policy_plans_in_batches_and_acts(tmp_path):
    model = tiny_checkpoint(tmp_path / "model.pt")
    policy = StableNODEPolicy.load(tmp_path / "model.pt")
    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, (3, 84, 84, 3), dtype=np.uint8)
    plans = policy.plan(images)
    assert plans.shape == (3, policy.plan_steps + 1, 3)
    assert policy.plan_steps == int(np.ceil(2.0 * NORM.steps_per_time))
    np.testing.assert_allclose(policy.plan(images[1]), plans[1:2], atol=1e-5)
    # the plan starts where the model decodes the encoded image
    from stablenode_policy.encoders import images_to_tensor

    with torch.no_grad():
        z0 = model.decode(model.encode(images_to_tensor(images))).double().numpy()
    np.testing.assert_allclose(plans[:, 0], NORM.positions(z0), atol=1e-5)
    full = policy.plan(images, full=True)
    assert full.shape == (3, policy.plan_steps + 1, 6)

    policy.reset()
    action = policy(obs_for(images[0]))
    assert action.shape == (7,) and action.dtype == np.float32 and np.all(np.abs(action) <= 1)
    np.testing.assert_allclose(policy.last_plan, full[0], atol=1e-5)


def test_policy_rejects_bad_input(tmp_path):
    tiny_checkpoint(tmp_path / "model.pt")
    policy = StableNODEPolicy.load(tmp_path / "model.pt")
    obs = obs_for(np.zeros((84, 84, 3), np.uint8))
    with pytest.raises(ValueError, match="agentview_image"):
        policy({k: v for k, v in obs.items() if k != "agentview_image"})
    with pytest.raises(ValueError, match="uint8"):
        policy({**obs, "agentview_image": np.zeros((84, 84, 3), np.float32)})
    with pytest.raises(ValueError, match="84, 84, 3"):
        policy.plan(np.zeros((64, 64, 3), np.uint8))
    policy.reset()
    policy(obs)
    with pytest.raises(ValueError, match="robot0_eef_pos"):
        policy({**obs, "robot0_eef_pos": np.zeros(2)})
    for key, bad in (("robot0_eef_pos", np.nan), ("robot0_eef_pos", np.inf)):
        with pytest.raises(ValueError, match=f"obs\\['{key}'\\] must be finite"):
            policy({**obs, key: np.full_like(obs[key], bad)})
    # a latent state that leaves the float range is an error, never a NaN plan
    with torch.no_grad():
        for p in policy.model.encoder.parameters():
            p.mul_(1e30)
    with pytest.raises(FloatingPointError, match="NaN or inf"):
        policy.plan(np.full((84, 84, 3), 200, np.uint8))
    save_checkpoint(tmp_path / "lasa.pt", "lasa", model_config={}, state_dict={})
    with pytest.raises(CheckpointError, match="'lift' model was expected"):
        StableNODEPolicy.load(tmp_path / "lasa.pt")


def test_learned_gripper_policy_commands_its_own_gripper(tmp_path):
    tiny_checkpoint(tmp_path / "model.pt", gripper="learned")
    policy = StableNODEPolicy.load(tmp_path / "model.pt")
    obs = obs_for(np.zeros((84, 84, 3), np.uint8))
    del obs["cube_pos"]  # the learned variant reads no simulator state
    policy.reset()
    action = policy(obs)
    assert policy.last_plan.shape[1] == 7
    assert action[6] == (1.0 if policy.last_plan[0, 6] > 0 else -1.0)


# ------------------------------------------------------------------ stablenode train


def train_argv(data, out, steps, *extra):
    return [
        "train",
        "--recipe",
        "paper",
        "--dataset",
        str(data),
        "--demos",
        "4",
        "--out",
        str(out),
        "--steps",
        str(steps),
        "--batch-size",
        "3",
        "--samples",
        "8",
        "--checkpoint-every",
        "2",
        "--no-progress",
        *("--hidden", "16", "--icnn-hidden", "8", "--flow-hidden", "8"),
        *("--channels", "4", "4", "4", "4"),
        *extra,
    ]


def test_train_resumes_exactly(tmp_path):
    data = write_synthetic_file(tmp_path / "demos.hdf5", 5)
    assert cli_main(train_argv(data, tmp_path / "a", 4)) == 0
    assert cli_main(train_argv(data, tmp_path / "b", 2)) == 0
    # the same run asked for more steps is another run; with --resume it continues
    assert cli_main(train_argv(data, tmp_path / "b", 4)) == 2
    assert cli_main(train_argv(data, tmp_path / "b", 4, "--resume")) == 0
    a = load_checkpoint(tmp_path / "a" / "model.pt", kind="lift")
    b = load_checkpoint(tmp_path / "b" / "model.pt", kind="lift")
    assert a["step"] == b["step"] == 4 and len(b["losses"]) == 4
    np.testing.assert_allclose(a["losses"], b["losses"], rtol=1e-6)
    for name, value in a["state_dict"].items():
        torch.testing.assert_close(b["state_dict"][name], value)
    assert a["dataset"]["names"] == [f"demo_{i}" for i in range(4)]
    assert len(a["latent_range"]["low"]) == 6
    assert "train" in a["command"] and a["revision"]
    # beside each checkpoint: every step's loss so far, and the loss curve of the finished run
    for folder, ckpt in ((tmp_path / "a", a), (tmp_path / "b", b)):
        lines = (folder / "metrics.jsonl").read_text().splitlines()
        rows = [json.loads(line) for line in lines]
        assert [r["step"] for r in rows] == [1, 2, 3, 4]
        assert [r["loss"] for r in rows] == ckpt["losses"]
        png = (folder / "loss.png").read_bytes()
        assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 5_000
    # another configuration cannot resume this run
    assert cli_main(train_argv(data, tmp_path / "b", 6, "--resume", "--alpha", "0.5")) == 2
    policy = StableNODEPolicy.load(tmp_path / "a" / "model.pt")
    assert policy.plan(np.zeros((84, 84, 3), np.uint8)).shape[2] == 3


@pytest.mark.sim
def test_train_with_synthetic_demos_records_them_and_resumes_only_with_them(
    tmp_path, monkeypatch, capsys
):
    from stablenode_policy.datasets import augment as augment_module

    data = write_synthetic_file(tmp_path / "demos.hdf5", 5)
    out = tmp_path / "aug"
    assert cli_main(train_argv(data, out, 2, "--augment", "6")) == 0
    ckpt = load_checkpoint(out / "model.pt", kind="lift")
    assert ckpt["dataset"]["augment"] == 6
    assert ckpt["dataset"]["names"] == [f"demo_{i}" for i in range(4)]  # the real ones
    assert cli_main(train_argv(data, out, 3, "--augment", "3", "--resume")) == 2
    assert cli_main(train_argv(data, out, 3, "--augment", "6", "--resume")) == 0
    # the finished run resumed again: told from its checkpoint, its synthetic demos not made
    # again (thousands of renders in a recipe); any change still builds the data and is refused
    real = augment_module.augment_demos

    def never(*args, **kwargs):
        raise AssertionError("synthetic demos made again for a finished run")

    monkeypatch.setattr(augment_module, "augment_demos", never)
    stamp = (out / "model.pt").stat().st_mtime_ns
    capsys.readouterr()
    assert cli_main(train_argv(data, out, 3, "--augment", "6", "--resume")) == 0
    assert "already trained for 3 steps" in capsys.readouterr().out
    assert (out / "model.pt").stat().st_mtime_ns == stamp
    monkeypatch.setattr(augment_module, "augment_demos", real)
    assert cli_main(train_argv(data, out, 3, "--augment", "6", "--lr", "1e-4", "--resume")) == 2
    assert "other ['train_config']" in capsys.readouterr().err
    assert cli_main(train_argv(data, out, 3, "--augment", "6", "--hidden", "8", "--resume")) == 2
    assert "other ['model_config']" in capsys.readouterr().err
    assert cli_main(train_argv(data, tmp_path / "bad", 1, "--augment", "-1")) == 2
    # synthetic cubes from a rectangle of their own: recorded, and the model keeps its own
    wide = tmp_path / "aug_wide"
    rect_argv = ("--augment", "6", "--augment-rect", "0.05", "0.04")
    assert cli_main(train_argv(data, wide, 2, *rect_argv)) == 0
    wide_ckpt = load_checkpoint(wide / "model.pt", kind="lift")
    assert wide_ckpt["dataset"]["augment_rect"] == [0.05, 0.04]
    for key in ("x_range", "y_range"):
        assert wide_ckpt["model_config"][key] == ckpt["model_config"][key]
    assert "augment_rect" not in ckpt["dataset"]
    assert cli_main(train_argv(data, wide, 3, "--augment", "6", "--resume")) == 2
    assert cli_main(train_argv(data, wide, 3, *rect_argv, "--resume")) == 0
    assert cli_main(train_argv(data, tmp_path / "bad", 1, "--augment-rect", "0.05", "0.04")) == 2
    # cubes drawn through the scene's calibrated camera: recorded, resumes only with it
    cam = tmp_path / "aug_camera"
    assert cli_main(train_argv(data, cam, 2, "--augment", "6", "--augment-map", "camera")) == 0
    assert load_checkpoint(cam / "model.pt", kind="lift")["dataset"]["augment_map"] == "camera"
    assert "augment_map" not in ckpt["dataset"]
    assert cli_main(train_argv(data, cam, 3, "--augment", "6", "--resume")) == 2
    assert cli_main(train_argv(data, tmp_path / "bad", 1, "--augment-map", "camera")) == 2
    # the camera with one grasp offset for all copies: another map, so no resume across them
    mean = tmp_path / "aug_camera_mean"
    mean_argv = ("--augment", "6", "--augment-map", "camera-mean")
    assert cli_main(train_argv(data, mean, 2, *mean_argv)) == 0
    assert (
        load_checkpoint(mean / "model.pt", kind="lift")["dataset"]["augment_map"] == "camera-mean"
    )
    assert (
        cli_main(train_argv(data, mean, 3, "--augment", "6", "--augment-map", "camera", "--resume"))
        == 2
    )


def test_train_rejects_bad_options(tmp_path, capsys):
    data = write_synthetic_file(tmp_path / "demos.hdf5", 2)
    out = tmp_path / "run"
    assert cli_main(train_argv(data, out, 1, "--demos", "3")) == 2
    assert "holds only 2 demos" in capsys.readouterr().err
    for bad in (("--alpha", "0"), ("--eps", "-1"), ("--batch-size", "0"), ("--steps", "-2")):
        assert cli_main(train_argv(data, out, 1, *bad)) == 2
    assert cli_main(train_argv(tmp_path / "missing.hdf5", out, 1)) == 2
    assert not out.exists() or not (out / "model.pt").exists()


def test_a_killed_training_resumes_from_its_last_checkpoint(tmp_path):
    import signal
    import subprocess
    import sys
    import time

    data = write_synthetic_file(tmp_path / "demos.hdf5", 5)
    out = tmp_path / "run"
    argv = [sys.executable, "-m", "stablenode_policy.cli", *train_argv(data, out, 400)]
    argv[argv.index("--checkpoint-every") + 1] = "1"
    proc = subprocess.Popen(argv, start_new_session=True, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        if (out / "model.pt").exists() and load_checkpoint(out / "model.pt")["step"] >= 3:
            break
        time.sleep(0.1)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    stopped = load_checkpoint(out / "model.pt", kind="lift")  # whole, never torn
    assert 3 <= stopped["step"] < 400
    assert not [
        p
        for p in os.listdir(out)
        if p not in ("model.pt", "metrics.jsonl") and not p.startswith(".")
    ]
    # metrics.jsonl is replaced whole after each checkpoint: never torn, at most one behind
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert len(rows) in (stopped["step"] - 1, stopped["step"])
    assert [r["loss"] for r in rows] == stopped["losses"][: len(rows)]
    target = stopped["step"] + 2
    assert cli_main(train_argv(data, out, target, "--resume")) == 0
    resumed = load_checkpoint(out / "model.pt", kind="lift")
    assert resumed["step"] == target and len(resumed["losses"]) == target
    assert len((out / "metrics.jsonl").read_text().splitlines()) == target
    np.testing.assert_allclose(resumed["losses"][: stopped["step"]], stopped["losses"])


def test_evaluate_hands_the_stall_rule_to_the_learned_tracker(capsys):
    from stablenode_policy.eval.success.trials import _make_policy

    spec = {"policy": "checkpoint", "checkpoint": str(ROOT / "checkpoints" / "lift120_learned.pt")}
    spec |= {"gripper": None, "stall_steps": 10}
    tracker = _make_policy(spec).policy.tracker
    assert tracker.mode == "learned" and tracker.config.stall_steps == 10
    del spec["stall_steps"]  # records made before the rule existed: off
    assert _make_policy(spec).policy.tracker.config.stall_steps == 0
    assert cli_main(["evaluate", "--policy", "blind", "--stall-steps", "-1"]) == 2
    assert "--stall-steps" in capsys.readouterr().err


def test_the_heading_channels_scale_is_a_unit_only(tmp_path):
    """``yaw_scale`` changes how much the heading weighs in the loss, nothing a user sees: the
    targets carry the heading times the scale, the attractor is the goal's heading in the
    channel's units, and the policy's plans give the heading back in radians."""
    paths, grippers, _ = synthetic_demos(2)
    headings = [np.linspace(0.0, 1.2, len(p)) for p in paths]
    goal = (0.0, 0.0, 0.95, -1.0, 1.2)
    targets = {}
    for scale in (1.0, 0.25):
        config = LiftModelConfig(
            gripper="learned", goals=(goal,), yaw=True, yaw_scale=scale, samples=20, **TINY
        )
        norm = fit_normalization(config, paths, grippers)
        targets[scale] = z = prepare_targets(config, norm, paths, grippers, yaw=headings)
        assert z.shape == (2, 20, 8) and np.ptp(z[..., 7]) > 0.1 * scale
        torch.manual_seed(0)
        model = build_lift_model(config, norm)
        with torch.no_grad():
            for p in model.flow.parameters():
                p.add_(0.1 * torch.randn_like(p))
            model.sync_attractors()
            x_star = model.latent_attractors()
            np.testing.assert_allclose(model.decode(x_star)[0, 7].item(), 1.2 * scale, atol=1e-5)
        path = tmp_path / f"yaw{scale}.pt"
        tiny_checkpoint(path, config=config, norm=norm, model=model)
        policy = StableNODEPolicy.load(path)
        frame = np.random.default_rng(0).integers(0, 256, (1, 84, 84, 3), dtype=np.uint8)
        with torch.no_grad():
            from stablenode_policy.encoders import images_to_tensor

            z0 = model.decode(model.encode(images_to_tensor(frame)))[0, 7].item()
        plan = policy.plan(frame, full=True)[0]
        assert plan[0, 7] == pytest.approx(z0 / scale, abs=1e-5)  # radians
    np.testing.assert_allclose(targets[0.25][..., :7], targets[1.0][..., :7])
    np.testing.assert_allclose(targets[0.25][..., 7], 0.25 * targets[1.0][..., 7], atol=1e-12)
    with pytest.raises(ValueError, match="yaw_scale"):
        LiftModelConfig(gripper="learned", yaw=True, yaw_scale=0.0)
