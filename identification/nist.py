"""NIST StRD nonlinear-regression reference problems: reader, models, digits.

`read_problem` parses one ``.dat`` file of the NIST Statistical Reference
Datasets (nonlinear least squares): data, both certified starting points,
certified values and standard deviations, residual sum of squares. The model
formula of each problem is written out in `MODELS` with a backend argument, so
the same formula serves `identification.curve_fit` (CasADi operations) and
scipy (numpy operations). `lre` counts the significant digits an estimate
shares with a certified value (log relative error).
"""

from __future__ import annotations

import math
import os
import re
import types
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import casadi as ca
import numpy as np

from ipmc_opt import InputError

__all__ = ["NistProblem", "read_problem", "load_problems", "MODELS", "model", "lre", "min_lre", "CERTIFIED_DIGITS"]

#: Certified values carry 11 significant digits: an exact match counts as 11.
CERTIFIED_DIGITS = 11.0

_CASADI = types.SimpleNamespace(exp=ca.exp, sin=ca.sin, cos=ca.cos, arctan=ca.atan, log=ca.log, pi=math.pi)
_NUMPY = types.SimpleNamespace(exp=np.exp, sin=np.sin, cos=np.cos, arctan=np.arctan, log=np.log, pi=math.pi)


def _gauss(m):
    return lambda x, b1, b2, b3, b4, b5, b6, b7, b8: (
        b1 * m.exp(-b2 * x) + b3 * m.exp(-((x - b4) ** 2) / b5**2) + b6 * m.exp(-((x - b7) ** 2) / b8**2))


def _lanczos(m):
    return lambda x, b1, b2, b3, b4, b5, b6: b1 * m.exp(-b2 * x) + b3 * m.exp(-b4 * x) + b5 * m.exp(-b6 * x)


def _chwirut(m):
    return lambda x, b1, b2, b3: m.exp(-b1 * x) / (b2 + b3 * x)


#: Problem name -> factory ``backend -> f(x, *b)``; formulas as printed in the files.
MODELS: dict[str, Callable] = {
    "Chwirut1": _chwirut,
    "Chwirut2": _chwirut,
    "DanWood": lambda m: lambda x, b1, b2: b1 * x**b2,
    "ENSO": lambda m: lambda x, b1, b2, b3, b4, b5, b6, b7, b8, b9: (
        b1 + b2 * m.cos(2 * m.pi * x / 12) + b3 * m.sin(2 * m.pi * x / 12)
        + b5 * m.cos(2 * m.pi * x / b4) + b6 * m.sin(2 * m.pi * x / b4)
        + b8 * m.cos(2 * m.pi * x / b7) + b9 * m.sin(2 * m.pi * x / b7)),
    "Gauss1": _gauss,
    "Gauss2": _gauss,
    "Gauss3": _gauss,
    "Hahn1": lambda m: lambda x, b1, b2, b3, b4, b5, b6, b7: (
        (b1 + b2 * x + b3 * x**2 + b4 * x**3) / (1 + b5 * x + b6 * x**2 + b7 * x**3)),
    "Kirby2": lambda m: lambda x, b1, b2, b3, b4, b5: (b1 + b2 * x + b3 * x**2) / (1 + b4 * x + b5 * x**2),
    "Lanczos1": _lanczos,
    "Lanczos2": _lanczos,
    "Lanczos3": _lanczos,
    "MGH17": lambda m: lambda x, b1, b2, b3, b4, b5: b1 + b2 * m.exp(-x * b4) + b3 * m.exp(-x * b5),
    "Misra1a": lambda m: lambda x, b1, b2: b1 * (1 - m.exp(-b2 * x)),
    "Misra1b": lambda m: lambda x, b1, b2: b1 * (1 - (1 + b2 * x / 2) ** (-2)),
    "Misra1c": lambda m: lambda x, b1, b2: b1 * (1 - (1 + 2 * b2 * x) ** (-0.5)),
    "Misra1d": lambda m: lambda x, b1, b2: b1 * b2 * x * ((1 + b2 * x) ** (-1)),
    # log[y] = b1 - b2*x1*exp[-b3*x2]: the fitted response is log(y); x = (x1, x2).
    "Nelson": lambda m: lambda x, b1, b2, b3: b1 - b2 * x[0] * m.exp(-b3 * x[1]),
    "Roszman1": lambda m: lambda x, b1, b2, b3, b4: b1 - b2 * x - m.arctan(b3 / (x - b4)) / m.pi,
    # Higher difficulty (NIST StRD files, public domain; see tests/data/nist/README.md).
    "MGH09": lambda m: lambda x, b1, b2, b3, b4: b1 * (x**2 + x * b2) / (x**2 + x * b3 + b4),
    "MGH10": lambda m: lambda x, b1, b2, b3: b1 * m.exp(b2 / (x + b3)),
    "Thurber": lambda m: lambda x, b1, b2, b3, b4, b5, b6, b7: (
        (b1 + b2 * x + b3 * x**2 + b4 * x**3) / (1 + b5 * x + b6 * x**2 + b7 * x**3)),
    "BoxBOD": lambda m: lambda x, b1, b2: b1 * (1 - m.exp(-b2 * x)),
    "Rat42": lambda m: lambda x, b1, b2, b3: b1 / (1 + m.exp(b2 - b3 * x)),
    "Rat43": lambda m: lambda x, b1, b2, b3, b4: b1 / ((1 + m.exp(b2 - b3 * x)) ** (1 / b4)),
    "Eckerle4": lambda m: lambda x, b1, b2, b3: (b1 / b2) * m.exp(-0.5 * ((x - b3) / b2) ** 2),
    "Bennett5": lambda m: lambda x, b1, b2, b3: b1 * (b2 + x) ** (-1 / b3),
}
#: Problems whose model is fitted to a transformed response.
_RESPONSE = {"Nelson": np.log}

