"""Tracking metrics of a run, computed from the per-step signals of its bus log.

Two references, each named with its result:

* vs the ECU's target (ETC_ECU_STATUS.TargetAngle_deg): eps(i) = theta(i) - theta_r(i), the
  true valve angle (bench truth frame) minus the ECU's target at each control step i (every
  1 ms): controller tracking, the paper's metric (keys ``max_deg``, ``rms_deg``, ...);
* vs the driver's demand (the ETC_PEDAL frames, bench.logs.demand_on_steps): theta(i) - d(i),
  pedal to valve, what the car does (keys ``demand_max_deg``, ``demand_rms_deg``, ...). It
  includes the lag of the ECU's target behind the pedal, which the first one cannot see.

Both use the same definitions below (:func:`tracking`), each with its own reference's scoring
window, steadiness and edges.

Scoring window
    A run starts with the valve at rest at the limp-home angle theta0 = 12 deg, not at the
    scenario's first target, so the samples before the target first moves are start-up, not
    tracking. Every metric uses the samples from the first step at which the target differs
    from its initial value by more than ``move_tol_deg`` = 0.5 deg (or from ``start_s``).

MAX, RMS (paper section 4.2)
    MAX = max_i |eps(i)|,  RMS = sqrt(sum_i eps(i)^2 / N_d) over the scoring window.

Steady state and transients (paper sections 4.3-4.4, Tables 5-6)
    A sample is *steady* when the target has stayed within +-``flat_tol_deg`` (0.25 deg, above
    the pedal's noise and ADC step) of its current value for the preceding ``settle_s``
    (0.3 s): the flat parts of a trapezium after the valve has had time to settle. Every other
    sample of the window is *transient* (ramps, the settling after them, sines).
    SSEB, the steady-state error bound, is max |eps| over the steady samples; TEB, the
    transient error bound, is max |eps| over the transient samples. Both are NaN when a run has
    no such samples.

Parts of a sine test (Table 6: TEB at medium and at high frequency)
    :func:`sine_parts` splits a sinusoidal target into parts of constant frequency from the
    log alone: the target's crossings of its mid level give half-periods, and a change of the
    half-period by more than 30 % starts a new part. A crossing is the first sample on the new
    side of the mid level (a hysteresis of a tenth of the amplitude decides that it crossed).
    The parts tile the scored span: each runs from the crossing that starts it to the one that
    starts the next, the first from the span's start, the last to its end, so every sample is
    in exactly one part. Each part is reported with its frequency,
    in order (for test 2: medium, then high). Only runs whose target is flat less than 20 % of
    the time are split this way (a trapezium is not a sine).

Lag at 90 % (``response_s``, against the ECU's target)
    For each rising edge of the target (a rise from one steady level L0 to a higher one L1,
    by at least ``min_edge_deg`` = 2 deg), the response time is the lag at 90 % of the edge:
    the time at which the true angle first reaches L0 + 0.9 (L1 - L0) minus the time at which
    the target did. The valve must reach it before the reference leaves L1 again; if it does
    not, the edge has no crossing (NaN), never a later edge's. ``response_s`` is the median
    over the rising edges of a run (NaN if none); an edge the valve does not reach counts as
    never (inf: the slowest), so missing one never improves it.
    :func:`rising_edges` also returns each edge's levels and start, from which the bench
    computes the time-optimal limit (plant.dynamics.reach_time with fraction 0.9).

Start of an edge
    The moment the reference starts to rise (:func:`rise_start`): from the first sample more
    than ``flat_tol_deg`` above the low level, walk back down the move while each step still
    rises by at least half of the step after it; the sample where that stops is the foot of
    the move. On the demand, which is linear between pedal samples, this is the pedal sample
    from which the demand rises (for a ramp that starts on a sample, the ramp's start exactly;
    for a step between two samples, the sample before it, which makes the measure
    conservative: the step is known one pedal period later at most).

Response time as the paper measures it (vs the demand)
    Per rising edge of the demand: the time at which the valve first reaches L0 + 0.9 (L1 - L0)
    minus the moment the demand starts to rise (``rise_s`` of each edge); the median over the
    edges is ``demand_response_s``. The time-optimal limit of an edge is the least time to first
    reach that 90 % level from rest at L0, full drive towards L1 (plant.dynamics.reach_time;
    the rest-to-rest bang-bang passes 90 % as soon only on rises where it brakes after 90 %,
    more than about 10 deg), from the same start: no controller can do better, and a result
    below it would be a bug in this metric.

Closing move (the paper's minimum objective, section 3.3: full open to full closed, settled
within 2 %, within 200 ms)
    Per falling edge of the demand (from a steady level L1 down to a steady L0, by at least
    ``min_edge_deg``): the time from the moment the demand starts to fall (as for a rise) to the
    last moment the valve is more than 2 % of the travel |L1 - L0| from L0, before the next
    edge or the end of the run (NaN if it is still outside at the end). The limit is the
    bang-bang time to 98 % of the same move.

Target lag (:func:`reference_lag_s`)
    The lag of the ECU's target behind the demand: the peak of the cross-correlation of their
    first differences (rates) over the scoring window (from ``MAX_LAG_S`` = 0.1 s before the
    earlier of the two references' first move, so that the first move is whole), refined by a
    parabola through the peak and its neighbours (sub-sample); positive means the target comes
    later. Searched within +-0.1 s. A sample whose reference is unknown (NaN: the demand in a gap
    of lost pedal frames) gives a zero rate on either side of it, on the same time axis.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

FLAT_TOL_DEG = 0.25
SETTLE_S = 0.3
MIN_EDGE_DEG = 2.0
RISE_FRACTION = 0.9
SETTLE_FRACTION = 0.02      # the paper's closing objective: within 2 % of the travel ...
SETTLE_LIMIT_S = 0.2        # ... within 200 ms
FOOT_RATIO = 0.5            # rise_start: the foot of a move is where a step rises by less than half the next
MAX_LAG_S = 0.1             # reference_lag_s searches lags within +-this


def scoring_start(t: np.ndarray, target_deg: np.ndarray, move_tol_deg: float = 0.5) -> float:
    """Time of the first step at which the target has moved from its initial value."""
    if len(target_deg) == 0:
        return 0.0
    moved = np.nonzero(np.abs(target_deg - target_deg[0]) > move_tol_deg)[0]
    return float(t[moved[0]]) if len(moved) else float(t[0])


def max_error(eps: np.ndarray) -> float:
    """MAX(eps) = max_i |eps(i)| (paper section 4.2)."""
    return float(np.max(np.abs(eps))) if len(eps) else float("nan")


def rms_error(eps: np.ndarray) -> float:
    """RMS(eps) = sqrt(sum_i eps(i)^2 / N_d) (paper section 4.2)."""
    return float(np.sqrt(np.mean(np.square(eps)))) if len(eps) else float("nan")


def steady_mask(t: np.ndarray, target_deg: np.ndarray, settle_s: float = SETTLE_S,
                flat_tol_deg: float = FLAT_TOL_DEG) -> np.ndarray:
    """True where the target has stayed within +-flat_tol of its value for the last settle_s."""
    n = len(t)
    steady = np.zeros(n, dtype=bool)
    if n == 0:
        return steady
    dt = float(np.median(np.diff(t))) if n > 1 else 1e-3
    w = max(1, int(round(settle_s / dt)))
    # running max and min of the target over the trailing window of w samples
    from numpy.lib.stride_tricks import sliding_window_view
    if n > w:
        win = sliding_window_view(target_deg, w + 1)
        lo, hi = win.min(axis=1), win.max(axis=1)
        cur = target_deg[w:]
        steady[w:] = (hi - cur <= flat_tol_deg) & (cur - lo <= flat_tol_deg)
    return steady


def sseb(eps: np.ndarray, steady: np.ndarray) -> float:
    """Steady-state error bound: max |eps| over the steady samples."""
    return max_error(eps[steady]) if steady.any() else float("nan")


def teb(eps: np.ndarray, steady: np.ndarray) -> float:
    """Transient error bound: max |eps| over the transient (non-steady) samples."""
    return max_error(eps[~steady]) if (~steady).any() else float("nan")


@dataclass(frozen=True)
class SinePart:
    start_s: float
    end_s: float
    frequency_hz: float


def sine_parts(t: np.ndarray, target_deg: np.ndarray, min_halves: int = 3,
               change: float = 0.3) -> list[SinePart]:
    """Split a sinusoidal target into parts of constant frequency (see the module docstring)."""
    if len(t) < 3:
        return []
    mid = 0.5 * (np.max(target_deg) + np.min(target_deg))
    amp = 0.5 * (np.max(target_deg) - np.min(target_deg))
    if amp < MIN_EDGE_DEG:
        return []
    # crossings of the mid level with hysteresis (a tenth of the amplitude) against noise
    hyst = 0.1 * amp
    v = target_deg - mid
    state = 0
    crossings = []
    for i, x in enumerate(v):
        s = 1 if x > hyst else -1 if x < -hyst else 0
        if s and s != state:
            if state:
                # the crossing itself: the first sample on the new side of the mid level, before
                # the sample that left the hysteresis band (at 1 Hz that one comes 16 ms later)
                k = i
                while k > 0 and np.sign(v[k - 1]) == s:
                    k -= 1
                crossings.append(k)
            state = s
    if len(crossings) < min_halves + 1:
        return []
    ct = t[crossings]
    halves = np.diff(ct)
    parts: list[list[int]] = [[0]]
    for j in range(1, len(halves)):
        ref = np.median(halves[parts[-1]])
        if abs(halves[j] - ref) > change * ref:
            parts.append([j])
        else:
            parts[-1].append(j)
    kept = [idx for idx in parts if len(idx) >= min_halves]
    # the parts tile the whole span: each from the crossing that starts it to the next part's
    # (a group too short to be a part stays with the part before it), the first from the
    # span's start, the last to its end
    out = []
    for n, idx in enumerate(kept):
        start = float(t[0]) if n == 0 else float(ct[idx[0]])
        end = float(t[-1]) if n == len(kept) - 1 else float(ct[kept[n + 1][0]])
        out.append(SinePart(start, end, float(0.5 / np.median(halves[idx]))))
    return out


def rise_start(t: np.ndarray, ref: np.ndarray, i0: int, low_deg: float, sign: int = 1,
               tol_deg: float = FLAT_TOL_DEG) -> float:
    """The moment the reference starts to leave ``low_deg`` after index i0 (rising for sign +1,
    falling for -1; see the module docstring). NaN if it never leaves."""
    x = sign * (ref[i0:] - low_deg)
    out = np.nonzero(x > tol_deg)[0]
    if not len(out):
        return float("nan")
    k = int(out[0])
    # walk back down the move while each step still rises by at least half the next one
    while k > 0:
        inc = x[k] - x[k - 1]
        nxt = x[k + 1] - x[k] if k + 1 < len(x) else inc
        if inc <= 0.0 or inc < FOOT_RATIO * nxt:
            break
        k -= 1
    return float(t[i0 + k])


@dataclass(frozen=True)
class RisingEdge:
    start_s: float         # the moment the reference starts to rise (rise_start)
    low_deg: float
    high_deg: float
    target_cross_s: float  # the reference reaches low + 0.9 (high - low)
    true_cross_s: float    # true angle reaches it (NaN if not before the reference leaves high)

    @property
    def response_s(self) -> float:
        """Lag at 90 %: the valve's crossing minus the reference's."""
        return self.true_cross_s - self.target_cross_s

    @property
    def rise_s(self) -> float:
        """Response as the paper measures it: the valve's 90 % crossing minus the start."""
        return self.true_cross_s - self.start_s


