"""Batch identification of a lot of strips: one fit per sample, on Dask, resumable.

``ipmc identify-batch DATA... --group-by sample --out LOT/`` groups the files
by a metadata key (``# sample: strip-17``; a file without the key is its own
sample, named after its file stem), fits each group as one task
(`ipmc_opt.parallel.Runner`), writes each sample's result file as soon as it
finishes and at the end ``LOT/summary.json`` and ``LOT/summary.csv``::

    {"samples": [{"sample", "status": "converged" | "not_converged" | "error",
                  "message", "outlier": bool, "outlier_reasons": [...],
                  "parameters": {name: {"value", "stderr", "unit", "ci95", "z"}},
                  "nrmse": max over files and channels, "files": [...], "result": file}],
     "population": {"n_samples", "n_converged", "n_outliers",
                    "parameters": {name: {"median", "spread", "scale", ...}},
                    "correlation": {"names": [...], "matrix": [[...]]}, ...},
     "options": {...}, "batch_hash": "..."}

Resume: each sample's result file stores a hash of its data files' bytes and
of the fit options (``batch.hash``); a rerun skips the samples whose file
matches, so an interrupted batch (Ctrl-C, a lost worker, a killed scheduler)
continues where it stopped. Seeds are derived from the sample name, so a
sample gives the same result serially, on any cluster and in any order.

Outliers: a sample is flagged when, on any parameter free in it, its robust
z-score ``(x - median) / sqrt(spread^2 + stderr^2)`` exceeds `Z_OUTLIER`
(3.5) in the fit's internal coordinate (log value for log-scaled
parameters); the estimate's own standard error in the denominator keeps a
poorly determined parameter from flagging a good strip. Median and spread are
those of the strips that look like the population (within 7 x 1.4826 MAD of
the median, then iterated to within 3.5 spreads): the MAD alone is too noisy
a scale for a dozen strips. It is also flagged
when its worst NRMSE is far above the lot's (robust z of the log NRMSE above
3.5 and more than twice the median).
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import math
import os
import re
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from ipmc_opt import PARAM_NAMES, InputError, Parameters
from ipmc_opt.api import deprecated_attribute, renamed_keywords
from ipmc_opt.errors import one_line as _one_line
from ipmc_opt.fileio import read_json_object

__all__ = [
    "BatchOptions",
    "SampleTask",
    "BatchResult",
    "Z_OUTLIER",
    "group_files",
    "plan_batch",
    "fit_sample",
    "population_summary",
    "run_batch",
    "plot_population",
]

#: Robust z-score above which a sample is flagged as an outlier.
Z_OUTLIER = 3.5
#: Consistency factor of the median absolute deviation for a normal population.
_MAD_TO_SD = 1.4826
#: A sample's worst NRMSE must also exceed this multiple of the lot's median to be flagged.
_NRMSE_RATIO = 2.0
#: Smallest robust spread of the log NRMSE used for its z-score.
_NRMSE_SPREAD_FLOOR = 0.1
#: Version of the batch layout stored in the hash (a change invalidates old results).
_LAYOUT = 1
SUMMARY_JSON = "summary.json"
SUMMARY_CSV = "summary.csv"


@dataclass(frozen=True)
class BatchOptions:
    """Fit options shared by every sample of a batch (all small and picklable).

    The old keyword names ``solver=`` and ``max_iterations=`` still work,
    with a DeprecationWarning (`ipmc_opt.api.renamed_keywords`); result files
    written under those names still resume (see `hash_dict`).

    Attributes
    ----------
    free : tuple of str or None
        Parameters to fit (None: all not fixed).
    fixed : dict
        ``{name: value}`` held fixed [SI].
    start : dict
        Start values ``{name: value}`` of all 13 parameters [SI].
    method, n_segments, max_iter, multistart, tol
        As in `identification.IPMCIdentifier`.
    sigma : dict or None
        Noise sigma per channel [SI] (None: estimated per record).
    seed : int
        Base seed; each sample adds a number derived from its name.
    """

    free: tuple[str, ...] | None = None
    fixed: dict[str, float] = field(default_factory=dict)
    start: dict[str, float] = field(default_factory=lambda: {n: float(Parameters.reference()[n]) for n in PARAM_NAMES})
    method: str = "lm"
    n_segments: int = 10
    max_iter: int = 60
    multistart: int = 1
    tol: float = 1e-8
    sigma: dict[str, float] | None = None
    seed: int = 0

    @property
    def solver(self) -> str:
        """Deprecated name of `method`."""
        deprecated_attribute("BatchOptions", "solver", "method")
        return self.method

    @property
    def max_iterations(self) -> int:
        """Deprecated name of `max_iter`."""
        deprecated_attribute("BatchOptions", "max_iterations", "max_iter")
        return self.max_iter

    def to_dict(self) -> dict[str, Any]:
        """JSON-able form (stored in every result file and in the summary)."""
        d = asdict(self)
        d["free"] = None if self.free is None else list(self.free)
        return d

    def hash_dict(self) -> dict[str, Any]:
        """`to_dict` under the key names of batch layout 1, the form the resume hash covers.

        Layout 1 called ``method`` and ``max_iter`` ``solver`` and
        ``max_iterations``; hashing the options under those names keeps the
        hash of unchanged options unchanged, so a lot fitted before the rename
        resumes instead of being refitted (or refused without ``--force``).
        """
        d = self.to_dict()
        return {_LAYOUT1_NAMES.get(k, k): v for k, v in d.items()}


#: Field name -> its name in batch layout 1 (before the project-wide vocabulary).
_LAYOUT1_NAMES = {"method": "solver", "max_iter": "max_iterations"}
BatchOptions.__init__ = renamed_keywords(solver="method", max_iterations="max_iter")(BatchOptions.__init__)


@dataclass(frozen=True)
class SampleTask:
    """One sample of a batch: what a worker needs (paths, not data).

    Attributes
    ----------
    sample : str
        Sample name (metadata value or file stem).
    files : tuple of str
        Its data files (absolute paths, readable on the workers).
    result_name : str
        File name of its result in the output folder.
    hash : str
        SHA-256 of the files' bytes and the options.
    seed : int
        Its random seed (multi-start).
    """

    sample: str
    files: tuple[str, ...]
    result_name: str
    hash: str
    seed: int


# ---------------------------------------------------------------------------------
# Grouping and hashing (in the client, before any work)
# ---------------------------------------------------------------------------------
def _metadata_value(path: Path, key: str) -> str | None:
    """Value of ``# key: value`` in a file's header, None when absent or unreadable.

    CSV headers are scanned without reading the numbers; HDF5 / MAT files are
    opened with the data readers. A file that cannot be read here is grouped by
    its stem and the worker reports the reason.
    """
    if path.suffix.lower() == ".csv":
        try:
            with open(path, encoding="utf-8-sig", errors="replace") as fh:
                for line in fh:
                    s = line.strip()
                    if not s:
                        continue
                    if not s.startswith("#"):
                        return None
                    k, sep, v = s[1:].strip().partition(":")
                    if sep and k.strip() == key:
                        return v.strip() or None
        except OSError:
            return None
        return None
    try:
        from .data import read_experiment

        value = read_experiment(path).metadata.get(key)
    except (InputError, OSError, ValueError):
        return None
    return None if value in (None, "") else str(value)


def group_files(paths: Sequence[str | os.PathLike], key: str = "sample") -> dict[str, list[str]]:
    """Group data files by a metadata key, falling back to the file stem.

    Parameters
    ----------
    paths : sequence of path-like
        Data files.
    key : str, optional
        Metadata key (default ``sample``).

    Returns
    -------
    dict
        ``{sample: [absolute paths]}`` in order of first appearance.

    Raises
    ------
    ipmc_opt.InputError
        A file that does not exist, or one given twice.
    """
    groups: dict[str, list[str]] = {}
    seen: set[str] = set()
    for p in paths:
        path = Path(p)
        if not path.is_file():
            raise InputError(f"{p}: data file does not exist" if not path.exists() else f"{p}: is not a file")
        full = str(path.resolve())
        if full in seen:
            raise InputError(f"{p}: given twice; give each data file once")
        seen.add(full)
        name = _metadata_value(path, key) or path.stem
        groups.setdefault(name, []).append(full)
    return groups


def _safe_name(sample: str) -> str:
    name = re.sub(r"[^A-Za-z0-9._-]+", "_", sample).strip("._") or "sample"
    return name[:100]


def _sample_seed(sample: str, base: int) -> int:
    return (int(hashlib.sha256(sample.encode("utf-8")).hexdigest()[:8], 16) + int(base)) % (2 ** 32)


def _hash(files: Sequence[str], options: BatchOptions, sample: str) -> str:
    h = hashlib.sha256()
    h.update(json.dumps({"layout": _LAYOUT, "sample": sample, "options": options.hash_dict()}, sort_keys=True).encode())
    for f in files:
        h.update(b"\0file\0")
        with open(f, "rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                h.update(chunk)
    return h.hexdigest()


def plan_batch(paths: Sequence[str | os.PathLike], options: BatchOptions, group_by: str = "sample") -> list[SampleTask]:
    """Group the files and describe one task per sample (names, hashes, seeds).

    Parameters
    ----------
    paths : sequence of path-like
        Data files.
    options : BatchOptions
        Fit options.
    group_by : str, optional
        Metadata key of the sample name.

    Returns
    -------
    list of SampleTask
    """
    groups = group_files(paths, group_by)
    tasks, used = [], set()
    for sample, files in groups.items():
        name = _safe_name(sample)
        if name.lower() in used or name.lower() in (SUMMARY_JSON[:-5], SUMMARY_CSV[:-4]):
            name = f"{name}-{hashlib.sha256(sample.encode()).hexdigest()[:8]}"
        used.add(name.lower())
        tasks.append(SampleTask(sample, tuple(files), f"{name}.json", _hash(files, options, sample),
                                _sample_seed(sample, options.seed)))
    return tasks


# ---------------------------------------------------------------------------------
# The task (runs on a worker)
# ---------------------------------------------------------------------------------
def fit_sample(task: SampleTask, options: BatchOptions) -> dict[str, Any]:
    """Fit one sample; never raises for a bad file or a failed fit.

    Reads the sample's files on the worker (the CasADi graphs are built and
    cached there, see `identification.residuals`), fits with
    `identification.IPMCIdentifier` and returns a small record.

    Parameters
    ----------
    task : SampleTask
        The sample.
    options : BatchOptions
        Fit options.

    Returns
    -------
    dict
        ``{"status", "message", "seconds", "cpu_seconds", "phases", "result"}``:
        wall and CPU time of the task [s] (the imports of a fresh worker
        included), ``phases`` the wall time [s] of its parts (``import``,
        ``read``, ``build`` of the graphs, ``jacobian`` and ``simulation``
        evaluations, ``other``: solver, covariance, result; see
        `identification.residuals.timings`); ``result`` is the result-file
        dict (None on error) with ``sample``, ``files`` and ``batch`` (hash,
        seed, options) added.
    """
    t0, c0 = time.perf_counter(), time.process_time()
    from .data import read_experiment
    from .fit import IPMCIdentifier
    from .residuals import reset_timings, timings

    t_import = time.perf_counter()
    # One task at a time per worker process (single-threaded workers, or serial), so the
    # process-wide evaluation timers belong to this task.
    reset_timings()
    phases = {"import": t_import - t0, "read": 0.0}

    def finish(record: dict[str, Any]) -> dict[str, Any]:
        seconds = time.perf_counter() - t0
        split = timings()
        phases.update(build=split["build_s"], jacobian=split["jacobian_s"], simulation=split["simulation_s"])
        phases["other"] = max(0.0, seconds - sum(phases.values()))
        record.update(seconds=seconds, cpu_seconds=time.process_time() - c0, phases=dict(phases))
        return record

    try:
        experiments = [read_experiment(f) for f in task.files]
        phases["read"] = time.perf_counter() - t_import
        est = IPMCIdentifier(free=options.free, fixed=dict(options.fixed), start=dict(options.start),
                             method=options.method, sigma=None if options.sigma is None else dict(options.sigma),
                             multistart=int(options.multistart), max_iter=int(options.max_iter),
                             tol=float(options.tol), n_segments=int(options.n_segments), random_state=task.seed)
        est.fit(experiments)
        result = est.result_.to_dict()
    except (InputError, ValueError, OSError, ArithmeticError, RuntimeError, MemoryError) as exc:
        # A bad file or a solver failure ends this sample only; the others go on.
        return finish({"status": "error", "message": _one_line(exc), "result": None})
    status = "converged" if result["solver"]["status"] == "converged" else "not_converged"
    message = "" if status == "converged" else f"solver {result['solver']['status']}: {result['solver'].get('message', '')}"
    result["sample"] = task.sample
    result["files"] = list(task.files)
    result["batch"] = {"hash": task.hash, "seed": task.seed, "options": options.to_dict()}
    return finish({"status": status, "message": message.strip(), "result": result})


# ---------------------------------------------------------------------------------
# Population statistics and outliers
# ---------------------------------------------------------------------------------
def _is_log(name: str) -> bool:
    return Parameters.reference().entries[name].transform == "log"


def _internal(name: str, value: float, stderr: float | None) -> tuple[float, float]:
    """Internal coordinate and its standard error (delta method for log values)."""
    if _is_log(name):
        if not value > 0:
            return float("nan"), float("nan")
        return math.log(value), (float("inf") if stderr is None else stderr / value)
    return value, (float("inf") if stderr is None else stderr)


def _robust(values: np.ndarray) -> tuple[float, float]:
    med = float(np.median(values))
    return med, _MAD_TO_SD * float(np.median(np.abs(values - med)))


def _population_spread(x: np.ndarray, med: float, mad_spread: float, z_limit: float) -> tuple[float, float] | None:
    """Median and standard deviation of the values that look like the population (None: too few)."""
    if not mad_spread > 0:
        return None
    inl = np.abs(x - med) <= 2 * z_limit * mad_spread
    for _ in range(20):
        if inl.sum() < 3:
            return None
        m, sd = float(np.median(x[inl])), float(np.std(x[inl], ddof=1))
        new = np.abs(x - m) <= z_limit * sd if sd > 0 else inl
        if np.array_equal(new, inl):
            break
        inl = new
    return m, sd


def _worst_nrmse(result: Mapping) -> float:
    vals = [float(d["nrmse"]) for ch in result.get("fit", {}).values() for d in ch.values() if d.get("nrmse") is not None]
    return max(vals) if vals else float("nan")


def population_summary(records: Sequence[dict[str, Any]], z_limit: float = Z_OUTLIER) -> dict[str, Any]:
    """Population statistics of a lot and the outlier flags of its samples.

    Parameters
    ----------
    records : sequence of dict
        One per sample: ``sample``, ``status``, ``result`` (the result-file
        dict or None). Each gets ``outlier``, ``outlier_reasons`` and per
        parameter ``z`` set in place.
    z_limit : float, optional
        Robust z-score threshold (default 3.5).

    Returns
    -------
    dict
        ``n_samples``, ``n_converged``, ``n_outliers``, ``parameters``
        (``{name: {"median", "spread", "spread_intrinsic", "scale", "unit",
        "n"}}``, physical units; for log-scaled parameters ``spread`` is the
        relative robust spread of the values, i.e. of their logarithms),
        ``correlation`` (of the free parameters across the non-outlier
        samples, internal coordinates), ``nrmse`` (median of the worst NRMSE
        per sample) and ``method``.
    """
    good = [r for r in records if r["status"] == "converged" and r.get("result")]
    for r in records:
        r["outlier"] = False
        r["outlier_reasons"] = []
        r["z"] = {}
    names = [n for n in PARAM_NAMES if any(r["result"]["parameters"][n]["free"] for r in good)]
    ref = Parameters.reference()
    pop: dict[str, Any] = {}
    coords: dict[str, dict[int, tuple[float, float]]] = {}
    for n in names:
        pts = {}
        for k, r in enumerate(good):
            e = r["result"]["parameters"][n]
            if e["free"] and e.get("stderr") is not None:
                z, s = _internal(n, float(e["value"]), float(e["stderr"]))
                if math.isfinite(z):
                    pts[k] = (z, s)
        coords[n] = pts
        if not pts:
            continue
        x = np.array([v[0] for v in pts.values()])
        se = np.array([v[1] for v in pts.values()])
        med0, mad0 = _robust(x)
        # The MAD of a dozen strips is a noisy scale (it made a -1.9 sigma strip of a 9-strip
        # lot an outlier in a trial), so the spread is re-estimated as the standard deviation of
        # the strips that look like the population: start from those within twice the limit of
        # the MAD-based score and iterate "within the limit of the current spread" to a fixed
        # point. These scores use the values alone, so a poorly determined estimate (large
        # stderr, not flagged below) cannot inflate the spread that judges the others.
        refined = _population_spread(x, med0, mad0, z_limit)
        med, spread = refined if refined is not None else (med0, mad0)
        intrinsic = math.sqrt(max(spread ** 2 - float(np.median(se[np.isfinite(se)] ** 2)) if np.isfinite(se).any() else 0.0, 0.0))
        log = _is_log(n)
        pop[n] = {"median": math.exp(med) if log else med,
                  "spread": spread, "spread_intrinsic": intrinsic,
                  "scale": "log" if log else "linear", "unit": ref.entries[n].unit, "n": len(pts),
                  "median_stderr": float(np.median(se)) if np.isfinite(se).any() else None}
        if len(pts) < 3:
            continue  # no meaningful robust spread with fewer than three samples
        for k, (z, s) in pts.items():
            denom = math.sqrt(spread ** 2 + (s if math.isfinite(s) else float("inf")) ** 2)
            score = (z - med) / denom if denom > 0 else 0.0
            good[k]["z"][n] = score
            if abs(score) > z_limit:
                good[k]["outlier"] = True
                good[k]["outlier_reasons"].append(f"{n} robust z = {score:+.2f} (|z| > {z_limit:g})")
    # Fit quality: a sample whose worst NRMSE is far above the lot's.
    worst = np.array([_worst_nrmse(r["result"]) for r in good])
    ok = np.isfinite(worst) & (worst > 0)
    nrmse_med = float(np.median(worst[ok])) if ok.any() else None
    if ok.sum() >= 3:
        lw = np.log(worst[ok])
        med, spread = _robust(lw)
        # NRMSEs of equally good fits differ by some 10 % (noise); a tighter robust spread
        # (a few nearly identical strips) must not turn a modestly worse fit into an outlier.
        spread = max(spread, _NRMSE_SPREAD_FLOOR)
        for k, w in zip(np.flatnonzero(ok), worst[ok]):
            score = (math.log(w) - med) / spread if spread > 0 else 0.0
            if score > z_limit and w > _NRMSE_RATIO * math.exp(med):
                good[k]["outlier"] = True
                good[k]["outlier_reasons"].append(f"NRMSE {100 * w:.3g} % is far above the lot's median {100 * math.exp(med):.3g} %")
    # Correlation of the free parameters across the samples that are not outliers.
    inliers = [k for k in range(len(good)) if not good[k]["outlier"]]
    cnames = [n for n in names if len(coords[n]) >= 3 and all(k in coords[n] for k in inliers)]
    corr = None
    if len(inliers) >= 3 and cnames:
        X = np.array([[coords[n][k][0] for n in cnames] for k in inliers])
        with np.errstate(invalid="ignore", divide="ignore"):
            c = np.corrcoef(X, rowvar=False) if len(cnames) > 1 else np.ones((1, 1))
        corr = {"names": cnames, "matrix": [[float(v) if math.isfinite(v) else None for v in row] for row in np.atleast_2d(c)],
                "n_samples": len(inliers)}
    return {
        "n_samples": len(records),
        "n_converged": len(good),
        "n_not_converged": sum(r["status"] == "not_converged" for r in records),
        "n_errors": sum(r["status"] == "error" for r in records),
        "n_outliers": sum(bool(r["outlier"]) for r in records),
        "parameters": pop,
        "correlation": corr,
        "nrmse": {"median_of_worst": nrmse_med},
        "method": (f"converged samples only; in the fit's internal coordinate (log value for log-scaled parameters: "
                   f"spread is then relative) median and spread are the median and standard deviation of the samples "
                   f"that look like the population (within {2 * z_limit:g} x 1.4826 MAD of the median, then iterated "
                   f"to those within {z_limit:g} spreads); outlier when "
                   f"|x - median| / sqrt(spread^2 + stderr^2) > {z_limit:g} on any parameter, or when the worst NRMSE "
                   f"has a robust z > {z_limit:g} on a log scale (spread at least {_NRMSE_SPREAD_FLOOR:g}) and exceeds {_NRMSE_RATIO:g} x the median; correlation "
                   f"(Pearson, internal coordinates) over the samples that are not outliers; spread_intrinsic removes "
                   f"the median estimation variance"),
    }


# ---------------------------------------------------------------------------------
# The batch
# ---------------------------------------------------------------------------------
@dataclass
class BatchResult:
    """Outcome of `run_batch`.

    Attributes
    ----------
    samples : list of dict
        One summary record per sample (the ``samples`` list of summary.json,
        plus ``resumed``: True when the result was taken from an earlier run).
    population : dict
        See `population_summary`.
    options : BatchOptions
        The fit options.
    batch_hash : str
        Hash of every sample's hash (identifies the whole batch).
    """

    samples: list[dict[str, Any]]
    population: dict[str, Any]
    options: BatchOptions
    batch_hash: str

    @property
    def exit_status(self) -> int:
        """0 when every sample converged, 1 otherwise."""
        return 0 if all(s["status"] == "converged" for s in self.samples) else 1

    def to_dict(self) -> dict[str, Any]:
        """The summary.json structure."""
        return {"samples": [{k: v for k, v in s.items() if k not in ("resumed", "phases")} for s in self.samples],
                "population": self.population, "options": self.options.to_dict(), "batch_hash": self.batch_hash}

    def csv_text(self) -> str:
        """summary.csv: one row per sample, values and standard errors in SI units."""
        names = [n for n in PARAM_NAMES if any(n in s["parameters"] for s in self.samples)]
        ref = Parameters.reference()
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        header = ["sample", "status", "outlier", "max_nrmse", "n_files"]
        for n in names:
            u = ref.entries[n].unit
            header += [f"{n} [{u}]", f"{n} stderr [{u}]"]
        w.writerow(header + ["message"])
        for s in self.samples:
            row = [s["sample"], s["status"], "yes" if s["outlier"] else "no",
                   "" if s.get("nrmse") is None else f"{s['nrmse']:.6g}", len(s["files"])]
            for n in names:
                e = s["parameters"].get(n)
                row += ["", ""] if e is None else [repr(float(e["value"])), "" if e.get("stderr") is None else repr(float(e["stderr"]))]
            msg = "; ".join([s["message"]] * bool(s["message"]) + s.get("outlier_reasons", []))
            w.writerow(row + [msg])
        return buf.getvalue()


def _sample_record(task: SampleTask, status: str, message: str, result: Mapping | None, seconds: float) -> dict[str, Any]:
    params = {}
    if result is not None:
        for n, e in result["parameters"].items():
            if e["free"]:
                params[n] = {"value": e["value"], "stderr": e["stderr"], "unit": e["unit"], "ci95": e["ci95"]}
    return {"sample": task.sample, "status": status, "message": message, "outlier": False, "outlier_reasons": [],
            "parameters": params, "nrmse": None if result is None else _finite_or_none(_worst_nrmse(result)),
            "files": list(task.files), "result": task.result_name if result is not None else None,
            "seconds": float(seconds), "resumed": False, "_result": result}


def _data_bytes(task: SampleTask) -> int:
    """Size of a sample's data files [bytes], the batch's estimate of its fit's cost."""
    total = 0
    for f in task.files:
        try:
            total += os.path.getsize(f)
        except OSError:  # reported by the task itself
            pass
    return total


