"""E-Gas level 2 and 3 monitoring (ecu/diagnostics/monitoring.py, ecu/diagnostics/flow.py) and the ECU's software fault
injection (ecu/diagnostics/inject.py): the bounds by hand from the calibration, each check on hand-made
signals with the step it must fire at worked out here, the node's reactions in one process,
and no false trip on the default experiment's runs and a seeded sweep sample (the compiled path
runs the same monitor_step). The runs over the bus are in tests/test_monitoring_e2e.py."""

from __future__ import annotations

import dataclasses
import math
import time
import struct

import numpy as np
import pytest

from dbc.timed import parse_timed
from ecu import calibration
from ecu.control.registry import make
from ecu.diagnostics.flow import CP_CONTROL, CP_INPUT, CP_MONITOR, CP_OUTPUT, CP_TARGET, FlowMonitor
from ecu.diagnostics.inject import Injector, parse_inject
from ecu.diagnostics.monitoring import (EV_ESTIMATOR, EV_ESTIMATOR_PASSED, EV_FAILED, EV_OSCILLATION,
                                        EV_OSCILLATION_PASSED, EV_TRACKING, EV_TRACKING_PASSED, EV_WRONG_DIRECTION,
                                        EV_WRONG_DIRECTION_PASSED, N_S, S_BAND, FunctionMonitor, MonitorBounds, monitor_step)
from ecu.node import EcuCore
from ecu.diagnostics.safety import STATE_DEGRADED, STATE_LIMP_HOME, STATE_NORMAL
from bench import inprocess
from plant import scenarios
from plant.node import PlantSim
from plant.params import ThrottleParams

from support import CODEC, XCP_SECRET, address_of, clear_building_nothing, connect_unlocked, download

DT = 1e-3
DEG = math.pi / 180.0

# Table 1 (ecu/calibration.toml [model]) and [actuator], written out: the hand calculation
KT, KB, RA, KSP, TH0, TLH, FS, N, J, B = 0.0185, 0.0285, 1.15, 0.087, 12.0, 0.396, 0.284, 20.68, 0.0021, 0.0088
B_GAIN = N * KT / (J * RA)                                   # 158.42 rad/s^2 per V
ALPHA = (N * N * KB * KT / RA + B) / J                        # 97.56 1/s
LOAD = (KSP * (90.0 - TH0) * DEG + TLH + FS) / J              # 380.2 rad/s^2: spring at 90 deg, detent, friction
SLEW_12V = 0.5 * (B_GAIN * 0.95 * 12.0 - LOAD) / ALPHA       # 7.307 rad/s = 418.7 deg/s
STEP_SLEW_DEG = SLEW_12V * DT / DEG                          # 0.4187 deg per step
A_TAU = 1.0 - math.exp(-DT * math.log(10.0) / 0.1)            # tau = 0.1 s / ln 10 = 43.4 ms


def bounds(controller="sbcklf", overrides=None) -> MonitorBounds:
    return MonitorBounds.derive(calibration.load(overrides=overrides or {}), controller)


def test_bounds_are_derived_from_the_calibration_by_hand():
    b = bounds()
    assert b.static_band / DEG == pytest.approx(3.0 + 2.0 * 1.0)             # tolerance + 2 x 1 deg noise
    assert b.tau == pytest.approx(0.1 / math.log(10.0)) and b.a_tau == pytest.approx(A_TAU)
    assert b.slew(12.0) == pytest.approx(SLEW_12V, rel=1e-12)
    assert math.degrees(b.slew(12.0)) == pytest.approx(418.67, abs=0.01)
    assert b.slew(2.0) == 0.0             # 158.4 x 0.95 x 2 V = 301 < 380 rad/s^2: it cannot hold it open
    assert b.est_bound / DEG == pytest.approx(3.0)                            # 3 x noise_rms
    assert b.est_noise / DEG == pytest.approx(1.0 / math.sqrt(63.0))          # 0.126 deg: 24 x below
    lp_a = 1.0 - math.exp(-ALPHA * DT)                                       # 0.09296: 15.5 Hz
    assert b.lp_a == pytest.approx(lp_a) and lp_a == pytest.approx(0.09296, abs=1e-5)
    assert b.lp_noise / DEG == pytest.approx(math.sqrt(lp_a / (2.0 - lp_a)))  # 0.2208 deg (x 1 deg)
    assert b.osc_band / DEG == pytest.approx(3.0 + 4.0 * 0.220773, abs=1e-5)  # 3.883 deg
    assert b.wd_confirm == math.ceil(3.0 / (ALPHA * DT)) == 31                # 3 / alpha = 30.75 ms
    assert b.friction_V == pytest.approx(FS * RA / (N * KT))                  # 0.854 V
    assert (b.settle, b.osc_gap, b.confirm, b.degrade_count, b.fallback) == (100, 250, 40, 2, "bc")
    # the noise is the one the controller's estimator is calibrated for
    assert bounds("kf-stbc", {"kf.noise_rms_deg": "2.0"}).static_band / DEG == pytest.approx(3.0 + 4.0)
    assert bounds("sbcklf", {"kf.noise_rms_deg": "2.0"}).static_band / DEG == pytest.approx(5.0)
    assert bounds("sbcklf-ma", {"klf-ma.noise_rms_deg": "0.5"}).est_bound / DEG == pytest.approx(1.5)


def run_monitor(b: MonitorBounds, z, r, est=None, u=None, supply=12.0):
    """monitor_step over the sequences (rad, V); the events per step."""
    mc, ms = b.constants(), [0.0] * N_S
    n = len(z)
    est = z if est is None else est
    u = np.zeros(n) if u is None else u
    return np.array([monitor_step(mc, ms, float(z[k]), float(r[k]), float(est[k]), float(u[k]), supply, True)
                     for k in range(n)])


def first(events, bit):
    idx = np.nonzero(events & bit)[0]
    return int(idx[0]) if len(idx) else None


def test_a_stuck_valve_leaves_the_band_as_the_reference_valve_closes_in():
    # target 50 deg, the valve stuck at 20 (driven open: no wrong direction). The lag l starts at
    # 20 and is rate-limited (0.02276 x 30 deg = 0.68 > 0.4187 deg a step) while l < 50 - 0.4187
    # / 0.02276 = 31.6 deg: l = 20 + 0.4187 k; r_s is l through the mechanical corner, a = 1 - q,
    # q = exp(-alpha dt) = 0.90704, so l - r_s = 0.4187 q (1 - q^k) / (1 - q) (e_k = q (e_k-1 +
    # 0.4187), e_0 = 0) and r_s = 20 + 0.4187 (k - 9.757 (1 - q^k)); the error 30 deg exceeds 5 +
    # (50 - r_s) once r_s > 25: k - 9.757 (1 - q^k) > 5 / 0.4187 = 11.94, k = 21 (12.50; k = 20:
    # 11.63), index 20; +2 a step from there: 40 at the 20th failed step. (Before the mechanical
    # corner r_s was l itself, out from index 11: the reference valve took its full speed at once.)
    n = 60
    ev = run_monitor(bounds(), np.full(n, 20 * DEG), np.full(n, 50 * DEG), u=np.full(n, 11.0))
    q = math.exp(-ALPHA * DT)
    k_out = next(k for k in range(1, n) if STEP_SLEW_DEG * (k - q * (1 - q ** k) / (1 - q)) > 5.0) - 1
    assert k_out == 20
    assert first(ev, EV_TRACKING) == k_out + 19
    assert first(ev, EV_WRONG_DIRECTION) is None and first(ev, EV_ESTIMATOR) is None


