"""The cross-check: experiment-based IFT vs algorithmic (AD) vs finite-difference gradients.

`run_crosscheck` measures, side by side,

(i)   an LTI loop without noise: IFT estimate, AD gradient and central finite
      differences (theory: all equal);
(ii)  the same loop with measurement noise over many seeded runs: bias and
      spread of the IFT estimate against the exact gradient of the expected
      criterion (theory: unbiased);
(iii) the IPMC strip model (`IPMCPlant`, displacement control): the same three
      gradients; IFT is only an approximation here and the difference is the
      measured figure;
(iv)  the plant experiments each route needs to reach the same criterion
      (algorithmic within 1 % of classical's final J);
(v)   the same tuning when the plant differs from the model (a drier,
      stiffer strip): what tuning on the model alone costs, and the hybrid.

Relative differences are ``max_i |a_i - b_i| / max_i |b_i|``.
"""

from __future__ import annotations

import time
from typing import Sequence

import numpy as np

import ipmc_opt
from ipmc_opt import InputError
from ipmc_opt.api import integer_seed, renamed_keywords

from .closed_loop import closed_loop
from .controllers import PI, PID, PID2DOF, Controller, q_filter, q_from_z
from .criterion import criterion, criterion_gradient
from .ift import IFTTuner, ift_gradient, injection_sensitivities
from .plants import DiscretePlant, IPMCPlant

__all__ = ["run_crosscheck", "gradient_triplet", "expected_criterion_gradient", "experiments_to_reach",
           "rel_diff"]

_SIZES = {
    # LTI noise runs, IPMC record [s], IPMC sampling [Hz], segments, IFT iterations for (iv)
    "ci": {"noise_runs": 200, "ipmc_seconds": 2.0, "ipmc_rate": 100.0, "segments": 6, "iterations": 6},
    "full": {"noise_runs": 2000, "ipmc_seconds": 4.0, "ipmc_rate": 200.0, "segments": 10, "iterations": 10},
}

#: The LTI loop of the cross-check: a lightly damped second-order plant with one extra sample of delay.
LTI_PLANT = ([0.05, 0.04], [1.0, -1.6, 0.7, 0.0])
LTI_REFERENCE_MODEL = ([0.1], [1.0, -0.9])


def rel_diff(a: Sequence[float], b: Sequence[float]) -> float:
    """``max |a - b| / max |b|`` (relative difference of two gradient vectors).

    Parameters
    ----------
    a, b : array_like

    Returns
    -------
    float
    """
    a = np.asarray(a, float)
    b = np.asarray(b, float)
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300))


def _experiments(plant, ctrl: Controller, r, rng):
    e1 = plant.run(r, ctrl, rng=rng, experiment="normal")
    if ctrl.two_dof:
        return [e1, plant.run(r, ctrl, rng=rng, experiment="gradient"),
                plant.run(e1.y, ctrl, rng=rng, experiment="gradient")]
    return [e1, plant.run(r - e1.y, ctrl, rng=rng, experiment="gradient")]


def gradient_triplet(plant, ctrl: Controller, r: np.ndarray, y_d: np.ndarray | None, weight_u: float = 0.0,
                     fd_step: float = 1e-6) -> dict:
    """IFT estimate, algorithmic gradient and central finite differences of J at ``ctrl``.

    Parameters
    ----------
    plant : DiscretePlant or IPMCPlant
        Noise-free plant (its experiments give IFT and the FD criterion values;
        its CasADi model gives the AD gradient).
    ctrl : Controller
    r : ndarray
        Reference.
    y_d : ndarray or None
        Desired output.
    weight_u : float, optional
        Input weight.
    fd_step : float, optional
        Relative finite-difference step.

    Returns
    -------
    dict
        ``ift`` (reference route, (1/C) filters), ``ift_injection`` (input
        injection, `tuning.ift.injection_sensitivities`), ``ad``, ``fd``
        gradients (lists) and the pairwise relative differences.
    """
    rng = np.random.default_rng(0)
    exps = _experiments(plant, ctrl, r, rng)
    g_ift = ift_gradient(ctrl, exps, y_d, weight_u=weight_u).gradient
    e1 = exps[0]
    run = lambda ref, c, kind: plant.run(ref, c, rng=rng, experiment=kind)  # noqa: E731
    dy, du, _ = injection_sensitivities(run, ctrl, r, e1)
    g_inj = criterion_gradient(e1.y, e1.u, y_d, dy, du, weight_u=weight_u).gradient
    res = closed_loop(plant, ctrl, r.size).simulate(ctrl.parameters, r, v=getattr(plant, "disturbance", None),
                                                    d=getattr(plant, "input_disturbance", None),
                                                    sensitivities=True)
    g_ad = criterion_gradient(res.y, res.u, y_d, res.dy, res.du, weight_u=weight_u).gradient
    rho = ctrl.parameters
    g_fd = np.zeros_like(rho)
    for i in range(rho.size):
        h = fd_step * max(abs(rho[i]), 1e-3)
        J = []
        for s in (1.0, -1.0):
            p = rho.copy()
            p[i] += s * h
            e = plant.run(r, ctrl.with_parameters(p), rng=rng)
            J.append(criterion(e.y, e.u, y_d, weight_u=weight_u))
        g_fd[i] = (J[0] - J[1]) / (2 * h)
    return {"controller": ctrl.to_dict()["parameters"], "type": type(ctrl).__name__,
            "ift": g_ift.tolist(), "ift_injection": g_inj.tolist(), "ad": g_ad.tolist(), "fd": g_fd.tolist(),
            "rel_diff_ift_vs_ad": rel_diff(g_ift, g_ad), "rel_diff_ad_vs_fd": rel_diff(g_fd, g_ad),
            "rel_diff_ift_vs_fd": rel_diff(g_ift, g_fd), "rel_diff_injection_vs_ad": rel_diff(g_inj, g_ad)}


