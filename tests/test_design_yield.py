"""Design yield (design.yield_study, ``ipmc design DEVICE --yield LOT.json``)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

import ipmc_cli
from design.yield_study import design_yield, draw_basis, nominal_parameters, population_draws
from ipmc_opt import InputError, Parameters

REF = Parameters.reference()
ROOT = Path(__file__).resolve().parents[1]


def _summary(c_a=30.0, alpha=0.11, spread=(0.06, 0.04), rho=0.5):
    return {"population": {"parameters": {
        "c_A": {"median": c_a, "spread": spread[0] * 1.1, "spread_intrinsic": spread[0], "scale": "log"},
        "alpha_0": {"median": alpha, "spread": spread[1] * 1.1, "spread_intrinsic": spread[1], "scale": "log"}},
        "correlation": {"names": ["c_A", "alpha_0"], "matrix": [[1.0, rho], [rho, 1.0]]}}}


def test_draws_follow_the_population_median_spread_and_correlation():
    draws = population_draws(_summary(), 4000, seed=1)
    logs = np.log(np.array([[d["c_A"], d["alpha_0"]] for d in draws]))
    assert np.exp(np.median(logs, axis=0)) == pytest.approx([30.0, 0.11], rel=0.01)
    assert np.std(logs, axis=0) == pytest.approx([0.06, 0.04], rel=0.05)  # the intrinsic spread
    assert np.corrcoef(logs.T)[0, 1] == pytest.approx(0.5, abs=0.05)
    assert population_draws(_summary(), 5, seed=2) == population_draws(_summary(), 5, seed=2)
    assert nominal_parameters(_summary()) == {"c_A": 30.0, "alpha_0": 0.11}


def test_draws_from_one_result_use_its_standard_errors():
    result = {"parameters": {"c_A": {"value": 30.0, "stderr": 0.3, "free": True},
                             "r_c": {"value": 25.0, "stderr": None, "free": False}}}
    draws = population_draws(result, 2000, seed=0)
    assert set(draws[0]) == {"c_A"}
    assert np.std(np.log([d["c_A"] for d in draws])) == pytest.approx(0.01, rel=0.08)


@pytest.fixture(scope="module")
def fitted_result():
    """A real ``ipmc identify`` result of one synthetic strip: four free parameters, strongly correlated."""
    from identification.data import read_experiment
    from identification.fit import IPMCIdentifier

    src = ROOT / "tests" / "data" / "batch_layout1"
    est = IPMCIdentifier(free=("c_A", "r_c", "alpha_0", "tau"), start=json.loads((src / "start.json").read_text()),
                         n_segments=6)
    est.fit([read_experiment(src / "strip-01_step.csv")])
    return json.loads(json.dumps(est.result_.to_dict()))  # as read back from the result file


def test_draws_from_one_result_keep_its_full_covariance(fitted_result, tmp_path):
    d = fitted_result
    cov = d["covariance"]
    names, S = cov["names"], np.array(cov["matrix"])
    assert names == ["c_A", "r_c", "alpha_0", "tau"] and cov["scale"] == ["log"] * 4
    # the stored covariance is the one the standard errors come from (log scale: stderr / value)
    for i, n in enumerate(names):
        assert math.sqrt(S[i, i]) == pytest.approx(d["parameters"][n]["stderr"] / d["parameters"][n]["value"], rel=1e-12)
    sd = np.sqrt(np.diag(S))
    assert (S / np.outer(sd, sd))[0, 2] < -0.9  # c_A and alpha_0: what independent draws would lose
    path = tmp_path / "result.json"
    path.write_text(json.dumps(d))
    n = 20000
    draws = population_draws(path, n, seed=3)
    Z = np.log(np.array([[x[k] for k in names] for x in draws]))
    z_hat = np.log([d["parameters"][k]["value"] for k in names])
    # mean and every covariance entry within 5 standard errors of the sampling (Wishart) scatter
    assert np.all(np.abs(Z.mean(axis=0) - z_hat) < 5 * sd / math.sqrt(n))
    tol = 5 * np.sqrt((S ** 2 + np.outer(np.diag(S), np.diag(S))) / n)
    assert np.all(np.abs(np.cov(Z.T) - S) < tol), (np.cov(Z.T) - S) / tol
    assert "full covariance" in draw_basis(path)
    # A result written before the covariance was stored: standard errors only, drawn independently.
    old = {k: v for k, v in d.items() if k != "covariance"}
    Zi = np.log(np.array([[x[k] for k in names] for x in population_draws(old, n, seed=3)]))
    assert abs(np.corrcoef(Zi.T)[0, 2]) < 0.05 and np.std(Zi, axis=0) == pytest.approx(sd, rel=0.05)
    assert "independently" in draw_basis(old)


@pytest.mark.parametrize("bad, message", [
    ({"parameters": {"c_A": {"value": 30.0, "stderr": 0.3, "free": True}},
      "covariance": {"names": ["c_A"], "scale": ["linear"], "matrix": [[1e-4]]}}, "wrong scale for c_A"),
    ({"parameters": {"c_A": {"value": 30.0, "stderr": 0.3, "free": True}},
      "covariance": {"names": ["c_A", "r_c"], "scale": ["log"], "matrix": [[1e-4]]}}, "does not match"),
    ({"parameters": {"c_A": {"value": 30.0, "stderr": 0.3, "free": True}, "r_c": {"value": 25.0, "free": True}},
      "covariance": {"names": ["c_A", "r_c"], "scale": ["log", "log"], "matrix": [[1e-4, 1e-3], [1e-3, 1e-4]]}},
     "not positive semi-definite"),
    ({"parameters": {"c_A": {"value": 30.0, "stderr": 0.3, "free": True}}, "covariance": {"names": ["c_A"]}}, "damaged"),
])
def test_a_bad_result_covariance_is_refused(bad, message):
    with pytest.raises(InputError, match=message):
        population_draws(bad, 10)


@pytest.mark.parametrize("bad, message", [
    ([1, 2], "top level"),
    ({"something": 1}, "summary.json"),
    ({"parameters": {"c_A": {"value": 30.0, "stderr": None, "free": False}}}, "no free parameter"),
])
def test_bad_yield_sources_are_refused(tmp_path, bad, message):
    path = tmp_path / "lot.json"
    path.write_text(json.dumps(bad))
    with pytest.raises(InputError, match=message):
        population_draws(path, 10)


def test_yield_cli_refuses_a_missing_lot_before_any_work(tmp_path, capsys):
    out = tmp_path / "d.json"
    code = ipmc_cli.main(["design", "manipulator", "--out", str(out), "--no-derivative-free",
                          "--yield", str(tmp_path / "missing.json"), "--scheduler", "none"])
    assert code == 2 and "does not exist" in capsys.readouterr().err
    assert not out.exists()


@pytest.fixture(scope="module")
def manipulator():
    from design.cli import design
    from design.specs import load_spec

    result, device = design(load_spec("manipulator", None), derivative_free=False)
    assert result.feasible
    return result, device


def test_yield_of_the_nominal_strip_is_one_and_a_weaker_strip_fails_the_range(manipulator):
    result, device = manipulator
    nominal = [{"alpha_0": float(REF["alpha_0"])}] * 4
    y = design_yield(device, result.x, nominal, scheduler="none")
    assert y.n == 4 and y.fraction == 1.0 and y.ci95[1] == 1.0 and y.ci95[0] > 0.3
    weak = [{"alpha_0": float(REF["alpha_0"]) * 0.8}] * 4
    y = design_yield(device, result.x, weak, scheduler="none")
    assert y.fraction == 0.0
    assert y.constraints[0]["name"] in ("range", "reach") and y.constraints[0]["fail_fraction"] == 1.0
    assert y.constraints[0]["margin_median"] == pytest.approx(-0.2, abs=0.05)  # range ~ alpha_0


@pytest.mark.slow
def test_yield_on_a_local_cluster_equals_serial(manipulator):
    result, device = manipulator
    draws = population_draws(_summary(c_a=36.0, alpha=0.13), 40, seed=3)
    serial = design_yield(device, result.x, draws, scheduler="none")
    dask = design_yield(device, result.x, draws, scheduler="local", workers=2)
    assert dask.to_dict() == serial.to_dict()
    assert 0.2 < serial.fraction < 0.9  # the optimum is on the range bound: about half the strips miss it
    lo, hi = serial.ci95
    assert lo < serial.fraction < hi and math.isclose(serial.fraction, serial.n_ok / 40)


# ---------------------------------------------------------------------------------
# Yield-aware margin (issue 13 item 4): ipmc design pump --yield LOT --margin-sigma K
# ---------------------------------------------------------------------------------
def test_margin_sigma_is_refused_without_yield_or_for_another_device(tmp_path, capsys):
    lot = tmp_path / "lot.json"
    lot.write_text(json.dumps(_summary()))
    out = tmp_path / "d.json"
    assert ipmc_cli.main(["design", "pump", "--out", str(out), "--margin-sigma", "2", "--scheduler", "none"]) == 2
    assert "needs --yield" in capsys.readouterr().err
    assert ipmc_cli.main(["design", "manipulator", "--out", str(out), "--yield", str(lot), "--margin-sigma", "2",
                          "--scheduler", "none"]) == 2
    assert "available for the pump" in capsys.readouterr().err
    assert ipmc_cli.main(["design", "pump", "--out", str(out), "--yield", str(lot), "--margin-sigma", "-1",
                          "--scheduler", "none"]) == 2
    assert "(0, 10]" in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.slow
def test_margin_design_meets_the_yield_the_sigmas_promise():
    import copy

    from design.pipeline import design_device
    from design.specs import load_spec
    from design.yield_study import constraint_sigmas, margin_design

    lot = _summary()  # c_A and alpha_0 spread 6 % and 4 %, correlated 0.5
    _, (nominal, pump) = design_device("pump", load_spec("pump"), params=nominal_parameters(lot))
    assert nominal.feasible
    # First-order standard deviations from the exact sensitivities against the scatter of 1000 strips.
    sig = constraint_sigmas(pump, nominal.x, lot)
    draws = population_draws(lot, 1000, seed=11)
    G = []
    for d in draws:
        dev = copy.copy(pump)
        dev.params = pump.params.replace(**d)
        G.append(dev.design_problem().evaluate(nominal.x)[1])
    mc = dict(zip(sig, np.std(np.array(G), axis=0)))
    for name in ("efficiency", "deflection_ratio"):  # the strip-dependent constraints
        assert sig[name] == pytest.approx(mc[name], rel=0.08), (name, sig[name], mc[name])
    assert sig["envelope_diameter"] == 0.0 and sig["bandwidth_ratio"] < 1e-12  # geometry only
    # The nominal optimum sits on the deflection bound, so about half the strips miss it ...
    y0 = design_yield(pump, nominal.x, draws[:400], scheduler="none")
    assert 0.35 < y0.fraction < 0.65
    # ... and 2 sigma of margin on it should leave about 2.3 % failing (one-sided normal tail).
    result, margined, table = margin_design(pump, nominal.x, lot, 2.0)
    assert result.feasible and result.converged and pump.constraint_margins == {}
    row = table["deflection_ratio"]
    # the margin is 2 sigma of the previous solve's design; the rounds stop when sigma moves < 2 %
    assert row["tightened_bound"] == 1.0 - row["margin"] and row["margin"] == pytest.approx(2 * row["sigma"], rel=0.02)
    g = dict(zip(table, margined.design_problem().evaluate(result.x)[1]))
    assert g["deflection_ratio"] == pytest.approx(row["tightened_bound"], rel=1e-6)  # active at the tightened bound
    plain = copy.copy(margined)
    plain.constraint_margins = {}
    y2 = design_yield(plain, result.x, draws[:400], scheduler="none")
    assert y2.fraction > 0.93 and y2.ci95[0] > y0.ci95[1], (y0.fraction, y2.fraction)
    # the price: a few per cent of flow
    assert 0.0 < 1 - result.objective["value"] / nominal.objective["value"] < 0.10
