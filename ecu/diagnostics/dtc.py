"""Diagnostic trouble codes: counter-based debouncing and the UDS status byte (ISO 14229-1 D.2).

Pure logic, no bus and no clock. A monitor reports one test result per check (``report(code,
failed)``); the debounce turns results into qualified ones and the status bits follow from
them. One :class:`DtcMemory` holds every DTC the ECU supports.

**Debounce** (AUTOSAR Dem counter-based, "jump" on a change of direction). Per DTC a counter c:

    failed report:  c = max(c, 0) + 1;  c >= confirm_count  ->  qualified failed
    passed report:  c = min(c, 0) - 1;  c <= -heal_count    ->  qualified passed

so a fault is qualified after ``confirm_count`` consecutive bad checks and healed after
``heal_count`` consecutive good ones; between the two the last qualified result stands.

**Status bits** (ISO 14229-1:2020 Annex D.2, one byte per DTC):

===  ======  ==========================================  ============================================
bit  mask    name                                        set / reset here
===  ======  ==========================================  ============================================
0    0x01    testFailed (TF)                             set on a qualified failure, reset on a
                                                         qualified pass or a clear
1    0x02    testFailedThisOperationCycle (TFTOC)        set with TF; reset at the start of an
                                                         operation cycle and by a clear
2    0x04    pendingDTC (PDTC)                           set with TF; reset at the end of an
                                                         operation cycle in which the test completed
                                                         and never failed, and by a clear
3    0x08    confirmedDTC (CDTC)                         set with TF (confirmation threshold: one
                                                         failed operation cycle); reset by a clear
                                                         or by aging (``aging_cycles`` completed
                                                         cycles without a failure)
4    0x10    testNotCompletedSinceLastClear (TNCSLC)     set by a clear; reset by any qualified
                                                         result
5    0x20    testFailedSinceLastClear (TFSLC)            set with TF; reset by a clear (and aging)
6    0x40    testNotCompletedThisOperationCycle (TNCTOC) set at the start of an operation cycle and
                                                         by a clear; reset by any qualified result
7    0x80    warningIndicatorRequested (WIR)             set with TF for a DTC that requests the
                                                         warning lamp; reset by a clear, or after
                                                         ``wir_off_cycles`` consecutive completed
                                                         cycles without a failure
===  ======  ==========================================  ============================================

A DTC never tested since the last clear reads 0x50 (TNCSLC | TNCTOC).

**DTC numbers**: the SAE J2012 / ISO 15031-6 three-byte form (UDS DTCFormatIdentifier 0x00):
two bytes of the five-character code (system letter in the top two bits: P 00, C 01, B 10,
U 11) and a failure-type byte, 0x00 here. ``P2135`` is 0x213500, ``U0107`` 0xC10700.

>>> m = DtcMemory([DtcConfig("P2135", "TPS A/B correlation", confirm_count=2, heal_count=2)])
>>> hex(m.status("P2135"))
'0x50'
>>> m.report("P2135", True); hex(m.status("P2135"))     # one bad check: not yet qualified
'0x50'
>>> m.report("P2135", True); hex(m.status("P2135"))     # TF TFTOC PDTC CDTC TFSLC WIR
'0xaf'
>>> m.report("P2135", False); m.report("P2135", False); hex(m.status("P2135"))   # healed
'0xae'
>>> hex(dtc_number("U0107")), dtc_code(0x213500)
('0xc10700', 'P2135')
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

from dbc.cli import write_file

TF = 0x01
TFTOC = 0x02
PDTC = 0x04
CDTC = 0x08
TNCSLC = 0x10
TFSLC = 0x20
TNCTOC = 0x40
WIR = 0x80

#: The status bits this memory supports (UDS DTCStatusAvailabilityMask): all eight.
AVAILABILITY_MASK = 0xFF
#: UDS DTCFormatIdentifier of the numbers: ISO 15031-6 (SAE J2012) format.
DTC_FORMAT = 0x00
#: A DTC never tested since the last clear.
INITIAL_STATUS = TNCSLC | TNCTOC
#: What a --dtc-file that is not an image of this memory is told.
NOT_AN_IMAGE = "not a DTC memory image (format 1)"
#: The bits a power cycle must keep (ISO 14229-1 D.2; the others restart with every operation cycle).
STORED_BITS = PDTC | CDTC | TNCSLC | TFSLC | WIR
#: The bits whose change the node's file must follow: those; testFailed, which the image
#: keeps too (the most recent result stands until the test runs again), a pass as well as a
#: failure; and testNotCompletedThisOperationCycle, whose reset (the test completed) decides
#: at the next power-up whether the cycle the power cycle ended clears pendingDTC and counts for
#: aging and the lamp (ISO 14229-1 D.2): once per DTC and cycle.
WRITTEN_BITS = STORED_BITS | TF | TNCTOC

_SYSTEMS = "PCBU"


def dtc_number(code: str, failure_type: int = 0) -> int:
    """The three-byte DTC number of an SAE code such as ``P2135`` (ValueError if malformed)."""
    code = code.strip().upper()
    if len(code) != 5 or code[0] not in _SYSTEMS or code[1] not in "0123" \
            or any(c not in "0123456789ABCDEF" for c in code[2:]):
        raise ValueError(f"not an SAE DTC code: {code!r}")
    if not 0 <= failure_type <= 0xFF:
        raise ValueError("failure type must be one byte")
    value = (_SYSTEMS.index(code[0]) << 14) | (int(code[1]) << 12) | int(code[2:], 16)
    return (value << 8) | failure_type


def dtc_code(number: int) -> str:
    """The SAE code of a three-byte DTC number (its failure-type byte dropped)."""
    high = (number >> 8) & 0xFFFF
    return f"{_SYSTEMS[high >> 14]}{(high >> 12) & 0x3}{high & 0xFFF:03X}"


@dataclass(frozen=True)
class DtcConfig:
    """One DTC: its code, what it means, its debounce and whether it requests the warning lamp."""

    code: str
    description: str
    confirm_count: int = 1
    heal_count: int = 1
    warning_indicator: bool = True

    def __post_init__(self):
        dtc_number(self.code)
        if self.confirm_count < 1 or self.heal_count < 1:
            raise ValueError(f"{self.code}: confirm and heal counts must be at least 1")

    @property
    def number(self) -> int:
        return dtc_number(self.code)


def debounce(counter: int, failed: bool, confirm_count: int, heal_count: int) -> int:
    """The debounce counter after one test result (module docstring): +``confirm_count`` is
    qualified failed, -``heal_count`` qualified passed, where it stays. Plain arithmetic:
    :meth:`DtcMemory.report` calls it, and ecu.fast compiles it for the sweeps' checks."""
    if failed:
        c = (counter if counter > 0 else 0) + 1
        return confirm_count if c >= confirm_count else c
    c = (counter if counter < 0 else 0) - 1
    return -heal_count if c <= -heal_count else c