def expected_criterion_gradient(plant: DiscretePlant, ctrl: Controller, r: np.ndarray, y_d: np.ndarray | None,
                                weight_u: float = 0.0) -> tuple[float, np.ndarray]:
    """Exact E[J] and dE[J]/drho for white output noise (std ``plant.noise_std``), no filters.

    With ``y = T r + S v``, ``u = C_r S r - C_y S v`` (1-DOF and 2-DOF),
    ``E[J] = J_0 + sigma^2/(2N) sum_k (N - k)(s_k^2 + lambda c_k^2)`` where
    ``s_k, c_k`` are the impulse responses from v to y and u (computed, with
    their parameter sensitivities, by the CasADi closed loop).

    Parameters
    ----------
    plant : DiscretePlant
    ctrl : Controller
    r, y_d : ndarray
        Reference and desired output (``y_d`` None: zero).
    weight_u : float, optional

    Returns
    -------
    EJ : float
    gradient : ndarray
    """
    n = r.size
    loop = closed_loop(plant, ctrl, n)
    base = loop.simulate(ctrl.parameters, r, sensitivities=True)
    cg = criterion_gradient(base.y, base.u, y_d, base.dy, base.du, weight_u=weight_u)
    imp = np.zeros(n)
    imp[0] = 1.0
    h = loop.simulate(ctrl.parameters, np.zeros(n), v=imp, sensitivities=True)
    wk = (n - np.arange(n)).astype(float)
    s2 = plant.noise_std ** 2 / (2 * n)
    EJ = cg.J + s2 * float(wk @ (h.y ** 2 + weight_u * h.u ** 2))
    grad = cg.gradient + s2 * 2 * ((wk * h.y) @ h.dy + weight_u * (wk * h.u) @ h.du)
    return EJ, grad


def experiments_to_reach(tuner: IFTTuner, target: float) -> int | None:
    """Plant experiments used until a normal experiment first measured ``J <= target``.

    Parameters
    ----------
    tuner : IFTTuner
        A fitted tuner.
    target : float

    Returns
    -------
    int or None
        None when the target was never reached.
    """
    for h in tuner.history_:
        before = h.experiments_total - h.experiments_used
        if h.experiments_used > 0 and h.criterion <= target:
            return before + 1
    return None


