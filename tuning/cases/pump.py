"""Case `pump`: online IFT of the micropump's membrane-deflection loop, on the designed pump.

Mechanics: the pump of a design file of ``ipmc design pump`` (default: the
shipped design of the default specification, ``design/spec_files/pump.design.json``),
rebuilt by `design.pipeline.device_from_design` as a `design.micropump.PumpDevice`:
the designed strip's tip pushes the centre of the designed clamped membrane
(radius, thickness; modulus and Poisson ratio of the specification), of
centre-load stiffness ``k_m = 16 pi D / a^2``. Through the strip's
force-displacement law the centre deflection is ``w = y_free k_b / (k_b + k_m)``
(`ipmc_opt.equations.contact_force`; open chamber, no back pressure), with
``y_free = F_b / k_b`` from the model's blocked force: this is what the loop
measures (2 um sensor noise, 20 Hz).

The book's test references are sinusoids of 0.1 Hz and 0.05 Hz with 100 um
and 300 um amplitude. An amplitude beyond the design's plate-law limit
(``max_deflection_ratio`` times the membrane thickness, the bound the design
optimised against; 163 um for the default design) is lowered to 90 % of that
limit and the record says so (``amplitude_requested_m``). The starting gains
and the bounds are fixed loop gains divided by the design's deflection gain
at 0.1 Hz (`design.micropump.PumpDevice.deflection_gain`), so every design
starts from the same loop gain. For each reference, a PI loop is tuned *online*
(`tuning.online.OnlineIFT`): the pump keeps running, every three consecutive
periods (normal, gradient, normal) give one gain update, on one virtual rig
whose strip dries all the while (c_A and alpha_0 -5 % per 10 min, so the four
references meet four different strips). `drift_tracking` then shows the
online loop following a fast-drying strip against frozen gains.
"""

from __future__ import annotations

import numpy as np

import ipmc_opt
from design.pipeline import default_design, device_from_design
from ipmc_opt import InputError
from ipmc_opt.api import integer_seed, renamed_keywords

from ..controllers import PI
from ..criterion import criterion
from ..online import OnlineIFT, _Running
from ..plants import device_plant
from ..rig import VirtualRig
from . import CaseResult, noise_free
from ._references import first_order_model

__all__ = ["DT", "NOISE", "REFERENCES", "TAU_D", "START_LOOP", "BOUNDS_LOOP", "GAIN_FREQUENCY", "SIZES", "make_pump",
           "gains", "references", "make_rig", "period_reference", "reference_model", "run", "drift_tracking"]

DT = 0.05                  # sampling period [s] (20 Hz)
NOISE = 2e-6               # membrane deflection sensor noise [m]
REFERENCES = ((0.1, 100e-6), (0.1, 300e-6), (0.05, 100e-6), (0.05, 300e-6))  # the book's (Hz, m)
TAU_D = 0.5                # desired loop time constant [s]
# Loop gains kp G [1] and ki G [1/s], G the deflection gain at 0.1 Hz [m/V]: the starting PI and the
# bounds of the original case (300 V/m, 600 V/(m s); bounds 2e4, 1e5) on its 5 mm / 40 um membrane
# (G = 2.355 mm/V), so a design starts from the same loop gain whatever its size.
START_LOOP = (0.7064, 1.4128)
BOUNDS_LOOP = {"kp": (0.0, 47.09), "ki": (0.0, 235.5)}
GAIN_FREQUENCY = 0.1       # frequency of the deflection gain that scales the gains [Hz]
SIZES = {"ci": {"updates": 4, "segments": 6}, "full": {"updates": 10, "segments": 8}}


def make_pump(segments: int = 6, design: dict | None = None):
    """The designed pump as a sampled device (default: the shipped default design).

    Parameters
    ----------
    segments : int, optional
        Strip segments of the tuning model.
    design : dict, optional
        A design record of ``ipmc design pump`` (`design.pipeline.read_design`).

    Returns
    -------
    design.micropump.PumpDevice
    """
    return device_from_design(default_design("pump") if design is None else design, "pump", n_segments=segments)


def gains(pump) -> tuple[tuple[float, float], dict]:
    """Starting PI (kp [V/m], ki [V/(m s)]) and bounds for ``pump``: `START_LOOP`, `BOUNDS_LOOP` over its gain."""
    G = pump.deflection_gain(GAIN_FREQUENCY)
    return (START_LOOP[0] / G, START_LOOP[1] / G), {k: (lo / G, hi / G) for k, (lo, hi) in BOUNDS_LOOP.items()}


