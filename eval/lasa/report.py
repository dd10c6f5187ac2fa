"""Reports of a ``stablenode lasa`` run: ``summary.md`` with the paper's Fig. 5 box plots
(:func:`summarize`), the sampling comparison, the per-shape table, box plots over seeds, and
demos against reproductions with streamlines, one panel per method.

Every function reads only the records (and, for the figure, retrains nothing: it reruns the
training of the named shapes with the records' own settings, see :func:`plot_shapes`).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from stablenode_policy.eval.lasa.records import RECORD_METHODS, load_records, sampling_folder
from stablenode_policy.eval.lasa.training import METHODS
from stablenode_policy.records import save_figure

__all__ = [
    "common_summary",
    "variants_summary",
    "per_shape_table",
    "plot_seed_boxplots",
    "plot_shapes",
    "summarize",
    "summarize_sampling",
]


def _by_method_shape(out: str | Path) -> dict[str, dict[str, list[dict[str, Any]]]]:
    table: dict[str, dict[str, list[dict[str, Any]]]] = {}
    for r in load_records(out):
        if r.get("sampling") is None:
            table.setdefault(r["method"], {}).setdefault(r["shape"], []).append(r)
    return table


def per_shape_table(out: str | Path) -> str:
    """Markdown: one row per shape, each method's median DTWD and FD (mm) of the shape's 7
    demos, averaged over the seeds done (in brackets when fewer than the most seeds of any
    method); the best of each row in bold."""
    table = _by_method_shape(out)
    methods = [m for m in METHODS if m in table]
    shapes = sorted({s for m in methods for s in table[m]})
    most = max((len(rs) for m in methods for rs in table[m].values()), default=0)
    head = " | ".join(f"{m} DTWD" for m in methods) + " | " + " | ".join(f"{m} FD" for m in methods)
    lines = [f"| shape | {head} |", "|---|" + "---:|" * (2 * len(methods))]
    for shape in shapes:
        cells = []
        for key, digits in (("median_dtw_mm", 0), ("median_frechet_mm", 2)):
            values = {
                m: (np.mean([r[key] for r in table[m][shape]]), len(table[m][shape]))
                for m in methods
                if shape in table[m]
            }
            best = min(v for v, _ in values.values())
            for m in methods:
                if m not in values:
                    cells.append("-")
                    continue
                v, n = values[m]
                text = f"{v:.{digits}f}" + ("" if n == most else f" ({n})")
                cells.append(f"**{text}**" if v == best and len(values) > 1 else text)
        lines.append(f"| {shape} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def common_summary(out: str | Path, methods: Sequence[str] = METHODS) -> str:
    """Markdown: the pooled comparison of ``methods`` (default: the benchmark's three, with
    StableNODE's default recipe) restricted to the (shape, seed) pairs that every one of them
    has a record of, so that a run still in progress compares like with like. Per method: the
    pairs, the pooled median and std of DTWD and FD over their demos, the mean over seeds of
    each seed's pooled median (with the std over seeds), and the training seconds (median and
    max)."""
    table = _by_method_shape(out)
    methods = [m for m in methods if m in table]
    keys = [{(r["shape"], r["seed"]) for rs in table[m].values() for r in rs} for m in methods]
    common = set.intersection(*keys) if keys else set()
    shapes = sorted({s for s, _ in common})
    seeds = sorted({seed for _, seed in common})
    lines = [
        f"Pairs every method has: {len(shapes)} shapes x seeds {seeds} ({len(common)} per "
        "method). DTWD and FD in mm, pooled over their demos (7 per shape).",
        "",
        "| method | median DTWD | std DTWD | median FD | std FD | seed medians DTWD | "
        "seed medians FD | train s median | train s max |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for m in methods:
        rs = [r for rr in table[m].values() for r in rr if (r["shape"], r["seed"]) in common]
        if not rs:
            continue
        dtw = np.concatenate([r["dtw_mm"] for r in rs])
        fd = np.concatenate([r["frechet_mm"] for r in rs])
        per_seed = np.array(
            [
                [
                    np.median(np.concatenate([r[k] for r in rs if r["seed"] == seed]))
                    for k in ("dtw_mm", "frechet_mm")
                ]
                for seed in seeds
            ]
        )
        secs = np.array([r["train_seconds"] for r in rs])
        lines.append(
            f"| {m} | {np.median(dtw):.1f} | {np.std(dtw):.1f} | {np.median(fd):.2f} | "
            f"{np.std(fd):.2f} | {per_seed[:, 0].mean():.1f} +- {per_seed[:, 0].std():.1f} | "
            f"{per_seed[:, 1].mean():.2f} +- {per_seed[:, 1].std():.2f} | "
            f"{np.median(secs):.1f} | {secs.max():.1f} |"
        )
    return "\n".join(lines) + "\n"


def variants_summary(out: str | Path) -> str:
    """Markdown: every StableNODE variant with records in ``out`` (``stablenode-paper``, the
    ablations) against the default recipe on the pairs both have (:func:`common_summary` of
    the two); empty if there is none."""
    variants = [m for m in _by_method_shape(out) if m.startswith("stablenode-")]
    blocks = [common_summary(out, ("stablenode", m)) for m in RECORD_METHODS if m in variants]
    return "\n".join(blocks)


def plot_seed_boxplots(out: str | Path, path: str | Path) -> Path:
    """Fig. 5 of the paper, over seeds: for each method a box of the per-demo DTWD and FD of
    every shape and seed (log scale), and beside each box the pooled median of every seed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    table = _by_method_shape(out)
    methods = [m for m in RECORD_METHODS if m in table]
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.2), constrained_layout=True)
    for ax, key, label in zip(
        axes, ("dtw_mm", "frechet_mm"), ("DTWD (mm)", "Frechet distance (mm)"), strict=True
    ):
        data = [np.concatenate([r[key] for rs in table[m].values() for r in rs]) for m in methods]
        ax.boxplot(data, tick_labels=methods, showfliers=True, flierprops={"ms": 2})
        for i, m in enumerate(methods, start=1):
            records = [r for rs in table[m].values() for r in rs]
            seeds = sorted({r["seed"] for r in records})
            medians = [
                np.median(np.concatenate([r[key] for r in records if r["seed"] == s]))
                for s in seeds
            ]
            ax.plot([i + 0.3] * len(medians), medians, "D", color="C3", ms=4)
        ax.set(ylabel=label, yscale="log", title=label.split(" (")[0] + " (diamonds: seed medians)")
        ax.grid(axis="y", alpha=0.3)
    return save_figure(fig, path)


