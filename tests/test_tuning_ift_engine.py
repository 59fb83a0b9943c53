"""The IFT engine: input-injection gradients, damped steps, noise, stall detection, the public hard cases.

The optima are computed here with scipy on the noise-free (or expected) criterion, never hard-coded.
"""

import json

import numpy as np
import pytest
from scipy import optimize, signal

from ipmc_opt import InputError
from tuning import PI, PID, PID2DOF, DiscretePlant, IFTTuner, LinearController, OnlineIFT, closed_loop
from tuning.controllers import q_add, q_filter, q_from_z, q_mul
from tuning.criterion import criterion_gradient
from tuning.ift import injection_plan, injection_sensitivities, minimum_phase_twin

LTI = DiscretePlant([0.05, 0.04], [1.0, -1.6, 0.7, 0.0], dt=1.0)

# ---- the ECC'95 flexible transmission (Landau et al. 1995), Ts = 0.05 s ---------------------------
FLEX = {"100": ([0.06408, 0.10407], [1.0, -2.09679, 2.31962, -1.93353, 0.87129]),
        "50": ([0.10276, 0.18123], [1.0, -1.99185, 2.20265, -1.84083, 0.89413])}
A_REF = np.exp(-0.5)
FLEX_MODEL = ([(1 - A_REF) ** 2], np.convolve([1.0, 0.0], np.convolve([1.0, -A_REF], [1.0, -A_REF])))
FLEX_START = LinearController([0.02, 0, 0, 0, 0, 0], [1.0, -1.0, 0, 0, 0, 0], dt=0.05)
R200 = np.ones(200)


def _flex_residual(load):
    """Noise-free y - y_d of the flexible-transmission loop as a function of theta (transfer functions)."""
    b, a = q_from_z(*FLEX[load])
    yd = q_filter(*q_from_z(*FLEX_MODEL), R200)

    def res(theta):
        num = q_mul(b, theta)
        den = q_add(q_mul(a, [1.0, -1.0]), num)
        return signal.lfilter(num, den, R200) - yd
    return res


def _flex_optimum(load):
    res = _flex_residual(load)
    sol = optimize.least_squares(res, FLEX_START.parameters, xtol=1e-15, ftol=1e-15, gtol=1e-15)
    return 0.5 * float(np.mean(sol.fun ** 2)), res


def _exact(plant, ctrl, r, y_d, weight_u=0.0, free=None):
    res = closed_loop(plant, ctrl, r.size).simulate(ctrl.parameters, r, sensitivities=True)
    idx = slice(None) if free is None else free
    return criterion_gradient(res.y, res.u, y_d, res.dy[:, idx], res.du[:, idx], weight_u)


def _run(plant):
    return lambda ref, c, kind: plant.run(ref, c, experiment=kind)


@pytest.mark.parametrize("ctrl, free", [
    (PI(0.8, 0.15, dt=1.0), None),
    (PID(0.8, 0.15, 0.4, dt=1.0, tf=0.5), None),
    (PID2DOF(0.8, 0.15, 0.4, b=0.7, c=0.3, dt=1.0, tf=0.5), None),
    (PID2DOF(0.8, 0.15, 0.4, b=0.7, c=0.3, dt=1.0, tf=0.5), [3, 4]),
    (LinearController([0.9, -0.75], [1.0, -1.0], dt=1.0), None),
    # a non-minimum-phase controller (zeros of modulus 1.41): the (1/C) route cannot differentiate it
    (LinearController([0.1, -0.05, 0.2], [1.0, -1.0, 0.0], dt=1.0), None),
])
def test_injection_gradient_equals_the_exact_ad_gradient(ctrl, free):
    r = np.ones(120)
    r[60:] = 0.0
    y_d = q_filter(*q_from_z([0.1], [1.0, -0.9]), r)
    assert LTI.is_closed_loop_stable(ctrl)
    e1 = LTI.run(r, ctrl)
    dy, du, exps = injection_sensitivities(_run(LTI), ctrl, r, e1, free)
    est = criterion_gradient(e1.y, e1.u, y_d, dy, du, 0.01)
    exact = _exact(LTI, ctrl, r, y_d, 0.01, free)
    assert np.allclose(est.gradient, exact.gradient, rtol=1e-9, atol=1e-14 * np.max(np.abs(exact.gradient)))
    assert np.allclose(est.gauss_newton, exact.gauss_newton, rtol=1e-9,
                       atol=1e-13 * np.max(np.abs(exact.gauss_newton)))
    # one injection experiment for 1-DOF and for the set-point weights alone, two for a full 2-DOF
    assert len(exps) == (2 if ctrl.two_dof and free is None else 1)


