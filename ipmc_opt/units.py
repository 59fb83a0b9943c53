"""Human units for printed output; files keep SI.

`human` turns an SI value into the unit a user of the devices reads
(uL/min for flow, mm or um for lengths, mN for forces, deg for angles, mA for
currents). Only what is printed changes: result files stay in SI.
"""

from __future__ import annotations

import math

__all__ = ["DISPLAY_UNITS", "to_display", "human"]

#: SI unit -> (display unit, factor SI -> display). A length is shown in mm;
#: `human` switches to um below 0.1 mm.
DISPLAY_UNITS: dict[str, tuple[str, float]] = {
    "m^3/s": ("uL/min", 1e9 * 60.0),
    "m3/s": ("uL/min", 1e9 * 60.0),
    "m": ("mm", 1e3),
    "m^2": ("mm^2", 1e6),
    "m^3": ("uL", 1e9),
    "N": ("mN", 1e3),
    "N*m": ("mN*m", 1e3),
    "N m": ("mN*m", 1e3),
    "rad": ("deg", 180.0 / math.pi),
    "rad/s": ("deg/s", 180.0 / math.pi),
    "A": ("mA", 1e3),
    "W": ("mW", 1e3),
    "J": ("mJ", 1e3),
    "Pa": ("kPa", 1e-3),
    "m/s": ("mm/s", 1e3),
}


def to_display(value: float, unit: str) -> tuple[float, str]:
    """``value`` [``unit``, SI] in its display unit: ``(number, display unit)``.

    Units not in `DISPLAY_UNITS` (V, Hz, s, 1, ...) are returned unchanged;
    lengths below 0.1 mm are shown in um.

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
    u = unit.strip()
    if u not in DISPLAY_UNITS:
        return value, unit
    if u == "m" and value is not None and math.isfinite(value) and 0 < abs(value) < 1e-4:
        return value * 1e6, "um"
    name, factor = DISPLAY_UNITS[u]
    return value * factor, name


def human(value: float, unit: str, digits: int = 4) -> str:
    """``value`` [SI ``unit``] as text in its display unit: ``human(6.16e-10, "m^3/s") == "36.98 uL/min"``.

    Parameters
    ----------
    value : float
        The SI value (NaN prints as ``nan``).
    unit : str
        Its SI unit.
    digits : int
        Significant digits.

    Returns
    -------
    str
    """
    v, u = to_display(float(value), unit)
    text = f"{v:.{digits}g}"
    return f"{text} {u}".rstrip() if u not in ("", "1", "-") else text
