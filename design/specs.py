"""Design specifications: TOML files with units, defaults and strict checking.

A specification is a TOML file with sections (``[variables]``,
``[requirements]``, ``[mechanism]``, ...). Every value carries its unit as a
string, ``"7 deg"`` or ``"0.2 mm"``; a bare number is taken in SI. Design
variables are tables ``{min = ..., max = ..., start = ...}``. The packaged
defaults (``design/spec_files/<kind>.toml``) are read first and a user file
overrides any subset of their keys; a key or unit the schema does not know
raises `ipmc_opt.InputError` naming the file, the key and what is allowed.
"""

from __future__ import annotations

import copy
import math
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from ipmc_opt.errors import LIMITS, MAX_DRIVE_VOLTAGE, MAX_SEGMENTS, InputError, check_integer, check_length, check_range

__all__ = ["UNITS", "SCHEMAS", "PHYSICAL", "check_physical", "LIST_KEYS", "Spec", "default_path", "load_spec",
           "spec_from_mapping", "parse_quantity"]

#: Units accepted per dimension, with their factor to SI.
UNITS: dict[str, dict[str, float]] = {
    "length": {"m": 1.0, "cm": 1e-2, "mm": 1e-3, "um": 1e-6},
    "angle": {"rad": 1.0, "mrad": 1e-3, "deg": math.pi / 180.0},
    "force": {"N": 1.0, "mN": 1e-3, "uN": 1e-6},
    "frequency": {"Hz": 1.0, "kHz": 1e3, "mHz": 1e-3},
    "voltage": {"V": 1.0, "mV": 1e-3},
    "pressure": {"Pa": 1.0, "kPa": 1e3, "MPa": 1e6, "GPa": 1e9, "mbar": 100.0},
    "mass": {"kg": 1.0, "g": 1e-3, "mg": 1e-6},
    "line_density": {"kg/m": 1.0, "g/m": 1e-3, "mg/mm": 1e-3},
    "density": {"kg/m^3": 1.0, "g/cm^3": 1e3},
    "rotational_stiffness": {"N*m/rad": 1.0, "mN*m/rad": 1e-3, "uN*m/rad": 1e-6},
    "stiffness": {"N/m": 1.0, "mN/m": 1e-3, "N/mm": 1e3},
    "stiffening": {"N/m^2": 1.0, "N/mm^2": 1e6},
    "torque": {"N*m": 1.0, "mN*m": 1e-3, "uN*m": 1e-6},
    "inertia": {"kg*m^2": 1.0, "g*mm^2": 1e-9, "g*cm^2": 1e-7},
    "rotational_damping": {"N*m*s/rad": 1.0, "mN*m*s/rad": 1e-3, "uN*m*s/rad": 1e-6},
    "compliance": {"m^3/Pa": 1.0, "uL/kPa": 1e-12, "nL/Pa": 1e-12},
    "flow_resistance": {"Pa*s/m^3": 1.0, "kPa*s/uL": 1e12, "Pa*s/uL": 1e9},
    "flow": {"m^3/s": 1.0, "uL/s": 1e-9, "uL/min": 1e-9 / 60.0, "mL/min": 1e-6 / 60.0},
    "dimensionless": {"1": 1.0, "%": 1e-2},
}

