"""A UDS server (ISO 14229-1) for the ECU: the service handlers, without a transport or a clock.

``UdsServer.handle(request, now_s, functional=False)`` takes one complete request (the payload
ISO-TP delivered; ``functional``: it came on the functional request ID) and returns the response
payload: a positive response (request SID + 0x40), a negative response ``7F SID NRC``, or None
when no response is to be sent (the request's suppressPosRspMsgIndicationBit asks for no
positive response, or a functional request's NRC is one not sent: below). It never raises for any input. An ECUReset is performed after its response has
gone, as ISO 14229-1 has it (the positive response first, within P2server, then the reset):
``handle`` only accepts it, and ``complete(now_s)``, called once the response has been handed
to the transport, performs it (``handle`` does too, first, if nobody did). Time comes in as ``now_s`` (monotonic
seconds), so the S3 timer and the security delay are testable without waiting.

Services (sessions: D default 0x01, E extended 0x03):

======  =============================  =======  ===============================================
SID     service                        session  sub-functions / parameters
======  =============================  =======  ===============================================
0x10    DiagnosticSessionControl       D E      0x01 default, 0x03 extended; response carries
                                                P2 (ms) and P2* (10 ms units)
0x11    ECUReset                       D E      0x01 hard, 0x02 key off/on, 0x03 soft
0x14    ClearDiagnosticInformation     D E      group 0xFFFFFF (all) or one DTC number, and
                                                the optional MemorySelection byte of
                                                ISO 14229-1:2020 (0x00 primary memory only)
0x19    ReadDTCInformation             D E      0x01 number by status mask, 0x02 DTCs by
                                                status mask, 0x0A supported DTCs
0x22    ReadDataByIdentifier           D E      up to ``MAX_DIDS`` identifiers per request
0x27    SecurityAccess                 E        0x01 requestSeed, 0x02 sendKey (level 1)
0x2E    WriteDataByIdentifier          E        after SecurityAccess level 1
0x3E    TesterPresent                  D E      0x00
======  =============================  =======  ===============================================

The suppressPosRspMsgIndicationBit (bit 7 of the sub-function) is honoured for 0x10, 0x11, 0x3E
and SecurityAccess's sendKey (0x27 0x82: a right key unlocks silently, a wrong one is still
answered with its NRC). A requestSeed with it (0x27 0x81) is refused with 0x12: a seed nobody
sees has no use, and a request that gets no answer opens no turn for the IDS
(ecu/diagnostics/ids.py), so a flood of them would re-seed the ECU unseen. Negative responses to
physically addressed requests are always sent.

**Functional addressing** (``functional=True``: a request on ``[uds] functional_id``, 0x7DF,
that every ECU receives; the response goes out on the physical response ID as any other).
ISO 14229-1:2013 7.5 (Tables 5 and 7, the functionally addressed cases of 7.5.3.3 and 7.5.4.3):
a functionally addressed request is served as a physical one, the suppressPosRspMsgIndicationBit
as above, but the server sends none of the negative responses 0x11 serviceNotSupported, 0x12
subFunctionNotSupported, 0x31 requestOutOfRange, 0x7E subFunctionNotSupportedInActiveSession
and 0x7F serviceNotSupportedInActiveSession (:data:`FUNCTIONAL_SILENT_NRCS`): a request meant for
some other ECU, or for a DID, DTC group or sub-function this one lacks, gets no answer from it.
Every other NRC is sent (0x13 for a wrong length, 0x22, ...). A ReadDataByIdentifier of several
DIDs answers with those this ECU has, as physically.

Which services a server supports is its own (the tables' "SI supported" column), and per
addressing: SecurityAccess (0x27) and WriteDataByIdentifier (0x2E) this server supports
physically addressed only (:data:`PHYSICAL_ONLY`); functionally addressed, they are services
it does not support, so no response (0x11 not sent), and nothing happens: no seed is drawn, no
attempt is counted. A seed is one server's answer to one client and the key is computed from
that seed: a functional sendKey would give every ECU of the vehicle the same key, which all but
one would count as a wrong key, so that a few such broadcasts would start every ECU's delay;
writes need the access only a physical seed and key exchange grants, and a calibration value is
written into one ECU, not into every ECU that has the DID. DiagnosticSessionControl, ECUReset,
ClearDiagnosticInformation, ReadDTCInformation, ReadDataByIdentifier and TesterPresent are
served functionally; a functional TesterPresent (3E 80 or 3E 00) restarts the S3 timer as a
physical request does. The transport's side (single frames only, ISO 15765-2) is the node's
(ecu/node/io.py).

NRCs, checked in the order of ISO 14229-1's general and per-service flow charts:
0x11 serviceNotSupported, 0x7F serviceNotSupportedInActiveSession, 0x13
incorrectMessageLengthOrInvalidFormat (minimum length first, the exact length after the
sub-function or identifier is known), 0x12 subFunctionNotSupported, 0x31 requestOutOfRange
(unknown DID, DTC group or memory selection), 0x33 securityAccessDenied (a write while
locked), 0x22 conditionsNotCorrect (a write the ECU cannot take now), 0x31 requestOutOfRange
(a written value out of range: after 0x22, as the WriteDataByIdentifier chart checks the
conditions before the data), 0x24 requestSequenceError (sendKey without a seed), 0x35
invalidKey, 0x36 exceededNumberOfAttempts (the ``max_attempts``-th wrong key; starts the
delay), 0x37 requiredTimeDelayNotExpired (requestSeed during the delay).

**Security access, level 1.** The seed is 4 random bytes from the operating system's CSPRNG
(``os.urandom``), or with a ``[uds] rng_seed`` other than 0 from a PRNG seeded with it (a
reproducible sequence for tests; never in a vehicle: a Mersenne Twister's 624 outputs give its
state away, and a client may ask for seeds at will). The key is::

    key = AES-128-CMAC(K_SA, seed)[0:4]      (RFC 4493; seed and key 32-bit, big-endian on the wire)

with ``K_SA`` the ECU's own 16-byte secret, derived from its SecOC key and VIN
(:func:`dbc.secoc.uds_secret`: CMAC(K, "ETC-UDS-SA-L1" || VIN); ``EcuCore(uds_secret=...)``):
every ECU provisioned with its own key has its own secret, and none is in the repository
(``[uds] security_secret`` is refused). A seed and key seen on the bus give nothing of K_SA
(a key derivation that an observed pair inverts, XOR and rotate as many ECUs once had, gives
the secret away with the first unlock a sniffer sees). An unlocked ECU answers a
requestSeed with the seed 00 00 00 00. A wrong key counts an attempt; the ``max_attempts``-th
(default 3) answers 0x36 and starts a delay of ``security_delay_s`` (default 10 s) during which
requestSeed answers 0x37; after it the count starts again. The count survives an ECUReset (and
the delay restarts after one), and a power cycle: every change of it is written to the ECU's
NVM at once (``on_attempts``), and at power-up a count at its limit starts the delay again; so
neither resetting nor killing the ECU buys extra attempts. Any session
change, an S3 timeout (``s3_timeout_s`` without a request outside the default session, counted from
the end of the last response: :meth:`UdsServer.hold_s3`) and an
ECUReset lock the ECU again.

>>> srv = UdsServer(UdsConfig(rng_seed=1), {}, None)
>>> srv.handle(bytes([0x10, 0x03]), 0.0).hex()
'5003003201f4'
>>> srv.handle(bytes([0x2E, 0xF1, 0x90, 0x41]), 0.0).hex()   # unknown DID
'7f2e31'
>>> srv.handle(bytes([0x22, 0xF1, 0x90]), 0.0, functional=True) is None   # not sent functionally
True
>>> srv.handle(bytes([0x22, 0xF1, 0x86]), 0.0, functional=True).hex()
'62f18603'
"""

