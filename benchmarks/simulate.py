"""Benchmark: CasADi simulator and its exact Jacobian against a numpy/Radau baseline.

The reference strip, n = 20, 20 s sampled at 1 kHz, a +-2 V square wave at
0.5 Hz. Baseline, timed in the same run: the same equations as a plain numpy
right-hand side on ``scipy.integrate.solve_ivp(method="Radau", rtol=1e-6)``
(``benchmarks/numpy_reference.py``), restarted at each voltage switch.
Accuracy is measured against the baseline and against a converged reference
(Radau at rtol = 1e-10). Prints times and ratios.

Usage: ``python benchmarks/simulate.py [--duration 20] [--no-jit] [--no-converged]``
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from numpy_reference import NumpyStrip  # noqa: E402

import ipmc_opt  # noqa: E402


def nrmse(a: np.ndarray, b: np.ndarray) -> float:
    """Root-mean-square error of ``a`` against ``b``, relative to the range of ``b``."""
    return float(np.sqrt(np.mean((a - b) ** 2)) / np.ptp(b))


def best_of(fn, repeat: int = 3) -> float:
    """Fastest wall time of ``repeat`` calls [s]."""
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=20.0, help="record length [s] (default 20)")
    ap.add_argument("--no-jit", action="store_true", help="skip the JIT-compiled variant")
    ap.add_argument("--no-converged", action="store_true", help="skip the tight-tolerance reference")
    args = ap.parse_args()

    geo = ipmc_opt.Geometry.reference()
    params = ipmc_opt.Parameters.reference()
    t = np.arange(int(round(args.duration * 1000))) * 1e-3
    V = 2.0 * np.where(np.mod(t, 2.0) < 1.0, 1.0, -1.0)
    print(f"reference strip, n = 20, {t.size} samples at 1 kHz, +-2 V square wave at 0.5 Hz")

    strip = NumpyStrip(dict(params), geo.length, geo.width, geo.thickness, n=20)
    t0 = time.perf_counter()
    base = strip.simulate(t, V, rtol=1e-6)
    t_base = time.perf_counter() - t0
    print(f"baseline numpy + solve_ivp(Radau, rtol=1e-6): {t_base:8.3f} s")
    conv = None
    if not args.no_converged:
        t0 = time.perf_counter()
        conv = NumpyStrip(dict(params), geo.length, geo.width, geo.thickness, n=20).simulate(t, V, rtol=1e-10)
        print(f"converged reference (Radau, rtol=1e-10):       {time.perf_counter() - t0:8.3f} s")

    p, g, x0 = params.vector(), geo.vector(), np.zeros(2 * 20 + 8)
    rows = []
    for jit in ([False] if args.no_jit else [False, True]):
        model = ipmc_opt.IPMCModel(geo, n_segments=20, jit=jit)
        label = "CasADi JIT (gcc -O2)" if jit else "CasADi VM"
        t0 = time.perf_counter()
        res = model.simulate(t, V, params)
        t_build = time.perf_counter() - t0
        t_sim = best_of(lambda: model.simulate(t, V, params))
        sens = model.sensitivity_function(t.size, "p", ("displacement",), laser_at_tip=True)
        t0 = time.perf_counter()
        y, dy = sens(V[None, :], p, g, 1e-3, x0)
        t_jbuild = time.perf_counter() - t0
        t_jac = best_of(lambda: sens(V[None, :], p, g, 1e-3, x0), repeat=2)
        err = {k: nrmse(getattr(res, k), base[k]) for k in ("current", "displacement")}
        line = (f"{label:22s} simulate {t_sim:7.3f} s (first call incl. build {t_build:6.2f} s)  "
                f"speed-up vs Radau {t_base / t_sim:7.1f}x\n"
                f"{'':22s} 13-parameter Jacobian {t_jac:7.3f} s (first call {t_jbuild:6.2f} s)  "
                f"= {t_jac / t_sim:5.2f}x one simulation (central differences: 26x)\n"
                f"{'':22s} NRMSE vs baseline: current {err['current']:.2e}, displacement {err['displacement']:.2e}")
        if conv is not None:
            line += (f"\n{'':22s} NRMSE vs converged: current {nrmse(res.current, conv['current']):.2e}, "
                     f"displacement {nrmse(res.displacement, conv['displacement']):.2e}"
                     f"  (baseline itself: {nrmse(base['displacement'], conv['displacement']):.2e})")
        rows.append(line)
        J = np.asarray(dy)
        assert J.shape == (13, t.size) and np.all(np.isfinite(J))
    print("\n".join(rows))


if __name__ == "__main__":
    main()
