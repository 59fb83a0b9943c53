"""Plants: closed loops against analytic responses, delays, noise, saturation, the IPMC plant, bad input."""

import numpy as np
import pytest
from scipy import signal

import ipmc_opt
from ipmc_opt import InputError
from tuning import PI, PID, DiscretePlant, IPMCPlant, LinearController, closed_loop
from tuning.closed_loop import ClosedLoop


def _dlsim(num, den, x):
    return signal.dlsim((num, den, 1.0), x)[1].ravel()


def test_discrete_plant_closed_loop_matches_analytic_transfer_function():
    plant = DiscretePlant([1.0], [1.0, -0.9], dt=1.0)
    r = np.ones(30)
    e = plant.run(r, PI(0.18, 0.02, dt=1.0))
    # C G / (1 + C G) = 0.2 / (z - 0.8) for this PI: the reference model of docs/tuning.md.
    assert np.allclose(e.y, _dlsim([0.2], [1.0, -0.8], r))
    assert plant.experiments == 1 and e.index == 1 and not e.saturated


def test_plant_with_delay_keeps_the_delay():
    plant = DiscretePlant([1.0], [1.0, -0.9, 0.0], dt=1.0)  # 1 / (z (z - 0.9))
    assert plant.delay == 2
    k = 0.3
    r = np.ones(25)
    e = plant.run(r, LinearController([k], [1.0], dt=1.0))
    # k G / (1 + k G) = k / (z^2 - 0.9 z + k); the response starts two samples late.
    expected = _dlsim([k], [1.0, -0.9, k], r)
    assert np.allclose(e.y, expected)
    assert e.y[0] == 0.0 and e.y[1] == 0.0 and e.y[2] == pytest.approx(k)
    poles = plant.closed_loop_poles(LinearController([k], [1.0], dt=1.0))
    assert np.allclose(np.sort_complex(poles[np.abs(poles) > 1e-12]), np.sort_complex(np.roots([1.0, -0.9, k])))


def test_closed_loop_poles_decide_stability():
    plant = DiscretePlant([1.0], [1.0, -0.9], dt=1.0)
    assert plant.is_closed_loop_stable(PI(0.18, 0.02, dt=1.0))
    big = PI(2.5, 0.31, dt=1.0)
    assert not plant.is_closed_loop_stable(big)
    y = plant.run(np.ones(200), big).y
    assert np.max(np.abs(y[-20:])) > 1e3  # it really diverges


def test_noise_is_seeded_and_has_the_given_std():
    plant = DiscretePlant([1.0], [1.0, -0.9], dt=1.0, noise_std=0.1, random_state=3)
    c = PI(0.18, 0.02, dt=1.0)
    e1 = plant.run(np.ones(4000), c, rng=7)
    e2 = plant.run(np.ones(4000), c, rng=7)
    assert np.array_equal(e1.y, e2.y)
    assert np.std(e1.y - e1.y_true) == pytest.approx(0.1, rel=0.05)


def test_saturation_is_flagged_and_applied():
    plant = DiscretePlant([1.0], [1.0, -0.9], dt=1.0, input_limit=0.1)
    e = plant.run(np.ones(50), PI(0.5, 0.1, dt=1.0))
    assert e.saturated and e.n_saturated > 0
    assert np.max(np.abs(e.u_applied)) <= 0.1 + 1e-15
    assert np.max(np.abs(e.u)) > 0.1


def test_disturbance_only_in_normal_experiments():
    d = np.ones(20)
    plant = DiscretePlant([1.0], [1.0, -0.9], dt=1.0, disturbance=d)
    c = PI(0.18, 0.02, dt=1.0)
    assert np.allclose(plant.run(np.zeros(20), c).y[0], 1.0)
    assert np.allclose(plant.run(np.zeros(20), c, experiment="gradient").y, 0.0)


def test_bad_plant_input():
    plant = DiscretePlant([1.0], [1.0, -0.9], dt=1.0)
    with pytest.raises(InputError, match="sampling periods differ"):
        plant.run(np.ones(10), PI(0.1, 0.01, dt=0.5))
    with pytest.raises(InputError, match="not finite"):
        plant.run(np.array([0.0, np.nan, 1.0]), PI(0.1, 0.01, dt=1.0))
    with pytest.raises(InputError, match="feedthrough"):
        DiscretePlant([1.0, 0.0], [1.0, -0.9], dt=1.0)
    with pytest.raises(InputError, match="noise_std"):
        DiscretePlant([1.0], [1.0, -0.9], dt=1.0, noise_std=-1)
    with pytest.raises(InputError, match="experiment"):
        plant.run(np.ones(10), PI(0.1, 0.01, dt=1.0), experiment="other")


