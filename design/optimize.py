"""Design optimisation driver: CasADi Opti + IPOPT, derivative-free comparison, verification.

A device states its design problem as a `DesignProblem`: named variables with
bounds, one objective (``sense`` "max" or "min") and inequality constraints
``value >= bound`` ("min") or ``value <= bound`` ("max"), all computed by one
CasADi Function ``x -> (objective, constraint values)`` through the whole
chain voltage -> strip -> mechanism -> performance. `optimize` solves it with
IPOPT and exact derivatives; `solve_derivative_free` solves the same problem
with `scipy.optimize.differential_evolution` on the same Function evaluated
numerically; `DesignResult` reports the optimum with its active constraints
and multipliers and a re-simulation of the optimum with the dynamic model.

Scaling: variables are mapped to [0, 1] between their bounds, the objective is
divided by its value at the start, each constraint by its bound, so IPOPT sees
O(1) quantities whatever the units. Multipliers are reported unscaled as
``d objective / d bound`` (objective unit per constraint unit): how much the
optimum would improve (or worsen) per unit relaxation of that bound, which is
what limits the design; ``elasticity`` is the same as a ratio of relative changes.
"""

from __future__ import annotations

import math
import sys
import time
from collections import OrderedDict
from dataclasses import asdict, dataclass, field
from typing import Any, Callable

import casadi as ca
import numpy as np

from ipmc_opt.api import renamed_keywords
from ipmc_opt.errors import InputError
from ipmc_opt.fileio import JSONResultMixin, jsonable
from ipmc_opt.progress import report_step
from ipmc_opt.units import display_factor, human

__all__ = ["ACTIVE_TOL", "FEASIBILITY_TOL", "Variable", "ConstraintSpec", "DesignProblem", "ConstraintResult",
           "Verification", "DerivativeFreeResult", "DesignResult", "optimize", "verify_design",
           "solve_derivative_free"]

#: Scaled slack below which a constraint counts as active.
ACTIVE_TOL = 1e-6
#: Relative violation above which a point is infeasible.
FEASIBILITY_TOL = 1e-6


@dataclass
class Variable:
    """A design variable: name, unit, bounds and starting value (SI)."""

    name: str
    unit: str
    lower: float
    upper: float
    start: float


@dataclass
class ConstraintSpec:
    """A requirement ``value >= bound`` (kind "min") or ``value <= bound`` (kind "max")."""

    name: str
    unit: str
    kind: str
    bound: float

    def violation(self, value: float) -> float:
        """Relative violation max(0, shortfall / |bound|) (0 when satisfied)."""
        scale = abs(self.bound) if self.bound != 0 else 1.0
        short = (self.bound - value) if self.kind == "min" else (value - self.bound)
        return max(0.0, short / scale)


