"""The Kalman-like filter (KLF) of the SBCKLF controller: paper section 3.1, Eqs. 10-14.

Pure maths (no bus, no clock); one ``step(z)`` per 1 kHz control period, z the raw measured
valve angle (rad). Every number below is measured (``tests/test_klf.py`` and the sweeps
described; seeded, 1 deg RMS white noise, 1 kHz; "throttle trajectory" = holds, steps, ramps,
2 and 5 Hz sines between 10 and 80 deg, peak 12.8 rad/s and 1340 rad/s^2, 3 seeds).

The chain and the filter
------------------------
The linear minimum-mean-square-error filter of a finite-state Markov chain (Elliott;
Ljungqvist & Sargent). The travel [0, 90] deg is cut into cells of 0.25 deg on a FIXED GLOBAL
grid (360 cells, centres (k + 1/2) w). e(k) is the indicator vector of the valve's cell; x
estimates it (cell probabilities). phi is column-stochastic, phi[i, j] = Pr(cell i at k+1 | cell
j at k) (the row-stochastic transition matrix is phi^T)::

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
1^T (I - G H) = 1^T), which the tests check; P(0) = diag(x0) - x0 x0^T, the covariance of the
initial indicator.

Window: N = 16 cells (4 deg) that follow the estimate
    The whole travel (N = 360) would need 360^3 products per step. The window is re-centred on
    the predicted mean at every prediction and the move is folded into phi (phi maps the old
    window's cells onto the new window's), so it costs nothing. Mass phi would carry past a
    window edge stays in the edge cell (phi stays column-stochastic: sum(x) = 1, Q 1 = 0). At the
    ends of travel the window stops at 0 or 90 deg and the same rule is the physical one: the
    valve rests on its stop. Measured (throttle trajectory; N = 12 / 16 / 20 / 24): angle RMS
    0.480 / 0.462 / 0.455 / 0.452 deg, largest edge-cell mass 7e-2 / 7e-3 / 2e-4 / 1e-6 (the
    median at N = 16 is 3e-5), step cost 13.3 / 13.8 / 15.6 / 17.5 us. N = 16 is the widest
    window inside the time budget. Two side effects, both measured: the edge rule also trims
    P, so the gain H G runs 1 % below its whole-grid value on average; and an update cannot move
    the estimate past the window: it falls short of the linear update by 1 % for a 5 deg
    innovation, 13 % for 10 deg, and no outlier moves the estimate more than 1.8 deg.
    ``N=None`` runs the whole grid.

phi: motion model plus banded random walk
    phi shifts the mass by the predicted displacement d = v dt with fractional-cell
    interpolation ([1 - f, f] over two cells) and convolves it with the random walk
    [a, 1 - 2a, a] (n-fold when wider). The interpolation already spreads the mass by f (1 - f)
    cells^2, so the walk adds only the rest: the per-step variance is exactly diffusion^2 for
    every f (when diffusion >= w/2) and the mean exactly d. Measured on the throttle trajectory:
    0.465 deg RMS with the motion model against 0.594 deg for the best plain walk (0.6 deg per
    step, the best of a 0.2-1.5 deg sweep), which needs a wide walk to follow ramps and is
    then noisy when the valve is still (0.57 against 0.39 deg). ``motion_model=False`` is the
    plain walk: a fixed chain, the one the exact-filter comparisons sample.

Q from the filtered vector X(k|k)
    Q is linear in the state, so at X(k|k) = E[e(k) | z(1..k)] it is exactly the conditional
    covariance E[m m^T | z(1..k)] of the next increment, the best information available when
    predicting (Eq. 14 as printed uses X(k|k) too). The data-free marginal of the chain (what
    a fixed-gain "best linear" filter would use) has no meaning on a window that follows the
    estimate. In the interior the choice cannot change the angle: H Q H^T is the kernel's
    variance for any probability vector. Measured: Q from X(k|k) 0.462 deg, from X(k|k-1)
    0.466 deg on the throttle trajectory, identical near a stop. X(k|k) also lets Q fold into
    the prediction, P(k+1|k) = phi (P - diag X(k|k)) phi^T + diag(X(k+1|k)) (= Eqs. 13-14),
    four numpy calls fewer; ``Q`` is evaluated on access.

Keeping x a probability vector: the moments projection
    The linear update keeps sum(x) = 1 but not x >= 0, and on a fine grid a worse thing
    happens: the spread of x is a martingale (the update only shifts x to first order, so the
    diffusion phi adds each step is taken out only on average, with no restoring force) and
    x spreads until the window edges stop it. Clipping the negative cells and renormalising
    (``projection="clip"``) then biases every update: 0.87 deg RMS on the throttle trajectory,
    spread 0.85 deg against an error of 0.45. The default projection replaces X(k+1|k+1) by the
    maximum-entropy probability vector on the window with the mean and variance the filter
    itself computed, H X(k+1|k+1) (Eq. 11) and H P(k+1|k+1) H^T (Eq. 14): a sampled Gaussian
    exp(-(i - m)^2 / 2V), V >= 0.5 cells^2 so that its mean on the lattice is m to 1e-4
    cells. The estimate is then exactly the linear KLF's in the interior, x is nonnegative and
    sums to 1, its spread equals the filter's own error (0.41 deg), and truncation at a stop is
    conditioning on the valve being inside its travel. 0.465 deg RMS.

Velocity (the backstepping law's x2)
    A raw difference of 1 deg RMS noise at 1 kHz is 25 rad/s RMS. The velocity is the second
    half of a steady-state alpha-beta tracker that shares the KLF's angle::

        v(k+1) = v(k) + (K2 / K1) (angle(k+1|k+1) - angle(k|k) - v(k) dt)

    [K1, K2] is the steady-state Kalman gain of a double integrator driven by white
    acceleration of PSD q = ``accel_psd`` (rad^2/s^3) with measurement variance R, solved once
    at construction (``scipy.linalg.solve_discrete_are``). The chain's diffusion is matched to
    the same model, diffusion^2 = K1^2 R / (1 - K1), which makes the KLF's steady-state gain
    H G equal K1: in the interior the KLF is then exactly that tracker (tested: 4e-4 deg on the
    whole grid), with the stops and the probability vector on top. At a stop the angle stops
    moving and v decays to 0 instead of pushing on. Default q = 100 (K1 = 0.173, K2 = 16.5 1/s,
    diffusion 0.191 deg): on the throttle trajectory q = 30 / 100 / 300 / 1000 give 0.64 / 0.46 /
    0.44 / 0.47 deg RMS (0.42 / 0.39 / 0.42 / 0.47 while still) and 1.35 / 1.09 / 1.05 / 1.29 rad/s;
    100 holds best. The cell width then sits in [1.22, 2] x diffusion, where one 3-tap walk
    suffices and the interpolation never exceeds the diffusion: 0.25 deg.
    Velocity error on the throttle trajectory: 1.09 rad/s RMS (raw difference 24.8).

Model-aided motion model (``step(z, accel)``)
    phi's shift may also carry a known acceleration a over the period: d = (v + a dt / 2) dt,
    and the velocity is predicted with it, v(k+1) = v(k) + a dt + (K2 / K1) (angle(k+1|k+1) -
    angle(k|k) - v(k) dt - a dt^2 / 2). That is the transition matrix of the chain given the
    applied input (a controlled Markov chain, phi(u)), and in the interior the KLF is then the
    alpha-beta tracker with a known input. ``sbcklf`` with ``[klf] model_input = true`` passes
    the acceleration of the nominal model (Eq. 9) at the last estimate and the applied voltage
    (ecu/controllers/backstepping.py); a = 0 is the model-free filter above, bit for bit.

Calibration (ecu/calibration.toml [klf]): the grid follows q
    The defaults above are the filter's best in isolation. In the closed loop the one tuning
    procedure (bench/tune.py) sets q with the gains, and the grid follows by the same rule, cell
    width in [1.22, 2] x the matched diffusion, window about +-3 or more posterior standard
    deviations:

    * model-free (``model_input = false``): q = 3373 (K1 = 0.368, K2 = 83.7 1/s), diffusion
      0.463 deg, 12 cells of 0.75 deg. Measured at that q (a 1 Hz, 30 deg sine plus steps,
      1 deg Gaussian noise, 20 s): 16 x 0.25 deg needs a 6-fold walk (14 taps), its 4 deg
      window holds up to 0.2 of the mass in the edge cells, 0.520 deg RMS, 19.2 us per step;
      12 x 0.75 deg holds at most 3e-3, 0.536 deg RMS, 13.4 us;
    * model-aided (``model_input = true``, the shipped calibration): the motion model knows the
      acceleration, so the tracker trusts it: q = 1.03 (K1 = 0.059, K2 = 1.8 1/s), diffusion
      0.061 deg, 16 cells of 0.1 deg (1.6 deg, +-3.2 posterior standard deviations of 0.25
      deg). Grids of 12-20 cells of 0.1-0.15 deg score within 0.02 deg of each other on test 1
      and test 2 (bench.inprocess, seed 0).

Accuracy, cost
    On trajectories sampled from the chain (plain walk, Gaussian noise) the KLF's MSE is 1.01
    to 1.02 times the exact filter's (``ecu.hmm``, the conditional mean) and 0.17 of the raw
    measurement's; with bimodal or impulsive noise the exact filter, which uses the density,
    is 1.15-1.29 times better, the linear KLF cannot be. ``step()``: median 13.7-14.1 us, p99
    25-35 us over 20,000 calls on this 2-core machine (CPython 3.11, numpy 2.4; the host's
    timing varies up to 2x between runs).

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

from ecu.kalman import steady_state_gain, white_acceleration_q

__all__ = ["KLFConfig", "CellChain", "CellFilter", "KalmanLikeFilter", "matched_tracker"]

# The largest variance (cells^2) one [a, 1 - 2a, a] stage may carry: a <= 1/3 keeps the kernel
# unimodal (centre 1 - 2a >= a).
_STAGE_VAR_MAX = 2.0 / 3.0
# Above this many doubles the shift matrices are not tabulated (the whole-travel reference).
_STACK_MAX_DOUBLES = 2_000_000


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


@dataclass(frozen=True)
class KLFConfig:
    """Settings of the Kalman-like filter and of the exact forward filter (``ecu.hmm``).

    Defaults are tuned for 1 deg RMS white noise at 1 kHz (see the module docstring):

    - ``N``: cells in the window that follows the estimate (16 = 4 deg); None: the whole travel;
    - ``cell_width_deg``: width of a cell of the global grid (0.25 deg, 360 cells over 0-90 deg);
    - ``R``: measurement-noise variance, rad^2 ((1 deg)^2);
    - ``accel_psd``: PSD q (rad^2/s^3) of the white acceleration behind the velocity tracker and,
      unless ``diffusion_deg`` is given, the matched diffusion (100 -> 0.191 deg per step);
    - ``diffusion_deg``: per-step standard deviation of the chain's random walk, deg; None: matched
      to ``accel_psd`` and ``R``;
    - ``motion_model``: shift the mass by v dt in phi (True) or a plain random walk (False);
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


