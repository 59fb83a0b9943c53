"""Case `manipulator`: one axis of the designed micromanipulator, 2-DOF PID against 1-DOF.

Mechanics: the manipulator of a design file of ``ipmc design manipulator``
(default: the shipped design of the default specification,
``design/spec_files/manipulator.design.json``: 10.2 x 8 x 0.2 mm strips, lever
arm r = 7.0 mm, tool 16.4 mm, flexure hinge k_j = 1 uN m/rad), one axis of
`design.micromanipulator.ManipulatorAxes`: a push-pull strip pair turns the
axis to the angle beta solving ``2 r cos(beta) k_b (y_0 - r sin(beta)) = k_j beta``
(`design.micromanipulator.lever_angle`), with y_0 the strips' first-mode tip
deflection from the strip model (the lever is quasi-static: its mode is far
above the loop bandwidth). The encoder reads beta at 50 Hz with 0.1 mrad
noise. The disturbance is an input disturbance: a -0.3 V step on the drive
(an external torque on the tool). Starting gains, bounds and the input
weight are fixed loop quantities over the design's small-signal angle gain
G = d beta / dV (`ManipulatorAxes.angle_gain`), so every design starts from
the same loop gain.

Procedure (docs/tuning.md, micromanipulator):

1. **DR**: the feedback part C_y (kp, ki, kd of `PID2DOF`) by classical IFT
   for disturbance rejection: r = 0, y_d = 0, the input disturbance in the
   normal experiments (with r = 0 the input-injection gradient needs one
   experiment, not two);
2. **SP**: then the set-point weights (b, c) for tracking a 5 deg set-point
   move (a 0.3 s cosine ramp) against a first-order reference model, C_y held;
3. **1-DOF**: a PID tuned by classical IFT on the *same* criterion, i.e. on a
   record that holds both tasks (the step, then the disturbance), starting
   from the same gains, under the same robustness limit.

2b. the same C_y with a free set-point numerator (`PIDSetPointFilter`)
    instead of the weights, tuned on the same set-point record.

Why b and c used to end at 0: the DR criterion alone has its optimum at an
integral gain as large as the loop tolerates. A sensitivity-peak limit
``Ms <= 2`` on the nominal model (`tuning.tuner.SensitivityLimit`, checked
before any experiment, for the DR stage and the 1-DOF tuning alike) keeps
the loop robust, but on the designed axis it does not bind (ki ~ 2283,
kp ~ 76, Ms = 1.43): the integral time ``Ti = kp / ki`` ends at 0.03 s. Where
the loop gain is high the weighted PID's set-point response is ``C_r / C_y
-> (b kp s + ki) / (kp s + ki)``, a lag of time constant Ti for ``b = 0`` and
faster for ``b > 0``: no weight can slow it to the reference model's 0.2 s,
so b went to its bound 0 and the 2-DOF PID lost to the 1-DOF one on the SP
record. The DR stage therefore also keeps ``Ti >= Ti_min``, the integral time
that puts the pole of ``C_r / C_y`` (b = 0) on the reference model's pole
(`integral_time_limit`, a linear constraint solved in the step QP). It binds:
the DR stage ends at ``Ti = Ti_min`` with the largest gains Ms allows, and the
SP stage then needs only a small b.
Every criterion has the same small input-increment term
``lambda (L_u u)^2`` with ``L_u = 1 - q^-1``. The comparison evaluates the
start, the 2-DOF and the 1-DOF controllers on the same noise-free records: a
DR record (r = 0, the disturbance step) and an SP record (the set-point move),
each with the same weights.
The case tunes the designed manipulator axis (the shipped default design, or
``--design``); the loop's starting gains, bounds and input weight are the
original case's divided by the design's angle gain (`loop_constants`).
"""

from __future__ import annotations

import numpy as np

from ..controllers import PID, PID2DOF, q_filter, q_from_z
from ..criterion import criterion
from ..ift import IFTTuner
from ..plants import device_plant
from ..rig import VirtualRig
from ..tuner import SensitivityLimit
from . import CaseResult, noise_free, tuner_summary, worst_status
from ._references import first_order_model, cosine_step

__all__ = ["DT", "NOISE", "STEP", "RAMP", "DISTURBANCE", "TAU_D", "START_LOOP", "BOUNDS_LOOP", "WEIGHT_U_LOOP",
           "TF", "L_U", "MS_MAX", "SP_TOL", "SIZES", "PIDSetPointFilter", "integral_time_rows",
           "integral_time_limit", "make_axis", "loop_constants", "make_rig", "step", "reference_model",
           "combined", "staged_history", "staged_result", "run"]

