"""Identification from sensing records: the strip bent by a probe, its terminals measured.

A sensing record (``# mode: sensing``) holds an imposed displacement at the load
position and any of the short-circuit current, the terminal voltage through
``# load_ohm:`` and the reaction force. `fit_sensing` fits chosen parameters
(``gamma_s`` among them) to several records at once by bounded
Levenberg-Marquardt on log-parameters with the exact Jacobian of the sensing
simulator.

What sensing records determine (reference strip, imposed tip displacement):
the DC short-circuit charge per displacement is proportional to
``gamma_s * c_A`` and its settling time to ``r_c * H * c_A``, the open-circuit
voltage to ``gamma_s * r_p / (r_c + r_p)``, and the reaction force to ``E``
only. So with c_A from actuation records, sensing records fix gamma_s and
r_c; alone they cannot separate gamma_s from c_A (the identifiability report
of `SensingFit` names such combinations). alpha_0 does not enter them except
through a tiny back-action.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping, Sequence

import casadi as ca
import numpy as np

from ipmc_opt.api import renamed_keywords
from ipmc_opt.errors import InputError, parse_number
from ipmc_opt.geometry import Geometry
from ipmc_opt.model import IPMCModel, check_time_and_input
from ipmc_opt.parameters import PARAM_NAMES, Parameters
from ipmc_opt.sensing import SENSING_OUTPUTS, parse_load, sensing_simulator
from ipmc_opt.sensing_cli import read_sensing_table

from .data import SampledRecord
from .least_squares import covariance_from_jacobian, identifiability, levenberg_marquardt

__all__ = ["SENSING_CHANNELS", "FIT_NAMES", "SENSING_ONLY_COLUMNS", "SensingRecord", "read_sensing_record",
           "looks_like_sensing", "SensingFit", "fit_sensing", "simulate_record"]

#: Measured channels of a sensing record: column -> simulator output.
SENSING_CHANNELS = {"current_A": "current", "terminal_voltage_V": "voltage", "reaction_force_N": "force"}
#: Parameters a sensing fit may free: the 13 strip parameters and gamma_s.
FIT_NAMES = PARAM_NAMES + ("gamma_s",)
#: Column quantities only a sensing record has (a file with one of them but no ``# mode:`` line is refused).
SENSING_ONLY_COLUMNS = ("imposed_displacement", "imposed_force", "terminal_voltage", "reaction_force")


@dataclass
class SensingRecord(SampledRecord):
    """One sensing record (SI).

    Attributes
    ----------
    t, displacement : ndarray
        Uniform time grid [s] and imposed displacement at the load position [m].
    channels : dict
        Measured outputs: column name (`SENSING_CHANNELS`) -> samples.
    load_ohm : float
        Series resistance of the terminals [Ohm] (``inf``: open circuit).
    geometry : Geometry
        Strip geometry; ``force_position`` is the load position.
    source : str
        File name, for messages.
    drive : ndarray or None
        Source voltage behind the load [V] (``voltage_V``, self-sensing); None: 0.
    metadata : dict
        Remaining ``# key: value`` lines (``sample``, ``comments``...).
    kind : str
        ``"sensing"``: how `identification.residuals.ResidualProblem` tells it
        from an actuation `identification.data.Experiment`.
    """

    t: np.ndarray
    displacement: np.ndarray
    channels: dict
    load_ohm: float
    geometry: Geometry
    source: str = ""
    drive: np.ndarray | None = None
    metadata: dict = field(default_factory=dict)
    kind: str = "sensing"

    @property
    def name(self) -> str:
        """Base name of the source file (or "sensing record")."""
        return Path(self.source).name if self.source else "sensing record"

    @property
    def voltage(self) -> np.ndarray:
        """Drive voltage [V] (zeros in pure sensing), as an actuation record's ``voltage``."""
        return np.zeros_like(self.t) if self.drive is None else self.drive


