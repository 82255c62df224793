"""sbcklf-ma's robustness to a plant that is not its model: the disturbance observer of the
model-aided KLF (ecu/estimation/klf.py, "Disturbance observer"; ecu/estimation/klf_kernels.py
``klf_step_input``) and the backstepping kernel's disturbance compensation
(ecu/control/kernels.py ``backstepping_step``).

Independent references: filterpy's KalmanFilter on the three-state model [angle, velocity,
disturbance] written out here; the alpha-beta tracker's steady-state lag under a constant
acceleration error (textbook formula, gains from scipy's DARE); the steady states of the error
dynamics of Eqs. 25-26 with a constant disturbance D, solved by hand; a plant of Eq. 9 written
out here and integrated by scipy's solve_ivp.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter
from scipy.integrate import solve_ivp
from scipy.linalg import expm

from ecu import calibration
from ecu.control.kernels import CONTROL, CONTROL_STATE, backstepping_step, control_reset
from ecu.control.registry import make
from ecu.control.backstepping import law_record
from ecu.control.base import NO_MAP
from ecu.estimation import fields, record
from ecu.estimation.klf_kernels import INPUT_MODEL, model_acceleration
from ecu.estimation.klf import KalmanLikeFilter, KLFConfig, disturbance_tracker
from ecu.model import NominalModel
from test_klf import _dare_tracker_gains

DEG = math.pi / 180.0
DT = 1e-3
R1 = DEG ** 2


def _pure_input_model() -> np.ndarray:
    """An input model whose acceleration is the input itself (no spring, damping, detent or
    friction; b = 1): model_acceleration(x1, x2, u) = u."""
    m = record(INPUT_MODEL)
    fields(m).inv_b = 1.0
    return m


def _whole_grid(**kw) -> KLFConfig:
    # the whole grid over 30-60 deg: no window edge, so the KLF is its linear filter
    return KLFConfig(N=None, travel_min_deg=30.0, travel_max_deg=60.0, **kw)


def _trajectory(n: int, D: float):
    """A 2 Hz, 6 deg sine about 45 deg as a double integrator under a piecewise-constant
    acceleration A_k (exact over each period), and the model's acceleration A_k - D: the model
    is wrong by the constant D. Returns (theta, known acceleration)."""
    w = 2 * np.pi * 2.0
    t = np.arange(n) * DT
    A = -math.radians(6.0) * w * w * np.sin(w * t)
    theta = np.empty(n)
    x, v = math.radians(45.0), math.radians(6.0) * w
    for k in range(n):
        theta[k] = x
        x, v = x + v * DT + 0.5 * A[k] * DT * DT, v + A[k] * DT
    return theta, A - D


def _run_klf(f: KalmanLikeFilter, z, known):
    """z[k] measured after the period k-1 -> k, over which known[k-1] acted."""
    f.reset(float(z[0]))
    out = np.empty((len(z), 3))
    for k in range(len(z)):
        out[k] = f.step_input(float(z[k]), float(known[k - 1]) if k else 0.0)
        assert out[k, 2] == f.disturbance
    return out


def _filterpy_three_state(q: float, qd: float) -> KalmanFilter:
    kf = KalmanFilter(dim_x=3, dim_z=1, dim_u=1)
    kf.F = np.array([[1.0, DT, DT * DT / 2], [0.0, 1.0, DT], [0.0, 0.0, 1.0]])
    kf.B = np.array([[DT * DT / 2], [DT], [0.0]])
    kf.H = np.array([[1.0, 0.0, 0.0]])
    kf.R = np.array([[R1]])
    Q = np.zeros((3, 3))
    Q[:2, :2] = q * np.array([[DT ** 3 / 3, DT ** 2 / 2], [DT ** 2 / 2, DT]])
    Q += qd * np.array([[DT ** 5 / 20, DT ** 4 / 8, DT ** 3 / 6], [DT ** 4 / 8, DT ** 3 / 3, DT ** 2 / 2],
                        [DT ** 3 / 6, DT ** 2 / 2, DT]])
    kf.Q = Q
    return kf


@pytest.mark.parametrize("q, qd", [(1.0, 1e5), (100.0, 1e4)])
def test_observer_is_the_three_state_kalman_filter(q, qd):
    """In the interior the model-aided KLF with the observer is the steady-state Kalman filter
    of [angle, velocity, d]: filterpy's (time-varying, so compared once its gain has settled)
    on the same noisy measurements and known input."""
    n = 3000
    D = 40.0
    theta, known = _trajectory(n, D)
    z = theta + DEG * np.random.default_rng(21).standard_normal(n)
    kf = _filterpy_three_state(q, qd)
    kf.x = np.array([[z[0]], [0.0], [0.0]])
    kf.P = np.diag([R1, 1.0, 1e4])
    ref = np.empty((n, 3))
    for k in range(n):
        if k:
            kf.predict(u=np.array([[known[k - 1]]]))
        kf.update(np.array([[z[k]]]))
        ref[k] = kf.x.ravel()
    # filterpy's gain has converged to the DARE's: the gains the KLF uses
    k1, k2, k3, _ = disturbance_tracker(q, qd, R1, DT)
    np.testing.assert_allclose(kf.K.ravel(), [k1, k2, k3], rtol=1e-4)
    out = _run_klf(KalmanLikeFilter(_whole_grid(accel_psd=q, disturbance_psd=qd), _pure_input_model()), z, known)
    s = slice(2000, None)
    assert np.abs(np.degrees(out[s, 0] - ref[s, 0])).max() < 3e-3
    assert np.abs(out[s, 1] - ref[s, 1]).max() < 0.02
    assert np.abs(out[s, 2] - ref[s, 2]).max() < 1.0                  # rad/s^2, of D = 40
    # and the estimate is D's, to the noise the observer lets through
    assert np.mean(out[s, 2]) == pytest.approx(D, abs=0.1 * D)


def test_constant_model_error_biases_the_filter_and_the_observer_removes_it():
    """Noise-free, the model wrong by a constant D: without the observer the angle settles
    D dt (1 - K1) / K2 behind (the alpha-beta tracker's lag under a constant acceleration
    error, alpha = K1, beta = K2 dt); with it the bias goes to 0 and d to D."""
    n, D, q = 4000, 40.0, 100.0
    theta, known = _trajectory(n, D)
    k1, k2 = _dare_tracker_gains(q)
    lag = D * DT * (1.0 - k1) / k2
    assert math.degrees(lag) > 0.1                             # large against the tolerances
    old = _run_klf(KalmanLikeFilter(_whole_grid(accel_psd=q), _pure_input_model()), theta, known)
    bias = theta[3000:] - old[3000:, 0]
    np.testing.assert_allclose(bias, lag, rtol=0.02)
    assert np.all(old[:, 2] == 0.0)                             # no observer, no estimate
    new = _run_klf(KalmanLikeFilter(_whole_grid(accel_psd=q, disturbance_psd=1e5), _pure_input_model()),
                   theta, known)
    assert np.abs(np.degrees(theta[3000:] - new[3000:, 0])).max() < 2e-3
    np.testing.assert_allclose(new[3000:, 2], D, rtol=2e-3)


def test_without_the_observer_the_step_is_the_model_aided_filter_bit_for_bit():
    """disturbance_psd = 0: step_input is step() with the model's acceleration at the last
    estimate, as before the observer existed (on the calibration's 16 x 0.1 deg window)."""
    n = 600
    theta, known = _trajectory(n, 25.0)
    z = theta + DEG * np.random.default_rng(3).standard_normal(n)
    cfg = KLFConfig(N=16, cell_width_deg=0.1, accel_psd=1.0)
    model = _pure_input_model()
    fields(model).friction = 100.0                 # with stiction in the model's acceleration
    a = _run_klf(KalmanLikeFilter(cfg, model), z, known)
    f = KalmanLikeFilter(cfg)
    f.reset(float(z[0]))
    b = np.empty((n, 2))
    for k in range(n):
        acc = model_acceleration(model, f.angle, f.velocity, float(known[k - 1]) if k else 0.0, DT)
        b[k] = f.step(float(z[k]), acc)
    np.testing.assert_array_equal(a[:, :2], b)
    assert np.all(a[:, 2] == 0.0)


def test_rejects_a_negative_disturbance_psd():
    for v in (-1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError):
            KLFConfig(disturbance_psd=v)


# ---------------------------------------------------------------- the law: compensation

# A model without friction (Fs -> 0): the law's error dynamics are then exactly Eqs. 25-26 on
# the plant below, on the side theta > theta0 where the detent's sign is constant.
M = NominalModel(Fs=1e-12)
K1, K2 = 47.5, 67.5
D_PLANT = 40.0                       # rad/s^2: about TLH -20 % of a production unit


def _plant_zoh():
    """Eq. 9 without friction for theta > theta0, written from Table 1 here, plus D:
    x' = A x + b_u u + c, discretised exactly over one period with u held (scipy's expm)."""
    J, Ra, n, kt, kb = 0.0021, 1.15, 20.68, 0.0185, 0.0285
    ksp, TLH, B, th0 = 0.087, 0.396, 0.0088, math.radians(12.0)
    alpha = (n * n * kb * kt / Ra + B) / J
    M4 = np.zeros((4, 4))
    M4[0, 1] = 1.0
    M4[1, 0], M4[1, 1] = -ksp / J, -alpha
    M4[1, 2] = n * kt / (J * Ra)                        # b u
    M4[1, 3] = (ksp * th0 - TLH) / J + D_PLANT          # the constant terms, times an input 1
    E = expm(M4 * DT)
    return E[:2, :2], E[:2, 2], E[:2, 3]


def _closed_loop(compensate=False, steps=3000):
    """The kernel's step on the exact states every 1 ms, the plant advanced exactly between
    steps (zero-order hold). Returns (eps1 history, the kernel's state)."""
    law = law_record(M, friction_sign="estimate", detent_band_rad=math.radians(0.5), detent_sign="target")
    c = record(CONTROL)
    k = fields(c)
    k.duty_limit, k.dt, k.reference_derivatives, k.tuned = 0.95, DT, 2, 0
    k.disturbance_compensation = int(compensate)
    s = record(CONTROL_STATE)
    control_reset(c, s, 0.6)
    Phi, Gu, Gc = _plant_zoh()
    r = math.radians(40.0)
    x = np.array([0.6, 0.0])
    e = np.empty(steps)
    g = NO_MAP
    for i in range(steps):
        e[i] = x[0] - r
        u, _, _ = backstepping_step(c, law, g.c, g.k1, g.k2, s, 1.0, K1, K2, float(x[0]), float(x[1]),
                                    D_PLANT, r, 0.0, 0.0, 12.0)
        x = Phi @ x + Gu * u + Gc
    return e, s


def test_a_constant_disturbance_leaves_the_error_of_eqs_25_26_without_the_additions():
    e, _ = _closed_loop()
    # eps1' = -k1 eps1 + eps2, eps2' = -eps1 - k2 eps2 + D  ->  eps1 = D / (1 + k1 k2)
    assert e[-1] == pytest.approx(D_PLANT / (1.0 + K1 * K2), rel=1e-6)
    assert math.degrees(e[-1]) > 0.5


def test_compensating_the_estimate_removes_the_steady_error():
    e, _ = _closed_loop(compensate=True)
    assert abs(e[-1]) < 1e-9


# ------------------------------------------------- the controller on a plant it does not know

def _plant_with_friction(x1, x2, u, D):
    """Eq. 9 from Table 1 (Coulomb friction sgn(x2)), plus D."""
    J, Ra, n, kt, kb = 0.0021, 1.15, 20.68, 0.0185, 0.0285
    ksp, Fs, TLH, B, th0 = 0.087, 0.284, 0.396, 0.0088, math.radians(12.0)
    alpha = (n * n * kb * kt / Ra + B) / J
    beta = (ksp * th0 - Fs * np.sign(x2) - TLH * np.sign(x1 - th0)) / J
    return -ksp / J * x1 - alpha * x2 + beta + n * kt / (J * Ra) * u + D


def _ramp_error(cal, D, steps=900):
    """sbcklf-ma on the plant above, noise-free measurement: the true error along a
    0.6 rad/s ramp from 30 deg (constant friction and detent signs), last 200 steps."""
    c = make("sbcklf-ma", cal, DT)
    x = np.array([math.radians(30.0), 0.0])
    c.reset(float(x[0]))
    e = []
    for i in range(steps):
        t = i * DT
        r, dr = math.radians(30.0) + 0.6 * t, 0.6
        u = c.step(float(x[0]), r, dr, 0.0, 12.0)
        sol = solve_ivp(lambda _, y: [y[1], _plant_with_friction(y[0], y[1], u, D)], (0.0, DT), x,
                        rtol=1e-9, atol=1e-12, max_step=2e-4)
        x = sol.y[:, -1]
        e.append(x[0] - (math.radians(30.0) + 0.6 * (t + DT)))
    return np.degrees(np.array(e[-200:])), c


def test_sbcklf_ma_tracks_a_plant_its_model_gets_wrong():
    """The shipped sbcklf-ma (observer and compensation on) against the same controller
    without them, on a plant whose acceleration is D = 40 rad/s^2 off its model: the observer
    finds D, and the steady tracking error along the ramp (1.1 deg without) is gone (measured
    1e-4 deg)."""
    cal = calibration.load()
    assert cal["klf-ma"]["disturbance_psd"] > 0 and cal["sbcklf-ma"]["disturbance_compensation"]
    off = calibration.load(overrides={"klf-ma.disturbance_psd": "0",
                                      "sbcklf-ma.disturbance_compensation": "false"})
    e_on, c_on = _ramp_error(cal, D_PLANT)
    e_off, c_off = _ramp_error(off, D_PLANT)
    assert abs(np.mean(e_off)) > 0.3
    assert abs(np.mean(e_on)) < 0.01
    assert c_on.disturbance() == pytest.approx(D_PLANT, rel=0.15)
    assert c_off.disturbance() == 0.0
