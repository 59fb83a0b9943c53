"""IFT: the known optimum of docs/tuning.md, gradient identities, unbiasedness, safeguards, bad input."""

import json

import numpy as np
import pytest
from scipy import optimize

import ipmc_opt
from ipmc_opt import InputError
from tuning import PI, PID, PID2DOF, DiscretePlant, IFTTuner, IPMCPlant, LinearController, constrained_step
from tuning.crosscheck import expected_criterion_gradient, gradient_triplet
from tuning.controllers import q_filter, q_from_z
from tuning.ift import experiments_per_iteration, ift_gradient

ORACLE_PLANT = ([1.0], [1.0, -0.9])
ORACLE_MODEL = ([0.2], [1.0, -0.8])


def _oracle(gradient, plant_den=ORACLE_PLANT[1], model=ORACLE_MODEL, iterations=6):
    plant = DiscretePlant(ORACLE_PLANT[0], plant_den, dt=1.0)
    tuner = IFTTuner(plant, PI(0.1, 0.01, dt=1.0), np.ones(100), reference_model=model, gradient=gradient,
                     step_size=1.0)
    return tuner.fit(iterations)


@pytest.mark.parametrize("gradient", ["classical", "algorithmic", "hybrid"])
def test_known_optimum_is_reached(gradient):
    t = _oracle(gradient)
    assert np.allclose(t.controller_.parameters, [0.18, 0.02], atol=1e-6)
    assert t.criterion_ < 1e-6 * t.initial_criterion_ and t.criterion_ < 1e-12
    num, den = t.controller_.transfer_function()
    assert np.allclose(num, [0.2, -0.18], atol=1e-6) and np.allclose(den, [1.0, -1.0])
    # Experiments: classical 2 per iteration, algorithmic/hybrid 1 (J on the plant), plus the final evaluation.
    per = 2 if gradient == "classical" else 1
    assert t.experiments_ == 6 * per + 1
    assert [h.experiments_used for h in t.history_[:-1]] == [per] * 6


def test_known_optimum_with_a_plant_delay():
    # G = 1/(z (z - 0.9)); the PI 0.2 (z - 0.9)/(z - 1) gives T = 0.2 / (z^2 - z + 0.2) (derived by hand).
    for gradient in ("classical", "algorithmic"):
        t = _oracle(gradient, plant_den=[1.0, -0.9, 0.0], model=([0.2], [1.0, -1.0, 0.2]), iterations=7)
        assert np.allclose(t.controller_.parameters, [0.18, 0.02], atol=1e-6), gradient
        assert t.criterion_ < 1e-12


LTI = DiscretePlant([0.05, 0.04], [1.0, -1.6, 0.7, 0.0], dt=1.0)


@pytest.mark.parametrize("ctrl", [PI(0.8, 0.15, dt=1.0), PID(0.8, 0.15, 0.4, dt=1.0, tf=0.5),
                                  PID2DOF(0.8, 0.15, 0.4, b=0.7, c=0.3, dt=1.0, tf=0.5),
                                  LinearController([0.9, -0.75], [1.0, -1.0], dt=1.0)])
def test_ift_equals_ad_and_finite_differences_on_a_noise_free_lti_loop(ctrl):
    r = np.ones(120)
    r[60:] = 0.0
    y_d = q_filter(*q_from_z([0.1], [1.0, -0.9]), r)
    assert LTI.is_closed_loop_stable(ctrl)
    out = gradient_triplet(LTI, ctrl, r, y_d, weight_u=0.01)
    assert out["rel_diff_ift_vs_ad"] < 1e-10
    assert out["rel_diff_injection_vs_ad"] < 1e-10
    assert out["rel_diff_ad_vs_fd"] < 1e-6


def test_ift_with_filters_and_window_equals_ad():
    from tuning import closed_loop, criterion_gradient
    ctrl = PID(0.8, 0.15, 0.4, dt=1.0, tf=0.5)
    r = np.ones(100)
    kw = dict(weight_u=0.05, L_y=([1.0, -0.5], [1.0, 0.0]), L_u=([0.5], [1.0, -0.5]), window=(10, 90))
    e1 = LTI.run(r, ctrl)
    e2 = LTI.run(r - e1.y, ctrl, experiment="gradient")
    est = ift_gradient(ctrl, [e1, e2], None, **kw)
    res = closed_loop(LTI, ctrl, r.size).simulate(ctrl.parameters, r, sensitivities=True)
    exact = criterion_gradient(res.y, res.u, None, res.dy, res.du, **kw)
    assert np.allclose(est.gradient, exact.gradient, rtol=1e-10, atol=0)
    assert np.allclose(est.gauss_newton, exact.gauss_newton, rtol=1e-10)