class _Entry:
    __slots__ = ("cfg", "heal", "status", "counter", "aging", "wir_good", "occurrences")

    def __init__(self, cfg: DtcConfig):
        self.cfg = cfg
        self.heal = -cfg.heal_count
        self.status = INITIAL_STATUS
        self.counter = 0          # debounce counter
        self.aging = 0            # completed cycles without failure while confirmed
        self.wir_good = 0         # consecutive completed cycles without failure while WIR
        self.occurrences = 0      # qualified failures since the last clear


class DtcMemory:
    """The ECU's fault memory: debounce, status bits, operation cycles, clear, persistence."""

    def __init__(self, configs: Iterable[DtcConfig], aging_cycles: int = 40, wir_off_cycles: int = 3):
        self._entries: dict[str, _Entry] = {}
        for cfg in configs:
            if cfg.code in self._entries:
                raise ValueError(f"DTC {cfg.code} defined twice")
            self._entries[cfg.code] = _Entry(cfg)
        self._by_number = {e.cfg.number: e for e in self._entries.values()}
        if aging_cycles < 1 or wir_off_cycles < 1:
            raise ValueError("aging_cycles and wir_off_cycles must be at least 1")
        self.aging_cycles = int(aging_cycles)
        self.wir_off_cycles = int(wir_off_cycles)
        #: Incremented on every status change.
        self.revision = 0
        #: Incremented when what the image keeps over a power cycle changed (``WRITTEN_BITS``,
        #: the occurrence count, a new operation cycle): when the node writes its file.
        self.stored_revision = 0
        self._active = (-1, 0)           # (revision, active_count() at it)

    # -- monitor side --------------------------------------------------------------------
    def report(self, code: str, failed: bool) -> None:
        """One test result of the monitor behind ``code`` (KeyError for an unknown code)."""
        e = self._entries[code]
        if not failed and e.counter <= e.heal:
            return                    # healed already: a further pass changes nothing (fast path)
        before = e.status
        cfg = e.cfg
        c = e.counter = debounce(e.counter, failed, cfg.confirm_count, cfg.heal_count)
        if failed:
            if c == cfg.confirm_count:
                if not e.status & TF or e.status & (TNCTOC | TNCSLC):
                    e.occurrences += 1
                s = (e.status | TF | TFTOC | PDTC | CDTC | TFSLC) & ~(TNCSLC | TNCTOC)
                if cfg.warning_indicator:
                    s |= WIR
                e.status = s
                e.aging = 0
                e.wir_good = 0
        elif c == e.heal:
            e.status &= ~(TF | TNCSLC | TNCTOC)
        if e.status != before:
            self.revision += 1
            if (e.status ^ before) & WRITTEN_BITS or failed:
                self.stored_revision += 1

    def failed(self, code: str) -> bool:
        """testFailed: the latest qualified result of the test is a failure."""
        return bool(self._entries[code].status & TF)

    def failed_this_cycle(self, code: str) -> bool:
        """testFailedThisOperationCycle: the fault was qualified in this operation cycle."""
        return bool(self._entries[code].status & TFTOC)

    def debounce(self, code: str) -> int:
        return self._entries[code].counter

    # -- diagnostic side -----------------------------------------------------------------
    def status(self, code: str) -> int:
        return self._entries[code].status

    def reconfigure(self, configs: Iterable[DtcConfig], aging_cycles: int, wir_off_cycles: int) -> None:
        """New debounce counts and aging limits for the same DTCs (a calibration write); status
        bits and counters carry on, a counter beyond a lowered limit is clamped to it."""
        configs = list(configs)
        if {c.code for c in configs} != set(self._entries) or aging_cycles < 1 or wir_off_cycles < 1:
            raise ValueError("reconfigure: the same DTCs and aging/WIR limits >= 1 required")
        for cfg in configs:
            e = self._entries[cfg.code]
            e.cfg = cfg
            e.heal = -cfg.heal_count
            e.counter = max(e.heal, min(cfg.confirm_count, e.counter))
        self._by_number = {e.cfg.number: e for e in self._entries.values()}
        self.aging_cycles = int(aging_cycles)
        self.wir_off_cycles = int(wir_off_cycles)

    def config(self, code: str) -> DtcConfig:
        return self._entries[code].cfg

    @property
    def codes(self) -> tuple[str, ...]:
        return tuple(self._entries)

    def by_status_mask(self, mask: int) -> list[tuple[int, int]]:
        """(DTC number, status) of every DTC whose status has a bit of ``mask`` set, in order."""
        mask &= AVAILABILITY_MASK
        return [(e.cfg.number, e.status) for e in self._entries.values() if e.status & mask]

    def supported(self) -> list[tuple[int, int]]:
        return [(e.cfg.number, e.status) for e in self._entries.values()]

    def active_count(self) -> int:
        """DTCs that are confirmed and currently failed (the status frame's ActiveDtcCount).

        Counted again only after a status change (every change increments :attr:`revision`):
        the ECU asks once per control step."""
        if self._active[0] != self.revision:
            self._active = (self.revision,
                            sum(1 for e in self._entries.values() if e.status & (TF | CDTC) == TF | CDTC))
        return self._active[1]

    def occurrences(self, code: str) -> int:
        return self._entries[code].occurrences

    def clear(self, group: int = 0xFFFFFF) -> bool:
        """ClearDiagnosticInformation: all DTCs (0xFFFFFF) or the one numbered ``group``.

        Returns False when ``group`` names neither (the request is out of range)."""
        if group == 0xFFFFFF:
            targets = list(self._entries.values())
        elif group in self._by_number:
            targets = [self._by_number[group]]
        else:
            return False
        for e in targets:
            e.status = INITIAL_STATUS
            e.counter = e.aging = e.wir_good = e.occurrences = 0
        self.revision += 1
        self.stored_revision += 1
        return True

    def start_operation_cycle(self) -> None:
        """End the current operation cycle and start the next (power-up, ECUReset)."""
        for e in self._entries.values():
            s = e.status
            completed = not s & TNCTOC
            if s & TFTOC:
                e.aging = 0
                e.wir_good = 0
            elif completed:
                s &= ~PDTC                       # completed and passed: no longer pending
                if s & CDTC:
                    e.aging += 1
                    if e.aging >= self.aging_cycles:
                        s &= ~(CDTC | TFSLC)
                        e.aging = 0
                if s & WIR:
                    e.wir_good += 1
                    if e.wir_good >= self.wir_off_cycles:
                        s &= ~WIR
                        e.wir_good = 0
            e.status = (s & ~TFTOC) | TNCTOC
            e.counter = 0
        self.revision += 1
        self.stored_revision += 1

    # -- persistence ---------------------------------------------------------------------
    def to_dict(self) -> dict:
        return {"format": 1, "dtcs": {code: {"status": e.status, "aging": e.aging, "wir_good": e.wir_good,
                                             "occurrences": e.occurrences}
                                      for code, e in self._entries.items()}}

    def load_dict(self, data: dict) -> None:
        """Restore what :meth:`to_dict` wrote (codes this ECU does not know are ignored)."""
        if not isinstance(data, dict) or data.get("format") != 1 or not isinstance(data.get("dtcs"), dict):
            raise ValueError(NOT_AN_IMAGE)
        # every field checked before any is restored (a hand-edited 1e400 or -3 is the file's
        # error, not an OverflowError or a negative counter)
        restored = []
        for code, rec in data["dtcs"].items():
            e = self._entries.get(code)
            if e is None or not isinstance(rec, dict):
                continue
            status = whole_number(rec.get("status", INITIAL_STATUS), f"{code} status", 0xFF)
            counts = [whole_number(rec.get(key, 0), f"{code} {key}") for key in ("aging", "wir_good", "occurrences")]
            restored.append((e, status, counts))
        for e, status, (aging, wir_good, occurrences) in restored:
            e.status, e.aging, e.wir_good, e.occurrences = status, aging, wir_good, occurrences
            e.counter = 0
        self.revision += 1
        self.stored_revision += 1


