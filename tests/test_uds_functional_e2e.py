"""UDS functional addressing end to end: the real ``ecu`` process on udp_multicast (a fresh
group, hop_limit 0), no plant, and a tester written here frame by frame. Every request is an
ISO 15765-2 frame whose bytes are in this file (``02 3E 00`` on 0x7DF), every answer is taken
from 0x7E8 as bytes and decoded by scapy's UDS layer (scapy.contrib.automotive.uds), which
knows nothing of this project: the expectations are ISO 14229-1's (7.5, Tables 5 and 7) and
ISO 15765-2's, not the ECU's code."""

from __future__ import annotations

import re
import time

import can
import pytest

from bench.nodes import Node
from dbc.bus import bus_config, fresh_udp_group, open_bus

pytestmark = pytest.mark.slow

uds = pytest.importorskip("scapy.contrib.automotive.uds")

FUNCTIONAL, REQUEST, RESPONSE = 0x7DF, 0x7E0, 0x7E8
S3_S = 1.0                       # the ECU's S3 for this run (--set uds.s3_timeout_s)
QUIET_S = 0.5                    # how long "no answer" is waited for (P2server is 50 ms)


@pytest.fixture(scope="module")
def tester(tmp_path_factory):
    # the ECU forked by bench.nodes as the bench's runs start it (what python -m ecu is, its
    # stderr and its SIGTERM stop, without an interpreter's start-up and imports)
    group, port = fresh_udp_group()
    ecu = Node("ecu", ["-i", "udp_multicast", "-c", group, "--port", str(port), "--controller", "bc",
                       "--set", f"uds.s3_timeout_s={S3_S}"], tmp_path_factory.mktemp("ecu") / "ecu.err")
    bus = None
    try:
        banner = ecu.first_line(120)
        assert banner.startswith("ecu: controller"), ecu.stderr()
        config = bus_config(interface="udp_multicast", channel=group, port=port)
        assert config["hop_limit"] == 0
        bus = open_bus(config)
        yield RawTester(bus), ecu
    finally:
        if bus is not None:
            bus.shutdown()
        ecu.stop(grace_s=30)                    # SIGTERM (SIGKILL if it did not end it)


class RawTester:
    """Raw frames out, the ECU's frames on 0x7E8 in."""

    def __init__(self, bus: can.BusABC):
        self.bus = bus

    def send(self, can_id: int, hexdata: str) -> None:
        self.drain()
        self.bus.send(can.Message(arbitration_id=can_id, is_extended_id=False, data=bytes.fromhex(hexdata)))

    def drain(self) -> None:
        while self.bus.recv(0) is not None:
            pass

    def frame(self, timeout: float = 5.0) -> bytes | None:
        """The next frame on 0x7E8 within ``timeout`` (None: none came)."""
        end = time.monotonic() + timeout
        while (left := end - time.monotonic()) > 0:
            msg = self.bus.recv(left)
            if msg is not None and msg.arbitration_id == RESPONSE:
                return bytes(msg.data)
        return None

    def answer(self) -> bytes:
        """The payload of the answer starting on 0x7E8: a single frame, or a first frame, this
        tester's flow control on the physical request ID (ContinueToSend, BS 0, STmin 0) and
        the consecutive frames."""
        first = self.frame()
        assert first is not None, "no answer on 0x7E8"
        if first[0] >> 4 == 0:
            return first[1:1 + first[0]]
        assert first[0] >> 4 == 1, first.hex()
        total = (first[0] & 0x0F) << 8 | first[1]
        data = first[2:8]
        self.bus.send(can.Message(arbitration_id=REQUEST, is_extended_id=False, data=bytes.fromhex("300000")))
        sn = 1
        while len(data) < total:
            cf = self.frame()
            assert cf is not None and cf[0] == 0x20 | sn, cf
            data += cf[1:8]
            sn = (sn + 1) & 0x0F
        return data[:total]

    def silent(self) -> bool:
        return self.frame(QUIET_S) is None


