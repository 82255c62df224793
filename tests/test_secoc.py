"""SecOC (dbc/secoc.py): the CMAC against RFC 4493, one frame laid out by hand, the freshness
rule (lost, reordered, replayed frames, restarts of either side), the sync exchange, keys."""

from __future__ import annotations

import subprocess
import sys

import pytest
from cantools.autosar.end_to_end import compute_profile2_crc
from cryptography.hazmat.primitives import cmac
from cryptography.hazmat.primitives.ciphers import algorithms

import dbc
from dbc import secoc
from dbc.bus import fresh_udp_group

from support import CODEC

TPS_ID = CODEC.spec(dbc.TPS).frame_id
CMD_ID = CODEC.spec(dbc.MOTOR_CMD).frame_id
PEDAL_ID = CODEC.spec(dbc.PEDAL).frame_id
KEY = bytes(range(16))

# RFC 4493 section 4: key and the four examples
RFC_KEY = bytes.fromhex("2b7e151628aed2a6abf7158809cf4f3c")
RFC_MSG = bytes.fromhex("6bc1bee22e409f96e93d7e117393172a" "ae2d8a571e03ac9c9eb76fac45af8e51"
                        "30c81c46a35ce411e5fbc1191a0a52ef" "f69f2445df4f9b17ad2b417be66c3710")
RFC_TAGS = {0: "bb1d6929e95937287fa37d129b756746", 16: "070a16b46b4d4144f79bdd9dd04a287c",
            40: "dfa66747de9ae63030ca32611497c827", 64: "51f0bebf7e3b9d92fc49741779363cfe"}


class Clock:
    def __init__(self, t=1_800_000_000.0):
        self.t = t

    def __call__(self):
        return self.t


@pytest.mark.parametrize("n", sorted(RFC_TAGS))
def test_cmac_matches_rfc_4493(n):
    assert secoc.Mac(RFC_KEY).tag(RFC_MSG[:n]).hex() == RFC_TAGS[n]
    again = secoc.Mac(RFC_KEY)                     # the copied context keeps no state between tags
    again.tag(b"something else")
    assert again.tag(RFC_MSG[:n]).hex() == RFC_TAGS[n]


def pair(clock=None):
    clock = clock or Clock()
    plant = secoc.Endpoint(CODEC, KEY, "PLANT", clock=clock)
    ecu = secoc.Endpoint(CODEC, KEY, "ECU", clock=clock)
    return plant, ecu, clock


def sync(receiver, sender):
    """One request/response exchange, as the bus would carry it; returns the responses."""
    out = []
    for fid, data in receiver.requests(None):
        for rfid, rdata in sender.on_sync(fid, data):
            if rdata[0] & 1:                                # Kind 1: a response
                out.append((rfid, rdata))
                receiver.on_sync(rfid, rdata)
    return out


def test_a_start_up_request_makes_the_peer_ask_back():
    plant, ecu, clock = pair()
    (fid, req), *_ = ecu.requests(None)                    # the ECU starts: no freshness at all
    assert req[4] >> 4 & 1 == 1                             # Value bit 32: start-up
    frames = plant.on_sync(fid, req)
    kinds = sorted(d[0] & 1 for _, d in frames)
    assert kinds == [0, 1]                                  # its answer, and its own request (CMD)
    # the ECU takes its answer and answers the plant's request: both synchronised, nothing failed
    frames = [f for fid_, d in frames for f in ecu.on_sync(fid_, d)]
    for fid_, d in frames:
        plant.on_sync(fid_, d)
    assert ecu.is_synced(TPS_ID) and plant.synced
    assert ecu.verify(TPS_ID, plant.protect(TPS_ID, tps())) == secoc.OK
    assert ecu.stats.failed == plant.stats.failed == 0


@pytest.mark.parametrize("turn_at", [None, 4, 8])
def test_a_starting_nodes_burst_of_requests_is_asked_back_once_and_both_end_synchronised(turn_at):
    """A starting ECU asks for each of its three streams at once; the plant asks back once per
    epoch tick, not once per request. Before, its ask-backs (one per request, and one per request
    the ECU asked back in turn: 7 requests for ETC_MOTOR_CMD) pushed its own earlier nonces out of
    the NONCES_KEPT it keeps; when the ECU answered one of those after its epoch tick had turned
    (``turn_at``: the exchange's n-th frame), the plant refused the answer and stayed an epoch
    behind, and every command failed."""
    clock = Clock()
    clock.t = secoc.EPOCH_UNIX_S + (secoc.epoch_tick(clock.t) + 0.9) * secoc.EPOCH_TICK_S   # before a tick turns
    plant, ecu, clock = pair(clock)
    burst = ecu.requests(None)
    assert len(burst) == len(ecu.rx) >= 2 and all(d[4] >> 4 & 1 for _, d in burst)   # each stream; start-up
    queue = [("ecu", f) for f in plant.requests(None)] + [("plant", f) for f in burst]   # (to, frame)
    asked_back, n = 0, 0
    while queue:
        to, (fid, data) = queue.pop(0)
        n += 1
        if n == turn_at:
            clock.t += 0.5 * secoc.EPOCH_TICK_S                      # the tick turns on the way
        node, other = (plant, "ecu") if to == "plant" else (ecu, "plant")
        for f in node.on_sync(fid, data):
            if to == "plant" and f[1][0] & 1 == 0:
                asked_back += 1                                      # a request of the plant's
            queue.append((other, f))
    assert 1 <= asked_back <= (1 if turn_at is None else 2)         # once per tick
    assert plant.synced and ecu.synced
    assert plant.verify(CMD_ID, ecu.protect(CMD_ID, cmd())) == secoc.OK
    assert ecu.verify(TPS_ID, plant.protect(TPS_ID, tps())) == secoc.OK


def fail_tps(ecu):
    """RESYNC_AFTER_FAILURES frames in a row that fail: the receiver then asks for a sync."""
    for _ in range(secoc.RESYNC_AFTER_FAILURES):
        assert ecu.verify(TPS_ID, bytes(8)) == secoc.FAILED


