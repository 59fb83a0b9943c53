"""Case `gripper`: grip-force control of the designed microgripper, 2-DOF PID against 1-DOF.

Mechanics: the gripper of a design file of ``ipmc design gripper`` (default:
the shipped design of the default specification,
``design/spec_files/gripper.design.json``: two 30 x 0.14 x 0.2 mm strips,
gap 5.28 mm, sized so the static grip force stays in the safe band 2-10 uN
over 1.5-3 V), `design.microgripper.Microgripper`. It holds an object of the
specification's ``[objects]`` table (sizes and stiffnesses with units; the
object's compliance is in series with the jaws). The grip force is read by a
strain gauge on the jaw flexure (`design.surgical_tool.StrainGauge`, `GAUGE`:
its amplifier noise gives 0.03 uN of force noise) at 20 Hz.

Each experiment starts with the object held: the jaws have closed on it and
settled at ``HOLD`` (4 uN) under the hold voltage ``V_0`` of the rig's own
strip (`GripRig`), which stays applied; the loop acts on the force
deviation and adds its voltage to ``V_0`` (drive limit +-3 V in total, so
the controller's share is limited to ``3 V - V_0``). The strip's response to
a voltage step overshoots its static force by about 45 % before its
back-relaxation sets in, so an open-loop step to a force near the band's
upper edge would leave the band: the force loop is what keeps the object
safe.

**Hard limit.** The force must never exceed the band's upper edge F_max
(10 uN). Every proposal of the SP stage and of the 1-DOF tuning is
simulated on the nominal model for the set-point record before it is run
(`BandLimit`, like the sensitivity-peak limit; the DR record, r = 0, has no
set-point move to overshoot); the evaluation reports the peak force on every
object and record, adds ``BAND_WEIGHT * mean(max(0, F - F_max)^2) / 2`` to
the criterion (so a violation dominates it) and ``details["band_respected"]``
is False (``ipmc tune gripper`` then exits 1) if any record leaves the band.

Procedure (as for the manipulator, `tuning.cases.manipulator`):

1. **DR**: C_y (kp, ki, kd of `PID2DOF`) by classical IFT against an object
   that slips (``SLIP``: the jaws lose 1.5 uN at once), r = 0, under
   ``Ms <= 2``, with the integral time held *at* the limit the set-point
   weights need (`tuning.cases.manipulator.integral_time_rows`, exact: a
   longer Ti leaves a slow set-point pole no weight moves), from a start on it;
2. **SP**: the set-point weights (b, c) for a force step 4 -> 7 uN against a
   first-order reference model (0.5 s);
3. **1-DOF**: a PID by classical IFT on a record holding both tasks (the
   step up, back down, then the slip), from the
   same start, under the same Ms and band limits, with as many iterations as
   the two 2-DOF stages together.

The evaluation runs the start, the 2-DOF and the 1-DOF controllers on the
same noise-free records (DR: the slip; SP: the step) for every object, the
tuning object (the stiff cell) in ``comparison``.
"""

from __future__ import annotations

import numpy as np

from ipmc_opt import InputError

from ..controllers import PID, PID2DOF, q_filter, q_from_z
from ..criterion import criterion
from ..ift import IFTTuner
from ..rig import VirtualRig
from ..tuner import SensitivityLimit
from . import CaseResult, noise_free, tuner_summary
from ._references import cosine_step, first_order_model
from .manipulator import integral_time_limit, integral_time_rows, staged_result

__all__ = ["DT", "HOLD", "STEP", "SLIP", "TAU_D", "MS_MAX", "BAND_MARGIN", "BAND_WEIGHT", "TUNING_OBJECT", "L_U",
           "TF", "START_LOOP", "BOUNDS_LOOP", "WEIGHT_U_LOOP", "SP_TOL", "DR_FACTOR", "SIZES", "GAUGE",
           "ForceDeviation", "GripRig", "BandLimit", "objects_of", "band_of", "make_gripper", "hold_voltage",
           "make_rig", "loop_constants", "records", "band_criterion", "run"]

