"""The success-against-training-cost curve: which checkpoints of a peer's run it evaluates, what
a StableNODE checkpoint's training cost is, and the records and figure it writes."""

from __future__ import annotations

import json

import pytest

from stablenode_policy.cli import main as cli_main
from stablenode_policy.eval.peers import curve as peer_curve


def fake_run(root, cpu_seconds):
    run = root / "bc_rnn_image"
    (run / "models").mkdir(parents=True)
    meta = {"kind": "image", "backbone": "ShallowConv"}
    (run / "meta.json").write_text(json.dumps(meta))
    for i, cpu in enumerate(cpu_seconds):
        stem = f"model_step_{1000 * (i + 1):07d}"
        (run / "models" / f"{stem}.pth").write_bytes(b"weights")
        (run / "models" / f"{stem}.json").write_text(
            json.dumps({"step": 1000 * (i + 1), "cpu_s": cpu, **meta})
        )
    return run


def test_it_picks_the_first_checkpoint_after_each_cpu_hour_and_the_last(tmp_path):
    run = fake_run(tmp_path, [1700, 3500, 3700, 5300, 7300, 8000, 12000])
    picked = [meta["cpu_s"] for _, meta in peer_curve.pick_checkpoints(run, 1.0)]
    # 3600 s -> 3700; 7200 -> 7300; 10800 -> 12000 (the last too)
    assert picked == [3700, 7300, 12000]
    picked = [meta["cpu_s"] for _, meta in peer_curve.pick_checkpoints(run, 0.5)]
    # 1800 -> 3500; 3600 -> 3700; 5400 and 7200 -> 7300 (one checkpoint serves both marks);
    # 9000 -> 12000
    assert picked == [3500, 3700, 7300, 12000]
    # a run shorter than the first mark: its last checkpoint
    assert [m["cpu_s"] for _, m in peer_curve.pick_checkpoints(run, 4.0)] == [12000]
    # a point evaluated before (then the last checkpoint) stays on the curve, in its place
    done = tmp_path / "curve" / "bc_rnn_image"
    (done / "model_step_0004000").mkdir(parents=True)
    picked = [meta["cpu_s"] for _, meta in peer_curve.pick_checkpoints(run, 1.0, done)]
    assert picked == [3700, 5300, 7300, 12000]
    with pytest.raises(ValueError, match="holds no checkpoints"):
        peer_curve.pick_checkpoints(tmp_path / "empty", 1.0)


def test_a_stablenode_checkpoint_costs_its_cpu_seconds_or_one_threads_wall_time(monkeypatch):
    saved = {}
    monkeypatch.setattr(
        "stablenode_policy.checkpoint.load_checkpoint", lambda path, kind=None: saved[str(path)]
    )
    saved["a"] = {"train_cpu_seconds": 900.0, "train_seconds": 500.0, "command": ""}
    saved["b"] = {"train_seconds": 583.0, "command": "stablenode train --threads 1 --out x"}
    saved["c"] = {"train_seconds": 505.0, "command": "stablenode train --out x"}
    saved["d"] = {"train_seconds": 505.0, "command": "stablenode train --threads 12"}
    costs = [peer_curve.stablenode_cost(name) for name in "abcd"]
    assert costs == [900.0, 583.0, None, None]


def test_the_curve_writes_its_records_table_and_figure(tmp_path, monkeypatch):
    run = fake_run(tmp_path, [1800, 3700, 7300])
    evaluated = []

    def point(out, name, checkpoint, trials, workers, task, horizon, wrist=None):
        assert (task, horizon, wrist) == ("lift", None, None)
        evaluated.append(name)
        k = {"model_step_0002000": 10, "model_step_0003000": 30}.get(checkpoint.stem, 49)
        return {"checkpoint": str(checkpoint), "trials": trials, "successes": k,
                "wilson95": [k / trials - 0.1, min(1.0, k / trials + 0.1)], "errors": 0,
                "policy_ms_per_step": 150.0, "median_steps": 60.0,
                "checkpoint_mb": 50.9}  # fmt: skip

    monkeypatch.setattr(peer_curve, "_point", point)
    monkeypatch.setattr(peer_curve, "stablenode_cost", lambda path: 583.0)
    out = tmp_path / "curve"
    curve = peer_curve.training_curve(out, [run], [tmp_path / "sn" / "model.pt"], trials=50)
    assert evaluated == [
        "bc_rnn_image/model_step_0002000",
        "bc_rnn_image/model_step_0003000",
        "stablenode/sn_model",
    ]
    points = curve["peers"]["bc_rnn_image"]["points"]
    assert [(p["step"], p["cpu_s"], p["successes"]) for p in points] == [
        (2000, 3700, 10),
        (3000, 7300, 30),
    ]
    assert curve["stablenode"][0]["cpu_s"] == 583.0
    assert json.loads((out / "curve.json").read_text()) == json.loads(json.dumps(curve))
    table = (out / "curve.md").read_text()
    assert "| BC-RNN image (ShallowConv) | `model_step_0003000.pth` | 2.03 | 30/50 |" in table
    assert "| StableNODE | `model.pt` | 0.16 | 49/50 |" in table
    assert "| 60 | 150.0 | 50.9 | 0 |" in table  # median steps, ms per step, MB, errors
    assert (out / "curve.png").stat().st_size > 10_000


