"""The checks of docs/model.md, "Checks", against analytic results."""

from __future__ import annotations

import numpy as np
import pytest

import ipmc_opt
from ipmc_opt import Geometry, IPMCModel, Parameters

REF = Parameters.reference()
GEO = Geometry.reference()


def nrmse(a, b):
    return float(np.sqrt(np.mean((np.asarray(a) - np.asarray(b)) ** 2)) / np.ptp(b))


# ---- 1. linear DC current and node voltages (tanh / cosh) -----------------------------
@pytest.mark.parametrize("n", [20, 80])
def test_dc_current_matches_transmission_line(n):
    p = REF.replace(rho_s=50.0, j_0=0.0, R_0=0.0)  # gamma L = 1.34: a strongly distributed line
    V = 1.5
    ss = IPMCModel(GEO, n_segments=n).steady_state(V, p)
    r = 2 * p["rho_s"] / GEO.width
    g = GEO.width / (p["r_p"] * GEO.thickness)
    gamma = np.sqrt(r * g)
    I_dc = V * np.sqrt(g / r) * np.tanh(gamma * GEO.length)
    # cell-centred scheme: second order in the segment length
    tol = 3e-3 * (20 / n) ** 2
    assert ss.current == pytest.approx(I_dc, rel=tol)
    x = (np.arange(n) + 0.5) * GEO.length / n
    e = ss.charge / p["c_A"]  # at steady state the capacitor voltage equals the node voltage
    e_exact = V * np.cosh(gamma * (GEO.length - x)) / np.cosh(gamma * GEO.length)
    assert np.max(np.abs(e - e_exact)) < tol * V


def test_dc_current_error_is_second_order():
    p = REF.replace(rho_s=50.0, j_0=0.0, R_0=0.0)
    r = 2 * p["rho_s"] / GEO.width
    g = GEO.width / (p["r_p"] * GEO.thickness)
    exact = np.sqrt(g / r) * np.tanh(np.sqrt(r * g) * GEO.length)
    err = [abs(IPMCModel(GEO, n_segments=n).steady_state(1.0, p).current - exact) for n in (10, 20, 40)]
    orders = np.log2(np.array(err[:-1]) / np.array(err[1:]))
    assert np.all(orders > 1.8), orders


# ---- 2. no electrode resistance: every segment alike, exponential current ---------------
def test_step_current_without_electrode_resistance():
    p = REF.replace(rho_s=0.0, R_0=0.0, j_0=0.0)
    H, A = GEO.thickness, GEO.area
    V = 2.0
    t = np.arange(0, 1.0, 1e-3)
    res = IPMCModel(GEO, n_segments=20).simulate(t, np.full_like(t, V), p, segments=True)
    tau_c = p["r_c"] * H * p["c_A"]
    I = V * A / (p["r_p"] * H) + V * A / (p["r_c"] * H) * np.exp(-t / tau_c)
    assert np.max(np.abs(res.current - I)) < 1e-4 * I[0]
    # every segment charges alike
    assert np.ptp(res.charge, axis=1).max() < 1e-9 * np.abs(res.charge).max()


# ---- 3. linear input impedance -------------------------------------------------------
def impedance_exact(p, geo, f):
    s = 2j * np.pi * np.asarray(f)
    r = 2 * p["rho_s"] / geo.width
    y = geo.width * (1 / (p["r_c"] * geo.thickness + 1 / (s * p["c_A"])) + 1 / (p["r_p"] * geo.thickness))
    k = geo.length * np.sqrt(r * y)
    return np.sqrt(r / y) / np.tanh(k)


@pytest.mark.parametrize("n, tol", [(20, 5e-3), (80, 4e-4)])
def test_input_impedance(n, tol):
    p = REF.replace(rho_s=20.0, R_0=0.0, j_0=0.0)
    f = np.logspace(-2, 3, 11)
    Z = IPMCModel(GEO, n_segments=n).linearize(p).impedance(f)
    Z_exact = impedance_exact(p, GEO, f)
    assert np.max(np.abs(Z / Z_exact - 1)) < tol