#: Schema per specification kind: section -> key -> dimension. Keys of the
#: ``variables`` section hold {min, max, start} tables of that dimension.
SCHEMAS: dict[str, dict[str, dict[str, str]]] = {
    "manipulator": {
        "drive": {"voltage_max": "voltage", "dac_bits": "dimensionless"},
        "strip": {"thickness": "length", "segments": "dimensionless"},
        "mechanism": {"hinge_stiffness": "rotational_stiffness", "lever_density": "line_density",
                      "tool_density": "line_density", "tip_mass": "mass", "frame_mass": "mass"},
        "variables": {"strip_length": "length", "strip_width": "length", "lever_arm": "length",
                      "tool_length": "length"},
        "requirements": {"range": "angle", "tip_force": "force", "natural_frequency": "frequency",
                         "resolution": "length", "reach": "length", "envelope_length": "length",
                         "envelope_width": "length"},
    },
    "stepper": {
        "drive": {"voltage": "voltage", "retract_voltage": "voltage"},
        "strip": {"length": "length", "width": "length", "thickness": "length", "segments": "dimensionless"},
        "mechanism": {"n_strips": "dimensionless", "n_teeth": "dimensionless", "wheel_radius": "length",
                      "inertia": "inertia", "damping": "rotational_damping", "load_torque": "torque",
                      "pawl_stiffness": "stiffness", "overtravel": "dimensionless"},
        "requirements": {"step_angle": "angle", "running_torque": "torque", "step_rate": "frequency"},
    },
    "finger": {
        "drive": {"voltage_max": "voltage"},
        "strip": {"length": "length", "width": "length", "thickness": "length", "segments": "dimensionless"},
        "mechanism": {"lever_arm": "length", "joint_stiffness": "rotational_stiffness",
                      "joint_damping": "rotational_damping", "inertia": "inertia", "finger_length": "length",
                      "tip_force": "force"},
        "requirements": {"range": "angle", "grip_force": "force"},
    },
    "gripper": {
        "drive": {"voltage_min": "voltage", "voltage_max": "voltage"},
        "strip": {"length": "length", "thickness": "length", "segments": "dimensionless"},
        "variables": {"strip_width": "length"},
        "requirements": {"force_min": "force", "force_max": "force", "size_min": "length", "size_max": "length",
                         "margin": "dimensionless"},
        # The objects the grip-force loop is tuned and evaluated on (`ipmc tune gripper`): parallel lists.
        "objects": {"size": "length", "stiffness": "stiffness"},
    },
    "surgical": {
        "strip": {"length": "length", "width": "length", "thickness": "length", "segments": "dimensionless"},
        "tissue": {"k_0": "stiffness", "k_2": "stiffening", "cut_force": "force", "cut_force_per_depth": "stiffness"},
        "tool": {"gap": "length", "blade_mass": "mass"},
        "requirements": {"force_max": "force", "depth": "length"},
    },
    "pump": {
        "drive": {"voltage_max": "voltage"},
        "strip": {"thickness": "length", "segments": "dimensionless"},
        "membrane": {"modulus": "pressure", "poisson": "dimensionless"},
        "fluid": {"back_pressure": "pressure", "cracking_pressure": "pressure",
                  "valve_resistance": "flow_resistance", "chamber_compliance": "compliance"},
        "variables": {"membrane_radius": "length", "membrane_thickness": "length", "strip_length": "length",
                      "strip_width": "length", "frequency": "frequency", "amplitude": "voltage"},
        "requirements": {"envelope_diameter": "length", "max_deflection_ratio": "dimensionless",
                         "bandwidth_ratio": "dimensionless", "min_efficiency": "dimensionless"},
    },
}

