"""The strip as a sensor: the reciprocal two-port extension of the strip model.

Bending an IPMC moves ions: with its terminals shorted it delivers a current,
left open it shows a voltage. This module adds that direction to the model of
`ipmc_opt.model` with the same parameters, plus one coupling ``gamma_s``.

Equations (per segment k; area A = W Delta, charge per area q_k, curvature kappa_k)
-----------------------------------------------------------------------------------
One energy per segment,

    U_k = (A q_k)^2 / (2 C) + (E I Delta / 2) kappa_k^2 - Gamma (A q_k) kappa_k,

gives, for Gamma = alpha_0 H, the actuation law (free strip: E I kappa_k =
alpha_0 H W q_k) and, by differentiating with respect to the charge, the
voltage the ion-charging path sees: its capacitor in series with an emf,

    i_c,k = (e_k - u_k) / R_c,        u_k = q_k / c_A - gamma_s H kappa~_k,
    kappa~_k = kappa_k - beta sigma_k,  tau dsigma_k/dt = kappa_k - sigma_k,

with kappa_k the segment's total curvature (active plus external load). The
relaxation of the emf mirrors the back-relaxation of the moment (a scalar
transfer function is its own transpose), so the two-port is reciprocal at
every frequency. ``gamma_s = alpha_0`` is the energy-consistent value and the
default; a strip that senses more strongly than it actuates has a larger one.

External load at s_d (the geometry's ``force_position``; small deflection):
a transverse force F adds F w_k / (E I) to every curvature, with the
*segment-average* lever arm w_k = (1/Delta) int_seg (s_d - s)_+ ds, and the
deflection at s_d is y = sum_k kappa_k Delta w_k. The same weights both ways
make the discrete model reciprocal; the discrete stiffness at s_d is
k_d = E I / sum_k Delta w_k^2 (-> 3 E I / s_d^3).

- imposed displacement delta(t): F = k_d (delta - y_act), y_act the deflection
  of the active curvature alone, so y(s_d) = delta exactly; quasi-static, valid
  while the record's content stays below about 0.1 f_1 (a warning says when
  it does not);
- imposed force F(t): F is first filtered by the first bending mode (as the
  actuation model filters its displacements) and then bends the strip.

Displacement and force are interpolated linearly between samples (a
zero-order hold would make the current jump at every sample); a drive
voltage keeps its zero-order hold. A record whose load starts away from zero
starts from the DC equilibrium of that load.

Electrical boundary: the terminals see a source V_s (the drive, or 0) through
a series resistance R_L >= 0 (the amplifier); "short" is R_L = 0, a number is
a finite load, and "open" is I = 0 exactly (a separate ladder sweep, not a
huge resistance). I is the current into the + terminal, V_t = V_s - R_L I
the terminal voltage (open: the voltage of the first branch node, since no
current flows through R_0). ``charge`` is the charge the branches hold,
sum_k A q_k. With these signs, +delta gives a positive short-circuit charge
and a negative open-circuit voltage.

Numerics: the time step is the actuation model's SDIRK2 scheme; inside each
implicit stage the capacitor voltages are eliminated as there, and the emf,
whose dependence on the stage charges is weak (relative 12 alpha_0 gamma_s
c_A / (E H), about 2e-4 for the reference strip), is found by a fixed number
of fixed-point sweeps (default 2, leaving a relative error near 1e-8). One
step is a pure SX graph repeated with ``mapaccum``, so every derivative is
exact for the discrete scheme.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from dataclasses import dataclass
from functools import lru_cache
from typing import Mapping

import casadi as ca
import numpy as np

from . import equations as eq
from .errors import InputError, as_real_array, check_real
from .parameters import PARAM_NAMES, Parameters
from .statics import STEADY_ITERATIONS

__all__ = ["SENSING_OUTPUTS", "SENSING_INPUTS", "LOAD_KINDS", "SMALL_DEFLECTION_WARN", "SMALL_DEFLECTION_MAX",
           "QUASI_STATIC_FRACTION", "SensingResult", "sensing_step_function", "sensing_steady_function",
           "sensing_simulator", "parse_load", "split_parameters", "dominant_frequency", "simulate_sensing",
           "sensing_steady_state"]

#: Rows of the sensing simulator's output.
SENSING_OUTPUTS = ("current", "voltage", "charge", "force", "displacement", "newton_update")
#: Entries of the sensing-parameter vector ``sp`` the CasADi functions take.
SENSING_INPUTS = ("gamma_s", "R_L")
#: Kinds of mechanical load.
LOAD_KINDS = ("displacement", "force", "none")
#: Imposed deflections above this fraction of s_d warn (small-deflection model) ...
SMALL_DEFLECTION_WARN = 0.1
#: ... and above this one are refused.
SMALL_DEFLECTION_MAX = 0.3
#: Quasi-static imposed displacement: valid while the content stays below this fraction of f_1.
QUASI_STATIC_FRACTION = 0.1
#: SDIRK2 (Alexander), as in `ipmc_opt.model`.
_GAMMA = 1.0 - 1.0 / math.sqrt(2.0)


@dataclass
class SensingResult:
    """Sampled response of the strip used as a sensor (all SI).

    Attributes
    ----------
    t : ndarray
        Time grid [s].
    current : ndarray
        Current into the + terminal [A].
    voltage : ndarray
        Terminal voltage V_t [V] (across R_0 and the strip).
    charge : ndarray
        Charge held by the branches, sum_k A q_k [C] (the charge transferred
        through the terminals into the double layers).
    force : ndarray
        Force the probe exerts on the strip at s_d [N] (0 without a load).
    displacement : ndarray
        Deflection at s_d [m] (the imposed one under imposed displacement).
    drive : ndarray
        Source voltage V_s [V] (zeros in pure sensing).
    load_ohm : float
        Series resistance of the terminals [Ohm]; ``inf`` for open circuit.
    gamma_s : float
        Sensing coupling used [V].
    newton_update : float
        Largest final Newton correction of the node voltages [V] (diagnostic).
    """

    t: np.ndarray
    current: np.ndarray
    voltage: np.ndarray
    charge: np.ndarray
    force: np.ndarray
    displacement: np.ndarray
    drive: np.ndarray
    load_ohm: float
    gamma_s: float
    newton_update: float


# ---------------------------------------------------------------------------------
# Symbolic pieces
# ---------------------------------------------------------------------------------
@dataclass
class _Ctx:
    seg: eq.Segments
    gamma_s: object
    H: object
    EI: object
    w: list          # segment-average lever arms w_k [m]
    dw: list         # Delta w_k [m^2]
    k_d: object      # discrete stiffness at s_d [N/m]
    R_L: object
    open_circuit: bool
    mode: str


def _context(p, g, sp, n: int, mode: str, open_circuit: bool) -> _Ctx:
    seg = eq.unpack(p, g, n)
    if not open_circuit:
        # the amplifier's input resistance is in series with R_0 and the first half link
        seg = dataclasses.replace(seg, links=[seg.links[0] + sp[1]] + list(seg.links[1:]))
    E = p[PARAM_NAMES.index("E")]
    W, H, s_d = g[1], g[2], g[4]
    EI = E * W * H**3 / 12
    # Delta w_k is the exact segment integral of (s_d - s)_+: the small-deflection
    # deflection at s_d of a unit curvature in segment k alone.
    dw = [eq.free_deflection_small([1 if j == k else 0 for j in range(n)], seg, s_d) for k in range(n)]
    w = [d / seg.delta for d in dw]
    k_d = EI / sum(dw[k] * w[k] for k in range(n))
    return _Ctx(seg, sp[0], H, EI, w, dw, k_d, sp[1], open_circuit, mode)


def _curvatures(q: list, r: list, load, ctx: _Ctx):
    """Total curvatures, probe force and active deflection at s_d for charges q, relaxation r and the load."""
    k_act = eq.curvature(q, r, ctx.seg)
    y_act = sum(k_act[k] * ctx.dw[k] for k in range(ctx.seg.n))
    if ctx.mode == "displacement":
        F = ctx.k_d * (load - y_act)
    elif ctx.mode == "force":
        F = load
    else:
        F = 0
    return [k_act[k] + F * ctx.w[k] / ctx.EI for k in range(ctx.seg.n)], F, y_act


def _emf(kappa: list, sigma: list, ctx: _Ctx) -> list:
    """Emf gamma_s H (kappa - beta sigma) of each ion-charging path [V]."""
    return [ctx.gamma_s * ctx.H * (kappa[k] - ctx.seg.beta * sigma[k]) for k in range(ctx.seg.n)]


def _circuit(u, g_ion, v_eff: list, ctx: _Ctx, guess: list, iterations: int):
    return eq.solve_circuit(u, g_ion, v_eff, ctx.seg, guess, iterations, open_end=ctx.open_circuit)


def _stage(v_kn, r_kn, s_kn, u, load, ctx: _Ctx, hg, guess, iterations: int, sweeps: int):
    """One implicit SDIRK stage with the emf found by fixed-point sweeps."""
    seg, n = ctx.seg, ctx.seg.n
    c = hg * seg.g_c / seg.cap
    a = hg / seg.tau
    kappa, _, _ = _curvatures([seg.c_A * x for x in v_kn], r_kn, load, ctx)
    eps = _emf(kappa, s_kn, ctx)
    update = 0
    for _ in range(sweeps):
        # charging current g_c (e - v + eps) with v eliminated: g_c/(1+c) (e - (v_kn - eps))
        e, _, update = _circuit(u, seg.g_c / (1 + c), [v_kn[k] - eps[k] for k in range(n)], ctx, guess, iterations)
        v = [(v_kn[k] + c * (e[k] + eps[k])) / (1 + c) for k in range(n)]
        q = [seg.c_A * x for x in v]
        r = [(r_kn[k] + a * q[k]) / (1 + a) for k in range(n)]
        kappa, _, _ = _curvatures(q, r, load, ctx)
        sigma = [(s_kn[k] + a * kappa[k]) / (1 + a) for k in range(n)]
        eps = _emf(kappa, sigma, ctx)
        guess = e
    return v, r, sigma, e, update


def _mode_stage(y_known, w_known, x, hg, omega, zeta):
    """Implicit stage of y'' + 2 zeta omega y' + omega^2 y = omega^2 x (closed form)."""
    w = (w_known + hg * omega**2 * (x - y_known)) / (1 + 2 * zeta * omega * hg + (hg * omega) ** 2)
    return y_known + hg * w, w


