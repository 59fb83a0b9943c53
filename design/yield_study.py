"""Design yield: the fraction of strips of a lot with which an optimised design meets every specification.

``ipmc design DEVICE --yield LOT/summary.json --samples N`` draws ``N`` strip
parameter sets from the lot's population (``ipmc identify-batch``: median,
intrinsic robust spread and correlation of the free parameters, in the fit's
internal coordinates, i.e. log values for log-scaled parameters), or from one
``ipmc identify`` result (its full covariance, correlations included; a result
file written before the covariance was stored gives its standard errors only,
drawn independently, and the study's ``source`` says so), evaluates the optimised design with each draw (the
device's design-problem function, on Dask through `ipmc_opt.parallel.Runner`)
and reports the fraction meeting every constraint with a 95 % Wilson
interval, the constraints that fail most often with their margins, and a
histogram figure.

``--margin-sigma K`` (the pump) designs for yield: every constraint is
tightened by K of its standard deviations over the drawn strips, to first
order (`constraint_sigmas`: the exact derivatives of the constraints with
respect to the strip parameters and the draws' covariance), the problem is
solved again until those settle (`margin_design`), and the same Monte Carlo
draws verify the margined design against the specification's own bounds.
"""

from __future__ import annotations

import copy
import math
import os
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import numpy as np

from ipmc_opt import PARAM_NAMES, InputError, Parameters
from ipmc_opt.fileio import read_json_object

__all__ = ["population_draws", "draw_distribution", "draw_basis", "constraint_sigmas", "margin_design", "nominal_parameters", "YieldResult", "design_yield", "plot_yield"]

#: Relative constraint tolerance counted as met (the optimiser's own tolerance is ~1e-8).
_TOL = 1e-6
#: Draws per task (amortises the per-task overhead of the cluster).
_CHUNK = 16


def _is_log(name: str) -> bool:
    return Parameters.reference().entries[name].transform == "log"


def _load(source: Mapping[str, Any] | str | os.PathLike) -> Mapping[str, Any]:
    if isinstance(source, Mapping):
        return source
    return read_json_object(source, "lot summary.json or identify result file", label=f"--yield {source}")


def nominal_parameters(source: Mapping[str, Any] | str | os.PathLike) -> dict[str, float]:
    """The lot's median strip (or a result's estimates) as ``{name: value}`` [SI].

    Parameters
    ----------
    source : mapping or path
        As for `population_draws`.

    Returns
    -------
    dict
        Values of the parameters the draws vary.
    """
    data = _load(source)
    if isinstance(data.get("population"), Mapping):
        return {n: float(p["median"]) for n, p in (data["population"].get("parameters") or {}).items()
                if n in PARAM_NAMES and p.get("median") is not None}
    if isinstance(data.get("parameters"), Mapping):
        return {n: float(e["value"]) for n, e in data["parameters"].items()
                if n in PARAM_NAMES and isinstance(e, Mapping) and e.get("free")}
    raise InputError("--yield: give the summary.json of ipmc identify-batch or a result file of ipmc identify")


def draw_basis(source: Mapping[str, Any] | str | os.PathLike) -> str:
    """What `population_draws` draws from ``source``, in words (for the report).

    Parameters
    ----------
    source : mapping or path
        As for `population_draws`.

    Returns
    -------
    str
        E.g. ``"one result's estimates and full covariance (correlations
        included)"``.
    """
    data = _load(source)
    if isinstance(data.get("population"), Mapping):
        n = data["population"].get("n_converged")
        return f"the lot's population ({n} converged samples: median, intrinsic spread, correlation)"
    if isinstance(data.get("covariance"), Mapping):
        return "one result's estimates and full covariance (correlations included)"
    return ("one result's standard errors, drawn independently (the file stores no covariance: "
            "refit with this version to include the correlations)")


