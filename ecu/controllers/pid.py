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
from ecu.controllers.base import Controller, lowpass_coefficient, params


class PidController(Controller):
    name = "pid"
    sections = ("pid",)
    live_parameters = ("kp", "ki", "kd")

    def __init__(self, cal: Calibration, dt: float):
        super().__init__(cal, dt)
        p = params(cal, "pid", ("kp", "ki", "kd", "derivative_filter_hz"))
        self.kp, self.ki, self.kd = float(p["kp"]), float(p["ki"]), float(p["kd"])
        self._a = lowpass_coefficient(float(p["derivative_filter_hz"]), dt)
        self.integral = 0.0
        self._z_prev: float | None = None
        self._dz = 0.0

    def reset(self, angle: float) -> None:
        super().reset(angle)
        self.integral = 0.0
        self._z_prev = None
        self._dz = 0.0

    def _step(self, z, r, dr, ddr, u_max):
        if self._z_prev is None:
            self._z_prev = z
        # first-order filtered derivative of the measurement
        self._dz += (1.0 - self._a) * ((z - self._z_prev) / self.dt - self._dz)
        self._z_prev = z
        self.estimate, self.velocity = z, self._dz
        e = r - z
        g = self.gain_scale
        u = self.kp * g * e + self.integral - self.kd * g * self._dz
        # conditional integration: integrate unless saturated and the error pushes further out
        if -u_max < u < u_max or (u >= u_max) != (e > 0.0):
            self.integral += self.ki * g * e * self.dt
        return u
