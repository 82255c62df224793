"""Fault injection end to end: the ECU and the plant as two OS processes over udp_multicast (a
fresh group, hop_limit 0), the faults injected by ``plant --fault``, this process the UDS tester
(udsoncan over can-isotp on the same bus) that reads the DTCs and the state out of the real
``ecu`` process. Reaction times come from the recorded log: simulated ticks in lockstep, the
ECU's own log timestamps (kernel receive time, send time) for the killed plant."""

from __future__ import annotations

import json
import os
import re
import signal
import time
from pathlib import Path

import can
import numpy as np
import pytest

import dbc
from bench.logs import read_log
from bench.nodes import Node
from dbc.bus import fresh_udp_group
from ecu.diagnostics.dtc import CDTC, TF, TFTOC, dtc_code
from ecu.diagnostics.safety import STATE_DEGRADED, STATE_LIMP_HOME, STATE_NORMAL
from plant import scenarios
from plant.faults import Fault, parse_fault
from plant.node import PlantSim
from plant.params import ThrottleParams
from uds_tester import uds_client

pytestmark = pytest.mark.slow

FAULT_AT = 0.7          # s, simulated; the step scenario sits at 50 deg from about 0.55 s
DURATION = 1.2


class Ecu:
    """An ``ecu`` process on a fresh udp_multicast group, forked by bench.nodes as the bench's
    runs start it (what ``python -m ecu`` is, without an interpreter's start-up and imports
    each), and UDS access to it."""

    def __init__(self, *args: str, group: tuple[str, int] | None = None, stderr: Path):
        self.group, self.port = group or fresh_udp_group()
        self.bus_args = ["-i", "udp_multicast", "-c", self.group, "--port", str(self.port)]
        self.node = Node("ecu", [*self.bus_args, "--set", "uds.rng_seed=11", *args], stderr)
        self.banner = self.node.first_line(120)          # printed once the bus is open
        if not self.banner.startswith("ecu: controller"):
            self.node.stop(grace_s=0)                    # (no ECU left running)
            raise AssertionError(self.node.stderr())
        self.err = ""

    @property
    def running(self) -> bool:
        return self.node.returncode is None

    @property
    def returncode(self) -> int | None:
        return self.node.returncode

    def tester(self):
        bus = can.Bus(interface="udp_multicast", channel=self.group, port=self.port, hop_limit=0)
        return _Tester(bus)

    def stop(self) -> str:
        """SIGTERM, its clean stop (SIGKILL 20 s later: not left running); its stderr."""
        self.node.stop(grace_s=20)
        self.err = self.node.stderr()
        return self.err


class _Tester:
    def __init__(self, bus):
        self.bus = bus
        self._cm = uds_client(bus)

    def __enter__(self):
        return self._cm.__enter__()

    def __exit__(self, *exc):
        try:
            return self._cm.__exit__(*exc)
        finally:
            self.bus.shutdown()


def confirmed(client) -> dict[str, int]:
    return {dtc_code(d.id): d.status.get_byte_as_int() for d in client.get_dtc_by_status_mask(CDTC).service_data.dtcs}


@pytest.fixture(scope="module")
def ecu(tmp_path_factory):
    e = Ecu("--controller", "pid", stderr=tmp_path_factory.mktemp("ecu") / "ecu.err")
    yield e
    err = e.stop()
    assert e.returncode == 0 and "Traceback" not in err, err


