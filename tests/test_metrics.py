"""The metrics on synthetic signals with known answers."""

import math

import numpy as np
import pytest

from bench import metrics
from bench.logs import RunLog


def run_of(t, target, true, raw=None):
    n = len(t)
    nan = np.full(n, np.nan)
    return RunLog(t, true, target, true, raw if raw is not None else nan, nan, nan, nan, nan)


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


def test_sine_parts_tile_the_span_and_split_at_the_frequency_switch():
    """Test 2's shape by hand: 1 Hz from t = 1 s, 3 Hz from exactly 11 s (a mid-level crossing).
    The parts meet within a sample of 11 s and cover every sample from the first to the last:
    before, a part ended at the sample that left the hysteresis band, 16 ms after the switch
    at 1 Hz (a 3 Hz sample was counted at 1 Hz), and the span before the first and after the
    last crossing was in no part."""
    dt = 1e-3
    t = np.round(np.arange(1.0, 21.0 + dt / 2, dt), 9)
    target = np.where(t < 11, 40 + 20 * np.sin(2 * np.pi * 1.0 * (t - 1)), 40 + 20 * np.sin(2 * np.pi * 3.0 * (t - 11)))
    parts = metrics.sine_parts(t, target)
    assert [p.frequency_hz for p in parts] == [pytest.approx(1.0, rel=0.01), pytest.approx(3.0, rel=0.01)]
    assert parts[0].start_s == t[0] and parts[1].end_s == t[-1]
    assert parts[0].end_s == parts[1].start_s == pytest.approx(11.0, abs=1.5 * dt)
    # errors placed by hand: 0.7 deg at 11.004 s (3 Hz motion), 0.9 at 20.99 s (after the last
    # crossing at 20.833 s), 0.5 at 1.1 s (before the first at 1.5 s)
    true = target.copy()
    for at, e in ((11.004, 0.7), (20.99, 0.9), (1.1, 0.5)):
        true[np.argmin(np.abs(t - at))] += e
    tr = metrics.tracking(t, true, target, start_s=t[0])
    assert tr.teb_parts == {"1 Hz": pytest.approx(0.5), "3 Hz": pytest.approx(0.9)}
    assert max(tr.teb_parts.values()) == pytest.approx(tr.max_deg)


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


# --- the driver's demand, the target's lag, the paper's response and the closing move --------

from bench import logs  # noqa: E402


def test_demand_from_app1_volts_by_hand():
    # APP1: 0.5 V released .. 4.5 V fully pressed (etc.dbc), x 90 deg, clamped to 2..88 deg
    v = np.array([0.5, 0.6, 2.5, 4.4, 4.5])
    np.testing.assert_allclose(logs.demand_deg(v), [2.0, 2.25, 45.0, 87.75, 88.0], rtol=0, atol=1e-12)


def test_demand_limits_are_the_default_calibrations_target_limits():
    from ecu import calibration

    sensing = calibration.load()["sensing"]
    assert (logs.DEMAND_MIN_DEG, logs.DEMAND_MAX_DEG) == (sensing["target_min_deg"], sensing["target_max_deg"])


@pytest.mark.parametrize("period", [10, 2])
def test_demand_is_interpolated_between_the_steps_the_samples_were_sent_in(period):
    k = np.arange(5, 200, period)                        # the first sample at step 5
    angle = 10.0 + 0.3 * k                                # a ramp of 0.3 deg per step
    v = 0.5 + 4.0 * angle / 90.0
    d = logs.demand_on_steps(k, v, np.arange(200))
    assert np.isnan(d[:5]).all()
    np.testing.assert_allclose(d[5:k[-1] + 1], 10.0 + 0.3 * np.arange(5, k[-1] + 1), atol=1e-9)
    assert (d[k[-1]:] == d[k[-1]]).all()                  # held after the last sample


def test_demand_is_unknown_inside_a_gap_of_lost_pedal_frames_never_interpolated():
    # samples every 2 steps from 0 to 40, those of steps 12..20 lost (5 frames): the pedal went
    # 10 -> 20 deg at step 14 (a step), which a straight line from 10 (step 10) to 20 (step 22)
    # would turn into a ramp; by hand: NaN at steps 11..21, the samples' values elsewhere
    k = np.array([s for s in range(0, 41, 2) if not 12 <= s <= 20])
    angle = np.where(k < 14, 10.0, 20.0)
    v = 0.5 + 4.0 * angle / 90.0
    d = logs.demand_on_steps(k, v, np.arange(45))
    assert np.isnan(d[11:22]).all() and np.isfinite(d[:11]).all() and np.isfinite(d[22:43]).all()
    np.testing.assert_allclose(d[:11], 10.0, atol=1e-9)
    np.testing.assert_allclose(d[22:43], 20.0, atol=1e-9)
    assert np.isnan(d[43:]).all()                        # more than one period after the last sample
    assert logs.pedal_gaps(k, 44) == [(11, 11, 5), (43, 2, 2)]
    assert logs.pedal_gaps(k, 42) == [(11, 11, 5)]       # the last sample held for one period


