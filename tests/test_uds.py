"""UDS: udsoncan's client against the ECU node (ISO-TP over a python-can virtual bus, the node
in a thread), and the server's timers and NRC order on a simulated clock."""

from __future__ import annotations

import json
import logging
import re
import threading
import tomllib
import uuid
from pathlib import Path

import can
import pytest
import udsoncan
from udsoncan.exceptions import NegativeResponseException

import dbc
from ecu import calibration
from ecu.diagnostics.dtc import CDTC, TFTOC, dtc_number
from ecu.node import STATE_LIMP_HOME, STATE_NORMAL, EcuCore, EcuNode
from ecu.diagnostics.uds import is_valid_response
from uds_tester import aes_cmac, secret_of, SECRET, key_of, nrc, raw, uds_client

from plant import units
from plant.node import PlantFrames, PlantSim
from plant.scenarios import get
from support import CODEC, make_core



def new_core(controller="bc", **overrides) -> EcuCore:
    return make_core(controller, {"uds.rng_seed": "7", **overrides})


class NodeThread:
    """An EcuNode on one end of a virtual bus, run in a thread; the test holds the other end."""

    def __init__(self, core: EcuCore):
        self.channel = channel = f"uds-{uuid.uuid4().hex}"
        self.ecu_bus = can.Bus(interface="virtual", channel=channel)
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.core = core
        self.node = EcuNode(self.ecu_bus, core)
        self.thread = threading.Thread(target=self.node.run, daemon=True)
        self.thread.start()

    def close(self):
        self.node.stop()
        self.thread.join(timeout=5)
        self.ecu_bus.shutdown()
        self.bus.shutdown()
        assert not self.thread.is_alive()


@pytest.fixture
def ecu():
    core = new_core()
    for _ in range(core.dtcs.config("P2135").confirm_count):   # a stored fault to read out
        core.dtcs.report("P2135", True)
    n = NodeThread(core)
    yield n
    n.close()


def test_identification_and_live_data(ecu):
    cal = ecu.core.cal
    with uds_client(ecu.bus) as client:
        values = client.read_data_by_identifier([0xF195, 0xF190, 0x0110, 0xF186]).service_data.values
        assert values[0xF195].startswith("ETC-ECU ")
        assert values[0xF190] == cal["uds"]["vin"] and len(values[0xF190]) == 17
        assert values[0x0110] == "bc".ljust(12)
        assert values[0xF186] == (1,)
        values = client.read_data_by_identifier([0x0100, 0x0101, 0x0102, 0x0103, 0x0104, 0x0105, 0x0107,
                                                 0x0111]).service_data.values
        assert values[0x0102] == (0,)                         # Init: no plant on this bus
        assert values[0x0103] == (0, 0, 1, 0xFF)              # no tracks in use, 1 active DTC, no limit
        assert values[0x0104] == (0,) * 7
        assert values[0x0107] == (2, 2, 2, 0, 0, 0)                # every stream NODATA, no frame unused
        assert values[0x0105] == (1200,)                      # nominal 12.00 V until ETC_SUPPLY
        k1, k2 = values[0x0111]
        assert k1 == pytest.approx(cal["bc"]["k1"]) and k2 == pytest.approx(cal["bc"]["k2"])


def test_sessions_and_tester_present(ecu):
    with uds_client(ecu.bus) as client:
        r = client.change_session(3)
        assert r.service_data.session_echo == 3
        assert r.service_data.p2_server_max == pytest.approx(0.050)
        assert r.service_data.p2_star_server_max == pytest.approx(5.0)
        assert client.read_data_by_identifier_first(0xF186) == (3,)
        client.tester_present()
        client.change_session(1)
        assert client.read_data_by_identifier_first(0xF186) == (1,)
        with pytest.raises(NegativeResponseException) as e:
            client.change_session(2)                         # programming: not supported
        assert nrc(e) == 0x12


def test_calibration_write_needs_extended_session_and_security(ecu):
    with uds_client(ecu.bus) as client:
        with pytest.raises(NegativeResponseException) as e:
            client.write_data_by_identifier(0x0120, (30.0, 90.0))
        assert nrc(e) == 0x7F                                 # serviceNotSupportedInActiveSession
        with pytest.raises(NegativeResponseException) as e:
            client.request_seed(1)
        assert nrc(e) == 0x7F
        client.change_session(3)
        with pytest.raises(NegativeResponseException) as e:
            client.write_data_by_identifier(0x0120, (30.0, 90.0))
        assert nrc(e) == 0x33                                 # securityAccessDenied
        client.unlock_security_access(1)
        client.write_data_by_identifier(0x0120, (30.0, 90.0))
        assert client.read_data_by_identifier_first(0x0111) == (30.0, 90.0)   # live at once
        assert (ecu.core.controller.k1, ecu.core.controller.k2) == (30.0, 90.0)
        assert client.read_data_by_identifier_first(0x0120) == (30.0, 90.0)
        for bad in ((0.0, 90.0), (301.0, 90.0), (30.0, 501.0), (float("nan"), 90.0)):   # A2L: 0.001-300, 0.001-500
            with pytest.raises(NegativeResponseException) as e:
                client.write_data_by_identifier(0x0120, bad)
            assert nrc(e) == 0x31                             # requestOutOfRange
        assert raw(client, bytes.fromhex("2e0120") + bytes(7)) == bytes.fromhex("7f2e13")
        with pytest.raises(NegativeResponseException) as e:   # PID gains: not the running law
            client.write_data_by_identifier(0x0121, (50.0, 500.0, 0.3))
        assert nrc(e) == 0x22                                 # conditionsNotCorrect
        with pytest.raises(NegativeResponseException) as e:
            client.write_data_by_identifier(0xF190, "1ETCEMU0000000002")
        assert nrc(e) == 0x31                                 # read-only identifier
        client.change_session(1)                              # a session change locks again
        client.change_session(3)
        with pytest.raises(NegativeResponseException) as e:
            client.write_data_by_identifier(0x0120, (31.0, 91.0))
        assert nrc(e) == 0x33


def test_wrong_keys_count_and_lock_out(ecu):
    with uds_client(ecu.bus) as client:
        client.change_session(3)
        for expected in (0x35, 0x35, 0x36):
            seed = int.from_bytes(client.request_seed(1).service_data.seed, "big")
            with pytest.raises(NegativeResponseException) as e:
                client.send_key(2, (key_of(seed) ^ 1).to_bytes(4, "big"))
            assert nrc(e) == expected
        with pytest.raises(NegativeResponseException) as e:
            client.request_seed(1)
        assert nrc(e) == 0x37                                 # requiredTimeDelayNotExpired


def test_read_dtcs_by_status_mask_and_clear(ecu):
    with uds_client(ecu.bus) as client:
        r = client.get_number_of_dtc_by_status_mask(CDTC)
        assert r.service_data.dtc_count == 1 and r.service_data.dtc_format == 0x00
        dtcs = client.get_dtc_by_status_mask(CDTC).service_data.dtcs
        assert [(d.id, d.status.get_byte_as_int()) for d in dtcs] == [(dtc_number("P2135"), 0xAF)]
        supported = client.get_supported_dtc().service_data.dtcs
        assert len(supported) == len(ecu.core.dtcs.codes) and dtc_number("U0107") in {d.id for d in supported}
        assert {d.status.get_byte_as_int() for d in supported if d.id != dtc_number("P2135")} == {0x50}
        with pytest.raises(NegativeResponseException) as e:
            client.clear_dtc(0x123456)
        assert nrc(e) == 0x31
        client.clear_dtc(0xFFFFFF)
        assert client.get_number_of_dtc_by_status_mask(0xFF).service_data.dtc_count == len(ecu.core.dtcs.codes)
        assert client.get_number_of_dtc_by_status_mask(CDTC).service_data.dtc_count == 0


