"""The Lift task on top of the math (and robomimic's Can, on the same model): the paper's
image-to-trajectory model (:mod:`.model`), its training targets (:mod:`.targets`), the OSC
waypoint tracker that executes a plan (:mod:`.tracker`) and the trained model as a Gymnasium
policy (:mod:`.policy`) and behind robomimic's rollout interface (:mod:`.robomimic_policy`).

Nothing here imports a simulator: :mod:`stablenode_policy.envs` (robosuite) builds on it.
"""

from .model import (
    GRASP_HEIGHT,
    GRIPPER_MODES,
    LIFT_TRAIN,
    LiftModelConfig,
    OutputNormalization,
    attractor_positions,
    build_lift_model,
)
from .policy import PLAN_HORIZON, StableNODEPolicy
from .robomimic_policy import RobomimicPolicy
from .rotations import rotation_error
from .targets import DESCENT_STEP, approach_end, fit_normalization, prepare_targets
from .tracker import (
    POSITION_SCALE,
    ROTATION_SCALE,
    TRACKER_MODES,
    TrackerConfig,
    WaypointTracker,
    tracking_action,
)

__all__ = [
    "DESCENT_STEP",
    "GRASP_HEIGHT",
    "GRIPPER_MODES",
    "LIFT_TRAIN",
    "PLAN_HORIZON",
    "POSITION_SCALE",
    "ROTATION_SCALE",
    "TRACKER_MODES",
    "LiftModelConfig",
    "OutputNormalization",
    "RobomimicPolicy",
    "StableNODEPolicy",
    "TrackerConfig",
    "WaypointTracker",
    "approach_end",
    "attractor_positions",
    "build_lift_model",
    "fit_normalization",
    "prepare_targets",
    "rotation_error",
    "tracking_action",
]
