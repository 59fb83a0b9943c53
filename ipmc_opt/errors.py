"""Errors raised for bad user input, and the checks every reader, constructor and CLI uses.

`InputError` subclasses `ValueError`, so library users can catch either; the
``ipmc`` command line turns it into a one-line message and exit status 2.
`NumericalError` marks a computation that produced a non-finite or otherwise
unusable result from acceptable input (exit status 1).

The physical ranges of the toolkit are stated once, here (`LIMITS` and the
``MAX_*`` constants), so that a file reader, a constructor and a command-line
option refuse the same values with the same message. Every message is one
line naming the value, where it came from (``where``: a file, line or option)
and, when it can be guessed, the likely cause ("looks like millimetres").
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Mapping
from typing import Any

import numpy as np

__all__ = [
    "InputError", "NumericalError", "LIMITS", "MAX_SAMPLES", "MAX_SEGMENTS", "MAX_SUBSTEPS", "MAX_DRIVE_VOLTAGE",
    "as_real_array", "check_real", "check_positive", "check_range", "check_integer", "check_length", "check_sampling",
    "check_finite_result", "parse_number", "one_line",
]


class InputError(ValueError):
    """A user-supplied value is invalid; the message says what to fix."""


class NumericalError(RuntimeError):
    """A computation produced a non-finite or unusable result; the message names the quantity."""


#: Physical range of each checked quantity: name -> (low, high, unit). Lengths in metres.
#: A strip is 1 um to 1 m long, 1 um to 10 mm thick and 1 um to 0.1 m wide; records are
#: sampled between 1 Hz and 1 MHz.
LIMITS: dict[str, tuple[float, float, str]] = {
    "length": (1e-6, 1.0, "m"),
    "width": (1e-6, 0.1, "m"),
    "thickness": (1e-6, 1e-2, "m"),
    "sampling_rate": (1.0, 1e6, "Hz"),
}
#: Samples per record (10 M: 10 s at 1 MHz, 80 MB per channel).
MAX_SAMPLES = 10_000_000
#: Beam segments of one strip model (the CasADi graph grows linearly with it).
MAX_SEGMENTS = 500
#: Integration sub-steps per sampling interval.
MAX_SUBSTEPS = 1000
#: Largest drive the model accepts even with --allow-high-voltage [V]: far beyond the
#: ~3 V where a real strip electrolyses, and before sinh(V/V_0) leaves floating point.
MAX_DRIVE_VOLTAGE = 20.0


def _at(where: str) -> str:
    return f"{where}: " if where else ""


def _show(value: Any) -> str:
    """A value as the message shows it: short, and exact for ordinary numbers (30, 0.0002, nan)."""
    if isinstance(value, (float, np.floating)) and math.isfinite(value) and value != 0 and not 1e-4 <= abs(value) < 1e6:
        return f"{float(value):.6g}"
    if isinstance(value, np.generic):
        value = value.item()
    text = repr(value)
    return text if len(text) <= 60 else text[:40] + "..." + text[-10:]


def _in(unit: str) -> str:
    return f" in {unit}" if unit and unit != "1" else ""


def _u(unit: str) -> str:
    return f" {unit}" if unit else ""


def parse_number(text: str, name: str = "value", where: str = "") -> float:
    """Parse a number written as text, refusing what Python's ``float`` accepts by accident.

    ``float("1_0")`` is 10.0 and ``float(" nan ")`` is NaN; a data cell or an
    option must be a plain finite decimal number.

    Parameters
    ----------
    text : str
        The text, e.g. a CSV cell.
    name : str
        What the value is (for the message), e.g. a column name.
    where : str
        Where it came from, e.g. ``"data.csv, line 12"``.

    Returns
    -------
    float
        The value.

    Raises
    ------
    InputError
        Not a number, an underscore digit separator, or not finite.
    """
    s = str(text).strip()
    if "_" in s:
        raise InputError(f"{_at(where)}{name} = {s!r} has an underscore; write plain numbers such as 10 or 1.5e-3")
    try:
        v = float(s)
    except ValueError:
        raise InputError(f"{_at(where)}{name} = {s!r} is not a number") from None
    if not math.isfinite(v):
        raise InputError(f"{_at(where)}{name} = {s!r} is not finite; give a finite number")
    return v


def check_real(name: str, value: Any, unit: str = "", *, where: str = "") -> float:
    """Return ``value`` as a finite float, refusing bools, text, None and complex numbers.

    Parameters
    ----------
    name : str
        Name of the quantity (for the message).
    value : object
        The value; an int, float or NumPy real scalar (a 0-d array too).
    unit : str
        Unit for the message.
    where : str
        Where the value came from (a file, an option).

    Returns
    -------
    float

    Raises
    ------
    InputError
        The value is not a finite real number.
    """
    if isinstance(value, np.ndarray) and value.ndim == 0:
        value = value[()]
    if isinstance(value, (bool, np.bool_)):
        raise InputError(f"{_at(where)}{name} = {_show(value)} is a boolean; give a number{_in(unit)}")
    if isinstance(value, numbers.Complex) and not isinstance(value, numbers.Real):
        raise InputError(f"{_at(where)}{name} = {_show(value)} is complex; give a real number{_in(unit)}")
    if not isinstance(value, numbers.Real):
        kind = "text" if isinstance(value, str) else type(value).__name__
        raise InputError(f"{_at(where)}{name} = {_show(value)} is {kind}, not a number; give a real number{_in(unit)}")
    try:
        v = float(value)
    except OverflowError:
        raise InputError(f"{_at(where)}{name} = {_show(value)} is too large for a floating-point number") from None
    if not math.isfinite(v):
        raise InputError(f"{_at(where)}{name} = {_show(value)} is not finite; give a finite number{_in(unit)}")
    return v


def as_real_array(name: str, values: Any, *, where: str = "") -> np.ndarray:
    """``values`` as a float array, refusing complex, boolean and text data (NumPy would drop or coerce them).

    ``np.asarray(z, dtype=float)`` silently discards the imaginary part of a
    complex array and turns True into 1.0; a measured or simulated record
    must be real numbers.

    Parameters
    ----------
    name : str
        Name of the data (for the message).
    values : array_like
        The data.
    where : str
        Where it came from.

    Returns
    -------
    ndarray
        Float array (finite values are not enforced here).
    """
    arr = np.asarray(values)
    if arr.dtype.kind == "c":
        raise InputError(f"{_at(where)}{name} is complex ({arr.dtype}); give real numbers")
    if arr.dtype.kind == "b":
        raise InputError(f"{_at(where)}{name} holds booleans; give real numbers")
    if arr.dtype.kind in "OUS":
        flat = arr.ravel()
        for k, v in enumerate(flat):
            if isinstance(v, (bool, np.bool_, str, bytes)) or (isinstance(v, numbers.Complex) and not isinstance(v, numbers.Real)) \
                    or not isinstance(v, numbers.Number):
                raise InputError(f"{_at(where)}{name}[{k}] = {_show(v)} is not a real number")
    try:
        return np.asarray(arr, dtype=float)
    except (TypeError, ValueError, OverflowError) as exc:
        raise InputError(f"{_at(where)}{name} is not an array of real numbers ({exc})") from None


def check_positive(name: str, value: Any, unit: str = "", *, where: str = "") -> float:
    """Return ``value`` as a float or raise `InputError` unless it is a finite real > 0.

    Parameters
    ----------
    name, value, unit, where
        As for `check_real`.

    Returns
    -------
    float
    """
    v = check_real(name, value, unit, where=where)
    if not v > 0.0:
        raise InputError(f"{_at(where)}{name} = {_show(value)} is out of range; it must be finite and > 0{_u(unit)}")
    return v


def check_range(name: str, value: Any, low: float, high: float, *, low_open: bool = False, high_open: bool = False,
                unit: str = "", where: str = "", hint: str = "") -> float:
    """Return ``value`` as a float or raise `InputError` unless it is real and in the range.

    Parameters
    ----------
    name, value, unit, where
        As for `check_real`.
    low, high : float
        The range; closed unless ``low_open`` / ``high_open``.
    low_open, high_open : bool
        Exclude the end point itself.
    hint : str
        Likely cause appended to the message when the value is out of range.

    Returns
    -------
    float
    """
    v = check_real(name, value, unit, where=where)
    ok_low = v > low if low_open else v >= low
    ok_high = v < high if high_open else v <= high
    if not (ok_low and ok_high):
        lb = "(" if low_open else "["
        rb = ")" if high_open else "]"
        tail = f" - {hint}" if hint else ""
        raise InputError(f"{_at(where)}{name} = {_show(value)} is out of range; allowed {lb}{low:g}, {high:g}{rb}{_u(unit)}{tail}")
    return v


def check_integer(name: str, value: Any, low: int = 0, high: int | None = None, *, where: str = "") -> int:
    """Return ``value`` as an int or raise `InputError` unless it is a whole number in [low, high].

    Integral floats (``3.0``, as some writers produce) are accepted; ``2.5``,
    bools and text are not.

    Parameters
    ----------
    name, value, where
        As for `check_real`.
    low, high : int
        Inclusive range; ``high`` None for no upper limit.

    Returns
    -------
    int
    """
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
        raise InputError(f"{_at(where)}{name} = {_show(value)} is not an integer; give a whole number")
    if isinstance(value, numbers.Integral):
        n = int(value)
    else:
        v = float(value)
        if not (math.isfinite(v) and v == math.floor(v)):
            raise InputError(f"{_at(where)}{name} = {_show(value)} is not an integer; give a whole number")
        n = int(v)
    if n < low or (high is not None and n > high):
        allowed = f"[{low}, {high}]" if high is not None else f">= {low}"
        raise InputError(f"{_at(where)}{name} = {_show(value)} is out of range; allowed {allowed}")
    return n


def check_length(name: str, value: Any, kind: str = "length", *, where: str = "") -> float:
    """Check a strip dimension [m] against `LIMITS` (``kind``: length, width or thickness).

    A value that would be in range in millimetres or micrometres is reported
    as such: ``length_m = 30 is out of range ... - looks like millimetres (30 mm = 0.03 m)``.

    Parameters
    ----------
    name : str
        Name shown in the message (e.g. ``length_m``).
    value : object
        The value [m].
    kind : str
        Key of `LIMITS`.
    where : str
        Where the value came from.

    Returns
    -------
    float
    """
    low, high, unit = LIMITS[kind]
    v = check_real(name, value, unit, where=where)
    if low <= v <= high:
        return v
    hint = ""
    for factor, unit_name in ((1e-3, "millimetres"), (1e-6, "micrometres")):
        if v > high and low <= v * factor <= high:
            hint = f"looks like {unit_name} ({v:g} {'mm' if factor == 1e-3 else 'um'} = {v * factor:g} m)"
            break
    if not hint and 0 < v < low:
        hint = f"smaller than {low:g} m; give the value in metres"
    return check_range(name, value, low, high, unit=unit, where=where, hint=hint)


def check_sampling(dt: float, n_samples: int, *, where: str = "") -> None:
    """Check a sampling interval [s] (rate in `LIMITS`) and a record length (at most `MAX_SAMPLES`).

    Parameters
    ----------
    dt : float
        Sampling interval [s].
    n_samples : int
        Samples in the record.
    where : str
        Where the record came from.
    """
    low, high, unit = LIMITS["sampling_rate"]
    rate = 1.0 / dt if dt > 0 else math.inf
    if not low * (1 - 1e-9) <= rate <= high * (1 + 1e-9):  # slack: dt is a mean of rounded times
        hint = ""
        if rate < low and low <= 1e3 * rate <= high:
            hint = " - the times look like milliseconds; name the column time_ms"
        raise InputError(f"{_at(where)}sampling interval {dt:g} s (rate {rate:g} Hz) is out of range; allowed rates "
                         f"[{low:g}, {high:g}] {unit}{hint}")
    if n_samples > MAX_SAMPLES:
        raise InputError(f"{_at(where)}{n_samples} samples in one record; at most {MAX_SAMPLES} are supported "
                         "(split the record or decimate it)")


def check_finite_result(label: str, value: Any, *, cause: str = "") -> None:
    """Raise `NumericalError` if ``value`` (a number, array or nested mapping/list) holds NaN or Inf.

    Parameters
    ----------
    label : str
        What the value is, e.g. ``"simulated current"``.
    value : object
        Number, array, or a nested dict/list of them; other leaves are ignored.
    cause : str
        Likely cause appended to the message.

    Raises
    ------
    NumericalError
        Naming the first non-finite entry (its key path and index).
    """
    bad = _first_non_finite(value, label)
    if bad is not None:
        raise NumericalError(f"{bad} is not finite" + (f" - {cause}" if cause else ""))


def _first_non_finite(value: Any, path: str) -> str | None:
    if isinstance(value, Mapping):
        for k, v in value.items():
            hit = _first_non_finite(v, f"{path}.{k}")
            if hit is not None:
                return hit
        return None
    if isinstance(value, (list, tuple)):
        for k, v in enumerate(value):
            hit = _first_non_finite(v, f"{path}[{k}]")
            if hit is not None:
                return hit
        return None
    if isinstance(value, (bool, np.bool_)):
        return None
    if isinstance(value, (numbers.Number, np.ndarray, np.generic)):
        arr = np.asarray(value)
        if arr.dtype.kind not in "fc":
            return None
        finite = np.isfinite(arr)
        if np.all(finite):
            return None
        if arr.ndim == 0:
            return f"{path} = {arr.item()!r}"
        k = np.unravel_index(int(np.flatnonzero(~finite.ravel())[0]), arr.shape)
        idx = ", ".join(map(str, k))
        return f"{path}[{idx}] = {arr[k].item()!r}"
    return None


def one_line(exc: BaseException) -> str:
    """The message of ``exc`` on one line (white space folded), or its type name when it has none.

    Parameters
    ----------
    exc : BaseException
        The exception to report.

    Returns
    -------
    str
    """
    return " ".join(str(exc).split()) or type(exc).__name__
