"""Weighted residuals of the IPMC model against measured experiments, with exact Jacobians.

One intensive parameter set is fitted to several experiments at once (strips of
different sizes included: geometry is an input of every graph). The free
parameters are fitted in *internal coordinates*: ``z = log(p)`` for parameters
whose ``transform`` is ``"log"`` and ``z = p`` for the linear ones (beta), so a
Gauss-Newton step is scale-free across parameters that span decades.

For each experiment the residual of channel c is ``(y_model_c - y_data_c) /
sigma_c``; the model output rows are those of ``ipmc_opt.OUTPUTS`` (current row
0, displacement row 1, blocked force row 5: a force record is a blocked-force
experiment). The residual and its Jacobian with respect to ``z`` are one CasADi
Function of ``(z, p_fixed, u, g, dt, y_data, weights, x0)`` built once per
(record length, measured channels, free set, n_segments) and cached: the data
are inputs, never constants in the graph.

Sensing records (``identification.sensing.SensingRecord``: the strip bent by
a probe, its terminals measured) join the same stacked residual: their
channels ``current_A``, ``terminal_voltage_V`` and ``reaction_force_N`` are
rows of the sensing simulator (`ipmc_opt.sensing.sensing_simulator`), each
with its own noise weight, and their Jacobian is the exact derivative of that
simulator. The fitted vector then has the 13 strip parameters and
``gamma_s``; while ``gamma_s`` is tied to ``alpha_0`` (the default) the
sensing graphs use alpha_0 for it, so the alpha_0 column carries both paths.
"""

from __future__ import annotations

import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Mapping, Sequence

import casadi as ca
import numpy as np

import ipmc_opt
from ipmc_opt import PARAM_NAMES, InputError, Parameters
from ipmc_opt.parameters import ALL_PARAM_NAMES
from ipmc_opt.sensing import SENSING_OUTPUTS, sensing_simulator

__all__ = [
    "CHANNEL_ROWS",
    "CHANNEL_UNITS",
    "SENSING_CHANNEL_ROWS",
    "SENSING_CHANNEL_UNITS",
    "sensing_residual_function",
    "sensing_jacobian_function",
    "estimate_noise_sigma",
    "InternalCoordinates",
    "ResidualProblem",
    "nrmse",
    "reset_timings",
    "timings",
]

#: Measured channel -> row of the simulator output (``ipmc_opt.OUTPUTS``).
CHANNEL_ROWS = {
    "current_A": ipmc_opt.OUTPUTS.index("current"),
    "displacement_m": ipmc_opt.OUTPUTS.index("displacement"),
    "force_N": ipmc_opt.OUTPUTS.index("blocked_force"),
}
#: SI unit of each measured channel.
CHANNEL_UNITS = {"current_A": "A", "displacement_m": "m", "force_N": "N"}
#: Measured channel of a sensing record -> row of the sensing simulator output (`ipmc_opt.sensing.SENSING_OUTPUTS`).
SENSING_CHANNEL_ROWS = {
    "current_A": SENSING_OUTPUTS.index("current"),
    "terminal_voltage_V": SENSING_OUTPUTS.index("voltage"),
    "reaction_force_N": SENSING_OUTPUTS.index("force"),
}
#: SI unit of each sensing channel.
SENSING_CHANNEL_UNITS = {"current_A": "A", "terminal_voltage_V": "V", "reaction_force_N": "N"}
#: Largest value a linear parameter may take when its upper end is open (beta < 1).
_OPEN_MARGIN = 1e-6


def estimate_noise_sigma(y: np.ndarray, order: int = 3) -> float:
    """Estimate the white-noise standard deviation of a sampled record.

    Differences of order ``k`` cancel a smooth signal (polynomials of degree
    < k, and slow sines by a factor ``(2 pi f dt)^k``) while white noise of
    standard deviation sigma gets the standard deviation
    ``sigma * sqrt(C(2k, k))``. The median absolute deviation of the
    differences is robust against the few samples where the signal is not
    smooth (voltage steps, ringing), so

        sigma = 1.4826 * MAD(diff_k(y)) / sqrt(C(2k, k)).

    Parameters
    ----------
    y : ndarray
        Samples of one channel (uniform sampling).
    order : int, optional
        Difference order k (default 3).

    Returns
    -------
    float
        Estimated sigma, in the unit of ``y``; never zero (a noise-free record
        gets a floor of ``1e-9`` times its range so weights stay finite).

    Raises
    ------
    ipmc_opt.InputError
        Too short or constant record.
    """
    y = np.asarray(y, dtype=float).ravel()
    if y.size < order + 2:
        raise InputError(f"a record of {y.size} samples is too short to estimate its noise; give sigma explicitly")
    d = np.diff(y, n=order)
    mad = float(np.median(np.abs(d - np.median(d))))
    from math import comb

    sigma = 1.4826 * mad / np.sqrt(comb(2 * order, order))
    span = float(np.ptp(y))
    if span == 0:
        raise InputError("the record is constant, so its noise cannot be estimated; give the noise sigma explicitly (--sigma)")
    return max(sigma, 1e-9 * span)


