"""Geometry and Parameters objects, bad input, and ``ipmc simulate``."""

from __future__ import annotations

import json

import numpy as np
import pytest

import ipmc_cli
from ipmc_opt import PARAM_NAMES, Geometry, InputError, IPMCModel, Parameters
from ipmc_opt.fileio import read_waveform_csv

REF = Parameters.reference()


# ---- Parameters ---------------------------------------------------------------------
def test_reference_values_and_units():
    # the mapping holds the 13 vector entries, then the sensing coupling (not in the vector)
    assert tuple(REF) == PARAM_NAMES + ("gamma_s",) and REF.vector().size == len(PARAM_NAMES)
    assert REF["c_A"] == 36.0 and REF["E"] == 0.2e9 and REF["beta"] == 0.2
    assert REF.units["r_c"] == "Ohm*m"
    assert REF.entries["beta"].transform == "linear" and REF.entries["c_A"].transform == "log"


def test_replace_returns_a_new_set():
    p = REF.replace(alpha_0=0.1, V_0=0.45)
    assert p["alpha_0"] == 0.1 and p["V_0"] == 0.45
    assert REF["alpha_0"] == 0.13
    assert p.vector()[PARAM_NAMES.index("V_0")] == 0.45


def test_json_round_trip_keeps_everything(tmp_path):
    p = REF.replace(tau=5.0).with_only_free(["c_A", "tau"]).with_bounds("tau", 1.0, 20.0)
    path = tmp_path / "p.json"
    p.to_json(path)
    q = Parameters.from_json(path)
    assert q.to_dict() == p.to_dict()
    assert q.free_names == ("c_A", "tau")
    assert Parameters.from_json(p.to_json()).to_dict() == p.to_dict()


def test_from_dict_accepts_values_and_result_files():
    q = Parameters.from_dict({"c_A": 40.0})
    assert q["c_A"] == 40.0 and q["r_c"] == REF["r_c"]
    result = {"parameters": {"c_A": {"value": 30.0, "unit": "F/m^2", "stderr": 1.0, "free": True}}}
    assert Parameters.from_dict(result)["c_A"] == 30.0


def test_printed_table_lists_every_parameter():
    text = str(REF)
    for name in PARAM_NAMES:
        assert name in text
    assert "F/m^2" in text and "free" in text.splitlines()[0]


@pytest.mark.parametrize("name, value, fragment", [
    ("r_c", 0.0, "r_c = 0.0 is out of range"), ("c_A", -1.0, "c_A = -1.0"), ("r_p", -5.0, "r_p"),
    ("beta", 1.0, "[0, 1)"), ("beta", -0.1, "beta"), ("rho_s", -1.0, "rho_s"), ("R_0", -0.5, "R_0"),
    ("E", float("nan"), "E = nan"), ("tau", float("inf"), "tau"),
])
def test_out_of_range_parameters_name_value_and_range(name, value, fragment):
    with pytest.raises(InputError, match=None) as exc:
        REF.replace(**{name: value})
    assert fragment in str(exc.value)
    assert "allowed" in str(exc.value)


def test_unknown_names_and_units_are_refused():
    with pytest.raises(InputError, match="unknown parameter 'alpha'"):
        REF.replace(alpha=1.0)
    with pytest.raises(InputError, match="unit"):
        Parameters.from_dict({"c_A": {"value": 36.0, "unit": "uF/cm^2"}})
    with pytest.raises(KeyError, match="unknown parameter"):
        REF["nope"]


def test_zero_resistances_that_are_physical_limits_are_allowed():
    p = REF.replace(rho_s=0.0, R_0=0.0, j_0=0.0, beta=0.0)
    assert p["rho_s"] == 0.0


