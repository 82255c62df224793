"""pyxcp, the real XCP master, against a running ``ecu`` process (forked by bench.nodes, as the
bench's runs start it) over udp_multicast (a fresh group, hop_limit 0) with a realtime plant:
connect, GET_ID (the A2L name; the EPK, as the A2L and ADDR_EPK give it), a locked resource
before UNLOCK, upload and download of a characteristic that changes the next step's k1 (seen in
ETC_ECU_STATUS on the bus), a refused out-of-range value, a structural characteristic (the
response comes once the ECU has built the new controller, the control steps going on
meanwhile), and a DAQ list of 8 measurements at the 1 ms event for 5 s of control steps
without a gap in its counter or its timestamps.

On a host loaded far beyond its cores (load average 10 on 2) the master's Python receive thread
can fall behind by more than its socket's 4 MiB and lose DTOs there: the ECU sends every one."""

from __future__ import annotations

import struct
import subprocess
import sys
import threading
import time
import tomllib

import pytest

import dbc
from bench.xcp import master_bus, retry
from dbc.bus import bus_config, fresh_udp_group
from ecu import calibration

pytestmark = pytest.mark.slow

pyxcp = pytest.importorskip("pyxcp")

SECRET = "e2e secret"
K1_REF = tomllib.loads(calibration.DEFAULT_PATH.read_text())["bc"]["k1"]
DAQ_STEPS = 5_000               # 5 s of 1 ms control steps
WALL_LIMIT_S = 45.0


class BusWatch:
    """Every frame on the bus as this process hears it, in order (ID, data)."""

    def __init__(self, config: dict):
        from bench.xcp import master_bus

        self.bus = master_bus(config)               # hop_limit 0, a large receive buffer
        self.frames: list[tuple[int, bytes]] = []
        self._stop = False
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        while not self._stop:
            msg = self.bus.recv(0.1)
            if msg is not None:
                self.frames.append((msg.arbitration_id, bytes(msg.data)))

    def close(self):
        self._stop = True
        self.thread.join(2)
        self.bus.shutdown()


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    # the ECU and the realtime plant forked by bench.nodes, as the bench's runs start them (what
    # python -m ecu and python -m plant are, without an interpreter's start-up and imports each);
    # whatever fails here or in the tests, both are stopped
    from bench.nodes import Node

    tmp = tmp_path_factory.mktemp("xcp-session")
    group, port = fresh_udp_group()
    bus = ["-i", "udp_multicast", "-c", group, "--port", str(port)]
    env = pytest.MonkeyPatch()                          # (a node gets this process's environment;
    env.setenv("ETC_XCP_SECRET", SECRET)                # undone after the module's tests)
    ecu = plant = None
    try:
        ecu = Node("ecu", [*bus, "--controller", "bc", "--set", "xcp.rng_seed=3"], tmp / "ecu.err")
        banner = ecu.first_line(120)
        assert banner.startswith("ecu: controller"), ecu.stderr()
        assert "XCP 0x600/0x601" in banner
        plant = Node("plant", [*bus, "--scenario", "test1", "--mode", "realtime", "--duration", "60"],
                     tmp / "plant.err")
        from bench.xcp import master_app

        config = bus_config(interface="udp_multicast", channel=group, port=port)
        app = master_app(config)
        yield app, config
    finally:
        for node in (plant, ecu):
            if node is not None:
                node.stop(grace_s=20)
        env.undo()
        from pyxcp.config import reset_application

        reset_application()


def test_a_session_left_by_an_exception_is_closed_without_pyxcp_logging_a_traceback():
    # pyxcp's Master.__exit__ logs the traceback of whatever leaves its block; the commands'
    # one-line errors, a Ctrl-C and etc-bench's SIGTERM leave it too (bench.xcp.session)
    import logging

    from bench.xcp import master_app, session
    from dbc.cli import UsageError

    group, port = fresh_udp_group()
    config = bus_config(interface="udp_multicast", channel=group, port=port)
    records: list[logging.LogRecord] = []
    handler = logging.Handler()
    handler.emit = records.append
    bus, loggers = master_bus(config), []
    try:
        with pytest.raises(UsageError, match="the plant did not finish"):
            with session("can", config=master_app(config), transport_layer_interface=bus) as x:
                loggers += [x.logger, x.transport.logger]
                for logger in loggers:
                    logger.addHandler(handler)
                raise UsageError("the plant did not finish within 80 s")
        bus.shutdown()                        # (as daq and cal-latency do after the block)
        time.sleep(0.3)                       # (a listener still in its 0.1 s recv would log now)
    finally:
        for logger in loggers:
            logger.removeHandler(handler)
        bus.shutdown()
    assert [r.getMessage() for r in records if r.levelno >= logging.ERROR] == []


