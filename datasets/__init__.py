"""Demonstrations: robomimic HDF5 reading and writing, the scripted Lift demonstrator.

h5py and robosuite are imported only when a file is read or a scene is built.
"""

from .robomimic import (
    DemoFileError,
    Demos,
    RobomimicWriter,
    load_demos,
    load_frames,
    load_headings,
    push_steps,
)
from .scripted import DemoStyle, ScriptedLiftExpert, plan_lift

__all__ = [
    "DemoFileError",
    "DemoStyle",
    "Demos",
    "RobomimicWriter",
    "ScriptedLiftExpert",
    "load_demos",
    "load_frames",
    "load_headings",
    "plan_lift",
    "push_steps",
]