@dataclass(frozen=True)
class FallingEdge:
    start_s: float         # the moment the reference starts to fall
    high_deg: float
    low_deg: float
    settle_s: float        # from start until the valve stays within 2 % of the travel of low (NaN: never)
    level_s: float = float("nan")   # the reference is steady at low again


def rising_edges(t: np.ndarray, target_deg: np.ndarray, true_deg: np.ndarray,
                 steady: np.ndarray | None = None, min_edge_deg: float = MIN_EDGE_DEG,
                 fraction: float = RISE_FRACTION) -> list[RisingEdge]:
    """Rising edges between steady levels and the 90 % crossing times of target and valve."""
    if steady is None:
        steady = steady_mask(t, target_deg)
    edges = []
    n = len(t)
    for i, j, w, low, high in _level_changes(t, target_deg, steady):
        if high - low >= min_edge_deg:
            level = low + fraction * (high - low)
            tc = np.nonzero(target_deg[i:j + 1] >= level)[0]
            # the valve's crossing of this edge: before the reference leaves its new level
            # (a crossing after that is a later move's, not this edge's)
            k = j
            while k < n and steady[k]:
                k += 1
            vc = np.nonzero(true_deg[i:k] >= level)[0]
            if len(tc):
                start = rise_start(t[:j + 1], target_deg[:j + 1], max(0, i - w), low)
                edges.append(RisingEdge(start if math.isfinite(start) else float(t[i]), low, high,
                                        float(t[i + tc[0]]),
                                        float(t[i + vc[0]]) if len(vc) else float("nan")))
    return edges


