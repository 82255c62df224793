"""Authenticated frames, AUTOSAR SecOC style: truncated AES-128 CMAC and freshness, keys, sync.

Pure (no bus; the clock is a parameter): the ECU, the plant, the in-process bench and the
attacker all use this one module, so the MAC and the freshness rule exist once.

**Secured messages** (``etc.dbc``: ETC_MOTOR_CMD, ETC_TPS, ETC_PEDAL, ETC_SUPPLY, each with a
``SecOCDataID`` attribute, a ``*_FV`` and a ``*_MAC`` signal). Per message and sender there is
one full freshness value FV = (R, M): R the sender's *epoch* (36 bits), M the message counter
within it (32 bits), ordered as the pair. Every frame takes the next FV (M + 1), so no FV is
ever used twice. The frame carries the low ``len(*_FV)`` bits of M (8 for the command, 4 for
the sensors) and the MAC::

    MAC = AES-128-CMAC(K, SecOCDataID (2 bytes, big-endian)
                          || the 8 frame bytes with the E2E CRC byte, *_FV and *_MAC zeroed
                          || R (8 bytes, big-endian) || M (4 bytes, big-endian))

truncated to its first 3 bytes (24 bits), which travel in frame bytes 5, 6, 7 in that order
(the Intel signal ``*_MAC`` = tag[0] + 256 tag[1] + 65536 tag[2]). Then the E2E profile 2 CRC
is computed over the finished frame, as for every frame (dbc/codec.py).

**Receiver rule.** The receiver keeps the last accepted FV (R, M_last) per message. A frame
whose low bits are L is checked against the *smallest* M > M_last whose low bits are L, and
against the next ones 2^bits apart, up to ``ACCEPT_WINDOW`` (64) frames beyond M_last (the
command's 8 bits: 256). The first candidate whose MAC verifies is accepted and becomes M_last;
if none does, the frame is dropped (FAILED). So a lost frame, or up to 63 in a row, costs
nothing; a frame whose FV is not above M_last can never verify (a replay, a reordered frame
that arrived after a later one, a duplicate): nothing is applied twice.

**Synchronisation** (a receiver that starts, or a sender that restarted, or more than the
window lost). Each node sends ETC_SECOC_ECU or ETC_SECOC_PLANT (no E2E, event-driven):

* request (Kind 0): Stream = SecOCDataID of a message the node receives (1..7), Value bits
  0..31 = a fresh random 32-bit nonce (``os.urandom``), bit 32 = *start-up* (the requester has
  no freshness for any stream yet: it has just started), MAC = CMAC(K, SecOCDataID of its sync
  message (2 bytes) || 0x00 || Stream (1) || Value (5 bytes)) truncated to 24 bits. Every node
  takes a request only if its MAC verifies and its nonce was not heard before for the stream
  (``NONCES_HEARD`` kept): a forged or replayed request is neither answered nor noted (counted,
  ``requests_refused``): without the MAC, a burst of forged requests after each epoch tick
  would make the sender start epochs and push the answered nonces out of the receiver's
  ``NONCES_KEPT`` (desynchronised for good), and take the sender's one answer per tick from
  the genuine requests (docs/security-review.md). A receiver sends one when it has no FV
  for the stream, or after ``RESYNC_AFTER_FAILURES`` failed frames in a row, at most every
  ``SYNC_RETRY_S``. A node that sees a start-up request for a stream it sends also asks the
  requester at once for the streams it receives from it: a restarted sender is then known
  before its first frame comes, and no frame of it fails. It asks back once per epoch tick:
  a starting node sends a request for each of its streams in one burst, and an ask-back for
  each would push the asker's own nonces out of the ``NONCES_KEPT`` it keeps before their
  answers come;
* response (Kind 1), by the sender of the stream: it starts a new epoch,
  R = max(R + 1, epoch clock), M = 0, and sends Value = R with
  MAC = CMAC(K, SecOCDataID of its sync message (2 bytes) || Stream (1) || nonce (4) || R (8))
  truncated to 24 bits. It answers only while R is not ahead of its epoch clock (one answer
  per ``EPOCH_TICK_S``, 1/64 s, and stream; a request refused is asked again after
  ``SYNC_RETRY_S``), so R never runs more than one tick ahead of the clock.

Every receiver of the stream notes the nonces of the requests it sees on the bus (its own
and others', and those on its own sync message that it never sent: a request forged or
replayed in its name is answered by the sender with a new epoch, which the receiver must take,
or every genuine frame after it fails until its own resync); it accepts a response whose MAC
verifies with one of them if R is above its current epoch, whoever asked (the sender's epochs
only go up: an answer with an R not above is an old one, e.g. one the receiver never saw,
replayed, which would take it back to an epoch whose frames it could then be fed again); a
receiver without freshness takes only answers to its own nonces (only the sender can have
answered one since it was drawn), whatever R. It keeps its own nonces apart from the others'
(``NONCES_KEPT`` each): others' requests never push its own out, so a burst of forged requests
put on the bus between its request and the answer cannot make it refuse that answer. It then expects (R, M >= 0), and still accepts frames of the previous
epoch above its M_last until the first frame of the new one verifies (frames that were on the
way; never one it accepted before). An old response replayed is refused (R not above, nonce
not its own), a forged one fails the MAC.

**The epoch clock.** The clock counts 1/64 s ticks since ``EPOCH_UNIX_S`` (2023-11-14,
Unix 1.7e9; 36 bits last 34 years). A sender starts at R = the tick after waiting for two tick
boundaries (``wait_for_fresh_epoch``, at most 31 ms), and R never runs more than one tick ahead
of the clock: everything a sender that ran before used is at most its last tick + 1, which is
below the new start. A restarted sender is therefore above every FV it used before, as long as
the host clock does not step back. M wrapping (2^32 frames, 49 days at 1 kHz) starts a new epoch; the receivers
then resynchronise.

**Keys.** One AES-128 key per pairing (ECU and plant of one bench), from a key file:
``--key-file PATH`` or the environment variable ``ETC_SECOC_KEY_FILE``; the file holds 32 hex
digits (``#`` comments and blank lines allowed), e.g.
``python -c "import os; print(os.urandom(16).hex())" > etc.key``. A named file that is missing
or malformed is a one-line error naming it. With neither, the nodes use ``DEV_KEY``, the
documented *development key of the bench*, and print a one-line warning: anyone with this
repository can forge frames under it. The UDS SecurityAccess secret is derived from the same key
and the ECU's VIN (:func:`uds_secret`).

>>> mac = Mac(bytes.fromhex("2b7e151628aed2a6abf7158809cf4f3c"))   # RFC 4493 key
>>> mac.tag(b"").hex()
'bb1d6929e95937287fa37d129b756746'
"""

