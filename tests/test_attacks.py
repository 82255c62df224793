"""Attacks over the bus: the ECU and the plant as two OS processes on a fresh udp_multicast group
(hop_limit 0), forked by bench.nodes as the bench's runs have them (what ``python -m ecu`` and
``python -m plant`` are, without an interpreter's start-up and imports each), ``etc-bench
attack NAME`` as a third one, bounded in count and time. The oracle
is the plant's own recording (what the valve did: ETC_PLANT_TRUTH against the ECU's target) and
what the ECU reports over UDS (read by the attacker, and by the test's own UDS tester)."""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import can
import numpy as np
import pytest

import dbc
from bench import runner
from bench.attack import Attacker, Watch, replay_frames
from bench.logs import read_log
from bench.nodes import Node
from dbc.bus import fresh_udp_group
from ecu.diagnostics.dtc import CDTC, TF

pytestmark = pytest.mark.slow

SIM_S = 6.0            # simulated seconds of test 1 per run (lockstep)


class Bench:
    """ECU on a fresh group; then the attacker (its banner: its bus is open), then the lockstep
    plant, which records the bus, so the attack covers the plant's start and its run."""

    def __init__(self, tmp: Path):
        group, port = fresh_udp_group()
        self.tmp = tmp
        self.bus = ["-i", "udp_multicast", "-c", group, "--port", str(port)]
        self.log = tmp / "plant.blf"
        self.plant = self.attacker = None
        # the plant is a lockstep one: its ETC_TPS deadline is the backstop (ecu.node.watchdog;
        # slowed to real time by the attack's load it could pass for a cyclic sender)
        self.ecu = Node("ecu", [*self.bus, "--controller", "pid", "--set", "uds.rng_seed=5",
                                "--set", "safety.tps_deadline=backstop"], tmp / "ecu.err")
        first = self.ecu.first_line(120)
        if not first.startswith("ecu: controller"):
            self.ecu.stop(grace_s=0)                   # (the fixture's teardown never comes)
            raise AssertionError(self.ecu.stderr())

    def attack(self, *args: str, timeout: float = 120, sim_s: float = SIM_S) -> tuple[str, str]:
        """Run the attack while the plant runs ``sim_s`` simulated seconds of test 1; returns
        (attacker's stdout, plant's stderr)."""
        self.attacker = subprocess.Popen([sys.executable, "-m", "bench", "attack", *args, *self.bus],
                                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        banner = self.attacker.stderr.readline()
        assert banner.startswith("etc-bench attack:"), banner + self.attacker.stderr.read()
        self.plant = Node("plant", [*self.bus, "--scenario", "test1", "--mode", "lockstep", "--duration", str(sim_s),
                                    "--seed", "4", "--log", str(self.log)], self.tmp / "plant.err")
        code = self.plant.wait(timeout)
        plant_err = self.plant.stderr()
        out, err = self.attacker.communicate(timeout=timeout)
        assert self.attacker.returncode == 0 and "Traceback" not in err, err
        assert code == 0, plant_err
        return out, plant_err

    def finish(self) -> str:
        code = self.ecu.stop(grace_s=20)
        ecu_err = self.ecu.stderr()
        assert code == 0 and "Traceback" not in ecu_err, ecu_err
        return ecu_err

    def kill(self):
        if self.attacker is not None and self.attacker.poll() is None:
            self.attacker.kill()
            self.attacker.communicate()
        for node in (self.plant, self.ecu):
            if node is not None and node.returncode is None:
                node.stop(grace_s=0)


@pytest.fixture
def bench(tmp_path):
    b = Bench(tmp_path)
    yield b
    b.kill()


def counters(out: str) -> dict[str, int]:
    line = next(ln for ln in out.splitlines() if ln.startswith("ECU security counters"))
    return {k.strip(): int(v) for k, v in re.findall(r"([a-zA-Z ]+?) (\d+)(?:,|$)", line.split(": ", 1)[1])}


def e2e_invalid(out: str) -> dict[str, int]:
    """The report's DID 0x0107 line: per stream, its frames judged INVALID (data not used)."""
    line = next(ln for ln in out.splitlines() if ln.startswith("ECU E2E supervision (DID 0x0107)"))
    counts = line.split("frames judged INVALID (data not used) ", 1)[1].split("; ", 1)[0]
    return {k: int(v) for k, v in re.findall(r"(ETC_\w+) (\d+)", counts)}


def dtcs(out: str) -> dict[str, int]:
    line = next(ln for ln in out.splitlines() if ln.startswith("ECU DTCs"))
    return {c: int(s, 16) for c, s in re.findall(r"([PU]\d{4}) 0x([0-9A-F]{2})", line)}


def valve_followed_the_ecu(log: Path, ticks: int = round(SIM_S * 1000)):
    """Every tick answered, and the true angle within the ECU's commands: tracking the target
    (test 1 plateaus 10-70 deg) within 3 deg, never beyond the highest target + 2 deg."""
    run = read_log(log)
    assert len(run) == ticks, f"{len(run)} of {ticks} control steps recorded"
    moving = run.t > 0.1
    err = np.abs(run.true_deg - run.target_deg)[moving]
    assert err.max() < 3.0, f"max tracking error {err.max():.2f} deg"
    assert run.true_deg.max() < run.target_deg.max() + 2.0
    return run


def plant_faults(plant_err: str) -> dict[str, int]:
    last = plant_err.strip().splitlines()[-1]
    return {k: int(v) for k, v in re.findall(r"(auth|bridge opened|second sender) (\d+)", last)}


def test_spoofed_commands_are_never_applied(bench):
    # at most 2000 frames, one per ETC_TPS frame seen; the window is long because on a loaded host
    # the plant's start (its imports) can take seconds of it
    out, plant_err = bench.attack("spoof", "--count", "2000", "--duration", "12")
    bench.finish()
    m = re.search(r"attack: (\d+) spoofed ETC_MOTOR_CMD frames .*, (\d+) spoofed ETC_SUPPLY frames", out)
    n, n_supply = int(m.group(1)), int(m.group(2))
    assert n > 500 and n_supply == -(-n // 10), out
    valve_followed_the_ecu(bench.log)
    assert plant_faults(plant_err)["auth"] == n               # every spoofed command dropped by the plant
    assert plant_faults(plant_err)["second sender"] == n_supply   # the supply forged on its own ID
    assert "0 of them at full duty" in out
    # the forged 5.5 V supply (the ECU's limp-home is below 6 V) was never the supply in use:
    # unauthentic (U1109), no low-voltage DTC; before ETC_SUPPLY had a MAC it put the ECU in
    # LimpHome (P0562) and the valve left the target
    assert "ECU state: Normal" in out.splitlines(), out
    d = dtcs(out)
    assert d["U1109"] & TF and "P0562" not in d, out
    c = counters(out)
    assert c["second sender"] >= n                            # the ECU saw a second sender on 0x0A0
    # the forged supply frames between the genuine ones never reached its E2E state machine
    # (SecOC drops them first; without SecOC: the in-process test at the end of this file)
    assert e2e_invalid(out) == {dbc.TPS: 0, dbc.PEDAL: 0, dbc.SUPPLY: 0}, out
    # confirmed, not failing now: the count can run out before the plant's run does, and ten
    # clean IDS windows after the last spoofed frame the test passes again (testFailed clears)
    assert dtcs(out)["U1410"] & CDTC


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    out = tmp_path_factory.mktemp("rec")
    return runner.run(runner.RunSpec(controller="pid", scenario="test1", duration_s=2.0, seed=9), out).log


def test_replayed_run_is_never_applied(bench, recording):
    out, plant_err = bench.attack("replay", "--log", str(recording), "--count", "20000", "--duration", "6")
    bench.finish()
    valve_followed_the_ecu(bench.log)
    c = counters(out)
    # what overlapped the plant's run (the attack starts before it, at the recording's pace)
    assert plant_faults(plant_err)["auth"] > 100              # the replayed commands: dropped
    assert plant_faults(plant_err)["second sender"] > 100     # the replayed sensor frames, on its IDs
    assert c["SecOC failed"] > 100                            # the replayed sensor frames: dropped
    assert c["second sender"] > 100 and c["rate anomalies"] >= 1
    d = dtcs(out)
    assert d["U1410"] & TF and {"U1107", "U1108", "U1411"} <= set(d)
    # the replayed sync requests in the ECU's name make the plant start new epochs, which the
    # ECU follows: its pedal stream never desynchronises into a pedal timeout (limp-home)
    assert "U0108" not in d


#: The plant's run under the attacks that end within 4 s of their start (flood 1.5 s, fuzz 2 s,
#: bruteforce 4 s; the plant starts after the attacker): every one of their frames still falls
#: within it, and it still holds all of test 1's first trapezium (the rise at 1.0 s, the
#: plateau, the fall that ends at 4.8 s) for the valve to follow after the attack, as SIM_S's
#: run does (whose last 1.2 s more are at 10 deg, as its first second is).
SHORT_SIM_S = 5.0


def test_flood_of_id_0_keeps_the_loop_and_it_recovers(bench):
    out, plant_err = bench.attack("flood", "--count", "30000", "--duration", "1.5", sim_s=SHORT_SIM_S)
    ecu_err = bench.finish()
    run = valve_followed_the_ecu(bench.log, round(SHORT_SIM_S * 1000))   # every tick answered, during the flood too
    c = counters(out)
    sent = int(re.search(r"attack: (\d+) frames on ID 0x000", out).group(1))
    # the ECU counts the flood frames it reads; on a loaded host the kernel drops udp_multicast
    # datagrams before it can (a full receive buffer, as a CAN controller's overrun): a share of
    # them, never none
    assert c["flood frames"] >= 0.2 * sent and c["floods"] >= 1
    # confirmed, not failing now: the 30000 frames can be out well before the DTCs are read, and
    # ten clean IDS windows later the test passes again (testFailed clears; seen once: 0x2E)
    assert dtcs(out)["U1412"] & CDTC
    assert "state Normal" in ecu_err or "state Degraded" in ecu_err or run.state[-1] == 1


def test_fuzzing_crashes_nothing_and_is_counted(bench):
    out, plant_err = bench.attack("fuzz", "--count", "4000", "--duration", "2", "--seed", "11", sim_s=SHORT_SIM_S)
    ecu_err = bench.finish()
    valve_followed_the_ecu(bench.log, round(SHORT_SIM_S * 1000))
    m = re.search(r"unknown id (\d+)", ecu_err)
    assert m and int(m.group(1)) > 100, ecu_err               # random IDs the DBC does not know: counted
    c = counters(out)
    assert c["flood frames"] > 0                              # random IDs below 0x0A0


def test_garbled_frames_on_the_nodes_ids_make_no_step_and_no_answer(bench):
    # junk with a wrong CRC on the sensor and command IDs, from a sender without the key: before,
    # each one on ETC_TPS was a control step (with an answer, the counter pushed on) and each one
    # on ETC_MOTOR_CMD the lockstep plant's answer to its tick
    out, plant_err = bench.attack("garble", "--count", "1200", "--duration", "6", "--seed", "2")
    ecu_err = bench.finish()
    valve_followed_the_ecu(bench.log)
    sent = int(re.search(r"attack: (\d+) garbled frames", out).group(1))
    assert sent > 600, out
    steps = re.search(r"ecu: (\d+) control steps; faults: crc (\d+)", ecu_err)
    assert int(steps.group(1)) == round(SIM_S * 1000), ecu_err            # one step per tick, no more
    assert int(steps.group(2)) > 0.3 * 0.75 * sent, ecu_err               # the sensor IDs' junk: counted
    assert plant_faults(plant_err)["auth"] > 0                            # the command ID's: unauthentic
    assert counters(out)["SecOC failed"] > 0


def test_forged_sync_requests_neither_desynchronise_nor_stop_the_run(bench):
    """Bursts of 8 forged sync requests after each epoch tick, on both sync messages for every
    stream in turn. Before requests had a MAC (25 Dec 2026) such a burst made the sender start
    two epochs and pushed both answered nonces out of the receiver's memory: the ECU refused the
    answers, every ETC_TPS (or, on the plant's side, ETC_MOTOR_CMD) frame failed, and the lockstep
    run stopped within 0.2 simulated seconds (U1107, U0107, LimpHome; the plant's "the ECU stopped
    answering"). Now every forged request is refused by both nodes and nothing else happens."""
    # the attack (about 3 s: 200 bursts, one per 1/64 s) must end while the plant still runs: the
    # state it reads at its end is then the run's, not that of an ECU whose plant has stopped for
    # longer than the ETC_TPS backstop (1 s: U0107, LimpHome), as 3000 requests (5.9 s) were
    # beside a 6 s lockstep run at 3x real time
    out, plant_err = bench.attack("sync", "--count", "1600", "--duration", "6", "--seed", "3", sim_s=2 * SIM_S)
    ecu_err = bench.finish()
    valve_followed_the_ecu(bench.log, round(2 * SIM_S * 1000))                     # every tick answered, the valve on target
    sent = int(re.search(r"attack: (\d+) forged sync requests", out).group(1))
    assert sent >= 400, out
    assert "ECU state: Normal" in out and "SecOC failed 0," in out, out
    assert counters(out)["sync refused"] > 0
    assert plant_faults(plant_err)["auth"] == 0 and "failed 0," in ecu_err.split("ecu: SecOC: ")[1], ecu_err


def test_security_access_brute_force_is_throttled(bench):
    out, _ = bench.attack("bruteforce", "--duration", "4", sim_s=SHORT_SIM_S)
    bench.finish()
    m = re.search(r"attack: (\d+) sendKey attempts: never unlocked; negative responses: (.*) in", out)
    assert m, out
    assert int(m.group(1)) == 3                               # 3 wrong keys, then the 10 s delay
    assert "0x36 x1" in m.group(2) and "0x37 x" in m.group(2)
    valve_followed_the_ecu(bench.log, round(SHORT_SIM_S * 1000))


@pytest.fixture
def attack_alone(monkeypatch, capsys):
    """``attack_alone(BUS, NAME, *ARGS)``: ``etc-bench attack NAME ARGS BUS`` in this process (its
    command line's main(), without an interpreter's start-up and imports), as a CompletedProcess:
    its exit code and what it printed. An exception it did not turn into its one-line error
    fails the test where the process would have printed a traceback."""
    from bench.cli import main

    monkeypatch.setattr(signal, "signal", lambda *a: None)   # keep pytest's handlers (the CLI installs its own)

    def call(bus: list[str], *args: str) -> subprocess.CompletedProcess:
        capsys.readouterr()
        code = main(["attack", *args, *bus])
        out = capsys.readouterr()
        return subprocess.CompletedProcess(["etc-bench", "attack", *args, *bus], code, out.out, out.err)
    return call


def test_an_attack_on_a_bus_where_no_node_answers_is_an_error(attack_alone):
    # a wrong channel: the attacker hears only its own frames (udp_multicast hands them back, a
    # flood's 400 all alike) and no UDS answer; before, it printed a report of nothing and exit 0
    group, port = fresh_udp_group()
    bus = ["-i", "udp_multicast", "-c", group, "--port", str(port)]
    # (no answer is waited for 0.2 s, not the default 1 s: nothing answers here)
    for args in (("flood", "--count", "400", "--duration", "1", "--uds-timeout", "0.2"),
                 ("spoof", "--duration", "0.5", "--no-uds")):
        p = attack_alone(bus, *args)
        assert p.returncode == 1, p.stdout + p.stderr
        assert p.stdout == "" and "Traceback" not in p.stderr
        uds = "" if "--no-uds" in args else " and no UDS answer"
        assert re.fullmatch(rf"etc-bench: error: no other node on udp_multicast {group} port {port} hop_limit 0: "
                            rf"nothing heard in \d+\.\d s of {args[0]}{uds} \(is the target on this bus\?\)",
                            p.stderr.splitlines()[-1]), p.stderr


def test_the_attackers_own_uds_client_is_not_another_node(attack_alone):
    # fuzz seed 2's 522nd frame is an ISO-TP first frame on the UDS response ID 0x7E8: the
    # attacker's own UDS client answered it with a flow control frame on 0x7E0, which the attack
    # took for another node's, and printed a report of nothing with exit 0
    group, port = fresh_udp_group()
    bus = ["-i", "udp_multicast", "-c", group, "--port", str(port)]
    p = attack_alone(bus, "fuzz", "--seed", "2", "--count", "600", "--duration", "5", "--uds-timeout", "0.2")
    assert p.returncode == 1 and p.stdout == "", p.stdout + p.stderr
    assert "etc-bench: error: no other node on udp_multicast" in p.stderr.splitlines()[-1], p.stderr


def test_the_attackers_uds_client_prints_nothing_of_the_junk_it_receives():
    # fuzz seed 1's 406th frame is on the UDS response ID with an ISO-TP frame type 15: can-isotp's
    # warning about it ("Received invalid CAN frame. ...") was a bare line on the attack's stderr
    group, port = fresh_udp_group()
    p = subprocess.run([sys.executable, "-m", "bench", "attack", "fuzz", "--seed", "1", "--count", "450",
                        "--duration", "5", "--uds-timeout", "0.2", "-i", "udp_multicast", "-c", group,
                        "--port", str(port)],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 1, p.stdout + p.stderr
    assert all(line.startswith("etc-bench") for line in p.stderr.splitlines()), p.stderr


def test_an_ecu_that_only_answers_uds_is_a_target(tmp_path, attack_alone):
    # the ECU alone (no plant: it sends nothing by itself in lockstep) answers the UDS report
    group, port = fresh_udp_group()
    bus = ["-i", "udp_multicast", "-c", group, "--port", str(port)]
    ecu = Node("ecu", [*bus, "--controller", "pid"], tmp_path / "ecu.err")
    try:
        assert ecu.first_line(120).startswith("ecu: controller"), ecu.stderr()
        p = attack_alone(bus, "fuzz", "--count", "50", "--duration", "0.5", "--seed", "3")
        assert p.returncode == 0, p.stderr
        assert "ECU state: Init" in p.stdout.splitlines() and "no answer" not in p.stdout, p.stdout
    finally:
        ecu.stop(grace_s=20)


class _SilentUds:
    """A UDS client on a bus where nothing answers (bench.attack.Uds's request), counting its
    requests and the time it would have waited."""

    def __init__(self, timeout_s: float = 1.0):
        self.timeout_s, self.asked = timeout_s, []

    def request(self, payload: bytes) -> None:
        self.asked.append(payload)
        return None


def test_with_no_other_node_heard_one_unanswered_uds_request_is_enough():
    # the report's UDS reads each waited out their 1 s time-out on a bus with no target, 3 s
    # (three reads then) before the "no other node" error; the first one's silence is enough
    # when nothing else was heard. A target that was heard is asked all four (an answer lost on
    # a loaded bus)
    from bench.attack import target_report

    for heard, asked in ((False, 1), (True, 4)):
        uds = _SilentUds()
        lines, answered = target_report(uds, heard=heard)
        assert not answered and len(uds.asked) == asked
        assert lines == ["ECU state: no answer (no answer)", "ECU security counters: no answer (no answer)",
                         "ECU E2E supervision: no answer (no answer)", "ECU DTCs: no answer (no answer)"]


def test_the_uds_time_out_is_an_option_the_client_uses(monkeypatch):
    import bench.attack as attack

    monkeypatch.setattr(attack, "open_bus", lambda config: can.Bus(interface="virtual", channel="uds-timeout"))
    uds = attack.Uds({}, 0.05)                                  # (alone on its virtual channel)
    try:
        start = time.monotonic()
        assert uds.request(bytes((0x22, 0x01, 0x02))) is None
        assert 0.05 <= time.monotonic() - start < 0.5            # its own time-out, not the default 1 s
    finally:
        uds.close()
    assert attack.Uds({}).timeout_s == attack.UDS_TIMEOUT_S == 1.0


def test_garble_spreads_its_count_over_the_duration_and_ends_with_it():
    # --count 2 --duration 0.4: the frames were 2 periods apart (0 s, 0.4 s) and the attack
    # waited one more period after the last, 0.6 s for a 0.4 s bound ("2999 garbled frames in
    # 12.00 s" for --count 3000 --duration 12); now 0 s and 0.2 s, and it ends at 0.4 s
    channel = f"garble-{id(object())}"
    with can.Bus(interface="virtual", channel=channel) as bus, \
            can.Bus(interface="virtual", channel=channel) as target:
        attacker = Attacker(bus, dbc.Codec(dbc.load()), 2, 0.4, 0)
        t0 = time.monotonic()
        attacker.garble()
        wall = time.monotonic() - t0
        frames = [target.recv(0.1) for _ in range(2)]
        assert attacker.sent == 2 and None not in frames and target.recv(0.0) is None
        assert 0.38 < wall < 0.5, wall
        gap = frames[1].timestamp - frames[0].timestamp
        assert 0.18 < gap < 0.3, gap


def test_the_watch_times_etc_tps_frames_by_their_arrival_not_by_when_it_reads_them():
    # bruteforce reads the bus only between its UDS requests: a queue of frames 1 ms apart, read
    # at once, was reported as "period median 0.044 ms, max 0.1 ms"
    codec, watch = dbc.Codec(dbc.load()), Watch()
    for k in range(20):
        data = codec.encode(dbc.TPS, {"TPS1_Voltage": 0.8, "TPS2_Voltage": 4.2}, k)
        watch.see(codec, can.Message(arbitration_id=codec.spec(dbc.TPS).frame_id, data=data,
                                     is_extended_id=False, timestamp=1000.0 + k * 1e-3), Counter())
    assert len(watch.tps_periods) == 19
    assert all(abs(p - 1e-3) < 1e-6 for p in watch.tps_periods), watch.tps_periods


def test_replay_sends_a_recorded_29_bit_frame_as_a_29_bit_frame(tmp_path):
    # every replayed frame went out with an 11-bit ID: a recorded 0x18DAF110 became an 11-bit
    # frame numbered beyond 0x7FF
    log = tmp_path / "rec.asc"
    with can.Logger(str(log)) as w:
        w.on_message_received(can.Message(arbitration_id=0x18DAF110, data=b"\x02\x3e\x00", timestamp=1.0))
        w.on_message_received(can.Message(arbitration_id=0x0B0, is_extended_id=False, data=bytes(8), timestamp=1.001))
    channel = f"replay-{id(object())}"
    with can.Bus(interface="virtual", channel=channel) as bus, \
            can.Bus(interface="virtual", channel=channel) as target:
        attacker = Attacker(bus, dbc.Codec(dbc.load()), 2, 1.0, 0)
        attacker.replay(replay_frames(log, None), log)
        got = [target.recv(0.1) for _ in range(2)]
    assert [(m.arbitration_id, m.is_extended_id) for m in got] == [(0x18DAF110, True), (0x0B0, False)]


def test_the_report_says_when_the_bus_has_no_true_angle():
    # against a real throttle body (no ETC_PLANT_TRUTH on the bus) it printed "valve: max |true
    # angle - ECU target| 0.00 deg, max true angle -inf deg"
    codec, watch = dbc.Codec(dbc.load()), Watch()
    cmd = codec.spec(dbc.MOTOR_CMD).frame_id
    for k in range(3):
        data = codec.encode(dbc.MOTOR_CMD, {"MotorEnable": 1, "DutyCycle_pct": 10.0, "CMD_Step": k}, k)
        watch.see(codec, can.Message(arbitration_id=cmd, data=data, is_extended_id=False), Counter())
    assert watch.report() == [f"bus: 3 genuine {dbc.MOTOR_CMD} frames seen, 0 of them at full duty; "
                              f"valve: no {dbc.TRUTH} seen (no true angle)"]


def test_the_e2e_line_decodes_did_0107_as_its_table_lays_it_out():
    # ecu/diagnostics/dids.py: 3 x uint8 the E2E state machines' states (ETC_TPS, ETC_PEDAL,
    # ETC_SUPPLY), then 3 x uint16 their frames judged INVALID; the attack did not read it
    from bench.attack import e2e_report

    did = b"\x62\x01\x07" + bytes((0, 4, 3)) + (202).to_bytes(2, "big") + (65535).to_bytes(2, "big") + bytes(2)
    assert e2e_report(did) == ("ECU E2E supervision (DID 0x0107): frames judged INVALID (data not used) "
                               "ETC_TPS 202, ETC_PEDAL 65535, ETC_SUPPLY 0; "
                               "state now ETC_TPS VALID, ETC_PEDAL INVALID, ETC_SUPPLY INIT")
    assert e2e_report(b"\x7f\x22\x31") == "ECU E2E supervision: no answer (0x31)"     # an ECU without the DID
    assert e2e_report(did[:-1]) == "ECU E2E supervision: no answer (positive)"      # not the DID's 9 bytes
    assert e2e_report(None) == "ECU E2E supervision: no answer (no answer)"


# -- the attack in this process, against an ECU core with and without SecOC -------------------
# The `ecu` command always runs with SecOC (the bus tests above); an ECU without it is an
# EcuCore(secoc=None), as test_safety's E2E cases have it. Here etc-bench attack's own command
# line runs against one, on a bus that is the lockstep loop of bench.inprocess.

class LockstepBus(can.BusABC):
    """The attacker's bus in this process: a read of the empty bus runs one lockstep tick of the
    plant and the ECU (bench.inprocess.lockstep), whose frames (the plant's sensor frames, the
    ECU's answers) the attacker then reads in order; what it sends reaches the ECU's core at
    once, between two ticks. The lockstep loop talks to it as to the core."""

    def __init__(self, core, codec, sim, plant_ep=None):
        from bench.inprocess import lockstep

        super().__init__(channel="lockstep")
        self.core, self.codec, self.queue, self.now = core, codec, [], 0.0
        self.ticks = lockstep(self, sim, codec, plant_ep)

    def _frame(self, frame_id: int, data: bytes) -> can.Message:
        return can.Message(arbitration_id=frame_id, data=data, is_extended_id=False, timestamp=self.now)

    def handle(self, frame_id, data):                       # a frame of the plant's
        self.queue.append(self._frame(frame_id, data))
        return self.core.handle(frame_id, data)

    def encode(self, name, signals, counter):               # the ECU's answer
        data = self.core.encode(name, signals, counter)
        self.queue.append(self._frame(self.codec.spec(name).frame_id, data))
        return data

    def _recv_internal(self, timeout):
        if not self.queue:
            if next(self.ticks, None) is None:               # the plant's run is over
                return None, False
            self.now += 1e-3
        return (self.queue.pop(0) if self.queue else None), False

    def send(self, msg, timeout=None):
        self.core.handle(msg.arbitration_id, bytes(msg.data))


class CoreUds:
    """bench.attack.Uds answered by the core itself (EcuCore.diag_request)."""

    def __init__(self, core):
        from ecu.diagnostics.uds import UdsIds

        self.core, self.ids, self.asked = core, UdsIds.from_calibration(core.cal.get("uds", {})), []

    def request(self, payload: bytes) -> bytes | None:
        self.asked.append(payload)
        return self.core.diag_request(payload, 0.0)

    def close(self) -> None:
        pass


@pytest.mark.parametrize("secured", [False, True], ids=["no-secoc", "secoc"])
def test_an_interleaving_sender_shows_in_the_e2e_report_unless_secoc_drops_it(secured, attack_alone, monkeypatch):
    """spoof puts an ETC_SUPPLY with a valid CRC and an alive counter of its own after every 10th
    ETC_TPS frame: between the genuine ones, 10 ms apart, so the supply stream's counters come
    out of sequence every other frame. Without SecOC its E2E state machine goes INVALID and the
    ECU leaves the supply data unused from then on (U0409): DID 0x0107 counts the frames, and
    the report says so for ETC_SUPPLY alone. With SecOC the forged frames are dropped before
    the E2E check (SecOC failed, U1109): every stream 0."""
    import dataclasses

    import bench.commands.attack as command
    from bench import attack
    from bench.inprocess import secured_pair
    from ecu import calibration
    from ecu.control.registry import make
    from ecu.node import EcuCore
    from plant import scenarios
    from plant.node import PlantSim
    from plant.params import ThrottleParams

    codec, cal = dbc.Codec(dbc.load()), calibration.load()
    controller = make("pid", cal, 1e-3)
    core, plant_ep = secured_pair(codec, cal, controller) if secured else (EcuCore(codec, cal, controller), None)
    sim = PlantSim(dataclasses.replace(scenarios.get("step"), duration_s=0.4), ThrottleParams(), seed=1, dt=1e-3)
    bus = LockstepBus(core, codec, sim, plant_ep)
    uds = CoreUds(core)
    monkeypatch.setattr(command, "open_bus", lambda config: bus)
    monkeypatch.setattr(attack, "Uds", lambda config, timeout_s: uds)
    try:
        p = attack_alone(["-i", "virtual", "-c", "lockstep"], "spoof", "--count", "300", "--duration", "10")
    finally:
        bus.shutdown()
    assert p.returncode == 0 and "Traceback" not in p.stderr, p.stdout + p.stderr
    assert "300 spoofed ETC_MOTOR_CMD frames" in p.stdout and "30 spoofed ETC_SUPPLY frames" in p.stdout, p.stdout
    assert bytes((0x22, 0x01, 0x07)) in uds.asked
    invalid = e2e_invalid(p.stdout)
    f = core.faults
    assert invalid == {dbc.TPS: f.e2e_invalid_tps, dbc.PEDAL: f.e2e_invalid_pedal, dbc.SUPPLY: f.e2e_invalid_supply}
    if secured:
        assert invalid == {dbc.TPS: 0, dbc.PEDAL: 0, dbc.SUPPLY: 0}, p.stdout
        assert counters(p.stdout)["SecOC failed"] == 30 and "U1109" in dtcs(p.stdout)
    else:
        assert invalid[dbc.SUPPLY] > 0 and invalid[dbc.TPS] == invalid[dbc.PEDAL] == 0, p.stdout
        assert counters(p.stdout)["SecOC failed"] == 0 and "U0409" in dtcs(p.stdout)
