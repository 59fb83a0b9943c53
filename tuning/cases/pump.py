"""Case `pump`: online IFT of the micropump's membrane-deflection loop.

Mechanics (from `design.micropump`): the strip's tip pushes the centre of a
clamped circular PDMS membrane (modulus and Poisson ratio from the pump
specification ``design/spec_files/pump.toml``; radius 5 mm, thickness 40 um), of
centre-load stiffness ``k_m = 16 pi D / a^2`` (`design.micropump.membrane_stiffness`).
Through the strip's force-displacement law the centre deflection is
``w = y_free k_b / (k_b + k_m)`` (`ipmc_opt.equations.contact_force`; open
chamber, no back pressure), with ``y_free = F_b / k_b`` from the model's
blocked force: this is what the loop measures (2 um sensor noise, 20 Hz).

The book's test references are sinusoids of 0.1 Hz and 0.05 Hz with 100 um
and 300 um amplitude. For each, a PI loop is tuned *online*
(`tuning.online.OnlineIFT`): the pump keeps running, every three consecutive
periods (normal, gradient, normal) give one gain update, on one virtual rig
whose strip dries all the while (c_A and alpha_0 -5 % per 10 min, so the four
references meet four different strips). `drift_tracking` then shows the
online loop following a fast-drying strip against frozen gains.
"""

from __future__ import annotations

import numpy as np

import ipmc_opt
from ipmc_opt import InputError
from ipmc_opt import equations as eq

from ..controllers import PI
from ..criterion import criterion
from ..online import OnlineIFT, _Running
from ..rig import StaticLoad, VirtualRig
from . import CaseResult
from ._references import first_order_model

DT = 0.05                  # sampling period [s] (20 Hz)
NOISE = 2e-6               # membrane deflection sensor noise [m]
RADIUS = 5e-3              # membrane radius a [m]
THICKNESS = 40e-6          # membrane thickness t_m [m]
REFERENCES = ((0.1, 100e-6), (0.1, 300e-6), (0.05, 100e-6), (0.05, 300e-6))  # (Hz, m)
TAU_D = 0.5                # desired loop time constant [s]
START = (300.0, 600.0)     # starting PI: kp [V/m], ki [V/(m s)]
BOUNDS = {"kp": (0.0, 2e4), "ki": (0.0, 1e5)}
SIZES = {"ci": {"updates": 4, "segments": 6}, "full": {"updates": 10, "segments": 8}}


def membrane_stiffness() -> float:
    """Centre-load stiffness k_m of the pump membrane [N/m] (from design.micropump and its spec)."""
    from design.micropump import membrane_stiffness as k_plate
    from design.specs import load_spec

    m = load_spec("pump")["membrane"]
    return float(k_plate(m["modulus"], THICKNESS, RADIUS, m["poisson"]))


def membrane_load(k_m: float) -> StaticLoad:
    """Membrane centre deflection w [m] as the measured output of the strip.

    Parameters
    ----------
    k_m : float
        Membrane centre-load stiffness [N/m] (> 0).

    Returns
    -------
    StaticLoad
    """
    k_m = ipmc_opt.errors.check_positive("k_m", k_m, "N/m")

    def measure(y, p, g):
        k_b = eq.unpack(p, g, 1).stiffness_force  # 3 E I / s_f^3, from the model's own equations
        w, _ = eq.contact_force(y[ipmc_opt.OUTPUTS.index("blocked_force")] / k_b, k_b, k_m)
        return w

    return StaticLoad("membrane_deflection", "m", measure, key=("membrane", k_m))


def make_rig(seed: int, segments: int = 6, drift=None, drift_time: float = 600.0) -> VirtualRig:
    """The pump rig: reference strip on the membrane, 20 Hz, 2 um noise.

    Parameters
    ----------
    seed : int
        Strip perturbation and noise seed.
    segments : int, optional
        Strip segments.
    drift : mapping, optional
        Drift per ``drift_time`` (default: drying, c_A and alpha_0 -5 %).
    drift_time : float, optional
        Drift time scale [s].

    Returns
    -------
    VirtualRig
    """
    return VirtualRig(ipmc_opt.IPMCModel(n_segments=segments), dt=DT, mechanism=membrane_load(membrane_stiffness()),
                      noise_std=NOISE, seed=seed, drift=drift, drift_time=drift_time)