def tps(counter=5, v1=2.5, v2=1.25):
    return CODEC.encode(dbc.TPS, {"TPS1_Voltage": v1, "TPS2_Voltage": v2}, counter)


def cmd(counter=5):
    return CODEC.encode(dbc.MOTOR_CMD, {"MotorEnable": 1, "DutyCycle_pct": 10.0, "CMD_Step": counter}, counter)


def test_one_frame_laid_out_by_hand():
    plant, ecu, clock = pair()
    R = plant.tx[TPS_ID].R
    frame = plant.protect(TPS_ID, tps())                 # the first frame of the epoch: M = 0
    # TPS1 2.5 V = raw 0x800 (bits 12..23), TPS2 1.25 V = raw 0x400 (bits 24..35), counter 5
    authentic = bytes([0x00, 0x05, 0x80, 0x00, 0x04, 0x00, 0x00, 0x00])   # CRC, FV, MAC zero
    mac_input = bytes([0x00, 0x02]) + authentic + R.to_bytes(8, "big") + (0).to_bytes(4, "big")
    c = cmac.CMAC(algorithms.AES(KEY))
    c.update(mac_input)
    tag = c.finalize()
    expected = bytearray(authentic)
    expected[4] |= 0 << 4                                 # FV low 4 bits of M = 0
    expected[5:8] = tag[:3]                               # MAC: the first 3 bytes, in order
    expected[0] = compute_profile2_crc(bytes(expected), 34)   # E2E CRC last, over the MAC too
    assert frame == bytes(expected)
    # the second frame: M = 1 in the FV nibble, another MAC
    second = plant.protect(TPS_ID, tps())
    assert second[4] >> 4 == 1 and second[5:] != frame[5:]
    # cantools decodes the SecOC signals where the DBC declares them
    v = CODEC.db.decode_message(TPS_ID, frame, decode_choices=False)
    assert v["TPS_MAC"] == tag[0] | tag[1] << 8 | tag[2] << 16 and v["TPS_FV"] == 0


def test_unsynced_receiver_accepts_nothing_until_sync():
    plant, ecu, _ = pair()
    frame = plant.protect(TPS_ID, tps())
    assert ecu.verify(TPS_ID, frame) == secoc.UNSYNCED
    assert len(sync(ecu, plant)) == 3                     # TPS, PEDAL and SUPPLY
    assert ecu.verify(TPS_ID, frame) == secoc.FAILED      # from before the new epoch
    assert ecu.verify(TPS_ID, plant.protect(TPS_ID, tps())) == secoc.OK


def synced_pair():
    return synced_pair_at(Clock())


def synced_pair_at(clock):
    plant, ecu, clock = pair(clock)
    sync(ecu, plant)
    sync(plant, ecu)
    assert ecu.synced and plant.synced
    return plant, ecu, clock


def test_lost_frames_within_the_window_cost_nothing():
    plant, ecu, clock = synced_pair()
    frames = [plant.protect(TPS_ID, tps(counter=k & 0xF)) for k in range(200)]
    accepted = [k for k in (0, 1, 5, 20, 21, 60, 61) if ecu.verify(TPS_ID, frames[k]) == secoc.OK]
    assert accepted == [0, 1, 5, 20, 21, 60, 61]          # gaps of 3, 14, 38 and 38 frames
    # more than the window (64) lost: no candidate verifies; a sync request follows the failures
    assert [ecu.verify(TPS_ID, frames[k]) for k in (130, 131, 132)] == [secoc.FAILED] * 3
    clock.t += secoc.EPOCH_TICK_S                           # the sender answers once per tick
    assert len(sync(ecu, plant)) == 1                     # only the failing stream asks
    assert ecu.verify(TPS_ID, plant.protect(TPS_ID, tps())) == secoc.OK


def test_replayed_reordered_and_duplicate_frames_are_never_applied_twice():
    plant, ecu, _ = synced_pair()
    frames = [plant.protect(TPS_ID, tps(counter=k & 0xF)) for k in range(40)]
    assert ecu.verify(TPS_ID, frames[0]) == secoc.OK
    assert ecu.verify(TPS_ID, frames[2]) == secoc.OK
    assert ecu.verify(TPS_ID, frames[1]) == secoc.FAILED  # reordered: older than the last accepted
    assert ecu.verify(TPS_ID, frames[2]) == secoc.FAILED  # duplicate
    applied = [k for k in range(3, 40) if ecu.verify(TPS_ID, frames[k]) == secoc.OK]
    assert applied == list(range(3, 40))
    # replay of the whole recording: nothing passes, 10,000 attempts
    fails = sum(ecu.verify(TPS_ID, frames[i % 40]) != secoc.OK for i in range(10_000))
    assert fails == 10_000
    # a tampered frame (one data bit) fails, the next genuine one passes
    bad = bytearray(plant.protect(TPS_ID, tps()))
    bad[2] ^= 0x01
    bad[0] = compute_profile2_crc(bytes(bad), 34)          # a valid E2E CRC: only the MAC catches it
    assert ecu.verify(TPS_ID, bytes(bad)) == secoc.FAILED
    assert ecu.verify(TPS_ID, plant.protect(TPS_ID, tps())) == secoc.OK


def test_sender_restart_resynchronises_and_old_frames_stay_dead():
    plant, ecu, clock = synced_pair()
    recorded = [plant.protect(TPS_ID, tps(counter=k & 0xF)) for k in range(50)]
    for f in recorded:
        assert ecu.verify(TPS_ID, f) == secoc.OK
    # the plant restarts: a new process, after its start-up wait (two tick boundaries)
    clock.t += 2 * secoc.EPOCH_TICK_S
    plant2 = secoc.Endpoint(CODEC, KEY, "PLANT", clock=clock)
    assert plant2.tx[TPS_ID].R > plant.tx[TPS_ID].R
    fresh = [plant2.protect(TPS_ID, tps(counter=k & 0xF)) for k in range(3)]
    assert [ecu.verify(TPS_ID, f) for f in fresh] == [secoc.FAILED] * 3
    assert len(sync(ecu, plant2)) == 1
    assert ecu.verify(TPS_ID, plant2.protect(TPS_ID, tps())) == secoc.OK
    # the previous run's frames, replayed: none verifies
    assert all(ecu.verify(TPS_ID, f) == secoc.FAILED for f in recorded)


