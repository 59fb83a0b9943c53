"""Results of an IPMC identification: table, result file (docs/data-formats.md) and fit plots.

`IdentificationResult.to_dict` produces exactly the structure of the
``ipmc identify`` result file::

    {"parameters": {name: {"value", "unit", "stderr", "ci95", "free"}},
     "fit": {file: {channel: {"nrmse", "rms_over_sigma"}}},
     "solver": {"status", "iterations", "seconds", ...},
     "warnings": [...]}

Fixed (or not identifiable) parameters have ``"free": false`` and ``null``
standard error and interval. ``rms_over_sigma`` is the residual RMS over the
channel's noise sigma: about 1 means the fit is at the noise floor (a large
NRMSE on a noisy channel is then the noise, not the model).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from ipmc_opt import InputError, Parameters
from ipmc_opt.fileio import JSONResultMixin, jsonable, save_figure_atomic

from .residuals import estimate_noise_sigma, nrmse

__all__ = ["ParameterEstimate", "IdentificationResult", "channel_fit", "fit_lines", "plot_fit"]

#: Legend of the fit table.
FIT_LEGEND = ("NRMSE = RMS error / data range; RMS/sigma = residual RMS / noise sigma "
              "(~1: at the noise floor, the rest is noise; >> 1: the model misses something)")


def channel_fit(model: np.ndarray, data: np.ndarray, sigma: float | None = None) -> dict[str, float]:
    """Fit figures of one channel: ``{"nrmse", "rms_over_sigma"}``.

    Parameters
    ----------
    model, data : ndarray
        Prediction and measurement (same length, SI).
    sigma : float, optional
        Noise standard deviation of the channel [SI] (the fit's weight); by
        default estimated from the record (`estimate_noise_sigma`).

    Returns
    -------
    dict
        ``nrmse`` (RMS error over the data range) and ``rms_over_sigma``
        (residual RMS over the noise sigma; ~1 at the noise floor).
    """
    model = np.asarray(model, dtype=float).ravel()
    data = np.asarray(data, dtype=float).ravel()
    sigma = estimate_noise_sigma(data) if sigma is None else float(sigma)
    rms = float(np.sqrt(np.mean((model - data) ** 2)))
    return {"nrmse": nrmse(model, data), "rms_over_sigma": rms / sigma}


def fit_lines(fit: dict[str, dict[str, dict[str, float]]]) -> list[str]:
    """Per file, the channels' NRMSE and RMS/sigma, then the legend line.

    Parameters
    ----------
    fit : dict
        ``{file: {channel: {"nrmse", "rms_over_sigma"}}}`` (``rms_over_sigma`` optional).

    Returns
    -------
    list of str
    """
    lines = []
    for f, ch in fit.items():
        parts = []
        for c, d in ch.items():
            ratio = d.get("rms_over_sigma")
            parts.append(f"{c} NRMSE {100 * d['nrmse']:.3f} %" + ("" if ratio is None else f", RMS/sigma {ratio:.2f}"))
        lines.append(f"{f}: " + "; ".join(parts))
    lines.append(f"({FIT_LEGEND})")
    return lines


@dataclass
class ParameterEstimate:
    """One parameter of an identification result.

    Attributes
    ----------
    name : str
        Canonical parameter name.
    value : float
        Estimate (or the held value of a fixed parameter) [SI].
    unit : str
        SI unit.
    stderr : float or None
        Standard error [unit] (delta method for log-scaled parameters); None
        when fixed.
    ci95 : tuple of float or None
        95 % confidence interval, computed in the internal (log or linear)
        coordinate and mapped back, so log-scaled parameters get asymmetric
        intervals; None when fixed.
    free : bool
        Whether the parameter was estimated.
    start : float
        Start value of the fit [SI].
    tied_to : str or None
        The parameter this one followed (``gamma_s`` tied to ``alpha_0``).
    """

    name: str
    value: float
    unit: str
    stderr: float | None
    ci95: tuple[float, float] | None
    free: bool
    start: float
    tied_to: str | None = None

    def to_dict(self) -> dict[str, Any]:
        """Entry of the result file: ``value, unit, stderr, ci95, free`` (and ``tied_to`` for a tie)."""
        out = {"value": float(self.value), "unit": self.unit,
               "stderr": None if self.stderr is None else float(self.stderr),
               "ci95": None if self.ci95 is None else [float(self.ci95[0]), float(self.ci95[1])],
               "free": bool(self.free)}
        if self.tied_to:
            out["tied_to"] = self.tied_to
        return out


@dataclass
class IdentificationResult(JSONResultMixin):
    """Outcome of `identification.IPMCIdentifier.fit`.

    Attributes
    ----------
    parameters : dict of str to ParameterEstimate
        Every one of the 13 parameters, canonical order.
    fit : dict
        ``{file: {channel: {"nrmse": value}}}``; NRMSE is the RMS error over
        the peak-to-peak range of the data.
    solver : dict
        ``status`` (``"converged"``, ``"max_iterations"``, ``"failed"``),
        ``iterations``, ``seconds`` and details (``name``, ``cost``,
        ``message``, ``n_evaluations``, ``starts``).
    warnings : list of str
        What the data could not determine, and other cautions.
    free_names : list of str
        Names of the estimated parameters (order of `covariance`).
    covariance : ndarray
        Covariance of the internal coordinates (log values for log-scaled
        parameters); in the result file as ``covariance`` (``names``,
        ``scale`` per name: ``"log"`` or ``"linear"``, ``matrix``) when finite.
    correlation : ndarray
        Correlation matrix of the internal coordinates.
    noise_sigma : dict
        ``{file: {channel: sigma}}`` used as weights [SI].
    identifiability : object
        `identification.least_squares.Identifiability` of the final fit.
    record_kinds : dict
        With actuation and sensing records together: what each kind
        determines (`identification.fit.record_kinds`); empty otherwise.
    """

    parameters: dict[str, ParameterEstimate]
    fit: dict[str, dict[str, dict[str, float]]]
    solver: dict[str, Any]
    warnings: list[str] = field(default_factory=list)
    free_names: list[str] = field(default_factory=list)
    covariance: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    correlation: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    noise_sigma: dict[str, dict[str, float]] = field(default_factory=dict)
    identifiability: Any = None
    record_kinds: dict = field(default_factory=dict)

    @property
    def converged(self) -> bool:
        """True when the solver reports convergence."""
        return self.solver.get("status") == "converged"

    def params(self) -> Parameters:
        """The estimates as an `ipmc_opt.Parameters` (free flags as fitted)."""
        p = Parameters.reference().replace(**{n: e.value for n, e in self.parameters.items() if not e.tied_to})
        return p.with_only_free([n for n, e in self.parameters.items() if e.free])

    def to_dict(self) -> dict[str, Any]:
        """The ``ipmc identify`` result-file structure of docs/data-formats.md."""
        out = {
            "parameters": {n: e.to_dict() for n, e in self.parameters.items()},
            "fit": {f: {c: {k: float(v) for k, v in d.items()} for c, d in ch.items()} for f, ch in self.fit.items()},
            "solver": jsonable(self.solver, "solver"),
            "warnings": [str(w) for w in self.warnings],
        }
        if self.identifiability is not None:
            # Singular values of the column-scaled Jacobian (thin factorisation, any record length).
            out["identifiability"] = self.identifiability.to_dict()
            if self.record_kinds:
                out["identifiability"]["by_record_kind"] = jsonable(self.record_kinds, "record_kinds")
        k = len(self.free_names)
        if k and self.covariance.shape == (k, k) and np.all(np.isfinite(self.covariance)):
            # The full covariance, so that draws from this result (ipmc design --yield) keep the
            # correlations the standard errors alone lose.
            ref = Parameters.reference()
            out["covariance"] = {"names": list(self.free_names),
                                 "scale": [ref.entries[n].transform for n in self.free_names],
                                 "matrix": [[float(v) for v in row] for row in self.covariance]}
        return out

    def __str__(self) -> str:
        s = self.solver
        lines = [f"[[IPMC identification]]  solver {s.get('name', '?')}: {s.get('status')} after {s.get('iterations')} iterations, "
                 f"{s.get('seconds', float('nan')):.3g} s, cost {s.get('cost', float('nan')):.6g}"]
        lines.append(f"    {'name':<8} {'value':>12} {'unit':<8} {'stderr':>10} {'rel %':>7}  {'95 % interval':<27} {'start':>11}")
        for n, e in self.parameters.items():
            if e.free and e.stderr is not None and math.isfinite(e.stderr):
                rel = 100 * e.stderr / abs(e.value) if e.value else float("inf")
                ci = f"[{e.ci95[0]:.5g}, {e.ci95[1]:.5g}]" if e.ci95 else ""
                lines.append(f"    {n:<8} {e.value:>12.6g} {e.unit:<8} {e.stderr:>10.3g} {rel:>7.2f}  {ci:<27} {e.start:>11.5g}")
            else:
                held = f"(={e.tied_to})" if e.tied_to else "(fixed)"  # a tie follows its parameter, it is not held
                lines.append(f"    {n:<8} {e.value:>12.6g} {e.unit:<8} {held:>10} {'':>7}  {'':<27} {e.start:>11.5g}")
        lines.append("    fit:")
        lines += [f"      {line}" for line in fit_lines(self.fit)]
        if self.free_names and self.correlation.size:
            strong = []
            for i in range(len(self.free_names)):
                for j in range(i + 1, len(self.free_names)):
                    c = self.correlation[i, j]
                    if np.isfinite(c) and abs(c) >= 0.9:
                        strong.append(f"{self.free_names[i]}~{self.free_names[j]} {c:+.3f}")
            if strong:
                lines.append("    strong correlations (|r| >= 0.9): " + ", ".join(strong))
        for kind, d in self.record_kinds.items():
            top = sorted(d["information_share"].items(), key=lambda kv: -kv[1])
            main = ", ".join(f"{n} {100 * f:.0f} %" for n, f in top if f >= 0.5)
            lines.append(f"    {kind} records ({d['records']}): most of the information on {main or '(none)'}; "
                         f"do not see {', '.join(d['not_seen']) or '(all seen)'}")
            if d["weak_combinations"]:
                lines.append(f"      alone they cannot determine {'; '.join(d['weak_combinations'])}"
                             + (f" (they determine {', '.join(d['determined'])})" if d["determined"] else ""))
        for w in self.warnings:
            lines.append(f"    warning: {w}")
        return "\n".join(lines)


_LABELS = {"current_A": ("current", 1e3, "mA"), "displacement_m": ("displacement", 1e3, "mm"), "force_N": ("force", 1e3, "mN")}
#: Sensing records: microamperes and microvolts (the strip as a sensor delivers little).
_SENSING_LABELS = {"current_A": ("sensed current", 1e6, "uA"), "terminal_voltage_V": ("terminal voltage", 1e6, "uV"),
                   "reaction_force_N": ("reaction force", 1e3, "mN")}


#: Samples per panel drawn one by one; longer records are drawn as a min/max band.
_MAX_PLOT_POINTS = 20_000


def _envelope(t: np.ndarray, v: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Bin start times and the min and max of ``v`` over bins of ``k`` samples (last bin partial)."""
    n_full = (v.size // k) * k
    lo, hi = v[:n_full].reshape(-1, k).min(axis=1), v[:n_full].reshape(-1, k).max(axis=1)
    tb = t[:n_full:k]
    if n_full < v.size:
        lo, hi = np.append(lo, v[n_full:].min()), np.append(hi, v[n_full:].max())
        tb = np.append(tb, t[n_full])
    return tb, lo, hi


def plot_fit(experiments: Sequence, predictions: Sequence[dict[str, np.ndarray]], path: str | os.PathLike,
             title: str | None = None) -> None:
    """Plot data versus model per experiment and channel, with residuals underneath.

    Parameters
    ----------
    experiments : sequence of Experiment
        The measured records.
    predictions : sequence of dict
        Model output per experiment: ``{channel: array}`` [SI].
    path : str or path-like
        Image file (format from the suffix, e.g. ``.png``, ``.pdf``); written
        atomically.
    title : str, optional
        Figure title.
    """
    # a Figure of its own (no pyplot): the caller's backend and open figures are left alone
    from matplotlib.figure import Figure

    if len(experiments) != len(predictions):
        raise InputError(f"plot_fit got {len(experiments)} experiments but {len(predictions)} predictions")
    panels = [(i, c) for i, e in enumerate(experiments) for c in e.channels if c in predictions[i]]
    if not panels:
        raise InputError("plot_fit: nothing to plot (no measured channel with a prediction)")
    ncol = min(3, len(panels))
    nrow = math.ceil(len(panels) / ncol)
    fig = Figure(figsize=(4.6 * ncol, 3.6 * nrow))
    axes = fig.subplots(2 * nrow, ncol, squeeze=False, gridspec_kw={"height_ratios": [3, 1] * nrow})
    for k, (i, c) in enumerate(panels):
        e = experiments[i]
        row, col = 2 * (k // ncol), k % ncol
        label, scale, unit = (_SENSING_LABELS if getattr(e, "kind", "") == "sensing" else _LABELS)[c]
        ax, axr = axes[row, col], axes[row + 1, col]
        t_e, data, model = np.asarray(e.t), scale * np.asarray(e.channels[c]), scale * np.asarray(predictions[i][c])
        k = -(-t_e.size // _MAX_PLOT_POINTS)
        if k > 1:
            # A lab-size record (10^5 samples and more) as the min/max band per bin of k samples:
            # the same picture at a few thousand points instead of seconds of rendering.
            tb, lo_d, hi_d = _envelope(t_e, data, k)
            # The outline keeps a band visible where it is thinner than a pixel (smooth stretches).
            ax.fill_between(tb, lo_d, hi_d, facecolor="0.7", edgecolor="0.55", lw=0.6, label=f"data (min-max per {k} samples)")
            ax.plot(t_e[::k], model[::k], "-", lw=1.2, color="C0", label="model")
        else:
            ax.plot(t_e, data, ".", ms=2, color="0.55", label="data")
            ax.plot(t_e, model, "-", lw=1.2, color="C0", label="model")
        ax.set_title(f"{getattr(e, 'name', '') or e.source}: {label}", fontsize=9)
        ax.set_ylabel(f"{label} [{unit}]")
        ax.legend(fontsize=7, loc="best")
        if k > 1:
            tb, lo_r, hi_r = _envelope(t_e, data - model, k)
            axr.fill_between(tb, lo_r, hi_r, facecolor="C3", edgecolor="C3", lw=0.6)
        else:
            axr.plot(t_e, data - model, ".", ms=1.5, color="C3")
        axr.axhline(0, color="k", lw=0.6)
        axr.set_ylabel(f"resid. [{unit}]")
        axr.set_xlabel("time [s]")
    for k in range(len(panels), nrow * ncol):
        axes[2 * (k // ncol), k % ncol].set_visible(False)
        axes[2 * (k // ncol) + 1, k % ncol].set_visible(False)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    save_figure_atomic(fig, path, dpi=110)