def _mode_step(y0, w0, x0, x1, h, omega, zeta):
    """SDIRK2 step of the first-mode filter, input linear in the step: (y at stage 1, y_end, y'_end)."""
    hg = _GAMMA * h
    b = (1 - _GAMMA) / _GAMMA
    y1, w1 = _mode_stage(y0, w0, x0 + _GAMMA * (x1 - x0), hg, omega, zeta)
    y2, w2 = _mode_stage(y0 + b * (y1 - y0), w0 + b * (w1 - w0), x1, hg, omega, zeta)
    return y1, y2, w2


def _carry_size(n: int) -> int:
    # v, r, sigma (3n), force mode (2), active-deflection mode (2), node voltages (n), last drive (1)
    return 4 * n + 5


def _steady(Vs, load, p, g, sp, n: int, mode: str, open_circuit: bool):
    """DC equilibrium for a constant source Vs and load: (carry, outputs) as expressions.

    At DC the charging paths carry no current (e_k = u_k), r = q and sigma =
    kappa, and the node voltages solve the leakage/faradaic ladder alone. With
    a = 12 alpha_0 (1 - beta) c_A / (E H^2) and b = gamma_s H (1 - beta):
    v = (e + b w F / (E I)) / (1 - a b), and under imposed displacement
    F = (1 - a b) k_d (delta - a sum(Delta w e) / (1 - a b)), in closed form.
    """
    ctx = _context(p, g, sp, n, mode, open_circuit)
    seg = ctx.seg
    if open_circuit:
        e, current, upd = [0] * n, 0, 0   # nothing drives the open strip: leakage empties the nodes
    else:
        e, current, upd = _circuit(Vs, 0, [0] * n, ctx, [Vs] * n, STEADY_ITERATIONS)
    a = seg.curv_per_charge * (1 - seg.beta) * seg.c_A
    b = ctx.gamma_s * ctx.H * (1 - seg.beta)
    if mode == "displacement":
        F = (1 - a * b) * ctx.k_d * load - ctx.k_d * a * sum(ctx.dw[k] * e[k] for k in range(n))
    elif mode == "force":
        F = load
    else:
        F = 0
    v = [(e[k] + b * ctx.w[k] * F / ctx.EI) / (1 - a * b) for k in range(n)]
    q = [seg.c_A * x for x in v]
    kappa, F, y_act = _curvatures(q, q, load, ctx)
    carry = ca.vertcat(*v, *q, *kappa, F, 0, y_act, 0, *e, Vs)
    voltage = e[0] if open_circuit else Vs - ctx.R_L * current
    disp = load if mode == "displacement" else y_act + F / ctx.k_d
    outputs = [current, voltage, seg.area * sum(q), F if mode != "none" else 0, disp, upd]
    return carry, outputs


