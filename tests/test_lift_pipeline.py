"""The main job end to end on the real simulator, tiny: collect -> train -> evaluate -> resume,
and evaluation's fault tolerance (a trial that raises, a worker that dies, a killed run)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch
from test_datasets_robomimic import two_lift_demos

from stablenode_policy.checkpoint import load_checkpoint
from stablenode_policy.cli import main as cli_main
from stablenode_policy.eval.success.evaluate import evaluate, load_records
from stablenode_policy.eval.success.report import wilson_interval

pytestmark = pytest.mark.sim

TINY_NETS = ["--hidden", "16", "--icnn-hidden", "8", "--flow-hidden", "8"]

#: 95% Wilson intervals of k successes in 3 trials (z = 1.96), worked by hand.
WILSON95_OF_3 = {0: (0.0, 0.5615), 1: (0.0615, 0.7923), 2: (0.2077, 0.9385), 3: (0.4385, 1.0)}


@pytest.mark.parametrize(
    ("k", "n", "expected"),
    # Newcombe (1998), Stat. Med. 17:857, Table I, method 3 (Wilson score without correction)
    [(81, 263, (0.2553, 0.3662)), (15, 148, (0.0624, 0.1605)), (0, 20, (0.0, 0.1611))]
    + [(k, 3, v) for k, v in WILSON95_OF_3.items()],
)
def test_wilson_interval_matches_published_values(k, n, expected):
    assert wilson_interval(k, n) == pytest.approx(expected, abs=1e-4)
    assert wilson_interval(0, 0) == (0.0, 1.0)


@pytest.fixture(scope="module")
def trained(once):
    """Two scripted demos and a StableNODE trained on them for a few steps; the tests write
    their runs beside them, each in a folder of its own."""

    def make(root):
        data = two_lift_demos(once)  # the file test_datasets_robomimic reads (collected once)
        argv = ["train", "--dataset", str(data), "--demos", "2", "--out", str(root / "run")]
        argv += ["--recipe", "paper", "--steps", "3", "--no-progress", *TINY_NETS]
        assert cli_main(argv) == 0

    root = once("pipeline", make)
    return root, root / "run" / "model.pt"


def evaluate_argv(out, trials=3, workers=1, horizon=None):
    """``stablenode evaluate``'s arguments; ``horizon`` shortens the trials (the tiny model's
    fail, so they run to the horizon: 200 steps by default)."""
    argv = ["evaluate", "--trials", str(trials), "--workers", str(workers), "--out", str(out)]
    return [*argv, "--no-progress", *([] if horizon is None else ["--horizon", str(horizon)])]


def test_collect_train_evaluate_resume(trained, capsys):
    root, checkpoint = trained
    ckpt = load_checkpoint(checkpoint, kind="lift")
    assert ckpt["step"] == 3 and ckpt["dataset"]["demos"] == 2
    assert ckpt["env_args"]["env_name"] == "Lift"
    out = root / "eval"
    argv = [*evaluate_argv(out, horizon=100), "--checkpoint", str(checkpoint)]
    argv += ["--policy", "checkpoint,blind"]  # the blind policy lifts within 100 steps
    assert cli_main(argv) == 0
    printed = capsys.readouterr().out
    assert "| checkpoint | 3 |" in printed and "| blind | 3 |" in printed
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary) == {"checkpoint", "blind"}
    for policy in summary:
        records = load_records(out / policy / "trials.jsonl")
        assert [r["trial"] for r in records] == [0, 1, 2]
        assert all(r["error"] is None and r["steps"] >= 1 for r in records)
        assert [r["seed"] for r in records] == [0, 1, 2]
        k = sum(r["success"] for r in records)
        assert summary[policy]["successes"] == k
        assert summary[policy]["wilson95"] == pytest.approx(WILSON95_OF_3[k], abs=1e-4)
    assert (out / "success_map.png").stat().st_size > 0
    assert (out / "paths.png").stat().st_size > 0
    # the trained policy's records carry its plan and the executed path
    first = load_records(out / "checkpoint" / "trials.jsonl")[0]
    assert len(first["planned"][0]) == 3 and len(first["executed"]) == first["steps"] + 1

    # A run stopped after two trials, mid-write of the third: resuming runs only the third,
    # here planning through the compiled Euler step, which changes how fast, not what.
    log = out / "checkpoint" / "trials.jsonl"
    lines = log.read_text().splitlines()
    log.write_text("\n".join(lines[:2]) + "\n" + lines[2][:20])
    assert cli_main([*argv, "--compile"]) == 0
    records = load_records(log)
    assert [r["trial"] for r in records] == [0, 1, 2]
    before = json.loads(lines[2])
    assert records[2]["cube"] == before["cube"]  # same seed, same scene
    assert records[2]["success"] == before["success"]
    np.testing.assert_allclose(records[2]["planned"], before["planned"], atol=1e-4)
    # other settings on the same folder are refused
    assert cli_main([*argv, "--seed", "5"]) == 2
    assert "other settings" in capsys.readouterr().err

    # A checkpoint trained again at the same path is another policy: its trials do not resume.
    retrained, again = root / "retrained" / "model.pt", root / "eval_retrained"
    retrained.parent.mkdir()
    shutil.copy(checkpoint, retrained)
    shutil.copytree(out, again)  # these trials, as if run from the copy
    settings_path = again / "checkpoint" / "run.json"
    settings = json.loads(settings_path.read_text())
    assert len(settings["checkpoint_sha256"]) == 64
    settings_path.write_text(json.dumps({**settings, "checkpoint": str(retrained)}))
    argv = [*evaluate_argv(again, horizon=100), "--checkpoint", str(retrained)]
    argv += ["--policy", "checkpoint"]
    assert cli_main(argv) == 0  # the same bytes: nothing left to run
    ckpt = torch.load(retrained, weights_only=False)
    ckpt["step"] += 1
    torch.save(ckpt, retrained)
    capsys.readouterr()
    assert cli_main(argv) == 2
    assert "the checkpoint changed" in capsys.readouterr().err
    # records written before the digest was kept resume as they did
    del settings["checkpoint_sha256"]
    settings_path.write_text(json.dumps({**settings, "checkpoint": str(retrained)}))
    assert cli_main(argv) == 0
    assert load_records(again / "checkpoint" / "trials.jsonl") == records


def test_faulty_trials_are_recorded_and_the_run_goes_on(tmp_path):
    out = tmp_path / "eval"
    returned = evaluate(out, "blind", 3, progress=False, faults={0: "raise", 1: "kill"})
    records = {r["trial"]: r for r in load_records(out / "blind" / "trials.jsonl")}
    assert sorted(records) == [0, 1, 2] and [r["trial"] for r in returned] == [0, 1, 2]
    assert "injected fault" in records[0]["error"] and not records[0]["success"]
    assert records[1]["error"] == "worker exited (17)"
    assert records[2]["error"] is None
    with pytest.raises(ValueError, match="faults must map"):
        evaluate(tmp_path / "other", "blind", 1, progress=False, faults={0: "hang"})


def _without_timing(records):
    records = sorted(records, key=lambda r: r["trial"])  # in the order trials finished
    return [{k: v for k, v in r.items() if k not in ("seconds", "policy_ms")} for r in records]


def test_the_ray_backend_gives_the_same_records_and_resumes_a_local_run(trained, ray_instance):
    """A real local Ray instance (loopback, 2 CPUs) against the worker processes: the same
    trials give the same records; a run begun locally is finished on Ray without repeats,
    two trials to a task. (The blind policy on Ray: the test below.)"""
    root, checkpoint = trained
    policies = ["--checkpoint", str(checkpoint), "--policy", "checkpoint"]
    local, mixed = root / "local", root / "mixed"
    assert cli_main([*evaluate_argv(local, trials=3, workers=2, horizon=40), *policies]) == 0
    assert cli_main([*evaluate_argv(mixed, trials=1, horizon=40), *policies]) == 0
    ray_argv = [*evaluate_argv(mixed, trials=3, workers=2, horizon=40), *policies]
    ray_argv += ["--backend", "ray"]
    assert cli_main([*ray_argv, "--trials-per-task", "2"]) == 0
    want = load_records(local / "checkpoint" / "trials.jsonl")
    got = load_records(mixed / "checkpoint" / "trials.jsonl")
    assert sorted(r["trial"] for r in got) == [0, 1, 2]
    assert _without_timing(got) == _without_timing(want)


def test_the_ray_backend_records_faults_and_replaces_a_dead_actor(tmp_path, ray_instance):
    out = tmp_path / "eval"
    faults = {0: "raise", 1: "kill"}  # the kill hits mid-task
    evaluate(out, "blind", 3, progress=False, backend="ray", trials_per_task=3, faults=faults)
    records = load_records(out / "blind" / "trials.jsonl")
    assert sorted(r["trial"] for r in records) == [0, 1, 2]
    by_trial = {r["trial"]: r for r in records}
    assert "injected fault" in by_trial[0]["error"]
    assert by_trial[1]["error"].startswith("worker exited")
    assert by_trial[2]["error"] is None and by_trial[2]["steps"] > 0


def test_a_killed_evaluation_resumes_without_duplicates(tmp_path):
    out = tmp_path / "eval"
    argv = [sys.executable, "-m", "stablenode_policy.cli", *evaluate_argv(out, trials=4)]
    argv += ["--policy", "expert"]
    log = out / "expert" / "trials.jsonl"
    proc = subprocess.Popen(argv, start_new_session=True, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and len(load_records(log)) < 2:
        time.sleep(0.2)
    import psutil

    workers = psutil.Process(proc.pid).children(recursive=True)
    os.kill(proc.pid, signal.SIGKILL)  # the main process only: its workers must not linger
    proc.wait()
    _, alive = psutil.wait_procs(workers, timeout=30)
    assert not alive, f"workers outlived the killed run: {alive}"
    done = len(load_records(log))
    assert 2 <= done < 4, "the run should have been killed part-way"
    assert subprocess.run(argv, stderr=subprocess.DEVNULL).returncode == 0
    records = load_records(log)
    assert sorted(r["trial"] for r in records) == [0, 1, 2, 3]
    assert all(r["success"] for r in records)  # the expert lifts the cube


def test_video_of_a_trial(tmp_path):
    import cv2

    out = tmp_path / "eval"
    argv = [*evaluate_argv(out, trials=1), "--policy", "expert", "--video", "1"]
    assert cli_main(argv) == 0
    record = load_records(out / "expert" / "trials.jsonl")[0]
    path = out / "expert" / "videos" / record["video"]
    video = cv2.VideoCapture(str(path))
    frames = 0
    while video.read()[0]:
        frames += 1
    assert frames == record["steps"] + 1
    # H.264 in yuv420p, the form browsers play (not MPEG-4 Part 2)
    fourcc = int(video.get(cv2.CAP_PROP_FOURCC)).to_bytes(4, "little").decode()
    assert fourcc in ("avc1", "h264"), fourcc
    assert b"avc1" in path.read_bytes()[:4096]


def test_out_of_range_options_are_refused(tmp_path, capsys):
    out = tmp_path / "eval"
    for bad, message in (
        (("--trials", "0"), "argument --trials: must be a positive int, got 0"),
        (("--workers", "-1"), "argument --workers: must be a positive int, got -1"),
        (("--policy", "oracle"), "--policy must name some of"),
        (("--policy", "checkpoint"), "needs --checkpoint"),
        (("--address", "auto"), "--address only applies to --backend ray"),
        (("--backend", "ray", "--trials-per-task", "0"), "--trials-per-task must be"),
    ):
        argv = [*evaluate_argv(out), "--policy", "blind", *bad]
        assert cli_main(argv) == 2
        assert message in capsys.readouterr().err
    assert not (out / "blind" / "trials.jsonl").exists()


def test_a_killed_collect_leaves_the_previous_dataset(tmp_path):
    path = tmp_path / "demos.hdf5"
    path.write_bytes(b"the previous dataset")
    argv = [sys.executable, "-m", "stablenode_policy.cli", "collect", "--demos", "50"]
    argv += ["--out", str(path), "--force", "--no-progress"]
    proc = subprocess.Popen(argv, start_new_session=True, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not list(tmp_path.glob(".demos.hdf5.*")):
        time.sleep(0.2)
    assert list(tmp_path.glob(".demos.hdf5.*")), "collect never began its new file"
    time.sleep(2.0)  # mid-collection
    assert proc.poll() is None, "collect ended before it could be killed mid-way"
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert path.read_bytes() == b"the previous dataset"


def test_pushed_cubes_are_recorded_and_a_replanning_expert_still_lifts_them(tmp_path):
    from stablenode_policy.envs import LiftEnv

    env = LiftEnv()
    try:
        obs, _ = env.reset(seed=0)
        for _ in range(3):
            obs, *_ = env.step(np.zeros(7))
        before = obs["cube_pos"].copy()
        env.push_cube(0.02, -0.01)
        obs, *_ = env.step(np.zeros(7))
        np.testing.assert_allclose(obs["cube_pos"][:2] - before[:2], [0.02, -0.01], atol=1e-3)
        with pytest.raises(ValueError, match="off the table"):
            env.push_cube(1.0, 0.0)
    finally:
        env.close()
    out = tmp_path / "eval"
    argv = [*evaluate_argv(out, trials=2), "--policy", "expert", "--push", "10", "0.03", "0.03"]
    assert cli_main(argv) == 0
    records = load_records(out / "expert" / "trials.jsonl")
    pushes = np.array([r["push"] for r in records])
    np.testing.assert_allclose(np.linalg.norm(pushes, axis=1), 0.03, atol=1e-6)
    assert not np.allclose(pushes[0], pushes[1])  # each trial's own direction
    assert all(r["success"] for r in records)  # the expert follows the cube it reads
    assert json.loads((out / "expert" / "run.json").read_text())["push"]["step"] == 10
    assert cli_main([*evaluate_argv(out), "--policy", "blind", "--push", "1.5", "0", "1"]) == 2
