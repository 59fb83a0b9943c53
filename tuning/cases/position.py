"""Case `position`: IPMC tip-position control by a PID tuned with classical IFT.

The laser measures the tip deflection of the reference strip (30 x 5 x 0.2 mm,
8 segments) at 100 Hz with 2 um sensor noise; the rig's strip is perturbed
from the nominal parameters and dries (c_A and alpha_0 -5 % per 10 min). The
reference holds a 1 mm step (0.1 s to 2 s), then a 0.5 mm, 1 Hz sinusoid
about it, so one criterion covers step and sinusoid tracking. Desired
response: first order, 0.1 s time constant. Starting from a cautious PID,
classical IFT (2 experiments per iteration, Gauss-Newton step, 50 % trust
region, stability check on the nominal model) tunes kp, ki, kd.

`stability_study` repeats the tuning on many seeded rigs (different strips
and noise) and checks every controller IFT applied against the loop
linearised at the rig's *true* drifted parameters: the classical route must
never destabilise the loop.
"""

from __future__ import annotations

import time

import numpy as np

import ipmc_opt
from ipmc_opt import InputError
from ipmc_opt.api import integer_seed, renamed_keywords

from ..controllers import PI, PID
from ..criterion import criterion
from ..ift import IFTTuner
from ..plants import IPMCPlant
from ..rig import VirtualRig
from . import CaseResult, noise_free, tuner_summary, worst_status
from ._references import first_order_model

__all__ = ["DT", "NOISE", "STEP", "SINE", "TAU_D", "START", "BOUNDS", "SIZES", "reference", "reference_model",
           "make_rig", "run", "stability_study"]

DT = 0.01            # sampling period [s] (100 Hz)
NOISE = 2e-6         # laser noise [m]
STEP = 1e-3          # step height [m]
SINE = (0.5e-3, 1.0)  # sinusoid amplitude [m] and frequency [Hz]
TAU_D = 0.1          # desired closed-loop time constant [s]
START = (100.0, 1000.0, 0.0)  # cautious starting PID (kp [V/m], ki [V/(m s)], kd [V s/m])
BOUNDS = {"kp": (0.0, 1e4), "ki": (0.0, 1e5), "kd": (0.0, 50.0)}
SIZES = {"ci": {"seconds": 4.0, "iterations": 6, "segments": 8},
         "full": {"seconds": 6.0, "iterations": 12, "segments": 10}}


def reference(seconds: float, dt: float = DT) -> np.ndarray:
    """Step to `STEP` at 0.1 s, then from 2 s a sinusoid `SINE` about it [m].

    Parameters
    ----------
    seconds : float
        Record length [s] (> 2.5 s so both parts are present).
    dt : float, optional
        Sampling period [s].

    Returns
    -------
    ndarray
    """
    if seconds < 2.5:
        raise InputError(f"seconds = {seconds!r}: the position reference needs at least 2.5 s")
    t = np.arange(int(round(seconds / dt))) * dt
    r = np.where(t >= 0.1, STEP, 0.0)
    return np.where(t >= 2.0, STEP + SINE[0] * np.sin(2 * np.pi * SINE[1] * (t - 2.0)), r)


def reference_model(dt: float = DT, tau: float = TAU_D) -> tuple[list, list]:
    """First-order desired loop ``T_d(z) = (1 - a)/(z - a)``, ``a = exp(-dt/tau)``.

    Parameters
    ----------
    dt, tau : float, optional
        Sampling period and desired time constant [s].

    Returns
    -------
    (num, den)
        Powers of z.
    """
    return first_order_model(dt, tau)


def make_rig(seed: int, segments: int = 8, noise_std: float = NOISE, **kwargs) -> VirtualRig:
    """The tip-position rig: reference strip, laser at the tip, 100 Hz.

    Parameters
    ----------
    seed : int
        Strip perturbation and noise seed.
    segments : int, optional
        Strip segments.
    noise_std : float, optional
        Laser noise [m].
    **kwargs
        Passed to `VirtualRig` (e.g. ``drift``, ``perturbation``).

    Returns
    -------
    VirtualRig
    """
    return VirtualRig(ipmc_opt.IPMCModel(n_segments=segments), dt=DT, output="displacement",
                      noise_std=noise_std, random_state=seed, **kwargs)


def _tuner(rig: VirtualRig, r: np.ndarray, seed: int, start=START, controller=None) -> IFTTuner:
    ctrl = PID(*start, dt=DT, tf=0.05) if controller is None else controller
    bounds = {k: v for k, v in BOUNDS.items() if k in ctrl.parameter_names}
    return IFTTuner(rig, ctrl, r, reference_model=reference_model(), step_size=1.0,
                    trust_region=0.5, bounds=bounds, model=rig.nominal_plant(), random_state=seed)