# ---- 4. uniform curvature: circular arc, also past 90 degrees --------------------------
@pytest.mark.parametrize("alpha_0", [0.13, 2.0, 6.0])
def test_uniform_curvature_is_a_circular_arc(alpha_0):
    p = REF.replace(rho_s=0.0, R_0=0.0, j_0=0.0, beta=0.0, alpha_0=alpha_0)
    V = 3.0
    ss = IPMCModel(GEO, n_segments=20).steady_state(V, p)
    kappa = 12 * alpha_0 * p["c_A"] * V / (p["E"] * GEO.thickness**2)
    L = GEO.length
    np.testing.assert_allclose(ss.curvature, kappa, rtol=1e-12)
    assert ss.tip_x == pytest.approx(np.sin(kappa * L) / kappa, rel=1e-10, abs=1e-15)
    assert ss.tip_y == pytest.approx((1 - np.cos(kappa * L)) / kappa, rel=1e-10)
    assert ss.tip_angle == pytest.approx(kappa * L, rel=1e-12)
    if alpha_0 == 6.0:
        assert kappa * L > np.pi / 2  # the check covers large deflection past 90 degrees


def test_laser_point_inside_a_segment():
    p = REF.replace(rho_s=0.0, R_0=0.0, j_0=0.0, beta=0.0, alpha_0=2.0)
    geo = GEO.replace(laser_position=0.0173)  # not a segment boundary
    ss = IPMCModel(geo, n_segments=20).steady_state(2.0, p)
    kappa = ss.curvature[0]
    assert ss.displacement == pytest.approx((1 - np.cos(kappa * 0.0173)) / kappa, rel=1e-10)


def test_dynamic_laser_point_matches_steady_state():
    geo = GEO.replace(laser_position=0.02)
    model = IPMCModel(geo, n_segments=10)
    p = REF.replace(beta=0.0)
    t = np.arange(0, 12.0, 5e-3)
    res = model.simulate(t, np.full_like(t, 1.0), p)
    ss = model.steady_state(1.0, p)
    assert res.displacement[-1] == pytest.approx(ss.displacement, rel=1e-3)
    assert res.tip_y[-1] == pytest.approx(ss.tip_y, rel=1e-3)
    assert res.displacement[-1] < 0.9 * res.tip_y[-1]


# ---- 5. odd symmetry ----------------------------------------------------------------
def test_odd_symmetry():
    t = np.arange(0, 2.0, 2e-3)
    V = 2.5 * np.sin(2 * np.pi * 1.0 * t) + 0.5
    model = IPMCModel(GEO, n_segments=12)
    a = model.simulate(t, V, segments=True)
    b = model.simulate(t, -V, segments=True)
    for name in ("current", "displacement", "tip_y", "tip_angle", "blocked_force", "charge", "curvature"):
        x, y = getattr(a, name), getattr(b, name)
        np.testing.assert_allclose(y, -x, rtol=1e-9, atol=1e-12 * np.abs(x).max(), err_msg=name)
    np.testing.assert_allclose(b.tip_x, a.tip_x, rtol=1e-12)


# ---- 6. scaling laws ------------------------------------------------------------------
@pytest.mark.parametrize("scale", [(1, 1, 1), (2, 1, 1), (1, 3, 1), (1, 1, 2), (0.5, 2, 0.5)])
def test_scaling_laws(scale):
    p = REF.replace(rho_s=0.0, R_0=0.0, j_0=0.0, beta=0.0)
    geo = Geometry(GEO.length * scale[0], GEO.width * scale[1], GEO.thickness * scale[2])
    V = 0.01  # linear regime, small deflection
    ss = IPMCModel(geo, n_segments=20).steady_state(V, p)
    L, W, H = geo.length, geo.width, geo.thickness
    assert ss.current == pytest.approx(V * W * L / (p["r_p"] * H), rel=1e-12)
    kappa = 12 * p["alpha_0"] * p["c_A"] * V / (p["E"] * H**2)
    np.testing.assert_allclose(ss.curvature, kappa, rtol=1e-12)
    assert ss.tip_y == pytest.approx(kappa * L**2 / 2, rel=1e-5)  # (kappa L)^2/12 from the exact arc
    assert ss.blocked_force == pytest.approx(1.5 * p["alpha_0"] * p["c_A"] * V * W * H / L, rel=1e-12)


