"""Benchmark: the IFT engine on the public hard cases, classical vs algorithmic vs hybrid.

Cases (issue 9): the ECC'95 flexible transmission of Landau et al. (1995) at 100 % and 50 % load with
the 6-coefficient integrating controller from theta = (0.02, 0, ..., 0), noise-free and with white
output noise of std 0.001; the noisy first-order PI case (noise std 0.05). For every case and route
the table gives the iterations and plant experiments until the noise-free criterion (for the noisy
PI: the expected criterion) of the iterate first reaches 1.01 J*, and the final J/J*; J* is computed
in the same run with scipy (`least_squares` on the transfer-function residuals), never hard-coded.
Noisy cases: median over the seeds. Routes:

* ``classical``: experiments only, the default input-injection gradient;
* ``classical-1/C``: experiments with the reference route and its (1/C) filters (minimum-phase rule);
* ``algorithmic``: exact model sensitivities (the model is the plant), J measured on the plant;
* ``hybrid``: measured error, model sensitivities.

Usage: ``python benchmarks/ift.py [--seeds 5] [--quick]``
"""

from __future__ import annotations

import argparse
import time
import warnings

import numpy as np
from scipy import optimize, signal

from tuning import PI, DiscretePlant, IFTTuner, LinearController
from tuning.controllers import q_add, q_filter, q_from_z, q_mul

FLEX = {"flex 100%": ([0.06408, 0.10407], [1.0, -2.09679, 2.31962, -1.93353, 0.87129]),
        "flex 50%": ([0.10276, 0.18123], [1.0, -1.99185, 2.20265, -1.84083, 0.89413])}
A_REF = np.exp(-0.5)
FLEX_MODEL = ([(1 - A_REF) ** 2], np.convolve([1.0, 0.0], np.convolve([1.0, -A_REF], [1.0, -A_REF])))
ROUTES = {"classical": {}, "classical-1/C": {"gradient_experiment": "reference"},
          "algorithmic": {"gradient": "algorithmic"}, "hybrid": {"gradient": "hybrid"}}


def loop_residual(b, a, den_c, r, yd, sigma=0.0):
    """theta -> residual vector whose half mean square is the (expected) criterion of the LTI loop."""
    n = r.size

    def res(theta):
        num = q_mul(b, theta)
        den = q_add(q_mul(a, den_c), num)
        out = signal.lfilter(num, den, r) - yd
        if sigma > 0:  # E J adds sigma^2/(2N) sum_t sum_{i<=t} s_i^2, S = a D / (a D + b N)
            s = signal.lfilter(q_mul(a, den_c), den, np.r_[1.0, np.zeros(n - 1)])
            out = np.r_[out, sigma * np.sqrt(np.cumsum(s ** 2))]
        return out
    return res


def cases():
    """(name, plant factory, start controller, reference, reference model, J(theta), J*, iterations)."""
    out = []
    r = np.ones(200)
    yd = q_filter(*q_from_z(*FLEX_MODEL), r)
    for name, (B, A) in FLEX.items():
        b, a = q_from_z(B, A)
        start = LinearController([0.02, 0, 0, 0, 0, 0], [1.0, -1.0, 0, 0, 0, 0], dt=0.05)
        res = loop_residual(b, a, [1.0, -1.0], r, yd)
        sol = optimize.least_squares(res, start.parameters, xtol=1e-15, ftol=1e-15, gtol=1e-15)
        J = lambda th, res=res: 0.5 * float(np.mean(res(th) ** 2))  # noqa: E731
        for noise in (0.0, 0.001):
            out.append((f"{name}, noise {noise:g}", lambda B=B, A=A, noise=noise: DiscretePlant(B, A, 0.05, noise),
                        start, r, FLEX_MODEL, J, J(sol.x), 20))
    r = np.ones(100)
    yd = q_filter(*q_from_z([0.2], [1.0, -0.8]), r)
    b, a = q_from_z([1.0], [1.0, -0.9])
    res_e = loop_residual(b, a, [1.0, -1.0], r, yd, sigma=0.05)
    # PI (kp, ki) has numerator (kp + ki) - kp q^-1: theta maps linearly to it.
    to_num = lambda th: np.array([th[0] + th[1], -th[0]])  # noqa: E731
    sol = optimize.least_squares(lambda th: res_e(to_num(th)), [0.18, 0.02], xtol=1e-14, ftol=1e-14)
    J_e = lambda th: 0.5 * float(np.sum(res_e(to_num(th)) ** 2)) / r.size  # noqa: E731
    out.append(("noisy PI, noise 0.05", lambda: DiscretePlant([1.0], [1.0, -0.9], 1.0, 0.05), PI(0.1, 0.01, dt=1.0), r,
                ([0.2], [1.0, -0.8]), J_e, J_e(sol.x), 30))
    return out


def run_one(make_plant, start, r, model, J, J_star, iterations, seed, kw):
    plant = make_plant()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        t = IFTTuner(plant, start, r, reference_model=model, random_state=seed, **kw).fit(iterations)
    ratios = [J(h.parameters) / J_star for h in t.history_]
    # The iterate of record k has cost experiments_total of the record before it (its normal experiment
    # is the first experiment of record k).
    hit = next((k for k, q in enumerate(ratios) if q <= 1.01), None)
    exps = None if hit is None else (t.history_[hit - 1].experiments_total + 1 if hit > 0 else 1)
    return hit, exps, J(t.controller_.parameters) / J_star, t.experiments_, t.status_


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=5, help="seeds of the noisy cases (default 5)")
    ap.add_argument("--quick", action="store_true", help="noise-free cases only")
    args = ap.parse_args()
    print(f"{'case':<26}{'route':<15}{'it to 1.01J*':>13}{'exp to 1.01J*':>14}{'final J/J*':>12}"
          f"{'experiments':>12}  status")
    t0 = time.perf_counter()
    for name, make_plant, start, r, model, J, J_star, iterations in cases():
        noisy = "noise 0 " not in name + " "
        if noisy and args.quick:
            continue
        seeds = range(args.seeds) if noisy else [0]
        for route, kw in ROUTES.items():
            runs = [run_one(make_plant, start, r, model, J, J_star, iterations, s, kw) for s in seeds]
            hits = [h for h, _, _, _, _ in runs if h is not None]
            exps = [e for _, e, _, _, _ in runs if e is not None]
            med = lambda v: f"{np.median(v):.0f}" if len(v) == len(runs) else f"{len(v)}/{len(runs)} reach"  # noqa: E731
            final = float(np.median([q for _, _, q, _, _ in runs]))
            status = ",".join(sorted({s for *_, s in runs}))
            print(f"{name:<26}{route:<15}{med(hits):>13}{med(exps):>14}{final:>12.5g}"
                  f"{np.median([n for _, _, _, n, _ in runs]):>12.0f}  {status}")
        print(f"{'':<26}J* = {J_star:.6g}")
    print(f"total {time.perf_counter() - t0:.1f} s (noisy cases: median over {args.seeds} seeds)")


if __name__ == "__main__":
    main()