def _level_changes(t: np.ndarray, ref: np.ndarray, steady: np.ndarray):
    """Each move of ``ref`` between two steady stretches: (i, j, w, before, after), i the last
    steady sample before it, j the first steady one after it, w the samples of SETTLE_S, and
    the levels as the medians of ``ref`` over w samples on either side."""
    n = len(t)
    w = max(1, int(round(SETTLE_S / max(float(t[1] - t[0]), 1e-9)))) if n > 1 else 1
    i = 0
    while i < n - 1:
        if steady[i] and not steady[i + 1]:         # a steady stretch ends
            j = i + 1
            while j < n and not steady[j]:
                j += 1
            if j >= n:
                return
            yield i, j, w, float(np.median(ref[max(0, i - w):i + 1])), float(np.median(ref[j:j + w]))
            i = j
        else:
            i += 1


def _median_over_edges(values: list[float]) -> float:
    """The median of per-edge times over every edge, an edge the valve never crossed on (NaN)
    counted as never (inf), so a missed edge is the slowest, not left out; NaN without edges."""
    r = [v if np.isfinite(v) else math.inf for v in values]
    return float(np.median(r)) if r else float("nan")


def response_time(edges: list[RisingEdge]) -> float:
    """Median lag at 90 % over the rising edges, a missed one counted as never (inf); NaN if
    there are none."""
    return _median_over_edges([e.response_s for e in edges])


