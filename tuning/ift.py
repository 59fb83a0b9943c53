"""Iterative Feedback Tuning: classical (experiment-based) and algorithmic (CasADi AD).

Two experiment routes to the gradient of ``J(rho)`` on the plant, one iteration at rho_i:

**Input injection** (the default wherever it applies). Every controller of
`tuning.controllers` has a fixed denominator D and numerators polynomial in
rho: ``D u = N_r(rho) r - N_y(rho) y``. With y = G u + v and
``S = 1/(1 + G C_y)``, differentiating the loop gives::

    dy/drho_k = G S (dC_r/drho_k r - dC_y/drho_k y)
              = G S D^-1 (N_r,k r - N_y,k y),      N_._k = dN_./drho_k at rho_i,

and du/drho_k = S D^-1 (N_r,k r - N_y,k y). Writing ``N_r,k r - N_y,k y =
N_y,k (r - y) + P_k r`` with ``P_k = N_r,k - N_y,k`` and using that LTI
operators commute, two experiments at zero reference give all k at once:

* w_e = D^-1 (r - y1) added at the plant input -> y_e = G S w_e, u_e = S w_e;
* w_r = D_r^-1 r added at the plant input -> y_r, u_r, where D_r is D with the
  factors every P_k shares with it removed (for the 2-DOF PID, the integrator;
  without this the injected signal D^-1 r of a step would be a ramp);

then ``dy/drho_k = N_y,k y_e + (P_k / (D/D_r)) y_r`` and likewise for u (u is the
total plant input of the injection experiment). For a 1-DOF controller
``P_k = 0``: one gradient experiment; for the 2-DOF PID with only b, c free
``N_y,k = 0``: one; with r = 0 (disturbance rejection) ``P_k r = 0``: one. No
filter 1/C appears, so non-minimum-phase controllers are legal and cost
nothing extra; the identities are exact for an LTI noise-free plant (the
tests compare with the AD gradient to rounding) and unbiased under noise
independent between experiments. The injected signals are scaled to the peak
drive of the normal experiment (and the results scaled back), so the
excitation has the amplitude of normal operation. Every controller class here
(PI, PID, PID2DOF, LinearController) uses this route in classical IFT unless
the plant cannot add a signal at its input, the reference term needs an
unstable or marginal ``D_r^-1``, or ``gradient_experiment="reference"`` asks
for the classical one.

**Reference route** (Hjalmarsson et al. 1998):

* 1-DOF: normal experiment r -> (y1, u1); gradient experiment r - y1 -> (y2, u2);
  est dy/drho = (1/C)(dC/drho) y2, est du/drho = (1/C)(dC/drho) u2.
* 2-DOF: r -> (y1, u1); repeat r -> (y2, u2); reference y1 -> (y3, u3);
  est dy/drho = (1/C_r)[(dC_r/drho) y2 - (dC_y/drho) y3], likewise for u.

It needs (1/C) dC/drho stable, so non-minimum-phase proposals are rejected
(free of charge: before any experiment).

The gradient estimate and Gauss-Newton matrix follow from
`tuning.criterion.criterion_gradient`; the step is the damped Gauss-Newton
step of `tuning.tuner` (box and trust region, Levenberg-Marquardt damping,
noise-aware acceptance, stochastic-approximation step sizes under noise,
stall detection). ``gradient="algorithmic"`` replaces the gradient
experiments by the exact sensitivities of the CasADi closed loop
(`tuning.closed_loop`); ``"hybrid"`` uses the measured normal experiment for
the error and the model for the sensitivities.
"""

from __future__ import annotations

import inspect
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
import osqp
from scipy import sparse

from ipmc_opt import InputError
from ipmc_opt.api import renamed_keywords
from ipmc_opt.fileio import JSONResultMixin
from ipmc_opt.progress import report_step

from .closed_loop import closed_loop
from .controllers import Controller, q_filter, q_from_z
from .criterion import CriterionGradient, CriterionSettings, criterion, criterion_gradient, window_mask
from .plants import ExperimentData, check_reference, check_same_dt
from .tuner import (MAX_SAMPLES, TunerCore, check_real, check_reference_model, criterion_noise, damped_step,
                    output_noise, resolve_random_state)

__all__ = ["IterationRecord", "IFTTuner", "ift_sensitivities", "ift_gradient", "constrained_step",
           "experiments_per_iteration", "InjectionPlan", "injection_plan", "injection_sensitivities",
           "minimum_phase_twin"]


def _check_data(e: ExperimentData, what: str) -> None:
    for name in ("y", "u"):
        a = np.asarray(getattr(e, name), dtype=float)
        bad = np.flatnonzero(~np.isfinite(a))
        if bad.size:
            raise InputError(f"measured data of the {what} experiment (#{e.index}) has {name}[{bad[0]}] = "
                             f"{a[bad[0]]!r}: NaN/inf in measured data; check the sensor record")


def _first_not_none(*values):
    return next((v for v in values if v is not None), None)