def _step_expressions(carry, u, d0, d1, p, g, sp, dt, n: int, iterations: int, mode: str, open_circuit: bool,
                      substeps: int, sweeps: int):
    ctx = _context(p, g, sp, n, mode, open_circuit)
    seg = ctx.seg
    v = [carry[k] for k in range(n)]
    r = [carry[n + k] for k in range(n)]
    s = [carry[2 * n + k] for k in range(n)]
    fy, fw, ay, aw = (carry[3 * n + j] for j in range(4))
    e_prev = [carry[3 * n + 4 + k] for k in range(n)]
    du = u - carry[4 * n + 4]
    guess = [x + du for x in e_prev]

    # outputs at the sample instant with the new drive and load applied
    load0 = d0 if mode == "displacement" else fy
    q = [seg.c_A * x for x in v]
    kappa, F, _ = _curvatures(q, r, load0, ctx)
    eps = _emf(kappa, s, ctx)
    e, current, update = _circuit(u, seg.g_c, [v[k] - eps[k] for k in range(n)], ctx, guess, iterations + 4)
    voltage = e[0] if open_circuit else u - ctx.R_L * current
    if mode == "displacement":
        force, disp = F, d0
    elif mode == "force":
        force, disp = d0, ay + fy / ctx.k_d
    else:
        force, disp = 0, ay
    outputs = [current, voltage, seg.area * sum(q), force, disp]

    h = dt / substeps
    hg = _GAMMA * h
    b = (1 - _GAMMA) / _GAMMA
    om, ze = seg.omega_1, seg.zeta
    y_act0 = sum(c * ctx.dw[k] for k, c in enumerate(eq.curvature(q, r, seg)))
    for j in range(substeps):
        x0 = d0 + (d1 - d0) * (j / substeps)
        x1 = d0 + (d1 - d0) * ((j + 1) / substeps)
        if mode == "force":
            f1, f2, fw = _mode_step(fy, fw, x0, x1, h, om, ze)
            loads = (f1, f2)
            fy = f2
        else:
            loads = (x0 + _GAMMA * (x1 - x0), x1)
        v1, r1, s1, e, upd1 = _stage(v, r, s, u, loads[0], ctx, hg, e, iterations, sweeps)
        v2k = [v[k] + b * (v1[k] - v[k]) for k in range(n)]
        r2k = [r[k] + b * (r1[k] - r[k]) for k in range(n)]
        s2k = [s[k] + b * (s1[k] - s[k]) for k in range(n)]
        v, r, s, e, upd2 = _stage(v2k, r2k, s2k, u, loads[1], ctx, hg, e, iterations, sweeps)
        q = [seg.c_A * x for x in v]
        y_act1 = sum(c * ctx.dw[k] for k, c in enumerate(eq.curvature(q, r, seg)))
        _, ay, aw = _mode_step(ay, aw, y_act0, y_act1, h, om, ze)
        y_act0 = y_act1
        update = ca.fmax(update, ca.fmax(upd1, upd2))
    carry_next = ca.vertcat(*v, *r, *s, fy, fw, ay, aw, *e, u)
    return carry_next, outputs + [update]


