"""The throttle body as a hybrid (nonsmooth) mechanical system, integrated by time-stepping.

Coordinates are valve-side throughout (SI): the valve angle ``theta`` and speed ``omega``; the
motor angle ``phi = theta_m / n`` and speed ``nu = theta_m' / n``, so the motor rotor inertia
and damping appear reflected through the gear (``J1 = n^2 Jm``, ``B1 = n^2 Bm + ...``).
The gear gap is ``delta = phi - theta``, confined to ``[-g, g]`` with ``g = backlash / 2``.

Model (paper Eqs. 1-6, inductance neglected as in the paper):

    motor  J1 nu'    = Tm - B1 nu - Tc                             Eqs. 1-2 through the gear
           Tm        = n kt V / Ra,   B1 = n^2 Bm + n^2 kb kt / Ra  (EMF term only if enabled;
                     Eq. 2's -kt kb theta_m' / Ra moved into the damping)
    valve  J2 omega' = Tc - B2 omega - Tsp(theta) - Tf - Td        Eq. 3
           Tsp       = ksp (theta - theta0) + TLH Sgn(theta - theta0)     Eq. 4 (set-valued)
           Tf        = Fs Sgn(omega), |Tf| <= r Fs while stuck             Eq. 5 (set-valued)
    gear   Tc >= 0 if delta = +g,  Tc <= 0 if delta = -g,  Tc = 0 inside   Eq. 6 (unilateral)
    stops  closed <= theta <= wide_open, reaction only on contact, impact law
           omega+ = -e omega-
    with J1 + J2 = J and B1 + B2 = B + n^2 kb kt / Ra, so for zero backlash and the gear in
    contact the two bodies are one and the model is exactly the paper's Eq. 7.

Here ``Sgn`` is the set-valued sign (Sgn(0) = [-1, 1]); ``r`` is ``stiction_ratio``.

Time-stepping (Moreau-Jean / Stewart-Trinkle style, first order). Per substep h, from the
state (theta, omega, delta, nu) at the start of the step, the new velocities w = omega+,
nu+ solve

    M1 nu+ = J1 nu + h Tm - P                                    M1 = J1 + h B1
    M2 w   = J2 omega - h ksp (theta - theta0) - h Td + P - R    M2 = J2 + h B2
    R  in  h Fb Sgn(w) + h TLH Sgn(theta + h w - theta0) + N_[closed, wide_open](theta + h w)
    P  in  N_[-g, g](delta + h (nu+ - w))

and the positions follow, theta+ = theta + h w, delta+ = delta + h (nu+ - w) (semi-implicit
Euler). Viscous terms are implicit (in M1, M2), the spring's linear part is explicit, and
every set-valued law is implicit, evaluated at the *end-of-step* velocity or position:

- Coulomb friction (Eq. 5) at w: the valve sticks (w = 0 exactly) whenever the impulse needed
  to hold it is within h Fb. Fb is the breakaway torque r Fs if the valve was at rest at the
  start of the step, else the kinetic Fs; if a stuck valve breaks away, the step is solved
  again with Fs (so stiction r > 1 gives a true breakaway jump). This is the implicit Euler
  treatment of Filippov sign laws, which is chattering-free (Acary and Brogliato 2010).
- Limp-home detent (Eq. 4's TLH Sgn(theta - theta0)) at the end-of-step position, i.e. at
  w = w* = (theta0 - theta)/h: a valve arriving slowly is caught exactly at theta0 and held
  by up to TLH (plus friction), while a fast one passes through with the torque flipping.
- Stops at the end-of-step position: w is confined to [(closed - theta)/h, (open - theta)/h]
  (a velocity-level normal cone), so the valve can never pass a stop; landing on one is an
  impact: the post-impact speed is set to -e times the speed at the start of the step
  (Newton's law; e = 0 stops it dead), for the valve and, if the gear is pressing it into
  the stop, for the motor too: Moreau's multi-contact law with an inelastic gear makes the
  engaged train rebound (or stop) as one body.
- Gear contact (Eq. 6) at the end-of-step gap: contact happens exactly when the free motion
  would close the gap, and then nu+ - w = (+-g - delta)/h, which lands the gap on +-g: an
  inelastic impact spread over one substep (P is internal, so J1 nu + J2 omega is conserved
  while the relative speed is lost). A persisting contact needs P of the right sign at
  every substep, so separation happens as soon as the motor stops pushing.

How the small complementarity problem is decided. With the stops, detent and friction all
acting on the valve, R(w) is a maximal monotone graph, so "M w + R(w) contains y" has exactly
one solution for any mass M > 0: it is piecewise linear in y with at most two interior
breakpoints (w = 0 and w = w*) and two walls; :func:`solve_valve` walks them. The gear impulse P
enters the valve with a plus and the motor with a minus, so the gap rate nu+ - w decreases
strictly with P. Hence: solve the valve alone (P = 0); if the gap stays in [-g, g] that is the
answer (gear open); if it would exceed +g the answer has P > 0 and delta+ = +g, i.e. both
bodies move together with nu+ = w + (g - delta)/h, which is the same scalar problem with
M = M1 + M2 and y = y_valve + M1 (nu_free - (g - delta)/h); symmetrically for -g. The sign of
the needed impulse (of P and of R) thereby decides engaged/open, stuck/sliding, caught at
the detent or not, and at a stop or not, with no tolerances. With stiction (r > 1) the
friction graph is not monotone; the memory rule above (solve with r Fs, re-solve with Fs if
that slides) selects the solution. Positions are set exactly onto theta0, a stop or +-g when
the solution lands there, so a valve at rest has speed exactly 0 (in the substep that lands
on theta0 the speed is that substep's mean, (theta0 - theta)/h; from the next it is 0).

H-bridge (Eq. 2's u): V = clip(duty, -duty_limit, duty_limit) * supply_V while enabled. With
``enable=False`` all switches are open: no motor torque and no back-EMF damping (free-wheel
diode conduction above the supply is not modelled). With ``pwm_ripple`` each PWM period is an
on-part (|duty| of the period at sign(duty) * supply_V) and an off-part (0 V with the armature
shorted, so back-EMF braking continues), each integrated in its own equal substeps; the PWM
phase carries over from one ``advance`` call to the next.

Code. The maths above is written once, as kernels over plain data with named fields (dbc/jit.py
compiles them): :func:`integrate` (equal substeps at a constant armature voltage) with
:func:`solve_valve`, and :func:`advance` (the averaged bridge, and the mean armature current);
their state is a 1-element structured array of :data:`BODY_STATE` ``(theta, omega, gap, nu)``
and their constants one of :data:`BODY_CONSTANTS`, which :func:`body_constants` derives from a
:class:`~plant.params.ThrottleParams` (the valve-side split of Eqs. 7-9, the bridge's torque and
back-EMF, the bounds of the set-valued laws). :class:`ThrottleBody` is the node's thin wrapper:
it validates, keeps the supply, the PWM phase and the current, and cuts the PWM ripple mode into
its on and off parts, each one :func:`integrate` call; the sweeps' compiled closed loop
(bench/fastpath.py) calls :func:`advance` on its own state and constants.

>>> from plant.params import ThrottleParams
>>> body = ThrottleBody(ThrottleParams(), angle_deg=30.0)
>>> body.advance(0.0, 2.0, enable=False)
>>> round(body.angle_deg, 9), body.velocity_rad_s
(12.0, 0.0)
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from dbc.jit import drop_stale, kernel
from plant.params import ThrottleParams

__all__ = ["BodyState", "ThrottleBody", "BODY_CONSTANTS", "BODY_STATE", "body_constants",
           "rest_state", "solve_valve", "integrate", "advance"]

_EPS_SEGMENT_S = 1e-12

#: The kernels' constants (valve side, SI; one record, :func:`body_constants`).
BODY_CONSTANTS = np.dtype([
    ("theta0", "f8"),            # limp-home angle (rad)
    ("closed", "f8"),            # the stops (rad)
    ("wide_open", "f8"),
    ("g", "f8"),                 # half the backlash: the gap stays in [-g, g] (rad)
    ("J1", "f8"),                # n^2 Jm, the motor's rotor at the valve (kg m^2)
    ("J2", "f8"),                # Jg, valve plate and shaft (kg m^2)
    ("B1_mech", "f8"),           # n^2 Bm (N m s/rad)
    ("B_emf", "f8"),             # n^2 kb kt / Ra, while the bridge is on (N m s/rad)
    ("B2", "f8"),                # Bt = B - n^2 Bm (N m s/rad)
    ("torque_per_volt", "f8"),   # n kt / Ra (N m/V)
    ("emf_per_rad_s", "f8"),     # n kb, back-EMF per valve-side rad/s of the motor (V s/rad)
    ("Ra", "f8"),                # armature resistance (ohm)
    ("ksp", "f8"),               # spring rate (N m/rad), Eq. 4
    ("TLH", "f8"),               # limp-home offset torque (N m), Eq. 4
    ("Fs", "f8"),                # Coulomb (kinetic) friction (N m), Eq. 5
    ("Fb", "f8"),                # breakaway friction stiction_ratio * Fs (N m)
    ("Td", "f8"),                # airflow torque (N m), Eq. 3
    ("restitution", "f8"),       # e of the impact law at the stops
    ("duty_limit", "f8"),        # largest |duty| the bridge applies
    ("supply_V", "f8"),          # the unit's nominal supply (advance takes the actual one)
    ("substep_s", "f8"),         # largest integration substep
])

#: The state the kernels integrate (valve side, SI; one record): valve angle and speed, gear
#: gap phi - theta, motor speed referred to the valve.
BODY_STATE = np.dtype([("theta", "f8"), ("omega", "f8"), ("gap", "f8"), ("nu", "f8")])


def body_constants(params: ThrottleParams) -> np.ndarray:
    """The kernels' constants of ``params``: a 1-element array of :data:`BODY_CONSTANTS`."""
    p = params
    values = {
        "theta0": p.theta0_rad, "closed": p.closed_rad, "wide_open": p.wide_open_rad,
        "g": 0.5 * p.backlash_rad, "J1": p.J_motor, "J2": p.J_valve, "B1_mech": p.B_motor,
        "B_emf": p.B_emf, "B2": p.B_valve, "torque_per_volt": p.torque_per_volt,
        "emf_per_rad_s": p.n * p.kb, "Ra": p.Ra, "ksp": p.ksp, "TLH": p.TLH, "Fs": p.Fs,
        "Fb": p.breakaway_Nm, "Td": p.airflow_torque_Nm, "restitution": p.stop_restitution,
        "duty_limit": p.duty_limit, "supply_V": p.supply_V, "substep_s": p.substep_s,
    }
    c = np.zeros(1, BODY_CONSTANTS)
    c[0] = tuple(float(values[name]) for name in BODY_CONSTANTS.names)
    return c


