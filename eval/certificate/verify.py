r"""``stablenode verify``: a trained model's stability certificate (Theorem 1), checked on samples.

Theorem 1: solutions of :math:`\dot x = \hat f(x)` (eq. 4) converge to
:math:`E = \{V \le 1/(s\alpha)\} \cup X_c`, :math:`X_c` the critical points of ``V`` other than
the attractors. This command checks that on a trained model, in its latent space:

1. Starts: ``--samples`` latent states uniform in a box ``--box`` times the per-dimension range
   of latent states seen in training (same centre), plus the latent images
   :math:`\psi^{-1}(z)` of a ``--grid`` over the output workspace.
2. Pointwise decrease, in float64: :func:`~stablenode_policy.theorem1.check_decrease` (the
   bound of Theorem 1's proof wherever it applies; only the soft band inside the sublevel set
   is exempt) on the field the model integrates (its ``forward``).
   A sample violates it when the excess is above ``DECREASE_TOL`` times
   :math:`|\nabla V| (|f| + |u|) + \alpha V`, the size of the terms that cancel.
3. Trajectories: every start is integrated by
   :func:`~stablenode_policy.theorem1.settle_each` (dopri5 with a step size and error control
   per start, in the model's float32, switching to a Rosenbrock method in float64 where the
   field is stiff; ``V`` evaluated in float64 after every step) until it enters the sublevel
   set, sits at a critical point of ``V`` (:math:`|\nabla V| \le` ``--critical-tol`` for
   ``min(1/alpha, horizon/50)`` time units) or reaches ``--horizon``. Outside the sublevel set
   ``V`` may not climb above the lowest value it has reached by more than ``RISE_TOL`` of that
   value (or of ``1/(s alpha)`` if larger). A step that climbs is retried shorter first, so
   only a climb that persists as the step shrinks counts. Starts whose solve showed a climb
   or broke down are solved again in float64 throughout, and that outcome counts.

The certificate fails (exit status 1) on a NaN or inf, a rise of ``V`` outside the sublevel
set beyond tolerance, a pointwise violation, or a start that reached neither the sublevel set
nor a critical point. Ending at a critical point is allowed by Theorem 1 and reported.

Models: ``lift`` and ``lasa`` checkpoints, restored by
:func:`~stablenode_policy.eval.certificate.subjects.load_subject` (see its module for their latent
boxes and workspace grids).

Writes ``OUT/verify.json`` and ``OUT/verify.png`` (sampled trajectories in output space, drawn by
:func:`~stablenode_policy.eval.figures.draw_verify`: the workspace-grid starts on top, box starts
below) and prints a one-line verdict.

References:
    Sochopoulos, Gienger and Vijayakumar. Learning Deep Dynamical Systems using Stable Neural
    ODEs, eq. (4), Theorem 1 and its proof (Appendix A).
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import functools
import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from stablenode_policy.checks import check_int, check_number
from stablenode_policy.eval.certificate.report import build_report
from stablenode_policy.eval.certificate.subjects import load_subject
from stablenode_policy.eval.figures import draw_verify
from stablenode_policy.model import StableNODE
from stablenode_policy.options import OPTIONS, add_options
from stablenode_policy.theorem1 import SettleResult, check_decrease, level_of_E, settle_each

__all__ = ["DECREASE_TOL", "RISE_TOL", "add_arguments", "run", "sample_box", "verify"]

#: Relative tolerance of the pointwise decrease check (float64 round-off is ~1e-15 of the
#: cancelling terms; this leaves room for ill-conditioned points near critical points of V).
DECREASE_TOL = 1e-8
#: Allowed climb of V above its lowest value so far outside the sublevel set, as a fraction of
#: max(that value, 1/(s alpha)): the solver's slack. An error of rtol = 1e-4 in x moves a V of
#: polynomial degree ~10 (a product of five quadratic-like factors) by up to ~1e-3 relative.
RISE_TOL = 1e-3


def add_arguments(p: argparse.ArgumentParser) -> None:
    OPTIONS["checkpoint"].add(p, required=True, help="model.pt of stablenode train or demo")
    p.add_argument("--samples", type=int, default=10_000, help="random latent starts")
    p.add_argument(
        "--box", type=float, default=10.0, help="sampling box, in multiples of the training range"
    )
    p.add_argument(
        "--grid",
        type=int,
        default=None,
        help="points per axis of the output workspace grid (default: 30 for 2-D outputs, 10 "
        "per position axis for Lift; 0 skips it)",
    )
    p.add_argument(
        "--horizon",
        type=float,
        default=None,
        help="longest integration, ODE time (default: 3 ln(max V0 / level) / alpha)",
    )
    p.add_argument("--rtol", type=float, default=1e-4, help="dopri5 relative tolerance")
    p.add_argument("--atol", type=float, default=1e-5, help="dopri5 absolute tolerance")
    p.add_argument(
        "--critical-tol", type=float, default=1e-3, help="|grad V| below which a state is critical"
    )
    add_options(p, "seed", "no_progress")
    OPTIONS["out"].add(p, help="output folder (default: the checkpoint's)")
    OPTIONS["threads"].add(p, default=1, help="torch CPU threads")


def run(args: argparse.Namespace) -> int:
    if args.threads < 1:
        raise ValueError(f"--threads must be >= 1, got {args.threads}")
    torch.set_num_threads(args.threads)
    subject = load_subject(args.checkpoint, grid=args.grid)
    out = Path(args.out) if args.out is not None else Path(args.checkpoint).resolve().parent
    report, detail = verify(
        subject.model,
        subject.latent_low,
        subject.latent_high,
        grid=subject.grid_z,
        samples=args.samples,
        box=args.box,
        horizon=args.horizon,
        seed=args.seed,
        rtol=args.rtol,
        atol=args.atol,
        critical_tol=args.critical_tol,
        progress=not args.no_progress,
        details=True,
    )
    report = {
        "checkpoint": str(args.checkpoint),
        "kind": subject.kind,
        **report,
        "latent_box": {**report["latent_box"], "source": subject.latent_source},
    }
    out.mkdir(parents=True, exist_ok=True)
    figure = draw_verify(subject, detail, report, out / "verify.png")
    report["figure"] = str(figure)
    (out / "verify.json").write_text(json.dumps(report, indent=2))
    print(report["verdict"])
    return 0 if report["pass"] else 1


# --------------------------------------------------------------------------------------------
# The checks


def sample_box(
    low: np.ndarray, high: np.ndarray, samples: int, box: float, seed: int = 0
) -> np.ndarray:
    """``samples`` points uniform in the box ``box`` times ``[low, high]`` about its centre.

    A dimension of zero width gets a half-width of ``1e-3`` before scaling. Returns ``(N, d)``
    float64.
    """
    low, high = np.asarray(low, np.float64), np.asarray(high, np.float64)
    centre, half = (low + high) / 2, np.maximum((high - low) / 2, 1e-3) * box
    g = np.random.default_rng(seed)
    return centre + half * g.uniform(-1.0, 1.0, size=(samples, len(low)))


def _check_args(samples: int, box: float, horizon: float | None, rtol: float, atol: float) -> None:
    check_int("--samples", samples, 1)
    check_number("--box", box, 0, strict=True, finite=True)
    if horizon is not None:
        check_number("--horizon", horizon, 0, strict=True, finite=True)
    for name, v in (("--rtol", rtol), ("--atol", atol)):
        check_number(name, v, 0, strict=True, finite=True)


def verify(
    model: StableNODE,
    latent_low: np.ndarray,
    latent_high: np.ndarray,
    grid: np.ndarray | None = None,
    *,
    samples: int = 10_000,
    box: float = 10.0,
    horizon: float | None = None,
    seed: int = 0,
    rtol: float = 1e-4,
    atol: float = 1e-5,
    critical_tol: float = 1e-3,
    rise_tol: float = RISE_TOL,
    decrease_tol: float = DECREASE_TOL,
    progress: bool = False,
    details: bool = False,
) -> dict[str, Any] | tuple[dict[str, Any], dict[str, Any]]:
    """Check Theorem 1 on a trained model (see the module docstring); the report as a dict.

    Arguments:
        model: the StableNODE (left unchanged; the checks run on copies).
        latent_low, latent_high: per-dimension range of latent states seen in training ``(d,)``.
        grid: output-space workspace points ``(M, d)``, started from ``psi^{-1}`` of them.
        samples: random latent starts in the box.
        box: the box's size in multiples of ``[latent_low, latent_high]``.
        horizon: longest integration; ``None``: ``3 ln(max V0 / level) / alpha`` (at least
            ``3 / alpha``), three times what the guaranteed rate ``alpha`` needs.
        seed: seeds the samples.
        rtol, atol: dopri5 tolerances.
        critical_tol: ``|grad V|`` at or below which a state counts as critical.
        rise_tol: allowed climb of ``V`` above its lowest value so far, relative to
            ``max(that value, level)``.
        decrease_tol: relative tolerance of the pointwise check.
        progress: show a progress bar (stderr).
        details: also return the per-start arrays the figure is drawn from.

    Returns:
        The report: counts, fractions, extremes, settings, ``pass``, ``violations`` and the
        one-line ``verdict``; with ``details``, ``(report, arrays)``.
    """
    _check_args(samples, box, horizon, rtol, atol)
    wall0 = time.perf_counter()
    d = model.dim
    latent_low = np.asarray(latent_low, np.float64)
    latent_high = np.asarray(latent_high, np.float64)
    if latent_low.shape != (d,) or latent_high.shape != (d,):
        raise ValueError(
            f"latent_low and latent_high must have shape ({d},), got {latent_low.shape} and "
            f"{latent_high.shape}"
        )
    work = copy.deepcopy(model).float()
    check = copy.deepcopy(model).double()
    dyn = work.dynamics
    level = level_of_E(dyn)

    x_box = sample_box(latent_low, latent_high, samples, box, seed)
    grid = np.zeros((0, d)) if grid is None else np.asarray(grid, np.float64).reshape(-1, d)
    with torch.no_grad():
        check.sync_attractors()
        z = torch.as_tensor(grid, dtype=torch.float64)
        x_grid = z if check.flow is None else check.flow.inverse(z)
    x0 = torch.cat([torch.as_tensor(x_box), x_grid]).float()
    n_all = len(x0)

    # 1. Pointwise, in float64 at the (float32) starts.
    dec = check_decrease(check, x0.double())

    # 2. Trajectories.
    with torch.no_grad():
        V0 = check.dynamics.lyapunov(x0.double())
    V0_max = float(V0[torch.isfinite(V0)].max()) if torch.isfinite(V0).any() else level
    if horizon is None:
        horizon = 3.0 * max(1.0, math.log(max(V0_max / level, 1.0))) / dyn.alpha
    critical_time = min(1.0 / dyn.alpha, horizon / 50)
    settle = functools.partial(
        settle_each,
        horizon=horizon,
        rtol=rtol,
        atol=atol,
        critical_tol=critical_tol,
        critical_time=critical_time,
        stiff=check,
        lyapunov=check.dynamics.lyapunov,
        climb_tol=rise_tol,
    )
    bar = _progress_bar(horizon, n_all, progress)
    try:
        r = settle(work, x0, progress=bar.update if bar is not None else None)
    finally:
        if bar is not None:
            bar.close()
    # float32 rounds off where V barely changes: a start that saw V rise, or whose solve
    # broke down, is solved again in float64 throughout, and that outcome counts.
    again = (~r.finite | r.dropped).nonzero().squeeze(-1)
    if again.numel():
        r64 = settle(check, x0[again].double())
        r = _replace_rows(r, again, r64)
    report = build_report(
        r,
        dec,
        model=work,
        x_box=x_box,
        grid_points=len(grid),
        latent_low=latent_low,
        latent_high=latent_high,
        V0_max=V0_max,
        horizon=horizon,
        critical_time=critical_time,
        float64_reruns=int(again.numel()),
        settings={"samples": samples, "box": box, "seed": seed, "rtol": rtol, "atol": atol},
        rise_tol=rise_tol,
        decrease_tol=decrease_tol,
    )
    report["wall_seconds"] = round(time.perf_counter() - wall0, 2)
    if not details:
        return report
    detail = {"x_box": x_box, "x_grid": x_grid.float(), "result": r, "model": work, "check": check}
    return report, detail


def _replace_rows(r: SettleResult, rows: Tensor, sub: SettleResult) -> SettleResult:
    """``r`` with the starts ``rows`` replaced by ``sub``'s (in ``r``'s dtypes)."""
    fields = {}
    for f in dataclasses.fields(r):
        a, b = getattr(r, f.name), getattr(sub, f.name)
        if isinstance(a, Tensor):
            a = a.clone()
            a[rows] = b.to(a.dtype)
        elif f.name in ("nfe", "evaluations"):
            a = a + b
        fields[f.name] = a
    return SettleResult(**fields)


class _Bar:
    def __init__(self, total: float, starts: int) -> None:
        from tqdm.auto import tqdm

        self.bar = tqdm(total=round(total, 3), desc="verify", unit="t", dynamic_ncols=True)
        self.bar.set_postfix(active=starts)

    def update(self, t: float, active: int) -> None:
        self.bar.update(round(t, 3) - self.bar.n)
        self.bar.set_postfix(active=active)

    def close(self) -> None:
        self.bar.close()


def _progress_bar(total: float, starts: int, show: bool) -> _Bar | None:
    return _Bar(total, starts) if show else None
