"""Micromanipulator and micropump models, design specs and the design optimisation driver."""

from __future__ import annotations

import json
import math

import casadi as ca
import numpy as np
import pytest

from design import micromanipulator as mm
from design import micropump as mp
from design.optimize import ConstraintSpec, DesignProblem, Variable, optimize, solve_derivative_free
from design.specs import load_spec, parse_quantity, spec_from_mapping
from ipmc_opt import InputError, Parameters

P_REF = Parameters.reference().vector()


# ---- kinematics and hand-computable mechanics ---------------------------------------
def test_tip_position_hand_cases():
    l = 0.02
    x, y = mm.tip_position(0.0, math.radians(30), l)
    assert x == pytest.approx(0.0, abs=1e-15) and y == pytest.approx(l / 2)
    x, y = mm.tip_position(math.radians(30), math.radians(30), l)
    assert x == pytest.approx(l / 2) and y == pytest.approx(l / 2 * math.cos(math.radians(30)))
    # symbolic gives the same numbers
    b = ca.SX.sym("b", 2)
    f = ca.Function("f", [b], list(mm.tip_position(b[0], b[1], l)))
    assert float(f([0.3, -0.2])[1]) == pytest.approx(l * math.sin(-0.2) * math.cos(0.3))


def test_lever_angle_without_hinge_is_arcsin():
    # k_j = 0: the strips sit exactly at their free position, r sin(beta) = y_0.
    beta, res = mm.lever_angle(1e-3, 0.5, 5e-3, 0.0)
    assert beta == pytest.approx(math.asin(0.2), rel=1e-12)
    assert abs(res) < 1e-15


def test_lever_angle_small_angle_limit_and_residual():
    y0, kb, r, kj = 1e-7, 0.3, 5e-3, 2e-6
    beta, res = mm.lever_angle(y0, kb, r, kj)
    assert beta == pytest.approx(2 * r * kb * y0 / (2 * r**2 * kb + kj), rel=1e-8)
    beta, res = mm.lever_angle(1.5e-3, kb, r, kj)  # large angle: Newton converges
    assert abs(res) < 1e-15 * 2 * r * kb * 1.5e-3 * 1e3


def test_manipulator_mechanism_hand_values():
    x = np.array([20e-3, 5e-3, 8e-3, 25e-3])
    s = np.array([1e-3, 0.2, 0.2e-3, 4e-4])
    c = np.array([0.2e-3, 3.0, 6 / 4096, 0.0, 0.0, 0.0, 1e-4, 0.0])
    out = dict(zip(mm.PERFORMANCE, (float(v) for v in mm.mechanism_function()(x, s, P_REF, c))))
    L, W, r, l = x
    assert out["range"] == pytest.approx(math.asin(1e-3 / r))
    assert out["tip_force"] == pytest.approx(2 * r * 0.2e-3 / l)
    m_s = 2000 * W * 0.2e-3 * L
    J2 = 1e-4 * l**2 + 2 * 33 / 140 * m_s * r**2
    J1 = J2 + 2 * m_s * (r**2 + L**2 / 3)
    K = 2 * r**2 * 0.2
    assert out["natural_frequency_inner"] == pytest.approx(math.sqrt(K / J2) / (2 * math.pi))
    assert out["natural_frequency"] == pytest.approx(math.sqrt(K / J1) / (2 * math.pi))
    assert out["resolution"] == pytest.approx(l * 4e-4 / r * 6 / 4096)
    assert out["envelope_length"] == pytest.approx(L + l) and out["envelope_width"] == pytest.approx(2 * r)


def test_membrane_stiffness_and_swept_volume():
    E, t, a, nu = 1.5e6, 150e-6, 2e-3, 0.49
    D = E * t**3 / (12 * (1 - nu**2))
    assert mp.membrane_stiffness(E, t, a, nu) == pytest.approx(16 * math.pi * D / a**2)
    assert mp.swept_volume(2e-3, 100e-6) == pytest.approx(math.pi * 4e-6 * 100e-6 / 4)


