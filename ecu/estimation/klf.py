"""The Kalman-like filter (KLF) of the SBCKLF controller: paper section 3.1, Eqs. 10-14.

Pure maths (no bus, no clock); one ``step(z)`` per 1 kHz control period, z the raw measured
valve angle (rad). The per-step maths is written once, in :mod:`ecu.estimation.klf_kernels`
(numba); the classes here build its constants from a :class:`KLFConfig` and wrap it with
filterpy's names. The measurements behind the choices below, and the commands that reproduce
them, are in docs/kernels.md ("estimators").

The chain and the filter
------------------------
The linear minimum-mean-square-error filter of a finite-state Markov chain (Elliott;
Ljungqvist & Sargent). The travel [0, 90] deg is cut into cells of width w on a FIXED GLOBAL
grid (centres (k + 1/2) w). e(k) is the indicator vector of the valve's cell; x estimates it
(cell probabilities). phi is column-stochastic, phi[i, j] = Pr(cell i at k+1 | cell j at k)
(the row-stochastic transition matrix is phi^T)::

    e(k+1) = phi e(k) + m(k+1),   E[m m^T | e(k)] = diag(phi e(k)) - phi diag(e(k)) phi^T
    z(k)   = H e(k) + v(k),       H = the cell centres (rad),  E[v^2] = R

    X(k+1|k)   = phi X(k|k)                                   Eq. 10
    y(k+1|k)   = H X(k+1|k)                                   Eq. 11
    G(k+1)     = P(k+1|k) H^T (H P(k+1|k) H^T + R)^-1         Eq. 12
    X(k+1|k+1) = X(k+1|k) + G(k+1) (z(k+1) - y(k+1|k))        Eq. 11
    P(k+1|k)   = phi P(k|k) phi^T + Q(k)                      Eq. 13
    Q(k)       = diag(phi X(k|k)) - phi diag(X(k|k)) phi^T    Eq. 14, the Markov-chain term
    P(k+1|k+1) = (I - G H) P(k+1|k) (I - G H)^T + G R G^T     Eq. 14, update, Joseph form

Joseph form, because P is singular: every x and e sum to 1, so P 1 = 0 (rank <= N - 1). The
product form keeps P symmetric positive semidefinite with P 1 = 0 (1^T G = 0, so
1^T (I - G H) = 1^T); P(0) = diag(x0) - x0 x0^T, the covariance of the initial indicator.

Window: N cells that follow the estimate
    The window is re-centred on the predicted mean at every prediction and the move is folded
    into phi (phi maps the old window's cells onto the new window's). Mass phi would carry past
    a window edge stays in the edge cell (phi stays column-stochastic: sum(x) = 1, Q 1 = 0). At
    the ends of travel the window stops at 0 or 90 deg and the same rule is the physical one: the
    valve rests on its stop. The edge rule also trims P, and an update cannot move the estimate
    past the window (an outlier moves it at most about half the window). ``N=None`` runs the
    whole grid.

phi: motion model plus banded random walk
    phi shifts the mass by the predicted displacement d = v dt with fractional-cell
    interpolation ([1 - f, f] over two cells) and convolves it with the random walk
    [a, 1 - 2a, a] (n-fold when wider). The interpolation already spreads the mass by f (1 - f)
    cells^2, so the walk adds only the rest: the per-step variance is exactly diffusion^2 for
    every f (when diffusion >= w/2) and the mean exactly d. ``motion_model=False`` is the plain
    walk: a fixed chain, the one the exact-filter comparisons sample.

Q from the filtered vector X(k|k)
    Q is linear in the state, so at X(k|k) = E[e(k) | z(1..k)] it is exactly the conditional
    covariance E[m m^T | z(1..k)] of the next increment, the best information available when
    predicting (Eq. 14 as printed uses X(k|k) too). It folds into the prediction,
    P(k+1|k) = phi (P - diag X(k|k)) phi^T + diag(X(k+1|k)) (= Eqs. 13-14); ``Q`` is evaluated
    on access.

Keeping x a probability vector: the moments projection
    The linear update keeps sum(x) = 1 but not x >= 0, and the spread of x is a martingale (the
    update only shifts x to first order), so x spreads until the window edges stop it; clipping
    the negative cells and renormalising (``projection="clip"``, kept for comparison) then biases
    every update. The default projection replaces X(k+1|k+1) by the maximum-entropy probability
    vector on the window with the mean and variance the filter itself computed, H X(k+1|k+1)
    (Eq. 11) and H P(k+1|k+1) H^T (Eq. 14): a sampled Gaussian exp(-(i - m)^2 / 2V),
    V >= 0.5 cells^2 so that its mean on the lattice is m to 1e-4 cells. The estimate is then
    exactly the linear KLF's in the interior, x is nonnegative and sums to 1, and truncation at
    a stop is conditioning on the valve being inside its travel.

Velocity (the backstepping law's x2)
    The velocity is the second half of a steady-state alpha-beta tracker that shares the KLF's
    angle::

        v(k+1) = v(k) + (K2 / K1) (angle(k+1|k+1) - angle(k|k) - v(k) dt)

    [K1, K2] is the steady-state Kalman gain of a double integrator driven by white
    acceleration of PSD q = ``accel_psd`` (rad^2/s^3) with measurement variance R, solved once
    at construction (``scipy.linalg.solve_discrete_are``). The chain's diffusion is matched to
    the same model, diffusion^2 = K1^2 R / (1 - K1), which makes the KLF's steady-state gain
    H G equal K1: in the interior the KLF is then exactly that tracker, with the stops and the
    probability vector on top. At a stop the angle stops moving and v decays to 0.

Model-aided motion model (``step(z, accel)``)
    phi's shift may also carry a known acceleration a over the period: d = (v + a dt / 2) dt,
    and the velocity is predicted with it, v(k+1) = v(k) + a dt + (K2 / K1) (angle(k+1|k+1) -
    angle(k|k) - v(k) dt - a dt^2 / 2): the transition matrix of the chain given the applied
    input (a controlled Markov chain, phi(u)). ``sbcklf-ma`` (``[klf-ma] model_input = true``)
    passes the acceleration of the nominal model (Eq. 9) at the last estimate and the applied
    voltage (:meth:`KalmanLikeFilter.step_input`); a = 0 is the model-free filter, bit for bit.

Disturbance observer (``disturbance_psd``, the model-aided filter only)
    A unit is never its model: its spring, limp-home and friction torques, damping and motor
    constant differ by up to 20 % (bench.variants), so the model-aided prediction carries an
    acceleration error D of Eq. 9 that the white acceleration q cannot explain, and a filter that
    trusts the model (small q) lags by it: an alpha-beta tracker with a constant acceleration
    error D settles at an angle bias D dt^2 (1 - K1) / (K2 dt). D enters where u does (matched),
    so it is estimated as one lumped input disturbance d, a random walk driven by white noise of
    PSD q_d = ``disturbance_psd`` (rad^2/s^5)::

        [angle, v, d](k+1) = F [angle, v, d](k) + [dt^2/2, dt, 0] a_model(k) + w(k)
        F = [[1, dt, dt^2/2], [0, 1, dt], [0, 0, 1]]
        Q = q [[dt^3/3, dt^2/2, 0], [dt^2/2, dt, 0], [0, 0, 0]]
            + q_d [[dt^5/20, dt^4/8, dt^3/6], [dt^4/8, dt^3/3, dt^2/2], [dt^3/6, dt^2/2, dt]]

    (the exact discrete covariances of white acceleration and of white jerk noise entering d).
    [K1, K2, K3] is that system's steady-state Kalman gain (:func:`disturbance_tracker`); the
    chain's diffusion is matched to its K1 as above, the velocity gain is K2 / K1, and d
    follows the angle's correction with K3 / K1 (:func:`ecu.estimation.klf_kernels.klf_step_input`).
    A constant d is then estimated without error and leaves no bias (the tracker is of type 3),
    and the backstepping law compensates it (ecu/control/backstepping.py). ``disturbance_psd
    = 0`` is the filter without it, bit for bit.

Calibration (ecu/calibration.toml [klf], [klf-ma]): the grid follows q (and q_d)
    The tuning (bench/tune.py) sets q with the gains, and the grid follows by one rule: cell
    width in [1.22, 2] x the matched diffusion (one 3-tap walk suffices and the interpolation
    never exceeds the diffusion), window about +-3 or more posterior standard deviations.
    q_d is a design choice, not tuned: on the nominal plant there is no model error to
    estimate, so a tuning there can only see the observer's noise and would switch it off. It
    was chosen on production variants that are neither the bench unit nor the evaluation sweep,
    each candidate with its gains tuned on the nominal plant (README, "What to expect"); the
    shipped 1e6 puts the observer's poles at 19 Hz, six times test 2's 3 Hz.

>>> klf = KalmanLikeFilter()
>>> klf.reset(math.radians(30.0))
>>> angle, velocity = klf.step(math.radians(30.0))
>>> round(math.degrees(angle), 3), round(velocity, 3)
(30.0, 0.0)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ecu.estimation import klf_kernels as kk
from ecu.estimation import fields, record
from ecu.estimation.kalman import steady_state_gain, white_acceleration_q

__all__ = ["KLFConfig", "CellChain", "CellFilter", "KalmanLikeFilter", "matched_tracker", "disturbance_tracker",
           "klf_constants", "klf_data"]

# The largest variance (cells^2) one [a, 1 - 2a, a] stage may carry: a <= 1/3 keeps the kernel
# unimodal (centre 1 - 2a >= a).
_STAGE_VAR_MAX = 2.0 / 3.0


def matched_tracker(accel_psd: float, R: float, dt: float) -> tuple[float, float, float]:
    """(K1, K2, diffusion): the steady-state gain of the white-acceleration tracker and the
    chain diffusion (rad, per step) that gives the KLF the same angle gain K1.

    Steady state of a scalar KF with per-step process variance s^2: prior variance p =
    p R / (p + R) + s^2 and gain K1 = p / (p + R), so p = K1 R / (1 - K1) and
    s^2 = p^2 / (p + R) = K1^2 R / (1 - K1).
    """
    F = np.array([[1.0, dt], [0.0, 1.0]])
    K = steady_state_gain(F, np.array([[1.0, 0.0]]), white_acceleration_q(accel_psd, dt), R)
    k1, k2 = float(K[0]), float(K[1])
    return k1, k2, math.sqrt(k1 * k1 * R / (1.0 - k1))


def disturbance_tracker(accel_psd: float, disturbance_psd: float, R: float,
                        dt: float) -> tuple[float, float, float, float]:
    """(K1, K2, K3, diffusion): the steady-state gain of [angle, velocity, disturbance] (the
    module docstring's "Disturbance observer": white acceleration of PSD ``accel_psd``, the
    disturbance a random walk of PSD ``disturbance_psd``) and the chain diffusion that gives
    the KLF the same angle gain K1 (as :func:`matched_tracker`)."""
    F = np.array([[1.0, dt, 0.5 * dt * dt], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
    Q = np.zeros((3, 3))
    Q[:2, :2] = white_acceleration_q(accel_psd, dt)
    Q += disturbance_psd * np.array([[dt ** 5 / 20.0, dt ** 4 / 8.0, dt ** 3 / 6.0],
                                     [dt ** 4 / 8.0, dt ** 3 / 3.0, dt ** 2 / 2.0],
                                     [dt ** 3 / 6.0, dt ** 2 / 2.0, dt]])
    K = steady_state_gain(F, np.array([[1.0, 0.0, 0.0]]), Q, R)
    k1, k2, k3 = float(K[0]), float(K[1]), float(K[2])
    return k1, k2, k3, math.sqrt(k1 * k1 * R / (1.0 - k1))


@dataclass(frozen=True)
class KLFConfig:
    """Settings of the Kalman-like filter and of the exact forward filter (``ecu.estimation.hmm``).

    Defaults are tuned for 1 deg RMS white noise at 1 kHz (docs/kernels.md, "estimators"):

    - ``N``: cells in the window that follows the estimate (16 = 4 deg); None: the whole travel;
    - ``cell_width_deg``: width of a cell of the global grid (0.25 deg, 360 cells over 0-90 deg);
    - ``R``: measurement-noise variance, rad^2 ((1 deg)^2);
    - ``accel_psd``: PSD q (rad^2/s^3) of the white acceleration behind the velocity tracker and,
      unless ``diffusion_deg`` is given, the matched diffusion (100 -> 0.191 deg per step);
    - ``diffusion_deg``: per-step standard deviation of the chain's random walk, deg; None: matched
      to ``accel_psd`` and ``R``;
    - ``motion_model``: shift the mass by v dt in phi (True) or a plain random walk (False);
    - ``disturbance_psd``: PSD q_d (rad^2/s^5) of the random walk of the lumped input
      disturbance the model-aided filter estimates (module docstring, "Disturbance observer");
      0: no disturbance state. Only :meth:`KalmanLikeFilter.step_input` estimates d; ``step``
      runs with the three-state model's K1, K2 all the same;
    - ``projection``: how x is made a probability vector after the linear update: "moments"
      (the default; the maximum-entropy vector with the linear update's mean and the filter's
      posterior variance) or "clip" (negative cells to 0, renormalise; for comparison);
    - ``dt``: the period, s;
    - ``travel_min_deg``, ``travel_max_deg``: the ends of the grid (the mechanical stops).
    """

    N: int | None = 16
    cell_width_deg: float = 0.25
    R: float = math.radians(1.0) ** 2
    accel_psd: float = 100.0
    diffusion_deg: float | None = None
    motion_model: bool = True
    disturbance_psd: float = 0.0
    projection: str = "moments"
    dt: float = 1e-3
    travel_min_deg: float = 0.0
    travel_max_deg: float = 90.0

    def __post_init__(self):
        def positive(name, value):
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0.0):
                raise ValueError(f"KLFConfig.{name} must be a finite number > 0, got {value!r}")

        for name in ("cell_width_deg", "R", "accel_psd", "dt"):
            positive(name, getattr(self, name))
        if self.diffusion_deg is not None:
            positive("diffusion_deg", self.diffusion_deg)
        if not (isinstance(self.disturbance_psd, (int, float)) and math.isfinite(self.disturbance_psd)
                and self.disturbance_psd >= 0.0):
            raise ValueError(f"KLFConfig.disturbance_psd must be a finite number >= 0, got {self.disturbance_psd!r}")
        if not (math.isfinite(self.travel_min_deg) and math.isfinite(self.travel_max_deg)
                and self.travel_max_deg > self.travel_min_deg):
            raise ValueError("KLFConfig: travel_max_deg must exceed travel_min_deg (both finite)")
        cells = (self.travel_max_deg - self.travel_min_deg) / self.cell_width_deg
        if abs(cells - round(cells)) > 1e-6 or round(cells) < 2:
            raise ValueError(f"KLFConfig: the travel ({self.travel_min_deg}..{self.travel_max_deg} deg)"
                             f" must be a whole number (>= 2) of {self.cell_width_deg} deg cells")
        if self.projection not in ("moments", "clip"):
            raise ValueError(f"KLFConfig.projection must be 'moments' or 'clip', got {self.projection!r}")
        if self.N is not None and not (isinstance(self.N, int) and 2 <= self.N <= round(cells)):
            raise ValueError(f"KLFConfig.N must be an integer in [2, {round(cells)}] or None, got {self.N!r}")


def klf_constants(config: KLFConfig) -> tuple[np.ndarray, np.ndarray]:
    """(constants, cell centres) of the filter ``config`` describes: the record of
    :data:`ecu.estimation.klf_kernels.KLF_CONSTANTS` and the global grid's centres (rad)."""
    c = record(kk.KLF_CONSTANTS)
    k = fields(c)
    w = math.radians(config.cell_width_deg)
    travel_min = math.radians(config.travel_min_deg)
    n_cells = int(round((config.travel_max_deg - config.travel_min_deg) / config.cell_width_deg))
    N = n_cells if config.N is None else int(config.N)
    if config.disturbance_psd > 0.0:
        k1, k2, k3, matched = disturbance_tracker(config.accel_psd, config.disturbance_psd, config.R, config.dt)
    else:
        (k1, k2, matched), k3 = matched_tracker(config.accel_psd, config.R, config.dt), 0.0
    diffusion = matched if config.diffusion_deg is None else math.radians(config.diffusion_deg)
    # per-step variance of the walk in cells^2, split into n_fold [a, 1-2a, a] stages
    var_cells = (diffusion / w) ** 2
    if not var_cells <= n_cells ** 2:   # (a period of seconds: 1e11 cells, a kernel of hundreds of GiB)
        raise ValueError(f"the KLF's random walk per step ({math.degrees(diffusion):.3g} deg RMS) is wider than its "
                         f"whole travel ({config.travel_max_deg - config.travel_min_deg:g} deg): the control "
                         f"period (actuator.control_period_s, {config.dt:g} s) or the accel_psd is far too large")
    n_fold = max(1, math.ceil(var_cells / _STAGE_VAR_MAX - 1e-12))
    k.N, k.n_cells, k.top, k.half = N, n_cells, n_cells - N, 0.5 * (N - 1)
    k.n_fold, k.L, k.var_cells = n_fold, 2 * n_fold + 2, var_cells   # taps: [1-f, f] * the walk
    k.w, k.inv_w, k.travel_min, k.cell0 = w, 1.0 / w, travel_min, travel_min / w + 0.5
    k.dt, k.d_per_v = config.dt, (config.dt / w if config.motion_model else 0.0)
    k.R, k.var_floor = float(config.R), 0.5 * w ** 2
    k.projection_clip = int(config.projection == "clip")
    k.k1, k.k2, k.diffusion, k.velocity_gain = k1, k2, diffusion, k2 / k1
    k.disturbance_gain = k3 / k1
    return c, travel_min + (np.arange(n_cells) + 0.5) * w


