"""The Lift task on top of the math: the paper's image-to-trajectory model and its training
targets (:mod:`.model`), the OSC waypoint tracker that executes a plan (:mod:`.tracker`) and
the trained model as a Gymnasium policy (:mod:`.policy`) and behind robomimic's rollout
interface (:mod:`.robomimic_policy`).

Nothing here imports a simulator: :mod:`stablenode_policy.envs` (robosuite) builds on it.
"""

from .model import (
    DESCENT_STEP,
    GRASP_HEIGHT,
    GRIPPER_MODES,
    LIFT_TRAIN,
    LiftModelConfig,
    OutputNormalization,
    approach_end,
    attractor_positions,
    build_lift_model,
    fit_normalization,
    prepare_targets,
)
from .policy import PLAN_HORIZON, StableNODEPolicy
from .robomimic_policy import RobomimicPolicy
from .tracker import (
    POSITION_SCALE,
    ROTATION_SCALE,
    TRACKER_MODES,
    TrackerConfig,
    WaypointTracker,
    rotation_error,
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