#: Physical sign and range of every quantity: (section, key) -> (low, high, low_open, high_open), or
#: "int:low:high" for an integer count, or a `ipmc_opt.errors.LIMITS` key for a strip dimension.
#: Checked on every spec before a device is built, so an impossible spec is bad input (exit 2),
#: never "infeasible" (exit 1). Variables: each of min, max and start.
_INF = math.inf
PHYSICAL: dict[tuple[str, str], Any] = {
    ("drive", "voltage_max"): (0.0, MAX_DRIVE_VOLTAGE, True, False),
    ("drive", "dac_bits"): "int:1:32",
    ("strip", "thickness"): "thickness",
    ("strip", "segments"): f"int:1:{MAX_SEGMENTS}",
    ("mechanism", "hinge_stiffness"): (0.0, _INF, False, True),
    ("mechanism", "lever_density"): (0.0, _INF, False, True),
    ("mechanism", "tool_density"): (0.0, _INF, False, True),
    ("mechanism", "tip_mass"): (0.0, _INF, False, True),
    ("mechanism", "frame_mass"): (0.0, _INF, False, True),
    ("membrane", "modulus"): (0.0, _INF, True, True),
    ("membrane", "poisson"): (-1.0, 0.5, True, True),
    ("fluid", "back_pressure"): (0.0, _INF, False, True),
    ("fluid", "cracking_pressure"): (0.0, _INF, False, True),
    ("fluid", "valve_resistance"): (0.0, _INF, True, True),
    ("fluid", "chamber_compliance"): (0.0, _INF, False, True),
    ("variables", "strip_length"): "length",
    ("variables", "strip_width"): "width",
    ("variables", "amplitude"): (0.0, MAX_DRIVE_VOLTAGE, True, False),
    ("variables", "frequency"): (0.0, LIMITS["sampling_rate"][1], True, False),
    ("requirements", "range"): (0.0, math.pi, True, False),
    ("requirements", "tip_force"): (0.0, _INF, False, True),
    ("requirements", "natural_frequency"): (0.0, _INF, False, True),
    ("requirements", "resolution"): (0.0, _INF, True, True),
    ("requirements", "reach"): (0.0, _INF, False, True),
    ("requirements", "envelope_length"): (0.0, _INF, True, True),
    ("requirements", "envelope_width"): (0.0, _INF, True, True),
    ("requirements", "envelope_diameter"): (0.0, _INF, True, True),
    ("requirements", "max_deflection_ratio"): (0.0, _INF, True, True),
    ("requirements", "bandwidth_ratio"): (0.0, _INF, True, True),
    ("requirements", "min_efficiency"): (0.0, 1.0, False, False),
    ("objects", "size"): (0.0, _INF, False, True),
    ("objects", "stiffness"): (0.0, _INF, True, True),
}


def check_physical(spec: "Spec") -> None:
    """Raise `InputError` unless every value of ``spec`` has its physical sign and range (`PHYSICAL`).

    Parameters
    ----------
    spec : Spec
        A parsed specification (SI values).
    """
    source = spec.sources[-1] if spec.sources else "<spec>"
    for section, entries in spec.values.items():
        for key, value in entries.items():
            rule = PHYSICAL.get((section, key))
            if rule is None:
                continue
            name = f"{section}.{key}"
            if section == "variables":
                for f in _VARIABLE_FIELDS:
                    if f in value:
                        _check_rule(rule, value[f], f"{name}.{f}", source)
            elif isinstance(value, list):
                for i, v in enumerate(value):
                    _check_rule(rule, v, f"{name}[{i}]", source)
            else:
                _check_rule(rule, value, name, source)


def _check_rule(rule: Any, value: float, name: str, source: str) -> None:
    if isinstance(rule, tuple):
        low, high, low_open, high_open = rule
        check_range(f"{name} (SI)", value, low, high, low_open=low_open, high_open=high_open, where=source)
    elif rule.startswith("int:"):
        _, low, high = rule.split(":")
        check_integer(name, value, int(low), int(high), where=source)
    else:
        check_length(f"{name} [m]", value, rule, where=source)


_VARIABLE_FIELDS = ("min", "max", "start")
#: Keys that may hold a list of quantities (a discrete choice), as (kind, section, key).
LIST_KEYS = {("manipulator", "strip", "thickness"), ("gripper", "objects", "size"),
             ("gripper", "objects", "stiffness")}
_QUANTITY = re.compile(r"^\s*([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)\s*(\S*)\s*$")