def _lti_case(size: str, seed: int) -> tuple[dict, dict]:
    cfg = _SIZES[size]
    plant = DiscretePlant(*LTI_PLANT, dt=1.0)
    n = 120
    r = np.ones(n)
    r[n // 2:] = 0.0
    y_d = q_filter(*q_from_z(*LTI_REFERENCE_MODEL), r)
    lam = 0.01
    ctrls = [PI(0.8, 0.15, dt=1.0), PID(0.8, 0.15, 0.4, dt=1.0, tf=0.5),
             PID2DOF(0.8, 0.15, 0.4, b=0.7, c=0.3, dt=1.0, tf=0.5)]
    for c in ctrls:
        if not plant.is_closed_loop_stable(c):
            raise RuntimeError(f"cross-check controller {c!r} does not stabilise the LTI loop")
    cases = [gradient_triplet(plant, c, r, y_d, lam) for c in ctrls]
    noise_free = {
        "plant": {"num": LTI_PLANT[0], "den": LTI_PLANT[1], "dt": 1.0},
        "reference_model": {"num": LTI_REFERENCE_MODEL[0], "den": LTI_REFERENCE_MODEL[1]},
        "weight_u": lam, "samples": n, "cases": cases,
        "max_rel_diff_ift_vs_ad": max(c["rel_diff_ift_vs_ad"] for c in cases),
        "max_rel_diff_ad_vs_fd": max(c["rel_diff_ad_vs_fd"] for c in cases),
        "max_rel_diff_ift_vs_fd": max(c["rel_diff_ift_vs_fd"] for c in cases),
    }
    # (ii) noise: the IFT estimate against the exact gradient of E[J].
    sigma = 0.05
    noisy = DiscretePlant(*LTI_PLANT, dt=1.0, noise_std=sigma)
    ctrl = ctrls[1]
    _, g_true = expected_criterion_gradient(noisy, ctrl, r, y_d, lam)
    g_nf = np.asarray(cases[1]["ad"])
    rng = np.random.default_rng(seed)
    runs = cfg["noise_runs"]
    est = np.array([ift_gradient(ctrl, _experiments(noisy, ctrl, r, rng), y_d, weight_u=lam).gradient
                    for _ in range(runs)])
    mean = est.mean(axis=0)
    se = est.std(axis=0, ddof=1) / np.sqrt(runs)
    scale = np.max(np.abs(g_true))
    noise = {
        "noise_std": sigma, "runs": runs, "controller": type(ctrl).__name__, "seed": seed,
        "true_gradient": g_true.tolist(), "noise_free_gradient": g_nf.tolist(), "mean_estimate": mean.tolist(),
        "standard_error": se.tolist(),
        "bias_rel": float(np.max(np.abs(mean - g_true)) / scale),
        "spread_rel": float(np.max(est.std(axis=0, ddof=1)) / scale),
        "max_abs_z": float(np.max(np.abs(mean - g_true) / se)),
        "noise_term_rel": rel_diff(g_true, g_nf),
    }
    return noise_free, noise


def _ipmc_setup(size: str):
    cfg = _SIZES[size]
    model = ipmc_opt.IPMCModel(n_segments=cfg["segments"])
    dt = 1.0 / cfg["ipmc_rate"]
    n = int(round(cfg["ipmc_seconds"] * cfg["ipmc_rate"]))
    plant = IPMCPlant(model, dt=dt, output="displacement", noise_std=0.0)
    # Reference model: first order, time constant 0.1 s.
    a = float(np.exp(-dt / 0.1))
    tdm = ([1.0 - a], [1.0, -a])
    return plant, dt, n, tdm


def _ipmc_case(size: str) -> tuple[dict, dict]:
    plant, dt, n, tdm = _ipmc_setup(size)
    lam = 1e-9  # [m^2/V^2]: 1 V of drive weighs like ~30 um of tracking error
    cases = []
    for amp in (0.5e-3, 2e-3):
        r = amp * np.ones(n)
        r[n // 2:] = 0.0
        y_d = q_filter(*q_from_z(*tdm), r)
        for ctrl in (PI(150.0, 1500.0, dt=dt), PID(150.0, 1500.0, 2.0, dt=dt, tf=2 * dt)):
            c = gradient_triplet(plant, ctrl, r, y_d, lam)
            c["amplitude_m"] = amp
            cases.append(c)
    out = {"segments": plant.model.n, "dt": dt, "samples": n, "weight_u": lam,
           "reference_model": {"num": tdm[0], "den": tdm[1]}, "cases": cases,
           "max_rel_diff_ift_vs_ad": max(c["rel_diff_ift_vs_ad"] for c in cases),
           "max_rel_diff_ad_vs_fd": max(c["rel_diff_ad_vs_fd"] for c in cases),
           "max_rel_diff_ift_vs_fd": max(c["rel_diff_ift_vs_fd"] for c in cases)}
    return out, {"plant": plant, "dt": dt, "n": n, "tdm": tdm, "lam": lam}


def _experiments_case(size: str, setup: dict) -> dict:
    cfg = _SIZES[size]
    plant, dt, n, tdm, lam = setup["plant"], setup["dt"], setup["n"], setup["tdm"], setup["lam"]
    r = 1e-3 * np.ones(n)
    r[n // 2:] = 0.0
    start = PI(60.0, 300.0, dt=dt)
    common = dict(reference_model=tdm, weight_u=lam, trust_region=1.0)
    plant.experiments = 0
    classical = IFTTuner(plant, start, r, gradient="classical", **common).fit(cfg["iterations"])
    target = 1.01 * classical.criterion_
    n_classical = experiments_to_reach(classical, target)
    algo = IFTTuner(plant, start, r, gradient="algorithmic", **common).fit(cfg["iterations"])
    n_algo = experiments_to_reach(algo, target)
    model_only = IFTTuner(plant, start, r, gradient="algorithmic", measure_on_plant=False, **common
                          ).fit(cfg["iterations"])
    n_model = experiments_to_reach(model_only, target)
    return {
        "loop": "IPMCPlant displacement, PI, 1 mm step up and down", "iterations": cfg["iterations"],
        "target_criterion": target, "classical_final_criterion": classical.criterion_,
        # The algorithmic route tunes on the model (no plant experiment) and verifies once on the plant.
        "algorithmic_strategy": "tuned on the CasADi model, one verification experiment on the plant",
        "classical": n_classical, "algorithmic": n_model,
        "algorithmic_measured_each_iteration": n_algo,
        "classical_total": classical.experiments_, "algorithmic_total": model_only.experiments_,
        "algorithmic_measured_each_iteration_total": algo.experiments_,
        "algorithmic_final_criterion": model_only.criterion_,
        "algorithmic_measured_each_iteration_final_criterion": algo.criterion_,
        "ratio_algorithmic_to_classical": (None if not (n_model and n_classical) else n_model / n_classical),
        "initial_criterion": classical.initial_criterion_,
        "final_parameters": {"classical": classical.controller_.parameters.tolist(),
                             "algorithmic": model_only.controller_.parameters.tolist(),
                             "algorithmic_measured_each_iteration": algo.controller_.parameters.tolist()},
    }


#: Plant/model mismatch of section (v): the "rig" strip is drier and stiffer than the model's.
MISMATCH = {"c_A": 0.9, "alpha_0": 0.9, "E": 1.15}


def _mismatch_case(size: str, setup: dict) -> dict:
    """(v) Plant != model: classical on the plant, model-only and hybrid, all judged on the plant."""
    cfg = _SIZES[size]
    model_plant, dt, n, tdm, lam = setup["plant"], setup["dt"], setup["n"], setup["tdm"], setup["lam"]
    p = model_plant.params
    rig = IPMCPlant(model_plant.model, params=p.replace(**{k: p[k] * f for k, f in MISMATCH.items()}), dt=dt)
    r = 1e-3 * np.ones(n)
    r[n // 2:] = 0.0
    start = PI(60.0, 300.0, dt=dt)
    common = dict(reference_model=tdm, weight_u=lam, trust_region=1.0)
    it = cfg["iterations"]
    classical = IFTTuner(rig, start, r, gradient="classical", **common).fit(it)
    target = 1.01 * classical.criterion_
    model_only = IFTTuner(rig, start, r, gradient="algorithmic", model=model_plant, measure_on_plant=False,
                          **common).fit(it)
    hybrid = IFTTuner(rig, start, r, gradient="hybrid", model=model_plant, **common).fit(it)
    # Start classical IFT from the model's optimum (the model-only tuning used no rig experiment).
    refined = IFTTuner(rig, model_only.controller_, r, gradient="classical", **common).fit(it)
    out = {"mismatch_factors": MISMATCH, "iterations": it, "target_criterion": target}
    for name, t in (("classical", classical), ("algorithmic_model_only", model_only), ("hybrid", hybrid),
                    ("model_then_classical", refined)):
        out[name] = {"final_criterion_on_plant": t.criterion_, "experiments_total": t.experiments_,
                     "experiments_to_target": experiments_to_reach(t, target),
                     "parameters": t.controller_.parameters.tolist()}
    return out


@renamed_keywords(seed="random_state")
def run_crosscheck(size: str = "ci", random_state: int | np.random.Generator = 0) -> dict:
    """Run the whole cross-check and return its figures as a JSON-ready dict.

    Parameters
    ----------
    size : {"ci", "full"}, optional
        "ci": ~200 noisy runs, a 2 s IPMC record at 100 Hz with 6 segments;
        "full": 2000 runs, 4 s at 200 Hz, 10 segments.
    random_state : int or numpy.random.Generator, optional
        Seed of the noisy runs (``seed=`` is its deprecated alias).

    Returns
    -------
    dict
        Keys ``lti_noise_free``, ``lti_noise``, ``ipmc_model``,
        ``experiments_to_target``, ``plant_model_mismatch``, ``seconds``; in particular
        ``lti_noise_free.max_rel_diff_ift_vs_ad``,
        ``ipmc_model.max_rel_diff_ift_vs_ad`` and
        ``experiments_to_target.{classical, algorithmic}``.
    """
    if size not in _SIZES:
        raise InputError(f"size = {size!r}; choose one of {', '.join(_SIZES)}")
    seed = integer_seed(random_state)
    t0 = time.perf_counter()
    lti, noise = _lti_case(size, seed)
    ipmc, setup = _ipmc_case(size)
    exps = _experiments_case(size, setup)
    mismatch = _mismatch_case(size, setup)
    return {"size": size, "seed": seed, "lti_noise_free": lti, "lti_noise": noise, "ipmc_model": ipmc,
            "experiments_to_target": exps, "plant_model_mismatch": mismatch,
            "seconds": time.perf_counter() - t0}
