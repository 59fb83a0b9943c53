"""Errors raised for bad user input.

`InputError` subclasses `ValueError`, so library users can catch either; the
``ipmc`` command line turns it into a one-line message and exit status 2.
"""

from __future__ import annotations


class InputError(ValueError):
    """A user-supplied value is invalid; the message says what to fix."""


def check_positive(name: str, value: float, unit: str = "") -> float:
    """Return ``float(value)`` or raise `InputError` unless it is finite and > 0."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{name} = {value!r} is not a number; it must be a positive value{_u(unit)}") from None
    if not 0.0 < v < float("inf"):
        raise InputError(f"{name} = {value!r} is out of range; it must be finite and > 0{_u(unit)}")
    return v


def check_range(name: str, value: float, low: float, high: float, *, high_open: bool = False, unit: str = "") -> float:
    """Return ``float(value)`` or raise `InputError` unless low <= value <= high (or < high)."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{name} = {value!r} is not a number") from None
    ok = (low <= v < high) if high_open else (low <= v <= high)
    if not ok:
        bracket = ")" if high_open else "]"
        raise InputError(f"{name} = {value!r} is out of range; allowed [{low:g}, {high:g}{bracket}{_u(unit)}")
    return v


def _u(unit: str) -> str:
    return f" {unit}" if unit else ""
