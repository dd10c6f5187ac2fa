"""robomimic's BC-RNN as the Lift peer: wrist-camera demos, robomimic's own trainer and reader,
its checkpoints loaded by robomimic and run by `stablenode evaluate` on the real simulator."""

from __future__ import annotations

import hashlib
import json
import re
import sys

import h5py
import numpy as np
import pytest
import torch

from stablenode_policy.cli import main as cli_main
from stablenode_policy.records import read_jsonl

pytestmark = [pytest.mark.sim, pytest.mark.slow]

IMAGE_KEYS = ("agentview_image", "robot0_eye_in_hand_image")


@pytest.fixture(scope="module")
def wrist_demo(once):
    """One scripted demo with both cameras, written by the real CLI."""

    def collect(folder):
        argv = ["collect", "--demos", "1", "--wrist-camera", "--no-progress"]
        assert cli_main([*argv, "--out", str(folder / "lift_wrist.hdf5")]) == 0

    return once("lift_wrist_demo", collect) / "lift_wrist.hdf5"


@pytest.fixture(scope="module")
def image_run(wrist_demo, once):
    """BC-RNN (image) trained by robomimic's code for 4 steps, a checkpoint after each 2."""
    from stablenode_policy.baselines.bc_rnn import train_bc_rnn

    def train(folder):
        out, records = folder / "image", folder / "records"
        train_bc_rnn(wrist_demo, out, "image", steps=4, log_steps=2, save_minutes=1e-9,
                     records=records)  # fmt: skip

    return once("bc_rnn_image", train) / "image"


