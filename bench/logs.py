"""Read a recorded bus log (.blf, .asc, candump .log, ...) back into per-step signals.

Scoring uses the log alone. Each control step k appears on the bus as (dbc/etc.dbc, plant/node,
ecu/node):

    ETC_PLANT_TRUTH(k)  [ETC_PEDAL, ETC_SUPPLY]  ETC_TPS(k)  ETC_ECU_STATUS(k)  ETC_MOTOR_CMD(k)

TRUTH and TPS carry k mod 16 as their alive counter and the ECU's STATUS and CMD carry the
counter of the TPS frame they answer, so a STATUS frame is paired with the latest TRUTH frame of
the same counter, however late it came (a realtime run on a loaded machine can answer after the
next ticks' frames), if that is less than 16 steps old; but when the log has lost the TRUTH
frames of the steps just ahead and one of them has the answer's counter, the answer is that
step's and is dropped (it has no truth), not paired with an older TRUTH frame. Time is k times the TRUTH cycle time (``GenMsgCycleTime``, 1 ms), never the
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
   the last frame of any kind before the new TRUTH frame (the previous tick's answer: so a
   lockstep ECU that is slow to answer one tick, or to answer the first, is no gap). The step
   advances by d = d_c + 16 m, m >= 0 the whole number nearest (g - d_c) / 16 (m >= 1 when
   d_c = 0). d_c = 0 with g < 8, or with the same values as the frame before, is a repeated
   frame (the plant's start-up handshake repeats tick 0): skipped.
3. The ETC_PEDAL frames' own alive counter checks every gap: the number of pedal periods
   between the last pedal frame before the gap and the first after it is known modulo 16 (160
   steps at a 10 ms pedal period, 32 at 2 ms; the period is measured from the placed pedal
   frames): m must agree with it. A catch-up is not a loss: a realtime plant that stalled sends
   the ticks it owes in a burst (plant.node), so when the TRUTH frames after a long gap (up to
   8) come at under half the tick interval, or the gap is the log's last, it was a delay: m is
   the smallest value the pedal counter allows (0 if no pedal frame can tell: none within 32
   consecutive TRUTH frames after the gap). Otherwise m is the allowed value nearest the
   clock's estimate.
4. Every step between is missing: ``RunLog.missing_steps`` counts them, ``RunLog.gaps`` lists
   (step, length) per gap.

Limits of the rule, stated: the timestamps only decide whole wraps, so an error of up to 8 ticks
in the clock's estimate is harmless, and the pedal counter overrules the clock within its range
(160 steps at 10 ms, 32 at 2 ms). Without a pedal frame to tell (a log without ETC_PEDAL, or a
gap just before the log's end), a wall-clock recording of a lockstep run that paused for more
than 8 of its own tick intervals between an answer and the next tick, without losing a frame,
reads as lost wraps: warned and counted, never silent. Lockstep logs from the bench's own
recorder carry simulated time (k x 1 ms), on which the rule is exact.

The driver's demand (:func:`demand_deg`, :func:`demand_on_steps`): each ETC_PEDAL frame's APP1
voltage through dbc.transfer's pedal transfer function, times the bench convention
``dbc.transfer.PEDAL_FULL_DEG`` (the ECU's default pedal map), clamped to the target limits of
the ECU's default calibration (``DEMAND_MIN_DEG``..``DEMAND_MAX_DEG`` = 2..88 deg,
[sensing] target_min_deg / target_max_deg; a test holds them equal). Each sample is placed at
the step it was sent in: that of the ETC_TPS frame that follows it in the same tick (by its
counter, so a lost TRUTH frame does not move it), else that of the TRUTH frame it followed. The
samples are linearly interpolated onto the steps; the pedal period comes from the frames, not
from a constant. Before the first sample the demand is NaN, after the last it holds.

Frames that fail the E2E check are counted and skipped.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import can
import numpy as np

import dbc
from dbc import mdf
from dbc.cli import UsageError
from dbc.codec import Codec, FrameError
from dbc.transfer import PEDAL_FULL_DEG, app_positions, tps_angles_deg

#: Target limits of the ECU's default calibration ([sensing] target_min_deg, target_max_deg):
#: the demand is clamped to them, as the ECU's own target is.
DEMAND_MIN_DEG = 2.0
DEMAND_MAX_DEG = 88.0

#: TRUTH intervals around a gap from which the log's own tick interval is taken.
TICK_WINDOW = 101


def demand_deg(app1_V) -> np.ndarray:
    """The driver's demand (deg) from APP1 voltages: pedal position (dbc.transfer.app_positions)
    times PEDAL_FULL_DEG, clamped to DEMAND_MIN_DEG..DEMAND_MAX_DEG."""
    v = np.asarray(app1_V, dtype=float)
    pos = app_positions(v, 0.0)[0]
    return np.clip(pos * PEDAL_FULL_DEG, DEMAND_MIN_DEG, DEMAND_MAX_DEG)


def demand_on_steps(sample_steps, app1_V, steps) -> np.ndarray:
    """The demand at each of ``steps`` (step indices): the pedal samples sent at
    ``sample_steps`` linearly interpolated, NaN before the first sample, held after the last."""
    steps = np.asarray(steps, dtype=float)
    ks = np.asarray(sample_steps, dtype=float)
    if len(ks) == 0:
        return np.full(len(steps), np.nan)
    order = np.argsort(ks, kind="stable")
    d = np.interp(steps, ks[order], demand_deg(np.asarray(app1_V, dtype=float)[order]))
    d[steps < ks[order][0]] = np.nan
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

    @property
    def error_deg(self) -> np.ndarray:
        """Tracking error: true angle minus target."""
        return self.true_deg - self.target_deg

    def __len__(self) -> int:
        return len(self.t)


@dataclass(frozen=True)
class Placement:
    """Step index of each TRUTH frame (-1: a repeated frame, skipped) and the gaps."""

    steps: np.ndarray
    gaps: list
    repeated: int

    @property
    def missing(self) -> int:
        return int(sum(n for _, n in self.gaps))


def place_steps(counters, stamps, after_stamps=None, same_as_previous=None, pedal=None) -> Placement:
    """Step indices of a log's TRUTH frames from their alive counters and timestamps (the rule
    of the module docstring). ``after_stamps[i]``: the timestamp of the last frame of any kind
    before TRUTH frame i (default: the previous TRUTH frame's); ``same_as_previous[i]``: frame i
    carries the same values as the last placed TRUTH frame (a repeat, e.g. the handshake);
    ``pedal``: (index of the TRUTH frame it followed, alive counter) of each ETC_PEDAL frame,
    in log order, for the cross-check of step 3."""
    c = np.asarray(counters, dtype=int)
    s = np.asarray(stamps, dtype=float)
    n = len(c)
    steps = np.full(n, -1, dtype=np.int64)
    gaps: list[tuple[int, int]] = []
    if n == 0:
        return Placement(steps, gaps, 0)
    iv = np.diff(s)
    pos = iv[iv > 0]
    tau_global = float(np.mean(pos)) if len(pos) else 1.0
    csum = np.concatenate(([0.0], np.cumsum(np.where(iv > 0, iv, 0.0))))
    cnt = np.concatenate(([0], np.cumsum(iv > 0)))
    ped = list(pedal or [])
    ped_ti = np.array([p[0] for p in ped], dtype=np.int64)
    ped_c = [p[1] for p in ped]
    period = None                             # pedal period in steps, from placed pedal frames
    last_ped = None                           # (step, counter) of the last placed pedal frame
    next_ped = 0                              # index into ped of the next pedal frame to place
    repeated = 0
    steps[0] = k = 0
    last = 0                                  # index of the last placed frame

    def place_pedals(upto: int) -> None:
        nonlocal next_ped, period, last_ped
        while next_ped < len(ped) and ped_ti[next_ped] <= upto:
            ti = ped_ti[next_ped]
            if ti >= 0 and steps[ti] >= 0:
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
        since = s[i] - (s[last] if after_stamps is None else max(s[last], after_stamps[i]))
        # steps elapsed by the clock: from the previous TRUTH frame, or 1 + the time since the
        # last frame of the previous tick (its answer), in tick intervals
        g = (since / tau if after_stamps is None else 1.0 + since / tau) if tau > 0 else float(dc)
        if dc == 0 and (g < 8 or (same_as_previous is not None and same_as_previous[i])):
            repeated += 1
            continue
        m = max(0, int(round((g - dc) / 16.0)))
        if dc == 0:
            m = max(1, m)
        if dc != 1 or m:
            allowed = _pedal_check(c, i, k + dc, m, dc == 0, ped_ti, ped_c, next_ped, last_ped, period)
            # a delay, not a loss: a catch-up burst (the frames after the gap come at under half
            # the tick interval) or the log's last gap
            after = min(8, n - 1 - i)
            delay = bool(m and dc and (after == 0 or s[i + after] - s[i] < 0.5 * after * tau))
            if allowed is None:               # no pedal frame to tell
                m = 0 if delay else m
            elif allowed:
                m = min(allowed) if delay else min(allowed, key=lambda mm: abs(mm - m))
        d = dc + 16 * m
        if d > 1:
            gaps.append((k + 1, d - 1))
        k += d
        steps[i] = k
        last = i
        place_pedals(i)
    return Placement(steps, gaps, repeated)


def _pedal_check(c, i, k_no_wrap, m_clock, need_wrap, ped_ti, ped_c, next_ped, last_ped, period):
    """The numbers of lost wraps at TRUTH frame i (up to the clock's ``m_clock`` + 11) that the
    ETC_PEDAL counter allows; None when the pedal frames cannot tell (module docstring, step 3)."""
    if last_ped is None or not period or next_ped >= len(ped_ti):
        return None
    ti = int(ped_ti[next_ped])               # the first pedal frame at or after TRUTH frame i
    if ti < i or ti - i > 32:
        return None
    for q in range(i + 1, ti + 1):           # consecutive TRUTH frames up to it
        if (int(c[q]) - int(c[q - 1])) & 0xF != 1:
            return None
    n_pedal = (ped_c[next_ped] - last_ped[1]) & 0xF
    span = 16 * period
    return [mm for mm in range((1 if need_wrap else 0), m_clock + 12)
            if (k_no_wrap + 16 * mm + (ti - i) - last_ped[0] - n_pedal * period) % span == 0]


def _answered_step(step: int, next_step: int | None, counter: int, known: int | None) -> int | None:
    """The step an answer (STATUS, CMD, or the TPS frame after a pedal sample) with ``counter``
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

    # pass 1: decode; every frame refers to the TRUTH frame it followed or answers
    events: list[tuple] = []            # (kind, truth index, values)
    truth_c: list[int] = []
    truth_s: list[float] = []
    truth_after: list[float] = []       # timestamp of the frame before each TRUTH frame
    truth_same: list[bool] = []         # same values as the TRUTH frame before (a repeat)
    truth_pedal: list[tuple] = []       # (TRUTH frame it followed, counter) per ETC_PEDAL frame
    last_stamp = -np.inf
    last_truth = None
    bad: dict[str, int] = {}
    frames = 0
    mdf.need(path)
    try:
        reader = can.LogReader(path)
    except Exception as exc:
        raise UsageError(f"cannot read log {path}: {exc}") from None
    try:
        for msg in reader:
            frames += 1
            if msg.is_error_frame or msg.is_remote_frame or msg.arbitration_id not in wanted:
                continue
            try:
                spec, v = codec.decode(msg.arbitration_id, msg.data)
            except FrameError as exc:
                bad[exc.kind] = bad.get(exc.kind, 0) + 1
                continue
            fid = msg.arbitration_id
            if fid == pedal_id:
                truth_pedal.append((len(truth_c) - 1, v[spec.counter_signal]))
            if fid == truth_id:
                values = (v[spec.counter_signal], v["TrueAngle_deg"])
                truth_c.append(values[0])
                truth_s.append(float(msg.timestamp))
                truth_after.append(last_stamp)
                truth_same.append(values == last_truth)
                last_truth = values
            last_stamp = float(msg.timestamp)
            events.append((fid, len(truth_c) - 1, v[spec.counter_signal], v))
    except Exception as exc:  # a truncated or corrupt file: keep what was read
        bad["unreadable"] = bad.get("unreadable", 0) + 1
        if not truth_c:
            raise UsageError(f"cannot read log {path}: {exc}") from None
    placed = place_steps(truth_c, truth_s, truth_after, truth_same, truth_pedal)

    # pass 2: pair as before, with the placed step of each TRUTH frame
    rows: dict[int, list] = {}          # step -> row
    truth_at: dict[int, tuple] = {}     # counter -> (step, angle) of the latest TRUTH
    raw_at: dict[int, tuple] = {}       # counter -> (step, raw angle) of the latest TPS
    pedal_k: list[int] = []
    pedal_v: list[float] = []
    # the next placed step after each TRUTH frame (None after the last)
    next_after: list[int | None] = [None] * len(truth_c)
    nxt = None
    for ti in range(len(truth_c) - 1, -1, -1):
        next_after[ti] = nxt
        if placed.steps[ti] >= 0:
            nxt = int(placed.steps[ti])
    step, next_step = -1, None
    pending: list[float] = []           # pedal samples waiting for the TPS frame of their tick
    for fid, ti, c, v in events:
        if fid == truth_id:
            k = int(placed.steps[ti])
            if k < 0:
                continue                  # a repeated frame
            if pending and step >= 0:     # no TPS frame came after them: the TRUTH frame's step
                pedal_k.extend([step] * len(pending))
                pedal_v.extend(pending)
            pending = []
            step, next_step = k, next_after[ti]
            truth_at[c] = (k, v["TrueAngle_deg"])
            continue
        if step < 0:
            continue
        known = truth_at[c][0] if c in truth_at else None
        if fid == pedal_id:
            pending.append(v["APP1_Voltage"])
        elif fid == tps_id:
            k = _answered_step(step, next_step, c, known)
            raw_at[c] = (k, 0.5 * sum(tps_angles_deg(v["TPS1_Voltage"], v["TPS2_Voltage"])))
            if pending:                   # the tick's TPS frame names its step (its TRUTH may be lost)
                pedal_k.extend([step if k is None else k] * len(pending))
                pedal_v.extend(pending)
                pending = []
        elif fid == status_id and known is not None:
            k = _answered_step(step, next_step, c, known)
            if k == known:
                angle = truth_at[c][1]
                raw_k, raw = raw_at.get(c, (None, np.nan))
                rows[k] = [k * dt, angle, v["TargetAngle_deg"], v["EstimatedAngle_deg"],
                           raw if raw_k == k else np.nan, v["GainK1"], v["GainK2"],
                           v["EcuState"], np.nan]
        elif fid == cmd_id and known is not None:
            row = rows.get(known) if _answered_step(step, next_step, c, known) == known else None
            if row is not None:
                row[8] = v["DutyCycle_pct"]
    keys = sorted(rows)
    a = np.array([rows[k] for k in keys], dtype=float).reshape(-1, 9)
    demand = demand_on_steps(pedal_k, pedal_v, keys) if pedal_k else None
    expected = int(placed.steps.max()) + 1 if len(truth_c) else 0
    return RunLog(*(a[:, i] for i in range(9)), frames, bad, demand, expected, expected - len(keys),
                  list(placed.gaps))
