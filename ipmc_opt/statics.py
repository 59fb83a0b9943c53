"""Steady-state (DC) response of the strip, numeric and symbolic.

At a constant voltage the capacitors carry no current (v = e), the relaxation
state has caught up (r = q) and the first mode has settled, so the strip
bends with curvature kappa_k = 12 alpha_0 (1 - beta) c_A e_k / (E H^2). The
node voltages still solve the nonlinear ladder (leakage and faradaic paths).
Design optimisation differentiates through `steady_state_function`.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import casadi as ca
import numpy as np

from . import equations as eq
from .parameters import PARAM_NAMES

__all__ = ["STEADY_OUTPUTS", "STEADY_ITERATIONS", "SteadyState", "steady_expressions", "steady_state_function",
           "steady_state"]

#: Named outputs of `steady_state_function`, in order.
STEADY_OUTPUTS = ("charge", "curvature", "displacement", "tip_x", "tip_y", "tip_angle",
                  "y_free", "k_b", "blocked_force", "current", "newton_update")

#: Newton steps for the steady ladder. Started from e = 0, the first step is the
#: linear solution, which over-estimates e (sinh x >= x); Newton then descends
#: monotonically on the convex branch law; 16 steps reach machine precision up to
#: several volts over V_0 (checked by the diagnostic in the tests).
STEADY_ITERATIONS = 16


@dataclass
class SteadyState:
    """DC response of the strip to a constant voltage (SI).

    Attributes
    ----------
    charge, curvature : ndarray
        Per-segment charge per area [C/m^2] and curvature [1/m].
    displacement : float
        Deflection at the laser point [m] (large deflection).
    tip_x, tip_y, tip_angle : float
        Tip position [m] and angle [rad] (large deflection).
    y_free : float
        Small-deflection free deflection at the force point s_f [m].
    k_b : float
        Tip stiffness 3 E I / s_f^3 at the force point [N/m].
    blocked_force : float
        k_b * y_free [N].
    current : float
        Steady drawn current (leakage and faradaic) [A].
    newton_update : float
        Final Newton correction [V] (convergence diagnostic).
    """

    charge: np.ndarray
    curvature: np.ndarray
    displacement: float
    tip_x: float
    tip_y: float
    tip_angle: float
    y_free: float
    k_b: float
    blocked_force: float
    current: float
    newton_update: float

    def force_at(self, y: float) -> float:
        """Force [N] the strip exerts at s_f when held at deflection ``y`` [m]."""
        return self.k_b * (self.y_free - y)


def steady_expressions(V, p, g, n: int, iterations: int = STEADY_ITERATIONS) -> dict:
    """Steady-state outputs as CasADi expressions of (V, p, g) (SX or MX)."""
    seg = eq.unpack(p, g, n)
    zeros = [0] * n
    e, current, update = eq.solve_circuit(V, 0, zeros, seg, zeros, iterations)
    q = [seg.c_A * ek for ek in e]
    kappa = eq.curvature(q, q, seg)  # r = q at steady state
    y_m, short, y_L, theta_L = eq.quasi_static_outputs(kappa, seg)
    y_free = eq.free_deflection_small(kappa, seg, seg.s_f)
    return {
        "charge": ca.vertcat(*q), "curvature": ca.vertcat(*kappa), "displacement": y_m,
        "tip_x": seg.length - short, "tip_y": y_L, "tip_angle": theta_L,
        "y_free": y_free, "k_b": seg.stiffness_force, "blocked_force": seg.stiffness_force * y_free,
        "current": current, "newton_update": update,
    }


@lru_cache(maxsize=None)
def steady_state_function(n: int, iterations: int = STEADY_ITERATIONS) -> ca.Function:
    """CasADi Function ``(V, p[13], g[5]) -> STEADY_OUTPUTS`` for n segments.

    Pure SX, so it can be called on MX or SX symbols (design variables in
    ``g``, parameters in ``p``, the voltage ``V``) and differentiated.
    """
    V = ca.SX.sym("V")
    p = ca.SX.sym("p", len(PARAM_NAMES))
    g = ca.SX.sym("g", 5)
    out = steady_expressions(V, p, g, n, iterations)
    return ca.Function("ipmc_steady", [V, p, g], [out[k] for k in STEADY_OUTPUTS], ["V", "p", "g"], list(STEADY_OUTPUTS))


def steady_state(n: int, V: float, p: np.ndarray, g: np.ndarray) -> SteadyState:
    """Numeric steady state for parameter vector ``p`` and geometry vector ``g``."""
    vals = steady_state_function(n)(float(V), p, g)
    d = {}
    for name, val in zip(STEADY_OUTPUTS, vals):
        arr = np.asarray(val, dtype=float).ravel()
        d[name] = arr if name in ("charge", "curvature") else float(arr[0])
    return SteadyState(**d)