DT = 0.02                   # sampling period [s] (50 Hz)
NOISE = 1e-4                # encoder noise [rad]
STEP = np.radians(5.0)      # set-point step [rad]
RAMP = 0.3                  # the set point moves to STEP along a cosine ramp of this duration [s]
DISTURBANCE = -0.3          # input disturbance step [V]
TAU_D = 0.2                 # desired set-point response time constant [s]
# Loop quantities, divided by the angle gain G [rad/V] of the design: the original case's starting PID
# (0.5 V/rad, 2 V/(rad s), 0.02 V s/rad), bounds (50, 500, 2) and input weight (3e-3 rad^2/V^2) on its
# 30 x 5 mm start design (G = 0.2306 rad/V).
START_LOOP = (0.1153, 0.4612, 0.004612)
BOUNDS_LOOP = {"kp": (0.0, 11.53), "ki": (0.0, 115.3), "kd": (0.0, 0.4612)}
WEIGHT_U_LOOP = 0.0564      # lambda / G^2 [1]
TF = 0.1                    # derivative filter [s]
L_U = ([1.0, -1.0], [1.0, 0.0])  # L_u = 1 - q^-1: penalise voltage increments, not the held voltage
MS_MAX = 2.0                # largest sensitivity peak on the nominal model (gain margin >= 2, phase margin >= 29 deg)
# The SP stages stop once the next Gauss-Newton step promises less than 0.1 % of J, and they do not declare a
# stall on rises of the measured criterion: near their optimum the encoder noise, amplified by the high-gain C_y
# into the voltage-increment term of J (which the tuner's noise estimate, built from the output only, does not
# see), and the drying strip change J between two experiments by more than a step of b gains; every step would
# then "fail" and a converged run would end as stalled (it did at --size full, seed 2). The last accepted
# controller is returned either way.
SP_TOL = 1e-3
SIZES = {"ci": {"seconds": 3.0, "iterations": 10, "segments": 6},
         "full": {"seconds": 5.0, "iterations": 16, "segments": 8}}


class PIDSetPointFilter(PID):
    """2-DOF PID whose set-point part is a free numerator over the PID's denominator.

    ``D u = N_r r - N_y y`` with ``N_y`` the `PID` numerator (kp, ki, kd) and
    ``N_r = [r0, r1, N_y(1) - r0 - r1]`` in q^-1: two free set-point
    coefficients, the third fixed so that ``N_r(1) = N_y(1)`` (zero
    steady-state error for any r0, r1). It starts as the 1-DOF PID
    (``C_r = C_y``). Set-point weights (`PID2DOF`) cannot undo the overshoot
    of the large integral gain that disturbance rejection asks for, because
    the integral still acts on ``r - y``; a free ``N_r`` can.

    Parameters
    ----------
    kp, ki, kd : float
        PID gains of C_y.
    dt : float
        Sampling period [s].
    tf : float, optional
        Derivative filter time constant [s].
    r0, r1 : float, optional
        Set-point coefficients (default: those of C_y).
    """

    parameter_names = ("kp", "ki", "kd", "r0", "r1")
    two_dof = True

    def __init__(self, kp: float, ki: float, kd: float, dt: float, tf: float | None = None,
                 r0: float | None = None, r1: float | None = None) -> None:
        self._r01 = (r0, r1)
        self.dt = dt  # the default set-point part needs C_y's coefficients before Controller sets dt
        super().__init__(kp, ki, kd, dt=dt, tf=tf)

    def _initial(self, kp, ki, kd, *rest):
        ny = self._terms(kp, ki, kd)
        r0, r1 = self._r01
        return [kp, ki, kd, ny[0] if r0 is None else r0, ny[1] if r1 is None else r1]

    def _numerators(self, rho):
        kp, ki, kd, r0, r1 = rho
        ny = self._terms(kp, ki, kd)
        return [r0, r1, ny[0] + ny[1] + ny[2] - r0 - r1], ny

    def transfer_function(self) -> tuple[np.ndarray, np.ndarray]:
        """Feedback part ``C_y`` (num, den) in powers of z; `transfer_functions` gives both.

        Returns
        -------
        num, den : ndarray
        """
        return super().transfer_function()