def reference_valve(r, start, slew_step=SLEW_12V * DT):
    """r_s written out from the README's definition: the rate-limited lag, through the mechanical corner."""
    rs = np.empty(len(r))
    lag = x = start
    a_m = 1.0 - math.exp(-ALPHA * DT)
    for k in range(len(r)):
        lag += max(-slew_step, min(slew_step, (r[k] - lag) * A_TAU))
        x += (lag - x) * a_m
        rs[k] = x
    return rs


def test_a_valve_following_the_reference_valve_itself_never_trips():
    # the slowest acceptable valve: exactly r_s (hand-integrated here), 4.9 deg off on top
    n = 600
    r = np.where(np.arange(n) < 100, 20 * DEG, 70 * DEG)
    rs = reference_valve(r, 20 * DEG)
    ev = run_monitor(bounds(), rs + 4.9 * DEG, r, u=np.full(n, 6.0))
    assert not (ev & EV_FAILED).any()
    ev = run_monitor(bounds(), rs - 5.2 * DEG, r, u=np.full(n, 6.0))     # just outside: confirms
    assert first(ev, EV_TRACKING) is not None


def test_the_reference_valve_takes_its_speed_through_the_mechanical_corner():
    # On a 20 -> 50 deg step a valve on the old reference (the rate-limited lag alone: full speed
    # in the first step) is up to slew / alpha = 4.29 deg ahead of the new one, inside the static
    # band, and never trips; r_s rises monotonically to 50 deg and never passes it (two lags in
    # series). A 1 deg step (no rate limit) is 90 % done in 0.1117 s: 1 - (t1 exp(-t/t1) - t2
    # exp(-t/t2)) / (t1 - t2), t1 = 43.43 ms, t2 = 10.25 ms; at 0.1 s 86.9 %.
    n = 400
    r = np.full(n, 50 * DEG)
    old = np.empty(n)
    x = 20 * DEG
    for k in range(n):
        x += max(-SLEW_12V * DT, min(SLEW_12V * DT, (r[k] - x) * A_TAU))
        old[k] = x
    assert math.degrees(SLEW_12V / ALPHA) == pytest.approx(4.29, abs=0.01)
    b = bounds()
    mc, ms = b.constants(), [0.0] * N_S
    band = []
    for k in range(n):
        ev = monitor_step(mc, ms, float(old[k]), float(r[k]), float(old[k]), 6.0, 12.0, True)
        assert not ev & EV_FAILED
        band.append(ms[S_BAND])
    rs = r - (np.array(band) - b.static_band)               # band = static + |r - r_s|, r_s <= r here
    assert np.allclose(rs, reference_valve(r, old[0]), rtol=0, atol=1e-12)     # (it starts at z)
    assert (np.diff(rs) >= 0).all() and rs.max() <= 50 * DEG
    assert (np.abs(old - r) <= np.array(band)).all()
    # (the rate limit holds for 27 steps only, l reaching 31.6 deg: 3.44 deg of the 4.29)
    assert 3.4 < (old - rs).max() / DEG < 4.29
    small = reference_valve(np.full(200, 21 * DEG), 20 * DEG) / DEG - 20.0
    assert 0.86 < small[99] < 0.88 and 110 <= int(np.argmax(small >= 0.9)) <= 112


@pytest.mark.parametrize("pattern, fires_at", [((1, 0), 76), ((1, 1, 0, 0, 0), 181), ((1, 0, 0), None),
                                              ((1, 0, 0, 0), None)])
def test_the_up_down_counter_confirms_an_intermittent_fault_that_keeps_crossing(pattern, fires_at):
    # 10 deg off in the steps marked 1, on target in the others (+2 out, -1 in, failed at 40,
    # never below 0): more than 1/3 of the steps out confirms, however often the valve crosses.
    # (1, 0): after the m-th step out c = m + 1 -> 40 at m = 39, index 2 x 38 = 76;
    # (1, 1, 0, 0, 0): +1 a period, c = m + 4 after the 2nd step out of period m -> m = 36,
    # index 5 x 36 + 1 = 181; exactly 1/3 and 1/4 never confirm.
    # (P2101's counter needs 300 failures in a row: none of these would ever confirm it.)
    # The valve is on target for the first 200 steps (r_s starts there; the monitor starts at
    # the measurement), the pattern from step 200 on.
    n = 600
    k = np.arange(n)
    z = np.where((np.array(pattern)[k % len(pattern)] == 1) & (k >= 200), 40 * DEG, 30 * DEG)
    r = np.full(n, 30 * DEG)
    ev = run_monitor(bounds(), z, r, u=np.full(n, 3.0))
    assert first(ev, EV_TRACKING) == (None if fires_at is None else 200 + fires_at)


def test_estimator_drift_fires_when_the_window_mean_passes_three_sigma():
    # est - z = D k (a ramp from step 1): the exponential mean with a = 1/32 is, in closed form,
    # m_k = D (k - (1 - a)/a (1 - (1 - a)^k)); the first k with m_k > 3 deg
    D = 20.0 * DEG * DT                                       # 20 deg/s
    a = 1.0 / 32.0
    k = np.arange(1, 2000)
    m = D * (k - (1 - a) / a * (1 - (1 - a) ** k))
    expected = int(k[np.argmax(m > 3 * DEG)])                 # 181: 150 ms of drift + the mean's lag
    n = 400
    z = np.full(n, 30 * DEG)
    est = z + D * np.arange(n)
    ev = run_monitor(bounds(), z, z, est=est)
    assert first(ev, EV_ESTIMATOR) == expected
    assert 170 <= expected <= 190
    ev = run_monitor(bounds(), z, z, est=np.where(np.arange(n) == 50, np.nan, z))   # a diverged filter
    assert first(ev, EV_ESTIMATOR) == 50


