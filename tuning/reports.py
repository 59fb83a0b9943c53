"""Printed tables and figures of ``ipmc tune crosscheck`` and ``ipmc tune stability``.

Both work on the result dict the command writes (`tuning.crosscheck.run_crosscheck`,
`tuning.cases.position.stability_study`), so a table or figure can be redrawn
from a saved JSON. Figures are drawn on a `matplotlib.figure.Figure` of their
own: no pyplot, the caller's backend is left alone.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from ipmc_opt.fileio import save_figure_atomic
from ipmc_opt.units import display_factor

__all__ = ["crosscheck_table", "plot_crosscheck", "stability_table", "plot_stability"]

#: Routes of the experiments and mismatch sections, in print order: key -> label.
_ROUTES = {"classical": "classical IFT (experiments)", "algorithmic_model_only": "algorithmic, model only",
           "hybrid": "hybrid (model gradient, rig J)", "model_then_classical": "model, then classical IFT"}


def _criterion(value: float | None, factor: float) -> str:
    return "-" if value is None else f"{value * factor:.4g}"


def crosscheck_table(data: dict[str, Any]) -> list[str]:
    """Lines of the cross-check table: gradient agreement, noise bias/spread, experiments to the target.

    Parameters
    ----------
    data : dict
        `tuning.crosscheck.run_crosscheck` result.

    Returns
    -------
    list of str
    """
    lti, noise, ipmc = data["lti_noise_free"], data["lti_noise"], data["ipmc_model"]
    exps, mis = data["experiments_to_target"], data["plant_model_mismatch"]
    out = [f"ipmc tune crosscheck ({data['size']}, seed {data['seed']}, {data['seconds']:.1f} s)",
           "  gradients: max relative difference     IFT vs AD    AD vs FD   IFT vs FD",
           f"    LTI loop, noise-free ({len(lti['cases'])} controllers)  {lti['max_rel_diff_ift_vs_ad']:>10.2g}"
           f"  {lti['max_rel_diff_ad_vs_fd']:>10.2g}  {lti['max_rel_diff_ift_vs_fd']:>10.2g}",
           f"    IPMC strip ({ipmc['segments']} segments, {len(ipmc['cases'])} cases)     "
           f"{ipmc['max_rel_diff_ift_vs_ad']:>10.2g}  {ipmc['max_rel_diff_ad_vs_fd']:>10.2g}"
           f"  {ipmc['max_rel_diff_ift_vs_fd']:>10.2g}",
           f"  IFT estimate under noise (sigma {noise['noise_std']:g}, {noise['runs']} runs, {noise['controller']}): "
           f"bias {100 * noise['bias_rel']:.3g} %, spread {100 * noise['spread_rel']:.3g} % of |grad|, "
           f"max |z| {noise['max_abs_z']:.2f} (an unbiased estimate keeps |z| below ~3)"]
    # criteria in um^2 (the loops track a displacement [m]); the JSON keeps m^2
    f, unit = display_factor(exps["initial_criterion"], "m^2")
    out.append(f"  experiments to J <= {_criterion(exps['target_criterion'], f)} {unit} ({exps['loop']}, "
               f"start J {_criterion(exps['initial_criterion'], f)} {unit}):")
    out.append(f"    {'route':<38}{'to target':>10}{'total':>8}{'final J [' + unit + ']':>17}")
    rows = [("classical IFT (experiments)", exps["classical"], exps["classical_total"],
             exps["classical_final_criterion"]),
            ("algorithmic, model only", exps["algorithmic"], exps["algorithmic_total"],
             exps["algorithmic_final_criterion"]),
            ("algorithmic, measured each iteration", exps["algorithmic_measured_each_iteration"],
             exps["algorithmic_measured_each_iteration_total"],
             exps["algorithmic_measured_each_iteration_final_criterion"])]
    for label, to_target, total, final in rows:
        out.append(f"    {label:<38}{'-' if to_target is None else to_target:>10}{total:>8}"
                   f"{_criterion(final, f):>17}")
    factors = ", ".join(f"{k} x{v:g}" for k, v in mis["mismatch_factors"].items())
    out.append(f"  plant differs from the model ({factors}), judged on the plant:")
    for key, label in _ROUTES.items():
        r = mis[key]
        out.append(f"    {label:<38}{'-' if r['experiments_to_target'] is None else r['experiments_to_target']:>10}"
                   f"{r['experiments_total']:>8}{_criterion(r['final_criterion_on_plant'], f):>17}")
    return out


def plot_crosscheck(data: dict[str, Any], path: str | os.PathLike) -> None:
    """Figure of the cross-check: gradient agreement, the noisy estimate, experiments per route.

    Parameters
    ----------
    data : dict
        `tuning.crosscheck.run_crosscheck` result.
    path : path-like
        Output image (format by extension), written atomically.
    """
    from matplotlib.figure import Figure

    fig = Figure(figsize=(12.0, 3.6))
    ax1, ax2, ax3 = fig.subplots(1, 3)
    pairs = ("ift_vs_ad", "ad_vs_fd", "ift_vs_fd")
    x = np.arange(len(pairs))
    for k, (key, label) in enumerate((("lti_noise_free", "LTI, noise-free"), ("ipmc_model", "IPMC strip"))):
        vals = [max(data[key][f"max_rel_diff_{p}"], 1e-17) for p in pairs]  # log axis: an exact 0 at the floor
        ax1.bar(x + (k - 0.5) * 0.38, vals, 0.38, label=label)
    ax1.set_yscale("log")
    ax1.set_xticks(x, [p.replace("_vs_", " vs ").upper().replace(" VS ", " vs ") for p in pairs])
    ax1.set_ylabel("max relative difference")
    ax1.set_title("gradients: IFT, AD, finite differences", fontsize=9)
    ax1.legend(fontsize=7)
    noise = data["lti_noise"]
    g_true, mean, se = (np.asarray(noise[k], float) for k in ("true_gradient", "mean_estimate", "standard_error"))
    xi = np.arange(g_true.size)
    ax2.bar(xi - 0.2, g_true, 0.4, label="exact gradient of E[J]")
    ax2.errorbar(xi + 0.2, mean, yerr=2 * se, fmt="o", color="C3", label=f"mean IFT estimate +-2 SE ({noise['runs']} runs)")
    ax2.set_xticks(xi, [f"rho_{i}" for i in xi])
    ax2.legend(fontsize=7, loc="upper right")
    ax2.set_title(f"noise sigma {noise['noise_std']:g}: bias {100 * noise['bias_rel']:.2g} %", fontsize=9)
    mis = data["plant_model_mismatch"]
    labels = list(_ROUTES.values())
    totals = [mis[k]["experiments_total"] for k in _ROUTES]
    ax3.barh(np.arange(len(labels)), totals, color="C2")
    ax3.set_yticks(np.arange(len(labels)), labels, fontsize=7)
    ax3.invert_yaxis()
    ax3.set_xlabel("plant experiments")
    ax3.set_title("plant != model: experiments per route", fontsize=9)
    for ax in (ax1, ax2, ax3):
        ax.grid(alpha=0.3)
    fig.suptitle(f"IFT cross-check ({data['size']}, seed {data['seed']})", fontsize=10)
    fig.tight_layout()
    save_figure_atomic(fig, path, dpi=110)


def stability_table(data: dict[str, Any]) -> list[str]:
    """Lines of the stability-study table.

    Parameters
    ----------
    data : dict
        `tuning.cases.position.stability_study` result.

    Returns
    -------
    list of str
    """
    ratio = data["improvement_ratio"]
    seeds = ", ".join(map(str, data["destabilised_seeds"])) or "-"
    return [f"ipmc tune stability: {data['runs']} seeded runs, {data['iterations']} IFT iterations on "
            f"{data['seconds_per_record']:g} s records ({data['seconds']:.1f} s)",
            f"  destabilised runs                {data['destabilised_runs']} (seeds {seeds})",
            f"  runs with a rejected step        {data['runs_with_rejected_steps']} "
            f"({data['rejected_unstable_steps']} unstable steps caught before the rig)",
            f"  improvement J_initial/J_final    min x{ratio['min']:.3g}, median x{ratio['median']:.3g}, "
            f"max x{ratio['max']:.3g}",
            f"  experiments per run              {data['experiments_per_run']}"]


def plot_stability(data: dict[str, Any], path: str | os.PathLike) -> None:
    """Figure of the stability study: the improvement ratio of every run, destabilised runs marked.

    Parameters
    ----------
    data : dict
        `tuning.cases.position.stability_study` result (with ``improvement_ratios``).
    path : path-like
        Output image, written atomically.
    """
    from matplotlib.figure import Figure

    ratios = np.asarray(data["improvement_ratios"], float)
    seeds = np.asarray(data["run_seeds"], int)
    bad = np.isin(seeds, data["destabilised_seeds"])
    fig = Figure(figsize=(7.0, 3.4))
    ax = fig.subplots()
    ax.semilogy(seeds[~bad], ratios[~bad], "o", ms=4, label="stable")
    if bad.any():
        ax.semilogy(seeds[bad], ratios[bad], "x", ms=7, color="C3", label="destabilised")
    ax.axhline(1.0, color="k", lw=0.8)
    ax.set_xlabel("seed")
    ax.set_ylabel("J_initial / J_final")
    ax.set_title(f"{data['runs']} seeded runs: {data['destabilised_runs']} destabilised", fontsize=9)
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    save_figure_atomic(fig, path, dpi=110)
