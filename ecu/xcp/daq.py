"""Dynamic DAQ: the lists, ODTs and entries a master allocates, and their sampling.

Allocation follows the standard's sequence (FREE_DAQ, ALLOC_DAQ, ALLOC_ODT, ALLOC_ODT_ENTRY;
anything else out of order is ERR_SEQUENCE) within the limits below (ERR_MEMORY_OVERFLOW). An
ODT entry may cover any bytes of the measurement region, several measurements at once
(masters merge adjacent ones), padding included.

When a list starts, each ODT is compiled once into a sampler: the measurement readers it
covers and one :class:`struct.Struct` packing them (a slicing path for entries that cut a
measurement). Sampling an event then costs, per ODT, one call per measurement, one ``pack`` and
the DTO's header; nothing else is allocated per step.

DTO layout on CAN (MAX_DTO 8, identification field "absolute ODT number"):
``PID | [TS] | data``; with PID_OFF (a list of one ODT only) ``[TS] | data``. Every list sends
on its own identifier, ``daq_can_id + list number``, PID or not: the A2L's DAQ_LIST_CAN_ID n
FIXED (XCP on CAN, ecu/xcp/a2l.py), never on the RES identifier. The timestamp (2 bytes,
Intel, 1 ms per tick) is the control step's time: steps since start times the 1 ms period, so
it advances by exactly one tick per control step, in lockstep and in real time alike (wraps
after 65.536 s).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from math import isfinite
from typing import Any, Callable

from ecu.xcp import protocol as P
from ecu.xcp.memory import MEAS_BASE, Measurement

MAX_DAQ = 4                 # DAQ lists
MAX_ODT_PER_DAQ = 16        # ODTs per list
MAX_ENTRIES_PER_ODT = 7     # entries per ODT
MAX_ENTRIES = 64            # entries in all
MAX_DTO = 8
MAX_ODT_ENTRY_SIZE = MAX_DTO - 1
TIMESTAMP_SIZE = 2

#: Event channels: (name, cycle in ms, control steps per event).
EVENTS = (("control_1ms", 1, 1), ("slow_10ms", 10, 10))

_TS = struct.Struct("<H")


class DaqError(Exception):
    """A DAQ command the slave refuses; ``code`` is the XCP error code."""

    def __init__(self, code: int):
        super().__init__(f"XCP error 0x{code:02X}")
        self.code = code


@dataclass
class Entry:
    address: int = 0
    size: int = 0


@dataclass
class DaqList:
    odts: list[list[Entry]] = field(default_factory=list)
    mode: int = 0
    event: int | None = None
    prescaler: int = 1
    priority: int = 0
    selected: bool = False
    running: bool = False
    first_pid: int = 0
    # compiled when started
    samplers: list[tuple[bytes, bool, Callable[[], bytes]]] = field(default_factory=list)
    can_id: int = 0
    countdown: int = 0


class MeasurementReader:
    """Resolves measurement-region byte ranges to readers of the live ECU values."""

    def __init__(self, measurements: list[Measurement], core: Any):
        self.measurements = sorted(measurements, key=lambda m: m.address)
        self.core = core
        self.end = max((m.address + m.size for m in measurements), default=MEAS_BASE)

    def contains(self, address: int, length: int) -> bool:
        return MEAS_BASE <= address and address + length <= self.end

    def _parts(self, address: int, length: int) -> list[tuple[str, Measurement | None, int, int]]:
        """(kind, measurement, start, stop) pieces covering the range: "whole", "cut" or "pad"."""
        parts = []
        pos, end = address, address + length
        for m in self.measurements:
            if m.address + m.size <= pos or m.address >= end:
                continue
            if m.address > pos:
                parts.append(("pad", None, 0, m.address - pos))
                pos = m.address
            start, stop = pos - m.address, min(end, m.address + m.size) - m.address
            parts.append(("whole" if (start, stop) == (0, m.size) else "cut", m, start, stop))
            pos = m.address + stop
        if pos < end:
            parts.append(("pad", None, 0, end - pos))
        return parts

    def read(self, address: int, length: int) -> bytes:
        """The bytes of the range now (UPLOAD)."""
        return self.compile([(address, length)])()

    def compile(self, ranges: list[tuple[int, int]]) -> Callable[[], bytes]:
        """A function returning the concatenated bytes of the ranges, values read when called."""
        core = self.core
        parts = [p for a, n in ranges for p in self._parts(a, n)]

        def reader(m: Measurement) -> Callable[[], float | int]:
            """m.raw(m.read(core)), with everything but the value resolved now."""
            read = m.read
            if m.type == "FLOAT32_IEEE":
                return lambda: (v if isfinite(v := read(core)) else 0.0)
            lo, hi = m.raw_limits
            factor, offset = m.factor, m.offset

            def get() -> int:
                v = read(core)
                if not isfinite(v):
                    return 0
                r = round((v - offset) / factor)
                return lo if r < lo else hi if r > hi else r
            return get

        if all(kind != "cut" for kind, *_ in parts):
            fmt = "<" + "".join(f"{stop}x" if kind == "pad" else m.code for kind, m, _, stop in parts)
            st = struct.Struct(fmt)
            getters = tuple(reader(m) for kind, m, _, _ in parts if kind == "whole")
            pack = st.pack
            return lambda: pack(*[g() for g in getters])
        pieces = []
        for kind, m, start, stop in parts:
            if kind == "pad":
                pieces.append((lambda n=stop: bytes(n)))
            else:
                pk, g = struct.Struct("<" + m.code).pack, reader(m)
                pieces.append((lambda pk=pk, g=g, a=start, b=stop: pk(g())[a:b]))
        return lambda: b"".join(p() for p in pieces)


class DaqProcessor:
    """The dynamic DAQ configuration and the event-time sampler (no bus, no clock)."""

    FREED, DAQ_ALLOCATED, ODT_ALLOCATED, ENTRY_ALLOCATED = range(4)

    def __init__(self, reader: MeasurementReader, daq_can_id: int):
        self.reader = reader
        self.daq_can_id = daq_can_id
        self.lists: list[DaqList] = []
        self.alloc_state = self.FREED
        self.entries_used = 0
        self.ptr: tuple[int, int, int] | None = None
        self._by_event: tuple[list[DaqList], ...] = tuple([] for _ in EVENTS)
        #: DTOs sampled (for the goal commands).
        self.samples = 0

    @property
    def running(self) -> bool:
        return any(lst.running for lst in self.lists)

    # -- configuration ---------------------------------------------------------------------
    def free(self) -> None:
        self.stop_all()
        self.lists = []
        self.entries_used = 0
        self.ptr = None
        self.alloc_state = self.FREED

    def alloc_daq(self, count: int) -> None:
        if self.alloc_state != self.FREED or self.lists:
            raise DaqError(P.ERR_SEQUENCE)
        if count > MAX_DAQ:
            raise DaqError(P.ERR_MEMORY_OVERFLOW)
        self.lists = [DaqList() for _ in range(count)]
        self.alloc_state = self.DAQ_ALLOCATED

    def _list(self, number: int) -> DaqList:
        if not 0 <= number < len(self.lists):
            raise DaqError(P.ERR_OUT_OF_RANGE)
        return self.lists[number]

    def alloc_odt(self, daq: int, count: int) -> None:
        if self.alloc_state not in (self.DAQ_ALLOCATED, self.ODT_ALLOCATED):
            raise DaqError(P.ERR_SEQUENCE)
        lst = self._list(daq)
        if lst.odts:
            raise DaqError(P.ERR_SEQUENCE)
        if count > MAX_ODT_PER_DAQ or sum(len(x.odts) for x in self.lists) + count > 0xFC:
            raise DaqError(P.ERR_MEMORY_OVERFLOW)
        lst.odts = [[] for _ in range(count)]
        self.alloc_state = self.ODT_ALLOCATED
        pid = 0
        for x in self.lists:
            x.first_pid = pid
            pid += len(x.odts)

    def alloc_odt_entry(self, daq: int, odt: int, count: int) -> None:
        if self.alloc_state not in (self.ODT_ALLOCATED, self.ENTRY_ALLOCATED):
            raise DaqError(P.ERR_SEQUENCE)
        lst = self._list(daq)
        if not 0 <= odt < len(lst.odts):
            raise DaqError(P.ERR_OUT_OF_RANGE)
        if lst.odts[odt]:
            raise DaqError(P.ERR_SEQUENCE)
        if count > MAX_ENTRIES_PER_ODT or self.entries_used + count > MAX_ENTRIES:
            raise DaqError(P.ERR_MEMORY_OVERFLOW)
        lst.odts[odt] = [Entry() for _ in range(count)]
        self.entries_used += count
        self.alloc_state = self.ENTRY_ALLOCATED

    def set_ptr(self, daq: int, odt: int, entry: int) -> None:
        lst = self._list(daq)
        if lst.running:
            raise DaqError(P.ERR_DAQ_ACTIVE)
        if not 0 <= odt < len(lst.odts) or not 0 <= entry < len(lst.odts[odt]):
            raise DaqError(P.ERR_OUT_OF_RANGE)
        self.ptr = (daq, odt, entry)

    def write(self, bit_offset: int, size: int, address: int) -> None:
        if self.ptr is None:
            raise DaqError(P.ERR_SEQUENCE)
        daq, odt, entry = self.ptr
        if self.lists[daq].running:               # its readers were compiled at start: no change
            raise DaqError(P.ERR_DAQ_ACTIVE)
        if bit_offset != 0xFF or not 1 <= size <= MAX_ODT_ENTRY_SIZE:
            raise DaqError(P.ERR_OUT_OF_RANGE)
        if not self.reader.contains(address, size):
            raise DaqError(P.ERR_ACCESS_DENIED)
        entries = self.lists[daq].odts[odt]
        if entry >= len(entries):
            raise DaqError(P.ERR_OUT_OF_RANGE)
        entries[entry] = Entry(address, size)
        if sum(e.size for e in entries) > MAX_DTO:    # more than a frame holds even with PID_OFF
            entries[entry] = Entry()
            raise DaqError(P.ERR_DAQ_CONFIG)
        self.ptr = (daq, odt, entry + 1)          # auto-increment

    def set_mode(self, mode: int, daq: int, event: int, prescaler: int, priority: int) -> None:
        lst = self._list(daq)
        if lst.running:
            raise DaqError(P.ERR_DAQ_ACTIVE)
        if mode & P.DAQ_MODE_DIRECTION_STIM or mode & ~(P.DAQ_MODE_TIMESTAMP | P.DAQ_MODE_PID_OFF | 0x01):
            raise DaqError(P.ERR_MODE_NOT_VALID)
        if not 0 <= event < len(EVENTS) or prescaler < 1:
            raise DaqError(P.ERR_OUT_OF_RANGE)
        if mode & P.DAQ_MODE_PID_OFF and len(lst.odts) != 1:
            raise DaqError(P.ERR_DAQ_CONFIG)
        lst.mode, lst.event, lst.prescaler, lst.priority = mode, event, prescaler, priority

    def get_mode(self, daq: int) -> DaqList:
        return self._list(daq)

    def _check(self, lst: DaqList) -> None:
        if lst.event is None or not lst.odts:
            raise DaqError(P.ERR_DAQ_CONFIG)
        pid_off = bool(lst.mode & P.DAQ_MODE_PID_OFF)
        ts = TIMESTAMP_SIZE if lst.mode & P.DAQ_MODE_TIMESTAMP else 0
        for k, entries in enumerate(lst.odts):
            room = MAX_DTO - (0 if pid_off else 1) - (ts if k == 0 else 0)
            if sum(e.size for e in entries) > room:
                raise DaqError(P.ERR_DAQ_CONFIG)

    # -- start / stop ----------------------------------------------------------------------
    def start_stop(self, mode: int, daq: int) -> int:
        """START_STOP_DAQ_LIST: 0 stop, 1 start, 2 select. Returns FIRST_PID."""
        lst = self._list(daq)
        if mode == 0:
            self._stop(lst)
        elif mode == 1:
            self._start(lst)
        elif mode == 2:
            self._check(lst)
            lst.selected = True
        else:
            raise DaqError(P.ERR_MODE_NOT_VALID)
        return lst.first_pid

    def synch(self, mode: int) -> None:
        """START_STOP_SYNCH: 0 stop all, 1 start selected (all or none: ERR_DAQ_CONFIG if one
        cannot start), 2 stop selected (never refused: a configuration matters to start only).
        The selected lists are no longer selected after 1 or 2."""
        if mode == 0:
            self.stop_all()
        elif mode in (1, 2):
            chosen = [lst for lst in self.lists if lst.selected]
            if mode == 1:
                for lst in chosen:
                    self._check(lst)
            for lst in chosen:
                (self._start if mode == 1 else self._stop)(lst)
                lst.selected = False
        else:
            raise DaqError(P.ERR_MODE_NOT_VALID)

    def stop_all(self) -> None:
        for lst in self.lists:
            self._stop(lst)
            lst.selected = False

    def _start(self, lst: DaqList) -> None:
        self._check(lst)
        pid_off = bool(lst.mode & P.DAQ_MODE_PID_OFF)
        number = self.lists.index(lst)
        lst.samplers = []
        for k, entries in enumerate(lst.odts):
            header = b"" if pid_off else bytes((lst.first_pid + k,))
            ranges = [(e.address, e.size) for e in entries if e.size]
            lst.samplers.append((header, k == 0 and bool(lst.mode & P.DAQ_MODE_TIMESTAMP),
                                 self.reader.compile(ranges)))
        lst.can_id = self.daq_can_id + number
        lst.countdown = 0
        if not lst.running:
            lst.running = True
            self._by_event[lst.event].append(lst)

    def _stop(self, lst: DaqList) -> None:
        if lst.running:
            lst.running = False
            self._by_event[lst.event].remove(lst)

    # -- the event -------------------------------------------------------------------------
    def event(self, channel: int, ticks: int, out: list) -> None:
        """Sample the lists of event ``channel``; append (CAN ID, DTO) to ``out``."""
        lists = self._by_event[channel]
        if not lists:
            return
        ts = _TS.pack(ticks & 0xFFFF)
        for lst in lists:
            if lst.countdown > 0:
                lst.countdown -= 1
                continue
            lst.countdown = lst.prescaler - 1
            can_id = lst.can_id
            for header, stamped, sample in lst.samplers:
                out.append((can_id, header + ts + sample() if stamped else header + sample()))
                self.samples += 1
