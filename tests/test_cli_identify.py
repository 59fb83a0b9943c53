"""``ipmc identify`` / ``ipmc validate``: exit statuses, bad input, --force, result file."""

from __future__ import annotations

import json

import numpy as np
import pytest

import ipmc_opt
import ipmc_cli
from identification.data import Experiment, write_csv

TRUE = ipmc_opt.Parameters.reference().replace(c_A=30.0)
GEOM = ipmc_opt.Geometry(length=30e-3, width=5e-3, thickness=0.2e-3)
FAST = ["--free", "c_A", "--n-segments", "4", "--quiet"]

HEADER = "# length_m: 0.030\n# width_m: 0.005\n# thickness_m: 0.0002\n"
GOOD_ROWS = "time_s,voltage_V,current_A\n0.00,0.0,0.0\n0.01,1.0,0.02\n0.02,1.0,0.019\n0.03,1.0,0.018\n"


@pytest.fixture(scope="module")
def data_files(tmp_path_factory):
    folder = tmp_path_factory.mktemp("data")
    t = np.arange(120) * 0.01
    v = np.where(t >= 0.1, 1.5, 0.0)
    res = ipmc_opt.IPMCModel(GEOM, n_segments=4).simulate(t, v, TRUE)
    rng = np.random.default_rng(0)
    exp = Experiment(GEOM, t, v, {"current_A": res.current + 2e-4 * rng.standard_normal(t.size),
                                  "displacement_m": res.displacement + 1.5e-6 * rng.standard_normal(t.size)}, source="step.csv")
    path = folder / "step.csv"
    write_csv(exp, path)
    held = Experiment(GEOM, t, -v, {"current_A": -res.current + 2e-4 * rng.standard_normal(t.size)}, source="held.csv")
    hpath = folder / "held.csv"
    write_csv(held, hpath)
    return path, hpath


def run(argv, capsys):
    status = ipmc_cli.main([str(a) for a in argv])
    out = capsys.readouterr()
    return status, out.out, out.err


def test_identify_writes_result_and_validate_reports_nrmse(data_files, tmp_path, capsys):
    path, held = data_files
    out = tmp_path / "result.json"
    status, stdout, err = run(["identify", path, "--out", out, "--free", "c_A", "--n-segments", "4", "--plot", tmp_path / "fit.png"], capsys)
    assert status == 0, err
    assert "c_A" in stdout and "converged" in stdout
    d = json.loads(out.read_text())
    assert set(d) == {"parameters", "fit", "solver", "warnings", "identifiability", "covariance"}
    assert d["parameters"]["c_A"]["free"] is True and d["parameters"]["r_c"]["free"] is False
    assert d["parameters"]["c_A"]["value"] == pytest.approx(30.0, rel=0.01)
    lo, hi = d["parameters"]["c_A"]["ci95"]
    assert lo < d["parameters"]["c_A"]["value"] < hi
    assert set(d["fit"]["step.csv"]) == {"current_A", "displacement_m"}
    # the true model fitted to noisy data: the residual is the noise (RMS/sigma ~ 1), and the table says so
    for channel in ("current_A", "displacement_m"):
        assert 0.8 < d["fit"]["step.csv"][channel]["rms_over_sigma"] < 1.25
    assert "RMS/sigma" in stdout and "~1: at the noise floor" in stdout
    assert d["solver"]["status"] == "converged"
    assert (tmp_path / "fit.png").stat().st_size > 1000
    assert not list(tmp_path.glob(".*tmp"))  # no temporary file left behind

    vout = tmp_path / "val.json"
    status, stdout, err = run(["validate", out, held, "--out", vout], capsys)
    assert status == 0, err
    assert "held.csv" in stdout and "NRMSE" in stdout
    v = json.loads(vout.read_text())
    assert v["fit"]["held.csv"]["current_A"]["nrmse"] < 0.05
    assert 0.8 < v["fit"]["held.csv"]["current_A"]["rms_over_sigma"] < 1.25 and "RMS/sigma" in stdout
    status, _, err = run(["validate", out, held, "--max-nrmse", "1e-9"], capsys)
    assert status == 1 and "exceeds" in err


def test_existing_result_needs_force(data_files, tmp_path, capsys):
    path, _ = data_files
    out = tmp_path / "result.json"
    out.write_text("keep me")
    status, _, err = run(["identify", path, "--out", out] + FAST, capsys)
    assert status == 2 and "--force" in err and "result.json" in err
    assert out.read_text() == "keep me"
    status, _, err = run(["identify", path, "--out", out, "--force"] + FAST, capsys)
    assert status == 0, err
    assert json.loads(out.read_text())["solver"]["status"] == "converged"


def test_not_converged_exits_1_and_says_so(data_files, tmp_path, capsys):
    path, _ = data_files
    out = tmp_path / "result.json"
    status, _, err = run(["identify", path, "--out", out, "--max-iter", "1", "--start", _start_file(tmp_path)] + FAST, capsys)
    assert status == 1
    assert "did not converge" in err
    assert json.loads(out.read_text())["solver"]["status"] == "max_iterations"


def _start_file(tmp_path):
    p = tmp_path / "start.json"
    p.write_text(json.dumps({"c_A": 80.0}))
    return p


