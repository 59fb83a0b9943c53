"""The device protocol shared by design and tuning: `SampledDevice`.

Every device of `design` (stepper motor, finger joint, micropump,
microgripper, two-axis micromanipulator, surgical tool) is a sampled plant
with one step signature

    step(x, u, c, p, g, dt) -> (x_next, y)

``x`` the carried state (the strip states of the model's own fixed-step
scheme plus the mechanism's states), ``u`` the drive voltage(s) held over the
interval [V], ``c`` the device's constant vector (`SampledDevice.constants`:
mechanism, load, sensor), ``p`` the 13 strip parameters, ``g`` the strip
geometry [L, W, H, s_m, s_f] and ``dt`` the sampling period [s]. ``y`` holds
the named outputs (`SampledDevice.outputs`, SI units in
`SampledDevice.output_units`) at the *start* of the interval. Nothing numeric
is baked into the graph, so one graph per structure (`SampledDevice.structure`:
segment count, Newton iterations, number of strips, ...) serves every
design, drifting strip and sampling period; the graphs derived from it (the
output map, the ``mapaccum`` record) are cached on that structure too.

A device implements `structure`, the static `build_step`, `constants` and
`natural_frequency`; the protocol derives `n_states`, `initial_state`,
`check_step`, `output_function` and `simulate` once for all of them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import TYPE_CHECKING, Callable

import casadi as ca
import numpy as np

from ipmc_opt.errors import InputError, check_positive
from ipmc_opt.parameters import PARAM_NAMES

from .strip import StripActuator, _voltage_array, check_state

if TYPE_CHECKING:
    import ipmc_opt

__all__ = ["SampledDevice", "StripDevice", "DeviceResponse", "device_step", "device_output", "device_record",
           "strip_symbols", "step_function_of"]


@dataclass
class DeviceResponse:
    """Open-loop time response of a device (SI).

    Attributes
    ----------
    t : ndarray
        Sample times [s].
    voltage : ndarray
        Drive voltages, shape (N,) or (N, n_inputs) [V].
    outputs : dict of str to ndarray
        Every named output at the sample instants (`SampledDevice.outputs`).
    units : dict of str to str
        SI unit of each output.
    final_state : ndarray
        State after the last sample (to continue a run).
    """

    t: np.ndarray
    voltage: np.ndarray
    outputs: dict
    units: dict
    final_state: np.ndarray

    def __getitem__(self, name: str) -> np.ndarray:
        return self.outputs[name]

    def to_dict(self) -> dict:
        """JSON-ready dict (lists of floats)."""
        return {"t": self.t.tolist(), "voltage": np.asarray(self.voltage).tolist(),
                "outputs": {k: np.asarray(v).tolist() for k, v in self.outputs.items()}, "units": dict(self.units)}


class SampledDevice:
    """Base of the six devices: one sampled step, named outputs, derived helpers.

    Subclasses set the class attributes `outputs`, `output_units`, `n_inputs`
    and `substeps` and implement `structure`, `build_step`, `constants` and
    `natural_frequency`; ``self.strip`` is the driving `StripActuator`.
    """

    #: Names of the rows of the step's output ``y``, in order.
    outputs: tuple[str, ...] = ()
    #: SI unit of each output.
    output_units: tuple[str, ...] = ()
    #: Drive voltages per sample (independently driven strips or strip pairs).
    n_inputs: int = 1
    #: Sub-steps of the mechanism's own integrator per sample; None for a
    #: quasi-static mechanism read from the strip state (no sub-steps to resolve).
    substeps: int | None = None
    #: Indices of states that are pure memories (a cut depth): their linearised
    #: pole sits at z = 1 whatever the controller, so stability checks drop them.
    memory_states: tuple[int, ...] = ()
    strip: StripActuator

    # ---- what a device implements ------------------------------------------------------
    def structure(self) -> tuple:
        """Hashable structural identity: everything `build_step` needs (no numeric data)."""
        return (self.strip.n_segments, self.strip.model.newton_iterations)

    @staticmethod
    def build_step(*structure) -> ca.Function:
        """The step Function ``(x, u, c, p, g, dt) -> (x_next, y)`` of a structure (pure SX)."""
        raise NotImplementedError

    @classmethod
    def output_names(cls, *structure) -> tuple[str, ...]:
        """Names of the output rows of a structure (default: the class's `outputs`)."""
        return tuple(cls.outputs)

    def constants(self) -> np.ndarray:
        """The constant vector ``c`` of the step (SI)."""
        raise NotImplementedError

    @property
    def natural_frequency(self) -> float:
        """Highest natural frequency the mechanism's sub-steps must resolve [rad/s]."""
        raise NotImplementedError(f"{type(self).__name__} is quasi-static (its mechanism is read from the strip "
                                  "state): it has no mechanism mode for check_step to resolve")

    # ---- derived once for every device ---------------------------------------------------
    def step_function(self) -> ca.Function:
        """One sample of the device, ``(x, u, c, p, g, dt) -> (x_next, y)`` (cached per structure)."""
        return device_step(type(self), self.structure())

    @property
    def n_states(self) -> int:
        """Length of the carried state, read from the step Function."""
        return int(self.step_function().size1_in(0))

    def initial_state(self) -> np.ndarray:
        """Rest state (all zero: strips uncharged, mechanism at rest)."""
        return np.zeros(self.n_states)

    @property
    def p_vector(self) -> np.ndarray:
        """Strip parameter vector (PARAM_NAMES order)."""
        return self.strip.p_vector

    @property
    def g_vector(self) -> np.ndarray:
        """Strip geometry vector [L, W, H, s_m, s_f] [m]."""
        return self.strip.g_vector

    def output_index(self, name: str) -> int:
        """Row of the output ``name`` in ``y``."""
        if name not in self.outputs:
            raise InputError(f"{type(self).__name__} has no output {name!r}; choose one of {', '.join(self.outputs)}")
        return self.outputs.index(name)

    def state_outputs(self) -> tuple[str, ...]:
        """Outputs that depend on the state only (a sampled feedback loop may measure these)."""
        return device_output(type(self), self.structure())[1]

    def output_function(self) -> ca.Function:
        """State-determined outputs ``(x, c, p, g) -> y[state_outputs]`` without taking a step."""
        return device_output(type(self), self.structure())[0]

    def check_step(self, dt: float) -> None:
        """Raise `InputError` if the sampling period ``dt`` [s] is too long for the mechanism's sub-steps.

        A mechanism integrated with `substeps` semi-implicit Euler steps per
        sample is accurate while ``omega dt / substeps`` stays below about 1
        (omega = `natural_frequency`); a quasi-static mechanism (``substeps``
        None) has no such limit, the strip's own scheme is implicit.
        """
        dt = check_positive("dt", dt, "s")
        if self.substeps is None:
            return
        w = self.natural_frequency
        if w * dt / self.substeps > 1.0:
            raise InputError(f"dt = {dt:g} s is too long for the {type(self).__name__} dynamics (natural frequency "
                             f"{w:.3g} rad/s = {w / (2 * math.pi):.3g} Hz); use dt <= {self.substeps / w:.3g} s")

    def simulate(self, t, voltage, x0: np.ndarray | None = None, **options):
        """Open-loop response to sampled voltages (zero-order hold).

        Parameters
        ----------
        t : array_like
            Uniform sample times [s].
        voltage : array_like
            Shape (N,) for a single drive or (N, n_inputs) [V].
        x0 : ndarray, optional
            Initial state (default rest).
        **options
            Passed to the device's response builder (e.g. ``rng`` for sensor noise).

        Returns
        -------
        DeviceResponse or the device's own response type
        """
        from ipmc_opt.model import check_time_and_input

        u = _voltage_array(voltage, "voltage")
        if u.ndim == 1 and self.n_inputs == 1:
            u2 = u[:, None]
        else:
            u2 = u
        if u2.ndim != 2 or u2.shape[1] != self.n_inputs:
            raise InputError(f"voltage must have shape (N, {self.n_inputs}) for {type(self).__name__}; got {u.shape}")
        t, _, dt = check_time_and_input(t, u2[:, 0])
        self.check_step(dt)
        x0 = check_state(x0, self.n_states)
        acc = device_record(type(self), self.structure(), t.size)
        X, Y = acc(x0, u2.T, self.constants(), self.p_vector, self.g_vector, dt)
        Y = np.asarray(Y)
        if not np.all(np.isfinite(Y)):
            raise InputError(f"the {type(self).__name__} simulation produced non-finite outputs; "
                             "shorten dt or lower the voltage")
        return self._response(t, u, Y, np.asarray(X)[:, -1], **options)

    def _response(self, t, u, Y, x_final, **options):
        if options:
            raise InputError(f"unknown option(s) {', '.join(options)} for {type(self).__name__}.simulate")
        return DeviceResponse(t=t, voltage=u, outputs=dict(zip(self.outputs, Y)),
                              units=dict(zip(self.outputs, self.output_units)), final_state=x_final)


# ---------------------------------------------------------------------------------
# Graph caches keyed by structure (device class + structure tuple), never by id().
# ---------------------------------------------------------------------------------
@lru_cache(maxsize=None)
def device_step(cls: type, structure: tuple) -> ca.Function:
    """Step Function of device class ``cls`` with ``structure`` (built once).

    Parameters
    ----------
    cls : type
        A `SampledDevice` subclass.
    structure : tuple
        Its `SampledDevice.structure`.

    Returns
    -------
    casadi.Function
    """
    step = cls.build_step(*structure)
    if step.n_in() != 6 or step.n_out() != 2:
        raise TypeError(f"{cls.__name__}.build_step must return (x, u, c, p, g, dt) -> (x_next, y); "
                        f"got {step.n_in()} inputs and {step.n_out()} outputs")
    names = cls.output_names(*structure)
    if step.size1_out(1) != len(names):
        raise TypeError(f"{cls.__name__}: the step has {step.size1_out(1)} outputs but {len(names)} names")
    return step


@lru_cache(maxsize=None)
def device_output(cls: type, structure: tuple) -> tuple[ca.Function, tuple[str, ...]]:
    """State-only output map of ``cls`` and the names of its rows (built once per structure).

    Parameters
    ----------
    cls : type
    structure : tuple

    Returns
    -------
    (casadi.Function, tuple of str)
    """
    step = device_step(cls, structure)
    x = ca.SX.sym("x", step.size1_in(0))
    u = ca.SX.sym("u", step.size1_in(1))
    c = ca.SX.sym("c", step.size1_in(2))
    p = ca.SX.sym("p", len(PARAM_NAMES))
    g = ca.SX.sym("g", 5)
    dt = ca.SX.sym("dt")
    _, y = step(x, u, c, p, g, dt)
    rows = [i for i in range(y.size1()) if not ca.depends_on(y[i], ca.vertcat(u, dt))]
    names = tuple(cls.output_names(*structure)[i] for i in rows)
    # Evaluated at u = 0 and dt = 1: the kept rows depend on neither, and the SX graph
    # keeps only what they need, so this costs far less than a step.
    _, y0 = step(x, ca.DM.zeros(u.size1()), c, p, g, 1.0)
    out = ca.Function(f"{step.name()}_output", [x, c, p, g], [ca.vertcat(*[y0[i] for i in rows])],
                      ["x", "c", "p", "g"], ["y"])
    return out, names


@lru_cache(maxsize=None)
def device_record(cls: type, structure: tuple, n_samples: int) -> ca.Function:
    """The step of ``cls`` repeated over ``n_samples`` with ``mapaccum`` (built once per structure and length).

    Parameters
    ----------
    cls : type
    structure : tuple
    n_samples : int

    Returns
    -------
    casadi.Function
    """
    step = device_step(cls, structure)
    return step.mapaccum(f"{step.name()}_record", int(n_samples))


def strip_symbols(n_inputs: int = 1, n_constants: int = 0):
    """The symbols of a device step: ``u[n_inputs], c[n_constants], p[13], g[5], dt`` (SX).

    Parameters
    ----------
    n_inputs, n_constants : int

    Returns
    -------
    tuple of casadi.SX
    """
    return (ca.SX.sym("u", n_inputs), ca.SX.sym("c", n_constants), ca.SX.sym("p", len(PARAM_NAMES)),
            ca.SX.sym("g", 5), ca.SX.sym("dt"))


def step_function_of(name: str, x, u, c, p, g, dt, x_next, y) -> ca.Function:
    """Wrap the expressions of a device step as the protocol's Function.

    Parameters
    ----------
    name : str
    x, u, c, p, g, dt : casadi.SX
        Inputs.
    x_next, y : casadi.SX
        Outputs.

    Returns
    -------
    casadi.Function
    """
    return ca.Function(name, [x, u, c, p, g, dt], [x_next, y], ["x", "u", "c", "p", "g", "dt"], ["x_next", "y"])


class StripDevice(SampledDevice):
    """The free strip as a device: the model's own step, outputs `ipmc_opt.OUTPUTS`, no constants.

    Parameters
    ----------
    model : ipmc_opt.IPMCModel
        Strip model (its segments, Newton iterations and sub-steps fix the structure).
    params : ipmc_opt.Parameters, optional
        Material parameters (default: the reference strip).
    geometry : ipmc_opt.Geometry, optional
        Strip size (default: the model's).
    """

    def __init__(self, model: "ipmc_opt.IPMCModel", params: "ipmc_opt.Parameters | None" = None,
                 geometry: "ipmc_opt.Geometry | None" = None) -> None:
        import ipmc_opt

        if not isinstance(model, ipmc_opt.IPMCModel):
            raise InputError(f"model must be an ipmc_opt.IPMCModel, got {type(model).__name__}")
        self.model = model
        self.strip = StripActuator(geometry or model.geometry, params, model.n)

    def __repr__(self) -> str:
        return f"StripDevice({self.model!r})"

    @classmethod
    def output_names(cls, *structure) -> tuple[str, ...]:
        """The model's `ipmc_opt.OUTPUTS`."""
        from ipmc_opt import OUTPUTS

        return tuple(OUTPUTS)

    @property
    def outputs(self) -> tuple[str, ...]:
        """The model's `ipmc_opt.OUTPUTS`."""
        return self.output_names()

    @property
    def output_units(self) -> tuple[str, ...]:
        """SI units of the model outputs."""
        units = {"current": "A", "tip_angle": "rad", "blocked_force": "N"}
        return tuple(units.get(k, "m") for k in self.outputs)

    def structure(self) -> tuple:
        """Segments, Newton iterations and sub-steps of the model."""
        return (self.model.n, self.model.newton_iterations, self.model.substeps)

    @staticmethod
    def build_step(n: int, iterations: int, substeps: int) -> ca.Function:
        """``(x, u, c[0], p, g, dt) -> (x_next, OUTPUTS)``: `ipmc_opt.IPMCModel.step_function`."""
        import ipmc_opt

        step = ipmc_opt.IPMCModel(n_segments=n, newton_iterations=iterations, substeps=substeps).step_function()
        x = ca.SX.sym("x", step.size1_in(0))
        u, c, p, g, dt = strip_symbols(1, 0)
        x_next, y = step(x, u, p, g, dt)
        return step_function_of("strip_step", x, u, c, p, g, dt, x_next, y[:len(ipmc_opt.OUTPUTS)])

    def constants(self) -> np.ndarray:
        """No constants (empty vector)."""
        return np.zeros(0)

    @property
    def natural_frequency(self) -> float:
        """First bending mode of the strip [rad/s] (the model's implicit scheme needs no limit on dt)."""
        return self.model.first_mode_frequency(self.strip.params, self.strip.geometry)


def quasi_static_step(name: str, n: int, iterations: int, n_constants: int, load: Callable) -> ca.Function:
    """Step of a device whose mechanism is read from the strip state (no states of its own).

    Parameters
    ----------
    name : str
        Function name.
    n, iterations : int
        Strip segments and Newton iterations.
    n_constants : int
        Length of the device's constant vector ``c``.
    load : callable
        ``load(y_free, k_b, c, current) -> y`` (SX): the outputs from the
        strip's free deflection at the contact, its tip stiffness
        ``3 E I / s_f^3``, the constants and the strip current.

    Returns
    -------
    casadi.Function
        ``(x, u, c, p, g, dt) -> (x_next, y)``.
    """
    from ipmc_opt import equations as eq

    from .strip import _dynamic_step

    strip_step = _dynamic_step(n, iterations)
    x = ca.SX.sym("x", strip_step.size1_in(0))
    u, c, p, g, dt = strip_symbols(1, n_constants)
    x_next, y_free, _, current = strip_step(x, u, p, g, dt)
    y = load(y_free, eq.unpack(p, g, n).stiffness_force, c, current)
    return step_function_of(name, x, u, c, p, g, dt, x_next, y)
