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

Models:

- ``lift`` checkpoints (``stablenode train``): output :math:`z` = end-effector position and
  velocity (and gripper) in model units. Training latent range: the checkpoint's
  ``latent_range``; older checkpoints lack it, and the range of :math:`\psi^{-1}` over the
  output box (workspace positions, velocities in ``[-1, 1]`` model units, one RMS of the
  training velocities, gripper in ``[-1, 1]``) is used instead. Workspace: the box spanning the
  cube rectangle at the attractors' height and the demos' start region around the Panda's home
  end-effector position :data:`LIFT_HOME` (demos start within 3 cm of it), padded by 3 cm; the
  grid has zero velocity (and an open gripper).
- ``lasa`` checkpoints (``stablenode demo`` and ``stablenode lasa``): output = normalized
  position, latent = output for the paper's identity maps, :math:`\psi^{-1}` of it for the
  default recipe's flow; the workspace grid covers :math:`[-1.2, 1.2]^2` in normalized units,
  the default training range (when the checkpoint has none) :math:`[-1, 1]^2`.

Writes ``OUT/verify.json`` and ``OUT/verify.png`` (sampled trajectories in output space: the
workspace-grid starts on top, box starts below) and prints a one-line verdict.

References:
    Sochopoulos, Gienger and Vijayakumar. Learning Deep Dynamical Systems using Stable Neural
    ODEs, eq. (4), Theorem 1 and its proof (Appendix A).
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import math
import textwrap
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from stablenode_policy.checks import check_int, check_number
from stablenode_policy.model import StableNODE
from stablenode_policy.solvers import integrate_each
from stablenode_policy.theorem1 import SettleResult, check_decrease, level_of_E, settle_each

__all__ = [
    "DECREASE_TOL",
    "LIFT_HOME",
    "RISE_TOL",
    "Subject",
    "add_arguments",
    "load_subject",
    "run",
    "sample_box",
    "verify",
]

#: Relative tolerance of the pointwise decrease check (float64 round-off is ~1e-15 of the
#: cancelling terms; this leaves room for ill-conditioned points near critical points of V).
DECREASE_TOL = 1e-8
#: Allowed climb of V above its lowest value so far outside the sublevel set, as a fraction of
#: max(that value, 1/(s alpha)): the solver's slack. An error of rtol = 1e-4 in x moves a V of
#: polynomial degree ~10 (a product of five quadratic-like factors) by up to ~1e-3 relative.
RISE_TOL = 1e-3
#: World position (m) of the Panda's end effector at reset in Lift; demos start around it.
LIFT_HOME = (-0.11, 0.0, 1.01)
_LIFT_START_RADIUS = 0.03
_LIFT_PAD = 0.03
_LIFT_VEL_RANGE = 1.0
_LASA_WORKSPACE = 1.2
_PLOTTED = 32  # box starts drawn in the figure
_PLOTTED_GRID = 49  # grid starts drawn


@dataclasses.dataclass
class Subject:
    """A model to verify and how to read its spaces.

    Attributes:
        kind: ``"lift"`` or ``"lasa"`` (or any label for a model built in code).
        model: the StableNODE.
        latent_low, latent_high: per-dimension range of latent states seen in training ``(d,)``.
        latent_source: where that range came from.
        grid_z: output-space workspace grid ``(M, d)``.
        to_plot: output ``(..., d)`` to plotted coordinates ``(..., P)``.
        panels: ``(i, j, x label, y label)`` per figure column: the plotted coordinates drawn.
        attractors: attractors in plotted coordinates ``(K, P)``.
        tail: ODE time each drawn path continues after it entered the sublevel set of
            :math:`E` (figure only).
    """

    kind: str
    model: StableNODE
    latent_low: np.ndarray
    latent_high: np.ndarray
    latent_source: str
    grid_z: np.ndarray
    to_plot: Callable[[np.ndarray], np.ndarray]
    panels: list[tuple[int, int, str, str]]
    attractors: np.ndarray
    tail: float = 1.0


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", required=True, help="model.pt of stablenode train or demo")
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
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="output folder (default: the checkpoint's)")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (default: 1)")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")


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
    figure = _plot(subject, detail, report, out / "verify.png")
    report["figure"] = str(figure)
    (out / "verify.json").write_text(json.dumps(report, indent=2))
    print(report["verdict"])
    return 0 if report["pass"] else 1


