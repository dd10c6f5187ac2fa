"""Small records on disk, one implementation each: atomic JSON files and append-only JSONL logs.

A JSON record is written to a temporary file beside its destination and renamed over it, so a
reader (or a run killed mid-write) sees the old file or the new one, never half of one. A JSONL
log is appended one line at a time and flushed (and ``fsync``-ed) per line; a writer killed mid-line
leaves a torn last line, which :func:`read_jsonl` ignores and :func:`open_jsonl` cuts before
appending after it. :func:`file_sha256` names a file's bytes, so a record can say which file it
was made from. Standard library only (:func:`save_figure` takes a matplotlib figure).
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import IO, Any

__all__ = ["append_jsonl", "file_sha256", "open_jsonl", "read_jsonl", "save_figure", "write_json"]


def write_json(
    path: str | os.PathLike[str], value: Any, *, indent: int | None = 2, newline: bool = False
) -> Path:
    """Writes ``value`` as JSON to ``path`` atomically (the folder must exist); returns it.

    ``indent`` and ``newline`` (a final ``\\n``) fix the bytes, so records written before and
    after a change compare equal."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(value, indent=indent) + ("\n" if newline else ""))
    os.replace(tmp, path)
    return path


def file_sha256(path: str | os.PathLike[str]) -> str:
    """The SHA-256 digest of the file at ``path``, in hex (read in 1 MiB blocks)."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(1 << 20):
            digest.update(block)
    return digest.hexdigest()


def read_jsonl(path: str | os.PathLike[str]) -> list[dict[str, Any]]:
    """The records of a JSONL log (``[]`` if it does not exist); a torn last line (a killed
    writer) is ignored, a bad line elsewhere is a ``ValueError`` naming it."""
    path = Path(path)
    if not path.exists():
        return []
    records = []
    lines = path.read_text().splitlines()
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            if i != len(lines) - 1:
                raise ValueError(f"{path}: line {i + 1} is not JSON") from None
    return records


def open_jsonl(path: str | os.PathLike[str]) -> IO[str]:
    """``path`` opened for appending, a torn last line cut off first."""
    path = Path(path)
    if path.exists():
        data = path.read_bytes()
        if data and not data.endswith(b"\n"):
            path.write_bytes(data[: data.rfind(b"\n") + 1])
    return path.open("a", encoding="utf-8")


def append_jsonl(log: IO[str], record: dict[str, Any], *, fsync: bool = True) -> None:
    """Appends one record to an open log and flushes it (to the disk too, with ``fsync``)."""
    log.write(json.dumps(record) + "\n")
    log.flush()
    if fsync:
        os.fsync(log.fileno())


def save_figure(fig: Any, path: str | os.PathLike[str], dpi: int = 110) -> Path:
    """Writes ``fig`` to ``path`` (its folder made if missing), closes it, returns the path."""
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path
