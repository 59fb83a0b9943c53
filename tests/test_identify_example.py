"""Parameter recovery on the shipped synthetic example set (examples/data/)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import ipmc_opt
from identification.data import read_experiment
from identification.fit import IPMCIdentifier, validate
from conftest import EXAMPLE_DATA

DATA = EXAMPLE_DATA
TIGHT = ("c_A", "r_c", "r_p", "alpha_0", "E")  # within 5 %; the rest within 15 %


def _truth() -> dict:
    return json.loads((DATA / "TRUE_PARAMETERS.json").read_text())


def _files() -> list[Path]:
    return sorted(DATA.glob("*.csv"))


def test_example_set_is_as_documented():
    truth = _truth()
    ref = ipmc_opt.Parameters.reference()
    # Every generating value differs from the reference strip by at least 10 %.
    for n in ipmc_opt.PARAM_NAMES:
        assert abs(truth["parameters"][n]["value"] / ref[n] - 1) >= 0.1, n
    exps = [read_experiment(f) for f in _files()]
    sizes = {(e.geometry.length, e.geometry.width, e.geometry.thickness) for e in exps}
    assert len(sizes) >= 2
    assert sum("force_N" in e.channels for e in exps) >= 1
    assert sum("displacement_m" in e.channels for e in exps) >= 2
    assert all(np.max(np.abs(e.voltage)) <= 3.0 for e in exps)
    assert all(any("synthetic" in str(c).lower() for c in e.metadata.get("comments", [])) for e in exps)
    assert list((DATA / "validation").glob("*.csv")), "held-out file missing"
    total = sum(f.stat().st_size for f in DATA.rglob("*"))
    assert total < 3e6


def test_example_data_match_the_current_model():
    # Guards against stale files: the records must be the fine "true" model's response to the
    # true parameters plus noise of the documented size (rerun examples/make_example_data.py otherwise).
    truth = _truth()
    params = ipmc_opt.Parameters.from_dict(truth)
    rows = {"current_A": "current", "displacement_m": "displacement", "force_N": "blocked_force"}
    k = truth["substeps"]
    for f in _files() + sorted((DATA / "validation").glob("*.csv")):
        e = read_experiment(f)
        fine_t = e.t[0] + np.arange(e.t.size * k) * e.dt / k
        res = ipmc_opt.IPMCModel(e.geometry, n_segments=truth["n_segments"]).simulate(fine_t, np.repeat(e.voltage, k), params)
        for c, y in e.channels.items():
            ratio = np.std(y - getattr(res, rows[c])[::k]) / truth["noise_sigma"][c]
            assert 0.85 < ratio < 1.15, (f.name, c, ratio)


@pytest.fixture(scope="module")
def fitted():
    exps = [read_experiment(f) for f in _files()]
    return IPMCIdentifier().fit(exps)


@pytest.mark.slow
def test_recovers_generating_parameters(fitted):
    truth = _truth()["parameters"]
    res = fitted.result_
    assert res.converged, res.solver
    assert fitted.free_names_ == list(ipmc_opt.PARAM_NAMES), res.warnings
    for n in ipmc_opt.PARAM_NAMES:
        err = abs(fitted.params_[n] / truth[n]["value"] - 1)
        assert err < (0.05 if n in TIGHT else 0.15), (n, err)


@pytest.mark.slow
def test_intervals_cover_the_true_values(fitted):
    truth = _truth()["parameters"]
    inside = [fitted.ci95_[n][0] <= truth[n]["value"] <= fitted.ci95_[n][1] for n in fitted.free_names_]
    assert np.mean(inside) >= 0.8, dict(zip(fitted.free_names_, inside))


@pytest.mark.slow
def test_held_out_experiment_is_predicted(fitted):
    held = [read_experiment(f) for f in sorted((DATA / "validation").glob("*.csv"))]
    table = validate(fitted.params_, held, n_segments=fitted.n_segments)
    for f, ch in table.items():
        for c, d in ch.items():
            assert d["nrmse"] < 0.05, (f, c, d)