def test_injection_gradient_for_disturbance_rejection_needs_one_experiment():
    d = np.zeros(100)
    d[10:] = 1.0
    plant = DiscretePlant([0.05, 0.04], [1.0, -1.6, 0.7, 0.0], dt=1.0, disturbance=d)
    ctrl = PID2DOF(0.8, 0.15, 0.4, b=0.7, c=0.3, dt=1.0, tf=0.5)
    r = np.zeros(100)
    e1 = plant.run(r, ctrl)
    dy, du, exps = injection_sensitivities(_run(plant), ctrl, r, e1, [0, 1, 2])
    res = closed_loop(plant, ctrl, r.size).simulate(ctrl.parameters, r, v=d, sensitivities=True)
    exact = criterion_gradient(res.y, res.u, None, res.dy[:, :3], res.du[:, :3], 0.01)
    est = criterion_gradient(e1.y, e1.u, None, dy, du, 0.01)
    assert len(exps) == 1
    assert np.allclose(est.gradient, exact.gradient, rtol=1e-9)


def test_minimum_phase_twin_keeps_the_magnitude_and_moves_the_zeros_inside():
    p = np.array([0.0, 0.2, -0.3, 0.05])  # delay, zeros at 1.31 and 0.19
    m = minimum_phase_twin(p)
    w = np.linspace(0, np.pi, 50)
    _, h_p = signal.freqz(p, 1, worN=w)
    _, h_m = signal.freqz(m, 1, worN=w)
    assert np.allclose(np.abs(h_p), np.abs(h_m), rtol=1e-10)
    assert np.all(np.abs(np.roots(m)) < 1.0)
    assert injection_plan(PI(0.2, -0.1, dt=1.0), None, np.ones(5)) is not None


def test_flexible_transmission_noise_free_reaches_the_optimum():
    for load in ("100", "50"):
        j_star, res = _flex_optimum(load)
        plant = DiscretePlant(*FLEX[load], dt=0.05)
        t = IFTTuner(plant, FLEX_START, R200, reference_model=FLEX_MODEL).fit(20)
        j = 0.5 * float(np.mean(res(t.controller_.parameters) ** 2))
        assert j <= 1.01 * j_star, (load, j / j_star)
        assert t.status_ in ("converged", "max_iterations")
        assert t.gradient_experiment_ == "injection"
        # every experiment counted, and the tuner's count is the plant's own
        assert t.experiments_ == plant.experiments == sum(h.experiments_used for h in t.history_)
    # the 100 % optimum is the one the literature quotes (about 6.09e-6)
    assert _flex_optimum("100")[0] == pytest.approx(6.09e-6, rel=0.01)


@pytest.mark.slow
@pytest.mark.parametrize("load", ["100", "50"])
def test_flexible_transmission_with_noise(load):
    j_star, res = _flex_optimum(load)
    ratios = []
    for seed in range(5):
        plant = DiscretePlant(*FLEX[load], dt=0.05, noise_std=0.001)
        t = IFTTuner(plant, FLEX_START, R200, reference_model=FLEX_MODEL, random_state=seed).fit(20)
        ratios.append(0.5 * float(np.mean(res(t.controller_.parameters) ** 2)) / j_star)
        assert any("noisy" in h.flags for h in t.history_)  # the noise was detected near the optimum
    assert np.median(ratios) <= 1.05, ratios


