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


@pytest.fixture(autouse=True)
def _seeded():
    """Every test starts from the same random state, whatever ran before it."""
    torch.manual_seed(0)
    np.random.seed(0)  # noqa: NPY002 (the legacy global state, for code that draws from it)


def pytest_collection_modifyitems(config, items):
    """Tests that start a local Ray instance run one after another in one xdist worker
    (``make test`` runs ``pytest -n 2 --dist loadgroup``): two Ray heads on one machine contend
    for its cores and ports. Starting Ray takes seconds, so they are ``slow`` too."""
    for item in items:
        if "ray" in item.name.split("[")[0].split("_"):
            item.add_marker(pytest.mark.xdist_group("ray"))
            item.add_marker(pytest.mark.slow)