from __future__ import annotations

import logging
import os
import random
import struct
from dataclasses import dataclass
from typing import Any, Callable, Mapping

from cryptography.hazmat.primitives import cmac
from cryptography.hazmat.primitives.ciphers import algorithms

from ecu.calibration import check_can_ids, whole_number
from ecu.diagnostics.dtc import AVAILABILITY_MASK, DTC_FORMAT, DtcMemory

log = logging.getLogger(__name__)

SESSION_DEFAULT = 0x01
SESSION_EXTENDED = 0x03
#: ClearDiagnosticInformation's MemorySelection (ISO 14229-1:2020) of the ECU's one DTC memory
PRIMARY_MEMORY = 0x00

# service identifiers
DSC, ECU_RESET, CLEAR_DTC, READ_DTC, RDBI, SECURITY, WDBI, TESTER_PRESENT = (
    0x10, 0x11, 0x14, 0x19, 0x22, 0x27, 0x2E, 0x3E)

# negative response codes
GENERAL_REJECT = 0x10
SERVICE_NOT_SUPPORTED = 0x11
SUBFUNCTION_NOT_SUPPORTED = 0x12
INCORRECT_LENGTH = 0x13
CONDITIONS_NOT_CORRECT = 0x22
REQUEST_SEQUENCE_ERROR = 0x24
REQUEST_OUT_OF_RANGE = 0x31
SECURITY_ACCESS_DENIED = 0x33
INVALID_KEY = 0x35
EXCEEDED_ATTEMPTS = 0x36
DELAY_NOT_EXPIRED = 0x37
SUBFUNCTION_NOT_SUPPORTED_IN_SESSION = 0x7E
SERVICE_NOT_SUPPORTED_IN_SESSION = 0x7F

