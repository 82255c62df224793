"""The nodes on real SocketCAN (vcan0) next to can-utils: candump, canplayer, cansend.

Skipped where there is no vcan0 or no can-utils (this machine, CI's host). They run inside the VM:

    scripts/vcan-vm.sh -- python -m pytest tests/test_vcan.py -q -p no:cacheprovider

With ETC_REQUIRE_VCAN=1 in the environment a missing prerequisite fails instead of skipping, so
a VM run that silently tested nothing cannot pass. Python is about ten times slower in the VM
(software emulation), so the scenarios are short and every wait is a generous timeout on a
condition (a line on stderr, candump's socket registered, a frame count in the capture), not a
fixed sleep (the one exception: where /proc/net/can cannot show candump's socket).
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import can
import pytest

import dbc
from dbc import secoc
from dbc.codec import Codec, FrameError
from dbc.transfer import tps_voltages

CHANNEL = "vcan0"
TOOLS = ("candump", "cansend", "canplayer")
START_TIMEOUT_S = 180        # a node's start (imports) in the VM: 10-60 s; generous
RUN_TIMEOUT_S = 600
DURATION_S = 1.0             # the lockstep run: 1000 control steps, the step at 0.5 s
TICKS = 1000
PEDAL_EVERY = dbc.cycle_ticks(dbc.PEDAL, 1e-3)      # ticks per ETC_PEDAL frame (2)
SUPPLY_EVERY = dbc.cycle_ticks(dbc.SUPPLY, 1e-3)    # ticks per ETC_SUPPLY frame (10)
PLANT_IDS = {0x0B0, 0x0C0, 0x0D0, 0x3F0}          # ETC_TPS, ETC_PEDAL, ETC_SUPPLY, ETC_PLANT_TRUTH
REPLAY_FRAME_GAP_S = 0.001   # canplayer plays one frame per ms
CANDUMP_RCVBUF = 4 << 20     # candump -r: room for seconds of frames should the VM stall it


def _prerequisite_missing() -> str | None:
    net = Path("/sys/class/net") / CHANNEL
    if not net.exists():
        return f"no {CHANNEL} here (sudo scripts/vcan-up.sh, or run inside scripts/vcan-vm.sh)"
    if not int((net / "flags").read_text(), 16) & 0x1:
        return f"{CHANNEL} is down (sudo scripts/vcan-up.sh)"
    missing = [t for t in TOOLS if shutil.which(t) is None]
    if missing:
        return f"{', '.join(missing)} not on PATH (apt-get install can-utils)"
    return None


MISSING = _prerequisite_missing()
REQUIRED = os.environ.get("ETC_REQUIRE_VCAN") == "1"

pytestmark = [pytest.mark.vcan, pytest.mark.slow,
              pytest.mark.skipif(MISSING is not None and not REQUIRED, reason=MISSING or "")]


@pytest.fixture(scope="module", autouse=True)
def _vcan_required():
    if MISSING is not None:
        pytest.fail(f"ETC_REQUIRE_VCAN=1 but {MISSING}")


BUS = ["-i", "socketcan", "-c", CHANNEL]
ENV = dict(os.environ, PYTHONUNBUFFERED="1")


# -- processes ------------------------------------------------------------------------------
class Proc:
    """A child process with its stderr in a file (no pipe to fill up), stopped with SIGINT."""

    def __init__(self, cmd: list[str], workdir: Path, name: str, stdout: Path | None = None):
        self.name, self.cmd = name, cmd
        self.err_path = workdir / f"{name}.stderr"
        with open(self.err_path, "w") as err, open(stdout or os.devnull, "w") as out:
            self.proc = subprocess.Popen(cmd, stdout=out, stderr=err, stdin=subprocess.DEVNULL, env=ENV)

    @property
    def stderr(self) -> str:
        return self.err_path.read_text(errors="replace")

    def wait_for(self, text: str, timeout_s: float = START_TIMEOUT_S) -> None:
        deadline = time.monotonic() + timeout_s
        while text not in self.stderr:
            if self.proc.poll() is not None:
                pytest.fail(f"{self.name} exited ({self.proc.returncode}) before printing {text!r}:\n{self.stderr}")
            if time.monotonic() > deadline:
                pytest.fail(f"{self.name} did not print {text!r} within {timeout_s:g} s:\n{self.stderr}")
            time.sleep(0.1)

    def stop(self, timeout_s: float = 120) -> int:
        """SIGINT (what Ctrl-C sends), then wait; returns the exit code."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
        try:
            return self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.kill()
            pytest.fail(f"{self.name} did not exit within {timeout_s:g} s of SIGINT:\n{self.stderr}")

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(30)


