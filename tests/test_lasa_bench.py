import json
from pathlib import Path

import numpy as np
import pytest

from stablenode_policy.cli import main
from stablenode_policy.datasets.lasa import downsample
from stablenode_policy.eval.lasa.records import parse_names
from stablenode_policy.eval.lasa.training import METHODS

SHAPES = ("Angle", "Sine")


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    """One 2-shape, 2-step run of every method, shared by the tests below."""
    out = tmp_path_factory.mktemp("lasa")
    argv = ["lasa", "--shapes", ",".join(SHAPES), "--steps", "2", "--points", "20"]
    argv += ["--out", str(out), "--seed", "3", "--no-progress", "--no-verify"]
    assert main(argv) == 0
    return out, argv


def test_writes_one_record_per_shape_and_method(bench):
    out, _ = bench
    for method in METHODS:
        for shape in SHAPES:
            r = json.loads((out / method / f"{shape}.seed3.json").read_text())
            assert (r["shape"], r["method"], r["seed"]) == (shape, method, 3)
            assert r["settings"]["steps"] == 2
            for key in ("dtw_mm", "frechet_mm"):
                assert len(r[key]) == 7 and all(np.isfinite(v) and v > 0 for v in r[key])
            # FD is a max over a coupling, DTW a sum over one: FD <= DTW for every demo.
            assert all(f <= d for f, d in zip(r["frechet_mm"], r["dtw_mm"], strict=True))
            assert 0 < r["train_seconds"] <= r["wall_seconds"]
            ends = np.array(r["end_distance_mm"])
            assert ends.shape == (7,) and r["max_end_distance_mm"] == ends.max()
            assert r["extent_mm"] > 20  # LASA shapes span a few cm
            if method == "stablenode":
                c = r["certificate"]
                assert c["level"] == pytest.approx(2.5e-5) and c["latent_radius"] == 0.005
                assert c["radius_over_extent"] == pytest.approx(c["radius_mm"] / r["extent_mm"])
                _scores_match_the_checkpoint(out / "checkpoints" / method / f"{shape}.seed3.pt", r)
            else:
                assert r["certificate"] is None
    assert not list(out.rglob("*.tmp"))


def _scores_match_the_checkpoint(path, record):
    """The record's scores, recomputed from its checkpoint alone: the model rebuilt from its
    config, every demo reproduced from its first point for twice the checkpoint's duration,
    mapped to millimetres by the checkpoint's normalization and scored."""
    import torch

    from stablenode_policy.checkpoint import load_checkpoint
    from stablenode_policy.datasets.lasa import load_shape
    from stablenode_policy.eval.lasa.metrics import dtw_distance, frechet_distance
    from stablenode_policy.lasa_model import build_lasa_model

    ckpt = load_checkpoint(path, "lasa")
    model = build_lasa_model(ckpt["model_config"])
    model.load_state_dict(ckpt["state_dict"])
    shape = load_shape(ckpt["shape"])
    x0 = torch.as_tensor(shape.normalized()[:, 0], dtype=torch.float32)
    t = torch.as_tensor(np.linspace(0.0, 2 * ckpt["duration"], 1000), dtype=torch.float32)
    with torch.no_grad():
        z = model(x0, t).double().numpy()
    norm = ckpt["normalization"]
    repro = z * norm["scale"] + np.array(norm["offset"])
    dtw = [dtw_distance(r, d) for r, d in zip(repro, shape.positions, strict=True)]
    fd = [frechet_distance(r, d) for r, d in zip(repro, shape.positions, strict=True)]
    assert dtw == pytest.approx(record["dtw_mm"], rel=1e-9)
    assert fd == pytest.approx(record["frechet_mm"], rel=1e-9)


def test_paper_variant_records_beside_the_default(tmp_path):
    argv = ["lasa", "--shapes", "Angle", "--methods", "stablenode", "--variant", "paper"]
    argv += ["--steps", "2", "--points", "20", "--out", str(tmp_path), "--no-progress"]
    assert main(argv) == 0
    r = json.loads((tmp_path / "stablenode-paper" / "Angle.seed0.json").read_text())
    assert r["method"] == "stablenode-paper" and r["settings"]["variant"] == "paper"
    assert (r["settings"]["alpha"], r["settings"]["s"], r["settings"]["flow_layers"]) == (
        1e-3,
        20.0,
        0,
    )
    # the paper's E = {V <= 50} reaches far beyond the shape: the certificate says nothing
    assert r["certificate"]["level"] == pytest.approx(50.0)
    assert r["certificate"]["radius_over_extent"] > 10
    assert not (tmp_path / "stablenode").exists()
    md = (tmp_path / "summary.md").read_text()
    assert "| stablenode-paper | 1 |" in md


