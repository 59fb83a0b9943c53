"""One API vocabulary: new names work, old names warn and still work (issue 12 item 4)."""

import warnings

import numpy as np
import pytest

from ipmc_opt.api import renamed_keywords
from tuning.controllers import PI, PID, PID2DOF, LinearController


def test_controllers_take_dt_as_keyword_and_warn_on_a_positional_dt():
    new = PID(1.0, 2.0, 0.1, dt=0.01, tf=0.02)
    with pytest.warns(DeprecationWarning, match="dt=0.01"):
        old = PID(1.0, 2.0, 0.1, 0.01, tf=0.02)
    assert old.dt == new.dt == 0.01 and old.tf == new.tf == 0.02
    assert np.allclose(old.transfer_function()[0], new.transfer_function()[0])
    with pytest.warns(DeprecationWarning):
        assert PI(1.0, 2.0, 0.5).dt == 0.5
    with pytest.warns(DeprecationWarning):
        assert LinearController([1.0], [1.0, -1.0], 0.2).dt == 0.2
    assert PI(1.0, 2.0, dt=0.5).dt == 0.5 and LinearController([1.0], [1.0, -1.0], dt=0.2).dt == 0.2
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the keyword form is silent
        PI(1.0, 2.0, dt=0.5)
        PID2DOF(1.0, 2.0, 0.1, b=0.5, c=0.2, dt=0.01)


def test_a_missing_or_doubled_dt_is_a_clear_error():
    for make in (lambda: PI(1.0, 2.0), lambda: PID(1.0, 2.0, 0.1), lambda: LinearController([1.0], [1.0, -1.0]),
                 lambda: PID2DOF(1.0, 2.0, 0.1, b=1.0)):
        with pytest.raises(TypeError, match=r"dt=\.\.\."):
            make()
    with pytest.raises(TypeError, match="give only dt="), pytest.warns(DeprecationWarning):
        PI(1.0, 2.0, 0.1, dt=0.1)


def test_pid2dof_refuses_positional_b_c_dt_instead_of_guessing():
    # PID2DOF(1, 2, 0.1, 0.01) used to take 0.01 as b (while PID takes it as dt)
    with pytest.raises(TypeError, match=r"keywords only.*0\.01.*b=\.\.\., c=\.\.\., dt=\.\.\."):
        PID2DOF(1, 2, 0.1, 0.01)
    c = PID2DOF(1, 2, 0.1, dt=0.01)
    assert c.dt == 0.01 and dict(zip(c.parameter_names, c.parameters))["b"] == 1.0


def test_renamed_keywords_warns_names_the_new_keyword_and_refuses_both():
    @renamed_keywords(maxiter="max_iter", seed="random_state")
    def solve(x, *, max_iter=10, random_state=None):
        return x, max_iter, random_state

    with pytest.warns(DeprecationWarning, match=r"maxiter=\.\.\.\) is deprecated; use max_iter="):
        assert solve(1, maxiter=3) == (1, 3, None)
    with pytest.warns(DeprecationWarning, match="random_state"):
        assert solve(1, seed=4) == (1, 10, 4)
    with pytest.raises(TypeError, match="give only max_iter"):
        solve(1, maxiter=3, max_iter=4)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert solve(2, max_iter=5) == (2, 5, None)


def _toy_problem():
    import casadi as ca

    from design.optimize import ConstraintSpec, DesignProblem, Variable

    xs = ca.SX.sym("x", 2)
    fun = ca.Function("f", [xs], [xs[0] * xs[1], ca.vertcat(xs[0] + xs[1], xs[0])])
    return DesignProblem("toy", [Variable("x", "m", 1e-3, 10e-3, 1e-3), Variable("y", "m", 1e-4, 1e-3, 5e-4)],
                         "area", "m^2", "max", [ConstraintSpec("sum", "m", "max", 3e-3),
                                                ConstraintSpec("x_min", "m", "min", 0.5e-3)], fun)


def test_design_result_prints_human_units_and_writes_strict_si_json(tmp_path):
    import json

    from design.optimize import optimize, solve_derivative_free

    r = optimize(_toy_problem(), verify=False)
    text = str(r)
    assert "area = 2 mm^2" in text and "x                      2 mm  (bounds 1 .. 10 mm)" in text
    assert "y                      1 mm  (bounds 0.1 .. 1 mm)" in text and "sum                    3 <= 3 mm" in text
    assert " m^2" not in text
    path = tmp_path / "toy.json"
    assert json.loads(r.to_json(path)) == json.loads(path.read_text())
    assert json.loads(path.read_text())["objective"] == {"name": "area", "value": pytest.approx(2e-6), "unit": "m^2",
                                                         "sense": "max"}
    r.objective["value"] = float("nan")  # the shared strict converter: NaN is refused, never written as null
    from ipmc_opt.errors import NumericalError

    with pytest.raises(NumericalError, match="not finite"):
        r.to_json()
    # old option names of the design drivers
    with pytest.warns(DeprecationWarning, match="use random_state="):
        old = optimize(_toy_problem(), verify=False, seed=3)
    assert old.objective["value"] == pytest.approx(2e-6)
    with pytest.warns(DeprecationWarning, match="use max_iter="):
        df = solve_derivative_free(_toy_problem(), maxiter=30, random_state=1)
    assert df.feasible


