"""gamma_s as a parameter, and one joint fit of actuation and sensing records (``ipmc identify``)."""

from __future__ import annotations

import importlib.util
import json
import math
import warnings

import numpy as np
import pytest

import ipmc_opt
from conftest import EXAMPLE_DATA, REPO, TRUE_PARAMETERS
from identification.data import Experiment, read_experiment
from identification.residuals import ResidualProblem
from identification.sensing import SensingRecord
from ipmc_opt import InputError, IPMCModel, Parameters

# the short test records below are not periodic, so the quasi-static-range estimate overstates their content
pytestmark = pytest.mark.filterwarnings("ignore:the imposed displacement has content:RuntimeWarning")

REF = Parameters.reference()
SENSING_DATA = EXAMPLE_DATA / "sensing"
#: As the actuation example test (tests/test_identify_example.py): within 5 %, the rest within 15 %.
TIGHT = ("c_A", "r_c", "r_p", "alpha_0", "E")


def _generator():
    spec = importlib.util.spec_from_file_location("make_example_data", REPO / "examples" / "make_example_data.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


# ---------------------------------------------------------------------------------
# gamma_s, an entry of Parameters
# ---------------------------------------------------------------------------------
def test_gamma_s_is_tied_to_alpha_0_until_set_or_freed():
    assert REF["gamma_s"] == REF["alpha_0"] and REF.tied("gamma_s") and "gamma_s" not in REF.free_names
    assert REF.vector().size == 13  # not an input of the actuation model
    p = REF.replace(alpha_0=0.2)
    assert p["gamma_s"] == 0.2 and p.tied("gamma_s")
    set_ = REF.replace(gamma_s=0.3).replace(alpha_0=0.2)
    assert set_["gamma_s"] == 0.3 and not set_.tied("gamma_s")
    freed = REF.replace(alpha_0=0.11).with_free(["gamma_s"])
    assert not freed.tied("gamma_s") and freed["gamma_s"] == 0.11 and freed.free_names[-1] == "gamma_s"
    assert freed.replace(alpha_0=0.3)["gamma_s"] == 0.11  # untied: no longer follows
    e = REF.entries["gamma_s"]
    assert (e.unit, e.transform, e.lower, e.upper) == ("V", "log", 0.0, 100.0)
    with pytest.raises(InputError, match="gamma_s"):
        REF.replace(gamma_s=-0.1)
    # with_free(None) frees the 13 strip parameters and leaves the tie alone
    assert REF.with_free(None).tied("gamma_s")


def test_parameter_files_round_trip_gamma_s(tmp_path):
    tied = REF.replace(alpha_0=0.12)
    back = Parameters.from_json(tied.to_json())
    assert back.tied("gamma_s") and back["gamma_s"] == 0.12
    assert json.loads(tied.to_json())["gamma_s"]["tied_to"] == "alpha_0"
    set_ = REF.replace(gamma_s=0.2).with_free(["gamma_s"])
    back = Parameters.from_json(set_.to_json())
    assert not back.tied("gamma_s") and back["gamma_s"] == 0.2 and back.entries["gamma_s"].free
    assert "tied_to" not in json.loads(set_.to_json())["gamma_s"]
    # a file of the 13 parameters (written before gamma_s existed) keeps the default tie
    old = {n: e for n, e in json.loads(REF.replace(alpha_0=0.09).to_json()).items() if n != "gamma_s"}
    assert Parameters.from_dict(old)["gamma_s"] == 0.09 and Parameters.from_dict(old).tied("gamma_s")
    # a bare value sets (unties) it
    assert not Parameters.from_dict({"gamma_s": 0.25}).tied("gamma_s")
    with pytest.raises(InputError, match="tied_to"):
        Parameters.from_dict({"gamma_s": {"value": 0.1, "tied_to": "E"}})
    with pytest.raises(InputError, match="tied to alpha_0 and free"):
        Parameters.from_dict({"gamma_s": {"value": 0.1, "tied_to": "alpha_0", "free": True}})


def test_simulate_sensing_reads_gamma_s_from_the_parameters():
    model = IPMCModel(n_segments=6)
    t = np.arange(200) * 0.01
    d = 0.3e-3 * np.sin(2 * np.pi * 0.3 * t)
    by_entry = model.simulate_sensing(t, displacement=d, params=REF.replace(gamma_s=0.2))
    by_keyword = model.simulate_sensing(t, displacement=d, params=REF, gamma_s=0.2)
    assert by_entry.gamma_s == 0.2
    np.testing.assert_array_equal(by_entry.current, by_keyword.current)
    tied = model.simulate_sensing(t, displacement=d, params=REF.replace(alpha_0=0.2))
    assert tied.gamma_s == 0.2
    # the keyword still overrides the entry
    assert model.simulate_sensing(t, displacement=d, params=REF.replace(gamma_s=0.2), gamma_s=0.1).gamma_s == 0.1
    # ... and the charge scales with gamma_s (the model is linear in it at small deflection)
    ratio = np.max(np.abs(by_entry.charge)) / np.max(np.abs(model.simulate_sensing(t, displacement=d).charge))
    assert ratio == pytest.approx(0.2 / 0.13, rel=1e-3)


def test_actuation_does_not_depend_on_gamma_s():
    model = IPMCModel(n_segments=6)
    t = np.arange(150) * 0.01
    v = np.where(t > 0.1, 1.0, 0.0)
    a, b = model.simulate(t, v, REF), model.simulate(t, v, REF.replace(gamma_s=0.9))
    np.testing.assert_array_equal(a.current, b.current)
    np.testing.assert_array_equal(a.displacement, b.displacement)


# ---------------------------------------------------------------------------------
# The joint residual
# ---------------------------------------------------------------------------------
def _small_records(params: Parameters):
    """Actuation, short-circuit, open-circuit and self-sensing (driven, finite load) records of a 6-segment strip."""
    geo = ipmc_opt.Geometry.reference()
    model = IPMCModel(geo, n_segments=6)
    t = np.arange(120) * 0.01
    act = model.simulate(t, np.where(t > 0.1, 1.0, 0.0), params)
    rng = np.random.default_rng(1)
    exp = Experiment(geometry=geo, t=t, voltage=np.where(t > 0.1, 1.0, 0.0),
                     channels={"current_A": act.current + 1e-5 * rng.standard_normal(t.size),
                               "displacement_m": act.displacement + 1e-7 * rng.standard_normal(t.size)}, source="act")
    d = 0.3e-3 * np.sin(2 * np.pi * 0.5 * t)
    out = [exp]
    drive = np.where(t > 0.3, 0.5, 0.0)
    for load, chans, v in (("short", {"current_A": "current", "reaction_force_N": "force"}, None),
                           ("open", {"terminal_voltage_V": "voltage"}, None),
                           # self-sensing: a drive behind a 1 kOhm sense resistor while the probe bends the strip
                           (1e3, {"current_A": "current", "terminal_voltage_V": "voltage"}, drive)):
        res = model.simulate_sensing(t, displacement=d, load=load, params=params, drive=v)
        ch = {c: getattr(res, a) * (1 + 1e-3 * rng.standard_normal(t.size)) for c, a in chans.items()}
        out.append(SensingRecord(t=t, displacement=d, channels=ch, load_ohm=res.load_ohm, geometry=geo,
                                 source=str(load), drive=v))
    return out


@pytest.mark.parametrize("free", [("c_A", "r_c", "alpha_0", "E"), ("gamma_s", "r_p", "beta", "tau")])
def test_joint_jacobian_matches_central_differences(free):
    """Exact sensitivities of the stacked actuation + sensing residual (alpha_0 free with gamma_s tied, or gamma_s free)."""
    start = REF.replace(r_c=28.0, gamma_s=0.17) if "gamma_s" in free else REF.replace(r_c=28.0)
    prob = ResidualProblem(_small_records(REF.replace(gamma_s=0.2)), start, list(free), n_segments=6, threads=1)
    assert prob.has_sensing and prob.gamma_tied == ("gamma_s" not in free)
    z0 = prob.x0()
    r, J = prob.residual_and_jacobian(z0)
    np.testing.assert_array_equal(r, prob.residual(z0))
    h = 1e-6
    for k in range(z0.size):
        e = np.zeros_like(z0)
        e[k] = h
        fd = (prob.residual(z0 + e) - prob.residual(z0 - e)) / (2 * h)
        err = np.max(np.abs(J[:, k] - fd)) / np.max(np.abs(fd))
        assert err < 1e-5, (prob.coordinates.names[k], err)
    n_act = prob.blocks[0].y_data.size
    names = list(prob.coordinates.names)
    if "gamma_s" in names:  # gamma_s acts on sensing rows only
        assert np.all(J[:n_act, names.index("gamma_s")] == 0) and np.any(J[n_act:, names.index("gamma_s")] != 0)
    else:  # tied: alpha_0 moves the sensing outputs through gamma_s = alpha_0
        col = J[n_act:, names.index("alpha_0")]
        assert np.max(np.abs(col)) > 0.5 * np.max(np.abs(J[n_act:, names.index("c_A")]))


# ---------------------------------------------------------------------------------
# Reading sensing records next to actuation ones
# ---------------------------------------------------------------------------------
_GEO = "# length_m: 0.03\n# width_m: 0.005\n# thickness_m: 0.0002\n"


@pytest.mark.parametrize("text, words", [
    (_GEO + "time_s,imposed_displacement_m,current_A\n0,0,0\n0.01,1e-4,1e-9\n", "needs a '# mode: sensing' line"),
    (_GEO + "time_s,voltage_V,terminal_voltage_V\n0,0,0\n0.01,1,1e-6\n", "needs a '# mode: sensing' line"),
    ("# mode: sensing\n" + _GEO + "time_s,imposed_displacement_m,current_A\n0,0,0\n0.01,1e-4\n", "2 values for 3 columns"),
    ("# mode: sensing\n# load_ohm: lots\n" + _GEO + "time_s,imposed_displacement_m,current_A\n0,0,0\n0.01,1e-4,0\n",
     "load_ohm"),
    ("# mode: sensing\n" + _GEO + "time_s,imposed_displacement_m,displacement_m\n0,0,0\n0.01,1e-4,0\n", "unknown column"),
    ("# mode: bending\n" + _GEO + "time_s,voltage_V,current_A\n0,0,0\n0.01,1,1e-3\n", "mode: bending"),
])
def test_identify_refuses_bad_sensing_files_with_one_line(tmp_path, run_cli, text, words):
    bad = tmp_path / "bad.csv"
    bad.write_text(text)
    out = tmp_path / "r.json"
    code, _, err = run_cli(["identify", EXAMPLE_DATA / "A_step_1V.csv", bad, "--out", out, "--quiet"])
    assert code == 2 and words in err and len(err.strip().splitlines()) == 1, err
    assert not out.exists()


def test_readers_tell_sensing_from_actuation():
    files = sorted(SENSING_DATA.glob("*.csv"))
    assert len(files) >= 3
    recs = [read_experiment(f) for f in files]
    assert all(isinstance(r, SensingRecord) and r.kind == "sensing" for r in recs)
    assert {math.isinf(r.load_ohm) for r in recs} == {True, False}  # short- and open-circuit records
    assert isinstance(read_experiment(EXAMPLE_DATA / "A_step_1V.csv"), Experiment)
    # the README's actuation job does not pick the sensing records up
    assert not list(EXAMPLE_DATA.glob("*sense*.csv"))


def test_sensing_examples_regenerate_to_the_shipped_files():
    """The shipped records are the generator's output (fine true strip + seeded noise), to the 8 printed digits."""
    gen = _generator()
    truth = json.loads(TRUE_PARAMETERS.read_text())
    assert truth["parameters"]["gamma_s"]["value"] == gen.TRUE_GAMMA_S
    assert abs(gen.TRUE_GAMMA_S / truth["parameters"]["alpha_0"]["value"] - 1) > 0.3
    rng = np.random.default_rng(20261212 + 1)  # main()'s default seed, the sensing stream
    for item in gen.SENSING:
        shipped = read_experiment(SENSING_DATA / item[0])
        fresh_path = SENSING_DATA / item[0]
        text = gen.sensing_text(*item, rng=rng)
        assert "SYNTHETIC" in text and "# mode: sensing" in text
        lines = [ln for ln in text.splitlines() if ln and not ln.startswith("#")]
        header, rows = lines[0].split(","), np.array([[float(x) for x in ln.split(",")] for ln in lines[1:]])
        assert rows.shape[0] == shipped.t.size, fresh_path
        for j, name in enumerate(header):
            ref = shipped.t if name == "time_s" else (shipped.displacement if name == "imposed_displacement_m"
                                                      else shipped.channels[name])
            np.testing.assert_allclose(rows[:, j], ref, rtol=1e-7, atol=1e-7 * np.max(np.abs(ref)), err_msg=f"{item[0]} {name}")
        # noise of the documented size around the noise-free true strip
        geo = gen.STRIPS[item[1]]
        clean = gen.clean_sensing(geo, shipped.t, shipped.displacement, item[3], Parameters.from_dict(truth))
        for c, y in shipped.channels.items():
            ratio = np.std(y - clean[c]) / truth["sensing_noise_sigma"][c]
            assert 0.85 < ratio < 1.15, (item[0], c, ratio)


# ---------------------------------------------------------------------------------
# Recovery of the example strip from actuation and sensing records together
# ---------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def joint(tmp_path_factory):
    import ipmc_cli

    out = tmp_path_factory.mktemp("joint") / "joint.json"
    files = sorted(EXAMPLE_DATA.glob("*.csv")) + sorted(SENSING_DATA.glob("*.csv"))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        code = ipmc_cli.main([str(f) for f in ["identify", *files, "--free", "all,gamma_s", "--out", out, "--quiet"]])
    return code, out


@pytest.mark.slow
def test_joint_fit_recovers_the_example_strip_and_gamma_s(joint):
    code, out = joint
    assert code == 0
    res = json.loads(out.read_text())
    truth = json.loads(TRUE_PARAMETERS.read_text())["parameters"]
    assert res["solver"]["status"] == "converged"
    assert all(res["parameters"][n]["free"] for n in truth), res["warnings"]
    for n in ipmc_opt.PARAM_NAMES:
        err = abs(res["parameters"][n]["value"] / truth[n]["value"] - 1)
        assert err < (0.05 if n in TIGHT else 0.15), (n, err)
    g = res["parameters"]["gamma_s"]
    assert abs(g["value"] / truth["gamma_s"]["value"] - 1) < 0.05, g
    assert g["ci95"][0] <= truth["gamma_s"]["value"] <= g["ci95"][1]
    # the start was the reciprocal value (alpha_0 of the reference strip): the fit moved it
    assert abs(REF["alpha_0"] / truth["gamma_s"]["value"] - 1) > 0.25
    back = Parameters.from_json(out)
    assert not back.tied("gamma_s") and back["gamma_s"] == g["value"]
    # what each kind of record determines
    kinds = res["identifiability"]["by_record_kind"]
    assert kinds["actuation"]["not_seen"] == ["gamma_s"]
    assert kinds["sensing"]["information_share"]["gamma_s"] == 1.0
    short = kinds["sensing, short circuit"]
    assert {"gamma_s*c_A", "c_A*r_c"} <= set(short["determined"]), short
    assert any("gamma_s" in c and "c_A" in c for c in short["weak_combinations"])
    assert "alpha_0" in kinds["sensing"]["not_seen"] and "rho_m" in kinds["sensing"]["not_seen"]


@pytest.mark.slow
def test_validate_and_report_accept_sensing_records(joint, run_cli, tmp_path):
    code, out = joint
    assert code == 0
    sens = sorted(SENSING_DATA.glob("*.csv"))
    code, text, err = run_cli(["validate", out, *sens, "--max-nrmse", "0.05", "--out", tmp_path / "v.json"])
    assert code == 0, err
    table = json.loads((tmp_path / "v.json").read_text())["fit"]
    assert set(table) == {f.name for f in sens}
    assert all(0 < d["nrmse"] < 0.05 for ch in table.values() for d in ch.values())
    fitted = sorted(EXAMPLE_DATA.glob("*.csv")) + sens
    code, text, err = run_cli(["report", out, *fitted, "--out", tmp_path / "r.html"])
    assert code == 0 and (tmp_path / "r.html").stat().st_size > 10_000, err
    html = (tmp_path / "r.html").read_text()
    assert ">gamma_s<" in html and "14 parameters" in text  # the sensing coupling is a row of the table
    assert "agree with the result file" in html  # its recomputed standard errors match the fit's