def plot_shapes(out: str | Path, shapes: Sequence[str], path: str | Path, seed: int = 0) -> Path:
    """Demos (red) against reproductions (white dashes) over the field's streamlines, one row per
    shape and one column per method, for the records of ``seed``. StableNODE comes from its
    checkpoint; the baselines keep no weights, so they are trained again with the record's
    steps and seed (one thread: the same weights as the record's run)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import torch

    from stablenode_policy.datasets.lasa import load_shape
    from stablenode_policy.eval.certificate.subjects import load_subject
    from stablenode_policy.eval.lasa.records import checkpoint_path
    from stablenode_policy.eval.lasa.training import evaluate_lasa, train_lasa

    out = Path(out)
    table = _by_method_shape(out)
    methods = [m for m in ("stablenode", "dsd", "ef") if m in table]
    torch.set_num_threads(1)
    fig, axes = plt.subplots(
        len(shapes), len(methods), figsize=(3.4 * len(methods), 3.4 * len(shapes)), squeeze=False
    )
    for i, name in enumerate(shapes):
        shape = load_shape(name)
        demos = shape.normalized()
        for j, method in enumerate(methods):
            ax = axes[i, j]
            rec = next((r for r in table[method].get(name, []) if r["seed"] == seed), None)
            if rec is None:
                ax.set_axis_off()
                continue
            if method == "stablenode":
                model = load_subject(checkpoint_path(out, name, method, seed)).model
                trained = _Reloaded(method, shape, model)
            else:
                trained = train_lasa(
                    method, shape, steps=rec["settings"]["steps"], seed=seed, progress=False
                )
            repro, _, _ = evaluate_lasa(trained)
            _streamlines(ax, trained, method)
            for k in range(len(demos)):
                ax.plot(demos[k, :, 0], demos[k, :, 1], color="#e8483b", lw=1.8)
                ax.plot(repro[k, :, 0], repro[k, :, 1], "--", color="white", lw=1.1)
            ax.plot(0, 0, marker="*", color="#7CFC00", ms=11, mec="k")
            ax.set(xlim=(-1.2, 1.2), ylim=(-1.2, 1.2), aspect="equal", xticks=[], yticks=[])
            ax.set_title(
                f"{name}: {method}\nDTWD {rec['median_dtw_mm']:.0f}, FD "
                f"{rec['median_frechet_mm']:.2f} mm",
                fontsize=9,
            )
    fig.tight_layout()
    return save_figure(fig, path, dpi=100)


class _Reloaded:
    """A StableNODE restored from its checkpoint, shaped as a ``TrainedLasa`` for scoring."""

    def __init__(self, method: str, shape: Any, model: Any) -> None:
        import torch

        self.method, self.shape, self.model = method, shape, model

        def reproduce(x0: np.ndarray, t: np.ndarray) -> np.ndarray:
            with torch.no_grad():
                x = model(torch.as_tensor(x0, dtype=torch.float32), torch.as_tensor(t).float())
            return x.numpy().astype(np.float64)

        self.reproduce = reproduce


def _streamlines(ax: Any, trained: Any, method: str, n: int = 60) -> None:
    """The field each method follows, drawn in the normalized plane: StableNODE's and DSD's
    pushed to output space by :func:`~.figures._grid_terms`, EF's its own ``x_dot``."""
    import torch

    from stablenode_policy.eval.figures import _grid_terms, draw_streamlines

    extent = (-1.2, 1.2, -1.2, 1.2)
    if method == "ef":
        xs = np.linspace(*extent[:2], n)
        X, Y = np.meshgrid(xs, np.linspace(*extent[2:], n))
        pts = torch.as_tensor(np.stack([X.ravel(), Y.ravel()], -1), dtype=torch.float32)
        with torch.no_grad():
            field = trained.model(pts).numpy().reshape(n, n, 2)
    else:
        X, Y, _, field, _, _ = _grid_terms(trained.model, extent, n)
    ax.set_facecolor("#1c2b39")
    draw_streamlines(ax, X, Y, field, density=1.0, width=0.6)


