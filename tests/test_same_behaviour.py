"""The behaviour comparison of eval/regression/same_behaviour.py: what counts as a difference,
and that a tree's package is imported from that tree."""

import subprocess
import sys
from pathlib import Path

import pytest

from stablenode_policy.eval.regression.same_behaviour import differences

ROOT = Path(__file__).resolve().parents[1]


def test_timing_fields_are_left_out_and_numbers_compared_to_round_off():
    a = {"x": 1.0, "train_seconds": 3.0, "nested": [{"seconds": 1, "y": "a"}]}
    b = {"x": 1.0 + 1e-12, "train_seconds": 9.0, "nested": [{"seconds": 2, "y": "a"}]}
    assert differences(a, b) == []
    assert differences({"x": 1.0}, {"x": 1.0 + 1e-6}) == ["/x: 1.0 != 1.000001"]
    assert differences({"x": float("nan")}, {"x": float("nan")}) == []


def test_missing_fields_lengths_and_types_are_differences():
    assert differences({"a": 1}, {"b": 1}) == ["/a: only in baseline", "/b: only in this tree"]
    assert differences([1, 2], [1]) == [": length 2 != 1"]
    assert differences({"v": True}, {"v": 1}) != []
    assert differences({"s": "x"}, {"s": "y"}) == ["/s: 'x' != 'y'"]


def test_use_tree_imports_the_package_from_the_given_tree(tmp_path):
    """A copy of the tree with one changed constant: the child process sees the copy's, and so
    does a Python process it starts (as `stablenode evaluate` spawns its workers)."""
    tree = tmp_path / "tree"
    tree.mkdir()
    (tree / "pyproject.toml").write_text((ROOT / "pyproject.toml").read_text())
    pkg = tree / "stablenode_policy"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("MARK = 'copy'\n")
    code = (
        "import sys; sys.path.insert(0, sys.argv[1]); import same_behaviour as sb; "
        "from pathlib import Path; sb.use_tree(Path(sys.argv[2])); "
        "import stablenode_policy; print(stablenode_policy.MARK, stablenode_policy.__file__); "
        "import subprocess; subprocess.run([sys.executable, '-c', "
        "'import stablenode_policy; print(stablenode_policy.MARK)'], check=True)"
    )
    out = subprocess.run(
        [sys.executable, "-c", code, str(ROOT / "eval" / "regression"), str(tree)],
        capture_output=True,
        text=True,
        check=True,
    ).stdout.split()
    assert out == ["copy", str(pkg / "__init__.py"), "copy"]


def test_a_baseline_is_a_revision_or_a_tree_on_disk_not_both(tmp_path, capsys):
    from stablenode_policy.eval.regression.same_behaviour import main

    for argv in ([], ["--baseline", "HEAD", "--baseline-tree", str(tmp_path)]):
        with pytest.raises(SystemExit) as e:
            main(argv)
        assert e.value.code == 2
    assert "give --baseline REV or --baseline-tree DIR" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--baseline-tree", str(tmp_path)])  # no package there
    assert "holds no stablenode_policy/" in capsys.readouterr().err