def nrmse(model: np.ndarray, data: np.ndarray) -> float:
    """Root-mean-square error normalised by the peak-to-peak range of the data.

    Parameters
    ----------
    model, data : ndarray
        Prediction and measurement of one channel (same length).

    Returns
    -------
    float
        ``rms(model - data) / (max(data) - min(data))`` (dimensionless; inf
        for a constant record that the model misses).
    """
    model = np.asarray(model, dtype=float).ravel()
    data = np.asarray(data, dtype=float).ravel()
    rms = float(np.sqrt(np.mean((model - data) ** 2)))
    span = float(np.ptp(data))
    if span == 0:
        return 0.0 if rms == 0 else float("inf")
    return rms / span


@dataclass(frozen=True)
class InternalCoordinates:
    """Map between physical values and the fit's internal coordinates.

    Parameters
    ----------
    names : tuple of str
        Free parameter names (canonical order).
    log : tuple of bool
        True where the internal coordinate is ``log(value)``.
    """

    names: tuple[str, ...]
    log: tuple[bool, ...]

    @classmethod
    def for_names(cls, names: Sequence[str], params: Parameters) -> "InternalCoordinates":
        """Coordinates of ``names`` using each parameter's ``transform``."""
        names = tuple(names)
        return cls(names, tuple(params.entries[n].transform == "log" for n in names))

    def to_internal(self, values: Sequence[float]) -> np.ndarray:
        """Physical values [SI] -> internal coordinates."""
        v = np.asarray(values, dtype=float)
        mask = np.asarray(self.log, dtype=bool)
        with np.errstate(divide="ignore"):
            return np.where(mask, np.log(np.where(mask, v, 1.0)), v)

    def to_physical(self, z: Sequence[float]) -> np.ndarray:
        """Internal coordinates -> physical values [SI]."""
        z = np.asarray(z, dtype=float)
        return np.where(np.asarray(self.log, dtype=bool), np.exp(z), z)

    def bounds(self, params: Parameters, factor: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Internal bounds from the admissible ranges.

        ``factor`` (for log parameters) narrows the search to
        ``[start / factor, start * factor]`` inside the admissible range, which
        keeps a fit away from values where the model overflows (sinh of a huge
        ratio), not a statement about the physics.
        """
        lo, hi = params.bounds(self.names)
        lo = lo.astype(float).copy()
        hi = hi.astype(float).copy()
        for i, n in enumerate(self.names):
            e = params.entries[n]
            if self.log[i] and factor is not None:
                lo[i] = max(lo[i], e.value / factor)
                hi[i] = min(hi[i], e.value * factor)
            if not self.log[i]:
                if e.upper_open:
                    hi[i] = hi[i] - _OPEN_MARGIN * max(1.0, abs(hi[i]))
                if e.lower_open:
                    lo[i] = lo[i] + _OPEN_MARGIN * max(1.0, abs(lo[i]))
        return self.to_internal(lo), self.to_internal(hi)


# ---------------------------------------------------------------------------------
# Cached CasADi graphs
# ---------------------------------------------------------------------------------
@lru_cache(maxsize=None)
def _model(n_segments: int, substeps: int = 1) -> ipmc_opt.IPMCModel:
    # The geometry of this instance is never used: every graph takes g as input.
    return ipmc_opt.IPMCModel(ipmc_opt.Geometry.reference(), n_segments=n_segments, substeps=substeps)


#: Measured channel -> name in ``ipmc_opt.OUTPUTS``.
_OUTPUT_NAME = {c: ipmc_opt.OUTPUTS[r] for c, r in CHANNEL_ROWS.items()}
#: Outputs of every sensitivity graph built for a fit (all fittable channels).
_SENS_OUTPUTS = tuple(_OUTPUT_NAME[c] for c in CHANNEL_ROWS)

#: Time spent since `reset_timings` [s] and call counts, for ``ipmc identify --verbose``.
_TIMINGS = {"build_s": 0.0, "simulation_s": 0.0, "jacobian_s": 0.0, "simulations": 0, "jacobians": 0}


def reset_timings() -> None:
    """Zero the evaluation timers read by `timings`."""
    for k in _TIMINGS:
        _TIMINGS[k] = type(_TIMINGS[k])(0)


def timings() -> dict[str, float]:
    """Wall time spent building graphs, simulating and in Jacobians since `reset_timings`.

    Returns
    -------
    dict
        ``build_s`` (building or loading the residual and Jacobian graphs,
        compiling on a cache miss), ``simulation_s`` and ``jacobian_s`` [s]
        (evaluations), and the call counts ``simulations``, ``jacobians``.
    """
    return dict(_TIMINGS)


def _timed_graph(factory, key: tuple):
    """``factory(*key)``, counting the time of a first (uncached) build as build time."""
    t0 = time.perf_counter()
    fn = factory(*key)
    _TIMINGS["build_s"] += time.perf_counter() - t0
    return fn


def _inputs(n_samples: int, n_free: int, n_channels: int, n_states: int) -> list:
    # The initial state is an input (evaluated with zeros: a strip at rest), not a zero constant
    # in the graph: CasADi propagates the sparsity of a constant-zero argument through the whole
    # record when the graph is built, 0.33 s of CPU for 3000 samples in every fresh process
    # (each Dask worker), against nothing for a symbolic input.
    return [ca.MX.sym("z", n_free), ca.MX.sym("p_fixed", len(PARAM_NAMES)), ca.MX.sym("u", 1, n_samples),
            ca.MX.sym("g", 5), ca.MX.sym("dt"), ca.MX.sym("y_data", n_channels * n_samples),
            ca.MX.sym("w", n_channels * n_samples), ca.MX.sym("x0", n_states)]


def _full_parameters(z, p_fixed, free_idx, log_mask, size: int = len(PARAM_NAMES)):
    """The first ``size`` entries of the fitted vector (`ALL_PARAM_NAMES` order) with the free ones from ``z``."""
    entries = [p_fixed[i] for i in range(size)]
    for k, i in enumerate(free_idx):
        if i < size:  # gamma_s (index 13) is no input of the actuation model
            entries[i] = ca.exp(z[k]) if log_mask[k] else z[k]
    return ca.vertcat(*entries)


_IN_NAMES = ["z", "p_fixed", "u", "g", "dt", "y_data", "w", "x0"]


@lru_cache(maxsize=None)
def residual_function(n_segments: int, n_samples: int, channels: tuple[str, ...], free_idx: tuple[int, ...],
                      log_mask: tuple[bool, ...], laser_at_tip: bool = False, substeps: int = 1) -> ca.Function:
    """Cached CasADi residual ``(z, p_fixed, u, g, dt, y_data, w, x0) -> (r, y_model)``.

    Parameters
    ----------
    n_segments : int
        Number of model segments.
    n_samples : int
        Record length N.
    channels : tuple of str
        Measured channels (keys of `CHANNEL_ROWS`), in stacking order.
    free_idx : tuple of int
        Indices (in ``PARAM_NAMES``) of the free parameters, in ``z`` order.
    log_mask : tuple of bool
        Per free parameter: internal coordinate is the logarithm.
    laser_at_tip : bool, optional
        The record's laser point is the tip (smaller graph); False is right
        for any laser position.
    substeps : int, optional
        Model integration steps per sample (`ipmc_opt.IPMCModel`).

    Returns
    -------
    casadi.Function
        ``r = w * (y_model - y_data)`` (channel-major, length
        ``len(channels) N``) and the unweighted model outputs; ``x0`` is
        the initial state (`ipmc_opt.IPMCModel.n_states` values, zeros for
        a strip at rest).
    """
    model = _model(n_segments, substeps)
    z, p_fixed, u, g, dt, y_data, w, x0 = args = _inputs(n_samples, len(free_idx), len(channels), model.n_states)
    p = _full_parameters(z, p_fixed, free_idx, log_mask)
    y, _ = model.simulator(n_samples, laser_at_tip=laser_at_tip)(u, p, g, dt, x0)
    # Channel-major stacking: all samples of the first channel, then the next.
    y_sel = ca.vertcat(*[y[CHANNEL_ROWS[c], :].T for c in channels])
    return ca.Function("ipmc_fit_residual", args, [w * (y_sel - y_data), y_sel], _IN_NAMES, ["r", "y_model"])


@lru_cache(maxsize=None)
def jacobian_function(n_segments: int, n_samples: int, channels: tuple[str, ...], free_idx: tuple[int, ...],
                      log_mask: tuple[bool, ...], laser_at_tip: bool = False, substeps: int = 1) -> ca.Function:
    """Cached CasADi ``(z, p_fixed, u, g, dt, y_data, w, x0) -> (r, dr/dz)``, exact.

    The parameter sensitivities come from the model's forward-sensitivity
    simulator (propagated with the state in one pass), then the chain rule to
    the internal coordinates (``dp/dz = p`` for log-scaled parameters) and the
    weights. Same arguments as `residual_function`.
    """
    model = _model(n_segments, substeps)
    nw = len(PARAM_NAMES)
    z, p_fixed, u, g, dt, y_data, w, x0 = args = _inputs(n_samples, len(free_idx), len(channels), model.n_states)
    p = _full_parameters(z, p_fixed, free_idx, log_mask)
    # Always the sensitivities of every fittable channel: one compiled step per (segments,
    # sub-steps, laser) serves all experiments, whatever they measured (the extra rows cost
    # little next to building and compiling one more graph).
    sens = model.sensitivity_function(n_samples, "p", _SENS_OUTPUTS, laser_at_tip=laser_at_tip)
    y, dy = sens(u, p, g, dt, x0)
    rows = [_SENS_OUTPUTS.index(_OUTPUT_NAME[c]) for c in channels]
    chain = ca.vertcat(*[p[i] if log_mask[k] and i < nw else 1 for k, i in enumerate(free_idx)]) if free_idx else ca.DM.zeros(0, 1)
    y_sel = ca.vertcat(*[y[i, :].T for i in rows])
    blocks = []
    for i in rows:
        d = dy[i * nw:(i + 1) * nw, :].T  # N x 13
        # a free gamma_s (index 13) does not act on actuation records: a structurally zero column
        blocks.append(ca.horzcat(*[d[:, j] if j < nw else ca.MX(n_samples, 1) for j in free_idx]) if free_idx
                      else ca.MX(n_samples, 0))
    J = ca.vertcat(*blocks)
    if free_idx:
        # Row and column scaling elementwise (no m x m diagonal matrix).
        J = ca.repmat(w, 1, len(free_idx)) * J * ca.repmat(chain.T, J.size1(), 1)
    return ca.Function("ipmc_fit_jacobian", args, [w * (y_sel - y_data), J], _IN_NAMES, ["r", "J"])


_SENSE_IN_NAMES = _IN_NAMES[:7] + ["R_L"]  # no x0: a sensing record starts from its own rest state
_ALPHA = PARAM_NAMES.index("alpha_0")
_GAMMA_S = ALL_PARAM_NAMES.index("gamma_s")


def _sensing_graph(n_segments: int, n_samples: int, channels: tuple[str, ...], free_idx: tuple[int, ...],
                   log_mask: tuple[bool, ...], open_circuit: bool, tied: bool, substeps: int):
    """Symbolic inputs, weighted residual and selected outputs of one sensing record."""
    model = _model(n_segments, substeps)
    z = ca.MX.sym("z", len(free_idx))
    p_fixed = ca.MX.sym("p_fixed", len(ALL_PARAM_NAMES))
    u = ca.MX.sym("u", 3, n_samples)  # drive (held), imposed displacement at t_k and at t_k+1
    g, dt = ca.MX.sym("g", 5), ca.MX.sym("dt")
    y_data = ca.MX.sym("y_data", len(channels) * n_samples)
    w = ca.MX.sym("w", len(channels) * n_samples)
    R_L = ca.MX.sym("R_L")
    p = _full_parameters(z, p_fixed, free_idx, log_mask, size=len(ALL_PARAM_NAMES))
    gamma_s = p[_ALPHA] if tied else p[_GAMMA_S]  # tied: the reciprocal value, derivative through alpha_0
    sim = sensing_simulator(n_segments, model.newton_iterations, n_samples, "displacement", open_circuit, substeps,
                            jit=model.jit)
    y = sim(u, p[:len(PARAM_NAMES)], g, ca.vertcat(gamma_s, 0.0 if open_circuit else R_L), dt)
    y_sel = ca.vertcat(*[y[SENSING_CHANNEL_ROWS[c], :].T for c in channels])
    return [z, p_fixed, u, g, dt, y_data, w, R_L], w * (y_sel - y_data), y_sel


@lru_cache(maxsize=None)
def sensing_residual_function(n_segments: int, n_samples: int, channels: tuple[str, ...], free_idx: tuple[int, ...],
                              log_mask: tuple[bool, ...], open_circuit: bool = False, tied: bool = True,
                              substeps: int = 1) -> ca.Function:
    """Cached CasADi residual of a sensing record ``(z, p_fixed, u, g, dt, y_data, w, R_L) -> (r, y_model)``.

    Parameters
    ----------
    n_segments, n_samples : int
        Model segments and record length N.
    channels : tuple of str
        Measured channels (keys of `SENSING_CHANNEL_ROWS`), in stacking order.
    free_idx : tuple of int
        Indices (in ``ALL_PARAM_NAMES``: the 13, then gamma_s) of the free parameters.
    log_mask : tuple of bool
        Per free parameter: internal coordinate is the logarithm.
    open_circuit : bool
        The record's terminals are open (``R_L`` unused).
    tied : bool
        gamma_s follows alpha_0 (else entry 13 of ``p_fixed``, or its free coordinate).
    substeps : int
        Integration steps per sample.

    Returns
    -------
    casadi.Function
        ``p_fixed`` has the 14 entries of ``ALL_PARAM_NAMES``; ``u`` is ``3 x N``
        (drive, imposed displacement now and at the next sample).
    """
    args, r, y_sel = _sensing_graph(n_segments, n_samples, channels, free_idx, log_mask, open_circuit, tied, substeps)
    return ca.Function("ipmc_fit_sense_residual", args, [r, y_sel], _SENSE_IN_NAMES, ["r", "y_model"])


@lru_cache(maxsize=None)
def sensing_jacobian_function(n_segments: int, n_samples: int, channels: tuple[str, ...], free_idx: tuple[int, ...],
                              log_mask: tuple[bool, ...], open_circuit: bool = False, tied: bool = True,
                              substeps: int = 1) -> ca.Function:
    """Cached ``(z, p_fixed, u, g, dt, y_data, w, R_L) -> (r, dr/dz)`` of a sensing record, exact.

    The derivative is CasADi's forward mode through the record's ``mapaccum``
    of the sensing step (one direction per free parameter, never an m x m
    matrix). Same arguments as `sensing_residual_function`.
    """
    args, r, _ = _sensing_graph(n_segments, n_samples, channels, free_idx, log_mask, open_circuit, tied, substeps)
    J = ca.jacobian(r, args[0]) if free_idx else ca.MX(r.size1(), 0)
    return ca.Function("ipmc_fit_sense_jacobian", args, [r, J], _SENSE_IN_NAMES, ["r", "J"])


# ---------------------------------------------------------------------------------
# The stacked problem
# ---------------------------------------------------------------------------------
@dataclass
class _Block:
    """Numeric inputs of one experiment's residual."""

    source: str
    channels: tuple[str, ...]
    laser_at_tip: bool
    n_samples: int
    u: np.ndarray
    g: np.ndarray
    dt: float
    y_data: np.ndarray
    w: np.ndarray
    sigma: dict[str, float]
    substeps: int = 1
    #: "actuation", or "sensing" (then ``u`` is 3 x N and ``R_L`` the load; inf: open)
    kind: str = "actuation"
    R_L: float = 0.0


@dataclass
class ResidualProblem:
    """Stacked weighted residual of several experiments for one parameter set.

    Parameters
    ----------
    experiments : sequence of Experiment
        Measured records (``identification.data.Experiment``: ``geometry``,
        ``t``, ``voltage``, ``channels`` keyed ``current_A`` /
        ``displacement_m`` / ``force_N``, ``source``) and sensing records
        (``identification.sensing.SensingRecord``, ``kind == "sensing"``:
        channels ``current_A`` / ``terminal_voltage_V`` / ``reaction_force_N``).
    params : Parameters
        Full parameter set: values of the fixed parameters, and the start.
    free_names : sequence of str
        Parameters to fit (any order; canonical order is used).
    n_segments : int, optional
        Model segments (default 10).
    sigma : mapping or sequence of mappings, optional
        Noise standard deviation per channel name (SI), overriding the
        estimate from the data: one mapping ``{channel: sigma}`` for every
        experiment, or one mapping per experiment (None entries: estimate).
    threads : int, optional
        Experiments evaluated side by side (default: the number of cores;
        1 evaluates them one after the other). Same results either way.

    Attributes
    ----------
    coordinates : InternalCoordinates
        The free parameters and their scaling.
    blocks : list
        Per-experiment numeric inputs (data, weights, geometry).
    n_data : int
        Total number of residuals.
    """

    experiments: Sequence
    params: Parameters
    free_names: Sequence[str]
    n_segments: int = 10
    sigma: Mapping | None = None
    threads: int | None = None
    coordinates: InternalCoordinates = field(init=False)
    blocks: list = field(init=False)
    n_data: int = field(init=False)

    def __post_init__(self) -> None:
        if not isinstance(self.params, Parameters):
            raise InputError(f"params must be an ipmc_opt.Parameters; got {type(self.params).__name__}")
        if self.threads is not None and (not isinstance(self.threads, (int, np.integer)) or self.threads < 1):
            raise InputError(f"threads = {self.threads!r} must be an integer >= 1 (or None: one per core)")
        unknown = [n for n in self.free_names if n not in ALL_PARAM_NAMES]
        if unknown:
            raise InputError(f"unknown parameter {', '.join(map(repr, unknown))} in free names; known: {', '.join(ALL_PARAM_NAMES)}")
        if len(self.experiments) == 0:
            raise InputError("no experiments given; at least one measured record is needed")
        names = tuple(n for n in ALL_PARAM_NAMES if n in set(self.free_names))
        # gamma_s follows alpha_0 in the sensing graphs unless it is set or fitted on its own
        self.gamma_tied = self.params.tied("gamma_s") and "gamma_s" not in names
        self.coordinates = InternalCoordinates.for_names(names, self.params)
        if self.sigma is not None and not isinstance(self.sigma, Mapping) and len(self.sigma) != len(self.experiments):
            raise InputError(f"sigma has {len(self.sigma)} entries for {len(self.experiments)} experiments; give one mapping per experiment")
        self.blocks = [self._block(i, e) for i, e in enumerate(self.experiments)]
        self.n_data = int(sum(b.y_data.size for b in self.blocks))
        # A parameter at a zero lower bound has no logarithm: start just inside.
        for n, lg in zip(self.coordinates.names, self.coordinates.log):
            if lg and not self.params[n] > 0:
                raise InputError(f"parameter {n} = {self.params[n]!r} starts at zero but is fitted on a log scale; "
                                 f"give a positive start value (--start/--fix) or fix it")

    # ---- construction -----------------------------------------------------------
    def _sigma_for(self, index: int, channel: str, y: np.ndarray) -> float:
        given = None
        if self.sigma is not None:
            spec = self.sigma if isinstance(self.sigma, Mapping) else self.sigma[index]
            if spec is not None:
                known = list(CHANNEL_ROWS) + [c for c in SENSING_CHANNEL_ROWS if c not in CHANNEL_ROWS]
                unknown = [c for c in spec if c not in known]
                if unknown:
                    raise InputError(f"noise sigma given for unknown channel {unknown[0]!r}; known: {', '.join(known)}")
                given = spec.get(channel)
        if given is None:
            try:
                return estimate_noise_sigma(y)
            except InputError as exc:
                raise InputError(f"{self.experiments[index].source or 'experiment'}: channel {channel}: {exc}") from None
        s = float(given)
        if not (np.isfinite(s) and s > 0):
            raise InputError(f"noise sigma for {channel} = {given!r} must be finite and > 0 (in {CHANNEL_UNITS.get(channel, 'SI')})")
        return s

    def _sensing_block(self, index: int, rec) -> _Block:
        """Block of a sensing record: imposed displacement (linear between samples), its measured channels."""
        source = str(getattr(rec, "source", "") or "sensing record")
        chans = tuple(c for c in SENSING_CHANNEL_ROWS if c in rec.channels)
        extra = [c for c in rec.channels if c not in SENSING_CHANNEL_ROWS]
        if extra:
            raise InputError(f"{source}: channel {extra[0]!r} cannot be fitted in a sensing record; known channels "
                             f"are {', '.join(SENSING_CHANNEL_ROWS)}")
        if not chans:
            raise InputError(f"{source}: no measured output ({', '.join(SENSING_CHANNEL_ROWS)}) to fit")
        drive = getattr(rec, "drive", None)
        t, u, dt = ipmc_opt.model.check_time_and_input(rec.t, np.zeros_like(rec.t) if drive is None else drive)
        d = np.asarray(rec.displacement, dtype=float).ravel()
        y_data, w, sig = self._weighted_data(index, source, chans, rec.channels, t.size)
        g = rec.geometry
        substeps = _model(int(self.n_segments)).suggested_substeps(dt, self.params, g)
        return _Block(source=source, channels=chans, laser_at_tip=False, n_samples=t.size,
                      u=np.vstack([u, d, np.append(d[1:], d[-1])]), g=g.vector(), dt=dt, y_data=y_data, w=w,
                      sigma=sig, substeps=substeps, kind="sensing", R_L=float(rec.load_ohm))

    def _weighted_data(self, index: int, source: str, chans: tuple[str, ...], channels: Mapping, N: int):
        """Stacked data (channel-major), weights 1 / sigma and the sigma of each channel of one record."""
        ys, ws, sig = [], [], {}
        for c in chans:
            y = np.asarray(channels[c], dtype=float).ravel()
            if y.size != N:
                raise InputError(f"{source}: channel {c} has {y.size} samples but time has {N}")
            sig[c] = self._sigma_for(index, c, y)
            ys.append(y)
            ws.append(np.full(N, 1.0 / sig[c]))
        return np.concatenate(ys), np.concatenate(ws), sig

    def _block(self, index: int, exp) -> _Block:
        if getattr(exp, "kind", "actuation") == "sensing":
            return self._sensing_block(index, exp)
        source = str(getattr(exp, "source", "") or "experiment")
        chans = tuple(c for c in CHANNEL_ROWS if c in exp.channels)
        extra = [c for c in exp.channels if c not in CHANNEL_ROWS]
        if extra:
            raise InputError(f"{source}: channel {extra[0]!r} cannot be fitted; known channels are {', '.join(CHANNEL_ROWS)}")
        if not chans:
            raise InputError(f"{source}: no measured output (current_A, displacement_m or force_N) to fit")
        t, u, dt = ipmc_opt.model.check_time_and_input(exp.t, exp.voltage)
        N = t.size
        y_data, w, sig = self._weighted_data(index, source, chans, exp.channels, N)
        g = exp.geometry
        # Integration sub-steps per sample, chosen once from the start values: records
        # sampled coarsely against the strip's first mode would otherwise bias rho_m and zeta.
        substeps = _model(int(self.n_segments)).suggested_substeps(dt, self.params, g)
        return _Block(source=source, channels=chans, laser_at_tip=bool(g.laser_position == g.length), n_samples=N,
                      u=u[None, :], g=exp.geometry.vector(), dt=dt, y_data=y_data, w=w, sigma=sig,
                      substeps=substeps)

    # ---- keys and graphs ------------------------------------------------------------
    @property
    def free_idx(self) -> tuple[int, ...]:
        """Indices of the free parameters in ``ALL_PARAM_NAMES`` (the 13 of ``PARAM_NAMES``, then gamma_s)."""
        return tuple(ALL_PARAM_NAMES.index(n) for n in self.coordinates.names)

    @property
    def has_sensing(self) -> bool:
        """True when some experiment is a sensing record."""
        return any(b.kind == "sensing" for b in self.blocks)

    def _key(self, b: _Block) -> tuple:
        if b.kind == "sensing":
            return (int(self.n_segments), b.n_samples, b.channels, self.free_idx, self.coordinates.log,
                    bool(np.isinf(b.R_L)), bool(self.gamma_tied), b.substeps)
        return (int(self.n_segments), b.n_samples, b.channels, self.free_idx, self.coordinates.log, b.laser_at_tip, b.substeps)

    def _graph(self, b: _Block, jacobian: bool) -> ca.Function:
        if b.kind == "sensing":
            factory = sensing_jacobian_function if jacobian else sensing_residual_function
        else:
            factory = jacobian_function if jacobian else residual_function
        return _timed_graph(factory, self._key(b))

    def _fixed_vector(self) -> np.ndarray:
        """Fixed values of the fitted vector, ``ALL_PARAM_NAMES`` order (the 13, then gamma_s)."""
        return np.append(self.params.vector(), self.params["gamma_s"])

    def _args(self, b: _Block, z: np.ndarray, p_fixed: np.ndarray) -> list:
        if b.kind == "sensing":
            return [z, p_fixed, b.u, b.g, b.dt, b.y_data, b.w, 0.0 if np.isinf(b.R_L) else b.R_L]
        return [z, p_fixed[:len(PARAM_NAMES)], b.u, b.g, b.dt, b.y_data, b.w, self._rest_state()]

    def _rest_state(self) -> np.ndarray:
        """Initial state of every actuation record: the strip at rest (``x0`` input of the graphs)."""
        return np.zeros(_model(int(self.n_segments)).n_states)

    def x0(self) -> np.ndarray:
        """Start in internal coordinates (from ``params``)."""
        return self.coordinates.to_internal([self.params[n] for n in self.coordinates.names])

    def bounds(self, factor: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Internal bounds (see `InternalCoordinates.bounds`)."""
        return self.coordinates.bounds(self.params, factor)

    def parameters_at(self, z: np.ndarray) -> Parameters:
        """Full parameter set with the free values at internal point ``z``."""
        return self.params.with_vector(self.coordinates.to_physical(z), self.coordinates.names)

    # ---- evaluation ---------------------------------------------------------------
    def residual(self, z: np.ndarray) -> np.ndarray:
        """Stacked weighted residual at internal point ``z`` (model simulation only)."""
        p_fixed = self._fixed_vector()
        z = np.asarray(z, dtype=float)
        fns = [self._graph(b, False) for b in self.blocks]
        t0 = time.perf_counter()
        out = [np.asarray(r[0]).ravel() for r in self._map(fns, z, p_fixed)]
        _TIMINGS["simulation_s"] += time.perf_counter() - t0
        _TIMINGS["simulations"] += 1
        return np.concatenate(out)

    def residual_and_jacobian(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Stacked weighted residual and its exact Jacobian w.r.t. the internal coordinates."""
        p_fixed = self._fixed_vector()
        z = np.asarray(z, dtype=float)
        fns = [self._graph(b, True) for b in self.blocks]
        t0 = time.perf_counter()
        rs, Js = [], []
        for r, J in self._map(fns, z, p_fixed):
            rs.append(np.asarray(r).ravel())
            Js.append(np.asarray(ca.densify(J)))
        out = np.concatenate(rs), np.vstack(Js)
        _TIMINGS["jacobian_s"] += time.perf_counter() - t0
        _TIMINGS["jacobians"] += 1
        return out

    __call__ = residual_and_jacobian

    def _map(self, fns: list, z: np.ndarray, p_fixed: np.ndarray) -> list:
        """``fns[i]`` evaluated on experiment i, the experiments side by side in threads.

        CasADi releases the GIL while a Function evaluates (measured: a Python
        thread keeps running during a call), and the experiments are
        independent, so on k cores up to k of them run at once; each call has
        its own work memory, so the results equal the serial ones bit for bit
        (tested). ``threads`` (default: the number of cores, at most the
        number of experiments; 1 = serial) sets the pool size.
        """
        calls = [(f, self._args(b, z, p_fixed)) for f, b in zip(fns, self.blocks)]
        workers = min(len(calls), self.threads if self.threads is not None else (os.cpu_count() or 1))
        if workers <= 1:
            return [f(*a) for f, a in calls]
        with ThreadPoolExecutor(max_workers=workers, thread_name_prefix="ipmc-residual") as pool:
            return list(pool.map(lambda fa: fa[0](*fa[1]), calls))

    def predictions(self, z: np.ndarray) -> list[dict[str, np.ndarray]]:
        """Model output per experiment and measured channel at internal point ``z`` [SI]."""
        p_fixed = self._fixed_vector()
        out = []
        for b in self.blocks:
            f = self._graph(b, False)
            y = np.asarray(f(*self._args(b, np.asarray(z, float), p_fixed))[1]).ravel()
            N = b.n_samples
            out.append({c: y[i * N:(i + 1) * N] for i, c in enumerate(b.channels)})
        return out

    def casadi_residual(self, jacobian: bool = False) -> tuple[ca.Function, list]:
        """The stacked residual as one CasADi Function ``(z, *data) -> r`` and the data values.

        For solvers that build their own derivatives (IPOPT with a
        Gauss-Newton Hessian); the data stay inputs of the graph.

        Parameters
        ----------
        jacobian : bool, optional
            Return ``(z, *data) -> (r, dr/dz)`` instead, from the records'
            exact sensitivity graphs (compiled like the LM's), with the same
            inputs and data values.

        Returns
        -------
        casadi.Function, list
            The function and the values of its data inputs (after ``z``).
        """
        z = ca.MX.sym("z", len(self.coordinates.names))
        p_fixed = ca.MX.sym("p_fixed", len(ALL_PARAM_NAMES))
        inputs, values, parts, jacs = [z, p_fixed], [None, self._fixed_vector()], [], []
        for i, b in enumerate(self.blocks):
            f = self._graph(b, jacobian)
            names = _SENSE_IN_NAMES if b.kind == "sensing" else _IN_NAMES
            syms = [ca.MX.sym(f"{nm}_{i}", f.size1_in(k), f.size2_in(k)) for k, nm in enumerate(names) if k >= 2]
            out = f(z, p_fixed if b.kind == "sensing" else p_fixed[:len(PARAM_NAMES)], *syms)
            parts.append(out[0])
            if jacobian:  # the residual graphs' second output is the model output, not wanted here
                jacs.append(out[1])
            inputs += syms
            values += self._args(b, None, self._fixed_vector())[2:]
        if jacobian:
            fun = ca.Function("ipmc_fit_stacked_jacobian", inputs, [ca.vertcat(*parts), ca.vertcat(*jacs)])
        else:
            fun = ca.Function("ipmc_fit_stacked_residual", inputs, [ca.vertcat(*parts)])
        return fun, values[1:]