def test_wrong_direction_needs_three_time_constants_and_a_braking_law_passes():
    n = 100
    z, r = np.full(n, 30 * DEG), np.full(n, 50 * DEG)         # 20 deg short of the target
    hold = (KSP * (30 - TH0) * DEG + TLH) * RA / (N * KT)     # 1.23 V hold the valve at 30 deg
    ev = run_monitor(bounds(), z, r, u=np.full(n, -3.0))      # closing: away from the target
    assert first(ev, EV_WRONG_DIRECTION) == 31 - 1
    margin = FS * RA / (N * KT) + 0.2 * hold                  # 0.854 + 0.246 V
    ev = run_monitor(bounds(), z, r, u=np.full(n, hold - 0.9 * margin))
    assert first(ev, EV_WRONG_DIRECTION) is None
    u = np.where(np.arange(n) % 25 < 20, -3.0, 11.0)          # braking 20 ms, then driving: a law
    assert first(run_monitor(bounds(), z, r, u=u), EV_WRONG_DIRECTION) is None


def test_oscillation_around_a_constant_target():
    b = bounds()
    n = 800
    k = np.arange(n)
    r = np.full(n, 30 * DEG)
    a = 1.0 - math.exp(-ALPHA * DT)
    h = 3.0 + 4.0 * math.sqrt(a / (2.0 - a))                  # 3.883 deg
    # z_lp from -8 towards +8: below -h ... above +h after n steps, 8 - 16 (1 - a)^n > h
    n_swing = math.ceil(math.log((8.0 - h) / 16.0) / math.log(1.0 - a))      # 14
    for amp, fires in ((8.0, True), (3.0, False)):
        # a 10 Hz square wave from step 100 (the target has held for response_90_s by then)
        z = r + np.where(k < 100, 0.0, amp * DEG * np.sign(np.sin(2 * np.pi * 10 * (k - 100) * DT + 1e-9)))
        ev = run_monitor(b, z, r, u=np.full(n, 1.5))
        fired = first(ev, EV_OSCILLATION)
        assert (fired is not None) == fires
        if fires:
            # swings: + at 100, - at 150, + at 200, - at 250, + at 300; z_lp passes the band
            # n_swing steps after each edge: the 4th alternation is at 300 + n_swing - 1
            assert fired == 300 + n_swing - 1
    # the same swing while the target ramps is no oscillation (the band test watches that)
    r2 = 30 * DEG + 0.5 * DEG * k
    z = r2 + 8.0 * DEG * np.sign(np.sin(2 * np.pi * 10 * k * DT + 1e-9))
    assert first(run_monitor(b, z, r2, u=np.full(n, 1.5)), EV_OSCILLATION) is None


def test_each_test_completes_once_it_could_have_confirmed_a_failure():
    # ISO 14229-1 D.2: a completed test resets testNotCompleted; each monitor reports its pass
    # the first time it has run as long as its failure takes to confirm. By hand from the
    # calibration: the tracking counter confirms at 40 / 2 = 20 steps out (index 19), the
    # estimator's mean has a 32-step window (index 31), the wrong-direction check confirms
    # after 31 steps beyond the band, and an oscillation of 4 alternations at most 250 steps
    # apart after (4 + 1) x 250 steps of a steady target that has held for 100 steps (the
    # first 100 steps of the run: index 100 + 1250 - 1).
    n = 1500
    hold = (KSP * (30 - TH0) * DEG + TLH) * RA / (N * KT)
    z = r = np.full(n, 30 * DEG)
    ev = run_monitor(bounds(), z, r, u=np.full(n, hold))       # a valve at rest on its target
    assert not (ev & EV_FAILED).any()
    for bit, at in ((EV_TRACKING_PASSED, 19), (EV_ESTIMATOR_PASSED, 31), (EV_OSCILLATION_PASSED, 1349)):
        assert np.nonzero(ev & bit)[0].tolist() == [at]         # once, at its step
    # inside the band the direction of the drive is never judged: P1632 is not completed
    assert first(ev, EV_WRONG_DIRECTION_PASSED) is None
    # 20 deg short of the target and driven towards it: judged from the first step, passed at the 31st
    m = 100
    ev = run_monitor(bounds(), np.full(m, 30 * DEG), np.full(m, 50 * DEG), u=np.full(m, 11.0))
    assert first(ev, EV_WRONG_DIRECTION_PASSED) == 30 and first(ev, EV_WRONG_DIRECTION) is None
    # a valve outside the band before its 20th step has no tracking pass: one that closes 0.5 deg
    # a step from 30 deg against the 50 deg target is out at index j once 0.5 j + (r_s - 30) > 5
    # deg, r_s - 30 = 0.4187 (j + 1 - 9.757 (1 - q^(j + 1))) (above): j = 8, 4 + 1.379 (j = 7:
    # 3.5 + 1.135), and fails at its 20th step out, index 27
    closing = 30 * DEG - 0.5 * DEG * np.arange(m)
    ev = run_monitor(bounds(), closing, np.full(m, 50 * DEG), u=np.full(m, 11.0))
    assert first(ev, EV_TRACKING_PASSED) is None and first(ev, EV_TRACKING) == 27
    # closing away from the target: the failure, never the pass
    ev = run_monitor(bounds(), np.full(m, 30 * DEG), np.full(m, 50 * DEG), u=np.full(m, -3.0))
    assert first(ev, EV_WRONG_DIRECTION) == 30 and first(ev, EV_WRONG_DIRECTION_PASSED) is None
    # no pass while a wrong-direction run counts: towards the target for 5 steps, then away, is
    # 26 steps into its run at the 31st judged step, and fails at its 31st (index 35)
    ev = run_monitor(bounds(), np.full(m, 30 * DEG), np.full(m, 50 * DEG), u=np.where(np.arange(m) < 5, 11.0, -3.0))
    assert first(ev, EV_WRONG_DIRECTION_PASSED) is None and first(ev, EV_WRONG_DIRECTION) == 35
    # away for 20 steps, then towards it: the run ended at index 20, the pass at the 31st judged step
    ev = run_monitor(bounds(), np.full(m, 30 * DEG), np.full(m, 50 * DEG), u=np.where(np.arange(m) < 20, -3.0, 11.0))
    assert first(ev, EV_WRONG_DIRECTION_PASSED) == 30 and first(ev, EV_WRONG_DIRECTION) is None