class Procs(list):
    def start(self, *args, **kwargs) -> Proc:
        p = Proc(*args, **kwargs)
        self.append(p)
        return p

    def kill_all(self) -> None:
        for p in self:
            p.kill()


@pytest.fixture
def procs():
    started = Procs()
    yield started
    started.kill_all()


def raw_receivers(channel: str = CHANNEL) -> int | None:
    """Raw CAN sockets receiving every frame of ``channel`` (None if procfs does not say)."""
    try:
        text = Path("/proc/net/can/rcvlist_all").read_text()
    except OSError:
        return None
    return sum(1 for line in text.splitlines() if line.split()[:1] == [channel])


def start_candump(procs: Procs, workdir: Path, name: str) -> tuple[Proc, Path]:
    """``candump -L vcan0 > NAME.log``, returned once its socket is bound."""
    capture = workdir / f"{name}.log"
    before = raw_receivers()
    dump = procs.start(["candump", "-L", "-r", str(CANDUMP_RCVBUF), CHANNEL], workdir, name, stdout=capture)
    deadline = time.monotonic() + START_TIMEOUT_S
    if before is None:
        time.sleep(2.0)          # no procfs view of the receivers: give the C program a moment
    else:
        while raw_receivers() <= before:
            if dump.proc.poll() is not None:
                pytest.fail(f"candump exited ({dump.proc.returncode}): {dump.stderr}")
            if time.monotonic() > deadline:
                pytest.fail("candump did not open its socket")
            time.sleep(0.05)
    return dump, capture


def start_ecu(procs: Procs, workdir: Path, name: str = "ecu") -> Proc:
    # the VM emulates the CPU about 10x slower than the ECU is meant for: a step's CPU time can
    # pass the 1 ms control period there, which the level 3 program-flow check (P0606) would
    # rightly call an overrun; the budget is widened for this host only
    ecu = procs.start([sys.executable, "-m", "ecu", *BUS, "--controller", "pid",
                       "--set", "monitoring.step_budget_fraction=20"], workdir, name)
    ecu.wait_for(f"ecu: controller pid on socketcan {CHANNEL}")      # printed once the bus is open
    return ecu


def capture_lines(path: Path) -> list[tuple[float, int, str]]:
    """(timestamp, ID, 'ID#DATA') of every frame of a ``candump -L`` file."""
    out = []
    for line in path.read_text().splitlines():
        if not line.startswith("("):
            continue
        stamp, _iface, frame = line.split()[:3]
        out.append((float(stamp.strip("()")), int(frame.split("#")[0], 16), frame))
    return out


class CaptureCounter:
    """Counts the frames per ID of a growing ``candump -L`` file (candump flushes every line),
    reading only what was added since the last look."""

    def __init__(self, path: Path):
        self.path, self.offset, self.counts, self._partial = path, 0, Counter(), ""

    def update(self) -> Counter:
        with open(self.path) as f:
            f.seek(self.offset)
            text = self._partial + f.read()
            self.offset = f.tell()
        lines = text.split("\n")
        self._partial = lines.pop()                  # an unfinished last line
        for line in lines:
            if line.startswith("("):
                self.counts[int(line.split()[2].split("#")[0], 16)] += 1
        return self.counts

    def wait_for(self, frame_id: int, count: int, timeout_s: float = RUN_TIMEOUT_S) -> int:
        """Wait until the file holds ``count`` frames of ``frame_id``; returns how many it has."""
        deadline = time.monotonic() + timeout_s
        while self.update()[frame_id] < count and time.monotonic() < deadline:
            time.sleep(0.2)
        return self.counts[frame_id]


EXIT_LINE = re.compile(r"ecu: (\d+) control steps; faults: crc (\d+), length (\d+), unknown id (\d+)")


