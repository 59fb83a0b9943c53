"""The IFT tuner core shared by `IFTTuner` and `OnlineIFT`.

One place for what every IFT variant needs around its gradient:

* **inputs**: bounds, trust region, step size, the one ``random_state``
  argument (int or Generator; ``seed``/``rng`` are deprecated aliases),
  refusal of complex numbers and of unstable reference models;
* **the damped Gauss-Newton step**: ``min_d 1/2 d^T (R + mu diag R) d +
  gamma g^T d`` in the box given by the bounds and the trust region, solved
  as a small QP (`tuning.ift.constrained_step`, OSQP). ``mu = 0`` is the plain
  Gauss-Newton step. When a proposal is inadmissible (closed loop unstable on
  the model, or non-minimum phase where the (1/C) gradient filters need it)
  the damping ``mu`` grows, which both shortens the step *and* turns it
  towards the scaled steepest-descent direction, so an ill-conditioned R gives
  a short well-directed step instead of a long step scaled down along the same
  bad direction. Such a proposal costs no plant experiment. After an accepted
  step the damping is relaxed again (``mu / 10``) and gamma is reset;
* **noise-aware acceptance**: the criterion's noise level is estimated from
  the normal experiment itself (`criterion_noise`), and a criterion increase
  within that level is not treated as a failed step. Once the noise dominates
  the criterion's changes (``sigma_J > noise_ratio * J``) the step sizes follow
  a Kesten stochastic-approximation sequence ``gamma_k = gamma_0 / (1 + k/2)``,
  where k counts reversals of the step direction: it is constant while the
  iterates move consistently and decreases once they oscillate around the
  optimum, with ``sum gamma_k = inf`` and ``sum gamma_k^2 < inf`` as the
  classical conditions require. Backtracking never drives gamma below
  ``gamma_floor * gamma_0``;
* **stall detection and status**: ``"converged"`` (the predicted decrease of
  the next Gauss-Newton step is below ``tol`` relative to J), ``"stalled"``
  (``patience`` iterations in a row without an accepted move, or no admissible
  step at all) or ``"max_iterations"``; a stall emits a `UserWarning` that
  names the cause.
"""

from __future__ import annotations

import warnings
from collections import Counter
from typing import Sequence

import numpy as np

from ipmc_opt import InputError

from .controllers import Controller, q_roots

__all__ = ["TunerCore", "resolve_random_state", "damped_step", "criterion_noise", "output_noise", "check_real",
           "check_reference_model", "STATUSES", "SensitivityLimit"]

#: Final statuses of a tuning run.
STATUSES = ("converged", "max_iterations", "stalled")
#: Largest reference length the tuner accepts (samples); the sensitivities are N x n_rho floats.
MAX_SAMPLES = 10_000_000


def check_real(name: str, value) -> None:
    """Raise `InputError` if ``value`` holds complex numbers.

    numpy would silently drop the imaginary part (with only a ComplexWarning),
    so a complex reference or gain would be tuned as a different real one.

    Parameters
    ----------
    name : str
        Argument name for the message.
    value : object
        Scalar, array or nested sequence.
    """
    if value is None:
        return
    if isinstance(value, dict):
        for k, v in value.items():
            check_real(f"{name}[{k!r}]", v)
        return
    if isinstance(value, (list, tuple)):
        for k, v in enumerate(value):
            check_real(f"{name}[{k}]", v)
        return
    if isinstance(value, (complex, np.complexfloating)) or (isinstance(value, np.ndarray)
                                                             and np.iscomplexobj(value)):
        raise InputError(f"{name} = {value!r} is complex; give real numbers (the loop signals and gains are real)")


def check_reference_model(reference_model) -> tuple:
    """Return ``(num, den)`` of a reference model after checking it is real and stable.

    Parameters
    ----------
    reference_model : (num, den)
        Desired closed loop T_d in powers of z.

    Returns
    -------
    tuple
        ``(num, den)`` unchanged.
    """
    check_real("reference_model", reference_model)
    try:
        num, den = reference_model
    except (TypeError, ValueError):
        raise InputError(f"reference_model = {reference_model!r} must be (num, den) in powers of z or None") from None
    d = np.trim_zeros(np.atleast_1d(np.asarray(den, dtype=float)), "f")
    poles = q_roots(d) if d.size > 1 else np.zeros(0)
    if poles.size and np.max(np.abs(poles)) >= 1.0:
        raise InputError(f"reference_model {reference_model!r} is not stable (pole of modulus "
                         f"{np.max(np.abs(poles)):.6g}); a desired closed loop needs its poles strictly inside "
                         "the unit circle")
    return num, den