def run_plant(ecu: Ecu, log: Path, *faults: str, mode="lockstep", scenario="step", duration=DURATION):
    """A fresh operation cycle and an empty fault memory, then one plant run with the faults."""
    with ecu.tester() as client:
        client.ecu_reset(1)
        client.clear_dtc()
    # the plant forked by bench.nodes, as the bench's runs start it (what python -m plant is,
    # without an interpreter's start-up and imports each run)
    argv = [*ecu.bus_args, "--scenario", scenario, "--mode", mode, "--seed", "2", "--duration", str(duration),
            "--log", str(log)]
    for f in faults:
        argv += ["--fault", f]
    plant = Node("plant", argv, log.with_name(log.name + ".err"))
    code = plant.wait(180)
    if code is None:
        plant.stop(grace_s=0)
    assert code == 0, plant.stderr()
    assert ecu.running, "the ECU died"
    with ecu.tester() as client:
        # the state before the DTCs: if the plant's silence times out between the two reads
        # (the 1 s backstop, on a loaded host), a LimpHome read comes with its U0107 (state_after);
        # the other order read the DTCs before the timeout and LimpHome after it
        state = client.read_data_by_identifier_first(0x0102)[0]
        detail = client.read_data_by_identifier_first(0x0103)
        counters = client.read_data_by_identifier_first(0x0104)
        dtcs = confirmed(client)
    return read_log(log), dtcs, state, detail, counters


def status_signal(log: Path, name: str) -> dict[int, float]:
    """A signal of ETC_ECU_STATUS by tick (lockstep: a log's timestamps are its start plus the
    simulated time; an answer is stamped inside the tick it answers). By time, not by position:
    an answer the ECU sent again to a retransmitted ETC_TPS frame (a loaded host) is a second
    STATUS frame of the same tick."""
    codec = dbc.Codec(dbc.load())
    out: dict[int, float] = {}
    with can.LogReader(log) as reader:
        msgs = list(reader)
    t0 = next(m.timestamp for m in msgs if m.arbitration_id == 0x3F0)    # tick 0's ETC_PLANT_TRUTH
    for m in msgs:
        if m.arbitration_id == 0x1A0:
            out[int((m.timestamp - t0) / 1e-3 + 1e-6)] = codec.decode(m.arbitration_id, m.data)[1][name]
    return out


def first_t(run, mask) -> float:
    idx = np.nonzero(mask)[0]
    assert len(idx), "never"
    return float(run.t[idx[0]])


def state_after(state: int, expected: int, dtcs: dict) -> bool:
    """The state read over UDS once the plant has ended: the expected one, or LimpHome if the
    plant's silence has already timed out (U0107 stored; on a loaded host the read can come
    after the 1 s backstop)."""
    return state == expected or (state == STATE_LIMP_HOME and "U0107" in dtcs)


def only(dtcs: dict, *expected: str) -> None:
    """The expected DTCs are confirmed; besides them at most U0107 (the plant has ended)."""
    assert set(expected) <= set(dtcs) <= set(expected) | {"U0107"}, dtcs


def test_tps2_drift(ecu, tmp_path):
    run, dtcs, state, detail, _ = run_plant(ecu, tmp_path / "drift.blf", f"tps2-drift=5.0@{FAULT_AT}")
    only(dtcs, "P2135")
    assert dtcs["P2135"] & (TF | TFTOC)
    t = first_t(run, run.state == STATE_DEGRADED)
    assert t == pytest.approx(FAULT_AT + 0.009, abs=1e-6)      # 10 checks: 10 ms
    assert set(run.state[run.t >= t]) == {STATE_DEGRADED}
    assert run.target_deg[run.t >= t].max() <= 30.0
    assert state_after(state, STATE_DEGRADED, dtcs) and detail[0] == 0b01   # TPS1 in use
    assert np.abs(run.true_deg[run.t > t + 0.3] - 30.0).max() < 2.0


def test_tps1_stuck_at_ground(ecu, tmp_path):
    run, dtcs, state, detail, _ = run_plant(ecu, tmp_path / "stuck.blf", f"tps1-stuck=0.0@{FAULT_AT}")
    only(dtcs, "P0122")
    assert first_t(run, run.state == STATE_DEGRADED) == pytest.approx(FAULT_AT + 0.004, abs=1e-6)   # 5 samples
    assert state_after(state, STATE_DEGRADED, dtcs) and detail[0] == 0b10   # TPS2 in use