def population_draws(source: Mapping[str, Any] | str | os.PathLike, n: int, seed: int = 0) -> list[dict[str, float]]:
    """Strip parameter sets drawn from a lot's population or one result's uncertainty.

    Parameters
    ----------
    source : mapping or path
        ``summary.json`` of ``ipmc identify-batch`` (``population``) or a
        result file of ``ipmc identify`` (``parameters`` with ``stderr``).
    n : int
        Number of draws.
    seed : int, optional
        Seed of the draws.

    Returns
    -------
    list of dict
        ``{name: value}`` [SI] of the drawn parameters (the others stay at the
        design's values), each inside the admissible range.

    Raises
    ------
    ipmc_opt.InputError
        A file that is neither, or one without any free parameter.
    """
    source = _load(source)
    if not isinstance(n, (int, np.integer)) or n < 1:
        raise InputError(f"--samples {n!r} must be an integer >= 1")
    names, mean, cov = draw_distribution(source)
    rng = np.random.default_rng(seed)
    Z = rng.multivariate_normal(mean, cov, size=int(n), method="eigh")
    ref = Parameters.reference()
    draws = []
    for z in Z:
        d = {}
        for name, v in zip(names, z):
            x = math.exp(v) if _is_log(name) else float(v)
            e = ref.entries[name]
            lo = e.lower if not e.lower_open else e.lower + 1e-12 * max(1.0, abs(e.lower))
            hi = e.upper if not e.upper_open else e.upper - 1e-12 * max(1.0, abs(e.upper))
            d[name] = float(min(max(x, lo), hi))
        draws.append(d)
    return draws


def draw_distribution(source: Mapping[str, Any] | str | os.PathLike) -> tuple[list[str], np.ndarray, np.ndarray]:
    """The normal distribution `population_draws` samples: names, mean and covariance.

    Parameters
    ----------
    source : mapping or path
        As for `population_draws`.

    Returns
    -------
    names : list of str
        The drawn parameters.
    mean : ndarray
        Their centre in the fit's internal coordinates (log values for
        log-scaled parameters).
    cov : ndarray
        Covariance of those coordinates.

    Raises
    ------
    ipmc_opt.InputError
        A file that is neither a lot summary nor a result, or one without any
        free parameter.
    """
    source = _load(source)
    names: list[str] = []
    mean, sd = [], []
    corr = None
    cov_full = None  # a result's own covariance (internal coordinates), when it has one
    if isinstance(source.get("population"), Mapping):
        pop = source["population"].get("parameters") or {}
        for name, p in pop.items():
            if name not in PARAM_NAMES:
                continue
            spread = p.get("spread_intrinsic", p.get("spread"))
            if p.get("median") is None or spread is None or not math.isfinite(float(spread)):
                continue
            names.append(name)
            mean.append(math.log(p["median"]) if _is_log(name) else float(p["median"]))
            sd.append(float(spread))
        c = source["population"].get("correlation")
        if c and c.get("matrix") is not None:
            corr = (list(c["names"]), np.array([[0.0 if v is None else v for v in row] for row in c["matrix"]], float))
    elif isinstance(source.get("parameters"), Mapping):
        full = _result_covariance(source)
        if full is not None:
            names, mean, cov_full = full
        else:
            for name, e in source["parameters"].items():
                if name in PARAM_NAMES and isinstance(e, Mapping) and e.get("free") and e.get("stderr") is not None:
                    v, s = float(e["value"]), float(e["stderr"])
                    names.append(name)
                    mean.append(math.log(v) if _is_log(name) else v)
                    sd.append(s / v if _is_log(name) else s)
    else:
        raise InputError("--yield: give the summary.json of ipmc identify-batch or a result file of ipmc identify")
    if not names:
        raise InputError("--yield: the file has no free parameter with a spread or standard error to draw from")
    k = len(names)
    C = np.eye(k)
    if cov_full is not None:
        cov = cov_full
    elif corr is not None:
        idx = {nm: i for i, nm in enumerate(corr[0])}
        for i, a in enumerate(names):
            for j, b in enumerate(names):
                if i != j and a in idx and b in idx:
                    C[i, j] = corr[1][idx[a], idx[b]]
        # a sample correlation of few strips may be slightly indefinite: clip its eigenvalues
        w, V = np.linalg.eigh((C + C.T) / 2)
        C = (V * np.clip(w, 1e-9, None)) @ V.T
        d = np.sqrt(np.diag(C))
        C = C / np.outer(d, d)
    if cov_full is None:
        cov = np.outer(sd, sd) * C
    return names, np.array(mean, dtype=float), np.asarray(cov, dtype=float)


