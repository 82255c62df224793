"""From sensor voltages to the controller's inputs: valve angle, target angle and its derivatives.

All outputs are in radians (SI inside the maths); the calibration is in volts and degrees.

Throttle position: track 1 rises from ``tps_low_V`` at the closed stop to ``tps_high_V`` wide
open, track 2 falls over the same span (dbc/etc.dbc). Each track gives an angle; the raw
measurement the controllers see is their mean (the plausibility checks that compare them belong
to the safety monitor).

Target: the pedal position p (0..1, from track 1) maps linearly to ``p * pedal_full_deg``,
clamped to ``[target_min_deg, target_max_deg]``. Pedal frames arrive every pedal period T (the
DBC's GenMsgCycleTime of ETC_PEDAL, 2 ms) while the controller runs every millisecond, and the
model-based controllers need the target's first and second derivatives (Eq. 24 feeds theta_r'
and theta_r'' forward), so the target is reconstructed from the samples
(``pedal_interpolation``):

``bspline`` (default)
    the uniform cubic B-spline through the last four samples P0..P3, on the segment between
    P1 and P2 while P3 is the newest::

        B(s)   = [(1-s)^3 P0 + (3s^3 - 6s^2 + 4) P1 + (-3s^3 + 3s^2 + 3s + 1) P2 + s^3 P3] / 6
        B'(s)  = [-3(1-s)^2 P0 + (9s^2 - 12s) P1 + (-9s^2 + 6s + 3) P2 + 3s^2 P3] / (6 T)
        B''(s) = [(1-s) P0 + (3s - 2) P1 + (1 - 3s) P2 + s P3] / T^2,   s in (0, 1]

    B, B' and B'' are continuous, flats stay flat and ramps straight (the spline reproduces
    linear data exactly), corners are rounded without overshoot (convex hull). On a ramp B is
    the demand 2T - dt late (3 ms at T = 2 ms: the newest sample is used from the step it
    arrives in). That lag is taken back with a lead h (``target_lead_s``), the second-order
    Taylor step of the spline::

        theta_r   = B + h B' + h^2/2 B''
        theta_r'  = B' + h B''
        theta_r'' = B''

    each a sum of continuous terms, so continuous; on a ramp (B'' = 0) theta_r is the demand
    2T - dt - h late. h trades lag against overshoot at a corner (the lead carries the ramp on
    for a moment) and against pedal noise (h B'' amplifies the samples' differences). Measured
    with the plant's pedal noise (2 mV RMS per track, 12-bit ADC) and ``--scenario test1/test2``
    (docs/target.md): h = 1.5 ms gives 1.5 ms lag on the ramps and 1.3 ms on the sines
    (cross-correlation of the rates), no overshoot without noise and about the noise's own
    excursion with it.
``linear``
    the first-order hold: linear interpolation from the previous sample to the newest over one
    period (one period late), r' the segment slope, r'' = 0; no lead.

Why 2 ms and a short lead, not 10 ms and a long one: a corner of the demand is known only
when the first sample after it arrives, up to T later. A target that lags the demand by L on
the ramps has run V (T - L) past the corner by then (V the ramp rate, up to 150 deg/s on test
1): T <= 2 ms is what keeps both the lag (<= 2 ms) and the corner overshoot (<= 0.2 deg)
within bounds. ETC_PEDAL at 2 ms costs 5.25 % of the bus (worst-case stuffing) against 1.05 %
at 10 ms; ETC_PLANT_TRUTH lost its velocity signal to pay for it (``etc-bench busload``).

If the next sample is late the target holds (the lead terms frozen at s = 1, r' = r'' = 0).
``reference_derivatives = false`` feeds r' = r'' = 0 (the paper's Remark 5 choice for the
trapezium).
"""

from __future__ import annotations

import math
from typing import Any, Mapping


def track_angles(closed: float, low_V: float, high_V: float, rad_per_V: float, v1: float,
                 v2: float) -> tuple[float, float]:
    """The angle (rad) each track indicates: track 1 rising from ``low_V`` at ``closed``, track
    2 falling from ``high_V``, ``rad_per_V`` each (TpsDecoder.angles; compiled in ecu.fast)."""
    return closed + (v1 - low_V) * rad_per_V, closed + (high_V - v2) * rad_per_V


def mean_track_angle(closed: float, low_V: float, high_V: float, rad_per_V: float, v1: float,
                     v2: float) -> float:
    """The raw measurement (rad): the mean of the angles of track 1 (rising from ``low_V`` at
    ``closed``) and track 2 (falling from ``high_V``), ``rad_per_V`` each. Plain arithmetic:
    TpsDecoder.angle, and compiled in ecu.fast.tps_angle."""
    return closed + ((v1 - low_V) + (high_V - v2)) * 0.5 * rad_per_V


def tps_measurement(use1: bool, use2: bool, a1: float, a2: float, mean: float) -> tuple[float, int]:
    """The step's measurement from the TPS tracks the safety monitor uses: both, ``mean`` (the
    raw measurement, :func:`mean_track_angle`); one, its angle; none, NaN (no measurement).
    Returns (z, tracks): tracks 3, 1, 2 or 0. Plain arithmetic: SafetyMonitor.tps_frame, and
    compiled in ecu.fast.ecu_step."""
    if use1 and use2:
        return mean, 3
    if use1:
        return a1, 1
    if use2:
        return a2, 2
    return math.nan, 0