def test_both_tracks_frozen(ecu, tmp_path):
    # both frozen at their readings at 0.7 s, in range and agreeing, the valve at its 50 deg
    # target: before P0121/P0221 the ECU stayed Normal and the valve ran to the wide-open stop
    run, dtcs, state, detail, _ = run_plant(ecu, tmp_path / "frozen.blf", f"tps1-stuck@{FAULT_AT}",
                                            f"tps2-stuck@{FAULT_AT}")
    only(dtcs, "P0121", "P0221")
    t = first_t(run, run.state == STATE_LIMP_HOME)
    assert t == pytest.approx(FAULT_AT + 0.020, abs=1e-6)      # 20 repeated codes: the 20th frame after
    assert set(run.state[(run.t > 0.01) & (run.t < t)]) == {STATE_NORMAL}
    assert set(run.state[run.t >= t]) == {STATE_LIMP_HOME}
    assert np.abs(run.duty_pct[run.t >= t]).max() == 0.0
    assert abs(run.true_deg[-1] - 12.0) < 2.0                 # the spring holds theta0
    assert state == STATE_LIMP_HOME and detail[0] == 0b00     # no TPS track in use (DID 0x0103)


def test_both_pedal_tracks_frozen(ecu, tmp_path):
    # both frozen at their readings at 0.7 s, in range and agreeing: before P2121/P2126 the ECU
    # stayed Normal on the last pedal value, no DTC. Now a lost pedal: LimpHome at the 30th
    # repeated frame of the later track (60 ms; this seed's readings before 0.7 s differ from
    # the frozen ones on both tracks), both DTCs, no pedal track in use (DID 0x0103 byte 1)
    run, dtcs, state, detail, _ = run_plant(ecu, tmp_path / "pedal-frozen.blf", f"pedal-stuck@{FAULT_AT}")
    only(dtcs, "P2121", "P2126")
    cycle = dbc.cycle_ticks(dbc.PEDAL, 1e-3) * 1e-3           # 2 ms
    t = first_t(run, run.state == STATE_LIMP_HOME)
    assert t == pytest.approx(FAULT_AT + 30 * cycle, abs=1e-6)
    assert set(run.state[(run.t > 0.01) & (run.t < t)]) == {STATE_NORMAL}
    assert np.abs(run.duty_pct[run.t >= t]).max() == 0.0
    assert state == STATE_LIMP_HOME and detail[1] == 0b00


def test_pedal_frames_dropped(ecu, tmp_path):
    run, dtcs, state, _, _ = run_plant(ecu, tmp_path / "pedal.blf", f"pedal-drop@{FAULT_AT}")
    only(dtcs, "U0108")
    t = first_t(run, run.state == STATE_LIMP_HOME)
    cycle = dbc.cycle_ticks(dbc.PEDAL, 1e-3) * 1e-3          # 2 ms
    assert t == pytest.approx(FAULT_AT - cycle + 3 * cycle, abs=1e-6)   # 3 cycles after the last frame
    assert np.abs(run.duty_pct[run.t >= t]).max() == 0.0
    assert abs(run.true_deg[-1] - 12.0) < 2.0                 # the spring holds theta0
    assert state == STATE_LIMP_HOME


def test_corrupted_tps_checksums(ecu, tmp_path):
    run, dtcs, state, _, counters = run_plant(ecu, tmp_path / "crc.blf", f"crc@{FAULT_AT}")
    only(dtcs, "U0407")
    assert first_t(run, run.state == STATE_LIMP_HOME) == pytest.approx(FAULT_AT + 0.002, abs=1e-6)  # 3rd frame
    bad = round((DURATION - FAULT_AT) / 1e-3)
    assert run.bad_frames == {"checksum": bad}                 # what the log reader rejected, too
    assert counters[2] == bad                                  # the ECU's checksum counter (DID 0x0104)
    assert len(run) == round(DURATION / 1e-3)                  # the ECU answered every frame
    assert state == STATE_LIMP_HOME


