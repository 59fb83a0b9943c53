"""``ipmc identify`` and ``ipmc validate``: identification from measured files.

``ipmc identify DATA... --out result.json`` fits one intensive parameter set to
every file together and writes the result file of docs/data-formats.md (atomically;
an existing file only with ``--force``). Exit status 0 when the solver
converged, 1 when it did not (the result file then says so in
``solver.status``), 2 for bad input (one-line message, no result file).

``ipmc validate RESULT.json DATA...`` predicts held-out experiments with the
identified parameters and reports the NRMSE per file and channel.
"""

from __future__ import annotations

import argparse
import math
import sys

from ipmc_opt import InputError, Parameters
from ipmc_opt.parameters import ALL_PARAM_NAMES, PARAM_NAMES
from ipmc_opt.errors import MAX_SEGMENTS, check_finite_result, check_integer, parse_number
from ipmc_opt.clihelp import renamed_option
from ipmc_opt.fileio import FIGURE, JSON_SUFFIXES, OutputPlan, read_json_object

__all__ = ["register", "identify_main", "validate_main", "add_fit_arguments", "fit_settings"]


def register(subparsers) -> None:
    """Add the ``identify`` and ``validate`` subcommands to the ``ipmc`` parser.

    Parameters
    ----------
    subparsers : argparse._SubParsersAction
        The ``ipmc`` subcommand collection.
    """
    p = subparsers.add_parser(
        "identify", help="fit the IPMC parameters to measured files",
        description="Fit one intensive IPMC parameter set to all DATA files together (strips of different sizes "
                    "included) and write the result file. Exit status: 0 converged, 1 not converged, 2 bad input.")
    p.add_argument("data", nargs="+", metavar="DATA",
                   help="measured files (.csv, .h5, .hdf5, .mat); sensing records ('# mode: sensing' CSV) may be mixed in")
    p.add_argument("--out", required=True, metavar="RESULT.json", help="result file to write")
    add_fit_arguments(p)
    p.add_argument("--plot", metavar="FIG.png", help="plot data vs model per experiment and channel, with residuals")
    p.add_argument("--force", action="store_true", help="overwrite an existing result file")
    p.add_argument("--jobs", type=_positive_int, default=None, metavar="N", help="deprecated: use --workers")
    p.add_argument("--quiet", action="store_true", help="do not print the result table")
    p.add_argument("--verbose", action="store_true",
                   help="also print where the solver time went (graph build, simulation, Jacobian, linear algebra)")
    from ipmc_opt import parallel

    parallel.add_arguments(p)  # where the --multistart starts run (a LocalCluster by default)
    p.set_defaults(func=identify_main)

    v = subparsers.add_parser(
        "validate", help="predict held-out files with an identification result",
        description="Simulate held-out DATA files with the parameters of RESULT.json and report the NRMSE "
                    "(RMS error over the data range) per file and channel.")
    v.add_argument("result", metavar="RESULT.json", help="result file of ipmc identify (or a parameter JSON file)")
    v.add_argument("data", nargs="+", metavar="DATA", help="held-out measured files")
    v.add_argument("--out", metavar="FILE.json", help="also write the NRMSE table as JSON")
    v.add_argument("--force", action="store_true", help="overwrite an existing --out file")
    v.add_argument("--plot", metavar="FIG.png", help="plot data vs prediction with residuals")
    v.add_argument("--n-segments", type=_segments, default=None, metavar="N",
                   help="model segments (default: the value in the result file, else 10)")
    v.add_argument("--max-nrmse", type=float, default=None, metavar="X",
                   help="exit with status 1 when any channel's NRMSE exceeds X (e.g. 0.05)")
    v.set_defaults(func=validate_main)


def add_fit_arguments(p) -> None:
    """Add the fit options shared by ``identify`` and ``identify-batch`` (free, fixed, start, solver, ...).

    Parameters
    ----------
    p : argparse.ArgumentParser
        The subcommand's parser.
    """
    p.add_argument("--free", metavar="NAMES",
                   help="comma-separated parameters to fit (default: the 13 strip parameters not fixed; 'all' names "
                        "them, so --free all,gamma_s also fits the sensing coupling, otherwise tied to alpha_0)")
    p.add_argument("--fix", action="append", default=[], metavar="NAME=VALUE", help="hold a parameter at VALUE [SI] (repeatable)")
    p.add_argument("--start", metavar="FILE", help="start values (parameter JSON or a previous result file); default: reference strip")
    p.add_argument("--multistart", type=_positive_int, default=1, metavar="K", help="number of starts (default 1)")
    p.add_argument("--method", "--solver", dest="method", choices=("lm", "ipopt"), default="lm",
                   action=renamed_option("--solver"),
                   help="Levenberg-Marquardt (default) or IPOPT Gauss-Newton (--solver: the old spelling)")
    p.add_argument("--n-segments", type=_segments, default=10, metavar="N", help=f"model segments (default 10, at most {MAX_SEGMENTS})")
    p.add_argument("--max-iter", "--max-iterations", dest="max_iter", type=_nonnegative_int, default=60, metavar="N",
                   action=renamed_option("--max-iterations"),
                   help="solver iteration limit (default 60; --max-iterations: the old spelling)")
    p.add_argument("--sigma", action="append", default=[], metavar="CHANNEL=VALUE",
                   help="noise sigma of a channel [SI], e.g. current_A=2e-4 (default: estimated from the data)")