def klf_data(config: KLFConfig, input_model: np.ndarray | None = None) -> kk.KLFData:
    """The kernels' data of the filter ``config`` describes (fresh state); ``input_model`` the
    model-aided input's record, if any."""
    return kk.KLFData.new(*klf_constants(config), input_model)


class CellChain:
    """The cell grid and the transition matrix phi, shared by the KLF and ``ecu.estimation.hmm``.

    Global cells k = 0 .. n_cells - 1 with centres ``centres[k]`` (rad). A window is the N cells
    ``offset .. offset + N - 1``. :meth:`transition` fills phi mapping a window at ``offset``
    to the window centred on the predicted mean, for a displacement of ``d_cells`` cells.
    Every method calls the kernels of :mod:`ecu.estimation.klf_kernels`.
    """

    def __init__(self, config: KLFConfig):
        self.config = config
        self.consts, self.centres = klf_constants(config)
        k = fields(self.consts)
        self.cell_width, self.travel_min = float(k.w), float(k.travel_min)
        self.n_cells, self.N, self.L, self.n_fold = int(k.n_cells), int(k.N), int(k.L), int(k.n_fold)
        self.k1, self.k2, self.diffusion = float(k.k1), float(k.k2), float(k.diffusion)
        self.var_cells = float(k.var_cells)
        self.motion_model = bool(config.motion_model)
        self.kernel_buf = np.zeros(self.L)
        self._scratch = np.zeros(self.L + 2)
        self._eye = np.eye(self.N).reshape(-1)

    def kernel(self, d_cells: float) -> int:
        """Fill ``kernel_buf`` for a displacement of ``d_cells``; return the first tap's shift.

        Kernel = [1 - f, f] (at s, s + 1, s = floor(d), f = d - s) convolved with n_fold stages
        [a, 1 - 2a, a]; 2 n_fold a = max(var - f (1 - f), 0), so mean = d and variance = var
        (cells^2) exactly whenever var >= f (1 - f).
        """
        return kk.klf_kernel(self.consts, float(d_cells), self.kernel_buf, self._scratch)

    def transition(self, offset: int, mean_cells: float, d_cells: float, F: np.ndarray) -> int:
        """Fill ``F`` (N x N, C-contiguous) with phi; return the new window offset.

        F[i, j] = Pr(new-window cell i | old-window cell j) = sum_t kernel[t] [i = clip(j + base
        + t)]: the kernel moved from the old window to the new one, which is centred on the
        predicted mean mean_cells + d_cells; mass past an edge stays in the edge cell.
        """
        new, base = kk.klf_transition(self.consts, int(offset), float(mean_cells), float(d_cells),
                                      self.kernel_buf, self._scratch)
        kk.phi_rows(F.reshape(-1), self._eye, self.kernel_buf, base, self.N, self.L, self.N)
        return new

    def propagate(self, x: np.ndarray, offset: int, mean_cells: float, d_cells: float,
                  out: np.ndarray) -> int:
        """``out`` = phi x without forming phi; return the new offset. Same phi as
        :meth:`transition`."""
        new, base = kk.klf_transition(self.consts, int(offset), float(mean_cells), float(d_cells),
                                      self.kernel_buf, self._scratch)
        kk.phi_rows(out, x, self.kernel_buf, base, self.N, self.L, 1)
        return new

    def point_mass(self, angle_rad: float, x: np.ndarray) -> int:
        """Fill ``x`` with the two-cell interpolation of ``angle_rad``; return the window offset."""
        return kk.klf_point_mass(self.consts, float(angle_rad), x)


