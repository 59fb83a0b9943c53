"""Intensive IPMC parameters with names, SI units, bounds and free/fixed flags.

One `Parameters` set describes the material; it serves strips of any size
(see docs/model.md). Objects are immutable: `replace`, `with_free` and
friends return new sets.
"""

from __future__ import annotations

import json
import math
import numbers
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import asdict, dataclass, field, replace as _dc_replace
from pathlib import Path
from typing import Any

import numpy as np

from .errors import InputError, check_real

__all__ = ["PARAM_NAMES", "SENSING_PARAM_NAMES", "ALL_PARAM_NAMES", "TIES", "Parameter", "TRANSFORMS",
           "ENTRY_FIELDS", "Parameters"]

#: Canonical parameter order of every CasADi function in the toolkit (the vector ``p``).
PARAM_NAMES = (
    "rho_s", "c_A", "r_c", "r_p", "j_0", "V_0", "R_0",
    "alpha_0", "beta", "tau", "E", "rho_m", "zeta",
)
#: Parameters that enter only the sensing direction (docs/model.md, "The strip as a sensor"):
#: they are entries of every `Parameters` but not of the actuation vector ``p``.
SENSING_PARAM_NAMES = ("gamma_s",)
#: Every entry of a `Parameters`, in order: the vector ``p`` first, then the sensing ones.
ALL_PARAM_NAMES = PARAM_NAMES + SENSING_PARAM_NAMES
#: Default ties: ``gamma_s`` follows ``alpha_0`` (the reciprocal, energy-consistent value)
#: until it is set or freed.
TIES = {"gamma_s": "alpha_0"}


@dataclass(frozen=True)
class Parameter:
    """One named parameter.

    ``lower``/``upper`` are the admissible (physical) range; ``lower_open`` /
    ``upper_open`` say whether the end point itself is excluded. ``transform``
    is the scaling a fit should use: ``"log"`` for parameters spanning decades.
    ``tied_to`` names the parameter whose value this one takes (``gamma_s``
    follows ``alpha_0`` by default); a tied parameter is never free.
    """

    name: str
    value: float
    unit: str
    lower: float
    upper: float
    description: str
    free: bool = True
    transform: str = "log"
    lower_open: bool = False
    upper_open: bool = False
    tied_to: str | None = None

    def check(self, value: float) -> float:
        """Return ``float(value)`` or raise `InputError` if outside the range."""
        try:
            v = float(value) if isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_)) else None
        except OverflowError:
            v = None
        if v is None:  # bools, text, complex, huge integers: check_real says which
            v = check_real(f"parameter {self.name}", value, self.unit)
        lo_ok = v > self.lower if self.lower_open else v >= self.lower
        hi_ok = v < self.upper if self.upper_open else v <= self.upper
        if not (math.isfinite(v) and lo_ok and hi_ok):
            lb = "(" if self.lower_open else "["
            ub = ")" if self.upper_open else "]"
            raise InputError(
                f"parameter {self.name} = {value!r} is out of range; allowed {lb}{self.lower:g}, {self.upper:g}{ub} {self.unit}"
            )
        return v


# name: (reference value, unit, lower, upper, lower_open, upper_open, transform, description)
_SPEC: dict[str, tuple] = {
    "rho_s": (2.0, "Ohm/sq", 0.0, 1e4, False, False, "log", "electrode sheet resistance (0 = ideal electrode)"),
    "c_A": (36.0, "F/m^2", 0.0, 1e5, True, False, "log", "double-layer capacitance per face area"),
    "r_c": (25.0, "Ohm*m", 0.0, 1e7, True, False, "log", "ion-charging resistivity through the thickness"),
    "r_p": (250.0, "Ohm*m", 0.0, 1e10, True, False, "log", "leakage resistivity through the thickness"),
    "j_0": (2.5, "A/m^2", 0.0, 1e4, False, False, "log", "faradaic exchange current density (0 = no electrolysis)"),
    "V_0": (0.5, "V", 0.0, 100.0, True, False, "log", "faradaic voltage scale of the sinh branch"),
    "R_0": (1.0, "Ohm", 0.0, 1e4, False, False, "log", "contact resistance at the clamp"),
    "alpha_0": (0.13, "V", 0.0, 100.0, True, False, "log", "charge-to-moment coupling coefficient (J/C)"),
    "beta": (0.2, "1", 0.0, 1.0, False, True, "linear", "back-relaxation fraction"),
    "tau": (8.0, "s", 0.0, 1e6, True, False, "log", "back-relaxation time constant"),
    "E": (0.2e9, "Pa", 0.0, 1e12, True, False, "log", "Young's modulus"),
    "rho_m": (2000.0, "kg/m^3", 0.0, 1e5, True, False, "log", "density"),
    "zeta": (0.1, "1", 0.0, 10.0, True, False, "log", "damping ratio of the first bending mode"),
    # Closed at 0 (a strip without sensing coupling, the S4 check); as for alpha_0 a log scale.
    "gamma_s": (0.13, "V", 0.0, 100.0, False, False, "log", "sensing coupling of the reciprocal emf (default: = alpha_0)"),
}
assert tuple(_SPEC) == ALL_PARAM_NAMES


