"""robomimic's released Lift files as they come: `stablenode train` and `evaluate` on a file laid
out as robomimic v1.5's ``lift/ph/image.hdf5`` (no project key in ``env_args``, demo names out
of numeric order, ``mask/train`` and ``mask/valid``, eye-in-hand frames, ``obs/object``)."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest
from test_lift_model import synthetic_demos, train_argv

from stablenode_policy.checkpoint import load_checkpoint
from stablenode_policy.cli import main as cli_main
from stablenode_policy.datasets import load_demos
from stablenode_policy.lift.training import ROBOSUITE_RECTANGLE, training_rectangle

# robomimic's demo names in the order its files list them (h5py sorts them as strings).
NAMES = ["demo_0", "demo_1", "demo_10", "demo_11", "demo_2", "demo_3", "demo_4", "demo_5"]
TRAIN = ["demo_10", "demo_2", "demo_0", "demo_4", "demo_11", "demo_5"]  # mask order, unsorted
VALID = ["demo_1", "demo_3"]


def _env_args() -> dict:
    """``data.attrs["env_args"]`` as robosuite 1.5 and robomimic write it for Lift."""
    return {
        "env_name": "Lift",
        "env_version": "1.5.1",
        "type": 1,
        "env_kwargs": {
            "robots": ["Panda"],
            "controller_configs": {
                "type": "BASIC",
                "body_parts": {
                    "right": {
                        "type": "OSC_POSE",
                        "input_max": 1,
                        "input_min": -1,
                        "output_max": [0.05, 0.05, 0.05, 0.5, 0.5, 0.5],
                        "output_min": [-0.05, -0.05, -0.05, -0.5, -0.5, -0.5],
                        "kp": 150,
                        "damping_ratio": 1,
                        "impedance_mode": "fixed",
                        "control_delta": True,
                        "gripper": {"type": "GRIP"},
                    }
                },
            },
            "has_renderer": False,
            "has_offscreen_renderer": True,
            "ignore_done": True,
            "use_object_obs": True,
            "use_camera_obs": True,
            "control_freq": 20,
            "camera_names": ["agentview", "robot0_eye_in_hand"],
            "camera_heights": 84,
            "camera_widths": 84,
            "reward_shaping": False,
        },
    }


def write_released_layout(path, seed: int = 0):
    """Synthetic demos (the cube marked in the frames) in robomimic's released layout."""
    paths, grippers, cubes = synthetic_demos(len(NAMES), seed)
    rng = np.random.default_rng(seed)
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        total = 0
        for name, pos, grip, cube in zip(NAMES, paths, grippers, cubes, strict=True):
            T = len(pos)
            frame = np.full((84, 84, 3), 200, np.uint8)
            r, c = int(42 + 300 * cube[0]), int(42 + 300 * cube[1])
            frame[r - 3 : r + 3, c - 3 : c + 3] = (180, 30, 40)
            demo = data.create_group(name)
            demo.attrs["num_samples"] = T
            demo.attrs["model_file"] = "<mujoco model='base'/>"
            actions = np.zeros((T, 7))
            actions[:, :3] = rng.uniform(-1, 1, (T, 3))
            actions[:, 6] = grip
            demo["actions"] = actions
            demo["rewards"] = np.zeros(T)
            demo["dones"] = np.zeros(T, np.int64)
            demo["states"] = rng.normal(size=(T, 32))
            obs = {
                "agentview_image": np.repeat(frame[None], T, 0),
                "robot0_eye_in_hand_image": rng.integers(0, 255, (T, 84, 84, 3), np.uint8),
                "robot0_eef_pos": pos,
                "robot0_eef_quat": np.tile([1.0, 0.0, 0.0, 0.0], (T, 1)),
                "robot0_gripper_qpos": np.zeros((T, 2)),
                "object": np.concatenate([np.tile(cube, (T, 1)), np.zeros((T, 7))], 1),
            }
            for group in ("obs", "next_obs"):
                for key, value in obs.items():
                    demo[f"{group}/{key}"] = value
            total += T
        data.attrs["total"] = total
        data.attrs["env_args"] = json.dumps(_env_args())
        f["mask/train"] = np.array(TRAIN, dtype="S")
        f["mask/valid"] = np.array(VALID, dtype="S")
    return path


