"""Fuzzy PID with feedforward compensation (the paper's comparison controller, refs. [10, 11]).

The paper names this controller but gives neither its rules nor its gains, so this is our
design, in the style of fuzzy gain scheduling of PID controllers (Zhao, Tomizuka and Isaka,
IEEE SMC 1993): the same Mamdani machinery as the self-tuning backstepping (ecu/fuzzy.py,
triangular sets NB..PB on e and de, PS/PM/PB outputs, Eq. 37 defuzzification) schedules two
gain factors, in percent of the nominal gains:

* ``kp %`` grows with |e| (rows de, columns e: NB->PB, NS->PM, ZO->PS, PS->PM, PB->PB, the
  pattern of Table 3): a large error gets a stiff loop, a small one a soft loop;
* ``kid %`` (applied to Ki and Kd) shrinks with |e| (NB->PS, NS->PM, ZO->PB, PS->PM,
  PB->PS): integral and damping act near the target and back off during large moves, which
  also limits windup.

    u = u_ff + (kp% Kp) e + (kid% Ki) integral(e) dt - (kid% Kd) d(theta)/dt

Feedforward (the compensation the name refers to): the static torques of the model of Eq. 7
at the target, converted to volts with Ra/(n kt):

    u_ff = (Ra / (n kt)) [ ksp (theta_r - theta0) + TLH sat((theta_r - theta0)/detent_band)
                           + Fs sat(x2d / friction_band) ]

with the friction sign taken from the desired motion x2d = theta_r' - friction_sign_gain * e
(as in the backstepping's ``friction_sign = "desired"``). Derivative on the filtered
measurement; conditional-integration anti-windup as the plain PID.
"""

from __future__ import annotations

import math
from typing import Any, Mapping

from ecu.calibration import Calibration, section
from ecu.controllers.backstepping import nominal_model
from ecu.controllers.base import Controller, lowpass_coefficient
from ecu.fuzzy import FuzzyTuner, FuzzyTunerConfig
from ecu.numerics import sat

#: kp % rises with |e| (the pattern of Table 3), kid % falls with it.
KP_TABLE = (("PB", "PM", "PS", "PM", "PB"),) * 5
KID_TABLE = (("PS", "PM", "PB", "PM", "PS"),) * 5


def schedule_config(sec: Mapping[str, Any]) -> FuzzyTunerConfig:
    """The gain schedule's fuzzy system (kp %, kid %) from the [fuzzy-pid-ff] section."""
    return FuzzyTunerConfig().with_overrides({
        "e1_range_deg": float(sec["fuzzy_e_range_deg"]),
        "de1_range_deg_s": float(sec["fuzzy_de_range_deg_s"]),
        "k1_peaks": tuple(sec["fuzzy_kp_pct"]),
        "k2_peaks": tuple(sec["fuzzy_kid_pct"]),
        "k1_table": KP_TABLE,
        "k2_table": KID_TABLE,
    })


class FuzzyPidFfController(Controller):
    name = "fuzzy-pid-ff"
    sections = ("fuzzy-pid-ff",)
    live_parameters = ("kp", "ki", "kd")

    def __init__(self, cal: Calibration, dt: float):
        super().__init__(cal, dt)
        p = section(cal, self.name)
        self.kp, self.ki, self.kd = float(p["kp"]), float(p["ki"]), float(p["kd"])
        self._a = lowpass_coefficient(float(p["derivative_filter_hz"]), dt)
        self.schedule = FuzzyTuner(schedule_config(p)).gain_map().lookup
        m = nominal_model(cal)
        self.volts_per_Nm = m.Ra / (m.n * m.kt)
        self.ksp, self.TLH, self.Fs, self.theta0 = m.ksp, m.TLH, m.Fs, m.theta0
        self.detent_band = math.radians(float(p["detent_band_deg"]))
        self.friction_band = float(p["friction_band_rad_s"])
        self.friction_gain = float(p["friction_sign_gain"])
        self.integral = 0.0
        self._z_prev: float | None = None
        self._dz = 0.0

    def reset(self, angle: float) -> None:
        super().reset(angle)
        self.integral = 0.0
        self._z_prev = None
        self._dz = 0.0

    def feedforward(self, r: float, dr: float, e: float) -> float:
        """u_ff in volts: spring, limp-home offset and friction torques at the target."""
        x2d = dr + self.friction_gain * e
        return self.volts_per_Nm * (self.ksp * (r - self.theta0)
                                    + self.TLH * sat(r - self.theta0, self.detent_band)
                                    + self.Fs * sat(x2d, self.friction_band))

    def _step(self, z, r, dr, ddr, u_max):
        if self._z_prev is None:
            self._z_prev = z
        self._dz += (1.0 - self._a) * ((z - self._z_prev) / self.dt - self._dz)
        self._z_prev = z
        self.estimate, self.velocity = z, self._dz
        e = r - z
        kp_pct, kid_pct = self.schedule(e, dr - self._dz)
        self.k1, self.k2 = 0.0, 0.0
        g = self.gain_scale
        ki = self.ki * g * kid_pct * 0.01
        u = (self.feedforward(r, dr, e) + self.kp * g * kp_pct * 0.01 * e + self.integral
             - self.kd * g * kid_pct * 0.01 * self._dz)
        if -u_max < u < u_max or (u >= u_max) != (e > 0.0):
            self.integral += ki * e * self.dt
        return u
