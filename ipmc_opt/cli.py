"""``ipmc simulate``: drive the strip model with a waveform and write the response.

Output: a CSV in the measured-data layout of docs/data-formats.md (labelled
``simulated``), so the result can be fed straight back to ``ipmc identify``.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .errors import (LIMITS, MAX_DRIVE_VOLTAGE, MAX_SAMPLES, MAX_SEGMENTS, InputError, check_finite_result,
                     check_integer, check_positive, check_range, check_real, check_sampling, parse_number)
from .fileio import CSV_SUFFIXES, FIGURE, OutputPlan, csv_table_text, read_waveform_csv, write_text_atomic
from .geometry import Geometry
from .parameters import PARAM_NAMES, Parameters
from . import sensing_cli
from .units import human

__all__ = ["WAVEFORMS", "SAFE_VOLTAGE", "register", "waveform", "write_simulation_csv", "plot_simulation", "run"]

if TYPE_CHECKING:  # the model (CasADi) is imported by the handler, not by ``ipmc --help``
    from .model import SimulationResult

WAVEFORMS = ("step", "sine", "square", "csv", "sense")
#: Above this a real strip electrolyses and dries out (docs/model.md).
SAFE_VOLTAGE = 3.0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``simulate`` subcommand to the ``ipmc`` parser."""
    p = subparsers.add_parser(
        "simulate", help="simulate the strip for a voltage waveform",
        description="Simulate an IPMC strip driven by a step, sine, square wave or a CSV of voltages; "
                    "write time, voltage, current, displacement and blocked force as CSV.")
    p.add_argument("waveform", choices=WAVEFORMS, help="input waveform ('sense': the strip as a sensor, see --displacement)")
    p.add_argument("--amplitude", type=float, default=None,
                   help="amplitude [V] (step height for 'step'; default 1; for 'sense' in metres)")
    p.add_argument("--offset", type=float, default=0.0, help="offset added to the waveform [V] (default 0)")
    p.add_argument("--frequency", type=float, default=0.5, help="frequency of sine/square [Hz] (default 0.5)")
    p.add_argument("--duration", type=float, default=10.0, help="duration [s] (default 10)")
    p.add_argument("--rate", type=float, default=1000.0, help="sampling rate [Hz] (default 1000)")
    p.add_argument("--delay", type=float, default=0.0, help="time before the step or wave starts [s] (default 0)")
    p.add_argument("--input", metavar="FILE.csv", help="for 'csv': file with time_s and voltage_V columns")
    p.add_argument("--length", type=float, default=30e-3, help="free length [m] (default 0.030)")
    p.add_argument("--width", type=float, default=5e-3, help="width [m] (default 0.005)")
    p.add_argument("--thickness", type=float, default=0.2e-3, help="thickness [m] (default 0.0002)")
    p.add_argument("--laser-position", type=float, default=None, help="laser arclength [m] (default: the tip)")
    p.add_argument("--force-position", type=float, default=None, help="force contact arclength [m] (default: the tip)")
    p.add_argument("--params", metavar="FILE.json", help="parameter file (Parameters.to_json or an identify result)")
    p.add_argument("--set", metavar="NAME=VALUE", action="append", default=[], help="override one parameter [SI]")
    p.add_argument("--n-segments", type=int, default=20, help="segments n (default 20)")
    p.add_argument("--out", required=True, metavar="RESULT.csv", help="output CSV")
    p.add_argument("--plot", metavar="FIG.png", help="also write a figure of voltage, current and displacement")
    p.add_argument("--force", action="store_true", help="overwrite existing output files")
    p.add_argument("--allow-high-voltage", action="store_true", help=f"allow drives above +-{SAFE_VOLTAGE:g} V")
    sensing_cli.add_arguments(p)
    p.set_defaults(func=run)