def test_no_oscillation_pass_while_half_cycles_count():
    # the target held from the start; at 1250 the valve swings 8 deg above it for 50 steps, then
    # 8 deg below for 50: two sides, one alternation counting when the test would complete (index
    # 1349). z_lp (a = 1 - exp(-alpha dt)) passes -h at 1300 + n1 - 1, from its value after 50
    # steps towards +8; the count is dropped 251 steps after that alternation (more than 250
    # since the last), and the pass comes at that step
    n = 2000
    k = np.arange(n)
    r = np.full(n, 30 * DEG)
    z = r + np.where((k >= 1250) & (k < 1300), 8.0, np.where((k >= 1300) & (k < 1350), -8.0, 0.0)) * DEG
    a = 1.0 - math.exp(-ALPHA * DT)
    h = 3.0 + 4.0 * math.sqrt(a / (2.0 - a))
    top = 8.0 * (1.0 - (1.0 - a) ** 50)                          # z_lp after 50 steps at +8 deg
    n1 = math.ceil(math.log((8.0 - h) / (top + 8.0)) / math.log(1.0 - a))
    ev = run_monitor(bounds(), z, r, u=np.full(n, 1.5))
    assert first(ev, EV_OSCILLATION) is None
    assert 1300 + n1 - 1 < 1349 and np.nonzero(ev & EV_OSCILLATION_PASSED)[0].tolist() == [1300 + n1 - 1 + 251]


def test_a_restarted_motor_completes_the_tests_again():
    b = bounds()
    mc, ms = b.constants(), [0.0] * N_S
    z = 30 * DEG

    def steps(n, running=True):
        return [monitor_step(mc, ms, z, z, z, 0.0, 12.0, running) for _ in range(n)]

    first_run = steps(40)
    assert steps(5, running=False) == [0] * 5              # the motor off: the monitor holds
    again = steps(40)
    for ev in (np.array(first_run), np.array(again)):
        assert first(ev, EV_TRACKING_PASSED) == 19 and first(ev, EV_ESTIMATOR_PASSED) == 31


def monitor_cycle(mon: FunctionMonitor, z_deg: float, n: int, r_deg: float = 30.0, u: float = 1.5) -> None:
    for _ in range(n):
        mon.step(z_deg * DEG, r_deg * DEG, z_deg * DEG, u, 12.0, True)


def test_a_cycle_that_completes_the_tests_ends_pending_and_counts_for_the_lamp():
    # ISO 14229-1 D.2: pendingDTC is reset at the end of a cycle in which the test completed
    # and did not fail; the warning lamp goes off after 3 such cycles ([safety] wir_off_cycles),
    # confirmedDTC ages out after 40. Without the passes the cycle never completes for the
    # monitor's DTCs: pending and the lamp would stay on until a clear.
    from ecu.diagnostics.safety import SafetyConfig

    dtcs = SafetyConfig().memory()
    # cycle 1: the valve stuck 20 deg off: P2119 confirmed (TF TFTOC PDTC CDTC TFSLC WIR)
    monitor_cycle(FunctionMonitor(bounds(), dtcs), 10.0, 100)
    assert dtcs.status("P2119") == 0x01 | 0x02 | 0x04 | 0x08 | 0x20 | 0x80
    statuses = []
    for _ in range(4):            # cycles 2-5, each with a healthy 1.5 s on a steady target
        dtcs.start_operation_cycle()
        monitor_cycle(FunctionMonitor(bounds(), dtcs), 30.0, 1500)
        statuses.append(dtcs.status("P2119"))
    # at the end of cycle 2 (passed): TF and TNCTOC reset, PDTC CDTC TFSLC WIR stay; from
    # cycle 3 on PDTC is gone; the lamp goes off at the start of cycle 5, after 3 good cycles
    assert statuses == [0x04 | 0x08 | 0x20 | 0x80, 0x08 | 0x20 | 0x80, 0x08 | 0x20 | 0x80, 0x08 | 0x20]
    dtcs.start_operation_cycle()
    assert dtcs.status("P2119") == 0x08 | 0x20 | 0x40              # CDTC TFSLC, TNCTOC (ages at 40)
    for code in ("P1630", "P1631", "P1633"):    # completed and passed in every cycle: never failed
        assert dtcs.status(code) == 0x40                           # only this new cycle not completed


def test_after_p1631_a_restarted_motor_passes_p1630_but_never_p1631():
    # P1631 counts the cycle's P1630 violations (2 confirm it): once failed, no pass of P1630's
    # test in the same cycle may heal it, while P1630 itself passes again after a restart
    from ecu.diagnostics.safety import SafetyConfig

    dtcs = SafetyConfig().memory()
    mon = FunctionMonitor(bounds(), dtcs)
    z = 30 * DEG
    # the estimate 10 deg off: the mean 10 (1 - (31/32)^k) passes 3 deg at k = 12, and is reset
    k_viol = math.ceil(math.log(1 - 3 / 10) / math.log(31 / 32))
    assert k_viol == 12
    events = [mon.step(z, z, z + 10 * DEG, 1.5, 12.0, True) for _ in range(2 * k_viol)]
    assert [i for i, ev in enumerate(events) if ev & EV_ESTIMATOR] == [k_viol - 1, 2 * k_viol - 1]
    assert dtcs.failed("P1631") and dtcs.failed("P1630")
    for _ in range(5):
        mon.step(z, z, z, 0.0, 12.0, False)                  # the motor off
    monitor_cycle(mon, 30.0, 40)                              # on again, the estimate on the valve
    assert not dtcs.failed("P1630") and dtcs.failed_this_cycle("P1630")   # passed at its 32nd step
    assert dtcs.status("P1631") == 0x01 | 0x02 | 0x04 | 0x08 | 0x20 | 0x80      # still failed


def test_the_flow_monitor_completes_p0606_after_its_confirmation_count_of_good_steps():
    from ecu.diagnostics.safety import SafetyConfig

    dtcs = SafetyConfig().memory()
    wall = Clock()
    f = FlowMonitor(0.5e-3, 3, dtcs, wall=wall, cpu=wall)
    seen = []
    for late in (False, False, True, False, False, False):
        f.begin()
        for cp in (CP_INPUT, CP_TARGET, CP_MONITOR, CP_OUTPUT):
            f.checkpoint(cp)
        wall.t += 600_000 if late else 100_000
        f.end()
        seen.append(dtcs.status("P0606"))
    # 0x50 until the 3rd good step in a row; a single late step does not confirm (nor undo the pass)
    assert seen == [0x50, 0x50, 0x50, 0x50, 0x50, 0x00]


