"""The quadratic closed-loop criterion of IFT, its gradient and Gauss-Newton matrix.

    J(rho) = 1/(2N) sum_t [ (L_y (y_t - y_d,t))^2 + lambda (L_u u_t)^2 ]

over the N samples of an optional window, with optional weighting filters
L_y, L_u (given as (num, den) in powers of z). Filters act on the whole record
(zero initial conditions) before the window is applied, so filtering a
sensitivity column gives exactly the sensitivity of the filtered signal.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from ipmc_opt import InputError

from .controllers import q_filter, q_from_z, q_roots

__all__ = ["CriterionSettings", "CriterionGradient", "criterion", "criterion_gradient", "window_mask"]


def _filter_q(name: str, filt):
    if filt is None:
        return None
    try:
        num, den = filt
    except (TypeError, ValueError):
        raise InputError(f"{name} = {filt!r} must be a (num, den) pair in powers of z") from None
    b, a = q_from_z(num, den, name=name)
    if np.any(np.abs(q_roots(a)) >= 1.0):
        raise InputError(f"{name} = {filt!r} is unstable; weighting filters need poles inside the unit circle")
    return b, a


def window_mask(window, n: int) -> np.ndarray:
    """Boolean mask of the samples the criterion sums over.

    Parameters
    ----------
    window : None, (start, stop) or array of bool
        None: all samples; ``(start, stop)``: sample indices ``start <= k <
        stop`` (Python slice semantics, ``stop=None`` for the end); a boolean
        array of length n.
    n : int
        Record length.

    Returns
    -------
    ndarray of bool
    """
    if window is None:
        return np.ones(n, dtype=bool)
    w = np.asarray(window)
    if w.dtype == bool:
        if w.shape != (n,):
            raise InputError(f"window mask has shape {w.shape}; the record has {n} samples")
        mask = w.copy()
    else:
        try:
            start, stop = window
        except (TypeError, ValueError):
            raise InputError(f"window = {window!r} must be None, (start, stop) sample indices or a boolean mask") from None
        mask = np.zeros(n, dtype=bool)
        mask[slice(start, stop)] = True
    if not mask.any():
        raise InputError(f"window = {window!r} selects no samples of the {n}-sample record")
    return mask


@dataclass(frozen=True)
class CriterionSettings:
    """Weights and filters of the criterion.

    Parameters
    ----------
    weight_u : float
        Input weight lambda >= 0.
    L_y, L_u : (num, den) or None
        Weighting filters in powers of z (None: no filtering).
    window : None, (start, stop) or bool mask
        Samples summed over (see `window_mask`).
    """

    weight_u: float = 0.0
    L_y: tuple | None = None
    L_u: tuple | None = None
    window: object = None

    def __post_init__(self) -> None:
        try:
            w = float(self.weight_u)
        except (TypeError, ValueError):
            raise InputError(f"weight_u = {self.weight_u!r} is not a number") from None
        if not 0.0 <= w < np.inf:
            raise InputError(f"weight_u = {self.weight_u!r} is out of range; the input weight must be finite and >= 0")
        object.__setattr__(self, "weight_u", w)
        object.__setattr__(self, "_ly", _filter_q("L_y", self.L_y))
        object.__setattr__(self, "_lu", _filter_q("L_u", self.L_u))

    def filter_y(self, x: np.ndarray) -> np.ndarray:
        """Apply L_y along axis 0."""
        return x if self._ly is None else q_filter(*self._ly, x)

    def filter_u(self, x: np.ndarray) -> np.ndarray:
        """Apply L_u along axis 0."""
        return x if self._lu is None else q_filter(*self._lu, x)


@dataclass
class CriterionGradient:
    """Criterion value, gradient and Gauss-Newton matrix.

    Attributes
    ----------
    J : float
        Criterion value.
    gradient : ndarray
        dJ/drho (estimate or exact, depending on the sensitivities used).
    gauss_newton : ndarray
        R = 1/N sum [ (L_y dy)(L_y dy)^T + lambda (L_u du)(L_u du)^T ].
    """

    J: float
    gradient: np.ndarray
    gauss_newton: np.ndarray


def _as_signal(name, x, n=None):
    a = np.asarray(x, dtype=float)
    if a.ndim != 1 or (n is not None and a.size != n):
        raise InputError(f"{name} must be a 1-D array" + (f" of {n} samples" if n else "") + f"; got shape {a.shape}")
    bad = np.flatnonzero(~np.isfinite(a))
    if bad.size:
        raise InputError(f"{name}[{bad[0]}] = {a[bad[0]]!r} is not finite (NaN or inf in measured data)")
    return a


def _settings(weight_u, L_y, L_u, window, settings):
    return settings if settings is not None else CriterionSettings(weight_u, L_y, L_u, window)


def criterion(y: Sequence[float], u: Sequence[float], y_d: Sequence[float] | None = None, weight_u: float = 0.0,
              L_y=None, L_u=None, window=None, settings: CriterionSettings | None = None) -> float:
    """Quadratic IFT criterion of one experiment.

    Parameters
    ----------
    y, u : array_like
        Measured output and controller output (same length N).
    y_d : array_like, optional
        Desired output (default 0: disturbance rejection).
    weight_u : float, optional
        Input weight lambda >= 0.
    L_y, L_u : (num, den), optional
        Weighting filters in powers of z.
    window : optional
        Samples summed over (see `window_mask`).
    settings : CriterionSettings, optional
        Pre-built settings (overrides the four previous arguments).

    Returns
    -------
    float
        ``J = 1/(2 N_w) sum_w [(L_y (y - y_d))^2 + lambda (L_u u)^2]``.
    """
    s = _settings(weight_u, L_y, L_u, window, settings)
    y = _as_signal("y", y)
    u = _as_signal("u", u, y.size)
    yd = np.zeros_like(y) if y_d is None else _as_signal("y_d", y_d, y.size)
    m = window_mask(s.window, y.size)
    ey = s.filter_y(y - yd)[m]
    eu = s.filter_u(u)[m]
    return float((ey @ ey + s.weight_u * (eu @ eu)) / (2 * m.sum()))


def criterion_gradient(y, u, y_d, dy: np.ndarray, du: np.ndarray, weight_u: float = 0.0, L_y=None, L_u=None,
                       window=None, settings: CriterionSettings | None = None) -> CriterionGradient:
    """Criterion, gradient and Gauss-Newton matrix from output/input sensitivities.

    Parameters
    ----------
    y, u : array_like
        Output and controller output of the normal experiment (length N).
    y_d : array_like or None
        Desired output (None: zero).
    dy, du : ndarray
        Sensitivities dy/drho and du/drho, shape (N, n_rho): IFT estimates from
        the gradient experiments, or exact ones from the CasADi closed loop.
    weight_u, L_y, L_u, window, settings
        As in `criterion`.

    Returns
    -------
    CriterionGradient
    """
    s = _settings(weight_u, L_y, L_u, window, settings)
    y = _as_signal("y", y)
    u = _as_signal("u", u, y.size)
    yd = np.zeros_like(y) if y_d is None else _as_signal("y_d", y_d, y.size)
    dy = np.asarray(dy, dtype=float).reshape(y.size, -1)
    du = np.asarray(du, dtype=float).reshape(y.size, -1)
    if not (np.all(np.isfinite(dy)) and np.all(np.isfinite(du))):
        raise InputError("the sensitivity estimates contain NaN or inf (non-finite measured data in a gradient experiment)")
    m = window_mask(s.window, y.size)
    nw = m.sum()
    ey = s.filter_y(y - yd)[m]
    eu = s.filter_u(u)[m]
    fy = s.filter_y(dy)[m]
    fu = s.filter_u(du)[m]
    lam = s.weight_u
    J = float((ey @ ey + lam * (eu @ eu)) / (2 * nw))
    grad = (fy.T @ ey + lam * (fu.T @ eu)) / nw
    R = (fy.T @ fy + lam * (fu.T @ fu)) / nw
    return CriterionGradient(J=J, gradient=grad, gauss_newton=0.5 * (R + R.T))