@pytest.mark.slow
def test_library_figures_use_no_pyplot_and_keep_the_backend(tmp_path):
    import pathlib
    import re
    import subprocess
    import sys

    root = pathlib.Path(__file__).resolve().parents[1]
    offenders = [str(p.relative_to(root)) for pkg in ("ipmc_opt", "identification", "design", "tuning")
                 for p in (root / pkg).rglob("*.py")
                 if re.search(r"^\s*(import matplotlib\.pyplot|from matplotlib import pyplot|matplotlib\.use\()",
                              p.read_text(), re.M)]
    assert offenders == []
    # and at run time: drawing a design, a case-style report and a fit leaves pyplot unimported, the backend as set
    code = f"""
import sys, matplotlib
matplotlib.use("svg")
from design.micromanipulator import Micromanipulator, plot_design
from tuning.reports import plot_stability
dev = Micromanipulator()
fig = plot_design(dev, dev.optimize().x, {str(tmp_path / 'm.png')!r})
plot_stability({{"improvement_ratios": [3.0, 5.0], "run_seeds": [0, 1], "destabilised_seeds": [1], "runs": 2,
                "destabilised_runs": 1}}, {str(tmp_path / 's.png')!r})
assert type(fig).__module__ == "matplotlib.figure", type(fig)
assert "matplotlib.pyplot" not in sys.modules, "pyplot was imported"
assert matplotlib.get_backend() == "svg", matplotlib.get_backend()
"""
    run = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    assert (tmp_path / "m.png").read_bytes()[:4] == b"\x89PNG" and (tmp_path / "s.png").stat().st_size > 5000


#: Modules rewritten on a parallel branch when this test was written; they get __all__ at the merge.
_ALL_PENDING: set[str] = set()


def test_every_public_module_declares_all_and_every_listed_name_exists():
    from test_docstrings import public_modules

    missing, unknown = [], []
    for module in public_modules():
        if module.__name__ in _ALL_PENDING:
            continue
        names = getattr(module, "__all__", None)
        if names is None:
            missing.append(module.__name__)
            continue
        unknown += [f"{module.__name__}.{n}" for n in names if not hasattr(module, n)]
    assert missing == [] and unknown == []


def test_plants_and_rig_take_random_state_and_warn_on_seed():
    import ipmc_opt
    from tuning.plants import DiscretePlant, IPMCPlant
    from tuning.rig import VirtualRig

    new = DiscretePlant([1.0], [1.0, -0.9], dt=1.0, noise_std=0.1, random_state=3)
    with pytest.warns(DeprecationWarning, match=r"DiscretePlant\(seed=\.\.\.\) is deprecated; use random_state="):
        old = DiscretePlant([1.0], [1.0, -0.9], dt=1.0, noise_std=0.1, seed=3)
    c = PI(0.2, 0.05, dt=1.0)
    assert np.array_equal(new.run(np.ones(50), c).y, old.run(np.ones(50), c).y)  # same seed, same noise
    model = ipmc_opt.IPMCModel(n_segments=4)
    with pytest.warns(DeprecationWarning, match="VirtualRig"):
        a = VirtualRig(model, dt=0.01, seed=5)
    b = VirtualRig(model, dt=0.01, random_state=5)
    g = VirtualRig(model, dt=0.01, random_state=np.random.default_rng(0))  # a Generator gives the seed
    assert a.seed == b.seed == 5 and a.params == b.params and 0 <= g.seed < 2**31
    with pytest.raises(TypeError, match="give only random_state"):
        VirtualRig(model, dt=0.01, seed=1, random_state=1)
    plant = IPMCPlant(model, dt=0.01)
    with pytest.warns(DeprecationWarning, match=r"IPMCPlant\.n_state is deprecated; use IPMCPlant\.n_states"):
        assert plant.n_state == plant.n_states == plant.device.n_states


def test_strip_n_states_is_the_carried_state_length():
    from design.strip import StripActuator

    strip = StripActuator(n_segments=4)
    assert strip.n_states == strip.dynamic_step().size1_in(0) == strip.initial_state().size
    with pytest.warns(DeprecationWarning, match="n_step_states is deprecated"):
        assert strip.n_step_states == strip.n_states