DT = 0.05                  # sampling period [s] (20 Hz)
HOLD = 4e-6                # hold force the jaws settle at before the loop takes over [N]
STEP = 3e-6                # set-point step 4 -> 7 uN [N]
SLIP = -1.5e-6             # force lost when the object slips [N]
TAU_D = 0.5                # desired set-point time constant [s]
MS_MAX = 2.0               # sensitivity-peak limit on the nominal model
BAND_MARGIN = 0.05         # the model check keeps the peak 5 % of the band below F_max (the rig differs)
BAND_WEIGHT = 1e4          # weight of the excess above F_max in the evaluation criterion
TUNING_OBJECT = 1          # index in the spec's [objects]: the stiff cell
L_U = ([1.0, -1.0], [1.0, 0.0])  # L_u = 1 - q^-1 (voltage increments)
TF = 0.1                   # derivative filter [s]
# Loop quantities over the static force gain G = dF/dV at the hold point [N/V] (about 4.6 uN/V): starting
# gains, bounds and the input weight, so every design starts from the same loop gain.
START_LOOP = (DT / np.expm1(DT / TAU_D), 1.0, 0.02)  # integral time Ti_min (the DR stage keeps it)
BOUNDS_LOOP = {"kp": (0.0, 5.0), "ki": (0.0, 50.0), "kd": (0.0, 0.5)}
WEIGHT_U_LOOP = 0.0564
SP_TOL = 1e-3
DR_FACTOR = 4               # DR stage: 4x the iterations (three gains from a slow start); the 1-DOF PID gets as many
                            # as both 2-DOF stages together
SIZES = {"ci": {"seconds": 4.0, "iterations": 8, "segments": 6},
         "full": {"seconds": 6.0, "iterations": 12, "segments": 8}}


def _gauge():
    from design.surgical_tool import StrainGauge

    # A 2 x 0.5 mm x 10 um steel flexure under the jaw: 3 mV/uN; 0.1 mV amplifier noise -> 0.033 uN.
    return StrainGauge(flexure_length=2e-3, flexure_width=0.5e-3, flexure_thickness=10e-6, noise_std=1e-4)


GAUGE = _gauge()


class ForceDeviation:
    """Measured output ``F - F_hold`` of the gripper (a hashable callable, so the plant functions are cached).

    Parameters
    ----------
    hold : float
        Hold force [N].
    """

    def __init__(self, hold: float) -> None:
        self.hold = float(hold)

    def __call__(self, y):
        return y[0] - self.hold

    def __eq__(self, other) -> bool:
        return isinstance(other, ForceDeviation) and other.hold == self.hold

    def __hash__(self) -> int:
        return hash(("ForceDeviation", self.hold))

    def __repr__(self) -> str:
        return f"ForceDeviation({self.hold!r})"


