"""``python -m stablenode_policy.eval.success.seeds``: a row over training seeds, from the
committed evaluation records and the shipped checkpoints."""

from pathlib import Path

import pytest

from stablenode_policy.eval.success import seeds

ROOT = Path(__file__).resolve().parents[1]
R = ROOT / "eval" / "results" / "image_only"
C = ROOT / "checkpoints"
HEADLINE = [
    str(R / "paper"),
    f"{R / 'seeds' / 'seed1'}={C / 'lift120_image_seed1.pt'}",
    f"{R / 'seeds' / 'seed2'}={C / 'lift120_image_seed2.pt'}",
]


def test_the_headline_seeds_give_the_committed_table(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(ROOT)  # run.json names the shipped checkpoint relative to the root
    rows = seeds.seed_rows(list(reversed(HEADLINE)))  # rows come in seed order
    assert [r["seed"] for r in rows] == [0, 1, 2]
    assert [(r["successes"], r["trials"], r["median_steps"]) for r in rows] == [
        (1000, 1000, 54.0),
        (1000, 1000, 66.0),
        (1000, 1000, 57.0),
    ]
    assert rows[0]["train_cpu_seconds"] is None and rows[1]["train_cpu_seconds"] > 0
    out = tmp_path / "summary.md"
    assert seeds.main([*HEADLINE, "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert out.read_text() == printed
    # the same numbers as the hand-kept table beside the records
    committed = (R / "seeds" / "summary.md").read_text()
    for line in printed.splitlines()[2:5]:
        seed, name, success, wilson, steps, _ = (c.strip() for c in line.strip("|").split("|"))
        row = next(x for x in committed.splitlines() if x.startswith(f"| {seed} | {name} |"))
        assert [success, wilson, steps] == [c.strip() for c in row.strip("|").split("|")][2:5]
    assert "Mean success over the 3 seeds 100.00%, lowest 100.00%, highest 100.00%." in printed


def test_a_run_whose_digest_was_kept_takes_only_its_own_checkpoint():
    six = R / "six_rendered" / "seed0"  # its run.json holds the evaluated model's sha256
    (row,) = seeds.seed_rows([f"{six}={C / 'lift6_image.pt'}"])
    assert row["seed"] == 0 and row["successes"] == 1000
    with pytest.raises(ValueError, match="not the checkpoint evaluated there"):
        seeds.seed_rows([f"{six}={C / 'lift6_image_seed1.pt'}"])


def test_rows_of_other_trials_or_one_seed_twice_are_refused(monkeypatch, capsys):
    monkeypatch.chdir(ROOT)
    with pytest.raises(ValueError, match="holds other trials than"):
        seeds.seed_rows([str(R / "paper"), str(R / "wide")])  # another rectangle
    with pytest.raises(ValueError, match="two checkpoints of one training seed"):
        seeds.seed_rows([str(R / "paper"), f"{R / 'seeds' / 'seed1'}={C / 'lift120_image.pt'}"])
    with pytest.raises(ValueError, match="is not here; name a copy"):
        seeds.seed_rows([str(R / "seeds" / "seed1")])  # runs/ is not committed
    with pytest.raises(SystemExit):
        seeds.main([str(ROOT / "docs")])
    assert "no checkpoint/run.json" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("seed0", "folder", "stem", "expected"),
    [
        # the wide rectangle; refused beside the paper's rectangle
        ("wide", "wide_seeds", "wide120_image", [(0, 1000, 49.0), (1, 996, 45.0), (2, 997, 52.0)]),
        # multi-operator demos; refused beside horizon 200's trials (theirs are 500)
        ("mh", "mh_seeds", "lift120_mh_image",
         [(0, 1000, 125.0), (1, 1000, 118.0), (2, 1000, 123.0)]),
    ],
)  # fmt: skip
def test_a_rows_seeds_give_their_committed_table(
    seed0, folder, stem, expected, capsys, monkeypatch
):
    monkeypatch.chdir(ROOT)
    specs = [
        f"{R / seed0}={C / f'{stem}.pt'}",
        f"{R / folder / 'seed1'}={C / f'{stem}_seed1.pt'}",
        f"{R / folder / 'seed2'}={C / f'{stem}_seed2.pt'}",
    ]
    rows = seeds.seed_rows(specs)
    assert [(r["seed"], r["successes"], r["median_steps"]) for r in rows] == expected
    assert seeds.main(specs) == 0
    assert capsys.readouterr().out in (R / folder / "summary.md").read_text()  # as committed
    with pytest.raises(ValueError, match="holds other trials than"):
        seeds.seed_rows([specs[1], HEADLINE[2]])  # the headline's trials
