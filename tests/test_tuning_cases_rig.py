"""The virtual rig (tuning.rig) and the device mechanisms of the cases."""

import numpy as np
import pytest

import ipmc_opt
from ipmc_opt import InputError
from ipmc_opt import equations as eq
from tuning import PI, IFTTuner, IPMCPlant
from tuning.rig import VirtualRig

DT = 0.02


@pytest.fixture(scope="module")
def model():
    return ipmc_opt.IPMCModel(n_segments=6)


def _ref(n=60, h=1e-3):
    r = np.full(n, h)
    r[:3] = 0
    return r


def test_nominal_rig_equals_the_ipmc_plant(model):
    rig = VirtualRig(model, dt=DT, perturbation=0.0, drift={}, noise_std=0.0)
    plant = IPMCPlant(model, ipmc_opt.Parameters.reference(), dt=DT)
    c = PI(200.0, 2000.0, dt=DT)
    a, b = rig.run(_ref(), c), plant.run(_ref(), c)
    np.testing.assert_array_equal(a.y, b.y)
    np.testing.assert_array_equal(a.u, b.u)


def test_drift_law_and_clock(model):
    rig = VirtualRig(model, dt=DT, drift={"c_A": -0.05, "alpha_0": -0.1}, drift_time=100.0, random_state=4)
    p0 = rig.parameters_at(0.0)
    i_c, i_a = ipmc_opt.PARAM_NAMES.index("c_A"), ipmc_opt.PARAM_NAMES.index("alpha_0")
    np.testing.assert_allclose(rig.parameters_at(100.0)[[i_c, i_a]] / p0[[i_c, i_a]], [0.95, 0.9], rtol=1e-12)
    np.testing.assert_allclose(rig.parameters_at(200.0)[i_c] / p0[i_c], 0.95**2, rtol=1e-12)
    others = [k for k in range(13) if k not in (i_c, i_a)]
    np.testing.assert_array_equal(rig.parameters_at(300.0)[others], p0[others])
    rig.run(_ref(50), PI(100.0, 500.0, dt=DT))
    assert rig.clock == pytest.approx(50 * DT)
    rig.idle(10.0)
    assert rig.clock == pytest.approx(50 * DT + 10.0)
    np.testing.assert_allclose(rig.parameter_vector(rig.experiments), rig.parameters_at(rig.clock))


def test_perturbation_is_seeded(model):
    a, b, c = (VirtualRig(model, dt=DT, random_state=s) for s in (3, 3, 4))
    np.testing.assert_array_equal(a.params.vector(), b.params.vector())
    assert not np.allclose(a.params.vector(), c.params.vector())
    assert a.nominal_plant().params.vector() == pytest.approx(ipmc_opt.Parameters.reference().vector())
    # Only the perturbed names change.
    ratio = a.params.vector() / ipmc_opt.Parameters.reference().vector()
    moved = {n for n, r in zip(ipmc_opt.PARAM_NAMES, ratio) if abs(r - 1) > 1e-12}
    assert moved <= set(("rho_s", "c_A", "r_c", "r_p", "alpha_0", "E")) and moved


def test_noise_is_seeded_and_has_its_std(model):
    rig = VirtualRig(model, dt=DT, noise_std=1e-5, perturbation=0.0, drift={})
    e = rig.run(np.zeros(400), PI(0.0, 0.0, dt=DT), rng=np.random.default_rng(0))
    assert np.std(e.y) == pytest.approx(1e-5, rel=0.15)
    np.testing.assert_array_equal(e.y_true, 0.0)


def test_membrane_load_is_the_contact_force_law(model):
    from design.micropump import PumpDevice
    from design.strip import StripActuator

    pump = PumpDevice(StripActuator(n_segments=6), 5e-3, 40e-6, 1.5e6, 0.49)
    k_m = pump.membrane_stiffness
    rig = VirtualRig(model, dt=DT, device=pump, output="deflection", perturbation=0.0, drift={})
    e = rig.run(_ref(80, 50e-6), PI(300.0, 900.0, dt=DT))
    sim = model.simulate(np.arange(80) * DT, e.u_applied, rig.params)
    k_b = model.steady_state(0.0, rig.params).k_b
    w, _ = eq.contact_force(sim.blocked_force / k_b, k_b, k_m)
    np.testing.assert_allclose(e.y_true, w, rtol=1e-9, atol=1e-15)
    assert np.max(np.abs(w)) > 1e-5


def test_finger_mechanism_matches_the_design_model(model):
    from tuning.cases.finger import make_rig

    rig = make_rig(seed=0, segments=6)
    e = rig.run(np.r_[np.zeros(3), np.full(47, 0.1)], PI(1.0, 4.0, dt=rig.dt))
    joint = rig.device
    joint.strip.params = rig.params  # the rig's (perturbed) strip
    sim = joint.simulate(np.arange(50) * rig.dt, e.u_applied)
    np.testing.assert_allclose(e.y_true, sim.angle, rtol=1e-9, atol=1e-12)


def test_saturating_reference_is_flagged(model):
    rig = VirtualRig(model, dt=DT, noise_std=1e-6, random_state=1)
    big = _ref(80, 20e-3)  # 20 mm needs far more than 3 V
    e = rig.run(big, PI(200.0, 2000.0, dt=DT))
    assert e.saturated and e.n_saturated > 0
    assert np.max(np.abs(e.u_applied)) <= 3.0 + 1e-12
    tuner = IFTTuner(rig, PI(200.0, 2000.0, dt=DT), big, model=rig.nominal_plant(), random_state=0).fit(1)
    assert "saturated" in tuner.history_[0].flags


@pytest.mark.parametrize("kw, match", [
    ({"drift": {"c_X": -0.1}}, "unknown parameter"),
    ({"perturbed": ("nope",)}, "unknown parameter"),
    ({"perturbation": -0.1}, "perturbation"),
    ({"drift": {"c_A": -2.0}}, "drift"),
    ({"drift_time": 0.0}, "drift_time"),
    ({"dt": -1.0}, "dt"),
    ({"noise_std": -1.0}, "noise_std"),
])
def test_bad_rig_input(model, kw, match):
    args = {"dt": DT, **kw}
    with pytest.raises(InputError, match=match):
        VirtualRig(model, **args)


def test_device_segment_mismatch_and_bad_outputs_are_errors(model):
    from tuning.cases import finger

    joint = finger.make_joint(segments=8)
    with pytest.raises(InputError, match="segments"):
        VirtualRig(model, dt=DT, device=joint, output="angle")
    joint6 = finger.make_joint(segments=6)
    with pytest.raises(InputError, match="same instant"):
        VirtualRig(model, dt=DT, device=joint6, output="current")
    with pytest.raises(InputError, match="choose one of"):
        VirtualRig(model, dt=DT, device=joint6, output="nope")