def test_ecu_reset_keeps_the_dtc_memory(ecu):
    with uds_client(ecu.bus) as client:
        client.change_session(3)
        client.unlock_security_access(1)
        client.write_data_by_identifier(0x0120, (25.0, 80.0))
        r = client.ecu_reset(1)
        assert r.service_data.reset_type_echo == 1
        assert client.read_data_by_identifier_first(0xF186) == (1,)           # back in default
        dtcs = client.get_dtc_by_status_mask(CDTC).service_data.dtcs
        assert [d.id for d in dtcs] == [dtc_number("P2135")]
        status = dtcs[0].status.get_byte_as_int()
        assert status & CDTC and not status & TFTOC                         # a new operation cycle
        # ECUReset returns to the reference page: the written gains are undone
        bc = tomllib.loads(calibration.DEFAULT_PATH.read_text())["bc"]
        assert client.read_data_by_identifier_first(0x0111) == pytest.approx((bc["k1"], bc["k2"]), rel=1e-6)
        assert client.read_data_by_identifier_first(0x0102) == (0,)


def test_a_defect_in_the_control_step_leaves_the_node_running_in_limp_home(caplog):
    """An exception in the control step (here the controller's) must not end the node's loop:
    the safe command answers the frame at once, P0606 is confirmed and LimpHome latched, UDS
    still answers, and an ECUReset restarts a clean application (the DTC stays stored)."""
    core = new_core("pid")
    n = NodeThread(core)
    plant_bus = can.Bus(interface="virtual", channel=n.channel)
    sim = PlantSim(get("test1"), units.load(None).params, seed=0, dt=1e-3)
    tx, cmd_id, sts_id = PlantFrames(sim, CODEC, None), CODEC.spec(dbc.MOTOR_CMD).frame_id, CODEC.spec(dbc.STATUS).frame_id
    ticks = iter(range(sim.n_ticks))

    def tick() -> tuple[dict, int]:
        """One lockstep tick by hand: the plant's frames, then the ECU's command and state (None
        when the command came without a status frame)."""
        k = next(ticks)
        for msg in tx.encode(k):
            plant_bus.send(msg)
        state = None
        while True:
            m = plant_bus.recv(5.0)
            assert m is not None, f"no answer to tick {k}: the node's loop has ended"
            if m.arbitration_id == sts_id:
                state = CODEC.decode(sts_id, bytes(m.data))[1]["EcuState"]
            elif m.arbitration_id == cmd_id:
                cmd = CODEC.decode(cmd_id, bytes(m.data))[1]
                sim.command(cmd)
                sim.advance(1e-3)
                return cmd, state

    def boom(*args):
        raise ZeroDivisionError("a defect")

    try:
        for _ in range(50):
            cmd, state = tick()
        assert state == STATE_NORMAL and cmd["MotorEnable"] == 1
        core.controller.step = boom                    # the next step raises, as a defect would
        with caplog.at_level(logging.ERROR, logger="ecu.node.io"):
            cmd, state = tick()                        # the frame's answer: the safe command alone
            assert (cmd["MotorEnable"], cmd["DutyCycle_pct"], state) == (0, 0.0, None)
            for _ in range(20):
                cmd, state = tick()
                assert state == STATE_LIMP_HOME and cmd["MotorEnable"] == 0
        assert n.thread.is_alive() and core.faults.software == 1
        assert [r.exc_info[0] for r in caplog.records if r.exc_info] == [ZeroDivisionError]   # logged once
        with uds_client(n.bus) as client:
            dtcs = client.get_dtc_by_status_mask(CDTC).service_data.dtcs
            assert dtc_number("P0606") in [d.id for d in dtcs]
            client.ecu_reset(1)
        for _ in range(50):
            cmd, state = tick()
        assert state == STATE_NORMAL and cmd["MotorEnable"] == 1   # the reset's controller is clean
        assert core.dtcs.status("P0606") & CDTC and core.faults.software == 1
    finally:
        plant_bus.shutdown()
        n.close()


@pytest.mark.parametrize("name", ["sbcklf", "kf-stbc"])
def test_ecu_reset_restarts_a_fresh_primary_without_building_one_in_the_loop(name, monkeypatch):
    """The reset's controller is the reference page's, as a fresh build is (stepped side by side
    with one), and the reset builds none: a fuzzy gain map's build takes longer than P2."""
    import ecu.node.core as core_module
    from ecu.control.registry import make

    core = make_core(name)
    old = core.controller
    old.reset(0.3)
    for k in range(300):                      # the running controller's state moves on
        old.step(0.3 + 1e-4 * k, 0.5, 0.0, 0.0, 13.5)

    def no_build(*args, **kwargs):
        raise AssertionError("ECUReset built a controller in the control loop")
    monkeypatch.setattr(core_module, "make", no_build)
    assert core.diag_request(b"\x11\x01", 0.0) == b"\x51\x01"
    core.diag_sent(0.0)                       # the response is out: the reset runs
    monkeypatch.undo()
    new, fresh = core.controller, make(name, calibration.load(), 1e-3)
    assert new is not old
    new.reset(0.2)
    fresh.reset(0.2)
    for k in range(300):
        z, r = 0.2 + 2e-4 * k, 0.4 + 1e-4 * k
        assert new.step(z, r, 0.1, 0.0, 13.0) == fresh.step(z, r, 0.1, 0.0, 13.0)
    # and a second reset starts from the reference controller again, not from this run
    assert core.diag_request(b"\x11\x01", 0.0) == b"\x51\x01"
    core.diag_sent(0.0)
    again = core.controller
    assert again is not new
    again.reset(0.2)
    fresh = make(name, calibration.load(), 1e-3)
    fresh.reset(0.2)
    assert [again.step(0.2, 0.4, 0.0, 0.0, 13.0) for _ in range(50)] == \
        [fresh.step(0.2, 0.4, 0.0, 0.0, 13.0) for _ in range(50)]


def test_unknown_service_and_malformed_requests(ecu):
    with uds_client(ecu.bus) as client:
        assert raw(client, b"\x85\x01") == b"\x7f\x85\x11"
        assert raw(client, b"\x22\xf1") == b"\x7f\x22\x13"
        assert raw(client, b"\x22\x12\x34") == b"\x7f\x22\x31"
        assert raw(client, b"\x22\x12\x34\xf1\x90")[:3] == b"\x62\xf1\x90"    # the known one only
        assert raw(client, b"\x19\x05") == b"\x7f\x19\x12"
        assert raw(client, b"\x19\x02") == b"\x7f\x19\x13"
        assert raw(client, b"\x14\xff\xff") == b"\x7f\x14\x13"
        assert raw(client, b"\x11\x04") == b"\x7f\x11\x12"
        assert raw(client, b"\x3e\x01") == b"\x7f\x3e\x12"
        client.conn.send(b"\x3e\x80")                         # suppressPosRspMsgIndicationBit
        assert client.conn.wait_frame(timeout=0.5) is None


