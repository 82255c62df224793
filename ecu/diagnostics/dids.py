"""The ECU's UDS data identifiers: encodings, and the table :class:`ecu.diagnostics.uds.UdsServer` serves.

All multi-byte values are big-endian. Angles are signed 16-bit in 0.01 deg; gains IEEE 754
float32 (the status frame's GainK1/K2 saturate at 127.5, UDS has full precision).

=======  ===========================  ====  ==========================================  =====
DID      name                         len   encoding                                    R/W
=======  ===========================  ====  ==========================================  =====
0xF195   software version             16    ASCII, space padded ("ETC-ECU 0.1.0")       R
0xF190   VIN                          17    ASCII ([uds] vin)                           R
0xF186   active diagnostic session    1     0x01 default, 0x03 extended                 R
0x0100   estimated throttle angle     2     int16, 0.01 deg (the angle the controller   R
                                            uses: filter estimate or raw)
0x0101   target angle                 2     int16, 0.01 deg (after the degraded limit)  R
0x0102   ECU state                    1     0 Init, 1 Normal, 2 Degraded, 3 LimpHome    R
0x0103   safety detail                4     TPS tracks in use (bit 0 TPS1, bit 1 TPS2), R
                                            APP tracks in use (bit 0 APP1, bit 1 APP2),
                                            active DTC count, target limit in deg
                                            (0xFF: none)
0x0104   receive error counters       14    7 x uint16 (saturating): unknown ID,        R
                                            length, checksum, alive-counter sequence,
                                            repeated counter, ETC_TPS timeouts, ISO-TP
                                            errors of the diagnostic link (ecu/node/io.py:
                                            can-isotp's protocol errors, first frames
                                            ISO 15765-2 ignores, functional frames not
                                            served; the summary's ``isotp``)
0x0105   supply voltage in use        2     uint16, 0.01 V                              R
0x0106   security counters            18    9 x uint16 (saturating): SecOC failed       R
                                            frames, SecOC drops before the sync, second-
                                            sender frames, rate anomalies, high-priority
                                            flood frames, floods (ecu/diagnostics/ids.py), sync
                                            responses refused, sync requests not
                                            answered (rate limit), UDS frames out of turn
                                            (ids.py: the U1411 evidence)
0x0107   E2E supervision              9     per received stream (ETC_TPS, ETC_PEDAL,    R
                                            ETC_SUPPLY): 3 x uint8 its E2E state
                                            machine's state (E2E_SMStateType: 0 VALID,
                                            2 NODATA, 3 INIT, 4 INVALID; dbc/e2e_sm.py),
                                            then 3 x uint16 (saturating) its frames
                                            judged INVALID, their data not used (the
                                            summary's ``E2E INVALID``; 0x0104 keeps its
                                            14 bytes and its sums over the streams)
0x0110   active controller            12    ASCII, space padded ("sbcklf", ...)         R
0x0111   k1, k2 now                   8     2 x float32, 1/s (0 for laws without them)  R
0x0120   bc gains k1, k2              8     2 x float32, 1/s; write: each within its   R/W
                                            A2L limits (ecu.xcp.memory.LIMITS: k1 in
                                            [0.001, 300], k2 in [0.001, 500]), active
                                            controller bc
0x0121   PID gains kp, ki, kd         12    3 x float32 (V/rad, V/(rad s), V s/rad);    R/W
                                            write: each within its A2L limits (kp in
                                            [0, 3000], ki in [0, 1e5], kd in [0, 10]),
                                            active controller pid or fuzzy-pid-ff
0x0130   level 2/3 monitoring         21    uint8: bit n set when that DTC failed this   R
                                            operation cycle (0 P2119 tracking, 1 P1630
                                            estimator, 2 P1631 fallback controller,
                                            3 P1632 wrong direction, 4 P1633
                                            oscillation, 5 P0606 program flow);
                                            uint16 tracking up/down counter; int16
                                            band, int16 raw TPS - target, int16 mean of
                                            estimate - raw TPS (0.01 deg each); uint16
                                            estimator re-initialisations this cycle,
                                            wrong-direction run (steps), oscillation
                                            half cycles, steps over the time budget,
                                            steps with a wrong checkpoint sequence,
                                            longest step (us) (ecu/diagnostics/monitoring.py,
                                            ecu/diagnostics/flow.py)
=======  ===========================  ====  ==========================================  =====

Writes (WriteDataByIdentifier, extended session after SecurityAccess level 1) change the live
controller at once, on the XCP working page, until an ECUReset (which returns to the reference
page: the calibration the ECU started with). A write for a controller that is not running, or
while the ECU runs the XCP reference page (SET_CAL_PAGE: it runs the calibration it started
with, which nothing writes), answers 0x22 conditionsNotCorrect, whatever the data; a value out
of range or not finite 0x31 requestOutOfRange; a wrong length 0x13 (ISO 14229-1's order: the
length, then the conditions, then the data's range).
"""

