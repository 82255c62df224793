"""A standard discrete Kalman filter on x = [theta, theta'] for the ``kf-stbc`` controller.

Pure maths (no bus, no clock). Unlike the Kalman-like filter (``ecu.estimation.klf``), here "the control
quantity will affect the state variation" (paper, section 3.1, difference 1): the prediction
runs the ECU's nominal model of the throttle (``ecu.model.NominalModel``, Eq. 9) with the
armature voltage that was applied.

Model (Eq. 9), x1 = theta, x2 = theta' (rad, rad/s), u in volts::

    x' = A x + B u + E beta(x) + E w,   A = [[0, 1], [-ksp/J, -alpha]],  B = [0, b]^T
    z  = H x + v,                      E = [0, 1]^T,  H = [1, 0],  E[v^2] = R

Discretisation (exact, at construction only, with ``scipy.linalg.expm``):

- the linear part with a zero-order hold on u (the H-bridge holds the command for one period):
  ``F = e^{A dt}``, ``B_d = int_0^dt e^{A s} ds B`` (``expm`` of the block matrix
  ``[[A, B], [0, 0]] dt``); equal to ``scipy.signal.cont2discrete(..., method='zoh')``;
- the known nonlinear term beta(x) of Eq. 9 (limp-home spring offset and Coulomb friction, an
  acceleration in rad/s^2) is treated as a second known input, held over the period and
  evaluated at the current estimate x(k|k): ``x(k+1|k) = F x + B_u u + B_beta beta(x(k|k))``,
  with ``B_beta = int_0^dt e^{A s} ds E`` (the same ZOH). This is the usual "known input"
  treatment; it is exact when beta does not switch within the period and the estimate is right.
  ``use_beta=False`` drops it and the filter is exactly the textbook linear KF
  (F, B, H, Q, R), the mode compared with ``filterpy.kalman.KalmanFilter`` in the tests;
- process noise: a continuous white acceleration w of power spectral density ``accel_psd``
  (q, rad^2/s^3) entering where the disturbance D of Eq. 9 enters. Its exact discrete covariance
  ``Q = int_0^dt e^{A s} E q E^T e^{A^T s} ds`` comes from Van Loan's matrix exponential. The
  back-EMF damping (alpha dt = 0.098) makes it 7-9 % smaller, entry by entry, than the
  double-integrator form q [[dt^3/3, dt^2/2], [dt^2/2, dt]] (:func:`white_acceleration_q`), which
  the Kalman-like filter, having no model, uses for its velocity gain.
  Default q = 100 rad^2/s^3: the same level as the Kalman-like filter (``ecu.estimation.klf``), where a
  sweep on a throttle trajectory put the position optimum between 100 and 300; it stands for the
  disturbance D and the plant's departures from the nominal model (backlash, friction spread).

Recursion (filterpy's textbook form, Joseph covariance update)::

    predict(u):  x = F x + B u (+ B_beta beta(x))        P = F P F^T + Q
    update(z):   y = z - H x    S = H P H^T + R    K = P H^T S^-1
                 x = x + K y    P = (I - K H) P (I - K H)^T + K R K^T

``step(z, u_volts)`` is one control period: ``predict(u_volts)`` with the voltage applied over
the period that ended at this measurement, then ``update(z)``; it returns (angle, velocity).
The per-step maths is written once, in :mod:`ecu.estimation.kf_kernels` (numba; the node and the
compiled sweeps call it); this class builds its matrices and constants and wraps it. Measured
accuracy and step costs: docs/kernels.md ("estimators").

>>> kf = StandardKalmanFilter()
>>> kf.reset(0.5)
>>> angle, velocity = kf.step(0.5, 0.0)
>>> abs(angle - 0.5) < 1e-3
True
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm, solve_discrete_are

from ecu.estimation import fields, kf_kernels as kfk, record
from ecu.model import NominalModel

__all__ = ["KFConfig", "StandardKalmanFilter", "white_acceleration_q", "zoh_discretise",
           "van_loan_q", "steady_state_gain", "kf_constants", "kf_data", "continuous_model"]


def white_acceleration_q(accel_psd: float, dt: float) -> np.ndarray:
    """Q of a double integrator driven by continuous white acceleration of PSD ``accel_psd``.

    Q = q [[dt^3/3, dt^2/2], [dt^2/2, dt]] (the "continuous white noise acceleration" model).
    """
    return accel_psd * np.array([[dt ** 3 / 3.0, dt ** 2 / 2.0], [dt ** 2 / 2.0, dt]])


def zoh_discretise(A: np.ndarray, B: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation: F = e^{A dt}, B_d = int_0^dt e^{A s} ds B."""
    A = np.atleast_2d(np.asarray(A, dtype=float))
    B = np.asarray(B, dtype=float).reshape(A.shape[0], -1)
    n, m = B.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n] = A
    M[:n, n:] = B
    E = expm(M * dt)
    return E[:n, :n], E[:n, n:]