def _finite_or_none(v: float) -> float | None:
    return v if math.isfinite(v) else None


def _read_previous(path: Path) -> dict | None:
    try:
        return read_json_object(path, "result file")
    except InputError:  # damaged or foreign: the sample is fitted again
        return None


def _status_of(result: Mapping) -> tuple[str, str]:
    s = result.get("solver", {})
    if s.get("status") == "converged":
        return "converged", ""
    return "not_converged", f"solver {s.get('status')}: {s.get('message', '')}".strip()


def check_outputs(out: Path, tasks: Sequence[SampleTask], plot: Path | None,
                  force: bool) -> tuple[list[SampleTask], dict[str, dict]]:
    """Check the output folder before any work; find the samples already done.

    Parameters
    ----------
    out : Path
        Output folder (created when missing; its parent must exist).
    tasks : sequence of SampleTask
        The planned samples.
    plot : Path or None
        Figure path.
    force : bool
        Overwrite conflicting files (result files of other inputs or options,
        a summary or figure that identify-batch did not write).

    Returns
    -------
    (todo, done) : (list of SampleTask, dict)
        Samples to fit, and ``{sample: result dict}`` of those whose result
        file matches their inputs (resumed, not refitted).

    Raises
    ------
    ipmc_opt.InputError
        A conflicting file without ``force``, or an unusable folder.
    """
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out}: is a file; give a folder for the lot's results")
    parent = out.parent if str(out.parent) else Path(".")
    if not out.exists() and not parent.is_dir():
        raise InputError(f"--out {out}: its parent folder {parent} does not exist")
    if out.exists() and not os.access(out, os.W_OK):
        raise InputError(f"--out {out}: folder is not writable")
    inputs = {f for t in tasks for f in t.files}
    todo, done, conflicts = [], {}, []
    for t in tasks:
        path = out / t.result_name
        if str(path.resolve()) in inputs:
            raise InputError(f"--out {out}: the result file {path} would replace the input file of sample {t.sample}; "
                             f"choose another --out folder")
        if path.exists():
            prev = _read_previous(path)
            if prev is not None and prev.get("batch", {}).get("hash") == t.hash:
                done[t.sample] = prev
                continue
            conflicts.append(str(path))
        todo.append(t)
    prev_summary = _read_previous(out / SUMMARY_JSON) if (out / SUMMARY_JSON).exists() else None
    # An earlier summary of identify-batch in this folder is rebuilt from the result files
    # (e.g. after strips were added to the lot); anything else there is not ours to replace.
    ours = prev_summary is not None and "batch_hash" in prev_summary and "samples" in prev_summary
    for p in (out / SUMMARY_JSON, out / SUMMARY_CSV, plot):
        if p is not None and p.exists() and not ours:
            conflicts.append(str(p))
    if plot is not None:
        if plot.is_dir():
            raise InputError(f"--plot {plot}: is a folder; give an image file name")
        if not (plot.parent if str(plot.parent) else Path(".")).is_dir() and plot.parent.resolve() != out.resolve():
            raise InputError(f"--plot {plot}: folder {plot.parent} does not exist")
        from matplotlib.figure import Figure

        formats = Figure().canvas.get_supported_filetypes()
        if plot.suffix.lower().lstrip(".") not in formats:
            raise InputError(f"--plot {plot}: unknown image format {plot.suffix!r}; use one of {', '.join(sorted(formats))}")
    if conflicts and not force:
        more = f" (and {len(conflicts) - 3} more)" if len(conflicts) > 3 else ""
        raise InputError(f"--out {out}: {', '.join(conflicts[:3])}{more} exist from other inputs or options; "
                         f"use --force to replace them, or another --out folder")
    return todo, done


