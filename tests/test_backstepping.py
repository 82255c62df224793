"""The backstepping law (Eq. 24) against the model of Eq. 9: error dynamics of Eqs. 25-26."""

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.linalg import expm

from ecu.control.backstepping import BacksteppingLaw, sat
from ecu.model import NominalModel
from plant.body import ThrottleBody
from plant.params import ThrottleParams

M = NominalModel()


def sgn(x):
    return (x > 0) - (x < 0)


def model_rhs(x1, x2, u):
    """Eq. 9 written out from Table 1 in the test (not the ECU's code)."""
    J, Ra, n, kt, kb = 0.0021, 1.15, 20.68, 0.0185, 0.0285
    ksp, Fs, TLH, B, th0 = 0.087, 0.284, 0.396, 0.0088, math.radians(12.0)
    alpha = (n * n * kb * kt / Ra + B) / J
    beta = (ksp * th0 - Fs * sgn(x2) - TLH * sgn(x1 - th0)) / J
    return -ksp / J * x1 - alpha * x2 + beta + n * kt / (J * Ra) * u


def reference(t):
    w = 3.0
    return 0.7 + 0.2 * math.sin(w * t), 0.2 * w * math.cos(w * t), -0.2 * w * w * math.sin(w * t)


@pytest.mark.parametrize("k1,k2", [(47.5, 67.5), (20.0, 30.0), (80.0, 40.0)])
def test_closed_loop_error_follows_eqs_25_26(k1, k2):
    law = BacksteppingLaw(M, friction_sign="estimate", friction_band_rad_s=0.0, detent_band_rad=0.0)

    def rhs(t, x):
        r, dr, ddr = reference(t)
        x1, x2 = float(x[0]), float(x[1])
        u = law.voltage(k1, k2, x1, x2, r, dr, ddr)
        return [x2, model_rhs(x1, x2, u)]

    x0 = [0.9, -1.0]                 # away from the reference: eps1(0) = 0.2 rad
    ts = np.linspace(0.0, 0.3, 301)
    sol = solve_ivp(rhs, (0.0, 0.3), x0, t_eval=ts, rtol=1e-10, atol=1e-12, method="LSODA")
    assert sol.success
    r = np.array([reference(t) for t in ts])
    eps1 = sol.y[0] - r[:, 0]
    eps2 = sol.y[1] + k1 * eps1 - r[:, 1]                   # Eq. 19
    A = np.array([[-k1, 1.0], [-1.0, -k2]])                 # Eqs. 25-26 with the signs restored
    e0 = np.array([eps1[0], eps2[0]])
    predicted = np.array([expm(A * t) @ e0 for t in ts])
    np.testing.assert_allclose(eps1, predicted[:, 0], atol=1e-6)
    np.testing.assert_allclose(eps2, predicted[:, 1], atol=1e-4 * max(1.0, abs(e0[1])))
    # the printed matrix [[-k1, 1], [1, k2]] has an unstable eigenvalue: it cannot be the dynamics
    assert np.linalg.eigvals(np.array([[-k1, 1.0], [1.0, k2]])).real.max() > 0


def test_sat_is_the_sign_function_without_band():
    assert [sat(x, 0.0) for x in (-2.0, 0.0, 3.0)] == [-1, 0, 1]
    assert sat(0.25, 0.5) == 0.5 and sat(-9.0, 0.5) == -1.0


def test_discrete_law_on_the_hybrid_plant_decays_as_predicted():
    """1 kHz zero-order-hold implementation on the full throttle body, backlash 0, no noise,
    true states fed back: the error decays as Eqs. 25-26 predict (within the sampling effects)."""
    k1, k2 = 47.5, 67.5
    law = BacksteppingLaw(M, friction_sign="estimate", friction_band_rad_s=0.0, detent_band_rad=0.0)
    body = ThrottleBody(ThrottleParams(backlash_deg=0.0), angle_deg=30.0)
    r = math.radians(36.0)
    dt, steps = 1e-3, 200
    err = []
    for _ in range(steps):
        x1, x2 = body.angle_rad, body.velocity_rad_s
        err.append(x1 - r)
        u = law.voltage(k1, k2, x1, x2, r, 0.0, 0.0)
        u = max(-11.4, min(11.4, u))
        body.advance(u / 12.0, dt)
    err = np.array(err)
    A = np.array([[-k1, 1.0], [-1.0, -k2]])
    e0 = np.array([err[0], k1 * err[0]])                      # eps2(0) = x2 + k1 eps1 = k1 eps1
    predicted = np.array([(expm(A * k * dt) @ e0)[0] for k in range(steps)])
    # sampling with the 1 ms hold: within 10% of the initial error at every step, and settled
    assert np.max(np.abs(err - predicted)) < 0.1 * abs(err[0])
    assert abs(err[-1]) < 0.01 * abs(err[0])