def test_receiver_restart_resynchronises():
    plant, ecu, clock = synced_pair()
    for k in range(30):
        assert ecu.verify(TPS_ID, plant.protect(TPS_ID, tps(counter=k & 0xF))) == secoc.OK
    recorded = plant.protect(TPS_ID, tps())
    ecu2 = secoc.Endpoint(CODEC, KEY, "ECU", clock=clock)
    assert ecu2.verify(TPS_ID, recorded) == secoc.UNSYNCED
    clock.t += secoc.EPOCH_TICK_S                           # the sender answers once per tick
    sync(ecu2, plant)
    assert ecu2.verify(TPS_ID, recorded) == secoc.FAILED    # sent before the new epoch
    assert ecu2.verify(TPS_ID, plant.protect(TPS_ID, tps())) == secoc.OK


def test_frames_on_the_way_during_a_resync_are_accepted_once():
    plant, ecu, clock = synced_pair()
    assert ecu.verify(TPS_ID, plant.protect(TPS_ID, tps())) == secoc.OK
    in_flight = plant.protect(TPS_ID, tps())               # sent before the request is answered
    clock.t += secoc.EPOCH_TICK_S
    fail_tps(ecu)
    (fid, data), = ecu.requests(None)
    responses = plant.on_sync(fid, data)
    after = plant.protect(TPS_ID, tps())
    for fid, data in responses:
        ecu.on_sync(fid, data)
    assert ecu.verify(TPS_ID, in_flight) == secoc.OK        # previous epoch, above its last
    assert ecu.verify(TPS_ID, in_flight) == secoc.FAILED
    assert ecu.verify(TPS_ID, after) == secoc.OK
    assert ecu.verify(TPS_ID, in_flight) == secoc.FAILED    # the old epoch is gone now


def test_sync_responses_replayed_or_forged_are_refused():
    plant, ecu, clock = synced_pair()
    clock.t += secoc.EPOCH_TICK_S
    fail_tps(ecu)
    (req_id, req), = ecu.requests(None)
    (resp_id, resp), = plant.on_sync(req_id, req)
    assert ecu.on_sync(resp_id, resp) == [] and ecu.stats.syncs_accepted == 4   # 3 streams, then TPS
    R_now = ecu.rx[TPS_ID].R
    # the same response again (its nonce used up) and a recorded request + response replayed
    ecu.on_sync(resp_id, resp)
    ecu.on_sync(req_id, req)          # someone else's request (not its own): noted, not own
    ecu.on_sync(resp_id, resp)
    assert ecu.rx[TPS_ID].R == R_now and ecu.stats.syncs_refused >= 2
    # a forged response with a higher epoch: wrong MAC
    forged = bytearray(resp)
    forged[1] ^= 0x10                                        # a higher R
    ecu.on_sync(req_id, req)
    ecu.on_sync(resp_id, bytes(forged))
    assert ecu.rx[TPS_ID].R == R_now
    # a restarted receiver takes only answers to its own nonces
    ecu2 = secoc.Endpoint(CODEC, KEY, "ECU", clock=clock)
    ecu2.on_sync(req_id, req)
    ecu2.on_sync(resp_id, resp)
    assert not ecu2.is_synced(TPS_ID)
    # and a key that differs verifies nothing
    other = secoc.Endpoint(CODEC, bytes(16), "ECU", clock=clock)
    sync(other, plant)
    assert not other.is_synced(TPS_ID)


def test_a_request_replayed_in_the_receivers_name_is_followed_not_a_desync():
    """A recorded start-up request of an ECU, replayed later: the plant answers it with new
    epochs for TPS and PEDAL. The ECU sees the request on its own sync message (it did not send
    it) and must take those answers, or every genuine frame after them fails until its own
    resync (a pedal timeout, limp-home, in the bus test of the replay attack)."""
    clock = Clock()
    recorded = secoc.Endpoint(CODEC, KEY, "ECU", clock=clock).requests(None)   # an earlier run's start
    clock.t += 10.0
    plant, ecu, _ = synced_pair_at(clock)
    assert ecu.requests(None) == []                       # synchronised: nothing due
    clock.t += secoc.EPOCH_TICK_S
    for fid, data in recorded:                             # the replay, on the bus
        ecu.on_sync(fid, data)                             # the ECU's node passes it on (not its echo)
        for rfid, rdata in plant.on_sync(fid, data):       # new epochs, and the plant asks back
            for afid, adata in ecu.on_sync(rfid, rdata):
                plant.on_sync(afid, adata)
    for fid in (TPS_ID, PEDAL_ID):
        assert ecu.rx[fid].R == plant.tx[fid].R            # the ECU followed both new epochs
    assert ecu.verify(TPS_ID, plant.protect(TPS_ID, tps())) == secoc.OK
    assert plant.verify(CMD_ID, ecu.protect(CMD_ID, cmd())) == secoc.OK
    assert ecu.stats.failed == plant.stats.failed == 0
    # the same request replayed again is answered once more, and followed again
    clock.t += secoc.EPOCH_TICK_S
    for fid, data in recorded:
        ecu.on_sync(fid, data)
        for rfid, rdata in plant.on_sync(fid, data):
            ecu.on_sync(rfid, rdata)
    assert ecu.verify(TPS_ID, plant.protect(TPS_ID, tps())) == secoc.OK


def test_a_nodes_own_echoed_request_is_not_a_foreign_nonce():
    plant, ecu, clock = synced_pair()
    clock.t += secoc.EPOCH_TICK_S
    fail_tps(ecu)
    (fid, req), = ecu.requests(None)
    ecu.on_sync(fid, req)                                  # its own request, echoed back
    assert [own for _, own in ecu.rx[TPS_ID].nonces].count(False) == 0
    (rfid, resp), = plant.on_sync(fid, req)
    ecu.on_sync(rfid, resp)
    assert ecu.verify(TPS_ID, plant.protect(TPS_ID, tps())) == secoc.OK