@dataclass
class Spec:
    """A checked design specification, every value in SI units.

    Attributes
    ----------
    kind : str
        one of `SCHEMAS` (``"stepper"``, ``"finger"``, ``"pump"``, ``"gripper"``, ``"manipulator"``, ``"surgical"``).
    values : dict
        section -> key -> float, except ``variables`` whose entries are
        dicts ``{"min", "max", "start"}`` of floats, and the keys of
        `LIST_KEYS` that may hold a list of floats (a discrete choice, e.g.
        the available sheet thicknesses of the manipulator strips).
    sources : list of str
        Files read, defaults first.
    """

    kind: str
    values: dict[str, dict[str, Any]]
    sources: list[str] = field(default_factory=list)

    def __getitem__(self, section: str) -> dict[str, Any]:
        return self.values[section]

    def unit(self, section: str, key: str) -> str:  # noqa: D401
        """SI unit of ``section.key`` (for reports)."""
        dim = SCHEMAS[self.kind][section][key]
        return next(iter(UNITS[dim]))

    def replace(self, section: str, key: str, value: Any) -> "Spec":
        """Copy with one value changed (SI; a {min, max, start} dict for variables)."""
        schema = SCHEMAS[self.kind]
        if section not in schema or key not in schema[section]:
            raise InputError(f"spec has no key {section}.{key}; allowed: {_allowed(schema, section)}")
        values = copy.deepcopy(self.values)
        if section == "variables":
            values[section][key].update(value)
            _check_variable(values[section][key], f"variables.{key}", "<replace>")
        elif isinstance(value, (list, tuple)) and (self.kind, section, key) in LIST_KEYS:
            values[section][key] = [float(v) for v in value]
        else:
            values[section][key] = float(value)
        spec = Spec(self.kind, values, list(self.sources))
        check_physical(spec)
        return spec

    def to_dict(self) -> dict[str, dict[str, Any]]:
        """Plain dict of the SI values (for JSON output)."""
        return copy.deepcopy(self.values)


def default_path(kind: str) -> Path:
    """Path of the packaged default specification of ``kind``."""
    _check_kind(kind)
    return Path(__file__).with_name("spec_files") / f"{kind}.toml"


def load_spec(kind: str, path: str | Path | None = None) -> Spec:
    """Read the defaults of ``kind`` and override them with the file ``path``.

    Parameters
    ----------
    kind : str
        one of `SCHEMAS` (``"stepper"``, ``"finger"``, ``"pump"``, ``"gripper"``, ``"manipulator"``, ``"surgical"``).
    path : str or Path, optional
        A TOML file overriding any subset of the defaults.

    Returns
    -------
    Spec

    Raises
    ------
    InputError
        Unknown section, key or unit, a value of the wrong type, or
        a variable with ``min > max`` or a start outside its bounds.
    OSError
        The file cannot be read.
    """
    _check_kind(kind)
    base = default_path(kind)
    values = _parse(kind, _read_toml(base), str(base), require_all=True)
    sources = [str(base)]
    if path is not None:
        user = _parse(kind, _read_toml(Path(path)), str(path), require_all=False)
        for section, entries in user.items():
            for key, val in entries.items():
                if section == "variables":
                    values[section][key].update(val)
                    _check_variable(values[section][key], f"variables.{key}", str(path))
                else:
                    values[section][key] = val
        sources.append(str(path))
    spec = Spec(kind, values, sources)
    check_physical(spec)
    return spec


def spec_from_mapping(kind: str, data: Mapping[str, Any], base: Spec | None = None) -> Spec:
    """Build a `Spec` from an in-memory mapping in the TOML layout (overrides the defaults or ``base``)."""
    spec = copy.deepcopy(base) if base is not None else load_spec(kind)
    user = _parse(kind, dict(data), "<mapping>", require_all=False)
    for section, entries in user.items():
        for key, val in entries.items():
            if section == "variables":
                spec.values[section][key].update(val)
                _check_variable(spec.values[section][key], f"variables.{key}", "<mapping>")
            else:
                spec.values[section][key] = val
    check_physical(spec)
    return spec