#: The documented ``transform`` values of a parameter entry.
TRANSFORMS = ("log", "linear")
#: Fields a parameter entry of a file may have: those of `Parameters.to_dict` and of an
#: ``ipmc identify`` result (``stderr``, ``ci95``, read but not used).
ENTRY_FIELDS = ("value", "unit", "lower", "upper", "free", "transform", "lower_open", "upper_open", "description",
                "stderr", "ci95", "start", "tied_to")


def _json_kind(value: Any) -> str:
    names = {list: "a list", type(None): "null", bool: "a boolean", str: "text", int: "a number", float: "a number"}
    return names.get(type(value), type(value).__name__)


def _range(e: Parameter) -> str:
    return f"{'(' if e.lower_open else '['}{e.lower:g}, {e.upper:g}{')' if e.upper_open else ']'} {e.unit}"


def _reference_entries() -> dict[str, Parameter]:
    out = {}
    for name, (value, unit, lo, hi, lo_open, hi_open, tr, desc) in _SPEC.items():
        tie = TIES.get(name)
        out[name] = Parameter(name, value, unit, lo, hi, desc, tie is None, tr, lo_open, hi_open, tie)
    return out


def _untied(entry: Parameter) -> Parameter:
    return _dc_replace(entry, tied_to=None) if entry.tied_to else entry


