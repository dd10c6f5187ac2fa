"""The README's Gymnasium loop with the shipped image-only checkpoint, on the real simulator."""

from pathlib import Path

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")

CHECKPOINT = Path(__file__).resolve().parents[1] / "checkpoints" / "lift120_image.pt"


@pytest.mark.parametrize("seed", [0, 7])
def test_the_readme_loop_lifts_the_cube_from_pixels_alone(seed):
    import stablenode_policy  # noqa: F401  (registers StableNODE/Lift-v0)
    from stablenode_policy.lift import StableNODEPolicy

    env = gym.make("StableNODE/Lift-v0")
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
