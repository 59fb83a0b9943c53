"""Controllers: transfer functions vs hand values, gradient filters vs finite differences, minimum phase."""

import numpy as np
import pytest
from scipy import signal

from ipmc_opt import InputError
from tuning import PI, PID, PID2DOF, LinearController
from tuning.controllers import q_add, q_filter, q_from_z, q_mul, z_from_q

FREQS = np.array([0.01, 0.05, 0.13, 0.3, 0.45])  # fractions of the sampling rate


def test_q_helpers_keep_delays():
    # numpy.polyadd would align at the highest power and shift the delay away.
    assert np.allclose(q_add([0.0, 1.0], [1.0]), [1.0, 1.0])
    assert np.allclose(q_mul([0.0, 0.0, 1.0], [1.0, -0.5]), [0.0, 0.0, 1.0, -0.5])
    b, a = q_from_z([2.0], [1.0, -0.9, 0.0])  # 2 / (z^2 - 0.9 z): two samples of delay
    assert np.allclose(b, [0.0, 0.0, 2.0]) and np.allclose(a, [1.0, -0.9, 0.0])
    num, den = z_from_q(b, a)
    assert np.allclose(num, [0.0, 0.0, 2.0]) and np.allclose(den, [1.0, -0.9, 0.0])
    impulse = np.zeros(5)
    impulse[0] = 1.0
    assert np.allclose(q_filter(b, a, impulse), [0.0, 0.0, 2.0, 1.8, 1.62])
    with pytest.raises(InputError, match="improper"):
        q_from_z([1.0, 0.0, 0.0], [1.0, 0.5])


def test_pi_transfer_function_hand_values():
    num, den = PI(0.18, 0.02, dt=1.0).transfer_function()
    assert np.allclose(num, [0.2, -0.18]) and np.allclose(den, [1.0, -1.0])
    num, den = PI(1.0, 2.0, dt=0.1).transfer_function()  # kp + ki dt / (1 - q^-1)
    assert np.allclose(num, [1.2, -1.0]) and np.allclose(den, [1.0, -1.0])


def test_pid_transfer_function_hand_values():
    c = PID(1.0, 0.5, 0.1, dt=0.01, tf=0.02)
    a, g = 0.02 / 0.03, 0.1 / 0.03
    num, den = c.transfer_function()
    assert np.allclose(num, [1 + 0.005 + g, -(1 + a) - 0.005 * a - 2 * g, a + g])
    assert np.allclose(den, [1.0, -1.0 - a, a])
    # kd = 0 reduces to the PI (same frequency response).
    w = 2 * np.pi * FREQS
    h1 = signal.freqz(*PID(1.0, 0.5, 0.0, dt=0.01).transfer_function(), worN=w)[1]
    h2 = signal.freqz(*PI(1.0, 0.5, dt=0.01).transfer_function(), worN=w)[1]
    assert np.allclose(h1, h2)


def test_pid2dof_hand_values_and_1dof_limit():
    c = PID2DOF(2.0, 1.0, 0.0, b=0.5, c=0.0, dt=0.1, tf=0.0)
    tfs = c.transfer_functions()
    assert np.allclose(tfs["C_r"][0][:2], [2.0 * 0.5 + 0.1, -1.0])
    assert np.allclose(tfs["C_y"][0][:2], [2.1, -2.0])
    same = PID2DOF(2.0, 1.0, 0.3, b=1.0, c=1.0, dt=0.1)
    t2 = same.transfer_functions()
    assert np.allclose(t2["C_r"][0], t2["C_y"][0])
    assert np.allclose(t2["C_y"][0], PID(2.0, 1.0, 0.3, dt=0.1).transfer_function()[0])


def test_linear_controller_parameters_are_the_numerator():
    c = LinearController([0.2, -0.18], [1, -1], dt=0.5)
    assert c.parameter_names == ("b0", "b1")
    num, den = c.transfer_function()
    assert np.allclose(num, [0.2, -0.18]) and np.allclose(den, [1, -1])
    c2 = c.with_parameters([0.3, -0.1])
    assert np.allclose(c2.parameters, [0.3, -0.1]) and np.allclose(c.parameters, [0.2, -0.18])
    with pytest.raises(InputError, match="improper"):
        LinearController([1, 2, 3], [1, -1], dt=1.0)


