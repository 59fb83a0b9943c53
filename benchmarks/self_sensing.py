"""Self-sensing figures: the estimator against the open-loop model, and the tuned position loops.

The strip is the shipped example strip A (its generating parameters are the
truth; 30 x 5 x 0.2 mm). The parameter errors are those of the README's main
identification job: every file of examples/data fitted together, then K sets
drawn from the fit's covariance (joint normal in the fit's log coordinates;
`ipmc_opt.self_sensing.draw_parameters`). Each draw gets its own estimator
(linearised at 0 V, 200 Hz, 20 uA RMS current noise) on one simulated record
of +-1 V random pink drive. The baseline is the best estimate without the
current: the same linear model driven open loop by the commanded voltage.
Errors are RMS / range of the true deflection.

Then the PI position loop (+-1 mm square with 0.2 s ramps, 10 s) is tuned by
one rule for the laser and for the self-sensing feedback
(`tuning.self_sensing.tune_position_loop`) and the tuned loops are compared.

Usage: ``python benchmarks/self_sensing.py [--draws 20] [--duration 160] [--long 800] [--no-loops]``
(192 s on the 2-core machine at load average 5).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import ipmc_opt  # noqa: E402
from identification.data import read_experiment  # noqa: E402
from identification.fit import IPMCIdentifier  # noqa: E402
from ipmc_opt.self_sensing import SelfSensingEstimator, draw_parameters, estimation_error, pink_multisine  # noqa: E402
from tuning.self_sensing import position_loop, tune_position_loop  # noqa: E402

DT = 5e-3
NOISE = 20e-6
DATA = ROOT / "examples" / "data"


def _errors(model, params, t, V_cmd, truth, current, **design):
    est = SelfSensingEstimator.design(model.linearize(params, 0.0), DT, current_noise=NOISE, **design)
    return (estimation_error(est.estimate(V_cmd, current), truth.displacement),
            estimation_error(est.predict_open_loop(V_cmd), truth.displacement))


def _errors_nonlinear(model, params, t, V_cmd, truth, current):
    """Nonlinear-prediction filter and the nonlinear model driven open loop (the best estimate without the current)."""
    est = SelfSensingEstimator.design(model.linearize(params, 0.0), DT, current_noise=NOISE)
    return (estimation_error(est.estimate_nonlinear(model, params, V_cmd, current), truth.displacement),
            estimation_error(model.simulate(t, V_cmd, params).displacement, truth.displacement))


def _record(model, truth_params, t, V_strip, seed=2):
    truth = model.simulate(t, V_strip, truth_params)
    return truth, truth.current + np.random.default_rng(seed).normal(0.0, NOISE, t.size)


def _pct(a) -> str:
    return f"{100 * np.median(a):.3f} % / {100 * np.percentile(a, 90):.3f} %"


def main() -> None:
    """Run the study and print the tables."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--draws", type=int, default=20, help="parameter sets drawn from the covariance (default 20)")
    ap.add_argument("--duration", type=float, default=160.0, help="record length of the error table [s]")
    ap.add_argument("--long", type=float, default=800.0, help="record length of the drift check [s]")
    ap.add_argument("--nl-draws", type=int, default=8, help="draws for the nonlinear-prediction filter (default 8)")
    ap.add_argument("--no-loops", action="store_true", help="skip the tuned position loops")
    args = ap.parse_args()
    t0 = time.perf_counter()
    fit = IPMCIdentifier().fit([read_experiment(f) for f in sorted(DATA.glob("*.csv"))])
    truth_p = ipmc_opt.Parameters.from_dict(json.loads((DATA / "TRUE_PARAMETERS.json").read_text()))
    model = ipmc_opt.IPMCModel(read_experiment(DATA / "A_step_1V.csv").geometry)
    names, cov, fitted = fit.free_names_, fit.covariance_, fit.params_
    print(f"example fit: {fit.result_.solver['status']}, {len(names)} free parameters, "
          f"{time.perf_counter() - t0:.1f} s")
    draws = draw_parameters(fitted, names, cov, args.draws, random_state=11)
    sd = np.sqrt(np.diag(cov))
    independent = draw_parameters(fitted, names, np.diag(sd**2), args.draws, random_state=11)

    t = np.arange(0, args.duration, DT)
    V = pink_multisine(t, 1.0, random_state=4)
    plain = _record(model, truth_p, t, V)
    amp = _record(model, truth_p, t, 1.05 * V + 0.02)
    print(f"\nestimation error, {args.duration:g} s of +-1 V, range {1e3 * np.ptp(plain[0].displacement):.2f} mm, "
          f"{1e6 * NOISE:g} uA current noise; median / 90th percentile over {args.draws} draws")
    print(f"  {'case':<58} {'self-sensing':>22} {'open-loop model':>22}")
    for label, sets, rec in (("generating parameters (exact)", [truth_p], plain),
                             ("fitted values (the point estimate)", [fitted], plain),
                             ("drawn from the fit's covariance", draws, plain),
                             ("same standard errors drawn independently", independent, plain),
                             ("covariance draws, amplifier 5 % high + 20 mV offset", draws, amp)):
        pairs = [_errors(model, p, t, V, rec[0], rec[1]) for p in sets]
        e, o = [x["rms"] for x, _ in pairs], [y["rms"] for _, y in pairs]
        print(f"  {label:<58} {_pct(e):>22} {_pct(o):>22}")
    nl = draws[:args.nl_draws]
    print(f"\n  nonlinear-prediction filter (estimate_nonlinear) against the nonlinear model driven open loop, "
          f"{len(nl)} draws")
    for label, sets, rec in (("generating parameters (exact)", [truth_p], plain),
                             ("drawn from the fit's covariance", nl, plain),
                             ("covariance draws, amplifier 5 % high + 20 mV offset", nl, amp)):
        pairs = [_errors_nonlinear(model, p, t, V, rec[0], rec[1]) for p in sets]
        e, o = [x["rms"] for x, _ in pairs], [y["rms"] for _, y in pairs]
        print(f"  {label:<58} {_pct(e):>22} {_pct(o):>22}")
    for vn in (1e-6,):
        e0, o0 = _errors(model, fitted, t, V, *plain, voltage_noise=vn)
        e1, o1 = _errors(model, fitted, t, V, *amp, voltage_noise=vn)
        print(f"  fitted values, filter trusting the model (voltage_noise {vn:g} V): {100 * e0['rms']:.3f} %; "
              f"with the amplifier error {100 * e1['rms']:.3f} % (open loop {100 * o1['rms']:.3f} %)")

    tl = np.arange(0, args.long, DT)
    Vl = pink_multisine(tl, 1.0, random_state=4)
    long_rec = _record(model, truth_p, tl, Vl)
    print(f"\ndrift over {args.long:g} s: error of the first and last 10 % of the record")
    for label, p in [("fitted values", fitted)] + [(f"draw {k}", draws[k]) for k in range(min(3, len(draws)))]:
        e, _ = _errors(model, p, tl, Vl, *long_rec)
        print(f"  {label:<14} first {100 * e['first']:.3f} %  last {100 * e['last']:.3f} %  "
              f"(last/first {e['last'] / e['first']:.3f})")
    e, _ = _errors_nonlinear(model, fitted, tl, Vl, *long_rec)
    print(f"  {'fitted values, nonlinear-prediction filter':<14} first {100 * e['first']:.3f} %  "
          f"last {100 * e['last']:.3f} %  (last/first {e['last'] / e['first']:.3f})")
    if args.no_loops:
        return

    ts = np.arange(0, 10.0, DT)
    square = 1.0e-3 * np.sign(np.sin(2 * np.pi * 0.1 * ts)) * (ts > 0.5)
    r = np.convolve(square, np.ones(40) / 40, mode="same")
    noise = {"current_noise": NOISE, "laser_noise": 1e-6}
    ests = [SelfSensingEstimator.design(model.linearize(p, 0.0), DT, current_noise=NOISE) for p in [truth_p] + draws[:5]]
    print("\nPI position loop, +-1 mm square, 0.2 s ramps, 10 s; tracking = RMS(true - reference) / range, "
          "sensing = RMS(fed back - true) / range")
    rows = [("laser, untuned (300 V/m, 5000 V/(m s))", position_loop(model, truth_p, r, DT, 300.0, 5000.0, "laser", **noise),
             300.0, 5000.0)]
    for label, fb, est in (("laser, tuned", "laser", None), ("self-sensing (exact parameters), tuned", "self-sensing", ests[0]),
                           ("self-sensing (covariance draw 0), tuned", "self-sensing", ests[1])):
        tuned = tune_position_loop(model, truth_p, r, DT, fb, est, max_iter=40, **noise)
        rows.append((label, tuned.loop, tuned.kp, tuned.ki))
    kp, ki = rows[-1][2], rows[-1][3]
    for k, est in enumerate(ests[2:], start=1):
        rows.append((f"  same gains, covariance draw {k}", position_loop(model, truth_p, r, DT, kp, ki, "self-sensing", est, **noise),
                     kp, ki))
    for label, loop, kp_, ki_ in rows:
        print(f"  {label:<44} kp {kp_:7.0f} ki {ki_:7.0f}  tracking {100 * loop.tracking_error():6.2f} %  "
              f"sensing {100 * loop.sensing_error():5.2f} %")
    print(f"\ntotal {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
