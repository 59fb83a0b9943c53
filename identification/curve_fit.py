"""`curve_fit` with scipy's calling convention and exact (algorithmic) derivatives.

The model ``f(x, *params)`` is traced once with CasADi SX symbols -- one data
point at a time, so the graph is tiny and mapped over the data -- giving a
Function ``(x_point, params) -> (y, dy/dparams)``. The data enter as inputs of
that Function (never baked into the graph), so the traced model is cached and
reused for any data set of the same shape. The weighted residual and its exact
Jacobian feed the solver: for an unbounded fit with the default options,
MINPACK's ``lmder`` (the damped iteration in compiled code, as scipy's
``curve_fit(method="lm")`` but with the exact Jacobian), whose estimate a few
Gauss-Newton steps -- Newton steps with the exact second derivatives, traced on
first use, where Gauss-Newton converges only linearly -- take to the rounding
level of the residuals (`least_squares._gauss_newton_polish`); otherwise, and
whenever that route fails or ends on an asymptote,
`identification.least_squares.levenberg_marquardt` with restarts.

Models that do not act point by point (e.g. they index across samples) are
traced on the whole data vector instead.
"""

from __future__ import annotations

import inspect
import math
import time
import types
import warnings
import weakref
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import casadi as ca
import numpy as np
import scipy.linalg
import scipy.optimize

from ipmc_opt import InputError

from .least_squares import (LeastSquaresResult, _as_bounds, _covariance_from_scaled_svd, _gauss_newton_polish, _norm, _scaled_svd,
                            covariance_from_jacobian, levenberg_marquardt, solve_ipopt_gauss_newton)

__all__ = ["curve_fit", "CurveFitWarning", "model_function"]


_EPS = float(np.finfo(float).eps)

try:  # the extension behind scipy.optimize.leastsq (see _lmder)
    from scipy.optimize._minpack import _lmder as _MINPACK_LMDER
except ImportError:  # pragma: no cover - depends on the scipy version
    _MINPACK_LMDER = None


class CurveFitWarning(UserWarning):
    """The covariance of the parameters could not be estimated."""


# f -> {(n_params, n_dims, n_points or None): casadi.Function}
_CACHE: "weakref.WeakKeyDictionary[Callable, dict]" = weakref.WeakKeyDictionary()


def _as_expression(value: Any) -> ca.SX:
    if isinstance(value, ca.SX):
        return value
    if isinstance(value, (list, tuple)):
        return ca.vertcat(*[_as_expression(v) for v in value])
    if isinstance(value, np.ndarray):
        if value.dtype == object:
            return ca.vertcat(*[_as_expression(v) for v in value.ravel()])
        return ca.SX(ca.DM(value.astype(float).reshape(-1, 1)))
    if isinstance(value, (int, float, np.number)):
        return ca.SX(float(value))
    if isinstance(value, (ca.MX, ca.DM)):
        return ca.SX(value) if isinstance(value, ca.DM) else value
    raise TypeError(f"model returned {type(value).__name__}")


def _trace(f: Callable, n_params: int, n_dims: int, n_points: int) -> tuple[ca.Function, ca.Function | None]:
    """Build ``(X[n_dims x N], p[n]) -> (y[N], J[N x n])`` for f; returns (function, one-point function or None)."""
    p = ca.SX.sym("p", n_params)
    args = [p[i] for i in range(n_params)]
    # Point by point: one sample's x as a scalar (1-D data) or an n_dims vector.
    xs = ca.SX.sym("x", n_dims)
    x_arg: Any = xs[0] if n_dims == 1 else xs
    try:
        y = _as_expression(f(x_arg, *args))
        if y.numel() == 1:
            point = ca.Function("curve_point", [xs, p], [y, ca.jacobian(y, p)])
            point = ca.Function("curve_point", [xs, p], point(xs, p))
            mapped = point.map(n_points, "serial")
            # An MX wrapper keeps the graph one point big whatever the number of samples.
            X = ca.MX.sym("X", n_dims, n_points)
            P = ca.MX.sym("p", n_params)
            yy, jj = mapped(X, P)
            J = ca.reshape(jj, n_params, n_points).T
            fun = ca.Function("curve_fit_model", [X, P], [yy.T, J], ["x", "p"], ["y", "jac"])
            return fun, point
    except Exception:  # noqa: BLE001 - fall back to tracing on the whole vector
        pass
    # Whole vector: x as an N column (1-D data) or a list of n_dims columns.
    X = ca.SX.sym("X", n_dims, n_points)
    rows = [X[k, :].T for k in range(n_dims)]
    x_arg = rows[0] if n_dims == 1 else rows
    try:
        y = _as_expression(f(x_arg, *args))
    except Exception as exc:
        raise InputError(f"f could not be evaluated with CasADi symbols ({type(exc).__name__}: {exc}); write f(x, *params) "
                         "with casadi operations (casadi.exp, casadi.sin, casadi.arctan, ...) instead of numpy ones") from None
    if y.numel() != n_points:
        raise InputError(f"f returned {y.numel()} values for {n_points} data points; it must return one value per point")
    y = ca.vec(y)
    fun = ca.Function("curve_fit_model", [X, p], [y, ca.jacobian(y, p)], ["x", "p"], ["y", "jac"])
    return fun, None