def run(size: str = "ci", seed: int = 0) -> CaseResult:
    """Tune the tip-position PID on the virtual rig.

    Parameters
    ----------
    size : {"ci", "full"}
        Record length, iterations and segments (`SIZES`).
    seed : int
        Rig seed.

    Returns
    -------
    CaseResult
        ``details`` holds the step and sinusoid parts of the criterion before
        and after tuning (from two extra evaluation runs on the rig).
    """
    cfg = SIZES[size]
    rig = make_rig(seed, cfg["segments"])
    r = reference(cfg["seconds"])
    tuner = _tuner(rig, r, seed).fit(cfg["iterations"])
    summary = tuner_summary(tuner, rig.nominal_plant())
    # The simpler alternative: a PI from the same start, tuned the same way on the same rig.
    pi = _tuner(rig, r, seed + 1, controller=PI(START[0], START[1], dt=DT)).fit(cfg["iterations"])
    # Evaluation runs (not part of the tuning count) for the figure and the split criterion.
    yd = _desired(r)
    t = np.arange(r.size) * DT
    sine = t >= 2.0
    step = (t >= 0.1) & ~sine
    evals = {}
    bench = noise_free(rig)  # the same noise-free experiment for every controller
    for label, ctrl in (("initial", tuner.controller), ("tuned", tuner.controller_), ("PI tuned", pi.controller_)):
        e = bench.run(r, ctrl)
        evals[label] = {"y": e.y, "u": e.u,
                        "J_step": criterion(e.y, e.u, yd, window=step),
                        "J_sine": criterion(e.y, e.u, yd, window=sine),
                        "rms_error_m": float(np.sqrt(np.mean((e.y - yd) ** 2))),
                        "max_voltage_V": float(np.max(np.abs(e.u)))}
    details = {
        "reference": {"step_m": STEP, "sine_amplitude_m": SINE[0], "sine_frequency_Hz": SINE[1],
                      "seconds": cfg["seconds"], "dt_s": DT},
        "desired_time_constant_s": TAU_D,
        "noise_std_m": NOISE,
        "evaluation_experiments": 3, "evaluation_noise_free": True,
        "pi_alternative": {"experiments": pi.experiments_, "status": pi.status_,
                           "controller": pi.controller_.to_dict()},
        "evaluation": {k: {m: v[m] for m in ("J_step", "J_sine", "rms_error_m", "max_voltage_V")}
                       for k, v in evals.items()},
        "rig": {"perturbation": rig.perturbation, "drift_per_drift_time": rig.drift, "drift_time_s": rig.drift_time,
                "clock_s": rig.clock},
    }
    traces = {
        "tip displacement [mm]": {"t": t, "ylabel": "y [mm]",
                                  "series": {"reference": 1e3 * r, "desired": 1e3 * yd,
                                             "initial PID": 1e3 * evals["initial"]["y"],
                                             "tuned PID": 1e3 * evals["tuned"]["y"]}},
        "drive voltage [V]": {"t": t, "ylabel": "u [V]",
                              "series": {"initial PID": evals["initial"]["u"], "tuned PID": evals["tuned"]["u"]}},
    }
    row = lambda name, k: {"name": name, "J_step": evals[k]["J_step"], "J_sine": evals[k]["J_sine"],  # noqa: E731
                           "rms_error_m": evals[k]["rms_error_m"]}
    comparison = {"evaluation": "(the tuning record: step then sinusoid)", "tuned": row("PID", "tuned"),
                  "alternative": row("PI, tuned the same way", "PI tuned"), "start": row("start PID", "initial")}
    status, message = worst_status([summary])
    summary.pop("status"), summary.pop("status_message")
    return CaseResult(case="position", size=size, seed=seed, details=details, traces=traces,
                      units={"output": "m", "criterion": "m^2"}, status=status, status_message=message,
                      comparison=comparison, **summary)


def _desired(r: np.ndarray) -> np.ndarray:
    from ..controllers import q_filter, q_from_z

    return q_filter(*q_from_z(*reference_model()), r)