def test_sender_answers_at_most_once_per_tick():
    plant, ecu, clock = synced_pair()
    R = plant.tx[TPS_ID].R
    answers = 0
    for _ in range(10):
        fail_tps(ecu)
        for fid, data in ecu.requests(None):
            answers += len(plant.on_sync(fid, data))
    assert answers <= 1 and plant.tx[TPS_ID].R <= secoc.epoch_tick(clock()) + 1
    assert plant.tx[TPS_ID].R >= R


def test_restarted_sender_starts_above_everything_it_used(monkeypatch):
    clock = Clock()
    sleeps = []
    plant = secoc.Endpoint(CODEC, KEY, "PLANT", clock=clock)
    ecu = secoc.Endpoint(CODEC, KEY, "ECU", clock=clock)
    for _ in range(3):                                      # bumped as far as the clock allows
        for fid, data in ecu.requests(None):
            plant.on_sync(fid, data)
    used = plant.tx[TPS_ID].R
    secoc.wait_for_fresh_epoch(clock, lambda s: (sleeps.append(s), setattr(clock, "t", clock.t + s)))
    assert 0 < sleeps[0] <= 2 * secoc.EPOCH_TICK_S + 1e-3
    assert secoc.Endpoint(CODEC, KEY, "PLANT", clock=clock).tx[TPS_ID].R > used


def test_command_stream_runs_the_other_way():
    plant, ecu, _ = synced_pair()
    assert CMD_ID in ecu.tx and CMD_ID not in ecu.rx and CMD_ID in plant.rx and TPS_ID not in plant.rx
    frames = [ecu.protect(CMD_ID, CODEC.encode(dbc.MOTOR_CMD, {"MotorEnable": 1, "DutyCycle_pct": 10.0, "CMD_Step": k & 0xF}, k & 0xF))
              for k in range(300)]
    assert [f[4] for f in frames[:3]] == [0, 1, 2]          # 8 FV bits: byte 4 is M mod 256
    assert all(plant.verify(CMD_ID, f) == secoc.OK for f in frames[::7])   # 6 lost between each
    assert plant.protect(TPS_ID, b"x") != b"x" and ecu.protect(TPS_ID, b"x") == b"x"


# -- keys ------------------------------------------------------------------------------------

def test_key_file_and_environment(tmp_path):
    f = tmp_path / "etc.key"
    f.write_text("# pairing key of bench 3\n00112233445566778899aabbccddeeff\n")
    assert secoc.resolve_key(f).key == bytes.fromhex("00112233445566778899aabbccddeeff")
    k = secoc.resolve_key(None, {secoc.KEY_ENV: str(f)})
    assert not k.development and k.source == str(f) and k.warning("ecu") is None
    dev = secoc.resolve_key(None, {})
    assert dev.development and dev.key == b"ETC-BENCH-DEVKEY"
    assert "DEVELOPMENT KEY" in dev.warning("ecu") and "\n" not in dev.warning("ecu")


@pytest.mark.parametrize("text, needle", [(None, "not found"), ("0011", "128"), ("zz" * 16, "not hex"),
                                          ("00" * 16 + "\n" + "11" * 16, "one line"), ("", "one line"),
                                          # an odd count was "not hex digits", of 31 hex digits
                                          ("0" * 31, ": 31 hex digits, AES-128 needs 32"),
                                          ("0" * 33, ": 33 hex digits, AES-128 needs 32"),
                                          ("0" * 30 + "g", "not hex digits")])
def test_bad_key_files_are_one_line_errors(tmp_path, text, needle):
    f = tmp_path / "k.key"
    if text is not None:
        f.write_text(text)
    with pytest.raises(secoc.SecOCKeyError) as exc:
        secoc.resolve_key(f)
    assert str(f) in str(exc.value) and needle in str(exc.value) and "\n" not in str(exc.value)


def test_uds_secret_is_derived_per_ecu():
    a = secoc.uds_secret(KEY, "1ETCEMU0000000001")
    c = cmac.CMAC(algorithms.AES(KEY))
    c.update(b"ETC-UDS-SA-L1" + b"1ETCEMU0000000001")
    assert a == c.finalize() and len(a) == 16
    assert a != secoc.uds_secret(KEY, "1ETCEMU0000000002") != secoc.uds_secret(bytes(16), "1ETCEMU0000000002")
@pytest.mark.parametrize("prog", ["ecu", "plant"])
def test_nodes_name_a_missing_key_file_in_one_line(tmp_path, prog):
    missing = tmp_path / "absent.key"
    group, port = fresh_udp_group()
    p = subprocess.run([sys.executable, "-m", prog, "-i", "udp_multicast", "-c", group, "--port", str(port),
                        "--key-file", str(missing)], capture_output=True, text=True, timeout=60)
    assert p.returncode == 1 and "Traceback" not in p.stderr
    lines = p.stderr.strip().splitlines()
    assert lines == [f"{prog}: error: SecOC key file not found: {missing}"], p.stderr




def test_both_nodes_hand_a_request_in_their_own_name_to_their_endpoint():
    """The node layer: the ECU passes a second sender's frame on its sync message to its
    endpoint, the plant every frame on its own (its echoes and others'); the request's nonce is
    then one a fresh answer may be taken for. Their own echoes are not."""
    import can

    from ecu.node import EcuNode
    from plant import scenarios
    from plant.node import PlantNode, PlantSim
    from plant.params import ThrottleParams
    from support import make_core

    def frame(fid, data):
        return can.Message(arbitration_id=fid, is_extended_id=False, data=data)

    core = make_core("pid", secoc=secoc.Endpoint(CODEC, KEY, "ECU"))
    ecu_node = EcuNode(None, core)
    (fid, req), *_ = secoc.Endpoint(CODEC, KEY, "ECU").requests(None)     # someone else's, in the ECU's name
    before = {n for r in core.secoc.rx.values() for n, _ in r.nonces}
    ecu_node._own_id_frame(frame(fid, req))
    noted = {n for r in core.secoc.rx.values() for n, own in r.nonces if not own} - before
    assert len(noted) == 1

    plant_ep = secoc.Endpoint(CODEC, KEY, "PLANT")
    plant = PlantNode(None, CODEC, PlantSim(scenarios.get("step"), ThrottleParams(), seed=1), secoc=plant_ep)
    own = plant_ep.requests(None)                                        # the plant's own request ...
    for f in own:
        plant._take(frame(*f), None)                                     # ... echoed back: still its own
    assert all(own_flag for n, own_flag in plant_ep.rx[CMD_ID].nonces)
    (pfid, preq), = secoc.Endpoint(CODEC, KEY, "PLANT").requests(None)  # another plant's, replayed
    plant._take(frame(pfid, preq), None)
    assert [own_flag for _, own_flag in plant_ep.rx[CMD_ID].nonces].count(False) == 1