class CellChain:
    """The cell grid and the transition matrix phi, shared by the KLF and ``ecu.hmm``.

    Global cells k = 0 .. n_cells - 1 with centres ``centres[k]`` (rad). A window is the N cells
    ``offset .. offset + N - 1``. :meth:`transition` fills phi mapping a window at ``offset``
    to the window centred on the predicted mean, for a displacement of ``d_cells`` cells.
    """

    def __init__(self, config: KLFConfig):
        self.config = config
        self.cell_width = math.radians(config.cell_width_deg)
        self.travel_min = math.radians(config.travel_min_deg)
        self.n_cells = int(round((config.travel_max_deg - config.travel_min_deg) / config.cell_width_deg))
        self.N = self.n_cells if config.N is None else int(config.N)
        self.centres = self.travel_min + (np.arange(self.n_cells) + 0.5) * self.cell_width
        self.k1, self.k2, matched = matched_tracker(config.accel_psd, config.R, config.dt)
        self.diffusion = matched if config.diffusion_deg is None else math.radians(config.diffusion_deg)
        self.motion_model = bool(config.motion_model)
        # per-step variance of the walk in cells^2, split into n_fold [a, 1-2a, a] stages
        self.var_cells = (self.diffusion / self.cell_width) ** 2
        self.n_fold = max(1, math.ceil(self.var_cells / _STAGE_VAR_MAX - 1e-12))
        self.L = 2 * self.n_fold + 2          # taps: shift [1-f, f] convolved with the walk
        # the n-fold walk [a, 1-2a, a]^n in closed form: tap m (0..2n) is
        # sum_p M[m, p] a^p (1-2a)^(n-p), M[m, p] = sum over k of the multinomial
        # n! / (i! j! k!) with i + k = p (a-steps down and up), j = n - p, m = j + 2k
        n = self.n_fold
        M = np.zeros((2 * n + 1, n + 1))
        for p in range(n + 1):
            for k in range(p + 1):
                i, j = p - k, n - p
                M[j + 2 * k, p] += math.factorial(n) // (math.factorial(i) * math.factorial(j) * math.factorial(k))
        self._walk_M = M
        self._powers = np.arange(n + 1)
        self.kernel_buf = np.zeros(self.L)
        N, L = self.N, self.L
        # shifts s in [-smax, smax]: beyond +-(N + L - 2) every tap sends all mass to one edge
        self._smax = N + L
        n_shift = 2 * self._smax + 1
        self._cols = np.arange(N)
        self._conv_index = np.arange(N + L - 1)
        if n_shift * N * N <= _STACK_MAX_DOUBLES:
            stack = np.zeros((n_shift, N, N))
            for i, s in enumerate(range(-self._smax, self._smax + 1)):
                stack[i, np.clip(self._cols + s, 0, N - 1), self._cols] = 1.0
            self._stack = stack.reshape(n_shift, N * N)
        else:
            self._stack = None
        self._stack_top = n_shift - L
        self._half = 0.5 * (N - 1)
        self._top = self.n_cells - N
        self.centres_row = self.centres[None, :]

    def kernel(self, d_cells: float) -> int:
        """Fill ``kernel_buf`` for a displacement of ``d_cells``; return the first tap's shift.

        Kernel = [1 - f, f] (at s, s + 1, s = floor(d), f = d - s) convolved with n_fold stages
        [a, 1 - 2a, a]; 2 n_fold a = max(var - f (1 - f), 0), so mean = d and variance = var
        (cells^2) exactly whenever var >= f (1 - f).
        """
        s = math.floor(d_cells)
        f = d_cells - s
        g = 1.0 - f
        var_walk = self.var_cells - f * g
        if var_walk < 0.0:
            var_walk = 0.0
        n = self.n_fold
        a = var_walk / (2 * n)
        k = self.kernel_buf
        if n == 1:
            c = 1.0 - 2.0 * a
            k[0] = g * a
            k[1] = g * c + f * a
            k[2] = g * a + f * c
            k[3] = f * a
        else:
            c = 1.0 - 2.0 * a
            walk = self._walk_M @ np.array([a ** p * c ** (n - p) for p in range(n + 1)])
            # convolved with the shift [g, f]
            k[:-1] = g * walk
            k[-1] = 0.0
            k[1:] += f * walk
        return s - n

    def window_offset(self, mean_cells: float) -> int:
        """Offset of the window centred on ``mean_cells`` (global cell coordinates), clamped."""
        o = int(round(mean_cells - self._half))
        return 0 if o < 0 else (self._top if o > self._top else o)

    def transition(self, offset: int, mean_cells: float, d_cells: float, F: np.ndarray) -> int:
        """Fill ``F`` (N x N, C-contiguous) with phi; return the new window offset.

        F[i, j] = Pr(new-window cell i | old-window cell j) = sum_t kernel[t] [i = clip(j + base
        + t)]: the kernel of :meth:`kernel` moved from the old window to the new one, which is
        centred on the predicted mean mean_cells + d_cells; mass past an edge stays in the edge
        cell. (The arithmetic of :meth:`kernel` and :meth:`window_offset` is inlined here: this
        runs every control period.)
        """
        if self.n_fold == 1:
            s = math.floor(d_cells)
            f = d_cells - s
            g = 1.0 - f
            a = 0.5 * (self.var_cells - f * g)
            if a < 0.0:
                a = 0.0
            c = 1.0 - 2.0 * a
            k = self.kernel_buf
            k[0] = g * a
            k[1] = g * c + f * a
            k[2] = g * a + f * c
            k[3] = f * a
            first = s - 1
        else:
            first = self.kernel(d_cells)
        new = int(round(mean_cells + d_cells - self._half))
        if new < 0:
            new = 0
        elif new > self._top:
            new = self._top
        base = offset - new + first               # shift of the first tap, window coordinates
        stack = self._stack
        if stack is not None:
            i0 = base + self._smax
            top = self._stack_top
            i0 = 0 if i0 < 0 else (top if i0 > top else i0)
            np.dot(self.kernel_buf, stack[i0:i0 + self.L], out=F.reshape(-1))
        else:
            F.fill(0.0)
            cols, N = self._cols, self.N
            for t in range(self.L):
                np.add.at(F, (np.clip(cols + base + t, 0, N - 1), cols), self.kernel_buf[t])
        return new

    def propagate(self, x: np.ndarray, offset: int, mean_cells: float, d_cells: float,
                  out: np.ndarray) -> int:
        """``out`` = phi x without forming phi (a convolution, for large windows); return the new
        offset. Same phi as :meth:`transition`."""
        first = self.kernel(d_cells)
        new = self.window_offset(mean_cells + d_cells)
        base = offset - new + first
        spread = np.convolve(x, self.kernel_buf)          # spread[j + t] += k[t] x[j]
        target = np.clip(self._conv_index + base, 0, self.N - 1)
        out[:] = np.bincount(target, weights=spread, minlength=self.N)
        return new

    def point_mass(self, angle_rad: float, x: np.ndarray) -> int:
        """Fill ``x`` with the two-cell interpolation of ``angle_rad``; return the window offset."""
        m = (angle_rad - self.travel_min) / self.cell_width - 0.5
        m = min(max(m, 0.0), self.n_cells - 1.0)
        offset = self.window_offset(m)
        p = m - offset
        j = min(int(math.floor(p)), self.N - 2)
        f = p - j
        x.fill(0.0)
        x[j] = 1.0 - f
        x[j + 1] = f
        return offset


