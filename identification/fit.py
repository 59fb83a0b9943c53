"""`IPMCIdentifier`: one intensive IPMC parameter set fitted to several experiments.

scikit-learn style: the configuration goes into the constructor, the work into
`IPMCIdentifier.fit`, learned attributes end in ``_``. The fit minimises the
noise-weighted residual of `identification.residuals.ResidualProblem` in
internal coordinates (log values for log-scaled parameters) with the exact
CasADi Jacobian, by the bounded Levenberg-Marquardt method of
`identification.least_squares` (default) or IPOPT with a Gauss-Newton
Hessian.

Procedure of `fit`:

1. Fit from the start (and from ``multistart - 1`` random starts, in
   processes); keep the lowest cost.
2. When the noise levels were estimated from the data and the RMS residual
   of an experiment's channel differs from its estimate by more than
   ``noise_ratio_limit``, use the RMS residuals as weights and refine the
   fit once (feasible weighted least squares), so the weights and the
   covariance reflect what the model cannot explain as well as the noise.
3. Identifiability: SVD of the weighted Jacobian at the optimum
   (`identification.least_squares.identifiability`) and the standard errors
   of the internal coordinates. A parameter in a combination the data cannot
   determine (relative singular value below ``identifiability_rtol``, or an
   internal standard error above ``max_internal_stderr``) is held at its
   start value, reported ``free: false`` with a warning naming the
   combination, and the fit is repeated without it.
4. Uncertainty: covariance ``s^2 (J^T J)^-1`` of the internal coordinates,
   95 % intervals from Student's t mapped back to physical values
   (asymmetric for log-scaled parameters), correlation matrix.
"""

from __future__ import annotations

import math
import os
import time
import contextlib
import uuid
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import numpy as np
# scipy.special, not scipy.stats: the t quantile is special.stdtrit either way (stats.t.ppf calls
# it), and scipy.stats takes 0.5-1 s to import in every fresh process (each Dask worker of a batch).
from scipy import special

import ipmc_opt
from ipmc_opt import PARAM_NAMES, InputError, Parameters
from ipmc_opt.parameters import ALL_PARAM_NAMES

from .least_squares import (
    LeastSquaresResult,
    correlation,
    covariance_from_jacobian,
    identifiability,
    levenberg_marquardt,
    solve_ipopt_gauss_newton,
)
from .report import IdentificationResult, ParameterEstimate, channel_fit
from .residuals import ResidualProblem
from ipmc_opt.api import deprecated_attribute, renamed_keywords

__all__ = ["IPMCIdentifier", "predict", "validate", "solve", "SOLVERS", "record_kinds"]

#: Solver names accepted by `IPMCIdentifier`.
SOLVERS = ("lm", "ipopt")


@dataclass(frozen=True)
class _StartSpec:
    """What every start of one multi-start round shares (sent once to each worker)."""

    token: str
    experiments: tuple
    params: Parameters
    free_names: tuple[str, ...]
    n_segments: int
    sigma: Any
    solver: str
    bounds: tuple[np.ndarray, np.ndarray]
    max_iterations: int
    tol: float


@renamed_keywords(solver="method", max_iterations="max_iter")
def solve(problem: ResidualProblem, method: str, z0: np.ndarray, bounds, max_iter: int = 60,
          tol: float = 1e-8) -> LeastSquaresResult:
    """One solve of ``problem`` from internal start ``z0`` with the named solver.

    Parameters
    ----------
    problem : ResidualProblem
        Residual and exact Jacobian.
    method : {"lm", "ipopt"}
        Levenberg-Marquardt on the exact Jacobian, or IPOPT with a
        Gauss-Newton Hessian on the CasADi residual graph (``solver=`` is its
        deprecated alias).
    z0 : ndarray
        Start in internal coordinates.
    bounds : (ndarray, ndarray)
        Internal bounds.
    max_iter : int, optional
        Iteration limit (``max_iterations=`` is its deprecated alias).
    tol : float, optional
        Relative cost / step / gradient tolerance (LM), IPOPT's ``tol``.

    Returns
    -------
    LeastSquaresResult
    """
    if method == "lm":
        # The internal coordinates are already dimensionless (log values, beta), so a unit
        # scale is the natural one; measured on the example set: 14 instead of 18 iterations
        # from the reference start with the default Jacobian-norm scaling.
        from ipmc_opt.progress import report_step

        previous = [np.asarray(z0, float)]

        def progress(iteration: int, z: np.ndarray, cost: float) -> bool:
            # One line per LM iteration on stderr when a command opened a Progress (a no-op otherwise).
            step = float(np.linalg.norm(z - previous[0]))
            previous[0] = z
            report_step(f"LM iteration {iteration}: cost {cost:.6g}, step {step:.3g} (internal coordinates)")
            return False

        return levenberg_marquardt(problem, z0, bounds=bounds, x_scale=np.ones(len(z0)), max_iter=max_iter,
                                   ftol=tol, xtol=tol, gtol=tol, callback=progress)
    if method == "ipopt":
        fun, values = problem.casadi_residual()
        # IPOPT's gradient and Gauss-Newton matrix from the records' compiled sensitivity graphs:
        # its own derivative of the stacked residual would run every sample's in the VM.
        jac, _ = problem.casadi_residual(jacobian=True)
        return solve_ipopt_gauss_newton(fun, z0, bounds=bounds, args=values, max_iter=max_iter, tol=tol, jacobian=jac)
    raise InputError(f"method = {method!r}; choose one of {', '.join(SOLVERS)}")