class TpsDecoder:
    """TPS voltages to valve angle (rad), per the calibration's [sensing] section."""

    def __init__(self, sensing: Mapping[str, Any]):
        low, high = float(sensing["tps_low_V"]), float(sensing["tps_high_V"])
        closed, wot = float(sensing["closed_deg"]), float(sensing["wide_open_deg"])
        if high <= low or wot <= closed:
            raise ValueError("sensing: tps_high_V > tps_low_V and wide_open_deg > closed_deg required")
        self._low, self._high = low, high
        self._closed = math.radians(closed)
        self._rad_per_V = math.radians(wot - closed) / (high - low)

    def angles(self, v1: float, v2: float) -> tuple[float, float]:
        """The angle (rad) each track indicates."""
        return track_angles(self._closed, self._low, self._high, self._rad_per_V, v1, v2)

    def angle(self, v1: float, v2: float) -> float:
        """The raw measurement: the mean of the two track angles (rad)."""
        return mean_track_angle(self._closed, self._low, self._high, self._rad_per_V, v1, v2)


def pedal_sample(p, angle: float, target: float, linear: bool) -> None:
    """A pedal sample's target angle into ``p``, the last four samples, oldest first (a list
    in the node, an array in the sweeps): shifted in, or in the linear mode the segment from
    where the target is now (so it stays continuous if a sample is early) to the sample."""
    if linear:
        p[2] = target
        p[3] = angle
    else:
        p[0] = p[1]
        p[1] = p[2]
        p[2] = p[3]
        p[3] = angle


def target_at(p, since: int, n: float, T: float, lead_s: float, linear: bool,
              derivatives: bool) -> tuple[float, float, float]:
    """The target ``since`` control steps after the last sample, ``n`` steps per pedal period
    ``T``: (theta_r, theta_r', theta_r''), the derivatives 0 without ``derivatives`` or once the
    next sample is late (the target holds at the segment's end). The B-spline is the led one of
    the module docstring at s in (0, 1], h = ``lead_s``. Plain arithmetic on ``p``, so numba
    compiles it for the sweeps (ecu.fast.target_series)."""
    if since > n:                              # the next sample is late: hold
        s, moving = 1.0, False
    else:
        s, moving = since / n, True
    if linear:
        a, b = p[2], p[3]
        target = a + (b - a) * s
        d1, d2 = (b - a) / T, 0.0
    else:
        p0, p1, p2, p3, h = p[0], p[1], p[2], p[3], lead_s
        u = 1.0 - s
        s2 = s * s
        s3 = s2 * s
        b = (u * u * u * p0 + (3.0 * s3 - 6.0 * s2 + 4.0) * p1
             + (-3.0 * s3 + 3.0 * s2 + 3.0 * s + 1.0) * p2 + s3 * p3) / 6.0
        d1 = (-3.0 * u * u * p0 + (9.0 * s2 - 12.0 * s) * p1 + (-9.0 * s2 + 6.0 * s + 3.0) * p2
              + 3.0 * s2 * p3) / (6.0 * T)
        d2 = (u * p0 + (3.0 * s - 2.0) * p1 + (1.0 - 3.0 * s) * p2 + s * p3) / (T * T)
        target, d1 = b + h * d1 + 0.5 * h * h * d2, d1 + h * d2
    if moving and derivatives:
        return target, d1, d2
    return target, 0.0, 0.0


class PedalTarget:
    """Pedal samples (every ``period_s``) to a 1 kHz target angle with its derivatives (see
    the module doc).

    >>> pt = PedalTarget({"pedal_full_deg": 90.0, "target_min_deg": 0.0, "target_max_deg": 90.0,
    ...                   "reference_derivatives": True, "pedal_interpolation": "linear"},
    ...                  dt=0.001, period_s=0.01)
    >>> pt.pedal(0.2); pt.pedal(0.3)   # two samples: 18 deg then 27 deg
    >>> [round(math.degrees(pt.step()[0]), 2) for _ in range(3)]
    [18.9, 19.8, 20.7]
    """

    MODES = ("bspline", "linear")

    def __init__(self, sensing: Mapping[str, Any], dt: float, period_s: float):
        self._full = math.radians(float(sensing["pedal_full_deg"]))
        self._min = math.radians(float(sensing["target_min_deg"]))
        self._max = math.radians(float(sensing["target_max_deg"]))
        period = float(period_s)
        if period < dt:
            raise ValueError("the pedal period must be at least the control period")
        self.mode = str(sensing.get("pedal_interpolation", "bspline"))
        if self.mode not in self.MODES:
            raise ValueError(f"sensing.pedal_interpolation must be one of {', '.join(self.MODES)}")
        self.lead_s = float(sensing.get("target_lead_s", 0.0)) if self.mode == "bspline" else 0.0
        if not 0.0 <= self.lead_s <= 2.0 * period:
            raise ValueError(f"sensing.target_lead_s must be in [0, {2.0 * period:g}] s (two pedal periods)")
        self._n = period / dt                 # control steps per pedal sample
        self._T = period
        self._derivs = bool(sensing["reference_derivatives"])
        self._linear = self.mode == "linear"
        self._p: list[float] = []             # the last four samples, oldest first
        self._since = 0
        self.target = self._min

    @property
    def valid(self) -> bool:
        """True once a pedal sample has arrived."""
        return bool(self._p)

    def pedal(self, position: float) -> None:
        """A new pedal sample (0 released .. 1 fully pressed)."""
        angle = min(self._max, max(self._min, position * self._full))
        p = self._p
        if not p:
            p.extend((angle,) * 4)
            self.target = angle
        else:
            pedal_sample(p, angle, self.target, self._linear)
        self._since = 0

    def step(self) -> tuple[float, float, float]:
        """Advance one control period; returns (theta_r, theta_r', theta_r'') in rad, rad/s, rad/s^2."""
        p = self._p
        if not p:
            return self.target, 0.0, 0.0
        self._since += 1
        out = target_at(p, self._since, self._n, self._T, self.lead_s, self._linear, self._derivs)
        self.target = out[0]
        return out
