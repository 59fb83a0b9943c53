"""curve_fit's fast route: MINPACK lmder with the exact Jacobian, then Gauss-Newton / Newton to the rounding level.

The route is taken for unbounded fits with the default options; these tests
check that it gives the answer of the damped Levenberg-Marquardt path (which
`strategy=` forces), that its pieces (the Newton step, the second derivatives
replayed in numpy, the covariance from the scaled SVD) are right, and that
every way it can fail hands over to the damped path.
"""

from __future__ import annotations

import importlib
import warnings
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from identification import curve_fit
from identification.least_squares import (_covariance_from_scaled_svd, _gauss_newton_polish, _newton_direction, _scaled_svd,
                                          covariance_from_jacobian, levenberg_marquardt)
from identification.nist import load_problems, min_lre, read_problem

# The package re-exports the function under the module's name: the module itself, for its internals.
cf = importlib.import_module("identification.curve_fit")

NIST = Path(__file__).resolve().parent / "data" / "nist"


def _message(*args, **kwargs) -> str:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return curve_fit(*args, full_output=True, **kwargs)[3]


def test_fast_route_only_for_unbounded_fits_with_default_options():
    p = read_problem(NIST / "Misra1a.dat")
    f, x, y, b0 = p.model(), p.x, p.response, p.starts[0]
    assert _message(f, x, y, b0).startswith("MINPACK lmder")
    assert not _message(f, x, y, b0, bounds=([0, 0], [1e4, 1])).startswith("MINPACK")
    for options in ({"strategy": "nielsen"}, {"xtol": 1e-12}, {"max_iter": 500}, {"callback": lambda *a: False}):
        assert not _message(f, x, y, b0, **options).startswith("MINPACK"), options


def test_p0_is_left_untouched():
    # The MINPACK extension iterates in the array it is given: curve_fit hands it a copy.
    p = read_problem(NIST / "BoxBOD.dat")
    b0 = p.starts[0].copy()
    keep = b0.copy()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        popt, _ = curve_fit(p.model(), p.x, p.response, b0)
    np.testing.assert_array_equal(b0, keep)
    assert min_lre(popt, p.certified) >= 9


@pytest.mark.parametrize("weighting", ["none", "vector", "matrix", "absolute"])
def test_fast_route_agrees_with_the_damped_path_on_a_large_residual_problem(weighting):
    # Chwirut2: a large residual, so the polish switches to Newton steps (with the
    # weighted second-order term); the damped LM (forced by strategy=) is the reference.
    p = read_problem(NIST / "Chwirut2.dat")
    rng = np.random.default_rng(3)
    s = 1.0 + rng.uniform(0.0, 2.0, p.y.size)
    sigma = {"none": None, "vector": s, "matrix": np.diag(s**2), "absolute": s}[weighting]
    kw = {"sigma": sigma, "absolute_sigma": weighting == "absolute"}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        fast = curve_fit(p.model(), p.x, p.response, p.starts[1], full_output=True, **kw)
        damped = curve_fit(p.model(), p.x, p.response, p.starts[1], full_output=True, strategy="trust-region", **kw)
    assert fast[3].startswith("MINPACK") and int(fast[3].split(" and ")[1].split(" Newton")[0]) >= 1, fast[3]
    assert not damped[3].startswith("MINPACK")
    np.testing.assert_allclose(fast[0], damped[0], rtol=1e-9)
    np.testing.assert_allclose(fast[1], damped[1], rtol=1e-7)
    assert fast[2]["result"].cost <= damped[2]["result"].cost * (1 + 1e-12)


def test_newton_direction_is_the_dense_newton_step():
    rng = np.random.default_rng(0)
    m, n = 30, 4
    J = rng.standard_normal((m, n)) * np.array([1.0, 1e3, 1e-2, 5.0])  # badly scaled columns
    r = rng.standard_normal(m)
    A = rng.standard_normal((n, n))
    B = 0.3 * (A + A.T) * np.outer(np.sqrt(np.sum(J**2, 0)), np.sqrt(np.sum(J**2, 0))) / n  # modest curvature
    s, VT, D = _scaled_svd(J)
    U = (J / D) @ VT.T / s
    q = _newton_direction(B, s, VT, D, U.T @ r)
    step_dense = np.linalg.solve(J.T @ J + B, -J.T @ r)
    np.testing.assert_allclose(-q / D, step_dense, rtol=1e-9)
    # Not positive definite: no Newton direction (the polish keeps the Gauss-Newton step).
    assert _newton_direction(-10.0 * (J.T @ J), s, VT, D, U.T @ r) is None