class CellFilter:
    """What the KLF and the exact forward filter share: the chain and its window, the state
    record (:data:`ecu.estimation.klf_kernels.KLF_STATE`: offset, angle, velocity, the known
    acceleration), the velocity tracker and the ``step`` loop. Subclasses implement
    ``predict()`` and ``update(z)``; the exact filter (``ecu.estimation.hmm``) uses :meth:`_predict_args`,
    :meth:`_rotate` and :meth:`_finish_update`."""

    def __init__(self, config: KLFConfig = KLFConfig()):
        self.config = config
        self.chain = c = CellChain(config)
        self.consts, self.centres = c.consts, c.centres
        N = c.N
        self.dim_x = N
        self.state = record(kk.KLF_STATE)
        self._s = fields(self.state)
        self.x = np.zeros(N)
        self._x_spare = np.zeros(N)
        self.x_prior = self.x
        self.R = float(config.R)
        self.velocity_gain = c.k2 / c.k1      # 1/s: v += (K2/K1) * (angle correction)
        self._allocate(N)
        self.reset(c.travel_min)

    def _allocate(self, N: int) -> None:
        """Subclass hook: allocate the filter's own arrays (called before the first reset)."""

    def reset(self, angle_rad: float, velocity_rad_s: float = 0.0) -> None:
        """Start from a point mass at ``angle_rad`` (split between the two nearest cells)."""
        if not (math.isfinite(angle_rad) and math.isfinite(velocity_rad_s)):
            raise ValueError("reset needs a finite angle and velocity")
        s = self._s
        s.offset = self.chain.point_mass(angle_rad, self.x)
        self.x_prior = self.x
        s.angle = s.y_prior = float(np.dot(self.H, self.x))
        s.v = float(velocity_rad_s)
        s.a = 0.0

    @property
    def offset(self) -> int:
        """The window's first global cell."""
        return int(self._s.offset)

    def _set_offset(self, offset: int) -> None:
        self._s.offset = offset

    @property
    def H(self) -> np.ndarray:
        """The window's cell centres (rad), a view of the global grid's."""
        o = int(self._s.offset)
        return self.centres[o:o + self.dim_x]

    @property
    def y_prior(self) -> float:
        """y(k+1|k) = H X(k+1|k), the predicted angle."""
        return float(self._s.y_prior)

    @y_prior.setter
    def y_prior(self, value: float) -> None:
        self._s.y_prior = value

    def _predict_args(self) -> tuple[int, float, float]:
        """(offset, mean in global cells, displacement (v + a dt / 2) dt in cells) for CellChain."""
        mean_cells, d_cells = kk.klf_motion(self.consts, self.state)
        return self.offset, mean_cells, d_cells

    def _rotate(self, xp: np.ndarray) -> None:
        """``xp`` (written into the free buffer) becomes x and x_prior."""
        self._x_spare, self.x, self.x_prior = self.x, xp, xp

    def _finish_update(self, angle: float) -> None:
        kk.klf_track(self.consts, self.state, angle)

    def predict(self) -> None:
        raise NotImplementedError

    def update(self, z: float) -> None:
        raise NotImplementedError

    def step(self, z: float, accel: float = 0.0) -> tuple[float, float]:
        """One period: predict(), update(z); returns (angle_rad, velocity_rad_s). ``accel``
        (rad/s^2) is a known acceleration over the period (the model-aided motion model of the
        module docstring); 0 is the model-free filter."""
        self._s.a = accel
        self.predict()
        self.update(z)
        return self.angle, self.velocity

    @property
    def angle(self) -> float:
        """The angle estimate H x (rad), after the last update (or reset)."""
        return float(self._s.angle)

    @property
    def velocity(self) -> float:
        """The velocity estimate (rad/s) of the alpha-beta tracker."""
        return float(self._s.v)

    @property
    def disturbance(self) -> float:
        """The model-aided filter's estimate of the lumped input disturbance d (rad/s^2; 0
        without the disturbance observer or with the model-free filter)."""
        return float(self._s.d)

    @property
    def edge_mass(self) -> float:
        """Probability in the two edge cells of the window (diagnostic of the window size)."""
        return float(self.x[0] + self.x[-1])

    @property
    def spread(self) -> float:
        """Standard deviation of the distribution x about its mean, rad."""
        i = np.arange(self.dim_x)
        m = float(i @ self.x)
        return math.sqrt(max(float((i * i) @ self.x) - m * m, 0.0)) * self.chain.cell_width


