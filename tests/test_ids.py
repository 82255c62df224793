"""Intrusion detection (ecu/diagnostics/ids.py) in one process: EcuCore and the plant's SecOC endpoint
exchanging real frames (bench.inprocess.secured_pair), lockstep paced faster than real time and
realtime paced, then the anomalies injected by hand."""

from __future__ import annotations

import dataclasses

import pytest

import dbc
from bench.inprocess import secured_pair
from ecu import calibration
from ecu.control.registry import make
from ecu.diagnostics.dtc import TF
from ecu.diagnostics.ids import FLOOD_LIMIT, WINDOW_TPS_FRAMES
from plant import scenarios
from plant.node import PlantSim
from plant.params import ThrottleParams

from support import CODEC

PEDAL_ID = CODEC.spec(dbc.PEDAL).frame_id


class Loop:
    """Plant frames into the ECU, tick by tick; ``period_s`` is the pace on the node clock."""

    def __init__(self, period_s: float):
        cal = calibration.load()
        self.core, self.plant = secured_pair(CODEC, cal, make("pid", cal, 1e-3))
        sc = dataclasses.replace(scenarios.get("step"), duration_s=3.0)
        self.sim = PlantSim(sc, ThrottleParams(), seed=1)
        self.period_s = period_s
        self.k = 0
        self.counters = {}
        self.sent: list[tuple[int, bytes]] = []

    def run(self, ticks: int, extra=None) -> None:
        core = self.core
        for _ in range(ticks):
            k, now = self.k, self.k * self.period_s
            cmd = None
            for name, signals in self.sim.frames(k):
                if name in (dbc.TRUTH, dbc.TPS):
                    c = k & 0xF
                else:
                    c = self.counters.get(name, 0)
                    self.counters[name] = (c + 1) & 0xF
                fid = CODEC.spec(name).frame_id
                data = self.plant.protect(fid, CODEC.encode(name, signals, c))
                self.sent.append((fid, data))
                for out, sig, _ in core.handle(fid, data, now):
                    if out == dbc.MOTOR_CMD:
                        cmd = sig
            if extra is not None:
                extra(self, now)
            core.tick(now)
            self.sim.advance(2.5e-4)
            if cmd:
                self.sim.command(cmd)
            self.sim.advance(1e-3 - 2.5e-4)
            self.k += 1


def dtc_failed(core, code) -> bool:
    return bool(core.dtcs.status(code) & TF)


@pytest.mark.parametrize("period_s", [1e-3, 0.2e-3, 2e-3])   # realtime, lockstep 5x fast, a slow host
def test_a_healthy_run_trips_nothing(period_s):
    loop = Loop(period_s)
    loop.run(2000)
    c = loop.core.ids.counters
    assert c.windows >= 2000 // WINDOW_TPS_FRAMES
    assert (c.second_sender, c.rate_anomalies, c.flood_frames, c.floods) == (0, 0, 0, 0)
    assert not any(dtc_failed(loop.core, code) for code in ("U1410", "U1411", "U1412", "U1107", "U1108"))


def test_replayed_pedal_frames_are_a_rate_anomaly_and_are_not_applied():
    loop = Loop(1e-3)
    loop.run(300)
    recorded = [f for f in loop.sent if f[0] == PEDAL_ID]

    def replay(lp, now):
        for fid, data in recorded[:5]:                     # 5 old pedal frames per tick
            lp.core.handle(fid, data, now)

    before = loop.core.faults.auth
    loop.run(200, replay)
    c = loop.core.ids.counters
    assert c.rate_anomalies >= 1 and dtc_failed(loop.core, "U1411")
    assert loop.core.faults.auth - before == 5 * 200           # every replayed frame dropped
    assert dtc_failed(loop.core, "U1108")                      # and reported as unauthentic
    # after the attack: ten clean windows heal U1411
    loop.run(1200)
    assert not dtc_failed(loop.core, "U1411")


def test_flood_of_id_0_is_counted_and_reported():
    loop = Loop(1e-3)
    loop.run(200)

    def flood(lp, now):
        for _ in range(3):
            lp.core.handle(0x000, bytes(8), now)

    steps = loop.core.steps
    loop.run(100, flood)
    c = loop.core.ids.counters
    assert c.flood_frames == 300 and c.floods >= 1 and dtc_failed(loop.core, "U1412")
    assert loop.core.steps - steps == 100                       # every control step still ran
    assert FLOOD_LIMIT <= 300


