"""Position control fed back by the self-sensing estimate instead of the laser.

A discrete PI controller drives the strip (the nonlinear simulator, sample by
sample) to follow a deflection reference. The feedback is either the laser
(the deflection itself, plus its noise) or the self-sensing estimate of
`ipmc_opt.self_sensing`, taken from the *predicted* state so that it does not
depend on the voltage about to be applied (the loop stays causal). Both runs
see the same reference, noise and controller, so the comparison shows only
what replacing the laser costs.

`tune_position_loop` tunes the PI gains of either loop by one rule: minimise
the IFT criterion (`tuning.criterion.criterion`) of the signal the loop itself
has, the laser reading or the estimate, with a weight on the drive's
increments, over log(kp), log(ki) by Nelder-Mead on the nonlinear strip with
the same noise in every run. A laser-free device can only be tuned on its
estimate, so the self-sensing loop is tuned on it; its true tracking error is
reported afterwards.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.optimize

import ipmc_opt
from ipmc_opt.api import integer_seed, renamed_keywords
from ipmc_opt.errors import InputError, NumericalError, check_integer, check_positive, check_range
from ipmc_opt.self_sensing import SelfSensingEstimator

from .criterion import CriterionSettings, criterion

__all__ = ["FEEDBACK", "LoopResult", "TunedLoop", "position_loop", "tune_position_loop"]

#: Feedback signals of `position_loop`.
FEEDBACK = ("laser", "self-sensing")


@dataclass
class LoopResult:
    """Closed-loop record (SI).

    Attributes
    ----------
    t, reference, displacement, feedback, voltage, current : ndarray
        Time [s], reference and true deflection at the laser point [m], the
        signal fed back [m], drive [V] and current [A].
    """

    t: np.ndarray
    reference: np.ndarray
    displacement: np.ndarray
    feedback: np.ndarray
    voltage: np.ndarray
    current: np.ndarray

    def tracking_error(self) -> float:
        """RMS of (true deflection - reference) relative to the reference's range."""
        return float(np.sqrt(np.mean((self.displacement - self.reference) ** 2)) / np.ptp(self.reference))

    def sensing_error(self) -> float:
        """RMS of (fed-back signal - true deflection) relative to the reference's range."""
        return float(np.sqrt(np.mean((self.feedback - self.displacement) ** 2)) / np.ptp(self.reference))


@dataclass
class TunedLoop:
    """Outcome of `tune_position_loop`.

    Attributes
    ----------
    kp, ki : float
        Tuned proportional [V/m] and integral [V/(m s)] gains.
    criterion : float
        Final value of the criterion on the fed-back signal [m^2].
    start_criterion : float
        Its value at the starting gains [m^2].
    n_evaluations : int
        Closed-loop runs spent.
    loop : LoopResult
        The closed-loop record at the tuned gains.
    """

    kp: float
    ki: float
    criterion: float
    start_criterion: float
    n_evaluations: int
    loop: LoopResult


@renamed_keywords(rng="random_state")
def position_loop(model: ipmc_opt.IPMCModel, params: ipmc_opt.Parameters, reference: np.ndarray, dt: float,
                  kp: float, ki: float, feedback: str = "laser", estimator: SelfSensingEstimator | None = None,
                  current_noise: float = 0.0, laser_noise: float = 0.0, u_max: float = 2.0,
                  random_state: int | np.random.Generator | None = None) -> LoopResult:
    """Run a PI position loop on the strip with laser or self-sensing feedback.

    Parameters
    ----------
    model : IPMCModel
        The strip (its step function is the plant).
    params : Parameters
        The true parameters of the plant.
    reference : ndarray
        Deflection reference at each sample [m].
    dt : float
        Sampling interval [s].
    kp, ki : float
        Proportional [V/m] and integral [V/(m s)] gains.
    feedback : str
        One of `FEEDBACK`.
    estimator : SelfSensingEstimator, optional
        Needed for ``"self-sensing"`` (designed for ``dt``).
    current_noise, laser_noise : float
        RMS noise of the current [A] and the laser [m].
    u_max : float
        Drive saturation [V] (anti-windup by conditional integration).
    random_state : int or numpy.random.Generator, optional
        Noise source (default seeded 0; ``rng=`` is the deprecated name).

    Returns
    -------
    LoopResult
    """
    if feedback not in FEEDBACK:
        raise InputError(f"feedback = {feedback!r}; choose one of {', '.join(FEEDBACK)}")
    if feedback == "self-sensing" and estimator is None:
        raise InputError("self-sensing feedback needs an estimator (SelfSensingEstimator.design)")
    if estimator is not None and abs(estimator.dt - dt) > 1e-12 * dt:
        raise InputError(f"the estimator was designed for dt = {estimator.dt:g} s, the loop runs at {dt:g} s")
    rng = random_state if isinstance(random_state, np.random.Generator) else np.random.default_rng(
        integer_seed(0 if random_state is None else random_state))
    r = np.asarray(reference, dtype=float).ravel()
    step = model.step_function()
    p, g = params.vector(), model.geometry.vector()
    carry = model.initial_carry(params=params)
    x_hat = None if estimator is None else np.zeros(estimator.Ad.shape[0])
    n = model.n
    out = {k: np.empty(r.size) for k in ("displacement", "feedback", "voltage", "current")}
    integral = 0.0
    for k in range(r.size):
        y_true = float(carry[2 * n])  # first-mode displacement state: independent of the voltage about to be applied
        if feedback == "laser":
            y_fb = y_true + laser_noise * rng.standard_normal()
        else:
            y_fb = estimator.deflection(x_hat)
        e = r[k] - y_fb
        u = kp * e + ki * (integral + e * dt)
        if abs(u) < u_max:  # integrate only while not saturated
            integral += e * dt
        u = float(np.clip(u, -u_max, u_max))
        carry, y = step(carry, u, p, g, dt)
        carry = np.asarray(carry).ravel()
        current = float(y[0]) + current_noise * rng.standard_normal()
        if x_hat is not None:
            x_hat = estimator.predict(estimator.update(x_hat, u, current), u)
        out["displacement"][k], out["feedback"][k] = y_true, y_fb
        out["voltage"][k], out["current"][k] = u, current
    return LoopResult(t=np.arange(r.size) * dt, reference=r, **out)


