"""Controller tuning for IPMC devices: classical and algorithmic Iterative Feedback Tuning.

Controllers (`PI`, `PID`, `PID2DOF`, `LinearController`), plants behind one
experiment interface (`DiscretePlant`, `IPMCPlant`), the IFT criterion and
`IFTTuner` with the experiment-based ("classical"), CasADi ("algorithmic")
and "hybrid" gradient routes, and the cross-check between them
(`tuning.crosscheck.run_crosscheck`); the drying, noisy `VirtualRig`, online
IFT on periodic references (`OnlineIFT`), gain schedules fitted with cvxpy
(`fit_gain_schedule`) and the book's device cases (`tuning.cases.run_case`).
"""

from __future__ import annotations

from ipmc_opt._lazy import lazy_package

#: Public name -> submodule that defines it (imported on first use).
_EXPORTS = {
    "PI": ".controllers",
    "PID": ".controllers",
    "PID2DOF": ".controllers",
    "Controller": ".controllers",
    "LinearController": ".controllers",
    "CriterionSettings": ".criterion",
    "criterion": ".criterion",
    "criterion_gradient": ".criterion",
    "ClosedLoop": ".closed_loop",
    "closed_loop": ".closed_loop",
    "IFTTuner": ".ift",
    "IterationRecord": ".ift",
    "constrained_step": ".ift",
    "ift_gradient": ".ift",
    "ift_sensitivities": ".ift",
    "DiscretePlant": ".plants",
    "ExperimentData": ".plants",
    "IPMCPlant": ".plants",
    "VirtualRig": ".rig",
    "OnlineIFT": ".online",
    "GainSchedule": ".schedule",
    "fit_gain_schedule": ".schedule",
}
#: Submodules reachable as attributes of the package.
_SUBMODULES = ("cases", "cli", "closed_loop", "controllers", "criterion", "crosscheck", "ift", "online", "plants", "rig", "schedule")

__all__ = ["Controller", "PI", "PID", "PID2DOF", "LinearController", "DiscretePlant", "IPMCPlant", "ExperimentData", "criterion", "criterion_gradient", "CriterionSettings", "ClosedLoop", "closed_loop", "IFTTuner", "IterationRecord", "ift_gradient", "ift_sensitivities", "constrained_step", "VirtualRig", "OnlineIFT", "GainSchedule", "fit_gain_schedule"]

# Submodules are imported when one of their names is first used (see ipmc_opt._lazy).
lazy_package(__name__, _EXPORTS, _SUBMODULES)
