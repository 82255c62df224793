"""Read a recorded bus log (.blf, .asc, candump .log, ...) back into per-step signals.

Scoring uses the log alone. Each control step k appears on the bus as (dbc/etc.dbc, plant/node,
ecu/node):

    ETC_PLANT_TRUTH(k)  [ETC_PEDAL, ETC_SUPPLY]  ETC_TPS(k)  ETC_ECU_STATUS(k)  ETC_MOTOR_CMD(k)

TRUTH and TPS carry k mod 16 as their alive counter and the ECU's STATUS and CMD carry the
counter of the TPS frame they answer (STATUS as its alive counter, CMD as CMD_Step: the codec's
``step_signal``; "counter" below means that), so a STATUS frame is paired with the latest TRUTH frame of
the same counter, however late it came (a realtime run on a loaded machine can answer after the
next ticks' frames), if that is less than 16 steps old; but when the log has lost the TRUTH
frames of the steps just ahead and one of them has the answer's counter, the answer is that
step's and is dropped (it has no truth), not paired with an older TRUTH frame; so is an answer
with the counter of a TPS frame of a lost tick since the last placed TRUTH frame, and a second
answer to a step (the first one is the step's). Time is k times the TRUTH cycle time (``GenMsgCycleTime``, 1 ms), never the
timestamps themselves: in a lockstep run recorded by an outside tool (candump, can.logger) the
wall-clock timestamps run faster or slower than 1 ms per tick, and the same run must score the
same from any recording.

Placing the steps (:func:`place_steps`): the 4-bit TRUTH counter gives the step modulo 16 and
the timestamps tell how many whole wraps of 16 a gap lost.

1. The log's own tick interval tau is the mean interval between consecutive TRUTH frames
   over the 101 frames around each gap, the gap itself left out (local: a lockstep run
   recorded on the wall clock changes speed; a mean: a realtime run's bursts and stalls
   average out).
2. Between two consecutive TRUTH frames with counters c0, c1, d_c = (c1 - c0) mod 16, and the
   clock's estimate of the steps elapsed is g = 1 + (s1 - s_last) / tau, s_last the timestamp of
   the last frame of the previous tick: its ETC_TPS frame (counter c0) and the ECU's answer to it
   (the STATUS frame with counter c0 after that TPS frame, or its CMD frame if the STATUS is
   lost), so a lockstep ECU that is slow to answer one tick, or to answer the first, is no gap;
   without those frames, the TRUTH frame's own. Only that tick's frames count: after TRUTH frame
   c0 they end at the first TPS, STATUS or CMD frame with another counter (a late answer to an
   older tick, or what is left of a tick whose TRUTH frame is lost: evidence of a gap, never an
   excuse), at a second TPS frame, at an answer before the TPS frame and after the answer. The
   TPS frames of lost ticks between the two TRUTH frames (counters other than c0) bound the
   steps from below: from c0 through their counters in log order to c1, every change of counter
   at least one step. The step advances by d = d_c + 16 m, m >= 0 the whole number nearest
   (g - d_c) / 16 and at least that bound's (m >= 1 when d_c = 0). d_c = 0 with g < 8, or with
   the same values as the frame before, and no TPS frame of a lost tick between, is a repeated
   frame (the plant's start-up handshake repeats tick 0): skipped.
3. The ETC_PEDAL frames' own alive counter checks every gap: the number of pedal periods
   between the last pedal frame before the gap and the first after it is known modulo 16 (160
   steps at a 10 ms pedal period, 32 at 2 ms; the period is measured from the placed pedal
   frames; a pedal frame followed by a TPS frame of a lost tick has no known step and is left
   out): m must agree with it. A catch-up is not a loss: a realtime plant that stalled sends
   the ticks it owes in a burst (plant.node), so when the TRUTH frames after a long gap (up to
   8) come at under half the tick interval, or the gap is the log's last, it was a delay: m is
   the smallest value the pedal counter allows (0 if no pedal frame can tell: none within 32
   consecutive TRUTH frames after the gap). Otherwise m is the allowed value nearest the
   clock's estimate.
4. Every step between is missing: ``RunLog.missing_steps`` counts them, ``RunLog.gaps`` lists
   (step, length) per gap. A placed step whose own ETC_TPS frame is not in the log (its TRUTH
   frame and the ECU's answer may be) is a missing TPS frame: ``RunLog.missing_tps`` counts
   them, ``RunLog.tps_gaps`` lists (step, length) per run of them; such a step is scored, its
   raw sensor angle unknown (NaN).
5. A frame stamped more than half the local tick interval before the TRUTH frame of its tick
   is out of order (a replayed or duplicated block): a TRUTH frame before the last placed one, a
   TPS or pedal frame before the current step's TRUTH frame, an answer before the latest TRUTH
   frame with its counter (an answer can be late, never early). It is skipped and counted
   (``RunLog.bad_frames["out_of_order"]``), never placed as a new step nor taken as an answer.

Limits of the rule, stated: the timestamps only decide whole wraps, so an error of up to 8 ticks
in the clock's estimate is harmless, and the pedal counter overrules the clock within its range
(160 steps at 10 ms, 32 at 2 ms). A lost burst whose kept frames before it end at a tick's TPS
frame and whose kept frames after it begin with an answer carrying that tick's counter (1 in 16
of the bursts cut at those two places) looks like that tick answered late: the clock sees no
gap, and when d_c = 1 the burst reads as no loss. A lost TPS frame and an answer to it later
than 8 tick intervals in a wall-clock recording of a lockstep run reads as lost wraps. Without a pedal frame to tell (a log without ETC_PEDAL, or a
gap just before the log's end), a wall-clock recording of a lockstep run that paused for more
than 8 of its own tick intervals between an answer and the next tick, without losing a frame,
reads as lost wraps: warned and counted, never silent. Lockstep logs from the bench's own
recorder carry simulated time (k x 1 ms), on which the rule is exact.

The driver's demand (:func:`demand_deg`, :func:`demand_on_steps`): each ETC_PEDAL frame's APP1
voltage through dbc.transfer's pedal transfer function, times the bench convention
``dbc.transfer.PEDAL_FULL_DEG`` (the ECU's default pedal map), clamped to the target limits of
the ECU's default calibration (``DEMAND_MIN_DEG``..``DEMAND_MAX_DEG`` = 2..88 deg,
[sensing] target_min_deg / target_max_deg; a test holds them equal). Each sample is placed at
the step it was sent in: that of the ETC_TPS frame that follows it in the same tick (a TPS frame
after a lost TRUTH frame: the step the counters of the TPS frames since the last placed TRUTH
frame reach, so a lost TRUTH frame does not move it), else that of the TRUTH frame it followed. The
samples are linearly interpolated onto the steps; the pedal period comes from the frames, not
from a constant. Before the first sample the demand is NaN, after the last it holds for one pedal
period. A lost pedal frame is not interpolated over: where two consecutive samples are more than
1.5 pedal periods apart (the period: the median spacing of the samples), the demand at the steps
between them is unknown (NaN), and so is every step more than one period after the last sample;
:func:`pedal_gaps` counts the lost frames (``RunLog.missing_pedal``, ``RunLog.pedal_gaps``), and
the demand_* scores leave those steps out (bench.metrics.tracking scores finite samples only).

Frames that fail the E2E check are counted and skipped, and so are a text log's malformed lines
(reading goes on after them); a BLF file shorter than its header states is truncated: the frames
it lacks are counted (``bad_frames["truncated"]``) and the steps they held estimated
(``RunLog.cut_steps``; :class:`LogFrames`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import can
import numpy as np

import dbc
from dbc import mdf
from dbc.cli import UsageError, reason
from dbc.codec import Codec, FrameError
from dbc.transfer import PEDAL_FULL_DEG, app_positions, tps_angles_deg

#: Target limits of the ECU's default calibration ([sensing] target_min_deg, target_max_deg):
#: the demand is clamped to them, as the ECU's own target is.
DEMAND_MIN_DEG = 2.0
DEMAND_MAX_DEG = 88.0

#: TRUTH intervals around a gap from which the log's own tick interval is taken.
TICK_WINDOW = 101


class _Lines:
    """A text log's lines served one by one to a python-can reader. python-can's text readers
    cannot go on after a line they fail on (the generator ends with the exception), but the line
    is consumed: a fresh reader on the same lines goes on from the next one, given again first
    the lines before the log's first frame (a header: .asc's base and trigger lines)."""

    def __init__(self, file):
        self._file = file
        self._again: list[str] = []       # lines to serve again before the file's next
        self._head: list[str] = []        # the lines before the first frame (so far)
        self._recording = True
        self.broken = False               # the file itself failed (undecodable text)
        self.last = ""                    # the last line that is not blank

    def __iter__(self):
        return self

    def __next__(self) -> str:
        if self._again:
            return self._again.pop(0)
        try:
            line = next(self._file)
        except StopIteration:
            raise
        except Exception:
            self.broken = True
            raise
        if self._recording:
            self._head.append(line)
        if line.strip():
            self.last = line
        return line

    def first_frame(self) -> None:
        """The reader has made its first frame, of the last line served: the header is complete."""
        if self._recording:
            self._head.pop()
            self._recording = False

    def restart(self) -> None:
        """After the line last served failed: serve the header again (without that line)."""
        if self._recording and self._head:
            self._head.pop()
        self._again = list(self._head)

    def close(self) -> None:
        self._file.close()


class LogFrames:
    """The frames of a log file, as python-can reads them, for every reader of logs here
    (:func:`read_log`, bench.periods). A malformed line of a text log (.asc, candump .log) is
    skipped and counted (``unreadable``) and reading goes on after it (:class:`_Lines`). A binary
    log that breaks off (a corrupt object) counts one unreadable and ends there. A BLF file
    shorter than its header states is truncated (``truncated``); for a BLF file that is
    truncated or broke off, ``lost`` is the number of objects its header lists that were not read
    (the frames after the cut). An .asc log whose last line is not ``End TriggerBlock`` (which
    its writer, python-can's or CANoe's, puts there as it closes the file) was cut too
    (``unended``), how much is unknown; so was a BLF file whose header lists no object while
    frames were read: python-can's writer (and so the nodes') puts the count and the size into
    the header only as it closes the file, so a writer killed or stopped by a full disk leaves
    the header it began with. A candump .log cut at a line end cannot tell. UsageError for a
    file python-can cannot open."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.frames = 0
        self.unreadable = 0
        self.truncated = False
        self.lost = 0
        self.unended = False                # an .asc log without its End TriggerBlock, a BLF
                                            # file whose header its writer never completed
        self.error: str | None = None       # the first reason a frame could not be read
        if self.path.is_dir():              # (python-can: 'No read support for unknown log format ""')
            raise UsageError(f"cannot read log {self.path}: it is a directory")
        if self.path.is_file() and self.path.stat().st_size == 0:   # (BLF: 'unpack requires a buffer ...')
            raise UsageError(f"cannot read log {self.path}: the file is empty")
        mdf.need(self.path)
        try:
            with mdf.half_built_freed():
                self._reader = can.LogReader(self.path)
        except OSError as exc:
            raise UsageError(f"cannot read log {self.path}: {reason(exc)}") from None
        except Exception as exc:   # python-can raises ValueError, struct errors, ... on a file not of its format
            raise UsageError(f"cannot read log {self.path}: not a {self.path.suffix} log python-can can read "
                             f"({reason(exc)})") from None

    def nothing_read(self) -> UsageError:
        """The error for a log of which not one frame could be read (every line or object
        unreadable), with the first reason."""
        return UsageError(f"cannot read log {self.path}: no frame in it could be read (the first: {self.error})")

    def __iter__(self):
        reader = self._reader
        lines = None
        if isinstance(reader, can.io.generic.TextIOMessageReader):
            lines = reader.file = _Lines(reader.file)
        first = lines is not None
        try:
            while True:
                try:
                    for msg in reader:
                        if first:
                            lines.first_frame()
                            first = False
                        self.frames += 1
                        yield msg
                    break
                except Exception as exc:
                    self.unreadable += 1
                    self.error = self.error or reason(exc)
                    if lines is None or lines.broken:
                        break
                    lines.restart()
                    reader = type(reader)(lines)
        finally:
            if lines is not None:
                lines.close()
        self._check_size(reader)
        if isinstance(reader, can.ASCReader) and not lines.broken:
            self.unended = not lines.last.strip().lower().startswith("end triggerblock")

    def _check_size(self, reader) -> None:
        if not isinstance(reader, can.BLFReader):
            return
        listed, size = reader.object_count, reader.file_size
        self.truncated = bool(size) and self.path.stat().st_size < size
        self.unended = not listed and self.frames > 0      # the header the writer began with
        if (self.truncated or self.unreadable) and listed > self.frames:
            self.lost = listed - self.frames


