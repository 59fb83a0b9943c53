"""Self-sensing actuation: the deflection estimated from drive voltage and current, against the laser truth.

Truth is the nonlinear actuation simulator (large deflection, faradaic branch);
the estimator is the Kalman filter on the model linearised at 0 V. The
baseline it must beat is the best estimate without the current: the same
linear model driven open loop by the commanded voltage.
"""

from __future__ import annotations

import numpy as np
import pytest

from ipmc_opt import InputError, IPMCModel, Parameters
from ipmc_opt.self_sensing import (SelfSensingEstimator, draw_parameters, estimation_error, perturbed_parameters,
                                  pink_multisine)

REF = Parameters.reference()
DT = 5e-3
#: RMS current noise of a transimpedance front end at 200 Hz [A] (about 0.1 % of the peak current at 1 V).
NOISE = 20e-6


@pytest.fixture(scope="module")
def model() -> IPMCModel:
    return IPMCModel()


def _drive(duration: float, peak: float, seed: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Band-limited random multisine (0.05-2 Hz, pink) scaled to +-peak [V]."""
    t = np.arange(0, duration, DT)
    return t, pink_multisine(t, peak, random_state=seed)


def _rel_rms(estimate: np.ndarray, truth: np.ndarray) -> float:
    return float(np.sqrt(np.mean((estimate - truth) ** 2)) / np.ptp(truth))


def test_noise_free_linear_regime_recovers_a_wrong_drive(model):
    """At 0.1 V with the exact model the estimate is exact, even when the amplifier's gain is 5 % off."""
    t, V = _drive(20.0, 0.1)
    est = SelfSensingEstimator.design(model.linearize(REF, 0.0), DT, current_noise=1e-7)
    for gain in (1.0, 1.05):
        truth = model.simulate(t, gain * V, REF)
        err = _rel_rms(est.estimate(V, truth.current), truth.displacement)
        baseline = _rel_rms(est.predict_open_loop(V), truth.displacement)
        assert err < 2e-4, f"gain {gain}: estimate off by {err:.2e} of the range"
        if gain != 1.0:
            assert baseline > 5e-3  # the voltage alone cannot know the amplifier is off


def test_realistic_noise_and_drive_error_beat_the_open_loop_model(model):
    """1 V drive, 20 uA current noise, amplifier 5 % high with a 20 mV offset: RMS error < half the baseline's."""
    t, V = _drive(40.0, 1.0)
    rng = np.random.default_rng(2)
    truth = model.simulate(t, 1.05 * V + 0.02, REF)
    current = truth.current + rng.normal(0.0, NOISE, t.size)
    est = SelfSensingEstimator.design(model.linearize(REF, 0.0), DT, current_noise=NOISE)
    err = _rel_rms(est.estimate(V, current), truth.displacement)
    baseline = _rel_rms(est.predict_open_loop(V), truth.displacement)
    assert err < 0.01 and err < 0.5 * baseline, f"estimate {err:.4f}, open loop {baseline:.4f} of the range"


def test_electrical_parameter_errors_and_no_drift_on_a_long_record(model):
    """Electrical parameters drawn 10 % off: better than the open-loop model, and no drift over 160 s."""
    t, V = _drive(160.0, 1.0, seed=4)
    rng = np.random.default_rng(3)
    truth = model.simulate(t, V, REF)
    current = truth.current + rng.normal(0.0, NOISE, t.size)
    wrong = perturbed_parameters(REF, {k: 0.10 for k in ("c_A", "r_c", "r_p", "j_0", "rho_s")},
                                 np.random.default_rng(5))
    est = SelfSensingEstimator.design(model.linearize(wrong, 0.0), DT, current_noise=NOISE)
    y = est.estimate(V, current)
    err = _rel_rms(y, truth.displacement)
    baseline = _rel_rms(est.predict_open_loop(V), truth.displacement)
    assert err < baseline, f"estimate {err:.4f}, open loop {baseline:.4f}"
    q = t.size // 4
    first, last = (np.sqrt(np.mean((y[s] - truth.displacement[s]) ** 2)) for s in (slice(0, q), slice(-q, None)))
    assert last < 2.0 * first + 1e-3 * np.ptp(truth.displacement), f"drift: {first:.3g} m -> {last:.3g} m"


def test_estimator_bad_input(model):
    est = SelfSensingEstimator.design(model.linearize(REF, 0.0), DT, current_noise=NOISE)
    with pytest.raises(InputError, match="one length"):
        est.estimate(np.zeros(5), np.zeros(4))
    with pytest.raises(InputError, match="finite"):
        est.estimate(np.zeros(3), [0.0, np.nan, 0.0])
    with pytest.raises(InputError, match="current_noise"):
        SelfSensingEstimator.design(model.linearize(REF, 0.0), DT, current_noise=0.0)


# --- parameter errors of an identification: the shipped example set fitted, draws from its covariance ---

def test_draws_follow_the_covariance_in_the_fit_coordinates():
    """Log parameters are drawn in log, beta linearly; the sample covariance of z matches the given one."""
    names = ["alpha_0", "E", "beta"]
    sd = np.array([0.012, 0.012, 0.004])
    corr = np.array([[1.0, 0.999, 0.0], [0.999, 1.0, 0.0], [0.0, 0.0, 1.0]])
    cov = corr * np.outer(sd, sd)
    draws = draw_parameters(REF, names, cov, 4000, random_state=7)
    z = np.array([[np.log(p["alpha_0"]), np.log(p["E"]), p["beta"]] for p in draws])
    assert np.allclose(z.mean(axis=0), [np.log(REF["alpha_0"]), np.log(REF["E"]), REF["beta"]], atol=4 * sd / np.sqrt(4000))
    assert np.allclose(np.cov(z.T), cov, rtol=0.1, atol=0.1 * sd.min() ** 2)
    ratio = np.array([p["alpha_0"] / p["E"] for p in draws])
    assert np.std(ratio) / np.mean(ratio) < 0.1 * sd[0]  # the correlated pair's ratio is far better known
    assert all(p["rho_s"] == REF["rho_s"] for p in draws[:5])  # names not drawn are kept
    assert draw_parameters(REF, names, cov, 3, random_state=7)[2]["E"] == draws[2]["E"]  # reproducible
    with pytest.raises(InputError, match="unknown parameter"):
        draw_parameters(REF, ["alpha"], [[1.0]], 2)
    with pytest.raises(InputError, match="shape"):
        draw_parameters(REF, names, np.eye(2), 2)
    with pytest.raises(InputError, match="semi-definite"):
        draw_parameters(REF, ["E"], [[-1.0]], 2)


def test_estimation_error_windows():
    truth = np.linspace(0.0, 1e-3, 1000)
    est = truth + np.r_[np.zeros(900), np.full(100, 1e-5)]
    e = estimation_error(est, truth)
    assert e["first"] == 0.0 and abs(e["last"] - 0.01) < 1e-12 and abs(e["rms"] - 0.01 * np.sqrt(0.1)) < 1e-12
    with pytest.raises(InputError, match="constant"):
        estimation_error(np.zeros(4), np.zeros(4))


def _drawn_study(model, truth_params, fitted, names, cov, t, V_true, V_cmd, k, seed=2):
    truth = model.simulate(t, V_true, truth_params)
    current = truth.current + np.random.default_rng(seed).normal(0.0, NOISE, t.size)
    est_err, open_err = [], []
    for p in draw_parameters(fitted, names, cov, k, random_state=11):
        est = SelfSensingEstimator.design(model.linearize(p, 0.0), DT, current_noise=NOISE)
        est_err.append(estimation_error(est.estimate(V_cmd, current), truth.displacement))
        open_err.append(estimation_error(est.predict_open_loop(V_cmd), truth.displacement))
    return est_err, open_err


@pytest.mark.slow
def test_covariance_drawn_parameters_of_the_example_fit(example_fit):
    """Estimators built on 8 draws from the example fit's covariance, 120 s of +-1 V on the true strip.

    The identification is so precise (alpha_0/E, c_A to 0.1 %) that the open-loop model is better
    than the filter (0.03 % against 0.2 % of the range): the filter's floor is its linearisation at
    0 V. What the current buys is the amplifier: 5 % high with 20 mV offset, only self-sensing
    stays at 0.2 %. Independent draws with the same standard errors overstate the error.
    """
    fit, truth, model = example_fit
    names, cov = fit.free_names_, fit.covariance_
    t, V = _drive(120.0, 1.0, seed=4)
    est, open_loop = _drawn_study(model, truth, fit.params_, names, cov, t, V, V, 8)
    e = np.array([d["rms"] for d in est])
    o = np.array([d["rms"] for d in open_loop])
    assert np.median(e) < 0.004 and np.percentile(e, 90) < 0.005, e
    assert np.percentile(o, 90) < np.median(e), (o, e)  # an honest finding, see the docstring
    est_a, open_a = _drawn_study(model, truth, fit.params_, names, cov, t, 1.05 * V + 0.02, V, 8)
    ea = np.array([d["rms"] for d in est_a])
    oa = np.array([d["rms"] for d in open_a])
    assert np.percentile(ea, 90) < 0.005 and np.percentile(ea, 90) < 0.5 * np.median(oa), (ea, oa)
    sd = np.sqrt(np.diag(cov))
    est_i, _ = _drawn_study(model, truth, fit.params_, names, np.diag(sd**2), t, V, V, 8)
    ei = np.array([d["rms"] for d in est_i])
    assert np.percentile(ei, 90) > 1.5 * np.percentile(e, 90), (ei, e)


@pytest.mark.slow
def test_no_drift_over_600_s_with_the_fitted_parameters(example_fit):
    """600 s of +-1 V: the error of the last 10 % equals that of the first within 10 %; no correction needed."""
    fit, truth, model = example_fit
    t, V = _drive(600.0, 1.0, seed=4)
    (e,), _ = _drawn_study(model, truth, fit.params_, fit.free_names_, fit.covariance_, t, V, V, 1)
    assert e["rms"] < 0.004, e
    assert e["last"] < 1.1 * e["first"] + 1e-4, e


@pytest.mark.slow
def test_nonlinear_prediction_removes_the_linear_floor(example_fit):
    """The same gain with the strip's own step as prediction, on 3 covariance draws of the example fit, 60 s.

    Against the linear filter (its floor is the linearisation at 0 V) and the best estimate without
    the current, the nonlinear strip with the drawn parameters driven open loop by the command.
    """
    fit, truth_params, model = example_fit
    t, V = _drive(60.0, 1.0, seed=4)
    draws = draw_parameters(fit.params_, fit.free_names_, fit.covariance_, 3, random_state=11)
    noise = np.random.default_rng(2).normal(0.0, NOISE, t.size)
    for V_strip, label in ((V, "drive as commanded"), (1.05 * V + 0.02, "amplifier 5 % high, 20 mV offset")):
        truth = model.simulate(t, V_strip, truth_params)
        nl, lin, open_nl = [], [], []
        for p in draws:
            est = SelfSensingEstimator.design(model.linearize(p, 0.0), DT, current_noise=NOISE)
            nl.append(_rel_rms(est.estimate_nonlinear(model, p, V, truth.current + noise), truth.displacement))
            lin.append(_rel_rms(est.estimate(V, truth.current + noise), truth.displacement))
            open_nl.append(_rel_rms(model.simulate(t, V, p).displacement, truth.displacement))
        assert max(nl) < 0.001 and np.median(nl) < 0.5 * np.median(lin), (label, nl, lin)
        assert all(a < b for a, b in zip(nl, lin)), (label, nl, lin)
        if V_strip is not V:
            assert max(nl) < 0.1 * min(open_nl), (label, nl, open_nl)


def test_nonlinear_estimate_checks_its_model(model):
    est = SelfSensingEstimator.design(model.linearize(REF, 0.0), DT, current_noise=NOISE)
    with pytest.raises(InputError, match="states"):
        est.estimate_nonlinear(IPMCModel(n_segments=8), REF, np.zeros(3), np.zeros(3))
    with pytest.raises(InputError, match="one length"):
        est.estimate_nonlinear(model, REF, np.zeros(3), np.zeros(2))
    t, V = _drive(2.0, 0.1)
    truth = model.simulate(t, V, REF)
    y = est.estimate_nonlinear(model, REF, V, truth.current)
    assert _rel_rms(y, truth.displacement) < 1e-4  # noise-free, exact model: the filter adds nothing
