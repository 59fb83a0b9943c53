"""``ipmc design``: design one of the six devices from a specification.

``ipmc design DEVICE [--spec FILE] --out DESIGN.json [--plot FIG.png] [--compare-derivative-free] [--strips N]``

DEVICE is one of stepper, finger, pump, gripper, manipulator, surgical; each
has a shipped default specification with units (design/spec_files/DEVICE.toml)
that --spec overrides key by key. The manipulator and the pump are optimised
with exact gradients (IPOPT), the gripper is sized to its force band, the
stepper, finger and surgical tool are evaluated against their requirements
(--strips N sets the stepper's number of strips).

Every result JSON holds "device", "feasible", "variables" {name: {value,
unit, lower, upper}}, "requirements", "performance" and "sampled_device"
(what ipmc tune CASE --design DESIGN.json rebuilds the device from), all
SI; the optimised devices add "objective", "constraints" (value, bound,
active, multiplier), "evaluations", "seconds", "verified" and
"derivative_free". The printed summary is in human units (uL/min, mm, um,
mN, deg, mA); progress (one line per solver stage, a bar on a terminal) goes
to stderr, silenced by --quiet. Exit status 0 for a feasible design, 1 for an infeasible
specification (the unmet or conflicting requirements are named) or a solver
that did not converge, 2 for bad input (unknown key or unit in the spec file).
"""

from __future__ import annotations

import argparse
import math
import sys

from ipmc_opt.api import renamed_keywords

from .pipeline import DEVICES, design_device, summary_lines
from .specs import load_spec

__all__ = ["register", "run", "design"]