def ecu_exit_line(stderr: str) -> dict[str, int]:
    m = EXIT_LINE.search(stderr)
    assert m, f"no fault line in the ECU's stderr:\n{stderr}"
    return dict(zip(("steps", "crc", "length", "unknown_id"), map(int, m.groups())))


@pytest.fixture(scope="module")
def codec():
    return Codec(dbc.load())


# -- 1. ECU and plant in lockstep on vcan0, captured by candump ------------------------------
@pytest.fixture(scope="module")
def lockstep_run(tmp_path_factory):
    workdir = tmp_path_factory.mktemp("vcan-lockstep")
    procs = Procs()
    try:
        dump, capture = start_candump(procs, workdir, "candump")
        ecu = start_ecu(procs, workdir)
        blf = workdir / "run.blf"
        plant = subprocess.run([sys.executable, "-m", "plant", *BUS, "--scenario", "step",
                                "--duration", str(DURATION_S), "--seed", "3", "--peer-timeout", "120",
                                "--log", str(blf)],
                               capture_output=True, text=True, timeout=RUN_TIMEOUT_S, env=ENV)
        assert plant.returncode == 0, plant.stderr
        # the plant has had every answer; let candump write the last ones before stopping it
        CaptureCounter(capture).wait_for(0x1A0, TICKS, timeout_s=120)
        ecu_rc = ecu.stop()
        dump.stop()
        return {"dir": workdir, "capture": capture, "blf": blf, "plant": plant.stderr,
                "ecu": ecu.stderr, "ecu_rc": ecu_rc}
    finally:
        procs.kill_all()


def answered_again(run) -> int:
    """ETC_TPS repeats (same tick, fresh SecOC freshness) the ECU answered once more: the lockstep
    plant repeats a tick after 0.1 s without an answer, and in the VM the ECU can be that slow."""
    return int(re.search(r"retransmissions answered (\d+)", run["ecu"]).group(1))


def test_lockstep_over_socketcan_answers_every_step(lockstep_run):
    assert lockstep_run["ecu_rc"] == 0, lockstep_run["ecu"]
    assert "Traceback" not in lockstep_run["ecu"]
    assert f"plant: {TICKS} ticks" in lockstep_run["plant"], lockstep_run["plant"]
    line = ecu_exit_line(lockstep_run["ecu"])
    assert line == {"steps": TICKS, "crc": 0, "length": 0, "unknown_id": 0}, lockstep_run["ecu"]
    counts = Counter(fid for _, fid, _ in capture_lines(lockstep_run["capture"]))
    # STATUS: one per step, and one per authenticated ETC_TPS repeat it answered again
    assert counts[0x1A0] == TICKS + answered_again(lockstep_run)
    assert counts[0x0A0] >= TICKS     # CMD: one per step, and the safe command on a TPS timeout
    assert counts[0x0B0] >= TICKS and counts[0x3F0] >= TICKS          # TPS, TRUTH (+ handshake repeats)
    assert counts[0x0C0] >= TICKS // PEDAL_EVERY and counts[0x0D0] >= TICKS // SUPPLY_EVERY
    assert set(counts) == {0x0A0, 0x0B0, 0x0C0, 0x0D0, 0x1A0, 0x3E0, 0x3E8, 0x3F0}   # + SecOC sync


def test_every_captured_frame_decodes_with_the_cantools_cli(lockstep_run, codec):
    capture = lockstep_run["capture"]
    frames = capture_lines(capture)
    with open(capture) as stdin:
        out = subprocess.run([sys.executable, "-m", "cantools", "decode", "--single-line", str(dbc.DBC_PATH)],
                             stdin=stdin, capture_output=True, text=True, timeout=RUN_TIMEOUT_S)
    assert out.returncode == 0, out.stderr
    decoded = [ln for ln in out.stdout.splitlines() if " :: " in ln]
    assert "Unknown" not in out.stdout
    assert len(decoded) == len(frames)
    assert all(re.search(r" :: ETC_[A-Z_]+\(", ln) for ln in decoded)
    assert sum(" :: ETC_ECU_STATUS(" in ln for ln in decoded) == TICKS + answered_again(lockstep_run)
    # and every frame passes the E2E check (length and CRC) of the bus contract
    with can.LogReader(capture) as reader:
        for msg in reader:
            if msg.arbitration_id in (0x3E0, 0x3E8):       # SecOC sync: no E2E, its MAC protects it
                continue
            try:
                codec.decode(msg.arbitration_id, msg.data)
            except FrameError as exc:
                pytest.fail(f"captured frame {msg} fails the E2E check: {exc}")


