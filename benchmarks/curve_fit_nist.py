"""NIST StRD nonlinear regression: certified digits and time, identification.curve_fit vs scipy.

For every problem in ``tests/data/nist`` (the 27 NIST StRD files) and both certified starts, fits with
``identification.curve_fit`` (exact CasADi Jacobian; unbounded fits run MINPACK's
lmder with that Jacobian, then Gauss-Newton / Newton steps to the rounding level,
column ``route`` ``mp+k`` with k polish steps; ``lm``: our damped
Levenberg-Marquardt with restarts, taken where MINPACK ends on an asymptote)
and with ``scipy.optimize.curve_fit(method="lm")`` (MINPACK with
finite-difference Jacobian, default tolerances), and prints the smallest number
of significant digits shared with the certified values (LRE) and the time of
each (best of ``--repeat`` runs, after a first call that traces the CasADi
model; the one-off trace time is printed separately).

The ``ipopt`` columns give digits and time of ``curve_fit(method="ipopt")``
(IPOPT with a Gauss-Newton Hessian) on the same problems. Two diagnostic
columns separate the causes of scipy's lost digits: scipy's
MINPACK with tight tolerances (``xtol=ftol=1e-15``) but still finite
differences, and with tight tolerances and our exact Jacobian (``Dfun``).

Run: ``python benchmarks/curve_fit_nist.py [--repeat 5] [--data DIR]``; ``--split`` prints instead
where the time of each fit goes (MINPACK with our callbacks, the polish, the rest).
"""

from __future__ import annotations

import argparse
import os
import time
import warnings
from pathlib import Path

import numpy as np
import scipy.optimize

from identification.curve_fit import curve_fit
from identification.curve_fit import model_function
from identification.nist import load_problems, min_lre

DEFAULT_DATA = Path(__file__).resolve().parents[1] / "tests" / "data" / "nist"


def _best_time(fn, repeat: int) -> tuple[float, object]:
    best, out = float("inf"), None
    for _ in range(repeat):
        t0 = time.perf_counter()
        try:
            out = fn()
        except RuntimeError as exc:
            out = exc
        best = min(best, time.perf_counter() - t0)
    return best, out


def _route(out) -> str:
    """``mp+k`` (MINPACK, then k Gauss-Newton/Newton steps) or ``lm`` (the damped path), from curve_fit's message."""
    if isinstance(out, Exception):
        return "-"
    mesg = out[3]
    if not mesg.startswith("MINPACK"):
        return "lm"
    steps = int(mesg.split("then ")[1].split(" Gauss")[0]) + int(mesg.split(" and ")[1].split(" Newton")[0])
    return f"mp+{steps}"


def _digits(out, certified) -> float:
    if isinstance(out, Exception):
        return 0.0
    return min_lre(out[0], certified)