def tune_position_loop(model: ipmc_opt.IPMCModel, params: ipmc_opt.Parameters, reference: np.ndarray, dt: float,
                       feedback: str = "laser", estimator: SelfSensingEstimator | None = None, *,
                       kp: float = 300.0, ki: float = 5000.0, weight_u: float = 1e-6, max_iter: int = 60,
                       tol: float = 1e-3, current_noise: float = 0.0, laser_noise: float = 0.0, u_max: float = 2.0,
                       random_state: int | np.random.Generator = 0) -> TunedLoop:
    """Tune the PI gains of `position_loop` on the criterion of the signal the loop feeds back.

    ``J = 1/(2N) sum[(y_fb - r)^2 + weight_u * (u_k - u_(k-1))^2]`` (the IFT
    criterion with the increment filter ``1 - z^-1`` on the drive), minimised
    over ``log(kp), log(ki)`` by Nelder-Mead from the given gains. Every run
    draws the same noise (``random_state``), so the criterion is a
    deterministic function of the gains and laser and self-sensing loops are
    tuned by one rule on equal terms.

    Parameters
    ----------
    model, params, reference, dt, feedback, estimator
        As for `position_loop` (``params`` are the true plant's).
    kp, ki : float
        Starting gains [V/m], [V/(m s)] (default 300, 5000).
    weight_u : float
        Weight of the squared drive increments [m^2/V^2] (default 1e-6: 0.03 V
        RMS increments cost as much as 30 um RMS error).
    max_iter : int
        Closed-loop runs at most (default 60).
    tol : float
        Relative change of log gains and of J at which the search stops.
    current_noise, laser_noise, u_max
        As for `position_loop`.
    random_state : int or numpy.random.Generator
        Seed of the noise (a Generator gives one), the same in every run.

    Returns
    -------
    TunedLoop

    Raises
    ------
    NumericalError
        The criterion is not finite at the start or at the end.
    """
    kp, ki = check_positive("kp", kp, "V/m"), check_positive("ki", ki, "V/(m s)")
    max_iter = check_integer("max_iter", max_iter, 3)
    tol = check_range("tol", tol, 0.0, 1.0, low_open=True)
    seed = integer_seed(random_state)
    settings = CriterionSettings(weight_u=weight_u, L_u=([1.0, -1.0], [1.0, 0.0]))
    r = np.asarray(reference, dtype=float).ravel()

    def run(z: np.ndarray) -> LoopResult:
        g = np.exp(z)
        return position_loop(model, params, r, dt, float(g[0]), float(g[1]), feedback, estimator,
                             current_noise=current_noise, laser_noise=laser_noise, u_max=u_max,
                             random_state=seed)

    def cost(z: np.ndarray) -> float:
        loop = run(z)
        return criterion(loop.feedback, loop.voltage, r, settings=settings)

    z0 = np.log([kp, ki])
    j0 = cost(z0)
    if not np.isfinite(j0):
        raise NumericalError(f"the criterion is not finite at kp = {kp:g}, ki = {ki:g}; start from smaller gains")
    # Nelder-Mead: two gains, a criterion with a cliff where the loop turns unstable (no useful gradient there)
    opt = scipy.optimize.minimize(cost, z0, method="Nelder-Mead",
                                  options={"maxfev": max_iter - 1, "xatol": tol, "fatol": tol * j0,
                                           "initial_simplex": [z0, z0 + [0.5, 0.0], z0 + [0.0, 0.5]]})
    z = opt.x if opt.fun <= j0 else z0
    loop = run(z)
    j = criterion(loop.feedback, loop.voltage, r, settings=settings)
    if not np.isfinite(j):
        raise NumericalError("the tuned loop's criterion is not finite; lower max_iter or the starting gains")
    return TunedLoop(float(np.exp(z[0])), float(np.exp(z[1])), float(j), float(j0), int(opt.nfev) + 2, loop)
