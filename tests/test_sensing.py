"""The strip as a sensor: checks S1-S6 of the sensing specification, gradients and bad input.

The numbered checks (S1 ... S6) are those of the team's sensing specification
(the sensing checks S1-S6 of ipmc_opt/sensing.py), restated in each test's docstring.
"""

from __future__ import annotations

import math
import warnings

import casadi as ca
import numpy as np
import pytest

from ipmc_opt import Geometry, InputError, IPMCModel, Parameters
from ipmc_opt.sensing import (SENSING_OUTPUTS, _context, parse_load, sensing_simulator, sensing_steady_state)

REF = Parameters.reference()
#: No electrode or contact resistance: every segment sees the terminal voltage.
IDEAL = REF.replace(rho_s=0.0, R_0=0.0)


@pytest.fixture(scope="module")
def model() -> IPMCModel:
    return IPMCModel()


def _quiet(fn, *args, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return fn(*args, **kw)


# ---------------------------------------------------------------------------------
# S1: Maxwell reciprocity at DC
# ---------------------------------------------------------------------------------
@pytest.mark.parametrize("r_p, j_0", [(250.0, 2.5), (40.0, 0.0)])
def test_s1_reciprocity_at_dc(model, r_p, j_0):
    """Short-circuit charge per tip displacement = blocked force per volt (with the emf), to 1e-6."""
    p = IDEAL.replace(r_p=r_p, j_0=j_0)
    delta, V = 1e-3, 0.5
    charge_per_m = sensing_steady_state(model, displacement=delta, params=p)["charge"] / delta
    held = sensing_steady_state(model, displacement=0.0, drive=V, params=p)
    blocked_per_volt = -held["force"] / V  # the probe holds the tip: the strip pushes on it with -force
    assert charge_per_m == pytest.approx(blocked_per_volt, rel=1e-6)
    g = model.geometry
    closed_form = 1.5 * p["alpha_0"] * (1 - p["beta"]) * p["c_A"] * g.width * g.thickness / g.length
    assert abs(charge_per_m / closed_form - 1) < 1e-3
    assert abs(blocked_per_volt / closed_form - 1) < 1e-3


def test_s1_reciprocity_fails_when_gamma_s_differs(model):
    """The check can fail: gamma_s = 2 alpha_0 doubles the sensed charge, not the force."""
    delta, V = 1e-3, 0.5
    q = sensing_steady_state(model, displacement=delta, params=IDEAL, gamma_s=2 * IDEAL["alpha_0"])["charge"]
    f = -sensing_steady_state(model, displacement=0.0, drive=V, params=IDEAL)["force"]
    assert (q / delta) / (f / V) == pytest.approx(2.0, rel=1e-9)


def test_s1_time_stepping_settles_on_the_dc_solve(model):
    """Stepping a held displacement (short) and a held-tip drive for 150 s (> 14 tau) ends at the DC values."""
    dt = 0.05
    t = np.arange(0, 150 + dt / 2, dt)
    delta, V = 1e-3, 0.5
    step = np.where(t > 0, 1.0, 0.0)
    sensed = _quiet(model.simulate_sensing, t, displacement=delta * step, params=IDEAL)
    dc = sensing_steady_state(model, displacement=delta, params=IDEAL)
    assert sensed.charge[-1] == pytest.approx(dc["charge"], rel=1e-6)
    assert sensed.force[-1] == pytest.approx(dc["force"], rel=1e-6)
    held = _quiet(model.simulate_sensing, t, displacement=np.zeros_like(t), drive=V * step, params=IDEAL)
    dc_held = sensing_steady_state(model, displacement=0.0, drive=V, params=IDEAL)
    assert held.force[-1] == pytest.approx(dc_held["force"], rel=1e-6)
    assert held.current[-1] == pytest.approx(dc_held["current"], rel=1e-6)


# ---------------------------------------------------------------------------------
# S2: open-circuit voltage after a step of displacement
# ---------------------------------------------------------------------------------
S2_PARAMS = IDEAL.replace(j_0=0.0)


def _vt_after_step(model, delta, params=S2_PARAMS, geometry=None, gamma_s=None, dt=1e-7):
    t = np.arange(3) * dt
    res = _quiet(model.simulate_sensing, t, displacement=[0.0, delta, delta], load="open", params=params,
                 geometry=geometry, gamma_s=gamma_s)
    return res.voltage[1]


def test_s2_instantaneous_open_circuit_voltage(model):
    """V_t(0+) = -gamma_s H (3 delta / (2 L^2)) r_p / (r_c + r_p), independent of W."""
    p, g, delta = S2_PARAMS, model.geometry, 1e-3
    v0 = _vt_after_step(model, delta)
    expected = -p["alpha_0"] * g.thickness * 1.5 * delta / g.length**2 * p["r_p"] / (p["r_c"] + p["r_p"])
    # the continuum formula uses 3 E I / L^3 for the discrete stiffness: 1/(4 n^2) = 6e-4 apart at n = 20
    assert v0 < 0
    assert abs(v0 / expected - 1) < 1e-3
    ctx = _context(p.vector(), g.vector(), [p["alpha_0"], 0.0], model.n, "displacement", True)
    mean_kappa = float(ctx.k_d) * delta * sum(float(w) for w in ctx.w) / (model.n * float(ctx.EI))
    discrete = -p["alpha_0"] * g.thickness * mean_kappa * p["r_p"] / (p["r_c"] + p["r_p"])
    assert v0 == pytest.approx(discrete, rel=1e-5)  # 1e-7 s of charging has passed at the first sample
    assert _vt_after_step(model, delta, geometry=g.replace(width=3 * g.width)) == pytest.approx(v0, rel=1e-9)


def test_s2_decay_is_two_exponentials(model):
    """After the step V_t decays to 0 as A exp(-t/T_1) + B exp(-t/tau), T_1 = (r_c + r_p) H c_A."""
    p, g, delta = S2_PARAMS, model.geometry, 1e-3
    dt = 0.01
    t = np.arange(0, 80 + dt / 2, dt)
    res = _quiet(model.simulate_sensing, t, displacement=np.where(t > 0, delta, 0.0), load="open", params=p)
    v0 = res.voltage[1]
    T1 = (p["r_c"] + p["r_p"]) * g.thickness * p["c_A"]
    k = slice(2, None)
    basis = np.column_stack([np.exp(-t[k] / T1), np.exp(-t[k] / p["tau"])])
    coef, *_ = np.linalg.lstsq(basis, res.voltage[k], rcond=None)
    worst = np.max(np.abs(basis @ coef - res.voltage[k]))
    assert worst < 1e-3 * abs(v0), f"two-exponential fit off by {worst / abs(v0):.2e} of V_t(0+)"
    assert abs(res.voltage[-1]) < 1e-3 * abs(v0)
    # the fit is not trivially good: with tau replaced by 2 tau it fails
    wrong = np.column_stack([np.exp(-t[k] / T1), np.exp(-t[k] / (2 * p["tau"]))])
    c2, *_ = np.linalg.lstsq(wrong, res.voltage[k], rcond=None)
    assert np.max(np.abs(wrong @ c2 - res.voltage[k])) > 1e-2 * abs(v0)


# ---------------------------------------------------------------------------------
# S3: scaling
# ---------------------------------------------------------------------------------
def test_s3_scaling(model):
    """DC charge per displacement ~ W H / L, V_t(0+) per displacement ~ H / L^2, both ~ gamma_s."""
    g0 = Geometry.reference()
    delta = 1e-4

    def charge(g, gamma_s=None):
        return sensing_steady_state(model, displacement=delta, params=IDEAL, geometry=g, gamma_s=gamma_s)["charge"]

    def volt(g, gamma_s=None):
        return _vt_after_step(model, delta, geometry=g, gamma_s=gamma_s)

    q0, v0 = charge(g0), volt(g0)
    for change, q_ratio, v_ratio in [({"length": 2 * g0.length}, 0.5, 0.25), ({"width": 2 * g0.width}, 2.0, 1.0),
                                     ({"thickness": 2 * g0.thickness}, 2.0, 2.0)]:
        g = g0.replace(**change)
        assert charge(g) / q0 == pytest.approx(q_ratio, rel=1e-9), change
        assert volt(g) / v0 == pytest.approx(v_ratio, rel=1e-5), change
    a = IDEAL["alpha_0"]
    assert charge(g0, 3 * a) / q0 == pytest.approx(3.0, rel=1e-9)
    assert volt(g0, 3 * a) / v0 == pytest.approx(3.0, rel=1e-5)


# ---------------------------------------------------------------------------------
# S4: actuation unchanged
# ---------------------------------------------------------------------------------
def test_s4_actuation_unchanged(model):
    """Actuation with the emf (gamma_s = alpha_0) within 1e-3 of the model without it (gamma_s = 0)."""
    t = np.arange(0, 10, 0.005)
    V = np.where(t < 4, np.where(t > 0.2, 1.0, 0.0), np.sin(2 * np.pi * 0.5 * (t - 4)))
    with_emf = model.simulate_sensing(t, drive=V)
    without = model.simulate_sensing(t, drive=V, gamma_s=0.0)
    for name in ("current", "displacement", "charge"):
        a, b = getattr(with_emf, name), getattr(without, name)
        change = np.max(np.abs(a - b)) / np.max(np.abs(b))
        assert 1e-6 < change < 1e-3, f"{name}: relative change {change:.2e}"
    # and gamma_s = 0 is the actuation model itself: same circuit, small-deflection beam at s_d
    act = model.simulate(t, V)
    assert np.max(np.abs(without.current - act.current)) < 1e-9 * np.max(np.abs(act.current))
    # the small-deflection deflection differs from the arc chain by the geometric nonlinearity (~0.3 % at 1 V)
    assert np.max(np.abs(without.displacement - act.displacement)) < 1e-2 * np.max(np.abs(act.displacement))


# ---------------------------------------------------------------------------------
# S5: convergence in n
# ---------------------------------------------------------------------------------
@pytest.mark.slow
def test_s5_convergence_in_n():
    """n = 20 within 1 % of n = 80 for the sensing outputs (short, open, imposed force)."""
    t = np.arange(0, 3, 0.005)
    d = 0.5e-3 * np.sin(2 * np.pi * 0.5 * t)
    F = 2e-6 * np.sin(2 * np.pi * 0.5 * t)
    out = {}
    for n in (20, 80):
        m = IPMCModel(n_segments=n)
        out[n] = (m.simulate_sensing(t, displacement=d), m.simulate_sensing(t, displacement=d, load="open"),
                  m.simulate_sensing(t, force=F, load=1e4))
    for k, names in enumerate([("current", "charge", "force"), ("voltage",), ("current", "voltage", "displacement")]):
        for name in names:
            fine, coarse = getattr(out[80][k], name), getattr(out[20][k], name)
            err = np.max(np.abs(coarse - fine)) / np.max(np.abs(fine))
            assert err < 1e-2, f"record {k} {name}: n=20 is {100 * err:.2g} % off n=80"


# ---------------------------------------------------------------------------------
# S6: odd symmetry
# ---------------------------------------------------------------------------------
def test_s6_odd_symmetry(model):
    """delta -> -delta flips current, voltage and charge (faradaic branch included); so does drive -> -drive."""
    t = np.arange(0, 2, 0.005)
    d = 0.8e-3 * np.sin(2 * np.pi * 0.7 * t) + 0.3e-3 * (t > 0.5)
    for load in ("short", "open", 1e6):
        a = _quiet(model.simulate_sensing, t, displacement=d, load=load)
        b = _quiet(model.simulate_sensing, t, displacement=-d, load=load)
        for name in ("current", "voltage", "charge", "force"):
            x, y = getattr(a, name), getattr(b, name)
            scale = np.max(np.abs(x))
            if (load, name) in (("open", "current"), ("short", "voltage")):
                assert scale == 0.0  # open circuit: no current; short circuit: no voltage, exactly
                continue
            assert scale > 0
            assert np.max(np.abs(x + y)) <= 1e-12 * scale, (load, name)
    V = 1.5 * np.sin(2 * np.pi * 0.5 * t)
    a = _quiet(model.simulate_sensing, t, displacement=d, drive=V, load=10.0)
    b = _quiet(model.simulate_sensing, t, displacement=-d, drive=-V, load=10.0)
    assert np.max(np.abs(a.current + b.current)) <= 1e-12 * np.max(np.abs(a.current))


# ---------------------------------------------------------------------------------
# Loads and outputs
# ---------------------------------------------------------------------------------
def test_finite_load_between_short_and_open(model):
    """A finite load interpolates: tiny R_L gives the short-circuit current, huge R_L the open voltage."""
    t = np.arange(0, 2, 0.005)
    d = 0.5e-3 * np.sin(2 * np.pi * 0.5 * t)
    short = model.simulate_sensing(t, displacement=d)
    opened = model.simulate_sensing(t, displacement=d, load="open")
    small = model.simulate_sensing(t, displacement=d, load=1e-6)
    big = model.simulate_sensing(t, displacement=d, load=1e12)
    assert np.max(np.abs(small.current - short.current)) < 1e-6 * np.max(np.abs(short.current))
    assert np.max(np.abs(big.voltage - opened.voltage)) < 1e-6 * np.max(np.abs(opened.voltage))
    assert np.all(short.voltage == 0.0)
    # terminal voltage of a load is -R_L I (no source)
    mid = model.simulate_sensing(t, displacement=d, load=50.0)
    np.testing.assert_allclose(mid.voltage, -50.0 * mid.current, rtol=1e-12, atol=0)
    # signs of the specification: +delta -> positive short-circuit charge, negative open-circuit voltage
    up = np.where(t > 0, 1e-3, 0.0)
    assert _quiet(model.simulate_sensing, t, displacement=up).charge[-1] > 0
    assert _quiet(model.simulate_sensing, t, displacement=up, load="open").voltage[1] < 0


def test_imposed_force_shows_the_resonance(model):
    """An imposed force is filtered by the first mode: a step rings at f_1 in displacement and current."""
    t = np.arange(0, 1.0, 1e-3)
    F = np.where(t > 0, 2e-6, 0.0)
    res = model.simulate_sensing(t, force=F)
    k_d = float(_context(REF.vector(), model.geometry.vector(), [REF["alpha_0"], 0.0], model.n, "force", False).k_d)
    static = 2e-6 / k_d
    assert np.max(res.displacement) > 1.5 * static  # overshoot of a lightly damped mode (zeta = 0.1)
    zero_crossings = np.flatnonzero(np.diff(np.sign(res.displacement[100:] - np.mean(res.displacement[500:]))))
    f1 = model.first_mode_frequency() / (2 * np.pi)
    period = 2 * np.mean(np.diff(zero_crossings[:6])) * 1e-3
    assert 1 / period == pytest.approx(f1 * math.sqrt(1 - 0.1**2), rel=0.03)
    np.testing.assert_array_equal(res.force, F)


def test_nonzero_start_is_the_dc_equilibrium(model):
    """A record starting at delta(0) != 0 starts from the DC equilibrium: a constant record stays constant."""
    t = np.arange(0, 1, 0.01)
    res = model.simulate_sensing(t, displacement=np.full_like(t, 1e-3))
    dc = sensing_steady_state(model, displacement=1e-3)
    np.testing.assert_allclose(res.charge, dc["charge"], rtol=1e-12)
    np.testing.assert_allclose(res.force, dc["force"], rtol=1e-12)
    assert np.max(np.abs(res.current)) < 1e-15


def test_params_mapping_may_hold_gamma_s(model):
    """gamma_s defaults to alpha_0 and may come in the params mapping."""
    t = np.arange(0, 0.5, 0.01)
    d = np.where(t > 0, 1e-4, 0.0)
    base = _quiet(model.simulate_sensing, t, displacement=d)
    assert base.gamma_s == REF["alpha_0"]
    other = _quiet(model.simulate_sensing, t, displacement=d, params={"alpha_0": 0.2, "gamma_s": 0.26})
    assert other.gamma_s == 0.26
    assert _quiet(model.simulate_sensing, t, displacement=d, params={"alpha_0": 0.2}).gamma_s == 0.2


# ---------------------------------------------------------------------------------
# Gradients against central differences
# ---------------------------------------------------------------------------------
@pytest.mark.parametrize("mode, open_circuit", [("displacement", False), ("displacement", True), ("force", False)])
def test_gradients_match_central_differences(mode, open_circuit):
    """d(current, voltage, charge, force, displacement)/d(p, gamma_s, R_L) of the record vs central differences."""
    n, N, dt = 8, 40, 0.01
    sim = sensing_simulator(n, 2, N, mode, open_circuit)
    t = np.arange(N) * dt
    x = (0.4e-3 if mode == "displacement" else 3e-6) * np.sin(2 * np.pi * 2 * t + 0.3)
    U = np.vstack([0.2 * np.sin(2 * np.pi * 3 * t) if not open_circuit else np.zeros(N), x, np.append(x[1:], x[-1])])
    g = Geometry.reference().vector()
    w0 = np.concatenate([REF.vector(), [0.15, 0.0 if open_circuit else 20.0]])
    w = ca.MX.sym("w", w0.size)
    Y = sim(U, w[:13], g, w[13:], dt)[:5, :]
    f = ca.Function("f", [w], [ca.vec(Y), ca.jacobian(ca.vec(Y), w)])
    y0, J = (np.asarray(v) for v in f(w0))
    y0 = y0.ravel()
    scale = np.maximum(np.abs(y0).reshape(N, 5).max(axis=0), 1e-300)  # per output, column-major vec
    checked = 0
    for j in range(w0.size):
        if w0[j] == 0:
            continue
        h = 1e-6 * abs(w0[j])
        wp, wm = w0.copy(), w0.copy()
        wp[j] += h
        wm[j] -= h
        fd = (np.asarray(f(wp)[0]).ravel() - np.asarray(f(wm)[0]).ravel()) / (2 * h)
        err = np.abs(J[:, j] - fd).reshape(N, 5).max(axis=0) * abs(w0[j]) / scale
        assert np.all(err < 1e-5), f"parameter {j}: relative derivative errors {err}"
        checked += 1
    assert checked >= 14
    assert np.max(np.abs(J[:, 13])) > 0  # the outputs do depend on gamma_s


# ---------------------------------------------------------------------------------
# Bad input
# ---------------------------------------------------------------------------------
def test_bad_input(model):
    t = np.arange(0, 0.1, 0.01)
    d = np.zeros_like(t)
    cases = [
        (dict(displacement=d, load="shrt"), "load"),
        (dict(displacement=d, load=-5.0), ">= 0"),
        (dict(displacement=d, load=float("nan")), "load"),
        (dict(displacement=d, load=True), "load"),
        (dict(displacement=d, force=d), "either"),
        (dict(), "nothing drives"),
        (dict(displacement=d, drive=d, load="open"), "closed circuit"),
        (dict(displacement=np.append(d[:-1], np.nan)), "not finite"),
        (dict(displacement=d[:-1]), "shape"),
        (dict(displacement=np.full_like(t, 20e-3)), "small-deflection"),
        (dict(displacement=d, params={"gamma_s": -1.0}), "gamma_s"),
    ]
    for kwargs, words in cases:
        with pytest.raises(InputError, match=words):
            model.simulate_sensing(t, **kwargs)
    with pytest.warns(RuntimeWarning, match=r"5 mm, 16.7 %"):
        model.simulate_sensing(t, displacement=np.full_like(t, 5e-3))
    with pytest.warns(RuntimeWarning, match="f_1"):
        tt = np.arange(0, 1, 1e-3)
        model.simulate_sensing(tt, displacement=1e-4 * np.sin(2 * np.pi * 5 * tt))
    assert parse_load("short") == 0 and parse_load("open") == math.inf and parse_load("1e7") == 1e7
    assert SENSING_OUTPUTS[:5] == ("current", "voltage", "charge", "force", "displacement")


# ---------------------------------------------------------------------------------
# ipmc simulate sense
# ---------------------------------------------------------------------------------
SENSE = ["simulate", "sense", "--duration", "2", "--rate", "100", "--n-segments", "6"]


def _cli(argv, capsys):
    import ipmc_cli

    status = ipmc_cli.main([str(a) for a in argv])
    out = capsys.readouterr()
    return status, out.out, out.err


def _read_record(path):
    lines = path.read_text().splitlines()
    meta = dict(ln[2:].split(": ", 1) for ln in lines if ln.startswith("# "))
    body = [ln for ln in lines if not ln.startswith("#")]
    header = body[0].split(",")
    table = np.array([[float(x) for x in ln.split(",")] for ln in body[1:]])
    return meta, {name: table[:, j] for j, name in enumerate(header)}


def test_cli_sense_writes_a_sensing_record_matching_the_api(tmp_path, capsys):
    out = tmp_path / "sense.csv"
    status, text, err = _cli(SENSE + ["--displacement", "sine", "--amplitude", "4e-4", "--load", "open",
                                      "--out", out], capsys)
    assert status == 0, err
    assert "peak terminal voltage" in text and "uV" in text
    meta, cols = _read_record(out)
    assert meta["mode"] == "sensing" and meta["load_ohm"] == "inf" and float(meta["load_position_m"]) == 0.03
    assert list(cols) == ["time_s", "imposed_displacement_m", "terminal_voltage_V", "reaction_force_N"]
    t = np.arange(201) / 100.0
    d = 4e-4 * np.sin(2 * np.pi * 0.5 * t)
    api = IPMCModel(n_segments=6).simulate_sensing(t, displacement=d, load="open")
    np.testing.assert_allclose(cols["terminal_voltage_V"], api.voltage, rtol=1e-12, atol=0)
    # the record feeds back in as a displacement input, with a load in ohms and gamma_s set
    again = tmp_path / "again.csv"
    status, _, err = _cli(SENSE + ["--displacement", "csv", "--input", out, "--load", "1e7", "--set", "gamma_s=0.26",
                                   "--out", again], capsys)
    assert status == 0, err
    meta2, cols2 = _read_record(again)
    assert float(meta2["load_ohm"]) == 1e7 and "gamma_s = 0.26" in meta2["sample"]
    api2 = IPMCModel(n_segments=6).simulate_sensing(t, displacement=d, load=1e7, gamma_s=0.26)
    np.testing.assert_allclose(cols2["current_A"], api2.current, rtol=1e-9, atol=1e-30)


@pytest.mark.parametrize("extra, words", [
    (["--load", "shrt"], "load = 'shrt' is not known"),
    (["--load", "-1"], ">= 0 Ohm"),
    (["--amplitude", "0.02"], "small-deflection"),
    (["--displacement", "csv"], "needs --input"),
    (["--set", "gamma_s=-2"], "gamma_s"),
    (["--set", "gamma=1"], "--set"),
])
def test_cli_sense_bad_input_exits_2_and_writes_nothing(tmp_path, capsys, extra, words):
    out = tmp_path / "sense.csv"
    status, _, err = _cli(SENSE + extra + ["--out", out], capsys)
    assert status == 2
    assert words in err and len(err.strip().splitlines()) == 1
    assert not out.exists()


@pytest.mark.parametrize("text, words", [
    ("time_s,imposed_displacement_m\n0,0\n0.01,1e-4\n", "needs a '# mode: sensing' line"),
    ("# mode: actuation\ntime_s,imposed_displacement_m\n0,0\n0.01,1e-4\n", "is not a sensing record"),
    ("# mode: sensing\ntime_s,imposed_displacement_m\n0,0\n0.01\n", "line 4: 1 values for 2 columns"),
    ("# mode: sensing\ntime_s,voltage_V\n0,0\n0.01,1\n", "missing column 'imposed_displacement_m'"),
    ("# mode: sensing\ntime_s,imposed_displacement_mm\n0,0\n0.01,x\n", "line 4"),
    ("# mode: sensing\ntime_s,imposed_displacement_furlong\n0,0\n0.01,1\n", "unknown unit"),
])
def test_cli_sense_csv_input_errors(tmp_path, capsys, text, words):
    bad = tmp_path / "in.csv"
    bad.write_text(text)
    status, _, err = _cli(SENSE + ["--displacement", "csv", "--input", bad, "--out", tmp_path / "o.csv"], capsys)
    assert status == 2 and words in err
    assert not (tmp_path / "o.csv").exists()


def test_cli_sense_warns_with_the_number(tmp_path, capsys):
    status, _, err = _cli(SENSE + ["--amplitude", "4.5e-3", "--out", tmp_path / "o.csv"], capsys)
    assert status == 0
    assert "warning: the imposed displacement reaches 4.5 mm, 15 %" in err
