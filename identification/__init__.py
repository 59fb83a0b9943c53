"""Identification of IPMC strips from measured data.

Measured-data layer (`Experiment`, `read_experiment`, writers), a bounded
least-squares engine with exact Jacobians (`levenberg_marquardt`), uncertainty
and identifiability helpers, and `curve_fit` with scipy's calling convention
and algorithmic derivatives; the IPMC estimator `IPMCIdentifier` (one
intensive parameter set fitted to several experiments at once, with
uncertainties and identifiability) and its `IdentificationResult`.
"""

from __future__ import annotations

from ipmc_opt._lazy import lazy_package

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

# Submodules are imported when one of their names is first used (see ipmc_opt._lazy).
lazy_package(__name__, _EXPORTS, _SUBMODULES)
