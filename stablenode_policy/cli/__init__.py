"""The ``stablenode`` command: one subcommand per job.

Each subcommand lives in its own module, which defines ``add_arguments(parser)`` and
``run(args) -> int``; modules are imported when the command line is parsed, so each must stay
cheap to import (no simulator at module level). Bad input raises ``ValueError``,
``TypeError`` or ``OSError`` with a message naming what was wrong; the command prints it and
exits with status 2 instead of a traceback (``--debug`` shows the traceback).
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from stablenode_policy.checks import SetupError
from stablenode_policy.options import HelpFormatter

__all__ = ["main", "COMMANDS"]

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": (
        "stablenode_policy.eval.lasa.demo",
        "train a StableNODE on one LASA shape and draw it",
    ),
    "lasa": (
        "stablenode_policy.eval.lasa.bench",
        "compare StableNODE, Deep Stable Dynamics and Euclideanizing Flows on LASA shapes",
    ),
    "lasa-region": ("stablenode_policy.eval.lasa.region", "a LASA StableNODE kept inside walls"),
    "lasa-two": ("stablenode_policy.eval.lasa.two", "two LASA shapes, two attractors (Fig. 6)"),
    "collect": (
        "stablenode_policy.datasets.collect",
        "record scripted demonstrations (Lift, Can, Square) in robomimic's HDF5 schema",
    ),
    "train": (
        "stablenode_policy.cli.train",
        "train the image-to-trajectory StableNODE on demonstrations (Lift, Can, Square)",
    ),
    "wrist": (
        "stablenode_policy.cli.wrist",
        "train Square's wrist-camera grasp correction on views the simulator renders",
    ),
    "evaluate": (
        "stablenode_policy.eval.success.command",
        "headless success rate of a policy (Lift, Can, Square) over seeded trials",
    ),
    "baseline": (
        "stablenode_policy.eval.peers.baseline",
        "robomimic's BC-RNN on the same demonstrations: train it, chart its success against cost",
    ),
    "verify": (
        "stablenode_policy.eval.certificate.verify",
        "check a trained model's stability certificate (Theorem 1) on sampled starts",
    ),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="stablenode", description="Stable motion generators learned with Stable Neural ODEs."
    )
    parser.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (module, help_) in COMMANDS.items():
        mod = importlib.import_module(module)  # every command ships with the package
        p = sub.add_parser(name, help=help_, description=help_, formatter_class=HelpFormatter)
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # --help (0) or a bad option (2, argparse has printed why)
        return int(e.code or 0)
    args.argv = argv  # the command line, for commands that record it
    try:
        return int(args._run(args) or 0)
    except KeyboardInterrupt:
        print(f"stablenode {args.command}: interrupted", file=sys.stderr)
        return 130
    except (ValueError, TypeError, OSError, KeyError, SetupError) as e:
        if args.debug:
            raise
        print(f"stablenode {args.command}: error: {e}", file=sys.stderr)
        return 2
