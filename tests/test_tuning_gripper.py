"""Case `gripper`: grip-force control of the designed microgripper (issue 15, item 1)."""

import json
import warnings

import numpy as np
import pytest

from ipmc_opt import InputError


@pytest.fixture(scope="module")
def result():
    from tuning.cases import run_case

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        return run_case("gripper", "ci", random_state=0)


def test_gripper_case_holds_the_band_and_compares_with_the_1dof_pid(result):
    from design.pipeline import default_design
    from design.specs import load_spec

    d = result.to_dict()
    det = d["details"]
    assert d["status"] != "stalled" and result.stable
    # The objects come from the spec's [objects] table (with units), each with its own hold voltage.
    spec = load_spec("gripper")["objects"]
    assert [o["size_m"] for o in det["objects"]] == pytest.approx(spec["size"])
    assert [o["stiffness_N_per_m"] for o in det["objects"]] == pytest.approx(spec["stiffness"])
    assert len({round(o["hold_voltage_V"], 6) for o in det["objects"]}) == len(spec["size"])
    assert det["mechanics"]["gap_m"] == default_design("gripper")["sampled_device"]["mechanism"]["gap"]
    assert 0 < det["mechanics"]["force_sensor"]["force_noise_N"] < 0.1e-6
    # Hard limit: no tuned controller exceeds the band's upper edge on any object and record.
    f_min, f_max = det["band_N"]
    assert (f_min, f_max) == pytest.approx((2e-6, 10e-6))
    assert det["band_respected"] is True
    for o in det["objects"]:
        for label in ("2-DOF tuned", "1-DOF tuned"):
            c = o["controllers"][label]
            assert c["band_respected"] and c["peak_force_N"] <= f_max and c["lowest_force_N"] >= f_min
    cmp_ = d["comparison"]
    assert set(cmp_) >= {"tuned", "alternative", "start"}
    # SP: the 2-DOF PID is better (x2.6 measured); combined: better than the 1-DOF PID, which beats the start.
    assert cmp_["tuned"]["J_SP"] < 0.7 * cmp_["alternative"]["J_SP"]
    assert cmp_["tuned"]["J_combined"] < cmp_["alternative"]["J_combined"] < cmp_["start"]["J_combined"]
    # DR: the 2-DOF PID's DR stage (Ms, integral time held at Ti_min) beats the 1-DOF PID too (x1.6 measured).
    assert cmp_["tuned"]["J_DR"] < cmp_["alternative"]["J_DR"] < cmp_["start"]["J_DR"]
    stages = det["stages"]
    assert stages["disturbance_rejection"]["criterion_final"] < stages["disturbance_rejection"]["criterion_initial"]
    assert stages["set_point"]["criterion_final"] < stages["set_point"]["criterion_initial"]
    p = d["controller"]["final"]["parameters"]
    assert p["kp"] / p["ki"] >= det["dr_integral_time_min_s"] * (1 - 1e-9)
    assert 0.0 < p["b"] < 3.0 and -2.0 < p["c"] < 3.0


def test_band_limit_rejects_a_controller_whose_step_overshoots_on_the_model():
    from tuning.cases.gripper import HOLD, STEP, BandLimit, loop_constants, make_rig, objects_of, records
    from design.pipeline import default_design
    from tuning.controllers import PID2DOF

    obj = objects_of(default_design("gripper"))[1]
    model = make_rig(obj, 0, 6, nominal=True)
    assert model.noise_std == 0.0
    e = model.run(np.zeros(20), PID2DOF(0.0, 0.0, 0.0, dt=model.dt))
    assert np.max(np.abs(e.y)) < 1e-3 * HOLD   # the rig starts with the object held at the hold force
    start, _, _, _ = loop_constants(model)
    r_sp = records(4.0)[0]
    calm = PID2DOF(*start, b=1.0, c=0.0, dt=model.dt, tf=0.1)
    lim = BandLimit(model, 2.0, r_sp, 1.1 * STEP)
    peak = lim.peak(calm)
    assert 0.5 * STEP < peak < 1.1 * STEP and lim.is_closed_loop_stable(calm)
    kick = calm.with_parameters(list(calm.parameters[:3]) + [3.0, 3.0])   # a set-point kick that overshoots
    assert lim.peak(kick) > 1.1 * STEP and not lim.is_closed_loop_stable(kick)


def test_objects_must_be_parallel_lists():
    from tuning.cases.gripper import objects_of

    with pytest.raises(InputError, match="same"):
        objects_of({"spec": {"values": {"objects": {"size": [4e-5, 6e-5], "stiffness": [1.0]}}}})


def test_ipmc_tune_gripper_writes_the_comparison(tmp_path, capsys):
    from ipmc_cli import main

    out = tmp_path / "g.json"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        code = main(["tune", "gripper", "--out", str(out)])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    d = json.loads(out.read_text())
    assert d["details"]["band_respected"] is True and "alternative" in d["comparison"]
    assert "alternative / tuned" in captured.out and "peak_force_uN" in captured.out
    assert "safe band 2 .. 10 uN" in captured.out and "respected" in captured.out
