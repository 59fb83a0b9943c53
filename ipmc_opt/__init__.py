"""ipmc-opt: a physics-based, scalable, differentiable IPMC strip model in CasADi."""

from __future__ import annotations

from ._lazy import lazy_package

__version__ = "0.1.0"
#: Public name -> submodule that defines it (imported on first use).
_EXPORTS = {
    "InputError": ".errors",
    "Geometry": ".geometry",
    "PARAM_NAMES": ".parameters",
    "Parameter": ".parameters",
    "Parameters": ".parameters",
    "OUTPUTS": ".model",
    "IPMCModel": ".model",
    "SimulationResult": ".model",
}
#: Submodules reachable as attributes of the package.
_SUBMODULES = ("cli", "compile", "dae", "equations", "errors", "fileio", "geometry", "linear", "model", "parameters", "statics")

__all__ = ["Geometry", "Parameters", "Parameter", "PARAM_NAMES", "IPMCModel", "SimulationResult", "OUTPUTS", "InputError"]

# Submodules are imported when one of their names is first used (see ipmc_opt._lazy).
lazy_package(__name__, _EXPORTS, _SUBMODULES)
