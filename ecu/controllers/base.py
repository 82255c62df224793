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
    #: The gains times this factor (1: as calibrated); the fault injection ``gain-scale``.
    gain_scale: float = 1.0

    def __init__(self, cal: Calibration, dt: float):
        self.dt = float(dt)
        self.duty_limit = float(section(cal, "actuator")["duty_limit"])
        #: False: the law gets theta_r' = theta_r'' = 0 (the paper's Remark 5), whatever the
        #: target reconstruction provides ([sensing] reference_derivatives still applies to all)
        self.reference_derivatives = bool(section(cal, self.name).get("reference_derivatives", True))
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
        if not self.reference_derivatives:
            dr = ddr = 0.0
        u = self._step(z, r, dr, ddr, u_max)
        if u > u_max:
            u = u_max
        elif u < -u_max:
            u = -u_max
        self.u = u
        return u

    def _step(self, z: float, r: float, dr: float, ddr: float, u_max: float) -> float:
        raise NotImplementedError


def lowpass_coefficient(cutoff_hz: float, dt: float) -> float:
    """Pole of a first-order low-pass discretised exactly: y += (1 - a) (x - y), a = exp(-2 pi f dt)."""
    return math.exp(-2.0 * math.pi * cutoff_hz * dt) if cutoff_hz > 0 else 0.0


def params(cal: Calibration, name: str, keys: tuple[str, ...]) -> Mapping[str, Any]:
    sec = section(cal, name)
    missing = [k for k in keys if k not in sec]
    if missing:
        raise ValueError(f"calibration [{name}] lacks {', '.join(missing)}")
    return sec
