"""Full disks and read-only folders, simulated: a checkpoint, dataset or trial-record write that
hits ENOSPC or EROFS fails with one line and leaves the previous file intact (no temporary file
stays behind). Tests run as root here, where a chmod'ed folder would not refuse a write, so the
failures are injected where the operating system would report them."""

from __future__ import annotations

import errno
import json

import numpy as np
import pytest
from test_datasets_robomimic import write_tiny
from test_lift_model import tiny_checkpoint, train_argv, write_synthetic_file

import stablenode_policy.checkpoint as checkpoint_module
import stablenode_policy.records as records_module
from stablenode_policy.checkpoint import load_checkpoint, save_checkpoint
from stablenode_policy.cli import main as cli_main
from stablenode_policy.datasets import RobomimicWriter, load_demos
from stablenode_policy.eval.success.evaluate import evaluate, load_records

FULL = OSError(errno.ENOSPC, "No space left on device")


def read_only(path):
    return OSError(errno.EROFS, "Read-only file system", str(path))


def leftovers(folder, keep):
    return sorted(p.name for p in folder.iterdir() if p.name not in keep)


def error_line(capsys, command):
    lines = [line for line in capsys.readouterr().err.splitlines() if "error:" in line]
    assert len(lines) == 1 and lines[0].startswith(f"stablenode {command}: error: "), lines
    return lines[0]


def test_a_checkpoint_write_on_a_full_disk_keeps_the_previous_one(tmp_path, monkeypatch):
    path = tmp_path / "model.pt"
    tiny_checkpoint(path)
    before = path.read_bytes()
    real_save = checkpoint_module.torch.save

    def save_then_fill_the_disk(obj, f):
        real_save({"half": np.zeros(100)}, f)  # some bytes reach the disk, then it is full
        raise FULL

    monkeypatch.setattr(checkpoint_module.torch, "save", save_then_fill_the_disk)
    with pytest.raises(OSError, match="No space left"):
        save_checkpoint(path, "lift", model_config={}, state_dict={})
    assert path.read_bytes() == before and leftovers(tmp_path, {"model.pt"}) == []

    def refuse(*args, **kwargs):
        raise read_only(tmp_path)

    monkeypatch.setattr(checkpoint_module.tempfile, "mkstemp", refuse)
    with pytest.raises(OSError, match="Read-only"):
        save_checkpoint(path, "lift", model_config={}, state_dict={})
    assert path.read_bytes() == before


def test_train_on_a_full_disk_fails_in_one_line_and_resumes(tmp_path, monkeypatch, capsys):
    data = write_synthetic_file(tmp_path / "demos.hdf5", 4)
    out = tmp_path / "run"
    assert cli_main(train_argv(data, out, 2)) == 0
    before = (out / "model.pt").read_bytes()
    real_save = checkpoint_module.torch.save

    def full(obj, f):
        real_save({}, f)
        raise FULL

    monkeypatch.setattr(checkpoint_module.torch, "save", full)
    assert cli_main([*train_argv(data, out, 4), "--resume"]) == 2
    assert "No space left on device" in error_line(capsys, "train")
    assert (out / "model.pt").read_bytes() == before
    assert leftovers(out, {"model.pt", "metrics.jsonl", "loss.png", "tensorboard"}) == []
    monkeypatch.setattr(checkpoint_module.torch, "save", real_save)
    assert cli_main([*train_argv(data, out, 4), "--resume"]) == 0
    assert load_checkpoint(out / "model.pt")["step"] == 4


def test_a_dataset_write_on_a_full_disk_keeps_the_previous_file(tmp_path, monkeypatch):
    import h5py

    path = write_tiny(tmp_path / "demos.hdf5")
    before = path.read_bytes()
    calls = {"n": 0}
    real = h5py.Group.create_dataset

    def fills_up(self, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] > 3:
            raise FULL
        return real(self, *args, **kwargs)

    monkeypatch.setattr(h5py.Group, "create_dataset", fills_up)
    with pytest.raises(OSError, match="No space left"):
        write_tiny(path)  # the same path: the new file would replace it on close
    assert path.read_bytes() == before and leftovers(tmp_path, {"demos.hdf5"}) == []
    monkeypatch.setattr(h5py.Group, "create_dataset", real)

    def refuse(*args, **kwargs):
        raise read_only(tmp_path)

    monkeypatch.setattr("tempfile.mkstemp", refuse)
    with pytest.raises(OSError, match="Read-only"):
        RobomimicWriter(path, {"env_name": "Lift", "type": 1, "env_kwargs": {}})
    assert path.read_bytes() == before and len(load_demos(path, image_size=84)) == 2


@pytest.mark.sim
def test_trial_records_on_a_full_disk_stay_whole_and_resume(tmp_path, monkeypatch, capsys):
    out = tmp_path / "eval"
    evaluate(out, "blind", 1, progress=False)
    log = out / "blind" / "trials.jsonl"
    before = log.read_bytes()
    calls = {"n": 0}

    def fsync_fills_up(fd):
        calls["n"] += 1
        raise FULL

    monkeypatch.setattr(records_module.os, "fsync", fsync_fills_up)
    argv = ["evaluate", "--policy", "blind", "--trials", "2", "--workers", "1"]
    argv += ["--out", str(out), "--no-progress"]
    assert cli_main(argv) == 2
    assert "No space left on device" in error_line(capsys, "evaluate")
    records = load_records(log)
    assert log.read_bytes().startswith(before) and [r["trial"] for r in records[:1]] == [0]
    assert all(json.loads(line) for line in log.read_text().splitlines())
    monkeypatch.undo()
    assert cli_main(argv) == 0
    assert sorted(r["trial"] for r in load_records(log)) == [0, 1]


def test_a_dataset_that_cannot_reach_the_disk_is_never_renamed_into_place(tmp_path, monkeypatch):
    import os

    path = write_tiny(tmp_path / "demos.hdf5")
    before = path.read_bytes()

    def full(fd):
        raise FULL

    monkeypatch.setattr(os, "fsync", full)  # delayed allocation: the disk fills at the flush
    with pytest.raises(OSError, match="No space left"):
        write_tiny(path)
    assert path.read_bytes() == before and leftovers(tmp_path, {"demos.hdf5"}) == []
