"""Least-squares engine core: solutions against analytic results, bounds, statuses, uncertainty helpers."""

from __future__ import annotations

import json

import casadi as ca
import numpy as np
import pytest
import scipy.optimize

import ipmc_opt
from identification.least_squares import (
    LeastSquaresResult,
    correlation,
    covariance_from_jacobian,
    identifiability,
    levenberg_marquardt,
    solve_ipopt_gauss_newton,
)


def rosenbrock(x):
    r = np.array([10.0 * (x[1] - x[0] ** 2), 1.0 - x[0]])
    J = np.array([[-20.0 * x[0], 10.0], [-1.0, 0.0]])
    return r, J


def _exp_data():
    t = np.linspace(0.0, 4.0, 40)
    rng = np.random.default_rng(3)
    y = 2.0 * np.exp(-1.3 * t) + 0.4 + 0.01 * rng.standard_normal(t.size)
    return t, y


def exp_residual(p):
    t, y = _exp_data()
    e = np.exp(-p[1] * t)
    r = p[0] * e + p[2] - y
    J = np.column_stack([e, -p[0] * t * e, np.ones_like(t)])
    return r, J


def test_rosenbrock_converges_to_the_minimum():
    res = levenberg_marquardt(rosenbrock, [-1.2, 1.0])
    assert res.success and res.status == "converged"
    np.testing.assert_allclose(res.x, [1.0, 1.0], atol=1e-8)
    assert res.cost < 1e-16
    assert res.n_evaluations >= res.iterations > 3
    assert res.seconds >= 0


def test_linear_problem_matches_lstsq_and_analytic_covariance():
    rng = np.random.default_rng(0)
    A = rng.standard_normal((60, 4))
    b = A @ np.array([1.0, -2.0, 0.5, 3.0]) + 0.1 * rng.standard_normal(60)
    res = levenberg_marquardt(lambda x: (A @ x - b, A), np.zeros(4))
    x_ref = np.linalg.lstsq(A, b, rcond=None)[0]
    np.testing.assert_allclose(res.x, x_ref, rtol=1e-10, atol=1e-12)
    s2 = np.sum((A @ x_ref - b) ** 2) / (60 - 4)
    cov = covariance_from_jacobian(res.jacobian, res.cost, 60)
    np.testing.assert_allclose(cov, s2 * np.linalg.inv(A.T @ A), rtol=1e-8)
    np.testing.assert_allclose(covariance_from_jacobian(A, res.cost, absolute_sigma=True), np.linalg.inv(A.T @ A), rtol=1e-10)


def test_nonlinear_fit_matches_scipy_least_squares():
    res = levenberg_marquardt(exp_residual, [1.0, 1.0, 0.0])
    ref = scipy.optimize.least_squares(lambda p: exp_residual(p)[0], [1.0, 1.0, 0.0], jac=lambda p: exp_residual(p)[1],
                                       method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15)
    np.testing.assert_allclose(res.x, ref.x, rtol=1e-7)
    assert res.cost == pytest.approx(ref.cost, rel=1e-10)


def test_bounds_active_set_against_analytic_solution():
    # min over x0 <= 0.5 of Rosenbrock: x1 = x0^2 at x0 = 0.5, x0 held at its upper bound.
    res = levenberg_marquardt(rosenbrock, [-1.2, 1.0], bounds=([-2.0, -2.0], [0.5, 2.0]))
    assert res.success
    np.testing.assert_allclose(res.x, [0.5, 0.25], atol=1e-8)
    assert list(res.active_mask) == [1, 0]
    assert res.cost == pytest.approx(0.125, rel=1e-10)


def test_bounds_on_fit_match_scipy_trf():
    lo, hi = [0.0, 0.0, 0.5], [10.0, 10.0, 1.0]
    res = levenberg_marquardt(exp_residual, [1.0, 1.0, 0.6], bounds=(lo, hi))
    ref = scipy.optimize.least_squares(lambda p: exp_residual(p)[0], [1.0, 1.0, 0.6], jac=lambda p: exp_residual(p)[1],
                                       bounds=(lo, hi), xtol=1e-15, ftol=1e-15, gtol=1e-15)
    np.testing.assert_allclose(res.x, ref.x, rtol=1e-6)
    assert res.x[2] == 0.5 and res.active_mask[2] == -1