def waveform(kind: str, amplitude: float, frequency: float, duration: float, rate: float,
             offset: float = 0.0, delay: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Uniform time grid [s] and voltage [V] of a step, sine or square wave.

    The square wave starts positive; both periodic waves start at ``delay``.
    """
    duration = check_positive("duration", duration, "s")
    low, high, unit = LIMITS["sampling_rate"]
    rate = check_range("rate", rate, low, high, unit=unit)
    amplitude = check_real("amplitude", amplitude, "V")
    offset = check_real("offset", offset, "V")
    delay = check_range("delay", delay, 0.0, duration, unit="s")
    n = int(round(duration * rate)) + 1
    if n < 2:
        raise InputError(f"duration {duration:g} s at rate {rate:g} Hz gives fewer than 2 samples")
    if n > MAX_SAMPLES:
        raise InputError(f"duration {duration:g} s at rate {rate:g} Hz gives {n} samples; at most {MAX_SAMPLES} "
                         "are supported (shorten --duration or lower --rate)")
    t = np.arange(n) / rate
    on = t >= delay
    if kind == "step":
        v = np.where(on, amplitude, 0.0)
    else:
        frequency = check_positive("frequency", frequency, "Hz")
        if frequency > rate / 2:  # above Nyquist the samples alias to another wave
            raise InputError(f"frequency = {frequency:g} Hz is above half the sampling rate ({rate / 2:g} Hz); "
                             "raise --rate or lower --frequency")
        phase = 2 * np.pi * frequency * (t - delay)
        if kind == "sine":
            v = np.where(on, amplitude * np.sin(phase), 0.0)
        elif kind == "square":
            # from the fractional phase, so each switching instant takes the new level exactly
            v = np.where(on, amplitude * np.where(np.mod(frequency * (t - delay), 1.0) < 0.5, 1.0, -1.0), 0.0)
        else:
            raise InputError(f"waveform {kind!r}; choose one of {', '.join(WAVEFORMS[:-1])}")
    return t, v + offset


def input_record(args: argparse.Namespace, kind: str, reader, what: str, columns: str,
                 default_amplitude: float) -> tuple[np.ndarray, np.ndarray]:
    """Time grid and input samples of ``ipmc simulate``: read by ``reader`` from --input, or a waveform.

    ``what`` and ``columns`` name the option and the columns in the message
    when --input is missing; ``default_amplitude`` applies when --amplitude
    is not given (its unit depends on the input: V or m).
    """
    if kind == "csv":
        if not args.input:
            raise InputError(f"{what} needs --input FILE.csv with {columns} columns")
        t, x = reader(args.input)
        check_sampling(float(t[-1] - t[0]) / (t.size - 1), t.size, where=args.input)
        return t, x
    amplitude = default_amplitude if args.amplitude is None else args.amplitude
    return waveform(kind, amplitude, args.frequency, args.duration, args.rate, args.offset, args.delay)


def _parameters(args: argparse.Namespace) -> Parameters:
    params = Parameters.from_json(args.params) if args.params else Parameters.reference()
    changes = {}
    for item in args.set:
        name, sep, value = item.partition("=")
        if not sep or name not in PARAM_NAMES:
            raise InputError(f"--set {item!r}: expected NAME=VALUE with NAME one of {', '.join(PARAM_NAMES)}")
        changes[name] = parse_number(value, name, f"--set {item!r}")
    return params.replace(**changes)


def write_simulation_csv(path: str | Path, result: SimulationResult, geometry: Geometry) -> None:
    """Write a simulation in the measured-data CSV layout (atomically)."""
    columns = {"time_s": result.t, "voltage_V": result.voltage, "current_A": result.current,
               "displacement_m": result.displacement, "force_N": result.blocked_force}
    meta = [("sample", "simulated by ipmc-opt (force_N is the blocked force at force_position_m)")]
    meta += list(geometry.to_dict().items())
    write_text_atomic(path, csv_table_text(columns, meta))


def plot_simulation(path: str | Path, result: SimulationResult) -> None:
    """Figure of voltage, current and displacement against time."""
    plot_rows(path, result.t, [(result.voltage, "voltage [V]"), (1e3 * result.current, "current [mA]"),
                               (1e3 * result.displacement, "displacement [mm]")], "IPMC strip simulation (ipmc-opt)")


def plot_rows(path: str | Path, t: np.ndarray, rows: list, title: str) -> None:
    """Figure of three channels against time [s]: ``rows`` = [(values, label)] in black, blue and red."""
    from matplotlib.figure import Figure  # no pyplot: never switches the caller's backend

    fig = Figure(figsize=(7, 6.5))
    axes = fig.subplots(len(rows), 1, sharex=True)
    for ax, (values, label), color in zip(axes, rows, ("k", "tab:blue", "tab:red")):
        ax.plot(t, values, color=color)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("time [s]")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def run(args: argparse.Namespace) -> int:
    """Handler of ``ipmc simulate``; returns the exit status."""
    if args.waveform == "sense":
        return sensing_cli.run(args)
    plan = OutputPlan(args.force)
    plan.add(args.out, "--out", CSV_SUFFIXES)
    plan.add(args.plot, "--plot", FIGURE)
    plan.check(inputs=[args.input, args.params])
    n_segments = check_integer("--n-segments", args.n_segments, 1, MAX_SEGMENTS)
    t, v = input_record(args, args.waveform, read_waveform_csv, "waveform 'csv'", "time_s and voltage_V", 1.0)
    peak = float(np.max(np.abs(v))) if np.all(np.isfinite(v)) else float("nan")
    if not peak <= MAX_DRIVE_VOLTAGE:
        raise InputError(f"the drive reaches {peak:g} V; the model accepts at most +-{MAX_DRIVE_VOLTAGE:g} V even with "
                         "--allow-high-voltage (is the amplitude in millivolts?)")
    if peak > SAFE_VOLTAGE and not args.allow_high_voltage:
        raise InputError(f"the drive reaches {peak:g} V; real strips electrolyse above +-{SAFE_VOLTAGE:g} V "
                         "(use --allow-high-voltage to simulate it anyway)")
    geometry = Geometry(args.length, args.width, args.thickness, args.laser_position, args.force_position)
    params = _parameters(args)
    from .model import IPMCModel

    model = IPMCModel(geometry, n_segments=n_segments)
    result = model.simulate(t, v, params)
    check_finite_result("simulated response", {"current": result.current, "displacement": result.displacement,
                                               "force": result.blocked_force},
                        cause="the solver diverged for these parameters and this drive; lower the amplitude or "
                              "check the parameters")
    plan.write(args.out, lambda tmp: write_simulation_csv(tmp, result, geometry))
    if args.plot:
        plan.write(args.plot, lambda tmp: plot_simulation(tmp, result))
    plan.commit()
    peak = {k: float(np.max(np.abs(getattr(result, k)))) for k in ("current", "displacement", "blocked_force")}
    print(f"simulated {t.size} samples ({t[-1] - t[0]:g} s): peak current {human(peak['current'], 'A', 3)}, "
          f"peak displacement {human(peak['displacement'], 'm', 3)}, peak blocked force "
          f"{human(peak['blocked_force'], 'N', 3)} -> {args.out} (SI columns)")
    return 0