def parse_quantity(text: Any, dimension: str, where: str) -> float:
    """Convert ``"7 deg"`` (or a bare number, SI) of ``dimension`` to SI.

    ``where`` names the file and key for the error message.
    """
    allowed = UNITS[dimension]
    if isinstance(text, bool):
        raise InputError(f"{where} = {text!r} is not a quantity; write a number with a unit, e.g. "
                         f"\"1 {next(iter(allowed))}\"")
    if isinstance(text, (int, float)):
        try:
            value, unit = float(text), ""
        except OverflowError:
            raise InputError(f"{where} = {str(text)[:20]}... is too large for a floating-point number") from None
    elif isinstance(text, str):
        m = _QUANTITY.match(text)
        if not m:
            raise InputError(f"{where} = {text!r} is not a quantity; write a number and a unit, e.g. "
                             f"\"1 {next(iter(allowed))}\"")
        value, unit = float(m.group(1)), m.group(2)
    else:
        raise InputError(f"{where} = {text!r} is not a quantity; write a number and a unit as a string")
    if unit and unit not in allowed:
        raise InputError(f"{where} = {text!r}: unknown unit {unit!r} for a {dimension.replace('_', ' ')}; "
                         f"allowed {', '.join(allowed)}")
    factor = allowed[unit] if unit else 1.0
    out = value * factor
    if not math.isfinite(out):
        raise InputError(f"{where} = {text!r} is not finite")
    return out


# ---------------------------------------------------------------------------------
def _check_kind(kind: str) -> None:
    if kind not in SCHEMAS:
        raise InputError(f"specification kind {kind!r} is unknown; choose one of {', '.join(SCHEMAS)}")


def _read_toml(path: Path) -> dict:
    with open(path, "rb") as fh:
        data = fh.read()
    try:
        return tomllib.loads(data.decode("utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: not a valid TOML file ({exc})") from None
    except RecursionError:
        raise InputError(f"{path}: nested too deeply to be a specification") from None


def _allowed(schema: dict, section: str | None = None) -> str:
    if section is None or section not in schema:
        return ", ".join(f"[{s}]" for s in schema)
    return ", ".join(schema[section])


def _parse(kind: str, data: dict, source: str, require_all: bool) -> dict[str, dict[str, Any]]:
    schema = SCHEMAS[kind]
    out: dict[str, dict[str, Any]] = {s: {} for s in schema}
    for section, entries in data.items():
        if section not in schema:
            raise InputError(f"{source}: unknown section [{section}]; allowed sections {_allowed(schema)}")
        if not isinstance(entries, dict):
            raise InputError(f"{source}: {section} must be a table [{section}] of keys, got {entries!r}")
        for key, raw in entries.items():
            if key not in schema[section]:
                raise InputError(f"{source}: unknown key {section}.{key}; allowed keys in [{section}]: "
                                 f"{_allowed(schema, section)}")
            dim = schema[section][key]
            where = f"{source}: {section}.{key}"
            if section == "variables":
                if not isinstance(raw, dict):
                    raise InputError(f"{where} must be a table {{min = ..., max = ..., start = ...}}, got {raw!r}")
                entry = {}
                for f, val in raw.items():
                    if f not in _VARIABLE_FIELDS:
                        raise InputError(f"{where}: unknown field {f!r}; allowed {', '.join(_VARIABLE_FIELDS)}")
                    entry[f] = parse_quantity(val, dim, f"{where}.{f}")
                if require_all:
                    _check_variable(entry, f"{section}.{key}", source)
                out[section][key] = entry
            elif isinstance(raw, list) and (kind, section, key) in LIST_KEYS:
                if not raw:
                    raise InputError(f"{where} is an empty list; give at least one value")
                out[section][key] = [parse_quantity(r, dim, f"{where}[{i}]") for i, r in enumerate(raw)]
            else:
                out[section][key] = parse_quantity(raw, dim, where)
    if require_all:
        for section, keys in schema.items():
            missing = [k for k in keys if k not in out[section]]
            if missing:
                raise InputError(f"{source}: missing {', '.join(section + '.' + k for k in missing)}")
    return out


def _check_variable(entry: dict, name: str, source: str) -> None:
    missing = [f for f in _VARIABLE_FIELDS if f not in entry]
    if missing:
        raise InputError(f"{source}: {name} lacks {', '.join(missing)}")
    lo, hi, x0 = entry["min"], entry["max"], entry["start"]
    if not 0 < lo < hi:
        raise InputError(f"{source}: {name} has min = {lo:g}, max = {hi:g} (SI); it needs 0 < min < max")
    if not lo <= x0 <= hi:
        raise InputError(f"{source}: {name}.start = {x0:g} lies outside [{lo:g}, {hi:g}] (SI)")
