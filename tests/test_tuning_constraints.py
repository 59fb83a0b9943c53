"""Linear constraints on the IFT step (`IFTTuner(constraints=...)`) and the manipulator's integral-time limit."""

import warnings

import numpy as np
import pytest
from scipy import optimize

from ipmc_opt import InputError
from tuning import PI, DiscretePlant, IFTTuner, constrained_step
from tuning.controllers import q_filter, q_from_z
from tuning.criterion import criterion


def test_constrained_step_with_rows_matches_a_reference_qp_solver():
    rng = np.random.default_rng(7)
    M = rng.normal(size=(3, 3))
    R = M @ M.T + 0.1 * np.eye(3)
    g = rng.normal(size=3)
    free = -np.linalg.solve(R, g)
    lo, hi = -2 * np.abs(free) - 1, 2 * np.abs(free) + 1   # the box does not bind
    # A row that cuts the unconstrained step off at half its extent: it must bind.
    A = np.array([[1.0, -2.0, 0.5]]) * np.sign(np.array([1.0, -2.0, 0.5]) @ free)
    b = np.array([0.5 * float(A[0] @ free)])
    d = constrained_step(g, R, 1.0, lo, hi, A, b)
    ref = optimize.minimize(lambda x: 0.5 * x @ R @ x + g @ x, np.zeros(3), jac=lambda x: R @ x + g,
                            bounds=list(zip(lo, hi)), method="SLSQP",
                            constraints=[{"type": "ineq", "fun": lambda x: b[0] - A[0] @ x}],
                            options={"ftol": 1e-15, "maxiter": 500})
    assert ref.success
    assert np.allclose(d, ref.x, atol=1e-6)
    assert float(A[0] @ d) <= b[0] + 1e-15                   # never crossed, not even by rounding
    assert float(A[0] @ d) == pytest.approx(b[0], rel=1e-6)  # and it binds
    # An inactive row changes nothing.
    assert np.allclose(constrained_step(g, R, 1.0, lo, hi, A, np.array([1e6])),
                       constrained_step(g, R, 1.0, lo, hi))


def _oracle_loop():
    plant = DiscretePlant([1.0], [1.0, -0.9], dt=1.0)
    r = np.ones(100)
    td = ([0.2], [1.0, -0.8])
    return plant, r, td, q_filter(*q_from_z(*td), r)


def test_tuner_ends_on_a_binding_constraint_at_the_constrained_optimum():
    # The known-optimum PI case (optimum (0.18, 0.02)) with ki <= 0.6 kp: the optimum is cut off, so the
    # tuned controller must lie on the line and match the constrained optimum a scipy optimiser finds on
    # the noise-free loop.
    plant, r, td, yd = _oracle_loop()

    def J(x):
        e = plant.run(r, PI(x[0], x[1], dt=1.0))
        return criterion(e.y, e.u, yd)

    cons = [({"ki": 1.0, "kp": -0.06}, 0.0)]   # ki <= 0.06 kp; (0.18, 0.02) has ki = 0.111 kp
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        t = IFTTuner(plant, PI(0.1, 0.005, dt=1.0), r, reference_model=td, constraints=cons).fit(20)
    kp, ki = t.controller_.parameters
    assert ki <= 0.06 * kp * (1 + 1e-12)
    ref = optimize.minimize(J, [0.1, 0.005], method="SLSQP",
                            constraints=[{"type": "ineq", "fun": lambda x: 0.06 * x[0] - x[1]}],
                            options={"ftol": 1e-14, "maxiter": 500})
    assert ref.success and ref.x[1] == pytest.approx(0.06 * ref.x[0], rel=1e-6)
    assert J([kp, ki]) <= ref.fun * 1.01
    assert np.allclose([kp, ki], ref.x, rtol=2e-2)
    # Every controller the tuner ran met the constraint.
    for h in t.history_:
        assert h.parameters[1] <= 0.06 * h.parameters[0] * (1 + 1e-12)


def test_constraints_are_checked():
    plant, r, td, _ = _oracle_loop()
    with pytest.raises(InputError, match="violate the constraints"):
        IFTTuner(plant, PI(0.1, 0.01, dt=1.0), r, reference_model=td, constraints=[({"ki": 1.0}, 0.001)]).fit(1)
    with pytest.raises(InputError, match="not a parameter"):
        IFTTuner(plant, PI(0.1, 0.01, dt=1.0), r, reference_model=td, constraints=[({"kd": 1.0}, 1.0)]).fit(1)
    with pytest.raises(InputError, match="must be"):
        IFTTuner(plant, PI(0.1, 0.01, dt=1.0), r, reference_model=td, constraints=[(1.0,)]).fit(1)


def test_integral_time_limit_matches_the_reference_model_pole():
    from tuning.cases.manipulator import DT, TAU_D, integral_time_limit

    coef, upper = integral_time_limit()
    ti = coef["ki"]
    assert coef["kp"] == -1.0 and upper == 0.0
    # With b = 0, kd = 0 the set-point part C_r/C_y = ki dt / (kp (1 - q^-1) + ki dt) has its pole at
    # 1/(1 + dt/Ti); at Ti = Ti_min it is the reference model's pole exp(-dt/tau).
    assert 1.0 / (1.0 + DT / ti) == pytest.approx(np.exp(-DT / TAU_D), rel=1e-12)
    assert 0.18 < ti < TAU_D


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1, 2])
def test_manipulator_two_dof_beats_one_dof_on_dr_and_sp(seed):
    from tuning.cases.manipulator import run

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        res = run("ci", seed)
    c = res.comparison
    assert res.status != "stalled"
    assert c["tuned"]["J_DR"] <= c["alternative"]["J_DR"] and c["tuned"]["J_SP"] < c["alternative"]["J_SP"]
    assert c["tuned"]["J_combined"] < c["alternative"]["J_combined"] < c["start"]["J_combined"]
    p = res.controller_final["parameters"]
    # The DR stage ends on the integral-time limit (it binds: DR alone wants Ti far shorter).
    from tuning.cases.manipulator import integral_time_limit

    assert p["kp"] / p["ki"] == pytest.approx(integral_time_limit()[0]["ki"], rel=1e-3)
    assert 0.0 < p["b"] < 3.0
