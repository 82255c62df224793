"""The ECU node: event-driven, one control step and one motor command per ETC_TPS frame.

:class:`EcuCore` is the ECU without a bus: ``handle(frame_id, data)`` takes one received frame
and returns the frames to send, so tests and fuzzers drive it directly. :class:`EcuNode` puts it
on a python-can bus.

Per ETC_TPS frame (``GenMsgCycleTime`` 1 ms):

1. check length, CRC and alive counter (dbc.codec); a repeated counter is no new data and
   triggers nothing; a bad CRC is counted and the step runs on the last good measurement;
2. TPS voltages -> raw angle; pedal samples -> target with slope (ecu.sensing);
3. controller step -> armature voltage -> duty = u / supply voltage, within the duty limit;
4. send ETC_ECU_STATUS, then ETC_MOTOR_CMD.

Both answers carry, as their E2E alive counter, the counter of the ETC_TPS frame that triggered
the step (after a TPS frame with a bad CRC: the last good counter + 1). The counter still
advances by one per frame in normal operation, a skipped step shows as a jump of two, and
whoever reads the bus can pair each answer with the sensor frame it answers: the lockstep plant
waits for the command of its own tick, and the log reader pairs STATUS(k) with TRUTH(k) however
late the answer came.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import can

import dbc
from dbc.bus import Recorder, UsageError
from dbc.codec import AliveCounter, Codec, FrameError
from dbc.transfer import app_positions
from ecu.calibration import Calibration, section
from ecu.controllers import Controller
from ecu.sensing import PedalTarget, TpsDecoder

log = logging.getLogger(__name__)

STATE_INIT, STATE_NORMAL, STATE_DEGRADED, STATE_LIMP_HOME = 0, 1, 2, 3


@dataclass
class Faults:
    """Counted receive/transmit faults (never raised: the ECU keeps running)."""

    unknown_id: int = 0
    length: int = 0
    checksum: int = 0
    sequence: int = 0
    repeated: int = 0
    tx_error: int = 0
    bus_error: int = 0

    def total(self) -> int:
        return sum(vars(self).values())


@dataclass
class EcuCore:
    """The ECU's logic between received frames and frames to send (no bus, no clock)."""

    codec: Codec
    cal: Calibration
    controller: Controller
    faults: Faults = field(default_factory=Faults)

    def __post_init__(self):
        act = section(self.cal, "actuator")
        self.dt = float(act["control_period_s"])
        self.duty_limit_pct = 100.0 * float(act["duty_limit"])
        self.supply_V = float(act["nominal_supply_V"])
        sensing = section(self.cal, "sensing")
        self.tps = TpsDecoder(sensing)
        self.target = PedalTarget(sensing, self.dt)
        self.state = STATE_INIT
        self.steps = 0
        self.z = math.nan
        self._tps_id = self.codec.spec(dbc.TPS).frame_id
        self._pedal_id = self.codec.spec(dbc.PEDAL).frame_id
        self._supply_id = self.codec.spec(dbc.SUPPLY).frame_id
        self._ignored = {self.codec.spec(n).frame_id for n in (dbc.MOTOR_CMD, dbc.STATUS, dbc.TRUTH)}
        self._alive = {i: AliveCounter(max_delta=2) for i in (self._tps_id, self._pedal_id, self._supply_id)}
        self.step_counter = 15   # alive counter of the TPS frame being answered
        sts = self.codec.spec(dbc.STATUS)
        self._k_max = sts.limits("GainK1")[1]
        self._angle_lim = sts.limits("TargetAngle_deg")

    # -- receive -------------------------------------------------------------------------
    def handle(self, frame_id: int, data: bytes) -> list[tuple[str, dict, int]]:
        """Process one received frame; return the frames (name, signals, counter) to send, in order."""
        if frame_id in self._ignored:
            return []
        try:
            spec, values = self.codec.decode(frame_id, data)
        except FrameError as exc:
            if exc.kind == "checksum" and frame_id == self._tps_id:
                self.faults.checksum += 1
                self.step_counter = (self.step_counter + 1) & 0xF
                return self._control_step(None)     # the step runs, on the last good sample
            setattr(self.faults, exc.kind, getattr(self.faults, exc.kind) + 1)
            return []
        status = self._alive[frame_id].check(values[spec.counter_signal])
        if status == AliveCounter.REPEATED:
            self.faults.repeated += 1
            return []
        if status == AliveCounter.WRONG_SEQUENCE:
            self.faults.sequence += 1
        if frame_id == self._tps_id:
            self.step_counter = values[spec.counter_signal]
            return self._control_step(self.tps.angle(values["TPS1_Voltage"], values["TPS2_Voltage"]))
        if frame_id == self._pedal_id:
            self.target.pedal(app_positions(values["APP1_Voltage"], values["APP2_Voltage"])[0])
        else:
            self.supply_V = values["SupplyVoltage_V"]
        return []

    # -- control -------------------------------------------------------------------------
    def _control_step(self, z: float | None) -> list[tuple[str, dict, int]]:
        if z is not None:
            if math.isnan(self.z):
                self.controller.reset(z)
            self.z = z
        r, dr, ddr = self.target.step()
        ready = self.target.valid and not math.isnan(self.z) and self.supply_V > 1.0
        if ready:
            self.state = STATE_NORMAL
            u = self.controller.step(self.z, r, dr, ddr, self.supply_V)
            duty = 100.0 * u / self.supply_V
            duty = max(-self.duty_limit_pct, min(self.duty_limit_pct, duty))
        else:
            duty = 0.0
        self.steps += 1
        c = self.controller
        est = c.estimate if ready else (0.0 if math.isnan(self.z) else self.z)
        lo, hi = self._angle_lim
        status = {
            "EcuState": self.state,
            "ActiveDtcCount": 0,
            "TargetAngle_deg": min(hi, max(lo, math.degrees(r))),
            "EstimatedAngle_deg": min(hi, max(lo, math.degrees(est))),
            "GainK1": min(self._k_max, max(0.0, c.k1)),
            "GainK2": min(self._k_max, max(0.0, c.k2)),
        }
        cmd = {"MotorEnable": 1 if ready else 0, "DutyCycle_pct": duty}
        return [(dbc.STATUS, status, self.step_counter), (dbc.MOTOR_CMD, cmd, self.step_counter)]


