"""``ipmc report``: a self-contained HTML report of an identification.

``ipmc report RESULT.json DATA... --out report.html [--validate HELD_OUT...]``
reads the result file of ``ipmc identify`` and the files it was fitted to,
re-evaluates the weighted residual and its exact Jacobian at the result, and
writes one HTML file that reads offline (figures embedded as base64 PNG, no
scripts, no external style sheets): the solver summary, the parameter table
with standard errors and 95 % intervals, data against model per file with
residuals, the correlation heat map, the parameter combinations the data
determine worst (identifiability), and the prediction of held-out files.

The page is rendered by a jinja2 template (``identification/templates/
report.html``) with autoescaping, so file names and warnings cannot break the
markup. The output is checked before any work and written atomically; bad
input exits 2 with nothing written.
"""

from __future__ import annotations

import argparse
import base64
import datetime as _dt
import io
import math
import tempfile
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from ipmc_opt import PARAM_NAMES, InputError, Parameters
from ipmc_opt.parameters import ALL_PARAM_NAMES
from ipmc_opt.fileio import OutputPlan, read_json_object

__all__ = ["register", "report_main", "report_context", "render_report", "SECTIONS"]

#: Section ids of the page, in order (the tests look for each).
SECTIONS = ("summary", "parameters", "fit", "correlation", "identifiability", "validation")
#: How many of the weakest parameter directions the identifiability section lists.
N_WEAKEST = 3
_TEMPLATE_DIR = Path(__file__).with_name("templates")


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``report`` subcommand to the ``ipmc`` parser.

    Parameters
    ----------
    subparsers : argparse._SubParsersAction
        The ``ipmc`` subcommand collection.
    """
    p = subparsers.add_parser(
        "report", help="self-contained HTML report of an identification result",
        description="Write one HTML file (readable offline, figures embedded) with the solver summary, the parameter "
                    "table with intervals, data against model per file, the correlation heat map, the identifiability "
                    "analysis and, with --validate, the prediction of held-out files. DATA are the files the result "
                    "was fitted to. Exit status: 0 ok, 1 non-finite residual, 2 bad input.")
    p.add_argument("result", metavar="RESULT.json", help="result file of ipmc identify")
    p.add_argument("data", nargs="+", metavar="DATA", help="the measured files the result was fitted to")
    p.add_argument("--out", required=True, metavar="REPORT.html", help="HTML file to write")
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    p.add_argument("--validate", nargs="+", default=[], metavar="HELD_OUT", help="held-out files to predict")
    p.add_argument("--n-segments", type=int, default=None, metavar="N",
                   help="model segments (default: the value in the result file, else 10)")
    p.add_argument("--force", action="store_true", help="overwrite an existing report")
    p.set_defaults(func=report_main)


def _read_result(path: str | Path) -> dict[str, Any]:
    data = read_json_object(path, "result file of ipmc identify")
    if not isinstance(data.get("parameters"), dict):
        raise InputError(f"{path}: not an ipmc identify result file (no 'parameters' table)")
    missing = [n for n in PARAM_NAMES if n not in data["parameters"] or not isinstance(data["parameters"][n], dict)]
    if missing:
        raise InputError(f"{path}: the parameter table lacks {', '.join(missing)}; give the result file of ipmc identify")
    return data


def _png(fig) -> str:
    """A matplotlib figure as a base64 PNG data URI (the page then needs no side files)."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def _fit_figure(experiment, prediction: dict[str, np.ndarray], title: str) -> str:
    """Data versus model with residuals for one file (drawn by `identification.report.plot_fit`)."""
    from .report import plot_fit

    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "fit.png"
        plot_fit([experiment], [prediction], path, title=title)
        return "data:image/png;base64," + base64.b64encode(path.read_bytes()).decode("ascii")


