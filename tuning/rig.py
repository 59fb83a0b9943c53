"""`VirtualRig`: the IPMC model standing in for the real device on the bench.

A tuning method is only convincing if it copes with what a real strip does,
so the rig is the strip model of `ipmc_opt` (an `IPMCPlant`) with

* **perturbed parameters**: the rig's strip differs from the nominal parameter
  set the engineer believes in: log-normal factors on the material parameters
  that vary most from strip to strip, drawn once from the rig's seed;
* **drift**: the strip dries out while it works; selected parameters change
  by a given relative amount per ``drift_time`` seconds of rig time
  (exponentially, so they never change sign), by default ``c_A`` and
  ``alpha_0`` losing 5 % per 10 minutes;
* **sensor noise** on the measured output and the drive limited to +-3 V
  (an experiment that saturates is flagged in its `ExperimentData`).

The drift follows the rig clock (``clock`` [s], advanced by every
experiment and by `idle`); within one experiment (seconds long, against a
drift time of minutes) the parameters are held at their value at the
experiment's start. `nominal_plant` returns the noise-free model with the
nominal parameters: what a tuner may use for stability checks or the
algorithmic gradient, never the rig's hidden truth.
"""

from __future__ import annotations

from typing import Callable, Mapping, Protocol, Sequence

import casadi as ca
import numpy as np

import ipmc_opt
from ipmc_opt import PARAM_NAMES, InputError, Parameters
from ipmc_opt.errors import check_positive, check_range

from .plants import IPMCPlant

__all__ = ["VirtualRig", "Mechanism", "StaticLoad", "DeviceMechanism", "attach_mechanism", "PERTURBED", "DRYING"]

#: Parameters perturbed from strip to strip by default (they vary most between samples).
PERTURBED = ("rho_s", "c_A", "r_c", "r_p", "alpha_0", "E")
#: Default drying drift: relative change per `drift_time` (c_A and alpha_0 decay).
DRYING = {"c_A": -0.05, "alpha_0": -0.05}


class Mechanism(Protocol):
    """A device the strip drives, as plant functions for `IPMCPlant` loops.

    ``plant_functions(model)`` returns CasADi Functions ``step(x, u, theta) ->
    x_next`` and ``output(x, theta) -> y`` with ``theta = [p (13), g (5), dt]``
    (the `IPMCPlant` convention), the output a function of the state only.
    ``name`` and ``unit`` describe the measured output.
    """

    name: str
    unit: str

    def plant_functions(self, model: ipmc_opt.IPMCModel) -> tuple[ca.Function, ca.Function]:
        """Step and output functions of the strip + mechanism."""


class StaticLoad:
    """A massless mechanism read from the strip outputs: ``y = measure(outputs, p, g)``.

    For loads whose own dynamics are far faster than the sampling (a membrane,
    soft tissue under a blade): the strip model's step is reused unchanged and
    the device output is a CasADi expression of the strip outputs at the
    sample instant (`ipmc_opt.OUTPUTS` rows, state-determined ones only), the
    parameters ``p`` and the geometry ``g``.

    Parameters
    ----------
    name, unit : str
        Measured quantity and its unit.
    measure : callable
        ``measure(y, p, g) -> SX`` with ``y`` the strip output column.
    key : tuple
        Structural identity of the mechanism (graphs are cached per key and
        model size; numeric mechanism constants belong in the key).
    """

    def __init__(self, name: str, unit: str, measure: Callable, key: tuple) -> None:
        self.name, self.unit, self.measure, self.key = name, unit, measure, tuple(key)

    def __repr__(self) -> str:
        return f"StaticLoad({self.name!r}, key={self.key!r})"

    def plant_functions(self, model: ipmc_opt.IPMCModel) -> tuple[ca.Function, ca.Function]:
        """Strip step unchanged; output ``measure`` of the strip outputs (cached).

        Parameters
        ----------
        model : ipmc_opt.IPMCModel

        Returns
        -------
        step, output : casadi.Function
        """
        return _static_load_functions(self, model.n, model.newton_iterations)


