"""Frame codec: cantools encoding with AUTOSAR E2E profile 2 protection, and the receive checks.

Layout convention of every cyclic message in ``etc.dbc`` (E2E profile 2):

* byte 0 is the CRC8 computed by :func:`cantools.autosar.end_to_end.compute_profile2_crc`
  (AUTOSAR CRC8, polynomial 0x2F) over bytes 1..n-1 followed by the message's ``E2EDataID``
  attribute (one DataID for all 16 counter values). The CRC is ``fastcrc.crc8.autosar`` (the
  Rust ``crc`` crate's CRC-8/AUTOSAR), tens of times faster than crccheck's pure-Python one
  (what cantools' helper calls; docs/speed.md), which made the CRC the largest single cost of
  reading a log. tests/test_dbc.py checks every frame against cantools' helper and a bitwise
  reference;
* the low nibble of byte 1 is the 4-bit alive counter, +1 per frame modulo 16.

Messages authenticated by SecOC (dbc/secoc.py) also carry a truncated freshness value
(``*_FV``) and a truncated MAC (``*_MAC``): :meth:`Codec.encode` writes them as 0 (they are not
data the caller gives), and :class:`dbc.secoc.Endpoint` fills them in before the frame is sent.
The codec checks no MAC (a log reader has no key). The SecOC synchronisation messages carry no
E2E protection (their MAC protects them) and are not handled by the codec
(:meth:`Codec.decode` calls them unknown): :mod:`dbc.secoc` encodes and decodes them.

The receiver checks length, then CRC, then (per message, in :class:`AliveCounter`) the counter.

**The per-frame path.** cantools is the single source of every message's layout, but its
generic ``Message.encode``/``decode`` cost a few microseconds of Python per call, several times
per 1 ms tick in each node. So the codec compiles each message once, at construction, from
cantools' own ``Message``/``Signal`` objects into a :class:`Layout`: per signal its bit offset
and mask in the payload read as one integer (Intel signals in the little-endian integer,
Motorola ones in the big-endian one, where both are contiguous), its sign bit, and cantools'
numeric conversion (the ``scale`` and ``offset`` of the signal's ``conversion``). Encoding is
then a few integer operations and ``round((value - offset) / scale)`` per signal, which is what
cantools' conversions compute; decoding ``raw * scale + offset``. tests/test_codec.py checks
both against cantools itself (random values over every range, random payloads, the
quantisation boundaries, signed and Motorola signals of a test database). A message with a
layout this cannot express (float or multiplexed signals) keeps cantools' encode and decode.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import can
import cantools
import fastcrc
from cantools.database.conversion import BaseConversion, IdentityConversion, LinearConversion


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


#: How one signal's raw value comes from its physical value (cantools' numeric conversions).
_IDENTITY, _LINEAR, _CANTOOLS = 0, 1, 2


@dataclass(frozen=True, slots=True)
class Layout:
    """One message's signals, compiled once from cantools' ``Message`` for the per-frame path.

    ``fields`` has one tuple per signal, in the message's order::

        (name, big_endian, shift, mask, sign, kind, scale, offset, to_raw)

    The raw value of a signal is ``(payload >> shift) & mask``, the payload read as one integer,
    little-endian (Intel signals) or big-endian (Motorola: ``shift`` is the position of its
    least significant bit there); ``sign`` is its sign bit (0: unsigned). ``scale`` and
    ``offset`` are those of the signal's numeric conversion in cantools (a signal with choices
    wraps the same one), ``to_raw`` its ``numeric_scaled_to_raw``; ``kind`` says which
    conversion that is: ``_IDENTITY`` (raw = round(value)), ``_LINEAR`` (raw = round((value -
    offset) / scale)), ``_CANTOOLS`` (any other: ``to_raw`` itself is called)."""

    name: str
    length: int
    fields: tuple[tuple, ...]
    big_endian: bool                  # any Motorola signal (the big-endian integer is needed)

    @classmethod
    def of(cls, message: cantools.database.can.Message) -> Layout | None:
        """The layout of ``message``, or None when it has float or multiplexed signals (those
        messages keep cantools' encode and decode). Raises ValueError when a signal's DBC range
        does not fit its bits (cantools would fail to pack values the range allows)."""
        if message.is_multiplexed() or message.is_container:
            return None
        n = message.length
        fields = []
        for sig in message.signals:
            conv = sig.conversion
            if conv.is_float:
                return None
            num = BaseConversion.factory(scale=conv.scale, offset=conv.offset, choices=None, is_float=False)
            kind = (_IDENTITY if isinstance(num, IdentityConversion)
                    else _LINEAR if isinstance(num, LinearConversion) else _CANTOOLS)
            big = sig.byte_order == "big_endian"
            if big:   # cantools' start: the MSB, in the DBC's sawtooth bit numbering
                shift = 8 * (n - 1 - sig.start // 8) + sig.start % 8 - sig.length + 1
            else:
                shift = sig.start
            if shift < 0 or shift + sig.length > 8 * n:
                raise ValueError(f"message {message.name}: signal {sig.name} lies outside its {n} bytes")
            sign = 1 << (sig.length - 1) if sig.is_signed else 0
            if sig.minimum is not None and sig.maximum is not None:
                lo, hi = sorted(num.numeric_scaled_to_raw(v) for v in (sig.minimum, sig.maximum))
                if lo < (-sign if sign else 0) or hi > ((sign - 1) if sign else (1 << sig.length) - 1):
                    raise ValueError(f"message {message.name}: the range of {sig.name} does not fit "
                                     f"its {sig.length} bits")
            fields.append((sig.name, big, shift, (1 << sig.length) - 1, sign, kind, num.scale, num.offset,
                           num.numeric_scaled_to_raw))
        return cls(message.name, n, tuple(fields), any(f[1] for f in fields))

    def pack(self, values: Mapping[str, float], checked: tuple[tuple, ...], v: int = 0) -> int:
        """The payload, as a little-endian integer: ``v`` (the bits set already) with the
        signals of ``checked`` (``(field, minimum, maximum)`` each) converted from ``values``
        as cantools converts them, each first checked against its range (else
        :class:`FrameError`)."""
        vb = 0
        for f, lo, hi in checked:
            x = values[f[0]]
            if not lo <= x <= hi:
                raise FrameError(f"{self.name}.{f[0]} = {x!r} is outside [{lo:g}, {hi:g}]")
            kind = f[5]
            raw = round((x - f[7]) / f[6]) if kind == _LINEAR else round(x) if kind == _IDENTITY else f[8](x)
            if f[1]:
                vb |= (raw & f[3]) << f[2]
            else:
                v |= (raw & f[3]) << f[2]
        if vb:
            v |= int.from_bytes(vb.to_bytes(self.length, "big"), "little")
        return v

    def decode(self, data: bytes | bytearray) -> dict:
        """Every signal of a payload of the right length, scaled, without choices: what
        ``Message.decode(data, decode_choices=False, scaling=True)`` gives."""
        v = int.from_bytes(data, "little")
        vb = int.from_bytes(data, "big") if self.big_endian else 0
        out = {}
        for name, big, shift, mask, sign, kind, scale, offset, _ in self.fields:
            raw = ((vb if big else v) >> shift) & mask
            if raw & sign:
                raw -= sign << 1
            out[name] = raw if kind == _IDENTITY else raw * scale + offset
        return out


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
    layout: Layout | None = None                       # None: cantools encodes and decodes
    data_fields: tuple[tuple, ...] = ()                # the layout's fields of the data signals, with
                                                       # their ranges: (field, min, max)
    #: The signal that says which control step a frame belongs to: a ``*_Step`` signal where the
    #: message has one (ETC_MOTOR_CMD: its alive counter counts frames, not steps), else the
    #: alive counter itself.
    step_signal: str = ""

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
    steps = [s for s in message.signals if s.name.endswith("_Step")]
    if len(steps) > 1 or steps and (steps[0].length != 4 or steps[0].is_signed or steps[0].scale != 1
                                    or steps[0].offset != 0):
        raise ValueError(f"message {message.name}: at most one *_Step signal, 4 bits unsigned, raw")
    if crc_sig.start != 0 or crc_sig.length != 8 or cnt_sig.start != 8 or cnt_sig.length != 4 \
            or crc_sig.byte_order != "little_endian" or cnt_sig.byte_order != "little_endian":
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
    layout = Layout.of(message)
    data_fields = ()
    if layout is not None:
        by_name = {f[0]: f for f in layout.fields}
        data_fields = tuple((by_name[name], lo, hi) for name, lo, hi in ranges)
    return FrameSpec(message.name, message.frame_id, message.length, cycle, data_id,
                     counters[0], crcs[0], message, ranges, bytes((data_id,)), security, layout, data_fields,
                     steps[0].name if steps else counters[0])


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

    @property
    def specs(self) -> tuple[FrameSpec, ...]:
        return tuple(self._by_name.values())

    def encode(self, name: str, signals: Mapping[str, float], counter: int) -> bytes:
        """Encode ``signals`` (without counter and CRC), then apply the counter and CRC.

        As strict as ``cantools`` ``strict=True`` (every data signal present and within its DBC
        range, else :class:`FrameError`; a missing one is a KeyError), checked against the
        ranges resolved once, then converted and packed by the message's :class:`Layout`
        (cantools' own encode for a message without one).
        """
        spec = self._by_name[name]
        layout = spec.layout
        if layout is not None:      # the counter in the low nibble of byte 1; CRC, FV, MAC 0
            payload = layout.pack(signals, spec.data_fields, (counter & 0xF) << 8).to_bytes(spec.length, "little")
            return bytes((spec.crc(payload),)) + payload[1:]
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
        return self.message(name, self.encode(name, signals, counter), timestamp)

    def message(self, name: str, data: bytes, timestamp: float = 0.0) -> can.Message:
        """A :class:`can.Message` of message ``name`` carrying ``data`` as it is (a frame
        encoded, then authenticated: dbc.secoc)."""
        return can.Message(timestamp=timestamp, arbitration_id=self._by_name[name].frame_id, is_extended_id=False,
                           dlc=len(data), data=data)

    def decode(self, frame_id: int, data: bytes | bytearray) -> tuple[FrameSpec, dict]:
        """Check length and CRC, then decode. Raises :class:`FrameError` for a bad frame."""
        spec = self._by_id.get(frame_id)
        if spec is None:
            raise UnknownFrame(f"unknown frame ID 0x{frame_id:03X}")
        if len(data) != spec.length:
            raise BadLength(f"{spec.name}: length {len(data)}, expected {spec.length}")
        if spec.crc(data) != data[0]:
            raise BadChecksum(f"{spec.name}: CRC mismatch")
        if spec.layout is not None:
            return spec, spec.layout.decode(data)
        return spec, spec.message.decode(bytes(data), decode_choices=False, scaling=True)


class AliveCounter:
    """Receive-side alive-counter check of E2E profile 2 (AUTOSAR ``E2E_P02Check``, R4.2.2).

    ``check(counter)`` returns one of:

    * ``INITIAL``: the first frame seen (or the first after :meth:`reset`);
    * ``OK``: counter advanced by 1;
    * ``OK_SOME_LOST``: advanced by 2 up to the tolerance (frames lost, data still new);
    * ``REPEATED``: same counter as the last valid frame (no new data);
    * ``WRONG_SEQUENCE``: advanced by more than the tolerance.

    The tolerance is E2E_P02Check's MaxDeltaCounter as it stands at a call: ``max_delta``
    (MaxDeltaCounterInit + 1, the call's own increment) right after a valid frame or a
    WRONG_SEQUENCE, one more for every REPEATED frame since and every frame with a wrong CRC
    (:meth:`wrong_crc`; the counter goes up at every call, at most to 15). After a WRONG_SEQUENCE the received counter is taken as the last valid one (a sender
    that restarted is followed at once): E2E_P02Check with a SyncCounterInit above 0, whose
    SYNC frames after the jump (mapped to E2E_P_OK by E2E_P02MapStatusToSM) are OK or
    OK_SOME_LOST here. tests/test_dbc.py compares it state for state with the rule written out.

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
        self._tolerance = max_delta          # MaxDeltaCounter at the next call (after its increment)

    def reset(self) -> None:
        self.last = None

    def check(self, counter: int) -> str:
        last = self.last
        if last is None:
            self.last, self._tolerance = counter, self.max_delta
            return self.INITIAL
        delta = (counter - last) & 0xF
        if delta == 0:
            if self._tolerance < 15:
                self._tolerance += 1
            return self.REPEATED
        tolerance, self._tolerance = self._tolerance, self.max_delta
        self.last = counter
        if delta == 1:
            return self.OK
        if delta <= tolerance:
            return self.OK_SOME_LOST
        return self.WRONG_SEQUENCE

    def wrong_crc(self) -> None:
        """A frame of the stream that failed its CRC check (its counter not read): E2E_P02Check
        raises MaxDeltaCounter at that call too (WRONGCRC), so the next valid frame may be one
        more counter ahead, as after a REPEATED one."""
        if self.last is not None and self._tolerance < 15:
            self._tolerance += 1
