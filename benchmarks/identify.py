"""IPMC identification on the shipped example set: our engine vs scipy least_squares with finite differences.

All solvers get the SAME residual (``identification.residuals.ResidualProblem``
on ``examples/data/*.csv``: noise-weighted, internal log/linear coordinates, all
13 parameters free), the same start (the reference strip) and the same bounds,
in one run:

* ``lm``: `identification.least_squares.levenberg_marquardt` with the exact
  Jacobian from the model's forward sensitivities (the default engine);
* ``ipopt-gn``: IPOPT with a Gauss-Newton Hessian
  (`identification.least_squares.solve_ipopt_gauss_newton`) on the CasADi
  residual graph;
* ``scipy FD, internal coords``: ``scipy.optimize.least_squares`` (``trf``,
  default tolerances) with its ``2-point`` finite-difference Jacobian of the
  same residual in the same (log) coordinates: the strongest baseline;
* ``scipy FD, physical units``: the same, but on the parameters in SI units
  (what a hand-written fit does; trf's default unit scaling then meets values
  from 0.1 to 2e8).

For each: wall time, time until the cost first came within ``1e-6`` (relative)
of the best cost any solver found ("time to optimum"), iterations, residual
evaluations, final cost, and the ratio against scipy. ``--starts K`` adds a
robustness run of LM, IPOPT and scipy-FD from K random starts (log-uniform within a
factor ``--spread`` of the reference, default 3), with scipy's finite
differences from the same starts: how many reach the best optimum, and their
time.

Run from the repository root: ``python benchmarks/identify.py [--starts 4]``.
Graph construction is done once before timing (it is shared by all solvers).
"""

from __future__ import annotations

import argparse
import glob
import time
from pathlib import Path

import numpy as np
import scipy.optimize

import ipmc_opt
from identification.data import read_experiment
from identification.fit import solve
from identification.residuals import ResidualProblem

ROOT = Path(__file__).resolve().parents[1]


class _Tracker:
    """Record the cost and time of every residual evaluation."""

    def __init__(self) -> None:
        self.t0 = time.perf_counter()
        self.trace: list[tuple[float, float]] = []

    def note(self, r: np.ndarray) -> None:
        c = 0.5 * float(r @ r) if np.all(np.isfinite(r)) else float("inf")
        self.trace.append((time.perf_counter() - self.t0, c))

    def time_to(self, target: float) -> float:
        for t, c in self.trace:
            if c <= target:
                return t
        return float("nan")


class _Tracked:
    """The problem with every residual + Jacobian evaluation recorded (for time to optimum)."""

    def __init__(self, problem: ResidualProblem, tracker: _Tracker) -> None:
        self._problem, self._tracker = problem, tracker

    def __call__(self, z):
        r, J = self._problem.residual_and_jacobian(z)
        self._tracker.note(r)
        return r, J

    def __getattr__(self, name):
        return getattr(self._problem, name)


def run_engine(problem: ResidualProblem, solver: str, z0, bounds, max_iterations=200):
    tr = _Tracker()
    res = solve(_Tracked(problem, tr), solver, z0, bounds, max_iter=max_iterations, tol=1e-8)
    if solver == "ipopt":
        tr.trace = [(res.seconds, res.cost)]  # IPOPT evaluates through its own graph: final point only
    label = {"lm": "lm (exact J)", "ipopt": "ipopt-gn (exact J)"}[solver]
    return {"name": label, "seconds": res.seconds, "iterations": res.iterations, "nfev": res.n_evaluations,
            "cost": res.cost, "status": res.status, "tracker": tr, "x": res.x}


