"""Benchmark: forward sensitivities vs adjoint (reverse mode) for the IFT criterion gradient, in one run.

The algorithmic IFT route needs dJ/drho of J = 1/(2N) sum [(y - y_d)^2 + lambda u^2]
over a closed-loop record. It takes the forward sensitivities dy/drho, du/drho
(one tangent per controller parameter, propagated with the state), because its
Gauss-Newton step also needs R = 1/N sum dy dy^T. An adjoint sweep gives the
gradient alone, at a cost independent of the number of parameters, but must
keep the trajectory for the backward sweep. This script times, on the same
CasADi closed loop (`tuning.closed_loop.ClosedLoop`):

* ``simulate``: the record alone;
* ``forward``: record + dy/drho, du/drho (what the tuner uses; gradient and R from it);
* ``adjoint``: J and dJ/drho by reverse mode through the record's ``mapaccum``;

for an IPMC strip plant (n = 6 segments, 0.01 s, PI and PID) and for a linear
controller with many coefficients on an LTI plant (where the parameter count,
not the plant, dominates). Ratios are to ``simulate`` in the same run; the
gradients of the two modes are compared.

Usage: ``python benchmarks/gradient_modes.py [--samples 2000] [--repeat 5]``
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

# Run as a script, this folder is sys.path[0] and its design.py would hide the `design` package.
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

import casadi as ca  # noqa: E402
import numpy as np  # noqa: E402

import ipmc_opt  # noqa: E402
from tuning import PI, PID, DiscretePlant, IPMCPlant, LinearController  # noqa: E402
from tuning.closed_loop import N_EXOGENOUS, closed_loop  # noqa: E402


def _best(fn, repeat: int) -> float:
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def _adjoint(loop, yd: np.ndarray, weight_u: float) -> ca.Function:
    """J(rho) and its reverse-mode gradient over the loop's own record function."""
    n = loop.n
    rm = ca.MX.sym("rho", loop.controller.parameters.size)
    Wm = ca.MX.sym("W", N_EXOGENOUS, n)
    tm = ca.MX.sym("theta", loop.plant_model.theta.size)
    x0 = ca.MX.sym("x0", loop.plant_model.x0.size + loop._nxc)
    ydm = ca.MX.sym("yd", 1, n)
    Y, _ = loop._sim(rm, Wm, tm, x0)
    e = Y[0, :] - ydm
    J = (ca.sumsqr(e) + weight_u * ca.sumsqr(Y[1, :])) / (2 * n)
    return ca.Function("J_grad", [rm, Wm, tm, x0, ydm], [J, ca.gradient(J, rm)])


def case(name: str, plant, ctrl, n: int, repeat: int, scale: float = 1.0, weight_u: float = 1e-3) -> None:
    loop = closed_loop(plant, ctrl, n)
    t = np.arange(n)
    r = np.where((t // max(n // 4, 1)) % 2 == 0, 0.5, -0.5) * scale  # a square reference
    yd = np.asarray(r, float)  # track the reference itself
    rho = ctrl.parameters
    W, x0 = loop._inputs(r, None, None)
    th = loop.plant_model.theta
    adj = _adjoint(loop, yd[None, :], weight_u)

    def fwd():
        res = loop.simulate(rho, r, sensitivities=True)
        e = res.y - yd
        g = (res.dy.T @ e + weight_u * res.du.T @ res.u) / n
        R = (res.dy.T @ res.dy + weight_u * res.du.T @ res.du) / n
        return g, R

    g_f, _ = fwd()
    _, g_a = adj(rho, W, th, x0, yd[None, :])
    g_a = np.asarray(g_a).ravel()
    t_sim = _best(lambda: loop.simulate(rho, r), repeat)
    t_fwd = _best(fwd, repeat)
    t_adj = _best(lambda: adj(rho, W, th, x0, yd[None, :]), repeat)
    err = float(np.max(np.abs(g_f - g_a)) / max(np.max(np.abs(g_f)), 1e-300))
    print(f"{name:<44} {rho.size:>3} | {1e3 * t_sim:9.2f} | {1e3 * t_fwd:9.2f} {t_fwd / t_sim:6.2f}x | "
          f"{1e3 * t_adj:9.2f} {t_adj / t_sim:6.2f}x | {t_fwd / t_adj:6.2f} | {err:.1e}")


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print the table."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=2000, help="record length N (default 2000)")
    ap.add_argument("--repeat", type=int, default=5, help="best of this many runs (default 5)")
    args = ap.parse_args(argv)
    n = args.samples
    print(f"N = {n} samples; times in ms (best of {args.repeat}); ratios to 'simulate' in the same run")
    print(f"{'case':<44} {'p':>3} | {'simulate':>9} | {'forward':>9} {'':>7} | {'adjoint':>9} {'':>7} | fwd/adj | grad diff")
    model = ipmc_opt.IPMCModel(n_segments=6)
    strip = IPMCPlant(model, dt=0.01)
    # a +-0.5 mm square reference
    case("IPMC strip, PI", strip, PI(200.0, 2000.0, dt=0.01), n, args.repeat, scale=1e-3)
    case("IPMC strip, PID", strip, PID(200.0, 2000.0, 0.5, dt=0.01), n, args.repeat, scale=1e-3)
    lti = DiscretePlant([0.1], [1.0, -0.9], dt=1.0)
    for k in (4, 16, 64):
        num = np.r_[0.05, np.zeros(k - 1)]
        den = np.r_[1.0, -1.0, np.zeros(k - 2)]  # an integrator; den as long as num keeps it proper
        ctrl = LinearController(num, den, dt=1.0)
        case(f"LTI, {k}-coefficient integrating controller", lti, ctrl, n, args.repeat)
    print("fwd/adj > 1: the adjoint gradient is cheaper; the tuner's Gauss-Newton matrix still needs the forward "
          "sensitivities")
    injection(model, n, args.repeat)
    return 0


def injection(model, n: int, repeat: int) -> None:
    """The classical route's input-injection experiment on the IPMC strip: compiled loop vs sample by sample."""
    from tuning.ift import _Injected

    ctrl = PI(200.0, 2000.0, dt=0.01)
    w = 0.5 * np.sin(np.arange(n) * 0.05)
    times = {}
    for fast in (True, False):
        plant = IPMCPlant(model, dt=0.01, noise_std=1e-6, random_state=0, fast=fast)
        plant.run(np.zeros(n), _Injected(ctrl, w), experiment="gradient")  # builds the graphs
        times[fast] = _best(lambda: plant.run(np.zeros(n), _Injected(ctrl, w), experiment="gradient"), repeat)
    print(f"input-injection experiment, IPMC strip, N = {n}: compiled loop {1e3 * times[True]:.2f} ms, "
          f"sample by sample {1e3 * times[False]:.2f} ms ({times[False] / times[True]:.1f}x)")


if __name__ == "__main__":
    raise SystemExit(main())
