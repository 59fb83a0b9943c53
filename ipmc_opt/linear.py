"""Linearisation of the strip about a DC operating point, and frequency responses.

The DAE of `ipmc_opt.dae` is linearised at its steady state and the algebraic
unknowns are eliminated, ``A = f_x - f_z g_z^-1 g_x`` and so on, giving an
ordinary state-space model from voltage to the outputs of `DAE_OUTPUTS`.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import casadi as ca
import numpy as np

from .dae import DAE_OUTPUTS, dae_function, steady_point
from .parameters import PARAM_NAMES

__all__ = ["linear_system_function", "LinearModel", "linearize"]


@lru_cache(maxsize=None)
def linear_system_function(n: int) -> ca.Function:
    """CasADi Function ``(p[13], g[5], V_op) -> (A, B, C, D)`` for n segments.

    Symbolic in every input (MX; the algebraic elimination is a linear-solve
    node), so frequency responses can be differentiated w.r.t. geometry.
    """
    p = ca.MX.sym("p", len(PARAM_NAMES))
    g = ca.MX.sym("g", 5)
    V = ca.MX.sym("V")
    F = dae_function(n)
    xs = ca.SX.sym("x", 2 * n + 8)
    zs = ca.SX.sym("z", 2 * n)
    us = ca.SX.sym("u")
    ps = ca.SX.sym("p", len(PARAM_NAMES))
    gs = ca.SX.sym("g", 5)
    ode, alg, y = F(xs, zs, us, ps, gs)
    jac = ca.Function("ipmc_dae_jac", [xs, zs, us, ps, gs],
                      [ca.jacobian(ode, xs), ca.jacobian(ode, zs), ca.jacobian(ode, us),
                       ca.jacobian(alg, xs), ca.jacobian(alg, zs), ca.jacobian(alg, us),
                       ca.jacobian(y, xs), ca.jacobian(y, zs), ca.jacobian(y, us)])
    x0, z0 = steady_point(n, V, p, g)
    fx, fz, fu, gx, gz, gu, hx, hz, hu = jac(x0, z0, V, p, g)
    gz_inv_gx = ca.solve(gz, gx)
    gz_inv_gu = ca.solve(gz, gu)
    A = fx - ca.mtimes(fz, gz_inv_gx)
    B = fu - ca.mtimes(fz, gz_inv_gu)
    C = hx - ca.mtimes(hz, gz_inv_gx)
    D = hu - ca.mtimes(hz, gz_inv_gu)
    return ca.Function("ipmc_linear", [p, g, V], [A, B, C, D], ["p", "g", "V_op"], ["A", "B", "C", "D"])


@dataclass
class LinearModel:
    """Continuous-time state-space model dx/dt = A x + B u, y = C x + D u.

    Attributes
    ----------
    A, B, C, D : ndarray
        State-space matrices; input is the drive voltage [V], outputs are
        `outputs` in SI units.
    outputs : tuple of str
        Output names (rows of C and D).
    voltage : float
        Operating voltage [V].
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    outputs: tuple
    voltage: float

    def frequency_response(self, f_hz) -> dict[str, np.ndarray]:
        """Complex gain from voltage to every output at frequencies ``f_hz`` [Hz].

        Returns a dict output name -> complex array (units of the output per volt).
        """
        f = np.atleast_1d(np.asarray(f_hz, dtype=float))
        nx = self.A.shape[0]
        out = np.empty((len(self.outputs), f.size), dtype=complex)
        for j, fj in enumerate(f):
            s = 2j * np.pi * fj
            x = np.linalg.solve(s * np.eye(nx) - self.A, self.B[:, 0])
            out[:, j] = self.C @ x + self.D[:, 0]
        return {name: out[i] for i, name in enumerate(self.outputs)}

    def impedance(self, f_hz) -> np.ndarray:
        """Input impedance V/I [Ohm] at frequencies ``f_hz`` [Hz]."""
        return 1.0 / self.frequency_response(f_hz)["current"]

    def dc_gain(self) -> dict[str, float]:
        """Static gain of every output per volt."""
        g = self.D[:, 0] - self.C @ np.linalg.solve(self.A, self.B[:, 0])
        return {name: float(g[i]) for i, name in enumerate(self.outputs)}

    def poles(self) -> np.ndarray:
        """Eigenvalues of A [1/s]."""
        return np.linalg.eigvals(self.A)

    def to_control(self):
        """This model as a ``control.StateSpace`` (needs the optional python-control package)."""
        try:
            import control
        except ImportError as exc:  # optional dependency
            raise ImportError("to_control() needs python-control: pip install 'ipmc-opt[control]'") from exc
        return control.ss(self.A, self.B, self.C, self.D, outputs=list(self.outputs), inputs=["voltage"])


def linearize(n: int, p: np.ndarray, g: np.ndarray, voltage: float = 0.0) -> LinearModel:
    """Numeric `LinearModel` for parameter vector ``p`` and geometry vector ``g``."""
    A, B, C, D = (np.asarray(M, dtype=float) for M in linear_system_function(n)(p, g, float(voltage)))
    return LinearModel(A, B, C, D, DAE_OUTPUTS, float(voltage))


def state_names(n: int) -> tuple[str, ...]:
    """Names of the ``2 n + 8`` states of the linear (and DAE) model, in order.

    ``v_k`` are the double-layer capacitor voltages [V] and ``r_k`` the
    relaxation states (charge units) of segment k (1 = clamp); then the
    first-mode filter's value and rate for the displacement, the tip's
    inward shortening ``L - tip_x``, ``tip_y`` and the tip angle.
    """
    modes = []
    for name in ("displacement", "shortening", "tip_y", "tip_angle"):
        modes += [f"mode_{name}", f"mode_{name}_rate"]
    return tuple([f"v_{k + 1}" for k in range(n)] + [f"r_{k + 1}" for k in range(n)] + modes)


def operating_point(n: int, p: np.ndarray, g: np.ndarray, voltage: float = 0.0) -> dict[str, np.ndarray]:
    """DC operating point about which `linearize` expands the DAE.

    Parameters
    ----------
    n : int
        Number of segments.
    p : ndarray
        Parameter vector (``PARAM_NAMES`` order, SI).
    g : ndarray
        Geometry vector (`ipmc_opt.Geometry.vector`).
    voltage : float, optional
        Operating voltage [V].

    Returns
    -------
    dict
        ``x`` (states, `state_names` order), ``z`` (algebraic node voltages
        and link currents), ``y`` (outputs, `DAE_OUTPUTS` order, SI) and
        ``residual``: the largest absolute DAE right-hand side at the point
        (zero up to rounding at a true steady state).
    """
    p_dm, g_dm = ca.DM(np.asarray(p, dtype=float)), ca.DM(np.asarray(g, dtype=float))
    x, z = steady_point(n, float(voltage), p_dm, g_dm)
    ode, alg, y = dae_function(n)(x, z, float(voltage), p_dm, g_dm)
    residual = float(max(np.max(np.abs(np.asarray(ode))), np.max(np.abs(np.asarray(alg)))))
    return {"x": np.asarray(x, dtype=float).ravel(), "z": np.asarray(z, dtype=float).ravel(),
            "y": np.asarray(y, dtype=float).ravel(), "residual": residual}