@lru_cache(maxsize=None)
def sensing_step_function(n: int, iterations: int, mode: str, open_circuit: bool, substeps: int = 1,
                          sweeps: int = 2, jit: "bool | str" = False) -> ca.Function:
    """CasADi function of one sampling interval of the sensing model.

    ``(carry[4n + 5], u[3], p[13], g[5], sp[2], dt) -> (carry_next, y[6])`` with
    ``u = [drive V_s (held), load at t_k, load at t_k+1 (linear in between)]``,
    ``sp`` = `SENSING_INPUTS` ``[gamma_s, R_L]`` and ``y`` = `SENSING_OUTPUTS`
    at the start of the interval.

    Parameters
    ----------
    n : int
        Segments.
    iterations : int
        Newton steps per implicit stage.
    mode : str
        One of `LOAD_KINDS`.
    open_circuit : bool
        Open terminals (I = 0 exactly; ``R_L`` unused).
    substeps : int
        SDIRK2 steps per sampling interval.
    sweeps : int
        Fixed-point sweeps for the emf in each stage.
    jit : {"auto", True, False}
        As for `ipmc_opt.compile.compiled` (the model passes its own ``jit``).

    Returns
    -------
    casadi.Function
    """
    from .compile import compiled

    if mode not in LOAD_KINDS:
        raise InputError(f"load kind {mode!r}; choose one of {', '.join(LOAD_KINDS)}")
    carry = ca.SX.sym("carry", _carry_size(n))
    u = ca.SX.sym("u", 3)
    p = ca.SX.sym("p", len(PARAM_NAMES))
    g = ca.SX.sym("g", 5)
    sp = ca.SX.sym("sp", len(SENSING_INPUTS))
    dt = ca.SX.sym("dt")
    nxt, y = _step_expressions(carry, u[0], u[1], u[2], p, g, sp, dt, n, iterations, mode, open_circuit,
                               substeps, sweeps)
    step = ca.Function("ipmc_sense_step", [carry, u, p, g, sp, dt], [nxt, ca.vertcat(*y)],
                       ["carry", "u", "p", "g", "sp", "dt"], ["carry_next", "y"])
    return compiled(step, jit)