def rest_state(params: ThrottleParams, angle_deg: float | None = None) -> np.ndarray:
    """A body at rest at ``angle_deg`` (default theta0) with the motor centred in the backlash:
    a 1-element array of :data:`BODY_STATE`."""
    s = np.zeros(1, BODY_STATE)
    s[0] = (params.theta0_rad if angle_deg is None else math.radians(angle_deg), 0.0, 0.0, 0.0)
    return s


class BodyState(NamedTuple):
    """Everything ``advance`` depends on, for :meth:`ThrottleBody.restore`."""

    theta_rad: float
    omega_rad_s: float
    gap_rad: float  # phi - theta, in [-backlash/2, backlash/2]
    nu_rad_s: float  # motor speed referred to the valve side
    pwm_phase_s: float
    current_A: float


# --- the kernels ------------------------------------------------------------------------
@kernel
def solve_valve(y, M, a, c, p, lo, hi):
    """The unique w with  M w + a Sgn(w) + c Sgn(w - p) + N_[lo, hi](w)  containing y.

    M > 0 is the (damped) mass, a = h Fb the friction impulse bound, c = h TLH the detent
    impulse bound, p = w* the speed that ends the step on theta0, [lo, hi] the speeds that
    keep the valve between the stops (lo <= 0 <= hi and lo <= p <= hi). The left side is
    monotone in w: left of both breakpoints it is M w - a - c, it jumps by 2a at w = 0 and
    by 2c at w = p, so the walk below returns a breakpoint itself when y falls in its jump
    (stick / caught at the detent), and the clip onto [lo, hi] is the stop reaction. The
    returned value *is* 0.0, p, lo or hi in those cases, which the caller uses to snap.
    """
    if p >= 0.0:
        p1, a1, p2, a2 = 0.0, a, p, c
    else:
        p1, a1, p2, a2 = p, c, 0.0, a
    t = y + a1 + a2
    if t <= M * p1:
        w = t / M
    elif y <= M * p1 + a1 - a2:
        w = p1
    else:
        t = y - a1 + a2
        if t <= M * p2:
            w = t / M
        elif y <= M * p2 + a1 + a2:
            w = p2
        else:
            w = (y - a1 - a2) / M
    if w <= lo:
        return lo
    if w >= hi:
        return hi
    return w


