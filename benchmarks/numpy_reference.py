"""An independent plain-numpy implementation of the strip equations (benchmark baseline).

Written from docs/model.md without CasADi: node voltages by Newton on the
tridiagonal KCL system (scipy.linalg.solve_banded), capacitor, relaxation and
first-mode states as an ODE right-hand side for ``scipy.integrate.solve_ivp``.
Used by ``benchmarks/simulate.py`` as the baseline and by the tests as an
independent check of the CasADi model.
"""

from __future__ import annotations

import numpy as np
from scipy.integrate import solve_ivp
from scipy.linalg import solve_banded

LAMBDA_1 = 1.8751040687119611


class NumpyStrip:
    """Right-hand side of the strip ODE (algebraic node voltages solved inside)."""

    def __init__(self, p: dict, L: float, W: float, H: float, n: int = 20, s_m: float | None = None):
        self.n, self.L, self.W, self.H = n, L, W, H
        self.s_m = L if s_m is None else s_m
        self.d = L / n
        A = W * self.d
        self.g_c = A / (p["r_c"] * H)
        self.C = p["c_A"] * A
        self.g_p = A / (p["r_p"] * H)
        self.i_f = A * p["j_0"]
        self.V_0 = p["V_0"]
        R = np.full(n, 2 * p["rho_s"] * self.d / W)
        R[0] = p["R_0"] + p["rho_s"] * self.d / W
        self.G_link = 1.0 / R  # needs rho_s > 0 or R_0 > 0 at the clamp
        self.c_A, self.tau, self.beta = p["c_A"], p["tau"], p["beta"]
        self.kq = 12 * p["alpha_0"] / (p["E"] * H**2)
        I2 = W * H**3 / 12
        self.w1 = LAMBDA_1**2 * np.sqrt(p["E"] * I2 / (p["rho_m"] * W * H * L**4))
        self.zeta = p["zeta"]
        self.e = np.zeros(n)

    def nodes(self, v: np.ndarray, V: float) -> tuple[np.ndarray, float]:
        """Node voltages and drawn current for capacitor voltages v and drive V."""
        n, Gl = self.n, self.G_link
        e = self.e.copy()
        diag_links = Gl.copy()
        diag_links[:-1] += Gl[1:]
        ab = np.zeros((3, n))
        ab[0, 1:] = Gl[1:]
        ab[2, :-1] = Gl[1:]
        for _ in range(50):
            ex = np.exp(e / self.V_0)
            ib = self.g_c * (e - v) + self.g_p * e + self.i_f * (ex - 1 / ex) / 2
            dib = self.g_c + self.g_p + self.i_f * (ex + 1 / ex) / (2 * self.V_0)
            left = np.concatenate(([V], e[:-1]))
            right = np.concatenate((e[1:], [e[-1]]))
            flow_in = Gl * (left - e)
            flow_out = np.concatenate((Gl[1:] * (e[:-1] - right[:-1]), [0.0]))
            F = flow_in - flow_out - ib
            ab[1] = -(diag_links + dib)
            de = solve_banded((1, 1), ab, -F)
            e = e + de
            if np.max(np.abs(de)) < 1e-13:
                break
        self.e = e
        return e, Gl[0] * (V - e[0])

    def shape(self, kappa: np.ndarray) -> np.ndarray:
        """[y(s_m), L - x_L, y_L, theta_L] of the arc chain (exact arcs)."""
        d = self.d
        theta = np.concatenate(([0.0], np.cumsum(kappa * d)))

        def walk(lengths):
            u = kappa * lengths
            mid = theta[:-1] + u / 2
            sc = np.sinc(u / 2 / np.pi)
            return np.sum(lengths * np.cos(mid) * sc), np.sum(lengths * np.sin(mid) * sc)

        x_L, y_L = walk(np.full(self.n, d))
        ell = np.clip(self.s_m - d * np.arange(self.n), 0, d)
        _, y_m = walk(ell)
        return np.array([y_m, self.L - x_L, y_L, theta[-1]])

    def rhs(self, t: float, x: np.ndarray, V: float) -> np.ndarray:
        n = self.n
        v, r, m = x[:n], x[n:2 * n], x[2 * n:]
        e, _ = self.nodes(v, V)
        q = self.c_A * v
        y_qs = self.shape(self.kq * (q - self.beta * r))
        dm = np.empty(8)
        dm[0::2] = m[1::2]
        dm[1::2] = self.w1**2 * (y_qs - m[0::2]) - 2 * self.zeta * self.w1 * m[1::2]
        return np.concatenate((self.g_c * (e - v) / self.C, (q - r) / self.tau, dm))

    def simulate(self, t: np.ndarray, V: np.ndarray, rtol: float = 1e-6) -> dict[str, np.ndarray]:
        """Zero-order-hold simulation with Radau, restarted at every voltage change."""
        n = self.n
        x = np.zeros(2 * n + 8)
        # absolute tolerances scaled to each state's magnitude (V, C/m^2, m, m/s)
        atol = np.concatenate((np.full(n, 1e-9), np.full(n, 1e-9 * self.c_A), np.tile([1e-12, 1e-10], 4)))
        out_x = np.zeros((t.size, x.size))
        current = np.zeros(t.size)
        change = np.flatnonzero(np.diff(V) != 0) + 1
        bounds = np.concatenate(([0], change, [t.size]))
        for a, b in zip(bounds[:-1], bounds[1:]):
            stop = min(b, t.size - 1)  # also return the state at the next switching instant
            sol = solve_ivp(self.rhs, (t[a], t[stop]), x, method="Radau", t_eval=t[a:stop + 1],
                            args=(float(V[a]),), rtol=rtol, atol=atol)
            if not sol.success:
                raise RuntimeError(sol.message)
            out_x[a:b] = sol.y.T[: b - a]
            x = sol.y[:, -1]
        for k in range(t.size):
            current[k] = self.nodes(out_x[k, :n], float(V[k]))[1]
        return {"current": current, "displacement": out_x[:, 2 * n], "tip_y": out_x[:, 2 * n + 4],
                "tip_angle": out_x[:, 2 * n + 6]}
