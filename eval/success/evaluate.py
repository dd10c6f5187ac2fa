"""``stablenode evaluate``: headless Lift success rate over many seeded trials, in parallel.

Trial ``i`` resets ``StableNODE/Lift-v0`` with seed ``--seed + i`` (which fixes the cube's
position and yaw and the arm's start-pose noise) and runs one policy until the cube is lifted
or the horizon ends. Every policy named in ``--policy`` runs the same trials:

- ``checkpoint``: :class:`~stablenode_policy.lift.policy.StableNODEPolicy` from ``--checkpoint``;
- ``blind``: the scripted grasp aimed at the rectangle's centre, never told where the cube is
  (what the rectangle's size alone allows);
- ``expert``: the scripted demonstrator told the true cube position (the ceiling).

Each policy writes ``OUT/POLICY/trials.jsonl``, one record per trial appended (and flushed to
disk) as it finishes: trial, seed, cube position and yaw, success, steps, seconds, error.
Re-running with the same ``OUT`` runs only the trials missing there, so a stopped run resumes
and no trial appears twice; ``OUT/POLICY/run.json`` holds the settings, which must match, the
checkpoint file's SHA-256 among them (a checkpoint trained again at the same path is another
policy, and does not resume the first one's trials).
Trials run in ``--workers`` processes (one torch thread and one simulator each). An exception
in a trial (a MuJoCo instability included) is recorded as a failed trial with its message and
the worker rebuilds its env; a worker that dies is replaced and its trial recorded as failed.
``OUT/summary.md`` and ``OUT/summary.json`` compare the policies (success rate with a 95%
Wilson interval, steps to success); ``OUT/success_map.png`` shows outcomes over the cube
rectangle and ``OUT/paths.png`` planned against executed end-effector paths.

``--task can|square`` runs robomimic's Can and Square the same way, with their scripted
demonstrator as the blind and expert policies (:mod:`stablenode_policy.envs.tasks`).

The command's flags are in :mod:`stablenode_policy.eval.success.command`, the worker side (the
policies, one trial, the worker processes and the Ray actors' class) in
:mod:`stablenode_policy.eval.success.trials`, the reports in
:mod:`stablenode_policy.eval.success.report` (imported when the command line runs, since it
reads the records through :func:`load_records`).

Why one module: what is left is the driver side of one resumable run, which shares its state
from end to end: the settings a policy's trials are checked against, the trials still to run,
and the one writer of ``trials.jsonl`` that the local pool and the Ray actors both feed.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import queue
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from stablenode_policy.checks import SetupError, check_int, check_number
from stablenode_policy.envs.gl import require_headless_gl
from stablenode_policy.eval.peers.robomimic_agent import RobomimicAgent, is_robomimic_checkpoint
from stablenode_policy.eval.success.scene import check_task_checkpoint
from stablenode_policy.eval.success.trials import (
    FAULTS,
    LearnedPolicy,
    TrialRunner,
    failed_record,
    pool_worker,
)
from stablenode_policy.lift.policy import REPLAN_DISTANCE
from stablenode_policy.lift.tracker import TrackerConfig
from stablenode_policy.records import append_jsonl, file_sha256, open_jsonl, read_jsonl

__all__ = ["BACKENDS", "POLICIES", "STALL_STEPS", "evaluate", "load_records"]

POLICIES = ("checkpoint", "blind", "expert")
#: The learned gripper's stall rule by default (``--stall-steps``).
STALL_STEPS = TrackerConfig().stall_steps
BACKENDS = ("local", "ray")


# ---------------------------------------------------------------- the run (main side)


def load_records(path: str | Path) -> list[dict[str, Any]]:
    """The records of a ``trials.jsonl``; a torn last line (a killed writer) is ignored."""
    return read_jsonl(path)


def _gripper_of(checkpoint: str | Path) -> str:
    from stablenode_policy.checkpoint import load_checkpoint

    return load_checkpoint(checkpoint, kind="lift")["model_config"].get("gripper", "privileged")


def evaluate(
    out: str | Path,
    policy: str,
    trials: int,
    *,
    seed: int = 0,
    workers: int = 1,
    lift_config: dict[str, Any] | None = None,
    checkpoint: str | None = None,
    gripper: str | None = None,
    stall_steps: int = STALL_STEPS,
    push: dict[str, Any] | None = None,
    replan: int | None = None,
    replan_distance: float = REPLAN_DISTANCE,
    wrist: str | None = None,
    compile: bool = False,
    video: int = 0,
    progress: bool = True,
    backend: str = "local",
    address: str | None = None,
    trials_per_task: int = 8,
    faults: Mapping[int, str] | None = None,
    task: str = "lift",
    task_config: dict[str, Any] | None = None,
) -> list[dict[str, Any]]:
    """Runs (or resumes) one policy's trials; returns all its records, in trial order.

    Args:
        out: The run's folder; this policy's records go to ``out/policy/trials.jsonl``.
        policy: One of :data:`POLICIES`.
        trials: Number of trials.
        seed: Trial ``i`` uses seed ``seed + i``.
        workers: Worker processes.
        lift_config: :class:`~stablenode_policy.envs.LiftConfig` fields of the scene.
        checkpoint: The model, for ``policy="checkpoint"``.
        gripper: Override the model's gripper mode (``"privileged"``) or ``None``.
        stall_steps: The learned gripper's stall rule
            (:class:`~stablenode_policy.lift.tracker.TrackerConfig`); 0, off. Recorded in the
            run's settings only when on and the gripper is learned (records made before the
            rule existed resume as off).
        push: Push the cube mid-episode, ``{"step": k, "distance": [lo, hi]}`` (metres;
            :func:`~stablenode_policy.eval.success.trials.run_trial`); ``None``, never.
        replan: The checkpoint policy re-plans from a live frame every ``replan`` steps
            until its gripper closes (``StableNODEPolicy(replan_every=...)``; the scene
            renders a frame every ``replan`` steps); ``None``: it plans once. Other policies
            ignore it.
        replan_distance: Metres a new plan's goal must move to replace the current plan
            (``StableNODEPolicy(replan_distance=...)``); recorded with ``replan``.
        wrist: A task checkpoint policy's wrist-camera grasp correction (its path;
            ``StableNODEPolicy(wrist=...)``): the wrist camera's frame is rendered on the one
            step the policy reads it. ``None``: the plan from the first frame alone.
        compile: Plan through a compiled Euler step (each worker compiles once, seconds).
        video: Render trials ``0 .. video - 1`` into ``out/policy/videos/trial_NNNN.mp4``
            (each step rendered, ~40 ms a frame).
        progress: Show a progress bar with the running success rate.
        backend: ``"local"`` (local worker processes) or ``"ray"`` (Ray tasks on
            ``workers`` actors, each holding one simulator); the records are the same.
        address: The Ray cluster to join (``"auto"``, ``"HOST:PORT"``); ``None`` starts a
            local instance with ``workers`` CPUs on the loopback interface.
        trials_per_task: Trials in one Ray task.
        faults: Trials made to fail on purpose, ``{trial: "raise" | "kill"}`` (the trial
            raises, or its worker exits with status 17): how tests check that failures are
            recorded and the run goes on.
        task: ``"lift"``, or robomimic's ``"can"`` or ``"square"``
            (:class:`~stablenode_policy.envs.tasks.TaskEnv`, robosuite's own placement): a
            checkpoint trained on the task's demos (``stablenode train --task``), and its
            ``blind`` and ``expert`` policies, its scripted demonstrator
            (:class:`~stablenode_policy.eval.success.trials.TaskScriptedPolicy`); a failed
            task trial records how it failed (``failure``).
        task_config: :class:`~stablenode_policy.envs.tasks.TaskConfig` fields of a task's
            scene (``horizon``, ...).
    """

    from stablenode_policy.lift.model import GRASP_HEIGHT

    if policy not in POLICIES:
        raise ValueError(f"policy must be one of {POLICIES}, got {policy!r}")
    if backend not in BACKENDS:
        raise ValueError(f"--backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    if address is not None and backend != "ray":
        raise ValueError("--address only applies to --backend ray")
    require_headless_gl()  # one clear line here, not one failure per trial in the workers
    least_values = {"trials": 1, "workers": 1, "seed": 0, "video": 0, "trials-per-task": 1}
    for name, value in (
        ("trials", trials),
        ("workers", workers),
        ("seed", seed),
        ("video", video),
        ("trials-per-task", trials_per_task),
    ):
        least = least_values[name]
        check_int(f"--{name}", value, least, what=f"an int >= {least}")
    if policy == "checkpoint" and checkpoint is None:
        raise ValueError("--policy checkpoint needs --checkpoint PATH")
    learned = policy == "checkpoint"
    robomimic = learned and is_robomimic_checkpoint(checkpoint)
    if robomimic and (replan is not None or gripper is not None or compile):
        raise ValueError(
            f"{checkpoint} is a robomimic checkpoint, a closed-loop agent fed live frames at "
            "every step: --replan, --gripper and --compile apply to StableNODE checkpoints only"
        )
    if replan is not None:
        check_int("--replan", replan, 1, what="an int >= 1")
        check_number("--replan-distance", replan_distance, 0, finite=True)
    replan = replan if learned else None
    if wrist is not None and (task == "lift" or robomimic):
        raise ValueError("--wrist applies to a StableNODE checkpoint on a task (can, square)")
    wrist = wrist if learned else None
    if task != "lift":
        from stablenode_policy.envs.tasks import TaskConfig

        if push or gripper is not None:
            raise ValueError("--push and --gripper are Lift's options")
        config = TaskConfig(task, **(task_config or {}))  # validates
        spec = {
            "policy": policy,
            "task": task,
            "task_config": {"task": task, "horizon": config.horizon},
            "seed": seed,
        }
        if robomimic:
            check_task_checkpoint(checkpoint, task)
            spec.update(agent="robomimic", checkpoint=str(checkpoint))
            RobomimicAgent(checkpoint)  # fail here, not in every worker
        elif learned:
            check_task_checkpoint(checkpoint, task)
            spec.update(checkpoint=str(checkpoint), gripper=None, stall_steps=stall_steps)
            if replan is not None:  # the scene renders a live frame every `replan` steps
                spec["task_config"].update(later_frames="live", frame_every=replan)
                spec.update(replan=replan, replan_distance=replan_distance)
            if wrist is not None:
                spec["wrist"] = str(wrist)
            LearnedPolicy(checkpoint, None, stall_steps=stall_steps, replan_every=replan,
                          replan_distance=replan_distance, wrist=wrist)  # fail here # fmt: skip
        return _run_spec(out, policy, spec, trials, seed, workers, video, progress, backend,
                         address, trials_per_task, faults, compile)  # fmt: skip
    lift_config = dict(lift_config or {})
    from stablenode_policy.envs.lift import LiftConfig

    scene = LiftConfig(**lift_config)  # validates
    centre = (
        sum(scene.x_range) / 2,
        sum(scene.y_range) / 2,
        GRASP_HEIGHT,
    )
    if replan is not None:
        lift_config.update(later_frames="live", frame_every=replan)
    if robomimic or (learned and stall_steps and (gripper or _gripper_of(checkpoint)) != "learned"):
        stall_steps = 0  # a rule of the learned gripper alone
    spec = {  # what decides a trial's outcome; the baselines' do not name the checkpoint
        "policy": policy,
        **({"agent": "robomimic"} if robomimic else {}),
        "checkpoint": str(checkpoint) if learned else None,
        "gripper": gripper if learned else None,
        **({"stall_steps": stall_steps} if learned and stall_steps else {}),
        **({"replan": replan, "replan_distance": replan_distance} if replan is not None else {}),
        "lift_config": {
            **lift_config,
            "x_range": list(scene.x_range),
            "y_range": list(scene.y_range),
            "horizon": scene.horizon,
        },
        "centre": centre,
        "seed": seed,
        **({"push": {"step": push["step"], "distance": list(push["distance"])}} if push else {}),
    }
    if robomimic:  # fail here, not in every worker
        RobomimicAgent(spec["checkpoint"])
    elif policy == "checkpoint":
        LearnedPolicy(
            spec["checkpoint"],
            gripper,
            stall_steps=stall_steps,
            replan_every=replan,
            replan_distance=replan_distance,
        )
    return _run_spec(out, policy, spec, trials, seed, workers, video, progress, backend,
                     address, trials_per_task, faults, compile)  # fmt: skip


def _run_spec(
    out: str | Path,
    policy: str,
    spec: dict[str, Any],
    trials: int,
    seed: int,
    workers: int,
    video: int,
    progress: bool,
    backend: str,
    address: str | None,
    trials_per_task: int,
    faults: Mapping[int, str] | None,
    compile: bool,
) -> list[dict[str, Any]]:
    """Runs (or resumes) the trials of one policy's settings ``spec``: the records in
    ``out/policy/trials.jsonl``, the settings in ``out/policy/run.json``."""
    from tqdm.auto import tqdm

    folder = Path(out) / policy
    folder.mkdir(parents=True, exist_ok=True)
    settings_path = folder / "run.json"
    faults = dict(faults or {})
    if any(kind not in FAULTS for kind in faults.values()):
        raise ValueError(f"faults must map trials to one of {FAULTS}, got {faults!r}")
    run_spec = {**spec, "video": video, "out": str(folder), "faults": faults}
    run_spec["compile"] = compile  # how fast it plans, not what: resumes may differ in it
    settings = json.loads(json.dumps(spec))
    if spec.get("checkpoint"):  # the file's bytes: a checkpoint trained again at the same path
        settings["checkpoint_sha256"] = file_sha256(spec["checkpoint"])  # is another policy
    if settings_path.exists():
        saved = json.loads(settings_path.read_text())
        if "checkpoint_sha256" not in saved:  # written before the digest was recorded
            settings.pop("checkpoint_sha256", None)
        elif saved["checkpoint_sha256"] != settings.get("checkpoint_sha256"):
            raise ValueError(
                f"{settings_path} records trials of another file at {spec['checkpoint']} "
                f"(sha256 {saved['checkpoint_sha256'][:12]}, now "
                f"{settings['checkpoint_sha256'][:12]}): the checkpoint changed since those "
                "trials; use another --out"
            )
        if saved != settings:
            raise ValueError(f"{settings_path} records other settings ({saved}); use another --out")
    else:
        settings_path.write_text(json.dumps(settings, indent=1) + "\n")

    log_path = folder / "trials.jsonl"
    done = {r["trial"]: r for r in load_records(log_path) if r["trial"] < trials}
    pending = [i for i in range(trials) if i not in done]
    successes = sum(r["success"] for r in done.values())
    bar = tqdm(
        total=trials, initial=len(done), desc=policy, disable=not progress, dynamic_ncols=True
    )
    if pending:
        with open_jsonl(log_path) as log:

            def write(record: dict[str, Any]) -> None:
                nonlocal successes
                if "fatal" in record:  # the installation cannot run any trial: stop now
                    raise SetupError(f"trial {record['trial']}: {record['fatal']}")
                if record["trial"] in done:
                    return
                done[record["trial"]] = record
                append_jsonl(log, record)
                successes += bool(record["success"])
                bar.update(1)
                bar.set_postfix(success=f"{successes / len(done):.1%}")

            n = min(workers, len(pending))
            if backend == "ray":
                _run_ray(run_spec, pending, seed, n, write, address, trials_per_task)
            else:
                _run_pool(run_spec, pending, seed, n, write)
    bar.close()
    return [done[i] for i in range(trials)]


def _run_pool(spec: dict[str, Any], pending: list[int], seed: int, n: int, write: Any) -> None:
    ctx = mp.get_context("spawn")
    results = ctx.Queue()
    todo = list(reversed(pending))
    workers: dict[int, tuple[Any, Any]] = {}
    running: dict[int, int | None] = {}
    next_id = 0

    def start() -> None:
        nonlocal next_id
        tasks = ctx.Queue()
        proc = ctx.Process(target=pool_worker, args=(spec, tasks, results, next_id), daemon=True)
        proc.start()
        workers[next_id], running[next_id] = (proc, tasks), None
        feed(next_id)
        next_id += 1

    def feed(wid: int) -> None:
        proc, tasks = workers[wid]
        if todo:
            trial = todo.pop()
            running[wid] = trial
            tasks.put((trial, seed + trial))
        else:
            tasks.put(None)
            running[wid] = None

    try:
        for _ in range(n):
            start()
        while any(p.is_alive() for p, _ in workers.values()) or todo:
            try:
                kind, wid, payload = results.get(timeout=0.5)
            except queue.Empty:
                for wid, (proc, _) in list(workers.items()):
                    if proc.is_alive() or proc.exitcode is None:
                        continue
                    trial = running.pop(wid, None)
                    del workers[wid]
                    if trial is not None:
                        write(
                            failed_record(trial, seed + trial, f"worker exited ({proc.exitcode})")
                        )
                    if todo:
                        start()
                continue
            if kind == "done":
                write(payload)
                if wid in workers:
                    feed(wid)
    finally:
        for proc, _ in workers.values():
            if proc.is_alive():
                proc.terminate()
            proc.join(timeout=5)


def _run_ray(
    spec: dict[str, Any],
    pending: list[int],
    seed: int,
    n: int,
    write: Any,
    address: str | None,
    per_task: int,
) -> None:
    """The pending trials as Ray tasks of ``per_task`` trials on ``n`` actors, each holding one
    simulator. An actor that dies is replaced; its task's trials are retried one per task,
    so only the trial that kills its actor is recorded as failed (as with processes)."""
    from stablenode_policy.eval.cluster import ray_session

    with ray_session(address, n) as ray:
        from ray.exceptions import RayActorError

        actor_class = ray.remote(num_cpus=1)(TrialRunner)
        todo = [
            [(t, seed + t) for t in pending[i : i + per_task]]
            for i in range(0, len(pending), per_task)
        ]
        todo.reverse()
        in_flight: dict[Any, tuple[Any, list[tuple[int, int]]]] = {}
        idle = [actor_class.remote(spec) for _ in range(n)]
        while todo or in_flight:
            while idle and todo:
                actor, batch = idle.pop(), todo.pop()
                in_flight[actor.run_batch.remote(batch)] = (actor, batch)
            (ref,), _ = ray.wait(list(in_flight), num_returns=1)
            actor, batch = in_flight.pop(ref)
            try:
                records = ray.get(ref)
            except RayActorError as e:
                ray.kill(actor)
                idle.append(actor_class.remote(spec))
                if len(batch) == 1:
                    trial, trial_seed = batch[0]
                    write(failed_record(trial, trial_seed, f"worker exited ({type(e).__name__})"))
                else:
                    todo.extend([pair] for pair in reversed(batch))
                continue
            for record in records:
                write(record)
            idle.append(actor)


# ---------------------------------------------------------------- command line
