"""Hand orientations as xyzw quaternions (robosuite's convention): products, the rotation
error the tracker steers by, and the heading about the world's vertical that the tasks'
demonstrators and models turn by."""

from __future__ import annotations

import math

import numpy as np

__all__ = ["levelled", "quat_multiply", "rotation_error", "wrap", "yaw_of", "yaw_quat"]


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of xyzw quaternions."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return np.array(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ]
    )


def yaw_of(quat: np.ndarray) -> float:
    """The heading (rotation about the world's vertical) of an xyzw quaternion, radians."""
    x, y, z, w = (float(v) for v in quat)
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def wrap(angle: float, period: float = 2 * math.pi) -> float:
    """``angle`` moved by whole periods into ``[-period/2, period/2)``."""
    return (angle + period / 2) % period - period / 2


def yaw_quat(yaw: float) -> np.ndarray:
    """The xyzw quaternion of a turn by ``yaw`` radians about the world's vertical."""
    return np.array([0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)])


#: The hand pointing straight down at heading 0 (half a turn about the world x axis), xyzw.
_DOWN = np.array([1.0, 0.0, 0.0, 0.0])


def levelled(quat: np.ndarray) -> np.ndarray:
    """The hand pointing straight down at ``quat``'s heading (xyzw): the Panda's reset pose
    is tilted by about 6 degrees, and the tasks' demonstrators level it first (a hand turned
    half a turn then meets an object as it did before).

    Example:
        >>> import numpy as np
        >>> q = levelled(np.array([0.99, 0.05, 0.1, 0.02]))
        >>> bool(np.allclose(q, levelled(q)))  # levelling a levelled hand changes nothing
        True
    """
    return quat_multiply(yaw_quat(yaw_of(quat)), _DOWN)


def rotation_error(target_quat: np.ndarray, quat: np.ndarray) -> np.ndarray:
    """Axis-angle vector ``r`` (world frame, radians) with ``R(r) R(quat) = R(target_quat)``.

    Args:
        target_quat: xyzw quaternion with shape ``(4,)``.
        quat: xyzw quaternion with shape ``(4,)``.

    Returns:
        Rotation vector with shape ``(3,)``, angle in ``[0, pi]``.
    """
    conj = np.array([-quat[0], -quat[1], -quat[2], quat[3]]) / np.dot(quat, quat)
    q = quat_multiply(np.asarray(target_quat, dtype=np.float64), conj)
    q /= np.linalg.norm(q)
    if q[3] < 0:  # q and -q are the same rotation; take the short way round
        q = -q
    s = np.linalg.norm(q[:3])
    if s < 1e-12:
        return np.zeros(3)
    return q[:3] * (2.0 * np.arctan2(s, q[3]) / s)
