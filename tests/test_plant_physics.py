"""Physics of the throttle body: plant.params, plant.body, plant.dynamics.

Every expected value here is independent of the code under test: hand arithmetic from Table 1
(written out in the test), closed-form solutions, or scipy integrations of right-hand sides
written in this file.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.optimize import brentq

from plant.body import ThrottleBody
from plant.dynamics import bang_bang_time, breakaway_voltage, dynamics, static_angle_deg
from plant.params import ThrottleParams

# Table 1 (SI, misprints fixed) - written out here, not taken from ThrottleParams.
KT, KB, RA, N = 0.0185, 0.0285, 1.15, 20.68
KSP, THETA0, TLH, FS = 0.087, math.radians(12.0), 0.396, 0.284
J, B = 0.0021, 0.0088
TORQUE_PER_V = N * KT / RA             # 0.33270 N m/V
B_EMF = N * N * KB * KT / RA           # 0.19597 N m s/rad
GAP = math.radians(0.3) / 2            # default half backlash

P = ThrottleParams()


def with_(**changes) -> ThrottleParams:
    return dataclasses.replace(P, **changes)


def run(body: ThrottleBody, duty: float, seconds: float, dt: float = 1e-3,
        enable: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Advance in chunks of dt; return angle and speed after each chunk."""
    steps = int(round(seconds / dt))
    theta, omega = np.empty(steps), np.empty(steps)
    for i in range(steps):
        body.advance(duty, dt, enable=enable)
        theta[i], omega[i] = body.angle_rad, body.velocity_rad_s
    return theta, omega


# --- parameters -------------------------------------------------------------------------

def test_defaults_are_table_1_with_units_fixed():
    assert (P.kt, P.kb, P.Ra, P.n) == (KT, KB, RA, N)
    assert (P.ksp, P.theta0_deg, P.TLH, P.Fs, P.J, P.B) == (KSP, 12.0, TLH, FS, J, B)
    # derived figures quoted in EQUATIONS.md
    assert P.torque_per_volt == pytest.approx(0.3327, abs=1e-4)
    assert P.B_emf == pytest.approx(0.196, abs=1e-3)
    assert P.alpha == pytest.approx(97.6, abs=0.05)
    # the split: J1 + J2 = J, reflected rotor inertia 0.8 J is a 3.9e-6 kg m^2 rotor
    assert P.J_motor + P.J_valve == pytest.approx(J)
    assert P.Jm_rotor == pytest.approx(0.8 * 0.0021 / 20.68 ** 2)
    assert 3.8e-6 < P.Jm_rotor < 4.0e-6
    assert P.B_motor + P.B_valve == pytest.approx(B)


def test_with_overrides_parses_cli_strings_and_mappings():
    q = P.with_overrides(["backlash_deg=0.5", "pwm_ripple=true", " Fs = 0.3 "])
    assert (q.backlash_deg, q.pwm_ripple, q.Fs) == (0.5, True, 0.3)
    assert P.with_overrides({"supply_V": "13.5", "pwm_ripple": "off"}).supply_V == 13.5
    assert P.with_overrides({}) == P
    assert P.backlash_deg == 0.3  # frozen original untouched


@pytest.mark.parametrize("overrides, fragment", [
    (["nope=1"], "unknown plant parameter 'nope'; valid: kt, kb"),
    (["Fs=abc"], "bad value for plant parameter Fs"),
    (["pwm_ripple=maybe"], "bad value for plant parameter pwm_ripple"),
    (["backlash_deg"], "NAME=VALUE"),
    ({"J": -1.0}, "J must be > 0"),
    ({"substep_s": 2e-4}, "substep_s must be <="),
    # (1e-12: 1e9 substeps a tick, the plant hung at its first tick, deaf to --peer-timeout;
    # pwm_hz 1e12 with pwm_ripple alike, 1e9 PWM edges a tick in Python)
    ({"substep_s": 1e-12}, "substep_s must be >= 1e-07 s"),
    ({"pwm_hz": 1e12}, "pwm_hz must be <= 1e+06 Hz"),
    ({"motor_inertia_share": 1.0}, "motor_inertia_share"),
    ({"stiction_ratio": 0.9}, "stiction_ratio"),
    ({"theta0_deg": 95.0}, "outside the stops"),
])
def test_with_overrides_rejects_bad_input(overrides, fragment):
    with pytest.raises(ValueError) as info:
        P.with_overrides(overrides)
    assert fragment in str(info.value)
    assert "\n" not in str(info.value)


