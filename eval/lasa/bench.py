"""``stablenode lasa``: the paper's LASA comparison of StableNODE, DSD and EF (its Fig. 5).

Each (shape, method, seed) is trained and scored by :mod:`.lasa_train` and written as one record
(:mod:`.lasa_records`); a pair with a record is skipped on re-run. ``--backend ray`` runs one
Ray task per (shape, method, seed), each on one torch thread like the local loop, so the
records are the same; ``--seeds N`` adds the mean and spread over seeds to the summary. At the
end ``stablenode verify`` runs on every StableNODE checkpoint not verified yet
(:mod:`.lasa_certify`) and the tables and figures of :mod:`.lasa_report` are rewritten.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from stablenode_policy.datasets.lasa import (
    SHAPES,
    SINGLE_SHAPES,
    load_shape,
)
from stablenode_policy.eval.lasa.records import (
    checkpoint_path,
    load_records,
    method_label,
    parse_names,
    parse_sampling,
    record_path,
    sampling_folder,
    write_record,
)
from stablenode_policy.eval.lasa.report import summarize, summarize_sampling
from stablenode_policy.eval.lasa.training import (
    DEFAULT_STEPS,
    EVAL_HORIZON,
    EVAL_SAMPLES,
    METHODS,
    evaluate_lasa,
    save_lasa_checkpoint,
    train_lasa,
)
from stablenode_policy.lasa_model import LASA_RECIPES
from stablenode_policy.options import OPTIONS, add_options

__all__ = ["BACKENDS", "add_arguments", "run", "run_benchmark", "run_pair"]

BACKENDS: tuple[str, ...] = ("local", "ray")


def run_pair(
    shape_name: str,
    method: str,
    steps: int | None = None,
    points: int = 100,
    seed: int = 0,
    progress: bool = False,
    sampling: tuple[str, int] | None = None,
    variant: str = "default",
    checkpoint: str | Path | None = None,
) -> dict[str, Any]:
    r"""Train and score one (shape, method, seed); its record (one Ray task, or one step of
    the local loop). It writes nothing but the StableNODE checkpoint, to ``checkpoint``
    when given: on a cluster the record comes back to the caller.

    Besides the scores the record holds how close each reproduction ends to the attractor
    (``end_distance_mm``, at twice the mean demo duration), the shape's extent (the largest
    distance of a demo point from the attractor) and, for StableNODE, how far Theorem 1's
    sublevel set :math:`\{V \le 1/(s\alpha)\}` reaches from the attractor
    (:func:`~stablenode_policy.theorem1.sublevel_radius`, ``certificate``)."""
    from stablenode_policy.theorem1 import level_of_E, sublevel_radius

    torch.set_num_threads(1)
    wall0 = time.perf_counter()
    shape = load_shape(shape_name)
    trained = train_lasa(
        method,
        shape,
        steps,
        points,
        seed=seed,
        progress=progress,
        sampling=sampling,
        variant=variant,
    )
    repro_n, dtw, fd = evaluate_lasa(trained)
    scale = shape.normalization.scale
    extent = float(np.linalg.norm(shape.normalized(), axis=-1).max() * scale)
    ends = np.linalg.norm(repro_n[:, -1], axis=-1) * scale
    certificate = None
    if method == "stablenode":
        rho, radius = sublevel_radius(trained.model)
        certificate = {
            "level": level_of_E(trained.model.dynamics),
            "latent_radius": rho,
            "radius_mm": radius * scale,
            "radius_over_extent": radius * scale / extent,
        }
        if checkpoint is not None:
            save_lasa_checkpoint(trained, checkpoint, seed=seed)
    record = {
        "shape": shape_name,
        "method": method_label(method, variant),
        "dtw_mm": dtw,
        "frechet_mm": fd,
        "median_dtw_mm": float(np.median(dtw)),
        "median_frechet_mm": float(np.median(fd)),
        "train_seconds": round(trained.train_seconds, 3),
        "wall_seconds": round(time.perf_counter() - wall0, 3),
        "final_loss": trained.losses[-1] if trained.losses else None,
        "end_distance_mm": ends.tolist(),
        "max_end_distance_mm": float(ends.max()),
        "extent_mm": extent,
        "certificate": certificate,
        "seed": seed,
        "sampling": None if sampling is None else f"{sampling[0]}:{sampling[1]}",
        "settings": trained.settings,
        "evaluation": {
            "horizon_x_mean_duration": EVAL_HORIZON,
            "samples": EVAL_SAMPLES,
            "against": "full 1000-sample demos, mm",
        },
        "finished_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    return record


def run_benchmark(
    shapes: Sequence[str],
    methods: Sequence[str],
    out: str | Path,
    steps: int | None = None,
    points: int = 100,
    seeds: Sequence[int] = (0,),
    progress: bool = True,
    backend: str = "local",
    address: str | None = None,
    workers: int = 2,
    samplings: Sequence[tuple[str, int] | None] = (None,),
    variant: str = "default",
) -> list[Path]:
    """Train and score every (shape, method, seed) without a record yet; returns the records
    written now. Records are written atomically, so an interrupted run leaves none half-done.
    StableNODE's recipe is ``variant``; its checkpoints go to :func:`checkpoint_path`.

    ``backend="local"`` runs them one after another in this process; ``"ray"`` runs one Ray
    task per triple (on the cluster at ``address``, or on a local instance with ``workers``
    CPUs). Each task trains on one torch thread, so the records are the same either way.
    """
    from tqdm.auto import tqdm

    if backend not in BACKENDS:
        raise ValueError(f"--backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    if address is not None and backend != "ray":
        raise ValueError("--address only applies to --backend ray")
    out = Path(out)
    todo = [
        (s, m, seed, sampling)
        for sampling in samplings
        for seed in seeds
        for s in shapes
        for m in methods
        if not record_path(
            sampling_folder(out, sampling), s, method_label(m, variant), seed
        ).exists()
    ]

    def ckpt(shape_name: str, method: str, seed: int, sampling: Any) -> Path | None:
        if method != "stablenode":
            return None
        folder = sampling_folder(out, sampling)
        return checkpoint_path(folder, shape_name, method_label(method, variant), seed)

    bar = tqdm(total=len(todo), desc="lasa", disable=not progress, dynamic_ncols=True)
    written = []
    if backend == "local":
        for shape_name, method, seed, sampling in todo:
            bar.set_postfix(shape=shape_name, method=method, seed=seed)
            record = run_pair(
                shape_name,
                method,
                steps,
                points,
                seed,
                progress,
                sampling,
                variant,
                ckpt(shape_name, method, seed, sampling),
            )
            written.append(write_record(out, record))
            bar.update(1)
    else:
        from stablenode_policy.eval.cluster import ray_session

        with ray_session(address, workers) as ray:
            task = ray.remote(num_cpus=1)(run_pair)
            pending = [
                task.remote(
                    s, m, steps, points, seed, False, sampling, variant, ckpt(s, m, seed, sampling)
                )
                for s, m, seed, sampling in todo
            ]
            while pending:
                done, pending = ray.wait(pending, num_returns=1)
                written.append(write_record(out, ray.get(done[0])))
                bar.update(1)
    bar.close()
    return written


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--shapes",
        default="all",
        help="'all' (30 shapes), 'single' (the 26 single patterns) or names, e.g. Angle,Sine",
    )
    p.add_argument(
        "--methods", default=",".join(METHODS), help=f"comma-separated: {', '.join(METHODS)}"
    )
    p.add_argument(
        "--steps",
        type=int,
        default=None,
        help="training steps of every method (default: "
        + ", ".join(f"{m} {n}" for m, n in DEFAULT_STEPS.items())
        + ")",
    )
    p.add_argument("--points", type=int, default=100, help="training samples per demo")
    OPTIONS["out"].add(p, default=Path("runs/lasa"), help="folder for records and summary")
    OPTIONS["seed"].add(p, help="first seed")
    p.add_argument(
        "--seeds", type=int, default=1, help="train every pair with seeds SEED .. SEED+N-1"
    )
    add_options(p, "backend", "address")
    OPTIONS["workers"].add(p, help="CPUs of a local Ray instance")
    p.add_argument(
        "--variant",
        choices=tuple(LASA_RECIPES),
        default="default",
        help="StableNODE's recipe: 'default' (what wins here, records under OUT/stablenode), "
        "'paper' (the paper's LASA settings as written, under OUT/stablenode-paper) or an "
        "ablation that takes one change back (under OUT/stablenode-VARIANT) (default: default)",
    )
    p.add_argument(
        "--sampling",
        help="comma-separated uniform:N or irregular:N: every method trains on N samples per "
        "demo (evenly spaced, or at random times), records under OUT/MODE-N, and "
        "OUT/sampling.md and sampling.png compare them (default: the benchmark's settings)",
    )
    p.add_argument(
        "--no-verify",
        action="store_true",
        help="skip stablenode verify on the StableNODE checkpoints not verified yet (run by "
        "default; its verdict goes into each record and OUT/certificates.md)",
    )
    p.add_argument(
        "--tables-only",
        action="store_true",
        help="train and verify nothing: rewrite OUT's tables and figures from its records",
    )
    add_options(p, "no_progress")


def write_tables(
    out: str | Path, samplings: list[tuple[str, int] | None], verify: bool, progress: bool
) -> Path:
    """After a run: ``verify`` the StableNODE checkpoints not verified yet, then rewrite
    ``OUT``'s tables and figures from its records (``summary.md``, ``per_shape.md``,
    ``common.md``, ``variants.md``, ``certificates.md`` and the box plots; with samplings,
    each one's summary and ``sampling.md``). Returns the summary's path."""
    out = Path(out)
    if samplings != [None]:
        for sampling in samplings:
            summarize(sampling_folder(out, sampling))
        return summarize_sampling(out, samplings)[0]
    from stablenode_policy.eval.lasa.certify import certificate_table, certify
    from stablenode_policy.eval.lasa.report import (
        common_summary,
        per_shape_table,
        plot_seed_boxplots,
        variants_summary,
    )

    if verify:
        certify(out, progress=progress)
    md, _ = summarize(out)
    (out / "per_shape.md").write_text(per_shape_table(out))
    (out / "common.md").write_text(common_summary(out))
    variants = variants_summary(out)
    if variants:
        (out / "variants.md").write_text(variants)
    plot_seed_boxplots(out, out / "boxplots_seeds.png")
    if any(r["method"] == "stablenode" for r in load_records(out)):
        (out / "certificates.md").write_text(certificate_table(out))
    return md


def run(args: argparse.Namespace) -> int:
    if args.shapes.strip() == "single":
        shapes = list(SINGLE_SHAPES)
    else:
        shapes = parse_names(args.shapes, SHAPES, "shape(s)")
    methods = parse_names(args.methods, METHODS, "method(s)")
    if args.steps is not None and args.steps < 0:
        raise ValueError(f"--steps must be >= 0, got {args.steps}")
    if not 2 <= args.points <= 1000:
        raise ValueError(f"--points must be in [2, 1000], got {args.points}")
    samplings = [None] if args.sampling is None else parse_sampling(args.sampling)
    for name in ("seeds", "workers"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name} must be >= 1, got {getattr(args, name)}")
    torch.set_num_threads(1)
    if args.tables_only:
        md = write_tables(args.out, samplings, verify=False, progress=False)
        print(md.read_text())
        return 0
    written = run_benchmark(
        shapes,
        methods,
        args.out,
        steps=args.steps,
        points=args.points,
        seeds=range(args.seed, args.seed + args.seeds),
        progress=not args.no_progress,
        backend=args.backend,
        address=args.address,
        workers=args.workers,
        samplings=samplings,
        variant=args.variant,
    )
    md = write_tables(args.out, samplings, not args.no_verify, not args.no_progress)
    skipped = len(shapes) * len(methods) * args.seeds * len(samplings) - len(written)
    print(f"lasa: {len(written)} pair(s) trained, {skipped} already done; {md}")
    print(md.read_text())
    return 0
