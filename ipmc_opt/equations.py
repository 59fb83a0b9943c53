"""The IPMC equations of docs/model.md as CasADi expressions.

Everything here is element-level symbolic algebra (works on SX and MX alike):
segment quantities, the ladder-network solve of the distributed circuit, the
charge-to-curvature coupling, the arc-chain beam and the contact-force law.
`IPMCModel` assembles these into functions; nothing here holds numbers.

Vector conventions: ``p`` holds the 13 parameters in `PARAM_NAMES` order and
``g`` the geometry ``[L, W, H, s_m, s_f]`` [m], both symbolic inputs, so one
graph serves every strip size and derivatives w.r.t. geometry come for free.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca

from .parameters import PARAM_NAMES

__all__ = ["LAMBDA_1", "Segments", "unpack", "solve_ladder", "solve_circuit", "MAX_SEGMENT_ANGLE", "arc_chain",
           "curvature", "quasi_static_outputs", "max_segment_angle", "free_deflection_small", "blocked_force",
           "contact_force"]

#: First-mode eigenvalue of a clamped-free beam (lambda_1 L).
LAMBDA_1 = 1.8751040687119611


@dataclass
class Segments:
    """Per-segment circuit and beam constants (symbolic) for n equal segments."""

    n: int
    length: object        # L [m]
    delta: object         # segment length [m]
    area: object          # face area of one segment W*delta [m^2]
    g_c: object           # ion-charging branch conductance A/(r_c H) [S]
    cap: object           # capacitance c_A A [F]
    g_p: object           # leakage conductance A/(r_p H) [S]
    i_f: object           # faradaic current scale A j_0 [A]
    V_0: object           # faradaic voltage scale [V]
    links: list           # link resistances, clamp first [Ohm]
    c_A: object
    tau: object
    beta: object
    curv_per_charge: object  # kappa = curv_per_charge * (q - beta r) [1/m per C/m^2]
    omega_1: object       # first natural frequency [rad/s]
    zeta: object
    stiffness_force: object  # k_b = 3 E I / s_f^3 [N/m]
    s_m: object
    s_f: object


def unpack(p, g, n: int) -> Segments:
    """Segment constants from parameter vector ``p`` and geometry vector ``g``."""
    P = {name: p[i] for i, name in enumerate(PARAM_NAMES)}
    L, W, H, s_m, s_f = (g[i] for i in range(5))
    delta = L / n
    area = W * delta
    half_link = P["rho_s"] * delta / W
    links = [P["R_0"] + half_link] + [2 * half_link] * (n - 1)
    second_moment = W * H**3 / 12
    omega_1 = LAMBDA_1**2 * ca.sqrt(P["E"] * second_moment / (P["rho_m"] * W * H * L**4))
    return Segments(
        n=n, length=L, delta=delta, area=area,
        g_c=area / (P["r_c"] * H), cap=P["c_A"] * area, g_p=area / (P["r_p"] * H),
        i_f=area * P["j_0"], V_0=P["V_0"], links=links,
        c_A=P["c_A"], tau=P["tau"], beta=P["beta"],
        # M = alpha_0 H W (q - beta r), kappa = M/(E I) = 12 alpha_0 (q - beta r)/(E H^2)
        curv_per_charge=12 * P["alpha_0"] / (P["E"] * H**2),
        omega_1=omega_1, zeta=P["zeta"],
        stiffness_force=3 * P["E"] * second_moment / s_f**3,
        s_m=s_m, s_f=s_f,
    )


# ---------------------------------------------------------------------------------
# Circuit
# ---------------------------------------------------------------------------------
def solve_ladder(V, G: list, J: list, links: list, open_end: bool = False):
    """Solve the linear ladder network exactly (a Thomas sweep).

    Branch k draws ``G[k] e_k + J[k]`` from node k; link k (resistance
    ``links[k]``, k = 0 from the source) feeds node k. Works for zero link
    resistances (no division by R), which the rho_s = 0 checks need.
    ``open_end=True`` leaves the terminals open (the sensing model's open
    circuit): no current in link 0, exactly, and ``V`` is ignored.

    Returns
    -------
    e : list
        Node voltages [V].
    current : expression
        Current drawn from the source [A].
    """
    n = len(G)
    Y = [None] * n  # admittance looking tipwards from node k
    S = [None] * n  # current offset looking tipwards from node k
    Y[-1], S[-1] = G[-1], J[-1]
    for k in range(n - 1, 0, -1):
        d = 1 + links[k] * Y[k]
        Y[k - 1] = G[k - 1] + Y[k] / d
        S[k - 1] = J[k - 1] + S[k] / d
    e = [None] * n
    # open terminals: node 1 takes the voltage at which the ladder draws nothing
    e_prev = -S[0] / Y[0] if open_end else V
    current = None
    for k in range(n):
        i_k = 0 if open_end and k == 0 else (Y[k] * e_prev + S[k]) / (1 + links[k] * Y[k])
        if k == 0:
            current = i_k
        e[k] = e_prev - links[k] * i_k
        e_prev = e[k]
    return e, current


def solve_circuit(V, g_ion, v_known: list, seg: Segments, e_guess: list, iterations: int, frozen=None,
                  open_end: bool = False):
    """Newton solve of the node voltages of the ladder.

    Branch k draws ``g_ion (e_k - v_known_k) + g_p e_k + A j_0 sinh(e_k / V_0)``.
    At a sample instant ``g_ion = g_c`` and ``v_known`` are the capacitor
    voltages; inside an implicit stage the capacitor voltage is eliminated,
    ``v_k = (v_known_k + c e_k)/(1 + c)``, which gives ``g_ion = g_c/(1 + c)``;
    in steady state ``g_ion = 0`` (no charging current). ``open_end`` as in
    `solve_ladder`.

    ``frozen = (g_ion_c, seg_c)`` computes the branch conductances (the
    Newton Jacobian) from these instead, for the sensitivity pass: with
    ``seg_c`` built from copies of the parameter symbols that the tangent does
    not differentiate, one Newton step from the converged node voltages has
    the implicit-function derivative ``-F_e^-1 F_w`` without the derivative
    of the factorisation, which multiplies the (zero) residual.

    Returns ``(e, current, last_update)``; ``last_update`` is the max-norm of
    the final Newton correction [V], a convergence diagnostic.
    """
    e = list(e_guess)
    update = 0
    g_ion_G, seg_G = frozen if frozen is not None else (g_ion, seg)
    for _ in range(iterations):
        G, J = [], []
        for k in range(seg.n):
            # sinh and cosh from one exponential: this loop is the simulator's hot path
            ex = ca.exp(e[k] / seg.V_0)
            inv = 1 / ex
            i_b = g_ion * (e[k] - v_known[k]) + seg.g_p * e[k] + seg.i_f * (ex - inv) / 2
            if frozen is None:
                G_k = g_ion + seg.g_p + seg.i_f * (ex + inv) / (2 * seg.V_0)
            else:
                ex_c = ca.exp(e[k] / seg_G.V_0)
                G_k = g_ion_G + seg_G.g_p + seg_G.i_f * (ex_c + 1 / ex_c) / (2 * seg_G.V_0)
            G.append(G_k)
            J.append(i_b - G_k * e[k])
        e_new, current = solve_ladder(V, G, J, seg.links, open_end)
        update = ca.mmax(ca.fabs(ca.vertcat(*e_new) - ca.vertcat(*e)))
        e = e_new
    return e, current, update


# ---------------------------------------------------------------------------------
# Beam
# ---------------------------------------------------------------------------------
def _arc_terms(u):
    """(cos u, sin u, sin(u)/u, (1 - cos u)/u) without trigonometric calls.

    Series for sin(a)/a and cos(a) at a = u/4, then two angle doublings:
    exact to rounding for |u| <= 4 rad (a segment turning 229 deg), smooth
    and finite at u = 0. Cheaper than sin/cos, which matters because the
    beam is evaluated twice per time step.
    """
    a = u / 4
    a2 = a * a
    sinc_a = 1 - a2 / 6 * (1 - a2 / 20 * (1 - a2 / 42 * (1 - a2 / 72 * (1 - a2 / 110 * (1 - a2 / 156 * (1 - a2 / 210))))))
    cos_a = 1 - a2 / 2 * (1 - a2 / 12 * (1 - a2 / 30 * (1 - a2 / 56 * (1 - a2 / 90 * (1 - a2 / 132 * (1 - a2 / 182))))))
    sin_a = a * sinc_a
    cos_2a = 1 - 2 * sin_a * sin_a
    sin_2a = 2 * sin_a * cos_a
    sinc_2a = sinc_a * cos_a
    cos_u = 1 - 2 * sin_2a * sin_2a
    sin_u = 2 * sin_2a * cos_2a
    return cos_u, sin_u, sinc_2a * cos_2a, sin_2a * sinc_2a


#: Largest segment turning angle |kappa Delta| [rad] for which `_arc_terms` is exact.
MAX_SEGMENT_ANGLE = 4.0


def arc_chain(kappa: list, seg: Segments, s_points: tuple = ()):
    """Walk the chain of circular arcs from the clamp.

    Each segment k is an arc of curvature kappa_k; with c + i s = exp(i theta)
    at its start, an arc of length l adds ``l exp(i theta) (sin(u)/u + i (1 -
    cos u)/u)`` with u = kappa l (exact integration of x' = cos theta,
    y' = sin theta), and turns the tangent by u.

    Returns
    -------
    tip : tuple
        (L - x_L, y_L, theta_L): shortening is summed per arc so that small
        deflections keep full precision.
    points : list
        (x, y) at each arclength in ``s_points`` (partial arcs, symbolic s allowed).
    """
    c, sn = 1, 0
    theta = 0
    short, y_L = 0, 0
    pts = [[0, 0] for _ in s_points]
    for k in range(seg.n):
        u = kappa[k] * seg.delta
        cos_u, sin_u, S, Cm = _arc_terms(u)
        # chord of the full arc, rotated by the start tangent
        short += seg.delta * (1 - (c * S - sn * Cm))
        y_L += seg.delta * (sn * S + c * Cm)
        for j, s in enumerate(s_points):
            ell = ca.fmin(ca.fmax(s - k * seg.delta, 0), seg.delta)
            _, _, S_l, Cm_l = _arc_terms(kappa[k] * ell)
            pts[j][0] += ell * (c * S_l - sn * Cm_l)
            pts[j][1] += ell * (sn * S_l + c * Cm_l)
        c, sn = c * cos_u - sn * sin_u, sn * cos_u + c * sin_u
        theta = theta + u
    return (short, y_L, theta), [tuple(pt) for pt in pts]


def curvature(q: list, r: list, seg: Segments) -> list:
    """Active curvature of each segment [1/m] from charge q and relaxation state r [C/m^2]."""
    return [seg.curv_per_charge * (q[k] - seg.beta * r[k]) for k in range(seg.n)]


def quasi_static_outputs(kappa: list, seg: Segments, laser_at_tip: bool = False):
    """[y(s_m), L - x_L, y_L, theta_L]: quasi-static deflections the first mode filters.

    ``laser_at_tip=True`` is a structural promise that s_m = L, which spares the
    partial-arc walk to the laser point.
    """
    if laser_at_tip:
        (short, y_L, theta_L), _ = arc_chain(kappa, seg)
        return [y_L, short, y_L, theta_L]
    (short, y_L, theta_L), [(_, y_m)] = arc_chain(kappa, seg, (seg.s_m,))
    return [y_m, short, y_L, theta_L]


def max_segment_angle(kappa: list, seg: Segments):
    """Largest |kappa_k Delta| [rad]: `arc_chain` is exact while this stays <= MAX_SEGMENT_ANGLE."""
    return ca.mmax(ca.fabs(ca.vertcat(*kappa))) * seg.delta


def free_deflection_small(kappa: list, seg: Segments, s):
    """Small-deflection free deflection at arclength s [m]: sum of exact segment integrals."""
    out = 0
    for k in range(seg.n):
        a = k * seg.delta
        ell = ca.fmin(ca.fmax(s - a, 0), seg.delta)
        out += kappa[k] * (ell * (s - a) - ell**2 / 2)
    return out


def blocked_force(kappa: list, seg: Segments):
    """Blocked force at the contact point s_f [N]: k_b * y_free(s_f)."""
    return seg.stiffness_force * free_deflection_small(kappa, seg, seg.s_f)


def contact_force(y_free, k_b, k_m):
    """Strip against a mechanism of stiffness k_m [N/m]: (displacement [m], force [N])."""
    y = y_free * k_b / (k_b + k_m)
    return y, k_m * y