def test_supply_sag_to_9_v(ecu, tmp_path):
    run, dtcs, state, _, _ = run_plant(ecu, tmp_path / "sag.blf", f"supply-sag=9.0@{FAULT_AT}")
    only(dtcs, "P0562")
    assert set(run.state[run.t > 0.01]) == {STATE_NORMAL}     # a warning: control goes on
    # P0562 after 5 supply frames below 10 V: the frames at 0.70 .. 0.74 s
    count = status_signal(tmp_path / "sag.blf", "ActiveDtcCount")
    assert min(k for k, n in count.items() if n) * 1e-3 == pytest.approx(FAULT_AT + 0.040)
    assert np.abs(run.true_deg[run.t > 0.9] - 50.0).max() < 2.0
    assert state_after(state, STATE_NORMAL, dtcs)


# -- the plant killed -----------------------------------------------------------------------

def reaction_after_kill(log: Path) -> tuple[float, tuple, tuple | None]:
    """(seconds from the last ETC_TPS frame to the first disabled motor command after it,
    that command's (CMD_Step, CMD_Counter), the last regular command's before it, None if
    none came after that ETC_TPS frame)."""
    codec = dbc.Codec(dbc.load())
    with can.LogReader(log) as reader:
        msgs = list(reader)
    last_tps = max(i for i, m in enumerate(msgs) if m.arbitration_id == 0x0B0)
    t_tps = msgs[last_tps].timestamp
    regular = None
    for m in msgs[last_tps + 1:]:
        if m.arbitration_id != 0x0A0:
            continue
        _, v = codec.decode(m.arbitration_id, m.data)
        if v["MotorEnable"] == 0 and v["DutyCycle_pct"] == 0.0:
            return m.timestamp - t_tps, (v["CMD_Step"], v["CMD_Counter"]), regular
        regular = (v["CMD_Step"], v["CMD_Counter"])
    raise AssertionError("no safe command after the last ETC_TPS frame")


def sender_was_cyclic(log: Path) -> bool:
    """Whether the last ETC_TPS intervals before the kill meet the ECU's rule for a cyclic sender
    (ecu/node/watchdog.py: over the last CYCLIC_WINDOW intervals, the mean within CYCLIC_MEAN_TOLERANCE
    and the median within CYCLIC_MEDIAN_TOLERANCE of the 1 ms cycle), from the ECU's own log."""
    from ecu.node.watchdog import CYCLIC_MEAN_TOLERANCE, CYCLIC_MEDIAN_TOLERANCE, CYCLIC_WINDOW

    with can.LogReader(log) as reader:
        t = np.array([m.timestamp for m in reader if m.arbitration_id == 0x0B0])
    d = np.diff(t[-(CYCLIC_WINDOW + 1):])
    return (len(d) == CYCLIC_WINDOW and abs(d.mean() - 1e-3) <= CYCLIC_MEAN_TOLERANCE * 1e-3
            and abs(float(np.median(d)) - 1e-3) <= CYCLIC_MEDIAN_TOLERANCE * 1e-3)


def kill_plant(ecu: Ecu, mode: str, stderr: Path) -> None:
    # SCHED_FIFO, as the ECU's: the other tests running beside this one (pytest-xdist) do not
    # delay the realtime plant's ticks, which would make the valve follow late commands; forked
    # by bench.nodes as the ECU is
    plant = Node("plant", [*ecu.bus_args, "--scenario", "test1", "--mode", mode, "--rt-priority", "20"], stderr)
    try:
        assert plant.first_line(120).startswith("plant: test1"), plant.stderr()
        time.sleep(1.0)                                        # running
        assert plant.returncode is None, plant.stderr()
        os.kill(plant.pid, signal.SIGKILL)
        assert plant.wait(10) == -signal.SIGKILL, plant.stderr()
    finally:
        plant.stop(grace_s=0)                                  # (killed whatever fails)
    time.sleep(1.3)                                            # past the 1 s backstop (see below)


#: Kills of the plant per test, at most: the reaction must be within its bound in one of them.
#: What the ECU does is checked after every kill; its timing can be off on a host that stalls
#: the ECU's process itself (this project's VM: gaps of 8-63 ms that no priority fixes, README
#: "Time modes"), which is random from one kill to the next, while a wrong deadline is late in
#: all of them.
KILLS = 3


