"""Joint fit of actuation and sensing records vs the two-stage alternative, on the shipped example set.

Both runs start from the reference strip, with the 13 strip parameters and
gamma_s to be estimated, on ``examples/data/*.csv`` (actuation) and
``examples/data/sensing/*.csv`` (sensing), in one process:

* ``joint``: one `identification.IPMCIdentifier` fit of all nine files, gamma_s
  free (what ``ipmc identify ... --free all,gamma_s`` does);
* ``two-stage`` (the baseline): the 13 parameters from the actuation files
  alone, then gamma_s alone from the sensing files with the 13 held at that
  result (same residual machinery, same LM).

Printed: wall time of each and their ratio, the error against the generating
values (``TRUE_PARAMETERS.json``) of gamma_s and of the parameters the
sensing records could sharpen, and their relative standard errors. The
first run of a process also builds (and on a cache miss compiles) the
graphs; each run is timed once, after a warm-up residual and Jacobian of
every record, so both pay only the evaluations.

Run from the repository root: ``python benchmarks/identify_sensing.py``.
"""

from __future__ import annotations

import glob
import json
import time
from pathlib import Path

import numpy as np

import ipmc_opt
from identification.data import read_experiment
from identification.fit import IPMCIdentifier, solve
from identification.residuals import ResidualProblem

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "examples" / "data"
SHOWN = ("c_A", "r_c", "r_p", "alpha_0", "E", "rho_m", "gamma_s")


def main() -> int:
    """Run both fits and print the comparison; return the exit status."""
    act = [read_experiment(f) for f in sorted(glob.glob(str(DATA / "*.csv")))]
    sens = [read_experiment(f) for f in sorted(glob.glob(str(DATA / "sensing" / "*.csv")))]
    truth = json.loads((DATA / "TRUE_PARAMETERS.json").read_text())["parameters"]
    free = list(ipmc_opt.PARAM_NAMES) + ["gamma_s"]
    start = ipmc_opt.Parameters.reference()
    # warm-up: build every graph once (shared by both runs)
    warm = ResidualProblem(act + sens, start.with_free(["gamma_s"]), free)
    warm.residual_and_jacobian(warm.x0())

    t0 = time.perf_counter()
    joint = IPMCIdentifier(free=free).fit(act + sens)
    t_joint = time.perf_counter() - t0

    t0 = time.perf_counter()
    first = IPMCIdentifier().fit(act)
    second = ResidualProblem(sens, first.params_.with_free(["gamma_s"]), ["gamma_s"])
    best = solve(second, "lm", second.x0(), second.bounds(100.0))
    t_two = time.perf_counter() - t0
    gamma_two = float(second.coordinates.to_physical(best.x)[0])
    gamma_two_se = gamma_two * float(np.sqrt(np.linalg.inv(best.jacobian.T @ best.jacobian)[0, 0]
                                             * 2 * best.cost / max(second.n_data - 1, 1)))
    if not (joint.result_.converged and first.result_.converged and best.status == "converged"):
        print("a fit did not converge:", joint.result_.solver["status"], first.result_.solver["status"], best.status)
        return 1

    print(f"joint fit (9 files, 14 free)          {t_joint:7.1f} s")
    print(f"two-stage (6 files, 13 free; then 3)  {t_two:7.1f} s   joint / two-stage = {t_joint / t_two:.2f}")
    print(f"{'':8} {'joint error %':>14} {'joint stderr %':>15} {'2-stage error %':>16} {'2-stage stderr %':>17}")
    for n in SHOWN:
        if n == "gamma_s":
            v2, s2 = gamma_two, gamma_two_se
        else:
            v2, s2 = first.params_[n], first.stderr_[n]
        v1, s1 = joint.params_[n], joint.stderr_[n]
        t = truth[n]["value"]
        print(f"{n:<8} {100 * (v1 / t - 1):>14.2f} {100 * s1 / v1:>15.3f} {100 * (v2 / t - 1):>16.2f} {100 * s2 / v2:>17.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
