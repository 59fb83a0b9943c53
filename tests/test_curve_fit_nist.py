"""identification.curve_fit: scipy's convention, exact Jacobians, and the NIST StRD problems."""

from __future__ import annotations

import warnings
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
import scipy.optimize
import scipy.special

import ipmc_opt
from identification import curve_fit
from identification.curve_fit import CurveFitWarning, model_function
from identification.nist import MODELS, load_problems, lre, min_lre, read_problem

#: The 27 NIST StRD problems, shipped with the tests (see tests/data/nist/README.md).
NIST = Path(__file__).resolve().parent / "data" / "nist"


def f_ca(x, a, b, c):
    return a * ca.exp(-b * x) + c


def f_np(x, a, b, c):
    return a * np.exp(-b * x) + c


def _data(n=50, seed=0):
    x = np.linspace(0, 4, n)
    rng = np.random.default_rng(seed)
    return x, f_np(x, 2.5, 1.3, 0.5) + 0.02 * rng.standard_normal(n)


def test_matches_scipy_popt_and_pcov():
    x, y = _data()
    popt, pcov = curve_fit(f_ca, x, y, p0=[1, 1, 0])
    ref, rcov = scipy.optimize.curve_fit(f_np, x, y, p0=[1, 1, 0], xtol=1e-14, ftol=1e-14)
    np.testing.assert_allclose(popt, ref, rtol=1e-7)
    np.testing.assert_allclose(pcov, rcov, rtol=1e-5)


def test_sigma_vector_matrix_and_absolute():
    x, y = _data()
    sigma = np.linspace(0.01, 0.05, x.size)
    for absolute in (False, True):
        popt, pcov = curve_fit(f_ca, x, y, p0=[1, 1, 0], sigma=sigma, absolute_sigma=absolute)
        ref, rcov = scipy.optimize.curve_fit(f_np, x, y, p0=[1, 1, 0], sigma=sigma, absolute_sigma=absolute, xtol=1e-14, ftol=1e-14)
        np.testing.assert_allclose(popt, ref, rtol=1e-7)
        np.testing.assert_allclose(pcov, rcov, rtol=1e-5)
    # A diagonal covariance matrix is the same as the vector of sigmas.
    p2, c2 = curve_fit(f_ca, x, y, p0=[1, 1, 0], sigma=np.diag(sigma**2), absolute_sigma=True)
    np.testing.assert_allclose(p2, popt, rtol=1e-9)
    np.testing.assert_allclose(c2, pcov, rtol=1e-7)


def test_bounds_match_scipy():
    x, y = _data()
    bounds = ([0, 0, 0.6], [10, 10, 1])
    popt, _ = curve_fit(f_ca, x, y, p0=[1, 1, 0.7], bounds=bounds)
    ref, _ = scipy.optimize.curve_fit(f_np, x, y, p0=[1, 1, 0.7], bounds=bounds, xtol=1e-15, ftol=1e-15, gtol=1e-15)
    np.testing.assert_allclose(popt, ref, rtol=1e-6)
    assert popt[2] == 0.6


def test_p0_from_signature_full_output_and_ipopt():
    x, y = _data()
    popt, pcov, info, mesg, ier = curve_fit(f_ca, x, y, full_output=True)
    assert ier == 1 and isinstance(mesg, str)
    assert info["fvec"].shape == (50,) and info["fjac"].shape == (50, 3) and info["nfev"] >= 1
    assert info["result"].success
    p_ip, c_ip = curve_fit(f_ca, x, y, p0=[1, 1, 0], method="ipopt")
    np.testing.assert_allclose(p_ip, popt, rtol=1e-6)
    np.testing.assert_allclose(c_ip, pcov, rtol=1e-4)
    p_ip2, _ = curve_fit(f_ca, x, y, p0=[1, 1, 0], method="ipopt", sigma=np.full(50, 0.02))
    np.testing.assert_allclose(p_ip2, popt, rtol=1e-6)


