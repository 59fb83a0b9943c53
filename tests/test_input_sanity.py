"""Physical sanity before any solver runs: hostile values in files, options and API calls.

Every case must end with exit status 2 (or `InputError` from the API), a one-line
message that names the value and where it came from, and no output file.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import ipmc_cli
from design.specs import load_spec, spec_from_mapping
from ipmc_opt import Geometry, InputError, IPMCModel, Parameters
from ipmc_opt.errors import (MAX_SAMPLES, check_integer, check_length, check_positive, check_range, check_real,
                             check_sampling, parse_number)
from ipmc_opt.fileio import read_waveform_csv

GEOMETRY = "# length_m: 0.030\n# width_m: 0.005\n# thickness_m: 0.0002\n"
ROWS = "time_s,voltage_V,current_A\n0.00,0.0,0.0\n0.01,1.0,0.02\n0.02,1.0,0.019\n0.03,1.0,0.018\n"


def run(argv, capsys):
    status = ipmc_cli.main([str(a) for a in argv])
    out = capsys.readouterr()
    return status, out.out, out.err


def assert_refused(status, err, needles, folder):
    assert status == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    for needle in needles:
        assert needle in err, err
    assert "Traceback" not in err
    leftovers = [p.name for p in folder.iterdir() if p.suffix in (".json", ".csv", ".png") and p.name.startswith(("r.", "o."))]
    assert not leftovers, leftovers
    assert not [p for p in folder.iterdir() if p.name.startswith(".")], "temporary file left behind"


# ---------------------------------------------------------------- measured-data files
@pytest.mark.parametrize("text, needles", [
    (GEOMETRY.replace("0.030", "30") + ROWS, ["length_m = 30", "looks like millimetres", "line 1"]),
    (GEOMETRY.replace("0.0002", "1e9") + ROWS, ["thickness_m", "1e+09", "line 3"]),
    (GEOMETRY.replace("0.0002", "200") + ROWS, ["thickness_m", "micrometres"]),
    (GEOMETRY + ROWS.replace("0.01,1.0,", "0.01,1_0,"), ["'1_0'", "line 6"]),
    (GEOMETRY + ROWS.replace("time_s,voltage_V,current_A", "time_s,voltage_V,voltage_mV").replace("0.02\n", "0.02\n", 1),
     ["voltage_V", "voltage_mV"]),
    (GEOMETRY + "time_s,voltage_V,current_A\n0,0,0\n1e6,1,1e-3\n2e6,1,1e-3\n", ["sampling", "1e+06 s"]),
    (GEOMETRY + "time_s,voltage_V,current_A\n0,0,0\n10,1,1e-3\n20,1,1e-3\n", ["sampling", "milliseconds"]),
    (GEOMETRY + ROWS.replace("0.02,1.0,", "0.02,1500,"), ["line 7", "1500 V", "millivolts"]),
])
def test_hostile_data_files_exit_2(text, needles, tmp_path, capsys):
    data = tmp_path / "d.csv"
    data.write_text(text)
    status, _, err = run(["identify", data, "--out", tmp_path / "r.json", "--n-segments", "4", "--quiet"], capsys)
    assert_refused(status, err, needles + ["d.csv"], tmp_path)


def test_simulate_waveform_csv_sampled_outside_the_range_exits_2(tmp_path, capsys):
    f = tmp_path / "w.csv"
    f.write_text("time_s,voltage_V\n0,0\n25,1\n50,1\n")
    status, _, err = run(["simulate", "csv", "--input", f, "--out", tmp_path / "o.csv"], capsys)
    assert_refused(status, err, ["w.csv", "sampling interval 25 s"], tmp_path)


@pytest.mark.parametrize("text, needle", [
    ("time_s,voltage_V,voltage_mV\n0,0,0\n0.1,1,1\n", "voltage_mV"),
    ("time_s,voltage_V\n0,0\n0.1,1_0\n", "underscore"),
    ("time_s,voltage_V\n0,0\n0.1,nan\n", "not finite"),
])
def test_waveform_csv_refuses_duplicates_underscores_nan(text, needle, tmp_path):
    f = tmp_path / "w.csv"
    f.write_text(text)
    with pytest.raises(InputError, match=needle):
        read_waveform_csv(f)


# ---------------------------------------------------------------- ipmc simulate options
@pytest.mark.parametrize("args, needles", [
    (["--rate", "1e9"], ["rate", "1e+09"]),
    (["--rate", "nan"], ["rate", "nan"]),
    (["--delay", "nan"], ["delay", "nan"]),
    (["--delay", "-1"], ["delay"]),
    (["--amplitude", "nan"], ["amplitude", "nan"]),
    (["--amplitude", "1e6", "--allow-high-voltage"], ["1e+06 V", "millivolts"]),
    (["--duration", "1e6", "--rate", "1e3"], ["samples", str(MAX_SAMPLES)]),
    (["--length", "30"], ["length = 30", "millimetres"]),
    (["--thickness", "1e9"], ["thickness", "1e+09"]),
    (["--width", "inf"], ["width", "inf"]),
    (["--n-segments", "100000"], ["--n-segments", "100000"]),
    (["--set", "c_A=1_0"], ["c_A", "underscore"]),
    (["--set", "c_A=-5"], ["c_A", "-5"]),
    (["sine", "--frequency", "300", "--rate", "200"], ["frequency", "half the sampling rate"]),
    (["square", "--frequency", "-1"], ["frequency", "> 0"]),
])
def test_simulate_hostile_options_exit_2(args, needles, tmp_path, capsys):
    wave, rest = (args[:1], args[1:]) if args[0] in ("sine", "square") else (["step"], args)
    status, _, err = run(["simulate"] + wave + ["--duration", "0.05", "--out", tmp_path / "o.csv"] + rest, capsys)
    assert_refused(status, err, needles, tmp_path)


# ---------------------------------------------------------------- params / start files
HOSTILE_PARAMS = [
    ("[1, 2]", "top level must be an object"),
    ("null", "top level must be an object"),
    ("3", "top level must be an object"),
    ('{"parameters": [1]}', "'parameters' must be an object"),
    ("{" + '"a": {' * 5000 + "}" * 5001, "nested too deeply"),
    ('{"c_A": {"value": -5, "lower": -10}}', "widens the physical range"),
    ('{"beta": {"value": 0.5, "upper": 2}}', "widens the physical range"),
    ('{"c_A": true}', "boolean"),
    ('{"c_A": "36"}', "text"),
    ('{"c_A": {"value": 36, "transform": "sqrt"}}', "sqrt"),
    ('{"c_A": {"value": 36, "free": 1}}', "true or false"),
    ('{"c_A": 1e999}', "not finite"),
    ('{"c_A": NaN}', "not finite"),
    ('{"c_A": 1' + "0" * 400 + "}", "too large"),
    ('{"c_A": {"value": 50, "lower": 1, "upper": 40}}', "out of range"),
    ('{"c_A": {"value": 36, "lowr": 1}}', "unknown field 'lowr'"),
]


@pytest.mark.parametrize("text, needle", HOSTILE_PARAMS)
def test_hostile_start_file_for_identify_exits_2(text, needle, tmp_path, capsys):
    start = tmp_path / "s.json"
    start.write_text(text)
    data = tmp_path / "d.csv"
    data.write_text(GEOMETRY + ROWS)
    status, _, err = run(["identify", data, "--out", tmp_path / "r.json", "--start", start, "--quiet"], capsys)
    assert_refused(status, err, [needle, "s.json"], tmp_path)


@pytest.mark.parametrize("text, needle", HOSTILE_PARAMS[::3])
def test_hostile_params_file_for_simulate_exits_2(text, needle, tmp_path, capsys):
    params = tmp_path / "p.json"
    params.write_text(text)
    status, _, err = run(["simulate", "step", "--duration", "0.05", "--params", params, "--out", tmp_path / "o.csv"], capsys)
    assert_refused(status, err, [needle], tmp_path)


def test_narrowed_bounds_are_kept_and_open_ends_stay_open():
    p = Parameters.from_dict({"c_A": {"value": 36, "lower": 10, "upper": 50}, "beta": {"value": 0.3, "upper": 1.0,
                                                                                     "upper_open": True}})
    assert (p.entries["c_A"].lower, p.entries["c_A"].upper) == (10.0, 50.0)
    assert p.entries["beta"].upper_open and p.entries["c_A"].lower_open is False
    q = Parameters.from_dict({"c_A": {"value": 36, "lower": 0}})
    assert q.entries["c_A"].lower_open  # c_A > 0 physically: a file's lower = 0 does not admit 0
    # round trip of the library's own files
    assert Parameters.from_json(Parameters.reference().to_json()).vector().tolist() == Parameters.reference().vector().tolist()


@pytest.mark.parametrize("value", [1j, np.complex128(2 + 0j), True, np.bool_(False), "3", None, [1.0]])
def test_api_refuses_complex_bool_text(value):
    with pytest.raises(InputError):
        Parameters.reference().replace(c_A=value)
    with pytest.raises(InputError):
        Parameters.from_dict({"c_A": value})
    with pytest.raises(InputError):
        Geometry(value, 5e-3, 2e-4)


def test_model_refuses_segment_and_substep_counts_beyond_the_limits():
    with pytest.raises(InputError, match="n_segments"):
        IPMCModel(Geometry.reference(), n_segments=100_000)
    with pytest.raises(InputError, match="n_segments"):
        IPMCModel(Geometry.reference(), n_segments=True)
    with pytest.raises(InputError, match="substeps"):
        IPMCModel(Geometry.reference(), substeps=10**6)
    # a 1 s sampling of a 1 mm stiff strip would need ~10^5 sub-steps per sample
    short = Geometry(1e-3, 1e-3, 1e-3)
    with pytest.raises(InputError, match="sub-steps"):
        IPMCModel(short, n_segments=4).suggested_substeps(1.0)


def test_validate_does_not_trust_n_segments_of_a_result_file(tmp_path, capsys):
    result = json.loads(Parameters.reference().to_json())
    bad = tmp_path / "res.json"
    bad.write_text(json.dumps({"parameters": result, "solver": {"n_segments": 100000}}))
    data = tmp_path / "d.csv"
    data.write_text(GEOMETRY + ROWS)
    status, _, err = run(["validate", bad, data], capsys)
    assert_refused(status, err, ["solver.n_segments", "100000", "res.json"], tmp_path)
    bad.write_text(json.dumps({"parameters": result, "solver": {"n_segments": 2.5}}))
    status, _, err = run(["validate", bad, data], capsys)
    assert_refused(status, err, ["not an integer"], tmp_path)


# ---------------------------------------------------------------- design specifications
@pytest.mark.parametrize("kind, data, needle", [
    ("pump", {"membrane": {"poisson": 0.7}}, "membrane.poisson"),
    ("pump", {"membrane": {"poisson": -1.0}}, "membrane.poisson"),
    ("pump", {"membrane": {"modulus": "0 Pa"}}, "membrane.modulus"),
    ("pump", {"fluid": {"valve_resistance": "-1 Pa*s/m^3"}}, "fluid.valve_resistance"),
    ("manipulator", {"mechanism": {"tip_mass": "-1 mg"}}, "mechanism.tip_mass"),
    ("manipulator", {"drive": {"voltage_max": "-3 V"}}, "drive.voltage_max"),
    ("manipulator", {"drive": {"dac_bits": 1e9}}, "drive.dac_bits"),
    ("manipulator", {"drive": {"dac_bits": 12.5}}, "drive.dac_bits"),
    ("pump", {"strip": {"segments": 2.5}}, "strip.segments"),
    ("manipulator", {"strip": {"thickness": ["0.2 m"]}}, "strip.thickness"),
    ("manipulator", {"variables": {"strip_length": {"min": "5 m", "max": "50 m", "start": "30 m"}}}, "millimetres"),
    ("pump", {"requirements": {"min_efficiency": "120 %"}}, "min_efficiency"),
])
def test_design_specs_outside_physics_are_input_errors(kind, data, needle):
    with pytest.raises(InputError, match=needle.replace(".", r"\.")):
        spec_from_mapping(kind, data)


@pytest.mark.parametrize("argv, needle", [
    (["design", "pump", "--seed", "-1"], "--seed"),
    (["tune", "stability", "--runs", "1000000"], "--runs"),
    (["tune", "position", "--seed", "-3"], "--seed"),
])
def test_design_and_tune_options_out_of_range_exit_2(argv, needle, tmp_path, capsys):
    status, _, err = run(argv + ["--out", tmp_path / "r.json"], capsys)
    assert_refused(status, err, [needle], tmp_path)


def test_default_specs_pass_the_physical_checks():
    assert load_spec("manipulator")["drive"]["dac_bits"] == 12
    assert 0 < load_spec("pump")["membrane"]["poisson"] < 0.5


# ---------------------------------------------------------------- the check helpers
@pytest.mark.parametrize("call, needle", [
    (lambda: check_real("x", True), "boolean"),
    (lambda: check_real("x", 1 + 2j), "complex"),
    (lambda: check_real("x", "1"), "text"),
    (lambda: check_real("x", 10**400), "too large"),
    (lambda: check_positive("x", 0.0, "m"), "> 0"),
    (lambda: check_range("x", 2.0, 0.0, 1.0, unit="V", where="f.toml"), "f.toml: x = 2.0 is out of range; allowed [0, 1] V"),
    (lambda: check_range("x", 1.0, 0.0, 1.0, high_open=True), "[0, 1)"),
    (lambda: check_integer("n", 3.5), "not an integer"),
    (lambda: check_integer("n", False), "not an integer"),
    (lambda: check_integer("n", 7, 1, 5), "[1, 5]"),
    (lambda: check_length("length_m", 30, where="a.csv, line 1"), "a.csv, line 1: length_m = 30 is out of range"),
    (lambda: check_length("width_m", 1e-9, "width"), "give the value in metres"),
    (lambda: check_sampling(2.0, 10), "out of range"),
    (lambda: check_sampling(1e-3, MAX_SAMPLES + 1), "at most"),
    (lambda: parse_number("1_0"), "underscore"),
    (lambda: parse_number("inf"), "not finite"),
    (lambda: parse_number("abc"), "not a number"),
])
def test_check_helpers_name_the_value(call, needle):
    with pytest.raises(InputError) as exc:
        call()
    assert needle in str(exc.value)
    assert "\n" not in str(exc.value)


def test_check_helpers_pass_good_values():
    assert check_real("x", np.float32(1.5)) == 1.5
    assert check_integer("n", 3.0) == 3 and check_integer("n", np.int64(4)) == 4
    assert check_length("length", 0.03) == 0.03
    assert parse_number(" 1.5e-3 ") == 1.5e-3
    check_sampling(1e-3, 1000)
    check_sampling(1.0, 2)  # exactly 1 Hz is allowed


@pytest.mark.parametrize("bad, needle", [
    (lambda t: t * 1j, "complex"),
    (lambda t: t > 0.004, "booleans"),
    (lambda t: [str(x) for x in t], "not a real number"),
])
def test_records_refuse_complex_boolean_and_text_samples(bad, needle):
    from identification.data import Experiment

    t = np.arange(10) * 1e-3
    with pytest.raises(InputError, match=needle):
        IPMCModel(Geometry.reference(), n_segments=3).simulate(t, bad(t))
    with pytest.raises(InputError, match=needle):
        Experiment(Geometry.reference(), t, np.zeros(10), {"current_A": bad(t)})
    with pytest.raises(InputError, match=needle):
        Experiment(Geometry.reference(), bad(t) if needle != "booleans" else t > 0, np.zeros(10), {"current_A": t})


@pytest.mark.parametrize("voltage", [1j, True, "1", float("nan")])
def test_steady_state_and_linearize_refuse_non_real_voltages(voltage):
    model = IPMCModel(Geometry.reference(), n_segments=3)
    with pytest.raises(InputError, match="voltage"):
        model.steady_state(voltage)
    with pytest.raises(InputError, match="voltage"):
        model.linearize(voltage=voltage)


# ---------------------------------------------------------------- JSON inputs of every command
# One reader (ipmc_opt.fileio.read_json_object) for design files, lot summaries, result and
# parameter files: each way a JSON input can be wrong gives the same one-line exit 2 everywhere.
EXAMPLE_FILE = Path(__file__).resolve().parents[1] / "examples" / "data" / "A_step_1V.csv"
HOSTILE_JSON = [
    ("missing", None, "does not exist"),
    ("folder", "DIR", "is a folder"),
    ("binary", b"\xff\xfe\x00\x01", "not UTF-8 text"),
    ("broken", b'{"a": 1,\n "b": }', "line 2: not valid JSON"),
    ("list", b"[1, 2]", "top level must be an object"),
    ("deep", b"[" * 100000 + b"]" * 100000, "nested too deeply"),
]
JSON_OPTIONS = [
    (["tune", "pump", "--design", "{f}", "--out", "{d}/r.json"], "design file"),
    (["design", "pump", "--yield", "{f}", "--out", "{d}/r.json"], "--yield"),
    (["report", "{f}", str(EXAMPLE_FILE), "--out", "{d}/r.html"], "result file"),
    (["identify", str(EXAMPLE_FILE), "--start", "{f}", "--out", "{d}/r.json"], "parameter file"),
]


@pytest.mark.parametrize("kind, content, needle", HOSTILE_JSON, ids=[h[0] for h in HOSTILE_JSON])
@pytest.mark.parametrize("argv, what", JSON_OPTIONS, ids=["tune-design", "design-yield", "report", "identify-start"])
def test_every_json_input_refuses_a_bad_file_the_same_way(kind, content, needle, argv, what, tmp_path, capsys):
    f = tmp_path / "in.json"
    if content == "DIR":
        f.mkdir()
    elif content is not None:
        f.write_bytes(content)
    status, _, err = run([a.format(f=f, d=tmp_path) for a in argv], capsys)
    needles = [str(f), needle]
    # the object check and --yield's messages say what was expected (a parameter file's own
    # check says what its object holds instead)
    if (kind == "list" and what != "parameter file") or what == "--yield":
        needles.append(what)
    assert_refused(status, err, needles, tmp_path)
    assert not (tmp_path / "r.html").exists()
