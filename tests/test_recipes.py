"""Named Lift recipes: the default is the headline, a flag beside --recipe overrides one setting,
--demos defaults to every demo of the split, and no command writes into a tracked folder."""

from __future__ import annotations

import argparse
import dataclasses
import subprocess
import sys
from pathlib import Path

import pytest

from stablenode_policy.cli import COMMANDS, build_parser
from stablenode_policy.cli import main as cli_main
from stablenode_policy.lift.recipes import BASE, DEFAULT_RECIPE, LIFT_RECIPES, LiftRecipe

ROOT = Path(__file__).resolve().parents[1]
#: The flags the headline checkpoint (checkpoints/lift120_image.pt) was trained with.
HEADLINE_FLAGS = [
    "--gripper", "learned", "--context-dims", "4", "--augment", "1200",
    "--augment-rect", "0.03", "0.03", "--steps", "3000", "--lr-end", "3e-4",
]  # fmt: skip


@pytest.fixture
def captured(monkeypatch):
    """What `stablenode train` passes to train_lift_from_file, without training."""
    from stablenode_policy.datasets import training_data

    calls = []

    def fake(dataset, out, n_demos, overrides, config, **kwargs):
        kwargs.pop("command")
        calls.append({"n_demos": n_demos, "overrides": overrides, "config": config, **kwargs})
        return Path(out) / "model.pt"

    monkeypatch.setattr(training_data, "train_lift_from_file", fake)
    monkeypatch.setattr("stablenode_policy.checkpoint.load_checkpoint", lambda *a, **k: {
        "losses": [], "step": 0, "train_seconds": 0.0})  # fmt: skip
    return calls


def train(captured, *flags):
    assert cli_main(["train", "--dataset", "d.hdf5", "--out", "runs/x", *flags]) == 0
    return captured[-1]


def test_train_with_no_flags_is_the_headline_recipe(captured, capsys):
    default = train(captured)
    headline = train(captured, "--demos", "120", *HEADLINE_FLAGS)
    assert default.pop("n_demos") is None and headline.pop("n_demos") == 120
    assert default == headline  # the same call: the same checkpoint, bit for bit
    assert LIFT_RECIPES[DEFAULT_RECIPE].checkpoint == "lift120_image.pt"
    # ... and the headline checkpoint's own command line named exactly these settings.
    import torch

    saved = torch.load(ROOT / "checkpoints" / "lift120_image.pt", weights_only=True)
    for flag in ("--gripper learned", "--context-dims 4", "--augment 1200", "--steps 3000"):
        assert flag in saved["command"]


def test_a_flag_beside_a_recipe_overrides_that_setting_alone(captured):
    six = train(captured, "--recipe", "six-demo")
    assert six["n_demos"] == 6 and six["config"].steps == 6000 and six["augment"] == 1200
    assert six["overrides"]["gripper"] == "learned" and list(six["augment_rect"]) == [0.03, 0.03]
    assert six["augment_map"] == "render" and six["augment_arm"] is True
    fewer = train(captured, "--recipe", "six-demo", "--steps", "3000")
    assert fewer["config"].steps == 3000
    for call in (fewer, six):
        call["config"] = dataclasses.replace(call["config"], steps=0)
    assert fewer == six
    paper = train(captured, "--recipe", "paper")
    assert paper["overrides"]["gripper"] == "privileged" and paper["overrides"]["context_dims"] == 0
    assert paper["augment"] == 0 and paper["config"].steps == 1000


def test_every_recipe_prints_as_flags_that_parse_back_to_it(capsys):
    for name, recipe in LIFT_RECIPES.items():
        assert cli_main(["train", "--recipe", name, "--show-recipe"]) == 0
        line = capsys.readouterr().out.strip()
        assert line == f"{name}: " + " ".join(recipe.flags())
        # The printed flags under any other recipe give this recipe's settings.
        args = build_parser().parse_args(["train", "--recipe", "paper", *recipe.flags()])
        from stablenode_policy.cli.train import apply_recipe

        assert apply_recipe(args) == recipe.resolved()
    with pytest.raises(ValueError, match="unknown options"):
        LiftRecipe("bad", "", {"stepz": 3})
    assert set(BASE) >= {"gripper", "steps", "demos"}


def test_demos_defaults_to_every_demo_of_the_split(tmp_path):
    """A file whose train split holds 4 demos trains on those 4 (it used to ask for 120)."""
    import h5py
    import numpy as np
    import torch

    sys.path.insert(0, str(Path(__file__).parent))
    from test_datasets_robomimic import write_tiny

    from stablenode_policy.checkpoint import load_checkpoint

    rng = np.random.default_rng(0)
    steps = (12,) * 8
    path = write_tiny(tmp_path / "eight.hdf5", steps=steps, eef=rng.normal(0, 0.05, (12, 3)))
    with h5py.File(path, "r") as f:
        train_split = sorted(n.decode() for n in f["mask/train"][()])
    assert len(train_split) == 4
    out = tmp_path / "run"
    argv = ["train", "--dataset", str(path), "--filter-key", "train", "--out", str(out)]
    argv += ["--recipe", "paper", "--steps", "1", "--samples", "8", "--rect", "0.03", "0.02"]
    assert cli_main([*argv, "--no-progress", "--threads", "1"]) == 0
    ckpt = load_checkpoint(out / "model.pt", kind="lift")
    assert sorted(ckpt["dataset"]["names"]) == train_split and ckpt["dataset"]["demos"] == 4
    torch.set_num_threads(torch.get_num_threads())


def _out_defaults(parser: argparse.ArgumentParser, prefix: str = "") -> dict[str, object]:
    found = {}
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                found |= _out_defaults(sub, f"{prefix}{name} ")
        elif isinstance(action.default, Path) or action.dest in ("out", "records"):
            found[f"{prefix}{action.dest}"] = action.default
    return found


def test_no_command_writes_into_a_tracked_folder_by_default():
    defaults = _out_defaults(build_parser())
    assert set(COMMANDS) <= {key.split()[0] for key in defaults} | {"verify"}
    tracked = subprocess.run(
        ["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True
    ).stdout.split()
    tracked_dirs = {str(Path(f).parent) for f in tracked} | set(tracked)
    for key, value in defaults.items():
        if value is None or key.endswith("dataset") or key.endswith("checkpoint"):
            continue  # inputs, read not written
        path = Path(value)
        assert path.parts[0] == "runs", f"{key} defaults to {value}"
        assert str(path) not in tracked_dirs, f"{key} defaults to the tracked {value}"
