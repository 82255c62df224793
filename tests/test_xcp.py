"""The XCP slave core (no bus): commands and their standard errors, seed & key, calibration
pages and their semantics, DAQ allocation limits and DTO layout, hypothesis on malformed input,
and the generated A2L read by an independent parser (pya2l) whose every address reads back,
through UPLOAD, the value the ECU uses.

Expected values are hand-computed from the standard's tables, ecu/calibration.toml (read with
tomllib) and HMAC-SHA256, never taken from the code under test."""

from __future__ import annotations

import copy
import math
import struct
import tomllib
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

import dbc
from ecu import calibration
from ecu.diagnostics import dids
from ecu.control.registry import make
from ecu.node import EcuCore
from ecu.node.builder import ControllerBuilder

from support import (CODEC, XCP_SECRET as SECRET, address_of, clear_building_nothing, cmd, connect_unlocked,
                     download, make_core, u32)

TOML = tomllib.loads(Path(calibration.DEFAULT_PATH).read_text())
ROOT = Path(__file__).resolve().parents[1]

CAL_BASE = 0x10000
K1_REF = TOML["bc"]["k1"]            # the packaged calibration's bc.k1


def new_core(controller="bc", monkeypatch=None, **over):
    return make_core(controller, {"xcp.rng_seed": "7", **over})


class SharedBuilder(ControllerBuilder):
    """The module's one ControllerBuilder, its worker process spawned at the first build and kept
    for every later test's (spawning one per test, a fresh interpreter importing the ECU, cost
    each building test about 2 s). The worker keeps nothing between tasks (each task carries its
    build function, names, calibration and dt), so a test's builds are what they would be on a
    worker of its own. ``close()``, as a test or the fixtures call it, forgets the build under way
    (what closing a worker does to it); :meth:`shutdown` ends the worker, at the module's end."""

    def close(self) -> None:
        self.cancel()

    def shutdown(self) -> None:
        super().close()


@pytest.fixture(scope="module")
def builder():
    shared = SharedBuilder()
    yield shared
    shared.shutdown()


@pytest.fixture
def core(monkeypatch, builder):
    monkeypatch.setenv("ETC_XCP_SECRET", SECRET.decode())
    core = new_core()
    core.builder = builder                # (its own was never started: nothing to end)
    yield core
    core.builder.close()                  # a build under way forgotten (or a test's own builder's)


def u16(v): return struct.pack("<H", v)




def step(core, counter, angle_V=1.0):
    tps = CODEC.encode(dbc.TPS, {"TPS1_Voltage": angle_V, "TPS2_Voltage": 5.0 - angle_V}, counter & 0xF)
    return core.handle(CODEC.spec(dbc.TPS).frame_id, tps)


def upload(core, address, n):
    out = b""
    while n:
        k = min(7, n)
        r = cmd(core, 0xF4, k, 0, 0, u32(address))
        assert r[0] == 0xFF, r
        out += r[1:]
        address += k
        n -= k
    return out


# -- session, identification, protection -------------------------------------------------------
def test_connect_get_status_get_id_and_synch(core):
    assert cmd(core, 0xFD) is None                    # disconnected: silent
    # FF, resources CAL/PAG|DAQ, COMM_MODE_BASIC (Intel, byte, optional), MAX_CTO 8, MAX_DTO 8, v1, v1
    assert cmd(core, 0xFF, 0x00) == bytes.fromhex("ff0580080800" "0101")
    assert cmd(core, 0xFD) == bytes.fromhex("ff0005000000")     # both resources locked
    r = cmd(core, 0xFA, 0x01)
    assert r[0] == 0xFF and struct.unpack("<I", r[4:8])[0] == 3
    assert cmd(core, 0xF5, 3) == b"\xffetc"           # the A2L name, through the MTA
    assert cmd(core, 0xFC) == b"\xfe\x00"             # ERR_CMD_SYNCH
    assert cmd(core, 0xFE) == b"\xff"
    assert cmd(core, 0xFD) is None


def test_locked_resources_and_a_wrong_key(core):
    cmd(core, 0xFF, 0)
    k1 = address_of(core, "bc.k1")
    assert cmd(core, 0xF6, 0, 0, 0, u32(k1)) == b"\xff"
    assert cmd(core, 0xF0, 2, b"\x00\x00") == b"\xfe\x25"          # ERR_ACCESS_LOCKED
    assert cmd(core, 0xD6) == b"\xfe\x25"                          # FREE_DAQ locked too
    assert cmd(core, 0xEB, 0x03, 0, 0) == b"\xfe\x25"              # SET_CAL_PAGE
    assert cmd(core, 0xF7, 6, bytes(6)) == b"\xfe\x29"             # UNLOCK without GET_SEED
    r = cmd(core, 0xF8, 0, 0x01)
    assert r[1] == 6
    assert cmd(core, 0xF7, 6, bytes(6)) == b"\xfe\x25"             # wrong key: locked, disconnected
    assert cmd(core, 0xFD) is None
    connect_unlocked(core)
    assert cmd(core, 0xFD)[2] == 0x00                              # nothing protected any more
    assert cmd(core, 0xF8, 0, 0x01) == b"\xff\x00"                 # unprotected: empty seed


def test_malformed_and_unknown_commands(core):
    connect_unlocked(core)
    assert cmd(core, 0xF6, 0, 0) == b"\xfe\x21"                    # SET_MTA too short
    assert cmd(core, 0xF0, 6, b"\x01") == b"\xfe\x21"              # DOWNLOAD shorter than n
    assert cmd(core, 0xF0, 7, bytes(6)) == b"\xfe\x22"             # more than a frame holds
    assert cmd(core, 0xF5, 8) == b"\xfe\x22"
    assert cmd(core, 0xF5, 0) == b"\xfe\x22"
    assert cmd(core, 0xC0) == b"\xfe\x20"                          # ERR_CMD_UNKNOWN
    # SHORT_DOWNLOAD on classic CAN: its 8-byte header fills the frame, no room for data
    assert cmd(core, 0xED, 1, 0, 0, u32(0x10020), b"\x00") == b"\xfe\x22"
    assert cmd(core, 0xFA, 0x07) == b"\xfe\x22"
    assert cmd(core, 0xF4, 4, 0, 0, u32(0x7000_0000)) == b"\xfe\x24"   # unmapped: ACCESS_DENIED
    assert cmd(core, 0xF8, 0, 0x10) == b"\xfe\x22"                 # PGM: no such resource
    assert core.xcp_request(b"") == []


# -- calibration ---------------------------------------------------------------------------------
def test_upload_download_limits_and_the_next_step(core):
    connect_unlocked(core)
    k1 = address_of(core, "bc.k1")
    assert struct.unpack("<d", upload(core, k1, 8))[0] == K1_REF
    status, _ = step(core, 0)
    assert status[1]["GainK1"] == K1_REF
    # a partial write does nothing yet; the completing one applies at the next step
    assert cmd(core, 0xF6, 0, 0, 0, u32(k1)) == b"\xff"
    value = struct.pack("<d", 55.0)
    assert cmd(core, 0xF0, 6, value[:6]) == b"\xff"
    assert core.controller.k1 == K1_REF and not core._pending
    assert core.working_calibration()["bc"]["k1"] == K1_REF         # half a FLOAT64 is not saved
    assert cmd(core, 0xF0, 2, value[6:]) == b"\xff"
    assert core.controller.k1 == K1_REF                            # not before the next step
    status, _ = step(core, 1)
    assert status[1]["GainK1"] == 55.0 and core.controller.k1 == 55.0
    # out of the limits [0.001, 300]: refused with ERR_OUT_OF_RANGE, nothing changes
    assert download(core, k1, struct.pack("<d", 500.0)) == b"\xfe\x22"
    assert download(core, k1, struct.pack("<d", math.nan)) == b"\xfe\x22"
    assert struct.unpack("<d", upload(core, k1, 8))[0] == 55.0
    step(core, 2)
    assert core.controller.k1 == 55.0
    # a list characteristic is applied whole (sbcklf's fuzzy set is not running: stored only)
    peaks = address_of(core, "sbcklf.fuzzy_k1_peaks")
    assert download(core, peaks, struct.pack("<3d", 21.0, 60.0, 170.0)) == b"\xff"
    assert core.cal["sbcklf"]["fuzzy_k1_peaks"] == [21.0, 60.0, 170.0]
    # a safety threshold reaches the monitor at the next step
    corr = address_of(core, "safety.tps_correlation_deg")
    assert download(core, corr, struct.pack("<d", 3.0)) == b"\xff"
    step(core, 3)
    assert core.monitor.cfg.tps_correlation_deg == 3.0
    # a combination the safety monitor refuses (fault band low >= high)
    low = address_of(core, "safety.tps_fault_low_V")
    assert download(core, low, struct.pack("<d", 4.9)) == b"\xfe\x22"
    assert core.cal["safety"]["tps_fault_low_V"] == 0.2


def test_pages_copy_and_ecu_reset(core, tmp_path):
    connect_unlocked(core)
    k1 = address_of(core, "bc.k1")
    download(core, k1, struct.pack("<d", 40.0))
    step(core, 0)
    assert cmd(core, 0xEA, 0x01, 0) == b"\xff\x00\x00\x01"         # ECU on the working page
    assert cmd(core, 0xEB, 0x02, 0, 0) == b"\xff"                  # XCP reads the reference page
    assert struct.unpack("<d", upload(core, k1, 8))[0] == K1_REF
    assert download(core, k1, struct.pack("<d", 41.0)) == b"\xfe\x23"   # write protected
    assert cmd(core, 0xEB, 0x02, 0, 2) == b"\xfe\x26"              # no page 2
    assert cmd(core, 0xEB, 0x02, 1, 0) == b"\xfe\x28"              # no segment 1
    assert cmd(core, 0xE4, 0, 1, 0, 0) == b"\xfe\x23"              # COPY onto the reference page
    # the ECU on the reference page: the controller runs the file's k1 from the next step
    assert cmd(core, 0xEB, 0x01, 0, 0) == b"\xff"
    step(core, 1)
    assert core.controller.k1 == K1_REF
    assert cmd(core, 0xEB, 0x01, 0, 1) == b"\xff"
    step(core, 2)
    assert core.controller.k1 == 40.0
    # the working page saved as a calibration file (what ecu --save-calibration does on exit)
    from ecu.cli import _save_calibration

    saved = tmp_path / "working.toml"
    _save_calibration(core, str(saved))
    loaded = calibration.load(saved)                               # what ecu --calibration reads
    assert loaded["bc"]["k1"] == 40.0 and loaded["bc"]["k2"] == TOML["bc"]["k2"]
    EcuCore(CODEC, loaded, make("bc", loaded, 1e-3))               # and runs
    # ECUReset (UDS 0x11 0x01): back to the reference page
    assert core.diag_request(b"\x11\x01", 0.0) == b"\x51\x01"
    core.diag_sent(0.0)                                            # the response is out: the reset
    assert core.controller.k1 == K1_REF
    assert core.xcp.connected is False
    connect_unlocked(core)
    assert struct.unpack("<d", upload(core, k1, 8))[0] == K1_REF
    # COPY_CAL_PAGE reference -> working undoes a write
    download(core, k1, struct.pack("<d", 30.0))
    assert cmd(core, 0xE4, 0, 0, 0, 1) == b"\xff"
    step(core, 3)
    assert core.controller.k1 == K1_REF


def test_uds_gain_write_goes_to_the_working_page(core):
    connect_unlocked(core)
    core.set_gains("bc", {"k1": 33.0, "k2": 99.0})
    assert struct.unpack("<2d", upload(core, address_of(core, "bc.k1"), 16)) == (33.0, 99.0)