# --- unpowered return to limp-home, no chattering ---------------------------------------

@pytest.mark.parametrize("enable", [False, True], ids=["bridge-off", "duty0-shorted"])
@pytest.mark.parametrize("start_deg", [5.0, 30.0, 60.0, 85.0])
def test_unpowered_valve_returns_to_theta0_and_rests(start_deg, enable):
    body = ThrottleBody(P, angle_deg=start_deg)
    run(body, 0.0, 2.5, enable=enable)
    # last 0.5 s sampled at every substep: exactly at theta0, speed exactly 0
    theta, omega = run(body, 0.0, 0.5, dt=1e-4, enable=enable)
    assert np.max(np.abs(theta - THETA0)) < 1e-12
    assert np.all(omega == 0.0)
    assert np.count_nonzero(np.diff(np.sign(omega))) == 0


@pytest.mark.parametrize("backlash_deg, enable", [(0.0, False), (0.3, False), (0.3, True)])
def test_unpowered_return_chatters_nowhere(backlash_deg, enable):
    """The whole return from 85 deg, every substep: the speed changes sign only at real
    swings (a handful; bridge off the train is underdamped, zeta = B / (2 sqrt(ksp J)) =
    0.33, and the low-damped motor knocks the valve about inside the backlash), never from
    substep to substep, and once the valve is at rest it stays at rest."""
    body = ThrottleBody(with_(backlash_deg=backlash_deg), angle_deg=85.0)
    _, omega = run(body, 0.0, 3.0, dt=1e-4, enable=enable)
    moving = omega[omega != 0.0]
    flips = np.count_nonzero(np.diff(np.sign(moving)))
    assert 1 <= flips <= 15          # a chattering scheme flips thousands of times
    last_moving = np.flatnonzero(omega)[-1]
    assert last_moving < 0.7 * omega.size
    assert np.all(omega[last_moving + 1:] == 0.0)


# --- the stops --------------------------------------------------------------------------

@pytest.mark.parametrize("duty, stop_deg", [(1.0, 90.0), (-1.0, 0.0)])
def test_stops_hold_under_full_duty(duty, stop_deg):
    body = ThrottleBody(P)
    theta, omega = run(body, duty, 1.0, dt=1e-4)
    stop = math.radians(stop_deg)
    assert np.all(theta <= math.radians(90.0)) and np.all(theta >= 0.0)
    assert theta[-1] == stop
    assert np.all(theta[-5000:] == stop) and np.all(omega[-5000:] == 0.0)


def test_stop_with_restitution_bounces_but_never_passes():
    q = with_(stop_restitution=0.5)
    body = ThrottleBody(q, angle_deg=80.0)
    body.restore((math.radians(80.0), 20.0, 0.0, 20.0, 0.0, 0.0))  # flying at 20 rad/s
    theta, omega = run(body, 0.0, 3.0, dt=1e-4, enable=False)
    assert np.all(theta <= math.radians(90.0)) and np.all(theta >= 0.0)
    first_hit = int(np.argmax(theta == math.radians(90.0)))
    # Newton: the (engaged) train leaves with half its speed at the start of that substep
    assert omega[first_hit] == pytest.approx(-0.5 * omega[first_hit - 1])
    assert theta[-1] == pytest.approx(THETA0, abs=1e-12)  # and still returns to limp-home


def test_engaged_train_rebounds_as_one_body():
    body = ThrottleBody(with_(stop_restitution=0.5))
    body.restore((math.radians(89.9), 10.0, GAP, 10.0, 0.0, 0.0))  # motor pushing, 10 rad/s
    while body.angle_rad < math.radians(90.0):
        before = body.velocity_rad_s
        body.advance(0.5, 1e-4)
    assert body.velocity_rad_s == pytest.approx(-0.5 * before)
    assert body.motor_velocity_rad_s == body.velocity_rad_s


