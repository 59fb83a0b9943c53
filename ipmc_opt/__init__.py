"""ipmc-opt: a physics-based, scalable, differentiable IPMC strip model in CasADi."""

from __future__ import annotations

import importlib
import sys
import types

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