def _time_split(problems, repeat: int) -> int:
    """Print the shares of one curve_fit call spent in MINPACK (with our callbacks), in the polish, and elsewhere.

    Per case the split of the fastest of `repeat` calls (the timing wrappers add about a microsecond each).
    """
    import importlib

    cf = importlib.import_module("identification.curve_fit")
    spent: dict[str, float] = {}

    def timed(name, fn):
        def wrapper(*a, **k):
            t0 = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                spent[name] = spent.get(name, 0.0) + time.perf_counter() - t0
        return wrapper

    originals = {name: getattr(cf, name) for name in ("_lmder", "_gauss_newton_polish")}
    for name, fn in originals.items():
        setattr(cf, name, timed(name, fn))
    print(f"{'problem':10s} {'start':>5s} | {'total[ms]':>9s} {'MINPACK':>8s} {'polish':>7s} {'rest':>6s}")
    shares = []
    try:
        for p in problems:
            f = p.model("casadi")
            for s in (0, 1):
                curve_fit(f, p.x, p.response, p.starts[s])  # trace (and second derivatives) once
                total = mp = po = float("inf")
                for _ in range(repeat):  # the split of the fastest call: the least disturbed by other load
                    spent.clear()
                    t0 = time.perf_counter()
                    curve_fit(f, p.x, p.response, p.starts[s])
                    t = time.perf_counter() - t0
                    if t < total:
                        total, mp, po = t, spent.get("_lmder", 0.0), spent.get("_gauss_newton_polish", 0.0)
                shares.append((mp / total, po / total))
                print(f"{p.name:10s} {s + 1:5d} | {1e3 * total:9.3f} {100 * mp / total:7.0f}% {100 * po / total:6.0f}% "
                      f"{100 * (1 - (mp + po) / total):5.0f}%")
    finally:
        for name, fn in originals.items():
            setattr(cf, name, fn)
    mp, po = np.median([a for a, _ in shares]), np.median([b for _, b in shares])
    print(f"median shares: MINPACK with our callbacks {100 * mp:.0f}%, polish {100 * po:.0f}%, "
          f"rest (checks, first evaluation, covariance, result; the damped path where taken) {100 * (1 - mp - po):.0f}%")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Print the digits table and time ratios; return 0."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA, help="folder with the NIST .dat files")
    ap.add_argument("--repeat", type=int, default=5, help="timing repeats (best of)")
    ap.add_argument("--split", action="store_true", help="only print where curve_fit's time goes (MINPACK, polish, the rest)")
    args = ap.parse_args(argv)
    problems = load_problems(args.data)
    if not problems:
        print(f"no NIST problems found in {args.data}")
        return 1
    if args.split:
        return _time_split(problems, max(args.repeat, 20))
    warnings.simplefilter("ignore")
    load = os.getloadavg() if hasattr(os, "getloadavg") else (float("nan"),) * 3
    print(f"{os.cpu_count()} cores, load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} at the start "
          "(ratios are same-process best-of timings, so they are fairly robust to load)")
    head = (f"{'problem':10s} {'start':>5s} | {'ours':>5s} {'scipy':>5s} | {'t_ours[ms]':>10s} {'t_scipy[ms]':>11s} {'ratio':>6s} | "
            f"{'iters':>5s} {'route':>5s} {'trace[ms]':>9s} | {'sp_tight':>8s} {'sp_exactJ':>9s} | {'ipopt':>5s} {'t_ipopt':>8s}")
    print(head)
    print("-" * len(head))
    ratios, rows, ip_digits, routes = [], [], [], []
    n_failed = [0, 0]
    for p in problems:
        f, fn = p.model("casadi"), p.model("numpy")
        k = 1 if p.x.ndim == 1 else p.x.shape[0]
        t0 = time.perf_counter()
        fun = model_function(f, p.n_parameters, k, p.y.size)
        trace = time.perf_counter() - t0
        X = np.atleast_2d(p.x)

        def jac(xd, *b):
            return np.asarray(fun(X, np.array(b))[1])

        for s in (0, 1):
            b0 = p.starts[s]
            t_ours, ours = _best_time(lambda: curve_fit(f, p.x, p.response, b0, full_output=True), args.repeat)
            t_sp, sp = _best_time(lambda: scipy.optimize.curve_fit(fn, p.x, p.response, b0, method="lm"), args.repeat)
            _, tight = _best_time(lambda: scipy.optimize.curve_fit(fn, p.x, p.response, b0, method="lm", xtol=1e-15, ftol=1e-15,
                                                                   maxfev=100000), 1)
            _, exact = _best_time(lambda: scipy.optimize.curve_fit(fn, p.x, p.response, b0, method="lm", xtol=1e-15, ftol=1e-15,
                                                                   maxfev=100000, jac=jac), 1)
            t_ip, ip = _best_time(lambda: curve_fit(f, p.x, p.response, b0, method="ipopt", tol=1e-12), args.repeat)
            d_ours, d_sp = _digits(ours, p.certified), _digits(sp, p.certified)
            n_failed[0] += isinstance(ours, Exception)
            n_failed[1] += isinstance(sp, Exception)
            ip_digits.append(_digits(ip, p.certified))
            iters = ours[2]["result"].iterations if not isinstance(ours, Exception) else -1
            route = _route(ours)
            routes.append(route)
            ratios.append(t_ours / t_sp)
            rows.append((p.name, s + 1, d_ours, d_sp))
            print(f"{p.name:10s} {s + 1:5d} | {d_ours:5.2f} {d_sp:5.2f} | {1e3 * t_ours:10.3f} {1e3 * t_sp:11.3f} {t_ours / t_sp:6.2f} | "
                  f"{iters:5d} {route:>5s} {1e3 * trace if s == 0 else 0:9.1f} | {_digits(tight, p.certified):8.2f} {_digits(exact, p.certified):9.2f} | "
                  f"{ip_digits[-1]:5.2f} {1e3 * t_ip:8.2f}")
    ours_ge9 = sum(d >= 9 for _, _, d, _ in rows)
    sp_ge7 = sum(d >= 7 for _, _, _, d in rows)
    target = all(d_o >= 9 for _, _, d_o, d_s in rows if d_s >= 7)
    fewer = [(n, s, d_o, d_s) for n, s, d_o, d_s in rows if d_o < d_s - 0.05]  # 0.05: rounding of the last certified digit
    print("-" * len(head))
    print(f"cases: {len(rows)}; ours >= 9 digits: {ours_ge9} (fewest {min(r[2] for r in rows):.2f}); scipy >= 7 digits: {sp_ge7}; "
          f"target (ours >= 9 wherever scipy >= 7): {'met' if target else 'NOT met'}; "
          f"ours failed (RuntimeError): {n_failed[0]}, scipy failed: {n_failed[1]}")
    print(f"median digits: ours {np.median([r[2] for r in rows]):.2f}, scipy {np.median([r[3] for r in rows]):.2f}, "
          f"ipopt-GN {np.median(ip_digits):.2f}; >= 6 digits with ipopt-GN: {sum(d >= 6 for d in ip_digits)}")
    print(f"time ratio ours/scipy (per fit, model traced; best of {args.repeat}, same process): median {np.median(ratios):.2f}, "
          f"range {min(ratios):.2f}..{max(ratios):.2f}; target <= 2: {'met' if np.median(ratios) <= 2 else 'NOT met'}")
    fast = [r for r in routes if r.startswith("mp")]
    print(f"route: MINPACK + polish on {len(fast)} of {len(routes)} cases (polish steps at most "
          f"{max((int(r[3:]) for r in fast), default=0)}), damped LM with restarts on {routes.count('lm')}")
    if fewer:
        print("ours fewer digits than scipy (by more than 0.05): " + ", ".join(f"{n} start {s} ({d_o:.2f} vs {d_s:.2f})" for n, s, d_o, d_s in fewer))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
