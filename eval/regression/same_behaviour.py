r"""Does this tree behave as another revision does? The check behind a behaviour-preserving change.

    python eval/regression/same_behaviour.py --baseline-tree DIR [--frames 200] [--trials 4] \
        [--skip-compiled]
    python eval/regression/same_behaviour.py --baseline REV ...

Compares this tree with another one: ``--baseline-tree DIR``, a copy of it on disk (an unpacked
release, or ``git archive REV | tar -x -C DIR`` made beforehand), needs no git at run time;
``--baseline REV`` checks ``REV`` out into a temporary git worktree first. For each tree, in its
own process that imports the package from that tree alone:

1. every shipped checkpoint (``checkpoints/*.pt`` of this tree) plans waypoints on the same
   ``--frames`` first frames of Lift episodes (seeds 0, 1, ...; rendered once, by this tree),
   eagerly and through the compiled Euler step;
2. ``stablenode verify`` on ``checkpoints/lift120.pt`` (its verdict and counts);
3. a 3-step ``stablenode lasa`` pair on Angle for every method (StableNODE's default and
   ``paper`` recipes, DSD, EF): the records;
4. a ``--trials``-trial ``stablenode evaluate`` of ``checkpoints/lift120_image.pt``: the trial
   records.

Records are compared field by field with timing fields (seconds, dates, the code revision,
the command line) left out, numbers to a relative ``1e-9``; waypoints to ``--atol`` metres
(default 1e-6). Prints one line per check and exits 1 if any differs. What either tree lacks
(a command, a recipe) is reported as missing, not as a difference.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[2]
#: Record fields that differ between any two runs.
TIMING = {
    "train_seconds",
    "train_cpu_seconds",
    "policy_ms",
    "wall_seconds",
    "seconds",
    "revision",
    "argv",
    "date",
    "started",
    "finished",
    "time",
    "plan_ms",
    "elapsed",
    "elapsed_s",
    "duration_s",
    "worker",
    "pid",
    "host",
    "certificate_seconds",
    "started_at",
    "finished_at",
}
LASA_RUNS = (
    ("stablenode", "default"),
    ("stablenode", "paper"),
    ("dsd", "default"),
    ("ef", "default"),
)


def use_tree(tree: Path) -> None:
    """Import ``stablenode_policy`` (and the packages it maps, per the tree's
    ``pyproject.toml``) from ``tree``, ahead of any installed copy: in this process, and in
    every Python process started below it (``stablenode evaluate``'s spawned workers), through
    a ``sitecustomize`` on ``PYTHONPATH`` that installs the same finder at start-up."""
    source = _SITECUSTOMIZE.format(tree=str(tree))
    exec(compile(source, "sitecustomize", "exec"), {"__name__": "sitecustomize"})
    boot = Path(tempfile.mkdtemp(prefix="same_behaviour_site_"))
    (boot / "sitecustomize.py").write_text(source)
    os.environ["PYTHONPATH"] = str(boot)


# The finder, standalone: a spawned worker must install it before importing the package.
_SITECUSTOMIZE = """
import importlib.abc, importlib.util, sys, tomllib
from pathlib import Path

_tree = Path({tree!r})
_map = tomllib.loads((_tree / "pyproject.toml").read_text())["tool"]["setuptools"]
_dirs = {{name: _tree / path for name, path in _map["package-dir"].items()}}


class _Finder(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name not in _dirs:
            return None
        return importlib.util.spec_from_file_location(
            name, _dirs[name] / "__init__.py", submodule_search_locations=[str(_dirs[name])]
        )


sys.meta_path.insert(0, _Finder())
"""


# --------------------------------------------------------------------------------------------
# One tree's fingerprint (runs in a child process)


def fingerprint(tree: Path, frames_path: Path, work: Path, trials: int, compiled: bool) -> dict:
    use_tree(tree)
    import numpy as np
    import torch

    from stablenode_policy.cli import main

    torch.set_num_threads(1)
    out: dict[str, Any] = {"lasa": {}}
    frames = np.load(frames_path)["frames"]
    try:  # the task layer's home since the restructure; stablenode_policy.policy before
        from stablenode_policy.lift.policy import StableNODEPolicy
    except ImportError:
        from stablenode_policy.policy import StableNODEPolicy

    plans = {}
    for ckpt in sorted((ROOT / "checkpoints").glob("*.pt")):
        for mode in ("eager", "compiled") if compiled else ("eager",):
            policy = StableNODEPolicy.load(ckpt, compile=mode == "compiled")
            plans[f"{ckpt.stem}/{mode}"] = np.concatenate(
                [policy.plan(frames[i : i + 50]) for i in range(0, len(frames), 50)]
            )
    np.savez(work / "waypoints.npz", **plans)

    with _quiet():
        rc = main(
            ["verify", "--checkpoint", str(ROOT / "checkpoints/lift120.pt"), "--out",
             str(work / "verify"), "--no-progress"]
        )  # fmt: skip
    out["verify"] = {"rc": rc, **json.loads((work / "verify/verify.json").read_text())}

    for method, variant in LASA_RUNS:
        key = f"{method}-{variant}"
        argv = ["lasa", "--shapes", "Angle", "--methods", method, "--steps", "3", "--out",
                str(work / "lasa" / key), "--no-progress", "--no-verify"]  # fmt: skip
        if variant != "default":
            argv += ["--variant", variant]
        with _quiet():
            try:
                rc = main(argv)
            except SystemExit as e:  # an option this tree lacks
                out["lasa"][key] = {"missing": f"exit {e.code}"}
                continue
        records = sorted((work / "lasa" / key).glob("*/Angle.seed0.json"))
        out["lasa"][key] = {"rc": rc, **json.loads(records[0].read_text())} if records else {}

    with _quiet():
        rc = main(
            ["evaluate", "--checkpoint", str(ROOT / "checkpoints/lift120_image.pt"), "--policy",
             "checkpoint", "--trials", str(trials), "--workers", "1", "--seed", "0", "--out",
             str(work / "evaluate"), "--no-progress"]
        )  # fmt: skip
    trial_files = sorted((work / "evaluate").rglob("trials.jsonl"))
    out["evaluate"] = {
        "rc": rc,
        "trials": [
            json.loads(line) for f in trial_files for line in f.read_text().splitlines() if line
        ],
    }
    return out


@contextlib.contextmanager
def _quiet():
    with open(os.devnull, "w") as null, contextlib.redirect_stdout(null):
        yield


# --------------------------------------------------------------------------------------------
# Comparison


def differences(a: Any, b: Any, path: str = "", rtol: float = 1e-9) -> list[str]:
    """Where two JSON values differ (timing fields left out), as ``path: a != b`` lines."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            if k in TIMING:
                continue
            if k not in a or k not in b:
                out.append(f"{path}/{k}: only in {'baseline' if k in a else 'this tree'}")
            else:
                out += differences(a[k], b[k], f"{path}/{k}", rtol)
        return out
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return [f"{path}: length {len(a)} != {len(b)}"]
        return [
            d
            for i, (x, y) in enumerate(zip(a, b, strict=True))
            for d in differences(x, y, f"{path}[{i}]")
        ]
    if isinstance(a, bool) or isinstance(b, bool):
        return [] if a is b else [f"{path}: {a!r} != {b!r}"]
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        if a == b or (math.isnan(a) and math.isnan(b)):
            return []
        if math.isfinite(a) and math.isfinite(b) and abs(a - b) <= rtol * max(abs(a), abs(b)):
            return []
    elif a == b:
        return []
    return [f"{path}: {a!r} != {b!r}"]


def compare(base: Path, this: Path, atol: float) -> list[tuple[str, bool, str]]:
    """``(check, same, detail)`` rows for the fingerprints in two work folders."""
    import numpy as np

    rows = []
    wa, wb = np.load(base / "waypoints.npz"), np.load(this / "waypoints.npz")
    base, this = (json.loads((d / "fingerprint.json").read_text()) for d in (base, this))
    for key in sorted(set(wa.files) | set(wb.files)):
        if key not in wa.files or key not in wb.files:
            rows.append((f"waypoints {key}", False, "missing in one tree"))
            continue
        diff = float(np.abs(wa[key] - wb[key]).max())
        rows.append((f"waypoints {key}", diff <= atol, f"max |difference| {diff:.2e} m"))
    for name in ("verify", "evaluate"):
        d = differences(base[name], this[name])
        rows.append((name, not d, "; ".join(d[:3]) or "same"))
    for key in base["lasa"]:
        a, b = base["lasa"][key], this["lasa"].get(key, {"missing": "not run"})
        if "missing" in a or "missing" in b:
            rows.append((f"lasa {key}", True, "missing in one tree, not compared"))
            continue
        d = differences(a, b)
        rows.append((f"lasa {key}", not d, "; ".join(d[:3]) or "same"))
    return rows


def render_frames(n: int, path: Path) -> None:
    """The first frames of Lift episodes with seeds ``0 .. n-1``, rendered by this tree."""
    import numpy as np

    from stablenode_policy.envs import LiftEnv

    env = LiftEnv()
    frames = [env.reset(seed=i)[0]["agentview_image"] for i in range(n)]
    env.close()
    np.savez_compressed(path, frames=np.stack(frames))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--baseline", help="git revision to compare this tree with (needs git)")
    p.add_argument("--baseline-tree", type=Path, help="a copy of the tree to compare with")
    p.add_argument("--frames", type=int, default=200, help="first frames planned on (default 200)")
    p.add_argument("--trials", type=int, default=4, help="Lift evaluation trials (default 4)")
    p.add_argument("--atol", type=float, default=1e-6, help="waypoint tolerance, m (default 1e-6)")
    p.add_argument("--skip-compiled", action="store_true", help="eager plans only")
    p.add_argument("--work", help="folder for both trees' outputs (default: a temporary one)")
    p.add_argument("--_fingerprint", nargs=2, metavar=("TREE", "WORK"), help=argparse.SUPPRESS)
    p.add_argument("--_frames_file", help=argparse.SUPPRESS)
    args = p.parse_args(argv)

    if args._fingerprint:
        tree, work = map(Path, args._fingerprint)
        fp = fingerprint(tree, Path(args._frames_file), work, args.trials, not args.skip_compiled)
        # paths inside the work folder name the tree's own subfolder: compare them relative
        (work / "fingerprint.json").write_text(json.dumps(fp).replace(str(work), "<work>"))
        return 0
    if bool(args.baseline) == bool(args.baseline_tree):
        p.error("give --baseline REV or --baseline-tree DIR")
    if args.baseline_tree and not (args.baseline_tree / "stablenode_policy").is_dir():
        p.error(f"--baseline-tree {args.baseline_tree} holds no stablenode_policy/")
    work = Path(args.work or tempfile.mkdtemp(prefix="same-behaviour-"))
    work.mkdir(parents=True, exist_ok=True)
    frames = work / "frames.npz"
    if not frames.exists():
        render_frames(args.frames, frames)
    wt = args.baseline_tree or work / "baseline-tree"
    if not wt.exists():
        subprocess.run(
            ["git", "-C", str(ROOT), "worktree", "add", "--detach", str(wt), args.baseline],
            check=True,
            capture_output=True,
        )
    try:
        for label, tree in (("baseline", wt), ("this", ROOT)):
            sub = work / label
            sub.mkdir(exist_ok=True)
            cmd = [sys.executable, __file__, "--_fingerprint", str(tree), str(sub),
                   "--_frames_file", str(frames), "--trials", str(args.trials)]  # fmt: skip
            if args.skip_compiled:
                cmd.append("--skip-compiled")
            print(f"{label}: {tree} ...", flush=True)
            subprocess.run(cmd, check=True, env={**os.environ, "PYTHONPATH": ""})
    finally:
        if not args.baseline_tree:
            subprocess.run(
                ["git", "-C", str(ROOT), "worktree", "remove", "--force", str(wt)],
                capture_output=True,
            )
    rows = compare(work / "baseline", work / "this", args.atol)
    width = max(len(r[0]) for r in rows)
    for name, same, detail in rows:
        print(f"{'same' if same else 'DIFFERENT':9s} {name:{width}s}  {detail}")
    bad = sum(not r[1] for r in rows)
    print(f"{len(rows) - bad} of {len(rows)} checks the same as {args.baseline or wt}")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