@pytest.mark.parametrize("fault_at, late_at", [(1, None), (300, 400)])
def test_no_pass_of_the_flow_monitor_heals_the_p0606_of_a_software_fault(fault_at, late_at):
    # a software fault (an exception in the loop) confirms P0606 and latches limp-home; the flow
    # monitor did not detect it, so its good steps (3 after the start, or after a single late
    # step: a loaded host) must not reset testFailed: the STATUS frame keeps ActiveDtcCount 1
    # and 19 02 01 lists P0606 (TF TFTOC PDTC CDTC TFSLC WIR) while the ECU sits in LimpHome.
    # (Before, the flow monitor's completion reported the pass: 0xAE, ActiveDtcCount 0.)
    budget = []

    def on_tick(k, core):
        if k == fault_at:
            core.software_fault()
        if k == late_at:                          # this step over its budget, as a preempted one
            budget.append(core.flow.budget_ns)
            core.flow.budget_ns = -1
        elif budget and core.flow.budget_ns < 0:
            core.flow.budget_ns = budget[0]

    run = lockstep("pid", duration=0.6, on_tick=on_tick)
    core = run.core
    # (at least: a loaded host can preempt a real step beyond the budget too)
    assert run.state[-1] == STATE_LIMP_HOME and core.flow.missed_budget >= (1 if late_at else 0)
    assert core.dtcs.status("P0606") == 0xAF and core.dtcs.active_count() == 1
    assert core.diag_request(bytes((0x19, 0x02, 0x01)), 0.0) == bytes.fromhex("5902ff060600af")
    # the next operation cycle: no software fault, the flow monitor completes the test again
    assert core.diag_request(bytes((0x11, 0x01)), 0.0) == bytes((0x51, 0x01))     # ECUReset
    core.diag_sent(0.0)
    core.flow._wall = core.flow._cpu = lambda: 0      # three steps of no time: none preempted
    for _ in range(3):
        core.flow.begin()
        for cp in (CP_INPUT, CP_TARGET, CP_MONITOR, CP_OUTPUT):
            core.flow.checkpoint(cp)
        core.flow.end()
    assert core.dtcs.status("P0606") == 0x04 | 0x08 | 0x20 | 0x80      # TF and TNCTOC reset


def test_a_healthy_run_completes_every_test_of_the_ecu():
    # the nodes' run in one process, SecOC on (the authentication DTCs are tested too): a step
    # of the pedal (the valve moves: the wrong-direction check runs) and 1.7 s on the new
    # target (the oscillation check completes). Every DTC the ECU supports reads 0x00 (tested
    # and passed) over UDS ReadDTCInformation: none matches testNotCompleted
    cal = calibration.load()
    core, plant_ep = inprocess.secured_pair(CODEC, cal, make("sbcklf", cal, DT))
    sim = PlantSim(dataclasses.replace(scenarios.get("step"), duration_s=2.2), ThrottleParams(), seed=1, dt=DT)
    states = [tick.status["EcuState"] for tick in inprocess.lockstep(core, sim, CODEC, plant_ep)]
    assert states.count(STATE_NORMAL) > 2000
    resp = core.diag_request(bytes((0x19, 0x02, 0x50)), 0.0)       # TNCSLC | TNCTOC
    assert resp == bytes((0x59, 0x02, 0xFF))
    resp = core.diag_request(bytes((0x19, 0x0A)), 0.0)             # reportSupportedDTC
    assert resp[:3] == bytes((0x59, 0x0A, 0xFF)) and len(resp) > 3 + 4 * 30
    records = [resp[i:i + 4] for i in range(3, len(resp), 4)]
    assert {rec[3] for rec in records} == {0x00}


def test_injection_syntax_and_errors():
    assert parse_inject("estimator-drift=20@1.5") == parse_inject("estimator-drift=20.0@1.5:inf")
    inj = parse_inject("step-overrun=2@0.5:0.6")
    assert (inj.name, inj.value, inj.start_s, inj.end_s) == ("step-overrun", 2.0, 0.5, 0.6)
    for bad, needle in (("gain-scale", "needs a value"), ("nope=1", "unknown injection"),
                        ("gain-scale=x", "expected NAME"), ("gain-scale=1@2:1", "0 <= START < END"),
                        ("step-overrun=0", "(0, 1000] ms"), ("estimator-drift=nan", "finite")):
        with pytest.raises(ValueError, match=None) as exc:
            parse_inject(bad)
        assert needle in str(exc.value) and "\n" not in str(exc.value)
    # the shared syntax (the plant's --fault has it too)
    assert parse_timed("crc=0.5@1:2", {"crc": 1.0}, "fault") == ("crc", 0.5, 1.0, 2.0)


def test_injector_follows_the_ecu_step_time():
    inj = Injector([parse_inject("estimator-drift=10@0.1:0.2"), parse_inject("gain-scale=2@0.15")], DT)
    offsets, gains = [], []
    for k in range(300):
        inj.begin_step(k)
        offsets.append(inj.offset)
        gains.append(inj.gain_scale)
    assert offsets[99] == 0.0 and offsets[100] == pytest.approx(10 * DEG * DT)
    assert offsets[199] == pytest.approx(100 * 10 * DEG * DT) and offsets[200] == 0.0
    assert gains[149] == 1.0 and gains[150] == 2.0 and gains[299] == 2.0


class Clock:
    def __init__(self):
        self.t = 0

    def __call__(self):
        return self.t


def test_flow_monitor_counts_and_confirms_p0606():
    from ecu.diagnostics.safety import SafetyConfig

    dtcs = SafetyConfig().memory()
    wall, cpu = Clock(), Clock()
    f = FlowMonitor(0.5e-3, 3, dtcs, wall=wall, cpu=cpu)

    def step(wall_ns, cpu_ns, cps=(CP_INPUT, CP_TARGET, CP_CONTROL, CP_MONITOR, CP_OUTPUT)):
        f.begin()
        for cp in cps:
            f.checkpoint(cp)
        wall.t += wall_ns
        cpu.t += cpu_ns
        f.end()

    for _ in range(5):
        step(2_000_000, 50_000)                  # 2 ms wall, 50 us CPU: preempted
    step(100_000, 100_000, (CP_INPUT, CP_TARGET, CP_MONITOR, CP_OUTPUT))   # motor off: allowed
    # every preempted step is a late one (counted), but the second of a run, measured in CPU
    # time, shows the preemption and ends the run: no P0606
    assert (f.missed_budget, f.missed_sequence, f.failed) == (5, 0, False)
    step(600_000, 600_000)
    step(50_000, 50_000, (CP_INPUT, CP_CONTROL, CP_TARGET, CP_MONITOR, CP_OUTPUT))   # out of order
    assert not dtcs.failed("P0606")
    step(700_000, 700_000)                   # the third bad step in a row, 0.7 ms of CPU
    assert (f.missed_budget, f.missed_sequence) == (7, 1) and dtcs.failed("P0606")
    for _ in range(3):
        step(50_000, 50_000)
    assert not dtcs.failed("P0606") and dtcs.failed_this_cycle("P0606")   # healed, the latch holds


# -- the node: reactions in one process ----------------------------------------------------------

@dataclasses.dataclass
class Run:
    core: EcuCore
    true_deg: np.ndarray
    target_deg: np.ndarray
    state: np.ndarray
    controller: list


