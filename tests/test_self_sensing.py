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
from ipmc_opt.self_sensing import SelfSensingEstimator, perturbed_parameters

REF = Parameters.reference()
DT = 5e-3
#: RMS current noise of a transimpedance front end at 200 Hz [A] (about 0.1 % of the peak current at 1 V).
NOISE = 20e-6


@pytest.fixture(scope="module")
def model() -> IPMCModel:
    return IPMCModel()


def _drive(duration: float, peak: float, seed: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Band-limited random multisine (0.05-2 Hz, pink) scaled to +-peak [V]."""
    rng = np.random.default_rng(seed)
    t = np.arange(0, duration, DT)
    f = np.arange(1, 40) * 0.05
    v = sum(np.sin(2 * np.pi * fk * t + rng.uniform(0, 2 * np.pi)) / np.sqrt(fk) for fk in f)
    return t, peak * v / np.max(np.abs(v))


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
