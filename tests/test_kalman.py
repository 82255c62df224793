"""Tests of the standard Kalman filter (ecu.estimation.kalman) against independent references.

References: filterpy's KalmanFilter (the textbook recursion, Joseph form), scipy.signal's
cont2discrete (ZOH), scipy.linalg.solve_discrete_are (steady state), scipy.integrate.quad_vec
(the process-noise integral), a simulation of Eq. 9 by fixed-step RK4 (not the ZOH matrices), and
the bench's throttle body (plant.body), which the filter's model does not match exactly.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter
from scipy.integrate import quad_vec
from scipy.linalg import expm, solve_discrete_are
from scipy.signal import cont2discrete

from ecu.estimation.kalman import KFConfig, StandardKalmanFilter, white_acceleration_q
from ecu.model import NominalModel

DEG = math.pi / 180.0
DT = 1e-3


def test_pure_linear_mode_equals_filterpy():
    kf = StandardKalmanFilter(KFConfig(use_beta=False))
    ref = KalmanFilter(dim_x=2, dim_z=1, dim_u=1)
    ref.F, ref.B, ref.H, ref.Q = kf.F.copy(), kf.B.copy(), kf.H.copy(), kf.Q.copy()
    ref.R = np.array([[kf.R]])
    kf.reset(0.3, 1.5)
    ref.x = np.array([[0.3], [1.5]])
    ref.P = kf.P.copy()
    rng = np.random.default_rng(7)
    for _ in range(500):
        u = float(rng.uniform(-12.0, 12.0))
        z = float(0.3 + 0.2 * rng.standard_normal())
        kf.predict(u)
        ref.predict(u=np.array([[u]]))
        np.testing.assert_allclose(kf.x, ref.x.ravel(), rtol=0, atol=1e-9)
        np.testing.assert_allclose(kf.P, ref.P, rtol=0, atol=1e-9)
        kf.update(z)
        ref.update(np.array([[z]]))
        np.testing.assert_allclose(kf.x, ref.x.ravel(), rtol=0, atol=1e-9)
        np.testing.assert_allclose(kf.P, ref.P, rtol=0, atol=1e-9)
        np.testing.assert_allclose(kf.K, ref.K.ravel(), rtol=1e-9, atol=1e-12)
    # the covariance stayed symmetric positive definite
    assert np.all(np.linalg.eigvalsh(kf.P) > 0.0)


def test_zoh_matches_cont2discrete():
    m = NominalModel()
    kf = StandardKalmanFilter(model=m)
    A = np.array([[0.0, 1.0], [-m.ksp / m.J, -m.alpha]])
    B = np.array([[0.0, 0.0], [m.b, 1.0]])      # inputs: u (volts) and beta (rad/s^2)
    Fd, Bd, *_ = cont2discrete((A, B, np.eye(2), np.zeros((2, 2))), DT, method="zoh")
    np.testing.assert_allclose(kf.F, Fd, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(kf.B[:, 0], Bd[:, 0], rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(kf.B_beta, Bd[:, 1], rtol=1e-12, atol=1e-15)


def test_process_noise_is_the_white_acceleration_integral():
    q = 250.0
    kf = StandardKalmanFilter(KFConfig(accel_psd=q))
    E = np.array([[0.0], [1.0]])

    def integrand(s):
        M = expm(kf.A * s) @ E
        return q * (M @ M.T)

    Q_ref, _ = quad_vec(integrand, 0.0, DT, epsabs=1e-16, epsrel=1e-12)
    np.testing.assert_allclose(kf.Q, Q_ref, rtol=1e-9)
    # the back-EMF damping makes it 7-9 % smaller than the double-integrator form
    ratio = kf.Q / white_acceleration_q(q, DT)
    assert np.all((ratio > 0.90) & (ratio < 0.94))


def test_steady_state_gain_equals_dare():
    kf = StandardKalmanFilter()
    rng = np.random.default_rng(3)
    for _ in range(5000):
        kf.step(float(0.4 + 0.01 * rng.standard_normal()), float(rng.uniform(-5, 5)))
    P = solve_discrete_are(kf.F.T, kf.H.T, kf.Q, np.array([[kf.R]]))
    K = (P @ kf.H.T / (kf.H @ P @ kf.H.T + kf.R)).ravel()
    np.testing.assert_allclose(kf.K, K, rtol=1e-8)


def test_beta_enters_as_a_known_input():
    m = NominalModel()
    kf = StandardKalmanFilter(KFConfig(use_beta=True), model=m)
    kf.reset(0.5, -0.7)
    x0 = kf.x.copy()
    kf.predict(2.0)
    expected = kf.F @ x0 + kf.B[:, 0] * 2.0 + kf.B_beta * m.beta(0.5, -0.7)
    np.testing.assert_allclose(kf.x, expected, rtol=1e-14, atol=1e-15)
    # numpy scalars in, Python floats through (model.beta only takes floats)
    kf.update(np.float64(0.5))
    kf.predict(np.float64(1.0))
    assert isinstance(kf.angle, float)


def _simulate_closed_loop(n: int, sub: int = 10):
    """Eq. 9 (nominal model, beta included, D = 0) by RK4 with ``sub`` substeps per period,
    driven by a saturated feedback-linearising law on the true state that follows smoothed
    steps, a ramp and a sine between 10 and 80 deg. Returns theta, theta', applied volts."""
    m = NominalModel()
    ksp_J, a, b = m.ksp / m.J, m.alpha, m.b
    t = np.arange(n) * DT
    r = np.radians(np.select([t < 0.3, t < 0.8, t < 1.2, t < 1.7, t < 2.0],
                             [10.0, 60.0, 30.0, 30.0 + 100.0 * (t - 1.2), 80.0],
                             45.0 + 30.0 * np.sin(2 * np.pi * 2.0 * (t - 2.0)))).tolist()
    h = DT / sub

    def f(x1, x2, u):
        return x2, -ksp_J * x1 - a * x2 + m.beta(x1, x2) + b * u

    x1, x2 = float(r[0]), 0.0
    th, om, us = np.empty(n), np.empty(n), np.empty(n)
    for i in range(n):
        th[i], om[i] = x1, x2
        u = (ksp_J * x1 + a * x2 - m.beta(x1, x2) + 900.0 * (r[i] - x1) - 60.0 * x2) / b
        u = min(max(u, -12.0), 12.0)
        us[i] = u
        for _ in range(sub):
            k1 = f(x1, x2, u)
            k2 = f(x1 + h / 2 * k1[0], x2 + h / 2 * k1[1], u)
            k3 = f(x1 + h / 2 * k2[0], x2 + h / 2 * k2[1], u)
            k4 = f(x1 + h * k3[0], x2 + h * k3[1], u)
            x1 += h / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
            x2 += h / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
    return th, om, us