@pytest.fixture(scope="module")
def released(tmp_path_factory):
    return write_released_layout(tmp_path_factory.mktemp("robomimic") / "image.hdf5")


def test_the_fixture_has_the_released_layout(released):
    with h5py.File(released, "r") as f:
        assert list(f["data"].keys()) == NAMES  # not numeric order
        assert "stablenode" not in json.loads(f["data"].attrs["env_args"])
        assert set(f["data/demo_0/obs"]) >= {"agentview_image", "robot0_eye_in_hand_image"}
    demos = load_demos(released, filter_key="train")
    assert list(demos.names) == ["demo_0", "demo_2", "demo_4", "demo_5", "demo_10", "demo_11"]


def test_the_rectangle_comes_from_the_file_else_rect_else_robosuite():
    ours = {"stablenode": {"lift_config": {"x_range": [-0.08, 0.08], "y_range": [-0.08, 0.08]}}}
    assert training_rectangle(ours) == ({"x_range": (-0.08, 0.08), "y_range": (-0.08, 0.08)}, None)
    assert training_rectangle(ours, (0.08, 0.08))[1] is None
    with pytest.raises(ValueError, match="records its cube rectangle"):
        training_rectangle(ours, (0.03, 0.02))
    assert training_rectangle(_env_args(), (0.05, 0.04)) == (
        {"x_range": (-0.05, 0.05), "y_range": (-0.04, 0.04)},
        None,
    )
    rect, warning = training_rectangle(_env_args())
    assert rect == ROBOSUITE_RECTANGLE and "robosuite's default placement" in warning


def test_train_on_the_train_mask_records_its_demos_and_rectangle(released, tmp_path, capsys):
    out = tmp_path / "run"
    argv = train_argv(released, out, 2, "--filter-key", "train")
    argv[argv.index("--demos") + 1] = "5"
    assert cli_main(argv) == 0
    assert "robosuite's default placement" in capsys.readouterr().err
    ckpt = load_checkpoint(out / "model.pt", kind="lift")
    assert ckpt["dataset"]["names"] == ["demo_0", "demo_2", "demo_4", "demo_5", "demo_10"]
    assert ckpt["dataset"]["filter_key"] == "train"
    assert tuple(ckpt["model_config"]["y_range"]) == ROBOSUITE_RECTANGLE["y_range"]
    assert ckpt["env_args"]["env_name"] == "Lift"
    # --rect where the file says nothing, and a mask that is too small
    argv = train_argv(
        released, tmp_path / "rect", 2, "--filter-key", "valid", "--rect", "0.05", "0.04"
    )
    argv[argv.index("--demos") + 1] = "2"
    assert cli_main(argv) == 0
    assert "warning" not in capsys.readouterr().err
    ckpt = load_checkpoint(tmp_path / "rect" / "model.pt", kind="lift")
    assert ckpt["dataset"]["names"] == VALID
    assert tuple(ckpt["model_config"]["x_range"]) == (-0.05, 0.05)
    argv = train_argv(released, tmp_path / "few", 2, "--filter-key", "valid")
    assert cli_main(argv) == 2
    assert "holds only 2 demos in mask/valid" in capsys.readouterr().err
    assert cli_main(train_argv(released, tmp_path / "bad", 2, "--filter-key", "test")) == 2
    assert "mask/test" in capsys.readouterr().err


@pytest.mark.sim
def test_evaluate_a_model_trained_on_the_released_layout(released, tmp_path):
    out = tmp_path / "run"
    argv = train_argv(released, out, 2, "--filter-key", "train")
    assert cli_main(argv) == 0
    results = tmp_path / "eval"
    argv = ["evaluate", "--checkpoint", str(out / "model.pt"), "--policy", "checkpoint"]
    argv += ["--trials", "2", "--workers", "1", "--horizon", "20", "--out", str(results)]
    assert cli_main([*argv, "--no-progress"]) == 0
    records = [json.loads(line) for line in (results / "checkpoint" / "trials.jsonl").open()]
    assert sorted(r["trial"] for r in records) == [0, 1]
    assert all(r["error"] is None for r in records)
    # the trials place the cube in the rectangle the model was trained for, robosuite's
    settings = json.loads((results / "checkpoint" / "run.json").read_text())
    assert settings["lift_config"]["y_range"] == list(ROBOSUITE_RECTANGLE["y_range"])
