"""A short animated rollout: a demonstration, the plan a checkpoint makes, and its execution.

``python -m stablenode_policy.eval.animate --checkpoint checkpoints/lift120.pt --dataset
datasets/lift_scripted.hdf5 --seed 3 --out docs/lift120_rollout.gif`` writes one GIF in three
parts, all seen through the ``agentview`` camera the model plans from:

1. **demonstration**: the dataset's demo whose cube lay nearest this trial's, replayed from its
   recorded MuJoCo states, its end-effector path drawn as it goes (grey);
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

__all__ = ["animate_rollout", "main"]

DEMO_COLOUR = (150, 150, 150)
PLAN_COLOUR = (40, 90, 230)
EXECUTED_COLOUR = (230, 40, 40)


def _projector(sim: Any, camera: str, size: int) -> Any:
    """World points ``(N, 3)`` to upright pixel ``(x, y)`` positions ``(N, 2)``."""
    from robosuite.utils.camera_utils import get_camera_transform_matrix

    matrix = get_camera_transform_matrix(sim, camera, size, size)

    def project(points: np.ndarray) -> np.ndarray:
        homogeneous = np.concatenate([points, np.ones((len(points), 1))], axis=1) @ matrix.T
        col_row = homogeneous[:, :2] / homogeneous[:, 2:3]  # robosuite's (x, y), bottom-up rows
        return np.stack([col_row[:, 0], size - 1 - col_row[:, 1]], axis=1)

    return project


def _draw(frame: np.ndarray, pixels: np.ndarray, colour: tuple[int, ...], dashed=False) -> None:
    import cv2

    points = np.round(pixels).astype(np.int32)
    for i, (a, b) in enumerate(zip(points[:-1], points[1:], strict=True)):
        if not dashed or i % 2 == 0:
            cv2.line(frame, tuple(a), tuple(b), colour, 2, cv2.LINE_AA)


def _caption(frame: np.ndarray, text: str) -> np.ndarray:
    import cv2

    out = frame.copy()
    cv2.rectangle(out, (0, 0), (out.shape[1], 22), (255, 255, 255), -1)
    cv2.putText(out, text, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    return out


def _nearest_demo(dataset: Path, cube: np.ndarray) -> tuple[str, np.ndarray, np.ndarray]:
    """The demo whose first cube position is nearest ``cube``: its name, states, eef path."""
    import h5py

    with h5py.File(dataset, "r") as f:
        names = list(f["data"])
        cubes = np.array([f[f"data/{name}/obs/object"][0, :3] for name in names])
        name = names[int(np.argmin(np.linalg.norm(cubes[:, :2] - cube[:2], axis=1)))]
        demo = f[f"data/{name}"]
        return name, demo["states"][()], demo["obs/robot0_eef_pos"][()]


def animate_rollout(
    checkpoint: str | Path,
    dataset: str | Path,
    out: str | Path,
    seed: int = 0,
    size: int = 256,
    fps: float = 10.0,
) -> dict[str, Any]:
    """Writes the GIF; returns what it shows (demo name, trial seed, success, frame counts).

    Args:
        checkpoint: A Lift checkpoint of ``stablenode train``.
        dataset: The robomimic file it was trained on (the demonstration comes from it).
        out: The GIF's path.
        seed: The trial's reset seed (as ``stablenode evaluate``'s trial ``seed``).
        size: Side of the frames, pixels.
        fps: Frames per second of the GIF (one frame per control step in the execution).
    """
    import imageio.v2 as imageio

    from stablenode_policy.envs.lift import LiftConfig, LiftEnv, render_frame
    from stablenode_policy.eval.evaluate import scene_of
    from stablenode_policy.lift.policy import StableNODEPolicy

    policy = StableNODEPolicy.load(checkpoint)
    env = LiftEnv(LiftConfig(**scene_of(Path(checkpoint))))
    frames: list[np.ndarray] = []
    try:
        sim_env, sim = env.sim_env, env.sim_env.sim
        camera = env.config.camera
        obs, _ = env.reset(seed=seed)
        cube, first_state = obs["cube_pos"].copy(), sim.get_state().flatten()
        project = _projector(sim, camera, size)

        name, states, demo_path = _nearest_demo(Path(dataset), cube)
        demo_pixels = project(demo_path)
        for t in range(0, len(states), 2):
            sim.set_state_from_flattened(states[t])
            sim.forward()
            frame = render_frame(sim_env, camera, size)
            _draw(frame, demo_pixels[: t + 1], DEMO_COLOUR)
            frames.append(_caption(frame, f"demonstration ({name})"))

        sim.set_state_from_flattened(first_state)
        sim.forward()
        first = render_frame(sim_env, camera, size)
        policy.reset()
        action = policy(obs)  # plans from obs["agentview_image"], the 84x84 first frame
        plan_pixels = project(policy.last_plan[:, :3])
        for k in np.linspace(2, len(plan_pixels), 12).astype(int):
            frame = first.copy()
            _draw(frame, plan_pixels[:k], PLAN_COLOUR)
            frames.append(_caption(frame, "plan from the first frame"))
        frames += frames[-1:] * 5

        executed = [obs["robot0_eef_pos"].copy()]
        success = False
        for _ in range(env.config.horizon):
            obs, _, terminated, truncated, info = env.step(action)
            executed.append(obs["robot0_eef_pos"].copy())
            frame = render_frame(sim_env, camera, size)
            _draw(frame, plan_pixels, PLAN_COLOUR, dashed=True)
            _draw(frame, project(np.array(executed)), EXECUTED_COLOUR)
            frames.append(_caption(frame, "execution" + (": lifted" if success else "")))
            if terminated or truncated:
                success = bool(info["is_success"])
                break
            action = policy(obs)
        frames[-1] = _caption(frames[-1], "execution: lifted" if success else "execution")
        frames += frames[-1:] * 10
    finally:
        env.close()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    imageio.mimsave(out, frames, duration=1000 / fps, loop=0)
    return {"demo": name, "seed": seed, "success": success, "frames": len(frames)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m stablenode_policy.eval.animate",
        description=__doc__.split("\n\n")[0],
        formatter_class=HelpFormatter,
    )
    p.add_argument("--checkpoint", type=Path, required=True, help="a Lift checkpoint")
    p.add_argument("--dataset", type=Path, required=True, help="the demos it was trained on")
    OPTIONS["seed"].add(p, help="the trial's reset seed")
    p.add_argument("--size", type=integer(32, 1024), default=256, help="frame side, pixels")
    p.add_argument("--fps", type=float, default=10.0, help="GIF frames per second")
    OPTIONS["out"].add(p, default=Path("docs/lift120_rollout.gif"), help="the GIF to write")
    args = p.parse_args(argv)
    shown = animate_rollout(args.checkpoint, args.dataset, args.out, args.seed, args.size, args.fps)
    print(f"{args.out}: {shown}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
