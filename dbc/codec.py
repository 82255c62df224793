"""Frame codec: cantools encoding with AUTOSAR E2E profile 2 protection, and the receive checks.

Layout convention of every cyclic message in ``etc.dbc`` (E2E profile 2):

* byte 0 is the CRC8 computed by :func:`cantools.autosar.end_to_end.compute_profile2_crc`
  (AUTOSAR CRC8, polynomial 0x2F) over bytes 1..n-1 followed by the message's ``E2EDataID``
  attribute (one DataID for all 16 counter values). The CRC is ``fastcrc.crc8.autosar`` (the
  Rust ``crc`` crate's CRC-8/AUTOSAR): 0.07 us per 8-byte frame against 4.6 us for crccheck's
  pure-Python one (what cantools' helper calls), which made the CRC the largest single cost of
  reading a log. tests/test_dbc.py checks every frame against cantools' helper and a bitwise
  reference;
* the low nibble of byte 1 is the 4-bit alive counter, +1 per frame modulo 16.

Messages authenticated by SecOC (dbc/secoc.py) also carry a truncated freshness value
(``*_FV``) and a truncated MAC (``*_MAC``): :meth:`Codec.encode` writes them as 0 (they are not
data the caller gives), and :class:`dbc.secoc.Endpoint` fills them in before the frame is sent.
The codec checks no MAC (a log reader has no key). The SecOC synchronisation messages carry no
E2E protection (their MAC protects them) and are not handled by the codec
(:meth:`Codec.spec_by_id` is None for them): :mod:`dbc.secoc` encodes and decodes them.

The receiver checks length, then CRC, then (per message, in :class:`AliveCounter`) the counter.
Each message is looked up once at construction; the per-frame path is a dict lookup, one
``cantools`` encode or decode, and one CRC.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import can
import cantools
import fastcrc


_crc8_autosar = fastcrc.crc8.autosar


class FrameError(Exception):
    """A frame the receiver rejects. ``kind`` is one of ``unknown_id``, ``length``, ``checksum``."""

    kind = "frame"


class UnknownFrame(FrameError):
    kind = "unknown_id"


class BadLength(FrameError):
    kind = "length"


class BadChecksum(FrameError):
    kind = "checksum"


@dataclass(frozen=True, slots=True)
class FrameSpec:
    """What the codec needs to know about one message, resolved once from the DBC."""

    name: str
    frame_id: int
    length: int
    cycle_time_s: float | None
    data_id: int
    counter_signal: str
    crc_signal: str
    message: cantools.database.can.Message
    ranges: tuple[tuple[str, float, float], ...]   # (signal, min, max) of the data signals
    data_id_byte: bytes = b"\x00"                     # bytes((data_id,)), resolved once
    security_signals: tuple[str, ...] = ()             # SecOC *_FV and *_MAC: encoded as 0

    def crc(self, payload: bytes | bytearray) -> int:
        """E2E profile 2 CRC8 of a payload: CRC-8/AUTOSAR over bytes 1..n-1 and the DataID
        (what :func:`cantools.autosar.end_to_end.compute_profile2_crc` computes)."""
        return _crc8_autosar(bytes(payload[1:]) + self.data_id_byte)

    def limits(self, signal: str) -> tuple[float, float]:
        """(minimum, maximum) of a signal in physical units, as the DBC declares them."""
        sig = self.message.get_signal_by_name(signal)
        return float(sig.minimum), float(sig.maximum)


def _spec(message: cantools.database.can.Message) -> FrameSpec:
    counters = [s.name for s in message.signals if s.name.endswith("_Counter")]
    crcs = [s.name for s in message.signals if s.name.endswith("_CRC")]
    if len(counters) != 1 or len(crcs) != 1:
        raise ValueError(f"message {message.name} needs exactly one *_Counter and one *_CRC signal")
    crc_sig = message.get_signal_by_name(crcs[0])
    cnt_sig = message.get_signal_by_name(counters[0])
    if crc_sig.start != 0 or crc_sig.length != 8 or cnt_sig.start != 8 or cnt_sig.length != 4:
        raise ValueError(f"message {message.name}: CRC must be byte 0 and the counter the low nibble of byte 1")
    attr = message.dbc.attributes.get("E2EDataID") if message.dbc else None
    if attr is None:
        raise ValueError(f"message {message.name} has no E2EDataID attribute")
    cycle = message.cycle_time / 1000.0 if message.cycle_time else None
    security = tuple(s.name for s in message.signals if s.name.endswith(("_FV", "_MAC")))
    ranges = tuple((s.name, float(s.minimum), float(s.maximum)) for s in message.signals
                   if s.name not in (counters[0], crcs[0]) and s.name not in security)
    data_id = int(attr.value)
    if not 0 <= data_id <= 0xFF:
        raise ValueError(f"message {message.name}: E2EDataID {data_id} is not one byte (0..255)")
    return FrameSpec(message.name, message.frame_id, message.length, cycle, data_id,
                     counters[0], crcs[0], message, ranges, bytes((data_id,)), security)


def is_e2e_protected(message: cantools.database.can.Message) -> bool:
    """Whether a message carries E2E profile 2 protection (a ``*_CRC`` signal)."""
    return any(s.name.endswith("_CRC") for s in message.signals)


class Codec:
    """Encode and decode the ETC frames of one database.

    >>> import dbc
    >>> codec = Codec(dbc.load())
    >>> data = codec.encode(dbc.SUPPLY, {"SupplyVoltage_V": 12.0}, counter=3)
    >>> spec, values = codec.decode(0xD0, data)
    >>> spec.name, values["SupplyVoltage_V"], values["SUP_Counter"]
    ('ETC_SUPPLY', 12.0, 3)
    """

    def __init__(self, db: cantools.database.can.Database):
        self.db = db
        self._by_name = {m.name: _spec(m) for m in db.messages if is_e2e_protected(m)}
        self._by_id = {s.frame_id: s for s in self._by_name.values()}

    def spec(self, name: str) -> FrameSpec:
        try:
            return self._by_name[name]
        except KeyError:
            raise KeyError(f"no message named {name!r} in the DBC") from None

    def spec_by_id(self, frame_id: int) -> FrameSpec | None:
        return self._by_id.get(frame_id)

    @property
    def specs(self) -> tuple[FrameSpec, ...]:
        return tuple(self._by_name.values())

    def encode(self, name: str, signals: Mapping[str, float], counter: int) -> bytes:
        """Encode ``signals`` (without counter and CRC), then apply the counter and CRC.

        As strict as ``cantools`` ``strict=True`` (every data signal present and within its DBC
        range, else :class:`FrameError`), but checked here against the ranges resolved once,
        which costs a third of cantools' generic check on the 1 kHz path.
        """
        spec = self._by_name[name]
        for sig, lo, hi in spec.ranges:
            v = signals[sig]
            if not lo <= v <= hi:
                raise FrameError(f"{name}.{sig} = {v!r} is outside [{lo:g}, {hi:g}]")
        values = dict(signals)
        values[spec.counter_signal] = counter & 0xF
        values[spec.crc_signal] = 0
        for sig in spec.security_signals:
            values[sig] = 0
        payload = bytearray(spec.message.encode(values, scaling=True, strict=False))
        payload[0] = spec.crc(payload)
        return bytes(payload)

    def frame(self, name: str, signals: Mapping[str, float], counter: int,
              timestamp: float = 0.0) -> can.Message:
        """A :class:`can.Message` carrying the encoded frame (standard 11-bit ID, classic CAN)."""
        spec = self._by_name[name]
        return can.Message(timestamp=timestamp, arbitration_id=spec.frame_id, is_extended_id=False,
                           dlc=spec.length, data=self.encode(name, signals, counter))

    def decode(self, frame_id: int, data: bytes | bytearray) -> tuple[FrameSpec, dict]:
        """Check length and CRC, then decode. Raises :class:`FrameError` for a bad frame."""
        spec = self._by_id.get(frame_id)
        if spec is None:
            raise UnknownFrame(f"unknown frame ID 0x{frame_id:03X}")
        if len(data) != spec.length:
            raise BadLength(f"{spec.name}: length {len(data)}, expected {spec.length}")
        if spec.crc(data) != data[0]:
            raise BadChecksum(f"{spec.name}: CRC mismatch")
        return spec, spec.message.decode(bytes(data), decode_choices=False, scaling=True)


class AliveCounter:
    """Receive-side alive-counter check of E2E profile 2 (after AUTOSAR ``E2E_P02Check``).

    ``check(counter)`` returns one of:

    * ``INITIAL``: the first frame seen (or the first after :meth:`reset`);
    * ``OK``: counter advanced by 1;
    * ``OK_SOME_LOST``: advanced by 2..``max_delta`` (frames lost, data still new);
    * ``REPEATED``: same counter as the last frame (no new data);
    * ``WRONG_SEQUENCE``: advanced by more than ``max_delta``.

    >>> ac = AliveCounter(max_delta=2)
    >>> [ac.check(c) for c in (5, 6, 6, 8, 12)]
    ['INITIAL', 'OK', 'REPEATED', 'OK_SOME_LOST', 'WRONG_SEQUENCE']
    """

    INITIAL = "INITIAL"
    OK = "OK"
    OK_SOME_LOST = "OK_SOME_LOST"
    REPEATED = "REPEATED"
    WRONG_SEQUENCE = "WRONG_SEQUENCE"

    def __init__(self, max_delta: int = 1):
        if not 1 <= max_delta <= 14:
            raise ValueError("max_delta must be in 1..14")
        self.max_delta = max_delta
        self.last: int | None = None

    def reset(self) -> None:
        self.last = None

    def check(self, counter: int) -> str:
        last, self.last = self.last, counter
        if last is None:
            return self.INITIAL
        delta = (counter - last) & 0xF
        if delta == 0:
            return self.REPEATED
        if delta == 1:
            return self.OK
        if delta <= self.max_delta:
            return self.OK_SOME_LOST
        return self.WRONG_SEQUENCE