def _correlation_figure(corr: np.ndarray, names: Sequence[str]) -> str:
    from matplotlib.figure import Figure

    k = len(names)
    fig = Figure(figsize=(2.2 + 0.6 * k, 1.6 + 0.52 * k))
    ax = fig.subplots()
    image = ax.imshow(np.nan_to_num(corr, nan=0.0), cmap="RdBu_r", vmin=-1, vmax=1)
    ax.set_xticks(range(k), names, rotation=60, ha="right", fontsize=8)
    ax.set_yticks(range(k), names, fontsize=8)
    for i in range(k):
        for j in range(k):
            if np.isfinite(corr[i, j]):
                ax.text(j, i, f"{corr[i, j]:.2f}", ha="center", va="center", fontsize=6,
                        color="white" if abs(corr[i, j]) > 0.6 else "black")
    fig.colorbar(image, ax=ax, shrink=0.8, label="correlation")
    ax.set_title("correlation of the fitted (internal) coordinates", fontsize=9)
    fig.tight_layout()
    return _png(fig)


def _fmt(value: float | None, digits: int = 5) -> str:
    if value is None or not math.isfinite(value):
        return "—"
    return f"{value:.{digits}g}"


def report_context(result_path: str | Path, data_paths: Sequence[str | Path], validate_paths: Sequence[str | Path] = (),
                   n_segments: int | None = None) -> dict[str, Any]:
    """Everything the report template shows, computed from the result and the data.

    Parameters
    ----------
    result_path : str or path-like
        Result file of ``ipmc identify``.
    data_paths : sequence of path-like
        Files the result was fitted to.
    validate_paths : sequence of path-like, optional
        Held-out files to predict.
    n_segments : int, optional
        Model segments (default: the result's ``solver.n_segments``, else 10).

    Returns
    -------
    dict
        Template context: ``summary``, ``parameters`` (rows), ``fit`` (per
        file: NRMSE rows and a figure), ``correlation`` (figure, strong pairs),
        ``identifiability`` (condition number, weakest directions),
        ``validation`` (per file rows and figure, possibly empty), ``notes``.

    Raises
    ------
    ipmc_opt.InputError
        Unreadable or inconsistent inputs.
    """
    from .data import read_experiment
    from .fit import predict
    from .least_squares import correlation, covariance_from_jacobian, identifiability
    from .residuals import ResidualProblem, estimate_noise_sigma

    result = _read_result(result_path)
    solver = result.get("solver", {}) if isinstance(result.get("solver"), dict) else {}
    if n_segments is None:
        n_segments = int(solver.get("n_segments", 10) or 10)
    if n_segments < 1:
        raise InputError(f"--n-segments {n_segments} must be at least 1")
    params = Parameters.from_dict(result)
    # gamma_s (the sensing coupling) only in result files that have it
    listed = [n for n in ALL_PARAM_NAMES if isinstance(result["parameters"].get(n), dict)]
    free = [n for n in listed if result["parameters"][n].get("free")]
    from ipmc_opt.progress import report_step

    experiments = [read_experiment(p) for p in data_paths]
    held_out = [read_experiment(p) for p in validate_paths]
    report_step(f"read {len(experiments)} fitted and {len(held_out)} held-out files")
    notes: list[str] = []

    # The residual, its Jacobian and the covariance at the result, from the data (the result file
    # stores intervals but not the correlation), weighted as the fit's final solve was
    # (solver.noise_sigma); an older result file without them: re-estimated from the data.
    problem = ResidualProblem(experiments, params, free, n_segments=n_segments, sigma=_stored_sigma(solver, experiments, notes))
    corr = np.zeros((0, 0))
    ident = None
    if free:
        r, J = problem.residual_and_jacobian(problem.x0())
        if not (np.all(np.isfinite(r)) and np.all(np.isfinite(J))):
            raise FloatingPointError("the residual or its Jacobian at the result is not finite; "
                                     "check that DATA are the files the result was fitted to")
        cost = 0.5 * float(r @ r)
        cov = covariance_from_jacobian(J, cost, problem.n_data)
        corr = correlation(cov)
        # The SVD of the column-scaled Jacobian equals that of the column-scaled R of J = QR,
        # which is n x n: no m x m factor of the m-row Jacobian is ever formed.
        R = np.linalg.qr(J, mode="r")
        ident = identifiability(R, list(problem.coordinates.names), rtol=np.inf)
        recomputed = np.sqrt(np.diag(cov))
        stored_cost = solver.get("cost")
        if isinstance(stored_cost, (int, float)) and math.isfinite(stored_cost) and stored_cost > 0:
            if abs(cost - stored_cost) > 0.05 * stored_cost:
                notes.append(f"the cost at the result on these files is {cost:.6g}, the result file says {stored_cost:.6g}: "
                             "DATA may not be the files of the fit (or the fit used --sigma)")
        report_step("residual, Jacobian, covariance and identifiability at the result")
    else:
        recomputed = np.zeros(0)
        notes.append("no parameter was fitted: there is no covariance to show")

    rows = []
    for n in listed:
        e = result["parameters"][n]
        value = float(e["value"])
        stderr = e.get("stderr")
        ci = e.get("ci95")
        rel = 100 * stderr / abs(value) if (stderr is not None and value) else None
        rows.append({"name": n, "value": _fmt(value, 6), "unit": e.get("unit", params.entries[n].unit),
                     "stderr": _fmt(stderr, 3), "rel": _fmt(rel, 3),
                     "ci": f"[{_fmt(ci[0])}, {_fmt(ci[1])}]" if ci else "—",
                     "free": bool(e.get("free")), "description": params.entries[n].description})

    predictions = predict(params, experiments, n_segments=n_segments)
    report_step(f"model predictions of the {len(experiments)} fitted files")
    stored_fit = result.get("fit", {}) if isinstance(result.get("fit"), dict) else {}
    fit_blocks = [_file_block(e, pr, b.sigma, f"{e.name}: data and model")
                  for e, pr, b in zip(experiments, predictions, problem.blocks)]
    missing = [f for f in stored_fit if f not in {e.name for e in experiments}]
    if missing:
        notes.append(f"the result was fitted to files not given here: {', '.join(missing)}")

    strong = []
    names = list(problem.coordinates.names)
    for i in range(len(names)):
        for j in range(i + 1, len(names)):
            if np.isfinite(corr[i, j]) and abs(corr[i, j]) >= 0.9:
                strong.append({"pair": f"{names[i]} ~ {names[j]}", "r": f"{corr[i, j]:+.3f}"})
    ident_ctx = None
    if ident is not None:
        s = ident.singular_values
        weakest = [{"relative": f"{c.singular_value:.3g}",
                    "terms": " ".join(f"{c.coefficients[k]:+.3f}·{k}" for k in c.names)} for c in ident.combinations[:N_WEAKEST]]
        ident_ctx = {"condition": _fmt(ident.condition_number, 4), "weakest": weakest,
                     "singular": ", ".join(f"{v:.3g}" for v in (s / s[0] if s.size and s[0] > 0 else s))}

    validation = []
    if held_out:
        for e, pr in zip(held_out, predict(params, held_out, n_segments=n_segments)):
            sigma = {c: estimate_noise_sigma(e.channels[c]) for c in pr}
            validation.append(_file_block(e, pr, sigma, f"{e.name} (held out): data and prediction"))

    return {
        "title": f"IPMC identification report: {Path(result_path).name}",
        "generated": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "summary": {"status": solver.get("status", "?"), "solver": solver.get("name", "?"),
                    "iterations": solver.get("iterations", "?"), "seconds": _fmt(solver.get("seconds"), 3),
                    "cost": _fmt(solver.get("cost"), 6), "n_data": solver.get("n_data", problem.n_data),
                    "n_segments": n_segments, "free": ", ".join(free) or "none",
                    "files": [e.name for e in experiments], "warnings": [str(w) for w in result.get("warnings", [])]},
        "parameters": rows,
        "stderr_check": _stderr_check(result, problem, recomputed),
        "fit": fit_blocks,
        "correlation": {"figure": _correlation_figure(corr, names) if names else None, "strong": strong},
        "identifiability": ident_ctx,
        "validation": validation,
        "notes": notes,
    }