# -- the server on a simulated clock --------------------------------------------------------

def ask(core: EcuCore, hexreq: str, now: float = 0.0) -> str | None:
    req = bytes.fromhex(hexreq)
    resp = core.diag_request(req, now)
    assert is_valid_response(req, resp)
    if resp is not None:
        parsed = udsoncan.Response.from_payload(resp)
        assert parsed.valid, resp.hex()
    return None if resp is None else resp.hex()


def unlock(core: EcuCore, now: float = 0.0) -> None:
    seed = int(ask(core, "2701", now)[4:], 16)
    assert ask(core, "2702" + f"{key_of(seed):08x}", now) == "6702"


def test_the_readmes_security_algo_unlocks_an_ecu_on_the_development_key():
    # the README's udsoncan security_algo, run as written, against the ECU; and a key sniffed
    # with one seed is refused for the next seed (the old XOR-and-rotate key gave the secret away)
    import re

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text(encoding="utf-8")
    block = re.search(r"A udsoncan `security_algo` for it:\n\n```python\n(.*?)```", readme, re.S).group(1)
    names: dict = {}
    exec(block, names)
    core = new_core()
    ask(core, "1003")
    seed = bytes.fromhex(ask(core, "2701")[4:])
    sniffed = names["security_algo"](1, seed)
    assert ask(core, "2702" + sniffed.hex()) == "6702"
    core = make_core("bc", {"uds.rng_seed": "8"})
    ask(core, "1003")
    assert ask(core, "2701")[4:] != seed.hex()
    assert ask(core, "2702" + sniffed.hex()) == "7f2735"


def test_s3_timeout_returns_to_the_default_session_locked():
    core = new_core()
    ask(core, "1003", 0.0)
    unlock(core, 0.0)
    ask(core, "3e00", 4.9)                                   # keeps the session alive
    core.uds.tick(9.8)
    assert core.uds.session == 3 and core.uds.unlocked
    core.uds.tick(10.0)                                      # 5.1 s after the last request
    assert core.uds.session == 1 and not core.uds.unlocked
    assert ask(core, "22f186", 10.1) == "62f18601"


def test_security_delay_and_attempt_count_survive_a_reset():
    core = new_core()
    ask(core, "1003")
    for expected in ("7f2735", "7f2735", "7f2736"):
        ask(core, "2701", 1.0)
        assert ask(core, "270200000000", 1.0) == expected
    ask(core, "1003", 10.9)                                  # (S3 took it back to default meanwhile)
    assert ask(core, "2701", 10.9) == "7f2737"
    assert ask(core, "2701", 11.0).startswith("6701")        # 10 s after the third wrong key
    assert ask(core, "270200000000", 11.0) == "7f2735"       # the count started again
    for _ in range(2):
        ask(core, "2701", 11.0)
        ask(core, "270200000000", 11.0)
    assert ask(core, "1101", 12.0) == "5101"                 # a reset does not buy attempts
    ask(core, "1003", 12.0)
    ask(core, "1003", 21.9)
    assert ask(core, "2701", 21.9) == "7f2737"
    assert ask(core, "2701", 22.1).startswith("6701")


def test_seed_rules():
    core = new_core()
    ask(core, "1003")
    assert ask(core, "270201020304") == "7f2724"             # sendKey without a seed
    assert ask(core, "270101") == "7f2713"                   # requestSeed takes no data
    assert ask(core, "2703") == "7f2712"
    unlock(core)
    assert ask(core, "2701") == "670100000000"               # already unlocked: zero seed
    a, b = new_core(), new_core()                            # two ECU starts, rng_seed 7
    for c in (a, b):
        c.diag_request(b"\x10\x03", 0)
    assert a.diag_request(b"\x27\x01", 0) == b.diag_request(b"\x27\x01", 0)   # seeded per start
    # the README's algorithm on RFC 4493's key (2.4, Example 2's key): the tester's CMAC gives
    # the RFC's tag of its 16-byte message, and a key is the first 4 bytes of the tag of the seed
    rfc_key = bytes.fromhex("2b7e151628aed2a6abf7158809cf4f3c")
    assert aes_cmac(rfc_key, bytes.fromhex("6bc1bee22e409f96e93d7e117393172a")) == bytes.fromhex(
        "070a16b46b4d4144f79bdd9dd04a287c")
    assert key_of(0x12345678, rfc_key) == int.from_bytes(aes_cmac(rfc_key, b"\x12\x34\x56\x78")[:4], "big")
    assert len(SECRET) == 16
    assert ask(core, "1003") and ask(core, "2701")[:4] == "6701"
    assert SECRET != secret_of(vin="1ETCEMU0000000002")          # per ECU (VIN), per key


def test_suppressed_positive_responses():
    core = new_core()
    assert ask(core, "1083") is None and core.uds.session == 3
    assert ask(core, "3e80") is None
    assert ask(core, "1181") is None
    assert ask(core, "1003") == "5003003201f4"
    # SecurityAccess's sendKey (ISO 14229-1 lets its sub-function suppress too): the positive
    # response suppressed, every negative response still sent; a requestSeed that suppresses
    # its seed is refused (a flood of them would re-seed the ECU without a turn for the IDS)
    seed = int(ask(core, "2701")[4:], 16)
    assert ask(core, "2781") == "7f2712"
    assert ask(core, "2782" + f"{key_of(seed) ^ 1:08x}") == "7f2735"     # a wrong key: NRC
    seed = int(ask(core, "2701")[4:], 16)
    assert ask(core, "2782" + f"{key_of(seed):08x}") is None and core.uds.unlocked
    assert ask(core, "278101") == "7f2712"
    assert ask(core, "2783") == "7f2712"
    assert ask(core, "278200") == "7f2713"


def test_a_write_for_a_controller_not_running_is_conditions_not_correct_whatever_its_data():
    # ISO 14229-1's WriteDataByIdentifier order: conditionsNotCorrect (0x22) is checked before
    # requestOutOfRange (0x31) for the data record
    for running, other, running_bad, other_bad in (
            ("bc", "0121", "0120" "00000000" "42b40000", "ff800000" "42b40000" "3f800000"),   # kp -inf
            ("fuzzy-pid-ff", "0120", "0121" "ff800000" "42b40000" "3f800000", "00000000" "42b40000")):  # k1 0
        core = new_core(running)
        ask(core, "1003")
        unlock(core)
        assert ask(core, "2e" + other + other_bad) == "7f2e22", running
        assert ask(core, "2e" + running_bad) == "7f2e31", running     # the running law's range: 0x31
        assert ask(core, "2e" + other + "00") == "7f2e13", running     # the length still first


def test_clear_takes_the_2020_memory_selection_of_the_primary_memory():
    core = new_core()
    for _ in range(core.dtcs.config("P2135").confirm_count):
        core.dtcs.report("P2135", True)

    def stored() -> str:                                               # confirmed DTC records
        return ask(core, "190208")[6:]
    assert stored()[:6] == f"{dtc_number('P2135'):06x}"
    assert ask(core, "14ffffff01") == "7f1431"                         # a user-defined memory: none
    assert ask(core, "14ffffff0000") == "7f1413"
    assert stored()                                                    # nothing cleared
    assert ask(core, "14ffffff00") == "54"                             # MemorySelection 0x00: primary
    assert not stored()
    assert ask(core, "14ffffff") == "54"                               # and without it, as before


