"""Case `manipulator2d`: the two-axis micromanipulator tracking a 2-D tool-tip path.

Mechanics: both axes of the designed manipulator (`design.micromanipulator.ManipulatorAxes`
from a design file of ``ipmc design manipulator``; default the shipped default
design): two push-pull strip pairs, each on its lever of the designed arm and
flexure hinge, the tool of the designed length on the gimbal. Each axis has
its own strips, so each axis is its own virtual rig (strip perturbation and
noise seeded apart: the two strip pairs differ as two real pairs would).

Axis coupling (from the model): none in the actuation. The levers, hinges
and strips of the two axes are separate and the lever is quasi-static, so
beta_1 depends on V_1 only and beta_2 on V_2 only (``details["coupling"]``
measures the effect of V_2 on beta_1 on the nominal device: exactly 0). The
axes couple only in the tool-tip kinematics ``x = l sin b1``,
``y = l sin b2 cos b1``, which the reference inverts exactly
(`ManipulatorAxes.path_angles`): the tip path is turned into one angle
reference per axis.

Path: a square, then a circle, in the tool-tip plane, of half-side and
radius 60 % of the tip travel the specification's range gives
(``l sin(range)``; the design meets the range at exactly the drive limit, so
the controllers keep 40 % of the drive for transients and disturbances),
each traversed in `LAP` seconds.

Control: one 2-DOF PID (`PID2DOF`: kp, ki, kd, set-point weights b, c) per
axis, tuned by classical IFT on that axis's own angle reference against a
first-order reference model, starting from the loop gains of the
`manipulator` case. The result reports, for the start and the tuned
controllers run together on the path: the tool-tip path error (RMS and
maximum of the Euclidean distance between the reached and the desired tip
position) and the worst axis's angle error, with the x-y plot of the
reference against the response.
"""

from __future__ import annotations

import numpy as np

from ipmc_opt import InputError

from ..controllers import PID2DOF, q_filter, q_from_z
from ..criterion import criterion
from ..ift import IFTTuner
from . import CaseResult, tuner_summary
from ._references import first_order_model
from .manipulator import DT, NOISE, TF, loop_constants, make_rig

__all__ = ["LAP", "FRACTION", "TAU_D", "SIZES", "reference_model", "tip_path", "run"]

LAP = 4.0                   # time per lap of each shape [s]
FRACTION = 0.6              # path size as a fraction of the tip travel of the spec's range
TAU_D = 0.15                # desired angle response time constant [s]
SIZES = {"ci": {"iterations": 5, "segments": 6}, "full": {"iterations": 12, "segments": 8}}


def reference_model(dt: float = DT, tau: float = TAU_D):
    """First-order desired angle response, powers of z."""
    return first_order_model(dt, tau)


def tip_path(half_size: float, lap: float = LAP, dt: float = DT) -> tuple[np.ndarray, np.ndarray]:
    """A square then a circle in the tip plane [m], each one lap of ``lap`` seconds, from the centre.

    The tip first moves from the centre to the square's corner along a
    cosine ramp (half a lap), goes round the square at constant speed, moves
    to the circle's start and goes round the circle.

    Parameters
    ----------
    half_size : float
        Half-side of the square and radius of the circle [m].
    lap, dt : float
        Lap time and sampling period [s].

    Returns
    -------
    x, y : ndarray
    """
    h = float(half_size)
    n_ramp, n_lap = int(round(0.5 * lap / dt)), int(round(lap / dt))
    s = 0.5 * (1 - np.cos(np.pi * np.arange(n_ramp) / n_ramp))
    x0, y0 = h * s, -h * s                             # centre -> corner (h, -h)
    q = np.arange(n_lap) / n_lap * 4                    # square: (h,-h) -> (h,h) -> (-h,h) -> (-h,-h) -> (h,-h)
    corners = np.array([[h, -h], [h, h], [-h, h], [-h, -h], [h, -h]])
    k = np.minimum(q.astype(int), 3)
    f = (q - k)[:, None]
    sq = corners[k] * (1 - f) + corners[k + 1] * f
    s2 = 0.5 * (1 - np.cos(np.pi * np.arange(n_ramp) / n_ramp))
    x1, y1 = h + 0 * s2, -h + h * s2                    # (h, -h) -> (h, 0), the circle's start
    a = 2 * np.pi * np.arange(n_lap) / n_lap
    x = np.concatenate([x0, sq[:, 0], x1, h * np.cos(a), [h]])
    y = np.concatenate([y0, sq[:, 1], y1, h * np.sin(a), [0.0]])
    return x, y


