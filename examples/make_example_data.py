"""Generate the synthetic "measured" example data set of examples/data/.

The files are SYNTHETIC: simulated with the toolkit's own model from the
documented generating parameter set `TRUE_VALUES` below (every value 15-25 %
away from the reference strip of docs/model.md, so a fit that merely returns
its start cannot pass), plus white Gaussian sensor noise:

* current: 0.2 mA standard deviation (a current probe / shunt amplifier),
* laser displacement: 1.5 um (a triangulation laser on a mm-range strip),
* blocked force: 0.1 mN (a small load cell).

Two strip sizes (strip A 30 x 5 x 0.2 mm, strip B 40 x 8 x 0.25 mm), 100 Hz
sampling, steps at several voltages (0.5 to 3 V), sines, current and
displacement records and one blocked-force record (current and force). The
records are simulated with a finer discretisation than any fit uses
(`N_SEGMENTS` = 40 segments, `SUBSTEPS` = 10 simulation steps per sample,
the drive held over each sample), so a fit with the default 10 segments meets
discretisation error as it would meet model error on a real strip. One further record of strip B is
written to ``examples/data/validation/`` and is NOT used by the fit: it is the
held-out experiment for ``ipmc validate``.

Sensing records of the same "true" strips go to ``examples/data/sensing/``
(a subfolder, so ``examples/data/*.csv`` stays the actuation set): a probe
imposes a displacement at the tip and the terminals are measured, short
circuit (transimpedance amplifier: current, plus the probe's reaction force)
or open circuit (voltage amplifier: terminal voltage). The true strip senses
more strongly than reciprocity predicts, `TRUE_GAMMA_S` = 0.18 V against
alpha_0 = 0.11 V (sensing and actuation are driven by different ion/solvent
mechanisms in real IPMCs). Sensing noise:

* current: 5 nA standard deviation (a transimpedance amplifier; the signal is ~0.5 uA),
* terminal voltage: 0.3 uV (a low-noise voltage amplifier; the signal is ~20 uV),
* reaction force: 1 uN (a micro-force sensor on the probe).

The probe's motion stays below 0.1 f_1 of each strip (the quasi-static range
of the sensing model) and below 2 % of the strip length.

Run from the repository root::

    python examples/make_example_data.py            # writes examples/data/

and then::

    ipmc identify examples/data/*.csv --out result.json
    ipmc validate result.json examples/data/validation/*.csv
    ipmc identify examples/data/*.csv examples/data/sensing/*.csv --free all,gamma_s --out joint.json
"""

from __future__ import annotations

import argparse
import warnings
from pathlib import Path

import numpy as np

import ipmc_opt
from identification.data import Experiment, write_csv
from ipmc_opt.fileio import csv_table_text, write_json_atomic, write_text_atomic

#: Generating ("true") parameter values [SI]; reference values in the comments.
TRUE_VALUES = {
    "rho_s": 2.4,       # 2.0 Ohm/sq   (+20 %)
    "c_A": 30.0,        # 36 F/m^2     (-17 %)
    "r_c": 30.0,        # 25 Ohm*m     (+20 %)
    "r_p": 200.0,       # 250 Ohm*m    (-20 %)
    "j_0": 2.0,         # 2.5 A/m^2    (-20 %)
    "V_0": 0.6,         # 0.5 V        (+20 %)
    "R_0": 1.2,         # 1.0 Ohm      (+20 %)
    "alpha_0": 0.11,    # 0.13 V       (-15 %)
    "beta": 0.25,       # 0.2          (+25 %)
    "tau": 6.0,         # 8 s          (-25 %)
    "E": 0.25e9,        # 0.2 GPa      (+25 %)
    "rho_m": 1700.0,    # 2000 kg/m^3  (-15 %)
    "zeta": 0.12,       # 0.1          (+20 %)
}
#: Sensing coupling of the true strip [V]: 1.6 times its alpha_0 (reference start: alpha_0 = 0.13 V).
TRUE_GAMMA_S = 0.18
#: Sensor noise standard deviations [SI].
NOISE = {"current_A": 0.2e-3, "displacement_m": 1.5e-6, "force_N": 0.1e-3}
#: Sensor noise of the sensing records [SI] (nA, uV and uN instruments, not the actuation ones).
SENSING_NOISE = {"current_A": 5e-9, "terminal_voltage_V": 0.3e-6, "reaction_force_N": 1e-6}
#: Segments of the "true" strip: four times the fit's default (10), so the fit meets
#: discretisation error as it would meet model error on a real strip.
N_SEGMENTS = 40
#: Sampling step [s] (100 Hz).
DT = 0.01
#: Simulation steps per sample (the drive is held over each sample, as a DAC holds it).
SUBSTEPS = 10
STRIPS = {
    "A": ipmc_opt.Geometry(length=30e-3, width=5e-3, thickness=0.2e-3),
    "B": ipmc_opt.Geometry(length=40e-3, width=8e-3, thickness=0.25e-3),
}