def test_a_uds_gain_write_while_the_ecu_runs_the_reference_page_is_conditions_not_correct(core):
    # The ECU on the reference page (SET_CAL_PAGE, ECU mode, page 0) runs the calibration it
    # started with; a UDS gain write went onto the working page only, answered positively, so
    # the tester's write changed nothing that ran and its read-back (0x0120) disagreed with it.
    # ISO 14229-1: a write the server cannot carry out in its present condition is NRC 0x22.
    from uds_tester import key_of

    connect_unlocked(core)
    assert cmd(core, 0xEB, 0x01, 0, 0) == b"\xff"                 # the ECU onto the reference page
    step(core, 0)
    assert core.diag_request(b"\x10\x03", 0.0)[0] == 0x50
    seed = int.from_bytes(core.diag_request(b"\x27\x01", 0.0)[2:6], "big")
    assert core.diag_request(b"\x27\x02" + key_of(seed).to_bytes(4, "big"), 0.0) == b"\x67\x02"
    write = b"\x2e\x01\x20" + struct.pack(">2f", 33.0, 99.0)
    assert core.diag_request(write, 0.0) == b"\x7f\x2e\x22"
    step(core, 1)
    assert core.controller.k1 == K1_REF
    assert struct.unpack("<d", upload(core, address_of(core, "bc.k1"), 8))[0] == K1_REF   # working page too
    assert struct.unpack(">2f", core.diag_request(b"\x22\x01\x20", 0.0)[3:]) == \
        pytest.approx((K1_REF, TOML["bc"]["k2"]), rel=1e-6)
    # back on the working page the same write is carried out
    assert cmd(core, 0xEB, 0x01, 0, 1) == b"\xff"
    assert core.diag_request(write, 0.0) == b"\x6e\x01\x20"
    step(core, 2)
    assert (core.controller.k1, core.controller.k2) == (33.0, 99.0)


# -- structural writes: the controller is built off the control loop ---------------------------
# The build runs in the builder's worker process; the ECU takes its result only when
# calibration_responses() is called (the node does it between frames), so whatever the worker's
# speed, until then every step runs the old controller and the command has no response.
@pytest.fixture
def stbc(monkeypatch, builder):
    """An stbc ECU (the fuzzy gain map: a structural write rebuilds it), connected, unlocked."""
    monkeypatch.setenv("ETC_XCP_SECRET", SECRET.decode())
    core = new_core("stbc")
    core.builder = builder                # the module's worker (see SharedBuilder)
    connect_unlocked(core)
    yield core
    core.builder.close()


PEAKS_REF = TOML["stbc"]["fuzzy_k1_peaks"]


def write_pending(core, name, data):
    """SET_MTA and the DOWNLOADs of one characteristic: every one but the completing one is
    answered at once; the completing one is not (the response waits for the build)."""
    assert cmd(core, 0xF6, 0, 0, 0, u32(address_of(core, name))) == b"\xff"
    parts = [data[k:k + 6] for k in range(0, len(data), 6)]
    for part in parts[:-1]:
        assert cmd(core, 0xF0, len(part), part, wait=False) == b"\xff"
    assert cmd(core, 0xF0, len(parts[-1]), parts[-1], wait=False) is None
    assert core.rebuilding


def test_a_structural_write_is_answered_once_its_controller_is_built_and_steps_never_wait(stbc):
    core = stbc
    old = core.controller
    # at e1 = de1 = 0 only the rule ZO/ZO fires (Table 2: PS); the centroid of the symmetric PS
    # triangle is its peak, so the status carries the first peak of the set in use
    status, _ = step(core, 0)
    assert status[1]["GainK1"] == pytest.approx(PEAKS_REF[0], abs=0.01)
    write_pending(core, "stbc.fuzzy_k1_peaks", struct.pack("<3d", 40.0, 50.0, 60.0))
    # another command meanwhile: ERR_CMD_BUSY, not executed (XCP is request/response)
    assert cmd(core, 0xFD, wait=False) == b"\xfe\x10"
    assert cmd(core, 0xF4, 8, 0, 0, u32(address_of(core, "stbc.fuzzy_k1_peaks")), wait=False) == b"\xfe\x10"
    assert cmd(core, 0xFE, wait=False) == b"\xfe\x10"                # not even DISCONNECT
    # what the node sends every T1/2 meanwhile: EV_CMD_PENDING (0xFD 0x05), the master restarts
    # its time-out (the first build can wait for the worker's start: it starts at CONNECT)
    assert core.xcp.pending_event() == [b"\xfd\x05"]
    # every TPS frame is answered, by the old controller, until the ECU takes the build
    for k in range(1, 8):
        answers = step(core, k)
        assert [name for name, _, _ in answers] == [dbc.STATUS, dbc.MOTOR_CMD]
        assert core.controller is old
        assert answers[0][1]["GainK1"] == pytest.approx(PEAKS_REF[0], abs=0.01)
    assert core.working_calibration()["stbc"]["fuzzy_k1_peaks"] == PEAKS_REF   # not saved unchecked
    assert core.calibration_responses(wait_s=None) == [b"\xff"]        # the positive response now
    assert core.controller is old                                     # applied at the next step
    status, _ = step(core, 8)
    new = core.controller
    assert new is not old and new.tuner.config.k1_peaks == (40.0, 50.0, 60.0)
    assert status[1]["GainK1"] == pytest.approx(40.0, abs=0.01)
    assert cmd(core, 0xFD)[0] == 0xFF                                 # the slave is free again
    assert core.xcp.pending_event() == []
    assert struct.unpack("<3d", upload(core, address_of(core, "stbc.fuzzy_k1_peaks"), 24)) == (40.0, 50.0, 60.0)
    assert core.working_calibration()["stbc"]["fuzzy_k1_peaks"] == [40.0, 50.0, 60.0]


def test_a_structural_value_the_build_refuses_is_answered_out_of_range_and_undone(stbc):
    core = stbc
    old = core.controller
    # inside the characteristic's limits, but PS < PM < PB does not hold: the fuzzy tuner refuses it
    write_pending(core, "stbc.fuzzy_k1_peaks", struct.pack("<3d", 50.0, 45.0, 60.0))
    step(core, 0)
    assert core.calibration_responses(wait_s=None) == [b"\xfe\x22"]   # ERR_OUT_OF_RANGE
    step(core, 1)
    assert core.controller is old
    assert core.cal["stbc"]["fuzzy_k1_peaks"] == PEAKS_REF
    assert struct.unpack("<3d", upload(core, address_of(core, "stbc.fuzzy_k1_peaks"), 24)) == tuple(PEAKS_REF)
    assert core.working_calibration()["stbc"]["fuzzy_k1_peaks"] == PEAKS_REF


def test_a_page_switch_waits_for_its_controller_and_an_unusable_page_is_refused(stbc):
    core = stbc
    peaks = address_of(core, "stbc.fuzzy_k1_peaks")
    assert download(core, peaks, struct.pack("<3d", 40.0, 50.0, 60.0)) == b"\xff"
    step(core, 0)
    assert core.controller.tuner.config.k1_peaks == (40.0, 50.0, 60.0)
    # the ECU onto the reference page: no answer until the controller of that page is built
    assert cmd(core, 0xEB, 0x01, 0, 0, wait=False) is None
    running = core.controller
    step(core, 1)
    assert core.controller is running
    assert cmd(core, 0xEA, 0x01, 0, wait=False) == b"\xfe\x10"
    assert core.calibration_responses(wait_s=None) == [b"\xff"]
    assert cmd(core, 0xEA, 0x01, 0) == b"\xff\x00\x00\x00"         # the ECU on page 0 now
    status, _ = step(core, 2)
    assert core.controller.tuner.config.k1_peaks == tuple(PEAKS_REF)
    assert status[1]["GainK1"] == pytest.approx(PEAKS_REF[0], abs=0.01)
    # on the reference page a write to the working page is only stored, checked as building from
    # the working page would check it: a set the tuner refuses is refused now, the page unchanged
    assert download(core, peaks, struct.pack("<3d", 50.0, 45.0, 60.0)) == b"\xfe\x22"
    assert struct.unpack("<3d", upload(core, peaks, 24)) == (40.0, 50.0, 60.0)
    # a page whose controller the build refuses: the switch is refused, the ECU keeps its page
    from support import InProcessBuilder

    core.builder.close()
    core.builder = InProcessBuilder(refuse=ValueError("the build refuses the page"))
    assert cmd(core, 0xEB, 0x01, 0, 1) == b"\xfe\x26"                # ERR_PAGE_NOT_VALID
    assert cmd(core, 0xEA, 0x01, 0) == b"\xff\x00\x00\x00"         # still on the reference page
    step(core, 3)
    assert core.controller.tuner.config.k1_peaks == tuple(PEAKS_REF)
    # COPY_CAL_PAGE 0 -> 1 resets the working page (the ECU is not on it: nothing to build)
    core.builder = InProcessBuilder()
    assert cmd(core, 0xE4, 0, 0, 0, 1) == b"\xff"
    assert cmd(core, 0xEB, 0x01, 0, 1) == b"\xff"
    step(core, 4)
    assert core.cal["stbc"]["fuzzy_k1_peaks"] == PEAKS_REF


def degrade(core):
    """P1631 now: the estimator's violation that hands over to the fallback, as after two P1630."""
    core.fmon.est_violations = core.fmon.bounds.degrade_count
    core._estimator_implausible()


def test_a_build_the_fallback_overtakes_replaces_the_parked_primary(stbc, monkeypatch):
    """The estimator's second violation hands over to bc while stbc's build for a structural
    write runs: the build, when it ends, takes the parked primary's place (bc keeps running),
    and the clear brings it back, built from the write, without building in the node's thread."""
    core = stbc
    old = core.controller
    step(core, 0)
    write_pending(core, "stbc.fuzzy_k1_peaks", struct.pack("<3d", 40.0, 50.0, 60.0))
    degrade(core)
    assert core.controller.name == "bc" and core._standby is old
    assert core.calibration_responses(wait_s=None) == [b"\xff"]
    step(core, 1)
    assert core.controller.name == "bc"
    built = core._standby
    assert built is not old and built.tuner.config.k1_peaks == (40.0, 50.0, 60.0)
    assert clear_building_nothing(core, monkeypatch) is built
    status, _ = step(core, 2)
    assert status[1]["GainK1"] == pytest.approx(40.0, abs=0.01)


def test_a_page_switch_while_the_fallback_runs_builds_the_parked_primary_too(stbc, monkeypatch):
    """SET_CAL_PAGE while bc runs in stbc's place: one build makes both from the page, bc runs
    the page's from the next step and the page's stbc is parked; the clear builds nothing."""
    core = stbc
    assert download(core, address_of(core, "stbc.fuzzy_k1_peaks"), struct.pack("<3d", 40.0, 50.0, 60.0)) == b"\xff"
    step(core, 0)
    old = core.controller
    assert old.tuner.config.k1_peaks == (40.0, 50.0, 60.0)
    degrade(core)
    fallback = core.controller
    assert fallback.name == "bc" and core._standby is old
    assert cmd(core, 0xEB, 0x01, 0, 0) == b"\xff"                 # the ECU onto the reference page
    step(core, 1)
    assert core.controller is not fallback and core.controller.name == "bc"
    parked = core._standby
    assert parked is not old and parked.tuner.config.k1_peaks == tuple(PEAKS_REF)
    assert clear_building_nothing(core, monkeypatch) is parked
    status, _ = step(core, 2)
    assert status[1]["GainK1"] == pytest.approx(PEAKS_REF[0], abs=0.01)


def test_ecu_reset_during_a_build_drops_it_and_its_answer(stbc):
    core = stbc
    old = core.controller
    write_pending(core, "stbc.fuzzy_k1_peaks", struct.pack("<3d", 40.0, 50.0, 60.0))
    assert core.diag_request(b"\x11\x01", 0.0) == b"\x51\x01"     # ECUReset: the session ends
    core.diag_sent(0.0)                                               # (once its response is out)
    assert not core.rebuilding and not core.xcp.connected
    assert core.calibration_responses(wait_s=None) == []
    step(core, 0)
    assert core.controller is not old                                 # ECUReset's own controller
    assert core.controller.tuner.config.k1_peaks == tuple(PEAKS_REF)
    connect_unlocked(core)
    assert struct.unpack("<3d", upload(core, address_of(core, "stbc.fuzzy_k1_peaks"), 24)) == tuple(PEAKS_REF)


