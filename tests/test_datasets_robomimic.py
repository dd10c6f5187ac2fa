"""robomimic-format demonstrations: `stablenode collect` -> file -> load_demos, checked against
robomimic's own SequenceDataset reader, and the loader's errors on bad files."""

from __future__ import annotations

import json
import shutil

import h5py
import numpy as np
import pytest

from stablenode_policy.cli import main as cli_main
from stablenode_policy.datasets import DemoFileError, RobomimicWriter, load_demos
from stablenode_policy.records import file_sha256

LOW_DIM = ("object", "robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos")


def two_lift_demos(once):
    """Two scripted demos written by the real CLI (about 15 s: every step is rendered), made
    once per test run: this module's fixture and the pipeline tests' ``trained`` read them."""

    def collect(folder):
        argv = ["collect", "--demos", "2", "--out", str(folder / "lift_two.hdf5"), "--seed", "0"]
        assert cli_main([*argv, "--valid-fraction", "0.5", "--no-progress"]) == 0

    path = once("lift_two_demos", collect) / "lift_two.hdf5"
    assert path.exists()
    return path


@pytest.fixture(scope="module")
def collected(once):
    return two_lift_demos(once)


def write_tiny(path, *, image_size=84, steps=(3, 2), eef=None):
    """A small synthetic file through the real writer (no simulator)."""
    env_args = {"env_name": "Lift", "type": 1, "env_kwargs": {}}
    with RobomimicWriter(path, env_args) as writer:
        for i, T in enumerate(steps):
            images = np.full((T, image_size, image_size, 3), 10 * i, np.uint8)
            pos = np.arange(3 * T, dtype=float).reshape(T, 3) if eef is None else eef
            actions = np.zeros((T, 7))
            actions[:, 6] = np.linspace(-1, 1, T) if T else []
            obs = {"agentview_image": images, "robot0_eef_pos": pos}
            writer.add_demo(
                actions=actions,
                states=np.zeros((T, 5)),
                rewards=np.zeros(T),
                dones=np.zeros(T),
                obs=obs,
                next_obs=obs,
                model_file="<mujoco/>",
            )
        writer.close(valid_fraction=0.5)
    return path


# ---------------------------------------------------------------------------------------------
# The collected file


@pytest.mark.sim
def test_collect_writes_robomimics_schema(collected):
    with h5py.File(collected, "r") as f:
        data = f["data"]
        names = sorted(data.keys())
        assert names == ["demo_0", "demo_1"]
        total = 0
        for name in names:
            demo = data[name]
            T = int(demo.attrs["num_samples"])
            total += T
            assert 20 < T < 200
            assert demo["actions"].shape == (T, 7) and demo["actions"].dtype == np.float64
            assert np.all(np.abs(demo["actions"][()]) <= 1)
            nq_nv = demo["states"].shape[1] - 1  # [time, qpos, qvel]
            assert demo["states"].shape == (T, nq_nv + 1) and nq_nv > 20
            assert demo["rewards"].shape == (T,) and demo["rewards"][-1] == 1.0
            assert demo["dones"][()].tolist() == [0] * (T - 1) + [1]
            assert demo.attrs["model_file"].startswith("<mujoco")
            for group in ("obs", "next_obs"):
                image = demo[f"{group}/agentview_image"]
                assert image.shape == (T, 84, 84, 3) and image.dtype == np.uint8
                for key in LOW_DIM:
                    assert demo[f"{group}/{key}"].shape[0] == T
            assert demo["obs/object"].shape == (T, 10)  # cube pos, quat, gripper-to-cube
            x, y = demo["obs/object"][0, :2]  # the cube starts in the paper's rectangle
            assert -0.03 <= x <= 0.03 and -0.02 <= y <= 0.02
            # next_obs is obs shifted by one step, images included.
            for key in (*LOW_DIM, "agentview_image"):
                np.testing.assert_array_equal(demo[f"next_obs/{key}"][:-1], demo[f"obs/{key}"][1:])
            # The demo lifts the cube: its last next_obs has the cube 4+ cm above the table.
            assert demo["next_obs/object"][-1, 2] > 0.84
        assert data.attrs["total"] == total
        env_args = json.loads(data.attrs["env_args"])
        assert env_args["env_name"] == "Lift" and env_args["type"] == 1
        assert env_args["env_kwargs"]["robots"] == ["Panda"]
        assert env_args["stablenode"]["lift_config"]["x_range"] == [-0.03, 0.03]
        train = [n.decode() for n in f["mask/train"][()]]
        valid = [n.decode() for n in f["mask/valid"][()]]
        assert sorted(train + valid) == names and not set(train) & set(valid)


