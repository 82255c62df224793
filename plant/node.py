"""The plant node: throttle body, sensors and pedal on a CAN bus, in one of two time modes.

:class:`PlantSim` is the plant without a bus (pure, seeded): it samples the sensors at tick k
and advances the throttle body under the motor command. :class:`PlantNode` puts it on a bus.

Per tick k (period 1 ms, t_k = k dt), the plant sends, in this order:
ETC_PLANT_TRUTH (true angle at t_k), ETC_PEDAL (every 2nd tick) and ETC_SUPPLY (every 10th
tick: their DBC cycle times), then ETC_TPS, which triggers the ECU's control step. TRUTH and TPS both carry
k mod 16 as their alive counter; the ECU answers with ETC_ECU_STATUS, which carries the same
counter, and ETC_MOTOR_CMD, which carries it as CMD_Step (its own E2E alive counter counts its
frames: ecu/node/core.py), which is how the plant knows the command of its own tick.

Time modes (DESIGN.md):

``lockstep``
    After sending tick k the plant waits for the motor command, then integrates [t_k, t_k+1]:
    the previous command for ``latency_s`` (the sensor-to-actuator delay a real loop has:
    transmission of two frames plus the ECU's computation, 0.25 ms by default), the new one
    for the rest. A run is deterministic for a seed and runs as fast as the two processes can
    exchange frames. Log timestamps are simulated time (the run's start on the wall clock plus
    t_k; frames of the ECU at t_k + latency), so ``cantools plot`` and ``can.player`` see the
    simulated time axis.
``realtime``
    The plant sends on the wall clock (absolute deadlines, no drift) and integrates the
    dynamics in substeps, holding the last motor command (zero-order hold) and switching to a
    new one at the moment it arrives, as a HIL bench does. Log timestamps are wall-clock.

Both modes start with the same handshake: tick 0 is repeated every 0.2 s until the ECU has
answered it (a starting ECU may need a moment), so a run always begins with the ECU alive;
``peer_timeout_s`` without an answer is a one-line error. Each repeat is every frame of tick 0
again, the same counters and data; with SecOC (fresh freshness) the ECU takes it as a
retransmission, which it answers again and which is no verdict for its E2E state machines
(ecu/node/core.py), so an ECU that answers late starts with its streams as healthy as one that
answers at once.

Fault injection (``plant --fault NAME[=VALUE][@START[:END]]``, :func:`plant.faults.parse_fault`): each fault
acts from simulated time START (default 0) until END (default: the end of the run):

``tps2-drift[=DEG]``     TPS track 2 reads DEG (default 5.0) degrees too far open
``tps2-intermittent[=DEG]`` TPS track 2 reads DEG (default 20.0) degrees too far open in 9 of
                         every 10 frames (ticks k with k mod 10 != 0): an intermittent contact
                         that is bad most of the time
``tps1-stuck[=V]``       TPS track 1 frozen at V volts (default: what it read at START)
``tps2-stuck[=V]``       the same for track 2
``app1-stuck[=V]``       pedal track APP1 frozen at V volts (default: what it read at the first
                         ETC_PEDAL frame from START)
``app2-stuck[=V]``       the same for APP2
``pedal-stuck``          both pedal tracks frozen at their readings at START (a frozen pedal
                         module or gateway: the two agree, in range)
``pedal-drop``           no ETC_PEDAL frames
``crc[=FRACTION]``       that fraction (default 1: every one) of the ETC_TPS frames carries a
                         wrong CRC, evenly spread
``supply-sag[=V]``       the supply (H-bridge and ETC_SUPPLY) at V volts (default 9.0)

The sensor faults go through the hooks of :class:`plant.sensors.TpsSensor` and
:class:`plant.sensors.PedalSensor`, so the noise streams are drawn as in a healthy run.

**Authentication** (dbc/secoc.py, ``PlantNode(secoc=Endpoint)``, what the ``plant`` command
always runs with). ETC_TPS, ETC_PEDAL and ETC_SUPPLY carry a MAC and freshness; a motor
command is applied only when its MAC and freshness verify. One that does not is dropped and counted
(``PlantFaults.auth``) and is no answer (lockstep keeps waiting for the genuine one);
``AUTH_FAIL_LIMIT`` of them in a row open the H-bridge (MotorEnable 0: the spring holds
limp-home) until a genuine command comes, as the ECU does on a TPS timeout. A command that fails
the E2E check is the ECU's (an answer; the last command kept) only if its MAC verifies (the MAC
leaves the CRC byte out); one whose alive counter repeats the last one's is no new data, as
E2E_P02Check has it (REPEATED: counted, dropped, no answer; the ECU counts every frame it sends,
its safe command too); junk on the ID is unauthentic, so nobody without the key makes a
lockstep plant advance a tick. Before the first
tick the plant synchronises the freshness of ETC_MOTOR_CMD with the ECU (a request every
SYNC_RETRY_S until the ECU answers, within the peer timeout) and answers the ECU's requests for
its own streams at any time; during the tick-0 handshake an answer makes it send tick 0 again
after SYNC_ANSWER_WAIT_S without the command (same E2E counters, fresh freshness), so the
start costs no retry interval.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass

import can

import dbc
from dbc import cycle_ticks
from dbc import secoc as sec
from dbc.cli import UsageError
from dbc.echo import EchoFilter
from dbc.recorder import Recorder
from dbc.codec import AliveCounter, Codec, FrameError
from dbc.jit import warm
from plant import body as pbody
from plant import sensors as psensors
from plant.body import ThrottleBody
from plant.noise import make_noise
from plant.params import ThrottleParams
from plant.faults import Fault
from plant.scenarios import MODES, TICK_S, Scenario
from plant.sensors import PedalSensor, TpsSensor
from plant.units import supply_signals

log = logging.getLogger(__name__)

#: Unauthentic motor commands in a row that open the H-bridge (the ECU's tps_invalid_frames).
AUTH_FAIL_LIMIT = 3
#: Lockstep: without the command of tick k after this long, ETC_TPS(k) is sent again (same
#: sample and counter, fresh SecOC freshness; the ECU answers a verified repeat with its last
#: answer, and its E2E state machine takes no verdict from it): a frame lost on a busy bus (a
#: flood) delays the run instead of ending it.
RETRANSMIT_S = 0.1
#: Handshake: after answering a sync request, how long to wait for the tick-0 command before
#: sending tick 0 again.
SYNC_ANSWER_WAIT_S = 0.02
#: What an open H-bridge is, as a command.
BRIDGE_OPEN = {"MotorEnable": 0, "DutyCycle_pct": 0.0}

@dataclass
class PlantFaults:
    checksum: int = 0
    length: int = 0
    sequence: int = 0
    repeated: int = 0          # motor commands with the alive counter of the one before (dropped)
    stale_commands: int = 0    # lockstep: commands answering another tick (ignored)
    late_commands: int = 0     # realtime: tick deadlines passed while no command had arrived
    overruns: int = 0          # realtime: ticks sent later than one period after their deadline
    tx_error: int = 0
    auth: int = 0              # motor commands whose MAC or freshness failed (dropped)
    bridge_opened: int = 0     # runs of AUTH_FAIL_LIMIT unauthentic commands (H-bridge opened)
    retransmissions: int = 0   # lockstep: ETC_TPS sent again after RETRANSMIT_S without an answer
    bus_error: int = 0         # frames the interface could not unpack (skipped)
    second_sender: int = 0     # frames on the plant's transmit IDs it did not send (ignored, not logged)


def compile_kernels(params: ThrottleParams) -> None:
    """Compile (or load from numba's disk cache) the kernels a PlantSim of ``params`` calls, on
    throwaway objects, so that no tick on the bus waits for the compiler (dbc/jit.py)."""
    def exercise() -> None:
        body = ThrottleBody(params)
        body.advance(0.5, 1e-3)                   # averaged bridge, or the ripple mode's parts
        body.advance(0.0, 1e-3, enable=False)
        TpsSensor.for_plant(0, make_noise("gaussian", 0.0), params).read(body.angle_deg)
        PedalSensor.from_seed(0).read(0.5)

    warm(pbody.KERNELS + psensors.KERNELS, exercise)


class PlantSim:
    """Throttle body + sensors + pedal scenario, stepped tick by tick (no bus, no clock)."""

    def __init__(self, scenario: Scenario, params: ThrottleParams, seed: int = 0,
                 noise: str = "bimodal", noise_rms_deg: float = 1.0, dt: float = TICK_S,
                 faults: tuple[Fault, ...] | list[Fault] = ()):
        self.scenario = scenario
        self.params = params
        self.seed = seed
        self.dt = dt
        self.noise = make_noise(noise, noise_rms_deg)
        self.body = ThrottleBody(params)
        self.tps = TpsSensor.for_plant(seed, self.noise, params, dt)
        self.pedal_sensor = PedalSensor.from_seed(seed)
        self.duty = 0.0
        self.enable = False
        #: ticks between ETC_PEDAL frames and between ETC_SUPPLY frames (their DBC cycle times)
        self.pedal_every = cycle_ticks(dbc.PEDAL, dt)
        self.supply_every = cycle_ticks(dbc.SUPPLY, dt)
        self.faults = tuple(faults)
        self._frozen: dict[str, float] = {}     # stuck tracks frozen at their reading at START

    def _apply_faults(self, t: float) -> tuple[bool, dict]:
        """Set the sensor and supply hooks for time t; returns (pedal frames dropped, stuck
        tracks to freeze after this read)."""
        tps, body, pedal = self.tps, self.body, self.pedal_sensor
        tps.track2_offset_deg = 0.0
        tps.stuck1_v = tps.stuck2_v = None
        pedal.stuck1_v = pedal.stuck2_v = None
        body.supply_V = float(self.params.supply_V)
        drop = False
        freeze = {}
        for f in self.faults:
            if not f.active(t):
                continue
            if f.name == "tps2-drift":
                tps.track2_offset_deg = f.value
            elif f.name == "tps2-intermittent":
                tps.track2_offset_deg = 0.0 if int(round(t / self.dt)) % 10 == 0 else f.value
            elif f.name in ("tps1-stuck", "tps2-stuck"):
                value = f.value if f.value is not None else self._frozen.get(f.name)
                if value is None:
                    freeze[f.name] = True       # the first active read sets the value
                elif f.name == "tps1-stuck":
                    tps.stuck1_v = value
                else:
                    tps.stuck2_v = value
            elif f.name in ("app1-stuck", "app2-stuck", "pedal-stuck"):
                for track in (1, 2) if f.name == "pedal-stuck" else (int(f.name[3]),):
                    key = f"app{track}-stuck"          # one frozen value per track, whichever fault froze it
                    value = f.value if f.value is not None else self._frozen.get(key)
                    if value is None:
                        freeze[key] = True          # the first active pedal read sets the value
                    elif track == 1:
                        pedal.stuck1_v = value
                    else:
                        pedal.stuck2_v = value
            elif f.name == "pedal-drop":
                drop = True
            elif f.name == "supply-sag":
                body.supply_V = f.value
        return drop, freeze

    def corrupt(self, k: int) -> bool:
        """Whether the ETC_TPS frame of tick k carries a wrong CRC (the ``crc`` fault)."""
        t = k * self.dt
        for f in self.faults:
            if f.name == "crc" and f.active(t):
                return math.floor((k + 1) * f.value) > math.floor(k * f.value)
        return False

    @property
    def n_ticks(self) -> int:
        return int(round(self.scenario.duration_s / self.dt))

    def frames(self, k: int) -> list[tuple[str, dict]]:
        """The frames the plant sends at tick k (sensors sampled at t_k), in sending order."""
        body = self.body
        drop, freeze = self._apply_faults(k * self.dt) if self.faults else (False, None)
        angle = body.angle_deg
        out = [(dbc.TRUTH, {"TrueAngle_deg": angle})]
        if k % self.pedal_every == 0:
            v1, v2 = self.pedal_sensor.read(self.scenario.pedal(k * self.dt))
            if freeze:                               # frozen from this read on (a pedal tick only)
                for name in ("app1-stuck", "app2-stuck"):
                    if freeze.pop(name, False):
                        self._frozen[name] = v1 if name == "app1-stuck" else v2
            if not drop:
                out.append((dbc.PEDAL, {"APP1_Voltage": v1, "APP2_Voltage": v2}))
        if k % self.supply_every == 0:
            out.append((dbc.SUPPLY, supply_signals(body.supply_V)))
        v1, v2 = self.tps.read(angle)
        if freeze:
            for name in freeze:
                if name.startswith("tps"):          # (app tracks freeze at a pedal read, above)
                    self._frozen[name] = v1 if name == "tps1-stuck" else v2
        out.append((dbc.TPS, {"TPS1_Voltage": v1, "TPS2_Voltage": v2}))
        return out

    def command(self, values: dict) -> None:
        """Apply a decoded ETC_MOTOR_CMD from now on."""
        self.enable = bool(values["MotorEnable"])
        self.duty = values["DutyCycle_pct"] / 100.0 if self.enable else 0.0

    def advance(self, duration_s: float) -> None:
        if duration_s > 0.0:
            self.body.advance(self.duty, duration_s, self.enable)


class PlantFrames:
    """What the plant puts on the bus at each tick, without the bus (the nodes and the
    in-process loop of bench.inprocess share it): :meth:`PlantSim.frames` with their alive
    counters (ETC_PLANT_TRUTH and ETC_TPS count ticks, the slower frames their own sends),
    E2E-encoded, authenticated with the SecOC endpoint if there is one, and the injected CRC
    fault applied."""

    def __init__(self, sim: PlantSim, codec: Codec, secoc: sec.Endpoint | None = None):
        self.sim, self.codec, self.secoc = sim, codec, secoc
        self._slow_counter = {dbc.PEDAL: 0, dbc.SUPPLY: 0}
        self._ids = {s.name: s.frame_id for s in codec.specs}

    def counted(self, k: int) -> list[tuple[str, dict, int]]:
        """The frames of tick k as (name, signals, alive counter)."""
        out = []
        for name, signals in self.sim.frames(k):
            if name in self._slow_counter:
                c = self._slow_counter[name]
                self._slow_counter[name] = (c + 1) & 0xF
            else:
                c = k & 0xF
            out.append((name, signals, c))
        return out

    def messages(self, k: int, frames: list[tuple[str, dict, int]]) -> list[can.Message]:
        """Encode (and authenticate) the frames of tick k; every call takes fresh freshness."""
        out = []
        codec, ep, ids = self.codec, self.secoc, self._ids
        for name, signals, c in frames:
            data = codec.encode(name, signals, c)
            if ep is not None:
                data = ep.protect(ids[name], data)
            if name == dbc.TPS and self.sim.faults and self.sim.corrupt(k):
                data = bytes((data[0] ^ 0xFF,)) + data[1:]    # fault injection: a wrong E2E CRC
            out.append(codec.message(name, data))
        return out

    def encode(self, k: int) -> list[can.Message]:
        return self.messages(k, self.counted(k))


class PlantNode:
    """The plant on a python-can bus."""

    def __init__(self, bus: can.BusABC, codec: Codec, sim: PlantSim, mode: str = "lockstep",
                 recorder: Recorder | None = None, latency_s: float = 2.5e-4,
                 peer_timeout_s: float = 5.0, handshake_interval_s: float = 0.2,
                 secoc: sec.Endpoint | None = None):
        if mode not in MODES:
            raise UsageError(f"unknown time mode {mode!r} (choose from {', '.join(MODES)})")
        if not 0.0 <= latency_s < sim.dt:
            raise UsageError(f"latency must be in [0, {sim.dt * 1e3:g}) ms")
        self.bus, self.sim, self.mode, self.recorder = bus, sim, mode, recorder
        self.latency_s = latency_s
        self.peer_timeout_s = peer_timeout_s
        self.handshake_interval_s = handshake_interval_s
        self.codec = codec
        self.faults = PlantFaults()
        self.tx = PlantFrames(sim, codec, secoc)
        self._own = {self.codec.spec(n).frame_id for n in (dbc.TRUTH, dbc.PEDAL, dbc.SUPPLY, dbc.TPS)}
        self.echo = EchoFilter()            # the frames sent, to tell their echoes from a second sender
        self.secoc = secoc
        if secoc is not None:
            self._own.add(secoc.own_sync_id)
        self._auth_run = 0
        self._answered_sync = False         # a sync response sent since the flag was cleared
        self._cmd_id = self.codec.spec(dbc.MOTOR_CMD).frame_id
        self._cmd_step = self.codec.spec(dbc.MOTOR_CMD).step_signal
        self._cmd_alive = AliveCounter(max_delta=2)
        self.ticks = 0
        self.wall_s = 0.0
        self._t_wall0 = time.time()
        self._tx_error_reported = False

    def _recv(self, timeout: float) -> can.Message | None:
        """bus.recv; a frame the interface cannot unpack (e.g. a forged udp_multicast datagram)
        is counted and skipped, never a crash."""
        try:
            return self.bus.recv(timeout)
        except can.CanOperationError:
            self.faults.bus_error += 1
            return None

    def _send_raw(self, frames: list[tuple[int, bytes]], stamp: float | None) -> None:
        self._send([can.Message(arbitration_id=fid, is_extended_id=False, dlc=len(d), data=d)
                    for fid, d in frames], stamp)

    def _send(self, frames: list[can.Message], stamp: float | None) -> None:
        for msg in frames:
            msg.timestamp = time.time() if stamp is None else stamp
            msg.is_rx = False
            try:
                self.bus.send(msg)
            except can.CanError as exc:
                self.faults.tx_error += 1
                if not self._tx_error_reported:
                    log.error("send failed: %s (counted; further failures are counted silently)", exc)
                    self._tx_error_reported = True
                continue
            self.echo.sent(msg.arbitration_id, msg.data)
            if self.recorder:
                self.recorder.record(msg)

    def _take(self, msg: can.Message, stamp: float | None) -> dict | None:
        """Log a received frame. Returns the signals of a motor command ({} for a rejected one),
        None for any other frame."""
        ep = self.secoc
        if stamp is not None:
            msg.timestamp = stamp
        if msg.arbitration_id in self._own and not msg.is_error_frame:
            if ep is not None and msg.arbitration_id == ep.own_sync_id:
                # our echo, or a request in our name we never sent (forged, replayed), whose
                # answer (a new epoch) we must follow: the Endpoint tells them apart
                ep.on_sync(msg.arbitration_id, bytes(msg.data), time.monotonic())
            if not self.echo.is_echo(msg.arbitration_id, msg.data):
                # another sender on our ID: counted, never taken, and not logged: the plant's
                # log is the bench's record of what the plant sent (its TRUTH frames are the
                # score's reference); `ecu --log` or candump records such frames
                self.faults.second_sender += 1
            return None                       # (else our own frame echoed back: udp_multicast)
        if self.recorder:
            self.recorder.record(msg)
        if msg.is_extended_id:
            return None                       # the DBC's frames are 11-bit: a 29-bit one is none of them
        if ep is not None and msg.arbitration_id in ep.sync_ids and not msg.is_error_frame:
            answers = ep.on_sync(msg.arbitration_id, bytes(msg.data), time.monotonic())
            if answers:
                self._send_raw(answers, stamp)
                self._answered_sync = True
            return None
        if msg.arbitration_id != self._cmd_id or msg.is_error_frame:
            return None
        try:
            spec, values = self.codec.decode(msg.arbitration_id, msg.data)
        except FrameError as exc:
            setattr(self.faults, exc.kind, getattr(self.faults, exc.kind, 0) + 1)
            # the ECU's command, if a bad one (keep the last): with SecOC only if its MAC, which
            # leaves the CRC byte out, verifies; junk on the ID is no answer to a tick
            if ep is not None and (exc.kind != "checksum"
                                   or ep.verify(msg.arbitration_id, bytes(msg.data)) != sec.OK):
                return self._unauthentic(stamp)
            self._auth_run = 0
            if exc.kind == "checksum":
                self._cmd_alive.wrong_crc()           # (E2E_P02Check's WRONGCRC call)
            return {}
        if ep is not None and ep.verify(msg.arbitration_id, bytes(msg.data)) != sec.OK:
            return self._unauthentic(stamp)
        self._auth_run = 0
        status = self._cmd_alive.check(values[spec.counter_signal])
        if status == AliveCounter.REPEATED:   # no new data (E2E_P02Check): never applied, no answer
            self.faults.repeated += 1
            return None
        if status == AliveCounter.WRONG_SEQUENCE:
            self.faults.sequence += 1
        return values

    def _unauthentic(self, stamp: float | None) -> None:
        """A command that failed SecOC: counted, never applied, no answer to a tick;
        ``AUTH_FAIL_LIMIT`` in a row open the H-bridge; the plant asks for a resync."""
        self.faults.auth += 1
        self._auth_run += 1
        if self._auth_run == AUTH_FAIL_LIMIT:
            self.faults.bridge_opened += 1
            self.sim.command(BRIDGE_OPEN)      # the spring takes the valve to limp-home
        self._send_raw(self.secoc.requests(time.monotonic()), stamp)
        return None

    # -- time modes ----------------------------------------------------------------------
    def run(self) -> None:
        start = time.perf_counter()
        try:
            if self.mode == "lockstep":
                self._run_lockstep()
            else:
                self._run_realtime()
        finally:
            self.wall_s = time.perf_counter() - start

    def _wait_command(self, k: int, timeout_s: float, stamp: float | None,
                      until_sync: bool = False) -> dict | None:
        """Wait for the motor command answering tick k ({} if the ECU's arrived with a bad CRC);
        with ``until_sync`` give up SYNC_ANSWER_WAIT_S after a sync response has been sent."""
        deadline = time.monotonic() + timeout_s
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0.0:
                return None
            msg = self._recv(remaining)
            if msg is not None:
                cmd = self._take(msg, stamp)
                if until_sync and self._answered_sync:
                    # the ECU may not have had our freshness for this tick: ask again soon,
                    # unless its answer comes in the meantime
                    until_sync = False
                    deadline = min(deadline, time.monotonic() + SYNC_ANSWER_WAIT_S)
                if cmd is None:
                    continue
                if cmd and cmd[self._cmd_step] != k & 0xF:
                    self.faults.stale_commands += 1
                    continue
                return cmd

    def _handshake(self, stamp: float | None, cmd_stamp: float | None) -> dict:
        """Repeat tick 0 until the ECU answers it (its start-up may take a while); returns the
        tick-0 command. Each repeat carries the same E2E counters and data, with SecOC fresh
        freshness: the ECU takes it as a retransmission (REPEATED, no new data and no E2E
        state-machine verdict) and answers it again; the answers after the first come stale."""
        self._sync_command_stream(stamp)
        frames = self.tx.counted(0)
        waited = 0.0
        while True:
            self._answered_sync = False
            self._send(self.tx.messages(0, frames), stamp)
            t0 = time.monotonic()
            cmd = self._wait_command(0, self.handshake_interval_s, cmd_stamp, until_sync=True)
            if cmd is not None:
                return cmd
            waited += time.monotonic() - t0
            if waited >= self.peer_timeout_s:
                raise UsageError(f"no {dbc.MOTOR_CMD} within {self.peer_timeout_s:g} s: "
                                 "is the ECU running on this bus?")

    def _sync_command_stream(self, stamp: float | None) -> None:
        """Obtain the freshness of ETC_MOTOR_CMD from the ECU before the first tick (the frames
        logged at ``stamp``: lockstep's simulated start)."""
        ep = self.secoc
        if ep is None:
            return
        give_up = time.monotonic() + self.peer_timeout_s
        while not ep.synced:
            now = time.monotonic()
            if now >= give_up:
                raise UsageError(f"no SecOC freshness sync for {dbc.MOTOR_CMD} within {self.peer_timeout_s:g} s: "
                                 "is the ECU running on this bus? (and on the same SecOC key)")
            self._send_raw(ep.requests(now), stamp)
            msg = self._recv(min(sec.SYNC_RETRY_S, give_up - now))
            if msg is not None:
                self._take(msg, stamp)

    def _run_lockstep(self) -> None:
        sim, dt, lat = self.sim, self.sim.dt, self.latency_s
        t0 = self._t_wall0
        cmd = self._handshake(t0, t0 + lat)
        for k in range(sim.n_ticks):
            if k:
                frames = self.tx.counted(k)
                self._send(self.tx.messages(k, frames), t0 + k * dt)
                give_up = time.monotonic() + self.peer_timeout_s
                retransmit = self.secoc is not None
                while True:
                    wait = min(RETRANSMIT_S, give_up - time.monotonic()) if retransmit else self.peer_timeout_s
                    cmd = self._wait_command(k, wait, t0 + k * dt + lat)
                    if cmd is not None or time.monotonic() >= give_up or not retransmit:
                        break
                    self.faults.retransmissions += 1
                    self._send(self.tx.messages(k, [f for f in frames if f[0] == dbc.TPS]), t0 + k * dt)
                if cmd is None:
                    raise UsageError(f"the ECU stopped answering at t = {k * dt:.3f} s "
                                     f"(no {dbc.MOTOR_CMD} for {self.peer_timeout_s:g} s)")
            # [t_k, t_k + latency] under the previous command, then the new one
            sim.advance(lat)
            if cmd:
                sim.command(cmd)
            sim.advance(dt - lat)
            self.ticks = k + 1

    def _run_realtime(self) -> None:
        """The scenario clock starts when the ECU has answered tick 0 (the handshake), then
        runs on absolute deadlines t_start + k dt."""
        sim, dt = self.sim, self.sim.dt
        spin_s = 3e-4                          # poll (instead of sleeping in select) this close to a deadline
        clock = time.perf_counter
        cmd = self._handshake(None, None)
        if cmd:
            sim.command(cmd)
        t_start = clock()
        self.ticks = 1
        t_done = 0.0                           # simulated time integrated so far
        got_command = True

        def on_frame(msg: can.Message) -> None:
            nonlocal t_done, got_command
            t_rx = clock() - t_start
            if t_rx > t_done:                  # hold the old command up to its arrival
                sim.advance(t_rx - t_done)
                t_done = t_rx
            cmd = self._take(msg, None)
            if cmd is not None:
                got_command = True
                if cmd:
                    sim.command(cmd)

        for k in range(1, sim.n_ticks + 1):
            deadline = t_start + k * dt
            while True:                        # until the deadline: take commands as they arrive
                remaining = deadline - clock()
                if remaining <= 0.0:
                    break
                msg = self._recv(remaining - spin_s if remaining > spin_s else 0.0)
                if msg is not None:
                    on_frame(msg)
            # take what has arrived even when late (catching up after a stall), so commands
            # apply and the log keeps the bus order
            while (msg := self._recv(0.0)) is not None:
                on_frame(msg)
            if k == sim.n_ticks:
                break
            if not got_command:
                self.faults.late_commands += 1
            if clock() - deadline > dt:
                self.faults.overruns += 1
            if k * dt > t_done:
                sim.advance(k * dt - t_done)
                t_done = k * dt
            got_command = False
            self._send(self.tx.encode(k), None)
            self.ticks = k + 1