def test_a_uds_gain_write_to_the_fallback_standing_by_is_in_force_when_it_takes_over(monkeypatch):
    """sbcklf runs, bc stands by: a UDS write of bc's gains (DID 0x0120's path) builds nothing
    and is in bc's law from the step it takes over (P1631)."""
    monkeypatch.setenv("ETC_XCP_SECRET", SECRET.decode())
    core = new_core("sbcklf")
    step(core, 0)
    standby = core._standby
    core.set_gains("bc", {"k1": 33.0, "k2": 99.0})
    assert not core.rebuilding and core._standby is standby
    degrade(core)
    assert core.controller is standby and (standby.k1, standby.k2) == (33.0, 99.0)
    status, _ = step(core, 1)
    assert status[1]["GainK1"] == 33.0
    core.builder.close()


def test_a_uds_write_of_a_structural_key_is_refused_for_the_standing_by_controller_too(monkeypatch):
    """A gain DID may write only gains a law reads every step: bc's velocity filter (a new bc)
    is a table defect whether bc runs or stands by; nothing is written."""
    monkeypatch.setenv("ETC_XCP_SECRET", SECRET.decode())
    core = new_core("sbcklf")
    with pytest.raises(ValueError, match=r"bc\.velocity_filter_hz is no live gain of bc"):
        core.set_gains("bc", {"velocity_filter_hz": 30.0})
    assert core.cal["bc"]["velocity_filter_hz"] == TOML["bc"]["velocity_filter_hz"]
    assert not core.rebuilding


def test_a_uds_gain_write_during_a_build_survives_the_new_controller(core):
    """bc: a structural key (the velocity filter) rebuilds it, from the calibration as it was
    then; a UDS write of k1 (a gain the law reads every step) meanwhile is in force after the swap."""
    connect_unlocked(core)
    old = core.controller
    write_pending(core, "bc.velocity_filter_hz", struct.pack("<d", 30.0))
    core.set_gains("bc", {"k1": 33.0, "k2": 99.0})                    # what DID 0x0120 does
    step(core, 0)
    assert core.controller is old and old.k1 == 33.0
    assert core.calibration_responses(wait_s=None) == [b"\xff"]
    status, _ = step(core, 1)
    new = core.controller
    assert new is not old and new.k1 == 33.0 and new.k2 == 99.0
    assert status[1]["GainK1"] == 33.0
    assert core.cal["bc"]["velocity_filter_hz"] == 30.0
    with pytest.raises(ValueError):                                   # a DID may write live gains only
        core.set_gains("bc", {"velocity_filter_hz": 20.0})


def test_a_pickled_controller_steps_as_the_one_it_was_built_as():
    """The worker's controller reaches the ECU pickled: the copy's steps are bit for bit the
    original's (every controller, the same inputs)."""
    import pickle

    cal = calibration.load()
    for name in ("sbcklf", "sbcklf-ma", "kf-stbc", "stbc", "bc", "fuzzy-pid-ff", "pid"):
        a = make(name, cal, 1e-3)
        b = pickle.loads(pickle.dumps(a))
        for c in (a, b):
            c.reset(0.2)
        for k in range(300):
            z, r = 0.2 + 1e-3 * math.sin(0.05 * k), 0.3 + 1e-4 * k
            assert a.step(z, r, 0.1, 0.0, 13.5) == b.step(z, r, 0.1, 0.0, 13.5), (name, k)
        assert (a.estimate, a.k1, a.k2) == (b.estimate, b.k1, b.k2), name


def test_build_checksum_is_crc32_of_the_page(core):
    import zlib

    connect_unlocked(core)
    k1 = address_of(core, "bc.k1")
    cmd(core, 0xF6, 0, 0, 0, u32(k1))
    r = cmd(core, 0xF3, 0, 0, 0, u32(16))
    expected = zlib.crc32(struct.pack("<2d", TOML["bc"]["k1"], TOML["bc"]["k2"]))
    assert r == struct.pack("<BBHI", 0xFF, 0x09, 0, expected)
    assert cmd(core, 0xF3, 0, 0, 0, u32(0x20000))[:2] == b"\xfe\x22"


# -- DAQ -----------------------------------------------------------------------------------------
def meas(core, name):
    return next(m for m in core.xcp.daq.reader.measurements if m.name == name)


def test_daq_allocation_limits_and_sequence(core):
    connect_unlocked(core)
    assert cmd(core, 0xD4, 0, u16(0), 1) == b"\xfe\x29"            # ALLOC_ODT before ALLOC_DAQ
    assert cmd(core, 0xD6) == b"\xff"
    assert cmd(core, 0xD5, 0, u16(5)) == b"\xfe\x30"               # MAX_DAQ is 4
    assert cmd(core, 0xD5, 0, u16(1)) == b"\xff"
    assert cmd(core, 0xD5, 0, u16(1)) == b"\xfe\x29"               # twice
    assert cmd(core, 0xD4, 0, u16(0), 17) == b"\xfe\x30"           # 16 ODTs per list
    assert cmd(core, 0xD4, 0, u16(3), 1) == b"\xfe\x22"            # no list 3
    assert cmd(core, 0xD4, 0, u16(0), 2) == b"\xff"
    assert cmd(core, 0xD3, 0, u16(0), 0, 8) == b"\xfe\x30"         # 7 entries per ODT
    assert cmd(core, 0xD3, 0, u16(0), 0, 2) == b"\xff"
    assert cmd(core, 0xD3, 0, u16(0), 1, 1) == b"\xff"
    assert cmd(core, 0xE2, 0, u16(0), 0, 2) == b"\xfe\x22"         # entry 2 of 2
    assert cmd(core, 0xE2, 0, u16(0), 0, 0) == b"\xff"
    assert cmd(core, 0xE1, 0xFF, 8, 0, u32(0x20000)) == b"\xfe\x22"   # larger than an entry may be
    assert cmd(core, 0xE1, 0xFF, 2, 0, u32(0x10000)) == b"\xfe\x24"   # not measurement memory
    assert cmd(core, 0xE1, 0x03, 1, 0, u32(0x20000)) == b"\xfe\x22"   # bit entries: not supported
    assert cmd(core, 0xE0, 0x02, u16(0), u16(0), 1, 0) == b"\xfe\x27"   # STIM
    assert cmd(core, 0xE0, 0x10, u16(0), u16(9), 1, 0) == b"\xfe\x22"   # no event 9
    assert cmd(core, 0xE0, 0x20, u16(0), u16(0), 1, 0) == b"\xfe\x2a"   # PID_OFF with 2 ODTs
    assert cmd(core, 0xDE, 1, u16(0)) == b"\xfe\x2a"               # no event assigned yet
    # two 7-byte entries in an ODT with PID and timestamp: more than the frame holds
    assert cmd(core, 0xE1, 0xFF, 6, 0, u32(0x20000)) == b"\xff"
    assert cmd(core, 0xE0, 0x10, u16(0), u16(0), 1, 0) == b"\xff"
    assert cmd(core, 0xDE, 1, u16(0)) == b"\xfe\x2a"               # 6 + PID + 2 > 8


def test_daq_dtos_with_pid_and_pid_off(core):
    connect_unlocked(core)
    t, s, c = meas(core, "target_deg"), meas(core, "state"), meas(core, "step_counter")
    assert cmd(core, 0xDA) == struct.pack("<BBHHBB", 0xFF, 0x33, 4, 2, 0, 0)
    assert cmd(core, 0xD9) == struct.pack("<BBBBBBH", 0xFF, 1, 7, 1, 0, 0x62, 1)
    assert cmd(core, 0xD7, 0, u16(0))[1:7] == bytes((0x04, 0xFF, 11, 1, 6, 0))   # "control_1ms"
    for command in ((0xD6,), (0xD5, 0, u16(2)), (0xD4, 0, u16(0), 1), (0xD4, 0, u16(1), 1),
                    (0xD3, 0, u16(0), 0, 2), (0xD3, 0, u16(1), 0, 1),
                    (0xE2, 0, u16(0), 0, 0), (0xE1, 0xFF, 2, 0, u32(t.address)), (0xE1, 0xFF, 1, 0, u32(s.address)),
                    (0xE2, 0, u16(1), 0, 0), (0xE1, 0xFF, 2, 0, u32(c.address)),
                    (0xE0, 0x10, u16(0), u16(0), 1, 0), (0xE0, 0x30, u16(1), u16(1), 1, 0)):
        assert cmd(core, *command) == b"\xff", command
    assert cmd(core, 0xDE, 2, u16(0)) == b"\xff\x00"               # select; FIRST_PID 0
    assert cmd(core, 0xDE, 2, u16(1)) == b"\xff\x01"
    assert cmd(core, 0xDD, 1) == b"\xff"
    assert cmd(core, 0xFD)[1] & 0x40                               # DAQ_RUNNING
    core.xcp_tx.clear()
    for k in range(1, 11):
        step(core, k)
    frames = list(core.xcp_tx)
    # each list on its own identifier, daq_id + n, PID or not (the A2L's DAQ_LIST_CAN_ID n)
    assert {i for i, _ in frames} == {0x602, 0x603}
    list0 = [d for i, d in frames if i == 0x602]
    list1 = [(i, d) for i, d in frames if i == 0x603]
    assert len(list0) == 10 and len(list1) == 1                    # 1 ms event, 10 ms event
    steps = core.steps
    raw_target = round(math.degrees(core.target_angle) * 100)
    # PID 0 | timestamp (ms, Intel) | target int16 0.01 deg | state
    assert list0[-1] == bytes((0,)) + struct.pack("<H", steps) + struct.pack("<h", raw_target) + bytes((core.state,))
    # PID_OFF on daq_id + 1: timestamp | the step counter, at the 10th step
    assert list1 == [(0x603, struct.pack("<HH", 10, 10))]
    assert [struct.unpack_from("<H", d, 1)[0] for d in list0] == list(range(steps - 9, steps + 1))
    assert cmd(core, 0xDC) == struct.pack("<BBBBI", 0xFF, 0, 0, 0, steps)     # GET_DAQ_CLOCK
    assert cmd(core, 0xDD, 0) == b"\xff"
    core.xcp_tx.clear()
    step(core, 11)
    assert core.xcp_tx == []


def test_a_copied_core_keeps_its_own_daq_clock(core):
    """GET_DAQ_CLOCK reads the step count of the core it belongs to: before, the slave's clock
    was a closure over the core it was built for, so a copy (copy.deepcopy, as the fuzz tests
    and the bench's sweeps copy cores) answered with the original's steps."""
    import copy

    for k in range(1, 4):
        step(core, k)
    twin = copy.deepcopy(core)
    for k in range(4, 9):
        step(twin, k)
    assert (core.steps, twin.steps) == (3, 8)
    connect_unlocked(twin)
    connect_unlocked(core)
    assert cmd(twin, 0xDC) == struct.pack("<BBBBI", 0xFF, 0, 0, 0, 8)      # GET_DAQ_CLOCK
    assert cmd(core, 0xDC) == struct.pack("<BBBBI", 0xFF, 0, 0, 0, 3)
    twin.builder.close()


# -- bad input never crashes nor costs a control step --------------------------------------------
COMMANDS = [0xFF, 0xFE, 0xFD, 0xFC, 0xFB, 0xFA, 0xF8, 0xF7, 0xF6, 0xF5, 0xF4, 0xF3, 0xF0, 0xED, 0xEB,
            0xEA, 0xE9, 0xE4, 0xE2, 0xE1, 0xE0, 0xDF, 0xDE, 0xDD, 0xDC, 0xDA, 0xD9, 0xD7, 0xD6, 0xD5,
            0xD4, 0xD3]
