"""The metrics on synthetic signals with known answers."""

import math

import numpy as np
import pytest

from bench import metrics
from bench.logs import RunLog


def run_of(t, target, true, raw=None):
    n = len(t)
    nan = np.full(n, np.nan)
    return RunLog(t, true, target, true, raw if raw is not None else nan, nan, nan, nan, nan, nan)


def test_max_and_rms_by_hand():
    eps = np.array([1.0, -2.0, 2.0, 0.0])
    assert metrics.max_error(eps) == 2.0
    assert metrics.rms_error(eps) == pytest.approx(math.sqrt(9.0 / 4.0))


def test_scoring_starts_when_the_target_first_moves():
    t = np.arange(0, 3, 1e-3)
    target = np.where(t < 1.2, 20.0, 30.0) + 0.05 * np.sin(50 * t)     # pedal noise stays below 0.5
    assert metrics.scoring_start(t, target) == pytest.approx(1.2, abs=1e-9)


def test_steady_mask_after_a_step_and_a_ramp():
    t = np.arange(0, 4, 1e-3)
    target = np.interp(t, [0, 1.0, 1.5, 4.0], [10, 10, 30, 30])
    steady = metrics.steady_mask(t, target)
    # flat from t=0 but the trailing window needs 0.3 s of history
    assert not steady[t < 0.3].any() and steady[(t > 0.31) & (t < 1.0)].all()
    # ramp 1.0-1.5 s (40 deg/s: its first 6 ms stay within the 0.25 deg tolerance), then
    # 0.3 s of settling: transient until 1.8 s
    assert not steady[(t > 1.01) & (t < 1.79)].any()
    assert steady[t > 1.81].all()


def test_sseb_and_teb_pick_the_right_samples():
    t = np.arange(0, 4, 1e-3)
    target = np.interp(t, [0, 1.0, 1.5, 4.0], [10, 10, 30, 30])
    eps = np.zeros_like(t)
    eps[(t > 1.2) & (t < 1.3)] = -1.7      # during the ramp: transient
    eps[(t > 3.0) & (t < 3.01)] = 0.9      # on the flat: steady
    steady = metrics.steady_mask(t, target)
    assert metrics.sseb(eps, steady) == pytest.approx(0.9)
    assert metrics.teb(eps, steady) == pytest.approx(1.7)


def test_sine_parts_find_medium_and_high_frequency():
    t = np.arange(1.0, 21.0, 1e-3)
    target = np.where(t < 11, 40 + 20 * np.sin(2 * np.pi * 1.0 * (t - 1)), 40 + 20 * np.sin(2 * np.pi * 3.0 * (t - 11)))
    parts = metrics.sine_parts(t, target)
    assert len(parts) == 2
    assert parts[0].frequency_hz == pytest.approx(1.0, rel=0.02)
    assert parts[1].frequency_hz == pytest.approx(3.0, rel=0.02)
    assert parts[0].end_s <= 11.2 and parts[1].start_s >= 10.9


def test_response_time_is_the_lag_at_90_percent():
    dt = 1e-3
    t = np.arange(0, 6, dt)
    target = np.interp(t, [0, 1, 1.4, 3, 3.4, 6], [10, 10, 50, 50, 10, 10])
    true = np.interp(t - 0.020, t, target)          # the valve follows 20 ms late
    edges = metrics.rising_edges(t, target, true)
    assert len(edges) == 1                          # the falling edge is not a rising edge
    e = edges[0]
    assert (e.low_deg, e.high_deg) == pytest.approx((10.0, 50.0))
    assert e.target_cross_s == pytest.approx(1.0 + 0.9 * 0.4, abs=dt)
    assert e.response_s == pytest.approx(0.020, abs=1.5 * dt)
    assert metrics.response_time(edges) == pytest.approx(0.020, abs=1.5 * dt)


def test_score_of_a_whole_run():
    dt = 1e-3
    t = np.arange(0, 5, dt)
    target = np.interp(t, [0, 1, 1.4, 5], [10, 10, 40, 40])
    true = target + np.where((t > 3) & (t < 3.5), 0.4, 0.0)
    true[(t > 1.1) & (t < 1.11)] -= 1.2
    s = metrics.score(run_of(t, target, true, raw=true + 1.0))
    assert s.start_s == pytest.approx(1.0 + 0.5 / 30 * 0.4, abs=2 * dt)
    assert s.max_deg == pytest.approx(1.2)
    assert s.sseb_deg == pytest.approx(0.4)
    assert s.teb_deg == pytest.approx(1.2)
    assert s.raw_rms_deg == pytest.approx(1.0)
    assert s.teb_parts == {}