@dataclass(frozen=True)
class Parameters(Mapping):
    """The 13 intensive IPMC parameters (canonical names in `PARAM_NAMES`) and the sensing coupling.

    Behaves as a read-only mapping name -> value [SI] over `ALL_PARAM_NAMES`.
    Build with `Parameters.reference()` and derive variants with `replace`.

    ``gamma_s`` [V], the sensing coupling, enters only the sensing direction
    (`IPMCModel.simulate_sensing`); it is not part of `vector` (the
    actuation model's ``p``). By default it is *tied* to ``alpha_0``
    (the reciprocal value, ``entries["gamma_s"].tied_to == "alpha_0"``): it
    follows every change of alpha_0 and is not free. Setting it
    (``replace(gamma_s=0.2)``) or freeing it (``with_free(["gamma_s"])``)
    unties it.

    Examples
    --------
    >>> p = Parameters.reference().replace(alpha_0=0.1)
    >>> p["alpha_0"]
    0.1
    >>> p["gamma_s"]  # tied to alpha_0
    0.1
    """

    entries: dict[str, Parameter] = field(default_factory=_reference_entries)

    def __post_init__(self) -> None:
        unknown = set(self.entries) - set(ALL_PARAM_NAMES)
        missing = set(PARAM_NAMES) - set(self.entries)
        if unknown or missing:
            raise InputError(f"parameter set must have exactly {', '.join(PARAM_NAMES)} (and optionally "
                             f"{', '.join(SENSING_PARAM_NAMES)}); unknown {sorted(unknown)}, missing {sorted(missing)}")
        entries = dict(self.entries)
        reference = None
        for name in SENSING_PARAM_NAMES:
            if name not in entries:  # a 13-entry set (older files, callers): the default tie
                reference = reference or _reference_entries()
                entries[name] = reference[name]
        for name, entry in entries.items():
            if entry.tied_to is not None:
                if entry.tied_to not in PARAM_NAMES or entry.tied_to == name:
                    raise InputError(f"parameter {name} is tied to {entry.tied_to!r}; a tie names one of "
                                     f"{', '.join(PARAM_NAMES)}")
                # a tied parameter follows its source and is never fitted on its own
                entries[name] = entry = _dc_replace(entry, value=entries[entry.tied_to].value, free=False)
            entry.check(entry.value)
        # Keep canonical order whatever order the caller used.
        object.__setattr__(self, "entries", {n: entries[n] for n in ALL_PARAM_NAMES})

    # ---- construction -------------------------------------------------------------
    @classmethod
    def reference(cls) -> "Parameters":
        """The reference strip of docs/model.md, "Parameters" (illustrative, not measured)."""
        return cls()

    def replace(self, **values: float) -> "Parameters":
        """Return a copy with new values, e.g. ``p.replace(alpha_0=0.1)``.

        Setting a tied parameter (``gamma_s``) unties it; parameters tied to a
        changed one follow it.
        """
        self._check_names(values)
        entries = dict(self.entries)
        for name, value in values.items():
            entries[name] = _dc_replace(_untied(entries[name]), value=entries[name].check(value))
        return Parameters(entries)

    def with_free(self, names: Iterable[str] | None, free: bool = True) -> "Parameters":
        """Mark ``names`` free (or fixed with ``free=False``); ``None`` means the 13 of `PARAM_NAMES`.

        Freeing a tied parameter (``gamma_s``) unties it, starting from its
        current (tied) value; ``None`` leaves ties alone.
        """
        names = list(PARAM_NAMES if names is None else names)
        self._check_names(names)
        entries = {n: (_dc_replace(_untied(e) if free else e, free=free) if n in names else e)
                   for n, e in self.entries.items()}
        return Parameters(entries)

    def with_only_free(self, names: Iterable[str]) -> "Parameters":
        """Free exactly ``names`` and fix every other parameter (a freed tied one is untied)."""
        names = list(names)
        self._check_names(names)
        return Parameters({n: (_dc_replace(_untied(e), free=True) if n in names else _dc_replace(e, free=False))
                           for n, e in self.entries.items()})

    def tied(self, name: str) -> bool:
        """True when ``name`` follows another parameter (``gamma_s`` tied to ``alpha_0``)."""
        self._check_names([name])
        return self.entries[name].tied_to is not None

    def with_bounds(self, name: str, lower: float | None = None, upper: float | None = None) -> "Parameters":
        """Narrow the admissible range of one parameter (a fit then stays inside)."""
        self._check_names([name])
        e = self.entries[name]
        lo = e.lower if lower is None else max(check_real(f"{name} lower", lower, e.unit), e.lower)
        hi = e.upper if upper is None else min(check_real(f"{name} upper", upper, e.unit), e.upper)
        if lo > hi:
            raise InputError(f"bounds for {name} are empty: [{lo:g}, {hi:g}]")
        new = _dc_replace(e, lower=lo, upper=hi, lower_open=e.lower_open and lo == e.lower, upper_open=e.upper_open and hi == e.upper)
        return Parameters({**self.entries, name: new})

    # ---- mapping protocol ---------------------------------------------------------
    def __getitem__(self, name: str) -> float:
        try:
            return self.entries[name].value
        except KeyError:
            raise KeyError(f"unknown parameter {name!r}; known: {', '.join(PARAM_NAMES)}") from None

    def __iter__(self) -> Iterator[str]:
        return iter(ALL_PARAM_NAMES)

    def __len__(self) -> int:
        return len(ALL_PARAM_NAMES)

    # ---- views -----------------------------------------------------------------
    @property
    def names(self) -> tuple[str, ...]:
        """Canonical parameter names in vector order (`PARAM_NAMES`; ``gamma_s`` is not in the vector)."""
        return PARAM_NAMES

    @property
    def free_names(self) -> tuple[str, ...]:
        """Names of the free parameters, in canonical order (`ALL_PARAM_NAMES`)."""
        return tuple(n for n in ALL_PARAM_NAMES if self.entries[n].free)

    @property
    def units(self) -> dict[str, str]:
        """Unit of each parameter."""
        return {n: e.unit for n, e in self.entries.items()}

    def vector(self) -> np.ndarray:
        """Values [SI] as a vector in `PARAM_NAMES` order (the CasADi input ``p``)."""
        return np.array([self.entries[n].value for n in PARAM_NAMES], dtype=float)

    def with_vector(self, values: Iterable[float], names: Iterable[str] | None = None) -> "Parameters":
        """Return a copy with ``values`` for ``names`` (default: all, canonical order)."""
        names = list(PARAM_NAMES if names is None else names)
        values = list(np.asarray(list(values), dtype=float).ravel())
        if len(values) != len(names):
            raise InputError(f"with_vector got {len(values)} values for {len(names)} names")
        return self.replace(**dict(zip(names, values)))

    def bounds(self, names: Iterable[str] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(lower, upper) arrays of the admissible range for ``names`` (default all)."""
        names = list(ALL_PARAM_NAMES if names is None else names)
        return (np.array([self.entries[n].lower for n in names]), np.array([self.entries[n].upper for n in names]))

    def _check_names(self, names: Iterable[str]) -> None:
        bad = [n for n in names if n not in ALL_PARAM_NAMES]
        if bad:
            raise InputError(f"unknown parameter {', '.join(map(repr, bad))}; known: {', '.join(ALL_PARAM_NAMES)}")

    # ---- serialisation ------------------------------------------------------------
    def to_dict(self) -> dict[str, dict[str, Any]]:
        """Plain dict name -> {value, unit, lower, upper, free, transform, description[, tied_to]}."""
        out = {}
        for n, e in self.entries.items():
            d = asdict(e)
            d.pop("name")
            if d["tied_to"] is None:  # only ties are written (files stay as they were)
                d.pop("tied_to")
            out[n] = d
        return out

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], source: str = "") -> "Parameters":
        """Inverse of `to_dict`, checked as a file is.

        Also accepts ``{name: value}`` and partial sets (missing names keep
        their reference entries; a file without ``gamma_s`` keeps it tied to
        alpha_0) and identification result files (``{"parameters": {...}}``).
        A ``gamma_s`` entry with ``"tied_to": "alpha_0"`` stays tied (its
        value follows alpha_0); one without it is untied at its value.

        Parameters
        ----------
        data : mapping
            The parsed file. Values must be real numbers (no bools, text or
            complex), ``transform`` one of `TRANSFORMS`, ``free`` a bool;
            ``lower``/``upper`` may only narrow the physical range of the
            parameter, never widen it.
        source : str
            File name for the messages.

        Returns
        -------
        Parameters

        Raises
        ------
        ipmc_opt.InputError
            Naming the file, the parameter and what to fix.
        """
        at = f"{source}: " if source else ""
        if not isinstance(data, Mapping):
            raise InputError(f"{at}the top level must be an object {{name: value or {{\"value\": ...}}}}; "
                             f"got {_json_kind(data)}")
        if "parameters" in data:
            if not isinstance(data["parameters"], Mapping):
                raise InputError(f"{at}'parameters' must be an object {{name: ...}}; got {_json_kind(data['parameters'])}")
            data = data["parameters"]
        entries = _reference_entries()
        unknown = [k for k in data if k not in ALL_PARAM_NAMES]
        if unknown:
            raise InputError(f"{at}unknown parameter {', '.join(map(repr, unknown))}; known: {', '.join(ALL_PARAM_NAMES)}")
        for n, item in data.items():
            ref = _untied(entries[n])
            if not isinstance(item, Mapping):
                entries[n] = _dc_replace(ref, value=check_real(n, item, ref.unit, where=source))
                continue
            unknown_fields = [k for k in item if k not in ENTRY_FIELDS]
            if unknown_fields:  # a misspelt "lowr" must not be dropped silently
                raise InputError(f"{at}parameter {n}: unknown field {unknown_fields[0]!r}; allowed {', '.join(ENTRY_FIELDS)}")
            if "value" not in item:
                raise InputError(f"{at}parameter {n} has no 'value'")
            if "unit" in item and item["unit"] != ref.unit:
                raise InputError(f"{at}parameter {n} has unit {item['unit']!r}; this toolkit expects {ref.unit!r} (SI)")
            kw: dict[str, Any] = {"value": check_real(f"{n}.value", item["value"], ref.unit, where=source)}
            for flag in ("free", "lower_open", "upper_open"):
                if flag in item:
                    if not isinstance(item[flag], bool):
                        raise InputError(f"{at}{n}.{flag} = {item[flag]!r} must be true or false")
                    kw[flag] = item[flag]
            if item.get("tied_to") is not None:
                if TIES.get(n) != item["tied_to"]:
                    raise InputError(f"{at}{n}.tied_to = {item['tied_to']!r}; only "
                                     f"{', '.join(f'{k} -> {v!r}' for k, v in TIES.items())} can be tied")
                if item.get("free") is True:
                    raise InputError(f"{at}{n} is tied to {item['tied_to']} and free; drop 'tied_to' to fit it")
                kw["tied_to"] = item["tied_to"]
            if "transform" in item:
                if item["transform"] not in TRANSFORMS:
                    raise InputError(f"{at}{n}.transform = {item['transform']!r} is not one of {', '.join(TRANSFORMS)}")
                kw["transform"] = item["transform"]
            lo = check_real(f"{n}.lower", item["lower"], ref.unit, where=source) if "lower" in item else ref.lower
            hi = check_real(f"{n}.upper", item["upper"], ref.unit, where=source) if "upper" in item else ref.upper
            # a file may narrow the physical range (a fit then stays inside), never widen it
            if lo < ref.lower or (lo == ref.lower and ref.lower_open and kw.get("lower_open") is False):
                raise InputError(f"{at}{n}.lower = {item['lower']!r} widens the physical range {_range(ref)}; "
                                 "bounds in a file may only narrow it")
            if hi > ref.upper or (hi == ref.upper and ref.upper_open and kw.get("upper_open") is False):
                raise InputError(f"{at}{n}.upper = {item['upper']!r} widens the physical range {_range(ref)}; "
                                 "bounds in a file may only narrow it")
            if lo > hi:
                raise InputError(f"{at}{n}: lower {lo:g} > upper {hi:g}; the bounds are empty")
            kw["lower"], kw["upper"] = lo, hi
            kw["lower_open"] = bool(kw.get("lower_open", False)) or (ref.lower_open and lo == ref.lower)
            kw["upper_open"] = bool(kw.get("upper_open", False)) or (ref.upper_open and hi == ref.upper)
            entries[n] = _dc_replace(ref, **kw)
        try:
            return cls(entries)
        except InputError as exc:
            raise InputError(f"{at}{exc}") from None

    def to_json(self, path: str | Path | None = None, indent: int = 2) -> str:
        """Serialise to JSON text; also write it to ``path`` when given."""
        text = json.dumps(self.to_dict(), indent=indent, allow_nan=False)
        if path is not None:
            from .fileio import write_text_atomic

            write_text_atomic(path, text + "\n")
        return text

    @classmethod
    def from_json(cls, source: str | Path) -> "Parameters":
        """Read a JSON file (path) or JSON text written by `to_json` or by ``ipmc identify``."""
        text = str(source)
        from .fileio import parse_json_text, read_json

        if text.lstrip().startswith("{"):
            name, data = "JSON text", parse_json_text(text, "JSON text", "parameter file")
        else:
            name, data = str(Path(source)), read_json(source, "parameter file")
        return cls.from_dict(data, source=name)

    # ---- display ----------------------------------------------------------------
    def __str__(self) -> str:
        rows = [f"{'name':<8} {'value':>12} {'unit':<8} {'free':<5} {'range':<24} description"]
        for n, e in self.entries.items():
            lb = "(" if e.lower_open else "["
            ub = ")" if e.upper_open else "]"
            rng = f"{lb}{e.lower:g}, {e.upper:g}{ub}"
            free = f"= {e.tied_to}" if e.tied_to else ("yes" if e.free else "no")
            rows.append(f"{n:<8} {e.value:>12.6g} {e.unit:<8} {free:<5} {rng:<24} {e.description}")
        return "\n".join(rows)

    def __repr__(self) -> str:
        inner = ", ".join(f"{n}={e.value:.6g}" for n, e in self.entries.items())
        return f"Parameters({inner})"
