"""The worker side of ``stablenode evaluate``: one trial in one simulator, with one policy.

Holds the policies a trial runs (:class:`ScriptedPolicy`, the expert and the blind grasp;
:class:`LearnedPolicy`, a checkpoint), :func:`run_trial` (one episode and its record, with an
optional mp4), :class:`TrialRunner` (trials one after another, a failure recorded and the env
rebuilt; the Ray actors' class), :func:`pool_worker` (one worker process of the processes
backend) and the injected faults (:data:`FAULTS`) that tests use. Imports only numpy at module
level; torch, the env, the policy and OpenCV are imported where they are first needed, in the
worker. :mod:`stablenode_policy.eval.success.evaluate` runs these; nothing here imports it.

Why one module: it is all a worker imports, from the policy it builds to the record it sends
back (what a trial measures: its failure, its grasp, its push), each piece used only here.
"""

from __future__ import annotations

import math
import os
import queue
import time
import traceback
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "FAULTS",
    "PATH_TRIALS",
    "FAILURES",
    "LearnedPolicy",
    "ScriptedPolicy",
    "TaskScriptedPolicy",
    "TrialRunner",
    "failed_record",
    "pool_worker",
    "run_trial",
    "with_wrist_frame",
]

#: Trials whose planned and executed paths are stored in their records (for the figure).
PATH_TRIALS = 4
#: Faults a trial can be given on purpose (``evaluate(..., faults={trial: kind})``, for tests):
#: ``"raise"`` makes the trial raise, ``"kill"`` makes the worker running it exit (status 17),
#: ``"simulator"`` makes its env fail to build as an untested mujoco pairing does.
FAULTS = ("raise", "kill", "simulator")


