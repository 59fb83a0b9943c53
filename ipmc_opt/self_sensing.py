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

`SelfSensingEstimator.estimate_nonlinear` keeps the gain but predicts with the
nonlinear strip itself (a constant-gain extended filter), which removes the
linear filter's floor: at +-1 V the faradaic current and the large-deflection
geometry, which the linearisation at 0 V reads as a drive error.

The state is augmented with a drive error w (a random walk: amplifier gain and
offset, and model errors that look like a voltage), which enters the states
through B_d and the current at once through D_I; a small process noise on
every state keeps the filter from trusting the model more than its parameters
deserve; ``R`` is the current noise variance.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np
import scipy.linalg

from .errors import InputError, NumericalError, as_real_array, check_integer, check_positive, check_range
from .linear import LinearModel
from .parameters import PARAM_NAMES, Parameters

__all__ = ["SelfSensingEstimator", "draw_parameters", "estimation_error", "perturbed_parameters", "pink_multisine"]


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

    def estimate_nonlinear(self, model, params: Parameters, voltage, current) -> np.ndarray:
        """Deflection estimate [m] with the nonlinear strip as the prediction and this filter's gain.

        A constant-gain extended filter: each sample the strip's own step
        function (`IPMCModel.step_function`: faradaic branch, large deflection)
        predicts the current and the deflection under the voltage plus the
        estimated drive error; the innovation (measured minus predicted
        current) corrects state and drive error through the steady-state gain
        of the linear design, and the correction is carried to the next sample
        by the linear model. The linear filter's floor, the faradaic current
        and the geometry it reads as a drive error, is gone; the drive error
        is still estimated. About 5x the cost of `estimate` (one step call per
        sample).

        Parameters
        ----------
        model : IPMCModel
            The strip whose linearisation built this estimator (same segments).
        params : Parameters
            The parameters of that linearisation.
        voltage, current : array_like
            Samples at the estimator's ``dt`` (voltage held between samples).

        Returns
        -------
        ndarray

        Raises
        ------
        InputError
            The estimator's state does not match the model's, or bad samples.
        """
        V = as_real_array("voltage", voltage).ravel()
        I = as_real_array("current", current).ravel()
        if V.shape != I.shape or not (np.all(np.isfinite(V)) and np.all(np.isfinite(I))):
            raise InputError(f"voltage and current must be finite and of one length; got {V.shape} and {I.shape}")
        ns = int(model.n_states)
        if self.Ad.shape[0] != ns + 1:
            raise InputError(f"the estimator has {self.Ad.shape[0] - 1} states and the model {ns}; "
                             f"design it on model.linearize(params) of the same model")
        step = model.step_function()
        p, g = params.vector(), model.geometry.vector()
        carry = model.initial_carry(params=params)
        Kx, Kw = self.gain[:-1, 0], float(self.gain[-1, 0])
        Ax, Bw = self.Ad[:ns, :ns], self.Ad[:ns, ns]
        Cy, Dy = self.C_y[0, :ns], float(self.C_y[0, ns])
        w = 0.0
        out = np.empty_like(V)
        for k in range(V.size):
            nxt, y = step(carry, V[k] + w, p, g, self.dt)
            nxt, y = np.asarray(nxt, dtype=float).ravel(), np.asarray(y, dtype=float).ravel()
            e = I[k] - y[0]  # the current at the start of the interval, under the voltage applied
            dx, dw = Kx * e, Kw * e
            out[k] = y[1] + Cy @ dx + Dy * dw
            nxt[:ns] += Ax @ dx + Bw * dw  # the correction, carried one sample by the linear model
            carry, w = nxt, w + dw
        if not np.all(np.isfinite(out)):
            raise NumericalError("the nonlinear self-sensing estimate is not finite; check the current's scale (A)")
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