def references(design: dict | None = None) -> list[dict]:
    """The book's references, amplitudes capped at 90 % of the design's plate-law deflection limit.

    Parameters
    ----------
    design : dict, optional
        Pump design record (default: the shipped one).

    Returns
    -------
    list of dict
        ``frequency_Hz``, ``amplitude_m``, ``amplitude_requested_m``.
    """
    d = default_design("pump") if design is None else design
    try:
        limit = d["spec"]["values"]["requirements"]["max_deflection_ratio"] * \
            d["sampled_device"]["mechanism"]["membrane_thickness"]
    except (KeyError, TypeError):
        raise InputError("the pump design file lacks spec.values.requirements.max_deflection_ratio or the "
                         "membrane thickness; write it with `ipmc design pump --out FILE`") from None
    return [{"frequency_Hz": f, "amplitude_m": min(A, 0.9 * limit), "amplitude_requested_m": A}
            for f, A in REFERENCES]


def make_rig(seed: int, segments: int = 6, drift=None, drift_time: float = 600.0,
             design: dict | None = None) -> VirtualRig:
    """The pump rig: the designed strip on the designed membrane, 20 Hz, 2 um noise.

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
    design : dict, optional
        Pump design record (default: the shipped one).

    Returns
    -------
    VirtualRig
    """
    return device_plant(make_pump(segments, design), DT, "deflection", rig=True, noise_std=NOISE, random_state=seed,
                        drift=drift, drift_time=drift_time)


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


def _online(rig, r, seed, updates, start=None) -> OnlineIFT:
    start0, bounds = gains(rig.device)
    return OnlineIFT(rig, PI(*(start0 if start is None else start), dt=DT), r, reference_model=reference_model(),
                     step_size=0.5, trust_region=0.5, bounds=bounds, model=rig.nominal_plant(), random_state=seed).fit(updates)


def run(size: str = "ci", seed: int = 0, design: dict | None = None) -> CaseResult:
    """Online IFT at the four test references on one drying rig of the designed pump.

    Parameters
    ----------
    size : {"ci", "full"}
    seed : int
    design : dict, optional
        Pump design record (`ipmc tune pump --design FILE`; default: the shipped design).

    Returns
    -------
    CaseResult
        Criterion: sum over the four references of J per period (first normal
        period at the starting gains vs the last period at the final gains);
        ``details["references"]`` has the per-reference numbers.
    """
    cfg = SIZES[size]
    rig = make_rig(seed, cfg["segments"], design=design)
    pump = rig.device
    nominal = rig.nominal_plant()
    per_ref, history, traces = [], [], {}
    J0 = J1 = 0.0
    periods = 0
    applied_stable = True
    rejected = unstable = 0
    sat_iters = []
    last = None
    refs = references(design)
    for i, ref in enumerate(refs):
        f, A = ref["frequency_Hz"], ref["amplitude_m"]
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
            history.append({"iteration": len(history), "reference": f"{f:g} Hz, {A * 1e6:.0f} um",
                            "criterion": h.criterion, "time_s": h.time,
                            "parameters": dict(zip(tuner.controller.parameter_names, h.parameters.tolist())),
                            "experiments_total": periods - tuner.periods_ + h.periods_total, "flags": h.flags})
        yd = tuner.y_desired
        fin = tuner.final_period_
        per_ref.append({"frequency_Hz": f, "amplitude_m": A, "amplitude_requested_m": ref["amplitude_requested_m"],
                        "criterion_initial": tuner.initial_criterion_,
                        "criterion_final": tuner.criterion_, "periods": tuner.periods_,
                        "rms_error_final_m": float(np.sqrt(np.mean((fin.y - yd) ** 2))),
                        "max_voltage_V": float(np.max(np.abs(fin.u))),
                        "gains_final": dict(zip(tuner.controller.parameter_names, tuner.controller_.parameters.tolist())),
                        "rig_clock_end_s": rig.clock})
        t = np.arange(r.size) * DT
        traces[f"membrane deflection, {f:g} Hz {A * 1e6:.0f} um, last period [um]"] = {
            "t": t, "ylabel": "w [um]", "series": {"reference": 1e6 * r, "desired": 1e6 * yd,
                                                   "measured (tuned online)": 1e6 * fin.y}}
    drift = drift_tracking(random_state=seed, max_iter=cfg["updates"] + 2, segments=cfg["segments"], design=design)
    traces["drift tracking: J per normal period"] = {
        "t": np.arange(len(drift["online_trace"])), "xlabel": "normal period", "ylabel": "J [m^2]",
        "series": {"online IFT": drift["online_trace"], "frozen gains": drift["frozen_trace"]}}
    start, bounds = gains(pump)
    details = {"membrane": {"radius_m": pump.membrane_radius, "thickness_m": pump.membrane_thickness,
                            "k_m_N_per_m": pump.membrane_stiffness,
                            "k_b_N_per_m": float(rig.model.steady_state(0.0, rig.nominal_params, rig.geometry).k_b)},
               "strip": rig.geometry.to_dict(),
               "design": {"source": "shipped default design" if design is None else "--design file",
                          "variables": (design or default_design("pump"))["variables"]},
               "deflection_gain_m_per_V": pump.deflection_gain(GAIN_FREQUENCY),
               "start_gains": {"kp": start[0], "ki": start[1]}, "bounds": bounds,
               "dt_s": DT, "noise_std_m": NOISE, "desired_time_constant_s": TAU_D,
               "periods_per_update": 3, "references": per_ref,
               "drift_tracking": {k: v for k, v in drift.items() if not k.endswith("_trace")},
               "rig": {"drift_per_drift_time": rig.drift, "drift_time_s": rig.drift_time, "clock_s": rig.clock}}
    return CaseResult(case="pump", size=size, seed=seed, criterion_initial=J0, criterion_final=J1,
                      experiments=periods, closed_loop_stable=bool(nominal.is_closed_loop_stable(last.controller_)),
                      applied_stable=applied_stable, rejected_iterations=rejected, unstable_iterations=unstable,
                      saturated=bool(sat_iters), saturated_iterations=sat_iters,
                      controller_initial=last.controller.to_dict(), controller_final=last.controller_.to_dict(),
                      history=history, details=details, traces=traces, status=last.status_,
                      comparison={"evaluation": "(dried strip at the end of the drift run, 0.1 Hz 300 um, last of "
                                                "3 periods)",
                                  "tuned": {"name": "online IFT, gains tracked while drying",
                                            "J": drift["noise_free_end"]["online"]},
                                  "alternative": {"name": "gains tuned before drying, frozen",
                                                  "J": drift["noise_free_end"]["frozen"]},
                                  "start": {"name": "start PI", "J": drift["noise_free_end"]["start"]}},
                      units={"output": "m", "criterion": "m^2 (sum over the four references)"})


