"""IPMC identification: residual Jacobian, noise estimate, uncertainty, identifiability, result structure."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

import ipmc_opt
from identification.data import Experiment
from identification.fit import IPMCIdentifier, predict, validate
from identification.report import IdentificationResult
from identification.residuals import ResidualProblem, estimate_noise_sigma, nrmse

TRUE = ipmc_opt.Parameters.reference().replace(c_A=30.0, r_c=30.0, alpha_0=0.11, E=0.25e9, zeta=0.12, beta=0.25, tau=6.0)
NSEG = 4


def _experiment(geometry, t, v, channels, params=TRUE, noise=None, seed=0, name="x.csv"):
    # Same discretisation as the fit (its sub-steps follow the first mode): these tests check
    # the estimator's statistics, so the data must be exactly what the fitted model can produce.
    k = ipmc_opt.IPMCModel(geometry, n_segments=NSEG).suggested_substeps(t[1] - t[0], params, geometry)
    res = ipmc_opt.IPMCModel(geometry, n_segments=NSEG, substeps=k).simulate(t, v, params)
    clean = {"current_A": res.current, "displacement_m": res.displacement, "force_N": res.blocked_force}
    rng = np.random.default_rng(seed)
    noise = noise or {}
    data = {c: clean[c] + noise.get(c, 0.0) * rng.standard_normal(t.size) for c in channels}
    return Experiment(geometry=geometry, t=t, voltage=v, channels=data, source=name)


def _step(n=200, dt=0.01, volts=1.5):
    t = np.arange(n) * dt
    return t, np.where(t >= 0.1, volts, 0.0)


GEOM_A = ipmc_opt.Geometry(length=30e-3, width=5e-3, thickness=0.2e-3)
GEOM_B = ipmc_opt.Geometry(length=40e-3, width=8e-3, thickness=0.25e-3, laser_position=35e-3)
NOISE = {"current_A": 2e-4, "displacement_m": 1.5e-6, "force_N": 1e-4}


def test_jacobian_matches_central_differences():
    t, v = _step(60)
    exps = [_experiment(GEOM_A, t, v, ("current_A", "displacement_m"), noise=NOISE, seed=1, name="a.csv"),
            _experiment(GEOM_B, t, 0.8 * np.sin(8 * t), ("current_A", "force_N"), noise=NOISE, seed=2, name="b.csv")]
    prob = ResidualProblem(exps, ipmc_opt.Parameters.reference(), list(ipmc_opt.PARAM_NAMES), n_segments=NSEG)
    z = prob.x0() + 0.03 * np.arange(13) / 13
    r, J = prob.residual_and_jacobian(z)
    assert J.shape == (r.size, 13) == (4 * 60, 13)
    np.testing.assert_allclose(r, prob.residual(z), rtol=0, atol=1e-9 * np.abs(r).max())
    h = 1e-5
    for k in range(13):
        e = np.zeros(13)
        e[k] = h
        fd = (prob.residual(z + e) - prob.residual(z - e)) / (2 * h)
        scale = np.abs(J[:, k]).max()
        assert scale > 0, ipmc_opt.PARAM_NAMES[k]
        assert np.abs(fd - J[:, k]).max() <= 1e-5 * scale, ipmc_opt.PARAM_NAMES[k]


def test_internal_coordinates_are_log_for_log_parameters():
    t, v = _step(30)
    prob = ResidualProblem([_experiment(GEOM_A, t, v, ("current_A",))], TRUE, ["c_A", "beta"], n_segments=NSEG)
    z = prob.x0()
    assert z[0] == pytest.approx(math.log(30.0)) and z[1] == pytest.approx(0.25)
    assert prob.parameters_at(z + np.array([math.log(2.0), 0.1]))["c_A"] == pytest.approx(60.0)
    lo, hi = prob.bounds(10.0)
    assert np.exp(lo[0]) == pytest.approx(3.0) and np.exp(hi[0]) == pytest.approx(300.0)
    assert lo[1] == 0.0 and 0.999 < hi[1] < 1.0  # beta < 1 is an open bound


def test_noise_estimate_recovers_white_noise_on_a_smooth_signal():
    rng = np.random.default_rng(3)
    t = np.arange(2000) * 0.01
    y = 1e-3 * np.sin(2 * np.pi * 0.5 * t) + 2e-3 * (t > 5) + 1.5e-6 * rng.standard_normal(t.size)
    assert estimate_noise_sigma(y) == pytest.approx(1.5e-6, rel=0.1)
    with pytest.raises(ipmc_opt.InputError, match="too short"):
        estimate_noise_sigma(np.zeros(3))
    with pytest.raises(ipmc_opt.InputError, match="constant"):
        estimate_noise_sigma(np.zeros(100))
    t, v = _step(50)
    flat = Experiment(GEOM_A, t, v, {"force_N": np.zeros(50)}, source="flat.csv")
    with pytest.raises(ipmc_opt.InputError, match="flat.csv: channel force_N.*--sigma"):
        ResidualProblem([flat], TRUE, ["c_A"], n_segments=NSEG)


def test_nrmse_definition():
    data = np.array([0.0, 1.0, 2.0, 3.0])
    assert nrmse(data + 0.3, data) == pytest.approx(0.1)
    assert nrmse(data, data) == 0.0


def test_fit_recovers_parameters_with_intervals_and_result_structure():
    t, v = _step(250)
    exps = [_experiment(GEOM_A, t, v, ("current_A", "displacement_m"), noise=NOISE, seed=4, name="a.csv"),
            _experiment(GEOM_B, t, 2.0 * np.sin(6 * t), ("current_A", "displacement_m"), noise=NOISE, seed=5, name="b.csv")]
    free = ["c_A", "r_c", "zeta"]
    start = TRUE.replace(c_A=36.0, r_c=25.0, zeta=0.1)
    est = IPMCIdentifier(free=free, start=start, n_segments=NSEG).fit(exps)
    res = est.result_
    assert res.converged
    # Predicting the fitted records reuses the fit's graphs: same outputs as a fresh prediction.
    for mine, fresh in zip(est.predict(exps), predict(est.params_, exps, n_segments=NSEG)):
        for c in fresh:
            np.testing.assert_allclose(mine[c], fresh[c], rtol=1e-12, atol=1e-15)
    for n in free:
        assert est.params_[n] == pytest.approx(TRUE[n], rel=0.02), n
        lo, hi = est.ci95_[n]
        assert lo < est.params_[n] < hi
        # Log-scaled: the interval is symmetric in log, so the value is its geometric centre.
        assert math.sqrt(lo * hi) == pytest.approx(est.params_[n], rel=1e-9)
        assert est.stderr_[n] > 0
    assert est.covariance_.shape == (3, 3) and np.allclose(np.diag(est.correlation_), 1.0)
    d = res.to_dict()
    assert set(d) == {"parameters", "fit", "solver", "warnings", "identifiability", "covariance"}
    assert d["identifiability"]["names"] == list(est.free_names_) and d["identifiability"]["combinations"] == []
    assert d["covariance"]["names"] == list(est.free_names_) and np.array_equal(d["covariance"]["matrix"], est.covariance_)
    # the 13 strip parameters, then the sensing coupling, tied to alpha_0 (so reading the file keeps the tie)
    assert list(d["parameters"]) == list(ipmc_opt.PARAM_NAMES) + ["gamma_s"]
    assert d["parameters"].pop("gamma_s")["tied_to"] == "alpha_0"
    for n, entry in d["parameters"].items():
        assert set(entry) == {"value", "unit", "stderr", "ci95", "free"}
        assert entry["free"] == (n in free)
        if n not in free:
            assert entry["stderr"] is None and entry["ci95"] is None and entry["value"] == TRUE[n]
    assert set(d["fit"]) == {"a.csv", "b.csv"} and set(d["fit"]["a.csv"]) == {"current_A", "displacement_m"}
    assert d["fit"]["a.csv"]["displacement_m"]["nrmse"] < 0.01
    assert d["solver"]["status"] == "converged" and d["solver"]["iterations"] >= 1 and d["solver"]["seconds"] > 0
    text = json.dumps(d)  # JSON-serialisable without NaN
    assert "NaN" not in text
    table = str(res)
    assert "c_A" in table and "95 % interval" in table and "a.csv" in table
    # Held-out prediction with the fitted set.
    held = _experiment(GEOM_A, t, np.where(t > 0.5, -1.0, 0.5), ("current_A", "displacement_m"), noise=NOISE, seed=6)
    table = validate(est.params_, [held], n_segments=NSEG)
    assert table["x.csv"]["displacement_m"]["nrmse"] < 0.02
    pred = predict(est.params_, [held], n_segments=NSEG)[0]
    assert set(pred) == {"current_A", "displacement_m"}


def test_lm_and_ipopt_reach_the_same_optimum():
    t, v = _step(150)
    exps = [_experiment(GEOM_A, t, v, ("current_A", "displacement_m"), noise=NOISE, seed=7)]
    start = TRUE.replace(c_A=40.0, alpha_0=0.14)
    a = IPMCIdentifier(free=["c_A", "alpha_0"], start=start, n_segments=NSEG, method="lm").fit(exps)
    b = IPMCIdentifier(free=["c_A", "alpha_0"], start=start, n_segments=NSEG, method="ipopt").fit(exps)
    assert a.result_.converged and b.result_.converged
    for n in ("c_A", "alpha_0"):
        assert a.params_[n] == pytest.approx(b.params_[n], rel=1e-5)
    assert a.result_.solver["cost"] == pytest.approx(b.result_.solver["cost"], rel=1e-8)


def test_alpha_and_E_not_identifiable_without_a_force_record():
    # Curvature depends on alpha_0 c_A / E and the first mode on E / rho_m: with current and
    # displacement only, scaling alpha_0, E and rho_m together changes nothing.
    t, v = _step(200)
    exps = [_experiment(GEOM_A, t, v, ("current_A", "displacement_m"), noise=NOISE, seed=8)]
    est = IPMCIdentifier(free=["alpha_0", "E", "rho_m"], start=TRUE.replace(alpha_0=0.12), n_segments=NSEG).fit(exps)
    d = est.result_.to_dict()
    held = [n for n in ("alpha_0", "E", "rho_m") if not d["parameters"][n]["free"]]
    assert len(held) == 1
    assert d["parameters"][held[0]]["ci95"] is None and d["parameters"][held[0]]["stderr"] is None
    assert any("alpha_0" in w and "E" in w for w in d["warnings"])
    # The remaining two are determined once one member of the combination is held.
    assert len(est.free_names_) == 2 and all(np.isfinite(est.stderr_[n]) for n in est.free_names_)


def test_force_record_makes_alpha_and_E_identifiable():
    t, v = _step(200)
    exps = [_experiment(GEOM_A, t, v, ("current_A", "displacement_m"), noise=NOISE, seed=9, name="free.csv"),
            _experiment(GEOM_A, t, 2 * v, ("current_A", "force_N"), noise={**NOISE, "force_N": 1e-5}, seed=10, name="blocked.csv")]
    est = IPMCIdentifier(free=["alpha_0", "E", "rho_m"], start=TRUE.replace(alpha_0=0.12, E=0.22e9), n_segments=NSEG).fit(exps)
    assert est.free_names_ == ["alpha_0", "E", "rho_m"]
    assert not est.result_.warnings
    assert est.params_["alpha_0"] == pytest.approx(0.11, rel=0.03)
    assert est.params_["E"] == pytest.approx(0.25e9, rel=0.03)


def test_bad_configuration_raises_input_error():
    t, v = _step(30)
    exps = [_experiment(GEOM_A, t, v, ("current_A",))]
    with pytest.raises(ipmc_opt.InputError, match="method"):
        IPMCIdentifier(method="newton").fit(exps)
    with pytest.raises(ipmc_opt.InputError, match="both free and fixed"):
        IPMCIdentifier(free=["c_A"], fixed={"c_A": 30.0}).fit(exps)
    with pytest.raises(ipmc_opt.InputError, match="unknown parameter"):
        IPMCIdentifier(free=["c_B"]).fit(exps)
    with pytest.raises(ipmc_opt.InputError, match="no experiments"):
        IPMCIdentifier().fit([])
    with pytest.raises(ipmc_opt.InputError, match="out of range"):
        IPMCIdentifier(fixed={"beta": 1.5}).fit(exps)
    with pytest.raises(ipmc_opt.InputError, match="sigma"):
        ResidualProblem(exps, TRUE, ["c_A"], n_segments=NSEG, sigma={"current_A": -1.0})
    with pytest.raises(ipmc_opt.InputError, match="not fitted"):
        IPMCIdentifier().predict(exps)


def test_not_converged_is_reported():
    t, v = _step(100)
    exps = [_experiment(GEOM_A, t, v, ("current_A", "displacement_m"), noise=NOISE, seed=11)]
    est = IPMCIdentifier(free=["c_A", "r_c"], start=TRUE.replace(c_A=60.0, r_c=10.0), max_iter=1, n_segments=NSEG).fit(exps)
    assert est.result_.solver["status"] == "max_iterations"
    assert not est.result_.converged


def test_result_params_round_trip_through_json(tmp_path):
    t, v = _step(100)
    exps = [_experiment(GEOM_A, t, v, ("current_A",), noise=NOISE, seed=12)]
    est = IPMCIdentifier(free=["c_A"], start=TRUE.replace(c_A=33.0), n_segments=NSEG).fit(exps)
    path = tmp_path / "r.json"
    est.result_.to_json(path)
    back = ipmc_opt.Parameters.from_json(path)
    assert back["c_A"] == pytest.approx(est.params_["c_A"], rel=1e-12)
    assert back.free_names == ("c_A",)
    assert isinstance(est.result_, IdentificationResult)


@pytest.mark.slow
def test_multistart_in_processes_matches_sequential():
    t, v = _step(100)
    exps = [_experiment(GEOM_A, t, v, ("current_A", "displacement_m"), noise=NOISE, seed=13)]
    kw = dict(free=["c_A", "r_c"], start=TRUE.replace(c_A=40.0), n_segments=NSEG, multistart=3, random_state=1)
    seq = IPMCIdentifier(n_jobs=1, **kw).fit(exps)
    par = IPMCIdentifier(n_jobs=2, **kw).fit(exps)
    assert len(par.result_.solver["starts"]) == 3
    assert [s["cost"] for s in par.result_.solver["starts"]] == pytest.approx([s["cost"] for s in seq.result_.solver["starts"]], rel=1e-10)
    assert par.params_["c_A"] == pytest.approx(seq.params_["c_A"], rel=1e-10)


def test_poorly_determined_parameter_is_held_with_a_warning():
    # 0.8 s of a noisy displacement record says little about a 6 s relaxation time.
    t, v = _step(80)
    exps = [_experiment(GEOM_A, t, v, ("displacement_m",), noise={"displacement_m": 1e-4}, seed=3)]
    est = IPMCIdentifier(free=["alpha_0", "tau"], start=TRUE.replace(tau=4.0), n_segments=NSEG).fit(exps)
    d = est.result_.to_dict()
    assert d["parameters"]["tau"] == {"value": 4.0, "unit": "s", "stderr": None, "ci95": None, "free": False}
    assert d["parameters"]["alpha_0"]["free"] and d["parameters"]["alpha_0"]["ci95"] is not None
    assert any("tau" in w and "standard error" in w for w in d["warnings"])
    # With a loose limit the same fit keeps tau free, with a wide asymmetric interval.
    loose = IPMCIdentifier(free=["alpha_0", "tau"], start=TRUE.replace(tau=4.0), n_segments=NSEG, max_internal_stderr=5.0).fit(exps)
    lo, hi = loose.ci95_["tau"]
    value = loose.params_["tau"]
    assert hi - value > value - lo > 0


def test_misfit_is_reported_before_the_weights_absorb_it():
    # Data with back-relaxation (beta = 0.25) fitted with beta held at 0: the model cannot follow.
    t, v = _step(300)
    exps = [_experiment(GEOM_A, t, v, ("displacement_m",), noise=NOISE, seed=14)]
    est = IPMCIdentifier(free=["alpha_0"], start=TRUE, fixed={"beta": 0.0}, n_segments=NSEG).fit(exps)
    assert any("times the noise level" in w and "x.csv" in w for w in est.result_.warnings)
    good = IPMCIdentifier(free=["alpha_0"], start=TRUE.replace(alpha_0=0.12), n_segments=NSEG).fit(exps)
    assert not any("noise level" in w for w in good.result_.warnings)


@pytest.mark.slow
def test_interval_coverage_over_noise_realisations():
    # The 95 % intervals are honest when they cover the truth ~95 % of the time over repeated noise.
    t, v = _step(200)
    free = ["c_A", "r_c", "alpha_0", "zeta"]
    start = TRUE.replace(c_A=33.0, r_c=27.0, alpha_0=0.12, zeta=0.1)
    hits = []
    for seed in range(20):
        exps = [_experiment(GEOM_A, t, v, ("current_A", "displacement_m"), noise=NOISE, seed=100 + seed),
                _experiment(GEOM_B, t, 1.5 * np.sin(7 * t), ("current_A", "displacement_m"), noise=NOISE, seed=200 + seed)]
        est = IPMCIdentifier(free=free, start=start, n_segments=NSEG).fit(exps)
        assert est.result_.converged
        hits += [est.ci95_[n][0] <= TRUE[n] <= est.ci95_[n][1] for n in free]
    assert np.mean(hits) >= 0.85, np.mean(hits)
