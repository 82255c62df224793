"""Level 2/3 monitoring over the bus: the issue's repro and each ``ecu --inject`` fault, the ECU
and the plant as two OS processes (bench.runner: a fresh udp_multicast group, hop_limit 0,
lockstep), scored from the recorded log alone (bench.logs.read_log: the state of every step,
the true angle, the target).

The oracle of "out of the band" is written out here from the README's definition with the
Table 1 numbers (tests/test_monitoring.py derives the same figures by hand): the reference
valve r_s (first-order lag, 90 % in 0.1 s, at most 418.7 deg/s at 12 V, seen through the
mechanical time constant 1 / alpha = 10.25 ms) starting from the true angle, band = 5 deg +
abs(target - r_s), judged on the TRUE angle (the ECU only sees the noisy TPS). For every run: the ECU leaves Normal within 100 ms of the valve first being out of the
band while Normal, the valve is out of the band for at most 0.5 s in total while Normal, and
the right DTC is stored (the ``ecu`` process's last line lists the stored DTCs)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bench import runner
from bench.logs import read_log

pytestmark = pytest.mark.slow

NORMAL, DEGRADED, LIMP_HOME = 1, 2, 3
SLEW_DEG_PER_STEP = 0.41866959615361593      # tests/test_monitoring.py: 0.5 (b 0.95 12 V - load) / alpha
A_TAU = 1.0 - math.exp(-1e-3 * math.log(10.0) / 0.1)
A_MECH = 1.0 - math.exp(-1e-3 * 97.559)     # the mechanical corner: alpha of Table 1, 97.559 1/s


def out_of_band(true_deg: np.ndarray, target_deg: np.ndarray, state: np.ndarray) -> np.ndarray:
    lag = rs = true_deg[0]
    out = np.zeros(len(true_deg), dtype=bool)
    for k in range(len(true_deg)):
        if state[k] not in (NORMAL, DEGRADED):
            lag = rs = true_deg[k]            # the motor is off: the reference valve restarts with it
            continue
        lag += max(-SLEW_DEG_PER_STEP, min(SLEW_DEG_PER_STEP, (target_deg[k] - lag) * A_TAU))
        rs += (lag - rs) * A_MECH
        out[k] = abs(true_deg[k] - target_deg[k]) > 5.0 + abs(target_deg[k] - rs)
    return out


def run_and_judge(tmp_path, dtcs: set[str], leaves_to: int, **spec) -> tuple[np.ndarray, np.ndarray, int | None]:
    result = runner.run(runner.RunSpec(**spec), tmp_path)
    log = read_log(result.log)
    state = log.state.astype(int)
    assert len(log) == int(round(spec["duration_s"] * 1000)) and np.isfinite(log.true_deg).all()
    out = out_of_band(log.true_deg, log.target_deg, state)
    normal = state == NORMAL
    bad = np.nonzero(out & normal)[0]
    left = np.nonzero(~normal & (np.arange(len(state)) > 0))[0]
    k_left = int(left[0]) if len(left) else None
    assert k_left is not None, "the ECU never left Normal"
    assert state[k_left] == leaves_to, (k_left, state[k_left])
    if len(bad):
        assert k_left - bad[0] <= 100, (int(bad[0]), k_left)        # within 100 ms of the first
    assert len(bad) <= 500                                            # <= 0.5 s in total
    stored = result.ecu_report.partition("DTCs:")[2]
    assert all(code in stored for code in dtcs), result.ecu_report
    return out, state, (int(bad[0]) if len(bad) else None)


#: sbcklf-ma's calibration before its disturbance observer (the issue's repro was found with
#: it; the observer's gains and grid keep the model-free filter on the valve)
BEFORE_OBSERVER = ["klf-ma.disturbance_psd=0", "klf-ma.N=16", "klf-ma.cell_width_deg=0.1", "klf-ma.accel_psd=1.0002",
                   "sbcklf-ma.disturbance_compensation=false", "sbcklf-ma.friction_band_rad_s=0.10217",
                   "sbcklf-ma.fuzzy_e1_range_deg=1.9204", "sbcklf-ma.fuzzy_de1_range_deg_s=119.92",
                   "sbcklf-ma.fuzzy_k1_peaks=22.531,59.896,159.23", "sbcklf-ma.fuzzy_k2_peaks=68.985,162.25,381.6"]


def test_the_repro_a_model_free_filter_with_the_model_aided_gains(tmp_path):
    # the repro: the KLF of sbcklf-ma without its model input loses the valve; the loop
    # oscillates around the 10 deg target with a growing amplitude from about 0.1 s
    out, state, first_out = run_and_judge(tmp_path, {"P2119"}, LIMP_HOME, controller="sbcklf-ma", scenario="test1",
                                          duration_s=1.0, ecu_set=["klf-ma.model_input=false", *BEFORE_OBSERVER])
    assert first_out is not None and first_out < 250                # the valve really wandered off
    assert (state[400:] == LIMP_HOME).all()                         # latched: the spring holds the valve


def test_estimator_drift_reinitialises_then_degrades(tmp_path):
    out, state, first_out = run_and_judge(tmp_path, {"P1630", "P1631"}, DEGRADED, controller="sbcklf",
                                          scenario="step", duration_s=1.5, injects=["estimator-drift=20@0.6"])
    k = int(np.argmax(state == DEGRADED))
    assert 0.6 + 2 * 0.15 < k * 1e-3 < 0.6 + 2 * 0.25              # two violations of ~180 ms each
    assert first_out is None                                         # re-initialised before the band


def test_inverted_gains_open_the_bridge(tmp_path):
    out, state, first_out = run_and_judge(tmp_path, {"P2119"}, LIMP_HOME, controller="pid", scenario="step",
                                          duration_s=1.0, injects=["gain-scale=-1@0.6"])
    assert first_out is not None and 600 <= first_out


def test_step_overrun_is_a_level_3_fault(tmp_path):
    out, state, first_out = run_and_judge(tmp_path, {"P0606"}, LIMP_HOME, controller="pid", scenario="step",
                                          duration_s=1.0, injects=["step-overrun=2@0.6:0.65"])
    assert int(np.argmax(state == LIMP_HOME)) == 603                 # 600, 601, 602 over budget


def test_an_intermittent_track_is_p2135_and_degraded_on_the_other(tmp_path):
    # track 2 20 deg too far open in 9 frames of 10 from 0.8 s (plant --fault tps2-intermittent):
    # the frame that agrees reset P2135's count, and the ECU stayed Normal, no DTC, the valve
    # 8.9 deg short of the 50 deg target (679 steps out of band to the end of the run); the mean
    # of TPS1 - TPS2 now fails the test in every frame from 0.801 s, P2135 at the 10th
    out, state, first_out = run_and_judge(tmp_path, {"P2135"}, DEGRADED, controller="sbcklf", scenario="step",
                                          duration_s=1.5, faults=["tps2-intermittent=20@0.8"])
    assert first_out is None
    assert int(np.argmax(state == DEGRADED)) == 810