def fit_settings(args: argparse.Namespace) -> tuple[list[str] | None, dict[str, float], dict[str, float] | None, Parameters]:
    """Checked ``--free``, ``--fix``, ``--sigma`` and ``--start`` of `add_fit_arguments`.

    Parameters
    ----------
    args : argparse.Namespace
        Parsed arguments.

    Returns
    -------
    (free, fixed, sigma, start)
        Free names (None: all not fixed), fixed values [SI], noise sigmas [SI]
        (None: estimated) and the start parameters.
    """
    free = _parse_free(args.free)
    fixed = _parse_assignments(args.fix, "--fix", ALL_PARAM_NAMES)
    sigma = _parse_assignments(args.sigma, "--sigma", SIGMA_CHANNELS) or None
    for name, value in (sigma or {}).items():
        if not value > 0:
            raise InputError(f"--sigma {name}={value:g}: a noise sigma must be > 0")
    base = Parameters.from_json(args.start) if args.start else Parameters.reference()
    for name, value in fixed.items():
        try:
            base.entries[name].check(value)
        except InputError as exc:
            raise InputError(f"--fix {name}={value:g}: {exc}") from None
    return free, fixed, sigma, base


#: Channels ``--sigma`` accepts: actuation, then sensing (a sigma applies to every record with that channel).
SIGMA_CHANNELS = ("current_A", "displacement_m", "force_N", "terminal_voltage_V", "reaction_force_N")


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"{text!r} must be >= 1")
    return v


def _segments(text: str) -> int:
    v = _positive_int(text)
    if v > MAX_SEGMENTS:
        raise argparse.ArgumentTypeError(f"{text!r} is more than {MAX_SEGMENTS} segments")
    return v


def _nonnegative_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be >= 0")
    return v


# ---------------------------------------------------------------------------------
# Argument checks (all before any work, so bad input never leaves a file behind)
# ---------------------------------------------------------------------------------
def _parse_free(text: str | None) -> list[str] | None:
    if text is None:
        return None
    names = [n.strip() for n in text.split(",") if n.strip()]
    if "all" in names:  # the 13 strip parameters (gamma_s only when named)
        k = names.index("all")
        names = list(dict.fromkeys(names[:k] + list(PARAM_NAMES) + names[k + 1:]))
    if not names:
        raise InputError(f"--free {text!r} names no parameter; give comma-separated names from {', '.join(ALL_PARAM_NAMES)}")
    bad = [n for n in names if n not in ALL_PARAM_NAMES]
    if bad:
        raise InputError(f"--free: unknown parameter {bad[0]!r}; known: {', '.join(ALL_PARAM_NAMES)}")
    return names


def _parse_assignments(items: list[str], option: str, known: tuple[str, ...]) -> dict[str, float]:
    out: dict[str, float] = {}
    for item in items:
        name, sep, value = item.partition("=")
        name = name.strip()
        if not sep:
            raise InputError(f"{option} {item!r} must have the form NAME=VALUE")
        if name not in known:
            raise InputError(f"{option} {item!r}: unknown name {name!r}; known: {', '.join(known)}")
        out[name] = parse_number(value, name, f"{option} {item!r}")
    return out


def _read_all(paths: list[str]) -> list:
    from .data import read_experiment

    return [read_experiment(p) for p in paths]


