"""Recording scripted demonstrations, whatever the task: the attempts run in one simulator
or in worker processes (in attempt order either way), frames replayed from the recorded
MuJoCo states, and one attempt's record written as a robomimic demo. ``stablenode collect``
(:mod:`.collect` for Lift, :mod:`.collect_tasks` for Can and Square) is built on it.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from stablenode_policy.envs.scene import close_sim_env, render_frame
from stablenode_policy.lift.wrist import WRIST_CAMERA

from .robomimic import RobomimicWriter, differing_keys

__all__ = [
    "LOW_DIM_KEYS",
    "WRIST_CAMERA",
    "Attempts",
    "CollectSummary",
    "attempt_results",
    "low_dim",
    "record_demos",
    "replay_frames",
    "write_record",
]

#: Low-dimensional observation keys stored per step, as robomimic names them.
LOW_DIM_KEYS = (
    "object",
    "robot0_eef_pos",
    "robot0_eef_quat",
    "robot0_gripper_qpos",
    "robot0_gripper_qvel",
    "robot0_joint_pos",
    "robot0_joint_pos_cos",
    "robot0_joint_pos_sin",
    "robot0_joint_vel",
)


@dataclass(frozen=True)
class CollectSummary:
    """What :func:`collect_demos` wrote.

    Attributes:
        path: The HDF5 file.
        demos: Demos written.
        attempts: Episodes run, failures included.
        total_samples: Steps over all demos (``data.attrs["total"]``).
        kept: Whether the file was a finished collection, found and kept as it was.
    """

    path: Path
    demos: int
    attempts: int
    total_samples: int
    kept: bool = False

    @property
    def success_rate(self) -> float:
        """Share of attempts that lifted the cube."""
        return self.demos / self.attempts


def low_dim(raw: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    obs = {key: np.array(raw[key], dtype=np.float64) for key in LOW_DIM_KEYS if key != "object"}
    obs["object"] = np.array(raw["object-state"], dtype=np.float64)
    return obs


def replay_frames(
    sim_env: Any, states: np.ndarray, config: Any, cameras: Sequence[str]
) -> dict[str, np.ndarray]:
    """Upright frames of the given flattened MuJoCo states from each camera:
    ``{"<camera>_image": uint8 (len(states), S, S, 3)}``."""
    size = config.image_size
    frames = {f"{c}_image": np.empty((len(states), size, size, 3), np.uint8) for c in cameras}
    for i, state in enumerate(states):
        sim_env.sim.set_state_from_flattened(state)
        sim_env.sim.forward()
        for camera in cameras:
            frames[f"{camera}_image"][i] = render_frame(sim_env, camera, size)
    return frames


class Attempts:
    """Scripted attempts in one simulator (``sim_env``, built from ``config``): a subclass's
    :meth:`run` gives an attempt's record or ``None``; a success gets its MuJoCo model and
    its frames, replayed from the recorded states, from each camera of ``cameras``."""

    def __init__(self, sim_env: Any, config: Any, cameras: Sequence[str]) -> None:
        self.sim_env, self.config, self.cameras = sim_env, config, tuple(cameras)

    def run(self, attempt: Any) -> dict[str, Any] | None:
        raise NotImplementedError

    def __call__(self, attempt: Any) -> dict[str, Any] | None:
        record = self.run(attempt)
        if record is None:
            return None
        # Read per demo: a hard-resetting config rebuilds the model every episode.
        record["model_file"] = self.sim_env.sim.model.get_xml()
        states = np.vstack([record["states"], record["final_state"]])
        record["frames"] = replay_frames(self.sim_env, states, self.config, self.cameras)
        return record

    def close(self) -> None:
        close_sim_env(self.sim_env)


_WORKER_ATTEMPTS: Any = None


def _worker_init(factory: Callable[..., Any], args: tuple[Any, ...]) -> None:
    global _WORKER_ATTEMPTS
    _WORKER_ATTEMPTS = factory(*args)


def _worker_attempt(attempt: Any) -> dict[str, Any] | None:
    assert _WORKER_ATTEMPTS is not None
    return _WORKER_ATTEMPTS(attempt)


@contextlib.contextmanager
def attempt_results(
    attempts: Sequence[Any], workers: int, factory: Callable[..., Any], args: tuple[Any, ...]
) -> Iterator[Iterator[dict[str, Any] | None]]:
    """Each attempt's result, in attempt order, from one runner ``factory(*args)`` (an attempt
    to its record or ``None``, with a ``close()``) or from ``workers`` processes holding one
    each."""
    if workers == 1:
        runner = factory(*args)
        try:
            yield map(runner, attempts)
        finally:
            runner.close()
        return
    ctx = mp.get_context("spawn")
    pool = ctx.Pool(workers, initializer=_worker_init, initargs=(factory, args))
    try:
        yield pool.imap(_worker_attempt, attempts)
    finally:
        pool.terminate()
        pool.join()


def write_record(w: RobomimicWriter, record: dict[str, Any], attrs: dict[str, Any]) -> None:
    """Adds one attempt's record (``actions``, ``states``, ``rewards``, the low-dimensional
    ``obs`` of every step and the one after, the replayed ``frames``, ``model_file``) to ``w``
    as a robomimic demo."""
    T = len(record["actions"])
    steps = record["obs"]
    obs = {k: np.stack([o[k] for o in steps[:-1]]) for k in steps[0]}
    next_obs = {k: np.stack([o[k] for o in steps[1:]]) for k in steps[0]}
    for key, images in record["frames"].items():
        obs[key], next_obs[key] = images[:-1], images[1:]
    dones = np.zeros(T, dtype=np.int64)
    dones[-1] = 1
    w.add_demo(
        actions=record["actions"],
        states=record["states"],
        rewards=record["rewards"],
        dones=dones,
        obs=obs,
        next_obs=next_obs,
        model_file=record["model_file"],
        attrs=attrs,
    )


def finished_collection(out: str | Path, env_args: dict[str, Any], n_demos: int) -> CollectSummary:
    """The summary of the finished collection at ``out`` if it holds ``n_demos`` demos of these
    ``env_args`` (a collection run again with ``resume`` once it is done); else ``ValueError``."""
    import json

    import h5py

    with h5py.File(out, "r") as f:
        held = json.loads(f["data"].attrs.get("env_args", "{}"))
        names = list(f["data"])
        total = int(f["data"].attrs.get("total", 0))
        attempts = [int(f["data"][n].attrs.get("stablenode_attempt", -1)) for n in names]
    wanted = json.loads(json.dumps(env_args))
    if held != wanted or len(names) != n_demos:
        differ = differing_keys(held, wanted)
        what = f"{', '.join(differ)} differ" if differ else f"{len(names)} demos, not {n_demos}"
        raise ValueError(
            f"{out} holds a finished collection with other settings ({what}); pass --force to "
            "replace it, or choose another --out"
        )
    return CollectSummary(Path(out), len(names), max(attempts, default=-1) + 1, total, kept=True)


def record_demos(
    out: str | Path,
    env_args: dict[str, Any],
    attempts: Sequence[Any],
    n_demos: int,
    runner: tuple[Callable[..., Any], tuple[Any, ...]],
    *,
    workers: int = 1,
    attrs_of: Callable[[int, dict[str, Any]], dict[str, Any]] = lambda i, record: {},
    valid_fraction: float = 0.1,
    seed: int = 0,
    progress: bool = True,
    desc: str = "collect",
    shortfall: Callable[[int, int], str] = lambda kept, tried: f"only {kept} of {tried}",
    resume: bool = False,
) -> CollectSummary:
    """Runs ``attempts`` in order (:func:`attempt_results` with ``runner = (factory, args)``)
    until ``n_demos`` succeeded, writing each success to ``out`` (robomimic's schema, with
    ``env_args``; ``attrs_of(i, record)`` are attempt ``i``'s demo attributes, beside
    ``stablenode_attempt = i``); the file is complete only when renamed at the end. With
    ``resume`` an interrupted collection of the same ``env_args`` goes on from the attempt
    after its last demo (:class:`~.robomimic.RobomimicWriter`), so the file is the one an
    uninterrupted collection writes, and a collection that finished is found at ``out`` and
    kept as it is (:func:`finished_collection`). Too few successes: ``ValueError(shortfall(kept,
    tried))``."""
    from tqdm import tqdm

    if resume and Path(out).exists():
        return finished_collection(out, env_args, n_demos)
    with RobomimicWriter(out, env_args, resume=resume) as w:
        kept = len(w.names)
        if kept > n_demos:
            raise ValueError(
                f"the interrupted collection of {out} holds {kept} demos, more than the "
                f"{n_demos} asked for; ask for more, or remove it ({w.partial})"
            )
        tried = int(w.demo_attrs(w.names[-1])["stablenode_attempt"]) + 1 if kept else 0
        bar = tqdm(total=n_demos, initial=kept, desc=desc, unit="demo", disable=not progress)
        try:
            if kept < n_demos:
                with attempt_results(attempts[tried:], workers, *runner) as results:
                    for record in results:
                        tried += 1
                        bar.set_postfix(attempts=tried)
                        if record is None:
                            continue
                        attrs = {**attrs_of(tried - 1, record), "stablenode_attempt": tried - 1}
                        write_record(w, record, attrs)
                        bar.update(1)
                        if len(w.names) == n_demos:
                            break
        finally:
            bar.close()
        if len(w.names) < n_demos:
            raise ValueError(shortfall(len(w.names), tried))
        path = w.close(valid_fraction=valid_fraction, seed=seed)
        total = w.total
    return CollectSummary(path=Path(path), demos=n_demos, attempts=tried, total_samples=total)