# -- functional addressing (ISO 14229-1:2013 7.5, Tables 5 and 7), on a simulated clock ------

def func(core: EcuCore, hexreq: str, now: float = 0.0) -> str | None:
    """The response to a functionally addressed request (None: none sent)."""
    resp = core.diag_request(bytes.fromhex(hexreq), now, functional=True)
    return None if resp is None else resp.hex()


def phys(core: EcuCore, hexreq: str, now: float = 0.0) -> str | None:
    resp = core.diag_request(bytes.fromhex(hexreq), now)
    return None if resp is None else resp.hex()


def test_functional_tester_present_with_and_without_the_suppress_bit():
    core = new_core()
    assert func(core, "3e80") is None
    assert func(core, "3e00") == "7e00"
    assert func(core, "3e") == "7f3e13"                       # a wrong length: still answered


def test_functional_requests_get_no_answer_for_the_nrcs_the_standard_silences():
    """Physically each of these is answered with its NRC; functionally with nothing: 0x11
    serviceNotSupported, 0x12 subFunctionNotSupported, 0x31 requestOutOfRange, 0x7F
    serviceNotSupportedInActiveSession (0x7E the server has no use for)."""
    for request, physical in (("8502", "7f8511"),             # ControlDTCSetting: not this server's
                              ("3101ff00", "7f3111"),         # RoutineControl: neither
                              ("1002", "7f1012"),             # programming session
                              ("1904", "7f1912"),
                              ("3e01", "7f3e12"),
                              ("22f1a0", "7f2231"),           # a DID this ECU lacks
                              ("14123456", "7f1431"),         # a DTC group it lacks
                              ("14ffffff01", "7f1431"),       # a memory it lacks
                              ("2e01201122334455667788", "7f2e7f")):   # default session
        assert phys(new_core(), request) == physical, request
        assert func(new_core(), request) is None, request
    core = new_core()                                         # other NRCs are sent
    assert func(core, "22f1") == "7f2213"
    assert func(core, "1101ff") == "7f1113"
    assert func(core, "14ffff") == "7f1413"


def test_functional_requests_are_served_as_physical_ones():
    core = new_core()
    for _ in range(core.dtcs.config("P2135").confirm_count):
        core.dtcs.report("P2135", True)
    p2135 = f"{dtc_number('P2135'):06x}"
    assert func(core, "1083") is None and core.uds.session == 3          # suppressed, performed
    assert func(core, "22f186f1a0") == "62f18603"                        # the DID it has
    stored = func(core, "190208")                                        # confirmed DTCs
    assert stored == phys(core, "190208") and stored[:4] == "5902" and stored[6:] == p2135 + "af"
    assert func(core, "14ffffff") == "54"
    assert len(func(core, "190208")) == 6                                # cleared: no record
    assert func(core, "1003") == "5003003201f4"
    old = core.controller
    assert func(core, "1101") == "5101"
    core.diag_sent(0.0)
    assert core.controller is not old and core.uds.session == 1          # the reset performed


def test_security_access_and_writes_are_physical_only():
    """Functionally addressed, SecurityAccess and WriteDataByIdentifier are services this server
    does not support: no answer, and nothing happens (no seed drawn, no attempt counted, no
    write), in any session, locked or not."""
    core, twin = new_core(), new_core()                        # rng_seed 7 both
    for c in (core, twin):
        assert phys(c, "1003") == "5003003201f4"
    assert func(core, "2701") is None
    for _ in range(5):
        assert func(core, "270200000000") is None
    assert core.uds.attempts == 0
    assert phys(core, "2701") == phys(twin, "2701")          # the functional one drew no seed
    unlock(core)
    assert core.uds.unlocked
    assert func(core, "2e0120" "41f00000" "42b40000") is None            # k1 30, k2 90
    assert (core.controller.k1, core.controller.k2) != (30.0, 90.0)
    assert phys(core, "2e0120" "41f00000" "42b40000") == "6e0120"
    assert (core.controller.k1, core.controller.k2) == (30.0, 90.0)


def test_a_functional_tester_present_keeps_the_session_alive():
    core = new_core()
    assert phys(core, "1003", 0.0) == "5003003201f4"
    unlock(core, 0.0)
    assert func(core, "3e80", 4.9) is None
    core.uds.tick(9.8)
    assert core.uds.session == 3 and core.uds.unlocked
    core.uds.tick(10.0)                                        # 5.1 s after it
    assert core.uds.session == 1 and not core.uds.unlocked


# -- the node on a FakeBus: what leaves the ECU, the NVM file ------------------------------

class FakeNode:
    """An EcuNode on a FakeBus and a FakeClock (tests/support.py): ``ask`` sends one request as
    an ISO-TP single frame and returns the payload of the single frame that answered (None)."""

    def __init__(self, monkeypatch, dtc_file=None, core: EcuCore | None = None):
        import ecu.node.io as io
        from support import FakeBus, FakeClock

        self.clock = FakeClock()
        monkeypatch.setattr(io, "time", self.clock)
        self.bus = FakeBus(self.clock)
        self.core = core if core is not None else new_core()
        self.node = EcuNode(self.bus, self.core, dtc_file=dtc_file)

    def ask(self, hexreq: str, can_id: int = 0x7E0) -> str | None:
        req = bytes.fromhex(hexreq)
        self.bus.sent.clear()
        self.bus.feed(can.Message(arbitration_id=can_id, is_extended_id=False,
                                  data=bytes((len(req),)) + req + b"\xcc" * (7 - len(req))))
        self.node._pass()
        assert {m.arbitration_id for _, m in self.bus.sent} <= {0x7E8}
        answers = [bytes(m.data) for _, m in self.bus.sent if m.arbitration_id == 0x7E8]
        if not answers:
            return None
        assert len(answers) == 1 and answers[0][0] >> 4 == 0      # one single frame (ISO 15765-2)
        return answers[0][1:1 + answers[0][0]].hex()


def test_a_wrong_key_reaches_the_nvm_file_at_once_so_a_power_cut_buys_no_attempts(tmp_path, monkeypatch):
    """ISO 14229-1: the attempt count and the delay must not be bypassable by a power cycle. The
    node is dropped without close() (SIGKILL); each wrong key must be in the file by then."""
    path = tmp_path / "dtc.json"
    ecu = FakeNode(monkeypatch, path)
    assert ecu.ask("1003").startswith("5003")
    for wrong, expected in enumerate(("7f2735", "7f2735", "7f2736"), start=1):
        assert ecu.ask("2701").startswith("6701")
        assert ecu.ask("270200000001") == expected
        assert json.loads(path.read_text())["security_attempts"] == wrong
    assert ecu.ask("2701") == "7f2737"
    ecu.clock.t += 1.5                                        # the reviewer's repro waited 1.5 s
    ecu.node._pass()
    # power-up on the same file (no throttle body: its start-up deadline beyond this test's 10 s)
    again = FakeNode(monkeypatch, path, new_core(**{"safety.tps_startup_s": "60"}))
    assert again.ask("1003").startswith("5003")
    assert again.ask("2701") == "7f2737"                      # the delay runs again after power-up
    again.clock.t += 10.1
    assert again.ask("1003").startswith("5003")               # (S3 ended the session meanwhile)
    assert again.ask("2701").startswith("6701")               # and ends after 10 s
    again.node._pass()
    assert json.loads(path.read_text())["security_attempts"] == 0


