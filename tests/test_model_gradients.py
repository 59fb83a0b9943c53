"""Exact derivatives of the model against central finite differences."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from ipmc_opt import Geometry, IPMCModel, Parameters
from ipmc_opt.statics import STEADY_OUTPUTS, steady_state_function
from ipmc_opt.linear import linear_system_function

REF = Parameters.reference()
GEO = Geometry.reference().replace(laser_position=0.021)
T = np.arange(0, 0.6, 2e-3)
V = 2.0 * np.sign(np.sin(2 * np.pi * 2.0 * T) + 1e-12)


@pytest.fixture(scope="module")
def model():
    return IPMCModel(GEO, n_segments=6)


def central_difference(f, x, rel=1e-6):
    x = np.asarray(x, dtype=float)
    cols = []
    for j in range(x.size):
        h = rel * max(abs(x[j]), 1e-3)
        xp, xm = x.copy(), x.copy()
        xp[j] += h
        xm[j] -= h
        cols.append((f(xp) - f(xm)) / (2 * h))
    return np.stack(cols, axis=-1)


def assert_jacobian_close(J, J_fd, rtol, x=None):
    """Columns agree to rtol of the largest response to a relative change of any variable.

    Comparing d y / d ln x keeps columns of different units comparable, and a
    structurally zero column (the blocked force does not depend on E) is judged
    against the others instead of against its own rounding noise.
    """
    w = np.ones(J.shape[-1]) if x is None else np.maximum(np.abs(np.asarray(x, dtype=float)), 1e-3)
    scale = np.max(np.abs(J_fd * w))
    err = np.max(np.abs((J - J_fd) * w), axis=0) / scale
    assert np.all(err < rtol), err


@pytest.mark.parametrize("wrt", ["p", "g"])
def test_record_sensitivities_match_finite_differences(model, wrt):
    outputs = ("current", "displacement", "blocked_force")
    f = model.sensitivity_function(T.size, wrt, outputs)
    p, g = REF.vector(), GEO.vector()
    y, dy = f(V[None, :], p, g, 2e-3, np.zeros(model.n_states))
    dy = np.asarray(dy)
    nw = p.size if wrt == "p" else g.size
    sim = model.simulator(T.size)

    def rows(w):
        args = (w, g) if wrt == "p" else (p, w)
        return np.asarray(sim(V[None, :], *args, 2e-3, np.zeros(model.n_states))[0])[[0, 1, 5]]

    J_fd = central_difference(rows, p if wrt == "p" else g)
    np.testing.assert_allclose(np.asarray(y), rows(p if wrt == "p" else g), rtol=1e-12, atol=1e-18)
    for i in range(len(outputs)):
        J = dy[i * nw:(i + 1) * nw].T
        assert_jacobian_close(J, J_fd[i], rtol=2e-6, x=p if wrt == "p" else g)


def test_sensitivity_wrt_inputs_and_initial_state(model):
    n = 40
    t, v = T[:n], V[:n] * 0.5
    p, g = REF.vector(), GEO.vector()
    x0 = np.zeros(model.n_states)
    x0[:model.n] = 0.3  # a charged strip
    fu = model.sensitivity(n, "u", "displacement")
    _, Ju = fu(v[None, :], p, g, 2e-3, x0)
    sim = model.simulator(n)
    J_fd = central_difference(lambda w: np.asarray(sim(w[None, :], p, g, 2e-3, x0)[0])[1], v)
    assert_jacobian_close(np.asarray(Ju), J_fd, rtol=1e-5)
    fx = model.sensitivity(n, "x0", "current")
    _, Jx = fx(v[None, :], p, g, 2e-3, x0)
    J_fd = central_difference(lambda w: np.asarray(sim(v[None, :], p, g, 2e-3, w)[0])[0], x0)
    assert_jacobian_close(np.asarray(Jx)[:, :model.n], J_fd[:, :model.n], rtol=1e-5)


def test_sensitivity_of_the_laser_point_shortcut_agrees():
    geo = Geometry.reference()
    m = IPMCModel(geo, n_segments=5)
    args = (V[None, :60], REF.vector(), geo.vector(), 2e-3, np.zeros(m.n_states))
    y1, d1 = m.sensitivity_function(60, "p", ("displacement",), laser_at_tip=True)(*args)
    y2, d2 = m.sensitivity_function(60, "p", ("displacement",), laser_at_tip=False)(*args)
    np.testing.assert_allclose(np.asarray(y1), np.asarray(y2), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(d1), np.asarray(d2), rtol=1e-9, atol=1e-20)


def test_steady_state_gradients_wrt_geometry_and_voltage():
    f = steady_state_function(8)
    V = ca.SX.sym("V")
    g = ca.SX.sym("g", 5)
    p = REF.vector()
    out = f(V, p, g)
    picks = [STEADY_OUTPUTS.index(k) for k in ("displacement", "tip_angle", "blocked_force", "current", "k_b")]
    expr = ca.vertcat(*[out[i] for i in picks])
    jac = ca.Function("j", [V, g], [expr, ca.jacobian(expr, ca.vertcat(V, g))])
    g0 = GEO.vector()
    J = np.asarray(jac(2.5, g0)[1])
    num = lambda z: np.asarray(jac(z[0], z[1:])[0]).ravel()
    J_fd = central_difference(num, np.concatenate(([2.5], g0)))
    assert_jacobian_close(J, J_fd, rtol=1e-6)


def test_linear_frequency_response_gradient_wrt_length():
    n = 6
    p = ca.MX(REF.vector())
    L = ca.MX.sym("L")
    g = ca.vertcat(L, GEO.width, GEO.thickness, L, L)
    A, B, C, D = linear_system_function(n)(p, g, 0.5)
    dc = D[1, 0] - ca.mtimes(C[1, :], ca.solve(A, B))  # static displacement per volt
    f = ca.Function("f", [L], [dc, ca.gradient(dc, L)])
    val, grad = (float(x) for x in f(0.03))
    h = 1e-7
    fd = (float(f(0.03 + h)[0]) - float(f(0.03 - h)[0])) / (2 * h)
    assert grad == pytest.approx(fd, rel=1e-5)
    assert val > 0


def test_sensitivities_with_substeps():
    m = IPMCModel(GEO, n_segments=4, substeps=3)
    t, v = T[:80], V[:80]
    p, g = REF.vector(), GEO.vector()
    y, dy = m.sensitivity_function(t.size, "p", ("current", "displacement"))(v[None, :], p, g, 2e-3, np.zeros(m.n_states))
    sim = m.simulator(t.size)
    rows = lambda w: np.asarray(sim(v[None, :], w, g, 2e-3, np.zeros(m.n_states))[0])[[0, 1]]
    J_fd = central_difference(rows, p)
    dy = np.asarray(dy)
    for i in range(2):
        assert_jacobian_close(dy[i * 13:(i + 1) * 13].T, J_fd[i], rtol=2e-6, x=p)
