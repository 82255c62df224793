"""Fuzzy self-tuning of the backstepping gains k1, k2 (paper section 3.2, Eq. 37, Tables 2-3).

Pure maths: no bus, no clock. The node loop calls :meth:`GainMap.lookup` once per control step;
everything else (exact inference, surfaces, the map build) runs at start-up or off-line.

Inference (Mamdani)
-------------------
Inputs, SI: ``e1 = theta - theta_r`` (rad) and its derivative ``de1`` (rad/s). Each has five
sets NB NS ZO PS PB on a symmetric universe ``[-R, R]`` (``R`` = ``e1_range`` or ``de1_range``),
with peaks evenly spaced at ``-R, -R/2, 0, R/2, R`` and half-width ``h = R/2``::

    NB(x) = clip((-h - x) / h, 0, 1)     1 for x <= -R, 0 for x >= -R/2   (left shoulder)
    NS(x) = max(0, 1 - |x + h| / h)      triangle (-R, -R/2, 0)
    ZO(x) = max(0, 1 - |x| / h)          triangle (-R/2, 0, R/2)
    PS(x) = max(0, 1 - |x - h| / h)      triangle (0, R/2, R)
    PB(x) = clip((x - h) / h, 0, 1)      0 for x <= R/2, 1 for x >= R     (right shoulder)

They form a partition of unity (at every x the memberships sum to 1, at most two are non-zero)
and an input beyond the universe belongs fully to the outer set.

Outputs k1 and k2, three sets each, with peaks ``(ps, pm, pb)`` from the configuration::

    PS = triangle(2 ps - pm, ps, pm)     symmetric about ps
    PM = triangle(ps, pm, pb)
    PB = triangle(pm, pb, 2 pb - pm)     symmetric about pb

on the output universe ``[2 ps - pm, 2 pb - pm]``, sampled at ``output_samples`` evenly spaced
points ``x_i`` (default 1001: a step of 0.01 for the default k1 and k2 sets).

Rule ``(i, j)`` of a table reads: IF de1 is ``LABELS_IN[i]`` AND e1 is ``LABELS_IN[j]`` THEN k is
``table[i][j]``; both tables are indexed ``[de1 row][e1 column]`` as Table 2 prints them (Table 3
is stored the same way). Firing strength ``w_ij = min(mu_de1_i, mu_e1_j)`` (AND = min); the
activation of an output set is the max of the strengths of its rules; implication clips the
set at its activation (min); aggregation is the max over the clipped sets; defuzzification is
Eq. 37 on the samples::

    rho = sum_i x_i mu(x_i) / sum_i mu(x_i)

Note on the rule tables: Table 2 is constant along e1 and Table 3 constant along de1, yet with
min-AND over the full 5 x 5 tables (which this module keeps, so any cell can be calibrated)
k1 still depends weakly on e1: a rule's strength is capped by ``M(e1) = max_j mu_e1_j``, which is
1 at the set peaks and beyond the universe but 0.5 half-way between two peaks. With the default
sets the effect is at most about 0.14 on k1 (and likewise on k2 through de1); it vanishes where
``M = 1``. A pre-simplified five-rule base would not show it.

Default universes, tied to the plant (paper section 4 and Remark 4):

* ``e1_range_deg = 2``: the paper's SBCKLF keeps the steady-state error bound at 0.9 deg and the
  transient error bound at 1.7-2.3 deg, so an error of 2 deg is "big" (PB, k2 at its top) and
  0.9 deg is "small" (close to PS at 1 deg).
* ``de1_range_deg_s = 100``: near the backstepping manifold (eps2 ~ 0, Eq. 25) the error decays
  as de1 = -k1 e1 with k1 ~ 47.5 1/s, so a full-scale error of 2 deg comes with de1 of about
  95 deg/s. The valve itself can slew at about 1100 deg/s (12 V against the back-EMF damping),
  far beyond this, so de1 saturates PB during large steps, which is what asks for the top k1.
* Output sets at 45/47.5/50 (k1) and 65/67.5/70 (k2): with these shapes the defuzzified k1 stays
  in [45, 50] and k2 in [65, 70], the intervals Remark 4 settled on; both stay above the floor
  of 20 that Remark 4 derives (b = min(2 k1, 2 k2 - 2 a) >= 40).

The hot path (:class:`GainMap`): the exact inference above is precomputed on a 2D grid over
``[-e1_range, e1_range] x [-de1_range, de1_range]`` (default 81 x 81 nodes) and evaluated with
bilinear interpolation, clamping the inputs at the grid edges (exact, since beyond the universe
the memberships do not change): the kernel :func:`ecu.control.kernels.gain_lookup`, which the
controllers and the compiled sweeps call. This is what a production ECU does with a
calibration map. With the defaults the map is within about 0.01 of the exact inference (first
order in the node spacing: the surfaces have corners that do not lie on grid lines).

>>> tuner = FuzzyTuner()
>>> k1, k2 = tuner.infer(0.0, 0.0)
>>> round(k1, 9), round(k2, 9)
(45.0, 65.0)
>>> k1, k2 = tuner.gain_map().lookup(0.0, 10.0)
>>> round(k1, 6), round(k2, 6)
(50.0, 65.0)
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, fields, replace
from typing import Any, Mapping, NamedTuple

import numpy as np

from ecu.control.kernels import GAIN_MAP, GainMapData, gain_lookup
from ecu.estimation import fields as record_fields, record

LABELS_IN = ("NB", "NS", "ZO", "PS", "PB")
LABELS_OUT = ("PS", "PM", "PB")

#: Table 2 as printed (rows = de1 NB..PB, columns = e1 NB..PB): the k1 rules.
TABLE2_K1 = (
    ("PB", "PB", "PB", "PB", "PB"),
    ("PM", "PM", "PM", "PM", "PM"),
    ("PS", "PS", "PS", "PS", "PS"),
    ("PM", "PM", "PM", "PM", "PM"),
    ("PB", "PB", "PB", "PB", "PB"),
)

#: Table 3 as printed (rows = de1 NB..PB, columns = e1 NB..PB): the k2 rules.
TABLE3_K2 = (
    ("PB", "PM", "PS", "PM", "PB"),
    ("PB", "PM", "PS", "PM", "PB"),
    ("PB", "PM", "PS", "PM", "PB"),
    ("PB", "PM", "PS", "PM", "PB"),
    ("PB", "PM", "PS", "PM", "PB"),
)

#: Remark 4: the settling requirement gives b >= 40, hence k1 >= 20 (and k2 >= 20 + a > 20).
MIN_GAIN = 20.0

_BLOCK = 1 << 20  # elements of the (N, 3, S) temporaries per vectorised block (8 MB each)


def _as_table(name: str, table) -> tuple[tuple[str, ...], ...]:
    try:
        rows = tuple(tuple(row) for row in table)
    except TypeError:
        raise ValueError(f"{name} must be a 5 x 5 table of output labels") from None
    if len(rows) != 5 or any(len(row) != 5 for row in rows):
        raise ValueError(f"{name} must be a 5 x 5 table (rows de1, columns e1), got {table!r}")
    for row in rows:
        for cell in row:
            if cell not in LABELS_OUT:
                raise ValueError(f"{name}: unknown output label {cell!r}; valid: {', '.join(LABELS_OUT)}")
    return rows


def _check_int(name: str, value, minimum: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")


@dataclass(frozen=True)
class FuzzyTunerConfig:
    """Calibration of the fuzzy tuner (``ecu/calibration.toml``, section ``[fuzzy]``).

    Input universes are given in degrees as calibration engineers read them; the maths uses
    :attr:`e1_range` (rad) and :attr:`de1_range` (rad/s).
    """

    e1_range_deg: float = 2.0          # deg, e1 where NB/PB saturate (NS/PS peak at half)
    de1_range_deg_s: float = 100.0     # deg/s, de1 where NB/PB saturate
    k1_peaks: tuple[float, float, float] = (45.0, 47.5, 50.0)   # PS, PM, PB peaks of k1
    k2_peaks: tuple[float, float, float] = (65.0, 67.5, 70.0)   # PS, PM, PB peaks of k2
    k1_table: tuple[tuple[str, ...], ...] = TABLE2_K1
    k2_table: tuple[tuple[str, ...], ...] = TABLE3_K2
    output_samples: int = 1001         # samples x_i of each output universe for Eq. 37
    map_points_e1: int = 81            # lookup-map nodes along e1
    map_points_de1: int = 81           # lookup-map nodes along de1

    def __post_init__(self):
        for name in ("e1_range_deg", "de1_range_deg_s"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) \
                    or not math.isfinite(value) or value <= 0.0:
                raise ValueError(f"{name} must be a positive finite number, got {value!r}")
        for name in ("k1_peaks", "k2_peaks"):
            try:
                peaks = tuple(float(p) for p in getattr(self, name))
            except (TypeError, ValueError):
                raise ValueError(f"{name} must be three numbers (PS, PM, PB)") from None
            if len(peaks) != 3 or not all(math.isfinite(p) for p in peaks):
                raise ValueError(f"{name} must be three finite numbers (PS, PM, PB), got {peaks!r}")
            if not peaks[0] < peaks[1] < peaks[2]:
                raise ValueError(f"{name} must be strictly increasing (PS < PM < PB), got {peaks!r}")
            if peaks[0] < MIN_GAIN:
                raise ValueError(f"{name}: PS peak {peaks[0]} is below {MIN_GAIN} (Remark 4: b >= 40)")
            object.__setattr__(self, name, peaks)
        for name in ("k1_table", "k2_table"):
            object.__setattr__(self, name, _as_table(name, getattr(self, name)))
        _check_int("output_samples", self.output_samples, 3)
        _check_int("map_points_e1", self.map_points_e1, 2)
        _check_int("map_points_de1", self.map_points_de1, 2)
        for name in ("k1_peaks", "k2_peaks"):
            ps, pm, pb = getattr(self, name)
            step = 2.0 * (pb - ps) / (self.output_samples - 1)
            if step >= min(pm - ps, pb - pm):
                raise ValueError(f"output_samples={self.output_samples} is too coarse for {name}: "
                                 f"the sample step {step:g} must be below the narrowest half-width "
                                 f"{min(pm - ps, pb - pm):g}, or a set may fall between samples")

    @property
    def e1_range(self) -> float:
        """Full scale of e1 in rad."""
        return math.radians(self.e1_range_deg)

    @property
    def de1_range(self) -> float:
        """Full scale of de1 in rad/s."""
        return math.radians(self.de1_range_deg_s)

    @classmethod
    def from_section(cls, name: str, sec: Mapping[str, Any], keys: Mapping[str, str],
                     **fixed: Any) -> "FuzzyTunerConfig":
        """The settings of calibration section ``name`` (its values ``sec``): field F from its
        key ``keys[F]``, the ``fixed`` fields as given. A value it refuses is a ValueError that
        names the calibration key (``stbc.fuzzy_k1_peaks``), not the field (``k1_peaks``)."""
        try:
            return cls().with_overrides({**{f: sec[k] for f, k in keys.items()}, **fixed})
        except ValueError as exc:
            text = str(exc)
            for f, k in keys.items():
                text = re.sub(rf"\b{f}\b", f"{name}.{k}", text)
            raise ValueError(text) from None

    def with_overrides(self, values: dict) -> "FuzzyTunerConfig":
        """A copy with the given fields replaced (e.g. a calibration file's ``[fuzzy]`` table)."""
        names = {f.name for f in fields(self)}
        unknown = sorted(set(values) - names)
        if unknown:
            raise ValueError(f"unknown fuzzy parameter(s) {', '.join(unknown)}; valid: {', '.join(sorted(names))}")
        return replace(self, **values)


def input_memberships(x, full_scale: float) -> np.ndarray:
    """Memberships of ``x`` (any shape) in NB NS ZO PS PB; shape ``x.shape + (5,)``."""
    u = np.asarray(x, dtype=float) / (0.5 * full_scale)   # universe [-2, 2], peaks at integers
    return np.stack([
        np.clip(-1.0 - u, 0.0, 1.0),
        np.clip(1.0 - np.abs(u + 1.0), 0.0, 1.0),
        np.clip(1.0 - np.abs(u), 0.0, 1.0),
        np.clip(1.0 - np.abs(u - 1.0), 0.0, 1.0),
        np.clip(u - 1.0, 0.0, 1.0),
    ], axis=-1)


def _triangle(x: np.ndarray, a: float, b: float, c: float) -> np.ndarray:
    return np.maximum(0.0, np.minimum((x - a) / (b - a), (c - x) / (c - b)))


class _Output:
    """One output variable: its sampled universe, its three sets and its rule table."""

    def __init__(self, peaks, table, samples):
        ps, pm, pb = peaks
        self.x = np.linspace(2.0 * ps - pm, 2.0 * pb - pm, samples)
        self.mf = np.stack([_triangle(self.x, 2.0 * ps - pm, ps, pm),
                            _triangle(self.x, ps, pm, pb),
                            _triangle(self.x, pm, pb, 2.0 * pb - pm)])       # (3, S)
        # masks[L, i, j] is True where table[i][j] is LABELS_OUT[L]
        self.masks = np.array([[[cell == label for cell in row] for row in table]
                               for label in LABELS_OUT])                       # (3, 5, 5)

    def activations(self, w: np.ndarray) -> np.ndarray:
        """Strength of each output set (max over its rules) from rule strengths (N, 5, 5)."""
        return np.max(np.where(self.masks[None], w[:, None], 0.0), axis=(2, 3))   # (N, 3)

    def aggregate(self, act: np.ndarray) -> np.ndarray:
        """max over sets of min(set, activation): the aggregated output set, (N, S)."""
        return np.max(np.minimum(self.mf[None], act[:, :, None]), axis=1)

    def defuzzify(self, mu: np.ndarray) -> np.ndarray:
        # Eq. 37: rho = sum x_i mu(x_i) / sum mu(x_i)
        den = mu.sum(axis=1)
        if not np.all(den > 0.0):
            raise ValueError("no output set is active (empty aggregated membership)")
        return (mu @ self.x) / den


class Surfaces(NamedTuple):
    """Output surfaces on a grid: ``k1[i, j] = k1(e1[j], de1[i])`` (numpy.meshgrid 'xy' order)."""

    e1: np.ndarray    # rad, (n_e1,)
    de1: np.ndarray   # rad/s, (n_de1,)
    k1: np.ndarray    # (n_de1, n_e1)
    k2: np.ndarray    # (n_de1, n_e1)


class FuzzyTuner:
    """Exact Mamdani inference of (k1, k2) from (e1, de1); builds the hot-path :class:`GainMap`."""

    def __init__(self, config: FuzzyTunerConfig | None = None):
        self.config = FuzzyTunerConfig() if config is None else config
        samples = self.config.output_samples
        self._k1 = _Output(self.config.k1_peaks, self.config.k1_table, samples)
        self._k2 = _Output(self.config.k2_peaks, self.config.k2_table, samples)

    @property
    def k1_universe(self) -> np.ndarray:
        """The samples x_i of k1 used by Eq. 37 (a copy)."""
        return self._k1.x.copy()

    @property
    def k2_universe(self) -> np.ndarray:
        """The samples x_i of k2 used by Eq. 37 (a copy)."""
        return self._k2.x.copy()

    def _prepare(self, e1, de1):
        e1, de1 = np.broadcast_arrays(np.asarray(e1, dtype=float), np.asarray(de1, dtype=float))
        if np.isnan(e1).any() or np.isnan(de1).any():
            raise ValueError("e1 and de1 must not be NaN")
        return e1, de1

    def _strengths(self, e1: np.ndarray, de1: np.ndarray) -> np.ndarray:
        """Rule strengths w[n, i, j] = min(mu_de1_i, mu_e1_j) for flat inputs, (N, 5, 5)."""
        mu_e = input_memberships(e1, self.config.e1_range)
        mu_d = input_memberships(de1, self.config.de1_range)
        return np.minimum(mu_d[:, :, None], mu_e[:, None, :])

    def activations(self, e1: float, de1: float) -> tuple[np.ndarray, np.ndarray]:
        """Activation of PS, PM, PB for k1 and for k2 at one point (two arrays of 3)."""
        e1, de1 = self._prepare([e1], [de1])
        w = self._strengths(e1, de1)
        return self._k1.activations(w)[0], self._k2.activations(w)[0]

    def aggregate(self, e1: float, de1: float) -> tuple[np.ndarray, np.ndarray]:
        """The aggregated (clipped, max-combined) output sets of k1 and k2 on their samples."""
        a1, a2 = self.activations(e1, de1)
        return self._k1.aggregate(a1[None])[0], self._k2.aggregate(a2[None])[0]

    def infer_array(self, e1, de1) -> tuple[np.ndarray, np.ndarray]:
        """Exact inference at many points (inputs broadcast together); returns (k1, k2) arrays."""
        e1, de1 = self._prepare(e1, de1)
        shape = e1.shape
        e1, de1 = e1.ravel(), de1.ravel()
        k1 = np.empty(e1.size)
        k2 = np.empty(e1.size)
        step = max(1, _BLOCK // (3 * self.config.output_samples))
        for s in range(0, e1.size, step):
            w = self._strengths(e1[s:s + step], de1[s:s + step])
            for out, k in ((self._k1, k1), (self._k2, k2)):
                k[s:s + step] = out.defuzzify(out.aggregate(out.activations(w)))
        return k1.reshape(shape), k2.reshape(shape)

    def infer(self, e1: float, de1: float) -> tuple[float, float]:
        """Exact inference at one point: e1 in rad, de1 in rad/s -> (k1, k2)."""
        k1, k2 = self.infer_array([e1], [de1])
        return float(k1[0]), float(k2[0])

    def surfaces(self, n_e1: int = 101, n_de1: int = 101, span: float = 1.0) -> Surfaces:
        """k1(e1, de1), k2(e1, de1) on an even grid over ``span`` times the input universes."""
        _check_int("n_e1", n_e1, 2)
        _check_int("n_de1", n_de1, 2)
        if not (math.isfinite(span) and span > 0.0):
            raise ValueError(f"span must be a positive finite number, got {span!r}")
        e1 = np.linspace(-span * self.config.e1_range, span * self.config.e1_range, n_e1)
        de1 = np.linspace(-span * self.config.de1_range, span * self.config.de1_range, n_de1)
        ee, dd = np.meshgrid(e1, de1)
        k1, k2 = self.infer_array(ee, dd)
        return Surfaces(e1, de1, k1, k2)

    def gain_map(self) -> "GainMap":
        """The lookup map over the input universes, on the configured grid."""
        s = self.surfaces(self.config.map_points_e1, self.config.map_points_de1)
        return GainMap(self.config.e1_range, self.config.de1_range, s.k1.T, s.k2.T)


def gain_map_data(e1_range: float, de1_range: float, k1_grid, k2_grid) -> GainMapData:
    """The kernels' form of a gain map (:class:`ecu.control.kernels.GainMapData`): k1_grid[i][j]
    and k2_grid[i][j] the gains at e1 node i, de1 node j of an even grid over [-e1_range,
    e1_range] x [-de1_range, de1_range]. ValueError for grids that are not equal, finite and at
    least 2 x 2, or ranges that are not positive and finite."""
    k1_grid = np.asarray(k1_grid, dtype=float)
    k2_grid = np.asarray(k2_grid, dtype=float)
    if k1_grid.ndim != 2 or k1_grid.shape != k2_grid.shape or min(k1_grid.shape) < 2:
        raise ValueError(f"k1_grid and k2_grid must be equal 2D grids of at least 2 x 2, "
                         f"got {k1_grid.shape} and {k2_grid.shape}")
    if not (np.all(np.isfinite(k1_grid)) and np.all(np.isfinite(k2_grid))):
        raise ValueError("gain grids must be finite")
    if not (math.isfinite(e1_range) and e1_range > 0.0 and math.isfinite(de1_range) and de1_range > 0.0):
        raise ValueError("e1_range and de1_range must be positive finite numbers")
    n_e, n_d = k1_grid.shape
    c = record(GAIN_MAP)
    m = record_fields(c)
    m.e1_range, m.de1_range = float(e1_range), float(de1_range)
    m.e_scale = (n_e - 1) / (2.0 * e1_range)      # grid cells per rad
    m.d_scale = (n_d - 1) / (2.0 * de1_range)     # grid cells per rad/s
    m.e_last, m.d_last = float(n_e - 1), float(n_d - 1)
    m.n_d, m.i_top, m.j_top = n_d, n_e - 2, n_d - 2
    return GainMapData(c, np.ascontiguousarray(k1_grid.ravel()), np.ascontiguousarray(k2_grid.ravel()))


class GainMap:
    """Bilinear lookup of (k1, k2) on a grid over [-e1_range, e1_range] x [-de1_range, de1_range].

    ``k1_grid[i][j]`` is k1 at ``e1 = -e1_range + i * step_e1`` and ``de1 = -de1_range +
    j * step_de1``. Inputs outside the grid are clamped to its edge. The lookup is the kernel
    :func:`ecu.control.kernels.gain_lookup` on :attr:`data` (:func:`gain_map_data`), the one
    the controllers and the sweeps call. A NaN input raises ValueError.
    """

    def __init__(self, e1_range: float, de1_range: float, k1_grid, k2_grid):
        self.data = gain_map_data(e1_range, de1_range, k1_grid, k2_grid)
        self.shape = np.shape(k1_grid)
        self.e1_range = float(e1_range)
        self.de1_range = float(de1_range)

    def lookup(self, e1: float, de1: float) -> tuple[float, float]:
        """(k1, k2) at e1 (rad), de1 (rad/s) by bilinear interpolation, clamped at the edges."""
        d = self.data
        k1, k2 = gain_lookup(d.c, d.k1, d.k2, e1, de1)
        if k1 != k1:                          # the grids are finite: a NaN input
            raise ValueError(f"gain map lookup at a NaN input (e1 {e1!r}, de1 {de1!r})")
        return k1, k2

    __call__ = lookup