@pytest.mark.parametrize("side", [+1.0, -1.0])
def test_detent_side_from_the_target_pushes_the_valve_out_of_the_limp_home_well(side):
    """At x1 = theta0 the printed sgn(x1 - theta0) compensates nothing; detent_sign = 'target'
    compensates the full offset torque towards the target: u changes by Ra TLH / (n kt) volts
    (Table 1: 1.15 * 0.396 / (20.68 * 0.0185) = 1.190 V), and not at all away from theta0."""
    th0 = math.radians(12.0)
    band = math.radians(0.5)
    kw = dict(friction_sign="estimate", friction_band_rad_s=0.0, detent_band_rad=band)
    est = BacksteppingLaw(M, detent_sign="estimate", **kw)
    tgt = BacksteppingLaw(M, detent_sign="target", **kw)
    r = th0 + side * math.radians(2.0)
    du = tgt.voltage(47.5, 67.5, th0, 0.0, r, 0.0, 0.0) - est.voltage(47.5, 67.5, th0, 0.0, r, 0.0, 0.0)
    assert du == pytest.approx(side * 1.15 * 0.396 / (20.68 * 0.0185), rel=1e-9)
    assert 1.15 * 0.396 / (20.68 * 0.0185) == pytest.approx(1.190, abs=1e-3)
    # both sides agree once the valve is out of the band on the target's side
    x1 = th0 + side * math.radians(5.0)
    r = th0 + side * math.radians(6.0)
    assert tgt.voltage(47.5, 67.5, x1, 0.1, r, 0.0, 0.0) == pytest.approx(
        est.voltage(47.5, 67.5, x1, 0.1, r, 0.0, 0.0), rel=1e-12)
    with pytest.raises(ValueError, match="detent_sign"):
        BacksteppingLaw(M, detent_sign="nope")


def _a0_hand(x1, x2, u):
    """Eq. 9 without friction, from Table 1 (x1 beyond the detent band: sgn = +1)."""
    J, Ra, n, kt, kb = 0.0021, 1.15, 20.68, 0.0185, 0.0285
    ksp, TLH, B, th0 = 0.087, 0.396, 0.0088, math.radians(12.0)
    alpha = (n * n * kb * kt / Ra + B) / J
    return (-ksp * x1 - alpha * J * x2 + ksp * th0 - TLH + n * kt / Ra * u) / J


def test_model_acceleration_coulomb_and_stiction_by_hand():
    from ecu.control.backstepping import model_acceleration

    law = BacksteppingLaw(M, detent_band_rad=math.radians(0.5))
    dt, F = 1e-3, 0.284 / 0.0021                    # Fs / J = 135.2 rad/s^2
    x1 = 0.6                                        # 34 deg: beyond the detent band
    # moving up the whole period: a0 - F
    u = 8.0
    a0 = _a0_hand(x1, 5.0, u)
    assert model_acceleration(law, x1, 5.0, u, dt) == pytest.approx(a0 - F, rel=1e-9)
    # u chosen so |a0| < F at rest: a slow valve stops within the period and sticks
    u_hold = (0.087 * (x1 - math.radians(12.0)) + 0.396) * 1.15 / (20.68 * 0.0185)   # a0(x2=0) = 0
    assert abs(_a0_hand(x1, 0.0, u_hold)) < 1e-9
    v = 0.02
    assert model_acceleration(law, x1, v, u_hold, dt) == pytest.approx(-v / dt, rel=1e-9)
    assert model_acceleration(law, x1, 0.0, u_hold, dt) == 0.0
    # strong downward drive: stops at t = v / (F - a0), then breaks away down for the rest
    u_down = -8.0
    a0d = _a0_hand(x1, v, u_down)
    t_stop = v / -(a0d - F)
    a0_rest = _a0_hand(x1, v, u_down)               # a0 is evaluated at the period's start
    v_end = (a0_rest + F) * (dt - t_stop)
    assert model_acceleration(law, x1, v, u_down, dt) == pytest.approx((v_end - v) / dt, rel=1e-9)
    # continuous through x2 = 0 from both sides (no chatter on the sign of a noisy estimate)
    for uu in (u_hold, u, u_down):
        at0 = model_acceleration(law, x1, 0.0, uu, dt)
        for eps in (1e-9, -1e-9):
            assert model_acceleration(law, x1, eps, uu, dt) == pytest.approx(at0, abs=1e-3)
