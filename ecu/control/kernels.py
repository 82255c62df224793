"""Per-step kernels of the control laws, written once: numba over plain data.

The node's controllers (ecu/controllers/backstepping.py, ecu/fuzzy.py's :class:`GainMap`) are
thin wrappers that call these kernels, and the compiled sweep step (ecu/fast.py) calls the
same functions on the same data, so node and sweep agree bit for bit by construction.

- :func:`gain_lookup`: the fuzzy gain map's bilinear lookup (ecu/fuzzy.py: the exact Mamdani
  inference of Eq. 37 and Tables 2-3, precomputed on a grid), clamped at the grid's edges;
- :func:`law_voltage`: the backstepping law of Eq. 24 with the friction and detent boundary
  layers (ecu/controllers/backstepping.py's docstring has the derivation and the corrections);
- :func:`tuned_voltage`: the self-tuning step of stbc, kf-stbc, sbcklf and sbcklf-ma: gains
  from the map at (e1, de1) = (x1 - r, x2 - r'), times the fault injection's gain scale, then
  Eq. 24.

Data, as ecu/estimation's (docs/kernels.md): scalar constants are one-element structured
arrays with named fields (:func:`ecu.estimation.record`; :data:`LAW` and :data:`GAIN_MAP`),
the map's grids plain float arrays (:class:`GainMapData`). The records are built from the
calibration (:func:`ecu.controllers.backstepping.law_constants`,
:func:`ecu.fuzzy.gain_map_data`), never read off another object. The saturation sat() is
:func:`ecu.numerics.sat`, the one the estimators' model also uses.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from ecu.estimation import fields, record
from ecu.numerics import sat

__all__ = ["LAW", "GAIN_MAP", "GainMapData", "gain_lookup", "law_voltage", "tuned_voltage", "exercise"]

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


class GainMapData(NamedTuple):
    """A gain map as the kernels take it: its constants and its two grids, row-major
    (``k1[i * n_d + j]`` is k1 at e1 node i, de1 node j)."""

    c: np.ndarray      # GAIN_MAP
    k1: np.ndarray     # (n_e * n_d,)
    k2: np.ndarray     # (n_e * n_d,)


@njit(cache=True)
def gain_lookup(g, t1, t2, e1, de1):
    """(k1, k2) at e1 (rad), de1 (rad/s) by bilinear interpolation on the grids t1, t2 (``g``
    the :data:`GAIN_MAP` record), the inputs clamped at the grid's edges (exact: beyond the
    universes the memberships no longer change). A NaN input gives NaN gains."""
    m = g[0]
    if e1 != e1 or de1 != de1:
        return math.nan, math.nan
    # grid coordinates: x = (e1 + R_e) (n_e - 1) / (2 R_e), y likewise for de1
    x = (e1 + m.e1_range) * m.e_scale
    if x <= 0.0:
        i, fx = 0, 0.0
    elif x >= m.e_last:
        i, fx = m.i_top, 1.0
    else:
        i = int(x)
        fx = x - i
    y = (de1 + m.de1_range) * m.d_scale
    if y <= 0.0:
        j, fy = 0, 0.0
    elif y >= m.d_last:
        j, fy = m.j_top, 1.0
    else:
        j = int(y)
        fy = y - j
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
def law_voltage(law, k1, k2, x1, x2, r, dr, ddr):
    """u of Eq. 24 (volts, before the supply saturation) for gains k1, k2, states x1, x2 and the
    target r, r', r''; ``law`` the :data:`LAW` record."""
    m = law[0]
    # eps1 = x1 - theta_r                                                        (15)
    e1 = x1 - r
    # the friction's sign: of x2d = -k1 eps1 + theta_r' (18), or of x2 as Eq. 9 prints it
    v = (dr - k1 * e1) if m.use_desired != 0 else x2
    # beta(x1, x2) of Eq. 9 with the boundary layers; the detent's side of theta0 from the
    # target or the estimate
    side = (r if m.detent_from_target != 0 else x1) - m.theta0
    beta = (m.spring_offset - m.friction * sat(v, m.friction_band)
            - m.detent * sat(side, m.detent_band))
    k12 = k1 * k2
    # u = (1/b) [(ksp/J - 1 - k1 k2) x1 + (alpha - k1 - k2) x2 - beta
    #            + (1 + k1 k2) theta_r + (k1 + k2) theta_r' + theta_r'']         (24)
    return m.inv_b * ((m.spring - 1.0 - k12) * x1 + (m.alpha - k1 - k2) * x2 - beta
                      + (1.0 + k12) * r + (k1 + k2) * dr + ddr)


@njit(cache=True)
def tuned_voltage(law, g, t1, t2, gain_scale, x1, x2, r, dr, ddr):
    """The self-tuning step: (k1, k2) from the map at (x1 - r, x2 - r') times ``gain_scale``
    (1: as calibrated), then u of Eq. 24. Returns (u, k1, k2)."""
    k1, k2 = gain_lookup(g, t1, t2, x1 - r, x2 - dr)
    k1 = k1 * gain_scale
    k2 = k2 * gain_scale
    return law_voltage(law, k1, k2, x1, x2, r, dr, ddr), k1, k2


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
    law_voltage(law, 1.0, 1.0, 0.1, 0.0, 0.2, 0.0, 0.0)
    tuned_voltage(law, g, t, t, 1.0, 0.1, 0.0, 0.2, 0.0, 0.0)
    sat(0.1, 0.0)
