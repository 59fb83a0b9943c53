"""The closed loop (plant model + controller) as one CasADi graph.

One closed-loop sample reads the plant output from the state, adds the
measurement noise/disturbance ``v_k``, lets the controller choose ``u_k`` from
``(r_k, y_k)``, limits it to the actuator range, adds an input disturbance
and advances the plant. The sample is an expanded SX function repeated over
the reference with ``mapaccum``; the controller parameters ``rho`` and the
plant data ``theta`` are inputs, so one graph per structure serves every
iteration, and the exact sensitivities dy/drho, du/drho (forward AD) give the
algorithmic IFT gradient and Gauss-Newton matrix. They come from a second
sample function that carries dX/drho with the state (compiled like the first),
not from differentiating the record, which would run every sample's
derivative in CasADi's virtual machine.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from ipmc_opt import InputError
from ipmc_opt.compile import compiled

from .controllers import Controller

# PlantModel and check_reference live here (plants imports them), so the two modules form no import cycle.
__all__ = ["ClosedLoop", "ClosedLoopResult", "PlantModel", "check_reference", "closed_loop"]

_GRAPH_CACHE: dict = {}
#: Rows of the closed loop's exogenous input W: reference, output noise, input disturbance, injection.
N_EXOGENOUS = 4


@dataclass
class PlantModel:
    """A plant as CasADi functions for the closed-loop graph.

    Attributes
    ----------
    step : casadi.Function
        ``(x, u, theta) -> x_next`` (SX).
    output : casadi.Function
        ``(x, theta) -> y`` (SX); must not depend on the same-instant input.
    x0 : ndarray
        Initial (rest) state.
    theta : ndarray
        Numeric plant data passed as an input (never baked into the graph).
    input_limit : float or None
        Actuator limit |u| <= input_limit.
    key : tuple
        Structural identity (for caching the closed-loop graph).
    """

    step: ca.Function
    output: ca.Function
    x0: np.ndarray
    theta: np.ndarray
    input_limit: float | None
    key: tuple


def check_reference(reference, name: str = "reference") -> np.ndarray:
    """Return a reference as a finite 1-D float array of at least 2 samples.

    Parameters
    ----------
    reference : array_like
    name : str, optional
        Argument name for the error message.

    Returns
    -------
    ndarray
    """
    r = np.asarray(reference, dtype=float)
    if r.ndim != 1 or r.size < 2:
        raise InputError(f"{name} must be a 1-D array of at least 2 samples; got shape {r.shape}")
    bad = np.flatnonzero(~np.isfinite(r))
    if bad.size:
        raise InputError(f"{name}[{bad[0]}] = {r[bad[0]]!r} is not finite")
    return r


@dataclass
class ClosedLoopResult:
    """Simulated closed loop and (optionally) its exact sensitivities.

    Attributes
    ----------
    y, u : ndarray
        Measured output (incl. the given v) and controller output, length N.
    dy, du : ndarray or None
        dy/drho and du/drho, shape (N, n_rho).
    final_state : ndarray or None
        Plant state after the last sample.
    """

    y: np.ndarray
    u: np.ndarray
    dy: np.ndarray | None = None
    du: np.ndarray | None = None
    final_state: np.ndarray | None = None


def _sample(pm: PlantModel, ctrl: Controller):
    """One closed-loop sample as SX: (X, w, rho, theta) -> (X_next, [y, u])."""
    upd = ctrl.casadi_update()
    nxp = pm.step.size1_in(0)
    nxc = upd.size1_in(0)
    nth = pm.step.size1_in(2)
    nrho = upd.size1_in(3)
    X = ca.SX.sym("X", nxp + nxc)
    # r_k, v_k (output noise), d_k (input disturbance after the limit), i_k (a signal added to the
    # controller output before the limit, as an IFT input-injection experiment adds it to the drive command)
    w = ca.SX.sym("w", N_EXOGENOUS)
    rho = ca.SX.sym("rho", nrho)
    th = ca.SX.sym("theta", nth)
    xp, xc = X[:nxp], X[nxp:]
    y = pm.output(xp, th) + w[1]
    xc_next, u = upd(xc, w[0], y, rho)
    u = u + w[3]
    ua = u
    if pm.input_limit is not None:
        ua = ca.fmin(ca.fmax(u, -pm.input_limit), pm.input_limit)
    xp_next = pm.step(xp, ua + w[2], th)
    return X, w, rho, th, ca.vertcat(xp_next, xc_next), ca.vertcat(y, u), nxp, nxc


def _symbols(n: int, nrho: int, nth: int, nx: int):
    return ca.MX.sym("rho", nrho), ca.MX.sym("W", N_EXOGENOUS, n), ca.MX.sym("theta", nth), ca.MX.sym("x0", nx)


def _build(pm: PlantModel, ctrl: Controller, n: int):
    X, w, rho, th, x_next, yu_k, nxp, nxc = _sample(pm, ctrl)
    # Compiled (cached per structure) when it is large enough to pay, e.g. an IPMC plant.
    f = compiled(ca.Function("cl_step", [X, w, rho, th], [x_next, yu_k]))
    acc = f.mapaccum("cl_record", n)
    rm, Wm, tm, x0 = _symbols(n, rho.numel(), th.numel(), X.numel())
    Xs, Y = acc(x0, Wm, rm, tm)
    sim = ca.Function("cl_sim", [rm, Wm, tm, x0], [Y, Xs[:nxp, -1]], ["rho", "w", "theta", "x0"],
                      ["yu", "x_final"])
    return sim, nxc


def _build_sensitivities(pm: PlantModel, ctrl: Controller, n: int) -> ca.Function:
    """``(rho, W, theta, x0) -> (yu, dyu/drho)`` of the record, built on first use.

    The sensitivities get their own sample, propagating S = dX/drho with the
    state (S+ = df/dX S + df/drho: one tangent per parameter in the same
    compiled sample). Differentiating the compiled record instead runs every
    sample's derivative in the virtual machine: 30-40x one simulation on an
    IPMC plant, against about 5x with this sample (benchmarks/gradient_modes.py).
    """
    X, w, rho, th, x_next, yu_k, _, _ = _sample(pm, ctrl)
    nx, nrho = X.numel(), rho.numel()
    S = ca.SX.sym("S", nx, nrho)
    dx_next = ca.jtimes(x_next, X, S) + ca.jacobian(x_next, rho)
    dyu_k = ca.jtimes(yu_k, X, S) + ca.jacobian(yu_k, rho)
    fs = compiled(ca.Function("cl_sens_step", [ca.vertcat(X, ca.vec(S)), w, rho, th],
                              [ca.vertcat(x_next, ca.vec(dx_next)), ca.vertcat(yu_k, ca.vec(dyu_k))]))
    acc = fs.mapaccum("cl_sens_record", n)
    rm, Wm, tm, x0 = _symbols(n, nrho, th.numel(), nx)
    # x0 does not depend on rho: the sensitivities start at zero.
    _, O = acc(ca.vertcat(x0, ca.DM.zeros(nx * nrho)), Wm, rm, tm)
    yu = ca.vec(O[:2, :].T)  # [y_0..y_{N-1}, u_0..u_{N-1}]
    # rows of O: y, u, then (dy/drho_j, du/drho_j) for j = 0..nrho-1
    dyu = ca.vertcat(O[2::2, :].T, O[3::2, :].T)
    return ca.Function("cl_jac", [rm, Wm, tm, x0], [yu, dyu], ["rho", "w", "theta", "x0"], ["yu", "dyu_drho"])


class ClosedLoop:
    """CasADi closed loop of a plant model and a controller structure over N samples.

    Parameters
    ----------
    plant_model : PlantModel
        From ``plant.closed_loop_model()``.
    controller : Controller
        Fixes the controller structure (its parameters are an input).
    n_samples : int
        Record length N.
    """

    def __init__(self, plant_model: PlantModel, controller: Controller, n_samples: int) -> None:
        if not isinstance(n_samples, (int, np.integer)) or n_samples < 2:
            raise InputError(f"n_samples = {n_samples!r}; the record needs at least 2 samples")
        self.plant_model = plant_model
        self.controller = controller
        self.n = int(n_samples)
        key = (plant_model.key, plant_model.input_limit, type(controller), controller._structure_key(),
               controller.state_size, self.n)
        if key not in _GRAPH_CACHE:
            # The key is structural (plant structure and output, controller structure, length); the numbers
            # (theta, rho) are inputs of the graph.
            sim, nxc = _build(plant_model, controller, self.n)
            _GRAPH_CACHE[key] = {"sim": sim, "nxc": nxc, "plant_model": plant_model}
        self._graphs = _GRAPH_CACHE[key]
        self._sim, self._nxc = self._graphs["sim"], self._graphs["nxc"]

    @property
    def _jac(self) -> ca.Function:
        """The sensitivity record (built and compiled on the first request, then shared by structure)."""
        if "jac" not in self._graphs:
            self._graphs["jac"] = _build_sensitivities(self._graphs["plant_model"], self.controller, self.n)
        return self._graphs["jac"]

    def _inputs(self, reference, v, d, x0=None, injection=None):
        r = check_reference(reference)
        if r.size != self.n:
            raise InputError(f"reference has {r.size} samples; this closed loop was built for {self.n}")
        W = np.zeros((N_EXOGENOUS, self.n))
        W[0] = r
        for i, (name, s) in enumerate((("v", v), ("d", d)), start=1):
            if s is not None:
                s = np.asarray(s, dtype=float).ravel()
                if s.size < self.n or not np.all(np.isfinite(s[:self.n])):
                    raise InputError(f"{name} must hold at least {self.n} finite samples")
                W[i] = s[:self.n]
        if injection is not None:
            s = np.asarray(injection, dtype=float).ravel()[:self.n]  # shorter: nothing injected after its end
            if not np.all(np.isfinite(s)):
                raise InputError("the injected signal must be finite")
            W[3, :s.size] = s
        xp = self.plant_model.x0 if x0 is None else np.asarray(x0, dtype=float).ravel()
        if xp.shape != self.plant_model.x0.shape:
            raise InputError(f"x0 has {xp.size} values; the plant state has {self.plant_model.x0.size}")
        return W, np.concatenate([xp, np.zeros(self._nxc)])

    def simulate(self, rho, reference, v=None, d=None, sensitivities: bool = False,
                 theta: np.ndarray | None = None, x0: np.ndarray | None = None,
                 injection=None) -> ClosedLoopResult:
        """Simulate the loop from rest.

        Parameters
        ----------
        rho : array_like
            Controller parameters.
        reference : array_like
            Reference, N samples.
        v, d : array_like, optional
            Additive output noise/disturbance and input disturbance (default 0).
        sensitivities : bool, optional
            Also return dy/drho and du/drho (exact, forward AD).
        theta : ndarray, optional
            Plant data (default: the plant model's).
        x0 : ndarray, optional
            Initial plant state (default: rest); the controller starts at rest.
        injection : array_like, optional
            Signal added to the controller output before the actuator limit (an
            IFT input-injection experiment); the returned ``u`` includes it.

        Returns
        -------
        ClosedLoopResult
        """
        W, x0 = self._inputs(reference, v, d, x0, injection)
        th = self.plant_model.theta if theta is None else np.asarray(theta, float)
        rho = np.asarray(rho, dtype=float).ravel()
        if sensitivities:
            yu, J = self._jac(rho, W, th, x0)
            yu = np.asarray(yu).ravel()
            J = np.asarray(J)
            return ClosedLoopResult(y=yu[:self.n], u=yu[self.n:], dy=J[:self.n], du=J[self.n:])
        Y, xf = self._sim(rho, W, th, x0)
        Y = np.asarray(Y)
        return ClosedLoopResult(y=Y[0], u=Y[1], final_state=np.asarray(xf).ravel())


def closed_loop(plant, controller: Controller, n_samples: int) -> ClosedLoop:
    """`ClosedLoop` of a plant that provides ``closed_loop_model()``.

    Parameters
    ----------
    plant : DiscretePlant, IPMCPlant or compatible
        Its CasADi model is used (noise-free).
    controller : Controller
    n_samples : int

    Returns
    -------
    ClosedLoop
    """
    if not hasattr(plant, "closed_loop_model"):
        raise InputError(f"{type(plant).__name__} has no closed_loop_model(); the algorithmic route needs a "
                         "plant model (DiscretePlant, IPMCPlant) - pass it as model=")
    return ClosedLoop(plant.closed_loop_model(), controller, n_samples)