@kernel
def integrate(s, c, volts, enabled, duration_s):
    """The hot loop: ceil(duration_s / substep_s) equal substeps at the constant armature
    voltage ``volts`` (the module docstring's scheme); updates the state ``s`` in place.
    ``enabled``: the bridge is on (motor torque and back-EMF damping), else all switches open."""
    k = c[0]
    nsub = math.ceil(duration_s / k["substep_s"] - 1e-9)
    if nsub < 1:
        nsub = 1
    h = duration_s / nsub
    # per-substep constants: implicit viscous terms in the masses, impulse bounds over h
    B1 = k["B1_mech"] + (k["B_emf"] if enabled else 0.0)
    J1, J2 = k["J1"], k["J2"]
    M1 = J1 + h * B1
    M2 = J2 + h * k["B2"]
    ih = 1.0 / h
    M = M1 + M2
    iM1 = 1.0 / M1
    hk = h * k["ksp"]
    hTd = h * k["Td"]
    aF = h * k["Fs"]
    aB = h * k["Fb"]
    aT = h * k["TLH"]
    hTm = h * k["torque_per_volt"] * volts if enabled else 0.0
    th0, thc, tho, g, e = k["theta0"], k["closed"], k["wide_open"], k["g"], k["restitution"]
    st = s[0]
    th, om, gap, nu = st["theta"], st["omega"], st["gap"], st["nu"]
    for _ in range(nsub):
        # free motor speed: M1 nu_f = J1 nu + h Tm (implicit damping, Eqs. 1-2)
        nf = (J1 * nu + hTm) * iM1
        # valve impulse without the set-valued laws (Eq. 3, spring's linear part explicit)
        yv = J2 * om - hk * (th - th0) - hTd
        ws = (th0 - th) * ih       # speed that ends the step on theta0 (detent, Eq. 4)
        lo = (thc - th) * ih       # speeds that keep the valve between the stops
        hi = (tho - th) * ih
        a = aB if om == 0.0 else aF  # breakaway bound if at rest (Eq. 5, stiction)
        while True:
            w = solve_valve(yv, M2, a, aT, ws, lo, hi)  # gear open: P = 0
            gn = gap + h * (nf - w)
            if gn > g:                             # gear closes at +g: P > 0
                wc = (g - gap) * ih
                w = solve_valve(yv + M1 * (nf - wc), M, a, aT, ws, lo, hi)
                nun = w + wc
                gn = g
            elif gn < -g:                          # gear closes at -g: P < 0
                wc = (-g - gap) * ih
                w = solve_valve(yv + M1 * (nf - wc), M, a, aT, ws, lo, hi)
                nun = w + wc
                gn = -g
            else:
                nun = nf
            if w == 0.0 or a == aF:
                break
            a = aF                                 # broke away: slide on kinetic Fs
        # positions (semi-implicit Euler), snapped onto a breakpoint the solve landed on
        if w == ws:
            th = th0
        elif w == lo:
            if th != thc:                      # new impact on the closed stop
                w = -e * (om if om < 0.0 else 0.0)
                if gn == -g:                   # gear pressing: the train rebounds
                    nun = w
            th = thc
        elif w == hi:
            if th != tho:                      # new impact on the wide-open stop
                w = -e * (om if om > 0.0 else 0.0)
                if gn == g:
                    nun = w
            th = tho
        else:
            th += h * w
        om = w
        nu = nun
        gap = gn
    st["theta"] = th
    st["omega"] = om
    st["gap"] = gap
    st["nu"] = nu