_LOAD_CACHE: dict = {}


def _static_load_functions(load: StaticLoad, n: int, iterations: int):
    key = (load.key, n, iterations)
    if key not in _LOAD_CACHE:
        step = ipmc_opt.IPMCModel(n_segments=n, newton_iterations=iterations).step_function()
        x = ca.SX.sym("x", step.size1_in(0))
        u = ca.SX.sym("u")
        th = ca.SX.sym("theta", len(PARAM_NAMES) + 6)
        p, g, dt = th[:13], th[13:18], th[18]
        xn, _ = step(x, u, p, g, dt)
        _, y0 = step(x, 0.0, p, g, dt)  # state-determined rows do not depend on the voltage
        out = load.measure(y0, p, g)
        _, yu = step(x, u, p, g, dt)
        if ca.depends_on(load.measure(yu, p, g), u):
            raise InputError(f"mechanism {load.name!r} reads an output that depends on the same-instant voltage")
        _LOAD_CACHE[key] = (ca.Function("load_step", [x, u, th], [xn], ["x", "u", "theta"], ["x_next"]),
                            ca.Function("load_output", [x, th], [out], ["x", "theta"], ["y"]))
    return _LOAD_CACHE[key]


class DeviceMechanism:
    """A device model with its own states (from `design`) as a rig mechanism.

    Wraps a device step function ``step(x, u, c_1, ..., c_k, p, g, dt) -> (x_next, y)``
    (the form of `design.finger_joint.FingerJoint.step_function` and
    `design.surgical_tool.SurgicalTool.step_function`: strip state plus the
    mechanism's states, ``y`` at the start of the interval) into the
    `IPMCPlant` form ``(x, u, theta)``, ``theta = [p, g, dt]``, measuring row
    ``row`` of ``y`` (which must be a state, independent of u).

    Parameters
    ----------
    device : object
        The device (kept as ``.device``, e.g. for its documentation figures).
    step : casadi.Function
        The device step function.
    constants : sequence of array_like
        The device's constant vectors ``c_1, ..., c_k`` (mechanism, tissue, tool).
        They are fixed for a device and enter the plant graph as constants; the
        graphs are cached per device constants and model size, while the strip
        parameters, geometry and dt stay inputs so drift and perturbation flow
        through.
    row : int
        Row of ``y`` that is measured.
    name, unit : str
        Measured quantity and unit.
    segments : int
        Strip segments of the device's strip model (checked against the rig model).
    """

    def __init__(self, device, step: ca.Function, constants: Sequence, row: int, name: str, unit: str,
                 segments: int) -> None:
        self.device, self.step, self.row, self.name, self.unit = device, step, int(row), name, unit
        self.constants = [np.asarray(c, dtype=float).ravel() for c in constants]
        self.segments = int(segments)
        # The step's identity is part of the key (two device variants may share a function
        # name); the cache keeps the step alive, so its id cannot be reused.
        self.key = (step.name(), id(step), self.row, tuple(tuple(c.tolist()) for c in self.constants))

    def __repr__(self) -> str:
        return f"DeviceMechanism({self.device!r}, output={self.name!r})"

    def plant_functions(self, model: ipmc_opt.IPMCModel) -> tuple[ca.Function, ca.Function]:
        """Step ``(x, u, theta) -> x_next`` and output ``(x, theta) -> y[row]`` (cached).

        Parameters
        ----------
        model : ipmc_opt.IPMCModel

        Returns
        -------
        step, output : casadi.Function
        """
        if model.n != self.segments:
            raise InputError(f"the device's strip has {self.segments} segments but the rig model has {model.n}; "
                             "build both with the same n_segments")
        key = self.key + (model.n, model.newton_iterations)
        if key not in _LOAD_CACHE:
            x = ca.SX.sym("x", self.step.size1_in(0))
            u = ca.SX.sym("u")
            th = ca.SX.sym("theta", len(PARAM_NAMES) + 6)
            p, g, dt = th[:13], th[13:18], th[18]
            consts = [ca.DM(c) for c in self.constants]
            xn, _ = self.step(x, u, *consts, p, g, dt)
            _, y0 = self.step(x, 0.0, *consts, p, g, dt)
            _, yu = self.step(x, u, *consts, p, g, dt)
            if ca.depends_on(yu[self.row], u):
                raise InputError(f"device output row {self.row} depends on the same-instant voltage")
            _LOAD_CACHE[key] = (ca.Function("device_step", [x, u, th], [xn], ["x", "u", "theta"], ["x_next"]),
                                ca.Function("device_output", [x, th], [y0[self.row]], ["x", "theta"], ["y"]),
                                self.step)
        return _LOAD_CACHE[key][:2]


