"""Bounded least-squares engine core, model-agnostic.

`levenberg_marquardt` minimises ``0.5 * ||r(x)||^2`` for a callable returning the
residual vector and its exact Jacobian. It is a scaled Levenberg-Marquardt
method in the spirit of MINPACK's ``lmder`` (Moré 1978): the step solves the
damped problem ``min ||J p + r||^2 + lam ||D p||^2`` by an orthogonal
factorisation of the stacked matrix (never the normal equations, which would
square the condition number of Jacobians such as those of polynomial or
multi-exponential models), with ``D`` the running maximum of the Jacobian's
column norms (or ``1/x_scale``) and the damping updated from the ratio of actual
to predicted reduction (Nielsen 1999). Near the end, when the cost changes
are down to rounding noise, a rejected step is still taken if it reduces the
scaled gradient, so with ``ftol=0`` the solve runs to the accuracy the exact
Jacobian allows (10+ certified NIST digits). Bounds are handled by an active set
(variables held at a bound when the gradient pushes them outwards) and by
projecting the step onto the box.

`_gauss_newton_polish` (used by `curve_fit` after MINPACK) takes a point near an
unconstrained minimum to the rounding level of the residuals with full
Gauss-Newton steps, or Newton steps when the caller supplies the second-order
term and Gauss-Newton converges only linearly.

`solve_ipopt_gauss_newton` solves the same problem with IPOPT and a
Gauss-Newton Hessian for residuals written as CasADi Functions, so both solvers
can be compared on one residual.

The helpers `covariance_from_jacobian`, `correlation` and `identifiability`
turn the Jacobian at the optimum into uncertainties and name the parameter
combinations the data cannot determine.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import casadi as ca
import numpy as np
import scipy.linalg
from scipy.linalg.lapack import dgesdd as _gesdd
from scipy.linalg.lapack import dpotrf as _potrf
from scipy.linalg.lapack import dpotrs as _potrs

from ipmc_opt.api import renamed_keywords
from ipmc_opt import InputError

__all__ = [
    "LeastSquaresResult",
    "levenberg_marquardt",
    "solve_ipopt_gauss_newton",
    "covariance_from_jacobian",
    "correlation",
    "identifiability",
    "Identifiability",
    "Combination",
]

_EPS = np.finfo(float).eps
#: Relative cost changes below this count as rounding noise of the residuals (which
#: carry the rounding of the data, |y| eps, against a much smaller |r|).
_END_GAME_RTOL = 1e-10
#: Gauss-Newton polish: converged when the step is within this factor of the step the
#: rounding of the residuals gives, or stopped shrinking within `_NOISE_STALL` of it (on
#: the NIST problems the certified 11 digits are reached below about 1e3 times).
_NOISE_STEPS, _NOISE_STALL = 10.0, 100.0


@dataclass
class LeastSquaresResult:
    """Outcome of a least-squares solve.

    Attributes
    ----------
    x : ndarray
        Solution (in the coordinates the residual function takes).
    cost : float
        ``0.5 * ||residual||^2`` at `x`.
    residual : ndarray
        Residual vector at `x`, shape (m,).
    jacobian : ndarray
        Jacobian of the residual at `x`, shape (m, n).
    iterations : int
        Number of linearisations (outer iterations).
    n_evaluations : int
        Number of calls of the residual function.
    status : str
        ``"converged"``, ``"max_iterations"``, ``"stopped"`` (by the callback) or
        ``"failed"``.
    message : str
        Which test ended the solve, in words.
    success : bool
        True when `status` is ``"converged"``.
    seconds : float
        Wall-clock time of the solve [s].
    optimality : float
        Largest cosine between the residual and a free Jacobian column
        (0 at an exact stationary point; scale invariant).
    active_mask : ndarray
        Per variable: -1 held at its lower bound, +1 at its upper bound, 0 free.
    solver : str
        ``"lm"`` or ``"ipopt-gn"``.
    n_jacobians : int
        Number of Jacobian evaluations (equal to `n_evaluations` unless a
        separate residual function was given).
    """

    x: np.ndarray
    cost: float
    residual: np.ndarray
    jacobian: np.ndarray
    iterations: int
    n_evaluations: int
    status: str
    message: str
    success: bool
    seconds: float
    optimality: float = float("nan")
    active_mask: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    solver: str = "lm"
    n_jacobians: int = 0

    def __str__(self) -> str:
        lines = [
            f"[[Least squares ({self.solver})]]",
            f"    status       = {self.status} ({self.message})",
            f"    cost         = {self.cost:.10g}",
            f"    iterations   = {self.iterations}",
            f"    evaluations  = {self.n_evaluations} (Jacobians {self.n_jacobians})",
            f"    optimality   = {self.optimality:.3g}",
            f"    seconds      = {self.seconds:.3g}",
            f"    data points  = {self.residual.size}",
            f"    variables    = {self.x.size}",
        ]
        for i, v in enumerate(self.x):
            flag = {-1: "  (at lower bound)", 1: "  (at upper bound)"}.get(int(self.active_mask[i]) if self.active_mask.size else 0, "")
            lines.append(f"    x[{i}] = {v:.12g}{flag}")
        return "\n".join(lines)

    def to_dict(self, arrays: bool = False) -> dict[str, Any]:
        """JSON-serialisable summary.

        Parameters
        ----------
        arrays : bool, optional
            Also include the residual vector and the Jacobian (as nested lists).

        Returns
        -------
        dict
            ``x``, ``cost``, ``iterations``, ``n_evaluations``, ``status``,
            ``message``, ``success``, ``seconds``, ``optimality``,
            ``active_mask``, ``solver`` (and ``residual``, ``jacobian``).
        """
        out: dict[str, Any] = {
            "x": [float(v) for v in self.x],
            "cost": float(self.cost),
            "iterations": int(self.iterations),
            "n_evaluations": int(self.n_evaluations),
            "n_jacobians": int(self.n_jacobians),
            "status": self.status,
            "message": self.message,
            "success": bool(self.success),
            "seconds": float(self.seconds),
            "optimality": float(self.optimality),
            "active_mask": [int(v) for v in self.active_mask],
            "solver": self.solver,
        }
        if arrays:
            out["residual"] = [float(v) for v in self.residual]
            out["jacobian"] = np.asarray(self.jacobian, dtype=float).tolist()
        return out


def _as_bounds(bounds, n: int) -> tuple[np.ndarray, np.ndarray]:
    if isinstance(bounds, tuple) and len(bounds) == 2 and bounds[0] is not None and bounds[1] is not None \
            and np.ndim(bounds[0]) == 0 and np.ndim(bounds[1]) == 0 and bounds[0] == -np.inf and bounds[1] == np.inf:
        return np.full(n, -np.inf), np.full(n, np.inf)  # the common unbounded case, without the checks below
    try:
        lo, hi = bounds
    except (TypeError, ValueError):
        raise InputError(f"bounds = {bounds!r} must be a pair (lower, upper) of scalars or length-{n} arrays") from None
    lo = np.broadcast_to(np.asarray(lo, dtype=float), (n,)).copy()
    hi = np.broadcast_to(np.asarray(hi, dtype=float), (n,)).copy()
    if np.any(np.isnan(lo)) or np.any(np.isnan(hi)):
        raise InputError("bounds contain NaN; use -inf/inf for unbounded variables")
    bad = np.flatnonzero(lo >= hi)
    if bad.size:
        k = int(bad[0])
        raise InputError(f"bounds for variable {k}: lower {lo[k]!r} >= upper {hi[k]!r}; each lower bound must be below its upper bound")
    return lo, hi


def _call(fun: Callable, x: np.ndarray, m: int | None, n: int) -> tuple[np.ndarray, np.ndarray]:
    r, J = fun(x.copy())
    r, J = np.asarray(r), np.asarray(J)
    if r.dtype.kind == "c" or J.dtype.kind == "c":
        raise InputError("fun returned a complex residual or Jacobian; least squares needs real values (stack real and imaginary parts)")
    r = r.astype(float, copy=False).ravel()
    J = J.astype(float, copy=False)
    if J.ndim == 1 and n == 1:
        J = J.reshape(-1, 1)
    if J.shape != (r.size, n):
        raise InputError(f"fun returned a Jacobian of shape {J.shape}; with {r.size} residuals and {n} variables it must be ({r.size}, {n})")
    if m is not None and r.size != m:
        raise InputError(f"fun returned {r.size} residuals after returning {m} at the start; the residual length must not change")
    return r, J


def _norm(v: np.ndarray) -> float:
    return math.sqrt(float(v @ v))


def _colnorms(J: np.ndarray) -> np.ndarray:
    return np.sqrt(np.einsum("ij,ij->j", J, J))


def _call_residual(residual: Callable, x: np.ndarray, m: int) -> np.ndarray:
    r = np.asarray(residual(x.copy()), dtype=float).ravel()
    if r.size != m:
        raise InputError(f"residual returned {r.size} values but fun returned {m}; both must give the same residual vector")
    return r


def _cosine_optimality(J: np.ndarray, r: np.ndarray, free: np.ndarray) -> float:
    rnorm = _norm(r)
    if rnorm == 0.0 or not free.any():
        return 0.0
    Jf = J if free.all() else J[:, free]
    cn = _colnorms(Jf)
    g = np.abs(Jf.T @ r)
    with np.errstate(invalid="ignore", divide="ignore"):
        cos = np.where(cn > 0, g / (cn * rnorm), 0.0)
    return float(np.max(cos))


@renamed_keywords(max_iterations="max_iter")
def levenberg_marquardt(
    fun: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]],
    x0: Sequence[float],
    bounds: tuple = (-np.inf, np.inf),
    x_scale: Sequence[float] | None = None,
    max_iter: int = 100,
    ftol: float = 1e-10,
    xtol: float = 1e-10,
    gtol: float = 1e-10,
    callback: Callable[[int, np.ndarray, float], Any] | None = None,
    damping: float = 1e-3,
    residual: Callable[[np.ndarray], np.ndarray] | None = None,
    strategy: str = "nielsen",
) -> LeastSquaresResult:
    """Minimise ``0.5 * ||r(x)||^2`` subject to bounds with a scaled Levenberg-Marquardt method.

    Parameters
    ----------
    fun : callable
        ``fun(x) -> (r, J)``: residual vector, shape (m,), and its exact
        Jacobian, shape (m, n), as numpy arrays. Non-finite values at a trial
        point make the solver shorten the step.
    x0 : array_like, shape (n,)
        Start; clipped into the bounds.
    bounds : (lower, upper), optional
        Scalars or arrays of length n; ``-inf``/``inf`` for none.
    x_scale : array_like, optional
        Typical magnitude of each variable. By default the scaling follows the
        Jacobian's column norms (invariant to rescaling a variable).
    max_iter : int, optional
        Largest number of linearisations (``max_iterations=`` is its deprecated alias).
    ftol : float, optional
        Stop when both the actual and predicted relative reduction of the
        cost in a step are below `ftol`. ``0`` switches the test off: the
        solve then ends on `xtol`/`gtol`, with the end game (relative cost
        changes below 1e-10) judged by the gradient instead of the cost.
    xtol : float, optional
        Stop when the scaled step is below ``xtol * (xtol + ||D x||)``.
    gtol : float, optional
        Stop when the cosine between the residual and every free Jacobian
        column is below `gtol`.
    callback : callable, optional
        ``callback(iteration, x, cost)`` after each iteration; returning True
        stops the solve with status ``"stopped"``.
    damping : float, optional
        Initial damping relative to the largest scaled diagonal of ``J^T J``.
    residual : callable, optional
        ``residual(x) -> r`` alone, when it is much cheaper than `fun`: trial
        points are then evaluated without the Jacobian, and `fun` is called
        only at accepted points (``n_jacobians`` in the result counts those).
    strategy : {"nielsen", "trust-region"}, optional
        How the damping follows the gain ratio: Nielsen's smooth update of the
        damping itself (default), or Moré's trust radius in scaled coordinates
        with the damping solved for each radius (MINPACK's ``lmder``).

    Returns
    -------
    LeastSquaresResult
        Solution, cost, residual and Jacobian at the solution, counts, status.

    Raises
    ------
    ipmc_opt.InputError
        Bad `x0`, `bounds`, `x_scale`, tolerances, or a residual/Jacobian of
        inconsistent shape.
    """
    # Overflow at trial points is expected (the step is then shortened): one error
    # state for the whole solve instead of a context manager per evaluation.
    with np.errstate(over="ignore", invalid="ignore", divide="ignore", under="ignore"):
        return _levenberg_marquardt(fun, x0, bounds, x_scale, max_iter, ftol, xtol, gtol, callback, damping, residual,
                                    strategy)


def _levenberg_marquardt(fun, x0, bounds, x_scale, max_iter, ftol, xtol, gtol, callback, damping, residual,
                         strategy) -> LeastSquaresResult:
    t_start = time.perf_counter()
    if np.iscomplexobj(x0):
        raise InputError("x0 is complex; the variables must be real (split real and imaginary parts into two variables)")
    x = np.array(x0, dtype=float).ravel()
    n = x.size
    if n == 0:
        raise InputError("x0 is empty; at least one variable is needed")
    if not np.all(np.isfinite(x)):
        raise InputError(f"x0 = {x!r} contains non-finite values; the start must be finite")
    lo, hi = _as_bounds(bounds, n)
    if int(max_iter) < 0:
        raise InputError(f"max_iter = {max_iter!r} must be >= 0")
    for name, tol in (("ftol", ftol), ("xtol", xtol), ("gtol", gtol)):
        if not (tol >= 0 and math.isfinite(tol)):
            raise InputError(f"{name} = {tol!r} must be a finite number >= 0")
    if strategy not in ("nielsen", "trust-region"):
        raise InputError(f"strategy = {strategy!r}; allowed 'nielsen' or 'trust-region'")
    fixed_scale = x_scale is not None
    if fixed_scale:
        xs = np.broadcast_to(np.asarray(x_scale, dtype=float), (n,))
        if not np.all(np.isfinite(xs)) or np.any(xs <= 0):
            raise InputError(f"x_scale = {x_scale!r} must be finite and > 0 for every variable")
        D = 1.0 / xs
    x = np.clip(x, lo, hi)

    r, J = _call(fun, x, None, n)
    m = r.size
    nfev = njev = 1

    def done(status: str, message: str, iterations: int, active: np.ndarray) -> LeastSquaresResult:
        # r and J are never modified in place (each evaluation returns new arrays): no copies.
        finite = bool(np.isfinite(r).all())
        return LeastSquaresResult(
            x=x.copy(), cost=0.5 * float(r @ r) if finite else float("nan"), residual=r,
            jacobian=J, iterations=iterations, n_evaluations=nfev, n_jacobians=njev, status=status, message=message,
            success=status == "converged", seconds=time.perf_counter() - t_start,
            optimality=_cosine_optimality(J, r, active == 0) if finite and np.isfinite(J).all() else float("nan"),
            active_mask=active.copy(), solver="lm")

    zero_active = np.zeros(n, dtype=int)
    if not (np.all(np.isfinite(r)) and np.all(np.isfinite(J))):
        return done("failed", "the residual or Jacobian is not finite at the start", 0, zero_active)
    cost = 0.5 * float(r @ r)
    colnorm = _colnorms(J)
    if not fixed_scale:
        D = np.where(colnorm > 0, colnorm, 1.0)
    lam = float(damping) * float(np.max((colnorm / D) ** 2)) if np.any(colnorm > 0) else float(damping)
    lam = max(lam, 1e-300)
    nu = 2.0
    active = zero_active.copy()
    bounded = bool(np.isfinite(lo).any() or np.isfinite(hi).any())
    all_free = np.ones(n, dtype=bool)
    trust = strategy == "trust-region"
    # Moré's trust radius in scaled coordinates, as MINPACK (factor 100).
    delta = 100.0 * _norm(D * x) or 100.0

    for iteration in range(1, int(max_iter) + 1):
        g = J.T @ r
        if bounded:
            # Hold a variable at its bound only while the descent direction points out of the box.
            span = np.maximum(1.0, np.abs(x))
            at_lo = (x <= lo + 4 * _EPS * span) & (g > 0)
            at_hi = (x >= hi - 4 * _EPS * span) & (g < 0)
            active = np.where(at_lo, -1, np.where(at_hi, 1, 0))
            free = active == 0
        else:
            free = all_free
        if cost == 0.0:
            return done("converged", "the residual is exactly zero", iteration - 1, active)
        colnorm = _colnorms(J)
        rnorm = math.sqrt(2.0 * cost)
        cosines = np.where(colnorm > 0, np.abs(g) / (colnorm * rnorm), 0.0)
        if (float(cosines.max()) <= gtol) if not bounded else (not np.any(free) or float(np.max(cosines[free])) <= gtol):
            if not np.any(free):
                return done("converged", "every variable is held at a bound by the gradient", iteration - 1, active)
            return done("converged", f"gradient test: residual orthogonal to the Jacobian columns within gtol={gtol:g}", iteration - 1, active)
        if not fixed_scale:
            D = np.maximum(D, colnorm)
        nf = int(free.sum())
        Df = D[free] if nf < n else D
        Jf = (J[:, free] if nf < n else J) / Df
        # One factorisation per linearisation: the SVD of the scaled Jacobian (of its
        # triangular factor when tall), so each damping trial is O(n) -- the damped step
        # min ||Jf q + r||^2 + lam ||q||^2 is -V diag(s / (s^2 + lam)) U^T r, never the
        # normal equations (which square the condition number).
        try:
            if m > 8 * nf:
                # Q is never formed (it would be one more m x n array): Q^T r comes out of
                # the same Householder sweep, which overwrites the scaled copy Jf.
                qtr, R = scipy.linalg.qr_multiply(Jf, r, mode="right", overwrite_a=True)
                del Jf
                Ur, s, VT = np.linalg.svd(R, full_matrices=False)
                utr = Ur.T @ qtr
            else:
                # LAPACK directly: numpy's svd wrapper costs three times the small SVD itself.
                U, s, VT, info = _gesdd(Jf, full_matrices=0)
                if info != 0:
                    raise np.linalg.LinAlgError("gesdd did not converge")
                utr = U.T @ r
                del Jf
        except np.linalg.LinAlgError:
            return done("failed", "the damped step could not be computed (singular value decomposition did not converge)", iteration, active)
        s2, sutr = s * s, s * utr
        regular = bool(s[-1] > 0) if s.size else True
        V = VT.T
        xnorm = _norm(D * x)
        while True:
            if trust:
                lam = _trust_region_damping(s, utr, delta, lam)
            # lam = 0 (a Gauss-Newton step) with a zero singular value: the minimum-norm step.
            q = -(V @ (sutr / (s2 + lam))) if lam > 0 or regular else -(V @ np.where(s > 0, utr / np.where(s > 0, s, 1.0), 0.0))
            if nf < n:
                p = np.zeros(n)
                p[free] = q / Df
            else:
                p = q / Df
            x_new = np.clip(x + p, lo, hi) if bounded else x + p
            step = x_new - x
            Js = J @ step
            # Predicted reduction written without the cancellation of cost - 0.5||r + Js||^2.
            pred = -float(r @ Js) - 0.5 * float(Js @ Js)
            dnorm = _norm(D * step)
            if dnorm <= xtol * (xtol + xnorm):
                return done("converged", f"step test: scaled step below xtol={xtol:g} relative to the scaled solution", iteration, active)
            if residual is None:
                r_new, J_new = _call(fun, x_new, m, n)
                njev += 1
            else:
                r_new, J_new = _call_residual(residual, x_new, m), None
            nfev += 1
            cost_new = 0.5 * float(r_new @ r_new)
            if math.isfinite(cost_new) and (J_new is None or np.isfinite(J_new).all()):
                actred = cost - cost_new
            else:
                cost_new, actred = float("inf"), -float("inf")
            rho = actred / pred if pred > 0 else -float("inf")
            rel_act, rel_pred = abs(actred) / cost, max(pred, 0.0) / cost
            accepted = rho > 1e-4
            if accepted and J_new is None:
                r_new, J_new = _call(fun, x_new, m, n)
                njev += 1
                accepted = bool(np.isfinite(J_new).all())
            if trust:
                # MINPACK's radius update (lmder): shrink on a poor ratio, grow on a good one.
                if rho <= 0.25:
                    if actred >= 0 or not math.isfinite(actred):
                        temp = 0.5
                    else:
                        dirder = -2.0 * pred - float(Js @ Js)  # directional derivative of 2*cost, scaled as lmder
                        temp = 0.5 * dirder / (dirder + actred) if dirder + actred != 0 else 0.1
                    if not (0.1 <= temp) or not math.isfinite(cost_new) or cost_new >= 100.0 * cost:
                        temp = 0.1
                    delta = temp * min(delta, dnorm / 0.1)
                elif lam == 0.0 or rho >= 0.75:
                    delta = dnorm / 0.5
            if accepted:
                x, r, J, cost = x_new, r_new, J_new, cost_new
                if not trust:
                    lam *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
                    nu = 2.0
            # MINPACK's test: the model predicts, and the trial shows, no relative progress left.
            if rel_act <= ftol and rel_pred <= ftol and rho <= 2.0 and np.isfinite(actred):
                return done("converged", f"cost test: relative reduction below ftol={ftol:g}", iteration, active)
            if not accepted and rel_pred <= _END_GAME_RTOL and rel_act <= _END_GAME_RTOL:
                # End game: the cost changes are down to rounding noise of the residuals and
                # comparing costs says nothing, while the gradient is still accurate. Take
                # the step if it reduces the scaled gradient (Gauss-Newton converges here).
                if J_new is None:
                    r_new, J_new = _call(fun, x_new, m, n)
                    njev += 1
                if np.isfinite(J_new).all() and _norm((J_new.T @ r_new)[free] / D[free]) < _norm(g[free] / D[free]):
                    x, r, J, cost = x_new, r_new, J_new, 0.5 * float(r_new @ r_new)
                    accepted = True
                    nu = 2.0
            if accepted:
                break
            if trust:
                if delta <= 1e-300 or delta <= _EPS * xnorm * 1e-3:
                    return done("failed", "no step reduces the cost (trust region collapsed)", iteration, active)
            else:
                lam *= nu
                nu *= 2.0
                if lam > 1e300 or nu > 1e300:
                    return done("failed", "no step reduces the cost (damping overflow)", iteration, active)
        if callback is not None and callback(iteration, x.copy(), cost):
            return done("stopped", "stopped by the callback", iteration, active)
    return done("max_iterations", f"reached max_iter={max_iter} before the convergence tests passed", int(max_iter), active)


@dataclass
class _Polished:
    """Outcome of `_gauss_newton_polish`: the last point, its residual and Jacobian, and how it ended."""

    converged: bool
    x: np.ndarray
    r: np.ndarray
    J: np.ndarray
    steps: int
    evaluations: int
    message: str
    #: Largest cosine between the residual and a Jacobian column at `x`.
    optimality: float
    #: ``(s, VT, D)``: SVD of the column-scaled Jacobian ``J / D`` at `x`, when the last iteration computed it.
    svd: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
    #: How many of the `steps` were Newton steps (with the second-order term).
    newton_steps: int = 0
    #: Column norms of `J` (None when the residual is exactly zero).
    colnorm: np.ndarray | None = None


def _gauss_newton_polish(fun: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]], x: np.ndarray, r: np.ndarray, J: np.ndarray,
                         xtol: float, gtol: float, max_steps: int = 60, rounding: float = 0.0,
                         curvature: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None) -> _Polished:
    """Gauss-Newton (or Newton) steps from a point near an unconstrained minimum, to the rounding level.

    For a start that another solver (MINPACK) has brought within a few digits of
    the optimum, full Gauss-Newton steps -- the scaled minimum-norm
    least-squares step through the SVD, never the normal equations -- gain
    digits quickly on small-residual problems. On large-residual ones they
    converge only linearly; when a step is not a hundred times shorter than the one
    before and `curvature` is given (``curvature(x, r) -> sum_i r_i d2r_i/dx2``,
    n x n), the steps are full Newton steps instead, solved in the singular
    basis of the scaled Jacobian as ``(I + S^-1 V^T D^-1 B D^-1 V S^-1) y = U^T r``
    so the condition number is not squared (Gauss-Newton again where that
    matrix is not positive definite). A trial that increases the cost is
    shortened tenfold; once the model promises only rounding-level reductions
    (relative 1e-10) costs are no longer compared. The stopping tests are
    those of `levenberg_marquardt` (the residual orthogonal to the Jacobian
    columns within `gtol`, the scaled step below ``xtol * (xtol + ||D x||)``),
    plus the rounding level: the step within 10 times the step that the
    rounding of the residuals alone produces (each residual known to
    `rounding` + eps |r_i|, amplified by the inverse singular values), or
    within 100 times and no longer shrinking.

    Not converged (a trial kept increasing the cost, a non-finite value,
    `max_steps` used up) tells the caller to run the damped method instead.
    """
    with np.errstate(over="ignore", invalid="ignore", divide="ignore", under="ignore"):
        return _polish_steps(fun, x, r, J, xtol, gtol, max_steps, rounding, curvature)


def _newton_direction(B: np.ndarray, s: np.ndarray, VT: np.ndarray, D: np.ndarray, utr: np.ndarray) -> np.ndarray | None:
    """``q = V S^-1 (I + K)^-1 U^T r`` with ``K = S^-1 V^T D^-1 B D^-1 V S^-1``; None unless ``I + K`` is positive definite."""
    W = VT / D  # rows v_k^T D^-1
    K = (W @ B @ W.T) / (s[:, None] * s)
    K.flat[:: K.shape[0] + 1] += 1.0
    c, info = _potrf(K, lower=1, clean=0)
    if info != 0:
        return None
    y, info = _potrs(c, utr, lower=1)
    return VT.T @ (y / s) if info == 0 else None


def _polish_steps(fun, x, r, J, xtol, gtol, max_steps, rounding, curvature) -> _Polished:
    m, n = J.shape
    cost = 0.5 * float(r @ r)
    nfev = 0
    last_dnorm = math.inf
    thresh = _EPS * max(m, n)
    newton = False
    n_newton = 0
    for step_no in range(max_steps + 1):
        if cost == 0.0:
            return _Polished(True, x, r, J, step_no, nfev, "the residual is exactly zero", 0.0, None, n_newton)
        g = J.T @ r
        colnorm = np.sqrt(np.einsum("ij,ij->j", J, J))
        D = np.where(colnorm > 0, colnorm, 1.0)  # a zero column has g = 0 there: cosine 0
        rnorm = math.sqrt(2.0 * cost)
        cos_max = float(np.max(np.abs(g) / D)) / rnorm
        if cos_max <= gtol:
            return _Polished(True, x, r, J, step_no, nfev,
                             f"gradient test: residual orthogonal to the Jacobian columns within gtol={gtol:g}", cos_max, None, n_newton, colnorm)
        if step_no == max_steps:
            break
        U, s, VT, info = _gesdd(J / D, full_matrices=0)
        if info != 0 or not s[0] > 0:
            break
        svd = (s, VT, D)
        utr = U.T @ r
        if not s[-1] > thresh * s[0]:  # minimum-norm step on the numerically independent directions (lstsq's rcond)
            keep = s > thresh * s[0]
            s, VT, utr = s[keep], VT[keep], utr[keep]
        q = VT.T @ (utr / s)  # the negative scaled Gauss-Newton step: p = -q / D
        dnorm, xnorm = _norm(q), _norm(D * x)
        if dnorm <= xtol * (xtol + xnorm):
            return _Polished(True, x, r, J, step_no, nfev,
                             f"step test: scaled step below xtol={xtol:g} relative to the scaled solution", cos_max, svd, n_newton, colnorm)
        # The Gauss-Newton model predicts 0.5 ||U^T r||^2; rounding level in the end game.
        if 0.5 * float(utr @ utr) <= _END_GAME_RTOL * cost:
            noise = (rounding + _EPS * rnorm / math.sqrt(m)) * _norm(1.0 / s)
            if dnorm <= _NOISE_STEPS * noise or (dnorm <= _NOISE_STALL * noise and dnorm >= last_dnorm):
                # The damped method would shorten this step until the step test holds and end at
                # this x as well: steps of rounding size only move x within its noise.
                return _Polished(True, x, r, J, step_no, nfev,
                                 "end game: the Gauss-Newton step is down to the rounding of the residuals", cos_max, svd, n_newton, colnorm)
        B = None
        if curvature is not None and (newton or dnorm > 0.01 * last_dnorm):
            # Linear convergence: the second-order term of the residuals matters; Newton instead.
            newton = True
            B = curvature(x, r)
            qn = _newton_direction(B, s, VT, D, utr) if np.isfinite(B).all() else None
            if qn is not None:
                q, dnorm = qn, _norm(qn)
                n_newton += 1
            else:
                B = None
        p = -q / D
        Jp = J @ p
        rJp = float(r @ Jp)
        quad = float(Jp @ Jp) + (float(p @ B @ p) if B is not None else 0.0)
        end_game = -rJp - 0.5 * quad <= _END_GAME_RTOL * cost
        t = 1.0
        for _ in range(6):
            x_new = x + t * p
            r_new, J_new = fun(x_new)
            nfev += 1
            cost_new = 0.5 * float(r_new @ r_new)
            # One sum tells whether any entry of J is inf or NaN (an overflowing sum of finite entries
            # counts as non-finite as well, which only sends the caller to the damped method).
            if not (math.isfinite(cost_new) and math.isfinite(float(J_new.sum()))):
                return _Polished(False, x, r, J, step_no, nfev, "a non-finite residual or Jacobian at a Gauss-Newton step", cos_max)
            actred = cost - cost_new
            if end_game and abs(actred) <= _END_GAME_RTOL * cost:
                break  # cost changes at rounding level: comparing them says nothing
            pred = t * (-rJp - 0.5 * t * quad)
            if pred > 0 and actred > 1e-4 * pred:
                break
            t *= 0.1
            if t * dnorm <= xtol * (xtol + xnorm):
                return _Polished(True, x, r, J, step_no, nfev,
                                 f"step test: scaled step below xtol={xtol:g} relative to the scaled solution", cos_max, svd, n_newton, colnorm)
        else:
            return _Polished(False, x, r, J, step_no, nfev, "Gauss-Newton steps stopped reducing the cost", cos_max)
        last_dnorm = t * dnorm
        x, r, J, cost = x_new, r_new, J_new, cost_new
    return _Polished(False, x, r, J, max_steps, nfev, f"no convergence in {max_steps} Gauss-Newton steps", float("nan"))


def _scaled_svd(J: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """``(s, VT, D)``: thin SVD of the column-scaled ``J / D`` (D the column norms, 1 for a zero column); None if it fails."""
    colnorm = np.sqrt(np.einsum("ij,ij->j", J, J))
    D = np.where(colnorm > 0, colnorm, 1.0)
    _, s, VT, info = _gesdd(J / D, compute_uv=1, full_matrices=0)
    return (s, VT, D) if info == 0 else None


def _covariance_from_scaled_svd(s: np.ndarray, VT: np.ndarray, D: np.ndarray, cost: float, n_data: int,
                               absolute_sigma: bool = False) -> np.ndarray:
    """`covariance_from_jacobian` from the SVD ``J / D = U diag(s) VT`` of the column-scaled Jacobian.

    ``(J^T J)^-1 = D^-1 V diag(s^-2) V^T D^-1``; a singular value below
    ``eps * max(m, n) * s_max`` of the scaled matrix (the rank test of the
    step) gives ``inf`` everywhere, as `covariance_from_jacobian`.

    Parameters
    ----------
    s, VT : ndarray
        Singular values (descending) and right singular vectors (rows) of ``J / D``.
    D : ndarray, shape (n,)
        Column scaling.
    cost : float
        ``0.5 * ||r||^2`` at the optimum.
    n_data : int
        Number of residuals m.
    absolute_sigma : bool, optional
        True when the residual is already weighted by the true noise sigma.

    Returns
    -------
    ndarray, shape (n, n)
        Covariance, or ``inf`` everywhere when it cannot be estimated.
    """
    n = D.size
    if s.size < n or not s[0] > 0 or s[-1] <= _EPS * max(n_data, n) * s[0] or (not absolute_sigma and n_data <= n):
        return np.full((n, n), np.inf)
    W = VT.T / (s * D[:, None])  # D^-1 V diag(1/s)
    pcov = W @ W.T
    if not absolute_sigma:
        pcov *= 2.0 * float(cost) / (n_data - n)
    return pcov


def _trust_region_damping(s: np.ndarray, utr: np.ndarray, delta: float, lam0: float) -> float:
    """Damping for which the scaled step ``||diag(s/(s^2+lam)) U^T r||`` meets the trust radius.

    Moré's lmpar on the singular values: 0 when the Gauss-Newton step is inside
    the radius, else the root of ``phi(lam) = ||q(lam)|| - delta`` (decreasing
    and convex) by Newton's method on ``1/||q||`` safeguarded by bisection,
    to 10 % of the radius as MINPACK.
    """
    sutr = s * utr
    s2 = s * s
    if np.all(s > 0):
        gn = _norm(utr / s)
        if gn <= 1.1 * delta:
            return 0.0
    lo, hi = 0.0, _norm(sutr) / delta  # ||q(hi)|| <= delta
    lam = min(max(lam0, lo), hi) if lam0 > 0 else hi * 1e-3
    for _ in range(30):
        q = sutr / (s2 + lam)
        qn = _norm(q)
        phi = qn - delta
        if abs(phi) <= 0.1 * delta:
            return lam
        if phi > 0:
            lo = lam
        else:
            hi = lam
        # d||q||/dlam = -sum(q^2 / (s^2 + lam)) / ||q||; Newton on 1/||q|| - 1/delta (Hebden).
        dq = -float(np.sum(q * q / (s2 + lam))) / qn if qn > 0 else 0.0
        new = lam - (phi / delta) * (qn * qn / dq) / qn * 1.0 if dq != 0 else 0.5 * (lo + hi)
        lam = new if lo < new < hi else 0.5 * (lo + hi) if hi > lo else hi
    return lam


# ---------------------------------------------------------------- IPOPT (Gauss-Newton)

_IPOPT_CACHE: dict[tuple, tuple[ca.Function, ca.Function, ca.Function]] = {}


def _ipopt_solver(residual: ca.Function, arg_shapes: tuple, options_key: tuple, options: dict,
                  jacobian: ca.Function | None = None) -> tuple[ca.Function, ca.Function]:
    key = (id(residual), residual.name(), arg_shapes, options_key, id(jacobian))
    hit = _IPOPT_CACHE.get(key)
    if hit is not None and hit[2] is residual and hit[3] is jacobian:
        return hit[0], hit[1]
    n = residual.size1_in(0)
    x = ca.MX.sym("x", n, 1)
    data = [ca.MX.sym(f"d{i}", *shape) for i, shape in enumerate(arg_shapes)]
    r = ca.vec(residual(x, *data))
    p = ca.vertcat(*[ca.vec(d) for d in data]) if data else ca.MX.sym("p", 0, 1)
    f = 0.5 * ca.dot(r, r)
    extra = {}
    if jacobian is None:
        Jr = ca.jacobian(r, x)
    else:
        r_j, Jr = jacobian(x, *data)
        r = ca.vec(r_j)
        # The gradient from the given Jacobian too, or IPOPT's gradient of f is CasADi's own
        # reverse sweep through the residual graph.
        extra["grad_f"] = ca.Function("grad_f", [x, p], [0.5 * ca.dot(r, r), ca.mtimes(Jr.T, r)], ["x", "p"],
                                      ["f", "grad_f"])
    lam_f = ca.MX.sym("lam_f")
    lam_g = ca.MX.sym("lam_g", 0, 1)
    # Only one triangle of the symmetric Gauss-Newton matrix is passed: CasADi's
    # IPOPT interface asks for the upper one and hands IPOPT its transpose (lower).
    hess = ca.Function("hess_lag_gn", [x, p, lam_f, lam_g], [ca.triu(lam_f * ca.mtimes(Jr.T, Jr))],
                       ["x", "p", "lam_f", "lam_g"], ["hess_gamma_x_x"])
    # Trial points where the residual overflows are normal in a line search: keep them quiet.
    opts = {"hess_lag": hess, "print_time": False, "show_eval_warnings": False, **extra}
    opts.update(options)
    solver = ca.nlpsol("ls_ipopt_gn", "ipopt", {"x": x, "p": p, "f": f}, opts)
    rj = ca.Function("ls_rj", [x, p], [r, Jr])
    if len(_IPOPT_CACHE) >= 32:  # bounded: drop the oldest solver
        _IPOPT_CACHE.pop(next(iter(_IPOPT_CACHE)))
    _IPOPT_CACHE[key] = (solver, rj, residual, jacobian)
    return solver, rj


@renamed_keywords(max_iterations="max_iter")
def solve_ipopt_gauss_newton(
    residual: ca.Function,
    x0: Sequence[float],
    bounds: tuple = (-np.inf, np.inf),
    args: Sequence[Any] = (),
    max_iter: int = 100,
    tol: float = 1e-10,
    print_level: int = 0,
    options: dict | None = None,
    jacobian: ca.Function | None = None,
) -> LeastSquaresResult:
    """Minimise ``0.5 * ||r(x, *args)||^2`` with IPOPT and a Gauss-Newton Hessian.

    Parameters
    ----------
    residual : casadi.Function
        ``residual(x, *args) -> r``; first input the n variables (column),
        further inputs numeric data (passed as NLP parameters, never baked into
        the graph). The first output is the residual (any shape; vectorised).
    x0 : array_like, shape (n,)
        Start; clipped into the bounds.
    bounds : (lower, upper), optional
        Scalars or arrays of length n.
    args : sequence, optional
        Numeric values for the further inputs of `residual`.
    max_iter : int, optional
        IPOPT's ``max_iter`` (``max_iterations=`` is its deprecated alias).
    tol : float, optional
        IPOPT's ``tol``.
    print_level : int, optional
        IPOPT's ``print_level`` (0 silent).
    options : dict, optional
        Extra ``ipopt.*`` (or CasADi nlpsol) options.
    jacobian : casadi.Function, optional
        ``jacobian(x, *args) -> (r, dr/dx)`` with the inputs of `residual`:
        IPOPT's gradient and Gauss-Newton matrix then come from it (e.g. a
        compiled sensitivity graph) instead of CasADi differentiating
        `residual`.

    Returns
    -------
    LeastSquaresResult
        With ``solver="ipopt-gn"``; residual and Jacobian at the solution.
    """
    t_start = time.perf_counter()
    if not isinstance(residual, ca.Function):
        raise InputError(f"residual must be a casadi.Function (x, *args) -> r; got {type(residual).__name__}")
    if residual.n_in() != 1 + len(args):
        raise InputError(f"residual takes {residual.n_in()} inputs but 1 + {len(args)} (x and args) were given")
    n = residual.size1_in(0)
    x = np.array(x0, dtype=float).ravel()
    if x.size != n or residual.size2_in(0) != 1:
        raise InputError(f"x0 has {x.size} entries; the residual's first input is {residual.size1_in(0)}x{residual.size2_in(0)}; it must be a column of len(x0)")
    lo, hi = _as_bounds(bounds, n)
    x = np.clip(x, lo, hi)
    arg_vals = [np.asarray(a, dtype=float) for a in args]
    shapes = tuple((residual.size1_in(i + 1), residual.size2_in(i + 1)) for i in range(len(args)))
    for i, (a, s) in enumerate(zip(arg_vals, shapes)):
        if a.size != s[0] * s[1]:
            raise InputError(f"args[{i}] has {a.size} values; the residual's input {i + 1} is {s[0]}x{s[1]}")
    opts = {"ipopt.print_level": int(print_level), "ipopt.sb": "yes", "ipopt.max_iter": int(max_iter), "ipopt.tol": float(tol),
            "ipopt.hessian_constant": "no"}
    opts.update(options or {})
    okey = tuple(sorted((k, repr(v)) for k, v in opts.items()))
    if jacobian is not None and (not isinstance(jacobian, ca.Function) or jacobian.n_in() != residual.n_in()
                                 or jacobian.n_out() < 2):
        raise InputError("jacobian must be a casadi.Function (x, *args) -> (r, dr/dx) with the residual's inputs")
    solver, rj = _ipopt_solver(residual, shapes, okey, opts, jacobian)
    pval = np.concatenate([a.reshape(s, order="F").ravel(order="F") for a, s in zip(arg_vals, shapes)]) if arg_vals else np.zeros(0)
    sol = solver(x0=x, p=pval, lbx=lo, ubx=hi)
    stats = solver.stats()
    xs = np.array(sol["x"]).ravel()
    r_dm, J_dm = rj(xs, pval)
    r = np.array(r_dm).ravel()
    J = np.array(ca.densify(J_dm))
    rs = stats.get("return_status", "")
    active = np.where(xs <= lo, -1, np.where(xs >= hi, 1, 0))
    optimality = _cosine_optimality(J, r, active == 0)
    # IPOPT stops with a too-small search direction, or runs out of iterations taking steps of
    # 1e-14, when it sits at the optimum and rounding in the objective keeps its absolute dual
    # infeasibility above its own tol: a stationary point by the (scale-free) gradient test counts.
    stalled_at_optimum = (rs in ("Search_Direction_Becomes_Too_Small", "Maximum_Iterations_Exceeded")
                          and optimality <= 1e-6)
    if rs in ("Solve_Succeeded", "Solved_To_Acceptable_Level") or stalled_at_optimum:
        status = "converged"
    elif rs == "Maximum_Iterations_Exceeded":
        status = "max_iterations"
    else:
        status = "failed"
    nfev = int(stats.get("n_call_nlp_f", 0) or 0)
    return LeastSquaresResult(
        x=xs, cost=0.5 * float(r @ r), residual=r, jacobian=J, iterations=int(stats.get("iter_count", 0)), n_evaluations=nfev,
        n_jacobians=int(stats.get("n_call_nlp_grad_f", 0) or 0),
        status=status, message=f"IPOPT: {rs}" + (" (stationary by the gradient test)" if stalled_at_optimum else ""),
        success=status == "converged", seconds=time.perf_counter() - t_start,
        optimality=optimality, active_mask=active, solver="ipopt-gn")


# ---------------------------------------------------------------- uncertainty

def _singular_values_and_vectors(J: np.ndarray, overwrite: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Singular values and the full (n x n) right singular vectors of an (m x n) matrix.

    Never forms anything m x m (nor m x n besides the one working copy): a tall
    matrix is reduced to its n x n triangular factor first, whose singular values
    and right vectors are those of J. With m in the hundreds of thousands a full
    SVD's U would be m x m (80 000 residuals: 47.7 GiB). ``overwrite`` lets the
    factorisation work in J itself (a scratch copy of the caller).
    """
    m, n = J.shape
    if m <= 8 * n:
        # Small: the thin SVD of J itself (U is only m x n), LAPACK called directly.
        _, s, VT, info = _gesdd(J, full_matrices=int(m < n))
        if info != 0:
            raise np.linalg.LinAlgError("gesdd did not converge")
        return s, VT
    if m > n:
        # "raw": the Householder form in place; its top n rows hold R (mode "r" would copy m x n).
        qr, _tau = scipy.linalg.qr(J, mode="raw", overwrite_a=overwrite, check_finite=False)[0]
        R = np.triu(qr[:n])
        del qr
        _, s, VT = np.linalg.svd(R, full_matrices=False)
    else:
        # Wide (m <= n) is small: at most n x n; full VT gives the null-space directions too.
        _, s, VT = np.linalg.svd(J, full_matrices=(m <= n))  # here m <= n: VT is n x n
    return s, VT


