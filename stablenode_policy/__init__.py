"""stablenode-policy: provably stable motion generators learned with Stable Neural ODEs.

The public API, for everything the README uses::

    from stablenode_policy import StableNODEPolicy, LiftEnv, StableNODE, ConvexLyapunov

Names are imported on first use (PEP 562), so ``import stablenode_policy`` imports neither
torch nor the simulator nor gymnasium. The library modules here hold the math and the learning
and never import a simulator; ``stablenode_policy.envs``, ``.datasets`` and ``.eval`` build on
them. Gymnasium finds the envs under ``StableNODE/``: importing ``stablenode_policy.envs``
registers them, and so does ``gymnasium.make("stablenode_policy:StableNODE/Lift-v0")``
(gymnasium imports the package named before the colon).
"""

from __future__ import annotations

import importlib
import importlib.util
import sys
from pathlib import Path
from typing import Any

__version__ = "0.1.0"

# name -> module (relative to this package) that defines it
_PUBLIC: dict[str, str] = {
    # layer 1: the paper's math
    "ICNN": ".nets",
    "MLP": ".nets",
    "AffineCoupling": ".flows",
    "CouplingFlow": ".flows",
    "mlp_conditioner": ".flows",
    "ConvEncoder": ".encoders",
    "images_to_tensor": ".encoders",
    "ConvexLyapunov": ".lyapunov",
    "Lyapunov": ".lyapunov",
    "ProductLyapunov": ".lyapunov",
    "SigmoidBlendLyapunov": ".lyapunov",
    "RegionLyapunov": ".constraints",
    "DynamicsTerms": ".dynamics",
    "StableDynamics": ".dynamics",
    "SolverConfig": ".model",
    "StableNODE": ".model",
    "average_hausdorff": ".losses",
    "initial_point_loss": ".losses",
    "mse_trajectory_loss": ".losses",
    "trajectory_loss": ".losses",
    # layer 2: the Lift task
    "StableNODEPolicy": ".lift.policy",
    "RobomimicPolicy": ".lift.robomimic_policy",
    "TrackerConfig": ".lift.tracker",
    "LiftModelConfig": ".lift.model",
    "LIFT_RECIPES": ".lift.recipes",
    # layer 3: env, data, peers (each imports its own heavy dependencies when used)
    "LiftEnv": ".envs.lift",
    "LiftConfig": ".envs.lift",
    "TaskEnv": ".envs.tasks",
    "TaskConfig": ".envs.tasks",
    "load_demos": ".datasets.robomimic",
    "RobomimicAgent": ".eval.peers.robomimic_agent",
}

__all__ = sorted(_PUBLIC)

# envs/, datasets/ and eval/ are top-level folders that install as subpackages of this one
# (pyproject's package-dir). Imported from a source checkout instead (the repository root on
# sys.path, shadowing an installed copy or none), this folder lacks them: a finder maps the three
# names onto the folders beside it, as an install does, so the checkout imports the same package.
_here = Path(__file__).resolve().parent
_MAPPED = ("envs", "datasets", "eval")


class _CheckoutFinder:
    """``stablenode_policy.{envs,datasets,eval}`` from the checkout's top-level folders."""

    @staticmethod
    def find_spec(name: str, path: Any = None, target: Any = None) -> Any:
        head, _, sub = name.partition(".")
        if head != __name__ or sub not in _MAPPED:
            return None
        init = _here.parent / sub / "__init__.py"
        return importlib.util.spec_from_file_location(
            name, init, submodule_search_locations=[str(init.parent)]
        )


if not (_here / "envs").is_dir() and (_here.parent / "envs" / "__init__.py").is_file():
    sys.meta_path.append(_CheckoutFinder())


def __getattr__(name: str) -> Any:
    module = _PUBLIC.get(name)
    if module is None:
        raise AttributeError(f"module 'stablenode_policy' has no attribute {name!r}")
    value = getattr(importlib.import_module(module, __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_PUBLIC))


# gymnasium.make("stablenode_policy:StableNODE/Lift-v0") imports this package with gymnasium
# already loaded: register then (cheap: the entry point is a string). Without gymnasium loaded,
# nothing is imported; stablenode_policy.envs registers when it is imported.
if "gymnasium" in sys.modules:
    from .registration import register_envs

    register_envs()
