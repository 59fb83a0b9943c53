"""The book's control cases in their CI size: each runs, improves its criterion, stays stable."""

import json
import math

import numpy as np
import pytest

from ipmc_opt import InputError
from tuning.cases import CASES, plot_case, run_case

KEYS = {"case", "size", "seed", "criterion", "experiments", "stability", "saturation", "controller", "details",
        "history", "units"}


def _check(res, min_ratio):
    d = json.loads(res.to_json())
    assert KEYS <= set(d)
    assert d["criterion"]["final"] < d["criterion"]["initial"] / min_ratio
    assert d["criterion"]["improvement_ratio"] == pytest.approx(d["criterion"]["initial"] / d["criterion"]["final"])
    assert d["stability"]["closed_loop_stable_on_model"] and d["stability"]["applied_controllers_stable_on_model"]
    assert d["experiments"] > 0 and isinstance(d["saturation"]["any"], bool)
    assert set(d["controller"]) == {"initial", "final"} and d["controller"]["final"]["parameters"]
    assert all(math.isfinite(h["criterion"]) for h in d["history"])
    return d


def test_position_case(tmp_path):
    res = run_case("position", "ci", random_state=0)
    d = _check(res, 10)
    ev = d["details"]["evaluation"]
    assert ev["tuned"]["J_step"] < ev["initial"]["J_step"] and ev["tuned"]["J_sine"] < ev["initial"]["J_sine"]
    # Classical IFT: 2 experiments per iteration plus the final evaluation.
    assert res.experiments == 2 * (len(res.history) - 1) + 1
    plot_case(res, tmp_path / "position.png")
    assert (tmp_path / "position.png").stat().st_size > 1000


def test_manipulator_case():
    res = run_case("manipulator", "ci", random_state=0)
    d = _check(res, 10)
    stages = d["details"]["stages"]
    assert stages["disturbance_rejection"]["criterion_final"] < stages["disturbance_rejection"]["criterion_initial"]
    assert stages["set_point"]["criterion_final"] < stages["set_point"]["criterion_initial"]
    assert d["controller"]["final"]["type"] == "PID2DOF"
    ev = d["details"]["evaluation_noise_free"]
    assert {"2-DOF start", "2-DOF tuned", "1-DOF tuned", "2-DOF set-point filter tuned"} == set(ev)
    # DR first, then a free set-point part: better than the 1-DOF PID on the 1-DOF's own criterion.
    assert ev["2-DOF set-point filter tuned"]["J"] < ev["1-DOF tuned"]["J"]
    assert ev["2-DOF set-point filter tuned"]["J_disturbance"] < ev["1-DOF tuned"]["J_disturbance"]
    # With the sensitivity-peak limit the DR criterion is well posed: the weighted 2-DOF PID of the book's
    # procedure beats the 1-DOF PID on the DR and on the SP record, and b, c end inside their bounds.
    cmp_ = d["comparison"]
    assert set(cmp_) >= {"alternative", "tuned", "start"}
    assert cmp_["tuned"]["J_DR"] <= cmp_["alternative"]["J_DR"] and cmp_["tuned"]["J_SP"] < cmp_["alternative"]["J_SP"]
    assert cmp_["tuned"]["J_combined"] < cmp_["alternative"]["J_combined"] < cmp_["start"]["J_combined"]
    assert max(cmp_["tuned"]["Ms"], cmp_["alternative"]["Ms"]) <= d["details"]["sensitivity_peak_limit"] + 1e-9
    b, c = d["controller"]["final"]["parameters"]["b"], d["controller"]["final"]["parameters"]["c"]
    assert 0.0 < b < 3.0 and -2.0 < c < 3.0
    # The case tunes the shipped default design (not the spec's start point).
    from design.pipeline import default_design

    lever = default_design("manipulator")["sampled_device"]["mechanism"]["lever_arm"]
    assert d["details"]["mechanics"]["lever_arm_m"] == lever
    # DR with r = 0 needs one injection experiment per iteration (2 with the normal one, 1 for a backtrack).
    dr = [h for h in d["history"] if h["stage"] == "DR"]
    steps = np.diff([0] + [h["experiments_total"] for h in dr])
    assert set(steps[:-1].tolist()) <= {1, 2} and 2 in steps.tolist()
    assert "comparison" in d and "alternative / tuned" in str(res)


def test_finger_case():
    res = run_case("finger", "ci", random_state=0)
    d = _check(res, 10)
    sched = d["details"]["schedule"]
    assert d["details"]["fitted_schedule"]["status"] == "optimal" and sched["degree"] == 2
    assert sched["status"].startswith("IFT-tuned")
    cmp_ = d["details"]["comparison"]
    assert len(cmp_["per_amplitude"]) == 5
    assert cmp_["sum_normalised_scheduled"] > 0 and cmp_["sum_normalised_single"] > 0
    # The gain falls with the angle, so the tuned proportional gain rises with the amplitude.
    kp = sched["tuning_points"]["gains"]["kp"]
    assert kp[-1] > kp[0]
    _check_schedule_comparison(d)


def _check_schedule_comparison(d):
    # Noise-free evaluation: the schedule, tuned by IFT on its coefficients from the better of the cvxpy fit
    # and the constant best single controller, does not lose to that controller on the summed criterion,
    # and every amplitude where it loses is reported.
    cmp_ = d["comparison"]
    assert cmp_["tuned"]["J_sum_all"] <= cmp_["alternative"]["J_sum_all"] < cmp_["start"]["J_sum_all"]
    assert cmp_["tuned"]["J_sum_tuning_points"] <= cmp_["alternative"]["J_sum_tuning_points"]
    per = d["details"]["comparison"]["per_amplitude"]
    assert cmp_["schedule_loses_at"] == [p["amplitude"] for p in per if p["scheduled"] > p["single"]]
    assert d["details"]["schedule_tuning"]["criterion_final"] <= d["details"]["schedule_tuning"]["criterion_initial"]


