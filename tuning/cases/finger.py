"""Case `finger`: gain-scheduled PID of the rotary finger joint.

Mechanics: `design.finger_joint.FingerJoint` (the strip's large-deflection
tip drives a lever of arm r_j = 4 mm about the joint; joint spring, damping,
finger inertia; ``y = r_j sin(phi)``), closed through the strip's own
time-stepping scheme by its step (the `design.device.SampledDevice` protocol). The joint angle phi is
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

import numpy as np


from ..controllers import PID
from ..plants import device_plant
from ..rig import VirtualRig
from . import CaseResult
from ._scheduling import schedule_case
from ._references import first_order_model, cosine_step

__all__ = ["DT", "RAMP", "TF", "NOISE", "TAU_D", "START", "BOUNDS", "SIZES", "make_joint", "make_rig",
           "step_reference", "reference_model", "run"]

DT = 0.02                 # sampling period [s] (50 Hz)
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


def make_joint(segments: int = 6, design: dict | None = None):
    """The finger joint of a design file (default: the shipped design, lever arm 4 mm).

    Parameters
    ----------
    segments : int, optional
        Strip segments.
    design : dict, optional
        A design record of ``ipmc design finger``.

    Returns
    -------
    design.finger_joint.FingerJoint
    """
    from design.pipeline import default_design, device_from_design

    return device_from_design(default_design("finger") if design is None else design, "finger", n_segments=segments)


def make_rig(seed: int, segments: int = 6, drift=None, design: dict | None = None) -> VirtualRig:
    """The finger rig: strip + finger joint, joint angle measured at 50 Hz.

    Parameters
    ----------
    seed : int
    segments : int, optional
    drift : mapping, optional
        Drift of the rig's strip (default none, see below).
    design : dict, optional
        Finger design record (default: the shipped one).

    Returns
    -------
    VirtualRig
    """
    joint = make_joint(segments, design)
    # No drying by default: the gains tuned at different amplitudes (run one after the
    # other) must differ because of the operating point, not because the strip dried
    # in between (a drifting strip is the online-IFT case, `pump`).
    return device_plant(joint, DT, "angle", rig=True, noise_std=NOISE, random_state=seed, drift={} if drift is None else drift)


def step_reference(amplitude: float, seconds: float) -> np.ndarray:
    """Smoothed step of ``amplitude`` [rad]: a cosine ramp from 0.1 s over `RAMP` s, ``seconds`` long.

    The ramp keeps the drive off its limit (a bare step kicks the P and D
    terms beyond 3 V at large amplitudes, and saturation breaks the IFT
    identities).
    """
    return cosine_step(amplitude, 0.1, int(round(seconds / DT)), DT, RAMP)


def reference_model(dt: float = DT, tau: float = TAU_D):
    """First-order desired loop (1 - a)/(z - a), a = exp(-dt/tau), powers of z."""
    return first_order_model(dt, tau)


def run(size: str = "ci", seed: int = 0, design: dict | None = None) -> CaseResult:
    """Tune at several amplitudes, fit the schedule, compare with the best single PID.

    Parameters
    ----------
    size : {"ci", "full"}
    seed : int
    design : dict, optional
        Finger design record (`ipmc tune finger --design FILE`; default: the shipped design).

    Returns
    -------
    CaseResult
        Criterion: sum over the tuning amplitudes of J/A^2 (starting PID ->
        tuned PID at each amplitude). ``details`` has the schedule and the
        scheduled-vs-single comparison.
    """
    cfg = SIZES[size]
    rig = make_rig(seed, cfg["segments"], design=design)
    joint = rig.device
    volts = np.array([0.5, 1.5, 3.0])
    details = {"dt_s": DT, "noise_std_rad": NOISE, "desired_time_constant_s": TAU_D,
               "joint": {"lever_arm_m": joint.lever_arm, "joint_stiffness_N_m_per_rad": joint.joint_stiffness,
                         "gain_deg_per_V": {f"{v:g} V": float(np.degrees(g))
                                            for v, g in zip(volts, joint.equilibrium(volts).gain)}}}
    return schedule_case(case="finger", size=size, seed=seed, rig=rig, controller=PID(*START, dt=DT, tf=TF),
                         reference=lambda A: step_reference(A, cfg["seconds"]), amplitudes=cfg["amplitudes"],
                         evaluate=cfg["evaluate"], reference_model=reference_model(), iterations=cfg["iterations"],
                         bounds=BOUNDS, unit="rad", display=np.degrees, display_unit="deg",
                         output_label="joint angle", details=details,
                         units={"output": "rad", "criterion": "1 (J / amplitude^2, summed over amplitudes)"})