NRC_NAMES = {
    GENERAL_REJECT: "generalReject", SERVICE_NOT_SUPPORTED: "serviceNotSupported",
    SUBFUNCTION_NOT_SUPPORTED: "subFunctionNotSupported",
    INCORRECT_LENGTH: "incorrectMessageLengthOrInvalidFormat",
    CONDITIONS_NOT_CORRECT: "conditionsNotCorrect", REQUEST_SEQUENCE_ERROR: "requestSequenceError",
    REQUEST_OUT_OF_RANGE: "requestOutOfRange", SECURITY_ACCESS_DENIED: "securityAccessDenied",
    INVALID_KEY: "invalidKey", EXCEEDED_ATTEMPTS: "exceededNumberOfAttempts",
    DELAY_NOT_EXPIRED: "requiredTimeDelayNotExpired",
    SUBFUNCTION_NOT_SUPPORTED_IN_SESSION: "subFunctionNotSupportedInActiveSession",
    SERVICE_NOT_SUPPORTED_IN_SESSION: "serviceNotSupportedInActiveSession",
}

#: Which session supports which service.
SERVICE_SESSIONS = {
    DSC: {SESSION_DEFAULT, SESSION_EXTENDED},
    ECU_RESET: {SESSION_DEFAULT, SESSION_EXTENDED},
    CLEAR_DTC: {SESSION_DEFAULT, SESSION_EXTENDED},
    READ_DTC: {SESSION_DEFAULT, SESSION_EXTENDED},
    RDBI: {SESSION_DEFAULT, SESSION_EXTENDED},
    SECURITY: {SESSION_EXTENDED},
    WDBI: {SESSION_EXTENDED},
    TESTER_PRESENT: {SESSION_DEFAULT, SESSION_EXTENDED},
}

#: NRCs not sent for a functionally addressed request (ISO 14229-1:2013 7.5, Tables 5 and 7).
FUNCTIONAL_SILENT_NRCS = frozenset({SERVICE_NOT_SUPPORTED, SUBFUNCTION_NOT_SUPPORTED, REQUEST_OUT_OF_RANGE,
                                    SUBFUNCTION_NOT_SUPPORTED_IN_SESSION, SERVICE_NOT_SUPPORTED_IN_SESSION})

#: Services this server supports physically addressed only (the module documentation).
PHYSICAL_ONLY = frozenset({SECURITY, WDBI})

#: Most identifiers one ReadDataByIdentifier request may name.
MAX_DIDS = 16
#: DID of the active diagnostic session (ISO 14229-1 ActiveDiagnosticSessionDataIdentifier).
DID_ACTIVE_SESSION = 0xF186


