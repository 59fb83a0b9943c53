"""One device pipeline: the SampledDevice protocol, device plants, design -> device -> tune."""

from __future__ import annotations

import json

import casadi as ca
import numpy as np
import pytest

import ipmc_opt
from design.device import SampledDevice, StripDevice, device_step
from design.finger_joint import FingerJoint
from design.microgripper import Microgripper
from design.micromanipulator import ManipulatorAxes, ManipulatorDesign
from design.micropump import PumpDevice
from design.pipeline import DEVICES, default_design, device_from_design, read_design
from design.specs import load_spec
from design.stepper_motor import StepperMotor
from design.strip import StripActuator
from design.surgical_tool import SurgicalTool, Tissue
from ipmc_cli import main
from tuning.plants import IPMCPlant, device_plant, plant_functions


@pytest.fixture(scope="module")
def strip():
    return StripActuator(n_segments=6)


def _devices(strip):
    return {"stepper": StepperMotor(strip, n_strips=3), "finger": FingerJoint(strip),
            "pump": PumpDevice(strip, 3e-3, 100e-6, 1.5e6, 0.49), "gripper": Microgripper(strip, 400e-6, object_size=1e-4),
            "manipulator": ManipulatorAxes(strip, 7e-3, 1e-6, 16e-3), "surgical": SurgicalTool(strip)}


def test_every_device_implements_the_protocol(strip):
    devices = _devices(strip)
    assert set(devices) == set(DEVICES)
    for name, dev in devices.items():
        assert isinstance(dev, SampledDevice), name
        step = dev.step_function()
        assert step.name_in() == ["x", "u", "c", "p", "g", "dt"], name
        # n_states is read from the step, and the output names cover every row of y.
        assert dev.n_states == step.size1_in(0) and dev.n_states > strip.n_states - 1
        assert step.size1_out(1) == len(dev.outputs) == len(dev.output_units)
        assert dev.constants().size == step.size1_in(2)
        t = np.arange(40) * 5e-3
        u = np.full((t.size, dev.n_inputs), 1.0)
        res = dev.simulate(t, u if dev.n_inputs > 1 else u[:, 0])
        assert res is not None
        # The state outputs do not depend on the same-instant voltage (what a sampled loop may read).
        x = ca.SX.sym("x", dev.n_states)
        uu = ca.SX.sym("u", dev.n_inputs)
        _, y = step(x, uu, dev.constants(), dev.p_vector, dev.g_vector, 5e-3)
        for k in dev.state_outputs():
            assert not ca.depends_on(y[dev.output_index(k)], uu), (name, k)


def test_check_step_comes_from_the_natural_frequency(strip):
    f = FingerJoint(strip, inertia=1e-12)
    limit = f.substeps / f.natural_frequency
    f.check_step(0.9 * limit)
    with pytest.raises(ipmc_opt.InputError, match="dt <="):
        f.check_step(1.1 * limit)
    with pytest.raises(ipmc_opt.InputError, match="dt"):
        PumpDevice(strip, 3e-3, 100e-6, 1.5e6, 0.49).check_step(-1.0)


def test_graphs_are_cached_by_structure_not_by_object(strip):
    a = FingerJoint(strip, lever_arm=4e-3)
    b = FingerJoint(StripActuator(n_segments=6), lever_arm=9e-3)
    assert a.step_function() is b.step_function()
    assert device_step(FingerJoint, a.structure()) is a.step_function()
    pa = IPMCPlant(device=a, dt=0.02, output="angle")
    pb = IPMCPlant(device=b, dt=0.02, output="angle")
    assert pa.closed_loop_model().step is pb.closed_loop_model().step
    assert pa.closed_loop_model().key == pb.closed_loop_model().key
    # ... while the numbers (the lever arm) are data: the two plants differ.
    assert not np.allclose(pa.theta(), pb.theta())
    hits = plant_functions.cache_info().hits
    IPMCPlant(device=FingerJoint(strip, lever_arm=5e-3), dt=0.02, output="angle")
    assert plant_functions.cache_info().hits == hits + 1