def _noisy_pi_minimiser(sigma, n):
    """Minimiser of the expected criterion E J = J_det + sigma^2/(2N) sum_t sum_{i<=t} s_i^2 (S: sensitivity)."""
    r = np.ones(n)
    yd = q_filter(*q_from_z([0.2], [1.0, -0.8]), r)
    b, a = np.array([0.0, 1.0]), np.array([1.0, -0.9])

    def res(th):
        kp, ki = th
        num = q_mul(b, [kp + ki, -kp])
        den = q_add(q_mul(a, [1.0, -1.0]), num)
        s = signal.lfilter(q_mul(a, [1.0, -1.0]), den, np.r_[1.0, np.zeros(n - 1)])
        return np.r_[signal.lfilter(num, den, r) - yd, sigma * np.sqrt(np.cumsum(s ** 2))]
    return optimize.least_squares(res, [0.18, 0.02], xtol=1e-14, ftol=1e-14).x


@pytest.mark.slow
@pytest.mark.parametrize("step_size", [0.5, 1.0])
def test_noisy_pi_reaches_the_expected_criterion_minimiser(step_size):
    theta = _noisy_pi_minimiser(0.05, 100)
    assert theta == pytest.approx([0.1771, 0.01987], rel=2e-3)
    hits = 0
    for seed in range(10):
        plant = DiscretePlant([1.0], [1.0, -0.9], dt=1.0, noise_std=0.05)
        t = IFTTuner(plant, PI(0.1, 0.01, dt=1.0), np.ones(100), reference_model=([0.2], [1.0, -0.8]),
                     step_size=step_size, random_state=seed).fit(30)
        hits += bool(np.all(np.abs(t.controller_.parameters / theta - 1) < 0.05))
        # gamma follows the stochastic-approximation sequence, never collapses to ~0
        assert min(h.gamma for h in t.history_) >= 1e-3 * step_size
    assert hits >= 9


class _DriftingPlant(DiscretePlant):
    """Every experiment adds a larger output offset: each new controller looks worse than the last."""

    def run(self, reference, controller, rng=None, experiment="normal", initial_state=None):
        e = super().run(reference, controller, rng=rng, experiment=experiment)
        if experiment == "normal":
            e.y = e.y + 0.05 * self.experiments
        return e


def test_stall_is_detected_reported_and_warned():
    plant = _DriftingPlant([1.0], [1.0, -0.9], dt=1.0)
    t = IFTTuner(plant, PI(0.1, 0.01, dt=1.0), np.ones(100), reference_model=([0.2], [1.0, -0.8]), patience=3)
    with pytest.warns(UserWarning, match="stalled"):
        t.fit(20)
    assert t.status_ == "stalled" and "rose after every step" in t.status_message_
    assert len(t.history_) < 21  # it stopped early instead of spending all iterations
    assert "stalled" in t.history_[-1].flags
    d = json.loads(t.to_json())
    assert d["status"] == "stalled" and d["status_message"]
    # the controller returned is the last accepted one, with its measured criterion
    assert t.criterion_ == pytest.approx(t.history_[0].criterion)


def test_rejected_proposals_cost_no_experiment_and_damping_turns_the_step():
    plant = DiscretePlant([1.0], [1.0, -0.9], dt=1.0)
    t = IFTTuner(plant, PI(0.1, 0.01, dt=1.0), np.ones(100), reference_model=([0.2], [1.0, -0.8]),
                 step_size=30.0).fit(4)
    h0 = t.history_[0]
    assert "rejected_unstable" in h0.flags and h0.experiments_used == 2 and h0.damping > 0
    assert t.experiments_ == plant.experiments
    assert all(plant.is_closed_loop_stable(PI(*h.parameters, dt=1.0)) for h in t.history_)


def test_the_issue_stall_case_no_longer_stalls_on_the_reference_route_either():
    # The (1/C) route still needs minimum-phase controllers; the damped step finds admissible ones.
    j_star, res = _flex_optimum("100")
    t = IFTTuner(DiscretePlant(*FLEX["100"], dt=0.05), FLEX_START, R200, reference_model=FLEX_MODEL,
                 gradient_experiment="reference").fit(20)
    assert t.gradient_experiment_ == "reference"
    assert all(LinearController(h.parameters, [1.0, -1.0, 0, 0, 0, 0], dt=0.05).is_minimum_phase()
               for h in t.history_)
    j = 0.5 * float(np.mean(res(t.controller_.parameters) ** 2))
    assert j < 0.5 * t.initial_criterion_