def register(subparsers) -> None:
    """Add the ``design`` subcommand to the ``ipmc`` parser."""
    p = subparsers.add_parser("design", help="design one of the six devices from a specification (TOML with units)",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("device", choices=DEVICES, help="device to design")
    p.add_argument("--spec", metavar="FILE", help="TOML specification overriding the defaults "
                   "(design/spec_files/DEVICE.toml)")
    p.add_argument("--out", metavar="RESULT.json", required=True, help="result file (JSON)")
    p.add_argument("--plot", metavar="FIG.png", help="figure of the optimum (range/workspace or flow curves)")
    p.add_argument("--compare-derivative-free", action="store_true",
                   help="also solve the problem by differential evolution for comparison (about 100x more model "
                        "evaluations, a minute or more; progress on stderr)")
    p.add_argument("--no-derivative-free", action="store_true", help=argparse.SUPPRESS)  # the old default; now a no-op
    p.add_argument("--seed", type=int, default=0, help="seed of the derivative-free search and the yield draws (default 0)")
    p.add_argument("--strips", type=int, default=None, metavar="N",
                   help="stepper: number of strips n_a (default: the spec's mechanism.n_strips)")
    p.add_argument("--yield", dest="yield_source", metavar="LOT.json",
                   help="also evaluate the optimum with strips drawn from a lot (summary.json of ipmc identify-batch) "
                        "or from one identification result; adds \"yield\" to the result (manipulator, pump)")
    p.add_argument("--samples", type=int, default=200, metavar="N", help="strips drawn for --yield (default 200)")
    p.add_argument("--yield-plot", metavar="FIG.png", help="histograms of the --yield study")
    p.add_argument("--margin-sigma", type=float, default=None, metavar="K",
                   help="with --yield (pump): also optimise with every constraint tightened by K standard deviations "
                        "over the drawn strips (exact parameter sensitivities), then verify that design with the "
                        "same draws; adds \"margin_design\" to the result")
    p.add_argument("--force", action="store_true", help="overwrite existing output files")
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    from ipmc_opt import parallel

    parallel.add_arguments(p)  # where the --yield evaluations run (a LocalCluster by default)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Handler of ``ipmc design``; returns the exit status."""
    from ipmc_opt.errors import InputError, check_finite_result, check_integer
    from ipmc_opt.fileio import FIGURE, JSON_SUFFIXES, OutputPlan
    from ipmc_opt.progress import Progress

    plan = OutputPlan(getattr(args, "force", False))
    plan.add(args.out, "--out", JSON_SUFFIXES)
    plan.add(args.plot, "--plot", FIGURE)
    plan.add(args.yield_plot, "--yield-plot", FIGURE)
    plan.check(inputs=[args.spec, args.yield_source])
    if args.seed < 0:
        raise InputError(f"--seed {args.seed}: a seed must be an integer >= 0")
    if args.strips is not None:
        check_integer("--strips", args.strips, 1, 64)
    if args.plot and args.device not in ("manipulator", "pump"):
        raise InputError(f"--plot is available for the manipulator and the pump, not the {args.device}")
    spec = load_spec(args.device, args.spec)
    draws = runner = nominal = None
    if args.margin_sigma is not None and args.yield_source is None:
        raise InputError("--margin-sigma needs --yield LOT.json: the strips whose spread the margins cover")
    if args.yield_source is not None:
        from ipmc_opt import parallel

        from .yield_study import draw_basis, nominal_parameters, population_draws

        if args.device not in ("manipulator", "pump"):
            raise InputError(f"--yield is available for the manipulator and the pump, not the {args.device}")
        if args.margin_sigma is not None and args.device != "pump":
            raise InputError(f"--margin-sigma is available for the pump, not the {args.device}")
        if args.margin_sigma is not None and not (math.isfinite(args.margin_sigma) and 0 < args.margin_sigma <= 10):
            raise InputError(f"--margin-sigma {args.margin_sigma:g}: give a number of standard deviations in (0, 10]")
        draws = population_draws(args.yield_source, args.samples, seed=args.seed)  # checked before any work
        runner = parallel.runner_from_args(args, "ipmc design --yield")
        # The design is made for the lot's median strip; the draws then say how many strips it serves.
        nominal = nominal_parameters(args.yield_source)
        print(f"ipmc design: designing for the median strip of {args.yield_source} "
              f"({', '.join(f'{k} = {v:.4g}' for k, v in nominal.items())}; others: reference strip); "
              f"--yield draws from {draw_basis(args.yield_source)}")
    if args.no_derivative_free:
        print("ipmc design: --no-derivative-free is the default now and will be removed; "
              "use --compare-derivative-free to run the comparison", file=sys.stderr)
    import importlib

    _opt = importlib.import_module(".optimize", __package__)  # the module (design.optimize is the function)

    _opt.PROGRESS["derivative_free"] = bool(args.compare_derivative_free)
    try:
        with Progress(f"ipmc design {args.device}", unit="stage", quiet=getattr(args, "quiet", False)):
            record, native = design_device(args.device, spec, derivative_free=bool(args.compare_derivative_free),
                                           random_state=args.seed, strips=args.strips, params=nominal)
    finally:
        _opt.PROGRESS["derivative_free"] = False
    status, message, study = 0, "", None
    if args.device in ("manipulator", "pump"):
        result, device = native
        if result.feasible:  # the result's own converter turns NaN into null: check the numbers that matter first
            check_finite_result("design result", {"objective": result.objective.get("value"), "x": result.x},
                                cause="the device model did not evaluate at the optimum")
        text = str(result)
        if draws is not None and result.feasible:
            from .yield_study import design_yield

            study = design_yield(device, result.x, draws, scheduler=runner.scheduler, workers=runner.workers,
                                 progress=not getattr(args, "quiet", False),
                                 source=f"{args.yield_source}: {draw_basis(args.yield_source)}")
            record["yield"] = study.to_dict()
            text += "\n" + str(study)
            if args.margin_sigma is not None:
                record["margin_design"], margin_text = _margin_design(args, device, result, draws, runner)
                text += "\n" + margin_text
            if args.yield_plot:
                from .yield_study import plot_yield

                plan.write(args.yield_plot, lambda tmp: plot_yield(study).savefig(tmp, dpi=120))
        if not result.feasible:
            binding = [c for c in result.conflicting if c not in result.violated]
            message = (f"ipmc design: infeasible specification; conflicting constraints: "
                       f"{', '.join(result.conflicting)} (violated: {', '.join(result.violated) or '-'}; "
                       f"binding: {', '.join(binding) or '-'})")
            status = 1
        elif not result.converged:
            message = (f"ipmc design: IPOPT did not converge ({result.status}); the result is a feasible point, "
                       "not an optimum")
            status = 1
        elif args.plot:
            if args.device == "manipulator":
                from .micromanipulator import plot_design
            else:
                from .micropump import plot_design
            plan.write(args.plot, lambda tmp: plot_design(device, result.x, tmp))
    else:
        text = "\n".join(summary_lines(record))
        if not record["feasible"]:
            unmet = [k for k, q in record["requirements"].items() if not q["met"]]
            message = (f"ipmc design: infeasible specification; requirements not met: {', '.join(unmet) or '-'}"
                       f"{'; ' + record['message'] if record.get('message') not in (None, 'ok') else ''}")
            status = 1
    plan.write_json(args.out, record)  # strict JSON: a NaN in the record is a NumericalError (exit 1)
    plan.commit()
    print(text)
    if status:
        print(message, file=sys.stderr)
    return status


def _margin_design(args, device, result, draws, runner) -> tuple[dict, str]:
    """The yield-aware pump design of ``--margin-sigma`` and its Monte Carlo check (record section, text)."""
    import copy

    from .yield_study import design_yield, draw_basis, margin_design

    k = float(args.margin_sigma)
    m_result, margined, table = margin_design(device, result.x, args.yield_source, k, random_state=args.seed)
    rounds = table.pop("_rounds")
    section: dict = {"margin_sigma": k, "rounds": rounds, "feasible": bool(m_result.feasible),
                     "constraints": table, "method": "constraints tightened by margin_sigma standard deviations "
                     "of each constraint over the drawn strips (first order: exact parameter sensitivities and the "
                     f"draws' covariance, {draw_basis(args.yield_source)}), re-solved until they settle; "
                     "then verified by the same draws against the specification's own bounds"}
    if not m_result.feasible:
        return section, f"margin design (+{k:g} sigma): infeasible ({', '.join(m_result.conflicting)})"
    plain = copy.copy(margined)
    plain.constraint_margins = {}  # the yield counts against the specification's bounds
    study = design_yield(plain, m_result.x, draws, scheduler=runner.scheduler, workers=runner.workers,
                         progress=not getattr(args, "quiet", False),
                         source=f"{args.yield_source}: {draw_basis(args.yield_source)}")
    section.update(objective=m_result.objective,
                   variables={k_: v for k_, v in m_result.to_dict()["variables"].items()},
                   converged=bool(m_result.converged), **{"yield": study.to_dict()})
    cost = m_result.objective["value"] / result.objective["value"] - 1 if result.objective.get("value") else float("nan")
    lines = [f"margin design (+{k:g} sigma, {rounds} solve{'s' * (rounds != 1)}): flow "
             f"{m_result.objective['value'] * 6e10:.4g} uL/min ({100 * cost:+.1f} % against the nominal design)"]
    for n, row in table.items():
        if row["margin"] > 0:
            lines.append(f"  {n:<18} bound {row['bound']:.4g} tightened to {row['tightened_bound']:.4g} "
                         f"(sigma {row['sigma']:.3g})")
    lines.append(str(study))
    return section, "\n".join(lines)


@renamed_keywords(seed="random_state")
def design(spec, *, derivative_free: bool = False, random_state: int = 0, params=None):
    """Optimise the manipulator or pump of ``spec`` (a `design.specs.Spec`); returns ``(DesignResult, device)``.

    The pump result also carries ``performance["best_frequency"]``, the
    flow-maximising frequency of the optimum within its limits, and the
    flow there. ``params`` is the strip material (default: the reference
    strip). (`design.pipeline.design_device` designs any of the six devices.)
    """
    from .pipeline import _optimised

    return _optimised(spec, derivative_free, random_state, params)
