"""The ECU's nominal model of the throttle body: the paper's Eqs. (8)-(9) with Table 1's values.

The ECU never imports the plant: what it knows of the throttle body is this model, whose numbers
come from its calibration file (``ecu/calibration.toml``, section ``[model]``). The plant may
differ from it (production spread, robustness sweeps), exactly as a real throttle differs from
the data sheet a controller was designed with.

State space (Eq. 9), x1 = theta, x2 = theta' (rad, rad/s):

    x1' = x2
    x2' = -(ksp / J) x1 - alpha x2 + beta(x1, x2) + b u + D

    J     = equivalent total inertia (Table 1 gives it directly)
    B     = equivalent total damping (Table 1 gives it directly)
    alpha = (n^2 kb kt / Ra + B) / J
    beta  = [ksp theta0 - Fs sgn(x2) - TLH sgn(x1 - theta0)] / J
    b     = n kt / (J Ra)

Table 1's units for ksp (N m/rad) and TLH (N m) are corrected as in EQUATIONS.md.

>>> m = NominalModel()
>>> round(m.alpha, 1), round(m.b, 1)
(97.6, 158.4)
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace


@dataclass(frozen=True)
class NominalModel:
    """Table 1 of the paper (SI units; ``theta0_deg`` in degrees as printed)."""

    kt: float = 0.0185        # N m / A, motor torque constant
    kb: float = 0.0285        # V s / rad, back-EMF constant
    Ra: float = 1.15          # ohm, armature resistance
    ksp: float = 0.087        # N m / rad, limp-home spring rate (Table 1 misprints N m s/rad)
    theta0_deg: float = 12.0  # deg, limp-home (default) opening
    TLH: float = 0.396        # N m, limp-home spring offset torque (Table 1 misprints N m/A)
    Fs: float = 0.284         # N m, Coulomb friction
    n: float = 20.68          # gear ratio
    J: float = 0.0021         # kg m^2, equivalent total inertia at the valve
    B: float = 0.0088         # N m s / rad, equivalent total damping at the valve

    def __post_init__(self):
        for f in fields(self):
            value = getattr(self, f.name)
            if not math.isfinite(value) or (f.name != "theta0_deg" and value <= 0.0):
                raise ValueError(f"model parameter {f.name} must be a positive finite number, got {value}")

    @property
    def theta0(self) -> float:
        """Limp-home angle in rad."""
        return math.radians(self.theta0_deg)

    @property
    def alpha(self) -> float:
        """alpha = (n^2 kb kt / Ra + B) / J, 1/s (Eq. 9)."""
        return (self.n ** 2 * self.kb * self.kt / self.Ra + self.B) / self.J

    @property
    def b(self) -> float:
        """b = n kt / (J Ra), rad/s^2 per volt (Eq. 9)."""
        return self.n * self.kt / (self.J * self.Ra)

    @property
    def spring_rate(self) -> float:
        """ksp / J, 1/s^2 (Eq. 9)."""
        return self.ksp / self.J

    def beta(self, x1: float, x2: float) -> float:
        """beta(x1, x2) = [ksp theta0 - Fs sgn(x2) - TLH sgn(x1 - theta0)] / J (Eq. 9), rad/s^2."""
        s2 = float(x2 > 0.0) - float(x2 < 0.0)
        s1 = float(x1 > self.theta0) - float(x1 < self.theta0)
        return (self.ksp * self.theta0 - self.Fs * s2 - self.TLH * s1) / self.J

    def with_overrides(self, values: dict) -> "NominalModel":
        names = {f.name for f in fields(self)}
        unknown = sorted(set(values) - names)
        if unknown:
            raise ValueError(f"unknown model parameter(s) {', '.join(unknown)}; valid: {', '.join(sorted(names))}")
        return replace(self, **{k: float(v) for k, v in values.items()})
