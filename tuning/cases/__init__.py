"""The book's control cases on the virtual rig, one module per device.

Every case builds a `tuning.rig.VirtualRig` (the IPMC strip model with a
perturbed, drying strip and sensor noise) with the device's mechanics, tunes
its controller by IFT and returns a `CaseResult`: initial and final
criterion, plant experiments used, stability and saturation flags, the final
controller and case-specific comparisons. ``size="ci"`` keeps each case to
well under a minute (short records, few iterations, 6-8 strip segments);
``size="full"`` runs the longer version.

=============  ================================================================
case           what it shows
=============  ================================================================
position       tip-position PID, step + sinusoid tracking, classical IFT
finger         rotary finger joint: PID tuned at several amplitudes, cvxpy gain
               schedule K(amplitude) against the best single PID
pump           micropump membrane: online IFT over consecutive periods of the
               0.1 Hz / 0.05 Hz, 100 um / 300 um references (capped at the
               designed membrane's plate-law limit) on a drying strip
manipulator    2-DOF PID tuned for disturbance rejection, then set point,
               against a 1-DOF PID tuned on the same criterion
manipulator2d  both axes of the designed manipulator tracking a square and a
               circle of the tool tip, one IFT-tuned 2-DOF PID per axis
surgical       cutting-force PI with a gain schedule over the commanded force
gripper        grip force of the designed microgripper on the spec's objects:
               2-DOF PID (DR: a slipping object, then SP) against a 1-DOF PID,
               the band's upper edge a hard limit
=============  ================================================================
"""

from __future__ import annotations

import importlib
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ipmc_opt.fileio import JSONResultMixin, jsonable, json_text, save_figure_atomic, write_text_atomic
from ipmc_opt import InputError
from ipmc_opt.api import integer_seed, renamed_keywords
from ipmc_opt.units import display_factor, split_unit_suffix

__all__ = ["CASES", "DESIGNED", "SIZES", "CaseResult", "run_case", "plot_case", "write_json", "tuner_summary",
           "comparison_table", "worst_status", "noise_free"]

#: Case name -> (module, one-line description).
CASES = {
    "position": ("tuning.cases.position", "IPMC tip-position PID: step and sinusoid tracking, classical IFT"),
    "finger": ("tuning.cases.finger", "rotary finger joint: gain-scheduled PID (cvxpy) vs the best single PID"),
    "pump": ("tuning.cases.pump", "micropump membrane: online IFT on periodic references, drying strip"),
    "manipulator": ("tuning.cases.manipulator", "micromanipulator axis: 2-DOF PID (DR then SP) vs 1-DOF"),
    "manipulator2d": ("tuning.cases.manipulator2d",
                      "two-axis micromanipulator: square and circle tip path, one 2-DOF PID per axis by IFT"),
    "surgical": ("tuning.cases.surgical", "cutting tool: gain-scheduled PI force control against tissue"),
    "gripper": ("tuning.cases.gripper", "microgripper grip force: 2-DOF PID (slip, then set point) vs 1-DOF, "
                                        "10 uN hard limit"),
}
#: Problem sizes every case accepts.
SIZES = ("ci", "full")