def whole_number(value: object, name: str, maximum: int | None = None) -> int:
    """A count of a stored image: a JSON whole number within 0..maximum, else ValueError."""
    if type(value) is not int or value < 0 or (maximum is not None and value > maximum):
        bound = f"0..{maximum}" if maximum is not None else ">= 0"
        raise ValueError(f"{name} must be a whole number {bound}, got {value!r}")
    return value


def save(memory_image: dict, path: str | Path) -> None:
    """Write an image atomically (dbc.cli.write_file: a temporary file, then a rename), so a
    crash of the process never leaves half a file. No fsync: it would stall the control loop
    for milliseconds, and an emulator's NVM need not survive a power cut of its host."""
    write_file(path, json.dumps(memory_image, indent=1, sort_keys=True))


def load(path: str | Path) -> dict | None:
    """The image stored at ``path``; None if there is no file, or an empty one (made for it).
    ValueError for an unreadable one."""
    try:
        with open(path, encoding="utf-8") as fh:
            text = fh.read()
        image = json.loads(text) if text.strip() else None
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as exc:      # (json's errors, and UnicodeDecodeError, are ValueErrors)
        raise ValueError(f"cannot read DTC memory {path}: {getattr(exc, 'strerror', None) or exc}") from None
    if image is None and text.strip():         # a JSON null is a file, not an empty memory
        raise ValueError(f"DTC memory {path} unusable ({NOT_AN_IMAGE})")
    return image