class EcuNode:
    """The ECU on a python-can bus."""

    def __init__(self, bus: can.BusABC, core: EcuCore, recorder: Recorder | None = None,
                 peer_timeout_s: float | None = None):
        self.bus = bus
        self.core = core
        self.recorder = recorder
        self.peer_timeout_s = peer_timeout_s
        codec = core.codec
        self._own = {codec.spec(dbc.MOTOR_CMD).frame_id, codec.spec(dbc.STATUS).frame_id}
        self._tps_id = codec.spec(dbc.TPS).frame_id
        self._tx_error_reported = False

    def run(self, max_steps: int | None = None) -> None:
        core, bus, rec = self.core, self.bus, self.recorder
        last_tps = time.monotonic()
        while max_steps is None or core.steps < max_steps:
            msg = bus.recv(0.1)
            now = time.monotonic()
            if msg is None:
                if self.peer_timeout_s and now - last_tps > self.peer_timeout_s:
                    raise UsageError(f"no {dbc.TPS} frame for {self.peer_timeout_s:g} s: is the plant running on this bus?")
                continue
            if msg.is_error_frame:
                core.faults.bus_error += 1
                if rec:
                    rec.record(msg)
                continue
            if msg.arbitration_id in self._own:   # our own frames echoed by udp_multicast
                continue
            if rec:
                rec.record(msg)
            if msg.arbitration_id == self._tps_id:
                last_tps = now
            for name, signals, counter in core.handle(msg.arbitration_id, msg.data):
                self._send(name, signals, counter)

    def _send(self, name: str, signals: dict, counter: int) -> None:
        core = self.core
        out = core.codec.frame(name, signals, counter, timestamp=time.time())
        out.is_rx = False
        try:
            self.bus.send(out)
        except can.CanError as exc:
            core.faults.tx_error += 1
            if not self._tx_error_reported:
                log.error("send of %s failed: %s (counted; further failures are counted silently)", name, exc)
                self._tx_error_reported = True
            return
        if self.recorder:
            self.recorder.record(out)