# --- static balance ---------------------------------------------------------------------

def test_steady_angle_rising_matches_hand_balance():
    # V = 2.2 V from rest at theta0: n kt V / Ra = 20.68 * 0.0185 * 2.2 / 1.15 = 0.73192 N m,
    # which beats the detent plus friction (0.396 + 0.284 = 0.680 N m) by 0.05192 N m, so the
    # valve slides up until ksp (theta - theta0) = 0.05192: theta - theta0 = 0.5968 rad.
    drive = 20.68 * 0.0185 * 2.2 / 1.15
    expected = 12.0 + math.degrees((drive - 0.396 - 0.284) / 0.087)
    assert expected == pytest.approx(46.17, abs=0.01)
    body = ThrottleBody(P)
    # overdamped: slow pole ksp / (B + B_emf) = 0.087 / 0.2048 = 0.42 1/s (2.4 s): 30 s
    # leaves exp(-12.6) * 0.6 rad = 2e-6 rad.
    theta, omega = run(body, 2.2 / 12.0, 30.0, dt=1e-2)
    assert math.degrees(theta[-1]) == pytest.approx(expected, abs=1e-3)
    assert np.all(np.diff(theta[10:]) >= 0.0)  # approached from below
    assert static_angle_deg(2.2, P, "rising") == pytest.approx(expected, abs=1e-9)


def test_steady_angle_falling_matches_hand_balance():
    # V = 0.5 V, sliding down from 85 deg: friction now helps the motor, so the valve stops
    # where ksp (theta - theta0) + TLH = n kt V / Ra + Fs:
    # 0.087 (theta - theta0) = 0.16635 + 0.284 - 0.396 = 0.05435 -> theta - theta0 = 0.6247.
    drive = 20.68 * 0.0185 * 0.5 / 1.15
    expected = 12.0 + math.degrees((drive + 0.284 - 0.396) / 0.087)
    body = ThrottleBody(P, angle_deg=85.0)
    theta, _ = run(body, 0.5 / 12.0, 30.0, dt=1e-2)
    assert math.degrees(theta[-1]) == pytest.approx(expected, abs=1e-3)
    assert static_angle_deg(0.5, P, "falling") == pytest.approx(expected, abs=1e-9)


def test_below_breakaway_the_valve_stays_at_theta0():
    # breakaway at theta0: (TLH + Fs) / (n kt / Ra) = 0.680 / 0.33270 = 2.0439 V
    assert breakaway_voltage(P) == pytest.approx(0.680 / (20.68 * 0.0185 / 1.15), rel=1e-12)
    for volts in (2.0, -2.0):
        body = ThrottleBody(with_(backlash_deg=0.0))
        theta, omega = run(body, volts / 12.0, 1.0, dt=1e-4)
        assert np.all(theta == THETA0) and np.all(omega == 0.0)
    # with backlash, from the gear already in contact (no impact)
    body = ThrottleBody(P)
    body.restore((THETA0, 0.0, GAP, 0.0, 0.0, 0.0))
    theta, omega = run(body, 2.0 / 12.0, 1.0, dt=1e-4)
    assert np.all(theta == THETA0) and np.all(omega == 0.0)
    assert static_angle_deg(2.0, P, "rising") == static_angle_deg(0.0, P, "falling") == 12.0
    with pytest.raises(ValueError):
        static_angle_deg(2.0, P, "sideways")
    # and just above breakaway it does leave
    body = ThrottleBody(with_(backlash_deg=0.0))
    theta, _ = run(body, 2.1 / 12.0, 0.2)
    assert theta[-1] > THETA0 + 1e-3


def test_stiction_holds_until_breakaway():
    q = with_(stiction_ratio=1.3, backlash_deg=0.0)
    # at theta0 the hold is TLH + 1.3 Fs = 0.396 + 0.3692 = 0.7652 N m -> 2.2999 V
    hold_V = (0.396 + 1.3 * 0.284) / (20.68 * 0.0185 / 1.15)
    for volts, moves in ((hold_V - 0.01, False), (hold_V + 0.01, True)):
        body = ThrottleBody(q)
        theta, _ = run(body, volts / 12.0, 0.2, dt=1e-4)
        assert bool(theta[-1] > THETA0 + 1e-3) is moves


