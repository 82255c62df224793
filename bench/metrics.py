"""Tracking metrics of a run, computed from the per-step signals of its bus log.

The tracking error is eps(i) = theta(i) - theta_r(i): the true valve angle (bench truth frame)
minus the ECU's target, at each control step i (every 1 ms).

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
    half-period by more than 30 % starts a new part. Each part is reported with its frequency,
    in order (for test 2: medium, then high). Only runs whose target is flat less than 20 % of
    the time are split this way (a trapezium is not a sine).

Response time (paper section 4.3, "the rising stage")
    For each rising edge of the target (a rise from one steady level L0 to a higher one L1,
    by at least ``min_edge_deg`` = 2 deg), the response time is the lag at 90 % of the edge:
    the time at which the true angle first reaches L0 + 0.9 (L1 - L0) minus the time at which
    the target did. ``response_s`` is the median over the rising edges of a run (NaN if none).
    :func:`rising_edges` also returns each edge's levels and start, from which the bench
    computes the time-optimal limit (plant.dynamics.bang_bang_time with fraction 0.9).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

FLAT_TOL_DEG = 0.25
SETTLE_S = 0.3
MIN_EDGE_DEG = 2.0
RISE_FRACTION = 0.9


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
    state = 0
    crossings = []
    for i, v in enumerate(target_deg - mid):
        s = 1 if v > hyst else -1 if v < -hyst else 0
        if s and s != state:
            if state:
                crossings.append(i)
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
    out = []
    for idx in parts:
        if len(idx) < min_halves:
            continue
        start, end = ct[idx[0]], ct[idx[-1] + 1]
        out.append(SinePart(float(start), float(end), float(0.5 / np.median(halves[idx]))))
    return out


@dataclass(frozen=True)
class RisingEdge:
    start_s: float         # last steady sample at the low level
    low_deg: float
    high_deg: float
    target_cross_s: float  # target reaches low + 0.9 (high - low)
    true_cross_s: float    # true angle reaches it (NaN if never)

    @property
    def response_s(self) -> float:
        return self.true_cross_s - self.target_cross_s


def rising_edges(t: np.ndarray, target_deg: np.ndarray, true_deg: np.ndarray,
                 steady: np.ndarray | None = None, min_edge_deg: float = MIN_EDGE_DEG,
                 fraction: float = RISE_FRACTION) -> list[RisingEdge]:
    """Rising edges between steady levels and the 90 % crossing times of target and valve."""
    if steady is None:
        steady = steady_mask(t, target_deg)
    edges = []
    n = len(t)
    i = 0
    while i < n - 1:
        # end of a steady stretch followed by non-steady samples
        if steady[i] and not steady[i + 1]:
            j = i + 1
            while j < n and not steady[j]:
                j += 1
            if j >= n:
                break
            # the levels: medians of the target over the steady stretches before and after
            w = max(1, int(round(SETTLE_S / max(float(t[1] - t[0]), 1e-9)))) if n > 1 else 1
            low = float(np.median(target_deg[max(0, i - w):i + 1]))
            high = float(np.median(target_deg[j:j + w]))
            if high - low >= min_edge_deg:
                level = low + fraction * (high - low)
                seg = slice(i, j + 1)
                tc = np.nonzero(target_deg[seg] >= level)[0]
                vc = np.nonzero(true_deg[i:] >= level)[0]
                if len(tc):
                    edges.append(RisingEdge(float(t[i]), low, high, float(t[i + tc[0]]),
                                            float(t[i + vc[0]]) if len(vc) else float("nan")))
            i = j
        else:
            i += 1
    return edges


def response_time(edges: list[RisingEdge]) -> float:
    """Median lag at 90 % over the rising edges (NaN if there are none)."""
    r = [e.response_s for e in edges if np.isfinite(e.response_s)]
    return float(np.median(r)) if r else float("nan")


@dataclass
class Score:
    """All metrics of one run (degrees and seconds)."""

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


def score(run, start_s: float | None = None) -> Score:
    """Score a :class:`bench.logs.RunLog` (see the module docstring for each metric)."""
    t0 = scoring_start(run.t, run.target_deg) if start_s is None else start_s
    sel = run.t >= t0
    t, target, true = run.t[sel], run.target_deg[sel], run.true_deg[sel]
    eps = true - target
    # steadiness and the levels before an edge need the target's history: judged on the whole run
    steady_all = steady_mask(run.t, run.target_deg)
    steady = steady_all[sel]
    parts = {}
    sine_like = len(t) > 0 and steady.mean() < 0.2     # a sine test: almost nothing is flat
    for part in (sine_parts(t, target) if sine_like else []):
        m = (t >= part.start_s) & (t <= part.end_s)
        parts[f"{part.frequency_hz:.2g} Hz"] = max_error(eps[m])
    edges = [e for e in rising_edges(run.t, run.target_deg, run.true_deg, steady_all) if e.target_cross_s >= t0]
    raw = (run.raw_deg - run.true_deg)[sel]
    raw = raw[np.isfinite(raw)]
    est = (run.est_deg - run.true_deg)[sel]
    return Score(t0, max_error(eps), rms_error(eps), sseb(eps, steady), teb(eps, steady), parts,
                 response_time(edges), edges, rms_error(raw), rms_error(est), int(sel.sum()))
