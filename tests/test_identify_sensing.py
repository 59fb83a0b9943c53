"""Identification from sensing records: recovery of gamma_s (and r_c) from a finer "true" strip, bad files."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from identification.sensing import fit_sensing, read_sensing_record
from ipmc_opt import InputError, IPMCModel, Parameters
from ipmc_opt.sensing_cli import write_sensing_csv

REF = Parameters.reference()
#: The "true" strip: senses 1.6x more strongly than reciprocity predicts, r_c 20 % above the reference.
TRUE = REF.replace(r_c=30.0)
TRUE_GAMMA = 0.21


def _records(tmp_path, noise=1e-3):
    """A short-circuit sine and an open-circuit step record of the true strip (n = 40), with noise."""
    rng = np.random.default_rng(7)
    fine = IPMCModel(n_segments=40)
    t = np.arange(0, 6, 0.01)
    out = []
    for name, d, load in (("short.csv", 0.5e-3 * np.sin(2 * np.pi * 0.4 * t), "short"),
                          ("open.csv", np.where(t > 0.5, 0.5e-3, 0.0), "open")):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            res = fine.simulate_sensing(t, displacement=d, load=load, params=TRUE, gamma_s=TRUE_GAMMA)
        for ch in ("current", "voltage", "force"):
            y = getattr(res, ch)
            setattr(res, ch, y + noise * np.max(np.abs(y)) * rng.standard_normal(y.size))
        path = tmp_path / name
        write_sensing_csv(path, res, fine.geometry)
        out.append(path)
    return out


def test_sensing_records_recover_gamma_s_and_r_c(tmp_path):
    records = [read_sensing_record(p) for p in _records(tmp_path)]
    assert records[1].load_ohm == np.inf and list(records[1].channels) == ["terminal_voltage_V", "reaction_force_N"]
    assert list(records[0].channels) == ["current_A", "reaction_force_N"]
    fit = fit_sensing(records, REF, free=("gamma_s", "r_c"), n_segments=10)
    assert fit.status == "converged"
    assert fit.values["gamma_s"] == pytest.approx(TRUE_GAMMA, rel=0.05)
    assert fit.values["r_c"] == pytest.approx(30.0, rel=0.05)
    assert fit.stderr["gamma_s"] < 0.05 * fit.values["gamma_s"]
    assert fit.unidentifiable == []


def test_sensing_alone_cannot_separate_gamma_s_from_c_a(tmp_path):
    """Sensing records see gamma_s * c_A: freeing both leaves a weak combination (or a poor conditioning)."""
    records = [read_sensing_record(p) for p in _records(tmp_path, noise=0.0)][:1]
    fit = fit_sensing(records, REF, free=("gamma_s", "c_A", "r_c"), gamma_s=TRUE_GAMMA, n_segments=10,
                      max_iter=5)
    assert fit.condition_number > 1e2


def test_bad_sensing_files(tmp_path):
    geo = "# length_m: 0.03\n# width_m: 0.005\n# thickness_m: 0.0002\n"
    cases = [
        (geo + "time_s,imposed_displacement_m,current_A\n0,0,0\n0.01,1e-4,1e-9\n", "needs a '# mode: sensing' line"),
        ("# mode: actuation\n" + geo + "time_s,imposed_displacement_m,current_A\n0,0,0\n0.01,1e-4,0\n", "'# mode: actuation' is not a sensing record"),
        ("# mode: sensing\n" + geo + "time_s,imposed_displacement_m,current_A\n0,0,0\n0.01,1e-4\n", "line 7: 2 values"),
        ("# mode: sensing\n" + geo + "time_s,imposed_displacement_m\n0,0\n0.01,1e-4\n", "no measured output"),
        ("# mode: sensing\n" + geo + "time_s,current_A\n0,0\n0.01,1e-9\n", "imposed_displacement_m"),
        ("# mode: sensing\n" + geo + "time_s,imposed_displacement_m,speed_m\n0,0,0\n0.01,1e-4,0\n", "unknown column"),
        ("# mode: sensing\n# load_ohm: 5x\n" + geo + "time_s,imposed_displacement_m,current_A\n0,0,0\n0.01,1e-4,0\n",
         "load"),
        ("# mode: sensing\n# load_ohm: inf\n" + geo + "time_s,imposed_displacement_m,current_A\n0,0,0\n0.01,1e-4,0\n",
         "open-circuit"),
        ("# mode: sensing\ntime_s,imposed_displacement_m,current_A\n0,0,0\n0.01,1e-4,0\n", "geometry"),
    ]
    for k, (text, words) in enumerate(cases):
        path = tmp_path / f"bad{k}.csv"
        path.write_text(text)
        with pytest.raises(InputError, match=words):
            read_sensing_record(path)
