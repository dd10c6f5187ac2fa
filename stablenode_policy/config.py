"""The base of the frozen config dataclasses that checkpoints store (model configs, recipes)."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

__all__ = ["ConfigDict"]


class ConfigDict:
    """``to_dict`` and ``from_dict`` for the config dataclasses that checkpoints store: a
    plain dict of every field, and back with a clear error for a key the class lacks."""

    def to_dict(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Any:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise TypeError(f"unknown {cls.__name__} option(s) {unknown}")
        return cls(**data)