def test_casadi_closed_loop_equals_sample_by_sample_loop():
    plant = DiscretePlant([0.5, 0.2], [1.0, -1.2, 0.5, 0.0], dt=1.0, input_limit=0.4)
    c = PI(0.3, 0.1, dt=1.0)
    r = np.ones(60)
    e = plant.run(r, c)
    res = closed_loop(plant, c, r.size).simulate(c.parameters, r)
    res2 = plant.casadi_closed_loop(c, r.size).simulate(c.parameters, r)
    assert np.array_equal(res.y, res2.y)
    assert e.saturated
    assert np.allclose(res.y, e.y, atol=1e-13) and np.allclose(res.u, e.u, atol=1e-13)


@pytest.fixture(scope="module")
def ipmc():
    return ipmc_opt.IPMCModel(n_segments=6)


def test_ipmc_plant_output_is_the_model_response_to_the_applied_voltage(ipmc):
    plant = IPMCPlant(ipmc, dt=0.01, noise_std=0.0, fast=False)
    r = 1e-3 * np.ones(150)
    e = plant.run(r, PI(100.0, 1000.0, dt=0.01))
    t = np.arange(r.size) * 0.01
    sim = ipmc.simulate(t, e.u_applied)
    assert np.allclose(e.y_true, sim.displacement, rtol=1e-7, atol=1e-12)
    assert abs(e.y[-1] - 1e-3) < 1e-4  # the PI tracks the 1 mm step
    res = closed_loop(plant, PI(100.0, 1000.0, dt=0.01), r.size).simulate([100.0, 1000.0], r)
    assert np.allclose(res.y, e.y, rtol=1e-9, atol=1e-14)


def test_ipmc_fast_and_sample_by_sample_paths_agree(ipmc):
    r = 1e-3 * np.ones(120)
    r[60:] = -2e-2  # saturates: the limit is applied identically
    out = []
    for fast in (True, False):
        plant = IPMCPlant(ipmc, dt=0.01, noise_std=1e-5, fast=fast, input_disturbance=0.1 * np.ones(120))
        e = plant.run(r, PID(100.0, 1000.0, 0.5, dt=0.01), rng=5)
        first = plant.run(r[:60], PID(100.0, 1000.0, 0.5, dt=0.01), rng=6)
        assert first.final_state.shape == (plant.n_states,)
        out.append((e, first))
    (a, fa), (b, fb) = out
    assert a.saturated and b.saturated and a.n_saturated == b.n_saturated
    for name in ("y", "y_true", "u", "u_applied", "final_state"):
        assert np.allclose(getattr(a, name), getattr(b, name), rtol=1e-9, atol=1e-13), name
    assert np.allclose(fa.final_state, fb.final_state, rtol=1e-9, atol=1e-13)


def test_ipmc_plant_saturates_at_three_volts(ipmc):
    plant = IPMCPlant(ipmc, dt=0.01)
    e = plant.run(0.05 * np.ones(50), PI(100.0, 1000.0, dt=0.01))  # 5 cm: far beyond +-3 V
    assert e.saturated and np.max(np.abs(e.u_applied)) <= 3.0


def test_ipmc_stability_check_uses_the_sampled_linearisation(ipmc):
    plant = IPMCPlant(ipmc, dt=0.01, voltage_limit=None)
    assert plant.is_closed_loop_stable(PI(100.0, 1000.0, dt=0.01))
    bad = PI(1500.0, 10.0, dt=0.01)
    assert not plant.is_closed_loop_stable(bad)
    y = plant.run(1e-6 * np.ones(120), bad).y
    assert np.max(np.abs(y[-20:])) > 10 * np.max(np.abs(y[:20]))


def test_ipmc_output_must_be_a_state(ipmc):
    with pytest.raises(InputError, match="same instant"):
        IPMCPlant(ipmc, dt=0.01, output="current")
    with pytest.raises(InputError, match="output"):
        IPMCPlant(ipmc, dt=0.01, output="nonsense")


def test_cancelled_integrator_is_not_a_marginal_pole(ipmc):
    # PI with ki = 0 is a P controller: its integrator pole cancels against the zero at z = 1.
    plant = DiscretePlant([1.0], [1.0, -0.9], dt=1.0)
    assert np.allclose(plant.closed_loop_poles(PI(0.5, 0.0, dt=1.0)), [0.4])
    num, den = PI(2.0, 0.0, dt=1.0).minimal_transfer_function()
    assert np.allclose(num, [2.0]) and np.allclose(den, [1.0])
    strip = IPMCPlant(ipmc, dt=0.01, voltage_limit=None)
    assert strip.is_closed_loop_stable(PI(300.0, 0.0, dt=0.01))