def security_key(seed: int, secret: bytes) -> int:
    """The level-1 key of a 32-bit seed: the first 4 bytes (big-endian) of AES-128-CMAC (RFC
    4493) under the ECU's 16-byte secret K_SA over the seed's 4 bytes (big-endian)."""
    c = cmac.CMAC(algorithms.AES(secret))
    c.update(seed.to_bytes(4, "big"))
    return int.from_bytes(c.finalize()[:4], "big")


@dataclass(frozen=True)
class UdsIds:
    """The ``[uds]`` CAN identifiers (11-bit, ISO 15765-2 normal addressing): ``request`` the
    physical request (tester -> this ECU), ``response`` the response to physical and functional
    requests alike (this ECU -> tester), ``functional`` the functional request (tester -> every
    ECU; ISO 15765-4's 0x7DF)."""

    request: int = 0x7E0
    response: int = 0x7E8
    functional: int = 0x7DF

    @classmethod
    def from_calibration(cls, sec: Mapping[str, Any], taken: Mapping[int, str] | None = None) -> "UdsIds":
        """The identifiers of ``[uds]``, checked as every CAN identifier of the calibration
        (:func:`ecu.calibration.check_can_ids`: 11-bit, distinct, none of ``taken``); else a
        one-line ValueError naming the key."""
        raw = {"request_id": sec.get("request_id", cls.request), "response_id": sec.get("response_id", cls.response),
               "functional_id": sec.get("functional_id", cls.functional)}
        check_can_ids("uds", raw, taken)
        return cls(int(raw["request_id"]), int(raw["response_id"]), int(raw["functional_id"]))

    def users(self) -> dict[int, str]:
        """ID -> its calibration key, for the checks of other identifiers."""
        return {self.request: "uds.request_id", self.response: "uds.response_id",
                self.functional: "uds.functional_id"}


