"""Position control with the self-sensing estimate as feedback, against the laser, on the nonlinear strip."""

from __future__ import annotations

import numpy as np
import pytest

from ipmc_opt import InputError, IPMCModel, Parameters
from ipmc_opt.self_sensing import SelfSensingEstimator, perturbed_parameters
from tuning.self_sensing import position_loop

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
