"""Design -> device: the six devices from their specifications, and back from a design file.

`design_device` turns a specification (`design.specs`) into a design record:
the micromanipulator and the micropump by gradient-based optimisation
(IPOPT, `design.optimize`), the microgripper by sizing its gap and strip
width to a force band (`design.microgripper.design_for_band`), the stepper
motor, the finger joint and the surgical tool by evaluating the specified
mechanism against its requirements. Every record has the same layout
(the JSON of ``ipmc design DEVICE --out``):

* ``device``: the device kind;
* ``feasible``: every requirement met (bool);
* ``variables``: name -> ``{"value", "unit", "lower", "upper"}`` (SI; for
  an evaluated design ``lower == upper == value``: nothing was optimised);
* ``requirements``: name -> ``{"value", "bound", "kind", "unit", "met"}``;
* ``performance``: further figures (SI);
* ``sampled_device``: what rebuilds the designed device as a
  `design.device.SampledDevice` (`device_from_design`): strip size and
  segments, mechanism constants, all SI;
* ``spec``: the specification's sources and SI values.

`device_from_design` reads such a record back, so ``ipmc tune CASE --design
FILE`` tunes exactly the designed device. The shipped default designs
(`default_design`, ``design/spec_files/<kind>.design.json``) are these
records for the shipped specifications.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from ipmc_opt.errors import InputError
from ipmc_opt.fileio import read_json_object
from ipmc_opt.api import renamed_keywords
from ipmc_opt.geometry import Geometry
from ipmc_opt.units import human

from .specs import Spec, load_spec
from .strip import StripActuator

__all__ = ["DEVICES", "design_device", "device_from_design", "default_design", "default_design_path",
           "read_design", "summary_lines"]

#: Device kinds of ``ipmc design`` (spec kinds of the same names).
DEVICES = ("stepper", "finger", "pump", "gripper", "manipulator", "surgical")


def _variable(value: float, unit: str, lower: float | None = None, upper: float | None = None) -> dict:
    v = float(value)
    return {"value": v, "unit": unit, "lower": v if lower is None else float(lower),
            "upper": v if upper is None else float(upper)}


def _requirement(value: float, bound: float, kind: str, unit: str) -> dict:
    met = value >= bound * (1 - 1e-9) if kind == "min" else value <= bound * (1 + 1e-9)
    return {"value": float(value), "bound": float(bound), "kind": kind, "unit": unit, "met": bool(met)}


def _strip_section(spec: Spec, length: float, width: float, thickness: float) -> dict:
    return {"length": float(length), "width": float(width), "thickness": float(thickness),
            "segments": int(spec["strip"]["segments"])}


def _strip(section: dict, n_segments: int | None = None) -> StripActuator:
    geo = Geometry(length=section["length"], width=section["width"], thickness=section["thickness"])
    return StripActuator(geo, n_segments=int(n_segments if n_segments is not None else section["segments"]))


@renamed_keywords(seed="random_state")
def design_device(kind: str, spec: Spec | None = None, *, derivative_free: bool = False,
                  random_state: int | np.random.Generator = 0,
                  strips: int | None = None, params: Any = None) -> tuple[dict, Any]:
    """Design the device ``kind`` from ``spec``.

    Parameters
    ----------
    kind : str
        One of `DEVICES`.
    spec : Spec, optional
        Its specification (default: the shipped one).
    derivative_free : bool, optional
        Optimised devices: also solve with differential evolution for comparison.
    random_state : int or numpy.random.Generator, optional
        Seed of the derivative-free search and the IPOPT restarts (``seed=`` is
        its deprecated alias).
    strips : int, optional
        Stepper only: number of strips (overrides ``mechanism.n_strips``).
    params : Parameters, optional
        Optimised devices only: the strip material to design for (default: the reference strip).

    Returns
    -------
    record : dict
        The design record (module docstring), JSON-ready.
    result : object
        The native result (`DesignResult`, `GripperDesign`, `StepperFigures`,
        ...) for printing and plotting.
    """
    if kind not in DEVICES:
        raise InputError(f"unknown device {kind!r}; choose one of {', '.join(DEVICES)}")
    spec = load_spec(kind) if spec is None else spec
    if spec.kind != kind:
        raise InputError(f"the specification is for a {spec.kind!r}, not a {kind!r}")
    if strips is not None and kind != "stepper":
        raise InputError("--strips applies to the stepper motor only")
    if params is not None and kind not in ("manipulator", "pump"):
        raise InputError("a strip material other than the reference (--yield) applies to the manipulator and the pump")
    extra = {} if params is None else {"params": params}
    record, native = _BUILDERS[kind](spec, derivative_free=derivative_free, seed=random_state, strips=strips, **extra)
    record = {"device": kind, **record, "spec": {"sources": [_source(p) for p in spec.sources],
                                                 "values": spec.to_dict()}}
    return _finite(record), native


def _source(path: str) -> str:
    # The shipped specifications are named by their place in the package, not this machine's path.
    p = Path(path).resolve()
    home = Path(__file__).resolve().parent
    return f"design/{p.relative_to(home).as_posix()}" if p.is_relative_to(home) else str(path)


# ---- optimised devices ------------------------------------------------------------------
def _optimised(spec: Spec, derivative_free: bool, seed: int, params: Any = None):
    if spec.kind == "manipulator":
        from .micromanipulator import Micromanipulator

        device = Micromanipulator(spec, params=params)
        return device.optimize(derivative_free=derivative_free, random_state=seed), device
    from .micropump import Micropump

    device = Micropump(spec, params=params)
    result = device.optimize(derivative_free=derivative_free, random_state=seed)
    if result.feasible:
        f_best, q_best = device.best_frequency(result.x)
        result.performance["best_frequency"] = f_best
        result.performance["flow_at_best_frequency"] = q_best
    return result, device


def _from_result(result, sampled: dict) -> dict:
    d = result.to_dict()
    reqs = {c["name"]: {"value": c["value"], "bound": c["bound"], "kind": c["kind"], "unit": c["unit"],
                        "met": c["value"] >= c["bound"] * (1 - 1e-6) if c["kind"] == "min"
                        else c["value"] <= c["bound"] * (1 + 1e-6)}
            for c in d["constraints"] if not c["name"].endswith(("_min", "_max"))}
    feasible = bool(result.feasible and result.converged)
    return {**d, "feasible": feasible, "method": "IPOPT (exact gradients)", "requirements": reqs,
            "sampled_device": sampled}


def _pump(spec: Spec, derivative_free: bool, seed: int, strips=None, params=None):
    result, device = _optimised(spec, derivative_free, seed, params)
    v = {k: val["value"] for k, val in result.variables.items()}
    sampled = {"strip": _strip_section(spec, v["strip_length"], v["strip_width"], spec["strip"]["thickness"]),
               "mechanism": {"membrane_radius": v["membrane_radius"], "membrane_thickness": v["membrane_thickness"],
                             "modulus": spec["membrane"]["modulus"], "poisson": spec["membrane"]["poisson"]},
               "drive": {"frequency": v["frequency"], "amplitude": v["amplitude"],
                         "voltage_max": spec["drive"]["voltage_max"]}}
    return _from_result(result, sampled), (result, device)


def _manipulator(spec: Spec, derivative_free: bool, seed: int, strips=None, params=None):
    result, device = _optimised(spec, derivative_free, seed, params)
    v = {k: val["value"] for k, val in result.variables.items()}
    sampled = {"strip": _strip_section(spec, v["strip_length"], v["strip_width"], v["strip_thickness"]),
               "mechanism": {"lever_arm": v["lever_arm"], "hinge_stiffness": spec["mechanism"]["hinge_stiffness"],
                             "tool_length": v["tool_length"]},
               "drive": {"voltage_max": spec["drive"]["voltage_max"]},
               "requirements": {"range": spec["requirements"]["range"]}}
    return _from_result(result, sampled), (result, device)


# ---- sized / evaluated devices ------------------------------------------------------------
def _gripper(spec: Spec, derivative_free=False, seed=0, strips=None):
    from .microgripper import design_for_band

    s, d, r, w = spec["strip"], spec["drive"], spec["requirements"], spec["variables"]["strip_width"]
    strip = _strip({"length": s["length"], "width": w["start"], "thickness": s["thickness"],
                    "segments": s["segments"]})
    gripper, des = design_for_band(strip, (r["force_min"], r["force_max"]), (d["voltage_min"], d["voltage_max"]),
                                   (r["size_min"], r["size_max"]), margin=r["margin"], vary="width")
    in_box = w["min"] <= des.width <= w["max"]
    reqs = {"min_grip_force": _requirement(des.min_force, r["force_min"], "min", "N"),
            "max_grip_force": _requirement(des.max_force, r["force_max"], "max", "N"),
            "gap_clears_largest_object": _requirement(des.gap, r["size_max"], "min", "m")}
    record = {
        "method": "sizing to the force band (Newton on the exact CasADi chain)",
        "feasible": bool(des.feasible and in_box and all(q["met"] for q in reqs.values())),
        "message": des.message if in_box else f"strip width {des.width:.4g} m lies outside "
                                               f"[{w['min']:.4g}, {w['max']:.4g}] m",
        "variables": {"strip_width": _variable(des.width, "m", w["min"], w["max"]),
                      "gap": _variable(des.gap, "m", r["size_max"], math.inf)},
        "requirements": reqs,
        "performance": {"k_b": des.k_b, "corner_forces": des.corner_forces, "newton_residual": des.newton_residual},
        "sampled_device": {"strip": _strip_section(spec, s["length"], des.width, s["thickness"]),
                           "mechanism": {"gap": des.gap, "object_size": r["size_min"]}},
    }
    return record, des


def _finger(spec: Spec, derivative_free=False, seed=0, strips=None):
    from .finger_joint import FINGER_FIELDS, FingerJoint

    s, m, r = spec["strip"], spec["mechanism"], spec["requirements"]
    joint = FingerJoint(_strip(s), **{k: m[k] for k in FINGER_FIELDS})
    vmax = spec["drive"]["voltage_max"]
    eq = joint.equilibrium(np.array([0.5 * vmax, vmax]))
    grip = float(joint.fingertip_blocked_force(vmax, 0.0))
    reqs = {"range": _requirement(eq.angle[-1], r["range"], "min", "rad"),
            "grip_force": _requirement(grip, r["grip_force"], "min", "N")}
    record = {
        "method": "evaluation of the specified joint (no optimisation)",
        "feasible": all(q["met"] for q in reqs.values()),
        "variables": {k: _variable(m[k], u) for k, u in zip(FINGER_FIELDS, ("m", "N*m/rad", "N*m*s/rad", "kg*m^2",
                                                                             "m", "N"))},
        "requirements": reqs,
        "performance": {"angle_at_half_voltage": float(eq.angle[0]), "gain_at_half_voltage": float(eq.gain[0]),
                        "gain_at_voltage_max": float(eq.gain[-1]), "natural_frequency": joint.natural_frequency,
                        "units": {"angle_at_half_voltage": "rad", "gain_at_half_voltage": "rad/V",
                                  "gain_at_voltage_max": "rad/V", "natural_frequency": "rad/s"}},
        "sampled_device": {"strip": dict(s, segments=int(s["segments"])), "mechanism": {k: m[k] for k in FINGER_FIELDS}},
    }
    return record, eq


def _stepper(spec: Spec, derivative_free=False, seed=0, strips=None):
    from .stepper_motor import StepperMotor

    s, m, d, r = spec["strip"], spec["mechanism"], spec["drive"], spec["requirements"]
    n_a = int(m["n_strips"]) if strips is None else int(strips)
    if n_a < 1 or n_a != (m["n_strips"] if strips is None else strips):
        raise InputError(f"n_strips = {n_a!r} must be an integer >= 1")
    mech = dict(m, n_strips=n_a, n_teeth=int(m["n_teeth"]))
    motor = StepperMotor(_strip(s), retract_voltage=d["retract_voltage"], **{k: mech[k] for k in (
        "n_strips", "n_teeth", "wheel_radius", "inertia", "damping", "load_torque", "pawl_stiffness", "overtravel")})
    fig = motor.figures(d["voltage"])
    # Peak supply currents from stepping at 80 % of the charging-limited rate, four steps per strip.
    rate = 0.8 * fig.max_step_rate if fig.max_step_rate > 0 else 0.5
    dt = 2e-3
    t = np.arange(0.0, 4 * n_a / rate, dt)
    run = motor.simulate(t, motor.voltage_sequence(t, rate, d["voltage"]))
    reqs = {"step_angle": _requirement(fig.step_angle, r["step_angle"], "max", "rad"),
            "running_torque": _requirement(fig.running_torque, r["running_torque"], "min", "N*m"),
            "step_rate": _requirement(fig.max_step_rate, r["step_rate"], "min", "Hz")}
    record = {
        "method": "evaluation of the specified motor (no optimisation)",
        "feasible": all(q["met"] for q in reqs.values()),
        "variables": {"n_strips": _variable(n_a, "1"), "n_teeth": _variable(mech["n_teeth"], "1"),
                      "wheel_radius": _variable(m["wheel_radius"], "m"),
                      "pawl_stiffness": _variable(m["pawl_stiffness"], "N/m")},
        "requirements": reqs,
        "performance": {**fig.to_dict(), "run_step_rate": rate, "run_steps": float(run.steps[-1]),
                        "peak_strip_current": run.peak_strip_current.tolist(),
                        "peak_supply_current": run.peak_supply_current,
                        "units": {"step_angle": "rad", "stroke": "m", "y_free": "m", "k_eff": "N/m",
                                  "stall_torque": "N*m", "running_torque": "N*m", "charge_time": "s",
                                  "release_time": "s", "max_step_rate": "steps/s", "run_step_rate": "steps/s",
                                  "peak_strip_current": "A", "peak_supply_current": "A"}},
        "sampled_device": {"strip": dict(s, segments=int(s["segments"])),
                           "mechanism": {k: mech[k] for k in ("n_strips", "n_teeth", "wheel_radius", "inertia",
                                                               "damping", "load_torque", "pawl_stiffness",
                                                               "overtravel")}},
    }
    return record, (fig, run)


def _surgical(spec: Spec, derivative_free=False, seed=0, strips=None):
    from .surgical_tool import TISSUE_FIELDS, SurgicalTool, Tissue

    s, tool_s, r = spec["strip"], spec["tool"], spec["requirements"]
    tool = SurgicalTool(_strip(s), tissue=Tissue.default(spec), gap=tool_s["gap"], blade_mass=tool_s["blade_mass"])
    forces = np.linspace(0.25, 1.0, 4) * r["force_max"]
    volts = tool.voltage_for_force(forces)
    depth = tool.tissue.depth_at_force(forces)
    reqs = {"voltage_at_force_max": _requirement(abs(volts[-1]), 3.0, "max", "V"),
            "depth_at_force_max": _requirement(depth[-1], r["depth"], "min", "m")}
    record = {
        "method": "evaluation of the specified tool on the specified (illustrative) tissue (no optimisation)",
        "feasible": all(q["met"] for q in reqs.values()),
        "variables": {"gap": _variable(tool_s["gap"], "m"), "blade_mass": _variable(tool_s["blade_mass"], "kg")},
        "requirements": reqs,
        "performance": {"force": forces.tolist(), "voltage": volts.tolist(), "depth": depth.tolist(),
                        "cut_depth": tool.tissue.cut_depth_at_force(forces).tolist(),
                        "static_gain": tool.static_gain(forces).tolist(),
                        "units": {"force": "N", "voltage": "V", "depth": "m", "cut_depth": "m", "static_gain": "N/V"}},
        "sampled_device": {"strip": dict(s, segments=int(s["segments"])),
                           "tissue": {k: spec["tissue"][k] for k in TISSUE_FIELDS},
                           "mechanism": {"gap": tool_s["gap"], "blade_mass": tool_s["blade_mass"]}},
    }
    return record, tool


_BUILDERS = {"pump": _pump, "manipulator": _manipulator, "gripper": _gripper, "finger": _finger,
             "stepper": _stepper, "surgical": _surgical}


def _finite(v):
    # Strict JSON: infinities (an unbounded variable, a never-reached time) become None. A NaN is a
    # failed evaluation, not "no value": it stays, so the strict writer refuses the record (exit 1).
    if isinstance(v, dict):
        return {str(k): _finite(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_finite(x) for x in v]
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (int, np.integer)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        return None if math.isinf(v) else float(v)
    if isinstance(v, np.ndarray):
        return _finite(v.tolist())
    return v


# ---- design file -> device ----------------------------------------------------------------
def default_design_path(kind: str) -> Path:
    """Path of the shipped default design of ``kind`` (``design/spec_files/<kind>.design.json``)."""
    if kind not in DEVICES:
        raise InputError(f"unknown device {kind!r}; choose one of {', '.join(DEVICES)}")
    return Path(__file__).with_name("spec_files") / f"{kind}.design.json"


def read_design(path: str | Path) -> dict:
    """Read a design record written by ``ipmc design`` (checked for the keys the tuning needs).

    Parameters
    ----------
    path : str or Path

    Returns
    -------
    dict
    """
    data = read_json_object(path, "design file of `ipmc design`")
    if "device" not in data or "sampled_device" not in data:
        raise InputError(f"{path}: not a design file of `ipmc design` (it needs 'device' and 'sampled_device'); "
                         "write one with `ipmc design DEVICE --out FILE`")
    if not data.get("feasible", False):
        raise InputError(f"{path}: the design is not feasible (see its 'requirements'); tune a feasible design")
    return data


def default_design(kind: str) -> dict:
    """The shipped default design record of ``kind`` (the design of the shipped specification)."""
    return read_design(default_design_path(kind))


def device_from_design(data: dict, kind: str | None = None, n_segments: int | None = None, **options):
    """Rebuild the designed device of a design record as a `design.device.SampledDevice`.

    Parameters
    ----------
    data : dict
        A design record (`design_device`, `read_design`).
    kind : str, optional
        Expected device kind; a record of another device raises `InputError`.
    n_segments : int, optional
        Strip segments of the sampled device (default: the design's; tuning
        uses fewer for speed).
    **options
        Device options (manipulator: ``axes``).

    Returns
    -------
    design.device.SampledDevice
    """
    got = data.get("device")
    if kind is not None and got != kind:
        raise InputError(f"the design file is for a {got!r} but this needs a {kind!r}; design one with "
                         f"`ipmc design {kind} --out FILE`")
    sd = data["sampled_device"]
    try:
        strip = _strip(sd["strip"], n_segments)
        m = sd["mechanism"]
        if got == "pump":
            from .micropump import PumpDevice

            return PumpDevice(strip, m["membrane_radius"], m["membrane_thickness"], m["modulus"], m["poisson"])
        if got == "manipulator":
            from .micromanipulator import ManipulatorAxes

            return ManipulatorAxes(strip, m["lever_arm"], m["hinge_stiffness"], m["tool_length"],
                                   axes=options.get("axes", 2))
        if got == "gripper":
            from .microgripper import Microgripper

            return Microgripper(strip, m["gap"], object_size=m["object_size"])
        if got == "finger":
            from .finger_joint import FingerJoint

            return FingerJoint(strip, **m)
        if got == "stepper":
            from .stepper_motor import StepperMotor

            return StepperMotor(strip, **{**m, "n_strips": int(m["n_strips"]), "n_teeth": int(m["n_teeth"])})
        if got == "surgical":
            from .surgical_tool import SurgicalTool, Tissue

            return SurgicalTool(strip, tissue=Tissue(**sd["tissue"]), gap=m["gap"], blade_mass=m["blade_mass"])
    except (KeyError, TypeError) as exc:
        raise InputError(f"design file: 'sampled_device' lacks {exc} for a {got!r}; rewrite it with "
                         f"`ipmc design {got} --out FILE`") from None
    raise InputError(f"design file: unknown device {got!r}; choose one of {', '.join(DEVICES)}")


# ---- report -------------------------------------------------------------------------------
def summary_lines(record: dict) -> list[str]:
    """Printed summary of a design record (human units; the file keeps SI).

    Parameters
    ----------
    record : dict

    Returns
    -------
    list of str
    """
    lines = [f"[[{record['device']} design: {'FEASIBLE' if record['feasible'] else 'INFEASIBLE'}]] "
             f"({record.get('method', '')})", "[[variables]]"]
    for k, v in record["variables"].items():
        rng = "" if v["lower"] == v["upper"] else f"  (bounds {human(v['lower'], v['unit'])} .. {human(v['upper'], v['unit'])})"
        lines.append(f"  {k:<22} {human(v['value'], v['unit'])}{rng}")
    lines.append("[[requirements]]")
    for k, q in record.get("requirements", {}).items():
        rel = ">=" if q["kind"] == "min" else "<="
        lines.append(f"  {k:<26} {human(q['value'], q['unit'])} {rel} {human(q['bound'], q['unit'])}  "
                     f"{'ok' if q['met'] else 'NOT MET'}")
    perf = record.get("performance", {})
    if record["device"] == "stepper":
        lines.append(f"  peak supply current {human(perf['peak_supply_current'], 'A')} (total drawn); per strip "
                     + ", ".join(human(i, "A") for i in perf["peak_strip_current"]))
    return lines
