"""``ipmc linearize``: frequency response and state-space export of the linearised strip.

``ipmc linearize RESULT.json --voltage V --out fr.csv [--plot bode.png] [--ss model.npz]``
linearises the strip DAE about its DC steady state at ``V`` (`ipmc_opt.linear`),
writes the frequency response voltage -> displacement, -> current, -> blocked
force and the input impedance as CSV (SI units, magnitude and unwrapped phase),
optionally a Bode/impedance figure, and the state-space model with its
operating point for python-control or MATLAB (``.npz``, ``.json`` or ``.mat``).

Every output is checked before any work, rendered in memory and written all
together (`ipmc_opt.fileio.OutputPlan`), so a failure leaves nothing.
Exit status: 0 ok, 1 non-finite model or response, 2 bad input.
"""

from __future__ import annotations

import argparse
import io
import json
import math
import sys
from pathlib import Path

import numpy as np

from .cli import SAFE_VOLTAGE
from .errors import InputError
from .fileio import CSV_SUFFIXES, FIGURE, OutputPlan, csv_table_text
from .geometry import Geometry
from .linear import LinearModel, operating_point, state_names
from .model import IPMCModel
from .parameters import Parameters

__all__ = ["register", "run", "response_table", "state_space_payload", "bode_figure"]

#: State-space file formats, by suffix.
SS_FORMATS = (".npz", ".json", ".mat")
#: Outputs of the frequency response: (LinearModel output, CSV stem, SI unit per volt, human unit, factor).
RESPONSES = (("displacement", "displacement", "m/V", "mm/V", 1e3),
             ("current", "current", "A/V", "mA/V", 1e3),
             ("blocked_force", "blocked_force", "N/V", "mN/V", 1e3))


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``linearize`` subcommand to the ``ipmc`` parser.

    Parameters
    ----------
    subparsers : argparse._SubParsersAction
        The ``ipmc`` subcommand collection.
    """
    p = subparsers.add_parser(
        "linearize", help="frequency response and state-space model about an operating voltage",
        description="Linearise the strip about its DC steady state at --voltage and write the frequency response "
                    "(voltage to displacement, current and blocked force; input impedance) as CSV, optionally a "
                    "Bode/impedance figure and the state-space model (A, B, C, D and the operating point). "
                    "Exit status: 0 ok, 1 non-finite result, 2 bad input.")
    p.add_argument("params", metavar="RESULT.json", help="result file of ipmc identify, or a parameter JSON file")
    p.add_argument("--voltage", type=float, default=0.0, help="operating (DC) voltage [V] (default 0)")
    p.add_argument("--out", required=True, metavar="FR.csv", help="frequency-response CSV to write")
    p.add_argument("--plot", metavar="BODE.png", help="also write Bode plots and the input impedance")
    p.add_argument("--ss", metavar="MODEL.npz", help="also write the state-space model (.npz, .json or .mat)")
    p.add_argument("--fmin", type=float, default=1e-3, help="lowest frequency [Hz] (default 0.001)")
    p.add_argument("--fmax", type=float, default=1e3, help="highest frequency [Hz] (default 1000)")
    p.add_argument("--points", type=int, default=121, help="log-spaced frequencies (default 121)")
    p.add_argument("--length", type=float, default=30e-3, help="free length [m] (default 0.030)")
    p.add_argument("--width", type=float, default=5e-3, help="width [m] (default 0.005)")
    p.add_argument("--thickness", type=float, default=0.2e-3, help="thickness [m] (default 0.0002)")
    p.add_argument("--n-segments", type=int, default=20, help="segments n (default 20)")
    p.add_argument("--force", action="store_true", help="overwrite existing output files")
    p.add_argument("--allow-high-voltage", action="store_true", help=f"allow operating points beyond +-{SAFE_VOLTAGE:g} V")
    p.set_defaults(func=run)


def _plan_outputs(args: argparse.Namespace) -> OutputPlan:
    """Every output path checked (folder, suffix, collisions, existing files without --force) before any work."""
    plan = OutputPlan(args.force)
    plan.add(args.out, "--out", CSV_SUFFIXES)
    plan.add(args.plot, "--plot", FIGURE)
    plan.add(args.ss, "--ss", tuple(SS_FORMATS))
    plan.check(inputs=[args.params])
    return plan


def _check_numbers(args: argparse.Namespace) -> None:
    checks = [("--voltage", args.voltage, math.isfinite(args.voltage), "a finite number of volts"),
              ("--fmin", args.fmin, math.isfinite(args.fmin) and args.fmin > 0, "a finite frequency > 0 Hz"),
              ("--fmax", args.fmax, math.isfinite(args.fmax) and args.fmax > args.fmin, "finite and above --fmin"),
              ("--points", args.points, args.points >= 2, "at least 2"),
              ("--n-segments", args.n_segments, args.n_segments >= 1, "at least 1")]
    for option, value, ok, need in checks:
        if not ok:
            raise InputError(f"{option} {value!r} must be {need}")
    if abs(args.voltage) > SAFE_VOLTAGE and not args.allow_high_voltage:
        raise InputError(f"--voltage {args.voltage:g} V: real strips electrolyse above +-{SAFE_VOLTAGE:g} V "
                         "(use --allow-high-voltage to linearise there anyway)")


def response_table(model: LinearModel, f_hz: np.ndarray) -> dict[str, np.ndarray]:
    """Frequency-response columns of the CSV (SI; magnitude and unwrapped phase in degrees).

    Parameters
    ----------
    model : LinearModel
        The linearised strip.
    f_hz : ndarray
        Frequencies [Hz], increasing.

    Returns
    -------
    dict
        Column name (unit after the last underscore) -> array: ``frequency_Hz``,
        ``<output>_<unit/V>`` and ``<output>_phase_deg`` for displacement,
        current and blocked force, ``impedance_Ohm`` and ``impedance_phase_deg``.
    """
    fr = model.frequency_response(f_hz)
    columns = {"frequency_Hz": np.asarray(f_hz, dtype=float)}
    for name, stem, unit, _, _ in RESPONSES:
        columns[f"{stem}_{unit}"] = np.abs(fr[name])
        columns[f"{stem}_phase_deg"] = np.degrees(np.unwrap(np.angle(fr[name])))
    z = 1.0 / fr["current"]
    columns["impedance_Ohm"] = np.abs(z)
    columns["impedance_phase_deg"] = np.degrees(np.unwrap(np.angle(z)))
    return columns


def state_space_payload(model: LinearModel, op: dict[str, np.ndarray], suffix: str, source: str) -> bytes:
    """The state-space model and its operating point as file content.

    Deviation form: ``x = x_op + dx``, ``u = u_op + du``, ``y = y_op + C dx + D du``
    with ``d(dx)/dt = A dx + B du``; time in seconds, SI units throughout.

    Parameters
    ----------
    model : LinearModel
        The linearised strip.
    op : dict
        `ipmc_opt.linear.operating_point` at the model's voltage.
    suffix : str
        ``".npz"`` (numpy), ``".json"`` (MATLAB ``jsondecode``) or ``".mat"`` (MATLAB ``load``).
    source : str
        Parameter file the model came from (recorded in the file).

    Returns
    -------
    bytes
        The file content.
    """
    n = (model.A.shape[0] - 8) // 2
    data = {"A": model.A, "B": model.B, "C": model.C, "D": model.D,
            "u_op": np.array([model.voltage]), "x_op": op["x"], "y_op": op["y"]}
    names = {"inputs": ["voltage_V"], "outputs": list(model.outputs), "states": list(state_names(n))}
    note = ("continuous time, SI units; deviation form x = x_op + dx, u = u_op + du, y = y_op + C dx + D du; "
            f"parameters from {source}")
    buf = io.BytesIO()
    if suffix == ".npz":
        np.savez(buf, **data, **{k: np.array(v) for k, v in names.items()}, note=np.array(note))
    elif suffix == ".mat":
        from scipy.io import savemat

        savemat(buf, {**data, **{k: np.array(v, dtype=object) for k, v in names.items()}, "note": note})
    else:
        doc = {k: np.asarray(v).tolist() for k, v in data.items()} | names | {"note": note}
        buf.write((json.dumps(doc, indent=1, allow_nan=False) + "\n").encode("utf-8"))
    return buf.getvalue()


def bode_figure(columns: dict[str, np.ndarray], voltage: float):
    """Bode plots (magnitude and phase) of displacement, current and input impedance.

    Parameters
    ----------
    columns : dict
        Output of `response_table`.
    voltage : float
        Operating voltage [V] (for the title).

    Returns
    -------
    matplotlib.figure.Figure
        Drawn without pyplot, so the caller's backend is untouched.
    """
    from matplotlib.figure import Figure

    f = columns["frequency_Hz"]
    panels = [("displacement", columns["displacement_m/V"] * 1e3, "mm/V", columns["displacement_phase_deg"]),
              ("current", columns["current_A/V"] * 1e3, "mA/V", columns["current_phase_deg"]),
              ("input impedance", columns["impedance_Ohm"], "Ohm", columns["impedance_phase_deg"])]
    fig = Figure(figsize=(12, 6.2))
    axes = fig.subplots(2, 3, sharex=True)
    for j, (label, mag, unit, phase) in enumerate(panels):
        axes[0, j].loglog(f, mag, color="C0")
        axes[0, j].set_title(f"voltage -> {label}" if label != "input impedance" else "input impedance V/I", fontsize=10)
        axes[0, j].set_ylabel(f"|{label}| [{unit}]")
        axes[1, j].semilogx(f, phase, color="C3")
        axes[1, j].set_ylabel("phase [deg]")
        axes[1, j].set_xlabel("frequency [Hz]")
        for ax in axes[:, j]:
            ax.grid(alpha=0.3, which="both")
    fig.suptitle(f"IPMC strip linearised at {voltage:g} V (ipmc linearize)")
    fig.tight_layout()
    return fig


def _figure_bytes(fig, path: str) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format=Path(path).suffix.lower().lstrip(".") or "png", dpi=110)
    return buf.getvalue()


def _summary(model: LinearModel, op: dict[str, np.ndarray], columns: dict[str, np.ndarray]) -> list[str]:
    """Printed lines, in human units."""
    y = dict(zip(model.outputs, op["y"]))
    gain = model.dc_gain()
    poles = model.poles()
    lines = [f"operating point {model.voltage:g} V: current {1e3 * y['current']:.4g} mA, "
             f"displacement {1e3 * y['displacement']:.4g} mm, blocked force {1e3 * y['blocked_force']:.4g} mN",
             "DC gain: " + ", ".join(f"{name.replace('_', ' ')} {factor * gain[name]:.4g} {human}" for name, _, _, human, factor in RESPONSES)
             + f"; DC resistance {1.0 / gain['current']:.4g} Ohm"]
    slow = poles[np.argmax(poles.real)]
    lines.append(f"slowest pole {slow.real:.4g} 1/s (time constant {-1.0 / slow.real:.4g} s), "
                 f"{int(np.sum(poles.real >= 0))} poles in the right half-plane")
    oscillatory = poles[np.abs(poles.imag) > 1e-9 * np.abs(poles)]
    if oscillatory.size:
        mode = oscillatory[np.argmax(np.abs(oscillatory.imag))]
        lines.append(f"first mode {abs(mode) / (2 * np.pi):.4g} Hz, damping ratio {-mode.real / abs(mode):.3g}")
    f = columns["frequency_Hz"]
    k = int(np.argmin(np.abs(np.log(f))))
    lines.append(f"|Z| {columns['impedance_Ohm'][k]:.4g} Ohm at {f[k]:.3g} Hz "
                 f"(range {columns['impedance_Ohm'].min():.4g}..{columns['impedance_Ohm'].max():.4g} Ohm over "
                 f"{f[0]:g}..{f[-1]:g} Hz)")
    return lines


def run(args: argparse.Namespace) -> int:
    """Handler of ``ipmc linearize``; returns the exit status (0 ok, 1 non-finite result).

    Parameters
    ----------
    args : argparse.Namespace
        Parsed arguments of the ``linearize`` subcommand.

    Returns
    -------
    int
        Exit status.
    """
    plan = _plan_outputs(args)
    _check_numbers(args)
    params = Parameters.from_json(args.params)
    geometry = Geometry(args.length, args.width, args.thickness)
    model = IPMCModel(geometry, n_segments=args.n_segments)
    linear = model.linearize(params, args.voltage)
    f = np.logspace(math.log10(args.fmin), math.log10(args.fmax), int(args.points))
    columns = response_table(linear, f)
    op = operating_point(args.n_segments, params.vector(), geometry.vector(), args.voltage)
    arrays = [linear.A, linear.B, linear.C, linear.D, op["x"], op["y"], *columns.values()]
    if not all(np.all(np.isfinite(a)) for a in arrays):
        print("ipmc linearize: the linear model or its frequency response is not finite (nothing written); "
              "check the parameter file", file=sys.stderr)
        return 1
    meta = [("source", f"ipmc linearize of {args.params}"), ("operating_voltage_V", float(args.voltage)),
            ("n_segments", int(args.n_segments))] + list(geometry.to_dict().items())
    comments = ["frequency response of the strip linearised about its DC steady state; magnitudes per volt of drive, "
                "phase in degrees, unwrapped (continuous over frequency); impedance = V/I"]
    plan.write_text(args.out, csv_table_text(columns, meta, comments))
    if args.plot:
        plan.write_bytes(args.plot, _figure_bytes(bode_figure(columns, args.voltage), args.plot))
    if args.ss:
        plan.write_bytes(args.ss, state_space_payload(linear, op, Path(args.ss).suffix.lower(), str(args.params)))
    written = plan.commit()
    for line in _summary(linear, op, columns):
        print(line)
    print("wrote " + ", ".join(str(p) for p in written))
    return 0