def integral_time_rows(tau: float = TAU_D, dt: float = DT, exact: bool = False) -> list[tuple[dict, float]]:
    """`integral_time_limit` as `IFTTuner` ``constraints``; ``exact`` adds the reverse row: ``kp / ki = Ti_min``.

    Why exact: ``Ti > Ti_min`` leaves the set-point response the lag-lead
    ``(b Ti s + 1) / (Ti s + 1)``, whose slow pole no weight b moves, so the
    reference model is reached only at ``Ti = Ti_min``. Where the DR optimum
    wants a shorter Ti (the manipulator) the inequality binds by itself;
    where it wants a longer one (the gripper at full size) only the equality
    keeps the SP stage able to reach T_d.
    """
    coef, upper = integral_time_limit(tau, dt)
    rows = [(coef, upper)]
    if exact:
        rows.append(({k: -v for k, v in coef.items()}, -upper))
    return rows


def integral_time_limit(tau: float = TAU_D, dt: float = DT) -> tuple[dict, float]:
    """The DR stage's linear constraint ``Ti_min * ki - kp <= 0``: an integral time ``kp / ki >= Ti_min``.

    Why: with ``b = 0`` and no derivative term the set-point part of the
    weighted 2-DOF PID sees ``C_r / C_y = ki dt / (kp (1 - q^-1) + ki dt)``, a
    first-order lag with its pole at ``1 / (1 + dt / Ti)``, ``Ti = kp / ki``;
    where the loop gain is high this *is* the set-point response, and a
    weight ``b > 0`` only makes it faster. A C_y whose Ti is shorter than the
    reference model's lag (the unconstrained DR optimum has ``Ti ~ 0.03 s``
    against ``tau = 0.2 s``) leaves the SP stage unable to reach ``T_d``.
    Pure disturbance rejection wants Ti as short as the loop tolerates, so
    the limit binds; it is set where that pole equals the reference model's
    pole ``exp(-dt / tau)``: ``Ti_min = dt / (exp(dt / tau) - 1)`` (0.190 s
    for 0.2 s at 50 Hz).

    Parameters
    ----------
    tau : float, optional
        Reference-model time constant [s].
    dt : float, optional
        Sampling period [s].

    Returns
    -------
    tuple
        ``({"ki": Ti_min, "kp": -1.0}, 0.0)`` for `IFTTuner` ``constraints``.
    """
    return ({"ki": float(dt / np.expm1(dt / tau)), "kp": -1.0}, 0.0)


def make_axis(segments: int = 6, design: dict | None = None):
    """One axis of the designed manipulator (default: the shipped default design).

    Parameters
    ----------
    segments : int, optional
        Strip segments of the tuning model.
    design : dict, optional
        A design record of ``ipmc design manipulator``.

    Returns
    -------
    design.micromanipulator.ManipulatorAxes
        Single-axis device (both axes are alike; `two_axis` tunes each on its own rig).
    """
    from design.pipeline import default_design, device_from_design

    d = default_design("manipulator") if design is None else design
    return device_from_design(d, "manipulator", n_segments=segments, axes=1)


def loop_constants(axis) -> tuple[tuple, dict, float]:
    """Starting PID, bounds and input weight of ``axis`` (`START_LOOP`, `BOUNDS_LOOP`, `WEIGHT_U_LOOP` over G)."""
    G = axis.angle_gain()
    bounds = {k: (lo / G, hi / G) for k, (lo, hi) in BOUNDS_LOOP.items()}
    bounds.update({"b": (0.0, 3.0), "c": (-2.0, 3.0)})
    return tuple(v / G for v in START_LOOP), bounds, WEIGHT_U_LOOP * G**2


def make_rig(seed: int, segments: int = 6, input_disturbance=None, design: dict | None = None) -> VirtualRig:
    """The axis rig: one axis of the designed manipulator, 50 Hz, 0.1 mrad encoder noise.

    Parameters
    ----------
    seed : int
    segments : int, optional
    input_disturbance : array_like, optional
        Input disturbance [V] in the normal experiments.
    design : dict, optional
        Manipulator design record (default: the shipped one).

    Returns
    -------
    VirtualRig
    """
    return device_plant(make_axis(segments, design), DT, "beta", rig=True, noise_std=NOISE, random_state=seed,
                        input_disturbance=input_disturbance)


def _n(seconds):
    return int(round(seconds / DT))


