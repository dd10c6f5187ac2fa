"""A short animated rollout: a demonstration, the plan a checkpoint makes, and its execution.

``python -m stablenode_policy.eval.success.animate --checkpoint checkpoints/lift120.pt --dataset
datasets/lift_scripted.hdf5 --seed 3 --out docs/lift120_rollout.webp`` writes one animation
(WebP, or GIF by the extension) in three parts, each seen through the ``agentview`` camera the
model plans from (left) and robosuite's ``sideview`` closer in (right; a task's ``frontview``):

1. **demonstration**: the dataset's demo whose cube lay nearest this trial's, replayed from its
   recorded MuJoCo states, its end-effector path drawn as it goes (green);
2. **plan**: this trial's first frame, with the path the model plans from that one frame drawn
   waypoint by waypoint (blue);
3. **execution**: the policy tracking that plan in the simulator, the executed path in red.

The paths are the world-frame positions projected through the camera's own matrices
(robosuite's ``camera_utils``), so they lie where the hand goes in the frame.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

from stablenode_policy.options import OPTIONS, HelpFormatter, integer

__all__ = ["SIDE_CAMERA", "animate_rollout", "main"]

DEMO_COLOUR = (30, 160, 60)
PLAN_COLOUR = (40, 90, 230)
EXECUTED_COLOUR = (230, 40, 40)
#: The second view's camera: robosuite's side view shows the approach's shape.
SIDE_CAMERA = "sideview"


class _View:
    """One camera's frames, rendered ``zoom`` times larger and cropped to ``size`` around a
    world point, and world points projected into those crops."""

    def __init__(self, sim: Any, camera: str, size: int, zoom: int = 1, centre=None) -> None:
        from robosuite.utils.camera_utils import get_camera_transform_matrix

        self.camera, self.size, self.full = camera, size, size * zoom
        self.matrix = get_camera_transform_matrix(sim, camera, self.full, self.full)
        self.offset = np.zeros(2, dtype=int)
        if centre is not None:
            corner = self.project(np.asarray(centre, float)[None])[0] - size / 2
            self.offset = np.clip(np.round(corner), 0, self.full - size).astype(int)

    def project(self, points: np.ndarray) -> np.ndarray:
        """World points ``(N, 3)`` to ``(column, row)`` pixels of the crop, ``(N, 2)``."""
        homogeneous = np.concatenate([points, np.ones((len(points), 1))], axis=1) @ self.matrix.T
        # robosuite's matrix maps to (column, row) of the upright frame render_frame returns
        return homogeneous[:, :2] / homogeneous[:, 2:3] - self.offset

    def render(self, sim_env: Any, paths=()) -> np.ndarray:
        """The crop of the current scene with ``(points, colour, dashed)`` paths drawn on it."""
        from stablenode_policy.envs.lift import render_frame

        x, y = self.offset
        frame = render_frame(sim_env, self.camera, self.full)[y : y + self.size, x : x + self.size]
        frame = frame.copy()
        for points, colour, dashed in paths:
            if len(points) > 1:
                _draw(frame, self.project(np.asarray(points)), colour, dashed)
        return frame


def _draw(frame: np.ndarray, pixels: np.ndarray, colour: tuple[int, ...], dashed=False) -> None:
    import cv2

    points = np.round(pixels).astype(np.int32)
    for i, (a, b) in enumerate(zip(points[:-1], points[1:], strict=True)):
        if not dashed or i % 2 == 0:
            cv2.line(frame, tuple(a), tuple(b), colour, 2, cv2.LINE_AA)


def _frame(views: list[_View], sim_env: Any, paths: list, text: str) -> np.ndarray:
    """The views side by side, under a caption bar."""
    import cv2

    frame = np.concatenate([view.render(sim_env, paths) for view in views], axis=1)
    bar = np.full((22, frame.shape[1], 3), 255, np.uint8)
    cv2.putText(bar, text, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    return np.concatenate([bar, frame], axis=0)


def _nearest_demo(dataset: Path, cube: np.ndarray) -> tuple[str, np.ndarray, np.ndarray]:
    """The demo whose grasp (the hand where it closes on the object,
    :func:`~stablenode_policy.lift.targets.approach_end`) is nearest ``cube`` in the plane:
    its name, states, eef path. (The grasp, not the object's recorded state: robosuite orders
    ``object-state`` differently per task.)"""
    import h5py

    from stablenode_policy.lift.targets import approach_end

    with h5py.File(dataset, "r") as f:
        names = list(f["data"])
        grasps = []
        for name in names:
            pos, grip = f[f"data/{name}/obs/robot0_eef_pos"][()], f[f"data/{name}/actions"][:, -1]
            grasps.append(pos[approach_end(grip, pos[:, 2])])
        grasps = np.array(grasps)
        name = names[int(np.argmin(np.linalg.norm(grasps[:, :2] - cube[:2], axis=1)))]
        demo = f[f"data/{name}"]
        return name, demo["states"][()], demo["obs/robot0_eef_pos"][()]


def animate_rollout(
    checkpoint: str | Path,
    dataset: str | Path,
    out: str | Path,
    seed: int = 0,
    size: int = 192,
    fps: float = 10.0,
    wrist: str | Path | None = None,
) -> dict[str, Any]:
    """Writes the animation; returns what it shows: the demo's name, the trial's seed, success, the
    steps executed and the frames of each part.

    Args:
        checkpoint: A checkpoint of ``stablenode train`` (Lift, or ``--task can``: then the
            trial is the task's, its object in robosuite's own placement).
        dataset: The robomimic file it was trained on (the demonstration comes from it).
        out: The file, ``.webp`` or ``.gif``.
        seed: The trial's reset seed (as ``stablenode evaluate``'s trial ``seed``).
        size: Side of each view, pixels.
        fps: Frames per second (one frame per control step in the execution).
        wrist: A Square wrist correction (``stablenode wrist``): the execution reads the
            wrist camera's frame as ``evaluate --wrist`` does, and shows the bent plan after.
    """
    import imageio.v2 as imageio

    from stablenode_policy.checkpoint import load_checkpoint
    from stablenode_policy.envs.lift import LiftConfig, LiftEnv
    from stablenode_policy.envs.tasks import TASKS, TaskConfig, TaskEnv
    from stablenode_policy.eval.success.scene import scene_of
    from stablenode_policy.eval.success.trials import with_wrist_frame
    from stablenode_policy.lift.policy import StableNODEPolicy

    policy = StableNODEPolicy.load(checkpoint, wrist=wrist)
    task = load_checkpoint(checkpoint, kind="lift").get("dataset", {}).get("task")
    if task in TASKS:  # Can, Square: robosuite's own placement
        env, key, done = TaskEnv(TaskConfig(task)), "object_pos", "succeeded"
    else:
        env, key, done = LiftEnv(LiftConfig(**scene_of(Path(checkpoint)))), "cube_pos", "lifted"
    try:
        sim_env, sim = env.sim_env, env.sim_env.sim
        obs, _ = env.reset(seed=seed)
        cube, first_state = obs[key].copy(), sim.get_state().flatten()
        # what the model sees, and a side view closer in, centred above the cube
        # a task's path spans its scene (Can: both bins), seen whole from the front
        side = (
            _View(sim, "frontview", size)
            if task in TASKS
            else _View(sim, SIDE_CAMERA, size, zoom=2, centre=cube + [0.0, 0.0, 0.12])
        )
        views = [_View(sim, env.config.camera, size), side]

        name, states, demo_path = _nearest_demo(Path(dataset), cube)
        demonstration = []
        for t in range(0, len(states), 2):
            sim.set_state_from_flattened(states[t])
            sim.forward()
            paths = [(demo_path[: t + 1], DEMO_COLOUR, False)]
            demonstration.append(_frame(views, sim_env, paths, f"demonstration ({name})"))

        sim.set_state_from_flattened(first_state)
        sim.forward()
        policy.reset()
        action = policy(obs)  # plans from obs["agentview_image"], the first frame
        plan = policy.last_plan[:, :3]
        planning = [
            _frame(views, sim_env, [(plan[:k], PLAN_COLOUR, False)], "plan from the first frame")
            for k in np.linspace(2, len(plan), 12).astype(int)
        ]
        planning += planning[-1:] * 5

        executed = [obs["robot0_eef_pos"].copy()]
        success, text, execution = False, "execution", []
        for _ in range(env.config.horizon):
            obs, _, terminated, truncated, info = env.step(action)
            executed.append(obs["robot0_eef_pos"].copy())
            if policy.wrist_correction is not None:  # the plan bent by the wrist frame
                plan, text = policy.tracker.waypoints, "execution, the grasp from the wrist"
            if terminated or truncated:
                success = bool(info["is_success"])
                text = f"execution: {'' if success else 'not '}{done}"
            paths = [(plan, PLAN_COLOUR, True), (executed, EXECUTED_COLOUR, False)]
            execution.append(_frame(views, sim_env, paths, text))
            if terminated or truncated:
                break
            action = policy(with_wrist_frame(policy, env, obs))
        execution += execution[-1:] * 10
    finally:
        env.close()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    # animated WebP is about a seventh of the GIF's size; both play in a browser
    extra = {"quality": 80} if out.suffix.lower() == ".webp" else {}
    imageio.mimsave(out, demonstration + planning + execution, duration=1000 / fps, loop=0, **extra)
    parts = {"demonstration": demonstration, "plan": planning, "execution": execution}
    shown = {"demo": name, "seed": seed, "success": success, "steps": len(executed) - 1}
    return shown | {part: len(frames) for part, frames in parts.items()}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m stablenode_policy.eval.success.animate",
        description=__doc__.split("\n\n")[0],
        formatter_class=HelpFormatter,
    )
    OPTIONS["checkpoint"].add(p, required=True, help="a stablenode train checkpoint")
    p.add_argument("--dataset", type=Path, required=True, help="the demos it was trained on")
    OPTIONS["seed"].add(p, help="the trial's reset seed")
    p.add_argument("--size", type=integer(32, 1024), default=192, help="each view's side, pixels")
    p.add_argument("--fps", type=float, default=10.0, help="frames per second")
    p.add_argument("--wrist", type=Path, help="Square: a wrist correction (stablenode wrist)")
    OPTIONS["out"].add(
        p, default=Path("runs/lift120_rollout.webp"), help="the animation (.webp or .gif)"
    )
    args = p.parse_args(argv)
    shown = animate_rollout(
        args.checkpoint, args.dataset, args.out, args.seed, args.size, args.fps, args.wrist
    )
    print(f"{args.out}: {shown}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