def model_function(f: Callable, n_params: int, n_dims: int, n_points: int) -> ca.Function:
    """Cached CasADi Function of a curve_fit model and its exact Jacobian.

    Parameters
    ----------
    f : callable
        ``f(x, *params)`` written with CasADi-compatible operations.
    n_params : int
        Number of parameters.
    n_dims : int
        Number of independent variables per data point (rows of xdata).
    n_points : int
        Number of data points.

    Returns
    -------
    casadi.Function
        ``(x[n_dims x N], p[n_params]) -> (y[N], jac[N x n_params])``.
    """
    return _traced(f, n_params, n_dims, n_points).fun


@dataclass(frozen=True)
class _Traced:
    """A traced model: the CasADi Function and, for point-wise models, its numpy replay."""

    fun: ca.Function
    evaluator: Callable | None
    #: The one-point Function ``(x, p) -> (y, dy/dp)`` (point-wise models only).
    point: ca.Function | None = None
    #: Built on first use: ``"curvature"`` -> `_curvature_evaluator` (or None).
    lazy: dict = field(default_factory=dict, compare=False)

    def curvature(self) -> Callable | None:
        """Numpy replay of the second derivatives of the model (built once, on first use)."""
        if "curvature" not in self.lazy:
            self.lazy["curvature"] = (_curvature_evaluator(self.point) if self.point is not None and self.evaluator is not None
                                      else None)
        return self.lazy["curvature"]


#: Structure key -> _Traced, bounded (oldest dropped first).
_BY_STRUCTURE: dict[tuple, _Traced] = {}
_MAX_TRACED = 256


def _freeze(value: Any) -> Any:
    """Hashable stand-in of a value a model may close over; raises TypeError when there is none."""
    if value is None or isinstance(value, (bool, int, float, complex, str, bytes)):
        return (type(value).__name__, value)
    if isinstance(value, np.ndarray):
        return ("ndarray", value.shape, value.dtype.str, value.tobytes())
    if isinstance(value, ca.DM):
        return ("DM", value.shape, np.asarray(value.full()).tobytes())
    if isinstance(value, (ca.SX, ca.MX)):
        return (type(value).__name__, value.shape, str(value))
    if isinstance(value, (tuple, list)):
        return (type(value).__name__, tuple(_freeze(v) for v in value))
    if isinstance(value, (types.ModuleType, types.BuiltinFunctionType)) or callable(value) or isinstance(value, types.SimpleNamespace):
        return ("object", id(value))  # modules, functions, namespaces of functions: one object each
    raise TypeError(type(value).__name__)


def _structure_key(f: Callable, shapes: tuple) -> tuple | None:
    """What a trace of f depends on: its code, closure, defaults and the globals it reads.

    Two lambdas written in the same place (a model built in a loop or per
    call) share one trace, which an identity key would miss; a different
    closure value (another constant or array) gives another key. None when f
    is not a plain Python function or closes over something without a stable
    value (then f itself, weakly, is the key).
    """
    code = getattr(f, "__code__", None)
    if code is None or not isinstance(f, types.FunctionType):
        return None
    try:
        cells = tuple(_freeze(c.cell_contents) for c in (f.__closure__ or ()))
        defaults = _freeze(f.__defaults__)
        glob = tuple((name, _freeze(f.__globals__[name])) for name in code.co_names if name in f.__globals__)
    except (TypeError, ValueError):
        return None
    return (code, cells, defaults, glob, shapes)


def _traced(f: Callable, n_params: int, n_dims: int, n_points: int) -> _Traced:
    shapes = (int(n_params), int(n_dims), int(n_points))
    try:  # the same function object again: no need to rebuild its structure key
        hit = _CACHE[f][shapes]
        if hit is not None:
            return hit
    except (KeyError, TypeError):
        pass
    key = _structure_key(f, shapes)
    if key is not None:
        hit = _BY_STRUCTURE.get(key)
        if hit is None:
            hit = _build_traced(f, *shapes)
            if len(_BY_STRUCTURE) >= _MAX_TRACED:
                _BY_STRUCTURE.pop(next(iter(_BY_STRUCTURE)))
            _BY_STRUCTURE[key] = hit
        try:
            _CACHE.setdefault(f, {})[shapes] = hit
        except TypeError:
            pass
        return hit
    try:
        per_f = _CACHE.setdefault(f, {})
    except TypeError:  # not weak-referenceable: trace without caching
        return _build_traced(f, *shapes)
    hit = per_f.get(shapes)
    if hit is None:
        hit = per_f[shapes] = _build_traced(f, *shapes)
    return hit


def _build_traced(f: Callable, n_params: int, n_dims: int, n_points: int) -> _Traced:
    fun, point = _trace(f, n_params, n_dims, n_points)
    return _Traced(fun, _numpy_evaluator(point, n_dims, n_params) if point is not None else None, point)