def _steps(duration: float, levels: list[tuple[float, float]]) -> tuple[np.ndarray, np.ndarray]:
    """Time grid and a piecewise-constant voltage: ``levels`` = [(start time s, volts), ...]."""
    t = np.arange(int(round(duration / DT))) * DT
    v = np.zeros_like(t)
    for start, volts in levels:
        v[t >= start - 1e-12] = volts
    return t, v


def _sine(duration: float, amplitude: float, freq_hz: float, start: float = 0.2) -> tuple[np.ndarray, np.ndarray]:
    t = np.arange(int(round(duration / DT))) * DT
    v = np.where(t >= start, amplitude * np.sin(2 * np.pi * freq_hz * (t - start)), 0.0)
    return t, v


#: (file name, strip, (t, voltage), measured channels, description).
EXPERIMENTS = [
    ("A_step_1V.csv", "A", _steps(8.0, [(0.2, 1.0)]), ("current_A", "displacement_m"),
     "1 V step at 0.2 s, held 7.8 s (back-relaxation)"),
    ("A_staircase_0V5_1V5_3V.csv", "A", _steps(8.0, [(0.2, 0.5), (2.0, 1.5), (4.0, 3.0), (6.0, 0.0)]),
     ("current_A", "displacement_m"), "steps 0.5 V, 1.5 V, 3 V, back to 0 V"),
    ("A_sine_2V_2Hz.csv", "A", _sine(4.0, 2.0, 2.0), ("current_A", "displacement_m"), "2 V amplitude sine at 2 Hz"),
    ("A_blocked_2V5.csv", "A", _steps(6.0, [(0.2, 2.5)]), ("current_A", "force_N"),
     "blocked-force test: 2.5 V step, tip held against a load cell"),
    ("B_step_1V5.csv", "B", _steps(6.0, [(0.2, 1.5)]), ("current_A", "displacement_m"), "1.5 V step at 0.2 s"),
    ("B_sine_1V5_1Hz.csv", "B", _sine(4.0, 1.5, 1.0), ("current_A", "displacement_m"), "1.5 V amplitude sine at 1 Hz"),
]
#: Held-out record for ``ipmc validate`` (not fitted).
VALIDATION = [
    ("B_staircase_validate.csv", "B", _steps(8.0, [(0.2, 1.0), (2.5, 2.0), (5.0, -1.0), (6.5, 0.0)]),
     ("current_A", "displacement_m"), "held-out: steps 1 V, 2 V, -1 V, 0 V"),
]


def _pulse(duration: float, amplitude: float, rise: float = 1.0, up: float = 0.5, down: float | None = None):
    """Probe displacement: raised-cosine rise from 0 to ``amplitude`` at ``up`` s (over ``rise`` s), back at ``down``."""
    t = np.arange(int(round(duration / DT))) * DT
    edge = lambda t0: 0.5 - 0.5 * np.cos(np.pi * np.clip((t - t0) / rise, 0.0, 1.0))  # noqa: E731
    x = edge(up) - (edge(down) if down is not None else 0.0)
    return t, amplitude * x