def decoded(payload: bytes):
    packet = uds.UDS(payload)
    assert bytes(packet) == payload                   # scapy took every byte
    return packet


def test_functional_requests_on_0x7df_get_iso_14229_answers_on_0x7e8(tester):
    t, _ = tester
    t.send(FUNCTIONAL, "023e00cccccccccc")                    # TesterPresent
    r = decoded(t.answer())
    assert r.service == 0x7E and r.haslayer(uds.UDS_TPPR)
    t.send(FUNCTIONAL, "023e80cccccccccc")                    # ... suppressPosRspMsgIndicationBit
    assert t.silent()
    t.send(FUNCTIONAL, "028502cccccccccc")                    # ControlDTCSetting off: not this ECU's
    assert t.silent()
    t.send(REQUEST, "028502cccccccccc")                       # physically: serviceNotSupported
    r = decoded(t.answer())
    assert r.haslayer(uds.UDS_NR) and r[uds.UDS_NR].requestServiceId == 0x85
    assert r[uds.UDS_NR].negativeResponseCode == 0x11
    t.send(FUNCTIONAL, "0322f1a0cccccccc")                    # a DID it lacks: requestOutOfRange, unsent
    assert t.silent()
    t.send(FUNCTIONAL, "022701cccccccccc")                    # SecurityAccess: physical only
    assert t.silent()
    t.send(FUNCTIONAL, "0222f1cccccccccc")                    # a wrong length: that NRC is sent
    r = decoded(t.answer())
    assert r[uds.UDS_NR].requestServiceId == 0x22 and r[uds.UDS_NR].negativeResponseCode == 0x13


def test_a_functional_session_change_a_long_answer_and_the_keep_alive(tester):
    t, _ = tester
    t.send(FUNCTIONAL, "021003cccccccccc")                    # DiagnosticSessionControl extended
    r = decoded(t.answer())
    assert r.haslayer(uds.UDS_DSCPR) and r[uds.UDS_DSCPR].diagnosticSessionType == 0x03
    t.send(FUNCTIONAL, "02190acccccccccc")                    # ReadDTCInformation: supported DTCs
    payload = t.answer()                                      # segmented: FC sent on 0x7E0
    r = decoded(payload)
    records = r[uds.UDS_RDTCIPR].DTCAndStatusRecord
    assert r[uds.UDS_RDTCIPR].reportType == 0x0A and len(records) == (len(payload) - 3) // 4 > 1
    assert any((d.dtc.system, d.dtc.type, d.dtc.numeric_value_code) == (3, 0, 0x107) for d in records)   # U0107
    for _ in range(int(3 * S3_S / 0.3)):                      # 3 x S3 with the keep-alive alone
        t.send(FUNCTIONAL, "023e80cccccccccc")
        time.sleep(0.3)
    t.send(REQUEST, "0322f186cccccccc")                       # ReadDataByIdentifier active session
    r = decoded(t.answer())
    assert r[uds.UDS_RDBIPR].dataIdentifier == 0xF186 and bytes(r[uds.UDS_RDBIPR].payload) == b"\x03"
    time.sleep(2 * S3_S)                                      # nothing: S3 ends the session
    t.send(FUNCTIONAL, "0322f186cccccccc")
    r = decoded(t.answer())
    assert bytes(r[uds.UDS_RDBIPR].payload) == b"\x01"


def test_a_functional_first_frame_is_ignored_and_counted(tester):
    t, ecu = tester
    t.send(FUNCTIONAL, "100822f190f18601")                    # FF_DL 8 on 0x7DF: no flow control
    assert t.silent()
    t.send(FUNCTIONAL, "0322f186cccccccc")                    # the ECU serves the next request
    assert decoded(t.answer()).haslayer(uds.UDS_RDBIPR)
    assert ecu.stop(grace_s=30) == 0                           # SIGTERM: its clean stop
    summary = ecu.stderr()
    assert re.search(r"\bisotp 1\b", summary), summary        # the first frame, and nothing else
