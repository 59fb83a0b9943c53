"""Robotic rotary finger joint driven by an IPMC strip (docs/devices.md (b)).

Mechanism: the strip's contact point (its force position s_f, normally the
tip) drives a lever of arm ``r_j`` about the finger joint through a pin in a
slot, so the contact point's transverse position is ``y = r_j sin(phi)`` and
a strip force F (transverse) gives the joint torque ``F r_j cos(phi)``. The
finger (inertia J_f about the joint, length l_f) is loaded by a joint spring
k_j, viscous damping c_j and a fingertip force F_tip normal to the finger:

    J_f phi'' = F r_j cos(phi) - k_j phi - c_j phi' - F_tip l_f,
    F = k_b (y_drive - r_j sin(phi)).

``y_drive`` is the strip's unloaded position of the contact point: with
``large_deflection=True`` (default) the arc-chain tip deflection y_L, which
saturates as the strip curls, otherwise the small-deflection y_free. The
large tip motion, the lever's sin/cos and the faradaic/electrode losses make
the voltage-to-angle gain d(phi)/dV depend on the operating point, which is
why the finger controller is gain scheduled (docs/tuning.md).

The static equilibrium (phi'' = phi' = 0) is solved by Newton's method inside
the CasADi graph, so d(phi)/dV and every design derivative are exact; the
plant step (`FingerJoint.step_function`) couples the strip's own fixed-step
integrator to the finger dynamics and is what a closed loop evaluates.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from functools import lru_cache

import casadi as ca
import numpy as np

from ipmc_opt.errors import InputError, check_positive, check_range
from ipmc_opt.parameters import PARAM_NAMES

from .device import SampledDevice
from .strip import StripActuator, _voltage_array, static_function

__all__ = ["FINGER_FIELDS", "EQUILIBRIUM_ITERATIONS", "SUBSTEPS", "FingerEquilibrium", "FingerResponse",
           "FingerJoint"]

#: Order of the mechanism vector ``m`` the finger's CasADi functions take.
FINGER_FIELDS = ("lever_arm", "joint_stiffness", "joint_damping", "inertia", "finger_length", "tip_force")
#: Newton steps of the equilibrium solve (quadratic convergence from the linear solution).
EQUILIBRIUM_ITERATIONS = 10
#: Sub-steps of the finger dynamics per strip sample (semi-implicit Euler).
SUBSTEPS = 8


@dataclass
class FingerEquilibrium:
    """Static finger response at given voltages (SI).

    Attributes
    ----------
    voltage : ndarray
        Drive voltage [V].
    angle : ndarray
        Joint angle phi [rad].
    gain : ndarray
        Voltage-to-angle gain d(phi)/dV [rad/V] (exact derivative).
    contact_force : ndarray
        Strip force on the lever [N].
    y_drive : ndarray
        Unloaded position of the strip's contact point [m].
    """

    voltage: np.ndarray
    angle: np.ndarray
    gain: np.ndarray
    contact_force: np.ndarray
    y_drive: np.ndarray

    def to_dict(self) -> dict:
        """JSON-ready dict (lists of floats)."""
        return {k: np.asarray(v).tolist() for k, v in asdict(self).items()}

    def __str__(self) -> str:
        lines = ["Finger joint equilibrium", f"{'V [V]':>8} {'phi [deg]':>10} {'dphi/dV [deg/V]':>16} {'F [uN]':>9}"]
        for v, a, g, f in zip(*(np.atleast_1d(x) for x in (self.voltage, self.angle, self.gain, self.contact_force))):
            lines.append(f"{v:8.3g} {math.degrees(a):10.4g} {math.degrees(g):16.4g} {1e6 * f:9.4g}")
        return "\n".join(lines)


@dataclass
class FingerResponse:
    """Time response of the finger joint (SI).

    Attributes
    ----------
    t, voltage : ndarray
        Time [s] and drive voltage [V] (held over each sample).
    angle, angular_velocity : ndarray
        Joint angle [rad] and rate [rad/s] at the sample instants.
    contact_force : ndarray
        Strip force on the lever [N] at the sample instants.
    current : ndarray
        Drawn current [A].
    """

    t: np.ndarray
    voltage: np.ndarray
    angle: np.ndarray
    angular_velocity: np.ndarray
    contact_force: np.ndarray
    current: np.ndarray

    def to_dict(self) -> dict:
        """JSON-ready dict (lists of floats)."""
        return {k: np.asarray(v).tolist() for k, v in asdict(self).items()}


class FingerJoint(SampledDevice):
    """IPMC-driven rotary finger joint.

    Parameters
    ----------
    strip : StripActuator
        The driving strip (contact point = its force position).
    lever_arm : float
        Lever arm r_j from the joint to the strip's contact [m].
    joint_stiffness : float
        Joint spring k_j [N m/rad] (>= 0).
    joint_damping : float
        Joint viscous damping c_j [N m s/rad] (>= 0).
    inertia : float
        Finger inertia about the joint J_f [kg m^2].
    finger_length : float
        Joint-to-fingertip length l_f [m].
    tip_force : float, optional
        Fingertip force F_tip [N] opposing positive phi (default 0).
    large_deflection : bool, optional
        Drive with the large-deflection tip position (default True).

    Notes
    -----
    A `design.device.SampledDevice`: state = strip step state + (phi, phi'),
    constants = `m_vector`, outputs `outputs`.
    """

    outputs = ("angle", "angular_velocity", "contact_force", "current")
    output_units = ("rad", "rad/s", "N", "A")
    substeps = SUBSTEPS

    def __init__(self, strip: StripActuator, lever_arm: float = 8e-3, joint_stiffness: float = 1e-6,
                 joint_damping: float = 5e-7, inertia: float = 3e-8, finger_length: float = 20e-3,
                 tip_force: float = 0.0, large_deflection: bool = True) -> None:
        if not isinstance(strip, StripActuator):
            raise InputError(f"strip must be a design.StripActuator, got {type(strip).__name__}")
        self.strip = strip
        self.lever_arm = check_positive("lever_arm", lever_arm, "m")
        self.joint_stiffness = check_range("joint_stiffness", joint_stiffness, 0.0, math.inf, unit="N m/rad")
        self.joint_damping = check_range("joint_damping", joint_damping, 0.0, math.inf, unit="N m s/rad")
        self.inertia = check_positive("inertia", inertia, "kg m^2")
        self.finger_length = check_positive("finger_length", finger_length, "m")
        self.tip_force = check_range("tip_force", tip_force, -math.inf, math.inf, unit="N")
        self.large_deflection = bool(large_deflection)

    def __repr__(self) -> str:
        return (f"FingerJoint(lever_arm={self.lever_arm!r}, joint_stiffness={self.joint_stiffness!r}, "
                f"large_deflection={self.large_deflection})")

    @property
    def m_vector(self) -> np.ndarray:
        """Mechanism vector in `FINGER_FIELDS` order."""
        return np.array([getattr(self, f) for f in FINGER_FIELDS], dtype=float)

    # ---- statics -------------------------------------------------------------------
    def equilibrium_function(self) -> ca.Function:
        """CasADi Function ``(V, m[6], p[13], g[5]) -> (phi, F, y_drive, residual)``.

        Static joint angle [rad], contact force [N], drive position [m] and the
        final torque residual [N m]. Differentiable in all inputs.
        """
        return _equilibrium_function(self.strip.n_segments, self.large_deflection)

    def equilibrium(self, voltage, tip_force: float | None = None) -> FingerEquilibrium:
        """Static joint angle, gain and force at voltage(s) [V].

        Parameters
        ----------
        voltage : float or array_like
            Drive voltage(s) [V].
        tip_force : float, optional
            Override the fingertip force [N].
        """
        v = _voltage_array(voltage, "voltage")
        m = self.m_vector
        if tip_force is not None:
            m[FINGER_FIELDS.index("tip_force")] = float(tip_force)
        f = self.equilibrium_function()
        V = ca.SX.sym("V")
        phi, F, yd, _ = f(V, m, self.strip.p_vector, self.strip.g_vector)  # _ : torque residual
        gain_f = ca.Function("g", [V], [phi, ca.jacobian(phi, V), F, yd]).map(max(v.size, 1))
        out = [np.asarray(o).reshape(v.shape) for o in gain_f(v.reshape(1, -1))]
        res = np.asarray(ca.Function("r", [V], [_]).map(max(v.size, 1))(v.reshape(1, -1))).ravel()
        scale = self.strip.k_b * self.lever_arm * np.maximum(np.abs(np.ravel(out[3])), self.lever_arm)
        bad = ~np.isfinite(res) | (np.abs(res) > 1e-9 * scale) | (np.abs(np.ravel(out[0])) > math.pi / 2 - 1e-3)
        if np.any(bad):
            k = int(np.argmax(bad))
            raise InputError(f"no static equilibrium of the finger found at voltage {np.ravel(v)[k]:g} V "
                             f"(torque residual {res[k]:.3g} N m): the lever arm {self.lever_arm:g} m may be "
                             "too short for the strip's travel; lengthen it or lower the voltage")
        conv = (lambda a: float(a)) if v.ndim == 0 else (lambda a: a)
        return FingerEquilibrium(voltage=conv(v), angle=conv(out[0]), gain=conv(out[1]),
                                 contact_force=conv(out[2]), y_drive=conv(out[3]))

    def fingertip_blocked_force(self, voltage, angle: float = 0.0):
        """Fingertip force [N] that holds the finger at ``angle`` [rad] (the grip force).

        Torque balance with phi fixed: ``F_tip = (F r_j cos(phi) - k_j phi) / l_f``.
        """
        st = self.strip.static_response(voltage)
        y_drive = np.asarray(st.y_tip if self.large_deflection else st.y_free)
        F = st.k_b * (y_drive - self.lever_arm * math.sin(angle))
        return (F * self.lever_arm * math.cos(angle) - self.joint_stiffness * angle) / self.finger_length

    # ---- dynamics (the `SampledDevice` protocol) ---------------------------------------
    def structure(self) -> tuple:
        """Segments, Newton iterations of the strip and the deflection law."""
        return (self.strip.n_segments, self.strip.model.newton_iterations, self.large_deflection)

    @staticmethod
    def build_step(n: int, iterations: int, large: bool) -> ca.Function:
        """Plant step ``(x, u, m[6], p[13], g[5], dt) -> (x_next, y)``, ``y`` = `outputs`.

        ``y = [phi, phi', F, current]`` at the *start* of the interval; phi
        depends only on the state, so a controller can read ``y[0]`` at
        sample k and then choose ``u`` for the same sample. Pure SX.
        """
        return _finger_step(n, iterations, large)

    def constants(self) -> np.ndarray:
        """Mechanism vector ``m`` in `FINGER_FIELDS` order."""
        return self.m_vector

    @property
    def natural_frequency(self) -> float:
        """Small-angle natural frequency of the finger on the strip, sqrt((k_b r_j^2 + k_j)/J_f) [rad/s]."""
        return math.sqrt((self.strip.k_b * self.lever_arm**2 + self.joint_stiffness) / self.inertia)

    def _response(self, t, u, Y, x_final, **options) -> FingerResponse:
        super()._response(t, u, Y, x_final, **options)  # rejects unknown options
        return FingerResponse(t=t, voltage=u, angle=Y[0], angular_velocity=Y[1], contact_force=Y[2], current=Y[3])


# ---------------------------------------------------------------------------------
def _torque(phi, y_drive, k_b, m):
    r, k_j, _, _, l_f, F_tip = (m[i] for i in range(6))
    F = k_b * (y_drive - r * ca.sin(phi))
    return F * r * ca.cos(phi) - k_j * phi - F_tip * l_f, F


@lru_cache(maxsize=None)
def _equilibrium_function(n: int, large: bool) -> ca.Function:
    V = ca.SX.sym("V")
    m = ca.SX.sym("m", len(FINGER_FIELDS))
    p = ca.SX.sym("p", len(PARAM_NAMES))
    g = ca.SX.sym("g", 5)
    st = static_function(n).call({"V": V, "p": p, "g": g})
    y_drive = st["y_tip"] if large else st["y_free"]
    k_b = st["k_b"]
    r, k_j, l_f, F_tip = m[0], m[1], m[4], m[5]
    # Start from the small-angle (linear) solution, then Newton on the torque balance.
    phi = (k_b * y_drive * r - F_tip * l_f) / (k_b * r**2 + k_j)
    for _ in range(EQUILIBRIUM_ITERATIONS):
        tq, _ = _torque(phi, y_drive, k_b, m)
        # d(torque)/d(phi) < 0 on the stable branch
        dtq = k_b * r * (-r * ca.cos(phi) ** 2 - (y_drive - r * ca.sin(phi)) * ca.sin(phi)) - k_j
        # The lever works within +-90 deg (at 90 deg it is at its dead point, cos(phi) = 0).
        phi = ca.fmin(ca.fmax(phi - tq / dtq, -ca.pi / 2 + 1e-6), ca.pi / 2 - 1e-6)
    res, F = _torque(phi, y_drive, k_b, m)
    return ca.Function("finger_equilibrium", [V, m, p, g], [phi, F, y_drive, res],
                       ["V", "m", "p", "g"], ["phi", "F", "y_drive", "residual"])


@lru_cache(maxsize=None)
def _finger_step(n: int, iterations: int, large: bool) -> ca.Function:
    from .strip import _dynamic_step

    strip_step = _dynamic_step(n, iterations)
    ns = strip_step.size1_in(0)
    x = ca.SX.sym("x", ns + 2)
    u = ca.SX.sym("u")
    m = ca.SX.sym("m", len(FINGER_FIELDS))
    p = ca.SX.sym("p", len(PARAM_NAMES))
    g = ca.SX.sym("g", 5)
    dt = ca.SX.sym("dt")
    xs_next, y_free, tip_y, current = strip_step(x[:ns], u, p, g, dt)
    k_b = static_function(n).call({"V": 0, "p": p, "g": g})["k_b"]
    y_drive = tip_y if large else y_free
    phi, w = x[ns], x[ns + 1]
    _, F0 = _torque(phi, y_drive, k_b, m)
    J, c = m[3], m[2]
    h = dt / SUBSTEPS
    # Semi-implicit Euler, damping implicit; strip position held over the sample.
    for _ in range(SUBSTEPS):
        tq, _ = _torque(phi, y_drive, k_b, m)
        w = (w + h * tq / J) / (1 + h * c / J)
        phi = phi + h * w
    return ca.Function("finger_step", [x, u, m, p, g, dt],
                       [ca.vertcat(xs_next, phi, w), ca.vertcat(x[ns], x[ns + 1], F0, current)],
                       ["x", "u", "c", "p", "g", "dt"], ["x_next", "y"])