def read_sensing_record(path: str | Path) -> SensingRecord:
    """Read a sensing record (``# mode: sensing``, ``# load_ohm:``, ``# load_position_m:``).

    Parameters
    ----------
    path : str or Path
        The CSV file.

    Returns
    -------
    SensingRecord

    Raises
    ------
    ipmc_opt.InputError
        No or another ``mode``, missing geometry, unknown or missing columns,
        rows of the wrong length, non-numbers: naming the file and line.
    """
    path = Path(path)
    meta, header_line, cols = read_sensing_table(path, strict=True)
    try:
        load = parse_load(meta.get("load_ohm", "short").replace("inf", "open"))
    except InputError as exc:
        raise InputError(f"{path}: '# load_ohm: {meta.get('load_ohm')}': {exc}") from None
    geo = {k: parse_number(meta[k], k, str(path)) for k in ("length_m", "width_m", "thickness_m") if k in meta}
    if "load_position_m" in meta:
        geo["force_position_m"] = parse_number(meta["load_position_m"], "load_position_m", str(path))
    try:
        geometry = Geometry.from_dict(geo)
    except InputError as exc:
        raise InputError(f"{path}: {exc}") from None
    if "imposed_force_N" in cols:
        raise InputError(f"{path}, line {header_line}: records with imposed_force are not fitted yet; "
                         "give imposed_displacement_m")
    for column in ("time_s", "imposed_displacement_m"):
        if column not in cols:
            raise InputError(f"{path}, line {header_line}: missing column {column!r}")
    outputs = [c for c in SENSING_CHANNELS if c in cols]
    if not outputs:
        raise InputError(f"{path}, line {header_line}: no measured output; give current_A, terminal_voltage_V or "
                         "reaction_force_N")
    if math.isinf(load) and "current_A" in outputs:
        raise InputError(f"{path}: an open-circuit record (load_ohm: inf) cannot have a current_A column")
    drive = cols.get("voltage_V")
    if drive is not None and math.isinf(load):
        raise InputError(f"{path}: a drive voltage (voltage_V) needs a closed circuit; an open-circuit record "
                         "(load_ohm: inf) cannot have one")
    try:
        t, _, _ = check_time_and_input(cols["time_s"], np.zeros_like(cols["time_s"]) if drive is None else drive)
    except InputError as exc:
        raise InputError(f"{path}: {exc}") from None
    for c in outputs + ["imposed_displacement_m"]:
        bad = np.flatnonzero(~np.isfinite(cols[c]))
        if bad.size:
            raise InputError(f"{path}: {c}[{bad[0]}] is not finite")
    skip = {"mode", "load_ohm", "load_position_m", "length_m", "width_m", "thickness_m"}
    return SensingRecord(t=t, displacement=cols["imposed_displacement_m"], channels={c: cols[c] for c in outputs},
                         load_ohm=load, geometry=geometry, source=str(path), drive=drive,
                         metadata={k: v for k, v in meta.items() if k not in skip})


def looks_like_sensing(header: list[str]) -> bool:
    """True when a CSV header has a column only sensing records have (``imposed_displacement_m``...).

    Parameters
    ----------
    header : list of str
        Column names of the header row.

    Returns
    -------
    bool
    """
    return any(h.strip().lower().rpartition("_")[0] in SENSING_ONLY_COLUMNS for h in header)


@dataclass
class SensingFit:
    """Result of `fit_sensing`.

    Attributes
    ----------
    values, stderr : dict
        Fitted value and standard error of every free parameter [SI].
    status : str
        Status of the least-squares solve ("converged" or another).
    cost : float
        Half the weighted sum of squared residuals at the solution.
    unidentifiable : list
        Parameter combinations the records barely determine (see
        `identification.least_squares.identifiability`), as text.
    condition_number : float
        Of the column-scaled Jacobian.
    params : Parameters
        The full 13-parameter set with the fitted values.
    gamma_s : float
        Sensing coupling [V] (fitted or fixed).
    """

    values: dict
    stderr: dict
    status: str
    cost: float
    unidentifiable: list = field(default_factory=list)
    condition_number: float = float("nan")
    params: Parameters | None = None
    gamma_s: float = float("nan")


def _record_function(record: SensingRecord, n: int) -> tuple[ca.Function, list[str]]:
    open_circuit = math.isinf(record.load_ohm)
    sim = sensing_simulator(n, 2, record.t.size, "displacement", open_circuit)
    d = record.displacement
    U = np.vstack([np.zeros_like(d), d, np.append(d[1:], d[-1])])
    dt = float((record.t[-1] - record.t[0]) / (record.t.size - 1))
    w = ca.MX.sym("w", len(FIT_NAMES))
    Y = sim(U, w[:13], record.geometry.vector(), ca.vertcat(w[13], 0.0 if open_circuit else record.load_ohm), dt)
    chans = list(record.channels)
    rows = ca.vertcat(*[Y[SENSING_OUTPUTS.index(SENSING_CHANNELS[c]), :].T for c in chans])
    return ca.Function("sense_fit", [w], [rows, ca.jacobian(rows, w)]), chans