@kernel
def bridge_duty(c, duty):
    """The duty the H-bridge applies: ``duty`` (-1..1) within +-duty_limit."""
    lim = c[0]["duty_limit"]
    return lim if duty > lim else (-lim if duty < -lim else duty)


@kernel
def advance(s, c, duty, supply_V, duration_s, enable):
    """Integrate ``s`` for ``duration_s`` holding the bridge command ``duty`` (-1..1) on the
    averaged bridge, V = bridge_duty(duty) * supply_V while ``enable``, else all switches open.
    Returns the armature current averaged over the call, i = (V - kb n nu) / Ra (Eq. 2 with
    inductance neglected), exact from the motor's net rotation (0 with the bridge off; NaN for
    an empty interval, which leaves ``s`` as it is)."""
    if duration_s == 0.0:
        return math.nan
    if not enable:
        integrate(s, c, 0.0, False, duration_s)
        return 0.0
    k = c[0]
    st = s[0]
    volts = bridge_duty(c, duty) * supply_V
    phi0 = st["theta"] + st["gap"]
    integrate(s, c, volts, True, duration_s)
    return (volts - k["emf_per_rad_s"] * (st["theta"] + st["gap"] - phi0) / duration_s) / k["Ra"]


# numba's cache key leaves out the compile options (dbc/jit.py)
KERNELS = (solve_valve, integrate, bridge_duty, advance)   # this module's cached kernels
drop_stale(KERNELS, (__file__,), "body")