def test_second_sender_is_counted_and_reported():
    loop = Loop(1e-3)
    loop.run(150)
    loop.core.ids.second_sender(CODEC.spec(dbc.MOTOR_CMD).frame_id)
    loop.run(150)
    assert loop.core.ids.counters.second_sender == 1 and dtc_failed(loop.core, "U1410")


def test_forged_tps_frames_are_dropped_and_a_run_is_a_timeout():
    loop = Loop(1e-3)
    loop.run(300)
    core = loop.core
    tps_id = CODEC.spec(dbc.TPS).frame_id
    steps = core.steps
    forged = CODEC.encode(dbc.TPS, {"TPS1_Voltage": 4.4, "TPS2_Voltage": 0.6}, (loop.k) & 0xF)
    outs = [core.handle(tps_id, forged, loop.k * 1e-3) for _ in range(3)]
    assert core.steps == steps                                  # no step on a forged frame
    assert outs[:2] == [[], []]
    assert outs[2] and outs[2][0][0] == dbc.MOTOR_CMD and outs[2][0][1]["MotorEnable"] == 0   # safe command
    assert core.faults.auth == 3 and dtc_failed(core, "U1107")
    loop.run(50)                                                # genuine frames again: it recovers
    assert core.state in (1, 2) and core.steps == steps + 50


def test_the_node_tells_its_own_echoes_from_a_second_sender():
    import can

    from ecu.node import EcuNode

    loop = Loop(1e-3)
    node = EcuNode(None, loop.core)
    repeated = can.Message(arbitration_id=0x7E8, is_extended_id=False, data=bytes.fromhex("037f2737cccccccc"))
    sent = []
    for k in range(3 * node.echo.kept):                 # more than it remembers, many identical
        msg = repeated if k % 3 == 0 else can.Message(arbitration_id=0x0A0, is_extended_id=False,
                                                      data=k.to_bytes(8, "little"))
        node.echo.sent(msg.arbitration_id, msg.data)
        sent.append(msg)
        if k % 2 == 0:                                  # echoes come back, late and in bursts
            for m in sent:
                node._own_id_frame(m)
            sent = []
    for m in sent:
        node._own_id_frame(m)
    assert loop.core.ids.counters.second_sender == 0
    node._own_id_frame(can.Message(arbitration_id=0x0A0, is_extended_id=False, data=bytes(8)))
    node._own_id_frame(repeated)                        # one more than it sent
    assert loop.core.ids.counters.second_sender == 2


def test_a_flood_of_29_bit_frames_that_win_arbitration_is_a_flood():
    """A 29-bit frame arbitrates with its 11 most significant bits first (ISO 11898-1: the base
    ID, then SRR and IDE recessive, so it loses only to the 11-bit frame of the same base): one
    whose base ID is below ETC_MOTOR_CMD's 0x0A0 wins against all control traffic, as an 11-bit
    flood of ID 0x000 does. Before, the node counted such frames as unknown IDs only and the
    detector never saw them: a flood of 29-bit ID 0x00000000 raised no U1412."""
    import can

    from ecu.node import EcuNode

    loop = Loop(1e-3)
    loop.run(200)
    node = EcuNode(None, loop.core)

    def flood(lp, now):
        for can_id in (0x0, 0x1234, (0x09F << 18) | 0x3FFFF):     # base IDs 0x000, 0x000, 0x09F
            node._frame(can.Message(arbitration_id=can_id, is_extended_id=True, data=bytes(8)), now)

    loop.run(100, flood)
    c = loop.core.ids.counters
    assert loop.core.faults.unknown_id == 300
    assert c.flood_frames == 300 and c.floods >= 1 and dtc_failed(loop.core, "U1412")
    # 29-bit frames that lose arbitration to the control traffic are no flood (unknown IDs only)
    loop.run(1200)
    assert not dtc_failed(loop.core, "U1412")
    before = c.flood_frames

    def low_priority(lp, now):
        for can_id in (0x0A0 << 18, 0x1FFFFFFF, 0x7E0 << 18):
            node._frame(can.Message(arbitration_id=can_id, is_extended_id=True, data=bytes(8)), now)

    loop.run(100, low_priority)
    assert c.flood_frames == before and not dtc_failed(loop.core, "U1412")