def test_scaling_ratios_between_strips():
    p = REF.replace(rho_s=0.0, R_0=0.0, j_0=0.0, beta=0.0)
    a = IPMCModel(GEO).steady_state(0.01, p)
    big = Geometry(2 * GEO.length, 1.5 * GEO.width, 0.5 * GEO.thickness)
    b = IPMCModel(big).steady_state(0.01, p)
    assert b.current / a.current == pytest.approx(2 * 1.5 / 0.5, rel=1e-10)
    assert b.tip_y / a.tip_y == pytest.approx(2**2 / 0.5**2, rel=1e-4)
    assert b.blocked_force / a.blocked_force == pytest.approx(1.5 * 0.5 / 2, rel=1e-10)


# ---- 7. convergence in n ----------------------------------------------------------------
def test_convergence_in_segments():
    t = np.arange(0, 3.0, 2e-3)
    V = 2.0 * np.sign(np.sin(2 * np.pi * 0.5 * t) + 1e-12)
    r20 = IPMCModel(GEO, n_segments=20).simulate(t, V)
    r80 = IPMCModel(GEO, n_segments=80).simulate(t, V)
    for name in ("current", "displacement", "blocked_force"):
        assert nrmse(getattr(r20, name), getattr(r80, name)) < 0.01, name


# ---- first mode and back-relaxation ---------------------------------------------------
def test_first_mode_frequency_and_damping():
    p = REF
    lin = IPMCModel(GEO, n_segments=10).linearize(p)
    E, rho, zeta = p["E"], p["rho_m"], p["zeta"]
    I2 = GEO.width * GEO.thickness**3 / 12
    w1 = 1.8751040687**2 * np.sqrt(E * I2 / (rho * GEO.width * GEO.thickness * GEO.length**4))
    expected = -zeta * w1 + 1j * w1 * np.sqrt(1 - zeta**2)
    poles = lin.poles()
    assert np.min(np.abs(poles - expected)) < 1e-6 * w1
    assert 5 < w1 / (2 * np.pi) < 20  # "a first mode near 10 Hz"


def test_back_relaxation_of_a_charge_step():
    # With rho_s = R_0 = 0 and a fast charging branch the charge steps almost at once;
    # the moment then relaxes to (1 - beta) with time constant tau.
    p = REF.replace(rho_s=0.0, R_0=0.0, j_0=0.0, r_c=0.01, beta=0.3, tau=2.0, zeta=1.0)
    t = np.arange(0, 12.0, 5e-3)
    res = IPMCModel(GEO, n_segments=4).simulate(t, np.full_like(t, 0.5), p, segments=True)
    kappa0 = 12 * p["alpha_0"] * p["c_A"] * 0.5 / (p["E"] * GEO.thickness**2)
    expected = kappa0 * (1 - p["beta"] * (1 - np.exp(-t / p["tau"])))
    late = t > 0.05
    assert np.max(np.abs(res.curvature[late, 0] - expected[late])) < 2e-3 * kappa0


def test_linear_model_matches_small_signal_simulation():
    model = IPMCModel(GEO, n_segments=10)
    lin = model.linearize(REF)
    t = np.arange(0, 10.0, 1e-3)
    f = 0.5
    res = model.simulate(t, 0.01 * np.sin(2 * np.pi * f * t), REF)
    G = lin.frequency_response(f)
    late = t > 8.0
    for name in ("current", "displacement"):
        pred = 0.01 * np.abs(G[name][0]) * np.sin(2 * np.pi * f * t + np.angle(G[name][0]))
        err = np.max(np.abs(getattr(res, name)[late] - pred[late])) / np.max(np.abs(pred))
        assert err < 2e-2, (name, err)  # start-up transient of the slow relaxation remains
    assert lin.dc_gain()["displacement"] == pytest.approx(model.steady_state(0.001, REF).displacement / 0.001, rel=1e-3)


