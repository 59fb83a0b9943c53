"""The strip as a continuous-time semi-explicit DAE (for linearisation and checks).

States ``x = [v (n), r (n), modes (8)]`` as in the simulator; algebraic unknowns
``z = [e (n), i (n)]``: node voltages and the currents through the n links
(link 1 from the source, through R_0 and half a segment of electrode). Writing
the links as ``e_{k-1} - e_k - R_k i_k = 0`` keeps the system regular when
rho_s = R_0 = 0.
"""

from __future__ import annotations

from functools import lru_cache

import casadi as ca

from . import equations as eq
from .parameters import PARAM_NAMES
from .statics import steady_expressions

__all__ = ["DAE_OUTPUTS", "dae_function", "steady_point"]

#: Output rows of `dae_function` (same meaning as the simulator's).
DAE_OUTPUTS = ("current", "displacement", "tip_x", "tip_y", "tip_angle", "blocked_force")


@lru_cache(maxsize=None)
def dae_function(n: int) -> ca.Function:
    """CasADi Function ``(x, z, u, p, g) -> (ode, alg, y)`` of the strip DAE."""
    nx = 2 * n + 8
    x = ca.SX.sym("x", nx)
    z = ca.SX.sym("z", 2 * n)
    u = ca.SX.sym("u")
    p = ca.SX.sym("p", len(PARAM_NAMES))
    g = ca.SX.sym("g", 5)
    seg = eq.unpack(p, g, n)
    v = [x[k] for k in range(n)]
    r = [x[n + k] for k in range(n)]
    m = [x[2 * n + k] for k in range(8)]
    e = [z[k] for k in range(n)]
    i = [z[n + k] for k in range(n)]

    alg = []
    e_prev = u
    for k in range(n):
        alg.append(e_prev - e[k] - seg.links[k] * i[k])
        e_prev = e[k]
    for k in range(n):
        i_next = i[k + 1] if k + 1 < n else 0
        i_b = seg.g_c * (e[k] - v[k]) + seg.g_p * e[k] + seg.i_f * ca.sinh(e[k] / seg.V_0)
        alg.append(i[k] - i_next - i_b)

    q = [seg.c_A * vk for vk in v]
    kappa = eq.curvature(q, r, seg)
    y_qs = eq.quasi_static_outputs(kappa, seg)
    ode = [seg.g_c * (e[k] - v[k]) / seg.cap for k in range(n)]
    ode += [(q[k] - r[k]) / seg.tau for k in range(n)]
    w1, z1 = seg.omega_1, seg.zeta
    for j in range(4):
        y, w = m[2 * j], m[2 * j + 1]
        ode += [w, w1**2 * (y_qs[j] - y) - 2 * z1 * w1 * w]
    y_out = [i[0], m[0], seg.length - m[2], m[4], m[6], eq.blocked_force(kappa, seg)]
    return ca.Function("ipmc_dae", [x, z, u, p, g], [ca.vertcat(*ode), ca.vertcat(*alg), ca.vertcat(*y_out)],
                       ["x", "z", "u", "p", "g"], ["ode", "alg", "y"])


def steady_point(n: int, V, p, g):
    """Consistent (x, z) of the DAE at the DC steady state for voltage V (CasADi expressions)."""
    seg = eq.unpack(p, g, n)
    ss = steady_expressions(V, p, g, n)
    q = [ss["charge"][k] for k in range(n)]
    e = [qk / seg.c_A for qk in q]  # no charging current: capacitor voltage = node voltage
    y_qs = [ss["displacement"], seg.length - ss["tip_x"], ss["tip_y"], ss["tip_angle"]]
    modes = []
    for yq in y_qs:
        modes += [yq, 0]
    # Link currents: everything tipwards of link k leaks through the branches.
    i_b = [seg.g_p * ek + seg.i_f * ca.sinh(ek / seg.V_0) for ek in e]
    links = [sum(i_b[k:]) for k in range(n)]
    return ca.vertcat(*e, *q, *modes), ca.vertcat(*e, *links)
