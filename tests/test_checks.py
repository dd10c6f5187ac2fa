"""The shared argument checks: what each accepts and returns, and the message of what it refuses."""

import math
import re
from fractions import Fraction

import numpy as np
import pytest

from stablenode_policy.checks import check_int, check_number, check_widths


@pytest.mark.parametrize(
    "value, low, high",
    [
        (0, None, None),
        (-7, None, None),
        (1, 1, None),
        (0, 0, None),
        (5, 0, 5),
        (2, 2, 10),
        (10, 2, 10),
        (np.int64(3), 1, None),
        (np.int32(0), 0, None),
        (np.uint8(8), 8, 1024),
        (10**30, 1, None),
    ],
)
def test_check_int_accepts_integers_within_closed_bounds(value, low, high):
    out = check_int("n", value, low, high)
    assert out == value and type(out) is int


@pytest.mark.parametrize(
    "value, low, high, message",
    [
        (True, None, None, "n must be an int, got True"),
        (False, 0, None, "n must be an int >= 0, got False"),
        (np.bool_(True), 1, None, "n must be a positive int, got True"),
        (2.0, 1, None, "n must be a positive int, got 2.0"),
        (np.float64(2.0), 1, None, "n must be a positive int, got 2.0"),
        (float("nan"), 0, None, "n must be an int >= 0, got nan"),
        ("3", 1, None, "n must be a positive int, got '3'"),
        (None, 1, None, "n must be a positive int, got None"),
        (0, 1, None, "n must be a positive int, got 0"),
        (-1, 0, None, "n must be an int >= 0, got -1"),
        (2, 3, None, "n must be an int >= 3, got 2"),
        (7, 8, 1024, "n must be an int in [8, 1024], got 7"),
        (1025, 8, 1024, "n must be an int in [8, 1024], got 1025"),
        (6, None, 5, "n must be an int <= 5, got 6"),
        (np.int64(-2), 0, None, "n must be an int >= 0, got -2"),
    ],
)
def test_check_int_refuses_bools_floats_and_out_of_range_values(value, low, high, message):
    with pytest.raises(ValueError, match=f"^{re.escape(message)}$"):
        check_int("n", value, low, high)


def test_check_int_what_and_type_error():
    with pytest.raises(ValueError, match=r"^--trials must be an int >= 1, got 0$"):
        check_int("--trials", 0, 1, what="an int >= 1")
    with pytest.raises(TypeError, match=r"^dim must be a positive int, got 2\.0$"):
        check_int("dim", 2.0, 1, type_error=True)
    with pytest.raises(TypeError, match="dim"):
        check_int("dim", True, 1, type_error=True)
    with pytest.raises(ValueError, match=r"^dim must be a positive int, got 0$"):
        check_int("dim", 0, 1, type_error=True)  # the right type out of range: still ValueError


@pytest.mark.parametrize(
    "value, kwargs",
    [
        (0.5, dict(low=0, strict=True)),
        (1, dict(low=0, strict=True)),
        (0, dict(low=0)),
        (0.0, dict(low=0, finite=True)),
        (1.0, dict(low=0, high=1, strict=True)),
        (0.0, dict(low=0, high=1)),
        (-3.5, dict()),
        (math.inf, dict(low=0, strict=True)),
        (-math.inf, dict(high=0)),
        (np.float32(0.25), dict(low=0, strict=True)),
        (np.int64(4), dict(low=0, strict=True, finite=True)),
        (Fraction(1, 4), dict(low=0, strict=True)),
    ],
)
def test_check_number_accepts_reals_within_the_bounds(value, kwargs):
    out = check_number("x", value, **kwargs)
    assert out == float(value) and type(out) is float