def test_start_outside_bounds_is_clipped():
    res = levenberg_marquardt(exp_residual, [5.0, 5.0, 5.0], bounds=([0, 0, 0], [3, 3, 1]))
    assert np.all(res.x >= 0) and np.all(res.x <= [3, 3, 1])
    assert res.success


def test_scaling_invariance():
    # Variable 1 rescaled by 1e6: same solution in the original units.
    scale = np.array([1.0, 1e6, 1.0])

    def scaled(q):
        r, J = exp_residual(q / scale)
        return r, J / scale

    a = levenberg_marquardt(exp_residual, [1.0, 1.0, 0.0])
    b = levenberg_marquardt(scaled, np.array([1.0, 1.0, 0.0]) * scale)
    np.testing.assert_allclose(b.x / scale, a.x, rtol=1e-7)
    c = levenberg_marquardt(scaled, np.array([1.0, 1.0, 0.0]) * scale, x_scale=scale)
    np.testing.assert_allclose(c.x / scale, a.x, rtol=1e-7)


def test_max_iterations_and_callback_statuses():
    res = levenberg_marquardt(rosenbrock, [-1.2, 1.0], max_iter=2)
    assert res.status == "max_iterations" and not res.success and res.iterations == 2
    seen = []
    res = levenberg_marquardt(rosenbrock, [-1.2, 1.0], callback=lambda k, x, c: seen.append((k, c)) or k >= 3)
    assert res.status == "stopped" and [k for k, _ in seen] == [1, 2, 3]
    assert all(c2 <= c1 for (_, c1), (_, c2) in zip(seen, seen[1:]))


def test_non_finite_start_fails_and_non_finite_trials_are_rejected():
    res = levenberg_marquardt(lambda x: (np.array([np.nan]), np.array([[1.0]])), [0.0])
    assert res.status == "failed" and not res.success

    def log_fit(x):  # undefined for x <= 0: a too-long step must be shortened, not accepted
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.array([np.log(x[0]) - 2.0]), np.array([[1.0 / x[0]]])

    res = levenberg_marquardt(log_fit, [0.01])
    assert res.success
    assert res.x[0] == pytest.approx(np.exp(2.0), rel=1e-9)


@pytest.mark.parametrize("kwargs,words", [
    ({"bounds": (1.0, 0.0)}, "lower"),
    ({"bounds": (0.0,)}, "pair"),
    ({"x_scale": [1.0, -1.0]}, "x_scale"),
    ({"ftol": -1.0}, "ftol"),
    ({"max_iter": -1}, "max_iter"),
    ({"strategy": "dogleg"}, "strategy"),
])
def test_bad_arguments_raise_input_error(kwargs, words):
    with pytest.raises(ipmc_opt.InputError, match=words):
        levenberg_marquardt(rosenbrock, [0.0, 0.0], **kwargs)


def test_complex_start_or_residual_is_refused():
    with pytest.raises(ipmc_opt.InputError, match="x0 is complex"):
        levenberg_marquardt(rosenbrock, [1j, 0.0])
    with pytest.raises(ipmc_opt.InputError, match="complex residual"):
        levenberg_marquardt(lambda x: (x * (1 + 1j), np.eye(2) * (1 + 1j)), [0.5, 0.5])


@pytest.mark.parametrize("strategy", ["nielsen", "trust-region"])
def test_both_strategies_solve_rosenbrock_and_a_rank_deficient_problem(strategy):
    res = levenberg_marquardt(rosenbrock, [-1.2, 1.0], strategy=strategy, max_iter=500, ftol=0, xtol=1e-15, gtol=1e-15)
    assert res.success and np.allclose(res.x, [1.0, 1.0], atol=1e-10)
    # r = (x0 + x1 - 2): a line of minima; the step is the minimum-norm one, no failure.
    flat = levenberg_marquardt(lambda x: (np.array([x[0] + x[1] - 2.0]), np.array([[1.0, 1.0]])), [0.0, 0.0], strategy=strategy,
                               ftol=0, xtol=1e-15, gtol=1e-15)
    assert flat.success and flat.x.sum() == pytest.approx(2.0, abs=1e-12)


