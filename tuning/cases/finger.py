"""Case `finger`: gain-scheduled PID of the rotary finger joint.

Mechanics: `design.finger_joint.FingerJoint` (the strip's large-deflection
tip drives a lever of arm r_j = 4 mm about the joint; joint spring, damping,
finger inertia; ``y = r_j sin(phi)``), closed through the strip's own
time-stepping scheme by its ``step_function``. The joint angle phi is
measured (0.2 mrad encoder noise, 50 Hz). The voltage-to-angle gain falls
from about 14.5 deg/V near rest to about 10 deg/V at 40 deg (the strip
curls, the lever's sine flattens), so one linear PID cannot be best at every
amplitude.

Procedure: classical IFT of a PID for steps of several amplitudes (the
scheduling variable is the commanded step amplitude), a smooth schedule
K(amplitude) through the tuned gains (`tuning.schedule.fit_gain_schedule`,
cvxpy: quadratic, monotone, positive), and the best single linear PID over
the range: among the PIDs tuned at each amplitude and one tuned by IFT on a
staircase reference visiting every amplitude, the one with the smallest
criterion summed over the range. All are evaluated on the rig at the tuning
amplitudes and in between, the criterion per amplitude normalised by the
amplitude squared.
"""

from __future__ import annotations

from functools import lru_cache

import casadi as ca
import numpy as np

import ipmc_opt
from ipmc_opt import PARAM_NAMES, InputError

from ..controllers import PID, q_filter, q_from_z
from ..criterion import criterion
from ..ift import IFTTuner
from ..rig import VirtualRig
from ..schedule import fit_gain_schedule
from . import CaseResult, tuner_summary

DT = 0.02                 # sampling period [s] (50 Hz)
LEVER_ARM = 4e-3          # lever arm r_j [m]: short, so the lever's sine makes the gain fall with phi
RAMP = 0.6                # duration of the smoothed reference step [s]
TF = 0.1                  # derivative filter time constant [s] (limits the derivative kick on steps)
NOISE = 2e-4              # encoder noise [rad]
TAU_D = 0.25              # desired closed-loop time constant [s]
START = (1.0, 4.0, 0.0)   # starting PID: kp [V/rad], ki [V/(rad s)], kd [V s/rad]
BOUNDS = {"kp": (0.0, 50.0), "ki": (0.0, 200.0), "kd": (0.0, 2.0)}
SIZES = {"ci": {"amplitudes": (0.1, 0.35, 0.6), "evaluate": (0.225, 0.475), "seconds": 3.0, "iterations": 5,
                "segments": 6},
         "full": {"amplitudes": (0.1, 0.2, 0.3, 0.4, 0.5, 0.6), "evaluate": (0.15, 0.25, 0.35, 0.45, 0.55),
                  "seconds": 4.0, "iterations": 8, "segments": 8}}


class FingerMechanism:
    """The finger joint of `design.finger_joint` as a `tuning.rig.Mechanism` (output: phi [rad]).

    Parameters
    ----------
    joint : design.finger_joint.FingerJoint
        The joint; its strip must have the rig model's number of segments.

    Notes
    -----
    The joint's mechanism constants (lever arm, joint stiffness, ...) are
    fixed for a device and enter the plant graph as constants; the graphs are
    cached per constant set and model size. Strip parameters, geometry and
    dt remain inputs (``theta``), so drift and perturbation flow through.
    """

    name = "joint_angle"
    unit = "rad"

    def __init__(self, joint) -> None:
        self.joint = joint
        self.key = ("finger", tuple(float(v) for v in joint.m_vector), bool(joint.large_deflection))

    def __repr__(self) -> str:
        return f"FingerMechanism({self.joint!r})"

    def plant_functions(self, model: ipmc_opt.IPMCModel) -> tuple[ca.Function, ca.Function]:
        """Step ``(x, u, theta) -> x_next`` and output ``(x, theta) -> phi`` of strip + finger.

        Parameters
        ----------
        model : ipmc_opt.IPMCModel

        Returns
        -------
        step, output : casadi.Function
        """
        if model.n != self.joint.strip.n_segments:
            raise InputError(f"the finger's strip has {self.joint.strip.n_segments} segments but the rig model "
                             f"has {model.n}; build both with the same n_segments")
        return _finger_functions(self.key, self.joint)


_FINGER_CACHE: dict = {}


def _finger_functions(key, joint):
    k = key + (joint.strip.n_segments, joint.strip.model.newton_iterations)
    if k not in _FINGER_CACHE:
        step = joint.step_function()
        x = ca.SX.sym("x", step.size1_in(0))
        u = ca.SX.sym("u")
        th = ca.SX.sym("theta", len(PARAM_NAMES) + 6)
        p, g, dt = th[:13], th[13:18], th[18]
        m = ca.DM(joint.m_vector)
        xn, _ = step(x, u, m, p, g, dt)
        _, y0 = step(x, 0.0, m, p, g, dt)  # y[0] = phi is a state: independent of u
        _FINGER_CACHE[k] = (ca.Function("finger_plant_step", [x, u, th], [xn], ["x", "u", "theta"], ["x_next"]),
                            ca.Function("finger_plant_output", [x, th], [y0[0]], ["x", "theta"], ["y"]))
    return _FINGER_CACHE[k]