def test_curvature_replay_matches_casadi_second_derivatives():
    model = lambda x, a, b, c: a * ca.exp(-b * x) / (1 + c * x**2) + ca.atan(a * c * x)  # noqa: E731
    x = np.linspace(0.1, 3.0, 25)
    traced = cf._traced(model, 3, 1, x.size)
    curv = traced.curvature()
    assert curv is not None and traced.curvature() is curv  # built once
    pv, u = np.array([1.7, 0.6, 0.3]), np.random.default_rng(1).standard_normal(x.size)
    xs, ps = ca.SX.sym("x"), ca.SX.sym("p", 3)
    h = ca.Function("h", [xs, ps], [ca.hessian(model(xs, ps[0], ps[1], ps[2]), ps)[0]])
    ref = sum(ui * np.array(h(xi, pv)) for xi, ui in zip(x, u))
    np.testing.assert_allclose(curv(x.reshape(1, -1), pv, u), ref, rtol=1e-12, atol=1e-13)


def _nist_rj(name: str):
    p = read_problem(NIST / f"{name}.dat")
    t = cf._traced(p.model(), p.n_parameters, 1, p.y.size)
    X = p.x.reshape(1, -1)

    def rj(b):
        yy, jj = np.empty(p.y.size), np.zeros((p.y.size, p.n_parameters))
        t.evaluator(X, b, yy, jj)
        return yy - p.response, jj

    return p, t, X, rj


def test_polish_newton_steps_converge_where_gauss_newton_crawls():
    # MGH09 from MINPACK's stopping point: Gauss-Newton gains 0.2 digits a step, Newton
    # (exact second derivatives) is at the rounding level after a couple of steps.
    p, t, X, rj = _nist_rj("MGH09")
    with np.errstate(all="ignore"):
        x0, *_ = cf._lmder(lambda b: rj(b)[0], lambda b: rj(b)[1], p.starts[1], 1000)
    assert min_lre(x0, p.certified) < 8.5  # MINPACK's own tests stop short
    r, J = rj(x0)
    rounding = np.finfo(float).eps * np.linalg.norm(p.response) / np.sqrt(p.y.size)
    curvature = lambda b, res: t.curvature()(X, b, res)  # noqa: E731
    newton = _gauss_newton_polish(rj, x0, r, J, 1e-15, 1e-15, rounding=rounding, curvature=curvature)
    gauss = _gauss_newton_polish(rj, x0, r, J, 1e-15, 1e-15, rounding=rounding)
    assert newton.converged and newton.steps <= 4 and newton.newton_steps >= 1
    assert gauss.converged and gauss.steps >= 15 and gauss.newton_steps == 0
    assert min_lre(newton.x, p.certified) >= 10 and min_lre(gauss.x, p.certified) >= 10
    np.testing.assert_allclose(newton.x, gauss.x, rtol=1e-9)


def test_polish_that_cannot_reduce_the_cost_reports_failure():
    # A Jacobian that does not belong to the residual (wrong sign): every shortened step
    # raises the cost, so the polish gives up and curve_fit would take the damped path.
    def rj(b):
        return np.array([b[0] - 1.0, 0.5 * (b[0] - 1.0)]), np.array([[-1.0], [-0.5]])

    x0 = np.array([0.0])
    r, J = rj(x0)
    out = _gauss_newton_polish(rj, x0, r, J, 1e-15, 1e-15)
    assert not out.converged and "stopped reducing the cost" in out.message, out.message
    # A non-finite residual at the trial point: not converged either, x stays where it was.
    out = _gauss_newton_polish(lambda b: (np.full(2, np.nan), np.full((2, 1), np.nan)), x0, r, J, 1e-15, 1e-15)
    assert not out.converged and "non-finite" in out.message and out.x is x0


def test_fallback_to_leastsq_when_the_minpack_extension_is_missing(monkeypatch):
    p = read_problem(NIST / "Rat43.dat")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        direct, _ = curve_fit(p.model(), p.x, p.response, p.starts[0])
        monkeypatch.setattr(cf, "_MINPACK_LMDER", None)
        wrapped, _, _, mesg, _ = curve_fit(p.model(), p.x, p.response, p.starts[0], full_output=True)
    assert mesg.startswith("MINPACK")
    np.testing.assert_allclose(wrapped, direct, rtol=1e-10)
    assert min_lre(wrapped, p.certified) >= 9


@pytest.mark.skipif(cf._MINPACK_LMDER is None, reason="this scipy has no private lmder extension")
def test_direct_minpack_call_is_the_public_leastsq_step_for_step(monkeypatch):
    # The direct call passes positional arguments to scipy's private extension; a scipy that
    # reorders them without raising TypeError would otherwise go unnoticed. Same path, same answer.
    x = np.linspace(0.0, 4.0, 40)
    y = 2.5 * np.exp(-1.3 * x) + 0.4 + 1e-3 * np.sin(7 * x)

    def fun(b):
        return b[0] * np.exp(-b[1] * x) + b[2] - y

    def jac(b):
        e = np.exp(-b[1] * x)
        return np.column_stack([e, -b[0] * x * e, np.ones_like(x)])

    x_direct, info_direct, ier_direct = cf._lmder(fun, jac, np.array([1.0, 0.5, 0.0]), 200)
    monkeypatch.setattr(cf, "_MINPACK_LMDER", None)
    x_public, info_public, ier_public = cf._lmder(fun, jac, np.array([1.0, 0.5, 0.0]), 200)
    assert ier_direct == ier_public and ier_direct in (1, 2, 3, 4)
    assert info_direct["nfev"] == info_public["nfev"] and info_direct["njev"] == info_public["njev"]
    np.testing.assert_array_equal(x_direct, x_public)


