"""Device models driven by the IPMC strip, and their design tools."""

from .strip import STATIC_OUTPUTS, StaticResponse, StripActuator
from .micromanipulator import ManipulatorDesign, ManipulatorPerformance, Micromanipulator, tip_position
from .micropump import Micropump, PumpDesign, PumpPerformance, membrane_stiffness, swept_volume
from .optimize import DesignProblem, DesignResult, optimize, solve_derivative_free
from .specs import Spec, load_spec
from .microgripper import GripperDesign, Microgripper, design_for_band
from .finger_joint import FingerEquilibrium, FingerJoint, FingerResponse
from .stepper_motor import StepperFigures, StepperMotor, SteppingResponse
from .surgical_tool import CuttingResponse, StrainGauge, SurgicalTool, Tissue
from .device import DeviceResponse, SampledDevice, StripDevice
from .micromanipulator import ManipulatorAxes
from .micropump import PumpDevice

__all__ = ["STATIC_OUTPUTS", "StaticResponse", "StripActuator", "ManipulatorDesign", "ManipulatorPerformance",
           "Micromanipulator", "tip_position", "Micropump", "PumpDesign", "PumpPerformance", "membrane_stiffness",
           "swept_volume", "DesignProblem", "DesignResult", "optimize", "solve_derivative_free", "Spec", "load_spec",
           "GripperDesign", "Microgripper", "design_for_band", "FingerEquilibrium", "FingerJoint", "FingerResponse",
           "StepperFigures", "StepperMotor", "SteppingResponse", "CuttingResponse", "StrainGauge", "SurgicalTool",
           "Tissue", "DeviceResponse", "SampledDevice", "StripDevice", "ManipulatorAxes", "PumpDevice"]
