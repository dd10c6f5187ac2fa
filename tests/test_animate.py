"""The animated rollout: world points land where the camera sees them, and the GIF holds the
demonstration, the plan and the execution."""

from __future__ import annotations

from pathlib import Path

import h5py
import imageio.v2 as imageio
import numpy as np
import pytest
from PIL import Image, ImageSequence
from test_datasets_robomimic import collected  # noqa: F401 (the module's fixture)
from test_envs import red_mask

from stablenode_policy.envs.lift import LiftEnv, render_frame
from stablenode_policy.eval.success.animate import _nearest_demo, _View, animate_rollout

pytestmark = pytest.mark.sim

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("seed", [0, 5])
def test_the_cube_projects_onto_its_red_pixels(seed):
    env = LiftEnv()
    try:
        obs, _ = env.reset(seed=seed)
        frame = render_frame(env.sim_env, "agentview", 256)
        rows, cols = np.nonzero(red_mask(frame))
        assert len(rows) > 50
        project = _View(env.sim_env.sim, "agentview", 256).project
        # the top face's centre: the red pixels seen from above and in front
        top = obs["cube_pos"] + np.array([0.0, 0.0, 0.02])
        (x, y), (_, y0) = project(top[None])[0], project(obs["cube_pos"][None])[0]
        assert cols.min() <= x <= cols.max() and rows.min() <= y <= rows.max()
        assert abs(x - cols.mean()) < 4 and y0 > y  # upright: higher points lie higher up
        # a crop of a frame rendered twice as large, centred on the cube
        side = _View(env.sim_env.sim, "sideview", 128, zoom=2, centre=obs["cube_pos"])
        crop = side.render(env.sim_env)
        rows, cols = np.nonzero(red_mask(crop))
        assert crop.shape == (128, 128, 3) and len(rows) > 10
        np.testing.assert_allclose(side.project(obs["cube_pos"][None])[0], 63.5, atol=1)
        assert abs(cols.mean() - 63.5) < 6 and abs(rows.mean() - 63.5) < 6
    finally:
        env.close()


def test_the_gif_shows_a_demonstration_a_plan_and_its_execution(collected, tmp_path):  # noqa: F811
    demos = collected  # two scripted demos; the plan is the shipped model's
    out = tmp_path / "rollout.gif"
    shown = animate_rollout(ROOT / "checkpoints" / "lift120.pt", demos, out, seed=1, size=64)
    frames = imageio.mimread(out)
    with h5py.File(demos, "r") as f:
        cube, T = (
            f[f"data/{shown['demo']}/obs/object"][0, :3],
            f[f"data/{shown['demo']}/states"].shape[0],
        )
    assert _nearest_demo(demos, cube)[0] == shown["demo"]
    assert shown["demonstration"] == (T + 1) // 2  # every second recorded state
    assert shown["plan"] == 12 + 5  # drawn waypoint by waypoint, then held
    assert shown["execution"] == shown["steps"] + 10  # every step, the last held
    # Pillow merges repeated frames into one, their durations summed: the time adds up
    total = sum(shown[part] for part in ("demonstration", "plan", "execution"))
    with Image.open(out) as gif:
        durations = [frame.info["duration"] for frame in ImageSequence.Iterator(gif)]
    assert len(durations) == len(frames) and sum(durations) == pytest.approx(100 * total, abs=total)
    assert frames[0].shape[:2] == (22 + 64, 2 * 64)  # a caption bar over two views
    blue = [((f[..., 2] > 150) & (f[..., 0] < 120)).sum() for f in np.array(frames, int)]
    assert max(blue[: shown["demonstration"] // 2]) <= 5 < max(blue)  # the plan is drawn
    assert not np.array_equal(frames[0], frames[-1])