def test_ipmc_output_can_be_a_function_of_the_strip_outputs(ipmc):
    lever = 0.01  # [m]: a joint angle read through a lever, phi = tip_y / lever
    r = 0.05 * np.ones(80)
    angle = IPMCPlant(ipmc, dt=0.01, output=lambda y: y[3] / lever)
    tip = IPMCPlant(ipmc, dt=0.01, output="tip_y")
    c_angle, c_tip = PI(1.0, 10.0, dt=0.01), PI(1.0 / lever, 10.0 / lever, dt=0.01)
    e1 = angle.run(r, c_angle)
    e2 = tip.run(r * lever, c_tip)
    assert np.allclose(e1.y, e2.y / lever, rtol=1e-9, atol=1e-15)
    res = closed_loop(angle, c_angle, r.size).simulate(c_angle.parameters, r)
    assert np.allclose(res.y, e1.y, rtol=1e-9, atol=1e-15)


def test_closed_loop_sensitivity_step_equals_differentiating_the_record(ipmc):
    """The propagated dX/drho sample gives the Jacobian of the record itself, saturation included."""
    import casadi as ca

    ctrl = PID(3000.0, 20000.0, 1.0, dt=0.01)
    n = 120
    r = np.r_[np.zeros(5), np.full(60, 1.2e-3), np.full(n - 65, -0.4e-3)]  # drives the loop into the +-3 V limit
    loop = closed_loop(IPMCPlant(ipmc, dt=0.01), ctrl, n)
    res = loop.simulate(ctrl.parameters, r, sensitivities=True)
    W, x0 = loop._inputs(r, None, None)
    th = loop.plant_model.theta
    rm, Wm, tm, xm = (ca.MX.sym(k, *s) for k, s in (("rho", (3, 1)), ("W", (W.shape[0], n)), ("th", (th.size, 1)),
                                                      ("x0", (x0.size, 1))))
    Y, _ = loop._sim(rm, Wm, tm, xm)
    yu = ca.vec(Y.T)
    ref = ca.Function("ref", [rm, Wm, tm, xm], [yu, ca.jacobian(yu, rm)])
    yu_ref, J_ref = (np.asarray(v) for v in ref(ctrl.parameters, W, th, x0))
    assert np.max(np.abs(res.u)) >= 3.0 - 1e-12  # the limit is active somewhere
    np.testing.assert_allclose(np.r_[res.y, res.u], yu_ref.ravel(), rtol=0, atol=1e-12 * np.abs(yu_ref).max())
    scale = np.abs(J_ref).max(axis=0)
    np.testing.assert_allclose(np.vstack([res.dy, res.du]) / scale, J_ref / scale, rtol=0, atol=1e-9)


def test_injection_experiment_runs_in_the_compiled_loop_and_equals_sample_by_sample(ipmc):
    """An IFT input-injection experiment: same record through the compiled loop as sample by sample."""
    from tuning.ift import _Injected

    ctrl = PI(2000.0, 8000.0, dt=0.01)
    n = 150
    w = 2.5 * np.sin(np.arange(n) * 0.2)  # large enough that u + w hits the 3 V limit
    fast = IPMCPlant(ipmc, dt=0.01, noise_std=1e-6, random_state=4)
    slow = IPMCPlant(ipmc, dt=0.01, noise_std=1e-6, random_state=4, fast=False)
    calls = []
    original = ClosedLoop.simulate

    def spy(self, *args, **kwargs):
        calls.append(kwargs.get("injection") is not None)
        return original(self, *args, **kwargs)

    ClosedLoop.simulate = spy
    try:
        a = fast.run(np.zeros(n), _Injected(ctrl, w), experiment="gradient")
    finally:
        ClosedLoop.simulate = original
    b = slow.run(np.zeros(n), _Injected(ctrl, w), experiment="gradient")
    assert calls == [True]  # the compiled loop ran, with the injection as its input
    assert a.saturated and a.n_saturated == b.n_saturated > 0
    np.testing.assert_allclose(a.u, b.u, rtol=0, atol=1e-9)
    np.testing.assert_allclose(a.y, b.y, rtol=0, atol=1e-12)
    np.testing.assert_allclose(a.u_applied, b.u_applied, rtol=0, atol=1e-9)
