"""``ipmc linearize``: the frequency response against a time-domain simulation and python-control,
the state-space export in its three formats, and the output policy."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import ipmc_cli
import ipmc_opt
from ipmc_opt import linear_cli

from conftest import TRUE_PARAMETERS

ARGS = ["--fmin", "0.01", "--fmax", "100", "--points", "41", "--n-segments", "10"]


def _read_response(path: Path) -> dict[str, np.ndarray]:
    lines = [ln for ln in path.read_text().splitlines() if not ln.startswith("#")]
    names = lines[0].split(",")
    table = np.array([[float(v) for v in ln.split(",")] for ln in lines[1:]])
    return {n: table[:, j] for j, n in enumerate(names)}


@pytest.fixture(scope="module")
def run_1v(tmp_path_factory):
    folder = tmp_path_factory.mktemp("linearize")
    out, plot, ss = folder / "fr.csv", folder / "bode.png", folder / "model.npz"
    code = ipmc_cli.main(["linearize", str(TRUE_PARAMETERS), "--voltage", "1", "--out", str(out), "--plot", str(plot),
                          "--ss", str(ss), *ARGS])
    assert code == 0
    return folder, _read_response(out), np.load(ss)


def test_response_matches_a_small_signal_simulation(run_1v):
    # Best alternative to a linearisation: drive the nonlinear model with a small sine about the
    # operating point, starting at the exported steady state, and read amplitude and phase.
    _, fr, ss = run_1v
    params = ipmc_opt.Parameters.from_json(TRUE_PARAMETERS)
    model = ipmc_opt.IPMCModel(ipmc_opt.Geometry(30e-3, 5e-3, 0.2e-3), n_segments=10)
    f0, a = 1.0, 0.02
    t = np.arange(0, 20.0, 1e-3)
    result = model.simulate(t, 1.0 + a * np.sin(2 * np.pi * f0 * t), params, x0=ss["x_op"])
    last = t >= 10.0
    basis = np.column_stack([np.sin(2 * np.pi * f0 * t), np.cos(2 * np.pi * f0 * t), np.ones_like(t), t])[last]
    k = int(np.argmin(np.abs(fr["frequency_Hz"] - f0)))
    assert fr["frequency_Hz"][k] == pytest.approx(f0)
    for channel, column in (("displacement", "displacement_m/V"), ("current", "current_A/V")):
        coef = np.linalg.lstsq(basis, getattr(result, channel)[last], rcond=None)[0]
        gain = np.hypot(coef[0], coef[1]) / a
        phase = np.degrees(np.arctan2(coef[1], coef[0]))
        assert gain == pytest.approx(fr[column][k], rel=5e-3), channel
        expected_phase = (fr[column.split("_")[0] + "_phase_deg"][k] + 180) % 360 - 180
        assert abs(((phase - expected_phase) + 180) % 360 - 180) < 2.0, channel
    # the operating point is the model's own steady state at 1 V
    steady = model.steady_state(1.0, params)
    y = dict(zip(ss["outputs"], ss["y_op"]))
    assert y["displacement"] == pytest.approx(steady.displacement, rel=1e-9)
    assert y["current"] == pytest.approx(steady.current, rel=1e-9)


def test_response_matches_python_control_on_the_export(run_1v):
    control = pytest.importorskip("control")
    _, fr, ss = run_1v
    sys_ = control.ss(ss["A"], ss["B"], ss["C"], ss["D"])
    resp = control.frequency_response(sys_, 2 * np.pi * fr["frequency_Hz"])
    outputs = list(ss["outputs"])
    mag = np.asarray(resp.magnitude)
    for name, column in (("displacement", "displacement_m/V"), ("current", "current_A/V"), ("blocked_force", "blocked_force_N/V")):
        np.testing.assert_allclose(mag[outputs.index(name), 0], fr[column], rtol=1e-9)
    np.testing.assert_allclose(fr["impedance_Ohm"], 1.0 / fr["current_A/V"], rtol=1e-12)
    # the low-frequency end is the DC gain of the linear model, and its resistance
    assert fr["impedance_Ohm"][0] > 2 * fr["impedance_Ohm"][-1], "the double layer should short the strip at high frequency"


def test_state_space_formats_agree(tmp_path, run_1v):
    _, _, npz = run_1v
    from scipy.io import loadmat

    for suffix in (".json", ".mat"):
        code = ipmc_cli.main(["linearize", str(TRUE_PARAMETERS), "--voltage", "1", "--out", str(tmp_path / f"fr{suffix}.csv"),
                              "--ss", str(tmp_path / f"model{suffix}"), *ARGS])
        assert code == 0
    doc = json.loads((tmp_path / "model.json").read_text())
    mat = loadmat(tmp_path / "model.mat")
    for key in ("A", "B", "C", "D", "x_op", "y_op"):
        np.testing.assert_allclose(np.asarray(doc[key]).reshape(npz[key].shape), npz[key], rtol=0, atol=0)
        np.testing.assert_allclose(np.asarray(mat[key]).reshape(npz[key].shape), npz[key], rtol=0, atol=0)
    assert doc["states"][0] == "v_1" and len(doc["states"]) == npz["A"].shape[0]
    assert doc["outputs"] == list(npz["outputs"])
    assert doc["u_op"] == [1.0]


def test_printed_summary_in_human_units(tmp_path, capsys):
    code = ipmc_cli.main(["linearize", str(TRUE_PARAMETERS), "--out", str(tmp_path / "fr.csv"), *ARGS])
    assert code == 0
    out = capsys.readouterr().out
    assert "mm/V" in out and "mA/V" in out and "Ohm" in out and "first mode" in out
    assert "wrote" in out


@pytest.mark.parametrize("extra, message", [
    (["--voltage", "5"], "electrolyse"),
    (["--ss", "model.txt"], "unknown file type"),
    (["--plot", "bode.xyz"], "unknown image format"),
    (["--fmin", "10", "--fmax", "1"], "--fmax"),
    (["--voltage", "nan"], "--voltage"),
])
def test_bad_input_exits_2_and_writes_nothing(tmp_path, capsys, monkeypatch, extra, message):
    monkeypatch.chdir(tmp_path)
    code = ipmc_cli.main(["linearize", str(TRUE_PARAMETERS), "--out", "fr.csv", "--plot", "bode.png", *ARGS, *extra])
    assert code == 2
    assert message in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_existing_output_refused_then_forced(tmp_path, capsys):
    out, plot = tmp_path / "fr.csv", tmp_path / "bode.png"
    out.write_text("keep me\n")
    code = ipmc_cli.main(["linearize", str(TRUE_PARAMETERS), "--out", str(out), "--plot", str(plot), *ARGS])
    assert code == 2 and "--force" in capsys.readouterr().err
    assert out.read_text() == "keep me\n" and not plot.exists()
    code = ipmc_cli.main(["linearize", str(TRUE_PARAMETERS), "--out", str(out), "--plot", str(plot), "--force", *ARGS])
    assert code == 0 and out.read_text().startswith("#") and plot.stat().st_size > 10_000


def test_failure_while_rendering_leaves_no_file(tmp_path, monkeypatch):
    def broken(*args, **kwargs):
        raise RuntimeError("simulated failure while rendering the model file")

    monkeypatch.setattr(linear_cli, "state_space_payload", broken)
    # an unexpected exception is the entry point's internal error (exit 3), after the staged outputs are discarded
    assert ipmc_cli.main(["linearize", str(TRUE_PARAMETERS), "--out", str(tmp_path / "fr.csv"), "--plot",
                          str(tmp_path / "b.png"), "--ss", str(tmp_path / "m.npz"), *ARGS]) == 3
    assert list(tmp_path.iterdir()) == []


def test_identify_result_file_is_accepted(tmp_path):
    # an identify result file (values with unit, stderr, interval, free flag) reads like a parameter file
    params = ipmc_opt.Parameters.from_json(TRUE_PARAMETERS)
    result = {"parameters": {n: {"value": params[n], "unit": params.entries[n].unit, "stderr": 0.01 * abs(params[n]),
                                 "ci95": [0.98 * params[n], 1.02 * params[n]], "free": True} for n in ipmc_opt.PARAM_NAMES},
              "fit": {}, "solver": {"status": "converged"}, "warnings": []}
    path = tmp_path / "result.json"
    path.write_text(json.dumps(result))
    assert ipmc_cli.main(["linearize", str(path), "--out", str(tmp_path / "a.csv"), *ARGS]) == 0
    assert ipmc_cli.main(["linearize", str(TRUE_PARAMETERS), "--out", str(tmp_path / "b.csv"), *ARGS]) == 0
    assert (tmp_path / "a.csv").read_text().splitlines()[2:] == (tmp_path / "b.csv").read_text().splitlines()[2:]
