"""The ECU's safety monitor: receive-side validity, plausibility checks, DTC reports, the state.

Pure logic (no bus, no clock): :class:`~ecu.node.EcuCore` feeds it every received sample and
asks it, once per control step, which measurement to use and in which state to run. Limits,
debounce and healing counts come from the calibration's ``[safety]`` section (the comments
there justify each value).

Checks and the DTCs they report (``confirm``/``heal``: consecutive bad/good checks, ecu.diagnostics.dtc):

=======  ===================================================  ==================  ===================
DTC      check                                                checked             reaction
=======  ===================================================  ==================  ===================
P0122/3  TPS1 voltage below/above its fault band              every TPS frame     track 1 out
P0222/3  TPS2 voltage below/above its fault band              every TPS frame     track 2 out
P0121/   TPS1 / TPS2 frozen: the same ADC code as in the last  every TPS frame     that track out
P0221    valid frame (tps_frozen, in range only)               (track in range)    (both: limp-home)
P2135    |TPS1 angle - TPS2 angle| > tps_correlation_deg,     TPS frame, both in  blamed track out,
         in the frame or on average (tps_correlation)         range               or limp-home
P2122/3  APP1 voltage below/above its fault band              every pedal frame   APP1 out
P2127/8  APP2 voltage below/above its fault band              every pedal frame   APP2 out
P2121/   APP1 / APP2 frozen: the same ADC code as in the       every pedal frame   that track out
P2126    last valid pedal frame (in range only)               (track in range)    (both: limp-home)
P2138    |APP1 - APP2| > app_correlation (of the travel)      pedal frame, both   degraded on the
                                                              in range, neither   lower pedal value
                                                              out
P2101    |angle - target| > tracking_error_deg                every step, motor   limp-home
                                                              enabled
P0562/3  supply below supply_low_V / above supply_high_V      every supply frame  warning only
U0107    ETC_TPS silent for tps_timeout_cycles (from the      every TPS cycle     limp-home while
         start of an operation cycle: for tps_startup_s)      time (node clock)   silent
U0407    ETC_TPS frame fails E2E (CRC, length, counter),      every TPS frame     limp-home after
         or the stream's E2E state machine is INVALID                             tps_invalid_frames;
                                                                                  while INVALID
U0108    ETC_PEDAL silent for pedal_timeout_cycles            every step          limp-home
U0408    ETC_PEDAL frame fails E2E, or INVALID                every pedal frame   (as its timeout)
U0109    ETC_SUPPLY silent for supply_timeout_cycles          every step          degraded, nominal
                                                                                  supply assumed
U0409    ETC_SUPPLY frame fails E2E, or INVALID               every supply frame  (as its timeout)
U1107    ETC_TPS frame fails SecOC (MAC or freshness)         every TPS frame     dropped; limp-home
                                                                                  after
                                                                                  tps_invalid_frames
                                                                                  in a row
U1108    ETC_PEDAL frame fails SecOC                          every pedal frame   dropped (a pedal
                                                                                  timeout if no
                                                                                  genuine frame)
U1109    ETC_SUPPLY frame fails SecOC                         every supply frame  dropped (a supply
                                                                                  timeout if no
                                                                                  genuine frame)
U1410/   second sender, frame-rate anomaly, high-priority     every IDS window    event only
U1412    flood (ecu/diagnostics/ids.py)                                   (100 TPS / 0.1 s)
=======  ===================================================  ==================  ===================

The E-Gas level 2 and 3 monitors (ecu/diagnostics/monitoring.py: P2119 tracking band, P1630/P1631
estimator, P1632/P1633 controller; ecu/diagnostics/flow.py: P0606 program flow) report their own DTCs
from :class:`~ecu.node.EcuCore`; their reactions latch here like the plausibility faults:
``MONITOR_LIMP`` to LIMP_HOME, ``MONITOR_DEGRADED`` (the fallback controller) to DEGRADED.

**E2E supervision.** EcuCore runs each received stream's E2E state machine (dbc.e2e_sm,
``[safety] e2e_*``) on the verdicts of its frames; while it is INVALID the stream's frames come
here as ``tps_unusable``, ``pedal_unusable``, ``supply_unusable``: the data is not used, the
E2E DTC fails, and the reaction is the timeout's at once (ETC_TPS: no measurement, limp-home;
ETC_PEDAL: limp-home until a frame shows the pedal released; ETC_SUPPLY: degraded on the
nominal supply), until a frame comes with the machine VALID again. In NODATA and INIT the
frames are judged one by one; ``e2e_transit_to_invalid_extended`` (R20-11's
transitToInvalidExtended) ends INIT within ``e2e_window_size`` frames, VALID or INVALID, so
that a sender there from the stream's first frame cannot keep it in INIT.

A track out of its electrical band is never used, from the first such sample (no debounce is
needed to ignore a voltage that is no angle); the debounce decides the DTC and the state.

**A frozen track** (P0121, P0221): a healthy track carries tens of ADC codes of noise (the
common 1 deg RMS is 36 codes of 0.0275 deg; even without it the 0.05 deg of electrical noise per
track is 1.8 codes), so two successive frames with the same code are rare (1 / (sqrt(2 pi)
sigma_diff): 0.16 per frame on the electrical noise alone) and 20 in a row (the default
debounce, 20 ms) are 1.2e-14 there (sum_j p_j^21 at the worst position, as the pedal's below;
8.6e-8 an hour for a valve at rest at ``--noise-level 0``, 1000 frames/s on two tracks; with
the common noise, codes tens apart, far less): a track that repeats its code that long is stuck (a frozen ADC, a
sensor or gateway repeating its last value). Both tracks frozen at an agreeing, in-range value
are invisible to every other check while the valve rests at the target: nothing in z moves,
while the loop, blind, lets the valve wander (to the wide-open stop with an integrating law).
A track out of range is not checked for it (its range DTC says what happened).

**A frozen pedal track** (P2121, P2126; SAE J2012's "Throttle/Pedal Position Sensor/Switch D
/ E Circuit Range/Performance", D and E being APP1 and APP2 as in P2122/P2127): the same check
as the TPS's, for the same faults (a frozen ADC, a pedal module or gateway repeating its last
value). Both tracks frozen at agreeing, in-range values are invisible to P2138 and to the range
checks, and one frozen track is seen by P2138 only once the other has moved 5 % of the travel
away. The bound, from the plant's pedal model (plant.sensors.PedalSensor, the numbers checked
by tests/test_safety.py against a seeded numpy simulation and scipy.stats):

* each track carries 2 mV RMS of Gaussian electrical noise, drawn anew for every ETC_PEDAL
  frame (2 ms), and the 12-bit ADC quantises it: one code is 5 V / 4096 = 1.2207 mV, so
  sigma = 1.638 codes. Nothing else moves the code of a pedal held still, and that includes the
  pedal resting on its released stop with the foot off: the stop removes every mechanical
  motion, but the electrical noise is the same there as anywhere (0.5 V and 0.25 V are inside
  the fault bands and far from the ADC's rails, so nothing clips it to a fixed code). A foot on
  the pedal only adds motion. The scenarios' held segments are this case: a constant demand,
  codes drawn independently from frame to frame;
* two successive frames repeat their code with probability 1 / (sqrt(2 pi) sigma_diff),
  sigma_diff = sqrt(2) x 1.638 = 2.317 codes: 0.172 (the TPS paragraph's formula); exactly,
  with the rounding, sum_j p_j^2 = 0.1696 (p_j: the probability of code j), at any pedal
  position; the simulation gives 0.1693-0.1697;
* N repeats in a row are N + 1 equal codes, sum_j p_j^(N+1), and not 0.17^N: a repeat makes it
  likely that the code is the most probable one, p_max = 0.240 (the noise-free voltage on a code
  centre; 0.229 halfway between two codes), so the run is dominated by p_max^(N+1). For N = 20,
  0.17^20 = 4e-16 understates the true 1e-13 by 250 times (the TPS figure above is the same
  sum: 0.15^20 = 5e-17 would understate its 1.2e-14);
* a false alarm can start at every frame of either track: 500 x 3600 x 2 = 3.6e6 chances per
  hour, so at most 3.6e6 sum_j p_j^(N+1) per hour, at the worst position:

      N frames      20         25          30          35
      per hour      3.6e-7     2.7e-10     2.2e-13     1.7e-16
      1e-9/h down   2.69 mV    1.90 mV     1.51 mV     1.27 mV RMS of noise

**N = 30** (60 ms, ``debounce_P2121``/``P2126`` = [30, 10]): 2.2e-13 false alarms per hour,
2e-9 over a 10,000-hour vehicle life, and still below 1e-9 per hour if the noise is 25 % below
the model's (1.51 mV, 1.23 codes); N = 25 meets the target at 2 mV by a factor of 3.6 only and
misses it below 1.9 mV. A healthy track heals in 10 changes of code in a row (the other pedal
DTCs' heal count), within about 60 ms. An input quieter than that (an ADC that filters or
oversamples its pedal inputs: below about one code of noise a healthy code holds) needs a count
re-derived from its measured noise, as the TPS's does; nothing in the plant zeroes the pedal's
noise (``--noise-level`` is the TPS's common angle noise only; the pedal's 2 mV is
plant.sensors' DEFAULT_PEDAL_ELECTRICAL_RMS_V), so no bench run makes a healthy pedal hold its
code. A pedal module or gateway that resends its last sample at the 2 ms frame cycle (a
sampling period longer than the cycle) would be taken as frozen, rightly: the ECU would be
acting on stale samples.

Reactions, as for the range faults (latched for the operation cycle): one frozen track is out
and the ECU runs Degraded on the other (it is not "the lower of the two", P2138's rule, since
which one is wrong is known; P2138 is no longer judged against a track already out, as P2135
is not). Both frozen: the pedal is unknown, so the ECU treats it as the lost pedal of U0108,
LimpHome (bridge open, the spring's limp-home position, whatever the frozen values say), but
latched, as both pedal tracks out of range are: a pedal loss recovers at the first valid frame
that reads released, and a pedal frozen at its released stop reads released in every frame, so
that rule would hand control straight back to it. A new operation cycle (ECUReset or a clear)
starts the check afresh: a pedal still frozen is followed for N frames (60 ms, the target
limited by nothing but the pedal map) before LimpHome again.

**Which TPS track is right** when both are in range but disagree (P2135): the controller's own
estimate cannot tell, since it is fed the mean of the two tracks and sits halfway between them.
The monitor therefore keeps its own model-based observer, a standard Kalman filter on the
ECU's nominal throttle model (ecu.estimation.kalman, driven by the armature voltage actually applied),
updated only with samples whose tracks agree. From the first disagreeing sample it runs on the
model alone, and the mean residual of each track against it is accumulated over the
disagreement (the common noise averages out: 1 deg RMS over 10 samples is 0.3 deg). When P2135
qualifies, the track whose mean residual is within ``observer_max_residual_deg`` while the
other's exceeds it by ``observer_margin_deg`` is kept; otherwise the monitor cannot tell and
the ECU goes to limp-home. The margin (3 deg) is set by what both residuals share, an error c of
0.53 deg RMS (the common noise's mean and the observer's own error): with both tracks off by
half the disagreement D (a common-mode voltage shift, which the opposite slopes make +-D/2 in
angle) the residuals are +-D/2 + c and differ in magnitude by 2c only, so a margin of 1 deg
blamed one of two drifting tracks in about 40 % of such faults. One case comes first: a track whose voltage did not change once
over the disagreement while the other's did is frozen (a healthy track carries tens of ADC
codes of noise) and is the one blamed. That matters for a track stuck while the valve rests:
the tracks then disagree only when the live track's noise takes it away from the frozen value,
so over exactly those samples the *live* track is the one far from the estimate.

**State machine** (``state()``, evaluated every step; EcuState in ETC_ECU_STATUS)::

      INIT --(TPS sample, pedal sample, supply >= min)--> NORMAL
      NORMAL --(one TPS track out or frozen, one APP track out or frozen, P2138, ETC_SUPPLY lost,
                P1631)--> DEGRADED
      NORMAL, DEGRADED --(both TPS tracks out, both APP tracks out, P2135 unresolved, P2101, P2119,
                          P1632, P1633, P0606, TPS or pedal unavailable,
                          supply < supply_min_control_V)--> LIMP_HOME
      DEGRADED, LIMP_HOME --(recovery, below)--> NORMAL

* NORMAL: the mean of both TPS tracks, APP1, full target range.
* DEGRADED: the remaining TPS track (or APP track, or the lower of the two pedal values), the
  target limited to ``degraded_max_deg``.
* LIMP_HOME: MotorEnable 0, duty 0: the H-bridge is open and the spring holds the valve at
  theta0.

Recovery: plausibility faults (P01xx/P02xx/P21xx) latch their reaction for the operation cycle
(they act while their testFailedThisOperationCycle bit is set), so the ECU stays degraded or in
limp-home until an ECUReset (a new operation cycle) or ClearDiagnosticInformation, after which
a fault still present is detected again. Communication faults do not latch: the state follows
the data, i.e. the ECU leaves limp-home with the first valid TPS frame after a timeout, and
with the first valid pedal frame after a pedal timeout *that shows the pedal released*
(position <= ``pedal_release_max``), so the valve never jumps to where the driver's foot
happens to be. Supply faults act while present.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any, Mapping

from dbc.e2e_sm import SMConfig
from dbc.transfer import app_positions
from ecu.diagnostics.dtc import DtcConfig, DtcMemory
from ecu.diagnostics.flow import FLOW_DTCS
from ecu.estimation.kalman import KFConfig, StandardKalmanFilter
from ecu.model import NominalModel
from ecu.diagnostics.monitoring import MONITOR_DTCS
from ecu.sensing import TpsDecoder, tps_measurement

STATE_INIT, STATE_NORMAL, STATE_DEGRADED, STATE_LIMP_HOME = 0, 1, 2, 3
STATE_NAMES = ("Init", "Normal", "Degraded", "LimpHome")

#: ``[safety] tps_deadline``: when the ETC_TPS timeout is supervised on the wall clock
#: (ecu.node.watchdog): while the frames keep their cycle, always, never (the backstop only), off.
TPS_DEADLINES = ("cyclic", "always", "backstop", "off")

#: (code, description, warning lamp, default [confirm, heal]) of every DTC the ECU supports.
#: The counts are in checks of the DTC's own rate (table above): TPS frames and control steps
#: every 1 ms, pedal frames every 2 ms, supply frames every 10 ms. ``[safety] debounce_CODE`` overrides them.
DTCS = (
    ("P0122", "Throttle position sensor 1 circuit low", True, (5, 50)),
    ("P0123", "Throttle position sensor 1 circuit high", True, (5, 50)),
    ("P0222", "Throttle position sensor 2 circuit low", True, (5, 50)),
    ("P0223", "Throttle position sensor 2 circuit high", True, (5, 50)),
    ("P0121", "Throttle position sensor 1 circuit range/performance (signal frozen)", True, (20, 50)),
    ("P0221", "Throttle position sensor 2 circuit range/performance (signal frozen)", True, (20, 50)),
    ("P2135", "Throttle position sensor 1/2 voltage correlation", True, (10, 100)),
    ("P2122", "Accelerator pedal position sensor 1 circuit low", True, (3, 10)),
    ("P2123", "Accelerator pedal position sensor 1 circuit high", True, (3, 10)),
    ("P2127", "Accelerator pedal position sensor 2 circuit low", True, (3, 10)),
    ("P2128", "Accelerator pedal position sensor 2 circuit high", True, (3, 10)),
    ("P2121", "Accelerator pedal position sensor 1 circuit range/performance (signal frozen)", True, (30, 10)),
    ("P2126", "Accelerator pedal position sensor 2 circuit range/performance (signal frozen)", True, (30, 10)),
    ("P2138", "Accelerator pedal position sensor 1/2 voltage correlation", True, (3, 10)),
    ("P2101", "Throttle actuator control motor circuit range/performance", True, (300, 100)),
    ("P0562", "System voltage low", False, (5, 5)),
    ("P0563", "System voltage high", False, (5, 5)),
    ("U0107", "Lost communication with throttle body (ETC_TPS)", True, (10, 100)),
    ("U0407", "Invalid data received from throttle body (ETC_TPS)", True, (3, 100)),
    ("U0108", "Lost communication with pedal module (ETC_PEDAL)", True, (10, 100)),
    ("U0408", "Invalid data received from pedal module (ETC_PEDAL)", True, (3, 10)),
    ("U0109", "Lost communication with supply monitor (ETC_SUPPLY)", False, (10, 100)),
    ("U0409", "Invalid data received from supply monitor (ETC_SUPPLY)", False, (3, 10)),
    # SecOC (ecu/node/core.py): a failure per unauthentic frame, a pass after 100 verified in a row
    ("U1107", "ETC_TPS authentication failed (SecOC MAC or freshness)", True, (3, 1)),
    ("U1108", "ETC_PEDAL authentication failed (SecOC MAC or freshness)", True, (3, 1)),
    ("U1109", "ETC_SUPPLY authentication failed (SecOC MAC or freshness)", True, (3, 1)),
    # intrusion detection (ecu/diagnostics/ids.py): one check per IDS window (100 TPS frames or 0.1 s)
    ("U1410", "Second sender on an ECU transmit ID (intrusion)", False, (1, 10)),
    ("U1411", "Frame rate above the DBC cycle time, or UDS frames out of turn (intrusion)", False, (1, 10)),
    ("U1412", "Flood of high-priority unknown frames (intrusion)", False, (1, 10)),
) + MONITOR_DTCS + FLOW_DTCS   # level 2 and 3 monitoring (ecu/diagnostics/monitoring.py, ecu/diagnostics/flow.py)

#: Level 2/3 DTCs whose reaction latches: LimpHome, and Degraded (the fallback controller).
MONITOR_LIMP = ("P2119", "P1632", "P1633", "P0606")
MONITOR_DEGRADED = ("P1631",)


# -- the checks, written once: SafetyMonitor's, and compiled in ecu.fast.ecu_step -----------
def band_faults(v, low_V: float, high_V: float):
    """(below, above) a sensor track's fault band: the test results of its range DTCs
    (P0122/P0123, P0222/P0223, P2122/P2123, P2127/P2128). Elementwise on arrays."""
    return v < low_V, v > high_V


#: Each track's DTCs (low, high, frozen; track 1, then track 2) of the TPS and of the pedal.
TPS_TRACK_DTCS = ("P0122", "P0123", "P0121", "P0222", "P0223", "P0221")
APP_TRACK_DTCS = ("P2122", "P2123", "P2121", "P2127", "P2128", "P2126")


def frozen(v, last) -> bool:
    """A sensor track's voltage the same ADC code as in the last valid frame: the test result of
    P0121/P0221 (TPS) and P2121/P2126 (pedal; the module docstring: a healthy track never
    repeats its code for long). Elementwise on arrays."""
    return v == last


def tracks_disagree(x1, x2, limit: float):
    """Two tracks' readings more than ``limit`` apart: P2135 (angles), P2138 (pedal positions)."""
    return abs(x1 - x2) > limit


