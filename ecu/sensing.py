"""From sensor voltages to the controller's inputs: valve angle, target angle and its derivatives.

All outputs are in radians (SI inside the maths); the calibration is in volts and degrees.

Throttle position: track 1 rises from ``tps_low_V`` at the closed stop to ``tps_high_V`` wide
open, track 2 falls over the same span (dbc/etc.dbc). Each track gives an angle; the raw
measurement the controllers see is their mean (the plausibility checks that compare them belong
to the safety monitor).

Target: the pedal position p (0..1, from track 1) maps linearly to ``p * pedal_full_deg``,
clamped to ``[target_min_deg, target_max_deg]``. Pedal frames arrive every ``pedal_period_s``
(10 ms) while the controller runs every millisecond, so the target is the first-order hold of the
pedal samples: linear interpolation from the previous sample to the newest one over one pedal
period, i.e. the samples delayed by one period. Ramps are reproduced exactly (one period late),
the target is continuous, and its slope is the reference derivative theta_r' that the model-based
controllers take (paper Remark 5 takes the derivatives of the trapezium as 0; set
``reference_derivatives = false`` for that). theta_r'' of a piecewise-linear target is zero.
"""

from __future__ import annotations

import math
from typing import Any, Mapping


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
        return (self._closed + (v1 - self._low) * self._rad_per_V,
                self._closed + (self._high - v2) * self._rad_per_V)

    def angle(self, v1: float, v2: float) -> float:
        """The raw measurement: the mean of the two track angles (rad)."""
        return self._closed + ((v1 - self._low) + (self._high - v2)) * 0.5 * self._rad_per_V


class PedalTarget:
    """Pedal samples (10 ms) to a 1 kHz target angle with slope, by first-order hold.

    >>> pt = PedalTarget({"pedal_full_deg": 90.0, "target_min_deg": 0.0, "target_max_deg": 90.0,
    ...                   "pedal_period_s": 0.01, "reference_derivatives": True}, dt=0.001)
    >>> pt.pedal(0.2); pt.pedal(0.3)   # two samples: 18 deg then 27 deg
    >>> [round(math.degrees(pt.step()[0]), 2) for _ in range(3)]
    [18.9, 19.8, 20.7]
    """

    def __init__(self, sensing: Mapping[str, Any], dt: float):
        self._full = math.radians(float(sensing["pedal_full_deg"]))
        self._min = math.radians(float(sensing["target_min_deg"]))
        self._max = math.radians(float(sensing["target_max_deg"]))
        period = float(sensing["pedal_period_s"])
        if period < dt:
            raise ValueError("sensing.pedal_period_s must be at least the control period")
        self._steps_per_sample = period / dt
        self._dt = dt
        self._derivs = bool(sensing["reference_derivatives"])
        self._prev: float | None = None
        self._last: float | None = None
        self._since = 0
        self.target = self._min

    @property
    def valid(self) -> bool:
        """True once a pedal sample has arrived."""
        return self._last is not None

    def pedal(self, position: float) -> None:
        """A new pedal sample (0 released .. 1 fully pressed)."""
        angle = min(self._max, max(self._min, position * self._full))
        if self._last is None:
            self.target = angle
        # restart the interpolation from where the target is now, so it stays continuous
        self._prev = self.target
        self._last = angle
        self._since = 0

    def step(self) -> tuple[float, float, float]:
        """Advance one control period; returns (theta_r, theta_r', theta_r'') in rad, rad/s, rad/s^2."""
        if self._last is None:
            return self.target, 0.0, 0.0
        self._since += 1
        n = self._steps_per_sample
        if self._since >= n:
            self.target = self._last
            slope = 0.0
        else:
            slope = (self._last - self._prev) / (n * self._dt)
            self.target = self._prev + (self._last - self._prev) * (self._since / n)
        return self.target, (slope if self._derivs else 0.0), 0.0
