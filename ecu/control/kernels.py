"""Per-step kernels of the control laws, written once: numba over plain data.

The node's controllers (ecu/control/backstepping.py, ecu/control/fuzzy.py's :class:`GainMap`) are
thin wrappers that call these kernels, and the compiled sweep step (ecu/fast.py) calls the
same functions on the same data, so node and sweep agree bit for bit by construction.

- :func:`gain_lookup`: the fuzzy gain map's bilinear lookup (ecu/control/fuzzy.py: the exact Mamdani
  inference of Eq. 37 and Tables 2-3, precomputed on a grid), clamped at the grid's edges;
- :func:`law_voltage`: the backstepping law of Eq. 24 with the friction and detent boundary
  layers (ecu/control/backstepping.py's docstring has the derivation and the corrections);
- the whole control step of each law, the supply limit |u| <= duty_limit * supply_V included:
  :func:`pid_step`, :func:`fuzzy_pid_step`, :func:`backstepping_step` (bc's fixed gains or the
  fuzzy gains of stbc, kf-stbc, sbcklf and sbcklf-ma at (e1, de1) = (x1 - r, x2 - r'), times
  the fault injection's gain scale, then Eq. 24) on the states a filter gave, and
  :func:`raw_backstepping_step` (bc, stbc: the states from the raw measurement,
  :func:`measured_derivative`); :func:`control_reset`.

Data, as ecu/estimation's (docs/kernels.md): scalar constants are one-element structured
arrays with named fields (:func:`ecu.estimation.record`; :data:`CONTROL`, :data:`LAW`,
:data:`GAIN_MAP`, and the state :data:`CONTROL_STATE`), the map's grids plain float arrays
(:class:`GainMapData`). The records are built from the calibration
(``Controller.kernel_data``: :func:`ecu.control.base.control_record`,
:func:`ecu.control.backstepping.law_constants`, :func:`ecu.control.fuzzy.gain_map_data`), never
read off another object. The saturation sat() is
:func:`ecu.numerics.sat`, the one the estimators' model also uses.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from ecu.estimation import fields, record
from ecu.numerics import sat

__all__ = ["LAW", "GAIN_MAP", "CONTROL", "CONTROL_STATE", "GainMapData", "gain_lookup", "law_voltage",
           "reference_feedforward", "supply_limit", "measured_derivative", "control_reset",
           "pid_step", "fuzzy_pid_step", "backstepping_step", "raw_backstepping_step", "exercise"]

#: Constants of the backstepping law (Eq. 24) on the nominal model (Eq. 9).
LAW = np.dtype([
    ("inv_b", np.float64),          # 1 / b = J Ra / (n kt), V per rad/s^2
    ("spring", np.float64),         # ksp / J, 1/s^2
    ("alpha", np.float64),          # (n^2 kb kt / Ra + B) / J, 1/s
    ("theta0", np.float64),         # limp-home angle, rad
    ("spring_offset", np.float64),  # ksp theta0 / J, rad/s^2
    ("friction", np.float64),       # Fs / J, rad/s^2
    ("detent", np.float64),         # TLH / J, rad/s^2
    ("use_desired", np.int64),      # friction sign from x2d of Eq. 18 (1) or from x2 (0)
    ("friction_band", np.float64),  # rad/s, sat()'s boundary layer (0: sgn)
    ("detent_band", np.float64),    # rad
    ("detent_from_target", np.int64),  # the detent's side of theta0 from r (1) or x1 (0)
])

#: Constants of a gain map's bilinear lookup on a grid of n_e x n_d nodes over
#: [-e1_range, e1_range] x [-de1_range, de1_range].
GAIN_MAP = np.dtype([
    ("e1_range", np.float64),       # rad
    ("de1_range", np.float64),      # rad/s
    ("e_scale", np.float64),        # grid cells per rad, (n_e - 1) / (2 e1_range)
    ("d_scale", np.float64),        # grid cells per rad/s
    ("e_last", np.float64),         # n_e - 1
    ("d_last", np.float64),         # n_d - 1
    ("n_d", np.int64),              # nodes along de1 (the row length of the grids)
    ("i_top", np.int64),            # the last cell along e1, n_e - 2
    ("j_top", np.int64),            # the last cell along de1, n_d - 2
])


#: Constants of one controller's step besides the law: the supply limit, the reference
#: feed-forward, the measurement's derivative filter, the fixed or fuzzy gains, and the PIDs'
#: gains and feedforward (ecu.control.registry builds it from the calibration: control_constants).
CONTROL = np.dtype([
    ("duty_limit", np.float64),     # |u| <= duty_limit * supply_V
    ("dt", np.float64),             # control period, s
    ("reference_derivatives", np.int64),  # theta_r', theta_r'' fed forward: 2, 1 (theta_r') or 0
    ("a", np.float64),              # pole of the measurement's derivative low-pass (PIDs, bc, stbc)
    ("fresh_start", np.int64),      # 1: the derivative's first sample after reset is its own predecessor (PIDs)
    ("tuned", np.int64),            # backstepping: fuzzy gains from the map (1) or fixed k1, k2 (0)
    ("k1", np.float64),             # bc: the calibrated fixed gains (the node passes its live ones)
    ("k2", np.float64),
    ("model_input", np.int64),      # sbcklf: the model-aided KLF (sbcklf-ma)
    ("disturbance_compensation", np.int64),  # sbcklf-ma: the law cancels the filter's d (1) or not (0)
    ("kp", np.float64),             # PIDs: gains, V/rad, V/(rad s), V s/rad
    ("ki", np.float64),
    ("kd", np.float64),
    ("volts_per_Nm", np.float64),   # fuzzy PID feedforward: Ra / (n kt)
    ("ksp", np.float64),            # N m/rad
    ("TLH", np.float64),            # N m
    ("Fs", np.float64),             # N m
    ("theta0", np.float64),         # rad
    ("detent_band", np.float64),    # rad
    ("friction_band", np.float64),  # rad/s
    ("friction_gain", np.float64),  # x2d = theta_r' + friction_gain e, 1/s
])

#: A controller's state: the output applied last (after the supply limit), the angle and
#: velocity the law used, the gains in use, the PIDs' integral, the derivative filter's state.
CONTROL_STATE = np.dtype([
    ("u", np.float64), ("estimate", np.float64), ("velocity", np.float64), ("k1", np.float64),
    ("k2", np.float64), ("integral", np.float64), ("z_prev", np.float64), ("dz", np.float64),
    ("fresh", np.int64),
])


class GainMapData(NamedTuple):
    """A gain map as the kernels take it: its constants and its two grids, row-major
    (``k1[i * n_d + j]`` is k1 at e1 node i, de1 node j)."""

    c: np.ndarray      # GAIN_MAP
    k1: np.ndarray     # (n_e * n_d,)
    k2: np.ndarray     # (n_e * n_d,)


@njit(cache=True, inline="always")
def _grid_cell(x, last, top):
    """The cell of grid coordinate ``x`` and the fraction within it, clamped to the grid:
    (0, 0) below it, (top, 1) at or beyond ``last``."""
    if x <= 0.0:
        return 0, 0.0
    if x >= last:
        return top, 1.0
    i = int(x)
    return i, x - i


@njit(cache=True)
def gain_lookup(g, t1, t2, e1, de1):
    """(k1, k2) at e1 (rad), de1 (rad/s) by bilinear interpolation on the grids t1, t2 (``g``
    the :data:`GAIN_MAP` record), the inputs clamped at the grid's edges (exact: beyond the
    universes the memberships no longer change). A NaN input gives NaN gains."""
    m = g[0]
    if e1 != e1 or de1 != de1:
        return math.nan, math.nan
    # grid coordinates: x = (e1 + R_e) (n_e - 1) / (2 R_e), y likewise for de1
    i, fx = _grid_cell((e1 + m.e1_range) * m.e_scale, m.e_last, m.i_top)
    j, fy = _grid_cell((de1 + m.de1_range) * m.d_scale, m.d_last, m.j_top)
    n = m.n_d
    k = i * n + j
    # bilinear: along de1 on the rows i and i + 1, then along e1
    a, b, c, d = t1[k], t1[k + 1], t1[k + n], t1[k + n + 1]
    lo = a + (b - a) * fy
    k1 = lo + (c + (d - c) * fy - lo) * fx
    a, b, c, d = t2[k], t2[k + 1], t2[k + n], t2[k + n + 1]
    lo = a + (b - a) * fy
    k2 = lo + (c + (d - c) * fy - lo) * fx
    return k1, k2


@njit(cache=True)
def law_voltage(law, k1, k2, x1, x2, r, dr, ddr, w):
    """u of Eq. 24 (volts, before the supply saturation) for gains k1, k2, states x1, x2, the
    target r, r', r'' and an acceleration ``w`` (rad/s^2) the law cancels besides the model's
    beta (0: Eq. 24 as printed; :func:`backstepping_step` passes the disturbance estimate);
    ``law`` the :data:`LAW` record."""
    m = law[0]
    # eps1 = x1 - theta_r                                                        (15)
    e1 = x1 - r
    # the friction's sign: of x2d = -k1 eps1 + theta_r' (18), or of x2 as Eq. 9 prints it
    v = (dr - k1 * e1) if m.use_desired != 0 else x2
    # beta(x1, x2) of Eq. 9 with the boundary layers; the detent's side of theta0 from the
    # target or the estimate; plus w
    side = (r if m.detent_from_target != 0 else x1) - m.theta0
    beta = (m.spring_offset - m.friction * sat(v, m.friction_band)
            - m.detent * sat(side, m.detent_band)) + w
    k12 = k1 * k2
    # u = (1/b) [(ksp/J - 1 - k1 k2) x1 + (alpha - k1 - k2) x2 - (beta + w)
    #            + (1 + k1 k2) theta_r + (k1 + k2) theta_r' + theta_r'']         (24)
    return m.inv_b * ((m.spring - 1.0 - k12) * x1 + (m.alpha - k1 - k2) * x2 - beta
                      + (1.0 + k12) * r + (k1 + k2) * dr + ddr)


# ------------------------------------------------------------------ the whole control step

@njit(cache=True)
def reference_feedforward(c, dr, ddr):
    """theta_r', theta_r'' as the law gets them: both (reference_derivatives 2), theta_r' only
    (1: the paper's Remark 5 on the trapezium) or neither (0)."""
    m = c[0]
    if m.reference_derivatives < 2:
        ddr = 0.0
        if m.reference_derivatives < 1:
            dr = 0.0
    return dr, ddr


@njit(cache=True)
def supply_limit(u, u_max):
    """|u| <= u_max = duty_limit * supply_V: what the H-bridge can apply."""
    if u > u_max:
        return u_max
    if u < -u_max:
        return -u_max
    return u


@njit(cache=True)
def measured_derivative(c, s, z):
    """d(theta)/dt of the measurement: the finite difference through a first-order low-pass,
    dz += (1 - a) ((z - z_prev) / dt - dz), a = exp(-2 pi f dt) (the PIDs' derivative, and x2
    of bc and stbc, which have no filter). With ``fresh`` set (a PID after reset) the first
    sample is its own predecessor."""
    r = s[0]
    if r.fresh != 0:
        r.z_prev = z
        r.fresh = 0
    r.dz += (1.0 - c[0].a) * ((z - r.z_prev) / c[0].dt - r.dz)
    r.z_prev = z
    return r.dz


@njit(cache=True)
def control_reset(c, s, angle):
    """Controller.reset: at rest at ``angle`` (rad), no output, no integral; the derivative's
    predecessor is the angle, or (PIDs) the first sample."""
    r = s[0]
    r.u = 0.0
    r.estimate = angle
    r.velocity = 0.0
    r.integral = 0.0
    r.dz = 0.0
    r.z_prev = angle
    r.fresh = c[0].fresh_start


@njit(cache=True)
def _integrate(c, s, u, u_max, e, ki):
    # conditional integration: integrate unless saturated with the error pushing further out
    if -u_max < u < u_max or (u >= u_max) != (e > 0.0):
        s[0].integral += ki * e * c[0].dt


@njit(cache=True)
def pid_step(c, s, gain_scale, z, r, supply_V):
    """The PID step (ecu/control/pid.py): e = theta_r - theta,
    u = kp e + ki integral(e) dt - kd d(theta)/dt, the gains times ``gain_scale``, then the
    supply limit. Returns (u, d(theta)/dt)."""
    m = c[0]
    u_max = m.duty_limit * supply_V
    dz = measured_derivative(c, s, z)
    st = s[0]
    st.estimate = z
    st.velocity = dz
    e = r - z
    g = gain_scale
    u = m.kp * g * e + st.integral - m.kd * g * dz
    _integrate(c, s, u, u_max, e, m.ki * g)
    u = supply_limit(u, u_max)
    st.u = u
    return u, dz


@njit(cache=True)
def fuzzy_pid_step(c, g, t1, t2, s, gain_scale, z, r, dr, supply_V):
    """The fuzzy PID with feedforward (ecu/control/fuzzy_pid.py): kp %, kid % from the gain
    map at (e, theta_r' - d(theta)/dt),

        u = u_ff + (kp% Kp) e + (kid% Ki) integral(e) dt - (kid% Kd) d(theta)/dt
        u_ff = (Ra / (n kt)) [ksp (theta_r - theta0) + TLH sat((theta_r - theta0) / detent_band)
                              + Fs sat(x2d / friction_band)],  x2d = theta_r' + friction_gain e

    the gains times ``gain_scale``, then the supply limit. Returns (u, d(theta)/dt, kp %), kp %
    NaN for a NaN input of the map."""
    m = c[0]
    u_max = m.duty_limit * supply_V
    dr, _ = reference_feedforward(c, dr, 0.0)
    dz = measured_derivative(c, s, z)
    st = s[0]
    st.estimate = z
    st.velocity = dz
    e = r - z
    kp_pct, kid_pct = gain_lookup(g, t1, t2, e, dr - dz)
    gs = gain_scale
    ki = m.ki * gs * kid_pct * 0.01
    x2d = dr + m.friction_gain * e
    ff = m.volts_per_Nm * (m.ksp * (r - m.theta0) + m.TLH * sat(r - m.theta0, m.detent_band)
                           + m.Fs * sat(x2d, m.friction_band))
    u = ff + m.kp * gs * kp_pct * 0.01 * e + st.integral - m.kd * gs * kid_pct * 0.01 * dz
    _integrate(c, s, u, u_max, e, ki)
    u = supply_limit(u, u_max)
    st.u = u
    return u, dz, kp_pct


@njit(cache=True)
def backstepping_step(c, law, g, t1, t2, s, gain_scale, k1, k2, x1, x2, d, r, dr, ddr, supply_V):
    """The backstepping step on the states x1, x2: the gains (fuzzy from the map at
    (x1 - r, x2 - r') when ``tuned``, else k1, k2), times ``gain_scale``, u of Eq. 24, the supply
    limit. Returns (u, k1, k2); k1 NaN for a NaN input of the map.

    With ``disturbance_compensation`` (sbcklf-ma) the law also cancels ``d`` (rad/s^2), the
    filter's estimate of the lumped input disturbance D of Eq. 9 (ecu/estimation/klf.py, "Disturbance
    observer"): x2' = -(ksp/J) x1 - alpha x2 + beta + b u + D with u of Eq. 24 for beta + d gives
    the error dynamics (25)-(26) with D - d in place of D,

        eps1' = -k1 eps1 + eps2,    eps2' = -eps1 - k2 eps2 + (D - d),

    so a constant D, once estimated, leaves no steady error (eps1 = (D - d) / (1 + k1 k2)).
    Without it (every other controller) ``d`` is ignored and the step is Eq. 24 bit for bit.
    """
    m = c[0]
    u_max = m.duty_limit * supply_V
    dr, ddr = reference_feedforward(c, dr, ddr)
    st = s[0]
    st.estimate = x1
    st.velocity = x2
    if m.tuned != 0:
        k1, k2 = gain_lookup(g, t1, t2, x1 - r, x2 - dr)
    k1 = k1 * gain_scale
    k2 = k2 * gain_scale
    w = d if m.disturbance_compensation != 0 else 0.0
    u = supply_limit(law_voltage(law, k1, k2, x1, x2, r, dr, ddr, w), u_max)
    st.u = u
    st.k1 = k1
    st.k2 = k2
    return u, k1, k2


@njit(cache=True)
def raw_backstepping_step(c, law, g, t1, t2, s, gain_scale, k1, k2, z, r, dr, ddr, supply_V):
    """bc and stbc: x1 = z, x2 its :func:`measured_derivative`, then :func:`backstepping_step`
    (no disturbance estimate). Returns (u, x2, k1, k2)."""
    x2 = measured_derivative(c, s, z)
    u, k1, k2 = backstepping_step(c, law, g, t1, t2, s, gain_scale, k1, k2, z, x2, 0.0, r, dr, ddr, supply_V)
    return u, x2, k1, k2


def exercise() -> None:
    """Call every entry point the node calls once on small data: compiles them, or loads
    them from numba's cache."""
    law = record(LAW)
    fields(law).inv_b = 1.0
    g = record(GAIN_MAP)
    m = fields(g)
    m.e1_range, m.de1_range, m.e_scale, m.d_scale, m.e_last, m.d_last = 1.0, 1.0, 0.5, 0.5, 1.0, 1.0
    m.n_d = 2
    t = np.ones(4)
    gain_lookup(g, t, t, 0.1, 0.1)
    law_voltage(law, 1.0, 1.0, 0.1, 0.0, 0.2, 0.0, 0.0, 0.0)
    c = record(CONTROL)
    k = fields(c)
    k.duty_limit, k.dt, k.reference_derivatives = 0.95, 1e-3, 2
    st = record(CONTROL_STATE)
    control_reset(c, st, 0.1)
    pid_step(c, st, 1.0, 0.1, 0.2, 13.5)
    fuzzy_pid_step(c, g, t, t, st, 1.0, 0.1, 0.2, 0.0, 13.5)
    backstepping_step(c, law, g, t, t, st, 1.0, 1.0, 1.0, 0.1, 0.0, 0.0, 0.2, 0.0, 0.0, 13.5)
    raw_backstepping_step(c, law, g, t, t, st, 1.0, 1.0, 1.0, 0.1, 0.2, 0.0, 0.0, 13.5)
    sat(0.1, 0.0)