# --------------------------------------------------------------------------------------------
# Loading


def load_subject(path: str | Path, grid: int | None = None) -> Subject:
    """Restore a ``lift`` or ``lasa`` checkpoint and its workspace.

    Arguments:
        path: the checkpoint.
        grid: points per axis of the workspace grid; ``None`` for the kind's default.

    Raises:
        FileNotFoundError: no such file.
        CheckpointError: not a usable checkpoint, or of another kind.
    """
    from stablenode_policy.checkpoint import CheckpointError, load_checkpoint

    ckpt = load_checkpoint(path)
    kind = ckpt["kind"]
    if grid is not None and (isinstance(grid, bool) or grid < 0 or grid == 1):
        raise ValueError(f"--grid must be 0 (none) or >= 2 points per axis, got {grid}")
    try:
        if kind == "lift":
            subject = _lift_subject(ckpt, grid)
        elif kind == "lasa":
            subject = _lasa_subject(ckpt, grid)
        else:
            raise CheckpointError(f"{path}: cannot verify a {kind!r} checkpoint (lift or lasa)")
    except (KeyError, TypeError) as e:
        raise CheckpointError(f"{path}: bad model_config or normalization: {e}") from None
    except RuntimeError as e:
        raise CheckpointError(f"{path}: weights do not fit the model: {e}") from None
    subject.model.eval()
    return subject


def _latent_range(ckpt: dict[str, Any], d: int) -> tuple[np.ndarray, np.ndarray] | None:
    rng = ckpt.get("latent_range")
    if rng is None:
        return None
    low = np.asarray(rng["low"], dtype=np.float64)
    high = np.asarray(rng["high"], dtype=np.float64)
    if low.shape != (d,) or high.shape != (d,) or not np.all(np.isfinite(low) & (low <= high)):
        raise TypeError(f"latent_range must hold finite low <= high of length {d}")
    return low, high


def _load_without_encoder(model: StableNODE, state: dict[str, Tensor]) -> None:
    """Load every weight but the image encoder's, which plays no part in the certificate (a
    checkpoint from an older encoder layout still verifies)."""
    missing, unexpected = model.load_state_dict(state, strict=False)
    bad = [k for k in (*missing, *unexpected) if not k.startswith("encoder.")]
    if bad:
        raise RuntimeError(f"missing or unexpected weights {bad}")


def _lasa_subject(ckpt: dict[str, Any], grid: int | None) -> Subject:
    from stablenode_policy.lasa_model import build_lasa_model

    model = build_lasa_model(ckpt["model_config"])
    model.load_state_dict(ckpt["state_dict"])
    d = model.dim
    rng = _latent_range(ckpt, d)
    source = "checkpoint latent_range"
    if rng is None:
        rng, source = (-np.ones(d), np.ones(d)), "default [-1, 1] (normalized demos)"
    n = 30 if grid is None else grid
    axes = [np.linspace(-_LASA_WORKSPACE, _LASA_WORKSPACE, n)] * d
    grid_z = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, d) if n else None
    duration = float(ckpt.get("duration", 5.0))
    return Subject(
        kind="lasa",
        model=model,
        latent_low=rng[0],
        latent_high=rng[1],
        latent_source=source,
        grid_z=np.zeros((0, d)) if grid_z is None else grid_z,
        to_plot=lambda z: np.asarray(z)[..., :2],
        panels=[(0, 1, "x (normalized)", "y (normalized)")],
        attractors=_output_attractors(model)[:, :2],
        tail=20.0 * duration,
    )


def _output_attractors(model: StableNODE) -> np.ndarray:
    with torch.no_grad():
        return model.decode(model.latent_attractors()).numpy()


