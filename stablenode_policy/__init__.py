"""stablenode-policy: provably stable motion generators learned with Stable Neural ODEs.

The library modules here hold the math and the learning and never import a simulator;
``stablenode_policy.envs``, ``.datasets`` and ``.eval`` build on them.
"""

from __future__ import annotations

from .constraints import RegionLyapunov
from .dynamics import DynamicsTerms, StableDynamics
from .encoders import ConvEncoder, images_to_tensor
from .flows import AffineCoupling, CouplingFlow, mlp_conditioner
from .losses import (
    average_hausdorff,
    initial_point_loss,
    mse_trajectory_loss,
    trajectory_loss,
)
from .lyapunov import (
    ConvexLyapunov,
    Lyapunov,
    ProductLyapunov,
    SigmoidBlendLyapunov,
)
from .model import SolverConfig, StableNODE
from .nets import ICNN, MLP

__version__ = "0.1.0"

__all__ = [
    "ICNN",
    "MLP",
    "AffineCoupling",
    "ConvEncoder",
    "ConvexLyapunov",
    "CouplingFlow",
    "DynamicsTerms",
    "Lyapunov",
    "ProductLyapunov",
    "RegionLyapunov",
    "SigmoidBlendLyapunov",
    "SolverConfig",
    "StableDynamics",
    "StableNODE",
    "average_hausdorff",
    "images_to_tensor",
    "initial_point_loss",
    "mlp_conditioner",
    "mse_trajectory_loss",
    "trajectory_loss",
]


def _register_envs() -> None:
    # The entry point is a string, so registering imports no simulator; gymnasium imports
    # stablenode_policy.envs.lift only when the env is made.
    from gymnasium.envs.registration import register, registry

    if "StableNODE/Lift-v0" not in registry:
        register(
            id="StableNODE/Lift-v0",
            entry_point="stablenode_policy.envs.lift:LiftEnv",
            max_episode_steps=200,  # LiftConfig().horizon (tests/test_envs.py checks they agree)
        )


_register_envs()