@renamed_keywords(seed="random_state", updates="max_iter")
def drift_tracking(random_state: int | np.random.Generator = 0, max_iter: int = 6, frequency: float = 0.1,
                   amplitude: float | None = None, drop: float = -0.4, segments: int = 6,
                   design: dict | None = None) -> dict:
    """Online IFT against frozen gains on a fast-drying strip.

    Two identical rigs (same seed) whose ``alpha_0`` and ``c_A`` fall by
    ``drop`` over the run. First the PI is tuned online on a fresh strip
    (no drift) to get good gains; then both rigs start from those gains: one
    keeps tuning online, the other keeps the gains frozen, for the same
    number of periods.

    Parameters
    ----------
    random_state : int or numpy.random.Generator, optional
        Seed of both rigs (``seed=`` is its deprecated alias).
    max_iter : int, optional
        Gain updates during the drying run (3 periods each; ``updates=`` is its
        deprecated alias).
    frequency, amplitude : float, optional
        Reference [Hz], [m] (default amplitude: the book's 100 um reference, `references`; the strip
        that loses 40 % of alpha_0 and c_A needs almost three times the voltage, which must stay
        within +-3 V for either loop to track).
    drop : float, optional
        Relative change of alpha_0 and c_A over the drying run (default -40 %).
    segments : int, optional
    design : dict, optional
        Pump design record (default: the shipped one).

    Returns
    -------
    dict
        ``J_end_online``, ``J_end_frozen`` (J of the last normal period),
        ``ratio_frozen_over_online``, ``gains_start``, ``gains_end_online``,
        ``online_trace`` / ``frozen_trace`` (J of every normal period),
        ``noise_free_end`` (J of the online, frozen and starting gains on a
        noise-free copy of the dried strip).
    """
    seed, updates = integer_seed(random_state), max_iter
    if amplitude is None:
        amplitude = references(design)[0]["amplitude_m"]
    r = period_reference(frequency, amplitude)
    fresh = make_rig(seed, segments, drift={}, design=design)
    pre = _online(fresh, r, seed, 4)
    start = tuple(pre.controller_.parameters)
    run_time = (3 * updates + 2) * r.size * DT
    rigs = [make_rig(seed, segments, drift={"alpha_0": drop, "c_A": drop}, drift_time=run_time, design=design)
            for _ in range(2)]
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
    # Noise-free comparison on the dried strip (a fresh noise-free copy of the online rig at its final clock
    # for each controller): three periods from rest, J of the last (periodic steady state).
    def periodic_J(ctrl):
        e = noise_free(rigs[0]).run(np.tile(r, 3), ctrl)
        return float(criterion(e.y[-r.size:], e.u[-r.size:], online.y_desired))
    noise_free_end = {"online": periodic_J(online.controller_), "frozen": periodic_J(PI(*start, dt=DT)),
                      "start": periodic_J(PI(*gains(rigs[0].device)[0], dt=DT))}
    return {"noise_free_end": noise_free_end, "drop": drop, "run_time_s": run_time, "updates": updates,
            "J_end_online": float(online_trace[-1]), "J_end_frozen": float(frozen_normal[-1]),
            "ratio_frozen_over_online": float(frozen_normal[-1] / online_trace[-1]),
            "gains_start": dict(zip(("kp", "ki"), map(float, start))),
            "gains_end_online": dict(zip(("kp", "ki"), online.controller_.parameters.tolist())),
            "online_trace": online_trace.tolist(), "frozen_trace": frozen_normal.tolist()}
