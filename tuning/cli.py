"""``ipmc tune``: the book's control cases, the cross-check and the stability study.

::

    ipmc tune CASE --out CASE.json [--plot FIG.png] [--size ci|full] [--seed N] [--design DESIGN.json]
    ipmc tune crosscheck --out crosscheck.json [--plot FIG.png] [--size ci|full] [--seed N]
    ipmc tune stability --out stability.json [--plot FIG.png] [--runs 50] [--size ci|full] [--seed N]
                        [--scheduler ADDRESS|local|none] [--workers N]

CASE is one of `tuning.cases.CASES` (position, finger, pump, manipulator,
surgical, manipulator2d, gripper). Every case prints and writes (under ``comparison``) the tuned
controller against the best simpler alternative and the start on the same
noise-free evaluation experiments; crosscheck prints the gradient agreement,
the bias and spread under noise and the experiments per route, stability the
destabilised runs and the spread of the improvement (human units on screen,
SI in the file). Progress (one line per IFT iteration or stability run, a bar
on a terminal) goes to stderr; --quiet silences it. ``--design`` (pump, manipulator,
manipulator2d, finger, surgical, gripper) tunes the device of a design file of
``ipmc design``; without it they tune the shipped default design. Exit status
0 when the tuned controller improved the criterion and the loop stayed stable
(for ``stability``: no run destabilised), 1 otherwise, when a tuner stalled
or (gripper) a tuned controller left the safe force band (with a one-line message),
2 for bad input (the dispatcher prints the one-line message).
"""

from __future__ import annotations

import argparse
import math
import sys

from ipmc_opt import InputError
from ipmc_opt.errors import check_finite_result
from ipmc_opt.fileio import FIGURE, JSON_SUFFIXES, OutputPlan
from ipmc_opt.progress import Progress

from .cases import CASES, SIZES, plot_case, run_case

__all__ = ["SPECIAL", "register", "MAX_RUNS", "handler"]

#: Subcommand words that are not cases.
SPECIAL = ("crosscheck", "stability")


def register(subparsers) -> None:
    """Add the ``tune`` subcommand to the ``ipmc`` parser.

    Parameters
    ----------
    subparsers : argparse._SubParsersAction
        The dispatcher's subparsers object.
    """
    p = subparsers.add_parser(
        "tune", help="tune a device controller by IFT on the virtual rig (or run the cross-check)",
        description="Tune a controller of one of the book's IPMC devices by Iterative Feedback Tuning on the "
                    "virtual rig, or run the classical-vs-algorithmic cross-check or the seeded stability study.",
        epilog="cases: " + "; ".join(f"{k}: {v[1]}" for k, v in CASES.items()))
    p.add_argument("case", metavar="CASE", help=f"one of {', '.join(CASES)}, or {' / '.join(SPECIAL)}")
    p.add_argument("--out", required=True, metavar="FILE.json", help="result file (JSON, written atomically)")
    p.add_argument("--plot", metavar="FIG.png", help="also write a figure (a case's traces and criterion, the "
                   "cross-check's gradients and experiments, the stability study's runs)")
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    p.add_argument("--size", default="ci", help="problem size: ci (fast, default) or full")
    p.add_argument("--seed", default="0", help="seed of the rig's strip and noise (integer >= 0, default 0)")
    p.add_argument("--runs", default="50", help="stability: number of seeded runs (default 50)")
    p.add_argument("--design", metavar="DESIGN.json", help="tune the device of this design file "
                   "of ipmc design (default: the shipped default design)")
    p.add_argument("--force", action="store_true", help="overwrite existing output files")
    from ipmc_opt import parallel

    parallel.add_arguments(p)  # where the stability study's runs go (a LocalCluster by default)
    p.set_defaults(func=handler)


#: Seeded runs of the stability study at most (each is a full tuning run).
MAX_RUNS = 10_000


def _int(name: str, text: str, low: int, high: int | None = None) -> int:
    try:
        v = int(text)
    except (TypeError, ValueError):
        raise InputError(f"{name} = {text!r} is not an integer") from None
    if v < low or (high is not None and v > high):
        allowed = f">= {low}" if high is None else f"in [{low}, {high}]"
        raise InputError(f"{name} = {v} is out of range; it must be {allowed}")
    return v


