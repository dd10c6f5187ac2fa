"""Baselines of the paper's LASA comparison: Deep Stable Dynamics and Euclideanizing Flows."""

from .dsd import build_dsd, fit_dsd
from .euclideanizing_flows import (
    EuclideanizingFlow,
    RandomFourierFeatures,
    finite_difference_velocities,
    fit_ef,
    rff_conditioner,
)

__all__ = [
    "EuclideanizingFlow",
    "RandomFourierFeatures",
    "build_dsd",
    "finite_difference_velocities",
    "fit_dsd",
    "fit_ef",
    "rff_conditioner",
]
