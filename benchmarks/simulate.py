"""Benchmark: CasADi simulator and its exact Jacobian against a numpy/Radau baseline.

The reference strip, n = 20, 20 s sampled at 1 kHz, a +-2 V square wave at
0.5 Hz. Baseline, timed in the same run: the same equations as a plain numpy
right-hand side on ``scipy.integrate.solve_ivp(method="Radau", rtol=1e-6)``
(``benchmarks/numpy_reference.py``), restarted at each voltage switch.
Accuracy is measured against the baseline and against a converged reference
(Radau at rtol = 1e-10).

Modes: the default (``jit="auto"``: compiled with the system C compiler and
kept in the per-user cache of ``ipmc_opt.compile``, so a second run loads it
instead of compiling) and CasADi's virtual machine (``jit=False``). For each:
simulation time and speed-up against Radau, the 13-parameter Jacobian as a
multiple of one simulation, and for the compiled step its floating-point
operation count (from the instructions of the CasADi step graph) and the
fraction of this machine's scalar throughput it achieves. The throughput is
measured in the same run by a small C kernel (independent scalar multiply-add
chains, the same compiler flags, no SIMD), so it is the limit for straight-line
scalar code like the generated step.

Times are best-of wall times; CPU times (``process_time``) are printed beside
them because on a shared machine they are far less sensitive to other load.

Usage: ``python benchmarks/simulate.py [--duration 20] [--no-vm] [--no-converged]``
"""

from __future__ import annotations

import argparse
import os
import platform
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

import casadi as ca
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from numpy_reference import NumpyStrip  # noqa: E402

import ipmc_opt  # noqa: E402
from ipmc_opt import compile as ipmc_compile  # noqa: E402

#: CasADi instructions that are not floating-point operations.
_NOT_FLOPS = {ca.OP_INPUT, ca.OP_OUTPUT, ca.OP_CONST, ca.OP_PARAMETER}
#: Transcendental / library calls (counted as one operation each, listed separately).
_CALLS = {ca.OP_EXP, ca.OP_LOG, ca.OP_SQRT, ca.OP_SIN, ca.OP_COS, ca.OP_POW, ca.OP_CONSTPOW, ca.OP_TANH,
          ca.OP_SINH, ca.OP_COSH}

_KERNEL = r"""
#include <stdio.h>
#include <time.h>
int main(int argc, char **argv) {
    /* 8 independent multiply-add chains: enough instruction-level parallelism to fill the
       scalar floating-point units; the constants keep the values bounded and non-denormal. */
    volatile double seed = argc > 5 ? 1.0 : 0.999999;
    double a = seed, b = 1e-9;
    double x0 = 0.1, x1 = 0.2, x2 = 0.3, x3 = 0.4, x4 = 0.5, x5 = 0.6, x6 = 0.7, x7 = 0.8;
    long n = 200000000L;
    clock_t c0 = clock();
    for (long i = 0; i < n; i++) {
        x0 = x0 * a + b; x1 = x1 * a + b; x2 = x2 * a + b; x3 = x3 * a + b;
        x4 = x4 * a + b; x5 = x5 * a + b; x6 = x6 * a + b; x7 = x7 * a + b;
    }
    double s = (double)(clock() - c0) / CLOCKS_PER_SEC;
    printf("%.17g %.17g\n", 16.0 * n / s, x0 + x1 + x2 + x3 + x4 + x5 + x6 + x7);
    return 0;
}
"""


def nrmse(a: np.ndarray, b: np.ndarray) -> float:
    """Root-mean-square error of ``a`` against ``b``, relative to the range of ``b``."""
    return float(np.sqrt(np.mean((a - b) ** 2)) / np.ptp(b))


def best_of(fn, repeat: int = 3) -> tuple[float, float]:
    """Fastest wall time and fastest CPU time of ``repeat`` calls [s]."""
    wall, cpu = [], []
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return min(wall), min(cpu)


def step_flops(fn: ca.Function) -> tuple[int, int, int]:
    """(instructions, floating-point operations, of which library calls) of an SX function."""
    ops = Counter(fn.instruction_id(k) for k in range(fn.n_instructions()))
    flops = sum(v for k, v in ops.items() if k not in _NOT_FLOPS)
    calls = sum(v for k, v in ops.items() if k in _CALLS)
    return fn.n_instructions(), flops, calls


def scalar_throughput() -> float | None:
    """Measured scalar floating-point operations per CPU second (None without a C compiler)."""
    cc = ipmc_compile.find_compiler()
    if cc is None:
        return None
    with tempfile.TemporaryDirectory() as tmp:
        src, exe = os.path.join(tmp, "k.c"), os.path.join(tmp, "k")
        Path(src).write_text(_KERNEL)
        flags = [f for f in ipmc_compile.COMPILE_FLAGS if f not in ("-shared", "-fPIC")]
        subprocess.run([cc, *flags, src, "-o", exe], check=True, capture_output=True)
        best = 0.0
        for _ in range(3):
            out = subprocess.run([exe], check=True, capture_output=True, text=True).stdout.split()
            best = max(best, float(out[0]))
        return best