def lockstep(controller, scenario="step", duration=1.2, injects=(), overrides=None, seed=1, on_tick=None) -> Run:
    """Plant and ECU in one process (bench.inprocess.lockstep), frames encoded and decoded as on the bus."""
    cal = calibration.load(overrides=overrides or {})
    core = EcuCore(CODEC, cal, make(controller, cal, DT), injections=[parse_inject(i) for i in injects])
    sc = dataclasses.replace(scenarios.get(scenario), duration_s=duration)
    sim = PlantSim(sc, ThrottleParams(), seed=seed, dt=DT)
    rows, names = [], []
    for tick in inprocess.lockstep(core, sim, CODEC, before=on_tick):
        rows.append((tick.true_deg, tick.status["TargetAngle_deg"], tick.status["EcuState"]))
        names.append(core.controller.name)
    a = np.array(rows)
    return Run(core, a[:, 0], a[:, 1], a[:, 2], names)


@pytest.mark.parametrize("sample, controller", [(188, "sbcklf"), (188, "bc"), (253, "stbc")])
def test_a_hot_production_unit_on_a_pedal_step_is_no_p2119(sample, controller):
    """Healthy units of the sweep's production spread (bench.variants, seed 0) on the pedal step
    20 -> 50 deg, the node code: sample 188 (108 degC: Ra 1.58 ohm, kt -28 %, J +18 %), 253 (120
    degC: Ra 1.89 ohm). Their valves accelerate more slowly than the reference valve did when it
    took its full speed in the first step: the true valve was 19-22 steps beyond that band and
    P2119 set, LimpHome, in a healthy unit. Judged here on the plant's truth: the valve reaches
    the target (within 2 deg from 0.25 s after the step to the end) and the ECU stays Normal
    with no DTC at all."""
    from bench.variants import BASE_PLANT, draw
    from plant import units
    v = draw(0, sample)
    cal = calibration.load()
    core = EcuCore(CODEC, cal, make(controller, cal, DT))
    sim = PlantSim(scenarios.get("step"), units.load(BASE_PLANT).params.with_overrides(v.plant), seed=v.seed,
                   noise=v.noise, noise_rms_deg=v.noise_level_deg, dt=DT)
    rows = [(tick.true_deg, tick.status["TargetAngle_deg"], tick.status["EcuState"])
            for tick in inprocess.lockstep(core, sim, CODEC)]
    true, target, state = np.array(rows).T
    assert np.abs(true[750:] - target[750:]).max() < 2.0                 # a working valve
    assert set(state[1:]) == {STATE_NORMAL}
    assert core.dtcs.active_count() == 0 and not any(core.dtcs.failed_this_cycle(c) for c in core.dtcs.codes)


def did_0130(core) -> dict:
    resp = core.diag_request(bytes((0x22, 0x01, 0x30)), 0.0)
    assert resp[:3] == bytes((0x62, 0x01, 0x30)) and len(resp) == 3 + 21
    v = struct.unpack(">BHhhhHHHHHH", resp[3:])
    keys = ("status", "track_counter", "band", "error", "est_mean", "est_violations", "wd_run", "osc",
            "over_budget", "bad_sequence", "longest_us")
    return dict(zip(keys, v))


def test_estimator_drift_reinitialises_then_the_fallback_controller_takes_over():
    # 40 deg/s from 0.6 s (the step's plateau): the first violation re-initialises the KLF on the
    # measurement and restarts the drift, the second hands over to bc on the raw measurement
    run = lockstep("sbcklf", injects=["estimator-drift=40@0.6"], duration=1.2)
    core = run.core
    k_deg = int(np.argmax(run.state == STATE_DEGRADED))
    assert run.state[k_deg] == STATE_DEGRADED and set(run.state[:k_deg]) == {STATE_NORMAL}
    # each violation after about 3 deg / 40 deg/s = 75 ms of drift plus the mean's lag
    assert 0.6 + 2 * 0.075 < k_deg * DT < 0.6 + 2 * 0.15
    assert run.controller[k_deg - 2] == "sbcklf" and run.controller[-1] == "bc"
    assert core.dtcs.failed_this_cycle("P1630") and core.dtcs.failed("P1631")
    d = did_0130(core)
    assert d["est_violations"] == 2 and d["status"] & 0b100
    # Degraded: the target is limited to 30 deg, the valve follows it on the raw measurement
    assert np.abs(run.true_deg[-100:] - 30.0).max() < 2.0
    # ECUReset: a new operation cycle starts with the primary controller
    assert core.diag_request(bytes((0x11, 0x01)), 0.0) == bytes((0x51, 0x01))
    core.diag_sent(0.0)
    assert core.controller.name == "sbcklf" and core.fmon.est_violations == 0


def test_gain_inversion_of_a_pid_confirms_p2119_and_opens_the_bridge():
    run = lockstep("pid", injects=["gain-scale=-1@0.6"], duration=1.0)
    k = int(np.argmax(run.state == STATE_LIMP_HOME))
    assert run.state[k] == STATE_LIMP_HOME and set(run.state[:k]) == {STATE_NORMAL}
    assert 0.6 < k * DT < 0.7 and run.core.dtcs.failed("P2119")
    assert did_0130(run.core)["status"] & 1


def test_step_overrun_confirms_p0606_at_the_third_step():
    # the step's time read on this thread's CPU clock: a step the host merely preempted before
    # step 500 (at load 5 a 1 ms preemption happens) must not start the run of three early
    def cpu_clock(k, core):
        core.flow._wall = time.thread_time_ns

    run = lockstep("pid", injects=["step-overrun=2@0.5:0.52"], duration=0.6, on_tick=cpu_clock)
    k = int(np.argmax(run.state == STATE_LIMP_HOME))
    assert k == 500 + 3                        # steps 500, 501, 502 over budget; LimpHome from 503
    assert run.core.dtcs.failed_this_cycle("P0606")
    d = did_0130(run.core)
    assert d["over_budget"] >= 3 and d["status"] & 0b100000 and d["longest_us"] >= 2000