def _result_covariance(result: Mapping[str, Any]) -> tuple[list[str], list[float], np.ndarray] | None:
    """Names, internal estimates and covariance stored in an ``ipmc identify`` result (None: none stored).

    The ``covariance`` entry is that of the fit's internal coordinates (log
    values for log-scaled parameters); its ``scale`` must agree with the
    parameters' (a file edited by hand or from another version is refused
    rather than drawn from wrongly).
    """
    c = result.get("covariance")
    if not isinstance(c, Mapping):
        return None
    try:
        names = [str(n) for n in c["names"]]
        scale = [str(v) for v in c["scale"]]
        cov = np.array(c["matrix"], dtype=float)
    except (KeyError, TypeError, ValueError):
        raise InputError("--yield: the result's covariance is damaged (needs names, scale and matrix); "
                         "refit it or delete the covariance entry to draw from the standard errors") from None
    params = result["parameters"]
    k = len(names)
    bad = [n for n in names if n not in PARAM_NAMES or not isinstance(params.get(n), Mapping)]
    if bad or len(scale) != k or cov.shape != (k, k) or not np.all(np.isfinite(cov)):
        raise InputError(f"--yield: the result's covariance does not match its parameters "
                         f"({', '.join(bad) or 'names, scale and matrix differ in size'})")
    wrong = [n for n, sc in zip(names, scale) if sc != ("log" if _is_log(n) else "linear")]
    if wrong:
        raise InputError(f"--yield: the result's covariance has the wrong scale for {', '.join(wrong)}; "
                         f"refit with this version")
    cov = (cov + cov.T) / 2
    w, V = np.linalg.eigh(cov)
    if w.min() < -1e-9 * max(w.max(), 0.0):
        raise InputError("--yield: the result's covariance is not positive semi-definite; refit it")
    mean = [math.log(float(params[n]["value"])) if _is_log(n) else float(params[n]["value"]) for n in names]
    return names, mean, (V * np.clip(w, 0.0, None)) @ V.T


def constraint_sigmas(device: Any, x: Sequence[float], source: Mapping[str, Any] | str | os.PathLike) -> dict[str, float]:
    """Standard deviation of each constraint over the strips of ``source``, to first order.

    ``sigma_i = sqrt(J_i C J_i^T)``: ``J`` the exact derivatives of the
    constraints with respect to the drawn parameters' internal coordinates
    (``device.constraint_sensitivities``, chained by ``p`` for log-scaled
    parameters), ``C`` the covariance of `draw_distribution`.

    Parameters
    ----------
    device : object
        A device with ``constraint_sensitivities(x)`` (the pump) and
        ``p_vector`` (the strip it is designed for).
    x : sequence of float
        The design.
    source : mapping or path
        As for `population_draws`.

    Returns
    -------
    dict
        ``{constraint name: sigma}`` in the constraint's unit.
    """
    if not hasattr(device, "constraint_sensitivities"):
        raise InputError(f"--margin-sigma needs the constraints' parameter sensitivities, which the "
                         f"{type(device).__name__} does not provide; it is available for the pump")
    names, _, cov = draw_distribution(source)
    J = np.asarray(device.constraint_sensitivities(np.asarray(x, dtype=float)), dtype=float)
    p = np.asarray(device.p_vector, dtype=float)
    cols = [PARAM_NAMES.index(n) for n in names]
    chain = np.array([p[j] if _is_log(n) else 1.0 for n, j in zip(names, cols)])  # d p / d z
    Jz = J[:, cols] * chain
    var = np.einsum("ij,jk,ik->i", Jz, cov, Jz)
    constraints = device.design_problem().constraints
    return {c.name: float(math.sqrt(max(v, 0.0))) for c, v in zip(constraints, var)}


