"""The lockstep plant's repeats of a tick it has had no answer to, against the ECU's E2E state
machines: the tick-0 handshake (plant/node.py: every tick-0 frame again each
``handshake_interval_s``) and the ETC_TPS retransmission (``RETRANSMIT_S``).

Both send the same frame again, same counter and data, with fresh SecOC freshness: the sender's
retransmission, which the ECU answers again and which is no new verdict for the stream's E2E
state machine (ecu/node/core.py). Before, each copy went into the window as REPEATED: an ECU
whose first answer came 0.6 s late (a slow start, a stalled host) took three handshake repeats,
which made all three streams INVALID at the start of a healthy run, U0407 and U0408 confirmed
and limp-home for the whole run (the pedal never read released); three answers lost mid-run
took ETC_TPS INVALID and the ECU to limp-home for 9 ms.

The real PlantNode runs here against an EcuCore on a bus in this process, on a simulated clock
(plant.node's ``time``), so the 0.2 s and 0.1 s waits take no time and the number of repeats is
exact: the ECU's lateness is the number of copies it waits for, not a time."""

from __future__ import annotations

import dataclasses

import can
import pytest

import dbc
from bench.inprocess import secured_pair
from dbc.e2e_sm import SM_INVALID, SM_VALID
from dbc.transfer import tps_voltages
from ecu import calibration
from ecu.control.registry import make
from ecu.node import STATE_NORMAL
from plant import node as plant_node
from plant import scenarios
from plant.node import PlantNode, PlantSim
from plant.params import ThrottleParams

from support import CODEC, dithered

TPS_ID, PEDAL_ID, SUPPLY_ID, CMD_ID, STATUS_ID = (CODEC.spec(n).frame_id for n in
                                                 (dbc.TPS, dbc.PEDAL, dbc.SUPPLY, dbc.MOTOR_CMD, dbc.STATUS))
STREAMS = {TPS_ID: dbc.TPS, PEDAL_ID: dbc.PEDAL, SUPPLY_ID: dbc.SUPPLY}
E2E_DTCS = ("U0407", "U0408", "U0409")


class Clock:
    """plant.node's ``time``: one simulated clock, which only the bus's recv advances."""

    def __init__(self, t: float = 1000.0):
        self.t = t

    def monotonic(self) -> float:
        return self.t

    time = perf_counter = monotonic


class EcuOnTheBus:
    """A python-can bus between one PlantNode and an EcuCore (SecOC synchronised: secured_pair).

    The ECU is late with its first answer: it takes the frames the plant sends only once the
    plant has sent tick 0's ETC_TPS ``tick0_copies`` times (then all of them, in order), as an
    ECU busy for that long after the first frame does; from then on each frame at once. Its
    answers to tick ``lose_tick`` are lost ``lose_answers`` times (a flooded bus). ``recv``
    returns the next answer or advances the clock by its timeout; ``e2e`` holds each stream's
    state machine state after every frame of it, ``states`` the EcuState of every STATUS frame
    that reached the plant."""

    def __init__(self, core, clock: Clock, tick0_copies: int = 1, lose_tick: int = -1, lose_answers: int = 0):
        self.core, self.clock = core, clock
        self.tick0_copies, self.lose_tick, self.lose_answers = tick0_copies, lose_tick, lose_answers
        self.held: list[can.Message] = []
        self.rx: list[can.Message] = []
        self.tps_sent: list[int] = []        # the alive counter of every ETC_TPS frame the plant sent
        self.e2e = {name: [] for name in STREAMS.values()}
        self.states: list[int] = []
        self.step = -1                       # the plant's tick, as its ETC_TPS frames count it

    def send(self, msg: can.Message, timeout=None) -> None:
        msg = can.Message(arbitration_id=msg.arbitration_id, is_extended_id=False, data=bytes(msg.data))
        if msg.arbitration_id == TPS_ID:
            counter = CODEC.decode(TPS_ID, bytes(msg.data))[1][CODEC.spec(dbc.TPS).counter_signal]
            if not self.tps_sent or counter != self.tps_sent[-1]:
                self.step += 1
            self.tps_sent.append(counter)
        self.held.append(msg)
        if self.tps_sent.count(0) < self.tick0_copies:
            return
        for m in self.held:
            self._ecu(m)
        self.held = []

    def _ecu(self, msg: can.Message) -> None:
        core = self.core
        answers = core.handle(msg.arbitration_id, bytes(msg.data), self.clock.t)
        if msg.arbitration_id in STREAMS:
            name = STREAMS[msg.arbitration_id]
            self.e2e[name].append(core.e2e_state(name))
        if answers and self.step == self.lose_tick and self.lose_answers > 0:
            self.lose_answers -= 1
            answers = []
        for name, signals, counter in answers:
            fid = CODEC.spec(name).frame_id
            self.rx.append(can.Message(arbitration_id=fid, is_extended_id=False,
                                       data=core.encode(name, signals, counter), timestamp=self.clock.t))
            if fid == STATUS_ID:
                self.states.append(CODEC.decode(fid, bytes(self.rx[-1].data))[1]["EcuState"])
        self.rx += [can.Message(arbitration_id=f, is_extended_id=False, data=d) for f, d in core.take_sync()]

    def recv(self, timeout=None):
        if self.rx:
            return self.rx.pop(0)
        self.clock.t += timeout if timeout else 1e-3
        return None