def period_reference(frequency: float, amplitude: float, dt: float = DT) -> np.ndarray:
    """One period of ``amplitude sin(2 pi f t)`` sampled at ``dt``.

    Parameters
    ----------
    frequency : float
        [Hz] (> 0; the period must be a whole number of samples within 1 %).
    amplitude : float
        [m].
    dt : float, optional
        [s].

    Returns
    -------
    ndarray
    """
    frequency = ipmc_opt.errors.check_positive("frequency", frequency, "Hz")
    n = int(round(1.0 / (frequency * dt)))
    if n < 8 or abs(n * frequency * dt - 1) > 0.01:
        raise InputError(f"frequency = {frequency!r} Hz does not give a whole period of >= 8 samples at dt = {dt} s")
    return amplitude * np.sin(2 * np.pi * np.arange(n) / n)


def reference_model(dt: float = DT, tau: float = TAU_D):
    """First-order desired loop (1 - a)/(z - a), a = exp(-dt/tau), in powers of z."""
    return first_order_model(dt, tau)


def _online(rig, r, seed, updates, start=START) -> OnlineIFT:
    return OnlineIFT(rig, PI(*start, dt=DT), r, reference_model=reference_model(), step_size=0.5,
                     trust_region=0.5, bounds=BOUNDS, model=rig.nominal_plant(), seed=seed).fit(updates)


def run(size: str = "ci", seed: int = 0) -> CaseResult:
    """Online IFT at the four test references on one drying rig.

    Parameters
    ----------
    size : {"ci", "full"}
    seed : int

    Returns
    -------
    CaseResult
        Criterion: sum over the four references of J per period (first normal
        period at the starting gains vs the last period at the final gains);
        ``details["references"]`` has the per-reference numbers.
    """
    cfg = SIZES[size]
    rig = make_rig(seed, cfg["segments"])
    nominal = rig.nominal_plant()
    per_ref, history, traces = [], [], {}
    J0 = J1 = 0.0
    periods = 0
    applied_stable = True
    rejected = unstable = 0
    sat_iters = []
    last = None
    for i, (f, A) in enumerate(REFERENCES):
        r = period_reference(f, A)
        tuner = _online(rig, r, seed + i, cfg["updates"])
        J0 += tuner.initial_criterion_
        J1 += tuner.criterion_
        periods += tuner.periods_
        last = tuner
        for h in tuner.history_:
            applied_stable &= bool(nominal.is_closed_loop_stable(tuner.controller.with_parameters(h.parameters)))
            rejected += any(fl.startswith("rejected") or fl == "step_rejected" for fl in h.flags)
            unstable += "rejected_unstable" in h.flags
            if "saturated" in h.flags:
                sat_iters.append(len(history))
            history.append({"iteration": len(history), "reference": f"{f:g} Hz, {A * 1e6:g} um",
                            "criterion": h.criterion, "time_s": h.time,
                            "parameters": dict(zip(tuner.controller.parameter_names, h.parameters.tolist())),
                            "experiments_total": periods - tuner.periods_ + h.periods_total, "flags": h.flags})
        yd = tuner.y_desired
        fin = tuner.final_period_
        per_ref.append({"frequency_Hz": f, "amplitude_m": A, "criterion_initial": tuner.initial_criterion_,
                        "criterion_final": tuner.criterion_, "periods": tuner.periods_,
                        "rms_error_final_m": float(np.sqrt(np.mean((fin.y - yd) ** 2))),
                        "max_voltage_V": float(np.max(np.abs(fin.u))),
                        "gains_final": dict(zip(tuner.controller.parameter_names, tuner.controller_.parameters.tolist())),
                        "rig_clock_end_s": rig.clock})
        t = np.arange(r.size) * DT
        traces[f"membrane deflection, {f:g} Hz {A * 1e6:g} um, last period [um]"] = {
            "t": t, "ylabel": "w [um]", "series": {"reference": 1e6 * r, "desired": 1e6 * yd,
                                                   "measured (tuned online)": 1e6 * fin.y}}
    drift = drift_tracking(seed=seed, updates=cfg["updates"] + 2, segments=cfg["segments"])
    traces["drift tracking: J per normal period"] = {
        "t": np.arange(len(drift["online_trace"])), "xlabel": "normal period", "ylabel": "J [m^2]",
        "series": {"online IFT": drift["online_trace"], "frozen gains": drift["frozen_trace"]}}
    details = {"membrane": {"radius_m": RADIUS, "thickness_m": THICKNESS, "k_m_N_per_m": membrane_stiffness(),
                            "k_b_N_per_m": float(rig.model.steady_state(0.0, rig.nominal_params).k_b)},
               "dt_s": DT, "noise_std_m": NOISE, "desired_time_constant_s": TAU_D,
               "periods_per_update": 3, "references": per_ref,
               "drift_tracking": {k: v for k, v in drift.items() if not k.endswith("_trace")},
               "rig": {"drift_per_drift_time": rig.drift, "drift_time_s": rig.drift_time, "clock_s": rig.clock}}
    return CaseResult(case="pump", size=size, seed=seed, criterion_initial=J0, criterion_final=J1,
                      experiments=periods, closed_loop_stable=bool(nominal.is_closed_loop_stable(last.controller_)),
                      applied_stable=applied_stable, rejected_iterations=rejected, unstable_iterations=unstable,
                      saturated=bool(sat_iters), saturated_iterations=sat_iters,
                      controller_initial=last.controller.to_dict(), controller_final=last.controller_.to_dict(),
                      history=history, details=details, traces=traces,
                      units={"output": "m", "criterion": "m^2 (sum over the four references)"})