@lru_cache(maxsize=None)
def sensing_steady_function(n: int, mode: str, open_circuit: bool) -> ca.Function:
    """``(Vs, load, p, g, sp) -> y[6]``: the DC equilibrium's `SENSING_OUTPUTS` (algebraic solve).

    Parameters
    ----------
    n : int
        Segments.
    mode : str
        One of `LOAD_KINDS`.
    open_circuit : bool
        Open terminals.

    Returns
    -------
    casadi.Function
    """
    Vs, load = ca.SX.sym("Vs"), ca.SX.sym("load")
    p, g, sp = ca.SX.sym("p", len(PARAM_NAMES)), ca.SX.sym("g", 5), ca.SX.sym("sp", len(SENSING_INPUTS))
    _, y = _steady(Vs, load, p, g, sp, n, mode, open_circuit)
    return ca.Function("ipmc_sense_steady", [Vs, load, p, g, sp], [ca.vertcat(*y)])


@lru_cache(maxsize=None)
def _initial_carry(n: int, mode: str, open_circuit: bool) -> ca.Function:
    load = ca.SX.sym("load")
    p, g, sp = ca.SX.sym("p", len(PARAM_NAMES)), ca.SX.sym("g", 5), ca.SX.sym("sp", len(SENSING_INPUTS))
    carry, _ = _steady(0, load, p, g, sp, n, mode, open_circuit)
    return ca.Function("ipmc_sense_init", [load, p, g, sp], [carry])


