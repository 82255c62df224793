"""bench.xcp.retry after a late response: SYNCH first, so that every later command gets its own
response (pyxcp gives each command the first response in its queue).

pyxcp is the master, on python-can's virtual bus; the slave is the ECU's own XCP slave
(EcuCore.xcp_request) in a thread that answers one chosen command later than pyxcp waits, or
(BuildingSlave) one whose structural write's build outlasts pyxcp's timeout, SYNCH abandoning
that write. The expected bytes are the calibration's values packed here with struct.
"""

from __future__ import annotations

import os
import struct
import threading
import time

import can
import pytest

from ecu import calibration
from ecu.xcp.memory import characteristics
from support import XCP_SECRET, make_core

pytest.importorskip("pyxcp")

TIMEOUT_S = 0.5          # pyxcp's, for this test (its default is 2 s)
SHORT_UPLOAD = 0xF4


class LateSlave(threading.Thread):
    """The ECU's XCP slave on a bus; the first response to command ``late`` waits ``delay_s``
    (the slave is busy meanwhile: what comes next is handled after it, in order)."""

    def __init__(self, core, bus: can.BusABC, late: int, delay_s: float):
        super().__init__(daemon=True)
        self.core, self.bus, self.late, self.delay_s = core, bus, late, delay_s
        self.ids = core.xcp_ids
        self.delayed = 0
        self.commands: list[int] = []
        self.done = threading.Event()

    def run(self) -> None:
        while not self.done.is_set():
            msg = self.bus.recv(0.02)
            if msg is None or msg.arbitration_id != self.ids.cmd:
                continue
            data = bytes(msg.data)
            self.commands.append(data[0])
            out = self.core.xcp_request(data)
            if data[0] == self.late and not self.delayed:
                self.delayed += 1
                time.sleep(self.delay_s)
            for res in out:
                self.bus.send(can.Message(arbitration_id=self.ids.res, data=res, is_extended_id=False))


@pytest.fixture(params=[1.5, 2.5], ids=["one-synch", "synch-again"])
def master(monkeypatch, request):
    from bench.xcp import master_app, session

    monkeypatch.setenv("ETC_XCP_SECRET", XCP_SECRET.decode())
    channel = f"xcp-late-{os.getpid()}-{time.monotonic_ns()}"
    config = {"interface": "virtual", "channel": channel}
    core = make_core("bc")
    slave_bus = can.Bus(interface="virtual", channel=channel)
    master_bus = can.Bus(interface="virtual", channel=channel)
    slave = LateSlave(core, slave_bus, SHORT_UPLOAD, request.param * TIMEOUT_S)
    slave.start()
    app = master_app(config)
    app.transport.timeout = TIMEOUT_S
    try:
        with session("can", config=app, transport_layer_interface=master_bus) as x:
            yield x, slave
    finally:
        slave.done.set()
        slave.join(2)
        slave_bus.shutdown()
        master_bus.shutdown()
        core.builder.close()
        from pyxcp.config import reset_application

        reset_application()


def test_a_late_response_is_synched_away_and_the_commands_after_it_get_their_own(master):
    from bench.xcp import retry

    x, slave = master
    chars = {c.name: c for c in characteristics(calibration.load())}
    cal = calibration.load()
    k1, k2 = chars["bc.k1"], chars["bc.k2"]
    expected = {c.address: struct.pack("<d", float(cal["bc"][c.name.split(".")[1]])) for c in (k1, k2)}
    assert expected[k1.address] != expected[k2.address]
    retry(x, x.connect)
    retry(x, x.cond_unlock)

    def read(char):                                     # SHORT_UPLOAD: repeatable
        return bytes(retry(x, x.shortUpload, 7, char.address)) + bytes(retry(x, x.shortUpload, 1, char.address + 7))

    assert read(k1) == expected[k1.address]             # its first SHORT_UPLOAD answered too late
    # ... so SYNCH went (once per timeout before the late answer: 1, 2), then the command again
    assert slave.delayed == 1 and slave.commands.count(0xFC) >= 1
    assert read(k2) == expected[k2.address]             # the next commands: their own responses
    assert read(k1) == expected[k1.address]
    assert x.getStatus().sessionStatus is not None
    retry(x, x.disconnect)


