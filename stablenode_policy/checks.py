"""Argument checks shared by the package: counts and sizes, real numbers, hidden widths.

The lowest layer: it imports only the standard library. Every check refuses ``bool`` (an int to
Python, but never a count, a size or a gain here), accepts NumPy's integers and floats (they are
``numbers.Integral`` and ``numbers.Real``) and raises ``ValueError("{name} must be {what}, got
{value!r}")``. ``what`` is worded from the bounds, or given by the caller; ``type_error=True``
makes a value of the wrong type a ``TypeError`` instead.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Sequence
from typing import NoReturn

__all__ = ["SetupError", "check_int", "check_number", "check_widths"]


class SetupError(RuntimeError):
    """What the installation cannot do (a simulator that does not build, a missing library):
    not the user's input, but reported as plainly (the command line prints the message)."""


def _is_int(value: object) -> bool:
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def _fail(name: str, value: object, what: str, exc: type[Exception] = ValueError) -> NoReturn:
    raise exc(f"{name} must be {what}, got {value!r}")


def _int_phrase(low: int | None, high: int | None) -> str:
    if low is not None and high is not None:
        return f"an int in [{low}, {high}]"
    if high is not None:
        return f"an int <= {high}"
    if low is None:
        return "an int"
    return "a positive int" if low == 1 else f"an int >= {low}"


def _number_phrase(low: float | None, high: float | None, strict: bool, finite: bool) -> str:
    noun = "finite number" if finite else "number"
    if low is not None and high is not None:
        return f"a {noun} in {'(' if strict else '['}{low}, {high}]"
    if high is not None:
        return f"a {noun} <= {high}"
    if low is None:
        return f"a {noun}"
    if low == 0 and strict:
        return f"a positive {noun}"
    return f"a {noun} {'>' if strict else '>='} {low}"


def check_int(
    name: str,
    value: object,
    low: int | None = None,
    high: int | None = None,
    *,
    what: str | None = None,
    type_error: bool = False,
) -> int:
    """``value`` as an ``int`` if it is an integer (never a bool or a float) in ``[low, high]``.

    ``what`` defaults to "a positive int" (``low=1``), "an int >= {low}", "an int <= {high}",
    "an int in [{low}, {high}]" or "an int".
    """
    what = what or _int_phrase(low, high)
    if not _is_int(value):
        _fail(name, value, what, TypeError if type_error else ValueError)
    if (low is not None and value < low) or (high is not None and value > high):
        _fail(name, value, what)
    return int(value)


def check_number(
    name: str,
    value: object,
    low: float | None = None,
    high: float | None = None,
    *,
    strict: bool = False,
    finite: bool = False,
    what: str | None = None,
    type_error: bool = False,
) -> float:
    """``value`` as a ``float`` if it is a real number (never a bool) within the bounds.

    The lower bound is open with ``strict=True``, closed otherwise; the upper one is closed. NaN
    fails every bound; ``finite=True`` refuses NaN and infinities even without one. ``what``
    defaults to "a positive number" (``low=0, strict=True``), "a number >= {low}", "a number in
    ({low}, {high}]" and so on, with "finite number" for ``finite=True``.
    """
    what = what or _number_phrase(low, high, strict, finite)
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        _fail(name, value, what, TypeError if type_error else ValueError)
    x = float(value)
    above = low is None or (x > low if strict else x >= low)
    below = high is None or x <= high
    if not (above and below) or (finite and not math.isfinite(x)):
        _fail(name, value, what)
    return x


def check_widths(
    name: str, widths: object, *, allow_empty: bool = False, high: int | None = None
) -> tuple[int, ...]:
    """``widths`` as a tuple if it is a sequence (not a string) of positive ints (at most
    ``high``), non-empty unless ``allow_empty``: the hidden layer widths of a network."""
    what = "a sequence of positive ints" if allow_empty else "a non-empty sequence of positive ints"
    if high is not None:
        what += f" <= {high}"
    if (
        not isinstance(widths, Sequence)
        or isinstance(widths, (str, bytes))
        or (not widths and not allow_empty)
        or not all(_is_int(w) and 1 <= w <= (high or w) for w in widths)
    ):
        _fail(name, widths, what)
    return tuple(int(w) for w in widths)