def _file_block(experiment, prediction: dict[str, np.ndarray], sigma: dict[str, float], title: str) -> dict[str, Any]:
    """One file's rows (NRMSE, and residual RMS over the noise sigma: about 1 at the noise floor) and figure."""
    from .residuals import nrmse

    rows = []
    for c, model in prediction.items():
        data = experiment.channels[c]
        rms = float(np.sqrt(np.mean((model - data) ** 2)))
        rows.append({"channel": c, "nrmse": f"{100 * nrmse(model, data):.3f} %",
                     "floor": f"{rms / sigma[c]:.2f}" if sigma.get(c) else "—"})
    return {"name": experiment.name, "description": str(experiment), "rows": rows,
            "figure": _fit_figure(experiment, prediction, title)}


def _stored_sigma(solver: dict, experiments: Sequence, notes: list[str]) -> list | None:
    """Per-experiment noise sigma of the fit (``solver.noise_sigma``, keyed by file name), or None."""
    stored = solver.get("noise_sigma")
    if not isinstance(stored, dict) or not stored:
        notes.append("the result file does not record the fit's noise weights; they are re-estimated from the data")
        return None
    keys = list(stored)
    sigma = []
    for i, e in enumerate(experiments):
        entry = stored.get(e.name, stored[keys[i]] if i < len(keys) and len(keys) == len(experiments) else None)
        ok = isinstance(entry, dict) and all(isinstance(entry.get(c), (int, float)) and entry[c] > 0 for c in e.channels)
        sigma.append({c: float(entry[c]) for c in e.channels} if ok else None)
    return sigma


