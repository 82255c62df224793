"""Per-step kernels of the standard Kalman filter of ``kf-stbc`` (ecu/estimation/kalman.py), numba.

State x = [theta, theta'] (rad, rad/s), measurement z = H x + v with H = [1, 0]. Discrete model
(built by :class:`ecu.estimation.kalman.StandardKalmanFilter` from Eq. 9, ZOH and Van Loan):
``x(k+1) = F x(k) + B u + B_beta beta(x(k)) + w``, ``E[w w^T] = Q``, ``E[v^2] = R``.

Arguments (filterpy names): ``c`` the constants (one-element record array of
:data:`KF_CONSTANTS`), ``s`` the scalar outputs (:data:`KF_STATE`: the last innovation ``y``
and its variance ``S``), ``F`` (2, 2), ``B`` (2, 1) for u, ``B_beta`` (2,) for beta, ``Q`` (2, 2),
``x`` (2,), ``P`` (2, 2), ``K`` (2,). The 2 x 2 products are written out on floats; the
order of the operations is part of the contract (the node and the sweeps run this code).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from ecu.estimation import fields, record

__all__ = ["KF_CONSTANTS", "KF_STATE", "KFData", "kf_beta", "kf_reset", "kf_predict", "kf_update",
           "kf_step", "exercise"]

#: Scalar constants: R (rad^2), use_beta (1: beta(x) of Eq. 9 as a known input), the nominal
#: model's ksp, theta0, Fs, TLH, J for beta, and the initial standard deviations of ``kf_reset``.
KF_CONSTANTS = np.dtype([("R", np.float64), ("use_beta", np.int64), ("ksp", np.float64),
                         ("theta0", np.float64), ("Fs", np.float64), ("TLH", np.float64),
                         ("J", np.float64), ("P0_angle", np.float64), ("P0_velocity", np.float64)])
#: Scalar outputs of the last update: the innovation y = z - H x and its variance S.
KF_STATE = np.dtype([("y", np.float64), ("S", np.float64)])


class KFData(NamedTuple):
    """Everything one filter's kernels take, in :func:`kf_step`'s argument order: the constants
    and the model matrices (shared), the outputs' record and the arrays (one filter's own)."""

    c: np.ndarray             # KF_CONSTANTS
    s: np.ndarray             # KF_STATE
    F: np.ndarray             # (2, 2)
    B: np.ndarray             # (2, 1)
    B_beta: np.ndarray        # (2,)
    Q: np.ndarray             # (2, 2)
    x: np.ndarray             # (2,)
    P: np.ndarray             # (2, 2)
    K: np.ndarray             # (2,)

    @classmethod
    def new(cls, c, F, B, B_beta, Q) -> "KFData":
        """Fresh state and arrays for the constants and the model matrices (S starts at R)."""
        s = record(KF_STATE)
        fields(s).S = fields(c).R
        as_c = np.ascontiguousarray
        return cls(c, s, as_c(F, dtype=float), as_c(np.reshape(B, (2, 1)), dtype=float),
                   as_c(B_beta, dtype=float), as_c(Q, dtype=float), np.zeros(2), np.zeros((2, 2)),
                   np.zeros(2))

    def fresh(self) -> "KFData":
        """The same filter with fresh state and arrays (one run's own)."""
        return KFData.new(self.c, self.F, self.B, self.B_beta, self.Q)


@njit(cache=True)
def kf_beta(c, x1, x2):
    """beta(x1, x2) = [ksp theta0 - Fs sgn(x2) - TLH sgn(x1 - theta0)] / J (Eq. 9), rad/s^2;
    0 when ``use_beta`` is off."""
    k = c[0]
    if k.use_beta == 0:
        return 0.0
    s2 = (1.0 if x2 > 0.0 else 0.0) - (1.0 if x2 < 0.0 else 0.0)
    s1 = (1.0 if x1 > k.theta0 else 0.0) - (1.0 if x1 < k.theta0 else 0.0)
    return (k.ksp * k.theta0 - k.Fs * s2 - k.TLH * s1) / k.J


@njit(cache=True)
def kf_reset(c, x, P, angle, velocity):
    """x = [angle, velocity], P = diag(P0_angle^2, P0_velocity^2)."""
    k = c[0]
    x[0] = angle
    x[1] = velocity
    sa = k.P0_angle
    sv = k.P0_velocity
    P[0, 0] = sa * sa
    P[0, 1] = 0.0
    P[1, 0] = 0.0
    P[1, 1] = sv * sv


@njit(cache=True)
def kf_predict(c, F, B, B_beta, Q, x, P, u):
    """Time update over one period with the voltage ``u`` held (ZOH)."""
    x1, x2 = x[0], x[1]
    f11, f12, f21, f22 = F[0, 0], F[0, 1], F[1, 0], F[1, 1]
    # x = F x + B u + B_beta beta(x(k|k))
    w = kf_beta(c, x1, x2)
    x[0] = f11 * x1 + f12 * x2 + B[0, 0] * u + B_beta[0] * w
    x[1] = f21 * x1 + f22 * x2 + B[1, 0] * u + B_beta[1] * w
    # P = F P F^T + Q
    p11, p12, p22 = P[0, 0], P[0, 1], P[1, 1]
    a11 = f11 * p11 + f12 * p12          # (F P) entries
    a12 = f11 * p12 + f12 * p22
    a21 = f21 * p11 + f22 * p12
    a22 = f21 * p12 + f22 * p22
    P[0, 0] = a11 * f11 + a12 * f12 + Q[0, 0]
    p12 = a11 * f21 + a12 * f22 + Q[0, 1]
    P[0, 1] = p12
    P[1, 0] = p12
    P[1, 1] = a21 * f21 + a22 * f22 + Q[1, 1]


@njit(cache=True)
def kf_update(c, s, x, P, K, z):
    """Measurement update with the measured angle ``z`` (rad), Joseph form."""
    if not math.isfinite(z):
        raise ValueError("measurement must be finite")
    R = c[0].R
    p11, p12, p22 = P[0, 0], P[0, 1], P[1, 1]
    # y = z - H x
    y = z - x[0]
    # S = H P H^T + R
    S = p11 + R
    # K = P H^T S^-1
    k1 = p11 / S
    k2 = p12 / S
    # x = x + K y
    x[0] += k1 * y
    x[1] += k2 * y
    # P = (I - K H) P (I - K H)^T + K R K^T,  I - K H = [[1 - k1, 0], [-k2, 1]]
    m = 1.0 - k1
    t11 = m * p11                        # ((I - K H) P) entries
    t12 = m * p12
    t21 = p12 - k2 * p11
    t22 = p22 - k2 * p12
    P[0, 0] = t11 * m + R * k1 * k1
    p12 = -t11 * k2 + t12 + R * k1 * k2
    P[0, 1] = p12
    P[1, 0] = p12
    P[1, 1] = -t21 * k2 + t22 + R * k2 * k2
    K[0] = k1
    K[1] = k2
    r = s[0]
    r.y = y
    r.S = S


@njit(cache=True)
def kf_step(c, s, F, B, B_beta, Q, x, P, K, z, u):
    """One control period: predict with the voltage ``u`` applied over the period that ended at
    this measurement, then update with ``z``; returns (angle, velocity)."""
    kf_predict(c, F, B, B_beta, Q, x, P, u)
    kf_update(c, s, x, P, K, z)
    return x[0], x[1]


def exercise() -> None:
    """Call every entry point once on small data (compiles them, or loads them from the cache)."""
    c, s = record(KF_CONSTANTS), record(KF_STATE)
    k = fields(c)
    k.R, k.J = 1e-4, 1.0
    F, B, B_beta, Q = np.eye(2), np.zeros((2, 1)), np.zeros(2), np.zeros((2, 2))
    x, P, K = np.zeros(2), np.zeros((2, 2)), np.zeros(2)
    kf_reset(c, x, P, 0.0, 0.0)
    kf_predict(c, F, B, B_beta, Q, x, P, 0.0)
    kf_update(c, s, x, P, K, 0.0)
    kf_step(c, s, F, B, B_beta, Q, x, P, K, 0.0, 0.0)