def step(height: float, at: float, seconds: float, ramp: float = 0.0) -> np.ndarray:
    """``height`` from time ``at`` [s] on (reached by a cosine ramp of ``ramp`` s), ``seconds`` long at `DT`."""
    return cosine_step(height, at, _n(seconds), DT, ramp)


def reference_model(dt: float = DT, tau: float = TAU_D):
    """First-order desired set-point response, powers of z."""
    return first_order_model(dt, tau)


def combined(seconds: float):
    """The combined record: the set-point step at 0.1 s, the disturbance at the middle.

    Returns
    -------
    r, d_u : ndarray
        Reference [rad] and input disturbance [V], ``2 * seconds`` long.
    """
    r = step(STEP, 0.1, 2 * seconds, RAMP)
    d = step(DISTURBANCE, seconds, 2 * seconds)
    return r, d


def staged_history(s_dr: dict, s_sp: dict) -> list[dict]:
    """The DR then SP stages' iteration records as one history (``stage`` tagged, renumbered)."""
    history = [{**h, "stage": "DR"} for h in s_dr["history"]] + [{**h, "stage": "SP"} for h in s_sp["history"]]
    for i, h in enumerate(history):
        h["iteration"] = i
    return history


def staged_result(case: str, size: str, seed: int, stages: tuple[dict, dict, dict], model, start, tuned,
                  criteria: tuple[float, float], **fields) -> CaseResult:
    """The `CaseResult` of a DR-then-SP 2-DOF case with its 1-DOF comparison (manipulator, gripper).

    Parameters
    ----------
    case, size : str
    seed : int
    stages : (dict, dict, dict)
        `tuner_summary` of the DR stage, the SP stage and the 1-DOF tuning.
    model : object
        Model of the stability checks.
    start, tuned : Controller
        The starting and the tuned 2-DOF controllers.
    criteria : (float, float)
        The start's and the tuned controller's evaluation criterion.
    **fields
        ``details``, ``traces``, ``comparison``, ``units``.

    Returns
    -------
    CaseResult
    """
    s_dr, s_sp, _ = stages
    history = staged_history(s_dr, s_sp)
    status, message = worst_status(stages)
    sat = [h["iteration"] for h in history if "saturated" in h["flags"]]
    return CaseResult(case=case, size=size, seed=seed, criterion_initial=criteria[0], criterion_final=criteria[1],
                      experiments=s_dr["experiments"] + s_sp["experiments"],
                      closed_loop_stable=bool(model.is_closed_loop_stable(tuned)),
                      applied_stable=all(s["applied_stable"] for s in stages),
                      rejected_iterations=sum(s["rejected_iterations"] for s in stages),
                      unstable_iterations=sum(s["unstable_iterations"] for s in stages),
                      saturated=bool(sat) or any(s["saturated"] for s in stages), saturated_iterations=sat,
                      controller_initial=start.to_dict(), controller_final=tuned.to_dict(), history=history,
                      status=status, status_message=message, **fields)


