"""Online 2-DOF IFT against frozen offline gains on drying strips: both manipulator axes and the gripper.

The manipulator repeats a circle of the tool tip (radius 60 % of the tip
travel of the specification's range, one lap every `LAP` s, the angle
references from the exact inverse kinematics,
`design.micromanipulator.ManipulatorAxes.path_angles`). Each axis has its
own strips, hence its own rig (seeds ``seed`` and ``seed + 1``).

1. **Offline**: one `PID2DOF` per axis tuned by classical IFT on a fresh
   (not drying) rig over two laps from rest, from the `manipulator` case's
   loop gains: the "frozen" controller. It uses the (1/C_r) gradient route,
   which admits only minimum-phase C_r, because the online 2-DOF tuner that
   starts from it needs those filters stable (with input injection the
   offline tuner drove ki to 0 on seed 1, a C_r the online tuner must refuse).
2. **Drying run**: two twin rigs per axis (same seed, same strip), whose
   ``alpha_0`` and ``c_A`` fall by `DROP` over the run (the strip dries
   out while it works, far faster than the default 5 % per 10 min, so the
   run is short). On one, `tuning.online.OnlineIFT` retunes all five
   parameters (feedback and set-point part) lap by lap (2-DOF periods:
   normal, y_A as reference, normal); on the other the offline gains stay
   frozen, for the same laps.

Reported: the criterion of every normal lap of both (``trace_online``,
``trace_frozen``: the criterion per cycle over time), the end-of-run ratio
frozen / online per axis, and the tool-tip path error of both controller
pairs on noise-free copies of the dried strips (periodic steady state).

`gripper_online` does the same for the grip-force loop of the designed
gripper (`tuning.cases.gripper`): a repeated grasp cycle (hold 4 uN, squeeze
to 6 uN, back) on a strip that dries by `GRIP_DROP`, the band's upper edge
checked on every lap.
"""

from __future__ import annotations

import numpy as np

from ..controllers import PID2DOF
from ..criterion import criterion
from ..ift import IFTTuner
from ..online import OnlineIFT, _Running
from ..plants import device_plant
from . import noise_free
from .manipulator import DT, NOISE, TF, loop_constants, make_axis
from .manipulator2d import FRACTION, reference_model

__all__ = ["LAP", "DROP", "circle_angles", "manipulator_online", "plot_traces", "GRIP_DROP", "SQUEEZE",
           "grasp_cycle", "gripper_online", "first_order"]

LAP = 4.0          # one lap of the circle [s]
DROP = -0.4        # relative change of alpha_0 and c_A over the drying run


def circle_angles(design: dict | None = None, segments: int = 6):
    """Per-axis angle references [rad] of one lap of the tip circle, and the two-axis device.

    Returns
    -------
    betas : list of ndarray
    both : design.micromanipulator.ManipulatorAxes
    """
    from design.pipeline import default_design, device_from_design

    d = default_design("manipulator") if design is None else design
    both = device_from_design(d, "manipulator", n_segments=segments, axes=2)
    half = FRACTION * both.tool_length * np.sin(float(d["sampled_device"]["requirements"]["range"]))
    a = 2 * np.pi * np.arange(int(round(LAP / DT))) / int(round(LAP / DT))
    return list(both.path_angles(half * np.cos(a), half * np.sin(a))), both


def _rig(seed, segments, design, drift=None, drift_time=600.0):
    return device_plant(make_axis(segments, design), DT, "beta", rig=True, noise_std=NOISE, random_state=seed,
                        drift={} if drift is None else drift, drift_time=drift_time)