@dataclass
class CaseResult(JSONResultMixin):
    """Outcome of one control case.

    Attributes
    ----------
    case, size : str
        Case name and problem size.
    seed : int
        Seed of the rig (strip perturbation and noise).
    criterion_initial, criterion_final : float
        Criterion J of the starting and of the tuned controller, as measured on
        the rig in the tuner's first and final normal experiments (for cases
        with several tuning runs: their sum, see ``details``).
    experiments : int
        Plant (rig) experiments the tuning used.
    closed_loop_stable : bool
        The tuned controller gives a stable loop on the nominal model.
    applied_stable : bool
        Every controller the tuning ran on the rig gives a stable loop on the
        nominal model (the safeguards never let an unstable one through).
    rejected_iterations, unstable_iterations : int
        Iterations in which the safeguards rejected a proposed step (any
        reason) / rejected it because the loop would be unstable on the
        model; a rejected step is halved and never reaches the rig.
    saturated : bool
        Some tuning experiment hit the +-3 V drive limit (the IFT identities
        then do not hold; such iterations are flagged).
    saturated_iterations : list of int
        Iterations with the ``saturated`` flag.
    controller_initial, controller_final : dict
        Controller descriptions (`Controller.to_dict`).
    history : list of dict
        Per iteration: criterion, parameters, experiments so far, flags.
    details : dict
        Case-specific numbers (comparisons, schedules, per-amplitude criteria).
    units : dict
        Units of the controlled output and the criterion.
    seconds : float
        Wall time of the case [s].
    traces : dict
        Time records for figures (not serialised): panel title -> dict with
        ``t`` and labelled series.
    status : str
        Worst tuner status of the case: ``"stalled"`` if any tuning stalled,
        else ``"max_iterations"`` or ``"converged"``.
    status_message : str
        The stalled tuner's message ("" otherwise).
    comparison : dict
        ``{"alternative": {...}, "tuned": {...}, "start": {...}}``: criteria of
        the tuned controller, of the best simpler alternative and of the start
        on the same noise-free evaluation experiments (see `comparison_table`);
        ``"alternative"`` names itself under ``"name"``.
    """

    case: str
    size: str
    seed: int
    criterion_initial: float
    criterion_final: float
    experiments: int
    closed_loop_stable: bool
    applied_stable: bool
    rejected_iterations: int
    unstable_iterations: int
    saturated: bool
    saturated_iterations: list
    controller_initial: dict
    controller_final: dict
    history: list
    details: dict = field(default_factory=dict)
    units: dict = field(default_factory=dict)
    seconds: float = 0.0
    traces: dict = field(default_factory=dict, repr=False)
    status: str = "max_iterations"
    status_message: str = ""
    comparison: dict = field(default_factory=dict)

    @property
    def improvement(self) -> float:
        """Improvement ratio J_initial / J_final (> 1: better)."""
        return self.criterion_initial / self.criterion_final if self.criterion_final > 0 else math.inf

    @property
    def stable(self) -> bool:
        """The tuned loop and every loop run during tuning are stable on the model."""
        return bool(self.closed_loop_stable and self.applied_stable)

    def to_dict(self) -> dict:
        """Strict JSON data (traces excluded; `ipmc_opt.fileio.jsonable`: a NaN is a NumericalError, never null)."""
        ratio = self.improvement
        return jsonable({
            "case": self.case, "size": self.size, "seed": self.seed,
            "description": CASES[self.case][1] if self.case in CASES else "",
            "criterion": {"initial": self.criterion_initial, "final": self.criterion_final,
                          "improvement_ratio": ratio if math.isfinite(ratio) else None,  # None: J_final = 0
                          "unit": self.units.get("criterion", "")},
            "experiments": self.experiments,
            "status": self.status, "status_message": self.status_message,
            "comparison": self.comparison,
            "stability": {"closed_loop_stable_on_model": self.closed_loop_stable,
                          "applied_controllers_stable_on_model": self.applied_stable,
                          "rejected_iterations": self.rejected_iterations,
                          "unstable_iterations": self.unstable_iterations,
                          "no_rejected_or_unstable_iterations": self.rejected_iterations == 0
                          and self.unstable_iterations == 0},
            "saturation": {"any": self.saturated, "iterations": self.saturated_iterations},
            "controller": {"initial": self.controller_initial, "final": self.controller_final},
            "units": self.units,
            "details": self.details,
            "history": self.history,
            "seconds": self.seconds,
        }, f"case {self.case}")

    def __str__(self) -> str:
        fin = self.controller_final.get("parameters", {})
        unit_text = self.units.get("criterion", "")
        unit = unit_text.split(" ")[0] if unit_text else ""
        f, shown = display_factor(max(abs(self.criterion_initial), abs(self.criterion_final)), unit)
        note = unit_text[len(unit):].strip()
        lines = [f"case {self.case} ({self.size}, seed {self.seed}): {CASES.get(self.case, ('', ''))[1]}",
                 f"  criterion   {self.criterion_initial * f:.4g} -> {self.criterion_final * f:.4g} "
                 f"(x{self.improvement:.3g} better) {' '.join(x for x in (shown, note) if x)}".rstrip(),
                 f"  experiments {self.experiments}; stable on model: {self.stable}; rejected steps: "
                 f"{self.rejected_iterations} (unstable {self.unstable_iterations}); saturated: {self.saturated}",
                 "  final gains " + ", ".join(f"{k} = {v:.4g}" for k, v in fin.items())]
        if self.comparison:
            lines += comparison_table(self.comparison, unit)
        if self.status_message:
            lines.append(f"  {self.status_message}")
        path = self.details.get("path")
        if path:  # a 2-D tip path (manipulator2d): the errors a user reads, in um and deg
            a, b = path["start"], path["tuned"]
            lines.append(f"  tip path error RMS {1e6 * a['path_error_rms_m']:.0f} -> "
                         f"{1e6 * b['path_error_rms_m']:.0f} um (max {1e6 * b['path_error_max_m']:.0f} um); "
                         f"worst axis {b['worst_axis']}: {math.degrees(b['worst_axis_error_rms_rad']):.3g} deg RMS")
        lines.append(f"  {self.seconds:.1f} s")
        return "\n".join(lines)