class ScriptedPolicy:
    """The scripted grasp, told the true cube position (expert) or the centre (blind)."""

    def __init__(self, blind: bool, centre: Sequence[float]) -> None:
        from stablenode_policy.datasets.scripted import ScriptedLiftExpert

        self.expert = ScriptedLiftExpert()
        self.blind, self.centre = blind, np.asarray(centre, dtype=np.float64)
        self.last_plan: np.ndarray | None = None

    def reset(self, obs: dict[str, np.ndarray]) -> None:
        self.expert.reset(self.centre if self.blind else obs["cube_pos"])
        self.last_plan = None

    def __call__(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        if self.blind:  # never let it see the cube
            obs = {k: v for k, v in obs.items() if k != "cube_pos"}
        action = self.expert(obs)
        if self.last_plan is None:
            self.last_plan = self.expert.plan[0].copy()
        return action


class TaskScriptedPolicy:
    """A task's scripted demonstrator (:mod:`~stablenode_policy.datasets.task_experts`), told
    the true object pose (expert) or, blind, the centre of robosuite's placement region with
    the object unturned (what knowing the task but not the scene allows). Its phases are the
    same every trial (drawn once, seed 0)."""

    def __init__(self, task: str, blind: bool) -> None:
        self.task, self.blind = task, blind
        self.env: Any = None
        self.last_plan: np.ndarray | None = None
        self._seen: dict[str, np.ndarray] = {}

    def bind(self, env: Any) -> None:
        self.env = env

    def _placement_centre(self) -> np.ndarray:
        from stablenode_policy.envs.tasks import placement_region

        low, high = placement_region(self.env.sim_env)
        return (low + high) / 2

    def _reading(self, obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        if not self.blind:
            return obs
        return {**obs, **self._seen}  # never the true object pose

    def reset(self, obs: dict[str, np.ndarray]) -> None:
        from stablenode_policy.datasets.collect_tasks import scene_facts
        from stablenode_policy.datasets.task_experts import EXPERTS, PhaseExpert

        assert self.env is not None, "bind(env) first"
        if self.blind:
            xy = self._placement_centre()
            self._seen = {
                "object_pos": np.array([*xy, obs["object_pos"][2]]),
                "object_quat": np.array([0.0, 0.0, 0.0, 1.0]),
            }
        facts = scene_facts(self.task, self.env.sim_env, self._reading(obs))
        if self.blind and "handle" in facts:  # the handle where an unturned nut has it
            live = facts["handle"](obs)
            arm = np.linalg.norm((live - obs["object_pos"])[:2])
            seen = self._seen["object_pos"]
            facts["handle"] = lambda _obs: np.array([seen[0] + arm, seen[1], live[2]])
        self.expert = PhaseExpert()
        self.expert.reset(EXPERTS[self.task](np.random.default_rng(0)), facts)

    def __call__(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        return self.expert(self._reading(obs))


class LearnedPolicy:
    """A trained :class:`~stablenode_policy.lift.policy.StableNODEPolicy`, as a trial runs it."""

    def __init__(
        self,
        checkpoint: str,
        gripper: str | None,
        compile: bool = False,
        stall_steps: int | None = None,
        replan_every: int | None = None,
        replan_distance: float | None = None,
        wrist: str | None = None,
    ) -> None:
        from stablenode_policy.lift.policy import StableNODEPolicy
        from stablenode_policy.lift.tracker import TrackerConfig

        tracker = TrackerConfig() if stall_steps is None else TrackerConfig(stall_steps=stall_steps)
        self.policy = StableNODEPolicy.load(
            checkpoint,
            gripper=gripper,
            compile=compile,
            tracker_config=tracker,
            replan_every=replan_every,
            **({} if replan_distance is None else {"replan_distance": replan_distance}),
            wrist=wrist,
        )
        self.env: Any = None

    @property
    def replan_every(self) -> int | None:
        return self.policy.replan_every

    @property
    def replans(self) -> int:
        """Plans taken after the first in this episode."""
        return self.policy.replans

    @property
    def plans(self) -> int:
        """Plans made in this episode, taken or not."""
        return self.policy.plans

    @property
    def last_plan(self) -> np.ndarray | None:
        plan = self.policy.last_plan
        return None if plan is None else plan[:, :3]

    def bind(self, env: Any) -> None:
        """With a wrist correction: renders the wrist frame from ``env`` on the one step the
        policy reads it (``StableNODEPolicy.wants_wrist``), the frame a ``wrist_every=1``
        scene would give then, instead of every step."""
        self.env = env

    def reset(self, obs: dict[str, np.ndarray]) -> None:
        self.policy.reset()

    def __call__(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        if self.env is not None:
            obs = with_wrist_frame(self.policy, self.env, obs)
        return self.policy(obs)


def with_wrist_frame(policy: Any, env: Any, obs: dict[str, Any]) -> dict[str, Any]:
    """``obs`` with the wrist camera's frame added when ``policy`` (a
    :class:`~stablenode_policy.lift.policy.StableNODEPolicy`) reads it on this call: the frame
    a ``wrist_every=1`` scene would give then, rendered from ``env`` on that step only."""
    if not policy.wants_wrist(obs):
        return obs
    from stablenode_policy.envs.scene import render_frame
    from stablenode_policy.lift.wrist import WRIST_CAMERA, WRIST_IMAGE

    frame = render_frame(env.sim_env, WRIST_CAMERA, env.config.image_size)
    return {**obs, WRIST_IMAGE: frame}


def _make_policy(spec: dict[str, Any]) -> Any:
    if spec["policy"] == "checkpoint" and spec.get("agent") == "robomimic":
        from stablenode_policy.eval.peers.robomimic_agent import RobomimicAgent

        return RobomimicAgent(spec["checkpoint"])
    if spec["policy"] == "checkpoint":
        return LearnedPolicy(
            spec["checkpoint"],
            spec["gripper"],
            spec.get("compile", False),
            spec.get("stall_steps", 0),
            spec.get("replan"),
            spec.get("replan_distance"),
            spec.get("wrist"),
        )
    if spec.get("task", "lift") != "lift":
        return TaskScriptedPolicy(spec["task"], spec["policy"] == "blind")
    return ScriptedPolicy(spec["policy"] == "blind", spec["centre"])


def _make_env(spec: dict[str, Any]) -> Any:
    if spec.get("task", "lift") != "lift":
        from stablenode_policy.envs.tasks import TaskConfig, TaskEnv

        return TaskEnv(TaskConfig(**spec["task_config"]))
    from stablenode_policy.envs.lift import LiftEnv

    return LiftEnv(**spec["lift_config"])


#: How a task trial (Can, Square) failed: never lifted off where it came to rest (``"missed
#: grasp"``), still in the gripper's grasp at the end (``"not released"``, robosuite's contact
#: test), lifted and let go away from its goal (``"dropped"``), or let go at its goal but not
#: in it (``"misplaced"``: Square's nut on or against its peg, Can's can in the wrong part of
#: bin 2; :func:`_at_goal`).
FAILURES = ("missed grasp", "not released", "dropped", "misplaced")
_LIFTED = 0.03  # metres above its resting height that count as lifted
_SETTLE = 10  # steps within which a dropped object has come to rest
#: Square's nut touches its peg where the nut's centre lies nearer the peg's axis than the
#: ring's outer half-width (43.75 mm, robosuite's ``square-nut.xml``) and the peg's (16 mm).
NUT_AT_PEG = 0.04375 + 0.016


def _task_failure(heights: list[float], held: bool, at_goal: bool) -> str:
    """A failed task trial's reason (:data:`FAILURES`) from the object's heights along it,
    whether the gripper ``held`` it at the end and whether it ended ``at_goal``."""
    # From where the object comes to rest: robosuite drops Square's nut from 6 cm above the
    # table at reset and it lands within 5 steps, so its first height is not its rest.
    rest = int(np.argmin(heights[:_SETTLE]))
    if max(heights[rest:]) - heights[rest] < _LIFTED:
        return "missed grasp"
    if held:
        return "not released"
    return "misplaced" if at_goal else "dropped"


def _at_goal(env: Any, position: Any) -> bool:
    """Whether an object at ``position`` (world, metres) lies at its task's goal in the table
    plane: Square's nut within :data:`NUT_AT_PEG` of the square peg's axis (on it, around it
    or against it), Can's can over bin 2 (robosuite's goal bin, any of its four parts)."""
    sim_env = env.sim_env
    xy = np.asarray(position, dtype=np.float64)[:2]
    if hasattr(sim_env, "nuts"):
        peg = np.asarray(sim_env.sim.data.body_xpos[sim_env.peg1_body_id])[:2]
        return bool(np.linalg.norm(xy - peg) < NUT_AT_PEG)
    centre, half = np.asarray(sim_env.bin2_pos)[:2], np.asarray(sim_env.bin_size)[:2] / 2
    return bool(np.all(np.abs(xy - centre) < half))


def _held(env: Any) -> bool:
    """Whether the gripper grasps the task's object now (robosuite's ``_check_grasp``: both
    fingers' pads touch it)."""
    sim_env = env.sim_env
    gripper = sim_env.robots[0].gripper
    gripper = gripper["right"] if isinstance(gripper, dict) else gripper
    if hasattr(sim_env, "nuts"):
        target = sim_env.nuts[sim_env.nut_id]
    else:
        target = sim_env.objects[sim_env.object_id]
    return bool(sim_env._check_grasp(gripper=gripper, object_geoms=target))


def _cube_yaw(env: Any) -> float:
    sim_env = env.sim_env
    w, x, y, z = sim_env.sim.data.body_xquat[sim_env.cube_body_id]
    return float(math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


def run_trial(
    env: Any,
    policy: Any,
    trial: int,
    seed: int,
    keep_path: bool,
    video: Path | None = None,
    push: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """One episode; its record. With ``video``, every step is also rendered into that mp4.
    With ``push`` (``{"step": k, "distance": [lo, hi]}``), the cube is pushed before step
    ``k`` by a distance uniform in ``[lo, hi]`` metres in a direction uniform in angle, both
    drawn from the trial's seed; the record's ``push`` holds ``[dx, dy]``. Once the policy
    first tells the gripper to close, the record's ``grasp`` holds where the hand and what it
    should grasp were then (:func:`_grasp`)."""
    t0 = time.perf_counter()
    obs, _ = env.reset(seed=seed)
    frames = [] if video is None else [_video_frame(env)]
    task = "cube_pos" not in obs  # Can or Square: an object, not Lift's cube
    record: dict[str, Any] = {"trial": trial, "seed": seed}
    if task:
        from stablenode_policy.lift.rotations import yaw_of

        record["object"] = [round(float(v), 6) for v in obs["object_pos"]]
        record["object_yaw"] = round(yaw_of(obs["object_quat"]), 6)
        heights = [float(obs["object_pos"][2])]
    else:
        record["cube"] = [round(float(v), 6) for v in obs["cube_pos"]]
        record["cube_yaw"] = round(_cube_yaw(env), 6)
    record.update(success=False, steps=0)
    if env.config.hard_reset:  # each episode draws its own cube (half-sizes, metres)
        model = env.sim_env.sim.model
        size = model.geom_size[model.geom_name2id("cube_g0")]
        record["cube_size"] = [round(float(v), 6) for v in size]
    if hasattr(policy, "bind"):  # a closed-loop agent that renders its own observations
        policy.bind(env)
    policy.reset(obs)
    path = [obs["robot0_eef_pos"].copy()]
    success, steps, policy_s = False, 0, 0.0
    while True:
        if push is not None and steps == push["step"]:
            record["push"] = _push(env, push, seed)
        t = time.perf_counter()
        action = policy(obs)
        policy_s += time.perf_counter() - t
        if "grasp" not in record and action[6] > 0:
            record["grasp"] = _grasp(env, obs, steps)
        obs, _, terminated, truncated, info = env.step(action)
        steps += 1
        path.append(obs["robot0_eef_pos"].copy())
        if task:
            heights.append(float(obs["object_pos"][2]))
        if video is not None:
            frames.append(_video_frame(env))
        if terminated or truncated:
            success = bool(info["is_success"])
            break
    record.update(success=success, steps=steps, seconds=round(time.perf_counter() - t0, 4))
    if task:
        record["object_end"] = [round(float(v), 5) for v in obs["object_pos"]]
        if not success:
            held, at_goal = _held(env), _at_goal(env, obs["object_pos"])
            record["failure"] = _task_failure(heights, held, at_goal)
    # The policy's own cost per control step (planning, rendering what it reads, acting).
    record["policy_ms"] = round(1000 * policy_s / max(steps, 1), 3)
    if getattr(policy, "replan_every", None):
        record.update(plans=policy.plans, replans=policy.replans)
    correction = getattr(getattr(policy, "policy", None), "wrist_correction", None)
    if correction is not None:  # what the wrist camera's frame moved the grasp by
        record["wrist"] = {
            "step": int(correction["step"]),
            "shift": [round(float(v), 5) for v in correction["shift"]],
            "turn": round(float(correction["turn"]), 5),
        }
        if correction.get("direction") is not None:  # the handle's, from the hand's heading
            record["wrist"]["direction"] = [round(float(v), 4) for v in correction["direction"]]
    if keep_path:
        record["executed"] = np.round(np.array(path), 5).tolist()
        plan = policy.last_plan
        record["planned"] = None if plan is None else np.round(plan, 5).tolist()
    if video is not None:
        _write_video(video, frames, env.config.control_freq)
        record["video"] = video.name
    record["error"] = None
    return record


def _grasp(env: Any, obs: dict[str, Any], step: int) -> dict[str, Any]:
    """Where the hand is when the gripper is first told to close (``step``), beside what the
    demonstrator grasps at that moment: Lift's cube centre, Can's can centre, Square's handle
    site (with the nut's centre, which gives the handle's direction)."""
    record: dict[str, Any] = {"step": step, "hand": obs["robot0_eef_pos"]}
    if "cube_pos" in obs:
        record["target"] = obs["cube_pos"]
    elif env.config.task == "square":
        from stablenode_policy.datasets.collect_tasks import scene_facts

        record["target"] = scene_facts("square", env.sim_env, obs)["handle"](obs)
        record["object"] = obs["object_pos"]
    else:
        record["target"] = obs["object_pos"]
    return {k: v if k == "step" else [round(float(x), 5) for x in v] for k, v in record.items()}


def _push(env: Any, push: dict[str, Any], seed: int) -> list[float]:
    from stablenode_policy.envs.lift import draw_push_vector

    rng = np.random.default_rng([seed, 1])  # its own stream: the episode's draws are unchanged
    dx, dy = draw_push_vector(rng, *push["distance"])
    env.push_cube(dx, dy)
    return [round(dx, 6), round(dy, 6)]


VIDEO_SIZE = 256


def _video_frame(env: Any) -> Any:
    from stablenode_policy.envs.lift import render_frame

    return render_frame(env.sim_env, env.config.camera, VIDEO_SIZE)


def _write_video(path: Path, frames: list[Any], fps: float) -> None:
    """An H.264 mp4 (yuv420p, which browsers play) through imageio's ffmpeg."""
    import imageio.v2 as imageio

    path.parent.mkdir(parents=True, exist_ok=True)
    with imageio.get_writer(
        path, fps=fps, codec="libx264", pixelformat="yuv420p", macro_block_size=16
    ) as writer:
        for frame in frames:
            writer.append_data(frame)


class TrialRunner:
    """Runs trials one after another in one simulator and one policy, built on first use.

    Both backends use it, the local worker processes and the Ray actors, so a trial gives
    the same record wherever it runs. A trial that raises is recorded as failed with its
    message, and the env is rebuilt for the next one.
    """

    def __init__(self, spec: dict[str, Any]) -> None:
        import torch

        torch.set_num_threads(1)
        self.spec = spec
        self.faults = {int(k): v for k, v in spec.get("faults", {}).items()}
        self.env: Any = None
        self.policy: Any = None

    def run(self, trial: int, seed: int) -> dict[str, Any]:
        spec = self.spec
        try:
            if self.faults.get(trial) == "simulator":  # see FAULTS
                from stablenode_policy.envs.scene import simulator_error

                raise simulator_error(AssertionError("injected: the model does not load"))
            if self.env is None:
                self.env = _make_env(spec)
            if self.policy is None:
                self.policy = _make_policy(spec)
            if self.faults.get(trial) == "kill":  # see FAULTS
                os._exit(17)
            if self.faults.get(trial) == "raise":
                raise RuntimeError(f"injected fault in trial {trial}")
            video = None
            if trial < spec["video"]:
                video = Path(spec["out"]) / "videos" / f"trial_{trial:04d}.mp4"
            keep = trial < PATH_TRIALS
            return run_trial(self.env, self.policy, trial, seed, keep, video, spec.get("push"))
        except Exception as e:  # recorded, and the run goes on with a fresh env
            from stablenode_policy.checks import SetupError

            if isinstance(e, SetupError):  # no trial can run: the run stops (evaluate)
                self.close()
                return {"trial": trial, "seed": seed, "fatal": f"{type(e).__name__}: {e}"}
            record = failed_record(trial, seed, f"{type(e).__name__}: {e}")
            record["traceback"] = traceback.format_exc(limit=5)
            self.close()
            return record

    def run_batch(self, batch: Sequence[tuple[int, int]]) -> list[dict[str, Any]]:
        """Records of ``(trial, seed)`` pairs, in order (one Ray task)."""
        return [self.run(trial, seed) for trial, seed in batch]

    def close(self) -> None:
        if self.env is not None:
            try:
                self.env.close()
            except Exception:
                pass
        self.env = None


def pool_worker(spec: dict[str, Any], tasks: Any, results: Any, worker_id: int) -> None:
    """One worker process of the local backend (spawned, so module level): runs the
    ``(trial, seed)`` tasks it gets until ``None``, reporting ``("start" | "done", ...)``."""
    runner = TrialRunner(spec)
    parent = os.getppid()
    while True:
        try:
            task = tasks.get(timeout=1.0)
        except queue.Empty:
            if os.getppid() != parent:  # the run was killed: do not linger as an orphan
                break
            continue
        if task is None:
            break
        trial, seed = task
        results.put(("start", worker_id, trial))
        results.put(("done", worker_id, runner.run(trial, seed)))
    runner.close()


def failed_record(trial: int, seed: int, error: str) -> dict[str, Any]:
    """The record of a trial that failed with ``error`` before it could give its own."""
    return {"trial": trial, "seed": seed, "success": False, "steps": 0, "error": error}