def test_the_ecu_summary_counts_the_exchange(capsys):
    """In one process (bench.inprocess: the sync exchange and the frames as on the bus): the
    ECU's line against what the plant's endpoint counted of the same exchange. Every request of
    one side is answered or ignored by the other (ignored: within the epoch tick of its last
    answer, so how many depends on when the 1/64 s ticks fall), every response is accepted, at
    least one per stream the ECU receives (ETC_TPS, ETC_PEDAL, ETC_SUPPLY), and every sensor frame the
    plant sent verified."""
    import re

    import dataclasses

    from bench.inprocess import lockstep, secured_pair
    from ecu import calibration
    from ecu.cli import _summary
    from ecu.control.registry import make
    from plant import scenarios, units
    from plant.node import PlantSim

    cal = calibration.load()
    core, plant_ep = secured_pair(CODEC, cal, make("pid", cal, 1e-3))
    sim = PlantSim(dataclasses.replace(scenarios.get("step"), duration_s=0.05), units.load(None).params,
                   seed=1, dt=1e-3)
    ticks = list(lockstep(core, sim, CODEC, plant_ep))
    pedal_frames = sum(t.app1_V == t.app1_V for t in ticks)          # ticks with an ETC_PEDAL frame
    supply_frames = len(range(0, len(ticks), dbc.cycle_ticks(dbc.SUPPLY, 1e-3)))   # every 10 ms
    assert len(ticks) == 50 and pedal_frames == 25 and supply_frames == 5
    _summary(core)
    line = next(x for x in capsys.readouterr().err.splitlines() if x.startswith("ecu: SecOC: "))
    m = re.fullmatch(r"ecu: SecOC: frames verified (\d+), failed (\d+), before the sync (\d+); sync requests "
                     r"sent (\d+), answered (\d+), ignored (\d+), refused (\d+); responses accepted (\d+), "
                     r"refused (\d+)", line)
    assert m, line
    verified, failed, unsynced, sent, answered, ignored, req_refused, accepted, refused = map(int, m.groups())
    plant = plant_ep.stats
    assert (verified, failed, unsynced) == (len(ticks) + pedal_frames + supply_frames, 0, 0)
    assert plant.requests_sent == answered + ignored and sent == plant.responses_sent + plant.requests_ignored
    assert accepted == plant.responses_sent >= 3 and plant.syncs_accepted == answered >= 1
    assert refused == 0 == plant.syncs_refused
    assert req_refused == 0 == plant.requests_refused                # every request genuine, heard once


def test_a_29_bit_frame_numbered_as_the_command_is_no_command_to_the_plant():
    """Without SecOC only the identifier tells a command: the DBC's ETC_MOTOR_CMD is 11-bit, so
    the same payload on the 29-bit identifier 0x0A0 is logged and ignored, not applied."""
    import can

    from plant import scenarios
    from plant.node import PlantNode, PlantSim
    from plant.params import ThrottleParams

    plant = PlantNode(None, CODEC, PlantSim(scenarios.get("step"), ThrottleParams(), seed=1))
    data = CODEC.encode(dbc.MOTOR_CMD, {"MotorEnable": 1, "DutyCycle_pct": 40.0, "CMD_Step": 0}, 0)
    extended = can.Message(arbitration_id=CMD_ID, is_extended_id=True, data=data)
    assert plant._take(extended, None) is None
    cmd = plant._take(can.Message(arbitration_id=CMD_ID, is_extended_id=False, data=data), None)
    assert cmd["DutyCycle_pct"] == 40.0 and cmd["MotorEnable"] == 1


def test_the_plant_tells_its_echoes_from_a_second_sender_on_its_ids():
    """udp_multicast echoes the plant's own frames; another sender's frame on one of its IDs (a
    replayed ETC_TPS) is counted and never logged as the plant's (a reviewer found the count
    missing: such frames were taken for echoes)."""
    import can

    from plant import scenarios
    from plant.node import PlantNode, PlantSim
    from plant.params import ThrottleParams

    plant = PlantNode(None, CODEC, PlantSim(scenarios.get("step"), ThrottleParams(), seed=1))
    tps_id = CODEC.spec(dbc.TPS).frame_id
    data = CODEC.encode(dbc.TPS, {"TPS1_Voltage": 1.0, "TPS2_Voltage": 4.0}, 3)
    frame = can.Message(arbitration_id=tps_id, is_extended_id=False, data=data)
    plant.echo.sent(tps_id, data)                 # the plant sent it once ...
    assert plant._take(frame, None) is None and plant.faults.second_sender == 0   # ... its echo
    assert plant._take(frame, None) is None and plant.faults.second_sender == 1   # once more: not its own


