"""Device models driven by the IPMC strip, and their design tools."""

from __future__ import annotations

import importlib
import sys
import types

#: Public name -> submodule that defines it (imported on first use).
_EXPORTS = {
    "STATIC_OUTPUTS": ".strip",
    "StaticResponse": ".strip",
    "StripActuator": ".strip",
    "ManipulatorDesign": ".micromanipulator",
    "ManipulatorPerformance": ".micromanipulator",
    "Micromanipulator": ".micromanipulator",
    "tip_position": ".micromanipulator",
    "Micropump": ".micropump",
    "PumpDesign": ".micropump",
    "PumpPerformance": ".micropump",
    "membrane_stiffness": ".micropump",
    "swept_volume": ".micropump",
    "DesignProblem": ".optimize",
    "DesignResult": ".optimize",
    "optimize": ".optimize",
    "solve_derivative_free": ".optimize",
    "Spec": ".specs",
    "load_spec": ".specs",
    "GripperDesign": ".microgripper",
    "Microgripper": ".microgripper",
    "design_for_band": ".microgripper",
    "FingerEquilibrium": ".finger_joint",
    "FingerJoint": ".finger_joint",
    "FingerResponse": ".finger_joint",
    "StepperFigures": ".stepper_motor",
    "StepperMotor": ".stepper_motor",
    "SteppingResponse": ".stepper_motor",
    "CuttingResponse": ".surgical_tool",
    "StrainGauge": ".surgical_tool",
    "SurgicalTool": ".surgical_tool",
    "Tissue": ".surgical_tool",
}
#: Submodules reachable as attributes of the package.
_SUBMODULES = ("cli", "finger_joint", "microgripper", "micromanipulator", "micropump", "optimize", "specs", "stepper_motor", "strip", "surgical_tool")

__all__ = ["STATIC_OUTPUTS", "StaticResponse", "StripActuator", "ManipulatorDesign", "ManipulatorPerformance", "Micromanipulator", "tip_position", "Micropump", "PumpDesign", "PumpPerformance", "membrane_stiffness", "swept_volume", "DesignProblem", "DesignResult", "optimize", "solve_derivative_free", "Spec", "load_spec", "GripperDesign", "Microgripper", "design_for_band", "FingerEquilibrium", "FingerJoint", "FingerResponse", "StepperFigures", "StepperMotor", "SteppingResponse", "CuttingResponse", "StrainGauge", "SurgicalTool", "Tissue"]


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