def run(monkeypatch, duration_s: float = 0.3, **late) -> tuple[PlantNode, EcuOnTheBus]:
    """The step scenario (the pedal held at 20 deg: never released) for ``duration_s`` in lockstep,
    the real PlantNode against a secured EcuCore late as ``late`` says (EcuOnTheBus)."""
    clock = Clock()
    monkeypatch.setattr(plant_node, "time", clock)
    cal = calibration.load()
    core, plant_ep = secured_pair(CODEC, cal, make("pid", cal, 1e-3))
    bus = EcuOnTheBus(core, clock, **late)
    sim = PlantSim(dataclasses.replace(scenarios.get("step"), duration_s=duration_s), ThrottleParams(), seed=1)
    plant = PlantNode(bus, CODEC, sim, mode="lockstep", secoc=plant_ep)
    plant.run()
    assert plant.ticks == sim.n_ticks
    return plant, bus


def assert_healthy(bus: EcuOnTheBus) -> None:
    core = bus.core
    for name, states in bus.e2e.items():
        assert SM_INVALID not in states, name
        assert states[-1] == SM_VALID, name
    assert set(bus.states) == {STATE_NORMAL}
    assert (core.faults.e2e_invalid_tps, core.faults.e2e_invalid_pedal, core.faults.e2e_invalid_supply) == (0, 0, 0)
    assert {code: core.dtcs.status(code) for code in E2E_DTCS} == dict.fromkeys(E2E_DTCS, 0)


@pytest.mark.parametrize("copies", [1, 4, 8])
def test_an_ecu_that_answers_the_handshake_late_starts_normal_with_every_stream_valid(monkeypatch, copies):
    """Tick 0 sent ``copies`` times before the ECU takes the first (0, 0.6 s, 1.4 s late): it
    answers each copy (the plant takes the first answer, the others come stale), and no copy but
    the first is a verdict for the state machines: INIT, VALID with the 8th OK after it, Normal
    from the first step, no E2E DTC."""
    plant, bus = run(monkeypatch, tick0_copies=copies)
    assert bus.tps_sent[:copies + 1] == [0] * copies + [1]          # the handshake repeated tick 0
    assert bus.core.faults.reanswered == copies - 1                  # every copy answered ...
    assert plant.faults.stale_commands == copies - 1                 # ... the plant took the first
    assert bus.core.steps == plant.ticks
    assert_healthy(bus)


