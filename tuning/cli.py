"""``ipmc tune``: the book's control cases, the cross-check and the stability study.

::

    ipmc tune CASE --out CASE.json [--plot FIG.png] [--size ci|full] [--seed N]
    ipmc tune crosscheck --out crosscheck.json [--size ci|full] [--seed N]
    ipmc tune stability --out stability.json [--runs 50] [--size ci|full] [--seed N]
                        [--scheduler ADDRESS|local|none] [--workers N]

CASE is one of `tuning.cases.CASES` (position, finger, pump, manipulator,
surgical). Exit status 0 when the tuned controller improved the criterion and
the loop stayed stable (for ``stability``: no run destabilised), 1 otherwise,
2 for bad input (the dispatcher prints the one-line message).
"""

from __future__ import annotations

import argparse
import math
import os

from ipmc_opt import InputError

from .cases import CASES, SIZES, plot_case, run_case, write_json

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
    p.add_argument("--plot", metavar="FIG.png", help="also write a figure (cases only)")
    p.add_argument("--size", default="ci", help="problem size: ci (fast, default) or full")
    p.add_argument("--seed", default="0", help="seed of the rig's strip and noise (integer >= 0, default 0)")
    p.add_argument("--runs", default="50", help="stability: number of seeded runs (default 50)")
    from ipmc_opt import parallel

    parallel.add_arguments(p)  # where the stability study's runs go (a LocalCluster by default)
    p.set_defaults(func=handler)


def _int(name: str, text: str, low: int) -> int:
    try:
        v = int(text)
    except (TypeError, ValueError):
        raise InputError(f"{name} = {text!r} is not an integer") from None
    if v < low:
        raise InputError(f"{name} = {v} is out of range; it must be >= {low}")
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
    out_dir = os.path.dirname(os.path.abspath(args.out))
    if not os.path.isdir(out_dir):
        raise InputError(f"--out {args.out!r}: folder {out_dir!r} does not exist")
    if args.plot is not None and case in SPECIAL:
        raise InputError(f"--plot is only available for the cases ({', '.join(CASES)}), not {case!r}")
    if args.plot is not None and not os.path.isdir(os.path.dirname(os.path.abspath(args.plot))):
        raise InputError(f"--plot {args.plot!r}: its folder does not exist")

    if case == "crosscheck":
        from .crosscheck import run_crosscheck

        data = run_crosscheck(size=args.size, seed=seed)
        write_json(data, args.out)
        print(f"ipmc tune crosscheck: wrote {args.out}")
        return 0
    if case == "stability":
        from .cases.position import stability_study

        from ipmc_opt import parallel

        runs = _int("--runs", args.runs, 1)
        runner = parallel.runner_from_args(args, "ipmc tune stability")  # checks --scheduler / --workers
        # ci: 3 s records, 6 iterations; full: 4 s records, 10 iterations.
        extra = {} if args.size == "ci" else {"seconds": 4.0, "iterations": 10}
        extra.update(scheduler=runner.scheduler, workers=runner.workers, progress=True)
        data = stability_study(n_runs=runs, seed=seed, **extra)
        write_json(data, args.out)
        print(f"ipmc tune stability: {data['destabilised_runs']} of {data['runs']} seeded runs destabilised the "
              f"loop; wrote {args.out}")
        return 0 if data["destabilised_runs"] == 0 else 1

    result = run_case(case, size=args.size, seed=seed)
    write_json(result.to_dict(), args.out)
    if args.plot is not None:
        plot_case(result, args.plot)
    print(result)
    ok = result.stable and math.isfinite(result.criterion_final) and result.criterion_final < result.criterion_initial
    return 0 if ok else 1
