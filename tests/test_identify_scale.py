"""Identification at lab scale: no m x m intermediate, 80 000 and 10^6 residuals through ``ipmc identify``."""

from __future__ import annotations

import json
import math
import resource
import subprocess
import sys
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

import ipmc_cli
import ipmc_opt
from identification.data import write_csv, write_hdf5
from identification.least_squares import covariance_from_jacobian, identifiability
from identification.synthetic import synthetic_experiments

ROOT = Path(__file__).resolve().parents[1]


def test_identifiability_and_covariance_of_a_tall_jacobian_need_no_m_by_m_array():
    # 400 000 x 6: a full SVD would ask for a 400 000^2 U (1.3 TB); the thin route
    # needs about one scaled copy of J.
    rng = np.random.default_rng(0)
    m, n = 400_000, 6
    J = rng.standard_normal((m, n)) * np.logspace(0, 5, n)
    J[:, 5] = J[:, 4] * 2.0 + 1e-9 * J[:, 0] * 1e4  # nearly collinear pair, relative singular value ~1e-9
    tracemalloc.start()
    try:
        ident = identifiability(J, [f"p{i}" for i in range(n)])
        cov = covariance_from_jacobian(J[:, :4], cost=0.5 * m, n_data=m)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 2.5 * J.nbytes, f"peak {peak / 1e6:.0f} MB for a {J.nbytes / 1e6:.0f} MB Jacobian"
    # Same answer as numpy's SVD of the scaled matrix.
    Js = J / np.linalg.norm(J, axis=0)
    s_ref = np.linalg.svd(Js, compute_uv=False)
    np.testing.assert_allclose(ident.singular_values, s_ref, rtol=1e-6)
    assert [c.names for c in ident.combinations] == [["p5", "p4"]] or [c.names for c in ident.combinations] == [["p4", "p5"]]
    ref = np.linalg.inv(J[:, :4].T @ J[:, :4]) * (2 * 0.5 * m / (m - 4))
    np.testing.assert_allclose(cov, ref, rtol=1e-8)
    assert np.all(np.isinf(covariance_from_jacobian(J, cost=0.5 * m)))  # the collinear pair: not estimable
    # A wide Jacobian (fewer residuals than parameters) still names the null space.
    wide = identifiability(rng.standard_normal((2, 4)))
    assert len(wide.combinations) == 2 and wide.singular_values.shape == (4,)
    json.dumps(wide.to_dict(), allow_nan=False)  # inf condition number -> null, strict JSON


@pytest.mark.slow
def test_eighty_thousand_residuals_identify_with_the_full_result(tmp_path):
    # The case that crashed (identifiability asked for an 80 000^2 matrix): four 20 s
    # records at 500 Hz, current and displacement. E is fixed (no force record: only
    # alpha_0 * E is seen), the rest is fitted from the reference start.
    true = ipmc_opt.Parameters.reference().replace(c_A=33.0, r_c=27.0, alpha_0=0.12, tau=7.0, zeta=0.11)
    exps = synthetic_experiments(4, 20.0, 500.0, params=true, n_segments=4, seed=3)
    paths = []
    for e in exps:
        paths.append(tmp_path / f"{e.source}.csv")
        write_csv(e, paths[-1])
    out, fig = tmp_path / "r.json", tmp_path / "r.png"
    status = ipmc_cli.main(["identify", *map(str, paths), "--out", str(out), "--plot", str(fig), "--fix", "E=2e8", "--n-segments", "4", "--quiet"])
    assert status == 0
    res = json.loads(out.read_text())
    assert res["solver"]["status"] == "converged" and res["solver"]["n_data"] == 80_000
    assert sorted(res["fit"]) == sorted(p.name for p in paths)
    for name, entry in res["parameters"].items():
        if name == "E":
            assert entry["free"] is False and entry["ci95"] is None
            continue
        if name == "gamma_s":  # the sensing coupling: actuation records do not see it; tied to alpha_0
            assert entry["free"] is False and entry["tied_to"] == "alpha_0"
            continue
        if not entry["free"]:  # held because the data could not determine it: must be said
            assert any(name in w for w in res["warnings"]), (name, res["warnings"])
            continue
        lo, hi = entry["ci95"]
        assert lo < entry["value"] < hi and entry["stderr"] > 0
        # Within 5 standard errors of the generating value (13 parameters: not the 95 % band).
        assert abs(entry["value"] - true[name]) < 5 * entry["stderr"] + 1e-9 * abs(true[name]), (name, entry, true[name])
    ident = res["identifiability"]
    free = [n for n, e in res["parameters"].items() if e["free"]]
    assert ident["names"] == free and len(ident["singular_values"]) == len(free)
    assert ident["condition_number"] is not None and math.isfinite(ident["condition_number"]) and ident["combinations"] == []
    for f in res["fit"].values():
        assert f["current_A"]["nrmse"] < 0.01 and f["displacement_m"]["nrmse"] < 0.01
    assert fig.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and fig.stat().st_size > 10_000