def test_the_command_needs_something_to_draw(capsys):
    assert cli_main(["baseline", "curve", "--out", "runs/never"]) == 2
    assert "--run or --stablenode" in capsys.readouterr().err


def test_the_cost_benchmark_reruns_the_checkpoints_own_recipe(tmp_path):
    """benchmarks/bench_training_cost.py times the command that trained a checkpoint: every
    option of that command kept, only the demos file, the folder, the steps and the threads
    replaced."""
    import importlib.util
    import shlex
    from pathlib import Path

    from stablenode_policy.checkpoint import load_checkpoint

    root = Path(__file__).resolve().parents[1]
    spec = importlib.util.spec_from_file_location(
        "bench_training_cost", root / "benchmarks" / "bench_training_cost.py"
    )
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    checkpoint = root / "checkpoints" / "lift120_image.pt"
    argv = bench.stablenode_command(checkpoint, tmp_path / "d.hdf5", tmp_path / "o", 7)
    assert argv[1:4] == ["-m", "stablenode_policy.cli", "train"]
    options = argv[4:]

    def value(args, flag):
        assert args.count(flag) == 1, f"{flag} given {args.count(flag)} times in {args}"
        return args[args.index(flag) + 1]

    assert value(options, "--dataset") == str(tmp_path / "d.hdf5")
    assert value(options, "--out") == str(tmp_path / "o")
    assert value(options, "--steps") == "7"
    assert value(options, "--threads") == "1"
    trained = shlex.split(load_checkpoint(checkpoint)["command"])[2:]

    def without_replaced(args):
        kept, i = [], 0
        while i < len(args):
            if args[i] in {"--dataset", "--out", "--steps", "--threads"}:
                i += 2
            else:
                kept, i = [*kept, args[i]], i + 1
        return kept

    assert "--augment" in trained and "--no-progress" in trained  # the recipe has options
    assert without_replaced(options) == without_replaced(trained)


def test_points_whose_weights_are_gone_are_read_back_from_their_trials(tmp_path, monkeypatch):
    run = fake_run(tmp_path, [1800, 3700, 7300])
    out = tmp_path / "curve"
    for step, successes in ((2000, 10), (3000, 30)):  # evaluated before, on another machine
        folder = out / "bc_rnn_image" / f"model_step_{step:07d}" / "checkpoint"
        folder.mkdir(parents=True)
        path = f"runs/bc_rnn_image/models/model_step_{step:07d}.pth"
        (folder / "run.json").write_text(json.dumps({"policy": "checkpoint", "checkpoint": path}))
        trials = [{"trial": i, "success": i < successes, "steps": 60 + i, "policy_ms": 150.0,
                   "error": None} for i in range(50)]  # fmt: skip
        (folder / "trials.jsonl").write_text("".join(json.dumps(t) + "\n" for t in trials))
    for stem in ("model_step_0001000", "model_step_0002000", "model_step_0003000"):
        (run / "models" / f"{stem}.pth").unlink()  # the committed records alone
    sidecar = run / "models" / "model_step_0003000.json"
    sidecar.write_text(json.dumps({**json.loads(sidecar.read_text()), "bytes": 50_900_000}))
    monkeypatch.setattr(peer_curve, "_point", lambda *a: pytest.fail("nothing to evaluate"))
    curve = peer_curve.training_curve(out, [run], trials=50)
    points = curve["peers"]["bc_rnn_image"]["points"]
    assert [(p["step"], p["successes"], p["median_steps"]) for p in points] == [
        (2000, 10, 64.5),
        (3000, 30, 74.5),
    ]
    assert points[0]["checkpoint"] == "runs/bc_rnn_image/models/model_step_0002000.pth"
    assert points[0]["checkpoint_mb"] is None and points[1]["checkpoint_mb"] == 50.9
    # drawn again over its own curve.json, a sidecar without the size: the earlier point's
    sidecar.write_text(json.dumps({"step": 3000, "cpu_s": 7300}))
    assert peer_curve.training_curve(out, [run], trials=50) == curve
    # a point with fewer trials than the curve's cannot be completed without its weights
    with pytest.raises(ValueError, match="only 50 of its 60 trials"):
        peer_curve.training_curve(out, [run], trials=60)
    # trials of another file than the sidecar names are refused
    settings = out / "bc_rnn_image" / "model_step_0003000" / "checkpoint" / "run.json"
    settings.write_text(json.dumps({"checkpoint": "x.pth", "checkpoint_sha256": "a" * 64}))
    sidecar.write_text(json.dumps({**json.loads(sidecar.read_text()), "sha256": "b" * 64}))
    with pytest.raises(ValueError, match="another file's"):
        peer_curve.training_curve(out, [run], trials=50)