def test_answers_lost_mid_run_make_retransmissions_that_keep_the_tps_stream_valid(monkeypatch):
    """Three answers to tick 100 lost: the plant sends that ETC_TPS frame again after each
    RETRANSMIT_S, the ECU answers each copy again, the fourth answer comes through; the stream
    stays VALID and the ECU Normal (before: INVALID at the third copy, 9 ms of limp-home, U0407)."""
    plant, bus = run(monkeypatch, lose_tick=100, lose_answers=3)
    assert plant.faults.retransmissions == 3
    assert bus.tps_sent[100:105] == [100 & 0xF] * 4 + [101 & 0xF]
    assert bus.core.faults.reanswered == 3
    assert_healthy(bus)


def test_a_secured_frame_that_repeats_the_counter_with_new_data_is_still_repeated_to_the_state_machine():
    """Only a copy of the last frame (the same counter and data, fresh freshness) is the sender's
    retransmission. A frame from the key holder that repeats the counter with other data (a
    sender whose counter is stuck) is REPEATED as before: the third in a VALID window makes the
    stream INVALID (7 OKs of 10) and the ECU goes to limp-home (U0407)."""
    cal = calibration.load()
    core, plant_ep = secured_pair(CODEC, cal, make("pid", cal, 1e-3))

    def tps(counter: int, n: int) -> bytes:
        v1, v2 = tps_voltages(dithered(20.0, n))
        return plant_ep.protect(TPS_ID, CODEC.encode(dbc.TPS, {"TPS1_Voltage": v1, "TPS2_Voltage": v2}, counter))

    for k in range(12):
        core.handle(TPS_ID, tps(k & 0xF, k))
    assert core.e2e_state(dbc.TPS) == SM_VALID
    same = tps(11, 11)                                   # the last frame again, fresh freshness
    core.handle(TPS_ID, same)
    assert core.e2e_state(dbc.TPS) == SM_VALID and core.faults.reanswered == 1
    states = []
    for n in (12, 13, 14):                               # counter 11 again, each with a new sample
        core.handle(TPS_ID, tps(11, n))
        states.append(core.e2e_state(dbc.TPS))
    assert states == [SM_VALID, SM_VALID, SM_INVALID]
    assert core.faults.repeated == 4


@pytest.mark.parametrize("message, dtc", [(dbc.PEDAL, "U0408"), (dbc.SUPPLY, "U0409")])
def test_a_stuck_sender_behind_a_live_secoc_layer_is_still_judged_by_the_state_machine(message, dtc):
    """A sender whose application sticks from tick 400 while its SecOC layer goes on sending its
    last frame every cycle (same counter and data, fresh freshness): the ticks go on between the
    copies (new ETC_TPS frames, control steps), so they are no retransmission but REPEATED
    verdicts: the stream goes INVALID at the third in its window (7 OKs of 10) and the E2E DTC
    confirms, as without SecOC. (Taken for retransmissions, the copies left the stream VALID and
    only the stream's timeout spoke.)"""
    from bench import inprocess

    cal = calibration.load()
    core, plant_ep = secured_pair(CODEC, cal, make("pid", cal, 1e-3))
    fid = CODEC.spec(message).frame_id
    tick, frozen = [0], []
    handle = core.handle

    def stuck(frame_id, data, now_s=None):
        if frame_id == TPS_ID:
            tick[0] += 1
        if frame_id == fid and tick[0] >= 400:
            frozen.append(frozen[0] if frozen else data)
            data = plant_ep.protect(frame_id, frozen[0])
        return handle(frame_id, data, now_s)

    core.handle = stuck
    sim = PlantSim(dataclasses.replace(scenarios.get("step"), duration_s=0.6), ThrottleParams(), seed=1, dt=1e-3)
    for _ in inprocess.lockstep(core, sim, CODEC, plant_ep):
        pass
    assert len(frozen) > 10
    assert core.e2e_state(message) == SM_INVALID
    assert core.dtcs.status(dtc) & 0x09 == 0x09                  # testFailed, confirmed
    assert core.e2e_state(dbc.TPS) == SM_VALID