def test_bad_jacobian_shape():
    with pytest.raises(ipmc_opt.InputError, match="Jacobian of shape"):
        levenberg_marquardt(lambda x: (np.zeros(3), np.zeros((2, 2))), [0.0, 0.0])
    with pytest.raises(ipmc_opt.InputError, match="x0"):
        levenberg_marquardt(rosenbrock, [np.nan, 0.0])


def test_result_report_and_json():
    res = levenberg_marquardt(exp_residual, [1.0, 1.0, 0.0])
    text = str(res)
    assert "converged" in text and "cost" in text and "x[2]" in text
    d = json.loads(json.dumps(res.to_dict(arrays=True)))
    assert d["status"] == "converged" and d["success"] is True
    np.testing.assert_allclose(d["x"], res.x)
    assert np.array(d["jacobian"]).shape == (40, 3)
    assert "jacobian" not in res.to_dict()


def _casadi_exp_residual():
    p = ca.MX.sym("p", 3)
    t = ca.MX.sym("t", 40)
    y = ca.MX.sym("y", 40)
    return ca.Function("r", [p, t, y], [p[0] * ca.exp(-p[1] * t) + p[2] - y])


def test_ipopt_gauss_newton_matches_lm():
    t, y = _exp_data()
    r = _casadi_exp_residual()
    a = levenberg_marquardt(exp_residual, [1.0, 1.0, 0.0])
    b = solve_ipopt_gauss_newton(r, [1.0, 1.0, 0.0], args=[t, y])
    assert b.success and b.solver == "ipopt-gn"
    np.testing.assert_allclose(b.x, a.x, rtol=1e-6)
    np.testing.assert_allclose(b.jacobian, exp_residual(b.x)[1], rtol=1e-12, atol=1e-14)
    # Bounds respected, solution at the bound as with LM.
    c = solve_ipopt_gauss_newton(r, [1.0, 1.0, 0.6], bounds=([0, 0, 0.5], [10, 10, 1.0]), args=[t, y])
    d = levenberg_marquardt(exp_residual, [1.0, 1.0, 0.6], bounds=([0, 0, 0.5], [10, 10, 1.0]))
    np.testing.assert_allclose(c.x, d.x, rtol=1e-5)
    e = solve_ipopt_gauss_newton(r, [1.0, 1.0, 0.0], args=[t, y], max_iter=1)
    assert e.status == "max_iterations"
    with pytest.raises(ipmc_opt.InputError, match="inputs"):
        solve_ipopt_gauss_newton(r, [1.0, 1.0, 0.0], args=[t])


def test_ipopt_takes_its_gradient_and_gauss_newton_matrix_from_a_given_jacobian():
    t, y = _exp_data()
    r = _casadi_exp_residual()
    p, ts, ys = (ca.MX.sym(n, k) for n, k in (("p", 3), ("t", 40), ("y", 40)))
    res = r(p, ts, ys)
    exact = ca.Function("rj", [p, ts, ys], [res, ca.jacobian(res, p)])
    a = solve_ipopt_gauss_newton(r, [1.0, 1.0, 0.0], args=[t, y])
    b = solve_ipopt_gauss_newton(r, [1.0, 1.0, 0.0], args=[t, y], jacobian=exact)
    assert b.success
    np.testing.assert_allclose(b.x, a.x, rtol=1e-8)
    # A "Jacobian" whose residual is shifted moves IPOPT's stationary point to the shifted
    # problem's optimum: the given function, not CasADi's derivative of `residual`, is used.
    shifted = ca.Function("rj_shift", [p, ts, ys], [res + 0.05, ca.jacobian(res, p)])
    c = solve_ipopt_gauss_newton(r, [1.0, 1.0, 0.0], args=[t, y], jacobian=shifted,
                                 options={"ipopt.max_iter": 200, "ipopt.tol": 1e-12})
    d = levenberg_marquardt(lambda q: (exp_residual(q)[0] + 0.05, exp_residual(q)[1]), [1.0, 1.0, 0.0])
    assert abs(c.x[2] - a.x[2]) > 0.01
    np.testing.assert_allclose(c.x, d.x, rtol=1e-5)
    with pytest.raises(ipmc_opt.InputError, match="jacobian must be"):
        solve_ipopt_gauss_newton(r, [1.0, 1.0, 0.0], args=[t, y], jacobian=r)