def make_joint(segments: int = 6):
    """The finger joint of the case (design.finger_joint defaults, reference strip).

    Parameters
    ----------
    segments : int, optional
        Strip segments.

    Returns
    -------
    design.finger_joint.FingerJoint
    """
    from design.finger_joint import FingerJoint
    from design.strip import StripActuator

    return FingerJoint(StripActuator(n_segments=segments), lever_arm=LEVER_ARM)


def make_rig(seed: int, segments: int = 6) -> VirtualRig:
    """The finger rig: strip + finger joint, joint angle measured at 50 Hz.

    Parameters
    ----------
    seed : int
    segments : int, optional

    Returns
    -------
    VirtualRig
    """
    return VirtualRig(ipmc_opt.IPMCModel(n_segments=segments), dt=DT,
                      mechanism=FingerMechanism(make_joint(segments)), noise_std=NOISE, seed=seed)


def step_reference(amplitude: float, seconds: float) -> np.ndarray:
    """Smoothed step of ``amplitude`` [rad]: a cosine ramp from 0.1 s over `RAMP` s, ``seconds`` long.

    The ramp keeps the drive off its limit (a bare step kicks the P and D
    terms beyond 3 V at large amplitudes, and saturation breaks the IFT
    identities).
    """
    t = np.arange(int(round(seconds / DT))) * DT
    s = np.clip((t - 0.1) / RAMP, 0.0, 1.0)
    return float(amplitude) * 0.5 * (1 - np.cos(np.pi * s))


def staircase(amplitudes, seconds: float) -> np.ndarray:
    """Smoothed steps up to each amplitude and back to 0 in turn (the single-PID tuning reference)."""
    return np.concatenate([step_reference(a, seconds) for a in amplitudes])


def reference_model(dt: float = DT, tau: float = TAU_D):
    """First-order desired loop (1 - a)/(z - a), a = exp(-dt/tau), powers of z."""
    a = float(np.exp(-dt / tau))
    return [1.0 - a], [1.0, -a]


def _tune(rig, r, seed, iterations, start=START) -> IFTTuner:
    return IFTTuner(rig, PID(*start, dt=DT, tf=TF), r, reference_model=reference_model(), step_size=1.0,
                    trust_region=0.5, bounds=BOUNDS, model=rig.nominal_plant(), seed=seed).fit(iterations)


