"""Fuzzy PID with feedforward compensation (the paper's comparison controller, refs. [10, 11]).

The paper names this controller but gives neither its rules nor its gains, so this is our
design, in the style of fuzzy gain scheduling of PID controllers (Zhao, Tomizuka and Isaka,
IEEE SMC 1993): the same Mamdani machinery as the self-tuning backstepping (ecu/control/fuzzy.py,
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

with the friction sign taken from the desired motion x2d = theta_r' + friction_sign_gain * e,
e = theta_r - theta (as in the backstepping's ``friction_sign = "desired"``: x2d = theta_r' -
k1 eps1 of Eq. 18, eps1 = -e; ecu/control/kernels.py ``fuzzy_pid_step``). Derivative on the filtered
measurement; conditional-integration anti-windup as the plain PID.
"""

from __future__ import annotations

import math

from ecu.calibration import Calibration, section
from ecu.control.backstepping import nominal_model
from ecu.control.kernels import fuzzy_pid_step
from ecu.control.base import NO_MAP, KernelData, PidGains, control_record, lowpass_coefficient
from ecu.control.fuzzy import FuzzyTuner, FuzzyTunerConfig

#: kp % rises with |e| (the pattern of Table 3), kid % falls with it.
KP_TABLE = (("PB", "PM", "PS", "PM", "PB"),) * 5
KID_TABLE = (("PS", "PM", "PB", "PM", "PS"),) * 5


def schedule_config(cal: Calibration, name: str) -> FuzzyTunerConfig:
    """The gain schedule's fuzzy system (kp %, kid %) from the calibration section ``name``
    ([fuzzy-pid-ff])."""
    return FuzzyTunerConfig.from_section(name, section(cal, name), {
        "e1_range_deg": "fuzzy_e_range_deg", "de1_range_deg_s": "fuzzy_de_range_deg_s",
        "k1_peaks": "fuzzy_kp_pct", "k2_peaks": "fuzzy_kid_pct"}, k1_table=KP_TABLE, k2_table=KID_TABLE)


class FuzzyPidFfController(PidGains):
    """The fuzzy PID with feedforward: the kernel :func:`ecu.control.kernels.fuzzy_pid_step` on
    the [fuzzy-pid-ff] constants and its gain schedule's map."""

    name = "fuzzy-pid-ff"
    sections = ("fuzzy-pid-ff",)

    @classmethod
    def kernel_data(cls, cal: Calibration, dt: float, gain_map: bool = True) -> KernelData:
        p = section(cal, cls.name)
        m = nominal_model(cal)
        c = control_record(cal, cls.name, dt, kp=float(p["kp"]), ki=float(p["ki"]), kd=float(p["kd"]),
                           a=lowpass_coefficient(float(p["derivative_filter_hz"]), dt), fresh_start=1,
                           volts_per_Nm=m.Ra / (m.n * m.kt), ksp=m.ksp, TLH=m.TLH, Fs=m.Fs, theta0=m.theta0,
                           detent_band=math.radians(float(p["detent_band_deg"])),
                           friction_band=float(p["friction_band_rad_s"]),
                           friction_gain=float(p["friction_sign_gain"]))
        schedule = schedule_config(cal, cls.name)
        gmap = FuzzyTuner(schedule).gain_map().data if gain_map else NO_MAP
        return super().kernel_data(cal, dt)._replace(c=c, gmap=gmap)

    def __init__(self, cal: Calibration, dt: float):
        super().__init__(cal, dt)
        m = self.data.gmap
        self._map = (m.c, m.k1, m.k2)

    def step(self, z, r, dr, ddr, supply_V):
        g, t1, t2 = self._map
        u, self.velocity, kp_pct = fuzzy_pid_step(self.c, g, t1, t2, self.s, self.gain_scale, z, r, dr, supply_V)
        if kp_pct != kp_pct:                  # the map's grids are finite: a NaN input
            raise ValueError(f"{self.name}: gain schedule lookup at a NaN input (z {z!r}, r {r!r}, dr {dr!r})")
        self.estimate = z
        self.u = u
        return u