def test_covariance_cannot_be_estimated():
    J = np.column_stack([np.ones(10), 2 * np.ones(10)])
    assert np.all(np.isinf(covariance_from_jacobian(J, 1.0)))
    assert np.all(np.isinf(covariance_from_jacobian(np.eye(2), 1.0)))  # m <= n
    assert np.all(np.isfinite(covariance_from_jacobian(np.eye(2), 1.0, absolute_sigma=True)))


def test_correlation():
    cov = np.array([[4.0, 1.0, 0.0], [1.0, 1.0, 0.0], [0.0, 0.0, 0.0]])
    c = correlation(cov)
    assert c[0, 1] == pytest.approx(0.5) and c[1, 0] == pytest.approx(0.5)
    assert c[0, 0] == 1.0 and c[1, 1] == 1.0
    assert np.isnan(c[2, 2]) and np.isnan(c[0, 2])
    assert np.all(np.isnan(correlation(np.full((2, 2), np.inf))))


def test_identifiability_names_the_combination():
    # Model a*b*x: only the product is determined; in log coordinates the
    # Jacobian columns for log a and log b are equal.
    x = np.linspace(0, 1, 30)
    rng = np.random.default_rng(0)
    col = 6.0 * x
    J = np.column_stack([col, col, rng.standard_normal(30)])
    ident = identifiability(J, ["log_a", "log_b", "c"], rtol=1e-6)
    assert not ident.identifiable
    assert len(ident.combinations) == 1
    combo = ident.combinations[0]
    assert sorted(combo.names) == ["log_a", "log_b"]
    assert combo.coefficients["log_a"] == pytest.approx(-combo.coefficients["log_b"], abs=1e-12)
    assert abs(combo.coefficients["log_a"]) == pytest.approx(2 ** -0.5, rel=1e-9)
    assert ident.unidentifiable_names == ["log_a", "log_b"]
    assert ident.condition_number > 1e12
    assert "log_a" in str(ident)
    assert json.loads(json.dumps(ident.to_dict()))["combinations"][0]["names"] == combo.names


def test_identifiability_full_rank_and_zero_column():
    rng = np.random.default_rng(1)
    J = rng.standard_normal((20, 3)) * [1e-6, 1.0, 1e6]  # column scaling does not matter
    ident = identifiability(J, ["a", "b", "c"])
    assert ident.identifiable and ident.combinations == []
    assert ident.condition_number < 100
    J[:, 1] = 0.0
    ident = identifiability(J, ["a", "b", "c"])
    assert [c.names for c in ident.combinations] == [["b"]]
    with pytest.raises(ipmc_opt.InputError, match="names"):
        identifiability(J, ["a"])


def test_result_dataclass_fields():
    names = set(LeastSquaresResult.__dataclass_fields__)
    assert {"x", "cost", "residual", "jacobian", "iterations", "n_evaluations", "status", "message", "success", "seconds"} <= names


def test_separate_residual_skips_jacobians_of_rejected_trials():
    calls = {"jac": 0}

    def counted(x):
        calls["jac"] += 1
        return rosenbrock(x)

    a = levenberg_marquardt(rosenbrock, [-1.2, 1.0], damping=1e-9)
    b = levenberg_marquardt(counted, [-1.2, 1.0], damping=1e-9, residual=lambda x: rosenbrock(x)[0])
    np.testing.assert_array_equal(a.x, b.x)  # same iterates
    assert a.n_evaluations == b.n_evaluations and a.n_jacobians == a.n_evaluations
    assert b.n_jacobians == calls["jac"] < b.n_evaluations  # rejected trials cost no Jacobian
    with pytest.raises(ipmc_opt.InputError, match="same residual"):
        levenberg_marquardt(rosenbrock, [-1.2, 1.0], residual=lambda x: np.zeros(3))
