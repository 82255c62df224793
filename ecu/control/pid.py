"""PID control, the paper's simplest comparison controller (section 4).

    e = theta_r - theta
    u = kp e + ki integral(e) dt - kd d(theta)/dt

The derivative acts on the measurement (no derivative kick on target steps) through a
first-order low-pass at ``derivative_filter_hz``; the integral uses conditional integration
(it stops integrating while the output is saturated in the direction of the error), the
anti-windup every controller here has.
"""

from __future__ import annotations

from ecu.calibration import Calibration
from ecu.control.kernels import pid_step
from ecu.control.base import KernelData, PidGains, control_record, lowpass_coefficient, params


class PidController(PidGains):
    """The PID law: the kernel :func:`ecu.control.kernels.pid_step` on the [pid] constants."""

    name = "pid"
    sections = ("pid",)

    @classmethod
    def kernel_data(cls, cal: Calibration, dt: float, gain_map: bool = True) -> KernelData:
        p = params(cal, "pid", ("kp", "ki", "kd", "derivative_filter_hz"))
        c = control_record(cal, cls.name, dt, kp=float(p["kp"]), ki=float(p["ki"]), kd=float(p["kd"]),
                           a=lowpass_coefficient(float(p["derivative_filter_hz"]), dt), fresh_start=1)
        return super().kernel_data(cal, dt)._replace(c=c)

    def step(self, z, r, dr, ddr, supply_V):
        u, self.velocity = pid_step(self.c, self.s, self.gain_scale, z, r, supply_V)
        self.estimate = z
        self.u = u
        return u
