"""``ipmc simulate sense``: bend the strip with a probe and write what its terminals deliver.

Output: a sensing record in the measured-data CSV layout (``# mode: sensing``,
``# load_ohm:``, ``# load_position_m:``; columns ``time_s``,
``imposed_displacement_m``, ``current_A``, ``terminal_voltage_V``,
``reaction_force_N``), labelled ``simulated``.
"""

from __future__ import annotations

import argparse
import math
import sys
import warnings
from pathlib import Path

import numpy as np

from .errors import (MAX_SEGMENTS, InputError, as_real_array, check_finite_result, check_integer,
                     parse_number)
from .fileio import (CSV_SUFFIXES, FIGURE, OutputPlan, csv_header_and_rows, csv_table_text, parse_column,
                     write_text_atomic)
from .geometry import Geometry
from .model import IPMCModel
from .sensing import SensingResult, parse_load

__all__ = ["DISPLACEMENT_WAVEFORMS", "DEFAULT_AMPLITUDE", "add_arguments", "SENSING_COLUMNS",
           "read_sensing_table", "read_displacement_csv", "read_metadata", "write_sensing_csv", "plot_sensing",
           "run"]

#: Imposed-displacement waveforms of ``ipmc simulate sense``.
DISPLACEMENT_WAVEFORMS = ("sine", "step", "csv")
#: Amplitude when --amplitude is not given for 'sense' [m].
DEFAULT_AMPLITUDE = 0.5e-3


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Add the options of the ``sense`` waveform to the ``simulate`` parser."""
    p.add_argument("--displacement", choices=DISPLACEMENT_WAVEFORMS, default="sine",
                   help="for 'sense': imposed displacement at --force-position (default sine; --amplitude in metres, "
                        f"default {DEFAULT_AMPLITUDE:g}; 'csv' reads time_s and imposed_displacement_m from --input)")
    p.add_argument("--load", default="short", metavar="short|open|OHMS",
                   help="for 'sense': terminals shorted (current), open (voltage) or through OHMS (default short)")


#: Columns of a sensing record: name before the unit -> (quantity of the unit, canonical SI name).
SENSING_COLUMNS = {"time": ("time", "time_s"), "imposed_displacement": ("displacement", "imposed_displacement_m"),
                   "imposed_force": ("force", "imposed_force_N"), "current": ("current", "current_A"),
                   "terminal_voltage": ("voltage", "terminal_voltage_V"),
                   "reaction_force": ("force", "reaction_force_N"), "voltage": ("voltage", "voltage_V")}


def read_sensing_table(path: str | Path, strict: bool = False) -> tuple[dict[str, str], int, dict[str, np.ndarray]]:
    """Read a sensing record (``# mode: sensing`` required) into SI columns.

    Parameters
    ----------
    path : str or Path
        The file (measured-data layout: ``#`` comment lines, one header row).
    strict : bool
        Refuse columns a sensing record does not have (default: ignore them).

    Returns
    -------
    (metadata, header_line, columns) : tuple
        ``# key: value`` metadata, the header's line number, and canonical
        column name (`SENSING_COLUMNS`) -> samples [SI].
    """
    path = Path(path)
    header_line, names, body = csv_header_and_rows(path)
    meta = read_metadata(path)
    mode = meta.get("mode")
    if mode is None:
        raise InputError(f"{path}: a sensing record needs a '# mode: sensing' line before the header")
    if mode != "sensing":
        raise InputError(f"{path}: '# mode: {mode}' is not a sensing record; expected '# mode: sensing'")
    cols: dict[str, tuple[int, float]] = {}
    for j, name in enumerate(names):
        base, _, unit = name.rpartition("_")
        key = base.lower() if base else name.lower()
        if key not in SENSING_COLUMNS:
            if strict:
                raise InputError(f"{path}, line {header_line}: unknown column {name!r} in a sensing record; allowed "
                                 f"{', '.join(c for _, c in SENSING_COLUMNS.values())}")
            continue
        quantity, canon = SENSING_COLUMNS[key]
        try:  # the unit, checked by the shared column parser
            factor = parse_column(f"{quantity}_{unit}")[2]
        except InputError as exc:
            raise InputError(f"{path}, line {header_line}: {exc}") from None
        cols[canon] = (j, factor)
    values: dict[str, list[float]] = {k: [] for k in cols}
    for line_no, ln in body[1:]:
        cells = ln.split(",")
        if len(cells) != len(names):
            raise InputError(f"{path}, line {line_no}: {len(cells)} values for {len(names)} columns")
        for key, (j, factor) in cols.items():
            values[key].append(parse_number(cells[j], names[j], f"{path}, line {line_no}") * factor)
    if len(body) < 3:
        raise InputError(f"{path}: needs at least 2 samples, found {len(body) - 1}")
    return meta, header_line, {k: np.array(v) for k, v in values.items()}


def read_displacement_csv(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read ``time_*`` and ``imposed_displacement_*`` columns (other columns ignored) from a sensing record.

    Parameters
    ----------
    path : str or Path
        The file; it must say ``# mode: sensing``.

    Returns
    -------
    (t [s], displacement [m]) : tuple of ndarray
    """
    _, header_line, cols = read_sensing_table(path)
    for column in ("time_s", "imposed_displacement_m"):
        if column not in cols:
            raise InputError(f"{path}, line {header_line}: missing column {column!r}")
    return cols["time_s"], cols["imposed_displacement_m"]


def read_metadata(path: Path) -> dict[str, str]:
    """``# key: value`` lines before the header row of a CSV (keys lower case, values stripped).

    Parameters
    ----------
    path : Path
        The file.

    Returns
    -------
    dict
    """
    meta = {}
    for ln in path.read_text(encoding="utf-8").splitlines():
        if ln.strip() and not ln.lstrip().startswith("#"):
            break
        key, sep, value = ln.lstrip("# ").partition(":")
        if sep:
            meta[key.strip().lower()] = value.strip()
    return meta


def _load_text(R_L: float) -> str:
    return "inf" if math.isinf(R_L) else repr(float(R_L))


def write_sensing_csv(path: str | Path, result: SensingResult, geometry: Geometry) -> None:
    """Write a sensing simulation as a sensing record (atomically)."""
    columns = {"time_s": result.t, "imposed_displacement_m": result.displacement, "current_A": result.current,
               "terminal_voltage_V": result.voltage, "reaction_force_N": result.force}
    # what the terminals cannot deliver is not a measurement: no current when open, no voltage when shorted
    if math.isinf(result.load_ohm):
        del columns["current_A"]
    elif result.load_ohm == 0:
        del columns["terminal_voltage_V"]
    meta = [("mode", "sensing"), ("load_ohm", _load_text(result.load_ohm)),
            ("load_position_m", float(geometry.force_position)),
            ("sample", f"simulated by ipmc-opt (gamma_s = {result.gamma_s:g} V)")]
    meta += list(geometry.to_dict().items())
    write_text_atomic(path, csv_table_text(columns, meta))


def plot_sensing(path: str | Path, result: SensingResult) -> None:
    """Figure of imposed displacement, the electrical output and the reaction force against time."""
    from .cli import plot_rows

    electrical = ((1e6 * result.voltage, "terminal voltage [uV]") if math.isinf(result.load_ohm)
                  else (1e6 * result.current, "current [uA]"))
    plot_rows(path, result.t, [(1e3 * result.displacement, "displacement [mm]"), electrical,
                               (1e3 * result.force, "reaction force [mN]")], "IPMC strip as a sensor (ipmc-opt)")


def run(args: argparse.Namespace) -> int:
    """Handler of ``ipmc simulate sense``; returns the exit status."""
    from .cli import _parameters, input_record  # the actuation command's inputs and parameter options

    plan = OutputPlan(args.force)
    plan.add(args.out, "--out", CSV_SUFFIXES)
    plan.add(args.plot, "--plot", FIGURE)
    plan.check(inputs=[args.input, args.params])
    n_segments = check_integer("--n-segments", args.n_segments, 1, MAX_SEGMENTS)
    R_L = parse_load(args.load)
    gamma_s = None
    rest = []
    for item in args.set:  # gamma_s is the sensing coupling, not one of the 13 strip parameters
        name, sep, value = item.partition("=")
        if name == "gamma_s" and sep:
            gamma_s = parse_number(value, name, f"--set {item!r}")
        else:
            rest.append(item)
    args.set = rest
    t, d = input_record(args, args.displacement, read_displacement_csv, "--displacement csv",
                        "time_s and imposed_displacement_m", DEFAULT_AMPLITUDE)
    if args.displacement == "step" and args.delay == 0:
        print("warning: the step starts at t = 0, so the record starts loaded and the strip starts at its DC "
              "equilibrium (no transient); give --delay to see the response to the step", file=sys.stderr)
    d = as_real_array("imposed displacement", d)
    geometry = Geometry(args.length, args.width, args.thickness, args.laser_position, args.force_position)
    params = _parameters(args)
    model = IPMCModel(geometry, n_segments=n_segments)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", RuntimeWarning)
        result = model.simulate_sensing(t, displacement=d, load=R_L, params=params, gamma_s=gamma_s)
    for w in caught:
        print(f"warning: {w.message}", file=sys.stderr)
    check_finite_result("simulated sensing response", {"current": result.current, "voltage": result.voltage,
                                                       "force": result.force},
                        cause="the solver diverged for these parameters and this load; check the parameters")
    plan.write(args.out, lambda tmp: write_sensing_csv(tmp, result, geometry))
    if args.plot:
        plan.write(args.plot, lambda tmp: plot_sensing(tmp, result))
    plan.commit()
    output = (f"peak terminal voltage {1e6 * np.max(np.abs(result.voltage)):.3g} uV" if math.isinf(R_L) else
              f"peak current {1e6 * np.max(np.abs(result.current)):.3g} uA, "
              f"peak terminal voltage {1e6 * np.max(np.abs(result.voltage)):.3g} uV")
    print(f"sensed {t.size} samples ({t[-1] - t[0]:g} s, load {args.load}): {output}, "
          f"peak reaction force {1e3 * np.max(np.abs(result.force)):.3g} mN -> {args.out}")
    return 0