def _probe_sine(duration: float, amplitude: float, freq_hz: float, start: float = 0.2):
    t = np.arange(int(round(duration / DT))) * DT
    return t, np.where(t >= start, amplitude * np.sin(2 * np.pi * freq_hz * (t - start)), 0.0)


#: Sensing records (file name, strip, (t, imposed tip displacement), load, measured channels, description).
SENSING = [
    ("A_sense_short_sine_0mm5_0Hz5.csv", "A", _probe_sine(6.0, 0.5e-3, 0.5), "short", ("current_A", "reaction_force_N"),
     "short circuit, 0.5 mm amplitude tip sine at 0.5 Hz"),
    ("A_sense_open_pulse_0mm5.csv", "A", _pulse(8.0, 0.5e-3, up=0.5, down=4.5), "open", ("terminal_voltage_V",),
     "open circuit, 0.5 mm tip pulse (1 s raised-cosine edges at 0.5 s and 4.5 s)"),
    ("B_sense_short_pulse_0mm8.csv", "B", _pulse(8.0, 0.8e-3, up=0.5, down=4.5), "short", ("current_A",),
     "short circuit, 0.8 mm tip pulse (1 s raised-cosine edges at 0.5 s and 4.5 s)"),
]


def true_parameters() -> ipmc_opt.Parameters:
    """The generating parameter set as an `ipmc_opt.Parameters` (gamma_s set, not tied to alpha_0)."""
    return ipmc_opt.Parameters.reference().replace(**TRUE_VALUES, gamma_s=TRUE_GAMMA_S)


def clean_response(geometry: ipmc_opt.Geometry, t: np.ndarray, v: np.ndarray, params: ipmc_opt.Parameters,
                   n_segments: int = N_SEGMENTS, substeps: int = SUBSTEPS) -> dict[str, np.ndarray]:
    """Noise-free channels of the "true" strip, sampled on ``t``.

    Simulated with ``n_segments`` and ``substeps`` simulation steps per sample
    (voltage held), then sampled at ``t``: finer than any fit, so the example
    contains discretisation error like a real strip contains model error.
    """
    fine_t = t[0] + np.arange(t.size * substeps) * (t[1] - t[0]) / substeps
    res = ipmc_opt.IPMCModel(geometry, n_segments=n_segments).simulate(fine_t, np.repeat(v, substeps), params)
    return {"current_A": res.current[::substeps], "displacement_m": res.displacement[::substeps],
            "force_N": res.blocked_force[::substeps]}


def simulate_experiment(name: str, strip: str, tv: tuple[np.ndarray, np.ndarray], channels: tuple[str, ...],
                        description: str, rng: np.random.Generator, noise: dict[str, float] | None = None) -> Experiment:
    """Simulate one record with the true parameters and add sensor noise.

    Parameters
    ----------
    name, strip, tv, channels, description
        One entry of `EXPERIMENTS`.
    rng : numpy.random.Generator
        Noise source (seeded by the caller for reproducible files).
    noise : dict, optional
        Noise sigma per channel [SI] (default `NOISE`).

    Returns
    -------
    identification.data.Experiment
    """
    noise = NOISE if noise is None else noise
    geometry = STRIPS[strip]
    t, v = tv
    clean = clean_response(geometry, t, v, true_parameters())
    data = {c: clean[c] + noise[c] * rng.standard_normal(t.size) for c in channels}
    comments = [
        "SYNTHETIC data generated by examples/make_example_data.py (not a measurement)",
        f"{description}; true parameters in TRUE_PARAMETERS.json",
        "noise sigma: " + ", ".join(f"{c} {noise[c]:g}" for c in channels),
    ]
    return Experiment(geometry=geometry, t=t, voltage=v, channels=data,
                      metadata={"sample": f"strip-{strip} (synthetic)", "comments": comments}, source=name)


