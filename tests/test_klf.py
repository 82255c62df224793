"""Tests of the Kalman-like filter (ecu.estimation.klf) and of the exact forward filter (ecu.estimation.hmm).

Independent references: hand arithmetic and the explicit textbook formulas on a 4-cell chain;
trajectories sampled from the chain itself with a sampler written here; the exact forward
filter (the conditional mean) for MSE comparisons; a steady-state alpha-beta tracker whose gain
comes from scipy's DARE; trajectories with known angle and velocity. All randomness is seeded.

Measured (seeded, 1 deg RMS noise, 1 kHz; the asserted bounds leave margin):

======================================  ==========  ======  ======  ======
case                                    raw         KLF     exact   ratio
======================================  ==========  ======  ======  ======
chain samples, Gaussian, MSE deg^2      1.00        0.167   0.164   1.02
chain samples, bimodal, MSE deg^2       1.01        0.170   0.133   1.28
chain samples, impulsive, MSE deg^2     0.99        0.167   0.143   1.17
throttle trajectory, angle RMS deg      1.00        0.45    0.45    1.02
throttle trajectory, velocity RMS       24.8 rad/s  1.08    1.08    -
======================================  ==========  ======  ======  ======

(seed 0 for the chain, seed 100 for the trajectory; "raw" velocity: the finite difference of
the measurement; "exact" on the trajectory: the whole-grid forward filter with the same motion
model.)
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.linalg import expm, solve_discrete_are

from ecu.estimation.hmm import ExactForwardFilter, gaussian_mixture_pdf, gaussian_pdf
from ecu.estimation.klf import CellChain, KalmanLikeFilter, KLFConfig

DEG = math.pi / 180.0
DT = 1e-3
R1 = DEG ** 2            # (1 deg)^2


# ----------------------------------------------------------------------------- helpers

def throttle_trajectory(wn: float = 40.0):
    """Holds, steps, ramps and 2 and 5 Hz sines between 10 and 80 deg, smoothed by a
    critically damped second-order response (wn rad/s, exact discretisation). 4.6 s at 1 kHz;
    peak 12.8 rad/s and 1340 rad/s^2. Returns (theta, theta')."""
    t = np.arange(4600) * DT
    deg = np.select(
        [t < 0.3, t < 0.8, t < 1.3, t < 1.8, t < 2.1, t < 2.45, t < 2.7, t < 3.7],
        [10.0, 60.0, 30.0, 30.0 + 100.0 * (t - 1.3), 80.0, 80.0 - 200.0 * (t - 2.1), 10.0,
         45.0 + 30.0 * np.sin(2 * np.pi * 2.0 * (t - 2.7))],
        45.0 + 20.0 * np.sin(2 * np.pi * 5.0 * (t - 3.7)))
    r = np.radians(deg)
    A = np.array([[0.0, 1.0], [-wn * wn, -2.0 * wn]])
    M = expm(np.block([[A, np.array([[0.0], [wn * wn]])], [np.zeros((1, 3))]]) * DT)
    Ad, Bd = M[:2, :2], M[:2, 2]
    x = np.array([r[0], 0.0])
    out = np.empty((t.size, 2))
    for k in range(t.size):
        out[k] = x
        x = Ad @ x + Bd * r[k]
    return out[:, 0], out[:, 1]


def run_filter(f, z, angle0, velocity0=0.0):
    f.reset(float(angle0), velocity0)
    est = np.empty((len(z), 2))
    for k, zk in enumerate(np.asarray(z).tolist()):
        est[k] = f.step(zk)
    return est


def rms_deg(e):
    return math.sqrt(np.mean(np.degrees(e) ** 2))


def mse_deg2(e):
    return float(np.mean(np.degrees(e) ** 2))


def sample_random_walk_chain(n_cells, var_cells, n, start, rng):
    """The chain of motion_model=False: each step moves -1, 0, +1 cell with probabilities
    a, 1 - 2a, a (a = var/2), held at the end cells (written here from the definition)."""
    a = var_cells / 2.0
    u = rng.random(n)
    move = np.where(u < a, -1, np.where(u < 1.0 - a, 0, 1))
    cells = np.empty(n, dtype=int)
    c = start
    for k in range(n):
        c = min(max(c + move[k], 0), n_cells - 1)
        cells[k] = c
    return cells


def noise(kind, n, rng, s=1.0 * DEG):
    """Seeded white noise of RMS s and its density (same definitions as plant/noise.py)."""
    if kind == "gaussian":
        return s * rng.standard_normal(n), gaussian_pdf(s * s)
    if kind == "bimodal":                      # 1/2 N(-m, w^2) + 1/2 N(m, w^2), m = 0.85 s
        m, w = 0.85 * s, s * math.sqrt(1.0 - 0.85 ** 2)
        v = rng.choice([-m, m], n) + w * rng.standard_normal(n)
        return v, gaussian_mixture_pdf([0.5, 0.5], [-m, m], [w, w])
    if kind == "impulsive":                    # (1-p) N(0, s0^2) + p N(0, (6 s0)^2), p = 1 %
        p, kappa = 0.01, 6.0
        s0 = s / math.sqrt(1.0 - p + p * kappa ** 2)
        v = np.where(rng.random(n) < p, kappa * s0, s0) * rng.standard_normal(n)
        return v, gaussian_mixture_pdf([1.0 - p, p], [0.0, 0.0], [s0, kappa * s0])
    raise ValueError(kind)


# ---------------------------------------------------- Eqs. 10-14 by hand on a 4-cell chain

def tiny_config(**kw):
    # 4 cells of 1 deg over 0-4 deg, walk variance 0.2 cells^2 -> kernel [0.1, 0.8, 0.1]
    base = dict(N=None, cell_width_deg=1.0, travel_min_deg=0.0, travel_max_deg=4.0,
                diffusion_deg=math.sqrt(0.2), motion_model=False, R=R1, projection="clip")
    base.update(kw)
    return KLFConfig(**base)


def test_one_step_by_hand():
    f = KalmanLikeFilter(tiny_config())
    x0 = np.array([0.1, 0.6, 0.3, 0.0])
    P0 = np.diag(x0) - np.outer(x0, x0)
    f.x[:] = x0
    f.P[:] = P0
    f.predict()
    F = np.array([[0.9, 0.1, 0.0, 0.0],      # column j: where cell j goes; the ends hold
                  [0.1, 0.8, 0.1, 0.0],
                  [0.0, 0.1, 0.8, 0.1],
                  [0.0, 0.0, 0.1, 0.9]])
    np.testing.assert_allclose(f.F, F, atol=1e-15)
    # Eq. 10 by hand: [.9*.1 + .1*.6, .1*.1 + .8*.6 + .1*.3, .1*.6 + .8*.3, .1*.3]
    np.testing.assert_allclose(f.x, [0.15, 0.52, 0.30, 0.03], atol=1e-15)
    # Eq. 14: Q_ii = (F x)_i - sum_j F_ij^2 x_j: Q_00 = .15 - (.81*.1 + .01*.6) = .063, ...
    Q = np.diag(F @ x0) - F @ np.diag(x0) @ F.T
    assert Q[0, 0] == pytest.approx(0.063, abs=1e-15)
    assert Q[1, 1] == pytest.approx(0.52 - (0.01 * 0.1 + 0.64 * 0.6 + 0.01 * 0.3), abs=1e-15)
    np.testing.assert_allclose(f.Q, Q, atol=1e-15)
    # Eq. 13
    P_prior = F @ P0 @ F.T + Q
    np.testing.assert_allclose(f.P, P_prior, atol=1e-15)
    H = np.radians([0.5, 1.5, 2.5, 3.5])
    np.testing.assert_allclose(f.H, H, atol=1e-15)
    # Eq. 11: y = H x = .5*.15 + 1.5*.52 + 2.5*.30 + 3.5*.03 = 1.71 deg
    assert f.y_prior == pytest.approx(math.radians(1.71), abs=1e-15)

    z = math.radians(2.2)
    f.update(z)
    S = H @ P_prior @ H + R1
    G = P_prior @ H / S                                        # Eq. 12
    x_lin = F @ x0 + G * (z - H @ F @ x0)                      # Eq. 11
    IGH = np.eye(4) - np.outer(G, H)
    P_post = IGH @ P_prior @ IGH.T + R1 * np.outer(G, G)       # Joseph form
    assert f.S == pytest.approx(S, rel=1e-14)
    np.testing.assert_allclose(f.G, G, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(f.x_linear, x_lin, atol=1e-14)
    np.testing.assert_allclose(f.P, P_post, atol=1e-15)
    # clip projection: negative cells to 0, renormalise
    x_clip = np.maximum(x_lin, 0.0) / np.maximum(x_lin, 0.0).sum()
    np.testing.assert_allclose(f.x, x_clip, atol=1e-14)
    assert f.angle == pytest.approx(H @ x_clip, abs=1e-15)
    # the linear update keeps the sum (P 1 = 0, so sum(G) = 0) and P stays symmetric PSD
    assert x_lin.sum() == pytest.approx(1.0, abs=1e-14)
    np.testing.assert_allclose(f.P.sum(axis=1), 0.0, atol=1e-15)
    assert np.linalg.eigvalsh(f.P).min() > -1e-15


def test_moments_projection_formula():
    f = KalmanLikeFilter(KLFConfig())
    f.reset(math.radians(40.0))
    rng = np.random.default_rng(1)
    for _ in range(300):
        f.step(math.radians(40.0) + DEG * rng.standard_normal())
    f.predict()
    y_prior, P_prior, H = f.y_prior, f.P.copy(), f.H.copy()
    z = math.radians(41.0)
    f.update(z)
    hph = H @ P_prior @ H
    mean = y_prior + hph / (hph + R1) * (z - y_prior)          # H X(k+1|k+1), Eq. 11
    var = H @ f.P @ H                                          # H P(k+1|k+1) H^T
    assert var == pytest.approx(hph * R1 / (hph + R1), rel=1e-9)
    w = f.chain.cell_width
    i = np.arange(f.dim_x)
    m, V = (mean - H[0]) / w, var / w ** 2
    expected = np.exp(-(i - m) ** 2 / (2 * V))
    np.testing.assert_allclose(f.x, expected / expected.sum(), atol=1e-15)
    # the lattice keeps the mean, up to the tails beyond the window (~5 sigma; 1e-5 deg)
    assert f.angle == pytest.approx(mean, abs=1e-4 * DEG)
    assert f.spread ** 2 == pytest.approx(var, rel=1e-3)


# ------------------------------------------------------------------------- Q of Eq. 14

def test_Q_is_symmetric_psd_with_zero_row_sums():
    rng = np.random.default_rng(2)
    f = KalmanLikeFilter(KLFConfig())
    for trial in range(200):
        f.reset(math.radians(rng.uniform(5.0, 85.0)), float(rng.uniform(-20.0, 20.0)))
        f.x[:] = rng.dirichlet(np.full(f.dim_x, 0.3 if trial % 2 else 3.0))
        A = rng.standard_normal((f.dim_x, f.dim_x))
        P0 = A @ A.T
        f.P[:] = P0
        x0 = f.x.copy()
        f.predict()
        Q = f.Q
        np.testing.assert_allclose(Q, Q.T, atol=1e-15)
        assert np.linalg.eigvalsh(Q).min() > -1e-14
        np.testing.assert_allclose(Q.sum(axis=1), 0.0, atol=1e-14)
        # phi is column-stochastic, and the folded prediction equals Eq. 13 with Eq. 14's Q
        np.testing.assert_allclose(f.F.sum(axis=0), 1.0, atol=1e-14)
        assert f.F.min() >= 0.0
        np.testing.assert_allclose(f.P, f.F @ P0 @ f.F.T + Q, atol=1e-12)
        np.testing.assert_allclose(Q, np.diag(f.F @ x0) - f.F @ np.diag(x0) @ f.F.T, atol=1e-15)


# --------------------------------------------- chain samples: KLF against the exact filter

TRAVEL = dict(travel_min_deg=0.0, travel_max_deg=30.0, motion_model=False)


def chain_case(kind, seed, n=20000):
    exact_cfg = KLFConfig(N=None, **TRAVEL)
    chain = CellChain(exact_cfg)
    rng = np.random.default_rng(seed)
    cells = sample_random_walk_chain(chain.n_cells, chain.var_cells, n, chain.n_cells // 2, rng)
    truth = chain.centres[cells]
    v, pdf = noise(kind, n, rng)
    z = truth + v
    klf = run_filter(KalmanLikeFilter(KLFConfig(**TRAVEL)), z, truth[0])[:, 0]
    exact = run_filter(ExactForwardFilter(exact_cfg, likelihood=pdf), z, truth[0])[:, 0]
    return mse_deg2(z - truth), mse_deg2(klf - truth), mse_deg2(exact - truth)


@pytest.mark.parametrize("seed", [0, 1])
def test_chain_samples_gaussian_noise(seed):
    raw, klf, exact = chain_case("gaussian", seed)
    assert exact <= klf                  # the exact filter is the conditional mean
    assert klf <= 1.05 * exact           # measured 1.008-1.019 over 4 seeds
    assert klf < 0.25 * raw and exact < 0.25 * raw


@pytest.mark.parametrize("kind, factor", [("bimodal", 1.15), ("impulsive", 1.08)])
def test_chain_samples_non_gaussian_noise(kind, factor):
    raw, klf, exact = chain_case(kind, 0)
    # with the true likelihood the exact filter is clearly better (measured 1.24-1.29 and
    # 1.15-1.20 over 4 seeds); the linear KLF still beats the raw measurement
    assert factor * exact < klf
    assert klf < 0.25 * raw


def test_exact_filter_one_step_by_hand():
    cfg = tiny_config(projection="moments")
    pdf = gaussian_mixture_pdf([0.5, 0.5], [-0.5 * DEG, 0.5 * DEG], [0.3 * DEG, 0.3 * DEG])
    f = ExactForwardFilter(cfg, likelihood=pdf)
    f.x[:] = [0.1, 0.6, 0.3, 0.0]
    f.predict()
    np.testing.assert_allclose(f.x, [0.15, 0.52, 0.30, 0.03], atol=1e-15)
    np.testing.assert_allclose(f.phi(), [[0.9, 0.1, 0.0, 0.0], [0.1, 0.8, 0.1, 0.0],
                                         [0.0, 0.1, 0.8, 0.1], [0.0, 0.0, 0.1, 0.9]], atol=1e-15)
    z = math.radians(2.2)
    f.update(z)
    post = np.array([0.15, 0.52, 0.30, 0.03]) * pdf(z - f.H)
    post /= post.sum()
    np.testing.assert_allclose(f.x, post, rtol=1e-12)
    assert f.angle == pytest.approx(f.H @ post, abs=1e-15)


def test_exact_filter_rejects_impossible_measurements():
    a = math.radians(1.0)                        # uniform noise on [-1, 1] deg

    def uniform(r):
        return np.where(np.abs(r) <= a, 0.5 / a, 0.0)

    f = ExactForwardFilter(KLFConfig(N=None, **TRAVEL), likelihood=uniform)
    f.reset(math.radians(15.0))
    f.step(math.radians(15.3))
    before = f.angle
    f.step(math.radians(25.0))                   # 10 deg away: zero likelihood everywhere
    assert f.rejected == 1
    assert abs(f.angle - before) < 0.01 * DEG
    assert abs(f.x.sum() - 1.0) < 1e-12


# --------------------------------------------------------------------------------- limits

def test_small_R_follows_the_measurement():
    # (motion model off: with R -> 0 the velocity tracker differentiates the raw noise, and a
    # prediction thrown onto a stop collapses P there for a step)
    travel = dict(N=None, travel_min_deg=10.0, travel_max_deg=20.0, diffusion_deg=0.19)
    f = KalmanLikeFilter(KLFConfig(R=1e-14, motion_model=False, **travel))
    rng = np.random.default_rng(4)
    z = math.radians(15.0) + DEG * rng.standard_normal(300)
    est = run_filter(f, z, z[0])
    assert np.abs(np.degrees(est[:, 0] - z)).max() < 1e-3
    # on the production window, a smooth measurement is followed too
    f = KalmanLikeFilter(KLFConfig(R=1e-14, diffusion_deg=0.19))
    zs = np.radians(45.0 + 10.0 * np.sin(2 * np.pi * 0.5 * np.arange(2000) * DT))
    est = run_filter(f, zs, zs[0])
    assert np.abs(np.degrees(est[:, 0] - zs)).max() < 1e-3


def test_large_R_follows_the_prior_prediction():
    f = KalmanLikeFilter(KLFConfig(R=1e8, diffusion_deg=0.19, N=None,
                                   travel_min_deg=2.0, travel_max_deg=22.0))
    rng = np.random.default_rng(5)
    f.reset(math.radians(10.0), 0.5)
    for k in range(1, 61):
        f.predict()
        y_prior = f.y_prior
        f.update(math.radians(10.0) + 20.0 * DEG * rng.standard_normal())
        # (1e-8 rad: the lattice mean of the first, narrow projections)
        assert f.angle == pytest.approx(y_prior, abs=1e-8)
        # dead reckoning: the prior prediction is the motion model's 10 deg + 0.5 rad/s t
        assert f.angle == pytest.approx(math.radians(10.0) + 0.5 * k * DT, abs=1e-6 * DEG)
        assert f.velocity == pytest.approx(0.5, abs=1e-6)


# ------------------------------------------------------- the throttle-like trajectory

@pytest.fixture(scope="module")
def throttle():
    theta, omega = throttle_trajectory()
    rng = np.random.default_rng(100)
    z = theta + DEG * rng.standard_normal(theta.size)
    est = run_filter(KalmanLikeFilter(), z, z[0])
    return theta, omega, z, est


def test_throttle_trajectory_angle_and_velocity(throttle):
    theta, omega, z, est = throttle
    raw = rms_deg(z - theta)
    angle = rms_deg(est[:, 0] - theta)
    velocity = math.sqrt(np.mean((est[:, 1] - omega) ** 2))
    raw_velocity = math.sqrt(np.mean((np.diff(z) / DT - omega[1:]) ** 2))
    # measured 0.45 deg (raw 1.0) and 1.08 rad/s (raw difference 24.8 rad/s), 5 seeds 0.45-0.48
    assert angle < 0.55 and angle ** 2 < 0.3 * raw ** 2
    assert velocity < 1.3 and velocity < 0.06 * raw_velocity
    # where the valve is still, velocity errors stay small
    still = (np.abs(omega) < 0.01) & (np.abs(np.gradient(omega, DT)) < 1.0)
    assert still.sum() > 500
    assert math.sqrt(np.mean(est[still, 1] ** 2)) < 0.9


def test_motion_model_beats_the_best_plain_random_walk(throttle):
    theta, _, z, est = throttle
    # the best driftless walk of a sweep (0.2-1.5 deg per step) is 0.6 deg: 0.59 deg RMS
    plain = run_filter(KalmanLikeFilter(KLFConfig(motion_model=False, diffusion_deg=0.6)), z, z[0])
    assert rms_deg(est[:, 0] - theta) < 0.85 * rms_deg(plain[:, 0] - theta)


def test_clip_projection_lets_the_spread_grow(throttle):
    # the decision for the moments projection: with clipping only, the spread of x is a
    # martingale that fills the window (0.85 deg against 0.41) and the error nearly doubles
    theta, _, z, est = throttle
    f = KalmanLikeFilter(KLFConfig(projection="clip"))
    f.reset(float(z[0]))
    spreads, angles = [], []
    for zk in z.tolist():
        angles.append(f.step(zk)[0])
        spreads.append(f.spread)
    g = KalmanLikeFilter()
    g.reset(float(z[0]))
    spreads_moments = []
    for zk in z.tolist():
        g.step(zk)
        spreads_moments.append(g.spread)
    assert np.median(spreads) > 1.7 * np.median(spreads_moments)
    assert rms_deg(np.array(angles) - theta) > 1.4 * rms_deg(est[:, 0] - theta)


def _dare_tracker_gains(q: float) -> tuple[float, float]:
    """K1, K2 from scipy's DARE for the white-acceleration model (PSD q, R = (1 deg)^2)."""
    F = np.array([[1.0, DT], [0.0, 1.0]])
    Q = q * np.array([[DT ** 3 / 3, DT ** 2 / 2], [DT ** 2 / 2, DT]])
    H = np.array([[1.0, 0.0]])
    P = solve_discrete_are(F.T, H.T, Q, np.array([[R1]]))
    k1, k2 = (P @ H.T / (H @ P @ H.T + R1)).ravel()
    return float(k1), float(k2)


def test_equals_the_matched_alpha_beta_tracker_in_the_interior():
    k1, k2 = _dare_tracker_gains(100.0)
    n = 2000
    theta = np.radians(45.0 + 5.0 * np.sin(2 * np.pi * np.arange(n) * DT))
    z = theta + DEG * np.random.default_rng(6).standard_normal(n)
    a, v = float(z[0]), 0.0
    ref = np.empty((n, 2))
    for k, zk in enumerate(z.tolist()):
        p = a + v * DT
        a, v = p + k1 * (zk - p), v + k2 * (zk - p)
        ref[k] = a, v
    # whole grid: identical (measured 4e-4 deg) once the KLF's gain has converged
    full = run_filter(KalmanLikeFilter(KLFConfig(N=None, travel_min_deg=36.0, travel_max_deg=54.0)),
                      z, z[0])
    assert np.abs(np.degrees(full[800:, 0] - ref[800:, 0])).max() < 2e-3
    assert np.abs(full[800:, 1] - ref[800:, 1]).max() < 3e-3
    # the 16-cell window trims P at its edges (gain 1 % lower on average): close, not equal
    win = run_filter(KalmanLikeFilter(), z, z[0])
    assert np.abs(np.degrees(win[800:, 0] - ref[800:, 0])).max() < 0.06


def test_known_acceleration_gives_the_alpha_beta_tracker_with_input():
    """With a known acceleration the whole-grid KLF is the steady-state tracker of the double
    integrator with that input (predict p = a + v dt + u dt^2/2, v + u dt; correct with K1,
    K2), written out here from the model, not from ecu.estimation.klf; and accel = 0 is the model-free
    filter bit for bit."""
    k1, k2 = _dare_tracker_gains(100.0)
    n = 2000
    t = np.arange(n) * DT
    w = 2 * np.pi * 2.0
    theta = np.radians(45.0) + np.radians(6.0) * np.sin(w * t)
    acc = -np.radians(6.0) * w * w * np.sin(w * t)        # the true acceleration, known
    z = theta + DEG * np.random.default_rng(8).standard_normal(n)
    a, v = float(z[0]), 0.0
    ref = np.empty((n, 2))
    for k in range(n):
        u = float(acc[k - 1]) if k else 0.0                # acceleration over the coming period
        p, vp = a + v * DT + 0.5 * u * DT * DT, v + u * DT
        a, v = p + k1 * (z[k] - p), vp + k2 / k1 * k1 * (z[k] - p)
        ref[k] = a, v
    klf = KalmanLikeFilter(KLFConfig(N=None, travel_min_deg=36.0, travel_max_deg=54.0))
    klf.reset(float(z[0]))
    out = np.array([klf.step(float(z[k]), float(acc[k - 1]) if k else 0.0) for k in range(n)])
    assert np.abs(np.degrees(out[800:, 0] - ref[800:, 0])).max() < 2e-3
    assert np.abs(out[800:, 1] - ref[800:, 1]).max() < 3e-3
    # accel = 0: bit for bit the model-free filter
    f0 = KalmanLikeFilter()
    f0.reset(float(z[0]))
    zero = np.array([f0.step(float(zk), 0.0) for zk in z[:300]])
    np.testing.assert_array_equal(zero, run_filter(KalmanLikeFilter(), z[:300], z[0]))


# --------------------------------------------------- probability vector and the window

def test_stays_a_probability_vector_and_window_follows(throttle):
    theta, _, z_gauss, _ = throttle
    rng = np.random.default_rng(8)
    v, _ = noise("impulsive", theta.size, rng)
    z_impulsive = theta + v
    z_impulsive[::500] += 15.0 * DEG                     # and a few gross outliers
    for z in (z_gauss, z_impulsive):
        f = KalmanLikeFilter()
        f.reset(float(z[0]))
        edge = []
        for zk in z.tolist():
            f.step(zk)
            assert f.x.min() >= 0.0
            assert abs(f.x.sum() - 1.0) < 1e-12
            assert 0 <= f.offset <= f.chain.n_cells - f.dim_x
            np.testing.assert_array_equal(f.H, f.chain.centres[f.offset:f.offset + f.dim_x])
            edge.append(f.edge_mass)
        assert np.median(edge) < 1e-4
    # with Gaussian noise even the fastest transients keep the edge cells nearly empty
    f = KalmanLikeFilter()
    f.reset(float(z_gauss[0]))
    edge = []
    for zk in z_gauss.tolist():
        f.step(zk)
        edge.append(f.edge_mass)
    assert max(edge) < 0.03
    # an update cannot leave the window: a 15 deg outlier moves the estimate 1.7 deg, not the
    # linear 0.17 * 15 = 2.6 deg
    f.reset(math.radians(40.0))
    for _ in range(200):
        f.step(math.radians(40.0))
    f.step(math.radians(55.0))
    assert 1.5 < math.degrees(f.angle) - 40.0 < 2.0


def test_window_stops_at_the_ends_of_travel():
    f = KalmanLikeFilter()
    rng = np.random.default_rng(9)
    z = math.radians(0.3) + DEG * rng.standard_normal(3000)   # valve on the closed stop
    est = run_filter(f, z, 0.0)
    assert f.offset == 0
    assert est[:, 0].min() >= f.chain.centres[0] - 1e-12
    assert abs(math.degrees(np.mean(est[1000:, 0])) - 0.3) < 0.5
    assert abs(np.mean(est[1000:, 1])) < 0.2                   # no drift into the stop
    f.reset(math.radians(89.9))
    for zk in (math.radians(90.5) + DEG * rng.standard_normal(500)).tolist():
        f.step(zk)
        assert f.angle <= math.radians(90.0)
    assert f.offset == f.chain.n_cells - f.dim_x


# ----------------------------------------------------------------- the chain's phi itself

def _phi_by_definition(kern, first, offset, mean, d, N, n_cells):
    """phi from its definition, written here with numpy: F[i, j] = sum_t kern[t] [i = clip(j +
    base + t)], base = offset - new + first, new = the window centred on mean + d (round half
    to even, clamped to [0, n_cells - N])."""
    new = int(min(max(np.rint(mean + d - 0.5 * (N - 1)), 0), n_cells - N))
    base = offset - new + first
    F = np.zeros((N, N))
    cols = np.arange(N)
    for t, k in enumerate(kern):
        np.add.at(F, (np.clip(cols + base + t, 0, N - 1), cols), k)
    return new, F


@pytest.mark.parametrize("kw", [{}, {"diffusion_deg": 0.5}, {"N": 24, "motion_model": False}])
def test_transition_and_propagate_are_phi_by_definition(kw):
    chain = CellChain(KLFConfig(**kw))
    rng = np.random.default_rng(10)
    F1 = np.empty((chain.N, chain.N))
    for _ in range(300):
        offset = int(rng.integers(0, chain.n_cells - chain.N + 1))
        mean = offset + rng.uniform(-5.0, chain.N + 5.0)
        d = float(rng.choice([rng.uniform(-3, 3), rng.uniform(-60, 60)]))
        x = rng.dirichlet(np.ones(chain.N))
        first = chain.kernel(d)
        new, F2 = _phi_by_definition(chain.kernel_buf.copy(), first, offset, mean, d, chain.N, chain.n_cells)
        o1 = chain.transition(offset, mean, d, F1)
        out = np.empty(chain.N)
        o3 = chain.propagate(x, offset, mean, d, out)
        assert o1 == o3 == new
        np.testing.assert_allclose(F1, F2, atol=1e-15)
        np.testing.assert_allclose(F2 @ x, out, atol=1e-15)
        np.testing.assert_allclose(F1.sum(axis=0), 1.0, atol=1e-14)


@pytest.mark.parametrize("diffusion_deg", [None, 0.1, 0.15, 0.5])
def test_kernel_mean_and_variance(diffusion_deg):
    chain = CellChain(KLFConfig(diffusion_deg=diffusion_deg))
    for d in np.random.default_rng(11).uniform(-4.0, 4.0, 200):
        first = chain.kernel(float(d))
        k = chain.kernel_buf
        pos = first + np.arange(chain.L)
        mean = k @ pos
        f = d - math.floor(d)
        assert k.min() >= 0.0 and k.sum() == pytest.approx(1.0, abs=1e-14)
        assert mean == pytest.approx(d, abs=1e-12)
        # exactly the configured variance, floored by the interpolation's f (1 - f)
        assert k @ (pos - mean) ** 2 == pytest.approx(max(chain.var_cells, f * (1 - f)), abs=1e-12)
    assert chain.n_fold == max(1, math.ceil(chain.var_cells * 1.5 - 1e-9))


def test_default_diffusion_is_matched_to_the_tracker():
    chain = CellChain(KLFConfig())
    assert math.degrees(chain.diffusion) == pytest.approx(0.1906, abs=1e-3)
    assert chain.k1 == pytest.approx(0.1733, abs=1e-3)
    assert chain.diffusion ** 2 == pytest.approx(chain.k1 ** 2 * R1 / (1 - chain.k1), rel=1e-12)
    # w/2 <= diffusion <= w sqrt(2/3): the interpolation never exceeds it, one 3-tap stage
    assert 0.25 <= chain.var_cells <= 2.0 / 3.0


# ------------------------------------------------------------------------- odds and ends

def test_rejects_bad_configuration_and_input():
    for kw in ({"N": 1}, {"N": 361}, {"cell_width_deg": 0.7}, {"R": 0.0}, {"dt": -1e-3},
               {"projection": "none"}, {"diffusion_deg": 0.0}):
        with pytest.raises(ValueError):
            KLFConfig(**kw)
    f = KalmanLikeFilter()
    with pytest.raises(ValueError):
        f.update(float("nan"))
    with pytest.raises(ValueError):
        f.reset(float("inf"))