def _lift_subject(ckpt: dict[str, Any], grid: int | None) -> Subject:
    from stablenode_policy.lift.model import (
        GRASP_HEIGHT,
        LiftModelConfig,
        OutputNormalization,
        attractor_positions,
        build_lift_model,
    )

    config = LiftModelConfig.from_dict(ckpt["model_config"])
    norm = OutputNormalization.from_dict(ckpt["normalization"])
    model = build_lift_model(config, norm)
    _load_without_encoder(model, ckpt["state_dict"])
    d = config.dim
    attractors = attractor_positions(config)
    height = GRASP_HEIGHT + (config.lift_height if config.gripper == "learned" else 0.0)
    home = np.asarray(LIFT_HOME)
    corners = np.array(
        [
            [config.x_range[0], config.y_range[0], height],
            [config.x_range[1], config.y_range[1], height],
            home - _LIFT_START_RADIUS,
            home + _LIFT_START_RADIUS,
        ]
    )
    lo, hi = corners.min(0) - _LIFT_PAD, corners.max(0) + _LIFT_PAD

    def outputs(pos: np.ndarray, vel: np.ndarray, grip: np.ndarray) -> np.ndarray:
        z = norm.encode(pos, np.zeros_like(pos))
        z[:, 3:6] = vel
        return np.concatenate([z, grip[:, None]], 1) if d == 7 else z

    n = 10 if grid is None else grid
    if n:
        axes = [np.linspace(lo[k], hi[k], n) for k in range(3)]
        pos = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
        grid_z = outputs(pos, np.zeros_like(pos), -np.ones(len(pos)))
    else:
        grid_z = np.zeros((0, d))
    rng = _latent_range(ckpt, d)
    source = "checkpoint latent_range"
    if rng is None:
        # psi^{-1} of the output box: random points and every corner.
        g = np.random.default_rng(0)
        n_rand = 20_000
        u = g.uniform(size=(n_rand, 7))
        box_corners = np.array(np.meshgrid(*[[0.0, 1.0]] * 7, indexing="ij")).reshape(7, -1).T
        u = np.concatenate([u, box_corners])
        pos = lo + (hi - lo) * u[:, :3]
        vel = _LIFT_VEL_RANGE * (2 * u[:, 3:6] - 1)
        z = outputs(pos, vel, 2 * u[:, 6] - 1)
        with torch.no_grad():
            x = model.flow.inverse(torch.as_tensor(z, dtype=torch.float32)).double().numpy()
        rng = x.min(0), x.max(0)
        source = (
            "flow inverse of the output box (workspace positions, velocities in "
            f"[-{_LIFT_VEL_RANGE:g}, {_LIFT_VEL_RANGE:g}] model units); the checkpoint has no "
            "latent_range"
        )
    return Subject(
        kind="lift",
        model=model,
        latent_low=rng[0],
        latent_high=rng[1],
        latent_source=source,
        grid_z=grid_z,
        to_plot=norm.positions,
        panels=[(0, 1, "x (m)", "y (m)"), (0, 2, "x (m)", "z (m)")],
        attractors=attractors,
        tail=1.0,
    )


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
    bad = dec["checked"] & dec["finite"] & (dec["excess"] > decrease_tol * dec["scale"])
    rel_excess = torch.where(
        dec["checked"] & dec["finite"], dec["excess"] / dec["scale"].clamp(min=1e-300), -np.inf
    )

    # 2. Trajectories.
    with torch.no_grad():
        V0 = check.dynamics.lyapunov(x0.double())
    V0_max = float(V0[torch.isfinite(V0)].max()) if torch.isfinite(V0).any() else level
    if horizon is None:
        horizon = 3.0 * max(1.0, math.log(max(V0_max / level, 1.0))) / dyn.alpha
    critical_time = min(1.0 / dyn.alpha, horizon / 50)
    bar = _progress_bar(horizon, n_all, progress)
    try:
        r = settle_each(
            work,
            x0,
            horizon=horizon,
            rtol=rtol,
            atol=atol,
            critical_tol=critical_tol,
            critical_time=critical_time,
            stiff=check,
            lyapunov=check.dynamics.lyapunov,
            climb_tol=rise_tol,
            progress=bar.update if bar is not None else None,
        )
    finally:
        if bar is not None:
            bar.close()
    # float32 rounds off where V barely changes: a start that saw V rise, or whose solve
    # broke down, is solved again in float64 throughout, and that outcome counts.
    again = (~r.finite | r.dropped).nonzero().squeeze(-1)
    if again.numel():
        r64 = settle_each(
            check,
            x0[again].double(),
            horizon=horizon,
            rtol=rtol,
            atol=atol,
            critical_tol=critical_tol,
            critical_time=critical_time,
            stiff=check,
            climb_tol=rise_tol,
        )
        r = _replace_rows(r, again, r64)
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
        "dim": d,
        "alpha": dyn.alpha,
        "eps": dyn.eps,
        "s": dyn.s,
        "level": level,
        "samples": samples,
        "box": box,
        "grid_points": len(grid),
        "starts": n_all,
        "seed": seed,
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
            "rtol": rtol,
            "atol": atol,
            "dtype": "float32",
            "V_dtype": "float64",
        },
        "in_E": n_E,
        "in_E_fraction": n_E / n_all,
        "in_E_at_start": n_E0,
        "attractor_counts": _nearest_attractor(r, work),
        "near_critical": n_crit,
        "near_critical_fraction": n_crit / n_all,
        "critical_points": _cluster(r, work, n_max=10),
        "unsettled": int(unsettled.sum()),
        "nonfinite": int(nonfinite.sum()),
        "dropped_for_rise": int(r.dropped.sum()),
        "float64_reruns": int(again.numel()),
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
        "wall_seconds": round(time.perf_counter() - wall0, 2),
    }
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


