"""The ECU node: event-driven, one control step and one motor command per ETC_TPS frame.

:class:`EcuCore` is the ECU without a bus: ``handle(frame_id, data)`` takes one received frame
and returns the frames to send, ``tick(now_s)`` runs the receive timeouts on a clock the caller
owns, ``diag_request(payload, now_s)`` answers one UDS request (and ``diag_sent(now_s)``, once
the answer is out, performs an ECUReset it accepted); tests and fuzzers drive it
directly. :class:`ecu.node.io.EcuNode` puts it on a python-can bus, with ISO-TP (can-isotp) for
UDS, in one thread.

Per ETC_TPS frame (``GenMsgCycleTime`` 1 ms):

1. check length, CRC and alive counter (dbc.codec); a repeated counter is no new data and
   triggers nothing; a frame failing the check is counted and the step runs on the last good
   measurement (ecu.diagnostics.safety bridges ``tps_invalid_frames - 1`` of them, then limp-home);
   with SecOC only if the frame is still the sender's (below). Each frame's verdict (E2E_P02MapStatusToSM:
   OK, REPEATED, WRONGSEQUENCE, a wrong CRC or length ERROR) goes into the stream's E2E state
   machine (dbc.e2e_sm, ``[safety] e2e_*``; ETC_PEDAL and ETC_SUPPLY have one each too); while
   it is INVALID the stream's data is not used, whatever the frame's own verdict
   (``SafetyMonitor.tps_unusable`` and the others: the E2E DTC, the timeout's reaction), and
   the frame is counted (``Faults.e2e_invalid_tps`` and the others; DID 0x0107). In NODATA and
   INIT the data is used as the per-frame rules say; with
   ``e2e_transit_to_invalid_extended`` INIT lasts at most ``e2e_window_size`` frames. A frame
   dropped by SecOC never reaches the state machine (SecOC sits below E2E), and neither does a
   retransmission (below): its data was judged with the first copy;
2. the safety monitor (ecu.diagnostics.safety): range and correlation checks, DTC reports, which tracks to
   use, the state (Init, Normal, Degraded, LimpHome);
3. pedal samples -> target with slope (ecu.sensing), limited in Degraded;
4. controller step -> armature voltage -> duty = u / supply voltage, within the duty limit;
   MotorEnable 0 and duty 0 outside Normal and Degraded;
5. E-Gas level 2 monitoring of the step (ecu.diagnostics.monitoring) and its reactions; level 3 (ecu.diagnostics.flow)
   checks the step's checkpoints and time;
6. send ETC_ECU_STATUS, then ETC_MOTOR_CMD.

**Authentication** (dbc/secoc.py; ``EcuCore(secoc=Endpoint)``, what the ``ecu`` command always
runs with). After the E2E check, every ETC_TPS, ETC_PEDAL and ETC_SUPPLY frame must verify its
MAC and freshness. One that does not is dropped (no step, no answer, the alive counter untouched)
and counted (``Faults.auth``; before the first synchronisation ``Faults.unsynced``); it reports
U1107 (ETC_TPS), U1108 (ETC_PEDAL) or U1109 (ETC_SUPPLY) failed, and a verified frame reports it passed only after
``AUTH_CLEAN_FRAMES`` verified frames in a row, so forged frames interleaved with genuine ones
still confirm it. ``[safety] tps_invalid_frames`` (3) unauthentic ETC_TPS frames in a row are
handled as a TPS timeout: the safe command at once, limp-home until a genuine frame comes; a
pedal that only sends unauthentic frames times out (U0108, limp-home), a supply so (U0109,
Degraded on the nominal supply). Until every stream it
receives is synchronised the ECU runs no step. Sync requests it has to send and the responses
to the plant's requests collect in :attr:`EcuCore.sync_out` (raw frames) for the node to send.
A secured frame that fails the E2E check is a bad sample (for ETC_TPS the step on
the last good measurement, 1. above) only if its MAC verifies: the MAC leaves the CRC byte out,
so the sender's frame with a wrong CRC (``plant --fault crc``) still is; any other (a wrong
length, junk on the ID) is counted as its E2E fault and then dropped as an unauthentic frame, so
that nobody without the key makes the ECU step, advance its counter, answer or count a bad
sensor sample.
Without an endpoint (``secoc=None``: the control-logic unit tests) nothing is authenticated.

**Retransmissions.** With SecOC, an ETC_TPS frame that repeats the alive counter of the frame
just answered but verifies (fresh freshness: only the key holder can send it) is the sensor
sending the same sample again because it got no answer (a lockstep plant does that after
``RETRANSMIT_S``, e.g. when a flood made the bus drop a frame, and with every tick-0 frame
during its start-up handshake): the ECU sends its last STATUS and CMD again (fresh freshness)
and runs no step. Without SecOC a repeated counter triggers nothing, as E2E profile 2 says.
A frame of ETC_TPS, ETC_PEDAL or ETC_SUPPLY that verifies and is the stream's last frame again
(the same counter and data; only the freshness, the MAC and the CRC new:
``secoc.Endpoint.same_data``) within the same tick (at most one control step run since that
frame came: the step of its own tick's ETC_TPS) is such a retransmission: REPEATED to the
profile check (no new data), but no verdict for the stream's E2E state machine, which judges
each of the sender's frames once, as a receiver that checks once per cycle of the sender does;
while the machine is INVALID it is counted as any frame then (``Faults.e2e_invalid_*``). So an
answer that comes late (an ECU slow to start, a stalled host) or is lost costs the window no
OKs, however many copies the sender sends meanwhile: the sender is held at that tick, and the
ECU runs no step on a copy. A copy after the ticks went on (a sender whose application sticks
while its SecOC layer keeps sending: ETC_PEDAL and ETC_SUPPLY between new ETC_TPS frames), a
REPEATED frame with other data, and any REPEATED frame without SecOC (the interleaved sender of
dbc.e2e_sm, whose genuine frames come REPEATED) are verdicts.

Both answers carry the counter of the ETC_TPS frame that triggered the step (after a TPS frame
with a bad CRC: the last good counter + 1): STATUS as its E2E alive counter, CMD in CMD_Step.
It advances by one per step, a skipped step shows as a jump of two, and whoever reads the bus
can pair each answer with the sensor frame it answers: the lockstep plant waits for the command
of its own tick, and the log reader pairs STATUS(k) with TRUTH(k) however late the answer came.
CMD's own E2E alive counter counts its frames (:meth:`EcuCore.encode`), as E2E_P02Protect does:
an answer sent again and the safe command are new frames to an E2E_P02Check receiver, never
REPEATED ones that it would drop. A STATUS frame sent again repeats its counter: it is the same
data again.

**TPS timeout**: the ETC_TPS deadline and which sender it supervises are :mod:`ecu.node.watchdog`; ``tick`` sends the safe command when it expires.

The safe command carries the last step in CMD_Step, so a lockstep plant that is only slow
ignores it as the answer to a tick it has already applied, while a realtime plant, which takes
every command as it comes, applies it at once. If the next ETC_TPS frame then arrives with the
following counter (nothing was lost: the sender was late, not gone), the ECU first repeats its
last regular command (same CMD_Step), so that the last command on the bus for every tick is
the one the plant applied, and then answers the new frame normally: a late frame ends
limp-home at once (communication faults do not latch). If frames were lost, the controller
starts afresh from the new measurement.
"""

