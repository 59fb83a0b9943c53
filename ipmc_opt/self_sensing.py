"""Self-sensing actuation: estimate the strip's deflection from its drive voltage and current alone.

A steady-state Kalman filter on the strip's linearised model (`IPMCModel.linearize`
about a DC operating voltage), discretised exactly for the sampling interval
with the voltage held (zero-order hold, as the simulator does):

    x_{k+1} = A_d x_k + B_d V_k,    I_k = C_I x_k + D_I V_k + noise,

and the deflection estimate is y_k = C_y x^_k + D_y V_k, with x^_k the filtered
state. The current sees the charging of every segment, and the charge is what
bends the strip, so the filter corrects the charge from the measured current
instead of integrating the model open loop: a leakage or capacitance error
does not accumulate into a drift. What no current can correct is an error of
the coupling alpha_0 or the bending stiffness E: those scale the estimate.

The state is augmented with a drive error w (a random walk: amplifier gain and
offset, and model errors that look like a voltage), which enters the states
through B_d and the current at once through D_I; a small process noise on
every state keeps the filter from trusting the model more than its parameters
deserve; ``R`` is the current noise variance.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import numpy as np
import scipy.linalg

from .errors import InputError, as_real_array, check_positive
from .linear import LinearModel

__all__ = ["SelfSensingEstimator", "perturbed_parameters"]


@dataclass
class SelfSensingEstimator:
    """Steady-state Kalman filter from (drive voltage, measured current) to deflection.

    Build with `SelfSensingEstimator.design`.

    Attributes
    ----------
    Ad, Bd : ndarray
        Discrete-time model for the sampling interval ``dt``, augmented with the
        drive error as its last state.
    C_i, D_i, C_y, D_y : ndarray
        Rows of the current [A] and of the deflection at the laser point [m]
        (augmented), and their feedthrough of the commanded voltage.
    gain : ndarray
        Kalman gain of the measurement update.
    dt : float
        Sampling interval [s].
    """

    Ad: np.ndarray
    Bd: np.ndarray
    C_i: np.ndarray
    D_i: float
    C_y: np.ndarray
    D_y: float
    gain: np.ndarray
    dt: float

    @classmethod
    def design(cls, linear: LinearModel, dt: float, current_noise: float, voltage_noise: float = 0.05,
               state_noise: float = 1e-6) -> "SelfSensingEstimator":
        """Discretise ``linear`` for ``dt`` and compute the steady-state Kalman gain.

        Parameters
        ----------
        linear : LinearModel
            The strip linearised about the operating voltage (`IPMCModel.linearize`).
        dt : float
            Sampling interval [s].
        current_noise : float
            RMS noise of the current measurement [A].
        voltage_noise : float
            RMS change per sample of the drive error w, a random walk the filter
            estimates alongside the state (amplifier gain and offset, and the
            model's errors seen as a voltage) [V] (default 0.05).
        state_noise : float
            Extra process noise on every state, relative to the state scale
            ``|B_d| * voltage_noise`` (default 1e-6).

        Returns
        -------
        SelfSensingEstimator
        """
        dt = check_positive("dt", dt, "s")
        current_noise = check_positive("current_noise", current_noise, "A")
        voltage_noise = check_positive("voltage_noise", voltage_noise, "V")
        names = tuple(linear.outputs)
        A, B = np.asarray(linear.A), np.asarray(linear.B)
        nx = A.shape[0]
        # exact zero-order-hold discretisation: expm of the augmented matrix
        M = np.zeros((nx + 1, nx + 1))
        M[:nx, :nx], M[:nx, nx:] = A * dt, B * dt
        E = scipy.linalg.expm(M)
        Ad, Bd = E[:nx, :nx], E[:nx, nx:]
        i, y = names.index("current"), names.index("displacement")
        C_i, C_y = linear.C[i:i + 1, :], linear.C[y:y + 1, :]
        D_i, D_y = float(linear.D[i, 0]), float(linear.D[y, 0])
        # Augmented with the drive error w (a random walk): the strip sees V + w in its
        # states and, through the feedthrough D_i, in the current at the same instant,
        # which a disturbance on the states alone cannot explain.
        Aa = np.block([[Ad, Bd], [np.zeros((1, nx)), np.ones((1, 1))]])
        Ca = np.hstack([C_i, [[D_i]]])
        scale = np.abs(Bd[:, 0]) * voltage_noise
        Q = np.diag(np.append((state_noise * scale) ** 2 + 1e-300, voltage_noise**2))
        R = np.array([[current_noise**2]])
        P = scipy.linalg.solve_discrete_are(Aa.T, Ca.T, Q, R)
        gain = P @ Ca.T @ np.linalg.inv(Ca @ P @ Ca.T + R)
        if not np.all(np.isfinite(gain)):
            raise InputError("the Kalman gain is not finite; check the noise levels and the linear model")
        return cls(Aa, np.vstack([Bd, [[0.0]]]), Ca, D_i, np.hstack([C_y, [[D_y]]]), D_y, gain, dt)

    def estimate(self, voltage, current, x0: np.ndarray | None = None) -> np.ndarray:
        """Deflection estimate [m] at every sample from the drive voltage [V] and the measured current [A].

        Parameters
        ----------
        voltage, current : array_like
            Samples at the estimator's ``dt`` (voltage held between samples).
        x0 : ndarray, optional
            Initial (augmented) state (deviation from the operating point; default rest).

        Returns
        -------
        ndarray
        """
        V = as_real_array("voltage", voltage).ravel()
        I = as_real_array("current", current).ravel()
        if V.shape != I.shape or not (np.all(np.isfinite(V)) and np.all(np.isfinite(I))):
            raise InputError(f"voltage and current must be finite and of one length; got {V.shape} and {I.shape}")
        x = np.zeros(self.Ad.shape[0]) if x0 is None else np.asarray(x0, dtype=float).copy()
        out = np.empty_like(V)
        for k in range(V.size):
            x = self.update(x, V[k], I[k])
            out[k] = self.deflection(x, V[k])
            x = self.predict(x, V[k])
        return out

    def update(self, x: np.ndarray, voltage: float, current: float) -> np.ndarray:
        """Measurement update of the state ``x`` with the current [A] measured under ``voltage`` [V]."""
        return x + self.gain[:, 0] * (current - self.C_i[0] @ x - self.D_i * voltage)

    def predict(self, x: np.ndarray, voltage: float) -> np.ndarray:
        """State one sample later with ``voltage`` [V] held."""
        return self.Ad @ x + self.Bd[:, 0] * voltage

    def deflection(self, x: np.ndarray, voltage: float = 0.0) -> float:
        """Deflection [m] of state ``x``; a predicted state gives a causal feedback signal."""
        return float(self.C_y[0] @ x + self.D_y * voltage)

    def predict_open_loop(self, voltage) -> np.ndarray:
        """Deflection [m] of the linear model driven by the voltage alone (no current): the baseline.

        Parameters
        ----------
        voltage : array_like
            Drive samples [V].

        Returns
        -------
        ndarray
        """
        V = as_real_array("voltage", voltage).ravel()
        x = np.zeros(self.Ad.shape[0])
        out = np.empty_like(V)
        for k in range(V.size):
            out[k] = self.C_y[0] @ x + self.D_y * V[k]
            x = self.Ad @ x + self.Bd[:, 0] * V[k]
        return out


def perturbed_parameters(params: Mapping[str, float], rel_sigma: Mapping[str, float], rng: np.random.Generator):
    """Parameters with independent log-normal errors of relative RMS ``rel_sigma[name]``.

    Parameters
    ----------
    params : Parameters
        The true set.
    rel_sigma : mapping
        Name -> relative standard error (e.g. an identification's stderr / value).
    rng : numpy.random.Generator
        Random source.

    Returns
    -------
    Parameters
    """
    return params.replace(**{k: params[k] * float(np.exp(rng.normal(0.0, s))) for k, s in rel_sigma.items()})
