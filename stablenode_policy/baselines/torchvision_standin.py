"""Stand-ins for the four torchvision imports of robomimic 0.3.0, where torchvision does not load.

robomimic 0.3.0 imports torchvision in four lines (``models/base_nets.py``: ``transforms`` and
``models``; ``models/obs_core.py``: ``Lambda``, ``Compose`` and ``transforms.functional``) but
calls it only in the ``ResNet18Conv``, ``R3MConv`` and ``MVPConv`` backbones and in
``ColorRandomizer``. Beside the CPU build of torch that this package installs, torchvision's
wheel fails at import (``operator torchvision::nms does not exist``), so robomimic's algorithms
would not import at all. :func:`install` puts small modules in ``sys.modules`` in its place:
``Lambda`` and ``Compose`` work as torchvision's do; anything else raises a clear error when
called, so a backbone that needs the real torchvision fails by name instead of silently.

Used only by the robomimic path (:mod:`stablenode_policy.baselines.bc_rnn` and the evaluation of
robomimic checkpoints); nothing here is imported by the rest of the package.
"""

from __future__ import annotations

import sys
import types
from collections.abc import Callable, Sequence
from typing import Any

__all__ = ["install", "torchvision_loads"]

_MISSING = "torchvision does not load beside this torch build ({}); robomimic's {} needs it"


class Lambda:
    """torchvision's ``transforms.Lambda``: applies ``fn``."""

    def __init__(self, fn: Callable[[Any], Any]) -> None:
        if not callable(fn):
            raise TypeError(f"Lambda needs a callable, got {type(fn).__name__}")
        self.fn = fn

    def __call__(self, x: Any) -> Any:
        return self.fn(x)


class Compose:
    """torchvision's ``transforms.Compose``: applies ``transforms`` in order."""

    def __init__(self, transforms: Sequence[Callable[[Any], Any]]) -> None:
        self.transforms = list(transforms)

    def __call__(self, x: Any) -> Any:
        for transform in self.transforms:
            x = transform(x)
        return x


def _missing(name: str, reason: str) -> Callable[..., Any]:
    def call(*args: Any, **kwargs: Any) -> Any:
        raise RuntimeError(_MISSING.format(reason, name))

    call.__name__ = name.rsplit(".", 1)[-1]
    return call


class _Stand(types.ModuleType):
    """A module whose every unknown attribute is a callable that raises when called."""

    def __init__(self, name: str, reason: str) -> None:
        super().__init__(name)
        self._reason = reason

    def __getattr__(self, attr: str) -> Any:
        if attr.startswith("__"):
            raise AttributeError(attr)
        return _missing(f"{self.__name__}.{attr}", self._reason)


def torchvision_loads() -> tuple[bool, str]:
    """Whether the real torchvision imports here, and if not, why (the error's first line)."""
    try:
        import torchvision  # noqa: F401
    except Exception as e:  # ImportError, or the RuntimeError of a wheel built for another torch
        for name in [m for m in sys.modules if m == "torchvision" or m.startswith("torchvision.")]:
            del sys.modules[name]
        return False, f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}".strip()
    return True, ""


def install() -> bool:
    """Makes ``import torchvision`` (and the three submodules robomimic names) succeed.

    Returns:
        ``True`` if the real torchvision loads (nothing is installed), ``False`` if the
        stand-ins were put in ``sys.modules``. Idempotent.
    """
    current = sys.modules.get("torchvision")
    if isinstance(current, _Stand):
        return False
    loads, reason = torchvision_loads()
    if loads:
        return True
    root = _Stand("torchvision", reason)
    transforms = _Stand("torchvision.transforms", reason)
    functional = _Stand("torchvision.transforms.functional", reason)
    models = _Stand("torchvision.models", reason)
    transforms.Lambda, transforms.Compose = Lambda, Compose
    transforms.functional = functional
    root.transforms, root.models = transforms, models
    for module in (root, transforms, functional, models):
        module.__path__ = []  # a package, so "import torchvision.transforms.functional" works
        sys.modules[module.__name__] = module
    return False