def experiments_per_iteration(controller: Controller, route: str = "reference", free: Sequence[int] | None = None,
                              reference=None) -> int:
    """Plant experiments one classical IFT iteration needs.

    Parameters
    ----------
    controller : Controller
    route : {"reference", "injection"}, optional
        Gradient-experiment route (default the reference route: 2 for 1-DOF, 3 for 2-DOF).
    free, reference : optional
        Free parameter indices and the reference (injection route: a term
        whose filters all vanish needs no experiment).

    Returns
    -------
    int
    """
    if route == "injection":
        plan = injection_plan(controller, free, reference if reference is not None else np.ones(2))
        if plan is not None:
            return 1 + int(plan.need_error) + int(plan.need_reference)
    return 3 if controller.two_dof else 2


# ---- the input-injection gradient experiments --------------------------------------------------
def _pdiv_root(p: np.ndarray, root: complex) -> np.ndarray:
    """Divide a q^-1 polynomial (ascending powers of x = q^-1) by its factor (x - root) [and conjugate]."""
    P = np.polynomial.polynomial
    if abs(root.imag) > 1e-12:
        f = np.real(P.polyfromroots([root, np.conj(root)]))
    else:
        f = np.array([-root.real, 1.0])
    q, _ = P.polydiv(np.asarray(p, float), f)
    return np.atleast_1d(q)


@dataclass
class InjectionPlan:
    """Filters of the input-injection gradient experiments at one rho (see the module notes).

    Attributes
    ----------
    den : ndarray
        D (q^-1), the controller's fixed denominator.
    den_r : ndarray
        D_r: D without the factors every P_k shares with it.
    dny : list of ndarray
        N_y,k = dN_y/drho_k (q^-1) for each free k.
    dp : list of ndarray
        P_k / (D / D_r) (q^-1) for each free k.
    need_error, need_reference : bool
        Whether the w_e and w_r experiments are needed.
    pre_e, pre_r : ndarray
        Minimum-phase prefilters N_0 of the injected signals (`minimum_phase_twin`
        of N_y and N_r): w_e = N_0e D^-1 (r - y1), and the sensitivities are
        filtered by 1/N_0e afterwards.
    """

    den: np.ndarray
    den_r: np.ndarray
    dny: list
    dp: list
    need_error: bool
    need_reference: bool
    pre_e: np.ndarray = field(default_factory=lambda: np.ones(1))
    pre_r: np.ndarray = field(default_factory=lambda: np.ones(1))


def minimum_phase_twin(p, radius: float = 0.995) -> np.ndarray:
    """The minimum-phase polynomial with the same magnitude on the unit circle as ``p`` (q^-1 coefficients).

    Zeros outside the unit circle are mirrored to ``1/conj(z)`` (gain |z|
    kept), zeros on or very near it moved to ``radius``, the delay dropped.
    Used as the prefilter N_0 of the injected signal: any N_0 with a stable
    inverse gives the exact sensitivities (``N_0`` is applied before the
    experiment and ``1/N_0`` after it), and ``|N_0| = |N|`` gives the noise
    level of the classical (1/C) route, whose filter 1/N attenuates noise where
    the controller's gain is high, without needing N itself minimum phase.

    Parameters
    ----------
    p : array_like
        Coefficients of q^0, q^-1, ...
    radius : float, optional
        Largest modulus of a zero of the result.

    Returns
    -------
    ndarray
        q^-1 coefficients with a non-zero leading one (``[1.0]`` for a zero polynomial).
    """
    p = np.asarray(p, float)
    nz = np.flatnonzero(np.abs(p) > 1e-14 * max(float(np.max(np.abs(p))) if p.size else 0.0, 1e-300))
    if nz.size == 0:
        return np.ones(1)
    p = p[nz[0]:nz[-1] + 1]
    if p.size == 1:
        return p.copy()
    z = np.roots(p)
    mag = np.abs(z)
    gain = float(p[0]) * float(np.prod(np.maximum(mag, 1.0)))
    z = np.where(mag > 1.0, 1.0 / np.conj(z), z)
    m = np.abs(z)
    z = np.where(m > radius, z * (radius / np.maximum(m, 1e-300)), z)
    return gain * np.real(np.poly(z))


