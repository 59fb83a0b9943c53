"""Human units for printed output; files keep SI.

`human` turns an SI value into the unit a user of the devices reads
(uL/min for flow, mm or um for lengths, mN or uN for forces, deg for angles,
mA for currents). Only what is printed changes: result files stay in SI.
"""

from __future__ import annotations

import math

__all__ = ["DISPLAY_UNITS", "SUFFIX_UNITS", "display_factor", "to_display", "human", "split_unit_suffix"]

#: SI unit -> display units (name, factor SI -> display), largest first: a value
#: is shown in the first unit where it reads >= 1 (163 um, not 0.163 mm).
DISPLAY_UNITS: dict[str, tuple[tuple[str, float], ...]] = {
    "m^3/s": (("uL/min", 6e10),),
    "m3/s": (("uL/min", 6e10),),
    "m": (("mm", 1e3), ("um", 1e6)),
    "m^2": (("mm^2", 1e6), ("um^2", 1e12)),
    "rad^2": (("deg^2", (180.0 / math.pi) ** 2),),
    "N^2": (("mN^2", 1e6), ("uN^2", 1e12)),
    "m^3": (("uL", 1e9),),
    "N": (("mN", 1e3), ("uN", 1e6)),
    "N*m": (("mN*m", 1e3), ("uN*m", 1e6)),
    "rad": (("deg", 180.0 / math.pi),),
    "rad/s": (("deg/s", 180.0 / math.pi),),
    "A": (("mA", 1e3), ("uA", 1e6)),
    "W": (("mW", 1e3), ("uW", 1e6)),
    "J": (("mJ", 1e3), ("uJ", 1e6)),
    "kg": (("g", 1e3), ("mg", 1e6)),
    "m/s": (("mm/s", 1e3),),
    "1": (("", 1.0),),
}


def display_factor(value: float, unit: str) -> tuple[float, str]:
    """Factor SI -> display and display unit chosen for ``value`` [``unit``] (1 and ``unit`` when none).

    Parameters
    ----------
    value : float
        A typical SI value (picks mm or um, mN or uN).
    unit : str
        Its SI unit.

    Returns
    -------
    (float, str)
    """
    choices = DISPLAY_UNITS.get(unit.strip())
    if choices is None:
        return 1.0, unit
    for name, factor in choices:
        if not math.isfinite(value) or value == 0 or abs(value * factor) >= 1.0:
            return factor, name
    return choices[-1][1], choices[-1][0]


def to_display(value: float, unit: str) -> tuple[float, str]:
    """``value`` [``unit``, SI] in its display unit: ``(number, display unit)``.

    Units not in `DISPLAY_UNITS` (V, Hz, s, Pa, N/m, ...) are returned unchanged.

    Parameters
    ----------
    value : float
        The SI value.
    unit : str
        Its SI unit, as written in the result files (``"m^3/s"``, ``"m"``).

    Returns
    -------
    (float, str)
    """
    factor, name = display_factor(value, unit)
    return value * factor, name


def human(value: float | None, unit: str, digits: int = 4) -> str:
    """``value`` [SI ``unit``] as text in its display unit: ``human(6.16e-10, "m^3/s") == "36.98 uL/min"``.

    Parameters
    ----------
    value : float or None
        The SI value (None prints as ``-``, NaN as ``nan``).
    unit : str
        Its SI unit.
    digits : int
        Significant digits.

    Returns
    -------
    str
    """
    if value is None:
        return "-"
    v, u = to_display(float(value), unit)
    return f"{v:.{digits}g} {u}".rstrip()


#: Key suffixes of result figures named with their SI unit (``rms_error_m``).
SUFFIX_UNITS = {"_m": "m", "_rad": "rad", "_N": "N", "_A": "A", "_m3s": "m^3/s", "_m2": "m^2", "_rad2": "rad^2"}


def split_unit_suffix(key: str) -> tuple[str, str | None]:
    """``("rms_error", "m")`` for ``"rms_error_m"``; ``(key, None)`` without a unit suffix.

    Parameters
    ----------
    key : str
        A result key.

    Returns
    -------
    (str, str or None)
    """
    for suffix, unit in SUFFIX_UNITS.items():
        if key.endswith(suffix) and len(key) > len(suffix):
            return key[: -len(suffix)], unit
    return key, None