def falling_edges(t: np.ndarray, ref: np.ndarray, true_deg: np.ndarray, steady: np.ndarray,
                  min_edge_deg: float = MIN_EDGE_DEG, fraction: float = SETTLE_FRACTION) -> list[FallingEdge]:
    """Falling edges between steady levels and the valve's settling time (module docstring)."""
    edges = []
    n = len(t)
    for i, j, w, high, low in _level_changes(t, ref, steady):
        if high - low >= min_edge_deg:
            start = rise_start(t[:j + 1], ref[:j + 1], max(0, i - w), high, sign=-1)
            # until the reference leaves its new level again (or the run ends): k is the first
            # sample no longer steady (the reference is off the level by more than the tolerance
            # there, at once, not SETTLE_S later), and the valve is judged up to the foot of that
            # move, the last sample before the reference leaves
            k = j
            while k < n and steady[k]:
                k += 1
            end = n
            if k < n:
                foot = rise_start(t[:k + 1], ref[:k + 1], j, low, sign=1 if ref[k] > low else -1)
                end = k if not math.isfinite(foot) else int(np.searchsorted(t, foot)) + 1
                end = max(j + 1, end)
            tol = fraction * (high - low)
            out = np.nonzero(np.abs(true_deg[i:end] - low) > tol)[0]
            if not len(out):
                settle = 0.0
            elif i + out[-1] + 1 >= end:
                settle = float("nan")           # still outside at the end
            else:
                settle = float(t[i + out[-1] + 1]) - start
            edges.append(FallingEdge(start, high, low, settle, float(t[j])))
    return edges


