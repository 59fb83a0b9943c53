"""Strip geometry: free length, width, thickness and the two measuring points."""

from __future__ import annotations

from dataclasses import dataclass, replace as _dc_replace
from typing import Any

import numpy as np

from .errors import InputError, check_length, check_real

__all__ = ["GEOMETRY_FIELDS", "Geometry"]

#: Order of the geometry vector passed to the CasADi functions.
GEOMETRY_FIELDS = ("length", "width", "thickness", "laser_position", "force_position")


@dataclass(frozen=True)
class Geometry:
    """Cantilever IPMC strip clamped at x = 0.

    Parameters
    ----------
    length : float
        Free length L [m].
    width : float
        Width W [m].
    thickness : float
        Thickness H [m].
    laser_position : float, optional
        Arclength s_m [m] of the displacement measurement (laser spot); default L.
    force_position : float, optional
        Arclength s_f [m] of the force contact point; default L.
    """

    length: float
    width: float
    thickness: float
    laser_position: float | None = None
    force_position: float | None = None

    def __post_init__(self) -> None:
        # physical ranges (errors.LIMITS): a strip 1 um - 1 m long, 1 um - 10 mm thick
        for name in ("length", "width", "thickness"):
            object.__setattr__(self, name, check_length(name, getattr(self, name), name))
        for name in ("laser_position", "force_position"):
            value = getattr(self, name)
            if value is None:
                object.__setattr__(self, name, self.length)
                continue
            v = check_real(name, value, "m")
            if not v > 0:
                raise InputError(f"{name} = {value!r} is out of range; it must be in (0, length] m")
            if v > self.length * (1 + 1e-12):
                raise InputError(f"{name} = {value!r} m lies beyond the free length {self.length:g} m; it must be in (0, length]")
            object.__setattr__(self, name, v)

    @classmethod
    def reference(cls) -> "Geometry":
        """The reference strip of docs/model.md: 30 mm x 5 mm x 0.2 mm."""
        return cls(length=30e-3, width=5e-3, thickness=0.2e-3)

    @property
    def second_moment(self) -> float:
        """Second moment of area I = W H^3 / 12 [m^4]."""
        return self.width * self.thickness**3 / 12.0

    @property
    def area(self) -> float:
        """Area of one face W L [m^2]."""
        return self.width * self.length

    def vector(self) -> np.ndarray:
        """Geometry as the vector [L, W, H, s_m, s_f] [m] the CasADi functions take."""
        return np.array([getattr(self, f) for f in GEOMETRY_FIELDS], dtype=float)

    def replace(self, **changes: Any) -> "Geometry":
        """Return a copy with some fields changed.

        Measuring points that sat at the tip follow a new length unless given.
        """
        for name in ("laser_position", "force_position"):
            if "length" in changes and name not in changes and getattr(self, name) == self.length:
                changes[name] = None
        return _dc_replace(self, **changes)

    def to_dict(self) -> dict[str, float]:
        """Fields as a plain dict in SI units (keys with ``_m`` suffixes, as in data files)."""
        return {f"{f}_m": float(getattr(self, f)) for f in GEOMETRY_FIELDS}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "Geometry":
        """Build from a dict with keys ``length``/``length_m`` and so on."""
        kwargs = {}
        for f in GEOMETRY_FIELDS:
            for key in (f, f"{f}_m"):
                if key in data and data[key] is not None:
                    kwargs[f] = check_real(key, data[key], "m")
        missing = [f for f in GEOMETRY_FIELDS[:3] if f not in kwargs]
        if missing:
            raise InputError(f"geometry is missing {', '.join(f + '_m' for f in missing)}")
        return cls(**kwargs)
