"""Tests of the device models in design/: strip coupling, mechanisms, gradients, sanity."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

import ipmc_opt
from design import StripActuator
from design.strip import STATIC_OUTPUTS, smooth_positive


def central_difference(f, x, h):
    """Central finite-difference gradient of scalar f at vector x with per-entry steps h."""
    x = np.asarray(x, dtype=float)
    out = np.zeros_like(x)
    for i in range(x.size):
        e = np.zeros_like(x)
        e[i] = h[i]
        out[i] = (f(x + e) - f(x - e)) / (2 * h[i])
    return out


@pytest.fixture(scope="module")
def strip():
    return StripActuator(n_segments=10)


# ---------------------------------------------------------------------------------
# Strip coupling layer
# ---------------------------------------------------------------------------------
def test_static_linear_case_matches_analytic():
    # rho_s = 0, j_0 = 0, R_0 = 0, beta = 0: uniform curvature 12 alpha_0 c_A V / (E H^2)
    p = ipmc_opt.Parameters.reference().replace(rho_s=0.0, j_0=0.0, R_0=0.0, beta=0.0)
    g = ipmc_opt.Geometry(length=25e-3, width=4e-3, thickness=0.25e-3)
    s = StripActuator(g, p, n_segments=8)
    V = 1.7
    kappa = 12 * p["alpha_0"] * p["c_A"] * V / (p["E"] * g.thickness**2)
    st = s.static_response(V)
    assert st.y_free == pytest.approx(kappa * g.length**2 / 2, rel=1e-9)
    assert st.blocked_force == pytest.approx(1.5 * p["alpha_0"] * p["c_A"] * V * g.width * g.thickness / g.length, rel=1e-9)
    assert st.y_tip == pytest.approx((1 - np.cos(kappa * g.length)) / kappa, rel=1e-9)
    assert st.tip_angle == pytest.approx(kappa * g.length, rel=1e-9)
    assert st.k_b == pytest.approx(3 * p["E"] * g.second_moment / g.length**3, rel=1e-12)
    # DC current: leakage only, V W L / (r_p H)
    assert st.current == pytest.approx(V * g.width * g.length / (p["r_p"] * g.thickness), rel=1e-9)


def test_static_matches_long_simulation(strip):
    t = np.arange(0, 150, 0.05)
    res = strip.simulate(t, np.full(t.size, 2.5))
    st = strip.static_response(2.5)
    assert res.blocked_force[-1] / strip.k_b == pytest.approx(st.y_free, rel=2e-4)
    assert res.tip_y[-1] == pytest.approx(st.y_tip, rel=2e-4)
    assert res.current[-1] == pytest.approx(st.current, rel=2e-4)


def test_static_odd_and_monotonic(strip):
    v = np.linspace(0, 3, 13)
    pos = strip.static_response(v)
    neg = strip.static_response(-v)
    np.testing.assert_allclose(neg.y_free, -pos.y_free, rtol=1e-12, atol=1e-18)
    np.testing.assert_allclose(neg.blocked_force, -pos.blocked_force, rtol=1e-12, atol=1e-18)
    assert pos.y_free[0] == 0.0 and pos.blocked_force[0] == 0.0
    assert np.all(np.diff(pos.blocked_force) > 0)


def test_force_at_and_contact_by_hand(strip):
    st = strip.static_response(2.0)
    y = 1.0e-3
    assert strip.force_at(2.0, y) == pytest.approx(st.k_b * (st.y_free - y), rel=1e-12)
    k_m = 0.05
    y_c, F = strip.contact(2.0, k_m)
    assert y_c == pytest.approx(st.y_free * st.k_b / (st.k_b + k_m), rel=1e-12)
    # the contact point is in equilibrium: strip force equals mechanism force
    assert strip.force_at(2.0, y_c) == pytest.approx(F, rel=1e-9)


def test_static_function_gradients_vs_finite_differences(strip):
    f = strip.static_function()
    z = ca.MX.sym("z", 1 + 13 + 5)
    out = f(z[0], z[1:14], z[14:])
    x0 = np.concatenate([[2.2], strip.p_vector, strip.g_vector])
    h = 1e-6 * np.maximum(np.abs(x0), 1e-3)
    for name in ("y_free", "F_b", "y_tip", "tip_angle", "current"):
        k = STATIC_OUTPUTS.index(name)
        jac = ca.Function("j", [z], [ca.jacobian(out[k], z)])
        exact = np.asarray(jac(x0)).ravel()
        num_f = ca.Function("v", [z], [out[k]])
        fd = central_difference(lambda x: float(num_f(x)), x0, h)
        scale = np.abs(exact) * np.abs(x0) + 1e-14 * abs(float(num_f(x0)))
        ok = np.abs(exact - fd) * np.abs(x0) <= 1e-5 * (np.max(scale) + 1e-30)
        assert ok.all(), (name, exact, fd)


def test_dynamic_step_free_deflection_matches_simulate(strip):
    step = strip.dynamic_step()
    N, dt = 40, 0.01
    u = 1.5 * np.sin(np.linspace(0, 3, N))
    x = strip.initial_state()
    yf = []
    for k in range(N):
        x, y_free, _, _ = step(x, u[k], strip.p_vector, strip.g_vector, dt)
        yf.append(float(y_free))
    res = strip.simulate(np.arange(N) * dt, u)
    np.testing.assert_allclose(yf, res.blocked_force / strip.k_b, rtol=1e-10, atol=1e-15)


def test_response_time_is_of_charging_order(strip):
    t90 = strip.response_time(1.0)
    tc = strip.params["r_c"] * strip.geometry.thickness * strip.params["c_A"]
    assert tc < t90 < 10 * tc


def test_smooth_positive():
    assert float(smooth_positive(1.0, 1e-3)) == pytest.approx(1.0)
    assert float(smooth_positive(-1.0, 1e-3)) == pytest.approx(0.0, abs=1e-12)
    assert float(smooth_positive(0.0, 1e-3)) == pytest.approx(1e-3 * np.log(2))


def test_strip_bad_input(strip):
    with pytest.raises(ipmc_opt.InputError, match="voltage"):
        strip.static_response([1.0, np.nan])
    with pytest.raises(ipmc_opt.InputError, match="k_m"):
        strip.contact(1.0, -1.0)
    with pytest.raises(ipmc_opt.InputError, match="voltage"):
        strip.response_time(0.0)


# ---------------------------------------------------------------------------------
# Microgripper
# ---------------------------------------------------------------------------------
from design.microgripper import Microgripper, design_for_band  # noqa: E402


@pytest.fixture(scope="module")
def small_strip():
    return StripActuator(ipmc_opt.Geometry(length=10e-3, width=0.5e-3, thickness=0.2e-3), n_segments=8)


def test_gripper_force_by_hand(small_strip):
    grip = Microgripper(small_strip, gap=300e-6)
    st = small_strip.static_response(2.0)
    s = 100e-6
    d = (300e-6 - s) / 2
    assert st.y_free > d
    assert grip.grip_force(2.0, s) == pytest.approx(st.k_b * (st.y_free - d), rel=1e-12)
    # not touching: voltage too small for the tips to close the gap
    v_touch = 2.0 * d / st.y_free
    assert grip.grip_force(0.5 * v_touch, s) == 0.0
    assert grip.grip_force(0.0, s) == 0.0
    soft = Microgripper(small_strip, gap=300e-6, object_stiffness=0.2)
    k_m = 0.4
    x = st.y_free - d
    assert soft.grip_force(2.0, s) == pytest.approx(st.k_b * k_m * x / (st.k_b + k_m), rel=1e-12)
    # a compliant tool tip in series with a soft object: compliances add
    both = Microgripper(small_strip, gap=300e-6, object_stiffness=0.2, tip_stiffness=0.1)
    k_m = 1 / (1 / 0.4 + 1 / 0.1)
    assert both.grip_force(2.0, s) == pytest.approx(st.k_b * k_m * x / (st.k_b + k_m), rel=1e-12)


def test_gripper_monotonic_in_voltage_and_size(small_strip):
    grip = Microgripper(small_strip, gap=200e-6)
    F = grip.force_map(np.linspace(0.5, 3, 6), np.linspace(50e-6, 150e-6, 5))
    assert np.all(np.diff(F, axis=0) > 0)
    assert np.all(np.diff(F, axis=1) > 0)


def test_gripper_band_design(small_strip):
    gripper, d = design_for_band(small_strip, (2e-6, 10e-6), (1.5, 3.0), (40e-6, 80e-6), margin=0.1)
    assert d.feasible, d.message
    assert d.newton_residual < 1e-15
    assert d.corner_forces["V=1.5,s=min"] == pytest.approx(2.2e-6, rel=1e-9)
    assert d.corner_forces["V=3,s=max"] == pytest.approx(9e-6, rel=1e-9)
    assert 2e-6 <= d.min_force and d.max_force <= 10e-6
    assert d.gap > 80e-6
    assert "Microgripper design" in str(d) and d.to_dict()["feasible"] is True
    # the same band met with the strip as given and a compliant tool tip
    g2, d2 = design_for_band(small_strip, (2e-6, 10e-6), (1.5, 3.0), (40e-6, 80e-6), vary="tip_stiffness")
    assert d2.feasible and d2.width == small_strip.geometry.width and 0 < d2.tip_stiffness < small_strip.k_b
    assert g2.grip_force(3.0, 80e-6) == pytest.approx(9e-6, rel=1e-9)
    # A band too narrow for the voltage range cannot keep the object insertable.
    _, bad = design_for_band(small_strip, (5e-6, 6e-6), (1.0, 3.0), (40e-6, 80e-6), margin=0.02)
    assert not bad.feasible and "gap" in bad.message


def test_gripper_gradient_vs_finite_differences(small_strip):
    grip = Microgripper(small_strip, gap=200e-6).grip_function()
    z = ca.MX.sym("z", 4)  # V, s, g_0, W
    g = ca.vertcat(small_strip.g_vector[0], z[3], *small_strip.g_vector[2:])
    F = grip(z[0], z[1], z[2], -1.0, -1.0, small_strip.p_vector, g)[0]
    f = ca.Function("f", [z], [F, ca.gradient(F, z)])
    x0 = np.array([2.0, 100e-6, 200e-6, 0.5e-3])
    exact = np.asarray(f(x0)[1]).ravel()
    fd = central_difference(lambda x: float(f(x)[0]), x0, 1e-5 * x0)
    np.testing.assert_allclose(exact, fd, rtol=1e-6)


def test_gripper_bad_input(small_strip):
    with pytest.raises(ipmc_opt.InputError, match="gap"):
        Microgripper(small_strip, gap=-1e-6)
    with pytest.raises(ipmc_opt.InputError, match="object_size"):
        Microgripper(small_strip, gap=1e-4).grip_force(1.0, -1e-6)
    with pytest.raises(ipmc_opt.InputError, match="force_band"):
        design_for_band(small_strip, (3e-6, 1e-6), (1.0, 2.0), (0, 1e-5))
    with pytest.raises(ipmc_opt.InputError, match="voltage_range"):
        design_for_band(small_strip, (1e-6, 3e-6), (1.0, 5.0), (0, 1e-5))
    with pytest.raises(ipmc_opt.InputError, match="margin"):
        design_for_band(small_strip, (5e-6, 6e-6), (1.0, 3.0), (0, 1e-5), margin=0.1)


# ---------------------------------------------------------------------------------
# Finger joint
# ---------------------------------------------------------------------------------
from design.finger_joint import FINGER_FIELDS, FingerJoint  # noqa: E402


def test_finger_small_angle_limit(strip):
    for large in (True, False):
        f = FingerJoint(strip, lever_arm=8e-3, joint_stiffness=1e-6, large_deflection=large)
        V = 1e-3
        st = strip.static_response(V)
        y = st.y_tip if large else st.y_free
        expect = st.k_b * y * 8e-3 / (st.k_b * 8e-3**2 + 1e-6)
        assert f.equilibrium(V).angle == pytest.approx(expect, rel=1e-5)


def test_finger_torque_balance_and_blocked_force(strip):
    f = FingerJoint(strip, tip_force=5e-6)
    e = f.equilibrium_function()(2.5, f.m_vector, strip.p_vector, strip.g_vector)
    phi, F, y, res = (float(v) for v in e)
    assert abs(res) < 1e-18
    r = f.lever_arm
    torque = F * r * np.cos(phi) - f.joint_stiffness * phi - 5e-6 * f.finger_length
    assert abs(torque) < 1e-16
    assert F == pytest.approx(strip.k_b * (y - r * np.sin(phi)), rel=1e-12)
    st = strip.static_response(2.0)
    assert f.fingertip_blocked_force(2.0) == pytest.approx(st.k_b * st.y_tip * r / f.finger_length, rel=1e-12)


def test_finger_gain_depends_on_operating_point(strip):
    f = FingerJoint(strip)
    e = f.equilibrium(np.array([-3.0, -1.5, 0.0, 1.5, 3.0]))
    np.testing.assert_allclose(e.angle[::-1], -e.angle, rtol=1e-12, atol=1e-15)
    assert e.angle[2] == 0.0
    assert np.all(np.diff(e.angle) > 0)
    # gain falls by more than 20 % from 0 V to 3 V: one fixed linear controller cannot fit both
    assert e.gain[4] < 0.8 * e.gain[2]
    # exact gain against a central difference of the angle
    h = 1e-4
    fd = (f.equilibrium(1.5 + h).angle - f.equilibrium(1.5 - h).angle) / (2 * h)
    assert e.gain[3] == pytest.approx(fd, rel=1e-6)


def test_finger_gradient_vs_finite_differences(strip):
    f = FingerJoint(strip)
    fun = f.equilibrium_function()
    z = ca.MX.sym("z", 3)  # V, lever arm, alpha_0
    m = ca.vertcat(z[1], *f.m_vector[1:])
    p = ca.vertcat(*strip.p_vector[:7], z[2], *strip.p_vector[8:])
    phi = fun(z[0], m, p, strip.g_vector)[0]
    g = ca.Function("g", [z], [phi, ca.gradient(phi, z)])
    x0 = np.array([2.0, 8e-3, 0.13])
    fd = central_difference(lambda x: float(g(x)[0]), x0, 1e-5 * x0)
    np.testing.assert_allclose(np.asarray(g(x0)[1]).ravel(), fd, rtol=1e-6)


def test_finger_dynamics_settle_to_equilibrium(strip):
    f = FingerJoint(strip)
    t = np.arange(0, 80, 0.05)
    res = f.simulate(t, np.full(t.size, 2.0))
    assert res.angle[-1] == pytest.approx(f.equilibrium(2.0).angle, rel=2e-3)
    assert res.contact_force[-1] == pytest.approx(f.equilibrium(2.0).contact_force, rel=5e-3)


def test_finger_plant_output_does_not_feed_through(strip):
    f = FingerJoint(strip)
    step = f.step_function()
    x = ca.MX.sym("x", f.n_states)
    u = ca.MX.sym("u")
    _, y = step(x, u, f.m_vector, strip.p_vector, strip.g_vector, 0.01)
    jac = ca.Function("j", [x, u], [ca.jacobian(y[0], u)])
    x0 = f.simulate(np.arange(0, 0.5, 0.01), np.full(50, 1.0)).angle  # just to get a moving state
    assert x0[-1] > 0
    assert float(jac(np.zeros(f.n_states) + 1e-3, 1.0)) == 0.0
    assert len(FINGER_FIELDS) == f.m_vector.size


# ---------------------------------------------------------------------------------
# Stepper motor
# ---------------------------------------------------------------------------------
from design.stepper_motor import StepperMotor  # noqa: E402


def test_stepper_step_angle_and_torques_by_hand(strip):
    for n_a, N_t in ((1, 20), (2, 30), (4, 24)):
        m = StepperMotor(strip, n_strips=n_a, n_teeth=N_t, wheel_radius=8e-3, pawl_stiffness=0.5)
        assert m.step_angle == pytest.approx(2 * np.pi / (n_a * N_t))
        step, stall, run = (float(v) for v in m.torque_function()(1.2, n_a, m.m_vector, strip.p_vector, strip.g_vector))
        k_eff = strip.k_b * 0.5 / (strip.k_b + 0.5)
        y = strip.static_response(1.2).y_free
        assert step == pytest.approx(m.step_angle, rel=1e-12)
        assert stall == pytest.approx(8e-3 * k_eff * y, rel=1e-12)
        assert run == pytest.approx(8e-3 * k_eff * (y - 8e-3 * m.step_angle), rel=1e-12)


def test_stepper_open_loop_stepping(strip):
    m = StepperMotor(strip, retract_voltage=1.5)
    t = np.arange(0, 2.5, 2e-3)
    u = m.voltage_sequence(t, 2.0, 1.5)
    u[t >= 2.0] = -1.5
    res = m.simulate(t, u)
    assert np.all(np.diff(res.angle) >= 0)  # holding pawl
    # four commanded steps; the first stroke adds the over-travel (0.2 step) and a little coasting
    assert 4.0 < res.steps[-1] < 4.6
    # each strip pushes only in its own slot (late in the other slot it has let go)
    phase = t * 2.0
    slot = np.floor(phase).astype(int) % 2
    late = (phase % 1) > 0.5
    peak = res.pawl_force.max()
    assert res.pawl_force[(slot == 0) & late, 1].max() < 2e-2 * peak
    assert res.pawl_force[(slot == 1) & late, 0].max() < 2e-2 * peak


def test_stepper_rate_limit_from_charging(strip):
    m = StepperMotor(strip, retract_voltage=1.5)
    fig = m.figures(1.5)
    assert 0 < fig.charge_time < fig.max_step_rate**-1
    ratio = m.step_rate_sweep([0.5 * fig.max_step_rate, 2.5 * fig.max_step_rate], amplitude=1.5, n_steps=4)
    assert ratio[0] > 1.0 and ratio[1] < 0.8


def test_stepper_running_torque_is_the_stall_load(strip):
    tau_run = StepperMotor(strip).figures(1.5).running_torque
    t = np.arange(0, 2.0, 2e-3)
    made = []
    for frac in (0.9, 1.1):
        m = StepperMotor(strip, load_torque=frac * tau_run, retract_voltage=1.5)
        made.append(m.simulate(t, m.voltage_sequence(t, 2.0, 1.5)).steps[-1])
    assert made[0] > 3.9 and made[1] < 2.0


def test_stepper_many_strips(strip):
    m = StepperMotor(strip, n_strips=1)
    table = m.many_strip_table([1, 2, 4], voltage=1.0)
    steps = [f.step_angle for f in table]
    np.testing.assert_allclose(steps, [2 * np.pi / (n * 30) for n in (1, 2, 4)])
    runs = [f.running_torque for f in table]
    assert runs[0] < runs[1] < runs[2]
    assert all(f.stall_torque == pytest.approx(table[0].stall_torque) for f in table)


def test_stepper_gradient_vs_finite_differences(strip):
    m = StepperMotor(strip, n_strips=1)
    N, dt = 60, 2e-3
    step = m.step_function()
    acc = step.mapaccum("acc", N)
    z = ca.MX.sym("z", 2)  # pulse voltage, wheel radius
    mvec = ca.vertcat(z[1], *m.m_vector[1:])
    u = z[0] * ca.DM.ones(1, N)
    X, Y = acc(m.initial_state(), u, mvec, strip.p_vector, strip.g_vector, dt)
    theta = Y[0, -1]
    f = ca.Function("f", [z], [theta, ca.gradient(theta, z)])
    x0 = np.array([0.6, 10e-3])
    val = float(f(x0)[0])
    assert 0 < val < (1 + m.overtravel) * m.step_angle
    fd = central_difference(lambda x: float(f(x)[0]), x0, 1e-6 * x0)
    np.testing.assert_allclose(np.asarray(f(x0)[1]).ravel(), fd, rtol=1e-5)


def test_stepper_bad_input(strip):
    with pytest.raises(ipmc_opt.InputError, match="n_strips"):
        StepperMotor(strip, n_strips=0)
    m = StepperMotor(strip)
    with pytest.raises(ipmc_opt.InputError, match="shape"):
        m.simulate(np.arange(5) * 0.01, np.zeros((5, 3)))
    with pytest.raises(ipmc_opt.InputError, match="amplitude"):
        m.voltage_sequence(np.arange(5) * 0.01, 1.0, amplitude=5.0)


# ---------------------------------------------------------------------------------
# Surgical tool
# ---------------------------------------------------------------------------------
from design.surgical_tool import StrainGauge, SurgicalTool, Tissue, _tissue  # noqa: E402


def test_tissue_law_by_hand():
    tis = Tissue(k_0=0.02, k_2=1000.0, cut_force=0.2e-3, cut_force_per_depth=0.1)
    F = 0.1e-3
    d = tis.indentation(F)
    assert tis.k_0 * d + tis.k_2 * d**2 == pytest.approx(F, rel=1e-12)
    assert tis.depth_at_force(F) == pytest.approx(d)
    F = 0.3e-3
    assert tis.cut_depth_at_force(F) == pytest.approx(1e-3, rel=1e-12)
    assert tis.depth_at_force(F) == pytest.approx(1e-3 + tis.indentation(F), rel=1e-12)
    # the graph's cut update reproduces the monotone-loading law
    z = tis.depth_at_force(F)
    z_c, force = (float(v) for v in _tissue(z, 0.0, tis.vector()))
    assert z_c == pytest.approx(1e-3, rel=1e-9) and force == pytest.approx(F, rel=1e-9)
    # below the threshold nothing is cut, and unloading keeps the cut
    z_c, force = (float(v) for v in _tissue(tis.indentation(0.1e-3), 0.0, tis.vector()))
    assert z_c == 0.0 and force == pytest.approx(0.1e-3)
    z_c, force = (float(v) for v in _tissue(0.5e-3, 1e-3, tis.vector()))
    assert z_c == 1e-3 and force == 0.0


def test_strain_gauge_sensitivity_by_hand():
    g = StrainGauge(flexure_length=5e-3, flexure_width=2e-3, flexure_thickness=50e-6, flexure_modulus=200e9,
                    gauge_factor=2.0, excitation=5.0, amplifier_gain=1000.0, noise_std=1e-3)
    eps = 6 * 5e-3 / (200e9 * 2e-3 * (50e-6) ** 2)
    assert g.sensitivity == pytest.approx(1000 * 2.0 * 5.0 / 4 * eps)
    assert g.force_noise == pytest.approx(1e-3 / g.sensitivity)


def test_tool_static_gain_and_schedule(strip):
    tool = SurgicalTool(strip)
    F = np.array([0.05e-3, 0.15e-3, 0.25e-3, 0.35e-3])
    V = tool.voltage_for_force(F)
    assert np.all(np.diff(V) > 0) and V[-1] < 3.0
    # equilibrium: strip force law at the blade position equals the force
    st = strip.static_response(V)
    y = tool.gap + tool.tissue.depth_at_force(F)
    np.testing.assert_allclose(strip.k_b * (st.y_free - y), F, rtol=1e-9)
    G = tool.static_gain(F)
    assert np.all(G > 0)
    assert G[2] < 0.7 * G[1]  # cutting softens the load: the gain drops past the threshold
    kp, ki = tool.scheduled_gains(F)
    np.testing.assert_allclose(ki * G, 2 * np.pi * 0.5)


def test_tool_force_control_sets_depth(strip):
    tool = SurgicalTool(strip)
    t = np.arange(0, 12, 5e-3)
    # ramped commands, as a surgeon would give them: a step overshoots and over-cuts
    r = np.interp(t, [0, 2, 6, 7, 12], [0, 0.25e-3, 0.25e-3, 0.3e-3, 0.3e-3])
    res = tool.force_control(t, r)
    for k, F in ((t.size // 2 - 1, 0.25e-3), (-1, 0.3e-3)):
        assert res.measured_force[k] == pytest.approx(F, rel=1e-2)
        assert res.depth[k] == pytest.approx(tool.tissue.depth_at_force(F), abs=60e-6)
    assert np.all(np.abs(res.voltage) <= 3.0)
    assert np.all(np.diff(res.cut_depth) >= 0)


def test_tool_closed_loop_gradient_vs_finite_differences(strip):
    tool = SurgicalTool(strip)
    N, dt = 200, 5e-3
    cl = tool.closed_loop_function(N)
    z = ca.MX.sym("z", 2)  # kp, ki scale
    one = ca.DM.ones(1, N)
    Y, _ = cl(tool.initial_state(), 0.15e-3 * one, z[0] * one, z[1] * one, 0 * one, tool.constants(),
              strip.p_vector, strip.g_vector, dt, 3.0)
    J = ca.sumsqr(Y[0, :] - 0.15e-3) * 1e6
    f = ca.Function("f", [z], [J, ca.gradient(J, z)])
    x0 = np.array([1000.0, 15000.0])
    fd = central_difference(lambda x: float(f(x)[0]), x0, 1e-5 * x0)
    np.testing.assert_allclose(np.asarray(f(x0)[1]).ravel(), fd, rtol=1e-5)


def test_tool_open_loop_and_noise(strip):
    tool = SurgicalTool(strip, gauge=StrainGauge(noise_std=0.01))
    t = np.arange(0, 1, 5e-3)
    a = tool.simulate(t, np.full(t.size, 1.0), rng=np.random.default_rng(0))
    b = tool.simulate(t, np.full(t.size, 1.0), rng=np.random.default_rng(0))
    np.testing.assert_array_equal(a.measured_force, b.measured_force)
    assert np.std(a.measured_force - SurgicalTool(strip).simulate(t, np.full(t.size, 1.0)).measured_force) == \
        pytest.approx(tool.gauge.force_noise, rel=0.3)
    assert a.force[-1] > 0 and a.depth[-1] > 0
    with pytest.raises(ipmc_opt.InputError, match="cut_force"):
        Tissue(**{**vars(Tissue.default()), "cut_force": 0.0})
    with pytest.raises(ipmc_opt.InputError, match="voltage_limit"):
        tool.force_control(t, np.full(t.size, 1e-4), voltage_limit=4.0)


def test_output_functions_match_step_outputs(strip):
    f = FingerJoint(strip)
    x = np.asarray(f.simulate(np.arange(0, 0.3, 0.01), np.full(30, 1.0)).angle)  # warm the graphs
    assert x[-1] > 0
    xs = np.random.default_rng(1).normal(0, 1e-3, f.n_states)
    _, y = f.step_function()(xs, 0.7, f.m_vector, strip.p_vector, strip.g_vector, 0.01)
    y_out = f.output_function()(xs, f.m_vector, strip.p_vector, strip.g_vector)
    np.testing.assert_allclose(np.asarray(y_out).ravel(), np.asarray(y).ravel()[:3], rtol=1e-12, atol=1e-20)
    tool = SurgicalTool(strip)
    xs = np.abs(np.random.default_rng(2).normal(0, 1e-4, tool.n_states))
    _, y = tool.step_function()(xs, 0.7, tool.constants(), strip.p_vector, strip.g_vector, 0.005)
    y_out = tool.output_function()(xs, tool.constants(), strip.p_vector, strip.g_vector)
    np.testing.assert_allclose(np.asarray(y_out).ravel(), np.asarray(y).ravel()[:4], rtol=1e-12, atol=1e-20)


def test_too_long_sampling_steps_are_refused(strip):
    with pytest.raises(ipmc_opt.InputError, match="dt"):
        FingerJoint(strip, inertia=1e-12).simulate(np.arange(10) * 0.01, np.ones(10))
    with pytest.raises(ipmc_opt.InputError, match="dt"):
        m = StepperMotor(strip, inertia=1e-13)
        m.simulate(np.arange(10) * 0.01, np.ones((10, 2)))
    with pytest.raises(ipmc_opt.InputError, match="dt"):
        SurgicalTool(strip).simulate(np.arange(10) * 0.1, np.ones(10))


def test_finger_without_equilibrium_is_reported(strip):
    # a 1 mm lever cannot follow a 5 mm tip travel without a stiff joint spring to balance it
    f = FingerJoint(strip, lever_arm=1e-3, joint_stiffness=0.0)
    with pytest.raises(ipmc_opt.InputError, match="equilibrium"):
        f.equilibrium(3.0)