# ---- Geometry ------------------------------------------------------------------------
def test_geometry_defaults_and_replace():
    g = Geometry(30e-3, 5e-3, 0.2e-3)
    assert g.laser_position == g.length and g.force_position == g.length
    h = g.replace(length=40e-3)
    assert h.laser_position == 40e-3
    k = Geometry(30e-3, 5e-3, 0.2e-3, laser_position=20e-3).replace(length=40e-3)
    assert k.laser_position == 20e-3
    assert Geometry.from_dict(g.to_dict()) == g


@pytest.mark.parametrize("kwargs, fragment", [
    (dict(length=0.0, width=5e-3, thickness=2e-4), "length = 0.0"),
    (dict(length=3e-2, width=-5e-3, thickness=2e-4), "width = -0.005"),
    (dict(length=3e-2, width=5e-3, thickness=float("nan")), "thickness = nan"),
    (dict(length=3e-2, width=5e-3, thickness=2e-4, laser_position=0.04), "beyond the free length"),
])
def test_bad_geometry(kwargs, fragment):
    with pytest.raises(InputError) as exc:
        Geometry(**kwargs)
    assert fragment in str(exc.value)


def test_geometry_missing_from_dict():
    with pytest.raises(InputError, match="thickness_m"):
        Geometry.from_dict({"length_m": 0.03, "width_m": 0.005})


# ---- simulate() bad input: raised before any CasADi call --------------------------------
@pytest.fixture()
def guarded_model(monkeypatch):
    model = IPMCModel(Geometry.reference(), n_segments=4)

    def no_casadi(*args, **kwargs):
        raise AssertionError("a CasADi function was built or called before the input was checked")

    monkeypatch.setattr(model, "simulator", no_casadi)
    return model


@pytest.mark.parametrize("t, v, fragment", [
    (np.array([0.0, 0.1, 0.3, 0.4]), np.zeros(4), "not uniform"),
    (np.array([0.0, 0.1, 0.1, 0.2]), np.zeros(4), "not increasing"),
    (np.array([0.0, 0.2, 0.1, 0.3]), np.zeros(4), "not increasing"),
    (np.linspace(0, 1, 5), np.array([0, 1, np.nan, 1, 0.0]), "voltage[2] = nan"),
    (np.linspace(0, 1, 5), np.array([0, 1, np.inf, 1, 0.0]), "voltage[2] = inf"),
    (np.linspace(0, 1, 5), np.zeros(4), "must match"),
    (np.array([0.0]), np.array([0.0]), "at least 2"),
    (np.zeros((2, 3)), np.zeros((2, 3)), "1-D"),
])
def test_simulate_rejects_bad_records(guarded_model, t, v, fragment):
    with pytest.raises(InputError) as exc:
        guarded_model.simulate(t, v)
    assert fragment in str(exc.value)


def test_simulate_rejects_bad_state_and_parameters(guarded_model):
    t = np.linspace(0, 1, 11)
    with pytest.raises(InputError, match="x0 must be 16"):
        guarded_model.simulate(t, np.zeros(11), x0=np.zeros(3))
    with pytest.raises(InputError, match="params must be"):
        guarded_model.simulate(t, np.zeros(11), params=[1, 2, 3])
    with pytest.raises(InputError, match="beta"):
        guarded_model.simulate(t, np.zeros(11), params={"beta": 1.5})


def test_model_constructor_checks():
    with pytest.raises(InputError, match="n_segments = 0"):
        IPMCModel(n_segments=0)
    with pytest.raises(InputError, match="geometry must be"):
        IPMCModel(geometry=(0.03, 0.005, 0.0002))