def covariance_from_jacobian(jacobian: np.ndarray, cost: float, n_data: int | None = None, absolute_sigma: bool = False) -> np.ndarray:
    """Parameter covariance from the Gauss-Newton matrix at the optimum.

    ``(J^T J)^-1`` (pseudo-inverse through the SVD, dropping singular values
    below ``eps * max(m, n) * s_max`` as scipy's curve_fit does), scaled by
    ``s^2 = 2 cost / (m - n)`` unless `absolute_sigma`.

    Parameters
    ----------
    jacobian : ndarray, shape (m, n)
        Jacobian of the (weighted) residual at the optimum.
    cost : float
        ``0.5 * ||r||^2`` at the optimum.
    n_data : int, optional
        Number of data points m (default: rows of `jacobian`).
    absolute_sigma : bool, optional
        True when the residual is already weighted by the true noise sigma.

    Returns
    -------
    ndarray, shape (n, n)
        Covariance; filled with ``inf`` when it cannot be estimated (rank
        deficient Jacobian, or ``m <= n`` without `absolute_sigma`).
    """
    J = np.atleast_2d(np.asarray(jacobian, dtype=float))
    m = J.shape[0] if n_data is None else int(n_data)
    n = J.shape[1]
    cov = np.full((n, n), np.inf)
    if not np.all(np.isfinite(J)) or n == 0:
        return cov
    s, VT = _singular_values_and_vectors(J)
    if s.size < n or s[0] == 0:  # fewer residuals than parameters: J^T J is singular
        return cov
    keep = s > _EPS * max(J.shape) * s[0]
    if not np.all(keep):
        return cov
    pcov = (VT.T / s**2) @ VT
    if not absolute_sigma:
        if m <= n:
            return cov
        pcov = pcov * (2.0 * float(cost) / (m - n))
    return pcov


