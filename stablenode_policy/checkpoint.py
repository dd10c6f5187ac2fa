"""Checkpoints: one file holding a trained model and everything needed to use or resume it.

A checkpoint is a ``torch.save`` of a plain dict (loadable with ``weights_only=True``)::

    format       "stablenode-policy"        marks the file as ours
    version      1                          of this layout
    kind         "lift" | ...               which builder restores the model
    model_config dict                       the builder's configuration
    state_dict   {name: tensor}             the weights
    ...                                     per kind: normalization, train state, env metadata

Writes are atomic: the dict goes to a temporary file beside the target, is flushed to disk and
renamed over it, so a run killed mid-write leaves the previous checkpoint intact.
"""

from __future__ import annotations

import copy
import os
import subprocess
import tempfile
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import torch

__all__ = [
    "CheckpointError",
    "FORMAT",
    "VERSION",
    "code_revision",
    "load_checkpoint",
    "save_checkpoint",
]

FORMAT = "stablenode-policy"
VERSION = 1
_HEADER = ("format", "version", "kind", "model_config", "state_dict")


class CheckpointError(ValueError):
    """A checkpoint that cannot be used; the message names the file and what is wrong."""


def code_revision() -> str:
    """The git commit of the package's checkout (``+dirty`` with local changes), else its
    version."""
    from . import __version__

    here = Path(__file__).resolve().parent
    try:
        rev = subprocess.run(
            ["git", "-C", str(here), "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            timeout=5,
            check=True,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(here), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            timeout=5,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return f"stablenode-policy {__version__}"
    return rev + ("+dirty" if dirty else "")


def _to_cpu(value: Any) -> Any:
    """``value`` (a state dict, nested dicts and lists) with every tensor on the CPU."""
    if isinstance(value, torch.Tensor):
        return value.detach().cpu()
    if isinstance(value, dict):
        out = copy.copy(value)  # keeps a state dict's class and its _metadata (versions)
        for key, item in value.items():
            out[key] = _to_cpu(item)
        return out
    if isinstance(value, (list, tuple)):
        return type(value)(_to_cpu(v) for v in value)
    return value


def save_checkpoint(path: str | os.PathLike[str], kind: str, **fields: Any) -> Path:
    """Writes a checkpoint atomically.

    Args:
        path: Target file; its folder is created.
        kind: Model kind, checked again by :func:`load_checkpoint`.
        fields: ``model_config`` and ``state_dict`` (required) and any other entries;
            tensors are saved on the CPU, so the file loads on any machine.

    Returns:
        The path written.
    """
    missing = [key for key in ("model_config", "state_dict") if key not in fields]
    if missing:
        raise TypeError(f"save_checkpoint needs {missing}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {"format": FORMAT, "version": VERSION, "kind": kind, **_to_cpu(fields)}
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(payload, f)
            f.flush()
            os.fsync(f.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes the file private
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def load_checkpoint(
    path: str | os.PathLike[str], kind: str | None = None, require: Iterable[str] = ()
) -> dict[str, Any]:
    """Reads and checks a checkpoint.

    Args:
        path: The file.
        kind: The model kind expected; ``None`` accepts any.
        require: Entries that must be present besides the header.

    Returns:
        The checkpoint dict, tensors on the CPU.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        CheckpointError: The file is truncated or not a checkpoint, is of another kind, lacks
            an entry or holds a non-finite weight; the message names file and problem.
    """
    path = os.fspath(path)
    if not os.path.exists(path):
        raise FileNotFoundError(2, "no such checkpoint", path)
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises RuntimeError, pickle errors, EOFError, zip errors
        raise CheckpointError(
            f"{path}: not a readable checkpoint (truncated or another format): "
            f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"
        ) from None
    if not isinstance(data, Mapping) or data.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a stablenode-policy checkpoint")
    if data.get("version") != VERSION:
        raise CheckpointError(
            f"{path}: checkpoint layout version {data.get('version')!r}; this package reads "
            f"version {VERSION}"
        )
    if kind is not None and data.get("kind") != kind:
        raise CheckpointError(
            f"{path}: a {data.get('kind')!r} checkpoint, but a {kind!r} model was expected"
        )
    missing = [key for key in (*_HEADER, *require) if key not in data]
    if missing:
        raise CheckpointError(f"{path}: checkpoint lacks {missing}")
    state = data["state_dict"]
    if not isinstance(state, Mapping):
        raise CheckpointError(f"{path}: state_dict is a {type(state).__name__}, not a dict")
    for name, value in state.items():
        if not isinstance(value, torch.Tensor):
            raise CheckpointError(f"{path}: state_dict[{name!r}] is not a tensor")
        if value.is_floating_point() and not torch.isfinite(value).all():
            raise CheckpointError(f"{path}: weight {name!r} holds NaN or inf")
    return dict(data)
