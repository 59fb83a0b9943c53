"""Two-axis IPMC micromanipulator (docs/devices.md e): gimbal, push-pull strips, design figures.

Mechanism (lumped, documented choices; all SI):

* Two rotary axes stacked as a gimbal with intersecting axes. Each axis is a
  lever of arm ``r`` either side of its pivot; two strips (length L, width W,
  thickness H, contact at the tip) push its two ends in opposite directions
  (push-pull: one strip driven with +V, the other with -V, so both torques add).
* Each strip obeys the force-displacement law of `design.strip`: held at
  deflection y it pushes with ``k_b (y_0(V) - y)``, where ``y_0`` is its free
  *large-deflection* tip position (the arc chain; the strips bend up to ~25 deg
  at 3 V) and ``k_b = 3 E I / L^3`` its tip stiffness. The lever end moves
  ``y = r sin(beta)`` and the force acts with arm ``r cos(beta)``; a flexure
  hinge of stiffness ``k_j`` resists, so the angle solves
  ``2 r cos(beta) k_b (y_0 - r sin(beta)) = k_j beta`` (Newton, exact in CasADi).
* Tool of length l on the inner axis; tool-tip position
  ``x = l sin(beta_1)``, ``y = l sin(beta_2) cos(beta_1)`` (`tip_position`).
* First natural frequency of each axis ``sqrt(K / J) / 2 pi`` with the
  rotational stiffness ``K = 2 r^2 k_b + k_j`` about the centre and inertia
  of the tool (rod + tip mass), the lever arms and the strips (Rayleigh
  effective mass 33/140 of each strip at the lever end). The outer axis (1)
  also carries the inner drive: its two strips, clamped on the moving frame at
  radius r and reaching L back along the tool axis (rods: ``m (r^2 + L^2/3)``),
  and the frame mass at radius r; so axis 1 has the first (lowest) mode.
* Resolution: tool-tip motion for one DAC step ``2 V_max / 2^bits`` at the
  centre, ``l dbeta/dV``, with the exact small-signal slope of the strip.
* Output force: the force the tool tip exerts on an obstacle at the centre
  position at full voltage, ``2 r F_b / l`` (F_b the strip's blocked force).
* Envelope: length ``L + l`` (strips behind the pivot, tool in front) and
  width ``2 r`` (the lever).

The design problem (`Micromanipulator.design_problem`) maximises the first
natural frequency - the bandwidth the 2-DOF controller can use for set point
tracking and disturbance rejection - subject to the range (both axes), tip
force, resolution, reach and envelope requirements of the specification.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Mapping

import casadi as ca
import numpy as np

from ipmc_opt.api import renamed_keywords
from ipmc_opt.errors import InputError
from ipmc_opt.geometry import Geometry
from ipmc_opt.model import IPMCModel, as_parameter_vector
from ipmc_opt.parameters import PARAM_NAMES, Parameters

from .device import SampledDevice
from .specs import Spec, load_spec
from .strip import StripActuator, static_function

__all__ = ["VARIABLES", "CONSTANTS", "STRIP_QUANTITIES", "PERFORMANCE", "PERFORMANCE_UNITS", "TIP_MASS_FRACTION",
           "EQUILIBRIUM_ITERATIONS", "tip_position", "lever_angle", "mechanism_function", "strip_function",
           "performance_function", "ManipulatorDesign", "ManipulatorPerformance", "Micromanipulator", "plot_design",
           "ManipulatorAxes"]

#: Design variables, in the order of the design vector.
VARIABLES = ("strip_length", "strip_width", "lever_arm", "tool_length")
#: Fixed constants passed to the graphs, in order (from the spec).
CONSTANTS = ("thickness", "voltage_max", "dac_step", "hinge_stiffness", "lever_density", "tool_density",
             "tip_mass", "frame_mass")
#: Strip quantities the mechanism needs (from statics or from a simulation).
STRIP_QUANTITIES = ("y_0", "k_b", "F_b", "dy_dV")
#: Named outputs of the performance function.
PERFORMANCE = ("range", "tip_force", "natural_frequency", "natural_frequency_inner", "resolution", "reach",
               "envelope_length", "envelope_width", "tip_stiffness", "equilibrium_residual")
#: Units of the performance outputs.
PERFORMANCE_UNITS = {"range": "rad", "tip_force": "N", "natural_frequency": "Hz", "natural_frequency_inner": "Hz",
                     "resolution": "m", "reach": "m", "envelope_length": "m", "envelope_width": "m",
                     "tip_stiffness": "N/m", "equilibrium_residual": "N*m"}
#: Rayleigh effective mass of a cantilever at its tip, as a fraction of its mass.
TIP_MASS_FRACTION = 33.0 / 140.0
#: Newton steps of the lever equilibrium (from the small-angle solution; the
#: residual is an output and is checked in the tests).
EQUILIBRIUM_ITERATIONS = 6


def tip_position(beta_1, beta_2, tool_length):
    """Tool-tip position of the gimbal [m]: ``x = l sin b1``, ``y = l sin b2 cos b1``.

    Works on numbers, arrays and CasADi symbols. Angles in rad, length in m.
    """
    sin, cos = (ca.sin, ca.cos) if isinstance(beta_1, (ca.SX, ca.MX)) else (np.sin, np.cos)
    return tool_length * sin(beta_1), tool_length * sin(beta_2) * cos(beta_1)


def lever_angle(y_0, k_b, lever_arm, hinge_stiffness, iterations: int = EQUILIBRIUM_ITERATIONS):
    """Equilibrium angle [rad] of a push-pull lever (numbers or CasADi symbols).

    Solves ``2 r cos(b) k_b (y_0 - r sin(b)) = k_j b`` by Newton from the
    small-angle solution ``2 r k_b y_0 / (2 r^2 k_b + k_j)``.
    Returns ``(beta, residual)``, the residual torque [N m].
    """
    r, kj = lever_arm, hinge_stiffness
    symbolic = any(isinstance(a, (ca.SX, ca.MX, ca.DM)) for a in (y_0, k_b, lever_arm, hinge_stiffness))
    sin, cos = (ca.sin, ca.cos) if symbolic else (np.sin, np.cos)
    b = 2 * r * k_b * y_0 / (2 * r**2 * k_b + kj)
    for _ in range(iterations):
        res = 2 * r * cos(b) * k_b * (y_0 - r * sin(b)) - kj * b
        dres = -2 * r * sin(b) * k_b * (y_0 - r * sin(b)) - 2 * r**2 * k_b * cos(b) ** 2 - kj
        b = b - res / dres
    res = 2 * r * cos(b) * k_b * (y_0 - r * sin(b)) - kj * b
    return b, res


@lru_cache(maxsize=None)
def mechanism_function() -> ca.Function:
    """CasADi Function ``(x[4], s[4], p[13], c[8]) -> PERFORMANCE``.

    ``x`` the design (`VARIABLES`), ``s`` the strip quantities
    (`STRIP_QUANTITIES`: free large-deflection tip position at V_max [m], tip
    stiffness [N/m], blocked force at V_max [N], small-signal slope of the
    free tip position at 0 V [m/V]), ``p`` the parameters, ``c`` the
    constants (`CONSTANTS`). Shared by the design chain (strip quantities
    from the statics) and the verification (from a simulation).
    """
    x = ca.SX.sym("x", len(VARIABLES))
    s = ca.SX.sym("s", len(STRIP_QUANTITIES))
    p = ca.SX.sym("p", len(PARAM_NAMES))
    c = ca.SX.sym("c", len(CONSTANTS))
    L, W, r, l = (x[i] for i in range(4))
    y_0, k_b, F_b, dy_dV = (s[i] for i in range(4))
    H, _, dV, kj, lam_l, lam_t, m_tip, m_frame = (c[i] for i in range(len(CONSTANTS)))
    m_s = p[PARAM_NAMES.index("rho_m")] * W * H * L
    beta, residual = lever_angle(y_0, k_b, r, kj)
    K = 2 * r**2 * k_b + kj
    J_2 = lam_t * l**3 / 3 + m_tip * l**2 + 2 * lam_l * r**3 / 3 + 2 * TIP_MASS_FRACTION * m_s * r**2
    J_1 = J_2 + 2 * m_s * (r**2 + L**2 / 3) + m_frame * r**2
    dbeta_dV = 2 * r * k_b * dy_dV / K
    out = {
        "range": beta,
        "tip_force": 2 * r * F_b / l,
        "natural_frequency": ca.sqrt(K / J_1) / (2 * np.pi),
        "natural_frequency_inner": ca.sqrt(K / J_2) / (2 * np.pi),
        "resolution": l * dbeta_dV * dV,
        "reach": l * ca.sin(beta),
        "envelope_length": L + l,
        "envelope_width": 2 * r,
        "tip_stiffness": K / l**2,
        "equilibrium_residual": residual,
    }
    return ca.Function("manipulator_mechanism", [x, s, p, c], [out[k] for k in PERFORMANCE],
                       ["x", "s", "p", "c"], list(PERFORMANCE))


@lru_cache(maxsize=None)
def strip_function(n: int) -> ca.Function:
    """CasADi Function ``(x[4], p[13], c[8]) -> s[4]``: the strip quantities of a design from the statics."""
    x = ca.SX.sym("x", len(VARIABLES))
    p = ca.SX.sym("p", len(PARAM_NAMES))
    c = ca.SX.sym("c", len(CONSTANTS))
    V = ca.SX.sym("V")
    L, W, H = x[0], x[1], c[0]
    g = ca.vertcat(L, W, H, L, L)
    st = static_function(n)
    names = st.name_out()
    ps, gs = ca.SX.sym("ps", len(PARAM_NAMES)), ca.SX.sym("gs", 5)
    y_tip = dict(zip(names, st(V, ps, gs)))["y_tip"]
    slope = ca.Function("slope", [V, ps, gs], [ca.jacobian(y_tip, V)])
    at_max = dict(zip(names, st(c[1], p, g)))
    s = ca.vertcat(at_max["y_tip"], at_max["k_b"], at_max["F_b"], slope(0, p, g))
    return ca.Function("manipulator_strip", [x, p, c], [s], ["x", "p", "c"], ["s"])


@lru_cache(maxsize=None)
def performance_function(n: int) -> ca.Function:
    """CasADi Function ``(x[4], p[13], c[8]) -> PERFORMANCE``: voltage -> strip -> gimbal, end to end.

    Pure SX (expand-able), differentiable in the design, the parameters and
    the constants.
    """
    x = ca.SX.sym("x", len(VARIABLES))
    p = ca.SX.sym("p", len(PARAM_NAMES))
    c = ca.SX.sym("c", len(CONSTANTS))
    s = strip_function(n)(x, p, c)
    out = mechanism_function()(x, s, p, c)
    return ca.Function("manipulator_performance", [x, p, c], list(out), ["x", "p", "c"], list(PERFORMANCE))


@dataclass
class ManipulatorDesign:
    """A micromanipulator design (SI).

    Attributes
    ----------
    strip_length, strip_width : float
        Strip free length L and width W [m].
    lever_arm : float
        Lever arm r of each axis [m].
    tool_length : float
        Tool length l [m].
    """

    strip_length: float
    strip_width: float
    lever_arm: float
    tool_length: float

    def vector(self) -> np.ndarray:
        """Design vector in `VARIABLES` order [m]."""
        return np.array([self.strip_length, self.strip_width, self.lever_arm, self.tool_length], dtype=float)

    @classmethod
    def from_vector(cls, x) -> "ManipulatorDesign":
        """Design from a vector in `VARIABLES` order [m]."""
        x = np.asarray(x, dtype=float).ravel()
        if x.shape != (4,) or not np.all(np.isfinite(x)) or np.any(x <= 0):
            raise InputError(f"a manipulator design needs 4 positive finite values {VARIABLES} [m], got {x!r}")
        return cls(*map(float, x))

    def to_dict(self) -> dict[str, float]:
        """Variables by name [m]."""
        return dict(zip(VARIABLES, map(float, self.vector())))


@dataclass
class ManipulatorPerformance:
    """Design figures of a micromanipulator (SI; angles in rad).

    Attributes
    ----------
    range : float
        Angle of each axis at +V_max (odd symmetry: -range at -V_max) [rad].
    tip_force : float
        Force of the tool tip against an obstacle at the centre at V_max [N].
    natural_frequency, natural_frequency_inner : float
        First natural frequency of the outer (1) and inner (2) axis [Hz].
    resolution : float
        Tool-tip motion per DAC step at the centre [m].
    reach : float
        Tool-tip travel l sin(range) [m].
    envelope_length, envelope_width : float
        Size envelope [m].
    tip_stiffness : float
        Stiffness of the tool tip (per axis) [N/m].
    equilibrium_residual : float
        Torque residual of the lever equilibrium [N m] (diagnostic).
    """

    range: float
    tip_force: float
    natural_frequency: float
    natural_frequency_inner: float
    resolution: float
    reach: float
    envelope_length: float
    envelope_width: float
    tip_stiffness: float
    equilibrium_residual: float

    def to_dict(self) -> dict[str, float]:
        """Figures by name (SI)."""
        return {k: float(getattr(self, k)) for k in PERFORMANCE}

    def __str__(self) -> str:
        return "\n".join([
            "Micromanipulator performance",
            f"  range            +-{np.degrees(self.range):.3f} deg per axis",
            f"  tip force        {1e3 * self.tip_force:.4g} mN",
            f"  first mode       {self.natural_frequency:.4g} Hz (outer), {self.natural_frequency_inner:.4g} Hz (inner)",
            f"  resolution       {1e6 * self.resolution:.4g} um per DAC step",
            f"  reach            +-{1e3 * self.reach:.4g} mm",
            f"  envelope         {1e3 * self.envelope_length:.4g} mm x {1e3 * self.envelope_width:.4g} mm",
            f"  tip stiffness    {self.tip_stiffness:.4g} N/m",
        ])


class Micromanipulator:
    """Two-axis gimbal micromanipulator driven by push-pull IPMC strips.

    Parameters
    ----------
    spec : Spec, optional
        Specification (default: ``design/spec_files/manipulator.toml``).
    params : Parameters or mapping, optional
        Strip material (default: the reference strip).
    n_segments : int, optional
        Strip segments (default: the spec's ``strip.segments``).
    """

    kind = "manipulator"

    def __init__(self, spec: Spec | None = None, params: Parameters | Mapping[str, float] | None = None,
                 n_segments: int | None = None) -> None:
        self.spec = spec if spec is not None else load_spec("manipulator")
        if self.spec.kind != "manipulator":
            raise InputError(f"spec is a {self.spec.kind!r} specification; Micromanipulator needs 'manipulator'")
        self.params = params if isinstance(params, Parameters) else Parameters.reference().replace(**dict(params or {}))
        self.n = int(n_segments if n_segments is not None else self.spec["strip"]["segments"])
        if self.n < 1:
            raise InputError(f"n_segments = {self.n} is out of range; it must be >= 1")
        th = self.spec["strip"]["thickness"]
        #: Available sheet thicknesses [m] (a discrete design choice; `optimize` tries each).
        self.thicknesses = [float(v) for v in (th if isinstance(th, list) else [th])]
        if any(not v > 0 for v in self.thicknesses):
            raise InputError(f"strip.thickness = {th!r} m; every thickness must be > 0")
        #: Thickness [m] the design problem and the figures use (the first choice until `optimize` picks).
        self.thickness = self.thicknesses[0]

    @renamed_keywords(seed="random_state")
    def optimize(self, *, derivative_free: bool = False, random_state: int | np.random.Generator = 0):
        """Design the manipulator: IPOPT for each available sheet thickness, keep the best.

        The thickness is a discrete choice (the sheets one can buy), so the
        continuous problem is solved once per thickness; evaluations and
        time of every solve are summed, and the derivative-free comparison
        enumerates the same way. The chosen thickness is reported as the
        variable ``strip_thickness`` with the objective per choice in
        ``performance["objective_per_thickness"]``.

        Returns
        -------
        design.optimize.DesignResult
        """
        from .optimize import optimize, solve_derivative_free

        results = []
        for h in self.thicknesses:
            self.thickness = h
            results.append(optimize(self.design_problem(), verify=False))
        feasible = [i for i, r in enumerate(results) if r.feasible]
        pool = feasible or list(range(len(results)))
        sign = 1.0 if results[0].objective["sense"] == "max" else -1.0
        best = max(pool, key=lambda i: sign * results[i].objective["value"]) if feasible else pool[0]
        result = results[best]
        self.thickness = self.thicknesses[best]
        problem = self.design_problem()
        if result.feasible:
            from .optimize import verify_design

            result.verified = verify_design(problem, result.x, result.objective["value"])
        result.evaluations = sum(r.evaluations for r in results)
        result.seconds = sum(r.seconds for r in results)
        counts: dict[str, int] = {}
        for r in results:
            for k, v in r.evaluation_counts.items():
                counts[k] = counts.get(k, 0) + v
        result.evaluation_counts = counts
        result.variables["strip_thickness"] = {"value": self.thickness, "unit": "m", "lower": min(self.thicknesses),
                                               "upper": max(self.thicknesses), "choices": list(self.thicknesses)}
        result.performance["objective_per_thickness"] = [r.objective["value"] if r.feasible else None for r in results]
        if derivative_free:
            dfs = []
            for h in self.thicknesses:
                self.thickness = h
                dfs.append(solve_derivative_free(self.design_problem(), random_state=random_state))
            self.thickness = self.thicknesses[best]
            ok = [d for d in dfs if d.feasible] or dfs
            df = max(ok, key=lambda d: sign * d.objective)
            df.evaluations = sum(d.evaluations for d in dfs)
            df.seconds = sum(d.seconds for d in dfs)
            result.derivative_free = df
        return result

    # ---- numbers ---------------------------------------------------------------------
    @property
    def p_vector(self) -> np.ndarray:
        """Parameter vector of the strip material."""
        return as_parameter_vector(self.params)

    @property
    def constants(self) -> np.ndarray:
        """Constant vector in `CONSTANTS` order (SI), from the specification and `thickness`."""
        d, m = self.spec["drive"], self.spec["mechanism"]
        bits = d["dac_bits"]
        return np.array([self.thickness, d["voltage_max"], 2 * d["voltage_max"] / 2.0**bits, m["hinge_stiffness"],
                         m["lever_density"], m["tool_density"], m["tip_mass"], m["frame_mass"]], dtype=float)

    def strip_geometry(self, design: ManipulatorDesign) -> Geometry:
        """Geometry of one drive strip of ``design`` (contact at the tip)."""
        return Geometry(length=design.strip_length, width=design.strip_width, thickness=self.thickness)

    def performance(self, design: ManipulatorDesign | np.ndarray) -> ManipulatorPerformance:
        """Design figures of ``design`` from the steady-state strip model."""
        x = _as_design(design).vector()
        out = performance_function(self.n)(x, self.p_vector, self.constants)
        return ManipulatorPerformance(*(float(v) for v in out))

    def angles(self, design: ManipulatorDesign | np.ndarray, voltage) -> np.ndarray:
        """Axis angle(s) [rad] at drive voltage(s) ``voltage`` [V] (push-pull pair at +-V)."""
        d = _as_design(design)
        v = np.atleast_1d(np.asarray(voltage, dtype=float))
        st = static_function(self.n)
        g = self.strip_geometry(d).vector()
        out = []
        kj = self.spec["mechanism"]["hinge_stiffness"]
        for vi in v:
            vals = dict(zip(st.name_out(), st(float(vi), self.p_vector, g)))
            beta, _ = lever_angle(float(vals["y_tip"]), float(vals["k_b"]), d.lever_arm, kj)
            out.append(float(beta))
        return np.asarray(out).reshape(np.shape(voltage))

    def workspace(self, design: ManipulatorDesign | np.ndarray, n_points: int = 9) -> dict[str, np.ndarray]:
        """Tool-tip workspace over the drive square [-V_max, V_max]^2.

        Returns a dict with ``voltage`` (n_points) and ``x``, ``y`` tip
        positions [m] on the (V_1, V_2) grid (arrays n_points x n_points).
        """
        d = _as_design(design)
        v = np.linspace(-1, 1, int(n_points)) * self.spec["drive"]["voltage_max"]
        b = self.angles(d, v)
        B1, B2 = np.meshgrid(b, b, indexing="ij")
        x, y = tip_position(B1, B2, d.tool_length)
        return {"voltage": v, "x": x, "y": y}

    # ---- design problem -----------------------------------------------------------
    def design_problem(self):
        """The `design.optimize.DesignProblem` of this specification.

        Maximise the first natural frequency [Hz] subject to range >= spec on
        both axes (the axes share the design, so one constraint), tip force >=,
        resolution <=, reach >=, envelope length and width <=.
        """
        from .optimize import ConstraintSpec, DesignProblem, Variable

        req = self.spec["requirements"]
        var = self.spec["variables"]
        variables = [Variable(name, "m", var[name]["min"], var[name]["max"], var[name]["start"]) for name in VARIABLES]
        constraints = [
            ConstraintSpec("range", "rad", "min", req["range"]),
            ConstraintSpec("tip_force", "N", "min", req["tip_force"]),
            ConstraintSpec("resolution", "m", "max", req["resolution"]),
            ConstraintSpec("reach", "m", "min", req["reach"]),
            ConstraintSpec("envelope_length", "m", "max", req["envelope_length"]),
            ConstraintSpec("envelope_width", "m", "max", req["envelope_width"]),
        ]
        x = ca.SX.sym("x", len(VARIABLES))
        perf = dict(zip(PERFORMANCE, performance_function(self.n)(x, self.p_vector, self.constants)))
        fun = ca.Function("manipulator_design", [x],
                          [perf["natural_frequency"], ca.vertcat(*(perf[c.name] for c in constraints))],
                          ["x"], ["objective", "constraints"])
        if req["natural_frequency"] > 0:
            # A minimum natural frequency is the objective's own floor: met or the spec is infeasible.
            constraints.append(ConstraintSpec("natural_frequency", "Hz", "min", req["natural_frequency"]))
            fun = ca.Function("manipulator_design", [x],
                              [perf["natural_frequency"],
                               ca.vertcat(*(perf[c.name] for c in constraints))], ["x"], ["objective", "constraints"])
        return DesignProblem(name="micromanipulator", variables=variables, objective_name="natural_frequency",
                             objective_unit="Hz", sense="max", constraints=constraints, function=fun,
                             verify=self.verify, describe=lambda xv: self.performance(xv).to_dict())

    # ---- verification by simulation --------------------------------------------------
    def simulated_strip(self, design: ManipulatorDesign | np.ndarray, settle_taus: float = 20.0,
                        samples_per_tau: int = 160) -> np.ndarray:
        """Strip quantities (`STRIP_QUANTITIES`) measured from dynamic simulations.

        The strip is simulated with `ipmc_opt.IPMCModel.simulate` holding a
        small voltage then V_max, each for ``settle_taus`` back-relaxation
        time constants (sampled finely enough, tau / 160 by default, that the
        first-mode filter settles exactly); the settled tip deflection and blocked force give
        ``y_0``, ``F_b``, the slope ``dy/dV`` (small-voltage plateau) and
        ``k_b = F_b / y`` in the small-deflection regime.
        """
        d = _as_design(design)
        geometry = self.strip_geometry(d)
        model = IPMCModel(geometry, n_segments=self.n)
        tau = self.params["tau"]
        n_plateau = int(settle_taus * samples_per_tau)
        dt = tau / samples_per_tau
        v_small = 1e-3 * self.spec["drive"]["voltage_max"]
        u = np.concatenate([np.full(n_plateau, v_small), np.full(n_plateau, self.spec["drive"]["voltage_max"])])
        t = dt * np.arange(u.size)
        res = model.simulate(t, u, self.params)
        # Outputs are at the start of each interval: read the last sample of each plateau.
        k1, k2 = n_plateau - 1, u.size - 1
        y_small, f_small = res.tip_y[k1], res.blocked_force[k1]
        return np.array([res.tip_y[k2], f_small / y_small, res.blocked_force[k2], y_small / v_small])

    def verify(self, design: ManipulatorDesign | np.ndarray) -> dict[str, float]:
        """Performance figures of ``design`` with the strip quantities from simulation."""
        d = _as_design(design)
        s = self.simulated_strip(d)
        out = mechanism_function()(d.vector(), s, self.p_vector, self.constants)
        return {k: float(v) for k, v in zip(PERFORMANCE, out)}


def _as_design(design) -> ManipulatorDesign:
    if isinstance(design, ManipulatorDesign):
        return design
    return ManipulatorDesign.from_vector(design)


def plot_design(device: Micromanipulator, design: ManipulatorDesign | np.ndarray, path=None):
    """Figure of a manipulator design: axis angle against voltage and the tool-tip workspace.

    Saved atomically to ``path`` (PNG) when given; returns the matplotlib Figure.
    """
    # a Figure of its own (no pyplot, no backend switch): a notebook shows the returned figure inline
    from matplotlib.figure import Figure

    d = _as_design(design)
    vmax = device.spec["drive"]["voltage_max"]
    v = np.linspace(-vmax, vmax, 25)
    beta = device.angles(d, v)
    ws = device.workspace(d, n_points=13)
    fig = Figure(figsize=(10, 4))
    ax1, ax2 = fig.subplots(1, 2)
    ax1.plot(v, np.degrees(beta), "-o", ms=3)
    req = np.degrees(device.spec["requirements"]["range"])
    ax1.axhline(req, ls="--", c="gray")
    ax1.axhline(-req, ls="--", c="gray", label=f"required +-{req:g} deg")
    ax1.set(xlabel="drive voltage [V]", ylabel="axis angle [deg]", title="Range per axis")
    ax1.legend()
    ax1.grid(True, alpha=0.3)
    ax2.plot(1e3 * ws["x"], 1e3 * ws["y"], "k-", lw=0.5)
    ax2.plot(1e3 * ws["x"].T, 1e3 * ws["y"].T, "k-", lw=0.5)
    ax2.set(xlabel="tool tip x [mm]", ylabel="tool tip y [mm]", title="Tool-tip workspace (drive grid)")
    ax2.set_aspect("equal")
    fig.tight_layout()
    if path is not None:
        from ipmc_opt.fileio import save_figure_atomic

        save_figure_atomic(fig, path)
    return fig


# ---------------------------------------------------------------------------------
# The designed manipulator as a sampled device (design -> tune)
# ---------------------------------------------------------------------------------
class ManipulatorAxes(SampledDevice):
    """The gimbal's axes as a sampled plant: one push-pull strip pair per axis on its lever.

    Each axis is the lever of arm r on a flexure hinge k_j, pushed at both
    ends by two strips driven with +V and -V. The strip model is odd in the
    voltage (the +V and -V strips' states are exact negatives of each other,
    checked in the tests), so one strip state per axis carries the pair, and
    the lever angle solves ``2 r cos(b) k_b (y_0 - r sin(b)) = k_j b``
    (`lever_angle`) with ``y_0`` the strip's first-mode tip deflection at the
    sample instant (the lever's own mode is far above the loop bandwidth:
    quasi-static).

    Axis coupling: none in the actuation. Each axis has its own strips,
    lever and hinge, and in this lumped model the inner axis's drive only
    adds inertia to the outer axis (which the quasi-static lever does not
    see), so beta_1 depends on V_1 only and beta_2 on V_2 only. The axes
    couple only in the tool-tip kinematics ``x = l sin b1, y = l sin b2 cos b1``
    (`tip_position`), which a 2-D reference path inverts exactly
    (`path_angles`).

    Parameters
    ----------
    strip : StripActuator
        One drive strip (all four are alike).
    lever_arm : float
        r [m].
    hinge_stiffness : float
        k_j [N m/rad].
    tool_length : float
        l [m].
    axes : {1, 2}
        2: both axes (inputs V_1, V_2); 1: a single axis (the tuning plant of either).
    """

    def __init__(self, strip: StripActuator, lever_arm: float, hinge_stiffness: float, tool_length: float,
                 axes: int = 2) -> None:
        from ipmc_opt.errors import check_positive

        if not isinstance(strip, StripActuator):
            raise InputError(f"strip must be a design.StripActuator, got {type(strip).__name__}")
        if axes not in (1, 2):
            raise InputError(f"axes = {axes!r}; choose 1 or 2")
        self.strip = strip
        self.lever_arm = check_positive("lever_arm", lever_arm, "m")
        self.hinge_stiffness = check_positive("hinge_stiffness", hinge_stiffness, "N m/rad")
        self.tool_length = check_positive("tool_length", tool_length, "m")
        self.axes = int(axes)

    def __repr__(self) -> str:
        return (f"ManipulatorAxes(lever_arm={self.lever_arm!r}, tool_length={self.tool_length!r}, axes={self.axes}, "
                f"strip={self.strip!r})")

    @classmethod
    def from_design(cls, design: ManipulatorDesign, spec: Spec | None = None, thickness: float | None = None,
                    params=None, n_segments: int | None = None, axes: int = 2) -> "ManipulatorAxes":
        """The device of a manipulator design (strip, lever and tool from ``design``, hinge from ``spec``).

        Parameters
        ----------
        design : ManipulatorDesign
        spec : Spec, optional
            Manipulator specification (default: the shipped one).
        thickness : float, optional
            Strip thickness [m] (default: the spec's first sheet).
        params : Parameters or mapping, optional
        n_segments : int, optional
        axes : {1, 2}

        Returns
        -------
        ManipulatorAxes
        """
        spec = load_spec("manipulator") if spec is None else spec
        th = spec["strip"]["thickness"]
        H = float(thickness if thickness is not None else (th[0] if isinstance(th, list) else th))
        n = int(n_segments if n_segments is not None else spec["strip"]["segments"])
        geo = Geometry(length=design.strip_length, width=design.strip_width, thickness=H)
        from .strip import StripActuator

        return cls(StripActuator(geo, params, n), design.lever_arm, spec["mechanism"]["hinge_stiffness"],
                   design.tool_length, axes=axes)

    def axis(self) -> "ManipulatorAxes":
        """One axis of this manipulator (the single-input tuning plant; both axes are alike)."""
        return ManipulatorAxes(self.strip, self.lever_arm, self.hinge_stiffness, self.tool_length, axes=1)

    def structure(self) -> tuple:
        """Segments and Newton iterations of the strip, number of axes."""
        return (self.strip.n_segments, self.strip.model.newton_iterations, self.axes)

    @classmethod
    def output_names(cls, n: int, iterations: int, axes: int) -> tuple[str, ...]:
        """Axis angles, tool-tip position (both axes) and the current of the +V strip of each pair."""
        if axes == 1:
            return ("beta", "current")
        return ("beta_1", "beta_2", "tip_x", "tip_y", "current_1", "current_2")

    @property
    def outputs(self) -> tuple[str, ...]:
        """Output names of this device."""
        return self.output_names(*self.structure())

    @property
    def output_units(self) -> tuple[str, ...]:
        """SI units of `outputs`."""
        return ("rad", "A") if self.axes == 1 else ("rad", "rad", "m", "m", "A", "A")

    @property
    def n_inputs(self) -> int:
        """One drive voltage per axis (the pair gets +V and -V)."""
        return self.axes

    def constants(self) -> np.ndarray:
        """``[r, k_j, l]`` (SI)."""
        return np.array([self.lever_arm, self.hinge_stiffness, self.tool_length])

    @staticmethod
    def build_step(n: int, iterations: int, axes: int) -> ca.Function:
        """``(x, u[axes], c[3], p, g, dt) -> (x_next, y)``: strip steps and the quasi-static levers."""
        from ipmc_opt import equations as eq

        from .device import step_function_of, strip_symbols
        from .strip import _dynamic_step

        strip_step = _dynamic_step(n, iterations)
        ns = strip_step.size1_in(0)
        x = ca.SX.sym("x", axes * ns)
        u, c, p, g, dt = strip_symbols(axes, 3)
        r, kj, l = c[0], c[1], c[2]
        k_b = eq.unpack(p, g, n).stiffness_force
        x_next, beta, current = [], [], []
        for i in range(axes):
            xn, _, tip_y, cur = strip_step(x[i * ns:(i + 1) * ns], u[i], p, g, dt)
            b, _ = lever_angle(tip_y, k_b, r, kj)
            x_next.append(xn)
            beta.append(b)
            current.append(cur)
        if axes == 1:
            y = ca.vertcat(beta[0], current[0])
        else:
            tx, ty = tip_position(beta[0], beta[1], l)
            y = ca.vertcat(beta[0], beta[1], tx, ty, current[0], current[1])
        return step_function_of("manipulator_step", x, u, c, p, g, dt, ca.vertcat(*x_next), y)

    def path_angles(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        """Axis angles [rad] that put the tool tip at ``(x, y)`` [m] (inverse of `tip_position`).

        Parameters
        ----------
        x, y : array_like
            Tool-tip positions [m], within the tool length.

        Returns
        -------
        beta_1, beta_2 : ndarray
        """
        l = self.tool_length
        x, y = np.asarray(x, float), np.asarray(y, float)
        if np.any(np.abs(x) >= l):
            raise InputError(f"|x| reaches {np.max(np.abs(x)):.3g} m, beyond the tool length {l:.3g} m")
        b1 = np.arcsin(x / l)
        s2 = y / (l * np.cos(b1))
        if np.any(np.abs(s2) >= 1):
            raise InputError("the path leaves the tool's reach (|y| >= l cos(beta_1)); shrink it")
        return b1, np.arcsin(s2)

    def angle_gain(self) -> float:
        """Small-signal axis-angle gain at rest, d beta / dV [rad/V] (exact derivative of the statics).

        Returns
        -------
        float
        """
        st = static_function(self.strip.n_segments)
        V = ca.SX.sym("V")
        y = dict(zip(st.name_out(), st(V, self.p_vector, self.g_vector)))["y_tip"]
        beta, _ = lever_angle(y, self.strip.k_b, self.lever_arm, self.hinge_stiffness)
        return float(ca.Function("dbeta", [V], [ca.jacobian(beta, V)])(0.0))