def attach_mechanism(plant: IPMCPlant, mechanism: Mechanism) -> IPMCPlant:
    """Make ``plant`` measure through ``mechanism`` (its step and output functions).

    Parameters
    ----------
    plant : IPMCPlant
        Plant to modify in place (its closed loops, linearisation and CasADi
        closed-loop model then all use the mechanism).
    mechanism : Mechanism

    Returns
    -------
    IPMCPlant
        ``plant`` itself.
    """
    if not hasattr(mechanism, "plant_functions"):
        raise InputError(f"mechanism must provide plant_functions(model); got {type(mechanism).__name__}")
    plant._step, plant._out = mechanism.plant_functions(plant.model)
    plant.output = mechanism
    plant.mechanism = mechanism
    return plant


class VirtualRig(IPMCPlant):
    """The IPMC strip model as a virtual test rig: perturbed, drifting, noisy.

    Parameters
    ----------
    model : ipmc_opt.IPMCModel
        Strip model (small ``n_segments``, 6-10, keeps closed loops fast).
    params : Parameters, optional
        Nominal parameters (what the engineer believes; default the reference
        strip). The rig's own strip is these times the perturbation factors.
    dt : float
        Sampling period [s].
    output : str or callable, optional
        Measured output, as for `IPMCPlant` (a channel name or a CasADi-compatible
        map of the strip outputs).
    mechanism : Mechanism, optional
        Device the strip drives (finger lever, pump membrane, tissue under a
        blade, see `tuning.cases`); overrides ``output``.
    noise_std : float, optional
        Standard deviation of white sensor noise [output unit] (>= 0).
    voltage_limit : float, optional
        Drive limit [V] (default 3 V).
    geometry : Geometry, optional
        Strip geometry (default: the model's).
    perturbation : float, optional
        Relative standard deviation of the log-normal strip-to-strip factors
        on `perturbed`, in [0, 1] (default 0.1; 0 gives the nominal strip).
    perturbed : sequence of str, optional
        Parameter names to perturb (default `PERTURBED`).
    drift : mapping of str to float, optional
        Relative change of each named parameter per ``drift_time`` of rig time,
        each in [-0.99, 10] (default `DRYING`); ``{}`` for no drift.
    drift_time : float, optional
        Time scale of the drift [s] (> 0, default 600 s).
    seed : int, optional
        Seed of the strip perturbation; the noise generator uses ``seed + 1``.
    disturbance, input_disturbance : array_like, optional
        Deterministic output / input [V] disturbances in normal experiments.

    Attributes
    ----------
    nominal_params : Parameters
        The nominal set (the engineer's belief).
    params : Parameters
        The rig strip's parameters at clock 0 (perturbed; hidden truth).
    clock : float
        Rig time [s]; the drift follows it.
    experiments : int
        Number of experiments run so far.
    """

    def __init__(self, model: ipmc_opt.IPMCModel, params: Parameters | None = None, dt: float = 0.01, *,
                 output: str | Callable = "displacement", mechanism: Mechanism | None = None, noise_std: float = 0.0, voltage_limit: float = 3.0,
                 geometry: ipmc_opt.Geometry | None = None, perturbation: float = 0.1,
                 perturbed: Sequence[str] = PERTURBED, drift: Mapping[str, float] | None = None,
                 drift_time: float = 600.0, seed: int = 0, disturbance=None, input_disturbance=None) -> None:
        nominal = Parameters.reference() if params is None else params
        if not isinstance(nominal, Parameters):
            raise InputError(f"params must be an ipmc_opt.Parameters, got {type(nominal).__name__}")
        self.perturbation = check_range("perturbation", perturbation, 0.0, 1.0)
        self.drift = dict(DRYING if drift is None else drift)
        for name in list(perturbed) + list(self.drift):
            if name not in PARAM_NAMES:
                raise InputError(f"unknown parameter {name!r} in perturbed/drift; known: {', '.join(PARAM_NAMES)}")
        for name, rel in self.drift.items():
            check_range(f"drift[{name!r}]", rel, -0.99, 10.0)
        self.drift_time = check_positive("drift_time", drift_time, "s")
        try:
            self.seed = int(seed)
        except (TypeError, ValueError):
            raise InputError(f"seed = {seed!r} must be an integer") from None
        factors = np.exp(self.perturbation * np.random.default_rng(self.seed).standard_normal(len(perturbed)))
        p0 = nominal.vector()
        for name, f in zip(perturbed, factors):
            p0[PARAM_NAMES.index(name)] *= f
        self.nominal_params = nominal
        super().__init__(model, nominal.with_vector(p0), dt=dt, output=output, noise_std=noise_std,
                         voltage_limit=voltage_limit, geometry=geometry, disturbance=disturbance,
                         input_disturbance=input_disturbance, seed=self.seed + 1)
        self.mechanism = None
        if mechanism is not None:
            attach_mechanism(self, mechanism)
        self._p0 = p0
        self._drift_index = np.array([PARAM_NAMES.index(k) for k in self.drift], dtype=int)
        self._drift_rate = np.log1p(np.array(list(self.drift.values()), dtype=float)) / self.drift_time

    def __repr__(self) -> str:
        return (f"VirtualRig({self.model!r}, dt={self.dt:g}, output={self.output!r}, noise_std={self.noise_std:g}, "
                f"perturbation={self.perturbation:g}, drift={self.drift}, seed={self.seed})")

    def parameters_at(self, time: float | None = None) -> np.ndarray:
        """Parameter vector of the rig's strip at rig time ``time`` [s] (default: now).

        Parameters
        ----------
        time : float, optional
            Rig time [s].

        Returns
        -------
        ndarray
            (13,) values in `ipmc_opt.PARAM_NAMES` order.
        """
        t = self.clock if time is None else float(time)
        p = self._p0.copy()
        if self._drift_index.size:
            p[self._drift_index] *= np.exp(self._drift_rate * t)
        return p

    def drifted_params(self, time: float | None = None) -> Parameters:
        """`parameters_at` as a `Parameters` set.

        Parameters
        ----------
        time : float, optional
            Rig time [s] (default: now).

        Returns
        -------
        Parameters
        """
        return self.params.with_vector(self.parameters_at(time))

    def parameter_vector(self, experiment: int) -> np.ndarray:
        """The drifted parameters at the start of the experiment (held over it).

        Parameters
        ----------
        experiment : int
            Running experiment number (unused: the drift follows the clock).

        Returns
        -------
        ndarray
        """
        return self.parameters_at()

    def idle(self, seconds: float) -> None:
        """Let the rig sit (and dry) for ``seconds`` [s] between experiments.

        Parameters
        ----------
        seconds : float
            Idle time [s] (>= 0).
        """
        self.clock += check_range("seconds", seconds, 0.0, np.inf)

    def nominal_plant(self) -> IPMCPlant:
        """Noise-free `IPMCPlant` with the nominal parameters and the rig's output map.

        Returns
        -------
        IPMCPlant
            For stability checks and the algorithmic route (the engineer's model).
        """
        out = self.output if self.mechanism is None else "displacement"
        plant = IPMCPlant(self.model, self.nominal_params, dt=self.dt, output=out, noise_std=0.0,
                          voltage_limit=self.voltage_limit, geometry=self.geometry)
        if self.mechanism is not None:
            attach_mechanism(plant, self.mechanism)
        return plant
