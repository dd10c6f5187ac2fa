"""robomimic's ``env_args`` read back into the scene: ours round-trip, robomimic's released ones
(robosuite 1.5's and 1.4's controller forms) are honoured, anything else is named; and
``stablenode evaluate`` runs the scene a checkpoint names, or robosuite's own episodes."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import pytest
from test_robomimic_layout import _env_args as released_env_args

from stablenode_policy.cli import main as cli_main
from stablenode_policy.envs.env_args import env_args, lift_config_from_env_args
from stablenode_policy.envs.lift import LiftConfig
from stablenode_policy.eval.success.scene import ROBOSUITE_EPISODES, scene_of

SHIPPED = str(Path(__file__).resolve().parents[1] / "checkpoints" / "lift120.pt")

# robosuite 1.4's arm controller, as robomimic's older released files write it: the arm's own
# config at the top level (1.5 nests it under a BASIC composite's body_parts), no gripper entry.
_ARM = released_env_args()["env_kwargs"]["controller_configs"]["body_parts"]["right"]
ROBOSUITE_14_CONTROLLER = {key: value for key, value in _ARM.items() if key != "gripper"} | {
    "kp_limits": [0, 300],
    "damping_ratio_limits": [0, 10],
    "position_limits": None,
    "orientation_limits": None,
    "uncouple_pos_ori": True,
    "interpolation": None,
    "ramp_ratio": 0.2,
}


def test_our_env_args_round_trip():
    config = LiftConfig(
        x_range=(-0.05, 0.04),
        y_range=(-0.01, 0.02),
        yaw_range=(0.0, 1.0),
        horizon=120,
        image_size=96,
        control_freq=10.0,
        hard_reset=True,
        scene_seed=7,
    )
    fields, unhonoured = lift_config_from_env_args(json.loads(json.dumps(env_args(config))))
    assert unhonoured == []
    assert LiftConfig(**fields) == config
    # a file of ours that names no reset kind keeps LiftConfig's soft reset
    ours = {"env_name": "Lift", "env_kwargs": {}, "stablenode": {"lift_config": {}}}
    assert lift_config_from_env_args(ours) == ({"hard_reset": False}, [])


def test_robomimic_released_env_args_are_honoured():
    fields, unhonoured = lift_config_from_env_args(released_env_args())
    assert unhonoured == []
    # robosuite hard-resets when the file does not say, as robomimic's rollouts do
    assert fields == {"control_freq": 20, "hard_reset": True, "image_size": 84}
    old = released_env_args()
    old["env_kwargs"]["controller_configs"] = ROBOSUITE_14_CONTROLLER
    old["env_kwargs"] |= {"robots": "Panda", "render_gpu_device_id": 0, "lite_physics": True}
    assert lift_config_from_env_args(old) == (fields, [])


@pytest.mark.parametrize(
    ("change", "named"),
    [
        ({"robots": ["Sawyer"]}, "robots=['Sawyer'] (only the Panda)"),
        ({"lite_physics": False}, "lite_physics=False"),
        ({"table_full_size": [1.0, 1.0, 0.05]}, "table_full_size=[1.0, 1.0, 0.05]"),
        ({"camera_names": ["frontview"]}, "camera_names=['frontview']"),
        ({"camera_heights": [84, 120], "camera_widths": [96, 120]}, "84x96 (square frames only)"),
        ({"controller_configs": {"type": "JOINT_VELOCITY"}}, "controller_configs"),
        ({"controller_configs": ROBOSUITE_14_CONTROLLER | {"kp": 300}}, "controller_configs"),
        (
            {"controller_configs": ROBOSUITE_14_CONTROLLER | {"control_delta": False}},
            "controller_configs",
        ),
    ],
)
def test_what_cannot_be_honoured_is_named(change, named):
    args = released_env_args()
    args["env_kwargs"] |= copy.deepcopy(change)
    _, unhonoured = lift_config_from_env_args(args)
    assert len(unhonoured) == 1 and named in unhonoured[0], unhonoured


def test_a_list_of_frame_sizes_is_read_for_agentview():
    args = released_env_args()
    args["env_kwargs"] |= {"camera_heights": [120, 96], "camera_widths": [120, 96]}
    args["env_kwargs"]["camera_names"] = ["robot0_eye_in_hand", "agentview"]
    fields, unhonoured = lift_config_from_env_args(args)
    assert fields["image_size"] == 96 and unhonoured == []


def test_bad_env_args_are_refused():
    with pytest.raises(ValueError, match="'PickPlace'; only 'Lift'"):
        lift_config_from_env_args({"env_name": "PickPlace", "env_kwargs": {}})
    with pytest.raises(ValueError, match="control_freq"):
        lift_config_from_env_args({"env_name": "Lift", "env_kwargs": {"control_freq": -5}})


def test_the_scene_of_a_shipped_checkpoint_and_of_robosuite_episodes():
    # our checkpoints name the default scene: the settings stay those of the records made
    # before evaluate read env_args, so those runs resume
    assert scene_of(SHIPPED) == {"x_range": [-0.03, 0.03], "y_range": [-0.02, 0.02], "horizon": 200}
    robosuite = scene_of(SHIPPED, "robosuite")
    assert robosuite == {
        "x_range": [-0.03, 0.03],
        "y_range": [-0.03, 0.03],
        "hard_reset": True,
        "horizon": 200,
    }
    assert LiftConfig(**robosuite) == LiftConfig().replace(**ROBOSUITE_EPISODES)
    assert scene_of(None, "robosuite", rect=(0.05, 0.01), horizon=50) == {
        "x_range": [-0.05, 0.05],
        "y_range": [-0.01, 0.01],
        "hard_reset": True,
        "horizon": 50,
    }


@pytest.mark.sim
def test_robosuite_episodes_draw_a_cube_size_per_trial(tmp_path, capsys):
    out = tmp_path / "eval"
    argv = ["evaluate", "--policy", "expert", "--distribution", "robosuite", "--trials", "3"]
    argv += ["--workers", "1", "--out", str(out), "--no-progress"]
    assert cli_main(argv) == 0
    records = [json.loads(line) for line in (out / "expert" / "trials.jsonl").open()]
    sizes = np.array([r["cube_size"] for r in records])
    assert np.all((0.02 <= sizes) & (sizes <= 0.022)) and len({tuple(s) for s in sizes}) == 3
    cubes = np.array([r["cube"] for r in records])
    assert np.all(np.abs(cubes[:, :2]) <= 0.03)
    assert all(r["success"] for r in records), records  # the expert lifts every size
    settings = json.loads((out / "expert" / "run.json").read_text())
    assert settings["lift_config"]["hard_reset"] is True
    assert "3/3 lifted" in capsys.readouterr().out


def test_evaluate_names_what_a_checkpoint_asks_for_and_it_cannot_honour(tmp_path, capsys):
    from stablenode_policy.checkpoint import load_checkpoint, save_checkpoint

    saved = load_checkpoint(SHIPPED, kind="lift")
    saved["env_args"] = released_env_args()
    saved["env_args"]["env_kwargs"] |= {"lite_physics": False, "horizon": 400}
    fields = {k: v for k, v in saved.items() if k not in ("format", "version", "kind")}
    path = save_checkpoint(tmp_path / "model.pt", "lift", **fields)
    scene = scene_of(path)
    (warning,) = [line for line in capsys.readouterr().err.splitlines() if "evaluate:" in line]
    assert warning.endswith("instead of: lite_physics=False")
    assert scene == {
        "x_range": [-0.03, 0.03],
        "y_range": [-0.02, 0.02],
        "hard_reset": True,  # the released file's robosuite default
        "horizon": 400,
    }
    assert scene_of(path, horizon=60)["horizon"] == 60
