"""The ECU node: event-driven, one control step and one motor command per ETC_TPS frame.

:class:`EcuCore` is the ECU without a bus: ``handle(frame_id, data)`` takes one received frame
and returns the frames to send, ``tick(now_s)`` runs the receive timeouts on a clock the caller
owns, ``diag_request(payload, now_s)`` answers one UDS request; tests and fuzzers drive it
directly. :class:`EcuNode` puts it on a python-can bus, with ISO-TP (can-isotp) for UDS, in
one thread.

Per ETC_TPS frame (``GenMsgCycleTime`` 1 ms):

1. check length, CRC and alive counter (dbc.codec); a repeated counter is no new data and
   triggers nothing; a frame failing the check is counted and the step runs on the last good
   measurement (ecu.safety bridges ``tps_invalid_frames - 1`` of them, then limp-home);
2. the safety monitor (ecu.safety): range and correlation checks, DTC reports, which tracks to
   use, the state (Init, Normal, Degraded, LimpHome);
3. pedal samples -> target with slope (ecu.sensing), limited in Degraded;
4. controller step -> armature voltage -> duty = u / supply voltage, within the duty limit;
   MotorEnable 0 and duty 0 outside Normal and Degraded;
5. E-Gas level 2 monitoring of the step (ecu.monitoring) and its reactions; level 3 (ecu.flow)
   checks the step's checkpoints and time;
6. send ETC_ECU_STATUS, then ETC_MOTOR_CMD.

**Authentication** (dbc/secoc.py; ``EcuCore(secoc=Endpoint)``, what the ``ecu`` command always
runs with). After the E2E check, every ETC_TPS and ETC_PEDAL frame must verify its MAC and
freshness. One that does not is dropped (no step, no answer, the alive counter untouched) and
counted (``Faults.auth``; before the first synchronisation ``Faults.unsynced``); it reports
U1107 (ETC_TPS) or U1108 (ETC_PEDAL) failed, and a verified frame reports it passed only after
``AUTH_CLEAN_FRAMES`` verified frames in a row, so forged frames interleaved with genuine ones
still confirm it. ``[safety] tps_invalid_frames`` (3) unauthentic ETC_TPS frames in a row are
handled as a TPS timeout: the safe command at once, limp-home until a genuine frame comes; a
pedal that only sends unauthentic frames times out (U0108, limp-home). Until every stream it
receives is synchronised the ECU runs no step. Sync requests it has to send and the responses
to the plant's requests collect in :attr:`EcuCore.sync_out` (raw frames) for the node to send.
Without an endpoint (``secoc=None``: the control-logic unit tests) nothing is authenticated.

**Retransmissions.** With SecOC, an ETC_TPS frame that repeats the alive counter of the frame
just answered but verifies (fresh freshness: only the key holder can send it) is the sensor
sending the same sample again because it got no answer (a lockstep plant does that after
``RETRANSMIT_S``, e.g. when a flood made the bus drop a frame): the ECU sends its last STATUS
and CMD again (fresh freshness) and runs no step. Without SecOC a repeated counter triggers
nothing, as E2E profile 2 says.

Both answers carry, as their E2E alive counter, the counter of the ETC_TPS frame that triggered
the step (after a TPS frame with a bad CRC: the last good counter + 1). The counter still
advances by one per frame in normal operation, a skipped step shows as a jump of two, and
whoever reads the bus can pair each answer with the sensor frame it answers: the lockstep plant
waits for the command of its own tick, and the log reader pairs STATUS(k) with TRUTH(k) however
late the answer came.

**TPS timeout** (``tick``, on the node's clock). After ``[safety] tps_timeout_cycles`` cycle
times (2 ms) without an ETC_TPS frame, counted from the arrival of the last one (the kernel's
receive timestamp where the interface gives one), ``tick`` returns the safe
command, ETC_MOTOR_CMD with MotorEnable 0 and duty 0, and the ECU is in limp-home; U0107 then
gets one failed check per further cycle time of silence (confirmed after its debounce). Waking
up and sending take 0.1-0.5 ms here, so the safe command is on the bus within three cycle times
(3 ms) of the last frame.

That deadline is a wall-clock one, and it supervises a *cyclic* sender: with the default
``tps_deadline = "cyclic"`` it is in force while the frames keep their cycle (over the last 32
intervals the mean within 10 % and the median within 25 % of GenMsgCycleTime), which a realtime
plant or a real sensor does, however much single frames jitter. A lockstep plant paces its frames by the ECU's answers (here 0.1-0.3 ms apart, faster
than real time) and pauses whenever the operating system or its own log writer holds it up
(a .blf container flush takes 4-5 ms, every ~800 ticks): such a sender is only held to the
backstop ``tps_backstop_s`` (1 s), so a pause of the simulation does not read as a lost
sensor. ``tps_deadline = "always"`` holds any sender to the 2 ms deadline (a killed
lockstep plant then gets its safe command within 3 ms too), ``"off"`` to none.

The safe command repeats the alive counter of the last step, so a lockstep plant that is only
slow ignores it as the answer to a tick it has already applied, while a realtime plant, which
takes every command as it comes, applies it at once. If the next ETC_TPS frame then arrives with
the following counter (nothing was lost: the sender was late, not gone), the ECU first repeats
its last regular command (same counter), so that the last command on the bus for every tick is
the one the plant applied, and then answers the new frame normally: a late frame ends
limp-home at once (communication faults do not latch). If frames were lost, the controller
starts afresh from the new measurement.
"""

from __future__ import annotations

import collections
import copy
import dataclasses
import logging
import math
import time
from dataclasses import dataclass, fields
from pathlib import Path

import can
import isotp