def test_ift_estimate_is_unbiased_with_noise():
    noisy = DiscretePlant([0.05, 0.04], [1.0, -1.6, 0.7, 0.0], dt=1.0, noise_std=0.1)
    ctrl = PI(0.8, 0.15, dt=1.0)
    r = np.ones(80)
    y_d = q_filter(*q_from_z([0.1], [1.0, -0.9]), r)
    _, g_true = expected_criterion_gradient(noisy, ctrl, r, y_d, 0.0)
    rng = np.random.default_rng(11)
    est = []
    for _ in range(150):
        e1 = noisy.run(r, ctrl, rng=rng)
        e2 = noisy.run(r - e1.y, ctrl, rng=rng, experiment="gradient")
        est.append(ift_gradient(ctrl, [e1, e2], y_d).gradient)
    est = np.array(est)
    se = est.std(axis=0, ddof=1) / np.sqrt(len(est))
    assert np.all(np.abs(est.mean(axis=0) - g_true) < 4 * se)
    # and the noise really matters here: the expected-J gradient differs from the noise-free one by > 4 SE
    from tuning.crosscheck import gradient_triplet as gt
    g0 = np.asarray(gt(LTI, ctrl, r, y_d)["ad"])
    assert np.max(np.abs(g0 - g_true) / se) > 4


def test_2dof_uses_three_experiments_and_tunes_set_point_weights():
    plant = DiscretePlant([0.05, 0.04], [1.0, -1.6, 0.7, 0.0], dt=1.0)
    ctrl = PID2DOF(0.8, 0.15, 0.4, b=0.7, c=0.3, dt=1.0, tf=0.5)
    assert experiments_per_iteration(ctrl) == 3
    t = IFTTuner(plant, ctrl, np.ones(100), reference_model=([0.1], [1.0, -0.9]), free=["b", "c"],
                 gradient_experiment="reference", tol=0.0).fit(3)
    assert t.experiments_ == 3 * 3 + 1
    assert np.allclose(t.controller_.parameters[:3], [0.8, 0.15, 0.4])  # C_y untouched
    assert t.criterion_ < t.initial_criterion_
    # Input injection: with only b, c free dN_y/drho = 0, so one injection experiment per iteration; y is
    # linear in (b, c), so the Gauss-Newton step is exact and the second gradient reports convergence.
    assert experiments_per_iteration(ctrl, "injection", free=[3, 4], reference=np.ones(100)) == 2
    inj = IFTTuner(plant, ctrl, np.ones(100), reference_model=([0.1], [1.0, -0.9]), free=["b", "c"]).fit(3)
    assert inj.gradient_experiment_ == "injection" and inj.status_ == "converged"
    assert [h.experiments_used for h in inj.history_] == [2, 2]
    assert inj.criterion_ <= t.criterion_ * (1 + 1e-9)


def test_non_minimum_phase_start_is_refused_and_steps_are_rejected():
    plant = DiscretePlant(*ORACLE_PLANT, dt=1.0)
    with pytest.raises(InputError, match="not minimum phase"):
        IFTTuner(plant, PI(1.0, -0.5, dt=1.0), np.ones(50), reference_model=ORACLE_MODEL,
                 gradient_experiment="reference").fit(1)
    # gamma = 3 from (0.3, 0.005) jumps to a PI with its zero outside the unit circle: rejected, damped.
    t = IFTTuner(plant, PI(0.3, 0.005, dt=1.0), np.ones(100), reference_model=ORACLE_MODEL, step_size=3.0,
                 gradient_experiment="reference").fit(3)
    flags = [f for h in t.history_ for f in h.flags]
    assert "rejected_nonminimum_phase" in flags
    assert all(PI(*h.parameters, dt=1.0).is_minimum_phase() for h in t.history_)
    # The input-injection route (the default) needs no 1/C filter: the same start and steps are legal.
    t = IFTTuner(plant, PI(0.3, 0.005, dt=1.0), np.ones(100), reference_model=ORACLE_MODEL, step_size=3.0).fit(3)
    assert t.gradient_experiment_ == "injection"
    assert not any(f == "rejected_nonminimum_phase" for h in t.history_ for f in h.flags)


def test_unstable_steps_rejected_and_unstable_start_refused():
    plant = DiscretePlant(*ORACLE_PLANT, dt=1.0)
    with pytest.raises(InputError, match="unstable"):
        IFTTuner(plant, PI(2.5, 0.31, dt=1.0), np.ones(50), reference_model=ORACLE_MODEL).fit(1)
    t = IFTTuner(plant, PI(0.1, 0.01, dt=1.0), np.ones(100), reference_model=ORACLE_MODEL, step_size=30.0).fit(2)
    assert "rejected_unstable" in t.history_[0].flags
    assert all(plant.is_closed_loop_stable(PI(*h.parameters, dt=1.0)) for h in t.history_)