@pytest.mark.sim
def test_demos_record_the_whole_lift_and_stop_at_success_cuts_them(collected, tmp_path):
    # The default records until the scripted lift is complete; --stop-at-success ends at the
    # success step (as robomimic's human demos do). The steps before it are the same.
    short = tmp_path / "short.hdf5"
    argv = ["collect", "--demos", "2", "--out", str(short), "--seed", "0", "--stop-at-success"]
    assert cli_main([*argv, "--valid-fraction", "0.5", "--no-progress"]) == 0
    with h5py.File(collected, "r") as f, h5py.File(short, "r") as g:
        assert json.loads(f["data"].attrs["env_args"])["stablenode"]["through_lift"] is True
        assert json.loads(g["data"].attrs["env_args"])["stablenode"]["through_lift"] is False
        for name in ("demo_0", "demo_1"):
            full, cut = f[f"data/{name}"], g[f"data/{name}"]
            T = int(cut.attrs["num_samples"])
            # The cut demo ends at its first success step (reward 1 there only).
            assert cut["rewards"][()].tolist() == [0.0] * (T - 1) + [1.0]
            assert int(full.attrs["num_samples"]) > T + 5
            for key in ("actions", "states", "obs/robot0_eef_pos", "obs/agentview_image"):
                np.testing.assert_array_equal(full[key][:T], cut[key][()])
            # The full demo goes on up: the hand ends 4+ cm above where the cut demo ends,
            # holding the cube closed, and the cube is still lifted at its last step.
            rise = full["next_obs/robot0_eef_pos"][-1, 2] - cut["next_obs/robot0_eef_pos"][-1, 2]
            assert rise > 0.04, rise
            assert np.all(full["actions"][T:, 6] == 1.0) and full["rewards"][-1] == 1.0


@pytest.mark.sim
def test_an_interrupted_collection_resumes_to_the_same_file(
    collected, tmp_path, monkeypatch, capsys
):
    # --resume keeps the demos of a collection that stops (Ctrl-C here, as a session's end)
    # and goes on after them. Attempt i has the same seed and style for any number of
    # workers and demos are kept in attempt order, so a collection stopped in one process and
    # resumed in two writes what the one-process fixture wrote in one go: the same demos.
    from stablenode_policy.datasets import recording

    path, partial = tmp_path / "resumed.hdf5", tmp_path / ".resumed.hdf5.partial"
    argv = ["collect", "--demos", "2", "--out", str(path), "--valid-fraction", "0.5"]
    argv += ["--no-progress", "--resume", "--workers", "2"]
    real = recording.write_record

    def stops_at_the_second(w, record, attrs):
        if w.names:
            raise KeyboardInterrupt
        real(w, record, attrs)

    monkeypatch.setattr(recording, "write_record", stops_at_the_second)
    one_process = [*argv[:-1], "1"]
    assert cli_main([*one_process, "--seed", "0"]) == 130
    assert not path.exists()
    with h5py.File(partial, "r") as f:
        assert list(f["data"]) == ["demo_0"] and "mask" not in f
        first_attempt = int(f["data/demo_0"].attrs["stablenode_attempt"])
    monkeypatch.setattr(recording, "write_record", real)
    # other settings are refused, the partial file left as it was
    assert cli_main([*argv, "--seed", "1"]) == 2
    assert partial.exists() and not path.exists()
    assert cli_main([*argv, "--seed", "0"]) == 0
    assert path.exists() and not partial.exists()
    with h5py.File(collected, "r") as f, h5py.File(path, "r") as g:
        assert g["data"].attrs["env_args"] == f["data"].attrs["env_args"]
        assert int(g["data"].attrs["total"]) == int(f["data"].attrs["total"])
        assert int(g["data/demo_0"].attrs["stablenode_attempt"]) == first_attempt
        keys = ("actions", "states", "rewards", "obs/object", "obs/agentview_image")
        for name in ("demo_0", "demo_1"):
            a, b = f[f"data/{name}"], g[f"data/{name}"]
            assert a.attrs["stablenode_style"] == b.attrs["stablenode_style"]
            for key in (*keys, "obs/robot0_eef_pos"):
                np.testing.assert_array_equal(a[key][()], b[key][()])
        for key in ("train", "valid"):
            assert f[f"mask/{key}"][()].tolist() == g[f"mask/{key}"][()].tolist()
    # Run again once done, it keeps the finished file as it is (a script that collects with
    # --resume can run twice); other settings, or more demos, are refused by name.
    digest = file_sha256(path)
    capsys.readouterr()
    assert cli_main([*argv, "--seed", "0"]) == 0
    assert "kept 2 demos" in capsys.readouterr().out
    assert file_sha256(path) == digest and not partial.exists()
    assert cli_main([*argv, "--seed", "1"]) == 2
    assert "other settings" in capsys.readouterr().err
    assert cli_main([*argv[:2], "3", *argv[3:], "--seed", "0"]) == 2
    assert "2 demos, not 3" in capsys.readouterr().err
    assert cli_main([*argv, "--seed", "0", "--force"]) == 2
    assert "pass one of them" in capsys.readouterr().err
    assert file_sha256(path) == digest