# ---- ipmc simulate ----------------------------------------------------------------------
def test_cli_simulate_writes_the_data_layout_and_a_figure(tmp_path, capsys):
    out, fig = tmp_path / "sim.csv", tmp_path / "sim.png"
    status = ipmc_cli.main(["simulate", "square", "--amplitude", "2", "--frequency", "1", "--duration", "1.5",
                            "--rate", "200", "--n-segments", "6", "--out", str(out), "--plot", str(fig)])
    assert status == 0
    assert fig.stat().st_size > 10_000
    text = out.read_text()
    assert "# length_m: 0.03" in text and "time_s,voltage_V,current_A,displacement_m,force_N" in text
    t, v = read_waveform_csv(out)
    assert t.size == 301 and set(np.unique(v)) == {-2.0, 2.0}
    # same numbers as the library call
    data = np.loadtxt(out, delimiter=",", comments="#", skiprows=7)
    res = IPMCModel(Geometry.reference(), n_segments=6).simulate(t, v)
    np.testing.assert_array_equal(data[:, 3], res.displacement)


def test_cli_simulate_from_csv_and_parameter_file(tmp_path):
    wave = tmp_path / "wave.csv"
    wave.write_text("# drive\ntime_ms,voltage_mV\n0,0\n10,500\n20,1000\n30,1000\n")
    params = tmp_path / "p.json"
    REF.replace(alpha_0=0.2).to_json(params)
    out = tmp_path / "o.csv"
    assert ipmc_cli.main(["simulate", "csv", "--input", str(wave), "--params", str(params), "--n-segments", "4",
                          "--out", str(out)]) == 0
    data = np.loadtxt(out, delimiter=",", comments="#", skiprows=7)
    np.testing.assert_allclose(data[:, 1], [0, 0.5, 1.0, 1.0])
    np.testing.assert_allclose(data[:, 0], [0, 0.01, 0.02, 0.03])


@pytest.mark.parametrize("argv, fragment", [
    (["simulate", "sine", "--amplitude", "4"], "reaches 4 V"),
    (["simulate", "step", "--thickness", "0"], "thickness = 0.0"),
    (["simulate", "step", "--set", "r_c=-3"], "r_c = -3.0"),
    (["simulate", "step", "--set", "bogus=3"], "NAME one of"),
    (["simulate", "step", "--duration", "-1"], "duration = -1.0"),
    (["simulate", "csv"], "needs --input"),
    (["simulate", "csv", "--input", "/no/such/file.csv"], "does not exist"),
])
def test_cli_simulate_bad_input_exit_2_one_line(tmp_path, capsys, argv, fragment):
    out = tmp_path / "o.csv"
    assert ipmc_cli.main(argv + ["--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert fragment in err and err.count("\n") == 1 and "Traceback" not in err
    assert not out.exists()


def test_cli_simulate_bad_waveform_files(tmp_path, capsys):
    cases = {"ragged.csv": "time_s,voltage_V\n0,1\n0.1\n", "unit.csv": "time_s,voltage_kV\n0,1\n1,1\n",
             "text.csv": "time_s,voltage_V\n0,1\n0.1,abc\n", "grid.csv": "time_s,voltage_V\n0,1\n0.1,1\n0.5,1\n"}
    for name, body in cases.items():
        f = tmp_path / name
        f.write_text(body)
        assert ipmc_cli.main(["simulate", "csv", "--input", str(f), "--out", str(tmp_path / "o.csv")]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1
        if name != "grid.csv":
            assert name in err and "line" in err
    assert not (tmp_path / "o.csv").exists()


def test_cli_refuses_to_overwrite_without_force(tmp_path, capsys):
    out = tmp_path / "o.csv"
    out.write_text("keep")
    assert ipmc_cli.main(["simulate", "step", "--duration", "0.1", "--out", str(out)]) == 2
    assert out.read_text() == "keep"
    assert ipmc_cli.main(["simulate", "step", "--duration", "0.1", "--n-segments", "4", "--out", str(out), "--force"]) == 0
    assert out.read_text().startswith("# sample: simulated")


def test_parameters_json_is_plain_json():
    data = json.loads(REF.to_json())
    assert set(data) == set(PARAM_NAMES) | {"gamma_s"}
    assert data["gamma_s"]["tied_to"] == "alpha_0"
    assert data["E"]["unit"] == "Pa" and data["E"]["value"] == 0.2e9
