"""Synthetic demos with the cube moved in the first frame: pixels, paths, determinism."""

from __future__ import annotations

import numpy as np
import pytest

from stablenode_policy.datasets import Demos, DemoStyle, plan_lift
from stablenode_policy.datasets.augment import (
    augment_demos,
    backproject,
    cube_centroid,
    cube_mask,
    pixel_map,
    shift_cube,
)
from stablenode_policy.lift.targets import approach_end

RECT = {"x_range": (-0.03, 0.03), "y_range": (-0.02, 0.02)}
PX_PER_M = 300.0  # the drawn scene: row 42 + 300 x, column 42 + 300 y


def scene(cube_xy, size=6):
    """A grey table with a red square centred where the camera would see ``cube_xy``."""
    frame = np.full((84, 84, 3), 200, np.uint8)
    frame[:8] = (60, 60, 70)  # an "arm" at the top, which must stay as it is
    r, c = 42 + PX_PER_M * cube_xy[0], 42 + PX_PER_M * cube_xy[1]
    r0, c0 = int(round(r - size / 2)), int(round(c - size / 2))
    frame[r0 : r0 + size, c0 : c0 + size] = (180, 30, 40)
    return frame


def demos_at(cubes):
    paths, grippers = [], []
    for k, cube in enumerate(cubes):
        start = np.array([-0.1, 0.01 * k, 1.0])
        pos, grip = plan_lift(start, np.array([*cube, 0.82]), DemoStyle())
        paths.append(pos)
        grippers.append(grip)
    frames = np.stack([scene(c) for c in cubes])
    names = tuple(f"demo_{k}" for k in range(len(cubes)))
    return Demos("synthetic", names, frames, tuple(paths), tuple(grippers))


CUBES = [(0.02, 0.01), (-0.02, 0.015), (0.0, -0.015), (-0.025, -0.01), (0.01, 0.0)]


def test_the_pixel_map_finds_the_camera_and_centroids_follow_the_cube():
    demos = demos_at(CUBES)
    A = pixel_map(demos)  # [x, y, 1] -> (column, row)
    np.testing.assert_allclose(A[:2], [[0, PX_PER_M], [PX_PER_M, 0]], atol=0.1 * PX_PER_M)
    for frame, cube in zip(demos.first_frames, CUBES, strict=True):
        u, v = cube_centroid(frame)  # the square is drawn on whole pixels
        assert abs(v - (42 + PX_PER_M * cube[0])) <= 1 and abs(u - (42 + PX_PER_M * cube[1])) <= 1
    with pytest.raises(ValueError, match=">= 3 demos"):
        pixel_map(demos_at(CUBES[:2]))
    with pytest.raises(ValueError, match="no cube"):
        cube_centroid(np.full((84, 84, 3), 200, np.uint8))


def test_shifting_moves_the_cube_and_nothing_else():
    frame = scene((0.0, 0.0))
    moved = shift_cube(frame, (3.0, -5.0))
    np.testing.assert_allclose(cube_centroid(moved), cube_centroid(frame) + [3.0, -5.0], atol=0.05)
    assert cube_mask(moved).sum() == cube_mask(frame).sum()
    np.testing.assert_array_equal(moved[:8], frame[:8])  # the arm stays
    far = shift_cube(frame, (15.0, 0.0))  # where the cube was, the table shows again
    np.testing.assert_allclose(far[38:46, 38:46], 200, atol=2)
    half = shift_cube(frame, (0.5, 0.0))  # sub-pixel: the centroid moves half a pixel
    assert cube_centroid(half)[0] == pytest.approx(cube_centroid(frame)[0] + 0.5, abs=0.1)


def test_synthetic_demos_show_and_reach_their_cube():
    demos = demos_at(CUBES)
    out = augment_demos(demos, 30, RECT, seed=3)
    assert len(out) == 35 and out.names[:5] == demos.names and out.names[5].startswith("demo_")
    np.testing.assert_array_equal(out.first_frames[:5], demos.first_frames)
    A = pixel_map(demos)
    for k in range(5, 35):
        source = demos.names.index(out.names[k].split("+")[0])
        pos, src = out.eef_pos[k], demos.eef_pos[source]
        grip = out.gripper[k]
        np.testing.assert_array_equal(grip, demos.gripper[source])
        end = approach_end(grip, pos[:, 2])
        target = pos[end, :2]
        assert RECT["x_range"][0] <= target[0] <= RECT["x_range"][1]
        assert RECT["y_range"][0] <= target[1] <= RECT["y_range"][1]
        np.testing.assert_array_equal(pos[0], src[0])  # starts where the demo starts
        np.testing.assert_array_equal(pos[:, 2], src[:, 2])  # heights as they were
        shift = pos[end:, :2] - src[end:, :2]  # grasp and lift moved as one
        np.testing.assert_allclose(shift, np.broadcast_to(shift[0], shift.shape), atol=1e-12)
        # the frame shows the cube where the path grasps it
        np.testing.assert_allclose(
            cube_centroid(out.first_frames[k]), np.append(target, 1) @ A, atol=0.6
        )
    again = augment_demos(demos, 30, RECT, seed=3)
    np.testing.assert_array_equal(again.first_frames, out.first_frames)
    assert augment_demos(demos, 0, RECT) is demos
    with pytest.raises(ValueError, match=">= 0"):
        augment_demos(demos, -1, RECT)