# ---------------------------------------------------------------- numpy evaluator

def _op_table() -> dict[int, str]:
    """CasADi SX operation code -> numpy expression template (``{0}``, ``{1}``: operands)."""
    names = {
        "OP_ASSIGN": "{0}", "OP_ADD": "({0} + {1})", "OP_SUB": "({0} - {1})", "OP_MUL": "({0} * {1})",
        "OP_DIV": "({0} / {1})", "OP_NEG": "(-{0})", "OP_EXP": "_np.exp({0})", "OP_LOG": "_np.log({0})",
        "OP_POW": "_np.power({0}, {1})", "OP_CONSTPOW": "_np.power({0}, {1})", "OP_SQRT": "_np.sqrt({0})",
        "OP_SQ": "({0} * {0})", "OP_TWICE": "(2.0 * {0})", "OP_SIN": "_np.sin({0})", "OP_COS": "_np.cos({0})",
        "OP_TAN": "_np.tan({0})", "OP_ASIN": "_np.arcsin({0})", "OP_ACOS": "_np.arccos({0})",
        "OP_ATAN": "_np.arctan({0})", "OP_ATAN2": "_np.arctan2({0}, {1})", "OP_SINH": "_np.sinh({0})",
        "OP_COSH": "_np.cosh({0})", "OP_TANH": "_np.tanh({0})", "OP_ASINH": "_np.arcsinh({0})",
        "OP_ACOSH": "_np.arccosh({0})", "OP_ATANH": "_np.arctanh({0})", "OP_FABS": "_np.abs({0})",
        "OP_SIGN": "_np.sign({0})", "OP_FLOOR": "_np.floor({0})", "OP_CEIL": "_np.ceil({0})",
        "OP_FMOD": "_np.fmod({0}, {1})", "OP_FMIN": "_np.fmin({0}, {1})", "OP_FMAX": "_np.fmax({0}, {1})",
        "OP_COPYSIGN": "_np.copysign({0}, {1})", "OP_INV": "(1.0 / {0})", "OP_HYPOT": "_np.hypot({0}, {1})",
        "OP_LOG1P": "_np.log1p({0})", "OP_EXPM1": "_np.expm1({0})",
        "OP_LT": "_np.less({0}, {1}) * 1.0", "OP_LE": "_np.less_equal({0}, {1}) * 1.0",
        "OP_EQ": "_np.equal({0}, {1}) * 1.0", "OP_NE": "_np.not_equal({0}, {1}) * 1.0",
        "OP_NOT": "_np.equal({0}, 0.0) * 1.0", "OP_AND": "_np.logical_and({0}, {1}) * 1.0",
        "OP_OR": "_np.logical_or({0}, {1}) * 1.0", "OP_IF_ELSE_ZERO": "_np.where({0} != 0.0, {1}, 0.0)",
    }
    return {getattr(ca, k): v for k, v in names.items() if hasattr(ca, k)}


_OPS = _op_table()


def _numpy_evaluator(point: ca.Function, n_dims: int, n_params: int) -> Callable | None:
    """Vectorised numpy code of a one-point SX Function ``(x, p) -> (y, dy/dp)``.

    The CasADi call from Python costs tens of microseconds whatever the graph
    (argument conversion), which is the whole budget of a small fit's
    iteration; the point graph's few instructions, replayed as numpy
    operations on the data vectors, cost about a microsecond each. Returns
    ``ev(X, p, y_out, J_out)`` (writes into the given arrays), or None when the
    graph uses an operation without a numpy counterpart (then the CasADi
    Function is used).
    """
    rows, cols = point.sparsity_out(1).get_triplet()
    jac_col = dict(enumerate(cols))
    return _numpy_replay(point, n_dims, n_params, "y_out, J_out",
                         lambda out, nz: "y_out[:]" if out == 0 else f"J_out[:, {jac_col[nz]}]")


def _numpy_replay(point: ca.Function, n_dims: int, n_params: int, out_args: str, target: Callable[[int, int], str]) -> Callable | None:
    """Compile the instructions of a one-point SX Function ``(x, p) -> ...`` into numpy code.

    ``target(output, nonzero)`` names the array slot an output entry is written
    to; the function returned is ``ev(X, p, <out_args>)``. None when an
    operation has no numpy counterpart.
    """
    lines = [f"def _ev(X, p, {out_args}):"]
    lines += [f"    x{k} = X[{k}]" for k in range(n_dims)]
    lines += [f"    p{k} = p[{k}]" for k in range(n_params)]
    ids_input, ids_output, ids_const = ca.OP_INPUT, ca.OP_OUTPUT, ca.OP_CONST
    for k in range(point.n_instructions()):
        op = point.instruction_id(k)
        ins, outs = point.instruction_input(k), point.instruction_output(k)
        if op == ids_input:
            lines.append(f"    w{outs[0]} = {'x' if ins[0] == 0 else 'p'}{ins[1]}")
        elif op == ids_output:
            lines.append(f"    {target(outs[0], outs[1])} = w{ins[0]}")
        elif op == ids_const:
            v = point.instruction_constant(k)
            lines.append(f"    w{outs[0]} = _np.float64({float(v)!r})" if math.isfinite(v) else f"    w{outs[0]} = _np.float64('{v}')")
        elif op in _OPS:
            lines.append(f"    w{outs[0]} = " + _OPS[op].format(*[f"w{i}" for i in ins]))
        else:
            return None
    namespace: dict[str, Any] = {"_np": np}
    exec(compile("\n".join(lines), f"<curve_fit model {point.name()}>", "exec"), namespace)  # noqa: S102 - generated from the traced graph
    return namespace["_ev"]