# --- the node's wrapper -----------------------------------------------------------------
class ThrottleBody:
    """The throttle body's mechanics: motor, gear with backlash, spring, friction, stops.

    ``ThrottleBody(params, angle_deg=None)`` starts at rest at ``angle_deg`` (default the
    limp-home angle theta0) with the motor centred in the backlash. ``advance(duty, duration_s,
    enable=True)`` integrates. ``supply_V`` may be changed between calls (supply sag).
    ``constants`` and ``kernel_state`` are the kernels' records (read them, do not write).
    """

    def __init__(self, params: ThrottleParams, angle_deg: float | None = None) -> None:
        self.params = params
        self.supply_V = float(params.supply_V)
        self.constants = body_constants(params)
        c = self.constants[0].item()
        consts = dict(zip(BODY_CONSTANTS.names, c))
        self._closed, self._open, self._g = consts["closed"], consts["wide_open"], consts["g"]
        self._emf_per_rad_s, self._Ra = consts["emf_per_rad_s"], consts["Ra"]
        self._period = params.pwm_period_s
        self._ripple = params.pwm_ripple
        self.kernel_state = rest_state(params, angle_deg)
        s = self.kernel_state
        # named views of the state's fields, for cheap reads (.item(0) is a Python float)
        self._theta, self._omega, self._gap, self._nu = s["theta"], s["omega"], s["gap"], s["nu"]
        self._phase = 0.0
        self._current = 0.0
        self.restore(BodyState(*s.item(0), 0.0, 0.0))

    # --- state ------------------------------------------------------------------------
    @property
    def state(self) -> BodyState:
        return BodyState(self._theta.item(0), self._omega.item(0), self._gap.item(0),
                         self._nu.item(0), self._phase, self._current)

    @state.setter
    def state(self, value: BodyState) -> None:
        self.restore(value)

    def restore(self, state: tuple[float, ...]) -> None:
        """Set the state from a :class:`BodyState` (or a plain 6-tuple) taken by ``state``."""
        if len(state) != len(BodyState._fields):
            raise ValueError(f"a body state has {len(BodyState._fields)} fields "
                             f"{BodyState._fields}, got {len(state)}")
        th, om, gap, nu, phase, current = (float(v) for v in state)
        if not all(math.isfinite(v) for v in (th, om, gap, nu, phase, current)):
            raise ValueError(f"body state must be finite, got {tuple(state)}")
        if not self._closed <= th <= self._open:
            raise ValueError(f"valve angle {math.degrees(th):.6g} deg is outside the stops "
                             f"[{self.params.closed_deg}, {self.params.wide_open_deg}]")
        if abs(gap) > self._g * (1.0 + 1e-12):
            raise ValueError(f"gear gap {gap:.3g} rad exceeds half the backlash ({self._g:.3g})")
        self.kernel_state[0] = (th, om, max(-self._g, min(self._g, gap)), nu)
        self._phase = phase % self._period
        self._current = current

    @property
    def angle_rad(self) -> float:
        return self._theta.item(0)

    @property
    def angle_deg(self) -> float:
        return math.degrees(self._theta.item(0))

    @property
    def velocity_rad_s(self) -> float:
        return self._omega.item(0)

    @property
    def motor_angle_rad(self) -> float:
        """Motor angle referred to the valve side, phi = theta_m / n (rad)."""
        return self._theta.item(0) + self._gap.item(0)

    @property
    def motor_velocity_rad_s(self) -> float:
        """Motor speed referred to the valve side, nu = theta_m' / n (rad/s)."""
        return self._nu.item(0)

    @property
    def gap_rad(self) -> float:
        """Gear gap phi - theta, in [-backlash/2, +backlash/2]."""
        return self._gap.item(0)

    @property
    def motor_current_A(self) -> float:
        """Armature current averaged over the last ``advance`` call (0 with the bridge off).

        i = (V - kb n nu) / Ra (Eq. 2 with inductance neglected); its mean over the call is
        exact from the mean voltage and the motor's net rotation during the call.
        """
        return self._current

    # --- integration ------------------------------------------------------------------
    def advance(self, duty: float, duration_s: float, enable: bool = True) -> None:
        """Integrate for ``duration_s`` holding the bridge command ``duty`` (-1..1).

        Averaged bridge: ceil(duration_s / substep_s) equal substeps at the mean voltage
        (:func:`advance`). With ``pwm_ripple`` the interval is cut at the PWM edges and each
        piece gets its own equal substeps (:func:`integrate`).
        """
        if not duration_s >= 0.0:
            raise ValueError(f"duration_s must be >= 0, got {duration_s}")
        if duty != duty:
            raise ValueError("duty is NaN")
        if duration_s == 0.0:
            return
        duty, duration_s, enable = float(duty), float(duration_s), bool(enable)
        if enable and self._ripple:
            phi0 = self.motor_angle_rad
            volts_time = self._integrate_pwm(bridge_duty(self.constants, duty), duration_s)
            self._current = (volts_time - self._emf_per_rad_s
                             * (self.motor_angle_rad - phi0)) / (duration_s * self._Ra)
        else:
            self._current = advance(self.kernel_state, self.constants, duty, float(self.supply_V),
                                    duration_s, enable)
            self._phase = (self._phase + duration_s) % self._period

    def _integrate_pwm(self, d: float, duration_s: float) -> float:
        """Ripple mode: on-part at sign(d)*supply, off-part at 0 V shorted. Returns int V dt."""
        period = self._period
        on_len = abs(d) * period
        v_on = math.copysign(float(self.supply_V), d)
        phase = self._phase
        left = duration_s
        volts_time = 0.0
        while left > _EPS_SEGMENT_S:
            if phase < on_len:
                seg = min(on_len - phase, left)
                volts = v_on
            else:
                seg = min(period - phase, left)
                volts = 0.0
            if seg > _EPS_SEGMENT_S:
                integrate(self.kernel_state, self.constants, volts, True, seg)
                volts_time += volts * seg
            left -= seg
            phase += seg
            if phase >= period - _EPS_SEGMENT_S:
                phase = 0.0
        self._phase = phase
        return volts_time
