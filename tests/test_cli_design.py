"""`ipmc design`: result file, figure, spec errors (exit 2) and infeasible specs (exit 1)."""

from __future__ import annotations

import json

import pytest

from ipmc_cli import main


def _run(argv, capsys):
    rc = main(argv)
    out, err = capsys.readouterr()
    return rc, out, err


def test_design_manipulator_writes_result_and_plot(tmp_path, capsys):
    out, fig = tmp_path / "r.json", tmp_path / "f.png"
    # Gradient-based only by default: no derivative-free comparison unless asked for.
    rc, stdout, err = _run(["design", "manipulator", "--out", str(out), "--plot", str(fig)], capsys)
    assert rc == 0, err
    d = json.loads(out.read_text())
    assert d["feasible"] is True and d["device"] == "manipulator"
    assert set(d["objective"]) == {"name", "value", "unit", "sense"}
    assert set(d["variables"]) == {"strip_length", "strip_width", "lever_arm", "tool_length", "strip_thickness"}
    for c in d["constraints"]:
        assert {"name", "value", "bound", "active", "multiplier"} <= set(c)
    assert d["evaluations"] > 0 and d["seconds"] > 0
    assert d["verified"]["max_violation"] < 1e-6
    assert d["derivative_free"] is None
    assert fig.stat().st_size > 1000 and fig.read_bytes()[:4] == b"\x89PNG"
    assert "natural_frequency" in stdout


@pytest.mark.parametrize("text, needle", [
    ('[requirements]\nrange = "7 degrees"\n', "unknown unit 'degrees'"),
    ('[requirements]\nspeed = "1 Hz"\n', "unknown key requirements.speed"),
    # physically impossible values are bad input (exit 2), not an "infeasible" design (exit 1)
    ("[drive]\ndac_bits = 1e300\n", "drive.dac_bits = 1e+300 is out of range"),
    ("[strip]\nsegments = 2.5\n", "strip.segments = 2.5 is not an integer"),
    ('[mechanism]\ntip_mass = "-1 mg"\n', "mechanism.tip_mass"),
    ("[drive]\ndac_bits = 1" + "0" * 400 + "\n", "too large"),
    ("[drive]\nvoltage_max = " + "[" * 100000 + "]" * 100000 + "\n", "nested too deeply"),
])
def test_bad_spec_exits_2_with_one_line(tmp_path, capsys, text, needle):
    spec = tmp_path / "bad.toml"
    spec.write_text(text)
    out = tmp_path / "r.json"
    rc, _, err = _run(["design", "manipulator", "--spec", str(spec), "--out", str(out)], capsys)
    assert rc == 2
    assert needle in err and "bad.toml" in err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert not out.exists()


def test_missing_spec_file_exits_2(tmp_path, capsys):
    rc, _, err = _run(["design", "pump", "--spec", str(tmp_path / "none.toml"), "--out", str(tmp_path / "r.json")],
                      capsys)
    assert rc == 2 and "none.toml" in err


def test_infeasible_spec_exits_1_naming_conflicts(tmp_path, capsys):
    spec = tmp_path / "hard.toml"
    spec.write_text('[requirements]\nresolution = "0.5 um"\n')
    out = tmp_path / "r.json"
    # The old flag (now the default) still works, with a notice.
    rc, stdout, err = _run(["design", "manipulator", "--spec", str(spec), "--out", str(out),
                            "--no-derivative-free"], capsys)
    assert "--no-derivative-free is the default now" in err
    assert rc == 1
    assert "infeasible" in err and "resolution" in err
    d = json.loads(out.read_text())
    assert d["feasible"] is False and "resolution" in d["conflicting"]
    assert "INFEASIBLE" in stdout


def test_derivative_free_comparison_reports_progress(capsys):
    from design import micromanipulator as mm
    from design.optimize import solve_derivative_free

    res = solve_derivative_free(mm.Micromanipulator().design_problem(), max_iter=4, polish=False, progress=True)
    err = capsys.readouterr().err
    assert res.evaluations > 0
    assert f"derivative-free comparison: done after" in err and f"{res.evaluations} model evaluations" in err
