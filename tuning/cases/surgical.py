"""Case `surgical`: gain-scheduled PI force control of the cutting tool.

Mechanics: `design.surgical_tool.SurgicalTool` with its default tissue and
sensor: the strip carries a 20 mg blade (with it, the blade has a lightly
damped mode near 10 Hz); the tissue is a stiffening spring
``F = k_0 delta + k_2 delta^2`` up to the cutting threshold F_c = 0.2 mN, then
the cut advances irreversibly with a constant cutting force per depth
f_d = 0.1 N/m; a strain gauge on the blade flexure reads the force through a
50 Hz low-pass (the measured output, plus 2 uN noise, sampled at 100 Hz).
Every experiment starts at rest on fresh tissue. The local voltage-to-force
gain drops by half once the blade cuts (the cutting resistance is in series
with the spring), so the PI is gain scheduled on the commanded force.

Procedure as for the finger (`tuning.cases._scheduling`): classical IFT of the
PI at commanded forces below and above the cutting threshold (smoothed force
steps), a cvxpy schedule K(F), the best single PI, and the comparison on the
rig. ``details["cutting"]`` lists the depth reached against the commanded
force with the scheduled controller (force control sets the cutting depth).
"""

from __future__ import annotations

import numpy as np

import ipmc_opt

from ..controllers import PI
from ..plants import IPMCPlant, device_plant
from ..rig import VirtualRig
from ..schedule import GainSchedule
from . import CaseResult
from ._scheduling import schedule_case
from ._references import first_order_model, cosine_step

__all__ = ["DT", "NOISE", "RAMP", "TAU_D", "START", "BOUNDS", "SIZES", "make_tool", "make_rig", "contact_model",
           "force_reference", "reference_model", "run"]

DT = 0.01                   # sampling period [s] (100 Hz)
NOISE = 2e-6                # force sensor noise [N]
RAMP = 0.5                  # duration of the smoothed force step [s]
TAU_D = 0.3                 # desired loop time constant [s]
START = (500.0, 3000.0)     # starting PI: kp [V/N], ki [V/(N s)]
BOUNDS = {"kp": (0.0, 2e4), "ki": (0.0, 2e5)}
SIZES = {"ci": {"forces": (0.08e-3, 0.16e-3, 0.28e-3), "evaluate": (0.12e-3, 0.24e-3), "seconds": 2.5,
                "iterations": 5, "segments": 6},
         "full": {"forces": (0.06e-3, 0.1e-3, 0.14e-3, 0.18e-3, 0.22e-3, 0.26e-3, 0.3e-3),
                  "evaluate": (0.08e-3, 0.12e-3, 0.16e-3, 0.2e-3, 0.24e-3, 0.28e-3), "seconds": 4.0,
                  "iterations": 8, "segments": 8}}


def make_tool(segments: int = 6, design: dict | None = None):
    """The cutting tool of a design file (default: the shipped design: spec tissue, 20 mg blade, reference strip).

    Parameters
    ----------
    segments : int, optional
    design : dict, optional
        A design record of ``ipmc design surgical``.

    Returns
    -------
    design.surgical_tool.SurgicalTool
    """
    from design.pipeline import default_design, device_from_design

    d = default_design("surgical") if design is None else design
    return device_from_design(d, "surgical", n_segments=segments)


def make_rig(seed: int, segments: int = 6, drift=None, design: dict | None = None) -> VirtualRig:
    """The tool rig: measured blade force at 100 Hz, 2 uN noise.

    Parameters
    ----------
    seed : int
    segments : int, optional
    drift : mapping, optional
        Drift of the rig's strip (default none, see below).
    design : dict, optional
        Surgical-tool design record (default: the shipped one).

    Returns
    -------
    VirtualRig
    """
    tool = make_tool(segments, design)
    # No drying by default: the gains tuned at different amplitudes (run one after the
    # other) must differ because of the operating point, not because the strip dried
    # in between (a drifting strip is the online-IFT case, `pump`).
    return device_plant(tool, DT, "measured_force", rig=True, noise_std=NOISE, random_state=seed,
                        drift={} if drift is None else drift)