def run(size: str = "ci", seed: int = 0, design: dict | None = None) -> CaseResult:
    """DR then SP tuning of the 2-DOF PID, the 1-DOF PID on the same criterion, and the comparison.

    Parameters
    ----------
    size : {"ci", "full"}
    seed : int
    design : dict, optional
        Manipulator design record (`ipmc tune manipulator --design FILE`; default: the shipped design).

    Returns
    -------
    CaseResult
        Criterion: the combined-record criterion of the 2-DOF controller
        (starting gains -> tuned), each measured on the rig; the 1-DOF result
        and the DR / SP stages are in ``details``.
    """
    cfg = SIZES[size]
    T = cfg["seconds"]
    rig = make_rig(seed, cfg["segments"], design=design)
    nominal = rig.nominal_plant()
    robust = SensitivityLimit(nominal, MS_MAX)
    it = cfg["iterations"]
    START, BOUNDS, WEIGHT_U = loop_constants(rig.device)
    common = dict(step_size=1.0, trust_region=1.0, bounds=None, model=nominal, weight_u=WEIGHT_U, L_u=L_U)

    # 1. Disturbance rejection: r = 0, y_d = 0, input disturbance in normal experiments; Ms <= MS_MAX.
    rig.input_disturbance = step(DISTURBANCE, 0.2, T)
    c0 = PID2DOF(*START, b=1.0, c=0.0, dt=DT, tf=TF)
    dr = IFTTuner(rig, c0, np.zeros(_n(T)), reference_model=None, free=("kp", "ki", "kd"), random_state=seed,
                  constraints=[integral_time_limit(TAU_D)], **{**common, "bounds": BOUNDS, "model": robust}).fit(it)
    # 2. Set point: (b, c) for the step, no disturbance (C_y, hence Ms, unchanged).
    rig.input_disturbance = None
    # c weighs the derivative term only: where the DR stage removed it (kd -> 0, its lower bound) c has no effect
    # on any experiment, its gradient is rounding noise, and it stays at its start.
    kp_dr, _, kd_dr = dr.controller_.parameters[:3]
    sp_free = ("b", "c") if kd_dr / TF > 1e-6 * kp_dr else ("b",)
    sp = IFTTuner(rig, dr.controller_, step(STEP, 0.1, T, RAMP), reference_model=reference_model(), free=sp_free,
                  random_state=seed + 1, tol=SP_TOL, patience=it + 1,
                  **{**common, "bounds": BOUNDS}).fit(max(it // 2, 1))
    two = sp.controller_
    # 2b. The same C_y with a free set-point numerator instead of the weights.
    cf = PIDSetPointFilter(*dr.controller_.parameters[:3], dt=DT, tf=TF)
    spf = IFTTuner(rig, cf, step(STEP, 0.1, T, RAMP), reference_model=reference_model(), free=("r0", "r1"),
                   random_state=seed + 3, tol=SP_TOL, patience=it + 1, **common).fit(it)
    # 3. The 1-DOF PID on the combined criterion, same robustness limit.
    r, d = combined(T)
    rig.input_disturbance = d
    one_tuner = IFTTuner(rig, PID(*START, dt=DT, tf=TF), r, reference_model=reference_model(), random_state=seed + 2,
                         **{**common, "bounds": {k: BOUNDS[k] for k in ("kp", "ki", "kd")}, "model": robust}).fit(it)
    one = one_tuner.controller_
    rig.input_disturbance = None

    # Evaluation on the same noise-free experiments: the combined record, a DR record and an SP record.
    bench = noise_free(rig)
    w = {"weight_u": WEIGHT_U, "L_u": L_U}
    yd = q_filter(*q_from_z(*reference_model()), r)
    half = np.arange(r.size) >= _n(T)
    r_sp = step(STEP, 0.1, T, RAMP)
    yd_sp = q_filter(*q_from_z(*reference_model()), r_sp)
    d_dr = step(DISTURBANCE, 0.2, T)
    evals = {}
    t_eval = bench.clock  # every controller meets the same (drifted) strip: the clock is reset before each run
    for label, ctrl in (("2-DOF start", c0), ("2-DOF tuned", two), ("1-DOF tuned", one),
                        ("2-DOF set-point filter tuned", spf.controller_)):
        bench.input_disturbance, bench.clock = d, t_eval
        e = bench.run(r, ctrl)
        bench.input_disturbance, bench.clock = d_dr, t_eval
        e_dr = bench.run(np.zeros(_n(T)), ctrl)
        bench.input_disturbance, bench.clock = None, t_eval
        e_sp = bench.run(r_sp, ctrl)
        evals[label] = {"J": criterion(e.y, e.u, yd, **w), "J_set_point": criterion(e.y, e.u, yd, window=~half, **w),
                        "J_disturbance": criterion(e.y, e.u, yd, window=half, **w),
                        "J_DR": criterion(e_dr.y, e_dr.u, None, **w), "J_SP": criterion(e_sp.y, e_sp.u, yd_sp, **w),
                        "Ms": robust.sensitivity_peak(ctrl),
                        "peak_disturbance_deviation_rad": float(np.max(np.abs(e.y - yd)[half])),
                        "saturated": bool(e.saturated or e_dr.saturated or e_sp.saturated), "y": e.y, "u": e.u}
    s_dr, s_sp, s_one, s_spf = (tuner_summary(t, nominal) for t in (dr, sp, one_tuner, spf))
    t = np.arange(r.size) * DT
    traces = {
        "axis angle, set-point step then input disturbance [deg]": {
            "t": t, "ylabel": "beta [deg]",
            "series": {"reference": np.degrees(r), "desired": np.degrees(yd),
                       "2-DOF tuned": np.degrees(evals["2-DOF tuned"]["y"]),
                       "1-DOF tuned": np.degrees(evals["1-DOF tuned"]["y"]),
                       "2-DOF set-point filter": np.degrees(evals["2-DOF set-point filter tuned"]["y"]),
                       "2-DOF start": np.degrees(evals["2-DOF start"]["y"])}},
        "drive voltage [V]": {"t": t, "ylabel": "u [V]",
                              "series": {"2-DOF tuned": evals["2-DOF tuned"]["u"],
                                         "1-DOF tuned": evals["1-DOF tuned"]["u"],
                                         "2-DOF set-point filter": evals["2-DOF set-point filter tuned"]["u"]}},
    }
    strip = lambda e: {k: v for k, v in e.items() if k not in ("y", "u")}  # noqa: E731
    crit = lambda name, e: {"name": name, "J_DR": e["J_DR"], "J_SP": e["J_SP"], "J_combined": e["J"],  # noqa: E731
                            "Ms": e["Ms"]}
    comparison = {"evaluation": "(DR record: r = 0, -0.3 V input step; SP record: 5 deg move; same weights)",
                  "tuned": crit("2-DOF PID, DR then SP", evals["2-DOF tuned"]),
                  "alternative": crit("1-DOF PID, same criterion", evals["1-DOF tuned"]),
                  "start": crit("start PID", evals["2-DOF start"]),
                  "set_point_filter": crit("2-DOF, free set-point numerator", evals["2-DOF set-point filter tuned"])}
    axis = rig.device
    details = {
        "mechanics": {"lever_arm_m": axis.lever_arm, "hinge_stiffness_N_m_per_rad": axis.hinge_stiffness,
                      "tool_length_m": axis.tool_length, "strip": rig.geometry.to_dict(),
                      "angle_gain_rad_per_V": axis.angle_gain(),
                      "design": "shipped default design" if design is None else "--design file"},
        "start_gains": dict(zip(("kp", "ki", "kd"), START)), "bounds": BOUNDS, "weight_u": WEIGHT_U,
        "dt_s": DT, "noise_std_rad": NOISE, "set_point_step_rad": STEP, "input_disturbance_V": DISTURBANCE,
        "desired_time_constant_s": TAU_D, "sensitivity_peak_limit": MS_MAX,
        "dr_integral_time_min_s": integral_time_limit()[0]["ki"],
        "stages": {
            "disturbance_rejection": {"free": ["kp", "ki", "kd"], "criterion_initial": s_dr["criterion_initial"],
                                      "criterion_final": s_dr["criterion_final"], "experiments": s_dr["experiments"],
                                      "status": s_dr["status"]},
            "set_point": {"free": list(sp_free), "criterion_initial": s_sp["criterion_initial"],
                          "criterion_final": s_sp["criterion_final"], "experiments": s_sp["experiments"],
                          "status": s_sp["status"]},
            "one_dof": {"criterion_initial": s_one["criterion_initial"], "criterion_final": s_one["criterion_final"],
                        "experiments": s_one["experiments"], "controller": s_one["controller_final"],
                        "closed_loop_stable": s_one["closed_loop_stable"], "status": s_one["status"]},
            "set_point_filter": {"free": ["r0", "r1"], "criterion_initial": s_spf["criterion_initial"],
                                 "criterion_final": s_spf["criterion_final"], "experiments": s_spf["experiments"],
                                 "controller": s_spf["controller_final"],
                                 "closed_loop_stable": s_spf["closed_loop_stable"], "status": s_spf["status"]}},
        "evaluation_noise_free": {k: strip(v) for k, v in evals.items()},
        "one_dof_over_two_dof": evals["1-DOF tuned"]["J"] / evals["2-DOF tuned"]["J"],
        "one_dof_over_two_dof_DR": evals["1-DOF tuned"]["J_DR"] / evals["2-DOF tuned"]["J_DR"],
        "one_dof_over_two_dof_SP": evals["1-DOF tuned"]["J_SP"] / evals["2-DOF tuned"]["J_SP"],
        "one_dof_over_two_dof_set_point_filter": evals["1-DOF tuned"]["J"] / evals["2-DOF set-point filter tuned"]["J"],
        "evaluation_experiments": 3 * len(evals),
    }
    return staged_result("manipulator", size, seed, (s_dr, s_sp, s_one), nominal, c0, two,
                         (evals["2-DOF start"]["J"], evals["2-DOF tuned"]["J"]), details=details, traces=traces,
                         comparison=comparison,
                         units={"output": "rad",
                                "criterion": "rad^2 (noise-free combined set-point + disturbance record)"})
