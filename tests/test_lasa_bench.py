import json

import numpy as np
import pytest

from stablenode_policy.cli import main
from stablenode_policy.eval.lasa_bench import METHODS, parse_names

SHAPES = ("Angle", "Sine")


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    """One 2-shape, 2-step run of every method, shared by the tests below."""
    out = tmp_path_factory.mktemp("lasa")
    argv = ["lasa", "--shapes", ",".join(SHAPES), "--steps", "2", "--points", "20"]
    argv += ["--out", str(out), "--seed", "3", "--no-progress"]
    assert main(argv) == 0
    return out, argv


def test_writes_one_record_per_shape_and_method(bench):
    out, _ = bench
    for method in METHODS:
        for shape in SHAPES:
            r = json.loads((out / method / f"{shape}.json").read_text())
            assert (r["shape"], r["method"], r["seed"]) == (shape, method, 3)
            assert r["settings"]["steps"] == 2
            for key in ("dtw_mm", "frechet_mm"):
                assert len(r[key]) == 7 and all(np.isfinite(v) and v > 0 for v in r[key])
            # FD is a max over a coupling, DTW a sum over one: FD <= DTW for every demo.
            assert all(f <= d for f, d in zip(r["frechet_mm"], r["dtw_mm"], strict=True))
            assert r["median_dtw_mm"] == pytest.approx(np.median(r["dtw_mm"]))
            assert 0 < r["train_seconds"] <= r["wall_seconds"]
    assert not list(out.rglob("*.tmp"))


def test_summary_table_and_boxplots(bench):
    out, _ = bench
    md = (out / "summary.md").read_text()
    rows = [line for line in md.splitlines() if line.startswith("| ") and "---" not in line]
    assert rows[0].startswith("| method |")
    assert [row.split("|")[1].strip() for row in rows[1:]] == list(METHODS)
    for row in rows[1:]:
        assert row.split("|")[2].strip() == "2"  # shapes done
    r = json.loads((out / "dsd" / "Angle.json").read_text())
    both = r["dtw_mm"] + json.loads((out / "dsd" / "Sine.json").read_text())["dtw_mm"]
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
