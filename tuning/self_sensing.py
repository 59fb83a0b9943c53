"""Position control fed back by the self-sensing estimate instead of the laser.

A discrete PI controller drives the strip (the nonlinear simulator, sample by
sample) to follow a deflection reference. The feedback is either the laser
(the deflection itself, plus its noise) or the self-sensing estimate of
`ipmc_opt.self_sensing`, taken from the *predicted* state so that it does not
depend on the voltage about to be applied (the loop stays causal). Both runs
see the same reference, noise and controller, so the comparison shows only
what replacing the laser costs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

import ipmc_opt
from ipmc_opt.errors import InputError
from ipmc_opt.self_sensing import SelfSensingEstimator

__all__ = ["FEEDBACK", "LoopResult", "position_loop"]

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


def position_loop(model: ipmc_opt.IPMCModel, params: ipmc_opt.Parameters, reference: np.ndarray, dt: float,
                  kp: float, ki: float, feedback: str = "laser", estimator: SelfSensingEstimator | None = None,
                  current_noise: float = 0.0, laser_noise: float = 0.0, u_max: float = 2.0,
                  rng: np.random.Generator | None = None) -> LoopResult:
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
    rng : numpy.random.Generator, optional
        Noise source (default seeded 0).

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
    rng = rng or np.random.default_rng(0)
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