def resolve_random_state(random_state=None, seed=None, rng=None, owner: str = "tuner") -> np.random.Generator:
    """The one noise source of a tuner from ``random_state`` (or the deprecated ``seed``/``rng``).

    Parameters
    ----------
    random_state : None, int or numpy.random.Generator
    seed, rng : deprecated aliases of ``random_state``
        Each gives a DeprecationWarning; giving two of them is an error.
    owner : str, optional
        Class name for the messages.

    Returns
    -------
    numpy.random.Generator
    """
    given = {k: v for k, v in (("random_state", random_state), ("seed", seed), ("rng", rng)) if v is not None}
    if len(given) > 1:
        raise InputError(f"{owner}: give only random_state (seed and rng are its deprecated aliases); got "
                         f"{', '.join(given)}")
    for k in ("seed", "rng"):
        if k in given:
            warnings.warn(f"{owner}({k}=...) is deprecated; use random_state=", DeprecationWarning, stacklevel=4)
    value = next(iter(given.values()), None)
    if isinstance(value, np.random.Generator):
        return value
    if value is not None and (isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer))
                              or value < 0):
        raise InputError(f"{owner}: random_state = {value!r} must be an integer >= 0 or a numpy Generator")
    return np.random.default_rng(value)


def damped_step(gradient: np.ndarray, gauss_newton: np.ndarray, gamma: float, damping: float, lower: np.ndarray,
                upper: np.ndarray, rows: np.ndarray | None = None, limits: np.ndarray | None = None) -> np.ndarray:
    """Levenberg-Marquardt-damped Gauss-Newton step in a box.

    Solves ``min_d 1/2 d^T (R + mu diag(R)) d + gamma g^T d`` subject to
    ``lower <= d <= upper`` (Marquardt's scaling: the damping acts in the
    parameters' natural scales, so it is invariant to their units).

    Parameters
    ----------
    gradient : ndarray
        g = dJ/drho.
    gauss_newton : ndarray
        R (symmetric positive semi-definite).
    gamma : float
        Step size (> 0).
    damping : float
        mu >= 0 (0: the Gauss-Newton step).
    lower, upper : ndarray
        Box on the step, ``lower <= 0 <= upper``.
    rows, limits : ndarray, optional
        Linear inequalities ``rows @ d <= limits`` on the step.

    Returns
    -------
    ndarray
    """
    from .ift import constrained_step

    R = np.asarray(gauss_newton, dtype=float)
    if damping > 0:
        dg = np.diag(R).copy()
        dg[dg <= 0] = max(float(np.max(dg)), 1.0) if dg.size else 1.0
        R = R + damping * np.diag(dg)
    return constrained_step(gradient, R, gamma, lower, upper, rows, limits)