def test_to_control_state_space():
    control = pytest.importorskip("control")
    sys = IPMCModel(GEO, n_segments=6).linearize(REF).to_control()
    assert isinstance(sys, control.StateSpace)
    assert sys.noutputs == len(ipmc_opt.OUTPUTS)


# ---- faradaic branch --------------------------------------------------------------------
def test_faradaic_current_is_sinh_law_without_electrode_resistance():
    p = REF.replace(rho_s=0.0, R_0=0.0)
    for V in (0.5, 2.0, 3.0):
        ss = IPMCModel(GEO, n_segments=5).steady_state(V, p)
        A, H = GEO.area, GEO.thickness
        expected = V * A / (p["r_p"] * H) + A * p["j_0"] * np.sinh(V / p["V_0"])
        assert ss.current == pytest.approx(expected, rel=1e-12)
        assert ss.newton_update < 1e-12


def test_newton_converges_on_square_wave():
    t = np.arange(0, 4.0, 1e-3)
    V = 3.0 * np.sign(np.sin(2 * np.pi * 1.0 * t) + 1e-12)
    res = IPMCModel(GEO).simulate(t, V)
    assert res.newton_update < 1e-5  # the remaining error is of the order of its square (1e-10 V)


def test_continuing_from_final_state_equals_one_run():
    model = IPMCModel(GEO, n_segments=8)
    t = np.arange(0, 2.0, 1e-3)
    V = 1.5 * np.sin(2 * np.pi * t)
    whole = model.simulate(t, V)
    first = model.simulate(t[:1000], V[:1000])
    second = model.simulate(t[1000:], V[1000:], x0=first.final_state)
    np.testing.assert_allclose(np.concatenate((first.displacement, second.displacement)), whole.displacement,
                               rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(np.concatenate((first.current, second.current)), whole.current, rtol=1e-8, atol=1e-14)


def test_fast_first_mode_follows_its_input_at_coarse_sampling():
    # A 10 mm strip has its first mode near 100 Hz; sampled at 10 Hz the mode filter
    # must follow the quasi-static deflection (L-stable), not ring from sample to sample.
    geo = Geometry(10e-3, 5e-3, 0.2e-3)
    model = IPMCModel(geo, n_segments=6)
    t = np.arange(0, 30.0, 0.1)
    coarse = model.simulate(t, np.ones_like(t))
    fine_t = np.arange(0, 30.0, 1e-3)
    fine = model.simulate(fine_t, np.ones_like(fine_t))
    steps = np.sign(np.diff(coarse.displacement[3:]))
    assert np.count_nonzero(np.diff(steps)) <= 1  # rises, then relaxes: no alternation
    np.testing.assert_allclose(coarse.displacement[10:], fine.displacement[::100][10:], rtol=2e-3)


def test_substeps_converge_at_second_order():
    # 100 Hz against a 11 Hz first mode: substeps recover the fine-step response.
    t = np.arange(0, 2.0, 0.01)
    v = np.where(t > 0.2, 1.0, 0.0)
    fine = IPMCModel(GEO, n_segments=8).simulate(np.arange(0, 2.0, 0.0005), np.repeat(v, 20)).displacement[::20]
    err = [nrmse(IPMCModel(GEO, n_segments=8, substeps=k).simulate(t, v).displacement, fine) for k in (1, 2, 4)]
    assert err[0] > 5e-4  # one step per sample is visibly off at omega_1 dt = 0.7
    assert 3.0 < err[0] / err[1] < 5.0 and 3.0 < err[1] / err[2] < 5.0, err
    assert IPMCModel(GEO).suggested_substeps(0.01) == 4 and IPMCModel(GEO).suggested_substeps(1e-3) == 1