def summarize(out: str | Path) -> tuple[Path, Path]:
    """Write ``summary.md`` (median and std of DTWD and FD per method, pooled over every demo
    of every shape done, and mean training seconds per shape) and ``boxplots.png``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out)
    records = load_records(out)
    by_method: dict[str, list[dict[str, Any]]] = {}
    for r in records:
        by_method.setdefault(r["method"], []).append(r)
    lines = [
        "# LASA benchmark",
        "",
        "DTWD and discrete Frechet distance (FD) in mm, pooled over every demo of every shape "
        "done (7 per shape).",
        "",
        "| method | shapes | median DTWD | std DTWD | median FD | std FD | train s / shape |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for method, rs in by_method.items():
        dtw = np.concatenate([r["dtw_mm"] for r in rs])
        fd = np.concatenate([r["frechet_mm"] for r in rs])
        train_s = np.mean([r["train_seconds"] for r in rs])
        lines.append(
            f"| {method} | {len(rs)} | {np.median(dtw):.1f} | {np.std(dtw):.1f} | "
            f"{np.median(fd):.2f} | {np.std(fd):.2f} | {train_s:.1f} |"
        )
    seeds = sorted({r["seed"] for r in records})
    if len(seeds) > 1:
        lines += [
            "",
            f"Over {len(seeds)} seeds ({', '.join(map(str, seeds))}): the pooled median of each "
            "seed, mean +- std over the seeds.",
            "",
            "| method | seeds | median DTWD | median FD |",
            "|---|---:|---:|---:|",
        ]
        for method, rs in by_method.items():
            per_seed = {}
            for seed in seeds:
                of_seed = [r for r in rs if r["seed"] == seed]
                if of_seed:
                    per_seed[seed] = [
                        np.median(np.concatenate([r[key] for r in of_seed]))
                        for key in ("dtw_mm", "frechet_mm")
                    ]
            dtw, fd = np.array(list(per_seed.values())).T
            lines.append(
                f"| {method} | {len(per_seed)} | {dtw.mean():.1f} +- {dtw.std():.1f} | "
                f"{fd.mean():.2f} +- {fd.std():.2f} |"
            )
    shapes = sorted({r["shape"] for r in records})
    lines += ["", f"Shapes: {', '.join(shapes) if shapes else '(none)'}", ""]
    md = out / "summary.md"
    out.mkdir(parents=True, exist_ok=True)
    md.write_text("\n".join(lines))

    fig, axes = plt.subplots(1, 2, figsize=(9, 4), constrained_layout=True)
    names = list(by_method)
    for ax, key, label in zip(
        axes, ("dtw_mm", "frechet_mm"), ("DTWD (mm)", "Frechet distance (mm)"), strict=True
    ):
        data = [np.concatenate([r[key] for r in by_method[m]]) for m in names]
        if data:
            ax.boxplot(data, tick_labels=names)
        ax.set(ylabel=label, title=label.split(" (")[0], yscale="log")
        ax.grid(axis="y", alpha=0.3)
    return md, save_figure(fig, out / "boxplots.png")


def summarize_sampling(out: str | Path, samplings: Sequence[tuple[str, int]]) -> tuple[Path, Path]:
    """Accuracy against samples per demo: ``OUT/sampling.md`` (each method's pooled median
    DTWD and FD for every sampling) and ``OUT/sampling.png`` (both against ``N``, uniform
    solid, irregular dashed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out)
    medians: dict[tuple[str, str, int], tuple[float, float, int]] = {}
    for mode, n in samplings:
        by_method: dict[str, list[dict[str, Any]]] = {}
        for r in load_records(sampling_folder(out, (mode, n))):
            by_method.setdefault(r["method"], []).append(r)
        for method, rs in by_method.items():
            dtw = np.median(np.concatenate([r["dtw_mm"] for r in rs]))
            fd = np.median(np.concatenate([r["frechet_mm"] for r in rs]))
            medians[method, mode, n] = (float(dtw), float(fd), len(rs))
    methods = [m for m in METHODS if any(k[0] == m for k in medians)]
    head = " | ".join(f"{m} DTWD" for m in methods) + " | " + " | ".join(f"{m} FD" for m in methods)
    lines = [
        "# LASA: accuracy against samples per demo",
        "",
        "Every method trained on N samples per demo (uniformly spaced, or at random sorted "
        "times), scored against the full 1000-sample demos: median DTWD and FD (mm) pooled "
        "over the demos of the shapes done (in brackets: how many shapes).",
        "",
        f"| sampling | N | {head} |",
        "|---|---:|" + "---:|" * (2 * len(methods)),
    ]
    for mode, n in sorted(samplings):
        cells = []
        for i in (0, 1):
            for m in methods:
                v = medians.get((m, mode, n))
                cells.append("-" if v is None else f"{v[i]:.{1 if i == 0 else 2}f} ({v[2]})")
        lines.append(f"| {mode} | {n} | " + " | ".join(cells) + " |")
    md = out / "sampling.md"
    out.mkdir(parents=True, exist_ok=True)
    md.write_text("\n".join(lines) + "\n")

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.8), constrained_layout=True)
    for ax, i, label in zip(axes, (0, 1), ("median DTWD (mm)", "median FD (mm)"), strict=True):
        for c, m in enumerate(methods):
            for mode, style in (("uniform", "-o"), ("irregular", "--s")):
                ns = sorted(n for (mm, md_, n) in medians if mm == m and md_ == mode)
                if ns:
                    ys = [medians[m, mode, n][i] for n in ns]
                    ax.plot(ns, ys, style, color=f"C{c}", label=f"{m} {mode}", ms=4)
        ax.set(xscale="log", yscale="log", xlabel="samples per demo N", ylabel=label)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    return md, save_figure(fig, out / "sampling.png")