def injection_plan(controller: Controller, free: Sequence[int] | None, reference) -> InjectionPlan | None:
    """The injection filters at the controller's rho, or None where the route does not apply.

    It does not apply when the reference term needs ``D_r^-1`` with a pole on or
    outside the unit circle, or when ``D^-1`` itself is unstable (a controller
    with an unstable fixed denominator).

    Parameters
    ----------
    controller : Controller
    free : sequence of int or None
        Free parameter indices (None: all).
    reference : array_like
        The normal experiment's reference.

    Returns
    -------
    InjectionPlan or None
    """
    P = np.polynomial.polynomial
    idx = list(range(len(controller.parameter_names))) if free is None else list(free)
    den = np.asarray(controller.denominator_q, float)
    jr, jy = controller._derivatives_q()
    L = max(jr.shape[1], jy.shape[1])
    jr = np.pad(jr, ((0, 0), (0, L - jr.shape[1])))
    jy = np.pad(jy, ((0, 0), (0, L - jy.shape[1])))
    dny = [jy[k] for k in idx]
    dp = [jr[k] - jy[k] for k in idx]
    scale = max(float(np.max(np.abs(np.concatenate([jr.ravel(), jy.ravel(), [0.0]])))), 1e-300)
    need_error = any(np.max(np.abs(p)) > 1e-14 * scale for p in dny)
    need_reference = (any(np.max(np.abs(p)) > 1e-14 * scale for p in dp)
                      and bool(np.any(np.asarray(reference, float) != 0.0)))
    # Roots in x = q^-1: a pole z of 1/D is x = 1/z, so |x| <= 1 means |z| >= 1.
    def bad_roots(d):
        r = P.polyroots(d) if np.count_nonzero(d[1:]) else np.zeros(0)
        return [x for x in r if abs(x) <= 1.0 + 1e-9]
    if bad_roots(den) and any(abs(abs(x) - 1.0) > 1e-9 for x in bad_roots(den)):
        return None  # an unstable fixed denominator: D^-1 (r - y1) would diverge
    den_r = den.copy()
    if need_reference:
        for x in bad_roots(den):
            if x.imag < -1e-12:
                continue  # handled with its conjugate
            if all(abs(P.polyval(x, p)) <= 1e-10 * max(np.max(np.abs(p)), 1e-300) for p in dp):
                den_r = _pdiv_root(den_r, x)
                dp = [_pdiv_root(p, x) for p in dp]
        if bad_roots(den_r):
            return None
    nr, ny = controller.numerators_q()
    return InjectionPlan(den=den, den_r=den_r, dny=dny, dp=dp, need_error=need_error, need_reference=need_reference,
                         pre_e=minimum_phase_twin(ny), pre_r=minimum_phase_twin(nr))


class _Injected:
    """A controller with a signal added to its output: the plant input is ``C_r r - C_y y + w``.

    The actuator limit of the plant then acts on the total input, as on a rig
    where the injection is added to the drive command.
    """

    def __init__(self, controller: Controller, w: np.ndarray) -> None:
        self.controller = controller
        self.dt = controller.dt
        self.two_dof = controller.two_dof
        self._w = np.asarray(w, float)
        #: The injected signal; a plant with a compiled loop (IPMCPlant) takes it as an input.
        self.injection = self._w

    def __getattr__(self, name):
        if name == "controller":  # not set yet (copy/unpickle): no recursion
            raise AttributeError(name)
        return getattr(self.controller, name)

    def start(self):
        return _InjectedRunner(self.controller.start(), self._w)


class _InjectedRunner:
    def __init__(self, runner, w: np.ndarray) -> None:
        self.runner = runner
        self._w = w
        self._k = 0

    def step(self, r_k: float, y_k: float) -> float:
        k = self._k
        self._k += 1
        return self.runner.step(r_k, y_k) + (float(self._w[k]) if k < self._w.size else 0.0)


def _scale_to(target_peak: float, w: np.ndarray, gain: float = 1.0) -> float:
    """Scale of an injected signal so that the plant input it causes peaks at ``target_peak``.

    ``gain`` is the ratio (peak plant input)/(peak injected signal) seen in the
    previous injection experiment (1 before the first: the injected signal
    itself at the target peak, the conservative choice).
    """
    peak = float(np.max(np.abs(w))) * gain
    if peak == 0.0 or not np.isfinite(peak) or not target_peak > 0:
        return 1.0
    return target_peak / peak