def test_a_dtc_file_that_is_no_dtc_memory_is_refused_and_kept(tmp_path, monkeypatch):
    """ecu --dtc-file results.json (any file that is not a DTC memory image) warned, started with
    an empty memory and then wrote that memory over the file: the user's file was gone."""
    from dbc.cli import UsageError

    for name, text, needle in (("results.json", '[{"controller": "pid"}]\n', "not a DTC memory image (format 1)"),
                               ("notes.json", "not json\n", "cannot read DTC memory"),
                               ("binary.json", b"\xff\xfe\x00", "cannot read DTC memory"),
                               # (a JSON null was taken for an empty memory and written over; an
                               # infinite count was an OverflowError's traceback)
                               ("null.json", "null\n", "not a DTC memory image (format 1)"),
                               ("inf.json", '{"format": 1, "dtcs": {"P0122": {"status": 1e400}}}',
                                "P0122 status must be a whole number 0..255, got inf"),
                               ("negative.json", '{"format": 1, "dtcs": {"P0122": {"aging": -3}}}',
                                "P0122 aging must be a whole number >= 0, got -3"),
                               ("attempts.json", '{"format": 1, "dtcs": {}, "security_attempts": 1e400}',
                                "security_attempts must be a whole number >= 0, got inf")):
        path = tmp_path / name
        (path.write_bytes if isinstance(text, bytes) else path.write_text)(text)
        with pytest.raises(UsageError, match=re.escape(needle)) as err:
            FakeNode(monkeypatch, path)
        assert str(path) in str(err.value) and "not written over" in str(err.value)
        assert (path.read_bytes() if isinstance(text, bytes) else path.read_text()) == text
    empty = tmp_path / "new.json"                             # made for it (touch): an empty memory
    empty.write_text("")
    ecu = FakeNode(monkeypatch, empty)
    ecu.node.close()
    assert json.loads(empty.read_text())["format"] == 1


def test_the_ecu_reset_response_leaves_the_ecu_before_the_application_restarts(monkeypatch):
    """ISO 14229-1 ECUReset: the positive response is sent before the reset is performed (it is
    due within P2server, and the application's restart takes 16-69 ms with sbcklf)."""
    ecu = FakeNode(monkeypatch)
    core, events = ecu.core, []
    restart, send = core._init_application, ecu.bus.send
    monkeypatch.setattr(core, "_init_application", lambda: (events.append("restart"), restart()))
    monkeypatch.setattr(ecu.bus, "send", lambda msg, timeout=None: (events.append(bytes(msg.data)), send(msg)))
    old = core.controller
    assert ecu.ask("1101") == "5101"
    assert events == [bytes.fromhex("025101cccccccccc"), "restart"]     # ISO-TP single frame, 0xCC padding
    assert core.controller is not old                                   # the reset was performed


def test_an_ecu_reset_is_answered_first_and_performed_once_the_answer_is_out():
    core = new_core()
    old = core.controller
    assert ask(core, "1003") == "5003003201f4"
    assert ask(core, "1101") == "5101"
    assert core.controller is old and core.uds.session == 3            # not yet: the answer first
    core.diag_sent(0.0)
    assert core.controller is not old and core.uds.session == 1
    core.diag_sent(0.0)                                                # once only
    assert core.uds.session == 1
    old = core.controller
    assert ask(core, "1003") == "5003003201f4"
    assert ask(core, "1181") is None                                   # suppressed: performed all the same
    assert ask(core, "22f186") == "62f18601"     # a caller that never said the answer went: before the next
    assert core.controller is not old


def test_first_frames_iso_15765_2_has_the_receiver_ignore_are_ignored_and_counted(monkeypatch):
    """On classic CAN (normal addressing) a receiver ignores a first frame with FF_DL below 8 (a
    single frame carries it) and one using the 32-bit escape for FF_DL up to 4095: no flow
    control, no reception started, the next request served as if it had not come."""
    from ecu.node import DiagLink

    sent = []
    link = DiagLink(sent.append, 0x7E0, 0x7E8)

    def feed(hexdata: str) -> list[bytes]:
        link.feed(can.Message(arbitration_id=0x7E0, is_extended_id=False, data=bytes.fromhex(hexdata)))
        return link.process()
    for ff in ("100622f190cccccc",                 # FF_DL 6
               "100722f190f186cc",                 # FF_DL 7
               "10000000000822f1",                 # escape, FF_DL 8
               "100000000fff22f1"):                # escape, FF_DL 4095
        assert feed(ff) == [] and sent == [] and not link.receiving, ff
    assert link.errors == 4
    assert feed("1008" "22f190f18601") == []                                # FF_DL 8: taken
    assert [bytes(m.data[:3]) for m in sent] == [b"\x30\x00\x00"]          # FC: ContinueToSend, BS 0, STmin 0
    assert feed("210001cccccccccc") == [bytes.fromhex("22f190f186010001")]
    assert feed("0322f190cccccccc") == [bytes.fromhex("22f190")] and link.errors == 4
    ecu = FakeNode(monkeypatch)                  # the node counts them with its ISO-TP errors
    ecu.bus.feed(can.Message(arbitration_id=0x7E0, is_extended_id=False, data=bytes.fromhex("100622f190cccccc")))
    ecu.node._pass()
    assert ecu.bus.sent == [] and ecu.core.faults.isotp == 1


def test_did_0104_carries_the_iso_tp_errors_of_the_diagnostic_link(monkeypatch):
    """Four ISO-TP errors on the physical request ID, each one by ISO 15765-2: a consecutive
    frame and a flow control frame while nothing is under way, a segmented request whose
    consecutive frame has sequence number 2 after its first frame (1 expected), and a first
    frame with FF_DL 6 (a single frame carries it). DID 0x0104's seventh uint16 (big-endian,
    decoded here with struct from the response's bytes, reassembled from its frames) counts
    them; its six receive counters before it stay 0; the link serves on."""
    import struct

    ecu = FakeNode(monkeypatch)

    def did_0104() -> tuple:
        ecu.bus.sent.clear()
        ecu.bus.feed(can.Message(arbitration_id=0x7E0, is_extended_id=False, data=bytes.fromhex("03220104cccccccc")))
        ecu.node._pass()
        reply = segmented_answer(ecu)                 # 17 bytes: a first frame and two consecutive
        assert reply[:3] == b"\x62\x01\x04" and len(reply) == 3 + 7 * 2, reply.hex()
        return struct.unpack(">7H", reply[3:])
    assert did_0104() == (0,) * 7
    for hexdata in ("210001cccccccccc",            # CF, nothing being received
                    "300000cccccccccc",            # FC, nothing being sent
                    "100822f190f18601",            # FF_DL 8 (the ECU's flow control answers it) ...
                    "2201cccccccccccc",            # ... then SN 2, not 1
                    "100622f190cccccc"):           # FF_DL 6
        ecu.bus.feed(can.Message(arbitration_id=0x7E0, is_extended_id=False, data=bytes.fromhex(hexdata)))
        ecu.node._pass()
    assert not ecu.node.diag.busy
    assert did_0104() == (0, 0, 0, 0, 0, 0, 4)
    assert ecu.ask("22f186") == "62f18601"        # the link serves on
    assert did_0104()[6] == 4