# --- backlash ---------------------------------------------------------------------------

@pytest.mark.parametrize("backlash_deg", [0.3, 0.6])
def test_backlash_is_a_dead_band_while_the_valve_is_held(backlash_deg):
    """The detent holds the valve (TLH + Fs = 0.68 N m); a tiny motor torque (duty 0.0015:
    0.006 N m) walks the motor across the gear gap and back, the valve staying put."""
    body = ThrottleBody(with_(backlash_deg=backlash_deg))
    width = math.radians(backlash_deg)
    phi = []
    for duty in (0.0015, -0.0015, 0.0015, -0.0015):
        theta, _ = run(body, duty, 0.5)
        # a rigid inelastic gear impact on a detent-held valve moves it by ~(J1 nu)^2 /
        # (2 J 0.68) ~ 1e-6 rad at most; this integrator absorbs it within a substep
        assert np.max(np.abs(theta - THETA0)) < 1e-6
        phi.append(body.motor_angle_rad)
    assert phi[0] - phi[1] == pytest.approx(width, abs=1e-12)
    assert phi[2] - phi[1] == pytest.approx(width, abs=1e-12)
    assert phi[2] - phi[3] == pytest.approx(width, abs=1e-12)
    assert phi[0] - THETA0 == pytest.approx(width / 2, abs=1e-12)


def test_backlash_zero_keeps_motor_locked_to_valve():
    body = ThrottleBody(with_(backlash_deg=0.0), angle_deg=40.0)
    for duty in (0.3, -0.2, 0.0, 0.25):
        body.advance(duty, 0.05)
        assert body.motor_angle_rad == body.angle_rad


# --- numerics ---------------------------------------------------------------------------

def _step_response(substep: float, **changes) -> np.ndarray:
    body = ThrottleBody(with_(substep_s=substep, **changes))
    theta, _ = run(body, 0.3, 0.2)
    return theta


def test_integration_converges_first_order():
    """Step duty 0.3 (3.6 V) from rest at theta0, 0.2 s (reaches ~38 deg)."""
    # zero backlash: only the breakaway is nonsmooth; changes halve with the substep
    steps = [_step_response(h, backlash_deg=0.0) for h in (1e-4, 5e-5, 2.5e-5)]
    d1 = np.max(np.abs(steps[0] - steps[1]))
    d2 = np.max(np.abs(steps[1] - steps[2]))
    assert math.degrees(d1) < 0.005
    assert 1.7 < d1 / d2 < 2.3
    # with backlash the gear impact lands on a substep boundary: the error is still O(h) but
    # with a sawtooth constant, so bound it rather than expect a clean ratio of 2
    steps = [_step_response(h) for h in (1e-4, 5e-5, 2.5e-5, 1.25e-5)]
    for h, a, b in zip((1e-4, 5e-5, 2.5e-5), steps, steps[1:]):
        assert math.degrees(np.max(np.abs(a - b))) < 0.03 * h / 1e-4 + 1e-6
    assert math.degrees(np.max(np.abs(steps[0] - steps[-1]))) < 0.03


def test_smooth_regime_matches_scipy_reduced_model():
    """Backlash 0, rising from 20 deg at 2.35 V (rest angle 79 deg): monotone, away from
    theta0 and the stops, so the hybrid model is Eq. 7 and must follow solve_ivp."""
    q = with_(backlash_deg=0.0)
    body = ThrottleBody(q, angle_deg=20.0)
    theta, omega = run(body, 2.35 / 12.0, 1.0)
    assert np.all(omega > 0.0) and theta[-1] < math.radians(85.0)
    t = np.arange(1, 1001) * 1e-3
    ref = solve_ivp(dynamics, (0.0, 1.0), [math.radians(20.0), 0.0], args=(2.35, q),
                    t_eval=t, rtol=1e-10, atol=1e-12)
    assert ref.status == 0
    assert math.degrees(np.max(np.abs(ref.y[0] - theta))) < 0.002


