"""Real-time timing report of a capture: measured periods per message ID and the exact bus load.

What can-utils' ``canbusload`` shows for a live bus, from a recorded one (any log python-can
reads: .blf, .asc, candump .log, ...; a malformed line is skipped and counted, a truncated BLF
file told, as for ``etc-bench analyze``: bench.logs.LogFrames), next to what the DBC declares:

* per message ID: the frame count; the measured period, i.e. the median and the 99th percentile
  of the differences between consecutive timestamps of that ID, in ms; the DBC cycle time
  (``GenMsgCycleTime``) and the median's deviation from it in percent; the number of gaps
  (periods longer than ``gap_factor`` = 1.5 cycle times: a lost or late frame shows as one);
* the bus load, from the exact length of every frame on the wire
  (:func:`dbc.busload.frame_bits` of its real identifier and payload, so the stuff bits are the
  ones that frame really had), summed per ID over the capture's duration (last timestamp minus
  first) at the DBC's declared bitrate.

The 99th percentile is the nearest-rank one: the smallest measured period that at least 99 % of
the periods do not exceed (no interpolation between samples). A lockstep run recorded by the
plant has simulated-time stamps, so its report shows the schedule; the same run captured by
``candump`` on vcan0 shows how fast the two processes really exchanged frames.

    etc-bench periods run.log
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import dbc
from dbc.cli import UsageError
from dbc.busload import frame_bits

#: A period longer than this many cycle times counts as a gap.
GAP_FACTOR = 1.5


@dataclass(frozen=True)
class IdTiming:
    """Timing and load of one message ID in a capture."""

    frame_id: int
    extended: bool
    name: str | None               # the DBC's message name, None for an ID the DBC lacks
    count: int
    cycle_ms: float | None         # DBC GenMsgCycleTime, None if the message has none
    median_ms: float | None        # None with fewer than two frames
    p99_ms: float | None
    max_ms: float | None
    gaps: int | None               # periods > gap_factor * cycle; None without a cycle time
    bits: int                      # exact on-wire bits of all its frames
    load_pct: float                # bits / (duration * bitrate), percent

    @property
    def deviation_pct(self) -> float | None:
        """Deviation of the median period from the DBC cycle time, percent."""
        if self.median_ms is None or not self.cycle_ms:
            return None
        return (self.median_ms - self.cycle_ms) / self.cycle_ms * 100.0


@dataclass(frozen=True)
class PeriodsReport:
    """The timing report of one capture (see the module docstring)."""

    path: Path
    frames: int                    # data and remote frames
    error_frames: int              # not part of any row nor of the load
    duration_s: float              # last timestamp minus first, over all frames
    bitrate: int                   # bit/s the load is computed against
    gap_factor: float
    rows: tuple[IdTiming, ...]     # ordered by identifier
    unreadable: int = 0            # malformed lines (or a corrupt object) skipped
    lost: int = 0                  # frames a truncated BLF file lacks (its header's count)
    unended: bool = False          # an .asc log without its End TriggerBlock, a BLF file whose header
                                   # lists no object: cut, how much unknown

    @property
    def load_pct(self) -> float:
        """Total bus load of the capture, percent."""
        return sum(r.load_pct for r in self.rows)

    def row(self, key: int | str) -> IdTiming:
        """The row of a frame ID or a message name (KeyError if the capture has none)."""
        for r in self.rows:
            if r.frame_id == key or (r.name is not None and r.name == key):
                return r
        raise KeyError(key)


def _read(path: Path):
    """The capture's frames and its reader (bench.logs.LogFrames: malformed lines skipped and
    counted, a truncated BLF file told)."""
    from bench.logs import LogFrames

    if not path.exists():
        raise UsageError(f"log file not found: {path}")
    if path.is_dir():
        raise UsageError(f"cannot read log {path}: it is a directory")
    source = LogFrames(path)
    messages = list(source)
    if source.unreadable and not messages:
        raise source.nothing_read()
    return messages, source


def analyze_periods(path: str | Path, db=None, *, bitrate: int | None = None,
                    gap_factor: float = GAP_FACTOR) -> PeriodsReport:
    """Measure the periods and the exact bus load of every message ID in a capture.

    ``db`` is the bus database (default: the packaged ``etc.dbc``); ``bitrate`` overrides the
    DBC's declared one. Raises :class:`dbc.cli.UsageError` (one line) for a missing or
    unreadable file, a capture without frames, or a CAN FD frame (classic CAN only).
    """
    path = Path(path)
    if gap_factor <= 1.0:
        raise ValueError("gap_factor must be greater than 1")
    db = db if db is not None else dbc.load()
    rate = bitrate or dbc.bitrate(db)
    if not rate or rate <= 0:
        raise UsageError("no bitrate: the DBC declares none and none was given")
    messages, source = _read(path)

    stamps: dict[tuple[int, bool], list[float]] = {}
    bits: dict[tuple[int, bool], int] = {}
    first = last = None
    errors = 0
    for msg in messages:
        if msg.is_error_frame:
            errors += 1
            continue
        if msg.is_fd or len(msg.data) > 8:
            raise UsageError(f"{path}: CAN FD frame with ID 0x{msg.arbitration_id:03X}: "
                             "the timing report covers classic CAN only")
        key = (msg.arbitration_id, bool(msg.is_extended_id))
        # a remote frame carries no data field: counted as a frame of length 0
        payload = b"" if msg.is_remote_frame else bytes(msg.data)
        bits[key] = bits.get(key, 0) + frame_bits(msg.arbitration_id, payload, msg.is_extended_id)
        stamps.setdefault(key, []).append(msg.timestamp)
        first = msg.timestamp if first is None else min(first, msg.timestamp)
        last = msg.timestamp if last is None else max(last, msg.timestamp)
    if not stamps:
        raise UsageError(f"{path}: no CAN frames in this log")
    duration = last - first

    rows = []
    for key in sorted(stamps):
        frame_id, extended = key
        try:
            message = db.get_message_by_frame_id(frame_id)
        except KeyError:
            message = None
        if message is not None and bool(message.is_extended_frame) != extended:
            message = None
        cycle_ms = float(message.cycle_time) if message is not None and message.cycle_time else None
        periods_ms = np.diff(np.asarray(stamps[key], dtype=float)) * 1e3
        if len(periods_ms):
            median = float(np.median(periods_ms))
            p99 = float(np.percentile(periods_ms, 99, method="inverted_cdf"))
            longest = float(periods_ms.max())
            gaps = int(np.count_nonzero(periods_ms > gap_factor * cycle_ms)) if cycle_ms else None
        else:
            median = p99 = longest = None
            gaps = 0 if cycle_ms else None
        load = bits[key] / (duration * rate) * 100.0 if duration > 0 else math.nan
        rows.append(IdTiming(frame_id, extended, message.name if message is not None else None,
                             len(stamps[key]), cycle_ms, median, p99, longest, gaps, bits[key], load))
    return PeriodsReport(path, sum(len(s) for s in stamps.values()), errors, duration, int(rate),
                         gap_factor, tuple(rows), source.unreadable, source.lost, source.unended)


def _ms(value: float | None, width: int) -> str:
    return f"{value:>{width}.3f}" if value is not None else f"{'-':>{width}}"


def format_periods(report: PeriodsReport) -> str:
    """The report as a table, one row per message ID, and the total load."""
    r = report
    lines = [f"{r.path}: {r.frames} frames in {r.duration_s:.3f} s at {r.bitrate / 1000:g} kbit/s"
             + (f", {r.error_frames} error frames (not counted)" if r.error_frames else ""),
             f"{'ID':>10} {'message':<16} {'count':>6} {'cycle ms':>8} {'median ms':>9} {'p99 ms':>8} "
             f"{'max ms':>8} {'dev %':>7} {'gaps':>5} {'bits':>8} {'load %':>7}"]
    for row in r.rows:
        ident = f"0x{row.frame_id:08X}" if row.extended else f"0x{row.frame_id:03X}"
        cycle = _ms(row.cycle_ms, 8)
        dev = row.deviation_pct
        dev = None if dev is None else round(dev, 1) + 0.0     # no "-0.0"
        lines.append(f"{ident:>10} {row.name or '(not in DBC)':<16} {row.count:>6} {cycle} "
                     f"{_ms(row.median_ms, 9)} {_ms(row.p99_ms, 8)} {_ms(row.max_ms, 8)} "
                     f"{(f'{dev:+.1f}' if dev is not None else '-'):>7} "
                     f"{(str(row.gaps) if row.gaps is not None else '-'):>5} {row.bits:>8} "
                     f"{row.load_pct:>7.2f}")
    lines.append(f"{'total':>10} {'':<16} {r.frames:>6} {'':>8} {'':>9} {'':>8} {'':>8} {'':>7} "
                 f"{sum(g.gaps or 0 for g in r.rows):>5} {sum(g.bits for g in r.rows):>8} {r.load_pct:>7.2f}")
    lines.append(f"gaps: periods > {r.gap_factor:g} x the DBC cycle; load: exact frame lengths "
                 "(stuff bits counted), interframe space included, over the capture's duration")
    if r.unreadable:
        lines.append(f"unreadable: {r.unreadable} line(s) or object(s) skipped")
    if r.lost:
        lines.append(f"truncated: {r.lost} frames its header lists are missing (not in the report)")
    if r.unended:
        from bench.logs import unended_why

        lines.append(f"cut: {unended_why(r.path)}: frames after the cut are not in the report")
    return "\n".join(lines)