# --------------------------------------------------------------------------------------------
# The figure


def _plot(subject: Subject, detail: dict[str, Any], report: dict[str, Any], path: Path) -> Path:
    """Sampled trajectories in output space, each drawn until it entered the sublevel set of
    :math:`E` (or stopped) and then for ``subject.tail`` more."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    model: StableNODE = detail["model"]
    check: StableNODE = detail["check"]
    r: SettleResult = detail["result"]
    n_box, n_grid = len(detail["x_box"]), len(detail["x_grid"])
    pick_grid = np.unique(np.linspace(0, n_grid - 1, min(_PLOTTED_GRID, n_grid)).astype(int))
    rows = [
        ("workspace-grid starts", n_box + pick_grid),
        (f"starts in the box x{report['box']:g}", np.arange(min(_PLOTTED, n_box))),
    ]
    stop = torch.where(torch.isfinite(r.t_settled), r.t_settled, r.t_final).double()
    fig, axes = plt.subplots(
        2, len(subject.panels), figsize=(5.5 * len(subject.panels), 10), squeeze=False
    )
    x0_all = torch.cat([torch.as_tensor(detail["x_box"]).float(), detail["x_grid"]])
    for row, (label, idx) in enumerate(rows):
        if len(idx) == 0:
            for ax in axes[row]:
                ax.set_axis_off()
            continue
        idx_t = torch.as_tensor(idx)
        paths = integrate_each(model, x0_all[idx_t], stop[idx_t] + subject.tail, stiff=check)
        drawn = []
        for _, x in paths:
            with torch.no_grad():
                z = check.decode(x).numpy()
            if np.isfinite(z).all():
                drawn.append(subject.to_plot(z))
        t_max = float((stop[idx_t] + subject.tail).max())
        for ax, (i, j, xl, yl) in zip(axes[row], subject.panels, strict=True):
            for q in drawn:
                ax.plot(q[:, i], q[:, j], lw=0.8, color="#4878a8", alpha=0.8)
            if drawn:
                starts = np.array([q[0] for q in drawn])
                ends = np.array([q[-1] for q in drawn])
                ax.plot(starts[:, i], starts[:, j], "o", ms=3, color="#555555", label="start")
                ax.plot(ends[:, i], ends[:, j], "x", ms=5, color="#d62728", label="end")
            ax.plot(
                subject.attractors[:, i],
                subject.attractors[:, j],
                "*",
                ms=13,
                color="#7CFC00",
                mec="k",
                label="attractors",
            )
            ax.set(xlabel=xl, ylabel=yl, title=f"{label}, t up to {t_max:.3g}")
            ax.legend(loc="best", fontsize=8)
    fig.suptitle(textwrap.fill(report["verdict"], 60 * len(subject.panels)), fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
