"""DTW and discrete Frechet distances against similaritymeasures, hand-computed values and
closed forms."""

from __future__ import annotations

import numpy as np
import pytest
import similaritymeasures

from stablenode_policy.eval.lasa.metrics import dtw_distance, frechet_distance

SIZES = [(1, 1, 2), (1, 6, 2), (6, 1, 3), (3, 3, 1), (7, 13, 2), (13, 7, 3), (40, 25, 3)]
SIZES += [(64, 64, 2), (120, 90, 2)]


def _curves(N: int, M: int, d: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    # random walks: curve-like and with many near-ties in the DP
    return np.cumsum(rng.normal(size=(N, d)), axis=0), np.cumsum(rng.normal(size=(M, d)), axis=0)


@pytest.mark.parametrize(("N", "M", "d"), SIZES)
def test_dtw_matches_similaritymeasures(N: int, M: int, d: int) -> None:
    a, b = _curves(N, M, d, seed=N * 1000 + M * 10 + d)
    expected, _ = similaritymeasures.dtw(a, b)
    assert dtw_distance(a, b) == pytest.approx(expected, rel=1e-9, abs=0)


@pytest.mark.parametrize(("N", "M", "d"), SIZES)
def test_frechet_matches_similaritymeasures(N: int, M: int, d: int) -> None:
    a, b = _curves(N, M, d, seed=N * 1000 + M * 10 + d + 1)
    expected = similaritymeasures.frechet_dist(a, b)
    assert frechet_distance(a, b) == pytest.approx(expected, rel=1e-9, abs=0)


def test_hand_computed_1d() -> None:
    # c = [[0, 2], [1, 1], [2, 0]]; D = [[0, 2], [1, 1], [3, 1]]; F = [[0, 2], [1, 1], [2, 1]]
    a = np.array([[0.0], [1.0], [2.0]])
    b = np.array([[0.0], [2.0]])
    assert dtw_distance(a, b) == 1.0
    assert frechet_distance(a, b) == 1.0
    # single points: both reduce to the one distance |(0,0) - (3,4)| = 5
    assert dtw_distance([[0.0, 0.0]], [[3.0, 4.0]]) == 5.0
    assert frechet_distance([[0.0, 0.0]], [[3.0, 4.0]]) == 5.0
    # one point against a curve: DTW sums all distances, Frechet takes the largest
    p = np.zeros((1, 2))
    q = np.array([[3.0, 4.0], [0.0, 1.0], [6.0, 8.0]])
    assert dtw_distance(p, q) == 5.0 + 1.0 + 10.0
    assert frechet_distance(p, q) == 10.0


@pytest.mark.parametrize("d", [1, 2, 3])
def test_identity_is_zero(d: int) -> None:
    a, _ = _curves(50, 1, d, seed=d)
    assert dtw_distance(a, a) == 0.0
    assert frechet_distance(a, a.copy()) == 0.0


@pytest.mark.parametrize(("N", "M", "d"), [(30, 45, 2), (17, 5, 3)])
def test_symmetry_and_order(N: int, M: int, d: int) -> None:
    a, b = _curves(N, M, d, seed=7)
    assert dtw_distance(a, b) == pytest.approx(dtw_distance(b, a), rel=1e-12)
    assert frechet_distance(a, b) == pytest.approx(frechet_distance(b, a), rel=1e-12)
    # DTW sums along its path what Frechet maximizes, so it can only be larger
    assert dtw_distance(a, b) >= frechet_distance(a, b) > 0.0


def test_parallel_lines_1000x1000() -> None:
    # Lines y = 0 and y = h sampled at the same x: every c_ij >= h, every path has >= 1000
    # cells and the diagonal attains h at each, so DTW = 1000 h and Frechet = h exactly.
    x = np.linspace(0.0, 1.0, 1000)
    h = 0.5
    a = np.stack([x, np.zeros_like(x)], axis=1)
    b = np.stack([x, np.full_like(x, h)], axis=1)
    assert dtw_distance(a, b) == pytest.approx(1000 * h, rel=1e-12)
    assert frechet_distance(a, b) == pytest.approx(h, rel=1e-12)


def test_shifted_curve_frechet_is_shift() -> None:
    a, _ = _curves(200, 1, 2, seed=3)
    shift = np.array([0.3, -0.4])  # |shift| = 0.5
    # Frechet <= 0.5 via the diagonal coupling, >= 0.5 from the two end-point pairs
    assert frechet_distance(a, a + shift) == pytest.approx(0.5, rel=1e-12)


@pytest.mark.slow
def test_1000x1000_matches_similaritymeasures() -> None:
    a, b = _curves(1000, 1000, 2, seed=11)
    assert dtw_distance(a, b) == pytest.approx(similaritymeasures.dtw(a, b)[0], rel=1e-9)
    assert frechet_distance(a, b) == pytest.approx(similaritymeasures.frechet_dist(a, b), rel=1e-9)


@pytest.mark.parametrize("metric", [dtw_distance, frechet_distance])
def test_bad_inputs_name_the_argument(metric) -> None:
    good = np.zeros((4, 2))
    with pytest.raises(ValueError, match=r"^a must be a 2-D array.*\(4,\)"):
        metric(np.zeros(4), good)
    with pytest.raises(ValueError, match=r"^b must be a 2-D array.*\(2, 4, 2\)"):
        metric(good, np.zeros((2, 4, 2)))
    with pytest.raises(ValueError, match=r"^a must hold at least one point.*\(0, 2\)"):
        metric(np.zeros((0, 2)), good)
    with pytest.raises(ValueError, match=r"^b must hold at least one point.*\(3, 0\)"):
        metric(good, np.zeros((3, 0)))
    with pytest.raises(ValueError, match=r"^b must be finite, got 1 NaN/inf"):
        metric(good, np.array([[0.0, 0.0], [np.nan, 1.0]]))
    with pytest.raises(ValueError, match=r"^a must be finite, got 2 NaN/inf"):
        metric(np.array([[np.inf, -np.inf]]), good)
    with pytest.raises(ValueError, match=r"same point dimension d.*\(4, 2\).*\(5, 3\)"):
        metric(good, np.zeros((5, 3)))
    with pytest.raises(ValueError, match=r"^a must be a real array"):
        metric([["x", "y"]], good)