def test_with_a_calibrated_camera_the_cube_moves_by_the_projection_of_the_path_shift():
    demos = demos_at(CUBES)
    true_map = np.array([[0.0, PX_PER_M], [PX_PER_M, 0.0]])  # (x, y) -> (column, row)

    def project(points):
        return 42 + np.asarray(points)[..., :2] @ true_map

    out = augment_demos(demos, 20, RECT, seed=5, project=project)
    for k in range(5, 25):
        source = demos.names.index(out.names[k].split("+")[0])
        end = approach_end(out.gripper[k], out.eef_pos[k][:, 2])
        shift = out.eef_pos[k][end, :2] - demos.eef_pos[source][end, :2]
        moved = cube_centroid(out.first_frames[k]) - cube_centroid(demos.first_frames[source])
        np.testing.assert_allclose(moved, shift @ true_map, atol=0.15)  # bilinear sub-pixel


def test_backprojection_inverts_a_perspective_camera_on_a_plane():
    def project(points):  # a pinhole 1.2 m away, looking down at 40 degrees
        p = np.asarray(points, dtype=np.float64)
        c, s = np.cos(0.7), np.sin(0.7)
        depth = 1.2 + c * (0.8 - p[..., 2]) + s * p[..., 0]
        row = 42 + 90 * (c * p[..., 0] - s * (0.8 - p[..., 2])) / depth
        return np.stack([42 + 90 * p[..., 1] / depth, row], axis=-1)

    for point in ([0.02, -0.01, 0.83], [-0.03, 0.02, 0.86], [0.0, 0.0, 0.8]):
        uv = project(np.array(point))
        np.testing.assert_allclose(backproject(project, uv, point[2]), point, atol=1e-8)
    with pytest.raises(ValueError, match="no point"):  # a camera that sees the plane edge-on
        backproject(lambda p: np.stack([p[..., 0], p[..., 0]], axis=-1), (1.0, 2.0), 0.8)


def test_with_a_shared_offset_one_cube_image_means_one_grasp_point():
    # Each demo grasps a few mm beside where its frame shows the cube, by a different offset.
    true_map = np.array([[0.0, PX_PER_M], [PX_PER_M, 0.0]])

    def project(points):
        return 42 + np.asarray(points)[..., :2] @ true_map

    demos = demos_at(CUBES)
    offsets = np.array(
        [[0.004, 0.0], [-0.003, 0.002], [0.0, -0.004], [0.002, 0.003], [-0.003, -0.001]]
    )
    frames = np.stack([scene(np.add(c, -o)) for c, o in zip(CUBES, offsets, strict=True)])
    demos = Demos(demos.path, demos.names, frames, demos.eef_pos, demos.gripper)
    grasp = np.array(
        [p[approach_end(g, p[:, 2]), :2] for p, g in zip(demos.eef_pos, demos.gripper, strict=True)]
    )
    seen = np.array([backproject(project, cube_centroid(f), 0.82)[:2] for f in frames])
    mean_offset = np.mean(grasp - seen, axis=0)

    def drawn_minus_grasp(out):
        """Per copy: where its frame shows the cube, minus where the camera sees its grasp."""
        rows = []
        for k in range(len(demos), len(out)):
            target = out.eef_pos[k][approach_end(out.gripper[k], out.eef_pos[k][:, 2]), :2]
            rows.append(cube_centroid(out.first_frames[k]) - project(target))
        return np.array(rows)

    shared = drawn_minus_grasp(augment_demos(demos, 30, RECT, 4, project, shared_offset=True))
    np.testing.assert_allclose(
        shared, np.broadcast_to(-mean_offset @ true_map, shared.shape), atol=0.2
    )
    own = drawn_minus_grasp(augment_demos(demos, 30, RECT, 4, project))
    assert np.ptp(own, axis=0).max() > 1.5  # each copy keeps its demo's offset: up to 2.4 px apart
    with pytest.raises(ValueError, match="calibrated camera"):
        augment_demos(demos, 3, RECT, shared_offset=True)


@pytest.mark.sim
def test_the_calibrated_camera_sees_the_cube_where_the_frames_show_it():
    from stablenode_policy.envs.lift import LiftConfig, LiftEnv, camera_projection

    config = LiftConfig()
    project = camera_projection(config)
    env = LiftEnv(config)
    try:
        seen = []
        for seed in range(4):
            obs, _ = env.reset(seed=seed)
            seen.append((obs["cube_pos"].copy(), cube_centroid(obs["agentview_image"])))
    finally:
        env.close()
    cubes = np.array([c for c, _ in seen])
    uv = np.array([u for _, u in seen])
    # Red-pixel centroids are not the projected centres (the camera sees the top face), but
    # they move as the projections do: differences agree to half a pixel (the cube yaws).
    moved, predicted = uv - uv[0], project(cubes) - project(cubes[:1])
    np.testing.assert_allclose(moved, predicted, atol=0.5)
    assert np.abs(moved).max() > 1.0  # the cubes did move across pixels
    np.testing.assert_allclose(uv, project(cubes), atol=4.0)