# ---------------------------------------------------------------------------------
# Handlers
# ---------------------------------------------------------------------------------
def identify_main(args: argparse.Namespace) -> int:
    """Handler of ``ipmc identify``; returns the exit status (0, 1)."""
    from .fit import IPMCIdentifier
    from .report import plot_fit

    plan = OutputPlan(args.force)
    plan.add(args.out, "--out", JSON_SUFFIXES)
    plan.add(args.plot, "--plot", FIGURE)
    plan.check(inputs=list(args.data) + [args.start])
    free, fixed, sigma, base = fit_settings(args)
    runner = _multistart_runner(args)
    experiments = _read_all(args.data)
    from .residuals import reset_timings, timings

    reset_timings()
    est = IPMCIdentifier(free=free, fixed=fixed, start=base, method=args.method, sigma=sigma, multistart=args.multistart,
                         max_iter=args.max_iter, n_segments=args.n_segments,
                         progress=args.multistart > 1 and not args.quiet, scheduler=runner.scheduler, workers=runner.workers)
    from ipmc_opt.progress import Progress

    with Progress("ipmc identify", unit="iteration", quiet=args.quiet):
        est.fit(experiments)
    result = est.result_
    if getattr(args, "verbose", False):
        _print_time_split(timings(), float(result.solver.get("seconds", float("nan"))))
    # strict JSON: a NaN anywhere in the result is a NumericalError (exit 1), never a written token
    plan.write_json(args.out, result.to_dict())
    if args.plot:
        predictions = est.predict(experiments)
        check_finite_result("model prediction", predictions, cause="the identified parameters do not simulate")
        plan.write(args.plot, lambda tmp: plot_fit(experiments, predictions, tmp,
                                                   title=f"ipmc identify: {result.solver['status']}"))
    plan.commit()
    if not args.quiet:
        print(result)
        print(f"wrote {args.out}" + (f" and {args.plot}" if args.plot else ""))
    if not result.converged:
        print(f"ipmc identify: solver did not converge ({result.solver['status']}: {result.solver.get('message', '')})",
              file=sys.stderr)
        return 1
    return 0


def _multistart_runner(args: argparse.Namespace):
    """The checked ``--scheduler`` / ``--workers`` of ``--multistart`` (``--jobs N`` = ``--workers N``, deprecated)."""
    import warnings

    from ipmc_opt import parallel

    if args.jobs is not None:
        warnings.warn("ipmc identify --jobs is deprecated; use --workers (and --scheduler)", DeprecationWarning, stacklevel=2)
        print("ipmc identify: --jobs is deprecated; use --workers N (a LocalCluster) or --scheduler", file=sys.stderr)
        if args.workers is None:
            args.workers = args.jobs
        if args.jobs == 1 and args.scheduler is None:
            args.scheduler = "none"
    return parallel.runner_from_args(args, "ipmc identify")


def _print_time_split(t: dict, total: float) -> None:
    """The ``--verbose`` report: solver wall time by phase (this process; workers not counted)."""
    rest = total - t["build_s"] - t["simulation_s"] - t["jacobian_s"]
    print(f"time split of the {total:.2f} s solver time: build/load graphs {t['build_s']:.2f} s, "
          f"simulation {t['simulation_s']:.2f} s ({t['simulations']} calls), "
          f"Jacobian {t['jacobian_s']:.2f} s ({t['jacobians']} calls), "
          f"linear algebra and the rest {rest:.2f} s")


def validate_main(args: argparse.Namespace) -> int:
    """Handler of ``ipmc validate``; returns the exit status (0, or 1 above ``--max-nrmse``)."""
    from .fit import predict, validate
    from .report import fit_lines, plot_fit

    plan = OutputPlan(args.force)
    plan.add(args.out, "--out", JSON_SUFFIXES)
    plan.add(args.plot, "--plot", FIGURE)
    plan.check(inputs=[args.result] + list(args.data))
    if args.max_nrmse is not None and not (args.max_nrmse > 0 and math.isfinite(args.max_nrmse)):
        raise InputError(f"--max-nrmse {args.max_nrmse!r} must be a finite number > 0")
    params = Parameters.from_json(args.result)
    n_segments = args.n_segments
    if n_segments is None:
        n_segments = _segments_of(args.result)
    experiments = _read_all(args.data)
    table = validate(params, experiments, n_segments=n_segments)
    # a NaN NRMSE would pass any threshold (every comparison with NaN is false): refuse it
    check_finite_result("NRMSE", table, cause="the prediction did not simulate with these parameters")
    worst = 0.0
    print("\n".join(fit_lines(table)))
    for ch in table.values():
        worst = max([worst] + [d["nrmse"] for d in ch.values()])
    if args.out:
        plan.write_json(args.out, {"result": str(args.result), "n_segments": n_segments, "fit": table})
    if args.plot:
        predictions = predict(params, experiments, n_segments=n_segments)
        check_finite_result("prediction", predictions, cause="the parameters do not simulate")
        plan.write(args.plot, lambda tmp: plot_fit(experiments, predictions, tmp, title="ipmc validate"))
    plan.commit()
    if args.max_nrmse is not None and worst > args.max_nrmse:
        print(f"ipmc validate: largest NRMSE {100 * worst:.3g} % exceeds --max-nrmse {100 * args.max_nrmse:g} %", file=sys.stderr)
        return 1
    return 0


def _segments_of(path: str) -> int:
    """``solver.n_segments`` of a result file (10 when absent), checked: the file is input like any other."""
    try:
        data = read_json_object(path, "result file")
    except InputError:
        return 10  # Parameters.from_json has already read (or refused) the same file
    solver = data.get("solver")
    if not isinstance(solver, dict) or solver.get("n_segments") is None:
        return 10
    return check_integer("solver.n_segments", solver["n_segments"], 1, MAX_SEGMENTS, where=str(path))
