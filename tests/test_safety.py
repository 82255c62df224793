"""The safety monitor and the state machine, in one process: PlantSim with injected faults and
EcuCore exchanging encoded frames (as bench.inprocess does), plus hand-made frame sequences
and a simulated clock for the timeouts. Reaction times are counted in control steps (1 ms)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy import stats

import dbc
from dbc.e2e_sm import SM_INIT, SM_INVALID, SM_VALID
from dbc.transfer import ADC_LSB_V, app_positions, app_voltages, tps_angles_deg, tps_voltages
from ecu import calibration
from ecu.diagnostics.dtc import CDTC, TF, TFTOC, dtc_code
from ecu.node import SAFE_COMMAND, EcuCore
from ecu.diagnostics.safety import (STATE_DEGRADED, STATE_INIT, STATE_LIMP_HOME, STATE_NORMAL, SafetyConfig)
from bench.inprocess import lockstep
from plant import scenarios
from plant.faults import parse_fault
from plant.node import PlantSim
from plant.params import ThrottleParams
from plant.sensors import DEFAULT_PEDAL_ELECTRICAL_RMS_V, PedalSensor

from support import CODEC, dithered, dithered_app, make_core

TPS_ID, PEDAL_ID, SUPPLY_ID = (CODEC.spec(n).frame_id for n in (dbc.TPS, dbc.PEDAL, dbc.SUPPLY))
STREAMS = {TPS_ID: dbc.TPS, PEDAL_ID: dbc.PEDAL, SUPPLY_ID: dbc.SUPPLY}     # the ECU's E2E state machines
DT = 1e-3
PEDAL_EVERY = dbc.cycle_ticks(dbc.PEDAL, DT)      # control steps per ETC_PEDAL frame (2)
SUPPLY_EVERY = dbc.cycle_ticks(dbc.SUPPLY, DT)    # and per ETC_SUPPLY frame (10)


def new_core(controller="pid", overrides=None) -> EcuCore:
    return make_core(controller, overrides, DT)


@dataclasses.dataclass
class Run:
    core: EcuCore
    t: np.ndarray
    true_deg: np.ndarray
    state: np.ndarray
    dtc_count: np.ndarray
    target_deg: np.ndarray
    duty: np.ndarray
    enable: np.ndarray
    tracks: np.ndarray
    #: the E2E state machine's state after each frame of a stream (dbc.TPS, ...), with ``bus``
    e2e: dict = dataclasses.field(default_factory=dict)

    def first(self, mask) -> float | None:
        idx = np.nonzero(mask)[0]
        return float(self.t[idx[0]]) if len(idx) else None

    def confirmed(self) -> set[str]:
        return {dtc_code(n) for n, _ in self.core.dtcs.by_status_mask(CDTC)}


def simulate(faults=(), controller="pid", scenario="step", duration=1.2, seed=1, on_tick=None,
             overrides=None, plant_set=None, noise_rms_deg=1.0, tps_wrap=None, bus=None) -> Run:
    """Lockstep in one process (bench.inprocess.lockstep), the frames encoded and decoded as on
    the bus (the crc fault included). ``bus(k, frame_id, data)``: the frames that reach the ECU
    in place of the plant's frame ``data`` at tick k (:class:`OnTheBus`; a tick none of whose
    frames the ECU answers has no row)."""
    core = new_core(controller, overrides)
    sc = scenario if isinstance(scenario, scenarios.Scenario) else scenarios.get(scenario)
    sc = dataclasses.replace(sc, duration_s=duration)
    sim = PlantSim(sc, ThrottleParams().with_overrides(plant_set or {}), seed=seed, dt=DT,
                   noise_rms_deg=noise_rms_deg, faults=[parse_fault(f) for f in faults])
    if tps_wrap is not None:                              # a sensor fault the plant has no option for
        sim.tps = tps_wrap(sim.tps)
    front = core if bus is None else OnTheBus(core, bus)

    def before(k, _):
        front.k = k
        if on_tick is not None:
            on_tick(k, core)
    rows = [(tick.k * DT, tick.true_deg, tick.status["EcuState"], tick.status["ActiveDtcCount"],
             tick.status["TargetAngle_deg"], tick.cmd["DutyCycle_pct"], tick.cmd["MotorEnable"], core.monitor.tracks)
            for tick in lockstep(front, sim, CODEC, before=before) if tick.status is not None]
    a = np.array(rows)
    return Run(core, *(a[:, i] for i in range(a.shape[1])), e2e=front.e2e if bus is not None else {})


class OnTheBus:
    """The ECU behind a bus that changes what the plant sends: ``frames(k, frame_id, data)``
    gives the frames (data) that reach the core in place of each of the plant's, in order.
    bench.inprocess.lockstep talks to it as to the core."""

    def __init__(self, core: EcuCore, frames):
        self.core, self.frames, self.k = core, frames, 0
        self.e2e = {name: [] for name in STREAMS.values()}

    def handle(self, frame_id, data):
        out = []
        for d in self.frames(self.k, frame_id, data):
            out += self.core.handle(frame_id, d)
            if frame_id in STREAMS:
                self.e2e[STREAMS[frame_id]].append(self.core.e2e_state(STREAMS[frame_id]))
        return out

    def encode(self, *args):
        return self.core.encode(*args)


def ticks(seconds: float) -> int:
    return int(round(seconds / DT))


# -- healthy --------------------------------------------------------------------------------

@pytest.mark.parametrize("controller", ["pid", "sbcklf"])
def test_healthy_run_sets_no_dtc_and_stays_normal(controller):
    run = simulate(controller=controller)
    assert set(run.state) == {STATE_NORMAL}
    assert run.confirmed() == set() and run.dtc_count.max() == 0
    assert set(run.tracks) == {3}
    assert {run.core.e2e_state(m) for m in (dbc.TPS, dbc.PEDAL, dbc.SUPPLY)} == {SM_VALID}
    assert run.core.faults.total() == 0                          # not one E2E verdict but OK


# -- TPS ------------------------------------------------------------------------------------

def test_tps2_drift_degrades_on_track_1_within_p2135_debounce():
    run = simulate(["tps2-drift=5.0@0.8"])
    n = run.core.dtcs.config("P2135").confirm_count
    t = run.first(run.state == STATE_DEGRADED)
    # P2135 fails from the first drifted sample (tick 800) and qualifies on the n-th
    assert t == pytest.approx(0.8 + (n - 1) * DT)
    assert run.confirmed() == {"P2135"}
    after = run.t >= t
    assert set(run.state[after]) == {STATE_DEGRADED}           # latched for the operation cycle
    assert set(run.tracks[after]) == {1}                       # TPS1 kept, TPS2 blamed
    assert run.target_deg[after].max() <= 30.0 + 1e-9          # the degraded limit
    settled = run.t > t + 0.3
    assert np.abs(run.true_deg[settled] - 30.0).max() < 2.0    # and it still controls, on TPS1
    assert run.enable[after].min() == 1


@pytest.mark.parametrize("fault, dtc, kept", [("tps1-stuck=0.0@0.8", "P0122", 2), ("tps1-stuck=5.0@0.8", "P0123", 2),
                                              ("tps2-stuck=0.0@0.8", "P0222", 1), ("tps2-stuck=5.0@0.8", "P0223", 1)])
def test_track_out_of_range_degrades_on_the_other(fault, dtc, kept):
    run = simulate([fault])
    n = run.core.dtcs.config(dtc).confirm_count
    assert run.first(run.state == STATE_DEGRADED) == pytest.approx(0.8 + (n - 1) * DT)
    assert run.confirmed() == {dtc}
    assert set(run.tracks[run.t >= 0.8]) == {kept}            # never used from its first bad sample


@pytest.mark.parametrize("fault, dtc, kept", [("tps1-stuck@0.3", "P0121", 2), ("tps2-stuck@0.3", "P0221", 1)])
def test_frozen_track_is_found_while_the_valve_rests(fault, dtc, kept):
    # frozen at its reading at 0.3 s (20 deg plus that sample's noise): out after the frozen
    # debounce (before P0121/P0221, P2135 found it once the step to 50 deg at 0.5 s separated
    # the tracks); the step then runs Degraded on the live track, no P2135 on top (the frozen
    # track is out already)
    run = simulate([fault])
    assert run.confirmed() == {dtc}
    t = run.first(run.state == STATE_DEGRADED)
    assert t == pytest.approx(0.3 + run.core.dtcs.config(dtc).confirm_count * DT)
    assert set(run.state[run.t >= t]) == {STATE_DEGRADED}
    assert set(run.tracks[run.t >= t]) == {kept}
    assert np.abs(run.true_deg[run.t > 0.8] - 30.0).max() < 2.0    # the Degraded limit, on the live track


@pytest.mark.parametrize("controller", ["sbcklf", "bc", "fuzzy-pid-ff"])
@pytest.mark.parametrize("at, offset", [("0.3", 5.0), ("0.52", 5.0), ("1.0", -4.0)])
def test_p2135_never_keeps_the_wrong_track(controller, at, offset):
    """At rest, during the step and after it: TPS2 is blamed, or the ECU cannot tell and goes
    to limp-home; never does it drive on the drifted track."""
    run = simulate([f"tps2-drift={offset}@{at}"], controller=controller, duration=1.2)
    assert "P2135" in run.confirmed()
    assert 2 not in set(run.tracks[run.t > float(at) + 0.02]) or run.state[-1] == STATE_LIMP_HOME
    assert run.state[-1] in (STATE_DEGRADED, STATE_LIMP_HOME)


class _IntermittentTrack2:
    """The plant's TPS with track 2 reading ``offset_deg`` too far open from ``start_s`` on, in
    every frame but one in ``period`` (an intermittent contact that is bad most of the time):
    the frames that agree keep the per-frame disagreement from ever making P2135's 10 in a
    row. One read per tick (PlantSim.frames)."""

    def __init__(self, tps, start_s, offset_deg, period):
        object.__setattr__(self, "_inner", tps)
        object.__setattr__(self, "_on", lambda k: k * DT >= start_s and k % period != 0)
        object.__setattr__(self, "_offset", offset_deg)
        object.__setattr__(self, "_k", 0)

    def __getattr__(self, name):
        return getattr(self._inner, name)

    def read(self, angle_deg):
        self._inner.track2_offset_deg = self._offset if self._on(self._k) else 0.0
        object.__setattr__(self, "_k", self._k + 1)
        return self._inner.read(angle_deg)


@pytest.mark.parametrize("controller", ["pid", "sbcklf"])
@pytest.mark.parametrize("offset, period", [(20.0, 10), (20.0, 5), (6.0, 10)])
def test_an_intermittent_track_off_in_most_frames_is_p2135_and_never_normal_off_target(controller, offset, period):
    """Track 2 off by ``offset`` in all but one frame in ``period`` from 0.8 s (the step's 50
    deg held). The ECU's measurement, the mean of the tracks, is off by offset / 2 in those
    frames, (period - 1) / period x offset / 2 on average (9 deg for 20 deg at 9 in 10), and the
    loop puts the valve there: before, the agreeing frame reset P2135's debounce, and the ECU
    stayed Normal, no DTC, the true valve 8-9 deg off the target to the end. Judged on the
    plant's truth: P2135, TPS2 blamed (Degraded on TPS1, which reads right), and while Normal
    the valve never more than the static band (5 deg) off the target. By hand (weight 1/10,
    limit 2 deg): the frame test fails from the first bad frame (0.801 s; 0.8 s is a good one);
    the mean after the first 9 bad frames is offset (1 - 0.9^9) = 0.61 offset (3.7 deg for 6
    deg), 0.9 of it after the good frame that follows (3.3 deg > 2, and more after each cycle),
    so from 0.801 s the test fails in every frame and P2135 confirms at its 10th, 0.810 s."""
    run = simulate(controller=controller, duration=1.2,
                   tps_wrap=lambda tps: _IntermittentTrack2(tps, 0.8, offset, period))
    n = run.core.dtcs.config("P2135").confirm_count
    assert "P2135" in run.confirmed()
    t = run.first(run.state != STATE_NORMAL)
    assert 0.8 < t <= 0.8 + (n + 4) * DT
    after = run.t >= t
    assert set(run.state[after]) == {STATE_DEGRADED} and set(run.tracks[after]) == {1}
    normal = (run.state == STATE_NORMAL) & (run.t > 0.7)       # the step's 50 deg settled
    assert np.abs(run.true_deg[normal] - run.target_deg[normal]).max() < 5.0
    assert np.abs(run.true_deg[run.t > t + 0.3] - 30.0).max() < 2.0    # on TPS1, Degraded's limit


def test_the_plant_fault_tps2_intermittent_offsets_track_2_in_9_frames_of_10_and_is_p2135():
    """``plant --fault tps2-intermittent=20@0.8``: the plant's track 2 reads 20 deg too far open
    at every tick from 0.8 s but those with k mod 10 = 0 (checked on the plant's own frames,
    decoded by the bus contract's transfer, against the true angle), and the ECU (sbcklf) sets
    P2135 at its 10th failing frame, 0.810 s (0.800 s agrees), and runs Degraded on TPS1."""
    sim = PlantSim(dataclasses.replace(scenarios.get("step"), duration_s=0.9), ThrottleParams(), seed=1, dt=DT,
                   faults=[parse_fault("tps2-intermittent=20@0.8")])
    for k in range(790, 830):
        frames = dict(sim.frames(k))
        a1, a2 = tps_angles_deg(frames[dbc.TPS]["TPS1_Voltage"], frames[dbc.TPS]["TPS2_Voltage"])
        expected = 20.0 if k >= 800 and k % 10 else 0.0
        assert a2 - a1 == pytest.approx(expected, abs=0.5), k
    run = simulate(["tps2-intermittent=20@0.8"], controller="sbcklf")
    assert run.confirmed() == {"P2135"}
    assert run.first(run.state != STATE_NORMAL) == pytest.approx(0.810)
    assert set(run.tracks[run.t >= 0.810]) == {1} and set(run.state[run.t >= 0.810]) == {STATE_DEGRADED}


def test_the_tps_correlation_test_fails_on_the_frame_or_on_the_mean_by_hand():
    """tps_correlation against a hand recursion (weight 0.1, limit 2 deg): 20 deg apart fails in
    that frame and leaves the mean at 2.0 (not beyond); a frame that agrees passes, 1.8; 20 deg
    apart again, 1.8 + 0.1 (20 - 1.8) = 3.62; agreeing frames then fail on the mean while
    3.62 x 0.9^j > 2, j <= 5 (2.14), and pass from the 6th (1.92). The node's function and the
    compiled one agree."""
    from ecu import fast
    from ecu.diagnostics.safety import tps_correlation
    r = math.radians
    for check in (tps_correlation, fast._tps_correlation):
        m, failed = check(0.0, r(40.0), r(20.0), 0.1, r(2.0))
        assert failed and math.degrees(m) == pytest.approx(2.0)
        m, failed = check(m, r(30.0), r(30.0), 0.1, r(2.0))
        assert not failed and math.degrees(m) == pytest.approx(1.8)      # 2 x 0.9: not beyond
        m, _ = check(m, r(40.0), r(20.0), 0.1, r(2.0))
        assert math.degrees(m) == pytest.approx(3.62)
        results = []
        for _ in range(7):
            m, failed = check(m, r(30.0), r(30.0), 0.1, r(2.0))
            results.append(failed)
        assert results == [True] * 5 + [False] * 2                      # 3.62 x 0.9^j > 2 for j <= 5
        assert math.degrees(m) == pytest.approx(3.62 * 0.9 ** 7)


@pytest.mark.parametrize("controller", ["pid", "sbcklf"])
def test_both_tracks_frozen_in_range_is_limp_home_within_the_frozen_debounce(controller):
    """A reviewer's case: both tracks frozen at their reading at 0.8 s, after the step to 50 deg.
    They agree, they are in range, and they sit at the target, so neither P2135 nor the tracking
    checks see anything; before P0121/P0221 the ECU stayed Normal while the valve ran to the
    wide-open stop (90 deg with pid, 83 deg with sbcklf). A healthy track carries tens of ADC
    codes of noise (1 deg RMS common, 0.05 deg per track; one code is 0.0275 deg): the same
    code twice in a row is a frozen track.

    Debounce written out: the frame of tick 800 carries the frozen value (the reading at START),
    ticks 801.. repeat it, one failed check each; the n-th failed check (tick 800 + n) confirms,
    and that step already has no track left: LimpHome, motor off, at tick 800 + n."""
    run = simulate(["tps1-stuck@0.8", "tps2-stuck@0.8"], controller=controller, duration=1.5)
    t = run.first(run.state == STATE_LIMP_HOME)
    assert t is not None, f"Normal to the end, the valve at {run.true_deg[-1]:.1f} deg"
    n = run.core.dtcs.config("P0121").confirm_count
    assert n == run.core.dtcs.config("P0221").confirm_count == 20
    assert t == pytest.approx(0.8 + n * DT)
    assert set(run.state[run.t < t]) == {STATE_NORMAL}
    assert run.confirmed() == {"P0121", "P0221"}
    limp = run.t >= t
    assert set(run.state[limp]) == {STATE_LIMP_HOME}              # latched for the operation cycle
    assert run.enable[limp].max() == 0 and np.abs(run.duty[limp]).max() == 0.0
    # blind for 20 ms: pid's proportional term acts on the frozen sample's noise at once
    # (6.3 deg away at the limp-home step on this seed, sbcklf 0.8 deg), then the spring takes over
    assert np.abs(run.true_deg[(run.t >= 0.8) & (run.t < t)] - 50.0).max() < 10.0
    assert abs(run.true_deg[-1] - 12.0) < 1.5                     # the spring: limp-home position


def test_one_frozen_track_degrades_on_the_other_even_where_the_two_agree():
    # tps2 frozen while the valve rests at 50 deg: the live track's noise keeps it within
    # 2 deg of the frozen value (no P2135), and P0221 takes the frozen one out
    run = simulate(["tps2-stuck@0.8"], duration=1.2)
    t = run.first(run.state == STATE_DEGRADED)
    n = run.core.dtcs.config("P0221").confirm_count
    assert t == pytest.approx(0.8 + n * DT)
    assert run.confirmed() == {"P0221"}
    assert set(run.tracks[run.t >= t]) == {1}


def test_the_frozen_track_debounce_is_a_calibration():
    # a sensor bridge whose ADC holds its code at rest longer than the plant's sensors needs a
    # longer count: [safety] debounce_P0221 (as every DTC's), here 45 frames written out
    # (both tracks frozen, so that no P2135 comes first)
    run = simulate(["tps1-stuck@0.8", "tps2-stuck@0.8"], duration=1.2,
                   overrides={"safety.debounce_P0121": "[45, 50]", "safety.debounce_P0221": "[45, 50]"})
    assert run.core.dtcs.config("P0121").confirm_count == run.core.dtcs.config("P0221").confirm_count == 45
    assert run.first(run.state == STATE_LIMP_HOME) == pytest.approx(0.8 + 45 * DT)
    assert run.confirmed() == {"P0121", "P0221"}


@pytest.mark.parametrize("controller", ["pid", "sbcklf"])
def test_healthy_tracks_never_repeat_a_code_for_the_frozen_debounce(controller):
    # the bound behind P0121/P0221's 20 frames, on the quietest sensor the plant has: no common
    # noise at all, only the 0.05 deg electrical noise per track (1.8 codes RMS); two
    # successive codes of one track are equal with probability about 1 / (sqrt(2 pi) 2.55) =
    # 0.16, 20 in a row 1.2e-14 (the test above)
    run = simulate(controller=controller, noise_rms_deg=0.0)
    assert set(run.state) == {STATE_NORMAL} and run.confirmed() == set()
    for code in ("P0121", "P0221"):
        assert run.core.dtcs.status(code) == 0x00                  # tested, passed


def test_both_tracks_out_means_limp_home():
    run = simulate(["tps1-stuck=0.0@0.8", "tps2-stuck=0.0@0.8"])
    t = run.first(run.state == STATE_LIMP_HOME)
    assert t == pytest.approx(0.8)                            # no track left: no feedback at once
    assert run.confirmed() == {"P0122", "P0222"}
    limp = run.t >= t
    assert run.enable[limp].max() == 0 and np.abs(run.duty[limp]).max() == 0.0
    # the spring takes the valve to theta0 = 12 deg (limp-home position)
    assert abs(run.true_deg[-1] - 12.0) < 1.5


# -- pedal ----------------------------------------------------------------------------------

def test_pedal_drop_is_limp_home_and_u0108():
    run = simulate(["pedal-drop@0.8"])
    # the last pedal frame came one pedal cycle before 0.8 s (tick 798); 3 cycles (6 steps) later
    # the pedal is lost
    cycle = PEDAL_EVERY * DT
    t = run.first(run.state == STATE_LIMP_HOME)
    assert t == pytest.approx(0.8 - cycle + 3 * cycle)
    assert run.enable[run.t >= t].max() == 0
    assert run.confirmed() == {"U0108"}
    n = run.core.dtcs.config("U0108").confirm_count
    # U0108 confirmed n steps after the timeout: visible as the active count
    assert run.first(run.dtc_count > 0) == pytest.approx(t + (n - 1) * DT)


def test_pedal_recovery_waits_for_the_released_pedal(tmp_path):
    csv = tmp_path / "pedal.csv"
    # 30 % (27 deg) .. the frames drop 0.3-0.4 s .. released at 0.6 s .. 30 % again from 0.8 s
    csv.write_text("time_s,pedal\n0,0.3\n0.55,0.3\n0.6,0.0\n0.75,0.0\n0.8,0.3\n")
    run = simulate(["pedal-drop@0.3:0.4"], scenario=scenarios.get(str(csv)), duration=1.0)
    limp = run.state == STATE_LIMP_HOME
    cycle = PEDAL_EVERY * DT
    assert run.first(limp) == pytest.approx(0.3 - cycle + 3 * cycle)
    back = run.first((run.t > 0.4) & (run.state == STATE_NORMAL))
    # not at 0.4 s, with the pedal at 30 %: at the first pedal frame that reads released (<= 5 %
    # of travel), 0.6 - 0.05 * (0.05 / 0.3) = 0.5917 s on the release ramp, or one cycle later
    released = 0.6 - 0.05 * (0.05 / 0.3)
    assert released <= back <= released + cycle + DT
    assert set(run.state[(run.t >= back)]) == {STATE_NORMAL}


def test_pedal_tracks_disagreeing_degrade_on_the_lower_value():
    core = new_core()
    frames = FrameFeeder(core)
    v1, _ = app_voltages(0.5)
    _, v2 = app_voltages(0.2)                                 # APP2 says 20 %, APP1 50 %
    for k in range(60):
        if k % PEDAL_EVERY == 0:
            frames.pedal(v1, v2)
        frames.tps(20.0)
    assert core.dtcs.failed("P2138") and core.state == STATE_DEGRADED
    assert core.monitor.pedal_tracks == 3
    assert math.degrees(core.target.target) == pytest.approx(0.2 * 90.0, abs=0.5)


# -- a frozen pedal track (P2121, P2126) ----------------------------------------------------

def _code_probabilities(rms_codes: float, offset: float) -> np.ndarray:
    """p_j of a track whose noise-free voltage sits ``offset`` codes above a code centre (scipy)."""
    j = np.arange(-60, 61)
    return stats.norm.cdf((j + 0.5 - offset) / rms_codes) - stats.norm.cdf((j - 0.5 - offset) / rms_codes)


def _run_probability(repeats: int, rms: float, lsb: float = ADC_LSB_V) -> float:
    """N repeats in a row (N + 1 equal codes) at the worst position: max over the offset of
    sum_j p_j^(N+1) (ecu/diagnostics/safety.py's docstring); ``rms`` and ``lsb`` in one unit."""
    return max(float((_code_probabilities(rms / lsb, m) ** (repeats + 1)).sum())
               for m in np.linspace(0.0, 0.5, 26))


def test_the_frozen_tps_count_from_the_repeat_probability_checked_by_a_numpy_simulation():
    # P0121/P0221's 20 frames on the quietest TPS the plant has (no common noise, 0.05 deg of
    # electrical noise per track, 1.82 codes): the docstring's 1.2e-14 for 20 repeats (not the
    # product 0.15^20 = 5e-17 its text once gave), 8.6e-8 an hour at 1000 frames/s on two
    # tracks; the short runs checked against numpy's noise, rounded to the ADC code
    from plant.sensors import DEFAULT_TPS_ELECTRICAL_RMS_DEG as rms, TPS_LSB_DEG as lsb

    assert rms / lsb == pytest.approx(1.820, abs=1e-3)
    rng = np.random.default_rng(121)
    for offset in (0.0, 0.25, 0.5):
        codes = np.rint(offset + rng.normal(0.0, rms / lsb, 1_000_000))
        eq = codes[1:] == codes[:-1]
        p = _code_probabilities(rms / lsb, offset)
        for repeats in (1, 2, 3):
            seen = np.logical_and.reduce([eq[i:len(eq) - repeats + 1 + i] for i in range(repeats)]).mean()
            expected = float((p ** (repeats + 1)).sum())
            assert abs(seen - expected) < 5.0 * math.sqrt(expected * (repeats + 1) / 1_000_000)
    n = new_core().dtcs.config("P0121").confirm_count
    assert n == new_core().dtcs.config("P0221").confirm_count == 20
    assert _run_probability(n, rms, lsb) == pytest.approx(1.2e-14, rel=0.01)
    assert 2 * 3600.0 / DT * _run_probability(n, rms, lsb) == pytest.approx(8.6e-8, rel=0.01)
    assert _run_probability(1, rms, lsb) ** n < _run_probability(n, rms, lsb) / 100


def _longest_run(mask) -> int:
    best = run = 0
    for m in mask:
        run = run + 1 if m else 0
        best = max(best, run)
    return best


def test_the_frozen_pedal_count_from_the_repeat_probability_checked_by_a_numpy_simulation():
    # the bound behind P2121/P2126's count: 2 mV RMS per track is 1.638 codes; two successive
    # frames repeat with probability ~1 / (sqrt(2 pi) sqrt(2) 1.638) = 0.172, exactly
    # sum_j p_j^2 = 0.1696 at any position; N repeats in a row are sum_j p_j^(N+1), not 0.17^N
    # (a run of repeats sits on the likeliest code, p_max = 0.240). An independent simulation:
    # the noise drawn and rounded by numpy, 10^6 frames per track at the released stop, part
    # throttle and full travel (seeded), and the plant's own sensor at the released stop
    sigma = DEFAULT_PEDAL_ELECTRICAL_RMS_V / ADC_LSB_V
    assert sigma == pytest.approx(1.638, abs=1e-3)
    assert 1.0 / (math.sqrt(2.0 * math.pi) * math.sqrt(2.0) * sigma) == pytest.approx(0.172, abs=5e-4)
    rng = np.random.default_rng(2121)
    size = 1_000_000
    for pedal in (0.0, 0.37, 1.0):
        for v in app_voltages(pedal):
            codes = np.rint((v + rng.normal(0.0, DEFAULT_PEDAL_ELECTRICAL_RMS_V, size)) / ADC_LSB_V)
            p = _code_probabilities(sigma, v / ADC_LSB_V - round(v / ADC_LSB_V))
            assert p.max() == pytest.approx(0.235, abs=0.006) and (p ** 2).sum() == pytest.approx(0.1696, abs=1e-4)
            eq = codes[1:] == codes[:-1]
            for repeats in (1, 2, 3):
                seen = np.logical_and.reduce([eq[i:len(eq) - repeats + 1 + i] for i in range(repeats)]).mean()
                expected = float((p ** (repeats + 1)).sum())
                tolerance = 5.0 * math.sqrt(expected * (repeats + 1) / size)     # overlapping windows
                assert abs(seen - expected) < tolerance, (pedal, v, repeats, seen, expected)
                if repeats == 3:
                    assert seen > 1.3 * eq.mean() ** 3                    # the product understates it
    sensor = PedalSensor.from_seed(7)
    frames = np.array([sensor.read(0.0) for _ in range(200_000)])
    for track in (0, 1):
        seen = float(np.mean(frames[1:, track] == frames[:-1, track]))
        assert seen == pytest.approx(0.1696, abs=5.0 * math.sqrt(0.17 / 200_000))
    # with that model, the calibrated count: 500 frames/s on two tracks are 3.6e6 chances an
    # hour of a run starting; 30 frames (60 ms) give 2.2e-13 an hour, below 1e-9 down to
    # 1.51 mV (a quarter less noise); the TPS's 20 would be 3.6e-7 an hour here
    n = new_core().dtcs.config("P2121").confirm_count
    assert n == new_core().dtcs.config("P2126").confirm_count == 30
    chances = 2 * 3600.0 / (PEDAL_EVERY * DT)
    assert chances * _run_probability(n, DEFAULT_PEDAL_ELECTRICAL_RMS_V) == pytest.approx(2.15e-13, rel=0.02)
    assert chances * _run_probability(n, 1.51e-3) < 1e-9 < chances * _run_probability(n, 1.45e-3)
    assert chances * _run_probability(20, DEFAULT_PEDAL_ELECTRICAL_RMS_V) == pytest.approx(3.56e-7, rel=0.02)
    assert chances * _run_probability(25, DEFAULT_PEDAL_ELECTRICAL_RMS_V) < 1e-9


@pytest.mark.parametrize("track, code", [(1, "P2121"), (2, "P2126")])
def test_a_frozen_pedal_track_is_out_at_its_nth_repeat_and_not_before(track, code):
    # hand-made frames, the other track dithered as a healthy one: the frozen value is a code
    # no dithered frame carries, so its first frame is a pass and frames 1..n after it repeat
    # it, one failed check each; the n-th confirms: that track out, Degraded on the other
    core = new_core()
    f = FrameFeeder(core)
    n = core.dtcs.config(code).confirm_count
    v = app_voltages(0.3)
    stuck = v[track - 1] + 7 * ADC_LSB_V
    k = 0

    def pedal_frame(i, frozen_track):
        nonlocal k
        a = list(dithered_app(*v, i))
        if frozen_track:
            a[track - 1] = stuck
        for _ in range(PEDAL_EVERY):                   # the pedal frame, then its TPS frames
            if k % PEDAL_EVERY == 0:
                f.pedal(*a, dither=False)
            if k % SUPPLY_EVERY == 0:
                f.supply()
            f.tps(27.0)
            k += 1

    for i in range(20):
        pedal_frame(i, False)
    assert core.state == STATE_NORMAL and core.monitor.pedal_tracks == 3
    for i in range(n):                                 # the frozen value's first frame, n - 1 repeats
        pedal_frame(20 + i, True)
    assert core.dtcs.debounce(code) == n - 1 and not core.dtcs.failed(code)
    assert core.state == STATE_NORMAL and core.monitor.pedal_tracks == 3
    pedal_frame(20 + n, True)                          # the n-th repeat
    assert core.dtcs.failed(code) and core.state == STATE_DEGRADED
    assert core.monitor.pedal_tracks == 3 - track      # the other track
    for i in range(50):                                # latched for the operation cycle, no P2138 on top
        pedal_frame(21 + n + i, i < 10)
    assert core.state == STATE_DEGRADED and core.monitor.pedal_tracks == 3 - track
    assert {dtc_code(d) for d, s in core.dtcs.by_status_mask(TFTOC)} == {code}


def _confirm_tick(start_tick: int, track: int, n: int, seed: int = 1) -> int:
    """The tick at which a pedal track frozen at its reading of ``start_tick`` confirms its
    frozen DTC (``n`` repeats), counted by hand on the healthy plant's pedal frames of the same
    seed (the readings do not depend on the loop): n frames on, fewer by the frames just
    before ``start_tick`` that happened to read the same code (each of them a repeat already)."""
    sim = PlantSim(scenarios.get("step"), ThrottleParams(), seed=seed, dt=DT)
    frames = [(s["APP1_Voltage"], s["APP2_Voltage"]) for k in range(start_tick + 1)
              for name, s in sim.frames(k) if name == dbc.PEDAL]
    i0 = start_tick // PEDAL_EVERY
    before = 0
    while frames[i0 - 1 - before][track - 1] == frames[i0][track - 1]:
        before += 1
    return start_tick + PEDAL_EVERY * (n - before)


@pytest.mark.parametrize("fault, dtc, kept", [("app1-stuck@0.3", "P2121", 2), ("app2-stuck@0.3", "P2126", 1)])
def test_one_frozen_pedal_track_degrades_on_the_live_one(fault, dtc, kept):
    # frozen at its reading at 0.3 s (the pedal at the 20 deg position plus that frame's noise)
    # while the pedal rests: out after n repeats (n pedal frames, 2n ms); at the step to 50 deg
    # (0.5 s) the ECU follows the live track, Degraded (<= 30 deg). Before P2121/P2126 the step
    # set P2138, Degraded on the lower value: the frozen 20 deg
    run = simulate([fault], duration=1.2)
    n = run.core.dtcs.config(dtc).confirm_count
    t = run.first(run.state == STATE_DEGRADED)
    assert t == pytest.approx(_confirm_tick(300, 3 - kept, n) * DT)
    assert run.confirmed() == {dtc}
    assert set(run.state[run.t >= t]) == {STATE_DEGRADED}
    assert run.core.monitor.pedal_tracks == kept
    assert np.abs(run.true_deg[run.t > 0.9] - 30.0).max() < 2.0       # the live demand, limited


@pytest.mark.parametrize("controller", ["pid", "sbcklf"])
def test_a_frozen_pedal_is_a_lost_pedal_limp_home_at_the_nth_repeat(controller):
    """Both pedal tracks frozen at their readings at 0.8 s (the valve at its 50 deg target):
    they agree and are in range, so neither P2138 nor the range checks see anything, and the ECU
    drove on whatever the pedal had said last. Now, as a lost pedal, LimpHome, latched.

    Debounce written out: the pedal frame of tick 800 carries the frozen readings, those of
    ticks 802, 804, ... repeat them, one failed check per track each; the n-th repeat (tick
    800 + 2n) confirms, earlier for a track whose last readings before 800 happened to be the
    same code (_confirm_tick; on this seed APP2's reading of tick 798 is: Degraded on APP1 for
    one frame), and the step at which the second confirms has no pedal track left: LimpHome,
    motor off."""
    run = simulate(["pedal-stuck@0.8"], controller=controller, duration=1.5)
    n = run.core.dtcs.config("P2121").confirm_count
    first, second = sorted(_confirm_tick(800, track, n) for track in (1, 2))
    assert (first, second) == (800 + PEDAL_EVERY * (n - 1), 800 + PEDAL_EVERY * n)
    t = run.first(run.state == STATE_LIMP_HOME)
    assert t is not None, "Normal to the end"
    assert t == pytest.approx(second * DT)
    assert set(run.state[run.t < first * DT - 1e-9]) == {STATE_NORMAL}
    assert set(run.state[(run.t > first * DT - 1e-9) & (run.t < t)]) == {STATE_DEGRADED}
    assert run.confirmed() == {"P2121", "P2126"}
    limp = run.t >= t
    assert set(run.state[limp]) == {STATE_LIMP_HOME}                 # latched for the operation cycle
    assert run.enable[limp].max() == 0 and np.abs(run.duty[limp]).max() == 0.0
    assert abs(run.true_deg[-1] - 12.0) < 1.5                         # the spring: limp-home position
    # over UDS: both confirmed with the lamp (0x19 0x02), no pedal track in use (DID 0x0103)
    resp = run.core.diag_request(bytes.fromhex("190208"), 0.0)
    records = {dtc_code(int.from_bytes(resp[i:i + 3], "big")): resp[i + 3] for i in range(3, len(resp), 4)}
    assert set(records) == {"P2121", "P2126"} and all(s & CDTC and s & 0x80 for s in records.values())
    detail = run.core.diag_request(bytes.fromhex("220103"), 0.0)
    assert detail[:3] == bytes.fromhex("620103") and detail[4] == 0       # byte 1: pedal tracks in use


@pytest.mark.parametrize("pedal", [0.0, 0.5, 1.0])
def test_a_healthy_pedal_held_still_never_looks_frozen(pedal):
    # 100,000 frames (200 s) of the plant's pedal sensor held at one position, 0 being the
    # released stop with the foot off (no motion at all: the electrical noise alone), seeded,
    # into the monitor: P2121/P2126 tested and passed, never failed; the longest run of repeats
    # a fraction of the count (about 7 expected in 10^5 frames: 0.24^(L+1) 10^5 ~ 1)
    core = new_core()
    sensor = PedalSensor.from_seed(int(pedal * 10) + 40)
    frames = [sensor.read(pedal) for _ in range(100_000)]
    for v1, v2 in frames:
        core.monitor.pedal_frame(v1, v2)
    for code in ("P2121", "P2126"):
        assert core.dtcs.status(code) == 0x00                          # tested, passed, never failed
    a = np.array(frames)
    longest = max(_longest_run(a[1:, i] == a[:-1, i]) for i in (0, 1))
    assert 4 <= longest <= 12 < core.dtcs.config("P2121").confirm_count


@pytest.mark.parametrize("scenario", ["test1-quick", "test2-quick", "tune"])
@pytest.mark.parametrize("noise_rms_deg", [1.0, 0.0])
def test_the_scenarios_held_pedal_never_looks_frozen(scenario, noise_rms_deg):
    # the held segments are a constant demand, but the ADC still carries the pedal's electrical
    # noise: --noise-level is the TPS's common angle noise only, 0 leaves the pedal's 2 mV
    run = simulate(scenario=scenario, duration=scenarios.get(scenario).duration_s, seed=5,
                   noise_rms_deg=noise_rms_deg)
    assert run.confirmed() == set() and set(run.state) == {STATE_NORMAL}
    for code in ("P2121", "P2126"):
        assert run.core.dtcs.status(code) == 0x00


def test_the_compiled_path_flags_a_frozen_pedal_track_at_the_monitors_count_and_never_a_healthy_one():
    # ecu.fast.pedal_flags (the sweeps' pedal checks): a track repeating its code n times in a
    # row hands the run to the scalar path, n - 1 times does not, as the monitor confirms
    from bench import fastpath
    from ecu import fast

    ec = fast.ecu_constants(calibration.load(), DT)
    n = int(ec[0]["confirm_p2121"])
    assert (n, int(ec[0]["confirm_p2126"])) == (new_core().dtcs.config("P2121").confirm_count,
                                                new_core().dtcs.config("P2126").confirm_count)
    sensor = PedalSensor.from_seed(11)
    healthy = np.array([sensor.read(0.3) for _ in range(200)])
    assert fast.pedal_flags(ec, healthy[:, 0], healthy[:, 1]) == 0
    for track, code in ((0, "P2121"), (1, "P2126")):
        for repeats in (n - 1, n):
            a = healthy.copy()
            a[100:101 + repeats, track] = a[100, track]             # frame 100 and `repeats` equal ones
            a[99, track] = a[101 + repeats, track] = a[100, track] + 3 * ADC_LSB_V
            core = new_core()
            for v1, v2 in a:
                core.monitor.pedal_frame(v1, v2)
            qualified = bool(core.dtcs.status(code) & TFTOC)
            assert qualified == (repeats == n)
            assert fast.pedal_flags(ec, a[:, 0], a[:, 1]) == (fast.FLAG_PEDAL if qualified else 0)
    # and never a healthy pedal: bench.fastpath.prepare's pedal frames (the plant's kernels and
    # noise streams) of every scenario and ten seeds, so the sweeps stay on the compiled path
    cal = calibration.load()
    for name in scenarios.SCENARIOS:
        for seed in range(10):
            inp = fastpath.prepare(scenarios.get(name), ThrottleParams(), seed, "bimodal", 0.0, cal, builtin=True)
            assert inp.flags == 0, (name, seed)


# -- E2E ------------------------------------------------------------------------------------

def test_corrupted_tps_frames_limp_home_at_the_third():
    run = simulate(["crc@0.8"])
    assert run.first(run.state == STATE_LIMP_HOME) == pytest.approx(0.802)
    assert run.confirmed() == {"U0407"}
    assert run.core.faults.checksum == ticks(1.2 - 0.8)
    assert run.enable[run.t >= 0.802].max() == 0


def test_sporadic_crc_errors_are_bridged():
    run = simulate(["crc=0.1@0.3"])
    assert set(run.state) == {STATE_NORMAL} and run.confirmed() == set()
    assert run.core.faults.checksum == ticks(0.9) // 10
    settled = run.t > 0.8
    assert np.abs(run.true_deg[settled] - 50.0).max() < 2.0
    assert run.core.e2e_state(dbc.TPS) == SM_VALID            # one bad frame in ten: 9 OKs in the window


# -- the E2E state machine (dbc/e2e_sm.py) against a sender with the DBC but not the key ----
# The cores here run without SecOC, as on a bus without it: such a sender can put frames with
# valid CRCs and counters between the genuine ones. [safety] e2e_*: a window of 10 frames,
# VALID with 8 OKs, back from INVALID with 9 and no error.

def interleaved(name, mode, start_s, stop_s=math.inf, forge=dict):
    """The plant's frames of message ``name`` and, from tick ``start_s`` to ``stop_s``, an
    attacker's with each: ``ahead``, just before the genuine frame, with the counter it carries
    and ``forge(signals)`` of its data (the attacker's frame is new data, the genuine one comes
    REPEATED); ``behind``, just after it, with the genuine data and the counter before its own
    (WRONGSEQUENCE, and the next genuine frame, two counts ahead of it, OKSOMELOST: every
    other frame WRONGSEQUENCE, never two in a row)."""
    spec = CODEC.spec(name)
    first, last = ticks(start_s), (ticks(stop_s) if math.isfinite(stop_s) else math.inf)

    def frames(k, frame_id, data):
        if frame_id != spec.frame_id or not first <= k < last:
            return [data]
        values = CODEC.decode(frame_id, data)[1]
        counter = values[spec.counter_signal]
        signals = {n: values[n] for n, _, _ in spec.ranges}
        if mode == "ahead":
            return [CODEC.encode(name, forge(signals), counter), data]
        return [data, CODEC.encode(name, signals, counter - 1)]
    return frames


def tps_offset(v, deg=1.5):
    """The TPS frame's angle 1.5 deg off, both tracks agreeing: within every plausibility
    bound (P2135, P2119's band), so nothing but the E2E supervision can see it."""
    angle = 0.5 * sum(tps_angles_deg(v["TPS1_Voltage"], v["TPS2_Voltage"])) + deg
    return dict(zip(("TPS1_Voltage", "TPS2_Voltage"), tps_voltages(angle)))


def pedal_more(v):
    """10 % more pedal, both tracks agreeing."""
    return dict(zip(("APP1_Voltage", "APP2_Voltage"), app_voltages(min(1.0, app_positions(*v.values())[0] + 0.1))))


ATTACK_AT = 0.8
#: message, forged data ("ahead"), reaction (README: U0407 limp-home; U0408 as the pedal
#: timeout, limp-home; U0409 Degraded, 12 V assumed), its DTC
E2E_CASES = [(dbc.TPS, tps_offset, STATE_LIMP_HOME, "U0407"),
             (dbc.PEDAL, pedal_more, STATE_LIMP_HOME, "U0408"),
             (dbc.SUPPLY, lambda v: {"SupplyVoltage_V": 14.0}, STATE_DEGRADED, "U0409")]


@pytest.mark.parametrize("mode", ["ahead", "behind"])
@pytest.mark.parametrize("name, forge, reaction, code", E2E_CASES, ids=[c[0] for c in E2E_CASES])
def test_an_interleaved_sender_makes_the_stream_invalid_and_the_ecu_reacts(name, forge, reaction, code, mode):
    """Never three bad frames in a row, so the per-frame rules (tps_invalid_frames, the 3 / 10
    debounce) never act: before the state machine the ECU stayed Normal, on the attacker's data
    ("ahead"). With it the stream's window holds 5 OKs of 10 after the third bad verdict:
    INVALID, the data unused, the E2E DTC confirmed, the reaction of the README's table."""
    run = simulate(bus=interleaved(name, mode, ATTACK_AT, forge=forge), duration=1.1)
    every = {dbc.TPS: 1, dbc.PEDAL: PEDAL_EVERY, dbc.SUPPLY: SUPPLY_EVERY}[name]
    assert set(run.state[(run.t > 0.1) & (run.t < ATTACK_AT)]) == {STATE_NORMAL}
    t = run.first(run.state != STATE_NORMAL)
    # the window full of OKs: ahead O R O R O R, behind O W O W O W: 7 OKs at the 3rd bad
    # verdict, in the 3rd frame period of the attack; the step of that tick reacts (a
    # pedal or supply frame comes before the tick's TPS frame; a REPEATED TPS frame has no step
    # of its own, the next tick's does)
    assert t == pytest.approx(ATTACK_AT + 2 * every * DT + (DT if name == dbc.TPS and mode == "ahead" else 0.0))
    assert set(run.state[run.t >= t]) == {reaction}
    assert run.core.e2e_state(name) == SM_INVALID
    # (the intrusion detector sees the doubled frame rate, U1411, an event: no reaction; not
    # on ETC_TPS behind, whose forged frames are control steps of their own)
    assert run.confirmed() - {"U1411"} == {code}
    if name == dbc.SUPPLY:
        assert run.core.supply_V == 12.0                          # nominal_supply_V, not the forged 14 V
    else:
        assert run.enable[run.t >= t].max() == 0                  # limp-home: the bridge open


def test_the_tps_stream_is_valid_again_after_a_clean_window_and_the_ecu_normal():
    """Communication faults do not latch: the attack ends at 0.9 s, the window holds
    O R O R ... R; the 8th genuine frame after it leaves 9 OKs and a REPEATED, no error:
    VALID, and that frame's step is Normal again."""
    run = simulate(bus=interleaved(dbc.TPS, "ahead", ATTACK_AT, 0.9, forge=tps_offset), duration=1.1)
    assert run.first(run.state == STATE_LIMP_HOME) == pytest.approx(ATTACK_AT + 3 * DT)
    back = run.first((run.t > 0.9) & (run.state == STATE_NORMAL))
    assert back == pytest.approx(0.9 + 7 * DT)
    assert set(run.state[run.t >= back]) == {STATE_NORMAL}
    assert run.core.e2e_state(dbc.TPS) == SM_VALID


def test_frames_out_of_sequence_on_the_tps_id_are_no_time_for_the_pedal_timeout():
    """The pedal and supply timeouts are counted in control steps, one per ETC_TPS frame. A
    sender behind each genuine ETC_TPS frame (no SecOC) makes a step of every forged frame:
    with one pedal frame lost on the way (a realtime bus's jitter does the same, 7 steps between
    two pedal frames over udp_multicast) the pedal's 6 steps ran out, and after the attack the
    ECU stayed in limp-home until the driver released the pedal (the pedal-loss rule), with no
    DTC to say why. A frame out of sequence (WRONGSEQUENCE) is no tick of the sender's 1 ms
    cycle: it does not age the pedal or the supply, so the ECU is Normal again once the TPS
    stream's window is clean (README: "until the machine is VALID again")."""
    tps = interleaved(dbc.TPS, "behind", ATTACK_AT, 0.9)
    pedal_id, lost = CODEC.spec(dbc.PEDAL).frame_id, ticks(0.85)
    assert lost % PEDAL_EVERY == 0                                # a tick with a pedal frame

    def bus(k, frame_id, data):
        return [] if frame_id == pedal_id and k == lost else tps(k, frame_id, data)

    run = simulate(bus=bus, duration=1.1)
    assert run.first(run.state == STATE_LIMP_HOME) == pytest.approx(ATTACK_AT + 2 * DT)
    back = run.first((run.t > 0.9) & (run.state == STATE_NORMAL))
    assert back < 0.9 + 12 * DT                                   # the window clean again
    assert set(run.state[run.t >= back]) == {STATE_NORMAL}        # the pedal held at 50 deg
    assert run.core.dtcs.status("U0108") & TF == 0


def test_the_frames_judged_invalid_are_counted_per_stream_in_the_summary_and_did_0107(capsys):
    """ETC_TPS: the sender ahead from 0.8 s to 0.9 s (ticks 800..899, two frames each); ETC_PEDAL:
    behind from the first frame to 0.1 s (its ticks 0, 2, ..., 98). Counted by hand:

    ETC_TPS   INVALID at the 3rd REPEATED, tick 802's genuine frame: 1; ticks 803..899: 97 x 2;
              then the genuine frames 900..906 (the window O R O R ... fills with OKs: 9 at
              907, VALID): 7. 1 + 194 + 7 = 202.
    ETC_PEDAL INIT at tick 0's genuine frame, W O W O W: INVALID at tick 4's forged frame: 1;
              ticks 6..98: 47 x 2; then ticks 100..112: 7, VALID at tick 114. 1 + 94 + 7 = 102.
    ETC_SUPPLY  never INVALID: 0."""
    from ecu.cli import _summary

    tps = interleaved(dbc.TPS, "ahead", ATTACK_AT, 0.9, forge=tps_offset)
    pedal = interleaved(dbc.PEDAL, "behind", 0.0, 0.1)
    run = simulate(bus=lambda k, frame_id, data: (tps if frame_id == TPS_ID else pedal)(k, frame_id, data),
                   duration=1.1)
    f = run.core.faults
    assert (f.e2e_invalid_tps, f.e2e_invalid_pedal, f.e2e_invalid_supply) == (202, 102, 0)
    assert [run.e2e[n].count(SM_INVALID) for n in (dbc.TPS, dbc.PEDAL, dbc.SUPPLY)] == [202, 102, 0]
    assert run.core.diag_request(b"\x22\x01\x07", 1.1) == b"\x62\x01\x07" + bytes((0, 0, 0)) + \
        (202).to_bytes(2, "big") + (102).to_bytes(2, "big") + (0).to_bytes(2, "big")     # all VALID again
    _summary(run.core)
    assert "E2E INVALID (data not used) tps 202 pedal 102 supply 0" in capsys.readouterr().err.splitlines()[0]


def test_after_an_invalid_pedal_stream_the_pedal_must_read_released(tmp_path):
    """As after a pedal timeout (test_pedal_recovery_waits_for_the_released_pedal): the pedal
    stream is VALID again 8 genuine frames after the attack ends (0.4 s), but the ECU waits in
    limp-home for a frame that shows the pedal released (0.5917 s)."""
    csv = tmp_path / "pedal.csv"
    csv.write_text("time_s,pedal\n0,0.3\n0.55,0.3\n0.6,0.0\n0.75,0.0\n0.8,0.3\n")
    run = simulate(bus=interleaved(dbc.PEDAL, "ahead", 0.3, 0.4, forge=pedal_more),
                   scenario=scenarios.get(str(csv)), duration=1.0)
    assert run.first(run.state == STATE_LIMP_HOME) == pytest.approx(0.3 + 2 * PEDAL_EVERY * DT)
    back = run.first((run.t > 0.4) & (run.state == STATE_NORMAL))
    released = 0.6 - 0.05 * (0.05 / 0.3)
    cycle = PEDAL_EVERY * DT
    assert released <= back <= released + cycle + DT
    assert set(run.state[run.t >= back]) == {STATE_NORMAL}
    assert run.confirmed() - {"U1411"} == {"U0408"}


@pytest.mark.parametrize("mode", ["ahead", "behind"])
@pytest.mark.parametrize("name, forge, reaction, code", E2E_CASES, ids=[c[0] for c in E2E_CASES])
def test_a_sender_there_from_the_streams_first_frame_makes_it_invalid(name, forge, reaction, code, mode):
    """The interleaved sender from the very first frame (no SecOC): "ahead" the forged frame is
    the stream's first (INITIAL: NODATA -> INIT) and every genuine one comes REPEATED. INIT's
    verdicts R O R O R ("behind": W O W O W): the third bad one leaves at most 2 + 5 OKs of the
    8 in INIT's first 10, INVALID (e2e_transit_to_invalid_extended), in the stream's third frame
    period as when the attack starts on a VALID stream. Without the switch (the R19-11 machine)
    the stream stays in INIT, on the forged data, and the ECU Normal."""
    every = {dbc.TPS: 1, dbc.PEDAL: PEDAL_EVERY, dbc.SUPPLY: SUPPLY_EVERY}[name]
    run = simulate(bus=interleaved(name, mode, 0.0, forge=forge), duration=0.3)
    assert run.e2e[name][:6] == [SM_INIT] * 5 + [SM_INVALID]     # INIT (not counted), then R O R O R
    assert set(run.e2e[name][5:]) == {SM_INVALID}                 # 5 OKs in every window: never VALID
    t = run.first(run.state != STATE_NORMAL)
    assert t == pytest.approx(2 * every * DT + (DT if name == dbc.TPS and mode == "ahead" else 0.0))
    assert set(run.state[run.t >= t]) == {reaction}
    assert run.confirmed() - {"U1411"} == {code}
    off = simulate(bus=interleaved(name, mode, 0.0, forge=forge), duration=0.3,
                   overrides={"safety.e2e_transit_to_invalid_extended": "false"})
    assert set(off.state) == {STATE_NORMAL} and set(off.e2e[name]) == {SM_INIT}


@pytest.mark.parametrize("losses", [(), (3, 6, 7, 10, 11)], ids=["lockstep", "lossy"])
def test_a_healthy_start_goes_from_init_to_valid_and_never_through_invalid(losses):
    """Each stream: INIT at its first frame (INITIAL, not counted), VALID with the 8th OK after it,
    never INVALID. "lossy": ETC_TPS as a realtime stream that loses frames in its first ten,
    ticks 3 (the next frame OKSOMELOST: OK), 6 and 7, 10 and 11 (each time the next frame
    WRONGSEQUENCE): INIT's verdicts O O O O W O W O O O, the two bad ones all INIT can spare,
    VALID at the 10th (the 11th frame the ECU receives), the latest INIT may end."""
    def bus(k, frame_id, data):
        return [] if frame_id == TPS_ID and k in losses else [data]
    run = simulate(bus=bus, duration=0.3)
    for name, states in run.e2e.items():
        valid_at = 1 + (10 if name == dbc.TPS and losses else 8)
        assert states[:valid_at] == [SM_INIT] * (valid_at - 1) + [SM_VALID], name
        assert set(states[valid_at:]) == {SM_VALID}, name
    assert set(run.state) == {STATE_NORMAL} and run.confirmed() == set()
    assert run.core.faults.sequence == (2 if losses else 0)


def test_a_tps_stream_that_loses_frames_now_and_then_stays_valid_and_normal():
    """A realtime stream's losses: one ETC_TPS frame in 7 lost (the next is OKSOMELOST: OK) and
    two in a row every 100 (one WRONGSEQUENCE, bridged): 8 OKs in every window of 10."""
    def lossy(k, frame_id, data):
        return [] if frame_id == TPS_ID and (k % 7 == 3 or k % 100 in (50, 51)) else [data]
    run = simulate(bus=lossy)
    assert set(run.state[run.t > 0.1]) == {STATE_NORMAL} and run.confirmed() == set()
    assert run.core.faults.sequence == 12                       # after ticks 50/51, 150/151, ... 1150/1151
    assert run.core.e2e_state(dbc.TPS) == SM_VALID


# -- supply ---------------------------------------------------------------------------------

def test_supply_sag_to_9_v_is_a_warning_and_control_goes_on():
    run = simulate(["supply-sag@0.8"])
    assert set(run.state) == {STATE_NORMAL}
    assert run.confirmed() == {"P0562"}
    assert run.core.supply_V == pytest.approx(9.0)
    status = run.core.dtcs.status("P0562")
    assert status & TF and not status & 0x80                   # no warning lamp for P0562
    assert np.abs(run.true_deg[run.t > 1.0] - 50.0).max() < 2.0
    assert run.dtc_count[-1] == 1


def test_supply_below_6_v_is_limp_home():
    run = simulate(["supply-sag=5.0@0.8"])
    assert run.first(run.state == STATE_LIMP_HOME) == pytest.approx(0.8)
    assert run.enable[run.t >= 0.8].max() == 0


# -- P2101 ----------------------------------------------------------------------------------

class FrameFeeder:
    """Hand-made frames with correct E2E protection for an EcuCore (the TPS angle and the pedal
    voltages dithered as a healthy sensor's noise would: support.dithered, support.dithered_app)."""

    def __init__(self, core: EcuCore):
        self.core = core
        self.c = {TPS_ID: 0, PEDAL_ID: 0, SUPPLY_ID: 0}
        self.out: list = []
        self._n = 0
        self._n_pedal = 0

    def _send(self, fid, name, signals, now_s=None):
        c = self.c[fid]
        self.c[fid] = (c + 1) & 0xF
        self.out = self.core.handle(fid, CODEC.encode(name, signals, c), now_s)
        return self.out

    def tps(self, angle_deg, now_s=None):
        self._n += 1
        v1, v2 = tps_voltages(dithered(angle_deg, self._n))
        return self._send(TPS_ID, dbc.TPS, {"TPS1_Voltage": v1, "TPS2_Voltage": v2}, now_s)

    def pedal(self, v1, v2, dither=True):
        self._n_pedal += 1
        if dither:
            v1, v2 = dithered_app(v1, v2, self._n_pedal)
        return self._send(PEDAL_ID, dbc.PEDAL, {"APP1_Voltage": v1, "APP2_Voltage": v2})

    def pedal_at(self, position):
        return self.pedal(*app_voltages(position))

    def supply(self, volts=12.0):
        return self._send(SUPPLY_ID, dbc.SUPPLY, {"SupplyVoltage_V": volts})


def test_stuck_valve_sets_p2101_after_0_3_s_and_reset_releases_the_latch():
    # the level 2 tracking band (P2119, tests/test_monitoring.py) confirms a stuck valve within
    # 31 ms and would end the test there; this one is about P2101's own debounce
    core = new_core(overrides={"monitoring.tracking_confirm": "1000000"})
    f = FrameFeeder(core)
    n = core.dtcs.config("P2101").confirm_count
    states = []
    for k in range(600):
        if k % PEDAL_EVERY == 0:
            f.pedal_at(50 / 90)
        if k % SUPPLY_EVERY == 0:
            f.supply()
        f.tps(20.0)                                            # the valve does not follow: 30 deg off
        states.append(core.state)
    limp_at = states.index(STATE_LIMP_HOME)
    assert limp_at == n            # n failed checks (steps 0..n-1), the motor off from the next step
    assert core.dtcs.failed("P2101") and core.dtcs.status("P2101") & CDTC
    # ECUReset: a new operation cycle; the DTC stays stored, the latch is released
    assert core.diag_request(bytes((0x11, 0x01)), 0.0) == bytes((0x51, 0x01))
    core.diag_sent(0.0)                                    # its response is out: the reset runs
    assert core.dtcs.status("P2101") & CDTC and not core.dtcs.status("P2101") & TFTOC
    assert core.state == STATE_INIT
    f.c = dict.fromkeys(f.c, 0)
    f.pedal_at(50 / 90)
    f.supply()
    f.tps(20.0)
    assert core.state == STATE_NORMAL


def test_clear_releases_a_latch_and_a_present_fault_comes_back():
    events = {}

    def on_tick(k, core):
        if k == 1000:
            assert core.diag_request(bytes((0x14, 0xFF, 0xFF, 0xFF)), 0.0) == b"\x54"
            events["cleared"] = True

    run = simulate(["tps2-drift=5.0@0.8"], on_tick=on_tick)
    assert events
    n = run.core.dtcs.config("P2135").confirm_count
    after = run.t >= 1.0
    normal_again = run.first(after & (run.state == STATE_NORMAL))
    degraded_again = run.first((run.t > normal_again) & (run.state == STATE_DEGRADED))
    assert normal_again == pytest.approx(1.0)
    assert degraded_again == pytest.approx(1.0 + (n - 1) * DT)


# -- the TPS timeout on a simulated clock ---------------------------------------------------

def primed(period_s: float, overrides=None, n=40):
    core = new_core(overrides=overrides)
    f = FrameFeeder(core)
    now = 100.0
    for k in range(n):
        if k % PEDAL_EVERY == 0:
            f.pedal_at(0.3)
        if k % SUPPLY_EVERY == 0:
            f.supply()
        now += period_s
        f.tps(27.0, now)
    return core, f, now


def test_tps_timeout_sends_the_safe_command_after_two_cycles_and_confirms_u0107():
    core, f, t_last = primed(1e-3)
    last_cmd = f.out[1]
    assert core.tps_cyclic and core.state == STATE_NORMAL
    assert core.tick(t_last + 0.00199) == []
    safe = core.tick(t_last + 0.002)
    assert safe == [(dbc.MOTOR_CMD, SAFE_COMMAND, last_cmd[2])]   # the counter of the last step
    assert core.state == STATE_LIMP_HOME and core.tick(t_last + 0.0021) == []
    n = core.dtcs.config("U0107").confirm_count
    core.tick(t_last + 0.002 + (n - 2) * 1e-3)
    assert not core.dtcs.failed("U0107")
    core.tick(t_last + 0.002 + (n - 1) * 1e-3)
    assert core.dtcs.failed("U0107") and core.dtcs.status("U0107") & CDTC
    assert core.next_deadline() is None                        # nothing more to time
    # the next frame (nothing lost, only late): the last regular command again, then the step
    out = f.tps(27.0, t_last + 0.05)
    assert out[0] == last_cmd
    assert [name for name, _, _ in out[1:]] == [dbc.STATUS, dbc.MOTOR_CMD]
    assert out[2][1]["MotorEnable"] == 1 and core.state == STATE_NORMAL


def test_frames_lost_across_a_timeout_restart_the_controller():
    core, f, t_last = primed(1e-3)
    core.tick(t_last + 0.01)
    f.c[TPS_ID] = (f.c[TPS_ID] + 5) & 0xF                     # five frames never came
    out = f.tps(27.0, t_last + 0.02)
    assert [name for name, _, _ in out] == [dbc.STATUS, dbc.MOTOR_CMD]
    assert core.state == STATE_NORMAL


def test_a_sender_off_its_cycle_is_held_to_the_backstop_only():
    core, f, t_last = primed(2e-4)                             # a lockstep plant, 5x real time
    assert not core.tps_cyclic
    assert core.tick(t_last + 0.5) == []
    assert core.next_deadline() == pytest.approx(t_last + 1.0)
    assert core.tick(t_last + 1.0)[0][1] == SAFE_COMMAND
    core, f, t_last = primed(2e-4, {"safety.tps_deadline": "always"})
    assert core.tick(t_last + 0.002)[0][1] == SAFE_COMMAND
    core, f, t_last = primed(1e-3, {"safety.tps_deadline": "off"})
    assert core.tick(t_last + 10.0) == [] and core.next_deadline() is None


def test_backstop_mode_holds_even_a_sender_on_its_cycle_to_the_backstop_only():
    # a lockstep plant slowed to real time by a loaded host can keep the 1 ms cycle for a while
    # (ecu.node.watchdog): told that its sender is one, the ECU gives it the backstop, 1 s
    assert primed(1e-3)[0].tps_cyclic is True                 # the timing alone says cyclic ...
    core, f, t_last = primed(1e-3, {"safety.tps_deadline": "backstop"})
    assert core.tps_cyclic is None                             # (which backstop mode does not ask)
    assert core.tick(t_last + 0.002) == [] and core.tick(t_last + 0.5) == []
    assert core.next_deadline() == pytest.approx(t_last + 1.0)   # ... the mode says backstop
    assert core.state == STATE_NORMAL and core.faults.timeout == 0
    assert core.tick(t_last + 1.0)[0][1] == SAFE_COMMAND
    assert core.state == STATE_LIMP_HOME


def test_only_the_cyclic_mode_makes_the_cyclic_guess():
    # the guess (a window of intervals and its sum, per ETC_TPS frame) was made in every mode,
    # and tps_cyclic reported it where nothing used it
    from ecu.node.watchdog import CYCLIC_WINDOW, TpsWatchdog

    for mode in ("always", "backstop", "off"):
        core, _, _ = primed(1e-3, {"safety.tps_deadline": mode})
        assert core.tps_cyclic is None and not core.watchdog._intervals, mode
    w = TpsWatchdog(1e-3, 2e-3, 1.0, "cyclic")
    now = 0.0

    def frames(n):
        nonlocal now
        for _ in range(n):
            now += 1e-3
            w.arrival(now)

    frames(CYCLIC_WINDOW + 1)
    assert w.cyclic is True and w.limit_s() == 2e-3
    w.configure(2e-3, 1.0, "backstop")                         # a calibration change of the mode
    assert w.cyclic is None and w.limit_s() == 1.0
    frames(CYCLIC_WINDOW + 5)
    assert w.cyclic is None and not w._intervals
    w.configure(2e-3, 1.0, "cyclic")                           # back: guessed afresh, from the next
    w.configure(2e-3, 1.0, "cyclic")                           # (the same mode again changes nothing)
    assert w.cyclic is False and w.limit_s() == 1.0           # frames, the backstop until then
    frames(CYCLIC_WINDOW - 1)
    assert w.cyclic is False
    frames(1)                                                  # (the interval since the last frame counts)
    assert w.cyclic is True and w.limit_s() == 2e-3
    w.restart()
    assert w.cyclic is False and not w._intervals


def test_repeated_tps_frame_triggers_nothing():
    core, f, _ = primed(1e-3)
    steps = core.steps
    f.c[TPS_ID] = (f.c[TPS_ID] - 1) & 0xF
    assert f.tps(27.0) == [] and core.steps == steps and core.faults.repeated == 1


def test_a_throttle_body_silent_from_the_start_times_out_tps_startup_s_after_the_first_tick():
    core = new_core(overrides={"safety.tps_startup_s": 2.5})
    assert core.next_deadline() is None                        # nothing timed before the clock
    assert core.tick(50.0) == [] and core.state == STATE_INIT  # the cycle's first tick: 50 s
    assert core.next_deadline() == pytest.approx(52.5)
    assert core.tick(52.499) == [] and core.faults.timeout == 0
    assert core.tick(52.5) == [(dbc.MOTOR_CMD, SAFE_COMMAND, 15)]
    assert core.state == STATE_LIMP_HOME and core.faults.timeout == 1
    n = core.dtcs.config("U0107").confirm_count
    core.tick(52.5 + (n - 2) * 1e-3)
    assert not core.dtcs.failed("U0107")
    core.tick(52.5 + (n - 1) * 1e-3)
    assert core.dtcs.failed("U0107") and core.dtcs.status("U0107") & CDTC
    assert core.next_deadline() is None
    # the throttle body comes up: its first frame ends the timeout (no latch), and the ECU runs
    f = FrameFeeder(core)
    now = 60.0
    for k in range(40):
        if k % PEDAL_EVERY == 0:
            f.pedal_at(0.3)
        if k % SUPPLY_EVERY == 0:
            f.supply()
        now += 1e-3
        out = f.tps(27.0, now)
    assert [name for name, _, _ in out] == [dbc.STATUS, dbc.MOTOR_CMD] and out[1][1]["MotorEnable"] == 1
    assert core.state == STATE_NORMAL and core.dtcs.status("U0107") & CDTC   # stored, as it was


def test_the_start_up_deadline_starts_again_with_an_ecu_reset_and_not_with_deadline_off():
    core = new_core(overrides={"safety.tps_startup_s": 2.5})
    core.tick(50.0)
    assert core.diag_request(bytes([0x11, 0x01]), 51.0) == bytes([0x51, 0x01])
    core.diag_sent(51.0)                                        # the reset, once its answer is out
    assert core.tick(52.6) == []                                # a new cycle: its clock from 52.6 s
    assert core.next_deadline() == pytest.approx(55.1)
    assert core.tick(55.1)[0][1] == SAFE_COMMAND
    core = new_core(overrides={"safety.tps_startup_s": 2.5, "safety.tps_deadline": "off"})
    core.tick(50.0)
    assert core.tick(1e6) == [] and core.next_deadline() is None and core.state == STATE_INIT


# -- configuration --------------------------------------------------------------------------

@pytest.mark.parametrize("section, message", [({"nope": 1.0}, "unknown calibration key"),
                                              ({"tps_deadline": "sometimes"}, "tps_deadline"),
                                              ({"debounce_P9999": [1, 1]}, "no DTC"),
                                              ({"debounce_P2135": [1]}, "[confirm, heal]"),
                                              ({"tps_fault_low_V": 5.0}, "low_V < high_V"),
                                              # counts: whole numbers, never truncated
                                              ({"debounce_P0122": [2.5, 50]}, "two whole numbers"),
                                              ({"debounce_P0122": [2, math.inf]}, "two whole numbers"),
                                              ({"aging_cycles": 1.5}, "aging_cycles must be a whole"),
                                              ({"wir_off_cycles": 2.25}, "wir_off_cycles must be a whole"),
                                              ({"tps_invalid_frames": 2.5}, "tps_invalid_frames must be a whole")])
def test_bad_safety_sections_are_refused(section, message):
    with pytest.raises(ValueError, match=message.replace("[", r"\[")):
        SafetyConfig.from_calibration(section)


def test_a_fractional_count_written_over_xcp_is_refused_and_the_ecu_keeps_its_value(monkeypatch):
    """A reviewer's case: safety.aging_cycles = 1.5 was answered positively and run as 1."""
    import struct

    from support import XCP_SECRET, address_of, connect_unlocked, download

    monkeypatch.setenv("ETC_XCP_SECRET", XCP_SECRET.decode())
    core = make_core("pid", {"xcp.rng_seed": "7"})
    connect_unlocked(core)
    aging = address_of(core, "safety.aging_cycles")
    assert download(core, aging, struct.pack("<d", 1.5)) == b"\xfe\x22"      # ERR_OUT_OF_RANGE
    assert download(core, aging, struct.pack("<d", 7.0)) == b"\xff"
    core.handle(CODEC.spec(dbc.TPS).frame_id,
                CODEC.encode(dbc.TPS, dict(zip(("TPS1_Voltage", "TPS2_Voltage"), tps_voltages(10.0))), 0))
    assert core.dtcs.aging_cycles == 7


def test_calibration_file_and_defaults_agree():
    """The defaults in ecu/diagnostics/safety.py are what ecu/calibration.toml says (one source of truth
    for a calibration without a [safety] section)."""
    from_file = SafetyConfig.from_calibration(calibration.load()["safety"])
    defaults = SafetyConfig()
    assert {f.name: getattr(from_file, f.name) for f in dataclasses.fields(SafetyConfig) if f.name != "debounce"} \
        == {f.name: getattr(defaults, f.name) for f in dataclasses.fields(SafetyConfig) if f.name != "debounce"}
    assert [(c.code, c.confirm_count, c.heal_count) for c in from_file.dtc_configs()] \
        == [(c.code, c.confirm_count, c.heal_count) for c in defaults.dtc_configs()]


def test_the_step_measurement_and_the_duty_by_hand_in_the_node_and_compiled():
    # the two decisions of a healthy step that the node and the sweep's compiled step share
    # (ecu.sensing.tps_measurement, ecu.control.base.motor_duty; ecu.fast compiles them)
    from ecu import fast
    from ecu.control.base import motor_duty
    from ecu.sensing import tps_measurement

    for measure in (tps_measurement, fast._tps_measurement):
        assert measure(True, True, 0.30, 0.32, 0.31) == (0.31, 3)        # both: their mean
        assert measure(True, False, 0.30, 0.32, 0.31) == (0.30, 1)
        assert measure(False, True, 0.30, 0.32, 0.31) == (0.32, 2)
        z, tracks = measure(False, False, 0.30, 0.32, 0.31)
        assert tracks == 0 and math.isnan(z)                              # no measurement
    for duty in (motor_duty, fast._motor_duty):
        assert duty(6.0, 12.0, 95.0) == (True, 50.0)                      # 100 * 6 / 12
        assert duty(-3.0, 12.0, 95.0) == (True, -25.0)
        assert duty(13.0, 12.0, 95.0) == (True, 95.0)                     # 108 % -> the limit
        assert duty(-13.0, 12.0, 95.0) == (True, -95.0)
        assert duty(math.nan, 12.0, 95.0) == (False, 0.0)                 # never drive on NaN
        assert duty(math.inf, 12.0, 95.0) == (True, 95.0)


def test_the_compiled_step_counts_a_frozen_track_as_the_node_and_hands_the_run_back():
    # P0121/P0221 in ecu.fast.ecu_step: the node's check (safety.frozen) and debounce, counted
    # per track; a run where one qualifies is flagged for the scalar path, as a range fault is
    from ecu import fast
    from ecu.diagnostics.safety import frozen

    cal = calibration.load()
    ec = fast.ecu_constants(cal, DT)
    ctl = fast.compile_controller("pid", cal, DT)
    d, st = ctl.fresh(), fast.new_state()
    ss = fast.new_safety_state()
    core = new_core()
    n = core.dtcs.config("P0121").confirm_count
    assert (ec[0]["confirm_p0121"], ec[0]["confirm_p0221"]) == (n, core.dtcs.config("P0221").confirm_count)
    v2_live = [tps_voltages(dithered(30.0, k))[1] for k in range(n + 1)]
    v1 = tps_voltages(30.0)[0]                                  # track 1 frozen from the first frame
    for k in range(n + 1):
        core.monitor.tps_frame(v1, v2_live[k])
        fast.ecu_step(ec, ss, d, st, v1, v2_live[k], math.radians(30.0), 0.0, 0.0, 12.0)
        assert ss[0]["p0121"] == core.dtcs.debounce("P0121") and ss[0]["p0221"] == core.dtcs.debounce("P0221")
        flagged = bool(ss[0]["unsupported"] & fast.FLAG_TPS_FROZEN)
        assert flagged == core.dtcs.failed("P0121") == (k >= n)  # n repeats after the first frame
    for check in (frozen, fast._frozen):
        assert check(1.0, 1.0) and not check(1.0, 1.0 + 2 ** -10) and not check(1.0, math.nan)


class _CommonModeTps:
    """The plant's TPS with both track voltages shifted up by ``rate_V_s`` per second from
    ``start_s`` (a ground offset of the sensor creeping in): opposite slopes turn it into
    angle errors of opposite sign, +-22.5 deg/V, so the tracks' mean stays right and neither
    track is. One read per tick (PlantSim.frames)."""

    def __init__(self, tps, start_s, rate_V_s):
        object.__setattr__(self, "_inner", tps)
        object.__setattr__(self, "_shift", lambda k: max(0.0, k * DT - start_s) * rate_V_s)
        object.__setattr__(self, "_k", 0)

    def __getattr__(self, name):
        return getattr(self._inner, name)

    def __setattr__(self, name, value):                 # the fault hooks: the sensor's own
        setattr(self._inner, name, value)

    def read(self, angle_deg):
        v1, v2 = self._inner.read(angle_deg)
        d = self._shift(self._k)
        object.__setattr__(self, "_k", self._k + 1)
        return v1 + d, v2 + d


@pytest.mark.parametrize("controller", ["pid", "sbcklf"])
def test_a_common_mode_drift_of_both_tracks_is_never_blamed_on_one(controller):
    """A reviewer's case: both tracks' voltages creeping up together, 0.2 V/s from 0.8 s. At
    P2135 (D = 2 deg) the tracks are off by +-1 deg each, so their mean residuals against the
    observer are +-D/2 + c, c the observer's error plus the common noise's mean over the
    window, and the verdict's margin test |r1| - |r2| >= margin is 2|c| >= margin: c measured
    0.53 deg RMS over 36 such verdicts (max 1.21), so the old 1 deg margin kept one drifting
    track, Degraded, in 14 of 36 runs (here, seeds 8-13 of pid and sbcklf: 7 of 12), the valve
    wandering on with it (4.5 deg/s). 3 deg asks 2.8 standard deviations of c: cannot tell,
    LimpHome."""
    kept = []
    for seed in range(8, 14):
        run = simulate(controller=controller, seed=seed, duration=1.1,
                       tps_wrap=lambda tps: _CommonModeTps(tps, 0.8, 0.2))
        assert "P2135" in run.confirmed()
        t = run.first(run.state != STATE_NORMAL)
        assert 0.8 < t < 1.1
        kept.append((seed, int(run.state[-1]), set(run.tracks[run.t > t])))
    assert all(state == STATE_LIMP_HOME for _, state, _ in kept), kept