def drift_tracking(seed: int = 0, updates: int = 6, frequency: float = 0.1, amplitude: float = 300e-6,
                   drop: float = -0.4, segments: int = 6) -> dict:
    """Online IFT against frozen gains on a fast-drying strip.

    Two identical rigs (same seed) whose ``alpha_0`` and ``c_A`` fall by
    ``drop`` over the run. First the PI is tuned online on a fresh strip
    (no drift) to get good gains; then both rigs start from those gains: one
    keeps tuning online, the other keeps the gains frozen, for the same
    number of periods.

    Parameters
    ----------
    seed : int, optional
    updates : int, optional
        Gain updates during the drying run (3 periods each).
    frequency, amplitude : float, optional
        Reference [Hz], [m].
    drop : float, optional
        Relative change of alpha_0 and c_A over the drying run (default -40 %).
    segments : int, optional

    Returns
    -------
    dict
        ``J_end_online``, ``J_end_frozen`` (J of the last normal period),
        ``ratio_frozen_over_online``, ``gains_start``, ``gains_end_online``,
        ``online_trace`` / ``frozen_trace`` (J of every normal period).
    """
    r = period_reference(frequency, amplitude)
    fresh = make_rig(seed, segments, drift={})
    pre = _online(fresh, r, seed, 4)
    start = tuple(pre.controller_.parameters)
    run_time = (3 * updates + 2) * r.size * DT
    rigs = [make_rig(seed, segments, drift={"alpha_0": drop, "c_A": drop}, drift_time=run_time) for _ in range(2)]
    online = _online(rigs[0], r, seed + 100, updates, start=start)
    # Frozen gains: the same number of periods on the twin rig, all at the reference, no updates.
    loop = _Running(PI(*start, dt=DT))
    state = None
    frozen_trace = []
    rng = np.random.default_rng(seed + 100)
    for _ in range(online.periods_):
        e = rigs[1].run(r, loop, rng=rng, initial_state=state)
        state = e.final_state
        frozen_trace.append(criterion(e.y, e.u, online.y_desired))
    # Normal periods of the online run: warm-up, then A and C of each update, then the final one.
    online_trace = online.criterion_trace_
    frozen_normal = np.asarray(frozen_trace)[online.normal_periods_]
    return {"drop": drop, "run_time_s": run_time, "updates": updates,
            "J_end_online": float(online_trace[-1]), "J_end_frozen": float(frozen_normal[-1]),
            "ratio_frozen_over_online": float(frozen_normal[-1] / online_trace[-1]),
            "gains_start": dict(zip(("kp", "ki"), map(float, start))),
            "gains_end_online": dict(zip(("kp", "ki"), online.controller_.parameters.tolist())),
            "online_trace": online_trace.tolist(), "frozen_trace": frozen_normal.tolist()}
