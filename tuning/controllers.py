"""Fixed-structure discrete controllers with parameters tuned by IFT.

Every controller here has a fixed denominator ``D(q^-1)`` and numerators
``N_r(q^-1, rho)``, ``N_y(q^-1, rho)`` that are polynomial in the tuned
parameters ``rho``::

    D(q^-1) u = N_r(q^-1, rho) r - N_y(q^-1, rho) y

(one degree of freedom: ``N_r = N_y``, so ``u = C (r - y)``). Hence
``(1/C) dC/drho_i = (dN_i/drho_i) / N`` is a filter whose poles are the zeros of
the controller: stable exactly when the controller is minimum phase.

Polynomials are handled internally in powers of ``q^-1`` with explicit leading
zeros (delays); `transfer_function` returns the scipy.signal.dlti convention
(descending powers of z). numpy.polymul/polyadd are deliberately not used: they
trim leading zeros, which deletes delays from ``q^-1`` polynomials.
"""

from __future__ import annotations

import warnings
from typing import Sequence

import casadi as ca
import numpy as np
from scipy import signal

from ipmc_opt import InputError

__all__ = [
    "q_mul", "q_add", "q_from_z", "z_from_q", "q_filter", "q_roots",
    "Controller", "PI", "PID", "PID2DOF", "LinearController", "ControllerRunner",
]


def _keyword_dt(owner: str, args: tuple, dt: float | None, names: tuple[str, ...] = ("dt",)) -> list:
    """Resolve the keyword-only ``dt`` (and ``names[1:]``) of ``owner`` given the old positional ``args``.

    Before the one-vocabulary API these were positional; a positional value
    still works with a DeprecationWarning, and a missing ``dt`` is a TypeError
    that says how to call.
    """
    if len(args) > len(names):
        raise TypeError(f"{owner}() takes {len(names)} deprecated positional argument(s) after the gains "
                        f"({', '.join(names)}), got {len(args)}; write {', '.join(n + '=...' for n in names)}")
    values = dict(zip(names, args))
    if args:
        warnings.warn(f"{owner}: passing {', '.join(values)} positionally is deprecated; write "
                      f"{', '.join(f'{k}={v!r}' for k, v in values.items())}", DeprecationWarning, stacklevel=3)
    if "dt" in values and dt is not None:
        raise TypeError(f"{owner}() got dt both positionally and as dt=; give only dt=")
    dt = values.pop("dt", dt)
    if dt is None:
        raise TypeError(f"{owner}() needs the sampling period as a keyword: dt=... [s]")
    return [dt, *values.values()]


# ---------------------------------------------------------------------------------
# Polynomials in q^-1: index i is the coefficient of q^-i; leading zeros are delays.
# ---------------------------------------------------------------------------------
def _as_poly(name: str, c) -> np.ndarray:
    a = np.atleast_1d(np.asarray(c, dtype=float)).ravel()
    if a.size == 0 or not np.all(np.isfinite(a)):
        raise InputError(f"{name} = {c!r} must be a non-empty list of finite coefficients")
    return a


def q_mul(a: Sequence[float], b: Sequence[float]) -> np.ndarray:
    """Product of two polynomials in ``q^-1`` (leading zeros kept).

    Parameters
    ----------
    a, b : array_like
        Coefficients of ``q^0, q^-1, ...``.

    Returns
    -------
    ndarray
        Coefficients of the product, length ``len(a) + len(b) - 1``.
    """
    return np.convolve(np.asarray(a, dtype=float), np.asarray(b, dtype=float))


def q_add(a: Sequence[float], b: Sequence[float]) -> np.ndarray:
    """Sum of two polynomials in ``q^-1``: the shorter is padded at the END.

    Parameters
    ----------
    a, b : array_like
        Coefficients of ``q^0, q^-1, ...``.

    Returns
    -------
    ndarray
        Coefficients of the sum, length ``max(len(a), len(b))``.
    """
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    n = max(a.size, b.size)
    return np.pad(a, (0, n - a.size)) + np.pad(b, (0, n - b.size))