def comparison_table(comparison: dict, criterion_unit: str = "") -> list[str]:
    """Lines of a small table: tuned vs the best simpler alternative vs the start, one column per criterion.

    Figures are printed in human units: a key with a unit suffix
    (``rms_error_m``) in um or mm, the criteria ``J*`` in the display unit of
    ``criterion_unit`` (``m^2`` -> um^2); the JSON keeps SI.

    Parameters
    ----------
    comparison : dict
        ``{"alternative": {...}, "tuned": {...}, "start": {...}}``; every entry
        maps criterion names to values (``"name"`` labels the row).
    criterion_unit : str, optional
        SI unit of the ``J*`` columns (the first word of the case's criterion unit).

    Returns
    -------
    list of str
    """
    rows = [("tuned", comparison["tuned"]), ("alternative", comparison["alternative"]),
            ("start", comparison["start"])]
    keys = [k for k, v in comparison["tuned"].items() if k != "name" and isinstance(v, (int, float))]
    heads, factors = [], []
    for k in keys:
        name, unit = split_unit_suffix(k)
        if unit is None and k.startswith("J") and criterion_unit:
            unit = criterion_unit
        # one unit per column, chosen from the largest entry (the start)
        f, shown = display_factor(max(abs(r[k]) for _, r in rows), unit) if unit else (1.0, "")
        heads.append(f"{name} [{shown}]" if shown else name)
        factors.append(f)
    out = ["  noise-free evaluation " + comparison.get("evaluation", "")]
    width = [max(12, len(h) + 2) for h in heads]
    out.append("  " + f"{'':<40}" + "".join(f"{h:>{w}}" for h, w in zip(heads, width)))
    for label, row in rows:
        name = f"{label}: {row.get('name', '')}"[:39]
        out.append("  " + f"{name:<40}" + "".join(f"{row[k] * f:>{w}.4g}" for k, f, w in zip(keys, factors, width)))
    alt = comparison["alternative"]
    ratios = [f"{split_unit_suffix(k)[0]} x{alt[k] / comparison['tuned'][k]:.3g}" for k in keys
              if comparison["tuned"][k] > 0]
    out.append("  alternative / tuned: " + ", ".join(ratios))
    return out