def handler(args: argparse.Namespace) -> int:
    """Run ``ipmc tune``; return the exit status.

    Parameters
    ----------
    args : argparse.Namespace
        Parsed arguments (case, out, plot, size, seed, runs).

    Returns
    -------
    int
        0 on success, 1 when tuning did not improve the criterion or a loop was
        unstable.
    """
    case = args.case
    if case not in CASES and case not in SPECIAL:
        raise InputError(f"unknown case {case!r}; choose one of {', '.join(CASES)} or {', '.join(SPECIAL)}")
    if args.size not in SIZES:
        raise InputError(f"--size {args.size!r}; choose one of {', '.join(SIZES)}")
    seed = _int("--seed", args.seed, 0)
    if getattr(args, "design", None) is not None and case in SPECIAL:
        raise InputError(f"--design applies to the cases, not {case!r}")
    plan = OutputPlan(getattr(args, "force", False))
    plan.add(args.out, "--out", JSON_SUFFIXES)
    plan.add(args.plot, "--plot", FIGURE)
    plan.check(inputs=[getattr(args, "design", None)])

    quiet = bool(getattr(args, "quiet", False))
    if case == "crosscheck":
        from .crosscheck import run_crosscheck
        from .reports import crosscheck_table, plot_crosscheck

        with Progress("ipmc tune crosscheck", unit="step", quiet=quiet):
            data = run_crosscheck(size=args.size, random_state=seed)
        plan.write_json(args.out, data)
        if args.plot is not None:
            plan.write(args.plot, lambda tmp: plot_crosscheck(data, tmp))
        plan.commit()
        print("\n".join(crosscheck_table(data)))
        return 0
    if case == "stability":
        from .cases.position import stability_study
        from .reports import plot_stability, stability_table

        from ipmc_opt import parallel

        runs = _int("--runs", args.runs, 1, MAX_RUNS)
        runner = parallel.runner_from_args(args, "ipmc tune stability")  # checks --scheduler / --workers
        # ci: 3 s records, 6 iterations; full: 4 s records, 10 iterations.
        extra = {} if args.size == "ci" else {"seconds": 4.0, "max_iter": 10}
        # the runner's own progress (a Dask bar, or a line per run) replaces the per-step lines
        data = stability_study(n_runs=runs, random_state=seed, scheduler=runner.scheduler, workers=runner.workers,
                               progress=not quiet, **extra)
        plan.write_json(args.out, data)
        if args.plot is not None:
            plan.write(args.plot, lambda tmp: plot_stability(data, tmp))
        plan.commit()
        print("\n".join(stability_table(data)))
        return 0 if data["destabilised_runs"] == 0 else 1

    design = None
    if args.design is not None:
        from design.pipeline import read_design

        design = read_design(args.design)
    with Progress(f"ipmc tune {case}", unit="step", quiet=quiet):
        result = run_case(case, size=args.size, random_state=seed, design=design)
    # the result's converter writes a NaN as null: the criterion must be a number to be reported
    check_finite_result("tuning criterion", {"initial": result.criterion_initial, "final": result.criterion_final},
                        cause="the closed loop diverged on the virtual rig")
    plan.write_json(args.out, result.to_dict())
    if args.plot is not None:
        plan.write(args.plot, lambda tmp: plot_case(result, tmp))
    plan.commit()
    print(result)
    if result.status == "stalled":
        print(f"ipmc tune {case}: {result.status_message or 'the tuning stalled'}", file=sys.stderr)
        return 1
    band = result.details.get("band_N")
    if band is not None:  # the gripper's hard force limit, shown with the result
        peak = max(c["peak_force_N"] for o in result.details["objects"] for k, c in o["controllers"].items()
                   if k != "2-DOF start")
        print(f"  safe band {1e6 * band[0]:.3g} .. {1e6 * band[1]:.3g} uN (upper edge a hard limit): largest force "
              f"of the tuned controllers {1e6 * peak:.3g} uN over {len(result.details['objects'])} objects; "
              f"{'respected' if result.details['band_respected'] else 'LEFT'}")
    if result.details.get("band_respected") is False:  # the gripper's hard force limit
        print(f"ipmc tune {case}: a tuned controller left the safe force band (see details.objects)", file=sys.stderr)
        return 1
    ok = result.stable and math.isfinite(result.criterion_final) and result.criterion_final < result.criterion_initial
    return 0 if ok else 1