# -- ISO 15765-2 flow control, frame by frame (the ECU's ISO-TP timers on a simulated clock) ----

class IsoTpPeer:
    """The ECU's DiagLink (0x7E0 -> 0x7E8) and a tester's raw frames, can-isotp's timers
    (N_Bs, N_Cr, STmin) on a clock the test advances. The ECU's frames on 0x7E8 are reassembled
    by scapy's ISO-TP message builder, an independent decoder."""

    N_BS = 1.0                                     # ISO 15765-2 N_Bs timeout (s)

    def __init__(self, monkeypatch):
        import isotp.tools
        from ecu.node import DiagLink

        class Clock:
            t = 0.0

            def perf_counter_ns(self):
                return int(self.t * 1e9)
        self.clock = Clock()
        monkeypatch.setattr(isotp.tools, "time", self.clock)
        self.out: list[tuple[float, bytes]] = []
        self.link = DiagLink(lambda m: self.out.append((self.clock.t, bytes(m.data))), 0x7E0, 0x7E8)
        self.requests: list[bytes] = []

    def frame(self, hexdata: str) -> None:
        self.link.feed(can.Message(arbitration_id=0x7E0, is_extended_id=False, data=bytes.fromhex(hexdata)))
        self.requests += self.link.process()

    def advance(self, seconds: float, step: float = 0.0005) -> None:
        end = self.clock.t + seconds
        while self.clock.t < end - 1e-12:
            self.clock.t = min(end, self.clock.t + step)
            self.requests += self.link.process()

    def answer(self) -> bytes | None:
        """The ECU's message on 0x7E8 reassembled from its frames (scapy), None if incomplete."""
        from scapy.contrib.isotp.isotp_utils import ISOTPMessageBuilder
        from scapy.layers.can import CAN

        builder = ISOTPMessageBuilder(use_ext_address=False)
        for _, data in self.out:
            builder.feed(CAN(identifier=0x7E8, data=data))
        msg = builder.pop()
        return None if msg is None else bytes(msg.data)


RESPONSE_20 = bytes(range(0x62, 0x62 + 20))     # a first frame and two consecutive frames


def test_flow_control_wait_frames_restart_n_bs_and_the_response_goes_on(monkeypatch):
    """ISO 15765-2 (9.6.5.1, FlowStatus WAIT): a sender receiving FC.WAIT keeps waiting for the
    next flow control and restarts its N_Bs timer; N_WFTmax limits the receiver, which sends
    the WAITs. A tester that sends WAIT every 0.8 s (within N_Bs, 1 s) three times and then
    ContinueToSend gets the whole response, and a conforming WAIT is no protocol error. N_Bs
    still runs after a WAIT: no flow control for more than 1 s then ends the transfer."""
    peer = IsoTpPeer(monkeypatch)
    peer.link.send(RESPONSE_20)
    assert [d[0] >> 4 for _, d in peer.out] == [1]                 # the first frame
    for _ in range(3):
        peer.advance(0.8)
        peer.frame("310000cccccccccc")                             # FC.WAIT
        assert peer.link.sending
    peer.advance(0.8)
    peer.frame("300000cccccccccc")                                 # FC.CTS, BS 0, STmin 0
    peer.advance(0.01)
    assert peer.answer() == RESPONSE_20 and not peer.link.sending
    assert peer.link.errors == 0
    again = IsoTpPeer(monkeypatch)
    again.link.send(RESPONSE_20)
    again.advance(0.5)
    again.frame("310000cccccccccc")
    again.advance(IsoTpPeer.N_BS + 0.01)                           # N_Bs from the WAIT: over
    assert not again.link.sending and again.link.errors == 1
    again.frame("300000cccccccccc")                                # too late: nothing more sent
    again.advance(0.01)
    assert len(again.out) == 1 and again.answer() is None



@pytest.mark.parametrize("stmin", [0x80, 0xF0, 0xFA, 0xFF])
def test_a_reserved_stmin_is_taken_as_127_ms(monkeypatch, stmin):
    """ISO 15765-2 (9.6.5, STmin): 0x00-0x7F are 0-127 ms, 0xF1-0xF9 100-900 us, the rest
    reserved; a sender receiving a reserved STmin uses the longest, 0x7F (127 ms), for the
    transfer. The ECU's consecutive frames then come at least 127 ms apart, and all of them."""
    peer = IsoTpPeer(monkeypatch)
    peer.link.send(RESPONSE_20)
    peer.frame(f"3000{stmin:02x}cccccccccc")
    peer.advance(0.5, step=0.001)
    assert peer.answer() == RESPONSE_20, [d.hex() for _, d in peer.out]
    cf_times = [t for t, d in peer.out if d[0] >> 4 == 2]
    assert len(cf_times) == 2 and cf_times[1] - cf_times[0] >= 0.127 - 1e-9, cf_times
    assert peer.link.errors == 0



@pytest.mark.parametrize("fs", [0x3, 0x7, 0xF])
def test_a_reserved_flow_status_aborts_the_segmented_response(monkeypatch, fs):
    """ISO 15765-2 (9.6.5, FlowStatus): 0 ContinueToSend, 1 WAIT, 2 Overflow, 3-F reserved; a
    flow control with a reserved FS aborts the transmission (N_INVALID_FS) at once: no
    consecutive frame follows it, not even after a ContinueToSend that comes next, and the
    link is free for the next request (counted as an ISO-TP error)."""
    peer = IsoTpPeer(monkeypatch)
    peer.link.send(RESPONSE_20)
    peer.frame(f"3{fs:x}0000cccccccccc")
    peer.advance(0.01)
    assert not peer.link.sending and peer.link.errors == 1
    peer.frame("300000cccccccccc")
    peer.advance(0.01)
    assert [d[0] >> 4 for _, d in peer.out] == [1]                 # the first frame only
    peer.frame("023e00cccccccccc")
    assert peer.requests == [b"\x3e\x00"]


@pytest.mark.parametrize("stray", ["300000cccccccccc",        # ContinueToSend, STmin 0
                                   "310000cccccccccc",        # WAIT
                                   "320000cccccccccc",        # Overflow
                                   "330000cccccccccc"])       # reserved FlowStatus
def test_a_flow_control_the_sender_does_not_await_is_ignored(monkeypatch, stray):
    """ISO 15765-2:2016 9.8.3 (Table 18, unexpected N_PDU arrival), a node whose segmented
    transmission is in progress: a flow control "if awaited, process it; otherwise ignore it".
    The ECU awaits one after its first frame and after each block of BS consecutive frames
    only. Mid-block (here BS 0, STmin 20 ms: one flow control for the whole message) a stray
    one, a tester's duplicate or another tester's, neither changes the pace the receiver asked
    for nor stops the response (can-isotp 2.0.7 took every flow control while sending: an
    Overflow or WAIT stopped the response after its first consecutive frame, a ContinueToSend
    with STmin 0 sent the rest back to back). Counted as an ISO-TP error; the message arrives
    whole (scapy's builder), its consecutive frames 20 ms apart."""
    peer = IsoTpPeer(monkeypatch)
    payload = bytes(range(0x62, 0x62 + 60))           # a first frame and 8 consecutive frames
    peer.link.send(payload)
    peer.frame("300014cccccccccc")                      # BS 0, STmin 20 ms
    peer.advance(0.025)                                # one consecutive frame out, the next due
    assert [d[0] >> 4 for _, d in peer.out] == [1, 2]
    peer.frame(stray)
    peer.advance(0.3)
    cfs = [t for t, d in peer.out if d[0] >> 4 == 2]
    assert len(cfs) == 8 and peer.answer() == payload, stray
    assert min(b - a for a, b in zip(cfs, cfs[1:])) >= 0.020 - 1e-9
    assert peer.link.errors == 1 and not peer.link.sending