def _bench_on_a_group_of_its_own(argv: list[str], timeout_s: float = 180.0):
    """``etc-bench ARGV -i udp_multicast -c GROUP --port PORT`` on a fresh group, with a listener
    of this test's own on it: (the completed process, the IDs of the frames it heard)."""
    group, port = fresh_udp_group()
    watch = BusWatch(bus_config(interface="udp_multicast", channel=group, port=port))
    try:
        out = subprocess.run([sys.executable, "-m", "bench", *argv, "-i", "udp_multicast", "-c", group,
                              "--port", str(port)], capture_output=True, text=True, timeout=timeout_s)
    finally:
        watch.close()
    return out, {fid for fid, _ in watch.frames}


def test_cal_latency_runs_on_the_bus_given(tmp_path):
    # -i/-c/--port as for etc-bench run: the nodes and the master on that bus, which a listener
    # of this test's own hears (a fresh group of the command's own would leave it silent)
    out, heard = _bench_on_a_group_of_its_own(["cal-latency", "--writes", "2", "--out", str(tmp_path)])
    assert out.returncode == 0, out.stderr
    assert "INFO" not in out.stdout and "Traceback" not in out.stdout + out.stderr    # (pyxcp's logging)
    assert {0x600, 0x601, 0x0B0, 0x0A0} <= heard
    assert "2 XCP writes of bc.k1" in out.stdout and "refused 0, no response seen 0" in out.stdout
    assert "not seen within 0.3 s: 0" in out.stdout


def test_daq_runs_on_the_bus_given_and_never_reports_a_run_it_missed(tmp_path):
    # on the bus given (-i/-c/--port), where this test's listener hears the nodes and the
    # master. A 0.05 s run is shorter than the master's set-up on most hosts, not on all:
    # either the list started within the run and samples came, or the command says the run
    # ended first (before, a host slow enough for the set-up to outlast the run got every
    # sample reported "lost")
    out, heard = _bench_on_a_group_of_its_own(["daq", "--duration", "0.05", "--out", str(tmp_path)])
    assert {0x600, 0x601, 0x0B0, 0x0A0} <= heard
    if out.returncode == 0:
        received = int(out.stdout.split("DAQ samples received ")[1].split(",")[0])
        assert received > 0, out.stdout
    else:
        assert out.returncode == 1
        assert out.stderr.splitlines() == [ENDED_FIRST], out.stderr


ENDED_FIRST = ("etc-bench: error: the plant's 0.05 s run ended before the DAQ list started: "
               "give a longer --duration")


def test_daq_says_so_when_the_run_ended_before_its_list_started(tmp_path, monkeypatch, capsys):
    # the set-up made to begin only once the plant has finished, whatever the host's speed
    import contextlib

    from bench.cli import main
    from bench.commands import daq

    real = daq.node_pair

    @contextlib.contextmanager
    def plant_done_first(*args, **kwargs):
        with real(*args, **kwargs) as (ecu, plant):
            assert plant.wait(120) == 0
            yield ecu, plant
    monkeypatch.setattr(daq, "node_pair", plant_done_first)
    assert main(["daq", "--duration", "0.05", "--out", str(tmp_path)]) == 1
    assert capsys.readouterr().err.splitlines() == [ENDED_FIRST]


