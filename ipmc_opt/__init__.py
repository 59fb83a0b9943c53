"""ipmc-opt: a physics-based, scalable, differentiable IPMC strip model in CasADi."""

from .errors import InputError
from .geometry import Geometry
from .parameters import PARAM_NAMES, Parameter, Parameters
from .model import OUTPUTS, IPMCModel, SimulationResult

__all__ = ["Geometry", "Parameters", "Parameter", "PARAM_NAMES", "IPMCModel", "SimulationResult", "OUTPUTS", "InputError"]
__version__ = "0.1.0"