@pytest.mark.parametrize("change", [False, True])
def test_clear_ends_the_latch_and_restores_the_primary_controller(change, monkeypatch):
    # change: XCP writes to the parked primary's fuzzy gain map while bc runs, a set the tuner
    # refuses (PS < PM < PB does not hold), then a good one; the clear then builds nothing in the
    # node's thread: the good set's controller was built off it and parked in the primary's place
    monkeypatch.setenv("ETC_XCP_SECRET", XCP_SECRET.decode())
    seen = {}
    peaks = "sbcklf.fuzzy_k1_peaks"
    ref_peaks = tuple(calibration.load()["sbcklf"]["fuzzy_k1_peaks"])

    def on_tick(k, core):
        if k == 500:
            seen["primary"] = core.controller
        if k == 980 and change:
            connect_unlocked(core)
            assert core.controller.name == "bc"
            bad = download(core, address_of(core, peaks), struct.pack("<3d", 50.0, 45.0, 60.0))
            assert bad == b"\xfe\x22"                                      # ERR_OUT_OF_RANGE
            assert core.cal["sbcklf"]["fuzzy_k1_peaks"] == list(ref_peaks)  # undone
            seen["after_bad"] = core._standby
        if k == 990 and change:
            good = download(core, address_of(core, peaks), struct.pack("<3d", 30.0, 45.0, 70.0))
            assert good == b"\xff"
            assert core.controller.name == "bc"
        if k == 1000:
            seen["restored"] = clear_building_nothing(core, monkeypatch)

    run = lockstep("sbcklf", injects=["estimator-drift=40@0.6:0.95"], duration=1.2, on_tick=on_tick)
    run.core.builder.close()
    assert STATE_DEGRADED in run.state[:1000]
    assert run.controller[999] == "bc" and run.controller[-1] == "sbcklf"
    assert set(run.state[1001:]) == {STATE_NORMAL}
    assert np.abs(run.true_deg[-100:] - run.target_deg[-100:]).max() < 2.0    # tracking again
    if not change:           # the one the fallback replaced, re-initialised: nothing is built
        assert seen["restored"] is seen["primary"]
        assert seen["restored"].tuner.config.k1_peaks == ref_peaks
    else:                    # the refused set left it parked as it was; the good one replaced it
        assert seen["after_bad"] is seen["primary"]
        assert seen["restored"] is not seen["primary"]
        assert seen["restored"].tuner.config.k1_peaks == (30.0, 45.0, 70.0)


def test_p1631_hands_over_to_the_fallback_standing_by_and_builds_nothing(monkeypatch):
    # a fuzzy fallback (stbc: its gain map takes tens of ms to build, longer than a step): the
    # hand-over at P1631 builds nothing in the node's thread (ecu.node.core.make raises from
    # 0.5 s on); the stbc that takes over is the one that stood by since the start
    import ecu.node.core as core_module
    seen = {}

    def no_build(*args, **kwargs):
        raise AssertionError("P1631 built a controller in the node's thread")

    def on_tick(k, core):
        if k == 500:
            seen["standby"] = core._standby
            monkeypatch.setattr(core_module, "make", no_build)

    run = lockstep("sbcklf", injects=["estimator-drift=40@0.6"], duration=1.2, on_tick=on_tick,
                   overrides={"monitoring.fallback_controller": "stbc"})
    monkeypatch.undo()
    assert STATE_DEGRADED in run.state and run.core.dtcs.failed("P1631")
    assert run.controller[499] == "sbcklf" and run.controller[-1] == "stbc"
    assert run.core.controller is seen["standby"]


def test_a_clear_without_a_measurement_brings_the_parked_primary_back_unbuilt(monkeypatch):
    # frames lost just before the clear (no measurement: EcuCore._tps_arrival's z = NaN): the
    # primary the fallback replaced comes back, no controller is built in the node's thread,
    # and the next measurement re-initialises it
    seen = {}

    def on_tick(k, core):
        if k == 500:
            seen["primary"] = core.controller
        if k == 1000:
            core.z = math.nan
            seen["restored"] = clear_building_nothing(core, monkeypatch)

    run = lockstep("sbcklf", injects=["estimator-drift=40@0.6:0.95"], duration=1.2, on_tick=on_tick)
    assert run.controller[999] == "bc" and run.controller[-1] == "sbcklf"
    assert seen["restored"] is seen["primary"]
    assert set(run.state[1001:]) == {STATE_NORMAL}
    assert np.abs(run.true_deg[-100:] - run.target_deg[-100:]).max() < 2.0    # tracking again


@pytest.mark.parametrize("name", ["pid", "fuzzy-pid-ff", "bc", "stbc", "kf-stbc", "sbcklf", "sbcklf-ma"])
def test_a_controller_reset_after_running_steps_as_one_built_afresh(name):
    # what lets a clear bring the parked primary back instead of building it in the node's
    # thread: reset(z) leaves no state of the run before it (filter, window, observer,
    # integrators, the velocity filter), so the two give the same voltages to the bit
    cal = calibration.load()
    rng = np.random.default_rng(5)
    used, fresh = make(name, cal, DT), make(name, cal, DT)
    used.reset(0.3)
    t = np.arange(600) * DT
    r = 0.5 + 0.3 * np.sin(2 * np.pi * 2.0 * t)
    for k in range(600):                                   # a run, with noise and a moving target
        used.step(r[k] + rng.normal(0.0, 0.02), r[k], 0.0, 0.0, 13.5)
    z0 = 0.62
    used.reset(z0)
    fresh.reset(z0)
    z = z0 + np.cumsum(rng.normal(0.0, 0.003, 400))
    a = [used.step(z[k], 0.8, 0.0, 0.0, 13.5) for k in range(400)]
    b = [fresh.step(z[k], 0.8, 0.0, 0.0, 13.5) for k in range(400)]
    assert a == b
    assert used.estimate == fresh.estimate and used.velocity == fresh.velocity


# -- no false trips ------------------------------------------------------------------------------

CONTROLLERS = ("pid", "fuzzy-pid-ff", "bc", "stbc", "kf-stbc", "sbcklf", "sbcklf-ma")


@pytest.fixture(scope="module")
def fast():
    from bench import fastpath

    fastpath.warm_up()
    return fastpath


@pytest.mark.parametrize("plant", ["bench", "nominal"])
def test_default_experiment_runs_raise_no_monitor_fault(fast, plant):
    # seed 0, bimodal 1 deg (etc-bench's defaults), every controller on test 1, test 2 and the
    # step as the experiment runs them (the paper's protocol on test 1), on both plants: the
    # bench unit (the default, with its sensor errors) and the nominal model. On the compiled
    # path, which runs the node's monitor_step (tests/test_sweep.py: equal to the node code step
    # for step); a run the monitor would act on is flagged or limps
    from bench.paper import with_protocol
    from plant import units

    cal = calibration.load()
    params = units.load(plant).params
    for test in ("test1", "test2", "step"):
        inp = fast.prepare(scenarios.get(test), params, 0, "bimodal", 1.0, cal, DT, builtin=True)
        for c in CONTROLLERS:
            run = fast.run_controller(fast.compiled_controller(c, with_protocol(c, test, {})), inp)
            assert run.flags == 0 and run.limp_steps == 0 and not run.limp_home, (c, test)