def test_daq_reports_pyxcps_failed_set_up_in_one_line(tmp_path, monkeypatch, capsys):
    # pyxcp raises a bare RuntimeError when the ECU's DAQ processor info does not come (seen
    # inside the VM, where the ECU answered too late); daq's set-up turns it into its one line
    from bench import xcp
    from bench.cli import main

    real = xcp.capture_class

    def failing():
        class Failing(real()):
            def setup(self, *args, **kwargs):
                raise RuntimeError("DAQ info from slave is incomplete; provide daq_info_override")
        return Failing
    monkeypatch.setattr(xcp, "capture_class", failing)
    # 0.05 s runs, as the test above: the set-up raises before the command looks at the plant (its
    # run may have ended by then), so this is the error whatever the host's speed; the first run
    # (no DAQ) took the whole --duration of wall time for nothing this test reads
    assert main(["daq", "--duration", "0.05", "--out", str(tmp_path)]) == 1
    err = capsys.readouterr().err
    assert err.splitlines() == ["etc-bench: error: XCP: the DAQ set-up failed: DAQ info from slave is incomplete; "
                                "provide daq_info_override"], err



# -- on the module's ECU and realtime plant (the session fixture): these tests last, so
# that the other tests do not share the 2 cores with those two nodes (~0.8 core)


def test_pyxcp_calibrates_the_running_ecu(session):
    app, config = session
    watch = BusWatch(config)               # only here: it takes CPU from pyxcp's receive thread
    try:
        _calibrate(app, master_bus(config), watch)
    finally:
        watch.close()


def _calibrate(app, bus, watch):
    from pyxcp.master import Master
    from pyxcp.types import XcpResponseError

    from ecu import calibration
    from ecu.xcp.memory import characteristics

    chars = {c.name: c.address for c in characteristics(calibration.load())}
    k1, velocity_filter = chars["bc.k1"], chars["bc.velocity_filter_hz"]
    status_id = dbc.load().get_message_by_name(dbc.STATUS).frame_id
    deadline = time.monotonic() + 15.0                          # the plant is running
    while not any(fid == status_id for fid, _ in watch.frames[-50:]) and time.monotonic() < deadline:
        time.sleep(0.05)

    def read_k1(x) -> float:                                     # SHORT_UPLOAD: idempotent
        return struct.unpack("<d", retry(x, x.shortUpload, 7, k1) + retry(x, x.shortUpload, 1, k1 + 7))[0]

    def write(x, data: bytes, address: int = k1) -> None:        # SET_MTA + DOWNLOADs, repeatable
        def once():
            x.setMta(address)
            x.download(data[:6])
            x.download(data[6:])
        retry(x, once)

    with Master("can", config=app, transport_layer_interface=bus) as x:
        retry(x, x.connect)
        retry(x, x.getCommModeInfo)
        assert x.slaveProperties.supportsCalpag and x.slaveProperties.supportsDaq
        assert retry(x, x.identifier, 1) == "etc"                   # GET_ID: the A2L name
        assert read_k1(x) == K1_REF                              # ecu/calibration.toml [bc] k1
        assert retry(x, x.getCurrentProtectionStatus)["calpag"] is True
        with pytest.raises(XcpResponseError) as err:             # locked before UNLOCK
            write(x, struct.pack("<d", 55.0))
        assert str(err.value.get_error_code()) == "ERR_ACCESS_LOCKED"      # 0x25
        retry(x, x.cond_unlock)
        assert retry(x, x.getCurrentProtectionStatus)["calpag"] is False
        mark = len(watch.frames)
        write(x, struct.pack("<d", 55.0))
        time.sleep(0.2)
        frames = watch.frames[mark:]
        # the response that completed the write, then the next step's status: k1 = 55 (0.5/bit)
        last_res = max(i for i, (fid, data) in enumerate(frames) if fid == 0x601 and data[:1] == b"\xff")
        after = [data for fid, data in frames[last_res:] if fid == status_id]
        before = [data for fid, data in frames[:last_res] if fid == status_id]
        db = dbc.load()
        assert db.decode_message(status_id, after[0])["GainK1"] == 55.0
        if before:
            assert db.decode_message(status_id, before[-1])["GainK1"] == round(K1_REF / 0.5) * 0.5
        assert read_k1(x) == 55.0
        value = struct.pack("<d", 350.0)                         # outside the A2L's 0.001 .. 300
        with pytest.raises(XcpResponseError) as err:             # the completing part is refused
            write(x, value)
        assert str(err.value.get_error_code()) == "ERR_OUT_OF_RANGE"       # 0x22
        assert read_k1(x) == 55.0
        # bc's velocity filter is no live parameter: a new controller, built off the control thread
        mark = len(watch.frames)
        write(x, struct.pack("<d", 30.0), velocity_filter)
        time.sleep(0.2)
        frames = watch.frames[mark:]
        assert struct.unpack("<d", retry(x, x.shortUpload, 7, velocity_filter)
                             + retry(x, x.shortUpload, 1, velocity_filter + 7))[0] == 30.0
        res = max(i for i, (fid, data) in enumerate(frames) if fid == 0x601 and data[:1] == b"\xff")
        after = [data for fid, data in frames[res:] if fid == status_id]
        assert after and db.decode_message(status_id, after[-1])["GainK1"] == 55.0   # the new one keeps k1
        retry(x, x.disconnect)
    bus.shutdown()