def test_lag_estimator_keeps_its_time_axis_across_unknown_samples():
    # the lead (the demand) unknown over two 0.2 s stretches (lost pedal frames): the delay of
    # the lagging signal is still the one imposed (left out, the samples after a gap slid by
    # its length and the estimate fell to 0 ms)
    t = np.arange(0, 8, 1e-3)
    lead = (np.interp(t, [0, 1, 1.4, 3, 3.4, 4], [10, 10, 50, 50, 10, 10])
            + np.where(t > 4, 15 * np.sin(2 * np.pi * 1.3 * (t - 4)), 0.0))
    rng = np.random.default_rng(5)
    lagging = np.interp(t - 7.3e-3, t, lead) + 0.01 * rng.standard_normal(t.size)
    lead[((t > 1.3) & (t < 1.5)) | ((t > 5.0) & (t < 5.2))] = np.nan
    assert metrics.reference_lag_s(t, lead, lagging) * 1e3 == pytest.approx(7.3, abs=0.15)


@pytest.mark.parametrize("delay_ms", [7.3, -4.6, 19.0])
def test_lag_estimator_recovers_a_known_delay(delay_ms):
    t = np.arange(0, 8, 1e-3)
    lead = (np.interp(t, [0, 1, 1.4, 3, 3.4, 4], [10, 10, 50, 50, 10, 10])
            + np.where(t > 4, 15 * np.sin(2 * np.pi * 1.3 * (t - 4)), 0.0))
    rng = np.random.default_rng(5)
    lagging = np.interp(t - delay_ms * 1e-3, t, lead) + 0.01 * rng.standard_normal(t.size)
    assert metrics.reference_lag_s(t, lead, lagging) * 1e3 == pytest.approx(delay_ms, abs=0.15)


def test_rise_start_is_the_foot_of_a_ramp_and_of_a_step():
    t = np.arange(0, 2, 1e-3)
    ramp = np.interp(t, [0, 1.0, 1.4, 2], [10, 10, 50, 50])
    steady = metrics.steady_mask(t, ramp)
    e, = metrics.rising_edges(t, ramp, ramp, steady)
    assert e.start_s == pytest.approx(1.0, abs=1e-9)
    step = np.where(t < 0.7, 20.0, 50.0)
    e, = metrics.rising_edges(t, step, step, metrics.steady_mask(t, step))
    assert e.start_s == pytest.approx(0.699, abs=1e-9)    # the last sample at the low level


def test_response_from_the_start_of_the_demand_and_the_lag_at_90_percent():
    dt = 1e-3
    t = np.arange(0, 3, dt)
    demand = np.interp(t, [0, 1.0, 1.1, 3], [10, 10, 50, 50])
    true = np.interp(t - 0.020, t, demand)               # the valve 20 ms behind the demand
    tr = metrics.tracking(t, true, demand)
    e, = tr.edges
    assert e.rise_s == pytest.approx(0.9 * 0.1 + 0.020, abs=dt)   # from the demand's start
    assert e.response_s == pytest.approx(0.020, abs=dt)           # lag at 90 %
    assert tr.rise_s == pytest.approx(0.110, abs=dt)


def test_closing_move_settling_time_of_a_first_order_valve():
    dt = 1e-3
    t = np.arange(0, 1.5, dt)
    demand = np.where(t < 0.8, 88.0, 2.0)
    tau = 0.03                                           # within 2 % after tau ln 50 = 117.4 ms
    true = np.where(t < 0.8, 88.0, 2.0 + 86.0 * np.exp(-(t - 0.8) / tau))
    fall, = metrics.tracking(t, true, demand).falls
    assert fall.start_s == pytest.approx(0.799, abs=1e-9)
    assert fall.settle_s == pytest.approx(0.001 + tau * math.log(50.0), abs=1.5 * dt)
    # a valve that never gets there has no settling time
    fall, = metrics.tracking(t, np.where(t < 0.8, 88.0, 10.0), demand).falls
    assert math.isnan(fall.settle_s)