def test_jacobian_is_exact_against_central_differences():
    x, _ = _data(20)
    fun = model_function(f_ca, 3, 1, 20)
    p = np.array([2.0, 0.7, 0.3])
    J = np.array(fun(x.reshape(1, -1), p)[1])
    h = 1e-6
    Jfd = np.column_stack([(np.array(fun(x.reshape(1, -1), p + h * e)[0]).ravel() - np.array(fun(x.reshape(1, -1), p - h * e)[0]).ravel()) / (2 * h)
                           for e in np.eye(3)])
    np.testing.assert_allclose(J, Jfd, rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(J[:, 0], np.exp(-0.7 * x), rtol=1e-14)  # analytic column
    # The traced model is built once and reused (data are inputs, not baked in).
    assert model_function(f_ca, 3, 1, 20) is fun


def test_multidimensional_xdata_and_vector_mode():
    rng = np.random.default_rng(2)
    X = rng.uniform(0, 2, (2, 40))
    y = 1.5 * X[0] * np.exp(-0.8 * X[1]) + 0.2
    popt, _ = curve_fit(lambda x, a, b, c: a * x[0] * ca.exp(-b * x[1]) + c, X, y, p0=[1, 1, 0])
    np.testing.assert_allclose(popt, [1.5, 0.8, 0.2], rtol=1e-9)
    # A model acting on the whole record (not point by point) is traced as a vector.
    x = np.linspace(0, 1, 30)
    trend = ca.DM(np.arange(30.0) ** 2)
    y2 = 2.0 * x + 0.1 * np.arange(30.0) ** 2
    popt2, _ = curve_fit(lambda x, a, b: a * x + b * trend, x, y2, p0=[0, 0])
    np.testing.assert_allclose(popt2, [2.0, 0.1], rtol=1e-10)


@pytest.mark.parametrize("kwargs,words", [
    ({"method": "trf"}, "method"),
    ({"sigma": np.ones(3)}, "sigma"),
    ({"xdata": np.ones(7)}, "points"),
    ({"ydata": np.r_[np.nan, np.zeros(49)]}, "non-finite"),
    ({"bogus": 1}, "unknown keyword"),
    ({"bounds": ([0, 0, 0.6], [10, 10, 1])}, r"p0\[2\] = 0.0 is outside its bounds"),
    ({"bounds": (2.0, np.inf)}, r"p0\[0\] = 1.0 is outside"),
    ({"ydata": np.ones(50) + 1j}, "ydata is complex"),
    ({"xdata": np.linspace(0, 4, 50) * (1 + 0j)}, "xdata is complex"),
    ({"sigma": np.ones(50, dtype=complex)}, "sigma is complex"),
])
def test_bad_input(kwargs, words):
    x, y = _data()
    args = {"xdata": x, "ydata": y}
    args.update({k: kwargs.pop(k) for k in list(kwargs) if k in args})
    with pytest.raises(ipmc_opt.InputError, match=words):
        curve_fit(f_ca, args["xdata"], args["ydata"], p0=[1, 1, 0], **kwargs)


def test_p0_outside_bounds_is_refused_like_scipy_and_complex_p0_too():
    x, y = _data()
    bounds = ([0, 0, 0.6], [10, 10, 1])
    with pytest.raises(ValueError):  # scipy's own behaviour, for comparison
        scipy.optimize.curve_fit(f_np, x, y, p0=[1, 1, 0], bounds=bounds)
    with pytest.raises(ValueError, match="outside its bounds"):  # InputError is a ValueError
        curve_fit(f_ca, x, y, p0=[1, 1, 0], bounds=bounds)
    with pytest.raises(ipmc_opt.InputError, match="p0 is complex"):
        curve_fit(f_ca, x, y, p0=[1 + 1j, 1, 0])
    # On the bound is inside.
    popt, _ = curve_fit(f_ca, x, y, p0=[1, 1, 0.6], bounds=bounds)
    assert popt[2] == 0.6


def test_not_casadi_compatible_model():
    import math

    x, y = _data()
    with pytest.raises(ipmc_opt.InputError, match="casadi operations"):
        curve_fit(lambda x, a, b, c: a * math.exp(-b * x) + c, x, y, p0=[1, 1, 0])
    # float() of a symbol gives NaN in CasADi: reported, not fitted.
    with pytest.raises(ipmc_opt.InputError, match="not finite"):
        curve_fit(lambda x, a, b, c: float(a) * x + b + c, x, y, p0=[1, 1, 0])


def test_non_convergence_raises_runtime_error_and_undetermined_covariance_warns():
    x, y = _data()
    with pytest.raises(RuntimeError, match="Optimal parameters not found"):
        curve_fit(f_ca, x, y, p0=[1, 1, 0], max_iterations=1)
    with pytest.warns(CurveFitWarning):
        _, pcov = curve_fit(lambda x, a, b, c: (a + b) * ca.exp(-c * x), x, y, p0=[1, 1, 1])
    assert np.all(np.isinf(pcov))


def test_lre():
    assert lre(1.0, 1.0) == 11.0
    assert float(lre(1.0001, 1.0)) == pytest.approx(4.0)
    assert float(lre(np.nan, 1.0)) == 0.0
    assert float(lre(1e-8, 0.0)) == pytest.approx(8.0)
    assert min_lre([1.0, 2.002], [1.0, 2.0]) == pytest.approx(3.0)


# ---------------------------------------------------------------- NIST StRD

def test_reader_parses_mgh17_and_nelson():
    p = read_problem(NIST / "MGH17.dat")
    assert p.name == "MGH17" and p.n_parameters == 5 and p.n_observations == 33 == p.y.size
    np.testing.assert_array_equal(p.starts[0], [50, 150, -100, 1, 2])
    np.testing.assert_array_equal(p.starts[1], [0.5, 1.5, -1, 0.01, 0.02])
    assert p.certified[0] == 3.7541005211e-01 and p.certified_std[4] == 8.9471996575e-04
    assert p.residual_sum_of_squares == 5.4648946975e-05 and p.degrees_of_freedom == 28
    assert p.x[0] == 0.0 and p.x[1] == 10.0 and p.y[0] == 8.44e-01
    n = read_problem(NIST / "Nelson.dat")
    assert n.x.shape == (2, 128)
    np.testing.assert_allclose(n.response, np.log(n.y))
    with pytest.raises(ipmc_opt.InputError, match="does not exist"):
        read_problem(NIST / "NoSuch.dat")


def test_reader_rejects_other_files(tmp_path):
    path = tmp_path / "x.dat"
    path.write_text("hello\n")
    with pytest.raises(ipmc_opt.InputError, match="not a NIST"):
        read_problem(path)


def test_certified_values_are_a_stationary_point_of_our_model():
    # Checks each hand-written formula: the certified residual sum of squares is reproduced.
    for p in load_problems(NIST):
        fun = model_function(p.model(), p.n_parameters, 1 if p.x.ndim == 1 else p.x.shape[0], p.y.size)
        yhat = np.array(fun(np.atleast_2d(p.x), p.certified)[0]).ravel()
        rss = float(np.sum((yhat - p.response) ** 2))
        assert rss == pytest.approx(p.residual_sum_of_squares, rel=1e-6), p.name


def _nist_cases():
    return [(p.stem, s) for p in sorted(NIST.glob("*.dat")) if p.stem in MODELS for s in (0, 1)]


@pytest.mark.parametrize("name,start", _nist_cases())
def test_nist_nine_digits_wherever_minpack_reaches_seven_and_never_a_failure_where_it_succeeds(name, start):
    # All 27 StRD problems (8 of higher difficulty) from both certified starts.
    p = read_problem(NIST / f"{name}.dat")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            ref, _ = scipy.optimize.curve_fit(p.model("numpy"), p.x, p.response, p.starts[start], method="lm")
            scipy_digits = min_lre(ref, p.certified)
        except RuntimeError:
            scipy_digits = None  # MINPACK gave up
        popt, _ = curve_fit(p.model(), p.x, p.response, p.starts[start])  # a RuntimeError here fails the test
    ours = min_lre(popt, p.certified)
    if scipy_digits is not None and scipy_digits >= 7:
        assert ours >= 9, f"{name} start {start + 1}: ours {ours:.2f} digits, scipy {scipy_digits:.2f}"
    # Stronger than the target: the exact Jacobian, the restarts and the end game give 9 digits everywhere.
    assert ours >= 9, f"{name} start {start + 1}: ours {ours:.2f} digits (scipy {scipy_digits})"


def test_restarts_reach_what_one_strategy_misses():
    # MGH10 from start 1 (Nielsen damping alone runs out of iterations; Moré's trust
    # region gets there) and BoxBOD from start 1 (the trust region runs the rate off to a
    # plateau, b2 -> inf; the heavily damped restart does not).
    from identification.least_squares import levenberg_marquardt

    for name, lost in (("MGH10", "nielsen"), ("BoxBOD", "trust-region")):
        p = read_problem(NIST / f"{name}.dat")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            popt, _, info, _, _ = curve_fit(p.model(), p.x, p.response, p.starts[0], full_output=True)
            assert min_lre(popt, p.certified) >= 9, name
            fun = model_function(p.model(), p.n_parameters, 1, p.y.size)
            X = p.x.reshape(1, -1)

            def rj(b):
                y, J = fun(X, b)
                return np.asarray(y).ravel() - p.response, np.asarray(J)

            one = levenberg_marquardt(rj, p.starts[0], strategy=lost, max_iterations=800, ftol=0, xtol=1e-15, gtol=1e-15)
        assert not (one.success and min_lre(one.x, p.certified) >= 9), f"{name}: {lost} alone already succeeds; the test lost its point"


def test_trace_cache_is_keyed_by_structure_not_identity():
    x, y = _data()
    seen = set()
    for _ in range(3):
        popt, _ = curve_fit(lambda x, a, b, c: a * ca.exp(-b * x) + c, x, y, p0=[1, 1, 0])  # a new lambda each time
        seen.add(id(model_function(lambda x, a, b, c: a * ca.exp(-b * x) + c, 3, 1, 50)))
    assert len(seen) == 1  # one trace for the three (same code, same closure)
    k = 2.0
    f1 = (lambda k: lambda x, a: a * ca.exp(-k * x))(k)
    f2 = (lambda k: lambda x, a: a * ca.exp(-k * x))(3.0)
    assert model_function(f1, 1, 1, 50) is not model_function(f2, 1, 1, 50)  # another closure value, another trace
    np.testing.assert_allclose(curve_fit(f2, x, 2.0 * np.exp(-3.0 * x), p0=[1.0])[0], [2.0], rtol=1e-12)


def test_nist_end_game_runs_to_machine_precision():
    # With the cost test off (curve_fit's default) the gradient-judged end game
    # reaches >= 9 digits everywhere; stopping on ftol=1e-10 leaves digits behind.
    p = read_problem(NIST / "MGH17.dat")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        full = min_lre(curve_fit(p.model(), p.x, p.response, p.starts[1])[0], p.certified)
        early = min_lre(curve_fit(p.model(), p.x, p.response, p.starts[1], ftol=1e-10, xtol=1e-10, gtol=1e-10)[0], p.certified)
        assert full >= 10 and early < full
        worst = min(min_lre(curve_fit(q.model(), q.x, q.response, q.starts[s])[0], q.certified)
                    for q in load_problems(NIST) for s in (0, 1))
    assert worst >= 9


def test_ipopt_stalled_at_the_optimum_counts_as_converged_and_divergence_fails():
    p = read_problem(NIST / "Gauss1.dat")
    popt, _, info, mesg, _ = curve_fit(p.model(), p.x, p.response, p.starts[0], method="ipopt", tol=1e-14, full_output=True)
    assert "Search_Direction_Becomes_Too_Small" in mesg and info["result"].success
    assert min_lre(popt, p.certified) >= 9
    # IPOPT with the Gauss-Newton Hessian diverges from Nelson's start 1; LM does not.
    n = read_problem(NIST / "Nelson.dat")
    with pytest.raises(RuntimeError, match="Optimal parameters not found"):
        curve_fit(n.model(), n.x, n.response, n.starts[0], method="ipopt")
    assert min_lre(curve_fit(n.model(), n.x, n.response, n.starts[0])[0], n.certified) >= 9


def test_numpy_replay_of_the_traced_model_matches_casadi_and_falls_back_when_it_cannot():
    from identification.curve_fit import _traced

    x = np.linspace(0.1, 3.0, 40)
    many = lambda x, a, b, c: (ca.sqrt(a * x) + ca.tanh(b * x) * ca.fmax(x, c) - ca.atan2(x, a) + ca.log1p(x) ** b  # noqa: E731
                               + ca.if_else(x > c, a, b) + ca.fabs(ca.sin(x) - c) / ca.cosh(b))
    t = _traced(many, 3, 1, x.size)
    assert t.evaluator is not None
    p = np.array([1.3, 0.7, 1.1])
    y_ref, J_ref = (np.asarray(v) for v in t.fun(x.reshape(1, -1), p))
    y, J = np.empty(x.size), np.zeros((x.size, 3))
    t.evaluator(x.reshape(1, -1), p, y, J)
    np.testing.assert_allclose(y, y_ref.ravel(), rtol=1e-14, atol=1e-15)
    np.testing.assert_allclose(J, J_ref, rtol=1e-13, atol=1e-15)
    # erf has no numpy counterpart in the table: the CasADi Function does the work, same answer.
    with_erf = lambda x, a, b: a * ca.erf(b * x)  # noqa: E731
    assert _traced(with_erf, 2, 1, x.size).evaluator is None
    popt, _ = curve_fit(with_erf, x, 2.0 * scipy.special.erf(0.8 * x), p0=[1.0, 1.0])
    np.testing.assert_allclose(popt, [2.0, 0.8], rtol=1e-10)