@dataclass
class DesignProblem:
    """A design optimisation problem over one CasADi Function.

    Attributes
    ----------
    name : str
        Problem name (for reports).
    variables : list of Variable
        Design variables in the order of the Function input.
    objective_name, objective_unit, sense : str
        Objective and whether to maximise ("max") or minimise ("min") it.
    constraints : list of ConstraintSpec
        Requirements, in the order of the Function's second output.
    function : casadi.Function
        ``x[n] -> (objective, constraint values[m])``, symbolic-capable.
    verify : callable, optional
        ``x -> dict`` of objective and constraint values recomputed with the
        dynamic model (re-simulation); keys are constraint/objective names.
    describe : callable, optional
        ``x -> dict`` of further design figures for the report.
    expand : bool
        Expand the graph to SX for IPOPT (faster when the chain is pure SX).
    hessian : str
        "exact" or "limited-memory".
    """

    name: str
    variables: list[Variable]
    objective_name: str
    objective_unit: str
    sense: str
    constraints: list[ConstraintSpec]
    function: ca.Function
    verify: Callable[[np.ndarray], dict] | None = None
    describe: Callable[[np.ndarray], dict] | None = None
    expand: bool = True
    hessian: str = "exact"

    def __post_init__(self) -> None:
        if self.sense not in ("max", "min"):
            raise InputError(f"sense = {self.sense!r}; choose 'max' or 'min'")
        for c in self.constraints:
            if c.kind not in ("min", "max"):
                raise InputError(f"constraint {c.name}: kind = {c.kind!r}; choose 'min' or 'max'")

    # ---- scaling ---------------------------------------------------------------------
    @property
    def lower(self) -> np.ndarray:
        """Lower bounds of the variables."""
        return np.array([v.lower for v in self.variables], dtype=float)

    @property
    def upper(self) -> np.ndarray:
        """Upper bounds of the variables."""
        return np.array([v.upper for v in self.variables], dtype=float)

    @property
    def start(self) -> np.ndarray:
        """Starting point of the variables."""
        return np.array([v.start for v in self.variables], dtype=float)

    def to_x(self, z):
        """Physical design from the scaled variables z in [0, 1] (numbers or symbols)."""
        return self.lower + (self.upper - self.lower) * z

    def to_z(self, x) -> np.ndarray:
        """Scaled variables of a physical design."""
        return (np.asarray(x, dtype=float) - self.lower) / (self.upper - self.lower)

    def evaluate(self, x) -> tuple[float, np.ndarray]:
        """Objective and constraint values at the physical design ``x`` (numeric)."""
        obj, g = self.function(np.asarray(x, dtype=float))
        return float(obj), np.asarray(g, dtype=float).ravel()

    def _scales(self) -> tuple[float, np.ndarray, np.ndarray]:
        obj0, g0 = self.evaluate(self.start)
        s_f = abs(obj0) if obj0 != 0 and math.isfinite(obj0) else 1.0
        sgn = np.array([1.0 if c.kind == "min" else -1.0 for c in self.constraints])
        scale = np.array([abs(c.bound) if c.bound != 0 else max(abs(gi), 1e-300) for c, gi in zip(self.constraints, g0)])
        return s_f, sgn, scale

    def scaled_constraints(self, g, sgn: np.ndarray, scale: np.ndarray):
        """Constraints as ``c >= 0`` (relative to each bound)."""
        b = np.array([c.bound for c in self.constraints])
        return sgn * (g - b) / scale


@dataclass
class ConstraintResult:
    """One constraint (or variable bound) at the optimum.

    ``multiplier`` is d objective / d bound [objective unit per constraint
    unit] (zero for an inactive constraint); ``elasticity`` the relative
    version (d objective / objective) / (d bound / bound).
    """

    name: str
    value: float
    bound: float
    unit: str
    kind: str
    active: bool
    multiplier: float
    elasticity: float


@dataclass
class Verification:
    """Re-simulation of a design with the dynamic model.

    ``max_violation`` is the largest relative constraint violation
    (0 = every constraint holds), ``values`` the re-simulated figures,
    ``objective`` the re-simulated objective and ``objective_error`` its
    relative difference from the optimiser's value.
    """

    max_violation: float
    values: dict[str, float]
    objective: float
    objective_error: float
    violations: dict[str, float]