def test_a_single_frame_with_sf_dl_0_and_a_short_first_frame_are_ignored_on_classic_can(monkeypatch):
    """ISO 15765-2 on classic CAN (CAN_DL at most 8, normal addressing): SF_DL 0 is reserved
    there (the escape to a length byte is CAN FD's, CAN_DL over 8) and a single frame with it is
    ignored; a first frame uses the whole frame, CAN_DL 8, and one with a shorter CAN_DL is
    ignored (the Linux kernel's isotp.c does both: ``if (!len ...) return 1`` for the single
    frame, ``cf->len != padlen(cf->len)`` for the first frame). As the functional request ID
    already has it for SF_DL 0: no request, no flow control, counted; the next request served."""
    peer = IsoTpPeer(monkeypatch)
    peer.frame("00023e00cccccccc")                 # SF_DL 0, a CAN FD escape length 2: 3E 00
    peer.frame("0003223e00cccccc")
    peer.frame("100a2e01204142")                   # FF_DL 10 in a 7-byte frame
    peer.advance(0.01)
    assert peer.requests == [] and peer.out == [] and not peer.link.receiving
    assert peer.link.errors == 3
    peer.frame("100a2e0120414243")                 # the same first frame, CAN_DL 8: taken
    assert [d[:3] for _, d in peer.out] == [b"\x30\x00\x00"]
    peer.frame("2144454647cccccc")
    assert peer.requests == [bytes.fromhex("2e012041424344454647")] and peer.link.errors == 3



@pytest.mark.parametrize("junk", ["",                          # an empty frame
                                  "40112233cccccccc",          # N_PCI type 4: reserved
                                  "f0",                        # type F
                                  "0722f190",                  # SF_DL 7 in a 4-byte frame
                                  "30", "3000",                # a flow control without BS, STmin
                                  "330000cccccccccc",          # a flow control, FS reserved
                                  "300080cccccccccc"])         # a flow control, STmin reserved
def test_a_frame_the_receiver_ignores_leaves_a_segmented_request_under_way(monkeypatch, junk):
    """ISO 15765-2: a frame of an unknown N_PCI type, one too short for its N_PCI, a single
    frame whose SF_DL is beyond the frame are ignored, and a flow control concerns a sender
    only: while the ECU receives a segmented request none of them ends the reception
    (can-isotp 2.0.7 ends it on any frame it cannot parse). The request completes with its
    remaining consecutive frames; the frame is counted."""
    peer = IsoTpPeer(monkeypatch)
    peer.frame("100c2e0120414243")                 # FF_DL 12: a first and a consecutive frame
    assert [d[:3] for _, d in peer.out] == [b"\x30\x00\x00"]
    peer.frame(junk)
    assert peer.link.receiving and peer.link.errors == 1, junk
    peer.frame("21444546474849cc")
    assert peer.requests == [bytes.fromhex("2e0120414243444546474849")], junk
    assert len(peer.out) == 1 and peer.link.errors == 1


@pytest.mark.parametrize("short", ["2144454647",            # CAN_DL 5, 8 bytes still to come
                                   "21444546474849",        # CAN_DL 7: one byte short of a full CF
                                   "2144"])                 # CAN_DL 2
def test_a_consecutive_frame_shorter_than_the_first_frame_is_ignored_unless_it_ends_the_message(
        monkeypatch, short):
    """ISO 15765-2:2016 (RX_DL from the first frame's CAN_DL): every consecutive frame but the
    last has the first frame's CAN_DL, 8 on classic CAN; a shorter one that does not carry the
    rest of the message is ignored, as the Linux kernel's isotp and scapy's ISOTPSoftSocket do
    (``cf->len < ll_dl`` with more than a frame's data to come). can-isotp 2.0.7 takes its
    RX_DL as max(8, CAN_DL), so it took the short frame and put the next frames' bytes at the
    wrong offsets: a 2E write got data the tester never sent. Here the short frame is ignored
    and counted, and the message completes with the right consecutive frames."""
    peer = IsoTpPeer(monkeypatch)
    want = bytes.fromhex("2e0120" "414243" "44454647484950" "51525354555657")   # FF_DL 20
    peer.frame("10142e0120414243")
    peer.frame(short)
    assert peer.link.receiving and peer.link.errors == 1 and peer.requests == []
    peer.frame("2144454647484950")
    peer.frame("2251525354555657")
    assert peer.requests == [want] and peer.link.errors == 1


def test_a_short_last_consecutive_frame_that_carries_the_rest_is_taken(monkeypatch):
    """The last consecutive frame may be shorter than the first frame (no padding): taken."""
    peer = IsoTpPeer(monkeypatch)
    peer.frame("100c2e0120414243")
    peer.frame("21444546474849")                   # CAN_DL 7: the 6 bytes left
    assert peer.requests == [bytes.fromhex("2e0120414243444546474849")] and peer.link.errors == 0


# -- functional addressing on the node: 0x7DF in, single frames only, answers on 0x7E8 --------

def test_a_functional_request_is_answered_on_the_physical_response_id(monkeypatch):
    ecu = FakeNode(monkeypatch)
    assert ecu.ask("3e00", 0x7DF) == "7e00"
    assert ecu.bus.sent[0][1].data == bytes.fromhex("027e00cccccccccc")        # on 0x7E8, padded
    assert ecu.ask("3e80", 0x7DF) is None
    assert ecu.ask("8502", 0x7DF) is None                     # not supported: silent functionally
    assert ecu.ask("8502") == "7f8511"                        # physically: serviceNotSupported
    assert ecu.ask("22f186", 0x7DF) == "62f18601"
    assert ecu.core.faults.isotp == 0


def test_functional_frames_other_than_single_frames_are_ignored_and_counted(monkeypatch):
    """ISO 15765-2: functional addressing is for single frames only. A first frame on 0x7DF
    gets no flow control and starts no reception; consecutive and flow control frames, a
    single frame with SF_DL 0 or longer than its frame, an empty frame: ignored, each counted."""
    ecu = FakeNode(monkeypatch)
    for n, hexdata in enumerate(("100822f190f18601",        # first frame, FF_DL 8
                                 "210001cccccccccc",        # consecutive frame
                                 "300000cccccccccc",        # flow control
                                 "003e00cccccccccc",        # SF_DL 0
                                 "073e00",                  # SF_DL 7 in a 3-byte frame
                                 ""), start=1):
        ecu.bus.feed(can.Message(arbitration_id=0x7DF, is_extended_id=False, data=bytes.fromhex(hexdata)))
        ecu.node._pass()
        assert ecu.bus.sent == [] and not ecu.node.diag.receiving, hexdata
        assert ecu.core.faults.isotp == n, hexdata
    assert ecu.ask("22f186", 0x7DF) == "62f18601"             # the next request served
    assert ecu.core.faults.isotp == 6