from __future__ import annotations

import functools
import math
import struct
from typing import Any

import dbc
from ecu.diagnostics.monitoring import S_BAND, S_CNT, S_EMA, S_ERR, S_NOSC, S_WD

#: DID 0x0130's status bits: the DTC's reaction latched in this operation cycle (TFTOC).
MONITOR_CODES = ("P2119", "P1630", "P1631", "P1632", "P1633", "P0606")
from ecu.diagnostics.uds import CONDITIONS_NOT_CORRECT, REQUEST_OUT_OF_RANGE, Did
from ecu.xcp.memory import WORKING_PAGE, limits

SW_VERSION_LEN = 16
VIN_LEN = 17
NAME_LEN = 12

PID_CONTROLLERS = ("pid", "fuzzy-pid-ff")

#: The streams of DID 0x0107, in its order.
E2E_STREAMS = (dbc.TPS, dbc.PEDAL, dbc.SUPPLY)


@functools.lru_cache(maxsize=1)
def software_version() -> str:
    """The installed distribution's version (looked up once per process: importlib.metadata
    scans sys.path, milliseconds per call)."""
    try:
        from importlib.metadata import version

        v = version("etc-emulator")
    except Exception:  # not installed as a distribution (a source checkout on sys.path)
        v = "0.0.0"
    return f"ETC-ECU {v}"


def ascii_field(text: str, length: int) -> bytes:
    """Text as ASCII, truncated or space padded to ``length`` bytes."""
    return text.encode("ascii", "replace")[:length].ljust(length, b" ")


def check_vin(vin: str) -> str:
    vin = str(vin)
    if len(vin) != VIN_LEN or not vin.isascii() or not vin.isalnum() or any(c in vin.upper() for c in "IOQ"):
        raise ValueError(f"uds.vin must be 17 letters and digits without I, O, Q, got {vin!r}")
    return vin


def angle(value_rad: float) -> bytes:
    """int16 in 0.01 deg, saturating (0 for a value that is not a number)."""
    if not math.isfinite(value_rad):
        return b"\x00\x00"
    raw = round(math.degrees(value_rad) * 100.0)
    return struct.pack(">h", max(-32768, min(32767, raw)))


def u16(value: float) -> bytes:
    return struct.pack(">H", max(0, min(0xFFFF, int(value)))) if math.isfinite(value) else b"\x00\x00"


def within(section: str, keys, values) -> bool:
    """Every value finite and within the A2L limits of its calibration key (a DID write takes
    what an XCP DOWNLOAD of the characteristic would)."""
    for key, v in zip(keys, values):
        lo, hi, _ = limits(section, key)
        if not (math.isfinite(v) and lo <= v <= hi):
            return False
    return True


def floats(*values: float) -> bytes:
    return struct.pack(f">{len(values)}f", *values)


