"""``stablenode verify``'s report: the verdict, the violations and every count, from the
per-start outcomes of :func:`~stablenode_policy.theorem1.settle_each` and the pointwise check of
:func:`~stablenode_policy.theorem1.check_decrease` (see
:mod:`stablenode_policy.eval.certificate.verify`).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
from torch import Tensor

from stablenode_policy.model import StableNODE
from stablenode_policy.theorem1 import SettleResult, level_of_E

__all__ = ["build_report"]


def build_report(
    r: SettleResult,
    dec: dict[str, Tensor],
    *,
    model: StableNODE,
    x_box: np.ndarray,
    grid_points: int,
    latent_low: np.ndarray,
    latent_high: np.ndarray,
    V0_max: float,
    horizon: float,
    critical_time: float,
    float64_reruns: int,
    settings: dict[str, Any],
    rise_tol: float,
    decrease_tol: float,
) -> dict[str, Any]:
    """The report of :func:`~stablenode_policy.eval.certificate.verify.verify` (without its
    wall time):
    ``pass``, the one-line ``verdict``, ``violations``, counts, fractions, extremes and
    settings. ``settings`` holds ``samples``, ``box``, ``seed``, ``rtol`` and ``atol``."""
    dyn = model.dynamics
    level = level_of_E(dyn)
    n_all = len(r.finite)
    bad = dec["checked"] & dec["finite"] & (dec["excess"] > decrease_tol * dec["scale"])
    rel_excess = torch.where(
        dec["checked"] & dec["finite"], dec["excess"] / dec["scale"].clamp(min=1e-300), -np.inf
    )
    integrated = r.max_climb > -math.inf
    rise = r.max_climb[integrated & r.finite]
    rise_rel = r.max_climb_rel[integrated & r.finite]
    rise_bad = r.finite & integrated & (r.max_climb_rel > rise_tol)
    nonfinite = ~r.finite | ~dec["finite"]
    unsettled = r.unsettled & r.finite & ~r.dropped

    violations = []
    if nonfinite.any():
        violations.append(f"{int(nonfinite.sum())} starts hit NaN/inf (or their solve broke down)")
    if rise_bad.any():
        violations.append(f"V rose outside E on {int(rise_bad.sum())} paths")
    if bad.any():
        violations.append(f"decrease condition violated at {int(bad.sum())} samples")
    if unsettled.any():
        violations.append(
            f"{int(unsettled.sum())} starts reached neither E nor a critical point by t={horizon:g}"
        )
    n_E, n_crit = int(r.in_E.sum()), int(r.near_critical.sum())
    n_checked = int(dec["checked"].sum())
    n_ok = n_checked - int(bad.sum()) - int((dec["checked"] & ~dec["finite"]).sum())
    max_rise = float(rise.max().clamp(min=0)) if rise.numel() else 0.0
    max_rise_rel = float(rise_rel.max().clamp(min=0)) if rise_rel.numel() else 0.0
    passed = not violations
    n_E0 = int((r.t_settled == 0).sum())
    at_start = f" ({n_E0} there from the start)" if n_E0 else ""
    verdict = (
        f"verify: {'PASS' if passed else 'FAIL'} {n_E}/{n_all} in E{at_start}, {n_crit} near "
        f"critical points, max rise {max_rise:.3g}, decrease condition holds at "
        f"{n_ok}/{n_checked} checked samples"
    )
    if nonfinite.any():
        verdict += f", {int(nonfinite.sum())} NaN/inf"
    if unsettled.any():
        verdict += f", {int(unsettled.sum())} unsettled"
    settled_t = r.t_settled[r.in_E]
    report: dict[str, Any] = {
        "pass": passed,
        "verdict": verdict,
        "violations": violations,
        "dim": model.dim,
        "alpha": dyn.alpha,
        "eps": dyn.eps,
        "s": dyn.s,
        "level": level,
        "samples": settings["samples"],
        "box": settings["box"],
        "grid_points": grid_points,
        "starts": n_all,
        "seed": settings["seed"],
        "latent_box": {
            "low": latent_low.tolist(),
            "high": latent_high.tolist(),
            "sample_low": x_box.min(0).tolist(),
            "sample_high": x_box.max(0).tolist(),
        },
        "horizon": horizon,
        "critical_time": critical_time,
        "solver": {
            "method": "dopri5 per start, ode23s (float64) where stiff",
            "rtol": settings["rtol"],
            "atol": settings["atol"],
            "dtype": "float32",
            "V_dtype": "float64",
        },
        "in_E": n_E,
        "in_E_fraction": n_E / n_all,
        "in_E_at_start": n_E0,
        "attractor_counts": _nearest_attractor(r, model),
        "near_critical": n_crit,
        "near_critical_fraction": n_crit / n_all,
        "critical_points": _cluster(r, model, n_max=10),
        "unsettled": int(unsettled.sum()),
        "nonfinite": int(nonfinite.sum()),
        "dropped_for_rise": int(r.dropped.sum()),
        "float64_reruns": float64_reruns,
        "max_V_initial": _num(V0_max),
        "max_V_final": _num(r.V_final[r.finite].max()) if r.finite.any() else None,
        "max_rise": max_rise,
        "max_rise_relative": max_rise_rel,
        "max_rise_from_start": _num(r.max_rise[integrated & r.finite].max().clamp(min=0))
        if (integrated & r.finite).any()
        else 0.0,
        "rise_tol": rise_tol,
        "paths_with_rise": int(rise_bad.sum()),
        "t_settled_max": _num(settled_t.max()) if settled_t.numel() else None,
        "t_settled_median": _num(settled_t.median()) if settled_t.numel() else None,
        "decrease_condition": {
            "checked": n_checked,
            "checked_L_ge_1_over_s": int((dec["checked"] & dec["hard"]).sum()),
            "holds": n_ok,
            "violations": int(bad.sum()),
            "max_relative_excess": _num(rel_excess.max()),
            "tol": decrease_tol,
            "dtype": "float64",
        },
        "nfe": r.nfe,
        "evaluations": r.evaluations,
    }
    return report


def _nearest_attractor(r: SettleResult, model: StableNODE) -> list[int]:
    """How many of the starts that ended in E ended nearest to each latent attractor."""
    with torch.no_grad():
        X = model.latent_attractors().detach().to(r.x_final.dtype)
    nearest = torch.cdist(r.x_final[r.in_E], X).argmin(-1)
    return torch.bincount(nearest, minlength=len(X)).tolist()


def _num(v: float | Tensor) -> float | None:
    v = float(v)
    return v if math.isfinite(v) else None


def _cluster(r: SettleResult, model: StableNODE, n_max: int) -> list[dict[str, Any]]:
    """Distinct end points of the starts that stopped at a critical point (greedy, 0.05 apart)."""
    x = r.x_final[r.near_critical].double()
    V = r.V_final[r.near_critical]
    found: list[dict[str, Any]] = []
    centres: list[Tensor] = []
    for k in range(len(x)):
        for i, c in enumerate(centres):
            if float((x[k] - c).norm()) < 0.05:
                found[i]["count"] += 1
                break
        else:
            if len(found) < n_max:
                centres.append(x[k])
                with torch.no_grad():
                    z = model.decode(x[k : k + 1].float())[0]
                found.append(
                    {"latent": x[k].tolist(), "output": z.tolist(), "V": float(V[k]), "count": 1}
                )
    return found
