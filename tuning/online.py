"""Online IFT on a periodic reference: consecutive periods as the IFT experiments.

A device that runs a periodic task (the micropump's membrane strokes) can be
tuned while it works: the loop never stops, and one gain update uses
consecutive periods of the running loop at fixed gains rho_i:

1. **normal** period A: reference r -> y_A, u_A (J_i is measured here);
2. **gradient** period B: reference r + (r - y_A) -> y_B, u_B: the periodic
   task continues with the IFT excitation ``e = r - y_A`` superposed;
3. **normal** period C: reference r -> y_C, u_C.

For a linear loop in periodic steady state, ``y_B - y_C`` is the response of
the loop to e (the periodic response to r cancels), i.e. the classical
gradient experiment; C's noise is independent of A's, so the estimate
``(1/C)(dC/drho) (y_B - y_C)`` is unbiased. (Subtracting A instead would
correlate the estimate's noise with the error's and bias it.)

**2-DOF controllers** (``u = C_r r - C_y y``, e.g. `PID2DOF`: the feedback
and the set-point part retuned together) need the classical 2-DOF
experiments (Hjalmarsson et al. 1998): a repeat at r and a run with the
measured output as reference. Online, period B runs the reference ``y_A``
(close to r while the loop tracks, so the task carries on) and C repeats r:
``dy/drho = (1/C_r) [(dC_r/drho) y_C - (dC_y/drho) y_B]``, likewise for u.
For an LTI loop in periodic steady state ``y_B = G S C_r y_A`` and
``y_C = G S C_r r``, so this is exactly ``G S (dC_r/drho r - dC_y/drho y)``,
the derivative of the periodic output; both periods carry noise independent
of A's.

Slow loop modes leave tails across period boundaries: the response to e
spills from B into C, and a gain change leaves a transient in the next A.
With ``settle_periods = s > 0`` each update runs ``s`` settling periods after
the gain change, repeats B ``1 + s`` times (the last is then periodic in
``r + e``) and runs ``s`` settling periods before C: ``S^s A B^(1+s) S^s C``.
For an LTI loop whose transients die out within ``s`` periods the estimate
is then the exact gradient of the periodic-steady-state criterion. ``s = 0``
(3 periods per update) is cheaper and approximate for loops much faster
than the period.

The step is the damped, box- and trust-region-constrained Gauss-Newton step
of the shared tuner core (`tuning.tuner`), checked for minimum phase (the
(1/C) filters above need it) and closed-loop stability on the model before
the new gains take over at a period boundary; an inadmissible proposal only
raises the damping and costs no period.
The controller's memory is kept across the gain change (bumpless: only its
coefficients change), and the plant state carries on from period to period,
so a slowly drifting plant (a drying strip) is tracked as it drifts.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from ipmc_opt import InputError
from ipmc_opt.api import renamed_keywords
from ipmc_opt.fileio import JSONResultMixin
from ipmc_opt.progress import report_step

from .controllers import Controller, q_filter, q_from_z
from .criterion import CriterionSettings, criterion, criterion_gradient
from .plants import check_reference, check_same_dt
from .tuner import TunerCore, check_real, check_reference_model, resolve_random_state

__all__ = ["OnlineIFT", "OnlineRecord"]

#: Periods of the periodic extension the gradient filters run over (their transient dies out).
_FILTER_PERIODS = 4


@dataclass
class OnlineRecord:
    """One online gain update (its periods run at fixed gains).

    Attributes
    ----------
    update : int
        0-based update number.
    time : float
        Plant clock at the start of the update [s] (periods run so far times the period).
    parameters : ndarray
        Controller parameters during the update's periods.
    criterion : float
        J of the first normal period (A).
    criterion_repeat : float
        J of the second normal period (C).
    gradient : ndarray or None
        IFT gradient estimate (None when the update was a backtrack).
    step : ndarray
        Parameter change applied after the update.
    gamma : float
        Step size used.
    periods_total : int
        Periods run so far (including warm-up).
    flags : list of str
        ``"saturated"``, ``"backtracked"``, ``"rejected_unstable"``,
        ``"rejected_nonminimum_phase"``, ``"step_rejected"``.
    """

    update: int
    time: float
    parameters: np.ndarray
    criterion: float
    criterion_repeat: float
    gradient: np.ndarray | None
    step: np.ndarray
    gamma: float
    periods_total: int
    flags: list = field(default_factory=list)

    def to_dict(self) -> dict:
        """JSON-ready dict."""
        return {"update": self.update, "time_s": self.time, "parameters": np.asarray(self.parameters).tolist(),
                "criterion": self.criterion, "criterion_repeat": self.criterion_repeat,
                "gradient": None if self.gradient is None else np.asarray(self.gradient).tolist(),
                "step": np.asarray(self.step).tolist(), "gamma": self.gamma,
                "periods_total": self.periods_total, "flags": list(self.flags)}


class _Running:
    """A controller whose runner persists across periods and gain changes (bumpless)."""

    def __init__(self, controller: Controller) -> None:
        self.dt = controller.dt
        self.controller = controller
        self.runner = controller.start()

    def start(self):
        return self.runner

    def retune(self, controller: Controller) -> None:
        # Same structure (fixed denominator): only the numerator coefficients change,
        # the past r, y, u the runner holds carry over.
        self.runner.nr, self.runner.ny = controller.numerators_q()
        self.controller = controller


class OnlineIFT(TunerCore, JSONResultMixin):
    """Online Iterative Feedback Tuning of a 1-DOF or 2-DOF controller on a periodic reference.

    Parameters
    ----------
    plant : IPMCPlant-like
        Needs ``dt`` and ``run(reference, controller, rng=None, experiment=..., initial_state=...)``
        returning `ExperimentData` with ``final_state`` (`IPMCPlant`, `VirtualRig`).
    controller : Controller
        Starting controller (minimum phase, stabilising): 1-DOF, or 2-DOF
        (`PID2DOF`, ...; all its parameters, feedback and set-point part, are
        tuned, see the module notes for the periods it needs).
    period_reference : array_like
        One period of the reference (N samples); it repeats.
    reference_model : (num, den), optional
        Desired loop T_d in powers of z; y_d is its periodic steady-state
        response to the reference (filtered over a few periods). None: y_d = r.
    weight_u : float, optional
        Input weight lambda.
    window : optional
        Samples of a period the criterion sums over (see `tuning.criterion.window_mask`).
    step_size : float, optional
        gamma (default 0.5: half Gauss-Newton steps, a cautious choice while running).
    bounds : dict, optional
        ``{name: (lo, hi)}`` parameter bounds.
    trust_region : float, optional
        Largest relative parameter change per update (default 0.3).
    model : object, optional
        Model with ``is_closed_loop_stable(controller)`` for the stability check.
    warmup_periods : int, optional
        Periods at the starting gains before the first update (default 1).
    settle_periods : int, optional
        Settling periods s per update (default 0: A, B, C; see the module notes).
    backtracking : bool, optional
        Halve gamma and return to the previous gains when J of the first period
        at the new gains exceeds, by more than ``backtrack_tolerance``
        (relative), J of the last period at the previous gains (default True).
        Comparing adjacent periods keeps plant drift from triggering it.
    backtrack_tolerance : float, optional
        Relative rise of J tolerated before backtracking (default 0.1: the plant drifts).
    random_state : int or numpy.random.Generator, optional
        Noise source of the plant's periods.
    seed : int, optional
        Deprecated alias of ``random_state``.

    Attributes
    ----------
    controller_ : Controller
        Gains at the end.
    history_ : list of OnlineRecord
    periods_ : int
        Periods run (plant experiments).
    criterion_trace_ : ndarray
        J of every period run at a normal reference, in order.
    normal_periods_ : list of int
        0-based period number of each entry of ``criterion_trace_``.
    status_ : str
        ``"max_iterations"`` (all updates run) or ``"stalled"`` (no admissible step).
    """

    def __init__(self, plant, controller: Controller, period_reference: Sequence[float], reference_model=None,
                 weight_u: float = 0.0, window=None, step_size: float = 0.5, bounds: dict | None = None,
                 trust_region: float = 0.3, model=None, warmup_periods: int = 1, settle_periods: int = 0, backtracking: bool = True,
                 backtrack_tolerance: float = 0.1, random_state=None, seed=None) -> None:
        self.plant = plant
        self.controller = controller
        self.period_reference = period_reference
        self.reference_model = reference_model
        self.weight_u = weight_u
        self.window = window
        self.step_size = step_size
        self.bounds = bounds
        self.trust_region = trust_region
        self.model = model
        self.warmup_periods = warmup_periods
        self.settle_periods = settle_periods
        self.backtracking = backtracking
        self.backtrack_tolerance = backtrack_tolerance
        self.random_state = random_state
        self.seed = seed

    def _validate(self) -> None:
        if not isinstance(self.controller, Controller):
            raise InputError("online IFT tunes a tuning controller (PI, PID, PID2DOF, LinearController); "
                             f"got {type(self.controller).__name__}")
        check_same_dt(self.plant, self.controller)
        self._r = check_reference(self.period_reference, "period_reference")
        self._settings = CriterionSettings(self.weight_u, None, None, self.window)
        check_real("period_reference", self.period_reference)
        if self.reference_model is None:
            self._yd = self._r.copy()
        else:
            b, a = q_from_z(*check_reference_model(self.reference_model), name="reference_model")
            # Periodic steady state of T_d: filter several periods, keep the last.
            reps = 6
            self._yd = q_filter(b, a, np.tile(self._r, reps))[-self._r.size:]
        check_real("step_size", self.step_size)
        try:
            gamma = float(self.step_size)
        except (TypeError, ValueError):
            raise InputError(f"step_size = {self.step_size!r} is not a number") from None
        if not 0 < gamma < np.inf:
            raise InputError(f"step_size = {self.step_size!r} must be finite and > 0")
        if not (isinstance(self.trust_region, (int, float)) and 0 < self.trust_region < np.inf):
            raise InputError(f"trust_region = {self.trust_region!r} must be a positive relative step limit")
        if not isinstance(self.warmup_periods, (int, np.integer)) or self.warmup_periods < 0:
            raise InputError(f"warmup_periods = {self.warmup_periods!r} must be an integer >= 0")
        if not isinstance(self.settle_periods, (int, np.integer)) or self.settle_periods < 0:
            raise InputError(f"settle_periods = {self.settle_periods!r} must be an integer >= 0")
        if self.bounds is not None and not isinstance(self.bounds, dict):
            raise InputError(f"bounds = {self.bounds!r} must be {{name: (lo, hi)}}")
        self._setup_core(self.controller, self.bounds, self.trust_region)
        self._free = list(range(len(self.controller.parameter_names)))

    # ---- running -----------------------------------------------------------------------
    def _period(self, reference, kind: str):
        e = self.plant.run(reference, self._loop, rng=self._rng, experiment=kind, initial_state=self._state)
        self._state = e.final_state
        self.periods_ += 1
        for name in ("y", "u"):
            a = np.asarray(getattr(e, name), float)
            if not np.all(np.isfinite(a)):
                raise InputError(f"measured data of period {self.periods_} has non-finite {name}; check the sensor")
        return e

    @property
    def y_desired(self) -> np.ndarray:
        """Desired output over one period (periodic steady state of T_d, or r)."""
        return self._yd.copy()

    def _normal(self, trace: list):
        """Run one normal period; log its criterion and its period number."""
        e = self._period(self._r, "normal")
        trace.append(self._J(e))
        self.normal_periods_.append(self.periods_ - 1)
        return e

    def _J(self, e) -> float:
        return criterion(e.y, e.u, self._yd, settings=self._settings)

    def _propose_online(self, rho, grad, R, gamma, flags):
        # The (1/C) gradient filters of the periods need minimum-phase controllers.
        cand, d, _ = self._propose(rho, grad, R, gamma, 0.0, flags, self._free, True, self.model, 8)
        if cand is None:
            if self.status_ != "stalled":
                self._declare_stall("OnlineIFT", "no admissible gain update: " + self._stall_cause())
            return self.controller.with_parameters(rho), np.zeros_like(rho)
        return cand, d

    @renamed_keywords(updates="max_iter")
    def fit(self, max_iter: int = 5) -> "OnlineIFT":
        """Run the loop for ``max_iter`` gain updates (``3 + 3 s`` periods each) after the warm-up.

        Parameters
        ----------
        max_iter : int, optional
            Number of gain updates (>= 0); ``updates=`` is its deprecated alias.

        Returns
        -------
        OnlineIFT
            self, with ``controller_``, ``history_``, ``periods_``, ``criterion_trace_``.
        """
        updates = max_iter
        if not isinstance(updates, (int, np.integer)) or updates < 0:
            raise InputError(f"max_iter = {updates!r} must be an integer >= 0 (the number of gain updates)")
        self._validate()
        self._rng = resolve_random_state(self.random_state, self.seed, None, "OnlineIFT")
        self._reset_status()
        self._state = None
        self.periods_ = 0
        ctrl = self.controller
        if not ctrl.is_minimum_phase():
            raise InputError(f"the starting controller {ctrl!r} is not minimum phase; the IFT filters would be unstable")
        if self.model is not None and not self.model.is_closed_loop_stable(ctrl):
            raise InputError(f"the starting controller {ctrl!r} gives an unstable loop on the model")
        self._loop = _Running(ctrl)
        trace = []
        t0 = float(getattr(self.plant, "clock", 0.0))
        self.normal_periods_ = []
        for _ in range(self.warmup_periods):
            self._normal(trace)
        history: list[OnlineRecord] = []
        prev = None  # (rho, J, grad, R) of the last accepted update
        gamma = float(self.step_size)
        period_s = self._r.size * self.plant.dt
        for it in range(updates):
            flags: list[str] = []
            rho = ctrl.parameters
            start = t0 + self.periods_ * period_s
            ns = int(self.settle_periods)
            settle = [self._normal(trace) for _ in range(ns)]
            eA = self._normal(trace)
            # 1-DOF: r + (r - y_A), whose response less C's is the loop's response to r - y_A. 2-DOF: y_A itself.
            ref_B = eA.y.copy() if ctrl.two_dof else self._r + (self._r - eA.y)
            grads = [self._period(ref_B, "gradient") for _ in range(1 + ns)]
            settle += [self._normal(trace) for _ in range(ns)]
            eC = self._normal(trace)
            eB = grads[-1]
            JA, JC = self._J(eA), self._J(eC)
            if any(e.saturated for e in [eA, eC] + grads + settle):
                flags.append("saturated")
            if self.backtracking and prev is not None and JA > (1 + self.backtrack_tolerance) * prev[1]:
                flags.append("backtracked")
                gamma *= 0.5
                p_rho, p_J, p_grad, p_R = prev
                ctrl, d = self._propose_online(p_rho, p_grad, p_R, gamma, flags)
                d = ctrl.parameters - rho
                history.append(OnlineRecord(it, start, rho, JA, JC, None, d, gamma, self.periods_, flags))
                self._loop.retune(ctrl)
                continue
            # The signals are periodic: filter their periodic extension and keep the last
            # period, so the gradient filters start in their periodic steady state too.
            n = eB.y.size

            def per(b, a, x):
                return q_filter(b, a, np.tile(x, _FILTER_PERIODS))[-n:]

            f = ctrl.gradient_filters_q()
            if ctrl.two_dof:
                dy = np.column_stack([per(*fr, eC.y) - per(*fy, eB.y) for fr, fy in zip(f["C_r"], f["C_y"])])
                du = np.column_stack([per(*fr, eC.u) - per(*fy, eB.u) for fr, fy in zip(f["C_r"], f["C_y"])])
            else:
                dy = np.column_stack([per(b, a, eB.y - eC.y) for b, a in f["C_y"]])
                du = np.column_stack([per(b, a, eB.u - eC.u) for b, a in f["C_y"]])
            cg = criterion_gradient(eA.y, eA.u, self._yd, dy, du, settings=self._settings)
            # Backtracking compares the next update's first period with C, the latest
            # period at these gains: adjacent in time, so a drifting plant does not
            # pass for a bad step.
            prev = (rho, JC, cg.gradient, cg.gauss_newton)
            gamma = float(self.step_size)
            ctrl, d = self._propose_online(rho, cg.gradient, cg.gauss_newton, gamma, flags)
            history.append(OnlineRecord(it, start, rho, JA, JC, cg.gradient, d, gamma, self.periods_, flags))
            self._loop.retune(ctrl)
            report_step(f"online IFT update {it}: J = {float(JC):.4g}, {self.periods_} periods")
        # One more normal period at the final gains: the criterion the tuning ends with.
        final = self._normal(trace)
        self.final_period_ = final
        self.controller_ = ctrl
        self.history_ = history
        self.criterion_ = trace[-1]
        self.initial_criterion_ = history[0].criterion if history else trace[-1]
        self.criterion_trace_ = np.asarray(trace)
        return self

    def to_dict(self) -> dict:
        """JSON-ready summary of the run."""
        if not hasattr(self, "history_"):
            raise InputError("OnlineIFT has not run yet; call fit(updates) first")
        return {"status": self.status_, "status_message": self.status_message_,
                "initial_criterion": self.initial_criterion_,
                "final_criterion": self.criterion_,
                "periods": self.periods_, "controller": self.controller_.to_dict(),
                "criterion_trace": self.criterion_trace_.tolist(), "history": [h.to_dict() for h in self.history_]}

    def __str__(self) -> str:
        if not hasattr(self, "history_"):
            return "OnlineIFT (not run)"
        names = self.controller.parameter_names
        lines = [f"online IFT: {len(self.history_)} updates, {self.periods_} periods",
                 f"  criterion {self.initial_criterion_:.4g} -> {self.criterion_:.4g}"]
        for n, a, b in zip(names, self.controller.parameters, self.controller_.parameters):
            lines.append(f"  {n:<4} {a:12.5g} -> {b:12.5g}")
        return "\n".join(lines)
