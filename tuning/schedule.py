"""Smooth gain schedules K(a) fitted to gains tuned at several operating points.

A large-deflection IPMC device (the rotary finger joint, the cutting tool)
has a loop gain that depends on the operating amplitude, so the controller is
tuned at a few amplitudes and the gains are interpolated by a low-order
polynomial of the amplitude. The fit is a small convex problem (cvxpy):
weighted least squares on the tuned gains plus a curvature penalty, with
optional monotonicity and positivity imposed on a dense grid over the range,
so the schedule cannot wiggle between the tuning points.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Sequence

import cvxpy as cp
import numpy as np

from ipmc_opt import InputError
from ipmc_opt.fileio import JSONResultMixin

__all__ = ["GainSchedule", "fit_gain_schedule"]

#: Points of the grid on which shape constraints are imposed.
_GRID_POINTS = 41


@dataclass(frozen=True)
class GainSchedule(JSONResultMixin):
    """Polynomial gain schedule ``K_i(a) = sum_k c_ik s^k``, ``s = (a - a_lo)/(a_hi - a_lo)``.

    Attributes
    ----------
    names : tuple of str
        Gain names (controller parameter names), one row of `coefficients` each.
    coefficients : ndarray, shape (n_gains, degree + 1)
        Polynomial coefficients in the normalised amplitude ``s``, lowest power first.
    amplitude_range : tuple of float
        ``(a_lo, a_hi)``: the tuned range; evaluation outside it is clamped to it
        (a schedule must not extrapolate a polynomial).
    amplitudes, gains : ndarray
        The tuning points the schedule was fitted to (amplitudes, shape (m,);
        gains, shape (m, n_gains)).
    monotonic : tuple of str
        Shape constraint used for each gain: ``"increasing"``, ``"decreasing"`` or ``"none"``.
    residual_rms : ndarray
        RMS misfit at the tuning points per gain (same units as the gains).
    status : str
        cvxpy solver status.
    """

    names: tuple
    coefficients: np.ndarray
    amplitude_range: tuple
    amplitudes: np.ndarray
    gains: np.ndarray
    monotonic: tuple
    residual_rms: np.ndarray
    status: str = "optimal"
    unit: str = ""

    @property
    def degree(self) -> int:
        """Polynomial degree of the schedule."""
        return self.coefficients.shape[1] - 1

    def __call__(self, amplitude: float | np.ndarray) -> np.ndarray:
        """Scheduled gains at ``amplitude`` (scalar -> shape (n_gains,), array -> (len, n_gains))."""
        a = np.asarray(amplitude, dtype=float)
        if not np.all(np.isfinite(a)):
            raise InputError(f"amplitude = {amplitude!r} must be finite")
        lo, hi = self.amplitude_range
        s = (np.clip(a, lo, hi) - lo) / (hi - lo)
        basis = np.power.outer(np.atleast_1d(s), np.arange(self.degree + 1))
        out = basis @ self.coefficients.T
        return out[0] if a.ndim == 0 else out

    def to_dict(self) -> dict:
        """JSON-serialisable description (coefficients, range, tuning points, fit quality)."""
        return {
            "names": list(self.names),
            "degree": self.degree,
            "variable": "normalised amplitude s = (a - a_lo)/(a_hi - a_lo), clamped to [0, 1]",
            "amplitude_unit": self.unit,
            "amplitude_range": [float(v) for v in self.amplitude_range],
            "coefficients": {n: self.coefficients[i].tolist() for i, n in enumerate(self.names)},
            "tuning_points": {"amplitudes": self.amplitudes.tolist(),
                              "gains": {n: self.gains[:, i].tolist() for i, n in enumerate(self.names)}},
            "monotonic": dict(zip(self.names, self.monotonic)),
            "residual_rms": dict(zip(self.names, self.residual_rms.tolist())),
            "status": self.status,
        }

    @classmethod
    def from_dict(cls, data: dict) -> "GainSchedule":
        """Rebuild a schedule from `to_dict` output (or its JSON text).

        Parameters
        ----------
        data : dict or str
            A `to_dict` mapping or its JSON string.

        Returns
        -------
        GainSchedule
        """
        if isinstance(data, str):
            data = json.loads(data)
        try:
            names = tuple(data["names"])
            coef = np.array([data["coefficients"][n] for n in names], dtype=float)
            pts = data["tuning_points"]
            gains = np.array([pts["gains"][n] for n in names], dtype=float).T
            return cls(names=names, coefficients=coef, amplitude_range=tuple(map(float, data["amplitude_range"])),
                       amplitudes=np.asarray(pts["amplitudes"], dtype=float), gains=gains,
                       monotonic=tuple(data["monotonic"][n] for n in names),
                       residual_rms=np.array([data["residual_rms"][n] for n in names], dtype=float),
                       status=data.get("status", "optimal"), unit=data.get("amplitude_unit", ""))
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"not a gain-schedule description (missing or bad entry {exc})") from None

    def __str__(self) -> str:
        lo, hi = self.amplitude_range
        lines = [f"GainSchedule: degree {self.degree} over amplitude [{lo:g}, {hi:g}] {self.unit} ({self.status})"]
        for i, n in enumerate(self.names):
            at = ", ".join(f"{v:.4g}" for v in self(np.array([lo, 0.5 * (lo + hi), hi]))[:, i])
            lines.append(f"  {n:>8s}: {self.monotonic[i]:<10s} K(lo, mid, hi) = {at}; rms misfit {self.residual_rms[i]:.3g}")
        return "\n".join(lines)


def fit_gain_schedule(
    amplitudes: Sequence[float],
    gains: np.ndarray,
    *,
    names: Sequence[str] | None = None,
    degree: int = 2,
    smoothness: float = 1e-2,
    monotonic: str | Sequence[str] = "auto",
    lower: float | None = 0.0,
    weights: Sequence[float] | None = None,
    unit: str = "",
) -> GainSchedule:
    """Fit smooth polynomial gain schedules to gains tuned at several amplitudes.

    Solves, for every gain i jointly (one cvxpy problem)::

        min  sum_j w_j ((P c_i)(s_j) - K_ij)^2 / scale_i^2
             + smoothness * mean_grid (P'' c_i)^2 / scale_i^2
        s.t. P' c_i >= 0 (increasing) or <= 0 (decreasing) on a grid,
             P c_i >= lower on the grid,

    with ``scale_i`` the RMS of gain i, so gains of different magnitude weigh alike.

    Parameters
    ----------
    amplitudes : sequence of float
        Operating amplitudes the gains were tuned at (at least 2 distinct values).
    gains : array_like, shape (m, n_gains)
        Tuned gains, one row per amplitude.
    names : sequence of str, optional
        Gain names (default ``K0, K1, ...``).
    degree : int, optional
        Polynomial degree (0 <= degree <= m - 1; default 2, capped at m - 1).
    smoothness : float, optional
        Weight of the curvature penalty (>= 0).
    monotonic : str or sequence of str, optional
        ``"auto"`` (the sign of each gain's least-squares slope), ``"increasing"``,
        ``"decreasing"`` or ``"none"``; one value for all gains or one per gain.
    lower : float or None, optional
        Lower bound on every scheduled gain over the range (default 0: gains stay
        positive); None for no bound.
    weights : sequence of float, optional
        Weight of each tuning point (default 1).
    unit : str, optional
        Unit of the amplitude (reported only).

    Returns
    -------
    GainSchedule

    Raises
    ------
    InputError
        For mismatched shapes, non-finite values, fewer than two distinct
        amplitudes, a bad degree or an unknown monotonicity keyword.
    """
    a = np.asarray(amplitudes, dtype=float).ravel()
    K = np.asarray(gains, dtype=float)
    if K.ndim == 1:
        K = K[:, None]
    if K.ndim != 2 or K.shape[0] != a.size:
        raise InputError(f"gains must have one row per amplitude: got shape {K.shape} for {a.size} amplitudes")
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(K))):
        raise InputError("amplitudes and gains must be finite numbers")
    if np.unique(a).size < 2:
        raise InputError(f"amplitudes = {a.tolist()} must hold at least 2 distinct values to fit a schedule")
    m, n_gains = K.shape
    names = tuple(names) if names is not None else tuple(f"K{i}" for i in range(n_gains))
    if len(names) != n_gains:
        raise InputError(f"names has {len(names)} entries but gains has {n_gains} columns")
    if not isinstance(degree, (int, np.integer)) or degree < 0:
        raise InputError(f"degree = {degree!r}; it must be an integer >= 0")
    degree = int(min(degree, m - 1))
    if not (np.isfinite(smoothness) and smoothness >= 0):
        raise InputError(f"smoothness = {smoothness!r}; it must be finite and >= 0")
    w = np.ones(m) if weights is None else np.asarray(weights, dtype=float).ravel()
    if w.shape != (m,) or np.any(~np.isfinite(w)) or np.any(w < 0):
        raise InputError(f"weights must be {m} finite non-negative numbers")
    modes = [monotonic] * n_gains if isinstance(monotonic, str) else list(monotonic)
    if len(modes) != n_gains:
        raise InputError(f"monotonic has {len(modes)} entries but there are {n_gains} gains")

    lo, hi = float(a.min()), float(a.max())
    s = (a - lo) / (hi - lo)
    powers = np.arange(degree + 1)
    P = np.power.outer(s, powers)
    grid = np.linspace(0.0, 1.0, _GRID_POINTS)
    G0 = np.power.outer(grid, powers)
    # d/ds s^k = k s^(k-1), d2/ds2 = k(k-1) s^(k-2); zero rows for low powers.
    G1 = np.zeros_like(G0)
    G2 = np.zeros_like(G0)
    for k in powers:
        if k >= 1:
            G1[:, k] = k * grid ** (k - 1)
        if k >= 2:
            G2[:, k] = k * (k - 1) * grid ** (k - 2)

    scale = np.sqrt(np.mean(K**2, axis=0))
    scale[scale == 0] = 1.0
    c = cp.Variable((degree + 1, n_gains))
    resolved = []
    cost = 0
    cons = []
    for i in range(n_gains):
        mode = modes[i]
        if mode == "auto":
            slope = np.polyfit(s, K[:, i], 1)[0]
            mode = "increasing" if slope >= 0 else "decreasing"
        if mode not in ("increasing", "decreasing", "none"):
            raise InputError(f"monotonic = {modes[i]!r}; choose 'auto', 'increasing', 'decreasing' or 'none'")
        resolved.append(mode)
        ci = c[:, i] / scale[i]
        cost += cp.sum(cp.multiply(w, cp.square(P @ ci - K[:, i] / scale[i])))
        if degree >= 2 and smoothness > 0:
            cost += smoothness * cp.sum_squares(G2 @ ci) / _GRID_POINTS
        if degree >= 1 and mode == "increasing":
            cons.append(G1 @ ci >= 0)
        elif degree >= 1 and mode == "decreasing":
            cons.append(G1 @ ci <= 0)
        if lower is not None:
            cons.append(G0 @ c[:, i] >= float(lower))
    problem = cp.Problem(cp.Minimize(cost), cons)
    problem.solve(solver=cp.CLARABEL)
    if c.value is None or problem.status not in ("optimal", "optimal_inaccurate"):
        raise InputError(f"the gain-schedule fit is infeasible ({problem.status}); relax 'monotonic' or 'lower'")
    coef = np.asarray(c.value).T
    resid = np.sqrt(np.mean((P @ coef.T - K) ** 2, axis=0))
    return GainSchedule(names=names, coefficients=coef, amplitude_range=(lo, hi), amplitudes=a.copy(), gains=K.copy(),
                        monotonic=tuple(resolved), residual_rms=resid, status=problem.status, unit=unit)