@lru_cache(maxsize=None)
def sensing_simulator(n: int, iterations: int, n_samples: int, mode: str, open_circuit: bool, substeps: int = 1,
                      sweeps: int = 2, jit: "bool | str" = False) -> ca.Function:
    """CasADi function of a whole sensing record.

    ``(U[3 x N], p[13], g[5], sp[2], dt) -> y[6 x N]``, rows of ``U`` and ``y``
    as in `sensing_step_function`. The record starts from the DC equilibrium of
    its first load value (rest when it is zero). Differentiable in every input.

    Parameters
    ----------
    n, iterations, mode, open_circuit, substeps, sweeps, jit
        As in `sensing_step_function`.
    n_samples : int
        Samples N of the record.

    Returns
    -------
    casadi.Function
    """
    step = sensing_step_function(n, iterations, mode, open_circuit, substeps, sweeps, jit)
    acc = step.mapaccum("ipmc_sense_record", n_samples)
    U = ca.MX.sym("U", 3, n_samples)
    p, g = ca.MX.sym("p", len(PARAM_NAMES)), ca.MX.sym("g", 5)
    sp, dt = ca.MX.sym("sp", len(SENSING_INPUTS)), ca.MX.sym("dt")
    _, Y = acc(_initial_carry(n, mode, open_circuit)(U[1, 0], p, g, sp), U, p, g, sp, dt)
    return ca.Function("ipmc_sense", [U, p, g, sp, dt], [Y], ["U", "p", "g", "sp", "dt"], ["y"])


# ---------------------------------------------------------------------------------
# Numeric front end (IPMCModel.simulate_sensing delegates here)
# ---------------------------------------------------------------------------------
def parse_load(load) -> float:
    """Series resistance [Ohm] of a load: "short" -> 0, "open" -> inf, or a number of ohms >= 0.

    Parameters
    ----------
    load : str or float
        ``"short"``, ``"open"``, or a resistance in ohms (also as text).

    Returns
    -------
    float
    """
    if isinstance(load, str):
        key = load.strip().lower()
        if key == "short":
            return 0.0
        if key in ("open", "inf"):
            return math.inf
        try:
            value = float(key)
        except ValueError:
            raise InputError(f"load = {load!r} is not known; use 'short', 'open' or a resistance in ohms") from None
    elif isinstance(load, (float, np.floating)) and load == math.inf:
        return math.inf  # an open circuit given as a number (parse_load's own result)
    else:
        value = check_real("load", load, "Ohm")
    if math.isnan(value) or value < 0:
        raise InputError(f"load = {load!r} is out of range; a load resistance must be >= 0 Ohm (or 'open')")
    return value