#: Entries of second derivatives evaluated at once by `_curvature_evaluator` (blocks of points).
_CURVATURE_BLOCK = 1 << 16


def _curvature_evaluator(point: ca.Function) -> Callable | None:
    """``curv(X, p, u) -> sum_i u_i d2y_i/dp2`` (n x n) of a point-wise model, by numpy replay.

    The second derivatives (the lower triangle of the one-point Hessian) are
    traced from the point graph and replayed on the data vectors like the
    model itself; the weighted sum over the points is one matrix-vector
    product. None when the replay is not possible.
    """
    n_dims, n = point.size1_in(0), point.size1_in(1)
    xs, ps = ca.SX.sym("x", n_dims), ca.SX.sym("p", n)
    rows, cols = np.tril_indices(n)
    try:
        H = ca.densify(ca.hessian(point(xs, ps)[0], ps)[0])
        hess = ca.Function("curve_hess_point", [xs, ps], [ca.vertcat(*[H[int(i), int(j)] for i, j in zip(rows, cols)])])
    except RuntimeError:  # an operation CasADi cannot differentiate twice: Gauss-Newton steps only
        return None
    ev = _numpy_replay(hess, n_dims, n, "h_out", lambda out, nz: f"h_out[{nz}]")
    if ev is None:
        return None

    def curv(X: np.ndarray, p: np.ndarray, u: np.ndarray) -> np.ndarray:
        # In blocks of points: the n(n+1)/2 second derivatives of every point at once
        # would be several times the Jacobian's size on a long record.
        N = X.shape[1]
        step = max(1, min(N, _CURVATURE_BLOCK // rows.size))
        h = np.zeros((rows.size, step))
        acc = np.zeros(rows.size)
        for a in range(0, N, step):
            b = min(N, a + step)
            hb = h[:, : b - a]
            hb[...] = 0.0
            ev(X[:, a:b], p, hb)
            acc += hb @ u[a:b]
        B = np.empty((n, n))
        B[rows, cols] = B[cols, rows] = acc
        return B

    return curv


def _ipopt_residual(f: Callable, fun_model: ca.Function, n: int, xshape: tuple[int, int], kind: str) -> ca.Function:
    """Weighted residual ``(p, X, Y[, w or L^-1]) -> r`` for IPOPT, cached with the traced model."""
    key = ("ipopt", n, xshape, kind)
    try:
        per_f = _CACHE.setdefault(f, {})
    except TypeError:
        per_f = {}
    if key in per_f:
        return per_f[key]
    N = xshape[1]
    X, P, Y = ca.MX.sym("X", *xshape), ca.MX.sym("p", n), ca.MX.sym("Y", N)
    e = fun_model(X, P)[0] - Y
    ins = [P, X, Y]
    if kind == "vector":
        W = ca.MX.sym("w", N)
        ins.append(W)
        e = e * W
    elif kind == "matrix":
        Linv = ca.MX.sym("Linv", N, N)
        ins.append(Linv)
        e = ca.mtimes(Linv, e)
    per_f[key] = ca.Function("curve_fit_residual", ins, [e])
    return per_f[key]


#: Restart sequence of the LM (strategy, initial damping): Moré's trust region first
#: (MINPACK's path, fewest iterations on most problems); then Nielsen's damping update,
#: which crosses long curved valleys differently (Bennett5); then heavy initial damping,
#: short gradient-like first steps that keep an exponential rate from running off to
#: a plateau (BoxBOD from start 1).
_RESTARTS = (("trust-region", 1e-3), ("nielsen", 1e-3), ("nielsen", 1e2))


def _degenerate(res, J0: np.ndarray, colnorm: np.ndarray | None = None) -> bool:
    """True when a parameter stopped influencing the fit (its column all but vanished).

    A point where the model no longer depends on a parameter (a rate run off
    to infinity, an amplitude to zero) is stationary for LM, but it is an
    asymptote, not the optimum the data define: worth another start.
    `colnorm`: the column norms of ``res.jacobian`` when already known.
    """
    c0 = np.sqrt(np.einsum("ij,ij->j", J0, J0))
    c1 = np.sqrt(np.einsum("ij,ij->j", res.jacobian, res.jacobian)) if colnorm is None else colnorm
    return bool((c1 <= 1e-10 * np.maximum(c0, c1.max() * 1e-300)).any())


def _solve_with_restarts(residual: Callable, p0: np.ndarray, bounds, max_iterations: int, kwargs: dict, J0: np.ndarray):
    """LM from p0 with the `_RESTARTS` strategies until one converges to a non-degenerate point.

    The user's own ``strategy``/``damping`` keywords pin the first attempt;
    ``J0`` is the (weighted) Jacobian at p0, the reference of `_degenerate`.
    Among converged attempts the lowest cost wins; when none converges, the
    last attempt's result (with its message) is returned.
    """
    fixed = {k: kwargs.pop(k) for k in ("strategy", "damping") if k in kwargs}
    plan = [(fixed.get("strategy", "trust-region"), fixed.get("damping", 1e-3))] if fixed else []
    plan += [sd for sd in _RESTARTS if sd not in plan]
    best = last = None
    for strategy, damping in plan:
        last = levenberg_marquardt(residual, p0, bounds=bounds, max_iter=max_iterations, strategy=strategy,
                                   damping=damping, **kwargs)
        if last.status == "converged":
            if best is None or last.cost < best.cost:
                best = last
            if not _degenerate(last, J0):
                break
        elif last.status == "stopped":  # the callback asked to stop: no restart
            break
    return best if best is not None else last


#: ftol and xtol of MINPACK's stage (the polish takes it from there to the rounding level).
_MINPACK_TOL = 1e-15


def _lmder(fun: Callable, jac: Callable, x0: np.ndarray, maxfev: int) -> tuple[np.ndarray, dict, int]:
    """MINPACK ``lmder`` with tight tolerances: ``(x, infodict, info)`` as `scipy.optimize.leastsq` gives them.

    The extension scipy's `leastsq` wraps is called directly when it is there:
    `leastsq` itself adds two checking evaluations, a covariance and nine
    formatted messages per call, a fifth of a small fit. Its public form is the
    fallback when a scipy version moves or renames the extension.
    """
    if _MINPACK_LMDER is not None:
        try:
            # A copy: the extension works in the array it is given (leastsq copies as well).
            return _MINPACK_LMDER(fun, jac, np.array(x0, dtype=float), (), 1, 0, _MINPACK_TOL, _MINPACK_TOL, 0.0, int(maxfev), 100.0, None)
        except TypeError:  # another signature in this scipy: the public wrapper from now on
            globals()["_MINPACK_LMDER"] = None
    out = scipy.optimize.leastsq(fun, x0, Dfun=jac, full_output=True, ftol=_MINPACK_TOL, xtol=_MINPACK_TOL, gtol=0.0, maxfev=int(maxfev))
    return out[0], out[2], out[4]


def _minpack_then_polish(residual: Callable, p0: np.ndarray, r0: np.ndarray, J0: np.ndarray, max_iterations: int,
                         xtol: float, gtol: float, rounding: float,
                         curvature: Callable | None = None) -> tuple[LeastSquaresResult, tuple | None, np.ndarray | None] | None:
    """Unbounded fit: MINPACK's ``lmder`` with the exact Jacobian, then Gauss-Newton to the rounding level.

    ``lmder`` runs the whole damped iteration in compiled code, one residual and
    one Jacobian call per step, so a small fit costs little more than its model
    evaluations; its own tests stop on the cost (7-10 certified digits on the
    NIST problems), and a few full Gauss-Newton steps -- Newton steps with the
    exact second derivatives (`curvature`) where those converge only linearly --
    (`least_squares._gauss_newton_polish`) take the estimate to the accuracy the
    exact Jacobian allows. Returns the result, the SVD of the scaled
    Jacobian at the solution (for the covariance; None if it failed) and the
    Jacobian's column norms there (None for a zero residual), or
    None when MINPACK gives up or the polish does not converge: the caller then
    runs our own Levenberg-Marquardt with its restarts from `p0`, so nothing is
    lost but time.
    """
    t_start = time.perf_counter()
    # MINPACK asks for the Jacobian at points whose residual it already has: keep the
    # last two evaluations (each returns both) instead of evaluating twice (a longer
    # memory saves under 1 % of the evaluations on the NIST set and costs m x n each).
    memo: dict[bytes, tuple[np.ndarray, np.ndarray]] = {p0.tobytes(): (r0, J0)}
    count = [1]  # evaluations, the one at p0 included

    def evaluate(b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        key = b.tobytes()
        hit = memo.get(key)
        if hit is None:
            hit = residual(b)
            count[0] += 1
            if len(memo) >= 2:
                del memo[next(iter(memo))]
            memo[key] = hit
        return hit

    with np.errstate(all="ignore"):
        x, info, ier = _lmder(lambda b: evaluate(b)[0], lambda b: evaluate(b)[1], p0, max_iterations)
        if ier not in (1, 2, 3, 4, 6, 7, 8):  # 5: maxfev reached (0: bad input, not expected here)
            return None
        r, J = evaluate(x)
        if not (np.isfinite(r).all() and np.isfinite(J).all()):
            return None
    pol = _gauss_newton_polish(evaluate, x, r, J, xtol, gtol, rounding=rounding, curvature=curvature)
    if not pol.converged:
        return None
    svd = pol.svd if pol.svd is not None else _scaled_svd(pol.J)
    n = p0.size
    zero = np.zeros(n, dtype=int)
    n_eval = count[0]
    return LeastSquaresResult(
        x=pol.x, cost=0.5 * float(pol.r @ pol.r), residual=pol.r, jacobian=pol.J, iterations=int(info["njev"]) + pol.steps,
        n_evaluations=n_eval, n_jacobians=n_eval, status="converged",
        message=(f"MINPACK lmder with the exact Jacobian, then {pol.steps - pol.newton_steps} Gauss-Newton and "
                 f"{pol.newton_steps} Newton step(s); {pol.message}"),
        success=True, seconds=time.perf_counter() - t_start, optimality=pol.optimality, active_mask=zero, solver="lm"), svd, pol.colnorm


def _n_params_from_signature(f: Callable) -> int:
    try:
        sig = inspect.signature(f)
    except (TypeError, ValueError):
        raise InputError("p0 is None and the number of parameters cannot be read from f's signature; give p0") from None
    params = [q for q in sig.parameters.values() if q.kind in (q.POSITIONAL_ONLY, q.POSITIONAL_OR_KEYWORD)]
    if any(q.kind == q.VAR_POSITIONAL for q in sig.parameters.values()) or len(params) < 2:
        raise InputError("p0 is None and f takes *args (or no parameters); give p0 so the number of parameters is known")
    return len(params) - 1


def curve_fit(
    f: Callable,
    xdata: Any,
    ydata: Any,
    p0: Sequence[float] | None = None,
    sigma: Any = None,
    absolute_sigma: bool = False,
    check_finite: bool = True,
    bounds: tuple = (-np.inf, np.inf),
    method: str | None = None,
    full_output: bool = False,
    **kwargs: Any,
):
    """Fit ``ydata ~ f(xdata, *params)`` by least squares with exact derivatives.

    Same calling convention and meaning as `scipy.optimize.curve_fit`; `f`
    is written with CasADi-compatible operations and its Jacobian comes from
    algorithmic differentiation.

    Parameters
    ----------
    f : callable
        ``f(x, *params)``. It is traced with CasADi symbols, one data point at
        a time where possible (then ``x`` is a scalar, or a vector of
        ``xdata.shape[0]`` entries for multi-dimensional data), else on the
        whole data (``x`` a column, or a list of columns).
    xdata : array_like, shape (N,) or (k, N)
        Independent variable(s).
    ydata : array_like, shape (N,)
        Dependent data.
    p0 : array_like, optional
        Start; default all ones (the number of parameters from f's signature).
    sigma : array_like, optional
        Standard deviations of `ydata` (shape (N,)) or its covariance matrix
        (shape (N, N)); residuals are ``(f - y)/sigma`` or whitened by the
        Cholesky factor.
    absolute_sigma : bool, optional
        Treat `sigma` as absolute (covariance not rescaled by the residual
        variance).
    check_finite : bool, optional
        Reject non-finite xdata/ydata.
    bounds : (lower, upper), optional
        Scalars or arrays of length n.
    method : {None, "lm", "ipopt"}, optional
        ``None``/``"lm"``: Levenberg-Marquardt -- unbounded and without solver
        keywords, MINPACK's ``lmder`` with the exact Jacobian polished by
        (Gauss-)Newton steps to the rounding level (the fast route; the
        message says so), else our bounded Levenberg-Marquardt, which also
        takes over when the fast route fails or ends where a parameter no
        longer influences the model; ``"ipopt"``: IPOPT with a Gauss-Newton
        Hessian.
    full_output : bool, optional
        Also return ``infodict, mesg, ier`` as scipy does.
    **kwargs
        Passed to the solver: ``max_iter`` (aliases ``max_iterations``, ``maxfev``; default
        ``200 * (n + 1)``, per attempt), ``ftol`` (default 0: off), ``xtol``,
        ``gtol`` (default 1e-15 each), ``x_scale``, ``callback``,
        ``damping``, ``strategy`` (``"trust-region"`` or ``"nielsen"``: the
        first attempt; lm); ``tol``, ``options``, ``print_level`` (ipopt).
        The lm solve restarts from `p0` with the other strategies when an
        attempt fails or ends where a parameter no longer influences the
        model; the lowest converged cost is returned.

    Returns
    -------
    popt : ndarray
        Fitted parameters.
    pcov : ndarray
        Estimated covariance of `popt` (``inf`` where it cannot be estimated).
    infodict, mesg, ier
        Only with `full_output`: ``infodict`` has ``nfev``, ``fvec`` (weighted
        residual), ``fjac`` (weighted Jacobian) and ``result`` (the
        `LeastSquaresResult`); ``ier`` is 1 when converged.

    Raises
    ------
    RuntimeError
        When the solver does not converge (as scipy: "Optimal parameters not
        found").
    ipmc_opt.InputError
        For inconsistent inputs (a ValueError): shapes, non-finite data,
        complex values, `p0` outside `bounds`.
    """
    # Complex values would lose their imaginary part silently in a float conversion.
    for label, value in (("xdata", xdata), ("ydata", ydata), ("p0", p0), ("sigma", sigma)):
        if value is not None and np.iscomplexobj(value):
            raise InputError(f"{label} is complex; curve_fit fits real data and parameters "
                             "(fit real and imaginary parts as two real channels, e.g. stacked)")
    ydata = np.asarray(ydata, dtype=float)
    x = np.asarray(xdata, dtype=float)
    if check_finite and not (np.isfinite(ydata).all() and np.isfinite(x).all()):
        raise InputError("xdata or ydata contains non-finite values (NaN or inf); remove them or pass check_finite=False")
    y = ydata.ravel()
    n_points = y.size
    if x.ndim <= 1:
        x2 = x.reshape(1, -1)
    elif x.ndim == 2:
        x2 = x
    else:
        raise InputError(f"xdata has shape {x.shape}; it must be (N,) or (k, N)")
    if x2.shape[1] != n_points:
        raise InputError(f"xdata has {x2.shape[1]} points but ydata has {n_points}; they must match (xdata shape (N,) or (k, N))")
    if n_points == 0:
        raise InputError("ydata is empty; at least one data point is needed")
    if p0 is None:
        p0 = np.ones(_n_params_from_signature(f))
    p0 = np.atleast_1d(np.asarray(p0, dtype=float))
    n = p0.size
    if method not in (None, "lm", "ipopt"):
        raise InputError(f"method = {method!r}; allowed None or 'lm' (Levenberg-Marquardt) or 'ipopt' (Gauss-Newton Hessian)")

    # Weighting: residual w(f - y) with w = 1/sigma or the inverse Cholesky factor.
    if sigma is None:
        transform: Callable[[np.ndarray], np.ndarray] = lambda v: v  # noqa: E731
        # The transpose of the weighting, for the second-order term sum_i r_i d2r_i.
        transform_t: Callable[[np.ndarray], np.ndarray] = transform
    else:
        s = np.asarray(sigma, dtype=float)
        if s.shape == (n_points,):
            if np.any(s <= 0) or not np.all(np.isfinite(s)):
                raise InputError("sigma must be finite and > 0 for every data point")
            w = 1.0 / s
            transform = lambda v: (v.T * w).T if v.ndim == 2 else v * w  # noqa: E731
            transform_t = lambda v: v * w  # noqa: E731
        elif s.shape == (n_points, n_points):
            try:
                L = np.linalg.cholesky(s)
            except np.linalg.LinAlgError:
                raise InputError("sigma (a covariance matrix) is not positive definite") from None
            transform = lambda v: scipy.linalg.solve_triangular(L, v, lower=True, check_finite=False)  # noqa: E731
            transform_t = lambda v: scipy.linalg.solve_triangular(L, v, lower=True, trans="T", check_finite=False)  # noqa: E731
        else:
            raise InputError(f"sigma has shape {s.shape}; it must be ({n_points},) or ({n_points}, {n_points})")

    traced = _traced(f, n, x2.shape[0], n_points)
    fun_model = traced.fun

    if not np.isfinite(p0).all():
        raise InputError(f"p0 = {list(p0)} contains non-finite values; give a finite start")
    # The default (-inf, inf) needs no arrays (checking them is a tenth of a small fit).
    unbounded = (type(bounds) is tuple and len(bounds) == 2 and all(type(b) is float for b in bounds)
                 and bounds[0] == -math.inf and bounds[1] == math.inf)
    if not unbounded:
        lo, hi = _as_bounds(bounds, n)
        unbounded = not (np.isfinite(lo).any() or np.isfinite(hi).any())
    outside = np.zeros(0, dtype=int) if unbounded else np.flatnonzero((p0 < lo) | (p0 > hi))
    if outside.size:
        # As scipy: a start outside the box is refused, not silently clipped.
        k = int(outside[0])
        raise InputError(f"p0[{k}] = {float(p0[k])!r} is outside its bounds [{float(lo[k])!r}, {float(hi[k])!r}]; "
                         "give a start inside the bounds (x0 is infeasible)")
    if traced.evaluator is not None:
        y0, J0 = np.empty(n_points), np.zeros((n_points, n))
        with np.errstate(all="ignore"):
            traced.evaluator(np.ascontiguousarray(x2), p0, y0, J0)
    else:
        y0, J0 = (np.asarray(v) for v in fun_model(x2, p0))
    if not (np.isfinite(y0).all() and np.isfinite(J0).all()):
        bad = np.flatnonzero(~np.isfinite(y0.ravel()))
        k = int(bad[0]) if bad.size else int(np.flatnonzero(~np.all(np.isfinite(J0), axis=1))[0])
        raise InputError(f"f(xdata, *p0) or its derivative is not finite at data point {k} (p0 = {list(p0)}); choose a p0 where the "
                         "model is defined, and write f with casadi operations (float() or math.* of a symbol gives NaN or fails)")

    given = [k for k in ("max_iter", "max_iterations", "maxfev") if k in kwargs]
    if len(given) > 1:
        raise InputError(f"give the iteration cap once: {', '.join(given)} are the same option (max_iter)")
    default_cap = 200 * (n + 1) if method != "ipopt" else 500
    max_iterations = int(kwargs.pop(given[0])) if given else default_cap
    svd = None
    if method == "ipopt":
        kind = "none" if sigma is None else ("vector" if np.ndim(sigma) == 1 else "matrix")
        resid = _ipopt_residual(f, fun_model, n, x2.shape, kind)
        args = [x2, y]
        if kind == "vector":
            args.append(1.0 / np.asarray(sigma, dtype=float))
        elif kind == "matrix":
            args.append(np.linalg.inv(np.linalg.cholesky(np.asarray(sigma, dtype=float))))
        unknown = set(kwargs) - {"tol", "options", "print_level"}
        if unknown:
            raise InputError(f"unknown keyword(s) {sorted(unknown)} for method 'ipopt'; allowed tol, options, print_level, max_iter")
        res = solve_ipopt_gauss_newton(resid, p0, bounds=bounds, args=args, max_iter=max_iterations, **kwargs)
    else:
        unknown = set(kwargs) - {"ftol", "xtol", "gtol", "x_scale", "callback", "damping", "strategy"}
        if unknown:
            raise InputError(f"unknown keyword(s) {sorted(unknown)}; allowed ftol, xtol, gtol, x_scale, callback, damping, max_iter (max_iterations, maxfev)")

        ev = traced.evaluator
        if ev is not None:
            xc = np.ascontiguousarray(x2)

            def residual(pv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
                # Called inside the LM's error state (overflow at a trial point shortens the step).
                yy, jj = np.empty(n_points), np.zeros((n_points, n))
                ev(xc, pv, yy, jj)
                yy -= y
                return (yy, jj) if sigma is None else (transform(yy), transform(jj))
        else:
            x_dm = ca.DM(x2)  # converted once, not on every evaluation

            def residual(pv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
                yy, jj = fun_model(x_dm, pv)
                return transform(np.asarray(yy).ravel() - y), transform(np.asarray(jj))

        # Run to machine precision: no cost test (it stops on rounding noise of the
        # cost); the exact Jacobian lets the end game go on the gradient until the
        # step or the gradient vanishes, which is what certified digits need.
        tuned = bool(kwargs or given)
        kwargs.setdefault("ftol", 0.0)
        kwargs.setdefault("xtol", 1e-15)
        kwargs.setdefault("gtol", 1e-15)
        res = fast = None
        wJ0 = transform(J0)
        if not tuned and unbounded and n_points >= n:  # (MINPACK needs at least as many residuals as parameters)
            # Unbounded with the default options: MINPACK first (fast), unless it ends where a
            # parameter stopped mattering -- then the restarts below decide.
            curvature = None
            if ev is not None:
                def curvature(pv: np.ndarray, r: np.ndarray) -> np.ndarray:
                    # sum_i r_i d2r_i/dp2 = sum_i u_i d2f_i/dp2 with u = W^T r; traced on first use only.
                    curv = traced.curvature()
                    return curv(xc, pv, transform_t(r)) if curv is not None else np.full((n, n), np.nan)
            fast = _minpack_then_polish(residual, p0, transform(y0.ravel() - y), wJ0, max_iterations, kwargs["xtol"], kwargs["gtol"],
                                        _EPS * _norm(transform(y)) / math.sqrt(n_points), curvature)
            if fast is not None and not _degenerate(fast[0], wJ0, fast[2]):
                res, svd = fast[:2]
        if res is None:
            res = _solve_with_restarts(residual, p0, bounds, max_iterations, kwargs, wJ0)
            if fast is not None and (res.status != "converged" or fast[0].cost < res.cost):
                res, svd = fast[:2]  # as among the restarts: the lowest converged cost, degenerate or not

    if res.status != "converged":
        raise RuntimeError(f"Optimal parameters not found: {res.message}")
    if svd is not None:  # the factorisation of the last Gauss-Newton step (or one more), at the solution
        pcov = _covariance_from_scaled_svd(*svd, res.cost, n_points, absolute_sigma=absolute_sigma)
    else:
        pcov = covariance_from_jacobian(res.jacobian, res.cost, n_points, absolute_sigma=absolute_sigma)
    if not np.isfinite(pcov).all():
        warnings.warn("Covariance of the parameters could not be estimated", CurveFitWarning, stacklevel=2)
    popt = res.x
    if full_output:
        info = {"nfev": res.n_evaluations, "fvec": res.residual, "fjac": res.jacobian, "result": res}
        return popt, pcov, info, res.message, 1
    return popt, pcov