def worst_status(summaries: list[dict] | tuple[dict, ...]) -> tuple[str, str]:
    """The case status from its tuners' summaries: stalled beats max_iterations beats converged.

    Parameters
    ----------
    summaries : sequence of dict
        `tuner_summary` results.

    Returns
    -------
    status, message : str
    """
    order = {"stalled": 0, "max_iterations": 1, "converged": 2}
    worst = min(summaries, key=lambda s: order.get(s.get("status", "max_iterations"), 1))
    return worst.get("status", "max_iterations"), worst.get("status_message", "")


def noise_free(rig: object) -> object:
    """A noise-free copy of a rig (same strip, same clock) for evaluation experiments.

    The comparisons of the cases run every controller on the same noise-free
    experiments, so their numbers differ by the controllers only; the copy
    leaves the rig itself (its clock, its experiment count) untouched.

    Parameters
    ----------
    rig : plant with ``noise_std``

    Returns
    -------
    plant
    """
    import copy

    twin = copy.copy(rig)
    twin.noise_std = 0.0
    return twin


def tuner_summary(tuner, model) -> dict:
    """Criterion, experiments, stability and saturation numbers of a fitted `IFTTuner`.

    Parameters
    ----------
    tuner : IFTTuner
        Fitted tuner.
    model : object with ``is_closed_loop_stable``
        The nominal model the final controller is checked on.

    Returns
    -------
    dict
        Keys ``criterion_initial``, ``criterion_final``, ``experiments``,
        ``closed_loop_stable``, ``applied_stable``, ``rejected_iterations``, ``unstable_iterations``,
        ``saturated``, ``saturated_iterations``, ``controller_initial``,
        ``controller_final``, ``history`` (the `CaseResult` fields), ``status``, ``status_message``.
    """
    hist = tuner.history_
    rejected = [h.iteration for h in hist if any(f.startswith("rejected") or f == "step_rejected" for f in h.flags)]
    unstable = [h.iteration for h in hist if "rejected_unstable" in h.flags]
    sat = [h.iteration for h in hist if "saturated" in h.flags]
    names = tuner.controller.parameter_names
    return {
        "criterion_initial": float(tuner.initial_criterion_),
        "criterion_final": float(tuner.criterion_),
        "experiments": int(tuner.experiments_),
        "closed_loop_stable": bool(model.is_closed_loop_stable(tuner.controller_)),
        "applied_stable": all(bool(model.is_closed_loop_stable(tuner.controller.with_parameters(h.parameters)))
                              for h in hist),
        "rejected_iterations": len(rejected),
        "unstable_iterations": len(unstable),
        "saturated": bool(sat),
        "saturated_iterations": sat,
        "controller_initial": tuner.controller.to_dict(),
        "controller_final": tuner.controller_.to_dict(),
        "status": getattr(tuner, "status_", "max_iterations"),
        "status_message": getattr(tuner, "status_message_", ""),
        "history": [{"iteration": h.iteration, "criterion": h.criterion,
                     "parameters": dict(zip(names, np.asarray(h.parameters, float).tolist())),
                     "experiments_total": h.experiments_total, "gamma": h.gamma, "flags": list(h.flags)}
                    for h in hist],
    }


def _module(name: str):
    if name not in CASES:
        raise InputError(f"unknown case {name!r}; choose one of {', '.join(CASES)}")
    return importlib.import_module(CASES[name][0])


#: Cases that tune a designed device, and the device kind their design file must hold.
DESIGNED = {"pump": "pump", "manipulator": "manipulator", "manipulator2d": "manipulator", "finger": "finger",
            "surgical": "surgical", "gripper": "gripper"}