def test_strip_device_is_the_model(strip):
    model = ipmc_opt.IPMCModel(n_segments=6)
    t = np.arange(60) * 0.01
    u = np.sin(3 * t)
    r = StripDevice(model).simulate(t, u)
    ref = model.simulate(t, u)
    np.testing.assert_allclose(r["displacement"], ref.displacement, rtol=1e-12, atol=1e-18)


def test_push_pull_pair_is_exact_because_the_strip_model_is_odd(strip):
    # ManipulatorAxes carries one strip state per pair: valid because the -V strip mirrors the +V one.
    model = ipmc_opt.IPMCModel(n_segments=6)
    t = np.arange(150) * 0.02
    u = 1.5 * np.sin(2 * np.pi * 0.5 * t) + 0.8 * (t > 1)
    a, b = model.simulate(t, u), model.simulate(t, -u)
    np.testing.assert_allclose(a.tip_y, -b.tip_y, rtol=0, atol=1e-15 * np.max(np.abs(a.tip_y)))
    # Axes are uncoupled in the actuation: V_2 does not move beta_1.
    dev = ManipulatorAxes(strip, 7e-3, 1e-6, 16e-3)
    one = dev.simulate(t, np.column_stack([u, np.zeros_like(u)]))
    two = dev.simulate(t, np.column_stack([u, -2 * u]))
    np.testing.assert_array_equal(one["beta_1"], two["beta_1"])
    x, y = dev.path_angles(two["tip_x"], two["tip_y"])
    np.testing.assert_allclose(x, two["beta_1"], atol=1e-12)
    np.testing.assert_allclose(y, two["beta_2"], atol=1e-12)


