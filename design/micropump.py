"""IPMC diaphragm micropump for drug delivery (docs/devices.md c).

Mechanism (lumped, documented choices; all SI):

* The strip (contact at its tip) pushes the centre of a clamped circular
  membrane of radius a, thickness t_m, modulus E_m, Poisson ratio nu:
  ``D = E_m t_m^3 / (12 (1 - nu^2))``, centre-load stiffness ``k_m = 16 pi D / a^2``.
  Through the strip's force-displacement law the centre moves
  ``w = (k_b y_free - p A_e) / (k_b + k_m)`` where p is the chamber pressure
  and ``A_e = pi a^2 / 4`` the membrane's effective area (by reciprocity the
  same factor as the swept volume ``dV = pi a^2 w / 4``).
* Drive ``V_a sin(2 pi f t)``. The strip's blocked-force amplitude at f is
  the DC blocked force of the nonlinear steady state at V_a times the
  relative gain ``|H(j 2 pi f)| / H(0)`` of the linearised strip
  (`ipmc_opt.linear`): the charging time constant and the electrode
  resistance make it fall with f, back-relaxation makes it *rise* above
  1 / (2 pi tau). (A describing-function approximation; the re-simulation
  with `IPMCModel.simulate` checks it.) The stroke (peak to peak) is
  ``w_0 = 2 F_amp / (k_b + k_m)`` and the swept volume ``dV = pi a^2 w_0 / 4``.
* Two passive check valves (cracking pressure p_c, flow resistance R_v) to
  an outlet at back pressure P. Before the outlet opens the chamber must be
  pressurised from -p_c (inlet open) to P + p_c; that volume is lost to the
  chamber compliance ``C = A_e^2 / (k_b + k_m) + C_f`` (the strip-membrane
  spring seen by the fluid, plus the fluid/tubing compliance C_f). The mean
  valve pressure drop during each half stroke, ``R_v 2 Q``, adds to it, so
  ``Q = f dV eta`` with the volumetric efficiency
  ``eta = (1 - C (P + 2 p_c) / dV) / (1 + 4 f C R_v)``: it falls with back
  pressure, chamber compliance and (through the valve time constant C R_v)
  frequency. Shut-off pressure ``dV / C - 2 p_c``.
* Validity limits, used as constraints: centre deflection amplitude below
  ``max_deflection_ratio * t_m`` (small-deflection plate law) and drive
  frequency below ``bandwidth_ratio`` times the loaded first mode
  ``sqrt((k_b + k_m) / m_e) / 2 pi`` (quasi-static coupling; m_e = 33/140 of
  the strip mass).

The design problem (`Micropump.design_problem`) maximises the net flow at the
target back pressure over the membrane radius and thickness, the strip length
and width, the drive frequency and the drive amplitude (bounded by the
voltage limit): the optimal frequency is the flow-maximising frequency.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Mapping

import casadi as ca
import numpy as np

from ipmc_opt.api import renamed_keywords
from ipmc_opt.dae import DAE_OUTPUTS
from ipmc_opt.errors import InputError
from ipmc_opt.geometry import Geometry
from ipmc_opt.linear import linear_system_function
from ipmc_opt.model import IPMCModel, as_parameter_vector
from ipmc_opt.parameters import PARAM_NAMES, Parameters

from .device import SampledDevice
from .specs import Spec, load_spec
from .strip import StripActuator, static_function

__all__ = ["VARIABLES", "VARIABLE_UNITS", "CONSTANTS", "STRIP_QUANTITIES", "PERFORMANCE", "PERFORMANCE_UNITS",
           "TIP_MASS_FRACTION", "membrane_stiffness", "swept_volume", "relative_gain_function", "mechanism_function",
           "strip_function", "performance_function", "PumpDesign", "PumpPerformance", "TrackingResult", "Micropump",
           "plot_design", "PumpDevice"]

#: Design variables, in the order of the design vector.
VARIABLES = ("membrane_radius", "membrane_thickness", "strip_length", "strip_width", "frequency", "amplitude")
#: Units of the design variables.
VARIABLE_UNITS = {"membrane_radius": "m", "membrane_thickness": "m", "strip_length": "m", "strip_width": "m",
                  "frequency": "Hz", "amplitude": "V"}
#: Fixed constants passed to the graphs, in order (from the spec).
CONSTANTS = ("thickness", "modulus", "poisson", "back_pressure", "cracking_pressure", "valve_resistance",
             "chamber_compliance", "force_correction")
#: Strip quantities the pump needs (from the statics + linear model, or from a simulation).
STRIP_QUANTITIES = ("force_amplitude", "k_b")
#: Named outputs of the performance function.
PERFORMANCE = ("flow", "efficiency", "swept_volume", "stroke", "deflection_ratio", "bandwidth_ratio",
               "loaded_frequency", "membrane_stiffness", "shutoff_pressure", "envelope_diameter", "force_amplitude")
#: Units of the performance outputs.
PERFORMANCE_UNITS = {"flow": "m^3/s", "efficiency": "1", "swept_volume": "m^3", "stroke": "m",
                     "deflection_ratio": "1", "bandwidth_ratio": "1", "loaded_frequency": "Hz",
                     "membrane_stiffness": "N/m", "shutoff_pressure": "Pa", "envelope_diameter": "m",
                     "force_amplitude": "N"}
#: Rayleigh effective mass of a cantilever at its tip, as a fraction of its mass.
TIP_MASS_FRACTION = 33.0 / 140.0
_BLOCKED = DAE_OUTPUTS.index("blocked_force")


def membrane_stiffness(modulus, thickness, radius, poisson):
    """Centre-load stiffness of a clamped circular plate, ``16 pi D / a^2`` [N/m] (numbers or symbols)."""
    D = modulus * thickness**3 / (12 * (1 - poisson**2))
    return 16 * np.pi * D / radius**2


def swept_volume(radius, stroke):
    """Volume swept by a centre stroke ``w_0`` of a clamped membrane, ``pi a^2 w_0 / 4`` [m^3]."""
    return np.pi * radius**2 * stroke / 4


@lru_cache(maxsize=None)
def relative_gain_function(n: int) -> ca.Function:
    """CasADi Function ``(p, g, omega) -> (gain, phase, dc)`` of the strip's blocked force.

    ``gain = |H(j omega)| / |H(0)|`` and ``phase = arg H(j omega)`` [rad]
    of the linearised strip (about 0 V) from voltage to blocked force, ``dc =
    H(0)`` [N/V]. The complex solve is written as a real system of twice the
    size, so the whole thing is differentiable (MX).
    """
    p = ca.MX.sym("p", len(PARAM_NAMES))
    g = ca.MX.sym("g", 5)
    w = ca.MX.sym("omega")
    A, B, C, D = linear_system_function(n)(p, g, 0)
    c, d = C[_BLOCKED, :], D[_BLOCKED, 0]
    nx = 2 * n + 8
    eye = ca.MX.eye(nx)
    M = ca.vertcat(ca.horzcat(-A, -w * eye), ca.horzcat(w * eye, -A))
    xs = ca.solve(M, ca.vertcat(B, ca.MX.zeros(nx, 1)))
    re = ca.mtimes(c, xs[:nx]) + d
    im = ca.mtimes(c, xs[nx:])
    dc = d - ca.mtimes(c, ca.solve(A, B))
    return ca.Function("strip_relative_gain", [p, g, w], [ca.sqrt(re**2 + im**2) / ca.fabs(dc), ca.atan2(im, re), dc],
                       ["p", "g", "omega"], ["gain", "phase", "dc"])


@lru_cache(maxsize=None)
def mechanism_function() -> ca.Function:
    """CasADi Function ``(x[6], s[2], p[13], c[7]) -> PERFORMANCE`` of the pump.

    ``s`` = (blocked-force amplitude at the drive frequency [N], strip tip
    stiffness [N/m]); shared by the design chain and the verification.
    """
    x = ca.SX.sym("x", len(VARIABLES))
    s = ca.SX.sym("s", len(STRIP_QUANTITIES))
    p = ca.SX.sym("p", len(PARAM_NAMES))
    c = ca.SX.sym("c", len(CONSTANTS))
    a, t_m, L, W, f, _ = (x[i] for i in range(len(VARIABLES)))
    F_amp, k_b = s[0], s[1]
    H, E_m, nu, P, p_c, R_v, C_f, _ = (c[i] for i in range(len(CONSTANTS)))
    k_m = membrane_stiffness(E_m, t_m, a, nu)
    A_e = np.pi * a**2 / 4
    w_a = F_amp / (k_b + k_m)
    stroke = 2 * w_a
    dV = swept_volume(a, stroke)
    C = A_e**2 / (k_b + k_m) + C_f
    eta = (1 - C * (P + 2 * p_c) / dV) / (1 + 4 * f * C * R_v)
    m_e = TIP_MASS_FRACTION * p[PARAM_NAMES.index("rho_m")] * W * H * L
    f_n = ca.sqrt((k_b + k_m) / m_e) / (2 * np.pi)
    out = {"flow": f * dV * eta, "efficiency": eta, "swept_volume": dV, "stroke": stroke,
           "deflection_ratio": w_a / t_m, "bandwidth_ratio": f / f_n, "loaded_frequency": f_n,
           "membrane_stiffness": k_m, "shutoff_pressure": dV / C - 2 * p_c, "envelope_diameter": 2 * a,
           "force_amplitude": F_amp}
    return ca.Function("pump_mechanism", [x, s, p, c], [out[k] for k in PERFORMANCE], ["x", "s", "p", "c"],
                       list(PERFORMANCE))


@lru_cache(maxsize=None)
def strip_function(n: int) -> ca.Function:
    """CasADi Function ``(x[6], p, c) -> s[2]``: blocked-force amplitude and tip stiffness from the model."""
    x = ca.MX.sym("x", len(VARIABLES))
    p = ca.MX.sym("p", len(PARAM_NAMES))
    c = ca.MX.sym("c", len(CONSTANTS))
    L, W, f, V_a = x[2], x[3], x[4], x[5]
    g = ca.vertcat(L, W, c[0], L, L)
    st = dict(zip(static_function(n).name_out(), static_function(n)(V_a, p, g)))
    gain = relative_gain_function(n)(p, g, 2 * np.pi * f)[0]
    # c[-1]: simulation-based correction factor of the describing-function amplitude (1 = none).
    return ca.Function("pump_strip", [x, p, c], [ca.vertcat(st["F_b"] * gain * c[-1], st["k_b"])], ["x", "p", "c"],
                       ["s"])


@lru_cache(maxsize=None)
def performance_function(n: int) -> ca.Function:
    """CasADi Function ``(x[6], p, c) -> PERFORMANCE``: voltage -> strip -> membrane -> flow, end to end (MX)."""
    x = ca.MX.sym("x", len(VARIABLES))
    p = ca.MX.sym("p", len(PARAM_NAMES))
    c = ca.MX.sym("c", len(CONSTANTS))
    out = mechanism_function()(x, strip_function(n)(x, p, c), p, c)
    return ca.Function("pump_performance", [x, p, c], list(out), ["x", "p", "c"], list(PERFORMANCE))


@dataclass
class PumpDesign:
    """A micropump design and its drive (SI).

    Attributes
    ----------
    membrane_radius, membrane_thickness : float
        Membrane radius a and thickness t_m [m].
    strip_length, strip_width : float
        Strip free length and width [m].
    frequency : float
        Drive frequency [Hz].
    amplitude : float
        Drive voltage amplitude [V].
    """

    membrane_radius: float
    membrane_thickness: float
    strip_length: float
    strip_width: float
    frequency: float
    amplitude: float

    def vector(self) -> np.ndarray:
        """Design vector in `VARIABLES` order."""
        return np.array([getattr(self, k) for k in VARIABLES], dtype=float)

    @classmethod
    def from_vector(cls, x) -> "PumpDesign":
        """Design from a vector in `VARIABLES` order."""
        x = np.asarray(x, dtype=float).ravel()
        if x.shape != (len(VARIABLES),) or not np.all(np.isfinite(x)) or np.any(x <= 0):
            raise InputError(f"a pump design needs {len(VARIABLES)} positive finite values {VARIABLES}, got {x!r}")
        return cls(*map(float, x))

    def to_dict(self) -> dict[str, float]:
        """Variables by name (SI)."""
        return dict(zip(VARIABLES, map(float, self.vector())))


@dataclass
class PumpPerformance:
    """Design figures of a micropump at its drive (SI).

    Attributes
    ----------
    flow : float
        Net flow at the back pressure [m^3/s].
    efficiency : float
        Volumetric efficiency eta.
    swept_volume, stroke : float
        Swept volume per cycle [m^3] and centre stroke (peak to peak) [m].
    deflection_ratio, bandwidth_ratio : float
        Centre deflection amplitude / t_m; drive frequency / loaded first mode.
    loaded_frequency : float
        First mode of strip + membrane [Hz].
    membrane_stiffness : float
        k_m [N/m].
    shutoff_pressure : float
        Back pressure at which the flow stops [Pa].
    envelope_diameter : float
        Membrane diameter [m].
    force_amplitude : float
        Strip blocked-force amplitude at the drive [N].
    """

    flow: float
    efficiency: float
    swept_volume: float
    stroke: float
    deflection_ratio: float
    bandwidth_ratio: float
    loaded_frequency: float
    membrane_stiffness: float
    shutoff_pressure: float
    envelope_diameter: float
    force_amplitude: float

    def to_dict(self) -> dict[str, float]:
        """Figures by name (SI)."""
        return {k: float(getattr(self, k)) for k in PERFORMANCE}

    def __str__(self) -> str:
        return "\n".join([
            "Micropump performance",
            f"  net flow           {self.flow * 1e9 * 60:.4g} uL/min (efficiency {100 * self.efficiency:.3g} %)",
            f"  swept volume       {self.swept_volume * 1e9:.4g} uL per cycle, stroke {self.stroke * 1e6:.4g} um",
            f"  shut-off pressure  {self.shutoff_pressure:.4g} Pa",
            f"  membrane           k_m = {self.membrane_stiffness:.4g} N/m, diameter {self.envelope_diameter * 1e3:.4g} mm,"
            f" deflection/thickness {self.deflection_ratio:.3g}",
            f"  loaded first mode  {self.loaded_frequency:.4g} Hz (drive/mode {self.bandwidth_ratio:.3g})",
            f"  strip force ampl.  {self.force_amplitude * 1e3:.4g} mN",
        ])


@dataclass
class TrackingResult:
    """Open-loop tracking of a sinusoidal diaphragm-displacement reference.

    Attributes
    ----------
    t, reference, displacement, voltage : ndarray
        Time [s], reference and simulated centre displacement [m], drive [V].
    frequency, amplitude : float
        Reference frequency [Hz] and amplitude [m].
    voltage_amplitude : float
        Drive amplitude the linear model asks for [V] (clipped to V_max).
    clipped : bool
        True if the reference needs more than the voltage limit.
    rms_error : float
        RMS tracking error over the last half of the record [m].
    """

    t: np.ndarray
    reference: np.ndarray
    displacement: np.ndarray
    voltage: np.ndarray
    frequency: float
    amplitude: float
    voltage_amplitude: float
    clipped: bool
    rms_error: float


class Micropump:
    """IPMC-driven diaphragm micropump with passive check valves.

    Parameters
    ----------
    spec : Spec, optional
        Specification (default: ``design/spec_files/pump.toml``).
    params : Parameters or mapping, optional
        Strip material (default: the reference strip).
    n_segments : int, optional
        Strip segments (default: the spec's ``strip.segments``).
    """

    kind = "pump"

    def __init__(self, spec: Spec | None = None, params: Parameters | Mapping[str, float] | None = None,
                 n_segments: int | None = None) -> None:
        self.spec = spec if spec is not None else load_spec("pump")
        if self.spec.kind != "pump":
            raise InputError(f"spec is a {self.spec.kind!r} specification; Micropump needs 'pump'")
        vmax = self.spec["drive"]["voltage_max"]
        amp = self.spec["variables"]["amplitude"]
        if amp["max"] > vmax * (1 + 1e-12):
            raise InputError(f"variables.amplitude.max = {amp['max']:g} V exceeds drive.voltage_max = {vmax:g} V")
        self.params = params if isinstance(params, Parameters) else Parameters.reference().replace(**dict(params or {}))
        self.n = int(n_segments if n_segments is not None else self.spec["strip"]["segments"])
        if self.n < 1:
            raise InputError(f"n_segments = {self.n} is out of range; it must be >= 1")
        #: Correction of the describing-function force amplitude (1 = none); `optimize` calibrates it.
        self.force_correction = 1.0
        #: ``{constraint name: margin}`` by which `design_problem` tightens each bound (constraint
        #: units; a yield-aware design, `design.yield_study.margin_design`); empty: the spec's bounds.
        self.constraint_margins: dict[str, float] = {}

    @property
    def p_vector(self) -> np.ndarray:
        """Parameter vector of the strip material."""
        return as_parameter_vector(self.params)

    @renamed_keywords(seed="random_state")
    def optimize(self, *, derivative_free: bool = False, max_corrections: int = 5, correction_tol: float = 1e-6,
                 random_state: int | np.random.Generator = 0):
        """Design the pump: IPOPT on `design_problem`, calibrated against re-simulation.

        The describing-function amplitude of the strip force is an
        approximation (the faradaic branch is nonlinear at a few volts). After
        each solve the optimum is re-simulated with `IPMCModel.simulate`; the
        ratio of simulated to modelled force amplitude becomes the
        ``force_correction`` of the next solve (warm-started), until it
        changes by less than ``correction_tol``. Evaluations and time of every
        round (and the IPOPT iterations) are summed into the result; the derivative-free comparison
        solves the final (calibrated) problem.

        Returns
        -------
        design.optimize.DesignResult
            With ``performance["force_correction"]`` and
            ``performance["correction_rounds"]``.
        """
        from .optimize import optimize, solve_derivative_free

        total_evals, total_seconds, total_iter, counts = 0, 0.0, 0, {}
        start = None
        result = None
        for round_ in range(1, int(max_corrections) + 1):
            problem = self.design_problem()
            if start is not None:
                for v, x0 in zip(problem.variables, start):
                    v.start = float(np.clip(x0, v.lower, v.upper))
            result = optimize(problem, verify=True)
            total_evals += result.evaluations
            total_seconds += result.seconds
            total_iter += max(result.iterations, 0)
            for k, v in result.evaluation_counts.items():
                counts[k] = counts.get(k, 0) + v
            if not result.feasible or result.verified is None:
                break
            ratio = result.verified.values["force_amplitude"] / result.performance["force_amplitude"]
            start = result.x
            if abs(ratio - 1) < correction_tol:
                break
            self.force_correction *= ratio
        result.evaluations, result.seconds, result.evaluation_counts = total_evals, total_seconds, counts
        result.iterations = total_iter
        result.performance["force_correction"] = float(self.force_correction)
        result.performance["correction_rounds"] = round_
        if derivative_free:
            result.derivative_free = solve_derivative_free(self.design_problem(), random_state=random_state)
        return result

    def constants(self, back_pressure: float | None = None, force_correction: float | None = None) -> np.ndarray:
        """Constant vector in `CONSTANTS` order (SI).

        ``back_pressure`` [Pa] overrides the spec's; ``force_correction``
        (default: this pump's `force_correction`, set by `optimize`) scales
        the describing-function force amplitude to match the simulation.
        """
        s, m, fl = self.spec["strip"], self.spec["membrane"], self.spec["fluid"]
        P = fl["back_pressure"] if back_pressure is None else float(back_pressure)
        k = self.force_correction if force_correction is None else float(force_correction)
        return np.array([s["thickness"], m["modulus"], m["poisson"], P, fl["cracking_pressure"],
                         fl["valve_resistance"], fl["chamber_compliance"], k], dtype=float)

    def strip_geometry(self, design: PumpDesign) -> Geometry:
        """Geometry of the drive strip of ``design`` (contact at the tip)."""
        return Geometry(length=design.strip_length, width=design.strip_width, thickness=self.spec["strip"]["thickness"])

    def performance(self, design: PumpDesign | np.ndarray, back_pressure: float | None = None) -> PumpPerformance:
        """Design figures at the design's drive (back pressure from the spec unless given) [SI]."""
        x = _as_design(design).vector()
        out = performance_function(self.n)(x, self.p_vector, self.constants(back_pressure))
        return PumpPerformance(*(float(v) for v in out))

    def flow_map(self, design: PumpDesign | np.ndarray, frequencies, back_pressures) -> np.ndarray:
        """Net flow [m^3/s] on a grid: rows ``frequencies`` [Hz], columns ``back_pressures`` [Pa]."""
        d = _as_design(design)
        f = np.atleast_1d(np.asarray(frequencies, dtype=float))
        P = np.atleast_1d(np.asarray(back_pressures, dtype=float))
        X = np.repeat(d.vector()[:, None], f.size, axis=1)
        X[VARIABLES.index("frequency")] = f
        fun = performance_function(self.n).map(f.size)
        out = np.empty((f.size, P.size))
        for j, Pj in enumerate(P):
            out[:, j] = np.asarray(fun(X, self.p_vector, self.constants(Pj))[0]).ravel()
        return out

    def best_frequency(self, design: PumpDesign | np.ndarray, back_pressure: float | None = None,
                       limits: bool = True) -> tuple[float, float]:
        """Flow-maximising drive frequency [Hz] of ``design`` and the flow there [m^3/s].

        Solved with IPOPT over the frequency alone within the spec's
        frequency bounds; with ``limits`` also keeping the deflection ratio,
        bandwidth ratio and efficiency within the spec (the design's own
        limits; without them the unconstrained flow peak).
        """
        d = _as_design(design)
        var = self.spec["variables"]["frequency"]
        req = self.spec["requirements"]
        z = ca.MX.sym("z")  # log-frequency
        X = ca.vertcat(*[ca.exp(z) if k == "frequency" else float(v) for k, v in d.to_dict().items()])
        out = dict(zip(PERFORMANCE, performance_function(self.n)(X, self.p_vector, self.constants(back_pressure))))
        q0 = abs(float(self.performance(d, back_pressure).flow)) or 1e-9
        g = ca.vertcat(out["deflection_ratio"], out["bandwidth_ratio"], -out["efficiency"])
        ub = [req["max_deflection_ratio"], req["bandwidth_ratio"], -req["min_efficiency"]] if limits else [np.inf] * 3
        solver = ca.nlpsol("pump_best_frequency", "ipopt", {"x": z, "f": -out["flow"] / q0, "g": g},
                           {"print_time": False, "ipopt": {"print_level": 0, "sb": "yes"}})
        res = solver(x0=np.log(d.frequency), lbx=np.log(var["min"]), ubx=np.log(var["max"]), lbg=-np.inf, ubg=ub)
        f_best = float(np.exp(float(res["x"])))
        return f_best, float(self.performance(PumpDesign(**{**d.to_dict(), "frequency": f_best}), back_pressure).flow)

    # ---- design problem -----------------------------------------------------------
    def design_problem(self):
        """The `design.optimize.DesignProblem`: maximise net flow at the target back pressure.

        Constraints: efficiency >= min_efficiency, deflection_ratio <=
        max_deflection_ratio, bandwidth_ratio <=, envelope_diameter <=; the
        drive amplitude is a variable bounded by the voltage limit.
        """
        from .optimize import ConstraintSpec, DesignProblem, Variable

        req = self.spec["requirements"]
        var = self.spec["variables"]
        variables = [Variable(k, VARIABLE_UNITS[k], var[k]["min"], var[k]["max"], var[k]["start"]) for k in VARIABLES]
        constraints = [
            ConstraintSpec("efficiency", "1", "min", req["min_efficiency"]),
            ConstraintSpec("deflection_ratio", "1", "max", req["max_deflection_ratio"]),
            ConstraintSpec("bandwidth_ratio", "1", "max", req["bandwidth_ratio"]),
            ConstraintSpec("envelope_diameter", "m", "max", req["envelope_diameter"]),
        ]
        for c in constraints:  # a margin tightens the bound: up for a minimum, down for a maximum
            m = float(self.constraint_margins.get(c.name, 0.0))
            c.bound = c.bound + m if c.kind == "min" else c.bound - m
        x = ca.MX.sym("x", len(VARIABLES))
        perf = dict(zip(PERFORMANCE, performance_function(self.n)(x, self.p_vector, self.constants())))
        fun = ca.Function("pump_design", [x], [perf["flow"], ca.vertcat(*(perf[c.name] for c in constraints))],
                          ["x"], ["objective", "constraints"])
        return DesignProblem(name="micropump", variables=variables, objective_name="flow", objective_unit="m^3/s",
                             sense="max", constraints=constraints, function=fun, verify=self.verify,
                             describe=lambda xv: self.performance(xv).to_dict(), expand=False)

    def constraint_sensitivities(self, design: PumpDesign | np.ndarray) -> np.ndarray:
        """Exact derivatives of the `design_problem` constraints with respect to the 13 strip parameters.

        Parameters
        ----------
        design : PumpDesign or array
            The design (variables in `VARIABLES` order, SI).

        Returns
        -------
        ndarray
            ``[m x 13]``: row i is d(constraint i) / d(parameter j) in SI
            units, constraints in `design_problem` order, parameters in
            ``PARAM_NAMES`` order (CasADi, through the same performance graph).
        """
        names = [c.name for c in self.design_problem().constraints]
        x = ca.MX.sym("x", len(VARIABLES))
        p = ca.MX.sym("p", len(PARAM_NAMES))
        perf = dict(zip(PERFORMANCE, performance_function(self.n)(x, p, self.constants())))
        g = ca.vertcat(*(perf[n] for n in names))
        jac = ca.Function("pump_constraints_dp", [x, p], [ca.jacobian(g, p)])
        return np.asarray(jac(_as_design(design).vector(), self.p_vector), dtype=float)

    # ---- simulation ------------------------------------------------------------------
    def simulate_drive(self, design: PumpDesign | np.ndarray, voltage_amplitude: float | None = None,
                       frequency: float | None = None, periods: int = 6, settle_taus: float = 12.0,
                       samples_per_period: int = 50):
        """Simulate the strip under the sinusoidal drive with `IPMCModel.simulate`.

        Starts from rest and runs ``settle_taus`` back-relaxation time
        constants plus ``periods`` periods. Returns ``(t, voltage,
        blocked_force)`` arrays (blocked force at the membrane contact [N]).
        """
        d = _as_design(design)
        f = d.frequency if frequency is None else float(frequency)
        V_a = d.amplitude if voltage_amplitude is None else float(voltage_amplitude)
        dt = 1.0 / (f * samples_per_period)
        n_settle = int(np.ceil(settle_taus * self.params["tau"] / dt / samples_per_period)) * samples_per_period
        t = dt * np.arange(n_settle + periods * samples_per_period)
        u = V_a * np.sin(2 * np.pi * f * t)
        res = IPMCModel(self.strip_geometry(d), n_segments=self.n).simulate(t, u, self.params)
        return t, u, res.blocked_force

    def simulated_strip(self, design: PumpDesign | np.ndarray) -> np.ndarray:
        """Strip quantities (`STRIP_QUANTITIES`) with the force amplitude from a dynamic simulation.

        The fundamental of the simulated blocked force over the last periods
        (least squares on sin, cos and an offset); k_b from the strip model.
        """
        d = _as_design(design)
        periods, spp = 6, 50
        t, _, F = self.simulate_drive(d, periods=periods, samples_per_period=spp)
        k = slice(t.size - periods * spp, t.size)
        w = 2 * np.pi * d.frequency
        basis = np.column_stack([np.sin(w * t[k]), np.cos(w * t[k]), np.ones(periods * spp)])
        coef, *_ = np.linalg.lstsq(basis, F[k], rcond=None)
        k_b = float(static_function(self.n)(0.0, self.p_vector, self.strip_geometry(d).vector())[1])
        return np.array([float(np.hypot(coef[0], coef[1])), k_b])

    def verify(self, design: PumpDesign | np.ndarray) -> dict[str, float]:
        """Performance figures of ``design`` with the strip force amplitude from simulation."""
        d = _as_design(design)
        out = mechanism_function()(d.vector(), self.simulated_strip(d), self.p_vector, self.constants())
        return {k: float(v) for k, v in zip(PERFORMANCE, out)}

    def track_reference(self, design: PumpDesign | np.ndarray, frequency: float, amplitude: float,
                        periods: int = 3, samples_per_period: int = 200) -> TrackingResult:
        """Open-loop tracking of the diaphragm-displacement reference ``amplitude sin(2 pi f t)``.

        The drive inverts the linearised strip at f (gain and phase lead)
        against the membrane (no chamber pressure, as in the book's tests),
        clipped to the voltage limit, and is simulated with
        `IPMCModel.simulate` from rest; the centre displacement is
        ``F_b(t) / (k_b + k_m)``.

        Parameters
        ----------
        design : PumpDesign or array_like
        frequency : float
            Reference frequency [Hz] (the book: 0.1 and 0.05 Hz).
        amplitude : float
            Reference amplitude [m] (the book: 100 and 300 um).
        periods : int
            Simulated periods.
        samples_per_period : int
            Sampling of the simulation.
        """
        d = _as_design(design)
        f = float(frequency)
        if not f > 0:
            raise InputError(f"frequency = {frequency!r} Hz; it must be > 0")
        g = self.strip_geometry(d).vector()
        gain, phase, dc = (float(v) for v in relative_gain_function(self.n)(self.p_vector, g, 2 * np.pi * f))
        k_b = float(static_function(self.n)(0.0, self.p_vector, g)[1])
        c = self.constants()
        k_m = float(membrane_stiffness(c[1], d.membrane_thickness, d.membrane_radius, c[2]))
        per_volt = gain * abs(dc) / (k_b + k_m)  # displacement amplitude per volt [m/V]
        V_a = float(amplitude) / per_volt
        vmax = self.spec["drive"]["voltage_max"]
        clipped = V_a > vmax
        V_a = min(V_a, vmax)
        dt = 1.0 / (f * samples_per_period)
        t = dt * np.arange(int(periods) * samples_per_period)
        u = V_a * np.sin(2 * np.pi * f * t - phase)
        F = IPMCModel(self.strip_geometry(d), n_segments=self.n).simulate(t, u, self.params).blocked_force
        w = F / (k_b + k_m)
        ref = float(amplitude) * np.sin(2 * np.pi * f * t)
        half = slice(t.size // 2, t.size)
        return TrackingResult(t=t, reference=ref, displacement=w, voltage=u, frequency=f, amplitude=float(amplitude),
                              voltage_amplitude=V_a, clipped=bool(clipped),
                              rms_error=float(np.sqrt(np.mean((w[half] - ref[half]) ** 2))))


def _as_design(design) -> PumpDesign:
    if isinstance(design, PumpDesign):
        return design
    return PumpDesign.from_vector(design)


def plot_design(device: Micropump, design: PumpDesign | np.ndarray, path=None):
    """Figure of a pump design: flow against frequency (several back pressures) and against back pressure.

    Saved atomically to ``path`` (PNG) when given; returns the matplotlib Figure.
    """
    # a Figure of its own (no pyplot, no backend switch): a notebook shows the returned figure inline
    from matplotlib.figure import Figure

    d = _as_design(design)
    P_t = device.spec["fluid"]["back_pressure"]
    var = device.spec["variables"]["frequency"]
    f = np.logspace(np.log10(var["min"]), np.log10(var["max"]), 60)
    pressures = np.array([0.0, 0.5 * P_t, P_t, 2 * P_t])
    Q = device.flow_map(d, f, pressures)
    shut = device.performance(d).shutoff_pressure
    P = np.linspace(0, max(shut, P_t) * 1.05, 40)
    Qp = device.flow_map(d, [d.frequency], P)[0]
    fig = Figure(figsize=(10, 4))
    ax1, ax2 = fig.subplots(1, 2)
    for j, Pj in enumerate(pressures):
        ax1.semilogx(f, Q[:, j] * 1e9 * 60, label=f"P = {Pj:g} Pa")
    ax1.axvline(d.frequency, ls="--", c="gray", label=f"design {d.frequency:.3g} Hz")
    ax1.set(xlabel="drive frequency [Hz]", ylabel="net flow [uL/min]", title=f"Flow at {d.amplitude:.3g} V amplitude")
    ax1.set_ylim(bottom=0)
    ax1.legend(fontsize=8)
    ax1.grid(True, alpha=0.3)
    ax2.plot(P, Qp * 1e9 * 60)
    ax2.axvline(P_t, ls="--", c="gray", label="target back pressure")
    ax2.set(xlabel="back pressure [Pa]", ylabel="net flow [uL/min]", title=f"Pump curve at {d.frequency:.3g} Hz")
    ax2.set_ylim(bottom=0)
    ax2.legend(fontsize=8)
    ax2.grid(True, alpha=0.3)
    fig.tight_layout()
    if path is not None:
        from ipmc_opt.fileio import save_figure_atomic

        save_figure_atomic(fig, path)
    return fig


# ---------------------------------------------------------------------------------
# The designed pump as a sampled device (design -> tune)
# ---------------------------------------------------------------------------------
class PumpDevice(SampledDevice):
    """A pump of given geometry as a sampled plant: the strip pushing the membrane centre.

    The membrane is quasi-static (its loaded mode is far above any drive or
    loop frequency: `Micropump.design_problem` bounds the drive to a fraction
    ``bandwidth_ratio`` of it), so the centre deflection is read from the
    strip state through the contact law ``w = y_free k_b / (k_b + k_m)``
    (`ipmc_opt.equations.contact_force`, open chamber, no back pressure: the
    book's test condition). ``y_free = F_b / k_b`` is the model's blocked
    force at the membrane contact.

    Parameters
    ----------
    strip : StripActuator
        The driving strip (contact at its force position).
    membrane_radius, membrane_thickness : float
        Membrane radius a and thickness t_m [m].
    modulus : float
        Membrane modulus E_m [Pa].
    poisson : float
        Membrane Poisson ratio [-].
    """

    outputs = ("deflection", "force", "current")
    output_units = ("m", "N", "A")

    def __init__(self, strip: StripActuator, membrane_radius: float, membrane_thickness: float, modulus: float,
                 poisson: float) -> None:
        from ipmc_opt.errors import check_positive, check_range

        if not isinstance(strip, StripActuator):
            raise InputError(f"strip must be a design.StripActuator, got {type(strip).__name__}")
        self.strip = strip
        self.membrane_radius = check_positive("membrane_radius", membrane_radius, "m")
        self.membrane_thickness = check_positive("membrane_thickness", membrane_thickness, "m")
        self.modulus = check_positive("modulus", modulus, "Pa")
        self.poisson = check_range("poisson", poisson, 0.0, 0.5, high_open=True)

    def __repr__(self) -> str:
        return (f"PumpDevice(membrane_radius={self.membrane_radius!r}, membrane_thickness={self.membrane_thickness!r}, "
                f"strip={self.strip!r})")

    @classmethod
    def from_design(cls, design: "PumpDesign", spec: Spec | None = None, params=None,
                    n_segments: int | None = None) -> "PumpDevice":
        """The device of a pump design (membrane and strip from ``design``, material from ``spec``).

        Parameters
        ----------
        design : PumpDesign
        spec : Spec, optional
            Pump specification (default: the shipped one).
        params : Parameters or mapping, optional
        n_segments : int, optional
            Strip segments (default: the spec's).

        Returns
        -------
        PumpDevice
        """
        spec = load_spec("pump") if spec is None else spec
        n = int(n_segments if n_segments is not None else spec["strip"]["segments"])
        geo = Geometry(length=design.strip_length, width=design.strip_width, thickness=spec["strip"]["thickness"])
        return cls(StripActuator(geo, params, n), design.membrane_radius, design.membrane_thickness,
                   spec["membrane"]["modulus"], spec["membrane"]["poisson"])

    @property
    def membrane_stiffness(self) -> float:
        """Centre-load stiffness k_m of the membrane [N/m]."""
        return float(membrane_stiffness(self.modulus, self.membrane_thickness, self.membrane_radius, self.poisson))

    def constants(self) -> np.ndarray:
        """``[a, t_m, E_m, nu]`` (SI)."""
        return np.array([self.membrane_radius, self.membrane_thickness, self.modulus, self.poisson])

    @property
    def natural_frequency(self) -> float:
        """Loaded first mode of strip and membrane, sqrt((k_b + k_m) / m_e) [rad/s]."""
        m_e = TIP_MASS_FRACTION * self.strip.params["rho_m"] * self.strip.geometry.width \
            * self.strip.geometry.thickness * self.strip.geometry.length
        return float(np.sqrt((self.strip.k_b + self.membrane_stiffness) / m_e))

    @staticmethod
    def build_step(n: int, iterations: int) -> ca.Function:
        """``(x, u, c[4], p, g, dt) -> (x_next, [w, F, current])``: the strip step and the membrane contact."""
        from ipmc_opt import equations as eq

        from .device import quasi_static_step

        def load(y_free, k_b, c, current):
            w, F = eq.contact_force(y_free, k_b, membrane_stiffness(c[2], c[1], c[0], c[3]))
            return ca.vertcat(w, F, current)

        return quasi_static_step("pump_step", n, iterations, 4, load)

    def deflection_gain(self, frequency: float) -> float:
        """Centre-deflection amplitude per volt of a sinusoidal drive at ``frequency`` [m/V] (linearised strip).

        Parameters
        ----------
        frequency : float
            Drive frequency [Hz] (> 0).

        Returns
        -------
        float
        """
        from ipmc_opt.errors import check_positive

        w = 2 * np.pi * check_positive("frequency", frequency, "Hz")
        gain, _, dc = (float(v) for v in relative_gain_function(self.strip.n_segments)(self.p_vector, self.g_vector, w))
        return gain * abs(dc) / (self.strip.k_b + self.membrane_stiffness)