def draw_parameters(params: Parameters, names: Sequence[str], covariance, size: int,
                    random_state: int | np.random.Generator | None = None) -> list[Parameters]:
    """Parameter sets drawn from an identification's covariance (multivariate normal in the fit's coordinates).

    The fit estimates ``z = log(p)`` for parameters whose ``transform`` is
    ``"log"`` and ``z = p`` for the others, and its covariance is that of ``z``
    (`identification.IPMCIdentifier.covariance_`, in the order of its
    ``free_names_``). Drawing ``z`` from the joint normal keeps the
    correlations: alpha_0 and E are each known to about 1 % but their ratio,
    which sets the deflection per charge, far better, and independent draws
    with the same standard errors would overstate the error of an estimator
    built on them.

    Parameters
    ----------
    params : Parameters
        The fitted set (the mean of the draws); names not in ``names`` are kept.
    names : sequence of str
        The free parameters, in the order of ``covariance``.
    covariance : array_like
        Covariance of the fit's internal coordinates, ``len(names)`` square.
    size : int
        Number of draws K.
    random_state : int or numpy.random.Generator, optional
        Random source (default seeded 0, reproducible).

    Returns
    -------
    list of Parameters

    Raises
    ------
    InputError
        An unknown name, a covariance of the wrong shape, not finite or not
        positive semi-definite.
    """
    names = list(names)
    unknown = [n for n in names if n not in PARAM_NAMES]
    if unknown:
        raise InputError(f"unknown parameter name(s) {', '.join(unknown)}; the covariance must be over {', '.join(PARAM_NAMES)}")
    size = check_integer("size", size, 1)
    cov = as_real_array("covariance", covariance)
    if cov.shape != (len(names), len(names)) or not np.all(np.isfinite(cov)):
        raise InputError(f"covariance has shape {cov.shape} for {len(names)} names and must be finite; "
                         f"pass the fit's covariance_ with its free_names_")
    cov = 0.5 * (cov + cov.T)
    w, v = np.linalg.eigh(cov) if names else (np.zeros(0), np.zeros((0, 0)))
    if w.size and w.min() < -1e-9 * max(w.max(), 0.0):
        raise InputError(f"covariance is not positive semi-definite (smallest eigenvalue {w.min():.3g}); "
                         f"pass the fit's covariance_ unchanged")
    # the symmetric square root handles the near-singular covariances of strongly correlated fits
    root = v * np.sqrt(np.clip(w, 0.0, None))
    log = np.array([params.entries[n].transform == "log" for n in names], dtype=bool)
    z0 = np.array([np.log(params[n]) if lg else params[n] for n, lg in zip(names, log)])
    rng = _generator(random_state, 0)
    out = []
    for _ in range(size):
        z = z0 + root @ rng.standard_normal(len(names))
        out.append(params.replace(**{n: float(np.exp(zi) if lg else zi) for n, zi, lg in zip(names, z, log)}))
    return out


def estimation_error(estimate, truth, edge: float = 0.1) -> dict[str, float]:
    """RMS error of a deflection estimate relative to the true deflection's range, overall and at both ends.

    Parameters
    ----------
    estimate, truth : array_like
        Estimated and true deflection [m], one sample each.
    edge : float
        Fraction of the record in the ``first`` and ``last`` windows (default
        0.1): their ratio measures the drift of a long record.

    Returns
    -------
    dict
        ``rms``, ``first``, ``last``: RMS error / (max - min of the truth) over
        the record, its first and its last ``edge`` of the samples.
    """
    y, x = as_real_array("estimate", estimate).ravel(), as_real_array("truth", truth).ravel()
    edge = check_range("edge", edge, 0.0, 0.5, low_open=True)
    if y.shape != x.shape or x.size < 2:
        raise InputError(f"estimate and truth must be of one length >= 2; got {y.shape} and {x.shape}")
    span = float(np.ptp(x))
    if not span > 0:
        raise InputError("the true deflection is constant; its range cannot scale the error")
    k = max(1, int(round(edge * x.size)))

    def rel(s: slice) -> float:
        return float(np.sqrt(np.mean((y[s] - x[s]) ** 2)) / span)

    return {"rms": rel(slice(None)), "first": rel(slice(0, k)), "last": rel(slice(-k, None))}


def pink_multisine(t, peak: float, df: float = 0.05, n_lines: int = 39,
                   random_state: int | np.random.Generator | None = 1) -> np.ndarray:
    """Band-limited random drive: lines at df, 2 df, ... n_lines df with amplitude 1/sqrt(f), random phases.

    The test drive of the self-sensing figures (default 0.05-1.95 Hz, a
    period of 1/df = 20 s), scaled so that its largest sample is ``peak``.

    Parameters
    ----------
    t : array_like
        Sample times [s].
    peak : float
        Largest absolute value of the drive [V].
    df : float
        Line spacing [Hz] (default 0.05).
    n_lines : int
        Number of lines (default 39).
    random_state : int or numpy.random.Generator, optional
        Source of the phases (default seeded 1).

    Returns
    -------
    ndarray
        The drive [V] at ``t``.
    """
    t = as_real_array("t", t).ravel()
    peak = check_positive("peak", peak, "V")
    df = check_positive("df", df, "Hz")
    n_lines = check_integer("n_lines", n_lines, 1)
    rng = _generator(random_state, 1)
    f = np.arange(1, n_lines + 1) * df
    v = sum(np.sin(2 * np.pi * fk * t + rng.uniform(0, 2 * np.pi)) / np.sqrt(fk) for fk in f)
    return peak * v / np.max(np.abs(v))


def _generator(random_state, default: int) -> np.random.Generator:
    if isinstance(random_state, np.random.Generator):
        return random_state
    return np.random.default_rng(default if random_state is None else check_integer("random_state", random_state, 0))