def test_pump_mechanism_hand_values():
    x = np.array([2e-3, 150e-6, 20e-3, 5e-3, 0.5, 3.0])
    F, kb = 1e-3, 0.1
    c = np.array([0.2e-3, 1.5e6, 0.49, 100.0, 10.0, 1e11, 5e-14, 1.0])
    out = dict(zip(mp.PERFORMANCE, (float(v) for v in mp.mechanism_function()(x, [F, kb], P_REF, c))))
    k_m = mp.membrane_stiffness(1.5e6, 150e-6, 2e-3, 0.49)
    stroke = 2 * F / (kb + k_m)
    dV = math.pi * 4e-6 * stroke / 4
    C = (math.pi * 4e-6 / 4) ** 2 / (kb + k_m) + 5e-14
    eta = (1 - C * 120.0 / dV) / (1 + 4 * 0.5 * C * 1e11)
    assert out["stroke"] == pytest.approx(stroke)
    assert out["swept_volume"] == pytest.approx(dV)
    assert out["efficiency"] == pytest.approx(eta)
    assert out["flow"] == pytest.approx(0.5 * dV * eta)
    assert out["shutoff_pressure"] == pytest.approx(dV / C - 20.0)
    # at the shut-off back pressure the flow is zero
    c2 = c.copy()
    c2[3] = out["shutoff_pressure"]
    assert float(mp.mechanism_function()(x, [F, kb], P_REF, c2)[0]) == pytest.approx(0.0, abs=1e-20)


def test_pump_relative_gain_is_one_at_dc_and_falls_at_high_frequency():
    g = np.array([20e-3, 5e-3, 0.2e-3, 20e-3, 20e-3])
    f = mp.relative_gain_function(20)
    assert float(f(P_REF, g, 1e-9)[0]) == pytest.approx(1.0, rel=1e-6)
    assert float(f(P_REF, g, 2 * math.pi * 20)[0]) < 0.2


# ---- gradients against central finite differences -----------------------------------
def _fd_check(fun, x0, rel_step=1e-6, rtol=1e-4):
    x0 = np.asarray(x0, dtype=float)
    xs = ca.MX.sym("x", x0.size)
    J = ca.Function("J", [xs], [ca.jacobian(fun(xs), xs)])
    exact = np.asarray(J(x0))
    fd = np.empty_like(exact)
    for i in range(x0.size):
        h = rel_step * x0[i]
        e = np.zeros_like(x0)
        e[i] = h
        fd[:, i] = (np.asarray(fun(x0 + e)).ravel() - np.asarray(fun(x0 - e)).ravel()) / (2 * h)
    scale = np.maximum(np.abs(exact), 1e-12 * np.max(np.abs(exact), axis=1, keepdims=True) + 1e-300)
    assert np.max(np.abs(exact - fd) / scale) < rtol, (exact, fd)


def test_manipulator_chain_gradient_matches_finite_differences():
    dev = mm.Micromanipulator()
    F = mm.performance_function(dev.n)
    c = dev.constants

    def fun(x):
        out = F(x, P_REF, c)
        return ca.vertcat(*out[:-1]) if isinstance(x, ca.MX) else np.array([float(v) for v in out[:-1]])

    _fd_check(fun, [12e-3, 6e-3, 7e-3, 18e-3])


def test_pump_chain_gradient_matches_finite_differences():
    dev = mp.Micropump(n_segments=8)
    F = mp.performance_function(dev.n)
    c = dev.constants()
    keep = [mp.PERFORMANCE.index(k) for k in ("flow", "efficiency", "deflection_ratio", "bandwidth_ratio")]

    def fun(x):
        out = F(x, P_REF, c)
        if isinstance(x, ca.MX):
            return ca.vertcat(*(out[i] for i in keep))
        return np.array([float(out[i]) for i in keep])

    _fd_check(fun, [2.5e-3, 150e-6, 20e-3, 6e-3, 0.7, 2.5], rtol=2e-4)