class CellFilter:
    """What the KLF and the exact forward filter share: the chain and its window, the
    velocity tracker, ``reset`` and the ``step`` loop. Subclasses implement ``predict()`` (with
    :meth:`_predict_args` and :meth:`_rotate`) and ``update(z)`` (ending with
    :meth:`_finish_update`)."""

    def __init__(self, config: KLFConfig = KLFConfig()):
        self.config = config
        self.chain = c = CellChain(config)
        N = c.N
        self.dim_x = N
        # three rotating buffers: the current x, X(k|k) of the last prediction, a free one
        self.x = np.zeros(N)
        self._x_filtered = np.zeros(N)
        self._x_spare = np.zeros(N)
        self.x_prior = self.x
        self.R = float(config.R)
        self.offset = 0
        self.velocity_gain = c.k2 / c.k1      # 1/s: v += (K2/K1) * (angle correction)
        self._dt = float(config.dt)
        self._d_per_v = config.dt / c.cell_width if c.motion_model else 0.0
        self._inv_w = 1.0 / c.cell_width
        self._cell0 = c.travel_min / c.cell_width + 0.5
        self.y_prior = 0.0                   # y(k+1|k), the predicted angle
        self._angle = 0.0
        self._v = 0.0
        self._a = 0.0                        # known acceleration over the coming period, rad/s^2
        self._set_offset(0)
        self._allocate(N)
        self.reset(c.travel_min)

    def _allocate(self, N: int) -> None:
        """Subclass hook: allocate the filter's own arrays (called before the first reset)."""

    def reset(self, angle_rad: float, velocity_rad_s: float = 0.0) -> None:
        """Start from a point mass at ``angle_rad`` (split between the two nearest cells)."""
        if not (math.isfinite(angle_rad) and math.isfinite(velocity_rad_s)):
            raise ValueError("reset needs a finite angle and velocity")
        c = self.chain
        self._set_offset(c.point_mass(angle_rad, self.x))
        self.x_prior = self.x
        self._x_filtered[:] = self.x
        self._angle = float(np.dot(self.H, self.x))
        self.y_prior = self._angle
        self._v = float(velocity_rad_s)

    def _set_offset(self, offset: int) -> None:
        self.offset = offset
        self.H = self.chain.centres[offset:offset + self.dim_x]
        self._H_row = self.chain.centres_row[:, offset:offset + self.dim_x]
        self._H0 = float(self.H[0])

    def _predict_args(self) -> tuple[int, float, float]:
        """(offset, mean in global cells, displacement (v + a dt / 2) dt in cells) for CellChain."""
        return (self.offset, self._angle * self._inv_w - self._cell0,
                (self._v + 0.5 * self._a * self._dt) * self._d_per_v)

    def _rotate(self, xp: np.ndarray) -> None:
        """``xp`` (written into the free buffer) becomes x and x_prior; the old x is X(k|k)."""
        self._x_spare, self._x_filtered, self.x, self.x_prior = self._x_filtered, self.x, xp, xp

    def _finish_update(self, angle: float) -> None:
        # alpha-beta velocity: v += a dt + (K2/K1) (angle(k+1|k+1) - angle(k|k) - v dt - a dt^2/2)
        v, a, dt = self._v, self._a, self._dt
        self._v = v + a * dt + self.velocity_gain * (angle - self._angle - v * dt - 0.5 * a * dt * dt)
        self._angle = angle

    def predict(self) -> None:
        raise NotImplementedError

    def update(self, z: float) -> None:
        raise NotImplementedError

    def step(self, z: float, accel: float = 0.0) -> tuple[float, float]:
        """One period: predict(), update(z); returns (angle_rad, velocity_rad_s). ``accel``
        (rad/s^2) is a known acceleration over the period (the model-aided motion model of the
        module docstring); 0 is the model-free filter."""
        self._a = accel
        self.predict()
        self.update(z)
        return self._angle, self._v

    @property
    def angle(self) -> float:
        """The angle estimate H x (rad), after the last update (or reset)."""
        return self._angle

    @property
    def velocity(self) -> float:
        """The velocity estimate (rad/s) of the alpha-beta tracker."""
        return self._v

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
    """The Kalman-like filter of section 3.1 (Eqs. 10-14), on a window of the cell grid.

    Attributes (filterpy names): ``x`` (N,) cell probabilities (after ``predict`` the prior
    X(k+1|k), after ``update`` the posterior); ``x_prior``; ``P`` (N, N); ``F`` = phi (N, N);
    ``Q`` (N, N) of Eq. 14, evaluated on access from the last prediction; ``H`` (N,) the window's
    cell centres (rad); ``R``; ``G`` (N,) the last gain; ``S`` the last innovation variance;
    ``y`` the last innovation; ``x_linear`` the linear update X(k+1|k+1) of Eq. 11 before the
    projection; ``offset`` the window's first global cell; ``clipped`` how many updates had
    negative cells.
    """

    def _allocate(self, N: int) -> None:
        self.F = np.eye(N)
        self.P = np.zeros((N, N))
        self.G = np.zeros(N)
        self.S = 0.0
        self.y = 0.0
        self.clipped = 0
        self._clip = self.config.projection == "clip"
        self._T = np.zeros((N, N))
        self._A = np.zeros((N, N))
        self._AT = self._A.T                              # views, kept in step with F and A
        self._FT = self.F.T
        self._I = np.eye(N)
        self._PHt = np.zeros(N)
        self._P_diag = self.P.reshape(-1)[::N + 1]      # writable view of diag(P)
        self._G_col = self.G[:, None]
        self._G_row = self.G[None, :]
        i = np.arange(N, dtype=float)
        self._poly = np.vstack([i * i, i, np.ones(N)])   # exponent of the projection
        self._coef = np.zeros(3)
        self._moments = np.vstack([np.ones(N), i])       # sum and first moment (cells)
        self._w = self.chain.cell_width
        self._var_floor = 0.5 * self._w ** 2             # rad^2, see update()

    def reset(self, angle_rad: float, velocity_rad_s: float = 0.0) -> None:
        """Point mass at ``angle_rad``; P = diag(x) - x x^T, the covariance of that indicator."""
        super().reset(angle_rad, velocity_rad_s)
        x = self.x
        self.F[:] = np.eye(self.dim_x)
        np.multiply(x[:, None], -x[None, :], out=self.P)
        self._P_diag += x
        self.clipped = 0
        self.y = 0.0
        self.G.fill(0.0)

    @property
    def Q(self) -> np.ndarray:
        """Q(k) = diag(phi X(k|k)) - phi diag(X(k|k)) phi^T  (Eq. 14) of the last prediction."""
        F, x = self.F, self._x_filtered
        return np.diag(F @ x) - (F * x) @ F.T

    @property
    def x_linear(self) -> np.ndarray:
        """X(k+1|k+1) = X(k+1|k) + G (z - y(k+1|k)) of Eq. 11, before the projection."""
        return self.x_prior + self.G * self.y

    def predict(self) -> None:
        """Eqs. 10 and 13: X(k+1|k) and P(k+1|k)."""
        F, P, T, Pd = self.F, self.P, self._T, self._P_diag
        # phi for the displacement v dt, moving the window onto the predicted mean
        new = self.chain.transition(self.offset, self._angle * self._inv_w - self._cell0,
                                    (self._v + 0.5 * self._a * self._dt) * self._d_per_v, F)
        if new != self.offset:
            self._set_offset(new)
        x = self.x
        # X(k+1|k) = phi X(k|k)                                   (Eq. 10)
        xp = np.dot(F, x, out=self._x_spare)
        self._rotate(xp)
        # P(k+1|k) = phi P phi^T + Q = phi (P - diag X(k|k)) phi^T + diag(X(k+1|k))   (Eqs. 13, 14)
        Pd -= x
        np.dot(F, P, out=T)
        np.dot(T, self._FT, out=P)
        Pd += xp
        # y(k+1|k) = H X(k+1|k)                                   (Eq. 11)
        self.y_prior = float(np.dot(self.H, xp))

    def update(self, z: float) -> None:
        """Eqs. 11, 12 and 14 (Joseph form), then the projection onto probability vectors."""
        z = float(z)
        if not math.isfinite(z):
            raise ValueError(f"measurement must be finite, got {z!r}")
        H, P, R, T = self.H, self.P, self.R, self._T
        y_prior = self.y_prior
        PHt = np.dot(P, H, out=self._PHt)
        # G(k+1) = P(k+1|k) H^T (H P(k+1|k) H^T + R)^-1            (Eq. 12)
        HPHt = float(np.dot(H, PHt))
        S = HPHt + R
        G = np.multiply(PHt, 1.0 / S, out=self.G)
        # innovation z(k+1) - y(k+1|k)
        y = z - y_prior
        # P(k+1|k+1) = (I - G H) P(k+1|k) (I - G H)^T + G R G^T    (Joseph form)
        A = np.dot(self._G_col, self._H_row, out=self._A)
        np.subtract(self._I, A, out=A)
        np.dot(A, P, out=T)
        np.dot(T, self._AT, out=P)
        np.dot(self._G_col, self._G_row, out=T)
        T *= R
        P += T
        self.S, self.y = S, y
        xn = self._x_spare
        if self._clip:
            angle = self._project_clip(xn, y)
        else:
            # H X(k+1|k+1) with X(k+1|k+1) = X(k+1|k) + G (z - y(k+1|k))  (Eq. 11; sum(G) = 0)
            angle = y_prior + HPHt / S * y
            # projection: x <- the maximum-entropy probability vector on the window with the
            # mean of X(k+1|k+1) and the variance H P(k+1|k+1) H^T = H P H^T R / S,
            # x_i ~ exp(-(i - m)^2 / (2 V)), V >= 0.5 cells^2 (see the module docstring)
            w = self._w
            H0 = self._H0
            m = (angle - H0) / w
            var = HPHt * R / S
            inv_v = w * w / (var if var > self._var_floor else self._var_floor)
            c = self._coef
            c[0] = -0.5 * inv_v
            c[1] = m * inv_v
            c[2] = -0.5 * m * m * inv_v
            np.dot(c, self._poly, out=xn)
            np.exp(xn, out=xn)
            m0, m1 = np.dot(self._moments, xn).tolist()
            if m0 > 1e-300:
                xn *= 1.0 / m0
                angle = H0 + m1 / m0 * w
            else:                               # the mean is far outside the window
                j = 0 if m < 0.0 else self.dim_x - 1
                xn.fill(0.0)
                xn[j] = 1.0
                angle = float(H[j])
        self._x_spare, self.x = self.x, xn
        # alpha-beta velocity: v += a dt + (K2/K1) (angle(k+1|k+1) - angle(k|k) - v dt - a dt^2/2)
        v, a, dt = self._v, self._a, self._dt
        self._v = v + a * dt + self.velocity_gain * (angle - self._angle - v * dt - 0.5 * a * dt * dt)
        self._angle = angle

    def _project_clip(self, xn: np.ndarray, y: float) -> float:
        """x <- max(X(k+1|k+1), 0) renormalised (the naive projection, kept for comparison)."""
        np.multiply(self.G, y, out=xn)
        xn += self.x
        np.maximum(xn, 0.0, out=xn)
        m0, m1 = np.dot(self._moments, xn).tolist()
        if m0 > 1.0 + 1e-12:
            self.clipped += 1
        xn *= 1.0 / m0
        return float(self.H[0]) + m1 / m0 * self._w