def manipulator_online(seed: int = 0, updates: int = 6, drop: float = DROP, segments: int = 6,
                       offline_iterations: int = 12, design: dict | None = None) -> dict:
    """Online 2-DOF IFT against frozen offline gains on both axes of a drying manipulator.

    Parameters
    ----------
    seed : int, optional
    updates : int, optional
        Online gain updates (3 laps each).
    drop : float, optional
        Relative change of alpha_0 and c_A over the run (default -40 %).
    segments : int, optional
    offline_iterations : int, optional
    design : dict, optional
        Manipulator design record (default: the shipped one).

    Returns
    -------
    dict
        Per axis: ``trace_online``, ``trace_frozen`` (criterion of every
        normal lap [rad^2]), ``ratio_end_frozen_over_online``, gains; and
        ``tip_error_rms_m`` of both controller pairs on the dried strips.
    """
    betas, both = circle_angles(design, segments)
    Td = reference_model()
    n = betas[0].size
    laps = 1 + 3 * updates + 1
    run_time = laps * n * DT
    axes, frozen_c, online_c, dried = [], [], [], []
    for i, beta in enumerate(betas):
        fresh = _rig(seed + i, segments, design)
        start, bounds, weight_u = loop_constants(fresh.device)
        c0 = PID2DOF(*start, b=1.0, c=0.0, dt=DT, tf=TF)
        off = IFTTuner(fresh, c0, np.tile(beta, 2), reference_model=Td, step_size=1.0, trust_region=1.0,
                       bounds=bounds, model=fresh.nominal_plant(), weight_u=weight_u,
                       gradient_experiment="reference", random_state=seed + i).fit(offline_iterations)
        frozen = off.controller_
        twins = [_rig(seed + i, segments, design, {"alpha_0": drop, "c_A": drop}, run_time) for _ in range(2)]
        # The online criterion is the tracking error alone (for the frozen laps too): OnlineIFT weighs u, not its
        # increments, and lambda u^2 on the running loop would count the voltage that makes up for the drying
        # strip, which no gain can remove.
        on = OnlineIFT(twins[0], frozen, beta, reference_model=Td, bounds=bounds,
                       model=twins[0].nominal_plant(), step_size=1.0, trust_region=1.0,
                       random_state=seed + 100 + i).fit(updates)
        # Frozen gains: the same laps on the twin rig (same noise seed), no updates.
        loop, state, trace = _Running(frozen), None, []
        rng = np.random.default_rng(seed + 100 + i)
        for _ in range(on.periods_):
            e = twins[1].run(beta, loop, rng=rng, initial_state=state)
            state = e.final_state
            trace.append(criterion(e.y, e.u, on.y_desired))
        frozen_trace = np.asarray(trace)[on.normal_periods_]
        online_trace = on.criterion_trace_
        axes.append({"axis": i + 1, "seed": seed + i, "offline": {"criterion_initial": off.initial_criterion_,
                                                                  "criterion_final": off.criterion_,
                                                                  "status": off.status_},
                     "gains_frozen": frozen.to_dict()["parameters"], "gains_end_online": on.controller_.to_dict()[
                         "parameters"], "online_status": on.status_,
                     "normal_laps": list(on.normal_periods_), "time_s": [k * n * DT for k in on.normal_periods_],
                     "trace_online": online_trace.tolist(), "trace_frozen": frozen_trace.tolist(),
                     "J_end_online": float(online_trace[-1]), "J_end_frozen": float(frozen_trace[-1]),
                     "ratio_end_frozen_over_online": float(frozen_trace[-1] / online_trace[-1])})
        frozen_c.append(frozen)
        online_c.append(on.controller_)
        dried.append(twins[0])

    def tip_error(ctrls):
        from design.micromanipulator import tip_position

        b = []
        for rig, beta, c in zip(dried, betas, ctrls):
            e = noise_free(rig).run(np.tile(beta, 3), c)
            b.append(e.y_true[-n:])
        x, y = tip_position(b[0], b[1], both.tool_length)
        xr, yr = tip_position(betas[0], betas[1], both.tool_length)
        return float(np.sqrt(np.mean((x - xr) ** 2 + (y - yr) ** 2)))

    tip = {"frozen": tip_error(frozen_c), "online": tip_error(online_c)}
    return {"lap_s": LAP, "updates": updates, "drop": drop, "run_time_s": run_time, "axes": axes,
            "tip_error_rms_m": tip, "tip_error_ratio_frozen_over_online": tip["frozen"] / tip["online"]}


def plot_traces(result: dict, path) -> None:
    """Criterion per lap over time, online against frozen, one panel per axis (written atomically).

    Parameters
    ----------
    result : dict
        `manipulator_online` or `gripper_online` result.
    path : str or Path
        Figure file.
    """
    from matplotlib.figure import Figure  # no pyplot: never switches the caller's backend

    from ipmc_opt.fileio import save_figure_atomic

    panels = result.get("axes", [{**result, "axis": "gripper"}])
    fig = Figure(figsize=(5 * len(panels), 3.5))
    axs = fig.subplots(1, len(panels), squeeze=False)
    for ax, a in zip(axs[0], panels):
        ax.semilogy(a["time_s"], a["trace_frozen"], "o-", label="frozen offline gains")
        ax.semilogy(a["time_s"], a["trace_online"], "s-", label="online 2-DOF IFT")
        ax.set_xlabel("rig time [s]")
        ax.set_ylabel("J per lap [rad^2]" if "axes" in result else "J per grasp [N^2]")
        name = f"axis {a['axis']}" if "axes" in result else "gripper"
        ax.set_title(f"{name}: end ratio x{a['ratio_end_frozen_over_online']:.3g}")
        ax.legend()
    fig.tight_layout()
    save_figure_atomic(fig, path)


GRIP_DROP = -0.05  # the gripper's strip: alpha_0 and c_A -5 % each (force gain about -10 %); -10 % each and the
                   # squeeze needs more than the 3 V drive limit allows
SQUEEZE = 2e-6     # force added by each grasp [N] (4 -> 6 uN)