def test_stepper_reports_the_supply_current_magnitude(strip):
    motor = StepperMotor(strip, n_strips=2)
    t = np.arange(0, 1.5, 2e-3)
    res = motor.simulate(t, motor.voltage_sequence(t, 2.0, 1.5))
    I = res.strip_current
    assert I.shape == (t.size, 2)
    np.testing.assert_allclose(I.sum(axis=1), res.current, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(res.peak_strip_current, np.max(np.abs(I), axis=0))
    assert res.peak_supply_current == pytest.approx(np.max(np.abs(I).sum(axis=1)))
    assert res.peak_supply_current >= res.peak_strip_current.max() > 1e-3  # tens of mA
    # The signed sum cancels where the strips draw opposite currents; the magnitude does not.
    assert np.max(np.abs(res.current)) < res.peak_supply_current


def test_tissue_comes_from_the_spec_with_units():
    spec = load_spec("surgical")
    tis = Tissue.default()
    assert tis == Tissue(k_0=0.02, k_2=1000.0, cut_force=0.2e-3, cut_force_per_depth=0.1)
    assert tis.k_0 == spec["tissue"]["k_0"] and SurgicalTool(StripActuator(n_segments=6)).tissue == tis
    text = open(spec.sources[0], encoding="utf-8").read()
    assert "ILLUSTRATIVE" in text and '"0.2 mN"' in text


def test_shipped_designs_match_the_shipped_specs_and_rebuild_their_devices():
    for kind in DEVICES:
        d = default_design(kind)
        assert d["device"] == kind and d["feasible"] is True
        # Regenerate the designs (`ipmc design KIND --out design/spec_files/KIND.design.json`) when a spec changes.
        assert d["spec"]["values"] == load_spec(kind).to_dict(), kind
        for v in d["variables"].values():
            assert set(v) == {"value", "unit", "lower", "upper"} or "choices" in v
        dev = device_from_design(d, n_segments=6)
        assert isinstance(dev, SampledDevice)
    pump = device_from_design(default_design("pump"), "pump")
    v = default_design("pump")["variables"]
    assert pump.membrane_radius == v["membrane_radius"]["value"]
    assert pump.strip.geometry.length == v["strip_length"]["value"]
    with pytest.raises(ipmc_opt.InputError, match="needs a 'pump'"):
        device_from_design(default_design("manipulator"), "pump")


def test_device_plant_builds_model_and_rig(strip):
    axis = ManipulatorAxes.from_design(ManipulatorDesign(0.01, 0.008, 7e-3, 16e-3), n_segments=6).axis()
    model = device_plant(axis, 0.02, "beta")
    rig = device_plant(axis, 0.02, "beta", rig=True, noise_std=1e-4, random_state=3)
    assert type(model) is IPMCPlant and rig.device is axis and rig.nominal_plant().device is axis
    with pytest.raises(ipmc_opt.InputError, match="drive inputs"):
        device_plant(ManipulatorAxes(strip, 7e-3, 1e-6, 16e-3), 0.02, "beta_1")


def test_closed_loop_does_not_import_plants():
    # plants imports closed_loop; the reverse import (even a lazy one inside a function) would be a cycle.
    import ast
    import importlib.util

    path = importlib.util.find_spec("tuning.closed_loop").origin
    tree = ast.parse(open(path, encoding="utf-8").read())
    imported = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
    assert "plants" not in imported and "tuning.plants" not in imported


@pytest.mark.parametrize("argv, needle", [
    (["design", "stepper", "--strips", "4"], "step_angle"),
    (["design", "finger"], "range"),
    (["design", "gripper"], "strip_width"),
    (["design", "surgical"], "depth_at_force_max"),
])
def test_design_cli_for_the_evaluated_devices(tmp_path, capsys, argv, needle):
    out = tmp_path / "d.json"
    rc = main(argv + ["--out", str(out)])
    stdout, err = capsys.readouterr()
    assert rc == 0, err
    d = json.loads(out.read_text())
    assert d["device"] == argv[1] and d["feasible"] is True and needle in stdout
    assert all(set(v) >= {"value", "unit", "lower", "upper"} for v in d["variables"].values())
    if argv[1] == "stepper":
        assert d["variables"]["n_strips"]["value"] == 4
        assert d["requirements"]["step_angle"]["value"] == pytest.approx(2 * np.pi / (4 * 30))
        p = d["performance"]
        assert p["peak_supply_current"] >= max(p["peak_strip_current"]) > 0 and len(p["peak_strip_current"]) == 4
        assert "mA" in stdout
    assert isinstance(device_from_design(read_design(out)), SampledDevice)


def test_tune_with_a_design_of_the_wrong_device_exits_2(tmp_path, capsys):
    from design.pipeline import default_design_path

    out = tmp_path / "t.json"
    rc = main(["tune", "pump", "--design", str(default_design_path("manipulator")), "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2 and "for a 'manipulator'" in err and "ipmc design pump" in err
    assert not out.exists()
    rc = main(["tune", "position", "--design", str(default_design_path("finger")), "--out", str(out)])
    assert rc == 2 and "--design applies to" in capsys.readouterr().err
    rc = main(["tune", "surgical", "--design", str(default_design_path("finger")), "--out", str(out)])
    assert rc == 2 and "for a 'finger'" in capsys.readouterr().err


@pytest.mark.slow
def test_tuned_pump_is_the_designed_pump(tmp_path, capsys):
    spec = tmp_path / "small.toml"
    spec.write_text('[strip]\nsegments = 6\n\n[requirements]\nenvelope_diameter = "4 mm"\n')
    design, tuned = tmp_path / "design.json", tmp_path / "tune.json"
    assert main(["design", "pump", "--spec", str(spec), "--out", str(design), "--no-derivative-free"]) == 0
    assert main(["tune", "pump", "--design", str(design), "--out", str(tuned)]) == 0
    capsys.readouterr()
    d, t = json.loads(design.read_text()), json.loads(tuned.read_text())
    membrane = t["details"]["membrane"]
    assert membrane["radius_m"] == d["variables"]["membrane_radius"]["value"]
    assert membrane["thickness_m"] == d["variables"]["membrane_thickness"]["value"]
    assert t["details"]["strip"]["length_m"] == d["variables"]["strip_length"]["value"]
    assert t["details"]["strip"]["width_m"] == d["variables"]["strip_width"]["value"]
    # ... and it is not the shipped default pump (the 4 mm envelope binds).
    assert membrane["radius_m"] != default_design("pump")["variables"]["membrane_radius"]["value"]
    assert t["criterion"]["final"] < t["criterion"]["initial"]


def test_two_axis_manipulator_tracks_the_square_and_circle(tmp_path):
    from tuning.cases import plot_case, run_case

    res = run_case("manipulator2d", "ci", random_state=0)
    d = res.to_dict()
    path = d["details"]["path"]
    assert d["stability"]["closed_loop_stable_on_model"] and d["stability"]["applied_controllers_stable_on_model"]
    assert d["details"]["coupling"]["beta_1_change_from_V_2_rad"] == 0.0
    # One 2-DOF controller per axis, tuned on its own (differently perturbed) rig.
    assert {k.rsplit("_", 1)[1] for k in d["controller"]["final"]["parameters"]} == {"1", "2"}
    assert d["details"]["axes"][0]["controller"] != d["details"]["axes"][1]["controller"]
    assert path["tuned"]["path_error_rms_m"] < 0.5 * path["start"]["path_error_rms_m"]
    assert path["tuned"]["path_error_rms_m"] < 0.3 * path["half_size_m"]
    assert path["tuned"]["worst_axis"] in (1, 2)
    assert path["tuned"]["worst_axis_error_rms_rad"] == max(path["tuned"]["axis_error_rms_rad"])
    assert max(path["tuned"]["max_voltage_V"]) <= 3.0
    plot_case(res, tmp_path / "xy.png")
    assert (tmp_path / "xy.png").stat().st_size > 1000


def test_device_plant_closed_loop_sensitivities_match_finite_differences(strip):
    # The algorithmic IFT route on a device plant: exact dy/drho of the CasADi closed loop.
    from tuning import PI
    from tuning.closed_loop import closed_loop

    plant = device_plant(FingerJoint(strip, lever_arm=4e-3), 0.02, "angle")
    c = PI(1.0, 4.0, dt=0.02)
    r = np.r_[np.zeros(3), np.full(57, 0.2)]
    loop = closed_loop(plant, c, r.size)
    res = loop.simulate(c.parameters, r, sensitivities=True)
    h = 1e-6
    for i in range(2):
        up, dn = c.parameters.copy(), c.parameters.copy()
        up[i] += h
        dn[i] -= h
        fd = (loop.simulate(up, r).y - loop.simulate(dn, r).y) / (2 * h)
        np.testing.assert_allclose(res.dy[:, i], fd, rtol=1e-5, atol=1e-9 * np.max(np.abs(fd)))
    # ... and it is the same loop the plant runs sample by sample.
    e = IPMCPlant(device=plant.device, dt=0.02, output="angle", fast=False).run(r, c)
    np.testing.assert_allclose(res.y, e.y, rtol=1e-9, atol=1e-12)


def test_tune_manipulator_reads_lever_and_strip_from_the_design_file(tmp_path, capsys):
    d = default_design("manipulator")
    # Another feasible design: a longer lever arm and tool (as `ipmc design` would write them).
    d["sampled_device"]["mechanism"].update(lever_arm=9e-3, tool_length=20e-3)
    d["sampled_device"]["strip"].update(length=12e-3)
    path, out = tmp_path / "design.json", tmp_path / "tune.json"
    path.write_text(json.dumps(d))
    assert main(["tune", "manipulator", "--design", str(path), "--out", str(out)]) in (0, 1)
    capsys.readouterr()
    mech = json.loads(out.read_text())["details"]["mechanics"]
    assert mech["lever_arm_m"] == 9e-3 and mech["tool_length_m"] == 20e-3
    assert mech["strip"]["length_m"] == 12e-3 and mech["design"] == "--design file"


def test_unmet_requirement_of_an_evaluated_device_exits_1(tmp_path, capsys):
    spec = tmp_path / "stiff.toml"
    spec.write_text('[requirements]\nrange = "80 deg"\n')
    out = tmp_path / "d.json"
    assert main(["design", "finger", "--spec", str(spec), "--out", str(out)]) == 1
    stdout, err = capsys.readouterr()
    assert "requirements not met: range" in err and "NOT MET" in stdout
    assert json.loads(out.read_text())["feasible"] is False
    with pytest.raises(ipmc_opt.InputError, match="not feasible"):
        read_design(out)
    assert main(["design", "finger", "--strips", "3", "--out", str(tmp_path / "other.json")]) == 2
    assert "stepper motor only" in capsys.readouterr().err
