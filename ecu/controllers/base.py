"""The controller interface: a pure object stepped once per control period (no bus, no clock)."""

from __future__ import annotations

import math
from typing import Any, ClassVar, Mapping

from ecu.calibration import Calibration, section


class Controller:
    """Base class. ``step`` takes the raw measured angle and the reference and returns volts.

    Subclasses set ``name`` and implement ``_step``; the base class owns the supply-voltage
    saturation (|u| <= duty_limit * supply_V) that every controller shares.
    """

    name: ClassVar[str] = ""
    #: The calibration sections the controller is built from (besides model, sensing, actuator).
    sections: ClassVar[tuple[str, ...]] = ()
    #: Keys of its own section that it reads from an attribute of that name every step, so a
    #: calibration write can set them in place (the others rebuild the controller).
    live_parameters: ClassVar[tuple[str, ...]] = ()
    #: The gains times this factor (1: as calibrated); the fault injection ``gain-scale``.
    gain_scale: float = 1.0

    def __init__(self, cal: Calibration, dt: float):
        self.dt = float(dt)
        self.duty_limit = float(section(cal, "actuator")["duty_limit"])
        #: How many of the target's derivatives the law gets: 2 (theta_r' and theta_r''), 1
        #: (theta_r' only, theta_r'' = 0: the paper's Remark 5 on the trapezium) or 0, from the
        #: section's ``reference_feedforward`` = "both" / "first" / "none"; [sensing]
        #: reference_derivatives = false still zeroes both for every controller
        self.reference_derivatives = reference_derivative_count(section(cal, self.name)["reference_feedforward"])
        self.estimate = 0.0      # the angle (rad) the law used: filter estimate or raw
        self.velocity = 0.0      # the velocity (rad/s) the law used, where it uses one
        self.k1 = 0.0            # backstepping gains in use (0 where the law has none)
        self.k2 = 0.0
        self.u = 0.0             # last output, volts (after saturation)

    def reset(self, angle: float) -> None:
        """Start from rest at ``angle`` (rad)."""
        self.estimate = angle
        self.velocity = 0.0
        self.u = 0.0

    def step(self, z: float, r: float, dr: float, ddr: float, supply_V: float) -> float:
        """One control step: measurement z (rad), reference r, r', r'' -> armature voltage (V)."""
        u_max = self.duty_limit * supply_V
        if self.reference_derivatives < 2:
            ddr = 0.0
            if self.reference_derivatives < 1:
                dr = 0.0
        u = self._step(z, r, dr, ddr, u_max)
        if u > u_max:
            u = u_max
        elif u < -u_max:
            u = -u_max
        self.u = u
        return u

    def _step(self, z: float, r: float, dr: float, ddr: float, u_max: float) -> float:
        raise NotImplementedError


#: ``reference_feedforward`` settings and how many of theta_r', theta_r'' each passes
REFERENCE_FEEDFORWARD = {"both": 2, "first": 1, "none": 0}


def reference_derivative_count(value: str) -> int:
    """2, 1 or 0 for a ``reference_feedforward`` of "both", "first" or "none"."""
    try:
        return REFERENCE_FEEDFORWARD[value]
    except KeyError:
        raise ValueError(f"reference_feedforward must be one of {', '.join(REFERENCE_FEEDFORWARD)}, got {value!r}") from None


def lowpass_coefficient(cutoff_hz: float, dt: float) -> float:
    """Pole of a first-order low-pass discretised exactly: y += (1 - a) (x - y), a = exp(-2 pi f dt)."""
    return math.exp(-2.0 * math.pi * cutoff_hz * dt) if cutoff_hz > 0 else 0.0


def params(cal: Calibration, name: str, keys: tuple[str, ...]) -> Mapping[str, Any]:
    sec = section(cal, name)
    missing = [k for k in keys if k not in sec]
    if missing:
        raise ValueError(f"calibration [{name}] lacks {', '.join(missing)}")
    return sec