def _run_start(z0: np.ndarray, spec: _StartSpec) -> LeastSquaresResult:
    """One start on a worker; the residual problem (and its CasADi graphs) is built once per worker."""
    from ipmc_opt.parallel import worker_cache

    problem = worker_cache(("multistart", spec.token), lambda: ResidualProblem(
        list(spec.experiments), spec.params, list(spec.free_names), n_segments=spec.n_segments, sigma=spec.sigma))
    return solve(problem, spec.solver, z0, spec.bounds, spec.max_iterations, spec.tol)


class IPMCIdentifier:
    """Identify the intensive IPMC parameters from measured experiments.

    Parameters
    ----------
    free : sequence of str, optional
        Parameters to estimate (default: all 13 minus those in `fixed`).
    fixed : mapping, optional
        ``{name: value}`` held fixed at the given values [SI].
    start : Parameters or mapping or path, optional
        Start values (default: the reference strip); a path or JSON text is
        read with `ipmc_opt.Parameters.from_json` (result files work).
    method : {"lm", "ipopt"}, optional
        (``solver=`` is its deprecated alias.) Levenberg-Marquardt with the exact Jacobian (default; faster and more
        robust on the example set, see ``benchmarks/identify.py``) or IPOPT
        with a Gauss-Newton Hessian.
    sigma : mapping or sequence of mappings, optional
        Noise standard deviation per channel [SI] (``{"current_A": 2e-4,
        ...}``, or one mapping per experiment). Default: estimated from each
        record and refined from the residuals.
    multistart : int, optional
        Number of starts (the given start plus random ones, log-uniform within
        a factor `multistart_spread` of it).
    multistart_spread : float, optional
        Factor of the random starts around the start (default 3).
    n_jobs : int, optional
        Worker processes for multi-start when `scheduler` is None (default
        1: in this process; more: a Dask LocalCluster of that many workers).
    scheduler : str, optional
        Where the starts run (`ipmc_opt.parallel.Runner`): ``"none"``
        (serial), ``"local"`` (a LocalCluster) or a Dask scheduler address.
        Default None: decided by `n_jobs`.
    workers : int, optional
        LocalCluster worker processes (default: `n_jobs` if > 1, else one
        per core).
    max_iter : int, optional
        Iteration limit of each solve (``max_iterations=`` is its deprecated alias).
    tol : float, optional
        Relative cost/step tolerance of the solver.
    n_segments : int, optional
        Model segments (default 10: within 0.06 % NRMSE of 40 segments on the
        example set, see examples/README.md).
    search_factor : float, optional
        Log-scaled parameters are searched within ``[start / factor, start *
        factor]`` (inside their admissible range) to keep the solver away from
        values where the model overflows.
    identifiability_rtol : float, optional
        Relative singular-value threshold of the column-scaled Jacobian below
        which a combination counts as not determined.
    max_internal_stderr : float, optional
        A parameter whose internal standard error (of ``log(value)``, or of the
        value for linear parameters) exceeds this is not determined (default
        0.5: worse than a factor 1.65 at one sigma).
    refine_noise : bool, optional
        Compare the estimated noise levels with the RMS residual of each
        experiment and channel after the first fit; when any ratio leaves
        ``[1 / noise_ratio_limit, noise_ratio_limit]``, use the RMS residuals
        as weights and refine once (feasible weighted least squares).
    noise_ratio_limit : float, optional
        See `refine_noise` (default 1.25).
    misfit_warning : float, optional
        Warn when the RMS residual of a channel exceeds this many noise
        sigmas after the first fit (default 3): a local minimum or a model
        error, which the refined weights would otherwise hide.
    random_state : int, optional
        Seed of the random starts.
    progress : bool, optional
        Show a tqdm progress bar over the starts.

    Attributes
    ----------
    params_ : Parameters
        Estimated parameter set (fixed and non-identifiable ones at their held
        values; free flags as fitted).
    stderr_ : dict
        Standard error per free parameter [SI].
    ci95_ : dict
        95 % interval per free parameter [SI].
    covariance_ : ndarray
        Covariance of the internal coordinates of `free_names_`.
    correlation_ : ndarray
        Correlation matrix of `free_names_`.
    free_names_ : list of str
        Parameters estimated in the final fit.
    result_ : IdentificationResult
        The full report (``str(result_)`` is a table; ``result_.to_dict()``
        the result file).
    solver_result_ : LeastSquaresResult
        Raw solver output of the final fit.
    problem_ : ResidualProblem
        The final residual problem.
    """

    @renamed_keywords(solver="method", max_iterations="max_iter")
    def __init__(self, free: Sequence[str] | None = None, fixed: Mapping[str, float] | None = None,
                 start: Parameters | Mapping | str | os.PathLike | None = None, method: str = "lm",
                 sigma: Mapping | Sequence | None = None, multistart: int = 1, multistart_spread: float = 3.0,
                 n_jobs: int = 1, max_iter: int = 60, tol: float = 1e-8, n_segments: int = 10,
                 search_factor: float = 100.0, identifiability_rtol: float = 1e-5, max_internal_stderr: float = 0.5,
                 refine_noise: bool = True, noise_ratio_limit: float = 1.25, misfit_warning: float = 3.0, random_state: int | None = 0, progress: bool = False,
                 scheduler: str | None = None, workers: int | None = None) -> None:
        self.free = free
        self.fixed = fixed
        self.start = start
        self.method = method
        self.sigma = sigma
        self.multistart = multistart
        self.multistart_spread = multistart_spread
        self.n_jobs = n_jobs
        self.max_iter = max_iter
        self.tol = tol
        self.n_segments = n_segments
        self.search_factor = search_factor
        self.identifiability_rtol = identifiability_rtol
        self.max_internal_stderr = max_internal_stderr
        self.refine_noise = refine_noise
        self.noise_ratio_limit = noise_ratio_limit
        self.misfit_warning = misfit_warning
        self.random_state = random_state
        self.progress = progress
        self.scheduler = scheduler
        self.workers = workers

    @property
    def solver(self) -> str:
        """Deprecated name of `method`."""
        deprecated_attribute("IPMCIdentifier", "solver", "method")
        return self.method

    @property
    def max_iterations(self) -> int:
        """Deprecated name of `max_iter`."""
        deprecated_attribute("IPMCIdentifier", "max_iterations", "max_iter")
        return self.max_iter

    # ---- configuration checks ------------------------------------------------------
    def _start_params(self) -> Parameters:
        start = self.start
        if start is None:
            p = Parameters.reference()
        elif isinstance(start, Parameters):
            p = start
        elif isinstance(start, Mapping):
            p = Parameters.from_dict(start)
        elif isinstance(start, (str, os.PathLike)):
            p = Parameters.from_json(start)
        else:
            raise InputError(f"start must be Parameters, a mapping or a JSON file; got {type(start).__name__}")
        if self.fixed:
            p = p.replace(**{k: float(v) for k, v in self.fixed.items()})
        return p

    def _free_names(self, params: Parameters) -> list[str]:
        fixed = set(self.fixed or {})
        if self.free is None:
            names = [n for n in PARAM_NAMES if n not in fixed]
        else:
            names = list(dict.fromkeys(self.free))
            params._check_names(names)
            clash = [n for n in names if n in fixed]
            if clash:
                raise InputError(f"parameter {clash[0]} is both free and fixed; give it in --free or --fix, not both")
        if not names:
            raise InputError("no free parameter left to fit; free at least one (--free) or fix fewer (--fix)")
        # Parameters whose start is 0 on a log scale (rho_s, j_0, R_0 = 0 means "absent") stay fixed.
        return [n for n in ALL_PARAM_NAMES if n in names]

    def _check_config(self) -> None:
        if self.method not in SOLVERS:
            raise InputError(f"method = {self.method!r}; choose one of {', '.join(SOLVERS)}")
        for name in ("multistart", "n_jobs", "max_iter", "n_segments"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or v < (0 if name == "max_iter" else 1):
                raise InputError(f"{name} = {v!r} must be an integer >= {0 if name == 'max_iter' else 1}")
        if not (self.search_factor > 1):
            raise InputError(f"search_factor = {self.search_factor!r} must be > 1")
        if not (self.multistart_spread >= 1):
            raise InputError(f"multistart_spread = {self.multistart_spread!r} must be >= 1")

    # ---- solving ---------------------------------------------------------------------
    def _starts(self, problem: ResidualProblem, bounds) -> list[np.ndarray]:
        z0 = problem.x0()
        starts = [z0]
        rng = np.random.default_rng(self.random_state)
        lo, hi = bounds
        spread = math.log(self.multistart_spread)
        for _ in range(self.multistart - 1):
            z = z0.copy()
            for i, lg in enumerate(problem.coordinates.log):
                if lg:
                    z[i] += rng.uniform(-spread, spread)
                else:
                    a, b = max(lo[i], z0[i] - 0.3), min(hi[i], z0[i] + 0.3)
                    z[i] = rng.uniform(a, b)
            starts.append(np.clip(z, lo, hi))
        return starts

    def _runner(self):
        """The `ipmc_opt.parallel.Runner` of the multi-start, or None to solve in this process."""
        if self.multistart <= 1:
            return None
        scheduler = self.scheduler
        if scheduler is None:
            if self.n_jobs <= 1:
                return None
            scheduler = "local"
        from ipmc_opt.parallel import Runner

        runner = Runner(scheduler=scheduler, workers=self.workers or (self.n_jobs if self.n_jobs > 1 else None),
                        label="ipmc identify", progress=self.progress)
        return None if runner.serial else runner

    def _solve_starts(self, problem: ResidualProblem, experiments, params, free, start: Parameters) -> tuple[LeastSquaresResult, list[dict]]:
        # The search box stays the one around the user's start, also for refits from an optimum.
        bounds = problem.coordinates.bounds(start, self.search_factor)
        starts = self._starts(problem, bounds)
        results: list[LeastSquaresResult | None] = [None] * len(starts)
        runner = getattr(self, "_active_runner", None)
        if runner is not None and len(starts) > 1:
            # The data and options go to each worker once; a task is one start vector.
            spec = runner.share(_StartSpec(uuid.uuid4().hex, tuple(experiments), params, tuple(free), int(self.n_segments),
                                           self.sigma_used_, self.method, bounds, int(self.max_iter), float(self.tol)))
            names = [f"start {k + 1}" for k in range(len(starts))]
            for out in runner.map(_run_start, starts, spec, names=names):
                if not out.ok:
                    raise out.error  # as the serial path would: a failing start is not silently dropped
                results[out.index] = out.value
        else:
            bar = None
            if self.progress:
                from tqdm.auto import tqdm

                bar = tqdm(total=len(starts), desc="ipmc identify", unit="start", leave=False)
            try:
                for k, z in enumerate(starts):
                    results[k] = solve(problem, self.method, z, bounds, int(self.max_iter), float(self.tol))
                    if bar is not None:
                        bar.update(1)
            finally:
                if bar is not None:
                    bar.close()
        summary = [{"cost": float(r.cost), "status": r.status, "iterations": int(r.iterations), "seconds": float(r.seconds)}
                   for r in results]
        finite = [r for r in results if math.isfinite(r.cost)]
        best = min(finite, key=lambda r: r.cost) if finite else results[0]
        return best, summary

    # ---- the fit -------------------------------------------------------------------
    def fit(self, experiments: Sequence) -> "IPMCIdentifier":
        """Estimate the parameters from ``experiments``.

        Parameters
        ----------
        experiments : sequence of identification.data.Experiment
            Measured records (any strip sizes; channels current, displacement
            and/or force).

        Returns
        -------
        IPMCIdentifier
            ``self``, with the learned attributes set.
        """
        self._check_config()
        runner = self._runner()
        # One cluster for every round of this fit; closed (workers shut down) also on Ctrl-C.
        with runner if runner is not None else contextlib.nullcontext():
            self._active_runner = runner
            try:
                return self._fit(experiments)
            finally:
                self._active_runner = None

    def _fit(self, experiments: Sequence) -> "IPMCIdentifier":
        t_start = time.perf_counter()
        self._check_config()
        experiments = list(experiments)
        if not experiments:
            raise InputError("no experiments given; at least one measured record is needed")
        start = self._start_params()
        free = self._free_names(start)
        if "gamma_s" in free:  # fitted on its own: untied, starting from its current (tied) value
            start = start.with_free(["gamma_s"])
        warnings: list[str] = []
        self.sigma_used_ = self.sigma
        params = start
        total_iter, runs, starts_summary = 0, 0, []
        refine = self.refine_noise and self.sigma is None
        checked = False

        while True:
            problem = ResidualProblem(experiments, params, free, n_segments=int(self.n_segments), sigma=self.sigma_used_)
            best, summary = self._solve_starts(problem, experiments, params, free, start)
            total_iter += best.iterations
            runs += 1
            starts_summary = summary if not starts_summary else starts_summary
            if not checked and math.isfinite(best.cost):
                checked = True
                preds = problem.predictions(best.x)
                rms = [{c: float(np.sqrt(np.mean((preds[i][c] - e.channels[c]) ** 2))) for c in b.channels}
                       for i, (e, b) in enumerate(zip(experiments, problem.blocks))]
                ratios = {(b.source, c): rms[i][c] / b.sigma[c] for i, b in enumerate(problem.blocks) for c in b.channels}
                worst = max(ratios, key=ratios.get)
                if ratios[worst] > self.misfit_warning:
                    warnings.append(f"the model leaves {ratios[worst]:.3g} times the noise level unexplained in {worst[0]} "
                                    f"({worst[1]}): a local minimum (try --multistart or --solver ipopt) or a model that "
                                    f"does not describe these data; the intervals then understate the uncertainty")
                # Weights from what the model leaves unexplained; refine from the optimum only when
                # they differ noticeably from the estimates (each solve costs Jacobians).
                vals = list(ratios.values())
                if refine and (max(vals) > self.noise_ratio_limit or min(vals) < 1 / self.noise_ratio_limit):
                    self.sigma_used_ = [{c: max(rms[i][c], b.sigma[c] * 1e-3) for c in b.channels} for i, b in enumerate(problem.blocks)]
                    params = problem.parameters_at(best.x)
                    problem = ResidualProblem(experiments, params, free, n_segments=int(self.n_segments), sigma=self.sigma_used_)
                    best = solve(problem, self.method, problem.x0(), problem.coordinates.bounds(start, self.search_factor),
                                 int(self.max_iter), float(self.tol))
                    total_iter += best.iterations
                    runs += 1
            if not (math.isfinite(best.cost) and np.all(np.isfinite(best.jacobian))):
                break
            drop = self._undetermined(best, problem, warnings)
            if not drop:
                break
            free = [n for n in free if n not in drop]
            # Held at the START value, as the result file promises; the others continue from the optimum.
            params = problem.parameters_at(best.x).replace(**{n: start[n] for n in drop})
            if not free:
                warnings.append("no parameter is determined by the data; every parameter is held at its start value")
                break

        self._finish(experiments, problem, best, start, free, warnings, total_iter, runs, starts_summary, time.perf_counter() - t_start)
        return self

    def _undetermined(self, best: LeastSquaresResult, problem: ResidualProblem, warnings: list[str]) -> list[str]:
        names = list(problem.coordinates.names)
        ident = identifiability(best.jacobian, names, rtol=self.identifiability_rtol)
        cov = covariance_from_jacobian(best.jacobian, best.cost, problem.n_data)
        sd = np.sqrt(np.abs(np.diag(cov))) if np.all(np.isfinite(cov)) else np.full(len(names), np.inf)
        drop: list[str] = []
        for combo in ident.combinations:
            cand = [n for n in combo.names if n not in drop]
            if not cand:
                continue
            # Hold the member the data see least (largest share of the weak direction).
            pick = max(cand, key=lambda n: abs(combo.coefficients[n]))
            drop.append(pick)
            warnings.append(f"the data cannot determine {' and '.join(combo.names)} separately (weak direction {combo}); "
                            f"{pick} is held at its start value {problem.params[pick]:.6g} {problem.params.entries[pick].unit} "
                            f"and reported free: false without an interval (the other members are estimated relative to it)")
        if drop:
            return drop
        weak = [(sd[i], n) for i, n in enumerate(names) if not sd[i] <= self.max_internal_stderr]
        if weak:
            s, pick = max(weak)
            scale = "log-" if problem.coordinates.log[names.index(pick)] else ""
            warnings.append(f"the data barely determine {pick} ({scale}standard error {s:.3g} > {self.max_internal_stderr:g}); "
                            f"it is held at its start value and reported free: false without an interval")
            return [pick]
        return []

    def _finish(self, experiments, problem: ResidualProblem, best: LeastSquaresResult, start: Parameters, free: list[str],
                warnings: list[str], iterations: int, runs: int, starts_summary: list, seconds: float) -> None:
        names = list(problem.coordinates.names)
        m = problem.n_data
        cov = covariance_from_jacobian(best.jacobian, best.cost, m) if names and np.all(np.isfinite(best.jacobian)) else np.full((len(names),) * 2, np.inf)
        corr = correlation(cov)
        dof = max(m - len(names), 1)
        q = float(special.stdtrit(dof, 0.975))  # the t distribution's 97.5 % quantile
        fitted = problem.parameters_at(best.x) if names else problem.params
        estimates: dict[str, ParameterEstimate] = {}
        self.stderr_, self.ci95_ = {}, {}
        for n in ALL_PARAM_NAMES:
            entry = fitted.entries[n]
            if n in names:
                i = names.index(n)
                s = float(math.sqrt(cov[i, i])) if np.isfinite(cov[i, i]) else float("inf")
                z = float(best.x[i])
                if problem.coordinates.log[i]:
                    value = math.exp(z)
                    stderr = value * s
                    ci = (math.exp(z - q * s), math.exp(z + q * s)) if math.isfinite(s) else None
                else:
                    value, stderr = z, s
                    ci = (z - q * s, z + q * s) if math.isfinite(s) else None
                estimates[n] = ParameterEstimate(n, value, entry.unit, stderr if math.isfinite(stderr) else None, ci, True, start[n])
                self.stderr_[n] = stderr
                self.ci95_[n] = ci
            else:
                estimates[n] = ParameterEstimate(n, entry.value, entry.unit, None, None, False, start[n], entry.tied_to)
        at_bound = [names[i] for i in range(len(names)) if best.active_mask.size and best.active_mask[i] != 0]
        if at_bound:
            warnings.append(f"{', '.join(at_bound)} ended at the search bound (start x/÷ {self.search_factor:g}); "
                            f"the interval assumes an interior optimum")
        preds = problem.predictions(best.x)
        fit_table: dict[str, dict[str, dict[str, float]]] = {}
        for i, (e, b) in enumerate(zip(experiments, problem.blocks)):
            key = _unique_key(fit_table, getattr(e, "name", "") or b.source)
            fit_table[key] = {c: channel_fit(preds[i][c], e.channels[c], b.sigma[c]) for c in b.channels}
        noise = {}
        for i, (e, b) in enumerate(zip(experiments, problem.blocks)):
            noise[_unique_key(noise, getattr(e, "name", "") or b.source)] = dict(b.sigma)
        solver_info = {
            "status": best.status,
            "iterations": int(iterations),
            "seconds": float(seconds),
            "name": "lm" if self.method == "lm" else "ipopt-gauss-newton",
            "cost": float(best.cost),
            "message": best.message,
            "n_evaluations": int(best.n_evaluations),
            "n_data": int(m),
            "n_segments": int(self.n_segments),
            "solves": int(runs),
            "starts": starts_summary,
            # the weights of the final solve [SI], so the residual can be re-evaluated (ipmc report)
            "noise_sigma": noise,
        }
        final = ipmc_opt.Parameters({n: _replace_entry(fitted.entries[n], estimates[n]) for n in ALL_PARAM_NAMES})
        self.params_ = final
        self.covariance_ = cov
        self.correlation_ = corr
        self.free_names_ = names
        self.solver_result_ = best
        self.problem_ = problem
        usable = bool(names) and bool(np.all(np.isfinite(best.jacobian)))
        ident = identifiability(best.jacobian, names, rtol=self.identifiability_rtol) if usable else None
        kinds = record_kinds(problem, best.jacobian, names, rtol=self.identifiability_rtol) if usable else {}
        self.result_ = IdentificationResult(parameters=estimates, fit=fit_table, solver=solver_info, warnings=list(warnings),
                                            free_names=names, covariance=cov, correlation=corr, noise_sigma=noise,
                                            identifiability=ident, record_kinds=kinds)

    def predict(self, experiments: Sequence) -> list[dict[str, np.ndarray]]:
        """Model output of the fitted parameters for each experiment's measured channels.

        Parameters
        ----------
        experiments : sequence of Experiment
            Records whose voltage and geometry drive the model.

        Returns
        -------
        list of dict
            ``{channel: array}`` [SI] per experiment.
        """
        if not hasattr(self, "params_"):
            raise InputError("IPMCIdentifier is not fitted yet; call fit(experiments) first")
        experiments = list(experiments)
        fitted = self.problem_.experiments
        if len(experiments) == len(fitted) and all(a is b for a, b in zip(experiments, fitted)):
            # The fitted records themselves (e.g. for the plot): the fit's own graphs give the same
            # outputs; a new problem would build another record graph (seconds and ~7 kB per sample).
            return self.problem_.predictions(self.solver_result_.x)
        return predict(self.params_, experiments, n_segments=int(self.n_segments))


#: A parameter whose Jacobian column in one kind's rows is below this fraction of that kind's largest
#: column (internal coordinates: relative changes for log-scaled parameters) is "not seen" by the kind.
_SEEN_SHARE = 1e-3


def record_kinds(problem: ResidualProblem, jacobian: np.ndarray, names: Sequence[str],
                 rtol: float = 1e-5) -> dict[str, dict[str, Any]]:
    """What each kind of record (actuation, sensing) determines, from the rows of the final Jacobian.

    For each kind present: the share of every free parameter's Fisher
    information (``sum J_ki^2`` over the kind's rows, over all rows) that the
    kind contributes; the parameters it does not see (Jacobian column below
    1e-3 of the kind's largest one); and
    the SVD of its own rows restricted to the parameters it sees
    (`identification.least_squares.identifiability`): the weak combinations
    it cannot determine, with the products and ratios of their members that
    stay determined along each of them (in log coordinates a weak direction
    ``v`` leaves ``a * b`` unchanged when ``v_a = -v_b`` and ``a / b`` when
    ``v_a = v_b``; pairs within 25 % are named).

    Parameters
    ----------
    problem : ResidualProblem
        The final residual problem (its blocks give the row ranges).
    jacobian : ndarray
        Stacked weighted Jacobian w.r.t. the internal coordinates.
    names : sequence of str
        Free parameter names (columns).
    rtol : float
        Relative singular-value threshold, as for the whole fit.

    Returns
    -------
    dict
        ``{kind: {"records", "information_share", "not_seen", "weak_combinations", "determined"}}``
        for ``"actuation"``, ``"sensing"`` and, when sensing records have
        different loads, ``"sensing, short circuit"`` / ``"sensing, open
        circuit"`` / ``"sensing, finite load"``; empty with a single kind of
        record.
    """
    names = list(names)
    J = np.asarray(jacobian, dtype=float)
    rows: dict[str, list[np.ndarray]] = {}
    loads: dict[str, list[np.ndarray]] = {}
    at = 0
    for b in problem.blocks:
        idx = np.arange(at, at + b.y_data.size)
        rows.setdefault(b.kind, []).append(idx)
        if b.kind == "sensing":
            load = "open circuit" if np.isinf(b.R_L) else ("short circuit" if b.R_L == 0 else "finite load")
            loads.setdefault(f"sensing, {load}", []).append(idx)
        at += b.y_data.size
    if len(rows) < 2 or not names:
        return {}
    if len(loads) > 1:  # each electrical boundary condition sees other combinations (short: charge, open: voltage)
        rows.update(loads)
    total = np.sum(J**2, axis=0)
    log = dict(zip(names, problem.coordinates.log))
    out: dict[str, dict[str, Any]] = {}
    for kind, idx in rows.items():
        Jk = J[np.concatenate(idx)]
        info = np.sum(Jk**2, axis=0)
        share = info / np.where(total > 0, total, 1.0)
        # seen: a relative change moves this kind's weighted residual by at least 1e-3 of what its
        # most visible parameter does (a kind-internal measure; the share says which kind dominates)
        norm = np.sqrt(info)
        seen = [n for n, c in zip(names, norm) if c > 0 and c >= _SEEN_SHARE * float(np.max(norm))]
        entry: dict[str, Any] = {"records": len(idx),
                                 "information_share": {n: float(f) for n, f in zip(names, share)},
                                 "not_seen": [n for n in names if n not in seen],
                                 "weak_combinations": [], "determined": []}
        if seen:
            cols = [names.index(n) for n in seen]
            ident = identifiability(Jk[:, cols], seen, rtol=rtol)
            entry["weak_combinations"] = [str(c) for c in ident.combinations]
            entry["determined"] = _determined_pairs(ident, seen, log)
        out[kind] = entry
    return out


def _determined_pairs(ident, seen: list[str], log: Mapping[str, bool]) -> list[str]:
    """Products ``a*b`` and ratios ``a/b`` of log-scaled members of weak combinations that every weak direction leaves unchanged."""
    dirs = []
    for combo in ident.combinations:
        # back from the column-scaled coordinates to the internal (log) ones, relative to the largest member
        v = {n: combo.coefficients[n] / ident.column_scale[seen.index(n)] for n in seen
             if log.get(n) and ident.column_scale[seen.index(n)] > 0}
        top = max((abs(v[n]) for n in combo.names if n in v), default=0.0)
        if top > 0:
            dirs.append(({n: x / top for n, x in v.items()}, [n for n in combo.names if n in v]))
    found: list[str] = []
    for _, members in dirs:
        for i, a in enumerate(members):
            for b in members[i + 1:]:
                for sign, text in ((1.0, f"{a}*{b}"), (-1.0, f"{a}/{b}")):
                    # a*b is unchanged along v when v_a + v_b = 0, a/b when v_a - v_b = 0 (25 % slack)
                    # (checked along every weak direction that involves a or b; the others do not move them
                    # enough for the data to notice)
                    if text not in found and all(abs(d[a] + sign * d[b]) <= 0.25 * max(abs(d[a]), abs(d[b]))
                                                 for d, m in dirs if a in m or b in m):
                        found.append(text)
    return found


def _replace_entry(entry, est: ParameterEstimate):
    from dataclasses import replace

    return replace(entry, value=float(est.value), free=bool(est.free))


def _unique_key(table: Mapping, key: str) -> str:
    if key not in table:
        return key
    k = 2
    while f"{key} ({k})" in table:
        k += 1
    return f"{key} ({k})"


def predict(params: Parameters, experiments: Sequence, n_segments: int = 10) -> list[dict[str, np.ndarray]]:
    """Simulate each experiment's measured channels with ``params``.

    Parameters
    ----------
    params : Parameters
        Full parameter set.
    experiments : sequence of Experiment
        Records (geometry, time, voltage, measured channels).
    n_segments : int, optional
        Model segments.

    Returns
    -------
    list of dict
        ``{channel: array}`` [SI] per experiment.
    """
    problem = ResidualProblem(list(experiments), params, [], n_segments=n_segments, sigma=[{c: 1.0 for c in e.channels} for e in experiments])
    return problem.predictions(np.zeros(0))


def validate(params: Parameters, experiments: Sequence, n_segments: int = 10) -> dict[str, dict[str, dict[str, float]]]:
    """NRMSE of the prediction of held-out experiments.

    Parameters
    ----------
    params : Parameters
        Identified parameter set.
    experiments : sequence of Experiment
        Held-out records.
    n_segments : int, optional
        Model segments.

    Returns
    -------
    dict
        ``{file: {channel: {"nrmse", "rms_over_sigma"}}}`` (RMS error over the
        data range; residual RMS over the noise sigma estimated from the record).
    """
    experiments = list(experiments)
    preds = predict(params, experiments, n_segments=n_segments)
    out: dict[str, dict[str, dict[str, float]]] = {}
    for e, pr in zip(experiments, preds):
        key = _unique_key(out, getattr(e, "name", "") or getattr(e, "source", "experiment"))
        out[key] = {c: channel_fit(pr[c], e.channels[c]) for c in pr}  # sigma estimated from the record
    return out