def segmented_answer(ecu: FakeNode, fc_id: int = 0x7E0) -> bytes:
    """The ECU's segmented answer now starting on 0x7E8: the first frame, the tester's flow
    control (ContinueToSend, BS 0, STmin 0) on ``fc_id``, the consecutive frames reassembled."""
    first = [bytes(m.data) for _, m in ecu.bus.sent if m.arbitration_id == 0x7E8]
    assert len(first) == 1 and first[0][0] >> 4 == 1, first
    total = (first[0][0] & 0x0F) << 8 | first[0][1]
    data = first[0][2:]
    ecu.bus.sent.clear()
    ecu.bus.feed(can.Message(arbitration_id=fc_id, is_extended_id=False, data=bytes.fromhex("300000cccccccccc")))
    for _ in range(50):                                         # (1 ms of the clock a pass)
        ecu.node._pass()
        if not ecu.node.diag.busy:
            break
    frames = [bytes(m.data) for _, m in ecu.bus.sent if m.arbitration_id == 0x7E8]
    for sn, cf in enumerate(frames, start=1):
        assert cf[0] == 0x20 | (sn & 0x0F), frames
        data += cf[1:]
    return data[:total]


def test_a_long_answer_to_a_functional_request_is_segmented_and_the_testers_flow_control_comes_on_0x7e0(monkeypatch):
    ecu = FakeNode(monkeypatch)
    ecu.bus.feed(can.Message(arbitration_id=0x7DF, is_extended_id=False, data=bytes.fromhex("02190acccccccccc")))
    ecu.node._pass()
    functional = segmented_answer(ecu)
    twin = FakeNode(monkeypatch)                               # the same request, physically
    twin.bus.feed(can.Message(arbitration_id=0x7E0, is_extended_id=False, data=bytes.fromhex("02190acccccccccc")))
    twin.node._pass()
    assert functional == segmented_answer(twin)
    assert functional[:2] == b"\x59\x0a" and len(functional) > 7 and (len(functional) - 3) % 4 == 0
    assert dtc_number("U0107").to_bytes(3, "big") in functional
    assert ecu.core.faults.isotp == 0 and not ecu.node.diag.busy


def test_while_a_segmented_answer_is_under_way_only_the_functional_keep_alive_is_served(monkeypatch):
    """The link has one response ID: a functional request that comes during a segmented
    exchange is not served (counted), but for TesterPresent with the suppress bit (3E 80),
    which needs no answer: it keeps the session alive (S3) as ever."""
    ecu = FakeNode(monkeypatch)
    assert ecu.ask("1003").startswith("5003")
    ecu.bus.sent.clear()
    start = ecu.clock.t
    ecu.clock.t += 4.0
    ecu.bus.feed(can.Message(arbitration_id=0x7E0, is_extended_id=False, data=bytes.fromhex("02190acccccccccc")))
    ecu.node._pass()
    assert ecu.node.diag.sending                               # first frame out, waiting for FC
    ecu.clock.t = start + 4.9
    for hexdata in ("0322f186cccccccc", "023e00cccccccccc", "023e80cccccccccc"):
        ecu.bus.feed(can.Message(arbitration_id=0x7DF, is_extended_id=False, data=bytes.fromhex(hexdata)))
        ecu.node._pass()
    assert [m for _, m in ecu.bus.sent if m.data[0] >> 4 != 1] == []      # nothing but the first frame
    assert ecu.core.faults.isotp == 2                          # the two that were not served
    answer = segmented_answer(ecu)
    assert answer[:2] == b"\x59\x0a"
    ecu.core.uds.tick(start + 9.8)                             # 4.9 s after the keep-alive
    assert ecu.core.uds.session == 3
    ecu.core.uds.tick(start + 10.0)
    assert ecu.core.uds.session == 1


def test_s3_does_not_run_out_while_a_segmented_response_is_still_on_the_link(monkeypatch):
    """ISO 14229-2, S3server: the timer is stopped when a request comes and started again when
    its final response has been sent (the transport's confirmation), not while the response is
    still being transmitted. A tester in the extended session asks for a segmented answer
    (19 0A) and holds it with FC.WAIT (each within N_Bs, ISO 15765-2) for 6.3 s, longer than
    S3 (5 s), then takes it; its next request, 10 ms after the last frame, still finds the
    extended session (DID 0xF186 = 0x03), and S3 then runs from the end of that answer."""
    import isotp.tools

    ecu = FakeNode(monkeypatch)
    clock = ecu.clock

    class IsoTpClock:                                    # can-isotp's timers on the same clock
        def perf_counter_ns(self):
            return int(clock.t * 1e9)
    monkeypatch.setattr(isotp.tools, "time", IsoTpClock())
    assert ecu.ask("1003") == "5003003201f4"
    ecu.bus.sent.clear()
    ecu.bus.feed(can.Message(arbitration_id=0x7E0, is_extended_id=False, data=bytes.fromhex("02190acccccccccc")))
    ecu.node._pass()
    start = clock.t
    for _ in range(7):                                   # FC.WAIT every 0.9 s: 6.3 s in all
        for _ in range(900):
            ecu.node._pass()                             # (1 ms of the clock a pass, no frame)
        ecu.bus.feed(can.Message(arbitration_id=0x7E0, is_extended_id=False, data=bytes.fromhex("310000cccccccccc")))
        ecu.node._pass()
        assert ecu.node.diag.sending
    assert clock.t - start > 6.0
    answer = segmented_answer(ecu)
    assert answer[:2] == b"\x59\x0a" and ecu.core.faults.isotp == 0
    done = clock.t
    clock.t += 0.01
    assert ecu.ask("22f186") == "62f18603"               # still extended
    ecu.core.uds.tick(done + 0.01 + 4.9)
    assert ecu.core.uds.session == 3
    ecu.core.uds.tick(done + 0.01 + 5.1)                 # 5.1 s after that request: S3 over
    assert ecu.core.uds.session == 1


@pytest.mark.parametrize("request_, response, valid", [
    ("3e00", "7e00", True), ("3e00", "7e", False), ("3e00", "7e01", False),       # echo of the sub-function
    ("1083", "5003003201f4", True), ("1003", "5001003201f4", False),          # ... without bit 7
    ("1101", "5101", True), ("2701", "6701aabbccdd", True), ("2701", "6702aabbccdd", False),
    ("22f186", "62f18601", True), ("22f186", "62f18701", False), ("22f186", "62", False),   # the DID
    ("2ef19041", "6ef190", True), ("2ef19041", "6e", False),
    ("14ffffff", "54", True), ("1902ff", "5902ff", True), ("1902ff", "5903ff", False),
    ("3e00", "7f3e12", True), ("3e00", "7f1012", False), ("3e00", "7f3e99", False),  # 0x99: no such NRC
])
def test_a_valid_answer_is_told_by_iso_14229s_rules(request_, response, valid):
    """is_valid_response, which the fuzz tests rely on, against hand-written ISO 14229-1 cases:
    SID + 0x40, the echo of the sub-function or data identifier, 7F SID NRC."""
    assert is_valid_response(bytes.fromhex(request_), bytes.fromhex(response)) is valid
