r"""Curve similarity metrics of the LASA benchmark: dynamic time warping and discrete Frechet.

Both compare curves :math:`a` with shape ``(N, d)`` and :math:`b` with shape ``(M, d)`` through
the Euclidean point distances :math:`c_{ij} = |a_i - b_j|` and a coupling: a monotone path of
index pairs from :math:`(0, 0)` to :math:`(N-1, M-1)` taking unit steps in :math:`i`, :math:`j`
or both. DTW sums :math:`c` along the cheapest path, Frechet takes the smallest possible maximum:

.. math::
    D_{ij} = c_{ij} + \min(D_{i-1,j}, D_{i,j-1}, D_{i-1,j-1}), \qquad
    F_{ij} = \max\big(c_{ij}, \min(F_{i-1,j}, F_{i,j-1}, F_{i-1,j-1})\big),

with :math:`D_{00} = F_{00} = c_{00}`; the distances are :math:`D_{N-1,M-1}` and
:math:`F_{N-1,M-1}`. Both dynamic programs are exact, :math:`O(NM)` time and memory. Cell
:math:`(i, j)` needs only the anti-diagonal :math:`i + j - 1` and :math:`i + j - 2`, so each
anti-diagonal is computed as one vectorized numpy step (:math:`N + M - 1` steps in all).

The DTW convention is the plain sum of point distances along the path (no normalization by path
length), as returned first by ``similaritymeasures.dtw``. Both are in the curves' own units:
evaluate LASA curves in millimetres, after
:meth:`stablenode_policy.datasets.lasa.Normalization.invert`.

References:
    Sakoe and Chiba. Dynamic programming algorithm optimization for spoken word recognition.
    IEEE Transactions on Acoustics, Speech, and Signal Processing, 1978.
    Eiter and Mannila. Computing discrete Frechet distance. Technical report CD-TR 94/64,
    TU Vienna, 1994.
"""

from __future__ import annotations

import numpy as np

__all__ = ["dtw_distance", "frechet_distance"]


def dtw_distance(a: np.ndarray, b: np.ndarray) -> float:
    r"""Dynamic time warping distance: the sum of Euclidean point distances along the optimal
    warping path (the recursion :math:`D` of the module docstring).

    Arguments:
        a: curve, shape ``(N, d)``, finite.
        b: curve, shape ``(M, d)``, finite, same ``d``.

    Returns:
        :math:`D_{N-1,M-1} \ge 0`, in the curves' units; 0 for identical curves, symmetric.
    """
    return _coupling_dp(*_check_pair(a, b), frechet=False)


def frechet_distance(a: np.ndarray, b: np.ndarray) -> float:
    r"""Discrete Frechet distance (Eiter and Mannila 1994): the smallest, over couplings, of the
    largest Euclidean point distance along the coupling (the recursion :math:`F`).

    Arguments:
        a: curve, shape ``(N, d)``, finite.
        b: curve, shape ``(M, d)``, finite, same ``d``.

    Returns:
        :math:`F_{N-1,M-1} \ge 0`, in the curves' units; never larger than
        :func:`dtw_distance` of the same pair.
    """
    return _coupling_dp(*_check_pair(a, b), frechet=True)


def _check_pair(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a = _check_curve(a, "a")
    b = _check_curve(b, "b")
    if a.shape[1] != b.shape[1]:
        raise ValueError(
            f"a and b must have the same point dimension d, got a {a.shape} and b {b.shape}"
        )
    return a, b


def _check_curve(x: np.ndarray, name: str) -> np.ndarray:
    try:
        arr = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name} must be a real array of shape (n_points, d), got {x!r}") from err
    if arr.ndim != 2:
        raise ValueError(f"{name} must be a 2-D array of shape (n_points, d), got {arr.shape}")
    if arr.shape[0] == 0 or arr.shape[1] == 0:
        raise ValueError(f"{name} must hold at least one point of dimension >= 1, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        bad = np.count_nonzero(~np.isfinite(arr))
        raise ValueError(f"{name} must be finite, got {bad} NaN/inf entries in shape {arr.shape}")
    return arr


def _coupling_dp(a: np.ndarray, b: np.ndarray, frechet: bool) -> float:
    N, M = a.shape[0], b.shape[0]
    W = M + 1
    # Both tables live in an (N + 1, M + 1) layout: row 0 and column 0 are padding, so cell
    # (i, j) sits at flat index (i + 1) * W + (j + 1). Along an anti-diagonal i + j = k that
    # index grows by W - 1 = M per step in i, so every diagonal (and its three predecessors, at
    # offsets -W, -1 and -W - 1) is a strided view: no fancy indexing in the loop.
    c = np.zeros((N + 1, W))
    sq = c[1:, 1:]
    for k in range(a.shape[1]):  # per coordinate: memory stays O(NM) whatever d is
        sq += np.square(a[:, k, None] - b[None, :, k])
    np.sqrt(sq, out=sq)
    table = np.full((N + 1, W), np.inf)
    # Padding: inf blocks paths that leave the table; the corner 0 makes D_00 = F_00 = c_00
    # (for Frechet, max(c_00, 0) = c_00 since distances are non-negative).
    table[0, 0] = 0.0
    cf = c.reshape(-1)
    tf = table.reshape(-1)
    for k in range(N + M - 1):
        i_lo, i_hi = max(0, k - M + 1), min(k, N - 1)
        start = (i_lo + 1) * W + (k - i_lo + 1)
        stop = (i_hi + 1) * W + (k - i_hi + 1) + 1
        best = np.minimum(tf[start - W : stop - W : M], tf[start - 1 : stop - 1 : M])
        np.minimum(best, tf[start - W - 1 : stop - W - 1 : M], out=best)
        if frechet:
            np.maximum(cf[start:stop:M], best, out=best)
        else:
            best += cf[start:stop:M]
        tf[start:stop:M] = best
    return float(table[N, M])