def output_noise(y: np.ndarray) -> float:
    """Standard deviation of white measurement noise on an output record, estimated from the record.

    With d = Delta^2 y (second differences), white noise of variance sigma^2
    gives ``E[d_t d_{t+1}] = -4 sigma^2`` while a smooth or slowly oscillating
    response (less than a quarter turn per sample) adds a *positive* product.
    Hence ``sigma^2 = max(0, -mean(d_t d_{t+1})) / 4`` errs towards no noise on a
    noise-free loop (so a real increase of J is never excused as noise there)
    and is unbiased where the noise dominates the second differences (near
    the optimum of a noisy loop, where it matters). The mean is taken over
    blocks of 16 samples and the median over the blocks, so the loop's few
    sharp transients (the first samples after a step) do not mask the noise.

    Parameters
    ----------
    y : ndarray
        Measured output.

    Returns
    -------
    float
        sigma_y (0 for records shorter than 5 samples).
    """
    y = np.asarray(y, dtype=float)
    if y.size < 5:
        return 0.0
    d = np.diff(y, 2)
    prod = d[:-1] * d[1:]
    nb = max(prod.size // 16, 1)
    blocks = [b.mean() for b in np.array_split(prod, nb)]
    c1 = float(np.median(blocks))
    return float(np.sqrt(max(-c1, 0.0) / 4.0))


def criterion_noise(residual: np.ndarray, sigma_y: float) -> float:
    """Standard deviation of the criterion J caused by output noise of level ``sigma_y``.

    For ``J = 1/(2N) sum (d_t + n_t)^2`` with white n of variance sigma^2 the
    variance is ``(mean(d^2) sigma^2 + sigma^4 / 2) / N``, and the measured
    residual gives ``mean(d^2) ~ mean((d + n)^2) - sigma^2``.

    Parameters
    ----------
    residual : ndarray
        The output error entering J (filtered and windowed y - y_d).
    sigma_y : float
        Output noise level (`output_noise`).

    Returns
    -------
    float
        sigma_J.
    """
    res = np.asarray(residual, float)
    n = max(res.size, 1)
    md2 = max(float(np.mean(res ** 2)) - sigma_y ** 2, 0.0)
    return float(np.sqrt((md2 * sigma_y ** 2 + 0.5 * sigma_y ** 4) / n))


class TunerCore:
    """Bounds, trust region, admissibility, damped step and stall bookkeeping of an IFT tuner.

    Subclasses set ``controller``, ``bounds``, ``trust_region``, ``model``
    and call `_setup_core` from their own validation (in ``fit``).
    """

    #: Factor on the damping when a proposal is inadmissible or a step failed.
    DAMPING_UP = 10.0
    #: Starting damping after the first failure.
    DAMPING_START = 1e-3

    # ---- inputs -----------------------------------------------------------------------
    def _setup_core(self, controller: Controller, bounds, trust_region, constraints=None) -> None:
        check_real("bounds", bounds)
        check_real("trust_region", trust_region)
        names = controller.parameter_names
        self._lower, self._upper = self._parse_bounds(bounds, names)
        rho0 = controller.parameters
        if np.any(rho0 < self._lower) or np.any(rho0 > self._upper):
            raise InputError(f"the starting parameters {dict(zip(names, rho0))} lie outside the bounds")
        self._trust = self._parse_trust(trust_region, rho0)
        self._rows, self._limits = self._parse_constraints(constraints, names)
        scale = np.abs(self._rows) @ np.abs(rho0) if self._rows.size else 0.0
        if self._rows.size and np.any(self._rows @ rho0 > self._limits + 1e-9 * np.maximum(scale, np.abs(self._limits))):
            raise InputError(f"the starting parameters {dict(zip(names, rho0))} violate the constraints "
                             f"{constraints!r}; start from a controller that meets them")

    @staticmethod
    def _parse_constraints(constraints, names: Sequence[str]):
        """``[({name: coefficient}, upper), ...]`` -> rows A, limits b of ``A rho <= b``."""
        n = len(names)
        if not constraints:
            return np.zeros((0, n)), np.zeros(0)
        rows, limits = [], []
        for item in constraints:
            try:
                coef, upper = item
                coef, upper = {k: float(v) for k, v in dict(coef).items()}, float(upper)
            except (TypeError, ValueError):
                raise InputError(f"constraint {item!r} must be ({{name: coefficient}}, upper), meaning "
                                 "sum(coefficient * parameter) <= upper") from None
            row = np.zeros(n)
            for k, v in coef.items():
                if k not in names:
                    raise InputError(f"constraint name {k!r} is not a parameter; choose from {names}")
                row[names.index(k)] = v
            if not (np.all(np.isfinite(row)) and np.isfinite(upper)):
                raise InputError(f"constraint {item!r} must have finite coefficients and bound")
            rows.append(row)
            limits.append(upper)
        return np.array(rows), np.array(limits)

    @staticmethod
    def _parse_bounds(b, names: Sequence[str]):
        n = len(names)
        lo, hi = np.full(n, -np.inf), np.full(n, np.inf)
        if b is None:
            return lo, hi
        if isinstance(b, dict):
            for k, v in b.items():
                if k not in names:
                    raise InputError(f"bounds name {k!r} is not a parameter; choose from {names}")
                try:
                    lo[names.index(k)], hi[names.index(k)] = (float(x) for x in v)
                except (TypeError, ValueError):
                    raise InputError(f"bounds[{k!r}] = {v!r} must be a (lower, upper) pair") from None
        else:
            try:
                lo_in, hi_in = b
                lo = np.asarray(lo_in, float) * np.ones(n)
                hi = np.asarray(hi_in, float) * np.ones(n)
            except (TypeError, ValueError):
                raise InputError(f"bounds = {b!r} must be {{name: (lo, hi)}} or (lower, upper) arrays of "
                                 f"{n} values") from None
        if np.any(np.isnan(lo)) or np.any(np.isnan(hi)) or np.any(lo > hi):
            raise InputError(f"bounds = {b!r}: every lower bound must be <= its upper bound")
        return lo, hi

    @staticmethod
    def _parse_trust(t, rho0):
        if t is None:
            return None
        try:
            arr = np.asarray(t, dtype=float)
        except (TypeError, ValueError):
            raise InputError(f"trust_region = {t!r} must be a number or one number per parameter") from None
        if np.any(~np.isfinite(arr)) or np.any(arr <= 0):
            raise InputError(f"trust_region = {t!r} must be positive and finite")
        if arr.ndim == 0:
            return ("relative", float(arr), np.abs(rho0))
        if arr.shape != rho0.shape:
            raise InputError(f"trust_region has {arr.size} values; give one per parameter ({rho0.size}) or a float")
        return ("absolute", arr, None)

    # ---- the step ---------------------------------------------------------------------
    def _step_box(self, rho: np.ndarray, free: Sequence[int]):
        lo = self._lower - rho
        hi = self._upper - rho
        if self._trust is not None:
            mode, val, ref = self._trust
            lim = val * np.maximum(np.abs(rho), ref) if mode == "relative" else val
            lim = np.where(lim > 0, lim, np.inf)
            lo, hi = np.maximum(lo, -lim), np.minimum(hi, lim)
        return lo[free], hi[free]

    def _step_rows(self, rho: np.ndarray, free: Sequence[int]):
        """The linear constraints as rows on the free part of the step: ``A[:, free] d <= b - A rho``."""
        if not getattr(self, "_rows", np.zeros((0, 0))).size:
            return None, None
        return self._rows[:, free], np.maximum(self._limits - self._rows @ rho, 0.0)

    def _admissible(self, ctrl: Controller, need_minimum_phase: bool, checker) -> str | None:
        if need_minimum_phase and not ctrl.is_minimum_phase():
            return "rejected_nonminimum_phase"
        if checker is not None and not checker.is_closed_loop_stable(ctrl):
            return "rejected_unstable"
        return None

    def _propose(self, rho, grad, R, gamma: float, mu: float, flags: list, free: Sequence[int],
                 need_minimum_phase: bool, checker, tries: int):
        """Damped step from rho; grow the damping until the controller is admissible.

        Returns ``(controller or None, step, mu)``; None when no admissible step
        was found within ``tries`` damping increases (no experiment is spent on
        any of the rejected proposals).
        """
        lo, hi = self._step_box(rho, free)
        rows, lim = self._step_rows(rho, free)
        for _ in range(tries + 1):
            d = np.zeros_like(rho)
            d[free] = damped_step(grad, R, gamma, mu, lo, hi, rows, lim)
            # The QP works in scaled variables: keep rounding from crossing a bound (a gain of -1e-36 is negative).
            d = np.clip(rho + d, self._lower, self._upper) - rho
            cand = self.controller.with_parameters(rho + d)
            why = self._admissible(cand, need_minimum_phase, checker)
            if why is None:
                return cand, d, mu
            self._rejections[why] += 1
            if why not in flags:
                flags.append(why)
            mu = max(mu * self.DAMPING_UP, self.DAMPING_START)
        flags.append("step_rejected")
        return None, np.zeros_like(rho), mu

    # ---- stall bookkeeping ------------------------------------------------------------
    def _reset_status(self) -> None:
        self._rejections: Counter = Counter()
        self._no_progress = 0
        self.status_ = "max_iterations"
        self.status_message_ = ""

    def _stall_cause(self) -> str:
        if not self._rejections:
            return "no step lowered the measured criterion beyond its noise level"
        why, n = self._rejections.most_common(1)[0]
        text = {"rejected_nonminimum_phase": "proposed controllers were non-minimum phase (the (1/C) gradient "
                                             "filters would be unstable)",
                "rejected_unstable": "proposed controllers gave an unstable closed loop on the model",
                "backtracked": "the measured criterion rose after every step"}.get(why, why)
        return f"{text} ({n} rejections)"

    def _declare_stall(self, owner: str, cause: str | None = None) -> None:
        self.status_ = "stalled"
        self.status_message_ = f"{owner} stalled: {cause or self._stall_cause()}"
        warnings.warn(self.status_message_ + "; the returned controller is the last accepted one", UserWarning,
                      stacklevel=3)

    def _warn_if_not_better(self, owner: str, j0: float, j1: float, tol: float) -> None:
        if self.status_ != "stalled" and not j1 < j0 - tol:
            self.status_message_ = (f"{owner}: the final criterion {j1:.6g} is no better than the start {j0:.6g} "
                                    "(within its noise level)")
            warnings.warn(self.status_message_, UserWarning, stacklevel=3)


class SensitivityLimit:
    """A model whose admissibility check also bounds the sensitivity peak ``Ms = max |1/(1 + G C_y)|``.

    A criterion such as pure disturbance rejection can have its optimum at
    the stability margin (an integral gain as large as the loop tolerates):
    well defined mathematically, useless on a real rig, where the model is
    wrong by more than that margin. Requiring ``Ms <= ms_max`` on the model
    (2, i.e. a gain margin of at least 2 and a phase margin of at least 29 deg,
    is the classical choice) makes such a criterion well posed. The tuner
    rejects proposals beyond the limit before any experiment (flag
    ``rejected_unstable``) exactly as it rejects unstable ones.

    Parameters
    ----------
    model : object
        The model: ``is_closed_loop_stable(controller)`` and either
        ``frequency_response(f_hz)`` or ``linearization()`` -> (A, B, C).
    ms_max : float, optional
        Largest sensitivity peak allowed (default 2).
    n_frequencies : int, optional
        Frequencies of the grid up to Nyquist (log-spaced; default 400).
    """

    def __init__(self, model, ms_max: float = 2.0, n_frequencies: int = 400) -> None:
        if not (isinstance(ms_max, (int, float)) and 1.0 < ms_max < np.inf):
            raise InputError(f"ms_max = {ms_max!r} must be a number > 1 (|S| = 1 is the open loop)")
        self.model = model
        self.ms_max = float(ms_max)
        nyq = 0.5 / float(model.dt)
        self._f = np.logspace(np.log10(nyq) - 4, np.log10(nyq), n_frequencies)
        self._G = None

    def __getattr__(self, name):
        if name in ("model", "_G", "_f", "ms_max"):
            raise AttributeError(name)
        return getattr(self.model, name)

    def plant_response(self) -> np.ndarray:
        """G at the grid frequencies (computed once)."""
        if self._G is None:
            if hasattr(self.model, "frequency_response"):
                self._G = np.asarray(self.model.frequency_response(self._f))
            else:
                A, B, C = self.model.linearization()
                z = np.exp(2j * np.pi * self._f * float(self.model.dt))
                eye = np.eye(A.shape[0])
                self._G = np.array([(C @ np.linalg.solve(zk * eye - A, B)).item() for zk in z])
        return self._G

    def sensitivity_peak(self, controller: Controller) -> float:
        """``max |S|`` over the grid for the feedback part C_y of ``controller``.

        Parameters
        ----------
        controller : Controller

        Returns
        -------
        float
        """
        c = controller.frequency_response(self._f)["C_y"]
        return float(np.max(np.abs(1.0 / (1.0 + self.plant_response() * c))))

    def is_closed_loop_stable(self, controller: Controller) -> bool:
        """Stable on the model and ``Ms <= ms_max``.

        Parameters
        ----------
        controller : Controller

        Returns
        -------
        bool
        """
        return bool(self.model.is_closed_loop_stable(controller) and self.sensitivity_peak(controller) <= self.ms_max)