def kill_and_check(tmp_path, mode: str, extra: list[str], attempt: int) -> tuple[float, float, str]:
    """One ECU, its plant killed: the functional checks; returns (reaction s, its bound s, what)."""
    log, nvm = tmp_path / f"ecu{attempt}.log", tmp_path / f"dtc{attempt}.json"
    ecu = Ecu("--controller", "pid", "--log", str(log), "--dtc-file", str(nvm), "--rt-priority", "20", *extra,
              stderr=tmp_path / f"ecu{attempt}.err")
    try:
        kill_plant(ecu, mode, tmp_path / f"plant{attempt}.err")
        assert ecu.running, "the ECU died"
        with ecu.tester() as client:
            assert client.read_data_by_identifier_first(0x0102) == (STATE_LIMP_HOME,)
            dtcs = confirmed(client)
    finally:
        err = ecu.stop()
    assert ecu.returncode == 0 and "Traceback" not in err, err
    # U0107, and nothing else but a P2119 after TPS timeouts before the kill: a host that stalls
    # a node (this VM) makes the ECU send its safe command at those, and a run of them can hold
    # the valve off its target for P2119's 20 steps (seen 2 in 10 runs here, with 22-84 timeouts
    # in the 1 s before the kill), which the ECU then rightly confirms
    timeouts = int(re.search(r"timeouts (\d+)", err).group(1))
    others = dtcs.keys() - {"U0107"}
    assert "U0107" in dtcs and dtcs["U0107"] & TF and (not others or (others == {"P2119"} and timeouts > 1)), \
        f"{dtcs} (log {log}); the ECU's stderr:\n{err}"
    reaction, safe, regular = reaction_after_kill(log)
    # the safe command carries the last step, and is a new frame to an E2E receiver: its alive
    # counter one after the last command's (E2E_P02Check would drop a repeated one)
    assert regular is None or safe == (regular[0], (regular[1] + 1) % 16)
    assert re.search(r"timeouts [1-9]", err)
    # the DTC memory was written on SIGTERM and comes back after a restart
    image = json.loads(nvm.read_text())
    assert image["dtcs"]["U0107"]["status"] & CDTC
    if mode == "realtime" and attempt == 0:
        again = Ecu("--controller", "pid", "--dtc-file", str(nvm), stderr=tmp_path / "again.err")
        try:
            with again.tester() as client:
                status = confirmed(client)["U0107"]
        finally:
            again.stop()
        assert status & CDTC and not status & TFTOC            # stored; a new operation cycle
    rt = "real-time priority" not in err                       # the ECU got SCHED_FIFO
    if mode == "realtime" and not sender_was_cyclic(log):
        # the default deadline ("cyclic") holds a sender to 2 ms only while its frames keep
        # their 1 ms cycle (ecu/node/core.py); on a host too loaded for the realtime plant to keep it,
        # the ECU rightly used the 1 s backstop
        return reaction, 1.0 + 0.010, f"{mode}, sender off its cycle"
    return reaction, (0.003 if rt else 0.010), f"{mode}, rt={rt}"


@pytest.mark.parametrize("mode, extra", [("realtime", []), ("lockstep", ["--set", "safety.tps_deadline=always"])])
def test_killed_plant_motor_off_within_3_ms(tmp_path, mode, extra):
    seen = []
    for attempt in range(KILLS):
        reaction, bound, what = kill_and_check(tmp_path, mode, extra, attempt)
        seen.append(f"{reaction * 1e3:.3f} ms (bound {bound * 1e3:g} ms, {what})")
        if reaction <= bound:
            break
    else:
        pytest.fail(f"the safe command came late after every one of {KILLS} kills: " + "; ".join(seen))


# -- the fault options ------------------------------------------------------------------------