from __future__ import annotations

import collections
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Mapping

from cryptography.hazmat.primitives import cmac
from cryptography.hazmat.primitives.ciphers import algorithms

#: Environment variable naming the key file (when no --key-file is given).
KEY_ENV = "ETC_SECOC_KEY_FILE"
#: The bench's development key (16 ASCII bytes "ETC-BENCH-DEVKEY"): documented, public, for the
#: bench only. Nodes that use it say so on stderr.
DEV_KEY = b"ETC-BENCH-DEVKEY"
#: Start of the epoch clock (Unix seconds) and its tick.
EPOCH_UNIX_S = 1_700_000_000
EPOCH_TICK_S = 1.0 / 64.0
#: The epoch's width in bits (the sync messages' Value).
EPOCH_BITS = 36
#: Frames beyond the last accepted FV a receiver still accepts (at least one FV wrap).
ACCEPT_WINDOW = 64
#: Failed frames in a row after which a synchronised receiver asks for a new epoch.
RESYNC_AFTER_FAILURES = 3
#: Least time between two sync requests of one receiver for one stream.
SYNC_RETRY_S = 0.2
#: Nonces a receiver remembers per stream: of its own requests, and as many of others' it saw.
NONCES_KEPT = 4
#: Request nonces a node remembers per stream as heard (answered, noted or its own): a request
#: with one of them again is a replay, neither answered nor noted.
NONCES_HEARD = 4096

#: Sync message of each node (the node that sends it).
SYNC_MESSAGES = {"ECU": "ETC_SECOC_ECU", "PLANT": "ETC_SECOC_PLANT"}

OK, FAILED, UNSYNCED = "OK", "FAILED", "UNSYNCED"

_M_MAX = 0xFFFFFFFF