def test_two_runs_of_one_folder_name_are_refused(tmp_path):
    runs = [fake_run(tmp_path / "a", [3700]), fake_run(tmp_path / "b", [3700])]
    with pytest.raises(ValueError, match="share a folder name"):
        peer_curve.training_curve(tmp_path / "curve", runs)


def test_two_runs_of_one_agent_are_told_apart_by_folder(tmp_path, monkeypatch):
    first = fake_run(tmp_path / "a", [3700])
    second = fake_run(tmp_path / "b", [3700]).rename(tmp_path / "b" / "bc_rnn_image_2")
    other = fake_run(tmp_path / "c", [3700]).rename(tmp_path / "c" / "bc_rnn_low_dim")
    meta = {"kind": "low_dim", "backbone": None}
    (other / "meta.json").write_text(json.dumps(meta))

    def point(out, name, checkpoint, *rest):
        return {"checkpoint": str(checkpoint), "trials": 50, "successes": 1,
                "wilson95": [0.0, 0.1], "errors": 0, "policy_ms_per_step": 1.0}  # fmt: skip

    monkeypatch.setattr(peer_curve, "_point", point)
    curve = peer_curve.training_curve(tmp_path / "curve", [first, second, other], trials=50)
    assert [p["label"] for p in curve["peers"].values()] == [
        "BC-RNN image (ShallowConv), bc_rnn_image",
        "BC-RNN image (ShallowConv), bc_rnn_image_2",
        "BC-RNN low-dim (object state)",
    ]
    table = (tmp_path / "curve" / "curve.md").read_text()
    assert "| BC-RNN image (ShallowConv), bc_rnn_image_2 | `model_step_0001000.pth` |" in table


def test_a_wrist_corrector_is_evaluated_with_the_plans_and_adds_its_cost(tmp_path, monkeypatch):
    from stablenode_policy.lift.wrist import WristCorrector, save_wrist

    wrist = tmp_path / "wrist.pt"
    save_wrist(
        wrist, WristCorrector(), metrics={"train_cpu_seconds": 265.0, "views_cpu_seconds": 900.0}
    )
    assert peer_curve.wrist_cost(wrist) == 1165.0
    older = tmp_path / "older.pt"  # made before its views' cost was recorded
    save_wrist(older, WristCorrector(), metrics={"train_cpu_seconds": 265.0})
    assert peer_curve.wrist_cost(older) is None
    evaluated = []

    def point(out, name, checkpoint, trials, workers, task, horizon, wrist=None):
        evaluated.append((name, task, wrist))
        return {"checkpoint": str(checkpoint), "trials": trials, "successes": 48,
                "wilson95": [0.86, 0.99], "errors": 0, "policy_ms_per_step": 1.0,
                "median_steps": 211.0, "checkpoint_mb": 1.6}  # fmt: skip

    monkeypatch.setattr(peer_curve, "_point", point)
    monkeypatch.setattr(peer_curve, "stablenode_cost", lambda path: 1000.0)
    plan = tmp_path / "sn" / "model.pt"
    curve = peer_curve.training_curve(tmp_path / "c", [], [plan], task="square", wrist=wrist)
    # its own records folder, beside the plan's alone
    assert evaluated == [("stablenode/sn_model+wrist", "square", wrist)]
    assert curve["stablenode"][0]["cpu_s"] == 2165.0
    assert curve["stablenode"][0]["wrist"] == str(wrist)
    curve = peer_curve.training_curve(tmp_path / "c", [], [plan], task="square", wrist=older)
    assert curve["stablenode"][0]["cpu_s"] is None  # an unknown cost is left off the figure
    with pytest.raises(ValueError, match="corrects StableNODE"):
        peer_curve.training_curve(tmp_path / "c", [], [], task="square", wrist=wrist)
