"""Position control with the self-sensing estimate as feedback, against the laser, on the nonlinear strip."""

from __future__ import annotations

import numpy as np
import pytest

from ipmc_opt import InputError, IPMCModel, Parameters
from ipmc_opt.self_sensing import SelfSensingEstimator, draw_parameters, perturbed_parameters
from tuning.self_sensing import position_loop, tune_position_loop

REF = Parameters.reference()
DT = 5e-3
KP, KI = 300.0, 5000.0  # V/m, V/(m s): stable with margin on the reference strip (2000, 60000 saturates)


@pytest.fixture(scope="module")
def setup():
    model = IPMCModel()
    t = np.arange(0, 20, DT)
    square = 1.0e-3 * np.sign(np.sin(2 * np.pi * 0.1 * t)) * (t > 0.5)
    reference = np.convolve(square, np.ones(40) / 40, mode="same")  # 0.2 s ramps between +-1 mm
    return model, reference


def test_self_sensing_feedback_tracks_like_the_laser(setup):
    model, reference = setup
    laser = position_loop(model, REF, reference, DT, KP, KI, "laser", current_noise=20e-6, laser_noise=1e-6)
    est = SelfSensingEstimator.design(model.linearize(REF, 0.0), DT, current_noise=20e-6)
    self_fb = position_loop(model, REF, reference, DT, KP, KI, "self-sensing", est, current_noise=20e-6)
    wrong = perturbed_parameters(REF, {k: 0.10 for k in ("c_A", "r_c", "r_p", "j_0", "rho_s")},
                                 np.random.default_rng(5))
    est_w = SelfSensingEstimator.design(model.linearize(wrong, 0.0), DT, current_noise=20e-6)
    self_wrong = position_loop(model, REF, reference, DT, KP, KI, "self-sensing", est_w, current_noise=20e-6)
    e_laser, e_self, e_wrong = laser.tracking_error(), self_fb.tracking_error(), self_wrong.tracking_error()
    assert e_laser < 0.15  # the loop tracks (no control: error ~ 0.7 of the range)
    assert e_self < 1.1 * e_laser, f"self-sensing {e_self:.4f} vs laser {e_laser:.4f}"
    assert e_wrong < 1.25 * e_laser, f"self-sensing with 10 % electrical errors {e_wrong:.4f} vs laser {e_laser:.4f}"
    sensed = np.sqrt(np.mean((self_fb.feedback - self_fb.displacement) ** 2)) / np.ptp(reference)
    assert sensed < 0.01, f"the fed-back estimate is {100 * sensed:.2g} % of the range off the truth"
    assert np.max(np.abs(self_fb.voltage)) <= 2.0


def test_position_loop_bad_input(setup):
    model, reference = setup
    with pytest.raises(InputError, match="feedback"):
        position_loop(model, REF, reference[:10], DT, KP, KI, "strain gauge")
    with pytest.raises(InputError, match="needs an estimator"):
        position_loop(model, REF, reference[:10], DT, KP, KI, "self-sensing")
    est = SelfSensingEstimator.design(model.linearize(REF, 0.0), 2 * DT, current_noise=20e-6)
    with pytest.raises(InputError, match="designed for dt"):
        position_loop(model, REF, reference[:10], DT, KP, KI, "self-sensing", est)


# --- both loops tuned by one rule (tune_position_loop), on the example strip whose fit gives the parameter errors ---

TUNE_NOISE = {"current_noise": 20e-6, "laser_noise": 1e-6}


def _square(duration: float = 10.0) -> np.ndarray:
    t = np.arange(0, duration, DT)
    square = 1.0e-3 * np.sign(np.sin(2 * np.pi * 0.1 * t)) * (t > 0.5)
    return np.convolve(square, np.ones(40) / 40, mode="same")


@pytest.fixture(scope="module")
def tuned_laser(example_fit):
    _, truth, model = example_fit
    return tune_position_loop(model, truth, _square(), DT, "laser", max_iter=40, **TUNE_NOISE)


@pytest.mark.slow
def test_tuned_self_sensing_loop_tracks_like_the_tuned_laser_loop(example_fit, tuned_laser):
    """Both tuned by one rule from (300, 5000): the tuning improves both, and self-sensing costs < 10 %."""
    _, truth, model = example_fit
    r = _square()
    est = SelfSensingEstimator.design(model.linearize(truth, 0.0), DT, current_noise=20e-6)
    tuned = tune_position_loop(model, truth, r, DT, "self-sensing", est, max_iter=40, **TUNE_NOISE)
    untuned = position_loop(model, truth, r, DT, 300.0, 5000.0, "laser", **TUNE_NOISE)
    e_laser, e_self = tuned_laser.loop.tracking_error(), tuned.loop.tracking_error()
    assert tuned_laser.criterion < 0.5 * tuned_laser.start_criterion and tuned.criterion < 0.5 * tuned.start_criterion
    assert e_laser < 0.5 * untuned.tracking_error(), (e_laser, untuned.tracking_error())
    assert e_self < 1.1 * e_laser, f"tuned self-sensing {e_self:.4f} vs tuned laser {e_laser:.4f}"
    assert tuned.loop.sensing_error() < 0.01, tuned.loop.sensing_error()
    assert np.max(np.abs(tuned.loop.voltage)) <= 2.0


@pytest.mark.slow
def test_tuned_loops_with_covariance_drawn_estimators(example_fit, tuned_laser):
    """Estimators on draws from the example fit's covariance: retuned on one, the tuned gains run on four more."""
    fit, truth, model = example_fit
    r = _square()
    draws = draw_parameters(fit.params_, fit.free_names_, fit.covariance_, 5, random_state=3)
    ests = [SelfSensingEstimator.design(model.linearize(p, 0.0), DT, current_noise=20e-6) for p in draws]
    tuned = tune_position_loop(model, truth, r, DT, "self-sensing", ests[0], max_iter=40, **TUNE_NOISE)
    e_laser = tuned_laser.loop.tracking_error()
    assert tuned.loop.tracking_error() < 1.1 * e_laser, (tuned.loop.tracking_error(), e_laser)
    others = [position_loop(model, truth, r, DT, tuned.kp, tuned.ki, "self-sensing", e, **TUNE_NOISE) for e in ests[1:]]
    assert max(o.tracking_error() for o in others) < 1.15 * e_laser, [o.tracking_error() for o in others]
    assert max(o.sensing_error() for o in others) < 0.01, [o.sensing_error() for o in others]


def test_tuner_bad_input(setup):
    model, reference = setup
    with pytest.raises(InputError, match="kp"):
        tune_position_loop(model, REF, reference[:10], DT, kp=-1.0)
    with pytest.raises(InputError, match="max_iter"):
        tune_position_loop(model, REF, reference[:10], DT, max_iter=1)


def test_position_loop_random_state_and_the_old_rng_name(setup):
    model, reference = setup
    a = position_loop(model, REF, reference[:50], DT, KP, KI, "laser", laser_noise=1e-6, random_state=4)
    with pytest.warns(DeprecationWarning, match="random_state"):
        b = position_loop(model, REF, reference[:50], DT, KP, KI, "laser", laser_noise=1e-6, rng=np.random.default_rng(4))
    assert np.array_equal(a.feedback, b.feedback)
    c = position_loop(model, REF, reference[:50], DT, KP, KI, "laser", laser_noise=1e-6, random_state=5)
    assert not np.array_equal(a.feedback, c.feedback)
    with pytest.raises(InputError, match="random_state"):
        position_loop(model, REF, reference[:10], DT, KP, KI, random_state=-1)