def van_loan_q(A: np.ndarray, G: np.ndarray, accel_psd: float, dt: float) -> np.ndarray:
    """Q = int_0^dt e^{A s} G q G^T e^{A^T s} ds by Van Loan's method (exact)."""
    A = np.atleast_2d(np.asarray(A, dtype=float))
    G = np.asarray(G, dtype=float).reshape(A.shape[0], -1)
    n = A.shape[0]
    M = np.zeros((2 * n, 2 * n))
    M[:n, :n] = -A
    M[:n, n:] = G @ G.T * accel_psd
    M[n:, n:] = A.T
    E = expm(M * dt)
    Fd = E[n:, n:].T
    Q = Fd @ E[:n, n:]
    return 0.5 * (Q + Q.T)


def steady_state_gain(F: np.ndarray, H: np.ndarray, Q: np.ndarray, R: float) -> np.ndarray:
    """Steady-state (a-posteriori) Kalman gain K = P H^T (H P H^T + R)^-1, P from the DARE."""
    H = np.atleast_2d(H)
    P = solve_discrete_are(F.T, H.T, Q, np.atleast_2d(R))
    return (P @ H.T / (H @ P @ H.T + R)).ravel()


@dataclass(frozen=True)
class KFConfig:
    """Settings of :class:`StandardKalmanFilter` (SI units; defaults for 1 deg RMS at 1 kHz).

    - ``R``: measurement-noise variance, rad^2 (default (1 deg)^2, the sensor's RMS noise);
    - ``accel_psd``: PSD q of the white acceleration of the process-noise model, rad^2/s^3;
    - ``dt``: the control period, s;
    - ``use_beta``: add the known nonlinear term beta(x_hat) of Eq. 9 as a known input
      (False: the pure linear textbook KF);
    - ``P0_angle_deg``, ``P0_velocity``: initial standard deviations set by ``reset``.
    """

    R: float = math.radians(1.0) ** 2
    accel_psd: float = 100.0
    dt: float = 1e-3
    use_beta: bool = True
    P0_angle_deg: float = 1.0
    P0_velocity: float = 1.0

    def __post_init__(self):
        for name in ("R", "accel_psd", "dt", "P0_angle_deg", "P0_velocity"):
            value = getattr(self, name)
            if not math.isfinite(value) or value < 0.0 or (name in ("R", "dt") and value == 0.0):
                raise ValueError(f"KFConfig.{name} must be a finite number > 0 (>= 0 for "
                                 f"accel_psd and P0), got {value}")


def kf_constants(config: KFConfig, model: NominalModel) -> np.ndarray:
    """The scalar constants of :data:`ecu.estimation.kf_kernels.KF_CONSTANTS` for ``config`` and
    the nominal model (beta's parameters)."""
    c = record(kfk.KF_CONSTANTS)
    k = fields(c)
    k.R, k.use_beta = float(config.R), int(bool(config.use_beta))
    k.ksp, k.theta0, k.Fs, k.TLH, k.J = model.ksp, model.theta0, model.Fs, model.TLH, model.J
    k.P0_angle, k.P0_velocity = math.radians(config.P0_angle_deg), config.P0_velocity
    return c