@renamed_keywords(seed="random_state")
def run_case(name: str, size: str = "ci", random_state: int | np.random.Generator = 0,
             design: dict | None = None) -> CaseResult:
    """Run one control case.

    Parameters
    ----------
    name : str
        One of `CASES`.
    size : {"ci", "full"}, optional
        Problem size (default "ci": under a minute).
    random_state : int or numpy.random.Generator, optional
        Seed of the rig's strip perturbation and noise (default 0; a Generator
        gives one integer seed). ``seed=`` is its deprecated alias.
    design : dict, optional
        Design record of the case's device (`design.pipeline.read_design`;
        cases in `DESIGNED` only; default: the shipped default design).

    Returns
    -------
    CaseResult
    """
    if design is not None:
        if name not in DESIGNED:
            raise InputError(f"case {name!r} does not tune a designed device; --design applies to "
                             f"{', '.join(DESIGNED)}")
        if design.get("device") != DESIGNED[name]:
            raise InputError(f"case {name!r} tunes a {DESIGNED[name]} but the design file is for a "
                             f"{design.get('device')!r}; design one with `ipmc design {DESIGNED[name]} --out FILE`")
    if size not in SIZES:
        raise InputError(f"size = {size!r}; choose one of {', '.join(SIZES)}")
    seed = integer_seed(random_state)
    mod = _module(name)
    t0 = time.perf_counter()
    res = mod.run(size=size, seed=seed) if design is None else mod.run(size=size, seed=seed, design=design)
    res.seconds = time.perf_counter() - t0
    return res


def plot_case(result: CaseResult, path: str | os.PathLike) -> None:
    """Figure of a case: its time traces and the criterion over the iterations.

    Parameters
    ----------
    result : CaseResult
        A result with traces (from `run_case`).
    path : path-like
        Output image (PNG, PDF, SVG: by extension), written atomically.
    """
    # a Figure of its own (no pyplot): the caller's backend and open figures are left alone
    from matplotlib.figure import Figure

    panels = list(result.traces.items())
    n = len(panels) + 1
    ncol = 2 if n > 2 else 1
    nrow = math.ceil(n / ncol)
    fig = Figure(figsize=(6.0 * ncol, 2.8 * nrow))
    axes = fig.subplots(nrow, ncol, squeeze=False)
    axes = axes.ravel()
    for ax, (title, panel) in zip(axes, panels):
        x = panel.get("t")
        for label, series in panel["series"].items():
            style = "--" if label.startswith(("reference", "desired")) else "-"
            ax.plot(x if x is not None else np.arange(len(series)), series, style, label=label, lw=1.2)
        for label, (px, py) in panel.get("xy", {}).items():  # x-y panels (a path in a plane)
            ax.plot(px, py, "-", label=label, lw=1.0)
            ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(title, fontsize=9)
        ax.set_xlabel(panel.get("xlabel", "time [s]"))
        ax.set_ylabel(panel.get("ylabel", ""))
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
    ax = axes[len(panels)]
    J = [h["criterion"] for h in result.history]
    ax.semilogy(np.arange(len(J)), J, "o-")
    ax.set_title(f"criterion over the iterations ({result.experiments} experiments)", fontsize=9)
    ax.set_xlabel("gain update" if result.case == "pump" else "iteration")
    ax.set_ylabel(f"J [{result.units.get('criterion', '').split(' ')[0]}]")
    ax.grid(alpha=0.3)
    for extra in axes[n:]:
        extra.set_visible(False)
    fig.suptitle(f"{result.case}: J {result.criterion_initial:.3g} -> {result.criterion_final:.3g}", fontsize=10)
    fig.tight_layout()
    save_figure_atomic(fig, path, dpi=110)


def write_json(data: dict, path: str | os.PathLike) -> None:
    """Write ``data`` as JSON to ``path`` atomically (temporary file + `os.replace`).

    Parameters
    ----------
    data : dict
        Result data (numpy values are converted; a NaN or Inf is a NumericalError, not null).
    path : path-like
        Output file; its folder must exist.
    """
    path = Path(path)
    folder = path.parent if str(path.parent) else Path(".")
    if not folder.is_dir():
        raise InputError(f"--out {str(path)!r}: folder {str(folder)!r} does not exist")
    write_text_atomic(path, json_text(data))
