"""Identification of IPMC strips from measured data.

Measured-data layer (`Experiment`, `read_experiment`, writers), a bounded
least-squares engine with exact Jacobians (`levenberg_marquardt`), uncertainty
and identifiability helpers, and `curve_fit` with scipy's calling convention
and algorithmic derivatives; the IPMC estimator `IPMCIdentifier` (one
intensive parameter set fitted to several experiments at once, with
uncertainties and identifiability) and its `IdentificationResult`.
"""

from .curve_fit import curve_fit
from .data import Experiment, read_experiment, write_csv, write_hdf5, write_mat
from .fit import IPMCIdentifier, predict, validate
from .report import IdentificationResult
from .least_squares import (
    LeastSquaresResult,
    correlation,
    covariance_from_jacobian,
    identifiability,
    levenberg_marquardt,
    solve_ipopt_gauss_newton,
)

__all__ = [
    "curve_fit",
    "Experiment",
    "read_experiment",
    "write_csv",
    "write_hdf5",
    "write_mat",
    "LeastSquaresResult",
    "levenberg_marquardt",
    "solve_ipopt_gauss_newton",
    "covariance_from_jacobian",
    "correlation",
    "identifiability",
    "IPMCIdentifier",
    "IdentificationResult",
    "predict",
    "validate",
]
