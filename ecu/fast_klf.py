"""Compiled twin of the Kalman-like filter (:class:`ecu.klf.KalmanLikeFilter`, Eqs. 10-14), numba.

Same filter, same window rule, same transition matrix phi, same moments projection and the
same alpha-beta velocity as ``ecu.klf`` (see its docstring for the equations); two products
are evaluated without forming dense matrices, which changes only the order of the additions:

* phi is banded: column j of phi holds the L taps of the kernel at rows clip(j + s + t) (with
  the edge rule of :meth:`ecu.klf.CellChain.transition`), so X(k+1|k) = phi X(k|k) and
  P(k+1|k) = phi (P - diag X(k|k)) phi^T + diag X(k+1|k) (Eqs. 10, 13-14) are scatters of the
  taps along rows: T = phi P, then phi T^T = (T phi^T)^T and a transpose back, 2 L N^2
  products instead of 2 N^3;
* the Joseph update P = (I - G H) P (I - G H)^T + G R G^T (Eq. 14) is its product expanded
  with A = I - G H: A P A^T = P - G u - q G^T with u = H P and q = A P H^T = P H^T - G (H P
  H^T), one pass over P instead of 2 N^3 products (no symmetry of P is assumed, as the dense
  form assumes none).

The scalar filter multiplies through BLAS (numpy.dot), whose summation order (and use of
FMA) is the library's, so the two agree to rounding (about 1e-16 relative per step), not bit
for bit; the closed-loop consequence is measured in tests/test_sweep.py.

Layout: ``kp`` the constants of :func:`klf_constants`; ``centres`` the global cell centres
(rad); ``st`` the controller state vector, of which the filter uses ``ST_OFF`` (window
offset), ``ST_ANGLE``, ``ST_V`` and ``ST_YPRIOR``; ``x`` (N,), ``P`` (N, N) and the work arrays ``T``
(N, N), ``xp`` (N,), ``vec`` (4 N + L + 2,) and ``kern`` (L,), all C-contiguous.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ecu.klf import KalmanLikeFilter

(K_N, K_L, K_NFOLD, K_VAR, K_SMAX, K_STACK_TOP, K_HAS_STACK, K_HALF, K_TOP, K_W, K_INV_W,
 K_CELL0, K_DPV, K_R, K_VGAIN, K_DT, K_VAR_FLOOR, K_TRAVEL_MIN, K_NCELLS) = range(19)
N_KLF_CONSTANTS = 19

# state slots the filter owns (shared layout with ecu.fast)
ST_OFF, ST_ANGLE, ST_V, ST_YPRIOR = 14, 15, 16, 17


def klf_constants(klf: KalmanLikeFilter) -> tuple[np.ndarray, np.ndarray]:
    """(constants, cell centres) of a constructed scalar filter (its own numbers)."""
    if klf.config.projection != "moments":
        raise ValueError("the compiled KLF implements the default projection 'moments' only")
    ch = klf.chain
    k = np.zeros(N_KLF_CONSTANTS)
    k[K_N] = ch.N
    k[K_L] = ch.L
    k[K_NFOLD] = ch.n_fold
    k[K_VAR] = ch.var_cells
    k[K_SMAX] = ch._smax
    k[K_STACK_TOP] = ch._stack_top
    k[K_HAS_STACK] = 1.0 if ch._stack is not None else 0.0
    k[K_HALF] = ch._half
    k[K_TOP] = ch._top
    k[K_W] = klf._w
    k[K_INV_W] = klf._inv_w
    k[K_CELL0] = klf._cell0
    k[K_DPV] = klf._d_per_v
    k[K_R] = klf.R
    k[K_VGAIN] = klf.velocity_gain
    k[K_DT] = klf._dt
    k[K_VAR_FLOOR] = klf._var_floor
    k[K_TRAVEL_MIN] = ch.travel_min
    k[K_NCELLS] = ch.n_cells
    return k, ch.centres.copy()


@njit(cache=False)
def _window(kp, mean_cells):
    """CellChain.window_offset: int(round(mean - half)) clamped to [0, top]."""
    o = int(np.rint(mean_cells - kp[K_HALF]))
    top = int(kp[K_TOP])
    return 0 if o < 0 else (top if o > top else o)


@njit(cache=False)
def _axpy_rows(of, mf, k, sh, r0, r1, C):
    """Rows r0..r1 of ``of`` += k times rows r0 - sh .. r1 - sh of ``mf`` (flat, C columns)."""
    if r0 > r1:
        return
    n = (r1 + 1 - r0) * C
    ov = of[r0 * C:r0 * C + n]
    mv = mf[(r0 - sh) * C:(r0 - sh) * C + n]
    for q in range(n):
        ov[q] += k * mv[q]


@njit(cache=False)
def _phi_rows(of, mf, kern, base, N, L, C):
    """out = phi M for N x C matrices stored flat (row-major; C = N for P, 1 for x): row
    clip(j + base + t) of the result receives
    kern[t] times row j of M (CellChain.transition's phi).

    Interior rows (1 .. N-2) receive row i - base - t through tap t. Taking four taps at a
    time, the rows all four reach are one contiguous run of the flat matrix: one long loop
    that vectorises (four products per load and store of the result); the few rows only some
    of the four reach get their own runs. The two edge rows collect what phi keeps at the
    window's edges: per row j of M, the sum of the taps that clip onto the edge."""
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
            for c in range(C):
                of[c] += w0 * mf[j * C + c]
        w1 = 0.0
        for t in range(max(0, N - 1 - base - j), L):
            w1 += kern[t]
        if w1 != 0.0:
            for c in range(C):
                of[(N - 1) * C + c] += w1 * mf[j * C + c]


@njit(cache=False)
def _transpose(out, M, N):
    for i in range(N):
        for j in range(N):
            out[j, i] = M[i, j]


@njit(cache=False)
def klf_reset(kp, centres, st, x, P, angle):
    """KalmanLikeFilter.reset(angle): point mass split over two cells, P = diag x - x x^T."""
    N = int(kp[K_N])
    m = (angle - kp[K_TRAVEL_MIN]) / kp[K_W] - 0.5
    m = min(max(m, 0.0), kp[K_NCELLS] - 1.0)
    offset = _window(kp, m)
    p = m - offset
    j = min(int(math.floor(p)), N - 2)
    f = p - j
    x[:] = 0.0
    x[j] = 1.0 - f
    x[j + 1] = f
    a = 0.0
    for i in range(N):
        a += centres[offset + i] * x[i]
    st[ST_OFF] = offset
    st[ST_ANGLE] = a
    st[ST_YPRIOR] = a
    st[ST_V] = 0.0
    for i in range(N):
        for jj in range(N):
            P[i, jj] = x[i] * -x[jj]
        P[i, i] += x[i]


@njit(cache=False)
def _kernel(kp, d_cells, kern, scratch):
    """CellChain.kernel (and its inlined n_fold == 1 form): fill ``kern`` with [1 - f, f] convolved
    with n_fold stages [a, 1 - 2a, a]; return the first tap's shift. ``scratch`` (>= L + 2) is
    work space: no allocation per step."""
    s = math.floor(d_cells)
    f = d_cells - s
    g = 1.0 - f
    n = int(kp[K_NFOLD])
    if n == 1:
        a = 0.5 * (kp[K_VAR] - f * g)
        if a < 0.0:
            a = 0.0
        c = 1.0 - 2.0 * a
        kern[0] = g * a
        kern[1] = g * c + f * a
        kern[2] = g * a + f * c
        kern[3] = f * a
        return s - 1
    var_walk = kp[K_VAR] - f * g
    if var_walk < 0.0:
        var_walk = 0.0
    a = var_walk / (2 * n)
    c = 1.0 - 2.0 * a
    W = scratch                               # the walk at W[2:], two zeros before it
    W[0] = 0.0
    W[1] = 0.0
    W[2], W[3], W[4] = a, c, a
    m = 3
    for _ in range(n - 1):                    # walk = convolve(walk, [a, 1 - 2a, a]), in place
        W[2 + m] = 0.0
        W[3 + m] = 0.0
        for i in range(m + 1, -1, -1):
            W[2 + i] = W[i] * a + W[1 + i] * c + W[2 + i] * a
        m += 2
    W[2 + m] = 0.0
    for i in range(m + 1):                    # kern = convolve(walk, [g, f])
        kern[i] = W[1 + i] * f + W[2 + i] * g
    return s - n


@njit(cache=False)
def klf_step(kp, centres, st, x, P, T, xp, vec, kern, z, a):
    """KalmanLikeFilter.step(z, a): predict (Eqs. 10, 13-14), update (Eqs. 11-12, 14, Joseph),
    moments projection, alpha-beta velocity. Returns (angle, velocity)."""
    N = int(kp[K_N])
    L = int(kp[K_L])
    if x.shape[0] != N or P.shape != (N, N) or T.shape != (N, N) or xp.shape[0] != N \
            or vec.shape[0] < 4 * N + L + 2 or kern.shape[0] != L or st.shape[0] <= ST_YPRIOR:
        raise ValueError("klf_step: work arrays of the wrong size")
    offset = int(st[ST_OFF])
    # ---- predict: phi for the displacement v dt, window moved onto the predicted mean
    mean_cells = st[ST_ANGLE] * kp[K_INV_W] - kp[K_CELL0]
    dt = kp[K_DT]
    d_cells = (st[ST_V] + 0.5 * a * dt) * kp[K_DPV]
    first = _kernel(kp, d_cells, kern, vec[4 * N:])
    new = int(np.rint(mean_cells + d_cells - kp[K_HALF]))
    top = int(kp[K_TOP])
    if new < 0:
        new = 0
    elif new > top:
        new = top
    base = offset - new + first
    if kp[K_HAS_STACK] > 0.0:                 # the tabulated shifts clamp the base (same phi)
        smax = int(kp[K_SMAX])
        i0 = base + smax
        stop = int(kp[K_STACK_TOP])
        i0 = 0 if i0 < 0 else (stop if i0 > stop else i0)
        base = i0 - smax
    # X(k+1|k) = phi X(k|k)                                        (Eq. 10)
    _phi_rows(xp, x, kern, base, N, L, 1)
    # P(k+1|k) = phi (P - diag X(k|k)) phi^T + diag X(k+1|k)      (Eqs. 13-14)
    for j in range(N):
        P[j, j] -= x[j]
    Pf = P.reshape(N * N)
    Tf = T.reshape(N * N)
    _phi_rows(Tf, Pf, kern, base, N, L, N)    # T = phi P
    _transpose(P, T, N)                        # P <- T^T
    _phi_rows(Tf, Pf, kern, base, N, L, N)    # T = phi T^T = (T phi^T)^T, before the diagonal
    _transpose(P, T, N)                        # P = phi (P - diag X(k|k)) phi^T
    for j in range(N):
        P[j, j] += xp[j]
        T[j, j] += xp[j]                  # T = P^T
        x[j] = xp[j]
    offset = new
    st[ST_OFF] = offset
    # y(k+1|k) = H X(k+1|k)                                        (Eq. 11)
    y_prior = 0.0
    for i in range(N):
        y_prior += centres[offset + i] * x[i]
    # ---- update (T holds P^T: both products below run along rows)
    w = vec[0:N]                              # P H^T
    u = vec[N:2 * N]                          # H P
    q = vec[2 * N:3 * N]
    w[:] = 0.0
    u[:] = 0.0
    for j in range(N):
        hj = centres[offset + j]
        for i in range(N):
            w[i] += T[j, i] * hj
        for i in range(N):
            u[i] += hj * P[j, i]
    HPHt = 0.0
    for i in range(N):
        HPHt += centres[offset + i] * w[i]
    R = kp[K_R]
    S = HPHt + R
    inv_s = 1.0 / S
    G = vec[3 * N:4 * N]
    for i in range(N):                        # G = P H^T S^-1           (Eq. 12)
        G[i] = w[i] * inv_s
    y = z - y_prior
    # P = (I - G H) P (I - G H)^T + G R G^T, expanded: with u = H P and q = (I - G H) P H^T
    # = w - G (H P H^T), P = P - G u^T - q G^T + R G G^T           (Joseph form, Eq. 14)
    for i in range(N):
        q[i] = w[i] - G[i] * HPHt
    for i in range(N):
        gi = G[i]
        qi = q[i]
        for j in range(N):
            P[i, j] = P[i, j] - gi * u[j] - qi * G[j] + gi * G[j] * R
    # H X(k+1|k+1), X(k+1|k+1) = X(k+1|k) + G (z - y(k+1|k))     (Eq. 11; sum(G) = 0)
    angle = y_prior + HPHt / S * y
    # moments projection: x_i ~ exp(-(i - m)^2 / (2 V)), V = max(H P H^T, floor)
    w = kp[K_W]
    H0 = centres[offset]
    m = (angle - H0) / w
    var = HPHt * R / S
    floor = kp[K_VAR_FLOOR]
    inv_v = w * w / (var if var > floor else floor)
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
        angle = H0 + m1 / m0 * w
    else:                                     # the mean is far outside the window
        j = 0 if m < 0.0 else N - 1
        x[:] = 0.0
        x[j] = 1.0
        angle = centres[offset + j]
    st[ST_YPRIOR] = y_prior
    # alpha-beta velocity: v += a dt + (K2/K1) (angle(k+1|k+1) - angle(k|k) - v dt - a dt^2/2)
    v = st[ST_V]
    v = v + a * dt + kp[K_VGAIN] * (angle - st[ST_ANGLE] - v * dt - 0.5 * a * dt * dt)
    st[ST_V] = v
    st[ST_ANGLE] = angle
    return angle, v