def q_from_z(num: Sequence[float], den: Sequence[float], name: str = "transfer function") -> tuple[np.ndarray, np.ndarray]:
    """Convert a proper transfer function in powers of z to ``q^-1`` form.

    ``num(z)/den(z)`` with ``deg num = m <= deg den = n`` becomes
    ``b(q^-1)/a(q^-1)`` with ``b = [0]*(n-m) + num`` (the relative degree as
    leading zeros, i.e. the delay) and ``a = den``.

    Parameters
    ----------
    num, den : array_like
        Descending powers of z (scipy.signal.dlti convention).
    name : str, optional
        Used in error messages.

    Returns
    -------
    b, a : ndarray
        Coefficients of ``q^0, q^-1, ...``, normalised so that ``a[0] = 1``.
    """
    num = np.trim_zeros(_as_poly(f"{name} numerator", num), "f")
    den = np.trim_zeros(_as_poly(f"{name} denominator", den), "f")
    if den.size == 0:
        raise InputError(f"{name} denominator is all zeros")
    if num.size == 0:
        num = np.zeros(1)
    if num.size > den.size:
        raise InputError(f"{name} is improper (numerator degree {num.size - 1} > denominator degree "
                         f"{den.size - 1}); a causal discrete system needs deg num <= deg den")
    b = np.concatenate([np.zeros(den.size - num.size), num])
    return b / den[0], den / den[0]