class KalmanLikeFilter(CellFilter):
    """The Kalman-like filter of section 3.1 (Eqs. 10-14), on a window of the cell grid: a thin
    wrapper over :mod:`ecu.estimation.klf_kernels`.

    Attributes (filterpy names): ``x`` (N,) cell probabilities (after ``predict`` the prior
    X(k+1|k), after ``update`` the posterior); ``x_prior`` (N,) X(k+1|k) of the last
    prediction; ``P`` (N, N); ``F`` = phi (N, N) and ``Q`` (N, N) of Eq. 14, both of the last
    prediction, evaluated on access; ``H`` (N,) the window's cell centres (rad); ``R``; ``G``
    (N,) the last gain; ``S`` the last innovation variance; ``y`` the last innovation;
    ``x_linear`` the linear update X(k+1|k+1) of Eq. 11 before the projection; ``offset`` the
    window's first global cell; ``clipped`` how many updates had negative cells (projection
    "clip"); ``data`` the kernels' arguments (:class:`ecu.estimation.klf_kernels.KLFData`).
    ``input_model``: the record of :data:`ecu.estimation.klf_kernels.INPUT_MODEL`
    behind :meth:`step_input` (the model-aided filter), or None.
    """

    def __init__(self, config: KLFConfig = KLFConfig(), input_model: np.ndarray | None = None):
        self.input_model = input_model
        super().__init__(config)

    def _allocate(self, N: int) -> None:
        self.data = d = kk.KLFData.new(self.consts, self.centres, self.input_model)
        self.state, self._s = d.s, fields(d.s)
        self.x, self.P, self.x_prior, self.G, self.work = d.x, d.P, d.x_prior, d.G, d.work
        self._x_filtered = d.work[:N]                    # X(k|k) of the last prediction
        self._kern = kk.work_views(d.work, N, self.chain.L)[5]
        self._eye = np.eye(N).reshape(-1)
        self._args = d[:8]

    def reset(self, angle_rad: float, velocity_rad_s: float = 0.0) -> None:
        """Point mass at ``angle_rad``; P = diag(x) - x x^T, the covariance of that indicator."""
        kk.klf_reset(*self._args, float(angle_rad), float(velocity_rad_s))

    def predict(self) -> None:
        """Eqs. 10, 13 and 14: X(k+1|k) and P(k+1|k) (and y(k+1|k), Eq. 11)."""
        kk.klf_predict(self.consts, self.state, self.centres, self.x, self.P, self.x_prior, self.work)

    def update(self, z: float) -> None:
        """Eqs. 11, 12 and 14 (Joseph form), then the projection onto probability vectors."""
        kk.klf_update(*self._args, float(z))

    def step(self, z: float, accel: float = 0.0) -> tuple[float, float]:
        """predict(), update(z) with the known acceleration ``accel`` (rad/s^2) over the period;
        returns (angle_rad, velocity_rad_s)."""
        return kk.klf_step(*self._args, float(z), float(accel))

    def step_input(self, z: float, u_volts: float) -> tuple[float, float, float]:
        """One period of the model-aided filter: the known acceleration is the input model's
        (Eq. 9, :func:`ecu.estimation.klf_kernels.model_acceleration`) at the last estimate under
        the voltage ``u_volts`` applied over the period, plus the disturbance estimate
        (:attr:`disturbance`, updated here when ``disturbance_psd`` > 0). Returns (angle_rad,
        velocity_rad_s, disturbance_rad_s2)."""
        if self.input_model is None:
            raise ValueError("step_input needs the filter's input_model")
        return kk.klf_step_input(*self.data, float(z), float(u_volts))

    @property
    def S(self) -> float:
        return float(self._s.S)

    @property
    def y(self) -> float:
        return float(self._s.y)

    @property
    def clipped(self) -> int:
        return int(self._s.clipped)

    @property
    def F(self) -> np.ndarray:
        """phi of the last prediction (N, N): the kernel's taps at rows clip(j + base + t)."""
        N = self.dim_x
        F = np.empty((N, N))
        kk.phi_rows(F.reshape(-1), self._eye, self._kern, int(self._s.shift), N, self.chain.L, N)
        return F

    @property
    def Q(self) -> np.ndarray:
        """Q(k) = diag(phi X(k|k)) - phi diag(X(k|k)) phi^T  (Eq. 14) of the last prediction."""
        F, x = self.F, self._x_filtered
        return np.diag(F @ x) - (F * x) @ F.T

    @property
    def x_linear(self) -> np.ndarray:
        """X(k+1|k+1) = X(k+1|k) + G (z - y(k+1|k)) of Eq. 11, before the projection."""
        return self.x_prior + self.G * self.y
