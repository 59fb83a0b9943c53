"""Device models driven by the IPMC strip, and their design tools."""

from __future__ import annotations

from ipmc_opt._lazy import lazy_package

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
    "DeviceResponse": ".device",
    "SampledDevice": ".device",
    "StripDevice": ".device",
    "ManipulatorAxes": ".micromanipulator",
    "PumpDevice": ".micropump",
}
#: Submodules reachable as attributes of the package.
_SUBMODULES = ("cli", "device", "pipeline", "yield_study", "finger_joint", "microgripper", "micromanipulator", "micropump", "optimize", "specs", "stepper_motor", "strip", "surgical_tool")

__all__ = ["STATIC_OUTPUTS", "StaticResponse", "StripActuator", "ManipulatorDesign", "ManipulatorPerformance", "Micromanipulator", "tip_position", "Micropump", "PumpDesign", "PumpPerformance", "membrane_stiffness", "swept_volume", "DesignProblem", "DesignResult", "optimize", "solve_derivative_free", "Spec", "load_spec", "GripperDesign", "Microgripper", "design_for_band", "FingerEquilibrium", "FingerJoint", "FingerResponse", "StepperFigures", "StepperMotor", "SteppingResponse", "CuttingResponse", "StrainGauge", "SurgicalTool", "Tissue",
           "DeviceResponse", "SampledDevice", "StripDevice", "ManipulatorAxes", "PumpDevice"]

# Submodules are imported when one of their names is first used (see ipmc_opt._lazy).
lazy_package(__name__, _EXPORTS, _SUBMODULES)
