"""MuJoCo's headless OpenGL backend: chosen once, before robosuite or MuJoCo is imported.

MuJoCo and PyOpenGL read ``MUJOCO_GL`` and ``PYOPENGL_PLATFORM`` when they first load. A value
the user set is kept. Otherwise :func:`choose_headless_gl` picks, among the libraries this
machine has: OSMesa on a machine without an NVIDIA GPU (a software rasterizer whose frames
are the ones every shipped record was made with), else EGL (the GPU's, or Mesa's on a CPU
machine), else OSMesa. With neither library it sets nothing, and :func:`require_headless_gl`
(called before any simulator is built) raises one line that names what to install.
"""

from __future__ import annotations

import ctypes.util
import os

__all__ = ["GL_BACKENDS", "HeadlessGLError", "choose_headless_gl", "require_headless_gl"]

#: Backend name to the shared library it loads.
GL_BACKENDS = {"egl": "EGL", "osmesa": "OSMesa"}


class HeadlessGLError(OSError):
    """No headless OpenGL library: nothing can render a frame."""


def _available() -> list[str]:
    return [name for name, lib in GL_BACKENDS.items() if ctypes.util.find_library(lib)]


def choose_headless_gl() -> str | None:
    """Set ``MUJOCO_GL`` (and ``PYOPENGL_PLATFORM``) unless set; returns the backend, or
    ``None`` when this machine has neither library."""
    if "MUJOCO_GL" not in os.environ:
        found = _available()
        nvidia = os.path.exists("/dev/nvidiactl")
        order = ("egl", "osmesa") if nvidia else ("osmesa", "egl")
        choice = next((name for name in order if name in found), None)
        if choice is None:
            return None
        os.environ["MUJOCO_GL"] = choice
    os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
    return os.environ["MUJOCO_GL"]


def require_headless_gl() -> str:
    """The backend in use; :class:`HeadlessGLError` (one line naming the packages) if none."""
    backend = choose_headless_gl()
    if backend is None:
        raise HeadlessGLError(
            "no headless OpenGL library for MuJoCo (neither libEGL nor libOSMesa): install "
            "one, e.g. `apt-get install libegl1` or `apt-get install libosmesa6`, or set "
            "MUJOCO_GL"
        )
    return backend