@pytest.mark.parametrize("kwargs, match", [
    ({"reference_model": ([0.2], [1.0, -1.2])}, "not stable"),
    ({"reference_model": ([0.2], [1.0, -1.0])}, "not stable"),
    ({"reference": np.ones(50) * (1 + 1j)}, "complex"),
    ({"reference_model": ([0.2 + 0.1j], [1.0, -0.8])}, "complex"),
    ({"step_size": 1 + 0j}, "complex"),
    ({"bounds": {"kp": (0.0, 1.0 + 2j)}}, "complex"),
    ({"reference": np.full(50, 1e200)}, "overflows"),
    ({"random_state": -1}, "random_state"),
    ({"random_state": 1.5}, "random_state"),
    ({"patience": 0}, "patience"),
    ({"gradient_experiment": "magic"}, "gradient_experiment"),
])
def test_tuner_input_checks(kwargs, match):
    plant = DiscretePlant([1.0], [1.0, -0.9], dt=1.0)
    args = dict(reference=np.ones(50), reference_model=([0.2], [1.0, -0.8]))
    args.update(kwargs)
    t = IFTTuner(plant, PI(0.1, 0.01, dt=1.0), **args)  # the constructor only stores
    with pytest.raises(InputError, match=match):
        t.fit(1)


def test_random_state_and_deprecated_aliases():
    plant = DiscretePlant([1.0], [1.0, -0.9], dt=1.0, noise_std=0.01)
    args = (PI(0.1, 0.01, dt=1.0), np.ones(50))
    kw = dict(reference_model=([0.2], [1.0, -0.8]))
    a = IFTTuner(plant, *args, random_state=3, **kw).fit(2).controller_.parameters
    b = IFTTuner(plant, *args, random_state=np.random.default_rng(3), **kw).fit(2).controller_.parameters
    with pytest.warns(DeprecationWarning, match="random_state"):
        c = IFTTuner(plant, *args, seed=3, **kw).fit(2).controller_.parameters
    assert np.array_equal(a, b) and np.array_equal(a, c)
    with pytest.raises(InputError, match="only random_state"):
        IFTTuner(plant, *args, random_state=1, seed=2, **kw).fit(1)
    with pytest.warns(DeprecationWarning):
        on = OnlineIFT(DiscretePlant([0.5], [1.0, -0.5], dt=1.0), PI(0.2, 0.1, dt=1.0), np.ones(20), seed=1).fit(1)
    assert on.to_dict()["status"] == "max_iterations"
    b2 = OnlineIFT(DiscretePlant([0.5], [1.0, -0.5], dt=1.0), PI(0.2, 0.1, dt=1.0), np.ones(20), random_state=1).fit(1)
    assert np.array_equal(on.controller_.parameters, b2.controller_.parameters)


def test_noise_level_from_repeated_experiments():
    # y = T r + S v: the repeat estimate measures the noise as it reaches y, std(S v) = sigma ||s||_2.
    sigma = 0.05
    plant = DiscretePlant([1.0], [1.0, -0.9], dt=1.0, noise_std=sigma)
    ctrl = PI(0.1, 0.01, dt=1.0)
    b, a = q_from_z([1.0], [1.0, -0.9])
    num = q_mul(b, ctrl.numerators_q()[1])
    den = q_add(q_mul(a, [1.0, -1.0]), num)
    s = signal.lfilter(q_mul(a, [1.0, -1.0]), den, np.r_[1.0, np.zeros(399)])
    expected = sigma * np.sqrt(np.sum(s ** 2))
    levels = []
    for seed in range(5):
        t = IFTTuner(plant, ctrl, np.ones(400), reference_model=([0.2], [1.0, -0.8]), noise_estimate="repeat",
                     random_state=seed).fit(1)
        levels.append(t.noise_level_)
    assert np.median(levels) == pytest.approx(expected, rel=0.1)
    d = IFTTuner(plant, ctrl, np.ones(400), reference_model=([0.2], [1.0, -0.8]), random_state=0).fit(1)
    assert d.experiments_ == 3 and t.experiments_ == 4  # the repeat costs one experiment
    assert d.noise_level_ == pytest.approx(sigma, rel=0.3)  # the data estimate sees the sensor noise