@renamed_keywords(max_iterations="max_iter")
def fit_sensing(records: Sequence[SensingRecord], params: Parameters | None = None,
                free: Sequence[str] = ("gamma_s", "r_c"), gamma_s: float | None = None,
                sigma: Mapping[str, float] | None = None, n_segments: int = 10,
                max_iter: int = 50) -> SensingFit:
    """Fit ``free`` parameters to sensing records (one parameter set for all of them).

    Parameters
    ----------
    records : sequence of SensingRecord
        The records (e.g. from `read_sensing_record`).
    params : Parameters, optional
        Start and fixed values (default: the reference strip).
    free : sequence of str
        Names in `FIT_NAMES` to fit (default gamma_s and r_c).
    gamma_s : float, optional
        Start (or fixed value) of gamma_s [V]; default alpha_0.
    sigma : mapping, optional
        Noise RMS per channel column [SI]; default 1e-3 of each channel's peak
        over all records.
    n_segments : int
        Segments of the fitted model (default 10).
    max_iter : int
        Largest number of Gauss-Newton linearisations.

    Returns
    -------
    SensingFit
    """
    if not records:
        raise InputError("fit_sensing needs at least one sensing record")
    params = params or Parameters.reference()
    free = list(free)
    bad = [f for f in free if f not in FIT_NAMES]
    if bad or not free:
        raise InputError(f"free = {free!r}; choose from {', '.join(FIT_NAMES)}")
    w0 = np.append(params.vector(), params["alpha_0"] if gamma_s is None else float(gamma_s))
    idx = [FIT_NAMES.index(f) for f in free]
    if np.any(w0[idx] <= 0):
        raise InputError("free parameters must start > 0 (they are fitted in log coordinates)")
    funcs = [_record_function(r, n_segments) for r in records]
    peaks: dict[str, float] = {}
    for r in records:
        for c, y in r.channels.items():
            peaks[c] = max(peaks.get(c, 0.0), float(np.max(np.abs(y))))
    weights = {c: 1.0 / (sigma[c] if sigma and c in sigma else 1e-3 * max(peaks[c], 1e-300)) for c in peaks}
    data = [np.concatenate([r.channels[c] for c in chans]) for r, (_, chans) in zip(records, funcs)]
    scales = [np.concatenate([np.full(r.t.size, weights[c]) for c in chans]) for r, (_, chans) in zip(records, funcs)]

    def residual_and_jacobian(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        w = w0.copy()
        w[idx] = np.exp(z)
        res, jac = [], []
        for (f, _), y, s in zip(funcs, data, scales):
            yh, J = f(w)
            res.append(s * (np.asarray(yh).ravel() - y))
            jac.append(s[:, None] * np.asarray(J)[:, idx] * w[idx][None, :])
        return np.concatenate(res), np.vstack(jac)

    sol = levenberg_marquardt(residual_and_jacobian, np.log(w0[idx]), max_iter=max_iter)
    w = w0.copy()
    w[idx] = np.exp(sol.x)
    m = sum(d.size for d in data)
    cov = covariance_from_jacobian(sol.jacobian, sol.cost, n_data=m)
    stderr = {name: float(w[i] * math.sqrt(max(cov[k, k], 0.0))) for k, (name, i) in enumerate(zip(free, idx))}
    ident = identifiability(sol.jacobian, free)
    fitted = params.replace(**{name: float(w[i]) for name, i in zip(free, idx) if name != "gamma_s"})
    return SensingFit(values={name: float(w[i]) for name, i in zip(free, idx)}, stderr=stderr,
                      status=str(sol.status), cost=float(sol.cost),
                      unidentifiable=[str(c) for c in ident.combinations],
                      condition_number=float(ident.condition_number), params=fitted, gamma_s=float(w[13]))


def simulate_record(record: SensingRecord, params: Parameters, gamma_s: float, n_segments: int = 10) -> dict:
    """Simulated channels of ``record`` for a parameter set (column name -> samples).

    Parameters
    ----------
    record : SensingRecord
        Supplies time, displacement, load and geometry.
    params : Parameters
        Strip parameters.
    gamma_s : float
        Sensing coupling [V].
    n_segments : int
        Segments.

    Returns
    -------
    dict
    """
    res = IPMCModel(record.geometry, n_segments=n_segments).simulate_sensing(
        record.t, displacement=record.displacement, load=record.load_ohm, params=params, gamma_s=gamma_s)
    return {c: getattr(res, SENSING_CHANNELS[c]) for c in record.channels}