def unended_why(path: str | Path) -> str:
    """What says that a log's writer never closed it (:attr:`LogFrames.unended`), for a warning."""
    if Path(path).suffix.lower() == ".blf":
        return "its header lists no object (its writer never closed it)"
    return "no 'End TriggerBlock' at its end (its writer never closed it)"


def demand_deg(app1_V) -> np.ndarray:
    """The driver's demand (deg) from APP1 voltages: pedal position (dbc.transfer.app_positions)
    times PEDAL_FULL_DEG, clamped to DEMAND_MIN_DEG..DEMAND_MAX_DEG."""
    v = np.asarray(app1_V, dtype=float)
    pos = app_positions(v, 0.0)[0]
    return np.clip(pos * PEDAL_FULL_DEG, DEMAND_MIN_DEG, DEMAND_MAX_DEG)


def pedal_period(sample_steps) -> float:
    """The pedal period in steps: the median spacing of the distinct steps pedal samples were sent
    in (NaN with fewer than two)."""
    ks = np.unique(np.asarray(sample_steps, dtype=float))
    return float(np.median(np.diff(ks))) if len(ks) > 1 else float("nan")


def pedal_gaps(sample_steps, last_step: float | None = None) -> list[tuple[int, int, int]]:
    """(first step, steps, pedal frames lost) per gap of the pedal samples: two consecutive
    samples more than 1.5 periods apart (:func:`pedal_period`), the steps strictly between them
    without a demand, and after the last sample, when the log's ``last_step`` is more than one
    period later, the steps from one period after it (:func:`demand_on_steps`)."""
    ks = np.unique(np.asarray(sample_steps, dtype=float))
    period = pedal_period(ks)
    if not period > 0:
        return []
    out = []
    for a, b in zip(ks[:-1], ks[1:]):
        if b - a > 1.5 * period:
            out.append((int(a) + 1, int(b - a) - 1, int(round((b - a) / period)) - 1))
    if last_step is not None and last_step - ks[-1] > period:
        first = int(np.floor(ks[-1] + period)) + 1
        out.append((first, int(last_step) - first + 1, int((last_step - ks[-1]) // period)))
    return out


def demand_on_steps(sample_steps, app1_V, steps) -> np.ndarray:
    """The demand at each of ``steps`` (step indices): the pedal samples sent at
    ``sample_steps`` linearly interpolated, NaN before the first sample, inside a gap of lost
    pedal frames (consecutive samples more than 1.5 pedal periods apart: never interpolated
    over) and more than one period after the last sample, held for up to one period after it."""
    steps = np.asarray(steps, dtype=float)
    ks = np.asarray(sample_steps, dtype=float)
    if len(ks) == 0:
        return np.full(len(steps), np.nan)
    order = np.argsort(ks, kind="stable")
    ks = ks[order]
    d = np.interp(steps, ks, demand_deg(np.asarray(app1_V, dtype=float)[order]))
    d[steps < ks[0]] = np.nan
    for first, n, _ in pedal_gaps(ks, steps.max() if len(steps) else None):   # the one gap rule
        d[(steps >= first) & (steps < first + n)] = np.nan
    return d


@dataclass
class RunLog:
    """Per-step signals of one run (one row per control step: its STATUS paired with its TRUTH)."""

    t: np.ndarray             # s, step index times the TRUTH cycle
    true_deg: np.ndarray      # true valve angle
    target_deg: np.ndarray    # the ECU's target
    est_deg: np.ndarray       # the angle the ECU's controller used
    raw_deg: np.ndarray       # raw sensor angle (mean of the two TPS tracks, nominal characteristic)
    k1: np.ndarray
    k2: np.ndarray
    state: np.ndarray
    duty_pct: np.ndarray
    frames: int = 0
    bad_frames: dict = field(default_factory=dict)
    demand_deg: np.ndarray | None = None   # the driver's demand (ETC_PEDAL), None without pedal frames
    steps_expected: int = 0   # steps from the first to the last TRUTH frame (0: not from a log)
    missing_steps: int = 0    # of those, steps without a scored row (TRUTH or STATUS lost)
    gaps: list = field(default_factory=list)   # (first missing step, length) per gap of TRUTH frames
    cut_steps: int = 0        # a truncated file's steps after the cut, estimated: the frames its
                              # header lists and it lacks, at the frames per step of what was read
    tps_gaps: list = field(default_factory=list)   # (first step, length) per run of placed steps
                              # (their TRUTH frame in the log) without their own ETC_TPS frame
    etc_frames: int = 0       # frames with the IDs of the messages read here (TRUTH, TPS, PEDAL,
                              # STATUS, CMD), decoded or rejected
    unknown_ids: dict = field(default_factory=dict)   # arbitration ID -> frames, for the IDs no
                              # message of the DBC has (another DBC's, UDS, XCP)
    pedal_gaps: list = field(default_factory=list)   # (first step, steps, frames lost) per gap of
                              # the ETC_PEDAL samples (pedal_gaps): the demand there is unknown (NaN)

    @property
    def missing_tps(self) -> int:
        """Placed steps (their TRUTH frame in the log) whose ETC_TPS frame is not in it."""
        return int(sum(n for _, n in self.tps_gaps))

    @property
    def missing_pedal(self) -> int:
        """ETC_PEDAL frames missing between the first and the last step (pedal_gaps)."""
        return int(sum(n for _, _, n in self.pedal_gaps))

    @property
    def demand_unknown_steps(self) -> int:
        """Scored steps at or after the first pedal sample whose demand is unknown (NaN: inside a
        gap of lost pedal frames); 0 without pedal frames."""
        d = self.demand_deg
        if d is None or not np.isfinite(d).any():
            return 0
        first = int(np.argmax(np.isfinite(d)))
        return int(np.count_nonzero(~np.isfinite(d[first:])))

    @property
    def error_deg(self) -> np.ndarray:
        """Tracking error: true angle minus target."""
        return self.true_deg - self.target_deg

    def __len__(self) -> int:
        return len(self.t)


@dataclass(frozen=True)
class Placement:
    """Step index of each TRUTH frame (-1: a repeated or out-of-order frame, skipped), the gaps,
    and the earliest timestamp a frame after each placed TRUTH frame may have (half a tick
    interval before it: an earlier one is out of order)."""

    steps: np.ndarray
    gaps: list
    repeated: int
    out_of_order: int = 0
    floor: np.ndarray | None = None

    @property
    def missing(self) -> int:
        return int(sum(n for _, n in self.gaps))


def place_steps(counters, stamps, after_stamps=None, same_as_previous=None, pedal=None,
                least=None) -> Placement:
    """Step indices of a log's TRUTH frames from their alive counters and timestamps (the rule
    of the module docstring). ``after_stamps[i]``: the timestamp of the last frame of the tick of
    TRUTH frame i - 1 before TRUTH frame i (its TPS frame and the ECU's answer, read_log; default:
    none, the clock runs from TRUTH frame i - 1); ``same_as_previous[i]``: frame i carries the
    same values as the last placed TRUTH frame (a repeat, e.g. the handshake); ``pedal``: (index
    of the TRUTH frame it followed, -1 if its tick is unknown, alive counter[, timestamp]) of each
    ETC_PEDAL frame, in log order, for the cross-check of step 3 (one out of order left out); ``least[i]``: the fewest steps from TRUTH
    frame i - 1 to frame i that the TPS frames between them show (step 2; default: the counters'
    own difference)."""
    c = np.asarray(counters, dtype=int)
    s = np.asarray(stamps, dtype=float)
    n = len(c)
    steps = np.full(n, -1, dtype=np.int64)
    floor = np.full(n, np.nan)
    gaps: list[tuple[int, int]] = []
    if n == 0:
        return Placement(steps, gaps, 0, 0, floor)
    iv = np.diff(s)
    pos = iv[iv > 0]
    tau_global = float(np.mean(pos)) if len(pos) else 1.0
    csum = np.concatenate(([0.0], np.cumsum(np.where(iv > 0, iv, 0.0))))
    cnt = np.concatenate(([0], np.cumsum(iv > 0)))
    ped = list(pedal or [])
    ped_ti = np.array([p[0] for p in ped], dtype=np.int64)
    ped_c = [p[1] for p in ped]
    ped_s = [p[2] if len(p) > 2 else np.inf for p in ped]
    period = None                             # pedal period in steps, from placed pedal frames
    last_ped = None                           # (step, counter) of the last placed pedal frame
    next_ped = 0                              # index into ped of the next pedal frame to place
    repeated = out_of_order = 0
    steps[0] = k = 0
    floor[0] = s[0] - 0.5 * tau_global
    last = 0                                  # index of the last placed frame
    prev_ok = True                            # frame i - 1 placed or repeated, not out of order

    def place_pedals(upto: int) -> None:
        nonlocal next_ped, period, last_ped
        while next_ped < len(ped) and ped_ti[next_ped] <= upto:
            ti = ped_ti[next_ped]
            if ti >= 0 and steps[ti] >= 0 and ped_s[next_ped] >= floor[ti]:
                ks, pc = int(steps[ti]), ped_c[next_ped]
                if last_ped is not None and ((pc - last_ped[1]) & 0xF) == 1 and ks > last_ped[0]:
                    period = ks - last_ped[0]
                last_ped = (ks, pc)
            next_ped += 1

    place_pedals(0)
    for i in range(1, n):
        dc = int(c[i] - c[last]) & 0xF
        # the tick interval: mean of the positive intervals around, this gap excluded
        lo, hi = max(0, i - 1 - TICK_WINDOW // 2), min(n - 1, i + TICK_WINDOW // 2)
        total, count = csum[hi] - csum[lo], cnt[hi] - cnt[lo]
        if iv[i - 1] > 0:
            total, count = total - iv[i - 1], count - 1
        tau = total / count if count > 0 else tau_global
        if s[i] < s[last] - 0.5 * tau:        # out of order (a replayed block): never a new step
            out_of_order += 1
            prev_ok = False
            continue
        # steps elapsed by the clock: 1 + the time since the last frame of the previous tick (its
        # answer), in tick intervals; without those frames, the time since the previous TRUTH frame
        # (after an out-of-order frame, the frames before frame i are not the last placed tick's)
        if after_stamps is None or not prev_ok:
            g = (s[i] - s[last]) / tau if tau > 0 else float(dc)
        else:
            g = 1.0 + (s[i] - max(s[last], after_stamps[i])) / tau if tau > 0 else float(dc)
        # the wraps the TPS frames of lost ticks show at least (least is dc + 16 m_least)
        m_least = max(0, (int(least[i]) - dc) // 16) if least is not None and prev_ok else 0
        prev_ok = True
        if dc == 0 and not m_least and (g < 8 or (same_as_previous is not None and same_as_previous[i])):
            repeated += 1
            continue
        m = max(m_least, int(round((g - dc) / 16.0)))
        if dc == 0:
            m = max(1, m)
        if dc != 1 or m:
            allowed = _pedal_check(c, i, k + dc, m, dc == 0, ped_ti, ped_c, next_ped, last_ped, period)
            if allowed is not None:
                allowed = [mm for mm in allowed if mm >= m_least]
            # a delay, not a loss: a catch-up burst (the frames after the gap come at under half
            # the tick interval) or the log's last gap
            after = min(8, n - 1 - i)
            delay = bool(m and dc and (after == 0 or s[i + after] - s[i] < 0.5 * after * tau))
            if allowed is None:               # no pedal frame to tell
                m = m_least if delay else m
            elif allowed:
                m = min(allowed) if delay else min(allowed, key=lambda mm: abs(mm - m))
        d = dc + 16 * m
        if d > 1:
            gaps.append((k + 1, d - 1))
        k += d
        steps[i] = k
        floor[i] = s[i] - 0.5 * tau
        last = i
        place_pedals(i)
    return Placement(steps, gaps, repeated, out_of_order, floor)


def _pedal_check(c, i, k_no_wrap, m_clock, need_wrap, ped_ti, ped_c, next_ped, last_ped, period):
    """The numbers of lost wraps at TRUTH frame i (up to the clock's ``m_clock`` + 11) that the
    ETC_PEDAL counter allows; None when the pedal frames cannot tell (module docstring, step 3)."""
    if last_ped is None or not period or next_ped >= len(ped_ti):
        return None
    j = next_ped                             # the first pedal frame at or after TRUTH frame i
    while j < len(ped_ti) and ped_ti[j] < i:  # (one in the gap, its tick unknown, cannot tell)
        j += 1
    if j >= len(ped_ti) or ped_ti[j] - i > 32:
        return None
    ti = int(ped_ti[j])
    for q in range(i + 1, ti + 1):           # consecutive TRUTH frames up to it
        if (int(c[q]) - int(c[q - 1])) & 0xF != 1:
            return None
    n_pedal = (ped_c[j] - last_ped[1]) & 0xF
    span = 16 * period
    return [mm for mm in range((1 if need_wrap else 0), m_clock + 12)
            if (k_no_wrap + 16 * mm + (ti - i) - last_ped[0] - n_pedal * period) % span == 0]


def _answered_step(step: int, next_step: int | None, counter: int, known: int | None) -> int | None:
    """The step an answer (STATUS, CMD) with ``counter``
    belongs to, ``step`` being the latest placed TRUTH frame's and ``next_step`` the next one's:
    ``known``, the latest TRUTH frame with that counter, if it is less than 16 steps old (an
    answer can come late), unless a step between ``step`` and ``next_step`` with that counter
    (its own TRUTH frame lost) is nearer; None when neither."""
    late = step - known if known is not None and 0 <= step - known < 16 else None
    if next_step is not None and next_step - step > 1 and late != 0:
        first, last = step + 1, next_step - 1
        ahead = (counter - first) & 0xF
        if ahead <= last - first and (late is None or ahead + 1 < late):
            return first + ahead                  # a step whose TRUTH frame is missing, nearer
    return known if late is not None else None


def read_log(path: str | Path, codec: Codec | None = None) -> RunLog:
    """Decode a log file into a :class:`RunLog` (UsageError for a missing or unreadable file)."""
    path = Path(path)
    if not path.exists():
        raise UsageError(f"log file not found: {path}")
    codec = codec or Codec(dbc.load())
    truth_id = codec.spec(dbc.TRUTH).frame_id
    tps_id = codec.spec(dbc.TPS).frame_id
    status_id = codec.spec(dbc.STATUS).frame_id
    cmd_id = codec.spec(dbc.MOTOR_CMD).frame_id
    pedal_id = codec.spec(dbc.PEDAL).frame_id
    dt = codec.spec(dbc.TRUTH).cycle_time_s or 1e-3
    wanted = {truth_id, tps_id, status_id, cmd_id, pedal_id}
    known_ids = {m.frame_id for m in codec.db.messages}

    # pass 1: decode; every frame refers to the TRUTH frame it followed or answers
    events: list[tuple] = []            # (kind, truth index, values)
    truth_c: list[int] = []
    truth_s: list[float] = []
    truth_after: list[float] = []       # the last frame of the previous TRUTH frame's tick before it
    truth_least: list[int] = []         # the fewest steps since the previous TRUTH frame (its TPS frames)
    truth_same: list[bool] = []         # same values as the TRUTH frame before (a repeat)
    truth_pedal: list[list] = []        # [TRUTH frame it followed or -1, counter, time] per ETC_PEDAL frame
    last_truth = None
    # the tick of the latest TRUTH frame: its counter, the timestamp of its last frame so far (up to
    # the ECU's answer: its STATUS frame, or CMD if that is lost), whether the frames since are all
    # of its tick (no TPS, STATUS or CMD frame with another counter), whether its TPS frame (1)
    # and its answer (2) came; the TPS
    # frames of ticks whose TRUTH frame was lost: the steps they show since it and the counter of
    # the latest; its pedal frames not yet followed by a TPS frame
    tick_c, tick_end, own, seen, least, least_c = -1, -np.inf, False, 0, 0, -1
    open_pedal: list[list] = []
    bad: dict[str, int] = {}
    unknown: dict[int, int] = {}        # arbitration ID -> frames, for IDs no message of the DBC has
    etc_frames = 0
    source = LogFrames(path)
    for msg in source:
        if msg.is_error_frame:
            continue
        if msg.arbitration_id not in known_ids:
            unknown[msg.arbitration_id] = unknown.get(msg.arbitration_id, 0) + 1
        if msg.is_remote_frame or msg.arbitration_id not in wanted:
            continue
        etc_frames += 1
        try:
            spec, v = codec.decode(msg.arbitration_id, msg.data)
        except FrameError as exc:
            bad[exc.kind] = bad.get(exc.kind, 0) + 1
            continue
        fid = msg.arbitration_id
        cc = v[spec.step_signal]            # (CMD: the step it answers, not its own alive counter)
        stamp = float(msg.timestamp)
        if fid == truth_id:
            values = (cc, v["TrueAngle_deg"])
            truth_c.append(cc)
            truth_s.append(stamp)
            truth_after.append(tick_end)
            truth_least.append(least + ((cc - least_c) & 0xF))
            truth_same.append(values == last_truth)
            last_truth = values
            tick_c, tick_end, own, seen, least, least_c = cc, stamp, True, 0, 0, cc
            open_pedal = []
        elif fid == pedal_id:
            entry = [len(truth_c) - 1 if least_c == tick_c else -1, cc, stamp]
            truth_pedal.append(entry)
            open_pedal.append(entry)
        elif cc == tick_c:                  # TPS, STATUS or CMD of the latest TRUTH frame's tick
            if fid == tps_id:               # (a second TPS frame is another tick's, and so
                own, open_pedal = own and not seen, []
                seen = 1
            else:                           # is an answer before it or after the answer)
                own = own and seen == 1
                seen |= 2
            if own:
                tick_end = stamp
            own = own and seen == 1         # the ECU's answer ends the tick
        else:                               # another tick's: a late answer, or a lost tick
            own = False
            if fid == tps_id:               # a tick whose TRUTH frame is lost
                least += (cc - least_c) & 0xF
                least_c = cc
                for entry in open_pedal:    # pedal frames of that tick: its step unknown
                    entry[0] = -1
                open_pedal = []
        events.append((fid, len(truth_c) - 1, cc, v, stamp))
    frames = source.frames
    if source.unreadable:               # a malformed line skipped, or a corrupt file: what was read
        if not frames:
            raise source.nothing_read()
        bad["unreadable"] = source.unreadable
    if source.lost:                     # the frames a truncated BLF file lacks
        bad["truncated"] = source.lost
    if source.unended:                  # an .asc log cut: what it lacks unknown
        bad["unended"] = 1
    placed = place_steps(truth_c, truth_s, truth_after, truth_same, truth_pedal, truth_least)

    # pass 2: pair as before, with the placed step of each TRUTH frame
    rows: dict[int, list] = {}          # step -> row
    truth_at: dict[int, tuple] = {}     # counter -> (step, angle) of the latest TRUTH
    raw_at: dict[int, tuple] = {}       # counter -> (step, raw angle) of the latest TPS
    tps_steps: set[int] = set()         # the steps a TPS frame was placed at
    pedal_k: list[int] = []
    pedal_v: list[float] = []
    # the next placed step after each TRUTH frame (None after the last)
    next_after: list[int | None] = [None] * len(truth_c)
    nxt = None
    for ti in range(len(truth_c) - 1, -1, -1):
        next_after[ti] = nxt
        if placed.steps[ti] >= 0:
            nxt = int(placed.steps[ti])
    step, next_step, step_c, path_c, path = -1, None, -1, -1, 0
    pending: list[float] = []           # pedal samples waiting for the TPS frame of their tick
    lost_c: set[int] = set()            # counters of TPS frames of lost ticks since the last step
    floor = -np.inf                     # the current step's Placement.floor
    late = 0                            # frames other than TRUTH out of order
    for fid, ti, c, v, stamp in events:
        if fid == truth_id:
            k = int(placed.steps[ti])
            if k < 0:
                continue                  # a repeated or out-of-order frame
            if pending and step >= 0:     # no TPS frame came after them: the TRUTH frame's step
                pedal_k.extend([step] * len(pending))
                pedal_v.extend(pending)
            pending = []
            step, next_step, step_c, path_c, path = k, next_after[ti], c, c, 0
            floor = placed.floor[ti]
            truth_at[c] = (k, v["TrueAngle_deg"], floor)
            lost_c = set()
            continue
        if step < 0:
            continue
        known = truth_at[c][0] if c in truth_at else None
        # before the TRUTH frame of the tick it belongs to: the current one (TPS, pedal) or the
        # one it answers, however late (the same counter, STATUS, CMD)
        if stamp < (floor if fid == tps_id or fid == pedal_id or known is None else truth_at[c][2]):
            late += 1
            continue
        if fid == pedal_id:
            pending.append(v["APP1_Voltage"])
        elif fid == tps_id:
            if c == step_c:
                k = step
            else:                         # a TPS frame is never late: a lost tick's, the steps
                lost_c.add(c)             # from the last placed one through their counters
                path += (c - path_c) & 0xF
                path_c = c
                k = step + path if next_step is None or step + path < next_step else None
            raw_at[c] = (k, 0.5 * sum(tps_angles_deg(v["TPS1_Voltage"], v["TPS2_Voltage"])))
            if k is not None:
                tps_steps.add(k)
            if pending:                   # the tick's TPS frame names its step (its TRUTH may be lost)
                pedal_k.extend([step if k is None else k] * len(pending))
                pedal_v.extend(pending)
                pending = []
        elif c in lost_c or known is None:
            continue                      # an answer to a lost tick's TPS frame
        elif fid == status_id:
            # the first answer only: a second one with the step's counter is a lost tick's
            k = _answered_step(step, next_step, c, known)
            if k == known and k not in rows:
                angle = truth_at[c][1]
                raw_k, raw = raw_at.get(c, (None, np.nan))
                rows[k] = [k * dt, angle, v["TargetAngle_deg"], v["EstimatedAngle_deg"],
                           raw if raw_k == k else np.nan, v["GainK1"], v["GainK2"],
                           v["EcuState"], np.nan]
        elif fid == cmd_id:
            row = rows.get(known) if _answered_step(step, next_step, c, known) == known else None
            if row is not None and np.isnan(row[8]):
                row[8] = v["DutyCycle_pct"]
    if placed.out_of_order or late:
        bad["out_of_order"] = placed.out_of_order + late
    keys = sorted(rows)
    a = np.array([rows[k] for k in keys], dtype=float).reshape(-1, 9)
    demand = demand_on_steps(pedal_k, pedal_v, keys) if pedal_k else None
    expected = int(placed.steps.max()) + 1 if len(truth_c) else 0
    cut = round(source.lost * expected / frames) if source.lost and frames else 0
    return RunLog(*(a[:, i] for i in range(9)), frames, bad, demand, expected, expected - len(keys),
                  list(placed.gaps), cut, _runs(k for k in placed.steps.tolist() if k >= 0 and k not in tps_steps),
                  etc_frames, unknown, pedal_gaps(pedal_k, expected - 1) if pedal_k else [])


def _runs(steps) -> list[tuple[int, int]]:
    """(first step, length) per run of consecutive steps among ``steps`` (ascending, repeats
    ignored)."""
    runs: list[list[int]] = []
    for k in steps:
        if runs and k == runs[-1][0] + runs[-1][1]:
            runs[-1][1] += 1
        elif not runs or k >= runs[-1][0] + runs[-1][1]:
            runs.append([k, 1])
    return [(k, n) for k, n in runs]
