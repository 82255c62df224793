"""The score keys of a results record, from a bus log alone (``etc-bench`` runs and
``etc-bench analyze`` alike), and the time-optimal limits they are compared with: the bang-bang
motion of the plant the run is scored on (plant.dynamics: reach_time, full drive, for the 90 %
crossing of a rise; bang_bang_time, rest to rest, for the settling of a closing move)."""

from __future__ import annotations

import math

import numpy as np

from bench.metrics import RISE_FRACTION, SETTLE_FRACTION, SETTLE_LIMIT_S, score
from plant.dynamics import bang_bang_time, reach_time
from plant.params import ThrottleParams


def response_limits(s, params: ThrottleParams) -> list[float]:
    """Per rising edge of the target: the lag at 90 % a time-optimal motion (full drive, which
    reaches 90 % first: plant.dynamics.reach_time) starting when the target starts to rise would
    have. Negative where the target itself is slower than that (a ramp): the valve can cross
    before the target does, and the limit says by how much at most (it was clamped to 0, which
    a valve leading a ramp by a millisecond "beat")."""
    out = []
    for e in s.edges:
        try:
            t90 = reach_time(e.low_deg, e.high_deg, params, fraction=RISE_FRACTION)
        except ValueError:
            continue
        out.append(e.start_s + t90 - e.target_cross_s)
    return out


def demand_response_limits(s, params: ThrottleParams) -> list[float]:
    """Per rising edge of the demand: the time-optimal 90 % time from rest at the low level (full
    drive: plant.dynamics.reach_time), from the moment the demand starts to rise (the start the
    response counts from)."""
    out = []
    for e in s.demand.edges:
        try:
            out.append(reach_time(e.low_deg, e.high_deg, params, fraction=RISE_FRACTION))
        except ValueError:
            continue
    return out


def close_limit(e, params: ThrottleParams) -> float:
    """Time-optimal settling of a closing move: bang-bang to within 2 % of its travel."""
    try:
        return bang_bang_time(e.high_deg, e.low_deg, params, fraction=1.0 - SETTLE_FRACTION)
    except ValueError:
        return float("nan")


def _median(x: list[float]) -> float:
    x = [v for v in x if math.isfinite(v)]
    return float(np.median(x)) if x else float("nan")


def _ratio(a: float, b: float) -> float:
    return a / b if b > 0 and math.isfinite(a) and math.isfinite(b) else float("nan")


def score_record(run, params: ThrottleParams, start_s: float | None = None) -> dict:
    """The score keys of a results record, from a RunLog alone (runs and ``analyze`` alike):
    today's keys against the ECU's target, the ``demand_*`` keys against the driver's demand,
    ``target_lag_ms``, and the closing move of the largest falling edge of the demand."""
    s = score(run, start_s)
    limit = _median(response_limits(s, params))
    d = s.demand
    d_limit = _median(demand_response_limits(s, params))
    rec = {
        "max_deg": s.max_deg, "rms_deg": s.rms_deg, "sseb_deg": s.sseb_deg, "teb_deg": s.teb_deg,
        "teb_parts": s.teb_parts, "response_s": s.response_s, "response_limit_s": limit,
        "response_ratio": _ratio(s.response_s, limit), "rising_edges": len(s.edges),
        "raw_rms_deg": s.raw_rms_deg, "est_rms_deg": s.est_rms_deg,
        "duration_s": float(run.t[-1] - run.t[0] + 1e-3), "scored_from_s": s.start_s, "start_s": s.start_s,
        "steps": len(run), "steps_expected": run.steps_expected or len(run), "missing_steps": run.missing_steps,
        "cut_steps": run.cut_steps, "missing_tps": run.missing_tps,
        "missing_pedal": run.missing_pedal, "demand_unknown_steps": run.demand_unknown_steps,
        "reference": "ECU target (keys without prefix) and driver demand (demand_*)",
        "demand_max_deg": d.max_deg, "demand_rms_deg": d.rms_deg, "demand_sseb_deg": d.sseb_deg,
        "demand_teb_deg": d.teb_deg, "demand_teb_parts": d.teb_parts, "demand_scored_from_s": d.start_s,
        "demand_response_s": d.rise_s, "demand_response_limit_s": d_limit,
        "demand_response_ratio": _ratio(d.rise_s, d_limit), "demand_rising_edges": len(d.edges),
        "target_lag_ms": s.target_lag_s * 1e3,
    }
    if s.edges:
        after = run.t >= s.edges[0].start_s + 0.3
        rec["settled_max_deg"] = float(np.max(np.abs(run.error_deg[after]))) if after.any() else float("nan")
    if d.falls:
        e = max(d.falls, key=lambda f: f.high_deg - f.low_deg)
        lim = close_limit(e, params)
        rec.update({"close_from_deg": e.high_deg, "close_to_deg": e.low_deg, "close_settle_s": e.settle_s,
                    "close_limit_s": lim, "close_ratio": _ratio(e.settle_s, lim),
                    "close_pass": bool(math.isfinite(e.settle_s) and e.settle_s <= SETTLE_LIMIT_S)})
    return rec