packet = st.one_of(st.binary(max_size=8),
                   st.builds(lambda c, rest: bytes((c,)) + rest, st.sampled_from(COMMANDS), st.binary(max_size=7)))


@settings(derandomize=True, deadline=None, max_examples=120, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(packet, max_size=40))
def test_random_packets_never_crash_nor_miss_a_step(core, packets):
    core = copy.deepcopy(core, {id(CODEC): CODEC})   # a fresh ECU per example (the fixture's secret)
    core.uds.dids = dids.build(core)
    connect_unlocked(core)
    for k, data in enumerate(packets):
        before = core.steps
        out = core.xcp_request(data)
        for r in out:
            assert 1 <= len(r) <= 8 and r[0] in (0xFF, 0xFE)
            if r[0] == 0xFE:
                assert r[1] in (0x00, 0x10, 0x11, 0x20, 0x21, 0x22, 0x23, 0x24, 0x25, 0x26, 0x27, 0x28,
                                0x29, 0x2A, 0x30, 0x31)
                assert r[1] != 0x31, data.hex()           # no defect reached the generic catch
        answers = step(core, k)
        assert core.steps == before + 1
        assert [a[0] for a in answers][-1] == dbc.MOTOR_CMD
        for can_id, dto in core.xcp_tx:
            assert len(dto) <= 8
        core.xcp_tx.clear()
        if not core.xcp.connected:
            connect_unlocked(core)


# -- the A2L, read by pya2l ---------------------------------------------------------------------
def test_shipped_a2l_is_current():
    from ecu.diagnostics.dids import software_version
    from ecu.xcp import a2l

    shipped = (ROOT / "ecu" / "etc.a2l").read_text()
    assert shipped == a2l.write(calibration.load(), software_version(), 1_000_000), \
        "ecu/etc.a2l is stale: regenerate it with `ecu --write-a2l ecu/etc.a2l`"


_DECODE = {"UBYTE": "<B", "SBYTE": "<b", "UWORD": "<H", "SWORD": "<h", "ULONG": "<I", "FLOAT32_IEEE": "<f",
           "FLOAT64_IEEE": "<d"}


def test_the_readme_counts_the_a2ls_characteristics():
    # the README's "(111 in all" stayed when [safety] debounce_P0121/P0221 made them 113
    import re

    readme = " ".join((ROOT / "README.md").read_text().split())
    claimed = int(re.search(r"`\[safety\]` \((\d+) in all;", readme).group(1))
    assert claimed == (ROOT / "ecu" / "etc.a2l").read_text().count("/begin CHARACTERISTIC ")


def test_a2l_parses_and_every_address_reads_back_what_the_ecu_uses(core):
    from pya2l.parser import A2lParser

    with A2lParser() as parser:
        tree = parser.tree_from_a2l((ROOT / "ecu" / "etc.a2l").read_bytes())
    module = tree.PROJECT.MODULE[0]
    layouts = {r.Name.Value: r.FNC_VALUES.DataType.Value for r in module.RECORD_LAYOUT}
    compu = {c.Name.Value: c for c in module.COMPU_METHOD}
    connect_unlocked(core)
    for k in range(30):
        step(core, k, 1.0 + 0.01 * k)
    # every characteristic: the calibration file's value, as the ECU runs it
    names = set()
    for c in module.CHARACTERISTIC:
        name, address = c.Name.Value, c.Address.Value
        section, _, key = name.partition(".")
        section = next(s for s in TOML if s.replace("-", "_") == section)
        expected = TOML[section][key]
        dtype = layouts[c.Deposit.Value]
        count = c.MATRIX_DIM.XDim.Value if c.Type == "VAL_BLK" or c.HasField("MATRIX_DIM") else 1
        size = struct.calcsize(_DECODE[dtype])
        values = [struct.unpack(_DECODE[dtype], upload(core, address + i * size, size))[0] for i in range(count)]
        got = values if isinstance(expected, list) else values[0]
        if isinstance(expected, bool):
            got = bool(got)
        assert got == expected, name
        assert c.LowerLimit.Value <= min(values) and max(values) <= c.UpperLimit.Value, name
        names.add((section, key))
    numeric = {(s, k) for s in ("pid", "bc", "stbc", "fuzzy-pid-ff", "kf-stbc", "sbcklf", "sbcklf-ma", "klf",
                                  "klf-ma", "kf", "safety")
               for k, v in TOML[s].items() if not isinstance(v, str)}
    assert names == numeric
    # every measurement: the ECU's value now, through the A2L's conversion
    truth = {"angle_deg": math.degrees(core.z), "target_deg": math.degrees(core.target_angle),
             "estimate_deg": math.degrees(core.estimate), "k1": core.controller.k1, "k2": core.controller.k2,
             "duty_pct": core.duty_pct, "state": core.state, "supply_V": core.supply_V,
             "dtc_count": core.dtcs.active_count(), "filter_var_deg2": 0.0, "step_counter": core.steps}
    seen = set()
    for m in module.MEASUREMENT:
        name = m.Name.Value
        fmt = _DECODE[m.DataType.Value]
        raw = struct.unpack(fmt, upload(core, m.ECU_ADDRESS.Address.Value, struct.calcsize(fmt)))[0]
        cm = compu[m.Conversion.Value]
        a, b = (1.0, 0.0) if cm.ConversionType == "TAB_VERB" else (cm.COEFFS_LINEAR.A.Value, cm.COEFFS_LINEAR.B.Value)
        assert a * raw + b == pytest.approx(truth[name], abs=abs(a) / 2 + 1e-9), name
        seen.add(name)
    assert seen == set(truth)
    assert {"angle_deg", "target_deg", "estimate_deg", "k1", "k2", "duty_pct", "state", "supply_V", "dtc_count",
            "filter_var_deg2"} <= seen


def test_a_gain_at_the_top_of_its_calibration_limits_reads_unclipped_through_the_a2l(monkeypatch):
    # k1 and k2 were UWORD x 0.1: 6553.5 at most, while a fuzzy peak may be calibrated up to
    # 10000 1/s (LIMITS), so a calibration tool showed 6553.5 where the law applied 9000+
    from ecu.xcp.memory import LIMITS

    monkeypatch.setenv("ETC_XCP_SECRET", SECRET.decode())
    module = _a2l_module()
    compu = {c.Name.Value: c for c in module.COMPU_METHOD}
    top = max(hi for _, _, hi, unit in LIMITS if unit == "1/s")
    core = new_core("stbc", **{"stbc.fuzzy_k1_peaks": f"{top - 1000:g},{top - 500:g},{top:g}",
                               "stbc.fuzzy_k2_peaks": f"{top - 1000:g},{top - 500:g},{top:g}"})
    connect_unlocked(core)
    for k in range(5):
        step(core, k, 1.0 + 0.05 * k)
    law = {"k1": core.controller.k1_used, "k2": core.controller.k2_used}
    assert min(law.values()) > top - 1000          # what the map gives: a blend of the peaks
    for m in module.MEASUREMENT:
        if m.Name.Value not in law:
            continue
        fmt = _DECODE[m.DataType.Value]
        raw = struct.unpack(fmt, upload(core, m.ECU_ADDRESS.Address.Value, struct.calcsize(fmt)))[0]
        a, b = compu[m.Conversion.Value].COEFFS_LINEAR.A.Value, compu[m.Conversion.Value].COEFFS_LINEAR.B.Value
        assert a * raw + b == pytest.approx(law[m.Name.Value], abs=a / 2), m.Name.Value
        assert m.UpperLimit.Value >= top, m.Name.Value


def test_the_epk_tells_a_measurements_conversion_apart():
    """Two A2Ls that read the same bytes at the same addresses with another factor (k1's 0.1
    against 0.2) show different values: their EPKs differ, as a tool's check at CONNECT needs."""
    from dataclasses import replace

    from ecu.xcp.memory import characteristics, epk
    from ecu.xcp.signals import MEASUREMENTS

    cal = calibration.load()
    chars = characteristics(cal)
    other = [replace(m, factor=m.factor / 2) if m.name == "k1" else m for m in MEASUREMENTS]
    assert [(m.address, m.type) for m in other] == [(m.address, m.type) for m in MEASUREMENTS]
    assert epk(chars, other) != epk(chars, MEASUREMENTS)
    renamed = [replace(m, names=m.names[:-1] + ("Limp",)) if m.names else m for m in MEASUREMENTS]
    assert epk(chars, renamed) != epk(chars, MEASUREMENTS)


def test_the_a2ls_ecu_state_measurement_names_its_states_as_the_dbc_does():
    # MEASUREMENT state had a LINEAR 1:1 conversion: a calibration tool showed "2" where the
    # bus (the DBC's VAL_ of ETC_ECU_STATUS.EcuState, cantools) says "Degraded". A TAB_VERB
    # COMPU_METHOD with a COMPU_VTAB gives the tool the same names for the same values.
    import cantools
    from pya2l.parser import A2lParser

    with A2lParser() as parser:
        tree = parser.tree_from_a2l((ROOT / "ecu" / "etc.a2l").read_bytes())
    module = tree.PROJECT.MODULE[0]
    state = next(m for m in module.MEASUREMENT if m.Name.Value == "state")
    cm = next(c for c in module.COMPU_METHOD if c.Name.Value == state.Conversion.Value)
    assert cm.ConversionType == "TAB_VERB"
    vtab = next(v for v in module.COMPU_VTAB if v.Name.Value == cm.COMPU_TAB_REF.ConversionTable.Value)
    a2l = {int(p.InVal.Source): p.OutVal.Value for p in vtab.InValOutVal}
    db = cantools.database.load_file(str(ROOT / "dbc" / "etc.dbc"))
    choices = db.get_message_by_name("ETC_ECU_STATUS").get_signal_by_name("EcuState").choices
    assert a2l == {int(k): str(v) for k, v in choices.items()}
    from ecu.diagnostics.safety import STATE_NAMES

    assert a2l == dict(enumerate(STATE_NAMES))


# -- the bus: the DAQ list's load, the event-driven frames -------------------------------------
def test_busload_with_the_readme_daq_list(capsys):
    from bench.cli import main
    from dbc.busload import schedule_load

    rows, rate = schedule_load(dbc.load())
    base = sum(r.load_pct for r in rows)
    assert main(["busload", "--daq"]) == 0
    out = capsys.readouterr().out
    # one 6-byte frame per ms (2-byte timestamp + 2 x int16, PID_OFF on 0x602):
    # 34 + 48 + 13 + floor(81 / 4) = 115 bits per ms of 1 Mbit/s = 11.5 %
    row = next(line for line in out.splitlines() if line.startswith("XCP DAQ ODT0"))
    assert row.split()[3:5] == ["0x602", "6"] and row.split()[-1] == "11.50%"
    total = float(next(line for line in out.splitlines() if line.startswith("total")).split()[-1].rstrip("%"))
    assert total == pytest.approx(base + 11.5, abs=0.01)
    assert total <= 70.0                                           # the goal, worst-case stuffing
    # every frame of the schedule is in the table: the DBC's cyclic messages, each at its cycle
    cyclic = {m.name for m in dbc.load().messages if m.cycle_time}
    assert {line.split()[0] for line in out.splitlines()[2:-1]} == cyclic | {"XCP"}
    assert main(["busload", "--daq", "angle_deg,target_deg,estimate_deg,k1"]) == 1   # 8 bytes: no PID_OFF frame
    assert "use --daq-pid" in capsys.readouterr().err