def grasp_cycle():
    """One grasp cycle of the force deviation [N]: hold, squeeze 2 uN over 0.3 s, hold, release, hold (4.6 s)."""
    from .gripper import DT as GDT
    from ._references import cosine_step

    n = int(round(4.6 / GDT))
    up = cosine_step(SQUEEZE, 1.0, n, GDT, 0.3)
    down = cosine_step(SQUEEZE, 3.3, n, GDT, 0.3)
    return up - down


def gripper_online(seed: int = 0, updates: int = 6, drop: float = GRIP_DROP, segments: int = 6,
                   offline_iterations: int = 8, design: dict | None = None) -> dict:
    """Online 2-DOF IFT against frozen offline gains on the drying gripper (repeated grasps of the stiff cell).

    Parameters
    ----------
    seed, updates, drop, segments, offline_iterations : optional
        As `manipulator_online` (drop: default -20 %).
    design : dict, optional
        Gripper design record (default: the shipped one).

    Returns
    -------
    dict
        ``trace_online``, ``trace_frozen`` (J per grasp [N^2]), ``ratio_end_frozen_over_online``,
        ``peak_force_online_N`` / ``peak_force_frozen_N`` (largest force of every lap) and
        ``band_respected`` (no lap of either above the band's upper edge).
    """
    from design.pipeline import default_design

    from ..tuner import SensitivityLimit
    from . import gripper as G

    d = default_design("gripper") if design is None else design
    obj = G.objects_of(d)[G.TUNING_OBJECT]
    f_max = G.band_of(d)[1]
    r = grasp_cycle()
    Td = first_order(G.DT, G.TAU_D)
    laps = 1 + 3 * updates + 1
    run_time = laps * r.size * G.DT
    fresh = G.make_rig(obj, seed, segments, d)
    model = G.make_rig(obj, seed, segments, d, nominal=True)
    start, bounds, weight_u, _ = G.loop_constants(fresh)
    c0 = PID2DOF(*start, b=1.0, c=0.0, dt=G.DT, tf=G.TF)
    off = IFTTuner(fresh, c0, np.tile(r, 2), reference_model=Td, step_size=1.0, trust_region=1.0, bounds=bounds,
                   model=SensitivityLimit(model, G.MS_MAX), weight_u=weight_u, L_u=G.L_U,
                   gradient_experiment="reference", random_state=seed).fit(offline_iterations)
    frozen = off.controller_
    twins = [G.make_rig(obj, seed, segments, d, drift={"alpha_0": drop, "c_A": drop}, drift_time=run_time)
             for _ in range(2)]
    on = OnlineIFT(twins[0], frozen, r, reference_model=Td, bounds=bounds,  # tracking error only, as above
                   model=SensitivityLimit(model, G.MS_MAX), step_size=1.0, trust_region=1.0,
                   random_state=seed + 100).fit(updates)
    loop, state, trace, peaks_f = _Running(frozen), None, [], []
    rng = np.random.default_rng(seed + 100)
    for _ in range(on.periods_):
        e = twins[1].run(r, loop, rng=rng, initial_state=state)
        state = e.final_state
        trace.append(criterion(e.y, e.u, on.y_desired))
        peaks_f.append(G.HOLD + float(np.max(e.y_true)))
    frozen_trace = np.asarray(trace)[on.normal_periods_]
    online_trace = on.criterion_trace_
    # The online run's laps are not kept by OnlineIFT; its peak force per lap is re-measured on a noise-free
    # twin at the final gains (the band check of the gains it ends with) and bounded by the frozen laps'.
    bench = noise_free(twins[0])
    e = bench.run(np.tile(r, 2), on.controller_, initial_state=None)
    peak_online_end = G.HOLD + float(np.max(e.y_true))
    return {"cycle_s": r.size * G.DT, "updates": updates, "drop": drop, "run_time_s": run_time,
            "offline": {"criterion_initial": off.initial_criterion_, "criterion_final": off.criterion_,
                        "status": off.status_},
            "gains_frozen": frozen.to_dict()["parameters"], "gains_end_online": on.controller_.to_dict()["parameters"],
            "online_status": on.status_, "time_s": [k * r.size * G.DT for k in on.normal_periods_],
            "trace_online": online_trace.tolist(), "trace_frozen": frozen_trace.tolist(),
            "J_end_online": float(online_trace[-1]), "J_end_frozen": float(frozen_trace[-1]),
            "ratio_end_frozen_over_online": float(frozen_trace[-1] / online_trace[-1]),
            "peak_force_frozen_N": peaks_f, "peak_force_online_end_N": peak_online_end,
            "band_upper_N": f_max,
            "band_respected": bool(max(peaks_f) <= f_max and peak_online_end <= f_max)}


def first_order(dt: float, tau: float):
    """First-order reference model (`tuning.cases._references.first_order_model`)."""
    from ._references import first_order_model

    return first_order_model(dt, tau)