def test_surgical_case():
    res = run_case("surgical", "ci", random_state=0)
    d = _check(res, 10)
    cut = d["details"]["cutting"]
    depth = [c["depth_m"] for c in cut]
    assert np.all(np.diff(depth) > 0)  # deeper cut for a larger commanded force
    assert cut[0]["cut_depth_m"] == 0.0 and cut[-1]["cut_depth_m"] > 0  # below / above the cutting threshold
    for c in cut:
        assert c["final_force_N"] == pytest.approx(c["commanded_force_N"], rel=0.05)
    _check_schedule_comparison(d)
    assert d["comparison"]["alternative"]["J_sum_all"] > 1.5 * d["comparison"]["tuned"]["J_sum_all"]


@pytest.mark.slow
def test_pump_case():
    res = run_case("pump", "ci", random_state=0)
    d = _check(res, 5)
    refs = d["details"]["references"]
    assert [(r["frequency_Hz"], r["amplitude_requested_m"]) for r in refs] == [(0.1, 1e-4), (0.1, 3e-4),
                                                                                (0.05, 1e-4), (0.05, 3e-4)]
    # 300 um is beyond the designed membrane's plate-law limit: capped at 90 % of it.
    from design.pipeline import default_design

    t_m = default_design("pump")["sampled_device"]["mechanism"]["membrane_thickness"]
    assert [r["amplitude_m"] for r in refs] == pytest.approx([1e-4, 0.9 * t_m, 1e-4, 0.9 * t_m])
    assert all(r["criterion_final"] < r["criterion_initial"] for r in refs)
    assert d["details"]["drift_tracking"]["ratio_frozen_over_online"] > 3


def test_stability_study_ci():
    from tuning.cases.position import stability_study

    res = stability_study(n_runs=10, seconds=2.5, max_iter=4)
    assert res["runs"] == 10 and res["destabilised_runs"] == 0
    assert res["improvement_ratio"]["min"] > 1


def test_unknown_case_and_bad_size():
    with pytest.raises(InputError, match="unknown case"):
        run_case("teleporter")
    with pytest.raises(InputError, match="size"):
        run_case("position", size="huge")
    with pytest.raises(InputError, match="random_state = -1 must be >= 0"):
        run_case("position", random_state=-1)
    assert set(CASES) == {"position", "finger", "pump", "manipulator", "manipulator2d", "surgical", "gripper"}


def test_write_json_is_atomic_and_checks_the_folder(tmp_path):
    from tuning.cases import write_json

    write_json({"a": np.float64(1.5), "b": np.array([1, 2]), "d": np.bool_(True)}, tmp_path / "x.json")
    assert json.loads((tmp_path / "x.json").read_text()) == {"a": 1.5, "b": [1, 2], "d": True}
    assert [p.name for p in tmp_path.iterdir()] == ["x.json"]
    # the one strict converter (ipmc_opt.fileio.jsonable): a NaN is refused by name, never written as null
    from ipmc_opt.errors import NumericalError

    with pytest.raises(NumericalError, match=r"result\.c = nan"):
        write_json({"c": float("nan")}, tmp_path / "y.json")
    assert [p.name for p in tmp_path.iterdir()] == ["x.json"]
    with pytest.raises(InputError, match="does not exist"):
        write_json({}, tmp_path / "missing" / "x.json")


def test_set_point_filter_controller():
    from tuning import DiscretePlant, IFTTuner
    from tuning.cases.manipulator import PIDSetPointFilter
    from tuning.criterion import criterion
    from tuning.ift import ift_gradient

    c = PIDSetPointFilter(0.4, 0.2, 0.05, dt=1.0, tf=2.0)
    nr, ny = c.numerators_q()
    np.testing.assert_allclose(nr, ny)                     # starts as the 1-DOF PID
    c2 = c.with_parameters([0.4, 0.2, 0.05, 1.0, -0.3])
    nr, ny = c2.numerators_q()
    assert nr.sum() == pytest.approx(ny.sum())             # N_r(1) = N_y(1): no steady-state error
    # The 2-DOF IFT estimate (3 experiments) equals central differences on a noise-free LTI loop.
    plant = DiscretePlant([0.3], [1.0, -0.8], dt=1.0)
    r = np.r_[np.zeros(5), np.ones(60)]
    td = ([0.3], [1.0, -0.7])
    from tuning.controllers import q_filter, q_from_z
    yd = q_filter(*q_from_z(*td), r)
    ctrl = c.with_parameters([0.4, 0.2, 0.05, 0.6, -0.2])
    e1 = plant.run(r, ctrl)
    exps = [e1, plant.run(r, ctrl, experiment="gradient"), plant.run(e1.y, ctrl, experiment="gradient")]
    est = ift_gradient(ctrl, exps, yd, free=[3, 4]).gradient
    fd = []
    for i in (3, 4):
        h = np.zeros(5)
        h[i] = 1e-6
        Jp = plant.run(r, ctrl.with_parameters(ctrl.parameters + h))
        Jm = plant.run(r, ctrl.with_parameters(ctrl.parameters - h))
        fd.append((criterion(Jp.y, Jp.u, yd) - criterion(Jm.y, Jm.u, yd)) / 2e-6)
    np.testing.assert_allclose(est, fd, rtol=1e-6)
    # And IFT on the set-point part reduces the tracking criterion.
    tuner = IFTTuner(plant, ctrl, r, reference_model=td, free=("r0", "r1"), model=plant).fit(4)
    assert tuner.criterion_ < 0.5 * tuner.initial_criterion_
