"""Benchmark: gradient-based (IPOPT, exact derivatives) against derivative-free (differential evolution).

Solves the micromanipulator and the micropump design problems of the default
specifications both ways in the same run and prints objective, model
evaluations, wall time and the ratios. Run:

    /work/venv/bin/python benchmarks/design.py [manipulator] [pump]
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

# This script is itself named design.py: drop its folder from the path so that
# `import design` finds the package, not this file.
sys.path = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

from design.micromanipulator import Micromanipulator
from design.micropump import Micropump
from design.optimize import optimize, solve_derivative_free


def run(kind: str) -> dict:
    """Solve one default design problem both ways; return the figures."""
    t0 = time.perf_counter()
    if kind == "manipulator":
        dev = Micromanipulator()
        res = optimize(dev.design_problem(), verify=True)
    else:
        dev = Micropump()
        res = dev.optimize()  # includes the simulation-calibration rounds
    wall = time.perf_counter() - t0
    df = solve_derivative_free(dev.design_problem())
    return {"kind": kind, "objective": res.objective, "evaluations": res.evaluations, "seconds": res.seconds,
            "wall_with_verification": wall, "verified": res.verified.max_violation,
            "df_objective": df.objective, "df_evaluations": df.evaluations, "df_seconds": df.seconds,
            "df_violation": df.max_violation}


def main(argv: list[str]) -> None:
    """Print the comparison for the requested problems (default: both)."""
    kinds = argv or ["manipulator", "pump"]
    for kind in kinds:
        r = run(kind)
        o = r["objective"]
        print(f"== {kind}: {o['sense']} {o['name']} [{o['unit']}]")
        print(f"  IPOPT (exact derivatives): {o['value']:.9g}  evaluations {r['evaluations']:6d}  "
              f"solve {r['seconds']:.2f} s  (with re-simulation {r['wall_with_verification']:.2f} s)  "
              f"re-simulated max violation {r['verified']:.2g}")
        print(f"  differential evolution   : {r['df_objective']:.9g}  evaluations {r['df_evaluations']:6d}  "
              f"solve {r['df_seconds']:.2f} s  max violation {r['df_violation']:.2g}")
        ratio = o["value"] / r["df_objective"] if o["sense"] == "max" else r["df_objective"] / o["value"]
        print(f"  ratio gradient/DE objective {ratio:.7f} (>= 0.999 required), evaluations DE/gradient "
              f"{r['df_evaluations'] / r['evaluations']:.0f}x (>= 20 required), time DE/gradient "
              f"{r['df_seconds'] / r['seconds']:.1f}x")


if __name__ == "__main__":
    main(sys.argv[1:])