# ---- specifications ---------------------------------------------------------------------
def test_default_specs_load_in_si():
    s = load_spec("manipulator")
    assert s["requirements"]["range"] == pytest.approx(math.radians(7))
    assert s["drive"]["voltage_max"] == 3.0
    p = load_spec("pump")
    assert p["fluid"]["valve_resistance"] == pytest.approx(1e11)
    assert p["requirements"]["min_efficiency"] == pytest.approx(0.2)


def test_parse_quantity_units_and_errors():
    assert parse_quantity("7 deg", "angle", "k") == pytest.approx(math.radians(7))
    assert parse_quantity("0.2 mm", "length", "k") == pytest.approx(2e-4)
    assert parse_quantity(0.5, "length", "k") == 0.5
    with pytest.raises(InputError, match="unknown unit 'degree'"):
        parse_quantity("7 degree", "angle", "spec.toml: requirements.range")
    with pytest.raises(InputError, match="unknown unit 'mm' for a force"):
        parse_quantity("3 mm", "force", "k")
    with pytest.raises(InputError, match="not a quantity"):
        parse_quantity("seven deg", "angle", "k")


def test_spec_file_errors(tmp_path):
    f = tmp_path / "s.toml"
    f.write_text('[requirements]\nrange = "8 deg"\n')
    assert load_spec("manipulator", f)["requirements"]["range"] == pytest.approx(math.radians(8))
    cases = {
        '[requirements]\nrnage = "8 deg"\n': r"unknown key requirements\.rnage",
        '[requirement]\nrange = "8 deg"\n': r"unknown section \[requirement\]",
        '[requirements]\nrange = "8 grad"\n': r"unknown unit 'grad'",
        '[variables]\nlever_arm = { min = "5 mm", max = "2 mm", start = "3 mm" }\n': r"min < max",
        '[variables]\nlever_arm = { start = "50 mm" }\n': r"outside",
        '[variables]\nlever_arm = { mid = "5 mm" }\n': r"unknown field 'mid'",
        'requirements = 3\n': r"must be a table",
        '[requirements\n': r"not a valid TOML",
    }
    for text, pattern in cases.items():
        f.write_text(text)
        with pytest.raises(InputError, match=pattern):
            load_spec("manipulator", f)
    with pytest.raises(OSError):
        load_spec("manipulator", tmp_path / "missing.toml")
    with pytest.raises(InputError, match="kind"):
        load_spec("hexapod")
    with pytest.raises(InputError, match="exceeds drive.voltage_max"):
        mp.Micropump(spec_from_mapping("pump", {"drive": {"voltage_max": "2 V"}}))


# ---- optimisation -----------------------------------------------------------------------
def test_driver_on_analytic_problem_multipliers_are_sensitivities():
    # max x*y s.t. x + y <= 3, y <= 1 (bound): optimum x = 2, y = 1, both multipliers 1.
    xs = ca.SX.sym("x", 2)
    fun = ca.Function("f", [xs], [xs[0] * xs[1], ca.vertcat(xs[0] + xs[1], xs[0])])
    prob = DesignProblem("toy", [Variable("x", "m", 0.1, 10, 1), Variable("y", "m", 0.1, 1.0, 0.5)], "area", "m^2",
                         "max", [ConstraintSpec("sum", "m", "max", 3.0), ConstraintSpec("x_min", "m", "min", 0.5)],
                         fun)
    r = optimize(prob, verify=False)
    assert r.feasible and r.status == "Solve_Succeeded"
    assert r.objective["value"] == pytest.approx(2.0, rel=1e-7)
    rows = {c.name: c for c in r.constraints}
    assert rows["sum"].active and rows["sum"].multiplier == pytest.approx(1.0, rel=1e-5)
    assert rows["sum"].elasticity == pytest.approx(1.5, rel=1e-5)
    assert not rows["x_min"].active and rows["x_min"].multiplier == 0.0
    assert rows["y_max"].active and rows["y_max"].multiplier == pytest.approx(1.0, rel=1e-5)
    assert not rows["y_min"].active
    # multipliers are sensitivities: re-solve with relaxed bounds
    h = 1e-4
    prob.constraints[0].bound = 3.0 + h
    r2 = optimize(prob, verify=False)
    assert (r2.objective["value"] - r.objective["value"]) / h == pytest.approx(rows["sum"].multiplier, rel=1e-3)
    prob.constraints[0].bound = 3.0
    prob.variables[1].upper = 1.0 + h
    r3 = optimize(prob, verify=False)
    assert (r3.objective["value"] - r.objective["value"]) / h == pytest.approx(rows["y_max"].multiplier, rel=1e-3)
    # and the derivative-free search finds the same optimum
    df = solve_derivative_free(prob, max_iter=200)
    assert df.feasible and df.objective == pytest.approx(r3.objective["value"], rel=1e-3)


