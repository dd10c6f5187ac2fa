"""Fuzzed command lines: hypothesis draws argument lists for every ``stablenode`` command from
its own option strings and hostile values; each parses, or ends in argparse's usage error
(exit 2, an ``error:`` line naming the option), never a traceback."""

from __future__ import annotations

import argparse
import contextlib
import io

import pytest
from hypothesis import HealthCheck, event, example, given, settings
from hypothesis import strategies as st

from stablenode_policy.cli import COMMANDS, build_parser

#: Examples per command (the closing note reports the total the suite tries).
EXAMPLES = 300
PARSER = build_parser()
SUBPARSERS = next(a for a in PARSER._actions if isinstance(a, argparse._SubParsersAction)).choices
VALUES = [
    "-1", "0", "1", "2", "0.5", "-0.5", "1e309", "-1e309", "nan", "inf", "-inf", "1e-320",
    "1000000000000", "abc", "", " ", "--", "-", "a,b", ",", "Angle", "all", "single", "1,2,3",
    "uniform:20", "irregular:0", "uniform:-5", "x:1", "/nonexistent/file.pt", "0x10", "True",
    "\x00", "é", "1 2", "-0", "+3", "3.0", "1_000",
]  # fmt: skip


def _leaves() -> dict[str, argparse.ArgumentParser]:
    """Every command's parser; a command with subcommands of its own (baseline) by those."""
    leaves = {}
    for name, parser in SUBPARSERS.items():
        subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        if subs:
            leaves |= {f"{name} {sub}": p for sub, p in subs[0].choices.items()}
        else:
            leaves[name] = parser
    return leaves


LEAVES = _leaves()


def options(command: str) -> list[str]:
    parser = LEAVES[command]
    return sorted(s for a in parser._actions for s in a.option_strings if s not in ("-h", "--help"))


def argv_for(command: str):
    token = st.one_of(
        st.sampled_from(options(command)),
        st.sampled_from(VALUES),
        st.text(max_size=6),
    )
    return st.lists(token, max_size=8)


def test_the_fuzzed_commands_are_every_command():
    assert {name.split()[0] for name in LEAVES} == set(COMMANDS)


@pytest.mark.parametrize("command", sorted(LEAVES))
def test_every_command_line_parses_or_is_a_usage_error(command):
    @settings(
        max_examples=EXAMPLES,
        deadline=None,
        suppress_health_check=[HealthCheck.too_slow],
        derandomize=True,
    )
    @given(argv=argv_for(command))
    @example(argv=["\n0"])  # a value with a newline: its error message spans two lines
    def check(argv):
        err = io.StringIO()
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            try:
                PARSER.parse_args([*command.split(), *argv])
            except SystemExit as e:
                assert e.code == 2, (argv, e.code)
                # after the usage lines, the error line (a value with a newline in it may
                # continue it); unknown arguments are the top-level parser's to report
                lines = err.getvalue().split("\n")
                prefixes = (f"stablenode {command}: error: ", "stablenode: error: ")
                errors = [i for i, line in enumerate(lines) if line.startswith(prefixes)]
                assert len(errors) == 1 and lines[0].startswith("usage: "), lines
                assert all(line.startswith((" ", "usage: ")) for line in lines[1 : errors[0]])
                assert "Traceback" not in err.getvalue()
                event("usage error")
            else:
                event("parsed")

    check()
