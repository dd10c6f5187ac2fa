"""Theorem 1's certificate for every StableNODE of a ``stablenode lasa`` run, and its table.

For every StableNODE record under ``OUT`` whose checkpoint exists and whose record has no
``verify`` entry yet, :func:`certify` runs ``stablenode verify`` (:func:`~.verify.verify` on
the checkpoint, the command's defaults: 10,000 latent starts in a box ten times the training
range plus a 30 x 30 workspace grid) and writes its counts into the record, atomically, so an
interrupted run resumes where it stopped. :func:`certificate_table` then states, per shape
and seed, the three parts of the end-point certificate:

- how far Theorem 1's sublevel set :math:`\\{V \\le 1/(s\\alpha)\\}` reaches from the attractor
  (``certificate.radius_mm``, against 2% of the shape's extent),
- whether ``verify`` passed,
- how close every reproduction ends to the attractor at twice the mean demo duration (against
  1 mm).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from stablenode_policy.eval.lasa.records import checkpoint_path, load_records, record_path
from stablenode_policy.records import write_json

__all__ = ["RADIUS_FRACTION", "END_MM", "certificate_table", "certify"]

#: E's sublevel set must lie within this fraction of the shape's extent from the attractor.
RADIUS_FRACTION = 0.02
#: Every reproduction must end this close to the attractor (mm) by twice the mean duration.
END_MM = 1.0
_VERIFY_KEYS = (
    "pass",
    "starts",
    "in_E",
    "near_critical",
    "unsettled",
    "nonfinite",
    "max_rise",
    "paths_with_rise",
    "t_settled_max",
    "wall_seconds",
)


def certify(out: str | Path, samples: int = 10_000, progress: bool = True) -> list[Path]:
    """Verify every StableNODE checkpoint of the run in ``out`` not verified yet; returns the
    records updated."""
    from tqdm.auto import tqdm

    from stablenode_policy.eval.certificate.subjects import load_subject
    from stablenode_policy.eval.certificate.verify import verify

    out = Path(out)
    todo = []
    for r in load_records(out):
        if not r["method"].startswith("stablenode") or "verify" in r:
            continue
        ckpt = checkpoint_path(out, r["shape"], r["method"], r["seed"])
        if ckpt.exists():
            todo.append((r, ckpt))
    torch.set_num_threads(1)
    written = []
    for r, ckpt in tqdm(todo, desc="verify", disable=not progress, dynamic_ncols=True):
        subject = load_subject(ckpt)
        report = verify(
            subject.model,
            subject.latent_low,
            subject.latent_high,
            grid=subject.grid_z,
            samples=samples,
        )
        r["verify"] = {k: report[k] for k in _VERIFY_KEYS} | {"samples": samples}
        path = record_path(out, r["shape"], r["method"], r["seed"])
        written.append(write_json(path, r))
    return written


def certificate_table(out: str | Path, method: str = "stablenode") -> str:
    """Markdown: per shape, over the seeds done, the largest certificate radius (mm and per
    cent of the extent), verify's verdicts and the largest end distance (mm); then one line
    that counts what holds."""
    rows: dict[str, list[dict[str, Any]]] = {}
    for r in load_records(out):
        if r["method"] == method and r.get("sampling") is None:
            rows.setdefault(r["shape"], []).append(r)
    lines = [
        "| shape | seeds | extent mm | E radius mm | E radius / extent | verify | "
        "max end distance mm (at 2T) |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    ok_radius = ok_verify = ok_end = total = 0
    verified = 0
    for shape in sorted(rows):
        rs = rows[shape]
        radius = max(r["certificate"]["radius_mm"] for r in rs)
        frac = max(r["certificate"]["radius_over_extent"] for r in rs)
        end = max(r["max_end_distance_mm"] for r in rs)
        passes = [r["verify"]["pass"] for r in rs if "verify" in r]
        total += len(rs)
        verified += len(passes)
        ok_radius += sum(r["certificate"]["radius_over_extent"] <= RADIUS_FRACTION for r in rs)
        ok_verify += sum(passes)
        ok_end += sum(r["max_end_distance_mm"] <= END_MM for r in rs)
        lines.append(
            f"| {shape} | {len(rs)} | {rs[0]['extent_mm']:.1f} | {radius:.3f} | "
            f"{100 * frac:.2f}% | {sum(passes)}/{len(passes)} | {end:.2f} |"
        )
    lines += [
        "",
        f"Models: {total}. E within {100 * RADIUS_FRACTION:.0f}% of the extent: {ok_radius}; "
        f"verify passed: {ok_verify} of {verified} verified; every reproduction within "
        f"{END_MM:g} mm at 2T: {ok_end}.",
    ]
    if total:
        ends = np.concatenate([r["end_distance_mm"] for rs in rows.values() for r in rs])
        lines[-1] += f" Median end distance over all reproductions: {np.median(ends):.2f} mm."
    return "\n".join(lines) + "\n"