def test_backtracking_halves_gamma_when_J_increases():
    plant = DiscretePlant(*ORACLE_PLANT, dt=1.0)
    t = IFTTuner(plant, PI(0.1, 0.01, dt=1.0), np.ones(100), reference_model=ORACLE_MODEL, step_size=2.5).fit(6)
    bt = [h for h in t.history_ if "backtracked" in h.flags]
    assert bt
    assert t.criterion_ <= t.initial_criterion_
    # the retry after a backtrack used half the step size of the rejected step
    k = t.history_.index(bt[0])
    assert t.history_[k].gamma <= 0.5 * t.history_[k - 1].gamma + 1e-15
    t2 = IFTTuner(plant, PI(0.1, 0.01, dt=1.0), np.ones(100), reference_model=ORACLE_MODEL, step_size=2.5,
                  backtracking=False).fit(6)
    assert not any("backtracked" in h.flags for h in t2.history_)


def test_saturation_is_flagged():
    plant = DiscretePlant(*ORACLE_PLANT, dt=1.0, input_limit=0.05)
    # The saturated step is no better than the start: the tuner reverts and says so.
    with pytest.warns(UserWarning, match="no better than the start"):
        t = IFTTuner(plant, PI(0.1, 0.01, dt=1.0), np.ones(60), reference_model=ORACLE_MODEL).fit(1)
    assert "saturated" in t.history_[0].flags


class _NaNPlant(DiscretePlant):
    def run(self, reference, controller, rng=None, experiment="normal", initial_state=None):
        e = super().run(reference, controller, rng=rng, experiment=experiment)
        e.y[5] = np.nan
        return e


def test_nan_in_measured_data_is_an_error():
    plant = _NaNPlant(*ORACLE_PLANT, dt=1.0)
    with pytest.raises(InputError, match="NaN"):
        IFTTuner(plant, PI(0.1, 0.01, dt=1.0), np.ones(50), reference_model=ORACLE_MODEL).fit(1)


def test_bad_tuner_input():
    # Validation happens in fit() (the constructor only stores its arguments).
    plant = DiscretePlant(*ORACLE_PLANT, dt=1.0)
    with pytest.raises(InputError, match="sampling periods differ"):
        IFTTuner(plant, PI(0.1, 0.01, dt=0.5), np.ones(50)).fit(1)
    with pytest.raises(InputError, match="gradient"):
        IFTTuner(plant, PI(0.1, 0.01, dt=1.0), np.ones(50), gradient="magic").fit(1)
    with pytest.raises(InputError, match="free"):
        IFTTuner(plant, PI(0.1, 0.01, dt=1.0), np.ones(50), free=["kd"]).fit(1)
    with pytest.raises(InputError, match="bounds"):
        IFTTuner(plant, PI(0.1, 0.01, dt=1.0), np.ones(50), bounds={"kp": (0.2, 0.3)}).fit(1)
    with pytest.raises(InputError, match="reference"):
        IFTTuner(plant, PI(0.1, 0.01, dt=1.0), np.array([1.0, np.nan, 1.0])).fit(1)


def test_bounds_and_trust_region_constrain_the_steps():
    plant = DiscretePlant(*ORACLE_PLANT, dt=1.0)
    t = IFTTuner(plant, PI(0.1, 0.01, dt=1.0), np.ones(100), reference_model=ORACLE_MODEL,
                 bounds={"kp": (0.0, 0.15)}, trust_region=0.3).fit(8)
    assert t.controller_.parameters[0] <= 0.15 + 1e-9
    assert t.controller_.parameters[0] == pytest.approx(0.15, abs=1e-6)
    for h in t.history_[:-1]:
        if "backtracked" not in h.flags:
            assert np.all(np.abs(h.step) <= 0.3 * np.maximum(np.abs(h.parameters), [0.1, 0.01]) + 1e-9)
    # with kp at its bound, ki is the constrained optimum: dJ/dki = 0 there
    res = IFTTuner(plant, t.controller_, np.ones(100), reference_model=ORACLE_MODEL, gradient="algorithmic",
                   measure_on_plant=False).fit(1)
    assert abs(res.history_[0].gradient[1]) < 1e-4 * abs(res.history_[0].gradient[0])