def test_multiplier_of_manipulator_range_matches_resolve():
    spec = load_spec("manipulator")
    r = optimize(mm.Micromanipulator(spec).design_problem(), verify=False)
    mult = {c.name: c for c in r.constraints}["range"].multiplier
    h = 1e-4
    r2 = optimize(mm.Micromanipulator(spec.replace("requirements", "range", spec["requirements"]["range"] + h))
                  .design_problem(), verify=False)
    assert (r2.objective["value"] - r.objective["value"]) / h == pytest.approx(mult, rel=2e-2)


def test_manipulator_optimum_meets_spec_and_is_verified_by_simulation():
    dev = mm.Micromanipulator()
    r = optimize(dev.design_problem())
    assert r.feasible and r.status == "Solve_Succeeded"
    rows = {c.name: c for c in r.constraints}
    assert rows["range"].value >= math.radians(7) * (1 - 1e-8)  # +-7 deg on both axes within +-3 V
    for c in r.constraints:
        if c.kind == "min":
            assert c.value >= c.bound * (1 - 1e-7) - 1e-15
        else:
            assert c.value <= c.bound * (1 + 1e-7) + 1e-15
    assert rows["range"].active and rows["range"].multiplier < 0  # a larger range costs bandwidth
    assert r.verified is not None and r.verified.max_violation < 1e-6
    assert r.verified.objective_error < 1e-6
    d = json.loads(r.to_json())
    assert set(d) >= {"objective", "variables", "constraints", "evaluations", "seconds", "verified", "feasible"}
    assert d["objective"] == {"name": "natural_frequency", "value": pytest.approx(r.objective["value"]),
                              "unit": "Hz", "sense": "max"}
    assert "ACTIVE" in str(r)
    # the optimum angle at -3 V is the mirror image (odd symmetry of the strip)
    b = dev.angles(r.x, [-3.0, 3.0])
    assert b[0] == pytest.approx(-b[1], rel=1e-9)


def test_infeasible_manipulator_spec_is_reported_with_conflicts():
    # reach 2 mm at +-7 deg needs l >= 16.4 mm, but 0.5 um per DAC step needs l shorter.
    spec = spec_from_mapping("manipulator", {"requirements": {"resolution": "0.5 um"}})
    r = optimize(mm.Micromanipulator(spec).design_problem())
    assert not r.feasible
    assert r.verified is None
    assert {"reach", "resolution"} <= set(r.conflicting) or {"range", "resolution"} <= set(r.conflicting)
    assert "INFEASIBLE" in str(r)


@pytest.mark.slow
def test_manipulator_gradient_beats_derivative_free():
    r = optimize(mm.Micromanipulator().design_problem(), derivative_free=True, verify=False)
    df = r.derivative_free
    assert df.feasible
    assert r.objective["value"] >= df.objective * (1 - 1e-3)
    assert df.evaluations >= 20 * r.evaluations