def build(core: Any) -> dict[int, Did]:
    """The DID table of an :class:`ecu.node.EcuCore` (values read when the request comes)."""
    vin = check_vin(core.cal.get("uds", {}).get("vin", "1ETCEMU0000000001"))
    version = ascii_field(software_version(), SW_VERSION_LEN)

    def safety_detail() -> bytes:
        mon = core.monitor
        limit = 0xFF if core.target_limit is None else min(254, int(round(math.degrees(core.target_limit))))
        return bytes((mon.tracks, mon.pedal_tracks, min(255, core.dtcs.active_count()), limit))

    def counters() -> bytes:
        f = core.faults
        return b"".join(u16(v) for v in (f.unknown_id, f.length, f.checksum, f.sequence, f.repeated, f.timeout,
                                         f.isotp))

    def security() -> bytes:
        f, c = core.faults, core.ids.counters
        st = core.secoc.stats if core.secoc is not None else None
        refused = st.syncs_refused + st.requests_refused if st else 0   # answers and requests
        ignored = st.requests_ignored if st else 0
        return b"".join(u16(v) for v in (f.auth, f.unsynced, c.second_sender, c.rate_anomalies,
                                         c.flood_frames, c.floods, refused, ignored, c.diag_out_of_turn))

    def e2e() -> bytes:
        f = core.faults
        states = bytes(core.e2e_state(name) for name in E2E_STREAMS)
        return states + b"".join(u16(v) for v in (f.e2e_invalid_tps, f.e2e_invalid_pedal, f.e2e_invalid_supply))

    def k_now() -> bytes:
        c = core.controller
        return floats(c.k1_used, c.k2_used)

    def bc_read() -> bytes:
        c = core.controller
        if c.name == "bc":
            return floats(c.k1, c.k2)
        return floats(float(core.cal["bc"]["k1"]), float(core.cal["bc"]["k2"]))

    def on_working_page() -> bool:
        """The ECU runs the XCP working page, the page a gain write changes (on the reference
        page it would land on the working page only: a positive response that changed nothing)."""
        return core.xcp.ecu_page == WORKING_PAGE

    def bc_write(data: bytes) -> int | None:
        if core.controller.name != "bc" or not on_working_page():
            return CONDITIONS_NOT_CORRECT
        k1, k2 = struct.unpack(">2f", data)
        if not within("bc", ("k1", "k2"), (k1, k2)):
            return REQUEST_OUT_OF_RANGE
        core.set_gains("bc", {"k1": k1, "k2": k2})
        return None

    def pid_read() -> bytes:
        c = core.controller
        if c.name in PID_CONTROLLERS:
            return floats(c.kp, c.ki, c.kd)
        sec = core.cal["pid"]
        return floats(float(sec["kp"]), float(sec["ki"]), float(sec["kd"]))

    def pid_write(data: bytes) -> int | None:
        if core.controller.name not in PID_CONTROLLERS or not on_working_page():
            return CONDITIONS_NOT_CORRECT
        values = struct.unpack(">3f", data)
        if not within(core.controller.name, ("kp", "ki", "kd"), values):
            return REQUEST_OUT_OF_RANGE
        core.set_gains(core.controller.name, dict(zip(("kp", "ki", "kd"), values)))
        return None

    def monitoring() -> bytes:
        fm, fl = core.fmon, core.flow
        ms = fm.ms
        status = 0
        for bit, code in enumerate(MONITOR_CODES):
            status |= int(core.dtcs.failed_this_cycle(code)) << bit
        return (bytes((status,)) + u16(ms[S_CNT]) + angle(ms[S_BAND]) + angle(ms[S_ERR]) + angle(ms[S_EMA])
                + b"".join(u16(v) for v in (fm.est_violations, ms[S_WD], ms[S_NOSC], fl.missed_budget,
                                            fl.missed_sequence, fl.longest_ns // 1000)))

    table = [
        Did(0xF195, "software version", lambda: version),
        Did(0xF190, "VIN", lambda: vin.encode("ascii")),
        Did(0x0100, "estimated throttle angle", lambda: angle(core.estimate)),
        Did(0x0101, "target angle", lambda: angle(core.target_angle)),
        Did(0x0102, "ECU state", lambda: bytes((core.state,))),
        Did(0x0103, "safety detail", safety_detail),
        Did(0x0104, "receive error counters", counters),
        Did(0x0105, "supply voltage in use", lambda: u16(round(core.supply_V * 100.0))),
        Did(0x0106, "security counters", security),
        Did(0x0107, "E2E supervision", e2e),
        Did(0x0110, "active controller", lambda: ascii_field(core.controller.name, NAME_LEN)),
        Did(0x0111, "k1, k2 now", k_now),
        Did(0x0120, "bc gains k1, k2", bc_read, bc_write, 8),
        Did(0x0121, "PID gains kp, ki, kd", pid_read, pid_write, 12),
        Did(0x0130, "level 2/3 monitoring", monitoring),
    ]
    return {d.did: d for d in table}