def injection_sensitivities(run, controller: Controller, reference, normal: ExperimentData,
                            free: Sequence[int] | None = None, plan: InjectionPlan | None = None,
                            gains: dict | None = None) -> tuple[np.ndarray, np.ndarray, list]:
    """dy/drho and du/drho from input-injection gradient experiments (no 1/C filter).

    Parameters
    ----------
    run : callable
        ``run(reference, controller, kind) -> ExperimentData`` running one plant
        experiment (kind ``"gradient"``: without deterministic disturbances);
        the controller it receives adds the injected signal to its output.
    controller : Controller
        The controller of the normal experiment.
    reference : array_like
        Reference r of the normal experiment.
    normal : ExperimentData
        The normal experiment (y1, u1).
    free : sequence of int, optional
        Parameter indices (default all).
    plan : InjectionPlan, optional
        From `injection_plan` (computed when omitted; must not be None).
    gains : dict, optional
        Carried between iterations and updated in place: per injected signal,
        (peak plant input)/(peak injected signal) of the last experiment. The
        injection is scaled so that the plant input peaks at the normal
        experiment's peak drive: a larger excitation than the injected signal
        alone would suggest (the loop attenuates low frequencies), hence less
        noise in the estimate, but within the drive range the rig already used.

    Returns
    -------
    dy, du : ndarray
        Shape (N, n_free).
    experiments : list of ExperimentData
        The injection experiments run (0, 1 or 2).
    """
    r = np.asarray(reference, float)
    plan = injection_plan(controller, free, r) if plan is None else plan
    if plan is None:
        raise InputError(f"{controller!r}: the input-injection route does not apply (unstable injection filter); "
                         "use gradient_experiment='reference'")
    zero = np.zeros_like(r)
    peak = float(np.max(np.abs(normal.u)))
    n_free = len(plan.dny)
    dy = np.zeros((r.size, n_free))
    du = np.zeros((r.size, n_free))
    exps = []
    gains = {} if gains is None else gains
    for key, need, w, polys, pre in (
            ("error", plan.need_error, q_filter(plan.pre_e, plan.den, r - normal.y), plan.dny, plan.pre_e),
            ("reference", plan.need_reference, q_filter(plan.pre_r, plan.den_r, r), plan.dp, plan.pre_r)):
        if not need:
            continue
        a = _scale_to(peak, w, gains.get(key, 1.0))
        e = run(zero, _Injected(controller, a * w), "gradient")
        exps.append(e)
        pw = float(np.max(np.abs(a * w)))
        if pw > 0 and np.isfinite(pw):
            gains[key] = float(np.max(np.abs(e.u))) / pw
        y, u = e.y / a, e.u / a
        for k, p in enumerate(polys):
            if np.any(p != 0.0):
                dy[:, k] += q_filter(p, pre, y)
                du[:, k] += q_filter(p, pre, u)
    return dy, du, exps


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
                     upper: np.ndarray, rows: np.ndarray | None = None, limits: np.ndarray | None = None
                     ) -> np.ndarray:
    """Gauss-Newton step as a box-constrained QP (OSQP).

    Solves ``min_d 1/2 d^T R d + gamma g^T d`` subject to ``lower <= d <= upper``
    (and ``rows @ d <= limits`` when given); without active constraints this
    is ``d = -gamma R^-1 g`` exactly.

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
    rows, limits : ndarray, optional
        Linear inequalities on the step, ``rows @ d <= limits`` (m x n and m
        values, ``limits >= 0`` so that d = 0 is feasible), e.g. a bound on
        the integral time of a PID (`TunerCore` builds them from the tuner's
        ``constraints``).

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
    As = np.zeros((0, n)) if rows is None else np.asarray(rows, float).reshape(-1, n) / scale
    bl = np.zeros(0) if rows is None else np.asarray(limits, float).reshape(-1)
    if np.all(zs >= lo) and np.all(zs <= hi) and np.all(As @ zs <= bl):
        return zs / scale
    solver = osqp.OSQP()
    opts = dict(P=sparse.csc_matrix(np.triu(Rs)), q=gs, A=sparse.csc_matrix(np.vstack([np.eye(n), As])),
                l=np.r_[np.maximum(lo, -1e30), np.full(bl.size, -1e30)], u=np.r_[np.minimum(hi, 1e30), bl],
                eps_abs=1e-12, eps_rel=1e-12, max_iter=20000, verbose=False)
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
    z = np.clip(z, lo, hi)
    if bl.size:
        # OSQP meets the rows to its tolerance only; scale back into them so an inequality (a hard limit such as
        # an integral time) is never crossed by rounding (d = 0 is feasible, so the scaled step is too).
        # A relative excess of 1e-9 is rounding (an equality written as two rows meets both only that well).
        over = As @ z - bl - 1e-9 * np.maximum(np.abs(As) @ np.abs(z), bl)
        if np.any(over > 0):
            act = As @ z > 0
            shrink = np.min(np.where(act, bl / np.where(act, As @ z, 1.0), 1.0))
            z = z * max(min(shrink, 1.0), 0.0)
    return z / scale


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
        rejected point to the retry (a shorter, more damped step from the last
        accepted one).
    gamma : float
        Step size used.
    experiments_used : int
        Plant experiments run in this iteration.
    experiments_total : int
        Cumulative plant experiments after this iteration.
    flags : list of str
        E.g. ``"saturated"``, ``"backtracked"``, ``"rejected_unstable"``,
        ``"rejected_nonminimum_phase"``, ``"step_rejected"``,
        ``"final_evaluation"``, ``"reverted"``, ``"noisy"``, ``"converged"``, ``"stalled"``.
    model_criterion : float or None
        J on the model (algorithmic/hybrid routes).
    damping : float
        Levenberg-Marquardt damping mu of the step taken (0: Gauss-Newton).
    criterion_noise : float
        Estimated standard deviation of the measured J (0 without noise).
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
    damping: float = 0.0
    criterion_noise: float = 0.0

    def to_dict(self) -> dict:
        """JSON-ready dict."""
        def conv(v):
            return None if v is None else np.asarray(v, float).tolist()
        return {"iteration": self.iteration, "parameters": conv(self.parameters), "criterion": self.criterion,
                "gradient": conv(self.gradient), "gauss_newton": conv(self.gauss_newton), "step": conv(self.step),
                "gamma": self.gamma, "experiments_used": self.experiments_used,
                "experiments_total": self.experiments_total, "flags": list(self.flags),
                "model_criterion": self.model_criterion, "damping": self.damping,
                "criterion_noise": self.criterion_noise}


@dataclass
class _Accepted:
    ctrl: Controller
    J: float
    sigma_J: float
    grad: np.ndarray
    R: np.ndarray


class IFTTuner(TunerCore, JSONResultMixin):
    """Tune a fixed-structure controller by Iterative Feedback Tuning.

    Parameters
    ----------
    plant : object
        Experiment interface: ``.dt`` and ``run(reference, controller, rng=None)``
        (`DiscretePlant`, `IPMCPlant`, a virtual rig, a real rig driver).
    controller : Controller
        Starting controller (stable closed loop; minimum phase only for the
        reference gradient route).
    reference : array_like
        Reference r of the normal experiment (N samples).
    reference_model : (num, den), optional
        Desired closed loop T_d in powers of z (stable); y_d = T_d r. None:
        y_d = 0 (disturbance rejection).
    weight_u : float, optional
        Input weight lambda in the criterion.
    L_y, L_u : (num, den), optional
        Weighting filters in powers of z.
    window : optional
        Samples of the criterion sum (see `tuning.criterion.window_mask`).
    step_size : float, optional
        gamma_0 (default 1: the Gauss-Newton step).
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
        Return to the last accepted parameters with a shorter, more damped step
        when the next normal experiment shows J increased beyond its noise
        level (default True).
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
        Damping increases (x10) tried for an inadmissible proposal before the
        iteration gives up (default 8); none of them costs an experiment.
    gradient_experiment : {"auto", "injection", "reference"}, optional
        Classical route: input injection (no 1/C filter, see the module notes)
        or the reference route with its minimum-phase requirement. "auto"
        (default) uses injection wherever it applies.
    tol : float, optional
        Convergence: stop when the predicted decrease of the next Gauss-Newton
        step is below ``tol * J`` (noise-free criterion only; default 1e-9).
    patience : int, optional
        Stop as ``"stalled"`` after this many iterations in a row without an
        accepted step (default 5).
    noise_ratio : float, optional
        The criterion counts as noisy when its estimated standard deviation
        exceeds ``noise_ratio * J`` (default 0.01); the step sizes then follow
        the stochastic-approximation sequence of `tuning.tuner`.
    gamma_floor : float, optional
        Smallest step size as a fraction of gamma_0 (default 1e-3).
    noise_estimate : {"data", "repeat"}, optional
        How the output noise level behind the noise-aware acceptance is
        found: ``"data"`` (default) from each normal experiment
        (`tuning.tuner.output_noise`, no extra experiment); ``"repeat"`` runs
        the first normal experiment twice and takes ``std(y_a - y_b)/sqrt(2)``:
        the deterministic response cancels exactly, so this measures the
        noise as it reaches y (through the loop's sensitivity), at the cost
        of one experiment.
    random_state : int or numpy.random.Generator, optional
        Noise source passed to the plant's experiments.
    seed, rng : optional
        Deprecated aliases of ``random_state``.
    constraints : sequence of ({name: coefficient}, upper), optional
        Linear inequalities ``sum(coefficient * parameter) <= upper`` every
        step keeps (solved in the step QP, so a binding one costs no rejected
        proposal), e.g. ``({"ki": tau, "kp": -1.0}, 0.0)``: an integral time
        kp/ki of at least tau. The start must meet them.

    Attributes
    ----------
    controller_ : Controller
        Tuned controller (the last accepted one).
    history_ : list of IterationRecord
    criterion_ : float
        Criterion of ``controller_`` as measured.
    experiments_ : int
        Plant experiments really run.
    initial_criterion_ : float
        Criterion at the starting controller.
    status_ : str
        ``"converged"``, ``"max_iterations"`` or ``"stalled"``.
    status_message_ : str
        Why it stalled, or that the result is no better than the start ("" otherwise).
    gradient_experiment_ : str
        The classical gradient route used ("injection" or "reference"; "model" for the model routes).
    noise_level_ : float
        Output noise level used by the acceptance test (same unit as y).
    """

    def __init__(self, plant, controller: Controller, reference, reference_model=None, weight_u: float = 0.0,
                 L_y=None, L_u=None, window=None, step_size: float = 1.0, gradient: str = "classical",
                 bounds=None, trust_region=None, backtracking: bool = True, model=None,
                 free: Sequence[str] | None = None, measure_on_plant: bool = True, max_halvings: int = 8,
                 gradient_experiment: str = "auto", tol: float = 1e-9, patience: int = 5,
                 noise_ratio: float = 0.01, gamma_floor: float = 1e-3, noise_estimate: str = "data",
                 random_state=None, seed=None, rng=None, constraints=None) -> None:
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
        self.gradient_experiment = gradient_experiment
        self.tol = tol
        self.patience = patience
        self.noise_ratio = noise_ratio
        self.gamma_floor = gamma_floor
        self.noise_estimate = noise_estimate
        self.random_state = random_state
        self.seed = seed
        self.rng = rng
        self.constraints = constraints

    # ---- configuration checks (in fit) ------------------------------------------------
    def _validate(self) -> None:
        if not isinstance(self.controller, Controller):
            raise InputError(f"controller must be a tuning controller (PI, PID, PID2DOF, LinearController); "
                             f"got {type(self.controller).__name__}")
        if not hasattr(self.plant, "run") or not hasattr(self.plant, "dt"):
            raise InputError(f"plant {type(self.plant).__name__} needs .dt and .run(reference, controller)")
        check_same_dt(self.plant, self.controller)
        if self.model is not None and hasattr(self.model, "dt"):
            check_same_dt(self.model, self.controller)
        for name in ("reference", "weight_u", "step_size", "tol", "noise_ratio", "gamma_floor"):
            check_real(name, getattr(self, name))
        self._r = check_reference(self.reference)
        if self._r.size > MAX_SAMPLES:
            raise InputError(f"reference has {self._r.size} samples; the tuner accepts at most {MAX_SAMPLES} "
                             "(the sensitivities are N x n_parameters); shorten the record or decimate")
        # Squares of the reference enter J and R: refuse what overflows them before any experiment.
        with np.errstate(over="ignore"):
            energy = float(np.sum(self._r ** 2))
        if not np.isfinite(energy) or np.max(np.abs(self._r)) > 1e100:
            raise InputError(f"reference amplitude {np.max(np.abs(self._r)):.3g} overflows the criterion and the "
                             "step QP; give the reference in SI units of the output (e.g. m, not nm)")
        if self.reference_model is None:
            self._yd = None
        else:
            num, den = check_reference_model(self.reference_model)
            self._yd = q_filter(*q_from_z(num, den, name="reference_model"), self._r)
        self._settings = CriterionSettings(self.weight_u, self.L_y, self.L_u, self.window)
        self._mask = window_mask(self.window, self._r.size)
        if self.gradient not in ("classical", "algorithmic", "hybrid"):
            raise InputError(f"gradient = {self.gradient!r}; choose 'classical', 'algorithmic' or 'hybrid'")
        if self.noise_estimate not in ("data", "repeat"):
            raise InputError(f"noise_estimate = {self.noise_estimate!r}; choose 'data' or 'repeat'")
        if self.gradient_experiment not in ("auto", "injection", "reference"):
            raise InputError(f"gradient_experiment = {self.gradient_experiment!r}; choose 'auto', 'injection' "
                             "or 'reference'")
        # (name, lower, lower allowed, upper): finite numbers in range.
        for name, lo, lo_ok, hi in (("step_size", 0.0, False, np.inf), ("tol", 0.0, True, np.inf),
                                    ("noise_ratio", 0.0, False, np.inf), ("gamma_floor", 0.0, False, 1.0)):
            v = getattr(self, name)
            try:
                f = float(v)
            except (TypeError, ValueError):
                raise InputError(f"{name} = {v!r} is not a number") from None
            if not ((lo < f or (lo_ok and f == lo)) and f <= hi and np.isfinite(f)):
                raise InputError(f"{name} = {v!r} is out of range; it must be finite and {'>=' if lo_ok else '>'} "
                                 f"{lo:g}" + ("" if hi == np.inf else f" and <= {hi:g}"))
        for name, low in (("max_halvings", 0), ("patience", 1)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < low:
                raise InputError(f"{name} = {v!r} must be an integer >= {low}")
        names = self.controller.parameter_names
        if self.free is None:
            self._free = list(range(len(names)))
        else:
            unknown = [n for n in self.free if n not in names]
            if unknown or not list(self.free):
                raise InputError(f"free = {list(self.free)!r}: choose a non-empty subset of {names}")
            self._free = [names.index(n) for n in self.free]
        self._setup_core(self.controller, self.bounds, self.trust_region, self.constraints)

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

    def _route(self, ctrl: Controller) -> str:
        if self.gradient != "classical":
            return "model"
        if self.gradient_experiment == "reference":
            return "reference"
        ok = injection_plan(ctrl, self._free, self._r) is not None
        if self.gradient_experiment == "injection" and not ok:
            raise InputError(f"gradient_experiment='injection' does not apply to {ctrl!r} (its injection filter "
                             "D_r^-1 is not stable); use 'auto' or 'reference'")
        return "injection" if ok else "reference"

    def _model_gradient(self, ctrl: Controller, measured: ExperimentData | None):
        res = self._loop.simulate(ctrl.parameters, self._r, v=self._v_det, d=self._d_det, sensitivities=True)
        dy, du = res.dy[:, self._free], res.du[:, self._free]
        if measured is None or self.gradient == "algorithmic":
            cg = criterion_gradient(res.y, res.u, self._yd, dy, du, settings=self._settings)
        else:  # hybrid: measured error, model sensitivities
            cg = criterion_gradient(measured.y, measured.u, self._yd, dy, du, settings=self._settings)
        model_J = criterion(res.y, res.u, self._yd, settings=self._settings)
        return cg, model_J

    def _experiment_gradient(self, ctrl: Controller, e1: ExperimentData, flags: list) -> CriterionGradient:
        if self.gradient_experiment_ == "injection":
            run = lambda ref, c, kind: self._experiment(ref, c, kind)  # noqa: E731
            dy, du, exps = injection_sensitivities(run, ctrl, self._r, e1, self._free, gains=self._gains)
            if any(e.saturated for e in exps) and "saturated" not in flags:
                flags.append("saturated")
            return criterion_gradient(e1.y, e1.u, self._yd, dy, du, settings=self._settings)
        exps = [e1]
        if ctrl.two_dof:
            exps.append(self._experiment(self._r, ctrl, "gradient"))
            exps.append(self._experiment(e1.y, ctrl, "gradient"))
        else:
            exps.append(self._experiment(self._r - e1.y, ctrl, "gradient"))
        if any(e.saturated for e in exps[1:]) and "saturated" not in flags:
            flags.append("saturated")
        return ift_gradient(ctrl, exps, self._yd, free=self._free, settings=self._settings)

    def _criterion_sigma(self, e1: ExperimentData | None) -> float:
        """Noise level of J from the normal experiment.

        The sensor's noise level is the same in every experiment and `output_noise`
        errs low (towards none) where the loop's own response dominates, so the
        largest estimate so far is the best one.
        """
        if e1 is None:
            return 0.0
        if self.noise_estimate == "data":
            self._sigma_y = max(self._sigma_y, output_noise(e1.y))
        yd = 0.0 if self._yd is None else self._yd
        res = self._settings.filter_y(np.asarray(e1.y, float) - yd)[self._mask]
        return criterion_noise(res, self._sigma_y)

    def _check_gradient(self, cg: CriterionGradient) -> None:
        if not (np.all(np.isfinite(cg.gradient)) and np.all(np.isfinite(cg.gauss_newton))):
            raise InputError("the IFT gradient or Gauss-Newton matrix is not finite (the signals overflow the "
                             "step QP); scale the reference and the weights to the device's units")

    # ---- the iteration ----------------------------------------------------------------
    @renamed_keywords(iterations="max_iter")
    def fit(self, max_iter: int = 10) -> "IFTTuner":
        """Run up to ``max_iter`` IFT iterations, then a final normal experiment at a new controller.

        Parameters
        ----------
        max_iter : int, optional
            Largest number of gradient iterations (default 10); the run ends
            earlier when it has converged or stalled (see ``status_``).
            ``iterations=`` is its deprecated alias.

        Returns
        -------
        IFTTuner
            self, with ``controller_``, ``history_``, ``criterion_``, ``experiments_``, ``status_``.
        """
        iterations = max_iter
        if isinstance(iterations, bool) or not isinstance(iterations, (int, np.integer)) or iterations < 0:
            raise InputError(f"max_iter = {iterations!r} must be an integer >= 0")
        self._validate()
        self._rng = resolve_random_state(self.random_state, self.seed, self.rng, "IFTTuner")
        self._count = 0
        self._reset_status()
        self._sigma_y = 0.0
        self._gains: dict = {}
        ctrl = self.controller
        self.gradient_experiment_ = self._route(ctrl)
        need_mp = self.gradient_experiment_ == "reference"
        if need_mp and not ctrl.is_minimum_phase():
            raise InputError(f"the starting controller {ctrl!r} is not minimum phase (zeros {ctrl.zeros()}); the "
                             "IFT gradient filters (1/C) dC/drho would be unstable - choose gains with zeros inside "
                             "the unit circle, or use gradient_experiment='auto' (input injection)")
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
        acc: _Accepted | None = None
        gamma0 = float(self.step_size)
        gamma, mu = gamma0, 0.0
        n_reversals, last_step = 0, None
        tries = int(self.max_halvings)
        J = np.nan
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
                if it == 0 and self.noise_estimate == "repeat":
                    e_rep = self._experiment(self._r, ctrl, "normal")
                    self._sigma_y = float(np.std(e_rep.y - e1.y)) / np.sqrt(2.0)
            sigma_J = self._criterion_sigma(e1) if measure else 0.0
            cg = None
            if model_route and not final:
                cg, model_J = self._model_gradient(ctrl, e1 if self.gradient == "hybrid" else None)
                if e1 is None:
                    J = model_J
            if not np.isfinite(J):
                raise InputError(f"the criterion is {J!r} at {ctrl!r}: the signals overflow; scale the "
                                 "reference and the weights to the device's units")

            def record(grad=None, R=None, step=None, g=gamma, m=mu):
                history.append(IterationRecord(it, rho, float(J), grad, R, step, g, self._count - before,
                                               self._count, flags, model_J, m, sigma_J))
                report_step(f"IFT iteration {it}: J = {float(J):.4g}, {self._count} experiments")

            # A rise beyond rounding and beyond the criterion's noise level is a failed step.
            if acc is not None:
                tol_J = 2.0 * np.hypot(acc.sigma_J, sigma_J) + 1e-12 * abs(history[0].criterion)
                failed = J > acc.J + tol_J and (measure or not final)
            else:
                failed = False
            if failed and self.backtracking:
                flags.append("backtracked")
                self._rejections["backtracked"] += 1
                self._no_progress += 1
                stall = self._no_progress >= self.patience
                if final or stall:
                    flags.append("reverted")
                    if stall and not final:
                        flags.append("stalled")
                    record()
                    ctrl, J = acc.ctrl, acc.J
                    if stall and not final:
                        self._declare_stall("IFTTuner")
                    break
                gamma = max(0.5 * gamma, float(self.gamma_floor) * gamma0)
                mu = max(mu * self.DAMPING_UP, self.DAMPING_START)
                cand, d, mu = self._propose(acc.ctrl.parameters, acc.grad, acc.R, gamma, mu, flags, self._free,
                                            need_mp, chk, tries)
                if cand is None:
                    flags.extend(["reverted", "stalled"])
                    record()
                    ctrl, J = acc.ctrl, acc.J
                    self._declare_stall("IFTTuner", "no admissible step from the last accepted controller: "
                                        + self._stall_cause())
                    break
                # The step recorded is the move from this (rejected) point to the retry.
                record(step=cand.parameters - rho, g=gamma, m=mu)
                ctrl = cand
                continue
            if final:
                record()
                break
            # Accepted (or the start): gradient at ctrl.
            if acc is not None:
                self._no_progress = 0
            if cg is None:
                cg = self._experiment_gradient(ctrl, e1, flags)
            self._check_gradient(cg)
            noisy = measure and sigma_J > float(self.noise_ratio) * max(J, 1e-300)
            if noisy:
                flags.append("noisy")
            # Kesten's rule under noise: count reversals of the step direction, gamma_0 / (1 + k/2).
            lo, hi = self._step_box(rho, self._free)
            rows, lim = self._step_rows(rho, self._free)
            if noisy and last_step is not None:
                probe = damped_step(cg.gradient, cg.gauss_newton, 1.0, mu, lo, hi, rows, lim)
                if float(probe @ last_step) < 0:
                    n_reversals += 1
            gamma = gamma0 / (1.0 + 0.5 * n_reversals) if noisy else gamma0
            mu = 0.0 if mu <= self.DAMPING_START else mu / self.DAMPING_UP
            acc = _Accepted(ctrl, float(J), sigma_J, cg.gradient, cg.gauss_newton)
            cand, d, mu = self._propose(rho, cg.gradient, cg.gauss_newton, gamma, mu, flags, self._free, need_mp,
                                        chk, tries)
            if cand is None:
                flags.append("stalled")
                record(cg.gradient, cg.gauss_newton, np.zeros_like(rho))
                self._declare_stall("IFTTuner", "no admissible step: " + self._stall_cause())
                break
            df = d[self._free]
            # Convergence is judged on the full Gauss-Newton step (gamma = 1, no damping) in the box.
            dgn = damped_step(cg.gradient, cg.gauss_newton, 1.0, 0.0, lo, hi, rows, lim)
            predicted = -(float(cg.gradient @ dgn) + 0.5 * float(dgn @ cg.gauss_newton @ dgn))
            if not noisy and (predicted <= float(self.tol) * J if self.tol > 0 else predicted <= 0.0):
                flags.append("converged")
                record(cg.gradient, cg.gauss_newton, np.zeros_like(rho))
                self.status_ = "converged"
                break
            last_step = df
            record(cg.gradient, cg.gauss_newton, d, g=gamma, m=mu)
            ctrl = cand
        self.controller_ = ctrl
        self.history_ = history
        self.criterion_ = float(J)
        self.experiments_ = self._count
        self.initial_criterion_ = float(history[0].criterion)
        self.noise_level_ = float(self._sigma_y)
        self._warn_if_not_better("IFTTuner", self.initial_criterion_, self.criterion_,
                                 2.0 * history[0].criterion_noise)
        return self

    # ---- reporting --------------------------------------------------------------------
    def to_dict(self) -> dict:
        """JSON-ready summary: settings, status, initial/final criterion, controller, history."""
        self._fitted()
        return {"gradient": self.gradient, "gradient_experiment": self.gradient_experiment_,
                "status": self.status_, "status_message": self.status_message_,
                "initial_criterion": self.initial_criterion_,
                "final_criterion": self.criterion_, "experiments": self.experiments_,
                "controller": self.controller_.to_dict(),
                "flags": sorted({f for h in self.history_ for f in h.flags}),
                "history": [h.to_dict() for h in self.history_]}

    def _fitted(self) -> None:
        if not hasattr(self, "history_"):
            raise InputError("the tuner has not been fitted yet; call fit(iterations) first")

    def __str__(self) -> str:
        if not hasattr(self, "history_"):
            return f"IFTTuner({self.gradient}, not fitted)"
        names = self.controller.parameter_names
        lines = [f"IFT ({self.gradient}, {self.gradient_experiment_}) on {type(self.plant).__name__}: "
                 f"{len(self.history_) - 1} iterations, {self.experiments_} plant experiments, {self.status_}",
                 f"  criterion  {self.initial_criterion_:.6g} -> {self.criterion_:.6g}"]
        for n, v0, v in zip(names, self.controller.parameters, self.controller_.parameters):
            lines.append(f"  {n:<6} {v0:12.6g} -> {v:12.6g}")
        flags = sorted({f for h in self.history_ for f in h.flags} - {"final_evaluation"})
        lines.append("  flags: " + (", ".join(flags) if flags else "none"))
        if self.status_message_:
            lines.append("  " + self.status_message_)
        return "\n".join(lines)