def z_from_q(b: Sequence[float], a: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    """Convert ``b(q^-1)/a(q^-1)`` to descending powers of z (same length lists).

    Parameters
    ----------
    b, a : array_like
        Coefficients of ``q^0, q^-1, ...``.

    Returns
    -------
    num, den : ndarray
        Descending powers of z; a common ``z^k`` factor (common trailing zeros)
        is removed.
    """
    b = np.asarray(b, dtype=float)
    a = np.asarray(a, dtype=float)
    n = max(b.size, a.size)
    b = np.pad(b, (0, n - b.size))
    a = np.pad(a, (0, n - a.size))
    while n > 1 and b[n - 1] == 0.0 and a[n - 1] == 0.0:
        n -= 1
    return b[:n].copy(), a[:n].copy()


def q_filter(b: Sequence[float], a: Sequence[float], x: np.ndarray) -> np.ndarray:
    """Filter ``x`` (along axis 0, zero initial conditions) by ``b(q^-1)/a(q^-1)``.

    Parameters
    ----------
    b, a : array_like
        Coefficients of ``q^0, q^-1, ...``; ``a[0]`` must be non-zero.
    x : ndarray
        Signal(s), time along axis 0.

    Returns
    -------
    ndarray
        Filtered signal, same shape as ``x``.
    """
    a = np.asarray(a, dtype=float)
    if a.size == 0 or a[0] == 0.0:
        raise InputError(f"filter denominator {a!r} must have a non-zero leading coefficient (a causal filter)")
    return signal.lfilter(np.asarray(b, dtype=float), a, np.asarray(x, dtype=float), axis=0)


def q_roots(a: Sequence[float]) -> np.ndarray:
    """Roots in the z-plane of a ``q^-1`` polynomial (trailing zeros give roots at 0).

    Parameters
    ----------
    a : array_like
        Coefficients of ``q^0, q^-1, ...`` with ``a[0] != 0``.

    Returns
    -------
    ndarray
        Complex roots of ``a[0] z^n + a[1] z^(n-1) + ... + a[n]``.
    """
    a = np.asarray(a, dtype=float)
    if a.size <= 1:
        return np.zeros(0, dtype=complex)
    return np.roots(a).astype(complex)


# ---------------------------------------------------------------------------------
# The controller family
# ---------------------------------------------------------------------------------
class Controller:
    """Base class: fixed denominator, numerators polynomial in the parameters.

    Subclasses define ``parameter_names``, ``_den`` (``q^-1`` coefficients) and
    ``_numerators(rho)`` returning ``(N_r, N_y)`` as lists of expressions that
    work with floats and CasADi symbols alike.
    """

    parameter_names: tuple[str, ...] = ()
    two_dof: bool = False
    #: Structural leading zeros (delay) shared by every numerator and derivative.
    _lag: int = 0

    def __init__(self, rho: Sequence[float], dt: float) -> None:
        try:
            dt = float(dt)
        except (TypeError, ValueError):
            raise InputError(f"dt = {dt!r} is not a number; give the sampling period in s") from None
        if not 0.0 < dt < np.inf:
            raise InputError(f"dt = {dt!r} is out of range; the sampling period must be finite and > 0 s")
        rho = np.asarray(rho, dtype=float).ravel()
        if rho.size != len(self.parameter_names):
            raise InputError(f"{type(self).__name__} needs {len(self.parameter_names)} parameters "
                             f"{self.parameter_names}; got {rho.size}")
        bad = np.flatnonzero(~np.isfinite(rho))
        if bad.size:
            k = int(bad[0])
            raise InputError(f"{type(self).__name__} parameter {self.parameter_names[k]} = {rho[k]!r} is not finite")
        self.dt = dt
        self._rho = rho
        self._jac_fun: ca.Function | None = None

    # ---- parameters ----------------------------------------------------------------
    @property
    def parameters(self) -> np.ndarray:
        """Tuned parameter vector rho (a copy), in `parameter_names` order."""
        return self._rho.copy()

    def with_parameters(self, rho: Sequence[float]) -> "Controller":
        """Return a new controller of the same structure with parameters ``rho``.

        Parameters
        ----------
        rho : array_like
            New parameter values in `parameter_names` order.

        Returns
        -------
        Controller
        """
        new = object.__new__(type(self))
        new.__dict__.update(self.__dict__)
        Controller.__init__(new, rho, self.dt)
        new._jac_fun = self._jac_fun
        return new

    def to_dict(self) -> dict:
        """JSON-ready description: class, dt, parameters and transfer function(s)."""
        out = {"type": type(self).__name__, "dt": self.dt,
               "parameters": dict(zip(self.parameter_names, map(float, self._rho)))}
        out.update(self._structure())
        if self.two_dof:
            out["transfer_functions"] = {k: {"num": n.tolist(), "den": d.tolist()}
                                         for k, (n, d) in self.transfer_functions().items()}
        else:
            n, d = self.transfer_function()
            out["transfer_function"] = {"num": n.tolist(), "den": d.tolist()}
        return out

    def _structure(self) -> dict:
        return {}

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v:.6g}" for k, v in zip(self.parameter_names, self._rho))
        extra = "".join(f", {k}={v!r}" for k, v in self._structure().items())
        return f"{type(self).__name__}({args}, dt={self.dt:g}{extra})"

    # ---- polynomials -----------------------------------------------------------------
    def _numerators(self, rho):  # pragma: no cover - abstract
        raise NotImplementedError

    @property
    def denominator_q(self) -> np.ndarray:
        """Fixed denominator ``D(q^-1)`` (coefficients of q^0, q^-1, ...)."""
        return np.asarray(self._den, dtype=float).copy()

    def numerators_q(self) -> tuple[np.ndarray, np.ndarray]:
        """Numerators ``(N_r, N_y)`` in ``q^-1`` at the current parameters."""
        nr, ny = self._numerators(list(self._rho))
        return np.array([float(c) for c in nr]), np.array([float(c) for c in ny])

    def _derivatives_q(self) -> tuple[np.ndarray, np.ndarray]:
        """``dN_r/drho`` and ``dN_y/drho`` as arrays (n_rho, len(N)), exact (CasADi AD)."""
        if self._jac_fun is None:
            rho = ca.SX.sym("rho", len(self.parameter_names))
            nr, ny = self._numerators([rho[i] for i in range(rho.numel())])
            nr, ny = ca.vertcat(*nr), ca.vertcat(*ny)
            self._jac_fun = ca.Function("dN", [rho], [ca.jacobian(nr, rho), ca.jacobian(ny, rho)])
        jr, jy = self._jac_fun(self._rho)
        return np.asarray(jr).T, np.asarray(jy).T

    def transfer_function(self) -> tuple[np.ndarray, np.ndarray]:
        """Feedback transfer function ``C_y(z) = N_y/D`` as (num, den), powers of z.

        For a 1-DOF controller this is C; for 2-DOF see `transfer_functions`.

        Returns
        -------
        num, den : ndarray
            Descending powers of z (scipy.signal.dlti convention).
        """
        return z_from_q(self.numerators_q()[1], self._den)

    def minimal_transfer_function(self, tol: float = 1e-9) -> tuple[np.ndarray, np.ndarray]:
        """C_y with common pole/zero pairs cancelled (for stability analysis).

        A PI with ``ki = 0`` is a P controller whose integrator pole is cancelled
        by a zero at z = 1; the stability checks use this minimal form so the
        cancelled mode is not reported as a marginal closed-loop pole.

        Parameters
        ----------
        tol : float, optional
            Distance below which a pole and a zero cancel.

        Returns
        -------
        num, den : ndarray
            Descending powers of z.
        """
        num, den = self.transfer_function()
        num = np.trim_zeros(num, "f")
        den = np.trim_zeros(den, "f")
        if num.size == 0:
            return np.zeros(1), den
        zn = list(np.roots(num)) if num.size > 1 else []
        zd = list(np.roots(den)) if den.size > 1 else []
        keep_d = []
        for p in zd:
            match = [i for i, z in enumerate(zn) if abs(z - p) <= tol * (1 + abs(p))]
            if match:
                zn.pop(match[0])
            else:
                keep_d.append(p)
        num_m = num[0] * np.real(np.poly(zn)) if zn else num[:1].copy()
        den_m = den[0] * np.real(np.poly(keep_d)) if keep_d else den[:1].copy()
        return num_m, den_m

    def transfer_functions(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """``{"C_r": (num, den), "C_y": (num, den)}`` in powers of z (u = C_r r - C_y y).

        Returns
        -------
        dict
        """
        nr, ny = self.numerators_q()
        return {"C_r": z_from_q(nr, self._den), "C_y": z_from_q(ny, self._den)}

    def zeros(self) -> np.ndarray:
        """Zeros of the controller whose inverse the IFT filters use (C, or C_r for 2-DOF).

        Returns
        -------
        ndarray
            Complex zeros in the z-plane.
        """
        n = self.numerators_q()[0][self._lag:]
        return q_roots(n)

    def is_minimum_phase(self) -> bool:
        """True when the gradient filters (1/C) dC/drho are causal and stable.

        That needs a non-zero leading numerator coefficient and every zero of C
        (of C_r for a 2-DOF controller) strictly inside the unit circle.

        Returns
        -------
        bool
        """
        n = self.numerators_q()[0][self._lag:]
        if abs(n[0]) <= 1e-14 * max(1.0, float(np.max(np.abs(n)))):
            return False
        z = self.zeros()
        return bool(np.all(np.abs(z) < 1.0))

    def gradient_filters_q(self) -> dict[str, list[tuple[np.ndarray, np.ndarray]]]:
        """``q^-1`` filters ``(1/C_r) dC_r/drho_i`` and ``(1/C_r) dC_y/drho_i``.

        Returns
        -------
        dict
            ``{"C_r": [(b, a), ...], "C_y": [(b, a), ...]}`` (equal for 1-DOF).
        """
        # The structural delay cancels between dN/drho and N, so it is removed.
        d = self._lag
        nr = self.numerators_q()[0][d:]
        jr, jy = self._derivatives_q()
        return {"C_r": [(jr[i, d:], nr) for i in range(jr.shape[0])],
                "C_y": [(jy[i, d:], nr) for i in range(jy.shape[0])]}

    def gradient_filters(self):
        """Filters (1/C) dC/drho_i as (num, den) in powers of z.

        Returns
        -------
        list of (num, den) or dict
            1-DOF: one (num, den) per parameter. 2-DOF: ``{"C_r": [...],
            "C_y": [...]}`` holding (1/C_r) dC_r/drho_i and (1/C_r) dC_y/drho_i.
            The filters are unstable when `is_minimum_phase` is False.
        """
        f = self.gradient_filters_q()
        conv = {k: [z_from_q(b, a) for b, a in v] for k, v in f.items()}
        return conv if self.two_dof else conv["C_y"]

    def frequency_response(self, f_hz: Sequence[float]) -> dict[str, np.ndarray]:
        """Complex frequency responses of C_r and C_y at frequencies ``f_hz`` [Hz].

        Parameters
        ----------
        f_hz : array_like
            Frequencies in Hz (below the Nyquist frequency 1/(2 dt)).

        Returns
        -------
        dict
            ``{"C_r": array, "C_y": array}``.
        """
        w = 2 * np.pi * np.asarray(f_hz, dtype=float) * self.dt
        out = {}
        for k, (n, d) in self.transfer_functions().items():
            _, h = signal.freqz(n, d, worN=w)
            out[k] = h
        return out

    # ---- time domain -----------------------------------------------------------------
    @property
    def state_size(self) -> int:
        """Size of the controller state of `casadi_update` (past r, y and u)."""
        nb = len(self._numerators(list(self._rho))[0])
        return 2 * (nb - 1) + (len(self._den) - 1)

    def start(self) -> "ControllerRunner":
        """A stateful runner at rest: ``runner.step(r_k, y_k) -> u_k``.

        Returns
        -------
        ControllerRunner
        """
        nr, ny = self.numerators_q()
        return ControllerRunner(nr, ny, np.asarray(self._den, dtype=float))

    def casadi_update(self) -> ca.Function:
        """CasADi Function ``(state, r_k, y_k, rho) -> (state_next, u_k)``.

        The state holds past references, measurements and controller outputs
        (`state_size` entries, zero at rest); ``rho`` is symbolic so the closed
        loop can be differentiated with respect to it.

        Returns
        -------
        casadi.Function
        """
        return _casadi_update(self)

    def _update_expr(self, state, r, y, rho):
        nr, ny = self._numerators([rho[i] for i in range(rho.numel())])
        den = [float(c) for c in self._den]
        nb, na = len(nr), len(den)
        rp = [state[i] for i in range(nb - 1)]
        yp = [state[nb - 1 + i] for i in range(nb - 1)]
        up = [state[2 * (nb - 1) + i] for i in range(na - 1)]
        acc = nr[0] * r - ny[0] * y
        for i in range(1, nb):
            acc += nr[i] * rp[i - 1] - ny[i] * yp[i - 1]
        for i in range(1, na):
            acc -= den[i] * up[i - 1]
        u = acc / den[0]
        if nb == 1:
            nxt = ([u] + up[:-1]) if na > 1 else []
        else:
            nxt = [r] + rp[:-1] + [y] + yp[:-1] + (([u] + up[:-1]) if na > 1 else [])
        return nxt, u


_UPDATE_CACHE: dict = {}


def _casadi_update(ctrl: Controller) -> ca.Function:
    key = (type(ctrl), ctrl._structure_key())
    if key not in _UPDATE_CACHE:
        nx = ctrl.state_size
        s = ca.SX.sym("state", nx)
        r = ca.SX.sym("r")
        y = ca.SX.sym("y")
        rho = ca.SX.sym("rho", len(ctrl.parameter_names))
        nxt, u = ctrl._update_expr(s, r, y, rho)
        _UPDATE_CACHE[key] = ca.Function(f"{type(ctrl).__name__}_update", [s, r, y, rho],
                                         [ca.vertcat(*nxt) if nxt else ca.SX(0, 1), u],
                                         ["state", "r", "y", "rho"], ["state_next", "u"])
    return _UPDATE_CACHE[key]


class ControllerRunner:
    """Sample-by-sample realisation of ``D u = N_r r - N_y y`` from rest.

    Parameters
    ----------
    nr, ny, den : ndarray
        ``q^-1`` coefficients of N_r, N_y and D (``den[0] != 0``).
    """

    def __init__(self, nr: np.ndarray, ny: np.ndarray, den: np.ndarray) -> None:
        self.nr, self.ny, self.den = nr, ny, den
        self._r = np.zeros(len(nr))
        self._y = np.zeros(len(ny))
        self._u = np.zeros(len(den))

    def step(self, r_k: float, y_k: float) -> float:
        """Controller output u_k for reference r_k and measurement y_k.

        Parameters
        ----------
        r_k, y_k : float
            Reference and measured output at sample k.

        Returns
        -------
        float
            u_k (the controller's own output, before any actuator limit).
        """
        self._r = np.roll(self._r, 1)
        self._r[0] = r_k
        self._y = np.roll(self._y, 1)
        self._y[0] = y_k
        acc = self.nr @ self._r - self.ny @ self._y - self.den[1:] @ self._u[:-1]
        u = acc / self.den[0]
        self._u = np.roll(self._u, 1)
        self._u[0] = u
        return float(u)


def _check_tf(name: str, value) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{name} = {value!r} is not a number") from None
    if not np.isfinite(v):
        raise InputError(f"{name} = {value!r} is not finite")
    return v


class PI(Controller):
    """Discrete PI controller ``C(q) = kp + ki*dt/(1 - q^-1)`` (backward-Euler integral).

    Parameters
    ----------
    kp : float
        Proportional gain [u per y unit].
    ki : float
        Integral gain [u per y unit per s]; with ``dt = 1`` this is the
        per-sample gain of ``kp + ki/(1 - q^-1)``.
    dt : float
        Sampling period [s], keyword-only (a positional ``dt`` is deprecated).
    """

    parameter_names = ("kp", "ki")

    def __init__(self, kp: float, ki: float, *args: float, dt: float | None = None) -> None:
        dt, = _keyword_dt("PI", args, dt)
        self._den = np.array([1.0, -1.0])
        super().__init__([kp, ki], dt)

    def _structure_key(self):
        return (self.dt,)

    def _numerators(self, rho):
        kp, ki = rho
        n = [kp + ki * self.dt, -kp]
        return n, n


class PID(Controller):
    """Parallel PID with filtered derivative, backward-Euler discretised.

    ``C(q) = kp + ki*dt/(1 - q^-1) + kd*(1 - q^-1)/((tf + dt) - tf*q^-1)``, i.e.
    ``kp + ki/s + kd*s/(tf*s + 1)`` with ``s -> (1 - q^-1)/dt``.

    Parameters
    ----------
    kp, ki, kd : float
        Proportional [u/y], integral [u/(y s)] and derivative [u s/y] gains.
    dt : float
        Sampling period [s], keyword-only (a positional ``dt`` is deprecated).
    tf : float, optional
        Derivative filter time constant [s], fixed (not tuned); default ``dt``.
    """

    parameter_names = ("kp", "ki", "kd")

    def __init__(self, kp: float, ki: float, kd: float, *args: float, dt: float | None = None,
                 tf: float | None = None) -> None:
        dt, *rest = _keyword_dt(type(self).__name__, args, dt, ("dt", "tf"))
        if rest:
            if tf is not None:
                raise TypeError(f"{type(self).__name__}() got tf both positionally and as tf=; give only tf=")
            tf = rest[0]
        dtf = _check_tf("dt", dt)
        self.tf = dtf if tf is None else _check_tf("tf", tf)
        if self.tf < 0:
            raise InputError(f"tf = {tf!r} is out of range; the derivative filter time constant must be >= 0 s")
        self._a = self.tf / (self.tf + dtf)
        self._den = q_mul([1.0, -1.0], [1.0, -self._a])
        super().__init__(self._initial(kp, ki, kd), dt)

    def _initial(self, kp, ki, kd, *rest):
        return [kp, ki, kd, *rest]

    def _structure(self) -> dict:
        return {"tf": self.tf}

    def _structure_key(self):
        return (self.dt, self.tf)

    def _terms(self, kp, ki, kd):
        # kp (1-q)(1-a q) + ki dt (1-a q) + kd/(tf+dt) (1-q)^2, q = q^-1
        a, dt = self._a, self.dt
        g = kd / (self.tf + dt)
        return [kp + ki * dt + g,
                -kp * (1 + a) - ki * dt * a - 2 * g,
                kp * a + g]

    def _numerators(self, rho):
        kp, ki, kd = rho
        n = self._terms(kp, ki, kd)
        return n, n


class PID2DOF(PID):
    """Two-degree-of-freedom PID with set-point weights b (proportional), c (derivative).

    ``u = kp (b r - y) + ki dt/(1 - q^-1) (r - y) + kd (1 - q^-1)/((tf + dt) - tf q^-1) (c r - y)``,
    so ``C_y`` is the `PID` and ``C_r`` its set-point-weighted twin. All five
    of (kp, ki, kd, b, c) are parameters; `IFTTuner` can tune a subset
    (``free=``), for example C_y first for disturbance rejection, then b, c.

    Parameters
    ----------
    kp, ki, kd : float
        PID gains as in `PID`.
    b, c : float
        Set-point weights of the proportional and derivative terms, keyword-only
        (positional values are refused: they used to be taken as ``b``, ``c``).
    dt : float
        Sampling period [s], keyword-only (a positional ``dt`` is deprecated).
    tf : float, optional
        Derivative filter time constant [s]; default ``dt``.
    """

    parameter_names = ("kp", "ki", "kd", "b", "c")
    two_dof = True

    def __init__(self, kp: float, ki: float, kd: float, *args: float, b: float = 1.0, c: float = 0.0,
                 dt: float | None = None, tf: float | None = None) -> None:
        if args:
            # PID2DOF(1, 2, 0.1, 0.01) used to take 0.01 as b while PID(1, 2, 0.1, 0.01) takes it as dt:
            # refuse rather than guess which was meant.
            raise TypeError(f"PID2DOF() takes b, c, dt and tf as keywords only (got {len(args)} positional value(s) "
                            f"after kp, ki, kd: {', '.join(map(repr, args))}); write "
                            "PID2DOF(kp, ki, kd, b=..., c=..., dt=..., tf=...)")
        if dt is None:
            raise TypeError("PID2DOF() needs the sampling period as a keyword: dt=... [s]")
        self._bc = (b, c)
        super().__init__(kp, ki, kd, dt=dt, tf=tf)

    def _initial(self, kp, ki, kd, *rest):
        return [kp, ki, kd, *self._bc]

    def _numerators(self, rho):
        kp, ki, kd, b, c = rho
        a, dt = self._a, self.dt
        g = kd / (self.tf + dt)
        ny = self._terms(kp, ki, kd)
        nr = [kp * b + ki * dt + g * c,
              -kp * b * (1 + a) - ki * dt * a - 2 * g * c,
              kp * b * a + g * c]
        return nr, ny

    def transfer_function(self) -> tuple[np.ndarray, np.ndarray]:
        """Feedback part ``C_y`` (num, den) in powers of z; `transfer_functions` gives both.

        Returns
        -------
        num, den : ndarray
        """
        return super().transfer_function()


class LinearController(Controller):
    """General linear controller with free numerator and fixed denominator.

    ``C(z) = (b_0 z^m + ... + b_m) / den(z)``: the numerator coefficients are the
    tuned parameters ``b0, b1, ...``.

    Parameters
    ----------
    num : sequence of float
        Initial numerator, descending powers of z (``len(num) <= len(den)``).
    den : sequence of float
        Fixed denominator, descending powers of z (``den[0] != 0``).
    dt : float
        Sampling period [s], keyword-only (a positional ``dt`` is deprecated).
    """

    def __init__(self, num: Sequence[float], den: Sequence[float], *args: float, dt: float | None = None) -> None:
        dt, = _keyword_dt("LinearController", args, dt)
        num = _as_poly("num", num)
        den = _as_poly("den", den)
        if den[0] == 0.0:
            raise InputError(f"den = {den.tolist()!r}: the leading coefficient must be non-zero")
        if num.size > den.size:
            raise InputError(f"num has {num.size} coefficients but den only {den.size}: the controller "
                             "would be improper (non-causal); use len(num) <= len(den)")
        self._den = den.copy()
        self._lag = den.size - num.size
        self.parameter_names = tuple(f"b{i}" for i in range(num.size))
        super().__init__(num, dt)

    def _structure(self) -> dict:
        return {"den": self._den.tolist()}

    def _structure_key(self):
        return (tuple(self._den), self._lag, len(self.parameter_names))

    def _numerators(self, rho):
        n = [0.0] * self._lag + list(rho)
        return n, n

    def transfer_function(self) -> tuple[np.ndarray, np.ndarray]:
        """``(num, den)`` in powers of z, with ``num`` the current parameters.

        Returns
        -------
        num, den : ndarray
        """
        return self._rho.copy(), self._den.copy()