def continuous_model(model: NominalModel) -> np.ndarray:
    """A of Eq. 9, x' = A x + B u + E (beta + w): [[0, 1], [-ksp/J, -alpha]]."""
    return np.array([[0.0, 1.0], [-model.spring_rate, -model.alpha]])


def kf_data(config: KFConfig, model: NominalModel) -> kfk.KFData:
    """The kernels' data of the filter (fresh state): constants, F, B, B_beta and Q of the
    discretised model, x, P, K."""
    dt = config.dt
    # continuous model, Eq. 9: x' = A x + B u + E (beta + w)
    A = continuous_model(model)
    E = np.array([[0.0], [1.0]])
    Bc = np.array([[0.0], [model.b]])
    # F = e^{A dt}, [B_u, B_beta] = int_0^dt e^{A s} ds [B, E]   (ZOH, exact)
    F, Bd = zoh_discretise(A, np.hstack([Bc, E]), dt)
    # Q = int_0^dt e^{A s} E q E^T e^{A^T s} ds   (continuous white acceleration, Van Loan)
    Q = van_loan_q(A, E, config.accel_psd, dt)
    return kfk.KFData.new(kf_constants(config, model), F, Bd[:, :1], Bd[:, 1], Q)


class StandardKalmanFilter:
    """Discrete Kalman filter on [theta, theta'] with the armature voltage as control input: a
    thin wrapper over :mod:`ecu.estimation.kf_kernels`.

    Attributes (filterpy names): ``x`` (2,), ``P`` (2, 2), ``F`` (2, 2), ``B`` (2, 1) for u,
    ``B_beta`` (2,) for beta, ``H`` (1, 2), ``Q`` (2, 2), ``R`` (float), ``K`` (2,) the last
    gain, ``y`` the last innovation, ``S`` its variance; ``data`` the kernels' arguments
    (:class:`ecu.estimation.kf_kernels.KFData`).
    """

    def __init__(self, config: KFConfig = KFConfig(), model: NominalModel = NominalModel()):
        self.config = config
        self.model = model
        self.A = continuous_model(model)
        self.data = d = kf_data(config, model)
        self.F, self.B, self.B_beta, self.Q = d.F, d.B, d.B_beta, d.Q
        self.H = np.array([[1.0, 0.0]])
        self.R = float(config.R)
        self.use_beta = bool(config.use_beta)
        self.consts, self.state = d.c, d.s
        self._s = fields(d.s)
        self.x, self.P, self.K = d.x, d.P, d.K
        self._model = (d.F, d.B, d.B_beta, d.Q)
        self.reset(model.theta0)

    def reset(self, angle_rad: float, velocity_rad_s: float = 0.0) -> None:
        """Start at ``angle_rad`` with the configured initial uncertainty."""
        kfk.kf_reset(self.consts, self.x, self.P, float(angle_rad), float(velocity_rad_s))

    def predict(self, u_volts: float = 0.0) -> None:
        """Time update over one period with the voltage ``u_volts`` held (ZOH)."""
        kfk.kf_predict(self.consts, *self._model, self.x, self.P, float(u_volts))

    def update(self, z: float) -> None:
        """Measurement update with the measured angle ``z`` (rad), Joseph form."""
        kfk.kf_update(self.consts, self.state, self.x, self.P, self.K, float(z))

    def step(self, z: float, u_volts: float) -> tuple[float, float]:
        """predict(u_volts) then update(z); returns (angle_rad, velocity_rad_s)."""
        return kfk.kf_step(*self.data, float(z), float(u_volts))

    @property
    def y(self) -> float:
        return float(self._s.y)

    @property
    def S(self) -> float:
        return float(self._s.S)

    @property
    def angle(self) -> float:
        return float(self.x[0])

    @property
    def velocity(self) -> float:
        return float(self.x[1])