def margin_design(device: Any, x: Sequence[float], source: Mapping[str, Any] | str | os.PathLike, k: float, *,
                  random_state: int = 0, rounds: int = 3, rtol: float = 0.02) -> tuple[Any, Any, dict[str, dict[str, float]]]:
    """Optimise ``device`` with every constraint tightened by ``k`` of its standard deviations over the lot.

    The standard deviations come from `constraint_sigmas` at the design; as
    they change with the design, the tightened problem is solved again at
    the new optimum until they move by less than ``rtol`` (at most ``rounds``
    solves). Verify the result with `design_yield` on a copy whose margins
    are empty (the specification's own bounds).

    Parameters
    ----------
    device : object
        The designed device (the pump), designed for the lot's median strip;
        not modified.
    x : sequence of float
        Its nominal optimum (where the first standard deviations are taken).
    source : mapping or path
        As for `population_draws`.
    k : float
        Margin in standard deviations (> 0).
    random_state : int, optional
        Seed of the optimiser's restarts.
    rounds : int, optional
        Largest number of tightened solves.
    rtol : float, optional
        Relative change of the standard deviations that ends the rounds.

    Returns
    -------
    result : design.optimize.DesignResult
        The tightened problem's optimum.
    margined : object
        A copy of ``device`` carrying the margins (``constraint_margins``).
    table : dict
        ``{constraint: {"sigma", "margin", "bound", "tightened_bound"}}``:
        ``sigma`` at the result, ``margin`` the one it was solved with
        (``k`` sigma at the previous design, within ``rtol`` of ``k`` times
        the final sigma when the rounds settled), plus the number of solves
        under the key ``"_rounds"``.
    """
    if not (isinstance(k, (int, float)) and math.isfinite(k) and k > 0):
        raise InputError(f"--margin-sigma {k!r} must be a number > 0 (standard deviations)")
    margined = copy.copy(device)
    margined.constraint_margins = {}
    bounds = {c.name: (c.kind, float(c.bound)) for c in margined.design_problem().constraints}
    sig = constraint_sigmas(margined, x, source)
    result, used = None, 0
    for used in range(1, int(rounds) + 1):
        margined.constraint_margins = {n: float(k) * v for n, v in sig.items()}
        result = margined.optimize(random_state=random_state)
        if not result.feasible:
            break
        new = constraint_sigmas(margined, result.x, source)
        change = max((abs(new[n] - sig[n]) / sig[n] for n in sig if sig[n] > 0), default=0.0)
        sig = new
        if change < rtol:
            break
    table: dict[str, Any] = {}
    for n, (kind, b) in bounds.items():
        m = float(margined.constraint_margins.get(n, 0.0))
        table[n] = {"sigma": sig[n], "margin": m, "bound": b, "tightened_bound": b + m if kind == "min" else b - m}
    table["_rounds"] = used
    return result, margined, table


def _evaluate_chunk(draws: list[dict[str, float]], shared: tuple) -> list[tuple[float, list[float]]]:
    """Objective and constraint values of the design for each draw (a task)."""
    device, x = shared
    out = []
    for d in draws:
        dev = copy.copy(device)
        dev.params = device.params.replace(**d)
        try:
            obj, g = dev.design_problem().evaluate(np.asarray(x, dtype=float))
        except (ArithmeticError, ValueError, RuntimeError):
            obj, g = float("nan"), np.full(len(device.design_problem().constraints), np.nan)
        out.append((float(obj), [float(v) for v in g]))
    return out


@dataclass
class YieldResult:
    """Outcome of `design_yield`.

    Attributes
    ----------
    n : int
        Draws evaluated.
    n_ok : int
        Draws meeting every constraint.
    fraction : float
        ``n_ok / n``.
    ci95 : (float, float)
        95 % Wilson interval of the fraction.
    constraints : list of dict
        Per constraint: ``name, unit, kind, bound, fail_fraction, margin_p05,
        margin_median`` (margins relative to the bound, >= 0 met), worst first.
    objective : dict
        ``name, unit, median, p05, p95`` over the draws.
    values : dict
        Raw ``objective`` and per-constraint ``margins`` (lists, for the figure).
    source : str
        Where the draws came from.
    """

    n: int
    n_ok: int
    fraction: float
    ci95: tuple[float, float]
    constraints: list[dict[str, Any]]
    objective: dict[str, Any]
    values: dict[str, Any]
    source: str

    def to_dict(self) -> dict[str, Any]:
        """JSON-able summary (without the raw values)."""
        return {"samples": self.n, "meeting_all": self.n_ok, "fraction": self.fraction, "ci95": list(self.ci95),
                "constraints": self.constraints, "objective": self.objective, "source": self.source,
                "method": "draws in the fit's internal coordinates (log values for log-scaled parameters) from the "
                          "population's median, intrinsic robust spread and correlation (or a result's estimates "
                          "and covariance); a draw meets a constraint when its margin relative to the bound is >= "
                          f"-{_TOL:g}; 95 % Wilson interval"}

    def __str__(self) -> str:
        lines = [f"yield: {self.n_ok} of {self.n} drawn strips meet every specification: {100 * self.fraction:.1f} % "
                 f"(95 % interval {100 * self.ci95[0]:.1f} - {100 * self.ci95[1]:.1f} %)"]
        for c in self.constraints[:3]:
            lines.append(f"  {c['name']:<18} fails in {100 * c['fail_fraction']:5.1f} %; margin 5th percentile "
                         f"{100 * c['margin_p05']:+.2f} % of the bound")
        return "\n".join(lines)


def _wilson(k: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    p = k / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, centre - half), min(1.0, centre + half)


