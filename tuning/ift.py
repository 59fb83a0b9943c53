"""Iterative Feedback Tuning: classical (experiment-based) and algorithmic (CasADi AD).

Classical IFT (Hjalmarsson et al. 1998), one iteration at rho_i:

* 1-DOF: normal experiment r -> (y1, u1); gradient experiment r - y1 -> (y2, u2);
  est dy/drho = (1/C)(dC/drho) y2, est du/drho = (1/C)(dC/drho) u2.
* 2-DOF: r -> (y1, u1); repeat r -> (y2, u2); reference y1 -> (y3, u3);
  est dy/drho = (1/C_r)[(dC_r/drho) y2 - (dC_y/drho) y3], likewise for u.

The gradient estimate and Gauss-Newton matrix follow from
`tuning.criterion.criterion_gradient`; the step
``rho_{i+1} = rho_i - gamma R^-1 dJ/drho`` is taken as a box- and
trust-region-constrained QP (OSQP). Safeguards: bounds, trust region,
rejection of non-minimum-phase controllers (unstable filters) and of closed
loops unstable on the model, backtracking (halve gamma when the next normal
experiment shows J increased), saturation flags.

``gradient="algorithmic"`` replaces the gradient experiments by the exact
sensitivities of the CasADi closed loop (`tuning.closed_loop`); ``"hybrid"``
uses the measured normal experiment for the error and the model for the
sensitivities.
"""

from __future__ import annotations

import inspect
import json
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
import osqp
from scipy import sparse

from ipmc_opt import InputError

from .closed_loop import closed_loop
from .controllers import Controller, q_filter, q_from_z
from .criterion import CriterionGradient, CriterionSettings, criterion, criterion_gradient
from .plants import ExperimentData, as_rng, check_reference, check_same_dt

__all__ = ["IterationRecord", "IFTTuner", "ift_sensitivities", "ift_gradient", "constrained_step",
           "experiments_per_iteration"]


def _check_data(e: ExperimentData, what: str) -> None:
    for name in ("y", "u"):
        a = np.asarray(getattr(e, name), dtype=float)
        bad = np.flatnonzero(~np.isfinite(a))
        if bad.size:
            raise InputError(f"measured data of the {what} experiment (#{e.index}) has {name}[{bad[0]}] = "
                             f"{a[bad[0]]!r}: NaN/inf in measured data; check the sensor record")


def _first_not_none(*values):
    return next((v for v in values if v is not None), None)


def experiments_per_iteration(controller: Controller) -> int:
    """Plant experiments one classical IFT iteration needs (2 for 1-DOF, 3 for 2-DOF).

    Parameters
    ----------
    controller : Controller

    Returns
    -------
    int
    """
    return 3 if controller.two_dof else 2


