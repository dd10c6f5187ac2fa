"""The README's Gymnasium loop with the shipped image-only checkpoint, on the real simulator."""

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")

ROOT = Path(__file__).resolve().parents[1]
CHECKPOINT = ROOT / "checkpoints" / "lift120_image.pt"


def readme_snippet() -> str:
    """The README's quick-start: its Python block that makes the env."""
    blocks = re.findall(r"```python\n(.*?)```", (ROOT / "README.md").read_text(), re.S)
    (snippet,) = [b for b in blocks if "gym.make" in b]
    return snippet


@pytest.mark.sim
@pytest.mark.slow
@pytest.mark.parametrize("where", ["root", "outside"])
def test_the_readme_snippet_as_written_lifts_the_cube_on_seed_0(where, tmp_path):
    """Run as a user runs it, from the checkout's root and from elsewhere (the checkpoint named
    by its full path there), in a fresh interpreter: no import beforehand registers the env."""
    code = readme_snippet()
    cwd = ROOT
    if where == "outside":
        code, cwd = code.replace('"checkpoints/lift120_image.pt"', repr(str(CHECKPOINT))), tmp_path
    out = subprocess.run([sys.executable, "-c", code], cwd=cwd, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.strip().splitlines()[-1] == "True"


@pytest.mark.sim
@pytest.mark.parametrize("seed", [0, 7])
def test_the_readme_loop_lifts_the_cube_from_pixels_alone(seed):
    from stablenode_policy import StableNODEPolicy

    env = gym.make("stablenode_policy.envs:StableNODE/Lift-v0")
    policy = StableNODEPolicy.load(CHECKPOINT)
    assert policy.config.gripper == "learned" and policy.config.context_dims > 0
    try:
        obs, info = env.reset(seed=seed)
        cube = obs["cube_pos"].copy()
        policy.reset()
        done, lifted = False, False
        while not done:
            seen = {k: v for k, v in obs.items() if k != "cube_pos"}  # pixels and pose only
            obs, reward, terminated, truncated, info = env.step(policy(seen))
            lifted |= bool(info["is_success"])
            done = terminated or truncated
    finally:
        env.close()
    assert lifted
    # The plan closed the gripper within grasp reach of a cube it never read.
    closes = policy.last_plan[:, 6] > 0
    closing = policy.last_plan[closes.argmax(), :3]
    assert np.linalg.norm(closing[:2] - cube[:2]) < 0.015