def split_parameters(params, gamma_s=None) -> tuple[np.ndarray, float]:
    """Parameter vector and sensing coupling gamma_s [V] (default: alpha_0, the reciprocal value).

    Parameters
    ----------
    params : Parameters, mapping or None
        The strip parameters; ``gamma_s`` is read from a `Parameters` (its
        entry, tied to alpha_0 unless set) or from a mapping's ``"gamma_s"``.
    gamma_s : float, optional
        Sensing coupling [V]; overrides the one in ``params``.

    Returns
    -------
    (p, gamma_s) : tuple
    """
    from .model import as_parameter_vector

    if isinstance(params, Parameters):
        gamma_s = params["gamma_s"] if gamma_s is None else gamma_s
    elif isinstance(params, Mapping) and "gamma_s" in params:
        params = dict(params)
        from_map = params.pop("gamma_s")
        gamma_s = from_map if gamma_s is None else gamma_s
    p = as_parameter_vector(params)
    if gamma_s is None:
        return p, float(p[PARAM_NAMES.index("alpha_0")])
    g = check_real("gamma_s", gamma_s, "V")
    if not 0 <= g <= 100:
        raise InputError(f"gamma_s = {gamma_s!r} is out of range; allowed [0, 100] V")
    return p, g


def _check_channel(name: str, values, t: np.ndarray, unit: str) -> np.ndarray:
    x = as_real_array(name, values)
    if x.shape != t.shape:
        raise InputError(f"{name} has shape {x.shape} but t has shape {t.shape}; they must match")
    bad = np.flatnonzero(~np.isfinite(x))
    if bad.size:
        raise InputError(f"{name}[{bad[0]}] = {float(x[bad[0]])!r} is not finite; it must be finite numbers [{unit}]")
    return x


def dominant_frequency(t: np.ndarray, x: np.ndarray, fraction: float = 0.99) -> float:
    """Frequency [Hz] below which ``fraction`` of the signal's varying energy lies (0 for a constant).

    Parameters
    ----------
    t, x : ndarray
        Uniform time grid [s] and signal.
    fraction : float
        Share of the energy (default 0.99).

    Returns
    -------
    float
    """
    X = np.abs(np.fft.rfft(x - np.mean(x))) ** 2
    total = float(np.sum(X))
    if total <= 0:
        return 0.0
    f = np.fft.rfftfreq(x.size, d=float(t[1] - t[0]))
    return float(f[int(np.searchsorted(np.cumsum(X) / total, fraction))])


