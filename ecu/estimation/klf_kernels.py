"""Per-step kernels of the Kalman-like filter (KLF) of ``sbcklf``: paper section 3.1, Eqs. 10-14.

The model (ecu/estimation/klf.py's docstring has the derivation and the choices): a fixed global grid of
``n_cells`` cells of width ``w`` (centres ``centres``, rad); the filter keeps a window of N cells
``offset .. offset + N - 1`` that follows the estimate; x (N,) are the cell probabilities and
H = centres[offset:offset + N]. phi is column-stochastic, phi[i, j] = Pr(new-window cell i | old
cell j): the mass of cell j moves by the kernel's taps to rows clip(j + base + t), mass past an
edge staying in the edge cell. The kernel is the shift [1 - f, f] by the predicted displacement
d = (v + a dt / 2) dt (cells; f = d - floor(d)) convolved with n_fold stages [a, 1 - 2a, a] of
the random walk, 2 n_fold a = max(var_cells - f (1 - f), 0), so its mean is d and its variance
var_cells exactly whenever var_cells >= f (1 - f).

Arguments: ``c`` the constants (one-element record array of :data:`KLF_CONSTANTS`), ``s`` the
scalar state (:data:`KLF_STATE`), ``centres`` (n_cells,), ``x`` (N,), ``P`` (N, N),
``x_prior`` (N,) X(k+1|k), ``G`` (N,) the last gain, ``work`` (:func:`work_size`) the work
space: X(k|k) of the last prediction, a matrix T, three vectors, the kernel taps and their
scratch (:func:`work_views`). All arrays C-contiguous; nothing is allocated per step.

Products with phi are scatters of the L taps along rows (:func:`phi_rows`, 2 L N^2 products for
phi P phi^T instead of 2 N^3), and the Joseph update is its product expanded (one pass over P).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from ecu.estimation import fields, record
from ecu.numerics import sat

__all__ = ["KLF_CONSTANTS", "KLF_STATE", "INPUT_MODEL", "KLFData", "work_size", "work_views", "klf_kernel",
           "klf_window", "klf_transition", "klf_motion", "phi_rows", "klf_point_mass", "klf_reset", "klf_predict",
           "klf_update", "klf_track", "klf_step", "model_acceleration", "klf_step_input", "exercise"]

#: Scalar constants of one filter (ecu.estimation.klf.klf_constants builds them from a KLFConfig).
KLF_CONSTANTS = np.dtype([
    ("N", np.int64),              # cells in the window
    ("L", np.int64),              # kernel taps, 2 n_fold + 2
    ("n_fold", np.int64),         # [a, 1 - 2a, a] stages of the random walk
    ("n_cells", np.int64),        # cells of the global grid
    ("top", np.int64),            # the largest window offset, n_cells - N
    ("half", np.float64),         # (N - 1) / 2, the window's centre in cells
    ("var_cells", np.float64),    # per-step variance of the walk, cells^2
    ("w", np.float64),            # cell width, rad
    ("inv_w", np.float64),        # 1 / w
    ("cell0", np.float64),        # travel_min / w + 0.5: angle * inv_w - cell0 is in global cells
    ("travel_min", np.float64),   # rad
    ("d_per_v", np.float64),      # dt / w (cells per rad/s), 0 without the motion model
    ("dt", np.float64),           # s
    ("R", np.float64),            # measurement-noise variance, rad^2
    ("velocity_gain", np.float64),  # K2 / K1 of the matched tracker, 1/s
    ("var_floor", np.float64),    # the projection's smallest variance, rad^2 (0.5 w^2)
    ("projection_clip", np.int64),  # projection: 0 moments, 1 clip
    ("k1", np.float64),           # the matched tracker's steady-state gains K1, K2 (1/s)
    ("k2", np.float64),
    ("diffusion", np.float64),    # per-step standard deviation of the walk, rad
    ("disturbance_gain", np.float64),  # K3 / K1 of the disturbance observer, 1/s^2 (0: none)
])
#: Scalar state: the window's offset, phi's first-tap shift ``shift`` of the last prediction
#: (window coordinates; with the taps in ``work`` it defines phi), the angle and velocity
#: estimates, the known acceleration ``a`` over the coming period, y(k+1|k) ``y_prior``, the
#: innovation ``y`` and its variance ``S``, ``clipped``: updates the clip projection clipped, and
#: ``d``: the model-aided filter's estimate of the lumped input disturbance (rad/s^2, 0 without
#: the disturbance observer; :func:`klf_step_input`).
KLF_STATE = np.dtype([("offset", np.int64), ("shift", np.int64), ("angle", np.float64),
                      ("v", np.float64), ("a", np.float64), ("y_prior", np.float64),
                      ("y", np.float64), ("S", np.float64), ("clipped", np.int64),
                      ("d", np.float64)])
#: The nominal model (Eq. 9) behind the model-aided input of sbcklf-ma, in the law's terms
#: (ecu.control.backstepping.input_model builds it from a BacksteppingLaw): ksp/J, alpha,
#: ksp theta0 / J, TLH / J, theta0, the detent's boundary layer (rad), J Ra / (n kt), Fs / J.
INPUT_MODEL = np.dtype([("spring", np.float64), ("alpha", np.float64), ("spring_offset", np.float64),
                        ("detent", np.float64), ("theta0", np.float64), ("detent_band", np.float64),
                        ("inv_b", np.float64), ("friction", np.float64)])


def work_size(N: int, L: int) -> int:
    """Length of the work array of a window of N cells and a kernel of L taps."""
    return N + N * N + 3 * N + 2 * L + 2


class KLFData(NamedTuple):
    """Everything one filter's kernels take, in their argument order (``klf_step(*data[:8], z,
    a)``): the constants and the grid (shared), the state and arrays (one filter's own), and the
    input model of :func:`klf_step_input` (a zero record when the filter has none)."""

    c: np.ndarray             # KLF_CONSTANTS
    s: np.ndarray             # KLF_STATE
    centres: np.ndarray       # (n_cells,)
    x: np.ndarray             # (N,)
    P: np.ndarray             # (N, N)
    x_prior: np.ndarray       # (N,)
    G: np.ndarray             # (N,)
    work: np.ndarray          # (work_size(N, L),)
    model: np.ndarray         # INPUT_MODEL

    @classmethod
    def new(cls, c: np.ndarray, centres: np.ndarray, model: np.ndarray | None = None) -> "KLFData":
        """Fresh (zero) state and arrays for the constants ``c`` and the grid ``centres``."""
        N, L = int(fields(c).N), int(fields(c).L)
        return cls(c, record(KLF_STATE), centres, np.zeros(N), np.zeros((N, N)), np.zeros(N),
                   np.zeros(N), np.zeros(work_size(N, L)), record(INPUT_MODEL) if model is None else model)

    def fresh(self) -> "KLFData":
        """The same filter with fresh state and arrays (one run's own)."""
        return KLFData.new(self.c, self.centres, self.model)


@njit(cache=True)
def work_views(work, N, L):
    """(X(k|k), T (N, N), P H^T, H P, q, taps, scratch) as views of ``work``."""
    o = 0
    xf = work[o:o + N]
    o += N
    T = work[o:o + N * N].reshape((N, N))
    o += N * N
    w = work[o:o + N]
    u = work[o + N:o + 2 * N]
    q = work[o + 2 * N:o + 3 * N]
    o += 3 * N
    kern = work[o:o + L]
    scratch = work[o + L:o + 2 * L + 2]
    return xf, T, w, u, q, kern, scratch


# ------------------------------------------------------------------------ the chain's phi

@njit(cache=True)
def klf_kernel(c, d_cells, kern, scratch):
    """Fill ``kern`` (L taps) for a displacement of ``d_cells``; return the first tap's shift.
    ``scratch`` has L + 2 entries."""
    k = c[0]
    s = math.floor(d_cells)
    f = d_cells - s
    g = 1.0 - f
    n = k.n_fold
    # 2 n a = max(var - f (1 - f), 0): the walk adds what the interpolation [1 - f, f] lacks
    var_walk = k.var_cells - f * g
    if var_walk < 0.0:
        var_walk = 0.0
    a = var_walk / (2 * n)
    cc = 1.0 - 2.0 * a
    if n == 1:                                # [1 - f, f] * [a, 1 - 2a, a]
        kern[0] = g * a
        kern[1] = g * cc + f * a
        kern[2] = g * a + f * cc
        kern[3] = f * a
        return int(s) - 1
    W = scratch                               # the walk at W[2:], two zeros before it
    W[0] = 0.0
    W[1] = 0.0
    W[2] = a
    W[3] = cc
    W[4] = a
    m = 3
    for _ in range(n - 1):                    # walk = convolve(walk, [a, 1 - 2a, a]), in place
        W[2 + m] = 0.0
        W[3 + m] = 0.0
        for i in range(m + 1, -1, -1):
            W[2 + i] = W[i] * a + W[1 + i] * cc + W[2 + i] * a
        m += 2
    W[2 + m] = 0.0
    for i in range(m + 1):                    # kern = convolve(walk, [g, f])
        kern[i] = W[1 + i] * f + W[2 + i] * g
    return int(s) - n


@njit(cache=True)
def klf_window(c, mean_cells):
    """Offset of the window centred on ``mean_cells`` (global cells), clamped to [0, top]."""
    k = c[0]
    o = int(np.rint(mean_cells - k.half))
    return 0 if o < 0 else (k.top if o > k.top else o)


@njit(cache=True)
def klf_transition(c, offset, mean_cells, d_cells, kern, scratch):
    """phi from the window at ``offset`` to the window centred on the predicted mean
    ``mean_cells + d_cells``: fills the taps ``kern``; returns (new offset, base), base the
    first tap's shift in window coordinates. Beyond base < -(N + L) or base > N + 1 every tap
    lands on one edge; base is clamped there (the same phi)."""
    first = klf_kernel(c, d_cells, kern, scratch)
    new = klf_window(c, mean_cells + d_cells)
    base = offset - new + first
    k = c[0]
    lo = -(k.N + k.L)
    if base < lo:
        base = lo
    elif base > k.N + 1:
        base = k.N + 1
    return new, base


@njit(cache=True)
def _axpy_rows(of, mf, k, sh, r0, r1, C):
    """Rows r0..r1 of ``of`` += k times rows r0 - sh .. r1 - sh of ``mf`` (flat, C columns)."""
    if r0 > r1:
        return
    n = (r1 + 1 - r0) * C
    ov = of[r0 * C:r0 * C + n]
    mv = mf[(r0 - sh) * C:(r0 - sh) * C + n]
    for q in range(n):
        ov[q] += k * mv[q]


@njit(cache=True)
def phi_rows(of, mf, kern, base, N, L, C):
    """``of`` = phi M for N x C matrices stored flat (row-major; C = N for P, 1 for x): row
    clip(j + base + t) of the result receives kern[t] times row j of M.

    Interior rows (1 .. N-2) receive row i - base - t through tap t. Taking four taps at a
    time, the rows all four reach are one contiguous run of the flat matrix: one long loop
    (four products per load and store of the result); the few rows only some of the four
    reach get their own runs. The two edge rows collect what phi keeps at the window's edges:
    per row j of M, the sum of the taps that clip onto the edge."""
    of[:] = 0.0
    t = 0
    while t + 3 < L:
        sh0 = base + t                        # tap t + i moves row j to row j + sh0 + i
        lo = max(1, sh0 + 3)                  # interior rows all four taps reach
        hi = min(N - 2, N - 1 + sh0)
        if lo <= hi:
            k0, k1, k2, k3 = kern[t], kern[t + 1], kern[t + 2], kern[t + 3]
            n = (hi + 1 - lo) * C
            ov = of[lo * C:lo * C + n]
            m0 = mf[(lo - sh0) * C:(lo - sh0) * C + n]
            m1 = mf[(lo - sh0 - 1) * C:(lo - sh0 - 1) * C + n]
            m2 = mf[(lo - sh0 - 2) * C:(lo - sh0 - 2) * C + n]
            m3 = mf[(lo - sh0 - 3) * C:(lo - sh0 - 3) * C + n]
            for q in range(n):
                ov[q] += k0 * m0[q] + k1 * m1[q] + k2 * m2[q] + k3 * m3[q]
            for i in range(4):
                sh = sh0 + i
                _axpy_rows(of, mf, kern[t + i], sh, max(1, sh), lo - 1, C)
                _axpy_rows(of, mf, kern[t + i], sh, hi + 1, min(N - 2, N - 1 + sh), C)
        else:
            for i in range(4):
                sh = sh0 + i
                _axpy_rows(of, mf, kern[t + i], sh, max(1, sh), min(N - 2, N - 1 + sh), C)
        t += 4
    while t < L:
        sh = base + t
        _axpy_rows(of, mf, kern[t], sh, max(1, sh), min(N - 2, N - 1 + sh), C)
        t += 1
    for j in range(N):
        w0 = 0.0
        for t in range(0, min(L - 1, -base - j) + 1):
            w0 += kern[t]
        if w0 != 0.0:
            for cc in range(C):
                of[cc] += w0 * mf[j * C + cc]
        w1 = 0.0
        for t in range(max(0, N - 1 - base - j), L):
            w1 += kern[t]
        if w1 != 0.0:
            for cc in range(C):
                of[(N - 1) * C + cc] += w1 * mf[j * C + cc]


@njit(cache=True)
def _transpose(out, M, N):
    for i in range(N):
        for j in range(N):
            out[j, i] = M[i, j]


# ---------------------------------------------------------------------------- the filter

@njit(cache=True)
def klf_point_mass(c, angle, x):
    """Fill ``x`` with the two-cell interpolation of ``angle`` (rad); return the window offset."""
    k = c[0]
    N = k.N
    m = (angle - k.travel_min) / k.w - 0.5
    m = min(max(m, 0.0), k.n_cells - 1.0)
    offset = klf_window(c, m)
    p = m - offset
    j = min(int(math.floor(p)), N - 2)
    f = p - j
    x[:] = 0.0
    x[j] = 1.0 - f
    x[j + 1] = f
    return offset


@njit(cache=True)
def klf_reset(c, s, centres, x, P, x_prior, G, work, angle, velocity):
    """Start from a point mass at ``angle``: x split between the two nearest cells, P = diag(x)
    - x x^T (the covariance of that indicator), phi = I, G = 0."""
    if not (math.isfinite(angle) and math.isfinite(velocity)):
        raise ValueError("reset needs a finite angle and velocity")
    k = c[0]
    r = s[0]
    N = k.N
    xf, T, w, u, q, kern, scratch = work_views(work, N, k.L)
    offset = klf_point_mass(c, angle, x)
    a = 0.0
    for i in range(N):
        a += centres[offset + i] * x[i]
    for i in range(N):
        for j in range(N):
            P[i, j] = x[i] * -x[j]
        P[i, i] += x[i]
        x_prior[i] = x[i]
        xf[i] = x[i]
        G[i] = 0.0
    kern[:] = 0.0
    kern[0] = 1.0
    r.offset = offset
    r.shift = 0
    r.angle = a
    r.y_prior = a
    r.v = velocity
    r.a = 0.0
    r.y = 0.0
    r.clipped = 0
    r.d = 0.0


@njit(cache=True)
def klf_motion(c, s):
    """(mean, displacement) in global cells of the coming prediction: the angle estimate on the
    grid and d = (v + a dt / 2) dt (0 without the motion model)."""
    k = c[0]
    r = s[0]
    return r.angle * k.inv_w - k.cell0, (r.v + 0.5 * r.a * k.dt) * k.d_per_v


@njit(cache=True)
def klf_predict(c, s, centres, x, P, x_prior, work):
    """Eqs. 10, 13 and 14: X(k+1|k), P(k+1|k) and y(k+1|k), the window moved onto the
    predicted mean; x becomes X(k+1|k) (and x_prior holds it), work keeps X(k|k)."""
    k = c[0]
    r = s[0]
    N = k.N
    L = k.L
    xf, T, w, u, q, kern, scratch = work_views(work, N, L)
    # phi for the displacement (v + a dt / 2) dt, moving the window onto the predicted mean
    mean_cells, d_cells = klf_motion(c, s)
    new, base = klf_transition(c, r.offset, mean_cells, d_cells, kern, scratch)
    r.shift = base
    # X(k+1|k) = phi X(k|k)                                                    (Eq. 10)
    phi_rows(x_prior, x, kern, base, N, L, 1)
    # P(k+1|k) = phi P(k|k) phi^T + Q(k),  Q(k) = diag(phi X(k|k)) - phi diag(X(k|k)) phi^T
    #          = phi (P(k|k) - diag X(k|k)) phi^T + diag X(k+1|k)                (Eqs. 13, 14)
    for j in range(N):
        P[j, j] -= x[j]
    Pf = P.reshape(N * N)
    Tf = T.reshape(N * N)
    phi_rows(Tf, Pf, kern, base, N, L, N)     # T = phi M
    _transpose(P, T, N)                       # P <- T^T
    phi_rows(Tf, Pf, kern, base, N, L, N)     # T = phi T^T = (phi M phi^T)^T
    _transpose(P, T, N)                       # P = phi M phi^T
    for j in range(N):
        P[j, j] += x_prior[j]
        xf[j] = x[j]
        x[j] = x_prior[j]
    r.offset = new
    # y(k+1|k) = H X(k+1|k)                                                    (Eq. 11)
    y_prior = 0.0
    for i in range(N):
        y_prior += centres[new + i] * x_prior[i]
    r.y_prior = y_prior


@njit(cache=True)
def klf_track(c, s, angle):
    """The velocity: the alpha-beta tracker that shares the filter's angle, with the known
    acceleration a over the period:
    v += a dt + (K2/K1) (angle(k+1|k+1) - angle(k|k) - v dt - a dt^2 / 2); the angle becomes
    ``angle``."""
    k = c[0]
    r = s[0]
    v, a, dt = r.v, r.a, k.dt
    r.v = v + a * dt + k.velocity_gain * (angle - r.angle - v * dt - 0.5 * a * dt * dt)
    r.angle = angle


@njit(cache=True)
def klf_update(c, s, centres, x, P, x_prior, G, work, z):
    """Eqs. 11, 12 and 14 (Joseph form) with the measured angle ``z`` (rad), the projection
    onto probability vectors, then the velocity tracker."""
    if not math.isfinite(z):
        raise ValueError("measurement must be finite")
    k = c[0]
    r = s[0]
    N = k.N
    xf, T, w, u, q, kern, scratch = work_views(work, N, k.L)
    offset = r.offset
    y_prior = r.y_prior
    # P H^T and H P (sums in the order of j)
    w[:] = 0.0
    u[:] = 0.0
    for j in range(N):
        hj = centres[offset + j]
        for i in range(N):
            w[i] += P[i, j] * hj
        for i in range(N):
            u[i] += hj * P[j, i]
    HPHt = 0.0
    for i in range(N):
        HPHt += centres[offset + i] * w[i]
    R = k.R
    # G(k+1) = P(k+1|k) H^T (H P(k+1|k) H^T + R)^-1                            (Eq. 12)
    S = HPHt + R
    inv_s = 1.0 / S
    for i in range(N):
        G[i] = w[i] * inv_s
    # the innovation z(k+1) - y(k+1|k)
    y = z - y_prior
    # P(k+1|k+1) = (I - G H) P (I - G H)^T + G R G^T                   (Eq. 14, Joseph form)
    #   expanded with u = H P, q = (I - G H) P H^T = P H^T - G (H P H^T):
    #   P - G u - q G^T + R G G^T
    for i in range(N):
        q[i] = w[i] - G[i] * HPHt
    for i in range(N):
        gi = G[i]
        qi = q[i]
        for j in range(N):
            P[i, j] = P[i, j] - gi * u[j] - qi * G[j] + gi * G[j] * R
    r.S = S
    r.y = y
    cw = k.w
    H0 = centres[offset]
    if k.projection_clip != 0:
        # x <- max(X(k+1|k+1), 0) renormalised, X(k+1|k+1) = X(k+1|k) + G y       (Eq. 11)
        m0 = 0.0
        m1 = 0.0
        for i in range(N):
            e = x_prior[i] + G[i] * y
            if e < 0.0:
                e = 0.0
            x[i] = e
            m0 += e
            m1 += i * e
        if m0 > 1.0 + 1e-12:
            r.clipped += 1
        inv = 1.0 / m0
        for i in range(N):
            x[i] *= inv
        angle = H0 + m1 / m0 * cw
    else:
        # H X(k+1|k+1), X(k+1|k+1) = X(k+1|k) + G (z - y(k+1|k))         (Eq. 11; sum(G) = 0)
        angle = y_prior + HPHt / S * y
        # x <- the maximum-entropy probability vector on the window with that mean and the
        # variance H P(k+1|k+1) H^T = H P H^T R / S: x_i ~ exp(-(i - m)^2 / (2 V)), V >= floor
        m = (angle - H0) / cw
        var = HPHt * R / S
        floor = k.var_floor
        inv_v = cw * cw / (var if var > floor else floor)
        c0 = -0.5 * inv_v
        c1 = m * inv_v
        c2 = -0.5 * m * m * inv_v
        m0 = 0.0
        m1 = 0.0
        for i in range(N):
            fi = float(i)
            e = math.exp(c0 * (fi * fi) + c1 * fi + c2)
            x[i] = e
            m0 += e
            m1 += fi * e
        if m0 > 1e-300:
            inv = 1.0 / m0
            for i in range(N):
                x[i] *= inv
            angle = H0 + m1 / m0 * cw
        else:                                 # the mean is far outside the window
            j = 0 if m < 0.0 else N - 1
            x[:] = 0.0
            x[j] = 1.0
            angle = centres[offset + j]
    klf_track(c, s, angle)


@njit(cache=True)
def klf_step(c, s, centres, x, P, x_prior, G, work, z, a):
    """One period: predict, update(z); ``a`` (rad/s^2) is a known acceleration over the period
    (0: the model-free filter). Returns (angle, velocity)."""
    r = s[0]
    r.a = a
    klf_predict(c, s, centres, x, P, x_prior, work)
    klf_update(c, s, centres, x, P, x_prior, G, work, z)
    return r.angle, r.v


# ------------------------------------------------------------- the model-aided input

@njit(cache=True)
def model_acceleration(model, x1, x2, u, dt):
    """The mean acceleration (rad/s^2) of Eq. 9's valve over one period dt from velocity x2 at
    angle x1 under the armature voltage u, with Coulomb friction and stiction; ``model`` a
    one-element record array of :data:`INPUT_MODEL`.

    a0 = -ksp/J x1 - alpha x2 + ksp theta0 / J - TLH/J sat((x1 - theta0) / detent_band) + b u is
    the acceleration without friction, F = Fs / J. Moving (x2 != 0, s = sgn x2): a1 = a0 - F s;
    if that stops the valve within the period (a1 s < 0, t_stop = -x2 / a1 < dt), it rests for
    the remaining tau = dt - t_stop, stuck if |a0| <= F, else accelerating at a0 - F sgn(a0);
    at rest (x2 = 0) the same with tau = dt. The result is (v_end - x2) / dt, continuous in x2.
    """
    m = model[0]
    a0 = (-m.spring * x1 - m.alpha * x2 + m.spring_offset
          - m.detent * sat(x1 - m.theta0, m.detent_band) + u / m.inv_b)
    F = m.friction
    tau = dt
    if x2 != 0.0:
        s = 1.0 if x2 > 0.0 else -1.0
        a1 = a0 - F * s
        if a1 * s >= 0.0 or -x2 / a1 >= dt:
            return a1                         # moves the whole period
        tau = dt + x2 / a1                    # rests for dt - t_stop
    if a0 > F:
        v_end = (a0 - F) * tau
    elif a0 < -F:
        v_end = (a0 + F) * tau
    else:
        v_end = 0.0                           # stuck: friction holds the valve
    return (v_end - x2) / dt


@njit(cache=True)
def klf_step_input(c, s, centres, x, P, x_prior, G, work, model, z, u):
    """One period of the model-aided filter (sbcklf-ma) with its disturbance observer.

    The valve's acceleration is the nominal model's plus a lumped input disturbance d: what
    the model gets wrong (spring, limp-home and friction torques, damping, motor constant of a
    unit that is not the model), modelled as a random walk (ecu/estimation/klf.py, "Disturbance
    observer")::

        a(k)     = model_acceleration(x1(k|k), x2(k|k), u(k)) + d(k|k)    the known acceleration
        c(k+1)   = angle(k+1|k+1) - angle(k|k) - v(k|k) dt - a(k) dt^2 / 2  the angle's correction
        v(k+1|k+1) = v(k|k) + a(k) dt + (K2 / K1) c(k+1)                   (:func:`klf_track`)
        d(k+1|k+1) = d(k|k) + (K3 / K1) c(k+1)

    [K1, K2, K3] the steady-state gain of [angle, velocity, d] (ecu.estimation.klf.disturbance_tracker);
    in the window's interior c = K1 (z - y(k+1|k)), so this is that filter's update. With
    ``disturbance_gain`` 0, d stays 0 and the step is the model-aided filter without it, bit
    for bit. ``u`` is the voltage applied over the period; returns (angle, velocity, d)."""
    k = c[0]
    r = s[0]
    dt = k.dt
    a = model_acceleration(model, r.angle, r.v, u, dt) + r.d
    angle0 = r.angle
    v0 = r.v
    angle, v = klf_step(c, s, centres, x, P, x_prior, G, work, z, a)
    r.d += k.disturbance_gain * (angle - angle0 - v0 * dt - 0.5 * a * dt * dt)
    return angle, v, r.d


def exercise() -> None:
    """Call the entry points the node's filter calls (reset, predict, update, step, step_input)
    once on small data: compiles them, or loads them from the cache. The chain's helpers
    (CellChain, ecu.estimation.hmm) compile on first use."""
    c = record(KLF_CONSTANTS)
    k = fields(c)
    k.N, k.L, k.n_fold, k.n_cells, k.top, k.half = 4, 4, 1, 8, 4, 1.5
    k.var_cells, k.w, k.inv_w, k.cell0, k.dt, k.R, k.var_floor = 0.3, 0.01, 100.0, 0.5, 1e-3, 1e-4, 5e-5
    s = record(KLF_STATE)
    model = record(INPUT_MODEL)
    fields(model).inv_b = 1.0
    centres = (np.arange(8) + 0.5) * 0.01
    x, x_prior, G, P = np.zeros(4), np.zeros(4), np.zeros(4), np.zeros((4, 4))
    work = np.zeros(work_size(4, 4))
    klf_reset(c, s, centres, x, P, x_prior, G, work, 0.03, 0.0)
    klf_predict(c, s, centres, x, P, x_prior, work)
    klf_update(c, s, centres, x, P, x_prior, G, work, 0.03)
    klf_step(c, s, centres, x, P, x_prior, G, work, 0.03, 0.0)
    klf_step_input(c, s, centres, x, P, x_prior, G, work, model, 0.03, 0.0)
