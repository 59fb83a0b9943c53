"""`curve_fit` with scipy's calling convention and exact (algorithmic) derivatives.

The model ``f(x, *params)`` is traced once with CasADi SX symbols -- one data
point at a time, so the graph is tiny and mapped over the data -- giving a
Function ``(x_point, params) -> (y, dy/dparams)``. The data enter as inputs of
that Function (never baked into the graph), so the traced model is cached and
reused for any data set of the same shape. The weighted residual and its exact
Jacobian feed `identification.least_squares.levenberg_marquardt`.

Models that do not act point by point (e.g. they index across samples) are
traced on the whole data vector instead.
"""

from __future__ import annotations

import inspect
import warnings
import weakref
from typing import Any, Callable, Sequence

import casadi as ca
import numpy as np
import scipy.linalg

from ipmc_opt import InputError

from .least_squares import _as_bounds, covariance_from_jacobian, levenberg_marquardt, solve_ipopt_gauss_newton

__all__ = ["curve_fit", "CurveFitWarning", "model_function"]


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


def _trace(f: Callable, n_params: int, n_dims: int, n_points: int) -> tuple[ca.Function, bool]:
    """Build ``(X[n_dims x N], p[n]) -> (y[N], J[N x n])`` for f; returns (function, pointwise)."""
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
            return fun, True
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
    return fun, False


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
    key = (int(n_params), int(n_dims), int(n_points))
    try:
        per_f = _CACHE.setdefault(f, {})
    except TypeError:  # not weak-referenceable: trace without caching
        return _trace(f, n_params, n_dims, n_points)[0]
    fun = per_f.get(key)
    if fun is None:
        fun = _trace(f, n_params, n_dims, n_points)[0]
        per_f[key] = fun
    return fun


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
        ``None``/``"lm"``: our bounded Levenberg-Marquardt; ``"ipopt"``: IPOPT
        with a Gauss-Newton Hessian.
    full_output : bool, optional
        Also return ``infodict, mesg, ier`` as scipy does.
    **kwargs
        Passed to the solver: ``max_iterations`` (alias ``maxfev``; default
        ``200 * (n + 1)``), ``ftol`` (default 0: off), ``xtol``, ``gtol``
        (default 1e-15 each),
        ``x_scale``, ``callback``, ``damping`` (lm); ``tol``, ``options``,
        ``print_level`` (ipopt).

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
    if check_finite and (not np.all(np.isfinite(ydata)) or not np.all(np.isfinite(x))):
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
    else:
        s = np.asarray(sigma, dtype=float)
        if s.shape == (n_points,):
            if np.any(s <= 0) or not np.all(np.isfinite(s)):
                raise InputError("sigma must be finite and > 0 for every data point")
            w = 1.0 / s
            transform = lambda v: (v.T * w).T if v.ndim == 2 else v * w  # noqa: E731
        elif s.shape == (n_points, n_points):
            try:
                L = np.linalg.cholesky(s)
            except np.linalg.LinAlgError:
                raise InputError("sigma (a covariance matrix) is not positive definite") from None
            transform = lambda v: scipy.linalg.solve_triangular(L, v, lower=True, check_finite=False)  # noqa: E731
        else:
            raise InputError(f"sigma has shape {s.shape}; it must be ({n_points},) or ({n_points}, {n_points})")

    fun_model = model_function(f, n, x2.shape[0], n_points)

    lo, hi = _as_bounds(bounds, n)
    if not np.all(np.isfinite(p0)):
        raise InputError(f"p0 = {list(p0)} contains non-finite values; give a finite start")
    outside = np.flatnonzero((p0 < lo) | (p0 > hi))
    if outside.size:
        # As scipy: a start outside the box is refused, not silently clipped.
        k = int(outside[0])
        raise InputError(f"p0[{k}] = {float(p0[k])!r} is outside its bounds [{float(lo[k])!r}, {float(hi[k])!r}]; "
                         "give a start inside the bounds (x0 is infeasible)")
    y0, J0 = (np.asarray(v) for v in fun_model(x2, p0))
    bad = np.flatnonzero(~np.isfinite(y0.ravel()))
    if bad.size or not np.all(np.isfinite(J0)):
        k = int(bad[0]) if bad.size else int(np.flatnonzero(~np.all(np.isfinite(J0), axis=1))[0])
        raise InputError(f"f(xdata, *p0) or its derivative is not finite at data point {k} (p0 = {list(p0)}); choose a p0 where the "
                         "model is defined, and write f with casadi operations (float() or math.* of a symbol gives NaN or fails)")

    max_iterations = int(kwargs.pop("max_iterations", kwargs.pop("maxfev", 200 * (n + 1) if method != "ipopt" else 500)))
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
            raise InputError(f"unknown keyword(s) {sorted(unknown)} for method 'ipopt'; allowed tol, options, print_level, max_iterations")
        res = solve_ipopt_gauss_newton(resid, p0, bounds=bounds, args=args, max_iterations=max_iterations, **kwargs)
    else:
        unknown = set(kwargs) - {"ftol", "xtol", "gtol", "x_scale", "callback", "damping"}
        if unknown:
            raise InputError(f"unknown keyword(s) {sorted(unknown)}; allowed ftol, xtol, gtol, x_scale, callback, damping, max_iterations (maxfev)")

        x_dm = ca.DM(x2)  # converted once, not on every evaluation

        def residual(pv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            yy, jj = fun_model(x_dm, pv)
            return transform(np.asarray(yy).ravel() - y), transform(np.asarray(jj))

        # Run to machine precision: no cost test (it stops on rounding noise of the
        # cost); the exact Jacobian lets the end game go on the gradient until the
        # step or the gradient vanishes, which is what certified digits need.
        kwargs.setdefault("ftol", 0.0)
        kwargs.setdefault("xtol", 1e-15)
        kwargs.setdefault("gtol", 1e-15)
        res = levenberg_marquardt(residual, p0, bounds=bounds, max_iterations=max_iterations, **kwargs)

    if res.status != "converged":
        raise RuntimeError(f"Optimal parameters not found: {res.message}")
    pcov = covariance_from_jacobian(res.jacobian, res.cost, n_points, absolute_sigma=absolute_sigma)
    if not np.all(np.isfinite(pcov)):
        warnings.warn("Covariance of the parameters could not be estimated", CurveFitWarning, stacklevel=2)
    popt = res.x
    if full_output:
        info = {"nfev": res.n_evaluations, "fvec": res.residual, "fjac": res.jacobian, "result": res}
        return popt, pcov, info, res.message, 1
    return popt, pcov