def run(size: str = "ci", seed: int = 0, design: dict | None = None) -> CaseResult:
    """Tune one 2-DOF PID per axis by IFT and track the square-and-circle path with both.

    Parameters
    ----------
    size : {"ci", "full"}
    seed : int
        Seed of axis 1's rig; axis 2 uses ``seed + 1``.
    design : dict, optional
        Manipulator design record (default: the shipped one).

    Returns
    -------
    CaseResult
        Criterion: the sum over both axes of the angle-tracking criterion on
        the path (start -> tuned); ``details["path"]`` has the tip path error
        and the worst-axis error of the start and the tuned controllers.
    """
    from design.pipeline import default_design, device_from_design

    cfg = SIZES[size]
    d = default_design("manipulator") if design is None else design
    both = device_from_design(d, "manipulator", n_segments=cfg["segments"], axes=2)
    try:
        range_rad = float(d["sampled_device"]["requirements"]["range"])
    except (KeyError, TypeError, ValueError):
        raise InputError("the manipulator design file lacks sampled_device.requirements.range; write it with "
                         "`ipmc design manipulator --out FILE`") from None
    half = FRACTION * both.tool_length * np.sin(range_rad)
    x_ref, y_ref = tip_path(half)
    betas = both.path_angles(x_ref, y_ref)
    rigs = [make_rig(seed + i, cfg["segments"], design=d) for i in range(2)]
    yd_model = q_from_z(*reference_model())
    tuners, starts, finals, sums = [], [], [], []
    for rig, beta in zip(rigs, betas):
        start, bounds, weight_u = loop_constants(rig.device)
        c0 = PID2DOF(*start, b=1.0, c=0.0, dt=DT, tf=TF)
        t = IFTTuner(rig, c0, beta, reference_model=reference_model(), step_size=1.0, trust_region=1.0,
                     bounds=bounds, model=rig.nominal_plant(), weight_u=weight_u, random_state=seed).fit(cfg["iterations"])
        tuners.append(t)
        starts.append(c0)
        finals.append(t.controller_)
        sums.append(tuner_summary(t, rig.nominal_plant()))

    def track(ctrls):
        runs = [rig.run(beta, c) for rig, beta, c in zip(rigs, betas, ctrls)]
        b_true = [e.y_true for e in runs]
        x, y = both_tip(b_true)
        yd = [q_filter(*yd_model, beta) for beta in betas]
        xd, ydp = both_tip(yd)
        dist_ref = np.hypot(x - x_ref, y - y_ref)
        dist_des = np.hypot(x - xd, y - ydp)
        axis_rms = [float(np.sqrt(np.mean((bt - beta) ** 2))) for bt, beta in zip(b_true, betas)]
        axis_max = [float(np.max(np.abs(bt - beta))) for bt, beta in zip(b_true, betas)]
        J = [criterion(e.y, e.u, ydi) for e, ydi in zip(runs, yd)]
        return {"path_error_rms_m": float(np.sqrt(np.mean(dist_ref**2))), "path_error_max_m": float(dist_ref.max()),
                "path_error_vs_desired_rms_m": float(np.sqrt(np.mean(dist_des**2))),
                "worst_axis": int(np.argmax(axis_rms)) + 1, "worst_axis_error_rms_rad": max(axis_rms),
                "worst_axis_error_max_rad": max(axis_max), "axis_error_rms_rad": axis_rms,
                "criterion_per_axis": J, "saturated": any(e.saturated for e in runs),
                "max_voltage_V": [float(np.max(np.abs(e.u_applied))) for e in runs], "x": x, "y": y}

    def both_tip(b):
        from design.micromanipulator import tip_position

        return tip_position(np.asarray(b[0]), np.asarray(b[1]), both.tool_length)

    before, after = track(starts), track(finals)
    # Coupling from the model: drive axis 2 hard and see whether axis 1 moves (it does not).
    tt = np.arange(100) * DT
    v1 = 1.5 * np.sin(2 * np.pi * 0.5 * tt)
    free = both.simulate(tt, np.column_stack([v1, np.zeros_like(v1)]))
    loaded = both.simulate(tt, np.column_stack([v1, np.full_like(v1, -3.0)]))
    coupling = float(np.max(np.abs(free["beta_1"] - loaded["beta_1"])))
    strip = lambda e: {k: v for k, v in e.items() if k not in ("x", "y")}  # noqa: E731
    details = {
        "mechanics": {"lever_arm_m": both.lever_arm, "tool_length_m": both.tool_length,
                      "hinge_stiffness_N_m_per_rad": both.hinge_stiffness, "strip": both.strip.geometry.to_dict(),
                      "design": "shipped default design" if design is None else "--design file"},
        "coupling": {"actuation": "none: beta_1 depends on V_1 only, beta_2 on V_2 only",
                     "beta_1_change_from_V_2_rad": coupling,
                     "kinematic": "tip x = l sin(beta_1), y = l sin(beta_2) cos(beta_1); inverted exactly "
                                  "for the per-axis references"},
        "path": {"shapes": ["square", "circle"], "half_size_m": half, "lap_s": LAP, "dt_s": DT,
                 "noise_std_rad": NOISE, "start": strip(before), "tuned": strip(after),
                 "improvement_path_error_rms": before["path_error_rms_m"] / after["path_error_rms_m"]},
        "axes": [{"axis": i + 1, "seed": seed + i, **{k: s[k] for k in ("criterion_initial", "criterion_final",
                                                                      "experiments", "closed_loop_stable")},
                  "controller": s["controller_final"]} for i, s in enumerate(sums)],
    }
    t = np.arange(x_ref.size) * DT
    mm = 1e3
    traces = {
        "tool-tip path x-y [mm]": {"t": mm * x_ref, "xlabel": "x [mm]", "ylabel": "y [mm]",
                                   "series": {"reference": mm * y_ref},
                                   "xy": {"start": (mm * before["x"], mm * before["y"]),
                                          "tuned": (mm * after["x"], mm * after["y"])}},
        "tip path error [um]": {"t": t, "ylabel": "|tip - reference| [um]",
                                "series": {"start": 1e6 * np.hypot(before["x"] - x_ref, before["y"] - y_ref),
                                           "tuned": 1e6 * np.hypot(after["x"] - x_ref, after["y"] - y_ref)}},
    }
    names = ("kp", "ki", "kd", "b", "c")
    per_axis = lambda cs: {f"{n}_{i + 1}": float(v) for i, c in enumerate(cs)  # noqa: E731
                           for n, v in zip(names, c.parameters)}
    history = []
    for i, s in enumerate(sums):
        for h in s["history"]:
            history.append({**h, "axis": i + 1, "iteration": len(history)})
    return CaseResult(
        case="manipulator2d", size=size, seed=seed,
        criterion_initial=float(sum(before["criterion_per_axis"])), criterion_final=float(sum(after["criterion_per_axis"])),
        experiments=int(sum(s["experiments"] for s in sums)),
        closed_loop_stable=all(s["closed_loop_stable"] for s in sums),
        applied_stable=all(s["applied_stable"] for s in sums),
        rejected_iterations=sum(s["rejected_iterations"] for s in sums),
        unstable_iterations=sum(s["unstable_iterations"] for s in sums),
        saturated=any(s["saturated"] for s in sums) or after["saturated"],
        saturated_iterations=[h["iteration"] for h in history if "saturated" in h.get("flags", [])],
        controller_initial={"type": "PID2DOF per axis", "parameters": per_axis(starts)},
        controller_final={"type": "PID2DOF per axis", "parameters": per_axis(finals),
                          "axes": [c.to_dict() for c in finals]},
        history=history, details=details, traces=traces,
        units={"output": "rad (axis angles); m (tip path)", "criterion": "rad^2 (sum over both axes)"})