def test_score_has_both_references_labelled():
    dt = 1e-3
    t = np.arange(0, 4, dt)
    demand = np.interp(t, [0, 1, 1.4, 4], [10, 10, 40, 40])
    target = np.interp(t - 0.019, t, demand)             # the target 19 ms late
    run = logs.RunLog(t, target.copy(), target, target, np.full_like(t, np.nan), *(np.full_like(t, np.nan),) * 4,
                      demand_deg=demand)
    s = metrics.score(run)
    assert s.max_deg == pytest.approx(0.0) and s.rms_deg == pytest.approx(0.0)
    assert s.demand.max_deg == pytest.approx(75.0 * 0.019, rel=0.02)   # 75 deg/s x 19 ms
    assert s.target_lag_s == pytest.approx(0.019, abs=2e-4)


def test_a_rise_the_valve_never_reaches_has_no_crossing_from_a_later_edge():
    # by hand: the target rises 10 -> 30 deg at 0.5 s, falls back at 1.5 s and rises to 50 deg at
    # 2.0 s; the valve stays at 10 deg until 2.2 s, then jumps to 50 deg. On the first edge it
    # never reaches 28 deg while the target is at 30: no crossing (NaN), not the second edge's
    # 2.2 s (a lag of 1.7 s); the second edge's lag is 0.2 s.
    dt = 1e-3
    t = np.arange(0, 3, dt)
    target = np.where(t < 0.5, 10.0, np.where(t < 1.5, 30.0, np.where(t < 2.0, 10.0, 50.0)))
    true = np.where(t < 2.2 - dt / 2, 10.0, 50.0)
    edges = metrics.rising_edges(t, target, true)
    assert [(e.low_deg, e.high_deg) for e in edges] == [(10.0, 30.0), (10.0, 50.0)]
    assert math.isnan(edges[0].true_cross_s) and math.isnan(edges[0].response_s)
    assert edges[1].response_s == pytest.approx(0.2, abs=1e-9)


def test_settling_of_a_fall_is_judged_until_the_reference_moves_again():
    # by hand: the demand falls 50 -> 10 deg at 1.0 s (a step; its foot is the sample before,
    # 0.999 s), holds 10 deg until 2.0 s, then rises again. The valve decays with tau = 0.2 s and
    # enters the 2 % band (0.8 deg of the 40 deg travel) at 1.0 + 0.2 ln 50 = 1.782 s, while the
    # demand is still at 10 deg: it settled 0.783 s after the fall began. The band is left only
    # when the valve follows the next rise (after 2.0 s).
    dt = 1e-3
    t = np.arange(0, 3, dt)
    demand = np.where(t < 1.0 - dt / 2, 50.0, np.where(t < 2.0 - dt / 2, 10.0, 50.0))
    tau = 0.2
    true = np.where(t < 1.0 - dt / 2, 50.0, 10.0 + 40.0 * np.exp(-(t - 1.0) / tau))
    true = np.where(t < 2.0 - dt / 2, true, 50.0)
    fall, = metrics.tracking(t, true, demand).falls
    assert fall.start_s == pytest.approx(0.999, abs=1e-9)
    assert fall.settle_s == pytest.approx(0.001 + tau * math.log(50.0), abs=1.5 * dt)


def test_a_rise_the_valve_never_reaches_counts_in_the_median_as_never():
    # by hand: three rises of the target, 10 -> 30 at 0.5 s, 10 -> 50 at 2.0 s, 10 -> 40 at
    # 3.5 s, each held 1 s and followed by 0.5 s at 10 deg. The valve misses the first (it stays
    # at 10 deg), follows the second 0.2 s late and the third 0.1 s late. Lags: never, 0.2, 0.1;
    # their median is 0.2 s (the missed rise is the slowest), not 0.15 s, the median of the two
    # it reached: a run is not scored better for missing an edge.
    dt = 1e-3
    t = np.arange(0, 5, dt)
    h = dt / 2
    target = np.full_like(t, 10.0)
    true = np.full_like(t, 10.0)
    for start, high, lag in ((0.5, 30.0, None), (2.0, 50.0, 0.2), (3.5, 40.0, 0.1)):
        target[(t >= start - h) & (t < start + 1.0 - h)] = high
        if lag is not None:
            true[(t >= start + lag - h) & (t < start + 1.0 - h)] = high
    for track in (metrics.tracking(t, true, target), metrics.tracking(t, true, target, 0.0)):
        assert len(track.edges) == 3
        assert track.response_s == pytest.approx(0.2, abs=1e-9)
        assert track.rise_s == pytest.approx(0.201, abs=1e-9)     # from the foot, 1 ms before
    assert metrics.response_time(metrics.rising_edges(t, target, true)) == pytest.approx(0.2, abs=1e-9)
