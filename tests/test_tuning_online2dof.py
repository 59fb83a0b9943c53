"""Online 2-DOF IFT on both axes of the drying manipulator against frozen offline gains (issue 15, item 2)."""

import warnings

import numpy as np
import pytest


@pytest.mark.slow
def test_online_2dof_beats_frozen_gains_on_both_axes_of_a_drying_manipulator(tmp_path):
    from tuning.cases.online2dof import manipulator_online, plot_traces

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        res = manipulator_online(seed=0, updates=6)
    assert len(res["axes"]) == 2
    for a in res["axes"]:
        on, fr = np.asarray(a["trace_online"]), np.asarray(a["trace_frozen"])
        # Normal laps: the warm-up, A and C of each of the 6 updates, the final lap.
        assert on.size == fr.size == len(a["time_s"]) == 1 + 2 * 6 + 1
        # Same gains, same strip, same noise before the first update: the traces start equal.
        assert on[0] == pytest.approx(fr[0], rel=1e-12)
        # The strip dries (alpha_0, c_A -40 %): the frozen loop degrades, the online one less.
        assert fr[-1] > 2 * fr[0]
        assert a["ratio_end_frozen_over_online"] > 1.3
        # Both parts were retuned (feedback and set point).
        assert a["gains_end_online"]["kp"] != a["gains_frozen"]["kp"]
        assert a["online_status"] != "stalled"
    assert res["tip_error_ratio_frozen_over_online"] > 1.3
    fig = tmp_path / "online.png"
    plot_traces(res, fig)
    assert fig.stat().st_size > 1000


@pytest.mark.slow
def test_online_2dof_beats_frozen_gains_on_the_drying_gripper_inside_the_band(tmp_path):
    from tuning.cases.online2dof import gripper_online, plot_traces

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        res = gripper_online(seed=0, updates=6)
    on, fr = np.asarray(res["trace_online"]), np.asarray(res["trace_frozen"])
    assert on.size == fr.size == 14 and on[0] == pytest.approx(fr[0], rel=1e-12)
    assert fr[-1] > 1.5 * fr[1]                       # the frozen loop degrades as the strip dries
    assert res["ratio_end_frozen_over_online"] > 2.0  # measured 4.7 (seed 0)
    # The hard limit holds on every frozen lap and for the final online gains.
    assert res["band_respected"] and max(res["peak_force_frozen_N"]) <= res["band_upper_N"]
    assert res["online_status"] != "stalled"
    plot_traces(res, tmp_path / "g.png")
    assert (tmp_path / "g.png").stat().st_size > 1000