_MODEL_CACHE: dict[tuple[str, str], Callable] = {}


def model(name: str, backend: str = "casadi") -> Callable:
    """The model function of a NIST problem.

    Parameters
    ----------
    name : str
        Problem name (as in `MODELS`).
    backend : {"casadi", "numpy"}
        Which operations the function uses.

    Returns
    -------
    callable
        ``f(x, *b)``; the same object on every call (so curve_fit's trace
        cache is reused).
    """
    if name not in MODELS:
        raise InputError(f"unknown NIST problem {name!r}; known: {', '.join(sorted(MODELS))}")
    if backend not in ("casadi", "numpy"):
        raise InputError(f"backend = {backend!r}; allowed 'casadi' or 'numpy'")
    key = (name, backend)
    if key not in _MODEL_CACHE:
        _MODEL_CACHE[key] = MODELS[name](_CASADI if backend == "casadi" else _NUMPY)
    return _MODEL_CACHE[key]


@dataclass
class NistProblem:
    """One NIST StRD nonlinear regression problem.

    Attributes
    ----------
    name : str
        Dataset name, e.g. ``"MGH17"``.
    x : ndarray
        Predictor(s): shape (N,) or (k, N) for k predictors.
    y : ndarray
        Response as printed in the file, shape (N,).
    response : ndarray
        The quantity the model predicts (``y``, or ``log(y)`` for Nelson).
    starts : ndarray
        Certified starting points, shape (2, n): start 1 and start 2.
    certified : ndarray
        Certified parameter values, shape (n,).
    certified_std : ndarray
        Certified standard deviations of the parameters, shape (n,).
    residual_sum_of_squares : float
        Certified residual sum of squares.
    residual_std : float
        Certified residual standard deviation.
    degrees_of_freedom : int
    n_observations : int
    difficulty : str
        ``"Lower"``, ``"Average"`` or ``"Higher"``.
    source : str
        File read.
    """

    name: str
    x: np.ndarray
    y: np.ndarray
    response: np.ndarray
    starts: np.ndarray
    certified: np.ndarray
    certified_std: np.ndarray
    residual_sum_of_squares: float
    residual_std: float
    degrees_of_freedom: int
    n_observations: int
    difficulty: str
    source: str = ""
    parameter_names: list[str] = field(default_factory=list)

    @property
    def n_parameters(self) -> int:
        """Number of model parameters."""
        return int(self.certified.size)

    def model(self, backend: str = "casadi") -> Callable:
        """The model function ``f(x, *b)`` (see `identification.nist.model`)."""
        return model(self.name, backend)


_FLOAT = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[EeDd][-+]?\d+)?"


def _num(s: str) -> float:
    return float(s.replace("D", "E").replace("d", "e"))