def ift_sensitivities(controller: Controller, experiments: Sequence[ExperimentData],
                      free: Sequence[int] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """IFT estimates of dy/drho and du/drho by filtering the gradient experiments.

    Parameters
    ----------
    controller : Controller
        The controller the experiments ran with (minimum phase).
    experiments : sequence of ExperimentData
        1-DOF: (normal, gradient); 2-DOF: (normal, repeat, gradient with reference y1).
    free : sequence of int, optional
        Parameter indices to return (default all).

    Returns
    -------
    dy, du : ndarray
        Shape (N, n_free).
    """
    if not controller.is_minimum_phase():
        raise InputError(f"{controller!r} is not minimum phase (zeros {controller.zeros()}): the IFT filters "
                         "(1/C) dC/drho would be unstable; start from a minimum-phase controller")
    idx = list(range(len(controller.parameter_names))) if free is None else list(free)
    f = controller.gradient_filters_q()
    if controller.two_dof:
        if len(experiments) != 3:
            raise InputError(f"a 2-DOF controller needs 3 experiments per IFT iteration; got {len(experiments)}")
        _, e2, e3 = experiments
        dy = np.column_stack([q_filter(*f["C_r"][i], e2.y) - q_filter(*f["C_y"][i], e3.y) for i in idx])
        du = np.column_stack([q_filter(*f["C_r"][i], e2.u) - q_filter(*f["C_y"][i], e3.u) for i in idx])
    else:
        if len(experiments) != 2:
            raise InputError(f"a 1-DOF controller needs 2 experiments per IFT iteration; got {len(experiments)}")
        e2 = experiments[1]
        dy = np.column_stack([q_filter(*f["C_y"][i], e2.y) for i in idx])
        du = np.column_stack([q_filter(*f["C_y"][i], e2.u) for i in idx])
    return dy, du


def ift_gradient(controller: Controller, experiments: Sequence[ExperimentData], y_d=None, weight_u: float = 0.0,
                 L_y=None, L_u=None, window=None, free: Sequence[int] | None = None,
                 settings: CriterionSettings | None = None) -> CriterionGradient:
    """Classical IFT estimate of J, dJ/drho and the Gauss-Newton matrix.

    Parameters
    ----------
    controller : Controller
    experiments : sequence of ExperimentData
        As in `ift_sensitivities`; the first is the normal experiment.
    y_d : array_like, optional
        Desired output (None: 0).
    weight_u, L_y, L_u, window, settings
        Criterion settings (see `tuning.criterion.criterion`).
    free : sequence of int, optional
        Parameter indices to differentiate (default all).

    Returns
    -------
    CriterionGradient
    """
    for k, e in enumerate(experiments):
        _check_data(e, "normal" if k == 0 else "gradient")
    dy, du = ift_sensitivities(controller, experiments, free)
    e1 = experiments[0]
    return criterion_gradient(e1.y, e1.u, y_d, dy, du, weight_u, L_y, L_u, window, settings)


def constrained_step(gradient: np.ndarray, gauss_newton: np.ndarray, gamma: float, lower: np.ndarray,
                     upper: np.ndarray) -> np.ndarray:
    """Gauss-Newton step as a box-constrained QP (OSQP).

    Solves ``min_d 1/2 d^T R d + gamma g^T d`` subject to ``lower <= d <= upper``;
    without active constraints this is ``d = -gamma R^-1 g`` exactly.

    Parameters
    ----------
    gradient : ndarray
        g = dJ/drho.
    gauss_newton : ndarray
        R (symmetric positive semi-definite).
    gamma : float
        Step size.
    lower, upper : ndarray
        Bounds on the step (``-inf``/``inf`` allowed), ``lower <= 0 <= upper``.

    Returns
    -------
    ndarray
        The step d.
    """
    g = np.asarray(gradient, dtype=float)
    R = np.asarray(gauss_newton, dtype=float)
    n = g.size
    scale = np.sqrt(np.maximum(np.diag(R), 0.0))
    scale[scale == 0] = 1.0
    # Scaled variables z = scale*d give unit-diagonal R: OSQP's tolerances then mean the same for every rho.
    Rs = R / np.outer(scale, scale) + 1e-12 * np.eye(n)
    gs = gamma * g / scale
    zs = -np.linalg.solve(Rs, gs)
    lo = np.asarray(lower, float) * scale
    hi = np.asarray(upper, float) * scale
    if np.all(zs >= lo) and np.all(zs <= hi):
        return zs / scale
    solver = osqp.OSQP()
    opts = dict(P=sparse.csc_matrix(np.triu(Rs)), q=gs, A=sparse.identity(n, format="csc"),
                l=np.maximum(lo, -1e30), u=np.minimum(hi, 1e30), eps_abs=1e-12, eps_rel=1e-12,
                max_iter=20000, verbose=False)
    try:  # osqp >= 1.0 renamed the option
        solver.setup(polishing=True, **opts)
    except (TypeError, ValueError):
        solver = osqp.OSQP()
        solver.setup(polish=True, **opts)
    try:
        res = solver.solve(raise_error=False)
    except TypeError:
        res = solver.solve()
    z = np.asarray(res.x, dtype=float)
    if not np.all(np.isfinite(z)):
        raise RuntimeError(f"OSQP failed on the step QP (status {res.info.status})")
    return np.clip(z, lo, hi) / scale


@dataclass
class IterationRecord:
    """One IFT iteration.

    Attributes
    ----------
    iteration : int
        0-based iteration number (the final evaluation has the next number).
    parameters : ndarray
        Controller parameters rho_i the iteration started from (all parameters).
    criterion : float
        J(rho_i) measured in the normal experiment (model value when no
        experiment was run).
    gradient : ndarray or None
        dJ/drho over the free parameters (estimate or exact).
    gauss_newton : ndarray or None
        Gauss-Newton matrix R.
    step : ndarray or None
        Change of the parameters to the next iterate (all parameters; zeros
        for fixed ones). After ``"backtracked"`` it is the move from the
        rejected point to the retry (a halved step from the last accepted one).
    gamma : float
        Step size used.
    experiments_used : int
        Plant experiments run in this iteration.
    experiments_total : int
        Cumulative plant experiments after this iteration.
    flags : list of str
        E.g. ``"saturated"``, ``"backtracked"``, ``"rejected_unstable"``,
        ``"rejected_nonminimum_phase"``, ``"step_rejected"``,
        ``"final_evaluation"``, ``"reverted"``.
    model_criterion : float or None
        J on the model (algorithmic/hybrid routes).
    """

    iteration: int
    parameters: np.ndarray
    criterion: float
    gradient: np.ndarray | None
    gauss_newton: np.ndarray | None
    step: np.ndarray | None
    gamma: float
    experiments_used: int
    experiments_total: int
    flags: list = field(default_factory=list)
    model_criterion: float | None = None

    def to_dict(self) -> dict:
        """JSON-ready dict."""
        def conv(v):
            return None if v is None else np.asarray(v, float).tolist()
        return {"iteration": self.iteration, "parameters": conv(self.parameters), "criterion": self.criterion,
                "gradient": conv(self.gradient), "gauss_newton": conv(self.gauss_newton), "step": conv(self.step),
                "gamma": self.gamma, "experiments_used": self.experiments_used,
                "experiments_total": self.experiments_total, "flags": list(self.flags),
                "model_criterion": self.model_criterion}


class IFTTuner:
    """Tune a fixed-structure controller by Iterative Feedback Tuning.

    Parameters
    ----------
    plant : object
        Experiment interface: ``.dt`` and ``run(reference, controller, rng=None)``
        (`DiscretePlant`, `IPMCPlant`, a virtual rig, a real rig driver).
    controller : Controller
        Starting controller (stable closed loop; minimum phase for classical IFT).
    reference : array_like
        Reference r of the normal experiment (N samples).
    reference_model : (num, den), optional
        Desired closed loop T_d in powers of z; y_d = T_d r. None: y_d = 0
        (disturbance rejection).
    weight_u : float, optional
        Input weight lambda in the criterion.
    L_y, L_u : (num, den), optional
        Weighting filters in powers of z.
    window : optional
        Samples of the criterion sum (see `tuning.criterion.window_mask`).
    step_size : float, optional
        gamma (default 1: the Gauss-Newton step).
    gradient : {"classical", "algorithmic", "hybrid"}, optional
        Gradient route: experiments, CasADi closed loop on the model, or model
        sensitivities along the measured normal experiment.
    bounds : dict or (lower, upper), optional
        Bounds on the parameters: ``{name: (lo, hi)}`` or two arrays over all
        `parameter_names`.
    trust_region : float or array_like, optional
        Largest step per iteration: a float is relative (|d_i| <= t *
        max(|rho_i|, |rho_0,i|)), an array gives absolute limits per parameter.
    backtracking : bool, optional
        Halve gamma and retry from the previous parameters when the next normal
        experiment shows J increased (default True).
    model : object, optional
        Model for the stability checks and the algorithmic/hybrid routes
        (anything with ``is_closed_loop_stable`` / ``closed_loop_model``); by
        default the plant itself when it provides them.
    free : sequence of str, optional
        Names of the parameters to tune (default all).
    measure_on_plant : bool, optional
        Algorithmic route: run the normal experiment on the plant every
        iteration (default True); False tunes purely on the model and only
        the final evaluation touches the plant.
    max_halvings : int, optional
        Halvings of a rejected step before it is dropped (default 8).
    seed : int or numpy.random.Generator, optional
        Noise source passed to the plant's experiments.
    rng : numpy.random.Generator, optional
        Generator to use instead of ``seed`` (shared across tuners).

    Attributes
    ----------
    controller_ : Controller
        Tuned controller.
    history_ : list of IterationRecord
    criterion_ : float
        Criterion of ``controller_`` measured in the final evaluation.
    experiments_ : int
        Plant experiments used in total.
    initial_criterion_ : float
        Criterion at the starting controller.
    """

    def __init__(self, plant, controller: Controller, reference, reference_model=None, weight_u: float = 0.0,
                 L_y=None, L_u=None, window=None, step_size: float = 1.0, gradient: str = "classical",
                 bounds=None, trust_region=None, backtracking: bool = True, model=None,
                 free: Sequence[str] | None = None, measure_on_plant: bool = True, max_halvings: int = 8,
                 seed=None, rng=None) -> None:
        self.plant = plant
        self.controller = controller
        self.reference = reference
        self.reference_model = reference_model
        self.weight_u = weight_u
        self.L_y = L_y
        self.L_u = L_u
        self.window = window
        self.step_size = step_size
        self.gradient = gradient
        self.bounds = bounds
        self.trust_region = trust_region
        self.backtracking = backtracking
        self.model = model
        self.free = free
        self.measure_on_plant = measure_on_plant
        self.max_halvings = max_halvings
        self.seed = seed
        self.rng = rng
        self._validate()

    # ---- configuration checks ---------------------------------------------------------
    def _validate(self) -> None:
        if not isinstance(self.controller, Controller):
            raise InputError(f"controller must be a tuning controller (PI, PID, PID2DOF, LinearController); "
                             f"got {type(self.controller).__name__}")
        if not hasattr(self.plant, "run") or not hasattr(self.plant, "dt"):
            raise InputError(f"plant {type(self.plant).__name__} needs .dt and .run(reference, controller)")
        check_same_dt(self.plant, self.controller)
        if self.model is not None and hasattr(self.model, "dt"):
            check_same_dt(self.model, self.controller)
        self._r = check_reference(self.reference)
        if self.reference_model is None:
            self._yd = None
        else:
            try:
                num, den = self.reference_model
            except (TypeError, ValueError):
                raise InputError(f"reference_model = {self.reference_model!r} must be (num, den) in powers of z "
                                 "or None") from None
            self._yd = q_filter(*q_from_z(num, den, name="reference_model"), self._r)
        self._settings = CriterionSettings(self.weight_u, self.L_y, self.L_u, self.window)
        if self.gradient not in ("classical", "algorithmic", "hybrid"):
            raise InputError(f"gradient = {self.gradient!r}; choose 'classical', 'algorithmic' or 'hybrid'")
        try:
            gamma = float(self.step_size)
        except (TypeError, ValueError):
            raise InputError(f"step_size = {self.step_size!r} is not a number") from None
        if not 0.0 < gamma < np.inf:
            raise InputError(f"step_size = {self.step_size!r} is out of range; gamma must be finite and > 0")
        if not isinstance(self.max_halvings, (int, np.integer)) or self.max_halvings < 0:
            raise InputError(f"max_halvings = {self.max_halvings!r} must be an integer >= 0")
        names = self.controller.parameter_names
        if self.free is None:
            self._free = list(range(len(names)))
        else:
            unknown = [n for n in self.free if n not in names]
            if unknown or not list(self.free):
                raise InputError(f"free = {list(self.free)!r}: choose a non-empty subset of {names}")
            self._free = [names.index(n) for n in self.free]
        self._lower, self._upper = self._parse_bounds(names)
        rho0 = self.controller.parameters
        if np.any(rho0 < self._lower) or np.any(rho0 > self._upper):
            raise InputError(f"the starting parameters {dict(zip(names, rho0))} lie outside the bounds")
        self._trust = self._parse_trust(rho0)

    def _parse_bounds(self, names):
        n = len(names)
        lo, hi = np.full(n, -np.inf), np.full(n, np.inf)
        b = self.bounds
        if b is None:
            return lo, hi
        if isinstance(b, dict):
            for k, v in b.items():
                if k not in names:
                    raise InputError(f"bounds name {k!r} is not a parameter; choose from {names}")
                try:
                    lo[names.index(k)], hi[names.index(k)] = (float(x) for x in v)
                except (TypeError, ValueError):
                    raise InputError(f"bounds[{k!r}] = {v!r} must be a (lower, upper) pair") from None
        else:
            try:
                lo_in, hi_in = b
                lo = np.asarray(lo_in, float) * np.ones(n)
                hi = np.asarray(hi_in, float) * np.ones(n)
            except (TypeError, ValueError):
                raise InputError(f"bounds = {b!r} must be {{name: (lo, hi)}} or (lower, upper) arrays of "
                                 f"{n} values") from None
        if np.any(np.isnan(lo)) or np.any(np.isnan(hi)) or np.any(lo > hi):
            raise InputError(f"bounds = {b!r}: every lower bound must be <= its upper bound")
        return lo, hi

    def _parse_trust(self, rho0):
        t = self.trust_region
        if t is None:
            return None
        arr = np.asarray(t, dtype=float)
        if np.any(~np.isfinite(arr)) or np.any(arr <= 0):
            raise InputError(f"trust_region = {t!r} must be positive and finite")
        if arr.ndim == 0:
            return ("relative", float(arr), np.abs(rho0))
        if arr.shape != rho0.shape:
            raise InputError(f"trust_region has {arr.size} values; give one per parameter ({rho0.size}) or a float")
        return ("absolute", arr, None)

    # ---- helpers ----------------------------------------------------------------------
    def _checker(self):
        for cand in (self.model, self.plant):
            if cand is not None and hasattr(cand, "is_closed_loop_stable"):
                return cand
        return None

    def _sim_model(self):
        cand = self.model if self.model is not None else self.plant
        if not hasattr(cand, "closed_loop_model"):
            raise InputError(f"gradient = {self.gradient!r} needs a plant model with closed_loop_model() "
                             f"({type(cand).__name__} has none): pass model=DiscretePlant(...) or IPMCPlant(...)")
        return cand

    def _experiment(self, reference, controller, kind: str) -> ExperimentData:
        run = self.plant.run
        try:
            params = inspect.signature(run).parameters
            accepts = "experiment" in params or any(p.kind == p.VAR_KEYWORD for p in params.values())
        except (TypeError, ValueError):
            accepts = False
        kw = {"experiment": kind} if accepts else {}
        e = run(reference, controller, rng=self._rng, **kw)
        self._count += 1
        _check_data(e, kind)
        return e

    def _step_box(self, rho):
        lo = self._lower - rho
        hi = self._upper - rho
        if self._trust is not None:
            mode, val, ref = self._trust
            lim = val * np.maximum(np.abs(rho), ref) if mode == "relative" else val
            lim = np.where(lim > 0, lim, np.inf)
            lo, hi = np.maximum(lo, -lim), np.minimum(hi, lim)
        f = self._free
        return lo[f], hi[f]

    def _admissible(self, ctrl: Controller) -> str | None:
        if self.gradient == "classical" and not ctrl.is_minimum_phase():
            return "rejected_nonminimum_phase"
        chk = self._checker()
        if chk is not None and not chk.is_closed_loop_stable(ctrl):
            return "rejected_unstable"
        return None

    def _propose(self, rho, grad, R, gamma, flags):
        """Constrained step from rho, halving gamma until the controller is admissible."""
        lo, hi = self._step_box(rho)
        for _ in range(self.max_halvings + 1):
            d = np.zeros_like(rho)
            d[self._free] = constrained_step(grad, R, gamma, lo, hi)
            cand = self.controller.with_parameters(rho + d)
            why = self._admissible(cand)
            if why is None:
                return cand, d, gamma
            if why not in flags:
                flags.append(why)
            gamma *= 0.5
        flags.append("step_rejected")
        return self.controller.with_parameters(rho), np.zeros_like(rho), gamma

    def _model_gradient(self, ctrl: Controller, measured: ExperimentData | None):
        res = self._loop.simulate(ctrl.parameters, self._r, v=self._v_det, d=self._d_det, sensitivities=True)
        dy, du = res.dy[:, self._free], res.du[:, self._free]
        if measured is None or self.gradient == "algorithmic":
            cg = criterion_gradient(res.y, res.u, self._yd, dy, du, settings=self._settings)
        else:  # hybrid: measured error, model sensitivities
            cg = criterion_gradient(measured.y, measured.u, self._yd, dy, du, settings=self._settings)
        model_J = criterion(res.y, res.u, self._yd, settings=self._settings)
        return cg, model_J

    # ---- the iteration ----------------------------------------------------------------
    def fit(self, iterations: int = 10) -> "IFTTuner":
        """Run ``iterations`` IFT iterations, then one final normal experiment.

        Parameters
        ----------
        iterations : int, optional
            Number of gradient iterations (default 10).

        Returns
        -------
        IFTTuner
            self, with ``controller_``, ``history_``, ``criterion_``, ``experiments_``.
        """
        if not isinstance(iterations, (int, np.integer)) or iterations < 0:
            raise InputError(f"iterations = {iterations!r} must be an integer >= 0")
        self._validate()
        self._rng = as_rng(self.rng if self.rng is not None else self.seed)
        self._count = 0
        ctrl = self.controller
        if self.gradient == "classical" and not ctrl.is_minimum_phase():
            raise InputError(f"the starting controller {ctrl!r} is not minimum phase (zeros {ctrl.zeros()}); the "
                             "IFT gradient filters (1/C) dC/drho would be unstable - choose gains with zeros inside "
                             "the unit circle")
        chk = self._checker()
        if chk is not None and not chk.is_closed_loop_stable(ctrl):
            raise InputError(f"the starting controller {ctrl!r} gives an unstable closed loop on the model; "
                             "start from a stabilising controller (e.g. smaller gains)")
        model_route = self.gradient in ("algorithmic", "hybrid")
        if model_route:
            sm = self._sim_model()
            self._loop = closed_loop(sm, ctrl, self._r.size)
            # Deterministic loads: the model's own, else the plant's (the engineer applies them on the rig).
            self._v_det = _first_not_none(getattr(sm, "disturbance", None), getattr(self.plant, "disturbance", None))
            self._d_det = _first_not_none(getattr(sm, "input_disturbance", None),
                                          getattr(self.plant, "input_disturbance", None))
        measure = (not model_route) or self.gradient == "hybrid" or self.measure_on_plant
        history: list[IterationRecord] = []
        prev = None  # (rho, J, grad, R) of the last accepted iterate
        gamma = float(self.step_size)
        for it in range(iterations + 1):
            final = it == iterations
            flags: list[str] = ["final_evaluation"] if final else []
            before = self._count
            rho = ctrl.parameters
            e1 = None
            model_J = None
            if measure or final:
                e1 = self._experiment(self._r, ctrl, "normal")
                if e1.saturated:
                    flags.append("saturated")
                J = criterion(e1.y, e1.u, self._yd, settings=self._settings)
            cg = None
            if model_route and not final:
                cg, model_J = self._model_gradient(ctrl, e1 if self.gradient == "hybrid" else None)
                if e1 is None:
                    J = model_J
            # Increase beyond rounding (relative to the starting criterion) triggers backtracking.
            if (self.backtracking and prev is not None and J > prev[1] + 1e-12 * abs(history[0].criterion)
                    and (measure or not final)):
                flags.append("backtracked")
                if final:
                    flags.append("reverted")
                    history.append(IterationRecord(it, rho, J, None, None, None, gamma, self._count - before,
                                                   self._count, flags, model_J))
                    ctrl = self.controller.with_parameters(prev[0])
                    J = prev[1]
                    break
                gamma *= 0.5
                p_rho, _, p_grad, p_R = prev
                ctrl, _, gamma = self._propose(p_rho, p_grad, p_R, gamma, flags)
                # The step recorded is the move from this (rejected) point to the retry.
                history.append(IterationRecord(it, rho, J, None, None, ctrl.parameters - rho, gamma,
                                               self._count - before, self._count, flags, model_J))
                continue
            if final:
                history.append(IterationRecord(it, rho, J, None, None, None, gamma, self._count - before,
                                               self._count, flags, model_J))
                break
            if cg is None:
                exps = [e1]
                if ctrl.two_dof:
                    exps.append(self._experiment(self._r, ctrl, "gradient"))
                    exps.append(self._experiment(e1.y, ctrl, "gradient"))
                else:
                    exps.append(self._experiment(self._r - e1.y, ctrl, "gradient"))
                if any(e.saturated for e in exps[1:]) and "saturated" not in flags:
                    flags.append("saturated")
                cg = ift_gradient(ctrl, exps, self._yd, free=self._free, settings=self._settings)
            prev = (rho, J, cg.gradient, cg.gauss_newton)
            gamma = float(self.step_size)
            ctrl, d, gamma_used = self._propose(rho, cg.gradient, cg.gauss_newton, gamma, flags)
            history.append(IterationRecord(it, rho, J, cg.gradient, cg.gauss_newton, d, gamma_used,
                                           self._count - before, self._count, flags, model_J))
        self.controller_ = ctrl
        self.history_ = history
        self.criterion_ = float(J)
        self.experiments_ = self._count
        self.initial_criterion_ = float(history[0].criterion)
        return self

    # ---- reporting --------------------------------------------------------------------
    def to_dict(self) -> dict:
        """JSON-ready summary: settings, initial/final criterion, controller, history."""
        self._fitted()
        return {"gradient": self.gradient, "initial_criterion": self.initial_criterion_,
                "final_criterion": self.criterion_, "experiments": self.experiments_,
                "controller": self.controller_.to_dict(),
                "flags": sorted({f for h in self.history_ for f in h.flags}),
                "history": [h.to_dict() for h in self.history_]}

    def to_json(self, indent: int = 2) -> str:
        """`to_dict` as a JSON string."""
        return json.dumps(self.to_dict(), indent=indent)

    def _fitted(self) -> None:
        if not hasattr(self, "history_"):
            raise InputError("the tuner has not been fitted yet; call fit(iterations) first")

    def __str__(self) -> str:
        if not hasattr(self, "history_"):
            return f"IFTTuner({self.gradient}, not fitted)"
        names = self.controller.parameter_names
        lines = [f"IFT ({self.gradient}) on {type(self.plant).__name__}: {len(self.history_) - 1} iterations, "
                 f"{self.experiments_} plant experiments",
                 f"  criterion  {self.initial_criterion_:.6g} -> {self.criterion_:.6g}"]
        for n, v0, v in zip(names, self.controller.parameters, self.controller_.parameters):
            lines.append(f"  {n:<6} {v0:12.6g} -> {v:12.6g}")
        flags = sorted({f for h in self.history_ for f in h.flags} - {"final_evaluation"})
        lines.append("  flags: " + (", ".join(flags) if flags else "none"))
        return "\n".join(lines)
