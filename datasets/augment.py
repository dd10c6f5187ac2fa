r"""Synthetic demonstrations for few-shot training: the cube moved within the first frames.

From six frames a CNN does not learn where the cube is: on held-out frames its regression is
7-14 mm off, about the grasp's tolerance. Here each synthetic demo takes a real demo, moves the
cube's pixels in its first frame to where a cube at a new position would appear, and bends its
path to end there:

.. math:: p'(t) = p(t) + \min(1, t / t_g)\, [\Delta_x, \Delta_y, 0]

with :math:`t_g` the demo's grasp step (:func:`~stablenode_policy.lift.targets.approach_end`)
and :math:`\Delta` the new cube position minus the demo's grasp point, so the path starts where
the demo starts and reaches the grasp and then the lift shifted by :math:`\Delta`.

Where a cube appears: a least-squares affine map from the demos' grasp points (table plane) to
the centroids of their frames' cube pixels, the pixels whose redness
:math:`R - (G + B) / 2` exceeds :data:`REDNESS` (Lift's cube is red). Moving it: the cube's
pixels (its red faces and the dark, shaded ones beside them) are filled in from the table around
them (inpainting: the demos' cubes lie only a few pixels apart, so no demo shows the table
there), and the cube is drawn back shifted by the sub-pixel offset (bilinear). The arm in the
frame stays as it was, matching the path's start.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import replace

import numpy as np

from stablenode_policy.checks import check_int
from stablenode_policy.lift.targets import approach_end

from .robomimic import Demos

__all__ = [
    "DARKER",
    "REACH",
    "REDNESS",
    "augment_demos",
    "backproject",
    "cube_mask",
    "cube_centroid",
    "pixel_map",
    "shift_cube",
]

#: Redness R - (G + B) / 2 (0-255 scale) above which a pixel belongs to the cube.
REDNESS = 40.0
#: Pixels from the cube's centroid within which its dark faces are looked for.
REACH = 8
#: How much darker than the table around it (0-255 grey) a pixel of a shaded face is.
DARKER = 40.0


def _redness(frame: np.ndarray) -> np.ndarray:
    f = np.asarray(frame, dtype=np.float32)
    return f[..., 0] - 0.5 * (f[..., 1] + f[..., 2])


def cube_mask(frame: np.ndarray) -> np.ndarray:
    """The cube's pixels in an ``(H, W, 3)`` uint8 frame, bool ``(H, W)``."""
    return _redness(frame) > REDNESS


def cube_centroid(frame: np.ndarray) -> np.ndarray:
    """Redness-weighted centroid ``(u, v)`` (column, row) of the cube's pixels.

    Raises:
        ValueError: no pixel is red enough to be the cube.
    """
    r = _redness(frame)
    mask = r > REDNESS
    if not mask.any():
        raise ValueError(f"no cube in the frame: no pixel has redness above {REDNESS}")
    rows, cols = np.nonzero(mask)
    w = r[mask]
    return np.array([np.sum(cols * w), np.sum(rows * w)]) / w.sum()


def _grasp_steps(demos: Demos) -> list[int]:
    """Each demo's grasp step (:func:`~stablenode_policy.lift.targets.approach_end`)."""
    return [approach_end(g, p[:, 2]) for p, g in zip(demos.eef_pos, demos.gripper, strict=True)]


def _grasp_points(demos: Demos, steps: Sequence[int] | None = None) -> np.ndarray:
    """Each demo's grasp point (the hand at its grasp step), ``(N, 3)``."""
    steps = _grasp_steps(demos) if steps is None else steps
    return np.stack([p[k] for p, k in zip(demos.eef_pos, steps, strict=True)])


def pixel_map(demos: Demos) -> np.ndarray:
    """Least-squares affine map ``A`` ``(3, 2)`` with ``[x, y, 1] @ A = (u, v)`` from grasp
    points to cube centroids.

    Raises:
        ValueError: fewer than 3 demos, or their grasp points are collinear.
    """
    return _fit_pixel_map(_grasp_points(demos)[:, :2], _centroids(demos))