def _simulate_plant_closed_loop(n: int):
    """The bench's throttle body (plant.body.ThrottleBody: motor, gears with backlash, limp-home
    spring and detent, Coulomb and viscous friction with stiction, stops), not the filter's
    model, driven by the same law on its true state through the H-bridge duty. Returns theta,
    theta' and the volts the bridge applied over each period."""
    from plant.body import ThrottleBody
    from plant.params import ThrottleParams

    m = NominalModel()
    ksp_J, a, b = m.ksp / m.J, m.alpha, m.b
    params = ThrottleParams()
    t = np.arange(n) * DT
    r = np.radians(np.select([t < 0.3, t < 0.8, t < 1.2, t < 1.7, t < 2.0],
                             [10.0, 60.0, 30.0, 30.0 + 100.0 * (t - 1.2), 80.0],
                             45.0 + 30.0 * np.sin(2 * np.pi * 2.0 * (t - 2.0)))).tolist()
    body = ThrottleBody(params, angle_deg=math.degrees(r[0]))
    limit = params.duty_limit
    th, om, us = np.empty(n), np.empty(n), np.empty(n)
    for i in range(n):
        x1, x2 = body.angle_rad, body.velocity_rad_s
        th[i], om[i] = x1, x2
        u = (ksp_J * x1 + a * x2 - m.beta(x1, x2) + 900.0 * (r[i] - x1) - 60.0 * x2) / b
        duty = min(max(u / body.supply_V, -limit), limit)
        us[i] = duty * body.supply_V
        body.advance(duty, DT)
    return th, om, us


@pytest.mark.parametrize("truth", ["model", "plant"])
def test_tracks_a_trajectory_of_its_model_and_of_the_real_plant(truth):
    # "model": Eq. 9 by RK4, the filter's own model; "plant": the bench's throttle body, which
    # the filter does not model exactly (backlash, stiction, detent, stops)
    th, om, us = (_simulate_closed_loop if truth == "model" else _simulate_plant_closed_loop)(3000)
    assert 8.0 < np.degrees(th.min()) and np.degrees(th.max()) < 84.0      # the law followed r
    rng = np.random.default_rng(11)
    z = th + 1.0 * DEG * rng.standard_normal(th.size)
    kf = StandardKalmanFilter()
    kf.reset(float(z[0]))
    est = np.empty((th.size, 2))
    u_prev = 0.0
    for i in range(th.size):
        # the measurement at tick i follows the voltage held over the period before it
        est[i] = kf.step(float(z[i]), u_prev)
        u_prev = float(us[i])
    e_angle = np.degrees(est[:, 0] - th)
    e_vel = est[:, 1] - om
    rms_angle = math.sqrt(np.mean(e_angle ** 2))
    rms_vel = math.sqrt(np.mean(e_vel ** 2))
    rms_raw = math.sqrt(np.mean(np.degrees(z - th) ** 2))
    # measured (q = 100): model 0.25 deg and 0.25 rad/s, plant 0.27 deg and 0.21 rad/s;
    # raw 1.0 deg, raw difference ~25 rad/s
    assert rms_angle < 0.35 and rms_angle < 0.4 * rms_raw
    assert rms_vel < 0.5


def test_rejects_bad_input():
    with pytest.raises(ValueError):
        KFConfig(R=0.0)
    with pytest.raises(ValueError):
        KFConfig(accel_psd=-1.0)
    kf = StandardKalmanFilter()
    with pytest.raises(ValueError):
        kf.update(float("nan"))
