"""A trained Lift StableNODE behind robomimic's rollout interface.

robomimic's rollout loop (``robomimic.utils.train_utils.run_rollout``) calls
``policy.start_episode()`` once per episode and ``policy(ob=obs, goal=None)`` every step, with
the observations its ``EnvRobosuite`` makes: image keys upright and processed by
``ObsUtils.process_obs`` (float CHW in ``[0, 1]``), the cube's state under ``object`` (its
position first, then its quaternion and the gripper-to-cube vector) and the robot's own keys
(``robot0_eef_pos``, ``robot0_eef_quat``, ...) as robosuite gives them.
:class:`RobomimicPolicy` takes those observations as they come and returns the OSC_POSE action
of :class:`~.policy.StableNODEPolicy`:

.. code-block:: python

    policy = RobomimicPolicy.load("checkpoints/lift120.pt")
    run_rollout(policy=policy, env=env, horizon=200)       # robomimic's loop

Images may also be HWC uint8 (robomimic's raw observations, our datasets), with or without a
leading batch dimension of one; NumPy arrays or torch tensors. ``cube_pos`` is read where
present, else the first three numbers of ``object``. Nothing here imports robomimic.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from .policy import StableNODEPolicy

__all__ = ["RobomimicPolicy", "from_robomimic_image", "from_robomimic_obs"]


def _array(value: Any) -> np.ndarray:
    if hasattr(value, "detach"):  # a torch tensor
        value = value.detach().cpu().numpy()
    return np.asarray(value)


def from_robomimic_image(image: Any, key: str = "image") -> np.ndarray:
    """An upright HWC uint8 frame from robomimic's float CHW in ``[0, 1]`` (its processed
    observations; converted back exactly, as robomimic divides uint8 by 255) or from HWC uint8;
    a leading batch dimension of one is dropped."""
    x = _array(image)
    if x.ndim == 4 and x.shape[0] == 1:
        x = x[0]
    if x.ndim != 3:
        raise ValueError(f"{key} must be CHW or HWC (optionally with a batch of 1), got {x.shape}")
    if x.dtype == np.uint8:
        if x.shape[-1] != 3:
            raise ValueError(f"{key}: a uint8 image must be HWC with 3 channels, got {x.shape}")
        return np.ascontiguousarray(x)
    if not np.issubdtype(x.dtype, np.floating) or x.shape[0] != 3:
        raise ValueError(
            f"{key} must be float CHW in [0, 1] with 3 channels or HWC uint8, got {x.dtype} "
            f"{x.shape}"
        )
    if not np.isfinite(x).all() or x.min() < 0.0 or x.max() > 1.0:
        raise ValueError(
            f"{key}: a float image must lie in [0, 1] (robomimic's processed frames), got "
            f"values in [{x.min():.3g}, {x.max():.3g}]"
        )
    return np.ascontiguousarray(np.round(x.transpose(1, 2, 0) * 255.0).astype(np.uint8))


def from_robomimic_obs(ob: Mapping[str, Any], image_key: str = "agentview_image") -> dict:
    """A ``StableNODE/Lift-v0`` observation from a robomimic one (see the module docstring):
    ``agentview_image`` from ``image_key``, ``cube_pos`` from ``object`` if absent, the robot's
    keys as they are (a batch dimension of one dropped)."""
    if not isinstance(ob, Mapping):
        raise TypeError(f"ob must be a dict of arrays, got {type(ob).__name__}")
    out: dict[str, Any] = {}
    for key, value in ob.items():
        if key == image_key:
            continue
        x = _array(value)
        out[key] = x[0] if x.ndim == 2 and x.shape[0] == 1 else x
    if image_key in ob:
        out["agentview_image"] = from_robomimic_image(ob[image_key], image_key)
    if "cube_pos" not in out and "object" in out:
        obj = np.asarray(out["object"], dtype=np.float64).reshape(-1)
        if obj.size < 3:
            raise ValueError(f"ob['object'] must start with the cube position, got {obj!r}")
        out["cube_pos"] = obj[:3]
    return out


class RobomimicPolicy:
    """robomimic's ``RolloutPolicy`` interface (``start_episode``, ``__call__(ob, goal)``)
    around a :class:`~.policy.StableNODEPolicy`.

    Args:
        policy: The policy to run.
        image_key: The observation key of the frame the model plans from.

    Example:
        An untrained model, fed one observation as robomimic's rollout loop makes it:

        >>> import numpy as np
        >>> from stablenode_policy import LiftModelConfig, RobomimicPolicy, StableNODEPolicy
        >>> from stablenode_policy.lift.model import OutputNormalization, build_lift_model
        >>> config, norm = LiftModelConfig(), OutputNormalization((0, 0, 0.82), 0.1, 1.0, 50.0)
        >>> policy = RobomimicPolicy(StableNODEPolicy(build_lift_model(config, norm), config, norm))
        >>> policy.start_episode()
        >>> ob = {"agentview_image": np.zeros((3, 84, 84), np.float32),  # float CHW in [0, 1]
        ...       "object": np.zeros(10), "robot0_eef_pos": np.array([0, 0, 1.0]),
        ...       "robot0_eef_quat": np.array([0, 0, 0, 1.0])}
        >>> policy(ob, goal=None).shape  # an OSC_POSE action
        (7,)
    """

    def __init__(self, policy: StableNODEPolicy, image_key: str = "agentview_image") -> None:
        if not isinstance(policy, StableNODEPolicy):
            raise TypeError(f"policy must be a StableNODEPolicy, got {type(policy).__name__}")
        self.policy, self.image_key = policy, image_key
        self._started = False

    @classmethod
    def load(
        cls, path: str | Path, image_key: str = "agentview_image", **kwargs: Any
    ) -> RobomimicPolicy:
        """From a ``stablenode train`` checkpoint; ``kwargs`` go to
        :meth:`StableNODEPolicy.load`."""
        return cls(StableNODEPolicy.load(path, **kwargs), image_key=image_key)

    def start_episode(self) -> None:
        """Forgets the plan: the next call plans from its observation's frame."""
        self.policy.reset()
        self._started = True

    def __call__(self, ob: Mapping[str, Any], goal: Any = None) -> np.ndarray:
        """The action for observation ``ob`` (robomimic's conventions), float ``(7,)``."""
        if goal is not None:
            raise ValueError("this policy is not goal-conditioned; call it with goal=None")
        if not self._started:
            raise RuntimeError("call start_episode() before the first step of an episode")
        obs = from_robomimic_obs(ob, self.image_key)
        return self.policy(obs)
