"""The tuning procedure's search space maps onto the calibration and back."""

import math

import pytest

from bench import tune
from ecu import calibration


def test_fuzzy_ps_and_ratio_become_geometric_peaks():
    out = tune.overrides({"sbcklf@k1": 20.0, "sbcklf@k1/ratio": 9.0, "klf.accel_psd": 100.0})
    assert out["sbcklf.fuzzy_k1_peaks"] == "20,60,180"            # PS, sqrt(PS PB), PB by hand
    assert out["klf.accel_psd"] == "100"
    pct = tune.overrides({"fuzzy-pid-ff@kp_pct/ratio": 4.0})
    assert pct["fuzzy-pid-ff.fuzzy_kp_pct"] == "50,100,200"


@pytest.mark.parametrize("controller", list(tune.SPACES))
def test_current_values_invert_overrides(controller):
    space = tune.SPACES[controller]
    point = {k: math.sqrt(lo * hi) for k, lo, hi in space}      # the middle of every range (log)
    cal = calibration.load(overrides=tune.overrides(point))
    back = tune.current_values(controller, cal)
    for k in point:
        assert back[k] == pytest.approx(point[k], rel=1e-5), k


def test_every_space_key_names_a_calibration_value():
    cal = calibration.load()
    for controller in tune.SPACES:
        tune.current_values(controller, cal)                     # raises KeyError on a stale key


def test_an_invalid_point_scores_the_penalty():
    # PS below Remark 4's floor of 20: the fuzzy config refuses it, the objective penalises it
    assert tune.objective("stbc", {"stbc@k1": 5.0, "stbc@k1/ratio": 2.0}) == 1e3
