"""Read a recorded bus log (.blf, .asc, candump .log, ...) back into per-step signals.

Scoring uses the log alone. Each control step k appears on the bus as (dbc/etc.dbc, plant/node,
ecu/node):

    ETC_PLANT_TRUTH(k)  [ETC_PEDAL, ETC_SUPPLY]  ETC_TPS(k)  ETC_ECU_STATUS(k)  ETC_MOTOR_CMD(k)

TRUTH and TPS carry k mod 16 as their alive counter and the ECU's STATUS and CMD carry the
counter of the TPS frame they answer, so a STATUS frame is paired with the latest TRUTH frame of
the same counter, however late it came (a realtime run on a loaded machine can answer after the
next tick's frames). The step index comes from the TRUTH alive counter (a jump of d > 1 means
d - 1 lost TRUTH frames), not from timestamps: in a lockstep run recorded by an outside tool
(candump) the wall-clock timestamps say nothing about simulated time, and the same run must
score the same from any recording. Time is k times the TRUTH cycle time (``GenMsgCycleTime``,
1 ms).

Frames that fail the E2E check are counted and skipped.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import can
import numpy as np

import dbc
from dbc.bus import UsageError
from dbc.codec import Codec, FrameError
from dbc.transfer import tps_angles_deg


@dataclass
class RunLog:
    """Per-step signals of one run (one row per control step: its STATUS paired with its TRUTH)."""

    t: np.ndarray             # s, step index times the TRUTH cycle
    true_deg: np.ndarray      # true valve angle
    target_deg: np.ndarray    # the ECU's target
    est_deg: np.ndarray       # the angle the ECU's controller used
    raw_deg: np.ndarray       # raw sensor angle (mean of the two TPS tracks, nominal characteristic)
    velocity_degps: np.ndarray
    k1: np.ndarray
    k2: np.ndarray
    state: np.ndarray
    duty_pct: np.ndarray
    frames: int = 0
    bad_frames: dict = field(default_factory=dict)

    @property
    def error_deg(self) -> np.ndarray:
        """Tracking error: true angle minus target."""
        return self.true_deg - self.target_deg

    def __len__(self) -> int:
        return len(self.t)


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
    dt = codec.spec(dbc.TRUTH).cycle_time_s or 1e-3
    wanted = {truth_id, tps_id, status_id, cmd_id}

    rows: dict[int, list] = {}          # tick -> row
    truth_at: dict[int, tuple] = {}     # counter -> (tick, angle, velocity) of the latest TRUTH
    raw_at: dict[int, float] = {}       # counter -> raw angle of the latest TPS
    bad: dict[str, int] = {}
    frames = 0
    tick = -1
    last_counter = None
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
            c = v[spec.counter_signal]
            if fid == truth_id:
                tick += 1 if last_counter is None else (c - last_counter) & 0xF
                last_counter = c
                truth_at[c] = (tick, v["TrueAngle_deg"], np.nan)
            elif fid == tps_id:
                raw_at[c] = 0.5 * sum(tps_angles_deg(v["TPS1_Voltage"], v["TPS2_Voltage"]))
            elif fid == status_id and c in truth_at:
                k, angle, velocity = truth_at[c]
                if tick - k < 15:             # 16 ticks later the 4-bit counter repeats
                    rows[k] = [k * dt, angle, v["TargetAngle_deg"], v["EstimatedAngle_deg"],
                               raw_at.get(c, np.nan), velocity, v["GainK1"], v["GainK2"],
                               v["EcuState"], np.nan]
            elif fid == cmd_id and c in truth_at:
                row = rows.get(truth_at[c][0])
                if row is not None:
                    row[9] = v["DutyCycle_pct"]
    except Exception as exc:  # a truncated or corrupt file: keep what was read
        bad["unreadable"] = bad.get("unreadable", 0) + 1
        if not rows:
            raise UsageError(f"cannot read log {path}: {exc}") from None
    a = np.array([rows[k] for k in sorted(rows)], dtype=float).reshape(-1, 10)
    return RunLog(a[:, 0], a[:, 1], a[:, 2], a[:, 3], a[:, 4], a[:, 5], a[:, 6], a[:, 7], a[:, 8],
                  a[:, 9], frames, bad)
