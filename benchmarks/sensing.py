"""Benchmark: the sensing simulation against the actuation simulation of the same record.

The reference strip, n = 20, a sampled record (default 20 s at 1 kHz). Sensing:
an imposed tip displacement of 0.5 mm at 0.5 Hz with the terminals shorted and
open; actuation (the baseline, timed in the same run): a 1 V sine at 0.5 Hz
through ``IPMCModel.simulate``. Accuracy of each sensing output is measured
against the same model with 8 sub-steps per sample (a converged reference of
the time discretisation). Prints times (best of 3 after the graphs are built)
and ratios.

Usage: ``python benchmarks/sensing.py [--duration 20] [--jit]``
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from simulate import best_of, nrmse  # noqa: E402  (the actuation benchmark's timing and error measures)

import ipmc_opt  # noqa: E402


def main() -> None:
    """Run the benchmark and print the table."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=20.0, help="record length [s] (default 20)")
    ap.add_argument("--jit", action="store_true", help="compile the steps with the C compiler")
    args = ap.parse_args()
    t = np.arange(0, args.duration, 1e-3)
    d = 0.5e-3 * np.sin(2 * np.pi * 0.5 * t)
    V = np.sin(2 * np.pi * 0.5 * t)
    model = ipmc_opt.IPMCModel(jit=args.jit)
    fine = ipmc_opt.IPMCModel(jit=args.jit, substeps=8)
    rows = []
    t0 = time.perf_counter()
    model.simulate(t, V)
    build_act = time.perf_counter() - t0
    act = best_of(lambda: model.simulate(t, V))
    for load, outputs in (("short", ("current", "charge", "force")), ("open", ("voltage",))):
        t0 = time.perf_counter()
        model.simulate_sensing(t, displacement=d, load=load)
        build = time.perf_counter() - t0
        run = best_of(lambda: model.simulate_sensing(t, displacement=d, load=load))
        res = model.simulate_sensing(t, displacement=d, load=load)
        ref = fine.simulate_sensing(t, displacement=d, load=load)
        err = ", ".join(f"{o} {nrmse(getattr(res, o), getattr(ref, o)):.1e}" for o in outputs)
        rows.append((load, build, run, err))
    print(f"record: {t.size} samples, n = {model.n}, jit = {args.jit}")
    print(f"actuation simulate (baseline): build+first {build_act:.2f} s, run {act:.3f} s")
    for load, build, run, err in rows:
        print(f"sensing {load:<5}: build+first {build:.2f} s, run {run:.3f} s = {run / act:.2f} x actuation; "
              f"NRMSE vs 8 sub-steps: {err}")


if __name__ == "__main__":
    main()