from __future__ import annotations

import copy
import dataclasses
import logging
import math
from dataclasses import dataclass, fields

import dbc
from dbc import secoc as sec
from dbc.codec import AliveCounter, Codec, FrameError
from dbc.e2e_sm import P02_TO_SM, P_ERROR, SM_INVALID, E2EStateMachine
from ecu.diagnostics import dids, dtc
from ecu.diagnostics.ids import IntrusionDetector
from ecu.calibration import Calibration, section
from ecu.control.base import Controller, motor_duty
from ecu.control.registry import CONTROLLERS, make
from ecu.control.backstepping import nominal_model
from ecu.diagnostics.flow import CP_CONTROL, CP_INPUT, CP_MONITOR, CP_OUTPUT, CP_TARGET, FlowMonitor
from ecu.diagnostics.inject import Injection, Injector
from ecu.diagnostics.monitoring import EV_ESTIMATOR, FunctionMonitor, MonitorBounds, MonitorConfig, monitor_step
from ecu.diagnostics.safety import (STATE_DEGRADED, STATE_INIT, STATE_LIMP_HOME, STATE_NAMES, STATE_NORMAL,
                        SafetyConfig, SafetyMonitor)
from ecu.sensing import PedalTarget, TpsDecoder
from ecu.diagnostics.uds import UdsConfig, UdsIds, UdsServer
from ecu.node.builder import ControllerBuilder
from ecu.node.watchdog import TpsWatchdog
from ecu.xcp import PENDING, XcpIds, attach
from ecu.xcp import protocol as xcp_protocol
from ecu.xcp.daq import MAX_DAQ
from ecu.xcp.memory import WORKING_PAGE, Characteristic, a2l_name

log = logging.getLogger(__name__)

__all__ = ["STATE_INIT", "STATE_NORMAL", "STATE_DEGRADED", "STATE_LIMP_HOME", "STATE_NAMES",
           "Faults", "EcuCore", "SAFE_COMMAND"]

#: Verified frames in a row after which an authentication DTC (U1107, U1108, U1109) reports passed.
AUTH_CLEAN_FRAMES = 100

#: The authentication DTC of each secured message the ECU receives.
AUTH_DTCS = {dbc.TPS: "U1107", dbc.PEDAL: "U1108", dbc.SUPPLY: "U1109"}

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
    software: int = 0         # defects the node caught (EcuCore.software_fault)
    # frames of a stream its E2E state machine judged INVALID: data not used (EcuCore._unusable)
    e2e_invalid_tps: int = 0
    e2e_invalid_pedal: int = 0
    e2e_invalid_supply: int = 0

    def total(self) -> int:
        return sum(getattr(self, f.name) for f in fields(self))