def _fd_check(ctrl, part_num="C_y", part_den="C_y", key=None):
    w = 2 * np.pi * FREQS
    filters = ctrl.gradient_filters()
    filt = filters if key is None else filters[key]
    rho = ctrl.parameters
    f_hz = FREQS / ctrl.dt
    den_resp = ctrl.frequency_response(f_hz)[part_den]
    for i, (num, den) in enumerate(filt):
        h = 1e-6 * max(1.0, abs(rho[i]))
        plus, minus = rho.copy(), rho.copy()
        plus[i] += h
        minus[i] -= h
        d = (ctrl.with_parameters(plus).frequency_response(f_hz)[part_num]
             - ctrl.with_parameters(minus).frequency_response(f_hz)[part_num]) / (2 * h)
        got = signal.freqz(num, den, worN=w)[1]
        assert np.allclose(got, d / den_resp, rtol=1e-6, atol=1e-8), (type(ctrl).__name__, i)


@pytest.mark.parametrize("ctrl", [PI(0.5, 0.2, dt=0.1), PID(1.0, 0.5, 0.05, dt=0.01, tf=0.02),
                                  LinearController([0.4, -0.3, 0.05], [1.0, -1.2, 0.2], dt=1.0),
                                  LinearController([0.4], [1.0, -0.5, 0.0], dt=1.0)])
def test_gradient_filters_match_finite_differences(ctrl):
    _fd_check(ctrl)


def test_2dof_gradient_filters_match_finite_differences():
    ctrl = PID2DOF(1.0, 0.5, 0.05, b=0.6, c=0.2, dt=0.01, tf=0.02)
    _fd_check(ctrl, "C_r", "C_r", "C_r")   # (1/C_r) dC_r/drho
    _fd_check(ctrl, "C_y", "C_r", "C_y")   # (1/C_r) dC_y/drho


def test_minimum_phase_check():
    assert PI(0.18, 0.02, dt=1.0).is_minimum_phase()
    assert np.allclose(PI(0.18, 0.02, dt=1.0).zeros(), [0.9])
    # Negative integral gain puts the zero at kp/(kp + ki dt) = 2: outside.
    assert not PI(1.0, -0.5, dt=1.0).is_minimum_phase()
    assert not LinearController([1.0, -2.0], [1.0, -1.0], dt=1.0).is_minimum_phase()
    # kp + ki dt = 0: the inverse filter is not causal.
    assert not PI(1.0, -1.0, dt=1.0).is_minimum_phase()
    assert PID(1.0, 0.5, 0.05, dt=0.01).is_minimum_phase()


@pytest.mark.parametrize("ctrl", [PI(0.5, 0.2, dt=0.1), PID(1.0, 0.5, 0.05, dt=0.01),
                                  PID2DOF(1.0, 0.5, 0.05, b=0.6, c=0.2, dt=0.01),
                                  LinearController([0.4, -0.3], [1.0, -1.0, 0.0], dt=1.0)])
def test_runner_and_casadi_update_realise_the_transfer_functions(ctrl):
    rng = np.random.default_rng(1)
    r, y = rng.normal(size=40), rng.normal(size=40)
    tfs = ctrl.transfer_functions()
    expected = (signal.lfilter(*q_from_z(*tfs["C_r"]), r) - signal.lfilter(*q_from_z(*tfs["C_y"]), y))
    runner = ctrl.start()
    got = np.array([runner.step(rk, yk) for rk, yk in zip(r, y)])
    assert np.allclose(got, expected, atol=1e-12)
    f = ctrl.casadi_update()
    s = np.zeros(ctrl.state_size)
    out = []
    for rk, yk in zip(r, y):
        s, u = f(s, rk, yk, ctrl.parameters)
        out.append(float(u))
    assert np.allclose(out, expected, atol=1e-12)


def test_bad_controller_input():
    with pytest.raises(InputError, match="dt"):
        PI(1.0, 1.0, dt=0.0)
    with pytest.raises(InputError, match="not finite"):
        PI(float("nan"), 1.0, dt=1.0)
    with pytest.raises(InputError, match="parameters"):
        PI(1.0, 1.0, dt=1.0).with_parameters([1.0, 2.0, 3.0])
    with pytest.raises(InputError, match="tf"):
        PID(1.0, 1.0, 1.0, dt=0.1, tf=-1.0)


def test_to_dict_is_json_ready():
    import json
    d = json.loads(json.dumps(PID2DOF(1.0, 0.5, 0.05, b=0.6, dt=0.01).to_dict()))
    assert d["type"] == "PID2DOF" and d["parameters"]["b"] == 0.6
    assert set(d["transfer_functions"]) == {"C_r", "C_y"}
