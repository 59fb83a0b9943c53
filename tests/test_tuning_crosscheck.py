"""The cross-check report: keys, the exact LTI identity, a measured IPMC difference, experiment counts."""

import json

import pytest

from ipmc_opt import InputError
from tuning.crosscheck import rel_diff, run_crosscheck


@pytest.mark.slow
def test_crosscheck_ci_report():
    d = run_crosscheck("ci", random_state=0)
    json.dumps(d)  # JSON-ready
    assert d["lti_noise_free"]["max_rel_diff_ift_vs_ad"] < 1e-10
    assert d["lti_noise_free"]["max_rel_diff_ad_vs_fd"] < 1e-6
    noise = d["lti_noise"]
    assert noise["max_abs_z"] < 4.5 and noise["runs"] >= 100
    ipmc = d["ipmc_model"]
    assert ipmc["max_rel_diff_ad_vs_fd"] < 1e-5  # AD is exact for the model
    assert 0.0 < ipmc["max_rel_diff_ift_vs_ad"] < 0.2  # IFT is an approximation on the nonlinear strip
    exps = d["experiments_to_target"]
    assert exps["classical"] is not None and exps["algorithmic"] is not None
    assert exps["algorithmic"] * 3 <= exps["classical"]
    assert exps["algorithmic_final_criterion"] <= exps["target_criterion"]


def test_crosscheck_bad_input_and_rel_diff():
    with pytest.raises(InputError, match="size"):
        run_crosscheck("huge")
    assert rel_diff([1.0, 2.0], [1.0, 2.0]) == 0.0
    assert rel_diff([1.1, 2.0], [1.0, 2.0]) == pytest.approx(0.05)