@pytest.mark.parametrize(
    "value, kwargs, message",
    [
        (True, dict(), "x must be a number, got True"),
        (False, dict(low=0), "x must be a number >= 0, got False"),
        (np.bool_(True), dict(low=0, strict=True), "x must be a positive number, got True"),
        ("1", dict(low=0, strict=True), "x must be a positive number, got '1'"),
        (None, dict(low=0), "x must be a number >= 0, got None"),
        (np.array([1.0]), dict(), "x must be a number, got array([1.])"),
        (1 + 0j, dict(), "x must be a number, got (1+0j)"),
        (0.0, dict(low=0, strict=True), "x must be a positive number, got 0.0"),
        (0, dict(low=0, strict=True), "x must be a positive number, got 0"),
        (-1e-3, dict(low=0), "x must be a number >= 0, got -0.001"),
        (0.5, dict(low=1), "x must be a number >= 1, got 0.5"),
        (1.0, dict(low=1, strict=True), "x must be a number > 1, got 1.0"),
        (0.0, dict(low=0, high=1, strict=True), "x must be a number in (0, 1], got 0.0"),
        (1.5, dict(low=0, high=1, strict=True), "x must be a number in (0, 1], got 1.5"),
        (-0.1, dict(low=0, high=1), "x must be a number in [0, 1], got -0.1"),
        (2.0, dict(high=1), "x must be a number <= 1, got 2.0"),
        (math.nan, dict(low=0, strict=True), "x must be a positive number, got nan"),
        (math.nan, dict(low=0), "x must be a number >= 0, got nan"),
        (math.nan, dict(high=1), "x must be a number <= 1, got nan"),
        (math.nan, dict(finite=True), "x must be a finite number, got nan"),
        (
            math.inf,
            dict(low=0, strict=True, finite=True),
            "x must be a positive finite number, got inf",
        ),
        (-math.inf, dict(finite=True), "x must be a finite number, got -inf"),
        (math.inf, dict(low=0, finite=True), "x must be a finite number >= 0, got inf"),
    ],
)
def test_check_number_refuses_bools_non_numbers_nan_and_out_of_range(value, kwargs, message):
    with pytest.raises(ValueError, match=f"^{re.escape(message)}$"):
        check_number("x", value, **kwargs)


def test_check_number_without_bounds_lets_nan_and_inf_through_unless_finite():
    assert math.isnan(check_number("x", math.nan))
    assert check_number("x", -math.inf) == -math.inf


def test_check_number_what_and_type_error():
    message = "scale must be a positive finite float, got 0.0"
    with pytest.raises(ValueError, match=f"^{re.escape(message)}$"):
        check_number("scale", 0.0, 0, strict=True, finite=True, what="a positive finite float")
    with pytest.raises(TypeError, match=r"^alpha must be a positive finite number, got '1'$"):
        check_number("alpha", "1", 0, strict=True, finite=True, type_error=True)
    with pytest.raises(TypeError, match="eps"):
        check_number("eps", None, 0, finite=True, type_error=True)
    with pytest.raises(ValueError, match=r"^eps must be a finite number >= 0, got nan$"):
        check_number("eps", math.nan, 0, finite=True, type_error=True)


@pytest.mark.parametrize(
    "widths",
    [(64, 64), [1], (np.int64(8), 3), range(1, 4)],
)
def test_check_widths_accepts_sequences_of_positive_ints(widths):
    out = check_widths("hidden", widths)
    assert out == tuple(int(w) for w in widths) and all(type(w) is int for w in out)


@pytest.mark.parametrize(
    "widths",
    [(), [], (4, 0), (4, -1), (True, 4), (4, 2.0), "64", b"\x40", 64, None, {64}, np.array([8])],
)
def test_check_widths_refuses_empty_sequences_and_bad_widths(widths):
    message = f"hidden must be a non-empty sequence of positive ints, got {widths!r}"
    with pytest.raises(ValueError, match=f"^{re.escape(message)}$"):
        check_widths("hidden", widths)


def test_check_widths_allow_empty():
    assert check_widths("hidden", (), allow_empty=True) == ()
    assert check_widths("hidden", [3], allow_empty=True) == (3,)
    with pytest.raises(ValueError, match=r"^hidden must be a sequence of positive ints, got ''$"):
        check_widths("hidden", "", allow_empty=True)
    with pytest.raises(ValueError, match=r"^hidden must be a sequence of positive ints"):
        check_widths("hidden", (0,), allow_empty=True)
