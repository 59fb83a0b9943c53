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
import warnings
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Mapping, Sequence

import casadi as ca
import numpy as np

from . import equations as eq
from .compile import JitMode, check_jit, compiled_recipe
from .linear import LinearModel, linearize as _linearize
from .statics import SteadyState, steady_state as _steady_state
from .errors import MAX_SEGMENTS, MAX_SUBSTEPS, InputError, as_real_array, check_positive, check_real
from .geometry import Geometry
from .parameters import PARAM_NAMES, Parameters

__all__ = ["OUTPUTS", "DIAGNOSTICS", "UNIFORM_RTOL", "SimulationResult", "IPMCModel", "check_time_and_input",
           "as_parameter_vector"]

#: Rows of the simulator's output matrix.
OUTPUTS = ("current", "displacement", "tip_x", "tip_y", "tip_angle", "blocked_force")
#: Diagnostic rows that follow `OUTPUTS` in the simulator output.
DIAGNOSTICS = ("newton_update", "segment_angle")
#: Filtered (first-mode) channels, in the order of the mechanical states.
_MODE_CHANNELS = ("displacement", "tip_shortening", "tip_y", "tip_angle")
#: SDIRK2 (Alexander): gamma = 1 - 1/sqrt(2).
_GAMMA = 1.0 - 1.0 / math.sqrt(2.0)
#: Indices of the parameters that act only after the circuit (coupling, relaxation, beam, mode).
_MECHANICAL_PARAMETERS = tuple(PARAM_NAMES.index(k) for k in ("alpha_0", "beta", "tau", "E", "rho_m", "zeta"))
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
        Newton steps per implicit stage (default 2; the solve at each sample
        instant, which absorbs input jumps, takes four more). Warm-started, Newton
        converges quadratically: the ``newton_update`` diagnostic is the last
        correction, and the remaining error is of the order of its square.
    jit : {"auto", True, False}, optional
        ``"auto"`` (default): compile the per-sample step (and the sensitivity
        step) to machine code with the system C compiler, once per graph and
        machine, into the per-user cache of `ipmc_opt.compile` (1-3 s the
        first time, milliseconds in every later process; about three times
        faster than CasADi's virtual machine). Without a compiler it falls back
        to the virtual machine with one line on stderr. False: the virtual
        machine, no compiler needed.
    substeps : int, optional
        Integration steps per sampling interval, voltage held (default 1).
        Use more when the record is sampled coarsely against the first mode:
        the scheme's error grows with omega_1 dt / substeps (see
        `suggested_substeps`).
    """

    def __init__(self, geometry: Geometry | None = None, n_segments: int = 20, newton_iterations: int = 2,
                 jit: JitMode = "auto", substeps: int = 1) -> None:
        if geometry is None:
            geometry = Geometry.reference()
        if not isinstance(geometry, Geometry):
            raise InputError(f"geometry must be an ipmc_opt.Geometry, got {type(geometry).__name__}")
        if not isinstance(n_segments, (int, np.integer)) or isinstance(n_segments, bool) or not 1 <= n_segments <= MAX_SEGMENTS:
            raise InputError(f"n_segments = {n_segments!r} is out of range; it must be an integer in [1, {MAX_SEGMENTS}]")
        if not isinstance(newton_iterations, (int, np.integer)) or newton_iterations < 1:
            raise InputError(f"newton_iterations = {newton_iterations!r} is out of range; it must be an integer >= 1")
        self.geometry = geometry
        self.n = int(n_segments)
        self.newton_iterations = int(newton_iterations)
        self.jit = check_jit(jit)
        if not isinstance(substeps, (int, np.integer)) or isinstance(substeps, bool) or not 1 <= substeps <= MAX_SUBSTEPS:
            raise InputError(f"substeps = {substeps!r} is out of range; it must be an integer in [1, {MAX_SUBSTEPS}]")
        self.substeps = int(substeps)
        self._sims: dict[tuple, ca.Function] = {}

    # ---- sizes -------------------------------------------------------------------
    @property
    def n_states(self) -> int:
        """Length of the state the simulator carries from one record to the next (``x0``, ``x_final``).

        The physical state: n capacitor voltages, n relaxation states, 8 mode
        states (2n + 8). As for every device (`design.device.SampledDevice`),
        `n_states` is the state a caller passes in and gets back; the
        per-interval `step_function` additionally carries warm starts
        (`n_carry` values in all).
        """
        return 2 * self.n + 8

    @property
    def n_carry(self) -> int:
        """Length of the carry of `step_function`: the `n_states` physical state, warm starts, last beam output (3n + 13)."""
        return 3 * self.n + 13

    def __repr__(self) -> str:
        return f"IPMCModel({self.geometry!r}, n_segments={self.n}, substeps={self.substeps})"

    def first_mode_frequency(self, params: Parameters | Mapping[str, float] | None = None,
                             geometry: Geometry | None = None) -> float:
        """First natural frequency omega_1 of the strip [rad/s]."""
        p = as_parameter_vector(params)
        return float(eq.unpack(p, (geometry or self.geometry).vector(), self.n).omega_1)

    def suggested_substeps(self, dt: float, params: Parameters | Mapping[str, float] | None = None,
                           geometry: Geometry | None = None, max_step: float = 0.2) -> int:
        """Sub-steps per sample that keep omega_1 * dt / substeps <= ``max_step`` (at least 1).

        At the default 0.2 the SDIRK2 scheme shifts the first-mode frequency by
        well under 0.1 %; at a sampling of 7 samples per mode period (omega_1 dt
        = 0.9) it is several per cent, which a fit would turn into a biased
        density and damping.
        """
        dt = check_positive("dt", dt, "s")
        k = max(1, int(math.ceil(self.first_mode_frequency(params, geometry) * dt / max_step - 1e-9)))
        if k > MAX_SUBSTEPS:  # unbounded sub-steps would grow the graph (and memory) without limit
            raise InputError(f"sampling interval {dt:g} s is {k} sub-steps of the strip's first mode "
                             f"(at most {MAX_SUBSTEPS}); sample the record faster or check the time units")
        return k

    @property
    def carry_size(self) -> int:
        """Size of the vector `step_function` carries from sample to sample (3n + 13)."""
        return _carry_size(self.n)

    def laser_at_tip(self, geometry: Geometry | None = None) -> bool:
        """Whether the laser point of ``geometry`` (default: the model's) is the tip."""
        geometry = geometry or self.geometry
        return geometry.laser_position == geometry.length

    # ---- one sampling interval ---------------------------------------------------------
    def step_function(self, segments: bool = False, laser_at_tip: bool = False) -> ca.Function:
        """CasADi function of one sampling interval.

        ``(carry[n_carry = 3n + 13], u, p[13], g[5], dt) -> (carry_next, y)``. The carry
        starts with the physical state ``[v (n), r (n), modes (8)]``
        (`n_states`), then holds warm starts and the beam's last quasi-static
        output; build the first one with `initial_carry` (zeros are right for a
        strip at rest). ``y`` holds `OUTPUTS` at the start of the interval with
        the new voltage ``u`` applied, then the `DIAGNOSTICS`, then with
        ``segments=True`` the n charges and n curvatures. The displacement
        outputs are states, so they do not depend on ``u`` at the same instant:
        a feedback controller may read them and then choose ``u``.
        ``laser_at_tip=True`` promises s_m = L for every geometry the function
        will be called with, which makes the graph smaller; the default is exact
        for any laser position.
        """
        tip = bool(laser_at_tip)
        return _step_function(self.n, self.newton_iterations, bool(segments), tip, self.jit, self.substeps)

    def initial_carry(self, x0: np.ndarray | None = None, params: Parameters | Mapping[str, float] | None = None,
                      geometry: Geometry | None = None) -> np.ndarray:
        """First carried vector of `step_function` for physical state ``x0`` (default rest)."""
        geometry = geometry or self.geometry
        x0 = self._check_x0(x0)
        out = _initial_carry(self.n, self.laser_at_tip(geometry))(x0, as_parameter_vector(params), geometry.vector())
        return np.asarray(out, dtype=float).ravel()

    def output_names(self, segments: bool = False) -> tuple[str, ...]:
        """Names of the rows of the simulator output ``y``."""
        names = OUTPUTS + DIAGNOSTICS
        if segments:
            names += tuple(f"charge_{k}" for k in range(self.n)) + tuple(f"curvature_{k}" for k in range(self.n))
        return names

    def simulator(self, n_samples: int, segments: bool = False, laser_at_tip: bool = False) -> ca.Function:
        """CasADi function simulating ``n_samples`` samples.

        ``ipmc_sim(u[1 x N], p[13], g[5], dt, x0[n_states]) -> (y[rows x N], x_final)``.
        Rows of ``y`` are `output_names`; ``laser_at_tip`` as in `step_function`.
        Differentiable in every input (use
        ``jacobian``, ``forward`` or ``reverse`` on the result; for Jacobians
        w.r.t. parameters or geometry `sensitivity_function` is much faster).
        Built once per ``(N, segments, laser_at_tip)`` and cached.
        """
        tip = bool(laser_at_tip)
        key = ("sim", int(n_samples), bool(segments), tip)
        if key not in self._sims:
            self._sims[key] = _simulator(self.n, self.newton_iterations, key[1], key[2], tip, self.jit, self.substeps)
        return self._sims[key]

    def sensitivity_function(self, n_samples: int, wrt: str = "p", outputs: Sequence[str] = ("displacement",),
                             laser_at_tip: bool = False) -> ca.Function:
        """Forward-sensitivity simulator: outputs and their exact Jacobian.

        ``(u[1 x N], p, g, dt, x0) -> (y[n_out x N], dy[n_out*n_w x N])`` with
        ``dy[i*n_w + j, k] = d y_i(t_k) / d w_j`` for ``w`` = ``"p"`` (the 13
        parameters) or ``"g"`` (geometry). The sensitivities of the carried
        state are propagated alongside it in one ``mapaccum`` pass (forward
        mode inside one SX step), which is far cheaper than differentiating the
        record graph afterwards.
        """
        if wrt not in ("p", "g"):
            raise InputError(f"wrt = {wrt!r}; sensitivity_function supports 'p' and 'g' (use simulator() with ca.jacobian for 'u' and 'x0')")
        bad = [o for o in outputs if o not in OUTPUTS]
        if bad or not outputs:
            raise InputError(f"outputs = {list(outputs)!r}; choose from {', '.join(OUTPUTS)}")
        tip = bool(laser_at_tip)
        key = ("sens", int(n_samples), wrt, tuple(outputs), tip)
        if key not in self._sims:
            self._sims[key] = _sensitivity_simulator(self.n, self.newton_iterations, int(n_samples), wrt,
                                                     tuple(OUTPUTS.index(o) for o in outputs), tip, self.jit,
                                                     self.substeps)
        return self._sims[key]

    def sensitivity(self, n_samples: int, wrt: str = "p", output: str = "displacement") -> ca.Function:
        """CasADi function ``(u, p, g, dt, x0) -> (y_row[N], dy/d(wrt) [N x dim])`` for one output.

        ``wrt`` is one of ``"p"`` (parameters), ``"g"`` (geometry), ``"u"``
        (input sequence) or ``"x0"``; ``output`` one of `OUTPUTS`.
        """
        if wrt not in ("p", "g", "u", "x0"):
            raise InputError(f"wrt = {wrt!r}; choose one of 'p', 'g', 'u', 'x0'")
        if output not in OUTPUTS:
            raise InputError(f"output = {output!r}; choose one of {', '.join(OUTPUTS)}")
        u = ca.MX.sym("u", 1, n_samples)
        p = ca.MX.sym("p", len(PARAM_NAMES))
        g = ca.MX.sym("g", 5)
        dt = ca.MX.sym("dt")
        x0 = ca.MX.sym("x0", self.n_states)
        if wrt in ("p", "g"):
            y, dy = self.sensitivity_function(n_samples, wrt, (output,))(u, p, g, dt, x0)
            row, jac = y.T, dy.T
        else:
            y, _ = self.simulator(n_samples)(u, p, g, dt, x0)
            row = y[OUTPUTS.index(output), :].T
            jac = ca.jacobian(row, {"u": u, "x0": x0}[wrt])
        return ca.Function(f"ipmc_d{output}_d{wrt}", [u, p, g, dt, x0], [row, jac],
                           ["u", "p", "g", "dt", "x0"], [output, f"d{output}_d{wrt}"])

    def _check_x0(self, x0) -> np.ndarray:
        if x0 is None:
            return np.zeros(self.n_states)
        x0 = as_real_array("x0", x0).ravel()
        if x0.shape != (self.n_states,) or not np.all(np.isfinite(x0)):
            raise InputError(f"x0 must be {self.n_states} finite values (2n + 8 for n = {self.n}); got shape {x0.shape}")
        return x0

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

    def simulate_sensing(self, t: Sequence[float] | np.ndarray, displacement: Sequence[float] | np.ndarray | None = None,
                         force: Sequence[float] | np.ndarray | None = None, load: str | float = "short",
                         drive: Sequence[float] | np.ndarray | None = None,
                         params: Parameters | Mapping[str, float] | None = None, *, gamma_s: float | None = None,
                         geometry: Geometry | None = None):
        """Simulate the strip as a sensor (the reciprocal model of `ipmc_opt.sensing`).

        Parameters
        ----------
        t : array_like
            Uniform, increasing sample times [s].
        displacement : array_like, optional
            Imposed displacement at s_d = ``geometry.force_position`` [m],
            linear between samples.
        force : array_like, optional
            Imposed force at s_d [N] instead (the probe's force on the strip).
        load : str or float
            "short" (transimpedance amplifier), "open" (I = 0 exactly) or a
            series resistance in ohms (voltage amplifier, sense resistor).
        drive : array_like, optional
            Source voltage behind the load [V], held between samples
            (self-sensing actuation); default none.
        params : Parameters or mapping, optional
            Strip parameters (default: the reference strip); the sensing
            coupling is their ``gamma_s`` entry (tied to alpha_0, the
            reciprocal value, unless set or freed); a mapping may hold it too.
        gamma_s : float, optional
            Sensing coupling [V], overriding the one in ``params``.
        geometry : Geometry, optional
            Another strip size (default: the model's).

        Returns
        -------
        ipmc_opt.sensing.SensingResult
            ``.current`` [A], ``.voltage`` (terminal) [V], ``.charge`` [C],
            ``.force`` (probe on strip) [N], ``.displacement`` [m].
        """
        from .sensing import simulate_sensing

        return simulate_sensing(self, t, displacement, force, load, drive, params, gamma_s, geometry)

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
        geometry = geometry or self.geometry
        x0 = self._check_x0(x0)
        sim = self.simulator(len(t), segments, self.laser_at_tip(geometry))
        y, xf = sim(u[None, :], p, geometry.vector(), dt, x0)
        y = np.asarray(y)
        fields = {name: y[i] for i, name in enumerate(OUTPUTS)}
        res = SimulationResult(t=t, voltage=u, final_state=np.asarray(xf).ravel(),
                               newton_update=float(np.max(y[len(OUTPUTS)])), **fields)
        angle = float(np.max(y[len(OUTPUTS) + 1]))
        if angle > eq.MAX_SEGMENT_ANGLE:
            warnings.warn(f"a segment turned {angle:.3g} rad in one step of the arc chain (exact up to "
                          f"{eq.MAX_SEGMENT_ANGLE:g} rad); increase n_segments", RuntimeWarning, stacklevel=2)
        if segments:
            base = len(OUTPUTS) + len(DIAGNOSTICS)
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
    t = as_real_array("t", t)  # complex or boolean records are refused, not silently coerced
    u = as_real_array("voltage", voltage)
    if t.ndim != 1 or t.size < 2:
        raise InputError(f"t must be a 1-D array of at least 2 sample times; got shape {t.shape}")
    if u.shape != t.shape:
        raise InputError(f"voltage has shape {u.shape} but t has shape {t.shape}; they must match")
    if not np.all(np.isfinite(t)):
        k = int(np.flatnonzero(~np.isfinite(t))[0])
        raise InputError(f"t[{k}] = {float(t[k])!r} is not finite")
    bad = np.flatnonzero(~np.isfinite(u))
    if bad.size:
        raise InputError(f"voltage[{bad[0]}] = {float(u[bad[0]])!r} is not finite; voltages must be finite numbers [V]")
    steps = np.diff(t)
    if np.any(steps <= 0):
        k = int(np.flatnonzero(steps <= 0)[0])
        raise InputError(f"t is not increasing: t[{k + 1}] = {float(t[k + 1])!r} <= t[{k}] = {float(t[k])!r}")
    dt = float((t[-1] - t[0]) / (t.size - 1))
    worst = float(np.max(np.abs(steps - dt)) / dt)
    if worst > UNIFORM_RTOL:
        k = int(np.argmax(np.abs(steps - dt)))
        raise InputError(f"t is not uniform: step {k} is {float(steps[k])!r} s against the mean {dt!r} s "
                         f"({100 * worst:.2g} % off; allowed {100 * UNIFORM_RTOL:g} %)")
    return t, u, dt


def _check_voltage(voltage) -> float:
    return check_real("voltage", voltage, "V")  # bools, text and complex refused, not coerced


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
def _carry_layout(n: int) -> dict[str, slice]:
    """Where each part sits in the carried vector of the step function."""
    nx = 2 * n + 8
    return {"x": slice(0, nx), "e": slice(nx, nx + n), "u": slice(nx + n, nx + n + 1),
            "y_qs": slice(nx + n + 1, nx + n + 5)}


def _carry_size(n: int) -> int:
    return 3 * n + 13


def _mode_stage(y_known, w_known, y_qs, hg, omega, zeta):
    """Implicit stage of y'' + 2 zeta omega y' + omega^2 y = omega^2 y_qs (closed form)."""
    w = (w_known + hg * omega**2 * (y_qs - y_known)) / (1 + 2 * zeta * omega * hg + (hg * omega) ** 2)
    return y_known + hg * w, w


def _modes_sdirk(m: list, y_qs0: list, y_qs1: list, h, omega, zeta) -> list:
    """SDIRK2 step of the first-mode filter of every channel.

    The quasi-static input is interpolated linearly between its values at the
    two sample instants, so the beam is walked once per sample; the scheme is
    L-stable, so a mode much faster than the sampling (omega h >> 1) follows
    its input instead of ringing as it would under the trapezoidal rule.
    """
    hg = _GAMMA * h
    w = (1 - _GAMMA) / _GAMMA
    out = []
    for j in range(len(_MODE_CHANNELS)):
        y0, v0 = m[2 * j], m[2 * j + 1]
        y1, v1 = _mode_stage(y0, v0, y_qs0[j] + _GAMMA * (y_qs1[j] - y_qs0[j]), hg, omega, zeta)
        y2, v2 = _mode_stage(y0 + w * (y1 - y0), v0 + w * (v1 - v0), y_qs1[j], hg, omega, zeta)
        out += [y2, v2]
    return out


def _stage(v_known: list, r_known: list, u, seg: eq.Segments, hg, e_guess, iterations, seg_frozen=None):
    """One implicit SDIRK stage of the circuit and the relaxation states."""
    n = seg.n
    c = hg * seg.g_c / seg.cap
    frozen = None
    if seg_frozen is not None:
        frozen = (seg_frozen.g_c / (1 + hg * seg_frozen.g_c / seg_frozen.cap), seg_frozen)
    e, _, update = eq.solve_circuit(u, seg.g_c / (1 + c), v_known, seg, e_guess, iterations, frozen)
    v = [(v_known[k] + c * e[k]) / (1 + c) for k in range(n)]
    a = hg / seg.tau
    r = [(r_known[k] + a * seg.c_A * v[k]) / (1 + a) for k in range(n)]
    return v, r, e, update


def _beam(v: list, r: list, seg: eq.Segments, laser_at_tip: bool, kappa_fixed=None):
    """Curvatures and quasi-static [y(s_m), L - x_L, y_L, theta_L] for capacitor voltages v.

    With ``kappa_fixed`` (symbols that will hold the same curvatures) the
    arc chain is replaced by its linearisation about them: same value, and a
    forward derivative that costs one 4 x n matrix product per direction
    instead of a tangent walk of the chain (the sensitivity pass w.r.t. ``p``,
    on which the chain depends only through the curvatures).
    """
    kappa = eq.curvature([seg.c_A * vk for vk in v], r, seg)
    if kappa_fixed is None:
        return kappa, eq.quasi_static_outputs(kappa, seg, laser_at_tip)
    kc = ca.vertcat(*kappa_fixed)
    y_c = ca.vertcat(*eq.quasi_static_outputs(list(kappa_fixed), seg, laser_at_tip))
    y_lin = y_c + ca.mtimes(ca.jacobian(y_c, kc), ca.vertcat(*kappa) - kc)
    return kappa, [y_lin[i] for i in range(y_lin.numel())]


def _step_expressions(carry, u, p, g, dt, n: int, iterations: int, laser_at_tip: bool, e_fixed=None, substeps: int = 1,
                      frozen_pg=None, kappa_fixed=None):
    """Symbolic sampling interval: ``(carry_next, outputs, diagnostics, kappa, q, e_solves)``.

    The interval is integrated in ``substeps`` equal SDIRK2 steps with the
    voltage held (for records sampled coarsely against the first mode or the
    charging time). ``e_solves`` lists the node voltages of every Newton
    solve: the one at the sample instant, then two per sub-step.

    With ``e_fixed`` (one vector per solve) each node-voltage solve is one
    Newton step from those values instead of the warm-started iteration. At
    converged values this gives the same result, and because a Newton map has
    zero derivative at its root, differentiating that single step (with
    ``e_fixed`` held constant) gives the exact implicit-function derivative:
    the sensitivity pass uses this to skip the tangents of the iterations.
    ``frozen_pg = (p_c, g_c)`` (with ``e_fixed``) takes the Newton Jacobian
    of those steps from these copies of ``p`` and ``g`` (see
    `equations.solve_circuit`), so a tangent w.r.t. ``p``/``g`` does not
    differentiate the ladder factorisation. ``kappa_fixed`` (one symbol list
    per sub-step, holding the primal curvatures of that sub-step's beam walk)
    linearises the arc chain about them (see `_beam`).
    """
    lay = _carry_layout(n)
    nx = 2 * n + 8
    seg = eq.unpack(p, g, n)
    x = [carry[i] for i in range(nx)]
    v, r, m = x[:n], x[n:2 * n], x[2 * n:]
    y_qs = [carry[i] for i in range(lay["y_qs"].start, lay["y_qs"].stop)]
    n_solves = 1 + 2 * substeps
    if e_fixed is None:
        # Warm start: the last node voltages shifted by the voltage change, since right
        # after a jump the capacitors hold their charge and the nodes follow the drive.
        du = u - carry[lay["u"].start]
        guesses = [[carry[lay["e"].start + i] + du for i in range(n)]] + [None] * (n_solves - 1)
        # Four extra Newton steps at the sample instant: this solve absorbs the input
        # jumps and warm-starts the stages.
        counts = [iterations + 4] + [iterations] * (n_solves - 1)
    else:
        guesses = [list(e) for e in e_fixed]
        counts = [1] * n_solves

    # Outputs at the sample instant, with the new voltage applied (right limit).
    seg_c = eq.unpack(frozen_pg[0], frozen_pg[1], n) if frozen_pg is not None else None
    e, current, update = eq.solve_circuit(u, seg.g_c, v, seg, guesses[0], counts[0],
                                          (seg_c.g_c, seg_c) if seg_c is not None else None)
    solves = [e]
    q = [seg.c_A * vk for vk in v]
    kappa = eq.curvature(q, r, seg)
    outputs = [current, m[0], seg.length - m[2], m[4], m[6], eq.blocked_force(kappa, seg)]

    # SDIRK2 (Alexander) for the circuit and relaxation, voltage held:
    # k_i = (X_i - known_i)/(gamma h); the second stage is the new state (stiffly accurate).
    h = dt / substeps
    hg = _GAMMA * h
    kappas = []
    w = (1 - _GAMMA) / _GAMMA
    for j in range(substeps):
        v1, r1, e, upd1 = _stage(v, r, u, seg, hg, guesses[1 + 2 * j] or e, counts[1 + 2 * j], seg_c)
        v2k = [v[k] + w * (v1[k] - v[k]) for k in range(n)]
        r2k = [r[k] + w * (r1[k] - r[k]) for k in range(n)]
        solves.append(e)
        v, r, e, upd2 = _stage(v2k, r2k, u, seg, hg, guesses[2 + 2 * j] or e, counts[2 + 2 * j], seg_c)
        solves.append(e)
        kappa2, y_qs1 = _beam(v, r, seg, laser_at_tip, kappa_fixed[j] if kappa_fixed is not None else None)
        kappas.append(kappa2)
        m = _modes_sdirk(m, y_qs, y_qs1, h, seg.omega_1, seg.zeta)
        y_qs = y_qs1
        update = ca.fmax(update, ca.fmax(upd1, upd2))

    diagnostics = [update, eq.max_segment_angle(kappa2, seg)]
    carry_next = ca.vertcat(*v, *r, *m, *e, u, *y_qs)
    return carry_next, outputs, diagnostics, kappa, q, solves, kappas


#: Files whose contents determine the step graphs (part of their compile-cache key).
_GRAPH_SOURCES = tuple(str(Path(__file__).with_name(f)) for f in ("model.py", "equations.py", "parameters.py"))


@lru_cache(maxsize=None)
def _step_function(n: int, iterations: int, segments: bool, laser_at_tip: bool = False, jit: JitMode = "auto",
                   substeps: int = 1) -> ca.Function:
    def build() -> ca.Function:
        carry = ca.SX.sym("carry", _carry_size(n))
        u = ca.SX.sym("u")
        p = ca.SX.sym("p", len(PARAM_NAMES))
        g = ca.SX.sym("g", 5)
        dt = ca.SX.sym("dt")
        carry_next, outputs, diagnostics, kappa, q, _, _ = _step_expressions(carry, u, p, g, dt, n, iterations,
                                                                             laser_at_tip, substeps=substeps)
        y = outputs + diagnostics + (q + kappa if segments else [])
        return ca.Function("ipmc_step", [carry, u, p, g, dt], [carry_next, ca.vertcat(*y)],
                           ["carry", "u", "p", "g", "dt"], ["carry_next", "y"])

    return compiled_recipe(("ipmc_step", n, iterations, segments, laser_at_tip, substeps), build, jit, _GRAPH_SOURCES)


@lru_cache(maxsize=None)
def _initial_carry(n: int, laser_at_tip: bool) -> ca.Function:
    """``(x0, p, g) -> carry``: the physical state plus its warm starts."""
    x0 = ca.SX.sym("x0", 2 * n + 8)
    p = ca.SX.sym("p", len(PARAM_NAMES))
    g = ca.SX.sym("g", 5)
    seg = eq.unpack(p, g, n)
    _, y_qs = _beam([x0[k] for k in range(n)], [x0[n + k] for k in range(n)], seg, laser_at_tip)
    return ca.Function("ipmc_initial_carry", [x0, p, g], [ca.vertcat(x0, ca.SX.zeros(n + 1), *y_qs)],
                       ["x0", "p", "g"], ["carry"])


def _simulator(n: int, iterations: int, n_samples: int, segments: bool, laser_at_tip: bool, jit: JitMode,
               substeps: int = 1) -> ca.Function:
    step = _step_function(n, iterations, segments, laser_at_tip, jit, substeps)
    nx = 2 * n + 8
    u = ca.MX.sym("u", 1, n_samples)
    p = ca.MX.sym("p", len(PARAM_NAMES))
    g = ca.MX.sym("g", 5)
    dt = ca.MX.sym("dt")
    x0 = ca.MX.sym("x0", nx)
    X, Y = _blocked_record(step, n_samples, _initial_carry(n, laser_at_tip)(x0, p, g), u, p, g, dt)
    return ca.Function("ipmc_sim", [u, p, g, dt, x0], [Y, X[:nx]], ["u", "p", "g", "dt", "x0"], ["y", "x_final"])


@lru_cache(maxsize=None)
def _sensitivity_step(n: int, iterations: int, wrt: str, rows: tuple, laser_at_tip: bool, jit: JitMode,
                      substeps: int = 1) -> ca.Function:
    """``(carry ++ vec(S), u, p, g, dt) -> (carry_next ++ vec(S_next), y_rows ++ vec(dy_rows^T))``."""
    return compiled_recipe(("ipmc_sens_step", n, iterations, wrt, rows, laser_at_tip, substeps),
                           lambda: _build_sensitivity_step(n, iterations, wrt, rows, laser_at_tip, substeps), jit,
                           _GRAPH_SOURCES)


def _build_sensitivity_step(n: int, iterations: int, wrt: str, rows: tuple, laser_at_tip: bool,
                            substeps: int) -> ca.Function:
    nc = _carry_size(n)
    nw = len(PARAM_NAMES) if wrt == "p" else 5
    carry = ca.SX.sym("carry", nc)
    S = ca.SX.sym("S", nc, nw)
    u = ca.SX.sym("u")
    p = ca.SX.sym("p", len(PARAM_NAMES))
    g = ca.SX.sym("g", 5)
    dt = ca.SX.sym("dt")
    w = p if wrt == "p" else g

    # Primal step with its full Newton iterations ...
    carry_next, outputs, _, _, _, e_star, k_star = _step_expressions(carry, u, p, g, dt, n, iterations, laser_at_tip,
                                                                     substeps=substeps)
    # ... and its tangent through single Newton steps from the converged node voltages,
    # which are constants of the tangent (see _step_expressions).
    e_syms = [ca.SX.sym(f"e{i}", n) for i in range(len(e_star))]
    # The Newton Jacobian of those steps from copies of p and g that the tangent holds
    # constant: it multiplies the zero residual, so dropping its derivative changes
    # nothing but skips differentiating the ladder factorisation in every direction.
    p_c, g_c = ca.SX.sym("p_c", p.numel()), ca.SX.sym("g_c", 5)
    # The beam depends on p only through the curvatures: linearise it about the primal ones.
    k_syms = [ca.SX.sym(f"k{i}", n) for i in range(len(k_star))] if wrt == "p" else []
    t_next, t_out, _, _, _, _, _ = _step_expressions(
        carry, u, p, g, dt, n, iterations, laser_at_tip, e_fixed=[[es[k] for k in range(n)] for es in e_syms],
        substeps=substeps, frozen_pg=(p_c, g_c),
        kappa_fixed=[[ks[k] for k in range(n)] for ks in k_syms] if k_syms else None)
    both = ca.vertcat(t_next, *[t_out[i] for i in rows])
    seed = S
    if wrt == "p":
        # The circuit (capacitor and node voltages, last input) does not depend on the
        # mechanical parameters: zero seeds there let the forward pass skip the circuit
        # for those directions instead of propagating exact zeros through it.
        seed = ca.SX(S)
        lay = _carry_layout(n)
        circuit_rows = list(range(n)) + list(range(lay["e"].start, lay["u"].stop))
        for j in _MECHANICAL_PARAMETERS:
            for i in circuit_rows:
                seed[i, j] = 0
    d_both = ca.jtimes(both, ca.vertcat(carry, w), ca.vertcat(seed, ca.SX.eye(nw)))
    tangent = ca.Function("ipmc_tangent", [carry, S, u, p, g, dt, p_c, g_c, *e_syms, *k_syms],
                          [d_both[:nc, :], d_both[nc:, :]])
    S_next, dy = tangent(carry, S, u, p, g, dt, p, g, *[ca.vertcat(*e) for e in e_star],
                         *[ca.vertcat(*k) for k in (k_star if k_syms else [])])
    y = ca.vertcat(*[outputs[i] for i in rows])
    return ca.Function("ipmc_sens_step", [ca.vertcat(carry, ca.vec(S)), u, p, g, dt],
                       [ca.vertcat(carry_next, ca.vec(S_next)), ca.vertcat(y, ca.vec(dy.T))])


def _sensitivity_simulator(n: int, iterations: int, n_samples: int, wrt: str, rows: tuple, laser_at_tip: bool,
                           jit: JitMode, substeps: int = 1) -> ca.Function:
    sens_step = _sensitivity_step(n, iterations, wrt, rows, laser_at_tip, jit, substeps)
    p = ca.SX.sym("p", len(PARAM_NAMES))
    g = ca.SX.sym("g", 5)
    w = p if wrt == "p" else g
    x0s = ca.SX.sym("x0", 2 * n + 8)
    c0 = _initial_carry(n, laser_at_tip)(x0s, p, g)
    init = ca.Function("ipmc_sens_init", [x0s, p, g], [ca.vertcat(c0, ca.vec(ca.jacobian(c0, w)))])

    uM = ca.MX.sym("u", 1, n_samples)
    pM = ca.MX.sym("p", len(PARAM_NAMES))
    gM = ca.MX.sym("g", 5)
    dtM = ca.MX.sym("dt")
    x0M = ca.MX.sym("x0", 2 * n + 8)
    _, Y = _blocked_record(sens_step, n_samples, init(x0M, pM, gM), uM, pM, gM, dtM)
    n_out = len(rows)
    return ca.Function("ipmc_sensitivity", [uM, pM, gM, dtM, x0M], [Y[:n_out, :], Y[n_out:, :]],
                       ["u", "p", "g", "dt", "x0"], ["y", "dy"])


#: Steps per block of `_blocked_record`.
_BLOCK = 64


def _blocked_record(step: ca.Function, n_samples: int, carry0, u, p, g, dt):
    """Outputs of ``step`` repeated over the record, and the last carry.

    ``mapaccum`` stacks the carried vector of every step; for the sensitivity
    pass that vector holds the whole state-sensitivity matrix, so the record
    is cut into blocks of `_BLOCK` steps and only block ends are stacked. A
    two-level loop also builds in a few milliseconds where one ``mapaccum``
    over the record takes about 0.1 ms per sample to build (2 s for 20 000
    samples) and evaluates no faster. The samples after the last whole block
    run in a short ``mapaccum`` of their own, so the last carry is exact.

    Returns
    -------
    (carry_final, Y)
        MX expressions: the carry after ``n_samples`` steps and the outputs
        ``[rows x n_samples]``.
    """
    blocks, rest = divmod(n_samples, _BLOCK)
    parts, carry = [], carry0
    if blocks:
        inner = step.mapaccum("ipmc_block", _BLOCK)
        c = ca.MX.sym("c", step.size1_in(0))
        ub = ca.MX.sym("ub", 1, _BLOCK)
        ps, gs, dts = ca.MX.sym("p", step.size1_in(2)), ca.MX.sym("g", 5), ca.MX.sym("dt")
        X, Yb = inner(c, ub, ps, gs, dts)
        block = ca.Function("ipmc_block_end", [c, ub, ps, gs, dts], [X[:, -1], Yb])
        Xb, Y = block.mapaccum("ipmc_blocks", blocks)(carry, u[:, :blocks * _BLOCK], p, g, dt)
        parts.append(Y)
        carry = Xb[:, -1]
    if rest:
        Xr, Yr = step.mapaccum("ipmc_rest", rest)(carry, u[:, blocks * _BLOCK:], p, g, dt)
        parts.append(Yr)
        carry = Xr[:, -1]
    return carry, ca.horzcat(*parts)
