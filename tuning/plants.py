"""Plants behind one experiment interface: ``plant.run(reference, controller) -> ExperimentData``.

A plant is anything with a sampling period ``dt``, an ``experiments`` counter
and ``run(reference, controller, rng=None, experiment="normal")`` that closes the
loop ``u = C_r r - C_y y`` sample by sample and returns what was measured.
`DiscretePlant` is a linear discrete system (scipy.signal.dlti conventions);
`IPMCPlant` any strip-driven device of `design` (a `design.device.SampledDevice`:
the free strip, finger joint, pump, manipulator axis, surgical tool, ...),
closed through its one-step function, with sensor noise and the drive
limited to +-3 V. `device_plant` builds it (or the virtual rig) from a device;
its CasADi functions are built once per device structure and measured output
(`plant_functions`).

Both also expose ``closed_loop_model()`` (the plant as CasADi step/output
functions) for the algorithmic route in `tuning.closed_loop`, and
``is_closed_loop_stable(controller)`` for the IFT safeguards.

``experiment`` is ``"normal"`` (reference r, with any deterministic
``disturbance``) or ``"gradient"`` (a special IFT experiment: the deterministic
disturbance is not applied, only the random noise, so the IFT estimate stays
unbiased).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import TYPE_CHECKING, Callable, Sequence

import casadi as ca
import numpy as np
from scipy import signal

import ipmc_opt
from ipmc_opt import InputError
from ipmc_opt.api import deprecated_attribute, renamed_keywords

from .closed_loop import ClosedLoop, PlantModel, check_reference
from .controllers import Controller, q_add, q_filter, q_from_z, q_mul, q_roots, z_from_q

if TYPE_CHECKING:  # the device protocol lives in design (tuning may import design)
    from design.device import SampledDevice

__all__ = ["ExperimentData", "DiscretePlant", "IPMCPlant", "PlantModel", "check_reference", "check_same_dt",
           "as_rng", "device_plant", "plant_functions", "split_theta"]

#: Relative tolerance on matching sampling periods.
DT_RTOL = 1e-9


@dataclass
class ExperimentData:
    """One closed-loop experiment.

    Attributes
    ----------
    r : ndarray
        Reference applied [output unit].
    y : ndarray
        Measured output (with noise) [output unit].
    u : ndarray
        Controller output u = C_r r - C_y y [input unit] (before the actuator
        limit; the IFT filter identities hold for this signal).
    u_applied : ndarray
        Input the plant received (after the actuator limit).
    saturated : bool
        True when the actuator limit clipped u at any sample (saturation
        breaks the IFT filter identities; the tuner flags the iteration).
    n_saturated : int
        Number of clipped samples.
    y_true : ndarray
        Noise- and disturbance-free plant output (simulation only).
    experiment : str
        ``"normal"`` or ``"gradient"``.
    index : int
        Running number of the experiment on this plant (1 = first).
    final_state : ndarray or None
        Plant state after the last sample (to continue a run).
    """

    r: np.ndarray
    y: np.ndarray
    u: np.ndarray
    u_applied: np.ndarray
    saturated: bool
    n_saturated: int
    y_true: np.ndarray
    experiment: str = "normal"
    index: int = 0
    final_state: np.ndarray | None = None

    def to_dict(self) -> dict:
        """JSON-ready dict of the records (lists) and flags."""
        return {"r": self.r.tolist(), "y": self.y.tolist(), "u": self.u.tolist(),
                "u_applied": self.u_applied.tolist(), "saturated": bool(self.saturated),
                "n_saturated": int(self.n_saturated), "experiment": self.experiment, "index": int(self.index)}


def as_rng(rng) -> np.random.Generator:
    """A numpy Generator from None, a seed or a Generator.

    Parameters
    ----------
    rng : None, int or numpy.random.Generator

    Returns
    -------
    numpy.random.Generator
    """
    if isinstance(rng, np.random.Generator):
        return rng
    return np.random.default_rng(rng)


def check_same_dt(plant, controller: Controller) -> None:
    """Raise `InputError` unless ``plant.dt`` equals ``controller.dt``.

    Parameters
    ----------
    plant, controller : objects with a ``dt`` attribute [s]
    """
    pdt, cdt = float(plant.dt), float(controller.dt)
    if abs(pdt - cdt) > DT_RTOL * max(abs(pdt), abs(cdt)):
        raise InputError(f"sampling periods differ: plant.dt = {pdt!r} s but controller.dt = {cdt!r} s; "
                         "build the controller with the plant's sampling period")


def _check_limit(name, value):
    if value is None:
        return None
    v = ipmc_opt.errors.check_positive(name, value)
    return v


def _check_disturbance(value, name="disturbance"):
    if value is None:
        return None
    d = np.asarray(value, dtype=float).ravel()
    bad = np.flatnonzero(~np.isfinite(d))
    if bad.size:
        raise InputError(f"{name}[{bad[0]}] = {d[bad[0]]!r} is not finite")
    return d


def _fit_length(d: np.ndarray | None, n: int, name: str) -> np.ndarray:
    if d is None:
        return np.zeros(n)
    if d.size < n:
        raise InputError(f"{name} has {d.size} samples but the reference has {n}; give at least as many")
    return d[:n]


class _PlantBase:
    """Shared bookkeeping: dt, noise, counters, disturbance, validation."""

    def __init__(self, dt, noise_std, input_limit, disturbance, input_disturbance, seed, noise=None):
        self.dt = ipmc_opt.errors.check_positive("dt", dt, "s")
        try:
            ns = float(noise_std)
        except (TypeError, ValueError):
            raise InputError(f"noise_std = {noise_std!r} is not a number") from None
        if not 0.0 <= ns < np.inf:
            raise InputError(f"noise_std = {noise_std!r} is out of range; it must be finite and >= 0")
        self.noise_std = ns
        if noise is not None:
            try:
                nb, na = q_from_z(*noise, name="noise filter")
            except (TypeError, ValueError) as exc:
                raise InputError(f"noise must be a (num, den) noise-shaping filter in powers of z: {exc}") from None
            if np.any(np.abs(q_roots(na)) >= 1.0):
                raise InputError(f"noise filter {noise!r} is unstable; its poles must lie inside the unit circle")
            self._noise_filter = (nb, na)
        else:
            self._noise_filter = None
        self.noise = noise
        self.input_limit = _check_limit("input_limit", input_limit)
        self.disturbance = _check_disturbance(disturbance, "disturbance")
        self.input_disturbance = _check_disturbance(input_disturbance, "input_disturbance")
        self.experiments = 0
        self._rng = as_rng(seed)

    def _noise(self, n: int, rng) -> np.ndarray:
        if self.noise_std == 0.0:
            return np.zeros(n)
        e = rng.normal(0.0, self.noise_std, n)
        if self._noise_filter is not None:
            e = q_filter(*self._noise_filter, e)
        return e

    def run(self, reference, controller: Controller, rng=None, experiment: str = "normal",
            initial_state=None) -> ExperimentData:
        """Run one closed-loop experiment from rest.

        Parameters
        ----------
        reference : array_like
            Reference r_k for each sample [output unit].
        controller : Controller
            Controller with the plant's sampling period.
        rng : None, int or numpy.random.Generator, optional
            Noise source (default: the plant's own seeded generator).
        experiment : {"normal", "gradient"}, optional
            ``"gradient"`` omits the deterministic disturbances (IFT special
            experiment); random noise is always present.
        initial_state : ndarray, optional
            Plant state to start from (default: rest).

        Returns
        -------
        ExperimentData
        """
        check_same_dt(self, controller)
        r = check_reference(reference)
        if experiment not in ("normal", "gradient"):
            raise InputError(f"experiment = {experiment!r}; choose 'normal' or 'gradient'")
        n = r.size
        rng = self._rng if rng is None else as_rng(rng)
        v = self._noise(n, rng)
        if experiment == "normal":
            v = v + _fit_length(self.disturbance, n, "disturbance")
            du = _fit_length(self.input_disturbance, n, "input_disturbance")
        else:
            du = np.zeros(n)
        self.experiments += 1
        y, yt, u, ua, xf = self._simulate(r, v, du, controller, initial_state)
        lim = self.input_limit
        nsat = 0 if lim is None else int(np.count_nonzero(np.abs(u) > lim))
        return ExperimentData(r=r, y=y, u=u, u_applied=ua, saturated=nsat > 0, n_saturated=nsat, y_true=yt,
                              experiment=experiment, index=self.experiments, final_state=xf)

    def casadi_closed_loop(self, controller: Controller, n_samples: int):
        """The noise-free closed loop with this plant as a CasADi graph (`tuning.closed_loop.ClosedLoop`).

        Parameters
        ----------
        controller : Controller
            Fixes the controller structure (parameters are an input).
        n_samples : int
            Record length.

        Returns
        -------
        ClosedLoop
        """
        return ClosedLoop(self.closed_loop_model(), controller, n_samples)

    def _clip(self, u: float) -> float:
        lim = self.input_limit
        return u if lim is None else min(max(u, -lim), lim)

    def is_closed_loop_stable(self, controller: Controller) -> bool:
        """True when every pole of ``closed_loop_poles`` lies strictly inside the unit circle.

        For the IPMC plants the poles are those of the sampled loop linearised at rest.

        Parameters
        ----------
        controller : Controller

        Returns
        -------
        bool
        """
        return bool(np.all(np.abs(self.closed_loop_poles(controller)) < 1.0))


class DiscretePlant(_PlantBase):
    """Linear discrete plant ``y = G(q) u + v`` (scipy.signal.dlti conventions).

    Parameters
    ----------
    num, den : sequence of float
        ``G(z) = num(z)/den(z)`` in descending powers of z. The relative degree
        is kept as an exact delay. The plant must be strictly proper (at least
        one sample of delay) so the loop has no algebraic loop.
    dt : float
        Sampling period [s].
    noise_std : float, optional
        Standard deviation of white measurement noise added to y (default 0).
    noise : (num, den), optional
        Noise-shaping filter H(z) (coloured noise H e, e white with
        ``noise_std``); default white noise.
    input_limit : float, optional
        Actuator limit |u| <= input_limit (default: none).
    disturbance : array_like, optional
        Deterministic output disturbance added in normal experiments.
    input_disturbance : array_like, optional
        Deterministic input disturbance (added to u) in normal experiments.
    random_state : int or numpy.random.Generator, optional
        Seed of the plant's own noise generator (``seed=`` is its deprecated alias).
    """

    @renamed_keywords(seed="random_state")
    def __init__(self, num: Sequence[float], den: Sequence[float], dt: float, noise_std: float = 0.0,
                 noise=None, input_limit: float | None = None, disturbance=None, input_disturbance=None,
                 random_state=None) -> None:
        super().__init__(dt, noise_std, input_limit, disturbance, input_disturbance, random_state, noise)
        self.b, self.a = q_from_z(num, den, name="plant")
        if self.b[0] != 0.0:
            raise InputError(f"plant num = {list(num)!r}, den = {list(den)!r} has direct feedthrough; "
                             "a sampled plant needs at least one sample of delay (deg num < deg den)")
        self.num, self.den = z_from_q(self.b, self.a)

    def __repr__(self) -> str:
        return f"DiscretePlant(num={self.num.tolist()}, den={self.den.tolist()}, dt={self.dt:g}, noise_std={self.noise_std:g})"

    @property
    def delay(self) -> int:
        """Input delay in samples (leading zeros of b(q^-1))."""
        return int(np.flatnonzero(self.b)[0]) if np.any(self.b) else len(self.b)

    def _simulate(self, r, v, du, controller, initial_state):
        runner = controller.start()
        b, a = self.b, self.a
        nb, na = b.size, a.size
        up = np.zeros(nb) if initial_state is None else np.asarray(initial_state, float)[:nb].copy()
        yp = np.zeros(na) if initial_state is None else np.asarray(initial_state, float)[nb:nb + na].copy()
        n = r.size
        y, yt, u, ua = (np.empty(n) for _ in range(4))
        for k in range(n):
            # up[i] = applied u_{k-i}, yp[i] = y_true_{k-i}; b[0] = 0 so y_k needs no u_k.
            ytk = (b[1:] @ up[:-1] - a[1:] @ yp[:-1])
            yk = ytk + v[k]
            uk = runner.step(r[k], yk)
            uak = self._clip(uk) + du[k]
            up = np.roll(up, 1)
            up[0] = uak
            yp = np.roll(yp, 1)
            yp[0] = ytk
            y[k], yt[k], u[k], ua[k] = yk, ytk, uk, uak
        return y, yt, u, ua, np.concatenate([up, yp])

    def frequency_response(self, f_hz) -> np.ndarray:
        """Complex frequency response G(e^{j 2 pi f dt}) at ``f_hz`` [Hz].

        Parameters
        ----------
        f_hz : array_like

        Returns
        -------
        ndarray
        """
        _, h = signal.freqz(self.num, self.den, worN=2 * np.pi * np.asarray(f_hz, float) * self.dt)
        return h

    def closed_loop_poles(self, controller: Controller) -> np.ndarray:
        """Poles of the loop with feedback controller C_y: roots of ``a D + b N_y``.

        Parameters
        ----------
        controller : Controller

        Returns
        -------
        ndarray
            Complex closed-loop poles in the z-plane.
        """
        ny, dc = q_from_z(*controller.minimal_transfer_function(), name="controller")
        char = q_add(q_mul(self.a, dc), q_mul(self.b, ny))
        return q_roots(char)

    def closed_loop_model(self) -> PlantModel:
        """The plant as CasADi step/output functions (state: past u and past y)."""
        nb, na = self.b.size, self.a.size
        key = ("DiscretePlant", nb, na)
        step, out = _discrete_plant_functions(nb, na)
        return PlantModel(step=step, output=out, x0=np.zeros(nb + na), theta=np.concatenate([self.b, self.a]),
                          input_limit=self.input_limit, key=key)


@lru_cache(maxsize=None)
def _discrete_plant_functions(nb: int, na: int):
    # One graph per (nb, na): the coefficients are theta.
    x = ca.SX.sym("x", nb + na)
    u = ca.SX.sym("u")
    th = ca.SX.sym("theta", nb + na)
    b, a = th[:nb], th[nb:]
    up, yp = x[:nb], x[nb:]
    yt = ca.dot(b[1:], up[:-1]) - ca.dot(a[1:], yp[:-1])
    xn = ca.vertcat(u, up[:-1], yt, yp[:-1])
    step = ca.Function("plant_step", [x, u, th], [xn], ["x", "u", "theta"], ["x_next"])
    out = ca.Function("plant_output", [x, th], [yt], ["x", "theta"], ["y"])
    return step, out


class IPMCPlant(_PlantBase):
    """A strip-driven device as a plant: drive voltage in, one measured output out.

    The loop is closed sample by sample through the device's step
    (`design.device.SampledDevice`, ``(x, u, c, p, g, dt) -> (x_next, y)``):
    at each sample the output is read (it is a state, independent of the
    voltage applied at the same instant), the controller chooses the voltage,
    the voltage is limited to +-``voltage_limit`` and held over the interval.
    Without a ``device`` the device is the free strip of ``model``
    (`design.device.StripDevice`, outputs `ipmc_opt.OUTPUTS`).

    Parameters
    ----------
    model : ipmc_opt.IPMCModel, optional
        Strip model (small ``n_segments``, e.g. 6-10, keeps tuning fast);
        default the device's.
    params : ipmc_opt.Parameters, optional
        Material parameters (default: the device's strip, else the reference strip).
    dt : float
        Sampling period [s].
    output : str or callable, optional
        Controlled output: the name of one of the device's state outputs
        (for the free strip ``displacement, tip_x, tip_y, tip_angle,
        blocked_force``; ``current`` depends on the same-instant voltage and
        cannot close a sampled loop), or ``f(y) -> scalar`` mapping the column
        of the device's outputs (CasADi SX) to the measured quantity.
    noise_std : float, optional
        Standard deviation of white sensor noise [output unit].
    voltage_limit : float, optional
        Drive limit [V] (default 3 V).
    geometry : ipmc_opt.Geometry, optional
        Strip size (default: the device's, else the model's).
    disturbance, input_disturbance : array_like, optional
        Deterministic output [output unit] / input [V] disturbances in normal
        experiments.
    random_state : int or numpy.random.Generator, optional
        Seed of the plant's own noise generator (``seed=`` is its deprecated alias).
    fast : bool, optional
        Run experiments with the tuning controllers as one compiled CasADi
        closed loop (`tuning.closed_loop`, the same sample sequence) when the
        parameters are constant over the experiment; False (or any other
        controller object) steps the loop in Python.
    device : design.device.SampledDevice, optional
        The device the strip drives (finger joint, pump, manipulator axis,
        surgical tool, ...): its step and constants define the plant.
    operating_voltage : float, optional
        Voltage of the operating point the stability checks linearise at
        [V] (default 0: rest).

    Notes
    -----
    Subclasses (e.g. a drifting virtual rig) override `parameter_vector`,
    which is called once per experiment with the experiment number and the
    elapsed rig time ``self.clock`` [s], and may return a (13,) vector or a
    (13, N) array of per-sample parameters.
    """

    @renamed_keywords(seed="random_state")
    def __init__(self, model: ipmc_opt.IPMCModel | None = None, params: ipmc_opt.Parameters | None = None,
                 dt: float = 0.01, output: str | Callable = "displacement", noise_std: float = 0.0,
                 voltage_limit: float | None = 3.0, geometry: ipmc_opt.Geometry | None = None, disturbance=None,
                 input_disturbance=None, random_state=None, fast: bool = True, device=None,
                 operating_voltage: float = 0.0) -> None:
        from design.device import SampledDevice, StripDevice

        if device is None:
            if not isinstance(model, ipmc_opt.IPMCModel):
                raise InputError(f"model must be an ipmc_opt.IPMCModel, got {type(model).__name__}")
            device = StripDevice(model, params, geometry)
        elif not isinstance(device, SampledDevice):
            raise InputError(f"device must be a design.device.SampledDevice, got {type(device).__name__}")
        if model is None:
            model = device.strip.model
        if not isinstance(model, ipmc_opt.IPMCModel):
            raise InputError(f"model must be an ipmc_opt.IPMCModel, got {type(model).__name__}")
        if model.n != device.strip.n_segments:
            raise InputError(f"the device's strip has {device.strip.n_segments} segments but the model has {model.n}; "
                             "build both with the same n_segments")
        if device.n_inputs != 1:
            raise InputError(f"{type(device).__name__} has {device.n_inputs} drive inputs; a tuning plant has one "
                             "(tune each axis on its own plant, e.g. ManipulatorAxes.axis())")
        super().__init__(dt, noise_std, voltage_limit, disturbance, input_disturbance, random_state)
        self.model = model
        self.device = device
        self.params = device.strip.params if params is None else params
        if not isinstance(self.params, ipmc_opt.Parameters):
            raise InputError(f"params must be an ipmc_opt.Parameters, got {type(self.params).__name__}")
        self.geometry = device.strip.geometry if geometry is None else geometry
        if not isinstance(self.geometry, ipmc_opt.Geometry):
            raise InputError(f"geometry must be an ipmc_opt.Geometry, got {type(self.geometry).__name__}")
        self.output = output
        self.fast = bool(fast)
        self.voltage_limit = self.input_limit
        self.operating_voltage = float(operating_voltage)
        self.clock = 0.0
        self.constants = np.asarray(device.constants(), dtype=float).ravel()
        self._key = (type(device).__name__, device.structure(), _output_key(output))
        self._step, self._out, self._lin = plant_functions(type(device), device.structure(), _output_key(output))

    def __repr__(self) -> str:
        return (f"IPMCPlant({self.device!r}, dt={self.dt:g}, output={self.output!r}, noise_std={self.noise_std:g}, "
                f"voltage_limit={self.input_limit!r})")

    @property
    def n_states(self) -> int:
        """Length of the carried step-function state (the device's `n_states`)."""
        return int(self._step.size1_in(0))

    @property
    def n_state(self) -> int:
        """Deprecated name of `n_states`."""
        deprecated_attribute(type(self).__name__, "n_state", "n_states")
        return self.n_states

    def parameter_vector(self, experiment: int) -> np.ndarray:
        """Parameters for experiment number ``experiment`` (override to drift).

        Parameters
        ----------
        experiment : int
            Running experiment number (1 = first).

        Returns
        -------
        ndarray
            (13,) or (13, N) parameter values in `ipmc_opt.PARAM_NAMES` order.
        """
        return self.params.vector()

    def theta(self, params: np.ndarray | None = None) -> np.ndarray:
        """Numeric plant data ``[p (13), g (5), dt, c]`` of the CasADi functions (`split_theta`)."""
        p = self.params.vector() if params is None else np.asarray(params, float)
        return np.concatenate([p, self.geometry.vector(), [self.dt], self.constants])

    def _simulate(self, r, v, du, controller, initial_state):
        n = r.size
        pv = np.asarray(self.parameter_vector(self.experiments), dtype=float)
        npar = len(ipmc_opt.PARAM_NAMES)
        if pv.shape not in ((npar,), (npar, n)):
            raise InputError(f"parameter_vector returned shape {pv.shape}; expected (13,) or (13, {n})")
        x = np.zeros(self.n_states) if initial_state is None else np.asarray(initial_state, float).ravel().copy()
        if x.shape != (self.n_states,):
            raise InputError(f"initial_state has {x.size} values; this plant's state has {self.n_states}")
        # An IFT injection experiment wraps the controller and adds a signal to its output
        # (`injection`); the compiled loop takes that signal as an input, as it does the noise.
        inner, injection = controller, None
        if not isinstance(controller, Controller) and isinstance(getattr(controller, "controller", None), Controller) \
                and getattr(controller, "injection", None) is not None:
            inner, injection = controller.controller, controller.injection
        if self.fast and pv.ndim == 1 and isinstance(inner, Controller):
            return self._simulate_graph(r, v, du, inner, x, pv, injection)
        if pv.ndim == 1:
            pv = np.repeat(pv[:, None], n, axis=1)
        runner = controller.start()
        y, yt, u, ua = (np.empty(n) for _ in range(4))
        for k in range(n):
            th = self.theta(pv[:, k])
            ytk = float(self._out(x, th))
            yk = ytk + v[k]
            uk = runner.step(r[k], yk)
            uak = self._clip(uk) + du[k]
            x = np.asarray(self._step(x, uak, th)).ravel()
            y[k], yt[k], u[k], ua[k] = yk, ytk, uk, uak
        return self._finish(y, yt, u, ua, x)

    def _finish(self, y, yt, u, ua, x):
        self.clock += y.size * self.dt
        if not np.all(np.isfinite(yt)):
            raise InputError("the IPMC simulation diverged (non-finite output); check the controller gains "
                             "and the parameters")
        return y, yt, u, ua, x

    def _simulate_graph(self, r, v, du, controller, x, pv, injection=None):
        # Same loop as the sample-by-sample path, as one compiled CasADi call (tuning.closed_loop).
        loop = ClosedLoop(self.closed_loop_model(), controller, r.size)
        res = loop.simulate(controller.parameters, r, v=v, d=du, theta=self.theta(pv), x0=x, injection=injection)
        ua = self._clip_array(res.u) + du
        return self._finish(res.y, res.y - v, res.u, ua, res.final_state)

    def _clip_array(self, u):
        lim = self.input_limit
        return u if lim is None else np.clip(u, -lim, lim)

    def closed_loop_model(self) -> PlantModel:
        """The device as CasADi step/output functions, ``theta = [p, g, dt, c]``."""
        # Structural key: the device class and structure and the measured output; the numbers are theta.
        return PlantModel(step=self._step, output=self._out, x0=np.zeros(self.n_states), theta=self.theta(),
                          input_limit=self.input_limit, key=("IPMCPlant",) + self._key)

    def linearization(self, voltage: float | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Exact discrete-time linearisation (A, B, C) of the sampled device.

        Derived by AD of the device's own step function (the same scheme that
        is simulated), about the steady state at ``voltage`` [V]. The
        device's `memory_states` (e.g. a cut depth, whose pole is z = 1
        whatever the loop) are dropped.

        Parameters
        ----------
        voltage : float, optional
            Operating-point voltage [V] (default: ``operating_voltage``).

        Returns
        -------
        A, B, C : ndarray
            ``x+ = A x + B u``, ``y = C x`` for the output of this plant.
        """
        voltage = self.operating_voltage if voltage is None else float(voltage)
        th = self.theta()
        key = (th.tobytes(), voltage)
        cache = self.__dict__.setdefault("_lin_cache", {})
        if key in cache:
            return cache[key]
        x0 = np.zeros(self.n_states)
        if voltage != 0.0:
            # March to the steady state of the discrete scheme (slow relaxation: many steps).
            for _ in range(20000):
                x0 = np.asarray(self._step(x0, voltage, th)).ravel()
        A, B, C = (np.asarray(m) for m in self._lin(x0, voltage, th))
        keep = [i for i in range(A.shape[0]) if i not in set(self.device.memory_states)]
        cache[key] = (A[np.ix_(keep, keep)], B[keep], C[:, keep])
        return cache[key]

    def closed_loop_poles(self, controller: Controller) -> np.ndarray:
        """Poles of the linearised sampled loop with the feedback part C_y.

        Parameters
        ----------
        controller : Controller

        Returns
        -------
        ndarray
        """
        A, B, C = self.linearization()
        num, den = controller.minimal_transfer_function()
        Ac, Bc, Cc, Dc = signal.tf2ss(num, den)
        # u = Cc xc + Dc e, e = -y = -C x; xc+ = Ac xc + Bc e.
        top = np.hstack([A - B @ (Dc @ C), B @ Cc])
        bot = np.hstack([-Bc @ C, Ac])
        return np.linalg.eigvals(np.vstack([top, bot]))


def device_plant(device: "SampledDevice", dt: float, output: str | Callable, *, rig: bool = False,
                 **options) -> "IPMCPlant":
    """The tuning plant of any `design.device.SampledDevice`.

    ``rig=False`` gives the noise-free model plant (`IPMCPlant`, its
    ``closed_loop_model()`` is the CasADi closed loop of the algorithmic and
    hybrid IFT); ``rig=True`` the virtual test rig (`tuning.rig.VirtualRig`:
    perturbed, drying, noisy strip) on which classical IFT experiments run.

    Parameters
    ----------
    device : design.device.SampledDevice
        A single-input device (for the manipulator: ``ManipulatorAxes.axis()``).
    dt : float
        Sampling period [s].
    output : str or callable
        Measured output (a state output of the device).
    rig : bool, optional
        Build the virtual rig instead of the model plant.
    **options
        Passed to `IPMCPlant` or `VirtualRig` (noise_std, random_state, drift, ...).

    Returns
    -------
    IPMCPlant or VirtualRig
    """
    if rig:
        from .rig import VirtualRig

        return VirtualRig(device.strip.model, device.strip.params, dt, device=device, output=output, **options)
    return IPMCPlant(device.strip.model, device.strip.params, dt=dt, output=output, device=device, **options)


def split_theta(th: "np.ndarray | ca.SX") -> tuple:
    """The parts ``(p[13], g[5], dt, c)`` of the plant data ``theta`` of `IPMCPlant` (numbers or SX).

    Parameters
    ----------
    th : array_like or casadi.SX

    Returns
    -------
    tuple
    """
    n_p = len(ipmc_opt.PARAM_NAMES)
    return th[:n_p], th[n_p:n_p + 5], th[n_p + 5], th[n_p + 6:]


def _output_key(output):
    # Callables are keyed by themselves (the cache holds a reference, so no id reuse).
    if isinstance(output, str):
        return output
    if callable(output):
        return ("callable", output)
    raise InputError(f"output = {output!r} must be an output name or a callable")


@lru_cache(maxsize=None)
def plant_functions(device_class: type, structure: tuple, output) -> tuple[ca.Function, ca.Function, ca.Function]:
    """Step, output and linearisation Functions of a device plant (built once per structure and output).

    ``step(x, u, theta) -> x_next``, ``output(x, theta) -> y`` and
    ``lin(x, u, theta) -> (dx_next/dx, dx_next/du, dy/dx)`` with ``theta =
    [p, g, dt, c]`` (`split_theta`).

    Parameters
    ----------
    device_class : type
        A `design.device.SampledDevice` subclass.
    structure : tuple
        Its structure (`SampledDevice.structure`).
    output : str or ("callable", f)
        Measured output.

    Returns
    -------
    tuple of casadi.Function
    """
    from design.device import device_step

    step = device_step(device_class, structure)
    names = device_class.output_names(*structure)
    nx, nc = step.size1_in(0), step.size1_in(2)
    x = ca.SX.sym("x", nx)
    u = ca.SX.sym("u")
    th = ca.SX.sym("theta", len(ipmc_opt.PARAM_NAMES) + 6 + nc)
    p, g, dt, c = split_theta(th)
    xn, yu = step(x, u, c, p, g, dt)
    _, y0 = step(x, 0.0, c, p, g, dt)
    if isinstance(output, str):
        if output not in names:
            raise InputError(f"output = {output!r}; choose one of {', '.join(names)}")
        pick = lambda y: y[names.index(output)]  # noqa: E731
    else:
        pick = lambda y: output[1](y)  # noqa: E731
    # The output must be a function of the state alone (read before u_k is chosen).
    if ca.depends_on(pick(yu), u):
        raise InputError(f"output {output!r} depends on the voltage at the same instant (like the current); "
                         "a sampled feedback loop needs an output that is a state")
    yo = pick(y0)
    f_step = ca.Function("plant_step", [x, u, th], [xn], ["x", "u", "theta"], ["x_next"])
    f_out = ca.Function("plant_output", [x, th], [yo], ["x", "theta"], ["y"])
    f_lin = ca.Function("plant_linearization", [x, u, th],
                        [ca.jacobian(xn, x), ca.jacobian(xn, u), ca.jacobian(yo, x)])
    return f_step, f_out, f_lin