@pytest.mark.slow
def test_a_million_residuals_through_the_cli_stay_below_the_memory_bound(tmp_path):
    # Ten 50 s records at 1 kHz, current and displacement: 10^6 residuals, 11 free
    # parameters (E and R_0 fixed: with one segment R_0 is in series with the sheet
    # resistance), fit + covariance + identifiability + plot in a child process.
    # One segment and one LM iteration from the generating values keep the test short;
    # the memory of the fit itself is what is bounded. Shorter records than 100 s:
    # building a CasADi record function costs ~7 kB per sample of the longest record.
    exps = synthetic_experiments(10, 50.0, 1000.0, n_segments=1, seed=1)
    paths = []
    for e in exps:
        paths.append(tmp_path / f"{e.source}.h5")
        write_hdf5(e, paths[-1])
    out, fig = tmp_path / "big.json", tmp_path / "big.png"
    cmd = [sys.executable, "-m", "ipmc_cli", "identify", *map(str, paths), "--out", str(out), "--plot", str(fig),
           "--n-segments", "1", "--fix", "E=2e8", "--fix", "R_0=1.0", "--max-iter", "1", "--quiet"]
    before = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=600)
    peak_mb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024  # Linux: kB
    assert before / 1024 < 1500, "an earlier child already exceeded the bound; the measurement would be void"
    assert proc.returncode in (0, 1), proc.stderr  # 1: one iteration is not convergence
    res = json.loads(out.read_text())
    assert res["solver"]["n_data"] == 1_000_000
    free = [n for n, e in res["parameters"].items() if e["free"]]
    assert len(free) == 11 and all(res["parameters"][n]["ci95"] is not None for n in free)
    assert len(res["identifiability"]["singular_values"]) == 11
    assert fig.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    print(f"ipmc identify, 10^6 residuals x 11 parameters: child peak RSS {peak_mb:.0f} MB")
    assert peak_mb < 1500, f"ipmc identify on 10^6 residuals peaked at {peak_mb:.0f} MB"


def test_plot_of_a_long_record_is_a_min_max_band(tmp_path):
    from identification.data import Experiment
    from identification.report import _envelope, plot_fit

    t = np.arange(7) * 0.5
    v = np.array([3.0, -1.0, 2.0, 5.0, 0.0, 4.0, -2.0])
    tb, lo, hi = _envelope(t, v, 3)
    np.testing.assert_array_equal(tb, [0.0, 1.5, 3.0])
    np.testing.assert_array_equal(lo, [-1.0, 0.0, -2.0])
    np.testing.assert_array_equal(hi, [3.0, 5.0, -2.0])
    # 300 000 samples, two channels: drawn as bands, the figure is still written.
    n = 300_000
    tt = np.arange(n) * 1e-3
    g = ipmc_opt.Geometry(length=30e-3, width=5e-3, thickness=0.2e-3)
    exp = Experiment(g, tt, np.sin(tt), {"current_A": 1e-3 * np.sin(tt), "displacement_m": 1e-4 * np.cos(tt)}, source="long.csv")
    fig = tmp_path / "long.png"
    plot_fit([exp], [{"current_A": 1e-3 * np.sin(tt) * 1.01, "displacement_m": 1e-4 * np.cos(tt)}], fig)
    assert fig.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