def tps_correlation(mean: float, a1: float, a2: float, weight: float, limit: float):
    """P2135's test result on one TPS frame, and the new mean: the track angles ``a1``, ``a2``
    more than ``limit`` apart in this frame, or on average, ``mean`` being the exponential mean
    of a1 - a2 with ``weight`` (1 / P2135's confirm count: the mean over about the frames a
    failure takes to confirm). The mean is what biases the measurement, their average: a track
    off by X in a fraction d of the frames moves it by d X / 2, and with one frame in ten in
    agreement the per-frame test alone never made the debounce's 10 in a row (a track off by 20
    deg on 9 of 10 frames left the valve 9 deg off target, Normal, no DTC). Plain arithmetic
    (SafetyMonitor.tps_frame, compiled in ecu.fast.ecu_step); returns (mean, failed)."""
    d = a1 - a2
    mean += weight * (d - mean)
    return mean, abs(d) > limit or abs(mean) > limit


def off_target(z: float, target: float, limit: float) -> bool:
    """The measured angle more than ``limit`` from the target: P2101's test result."""
    return abs(z - target) > limit


#: The [safety] switch of the E2E state machine (dbc.e2e_sm.SMConfig.transit_to_invalid_extended).
E2E_SM_SWITCH = "e2e_transit_to_invalid_extended"

