"""The records of ``stablenode lasa``: where each goes, how it is written and read, and the
tables that summarize a folder of them.

One JSON record per (shape, method, seed) under ``OUT/METHOD/SHAPE.seedS.json``
(``OUT/MODE-N/...`` for a ``--sampling`` run), written atomically, so a re-run skips finished
pairs. ``METHOD`` is :func:`method_label`: ``stablenode`` for the default recipe,
``stablenode-VARIANT`` for another.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from stablenode_policy.lasa_model import LASA_RECIPES
from stablenode_policy.records import write_json

__all__ = [
    "RECORD_METHODS",
    "checkpoint_path",
    "load_records",
    "method_label",
    "parse_names",
    "parse_sampling",
    "record_path",
    "sampling_folder",
    "write_record",
]

#: Record folders in report order: the default StableNODE, its other recipes, the baselines.
RECORD_METHODS: tuple[str, ...] = (
    "stablenode",
    *(f"stablenode-{v}" for v in LASA_RECIPES if v != "default"),
    "dsd",
    "ef",
)


def parse_names(text: str, valid: Sequence[str], what: str) -> list[str]:
    """``"all"`` or comma-separated names from ``valid`` (order kept, duplicates dropped)."""
    if text.strip() == "all":
        return list(valid)
    names = [n.strip() for n in text.split(",") if n.strip()]
    bad = [n for n in names if n not in valid]
    if bad or not names:
        raise ValueError(
            f"unknown {what} {', '.join(map(repr, bad)) or repr(text)}; valid: all, "
            f"{', '.join(valid)}"
        )
    return list(dict.fromkeys(names))


def method_label(method: str, variant: str = "default") -> str:
    """The name a record gives its method: ``stablenode`` for the default recipe,
    ``stablenode-VARIANT`` for another (``stablenode-paper``), the method's own otherwise."""
    return f"{method}-{variant}" if method == "stablenode" and variant != "default" else method


def record_path(out: Path, shape: str, method: str, seed: int) -> Path:
    """``OUT/METHOD/SHAPE.seedS.json``, ``METHOD`` a :func:`method_label`."""
    return out / method / f"{shape}.seed{seed}.json"


def checkpoint_path(out: Path, shape: str, method: str, seed: int) -> Path:
    """Where a StableNODE record's checkpoint goes: ``OUT/checkpoints/METHOD/SHAPE.seedS.pt``."""
    return out / "checkpoints" / method / f"{shape}.seed{seed}.pt"


def sampling_folder(out: Path, sampling: tuple[str, int] | None) -> Path:
    """Where the records of one ``--sampling`` go: ``OUT/MODE-N``, or ``OUT`` without one."""
    return out if sampling is None else out / f"{sampling[0]}-{sampling[1]}"


def parse_sampling(text: str) -> list[tuple[str, int]]:
    """``"uniform:20,irregular:50"`` to ``[("uniform", 20), ("irregular", 50)]``."""
    specs = []
    for item in filter(None, (i.strip() for i in text.split(","))):
        mode, _, n = item.partition(":")
        if mode not in ("uniform", "irregular") or not n.isdigit() or not 2 <= int(n) <= 1000:
            raise ValueError(
                f"--sampling takes uniform:N or irregular:N with 2 <= N <= 1000 (comma-"
                f"separated), got {item!r}"
            )
        specs.append((mode, int(n)))
    if not specs:
        raise ValueError(f"--sampling names no sampling: {text!r}")
    return list(dict.fromkeys(specs))


def write_record(out: Path, record: dict[str, Any]) -> Path:
    """Write ``record`` atomically to its :func:`record_path` (under its sampling's folder);
    returns the path."""
    sampling = record.get("sampling")
    if sampling is not None:
        mode, _, n = sampling.partition(":")
        out = sampling_folder(out, (mode, int(n)))
    path = record_path(out, record["shape"], record["method"], record["seed"])
    path.parent.mkdir(parents=True, exist_ok=True)
    return write_json(path, record)


def load_records(out: str | Path) -> list[dict[str, Any]]:
    """Every record under ``out``, in :data:`METHODS` then shape order."""
    out = Path(out)
    records = []
    for method in RECORD_METHODS:
        for path in sorted((out / method).glob("*.seed*.json")):
            records.append(json.loads(path.read_text()))
    return records