class SecOCKeyError(Exception):
    """A key file that is missing, unreadable or malformed (one-line message naming it)."""


@dataclass(frozen=True)
class Key:
    key: bytes
    source: str            # the file, or "development key"
    development: bool

    def warning(self, prog: str) -> str | None:
        """The one-line warning a node prints when it runs on the development key."""
        if not self.development:
            return None
        return (f"{prog}: WARNING: SecOC DEVELOPMENT KEY in use (no --key-file, no {KEY_ENV}): "
                "bench only, anyone with this repository can forge frames")


def load_key_file(path: str | Path) -> bytes:
    """The AES-128 key in a key file: 32 hex digits on one line (comments with #)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="ascii")
    except FileNotFoundError:
        raise SecOCKeyError(f"SecOC key file not found: {path}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise SecOCKeyError(f"cannot read SecOC key file {path}: {getattr(exc, 'strerror', None) or exc}") from None
    lines = [ln.split("#", 1)[0].strip() for ln in text.splitlines()]
    lines = [ln for ln in lines if ln]
    if len(lines) != 1:
        raise SecOCKeyError(f"malformed SecOC key file {path}: expected one line of 32 hex digits, "
                            f"found {len(lines)} non-comment lines")
    digits = lines[0].removeprefix("0x")
    try:
        key = bytes.fromhex(digits)
    except ValueError:
        count = sum(c in "0123456789abcdefABCDEF" for c in digits)
        what = (f"{count} hex digits, AES-128 needs 32" if count == len(digits.replace(" ", ""))
                else "not hex digits")             # (an odd count: fromhex refuses it)
        raise SecOCKeyError(f"malformed SecOC key file {path}: {what}") from None
    if len(key) != 16:
        raise SecOCKeyError(f"malformed SecOC key file {path}: {len(key) * 8}-bit key, AES-128 needs 32 hex digits")
    return key


def resolve_key(path: str | Path | None = None, environ: Mapping[str, str] | None = None) -> Key:
    """The key of this node: ``path``, else the file ``$ETC_SECOC_KEY_FILE``, else DEV_KEY."""
    environ = os.environ if environ is None else environ
    path = path or environ.get(KEY_ENV) or None
    if path:
        return Key(load_key_file(path), str(path), False)
    return Key(DEV_KEY, "development key", True)


class Mac:
    """AES-128 CMAC (RFC 4493) under one key; the cipher context is made once and copied."""

    def __init__(self, key: bytes):
        if len(key) != 16:
            raise ValueError("AES-128 needs a 16-byte key")
        self._base = cmac.CMAC(algorithms.AES(key))

    def tag(self, data: bytes) -> bytes:
        c = self._base.copy()
        c.update(data)
        return c.finalize()


def uds_secret(key: bytes, vin: str) -> bytes:
    """The ECU's SecurityAccess key K_SA (16 bytes): CMAC(K, "ETC-UDS-SA-L1" || VIN), the
    AES-128 key of :func:`ecu.diagnostics.uds.security_key`."""
    return Mac(key).tag(b"ETC-UDS-SA-L1" + vin.encode("ascii"))


def epoch_tick(now_s: float) -> int:
    return int((now_s - EPOCH_UNIX_S) // EPOCH_TICK_S)


def wait_for_fresh_epoch(clock: Callable[[], float] = time.time, sleep=time.sleep) -> None:
    """Sleep past the second epoch tick boundary from now, so that this sender's first epoch is
    above every epoch of a sender that ran before it on this host (module documentation)."""
    now = clock()
    sleep(max(0.0, (epoch_tick(now) + 2) * EPOCH_TICK_S + EPOCH_UNIX_S - now) + 1e-4)


@dataclass(frozen=True)
class SecuredSpec:
    """Where SecOC puts its fields in one message, resolved once from the DBC."""

    name: str
    frame_id: int
    length: int
    data_id: int
    fv_start: int
    fv_bits: int
    mac_start: int
    mac_bytes: int
    keep_mask: int           # clears the CRC byte, the FV and the MAC bits (little-endian int)
    crc: Callable            # E2E profile 2 CRC of the finished frame (dbc.codec.FrameSpec.crc)
    sender: str
    receivers: frozenset
    fv_mask: int = 0         # derived in __post_init__ (resolved once: the per-frame path is lean)
    mac_mask: int = 0
    window: int = 0
    prefix: bytes = b""      # SecOCDataID, 2 bytes big-endian: the MAC input's start

    def __post_init__(self):
        object.__setattr__(self, "fv_mask", (1 << self.fv_bits) - 1)
        object.__setattr__(self, "mac_mask", (1 << (8 * self.mac_bytes)) - 1)
        object.__setattr__(self, "window", max(ACCEPT_WINDOW, 1 << self.fv_bits))
        object.__setattr__(self, "prefix", self.data_id.to_bytes(2, "big"))


def _signal(message, suffix):
    found = [s for s in message.signals if s.name.endswith(suffix)]
    return found[0] if len(found) == 1 else None


def secured_specs(codec) -> dict[int, SecuredSpec]:
    """The secured messages of a codec's database (those with a SecOCDataID and *_FV, *_MAC)."""
    out = {}
    for spec in codec.specs:
        m = spec.message
        attr = m.dbc.attributes.get("SecOCDataID") if m.dbc else None
        fv, mac = _signal(m, "_FV"), _signal(m, "_MAC")
        if attr is None or fv is None or mac is None:
            continue
        if mac.length % 8 or mac.start % 8 or mac.length < 24 or mac.byte_order != "little_endian" \
                or fv.byte_order != "little_endian":
            raise ValueError(f"{m.name}: the MAC must be whole bytes, at least 24 bits, Intel byte order "
                             f"({mac.name} is {mac.length} bits from bit {mac.start})")
        bits = 8 * m.length
        keep = ((1 << bits) - 1) & ~0xFF & ~(((1 << fv.length) - 1) << fv.start) \
            & ~(((1 << mac.length) - 1) << mac.start)
        receivers = frozenset(r for s in m.signals for r in s.receivers)
        out[m.frame_id] = SecuredSpec(m.name, m.frame_id, m.length, int(attr.value), fv.start, fv.length,
                                      mac.start, mac.length // 8, keep, spec.crc, m.senders[0], receivers)
    return out


@dataclass
class TxStream:
    spec: SecuredSpec
    R: int
    M: int = 0


@dataclass
class RxStream:
    spec: SecuredSpec
    R: int | None = None                   # None: no freshness yet (unsynchronised)
    last: int = -1                         # M of the last accepted frame (-1: none in R yet)
    prev: tuple[int, int] | None = None    # (R, last) of the previous epoch, until R verifies
    #: nonces of this node's own requests, used up only by their answers (or by its own newer
    #: requests): others' requests, however many, never push one out
    own: collections.deque = field(default_factory=lambda: collections.deque(maxlen=NONCES_KEPT))
    #: nonces of other requests seen on the bus for the stream (someone else's, or forged or
    #: replayed ones in this node's name)
    seen: collections.deque = field(default_factory=lambda: collections.deque(maxlen=NONCES_KEPT))
    failures: int = 0                      # failed frames in a row
    requested_s: float | None = None       # when this node last asked
    asked_back: int | None = None          # the epoch tick it last asked a starting peer in

    @property
    def nonces(self) -> list[tuple[int, bool]]:
        """Every nonce kept, with whether it is this node's own: (nonce, own)."""
        return [(n, True) for n in self.own] + [(n, False) for n in self.seen]


@dataclass
class SecOCStats:
    accepted: int = 0
    failed: int = 0          # MAC or freshness did not verify (dropped)
    unsynced: int = 0        # dropped before the first synchronisation
    requests_sent: int = 0
    responses_sent: int = 0
    syncs_accepted: int = 0
    syncs_refused: int = 0   # responses that did not verify or were not fresh
    requests_ignored: int = 0  # requests answered too often (rate limit)
    requests_refused: int = 0  # requests whose MAC failed (forged, another key) or heard before (replayed)

    def describe(self) -> str:
        """The counters in one line (a node's exit summary)."""
        return (f"frames verified {self.accepted}, failed {self.failed}, before the sync {self.unsynced}; "
                f"sync requests sent {self.requests_sent}, answered {self.responses_sent}, "
                f"ignored {self.requests_ignored}, refused {self.requests_refused}; "
                f"responses accepted {self.syncs_accepted}, refused {self.syncs_refused}")


class Endpoint:
    """SecOC for one node (``"ECU"`` or ``"PLANT"``): protects the secured messages it sends,
    verifies those it receives, and runs the synchronisation (see the module documentation).

    ``clock`` gives the epoch clock (Unix seconds); ``nonce`` draws request nonces."""

    def __init__(self, codec, key: bytes, node: str, clock: Callable[[], float] = time.time,
                 nonce: Callable[[], int] = lambda: int.from_bytes(os.urandom(4), "big")):
        if node not in SYNC_MESSAGES:
            raise ValueError(f"unknown node {node!r}")
        self.node = node
        self.mac = Mac(key)
        self.clock = clock
        self._nonce = nonce
        specs = secured_specs(codec)
        now_tick = epoch_tick(clock())
        self.tx = {fid: TxStream(s, now_tick) for fid, s in specs.items() if s.sender == node}
        self.rx = {fid: RxStream(s) for fid, s in specs.items() if node in s.receivers}
        self._tx_by_data_id = {t.spec.data_id: t for t in self.tx.values()}
        self._rx_by_data_id = {r.spec.data_id: r for r in self.rx.values()}
        db = codec.db
        self._sync = {n: db.get_message_by_name(name) for n, name in SYNC_MESSAGES.items()}
        self._sync_by_id = {m.frame_id: m for m in self._sync.values()}
        self._sync_data_id = {m.frame_id: int(m.dbc.attributes["SecOCDataID"].value) for m in self._sync.values()}
        self.own_sync_id = self._sync[node].frame_id
        self.stats = SecOCStats()
        self._all_synced = False
        #: per stream (SecOCDataID), the request nonces heard: a bounded set, oldest out first
        self._heard: dict[int, tuple[set, collections.deque]] = {}

    # -- properties ----------------------------------------------------------------------
    @property
    def sync_ids(self) -> frozenset:
        return frozenset(self._sync_by_id)

    @property
    def synced(self) -> bool:
        """Every stream this node receives has a freshness value (once true, true for good)."""
        if not self._all_synced:
            self._all_synced = all(r.R is not None for r in self.rx.values())
        return self._all_synced

    def is_synced(self, frame_id: int) -> bool:
        r = self.rx.get(frame_id)
        return r is not None and r.R is not None

    # -- the MAC -------------------------------------------------------------------------
    def _tag(self, spec: SecuredSpec, head: bytes, R_bytes: bytes, M: int) -> int:
        """The truncated MAC (as the Intel ``*_MAC`` value) over ``head`` (SecOCDataID and the
        masked frame, :meth:`_head`), R (8 bytes, big-endian) and M."""
        c = self.mac._base.copy()
        c.update(head + R_bytes + M.to_bytes(4, "big"))
        return int.from_bytes(c.finalize()[:spec.mac_bytes], "little")

    @staticmethod
    def _head(spec: SecuredSpec, masked: int) -> bytes:
        """The MAC input's start: SecOCDataID (2 bytes) and the frame with CRC, FV and MAC 0."""
        return spec.prefix + masked.to_bytes(spec.length, "little")

    def protect(self, frame_id: int, payload: bytes) -> bytes:
        """A frame of a secured message this node sends: the next FV, the MAC, the E2E CRC again.
        Other frames come back unchanged."""
        t = self.tx.get(frame_id)
        if t is None:
            return payload
        s = t.spec
        if t.M > _M_MAX:                              # counter exhausted: a new epoch
            t.R, t.M = max(t.R + 1, epoch_tick(self.clock())), 0   # (receivers resynchronise)
        M = t.M
        t.M += 1
        v = int.from_bytes(payload, "little") & s.keep_mask
        tag = self._tag(s, self._head(s, v), t.R.to_bytes(8, "big"), M)
        out = bytearray((v | ((M & s.fv_mask) << s.fv_start) | (tag << s.mac_start)).to_bytes(s.length, "little"))
        out[0] = s.crc(out)
        return bytes(out)

    def verify(self, frame_id: int, data: bytes) -> str:
        """OK (accepted, its FV now the last), FAILED or UNSYNCED for a received secured frame
        (the E2E check has passed). Frames of other messages are OK."""
        r = self.rx.get(frame_id)
        if r is None:
            return OK
        if r.R is None:
            self.stats.unsynced += 1
            return UNSYNCED
        s = r.spec
        v = int.from_bytes(data, "little")
        low = (v >> s.fv_start) & s.fv_mask
        tag = (v >> s.mac_start) & s.mac_mask
        head = self._head(s, v & s.keep_mask)
        step = 1 << s.fv_bits
        epochs = ((r.R, r.last),) if r.prev is None else ((r.R, r.last), r.prev)
        for i, (R, last) in enumerate(epochs):
            M = last + 1 + ((low - (last + 1)) & s.fv_mask)
            R_bytes = R.to_bytes(8, "big")
            while M - last <= s.window and M <= _M_MAX:
                if self._tag(s, head, R_bytes, M) == tag:
                    if i == 0:
                        r.last, r.prev = M, None
                    else:
                        r.prev = (R, M)
                    r.failures = 0
                    self.stats.accepted += 1
                    return OK
                M += step
        r.failures += 1
        self.stats.failed += 1
        return FAILED

    def same_data(self, frame_id: int, data: bytes, other: bytes | None) -> bool:
        """Two frames of a secured message this node receives carry the same data: they are equal
        but for the fields a sender sending its frame again changes (the FV, the MAC and the E2E
        CRC over them). False for any other message, and for ``other`` None."""
        r = self.rx.get(frame_id)
        if r is None or other is None or len(data) != len(other):
            return False
        return (int.from_bytes(data, "little") ^ int.from_bytes(other, "little")) & r.spec.keep_mask == 0

    # -- synchronisation -----------------------------------------------------------------
    def _sync_frame(self, kind: int, stream: int, value: int, mac: int) -> tuple[int, bytes]:
        m = self._sync[self.node]
        names = [s.name for s in m.signals]          # Kind, Stream, Value, MAC (etc.dbc order)
        data = m.encode(dict(zip(names, (kind, stream, value, mac))), strict=True)
        return m.frame_id, bytes(data)

    def _decode_sync(self, frame_id: int, data: bytes) -> tuple[int, int, int, int] | None:
        m = self._sync_by_id[frame_id]
        if len(data) != m.length:
            return None
        try:
            v = m.decode(bytes(data), decode_choices=False, scaling=False)
        except Exception:
            return None
        return tuple(int(v[s.name]) for s in m.signals)    # kind, stream, value, mac

    def _response_mac(self, sync_frame_id: int, stream: int, nonce: int, R: int) -> int:
        data = (self._sync_data_id[sync_frame_id].to_bytes(2, "big") + bytes((stream,))
                + nonce.to_bytes(4, "big") + R.to_bytes(8, "big"))
        return int.from_bytes(self.mac.tag(data)[:3], "little")

    def _request_mac(self, sync_frame_id: int, stream: int, value: int) -> int:
        """A request's truncated MAC: CMAC(K, SecOCDataID of the sync message (2 bytes) || 0
        (Kind, 1 byte) || Stream (1) || Value (nonce and start-up bit, 5 bytes)), first 3 bytes;
        9 bytes of input, a response's 15: no request's MAC is a response's."""
        data = (self._sync_data_id[sync_frame_id].to_bytes(2, "big") + bytes((0, stream))
                + value.to_bytes(5, "big"))
        return int.from_bytes(self.mac.tag(data)[:3], "little")

    def _heard_before(self, stream: int, nonce: int) -> bool:
        """Whether a request nonce was heard for ``stream`` before; notes it if not."""
        heard, order = self._heard.setdefault(stream, (set(), collections.deque()))
        if nonce in heard:
            return True
        heard.add(nonce)
        order.append(nonce)
        if len(order) > NONCES_HEARD:
            heard.discard(order.popleft())
        return False

    def requests(self, now_s: float | None = None, peer: str | None = None) -> list[tuple[int, bytes]]:
        """Sync requests due now: for every stream without freshness, or with
        RESYNC_AFTER_FAILURES failures in a row, at most every SYNC_RETRY_S per stream; with
        ``peer`` (a start-up request came from it): every stream that node sends, now, once per
        epoch tick (a starting node asks for each of its streams at once: one ask back for all)."""
        out = []
        startup = not any(r.R is not None for r in self.rx.values())
        tick = epoch_tick(self.clock()) if peer is not None else None
        for r in self.rx.values():
            if peer is not None:
                if r.spec.sender != peer or r.asked_back == tick:
                    continue
                r.asked_back = tick
            elif r.R is not None and r.failures < RESYNC_AFTER_FAILURES:
                continue
            if peer is None and now_s is not None and r.requested_s is not None \
                    and now_s - r.requested_s < SYNC_RETRY_S:
                continue                                   # (asking back a peer that starts: now)
            nonce = self._nonce() & 0xFFFFFFFF
            for _ in range(8):                    # (one heard before: its request would be refused
                if not self._heard_before(r.spec.data_id, nonce):   # as a replay; 8 draws bound a
                    break                                           # source that repeats itself)
                nonce = self._nonce() & 0xFFFFFFFF
            r.own.append(nonce)
            r.requested_s = now_s
            r.failures = 0
            self.stats.requests_sent += 1
            value = nonce | (startup << 32)
            out.append(self._sync_frame(0, r.spec.data_id, value,
                                        self._request_mac(self.own_sync_id, r.spec.data_id, value)))
        return out

    def on_sync(self, frame_id: int, data: bytes, now_s: float | None = None) -> list[tuple[int, bytes]]:
        """A sync frame from the bus: notes requests, answers those of another node for the
        streams this node sends (and after a start-up request asks the requester for its
        streams), takes responses for those it receives. A frame on this node's own sync
        message (its echo, or one in its name it did not send) is only noted. Returns the
        frames to send.
        Malformed frames are ignored (counted as refused)."""
        if frame_id not in self._sync_by_id:
            return []
        fields_ = self._decode_sync(frame_id, data)
        if fields_ is None:
            self.stats.syncs_refused += 1
            return []
        kind, stream, value, mac = fields_
        if kind == 0:
            nonce, startup = value & 0xFFFFFFFF, bool(value >> 32 & 1)
            rx = self._rx_by_data_id.get(stream)
            if frame_id == self.own_sync_id and rx is not None and nonce in rx.own:
                return []                                  # this node's own request, echoed
            if stream not in self._rx_by_data_id and stream not in self._tx_by_data_id:
                return []                                  # a stream this node has no part in
            # only the key holder's requests, each once: a forged one (no key) or a replayed
            # one would make the sender start an epoch and, noted, push the nonce of the one
            # it answered out of the receiver's NONCES_KEPT (desynchronised for good, before)
            if mac != self._request_mac(frame_id, stream, value):
                self.stats.requests_refused += 1
                return []
            if self._heard_before(stream, nonce):
                if frame_id != self.own_sync_id:   # (on its own message: its echo, late, or a
                    self.stats.requests_refused += 1   # replay that the sender refuses and counts)
                return []
            if rx is not None and nonce not in rx.own and nonce not in rx.seen:
                # someone else asked, its answer counts: another node, or a request in this
                # node's own name that it never sent (forged or replayed; the sender answers
                # it with a new epoch all the same, which this node must then follow). Kept
                # apart from the node's own nonces, which a burst of forged requests would
                # otherwise push out before the answer to them came
                rx.seen.append(nonce)
            t = self._tx_by_data_id.get(stream)
            if t is None or frame_id == self.own_sync_id:
                return []
            out = []
            tick = epoch_tick(self.clock())
            if t.R > tick:
                self.stats.requests_ignored += 1           # R one tick ahead: not before the next
            else:
                t.R, t.M = max(t.R + 1, tick), 0
                self.stats.responses_sent += 1
                out.append(self._sync_frame(1, stream, t.R,
                                            self._response_mac(self.own_sync_id, stream, nonce, t.R)))
            if startup:
                peer = next(n for n, m in self._sync.items() if m.frame_id == frame_id)
                out += self.requests(now_s, peer=peer)
            return out
        r = self._rx_by_data_id.get(stream)
        if r is None or frame_id == self.own_sync_id:
            return []
        for own, kept in ((True, r.own), (False, r.seen)):
            for i, nonce in enumerate(kept):
                if self._response_mac(frame_id, stream, nonce, value) != mac:
                    continue
                if (value > r.R) if r.R is not None else own:
                    if r.R is not None:
                        r.prev = (r.R, r.last)
                    r.R, r.last, r.failures = value, -1, 0
                    del kept[i]
                    self.stats.syncs_accepted += 1
                    return []
                self.stats.syncs_refused += 1
                return []
        self.stats.syncs_refused += 1
        return []
