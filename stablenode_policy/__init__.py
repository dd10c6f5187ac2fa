"""stablenode-policy: provably stable motion generators learned with Stable Neural ODEs.

The library modules here hold the math and the learning and never import a simulator;
``stablenode_policy.envs``, ``.datasets`` and ``.eval`` build on them.
"""

from __future__ import annotations

import os


def _default_headless_gl() -> None:
    # MuJoCo reads MUJOCO_GL when it first renders; choose a headless backend before any
    # simulator import: EGL where an NVIDIA GPU is present or libOSMesa is missing, OSMesa
    # (predictable on CPU) otherwise.
    if "MUJOCO_GL" not in os.environ:
        import ctypes.util

        egl = os.path.exists("/dev/nvidiactl") or ctypes.util.find_library("OSMesa") is None
        os.environ["MUJOCO_GL"] = "egl" if egl else "osmesa"
    if "PYOPENGL_PLATFORM" not in os.environ:
        os.environ["PYOPENGL_PLATFORM"] = os.environ["MUJOCO_GL"]


_default_headless_gl()

from .constraints import RegionLyapunov  # noqa: E402
from .dynamics import DynamicsTerms, StableDynamics  # noqa: E402
from .encoders import ConvEncoder, images_to_tensor  # noqa: E402
from .flows import AffineCoupling, CouplingFlow, mlp_conditioner  # noqa: E402
from .losses import (  # noqa: E402
    average_hausdorff,
    initial_point_loss,
    mse_trajectory_loss,
    trajectory_loss,
)
from .lyapunov import (  # noqa: E402
    ConvexLyapunov,
    Lyapunov,
    ProductLyapunov,
    SigmoidBlendLyapunov,
)
from .model import SolverConfig, StableNODE  # noqa: E402
from .nets import ICNN, MLP  # noqa: E402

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