def test_pyxcp_get_id_gives_the_epk_of_the_a2l_and_of_addr_epk(session):
    """pyxcp's identifier() (GET_ID, then UPLOADs from the MTA it set) for each identification
    type of its XcpGetIdType: the ASAM-MC2 EPK is the packaged A2L's MOD_PAR EPK as pya2l reads
    it, and the bytes SHORT_UPLOAD reads at that A2L's ADDR_EPK; the A2L name is "etc"; a type
    the ECU has nothing for is ERR_OUT_OF_RANGE."""
    from pya2l.parser import A2lParser
    from pyxcp.master import Master
    from pyxcp.types import XcpGetIdType, XcpResponseError

    app, config = session
    with A2lParser() as parser:
        tree = parser.tree_from_a2l((calibration.DEFAULT_PATH.parent / "etc.a2l").read_bytes())
    mod_par = tree.PROJECT.MODULE[0].MOD_PAR
    epk, addr_epk = mod_par.EPK.Identifier.Value, mod_par.ADDR_EPK[0].Address.Value
    bus = master_bus(config)
    with Master("can", config=app, transport_layer_interface=bus) as x:
        retry(x, x.connect)
        assert retry(x, x.identifier, XcpGetIdType.EPK) == epk
        at_addr_epk = b"".join(bytes(retry(x, x.shortUpload, min(7, len(epk) - k), addr_epk + k))
                               for k in range(0, len(epk), 7))
        assert at_addr_epk.decode("ascii") == epk
        assert retry(x, x.identifier, XcpGetIdType.FILENAME) == "etc"
        assert retry(x, x.identifier, XcpGetIdType.ASCII_TEXT)
        for kind in set(XcpGetIdType) - {XcpGetIdType.ASCII_TEXT, XcpGetIdType.FILENAME, XcpGetIdType.EPK}:
            with pytest.raises(XcpResponseError) as err:
                retry(x, x.identifier, kind)
            assert str(err.value.get_error_code()) == "ERR_OUT_OF_RANGE", kind
        retry(x, x.disconnect)
    bus.shutdown()


def test_pyxcp_daq_list_at_the_1ms_event(session):
    from pyxcp.master import Master

    from bench.xcp import capture_class, daq_list, gaps
    from ecu.xcp import XcpIds

    app, config = session
    # 6 measurements, 11 bytes: two DTOs per step (PID + timestamp + 5, PID + 6)
    names = ["angle_deg", "target_deg", "estimate_deg", "duty_pct", "state", "step_counter"]
    capture = capture_class()([daq_list(names)])
    bus = master_bus(config, pid_lists=XcpIds())            # DTOs with a PID, on 0x602
    with Master("can", config=app, policy=capture, transport_layer_interface=bus) as x:
        retry(x, x.connect)
        retry(x, x.cond_unlock)
        retry(x, capture.setup)                                     # starts with FREE_DAQ: repeatable
        retry(x, capture.start)
        start = time.monotonic()
        while time.monotonic() - start < WALL_LIMIT_S:
            time.sleep(0.2)
            s = capture.samples
            if len(s) > 1 and s[-1][0] - s[0][0] >= DAQ_STEPS * 1_000_000:
                break
        retry(x, capture.stop)
        retry(x, x.disconnect)
    bus.shutdown()
    samples = capture.samples
    assert samples, "no DAQ sample"
    span_ms = (samples[-1][0] - samples[0][0]) // 1_000_000
    assert span_ms >= DAQ_STEPS, f"only {span_ms} control steps within {WALL_LIMIT_S} s"
    assert gaps(samples, "step_counter") == (0, 0)
    assert len(samples) == span_ms + 1
    first = samples[0][1]
    assert set(first) == set(names)
    assert {s[1]["state"] for s in samples} <= {0, 1, 2, 3}