import dbc
from dbc.bus import Recorder, UsageError
from dbc import secoc as sec
from dbc.codec import AliveCounter, Codec, FrameError
from ecu import dids, dtc
from ecu.ids import IntrusionDetector
from ecu.calibration import Calibration, section
from ecu.controllers import CONTROLLERS, Controller, make
from ecu.controllers.backstepping import nominal_model
from ecu.flow import CP_CONTROL, CP_INPUT, CP_MONITOR, CP_OUTPUT, CP_TARGET, FlowMonitor
from ecu.inject import Injection, Injector
from ecu.monitoring import EV_ESTIMATOR, FunctionMonitor, MonitorBounds, MonitorConfig, monitor_step
from ecu.safety import (STATE_DEGRADED, STATE_INIT, STATE_LIMP_HOME, STATE_NAMES, STATE_NORMAL,
                        SafetyConfig, SafetyMonitor)
from ecu.sensing import PedalTarget, TpsDecoder
from ecu.uds import UdsConfig, UdsServer
from ecu.xcp import XcpIds, attach
from ecu.xcp import protocol as xcp_protocol
from ecu.xcp.daq import MAX_DAQ
from ecu.xcp.memory import WORKING_PAGE, Characteristic, a2l_name

log = logging.getLogger(__name__)

__all__ = ["STATE_INIT", "STATE_NORMAL", "STATE_DEGRADED", "STATE_LIMP_HOME", "STATE_NAMES",
           "Faults", "EcuCore", "EcuNode", "DiagLink", "SAFE_COMMAND"]

#: The ETC_TPS frames count as cyclic when, over the last CYCLIC_WINDOW intervals, the mean is
#: within CYCLIC_MEAN_TOLERANCE of their cycle time and the median within
#: CYCLIC_MEDIAN_TOLERANCE (see EcuCore.tps_timeout_s). A sender on the wall clock keeps its
#: mean exactly however much single frames jitter or bunch up after a delay; the median keeps
#: one long pause of a faster-than-real-time lockstep plant from pulling its mean into the band.
CYCLIC_WINDOW = 32
CYCLIC_MEAN_TOLERANCE = 0.1
CYCLIC_MEDIAN_TOLERANCE = 0.25

#: Verified frames in a row after which an authentication DTC (U1107, U1108) reports passed.
AUTH_CLEAN_FRAMES = 100

#: What the ECU commands when it may not drive the motor.
SAFE_COMMAND = {"MotorEnable": 0, "DutyCycle_pct": 0.0}


@dataclass
class Faults:
    """Counted receive/transmit faults (never raised: the ECU keeps running)."""

    unknown_id: int = 0
    length: int = 0
    checksum: int = 0
    sequence: int = 0
    repeated: int = 0
    timeout: int = 0          # ETC_TPS timeouts (safe commands sent)
    tx_error: int = 0
    bus_error: int = 0
    isotp: int = 0            # ISO-TP protocol errors on the diagnostic link
    auth: int = 0             # SecOC: MAC or freshness failed (dropped)
    unsynced: int = 0         # SecOC: dropped before the freshness was synchronised
    reanswered: int = 0       # authenticated ETC_TPS retransmissions answered again

    def total(self) -> int:
        return sum(getattr(self, f.name) for f in fields(self))