def correlation(cov: np.ndarray) -> np.ndarray:
    """Correlation matrix from a covariance matrix.

    Parameters
    ----------
    cov : ndarray, shape (n, n)

    Returns
    -------
    ndarray, shape (n, n)
        ``cov_ij / sqrt(cov_ii cov_jj)``; NaN where a variance is zero or not
        finite, 1 on the diagonal of finite positive variances.
    """
    cov = np.atleast_2d(np.asarray(cov, dtype=float))
    sd = np.sqrt(np.diag(cov))
    ok = np.isfinite(sd) & (sd > 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(sd, sd)
    corr[~(ok[:, None] & ok[None, :])] = np.nan
    corr = np.clip(corr, -1.0, 1.0)
    idx = np.flatnonzero(ok)
    corr[idx, idx] = 1.0
    return corr


@dataclass
class Combination:
    """A parameter direction the data determine poorly.

    Attributes
    ----------
    singular_value : float
        Relative singular value (``s / s_max``) of the column-scaled Jacobian.
    coefficients : dict
        Name -> component of the unit right singular vector (column-scaled
        coordinates); a change along it barely changes the residual.
    names : list of str
        Names with ``|coefficient| >= 0.1``, largest first: the parameters
        involved.
    """

    singular_value: float
    coefficients: dict[str, float]
    names: list[str]

    def __str__(self) -> str:
        terms = " ".join(f"{self.coefficients[k]:+.3f}*{k}" for k in self.names)
        return f"{terms}  (relative singular value {self.singular_value:.3g})"

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable form.

        Returns
        -------
        dict
            ``singular_value``, ``coefficients``, ``names``.
        """
        return {"singular_value": float(self.singular_value), "coefficients": {k: float(v) for k, v in self.coefficients.items()},
                "names": list(self.names)}


@dataclass
class Identifiability:
    """SVD analysis of the column-scaled Jacobian.

    Attributes
    ----------
    names : list of str
        Parameter names in column order.
    singular_values : ndarray
        Singular values of the column-scaled Jacobian, descending.
    condition_number : float
        ``s_max / s_min`` (inf when rank deficient).
    column_scale : ndarray
        Norms of the Jacobian's columns (the scaling removed before the SVD).
    combinations : list of Combination
        Directions with ``s < rtol * s_max``, weakest first.
    rtol : float
        The threshold used.
    """

    names: list[str]
    singular_values: np.ndarray
    condition_number: float
    column_scale: np.ndarray
    combinations: list[Combination]
    rtol: float

    @property
    def identifiable(self) -> bool:
        """True when no combination falls below the threshold."""
        return not self.combinations

    @property
    def unidentifiable_names(self) -> list[str]:
        """Names involved in any poorly determined combination, in column order."""
        involved = {k for c in self.combinations for k in c.names}
        return [k for k in self.names if k in involved]

    def __str__(self) -> str:
        lines = ["[[Identifiability]]",
                 f"    condition number = {self.condition_number:.3g}",
                 "    relative singular values = " + ", ".join(f"{v:.3g}" for v in self.singular_values / (self.singular_values[0] if self.singular_values.size and self.singular_values[0] > 0 else 1.0))]
        if self.combinations:
            lines.append(f"    not determined by the data (below rtol={self.rtol:g}):")
            lines.extend(f"      {c}" for c in self.combinations)
        else:
            lines.append("    all parameters determined")
        return "\n".join(lines)

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable form.

        Returns
        -------
        dict
            ``names``, ``singular_values``, ``condition_number`` (None
            when infinite), ``column_scale``, ``combinations``, ``rtol``.
        """
        return {"names": list(self.names), "singular_values": [float(v) for v in self.singular_values],
                # Strict JSON: an infinite condition number (rank deficient) is written as null.
                "condition_number": float(self.condition_number) if math.isfinite(self.condition_number) else None, "column_scale": [float(v) for v in self.column_scale],
                "combinations": [c.to_dict() for c in self.combinations], "rtol": float(self.rtol)}


def identifiability(jacobian: np.ndarray, names: Sequence[str] | None = None, rtol: float = 1e-6) -> Identifiability:
    """Name the parameter combinations a (weighted) Jacobian cannot determine.

    Each column is divided by its norm first, so the answer does not depend on
    the units of the parameters; then the right singular vectors whose
    singular value is below ``rtol * s_max`` are the combinations the data
    barely see. A zero column is a parameter the data do not see at all.

    Parameters
    ----------
    jacobian : ndarray, shape (m, n)
        Jacobian of the weighted residual (with respect to the fitted,
        e.g. log-transformed, coordinates).
    names : sequence of str, optional
        Parameter names (default ``x0, x1, ...``).
    rtol : float, optional
        Relative singular-value threshold.

    Returns
    -------
    Identifiability
        Singular values, condition number and the weak combinations.
    """
    J = np.atleast_2d(np.asarray(jacobian, dtype=float))
    n = J.shape[1]
    names = [f"x{i}" for i in range(n)] if names is None else list(names)
    if len(names) != n:
        raise InputError(f"names has {len(names)} entries but the Jacobian has {n} columns")
    if not np.all(np.isfinite(J)):
        raise InputError("jacobian contains non-finite values; identifiability needs a finite Jacobian")
    if not rtol > 0:
        raise InputError(f"rtol = {rtol!r} must be > 0")
    scale = _colnorms(J)
    # One scaled copy, in LAPACK's (Fortran) order so the factorisation overwrites it
    # instead of making a second copy.
    Js = np.empty(J.shape, order="F")
    np.divide(J, np.where(scale > 0, scale, 1.0), out=Js)
    s, VT = _singular_values_and_vectors(Js, overwrite=True)
    del Js
    sv = np.zeros(n)
    sv[: s.size] = s
    smax = sv[0] if sv.size else 0.0
    cond = float(smax / sv[-1]) if sv[-1] > 0 else float("inf")
    combos = []
    for k in range(n - 1, -1, -1):
        rel = sv[k] / smax if smax > 0 else 0.0
        if rel >= rtol:
            break
        v = VT[k]
        v = v * (np.sign(v[np.argmax(np.abs(v))]) or 1.0)
        order = np.argsort(-np.abs(v))
        involved = [names[i] for i in order if abs(v[i]) >= 0.1]
        combos.append(Combination(singular_value=float(rel), coefficients={names[i]: float(v[i]) for i in range(n)}, names=involved))
    return Identifiability(names=names, singular_values=sv, condition_number=cond, column_scale=scale, combinations=combos, rtol=float(rtol))