def test_a_resumed_writer_drops_a_half_written_demo_and_keeps_the_rest(tmp_path):
    env_args = {"env_name": "Lift", "type": 1, "env_kwargs": {}}
    path = tmp_path / "d.hdf5"
    demo = {
        "actions": np.zeros((2, 7)),
        "states": np.zeros((2, 3)),
        "rewards": np.zeros(2),
        "dones": np.zeros(2),
        "obs": {"robot0_eef_pos": np.ones((2, 3))},
        "next_obs": {"robot0_eef_pos": np.ones((2, 3))},
        "model_file": "<mujoco/>",
    }
    with pytest.raises(KeyboardInterrupt):
        with RobomimicWriter(path, env_args, resume=True) as w:
            w.add_demo(**demo, attrs={"stablenode_attempt": 0})
            w.add_demo(**demo, attrs={"stablenode_attempt": 3})
            raise KeyboardInterrupt
    partial = tmp_path / ".d.hdf5.partial"
    with h5py.File(partial, "r+") as f:  # a third demo cut off before its num_samples
        f["data"].create_group("demo_2").create_dataset("actions", data=np.zeros((2, 7)))
    with pytest.raises(ValueError, match=r"other settings \(env_name differ\)"):
        RobomimicWriter(path, {**env_args, "env_name": "Stack"}, resume=True)
    with RobomimicWriter(path, env_args, resume=True) as w:
        assert w.names == ["demo_0", "demo_1"] and w.total == 4
        assert w.demo_attrs("demo_1")["stablenode_attempt"] == 3
        w.add_demo(**demo)
        w.close(valid_fraction=0.0)
    with h5py.File(path, "r") as f:
        assert (
            sorted(f["data"]) == ["demo_0", "demo_1", "demo_2"]
            and int(f["data"].attrs["total"]) == 6
        )
        assert (
            f["data/demo_2/actions"].shape == (2, 7)
            and "stablenode_attempt" not in f["data/demo_2"].attrs
        )
    assert not partial.exists()
    # without resume an interruption still leaves nothing behind
    with pytest.raises(KeyboardInterrupt):
        with RobomimicWriter(tmp_path / "e.hdf5", env_args) as w:
            w.add_demo(**demo)
            raise KeyboardInterrupt
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.hdf5"]


def test_a_killed_writers_demos_resume(tmp_path):
    # SIGKILL (a session's end) runs no cleanup: what a resuming writer flushed is still there
    import subprocess
    import sys

    script = """
import os, signal, numpy as np
from stablenode_policy.datasets import RobomimicWriter
demo = dict(actions=np.zeros((2, 7)), states=np.zeros((2, 3)), rewards=np.zeros(2),
            dones=np.zeros(2), obs={"robot0_eef_pos": np.ones((2, 3))},
            next_obs={"robot0_eef_pos": np.ones((2, 3))}, model_file="<mujoco/>")
w = RobomimicWriter("d.hdf5", {"env_name": "Lift", "type": 1, "env_kwargs": {}}, resume=True)
for i in range(2):
    w.add_demo(**demo, attrs={"stablenode_attempt": i})
os.kill(os.getpid(), signal.SIGKILL)
"""
    done = subprocess.run([sys.executable, "-c", script], cwd=tmp_path, check=False)
    assert done.returncode == -9 and (tmp_path / ".d.hdf5.partial").exists()
    w = RobomimicWriter(
        tmp_path / "d.hdf5", {"env_name": "Lift", "type": 1, "env_kwargs": {}}, resume=True
    )
    assert w.names == ["demo_0", "demo_1"] and w.total == 4
    assert w.close(valid_fraction=0.5) == tmp_path / "d.hdf5"
    with h5py.File(tmp_path / "d.hdf5", "r") as f:
        assert len(f["mask/train"]) == 1 and len(f["mask/valid"]) == 1