def _stderr_check(result: dict, problem, recomputed: np.ndarray) -> str | None:
    """Largest relative difference between the stored and the recomputed standard errors."""
    worst = None
    for i, (n, log) in enumerate(zip(problem.coordinates.names, problem.coordinates.log)):
        stored = result["parameters"][n].get("stderr")
        if stored is None or not np.isfinite(recomputed[i]):
            continue
        value = float(result["parameters"][n]["value"])
        mine = abs(value) * recomputed[i] if log else recomputed[i]
        d = abs(mine - stored) / max(abs(stored), 1e-300)
        worst = d if worst is None else max(worst, d)
    return None if worst is None else f"{100 * worst:.2g} %"


def render_report(context: dict[str, Any]) -> str:
    """The HTML page of `report_context` (jinja2 template, autoescaped).

    Parameters
    ----------
    context : dict
        Output of `report_context`.

    Returns
    -------
    str
        The complete, self-contained HTML document.
    """
    import jinja2

    env = jinja2.Environment(loader=jinja2.FileSystemLoader(str(_TEMPLATE_DIR)),
                             autoescape=jinja2.select_autoescape(["html"]), undefined=jinja2.StrictUndefined,
                             trim_blocks=True, lstrip_blocks=True)
    return env.get_template("report.html").render(sections=SECTIONS, **context)


def _plan(args: argparse.Namespace) -> OutputPlan:
    if Path(args.out).suffix.lower() not in (".html", ".htm"):
        raise InputError(f"--out {args.out}: the report is HTML; give a name ending in .html")
    plan = OutputPlan(args.force)
    plan.add(args.out, "--out", (".html", ".htm"))
    plan.check(inputs=[args.result, *args.data, *(args.validate or [])])
    return plan


def report_main(args: argparse.Namespace) -> int:
    """Handler of ``ipmc report``; returns the exit status.

    Parameters
    ----------
    args : argparse.Namespace
        Parsed arguments of the ``report`` subcommand.

    Returns
    -------
    int
        0 when the report was written, 1 when the residual at the result is not finite.
    """
    import sys

    from ipmc_opt.progress import Progress

    plan = _plan(args)
    try:
        with Progress("ipmc report", unit="stage", quiet=getattr(args, "quiet", False)):
            context = report_context(args.result, args.data, args.validate, args.n_segments)
    except FloatingPointError as exc:
        print(f"ipmc report: {exc} (nothing written)", file=sys.stderr)
        return 1
    html = render_report(context)
    plan.write_text(args.out, html)
    plan.commit()
    figures = len(context["fit"]) + len(context["validation"]) + (context["correlation"]["figure"] is not None)
    print(f"wrote {args.out} ({len(html) / 1e3:.0f} kB, {figures} figures; {len(context['parameters'])} parameters, "
          f"{len(context['fit'])} fitted and {len(context['validation'])} held-out files)")
    return 0