def contact_model(rig: VirtualRig, force: float) -> IPMCPlant:
    """The nominal tool linearised in contact, for the safeguards' stability checks.

    At rest the blade only touches the tissue, and the cut depth is a pure
    memory (a ratchet: its linearised pole sits exactly at z = 1 whatever the
    controller; the tool declares it in ``memory_states`` and the plant drops
    it), so the operating point is the steady state holding ``force`` in the
    elastic regime (below the cutting threshold, where the cut depth is
    decoupled).

    Parameters
    ----------
    rig : VirtualRig
        The tool rig (`make_rig`).
    force : float
        Contact force of the operating point [N] (below the cutting threshold).

    Returns
    -------
    IPMCPlant
        The nominal plant with ``operating_voltage`` holding ``force``.
    """
    tool = rig.device
    if not 0 < force < tool.tissue.cut_force:
        raise ipmc_opt.InputError(f"force = {force!r} N: the operating point must lie in the elastic regime, "
                                  f"0 < F < {tool.tissue.cut_force:g} N")
    return rig.nominal_plant(operating_voltage=float(tool.voltage_for_force(force)[0]))


def force_reference(force: float, seconds: float) -> np.ndarray:
    """Smoothed step (cosine ramp from 0.1 s over `RAMP`) to ``force`` [N], ``seconds`` long."""
    return cosine_step(force, 0.1, int(round(seconds / DT)), DT, RAMP)


def reference_model(dt: float = DT, tau: float = TAU_D):
    """First-order desired force response, powers of z."""
    return first_order_model(dt, tau)


def run(size: str = "ci", seed: int = 0, design: dict | None = None) -> CaseResult:
    """Gain-scheduled PI force control tuned by IFT, against the best single PI.

    Parameters
    ----------
    size : {"ci", "full"}
    seed : int
    design : dict, optional
        Surgical-tool design record (`ipmc tune surgical --design FILE`; default: the shipped design).

    Returns
    -------
    CaseResult
    """
    cfg = SIZES[size]
    rig = make_rig(seed, cfg["segments"], design=design)
    tool = rig.device
    forces = np.asarray(cfg["forces"])
    details = {"dt_s": DT, "noise_std_N": NOISE, "desired_time_constant_s": TAU_D,
               "tissue": dict(zip(("k_0_N_per_m", "k_2_N_per_m2", "cut_force_N", "cut_force_per_depth_N_per_m"),
                                  tool.tissue.vector().tolist())),
               "blade_mass_kg": tool.blade_mass,
               "static_gain_N_per_V": dict(zip((f"{1e3 * f:g} mN" for f in forces),
                                               tool.static_gain(forces).tolist()))}
    res = schedule_case(case="surgical", size=size, seed=seed, rig=rig, controller=PI(*START, dt=DT),
                        reference=lambda F: force_reference(F, cfg["seconds"]), amplitudes=forces,
                        evaluate=cfg["evaluate"], reference_model=reference_model(), iterations=cfg["iterations"],
                        bounds=BOUNDS, unit="N", display=lambda v: 1e3 * np.asarray(v), display_unit="mN",
                        output_label="blade force", details=details,
                        units={"output": "N", "criterion": "1 (J / force^2, summed over the commanded forces)"},
                        model=contact_model(rig, float(forces[0])), trust_region=1.0)
    # Depth against commanded force: the design model's closed loop with the tuned schedule
    # (nominal strip), so the cut depth - a state the rig does not measure - is visible.
    gs = GainSchedule.from_dict(res.details["schedule"])
    cut = []
    for F in np.sort(np.concatenate([forces, cfg["evaluate"]])):
        r = force_reference(F, cfg["seconds"])
        t = np.arange(r.size) * DT
        kp, ki = gs(F)
        resp = tool.force_control(t, r, kp=kp, ki=ki)
        cut.append({"commanded_force_N": float(F), "final_force_N": float(resp.force[-1]),
                    "depth_m": float(resp.depth[-1]), "cut_depth_m": float(resp.cut_depth[-1]),
                    "static_depth_m": float(tool.tissue.depth_at_force(F))})
    res.details["cutting"] = cut
    res.traces["depth against commanded force (design model, tuned schedule)"] = {
        "t": np.array([1e3 * c["commanded_force_N"] for c in cut]), "xlabel": "commanded force [mN]",
        "ylabel": "depth [mm]", "series": {"blade depth": np.array([1e3 * c["depth_m"] for c in cut]),
                                           "cut depth": np.array([1e3 * c["cut_depth_m"] for c in cut]),
                                           "static law": np.array([1e3 * c["static_depth_m"] for c in cut])}}
    return res