def write_output(path: Path, content: str | Any) -> None:
    """Write one output file of the batch atomically (text, or a matplotlib figure).

    The single place where the batch writes files, so the command's output
    policy lives in one function.
    """
    from ipmc_opt.fileio import save_figure_atomic, write_text_atomic

    # the lot folder is made with its first file: a batch that fails before any result leaves nothing
    path.parent.mkdir(exist_ok=True)
    if isinstance(content, str):
        write_text_atomic(path, content)
    else:
        save_figure_atomic(content, path, dpi=110)


def run_batch(paths: Sequence[str | os.PathLike], out: str | os.PathLike, options: BatchOptions | None = None, *,
              group_by: str = "sample", scheduler: str | None = "none", workers: int | None = None,
              force: bool = False, plot: str | os.PathLike | None = None, progress: bool = False,
              label: str = "ipmc identify-batch") -> BatchResult:
    """Identify every sample of a lot, one task per sample, resumable.

    Parameters
    ----------
    paths : sequence of path-like
        Data files of the lot.
    out : path-like
        Output folder: one result file per sample, summary.json, summary.csv.
    options : BatchOptions, optional
        Fit options (default: all parameters free from the reference strip).
    group_by : str, optional
        Metadata key naming the sample (default ``sample``; file stem when
        absent).
    scheduler : str, optional
        ``"none"`` (default for the library: serial), ``"local"`` or a Dask
        scheduler address; see `ipmc_opt.parallel.Runner`.
    workers : int, optional
        LocalCluster worker processes (default: one per core).
    force : bool, optional
        Replace result files of other inputs / options and another batch's
        summary.
    plot : path-like, optional
        Figure of the parameter distributions with the outliers marked.
    progress : bool, optional
        Progress bar on a terminal, a line per sample otherwise.
    label : str, optional
        Name in progress lines.

    Returns
    -------
    BatchResult
    """
    from ipmc_opt.parallel import Runner

    options = BatchOptions() if options is None else options
    if not paths:
        raise InputError("no data files given; give the files of the lot")
    if not str(group_by).strip():
        raise InputError("--group-by is empty; give a metadata key such as sample")
    out = Path(out)
    plot_path = None if plot is None else Path(plot)
    tasks = plan_batch(paths, options, group_by)
    batch_hash = hashlib.sha256("".join(t.hash for t in tasks).encode()).hexdigest()
    todo, done = check_outputs(out, tasks, plot_path, force)
    records: dict[str, dict] = {}
    for t in tasks:
        if t.sample in done:
            status, message = _status_of(done[t.sample])
            rec = _sample_record(t, status, message, done[t.sample], 0.0)
            rec["resumed"] = True
            records[t.sample] = rec
    runner = Runner(scheduler=scheduler, workers=workers, label=label, progress=progress)
    if progress and done:
        runner.log(f"{len(done)} of {len(tasks)} samples already done in {out} (resumed, not refitted)")
    if todo:
        with runner as run:
            if progress:
                run.log(f"fitting {len(todo)} sample{'s' * (len(todo) != 1)} {run.describe()}")

            def describe(o) -> str:
                if not o.ok:
                    return f"error: {_one_line(o.error)}"
                return o.value["status"] + (f" ({o.value['message']})" if o.value["message"] else "")

            # Largest first (by bytes of data): the last task to finish is then a short one, so no
            # worker idles long at the end of the batch while another finishes a long fit.
            todo = sorted(todo, key=_data_bytes, reverse=True)
            for o in run.map(fit_sample, todo, options, names=[t.sample for t in todo], describe=describe):
                t = todo[o.index]
                if o.ok:
                    value = o.value
                else:  # the task itself failed (e.g. its worker died more often than Dask retries)
                    value = {"status": "error", "message": f"task failed: {_one_line(o.error)}", "seconds": o.seconds, "result": None}
                if value["result"] is not None:
                    # Written as each sample finishes: an interrupted batch keeps it (resume).
                    write_output(out / t.result_name, json.dumps(value["result"], indent=2, allow_nan=False) + "\n")
                records[t.sample] = _sample_record(t, value["status"], value["message"], value["result"], value["seconds"])
                records[t.sample]["cpu_seconds"] = float(value.get("cpu_seconds", 0.0))
                records[t.sample]["phases"] = dict(value.get("phases", {}))
    samples = [records[t.sample] for t in tasks]
    flags = [{"status": s["status"], "result": s.pop("_result")} for s in samples]
    population = population_summary(flags)
    for s, f in zip(samples, flags):
        s["outlier"], s["outlier_reasons"] = f["outlier"], f["outlier_reasons"]
        for n, z in f["z"].items():
            s["parameters"][n]["z"] = z
    summary = BatchResult(samples, population, options, batch_hash)
    text = json.dumps(summary.to_dict(), indent=2, allow_nan=False) + "\n"
    if plot_path is not None:
        write_output(plot_path, plot_population(summary))
    write_output(out / SUMMARY_CSV, summary.csv_text())
    write_output(out / SUMMARY_JSON, text)
    return summary