def test_constrained_step_matches_a_reference_qp_solver():
    rng = np.random.default_rng(4)
    M = rng.normal(size=(3, 3))
    R = M @ M.T + 0.1 * np.eye(3)
    g = rng.normal(size=3)
    lo, hi = np.array([-0.1, -1.0, -0.05]), np.array([0.2, 0.05, 1.0])
    d = constrained_step(g, R, 1.0, lo, hi)
    ref = optimize.minimize(lambda x: 0.5 * x @ R @ x + g @ x, np.zeros(3), jac=lambda x: R @ x + g,
                            bounds=list(zip(lo, hi)), method="L-BFGS-B", options={"ftol": 1e-15, "gtol": 1e-12})
    assert np.allclose(d, ref.x, atol=1e-6)
    assert np.allclose(constrained_step(g, R, 1.0, -np.inf * np.ones(3), np.inf * np.ones(3)),
                       -np.linalg.solve(R, g))


def test_history_and_json_report():
    t = _oracle("classical", iterations=3)
    d = json.loads(t.to_json())
    assert d["final_criterion"] == t.criterion_ and len(d["history"]) == 4
    h = t.history_[0]
    assert h.gradient.shape == (2,) and h.gauss_newton.shape == (2, 2) and h.experiments_used == 2
    assert "criterion" in str(t) and "kp" in str(t)


@pytest.fixture(scope="module")
def ipmc_plant():
    return IPMCPlant(ipmc_opt.IPMCModel(n_segments=6), dt=0.01)


def test_ipmc_position_loop_is_improved_by_both_routes(ipmc_plant):
    n = 150
    r = 1e-3 * np.ones(n)
    a = np.exp(-0.1)
    model = ([1 - a], [1.0, -a])
    out = {}
    for gradient in ("classical", "algorithmic"):
        t = IFTTuner(ipmc_plant, PI(60.0, 300.0, dt=0.01), r, reference_model=model, weight_u=1e-9,
                     gradient=gradient, trust_region=1.0).fit(4)
        assert t.criterion_ < 0.2 * t.initial_criterion_
        assert not any(f.startswith("rejected") for h in t.history_ for f in h.flags)
        out[gradient] = t
    assert out["algorithmic"].experiments_ < out["classical"].experiments_
    assert out["algorithmic"].criterion_ == pytest.approx(out["classical"].criterion_, rel=0.05)


def test_disturbance_rejection_2dof_gradient_identity_and_tuning():
    # y_d = 0, r = 0: an output step and an input step load in the normal experiments only.
    d = np.zeros(100)
    d[10:] = 1.0
    du = np.zeros(100)
    du[40:] = 0.5
    plant = DiscretePlant([0.05, 0.04], [1.0, -1.6, 0.7, 0.0], dt=1.0, disturbance=d, input_disturbance=du)
    ctrl = PID2DOF(0.8, 0.15, 0.4, b=0.7, c=0.3, dt=1.0, tf=0.5)
    out = gradient_triplet(plant, ctrl, np.zeros(100), None, 0.01)
    assert out["rel_diff_ift_vs_ad"] < 1e-10 and out["rel_diff_ad_vs_fd"] < 1e-6
    tuned = {}
    for gradient in ("classical", "algorithmic"):
        t = IFTTuner(plant, ctrl, np.zeros(100), None, weight_u=0.01, gradient=gradient,
                     free=["kp", "ki", "kd"]).fit(4)
        assert t.criterion_ < 0.9 * t.initial_criterion_
        tuned[gradient] = t.controller_.parameters
    assert np.allclose(tuned["classical"], tuned["algorithmic"], rtol=1e-8)


def test_interfaces_md_example_reaches_the_reference_model_controller():
    # T_d = 0.6/(z - 0.4), G = 0.5/(z - 0.9): C = T_d / (G (1 - T_d)) = 1.2 (z - 0.9)/(z - 1), by hand.
    plant = DiscretePlant(num=[0.5], den=[1.0, -0.9], dt=1.0)
    r = np.ones(100)
    tuner = IFTTuner(plant, PI(kp=0.5, ki=0.05, dt=1.0), reference=r, reference_model=([0.6], [1.0, -0.4]))
    tuner.fit(max_iter=10)
    num, den = tuner.controller_.transfer_function()
    assert np.allclose(num, [1.2, -1.08], atol=1e-8) and np.allclose(den, [1.0, -1.0])
    lin = IFTTuner(plant, LinearController(num=[0.5, -0.4], den=[1, -1], dt=1.0), reference=r,
                   reference_model=([0.6], [1.0, -0.4]), gradient="algorithmic").fit(10)
    assert np.allclose(lin.controller_.transfer_function()[0], [1.2, -1.08], atol=1e-8)
    assert len(tuner.history_) == 11 and tuner.history_[0].experiments_used == 2