def reference_lag_s(t: np.ndarray, lead: np.ndarray, lagging: np.ndarray,
                    max_lag_s: float = MAX_LAG_S) -> float:
    """Delay of ``lagging`` behind ``lead`` (s, positive: later) from the cross-correlation of
    their first differences, with parabolic sub-sample interpolation of the peak. NaN when
    either is flat or shorter than the search range."""
    ok_a, ok_b = np.isfinite(lead), np.isfinite(lagging)
    if len(t) < 3 or ok_a.sum() < 3 or ok_b.sum() < 3:
        return float("nan")
    dt = float(np.median(np.diff(t)))
    # each signal's rates where both ends are known; an unknown sample (the demand in a gap of
    # lost pedal frames, bench.logs.demand_on_steps) gives zero rates, so the time axis is kept
    # (left out, the samples after it would shift by the gap's length)
    a, b = _rates(lead, ok_a), _rates(lagging, ok_b)
    L = int(min(round(max_lag_s / dt), len(a) // 2))
    if L < 1 or not (np.any(a) and np.any(b)):
        return float("nan")
    n = len(a)
    # r[l] = sum_i a[i] b[i + l]: b delayed by l matches a. numpy's own (pairwise) sum, not
    # np.dot: OpenBLAS threads a long dot product, which on a busy host spins for hundreds of ms
    # a lag (docs/speed.md) and whose rounding follows the machine's thread count
    r = np.array([np.sum(a[max(0, -l):n - max(0, l)] * b[max(0, l):n - max(0, -l)]) for l in range(-L, L + 1)])
    p = int(np.argmax(r))
    frac = 0.0
    if 0 < p < len(r) - 1:
        den = r[p - 1] - 2.0 * r[p] + r[p + 1]
        if den < 0:
            frac = 0.5 * (r[p - 1] - r[p + 1]) / den
    return float((p - L + frac) * dt)


def _rates(x: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """First differences less their mean, zero where either end is unknown (reference_lag_s)."""
    known = ok[1:] & ok[:-1]
    if known.all():
        d = np.diff(x)
        return d - d.mean()
    d = np.diff(np.where(ok, x, 0.0))
    return np.where(known, d - d[known].mean(), 0.0)


@dataclass(frozen=True)
class Tracking:
    """The metrics of the valve against one reference (the ECU's target or the demand)."""

    start_s: float
    max_deg: float
    rms_deg: float
    sseb_deg: float
    teb_deg: float
    teb_parts: dict
    edges: list
    falls: list
    samples: int

    @property
    def response_s(self) -> float:
        """Median lag at 90 % over the rising edges."""
        return response_time(self.edges)

    @property
    def rise_s(self) -> float:
        """Median response from the start of the rise (the paper's measure), a missed edge
        counted as never (inf)."""
        return _median_over_edges([e.rise_s for e in self.edges])


NO_TRACKING = Tracking(float("nan"), float("nan"), float("nan"), float("nan"), float("nan"), {}, [], [], 0)


def errors(t: np.ndarray, true_deg: np.ndarray, ref: np.ndarray, steady: np.ndarray,
           t0: float) -> tuple[float, float, float, float]:
    """RMS, MAX, SSEB, TEB of true - ref over t >= t0 (the one computation of them)."""
    sel = t >= t0
    eps = true_deg[sel] - ref[sel]
    st = steady[sel]
    return (rms_error(eps), max_error(eps), max_error(eps[st]) if st.any() else float("nan"),
            max_error(eps[~st]) if (~st).any() else float("nan"))


def tracking(t: np.ndarray, true_deg: np.ndarray, ref: np.ndarray, start_s: float | None = None) -> Tracking:
    """Every metric of the valve against one reference (see the module docstring)."""
    ok = np.isfinite(ref)
    if not ok.any():
        return NO_TRACKING
    if not ok.all():                         # the demand before the first pedal frame
        t, true_deg, ref = t[ok], true_deg[ok], ref[ok]
    t0 = scoring_start(t, ref) if start_s is None else start_s
    sel = t >= t0
    # steadiness and the levels before an edge need the reference's history: judged on the whole run
    steady_all = steady_mask(t, ref)
    steady = steady_all[sel]
    rms, mx, sb, tb = errors(t, true_deg, ref, steady_all, t0)
    ts, eps = t[sel], (true_deg - ref)[sel]
    parts = {}
    sine_like = len(ts) > 0 and steady.mean() < 0.2     # a sine test: almost nothing is flat
    found = sine_parts(ts, ref[sel]) if sine_like else []
    for n, part in enumerate(found):         # [start, end), the last one [start, end]
        m = (ts >= part.start_s) & ((ts < part.end_s) if n < len(found) - 1 else (ts <= part.end_s))
        parts[f"{part.frequency_hz:.2g} Hz"] = max_error(eps[m])
    edges = [e for e in rising_edges(t, ref, true_deg, steady_all) if e.target_cross_s >= t0]
    falls = [e for e in falling_edges(t, ref, true_deg, steady_all) if e.level_s >= t0]
    return Tracking(t0, mx, rms, sb, tb, parts, edges, falls, int(sel.sum()))


@dataclass
class Score:
    """All metrics of one run (degrees and seconds): vs the ECU's target (the first fields,
    today's keys) and vs the driver's demand (``demand``, NO_TRACKING without pedal frames)."""

    start_s: float
    max_deg: float
    rms_deg: float
    sseb_deg: float
    teb_deg: float
    teb_parts: dict
    response_s: float
    edges: list
    raw_rms_deg: float
    est_rms_deg: float
    samples: int
    demand: Tracking = NO_TRACKING
    target_lag_s: float = float("nan")   # the ECU's target behind the demand (positive: later)
    target: Tracking = NO_TRACKING

    @property
    def demand_response_s(self) -> float:
        """Response as the paper measures it: from the moment the demand starts to rise."""
        return self.demand.rise_s


def score(run, start_s: float | None = None) -> Score:
    """Score a :class:`bench.logs.RunLog` against both references (module docstring)."""
    tgt = tracking(run.t, run.true_deg, run.target_deg, start_s)
    demand = getattr(run, "demand_deg", None)
    dem = NO_TRACKING if demand is None else tracking(run.t, run.true_deg, demand, start_s)
    sel = run.t >= tgt.start_s
    raw = (run.raw_deg - run.true_deg)[sel]
    raw = raw[np.isfinite(raw)]
    est = (run.est_deg - run.true_deg)[sel]
    lag = float("nan")
    if demand is not None and math.isfinite(dem.start_s):
        w = run.t >= min(tgt.start_s, dem.start_s) - MAX_LAG_S      # the first move whole
        lag = reference_lag_s(run.t[w], demand[w], run.target_deg[w])
    return Score(tgt.start_s, tgt.max_deg, tgt.rms_deg, tgt.sseb_deg, tgt.teb_deg, tgt.teb_parts,
                 tgt.response_s, tgt.edges, rms_error(raw), rms_error(est), tgt.samples, dem, lag, tgt)