#: [safety] keys of the E2E state machine's counts (dbc.e2e_sm.SMConfig's other fields with the
#: prefix ``e2e_``).
E2E_SM_KEYS = tuple(f"e2e_{name}" for name in SMConfig.__dataclass_fields__ if f"e2e_{name}" != E2E_SM_SWITCH)

#: [safety] keys that count frames or operation cycles: whole numbers (as the debounce counts).
WHOLE_NUMBERS = ("tps_invalid_frames", "aging_cycles", "wir_off_cycles") + E2E_SM_KEYS


def _whole(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and float(v).is_integer()


@dataclass(frozen=True)
class SafetyConfig:
    """The ``[safety]`` section (units in the names; debounce pairs are [confirm, heal])."""

    tps_timeout_cycles: float = 2.0
    tps_deadline: str = "cyclic"
    tps_backstop_s: float = 1.0
    tps_startup_s: float = 10.0
    tps_invalid_frames: float = 3.0
    pedal_timeout_cycles: float = 3.0
    supply_timeout_cycles: float = 3.0
    tps_fault_low_V: float = 0.2
    tps_fault_high_V: float = 4.8
    app1_fault_low_V: float = 0.2
    app1_fault_high_V: float = 4.8
    app2_fault_low_V: float = 0.1
    app2_fault_high_V: float = 2.4
    tps_correlation_deg: float = 2.0
    app_correlation: float = 0.05
    observer_max_residual_deg: float = 1.5
    observer_margin_deg: float = 3.0
    tracking_error_deg: float = 8.0
    supply_low_V: float = 10.0
    supply_high_V: float = 16.0
    supply_min_control_V: float = 6.0
    degraded_max_deg: float = 30.0
    pedal_release_max: float = 0.05
    aging_cycles: float = 40.0
    wir_off_cycles: float = 3.0
    # the E2E state machine of each received stream (dbc.e2e_sm), in frames of that stream
    e2e_window_size: float = 10.0
    e2e_min_ok_state_init: float = 8.0
    e2e_max_error_state_init: float = 2.0
    e2e_min_ok_state_valid: float = 8.0
    e2e_max_error_state_valid: float = 2.0
    e2e_min_ok_state_invalid: float = 9.0
    e2e_max_error_state_invalid: float = 0.0
    e2e_transit_to_invalid_extended: bool = True
    debounce: tuple[tuple[str, int, int], ...] = ()

    @classmethod
    def from_calibration(cls, sec: Mapping[str, Any]) -> "SafetyConfig":
        values: dict[str, Any] = {}
        debounce = []
        names = {f.name for f in fields(cls)}
        for key, value in sec.items():
            if key.startswith("debounce_"):
                code = key.removeprefix("debounce_")
                if code not in {d[0] for d in DTCS}:
                    raise ValueError(f"safety.{key}: no DTC {code}")
                if not isinstance(value, (list, tuple)) or len(value) != 2 \
                        or not all(_whole(v) for v in value):
                    raise ValueError(f"safety.{key} must be [confirm, heal], two whole numbers of checks, "
                                     f"got {value!r}")
                debounce.append((code, int(value[0]), int(value[1])))
            elif key == "tps_deadline":
                values[key] = str(value)
            elif key == E2E_SM_SWITCH:
                values[key] = value                 # (check: true or false)
            elif key in names and key != "debounce":
                values[key] = float(value)
            else:
                raise ValueError(f"unknown calibration key safety.{key}")
        cfg = cls(**values, debounce=tuple(debounce))
        cfg.check()
        return cfg

    def check(self) -> None:
        if self.tps_deadline not in TPS_DEADLINES:
            raise ValueError(f"safety.tps_deadline must be one of {', '.join(TPS_DEADLINES)}, got {self.tps_deadline!r}")
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name not in ("debounce", "tps_deadline", E2E_SM_SWITCH) and not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"safety.{f.name} must be a finite number >= 0, got {v!r}")
        if self.tps_fault_low_V >= self.tps_fault_high_V or self.app1_fault_low_V >= self.app1_fault_high_V \
                or self.app2_fault_low_V >= self.app2_fault_high_V:
            raise ValueError("safety: each fault band needs low_V < high_V")
        if self.tps_timeout_cycles <= 0 or self.tps_backstop_s <= 0 or self.tps_startup_s <= 0 \
                or self.tps_invalid_frames < 1:
            raise ValueError("safety: tps_timeout_cycles > 0, tps_backstop_s > 0, tps_startup_s > 0 and "
                             "tps_invalid_frames >= 1 required")
        for name in WHOLE_NUMBERS:               # counted, never truncated
            if not _whole(getattr(self, name)):
                raise ValueError(f"safety.{name} must be a whole number, got {getattr(self, name)!r}")
        self.e2e_sm().check("safety.e2e_")        # (the counts and the switch, true or false)

    def e2e_sm(self) -> SMConfig:
        """The E2E state machine's configuration (the ``e2e_*`` keys; whole numbers: :meth:`check`)."""
        return SMConfig(**{key.removeprefix("e2e_"): int(getattr(self, key)) for key in E2E_SM_KEYS},
                        transit_to_invalid_extended=self.e2e_transit_to_invalid_extended)

    def dtc_configs(self) -> list[DtcConfig]:
        counts = {code: (n, m) for code, n, m in self.debounce}
        return [DtcConfig(code, text, *counts.get(code, default), warning_indicator=lamp)
                for code, text, lamp, default in DTCS]

    def memory(self) -> DtcMemory:
        return DtcMemory(self.dtc_configs(), int(self.aging_cycles), int(self.wir_off_cycles))


