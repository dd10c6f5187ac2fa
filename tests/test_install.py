"""What a newcomer meets first: the wheel's declared dependencies, a checkout that imports the
same package an install does, a cheap `import stablenode_policy`, and a simulator that cannot be
built named plainly (and stopping `evaluate` at its first trial)."""

from __future__ import annotations

import importlib.metadata
import json
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: mujoco releases measured with robosuite 1.5.2 (pyproject.toml says how each failed).
MUJOCO_WORKS = ("3.3.7", "3.4.0", "3.8.1", "3.9.0")
MUJOCO_FAILS = ("3.10.0", "3.11.0", "3.12.0", "3.17.0", "4.0.0")


@pytest.fixture(scope="module")
def wheel(tmp_path_factory):
    """The wheel `pip wheel .` builds (its build backend from the package index)."""
    out = tmp_path_factory.mktemp("wheel")
    # From a copy of the tracked files: setuptools writes build/ beside the sources it builds.
    source = out / "source"
    tracked = (
        subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True)
        .stdout.decode()
        .split("\0")
    )
    for name in filter(None, tracked):
        if (ROOT / name).is_file():
            (source / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / name, source / name)
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(out), str(source)],
        check=True,
        capture_output=True,
    )
    (path,) = out.glob("stablenode_policy-*.whl")
    return path


def _requirements(wheel: Path) -> list:
    from packaging.requirements import Requirement

    with zipfile.ZipFile(wheel) as z:
        name = next(n for n in z.namelist() if n.endswith(".dist-info/METADATA"))
        lines = z.read(name).decode().splitlines()
    return [
        Requirement(ln.split(":", 1)[1].strip()) for ln in lines if ln.startswith("Requires-Dist:")
    ]


@pytest.mark.slow
def test_the_wheel_admits_only_mujoco_releases_that_build_the_scene(wheel):
    reqs = {r.name.lower(): r for r in _requirements(wheel) if r.marker is None}
    mujoco = reqs["mujoco"].specifier
    assert all(mujoco.contains(v) for v in MUJOCO_WORKS), mujoco
    assert not any(mujoco.contains(v) for v in MUJOCO_FAILS), mujoco
    assert not reqs["numpy"].specifier.contains("2.0.0")
    # The installed set (the tested one, constraints.txt) meets the wheel's every requirement,
    # and robosuite's own.
    robosuite = [
        __import__("packaging.requirements").requirements.Requirement(r)
        for r in importlib.metadata.requires("robosuite") or []
    ]
    for req in [*reqs.values(), *(r for r in robosuite if r.marker is None)]:
        installed = importlib.metadata.version(req.name)
        assert req.specifier.contains(installed, prereleases=True), f"{req} vs {installed}"
    # envs/, datasets/ and eval/ travel inside the package.
    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
    for module in (
        "envs/lift.py",
        "datasets/robomimic.py",
        "eval/success/evaluate.py",
        "lift/recipes.py",
    ):
        assert f"stablenode_policy/{module}" in names, module


def test_a_checkout_on_sys_path_imports_the_same_package_an_install_does(tmp_path):
    """The source folder shadows an installed copy when run from the repository root; its
    envs/, datasets/ and eval/ live beside it, and are found there."""
    import sysconfig

    libraries = sysconfig.get_paths()["purelib"]
    code = (
        f"import sys; sys.path[:0] = [{str(ROOT)!r}]; sys.path.append({libraries!r}); "
        "import stablenode_policy.envs.lift as m, stablenode_policy.datasets.robomimic as d; "
        "import stablenode_policy.eval.success.scene as e; "
        "print(m.__file__, d.__file__, e.__file__)"
    )
    # -S: no site hooks, so no editable-install finder; only the checkout and the libraries.
    out = subprocess.run(
        [sys.executable, "-S", "-c", code], cwd=tmp_path, capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr
    files = [Path(p) for p in out.stdout.split()]
    assert files == [
        ROOT / "envs/lift.py",
        ROOT / "datasets/robomimic.py",
        ROOT / "eval/success/scene.py",
    ]


def test_importing_the_package_imports_no_simulator_no_gymnasium_no_torch():
    code = (
        "import sys, stablenode_policy as s; "
        "heavy = ('torch', 'gymnasium', 'robosuite', 'mujoco'); "
        "print(sorted(m for m in heavy if m in sys.modules)); "
        "print(sorted(s.__all__) == s.__all__ and 'StableNODEPolicy' in s.__all__)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split("\n")[:2] == ["[]", "True"]


def test_every_public_name_resolves():
    import stablenode_policy

    for name in stablenode_policy.__all__:
        assert getattr(stablenode_policy, name) is not None, name
    with pytest.raises(AttributeError, match="no attribute 'Nope'"):
        stablenode_policy.Nope  # noqa: B018


@pytest.mark.sim
@pytest.mark.parametrize("module", ["stablenode_policy", "stablenode_policy.envs"])
def test_gymnasium_makes_the_env_by_its_module_prefix_alone(module):
    # a fresh interpreter, nothing imported but gymnasium: the prefix alone registers the env,
    # and it resets, observes and truncates at the horizon asked for
    code = (
        "import gymnasium, numpy as np;"
        f"env = gymnasium.make('{module}:StableNODE/Lift-v0', horizon=3);"
        "print(type(env.unwrapped).__name__);"
        "obs, info = env.reset(seed=0);"
        "assert obs['agentview_image'].shape == (84, 84, 3) and not info['is_success'];"
        "flags = [env.step(np.zeros(7, np.float32))[3] for _ in range(3)];"
        "assert flags == [False, False, True], flags;"
        "env.close()"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().splitlines()[-1] == "LiftEnv"


@pytest.mark.sim
def test_an_unbuildable_simulator_is_named_with_the_versions(monkeypatch):
    import mujoco
    import robosuite

    from stablenode_policy.envs.lift import TESTED_SIMULATOR, LiftEnv, SimulatorBuildError

    def broken(*args, **kwargs):
        raise AssertionError  # what robosuite 1.5.2 raises with mujoco 3.12 to 3.17

    monkeypatch.setattr(robosuite, "make", broken)
    with pytest.raises(SimulatorBuildError) as info:
        LiftEnv()
    message = str(info.value)
    assert (
        f"mujoco {mujoco.__version__}" in message
        and f"robosuite {robosuite.__version__}" in message
    )
    assert TESTED_SIMULATOR["mujoco range"] in message


@pytest.mark.sim
def test_evaluate_stops_at_the_first_trial_of_an_unbuildable_simulator(tmp_path):
    from stablenode_policy.checks import SetupError
    from stablenode_policy.eval.success.evaluate import evaluate

    with pytest.raises(SetupError, match="trial 0: SimulatorBuildError: robosuite"):
        evaluate(tmp_path, "expert", 50, workers=1, progress=False, faults={0: "simulator"})
    log = tmp_path / "expert" / "trials.jsonl"
    assert not log.exists() or log.read_text() == ""  # no trial recorded as an error
    # The command line prints the one line and exits 2.
    from stablenode_policy.eval.success import evaluate as module

    assert json.loads((tmp_path / "expert" / "run.json").read_text())["policy"] == "expert"
    assert module.FAULTS[-1] == "simulator"