def test_wrist_frames_are_stored_upright_and_replay_from_the_states(wrist_demo):
    from stablenode_policy.envs.lift import LiftConfig, close_sim_env, make_lift_env, render_frame

    with h5py.File(wrist_demo, "r") as f:
        demo = f["data/demo_0"]
        env_args = json.loads(f["data"].attrs["env_args"])
        frames = {key: demo[f"obs/{key}"][()] for key in IMAGE_KEYS}
        states = demo["states"][()]
        next_wrist = demo["next_obs/robot0_eye_in_hand_image"][()]
    assert env_args["env_kwargs"]["camera_names"] == ["agentview", "robot0_eye_in_hand"]
    T = len(states)
    for key in IMAGE_KEYS:
        assert frames[key].shape == (T, 84, 84, 3) and frames[key].dtype == np.uint8
    np.testing.assert_array_equal(next_wrist[:-1], frames["robot0_eye_in_hand_image"][1:])
    # The two cameras see different things, and the wrist view changes as the hand moves.
    assert not np.array_equal(frames["agentview_image"][0], frames["robot0_eye_in_hand_image"][0])
    assert (
        np.abs(
            frames["robot0_eye_in_hand_image"][-1].astype(int)
            - frames["robot0_eye_in_hand_image"][0]
        ).mean()
        > 5
    )
    sim_env = make_lift_env(LiftConfig())
    try:
        for t in (0, T // 2):
            sim_env.sim.set_state_from_flattened(states[t])
            sim_env.sim.forward()
            frame = render_frame(sim_env, "robot0_eye_in_hand", 84)
            np.testing.assert_array_equal(frame, frames["robot0_eye_in_hand_image"][t])
        # Upright as robomimic stores frames: the raw render is bottom-up.
        raw = sim_env.sim.render(camera_name="robot0_eye_in_hand", width=84, height=84)
        np.testing.assert_array_equal(raw[::-1], frames["robot0_eye_in_hand_image"][T // 2])
    finally:
        close_sim_env(sim_env)


def test_robomimics_sequence_dataset_reads_both_cameras(wrist_demo):
    from stablenode_policy.baselines.bc_rnn import robomimic_modules

    rm = robomimic_modules()
    from robomimic.utils.dataset import SequenceDataset

    rm["ObsUtils"].initialize_obs_utils_with_obs_specs(
        {"obs": {"low_dim": ["robot0_eef_pos"], "rgb": list(IMAGE_KEYS)}}
    )
    dataset = SequenceDataset(
        hdf5_path=str(wrist_demo),
        obs_keys=("robot0_eef_pos", *IMAGE_KEYS),
        dataset_keys=("actions",),
        seq_length=10,
        hdf5_cache_mode="low_dim",
    )
    item = dataset[3]
    with h5py.File(wrist_demo, "r") as f:
        wrist = f["data/demo_0/obs/robot0_eye_in_hand_image"][3:13]
    np.testing.assert_array_equal(item["obs"]["robot0_eye_in_hand_image"], wrist)


def test_config_has_robomimics_paper_settings(wrist_demo):
    from stablenode_policy.baselines.bc_rnn import bc_rnn_config

    image = bc_rnn_config(wrist_demo, "image")
    assert image.algo.rnn.enabled and image.algo.rnn.horizon == 10 and image.train.seq_length == 10
    assert image.algo.rnn.hidden_dim == 1000 and image.train.batch_size == 16
    assert image.algo.gmm.enabled and tuple(image.algo.actor_layer_dims) == ()
    assert image.algo.optim_params.policy.learning_rate.initial == 1e-4
    rgb = image.observation.encoder.rgb
    assert rgb.core_kwargs.feature_dimension == 64 and rgb.core_kwargs.pool_kwargs.num_kp == 32
    assert rgb.obs_randomizer_class == "CropRandomizer"
    assert (rgb.obs_randomizer_kwargs.crop_height, rgb.obs_randomizer_kwargs.crop_width) == (76, 76)
    assert list(image.observation.modalities.obs.rgb) == list(IMAGE_KEYS)
    low = bc_rnn_config(wrist_demo, "low_dim")
    assert low.algo.rnn.hidden_dim == 400 and low.train.batch_size == 100
    assert "object" in low.observation.modalities.obs.low_dim
    with pytest.raises(ValueError, match="kind must be one of"):
        bc_rnn_config(wrist_demo, "pixels")


def test_checkpoints_load_through_robomimics_own_loader(image_run):
    from stablenode_policy.baselines.bc_rnn import robomimic_modules
    from stablenode_policy.records import file_sha256

    rm = robomimic_modules()
    meta = json.loads((image_run / "meta.json").read_text())
    assert meta["backbone"] == ("ResNet18Conv" if rm["torchvision"] else "ShallowConv")
    saved = sorted(image_run.glob("models/model_step_*.pth"))
    assert [p.name for p in saved] == ["model_step_0000002.pth", "model_step_0000004.pth"]
    sidecar = json.loads(saved[-1].with_suffix(".json").read_text())
    assert sidecar["step"] == 4 and sidecar["cpu_s"] > 0
    # the sidecar names the file's bytes, so its trials can be told from another file's
    assert sidecar["bytes"] == saved[-1].stat().st_size
    assert sidecar["sha256"] == file_sha256(saved[-1])
    policy, ckpt = rm["FileUtils"].policy_from_checkpoint(
        ckpt_path=str(saved[-1]), device=torch.device("cpu")
    )
    assert ckpt["algo_name"] == "bc" and ckpt["env_metadata"]["env_name"] == "Lift"
    policy.start_episode()
    ob = {
        "agentview_image": np.zeros((3, 84, 84), np.float32),
        "robot0_eye_in_hand_image": np.zeros((3, 84, 84), np.float32),
        "robot0_eef_pos": np.zeros(3),
        "robot0_eef_quat": np.array([0.0, 0.0, 0.0, 1.0]),
        "robot0_gripper_qpos": np.zeros(2),
    }
    action = policy(ob=ob)
    assert action.shape == (7,) and np.isfinite(action).all()
    log = [json.loads(line) for line in (image_run / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log] == [2, 4] and all(np.isfinite(r["loss"]) for r in log)
    # The small records travel to --records at each checkpoint; the weights do not.
    records = image_run.parent / "records"
    assert (records / "log.jsonl").read_text() == (image_run / "log.jsonl").read_text()
    assert sorted(p.name for p in (records / "models").iterdir()) == [
        "model_step_0000002.json",
        "model_step_0000004.json",
    ]


def test_records_are_the_copied_runs_alone(tmp_path):
    from stablenode_policy.baselines.bc_rnn import copy_small_records

    run, records = tmp_path / "run", tmp_path / "records"
    (run / "models").mkdir(parents=True)
    (records / "models").mkdir(parents=True)
    (run / "log.jsonl").write_text('{"step": 50}\n')
    for step in (50, 100):
        (run / "models" / f"model_step_{step:07d}.json").write_text(f'{{"step": {step}}}')
        (run / "models" / f"model_step_{step:07d}.pth").write_bytes(b"weights")
    # an earlier run's records at the same place (that run restarted from step 0)
    (records / "log.jsonl").write_text('{"step": 50}\n{"step": 6400}\n')
    (records / "models" / "model_step_0006400.json").write_text('{"step": 6400}')
    (records / "models" / "model_step_0000050.json").write_text('{"step": 50, "old": 1}')
    copy_small_records(run, records)
    assert (records / "log.jsonl").read_text() == '{"step": 50}\n'
    assert sorted(p.name for p in (records / "models").iterdir()) == [
        "model_step_0000050.json",
        "model_step_0000100.json",
    ]
    # a sidecar written without the size and digest of its weights gets them in the copy
    copied = json.loads((records / "models" / "model_step_0000050.json").read_text())
    assert copied == {"step": 50, "bytes": 7, "sha256": hashlib.sha256(b"weights").hexdigest()}


def test_a_resumed_run_ends_where_an_unbroken_one_does(wrist_demo, image_run, tmp_path, capsys):
    from stablenode_policy.baselines.bc_rnn import train_bc_rnn

    out = tmp_path / "broken"
    train_bc_rnn(wrist_demo, out, "image", steps=2, log_steps=2, save_minutes=1e-9)
    bar = re.compile(r"\d+/\d+ \[")  # tqdm's "2/2 [00:01<00:00, ...]"
    assert bar.search(capsys.readouterr().out)  # robomimic's own progress bar, on stdout
    with pytest.raises(ValueError, match="already holds a run"):
        train_bc_rnn(wrist_demo, out, "image", steps=4)
    with open(out / "log.jsonl", "a") as log:  # a line logged after the last save, then killed
        log.write(json.dumps({"step": 3, "loss": 0.0}) + "\n")
    train_bc_rnn(
        wrist_demo, out, "image", steps=4, log_steps=2, save_minutes=1e-9, resume=True,
        progress=False,
    )  # fmt: skip
    assert not bar.search(capsys.readouterr().out)  # without progress, no bar (--no-progress)
    a = torch.load(image_run / "resume.pt", weights_only=False)
    b = torch.load(out / "resume.pt", weights_only=False)
    assert a["step"] == b["step"] == 4
    # the log has each step once: what the stopped run logged after its save is dropped
    assert [r["step"] for r in read_jsonl(out / "log.jsonl")] == [2, 4]
    for key, value in a["model"].items():
        torch.testing.assert_close(b["model"][key], value, rtol=0, atol=0, msg=key)


def test_evaluate_runs_a_robomimic_checkpoint_on_seeded_trials(image_run, tmp_path, capsys):
    checkpoint = sorted(image_run.glob("models/*.pth"))[-1]
    out = tmp_path / "eval"
    argv = ["evaluate", "--checkpoint", str(checkpoint), "--policy", "checkpoint"]
    argv += ["--trials", "2", "--workers", "1", "--horizon", "12", "--out", str(out)]
    assert cli_main([*argv, "--no-progress"]) == 0
    spec = json.loads((out / "checkpoint" / "run.json").read_text())
    assert spec["agent"] == "robomimic" and spec["lift_config"]["horizon"] == 12
    # The scene is the demos' (their env_args travel in the checkpoint): the paper's rectangle.
    assert spec["lift_config"]["x_range"] == [-0.03, 0.03]
    records = [
        json.loads(x) for x in (out / "checkpoint" / "trials.jsonl").read_text().split("\n") if x
    ]
    assert [r["trial"] for r in records] == [0, 1]
    assert all(r["error"] is None and r["steps"] == 12 and r["policy_ms"] > 0 for r in records)
    # Closed loop: the hand moves as the agent acts.
    path = np.array(records[0]["executed"])
    assert path.shape == (13, 3) and np.abs(path[-1] - path[0]).max() > 1e-4
    # A StableNODE-only option is refused by name.
    assert cli_main([*argv, "--replan", "5"]) == 2
    assert "closed-loop agent" in capsys.readouterr().err


def test_the_agent_reads_what_robomimics_env_would_give(image_run):
    from stablenode_policy.envs.lift import LiftEnv
    from stablenode_policy.eval.peers.robomimic_agent import RobomimicAgent

    agent = RobomimicAgent(sorted(image_run.glob("models/*.pth"))[-1])
    env = LiftEnv(horizon=5)
    try:
        obs, _ = env.reset(seed=3)
        agent.bind(env)
        agent.reset(obs)
        ob = agent.observation()
        # Images as robomimic processes them: float CHW in [0, 1], the upright frame.
        assert ob["agentview_image"].shape == (3, 84, 84)
        np.testing.assert_allclose(
            ob["agentview_image"].transpose(1, 2, 0) * 255, obs["agentview_image"], atol=1e-3
        )
        np.testing.assert_allclose(ob["robot0_eef_pos"], obs["robot0_eef_pos"])
        torch.manual_seed(0)
        action = agent(obs)
        assert action.shape == (7,) and np.isfinite(action).all()
        # It acts with oneDNN off, for speed alone: robomimic's policy with it on, from the same
        # RNN state and observation, gives the same action.
        agent.reset(obs)
        torch.manual_seed(0)
        assert torch.backends.mkldnn.enabled  # and leaves it as it was
        direct = agent.policy(ob=agent.observation())
        np.testing.assert_allclose(action, direct, atol=1e-5)
    finally:
        env.close()


def test_the_agent_benchmark_times_both_kernels_and_they_act_alike(image_run):
    """benchmarks/bench_robomimic_agent.py: robomimic's policy with oneDNN on and off, from the
    same RNN state along a real episode, gives the same actions."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_robomimic_agent.py"
    spec = importlib.util.spec_from_file_location("bench_robomimic_agent", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    figures = bench.measure(str(sorted(image_run.glob("models/*.pth"))[-1]), steps=12)
    assert figures["largest action difference"] < 1e-5
    assert all(figures[f"{part} ms"] > 0 for part in ("observation", "env"))
    assert figures["oneDNN on / off"] > 0 and torch.backends.mkldnn.enabled


def test_missing_wrist_frames_name_the_collect_flag(tmp_path):
    from stablenode_policy.baselines.bc_rnn import train_bc_rnn

    sys.path.insert(0, str(__import__("pathlib").Path(__file__).parent))
    from test_datasets_robomimic import write_tiny

    path = write_tiny(tmp_path / "tiny.hdf5")
    with pytest.raises(ValueError, match="--wrist-camera"):
        train_bc_rnn(path, tmp_path / "run", "image", steps=1)
    with pytest.raises(ValueError, match="--cpu-hours or --steps"):
        train_bc_rnn(path, tmp_path / "run", "image")