@renamed_keywords(iterations="max_iter", seed="random_state")
def stability_study(n_runs: int = 50, seconds: float = 3.0, max_iter: int = 6,
                    random_state: int | np.random.Generator = 0, segments: int = 8,
                    scheduler: str | None = "none", workers: int | None = None, progress: bool = False) -> dict:
    """Classical IFT on ``n_runs`` seeded noisy, drifting rigs: is the loop ever destabilised?

    Each run draws its own strip (perturbation) and noise from ``seed + run``
    and tunes the position PID. Every controller that IFT applied to the rig
    (each iteration's parameters and the final one) is checked on the loop
    linearised at the rig's true parameters, drifted to the end of the run,
    and the measured records must stay bounded. The runs are independent
    tasks of `ipmc_opt.parallel.Runner` (serial by default; a LocalCluster or
    a Dask scheduler on request); the result does not depend on where they ran.

    Parameters
    ----------
    n_runs : int, optional
        Number of seeded runs (default 50).
    seconds : float, optional
        Record length [s] (>= 2.5).
    max_iter : int, optional
        IFT iterations per run (``iterations=`` is its deprecated alias).
    random_state : int or numpy.random.Generator, optional
        First seed (``seed=`` is its deprecated alias).
    segments : int, optional
        Strip segments.
    scheduler : str, optional
        ``"none"`` (default: in this process), ``"local"`` or a Dask
        scheduler address.
    workers : int, optional
        LocalCluster worker processes (default: one per core).
    progress : bool, optional
        Progress bar on a terminal, a line per run otherwise.

    Returns
    -------
    dict
        ``runs``, ``destabilised_runs`` (count), ``destabilised_seeds``,
        ``runs_with_rejected_steps``, ``rejected_unstable_steps`` (steps the
        safeguard caught before they reached the rig), ``improvement_ratio``
        (min / median / max of J_initial/J_final), ``experiments_per_run``,
        ``run_seeds`` and ``improvement_ratios`` (per run), ``seconds``.
    """
    from ipmc_opt.parallel import Runner

    if not isinstance(n_runs, (int, np.integer)) or n_runs < 1:
        raise InputError(f"n_runs = {n_runs!r} must be an integer >= 1")
    seed, iterations = integer_seed(random_state), max_iter
    t0 = time.perf_counter()
    runs: list[dict | None] = [None] * int(n_runs)
    with Runner(scheduler=scheduler, workers=workers, label="ipmc tune stability", progress=progress) as run:
        for out in run.map(_stability_run, [seed + k for k in range(int(n_runs))], float(seconds), int(iterations),
                           int(segments), names=[f"seed {seed + k}" for k in range(int(n_runs))]):
            if not out.ok:
                raise out.error  # a run that fails is a failure of the study, as in a serial loop
            runs[out.index] = out.value
    bad = [r["seed"] for r in runs if r["destabilised"]]
    rejected_steps = sum(r["rejected_steps"] for r in runs)
    rejected_runs = sum(r["rejected_steps"] > 0 for r in runs)
    ratios = np.asarray([r["ratio"] for r in runs])
    experiments = [r["experiments"] for r in runs]
    return {"runs": int(n_runs), "seconds_per_record": seconds, "iterations": iterations,
            "destabilised_runs": len(bad), "destabilised_seeds": bad,
            "runs_with_rejected_steps": int(rejected_runs), "rejected_unstable_steps": int(rejected_steps),
            "improvement_ratio": {"min": float(ratios.min()), "median": float(np.median(ratios)),
                                  "max": float(ratios.max())},
            "experiments_per_run": int(max(experiments)),
            "run_seeds": [seed + k for k in range(int(n_runs))], "improvement_ratios": ratios.tolist(),
            "seconds": time.perf_counter() - t0}


def _stability_run(s: int, seconds: float, iterations: int, segments: int) -> dict:
    """One seeded run of `stability_study` (a task: small arguments, the rig built where it runs)."""
    r = reference(seconds)
    rig = make_rig(s, segments)
    tuner = _tuner(rig, r, s).fit(iterations)
    truth = IPMCPlant(rig.model, rig.drifted_params(), dt=DT, output="displacement")
    applied = [h.parameters for h in tuner.history_] + [tuner.controller_.parameters]
    unstable = any(not truth.is_closed_loop_stable(tuner.controller.with_parameters(p)) for p in applied)
    final = rig.run(r, tuner.controller_)
    bounded = bool(np.all(np.isfinite(final.y)) and np.max(np.abs(final.y)) < 10 * np.max(np.abs(r)))
    return {"seed": int(s), "destabilised": bool(unstable or not bounded),
            "rejected_steps": int(sum("rejected_unstable" in h.flags for h in tuner.history_)),
            "ratio": float(tuner.initial_criterion_ / tuner.criterion_), "experiments": int(tuner.experiments_)}