def design_yield(device: Any, x: Sequence[float], draws: Sequence[Mapping[str, float]], *, scheduler: str | None = "none",
                 workers: int | None = None, progress: bool = False, source: str = "") -> YieldResult:
    """Evaluate the design ``x`` of ``device`` with every drawn strip.

    Parameters
    ----------
    device : object
        A designed device with ``params``, ``design_problem()`` (and the state
        its optimisation left, e.g. the chosen thickness); sent once to each
        worker.
    x : sequence of float
        The optimised design variables.
    draws : sequence of mapping
        Parameter sets from `population_draws`.
    scheduler, workers, progress
        See `ipmc_opt.parallel.Runner` (default: serial).
    source : str, optional
        Description of the draws for the report.

    Returns
    -------
    YieldResult
    """
    from ipmc_opt.parallel import Runner

    problem = device.design_problem()
    specs = problem.constraints
    chunks = [list(draws[i:i + _CHUNK]) for i in range(0, len(draws), _CHUNK)]
    results: list[list | None] = [None] * len(chunks)
    with Runner(scheduler=scheduler, workers=workers, label="ipmc design --yield", progress=progress) as run:
        shared = run.share((device, [float(v) for v in x]))
        for out in run.map(_evaluate_chunk, chunks, shared, names=[f"draws {i * _CHUNK + 1}-{i * _CHUNK + len(c)}"
                                                                    for i, c in enumerate(chunks)]):
            if not out.ok:
                raise out.error
            results[out.index] = out.value
    flat = [r for chunk in results for r in chunk]
    obj = np.array([r[0] for r in flat])
    G = np.array([r[1] for r in flat])
    sgn = np.array([1.0 if c.kind == "min" else -1.0 for c in specs])
    bound = np.array([c.bound for c in specs])
    scale = np.where(bound != 0, np.abs(bound), 1.0)
    margins = sgn * (G - bound) / scale
    margins = np.where(np.isfinite(margins), margins, -np.inf)  # a failed evaluation meets nothing
    met = margins >= -_TOL
    ok = met.all(axis=1)
    n = len(flat)
    rows = []
    for j, c in enumerate(specs):
        m = margins[:, j]
        rows.append({"name": c.name, "unit": c.unit, "kind": c.kind, "bound": float(c.bound),
                     "fail_fraction": float(np.mean(~met[:, j])),
                     "margin_p05": float(np.percentile(m[np.isfinite(m)], 5)) if np.isfinite(m).any() else None,
                     "margin_median": float(np.median(m[np.isfinite(m)])) if np.isfinite(m).any() else None})
    rows.sort(key=lambda r: (-r["fail_fraction"], r["margin_p05"] if r["margin_p05"] is not None else -np.inf))
    fin = obj[np.isfinite(obj)]
    objective = {"name": problem.objective_name, "unit": problem.objective_unit,
                 "median": float(np.median(fin)) if fin.size else None,
                 "p05": float(np.percentile(fin, 5)) if fin.size else None,
                 "p95": float(np.percentile(fin, 95)) if fin.size else None}
    k = int(ok.sum())
    return YieldResult(n, k, k / n, _wilson(k, n), rows, objective,
                       {"objective": obj.tolist(), "margins": {c.name: margins[:, j].tolist() for j, c in enumerate(specs)}},
                       source)


def plot_yield(result: YieldResult):
    """Histograms of the objective and of the margins of the three most critical constraints.

    Parameters
    ----------
    result : YieldResult
        A finished yield study.

    Returns
    -------
    matplotlib.figure.Figure
    """
    from matplotlib.figure import Figure

    crit = result.constraints[:3]
    fig = Figure(figsize=(4.2 * (1 + len(crit)), 3.2), layout="constrained")
    axes = fig.subplots(1, 1 + len(crit), squeeze=False)[0]
    obj = np.array(result.values["objective"])
    axes[0].hist(obj[np.isfinite(obj)], bins=30, color="C0")
    axes[0].set_xlabel(f"{result.objective['name']} [{result.objective['unit']}]")
    axes[0].set_ylabel("drawn strips")
    for ax, c in zip(axes[1:], crit):
        m = np.array(result.values["margins"][c["name"]])
        ax.hist(100 * m[np.isfinite(m)], bins=30, color="C1")
        ax.axvline(0.0, color="C3", lw=1.2)
        ax.set_xlabel(f"{c['name']} margin [% of bound]")
        ax.set_title(f"fails in {100 * c['fail_fraction']:.1f} %", fontsize=9)
    fig.suptitle(f"yield {100 * result.fraction:.1f} % (95 % interval {100 * result.ci95[0]:.1f}-{100 * result.ci95[1]:.1f} %) "
                 f"of {result.n} drawn strips", fontsize=10)
    return fig