def machine() -> str:
    """CPU model, core count and load, for the printed header."""
    name = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                name = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    return f"{name}, {os.cpu_count()} cores, load average {load:.1f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=20.0, help="record length [s] (default 20)")
    ap.add_argument("--no-vm", action="store_true", help="skip the virtual-machine variant")
    ap.add_argument("--no-converged", action="store_true", help="skip the tight-tolerance reference")
    args = ap.parse_args()

    geo = ipmc_opt.Geometry.reference()
    params = ipmc_opt.Parameters.reference()
    t = np.arange(int(round(args.duration * 1000))) * 1e-3
    V = 2.0 * np.where(np.mod(t, 2.0) < 1.0, 1.0, -1.0)
    print(f"machine: {machine()}")
    print(f"reference strip, n = 20, {t.size} samples at 1 kHz, +-2 V square wave at 0.5 Hz")

    strip = NumpyStrip(dict(params), geo.length, geo.width, geo.thickness, n=20)
    t0, c0 = time.perf_counter(), time.process_time()
    base = strip.simulate(t, V, rtol=1e-6)
    t_base, c_base = time.perf_counter() - t0, time.process_time() - c0
    print(f"baseline numpy + solve_ivp(Radau, rtol=1e-6): {t_base:8.3f} s (CPU {c_base:.3f} s)")
    conv = None
    if not args.no_converged:
        t0 = time.perf_counter()
        conv = NumpyStrip(dict(params), geo.length, geo.width, geo.thickness, n=20).simulate(t, V, rtol=1e-10)
        print(f"converged reference (Radau, rtol=1e-10):       {time.perf_counter() - t0:8.3f} s")

    p, g, x0 = params.vector(), geo.vector(), np.zeros(2 * 20 + 8)
    modes = [("auto", "default jit='auto' (compiled, cached)")] + ([] if args.no_vm else [(False, "CasADi VM (jit=False)")])
    rows = []
    for jit, label in modes:
        model = ipmc_opt.IPMCModel(geo, n_segments=20, jit=jit)
        t0 = time.perf_counter()
        res = model.simulate(t, V, params)
        t_build = time.perf_counter() - t0
        route = ipmc_compile.last_compile_stats().get("route", "vm") if jit else "vm"
        t_sim, c_sim = best_of(lambda: model.simulate(t, V, params))
        t0 = time.perf_counter()
        sens = model.sensitivity_function(t.size, "p", ("displacement",), laser_at_tip=True)
        y, dy = sens(V[None, :], p, g, 1e-3, x0)
        t_jbuild = time.perf_counter() - t0
        # Interleaved with simulations, so both see the same load.
        t_jac, c_jac = best_of(lambda: sens(V[None, :], p, g, 1e-3, x0), repeat=3)
        t_sim2, c_sim2 = best_of(lambda: model.simulate(t, V, params), repeat=2)
        t_sim, c_sim = min(t_sim, t_sim2), min(c_sim, c_sim2)
        err = {k: nrmse(getattr(res, k), base[k]) for k in ("current", "displacement")}
        line = (f"{label}\n"
                f"    simulate {t_sim:7.3f} s (CPU {c_sim:.3f} s; first call incl. build/load {t_build:6.2f} s, "
                f"step: {route})  speed-up vs Radau {t_base / t_sim:7.1f}x wall, {c_base / c_sim:7.1f}x CPU\n"
                f"    13-parameter Jacobian {t_jac:7.3f} s (CPU {c_jac:.3f} s; first call {t_jbuild:6.2f} s)  "
                f"= {t_jac / t_sim:5.2f}x one simulation wall, {c_jac / c_sim:5.2f}x CPU (central differences: 26x)\n"
                f"    NRMSE vs baseline: current {err['current']:.2e}, displacement {err['displacement']:.2e}")
        if conv is not None:
            line += (f"\n    NRMSE vs converged: current {nrmse(res.current, conv['current']):.2e}, "
                     f"displacement {nrmse(res.displacement, conv['displacement']):.2e}"
                     f"  (baseline itself: {nrmse(base['displacement'], conv['displacement']):.2e})")
        if jit:
            step = model.step_function(laser_at_tip=True)
            n_ins, flops, calls = step_flops(step)
            peak = scalar_throughput()
            achieved = flops * t.size / c_sim
            line += (f"\n    one step: {n_ins} CasADi instructions, {flops} floating-point operations "
                     f"({calls} exp/sqrt-type calls counted as one); achieved {achieved / 1e9:.2f} Gflop/s")
            if peak:
                line += (f"\n    scalar throughput of this machine (C kernel, same flags): {peak / 1e9:.2f} Gflop/s "
                         f"-> the simulator reaches {100 * achieved / peak:.0f} % of it")
        rows.append(line)
        J = np.asarray(dy)
        assert J.shape == (13, t.size) and np.all(np.isfinite(J)), "non-finite Jacobian"
    print("\n".join(rows))


if __name__ == "__main__":
    main()
