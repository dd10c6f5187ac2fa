"""A robomimic checkpoint (any algorithm robomimic saved) as a closed-loop policy in our envs
(Lift, Can, Square).

robomimic's ``FileUtils.policy_from_checkpoint`` rebuilds the agent and wraps it in its
``RolloutPolicy``; :class:`RobomimicAgent` feeds it, at every control step, the observations
robomimic's own ``EnvRobosuite`` would make from the same simulator: each image key rendered
live from its camera (``agentview_image`` from ``agentview``, ``robot0_eye_in_hand_image`` from
the wrist camera), upright, at the checkpoint's frame size, and processed by robomimic's
``ObsUtils.process_obs``; ``object`` from robosuite's ``object-state``; every other key as
robosuite gives it. Its actions are the controller's 7-D OSC_POSE deltas, executed by the env
the demos were recorded in (the checkpoint carries the dataset's ``env_args``).

robomimic 0.3.0's own env wrapper imports ``mujoco_py`` at module level and cannot run beside
robosuite 1.5, so this class is its stand-in on the observation side; the agent, its
preprocessing and its action are robomimic's.

The agent acts with torch's oneDNN kernels off: for one observation at a time (a batch of one,
one time step) oneDNN's LSTM costs several times torch's own (BC-RNN image: 87 ms against 13 ms
of CPU per step here, the same action), while in training, on batches, oneDNN is the faster, so
training keeps it.

Example::

    agent = RobomimicAgent("runs/bc_rnn_image/models/model_step_0004000.pth")
    env = LiftEnv(**agent.lift_config)
    obs, _ = env.reset(seed=0)
    agent.bind(env)
    agent.reset(obs)
    obs, *_ = env.step(agent(obs))
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator, Mapping
from typing import Any

import numpy as np

__all__ = ["RobomimicAgent", "is_robomimic_checkpoint", "onednn", "read_robomimic_checkpoint"]

_KEYS = ("model", "config", "algo_name", "env_metadata", "shape_metadata")


@contextlib.contextmanager
def onednn(enabled: bool) -> Iterator[None]:
    """torch's oneDNN kernels on or off inside the block, as they were after it."""
    import torch

    before = torch.backends.mkldnn.enabled
    torch.backends.mkldnn.enabled = enabled
    try:
        yield
    finally:
        torch.backends.mkldnn.enabled = before


def read_robomimic_checkpoint(path: str | os.PathLike[str]) -> dict[str, Any] | None:
    """The dict of a robomimic checkpoint (``TrainUtils.save_model``'s), or ``None`` if
    ``path`` is another kind of file. Tensors are loaded on the CPU, no code is unpickled."""
    import torch

    try:
        data = torch.load(os.fspath(path), map_location="cpu", weights_only=True)
    except Exception:
        return None
    if isinstance(data, Mapping) and all(key in data for key in _KEYS):
        return dict(data)
    return None


def is_robomimic_checkpoint(path: str | os.PathLike[str]) -> bool:
    """Whether ``path`` is a checkpoint robomimic's ``TrainUtils.save_model`` wrote."""
    return read_robomimic_checkpoint(path) is not None


class RobomimicAgent:
    """robomimic's ``RolloutPolicy`` from ``checkpoint``, fed live observations (module
    docstring).

    Args:
        checkpoint: A ``.pth`` file robomimic's ``TrainUtils.save_model`` wrote.

    Attributes:
        obs_keys: The observation keys the agent reads.
        rgb_keys: Those rendered from a camera.
        algo_name: robomimic's algorithm name (``"bc"`` for BC-RNN).
        env_args: The ``env_args`` of the dataset it was trained on.

    Example:
        A rollout needs a trained robomimic checkpoint (the module docstring shows one);
        any other file is refused:

        >>> import tempfile, torch
        >>> from stablenode_policy import RobomimicAgent
        >>> from stablenode_policy.eval.peers.robomimic_agent import is_robomimic_checkpoint
        >>> tmp = tempfile.NamedTemporaryFile(suffix=".pt")
        >>> torch.save({"state_dict": {}}, tmp.name)  # a torch file, not one robomimic wrote
        >>> is_robomimic_checkpoint(tmp.name)
        False
        >>> RobomimicAgent(tmp.name)
        Traceback (most recent call last):
        ValueError: ...: not a robomimic checkpoint
        >>> tmp.close()
    """

    def __init__(self, checkpoint: str | os.PathLike[str]) -> None:
        import torch

        from stablenode_policy.baselines.bc_rnn import robomimic_modules

        data = read_robomimic_checkpoint(checkpoint)
        if data is None:
            raise ValueError(f"{checkpoint}: not a robomimic checkpoint")
        rm = robomimic_modules()
        self._ObsUtils = rm["ObsUtils"]
        self.policy, _ = rm["FileUtils"].policy_from_checkpoint(
            ckpt_dict=data, device=torch.device("cpu")
        )
        shapes = data["shape_metadata"]["all_shapes"]
        self.obs_keys = list(data["shape_metadata"]["all_obs_keys"])
        self.rgb_keys = [
            k
            for k in self.obs_keys
            if self._ObsUtils.key_is_obs_modality(key=k, obs_modality="rgb")
        ]
        for key in self.rgb_keys:
            if not key.endswith("_image"):
                raise ValueError(f"{checkpoint}: image key {key!r} names no camera (CAMERA_image)")
        self.sizes = {key: int(shapes[key][-1]) for key in self.rgb_keys}  # CHW
        self.algo_name = data["algo_name"]
        self.env_args = data["env_metadata"]
        self.env: Any = None
        self.last_plan: np.ndarray | None = None  # closed loop: no plan to draw

    def bind(self, env: Any) -> None:
        """Reads live observations from ``env`` (a :class:`~stablenode_policy.envs.LiftEnv` or
        a task's :class:`~stablenode_policy.envs.tasks.TaskEnv`)."""
        self.env = env

    def observation(self) -> dict[str, np.ndarray]:
        """The observation robomimic's ``EnvRobosuite`` gives for the env's current state."""
        from stablenode_policy.envs.lift import render_frame

        if self.env is None:
            raise RuntimeError("RobomimicAgent.bind(env) first: it renders its own frames")
        sim_env = self.env.sim_env
        raw = sim_env._get_observations(force_update=True)
        ob: dict[str, np.ndarray] = {}
        for key in self.obs_keys:
            if key in self.sizes:
                frame = render_frame(sim_env, key.removesuffix("_image"), self.sizes[key])
                ob[key] = self._ObsUtils.process_obs(obs=frame, obs_key=key)
            elif key == "object":
                ob[key] = np.array(raw["object-state"], dtype=np.float64)
            else:
                ob[key] = np.array(raw[key], dtype=np.float64)
        return ob

    def reset(self, obs: Mapping[str, Any] | None = None) -> None:
        """Starts an episode (the RNN's state is cleared)."""
        self.policy.start_episode()

    def __call__(self, obs: Mapping[str, Any] | None = None) -> np.ndarray:
        """The action for the env's current state, float64 ``(7,)``; ``obs`` is not read (the
        agent renders what it needs)."""
        ob = self.observation()
        with onednn(False):  # the module docstring says why
            action = self.policy(ob=ob)
        return np.asarray(action, dtype=np.float64)
