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
