"""Force-compliant surgical cutting tool with integrated force sensing (docs/devices.md (f)).

The strip carries a blade at its contact point s_f; the tissue surface sits a
``gap`` in front of the blade at rest, so the blade depth is ``z = y - gap``
for a blade deflection y.

Tissue (a standard soft-tissue cutting law). Ahead of the blade the tissue is
an elastic, stiffening spring over the indentation ``delta = max(z - z_c, 0)``
in front of the cut depth z_c:

    F_t = k_0 delta + k_2 delta^2.

The cut advances (z_c grows, irreversibly) when the force reaches the cutting
resistance ``F_c + f_d z_c``: the fracture threshold F_c plus a constant
cutting force per depth f_d (friction on the blade flanks grows with the cut
depth). So under monotone loading the force-depth curve is the spring up to
F_c and then rises by f_d per metre of cut, and a commanded force F > F_c cuts
to the depth ``z_c = (F - F_c)/f_d`` (plus the elastic indentation): force
control sets the cutting depth. The cut update has a closed form
(`_tissue`), so the whole chain stays a smooth-almost-everywhere CasADi graph.

Blade dynamics: the strip's first bending mode with the blade mass added,
``(m_1 + m_blade) y'' = k_b (y_free(t) - y) - c y' - F_t`` with modal mass
m_1 = k_b / omega_1^2 and c = 2 zeta sqrt(k_b m_1) from the strip parameters;
y_free(t) comes from the strip's own fixed-step model.

Sensing: a strain gauge on a stiff flexure carrying the blade (stiff compared
with k_b, so its compliance is neglected) reads the contact force through the
bridge: strain ``eps = 6 F l_g / (E_g b_g h_g^2)``, bridge output ``GF eps
V_ex / 4``, amplified, low-pass filtered (cut-off f_s) and calibrated back to
newtons; the plant output is this measured force, with optional gauge noise.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from functools import lru_cache

import casadi as ca
import numpy as np

from ipmc_opt import equations as eq
from ipmc_opt.errors import InputError, check_positive, check_range
from ipmc_opt.model import check_time_and_input
from ipmc_opt.parameters import PARAM_NAMES

from .device import SampledDevice
from .strip import StripActuator, _dynamic_step, check_state

__all__ = ["TISSUE_FIELDS", "TOOL_FIELDS", "SUBSTEPS", "Tissue", "StrainGauge", "CuttingResponse", "SurgicalTool"]

#: Order of the tissue vector of the CasADi functions.
TISSUE_FIELDS = ("k_0", "k_2", "cut_force", "cut_force_per_depth")
#: Order of the tool vector (blade, gap, gauge).
TOOL_FIELDS = ("gap", "blade_mass", "gauge_cutoff")
#: Blade sub-steps per strip sample (semi-implicit Euler).
SUBSTEPS = 10


@dataclass(frozen=True)
class Tissue:
    """Force-depth cutting law of the tissue (SI).

    The default values (`Tissue.default`) are illustrative, not
    measurements: they live with their units and provenance in the tool's
    specification ``design/spec_files/surgical.toml`` (section ``[tissue]``).

    Parameters
    ----------
    k_0 : float
        Initial stiffness of the indentation spring [N/m].
    k_2 : float
        Stiffening coefficient [N/m^2].
    cut_force : float
        Cutting threshold F_c [N].
    cut_force_per_depth : float
        Extra cutting force per metre of cut depth f_d [N/m] (> 0).
    """

    k_0: float
    k_2: float
    cut_force: float
    cut_force_per_depth: float

    @classmethod
    def default(cls, spec=None) -> "Tissue":
        """The tissue of a surgical-tool specification (default: the shipped, illustrative one).

        Parameters
        ----------
        spec : design.specs.Spec, optional
            A ``surgical`` specification.

        Returns
        -------
        Tissue
        """
        from .specs import load_spec

        spec = load_spec("surgical") if spec is None else spec
        return cls(**{f: float(spec["tissue"][f]) for f in TISSUE_FIELDS})

    def __post_init__(self) -> None:
        check_range("k_0", self.k_0, 0.0, math.inf, unit="N/m")
        check_range("k_2", self.k_2, 0.0, math.inf, unit="N/m^2")
        if self.k_0 + self.k_2 <= 0:
            raise InputError("tissue k_0 and k_2 are both 0; the tissue needs some stiffness")
        check_positive("cut_force", self.cut_force, "N")
        check_positive("cut_force_per_depth", self.cut_force_per_depth, "N/m")

    def vector(self) -> np.ndarray:
        """Values in `TISSUE_FIELDS` order."""
        return np.array([getattr(self, f) for f in TISSUE_FIELDS], dtype=float)

    def indentation(self, force):
        """Elastic indentation [m] carrying ``force`` [N] (inverse of the spring)."""
        F = np.maximum(np.asarray(force, dtype=float), 0.0)
        return 2 * F / (self.k_0 + np.sqrt(self.k_0**2 + 4 * self.k_2 * F))

    def depth_at_force(self, force):
        """Blade depth [m] at ``force`` [N] under monotone loading (cut depth plus indentation)."""
        F = np.asarray(force, dtype=float)
        cut = np.maximum(F - self.cut_force, 0.0) / self.cut_force_per_depth
        return cut + self.indentation(F)

    def cut_depth_at_force(self, force):
        """Cut depth z_c [m] once the force ``force`` [N] has been reached (monotone loading)."""
        return np.maximum(np.asarray(force, dtype=float) - self.cut_force, 0.0) / self.cut_force_per_depth


@dataclass(frozen=True)
class StrainGauge:
    """Strain-gauge force sensor on the blade flexure (SI).

    Parameters
    ----------
    flexure_length, flexure_width, flexure_thickness : float
        Gauge distance from the load l_g, flexure width b_g and thickness h_g [m].
    flexure_modulus : float
        E_g [Pa] (steel by default).
    gauge_factor : float
        GF [-].
    excitation : float
        Bridge excitation V_ex [V].
    amplifier_gain : float
        Gain of the bridge amplifier [-].
    cutoff : float
        Amplifier low-pass cut-off f_s [Hz].
    noise_std : float
        Output noise, standard deviation [V] at the amplifier output.
    """

    flexure_length: float = 5e-3
    flexure_width: float = 2e-3
    flexure_thickness: float = 50e-6
    flexure_modulus: float = 200e9
    gauge_factor: float = 2.0
    excitation: float = 5.0
    amplifier_gain: float = 1000.0
    cutoff: float = 50.0
    noise_std: float = 0.0

    def __post_init__(self) -> None:
        for f in ("flexure_length", "flexure_width", "flexure_thickness", "flexure_modulus", "gauge_factor",
                  "excitation", "amplifier_gain", "cutoff"):
            check_positive(f, getattr(self, f))
        check_range("noise_std", self.noise_std, 0.0, math.inf, unit="V")

    @property
    def sensitivity(self) -> float:
        """Amplifier output per newton [V/N]."""
        strain_per_newton = 6 * self.flexure_length / (self.flexure_modulus * self.flexure_width * self.flexure_thickness**2)
        return self.amplifier_gain * self.gauge_factor * self.excitation / 4 * strain_per_newton

    @property
    def force_noise(self) -> float:
        """Noise of the calibrated force reading [N]."""
        return self.noise_std / self.sensitivity


@dataclass
class CuttingResponse:
    """Time response of the tool (SI).

    Attributes
    ----------
    t, voltage : ndarray
        Time [s] and drive voltage [V].
    measured_force : ndarray
        Strain-gauge force reading [N] (filtered, with noise if any).
    force : ndarray
        True contact force [N].
    depth, cut_depth : ndarray
        Blade depth z and cut depth z_c [m].
    reference : ndarray or None
        Commanded force [N] (closed loop only).
    """

    t: np.ndarray
    voltage: np.ndarray
    measured_force: np.ndarray
    force: np.ndarray
    depth: np.ndarray
    cut_depth: np.ndarray
    reference: np.ndarray | None = None

    def to_dict(self) -> dict:
        """JSON-ready dict (lists of floats)."""
        return {k: (None if v is None else np.asarray(v).tolist()) for k, v in asdict(self).items()}


class SurgicalTool(SampledDevice):
    """IPMC strip with a blade cutting tissue, with strain-gauge force sensing.

    Parameters
    ----------
    strip : StripActuator
        Driving strip (blade at its force position).
    tissue : Tissue, optional
        Cutting law (default `Tissue.default()`, the illustrative tissue of the shipped spec).
    gauge : StrainGauge, optional
        Force sensor (default `StrainGauge()`).
    gap : float
        Blade-to-tissue distance at rest [m] (>= 0).
    blade_mass : float
        Mass of blade and flexure [kg].

    Notes
    -----
    A `design.device.SampledDevice`: constants = tissue then tool vector;
    the cut depth (state ``n_states - 2``) is a pure memory (`memory_states`).
    """

    outputs = ("measured_force", "force", "depth", "cut_depth", "current")
    output_units = ("N", "N", "m", "m", "A")
    substeps = SUBSTEPS

    def __init__(self, strip: StripActuator, tissue: Tissue | None = None, gauge: StrainGauge | None = None,
                 gap: float = 0.0, blade_mass: float = 20e-6) -> None:
        if not isinstance(strip, StripActuator):
            raise InputError(f"strip must be a design.StripActuator, got {type(strip).__name__}")
        self.strip = strip
        self.tissue = tissue or Tissue.default()
        self.gauge = gauge or StrainGauge()
        self.gap = check_range("gap", gap, 0.0, math.inf, unit="m")
        self.blade_mass = check_range("blade_mass", blade_mass, 0.0, math.inf, unit="kg")

    def __repr__(self) -> str:
        return f"SurgicalTool({self.tissue!r}, gap={self.gap!r})"

    @property
    def memory_states(self) -> tuple[int, ...]:
        """The cut depth z_c: irreversible, so its linearised pole is z = 1 whatever the loop."""
        return (self.n_states - 2,)

    @property
    def tool_vector(self) -> np.ndarray:
        """Values in `TOOL_FIELDS` order."""
        return np.array([self.gap, self.blade_mass, self.gauge.cutoff])

    # ---- statics -------------------------------------------------------------------
    def voltage_for_force(self, force, iterations: int = 30) -> np.ndarray:
        """Static voltage [V] that holds contact force ``force`` [N] after monotone loading.

        Blade at ``gap + depth_at_force(F)``, strip force law
        ``k_b (y_free(V) - y) = F`` solved for V by Newton on the CasADi chain.
        """
        F = np.atleast_1d(np.asarray(force, dtype=float))
        y = self.gap + self.tissue.depth_at_force(F)
        target = y + F / self.strip.k_b
        f = self.strip.static_function()
        V = ca.SX.sym("V")
        yf = f.call({"V": V, "p": self.strip.p_vector, "g": self.strip.g_vector})["y_free"]
        newton = ca.Function("n", [V], [yf, ca.jacobian(yf, V)])
        v = target / max(float(self.strip.static_response(1.0).y_free), 1e-30)
        for _ in range(iterations):
            val, der = (np.asarray(a, float).ravel() for a in newton.map(v.size)(v.reshape(1, -1)))
            v = v - (val - target) / der
        return v

    def static_gain(self, force) -> np.ndarray:
        """Local voltage-to-force gain dF/dV [N/V] at the equilibrium holding ``force`` [N].

        The strip (k_b) works against the tissue's tangent stiffness: the
        elastic k_0 + 2 k_2 delta below the cutting threshold, in series with
        the cutting resistance f_d above it. The gain falls as the force (and
        the tissue stiffness) rises, so a fixed PI is tuned for one force
        only: the reason the force loop is gain scheduled.
        """
        F = np.atleast_1d(np.asarray(force, dtype=float))
        V = self.voltage_for_force(F)
        f = self.strip.static_function()
        Vs = ca.SX.sym("V")
        yf = f.call({"V": Vs, "p": self.strip.p_vector, "g": self.strip.g_vector})["y_free"]
        dy = ca.Function("d", [Vs], [ca.jacobian(yf, Vs)]).map(V.size)
        dy_dV = np.asarray(dy(V.reshape(1, -1)), float).ravel()
        tis = self.tissue
        k_el = tis.k_0 + 2 * tis.k_2 * tis.indentation(F)
        k_t = np.where(F > tis.cut_force, 1 / (1 / k_el + 1 / tis.cut_force_per_depth), k_el)
        k_b = self.strip.k_b
        return dy_dV * k_b * k_t / (k_b + k_t)

    # ---- dynamics (the `SampledDevice` protocol) ---------------------------------------
    @staticmethod
    def build_step(n: int, iterations: int) -> ca.Function:
        """Plant step ``(x, u, c[7], p, g, dt) -> (x_next, y)``, ``c`` = tissue (`TISSUE_FIELDS`) then tool (`TOOL_FIELDS`).

        State: strip step state, then blade y, y', cut depth z_c, gauge
        filter state. ``y = [measured force, true force, depth, cut depth,
        current]`` at the start of the interval (the measured force is a
        filter state, so a controller reads it before choosing u).
        Noise-free; `simulate` adds gauge noise. Pure SX.
        """
        return _tool_step(n, iterations)

    def constants(self) -> np.ndarray:
        """Tissue vector then tool vector (`TISSUE_FIELDS` + `TOOL_FIELDS`), SI."""
        return np.concatenate([self.tissue.vector(), self.tool_vector])

    @property
    def natural_frequency(self) -> float:
        """Highest blade frequency: strip plus the tissue's tangent stiffness at the strip's 3 V blocked force [rad/s]."""
        seg = eq.unpack(self.strip.p_vector, self.strip.g_vector, self.strip.n_segments)
        k_b = self.strip.k_b
        mass = k_b / float(seg.omega_1) ** 2 + self.blade_mass  # modal mass, as in the step
        F_max = float(abs(self.strip.static_response(3.0).blocked_force))
        k_t = self.tissue.k_0 + 2 * self.tissue.k_2 * float(self.tissue.indentation(F_max))
        return math.sqrt((k_b + k_t) / mass)

    def _response(self, t, u, Y, x_final, rng: np.random.Generator | None = None) -> CuttingResponse:
        meas = Y[0] + self._noise(t.size, rng)
        return CuttingResponse(t=t, voltage=u, measured_force=meas, force=Y[1], depth=Y[2], cut_depth=Y[3])

    def closed_loop_function(self, n_samples: int) -> ca.Function:
        """Force-controlled cutting over ``n_samples`` samples, as one CasADi Function.

        ``(x0, r[1xN], kp[1xN], ki[1xN], noise[1xN], c, p, g, dt, v_max) ->
        (y[6xN], x_final)`` with ``c`` = `constants`. A discrete PI ``u = kp e + I`` on the measured
        force (``e = r - F_meas``, ``I`` the sum of ``ki e dt``, so scheduled
        gain changes are bumpless) with the
        output clamped to +-v_max and a conditional-integration anti-windup.
        Gains are sequences, so a gain schedule is simply passed in (see
        `scheduled_gains`); rows of y: measured force, true force, depth, cut
        depth, current, voltage. Differentiable in the gains (IFT with
        algorithmic gradients).
        """
        return _closed_loop(self.strip.n_segments, self.strip.model.newton_iterations, int(n_samples))

    def scheduled_gains(self, reference, bandwidth: float = 0.5, ki_ratio: float | None = None):
        """PI gains scheduled on the commanded force.

        ``kp = 0.2 / G(F_ref)`` and ``ki = 2 pi bandwidth / G(F_ref)`` with
        G the local static gain `static_gain`: the loop gain (and so the
        closed-loop speed) then stays the same at every force, which a fixed
        PI cannot do because G varies with the tissue stiffness.

        Parameters
        ----------
        reference : array_like
            Commanded force per sample [N].
        bandwidth : float
            Target integral crossover [Hz].
        ki_ratio : float, optional
            Override kp as ``ki / ki_ratio`` [s].

        Returns
        -------
        kp, ki : ndarray
            Gains per sample [V/N], [V/(N s)].
        """
        r = np.asarray(reference, dtype=float)
        levels, inverse = np.unique(np.maximum(r, 1e-9), return_inverse=True)
        G = self.static_gain(levels)[inverse]
        ki = 2 * math.pi * check_positive("bandwidth", bandwidth, "Hz") / G
        kp = 0.2 / G if ki_ratio is None else ki / check_positive("ki_ratio", ki_ratio, "s")
        return kp.reshape(r.shape), ki.reshape(r.shape)

    def force_control(self, t, reference, kp=None, ki=None, voltage_limit: float = 3.0, x0=None,
                      rng: np.random.Generator | None = None) -> CuttingResponse:
        """Force-controlled cutting with a PI (gain scheduled by default).

        Parameters
        ----------
        t : array_like
            Uniform sample times [s].
        reference : array_like
            Commanded force per sample [N].
        kp, ki : float or array_like, optional
            PI gains (scalars or per-sample schedules); default `scheduled_gains`.
        voltage_limit : float
            Drive clamp [V] (<= 3).
        x0 : ndarray, optional
            Initial state.
        rng : numpy Generator, optional
            Gauge noise source.
        """
        t, r, dt = check_time_and_input(t, reference)
        self.check_step(dt)
        vmax = check_range("voltage_limit", voltage_limit, 0.0, 3.0, unit="V")
        if kp is None or ki is None:
            kp_s, ki_s = self.scheduled_gains(r)
            kp = kp_s if kp is None else kp
            ki = ki_s if ki is None else ki
        kp = np.broadcast_to(np.asarray(kp, float), r.shape)
        ki = np.broadcast_to(np.asarray(ki, float), r.shape)
        noise = self._noise(t.size, rng)
        Y, _ = self.closed_loop_function(t.size)(check_state(x0, self.n_states), r[None, :], kp[None, :], ki[None, :],
                                                 noise[None, :], self.constants(), self.strip.p_vector,
                                                 self.strip.g_vector, dt, vmax)
        Y = np.asarray(Y)
        return CuttingResponse(t=t, voltage=Y[5], measured_force=Y[0] + noise, force=Y[1], depth=Y[2],
                               cut_depth=Y[3], reference=r)

    # ---- helpers ---------------------------------------------------------------------
    def _noise(self, n: int, rng) -> np.ndarray:
        if self.gauge.noise_std == 0:
            return np.zeros(n)
        rng = np.random.default_rng() if rng is None else rng
        return rng.normal(0.0, self.gauge.force_noise, n)


# ---------------------------------------------------------------------------------
def _tissue(z, z_c, tis):
    """Cut update and contact force: (z_c_new, F) for blade depth z and previous cut depth z_c."""
    k_0, k_2, F_c, f_d = (tis[i] for i in range(4))
    # Indentation at which the spring balances the cutting resistance F_c + f_d (z - delta):
    # k_2 delta^2 + (k_0 + f_d) delta - (F_c + f_d z) = 0, in the cancellation-free form.
    a = k_0 + f_d
    c = F_c + f_d * z
    delta_cut = 2 * c / (a + ca.sqrt(a**2 + 4 * k_2 * ca.fmax(c, 0)))
    z_c_new = ca.fmax(z_c, z - delta_cut)
    delta = ca.fmax(z - z_c_new, 0)
    return z_c_new, k_0 * delta + k_2 * delta**2


@lru_cache(maxsize=None)
def _tool_step(n: int, iterations: int) -> ca.Function:
    strip_step = _dynamic_step(n, iterations)
    ns = strip_step.size1_in(0)
    x = ca.SX.sym("x", ns + 4)
    u = ca.SX.sym("u")
    c_all = ca.SX.sym("c", len(TISSUE_FIELDS) + len(TOOL_FIELDS))
    tis, tool = c_all[:len(TISSUE_FIELDS)], c_all[len(TISSUE_FIELDS):]
    p = ca.SX.sym("p", len(PARAM_NAMES))
    g = ca.SX.sym("g", 5)
    dt = ca.SX.sym("dt")
    gap, m_blade, f_s = tool[0], tool[1], tool[2]
    xs_next, y_free, _, current = strip_step(x[:ns], u, p, g, dt)
    seg = eq.unpack(p, g, n)
    k_b = seg.stiffness_force
    m_1 = k_b / seg.omega_1**2
    mass = m_1 + m_blade
    c = 2 * seg.zeta * ca.sqrt(k_b * m_1)
    y, w, z_c, meas = x[ns], x[ns + 1], x[ns + 2], x[ns + 3]
    _, F0 = _tissue(y - gap, z_c, tis)
    h = dt / SUBSTEPS
    F_avg = 0
    for _ in range(SUBSTEPS):
        z_c, F = _tissue(y - gap, z_c, tis)
        w = (w + h * (k_b * (y_free - y) - F) / mass) / (1 + h * c / mass)
        y = y + h * w
        F_avg = F_avg + F / SUBSTEPS
    # Gauge amplifier: first-order low-pass of the force over the sample (exact for a held input).
    a = 1 - ca.exp(-2 * ca.pi * f_s * dt)
    meas_next = meas + a * (F_avg - meas)
    y_out = ca.vertcat(x[ns + 3], F0, x[ns] - gap, x[ns + 2], current)
    return ca.Function("tool_step", [x, u, c_all, p, g, dt], [ca.vertcat(xs_next, y, w, z_c, meas_next), y_out],
                       ["x", "u", "c", "p", "g", "dt"], ["x_next", "y"])


@lru_cache(maxsize=None)
def _closed_loop(n: int, iterations: int, N: int) -> ca.Function:
    step = _tool_step(n, iterations)
    nx = step.size1_in(0)
    x = ca.SX.sym("x", nx + 1)   # plant state + integral term of the PI [V]
    r, kp, ki, noise = (ca.SX.sym(s) for s in ("r", "kp", "ki", "noise"))
    c = ca.SX.sym("c", step.size1_in(2))
    p = ca.SX.sym("p", len(PARAM_NAMES))
    g = ca.SX.sym("g", 5)
    dt, vmax = ca.SX.sym("dt"), ca.SX.sym("v_max")
    # The measured force at the start of the interval is the gauge filter state (last plant state).
    e = r - (x[nx - 1] + noise)
    integ = x[nx]
    # The state integrates ki*e (not e), so a scheduled change of ki does not bump the drive.
    u_raw = kp * e + integ + ki * e * dt
    u = ca.fmin(ca.fmax(u_raw, -vmax), vmax)
    # Integrate only while the drive is not saturated in the error's direction.
    saturated = ca.logic_or(ca.logic_and(u_raw > vmax, e > 0), ca.logic_and(u_raw < -vmax, e < 0))
    integ_next = ca.if_else(saturated, integ, integ + ki * e * dt)
    x_next, y = step(x[:nx], u, c, p, g, dt)
    body = ca.Function("cut_loop_step", [x, r, kp, ki, noise, c, p, g, dt, vmax],
                       [ca.vertcat(x_next, integ_next), ca.vertcat(y[:5], u)])
    acc = body.mapaccum("cut_loop", N)
    X0 = ca.MX.sym("x0", nx)
    R, KP, KI, NZ = (ca.MX.sym(s, 1, N) for s in ("r", "kp", "ki", "noise"))
    C = ca.MX.sym("c", step.size1_in(2))
    P, G = ca.MX.sym("p", len(PARAM_NAMES)), ca.MX.sym("g", 5)
    DT, VM = ca.MX.sym("dt"), ca.MX.sym("v_max")
    Xs, Y = acc(ca.vertcat(X0, 0), R, KP, KI, NZ, C, P, G, DT, VM)
    return ca.Function("cut_closed_loop", [X0, R, KP, KI, NZ, C, P, G, DT, VM], [Y, Xs[:nx, -1]],
                       ["x0", "r", "kp", "ki", "noise", "c", "p", "g", "dt", "v_max"], ["y", "x_final"])