def test_the_readme_bus_load_figures_are_the_commands(capsys):
    """Each `etc-bench busload ...` of the README's "Bus load" paragraph, run, prints the total
    the README gives right after it (the --daq-pid list's stayed at 94.1 % when ETC_SUPPLY's MAC
    made it 94.6 %)."""
    import re
    from pathlib import Path

    from bench.cli import main

    text = " ".join(Path(dbc.__file__).parents[1].joinpath("README.md").read_text().split())
    start = text.index("**Bus load** (`etc-bench busload --daq`")
    para = text[start:text.index("**A calibration write shows", start)]
    claims = [("--daq", "69.6"), ("--daq target_deg,estimate_deg,duty_pct", "71.6"),
              ("--daq angle_deg,target_deg,estimate_deg,k1,k2,duty_pct,state,step_counter --daq-pid", None)]
    for args, figure in claims:
        assert f"`etc-bench busload {args}`" in para, args
        if figure is None:                                   # the figure right after the command
            figure = re.search(re.escape(f"`etc-bench busload {args}`") + r": (\d+\.\d) %", para).group(1)
        else:
            assert f"{figure} %" in para
        assert main(["busload", *args.split()]) == 0
        total = next(ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("total")).split()[-1]
        assert total == f"{float(figure):.2f}%", (args, total, figure)


def test_event_driven_frames_are_declared_event():
    db = dbc.load()
    sends = {m.name: m.send_type for m in db.messages}
    assert sends[dbc.MOTOR_CMD] == sends[dbc.STATUS] == "Event"     # once per received ETC_TPS frame
    assert {sends[n] for n in (dbc.TPS, dbc.PEDAL, dbc.SUPPLY, dbc.TRUTH)} == {"Cyclic"}