class EcuCore:
    """The ECU's logic between received frames and frames to send (no bus, no clock).

    ``dtcs`` may be given to share a fault memory (it survives :meth:`reset`, as the DTC memory
    of a real ECU survives an ECUReset); by default one is built from ``[safety]``.
    ``injections`` are software faults to inject (ecu.inject, ``ecu --inject``).

    Level 2 and 3 monitoring (ecu/monitoring.py, ecu/flow.py) run in every control step: the
    function monitor ``fmon`` on the raw measurement, the target, the estimate and the applied
    voltage; the program-flow monitor ``flow`` over the step's checkpoints. On an implausible
    estimate (P1630) the controller is re-initialised on the measurement; at the
    ``[monitoring] estimator_degrade_count``-th time in the operation cycle (P1631) the
    ``fallback_controller`` (raw measurement, no filter) takes over, Degraded.
    """

    def __init__(self, codec: Codec, cal: Calibration, controller: Controller,
                 faults: Faults | None = None, dtcs: dtc.DtcMemory | None = None,
                 secoc: sec.Endpoint | None = None, uds_secret: int | None = None,
                 injections: tuple[Injection, ...] | list[Injection] = ()):
        self.codec = codec
        self.secoc = secoc
        #: Raw frames (frame ID, data) to send: SecOC sync requests and responses.
        self.sync_out: list[tuple[int, bytes]] = []
        self._frame_ids = {s.name: s.frame_id for s in codec.specs}
        self._auth_run = 0                       # unauthentic ETC_TPS frames in a row
        self._auth_clean = {}                    # frame ID -> verified frames since the last failure
        self.cal = cal
        self.controller = controller
        self.primary_name = controller.name
        self.faults = faults if faults is not None else Faults()
        act = section(self.cal, "actuator")
        self.dt = float(act["control_period_s"])
        self.duty_limit_pct = 100.0 * float(act["duty_limit"])
        self.nominal_supply_V = float(act["nominal_supply_V"])
        self.safety_cfg = SafetyConfig.from_calibration(cal.get("safety", {}))
        self.dtcs = dtcs if dtcs is not None else self.safety_cfg.memory()
        self._model = nominal_model(cal)
        self._tps_id = codec.spec(dbc.TPS).frame_id
        self._pedal_id = codec.spec(dbc.PEDAL).frame_id
        self._supply_id = codec.spec(dbc.SUPPLY).frame_id
        uds = cal.get("uds", {})
        self.uds_request_id = int(uds.get("request_id", 0x7E0))
        self.uds_response_id = int(uds.get("response_id", 0x7E8))
        self._ignored = {codec.spec(n).frame_id for n in (dbc.MOTOR_CMD, dbc.STATUS, dbc.TRUTH)}
        self._ignored |= {self.uds_request_id, self.uds_response_id}   # diagnostics: known IDs
        self.xcp_ids = XcpIds.from_calibration(cal.get("xcp", {}))
        self._ignored |= {self.xcp_ids.cmd, self.xcp_ids.res} | set(range(self.xcp_ids.daq, self.xcp_ids.daq + MAX_DAQ))
        self._tps_cycle_s = codec.spec(dbc.TPS).cycle_time_s or self.dt
        self._pedal_cycle_s = codec.spec(dbc.PEDAL).cycle_time_s or 0.002
        self._supply_cycle_s = codec.spec(dbc.SUPPLY).cycle_time_s or 0.01
        self._tps_timeout_s = self.safety_cfg.tps_timeout_cycles * self._tps_cycle_s
        self._tps_backstop_s = self.safety_cfg.tps_backstop_s
        self._deadline_mode = self.safety_cfg.tps_deadline
        sts = codec.spec(dbc.STATUS)
        self._k_max = sts.limits("GainK1")[1]
        self._angle_lim = sts.limits("TargetAngle_deg")
        self.steps = 0
        #: intrusion detection (ecu/ids.py): its counters survive an ECUReset, as the DTCs do
        #: (XCP commands are not rate-judged: a calibration tool's uploads come in bursts)
        self.ids = IntrusionDetector(codec, self.dtcs, extra_event_ids=(self.uds_request_id,))
        self.mon_cfg = MonitorConfig.from_calibration(cal.get("monitoring", {}))
        if self.mon_cfg.fallback_controller not in CONTROLLERS:
            raise ValueError(f"monitoring.fallback_controller: unknown controller {self.mon_cfg.fallback_controller!r}")
        self.mon_bounds = MonitorBounds.derive(cal, controller.name, self.mon_cfg)
        self.injector = Injector(injections, self.dt) if injections else None
        uds_cfg = UdsConfig.from_calibration(uds)
        if uds_secret is None:        # no key given: the development key's, as the ecu command would
            uds_secret = sec.uds_secret(sec.DEV_KEY, str(uds.get("vin", "1ETCEMU0000000001")))
        uds_cfg = dataclasses.replace(uds_cfg, security_secret=uds_secret)
        self.uds = UdsServer(uds_cfg, dids.build(self), self.dtcs,
                             on_reset=self._on_ecu_reset, on_clear=self._on_clear)
        #: Set when the fault memory should be written now (after a clear or a reset).
        self.nvm_request = False
        #: The calibration the ECU started with (the XCP reference page; ECUReset returns to it).
        self.reference_cal = copy.deepcopy(cal)
        #: Calibration changes waiting for the next control step (applied there, in order).
        self._pending: list = []
        #: DAQ frames of the last step: (CAN ID, None for the XCP RES ID; data). The node sends them.
        self.xcp_tx: list[tuple[int | None, bytes]] = []
        self.duty_pct = 0.0
        self.xcp, self.xcp_secret_source = attach(self, dids.software_version())
        self._daq_events = self.xcp.daq._by_event
        self._init_application()

    def _init_application(self) -> None:
        """What starts afresh at power-up and at every ECUReset (the fault memory does not)."""
        sensing = section(self.cal, "sensing")
        self.tps = TpsDecoder(sensing)
        self.target = PedalTarget(sensing, self.dt, self._pedal_cycle_s)
        self.monitor = SafetyMonitor(self.safety_cfg, self.dtcs, self.tps, self._model, self.dt,
                                     self.nominal_supply_V, self._pedal_cycle_s, self._supply_cycle_s)
        self._init_monitoring()
        self.z = math.nan
        self._alive = {i: AliveCounter(max_delta=2) for i in (self._tps_id, self._pedal_id, self._supply_id)}
        self.step_counter = 15   # alive counter of the TPS frame being answered
        self.estimate = 0.0
        self.target_angle = 0.0
        self.target_limit: float | None = None
        self.supply_V = self.nominal_supply_V
        self._last_cmd: dict | None = None
        self._last_answer: tuple | None = None   # the last step's STATUS and CMD (retransmissions)
        self._tps_last_s: float | None = None    # arrival of the last ETC_TPS frame
        self._tps_rx_s: float | None = None
        self._intervals: collections.deque = collections.deque()   # the last CYCLIC_WINDOW intervals
        self._interval_sum = 0.0
        #: The ETC_TPS frames keep their cycle (see CYCLIC_WINDOW above).
        self.tps_cyclic = False
        self._timed_out = False
        self._silence_reports = 0

    def _init_monitoring(self) -> None:
        """Level 2 and 3 monitors for a new operation cycle (or after a clear)."""
        self.fmon = FunctionMonitor(self.mon_bounds, self.dtcs)
        self.flow = FlowMonitor(self.mon_cfg.step_budget_fraction * self.dt, int(self.mon_cfg.flow_confirm),
                                self.dtcs)

    @property
    def state(self) -> int:
        return self.monitor.state

    # -- receive -------------------------------------------------------------------------
    def handle(self, frame_id: int, data: bytes, now_s: float | None = None) -> list[tuple[str, dict, int]]:
        """Process one received frame; return the frames (name, signals, counter) to send, in
        order. ``now_s`` (monotonic seconds) arms the ETC_TPS timeout (see :meth:`tick`)."""
        self.ids.frame(frame_id, now_s)
        if frame_id in self._ignored:
            return []
        ep = self.secoc
        if ep is not None and frame_id in ep.sync_ids:
            self.sync_out += ep.on_sync(frame_id, data, now_s)
            return []
        mon = self.monitor
        try:
            spec, values = self.codec.decode(frame_id, data)
        except FrameError as exc:
            setattr(self.faults, exc.kind, getattr(self.faults, exc.kind) + 1)
            if exc.kind == "unknown_id":
                return []
            if frame_id == self._tps_id:
                out = self._tps_arrival(now_s, (self.step_counter + 1) & 0xF)
                self.step_counter = (self.step_counter + 1) & 0xF
                mon.tps_invalid()
                return out + self._control_step()     # the step runs, on the last good sample
            if frame_id == self._pedal_id:
                mon.pedal_invalid()
            else:
                mon.supply_invalid()
            return []
        if ep is not None and frame_id in ep.rx:
            verdict = ep.verify(frame_id, data)
            if verdict != sec.OK or not ep.synced:
                return self._unauthentic(frame_id, verdict, now_s)
            clean = self._auth_clean.get(frame_id, 0) + 1
            self._auth_clean[frame_id] = clean
            if clean == AUTH_CLEAN_FRAMES:
                self.dtcs.report("U1107" if frame_id == self._tps_id else "U1108", False)
            if frame_id == self._tps_id:
                self._auth_run = 0
        counter = values[spec.counter_signal]
        status = self._alive[frame_id].check(counter)
        if status == AliveCounter.REPEATED:
            self.faults.repeated += 1
            if ep is not None and frame_id == self._tps_id and self._last_answer is not None \
                    and counter == self.step_counter:
                self.faults.reanswered += 1      # an authenticated retransmission: the answer again
                return list(self._last_answer)
            return []
        if frame_id == self._tps_id:
            resync = self._timed_out
            out = self._tps_arrival(now_s, counter)
            self.step_counter = counter
            if status == AliveCounter.WRONG_SEQUENCE and not resync:
                self.faults.sequence += 1
                mon.tps_invalid()
            else:
                mon.tps_frame(values["TPS1_Voltage"], values["TPS2_Voltage"])
            return out + self._control_step()
        if status == AliveCounter.WRONG_SEQUENCE:
            self.faults.sequence += 1
            if frame_id == self._pedal_id:
                mon.pedal_invalid()
            else:
                mon.supply_invalid()
            return []
        if frame_id == self._pedal_id:
            position = mon.pedal_frame(values["APP1_Voltage"], values["APP2_Voltage"])
            if position is not None:
                self.target.pedal(position)
        else:
            mon.supply_frame(values["SupplyVoltage_V"])
        return []

    def _unauthentic(self, frame_id: int, verdict: str, now_s: float | None) -> list[tuple[str, dict, int]]:
        """A frame that failed SecOC (or came before every stream was synchronised): dropped,
        counted, reported; the safe command after a run on ETC_TPS (see the module docs)."""
        out: list[tuple[str, dict, int]] = []
        if verdict != sec.FAILED:
            self.faults.unsynced += 1
        else:
            self.faults.auth += 1
            self._auth_clean[frame_id] = 0
            if frame_id == self._tps_id:
                self.dtcs.report("U1107", True)
                self._auth_run += 1
                if self._auth_run >= self.safety_cfg.tps_invalid_frames and not self._timed_out:
                    self._timed_out = True                 # as on a timeout: safe command, limp-home
                    self.monitor.state = STATE_LIMP_HOME
                    out.append((dbc.MOTOR_CMD, dict(SAFE_COMMAND), self.step_counter))
            else:
                self.dtcs.report("U1108", True)
        self.sync_out += self.secoc.requests(now_s)
        return out

    def start_sync(self, now_s: float | None) -> None:
        """Ask for the freshness of every stream not yet synchronised (the node calls this at
        start and from :meth:`tick`; SYNC_RETRY_S apart)."""
        if self.secoc is not None:
            self.sync_out += self.secoc.requests(now_s)

    def take_sync(self) -> list[tuple[int, bytes]]:
        out, self.sync_out = self.sync_out, []
        return out

    def encode(self, name: str, signals: dict, counter: int) -> bytes:
        """A frame this ECU sends: the codec's encoding, authenticated where the DBC says so."""
        data = self.codec.encode(name, signals, counter)
        if self.secoc is not None:
            data = self.secoc.protect(self._frame_ids[name], data)
        return data

    def _tps_arrival(self, now_s: float | None, counter: int) -> list[tuple[str, dict, int]]:
        """A frame on the ETC_TPS ID: restarts the timeout; after a timeout, either repeats the
        last regular command (the frame is the next one: it was late, not lost) or makes the
        controller start afresh (frames were lost)."""
        if now_s is not None:
            if self._tps_rx_s is not None:
                self._intervals.append(now_s - self._tps_rx_s)
                self._interval_sum += now_s - self._tps_rx_s
                if len(self._intervals) > CYCLIC_WINDOW:
                    self._interval_sum -= self._intervals.popleft()
                if len(self._intervals) == CYCLIC_WINDOW:
                    cycle = self._tps_cycle_s
                    cyclic = abs(self._interval_sum / CYCLIC_WINDOW - cycle) <= CYCLIC_MEAN_TOLERANCE * cycle
                    if cyclic:
                        median = sorted(self._intervals)[CYCLIC_WINDOW // 2]
                        cyclic = abs(median - cycle) <= CYCLIC_MEDIAN_TOLERANCE * cycle
                    self.tps_cyclic = cyclic
            self._tps_rx_s = self._tps_last_s = now_s
        out: list[tuple[str, dict, int]] = []
        if self._timed_out:
            self._timed_out = False
            self._silence_reports = 0
            if counter == (self.step_counter + 1) & 0xF and self._last_cmd is not None:
                out.append((dbc.MOTOR_CMD, self._last_cmd, self.step_counter))
            else:
                self.z = math.nan
        return out

    # -- the clock -----------------------------------------------------------------------
    def _deadline(self, limit: float) -> float:
        return self._tps_last_s + limit

    def tps_timeout_s(self) -> float | None:
        """The ETC_TPS deadline in force (s after the arrival of the last frame), None: none.

        ``[safety] tps_deadline``: "always" supervises ``tps_timeout_cycles`` cycle times;
        "cyclic" (default) does so while the frames keep their cycle and otherwise only the
        backstop ``tps_backstop_s``; "off" supervises nothing."""
        mode = self._deadline_mode
        if mode == "off":
            return None
        if mode == "always" or self.tps_cyclic:
            return self._tps_timeout_s
        return self._tps_backstop_s

    def tick(self, now_s: float) -> list[tuple[str, dict, int]]:
        """Timers at ``now_s``: the UDS S3 timer and the ETC_TPS timeout. Returns the safe
        command when the timeout has just expired, [] otherwise."""
        self.uds.tick(now_s)
        self.ids.tick(now_s)
        if self.secoc is not None and not self.secoc.synced:
            self.sync_out += self.secoc.requests(now_s)
        limit = self.tps_timeout_s()
        if self._tps_last_s is None or limit is None:
            return []
        deadline = self._deadline(limit)
        if now_s < deadline:
            return []
        out: list[tuple[str, dict, int]] = []
        if not self._timed_out:
            self._timed_out = True
            self.faults.timeout += 1
            out.append((dbc.MOTOR_CMD, dict(SAFE_COMMAND), self.step_counter))
        # one failed U0107 check per cycle time of silence after the timeout (catching up)
        due = int((now_s - deadline) / self._tps_cycle_s) + 1
        cap = self.dtcs.config("U0107").confirm_count
        n = min(due - self._silence_reports, cap)
        if n > 0:
            self.monitor.tps_silent(n)
        self._silence_reports = max(self._silence_reports, due)
        return out

    def next_deadline(self) -> float | None:
        """When :meth:`tick` has something to do next (monotonic s), None if nothing is due."""
        limit = self.tps_timeout_s()
        if self._tps_last_s is None or limit is None:
            return None
        if not self._timed_out:
            return self._deadline(limit)
        if self.dtcs.failed("U0107"):
            return None
        return self._deadline(limit) + self._silence_reports * self._tps_cycle_s

    # -- control -------------------------------------------------------------------------
    def _control_step(self) -> list[tuple[str, dict, int]]:
        if self._pending:                         # calibration writes since the last step
            self._apply_pending()
        mon, flow, inj = self.monitor, self.flow, self.injector
        flow.begin()
        primary = not self.fmon.fallback_active
        if inj is not None:
            inj.begin_step(self.steps)
            if primary:
                self.controller.gain_scale = inj.gain_scale
        d = mon.step()
        flow.checkpoint(CP_INPUT)
        z = d.z
        if z is not None:
            if math.isnan(self.z):
                self.controller.reset(z)
            self.z = z
        r, dr, ddr = self.target.step()
        if d.target_max is not None and r > d.target_max:
            r, dr, ddr = d.target_max, 0.0, 0.0
        supply = d.supply_V
        run = d.state in (STATE_NORMAL, STATE_DEGRADED) and z is not None
        flow.checkpoint(CP_TARGET)
        duty = 0.0
        if run:
            if inj is not None and primary:
                u = self.controller.step(self.z + inj.offset, r, dr, ddr, supply)
                inj.overrun()
            else:
                u = self.controller.step(self.z, r, dr, ddr, supply)
            flow.checkpoint(CP_CONTROL)
            duty = 100.0 * u / supply
            if duty != duty:                      # not a number: never drive on it
                run, duty = False, 0.0
            else:
                duty = max(-self.duty_limit_pct, min(self.duty_limit_pct, duty))
        volts = duty * 0.01 * supply
        mon.after_step(z, r, volts, run)
        c = self.controller
        fmon = self.fmon
        ev = monitor_step(fmon.mc, fmon.ms, self.z, r, c.estimate, volts, supply, run)   # FunctionMonitor.step, inlined
        if ev or fmon.est_failed:
            fmon.report(ev)
            if ev & EV_ESTIMATOR:
                self._estimator_implausible()
                c = self.controller
        flow.checkpoint(CP_MONITOR)
        self.steps += 1
        self.ids.step()
        est = c.estimate if run else (0.0 if math.isnan(self.z) else self.z)
        if not math.isfinite(est):
            est = 0.0
        self.estimate, self.target_angle, self.target_limit, self.supply_V = est, r, d.target_max, supply
        lo, hi = self._angle_lim
        k1 = c.k1 if math.isfinite(c.k1) else 0.0
        k2 = c.k2 if math.isfinite(c.k2) else 0.0
        status = {
            "EcuState": d.state,
            "ActiveDtcCount": min(31, self.dtcs.active_count()),
            "TargetAngle_deg": min(hi, max(lo, math.degrees(r))),
            "EstimatedAngle_deg": min(hi, max(lo, math.degrees(est))),
            "GainK1": min(self._k_max, max(0.0, k1)),
            "GainK2": min(self._k_max, max(0.0, k2)),
        }
        cmd = {"MotorEnable": 1 if run else 0, "DutyCycle_pct": duty}
        self._last_cmd = cmd
        self._last_answer = ((dbc.STATUS, status, self.step_counter), (dbc.MOTOR_CMD, cmd, self.step_counter))
        self.duty_pct = duty
        ev_1ms, ev_10ms = self._daq_events
        if ev_1ms or ev_10ms:                     # DAQ: the 1 ms event, every 10th step the 10 ms one
            xcp = self.xcp
            if ev_1ms:
                xcp.event(0, self.steps, self.xcp_tx)
            if ev_10ms and self.steps % 10 == 0:
                xcp.event(1, self.steps, self.xcp_tx)
        flow.checkpoint(CP_OUTPUT)
        flow.end()
        return list(self._last_answer)

    def _estimator_implausible(self) -> None:
        """P1630 (ecu.monitoring): re-initialise the estimator on the measurement (the KLF's
        window re-centred on it: a point mass at z); at the ``estimator_degrade_count``-th time
        in the operation cycle the fallback controller takes over (P1631: Degraded)."""
        if self.injector is not None:
            self.injector.estimator_reset()
        fmon = self.fmon
        if fmon.est_violations >= fmon.bounds.degrade_count and not fmon.fallback_active:
            self.controller = make(fmon.bounds.fallback, self.cal, self.dt)
            fmon.fallback_active = True
        self.controller.reset(self.z)

    # -- diagnostics ---------------------------------------------------------------------
    def diag_request(self, payload: bytes, now_s: float) -> bytes | None:
        """One UDS request (a complete ISO-TP payload) -> its response payload (None: none)."""
        return self.uds.handle(payload, now_s)

    def _on_ecu_reset(self, kind: int) -> None:
        """ECUReset: a new operation cycle; the application restarts on the reference page
        (the calibration the ECU started with: writes over XCP or UDS are undone), the fault
        memory survives."""
        self.dtcs.start_operation_cycle()
        for name, table in self.reference_cal.items():
            self.cal[name] = copy.deepcopy(table)
        self.xcp.reset()
        self._pending.clear()
        self._use_safety(SafetyConfig.from_calibration(self.cal.get("safety", {})))
        self.controller = make(self.primary_name, self.cal, self.dt)
        self._init_application()
        self.nvm_request = True

    def _on_clear(self) -> None:
        """ClearDiagnosticInformation: the latched reactions end, so the level 2 and 3 monitors
        start afresh and the primary controller takes over again from the fallback."""
        if self.fmon.fallback_active:
            self.controller = make(self.primary_name, self.cal, self.dt)
            if not math.isnan(self.z):
                self.controller.reset(self.z)
        self._init_monitoring()
        self.nvm_request = True

    def set_gains(self, section_name: str, values: dict[str, float]) -> None:
        """A calibration write over UDS: the same path as an XCP write to the working page (and
        undone by ECUReset), applied at once: a UDS read that follows sees it."""
        for key, value in values.items():
            char = self.xcp.pages.by_name(a2l_name(section_name, key))
            if self.commit_characteristic(char, float(value)):
                self.xcp.set_value(char, float(value))
        self._apply_pending()

    def _apply_pending(self) -> None:
        for apply in self._pending:
            apply()
        self._pending.clear()

    # -- calibration (XCP working page, UDS writes) ----------------------------------------
    def commit_characteristic(self, char: Characteristic, value) -> bool:
        """A complete characteristic written to the working page (inside its limits): checked
        by building what uses it, applied at the next control step. False: refused (the
        combination is invalid, e.g. a fault band with low >= high), nothing changes.

        While the ECU runs on the reference page the value is only kept on the working page
        (:meth:`select_page` applies it when the ECU returns to that page)."""
        if self.xcp.ecu_page != WORKING_PAGE:
            return True
        table = self.cal[char.section]
        old = table[char.key]
        table[char.key] = value
        try:
            action = self._prepare(char.section, char.key)
        except (ValueError, TypeError, ArithmeticError) as exc:
            table[char.key] = old
            log.info("XCP: %s = %r refused: %s", char.name, value, exc)
            return False
        if action is not None:
            self._pending.append(action)
        return True

    def _prepare(self, section_name: str, key: str):
        """What applies a changed calibration value at the next step (None: nothing runs on it now).

        Keys a law reads from an attribute every step (``live_parameters``) are set in place;
        any other key of the running controller's sections builds a new controller, which
        starts from the current measurement. Building costs what starting the ECU costs (a
        fuzzy gain map: about 0.1 s, in the node's thread): tune fuzzy sets and filter
        structure with the plant in lockstep. Safety thresholds reconfigure the monitor and
        the DTC debounce in place."""
        c = self.controller
        if section_name == "safety":
            cfg = SafetyConfig.from_calibration(self.cal["safety"])
            cfg.dtc_configs()
            return lambda: self._use_safety(cfg)
        if section_name not in c.sections:
            return None
        if section_name == c.name and key in c.live_parameters:
            value = float(self.cal[section_name][key])
            return lambda: setattr(self.controller, key, value)
        new = make(c.name, self.cal, self.dt)
        return lambda: self._swap_controller(new)

    def _swap_controller(self, new: Controller) -> None:
        if not math.isnan(self.z):
            new.reset(self.z)
        self.controller = new

    def _use_safety(self, cfg: SafetyConfig) -> None:
        self.safety_cfg = cfg
        self.monitor.configure(cfg)
        self.dtcs.reconfigure(cfg.dtc_configs(), int(cfg.aging_cycles), int(cfg.wir_off_cycles))
        self._tps_timeout_s = cfg.tps_timeout_cycles * self._tps_cycle_s
        self._tps_backstop_s = cfg.tps_backstop_s
        self._deadline_mode = cfg.tps_deadline

    def select_page(self, page: int) -> None:
        """The ECU switches to calibration page ``page`` (SET_CAL_PAGE, COPY_CAL_PAGE): every
        characteristic takes that page's value at the next control step."""
        pages = self.xcp.pages
        for char in pages.chars:
            self.cal[char.section][char.key] = pages.value(char, page)
        try:
            safety = SafetyConfig.from_calibration(self.cal["safety"])
            new = make(self.controller.name, self.cal, self.dt)
        except (ValueError, TypeError, ArithmeticError) as exc:
            log.error("XCP: calibration page %d unusable (%s); the ECU keeps its values", page, exc)
            return
        self._pending += [lambda: self._use_safety(safety), lambda: self._swap_controller(new)]

    def working_calibration(self) -> Calibration:
        """The calibration with every characteristic as the working page holds it (what
        ``ecu --save-calibration`` writes and ``ecu --calibration`` loads)."""
        cal = copy.deepcopy(self.reference_cal)
        pages = self.xcp.pages
        for char in pages.chars:
            cal[char.section][char.key] = pages.value(char, WORKING_PAGE)
        return cal

    def xcp_request(self, data: bytes) -> list[bytes]:
        """One XCP command (the data of a frame on the CMD identifier) -> the response CTOs."""
        try:
            return self.xcp.handle(bytes(data))
        except Exception:                       # a defect must not stop the control loop
            log.exception("XCP command %s failed", bytes(data).hex())
            return [bytes((xcp_protocol.PID_ERR, xcp_protocol.ERR_GENERIC))]

    # -- fault memory image --------------------------------------------------------------
    def nvm_image(self) -> dict:
        image = self.dtcs.to_dict()
        image["security_attempts"] = self.uds.attempts
        return image

    def load_nvm_image(self, image: dict, now_s: float) -> None:
        """Restore a saved fault memory (power-up: a new operation cycle starts)."""
        self.dtcs.load_dict(image)
        self.dtcs.start_operation_cycle()
        self.uds.attempts = max(0, int(image.get("security_attempts", 0)))
        self.uds.reset(now_s)


class DiagLink:
    """ISO-TP between the node's bus loop and the UDS server, without threads.

    A can-isotp :class:`isotp.TransportLayerLogic` whose receive function pops the frames the
    node loop pushed (``feed``) and whose transmit function sends through the node; the node
    calls :meth:`process` after feeding a frame and while a transfer is in progress.
    """

    def __init__(self, send, rx_id: int, tx_id: int, padding: int | None = 0xCC):
        self._send = send
        self._rx: collections.deque = collections.deque()
        self.errors = 0
        params = {"stmin": 0, "blocksize": 0, "tx_padding": padding, "logger_name": "ecu.isotp"}
        logging.getLogger("ecu.isotp").setLevel(logging.ERROR)
        self.layer = isotp.TransportLayerLogic(
            rxfn=self._rxfn, txfn=self._txfn,
            address=isotp.Address(isotp.AddressingMode.Normal_11bits, rxid=rx_id, txid=tx_id),
            error_handler=self._error, params=params)

    def _rxfn(self, timeout: float) -> isotp.CanMessage | None:
        return self._rx.popleft() if self._rx else None

    def _txfn(self, msg: isotp.CanMessage) -> None:
        self._send(can.Message(arbitration_id=msg.arbitration_id, is_extended_id=False,
                               dlc=msg.dlc, data=bytes(msg.data)))

    def _error(self, error: Exception) -> None:
        self.errors += 1

    def feed(self, msg: can.Message) -> None:
        self._rx.append(isotp.CanMessage(arbitration_id=msg.arbitration_id, dlc=len(msg.data),
                                         data=bytes(msg.data), extended_id=False))

    def process(self) -> list[bytes]:
        """Run the ISO-TP state machines; returns the requests completed."""
        self.layer.process()
        out = []
        while (payload := self.layer.recv()) is not None:
            out.append(bytes(payload))
        return out

    def send(self, payload: bytes) -> None:
        self.layer.send(payload)
        self.layer.process()

    @property
    def busy(self) -> bool:
        return self.layer.transmitting() or self.layer.is_rx_active()


class EcuNode:
    """The ECU on a python-can bus: the receive loop, the clock, UDS over ISO-TP, the NVM file."""

    #: Longest wait in the receive loop (for the peer timeout and the UDS timers).
    IDLE_WAIT_S = 0.1
    #: Fewest seconds between two writes of the fault memory while running.
    NVM_INTERVAL_S = 1.0

    def __init__(self, bus: can.BusABC, core: EcuCore, recorder: Recorder | None = None,
                 peer_timeout_s: float | None = None, dtc_file: str | Path | None = None):
        self.bus = bus
        self.core = core
        self.recorder = recorder
        self.peer_timeout_s = peer_timeout_s
        self.dtc_file = Path(dtc_file) if dtc_file else None
        codec = core.codec
        ids = core.xcp_ids
        self._own = {codec.spec(dbc.MOTOR_CMD).frame_id, codec.spec(dbc.STATUS).frame_id,
                     core.uds_response_id, ids.res} | set(range(ids.daq, ids.daq + MAX_DAQ))
        if core.secoc is not None:
            self._own.add(core.secoc.own_sync_id)
        self._xcp_cmd = ids.cmd
        self._xcp_res = ids.res
        self._tps_id = codec.spec(dbc.TPS).frame_id
        self._tx_error_reported = False
        #: frames sent, not yet seen echoed: (ID, data) -> their send numbers, oldest first
        self._sent: dict[tuple[int, bytes], collections.deque] = {}
        self._sent_order: collections.deque = collections.deque()   # (send number, key)
        self._sent_n = 0
        padding = core.cal.get("uds", {}).get("tx_padding", 0xCC)
        self.diag = DiagLink(self._send_raw, core.uds_request_id, core.uds_response_id,
                             None if padding is None or int(padding) < 0 else int(padding))
        self._stop = False
        self._nvm_revision = -1
        self._nvm_saved_s = -math.inf
        if self.dtc_file is not None:
            try:
                image = dtc.load(self.dtc_file)
            except ValueError as exc:
                log.warning("%s; starting with an empty fault memory", exc)
                image = None
            if image is not None:
                try:
                    core.load_nvm_image(image, time.monotonic())
                except (ValueError, TypeError) as exc:
                    log.warning("DTC memory %s unusable (%s); starting with an empty one", self.dtc_file, exc)

    def stop(self) -> None:
        """Ask :meth:`run` to return (from another thread; within IDLE_WAIT_S)."""
        self._stop = True

    def run(self, max_steps: int | None = None) -> None:
        core, bus, rec = self.core, self.bus, self.recorder
        last_tps = time.monotonic()
        core.start_sync(last_tps)
        self._send_sync()
        diag_active = False          # an ISO-TP exchange is under way (checked only then)
        while not self._stop and (max_steps is None or core.steps < max_steps):
            now = time.monotonic()
            wait = self.IDLE_WAIT_S
            deadline = core.next_deadline()
            if deadline is not None:
                wait = min(wait, max(0.0, deadline - now))
            if diag_active:
                wait = min(wait, 0.001)
            try:
                msg = bus.recv(wait)
            except can.CanOperationError:      # a frame the interface cannot unpack (forged
                core.faults.bus_error += 1     # datagram): counted, the loop goes on
                msg = None
            now = time.monotonic()
            if msg is not None:
                if msg.is_error_frame:
                    core.faults.bus_error += 1
                    if rec:
                        rec.record(msg)
                elif msg.arbitration_id in self._own:
                    self._own_id_frame(msg)
                else:
                    if rec:
                        rec.record(msg)
                    if msg.arbitration_id == core.uds_request_id:
                        core.ids.frame(msg.arbitration_id, now)
                        self.diag.feed(msg)
                        self._diagnostics(now)
                        diag_active = True
                    elif msg.arbitration_id == self._xcp_cmd:
                        core.ids.frame(msg.arbitration_id, now)
                        for data in core.xcp_request(msg.data):
                            self._send_raw(can.Message(arbitration_id=self._xcp_res, is_extended_id=False,
                                                       data=data))
                    else:
                        arrival = now
                        if msg.arbitration_id == self._tps_id:
                            # the kernel's receive timestamp (host clock) where the interface
                            # gives one: the frame's arrival, not when this loop got to it
                            lag = time.time() - msg.timestamp
                            if 0.0 < lag < 0.05:
                                arrival = now - lag
                        answers = core.handle(msg.arbitration_id, msg.data, arrival)
                        for name, signals, counter in answers:
                            self._send(name, signals, counter)
                        if core.sync_out:
                            self._send_sync()
                        if core.xcp_tx:
                            res = self._xcp_res
                            for can_id, data in core.xcp_tx:
                                self._send_raw(can.Message(arbitration_id=res if can_id is None else can_id,
                                                           is_extended_id=False, data=data))
                            core.xcp_tx.clear()
                        if msg.arbitration_id == self._tps_id:
                            last_tps = now
            elif self.peer_timeout_s and now - last_tps > self.peer_timeout_s:
                raise UsageError(f"no {dbc.TPS} frame for {self.peer_timeout_s:g} s: is the plant running on this bus?")
            # the deadline from the top of the loop: a TPS frame handled since only moves it
            # later, and tick() checks the one in force
            if deadline is None or now >= deadline:
                for name, signals, counter in core.tick(now):
                    self._send(name, signals, counter)
                if core.sync_out:
                    self._send_sync()
            if diag_active:
                if self.diag.busy:
                    self._diagnostics(now)
                else:
                    diag_active = False
            if self.dtc_file is not None:
                self._save_nvm(now)

    #: Sent frames remembered for the echo match (a bus that echoes nothing: the oldest go).
    SENT_KEPT = 4096

    def _own_id_frame(self, msg: can.Message) -> None:
        """A frame on one of the ECU's transmit IDs: its own, echoed back (udp_multicast), or a
        second sender's (intrusion detection; logged as received)."""
        key = (msg.arbitration_id, bytes(msg.data))
        pending = self._sent.get(key)
        if pending:
            pending.popleft()                  # the echo of the oldest such frame sent
            if not pending:
                del self._sent[key]
            return
        self.core.ids.second_sender(msg.arbitration_id)
        if self.recorder:
            self.recorder.record(msg)

    def _remember_sent(self, out: can.Message) -> None:
        key = (out.arbitration_id, bytes(out.data))
        self._sent_n += 1
        self._sent.setdefault(key, collections.deque()).append(self._sent_n)
        self._sent_order.append((self._sent_n, key))
        if len(self._sent_order) > self.SENT_KEPT:    # forget the oldest send if still unechoed
            n, old = self._sent_order.popleft()
            pending = self._sent.get(old)
            if pending and pending[0] == n:
                pending.popleft()
                if not pending:
                    del self._sent[old]

    def _diagnostics(self, now: float) -> None:
        core = self.core
        for request in self.diag.process():
            response = core.diag_request(request, now)
            if response is not None:
                try:
                    self.diag.send(response)
                except (ValueError, RuntimeError) as exc:
                    core.faults.isotp += 1
                    log.error("UDS response not sent: %s", exc)
        core.faults.isotp = self.diag.errors

    def _save_nvm(self, now: float, force: bool = False) -> None:
        core = self.core
        if self.dtc_file is None:
            return
        rev = core.dtcs.stored_revision
        if not force:
            if rev == self._nvm_revision and not core.nvm_request:
                return
            if not core.nvm_request and now - self._nvm_saved_s < self.NVM_INTERVAL_S:
                return
        try:
            dtc.save(core.nvm_image(), self.dtc_file)
        except OSError as exc:
            log.error("cannot write DTC memory %s: %s", self.dtc_file, exc)
        self._nvm_revision = rev
        self._nvm_saved_s = now
        core.nvm_request = False

    def close(self) -> None:
        """Write the fault memory one last time (the CLI calls this on exit and on signals)."""
        self._save_nvm(time.monotonic(), force=True)

    def _send_raw(self, out: can.Message) -> None:
        out.timestamp = time.time()
        out.is_rx = False
        self._remember_sent(out)
        try:
            self.bus.send(out)
        except can.CanError as exc:
            self.core.faults.tx_error += 1
            if not self._tx_error_reported:
                log.error("send of 0x%03X failed: %s (counted; further failures are counted silently)",
                          out.arbitration_id, exc)
                self._tx_error_reported = True
            return
        if self.recorder:
            self.recorder.record(out)

    def _send(self, name: str, signals: dict, counter: int) -> None:
        data = self.core.encode(name, signals, counter)
        self._send_raw(can.Message(arbitration_id=self.core._frame_ids[name], is_extended_id=False,
                                   dlc=len(data), data=data))

    def _send_sync(self) -> None:
        for frame_id, data in self.core.take_sync():
            self._send_raw(can.Message(arbitration_id=frame_id, is_extended_id=False, dlc=len(data), data=data))
