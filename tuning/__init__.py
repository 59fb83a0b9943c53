"""Controller tuning for IPMC devices: classical and algorithmic Iterative Feedback Tuning.

Controllers (`PI`, `PID`, `PID2DOF`, `LinearController`), plants behind one
experiment interface (`DiscretePlant`, `IPMCPlant`), the IFT criterion and
`IFTTuner` with the experiment-based ("classical"), CasADi ("algorithmic")
and "hybrid" gradient routes, and the cross-check between them
(`tuning.crosscheck.run_crosscheck`); the drying, noisy `VirtualRig`, online
IFT on periodic references (`OnlineIFT`), gain schedules fitted with cvxpy
(`fit_gain_schedule`) and the book"s device cases (`tuning.cases.run_case`).
"""

from __future__ import annotations

import importlib
import sys
import types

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


def __getattr__(name: str):
    # PEP 562: import a submodule only when one of its names is first used, so that
    # ``ipmc --help`` or ``ipmc identify`` do not pay for modules they never touch.
    module = _EXPORTS.get(name)
    if module is None:
        if name in _SUBMODULES:
            return importlib.import_module(f"{__name__}.{name}")
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(module, __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))


class _Package(types.ModuleType):
    """The package module; keeps public functions that share their submodule's name.

    When a submodule such as ``closed_loop`` is imported, the import system
    sets the package attribute of that name to the module; the public name is
    the function, so that assignment takes the function from the module.
    """

    def __setattr__(self, name: str, value) -> None:
        if isinstance(value, types.ModuleType) and _EXPORTS.get(name) == "." + name and hasattr(value, name):
            value = getattr(value, name)
        super().__setattr__(name, value)


sys.modules[__name__].__class__ = _Package
