"""Identification of IPMC strips from measured data.

Measured-data layer (`Experiment`, `read_experiment`, writers), a bounded
least-squares engine with exact Jacobians (`levenberg_marquardt`), uncertainty
and identifiability helpers, and `curve_fit` with scipy"s calling convention
and algorithmic derivatives; the IPMC estimator `IPMCIdentifier` (one
intensive parameter set fitted to several experiments at once, with
uncertainties and identifiability) and its `IdentificationResult`.
"""

from __future__ import annotations

import importlib
import sys
import types

#: Public name -> submodule that defines it (imported on first use).
_EXPORTS = {
    "curve_fit": ".curve_fit",
    "Experiment": ".data",
    "read_experiment": ".data",
    "write_csv": ".data",
    "write_hdf5": ".data",
    "write_mat": ".data",
    "IPMCIdentifier": ".fit",
    "predict": ".fit",
    "validate": ".fit",
    "IdentificationResult": ".report",
    "LeastSquaresResult": ".least_squares",
    "correlation": ".least_squares",
    "covariance_from_jacobian": ".least_squares",
    "identifiability": ".least_squares",
    "levenberg_marquardt": ".least_squares",
    "solve_ipopt_gauss_newton": ".least_squares",
}
#: Submodules reachable as attributes of the package.
_SUBMODULES = ("cli", "curve_fit", "data", "fit", "least_squares", "nist", "report", "residuals")

__all__ = ["curve_fit", "Experiment", "read_experiment", "write_csv", "write_hdf5", "write_mat", "LeastSquaresResult", "levenberg_marquardt", "solve_ipopt_gauss_newton", "covariance_from_jacobian", "correlation", "identifiability", "IPMCIdentifier", "IdentificationResult", "predict", "validate"]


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
