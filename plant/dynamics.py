"""The paper's reduced throttle model (Eqs. 7-9) and the static and time-optimal figures
derived from it.

The reduced model treats motor, gear and valve as one rigid body (no backlash, no stops) with
the equivalent inertia J and the total damping B + n^2 kb kt / Ra. The full hybrid model is
:class:`plant.body.ThrottleBody`; with zero backlash, away from theta0, zero speed and the
stops, the two agree (tests/test_plant_physics.py checks it).

>>> from plant.params import ThrottleParams
>>> p = ThrottleParams()
>>> round(static_angle_deg(2.2, p), 2)
46.17
>>> round(1e3 * bang_bang_time(12.0, 60.0, p), 2)
68.71
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable

import numpy as np
from scipy.integrate import solve_ivp
from scipy.optimize import brentq

from plant.params import ThrottleParams

__all__ = ["dynamics", "static_angle_deg", "breakaway_voltage", "bang_bang_time", "reach_time"]

#: Armature voltage input of :func:`dynamics`: volts, a size-1 array, or a function of t.
VoltageInput = float | np.ndarray | Callable[[float], float]


def dynamics(t: float, x: np.ndarray, u: VoltageInput, params: ThrottleParams) -> np.ndarray:
    """Right-hand side of Eqs. 8-9: dx/dt for x = [theta (rad), omega (rad/s)].

    ``u`` is the armature voltage (V): a number or size-1 array held constant, or a callable
    ``u(t)`` returning one, so both ``solve_ivp(dynamics, span, x0, args=(2.2, p))`` and
    ``args=(lambda t: 2.0 + 0.5 * t, p)`` work. The known part of the lumped disturbance D is
    the airflow torque, D = -T_d / J. ``sgn`` is numpy's (sgn(0) = 0), the single-valued
    reading of Eq. 7: at omega = 0 or theta = theta0 this ODE chatters where the real valve
    sticks; use :class:`plant.body.ThrottleBody` for motion through those sets.
    """
    x = np.asarray(x, dtype=float)
    if x.shape != (2,):
        raise ValueError(f"state x must have shape (2,) = [theta, omega], got {x.shape}")
    v = np.asarray(u(t) if callable(u) else u, dtype=float)
    if v.size != 1:
        raise ValueError(f"input u must be one armature voltage, got shape {v.shape}")
    volts = float(v.reshape(()))
    p = params
    x1, x2 = float(x[0]), float(x[1])
    J = p.J
    # beta(x1, x2) = [ksp theta0 - Fs sgn(x2) - TLH sgn(x1 - theta0)] / J      (Eq. 9)
    beta = (p.ksp * p.theta0_rad - p.Fs * np.sign(x2) - p.TLH * np.sign(x1 - p.theta0_rad)) / J
    # x2' = -(ksp/J) x1 - alpha x2 + beta + b u + D,  D = -T_d / J               (Eq. 8)
    x2_dot = -(p.ksp / J) * x1 - p.alpha * x2 + beta + p.b * volts - p.airflow_torque_Nm / J
    return np.array([x2, x2_dot])


def _spring_inverse_deg(torque: float, p: ThrottleParams) -> float:
    """theta (deg) with Tsp(theta) containing ``torque`` (Eq. 4 is monotone), within the stops."""
    if torque > p.TLH:
        offset = math.degrees((torque - p.TLH) / p.ksp) if p.ksp > 0 else math.inf
    elif torque < -p.TLH:
        offset = math.degrees((torque + p.TLH) / p.ksp) if p.ksp > 0 else -math.inf
    else:
        offset = 0.0
    return min(max(p.theta0_deg + offset, p.closed_deg), p.wide_open_deg)


def static_angle_deg(voltage: float, params: ThrottleParams, approach: str = "rising") -> float:
    """Rest angle (deg) under a constant armature voltage, from the spring/friction balance.

    A valve sliding slowly (the model is overdamped) comes to rest where the drive balances
    spring plus kinetic friction against the direction of motion:

        rising:   n kt V / Ra - Td - Tsp(theta) = +Fs   (sliding up, friction pulls down)
        falling:  n kt V / Ra - Td - Tsp(theta) = -Fs   (sliding down, friction pushes up)

    with Tsp(theta) = ksp (theta - theta0) + TLH sgn(theta - theta0) (Eq. 4), whose jump at
    theta0 is the detent: if the balance falls inside [-TLH, TLH] the answer is theta0. The
    result is clipped to the stops. Once at rest the valve holds anywhere between the two
    answers; from rest at theta0 it only leaves above :func:`breakaway_voltage` (which
    includes stiction), so with stiction_ratio > 1 and a voltage between the two thresholds
    "rising" describes a valve already sliding, not one starting from rest.
    """
    if approach == "rising":
        friction = params.Fs
    elif approach == "falling":
        friction = -params.Fs
    else:
        raise ValueError(f"approach must be 'rising' or 'falling', got {approach!r}")
    drive = params.torque_per_volt * voltage - params.airflow_torque_Nm
    return _spring_inverse_deg(drive - friction, params)


def breakaway_voltage(params: ThrottleParams, direction: int = 1) -> float:
    """Smallest |V| (signed like ``direction``) that moves the valve off the theta0 detent.

    At theta0 and at rest the detent (TLH) and static friction (stiction_ratio * Fs) hold
    together: the drive must exceed TLH + r Fs, opening against +Td or closing with it.
    """
    if direction not in (1, -1):
        raise ValueError(f"direction must be +1 or -1, got {direction!r}")
    hold = params.TLH + params.breakaway_Nm
    return (direction * hold + params.airflow_torque_Nm) / params.torque_per_volt


class _Branch:
    """A monotone bang phase of the reduced model, integrated from rest at ``theta_start``.

    ``t_dir`` = +1 integrates forward in time, -1 backward (for the braking phase, from rest
    at the target). ``s`` is the direction of valve motion (+1 opening), which fixes
    sgn(omega) = s throughout. The detent sign sgn(theta - theta0) is fixed per segment and
    the integration restarts at the (single) theta0 crossing, so the solver never steps over
    a discontinuity of the right-hand side.
    """

    def __init__(self, p: ThrottleParams, volts: float, s: int, t_dir: int,
                 theta_start: float, theta_stop: float, t_max: float = 5.0) -> None:
        th0 = p.theta0_rad
        c_tot = p.B_emf + p.B
        m = s * t_dir  # sign of d(theta) along the integration variable
        self.segments: list[tuple[object, float, float, float, float]] = []
        x = np.array([theta_start, 0.0])
        t = 0.0
        sd = np.sign(theta_start - th0) or m
        drive = p.torque_per_volt * volts - p.Fs * s - p.airflow_torque_Nm
        while True:
            def rhs(_t, y, sd=sd):
                return [y[1], (drive - c_tot * y[1] - p.ksp * (y[0] - th0) - p.TLH * sd) / p.J]

            def reach(_t, y):
                return y[0] - theta_stop
            reach.terminal = True

            def cross(_t, y):
                return y[0] - th0
            cross.terminal = True

            def stall(_t, y):
                return s * y[1]
            stall.terminal = True
            stall.direction = -1

            crossing = (sd != m) and (theta_stop - th0) * m > 0  # moving towards theta0
            events = [reach, stall] + ([cross] if crossing else [])
            sol = solve_ivp(rhs, (t, t + t_dir * t_max), x, events=events, dense_output=True,
                            rtol=1e-11, atol=1e-13)
            if sol.status != 1:
                raise ValueError("bang-bang: the target is not reached at this voltage "
                                 f"(status {sol.status}: {sol.message})")
            t_end = float(sol.t[-1])
            th_a = float(sol.y[0, 0])
            if sol.t_events[1].size:
                raise ValueError("bang-bang: the valve stalls before the target at this voltage")
            if sol.t_events[0].size:
                self.segments.append((sol.sol, t, t_end, th_a, theta_stop))
                break
            self.segments.append((sol.sol, t, t_end, th_a, th0))
            x = np.array([th0, float(sol.y[1, -1])])
            t = t_end
            sd = m

    def at(self, theta: float) -> tuple[float, float]:
        """(|time| since the start, omega) where the branch passes ``theta``."""
        for sol, ta, tb, th_a, th_b in self.segments:
            if min(th_a, th_b) <= theta <= max(th_a, th_b):
                if theta == th_a:
                    tau = ta
                elif theta == th_b:
                    tau = tb
                else:
                    tau = brentq(lambda tt: sol(tt)[0] - theta, ta, tb, xtol=1e-15, rtol=1e-14)
                return abs(tau), float(sol(tau)[1])
        raise ValueError(f"theta {theta} is outside the branch")


def _full_drive(from_deg: float, to_deg: float, p: ThrottleParams, voltage: float | None,
                fraction: float | None) -> tuple[float, float, float, int]:
    """The checks shared by :func:`bang_bang_time` and :func:`reach_time`: (Vmax, from and to in
    rad, the direction of motion); ValueError for an angle outside the stops, a voltage <= 0, a
    fraction outside [0, 1], or a drive that cannot break the valve away at the start."""
    for name, value in (("from_deg", from_deg), ("to_deg", to_deg)):
        if not p.closed_deg <= value <= p.wide_open_deg:
            raise ValueError(f"{name}={value} is outside the stops "
                             f"[{p.closed_deg}, {p.wide_open_deg}]")
    vmax = p.max_voltage if voltage is None else float(voltage)
    if not vmax > 0.0:
        raise ValueError(f"voltage must be > 0, got {vmax}")
    th_a, th_b = math.radians(from_deg), math.radians(to_deg)
    if fraction is not None and not 0.0 <= fraction <= 1.0:
        raise ValueError(f"fraction must be in [0, 1], got {fraction}")
    s = 1 if th_b > th_a else -1
    if th_a == th_b:
        return vmax, th_a, th_b, s
    th0 = p.theta0_rad
    # breakaway from rest at th_a: drive beyond spring (detent set-valued at theta0) + stiction
    load = p.ksp * (th_a - th0) + p.airflow_torque_Nm
    if th_a != th0:
        load += p.TLH * math.copysign(1.0, th_a - th0)
    else:
        load += s * p.TLH                     # leaving theta0 the detent resists, either way
    if s * (p.torque_per_volt * s * vmax - load) <= p.breakaway_Nm:
        raise ValueError(f"bang-bang: {vmax} V cannot break the valve away at {from_deg} deg")
    return vmax, th_a, th_b, s


@functools.lru_cache(maxsize=4096)
def reach_time(from_deg: float, to_deg: float, params: ThrottleParams, fraction: float = 1.0,
               voltage: float | None = None) -> float:
    """Minimum time (s) for the reduced model (Eq. 7), from rest at ``from_deg``, to first reach
    ``from + fraction * (to - from)``, |u| <= Vmax (default duty_limit * supply_V).

    The limit of a rise-time measure such as the 90 % crossing: reaching a level first does not
    require arriving there at rest, so the fastest motion is full drive all the way (in the phase
    plane, at every angle of a monotone motion full drive gives the largest acceleration for a
    given speed, so its speed is the largest at every angle). It equals :func:`bang_bang_time`
    with ``fraction`` while the rest-to-rest motion switches to braking after that level (rises
    of more than about 10 deg at 90 %), and is shorter on smaller ones (by about 0.25 ms on
    2-3 deg), where the rest-to-rest motion brakes before it. Same checks as bang_bang_time.
    """
    p = params
    vmax, th_a, th_b, s = _full_drive(from_deg, to_deg, p, voltage, fraction)
    if th_a == th_b:
        return 0.0
    th_c = th_a + fraction * (th_b - th_a)
    return _Branch(p, s * vmax, s, +1, th_a, th_b).at(th_c)[0]


@functools.lru_cache(maxsize=4096)     # (pure: every run of a test on one plant asks the same edges)
def bang_bang_time(from_deg: float, to_deg: float, params: ThrottleParams,
                   voltage: float | None = None, fraction: float | None = None) -> float:
    """Minimum time (s) to move the reduced model (Eq. 7) from rest to rest, |u| <= Vmax.

    With ``fraction`` (0..1): the time at which that time-optimal motion passes
    ``from + fraction * (to - from)`` (the limit of a settling measure, such as the closing
    move's 98 %; the limit of a first crossing is :func:`reach_time`, which does not brake).

    Vmax defaults to duty_limit * supply_V. The reduced model is second order with real
    poles (here about -0.43 and -97 1/s), and while the valve moves one way its Coulomb and
    spring offsets are fixed piecewise constants, so the time-optimal control is bang-bang
    with one switch (Feldbaum): full drive towards the target, then full reverse to arrive at
    rest. Computed in the phase plane with scipy: the accelerating trajectory is integrated
    forward from (theta_from, 0) with u = +-Vmax and the braking one backward in time from
    (theta_to, 0) with u = -+Vmax; the switch is where they cross (omega equal at the same
    theta, found with brentq), and the answer is the forward time to it plus the backward
    time from it. Stops are not part of the reduced model; both angles must lie within them.
    The valve must break away at the start (drive > spring + stiction); else ValueError.
    """
    p = params
    vmax, th_a, th_b, s = _full_drive(from_deg, to_deg, p, voltage, fraction)
    if th_a == th_b:
        return 0.0
    accel = _Branch(p, s * vmax, s, +1, th_a, th_b)
    brake = _Branch(p, -s * vmax, s, -1, th_b, th_a)

    def mismatch(theta: float) -> float:
        return s * (accel.at(theta)[1] - brake.at(theta)[1])

    th_switch = brentq(mismatch, th_a, th_b, xtol=1e-14, rtol=1e-13)
    total = accel.at(th_switch)[0] + brake.at(th_switch)[0]
    if fraction is None:
        return total
    # when the time-optimal motion passes from + fraction (to - from)
    th_c = th_a + fraction * (th_b - th_a)
    if s * (th_c - th_switch) <= 0:
        return accel.at(th_c)[0]
    return total - brake.at(th_c)[0]