def plot_population(batch: BatchResult):
    """Figure of each free parameter across the lot, outliers marked.

    One panel per parameter: every converged sample's estimate with its
    standard error, the population median and robust spread band; outlier
    samples in red (a filled diamond on the parameter that flags them). Drawn on a `matplotlib.figure.Figure` (no pyplot, no backend
    switch).

    Parameters
    ----------
    batch : BatchResult
        A finished batch.

    Returns
    -------
    matplotlib.figure.Figure
    """
    from matplotlib.figure import Figure

    names = list(batch.population["parameters"])
    if not names:
        fig = Figure(figsize=(5, 2))
        fig.text(0.5, 0.5, "no converged sample: nothing to plot", ha="center", va="center")
        return fig
    ncol = min(3, len(names))
    nrow = math.ceil(len(names) / ncol)
    fig = Figure(figsize=(4.4 * ncol, 3.0 * nrow), layout="constrained")
    axes = fig.subplots(nrow, ncol, squeeze=False)
    conv = [s for s in batch.samples if s["status"] == "converged"]
    for k, n in enumerate(names):
        ax = axes[k // ncol, k % ncol]
        pop = batch.population["parameters"][n]
        med = pop["median"]
        if pop["scale"] == "log":
            # a lot spans far less than a decade: a linear axis reads better; the band is the log spread
            lo, hi = med * math.exp(-pop["spread"]), med * math.exp(pop["spread"])
        else:
            lo, hi = med - pop["spread"], med + pop["spread"]
        ax.axhspan(lo, hi, color="0.88", label="median ± robust spread")
        ax.axhline(med, color="0.3", lw=1)
        for i, s in enumerate(conv):
            e = s["parameters"].get(n)
            if e is None:
                continue
            err = [0.0 if e.get("stderr") is None else e["stderr"]]
            if not s["outlier"]:
                ax.errorbar([i], [e["value"]], yerr=err, fmt="o", ms=4, color="C0", capsize=2)
            elif any(r.startswith(f"{n} ") for r in s["outlier_reasons"]):
                # the parameter that makes the sample an outlier
                ax.errorbar([i], [e["value"]], yerr=err, fmt="D", ms=6, color="C3", capsize=2)
            else:
                ax.errorbar([i], [e["value"]], yerr=err, fmt="o", ms=5, mfc="none", color="C3", capsize=2)
        ax.set_title(f"{n} [{pop['unit']}]", fontsize=9)
        ax.set_xticks(range(len(conv)))
        ax.set_xticklabels([s["sample"] for s in conv], rotation=90, fontsize=6)
    for k in range(len(names), nrow * ncol):
        axes[k // ncol, k % ncol].set_visible(False)
    n_out = batch.population["n_outliers"]
    fig.suptitle(f"lot of {len(batch.samples)} samples: {len(conv)} converged, {n_out} outlier{'s' * (n_out != 1)} "
                 f"(red; filled diamond: the parameter that flags it); band: median ± robust spread", fontsize=10)
    return fig