def test_junk_on_the_tps_id_makes_no_step_and_a_genuine_frame_with_a_wrong_crc_does():
    """An ETC_TPS frame that fails the E2E check is a step on the last good sample only if its
    MAC verifies (the MAC leaves the CRC byte out): before, any frame with a wrong CRC on the ID
    (300 junk frames a second beside a lockstep run) made the ECU step, advance its counter and
    sign an answer, and the run went to limp-home with the pedal and supply wrongly lost."""
    import random

    from bench.inprocess import secured_pair
    from ecu import calibration
    from ecu.control.registry import make
    from ecu.node.core import STATE_LIMP_HOME

    cal = calibration.load()
    core, plant_ep = secured_pair(CODEC, cal, make("pid", cal, 1e-3))
    spec, rng = CODEC.spec(dbc.TPS), random.Random(4)

    def junk() -> bytes:                               # random bytes, the CRC byte surely wrong
        data = bytearray(rng.getrandbits(8) for _ in range(spec.length))
        data[0] = spec.crc(data) ^ 0x5A
        return bytes(data)

    def counters(answers):
        return [(name, c) for name, _, c in answers]

    assert counters(core.handle(TPS_ID, plant_ep.protect(TPS_ID, tps(1)))) == [(dbc.STATUS, 1), (dbc.MOTOR_CMD, 1)]
    assert core.steps == 1
    assert core.handle(TPS_ID, junk()) == [] and core.handle(TPS_ID, junk()[:3]) == []
    assert (core.steps, core.faults.checksum, core.faults.length, core.faults.auth) == (1, 1, 1, 2)
    # the next genuine frame is the next step, its counter not pushed on by the junk
    assert counters(core.handle(TPS_ID, plant_ep.protect(TPS_ID, tps(2)))) == [(dbc.STATUS, 2), (dbc.MOTOR_CMD, 2)]
    # the sender's frame with its CRC byte flipped after the MAC (plant --fault crc): a step on
    # the last good sample, answered with the last good counter + 1, counted as a checksum fault
    bad_crc = bytearray(plant_ep.protect(TPS_ID, tps(3)))
    bad_crc[0] ^= 0xFF
    assert counters(core.handle(TPS_ID, bytes(bad_crc))) == [(dbc.STATUS, 3), (dbc.MOTOR_CMD, 3)]
    assert (core.steps, core.faults.checksum, core.faults.auth) == (3, 2, 2)
    # junk 3 in a row, as 3 unauthentic frames: the safe command once, limp-home, no step
    answers = [core.handle(TPS_ID, junk()) for _ in range(3)]
    assert answers[:2] == [[], []]
    assert answers[2] == [(dbc.MOTOR_CMD, {"MotorEnable": 0, "DutyCycle_pct": 0.0}, 3)]
    assert core.state == STATE_LIMP_HOME and core.steps == 3
    # the pedal the same: junk is unauthentic (U1108), not a bad sample (U0408); the sender's
    # frame with a wrong CRC is a bad sample
    pedal = CODEC.spec(dbc.PEDAL)
    data = bytearray(rng.getrandbits(8) for _ in range(pedal.length))
    data[0] = pedal.crc(data) ^ 0x5A
    u1108, u0408 = core.dtcs.debounce("U1108"), core.dtcs.debounce("U0408")
    assert core.handle(PEDAL_ID, bytes(data)) == []
    assert (core.faults.checksum, core.faults.auth) == (6, 6)
    assert core.dtcs.debounce("U1108") == u1108 + 1 and core.dtcs.debounce("U0408") == u0408
    bad_crc = bytearray(plant_ep.protect(PEDAL_ID, CODEC.encode(dbc.PEDAL, {"APP1_Voltage": 0.5, "APP2_Voltage": 0.25}, 0)))
    bad_crc[0] ^= 0xFF
    assert core.handle(PEDAL_ID, bytes(bad_crc)) == [] and core.faults.auth == 6
    assert core.dtcs.debounce("U0408") == u0408 + 1


def test_a_forged_supply_frame_with_a_valid_crc_and_counter_is_dropped():
    """ETC_SUPPLY is authenticated too: the ECU scales the duty by the supply and goes to
    limp-home below 6 V. Before, a frame with the public E2E CRC and the next alive counter, from
    any node without the key, was the supply in use: 5.5 V forged beside a lockstep run put the
    ECU in LimpHome (P0562) for 265 of its 5000 steps."""
    from bench.inprocess import secured_pair
    from ecu import calibration
    from ecu.control.registry import make

    cal = calibration.load()
    core, plant_ep = secured_pair(CODEC, cal, make("pid", cal, 1e-3))
    supply_id = CODEC.spec(dbc.SUPPLY).frame_id
    mon = core.monitor

    def supply(volts, counter):
        return CODEC.encode(dbc.SUPPLY, {"SupplyVoltage_V": volts}, counter)

    assert core.handle(supply_id, plant_ep.protect(supply_id, supply(12.5, 0))) == []
    assert mon.supply_V == 12.5 and core.faults.auth == 0
    p0562 = core.dtcs.debounce("P0562")
    # the forgery: a valid CRC (checked here by cantools' own E2E profile 2), the next counter
    forged = supply(5.5, 1)
    assert forged[0] == compute_profile2_crc(forged, 68)         # E2EDataID of ETC_SUPPLY (etc.dbc)
    for c in range(1, 8):
        assert core.handle(supply_id, supply(5.5, c)) == []
    assert mon.supply_V == 12.5                                   # never the supply in use
    assert core.faults.auth == 7 and core.dtcs.debounce("P0562") == p0562 <= 0
    assert core.dtcs.debounce("U1109") > 0
    # the sender's own frame of 5.5 V is a supply of 5.5 V, and its frame with a flipped CRC a
    # bad supply sample (U0409), not an unauthentic one
    assert core.handle(supply_id, plant_ep.protect(supply_id, supply(5.5, 1))) == []
    assert mon.supply_V == 5.5 and core.faults.auth == 7
    u0409 = core.dtcs.debounce("U0409")
    bad_crc = bytearray(plant_ep.protect(supply_id, supply(12.0, 2)))
    bad_crc[0] ^= 0xFF
    assert core.handle(supply_id, bytes(bad_crc)) == [] and core.faults.auth == 7
    assert core.dtcs.debounce("U0409") > max(u0409, 0)            # failed (a jump past 0)


