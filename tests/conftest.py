import fcntl
import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import settings

# Every fuzzer replays: its examples are drawn from a seed fixed by the test's name (derandomize),
# or from `pytest --hypothesis-seed=N`; a failure prints the blob that reproduces it
# (@reproduce_failure) besides the falsifying example.
settings.register_profile("replayable", derandomize=True, print_blob=True)
settings.load_profile("replayable")


@pytest.fixture
def float64():
    """Run a test in float64, restoring the default dtype after it."""
    old = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(old)


@pytest.fixture(scope="session")
def once(tmp_path_factory, worker_id) -> Callable[[str, Callable[[Path], object]], Path]:
    """``once(name, make)``: the folder ``name`` that ``make(folder)`` filled, made once per
    test run and shared by the xdist workers: the first worker to ask makes it, a later one
    waits on its lock and reuses it. For costly fixtures (collected demos, trained runs) whose
    files the tests read, or write beside in folders of their own."""
    base = tmp_path_factory.getbasetemp()
    root = (base if worker_id == "master" else base.parent) / "once"  # parent: this run's
    root.mkdir(exist_ok=True)

    def get(name: str, make: Callable[[Path], object]) -> Path:
        folder, done = root / name, root / f"{name}.done"
        with open(root / f"{name}.lock", "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes
            if not done.exists():  # not made yet, or its maker failed part-way
                shutil.rmtree(folder, ignore_errors=True)
                folder.mkdir()
                make(folder)
                done.touch()
        return folder

    return get


@pytest.fixture(autouse=True)
def _seeded():
    """Every test starts from the same random state, whatever ran before it."""
    torch.manual_seed(0)
    np.random.seed(0)  # noqa: NPY002 (the legacy global state, for code that draws from it)


@pytest.fixture(scope="session")
def ray_instance():
    """One local Ray instance for the Ray tests (one xdist worker runs them all), started and
    shut down by the package's own :func:`~stablenode_policy.eval.cluster.ray_session`, as
    ``--backend ray`` starts one; the runs in the tests join it, as they join any Ray already
    initialized (starting one costs seconds)."""
    from stablenode_policy.eval.cluster import ray_session

    with ray_session(None, 2) as ray:
        yield ray


#: Costly module fixtures and the xdist group of the tests that use them: a group runs in one
#: worker, so its fixture is made once while the other worker runs other tests (rather than
#: making it a second time, or waiting on :func:`once`'s lock).
SHARED_FIXTURES = {
    "can_file": "task_demos",
    "square_file": "task_demos",
    "wrist_demo": "lift_wrist_demo",
    "image_run": "lift_wrist_demo",
    "collected": "lift_two_demos",
    "two_run": "lasa_two",
    "bench": "lasa_bench",
    "trained": "ray",  # its users join the Ray tests, one of which uses it too
    "ray_instance": "ray",
}


def pytest_collection_modifyitems(config, items):
    """Tests that start a local Ray instance run one after another in one xdist worker
    (``make test`` runs ``pytest -n 2 --dist loadgroup``): two Ray heads on one machine contend
    for its cores and ports. Starting Ray takes seconds, so they are ``slow`` too. The users of
    each of :data:`SHARED_FIXTURES` are grouped the same way."""
    for item in items:
        groups = {SHARED_FIXTURES[f] for f in item.fixturenames if f in SHARED_FIXTURES}
        if "ray" in item.name.split("[")[0].split("_"):
            groups.add("ray")
            item.add_marker(pytest.mark.slow)
        if len(groups) > 1:
            raise pytest.UsageError(f"{item.nodeid} uses fixtures of two groups: {groups}")
        if groups:
            item.add_marker(pytest.mark.xdist_group(groups.pop()))