def test_summary_table_and_boxplots(bench):
    out, _ = bench
    md = (out / "summary.md").read_text()
    rows = [line for line in md.splitlines() if line.startswith("| ") and "---" not in line]
    assert rows[0].startswith("| method |")
    assert [row.split("|")[1].strip() for row in rows[1:]] == list(METHODS)
    for row in rows[1:]:
        assert row.split("|")[2].strip() == "2"  # shapes done
    r = json.loads((out / "dsd" / "Angle.seed3.json").read_text())
    both = r["dtw_mm"] + json.loads((out / "dsd" / "Sine.seed3.json").read_text())["dtw_mm"]
    assert f"| dsd | 2 | {np.median(both):.1f} |" in md
    png = (out / "boxplots.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 5_000


def test_rerun_skips_finished_pairs(bench, capsys):
    out, argv = bench
    paths = sorted(out.glob("*/*.json"))
    before = {p: p.stat().st_mtime_ns for p in paths}
    capsys.readouterr()
    assert main(argv) == 0
    assert "0 pair(s) trained, 6 already done" in capsys.readouterr().out
    assert {p: p.stat().st_mtime_ns for p in paths} == before


def test_ray_tasks_give_the_local_records_and_seeds_are_summarized(tmp_path, ray_instance):
    """One Ray task per (shape, method, seed) on a real local instance (loopback, 2 CPUs):
    the same records as the local loop; two seeds give the spread over seeds."""
    argv = ["lasa", "--shapes", "Angle", "--steps", "2", "--points", "20", "--seeds", "2"]
    argv += ["--no-progress", "--no-verify"]  # verification on Ray: test_verify
    local, on_ray = tmp_path / "local", tmp_path / "ray"
    assert main([*argv, "--out", str(local)]) == 0
    assert main([*argv, "--out", str(on_ray), "--backend", "ray", "--workers", "2"]) == 0
    for method in METHODS:
        by_seed = []
        for seed in (0, 1):
            want = json.loads((local / method / f"Angle.seed{seed}.json").read_text())
            got = json.loads((on_ray / method / f"Angle.seed{seed}.json").read_text())
            assert got["seed"] == seed
            assert (got["dtw_mm"], got["frechet_mm"]) == (want["dtw_mm"], want["frechet_mm"])
            by_seed.append(got["dtw_mm"])
        assert by_seed[0] != by_seed[1]
    md = (on_ray / "summary.md").read_text()
    assert "Over 2 seeds (0, 1)" in md
    assert all(f"| {method} | 2 | " in md for method in METHODS)


@pytest.mark.parametrize(
    "flag, bad, valid", [("--shapes", "Angle,Circle", "Sine"), ("--methods", "dsd,gmm", "ef")]
)
def test_bad_names_exit_2_listing_the_valid_ones(tmp_path, capsys, flag, bad, valid):
    assert main(["lasa", flag, bad, "--out", str(tmp_path), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert bad.split(",")[1] in err and valid in err
    assert not any(tmp_path.iterdir())


def test_parse_names():
    assert parse_names("all", METHODS, "method") == list(METHODS)
    assert parse_names(" ef, dsd ,ef", METHODS, "method") == ["ef", "dsd"]
    with pytest.raises(ValueError, match="valid"):
        parse_names(",", METHODS, "method")


def test_a_solver_underflow_keeps_the_last_weights_that_solved(monkeypatch):
    """Step k's solve uses the weights after k steps; when it underflows, training stops with
    the weights after k - 1 steps (whose solve, step k - 1, succeeded)."""
    import torch

    import stablenode_policy.train
    from stablenode_policy.eval.lasa.training import _fit_until_stiff

    model = torch.nn.Linear(1, 1)
    torch.nn.init.zeros_(model.weight)

    def fake_fit(model, inputs, demos, t, config, progress, on_step):
        for step in range(10):
            if step == 3:
                raise AssertionError("underflow in dt 0.0")
            with torch.no_grad():
                model.weight += 1.0  # the optimizer step
            on_step(step, 10.0 - step)

    monkeypatch.setattr(stablenode_policy.train, "fit", fake_fit)
    losses, stopped = _fit_until_stiff(model, torch.zeros(1, 2, 1), torch.zeros(2), None, False)
    assert model.weight.item() == 2.0
    assert losses == [10.0, 9.0, 8.0]  # the last is the loss of the weights kept
    assert stopped["failed_at_step"] == 3 and stopped["kept_step"] == 2
    assert "underflow" in stopped["error"]


def test_irregular_subsample_keeps_the_ends_in_time_order_and_differs_per_demo():
    from stablenode_policy.datasets.lasa import subsample

    rng = np.random.default_rng(0)
    times = np.cumsum(rng.uniform(0.01, 0.02, (3, 50)), axis=1)
    positions = np.stack([times, -times], axis=-1)
    pos, t = subsample(positions, times, 8, "irregular", seed=1)
    assert pos.shape == (3, 8, 2) and t.shape == (3, 8)
    np.testing.assert_array_equal(t[:, 0], times[:, 0])
    np.testing.assert_array_equal(t[:, -1], times[:, -1])
    assert (np.diff(t, axis=1) > 0).all()  # distinct samples, in time order
    np.testing.assert_array_equal(pos[..., 0], t)  # positions travel with their times
    assert len({tuple(np.searchsorted(times[k], t[k])) for k in range(3)}) > 1
    np.testing.assert_array_equal(subsample(positions, times, 8, "irregular", seed=1)[1], t)
    np.testing.assert_array_equal(
        subsample(positions, times, 8, "uniform")[1], downsample(positions, times, 8)[1]
    )
    with pytest.raises(ValueError, match="mode"):
        subsample(positions, times, 8, "random")


def test_sampling_runs_every_method_on_n_samples_and_compares_them(tmp_path, capsys):
    argv = ["lasa", "--shapes", "Angle", "--steps", "2", "--out", str(tmp_path)]
    argv += ["--sampling", "uniform:10,irregular:10", "--no-progress"]
    assert main(argv) == 0
    for folder in ("uniform-10", "irregular-10"):
        for method in METHODS:
            r = json.loads((tmp_path / folder / method / "Angle.seed0.json").read_text())
            assert r["sampling"] == folder.replace("-", ":")
            assert len(r["dtw_mm"]) == 7  # scored against all 7 full demos
        dsd = json.loads((tmp_path / folder / "dsd" / "Angle.seed0.json").read_text())
        assert dsd["settings"]["points"] == 10
    md = (tmp_path / "sampling.md").read_text()
    assert "| uniform | 10 |" in md and "| irregular | 10 |" in md
    assert (tmp_path / "sampling.png").stat().st_size > 5_000
    assert main([*argv[:-3], "--sampling", "uniform:1", "--no-progress"]) == 2
    assert "uniform:N or irregular:N" in capsys.readouterr().err


def test_certify_verifies_each_checkpoint_once_and_tabulates_the_certificate(bench):
    from stablenode_policy.eval.lasa.certify import certificate_table, certify

    out, _ = bench
    written = certify(out, samples=200, progress=False)
    assert sorted(p.name for p in written) == [f"{s}.seed3.json" for s in sorted(SHAPES)]
    for shape in SHAPES:
        r = json.loads((out / "stablenode" / f"{shape}.seed3.json").read_text())
        v = r["verify"]
        assert v["samples"] == 200 and v["starts"] == 200 + 30 * 30
        assert v["pass"] and v["in_E"] + v["near_critical"] == v["starts"]
    assert certify(out, samples=200, progress=False) == []  # nothing left to verify
    table = certificate_table(out)
    rows = [line for line in table.splitlines() if line.startswith("| ") and "---" not in line]
    assert [row.split("|")[1].strip() for row in rows[1:]] == sorted(SHAPES)
    assert all(row.split("|")[6].strip() == "1/1" for row in rows[1:])
    assert "Models: 2." in table and "verify passed: 2 of 2 verified" in table


def test_per_shape_table_bolds_the_best_of_each_row(bench):
    from stablenode_policy.eval.lasa.report import per_shape_table

    out, _ = bench
    table = per_shape_table(out)
    lines = table.splitlines()
    assert lines[0].startswith("| shape | stablenode DTWD | dsd DTWD | ef DTWD | stablenode FD")
    for shape, line in zip(SHAPES, lines[2:], strict=True):
        cells = [c.strip() for c in line.split("|")[2:-1]]
        want = [
            json.loads((out / m / f"{shape}.seed3.json").read_text())["median_dtw_mm"]
            for m in METHODS
        ]
        best = int(np.argmin(want))
        assert cells[best] == f"**{want[best]:.0f}**"
        assert sum(c.startswith("**") for c in cells[:3]) == 1


def test_training_time_table_reads_the_records(bench, capsys):
    bench_main = _bench_lasa_train().main

    out, _ = bench
    assert bench_main(["--records", str(out)]) == 0
    text = capsys.readouterr().out
    rows = {line.split("|")[1].strip(): line for line in text.splitlines() if "| 2 |" in line}
    assert set(rows) == set(METHODS)
    secs = [
        json.loads((out / "dsd" / f"{s}.seed3.json").read_text())["train_seconds"] for s in SHAPES
    ]
    assert f"| {np.median(secs):.1f} | {max(secs):.1f} |" in rows["dsd"]
    assert rows["stablenode"].rstrip().endswith("| 1.00 |")


def test_common_summary_pools_only_the_pairs_every_method_has(bench, tmp_path):
    import shutil

    from stablenode_policy.eval.lasa.report import common_summary

    out, _ = bench
    partial = tmp_path / "partial"
    shutil.copytree(out, partial)
    (partial / "dsd" / "Sine.seed3.json").unlink()  # dsd has Angle only: compare on Angle
    text = common_summary(partial)
    assert text.startswith("Pairs every method has: 1 shapes x seeds [3] (1 per method)")
    for m in METHODS:
        r = json.loads((out / m / "Angle.seed3.json").read_text())
        row = next(line for line in text.splitlines() if line.startswith(f"| {m} |"))
        assert row.split("|")[2].strip() == f"{np.median(r['dtw_mm']):.1f}"
        assert row.split("|")[4].strip() == f"{np.median(r['frechet_mm']):.2f}"


def test_training_benchmark_trains_each_method_here_and_writes_its_table(tmp_path, capsys):
    bench_main = _bench_lasa_train().main

    out = tmp_path / "bench.md"
    args = ["--shapes", "Angle,Sine", "--methods", "stablenode,ef", "--steps", "2", "--out"]
    assert bench_main([*args, str(out)]) == 0
    text = out.read_text()
    assert "one torch thread, seed 0" in text and "load average" in text
    rows = [line.split("|") for line in text.splitlines() if line.startswith("| Angle |")]
    rows += [line.split("|") for line in text.splitlines() if line.startswith("| Sine |")]
    assert sorted(r[2].strip() for r in rows) == ["ef", "ef", "stablenode", "stablenode"]
    ef = [float(r[3]) for r in rows if r[2].strip() == "ef"]  # each rounded to 0.1 s
    (summary,) = [line.split("|") for line in text.splitlines() if line.startswith("| ef | 2 |")]
    median, largest = float(summary[3]), float(summary[4])
    assert largest == max(ef) and min(ef) - 0.05 <= median <= max(ef) + 0.05
    assert "| stablenode | 2 |" in text and "1.00 |" in text
    assert "Trained here" in capsys.readouterr().out


def test_tables_only_rewrites_the_tables_from_the_records_and_trains_nothing(bench, tmp_path):
    import shutil

    out, argv = bench
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    # the tables a plain re-run writes (every pair done, so it trains nothing)
    assert (
        main([*argv[: argv.index("--out")], "--out", str(copy), *argv[argv.index("--seed") :]]) == 0
    )
    tables = ["summary.md", "per_shape.md", "common.md", "certificates.md"]
    before = {name: (copy / name).read_text() for name in tables}
    records = sorted(p.relative_to(copy) for p in copy.rglob("*.json"))
    for name in tables:
        (copy / name).unlink()
    # more shapes than the records hold: nothing is trained for the missing ones
    argv = ["lasa", "--shapes", "single", "--out", str(copy), "--tables-only"]
    assert main(argv) == 0
    assert {name: (copy / name).read_text() for name in tables} == before
    assert sorted(p.relative_to(copy) for p in copy.rglob("*.json")) == records


def _bench_lasa_train():
    """benchmarks/bench_lasa_train.py (the benchmarks are scripts, not installed modules)."""
    import importlib.util

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_lasa_train.py"
    spec = importlib.util.spec_from_file_location("bench_lasa_train", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
