"""Training cost of StableNODE's recipe and robomimic's BC-RNN, measured on this machine in one run.

Run ``python benchmarks/bench_training_cost.py --dataset runs/datasets/lift_scripted.hdf5``
(the demos collected with ``--wrist-camera``, which both agents read). It reruns the command
that trained ``--checkpoint`` (the headline ``checkpoints/lift120_image.pt`` by default) for
``--stablenode-steps`` steps, then ``stablenode baseline bc-rnn --kind image`` for
``--bc-rnn-steps`` steps, one after the other, each in its own process on one torch thread.
Prints, for each, the CPU-seconds per gradient step inside its training loop (the figure both
agents' records and ``stablenode baseline curve`` count) and the whole command's CPU-seconds
(data loading and, for StableNODE, the synthetic cubes included); then StableNODE's whole
recipe at this machine's rate, and how many BC-RNN steps cost what that recipe costs and ten
times that.

CPU-seconds per step differ between machines (this project has seen BC-RNN's differ twofold
from one 2-core machine to another); the ratio of the two agents, measured in one run, is the
figure to compare across machines. Keep the other cores idle while it runs.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shlex
import subprocess
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

__all__ = ["main", "measure", "stablenode_command"]


def stablenode_command(checkpoint: Path, dataset: Path, out: Path, steps: int) -> list[str]:
    """The command line that trained ``checkpoint``, on ``dataset`` into ``out`` for
    ``steps`` steps, one thread, no progress bars."""
    from stablenode_policy.checkpoint import load_checkpoint

    argv = shlex.split(load_checkpoint(checkpoint)["command"])[2:]  # past "stablenode train"
    replaced = {"--dataset": str(dataset), "--out": str(out), "--steps": str(steps)}
    kept: list[str] = []
    i = 0
    while i < len(argv):
        if argv[i] in replaced or argv[i] == "--threads":
            i += 2
            continue
        kept.append(argv[i])
        i += 1
    flags = [x for k, v in replaced.items() for x in (k, v)]
    return [sys.executable, "-m", "stablenode_policy.cli", "train", *kept, *flags, "--threads", "1"]


def _run(argv: Sequence[str]) -> float:
    """Runs ``argv``; the CPU-seconds its process (and any children) used."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    subprocess.run(argv, check=True, env=env, stdout=subprocess.DEVNULL)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def measure(
    checkpoint: Path, dataset: Path, stablenode_steps: int = 200, bc_rnn_steps: int = 50
) -> dict[str, Any]:
    """Both agents' training cost on this machine (the module docstring)."""
    from stablenode_policy.checkpoint import load_checkpoint

    full_steps = int(load_checkpoint(checkpoint)["train_config"]["steps"])
    with tempfile.TemporaryDirectory() as root:
        out = Path(root) / "stablenode"
        whole = _run(stablenode_command(checkpoint, dataset, out, stablenode_steps))
        ckpt = load_checkpoint(out / "model.pt")
        stablenode = {
            "steps": stablenode_steps,
            "loop_cpu_s": float(ckpt["train_cpu_seconds"]),
            "command_cpu_s": whole,
        }
        run = Path(root) / "bc_rnn"
        argv = [sys.executable, "-m", "stablenode_policy.cli", "baseline", "bc-rnn"]
        argv += ["--dataset", str(dataset), "--kind", "image", "--steps", str(bc_rnn_steps)]
        argv += ["--log-steps", str(bc_rnn_steps), "--out", str(run), "--no-progress"]
        whole = _run(argv)
        last = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()][-1]
        bc_rnn = {
            "steps": int(last["step"]),
            "loop_cpu_s": float(last["cpu_s"]),
            "command_cpu_s": whole,
        }
    per_step = stablenode["loop_cpu_s"] / stablenode["steps"]
    bc_per_step = bc_rnn["loop_cpu_s"] / bc_rnn["steps"]
    recipe = per_step * full_steps
    return {
        "stablenode": stablenode,
        "bc_rnn": bc_rnn,
        "stablenode_cpu_s_per_step": per_step,
        "bc_rnn_cpu_s_per_step": bc_per_step,
        "recipe_steps": full_steps,
        "recipe_cpu_s": recipe,
        "bc_rnn_steps_per_recipe": recipe / bc_per_step,
    }


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", type=Path, default=Path("checkpoints/lift120_image.pt"))
    parser.add_argument("--dataset", type=Path, default=Path("runs/datasets/lift_scripted.hdf5"))
    parser.add_argument("--stablenode-steps", type=int, default=200)
    parser.add_argument("--bc-rnn-steps", type=int, default=50)
    args = parser.parse_args(argv)
    if not args.dataset.exists():
        parser.error(f"{args.dataset} does not exist (stablenode collect --wrist-camera writes it)")
    m = measure(args.checkpoint, args.dataset, args.stablenode_steps, args.bc_rnn_steps)
    for name, label in (("stablenode", "StableNODE"), ("bc_rnn", "BC-RNN image")):
        r = m[name]
        print(
            f"{label:13s} {r['steps']:5d} steps: {r['loop_cpu_s']:8.1f} CPU-s in its training "
            f"loop ({r['loop_cpu_s'] / r['steps']:.3f} per step), {r['command_cpu_s']:8.1f} "
            "CPU-s the whole command"
        )
    ratio = m["bc_rnn_cpu_s_per_step"] / m["stablenode_cpu_s_per_step"]
    print(f"one BC-RNN step costs {ratio:.1f} StableNODE steps")
    print(
        f"StableNODE's recipe ({m['recipe_steps']} steps) at this rate: "
        f"{m['recipe_cpu_s']:.0f} CPU-s = {m['bc_rnn_steps_per_recipe']:.0f} BC-RNN steps; "
        f"ten times it: {10 * m['bc_rnn_steps_per_recipe']:.0f} BC-RNN steps"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