def simulate_sensing(model, t, displacement=None, force=None, load="short", drive=None, params=None,
                     gamma_s=None, geometry=None) -> SensingResult:
    """Simulate the strip as a sensor (see `ipmc_opt.model.IPMCModel.simulate_sensing`).

    Parameters
    ----------
    model : IPMCModel
        Supplies n, Newton steps, sub-steps and the default geometry.
    t, displacement, force, load, drive, params, gamma_s, geometry
        As in `IPMCModel.simulate_sensing`.

    Returns
    -------
    SensingResult
    """
    from .model import check_time_and_input

    if displacement is not None and force is not None:
        raise InputError("give either displacement or force (the probe imposes one of them), not both")
    R_L = parse_load(load)
    open_circuit = math.isinf(R_L)
    t, u, dt = check_time_and_input(t, np.zeros(np.shape(t)) if drive is None else drive)
    if drive is not None and open_circuit:
        raise InputError("a drive voltage needs a closed circuit: use load='short' or a sense resistance in ohms, "
                         "not 'open'")
    if displacement is None and force is None and drive is None:
        raise InputError("nothing drives the strip: give displacement, force or drive")
    geometry = geometry or model.geometry
    p, gs = split_parameters(params, gamma_s)
    g = geometry.vector()
    s_d = float(geometry.force_position)
    if displacement is not None:
        mode, x = "displacement", _check_channel("displacement", displacement, t, "m")
    elif force is not None:
        mode, x = "force", _check_channel("force", force, t, "N")
    else:
        mode, x = "none", np.zeros_like(t)
    if mode != "none":
        k_d = float(_context(p, g, [gs, 0.0], model.n, mode, False).k_d)
        peak = float(np.max(np.abs(x))) * (1.0 if mode == "displacement" else 1.0 / k_d)
        ratio = peak / s_d
        what = "imposed displacement" if mode == "displacement" else "deflection under the imposed force"
        if ratio > SMALL_DEFLECTION_MAX:
            raise InputError(f"the {what} reaches {1e3 * peak:.3g} mm, {100 * ratio:.3g} % of the load position "
                             f"{1e3 * s_d:.3g} mm; the sensing model is small-deflection (at most "
                             f"{100 * SMALL_DEFLECTION_MAX:g} %); is the amplitude in millimetres?")
        if ratio > SMALL_DEFLECTION_WARN:
            warnings.warn(f"the {what} reaches {1e3 * peak:.3g} mm, {100 * ratio:.3g} % of the load position "
                          f"{1e3 * s_d:.3g} mm; the small-deflection sensing model is accurate to about "
                          f"{100 * SMALL_DEFLECTION_WARN:g} %", RuntimeWarning, stacklevel=3)
    if mode == "displacement":
        f1 = model.first_mode_frequency(params={k: v for k, v in zip(PARAM_NAMES, p)}, geometry=geometry) / (2 * np.pi)
        f_content = dominant_frequency(t, x)
        if f_content > QUASI_STATIC_FRACTION * f1:
            warnings.warn(f"the imposed displacement has content up to {f_content:.3g} Hz, above "
                          f"{QUASI_STATIC_FRACTION:g} f_1 = {QUASI_STATIC_FRACTION * f1:.3g} Hz; the quasi-static "
                          "reaction force is off by about (f/f_1)^2 there", RuntimeWarning, stacklevel=3)
    U = np.vstack([u, x, np.append(x[1:], x[-1])])
    sim = sensing_simulator(model.n, model.newton_iterations, t.size, mode, open_circuit, model.substeps,
                            jit=model.jit)
    y = np.asarray(sim(U, p, g, [gs, 0.0 if open_circuit else R_L], dt))
    rows = {name: y[i] for i, name in enumerate(SENSING_OUTPUTS)}
    if not np.all(np.isfinite(y[:5])):
        from .errors import NumericalError
        raise NumericalError("the sensing simulation produced non-finite values; check the parameters and the load")
    return SensingResult(t=t, current=rows["current"], voltage=rows["voltage"], charge=rows["charge"],
                         force=rows["force"], displacement=rows["displacement"], drive=u, load_ohm=R_L,
                         gamma_s=gs, newton_update=float(np.max(rows["newton_update"])))


def sensing_steady_state(model, displacement: float = 0.0, force: float | None = None, load="short",
                         drive: float = 0.0, params=None, gamma_s=None, geometry=None) -> dict[str, float]:
    """DC equilibrium of the strip under a constant load and drive (algebraic solve).

    Parameters
    ----------
    model : IPMCModel
        Supplies n and the default geometry.
    displacement : float
        Imposed displacement at s_d [m] (used unless ``force`` is given).
    force : float, optional
        Imposed force at s_d [N] instead.
    load : str or float
        "short", "open" or ohms.
    drive : float
        Source voltage [V].
    params, gamma_s, geometry
        As in `simulate_sensing`.

    Returns
    -------
    dict
        `SENSING_OUTPUTS` names -> values [SI].
    """
    R_L = parse_load(load)
    open_circuit = math.isinf(R_L)
    drive = check_real("drive", drive, "V")
    if open_circuit and drive != 0:
        raise InputError("a drive voltage needs a closed circuit: use load='short' or ohms, not 'open'")
    mode, value = ("force", check_real("force", force, "N")) if force is not None else \
        ("displacement", check_real("displacement", displacement, "m"))
    p, gs = split_parameters(params, gamma_s)
    g = (geometry or model.geometry).vector()
    y = np.asarray(sensing_steady_function(model.n, mode, open_circuit)(
        drive, value, p, g, [gs, 0.0 if open_circuit else R_L])).ravel()
    return {name: float(y[i]) for i, name in enumerate(SENSING_OUTPUTS)}