def test_tuner_fit_takes_max_iter_and_warns_on_iterations_and_updates():
    from tuning import DiscretePlant, IFTTuner, OnlineIFT

    def plant():
        return DiscretePlant([0.5], [1.0, -0.5], dt=1.0)

    args = (PI(0.2, 0.1, dt=1.0), np.ones(40))
    new = IFTTuner(plant(), *args, reference_model=([0.3], [1.0, -0.7])).fit(max_iter=2)
    with pytest.warns(DeprecationWarning, match=r"IFTTuner\.fit\(iterations=\.\.\.\) is deprecated; use max_iter="):
        old = IFTTuner(plant(), *args, reference_model=([0.3], [1.0, -0.7])).fit(iterations=2)
    assert np.allclose(new.controller_.parameters, old.controller_.parameters)
    with pytest.warns(DeprecationWarning, match=r"OnlineIFT\.fit\(updates=\.\.\.\) is deprecated"):
        on_old = OnlineIFT(plant(), *args).fit(updates=1)
    on_new = OnlineIFT(plant(), *args).fit(max_iter=1)
    assert np.allclose(on_old.controller_.parameters, on_new.controller_.parameters)


def test_case_entry_points_take_random_state_and_max_iter():
    from ipmc_opt.api import integer_seed
    from ipmc_opt.errors import InputError
    from tuning.cases.position import stability_study

    with pytest.warns(DeprecationWarning) as record:
        old = stability_study(n_runs=1, seconds=2.5, iterations=1, seed=2)
    assert {str(w.message).split("(")[1].split("=")[0] for w in record} == {"iterations", "seed"}
    new = stability_study(n_runs=1, seconds=2.5, max_iter=1, random_state=2)
    assert old["improvement_ratios"] == new["improvement_ratios"] and new["run_seeds"] == [2]
    assert integer_seed(7) == 7 and integer_seed("3") == 3 and 0 <= integer_seed(np.random.default_rng(1))
    for bad in (-1, 1.5, "x", True):
        with pytest.raises(InputError, match="random_state"):
            integer_seed(bad)


def test_every_result_class_writes_json_one_way(tmp_path):
    import inspect
    import json

    from design.microgripper import GripperDesign
    from design.optimize import DesignResult
    from design.stepper_motor import StepperFigures
    from identification.report import IdentificationResult
    from ipmc_opt.fileio import JSONResultMixin
    from tuning import DiscretePlant, IFTTuner, OnlineIFT
    from tuning.cases import CaseResult
    from tuning.schedule import GainSchedule

    for cls in (DesignResult, GripperDesign, StepperFigures, IdentificationResult, IFTTuner, OnlineIFT, CaseResult,
                GainSchedule):
        assert issubclass(cls, JSONResultMixin), cls
        assert str(inspect.signature(cls.to_json)) == "(self, path: 'str | os.PathLike | None' = None, " \
                                                      "indent: 'int' = 2) -> 'str'", cls
    t = IFTTuner(DiscretePlant([0.5], [1.0, -0.5], dt=1.0), PI(0.2, 0.1, dt=1.0), np.ones(40),
                 reference_model=([0.3], [1.0, -0.7])).fit(max_iter=1)
    text = t.to_json(tmp_path / "t.json", indent=None)
    assert "\n" not in text.strip() and json.loads((tmp_path / "t.json").read_text())["controller"]["type"] == "PI"


def test_to_json_with_a_number_first_is_the_old_indent_and_warns(tmp_path, monkeypatch):
    import json

    from tuning.schedule import GainSchedule

    monkeypatch.chdir(tmp_path)
    s = GainSchedule.__new__(GainSchedule)
    monkeypatch.setattr(GainSchedule, "to_dict", lambda self: {"a": [1, 2]})
    with pytest.warns(DeprecationWarning, match="to_json\\(indent=INDENT\\)"):
        text = s.to_json(4)
    assert text == json.dumps({"a": [1, 2]}, indent=4) + "\n" and list(tmp_path.iterdir()) == []


def test_model_n_states_is_the_state_carried_between_records_and_n_carry_the_steps():
    # n_states: what simulate/simulator take as x0 and give back; n_carry: the step function's carry
    import ipmc_opt

    model = ipmc_opt.IPMCModel(ipmc_opt.Geometry(30e-3, 5e-3, 0.2e-3), n_segments=7, jit=False)
    sim = model.simulator(5)
    assert sim.size1_in(4) == model.n_states == 2 * 7 + 8
    assert sim.size1_out(1) == model.n_states
    assert model.step_function().size1_in(0) == model.n_carry == 3 * 7 + 13