class EcuCore:
    """The ECU's logic between received frames and frames to send (no bus, no clock).

    ``dtcs`` may be given to share a fault memory (it survives :meth:`reset`, as the DTC memory
    of a real ECU survives an ECUReset); by default one is built from ``[safety]``.
    ``injections`` are software faults to inject (ecu.diagnostics.inject, ``ecu --inject``).

    Level 2 and 3 monitoring (ecu/diagnostics/monitoring.py, ecu/diagnostics/flow.py) run in every control step: the
    function monitor ``fmon`` on the raw measurement, the target, the estimate and the applied
    voltage; the program-flow monitor ``flow`` over the step's checkpoints. On an implausible
    estimate (P1630) the controller is re-initialised on the measurement; at the
    ``[monitoring] estimator_degrade_count``-th time in the operation cycle (P1631) the
    ``fallback_controller`` (raw measurement, no filter) takes over, Degraded.
    """

    def __init__(self, codec: Codec, cal: Calibration, controller: Controller,
                 faults: Faults | None = None, dtcs: dtc.DtcMemory | None = None,
                 secoc: sec.Endpoint | None = None, uds_secret: bytes | None = None,
                 injections: tuple[Injection, ...] | list[Injection] = ()):
        self.codec = codec
        self.secoc = secoc
        #: Raw frames (frame ID, data) to send: SecOC sync requests and responses.
        self.sync_out: list[tuple[int, bytes]] = []
        self._frame_ids = {s.name: s.frame_id for s in codec.specs}
        self._auth_run = 0                       # unauthentic ETC_TPS frames in a row
        self._auth_clean = {}                    # frame ID -> verified frames since the last failure
        self._auth_dtc = {self._frame_ids[n]: code for n, code in AUTH_DTCS.items()}
        if secoc is not None and not set(secoc.rx) <= set(self._auth_dtc):
            raise ValueError("a secured message the ECU receives has no authentication DTC (AUTH_DTCS)")
        self.cal = cal
        self.controller = controller
        #: The primary controller as the reference page builds it, never stepped: an ECUReset
        #: restarts from a copy of it, since building one (the fuzzy gain map) takes longer than
        #: the P2 time within which the reset's positive response is due.
        self._reference_controller = copy.deepcopy(controller)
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
        uds_ids = UdsIds.from_calibration(uds)
        self.uds_request_id = uds_ids.request
        self.uds_response_id = uds_ids.response
        self.uds_functional_id = uds_ids.functional
        self._ignored = {codec.spec(n).frame_id for n in (dbc.MOTOR_CMD, dbc.STATUS, dbc.TRUTH)}
        self._ignored |= set(uds_ids.users())   # diagnostics: known IDs
        self.xcp_ids = XcpIds.of(cal, codec.db)     # clear of the DBC's and the [uds] identifiers
        self._ignored |= {self.xcp_ids.cmd, self.xcp_ids.res} | set(range(self.xcp_ids.daq, self.xcp_ids.daq + MAX_DAQ))
        self._tps_cycle_s = codec.spec(dbc.TPS).cycle_time_s or self.dt
        self._pedal_cycle_s = codec.spec(dbc.PEDAL).cycle_time_s or 0.002
        self._supply_cycle_s = codec.spec(dbc.SUPPLY).cycle_time_s or 0.01
        cfg = self.safety_cfg
        self.watchdog = TpsWatchdog(self._tps_cycle_s, cfg.tps_timeout_cycles * self._tps_cycle_s,
                                    cfg.tps_backstop_s, cfg.tps_deadline, cfg.tps_startup_s)
        sts = codec.spec(dbc.STATUS)
        self._k_max = sts.limits("GainK1")[1]
        self._angle_lim = sts.limits("TargetAngle_deg")
        self.steps = 0
        uds_cfg = UdsConfig.from_calibration(uds)
        self.uds_tx_padding = uds_cfg.tx_padding       # (ISO-TP: the node's DiagLink)
        #: intrusion detection (ecu/diagnostics/ids.py): its counters survive an ECUReset, as the DTCs do
        #: (XCP commands are not rate-judged: a calibration tool's uploads come in bursts)
        self.ids = IntrusionDetector(codec, self.dtcs, diag_request_id=self.uds_request_id,
                                     diag_p2_s=uds_cfg.p2_ms / 1000.0,
                                     diag_functional_id=self.uds_functional_id)
        self.mon_cfg = MonitorConfig.from_calibration(cal.get("monitoring", {}))
        if self.mon_cfg.fallback_controller not in CONTROLLERS:
            raise ValueError(f"monitoring.fallback_controller: unknown controller {self.mon_cfg.fallback_controller!r}")
        #: The fallback controller as the reference page builds it, never stepped: each operation
        #: cycle starts with a copy of it standing by, so that P1631 builds nothing in the loop.
        self._reference_fallback = make(self.mon_cfg.fallback_controller, cal, self.dt)
        self.mon_bounds = MonitorBounds.derive(cal, controller.name, self.mon_cfg)
        self.injector = Injector(injections, self.dt) if injections else None
        if uds_secret is None:        # no key given: the development key's, as the ecu command would
            uds_secret = sec.uds_secret(sec.DEV_KEY, str(uds.get("vin", "1ETCEMU0000000001")))
        uds_cfg = dataclasses.replace(uds_cfg, security_secret=uds_secret)
        self.uds = UdsServer(uds_cfg, dids.build(self), self.dtcs,
                             on_reset=self._on_ecu_reset, on_clear=self._on_clear,
                             on_attempts=self._request_nvm)
        #: Set when the fault memory should be written now (after a clear, a reset or a change
        #: of the SecurityAccess attempt count).
        self.nvm_request = False
        #: The calibration the ECU started with (the XCP reference page; ECUReset returns to it).
        self.reference_cal = copy.deepcopy(cal)
        #: Calibration changes waiting for the next control step (applied there, in order).
        self._pending: list = []
        #: Builds the controllers that structural calibration changes need, off this thread.
        self.builder = ControllerBuilder()
        self._staged: list = []               # structural changes of the XCP command being handled
        self._rebuild: tuple | None = None    # (accept(new), undo()) of the build under way
        #: DAQ frames of the last step: (CAN ID, data). The node sends them.
        self.xcp_tx: list[tuple[int, bytes]] = []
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
        #: The controller that does not run: the fallback while the primary does, the primary
        #: while the fallback does (Degraded). P1631 and the clear that ends Degraded swap the
        #: two, the one taking over re-initialised on the measurement, so that neither builds a
        #: controller in the node's thread; a structural calibration write to it or a page
        #: switch has it built anew off this thread, and the new one stands by in its place.
        self._standby: Controller = copy.deepcopy(self._reference_fallback)
        self.z = math.nan
        self._alive = {i: AliveCounter(max_delta=2) for i in (self._tps_id, self._pedal_id, self._supply_id)}
        #: the last frame of each stream that passed the E2E check (and SecOC), and the control
        #: steps run when it came: what a retransmission repeats, within the same tick
        self._last_rx: dict[int, tuple[bytes, int]] = {}
        self._new_state_machines(self.safety_cfg)
        self.step_counter = 15   # alive counter of the TPS frame being answered
        #: E2E alive counters the ECU counts per frame sent (messages with a *_Step signal): the
        #: first frame after power-up or an ECUReset carries 0
        self._tx_alive = {s.name: 15 for s in self.codec.specs if s.step_signal != s.counter_signal}
        self.estimate = 0.0
        self.target_angle = 0.0
        self.target_limit: float | None = None
        self.supply_V = self.nominal_supply_V
        self._last_cmd: dict | None = None
        self._last_answer: tuple | None = None   # the last step's STATUS and CMD (retransmissions)
        self.watchdog.restart()

    def _new_state_machines(self, cfg: SafetyConfig) -> None:
        """The E2E state machine of each received stream (dbc.e2e_sm), initialised (E2E_SMCheckInit)."""
        sm = cfg.e2e_sm()
        self._sm = {i: E2EStateMachine(sm) for i in (self._tps_id, self._pedal_id, self._supply_id)}

    def _init_monitoring(self) -> None:
        """Level 2 and 3 monitors for a new operation cycle (or after a clear)."""
        self.fmon = FunctionMonitor(self.mon_bounds, self.dtcs)
        self.flow = FlowMonitor(self.mon_cfg.step_budget_fraction * self.dt, int(self.mon_cfg.flow_confirm),
                                self.dtcs)

    @property
    def state(self) -> int:
        return self.monitor.state

    def e2e_state(self, message: str) -> int:
        """The state of the E2E state machine (dbc.e2e_sm: SM_NODATA, SM_INIT, SM_VALID,
        SM_INVALID) of a message the ECU receives (dbc.TPS, dbc.PEDAL, dbc.SUPPLY)."""
        return self._sm[self._frame_ids[message]].state

    @property
    def tps_cyclic(self) -> bool | None:
        """The ETC_TPS frames keep their cycle (:data:`ecu.node.watchdog.CYCLIC_WINDOW`); None
        when ``[safety] tps_deadline`` is not "cyclic", the only mode that makes the guess."""
        return self.watchdog.cyclic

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
            if ep is not None and frame_id in ep.rx:
                # a bad sample only from the key holder: the MAC leaves the CRC byte out, so the
                # sender's frame with a wrong CRC still verifies; junk on the ID does not
                verdict = ep.verify(frame_id, data) if exc.kind == "checksum" else sec.FAILED
                if verdict != sec.OK or not ep.synced:
                    return self._unauthentic(frame_id, verdict, now_s)
                self._authentic(frame_id)
            if exc.kind == "checksum" and frame_id in self._alive:
                self._alive[frame_id].wrong_crc()     # (E2E_P02Check's WRONGCRC call)
            # E2E_SMCheck: a wrong CRC (WRONGCRC) or length (E2E_P02Check fails) is E2E_P_ERROR
            usable = self._sm[frame_id].check(P_ERROR) != SM_INVALID
            if frame_id == self._tps_id:
                out = self._tps_arrival(now_s, (self.step_counter + 1) & 0xF)
                self.step_counter = (self.step_counter + 1) & 0xF
                if usable:
                    mon.tps_invalid()
                else:
                    self._unusable(frame_id)
                # the step runs, on the last good sample (none while the state machine is INVALID)
                return out + self._control_step()
            self._invalid(frame_id, usable)
            return []
        if ep is not None and frame_id in ep.rx:
            verdict = ep.verify(frame_id, data)
            if verdict != sec.OK or not ep.synced:
                return self._unauthentic(frame_id, verdict, now_s)
            self._authentic(frame_id)
        counter = values[spec.counter_signal]
        status = self._alive[frame_id].check(counter)
        sm, last = self._sm[frame_id], self._last_rx.get(frame_id)
        self._last_rx[frame_id] = (data, self.steps)
        if status == AliveCounter.REPEATED and ep is not None and last is not None \
                and self.steps - last[1] <= 1 and ep.same_data(frame_id, data, last[0]):
            usable = sm.state != SM_INVALID      # the sender's retransmission: no verdict of its own
        else:
            usable = sm.check(P02_TO_SM[status]) != SM_INVALID   # E2E_P02MapStatusToSM, E2E_SMCheck
        if status == AliveCounter.REPEATED:
            self.faults.repeated += 1
            if not usable:                       # no new data, and the stream's data unusable
                self._unusable(frame_id)
            if ep is not None and frame_id == self._tps_id and self._last_answer is not None \
                    and counter == self.step_counter:
                self.faults.reanswered += 1      # an authenticated retransmission: the answer again
                return list(self._last_answer)
            return []
        if frame_id == self._tps_id:
            resync = self.watchdog.timed_out
            out = self._tps_arrival(now_s, counter)
            self.step_counter = counter
            sequence = status == AliveCounter.WRONG_SEQUENCE and not resync
            if sequence:
                self.faults.sequence += 1
            if not usable:
                self._unusable(frame_id)
            elif sequence:
                mon.tps_invalid()
            else:
                mon.tps_frame(values["TPS1_Voltage"], values["TPS2_Voltage"])
            # a frame out of sequence is no tick of the sender's cycle: no time for the pedal's
            # and the supply's timeouts (a sender behind each genuine frame doubled their pace)
            return out + self._control_step(tick=not sequence)
        if status == AliveCounter.WRONG_SEQUENCE:
            self.faults.sequence += 1
            self._invalid(frame_id, usable)
            return []
        if not usable:
            self._unusable(frame_id)
            return []
        if frame_id == self._pedal_id:
            position = mon.pedal_frame(values["APP1_Voltage"], values["APP2_Voltage"])
            if position is not None:
                self.target.pedal(position)
        else:
            mon.supply_frame(values["SupplyVoltage_V"])
        return []

    def _invalid(self, frame_id: int, usable: bool) -> None:
        """An ETC_PEDAL or ETC_SUPPLY frame that failed its E2E check (``usable``: and the
        stream's E2E state machine is not INVALID)."""
        if not usable:
            self._unusable(frame_id)
        elif frame_id == self._pedal_id:
            self.monitor.pedal_invalid()
        else:
            self.monitor.supply_invalid()

    def _unusable(self, frame_id: int) -> None:
        """A frame of a stream whose E2E state machine is INVALID: its data is not used, whatever
        the frame's own verdict; counted per stream (``Faults.e2e_invalid_*``)."""
        mon, f = self.monitor, self.faults
        if frame_id == self._tps_id:
            f.e2e_invalid_tps += 1
            mon.tps_unusable()
        elif frame_id == self._pedal_id:
            f.e2e_invalid_pedal += 1
            mon.pedal_unusable()
        else:
            f.e2e_invalid_supply += 1
            mon.supply_unusable()

    def software_fault(self) -> list[tuple[str, dict, int]]:
        """A defect (an exception) while the node handled a frame or its clock: the node
        (ecu.node.io) catches it and calls this. Counted (``Faults.software``), P0606 confirmed
        and LimpHome latched for the operation cycle, as for a confirmed level 3 fault: the
        computer can no longer be trusted to drive the bridge. Returns the safe command, to send
        at once. UDS and XCP keep answering, so a tester reads the DTC; an ECUReset restarts a
        clean application (the fault memory keeps P0606)."""
        self.faults.software += 1
        self.dtcs.report("P0606", True)
        self.flow.software_fault()               # (whose good steps must not heal it)
        self.monitor.state = STATE_LIMP_HOME
        return [(dbc.MOTOR_CMD, dict(SAFE_COMMAND), self.step_counter)]

    def _authentic(self, frame_id: int) -> None:
        """A frame that verified: one more in the run that reports its authentication DTC passed,
        and the run of unauthentic ETC_TPS frames ended."""
        clean = self._auth_clean.get(frame_id, 0) + 1
        self._auth_clean[frame_id] = clean
        if clean == AUTH_CLEAN_FRAMES:
            self.dtcs.report(self._auth_dtc[frame_id], False)
        if frame_id == self._tps_id:
            self._auth_run = 0

    def _unauthentic(self, frame_id: int, verdict: str, now_s: float | None) -> list[tuple[str, dict, int]]:
        """A frame that failed SecOC (or came before every stream was synchronised): dropped,
        counted, reported; the safe command after a run on ETC_TPS (see the module docs)."""
        out: list[tuple[str, dict, int]] = []
        if verdict != sec.FAILED:
            self.faults.unsynced += 1
        else:
            self.faults.auth += 1
            self._auth_clean[frame_id] = 0
            self.dtcs.report(self._auth_dtc[frame_id], True)
            if frame_id == self._tps_id:
                self._auth_run += 1
                if self._auth_run >= self.safety_cfg.tps_invalid_frames and self.watchdog.trip():
                    # as on a timeout: safe command, limp-home
                    self.monitor.state = STATE_LIMP_HOME
                    out.append((dbc.MOTOR_CMD, dict(SAFE_COMMAND), self.step_counter))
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

    def encode(self, name: str, signals: dict, step: int) -> bytes:
        """A frame this ECU sends (and counts as sent): the codec's encoding, authenticated where
        the DBC says so. ``step`` is the alive counter of the ETC_TPS frame whose step the frame
        carries. A message with a ``*_Step`` signal (ETC_MOTOR_CMD) carries it there, and its E2E
        alive counter goes up by one for every frame, as E2E_P02Protect's does, whether the frame
        answers a step, repeats an answer or is the safe command; other messages carry ``step``
        as their alive counter (a STATUS frame sent again is the same data again)."""
        last = self._tx_alive.get(name)
        if last is None:
            data = self.codec.encode(name, signals, step)
        else:
            counter = self._tx_alive[name] = (last + 1) & 0xF
            data = self.codec.encode(name, {**signals, self.codec.spec(name).step_signal: step}, counter)
        if self.secoc is not None:
            data = self.secoc.protect(self._frame_ids[name], data)
        return data

    def _tps_arrival(self, now_s: float | None, counter: int) -> list[tuple[str, dict, int]]:
        """A frame on the ETC_TPS ID: restarts the watchdog; after a timeout, either repeats the
        last regular command (the frame is the next one: it was late, not lost) or makes the
        controller start afresh (frames were lost)."""
        out: list[tuple[str, dict, int]] = []
        if self.watchdog.arrival(now_s):
            if counter == (self.step_counter + 1) & 0xF and self._last_cmd is not None:
                out.append((dbc.MOTOR_CMD, self._last_cmd, self.step_counter))
            else:
                self.z = math.nan
        return out

    # -- the clock -----------------------------------------------------------------------
    def tick(self, now_s: float) -> list[tuple[str, dict, int]]:
        """Timers at ``now_s``: the UDS S3 timer and the ETC_TPS timeout. Returns the safe
        command when the timeout has just expired, [] otherwise."""
        self.uds.tick(now_s)
        self.ids.tick(now_s)
        if self.secoc is not None and not self.secoc.synced:
            self.sync_out += self.secoc.requests(now_s)
        # one failed U0107 check per cycle time of silence after the timeout (catching up)
        expired, silent = self.watchdog.expire(now_s, self.dtcs.config("U0107").confirm_count)
        out: list[tuple[str, dict, int]] = []
        if expired:
            self.faults.timeout += 1
            out.append((dbc.MOTOR_CMD, dict(SAFE_COMMAND), self.step_counter))
        if silent:
            self.monitor.tps_silent(silent)
        return out

    def next_deadline(self) -> float | None:
        """When :meth:`tick` has something to do next (monotonic s), None if nothing is due."""
        if self.watchdog.timed_out and self.dtcs.failed("U0107"):
            return None
        return self.watchdog.next_deadline()

    # -- control -------------------------------------------------------------------------
    def _control_step(self, tick: bool = True) -> list[tuple[str, dict, int]]:
        """One control step (``tick``: its ETC_TPS frame is a tick of the sender's cycle, and
        the pedal's and the supply's timeouts count it: SafetyMonitor.step)."""
        if self._pending:                         # calibration writes since the last step
            self._apply_pending()
        mon, flow, inj = self.monitor, self.flow, self.injector
        flow.begin()
        primary = not self.fmon.fallback_active
        if inj is not None:
            inj.begin_step(self.steps)
            if primary:
                self.controller.gain_scale = inj.gain_scale
        d = mon.step(tick)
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
            run, duty = motor_duty(u, supply, self.duty_limit_pct)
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
        k1 = c.k1_used if math.isfinite(c.k1_used) else 0.0
        k2 = c.k2_used if math.isfinite(c.k2_used) else 0.0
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
        """P1630 (ecu.diagnostics.monitoring): re-initialise the estimator on the measurement (the KLF's
        window re-centred on it: a point mass at z); at the ``estimator_degrade_count``-th time
        in the operation cycle the fallback controller takes over (P1631: Degraded)."""
        if self.injector is not None:
            self.injector.estimator_reset()
        fmon = self.fmon
        if fmon.est_violations >= fmon.bounds.degrade_count and not fmon.fallback_active:
            self._swap_standby()
            fmon.fallback_active = True
        self.controller.reset(self.z)

    # -- diagnostics ---------------------------------------------------------------------
    def diag_request(self, payload: bytes, now_s: float, functional: bool = False) -> bytes | None:
        """One UDS request (a complete ISO-TP payload; ``functional``: it came on the
        functional request ID) -> its response payload (None: none), which goes out on the
        response ID whatever the addressing (ecu/diagnostics/uds.py, functional addressing).

        An ECUReset is answered first and performed by :meth:`diag_sent`, which the caller
        calls once the response is on its way (the node: handed to ISO-TP, its single frame
        sent), or else before the next request."""
        return self.uds.handle(payload, now_s, functional)

    def diag_sent(self, now_s: float) -> None:
        """The response of the last request has been sent (or there was none): an ECUReset it
        answered restarts the application now (:meth:`_on_ecu_reset`)."""
        self.uds.complete(now_s)

    def _on_ecu_reset(self, kind: int) -> None:
        """ECUReset: a new operation cycle; the application restarts on the reference page
        (the calibration the ECU started with: writes over XCP or UDS are undone), the fault
        memory survives."""
        self.dtcs.start_operation_cycle()
        self.builder.cancel()                   # its controller is never used
        self._rebuild = None
        self._staged.clear()
        for name, table in self.reference_cal.items():
            self.cal[name] = copy.deepcopy(table)
        self.xcp.reset()
        self._pending.clear()
        self._use_safety(SafetyConfig.from_calibration(self.cal.get("safety", {})))
        self.controller = copy.deepcopy(self._reference_controller)
        self._init_application()
        self.nvm_request = True

    def _on_clear(self) -> None:
        """ClearDiagnosticInformation: the latched reactions end, so the level 2 and 3 monitors
        start afresh and the primary controller takes over again from the fallback: the one the
        fallback replaced, re-initialised on the measurement (``reset`` leaves nothing of its run
        before: tests/test_monitoring.py; without one, on the next, as after lost frames). Nothing
        is built here: a structural calibration write or a page switch while the fallback ran has
        built it anew off this thread (:meth:`_start_rebuild`). The fallback stands by again."""
        if self.fmon.fallback_active:
            self._swap_standby()
            if not math.isnan(self.z):
                self.controller.reset(self.z)
        self._init_monitoring()
        self.nvm_request = True

    def _request_nvm(self) -> None:
        self.nvm_request = True

    def set_gains(self, section_name: str, values: dict[str, float]) -> None:
        """A calibration write over UDS: the same path as an XCP write to the working page (and
        undone by ECUReset), applied at once: a UDS read that follows sees it. The gain DIDs
        write only gains the running law reads every step (``live_parameters``), which need no
        new controller: a key that would is a ValueError (a DID table defect)."""
        for key, value in values.items():
            char = self.xcp.pages.by_name(a2l_name(section_name, key))
            rebuilt = self._rebuilt_by(section_name, key)
            if self.xcp.ecu_page == WORKING_PAGE and rebuilt:
                raise ValueError(f"{char.name} is no live gain of {rebuilt[0].name}: not a UDS write")
            if self.commit_characteristic(char, float(value)):
                self.xcp.set_value(char, float(value))
        self._apply_pending()

    def _apply_pending(self) -> None:
        for apply in self._pending:
            apply()
        self._pending.clear()

    # -- calibration (XCP working page, UDS writes) ----------------------------------------
    def commit_characteristic(self, char: Characteristic, value):
        """A complete characteristic written to the working page (inside its limits): checked
        by building what uses it, applied at the next control step. False: refused (the
        combination is invalid, e.g. a fault band with low >= high), nothing changes.
        :data:`ecu.xcp.PENDING`: it needs a new controller, which :meth:`xcp_request` has
        built off the control thread (see :meth:`calibration_responses`): the running one, or
        the one standing by (the fallback, or while the fallback runs the primary: the build
        takes its place, and the swap to it builds nothing in the node's thread).

        Every other controller whose sections hold the key is checked as building it from the
        working page would check it (:meth:`Controller.check`: its settings, nothing built), so
        that ``ecu --save-calibration`` never writes a calibration some ``--controller`` refuses.
        While the ECU runs on the reference page the value is only kept on the working page
        (:meth:`select_page` applies it when the ECU returns to that page), checked so too: every
        controller that reads it, and the safety monitor."""
        if self.xcp.ecu_page != WORKING_PAGE:
            cal = self.working_calibration()
            cal[char.section][char.key] = value
            try:
                if char.section == "safety":
                    SafetyConfig.from_calibration(cal["safety"]).dtc_configs()
                self._check_readers(char.section, cal, ())
            except (ValueError, TypeError, KeyError, ArithmeticError) as exc:
                log.info("XCP: %s = %r refused: %s", char.name, value, exc)
                return False
            return True
        table = self.cal[char.section]
        old = table[char.key]
        table[char.key] = value
        rebuilt = self._rebuilt_by(char.section, char.key)
        try:
            self._check_readers(char.section, self.cal, rebuilt)
            action = None if rebuilt else self._prepare(char.section, char.key)
        except (ValueError, TypeError, KeyError, ArithmeticError) as exc:
            table[char.key] = old
            log.info("XCP: %s = %r refused: %s", char.name, value, exc)
            return False
        if rebuilt:
            self._staged.append((table, char.key, old, rebuilt))
            return PENDING
        if action is not None:
            self._pending.append(action)
        return True

    def _check_readers(self, section_name: str, cal: Calibration, built: tuple[Controller, ...]) -> None:
        """Raise what building from ``cal`` any controller with ``section_name`` among its
        sections raises on its settings (:meth:`Controller.check`), but for those in ``built``
        (their build checks them)."""
        skip = {c.name for c in built}
        for name in CONTROLLERS:
            cls = CONTROLLERS[name]
            if section_name in cls.sections and name not in skip:
                cls.check(cal, self.dt)

    def _rebuilt_by(self, section_name: str, key: str) -> tuple[Controller, ...]:
        """The controllers (of the running one and the one standing by) a change of this key
        needs built anew: those with the key in their sections but not among the ones their
        law reads every step (``live_parameters``)."""
        return tuple(c for c in self._rebuild_targets() if section_name in c.sections
                     and not (section_name == c.name and key in c.live_parameters))

    def _prepare(self, section_name: str, key: str):
        """What applies a changed calibration value at the next step (None: nothing runs on it
        now): keys a law reads from an attribute every step (``live_parameters``) are set in
        place, safety thresholds reconfigure the monitor and the DTC debounce in place. (The
        running controller's other keys build a new controller: :meth:`_rebuilt_by`.)"""
        if section_name == "safety":
            cfg = SafetyConfig.from_calibration(self.cal["safety"])
            cfg.dtc_configs()
            return lambda: self._use_safety(cfg)
        c = self.controller
        if section_name == c.name and key in c.live_parameters:
            value = float(self.cal[section_name][key])
            return lambda: setattr(self.controller, key, value)
        return None

    def _start_rebuild(self, cal: Calibration, accept, undo, targets: tuple[Controller, ...]) -> None:
        """Build ``targets`` (the running controller, the one standing by or both) anew from
        ``cal`` (a copy) in the builder's worker process; :meth:`calibration_responses` calls
        ``accept(new)`` (the new controllers, in order) or ``undo()`` when it has ended. Each new
        one runs from the next step if its target runs then, or takes its target's place if
        that stands by then (P1631 or a clear may have swapped the two meanwhile)."""
        self.builder.submit(tuple(t.name for t in targets), cal, self.dt)

        def accepted(new: tuple[Controller, ...]) -> None:
            accept(new)
            for target, built in zip(targets, new):
                if target is self._standby:
                    self._standby = built
                else:
                    self._pending.append(lambda b=built, t=target: self._swap_controller(b, t))
        self._rebuild = (accepted, undo)

    def _rebuild_targets(self) -> tuple[Controller, Controller]:
        """The running controller and the one standing by."""
        return self.controller, self._standby

    @property
    def rebuilding(self) -> bool:
        """A controller is being built for a calibration change (its XCP response waits)."""
        return self._rebuild is not None

    def calibration_responses(self, wait_s: float | None = 0.0) -> list[bytes]:
        """When the build for a calibration change has ended (waiting up to ``wait_s`` for it;
        None: as long as it takes): the change kept (the new controller runs from the next
        control step) or, if the build refused it, the old values back; returns the XCP
        response of the command that made it. [] while the build runs, or when none does.

        The node calls this between frames (``wait_s`` 0); the ECU goes on stepping the old
        controller until then, so a structural write never delays a control step."""
        if self._rebuild is None or not self.builder.done(wait_s):
            return []
        accept, undo = self._rebuild
        self._rebuild = None
        try:
            new = self.builder.result()
        except (ValueError, TypeError, ArithmeticError) as exc:
            undo()
            log.info("XCP: calibration change refused: %s", exc)
            return self.xcp.resolve(False)
        except Exception:                       # a defect must not stop the control loop
            undo()
            log.exception("XCP: building the controller failed")
            return self.xcp.resolve(False, defect=True)
        accept(new)
        return self.xcp.resolve(True)

    def abandon_calibration_change(self) -> None:
        """SYNCH abandoned the XCP command whose response waits for a build: the build is
        forgotten (its controller never used) and the calibration values it was to check come
        back; the command is never answered."""
        if self._rebuild is None:
            return
        _, undo = self._rebuild
        self._rebuild = None
        self.builder.cancel()
        undo()

    def _swap_standby(self) -> None:
        """The controller standing by runs from now (the caller re-initialises it), its live
        gains as the calibration holds them (a UDS or XCP write meanwhile); the one that ran
        stands by."""
        self._standby, self.controller = self.controller, self._standby
        self._live_from_calibration(self.controller)

    def _live_from_calibration(self, c: Controller) -> None:
        """The gains ``c``'s law reads every step (``live_parameters``) as the calibration holds them."""
        for key in c.live_parameters:
            setattr(c, key, float(self.cal[c.name][key]))

    def _swap_controller(self, new: Controller, target: Controller) -> None:
        """``new`` runs from this step, started at the measurement, unless the controller it
        replaces (``target``) no longer runs (P1631 or a clear swapped it out meanwhile). The
        gains the law reads every step take their values now: a UDS write during the build set
        them."""
        if self.controller is not target:
            return
        self._live_from_calibration(new)
        if not math.isnan(self.z):
            new.reset(self.z)
        self.controller = new

    def _use_safety(self, cfg: SafetyConfig) -> None:
        if cfg.e2e_sm() != self._sm[self._tps_id].config:
            self._new_state_machines(cfg)        # (a calibration write: they start again in NODATA)
        self.safety_cfg = cfg
        self.monitor.configure(cfg)
        self.dtcs.reconfigure(cfg.dtc_configs(), int(cfg.aging_cycles), int(cfg.wir_off_cycles))
        self.watchdog.configure(cfg.tps_timeout_cycles * self._tps_cycle_s, cfg.tps_backstop_s,
                                cfg.tps_deadline, cfg.tps_startup_s)

    def select_page(self, page: int):
        """The ECU switches to calibration page ``page`` (SET_CAL_PAGE, COPY_CAL_PAGE): every
        characteristic takes that page's value at the next control step after the running
        controller has been built from them (off the control thread: :data:`ecu.xcp.PENDING`).
        The working page's values as accepted: a characteristic whose DOWNLOAD is incomplete
        runs its last accepted value until the completing write is checked.
        False: the page's safety thresholds are unusable; the ECU keeps its values."""
        xcp = self.xcp
        cal = self._snapshot()
        for char in xcp.pages.chars:
            cal[char.section][char.key] = xcp.accepted_value(char, page)
        try:
            safety = SafetyConfig.from_calibration(cal["safety"])
            safety.dtc_configs()
        except (ValueError, TypeError, ArithmeticError) as exc:
            log.error("XCP: calibration page %d unusable (%s); the ECU keeps its values", page, exc)
            return False

        def accept(new: tuple[Controller, ...]) -> None:
            for char in xcp.pages.chars:        # the page as it is now (a UDS write meanwhile)
                self.cal[char.section][char.key] = xcp.accepted_value(char, page)
            self._pending.append(lambda: self._use_safety(safety))
        self._start_rebuild(cal, accept, lambda: None, self._rebuild_targets())
        return PENDING

    def working_calibration(self) -> Calibration:
        """The calibration with every characteristic as the working page holds it (what
        ``ecu --save-calibration`` writes and ``ecu --calibration`` loads)."""
        cal = copy.deepcopy(self.reference_cal)
        xcp = self.xcp
        for char in xcp.pages.chars:              # as accepted: no half-written or unchecked value
            cal[char.section][char.key] = xcp.committed_value(char)
        return cal

    def xcp_request(self, data: bytes) -> list[bytes]:
        """One XCP command (the data of a frame on the CMD identifier) -> the response CTOs.
        A structural change (see :meth:`commit_characteristic`) starts the controller's build
        and answers nothing yet: :meth:`calibration_responses` gives the response."""
        try:
            out = self.xcp.handle(bytes(data))
        except Exception:                       # a defect must not stop the control loop
            log.exception("XCP command %s failed", bytes(data).hex())
            for table, key, old, _ in reversed(self._staged):
                table[key] = old
            self._staged.clear()
            self.builder.cancel()
            self._rebuild = None
            self.xcp.resolve(False)
            return [bytes((xcp_protocol.PID_ERR, xcp_protocol.ERR_GENERIC))]
        if self._staged:
            staged, self._staged = self._staged, []

            def undo() -> None:
                for table, key, old, _ in reversed(staged):
                    table[key] = old
            touched = {id(c) for *_, rebuilt in staged for c in rebuilt}
            targets = tuple(c for c in self._rebuild_targets() if id(c) in touched)
            self._start_rebuild(self._snapshot(), lambda new: None, undo, targets)
        return out

    def _snapshot(self) -> Calibration:
        """A copy of the calibration for a build in the builder's worker process: each section copied
        (the ECU replaces values, it never changes a list or a table in place), no deep copy
        in the node's thread."""
        return {name: dict(table) for name, table in self.cal.items()}

    # -- fault memory image --------------------------------------------------------------
    def nvm_image(self) -> dict:
        image = self.dtcs.to_dict()
        image["security_attempts"] = self.uds.attempts
        return image

    def load_nvm_image(self, image: dict, now_s: float) -> None:
        """Restore a saved fault memory (power-up: a new operation cycle starts) and the
        SecurityAccess attempt count (at its limit, the delay starts again in full: the image
        keeps the count, not the delay's time)."""
        self.dtcs.load_dict(image)
        self.dtcs.start_operation_cycle()
        self.uds.attempts = dtc.whole_number(image.get("security_attempts", 0), "security_attempts")
        self.uds.reset(now_s)