def clean_sensing(geometry: ipmc_opt.Geometry, t: np.ndarray, d: np.ndarray, load: str,
                  params: ipmc_opt.Parameters, n_segments: int = N_SEGMENTS, substeps: int = SUBSTEPS) -> dict:
    """Noise-free channels of a sensing record of the "true" strip (``n_segments``, ``substeps`` per sample)."""
    model = ipmc_opt.IPMCModel(geometry, n_segments=n_segments, substeps=substeps)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # the records stay inside the model's validity range
        res = model.simulate_sensing(t, displacement=d, load=load, params=params)
    return {"current_A": res.current, "terminal_voltage_V": res.voltage, "reaction_force_N": res.force}


def sensing_text(name: str, strip: str, td: tuple[np.ndarray, np.ndarray], load: str, channels: tuple[str, ...],
                 description: str, rng: np.random.Generator) -> str:
    """CSV text of one synthetic sensing record (``# mode: sensing``) with sensor noise.

    Parameters
    ----------
    name, strip, td, load, channels, description
        One entry of `SENSING`.
    rng : numpy.random.Generator
        Noise source.

    Returns
    -------
    str
    """
    geometry = STRIPS[strip]
    t, d = td
    clean = clean_sensing(geometry, t, d, load, true_parameters())
    columns = {"time_s": t, "imposed_displacement_m": d}
    columns.update({c: clean[c] + SENSING_NOISE[c] * rng.standard_normal(t.size) for c in channels})
    meta = [("mode", "sensing"), ("load_ohm", "inf" if load == "open" else "0"),
            ("load_position_m", float(geometry.force_position)), ("sample", f"strip-{strip} (synthetic)")]
    meta += [(k, v) for k, v in geometry.to_dict().items() if k != "force_position_m"]
    comments = ["SYNTHETIC data generated by examples/make_example_data.py (not a measurement)",
                f"{description}; true parameters (gamma_s included) in ../TRUE_PARAMETERS.json",
                "noise sigma: " + ", ".join(f"{c} {SENSING_NOISE[c]:g}" for c in channels)]
    return csv_table_text(columns, meta, comments, precision=8)


def main(argv: list[str] | None = None) -> int:
    """Write the example files; return the exit status."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(Path(__file__).resolve().parent / "data"), help="output folder (default examples/data)")
    ap.add_argument("--seed", type=int, default=20261212, help="noise seed")
    args = ap.parse_args(argv)
    out = Path(args.out)
    (out / "validation").mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(args.seed)
    for folder, items in ((out, EXPERIMENTS), (out / "validation", VALIDATION)):
        for item in items:
            exp = simulate_experiment(*item, rng=rng)
            write_csv(exp, folder / item[0], precision=8)
            print(f"wrote {folder / item[0]}")
    # a noise stream of its own, so the actuation files do not change when sensing records are added
    (out / "sensing").mkdir(exist_ok=True)
    rng_sense = np.random.default_rng(args.seed + 1)
    for item in SENSING:
        write_text_atomic(out / "sensing" / item[0], sensing_text(*item, rng=rng_sense))
        print(f"wrote {out / 'sensing' / item[0]}")
    truth = {
        "description": "SYNTHETIC example set: generating parameters of examples/data/*.csv (see examples/make_example_data.py)",
        "n_segments": N_SEGMENTS,
        "substeps": SUBSTEPS,
        "noise_sigma": NOISE,
        "sensing_noise_sigma": SENSING_NOISE,
        "strips": {k: g.to_dict() for k, g in STRIPS.items()},
        # gamma_s (the sensing coupling) only acts on the sensing records in sensing/
        "parameters": {n: {"value": float(true_parameters()[n]), "unit": true_parameters().entries[n].unit}
                       for n in ipmc_opt.PARAM_NAMES + ("gamma_s",)},
    }
    write_json_atomic(out / "TRUE_PARAMETERS.json", truth)
    print(f"wrote {out / 'TRUE_PARAMETERS.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