def test_fault_specs_parse():
    assert parse_fault("tps2-drift=5.0@1.0") == Fault("tps2-drift", 5.0, 1.0)
    assert parse_fault("tps2-drift") == Fault("tps2-drift", 5.0, 0.0)
    assert parse_fault("tps1-stuck@0.3") == Fault("tps1-stuck", None, 0.3)
    assert parse_fault("pedal-drop@0.5:0.8") == Fault("pedal-drop", None, 0.5, 0.8)
    assert parse_fault("app1-stuck=0.9@0.3") == Fault("app1-stuck", 0.9, 0.3)
    assert parse_fault("app2-stuck") == Fault("app2-stuck", None, 0.0)
    assert parse_fault("pedal-stuck@0.3") == Fault("pedal-stuck", None, 0.3)
    assert parse_fault("crc=0.25@0.1") == Fault("crc", 0.25, 0.1)
    assert parse_fault("supply-sag") == Fault("supply-sag", 9.0, 0.0)
    for bad in ("nope", "crc=2", "crc=0", "pedal-drop=3", "tps2-drift=x", "supply-sag=50", "tps1-stuck=6", "app2-stuck=-1", "pedal-stuck=0.5",
                "crc@1:0.5", "crc@-1", "tps2-drift=nan"):
        with pytest.raises(ValueError):
            parse_fault(bad)


def test_crc_fraction_is_spread_evenly():
    sim = PlantSim(scenarios.get("step"), ThrottleParams(), faults=[parse_fault("crc=0.1@0.2")])
    corrupted = [k for k in range(1500) if sim.corrupt(k)]
    assert len(corrupted) == 130 and set(np.diff(corrupted)) == {10} and corrupted[0] >= 200



@pytest.mark.parametrize("faults, frozen", [(["app1-stuck@0.3"], (True, False)), (["app2-stuck@0.3"], (False, True)),
                                            (["pedal-stuck@0.3"], (True, True))])
def test_stuck_pedal_tracks_hold_their_reading_at_the_first_pedal_frame_from_start(faults, frozen):
    # the ETC_PEDAL frames (every 2nd tick) of a plant with the fault against a healthy one of
    # the same seed: equal before START, the frozen track at its reading of tick 300 after it
    def pedal_frames(fs):
        sim = PlantSim(scenarios.get("step"), ThrottleParams(), seed=3, faults=[parse_fault(f) for f in fs])
        return np.array([(s["APP1_Voltage"], s["APP2_Voltage"]) for k in range(700)
                         for name, s in sim.frames(k) if name == dbc.PEDAL])
    healthy, faulty = pedal_frames([]), pedal_frames(faults)
    start = 300 // dbc.cycle_ticks(dbc.PEDAL, 1e-3)          # the frame of tick 300
    np.testing.assert_array_equal(faulty[:start], healthy[:start])
    for track, is_frozen in enumerate(frozen):
        if is_frozen:
            assert np.all(faulty[start:, track] == healthy[start, track])
        else:
            np.testing.assert_array_equal(faulty[start:, track], healthy[start:, track])


@pytest.mark.parametrize("spec, needle", [("nope", "unknown fault 'nope'"), ("crc=2", "crc fraction")])
def test_bad_fault_option_is_a_one_line_error(spec, needle, monkeypatch, capsys, caplog):
    # plant's main in this process: the option is refused before the bus opens; what it logs
    # at WARNING is on its stderr as the node's logging.basicConfig prints it
    import logging

    from plant.cli import main

    monkeypatch.setattr(signal, "signal", lambda *a: None)   # keep pytest's handlers (the CLI installs its own)
    group, port = fresh_udp_group()
    capsys.readouterr()
    code = main(["-i", "udp_multicast", "-c", group, "--port", str(port), "--fault", spec])
    stderr = capsys.readouterr().err + "".join(f"plant: {r.getMessage()}\n" for r in caplog.records
                                               if r.levelno >= logging.WARNING)
    assert code == 1 and "Traceback" not in stderr
    errors = [ln for ln in stderr.splitlines() if "error" in ln]
    assert len(errors) == 1 and needle in errors[0], stderr