def test_junk_on_the_command_id_is_no_answer_to_the_plant_and_the_ecus_bad_crc_is():
    """The plant's side of the rule above: before, any frame with a wrong CRC on ETC_MOTOR_CMD
    counted as the ECU's answer ({}: keep the last command), so junk made a lockstep plant
    advance its ticks without the ECU (the 'stale' commands of a run beside a junk flood)."""
    import random

    import can

    from bench.inprocess import secured_pair
    from ecu import calibration
    from ecu.control.registry import make
    from plant import scenarios
    from plant.node import PlantNode, PlantSim
    from plant.params import ThrottleParams
    from support import FakeBus, FakeClock

    cal = calibration.load()
    core, plant_ep = secured_pair(CODEC, cal, make("pid", cal, 1e-3))
    plant = PlantNode(FakeBus(FakeClock()), CODEC, PlantSim(scenarios.get("step"), ThrottleParams(), seed=1),
                      secoc=plant_ep)
    spec, rng = CODEC.spec(dbc.MOTOR_CMD), random.Random(6)

    def take(data: bytes):
        return plant._take(can.Message(arbitration_id=CMD_ID, is_extended_id=False, data=data), None)

    junk = bytearray(rng.getrandbits(8) for _ in range(spec.length))
    junk[0] = spec.crc(junk) ^ 0x5A
    assert take(bytes(junk)) is None and take(bytes(junk[:2])) is None           # no answer to a tick
    assert (plant.faults.checksum, plant.faults.length, plant.faults.auth) == (1, 1, 2)
    genuine = core.encode(dbc.MOTOR_CMD, {"MotorEnable": 1, "DutyCycle_pct": 20.0}, 1)
    bad_crc = bytes((genuine[0] ^ 0xFF,)) + genuine[1:]
    assert take(bad_crc) == {} and (plant.faults.checksum, plant.faults.auth) == (2, 2)   # the ECU's, kept
    assert take(core.encode(dbc.MOTOR_CMD, {"MotorEnable": 1, "DutyCycle_pct": 20.0}, 2))["DutyCycle_pct"] == 20.0
    junk[0] = spec.crc(junk) ^ 0x33
    assert [take(bytes(junk)) for _ in range(3)] == [None] * 3 and plant.faults.bridge_opened == 1


def test_forged_requests_cannot_push_a_receivers_own_nonce_out():
    """A keyless attacker desynchronises a stream for good with a handful of frames: a forged
    request on the ECU's sync message makes the plant start a new epoch; the ECU fails, asks
    with its own nonce, and the attacker (whose ID wins arbitration over the plant's answer, or
    who is simply quicker) puts NONCES_KEPT forged requests on the bus before the answer comes.
    Before, those pushed the ECU's own nonce out of the NONCES_KEPT it kept: the genuine answer
    was refused, the plant was an epoch ahead, and every ETC_TPS frame failed, resync after
    resync (limp-home). A receiver's own nonces are only ever used up by their answers."""
    plant, ecu, clock = synced_pair()
    sync_ecu = CODEC.db.get_message_by_name("ETC_SECOC_ECU")
    forged_nonces = iter(range(0x1000, 0x2000))

    def forged_request():                              # Kind 0, Stream TPS, a nonce, MAC 0
        return bytes(sync_ecu.encode({"SYE_Kind": 0, "SYE_Stream": 2, "SYE_Value": next(forged_nonces),
                                      "SYE_MAC": 0}))

    def on_bus(fid, data):                             # both nodes hear every frame
        out = ecu.on_sync(fid, data) + plant.on_sync(fid, data)
        for f in out:
            on_bus(*f)

    for attempt in range(5):
        clock.t += 0.25                                 # past SYNC_RETRY_S and the sender's tick
        on_bus(sync_ecu.frame_id, forged_request())    # the plant starts an epoch ...
        burst = [forged_request() for _ in range(secoc.NONCES_KEPT)]
        fail_tps(ecu)                                  # ... the ECU's frames fail, it asks:
        (fid, req), = ecu.requests(clock.t)
        answers = plant.on_sync(fid, req)              # the plant answers its own nonce, but
        for data in burst:                             # the attacker's burst comes first
            on_bus(sync_ecu.frame_id, data)
        for f in answers:
            on_bus(*f)
        assert ecu.rx[TPS_ID].R == plant.tx[TPS_ID].R, attempt
        assert ecu.verify(TPS_ID, plant.protect(TPS_ID, tps())) == secoc.OK


def test_a_late_answer_to_an_own_nonce_cannot_take_a_synchronised_receiver_back():
    """The answer to a receiver's own request that it never saw (dropped by its socket on a
    flooded bus, recorded by the attacker) stays valid for its nonce. Replayed after the
    receiver has moved on to a later epoch, it was taken ("own nonce, whatever R"): the
    receiver went back to the old epoch with M_last = -1, and the frames the sender had sent in
    that epoch, recorded too, were then accepted again: a replay. A synchronised receiver now
    takes only an epoch above its own, whoever asked; the sender's epochs only go up."""
    plant, ecu, clock = synced_pair()
    clock.t += 0.25
    fail_tps(ecu)
    (fid, req1), = ecu.requests(clock.t)
    (rfid, resp1), = plant.on_sync(fid, req1)            # the answer: lost to the ECU, recorded
    recorded = [plant.protect(TPS_ID, tps(counter=k)) for k in range(5)]   # epoch R1, failing
    for f in recorded[:secoc.RESYNC_AFTER_FAILURES]:
        assert ecu.verify(TPS_ID, f) == secoc.FAILED
    clock.t += 0.25
    (fid, req2), = ecu.requests(clock.t)
    for f in plant.on_sync(fid, req2):                   # the next answer arrives: epoch R2
        ecu.on_sync(*f)
    R2 = plant.tx[TPS_ID].R
    assert ecu.rx[TPS_ID].R == R2
    for k in range(3):
        assert ecu.verify(TPS_ID, plant.protect(TPS_ID, tps(counter=k))) == secoc.OK
    # the attacker replays the recorded answer, then the recorded frames of its epoch
    ecu.on_sync(rfid, resp1)
    assert ecu.rx[TPS_ID].R == R2
    assert [ecu.verify(TPS_ID, f) for f in recorded] == [secoc.FAILED] * len(recorded)
    assert ecu.verify(TPS_ID, plant.protect(TPS_ID, tps())) == secoc.OK