def test_candump_capture_scores_like_the_plants_own_recording(lockstep_run, capsys):
    """``etc-bench analyze`` (its entry point, in this process: a VM start of Python costs
    seconds) gives the same steps and metrics from candump's capture as from the plant's log when
    the two hold the same frames; a capture that lost frames (candump in the slow VM) is scored
    with a warning that says so, never silently otherwise."""
    from bench.cli import main as etc_bench

    def analyze(path):
        assert etc_bench(["analyze", str(path)]) == 0
        captured = capsys.readouterr()
        first, *rest = captured.out.splitlines()
        assert first.startswith(f"{path}: ")
        return (first.removeprefix(f"{path}: "), rest), captured.err

    def frames(path):
        with can.LogReader(path) as reader:
            return Counter((m.arbitration_id, bytes(m.data)) for m in reader if not m.is_error_frame)

    (candump, warned), (own, _) = analyze(lockstep_run["capture"]), analyze(lockstep_run["blf"])
    in_capture, in_log = frames(lockstep_run["capture"]), frames(lockstep_run["blf"])
    if candump != own:      # only where the capture lost frames, and analyze said so
        assert in_capture != in_log, "the same frames, other scores"
        lost = sum((in_log - in_capture).values())
        assert lost and "missing" in warned, (f"{lost} frames of the plant's log not in the capture, "
                                              f"{sum((in_capture - in_log).values())} the other way; "
                                              f"analyze's warnings: {warned!r}")
    assert candump[0].startswith(f"{TICKS} steps (")
    for ref in ("vs ECU target:", "vs driver demand:"):            # both references scored
        metrics = next(ln for ln in candump[1] if ln.startswith(ref))
        assert re.match(ref + r" +MAX \d+\.\d+ deg +RMS \d+\.\d+ deg", metrics), metrics


def test_timing_report_of_the_candump_capture(lockstep_run):
    from bench.periods import analyze_periods

    report = analyze_periods(lockstep_run["capture"], dbc.load())
    assert report.row(dbc.STATUS).count == TICKS + answered_again(lockstep_run)
    assert report.row(dbc.MOTOR_CMD).count >= TICKS
    assert report.bitrate == 1_000_000
    # wall-clock stamps of a lockstep run: positive periods, a load far below the 1 kHz schedule's
    assert report.row(dbc.TPS).median_ms > 0 and 0 < report.load_pct < 47


# -- 2. canplayer replays a recorded run into a fresh ECU: SecOC refuses all of it --------------------------------
def test_canplayer_replay_of_a_recorded_run_drives_nothing(lockstep_run, codec, procs, tmp_path):
    # The plant's frames of the lockstep capture (ETC_TPS, ETC_PEDAL, ETC_SUPPLY, ETC_PLANT_TRUTH)
    # and its SecOC sync answers, replayed by canplayer into a fresh ECU, in slow motion (the VM
    # is slow): the ECU never gets a freshness it can verify (the recorded sync answers were for
    # another ECU's nonces), so it runs no step and answers nothing; it counts the frames.
    frames = [frame for _, fid, frame in capture_lines(lockstep_run["capture"]) if fid in PLANT_IDS | {0x3E8}]
    frames = frames[:600]
    dump, capture = start_candump(procs, tmp_path, "replay-candump")
    ecu = start_ecu(procs, tmp_path)
    replay = tmp_path / "replay.log"                 # candump -L format, as canplayer reads it
    replay.write_text("".join(f"({1.0 + i * REPLAY_FRAME_GAP_S:.6f}) {CHANNEL} {frame}\n"
                              for i, frame in enumerate(frames)))
    player = subprocess.run(["canplayer", "-I", str(replay), f"{CHANNEL}={CHANNEL}"],
                            capture_output=True, text=True, timeout=RUN_TIMEOUT_S)
    assert player.returncode == 0, player.stderr
    time.sleep(2.0)
    assert ecu.stop() == 0, ecu.stderr
    dump.stop()
    replayed = Counter(fid for _, fid, _ in capture_lines(capture))
    assert replayed[0x0A0] == 0 and replayed[0x1A0] == 0           # not one answer
    assert re.search(r"ecu: 0 control steps", ecu.stderr), ecu.stderr
    # it read and refused them (counted "unsynced"): in the slow VM a share of the burst, at least
    # a quarter of the sensor frames (about half on a quiet host)
    m = re.search(r"unsynced (\d+)", ecu.stderr)
    assert m and int(m.group(1)) >= sum(1 for f in frames if f.startswith(("0B0", "0C0"))) // 4, ecu.stderr