@dataclass
class DerivativeFreeResult:
    """The same problem solved by differential evolution (no derivatives)."""

    method: str
    objective: float
    variables: dict[str, float]
    max_violation: float
    feasible: bool
    evaluations: int
    seconds: float
    message: str

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (JSON-ready)."""
        return asdict(self)


@dataclass
class DesignResult(JSONResultMixin):
    """Optimum of a design problem (lmfit-style report).

    Attributes
    ----------
    problem : str
        Problem name.
    objective : dict
        ``{name, value, unit, sense}``.
    variables : dict
        name -> ``{value, unit, lower, upper}``.
    constraints : list of ConstraintResult
        Requirements, then variable bounds (``<name>_min``/``<name>_max``).
    feasible : bool
        False when IPOPT finds the specification infeasible; then
        ``conflicting`` names the constraints violated or binding at the
        least-infeasible point and the values are not an optimum.
    conflicting : list of str
    violated : list of str
        The constraints violated at the least-infeasible point (the first
        entries of ``conflicting``; the rest are binding there).
    converged : bool
        IPOPT reached its optimality tolerance (``Solve_Succeeded`` or
        ``Solved_To_Acceptable_Level``); a feasible but unconverged point is
        not an optimum.
    status : str
        IPOPT return status.
    iterations : int
    evaluations : int
        Model evaluations: every objective, constraint, gradient, Jacobian and
        Hessian call IPOPT made (``evaluation_counts`` has the breakdown).
    evaluation_counts : dict
    seconds : float
        Wall time of the solve [s].
    verified : Verification or None
    derivative_free : DerivativeFreeResult or None
    performance : dict
        Further design figures at the optimum.
    """

    problem: str
    objective: dict[str, Any]
    variables: dict[str, dict[str, Any]]
    constraints: list[ConstraintResult]
    feasible: bool
    conflicting: list[str]
    status: str
    iterations: int
    evaluations: int
    evaluation_counts: dict[str, int]
    seconds: float
    verified: Verification | None = None
    derivative_free: DerivativeFreeResult | None = None
    performance: dict[str, float] = field(default_factory=dict)
    violated: list[str] = field(default_factory=list)
    converged: bool = True

    @property
    def x(self) -> np.ndarray:
        """Continuous design vector at the optimum (SI; discrete choices, marked ``choices``, excluded)."""
        return np.array([v["value"] for v in self.variables.values() if "choices" not in v], dtype=float)

    @property
    def active(self) -> list[ConstraintResult]:
        """Active constraints and bounds: what limits the design."""
        return [c for c in self.constraints if c.active]

    def comparison(self) -> dict[str, float] | None:
        """Gradient-based against derivative-free: objective ratio and evaluation ratio."""
        if self.derivative_free is None:
            return None
        df = self.derivative_free
        ratio = self.objective["value"] / df.objective if df.objective else None  # no ratio to a zero objective
        return {"objective_ratio": ratio, "evaluations_ratio": df.evaluations / max(self.evaluations, 1),
                "seconds_ratio": df.seconds / max(self.seconds, 1e-12)}

    def to_dict(self) -> dict[str, Any]:
        """Plain dict in the layout of ``ipmc design --out`` (strict JSON data, SI).

        Raises
        ------
        ipmc_opt.errors.NumericalError
            A NaN or infinite figure (`ipmc_opt.fileio.jsonable`): a result holding one is not a result.
        """
        d = {
            "problem": self.problem,
            "objective": dict(self.objective),
            "variables": {k: dict(v) for k, v in self.variables.items()},
            "constraints": [asdict(c) for c in self.constraints],
            "feasible": self.feasible,
            "conflicting": list(self.conflicting),
            "violated": list(self.violated),
            "converged": self.converged,
            "status": self.status,
            "iterations": self.iterations,
            "evaluations": self.evaluations,
            "evaluation_counts": dict(self.evaluation_counts),
            "seconds": self.seconds,
            "verified": asdict(self.verified) if self.verified is not None else None,
            "derivative_free": self.derivative_free.to_dict() if self.derivative_free is not None else None,
            "comparison": self.comparison(),
            "performance": dict(self.performance),
        }
        return jsonable(d, self.problem)

    def __str__(self) -> str:
        """Report in human units (uL/min, mm, um, mN, deg); the JSON keeps SI."""
        o = self.objective
        head = ("OPTIMUM" if self.converged else "NOT CONVERGED (feasible point, not an optimum)") if self.feasible \
            else "INFEASIBLE SPECIFICATION (no optimum)"
        lines = [f"[[{self.problem} design: {head}]]",
                 f"  objective   {o['sense']} {o['name']} = {human(o['value'], o['unit'], 6)}",
                 f"  solver      IPOPT {self.status}, {self.iterations} iterations, "
                 f"{self.evaluations} model evaluations, {self.seconds:.3g} s"]
        if not self.feasible:
            binding = [c for c in self.conflicting if c not in self.violated]
            lines.append(f"  conflicting violated: {', '.join(self.violated) or '-'}; binding: {', '.join(binding) or '-'}")
        lines.append("[[variables]]")
        for k, v in self.variables.items():
            f, u = display_factor(v["value"], v["unit"])  # one unit per row
            lines.append(f"  {k:<22} {v['value'] * f:.6g} {u}  (bounds {v['lower'] * f:.4g} .. {v['upper'] * f:.4g} {u})".rstrip())
        lines.append("[[constraints]]   value / bound [unit]   active   d objective / d bound")
        for c in self.constraints:
            rel = ">=" if c.kind == "min" else "<="
            flag = "ACTIVE" if c.active else "      "
            mult = f"{_per(c.multiplier, o['value'], o['unit'], c.bound, c.unit)} (elasticity {c.elasticity:.3g})" if c.active else ""
            f, u = display_factor(max(abs(c.value), abs(c.bound)), c.unit)
            lines.append(f"  {c.name:<22} {c.value * f:.6g} {rel} {c.bound * f:.6g} {u:<6} {flag} {mult}")
        if self.verified is not None:
            lines.append(f"[[re-simulation]] max violation {self.verified.max_violation:.3g}, objective "
                         f"{human(self.verified.objective, o['unit'], 6)} (rel. diff {self.verified.objective_error:.2g})")
        if self.derivative_free is not None:
            df = self.derivative_free
            cmp = self.comparison()
            lines.append(f"[[derivative-free: {df.method}]] objective {human(df.objective, o['unit'], 6)}, "
                         f"{df.evaluations} evaluations, {df.seconds:.3g} s, max violation {df.max_violation:.2g}")
            ratio = "-" if cmp["objective_ratio"] is None else f"{cmp['objective_ratio']:.6f}"
            lines.append(f"  gradient/derivative-free objective ratio {ratio}; "
                         f"{cmp['evaluations_ratio']:.1f}x fewer evaluations")
        return "\n".join(lines)


def _per(multiplier: float, objective: float, objective_unit: str, bound: float, constraint_unit: str) -> str:
    """A sensitivity d objective / d bound in the display units of both (uL/min per mm, not m^3/s per m)."""
    fo, uo = display_factor(objective, objective_unit)
    fb, ub = display_factor(bound, constraint_unit)
    per = "" if ub in ("", "1") else f"/{ub}"
    return f"{multiplier * fo / fb:.4g} {uo}{per}".rstrip()


# ---------------------------------------------------------------------------------
# Gradient-based solve
# ---------------------------------------------------------------------------------
@renamed_keywords(seed="random_state")
def optimize(problem: DesignProblem, *, verify: bool = True, derivative_free: bool = False,
             tol: float = 1e-10, max_iter: int = 500, random_state: int | np.random.Generator = 0, print_level: int = 0,
             restarts: int = 8) -> DesignResult:
    """Solve ``problem`` with CasADi Opti + IPOPT (exact first and second derivatives).

    IPOPT's infeasibility verdict is local (the design problems are
    nonconvex), so when the solve from the specification's start point ends
    infeasible or unconverged, it is repeated from up to ``restarts``
    scrambled-Sobol starting points in the variable box; the first converged
    feasible solve is the result. Only when none succeeds is the
    specification reported infeasible (the least-infeasible end point names
    the conflicting constraints). Evaluations, iterations and time of every
    solve are summed.

    Parameters
    ----------
    problem : DesignProblem
    verify : bool
        Re-simulate the optimum with the dynamic model (``problem.verify``).
    derivative_free : bool
        Also solve with `solve_derivative_free` for comparison.
    tol, max_iter : float, int
        IPOPT tolerance and iteration limit.
    random_state : int or numpy.random.Generator
        Seed of the restarts and of the derivative-free search (``seed=`` is its
        deprecated alias).
    print_level : int
        IPOPT print level (0 silent).
    restarts : int
        Extra starting points tried when a solve fails (0: none).

    Returns
    -------
    DesignResult
        ``feasible`` is False (and ``conflicting`` names the constraints) if
        no solve found a feasible point; ``performance["starts"]`` is the
        number of solves.
    """
    run = _Solver(problem, tol=tol, max_iter=max_iter, print_level=print_level)

    def solve(z0):
        out = run(z0)
        r = out[0]
        report_step(f"{problem.name}: IPOPT solve {r.status}, {r.iterations} iterations, "
                    f"{r.objective['name']} = {human(r.objective['value'], r.objective['unit'])}")
        return out

    tried = [solve(problem.to_z(problem.start))]
    if not (tried[0][0].feasible and tried[0][0].converged) and restarts > 0:
        from scipy.stats import qmc

        for z0 in qmc.Sobol(len(problem.variables), scramble=True, seed=random_state).random(int(restarts)):
            tried.append(solve(z0))
            if tried[-1][0].feasible and tried[-1][0].converged:
                break
    good = [r for r, _ in tried if r.feasible and r.converged]
    result = good[0] if good else min(tried, key=lambda rw: rw[1])[0]
    if len(tried) > 1:
        counts: dict[str, int] = {}
        for r, _ in tried:
            for k, v in r.evaluation_counts.items():
                counts[k] = counts.get(k, 0) + v
        result.evaluation_counts = counts
        result.evaluations = int(sum(counts.values()))
        result.seconds = float(sum(r.seconds for r, _ in tried))
        result.iterations = int(sum(max(r.iterations, 0) for r, _ in tried))
    result.performance["starts"] = len(tried)
    if verify and result.feasible and problem.verify is not None:
        result.verified = verify_design(problem, result.x, result.objective["value"])
        report_step(f"{problem.name}: re-simulated the optimum, max violation {result.verified.max_violation:.2g}")
    if derivative_free:
        result.derivative_free = solve_derivative_free(problem, random_state=random_state)
        report_step(f"{problem.name}: differential evolution, {result.derivative_free.evaluations} evaluations")
    return result


class _Solver:
    """The Opti problem of a `DesignProblem`, built once and solved from any start."""

    def __init__(self, problem: DesignProblem, tol: float, max_iter: int, print_level: int) -> None:
        self.problem = problem
        self.s_f, self.sgn, self.scale = problem._scales()
        nv = len(problem.variables)
        opti = ca.Opti()
        z = opti.variable(nv)
        obj, g = problem.function(problem.to_x(z))
        self.sigma = -1.0 if problem.sense == "max" else 1.0
        opti.minimize(self.sigma * obj / self.s_f)
        b = np.array([c.bound for c in problem.constraints])
        self.con = (self.sgn * (g - b) / self.scale) >= 0
        opti.subject_to(self.con)
        self.z_lo, self.z_hi = z >= 0, z <= 1
        opti.subject_to(self.z_lo)
        opti.subject_to(self.z_hi)
        ipopt = {"print_level": print_level, "tol": tol, "max_iter": max_iter, "sb": "yes",
                 "hessian_approximation": problem.hessian}
        opti.solver("ipopt", {"expand": problem.expand, "print_time": False}, ipopt)
        self.opti, self.z = opti, z

    def __call__(self, z0) -> tuple[DesignResult, float]:
        """Solve from scaled start ``z0``; return the result and its worst relative violation."""
        problem, opti, z = self.problem, self.opti, self.z
        s_f, sgn, scale, sigma = self.s_f, self.sgn, self.scale, self.sigma
        con, z_lo, z_hi = self.con, self.z_lo, self.z_hi
        opti.set_initial(z, np.asarray(z0, dtype=float))
        t0 = time.perf_counter()
        try:
            sol = opti.solve_limited()
        except RuntimeError:
            # IPOPT gave up (e.g. Infeasible_Problem_Detected): read the last iterate.
            sol = opti.debug
        seconds = time.perf_counter() - t0
        stats = opti.stats()
        zv = np.clip(np.asarray(sol.value(z), dtype=float).ravel(), 0.0, 1.0)
        lam_c = np.atleast_1d(np.asarray(sol.value(opti.dual(con)), dtype=float)).ravel()
        mu_lo = np.atleast_1d(np.asarray(sol.value(opti.dual(z_lo)), dtype=float)).ravel()
        mu_hi = np.atleast_1d(np.asarray(sol.value(opti.dual(z_hi)), dtype=float)).ravel()
        xv = problem.to_x(zv)
        objv, gv = problem.evaluate(xv)
        cv = problem.scaled_constraints(gv, sgn, scale)

        rows: list[ConstraintResult] = []
        for i, c in enumerate(problem.constraints):
            active = bool(cv[i] < ACTIVE_TOL)
            # Opti's multiplier mu >= 0 of "c >= delta" is dJ/d(delta); delta = sgn (bound shift) / scale.
            mult = sigma * s_f * lam_c[i] * sgn[i] / scale[i] if active else 0.0
            rows.append(ConstraintResult(c.name, float(gv[i]), float(c.bound), c.unit, c.kind, active, float(mult),
                                         _elasticity(mult, c.bound, objv)))
        width = problem.upper - problem.lower
        for i, v in enumerate(problem.variables):
            for kind, bound, slack, mu in (("min", v.lower, zv[i], mu_lo[i]), ("max", v.upper, 1 - zv[i], -mu_hi[i])):
                active = bool(slack < ACTIVE_TOL)
                mult = sigma * s_f * mu / width[i] if active else 0.0
                rows.append(ConstraintResult(f"{v.name}_{kind}", float(xv[i]), float(bound), v.unit, kind, active,
                                             float(mult), _elasticity(mult, bound, objv)))

        status = str(stats.get("return_status", "unknown"))
        violations = {c.name: c.violation(gv[i]) for i, c in enumerate(problem.constraints)}
        worst = max(violations.values(), default=0.0)
        infeasible_status = status in ("Infeasible_Problem_Detected", "Restoration_Failed",
                                       "Error_In_Step_Computation", "Not_Enough_Degrees_Of_Freedom")
        feasible = worst <= FEASIBILITY_TOL and not infeasible_status
        conflicting: list[str] = []
        violated: list[str] = []
        if not feasible:
            violated = [n for n, v in violations.items() if v > FEASIBILITY_TOL]
            conflicting = violated + [r.name for r in rows if r.active and r.name not in violated]
        counts = {k[len("n_call_"):]: int(v) for k, v in stats.items() if k.startswith("n_call_nlp_")}
        result = DesignResult(
            problem=problem.name,
            objective={"name": problem.objective_name, "value": objv, "unit": problem.objective_unit, "sense": problem.sense},
            variables={v.name: {"value": float(xv[i]), "unit": v.unit, "lower": v.lower, "upper": v.upper}
                       for i, v in enumerate(problem.variables)},
            constraints=rows, feasible=bool(feasible), conflicting=conflicting, status=status,
            iterations=int(stats.get("iter_count", -1)), evaluations=int(sum(counts.values())),
            evaluation_counts=counts, seconds=float(seconds),
            performance=problem.describe(xv) if problem.describe is not None else {}, violated=violated,
            converged=status in ("Solve_Succeeded", "Solved_To_Acceptable_Level"),
        )
        return result, float(worst)


def _elasticity(mult: float, bound: float, obj: float) -> float:
    return float(mult * bound / obj) if obj and mult else 0.0


def verify_design(problem: DesignProblem, x: np.ndarray, objective: float) -> Verification:
    """Re-evaluate every constraint of ``problem`` at ``x`` with ``problem.verify`` (re-simulation)."""
    if problem.verify is None:
        raise InputError(f"problem {problem.name} has no verification (re-simulation) function")
    values = {k: float(v) for k, v in problem.verify(np.asarray(x, dtype=float)).items()}
    missing = [c.name for c in problem.constraints if c.name not in values]
    if missing or problem.objective_name not in values:
        raise InputError(f"verification of {problem.name} lacks {', '.join(missing + [problem.objective_name])}")
    violations = {c.name: c.violation(values[c.name]) for c in problem.constraints}
    obj = values[problem.objective_name]
    err = abs(obj - objective) / abs(objective) if objective else abs(obj)
    return Verification(max_violation=max(violations.values(), default=0.0), values=values, objective=obj,
                        objective_error=float(err), violations=violations)


# ---------------------------------------------------------------------------------
# Derivative-free solve
# ---------------------------------------------------------------------------------
#: Whether `solve_derivative_free` reports progress on stderr when not told (``ipmc design
#: --compare-derivative-free`` switches it on around the device's optimize call).
PROGRESS = {"derivative_free": False}


@renamed_keywords(seed="random_state", maxiter="max_iter")
def solve_derivative_free(problem: DesignProblem, *, random_state: int | np.random.Generator = 0, popsize: int = 15,
                          max_iter: int = 1000, tol: float = 1e-6, polish: bool = True, vectorized: bool = True,
                          progress: bool | None = None) -> DerivativeFreeResult:
    """Solve ``problem`` with `scipy.optimize.differential_evolution` (no exact derivatives).

    Same Function, same scaling; constraints as a ``NonlinearConstraint``
    (DE's feasibility rules), then DE's own polish (trust-constr with finite
    differences). ``evaluations`` counts distinct model evaluations (each
    yields the objective and every constraint), polish included. With
    ``vectorized`` a whole population is evaluated in one mapped call of the
    Function (DE then updates the population generation-wise). ``progress``
    prints the generation, evaluations and time on stderr about once a second
    (default: ``PROGRESS["derivative_free"]``).

    ``random_state`` (int or Generator) seeds DE and ``max_iter`` caps its
    generations; ``seed=`` and ``maxiter=`` are their deprecated aliases.
    """
    from scipy.optimize import NonlinearConstraint, differential_evolution

    s_f, sgn, scale = problem._scales()
    sigma = -1.0 if problem.sense == "max" else 1.0
    nv, ng = len(problem.variables), len(problem.constraints)
    numeric = problem.function
    mapped: dict[int, ca.Function] = {}
    cache: OrderedDict[bytes, tuple[float, np.ndarray]] = OrderedDict()
    count = [0]

    def model(Z):
        Z = np.asarray(Z, dtype=float)
        cols = Z.reshape(nv, -1)
        if cols.shape[1] == 0:  # DE asks for no feasible member's objective
            return np.zeros(0), np.zeros((ng, 0))
        keys = [np.ascontiguousarray(cols[:, j]).tobytes() for j in range(cols.shape[1])]
        todo = [j for j, k in enumerate(keys) if k not in cache]
        if todo:
            X = problem.to_x(cols[:, todo].T).T
            fun = mapped.setdefault(len(todo), numeric.map(len(todo))) if len(todo) > 1 else numeric
            obj, g = fun(X)
            obj = np.asarray(obj, dtype=float).reshape(-1)
            g = np.asarray(g, dtype=float).reshape(ng, -1)
            for i, j in enumerate(todo):
                cache[keys[j]] = (float(obj[i]), g[:, i].copy())
            count[0] += len(todo)
            while len(cache) > 8192:
                cache.popitem(last=False)
        objs = np.array([cache[k][0] for k in keys])
        gs = np.column_stack([cache[k][1] for k in keys])
        return objs, gs

    def objective(Z):
        obj = model(Z)[0]
        val = np.where(np.isfinite(obj), sigma * obj / s_f, 1e10)
        return val if np.ndim(Z) > 1 else float(val[0])

    def constraints(Z):
        g = model(Z)[1]
        c = (sgn[:, None] * (g - np.array([c.bound for c in problem.constraints])[:, None]) / scale[:, None])
        return c if np.ndim(Z) > 1 else c[:, 0]

    t0 = time.perf_counter()
    show = PROGRESS["derivative_free"] if progress is None else bool(progress)
    generation, shown = [0], [t0]

    def report(xk, convergence=None):
        # A minute or more with nothing printed looks like a hang; one line per second does not.
        generation[0] += 1
        now = time.perf_counter()
        if now - shown[0] >= 1.0:
            shown[0] = now
            print(f"derivative-free comparison: generation {generation[0]}/{max_iter}, {count[0]} model evaluations, "
                  f"{now - t0:.0f} s", file=sys.stderr, flush=True)

    res = differential_evolution(objective, bounds=[(0.0, 1.0)] * nv,
                                 constraints=NonlinearConstraint(constraints, 0.0, np.inf), seed=random_state,
                                 popsize=popsize, maxiter=max_iter, tol=tol, polish=polish, init="sobol",
                                 vectorized=vectorized, updating="deferred" if vectorized else "immediate",
                                 callback=report if show else None)
    seconds = time.perf_counter() - t0
    if show:
        print(f"derivative-free comparison: done after {generation[0]} generations, {count[0]} model evaluations, "
              f"{seconds:.1f} s", file=sys.stderr, flush=True)
    z = np.clip(res.x, 0, 1)
    xv = problem.to_x(z)
    objv, gv = problem.evaluate(xv)
    worst = max((c.violation(gv[i]) for i, c in enumerate(problem.constraints)), default=0.0)
    return DerivativeFreeResult(method="scipy.optimize.differential_evolution", objective=objv,
                                variables={v.name: float(xv[i]) for i, v in enumerate(problem.variables)},
                                max_violation=float(worst), feasible=bool(worst <= FEASIBILITY_TOL),
                                evaluations=int(count[0]), seconds=float(seconds), message=str(res.message))