def test_an_unreadable_secret_file_is_a_one_line_error(tmp_path, capsys, monkeypatch):
    import signal

    from ecu.cli import main

    monkeypatch.setattr(signal, "signal", lambda *a: None)   # keep pytest's handlers (the CLI installs its own)
    monkeypatch.delenv("ETC_XCP_SECRET", raising=False)
    assert main(["-i", "virtual", "--set", f"xcp.secret_file={tmp_path / 'none'}"]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "cannot read XCP secret file" in err
    (tmp_path / "empty").write_text("\n")
    assert main(["-i", "virtual", "--set", f"xcp.secret_file={tmp_path / 'empty'}"]) == 1
    assert "is empty" in capsys.readouterr().err


# -- the node: what a master sees on the bus while a response waits -----------------------------
def a2l_tree():
    from pya2l.parser import A2lParser

    with A2lParser() as parser:
        return parser.tree_from_a2l((ROOT / "ecu" / "etc.a2l").read_bytes())


def if_data(params) -> list:
    """pya2l's IF_DATA parameters (it parses them without an A2ML) as plain values: numbers,
    names, strings, and (block name, [its values]) for a /begin ... /end block."""
    out = []
    for g in params:
        if g.HasField("Generic"):
            out.append((g.Generic.Name.Value, if_data(g.Generic.Element)))
        else:
            kind = next(k for k in ("Long", "Float", "Identifier", "String", "Tag") if g.HasField(k))
            out.append(getattr(g, kind).Value)
    return out


def blocks(values: list, name: str) -> list[list]:
    """The values of every block ``name`` among ``values``."""
    return [v[1] for v in values if isinstance(v, tuple) and v[0] == name]


def xcp_frame(*parts, extended=False):
    import can

    data = b"".join(p if isinstance(p, bytes) else bytes((p,)) for p in parts)
    return can.Message(arbitration_id=0x600, is_extended_id=extended, data=data)


@pytest.fixture
def node_bus(monkeypatch):
    """An stbc EcuNode on a FakeBus and a FakeClock; its controller builds take BUILD_S."""
    import ecu.node.io as io
    from support import FakeBus, FakeClock, InProcessBuilder

    monkeypatch.setenv("ETC_XCP_SECRET", SECRET.decode())
    clock = FakeClock()
    monkeypatch.setattr(io, "time", clock)
    bus = FakeBus(clock)
    core = new_core("stbc")
    core.builder = InProcessBuilder(clock, BUILD_S)
    return io.EcuNode(bus, core), bus, clock


BUILD_S = 1.0


def res_frames(bus):
    return [(t, bytes(m.data)) for t, m in bus.sent if m.arbitration_id == 0x601]


def test_a_structural_write_sends_ev_cmd_pending_every_t1_half_until_its_response(node_bus):
    """ASAM XCP: while a command's response waits, the slave sends EV_CMD_PENDING and the master
    restarts its time-out T1 at each (T1 as the A2L declares it: what CANape and INCA use). A
    build that takes 1 s (clock of the test's own): the first event and each next one come
    T1/2 apart, so no gap from the command to its response reaches T1."""
    node, bus, clock = node_bus
    core = node.core
    (xcp,) = [v for d in a2l_tree().PROJECT.MODULE[0].IF_DATA if d.Name.Value == "XCP" for v in [if_data(d.Blob)]]
    t1 = blocks(xcp, "PROTOCOL_LAYER")[0][1] / 1000.0           # T1 follows the version (ms)
    assert t1 < BUILD_S
    connect_unlocked(core)
    data = struct.pack("<3d", 40.0, 50.0, 60.0)
    commands = [(0xF6, 0, 0, 0, u32(address_of(core, "stbc.fuzzy_k1_peaks")))]
    commands += [(0xF0, len(data[k:k + 6]), data[k:k + 6]) for k in range(0, len(data), 6)]
    for command in commands[:-1]:
        bus.feed(xcp_frame(*command))
        node._pass()
    assert [d for _, d in res_frames(bus)] == [b"\xff"] * (len(commands) - 1)
    bus.sent.clear()
    t0 = clock.t
    bus.feed(xcp_frame(*commands[-1]))                           # the completing DOWNLOAD
    while not any(d[:1] in (b"\xff", b"\xfe") for _, d in res_frames(bus)) and clock.t < t0 + 5 * BUILD_S:
        node._pass()
    res = res_frames(bus)
    assert res[-1][1] == b"\xff" and res[-1][0] - t0 >= BUILD_S  # answered when the build ended
    events = [t for t, d in res[:-1]]
    assert {d for _, d in res[:-1]} == {b"\xfd\x05"}            # EV_CMD_PENDING, nothing else
    gaps = [b - a for a, b in zip([t0] + events, events + [res[-1][0]])]
    assert max(gaps) < t1                                        # the master's time-out never expires
    assert gaps[0] == pytest.approx(t1 / 2, abs=0.005)          # the first well inside T1
    assert all(g == pytest.approx(t1 / 2, abs=0.005) for g in gaps[1:-1])   # then every T1/2
    assert len(events) == pytest.approx(BUILD_S / (t1 / 2), abs=2)


def test_xcp_and_uds_requests_on_29_bit_identifiers_are_not_executed(node_bus):
    """The A2L's CAN_ID_MASTER 0x600 and UDS's 0x7E0 (ISO-TP normal addressing) are 11-bit
    identifiers: a 29-bit frame with the same number is another frame, never executed."""
    import can

    node, bus, _ = node_bus
    connect = (0xFF, 0x00)
    bus.feed(xcp_frame(*connect, extended=True))
    node._pass()
    assert res_frames(bus) == [] and not node.core.xcp.connected
    bus.feed(xcp_frame(*connect))
    node._pass()
    assert [d[:1] for _, d in res_frames(bus)] == [b"\xff"] and node.core.xcp.connected

    def uds_answers():
        return [bytes(m.data)[:3] for _, m in bus.sent if m.arbitration_id == 0x7E8]
    tester_present = bytes((0x02, 0x3E, 0x00)) + b"\xcc" * 5
    bus.feed(can.Message(arbitration_id=0x7E0, is_extended_id=True, data=tester_present))
    node._pass()
    assert uds_answers() == []
    bus.feed(can.Message(arbitration_id=0x7E0, is_extended_id=False, data=tester_present))
    node._pass()
    assert uds_answers() == [bytes((0x02, 0x7E, 0x00))]
    # nor is a 29-bit frame numbered as a DBC message: a well-formed ETC_TPS payload on 0x0B0
    # extended is an unknown frame, and no control step answers it
    tps = CODEC.encode(dbc.TPS, {"TPS1_Voltage": 1.0, "TPS2_Voltage": 4.0}, 0)
    sent, unknown = len(bus.sent), node.core.faults.unknown_id
    assert unknown == 2                       # the 29-bit CONNECT and TesterPresent above
    bus.feed(can.Message(arbitration_id=0x0B0, is_extended_id=True, data=tps))
    node._pass()
    assert node.core.faults.unknown_id == 3 and len(bus.sent) == sent and node.core.steps == 0


def test_each_daq_list_sends_on_the_can_id_the_a2l_declares_and_pid_off_is_declared(core):
    """pya2l reads the A2L's XCP_ON_CAN DAQ_LIST_CAN_ID n FIXED id and DAQ's PID_OFF_SUPPORTED
    (ASAM XCP's IF_DATA: a flag of the DAQ block, after TIMESTAMP_SUPPORTED); four lists of one
    ODT, two with a PID and two PID_OFF, each go out on the identifier declared for it."""
    tree = a2l_tree()
    (xcp,) = [if_data(d.Blob) for d in tree.PROJECT.MODULE[0].IF_DATA if d.Name.Value == "XCP"]
    (daq,) = blocks(xcp, "DAQ")
    assert "PID_OFF_SUPPORTED" in daq
    (on_can,) = blocks(xcp, "XCP_ON_CAN")
    declared = {}
    for entry in blocks(on_can, "DAQ_LIST_CAN_ID"):
        number, kind, can_id = entry
        assert kind == "FIXED"
        declared[number] = can_id
    assert sorted(declared) == [0, 1, 2, 3]
    connect_unlocked(core)
    assert cmd(core, 0xDA)[1] & 0x20                               # GET_DAQ_PROCESSOR_INFO: PID_OFF
    s = meas(core, "state")
    setup = [(0xD6,), (0xD5, 0, u16(4))] + [(0xD4, 0, u16(n), 1) for n in range(4)]
    setup += [(0xD3, 0, u16(n), 0, 1) for n in range(4)]
    for n in range(4):
        setup += [(0xE2, 0, u16(n), 0, 0), (0xE1, 0xFF, 1, 0, u32(s.address)),
                  (0xE0, 0x20 if n % 2 else 0x00, u16(n), u16(0), 1, 0), (0xDE, 2, u16(n))]
    for command in setup + [(0xDD, 1)]:
        assert cmd(core, *command)[0] == 0xFF, command
    core.xcp_tx.clear()
    step(core, 0)
    state = bytes((core.state,))
    # lists 0 and 2: PID (absolute ODT number: the list's one ODT) + state; 1 and 3: state alone
    assert sorted(core.xcp_tx) == sorted([(declared[0], b"\x00" + state), (declared[1], state),
                                          (declared[2], b"\x02" + state), (declared[3], state)])


#: ASAM XCP's PAGE access rules (IF_DATA XCP, SEGMENT/PAGE): whether the access is allowed
#: when the other party (XCP for the ECU's access, the ECU for XCP's) is on the same page
_PAGE_RULES = {"NOT_ALLOWED": {True: False, False: False}, "DONT_CARE": {True: True, False: True},
               "WITH_XCP_ONLY": {True: True, False: False}, "WITHOUT_XCP_ONLY": {True: False, False: True},
               "WITH_ECU_ONLY": {True: True, False: False}, "WITHOUT_ECU_ONLY": {True: False, False: True}}


def _rule(text: str, prefix: str) -> dict:
    assert text.startswith(prefix), text
    return _PAGE_RULES[text[len(prefix):]]


def test_the_a2l_page_access_rules_are_what_the_slave_does(core):
    """pya2l reads the calibration segment's PAGE rules; the slave, with the ECU and XCP on every
    combination of the two pages, allows exactly the ECU page switches, XCP reads and XCP writes
    those rules allow."""
    from support import InProcessBuilder

    tree = a2l_tree()
    (segment,) = [s for s in tree.PROJECT.MODULE[0].MOD_PAR.MEMORY_SEGMENT if s.Name.Value == "Calibration"]
    (xcp,) = [if_data(d.Blob) for d in segment.IF_DATA if d.Name.Value == "XCP"]
    (seg,) = blocks(xcp, "SEGMENT")
    rules = {}
    for page in blocks(seg, "PAGE"):
        number, ecu, read, write = page[:4]
        rules[number] = (_rule(ecu, "ECU_ACCESS_"), _rule(read, "XCP_READ_ACCESS_"), _rule(write, "XCP_WRITE_ACCESS_"))
    assert sorted(rules) == [0, 1]
    core.builder = InProcessBuilder()                 # page switches build in this process, at once
    connect_unlocked(core)
    k1 = address_of(core, "bc.k1")
    for ecu_page in (0, 1):
        for xcp_page in (0, 1):
            same = ecu_page == xcp_page
            assert cmd(core, 0xEB, 0x02, 0, xcp_page) == b"\xff"          # XCP onto its page
            ecu_ok = cmd(core, 0xEB, 0x01, 0, ecu_page) == b"\xff"        # then the ECU onto its
            assert ecu_ok == rules[ecu_page][0][same], (ecu_page, xcp_page)
            assert cmd(core, 0xEA, 0x01, 0) == bytes((0xFF, 0, 0, ecu_page))
            r = cmd(core, 0xF4, 7, 0, 0, u32(k1))
            assert (r[0] == 0xFF) == rules[xcp_page][1][same], (ecu_page, xcp_page, r)
            value = struct.pack("<d", K1_REF)
            written = download(core, k1, value) == b"\xff"
            assert written == rules[xcp_page][2][same], (ecu_page, xcp_page)


# -- writes to the controllers the ECU does not run are checked too ------------------------------
def test_writes_to_a_controller_that_neither_runs_nor_stands_by_are_checked_and_the_saved_page_starts(
        monkeypatch, tmp_path):
    """sbcklf runs, bc stands by: a value of kf-stbc or sbcklf-ma that building that controller
    refuses (fuzzy peaks not increasing, a KLF of half a cell) answers ERR_OUT_OF_RANGE and leaves
    the working page as it was, on either page the ECU runs; values it accepts are stored. The
    working page saved after it (ecu --save-calibration) starts the ECU with every controller."""
    from ecu.cli import _save_calibration
    from ecu.control.registry import CONTROLLERS

    monkeypatch.setenv("ETC_XCP_SECRET", SECRET.decode())
    core = new_core("sbcklf")
    core.builder.close()
    core.builder = __import__("support").InProcessBuilder()
    connect_unlocked(core)
    peaks, n = address_of(core, "kf_stbc.fuzzy_k1_peaks"), address_of(core, "klf_ma.N")
    decreasing = struct.pack("<3d", 472.1, 128.19, 34.808)          # the file's set, reversed
    for ecu_page in (1, 0):
        assert cmd(core, 0xEB, 0x01, 0, ecu_page) == b"\xff"
        assert download(core, peaks, decreasing) == b"\xfe\x22"
        assert list(struct.unpack("<3d", upload(core, peaks, 24))) == TOML["kf-stbc"]["fuzzy_k1_peaks"]
        assert download(core, n, struct.pack("<d", 7.5)) == b"\xfe\x22"
        assert struct.unpack("<d", upload(core, n, 8))[0] == TOML["klf-ma"]["N"]
        step(core, ecu_page)
    assert download(core, peaks, struct.pack("<3d", 40.0, 50.0, 60.0)) == b"\xff"   # a valid set: stored
    assert download(core, n, struct.pack("<d", 8.0)) == b"\xff"
    assert cmd(core, 0xEB, 0x01, 0, 1) == b"\xff"
    saved = tmp_path / "working.toml"
    _save_calibration(core, str(saved))
    loaded = calibration.load(saved)
    assert loaded["kf-stbc"]["fuzzy_k1_peaks"] == [40.0, 50.0, 60.0] and loaded["klf-ma"]["N"] == 8.0
    for name in CONTROLLERS:                                        # ecu --calibration FILE --controller NAME
        EcuCore(CODEC, loaded, make(name, loaded, 1e-3))


# -- what the ECU runs is what was accepted ------------------------------------------------------
def test_a_page_switch_runs_the_accepted_values_not_a_half_written_characteristic(monkeypatch):
    """A DOWNLOAD that has not yet completed bc.k1 (byte 6 of its FLOAT64 set to 0xFF: about
    1.3e5, outside the A2L's LIMITS 0.001 .. 300) stays on the working page unchecked; a page
    switch away and back runs the value accepted before it (the file's k1), and the completing
    byte is checked as any write is: out of the limits answers ERR_OUT_OF_RANGE."""
    monkeypatch.setenv("ETC_XCP_SECRET", SECRET.decode())
    core = new_core("bc")
    core.builder = __import__("support").InProcessBuilder()
    connect_unlocked(core)
    k1 = address_of(core, "bc.k1")
    half = bytearray(struct.pack("<d", K1_REF))
    half[6] = 0xFF
    assert not 1e-3 <= struct.unpack("<d", half)[0] <= 300.0       # what the bytes would say
    assert cmd(core, 0xF6, 0, 0, 0, u32(k1 + 6)) == b"\xff"
    assert cmd(core, 0xF0, 1, b"\xff") == b"\xff"                   # incomplete: nothing checked yet
    assert cmd(core, 0xEB, 0x01, 0, 0) == b"\xff"
    step(core, 0)
    assert cmd(core, 0xEB, 0x01, 0, 1) == b"\xff"
    status, _ = step(core, 1)
    assert core.controller.k1 == K1_REF and core.cal["bc"]["k1"] == K1_REF
    assert status[1]["GainK1"] == pytest.approx(K1_REF, abs=0.1)
    assert core.working_calibration()["bc"]["k1"] == K1_REF
    # the half-written bytes are still on the working page (XCP reads them back, as RAM holds them)
    assert upload(core, k1, 8) == bytes(half)
    # completing them: checked against the limits, refused, the accepted value back on the page
    assert cmd(core, 0xF6, 0, 0, 0, u32(k1 + 7)) == b"\xff"
    assert cmd(core, 0xF0, 1, bytes((half[7],))) == b"\xfe\x22"
    assert upload(core, k1, 8) == struct.pack("<d", K1_REF)
    step(core, 2)
    assert core.controller.k1 == K1_REF
    core.builder.close()


def test_a_refused_download_leaves_the_mta_where_it_was(core):
    """XCP 1.x: the MTA is post-incremented by the data a DOWNLOAD has taken; a refused one
    (ERR_OUT_OF_RANGE, ERR_WRITE_PROTECTED, ERR_ACCESS_DENIED) has taken none, so the MTA stays
    (as in Vector's reference slave, XCPlite: the MTA advances after the write succeeded) and a
    master repeating the command writes the same bytes, not the next characteristic's."""
    connect_unlocked(core)
    k1 = address_of(core, "bc.k1")
    ref = struct.pack("<d", K1_REF)
    bad = struct.pack("<d", 500.0)                                  # above the A2L's 300
    assert cmd(core, 0xF6, 0, 0, 0, u32(k1)) == b"\xff"
    assert cmd(core, 0xF0, 6, bad[:6]) == b"\xff"                   # MTA -> k1 + 6
    assert cmd(core, 0xF0, 2, bad[6:]) == b"\xfe\x22"
    assert cmd(core, 0xF5, 2) == b"\xff" + ref[6:]                  # UPLOAD from the MTA: still k1 + 6
    # repeating with a good tail completes k1 (the head back as accepted: the file's value)
    good = struct.pack("<d", 50.0)
    assert cmd(core, 0xF6, 0, 0, 0, u32(k1)) == b"\xff"
    assert cmd(core, 0xF0, 6, good[:6]) == b"\xff"
    assert cmd(core, 0xF0, 2, bad[6:]) == b"\xfe\x22"
    assert cmd(core, 0xF0, 2, good[6:]) == b"\xff"
    assert upload(core, k1, 8) == ref[:6] + good[6:]
    # a DOWNLOAD whose response waits (bc's velocity filter: a new controller) advances it when accepted
    core.builder.close()
    core.builder = __import__("support").InProcessBuilder()
    vf = address_of(core, "bc.velocity_filter_hz")
    assert download(core, vf, struct.pack("<d", 30.0)) == b"\xff"
    assert cmd(core, 0xF5, 2) == b"\xff" + upload(core, vf + 8, 2)
    # the reference page is write protected: the MTA stays at k1
    assert cmd(core, 0xEB, 0x02, 0, 0) == b"\xff"
    assert cmd(core, 0xF6, 0, 0, 0, u32(k1)) == b"\xff"
    assert cmd(core, 0xF0, 2, good[:2]) == b"\xfe\x23"
    assert cmd(core, 0xF5, 2) == b"\xff" + ref[:2]
    # unmapped memory: denied, the MTA stays (the next UPLOAD is denied at the same address)
    assert cmd(core, 0xF6, 0, 0, 0, u32(0x7000_0000 - 1)) == b"\xff"
    assert cmd(core, 0xF0, 1, b"\x00") == b"\xfe\x24"
    assert cmd(core, 0xF5, 1) == b"\xfe\x24"


# -- the address map: one canonical order, and the EPK that identifies it ------------------------
def _a2l_module():
    """The packaged A2L's MODULE as pya2l reads it."""
    from pya2l.parser import A2lParser

    with A2lParser() as parser:
        tree = parser.tree_from_a2l((ROOT / "ecu" / "etc.a2l").read_bytes())
    return tree.PROJECT.MODULE[0]


def _a2l_epk(module):
    """The A2L's EPK and ADDR_EPK."""
    return module.MOD_PAR.EPK.Identifier.Value, module.MOD_PAR.ADDR_EPK[0].Address.Value


def _reads_epk(core, address, epk):
    return upload(core, address, len(epk)).decode("ascii")


def test_the_address_map_does_not_depend_on_the_key_order_of_the_calibration_file(tmp_path, monkeypatch):
    """A calibration file whose [bc] has k2 before k1 (same values): every characteristic at the
    packaged A2L's address, bc.k1 there reads the file's k1, and the EPK at the A2L's ADDR_EPK is
    the A2L's EPK."""
    monkeypatch.setenv("ETC_XCP_SECRET", SECRET.decode())
    text = Path(calibration.DEFAULT_PATH).read_text()
    k1_line = next(line for line in text.splitlines() if line.startswith("k1 = ") and float(line[5:]) == K1_REF)
    k2_line = f"k2 = {TOML['bc']['k2']}"
    assert text.count(k1_line + "\n" + k2_line) == 1
    path = tmp_path / "reordered.toml"
    path.write_text(text.replace(k1_line + "\n" + k2_line, k2_line + "\n" + k1_line))
    cal = calibration.load(path)
    assert list(cal["bc"]).index("k2") < list(cal["bc"]).index("k1")
    core = EcuCore(CODEC, cal, make("bc", cal, 1e-3))
    module = _a2l_module()
    addresses = {c.Name.Value: c.Address.Value for c in module.CHARACTERISTIC}
    assert {c.name: c.address for c in core.xcp.pages.chars} == addresses
    connect_unlocked(core)
    assert struct.unpack("<d", upload(core, addresses["bc.k1"], 8))[0] == K1_REF
    assert struct.unpack("<d", upload(core, addresses["bc.k2"], 8))[0] == TOML["bc"]["k2"]
    epk, addr_epk = _a2l_epk(module)
    assert _reads_epk(core, addr_epk, epk) == epk


def test_a_layout_other_than_the_a2ls_has_another_epk(monkeypatch):
    """A list of another length (a fuzzy set of four peaks) shifts every address after it: the
    ECU's EPK, read at the packaged A2L's ADDR_EPK, differs from that A2L's EPK, as a tool
    compares at CONNECT; the A2L written for that calibration has the EPK that ECU reports."""
    from ecu.diagnostics.dids import software_version
    from ecu.xcp import a2l

    monkeypatch.setenv("ETC_XCP_SECRET", SECRET.decode())
    epk, addr_epk = _a2l_epk(_a2l_module())
    core = new_core("bc", **{"stbc.fuzzy_k1_peaks": "10,20,30,40"})
    connect_unlocked(core)
    assert _reads_epk(core, addr_epk, epk) != epk
    text = a2l.write(core.cal, software_version(), 1_000_000)
    (own,) = [line.split('"')[1] for line in text.splitlines() if line.strip().startswith("EPK ")]
    assert own != epk and _reads_epk(core, addr_epk, own) == own


def test_get_id_asam_mc2_epk_is_the_a2ls_epk_and_what_addr_epk_holds(core):
    """GET_ID (0xFA) of the identification type ASAM-MC2 EPK (5), before any UNLOCK: positive,
    mode 0 (the text is uploaded from the MTA GET_ID set: a CAN response has no room for it),
    length 16; UPLOAD from there reads the packaged A2L's MOD_PAR EPK (pya2l), which SHORT_UPLOAD
    reads at its ADDR_EPK too. ASCII text (0) and the A2L name (1) answer as well; the types the
    ECU has nothing for (the A2L's path, URL and upload, 6, 7, user defined) are ERR_OUT_OF_RANGE."""
    epk, addr_epk = _a2l_epk(_a2l_module())
    assert len(epk) == 16 and addr_epk == 0x30000
    assert cmd(core, 0xFF, 0x00)[0] == 0xFF
    assert cmd(core, 0xFA, 0x05) == b"\xff\x00\x00\x00" + u32(16)
    text = cmd(core, 0xF5, 7)[1:] + cmd(core, 0xF5, 7)[1:] + cmd(core, 0xF5, 2)[1:]
    assert text.decode("ascii") == epk
    assert _reads_epk(core, addr_epk, epk) == epk
    version = dids.software_version().encode("ascii")
    assert cmd(core, 0xFA, 0x00) == b"\xff\x00\x00\x00" + u32(len(version))
    assert upload_mta(core, len(version)) == version
    assert cmd(core, 0xFA, 0x01) == b"\xff\x00\x00\x00" + u32(3)
    assert upload_mta(core, 3) == b"etc"
    for kind in (2, 3, 4, 6, 7, 0x80, 0xDB, 0xFF):
        assert cmd(core, 0xFA, kind) == b"\xfe\x22", kind


def upload_mta(core, n):
    """``n`` bytes by UPLOAD from the MTA."""
    out = b""
    while n:
        r = cmd(core, 0xF5, min(7, n))
        assert r[0] == 0xFF, r
        out += r[1:]
        n -= len(r) - 1
    return out


def test_write_daq_on_a_running_list_is_err_daq_active(core):
    """A running DAQ list's entries cannot change (its readers were compiled at start): WRITE_DAQ
    with the pointer SET_DAQ_PTR left on it answers ERR_DAQ_ACTIVE (0x11 in the standard's table),
    and the DTOs keep the layout the list started with (one ODT: PID, angle_deg, target_deg)."""
    connect_unlocked(core)
    assert cmd(core, 0xD6) == b"\xff"
    assert cmd(core, 0xD5, 0, u16(1)) == b"\xff"
    assert cmd(core, 0xD4, 0, u16(0), 1) == b"\xff"
    assert cmd(core, 0xD3, 0, u16(0), 0, 2) == b"\xff"
    assert cmd(core, 0xE2, 0, u16(0), 0, 0) == b"\xff"
    assert cmd(core, 0xE1, 0xFF, 2, 0, u32(0x20000)) == b"\xff"   # entry 0: angle_deg; the pointer -> entry 1
    assert cmd(core, 0xE1, 0xFF, 2, 0, u32(0x20002)) == b"\xff"   # entry 1: target_deg
    assert cmd(core, 0xE0, 0x00, u16(0), u16(0), 1, 0) == b"\xff"  # event 0, no timestamp
    assert cmd(core, 0xE2, 0, u16(0), 0, 1) == b"\xff"             # the pointer on entry 1
    assert cmd(core, 0xDE, 1, u16(0)) == b"\xff\x00"               # start: first PID 0
    assert cmd(core, 0xE1, 0xFF, 1, 0, u32(0x2000C)) == b"\xfe\x11"   # ERR_DAQ_ACTIVE
    core.xcp_tx.clear()
    step(core, 0)
    (dto,) = [data for _, data in core.xcp_tx]
    assert len(dto) == 1 + 2 + 2 and dto[0] == 0x00                 # PID 0, two SWORDs
    assert cmd(core, 0xDE, 0, u16(0)) == b"\xff\x00"               # stopped: writable again
    assert cmd(core, 0xE2, 0, u16(0), 0, 1) == b"\xff"
    assert cmd(core, 0xE1, 0xFF, 1, 0, u32(0x2000C)) == b"\xff"


# -- the session ends: no DTO afterwards ---------------------------------------------------------
def _unlock_daq_only(core):
    """CONNECT and UNLOCK of DAQ alone (CAL/PAG stays locked); the key by hmac, as connect_unlocked."""
    import hashlib
    import hmac

    assert cmd(core, 0xFF, 0x00)[0] == 0xFF
    r = cmd(core, 0xF8, 0x00, 0x04)
    seed = r[2:2 + r[1]]
    key = hmac.new(SECRET, b"\x04" + seed, hashlib.sha256).digest()[:6]
    assert cmd(core, 0xF7, 6, key) == b"\xff\x01"              # CAL/PAG still protected


def _start_one_list(core):
    """One DAQ list, one ODT, target_deg, at the 1 ms event, running."""
    t = meas(core, "target_deg")
    for command in ((0xD6,), (0xD5, 0, u16(1)), (0xD4, 0, u16(0), 1), (0xD3, 0, u16(0), 0, 1),
                    (0xE2, 0, u16(0), 0, 0), (0xE1, 0xFF, 2, 0, u32(t.address)),
                    (0xE0, 0x00, u16(0), u16(0), 1, 0), (0xDE, 1, u16(0))):
        assert cmd(core, *command)[0] == 0xFF, command


@pytest.mark.parametrize("key", [bytes(6), bytes(5)], ids=["wrong key", "key of the wrong length"])
def test_a_wrong_key_ends_the_session_and_its_daq_lists_stop(core, key):
    """ASAM XCP: a wrong key answers ERR_ACCESS_LOCKED and the slave goes to the DISCONNECTED
    state, as DISCONNECT does; a disconnected slave sends no DTOs (Vector's XCP basic driver:
    the wrong key calls XcpDisconnect, which stops all DAQ lists). The ECU went on sending the
    running list's DTOs after the session had ended, to a master it no longer answered."""
    _unlock_daq_only(core)
    _start_one_list(core)
    core.xcp_tx.clear()
    step(core, 0)
    assert [i for i, _ in core.xcp_tx] == [0x602]                  # running
    core.xcp_tx.clear()
    assert cmd(core, 0xF8, 0x00, 0x01)[1] == 6                     # the seed of CAL/PAG
    assert cmd(core, 0xF7, len(key), key) == b"\xfe\x25"           # ERR_ACCESS_LOCKED
    assert cmd(core, 0xFD) is None                                 # disconnected: silent
    for k in range(1, 4):
        step(core, k)
    assert core.xcp_tx == []                                       # and no DTO either
    assert cmd(core, 0xFF, 0x00)[0] == 0xFF
    assert cmd(core, 0xFD)[1] & 0x40 == 0                          # GET_STATUS: DAQ not running


# -- a refused DOWNLOAD takes none of its bytes --------------------------------------------------
def _a2l_addresses():
    return {c.Name.Value: c.Address.Value for c in _a2l_module().CHARACTERISTIC}


def test_a_refused_download_leaves_the_next_characteristics_bytes_as_they_were(core):
    """The README: a value outside the limits answers ERR_OUT_OF_RANGE and leaves the working page
    as it was, and the MTA stays (the DOWNLOAD took no data). A DOWNLOAD that completes bc.k1 with
    a value above its UpperLimit and carries on into bc.k2 (the next CHARACTERISTIC, 8 bytes on
    in the A2L pya2l reads; a master merging neighbouring characteristics into one transfer, as
    pyxcp's push does) was refused, but bc.k2's first bytes stayed written: UPLOAD and
    BUILD_CHECKSUM (CRC-32 here by binascii) of the page read bytes no master had had accepted."""
    import binascii

    addresses = _a2l_addresses()
    k1, k2 = addresses["bc.k1"], addresses["bc.k2"]
    assert k2 == k1 + 8
    connect_unlocked(core)
    before = upload(core, k1, 16)
    assert struct.unpack("<2d", before) == (K1_REF, TOML["bc"]["k2"])
    bad = struct.pack("<d", 500.0)                                 # above bc.k1's 300
    assert cmd(core, 0xF6, 0, 0, 0, u32(k1)) == b"\xff"
    assert cmd(core, 0xF0, 6, bad[:6]) == b"\xff"
    assert cmd(core, 0xF0, 6, bad[6:] + b"\x11\x22\x33\x44") == b"\xfe\x22"
    assert upload(core, k1, 16) == before
    assert cmd(core, 0xF6, 0, 0, 0, u32(k1)) == b"\xff"
    assert cmd(core, 0xF3, 0, 0, 0, u32(16)) == struct.pack("<BBHI", 0xFF, 0x09, 0, binascii.crc32(before))


def test_a_download_whose_build_is_refused_leaves_the_next_characteristics_bytes_as_they_were(core):
    """The same when the completed characteristic is structural (bc.velocity_filter_hz: a new bc,
    built off the control thread) and the build refuses it: the old value comes back, and so do
    the bytes the same DOWNLOAD wrote into the next characteristic (bc.friction_band_rad_s)."""
    from support import InProcessBuilder

    addresses = _a2l_addresses()
    vf, band = addresses["bc.velocity_filter_hz"], addresses["bc.friction_band_rad_s"]
    assert band == vf + 8
    core.builder.close()
    core.builder = InProcessBuilder(refuse=ValueError("the build refuses it"))
    connect_unlocked(core)
    before = upload(core, vf, 16)
    new = struct.pack("<d", 30.0)                                  # inside the limits [0, 500]
    assert cmd(core, 0xF6, 0, 0, 0, u32(vf)) == b"\xff"
    assert cmd(core, 0xF0, 6, new[:6]) == b"\xff"
    assert cmd(core, 0xF0, 6, new[6:] + b"\x11\x22\x33\x44") == b"\xfe\x22"   # once the build ended
    assert cmd(core, 0xF5, 1) == b"\xff" + before[6:7]             # the MTA stayed at vf + 6
    assert upload(core, vf, 16) == before


# -- one address space: address extension 0 -----------------------------------------------------
def test_an_address_extension_the_a2l_does_not_declare_is_out_of_range(core):
    """The A2L (pya2l) puts every CHARACTERISTIC and MEASUREMENT in address extension 0 (none has
    an ECU_ADDRESS_EXTENSION) and the calibration SEGMENT in extension 0: the ECU has no other
    address space. SET_MTA, SHORT_UPLOAD and WRITE_DAQ with another extension ignored it and
    reached extension 0's memory (SHORT_UPLOAD at extension 5 read bc.k1). Now they answer
    ERR_OUT_OF_RANGE (a parameter out of range) and leave the MTA and the DAQ entry alone."""
    module = _a2l_module()
    for item in list(module.CHARACTERISTIC) + list(module.MEASUREMENT):
        assert not item.HasField("ECU_ADDRESS_EXTENSION"), item.Name.Value
    (segment,) = [s for s in module.MOD_PAR.MEMORY_SEGMENT if s.Name.Value == "Calibration"]
    (xcp,) = [if_data(d.Blob) for d in segment.IF_DATA if d.Name.Value == "XCP"]
    (seg,) = blocks(xcp, "SEGMENT")
    assert seg[2] == 0                                         # SEGMENT index pages ADDRESS_EXTENSION ...
    k1 = {c.Name.Value: c.Address.Value for c in module.CHARACTERISTIC}["bc.k1"]
    connect_unlocked(core)
    assert cmd(core, 0xF6, 0, 0, 0, u32(k1)) == b"\xff"
    for ext in (1, 5, 0xFF):
        assert cmd(core, 0xF6, 0, 0, ext, u32(0x30000)) == b"\xfe\x22", ext     # SET_MTA
        assert cmd(core, 0xF4, 4, 0, ext, u32(k1)) == b"\xfe\x22", ext          # SHORT_UPLOAD
    assert cmd(core, 0xF5, 7) == b"\xff" + struct.pack("<d", K1_REF)[:7]        # the MTA still at k1
    t = meas(core, "target_deg")
    for command in ((0xD6,), (0xD5, 0, u16(1)), (0xD4, 0, u16(0), 1), (0xD3, 0, u16(0), 0, 1),
                    (0xE2, 0, u16(0), 0, 0)):
        assert cmd(core, *command) == b"\xff", command
    assert cmd(core, 0xE1, 0xFF, 2, 1, u32(t.address)) == b"\xfe\x22"           # WRITE_DAQ
    assert cmd(core, 0xE1, 0xFF, 2, 0, u32(t.address)) == b"\xff"               # extension 0: the entry


# -- GET_SEED: its mode and resource ------------------------------------------------------------
def test_get_seed_mode_other_than_0_or_1_is_out_of_range_and_its_resource_one_supported_bit(core):
    """ASAM XCP GET_SEED: mode 0 asks for the (first part of the) seed of one resource, mode 1
    for the remaining part (its resource byte then "don't care"); there is no other mode, so any
    other is a parameter out of range: ERR_OUT_OF_RANGE (0x22), with or without a seed under way,
    and nothing changes (the seed given stays the one UNLOCK checks). Mode 1 with no mode 0
    before it is ERR_SEQUENCE (0x29). Mode 0 must name exactly one resource the slave has (CONNECT
    answers CAL/PAG 0x01 and DAQ 0x04): none, several at once, or one it lacks (STIM 0x08, PGM
    0x10, undefined bits) is ERR_OUT_OF_RANGE. The slave took every mode but 0 as mode 1."""
    import hashlib
    import hmac

    assert cmd(core, 0xFF, 0x00)[0] == 0xFF
    for mode in (2, 3, 0x80, 0xFF):
        assert cmd(core, 0xF8, mode, 0x01) == b"\xfe\x22", mode        # no seed under way
    assert cmd(core, 0xF8, 0x01, 0x01) == b"\xfe\x29"                  # mode 1 before mode 0
    for resource in (0x00, 0x05, 0x08, 0x10, 0x02, 0x20, 0x40, 0x80, 0xFF):
        assert cmd(core, 0xF8, 0x00, resource) == b"\xfe\x22", resource
    r = cmd(core, 0xF8, 0x00, 0x01)
    assert r[:2] == b"\xff\x06"
    seed = r[2:8]
    for mode in (2, 3, 0x80, 0xFF):
        assert cmd(core, 0xF8, mode, 0x04) == b"\xfe\x22", mode        # a seed under way: the same
    assert cmd(core, 0xF8, 0x01, 0xFF) == b"\xff\x00"                  # mode 1: nothing remains
    key = hmac.new(SECRET, b"\x01" + seed, hashlib.sha256).digest()[:6]
    assert cmd(core, 0xF7, 6, key) == b"\xff\x04"                      # CAL/PAG unlocked by that seed


# -- START_STOP_SYNCH: stopping never fails for a configuration reason -------------------------
def test_start_stop_synch_stop_selected_stops_them_whatever_their_configuration(core):
    """ASAM XCP START_STOP_SYNCH mode 2, "stop selected": every selected DAQ list stops and its
    selected flag is cleared. A configuration is checked to start a list (ERR_DAQ_CONFIG when
    its ODTs do not fit a DTO), never to stop one (Vector's XCP basic driver stops the selected
    lists without a check). List 0 runs and is selected; list 1, selected with one 7-byte entry
    (PID + 7 = 8 bytes), then gets a timestamp (PID + 2 + 7 > 8: it could not start). The slave
    checked both before stopping, answered ERR_DAQ_CONFIG, and list 0 went on sending."""
    connect_unlocked(core)
    s = meas(core, "state")
    setup = [(0xD6,), (0xD5, 0, u16(2)), (0xD4, 0, u16(0), 1), (0xD4, 0, u16(1), 1),
             (0xD3, 0, u16(0), 0, 1), (0xD3, 0, u16(1), 0, 1),
             (0xE2, 0, u16(0), 0, 0), (0xE1, 0xFF, 1, 0, u32(s.address)),
             (0xE2, 0, u16(1), 0, 0), (0xE1, 0xFF, 7, 0, u32(0x20000)),
             (0xE0, 0x00, u16(0), u16(0), 1, 0), (0xE0, 0x00, u16(1), u16(0), 1, 0),
             (0xDE, 1, u16(0)), (0xDE, 2, u16(0)), (0xDE, 2, u16(1)),
             (0xE0, 0x10, u16(1), u16(0), 1, 0)]                 # list 1 (stopped): timestamp on
    for command in setup:
        assert cmd(core, *command)[0] == 0xFF, command
    assert cmd(core, 0xDF, 0, u16(0))[1] == 0x41                  # list 0: selected, running
    assert cmd(core, 0xDF, 0, u16(1))[1] == 0x11                  # list 1: selected, timestamp
    core.xcp_tx.clear()
    step(core, 0)
    assert [i for i, _ in core.xcp_tx] == [0x602]
    assert cmd(core, 0xDD, 2) == b"\xff"                          # stop selected
    assert cmd(core, 0xDF, 0, u16(0))[1] == 0x00                  # stopped, no longer selected
    assert cmd(core, 0xDF, 0, u16(1))[1] == 0x10
    assert cmd(core, 0xFD)[1] & 0x40 == 0                         # GET_STATUS: no DAQ running
    core.xcp_tx.clear()
    step(core, 1)
    assert core.xcp_tx == []


# -- GET_DAQ_CLOCK: the DTO timestamps' clock, full width ----------------------------------------
def test_get_daq_clock_is_the_clock_the_dto_timestamps_carry_at_full_width(core):
    """ASAM XCP GET_DAQ_CLOCK answers the slave's free-running DAQ clock when the command was
    received (a DWORD), in the format GET_DAQ_RESOLUTION_INFO gives (and the A2L's
    TIMESTAMP_SUPPORTED: 1 tick of UNIT_1MS), the clock whose low TIMESTAMP_SIZE bytes (2 here,
    SIZE_WORD) the DTOs carry; the master extends the DTO timestamps' wrap with it. Here the
    clock is the control step count: between steps it is the last step's, the timestamp of the
    DTOs that step sent (not the next one's), and it goes on past 0xFFFF where the DTOs wrap."""
    (xcp,) = [if_data(d.Blob) for d in a2l_tree().PROJECT.MODULE[0].IF_DATA if d.Name.Value == "XCP"]
    (daq,) = blocks(xcp, "DAQ")
    assert blocks(daq, "TIMESTAMP_SUPPORTED") == [[1, "SIZE_WORD", "UNIT_1MS"]]
    connect_unlocked(core)
    assert cmd(core, 0xD9)[5:8] == bytes((0x62, 1, 0))             # 2 bytes, UNIT_1MS, 1 tick
    t = meas(core, "target_deg")
    for command in ((0xD6,), (0xD5, 0, u16(1)), (0xD4, 0, u16(0), 1), (0xD3, 0, u16(0), 0, 1),
                    (0xE2, 0, u16(0), 0, 0), (0xE1, 0xFF, 2, 0, u32(t.address)),
                    (0xE0, 0x10, u16(0), u16(0), 1, 0), (0xDE, 1, u16(0))):
        assert cmd(core, *command)[0] == 0xFF, command
    core.steps = 0x1_FFFD                                          # 131 s after the start
    for k, (ts, clock) in enumerate(((0xFFFE, 0x1_FFFE), (0xFFFF, 0x1_FFFF), (0x0000, 0x2_0000))):
        core.xcp_tx.clear()
        step(core, k)
        (dto,) = [d for _, d in core.xcp_tx]
        assert struct.unpack_from("<H", dto, 1)[0] == ts
        assert cmd(core, 0xDC) == struct.pack("<BBBBI", 0xFF, 0, 0, 0, clock)
        assert cmd(core, 0xDC) == struct.pack("<BBBBI", 0xFF, 0, 0, 0, clock)   # until the next step


# -- SYNCH while a response waits ---------------------------------------------------------------
def test_synch_while_a_response_waits_is_err_cmd_synch_and_abandons_that_command(stbc):
    """ASAM XCP: SYNCH, the master's pre-action after a command timed out, is always answered
    ERR_CMD_SYNCH (0xFE 0x00; no other response carries it, so the master knows every response
    after it is the next command's). The slave answered it ERR_CMD_BUSY while a structural
    write's build ran, and that write's response came later, after the master had given up on
    it: pyxcp takes each command the first response it has queued, so every later command got
    the one before it. Now SYNCH abandons the waiting command, as if it had not come: no response
    to it ever, its build forgotten, its bytes off the working page (the DOWNLOADs before it were
    answered: theirs stay), the MTA where it was; the master repeats it (the standard's action
    after SYNCH) and that one is answered. The same for SET_CAL_PAGE (the ECU keeps its page) and
    COPY_CAL_PAGE (the working page keeps its values)."""
    core = stbc
    old = core.controller
    peaks = address_of(core, "stbc.fuzzy_k1_peaks")
    before = upload(core, peaks, 24)
    data = struct.pack("<3d", 40.0, 50.0, 60.0)
    write_pending(core, "stbc.fuzzy_k1_peaks", data)
    assert cmd(core, 0xFC, wait=False) == b"\xfe\x00"                 # ERR_CMD_SYNCH, at once
    assert not core.rebuilding and core.xcp.pending_event() == []    # no EV_CMD_PENDING any more
    assert core.calibration_responses(wait_s=None) == []             # never answered
    assert core.cal["stbc"]["fuzzy_k1_peaks"] == PEAKS_REF
    assert core.working_calibration()["stbc"]["fuzzy_k1_peaks"] == PEAKS_REF
    assert cmd(core, 0xF5, 1) == b"\xff" + before[18:19]              # the MTA where the DOWNLOAD wrote
    assert upload(core, peaks, 24) == data[:18] + before[18:]        # its 6 bytes not written
    step(core, 0)
    assert core.controller is old
    assert cmd(core, 0xFC) == b"\xfe\x00"                             # (nothing waits: the same)
    # the command again, from SET_MTA: answered once its build has ended, the new set in force
    assert cmd(core, 0xF6, 0, 0, 0, u32(peaks + 18)) == b"\xff"
    assert cmd(core, 0xF0, 6, data[18:]) == b"\xff"
    step(core, 1)
    assert core.controller.tuner.config.k1_peaks == (40.0, 50.0, 60.0)
    assert upload(core, peaks, 24) == data
    # SET_CAL_PAGE (the ECU onto the reference page) abandoned: the ECU stays on the working page
    assert cmd(core, 0xEB, 0x01, 0, 0, wait=False) is None
    assert cmd(core, 0xFC, wait=False) == b"\xfe\x00"
    assert core.calibration_responses(wait_s=None) == []
    assert cmd(core, 0xEA, 0x01, 0) == b"\xff\x00\x00\x01"
    step(core, 2)
    assert core.controller.tuner.config.k1_peaks == (40.0, 50.0, 60.0)
    # COPY_CAL_PAGE 0 -> 1 (the page the ECU runs) abandoned: the working page as it was
    assert cmd(core, 0xE4, 0, 0, 0, 1, wait=False) is None
    assert cmd(core, 0xFC, wait=False) == b"\xfe\x00"
    assert core.calibration_responses(wait_s=None) == []
    assert upload(core, peaks, 24) == data
    assert core.working_calibration()["stbc"]["fuzzy_k1_peaks"] == [40.0, 50.0, 60.0]