def test_unpowered_linear_oscillator_matches_closed_form():
    """Fs = TLH = 0, backlash 0, bridge off: J theta'' + B theta' + ksp (theta - theta0) = 0,
    released at rest from 40 deg: underdamped with sigma = B / 2J, wd = sqrt(ksp/J - sigma^2)."""
    q = with_(Fs=0.0, TLH=0.0, backlash_deg=0.0)
    body = ThrottleBody(q, angle_deg=40.0)
    theta, _ = run(body, 0.0, 2.0, enable=False)
    t = np.arange(1, 2001) * 1e-3
    sigma = B / (2 * J)
    wd = math.sqrt(KSP / J - sigma ** 2)
    amp = math.radians(40.0) - THETA0
    ref = THETA0 + amp * np.exp(-sigma * t) * (np.cos(wd * t) + sigma / wd * np.sin(wd * t))
    assert ref.min() > 0.0  # the first swing stays off the closed stop (2.5 deg)
    assert math.degrees(np.max(np.abs(ref - theta))) < 0.01


# --- reduced model and its helpers ------------------------------------------------------

def test_dynamics_matches_hand_evaluation_and_checks_sizes():
    x = [math.radians(30.0), 2.0]
    # J theta'' = n kt u / Ra - (n^2 kb kt / Ra + B) omega - ksp (theta - theta0) - TLH - Fs
    hand = (TORQUE_PER_V * 3.0 - (B_EMF + B) * 2.0 - KSP * math.radians(18.0) - TLH - FS) / J
    assert dynamics(0.0, x, 3.0, P) == pytest.approx([2.0, hand], rel=1e-12)
    assert dynamics(0.5, x, lambda t: 6.0 * t, P) == pytest.approx([2.0, hand], rel=1e-12)
    assert dynamics(0.0, np.array(x), np.array([3.0]), P) == pytest.approx([2.0, hand])
    with pytest.raises(ValueError):
        dynamics(0.0, [0.1, 0.2, 0.3], 3.0, P)
    with pytest.raises(ValueError):
        dynamics(0.0, x, [1.0, 2.0], P)


def _linear_bang_bang(dist: float, volts: float, friction: float) -> float:
    """Rest-to-rest time of theta'' = -alpha theta' + b u - f sgn(theta') (no spring), one
    switch, in closed form per phase. Accelerating, omega = va (1 - exp(-alpha t)) with
    va = (b V - f)/alpha and travel va t1 - w1/alpha; braking from w1, omega = -vd +
    (w1 + vd) exp(-alpha tau) with vd = (b V + f)/alpha, stopping after
    tau2 = ln((w1 + vd)/vd)/alpha with travel w1/alpha - vd tau2."""
    alpha = (B_EMF + B) / J
    b = TORQUE_PER_V / J
    f = friction / J
    va, vd = (b * volts - f) / alpha, (b * volts + f) / alpha

    def travel(t1):
        w1 = va * (1.0 - math.exp(-alpha * t1))
        return va * t1 - vd * math.log((w1 + vd) / vd) / alpha - dist

    t1 = brentq(travel, 0.0, 10.0, xtol=1e-15)
    w1 = va * (1.0 - math.exp(-alpha * t1))
    return t1 + math.log((w1 + vd) / vd) / alpha


@pytest.mark.parametrize("friction", [0.0, FS])
def test_bang_bang_time_matches_closed_form_without_spring(friction):
    q = with_(ksp=0.0, TLH=0.0, Fs=friction)
    vmax = 0.95 * 12.0
    for a, b in ((12.0, 60.0), (80.0, 10.0), (30.0, 31.0)):
        expected = _linear_bang_bang(math.radians(abs(b - a)), vmax, friction)
        assert bang_bang_time(a, b, q) == pytest.approx(expected, rel=1e-7)