@dataclass(frozen=True)
class UdsConfig:
    """The ``[uds]`` section's server settings."""

    p2_ms: int = 50
    p2_star_ms: int = 5000
    s3_timeout_s: float = 5.0
    security_secret: bytes = bytes(16)   # K_SA, set by the ECU from its key (dbc.secoc.uds_secret)
    max_attempts: int = 3
    security_delay_s: float = 10.0
    rng_seed: int = 0
    tx_padding: int | None = 0xCC     # the byte ISO-TP frames are padded with; None (a negative one): no padding

    @classmethod
    def from_calibration(cls, sec: Mapping[str, Any]) -> "UdsConfig":
        if "security_secret" in sec:
            raise ValueError("calibration [uds] security_secret is not used any more: the SecurityAccess "
                             "secret is derived from the ECU's SecOC key (README, UDS)")
        def whole(key: str, default: int) -> int:
            return whole_number("uds", key, sec.get(key, default))
        padding = sec.get("tx_padding", cls.tx_padding)
        unpadded = (isinstance(padding, (int, float)) and not isinstance(padding, bool) and padding < 0
                    and float(padding).is_integer())
        try:
            cfg = cls(p2_ms=whole("p2_ms", cls.p2_ms), p2_star_ms=whole("p2_star_ms", cls.p2_star_ms),
                      s3_timeout_s=float(sec.get("s3_timeout_s", cls.s3_timeout_s)),
                      max_attempts=whole("security_max_attempts", cls.max_attempts),
                      security_delay_s=float(sec.get("security_delay_s", cls.security_delay_s)),
                      rng_seed=whole("rng_seed", cls.rng_seed),
                      tx_padding=None if unpadded else whole("tx_padding", padding))
        except (TypeError, ValueError) as exc:
            raise ValueError(f"calibration [uds]: {exc}") from None
        # each out of its range named, with the range (the DiagnosticSessionControl response
        # carries P2 in ms and P2* in 10 ms, 16 bits each)
        for bad, why in ((cfg.p2_ms > 0xFFFF, f"uds.p2_ms must be within 0..65535 ms, got {cfg.p2_ms}"),
                         (cfg.p2_star_ms // 10 > 0xFFFF, f"uds.p2_star_ms must be within 0..655359 ms, got {cfg.p2_star_ms}"),
                         (cfg.max_attempts < 1, f"uds.security_max_attempts must be 1 or more, got {cfg.max_attempts}"),
                         (not cfg.s3_timeout_s > 0, f"uds.s3_timeout_s must be above 0 s, got {cfg.s3_timeout_s:g}"),
                         (not cfg.security_delay_s >= 0, f"uds.security_delay_s must be 0 s or more, got {cfg.security_delay_s:g}"),
                         (cfg.tx_padding is not None and cfg.tx_padding > 0xFF,
                          f"uds.tx_padding must be a byte (0..0xFF; negative: no padding), got {cfg.tx_padding}"),
                         (len(cfg.security_secret) != 16, "the SecurityAccess secret must be 16 bytes (an AES-128 key)")):
            if bad:
                raise ValueError(f"calibration [uds]: {why}")
        return cfg


@dataclass
class Did:
    """One data identifier: ``read() -> bytes``; ``write(data) -> NRC or None`` (None: done).

    ``length`` is the exact length of the data a write must carry."""

    did: int
    name: str
    read: Callable[[], bytes] | None
    write: Callable[[bytes], int | None] | None = None
    length: int | None = None


class UdsServer:
    """Sessions, security access and the service handlers; see the module documentation.

    ``dids``: the data identifiers; ``dtcs``: the fault memory (None: an ECU without one,
    ReadDTCInformation and ClearDiagnosticInformation then answer 0x11); ``on_reset(type)`` is
    called when an accepted ECUReset is performed (:meth:`complete`); ``on_clear()`` after a clear;
    ``on_attempts()`` whenever the SecurityAccess attempt count changes (a wrong key, the right
    one, the delay's end), so that the ECU writes it to its NVM at once: the count, and with it
    the delay, must survive a power cycle, not only a clean exit (ISO 14229-1).
    """

    def __init__(self, cfg: UdsConfig, dids: Mapping[int, Did], dtcs: DtcMemory | None,
                 on_reset: Callable[[int], None] | None = None, on_clear: Callable[[], None] | None = None,
                 on_attempts: Callable[[], None] | None = None):
        self.cfg = cfg
        self.dids = dict(dids)
        self.dtcs = dtcs
        self.on_reset = on_reset
        self.on_clear = on_clear
        self.on_attempts = on_attempts
        # a calibrated rng_seed: a reproducible sequence (tests, benches); 0: every seed from the
        # OS's CSPRNG (a Mersenne Twister's state follows from 624 of its seeds: CWE-338)
        self._rng = random.Random(cfg.rng_seed) if cfg.rng_seed else None
        self.session = SESSION_DEFAULT
        self.unlocked = False
        self._seed: int | None = None
        self.attempts = 0
        self._delay_until: float | None = None
        self._last_request_s = 0.0
        #: the reset type of an ECUReset accepted and not yet performed (:meth:`complete`)
        self.reset_pending: int | None = None
        self.requests = 0
        self.negative = 0

    # -- timers --------------------------------------------------------------------------
    def tick(self, now_s: float) -> None:
        """S3: back to the default session (locked) after ``s3_timeout_s`` without a request."""
        if self.session != SESSION_DEFAULT and now_s - self._last_request_s > self.cfg.s3_timeout_s:
            self._enter_session(SESSION_DEFAULT)
        if self._delay_until is not None and now_s >= self._delay_until:
            self._delay_until = None
            self._set_attempts(0)

    def hold_s3(self, now_s: float) -> None:
        """A request or its response is on the link (a segmented transfer under way), or the
        response's last frame has just gone: S3 starts again from ``now_s``. ISO 14229-2 stops
        S3server when a request comes and starts it when the final response has been sent, so
        a response a tester paces with its flow control (STmin, FC.WAIT) for longer than S3
        does not end the session under it (the node calls this: ecu/node/io.py)."""
        self._last_request_s = now_s

    def reset(self, now_s: float) -> None:
        """What an ECUReset does to the server: default session, locked; the attempt count is
        kept and, at its limit, the delay starts again."""
        self._enter_session(SESSION_DEFAULT)
        if self.attempts >= self.cfg.max_attempts:
            self._delay_until = now_s + self.cfg.security_delay_s

    def _set_attempts(self, count: int) -> None:
        if count != self.attempts:
            self.attempts = count
            if self.on_attempts is not None:
                self.on_attempts()

    def complete(self, now_s: float) -> None:
        """The last response has been handed to the transport: perform the ECUReset it
        answered, if it did (the server's :meth:`reset`, then ``on_reset``)."""
        kind, self.reset_pending = self.reset_pending, None
        if kind is not None:
            self.reset(now_s)
            if self.on_reset is not None:
                self.on_reset(kind)

    def _enter_session(self, session: int) -> None:
        self.session = session
        self.unlocked = False
        self._seed = None

    # -- dispatch ------------------------------------------------------------------------
    def handle(self, request: bytes, now_s: float, functional: bool = False) -> bytes | None:
        """One request in, its response out (None: none to send). ``functional``: it came
        functionally addressed (the module documentation)."""
        if self.reset_pending is not None:        # a reset nobody completed: before this request
            self.complete(now_s)
        if not request:
            return None
        self.tick(now_s)
        self.requests += 1
        self._last_request_s = now_s
        sid = request[0]
        handler = self._handlers.get(sid)
        if handler is None or (functional and sid in PHYSICAL_ONLY):
            response = self._nrc(sid, SERVICE_NOT_SUPPORTED)
        elif self.session not in SERVICE_SESSIONS[sid]:
            response = self._nrc(sid, SERVICE_NOT_SUPPORTED_IN_SESSION)
        else:
            try:
                response = handler(self, bytes(request), now_s)
            except Exception:           # a handler bug must not take the ECU down: answer 0x10
                log.exception("UDS request %s failed", bytes(request[:16]).hex())
                response = self._nrc(sid, GENERAL_REJECT)
        if response is not None and response[0] == 0x7F:
            if functional and response[2] in FUNCTIONAL_SILENT_NRCS:
                return None
            self.negative += 1
        return response

    def _nrc(self, sid: int, code: int) -> bytes:
        return bytes((0x7F, sid, code))

    @staticmethod
    def _suppress(sub: int) -> bool:
        return bool(sub & 0x80)

    # -- 0x10 DiagnosticSessionControl ---------------------------------------------------
    def _session_control(self, req: bytes, now_s: float) -> bytes | None:
        if len(req) < 2:
            return self._nrc(DSC, INCORRECT_LENGTH)
        sub = req[1] & 0x7F
        if sub not in (SESSION_DEFAULT, SESSION_EXTENDED):
            return self._nrc(DSC, SUBFUNCTION_NOT_SUPPORTED)
        if len(req) != 2:
            return self._nrc(DSC, INCORRECT_LENGTH)
        if not (sub == SESSION_DEFAULT and self.session == SESSION_DEFAULT):
            self._enter_session(sub)        # every transition relocks security
        if self._suppress(req[1]):
            return None
        return bytes((0x50, sub)) + struct.pack(">HH", self.cfg.p2_ms, self.cfg.p2_star_ms // 10)

    # -- 0x3E TesterPresent --------------------------------------------------------------
    def _tester_present(self, req: bytes, now_s: float) -> bytes | None:
        if len(req) < 2:
            return self._nrc(TESTER_PRESENT, INCORRECT_LENGTH)
        if req[1] & 0x7F != 0x00:
            return self._nrc(TESTER_PRESENT, SUBFUNCTION_NOT_SUPPORTED)
        if len(req) != 2:
            return self._nrc(TESTER_PRESENT, INCORRECT_LENGTH)
        return None if self._suppress(req[1]) else bytes((0x7E, 0x00))

    # -- 0x11 ECUReset -------------------------------------------------------------------
    def _ecu_reset(self, req: bytes, now_s: float) -> bytes | None:
        if len(req) < 2:
            return self._nrc(ECU_RESET, INCORRECT_LENGTH)
        sub = req[1] & 0x7F
        if sub not in (0x01, 0x02, 0x03):
            return self._nrc(ECU_RESET, SUBFUNCTION_NOT_SUPPORTED)
        if len(req) != 2:
            return self._nrc(ECU_RESET, INCORRECT_LENGTH)
        self.reset_pending = sub                  # performed once the response is out: complete()
        return None if self._suppress(req[1]) else bytes((0x51, sub))

    # -- 0x22 ReadDataByIdentifier -------------------------------------------------------
    def _read_did(self, req: bytes, now_s: float) -> bytes:
        if len(req) < 3 or (len(req) - 1) % 2 or (len(req) - 1) // 2 > MAX_DIDS:
            return self._nrc(RDBI, INCORRECT_LENGTH)
        out = bytearray((0x62,))
        for i in range(1, len(req), 2):
            did = (req[i] << 8) | req[i + 1]
            data = self._did_data(did)
            if data is not None:
                out += req[i:i + 2] + data
        if len(out) == 1:
            return self._nrc(RDBI, REQUEST_OUT_OF_RANGE)
        return bytes(out)

    def _did_data(self, did: int) -> bytes | None:
        if did == DID_ACTIVE_SESSION:
            return bytes((self.session,))
        entry = self.dids.get(did)
        if entry is None or entry.read is None:
            return None
        return bytes(entry.read())

    # -- 0x2E WriteDataByIdentifier ------------------------------------------------------
    def _write_did(self, req: bytes, now_s: float) -> bytes:
        if len(req) < 4:
            return self._nrc(WDBI, INCORRECT_LENGTH)
        did = (req[1] << 8) | req[2]
        entry = self.dids.get(did)
        if entry is None or entry.write is None:
            return self._nrc(WDBI, REQUEST_OUT_OF_RANGE)
        if not self.unlocked:
            return self._nrc(WDBI, SECURITY_ACCESS_DENIED)
        data = req[3:]
        if entry.length is not None and len(data) != entry.length:
            return self._nrc(WDBI, INCORRECT_LENGTH)
        nrc = entry.write(data)
        if nrc is not None:
            return self._nrc(WDBI, nrc)
        return bytes((0x6E,)) + req[1:3]

    # -- 0x27 SecurityAccess -------------------------------------------------------------
    def _security_access(self, req: bytes, now_s: float) -> bytes | None:
        if len(req) < 2:
            return self._nrc(SECURITY, INCORRECT_LENGTH)
        if req[1] == 0x81:        # a seed nobody sees: refused, so that such requests keep their turns
            return self._nrc(SECURITY, SUBFUNCTION_NOT_SUPPORTED)
        response = self._security_step(req, req[1] & 0x7F, now_s)
        return None if self._suppress(req[1]) and response[0] != 0x7F else response

    def _security_step(self, req: bytes, sub: int, now_s: float) -> bytes:
        if sub == 0x01:                                       # requestSeed, level 1
            if len(req) != 2:
                return self._nrc(SECURITY, INCORRECT_LENGTH)
            if self._delay_until is not None:
                return self._nrc(SECURITY, DELAY_NOT_EXPIRED)
            if self.unlocked:
                return bytes((0x67, 0x01, 0, 0, 0, 0))
            seed = 0
            while seed == 0:
                seed = self._rng.getrandbits(32) if self._rng else int.from_bytes(os.urandom(4), "big")
            self._seed = seed
            return bytes((0x67, 0x01)) + seed.to_bytes(4, "big")
        if sub == 0x02:                                       # sendKey, level 1
            if len(req) != 6:
                return self._nrc(SECURITY, INCORRECT_LENGTH)
            if self._seed is None:
                return self._nrc(SECURITY, REQUEST_SEQUENCE_ERROR)
            seed, self._seed = self._seed, None
            if int.from_bytes(req[2:6], "big") == security_key(seed, self.cfg.security_secret):
                self.unlocked = True
                self._set_attempts(0)
                return bytes((0x67, 0x02))
            self._set_attempts(self.attempts + 1)
            if self.attempts >= self.cfg.max_attempts:
                self._delay_until = now_s + self.cfg.security_delay_s
                return self._nrc(SECURITY, EXCEEDED_ATTEMPTS)
            return self._nrc(SECURITY, INVALID_KEY)
        return self._nrc(SECURITY, SUBFUNCTION_NOT_SUPPORTED)

    # -- 0x19 ReadDTCInformation ---------------------------------------------------------
    def _read_dtc(self, req: bytes, now_s: float) -> bytes:
        if self.dtcs is None:
            return self._nrc(READ_DTC, SERVICE_NOT_SUPPORTED)
        if len(req) < 2:
            return self._nrc(READ_DTC, INCORRECT_LENGTH)
        sub = req[1]
        if sub in (0x01, 0x02):
            if len(req) != 3:
                return self._nrc(READ_DTC, INCORRECT_LENGTH)
            records = self.dtcs.by_status_mask(req[2])
            if sub == 0x01:
                return bytes((0x59, 0x01, AVAILABILITY_MASK, DTC_FORMAT)) + struct.pack(">H", len(records))
            return bytes((0x59, 0x02, AVAILABILITY_MASK)) + self._records(records)
        if sub == 0x0A:
            if len(req) != 2:
                return self._nrc(READ_DTC, INCORRECT_LENGTH)
            return bytes((0x59, 0x0A, AVAILABILITY_MASK)) + self._records(self.dtcs.supported())
        return self._nrc(READ_DTC, SUBFUNCTION_NOT_SUPPORTED)

    @staticmethod
    def _records(records: list[tuple[int, int]]) -> bytes:
        return b"".join(number.to_bytes(3, "big") + bytes((status,)) for number, status in records)

    # -- 0x14 ClearDiagnosticInformation -------------------------------------------------
    def _clear_dtc(self, req: bytes, now_s: float) -> bytes:
        if self.dtcs is None:
            return self._nrc(CLEAR_DTC, SERVICE_NOT_SUPPORTED)
        if len(req) not in (4, 5):               # groupOfDTC [+ MemorySelection, ISO 14229-1:2020]
            return self._nrc(CLEAR_DTC, INCORRECT_LENGTH)
        if len(req) == 5 and req[4] != PRIMARY_MEMORY:   # the ECU has no user-defined memory
            return self._nrc(CLEAR_DTC, REQUEST_OUT_OF_RANGE)
        if not self.dtcs.clear(int.from_bytes(req[1:4], "big")):
            return self._nrc(CLEAR_DTC, REQUEST_OUT_OF_RANGE)
        if self.on_clear is not None:
            self.on_clear()
        return bytes((0x54,))

    _handlers = {
        DSC: _session_control, TESTER_PRESENT: _tester_present, ECU_RESET: _ecu_reset,
        RDBI: _read_did, WDBI: _write_did, SECURITY: _security_access, READ_DTC: _read_dtc,
        CLEAR_DTC: _clear_dtc,
    }


def is_valid_response(request: bytes, response: bytes | None, functional: bool = False) -> bool:
    """Whether ``response`` is a well-formed answer to ``request``: a positive response (SID +
    0x40), a negative response ``7F SID NRC`` with a known NRC, or None where suppression is
    allowed (a positive response to a request with bit 7 of its sub-function set). For a
    functionally addressed request None is always allowed (any request may be another ECU's),
    and no negative response may carry an NRC of :data:`FUNCTIONAL_SILENT_NRCS`."""
    if functional:
        if response is None:
            return True
        if len(response) == 3 and response[0] == 0x7F and response[2] in FUNCTIONAL_SILENT_NRCS:
            return False
    if response is None:
        if len(request) >= 2 and request[0] == SECURITY:
            return request[1] == 0x82 and len(request) == 6          # a sendKey's positive response
        return len(request) >= 2 and request[0] in (DSC, ECU_RESET, TESTER_PRESENT) and bool(request[1] & 0x80)
    if len(response) == 3 and response[0] == 0x7F:
        return response[1] == request[0] and response[2] in NRC_NAMES
    if not request or len(response) < 1 or response[0] != (request[0] + 0x40) & 0xFF:
        return False
    # a positive response repeats the sub-function (its suppressPosRspMsgIndicationBit clear) or
    # the first data identifier (ISO 14229-1: 10, 11, 19, 27, 3E; 22, 2E)
    if request[0] in (DSC, ECU_RESET, READ_DTC, SECURITY, TESTER_PRESENT):
        return len(request) >= 2 and len(response) >= 2 and response[1] == request[1] & 0x7F
    if request[0] in (RDBI, WDBI):
        return len(request) >= 3 and response[1:3] == request[1:3]
    return True