def run_scipy(problem: ResidualProblem, z0, bounds, physical: bool = False):
    """scipy least_squares, 2-point finite differences, on the internal or the physical coordinates."""
    tr = _Tracker()
    coords = problem.coordinates

    def fun(x):
        r = problem.residual(coords.to_internal(x) if physical else x)
        tr.note(r)
        return r

    lo, hi = bounds
    x0 = coords.to_physical(z0) if physical else z0
    if physical:
        lo, hi = coords.to_physical(lo), coords.to_physical(hi)
    t0 = time.perf_counter()
    res = scipy.optimize.least_squares(fun, x0, jac="2-point", bounds=(lo, hi), method="trf")
    sec = time.perf_counter() - t0
    x = coords.to_internal(res.x) if physical else res.x
    label = "scipy FD, physical units" if physical else "scipy FD, internal coords"
    return {"name": label, "seconds": sec, "iterations": int(res.njev), "nfev": int(res.nfev),
            "cost": float(res.cost), "status": f"status {res.status}", "tracker": tr, "x": x}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(ROOT / "examples" / "data"), help="folder with the example CSV files")
    ap.add_argument("--n-segments", type=int, default=10)
    ap.add_argument("--starts", type=int, default=0, help="random starts for the LM vs IPOPT robustness run")
    ap.add_argument("--spread", type=float, default=3.0, help="random starts: log-parameters x/÷ up to this factor")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--scaling", action="store_true",
                    help="instead: time and peak memory per LM iteration at 1e4, 1e5, 1e6 residuals (synthetic records)")
    ap.add_argument("--scaling-child", nargs=2, type=float, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.scaling_child:
        _scaling_child(int(args.scaling_child[0]), args.scaling_child[1])
        return 0
    if args.scaling:
        return scaling()

    files = sorted(glob.glob(str(Path(args.data) / "*.csv")))
    exps = [read_experiment(f) for f in files]
    start = ipmc_opt.Parameters.reference()
    problem = ResidualProblem(exps, start, list(ipmc_opt.PARAM_NAMES), n_segments=args.n_segments)
    z0 = problem.x0()
    bounds = problem.bounds(100.0)
    print(f"{len(files)} files, {problem.n_data} residuals, {len(z0)} free parameters, n_segments = {args.n_segments}")

    # Build (trace) every graph once so that no solver pays for it inside its timing.
    t0 = time.perf_counter()
    problem.residual_and_jacobian(z0)
    problem.residual(z0)
    problem.casadi_residual()
    print(f"graph construction (once): {time.perf_counter() - t0:.2f} s")
    t0 = time.perf_counter()
    for _ in range(3):
        problem.residual(z0)
    t_r = (time.perf_counter() - t0) / 3
    t0 = time.perf_counter()
    for _ in range(3):
        problem.residual_and_jacobian(z0)
    t_j = (time.perf_counter() - t0) / 3
    print(f"one residual {1e3 * t_r:.1f} ms, residual + exact Jacobian {1e3 * t_j:.1f} ms "
          f"(= {t_j / t_r:.1f} residuals; a 2-point FD Jacobian costs {len(z0)} residuals)")

    runs = [run_engine(problem, "lm", z0, bounds), run_engine(problem, "ipopt", z0, bounds),
            run_scipy(problem, z0, bounds, physical=True), run_scipy(problem, z0, bounds)]
    best = min(r["cost"] for r in runs)
    target = best * (1 + 1e-6)
    scipy_run = runs[-1]  # the strongest baseline: finite differences on the same well-scaled coordinates
    print(f"\nbest cost {best:.8g}; 'to optimum' = first evaluation with cost <= {target:.8g}")
    print("speed-up = baseline's time to optimum / own time to optimum (total times if one never got there)")
    phys_run = runs[2]
    print(f"{'solver':<34} {'status':<16} {'iter':>5} {'nfev':>5} {'final cost':>14} {'seconds':>8} {'to opt s':>9} "
          f"{'vs scipy internal':>18} {'vs scipy physical':>18}")

    def ratio(base, r):
        t_opt, s_opt = r["tracker"].time_to(target), base["tracker"].time_to(target)
        if np.isfinite(t_opt) and np.isfinite(s_opt):
            return f"{s_opt / t_opt:.2f}x"
        return f"{base['seconds'] / r['seconds']:.2f}x (total)"

    for r in runs:
        print(f"{r['name']:<34} {r['status']:<16} {r['iterations']:>5} {r['nfev']:>5} {r['cost']:>14.8g} {r['seconds']:>8.2f} "
              f"{r['tracker'].time_to(target):>9.2f} {ratio(scipy_run, r):>18} {ratio(phys_run, r):>18}")
    worst = max(abs(a - b) for a, b in zip(runs[0]["x"], scipy_run["x"]))
    print(f"largest difference LM vs scipy in internal coordinates: {worst:.3g}")

    if args.starts > 0:
        rng = np.random.default_rng(args.seed)
        print(f"\nrobustness: {args.starts} random starts (each log-parameter x/÷ up to {args.spread:g}, beta uniform in [0, 0.5])")
        lo, hi = bounds
        starts = []
        for _ in range(args.starts):
            z = z0.copy()
            for i, lg in enumerate(problem.coordinates.log):
                z[i] = z0[i] + rng.uniform(-np.log(args.spread), np.log(args.spread)) if lg else rng.uniform(0.0, 0.5)
            starts.append(np.clip(z, lo, hi))
        for label in ("lm", "ipopt", "scipy-fd"):
            if label == "scipy-fd":
                rs = [run_scipy(problem, z, bounds) for z in starts]
            else:
                rs = [run_engine(problem, label, z, bounds) for z in starts]
            ok = [r for r in rs if r["cost"] <= target]
            print(f"{label:<9} reached the optimum from {len(ok)}/{len(rs)} starts; time mean {np.mean([r['seconds'] for r in rs]):.2f} s, "
                  f"iterations mean {np.mean([r['iterations'] for r in rs]):.1f}; final costs "
                  + ", ".join(f"{r['cost']:.6g}" for r in rs), flush=True)
    return 0


# ---------------------------------------------------------------- --scaling

#: (records, seconds per record) at 1 kHz, two channels: 1e4, 1e5, 1e6 residuals. The
#: two larger sizes share the record length, so graph building is the same and only
#: the number of residuals changes.
_SCALING_SIZES = ((1, 5.0), (1, 50.0), (10, 50.0))
_SCALING_ITERATIONS = 2
_SCALING_FREE = [n for n in ipmc_opt.PARAM_NAMES if n not in ("E", "R_0")]  # identifiable with one segment


def _scaling_child(records: int, seconds: float) -> None:
    """One size in a fresh process: print a JSON line with time and memory per LM iteration."""
    import json
    import resource
    import tracemalloc

    from identification.least_squares import levenberg_marquardt
    from identification.synthetic import synthetic_experiments

    exps = synthetic_experiments(records, seconds, 1000.0, n_segments=1, seed=records)
    problem = ResidualProblem(exps, ipmc_opt.Parameters.reference(), _SCALING_FREE, n_segments=1)
    z0 = problem.x0() + 0.01  # close start: the iterations do real steps
    t0 = time.perf_counter()
    problem.residual(z0)
    problem.residual_and_jacobian(z0)  # builds (and caches) the graphs: not part of an iteration
    build = time.perf_counter() - t0
    rss_build = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    tracemalloc.start()
    t0 = time.perf_counter()
    res = levenberg_marquardt(problem, z0, bounds=problem.bounds(100.0), max_iter=_SCALING_ITERATIONS,
                              residual=problem.residual, ftol=0.0, xtol=0.0, gtol=0.0)
    seconds_lm = time.perf_counter() - t0
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    print(json.dumps({"m": problem.n_data, "p": len(_SCALING_FREE), "iterations": res.iterations, "evaluations": res.n_evaluations,
                      "s_per_iteration": seconds_lm / max(res.iterations, 1), "array_peak_mb": peak / 2**20, "build_s": build,
                      "rss_build_mb": rss_build, "rss_peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))


def scaling() -> int:
    """Print time and peak memory per LM iteration at 1e4, 1e5 and 1e6 residuals, and their ratios.

    Each size runs in its own process (peak RSS is per process). ``array peak``
    is what the iteration allocates (numpy arrays, tracemalloc), to be compared
    with ``m p 8`` bytes, one Jacobian; ``RSS`` is the child's peak resident
    size, which includes building the CasADi record functions.
    """
    import json
    import subprocess
    import sys

    rows = []
    print(f"{'residuals':>10s} {'params':>6s} {'s/iter':>8s} {'arrays MB':>9s} {'/ (m p 8)':>9s} {'RSS MB':>7s} {'build s':>7s} "
          f"{'t ratio':>7s} {'mem ratio':>9s} {'m ratio':>7s}")
    for records, seconds in _SCALING_SIZES:
        proc = subprocess.run([sys.executable, __file__, "--scaling-child", str(records), str(seconds)], cwd=ROOT,
                              capture_output=True, text=True)
        if proc.returncode != 0:
            print(proc.stderr[-2000:])
            return 1
        row = json.loads(proc.stdout.strip().splitlines()[-1])
        prev = rows[-1] if rows else None
        rows.append(row)
        jac_mb = row["m"] * row["p"] * 8 / 2**20
        ratios = (f"{row['s_per_iteration'] / prev['s_per_iteration']:7.2f} {row['array_peak_mb'] / prev['array_peak_mb']:9.2f} "
                  f"{row['m'] / prev['m']:7.1f}") if prev else f"{'':7s} {'':9s} {'':7s}"
        print(f"{row['m']:10d} {row['p']:6d} {row['s_per_iteration']:8.3f} {row['array_peak_mb']:9.1f} {row['array_peak_mb'] / jac_mb:9.2f} "
              f"{row['rss_peak_mb']:7.0f} {row['build_s']:7.1f} {ratios}", flush=True)
    print(f"LM iterations per size: {_SCALING_ITERATIONS} (from a start 1 % off in the internal coordinates, one model segment); "
          "linear growth: time and memory ratios close to the residual ratio")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