def test_an_xcp_error_of_the_ecu_leaves_a_session_as_one_line(session):
    # DAQ before the seed & key: the ECU answers ERR_ACCESS_LOCKED (0x25); the commands built on
    # bench.xcp.session report that in one line, not with pyxcp's exception and its traceback
    from bench.xcp import session as xcp_session
    from dbc.cli import UsageError

    app, config = session
    bus = master_bus(config)
    try:
        with pytest.raises(UsageError) as err:
            with xcp_session("can", config=app, transport_layer_interface=bus) as x:
                retry(x, x.connect)
                x.freeDaq()
    finally:
        bus.shutdown()
    assert str(err.value) == "XCP: the ECU answered ERR_ACCESS_LOCKED to FREE_DAQ"


def test_the_readmes_pyxcp_session_with_a_config_pyxcp_cannot_read_is_one_line(tmp_path):
    # pyxcp's own error for a -c FILE it cannot find was a traceback of pages (AttributeError:
    # 'PyXCP' object has no attribute 'transport'), before the session started
    from pathlib import Path

    script = Path(__file__).resolve().parent.parent / "docs" / "xcp" / "xcp_session.py"
    (tmp_path / "conf.py").mkdir()
    (tmp_path / "conf.txt").write_text("c = get_config()\n")
    for name, line in (("missing.py", "xcp_session: error: pyxcp configuration 'missing.py' not found (pyxcp looks "
                                      "in PYXCP_CONFIG, the current folder, ~/.pyxcp/ and this script's folder)"),
                       ("conf.py", f"xcp_session: error: cannot read pyxcp configuration {tmp_path / 'conf.py'}: "
                                   "Is a directory"),
                       ("conf.txt", f"xcp_session: error: pyxcp configuration {tmp_path / 'conf.txt'}: not a .py, "
                                    ".json or .toml file (what pyxcp reads)")):
        out = subprocess.run([sys.executable, str(script), "-c", name], cwd=tmp_path, capture_output=True, text=True,
                             timeout=60)
        assert out.returncode == 1, out.stderr[-2000:]
        assert out.stderr.splitlines() == [line], out.stderr[-2000:]
        assert "Traceback" not in out.stdout


def test_the_readmes_pyxcp_session_without_an_ecu_is_one_line(tmp_path):
    # docs/xcp/xcp_session.py run with no ECU on the bus (or with another ETC_XCP_SECRET) let
    # pyxcp's exception leave its block: a traceback of pages, pyxcp's master logging another
    from pathlib import Path

    docs = Path(__file__).resolve().parent.parent / "docs" / "xcp"
    group, port = fresh_udp_group()
    conf = (docs / "pyxcp_conf.py").read_text().replace('"239.255.76.67"', f'"{group}"').replace("= 43113", f"= {port}")
    assert group in conf and str(port) in conf
    (tmp_path / "pyxcp_conf.py").write_text(conf + "c.Transport.timeout = 0.2\nc.General.connect_retries = 0\n")
    out = subprocess.run([sys.executable, str(docs / "xcp_session.py"), "-c", "pyxcp_conf.py"], cwd=tmp_path,
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 1
    assert "Traceback" not in out.stderr + out.stdout
    assert out.stderr.splitlines()[-1].startswith("xcp_session: error: the ECU did not answer"), out.stderr[-2000:]
    assert not (tmp_path / "daq.csv").exists()