def test_fix_and_start_options(data_files, tmp_path, capsys):
    path, _ = data_files
    out = tmp_path / "result.json"
    status, _, err = run(["identify", path, "--out", out, "--free", "c_A", "--fix", "r_c=26", "--n-segments", "4", "--quiet",
                          "--start", _start_file(tmp_path)], capsys)
    assert status == 0, err
    d = json.loads(out.read_text())
    assert d["parameters"]["r_c"] == {"value": 26.0, "unit": "Ohm*m", "stderr": None, "ci95": None, "free": False}


BAD_FILES = {
    "unreadable": b"\xff\xfe\x00\x81 not text",
    "empty": b"",
    "missing_column": (HEADER + "time_s,current_A\n0,0\n0.01,0.1\n").encode(),
    "no_output": (HEADER + "time_s,voltage_V\n0,0\n0.01,1\n").encode(),
    "unknown_column": (HEADER + "time_s,voltage_V,current_A,temperature_K\n0,0,0,300\n0.01,1,0.1,300\n").encode(),
    "unknown_unit": (HEADER + "time_s,voltage_kV,current_A\n0,0,0\n0.01,1,0.1\n").encode(),
    "non_numeric": (HEADER + "time_s,voltage_V,current_A\n0,0,0\n0.01,one,0.1\n").encode(),
    "non_finite": (HEADER + "time_s,voltage_V,current_A\n0,0,0\n0.01,1,nan\n").encode(),
    "ragged": (HEADER + "time_s,voltage_V,current_A\n0,0,0\n0.01,1\n").encode(),
    "time_not_increasing": (HEADER + "time_s,voltage_V,current_A\n0,0,0\n0.01,1,0.1\n0.005,1,0.1\n").encode(),
    "non_uniform": (HEADER + "time_s,voltage_V,current_A\n0,0,0\n0.01,1,0.1\n0.03,1,0.1\n0.04,1,0.1\n").encode(),
    "geometry_missing": ("# width_m: 0.005\n# thickness_m: 0.0002\n" + GOOD_ROWS).encode(),
}


@pytest.mark.parametrize("case", sorted(BAD_FILES))
def test_bad_input_file_exits_2_without_result(case, data_files, tmp_path, capsys):
    good, _ = data_files
    bad = tmp_path / f"{case}.csv"
    bad.write_bytes(BAD_FILES[case])
    out = tmp_path / "result.json"
    status, stdout, err = run(["identify", good, bad, "--out", out] + FAST, capsys)
    assert status == 2
    assert not out.exists() and not list(tmp_path.glob("*.json*"))
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("ipmc identify: error:")
    assert f"{case}.csv" in lines[0]
    assert "Traceback" not in err


@pytest.mark.parametrize("case", ["non_numeric", "non_finite", "ragged", "time_not_increasing", "unknown_unit"])
def test_bad_input_message_names_the_line(case, tmp_path, capsys):
    bad = tmp_path / f"{case}.csv"
    bad.write_bytes(BAD_FILES[case])
    status, _, err = run(["identify", bad, "--out", tmp_path / "r.json"] + FAST, capsys)
    assert status == 2 and "line" in err


def test_missing_data_file_exits_2(tmp_path, capsys):
    status, _, err = run(["identify", tmp_path / "nope.csv", "--out", tmp_path / "r.json"] + FAST, capsys)
    assert status == 2 and "nope.csv" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "r.json").exists()


@pytest.mark.parametrize("args, needle", [
    (["--free", "c_B"], "c_B"),
    (["--fix", "beta=2"], "beta"),
    (["--fix", "c_A"], "NAME=VALUE"),
    (["--fix", "c_A=abc"], "not a number"),
    (["--sigma", "voltage_V=1"], "voltage_V"),
    (["--plot", "fit.xyz"], "image format"),
    (["--start", "missing.json"], "missing.json"),
])
def test_bad_options_exit_2_without_result(args, needle, data_files, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    good, _ = data_files
    status, _, err = run(["identify", good, "--out", "r.json", "--n-segments", "4", "--quiet"] + args, capsys)
    assert status == 2, err
    assert needle in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "r.json").exists()


def test_out_folder_missing_exits_2(data_files, tmp_path, capsys):
    good, _ = data_files
    status, _, err = run(["identify", good, "--out", tmp_path / "no" / "r.json"] + FAST, capsys)
    assert status == 2 and "does not exist" in err


def test_validate_bad_result_file_exits_2(data_files, tmp_path, capsys):
    _, held = data_files
    bad = tmp_path / "r.json"
    bad.write_text("{not json")
    status, _, err = run(["validate", bad, held], capsys)
    assert status == 2 and "r.json" in err and "line" in err


def test_hdf5_and_mat_files_give_the_csv_result(data_files, tmp_path, capsys):
    from identification.data import read_experiment, write_hdf5, write_mat

    path, _ = data_files
    exp = read_experiment(path)
    write_hdf5(exp, tmp_path / "step.h5")
    write_mat(exp, tmp_path / "step.mat")
    values = []
    for f in (path, tmp_path / "step.h5", tmp_path / "step.mat"):
        out = tmp_path / f"{f.suffix[1:]}.json"
        status, _, err = run(["identify", f, "--out", out] + FAST, capsys)
        assert status == 0, err
        values.append(json.loads(out.read_text())["parameters"]["c_A"]["value"])
    assert values[1] == pytest.approx(values[0], rel=1e-12) and values[2] == pytest.approx(values[0], rel=1e-12)