def _shooting_bang_bang(a_deg: float, b_deg: float, volts: float) -> float:
    """Brute force on the full reduced model (spring, detent, friction), RHS written here:
    for a switch time ts, accelerate to ts, brake until the valve stops; find the ts that
    stops it on the target."""
    s = 1.0 if b_deg > a_deg else -1.0
    th_a, th_b = math.radians(a_deg), math.radians(b_deg)

    def rhs(_t, y, u):
        spring = KSP * (y[0] - THETA0) + TLH * np.sign(y[0] - THETA0)
        return [y[1], (TORQUE_PER_V * u - (B_EMF + B) * y[1] - spring - FS * s) / J]

    def stopped(_t, y, _u):
        return y[1]
    stopped.terminal = True

    def end_angle(ts):
        acc = solve_ivp(rhs, (0.0, ts), [th_a, 0.0], args=(s * volts,), rtol=1e-11,
                        atol=1e-13, max_step=2e-4)
        brake = solve_ivp(rhs, (0.0, 1.0), acc.y[:, -1], args=(-s * volts,), events=stopped,
                          rtol=1e-11, atol=1e-13, max_step=2e-4)
        return brake.t_events[0][0], brake.y_events[0][0][0]

    ts = brentq(lambda t: s * (end_angle(t)[1] - th_b), 1e-4, 0.5, xtol=1e-12)
    return ts + end_angle(ts)[0]


def test_bang_bang_time_matches_brute_force_shooting():
    for a, b in ((5.0, 60.0), (60.0, 5.0), (70.0, 20.0)):  # across the detent, and not
        expected = _shooting_bang_bang(a, b, 0.95 * 12.0)
        assert bang_bang_time(a, b, P) == pytest.approx(expected, abs=2e-6)


def test_bang_bang_time_edges():
    assert bang_bang_time(30.0, 30.0, P) == 0.0
    with pytest.raises(ValueError):
        bang_bang_time(-5.0, 30.0, P)
    with pytest.raises(ValueError):       # 1 V cannot break away from the detent
        bang_bang_time(12.0, 30.0, P, voltage=1.0)
    # just under the breakaway voltage at theta0, either way: the detent and the friction resist
    # leaving it (TLH + Fs = 0.680 N m nominal, by hand: 2.044 V), so it cannot break away; a
    # reviewer found the detent counted as a help here (the check then passed, and the message
    # was the later "not reached")
    for to, direction in ((30.0, 1), (5.0, -1)):
        v_break = abs(breakaway_voltage(P, direction))
        assert v_break == pytest.approx((P.TLH + P.breakaway_Nm) / P.torque_per_volt, rel=0.05)
        with pytest.raises(ValueError, match="cannot break the valve away"):
            bang_bang_time(P.theta0_deg, to, P, voltage=0.99 * v_break)
        assert bang_bang_time(P.theta0_deg, P.theta0_deg + direction, P, voltage=1.01 * v_break) > 0.0


# --- bridge, current, state -------------------------------------------------------------

def test_stall_current_and_bridge_off():
    body = ThrottleBody(P)
    run(body, 1.0, 0.5)   # pinned on the wide-open stop: motor at rest
    # stall: i = V / Ra = 0.95 * 12 / 1.15 = 9.913 A (duty clipped to 0.95)
    assert body.motor_current_A == pytest.approx(0.95 * 12.0 / 1.15, rel=1e-9)
    body.supply_V = 9.0   # supply sag
    body.advance(1.0, 1e-3)
    assert body.motor_current_A == pytest.approx(0.95 * 9.0 / 1.15, rel=1e-9)
    body.advance(1.0, 1e-3, enable=False)
    assert body.motor_current_A == 0.0


def test_pwm_ripple_averages_to_the_averaged_bridge():
    averaged = ThrottleBody(P)
    rippled = ThrottleBody(with_(pwm_ripple=True))
    for _ in range(200):
        for body in (averaged, rippled):
            body.advance(0.3, 0.00025)
            body.advance(0.3, 0.00075)
    # 1 kHz carrier against the 8 ms motor time constant: ripple of a few hundredths deg
    assert rippled.angle_deg == pytest.approx(averaged.angle_deg, abs=0.1)
    assert rippled.angle_deg != averaged.angle_deg


def test_state_restore_reproduces_the_trajectory():
    body = ThrottleBody(with_(pwm_ripple=True, stiction_ratio=1.2), angle_deg=25.0)
    body.advance(0.25, 0.0123)
    saved = body.state
    run(body, -0.1, 0.05)
    first = body.state
    body.restore(saved)
    run(body, -0.1, 0.05)
    assert body.state == first
    with pytest.raises(ValueError):
        body.restore((math.radians(95.0), 0.0, 0.0, 0.0, 0.0, 0.0))