def read_problem(path: str | os.PathLike) -> NistProblem:
    """Read a NIST StRD nonlinear regression ``.dat`` file.

    Parameters
    ----------
    path : str or path-like
        e.g. ``.../nist/MGH17.dat``.

    Returns
    -------
    NistProblem

    Raises
    ------
    ipmc_opt.InputError
        When the file is missing or does not follow the StRD layout.
    """
    source = os.fspath(path)
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{source}: file does not exist")
    lines = p.read_text(encoding="latin-1").splitlines()
    text = "\n".join(lines)
    name_m = re.search(r"Dataset Name:\s+(\S+)", text)
    data_m = re.search(r"Data\s+\(lines\s+(\d+)\s+to\s+(\d+)\)", text)
    cert_m = re.search(r"Certified Values\s+\(lines\s+(\d+)\s+to\s+(\d+)\)", text)
    if not (name_m and data_m and cert_m):
        raise InputError(f"{source}: not a NIST StRD nonlinear regression file (no Dataset Name / Data / Certified Values lines)")
    name = name_m.group(1)
    params = []
    names = []
    for ln in lines[int(cert_m.group(1)) - 1: int(cert_m.group(2))]:
        m = re.match(rf"\s*(b\d+)\s*=\s*({_FLOAT})\s+({_FLOAT})\s+({_FLOAT})\s+({_FLOAT})\s*$", ln)
        if m:
            names.append(m.group(1))
            params.append([_num(m.group(k)) for k in range(2, 6)])
    if not params:
        raise InputError(f"{source}: no parameter lines 'bK = start1 start2 certified std' found")
    P = np.array(params)

    def scalar(label: str) -> float:
        m = re.search(rf"{label}:\s+({_FLOAT})", text)
        if not m:
            raise InputError(f"{source}: no '{label}' line")
        return _num(m.group(1))

    rows = []
    first, last = int(data_m.group(1)), int(data_m.group(2))
    for k, ln in enumerate(lines[first - 1: last], start=first):
        if not ln.strip():
            continue
        try:
            rows.append([_num(v) for v in ln.split()])
        except ValueError:
            raise InputError(f"{source}, line {k}: non-numeric data {ln.strip()!r}") from None
    data = np.array(rows, dtype=float)
    y = data[:, 0]
    x = data[:, 1] if data.shape[1] == 2 else data[:, 1:].T.copy()
    diff = re.search(r"(Lower|Average|Higher) Level of Difficulty", text)
    response = _RESPONSE.get(name, lambda v: v)(y)
    n_obs = int(scalar("Number of Observations"))
    if n_obs != y.size:
        raise InputError(f"{source}: {y.size} data rows but 'Number of Observations' says {n_obs}")
    return NistProblem(
        name=name, x=x, y=y, response=np.asarray(response, dtype=float), starts=P[:, :2].T.copy(), certified=P[:, 2].copy(),
        certified_std=P[:, 3].copy(), residual_sum_of_squares=scalar("Residual Sum of Squares"),
        residual_std=scalar("Residual Standard Deviation"), degrees_of_freedom=int(scalar("Degrees of Freedom")),
        n_observations=n_obs, difficulty=diff.group(1) if diff else "", source=source, parameter_names=names)


def load_problems(directory: str | os.PathLike) -> list[NistProblem]:
    """Read every ``*.dat`` problem in a folder that has a model in `MODELS`, sorted by name.

    Parameters
    ----------
    directory : str or path-like

    Returns
    -------
    list of NistProblem
    """
    folder = Path(directory)
    if not folder.is_dir():
        raise InputError(f"{os.fspath(directory)}: folder does not exist")
    out = []
    for f in sorted(folder.glob("*.dat")):
        if f.stem in MODELS:
            out.append(read_problem(f))
    return out


def lre(estimate, certified) -> np.ndarray:
    """Log relative error: significant digits an estimate shares with a certified value.

    ``-log10(|q - c| / |c|)`` (``-log10|q|`` when c = 0), clipped to
    ``[0, CERTIFIED_DIGITS]``; an exact match counts as `CERTIFIED_DIGITS`,
    a non-finite estimate as 0.

    Parameters
    ----------
    estimate, certified : array_like

    Returns
    -------
    ndarray
        Digits per entry.
    """
    q = np.asarray(estimate, dtype=float)
    c = np.asarray(certified, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = np.where(c != 0, np.abs(q - c) / np.abs(c), np.abs(q))
        digits = np.where(rel == 0, CERTIFIED_DIGITS, -np.log10(rel))
    digits = np.where(np.isfinite(q), digits, 0.0)
    return np.clip(digits, 0.0, CERTIFIED_DIGITS)


def min_lre(estimate, certified) -> float:
    """Smallest `lre` over the parameters (the digits of the worst one).

    Parameters
    ----------
    estimate, certified : array_like

    Returns
    -------
    float
    """
    return float(np.min(lre(estimate, certified)))
