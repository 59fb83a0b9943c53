"""The coupling layer between the IPMC strip model and the device mechanisms.

Every device in `design` sees the strip through the same small interface:

* the static force-displacement law at the contact point s_f
  (docs/model.md, "Beam, first mode and force"): the strip held at deflection ``y`` pushes with
  ``F = k_b (y_free - y)``, where ``y_free`` is its free (unloaded)
  deflection there and ``k_b = 3 E I / s_f^3`` its tip stiffness;
* `StripActuator.static_function`, a CasADi Function ``(V, p, g) ->
  (y_free, k_b, F_b, y_tip, tip_angle, tip_x, current)`` of the steady DC state, differentiable
  in the voltage, the 13 parameters and the geometry (SX and MX), which
  the design optimisation differentiates through;
* `StripActuator.dynamic_step`, one sampling interval of the strip's own
  time-stepping scheme (`ipmc_opt.IPMCModel.step_function`) reduced to the
  quantities a mechanism needs (free deflection, tip stiffness, current), so
  device simulations reuse the model's fixed-step integrator and stay
  differentiable end to end.

The steady state is ``ipmc_opt.statics.steady_state_function`` (the model's
own DC solve), re-exposed with the names devices use.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from functools import lru_cache
from typing import Mapping

import casadi as ca
import numpy as np

import ipmc_opt
from ipmc_opt import equations as eq
from ipmc_opt.api import deprecated_attribute
from ipmc_opt.compile import compiled
from ipmc_opt.errors import InputError
from ipmc_opt.geometry import Geometry
from ipmc_opt.model import as_parameter_vector
from ipmc_opt.parameters import PARAM_NAMES, Parameters
from ipmc_opt.statics import steady_state_function

__all__ = ["STATIC_OUTPUTS", "StaticResponse", "StripActuator", "check_state", "static_function", "smooth_positive"]

#: Named outputs of `StripActuator.static_function`, in order.
STATIC_OUTPUTS = ("y_free", "k_b", "F_b", "y_tip", "tip_angle", "tip_x", "current")


@dataclass
class StaticResponse:
    """Steady DC response of the strip at one or more voltages (all SI).

    Attributes
    ----------
    voltage : ndarray
        Drive voltage [V].
    y_free : ndarray
        Free (unloaded) small-deflection deflection at the contact point s_f [m].
    k_b : float
        Tip stiffness at s_f, 3 E I / s_f^3 [N/m].
    blocked_force : ndarray
        Force with the contact point held at zero deflection, k_b y_free [N].
    y_tip : ndarray
        Large-deflection tip position y_L [m] (arc chain).
    tip_angle : ndarray
        Tip tangent angle theta_L [rad].
    tip_x : ndarray
        Large-deflection tip position x_L [m].
    current : ndarray
        Steady drawn current [A] (leakage and faradaic branches).
    """

    voltage: np.ndarray
    y_free: np.ndarray
    k_b: float
    blocked_force: np.ndarray
    y_tip: np.ndarray
    tip_angle: np.ndarray
    tip_x: np.ndarray
    current: np.ndarray

    def to_dict(self) -> dict:
        """Plain-Python dict (lists of floats) for JSON output."""
        return {f.name: np.asarray(getattr(self, f.name)).tolist() for f in dataclasses.fields(self)}

    def __str__(self) -> str:
        v = np.atleast_1d(self.voltage)
        lines = [f"Strip static response (k_b = {self.k_b:.4g} N/m)",
                 f"{'V [V]':>8} {'y_free [mm]':>12} {'F_b [mN]':>10} {'y_tip [mm]':>11} {'angle [deg]':>12}"]
        for i in range(v.size):
            lines.append(f"{v[i]:8.3g} {1e3 * np.atleast_1d(self.y_free)[i]:12.4g} "
                         f"{1e3 * np.atleast_1d(self.blocked_force)[i]:10.4g} "
                         f"{1e3 * np.atleast_1d(self.y_tip)[i]:11.4g} "
                         f"{np.degrees(np.atleast_1d(self.tip_angle)[i]):12.4g}")
        return "\n".join(lines)


class StripActuator:
    """An IPMC strip seen by a mechanism: force-displacement law and dynamics.

    Parameters
    ----------
    geometry : Geometry, optional
        Strip geometry; the contact point is ``geometry.force_position``
        (default the tip). Default: the reference strip.
    params : Parameters or mapping, optional
        Material parameters (default: the reference strip).
    n_segments : int, optional
        Segments of the strip model (default 20).

    Notes
    -----
    All CasADi functions take ``p`` and ``g`` as inputs (nothing numeric is
    baked into a graph), so one actuator object serves any strip size in a
    design optimisation; `p_vector` and `g_vector` are the numeric defaults.
    """

    def __init__(self, geometry: Geometry | None = None, params: Parameters | Mapping[str, float] | None = None,
                 n_segments: int = 20) -> None:
        self.model = ipmc_opt.IPMCModel(geometry, n_segments=n_segments)
        self.geometry = self.model.geometry
        self.params = params if isinstance(params, Parameters) else (
            Parameters.reference() if params is None else Parameters.reference().replace(**dict(params)))
        self.n_segments = self.model.n

    def __repr__(self) -> str:
        return f"StripActuator({self.geometry!r}, n_segments={self.n_segments})"

    # ---- numeric defaults ------------------------------------------------------------
    @property
    def p_vector(self) -> np.ndarray:
        """Parameter vector (PARAM_NAMES order) of this actuator."""
        return as_parameter_vector(self.params)

    @property
    def g_vector(self) -> np.ndarray:
        """Geometry vector [L, W, H, s_m, s_f] [m] of this actuator."""
        return self.geometry.vector()

    @property
    def k_b(self) -> float:
        """Tip stiffness at the contact point, 3 E I / s_f^3 [N/m]."""
        return 3.0 * self.params["E"] * self.geometry.second_moment / self.geometry.force_position**3

    # ---- statics -----------------------------------------------------------------------
    def static_function(self) -> ca.Function:
        """CasADi Function of the steady DC state.

        ``(V, p[13], g[5]) -> (y_free, k_b, F_b, y_tip, tip_angle, tip_x, current)``
        with the names of `STATIC_OUTPUTS`; y_free, F_b at the contact point
        s_f (small-deflection law), y_tip, tip_angle, tip_x from the
        large-deflection arc chain. Works on numbers and on SX/MX symbols for
        every input; built once per segment count and cached.
        """
        return static_function(self.n_segments)

    def static_response(self, voltage) -> StaticResponse:
        """Steady DC response at voltage(s) ``voltage`` [V].

        Parameters
        ----------
        voltage : float or array_like
            Drive voltage(s) [V].

        Returns
        -------
        StaticResponse
            Arrays of the same shape as ``voltage`` (scalars for a scalar).
        """
        v = _voltage_array(voltage, "voltage")
        f = self.static_function()
        out = f.map(max(v.size, 1))(v.reshape(1, -1), self.p_vector, self.g_vector)
        vals = [np.asarray(o).ravel().reshape(v.shape) for o in out]
        scal = (lambda a: float(a)) if v.ndim == 0 else (lambda a: a)
        d = dict(zip(STATIC_OUTPUTS, vals))
        return StaticResponse(voltage=scal(v), y_free=scal(d["y_free"]), k_b=float(np.ravel(d["k_b"])[0]),
                              blocked_force=scal(d["F_b"]), y_tip=scal(d["y_tip"]),
                              tip_angle=scal(d["tip_angle"]), tip_x=scal(d["tip_x"]), current=scal(d["current"]))

    def force_at(self, voltage, y):
        """Force the strip exerts when its contact point is held at deflection ``y``.

        ``F = k_b (y_free(V) - y)`` [N] (positive in the bending direction of
        positive voltage). Numeric inputs give floats/arrays.

        Parameters
        ----------
        voltage : float or array_like
            Drive voltage [V].
        y : float or array_like
            Deflection of the contact point [m] (broadcast against voltage).
        """
        st = self.static_response(voltage)
        return st.k_b * (np.asarray(st.y_free) - np.asarray(y, dtype=float))

    def contact(self, voltage, k_m: float):
        """Strip against a linear mechanism of stiffness ``k_m`` [N/m].

        Returns ``(y, F)``: the contact-point deflection [m] and the force [N],
        from `ipmc_opt.equations.contact_force`.
        """
        k_m = ipmc_opt.errors.check_range("k_m", k_m, 0.0, np.inf, unit="N/m")
        st = self.static_response(voltage)
        y, force = eq.contact_force(np.asarray(st.y_free), st.k_b, k_m)
        return y, force

    # ---- dynamics ----------------------------------------------------------------------
    @property
    def n_states(self) -> int:
        """Length of the state carried by `dynamic_step`: physical state plus Newton warm start."""
        return int(self.dynamic_step().size1_in(0))

    @property
    def n_step_states(self) -> int:
        """Deprecated name of `n_states` (the carried state length, as on every device)."""
        deprecated_attribute("StripActuator", "n_step_states", "n_states")
        return self.n_states

    def initial_state(self) -> np.ndarray:
        """Rest state (all zero) for `dynamic_step`."""
        return np.zeros(self.n_states)

    def dynamic_step(self) -> ca.Function:
        """One sampling interval of the strip for a mechanism simulation.

        ``(x[n_states], u, p, g, dt) -> (x_next, y_free, tip_y, current)``:
        the model's own SDIRK step (`ipmc_opt.IPMCModel.step_function`);
        ``y_free`` is the quasi-static free deflection at s_f *at the start*
        of the interval (blocked force / k_b, a function of the charge state
        only, so a mechanism may read it before choosing nothing else),
        ``tip_y`` the first-mode-filtered tip deflection of the unloaded strip
        [m], ``current`` the drawn current [A]. Pure SX, so devices can embed
        it in their own step and `mapaccum` it.
        """
        return _dynamic_step(self.n_segments, self.model.newton_iterations)

    def simulate(self, t, voltage, **kwargs) -> ipmc_opt.SimulationResult:
        """Simulate the free strip (`ipmc_opt.IPMCModel.simulate` with this actuator's parameters)."""
        return self.model.simulate(t, voltage, self.params, **kwargs)

    def response_time(self, voltage: float = 1.0, fraction: float = 0.9, dt: float = 1e-3,
                      duration: float | None = None) -> float:
        """Time for the free deflection y_free to reach ``fraction`` of its peak after a voltage step [s].

        The peak, not the final value, because back-relaxation makes the
        response overshoot and creep back with time constant tau; the rise is
        set by the ion-charging time r_c H c_A and the electrode resistance.
        Computed from a simulation with the model's fixed-step integrator.

        Parameters
        ----------
        voltage : float
            Step height [V] (non-zero).
        fraction : float
            Fraction of the peak in (0, 1).
        dt : float
            Sampling step of the simulation [s].
        duration : float, optional
            Simulated time [s]; default 20 charging time constants.
        """
        if not float(voltage):
            raise InputError("voltage = 0 has no step response; give a non-zero step height [V]")
        ipmc_opt.errors.check_range("fraction", fraction, 0.0, 1.0, high_open=True)
        if duration is None:
            tc = self.params["r_c"] * self.geometry.thickness * self.params["c_A"]
            duration = 20 * tc + 20 * dt
        t = np.arange(0.0, duration, dt)
        y = self.simulate(t, np.full(t.size, float(voltage))).blocked_force / self.k_b
        y = y * np.sign(voltage)
        k = int(np.argmax(y >= fraction * np.max(y)))
        if k == 0:
            return float(t[0])
        # Linear interpolation between the bracketing samples.
        target = fraction * np.max(y)
        return float(t[k - 1] + (target - y[k - 1]) / (y[k] - y[k - 1]) * dt)


# ---------------------------------------------------------------------------------
# Graphs (cached per segment count; numbers are inputs)
# ---------------------------------------------------------------------------------
def check_state(x0, n_states: int) -> np.ndarray:
    """``x0`` as a flat float array of ``n_states`` entries (None: rest, all zero).

    Parameters
    ----------
    x0 : array_like or None
        Initial plant state.
    n_states : int
        Expected length.

    Returns
    -------
    ndarray
    """
    x0 = np.zeros(n_states) if x0 is None else np.asarray(x0, float).ravel()
    if x0.shape != (n_states,):
        raise InputError(f"x0 must have {n_states} entries, got shape {x0.shape}")
    return x0


def _voltage_array(voltage, name: str) -> np.ndarray:
    try:
        v = np.asarray(voltage, dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"{name} = {voltage!r} is not a number or array of numbers [V]") from None
    if not np.all(np.isfinite(v)):
        raise InputError(f"{name} contains non-finite values; voltages must be finite numbers [V]")
    return v


@lru_cache(maxsize=None)
def static_function(n: int) -> ca.Function:
    """Cached CasADi steady-state function of the strip with ``n`` segments (see `StripActuator.static_function`)."""
    ss = steady_state_function(n)
    V = ca.SX.sym("V")
    p = ca.SX.sym("p", len(PARAM_NAMES))
    g = ca.SX.sym("g", 5)
    out = ss.call({"V": V, "p": p, "g": g})
    return ca.Function("strip_static", [V, p, g],
                       [out["y_free"], out["k_b"], out["k_b"] * out["y_free"], out["tip_y"], out["tip_angle"],
                        out["tip_x"], out["current"]], ["V", "p", "g"], list(STATIC_OUTPUTS))


@lru_cache(maxsize=None)
def _dynamic_step(n: int, iterations: int) -> ca.Function:
    from ipmc_opt.model import OUTPUTS

    step = ipmc_opt.IPMCModel(n_segments=n, newton_iterations=iterations).step_function()
    # The step's state = physical state + Newton warm start (its length is the model's business).
    x = ca.SX.sym("x", step.size1_in(0))
    u = ca.SX.sym("u")
    p = ca.SX.sym("p", len(PARAM_NAMES))
    g = ca.SX.sym("g", 5)
    dt = ca.SX.sym("dt")
    x_next, y = step(x, u, p, g, dt)
    k_b = eq.unpack(p, g, n).stiffness_force
    y_free = y[OUTPUTS.index("blocked_force")] / k_b
    # Compiled and cached like the model's own step (ipmc_opt.compile); still differentiable.
    return compiled(ca.Function("strip_dynamic_step", [x, u, p, g, dt],
                                [x_next, y_free, y[OUTPUTS.index("tip_y")], y[OUTPUTS.index("current")]],
                                ["x", "u", "p", "g", "dt"], ["x_next", "y_free", "tip_y", "current"]))


def smooth_positive(x, width):
    """Softplus ``width * log(1 + exp(x / width))``: a smooth max(x, 0) for unilateral contacts.

    Exact gradients need a differentiable contact; ``width`` [same unit as x]
    sets how sharply it turns on (error at most ``width * log 2`` at x = 0).
    Works on numbers and CasADi symbols.
    """
    z = x / width
    # log(1 + exp(z)) written to stay finite for large |z|.
    return width * (ca.fmax(z, 0) + ca.log1p(ca.exp(-ca.fabs(z))))
