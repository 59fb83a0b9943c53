"""The fit's evaluation path: experiments in threads equal serial, timers, ``identify --verbose``."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from identification.data import read_experiment
from identification.residuals import ResidualProblem, reset_timings, timings
from ipmc_cli import main
from ipmc_opt import InputError, PARAM_NAMES, Parameters

DATA = Path(__file__).resolve().parents[1] / "examples" / "data"


def test_threaded_evaluation_equals_serial_bit_for_bit():
    """All six example experiments, all 13 parameters free, at a point away from the start."""
    exps = [read_experiment(p) for p in sorted(DATA.glob("*.csv"))]
    start = Parameters.reference()
    serial = ResidualProblem(exps, start, list(PARAM_NAMES), threads=1)
    threaded = ResidualProblem(exps, start, list(PARAM_NAMES), threads=4)
    z = serial.x0() + 0.05 * np.sin(np.arange(len(PARAM_NAMES)))
    r0, J0 = serial.residual_and_jacobian(z)
    assert J0.shape == (serial.n_data, len(PARAM_NAMES)) and np.all(np.isfinite(J0))
    reset_timings()
    for _ in range(3):  # repeated: a race between threads would show up as a difference
        r1, J1 = threaded.residual_and_jacobian(z)
        np.testing.assert_array_equal(r1, r0)
        np.testing.assert_array_equal(J1, J0)
    np.testing.assert_array_equal(threaded.residual(z), serial.residual(z))
    np.testing.assert_array_equal(threaded.residual(z), r0)
    t = timings()
    assert t["jacobians"] == 3 and t["simulations"] == 3 and t["jacobian_s"] > 0 and t["simulation_s"] > 0
    with pytest.raises(InputError, match="threads"):
        ResidualProblem(exps, start, ["c_A"], threads=0)


def test_identify_verbose_prints_the_time_split(tmp_path, capsys):
    out = tmp_path / "r.json"
    rc = main(["identify", str(DATA / "A_step_1V.csv"), "--out", str(out), "--free", "c_A,r_c",
               "--max-iter", "3", "--verbose", "--quiet"])
    stdout = capsys.readouterr().out
    assert rc in (0, 1) and out.exists()
    line = next(ln for ln in stdout.splitlines() if ln.startswith("time split"))
    for part in ("build/load graphs", "simulation", "Jacobian", "linear algebra"):
        assert part in line