class GripRig(VirtualRig):
    """A `VirtualRig` of the gripper whose experiments start with the object held at the hold voltage.

    The hold voltage ``V_0`` stays applied (the controller's voltage is added
    to it, in every experiment, the IFT gradient experiments included: the
    jaws must stay closed for the loop to exist), and the state starts at the
    strip's steady state under ``V_0`` (computed once per strip; the offline
    case runs without drift).

    Parameters
    ----------
    *args, **kwargs
        As `VirtualRig`.
    hold_voltage : float, optional
        V_0 [V].
    """

    def __init__(self, *args, hold_voltage: float = 0.0, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.hold_voltage = float(hold_voltage)
        self._hold = None

    def hold_state(self) -> np.ndarray:
        """The strip's steady state under the hold voltage (marched 200 s; the back-relaxation settles)."""
        key = (self.hold_voltage, self.parameters_at().tobytes())
        if self._hold is None or self._hold[0] != key:
            th = self.theta(self.parameters_at())
            x = np.zeros(self.n_states)
            for _ in range(int(round(200.0 / self.dt))):
                x = np.asarray(self._step(x, self.hold_voltage, th)).ravel()
            self._hold = (key, x)
        return self._hold[1]

    def _simulate(self, r, v, du, controller, initial_state):
        x0 = self.hold_state() if initial_state is None else initial_state
        return super()._simulate(r, v, du + self.hold_voltage, controller, x0)


class BandLimit(SensitivityLimit):
    """`SensitivityLimit` that also rejects controllers whose set-point response leaves the band on the model.

    The nominal model (a noise-free `GripRig` of the nominal strip) runs the
    set-point record with the proposal; a peak force above ``upper`` (F_max
    less a margin: the rig's strip is not the model's) rejects it before any
    plant experiment, as an unstable proposal is rejected.

    Parameters
    ----------
    model : GripRig
        Nominal, noise-free.
    ms_max : float
    reference : ndarray
        Set-point record (force deviation) [N].
    upper : float
        Largest force deviation allowed on the model [N].
    """

    def __init__(self, model, ms_max: float, reference: np.ndarray, upper: float) -> None:
        super().__init__(model, ms_max)
        self.reference = np.asarray(reference, float)
        self.upper = float(upper)

    def peak(self, controller) -> float:
        """Largest force deviation [N] of the model's set-point response."""
        return float(np.max(self.model.run(self.reference, controller).y))

    def is_closed_loop_stable(self, controller) -> bool:
        """Stable, ``Ms <= ms_max`` and the model's set-point peak below ``upper``.

        Parameters
        ----------
        controller : Controller

        Returns
        -------
        bool
        """
        return bool(super().is_closed_loop_stable(controller) and self.peak(controller) <= self.upper)


def objects_of(design: dict) -> list[dict]:
    """The objects (size [m], stiffness [N/m]) of a gripper design record's spec (or the default spec).

    Parameters
    ----------
    design : dict
        Design record of ``ipmc design gripper``.

    Returns
    -------
    list of dict
        ``{"size": s, "stiffness": k}`` per object.
    """
    from design.specs import load_spec

    obj = design.get("spec", {}).get("values", {}).get("objects") or load_spec("gripper")["objects"]
    size, stiff = (np.atleast_1d(np.asarray(obj[k], float)) for k in ("size", "stiffness"))
    if size.size != stiff.size or size.size == 0:
        raise InputError(f"gripper spec [objects]: size ({size.size} values) and stiffness ({stiff.size}) must be "
                         "lists of the same, non-zero length (one column per object)")
    return [{"size": float(s), "stiffness": float(k)} for s, k in zip(size, stiff)]


def band_of(design: dict) -> tuple[float, float]:
    """The safe force band (F_min, F_max) [N] of a gripper design record."""
    r = design["requirements"]
    return float(r["min_grip_force"]["bound"]), float(r["max_grip_force"]["bound"])


def make_gripper(obj: dict, segments: int = 6, design: dict | None = None):
    """The designed gripper holding ``obj`` (default design: the shipped one).

    Parameters
    ----------
    obj : dict
        ``{"size": m, "stiffness": N/m}``.
    segments : int, optional
    design : dict, optional

    Returns
    -------
    design.microgripper.Microgripper
    """
    from design.microgripper import Microgripper
    from design.pipeline import default_design, device_from_design

    d = default_design("gripper") if design is None else design
    g = device_from_design(d, "gripper", n_segments=segments)
    if obj["size"] >= g.gap:
        raise InputError(f"object size {obj['size']:.4g} m does not fit the designed gap {g.gap:.4g} m")
    return Microgripper(g.strip, g.gap, object_stiffness=obj["stiffness"], object_size=obj["size"])


def hold_voltage(gripper, params_vector: np.ndarray, hold: float = HOLD) -> float:
    """Voltage [V] at which the static grip force on the gripper's object is ``hold`` (bisection, monotone).

    Parameters
    ----------
    gripper : design.microgripper.Microgripper
    params_vector : ndarray
        Strip parameters (13, `ipmc_opt.PARAM_NAMES` order): the rig's own strip.
    hold : float, optional
        Force [N].

    Returns
    -------
    float
    """
    f = gripper.grip_function()
    c = gripper.constants()
    g = gripper.strip.g_vector

    def force(v):
        return float(f(v, c[1], c[0], c[2], c[3], params_vector, g)[0])

    lo, hi = 0.0, 3.0
    if force(hi) < hold:
        raise InputError(f"the gripper cannot hold {hold:.3g} N within 3 V (it reaches {force(hi):.3g} N); "
                         "lower the hold force or redesign")
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if force(mid) < hold else (lo, mid)
    return 0.5 * (lo + hi)


def make_rig(obj: dict, seed: int, segments: int = 6, design: dict | None = None, nominal: bool = False,
             drift=None, drift_time: float = 600.0) -> GripRig:
    """The gripper rig holding ``obj``: hold voltage of the rig's strip, gauge noise, 20 Hz.

    Parameters
    ----------
    obj : dict
    seed : int
    segments : int, optional
    design : dict, optional
    nominal : bool, optional
        The engineer's model: nominal strip, no noise (for the checks before experiments).
    drift : mapping, optional
        Strip drift (default none: the hold state is computed once).
    drift_time : float, optional
        Time scale of the drift [s].

    Returns
    -------
    GripRig
    """
    dev = make_gripper(obj, segments, design)
    rig = GripRig(dev.strip.model, dev.strip.params, DT, device=dev, output=ForceDeviation(HOLD),
                  noise_std=0.0 if nominal else GAUGE.force_noise, random_state=seed, drift={} if drift is None else drift,
                  perturbation=0.0 if nominal else 0.1, drift_time=drift_time)
    v0 = hold_voltage(dev, rig.parameters_at())
    rig.hold_voltage = rig.operating_voltage = v0
    rig.input_limit = rig.voltage_limit = 3.0 - v0  # the drive stays within +-3 V in total
    return rig


def loop_constants(rig: GripRig) -> tuple[tuple, dict, float, float]:
    """Starting PID, bounds, input weight and the static gain G [N/V] at the hold point."""
    dev = rig.device
    p = rig.parameters_at()
    f = dev.grip_function()
    c = dev.constants()
    dv = 1e-3
    F = [float(f(rig.hold_voltage + s * dv, c[1], c[0], c[2], c[3], p, dev.strip.g_vector)[0]) for s in (-1, 1)]
    G = (F[1] - F[0]) / (2 * dv)
    bounds = {k: (lo / G, hi / G) for k, (lo, hi) in BOUNDS_LOOP.items()}
    bounds.update({"b": (0.0, 3.0), "c": (-2.0, 3.0)})
    return tuple(v / G for v in START_LOOP), bounds, WEIGHT_U_LOOP * G**2, G


def _n(seconds):
    return int(round(seconds / DT))


def records(seconds: float):
    """SP record (the step), DR disturbance (the slip) and the combined record (step up, down, slip) of the 1-DOF.

    Returns
    -------
    r_sp, d_dr, r_comb, d_comb : ndarray
        Force deviation references and output disturbances [N].
    """
    n = _n(seconds)
    r_sp = cosine_step(STEP, 0.1, n, DT)
    d_dr = cosine_step(SLIP, 0.5, n, DT)
    # Both tasks on one record: the step up, back to the hold force at the middle, then the slip. (A slip at
    # the stepped-up force would need about 8.5 uN of jaw deflection, beyond the 3 V drive on weaker strips.)
    r_comb = cosine_step(STEP, 0.1, 2 * n, DT) - cosine_step(STEP, seconds, 2 * n, DT)
    d_comb = cosine_step(SLIP, 1.5 * seconds, 2 * n, DT)
    return r_sp, d_dr, r_comb, d_comb


def band_criterion(e_y: np.ndarray, upper: float) -> float:
    """``BAND_WEIGHT * mean(max(0, y - upper)^2) / 2``: the hard-limit term of the evaluation criterion."""
    ex = np.maximum(np.asarray(e_y, float) - upper, 0.0)
    return float(0.5 * BAND_WEIGHT * np.mean(ex**2))


def run(size: str = "ci", seed: int = 0, design: dict | None = None) -> CaseResult:
    """DR then SP tuning of the 2-DOF PID, the 1-DOF PID on the same tasks, and the evaluation per object.

    Parameters
    ----------
    size : {"ci", "full"}
    seed : int
    design : dict, optional
        Gripper design record (`ipmc tune gripper --design FILE`; default: the shipped design).

    Returns
    -------
    CaseResult
    """
    from design.pipeline import default_design

    d_rec = default_design("gripper") if design is None else design
    objects = objects_of(d_rec)
    f_min, f_max = band_of(d_rec)
    if not f_min < HOLD < HOLD + STEP < f_max:
        raise InputError(f"the design's band [{f_min:.3g}, {f_max:.3g}] N must hold the hold force {HOLD:.3g} N and "
                         f"the set point {HOLD + STEP:.3g} N")
    cfg = SIZES[size]
    T, it = cfg["seconds"], cfg["iterations"]
    obj = objects[min(TUNING_OBJECT, len(objects) - 1)]
    rig = make_rig(obj, seed, cfg["segments"], d_rec)
    model = make_rig(obj, seed, cfg["segments"], d_rec, nominal=True)
    r_sp, d_dr, r_comb, d_comb = records(T)
    upper = f_max - HOLD
    robust = BandLimit(model, MS_MAX, r_sp, upper - BAND_MARGIN * (f_max - f_min))
    START, BOUNDS, WEIGHT_U, G = loop_constants(rig)
    common = dict(step_size=1.0, trust_region=1.0, weight_u=WEIGHT_U, L_u=L_U, model=robust)
    Td = first_order_model(DT, TAU_D)

    c0 = PID2DOF(*START, b=1.0, c=0.0, dt=DT, tf=TF)
    rig.disturbance = d_dr
    # The DR record (r = 0) has no set-point move to overshoot: its stage needs Ms only; the band is checked by
    # the SP stage, which can always fall back to b = c = 0, whose response the integral-time limit keeps a lag.
    dr = IFTTuner(rig, c0, np.zeros(r_sp.size), reference_model=None, free=("kp", "ki", "kd"), random_state=seed,
                  bounds=BOUNDS, constraints=integral_time_rows(TAU_D, DT, exact=True),
                  **{**common, "model": SensitivityLimit(model, MS_MAX)}).fit(DR_FACTOR * it)
    rig.disturbance = None
    kp_dr, _, kd_dr = dr.controller_.parameters[:3]
    sp_free = ("b", "c") if kd_dr / TF > 1e-6 * kp_dr else ("b",)
    sp = IFTTuner(rig, dr.controller_, r_sp, reference_model=Td, free=sp_free, random_state=seed + 1, bounds=BOUNDS,
                  tol=SP_TOL, patience=it + 1, **common).fit(max(it // 2, 1))
    two = sp.controller_
    rig.disturbance = d_comb
    one_t = IFTTuner(rig, PID(*START, dt=DT, tf=TF), r_comb, reference_model=Td, random_state=seed + 2,
                     bounds={k: BOUNDS[k] for k in ("kp", "ki", "kd")}, **common).fit(DR_FACTOR * it + max(it // 2, 1))
    one = one_t.controller_
    rig.disturbance = None

    # Noise-free evaluation on every object (each with its own hold voltage), same records, same weights.
    w = {"weight_u": WEIGHT_U, "L_u": L_U}
    yd_sp = q_filter(*q_from_z(*Td), r_sp)
    yd_comb = q_filter(*q_from_z(*Td), r_comb)
    ctrls = (("2-DOF start", c0), ("2-DOF tuned", two), ("1-DOF tuned", one))
    per_object, band_ok = [], True
    for k, ob in enumerate(objects):
        bench = noise_free(rig) if k == TUNING_OBJECT else noise_free(make_rig(ob, seed, cfg["segments"], d_rec))
        row = {"size_m": ob["size"], "stiffness_N_per_m": ob["stiffness"], "hold_voltage_V": bench.hold_voltage,
               "tuning_object": k == TUNING_OBJECT, "controllers": {}}
        for label, ctrl in ctrls:
            bench.disturbance = d_dr
            e_dr = bench.run(np.zeros(r_sp.size), ctrl)
            bench.disturbance = None
            e_sp = bench.run(r_sp, ctrl)
            bench.disturbance = d_comb
            e_c = bench.run(r_comb, ctrl)
            bench.disturbance = None
            # Noise-free: the measured deviation is the true force deviation (the slip included).
            peak = HOLD + max(float(np.max(e_dr.y)), float(np.max(e_sp.y)), float(np.max(e_c.y)))
            low = HOLD + min(float(np.min(e_dr.y)), float(np.min(e_sp.y)), float(np.min(e_c.y)))
            ok = bool(f_min <= low and peak <= f_max)
            if label != "2-DOF start":
                band_ok = band_ok and ok
            row["controllers"][label] = {
                "J_DR": criterion(e_dr.y, e_dr.u, None, **w) + band_criterion(e_dr.y, upper),
                "J_SP": criterion(e_sp.y, e_sp.u, yd_sp, **w) + band_criterion(e_sp.y, upper),
                "J_combined": criterion(e_c.y, e_c.u, yd_comb, **w) + band_criterion(e_c.y, upper),
                "peak_force_N": peak, "lowest_force_N": low, "band_respected": ok,
                "overshoot_SP": float(np.max(e_sp.y) / STEP - 1.0),
                "saturated": bool(e_dr.saturated or e_sp.saturated or e_c.saturated),
                "y_sp": e_sp.y, "y_dr": e_dr.y, "u_sp": e_sp.u}
        per_object.append(row)
    tun = per_object[TUNING_OBJECT]["controllers"]

    def crit(name, e, c):
        return {"name": name, "J_DR": e["J_DR"], "J_SP": e["J_SP"], "J_combined": e["J_combined"],
                "Ms": robust.sensitivity_peak(c), "peak_force_uN": 1e6 * e["peak_force_N"]}

    comparison = {"evaluation": "(stiff cell; DR: 1.5 uN slip, SP: 4 -> 7 uN step; hard limit 10 uN in J)",
                  "tuned": crit("2-DOF PID, DR then SP", tun["2-DOF tuned"], two),
                  "alternative": crit("1-DOF PID, same tasks", tun["1-DOF tuned"], one),
                  "start": crit("start PID", tun["2-DOF start"], c0)}
    s_dr, s_sp, s_one = (tuner_summary(t, model) for t in (dr, sp, one_t))
    t = np.arange(r_sp.size) * DT
    traces = {
        "grip force, set-point step (stiff cell) [uN]": {
            "t": t, "ylabel": "F [uN]",
            "series": {"reference": 1e6 * (HOLD + r_sp), "desired": 1e6 * (HOLD + yd_sp),
                       "band upper edge": np.full(t.size, 1e6 * f_max),
                       **{lab: 1e6 * (HOLD + tun[lab]["y_sp"]) for lab, _ in ctrls}}},
        "grip force, object slips (stiff cell) [uN]": {
            "t": t, "ylabel": "F [uN]",
            "series": {"band lower edge": np.full(t.size, 1e6 * f_min),
                       **{lab: 1e6 * (HOLD + tun[lab]["y_dr"]) for lab, _ in ctrls}}},
    }
    strip = lambda e: {k: v for k, v in e.items() if k not in ("y_sp", "y_dr", "u_sp")}  # noqa: E731
    for row in per_object:
        row["controllers"] = {k: strip(v) for k, v in row["controllers"].items()}
    details = {
        "mechanics": {"gap_m": rig.device.gap, "strip": rig.geometry.to_dict(), "force_gain_N_per_V": G,
                      "design": "shipped default design" if design is None else "--design file",
                      "force_sensor": {"type": "strain gauge on the jaw flexure",
                                       "sensitivity_V_per_N": GAUGE.sensitivity,
                                       "force_noise_N": GAUGE.force_noise}},
        "band_N": [f_min, f_max], "hold_force_N": HOLD, "set_point_step_N": STEP, "slip_N": SLIP,
        "band_respected": band_ok, "dt_s": DT, "desired_time_constant_s": TAU_D,
        "sensitivity_peak_limit": MS_MAX, "dr_integral_time_min_s": integral_time_limit(TAU_D, DT)[0]["ki"],
        "start_gains": dict(zip(("kp", "ki", "kd"), START)), "bounds": BOUNDS, "weight_u": WEIGHT_U,
        "stages": {
            "disturbance_rejection": {k: s_dr[k] for k in ("criterion_initial", "criterion_final", "experiments",
                                                            "status")},
            "set_point": {"free": list(sp_free), **{k: s_sp[k] for k in ("criterion_initial", "criterion_final",
                                                                         "experiments", "status")}},
            "one_dof": {"controller": s_one["controller_final"],
                        **{k: s_one[k] for k in ("criterion_initial", "criterion_final", "experiments", "status")}}},
        "objects": per_object,
        "one_dof_over_two_dof_DR": tun["1-DOF tuned"]["J_DR"] / tun["2-DOF tuned"]["J_DR"],
        "one_dof_over_two_dof_SP": tun["1-DOF tuned"]["J_SP"] / tun["2-DOF tuned"]["J_SP"],
    }
    return staged_result("gripper", size, seed, (s_dr, s_sp, s_one), model, c0, two,
                         (tun["2-DOF start"]["J_combined"], tun["2-DOF tuned"]["J_combined"]), details=details,
                         traces=traces, comparison=comparison,
                         units={"output": "N (grip force deviation from the hold force)",
                                "criterion": "N^2 (noise-free combined record, stiff cell, band term included)"})