def test_a_seeded_sweep_sample_trips_only_where_the_valve_or_the_estimate_is_really_off(fast):
    # 8 variants of seed 0 (the README's sweep, 20 % spread of every Table 1 parameter, 9-16 V,
    # six noise models) x 7 controllers x 8 s of test 1, compiled (with the node's reactions:
    # re-initialisation, the fallback). Judged against the TRUTH, which the monitor never sees:
    # a limp-home needs the true valve outside the band (test_monitoring_e2e.out_of_band), an
    # estimator event the estimate more than 3 deg (the bound, 3 x 1 deg) off the true angle
    # in the 96 steps before it (3 of the monitor's 32-step windows). (500 variants:
    # docs/monitoring.md.)
    from bench import sweep
    from bench.variants import draw
    from test_monitoring_e2e import out_of_band

    cal = calibration.load()
    sc = sweep.scenario_for("test1", 8.0)
    for i in range(8):
        v = draw(0, i)
        inp = fast.prepare(sc, v.params(), v.seed, v.noise, v.noise_level_deg, cal, DT, builtin=True)
        for c in CONTROLLERS:
            run = fast.run_controller(fast.compiled_controller(c), inp)
            assert run.flags == 0, (i, c)
            first = run.first_reset_tick if run.estimator_resets else inp.n
            est_err = np.abs(run.est_deg - run.true_deg)[max(0, first - 96):first].max()
            if run.estimator_resets:
                assert est_err > 3.0, (i, c, est_err)
            if run.limp_steps:
                state = np.where(np.arange(inp.n) < inp.n - run.limp_steps, 1, 3)
                assert out_of_band(run.true_deg, run.target_deg, state).any(), (i, c)


def test_a_bad_injection_is_a_one_line_error_of_ecu_and_etc_bench():
    import subprocess
    import sys

    for cmd in (["ecu", "--inject", "gain-scale"], ["bench", "run", "--inject", "overrun=2"]):
        proc = subprocess.run([sys.executable, "-m", *cmd], capture_output=True, text=True, timeout=60)
        assert proc.returncode != 0 and "Traceback" not in proc.stderr
        lines = [ln for ln in proc.stderr.splitlines() if "error" in ln]
        assert len(lines) == 1 and ("needs a value" in lines[0] or "unknown injection" in lines[0]), proc.stderr


def test_monitor_sweep_records_where_and_why(fast, tmp_path):
    from bench import monitor_sweep
    from ecu import calibration

    # a Kalman filter that trusts its model fully (accel_psd 1) on sample 0 of seed 0, a unit
    # the model does not match: its estimate leaves the truth by more than 3 deg
    path = tmp_path / "kf-trusting.toml"
    path.write_text(calibration.dump(calibration.load(overrides={"kf.accel_psd": "1.0"})))
    recs = monitor_sweep.run_samples([0], 0, str(path))
    assert len(recs) == 2 * len(CONTROLLERS)
    acted = [r for r in recs if r["fired"]]
    assert acted and {r["controller"] for r in acted} == {"kf-stbc"}
    assert all(set(r["fired"]) <= {"P1630", "P1631"} and r["estimate_error_max_deg"] > 3.0
               and monitor_sweep.explained(r) for r in acted)
    # the same run on the node code: the same P1630s at the same steps, and the monitor's own
    # mean of (estimate - z) is the split into (estimate - true) - (z - true) rebuilt outside it
    r = acted[0]
    node = monitor_sweep.node_rerun(r, 0, str(path))
    assert node["resets"] == r["estimator_resets"] and node["events"][0][0] == r["p1630_first_step"]
    assert node["state"] == ("Degraded" if "P1631" in r["fired"] else "Normal")
    for _, mz, mt, mzt, _, _ in node["events"]:
        assert abs(mz - (mt - mzt)) < 1e-9 and abs(mz) > 2.0


def test_monitor_sweep_mistakes_are_one_line_errors_before_any_run(tmp_path, capsys, monkeypatch):
    # python -m bench.monitor_sweep: a missing --calibration or a negative --seed was a worker's
    # traceback, an etc-bench sweep.json as --records a KeyError traceback, and a --json folder a
    # traceback after the whole sweep, its records lost
    import json

    from bench import monitor_sweep

    monkeypatch.setattr(monitor_sweep, "_task", lambda chunk: pytest.fail("a sample was run"))
    sweep_json = tmp_path / "sweep.json"
    sweep_json.write_text(json.dumps([{"sample": 0, "controller": "pid", "test": "test1", "rms_deg": 0.5}]))
    for args, needle in ((["--calibration", str(tmp_path / "none.toml")], "calibration file not found"),
                         (["--seed", "-1"], "sweep seed must be a non-negative integer, got -1"),
                         (["--n", "0"], "--n must be at least 1, got 0"),
                         (["--n", "1000000000"], "--n must be at most 100000 variants"),
                         (["--json", str(tmp_path)], f"--json {tmp_path}: is a folder, not a file"),
                         (["--records", str(sweep_json)], "not the records of python -m bench.monitor_sweep --json"),
                         (["--records", str(sweep_json), "--json", str(sweep_json)], "the same file")):
        assert monitor_sweep.main(["--n", "2", *args]) == 1, args
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith("python -m bench.monitor_sweep: error: ") and needle in err, err


@pytest.mark.parametrize("controller", ["bc", "stbc", "sbcklf"])
@pytest.mark.parametrize("scale", [3.0, 0.5, -1.0])
def test_gain_scale_is_the_gains_times_k_at_every_step(controller, scale):
    # `--inject gain-scale=K` is the controller's gains times K: for bc the same law as a
    # calibration with k1, k2 times K, at every step (it once compounded, K^n after n steps);
    # for the self-tuning laws the map's gains times K, reported as the gains in use
    cal = calibration.load()
    k1, k2 = cal["bc"]["k1"], cal["bc"]["k2"]
    # (the calibration refuses gains <= 0, so K < 0 is checked on the gains alone)
    by_cal = controller == "bc" and scale > 0
    ref_cal = calibration.load(overrides={"bc.k1": str(scale * k1), "bc.k2": str(scale * k2)}) if by_cal else cal
    a, ref = make(controller, cal, DT), make(controller, ref_cal, DT)
    a.gain_scale = scale
    rng = np.random.default_rng(3)
    z0 = math.radians(12.0)
    a.reset(z0)
    ref.reset(z0)
    for k in range(400):
        r = math.radians(12.0 + 20.0 * min(1.0, k / 200.0))
        z = z0 + 0.3 * (r - z0) + math.radians(0.5) * rng.standard_normal()
        u = a.step(z, r, 0.0, 0.0, 12.0)
        u_ref = ref.step(z, r, 0.0, 0.0, 12.0)
        if controller == "bc":
            assert (a.k1_used, a.k2_used) == (scale * k1, scale * k2), k
            assert (a.k1, a.k2) == (k1, k2)                                  # the calibrated gains kept
            if by_cal:
                assert u == u_ref, k
        else:
            assert a.k1_used == pytest.approx(scale * ref.k1_used, rel=1e-12)
            assert a.k2_used == pytest.approx(scale * ref.k2_used, rel=1e-12)
