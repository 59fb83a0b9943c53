"""Shared procedure of the gain-scheduled cases (finger joint, cutting tool).

Tune the controller by classical IFT at several operating amplitudes, fit a
smooth schedule K(amplitude) with cvxpy, find the best single linear
controller over the range, evaluate both on the rig at the tuning amplitudes
and in between, and assemble the `CaseResult`. Criteria are normalised by
the amplitude squared so every operating point weighs alike.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import numpy as np

from ..controllers import Controller, q_filter, q_from_z
from ..criterion import criterion, criterion_gradient
from ..ift import IFTTuner, injection_sensitivities
from ..schedule import GainSchedule, fit_gain_schedule
from ..tuner import criterion_noise, damped_step, output_noise, resolve_random_state
from . import CaseResult, noise_free, tuner_summary, worst_status


def schedule_case(*, case: str, size: str, seed: int, rig, controller: Controller, reference: Callable,
                  amplitudes, evaluate, reference_model, iterations: int, bounds: dict, unit: str,
                  display: Callable = lambda a: a, display_unit: str = "", output_label: str = "y",
                  trust_region: float = 0.5, details: dict | None = None, units: dict | None = None,
                  model=None) -> CaseResult:
    """Run the gain-scheduling procedure and return the case result.

    Parameters
    ----------
    case, size, seed
        Case name, size and rig seed (for the result).
    rig : VirtualRig
        The device rig.
    controller : Controller
        Starting controller (its parameters are scheduled).
    reference : callable
        ``reference(amplitude) -> r`` (one record per operating amplitude).
    amplitudes, evaluate : sequence of float
        Tuning amplitudes and extra evaluation amplitudes in between.
    reference_model : (num, den)
        Desired loop, powers of z.
    iterations : int
        IFT iterations per tuning.
    bounds : dict
        Parameter bounds for IFT.
    unit : str
        Unit of the amplitude (and the controlled output).
    display, display_unit : callable, str, optional
        Conversion of output values for the figures (e.g. rad -> deg).
    output_label : str, optional
        Name of the output in figure titles.
    trust_region : float, optional
        Relative trust region of each IFT step.
    details, units : dict, optional
        Case-specific entries merged into the result.
    model : object, optional
        Model for the stability checks (``is_closed_loop_stable``); default
        the rig's nominal plant.

    Returns
    -------
    CaseResult
    """
    nominal = rig.nominal_plant() if model is None else model
    names = controller.parameter_names
    amps = np.asarray(amplitudes, float)
    tune = lambda r, s: IFTTuner(rig, controller, r, reference_model=reference_model, step_size=1.0,  # noqa: E731
                                 trust_region=trust_region, bounds=bounds, model=nominal, random_state=s).fit(iterations)
    tuners, summaries, per_amp, history = [], [], [], []
    for i, A in enumerate(amps):
        tu = tune(reference(A), seed + i)
        s = tuner_summary(tu, nominal)
        tuners.append(tu)
        summaries.append(s)
        per_amp.append({"amplitude": float(A), "criterion_initial": s["criterion_initial"],
                        "criterion_final": s["criterion_final"],
                        "normalised_initial": s["criterion_initial"] / A**2,
                        "normalised_final": s["criterion_final"] / A**2,
                        "gains": s["controller_final"]["parameters"], "experiments": s["experiments"],
                        "flags": sorted({f for h in s["history"] for f in h["flags"]} - {"final_evaluation"})})
        for h in s["history"]:
            history.append({**h, "iteration": len(history), "amplitude": float(A), "criterion": h["criterion"] / A**2})
    gains = np.array([t.controller_.parameters for t in tuners])
    schedule = fit_gain_schedule(amps, gains, names=names, degree=2, unit=unit)
    # The single controller over the range: one IFT run on a staircase visiting every amplitude.
    stair = tune(np.concatenate([reference(A) for A in amps]), seed + 50)
    summaries.append(tuner_summary(stair, nominal))

    # Evaluation on the rig. The best single controller is the candidate (each amplitude's
    # tuned controller, or the staircase one) with the smallest normalised criterion
    # summed over the evaluation range.
    eval_amps = np.sort(np.concatenate([amps, np.asarray(evaluate, float)]))
    candidates = {f"tuned at {A:g} {unit}": t.controller_ for A, t in zip(amps, tuners)}
    candidates["tuned on the staircase"] = stair.controller_
    scores = {k: [] for k in candidates}
    runs, n_eval = {}, 0
    for A in eval_amps:
        r = reference(A)
        yd = q_filter(*q_from_z(*reference_model), r)
        runs[A] = {"scheduled": rig.run(r, controller.with_parameters(schedule(A))), "r": r, "yd": yd}
        n_eval += 1
        for k, c in candidates.items():
            e = rig.run(r, c)
            n_eval += 1
            runs[A][k] = e
            scores[k].append(criterion(e.y, e.u, yd) / A**2)
    best = min(scores, key=lambda k: sum(scores[k]))
    # The schedule that cannot lose to a constant: IFT on the schedule coefficients over the tuning
    # amplitudes, started from the better (measured on the rig at the tuning amplitudes) of the cvxpy fit
    # and the constant schedule of the best single controller.
    train = np.array([bool(np.any(np.isclose(A, amps))) for A in eval_amps])
    fitted_train = sum(criterion(runs[A]["scheduled"].y, runs[A]["scheduled"].u, runs[A]["yd"]) / A**2
                       for A in eval_amps[train])
    single_train = float(np.sum(np.asarray(scores[best])[train]))
    const = np.zeros_like(schedule.coefficients)
    const[:, 0] = candidates[best].parameters
    start_sched = schedule if fitted_train < single_train else dataclasses.replace(schedule, coefficients=const)
    refined = tune_schedule(rig, controller, start_sched, reference, amps, reference_model, iterations, bounds,
                            nominal, random_state=seed + 70, trust_region=trust_region)
    fitted, schedule = schedule, refined["schedule"]
    # Noise-free evaluation: every controller on the same experiments (a noise-free copy of the rig).
    bench = noise_free(rig)
    comparison, traces = [], {}
    for A in eval_amps:
        r, yd = runs[A]["r"], runs[A]["yd"]
        for label, c in (("scheduled", controller.with_parameters(schedule(A))), ("single", candidates[best]),
                         ("start", controller), ("fitted", controller.with_parameters(fitted(A)))):
            runs[A]["bench " + label] = bench.run(r, c)
    for i, A in enumerate(eval_amps):
        e_s, e_1, r, yd = runs[A]["bench scheduled"], runs[A]["bench single"], runs[A]["r"], runs[A]["yd"]
        e_0, e_f = runs[A]["bench start"], runs[A]["bench fitted"]
        comparison.append({"amplitude": float(A), "tuning_point": bool(train[i]),
                           "scheduled": criterion(e_s.y, e_s.u, yd) / A**2, "single": criterion(e_1.y, e_1.u, yd) / A**2,
                           "start": criterion(e_0.y, e_0.u, yd) / A**2,
                           "fitted_schedule": criterion(e_f.y, e_f.u, yd) / A**2,
                           "scheduled_gains": dict(zip(names, schedule(A).tolist())),
                           "saturated": bool(e_s.saturated or e_1.saturated)})
    for A in (eval_amps[0], eval_amps[-1]):
        e_s, e_1, r, yd = runs[A]["bench scheduled"], runs[A]["bench single"], runs[A]["r"], runs[A]["yd"]
        t = np.arange(r.size) * rig.dt
        traces[f"{output_label}, amplitude {display(A):.3g} {display_unit}"] = {
            "t": t, "ylabel": f"{output_label} [{display_unit}]",
            "series": {"reference": display(r), "desired": display(yd),
                       "scheduled": display(e_s.y), "best single": display(e_1.y)}}
    J_sched = float(sum(c["scheduled"] for c in comparison))
    J_single = float(sum(c["single"] for c in comparison))
    loses = [c["amplitude"] for c in comparison if c["scheduled"] > c["single"]]
    sums = lambda key, sel: float(sum(c[key] for c in comparison if sel(c)))  # noqa: E731
    row = lambda name, key: {"name": name, "J_sum_all": sums(key, lambda c: True),  # noqa: E731
                             "J_sum_tuning_points": sums(key, lambda c: c["tuning_point"]),
                             "J_sum_in_between": sums(key, lambda c: not c["tuning_point"]),
                             "J_worst": max(c[key] for c in comparison)}
    case_comparison = {"evaluation": f"(J / amplitude^2 summed over {len(eval_amps)} amplitudes, "
                                     f"{int(train.sum())} of them tuning points)",
                       "tuned": row("gain schedule (IFT on its coefficients)", "scheduled"),
                       "alternative": row(f"best single {type(controller).__name__} ({best})", "single"),
                       "start": row(f"start {type(controller).__name__}", "start"),
                       "fitted_schedule": row("cvxpy fit to the per-amplitude gains", "fitted_schedule"),
                       "schedule_loses_at": loses}
    grid = np.linspace(amps[0], amps[-1], 21)
    Kg = schedule(grid)
    scale = np.max(np.abs(Kg), axis=0)
    scale[scale == 0] = 1.0
    traces["gain schedule K(amplitude) / max"] = {
        "t": display(grid), "xlabel": f"amplitude [{display_unit}]", "ylabel": "gain / its maximum",
        "series": {f"{n} (max {scale[i]:.3g})": Kg[:, i] / scale[i] for i, n in enumerate(names)}}
    out_details = dict(details or {})
    out_details.update({
        "amplitudes": amps.tolist(), "amplitude_unit": unit, "per_amplitude": per_amp,
        "schedule": schedule.to_dict(), "fitted_schedule": fitted.to_dict(),
        "schedule_tuning": {k: refined[k] for k in ("experiments", "status", "criterion_initial", "criterion_final",
                                                      "history")},
        "schedule_tuning_start": "cvxpy fit" if start_sched is fitted else f"constant: {best}",
        "single": {"best": best, "gains": dict(zip(names, candidates[best].parameters.tolist())),
                   "candidates_sum_normalised": {k: float(sum(v)) for k, v in scores.items()},
                   "staircase_tuning": {"experiments": stair.experiments_,
                                        "criterion_initial": stair.initial_criterion_,
                                        "criterion_final": stair.criterion_}},
        "comparison": {"per_amplitude": comparison, "sum_normalised_scheduled": J_sched,
                       "sum_normalised_single": J_single, "single_over_scheduled": J_single / J_sched,
                       "schedule_loses_at": loses, "noise_free": True,
                       "rig_experiments_choosing_the_single": n_eval,
                       "evaluation_experiments": 4 * len(eval_amps)},
    })
    sat = [h["iteration"] for h in history if "saturated" in h["flags"]]
    labels = [f"tuning at {A:g} {unit}" for A in amps] + ["staircase tuning"]
    out_details["saturated_tunings"] = [lab for lab, s in zip(labels, summaries) if s["saturated"]]
    stable = all(nominal.is_closed_loop_stable(controller.with_parameters(schedule(A))) for A in grid)
    status, message = worst_status(summaries)
    if refined["status"] == "stalled" and status != "stalled":
        status, message = "stalled", "schedule tuning stalled: no admissible or better step"
    return CaseResult(case=case, size=size, seed=seed,
                      criterion_initial=float(sum(p["normalised_initial"] for p in per_amp)),
                      criterion_final=float(sum(p["normalised_final"] for p in per_amp)),
                      experiments=int(sum(s["experiments"] for s in summaries)) + n_eval + refined["experiments"],
                      closed_loop_stable=bool(stable), applied_stable=all(s["applied_stable"] for s in summaries),
                      rejected_iterations=sum(s["rejected_iterations"] for s in summaries),
                      unstable_iterations=sum(s["unstable_iterations"] for s in summaries),
                      saturated=bool(sat) or any(s["saturated"] for s in summaries), saturated_iterations=sat,
                      controller_initial=controller.to_dict(),
                      controller_final={"type": f"gain-scheduled {type(controller).__name__}",
                                        "schedule": schedule.to_dict(),
                                        "parameters": dict(zip(names, schedule(amps[-1]).tolist()))},
                      history=history, details=out_details, traces=traces, status=status, status_message=message,
                      comparison=case_comparison,
                      units=units or {"output": unit, "criterion": "1 (J / amplitude^2, summed over amplitudes)"})


def tune_schedule(rig, controller: Controller, schedule: GainSchedule, reference: Callable, amplitudes,
                  reference_model, iterations: int, bounds: dict, model, random_state=None,
                  trust_region: float = 0.5, patience: int = 3):
    """Tune the coefficients of a gain schedule directly by IFT over the amplitude set.

    The criterion is the sum over the amplitudes of ``J_A(K(A)) / A^2`` (the
    comparison's own criterion); with ``K(A) = sum_j c_j s(A)^j`` its gradient
    and Gauss-Newton matrix are ``sum_A s^j g_A / A^2`` and
    ``sum_A (s s^T) kron R_A / A^2``, where g_A, R_A come from the normal and
    input-injection experiments at each amplitude (`tuning.ift.injection_sensitivities`).
    The step is the damped Gauss-Newton step of `tuning.tuner`; a proposal
    whose gains leave the bounds or destabilise the model anywhere on a grid
    over the range costs no experiment; a rise of the summed criterion beyond
    its noise level sends the tuner back with more damping. Started from a
    constant schedule (a single controller), it can therefore only end at a
    schedule at least as good as that controller on the tuning amplitudes, up
    to the measurement noise.

    Parameters
    ----------
    rig : plant
        ``run(reference, controller, rng=..., experiment=...)``.
    controller : Controller
        Fixes the structure.
    schedule : GainSchedule
        Starting schedule (its coefficients are tuned).
    reference : callable
        ``reference(A) -> r``.
    amplitudes : sequence of float
        Tuning amplitudes.
    reference_model : (num, den)
        Desired loop in powers of z.
    iterations : int
        Gradient iterations.
    bounds : dict
        ``{name: (lo, hi)}`` bounds on the scheduled gains.
    model : object
        ``is_closed_loop_stable(controller)`` (the nominal model).
    random_state : int or Generator, optional
        Noise source of the rig's experiments.
    trust_region : float, optional
        Largest relative change of any scheduled gain per step.
    patience : int, optional
        Consecutive rejected steps before the tuning stops as stalled.

    Returns
    -------
    dict
        ``schedule`` (GainSchedule), ``history`` (list of dict), ``experiments``,
        ``status``, ``criterion_initial``, ``criterion_final``.
    """
    rng = resolve_random_state(random_state, owner="tune_schedule")
    names = controller.parameter_names
    amps = np.asarray(amplitudes, float)
    lo_a, hi_a = schedule.amplitude_range
    deg = schedule.degree
    basis = lambda a: np.power.outer(np.atleast_1d((np.clip(a, lo_a, hi_a) - lo_a) / (hi_a - lo_a)),  # noqa: E731
                                     np.arange(deg + 1))
    lo = np.array([bounds.get(n, (-np.inf, np.inf))[0] for n in names])
    hi = np.array([bounds.get(n, (-np.inf, np.inf))[1] for n in names])
    grid = np.linspace(lo_a, hi_a, 11)
    refs = {float(A): reference(A) for A in amps}
    yds = {A: q_filter(*q_from_z(*reference_model), r) for A, r in refs.items()}
    count = [0]

    def run(r, c, kind):
        count[0] += 1
        return rig.run(r, c, rng=rng, experiment=kind)

    def measure(coef, with_gradient):
        J, var, g, R = 0.0, 0.0, 0.0, 0.0
        for A, r in refs.items():
            c = controller.with_parameters(basis(A)[0] @ coef.T)
            e1 = run(r, c, "normal")
            w = 1.0 / A ** 2
            J += w * criterion(e1.y, e1.u, yds[A])
            var += (w * criterion_noise(e1.y - yds[A], output_noise(e1.y))) ** 2
            if with_gradient:
                dy, du, _ = injection_sensitivities(run, c, r, e1)
                cg = criterion_gradient(e1.y, e1.u, yds[A], dy, du)
                phi = basis(A)[0]
                # coefficient order: (gain i, power j) -> i * (deg + 1) + j, as coef.ravel()
                g = g + w * np.kron(cg.gradient, phi)
                R = R + w * np.kron(cg.gauss_newton, np.outer(phi, phi))
        return J, np.sqrt(var), g, R

    def admissible(coef):
        K = basis(grid) @ coef.T
        if np.any(K < lo - 1e-12) or np.any(K > hi + 1e-12):
            return "rejected_bounds"
        if not all(model.is_closed_loop_stable(controller.with_parameters(k)) for k in K):
            return "rejected_unstable"
        return None

    def propose(coef, g, R, gamma, mu, flags):
        for _ in range(9):
            d = damped_step(g, R, gamma, mu, -np.inf * np.ones(g.size), np.inf * np.ones(g.size))
            D = d.reshape(coef.shape)
            K0, dK = basis(grid) @ coef.T, basis(grid) @ D.T
            lim = trust_region * np.maximum(np.abs(K0), 1e-12)
            shrink = min(1.0, float(np.min(lim / np.maximum(np.abs(dK), 1e-300))))
            cand = coef + shrink * D
            why = admissible(cand)
            if why is None:
                return cand, mu
            if why not in flags:
                flags.append(why)
            mu = max(10.0 * mu, 1e-3)
        return None, mu

    coef = np.asarray(schedule.coefficients, float).copy()
    J, sJ, g, R = measure(coef, True)
    J0 = J
    acc = (coef, J, sJ, g, R)
    history = [{"iteration": 0, "criterion": J, "experiments_total": count[0], "flags": [],
                "coefficients": coef.tolist()}]
    gamma, mu, fails, status, best = 1.0, 0.0, 0, "max_iterations", J
    for it in range(1, iterations + 1):
        flags: list = []
        cand, mu = propose(acc[0], acc[3], acc[4], gamma, mu, flags)
        if cand is None:
            status = "stalled"
            flags.append("step_rejected")
            history.append({"iteration": it, "criterion": acc[1], "experiments_total": count[0], "flags": flags,
                            "coefficients": acc[0].tolist()})
            break
        J, sJ, g, R = measure(cand, it < iterations)
        # Against the best accepted value, not the last: steps each within the noise must not add up to a rise.
        if J > best + 2.0 * np.hypot(sJ, acc[2]):
            flags.append("backtracked")
            fails += 1
            gamma, mu = max(0.5 * gamma, 1e-3), max(10.0 * mu, 1e-3)
            if fails >= patience:
                status = "stalled"
        else:
            fails, gamma, mu = 0, 1.0, (0.0 if mu <= 1e-3 else mu / 10.0)
            best = min(best, J)
            if it < iterations:
                acc = (cand, J, sJ, g, R)
            else:
                acc = (cand, J, sJ, acc[3], acc[4])
        history.append({"iteration": it, "criterion": J, "criterion_noise": sJ, "experiments_total": count[0],
                        "flags": flags, "coefficients": cand.tolist()})
        if status == "stalled":
            break
    tuned = dataclasses.replace(schedule, coefficients=acc[0], status=f"IFT-tuned ({status})")
    return {"schedule": tuned, "history": history, "experiments": count[0], "status": status,
            "criterion_initial": J0, "criterion_final": acc[1]}
