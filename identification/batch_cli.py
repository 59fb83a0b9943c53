"""``ipmc identify-batch``: identify every strip of a lot, one Dask task per sample.

::

    ipmc identify-batch DATA... --out LOT/ [--group-by sample] [--free NAMES] [--fix NAME=VALUE]
                        [--start FILE] [--plot FIG.png] [--scheduler ADDRESS|local|none] [--workers N] [--force]

Exit status 0 when every sample converged, 1 when some did not (or failed:
the summary names the reason), 2 for bad command-line input (nothing fitted,
nothing written), 130 when interrupted (the finished samples are kept and a
rerun resumes).
"""

from __future__ import annotations

import argparse
import sys

from ipmc_opt import PARAM_NAMES, InputError
from ipmc_opt import parallel

__all__ = ["register", "batch_main"]


def register(subparsers) -> None:
    """Add the ``identify-batch`` subcommand to the ``ipmc`` parser.

    Parameters
    ----------
    subparsers : argparse._SubParsersAction
        The ``ipmc`` subcommand collection.
    """
    from .cli import _nonnegative_int, add_fit_arguments

    p = subparsers.add_parser(
        "identify-batch", help="identify each strip of a lot (one fit per sample, on Dask)",
        description="Group DATA files by a metadata key (default 'sample', else the file stem), fit each group as "
                    "one task on Dask (a LocalCluster by default), write LOT/<sample>.json as each finishes and "
                    "LOT/summary.json + summary.csv with population statistics and outlier flags. A rerun skips "
                    "samples whose result matches their data and options (resume). Exit status: 0 all converged, "
                    "1 some did not, 2 bad input.")
    p.add_argument("data", nargs="+", metavar="DATA", help="measured files (.csv, .h5, .hdf5, .mat)")
    p.add_argument("--out", required=True, metavar="LOT/", help="output folder (created; its parent must exist)")
    p.add_argument("--group-by", default="sample", metavar="KEY", help="metadata key naming the sample (default sample)")
    add_fit_arguments(p)  # --free, --fix, --start, --multistart (per sample), --solver, --n-segments, ...
    p.add_argument("--seed", type=_nonnegative_int, default=0, metavar="N", help="base seed of the per-sample seeds (default 0)")
    p.add_argument("--plot", metavar="FIG.png", help="figure of each parameter across the lot, outliers marked")
    p.add_argument("--force", action="store_true", help="replace result files of other inputs or options")
    p.add_argument("--quiet", action="store_true", help="no progress and no table")
    parallel.add_arguments(p)
    p.set_defaults(func=batch_main)


def batch_main(args: argparse.Namespace) -> int:
    """Handler of ``ipmc identify-batch``; returns the exit status (0 or 1).

    Parameters
    ----------
    args : argparse.Namespace
        Parsed arguments.

    Returns
    -------
    int
        0 when every sample converged, 1 otherwise.
    """
    from .batch import BatchOptions, run_batch
    from .cli import fit_settings

    free, fixed, sigma, base = fit_settings(args)
    if free is not None and set(free) & set(fixed):
        raise InputError(f"parameter {sorted(set(free) & set(fixed))[0]} is both in --free and --fix; give it in one")
    options = BatchOptions(free=None if free is None else tuple(free), fixed=fixed,
                           start={n: float(base[n]) for n in PARAM_NAMES}, method=args.method,
                           n_segments=args.n_segments, max_iter=args.max_iter, multistart=args.multistart,
                           sigma=sigma, seed=args.seed)
    runner = parallel.runner_from_args(args, "ipmc identify-batch")  # checks --scheduler / --workers first
    batch = run_batch(args.data, args.out, options, group_by=args.group_by, scheduler=runner.scheduler,
                      workers=runner.workers, force=args.force, plot=args.plot, progress=not args.quiet)
    if not args.quiet:
        print(_table(batch))
    pop = batch.population
    print(f"ipmc identify-batch: {pop['n_converged']} of {pop['n_samples']} samples converged, {pop['n_outliers']} "
          f"outlier{'s' * (pop['n_outliers'] != 1)}, {pop['n_errors']} failed; wrote {args.out}"
          + (f" and {args.plot}" if args.plot else ""), file=sys.stderr if args.quiet else sys.stdout)
    return batch.exit_status


def _table(batch) -> str:
    names = list(batch.population["parameters"])
    units = {n: batch.population["parameters"][n]["unit"] for n in names}
    head = f"{'sample':<18} {'status':<13} {'outlier':<7} {'NRMSE %':>8}  " + "  ".join(f"{n + ' [' + units[n] + ']':>20}" for n in names)
    lines = [head]
    for s in batch.samples:
        nr = "" if s.get("nrmse") is None else f"{100 * s['nrmse']:.3f}"
        cells = []
        for n in names:
            e = s["parameters"].get(n)
            cells.append(f"{'':>20}" if e is None else f"{e['value']:>12.5g} ± {e['stderr'] or float('nan'):<5.2g}")
        lines.append(f"{s['sample']:<18} {s['status']:<13} {'yes' if s['outlier'] else '':<7} {nr:>8}  " + "  ".join(cells)
                     + ("   " + "; ".join([s["message"]] * bool(s["message"]) + s["outlier_reasons"]) if s["message"] or s["outlier_reasons"] else ""))
    lines.append(f"{'median':<18} {'':<13} {'':<7} {'':>8}  " + "  ".join(f"{batch.population['parameters'][n]['median']:>20.5g}" for n in names))
    return "\n".join(lines)
