"""``ipmc design``: optimise the micromanipulator or the micropump from a specification.

``ipmc design manipulator|pump [--spec FILE] --out RESULT.json [--plot FIG.png] [--compare-derivative-free]``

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
    p.add_argument("--compare-derivative-free", action="store_true",
                   help="also solve the problem by differential evolution for comparison (about 100x more model "
                        "evaluations, a minute or more; progress on stderr)")
    p.add_argument("--no-derivative-free", action="store_true", help=argparse.SUPPRESS)  # the old default; now a no-op
    p.add_argument("--seed", type=int, default=0, help="seed of the derivative-free search (default 0)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Handler of ``ipmc design``; returns the exit status."""
    out = Path(args.out)
    if not out.parent.exists():
        raise FileNotFoundError(f"--out {args.out}: folder {out.parent} does not exist")
    spec = load_spec(args.device, args.spec)
    if args.no_derivative_free:
        print("ipmc design: --no-derivative-free is the default now and will be removed; "
              "use --compare-derivative-free to run the comparison", file=sys.stderr)
    import importlib

    _opt = importlib.import_module(".optimize", __package__)  # the module (design.optimize is the function)

    _opt.PROGRESS["derivative_free"] = bool(args.compare_derivative_free)
    try:
        result, device = design(spec, derivative_free=bool(args.compare_derivative_free), seed=args.seed)
    finally:
        _opt.PROGRESS["derivative_free"] = False
    data = result.to_dict()
    data["device"] = args.device
    data["spec"] = {"sources": spec.sources, "values": spec.to_dict()}
    import json

    from ipmc_opt.fileio import write_text_atomic

    write_text_atomic(out, json.dumps(data, indent=2) + "\n")
    print(result)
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


def design(spec, *, derivative_free: bool = False, seed: int = 0):
    """Optimise the device of ``spec`` (a `design.specs.Spec`); returns ``(DesignResult, device)``.

    The pump result also carries ``performance["best_frequency"]``, the
    flow-maximising frequency of the optimum within its limits, and the
    flow there.
    """
    if spec.kind == "manipulator":
        from .micromanipulator import Micromanipulator

        device = Micromanipulator(spec)
        return device.optimize(derivative_free=derivative_free, seed=seed), device
    from .micropump import Micropump

    device = Micropump(spec)
    result = device.optimize(derivative_free=derivative_free, seed=seed)
    if result.feasible:
        f_best, q_best = device.best_frequency(result.x)
        result.performance["best_frequency"] = f_best
        result.performance["flow_at_best_frequency"] = q_best
    return result, device