# -- 3. cansend: bad frames are counted and ignored, the ECU keeps answering -----------------
def cansend(frame: str) -> None:
    out = subprocess.run(["cansend", CHANNEL, frame], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, f"cansend {frame}: {out.stderr}"


def test_cansend_bad_frames_are_counted_and_the_ecu_keeps_running(codec, procs, tmp_path):
    ecu = start_ecu(procs, tmp_path)
    answers = can.Bus(interface="socketcan", channel=CHANNEL, receive_own_messages=False,
                      can_filters=[{"can_id": 0x1A0, "can_mask": 0x7FF}, {"can_id": 0x0A0, "can_mask": 0x7FF}])
    sync = can.Bus(interface="socketcan", channel=CHANNEL, receive_own_messages=False,
                   can_filters=[{"can_id": 0x3E0, "can_mask": 0x7FF}])
    plant = secoc.Endpoint(codec, secoc.DEV_KEY, "PLANT")      # this test is the ECU's sensor
    try:
        deadline = time.monotonic() + START_TIMEOUT_S             # answer the ECU's sync requests
        streams = len(plant.tx)                                   # TPS, PEDAL, SUPPLY: each synchronised
        while plant.stats.responses_sent < streams and time.monotonic() < deadline:
            msg = sync.recv(1.0)
            if msg is not None:
                for fid, data in plant.on_sync(msg.arbitration_id, bytes(msg.data)):
                    sync.send(can.Message(arbitration_id=fid, is_extended_id=False, data=data))
        assert plant.stats.responses_sent >= streams == 3, ecu.stderr
        v1, v2 = tps_voltages(30.0)
        frame = codec.encode(dbc.TPS, {"TPS1_Voltage": v1, "TPS2_Voltage": v2}, counter=5)
        bad_crc = plant.protect(0x0B0, frame)
        bad_crc = bytes([bad_crc[0] ^ 0x5A]) + bad_crc[1:]
        good = plant.protect(0x0B0, frame)                 # (its own freshness: the bad one used one)
        cansend(f"0B0#{bad_crc.hex().upper()}")            # checksum: counted (the sender's frame, its
                                                           # MAC verifies: a step on the last sample)
        cansend("0B0#0102")                                # length 2, ETC_TPS has 8: counted, ignored
        cansend("123#DEADBEEF")                            # not in the DBC: counted, ignored
        cansend(f"0B0#{good.hex().upper()}")               # a good frame afterwards ...
        seen: list[tuple[int, int]] = []
        deadline = time.monotonic() + RUN_TIMEOUT_S
        while (0x0A0, 5) not in seen and time.monotonic() < deadline:
            msg = answers.recv(1.0)
            if msg is not None:
                spec, values = codec.decode(msg.arbitration_id, msg.data)
                seen.append((msg.arbitration_id, values[spec.step_signal]))
        assert (0x1A0, 5) in seen and (0x0A0, 5) in seen, f"... is answered; got {seen}"
        assert ecu.proc.poll() is None, ecu.stderr
    finally:
        answers.shutdown()
        sync.shutdown()
    rc = ecu.stop()
    assert rc == 0 and "Traceback" not in ecu.stderr, ecu.stderr
    faults = ecu_exit_line(ecu.stderr)
    assert faults["crc"] >= 1 and faults["length"] >= 1 and faults["unknown_id"] >= 1, ecu.stderr
    assert faults["steps"] >= 1