def _forged_requests(stream, count, seed, sync="ETC_SECOC_ECU"):
    """Requests a keyless attacker builds with the DBC (cantools): Kind 0, a nonce, and a MAC
    it can only guess (0, then seeded random values)."""
    import random

    m = CODEC.db.get_message_by_name(sync)
    p = "SYE_" if sync == "ETC_SECOC_ECU" else "SYP_"
    rnd = random.Random(seed)
    return [(m.frame_id, bytes(m.encode({p + "Kind": 0, p + "Stream": stream, p + "Value": rnd.getrandbits(33),
                                         p + "MAC": 0 if i == 0 else rnd.getrandbits(24)})))
            for i in range(count)]


def test_a_burst_of_forged_requests_desynchronises_nothing():
    """Found on the bus (ecu and plant processes, 25 Dec 2026): 8 forged requests for ETC_TPS on
    the ECU's sync message just after each epoch tick, ~130 frames/s, stopped the run: the plant
    answered the first two (two new epochs), the ECU noted all eight, so the six after them pushed
    both answered nonces out of its NONCES_KEPT and it refused both answers; every ETC_TPS frame
    then failed (U1107, limp-home, U0107), its own resync every 0.2 s undone by the next burst.
    Requests now carry a MAC: the forged ones are refused by both nodes, no epoch starts."""
    plant, ecu, clock = synced_pair()
    R, answered = plant.tx[TPS_ID].R, plant.stats.responses_sent
    for burst in range(5):
        clock.t += secoc.EPOCH_TICK_S                      # the sender may answer again
        answers = []
        for fid, data in _forged_requests(2, 8, burst):    # the burst, all before any answer
            ecu.on_sync(fid, data)                         # (the ECU hears its own ID: noted?)
            answers += plant.on_sync(fid, data)
        for fid, data in answers:
            ecu.on_sync(fid, data)
        assert ecu.verify(TPS_ID, plant.protect(TPS_ID, tps())) == secoc.OK, burst
        assert answers == [] and plant.tx[TPS_ID].R == R, burst
    assert plant.stats.requests_refused == ecu.stats.requests_refused == 40
    assert ecu.stats.failed == 0 and plant.stats.responses_sent == answered


def test_forged_requests_never_take_the_senders_answers_from_a_genuine_one():
    """The sender answers at most once per epoch tick and stream: before, forged requests sent at
    each tick's start took those answers, and the genuine receiver's own request, later in the
    tick, was ignored (rate limit) for as long as the attacker went on."""
    plant, ecu, clock = synced_pair()
    clock.t += secoc.EPOCH_TICK_S
    fail_tps(ecu)
    for fid, data in _forged_requests(2, 2, 9):            # first in the tick
        assert plant.on_sync(fid, data) == []
    (fid, req), = ecu.requests(None)
    (rfid, resp), = plant.on_sync(fid, req)                # answered: the tick's answer is its own
    ecu.on_sync(rfid, resp)
    assert ecu.verify(TPS_ID, plant.protect(TPS_ID, tps())) == secoc.OK


def test_a_request_carries_the_mac_laid_out_in_the_documentation():
    """Request MAC = CMAC(K, SecOCDataID of the sync message (2 bytes) || 0x00 || Stream ||
    Value (5 bytes, big-endian)), first 3 bytes, Intel in frame bytes 5..7; computed here with
    the cryptography library and cantools, not the module."""
    ecu = secoc.Endpoint(CODEC, KEY, "ECU", clock=Clock(), nonce=lambda: 0x12345678)
    sync_ecu = CODEC.db.get_message_by_name("ETC_SECOC_ECU")
    data_id = int(sync_ecu.dbc.attributes["SecOCDataID"].value)
    for fid, data in ecu.requests(None):
        d = sync_ecu.decode(data, decode_choices=False)
        assert fid == sync_ecu.frame_id and d["SYE_Kind"] == 0 and d["SYE_Value"] == 0x1_12345678   # start-up
        c = cmac.CMAC(algorithms.AES(KEY))
        c.update(data_id.to_bytes(2, "big") + bytes((0, d["SYE_Stream"])) + d["SYE_Value"].to_bytes(5, "big"))
        assert data[5:8] == c.finalize()[:3]


def test_a_replayed_request_is_answered_once_at_most():
    """A genuine request heard before (recorded and put on the bus again, at once or later) is
    neither answered nor noted: a recorded burst replayed is refused as a forged one is."""
    plant, ecu, clock = synced_pair()
    clock.t += secoc.EPOCH_TICK_S
    fail_tps(ecu)
    (fid, req), = ecu.requests(None)
    for f in plant.on_sync(fid, req):
        ecu.on_sync(*f)
    R = plant.tx[TPS_ID].R
    for _ in range(6):
        clock.t += secoc.EPOCH_TICK_S
        ecu.on_sync(fid, req)
        assert plant.on_sync(fid, req) == []
    assert plant.tx[TPS_ID].R == R and plant.stats.requests_refused == 6
    assert ecu.verify(TPS_ID, plant.protect(TPS_ID, tps())) == secoc.OK


def test_a_nodes_own_request_echoed_after_its_answer_is_not_counted_as_refused():
    """udp_multicast hands a node its own frames back, and the plant passes those on its sync
    message to its endpoint: an echo that comes after the answer (which used the nonce up) is the
    node's own request, not a replay to count."""
    plant, ecu, clock = synced_pair()
    clock.t += secoc.EPOCH_TICK_S
    plant.rx[CMD_ID].failures = secoc.RESYNC_AFTER_FAILURES
    (fid, req), = plant.requests(None)
    for f in ecu.on_sync(fid, req):
        plant.on_sync(*f)                                  # the answer first ...
    assert plant.on_sync(fid, req) == []                   # ... then the echo
    assert plant.stats.requests_refused == 0 and plant.rx[CMD_ID].R == ecu.tx[CMD_ID].R