def test_covariance_from_scaled_svd_matches_covariance_from_jacobian():
    rng = np.random.default_rng(5)
    J = rng.standard_normal((40, 4)) * np.array([1e-3, 1.0, 1e4, 2.0])
    for absolute in (False, True):
        ref = covariance_from_jacobian(J, 3.5, 40, absolute_sigma=absolute)
        np.testing.assert_allclose(_covariance_from_scaled_svd(*_scaled_svd(J), 3.5, 40, absolute_sigma=absolute), ref, rtol=1e-9)
    dependent = np.column_stack([J[:, 0], J[:, 1], J[:, 0] + J[:, 1]])
    assert np.all(np.isinf(_covariance_from_scaled_svd(*_scaled_svd(dependent), 1.0, 40)))
    assert np.all(np.isinf(covariance_from_jacobian(dependent, 1.0, 40)))


def test_fewer_points_than_parameters_uses_the_damped_path_and_warns():
    # MINPACK needs m >= n; the damped path gives the minimum-norm fit and an
    # undetermined covariance (this used to fail inside the covariance).
    with pytest.warns(cf.CurveFitWarning):
        popt, pcov, _, mesg, _ = curve_fit(lambda x, a, b, c: a + b * x + c * x**2, np.array([0.0, 1.0]), np.array([1.0, 2.0]),
                                           p0=[0, 0, 0], full_output=True)
    assert not mesg.startswith("MINPACK")
    np.testing.assert_allclose(popt[0], 1.0, atol=1e-12)
    np.testing.assert_allclose(popt[1] + popt[2], 1.0, atol=1e-12)
    assert np.all(np.isinf(pcov))


def test_every_nist_case_polishes_in_a_few_steps_or_falls_back_with_nine_digits():
    # The speed claim rests on this: MINPACK plus at most a handful of (Gauss-)Newton steps
    # on the whole StRD set, the damped path only where MINPACK ends on an asymptote.
    fallbacks = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for p in load_problems(NIST):
            for s in (0, 1):
                popt, _, info, mesg, _ = curve_fit(p.model(), p.x, p.response, p.starts[s], full_output=True)
                assert min_lre(popt, p.certified) >= 9, (p.name, s)
                if not mesg.startswith("MINPACK"):
                    fallbacks.append((p.name, s + 1))
                    continue
                polish = int(mesg.split("then ")[1].split(" Gauss")[0]) + int(mesg.split(" and ")[1].split(" Newton")[0])
                assert polish <= 5, (p.name, s, mesg)
    assert fallbacks == [("BoxBOD", 1)]


def test_damped_path_is_unchanged_for_the_identification_engine():
    # levenberg_marquardt (the IPMC identification's engine) is not touched by the fast route:
    # same iterations and result as a direct call with curve_fit's options.
    p, t, X, rj = _nist_rj("Misra1a")
    res = levenberg_marquardt(rj, p.starts[0], ftol=0.0, xtol=1e-15, gtol=1e-15, strategy="trust-region", max_iter=600)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        _, _, info, _, _ = curve_fit(p.model(), p.x, p.response, p.starts[0], strategy="trust-region", full_output=True)
    assert info["result"].iterations == res.iterations
    np.testing.assert_array_equal(info["result"].x, res.x)


def test_degenerate_fast_result_is_kept_when_the_restarts_do_worse(monkeypatch):
    # The fast route's end point counts like any converged restart: when the damped path
    # (forced here to fail) has nothing better, it is returned instead of an error.
    p = read_problem(NIST / "Misra1a.dat")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        popt, _ = curve_fit(p.model(), p.x, p.response, p.starts[1])
        monkeypatch.setattr(cf, "_degenerate", lambda *a: True)
        failed = levenberg_marquardt(lambda b: (np.array([np.nan]), np.array([[np.nan]])), [1.0])
        assert failed.status == "failed"
        monkeypatch.setattr(cf, "_solve_with_restarts", lambda *a, **k: failed)
        again, _, _, mesg, _ = curve_fit(p.model(), p.x, p.response, p.starts[1], full_output=True)
    assert mesg.startswith("MINPACK")
    np.testing.assert_array_equal(again, popt)
