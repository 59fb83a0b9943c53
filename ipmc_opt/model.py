"""`IPMCModel`: the strip model assembled into CasADi functions, and its simulator.

The time step is a two-stage, L-stable, stiffly accurate SDIRK scheme
(Alexander's SDIRK2, order 2) over each sampling interval with the voltage held
(zero-order hold). Each implicit stage eliminates the capacitor voltages
analytically and solves the nonlinear node voltages with a few Newton steps on
the exact ladder (Thomas) solve, warm-started from the previous stage; the
linear relaxation and first-mode states are solved in closed form. One step is
a pure SX graph, expanded and repeated over the record with ``mapaccum``, so a
simulation is a single compiled-graph call and every derivative (forward or
adjoint, w.r.t. parameters, geometry, inputs or initial state) is exact for the
discrete scheme.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Mapping, Sequence

import casadi as ca
import numpy as np

from . import equations as eq
from .linear import LinearModel, linearize as _linearize
from .statics import SteadyState, steady_state as _steady_state
from .errors import InputError
from .geometry import Geometry
from .parameters import PARAM_NAMES, Parameters

#: Rows of the simulator's output matrix.
OUTPUTS = ("current", "displacement", "tip_x", "tip_y", "tip_angle", "blocked_force")
#: Filtered (first-mode) channels, in the order of the mechanical states.
_MODE_CHANNELS = ("displacement", "tip_shortening", "tip_y", "tip_angle")
#: SDIRK2 (Alexander): gamma = 1 - 1/sqrt(2).
_GAMMA = 1.0 - 1.0 / math.sqrt(2.0)
#: Relative tolerance on sampling uniformity (as for measured files).
UNIFORM_RTOL = 0.01


@dataclass
class SimulationResult:
    """Sampled response of the strip (all SI).

    Attributes
    ----------
    t, voltage : ndarray
        Time grid [s] and applied voltage [V] (held over each interval).
    current : ndarray
        Drawn current through R_0 [A].
    displacement : ndarray
        Transverse deflection at the laser point s_m, first-mode filtered [m].
    tip_x, tip_y, tip_angle : ndarray
        Tip position [m] and tangent angle [rad], first-mode filtered.
    blocked_force : ndarray
        Quasi-static blocked force at the contact point s_f [N].
    charge, curvature : ndarray or None
        Per-segment charge per area [C/m^2] and curvature [1/m], shape (N, n),
        when requested with ``segments=True``.
    final_state : ndarray
        State after the last interval, to continue a simulation.
    newton_update : float
        Largest final Newton correction of the node voltages [V] over the record
        (convergence diagnostic; well below 1e-9 V in normal use).
    """

    t: np.ndarray
    voltage: np.ndarray
    current: np.ndarray
    displacement: np.ndarray
    tip_x: np.ndarray
    tip_y: np.ndarray
    tip_angle: np.ndarray
    blocked_force: np.ndarray
    final_state: np.ndarray
    newton_update: float
    charge: np.ndarray | None = None
    curvature: np.ndarray | None = None

    def as_dict(self) -> dict[str, np.ndarray]:
        """Sampled channels as a dict of 1-D arrays (for CSV output)."""
        return {k: getattr(self, k) for k in ("t", "voltage") + OUTPUTS}


class IPMCModel:
    """Scalable, differentiable model of a cantilever IPMC strip.

    Parameters
    ----------
    geometry : Geometry
        Strip geometry (the numeric default for `simulate`; every CasADi
        function takes geometry as an input, so other sizes reuse the graphs).
    n_segments : int, optional
        Number of equal segments n (default 20).
    newton_iterations : int, optional
        Newton steps per implicit stage (default 3, warm-started; the
        ``newton_update`` diagnostic reports convergence).
    """

    def __init__(self, geometry: Geometry | None = None, n_segments: int = 20, newton_iterations: int = 3) -> None:
        if geometry is None:
            geometry = Geometry.reference()
        if not isinstance(geometry, Geometry):
            raise InputError(f"geometry must be an ipmc_opt.Geometry, got {type(geometry).__name__}")
        if not isinstance(n_segments, (int, np.integer)) or n_segments < 1:
            raise InputError(f"n_segments = {n_segments!r} is out of range; it must be an integer >= 1")
        if not isinstance(newton_iterations, (int, np.integer)) or newton_iterations < 1:
            raise InputError(f"newton_iterations = {newton_iterations!r} is out of range; it must be an integer >= 1")
        self.geometry = geometry
        self.n = int(n_segments)
        self.newton_iterations = int(newton_iterations)
        self._sims: dict[tuple[int, bool], ca.Function] = {}

    # ---- sizes -------------------------------------------------------------------
    @property
    def n_states(self) -> int:
        """Physical state size: n capacitor voltages, n relaxation states, 8 mode states."""
        return 2 * self.n + 8

    def __repr__(self) -> str:
        return f"IPMCModel({self.geometry!r}, n_segments={self.n})"

    # ---- one sampling interval ---------------------------------------------------------
    def step_function(self, segments: bool = False) -> ca.Function:
        """CasADi function of one sampling interval.

        ``(x[n_states + n], u, p[13], g[5], dt) -> (x_next, y)``. The first
        ``n_states`` entries of ``x`` are the physical state
        ``[v (n), r (n), modes (8)]``; the last n carry the node voltages as a
        Newton warm start. ``y`` holds `OUTPUTS` at the start of the interval
        (with the new voltage applied), then the Newton diagnostic, then with
        ``segments=True`` the n charges and n curvatures.
        """
        return _step_function(self.n, self.newton_iterations, bool(segments))

    def output_names(self, segments: bool = False) -> tuple[str, ...]:
        """Names of the rows of the simulator output ``y``."""
        names = OUTPUTS + ("newton_update",)
        if segments:
            names += tuple(f"charge_{k}" for k in range(self.n)) + tuple(f"curvature_{k}" for k in range(self.n))
        return names

    def simulator(self, n_samples: int, segments: bool = False) -> ca.Function:
        """CasADi function simulating ``n_samples`` samples.

        ``ipmc_sim(u[1 x N], p[13], g[5], dt, x0[n_states]) -> (y[rows x N], x_final)``.
        Rows of ``y`` are `output_names`. Differentiable in every input (use
        ``jacobian``, ``forward`` or ``reverse`` on the result). Built once per
        ``(N, segments)`` and cached.
        """
        key = (int(n_samples), bool(segments))
        if key not in self._sims:
            self._sims[key] = _simulator(self.n, self.newton_iterations, key[0], key[1])
        return self._sims[key]

    def sensitivity(self, n_samples: int, wrt: str = "p", output: str = "displacement") -> ca.Function:
        """CasADi function ``(u, p, g, dt, x0) -> (y_row[N], dy/d(wrt) [N x dim])``.

        ``wrt`` is one of ``"p"`` (parameters), ``"g"`` (geometry), ``"u"``
        (input sequence) or ``"x0"``; ``output`` one of `OUTPUTS`.
        """
        if wrt not in ("p", "g", "u", "x0"):
            raise InputError(f"wrt = {wrt!r}; choose one of 'p', 'g', 'u', 'x0'")
        if output not in OUTPUTS:
            raise InputError(f"output = {output!r}; choose one of {', '.join(OUTPUTS)}")
        sim = self.simulator(n_samples)
        u = ca.MX.sym("u", 1, n_samples)
        p = ca.MX.sym("p", len(PARAM_NAMES))
        g = ca.MX.sym("g", 5)
        dt = ca.MX.sym("dt")
        x0 = ca.MX.sym("x0", self.n_states)
        y, _ = sim(u, p, g, dt, x0)
        row = y[OUTPUTS.index(output), :].T
        var = {"p": p, "g": g, "u": u, "x0": x0}[wrt]
        return ca.Function(f"ipmc_d{output}_d{wrt}", [u, p, g, dt, x0], [row, ca.jacobian(row, var)],
                           ["u", "p", "g", "dt", "x0"], [output, f"d{output}_d{wrt}"])

    # ---- steady state and linearisation ---------------------------------------------
    def steady_state(self, voltage: float, params: Parameters | Mapping[str, float] | None = None,
                     geometry: Geometry | None = None) -> SteadyState:
        """DC response to a constant ``voltage`` [V] (see `ipmc_opt.statics`)."""
        V = _check_voltage(voltage)
        return _steady_state(self.n, V, as_parameter_vector(params), (geometry or self.geometry).vector())

    def linearize(self, params: Parameters | Mapping[str, float] | None = None, voltage: float = 0.0,
                  geometry: Geometry | None = None) -> LinearModel:
        """State-space model about the DC steady state at ``voltage`` [V] (see `ipmc_opt.linear`)."""
        V = _check_voltage(voltage)
        return _linearize(self.n, as_parameter_vector(params), (geometry or self.geometry).vector(), V)

    # ---- numeric front end ---------------------------------------------------------
    def simulate(
        self,
        t: Sequence[float] | np.ndarray,
        voltage: Sequence[float] | np.ndarray,
        params: Parameters | Mapping[str, float] | None = None,
        *,
        x0: np.ndarray | None = None,
        segments: bool = False,
        geometry: Geometry | None = None,
    ) -> SimulationResult:
        """Simulate the strip on a uniform time grid with zero-order-hold voltage.

        Parameters
        ----------
        t : array_like
            Uniform, increasing sample times [s] (uniform within 1 %; the mean
            step is used).
        voltage : array_like
            Drive voltage at each sample [V], held until the next sample.
        params : Parameters, optional
            Parameter set (default: the reference strip).
        x0 : ndarray, optional
            Initial physical state (default: rest, all zero), e.g. the
            ``final_state`` of a previous result.
        segments : bool, optional
            Also return per-segment charge and curvature.
        geometry : Geometry, optional
            Simulate another strip size with the same graphs (default: the
            model's geometry).

        Returns
        -------
        SimulationResult
        """
        t, u, dt = check_time_and_input(t, voltage)
        p = as_parameter_vector(params)
        g = (geometry or self.geometry).vector()
        if x0 is None:
            x0 = np.zeros(self.n_states)
        x0 = np.asarray(x0, dtype=float).ravel()
        if x0.shape != (self.n_states,) or not np.all(np.isfinite(x0)):
            raise InputError(f"x0 must be {self.n_states} finite values (2n + 8 for n = {self.n}); got shape {x0.shape}")
        y, xf = self.simulator(len(t), segments)(u[None, :], p, g, dt, x0)
        y = np.asarray(y)
        fields = {name: y[i] for i, name in enumerate(OUTPUTS)}
        res = SimulationResult(t=t, voltage=u, final_state=np.asarray(xf).ravel(),
                               newton_update=float(np.max(y[len(OUTPUTS)])), **fields)
        if segments:
            base = len(OUTPUTS) + 1
            res.charge = y[base:base + self.n].T.copy()
            res.curvature = y[base + self.n:base + 2 * self.n].T.copy()
        return res


# ---------------------------------------------------------------------------------
# Input checks shared by every front end
# ---------------------------------------------------------------------------------
def check_time_and_input(t, voltage) -> tuple[np.ndarray, np.ndarray, float]:
    """Validate a uniform time grid and a matching finite voltage record.

    Returns ``(t, voltage, dt)`` as float arrays and the mean step [s].
    Raises `InputError` naming the argument, value and allowed range.
    """
    t = np.asarray(t, dtype=float)
    u = np.asarray(voltage, dtype=float)
    if t.ndim != 1 or t.size < 2:
        raise InputError(f"t must be a 1-D array of at least 2 sample times; got shape {t.shape}")
    if u.shape != t.shape:
        raise InputError(f"voltage has shape {u.shape} but t has shape {t.shape}; they must match")
    if not np.all(np.isfinite(t)):
        k = int(np.flatnonzero(~np.isfinite(t))[0])
        raise InputError(f"t[{k}] = {t[k]!r} is not finite")
    bad = np.flatnonzero(~np.isfinite(u))
    if bad.size:
        raise InputError(f"voltage[{bad[0]}] = {u[bad[0]]!r} is not finite; voltages must be finite numbers [V]")
    steps = np.diff(t)
    if np.any(steps <= 0):
        k = int(np.flatnonzero(steps <= 0)[0])
        raise InputError(f"t is not increasing: t[{k + 1}] = {t[k + 1]!r} <= t[{k}] = {t[k]!r}")
    dt = float((t[-1] - t[0]) / (t.size - 1))
    worst = float(np.max(np.abs(steps - dt)) / dt)
    if worst > UNIFORM_RTOL:
        k = int(np.argmax(np.abs(steps - dt)))
        raise InputError(f"t is not uniform: step {k} is {steps[k]!r} s against the mean {dt!r} s "
                         f"({100 * worst:.2g} % off; allowed {100 * UNIFORM_RTOL:g} %)")
    return t, u, dt


def _check_voltage(voltage) -> float:
    try:
        V = float(voltage)
    except (TypeError, ValueError):
        raise InputError(f"voltage = {voltage!r} is not a number [V]") from None
    if not np.isfinite(V):
        raise InputError(f"voltage = {voltage!r} is not finite; it must be a finite number [V]")
    return V


def as_parameter_vector(params) -> np.ndarray:
    """Parameter vector from a `Parameters`, a mapping (partial: reference fills in) or None."""
    if params is None:
        return Parameters.reference().vector()
    if isinstance(params, Parameters):
        return params.vector()
    if isinstance(params, Mapping):
        return Parameters.reference().replace(**params).vector()
    raise InputError(f"params must be an ipmc_opt.Parameters (or a mapping of names to values); got {type(params).__name__}")


# ---------------------------------------------------------------------------------
# Graph construction (cached per structural size; numbers are inputs)
# ---------------------------------------------------------------------------------
def _mode_stage(y_known, w_known, y_qs, hg, omega, zeta):
    """Implicit stage of y'' + 2 zeta omega y' + omega^2 y = omega^2 y_qs (closed form)."""
    w = (w_known + hg * omega**2 * (y_qs - y_known)) / (1 + 2 * zeta * omega * hg + (hg * omega) ** 2)
    return y_known + hg * w, w


def _stage(xk, u, seg: eq.Segments, hg, e_guess, iterations):
    """One implicit SDIRK stage from the known part ``xk`` (list of state entries)."""
    n = seg.n
    v_known, r_known, m_known = xk[:n], xk[n:2 * n], xk[2 * n:]
    c = hg * seg.g_c / seg.cap
    e, _, update = eq.solve_circuit(u, seg.g_c / (1 + c), v_known, seg, e_guess, iterations)
    v = [(v_known[k] + c * e[k]) / (1 + c) for k in range(n)]
    q = [seg.c_A * vk for vk in v]
    a = hg / seg.tau
    r = [(r_known[k] + a * q[k]) / (1 + a) for k in range(n)]
    y_qs = eq.quasi_static_outputs(eq.curvature(q, r, seg), seg)
    m = []
    for j in range(len(_MODE_CHANNELS)):
        y, w = _mode_stage(m_known[2 * j], m_known[2 * j + 1], y_qs[j], hg, seg.omega_1, seg.zeta)
        m += [y, w]
    return v + r + m, e, update


@lru_cache(maxsize=None)
def _step_function(n: int, iterations: int, segments: bool) -> ca.Function:
    nx = 2 * n + 8
    acc = ca.SX.sym("x", nx + n)
    u = ca.SX.sym("u")
    p = ca.SX.sym("p", len(PARAM_NAMES))
    g = ca.SX.sym("g", 5)
    dt = ca.SX.sym("dt")
    seg = eq.unpack(p, g, n)
    x = [acc[i] for i in range(nx)]
    e_guess = [acc[nx + i] for i in range(n)]
    v, r, m = x[:n], x[n:2 * n], x[2 * n:]

    # Outputs at the sample instant, with the new voltage applied (right limit).
    e0, current, upd0 = eq.solve_circuit(u, seg.g_c, v, seg, e_guess, iterations)
    q = [seg.c_A * vk for vk in v]
    kappa = eq.curvature(q, r, seg)
    outputs = [current, m[0], seg.length - m[2], m[4], m[6], eq.blocked_force(kappa, seg)]

    # SDIRK2 over the interval, voltage held.
    hg = _GAMMA * dt
    X1, e1, upd1 = _stage(x, u, seg, hg, e0, iterations)
    k1 = [(X1[i] - x[i]) / hg for i in range(nx)]
    xk2 = [x[i] + (1 - _GAMMA) * dt * k1[i] for i in range(nx)]
    X2, e2, upd2 = _stage(xk2, u, seg, hg, e1, iterations)

    y = outputs + [ca.fmax(upd0, ca.fmax(upd1, upd2))]
    if segments:
        y += q + kappa
    return ca.Function("ipmc_step", [acc, u, p, g, dt], [ca.vertcat(*X2, *e2), ca.vertcat(*y)],
                       ["x", "u", "p", "g", "dt"], ["x_next", "y"])


def _simulator(n: int, iterations: int, n_samples: int, segments: bool) -> ca.Function:
    step = _step_function(n, iterations, segments)
    nx = 2 * n + 8
    acc = step.mapaccum("ipmc_record", n_samples)
    u = ca.MX.sym("u", 1, n_samples)
    p = ca.MX.sym("p", len(PARAM_NAMES))
    g = ca.MX.sym("g", 5)
    dt = ca.MX.sym("dt")
    x0 = ca.MX.sym("x0", nx)
    # Warm start of the first Newton solve: the voltage itself at the clamp side.
    start = ca.vertcat(x0, ca.MX.zeros(n))
    X, Y = acc(start, u, p, g, dt)
    return ca.Function("ipmc_sim", [u, p, g, dt, x0], [Y, X[:nx, -1]], ["u", "p", "g", "dt", "x0"], ["y", "x_final"])