@pytest.mark.sim
def test_states_reproduce_the_stored_observations(collected):
    """robomimic re-renders datasets from `states`; they must give back our obs and frames."""
    from stablenode_policy.envs import make_lift_env, render_frame
    from stablenode_policy.envs.lift import close_sim_env

    sim_env = make_lift_env()
    try:
        with h5py.File(collected, "r") as f:
            demo = f["data/demo_1"]
            for t in (0, demo.attrs["num_samples"] // 2, demo.attrs["num_samples"] - 1):
                sim_env.sim.set_state_from_flattened(demo["states"][t])
                sim_env.sim.forward()
                eef = sim_env.sim.data.site_xpos[sim_env.robots[0].eef_site_id["right"]]
                # robosuite's lite physics reads observations after mj_step2, one 2 ms
                # substep behind the state it integrated to; exact only at reset.
                atol = 1e-9 if t == 0 else 1e-3
                np.testing.assert_allclose(eef, demo["obs/robot0_eef_pos"][t], atol=atol)
                frame = render_frame(sim_env)
                np.testing.assert_array_equal(frame, demo["obs/agentview_image"][t])
    finally:
        close_sim_env(sim_env)


@pytest.mark.sim
def test_load_demos_round_trip(collected):
    demos = load_demos(collected)
    assert demos.names == ("demo_0", "demo_1") and len(demos) == 2
    assert demos.first_frames.shape == (2, 84, 84, 3) and demos.first_frames.dtype == np.uint8
    assert demos.env_args["env_name"] == "Lift"
    with h5py.File(collected, "r") as f:
        for i, name in enumerate(demos.names):
            demo = f[f"data/{name}"]
            np.testing.assert_array_equal(demos.first_frames[i], demo["obs/agentview_image"][0])
            np.testing.assert_array_equal(demos.eef_pos[i], demo["obs/robot0_eef_pos"][()])
            np.testing.assert_array_equal(demos.gripper[i], demo["actions"][:, 6])
            assert demos.lengths[i] == demo.attrs["num_samples"]
            # Opens, then closes on the cube and stays closed.
            g = demos.gripper[i]
            assert g[0] == -1 and g[-1] == 1 and np.all(np.diff(g) >= 0)
    # The demos differ from each other (different cube, style, start pose).
    assert demos.lengths[0] != demos.lengths[1] or not np.allclose(*demos.eef_pos)
    valid = load_demos(collected, filter_key="valid")
    train = load_demos(collected, filter_key="train")
    assert len(valid) == len(train) == 1
    assert sorted(valid.names + train.names) == list(demos.names)


@pytest.mark.sim
def test_robomimics_own_reader_agrees_with_load_demos(collected):
    import robomimic.utils.obs_utils as ObsUtils
    from robomimic.utils.dataset import SequenceDataset

    ObsUtils.initialize_obs_utils_with_obs_specs(
        {"obs": {"low_dim": list(LOW_DIM), "rgb": ["agentview_image"]}}
    )
    dataset = SequenceDataset(
        hdf5_path=str(collected),
        obs_keys=(*LOW_DIM, "agentview_image"),
        dataset_keys=("actions", "rewards", "dones"),
        seq_length=10,
        hdf5_cache_mode="low_dim",
        filter_by_attribute=None,
    )
    demos = load_demos(collected)
    assert len(dataset) == int(sum(demos.lengths))  # one sequence per step
    for i in range(len(demos)):
        trajectory = dataset.get_trajectory_at_index(i)
        assert trajectory["ep"] == demos.names[i]
        np.testing.assert_allclose(trajectory["obs"]["robot0_eef_pos"], demos.eef_pos[i])
        np.testing.assert_array_equal(
            trajectory["obs"]["agentview_image"][0], demos.first_frames[i]
        )
        np.testing.assert_allclose(trajectory["actions"][:, 6], demos.gripper[i])
    # A training sample: 10 steps of images and actions, padded at the demo's end.
    item = dataset[0]
    assert item["obs"]["agentview_image"].shape == (10, 84, 84, 3)
    assert item["actions"].shape == (10, 7)
    np.testing.assert_array_equal(item["obs"]["agentview_image"][0], demos.first_frames[0])


# ---------------------------------------------------------------------------------------------
# The CLI's input checks (no simulator: they fail before a scene is built)


def test_collect_refuses_to_overwrite_and_bad_rectangles(tmp_path, capsys):
    existing = tmp_path / "there.hdf5"
    existing.write_bytes(b"keep me")
    assert cli_main(["collect", "--demos", "1", "--out", str(existing)]) == 2
    assert "exists" in capsys.readouterr().err and existing.read_bytes() == b"keep me"
    out = str(tmp_path / "new.hdf5")
    assert cli_main(["collect", "--out", out, "--rect", "0.08", "0.08", "--x-range", "0", "1"]) == 2
    assert "either --rect or --x-range" in capsys.readouterr().err
    assert cli_main(["collect", "--out", out, "--workers", "0"]) == 2
    assert "argument --workers: must be a positive int, got 0" in capsys.readouterr().err
    assert cli_main(["collect", "--out", out, "--x-range", "0.1", "-0.1"]) == 2
    assert "x_range" in capsys.readouterr().err
    assert cli_main(["collect", "--out", out, "--demos", "0"]) == 2
    assert "n_demos" in capsys.readouterr().err
    assert cli_main(["collect", "--out", out, "--valid-fraction", "1"]) == 2
    assert "valid_fraction" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == [existing]


# ---------------------------------------------------------------------------------------------
# The writer and the loader on bad files


def test_writer_leaves_no_half_file_behind(tmp_path):
    path = tmp_path / "demos.hdf5"
    path.write_bytes(b"previous")
    with pytest.raises(KeyboardInterrupt):
        with RobomimicWriter(path, {"env_name": "Lift", "type": 1, "env_kwargs": {}}) as w:
            w.add_demo(
                actions=np.zeros((2, 7)),
                states=np.zeros((2, 3)),
                rewards=np.zeros(2),
                dones=np.zeros(2),
                obs={"robot0_eef_pos": np.zeros((2, 3))},
                next_obs={"robot0_eef_pos": np.zeros((2, 3))},
                model_file="<mujoco/>",
            )
            raise KeyboardInterrupt
    assert path.read_bytes() == b"previous"
    assert [p.name for p in tmp_path.iterdir()] == ["demos.hdf5"]


def test_writer_rejects_mismatched_lengths(tmp_path):
    with RobomimicWriter(
        tmp_path / "x.hdf5", {"env_name": "Lift", "type": 1, "env_kwargs": {}}
    ) as w:
        with pytest.raises(ValueError, match=r"obs/robot0_eef_pos has 3 steps, expected T = 2"):
            w.add_demo(
                actions=np.zeros((2, 7)),
                states=np.zeros((2, 3)),
                rewards=np.zeros(2),
                dones=np.zeros(2),
                obs={"robot0_eef_pos": np.zeros((3, 3))},
                next_obs={"robot0_eef_pos": np.zeros((3, 3))},
                model_file="<mujoco/>",
            )


def test_load_demos_on_a_tiny_file_sorts_demos_numerically(tmp_path):
    path = write_tiny(tmp_path / "tiny.hdf5", steps=(3,) * 12)
    demos = load_demos(path)
    assert demos.names[:3] == ("demo_0", "demo_1", "demo_2") and demos.names[-1] == "demo_11"
    assert demos.first_frames[11, 0, 0, 0] == 110
    np.testing.assert_array_equal(demos.gripper[0], [-1, 0, 1])
    assert len(load_demos(path, max_demos=4)) == 4


def test_missing_file_names_the_file(tmp_path):
    path = tmp_path / "nowhere.hdf5"
    with pytest.raises(FileNotFoundError, match="nowhere.hdf5"):
        load_demos(path)


def test_not_an_hdf5_file(tmp_path):
    path = tmp_path / "notes.hdf5"
    path.write_text("these are not demos")
    with pytest.raises(DemoFileError, match=r"notes\.hdf5: not an HDF5 file"):
        load_demos(path)


def test_hdf5_without_data_group(tmp_path):
    path = tmp_path / "other.hdf5"
    with h5py.File(path, "w") as f:
        f.create_dataset("x", data=np.zeros(3))
    with pytest.raises(DemoFileError, match="no 'data' group"):
        load_demos(path)


def test_missing_key_names_file_demo_and_key(tmp_path):
    path = write_tiny(tmp_path / "tiny.hdf5")
    with h5py.File(path, "a") as f:
        del f["data/demo_1/obs/agentview_image"]
    with pytest.raises(DemoFileError, match=r"tiny\.hdf5: data/demo_1/obs/agentview_image"):
        load_demos(path)
    with pytest.raises(DemoFileError, match=r"data/demo_0/obs/robot0_eye_in_hand_image"):
        load_demos(path, image_key="robot0_eye_in_hand_image")
    with pytest.raises(DemoFileError, match=r"mask/test.*available: \['train', 'valid'\]"):
        load_demos(path, filter_key="test")


def test_wrong_image_size(tmp_path):
    path = write_tiny(tmp_path / "small.hdf5", image_size=64)
    with pytest.raises(DemoFileError, match=r"data/demo_0/obs/agentview_image has shape \(3, 64"):
        load_demos(path)
    assert load_demos(path, image_size=64).first_frames.shape == (2, 64, 64, 3)


def test_empty_demo(tmp_path):
    path = write_tiny(tmp_path / "empty.hdf5")
    with h5py.File(path, "a") as f:
        for key in ("obs/agentview_image", "obs/robot0_eef_pos", "actions"):
            shape = f[f"data/demo_1/{key}"].shape
            del f[f"data/demo_1/{key}"]
            f.create_dataset(f"data/demo_1/{key}", shape=(0, *shape[1:]), dtype="f8")
    with pytest.raises(DemoFileError, match=r"empty\.hdf5: data/demo_1 is empty"):
        load_demos(path)


def test_nan_demo(tmp_path):
    eef = np.zeros((3, 3))
    eef[1, 2] = np.nan
    path = write_tiny(tmp_path / "nan.hdf5", steps=(3,), eef=eef)
    with pytest.raises(DemoFileError, match=r"nan\.hdf5: data/demo_0/obs/robot0_eef_pos.*NaN"):
        load_demos(path)


@pytest.mark.sim
def test_real_copy_with_a_key_removed(collected, tmp_path):
    """The same error on a real collected file, demo_1 missing its end-effector positions."""
    path = tmp_path / "broken.hdf5"
    shutil.copy(collected, path)
    with h5py.File(path, "a") as f:
        del f["data/demo_1/obs/robot0_eef_pos"]
    with pytest.raises(DemoFileError, match=r"broken\.hdf5: data/demo_1/obs/robot0_eef_pos"):
        load_demos(path)


def test_truncated_file_and_too_short_demos_are_clear_errors(tmp_path, capsys):
    path = write_tiny(tmp_path / "tiny.hdf5", steps=(3, 2))
    truncated = tmp_path / "truncated.hdf5"
    truncated.write_bytes(path.read_bytes()[:3000])
    with pytest.raises(DemoFileError, match="truncated.hdf5"):
        load_demos(truncated)
    argv = ["train", "--dataset", str(truncated), "--demos", "1", "--out", str(tmp_path / "r")]
    assert cli_main([*argv, "--no-progress"]) == 2
    assert "truncated.hdf5" in capsys.readouterr().err
    one = write_tiny(tmp_path / "one.hdf5", steps=(1,))
    argv = ["train", "--dataset", str(one), "--demos", "1", "--out", str(tmp_path / "r")]
    argv += ["--recipe", "paper"]
    assert cli_main([*argv, "--no-progress"]) == 2
    assert ">= 2 steps" in capsys.readouterr().err


@pytest.mark.sim
def test_rendered_synthetic_lift_demos_move_the_cube_and_draw_the_arm_again(collected):
    """``--augment-map render``: the cube moved in a demo's first state and rendered where the
    calibrated camera says a cube there appears; the path keeps the demo's grasp offset from
    its cube. With ``--augment-arm`` the arm starts in a pose drawn as robosuite's reset draws
    it, and the path starts where the hand then is and rejoins the demo's bent path."""
    from stablenode_policy.datasets.augment import cube_centroid
    from stablenode_policy.datasets.augment_tasks import arm_noise, task_augment
    from stablenode_policy.envs import make_lift_env
    from stablenode_policy.envs.lift import LiftConfig, camera_projection, close_sim_env
    from stablenode_policy.lift.targets import approach_end, bend_weights

    demos = load_demos(collected)
    pos, grip = np.asarray(demos.eef_pos[0]), np.asarray(demos.gripper[0])
    with h5py.File(collected, "r") as f:
        state = f["data/demo_0/states"][0]
        cube = f["data/demo_0/obs/object"][0, :3]
    grasp, w = approach_end(grip, pos[:, 2]), bend_weights(pos, grip)
    region = ((-0.03, -0.03), (0.03, 0.03))
    project = camera_projection(LiftConfig())
    still: dict = {}
    for arm in (False, True):
        made = task_augment("lift", [state], [pos], [grip], 4, seed=0, arm=arm, region=region)
        assert made["frames"].shape == (4, 84, 84, 3)
        assert np.all(np.abs(made["objects"]) <= 0.03)
        for path, xy, hand, frame in zip(
            made["eef_pos"], made["objects"], made["hands"], made["frames"], strict=True
        ):
            np.testing.assert_allclose(path[grasp, :2] - xy, pos[grasp, :2] - cube[:2], atol=1e-9)
            np.testing.assert_allclose(path[0], hand, atol=1e-12)
            np.testing.assert_allclose(path[grasp:], pos[grasp:] + [*(xy - cube[:2]), 0])
            # the cube's pixels moved from the demo's frame as the camera moves a cube's
            moved = cube_centroid(frame) - cube_centroid(demos.first_frames[0])
            assert np.linalg.norm(moved - (project([*xy, cube[2]]) - project(cube))) < 0.5
            if arm:
                assert 0.002 < np.linalg.norm(hand - pos[0]) < 0.06
                # between start and hover the path moves from the new start to the demo's
                k = int(np.argmax(w > 0.5))
                shift = np.array([*(xy - cube[:2]), 0])
                between = pos[k] + w[k] * shift + (1 - w[k]) * (hand - pos[0])
                np.testing.assert_allclose(path[k], between, atol=1e-12)
            else:
                np.testing.assert_allclose(hand, pos[0])
        if arm:  # the redrawn arm is seen: the frames differ from the unredrawn ones
            assert not np.array_equal(made["frames"], still["frames"])
            np.testing.assert_allclose(made["objects"], still["objects"])  # same cubes
        still = made
    # the arm's draws are robosuite's: its reset pose plus noise of its magnitude
    sim_env = make_lift_env()
    try:
        robot = sim_env.robots[0]
        draws = np.array([arm_noise(sim_env, np.random.default_rng(i)) for i in range(400)])
        noise = draws - np.asarray(robot.init_qpos)
        assert robot.initialization_noise["type"] == "gaussian"
        np.testing.assert_allclose(noise.std(0), robot.initialization_noise["magnitude"], rtol=0.2)
    finally:
        close_sim_env(sim_env)


@pytest.mark.sim
def test_train_records_rendered_synthetic_demos_and_refuses_the_arm_without_them(
    collected, tmp_path, capsys
):
    from stablenode_policy.checkpoint import load_checkpoint

    tiny = ["--recipe", "paper", "--dataset", str(collected), "--steps", "1", "--samples", "8",
            "--hidden", "8", "--icnn-hidden", "8", "--flow-hidden", "8",
            "--channels", "4", "4", "4", "4", "--no-progress"]  # fmt: skip
    out = tmp_path / "render"
    argv = ["train", *tiny, "--augment", "2", "--augment-map", "render", "--augment-arm"]
    assert cli_main([*argv, "--out", str(out)]) == 0
    made = load_checkpoint(out / "model.pt", kind="lift")["dataset"]
    assert (made["augment"], made["augment_map"], made["augment_arm"]) == (2, "render", True)
    # a finished run resumes only with the same synthetic demos
    assert cli_main([*argv, "--out", str(out), "--resume"]) == 0
    assert "already trained" in capsys.readouterr().out
    assert cli_main([*argv[:-1], "--out", str(out), "--resume"]) == 2
    bad = ["train", *tiny, "--augment", "2", "--augment-arm", "--out", str(tmp_path / "bad")]
    assert cli_main(bad) == 2
    assert "--augment-arm needs --augment-map render" in capsys.readouterr().err