@dataclass
class Decision:
    """What one control step runs with (``z`` None: no position feedback)."""

    state: int
    z: float | None            # measurement, rad
    supply_V: float
    target_max: float | None   # rad, None: the full range


class SafetyMonitor:
    """Plausibility and availability of the inputs, DTC reports, and the operating state.

    ``dt`` is the control period; ``pedal_cycle_s`` and ``supply_cycle_s`` are the DBC cycle
    times of ETC_PEDAL and ETC_SUPPLY (their timeouts are counted in control steps).
    """

    def configure(self, cfg: SafetyConfig) -> None:
        """Use these thresholds from the next check on (a calibration write; the state, the
        debounce counters and the DTC memory carry on)."""
        dt = self.dt
        self.cfg = cfg
        self._corr = math.radians(cfg.tps_correlation_deg)
        self._corr_weight = 1.0 / next(c.confirm_count for c in cfg.dtc_configs() if c.code == "P2135")
        self._max_res = math.radians(cfg.observer_max_residual_deg)
        self._margin = math.radians(cfg.observer_margin_deg)
        self._track_err = math.radians(cfg.tracking_error_deg)
        self._limit = math.radians(cfg.degraded_max_deg)
        self._pedal_timeout = int(math.ceil(cfg.pedal_timeout_cycles * self._pedal_cycle_s / dt - 1e-9))
        self._supply_timeout = int(math.ceil(cfg.supply_timeout_cycles * self._supply_cycle_s / dt - 1e-9))
        self._invalid_max = int(cfg.tps_invalid_frames)

    def __init__(self, cfg: SafetyConfig, dtcs: DtcMemory, tps: TpsDecoder, model: NominalModel,
                 dt: float, nominal_supply_V: float, pedal_cycle_s: float = 0.01,
                 supply_cycle_s: float = 0.01):
        self.dtcs = dtcs
        self.tps = tps
        self.dt = float(dt)
        self.nominal_supply_V = float(nominal_supply_V)
        self._pedal_cycle_s = pedal_cycle_s
        self._supply_cycle_s = supply_cycle_s
        self.configure(cfg)
        self.observer = StandardKalmanFilter(KFConfig(dt=dt), model)
        # TPS
        self.z: float | None = None      # measurement of this step (rad)
        self.tracks = 0                  # bit 0: track 1 in use, bit 1: track 2
        self._tps_seen = False
        self._tps_invalid_run = 0        # consecutive invalid TPS frames
        self._tps_unusable = False       # the stream's E2E state machine INVALID (tps_unusable)
        self._last_v = (math.nan, math.nan)   # the voltages of the last valid TPS frame
        self._observer_ready = False
        self._res = [0.0, 0.0, 0]        # residual sums of track 1, 2 and their count
        self._window_v = (0.0, 0.0)      # the voltages at the start of the disagreement
        self._varied = [False, False]    # whether each track's voltage changed since
        self._corr_mean = 0.0            # P2135: exponential mean of TPS1 - TPS2 (rad, tps_correlation)
        self.blame: int | None = None    # P2135: 1 or 2 = that track is wrong, 0 = cannot tell
        self._latch_rev = -1
        self._latch_blame: int | None = None
        self._latch = (False,) * 7
        # pedal
        self.pedal_tracks = 0
        self._last_app = (math.nan, math.nan)   # the voltages of the last valid pedal frame
        self._pedal_age: int | None = None       # steps since the last valid pedal frame
        self._pedal_frame_age: int | None = None  # steps since the last pedal frame, valid or not
        self._pedal_recovering = False
        self._pedal_valid_seen = False
        # supply
        self.supply_V = self.nominal_supply_V
        self._supply_age: int | None = None
        self._supply_frame_age: int | None = None
        self._supply_unusable = False
        self.state = STATE_INIT

    def _in_range(self, v: float, low_V: float, high_V: float, code_low: str, code_high: str) -> bool:
        """One sensor track's out-of-range DTCs (below low_V, above high_V); True when in range."""
        low, high = band_faults(v, low_V, high_V)
        self.dtcs.report(code_low, low)
        self.dtcs.report(code_high, high)
        return not (low or high)

    def _track_pair(self, v1: float, v2: float, last: tuple[float, float], low1_V: float, high1_V: float,
                    low2_V: float, high2_V: float, codes: tuple[str, ...]) -> tuple[bool, bool]:
        """A redundant sensor's two tracks in one frame: each track's out-of-range DTCs and, in
        range, its frozen DTC against ``last``, the voltages of the last valid frame (``codes``:
        track 1's low, high and frozen DTC, then track 2's). Returns which tracks are in range."""
        rep = self.dtcs.report
        in1 = self._in_range(v1, low1_V, high1_V, codes[0], codes[1])
        in2 = self._in_range(v2, low2_V, high2_V, codes[3], codes[4])
        if in1:
            rep(codes[2], frozen(v1, last[0]))
        if in2:
            rep(codes[5], frozen(v2, last[1]))
        return in1, in2

    # -- TPS ------------------------------------------------------------------------------
    def tps_frame(self, v1: float, v2: float) -> None:
        """A valid ETC_TPS frame: range and correlation checks, the measurement of this step."""
        cfg, rep = self.cfg, self.dtcs.report
        self._tps_seen = True
        self._tps_invalid_run = 0
        self._tps_unusable = False
        rep("U0407", False)
        rep("U0107", False)
        in1, in2 = self._track_pair(v1, v2, self._last_v, cfg.tps_fault_low_V, cfg.tps_fault_high_V,
                                    cfg.tps_fault_low_V, cfg.tps_fault_high_V, TPS_TRACK_DTCS)
        self._last_v = (v1, v2)
        a1, a2 = self.tps.angles(v1, v2)
        agree = True
        bad1, bad2 = self._latches()[:2]
        if in1 and in2 and not (bad1 or bad2):   # a track already out has told what is wrong
            self._corr_mean, disagree = tps_correlation(self._corr_mean, a1, a2, self._corr_weight, self._corr)
            agree = not disagree
            rep("P2135", not agree)
            if not agree and self.dtcs.failed("P2135") and self.blame is None:
                self._decide_blame()
            bad1, bad2 = self._latches()[:2]
        else:
            self._corr_mean = 0.0                # not judged: the mean starts afresh when it is again
        z, self.tracks = tps_measurement(in1 and not bad1, in2 and not bad2, a1, a2, self.tps.angle(v1, v2))
        # the observer: corrected only by samples that agree (or by the one trusted track)
        if self.tracks == 0:
            self.z = None
            return
        self.z = z
        if not self._observer_ready:
            self.observer.reset(z)
            self._observer_ready = True
        if self.tracks == 3 and not agree:
            x = self.observer.angle
            res = self._res
            if not res[2]:
                self._window_v = (v1, v2)
                self._varied = [False, False]
            else:
                self._varied[0] |= v1 != self._window_v[0]
                self._varied[1] |= v2 != self._window_v[1]
            res[0] += a1 - x
            res[1] += a2 - x
            res[2] += 1
        else:
            self.observer.update(z)
            self._res = [0.0, 0.0, 0]

    def _decide_blame(self) -> None:
        s1, s2, n = self._res
        if n == 0:
            self.blame = 0
            return
        if n > 1 and self._varied[0] != self._varied[1]:
            # one track's voltage did not change once over the disagreement while the other's
            # did: a frozen track (a healthy one carries noise of tens of ADC codes)
            self.blame = 2 if self._varied[0] else 1
            return
        r1, r2 = abs(s1 / n), abs(s2 / n)
        if r1 <= self._max_res and r2 - r1 >= self._margin:
            self.blame = 2
        elif r2 <= self._max_res and r1 - r2 >= self._margin:
            self.blame = 1
        else:
            self.blame = 0

    def _latches(self) -> tuple[bool, bool, bool, bool, bool, bool, bool]:
        """(TPS1 out, TPS2 out, APP1 out, APP2 out, P2138, limp-home, degraded by level 2
        monitoring: MONITOR_DEGRADED) from the faults latched in
        this operation cycle (testFailedThisOperationCycle); recomputed only when a status changed."""
        rev = self.dtcs.revision
        if rev != self._latch_rev or self.blame != self._latch_blame:
            f = self.dtcs.failed_this_cycle
            p2135 = f("P2135")
            if not p2135:
                self.blame = None                 # a new cycle or a clear forgets the verdict
            bad1 = f("P0122") or f("P0123") or f("P0121") or (p2135 and self.blame == 1)
            bad2 = f("P0222") or f("P0223") or f("P0221") or (p2135 and self.blame == 2)
            app1 = f("P2122") or f("P2123") or f("P2121")
            app2 = f("P2127") or f("P2128") or f("P2126")
            limp = (bad1 and bad2) or (p2135 and self.blame == 0) or f("P2101") or (app1 and app2)
            limp = limp or any(f(code) for code in MONITOR_LIMP)
            degraded = any(f(code) for code in MONITOR_DEGRADED)
            self._latch = (bad1, bad2, app1, app2, f("P2138"), limp, degraded)
            self._latch_rev, self._latch_blame = rev, self.blame
        return self._latch

    def tps_invalid(self) -> None:
        """An ETC_TPS frame that failed the E2E check: the last good sample is bridged for
        ``tps_invalid_frames - 1`` frames, then there is no measurement."""
        self._tps_invalid_run += 1
        self.dtcs.report("U0407", True)
        if self._tps_invalid_run >= self._invalid_max:
            self.z = None
            self.tracks = 0

    def tps_unusable(self) -> None:
        """An ETC_TPS frame while the stream's E2E state machine is INVALID (dbc.e2e_sm; the
        frame's own check may have passed): its data is not used, U0407 fails, and there is no
        measurement: limp-home until a frame comes with the machine VALID again."""
        self._tps_unusable = True
        self.dtcs.report("U0407", True)
        self.z = None
        self.tracks = 0

    def tps_silent(self, reports: int = 1) -> None:
        """The node clock: ETC_TPS silent beyond its timeout; ``reports`` U0107 checks failed."""
        for _ in range(reports):
            self.dtcs.report("U0107", True)
        self.state = STATE_LIMP_HOME

    # -- pedal and supply ----------------------------------------------------------------
    def pedal_frame(self, v1: float, v2: float) -> float | None:
        """A valid ETC_PEDAL frame: checks; returns the pedal position to use (None: none)."""
        cfg, rep = self.cfg, self.dtcs.report
        self._pedal_frame_age = 0
        rep("U0408", False)
        in1, in2 = self._track_pair(v1, v2, self._last_app, cfg.app1_fault_low_V, cfg.app1_fault_high_V,
                                    cfg.app2_fault_low_V, cfg.app2_fault_high_V, APP_TRACK_DTCS)
        self._last_app = (v1, v2)
        p1, p2 = app_positions(v1, v2)
        disagree = False
        _, _, app_bad1, app_bad2, _, _, _ = self._latches()
        if in1 and in2 and not (app_bad1 or app_bad2):   # a track already out has told what is wrong
            disagree = tracks_disagree(p1, p2, cfg.app_correlation)
            rep("P2138", disagree)
        _, _, app_bad1, app_bad2, p2138, _, _ = self._latches()
        use1, use2 = in1 and not app_bad1, in2 and not app_bad2
        if use1 and use2:
            if disagree or p2138:
                p, self.pedal_tracks = min(p1, p2), 3
            else:
                p, self.pedal_tracks = p1, 3      # APP1, as ecu.sensing always did
        elif use1:
            p, self.pedal_tracks = p1, 1
        elif use2:
            p, self.pedal_tracks = p2, 2
        else:
            self.pedal_tracks = 0
            return None
        self._pedal_valid_seen = True
        if self._pedal_recovering:
            if p > cfg.pedal_release_max:
                return p                          # tracked, but limp-home until released
            self._pedal_recovering = False
        self._pedal_age = 0
        return p

    def pedal_invalid(self) -> None:
        self._pedal_frame_age = 0
        self.dtcs.report("U0408", True)

    def pedal_unusable(self) -> None:
        """An ETC_PEDAL frame while the stream's E2E state machine is INVALID: not used, U0408
        fails, and the reaction is the pedal timeout's at once: limp-home until a frame with the
        machine VALID again shows the pedal released."""
        self.pedal_invalid()
        self._pedal_recovering = True

    def supply_frame(self, volts: float) -> None:
        cfg, rep = self.cfg, self.dtcs.report
        self._supply_frame_age = 0
        self._supply_age = 0
        self._supply_unusable = False
        rep("U0409", False)
        rep("P0562", volts < cfg.supply_low_V)
        rep("P0563", volts > cfg.supply_high_V)
        self.supply_V = float(volts)

    def supply_invalid(self) -> None:
        self._supply_frame_age = 0
        self.dtcs.report("U0409", True)

    def supply_unusable(self) -> None:
        """An ETC_SUPPLY frame while the stream's E2E state machine is INVALID: not used, U0409
        fails, and the reaction is the supply timeout's at once: Degraded on the nominal supply
        until a frame comes with the machine VALID again."""
        self.supply_invalid()
        self._supply_unusable = True

    # -- per control step ----------------------------------------------------------------
    def step(self, tick: bool = True) -> Decision:
        """Once per ETC_TPS frame, after :meth:`tps_frame` or :meth:`tps_invalid`. ``tick``: the
        frame is a tick of the sender's cycle (in sequence, or one whose CRC failed); a frame out
        of sequence (WRONGSEQUENCE: a sender restarted, or another sender on the ID) is no time
        for the pedal and supply timeouts, which are counted in these ticks: a sender that put
        a frame behind each genuine one would otherwise run them out at twice the pace."""
        cfg, rep = self.cfg, self.dtcs.report
        # pedal and supply timeouts, counted in control steps from the first step on
        n = 1 if tick else 0
        self._pedal_age = (self._pedal_age or 0) + n
        self._pedal_frame_age = (self._pedal_frame_age or 0) + n
        self._supply_age = (self._supply_age or 0) + n
        self._supply_frame_age = (self._supply_frame_age or 0) + n
        if self._pedal_age > self._pedal_timeout:
            self._pedal_recovering = True         # until a valid frame shows the pedal released
        rep("U0108", self._pedal_frame_age > self._pedal_timeout)
        supply_lost = self._supply_age > self._supply_timeout or self._supply_unusable
        rep("U0109", self._supply_frame_age > self._supply_timeout)
        supply = self.nominal_supply_V if supply_lost else self.supply_V
        z = self.z
        # present and latched faults -> state
        bad1, bad2, app_bad1, app_bad2, p2138, limp, function_degraded = self._latches()
        degraded = bad1 or bad2 or app_bad1 or app_bad2 or p2138 or function_degraded
        if z is None and (self._tps_seen or self._tps_invalid_run >= self._invalid_max or self._tps_unusable):
            limp = True                           # no position feedback
        if self._pedal_recovering or supply < cfg.supply_min_control_V:
            limp = True
        if supply_lost:
            degraded = True
        if limp:
            state = STATE_LIMP_HOME
        elif z is None or not self._pedal_valid_seen:
            state = STATE_INIT
        elif degraded:
            state = STATE_DEGRADED
        else:
            state = STATE_NORMAL
        self.state = state
        return Decision(state, z, supply, self._limit if state == STATE_DEGRADED else None)

    def after_step(self, z: float | None, target: float, volts_applied: float, enabled: bool) -> None:
        """The step's outcome: P2101 (while the motor runs), and the observer's prediction
        with the voltage now applied over the next period."""
        if enabled and z is not None:
            self.dtcs.report("P2101", off_target(z, target, self._track_err))
        if self._observer_ready:
            self.observer.predict(volts_applied if enabled else 0.0)
