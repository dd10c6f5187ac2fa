"""The robomimic rollout adapter, driven by observations made by robomimic's own code."""

import sys
import types
from pathlib import Path

import numpy as np
import pytest
import torch

from stablenode_policy.lift.robomimic_policy import (
    RobomimicPolicy,
    from_robomimic_image,
    from_robomimic_obs,
)

CHECKPOINT = Path(__file__).resolve().parents[1] / "checkpoints" / "lift120.pt"
LOW_DIM = ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos", "object")


@pytest.fixture(scope="module")
def obs_utils():
    import robomimic.utils.obs_utils as ObsUtils

    ObsUtils.initialize_obs_utils_with_obs_specs(
        {"obs": {"low_dim": list(LOW_DIM), "rgb": ["agentview_image"]}}
    )
    return ObsUtils


def test_robomimics_processed_frame_converts_back_exactly(obs_utils):
    frame = np.random.default_rng(0).integers(0, 256, (84, 84, 3), dtype=np.uint8)
    chw = obs_utils.process_obs(obs=frame, obs_key="agentview_image")
    assert chw.shape == (3, 84, 84) and chw.dtype != np.uint8 and chw.max() <= 1.0
    np.testing.assert_array_equal(from_robomimic_image(chw), frame)
    np.testing.assert_array_equal(from_robomimic_image(torch.as_tensor(chw)[None]), frame)
    np.testing.assert_array_equal(from_robomimic_image(frame), frame)  # HWC uint8 as it is
    np.testing.assert_array_equal(from_robomimic_image(frame[None]), frame)


@pytest.mark.parametrize(
    "image, match",
    [
        (np.full((3, 84, 84), 1.5, np.float32), r"lie in \[0, 1\]"),
        (np.full((3, 84, 84), np.nan, np.float32), r"lie in \[0, 1\]"),
        (np.zeros((84, 84, 3), np.float32), "float CHW"),
        (np.zeros((3, 84, 84), np.uint8), "HWC with 3 channels"),
        (np.zeros((84, 84), np.uint8), "CHW or HWC"),
    ],
)
def test_bad_frames_are_refused(image, match):
    with pytest.raises(ValueError, match=match):
        from_robomimic_image(image)


def test_the_cube_comes_from_object_unless_cube_pos_is_given():
    obj = np.arange(10.0)
    obs = from_robomimic_obs({"object": obj[None], "robot0_eef_pos": np.ones((1, 3))})
    np.testing.assert_array_equal(obs["cube_pos"], [0.0, 1.0, 2.0])
    assert obs["robot0_eef_pos"].shape == (3,)
    obs = from_robomimic_obs({"object": obj, "cube_pos": np.full(3, 7.0)})
    np.testing.assert_array_equal(obs["cube_pos"], [7.0, 7.0, 7.0])
    with pytest.raises(ValueError, match="cube position"):
        from_robomimic_obs({"object": np.zeros(2)})
    with pytest.raises(TypeError, match="dict"):
        from_robomimic_obs([1, 2])


def test_the_rollout_interface_refuses_misuse():
    policy = RobomimicPolicy.load(CHECKPOINT)
    with pytest.raises(RuntimeError, match="start_episode"):
        policy({"agentview_image": np.zeros((84, 84, 3), np.uint8)})
    policy.start_episode()
    with pytest.raises(ValueError, match="goal-conditioned"):
        policy({"agentview_image": np.zeros((84, 84, 3), np.uint8)}, goal={"x": 1})
    with pytest.raises(TypeError, match="StableNODEPolicy"):
        RobomimicPolicy(object())


class _RobomimicView:
    """What robomimic's ``EnvRobosuite.get_observation`` reads of itself, around our env's
    robosuite instance: robosuite 1.x, frames processed."""

    _is_v1 = True
    postprocess_visual_obs = True

    def __init__(self, sim_env):
        self.env = sim_env


@pytest.mark.sim
@pytest.mark.parametrize("seed", [0, 3])
def test_robomimic_observations_drive_a_real_episode_to_success(obs_utils, seed, monkeypatch):
    # robomimic 0.3's wrapper imports mujoco_py (the binding of robosuite < 1.0) at module
    # level; get_observation does not use it, and it does not install beside mujoco 3.
    if "mujoco_py" not in sys.modules:
        monkeypatch.setitem(sys.modules, "mujoco_py", types.ModuleType("mujoco_py"))
    from robomimic.envs.env_robosuite import EnvRobosuite

    from stablenode_policy.envs.lift import LiftEnv, render_frame

    env = LiftEnv()
    try:
        env.reset(seed=seed)
        view = _RobomimicView(env.sim_env)

        def robomimic_observation():
            raw = dict(env.sim_env._get_observations(force_update=True))
            # robosuite's own camera observation is upside down; robomimic flips it back
            raw["agentview_image"] = render_frame(env.sim_env, "agentview", 84)[::-1]
            return EnvRobosuite.get_observation(view, raw)

        policy = RobomimicPolicy.load(CHECKPOINT)
        policy.start_episode()
        ob = robomimic_observation()
        assert ob["agentview_image"].shape == (3, 84, 84)  # float CHW, as robomimic feeds it
        np.testing.assert_array_equal(from_robomimic_image(ob["agentview_image"]), env.first_frame)
        action = policy(ob=ob, goal=None)
        # The same plan as from the env's own observation.
        np.testing.assert_array_equal(
            policy.policy.last_plan, policy.policy.plan(env.first_frame, full=True)[0]
        )
        success = False
        for _ in range(200):
            _, _, success, _, _ = env.step(action)
            if success:
                break
            action = policy(ob=robomimic_observation())
        assert success
    finally:
        env.close()
