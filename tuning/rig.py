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

from typing import Callable, Mapping, Sequence

import numpy as np

import ipmc_opt
from ipmc_opt import PARAM_NAMES, InputError, Parameters
from ipmc_opt.api import renamed_keywords
from ipmc_opt.errors import check_positive, check_range

from .plants import IPMCPlant

__all__ = ["VirtualRig", "PERTURBED", "DRYING"]

#: Parameters perturbed from strip to strip by default (they vary most between samples).
PERTURBED = ("rho_s", "c_A", "r_c", "r_p", "alpha_0", "E")
#: Default drying drift: relative change per `drift_time` (c_A and alpha_0 decay).
DRYING = {"c_A": -0.05, "alpha_0": -0.05}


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
        Measured output, as for `IPMCPlant` (the name of a state output of the
        device, or a CasADi-compatible map of its outputs).
    device : design.device.SampledDevice, optional
        Device the strip drives (finger joint, pump membrane, manipulator
        axis, surgical tool, see `tuning.cases`); default the free strip of
        ``model``. Its strip's parameters are the nominal ones unless
        ``params`` is given.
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
    random_state : int or numpy.random.Generator, optional
        Seed of the strip perturbation; the noise generator uses ``seed + 1``
        (a Generator gives the seed: one integer drawn from it). ``seed=`` is
        its deprecated alias; the integer is kept as ``seed``.
    disturbance, input_disturbance : array_like, optional
        Deterministic output / input [V] disturbances in normal experiments.
    operating_voltage : float, optional
        Operating point [V] of the stability checks (`IPMCPlant.linearization`; default 0, rest).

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

    @renamed_keywords(seed="random_state")
    def __init__(self, model: ipmc_opt.IPMCModel, params: Parameters | None = None, dt: float = 0.01, *,
                 output: str | Callable = "displacement", device=None, noise_std: float = 0.0, voltage_limit: float = 3.0,
                 geometry: ipmc_opt.Geometry | None = None, perturbation: float = 0.1,
                 perturbed: Sequence[str] = PERTURBED, drift: Mapping[str, float] | None = None,
                 drift_time: float = 600.0, random_state: int | np.random.Generator = 0, disturbance=None,
                 input_disturbance=None,
                 operating_voltage: float = 0.0) -> None:
        if params is None and device is not None:
            params = device.strip.params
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
        if isinstance(random_state, np.random.Generator):
            random_state = int(random_state.integers(0, 2**31 - 1))
        try:
            self.seed = int(random_state)
        except (TypeError, ValueError):
            raise InputError(f"random_state = {random_state!r} must be an integer or a numpy Generator") from None
        factors = np.exp(self.perturbation * np.random.default_rng(self.seed).standard_normal(len(perturbed)))
        p0 = nominal.vector()
        for name, f in zip(perturbed, factors):
            p0[PARAM_NAMES.index(name)] *= f
        self.nominal_params = nominal
        super().__init__(model, nominal.with_vector(p0), dt=dt, output=output, noise_std=noise_std,
                         voltage_limit=voltage_limit, geometry=geometry, disturbance=disturbance,
                         input_disturbance=input_disturbance, random_state=self.seed + 1, device=device,
                         operating_voltage=operating_voltage)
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

    def nominal_plant(self, operating_voltage: float | None = None) -> IPMCPlant:
        """Noise-free `IPMCPlant` of the rig's device with the nominal parameters.

        Parameters
        ----------
        operating_voltage : float, optional
            Operating point of its stability checks [V] (default: the rig's).

        Returns
        -------
        IPMCPlant
            For stability checks and the algorithmic route (the engineer's model).
        """
        v = self.operating_voltage if operating_voltage is None else float(operating_voltage)
        return IPMCPlant(self.model, self.nominal_params, dt=self.dt, output=self.output, noise_std=0.0,
                         voltage_limit=self.voltage_limit, geometry=self.geometry, device=self.device,
                         operating_voltage=v)
