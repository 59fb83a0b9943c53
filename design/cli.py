"""``ipmc design``: optimise the micromanipulator or the micropump from a specification.

``ipmc design manipulator|pump [--spec FILE] --out RESULT.json [--plot FIG.png] [--no-derivative-free]``

The result JSON holds ``objective {name, value, unit, sense}``, ``variables``,
``constraints`` (list of {name, value, bound, active, multiplier, ...}),
``evaluations``, ``seconds``, ``derivative_free {objective, evaluations,
seconds, ...}``, ``verified {max_violation, ...}`` and ``feasible``. Exit
status 0 for an optimum, 1 for an infeasible specification (the conflicting
constraints are named) or a solver that did not converge, 2 for bad input
(unknown key or unit in the spec file).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .specs import load_spec


def register(subparsers) -> None:
    """Add the ``design`` subcommand to the ``ipmc`` parser."""
    p = subparsers.add_parser("design", help="gradient-based design of the micromanipulator or the micropump",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("device", choices=("manipulator", "pump"), help="device to design")
    p.add_argument("--spec", metavar="FILE", help="TOML specification overriding the defaults "
                   "(design/specs/manipulator.toml or pump.toml)")
    p.add_argument("--out", metavar="RESULT.json", required=True, help="result file (JSON)")
    p.add_argument("--plot", metavar="FIG.png", help="figure of the optimum (range/workspace or flow curves)")
    p.add_argument("--no-derivative-free", action="store_true",
                   help="skip the differential-evolution comparison (it takes ~100x longer)")
    p.add_argument("--seed", type=int, default=0, help="seed of the derivative-free search and the yield draws (default 0)")
    p.add_argument("--yield", dest="yield_source", metavar="LOT.json",
                   help="also evaluate the optimum with strips drawn from a lot (summary.json of ipmc identify-batch) "
                        "or from one identification result; adds \"yield\" to the result")
    p.add_argument("--samples", type=int, default=200, metavar="N", help="strips drawn for --yield (default 200)")
    p.add_argument("--yield-plot", metavar="FIG.png", help="histograms of the --yield study")
    from ipmc_opt import parallel

    parallel.add_arguments(p)  # where the --yield evaluations run (a LocalCluster by default)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Handler of ``ipmc design``; returns the exit status."""
    out = Path(args.out)
    if not out.parent.exists():
        raise FileNotFoundError(f"--out {args.out}: folder {out.parent} does not exist")
    spec = load_spec(args.device, args.spec)
    draws = runner = None
    if args.yield_source is not None:
        from ipmc_opt import parallel

        from .yield_study import nominal_parameters, population_draws

        draws = population_draws(args.yield_source, args.samples, seed=args.seed)  # checked before any work
        runner = parallel.runner_from_args(args, "ipmc design --yield")
        # The design is made for the lot's median strip; the draws then say how many strips it serves.
        nominal = nominal_parameters(args.yield_source)
        print(f"ipmc design: designing for the median strip of {args.yield_source} "
              f"({', '.join(f'{k} = {v:.4g}' for k, v in nominal.items())}; others: reference strip)")
    else:
        nominal = None
    result, device = design(spec, derivative_free=not args.no_derivative_free, seed=args.seed, params=nominal)
    data = result.to_dict()
    data["device"] = args.device
    data["spec"] = {"sources": spec.sources, "values": spec.to_dict()}
    study = None
    if draws is not None and result.feasible:
        from .yield_study import design_yield

        study = design_yield(device, result.x, draws, scheduler=runner.scheduler, workers=runner.workers,
                             progress=True, source=str(args.yield_source))
        data["yield"] = study.to_dict()
    import json

    from ipmc_opt.fileio import write_text_atomic

    write_text_atomic(out, json.dumps(data, indent=2) + "\n")
    print(result)
    if study is not None:
        print(study)
        if args.yield_plot:
            from ipmc_opt.fileio import save_figure_atomic

            from .yield_study import plot_yield

            save_figure_atomic(plot_yield(study), args.yield_plot)
    if not result.feasible:
        binding = [c for c in result.conflicting if c not in result.violated]
        print(f"ipmc design: infeasible specification; conflicting constraints: {', '.join(result.conflicting)} "
              f"(violated: {', '.join(result.violated) or '-'}; binding: {', '.join(binding) or '-'})", file=sys.stderr)
        return 1
    if not result.converged:
        print(f"ipmc design: IPOPT did not converge ({result.status}); the result is a feasible point, not an optimum",
              file=sys.stderr)
        return 1
    if args.plot:
        if args.device == "manipulator":
            from .micromanipulator import plot_design
        else:
            from .micropump import plot_design
        plot_design(device, result.x, args.plot)
    return 0


def design(spec, *, derivative_free: bool = True, seed: int = 0, params=None):
    """Optimise the device of ``spec`` (a `design.specs.Spec`); returns ``(DesignResult, device)``.

    The pump result also carries ``performance["best_frequency"]``, the
    flow-maximising frequency of the optimum within its limits, and the
    flow there. ``params`` is the strip material (default: the reference strip).
    """
    if spec.kind == "manipulator":
        from .micromanipulator import Micromanipulator

        device = Micromanipulator(spec, params=params)
        return device.optimize(derivative_free=derivative_free, seed=seed), device
    from .micropump import Micropump

    device = Micropump(spec, params=params)
    result = device.optimize(derivative_free=derivative_free, seed=seed)
    if result.feasible:
        f_best, q_best = device.best_frequency(result.x)
        result.performance["best_frequency"] = f_best
        result.performance["flow_at_best_frequency"] = q_best
    return result, device
