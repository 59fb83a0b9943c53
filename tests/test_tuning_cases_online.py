"""Online IFT on periodic references (tuning.online) and drift tracking on the pump rig."""

import numpy as np
import pytest

from ipmc_opt import InputError
from tuning import PI, PID2DOF, DiscretePlant
from tuning.criterion import criterion
from tuning.online import OnlineIFT

N = 100  # samples per period
R = np.sin(2 * np.pi * np.arange(N) / N) + 0.3 * np.sin(6 * np.pi * np.arange(N) / N)
TD = ([0.4], [1.0, -0.6])


def _plant(noise=0.0):
    return DiscretePlant([0.5], [1.0, -0.5], dt=1.0, noise_std=noise, random_state=0)


def _periodic_J(rho, yd, periods=8):
    """Criterion of the periodic steady state (last of several periods from rest)."""
    plant = _plant()
    r = np.tile(R, periods)
    e = plant.run(r, PI(*rho, dt=1.0))
    return criterion(e.y[-N:], e.u[-N:], yd)


def _central_difference(f, rho):
    fd = np.zeros(rho.size)
    for i in range(rho.size):
        d = np.zeros(rho.size)
        d[i] = h = 1e-6 * max(abs(rho[i]), 1.0)
        fd[i] = (f(rho + d) - f(rho - d)) / (2 * h)
    return fd


def test_online_gradient_equals_the_periodic_gradient_on_an_lti_loop():
    rho = np.array([0.2, 0.1])
    tuner = OnlineIFT(_plant(), PI(*rho, dt=1.0), R, reference_model=TD, warmup_periods=0, settle_periods=2,
                      backtracking=False).fit(1)
    est = tuner.history_[0].gradient
    yd = tuner.y_desired
    fd = _central_difference(lambda x: _periodic_J(x, yd), rho)
    assert np.max(np.abs(est - fd)) / np.max(np.abs(fd)) < 1e-6
    # S^2 A B^3 S^2 C, then one final period.
    assert tuner.periods_ == 3 + 3 * 2 + 1
    assert tuner.normal_periods_ == [0, 1, 2, 6, 7, 8, 9]


def _periodic_J2(rho, yd, periods=10):
    plant = _plant()
    kp, ki, kd, b, c = rho
    e = plant.run(np.tile(R, periods), PID2DOF(kp, ki, kd, b=b, c=c, dt=1.0, tf=2.0))
    return criterion(e.y[-N:], e.u[-N:], yd, weight_u=0.01)


def test_online_2dof_gradient_equals_the_periodic_gradient_on_an_lti_loop():
    # Feedback and set-point part together: B runs y_A as reference, C repeats r.
    rho = np.array([0.2, 0.1, 0.05, 0.6, 0.3])
    tuner = OnlineIFT(_plant(), PID2DOF(*rho[:3], b=rho[3], c=rho[4], dt=1.0, tf=2.0), R, reference_model=TD, weight_u=0.01,
                      warmup_periods=0, settle_periods=3, backtracking=False).fit(1)
    est = tuner.history_[0].gradient
    yd = tuner.y_desired
    fd = _central_difference(lambda x: _periodic_J2(x, yd), rho)
    assert np.all(np.abs(fd) > 1e-6)
    assert np.max(np.abs(est - fd)) / np.max(np.abs(fd)) < 1e-6


def test_online_2dof_ift_lowers_the_criterion_under_noise():
    tuner = OnlineIFT(_plant(noise=0.01), PID2DOF(0.2, 0.1, 0.0, b=1.0, c=0.0, dt=1.0, tf=2.0), R,
                      reference_model=TD, step_size=1.0, trust_region=1.0, random_state=2).fit(8)
    assert tuner.criterion_ < 0.2 * tuner.initial_criterion_
    b, c = tuner.controller_.parameters[3:]
    assert (b, c) != (1.0, 0.0)   # the set-point part was retuned too


def test_online_ift_lowers_the_criterion_on_an_lti_loop():
    tuner = OnlineIFT(_plant(noise=0.01), PI(0.2, 0.1, dt=1.0), R, reference_model=TD, step_size=1.0,
                      trust_region=1.0, random_state=2).fit(6)
    assert tuner.criterion_ < 0.2 * tuner.initial_criterion_
    assert len(tuner.history_) == 6 and tuner.periods_ == 1 + 18 + 1
    assert "online IFT" in str(tuner)
    d = tuner.to_dict()
    assert set(d) >= {"initial_criterion", "final_criterion", "periods", "controller", "history"}


def test_online_ift_tracks_a_drying_strip():
    from tuning.cases.pump import drift_tracking

    res = drift_tracking(random_state=0, max_iter=5)
    # The frozen gains lose tracking as alpha_0 and c_A fall by 40 %; online IFT keeps up by raising the gains.
    assert res["J_end_online"] < res["J_end_frozen"] / 3
    assert res["gains_end_online"]["ki"] > 1.2 * res["gains_start"]["ki"]


def test_online_bad_input():
    # Validation happens in fit() (the constructor only stores its arguments).
    with pytest.raises(InputError, match="tuning controller"):
        OnlineIFT(_plant(), object(), R).fit(1)
    with pytest.raises(InputError, match="trust_region"):
        OnlineIFT(_plant(), PI(0.2, 0.1, dt=1.0), R, trust_region=0).fit(1)
    with pytest.raises(InputError, match="sampling periods"):
        OnlineIFT(_plant(), PI(0.2, 0.1, dt=0.5), R).fit(1)
    with pytest.raises(InputError, match="updates"):
        OnlineIFT(_plant(), PI(0.2, 0.1, dt=1.0), R).fit(-1)
    with pytest.raises(InputError, match="bounds"):
        OnlineIFT(_plant(), PI(0.2, 0.1, dt=1.0), R, bounds={"kp": (0.5, 1.0)}).fit(1)
    with pytest.raises(InputError, match="not stable"):
        OnlineIFT(_plant(), PI(0.2, 0.1, dt=1.0), R, reference_model=([0.1], [1.0, -1.1])).fit(1)


def test_online_gradient_is_unbiased_with_noise():
    rho = np.array([0.2, 0.1])
    ref = OnlineIFT(_plant(), PI(*rho, dt=1.0), R, reference_model=TD, warmup_periods=0, settle_periods=2,
                    backtracking=False).fit(1).history_[0].gradient
    est = np.array([OnlineIFT(_plant(noise=0.05), PI(*rho, dt=1.0), R, reference_model=TD, warmup_periods=0,
                              settle_periods=2, backtracking=False, random_state=s).fit(1).history_[0].gradient
                    for s in range(60)])
    # IFT is unbiased for the gradient of E[J] = J_noise-free + sigma^2/2 sum_k s_k^2,
    # s the impulse response of the sensitivity S = 1/(1 + C G) (white output noise).
    def s2(r):
        imp = np.zeros(400)
        imp[0] = 1.0
        plant = DiscretePlant([0.5], [1.0, -0.5], dt=1.0, disturbance=imp)
        return float(np.sum(plant.run(np.zeros(400), PI(*r, dt=1.0)).y ** 2))

    noise_grad = np.array([(s2(rho + h) - s2(rho - h)) / 2e-6 for h in np.eye(2) * 1e-6])
    target = ref + 0.05**2 / 2 * noise_grad
    mean, sem = est.mean(axis=0), est.std(axis=0, ddof=1) / np.sqrt(len(est))
    assert np.all(np.abs(mean - target) < 4 * sem)
    assert np.all(sem > 0)