# -- a response that waits for a controller's build, and SYNCH -----------------------------------
class WallClock:
    """InProcessBuilder's clock on the monotonic clock."""

    @property
    def t(self) -> float:
        return time.monotonic()


class BuildingSlave(threading.Thread):
    """The ECU's XCP slave on a bus as EcuNode serves it (a command's response; a response that
    waits for a build, once the build has ended), but without EV_CMD_PENDING: as when those
    frames are lost, so that the master's timeout runs out while the build goes on."""

    def __init__(self, core, bus: can.BusABC):
        super().__init__(daemon=True)
        self.core, self.bus, self.ids = core, bus, core.xcp_ids
        self.commands: list[int] = []
        self.done = threading.Event()

    def run(self) -> None:
        while not self.done.is_set():
            msg = self.bus.recv(0.005)
            out = []
            if msg is not None and msg.arbitration_id == self.ids.cmd:
                self.commands.append(msg.data[0])
                out = self.core.xcp_request(bytes(msg.data))
            elif self.core.rebuilding:
                out = self.core.calibration_responses()
            for res in out:
                self.bus.send(can.Message(arbitration_id=self.ids.res, data=res, is_extended_id=False))


def test_synch_abandons_a_write_whose_build_outlasts_the_masters_timeout(monkeypatch):
    """pyxcp writes bc.velocity_filter_hz (structural: a new bc, built off the control thread) and
    the first build takes 5 timeouts. The DOWNLOAD that completes it times out; bench.xcp.retry
    sends SYNCH, which the slave answers ERR_CMD_SYNCH at once, abandoning the waiting DOWNLOAD,
    and writes it again (SET_MTA and both DOWNLOADs), answered after the second build. Before,
    the slave answered each SYNCH ERR_CMD_BUSY, synchronise gave up after three, and the SET_MTA
    of the repeat got ERR_CMD_BUSY too (the first build still ran). Nothing comes afterwards for
    the abandoned DOWNLOAD: past the first build's end, each command gets its own response."""
    from bench.xcp import master_app, retry, session
    from support import InProcessBuilder

    monkeypatch.setenv("ETC_XCP_SECRET", XCP_SECRET.decode())
    channel = f"xcp-build-{os.getpid()}-{time.monotonic_ns()}"
    config = {"interface": "virtual", "channel": channel}
    core = make_core("bc")
    first_s = 5 * TIMEOUT_S
    builder = core.builder = InProcessBuilder(WallClock(), first_s)
    submit = builder.submit

    def slow_first(*args):
        submit(*args)
        builder.build_s = 0.0                       # the builds after the first end at once
    builder.submit = slow_first
    chars = {c.name: c for c in characteristics(calibration.load())}
    vf, k1 = chars["bc.velocity_filter_hz"], chars["bc.k1"]
    data = struct.pack("<d", 30.0)
    assert data != struct.pack("<d", float(calibration.load()["bc"]["velocity_filter_hz"]))
    slave_bus = can.Bus(interface="virtual", channel=channel)
    master_bus = can.Bus(interface="virtual", channel=channel)
    slave = BuildingSlave(core, slave_bus)
    slave.start()
    app = master_app(config)
    app.transport.timeout = TIMEOUT_S
    try:
        with session("can", config=app, transport_layer_interface=master_bus) as x:
            retry(x, x.connect)
            retry(x, x.cond_unlock)

            def write():
                x.setMta(vf.address)
                x.download(data[:6])
                x.download(data[6:])
            t0 = time.monotonic()
            retry(x, write)
            assert builder.submitted == 2 and slave.commands.count(0xFC) == 1
            assert core.cal["bc"]["velocity_filter_hz"] == 30.0

            def read(char):                                 # SHORT_UPLOAD: repeatable
                return (bytes(retry(x, x.shortUpload, 7, char.address))
                        + bytes(retry(x, x.shortUpload, 1, char.address + 7)))
            assert read(vf) == data
            time.sleep(max(0.0, t0 + first_s + 0.2 - time.monotonic()))
            assert read(k1) == struct.pack("<d", float(calibration.load()["bc"]["k1"]))
            assert read(vf) == data
            retry(x, x.disconnect)
    finally:
        slave.done.set()
        slave.join(2)
        slave_bus.shutdown()
        master_bus.shutdown()
        from pyxcp.config import reset_application

        reset_application()