@pytest.mark.slow
def test_pump_optimum_verified_by_simulation():
    dev = mp.Micropump()
    r = dev.optimize()
    assert r.feasible
    assert r.verified.max_violation < 1e-5
    assert r.verified.objective_error < 1e-4
    assert r.objective["value"] > 0
    rows = {c.name: c for c in r.constraints}
    assert rows["amplitude_max"].active  # the voltage limit limits the flow
    f_best, q_best = dev.best_frequency(r.x)
    assert f_best == pytest.approx(r.variables["frequency"]["value"], rel=1e-3)
    assert q_best == pytest.approx(r.objective["value"], rel=1e-6)
    # printed in uL/min and mm (issue 12); the JSON keeps SI
    text = str(r)
    assert f"max flow = {r.objective['value'] * 6e10:.6g} uL/min" in text and "m^3/s" not in text
    assert r.to_dict()["objective"]["unit"] == "m^3/s"


def test_pump_flow_falls_with_back_pressure_and_peaks_in_frequency():
    dev = mp.Micropump(n_segments=10)
    d = mp.PumpDesign(2.2e-3, 160e-6, 15e-3, 8e-3, 1.0, 3.0)
    f = np.logspace(-2, 1, 13)
    Q = dev.flow_map(d, f, [0.0, 100.0, 300.0])
    assert np.all(np.diff(Q, axis=1) < 0)
    k = int(np.argmax(Q[:, 1]))
    assert 0 < k < f.size - 1  # interior flow maximum


def test_pump_tracks_book_reference_open_loop():
    dev = mp.Micropump(n_segments=10)
    d = mp.PumpDesign(2.2e-3, 160e-6, 15e-3, 8e-3, 1.0, 3.0)
    tr = dev.track_reference(d, 0.1, 100e-6, periods=2, samples_per_period=100)
    assert not tr.clipped and tr.voltage_amplitude < 3.0
    assert tr.rms_error < 0.05 * 100e-6
    tr = dev.track_reference(d, 0.05, 300e-6, periods=1, samples_per_period=50)
    assert tr.clipped and np.max(np.abs(tr.voltage)) <= 3.0 + 1e-12


def test_manipulator_thickness_is_a_discrete_choice():
    spec = spec_from_mapping("manipulator", {"strip": {"thickness": ["0.1 mm", "0.2 mm"]}})
    dev = mm.Micromanipulator(spec)
    r = dev.optimize()
    per = r.performance["objective_per_thickness"]
    single = [optimize(mm.Micromanipulator(spec.replace("strip", "thickness", [h])).design_problem(), verify=False)
              for h in (1e-4, 2e-4)]
    assert per == pytest.approx([s.objective["value"] for s in single], rel=1e-8)
    k = int(np.argmax(per))
    assert r.variables["strip_thickness"]["value"] == pytest.approx([1e-4, 2e-4][k])
    assert r.objective["value"] == pytest.approx(max(per))
    assert r.evaluations == sum(s.evaluations for s in single)
    assert r.verified.max_violation < 1e-6 and r.x.shape == (4,)


def test_local_infeasibility_is_escaped_by_restarts():
    # min x s.t. cos(8x) >= 0.95 on [0.2, 1]: from x = pi/8 (cos = -1, zero gradient) IPOPT
    # finds the problem locally infeasible; a restart reaches x = (2 pi - acos 0.95) / 8.
    xs = ca.SX.sym("x", 1)
    fun = ca.Function("f", [xs], [xs[0], ca.cos(8 * xs[0])])
    prob = DesignProblem("wavy", [Variable("x", "m", 0.2, 1.0, math.pi / 8)], "x", "m", "min",
                         [ConstraintSpec("wave", "1", "min", 0.95)], fun)
    assert not optimize(prob, verify=False, restarts=0).feasible
    r = optimize(prob, verify=False)
    assert r.feasible and r.converged and r.performance["starts"] >= 2
    assert r.x[0] == pytest.approx((2 * math.pi - math.acos(0.95)) / 8, rel=1e-8)
    assert r.evaluations > optimize(prob, verify=False, restarts=0).evaluations
