"""Shared procedure of the gain-scheduled cases (finger joint, cutting tool).

Tune the controller by classical IFT at several operating amplitudes, fit a
smooth schedule K(amplitude) with cvxpy, find the best single linear
controller over the range, evaluate both on the rig at the tuning amplitudes
and in between, and assemble the `CaseResult`. Criteria are normalised by
the amplitude squared so every operating point weighs alike.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from ..controllers import Controller, q_filter, q_from_z
from ..criterion import criterion
from ..ift import IFTTuner
from ..schedule import fit_gain_schedule
from . import CaseResult, tuner_summary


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
    comparison, traces = [], {}
    for i, A in enumerate(eval_amps):
        e_s, e_1, r, yd = runs[A]["scheduled"], runs[A][best], runs[A]["r"], runs[A]["yd"]
        comparison.append({"amplitude": float(A), "tuning_point": bool(np.any(np.isclose(A, amps))),
                           "scheduled": criterion(e_s.y, e_s.u, yd) / A**2, "single": scores[best][i],
                           "scheduled_gains": dict(zip(names, schedule(A).tolist())),
                           "saturated": bool(e_s.saturated or e_1.saturated)})
        if A in (eval_amps[0], eval_amps[-1]):
            t = np.arange(r.size) * rig.dt
            traces[f"{output_label}, amplitude {display(A):.3g} {display_unit}"] = {
                "t": t, "ylabel": f"{output_label} [{display_unit}]",
                "series": {"reference": display(r), "desired": display(yd),
                           "scheduled": display(e_s.y), "best single": display(e_1.y)}}
    J_sched = float(sum(c["scheduled"] for c in comparison))
    J_single = float(sum(c["single"] for c in comparison))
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
        "schedule": schedule.to_dict(),
        "single": {"best": best, "gains": dict(zip(names, candidates[best].parameters.tolist())),
                   "candidates_sum_normalised": {k: float(sum(v)) for k, v in scores.items()},
                   "staircase_tuning": {"experiments": stair.experiments_,
                                        "criterion_initial": stair.initial_criterion_,
                                        "criterion_final": stair.criterion_}},
        "comparison": {"per_amplitude": comparison, "sum_normalised_scheduled": J_sched,
                       "sum_normalised_single": J_single, "single_over_scheduled": J_single / J_sched,
                       "evaluation_experiments": n_eval},
    })
    sat = [h["iteration"] for h in history if "saturated" in h["flags"]]
    labels = [f"tuning at {A:g} {unit}" for A in amps] + ["staircase tuning"]
    out_details["saturated_tunings"] = [lab for lab, s in zip(labels, summaries) if s["saturated"]]
    stable = all(nominal.is_closed_loop_stable(controller.with_parameters(schedule(A))) for A in grid)
    return CaseResult(case=case, size=size, seed=seed,
                      criterion_initial=float(sum(p["normalised_initial"] for p in per_amp)),
                      criterion_final=float(sum(p["normalised_final"] for p in per_amp)),
                      experiments=int(sum(s["experiments"] for s in summaries)),
                      closed_loop_stable=bool(stable), applied_stable=all(s["applied_stable"] for s in summaries),
                      rejected_iterations=sum(s["rejected_iterations"] for s in summaries),
                      unstable_iterations=sum(s["unstable_iterations"] for s in summaries),
                      saturated=bool(sat) or any(s["saturated"] for s in summaries), saturated_iterations=sat,
                      controller_initial=controller.to_dict(),
                      controller_final={"type": f"gain-scheduled {type(controller).__name__}",
                                        "schedule": schedule.to_dict(),
                                        "parameters": dict(zip(names, schedule(amps[-1]).tolist()))},
                      history=history, details=out_details, traces=traces,
                      units=units or {"output": unit, "criterion": "1 (J / amplitude^2, summed over amplitudes)"})
