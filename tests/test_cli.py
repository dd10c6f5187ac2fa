import json
import re
import subprocess
import sys

import pytest

from stablenode_policy.cli import COMMANDS, build_parser, main


def test_help_lists_every_command(capsys):
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    block = out[out.index("  COMMAND\n") :].split("\n\n")[0]  # argparse's subcommand list
    listed = {m.group(1) for m in re.finditer(r"^    (\S+)", block, re.M)}
    assert listed == set(COMMANDS) and len(COMMANDS) == 10


def test_a_command_whose_module_is_missing_is_an_error_not_a_silent_gap(monkeypatch):
    monkeypatch.setitem(COMMANDS, "ghost", ("stablenode_policy.eval.no_such_module", "gone"))
    with pytest.raises(ModuleNotFoundError, match="no_such_module"):
        build_parser()


def test_demo_trains_and_writes_figure_and_record(tmp_path):
    rc = main(
        [
            "demo",
            "--shape",
            "Sine",
            "--steps",
            "3",
            "--points",
            "20",
            "--no-progress",
            "--out",
            str(tmp_path),
        ]
    )
    assert rc == 0
    record = json.loads((tmp_path / "Sine.json").read_text())
    assert len(record["dtw_mm"]) == 7 and len(record["frechet_mm"]) == 7
    assert all(v > 0 for v in record["dtw_mm"])
    png = (tmp_path / "Sine_fields.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000


def test_bad_input_is_a_message_and_exit_2_not_a_traceback():
    proc = subprocess.run(
        [sys.executable, "-m", "stablenode_policy.cli", "demo", "--shape", "Circle"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2
    assert "Circle" in proc.stderr and "Angle" in proc.stderr  # names the valid shapes
    assert "Traceback" not in proc.stderr


def test_unknown_option_exits_2(capsys):
    assert main(["demo", "--stepz", "3"]) == 2
    assert "--stepz" in capsys.readouterr().err