@pytest.mark.parametrize("overrides, fragment", [
    ({"tps1_gain": 0.5}, "tps1_gain must be within"),
    ({"tps2_gain": 1.3}, "tps2_gain must be within"),
    ({"tps1_offset_deg": 11.0}, "tps1_offset_deg must be within"),
    ({"tps_gm_rms_deg": -0.1}, "tps_gm_rms_deg must be >= 0"),
    ({"tps_gm_tau_s": 0.0}, "tps_gm_tau_s must be > 0"),
])
def test_sensor_parameters_are_validated(overrides, fragment):
    with pytest.raises(ValueError, match=fragment):
        ThrottleParams().with_overrides(overrides)


def test_sensor_parameters_default_to_a_perfect_sensor():
    p = ThrottleParams().with_overrides(["tps1_gain=1.004", "tps2_offset_deg=-0.2"])
    assert (p.tps1_gain, p.tps2_gain, p.tps1_offset_deg, p.tps2_offset_deg) == (1.004, 1.0, 0.0, -0.2)
    assert ThrottleParams().tps_gm_rms_deg == 0.0


def _full_drive_crossing_s(params: ThrottleParams, from_deg: float, level_deg: float) -> float:
    """When the hybrid body (its own integrator, 10 us substeps, gear rigid), from rest at
    from_deg under full duty, first reaches level_deg (linear between substeps)."""
    body = ThrottleBody(params, angle_deg=from_deg)
    h, t, prev = 1e-5, 0.0, from_deg
    while t < 0.5:
        body.advance(1.0, h)
        t += h
        if body.angle_deg >= level_deg:
            return t - h * (body.angle_deg - level_deg) / (body.angle_deg - prev)
        prev = body.angle_deg
    raise AssertionError("never reached")


@pytest.mark.parametrize("low, high", [(30.0, 32.0), (40.0, 43.0), (20.0, 50.0)])
def test_rise_limits_are_never_slower_than_full_drive_on_the_plant(low, high):
    # A limit on the 90 % crossing must be reachable by no motion faster than it; full duty all
    # the way is a motion the plant can make, so each limit must be at most the time the body
    # itself (an independent integrator) takes to reach 90 % at full duty. On a small rise the
    # rest-to-rest bang-bang brakes before 90 % and passes it about 0.25 ms (3 %) later.
    from bench.metrics import RisingEdge
    from bench.scoring import demand_response_limits, response_limits

    p = dataclasses.replace(ThrottleParams(), backlash_deg=0.0, substep_s=1e-5)
    reach = _full_drive_crossing_s(p, low, low + 0.9 * (high - low))
    edge = RisingEdge(1.0, low, high, 1.0, float("nan"))

    class Tracked:
        edges = [edge]
        demand = type("Demand", (), {"edges": [edge]})()

    for limit in demand_response_limits(Tracked, p) + response_limits(Tracked, p):
        assert limit <= reach + 2e-5          # the body's first-order error at 10 us
        assert limit == pytest.approx(reach, abs=5e-5)


def test_the_lag_limit_behind_a_ramp_is_negative_never_clamped_to_zero():
    # a target ramp 10 -> 30 deg from 1.0 s at 50 deg/s crosses its 90 % (28 deg) at 1.36 s; a
    # full-drive valve starting at 1.0 s crosses it at 1.0 s + (the body's own time at full
    # duty, an integrator independent of plant.dynamics), some 0.33 s before the target: that
    # is the least lag at 90 %, and a valve leading the ramp by 1 ms (test 1's kf-stbc) is above it
    from bench.metrics import RisingEdge
    from bench.scoring import response_limits

    p = dataclasses.replace(ThrottleParams(), backlash_deg=0.0, substep_s=1e-5)
    reach = _full_drive_crossing_s(p, 10.0, 28.0)
    edge = RisingEdge(1.0, 10.0, 30.0, 1.36, 1.359)

    class Tracked:
        edges = [edge]

    limit, = response_limits(Tracked, p)
    assert limit == pytest.approx(1.0 + reach - 1.36, abs=5e-5)
    assert limit < -0.3 and edge.response_s == pytest.approx(-0.001) and edge.response_s >= limit