def run(size: str = "ci", seed: int = 0) -> CaseResult:
    """Tune at several amplitudes, fit the schedule, compare with the best single PID.

    Parameters
    ----------
    size : {"ci", "full"}
    seed : int

    Returns
    -------
    CaseResult
        Criterion: sum over the tuning amplitudes of J/A^2 (starting PID ->
        tuned PID at each amplitude). ``details`` has the schedule and the
        scheduled-vs-single comparison.
    """
    cfg = SIZES[size]
    rig = make_rig(seed, cfg["segments"])
    nominal = rig.nominal_plant()
    amps = np.asarray(cfg["amplitudes"], float)
    tuners, summaries, per_amp, history = [], [], [], []
    experiments = 0
    for i, A in enumerate(amps):
        tu = _tune(rig, step_reference(A, cfg["seconds"]), seed + i, cfg["iterations"])
        tuners.append(tu)
        s = tuner_summary(tu, nominal)
        summaries.append(s)
        experiments += s["experiments"]
        per_amp.append({"amplitude_rad": A, "criterion_initial": s["criterion_initial"],
                        "criterion_final": s["criterion_final"],
                        "normalised_initial": s["criterion_initial"] / A**2,
                        "normalised_final": s["criterion_final"] / A**2,
                        "gains": s["controller_final"]["parameters"], "experiments": s["experiments"],
                        "flags": sorted({f for h in s["history"] for f in h["flags"]} - {"final_evaluation"})})
        for h in s["history"]:
            history.append({**h, "amplitude_rad": A, "criterion": h["criterion"] / A**2})
    gains = np.array([t.controller_.parameters for t in tuners])
    schedule = fit_gain_schedule(amps, gains, names=PID.parameter_names, degree=2, unit="rad")
    single_tuner = _tune(rig, staircase(amps, cfg["seconds"]), seed + 50, cfg["iterations"])
    experiments += single_tuner.experiments_
    single = single_tuner.controller_

    # Evaluation on the rig at the tuning amplitudes and in between. The best single
    # linear PID is the candidate (each amplitude's tuned PID, and the one tuned on the
    # staircase) with the smallest normalised criterion summed over the range.
    eval_amps = np.sort(np.concatenate([amps, np.asarray(cfg["evaluate"], float)]))
    proto = tuners[0].controller_
    yd_of = lambda r: q_filter(*q_from_z(*reference_model()), r)  # noqa: E731
    candidates = {f"tuned at {A:g} rad": t.controller_ for A, t in zip(amps, tuners)}
    candidates["tuned on the staircase"] = single_tuner.controller_
    scores = {k: [] for k in candidates}
    comparison, traces_y, n_eval = [], {}, 0
    t = np.arange(int(round(cfg["seconds"] / DT))) * DT
    runs = {}
    for A in eval_amps:
        r = step_reference(A, cfg["seconds"])
        yd = yd_of(r)
        e_s = rig.run(r, proto.with_parameters(schedule(A)))
        n_eval += 1
        runs[A] = {"scheduled": e_s}
        for k, c in candidates.items():
            e = rig.run(r, c)
            n_eval += 1
            runs[A][k] = e
            scores[k].append(criterion(e.y, e.u, yd) / A**2)
    best = min(scores, key=lambda k: sum(scores[k]))
    single = candidates[best]
    for i, A in enumerate(eval_amps):
        r = step_reference(A, cfg["seconds"])
        yd = yd_of(r)
        e_s, e_1 = runs[A]["scheduled"], runs[A][best]
        comparison.append({"amplitude_rad": float(A), "tuning_point": bool(np.any(np.isclose(A, amps))),
                           "scheduled": criterion(e_s.y, e_s.u, yd) / A**2, "single": scores[best][i],
                           "scheduled_gains": dict(zip(PID.parameter_names, schedule(A).tolist())),
                           "saturated": bool(e_s.saturated or e_1.saturated)})
        if A in (eval_amps[0], eval_amps[-1]):
            traces_y[f"joint angle, step {np.degrees(A):.0f} deg [deg]"] = {
                "t": t, "ylabel": "phi [deg]",
                "series": {"reference": np.degrees(r), "desired": np.degrees(yd),
                           "scheduled PID": np.degrees(e_s.y), "best single PID": np.degrees(e_1.y)}}
    J_sched = float(sum(c["scheduled"] for c in comparison))
    J_single = float(sum(c["single"] for c in comparison))
    grid = np.linspace(amps[0], amps[-1], 21)
    traces = dict(traces_y)
    traces["gain schedule (markers: tuned gains)"] = {
        "t": np.degrees(grid), "xlabel": "step amplitude [deg]", "ylabel": "gain (kd x10)",
        "series": {"kp(A)": schedule(grid)[:, 0], "ki(A)/10": schedule(grid)[:, 1] / 10,
                   "kd(A) x10": 10 * schedule(grid)[:, 2]}}
    details = {
        "amplitudes_rad": amps.tolist(), "dt_s": DT, "noise_std_rad": NOISE, "desired_time_constant_s": TAU_D,
        "joint": {"lever_arm_m": rig.mechanism.joint.lever_arm,
                  "gain_deg_per_V_at": {f"{v:g} V": float(np.degrees(g)) for v, g in
                                        zip((0.5, 1.5, 3.0), rig.mechanism.joint.equilibrium(np.array([0.5, 1.5, 3.0])).gain)}},
        "per_amplitude": per_amp,
        "schedule": schedule.to_dict(),
        "single_pid": {"best": best, "gains": dict(zip(PID.parameter_names, single.parameters.tolist())),
                       "candidates_sum_normalised": {k: float(sum(v)) for k, v in scores.items()},
                       "staircase_tuning": {"experiments": single_tuner.experiments_,
                                            "criterion_initial": single_tuner.initial_criterion_,
                                            "criterion_final": single_tuner.criterion_}},
        "comparison": {"per_amplitude": comparison, "sum_normalised_scheduled": J_sched,
                       "sum_normalised_single": J_single, "single_over_scheduled": J_single / J_sched,
                       "evaluation_experiments": n_eval},
    }
    sat = [h["iteration"] for h in history if "saturated" in h["flags"]]
    summaries.append(tuner_summary(single_tuner, nominal))
    applied = all(s["applied_stable"] for s in summaries)
    rejected = sum(s["rejected_iterations"] for s in summaries)
    unstable = sum(s["unstable_iterations"] for s in summaries)
    stable = all(nominal.is_closed_loop_stable(proto.with_parameters(schedule(A))) for A in grid)
    return CaseResult(case="finger", size=size, seed=seed,
                      criterion_initial=float(sum(p["normalised_initial"] for p in per_amp)),
                      criterion_final=float(sum(p["normalised_final"] for p in per_amp)),
                      experiments=experiments, closed_loop_stable=bool(stable), applied_stable=applied,
                      rejected_iterations=rejected, unstable_iterations=unstable, saturated=bool(sat),
                      saturated_iterations=sat, controller_initial=tuners[0].controller.to_dict(),
                      controller_final={"type": "gain-scheduled PID", "schedule": schedule.to_dict(),
                                        "parameters": dict(zip(PID.parameter_names, schedule(amps[-1]).tolist()))},
                      history=history, details=details, traces=traces,
                      units={"output": "rad", "criterion": "1 (J / amplitude^2, summed over amplitudes)"})