def _centroids(demos: Demos) -> np.ndarray:
    return np.stack([cube_centroid(f) for f in demos.first_frames])


def _fit_pixel_map(grasp: np.ndarray, uv: np.ndarray) -> np.ndarray:
    if len(grasp) < 3:
        raise ValueError(f"moving the cube needs >= 3 demos to place it, got {len(grasp)}")
    X = np.column_stack([grasp, np.ones(len(grasp))])
    if np.linalg.matrix_rank(X) < 3:
        raise ValueError("the demos' grasp points are collinear: cannot map them to pixels")
    return np.linalg.lstsq(X, uv, rcond=None)[0]


def _cube_region(frame: np.ndarray) -> np.ndarray:
    """The pixels to repaint when the cube leaves: its red faces, and the dark ones (shaded
    faces, edges) within :data:`REACH` pixels of its centroid, grown by one pixel."""
    import cv2

    u, v = cube_centroid(frame)
    gray = np.asarray(frame, dtype=np.float32).mean(-1)
    rows, cols = np.indices(gray.shape)
    near = (rows - v) ** 2 + (cols - u) ** 2 <= REACH**2
    ring = near & ((rows - v) ** 2 + (cols - u) ** 2 >= (REACH - 2) ** 2)
    dark = gray < np.median(gray[ring]) - DARKER
    region = cube_mask(frame) | (near & dark)
    return cv2.dilate(region.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0


def shift_cube(frame: np.ndarray, offset: Sequence[float]) -> np.ndarray:
    """``frame`` with its cube moved by ``offset`` = ``(du, dv)`` pixels (sub-pixel); where it
    was, the table is filled in from around it (``cv2.inpaint``).

    Args:
        frame: uint8 ``(H, W, 3)``.
        offset: Columns and rows to move the cube by.
    """
    import cv2

    frame = np.ascontiguousarray(frame, dtype=np.uint8)
    region = _cube_region(frame)
    empty = cv2.inpaint(frame, region.astype(np.uint8), 3, cv2.INPAINT_TELEA).astype(np.float32)
    h, w = region.shape
    move = np.float32([[1, 0, offset[0]], [0, 1, offset[1]]])
    moved = cv2.warpAffine(frame.astype(np.float32), move, (w, h), flags=cv2.INTER_LINEAR)
    alpha = cv2.warpAffine(region.astype(np.float32), move, (w, h), flags=cv2.INTER_LINEAR)
    out = empty * (1 - alpha[..., None]) + moved * alpha[..., None]
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def backproject(
    project: Callable[[np.ndarray], np.ndarray],
    uv: Sequence[float],
    z: float,
    start: Sequence[float] = (0.0, 0.0),
) -> np.ndarray:
    """The point ``(x, y, z)`` at height ``z`` that ``project`` sees at pixel ``uv``.

    On a plane a pinhole camera is a homography, smooth and one-to-one, so Newton's method
    from ``start`` (``x, y``, metres) with a central-difference Jacobian converges in a few
    steps.

    Raises:
        ValueError: it does not converge to within 1e-6 px (or the camera sees the plane
            edge-on).
    """
    p, uv, h = np.array([*start, z], dtype=np.float64), np.asarray(uv, dtype=np.float64), 1e-4
    for _ in range(20):
        r = project(p[None])[0] - uv
        if np.abs(r).max() < 1e-6:
            return p
        jac = np.column_stack(
            [
                (project((p + e)[None])[0] - project((p - e)[None])[0]) / (2 * h)
                for e in h * np.eye(3)[:2]
            ]
        )
        try:
            p[:2] -= np.linalg.solve(jac, r)
        except np.linalg.LinAlgError:
            break
    raise ValueError(f"no point at height {z} projects to pixel {tuple(uv)}")


def augment_demos(
    demos: Demos,
    n: int,
    rect: Mapping[str, Sequence[float]],
    seed: int = 0,
    project: Callable[[np.ndarray], np.ndarray] | None = None,
    shared_offset: bool = False,
) -> Demos:
    """``demos`` followed by ``n`` synthetic ones (module docstring), cubes uniform in ``rect``.

    Args:
        demos: Real demos (>= 3, their first frames showing the cube).
        n: Synthetic demos to add.
        rect: ``{"x_range": (lo, hi), "y_range": (lo, hi)}``, metres.
        seed: Seeds the choice of demos and cube positions.
        project: The calibrated camera, world points ``(..., 3)`` to ``(column, row)`` pixels
            (:func:`~stablenode_policy.envs.lift.camera_projection`); ``None`` fits the
            affine :func:`pixel_map` instead. With it, demo ``i``'s cube moves by
            ``project(p') - project(g_i)`` pixels, ``g_i`` its grasp point and ``p'`` the new
            one at the same height: no map is fitted, so the demos' grasp offsets (a few mm
            each) do not skew it. From six demos the fitted map drew a cube meant for
            x = +3 cm where one at +2.0 cm appears.
        shared_offset: With ``project``: each demo's grasp point lies a few mm from where
            the camera sees its cube (``o_i = g_i - q_i``, ``q_i`` the point at the grasp's
            height seen at the cube's centroid, :func:`backproject`), and the plain camera
            map keeps that demo's own ``o_i``, so one cube image means a different grasp
            point in each demo's copies. With ``shared_offset`` every copy uses the mean
            offset ``o``: the cube is drawn where the camera sees ``p' - o``, one image, one
            grasp point, the map's slope the camera's.

    Returns:
        A :class:`Demos` of ``len(demos) + n``; synthetic names are ``"{name}+{k}"``.
    """
    check_int("n", n, 0)
    if shared_offset and project is None:
        raise ValueError("shared_offset needs the calibrated camera (project)")
    if n == 0:
        return demos
    steps = _grasp_steps(demos)
    grasp, centroids = _grasp_points(demos, steps), _centroids(demos)
    if project is None:
        A = _fit_pixel_map(grasp[:, :2], centroids)
    elif shared_offset:
        seen = [backproject(project, c, g[2], g[:2]) for c, g in zip(centroids, grasp, strict=True)]
        offset_xy = np.mean(grasp[:, :2] - np.array(seen)[:, :2], axis=0)
    rng = np.random.default_rng(seed)
    (x0, x1), (y0, y1) = rect["x_range"], rect["y_range"]
    names, frames = list(demos.names), [demos.first_frames]
    eef_pos, gripper = list(demos.eef_pos), list(demos.gripper)
    for k in range(n):
        i = int(rng.integers(len(demos)))
        target = np.array([rng.uniform(x0, x1), rng.uniform(y0, y1)])
        if project is None:
            offset = np.append(target, 1.0) @ A - centroids[i]
        elif shared_offset:  # where the camera sees the cube of a grasp at target
            offset = project(np.array([[*(target - offset_xy), grasp[i, 2]]]))[0] - centroids[i]
        else:  # the grasp point moved in the table plane, at its own height
            uv = project(np.array([[*target, grasp[i, 2]], grasp[i]]))
            offset = uv[0] - uv[1]
        frames.append(shift_cube(demos.first_frames[i], offset)[None])
        pos, grip = demos.eef_pos[i], demos.gripper[i]
        end = max(steps[i], 1)
        w = np.minimum(1.0, np.arange(len(pos)) / end)
        eef_pos.append(pos + w[:, None] * np.append(target - grasp[i, :2], 0.0))
        gripper.append(grip)
        names.append(f"{demos.names[i]}+{k}")
    return replace(
        demos,
        names=tuple(names),
        first_frames=np.concatenate(frames),
        eef_pos=tuple(eef_pos),
        gripper=tuple(gripper),
    )
