"""Tests of the fuzzy gain tuner (ecu/control/fuzzy.py): against scikit-fuzzy, the lookup map against the
exact inference, hand checks that follow from the paper's tables, and configuration errors.

References are independent of the module: scikit-fuzzy builds the same Mamdani system from its
own membership generators (trimf/trapmf), its own rule engine (skfuzzy.control) and its own
fuzzy operations. All randomness is seeded.

scikit-fuzzy behaviours handled here (each one is commented where it matters):

* ``interp_membership`` returns 0 outside the sampled universe by default
  (``zero_outside_x=True``), so an input beyond the universe would fire no rule at all. The
  module's outer sets are shoulders (an input beyond the universe is fully NB or PB), which is
  ``zero_outside_x=False``: hold the edge value.
* ``ControlSystemSimulation`` clips inputs to the antecedent universe (``clip_to_bounds=True``,
  its default; ``False`` raises IndexError). Clipping is equivalent to the shoulders only because
  the antecedent universes end exactly where NB and PB reach 1.
* ``defuzzify_method='centroid'`` is not Eq. 37 on the samples: it is the area centroid of the
  piecewise-linear interpolation of the aggregated set, on a universe upsampled with the clip
  points (but not with every kink: where a clipped set's slope meets another set's plateau the
  corner is cut within one sample step). Both it and Eq. 37 on a grid of step h approximate the
  continuous centroid to O(h^2) at each kink; see ``CENTROID_RTOL``.
* With array inputs the simulation disables its cache and clears the term memberships after
  ``compute()``, so the rule activations (the cuts) are compared in scalar mode.
* scikit-fuzzy 0.5 does not declare its ``networkx`` dependency (``skfuzzy.control`` imports it),
  and its aggregation passes ``out`` positionally to ``np.maximum`` (deprecated in numpy 2.4).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from ecu.control.fuzzy import (
    LABELS_IN,
    LABELS_OUT,
    MIN_GAIN,
    TABLE2_K1,
    TABLE3_K2,
    FuzzyTuner,
    FuzzyTunerConfig,
    GainMap,
    input_memberships,
)

fuzz = pytest.importorskip("skfuzzy")
ctrl = pytest.importorskip("skfuzzy.control")

# skfuzzy.control calls np.maximum(a, b, out) with a positional out, which numpy 2.4 deprecates.
pytestmark = pytest.mark.filterwarnings(
    "ignore:Passing more than 2 positional arguments to np.maximum:DeprecationWarning")

CFG = FuzzyTunerConfig()
E = CFG.e1_range       # rad
D = CFG.de1_range      # rad/s

# Tolerances.
# Same inference, same samples, only floating-point rounding differs (a few ulps of ~50).
EXACT_RTOL = 1e-12
# Eq. 37 on the default samples (step h = 0.01) against skfuzzy's piecewise-linear centroid.
# Each corner of the aggregated set that falls between samples shifts a centroid by at most
# |x_k - c| * |dm| * h^2 / 8 / A: with |x_k - c| <= 3.75 (corner to centroid), slope jump
# |dm| <= 0.8 (slopes are +-1/2.5), h^2 = 1e-4 and area A >= 1.875 (one triangle clipped at 0.5),
# that is 2e-5 per corner; a few corners on each side give some 5e-5, i.e. 1e-6 of k ~ 47.
# Measured worst case here: about 1.3e-5 absolute (2.7e-7 relative).
CENTROID_RTOL = 1e-6
# The lookup map (81 x 81 nodes) against the exact inference, see test_map_matches_exact_inference.
MAP_ATOL = 0.02


# ---------------------------------------------------------------- independent skfuzzy reference

def _input_universe(full_scale: float) -> np.ndarray:
    # 401 samples put every breakpoint (-R, -R/2, 0, R/2, R) on a sample, so interpolating the
    # sampled membership functions is exact.
    return np.linspace(-full_scale, full_scale, 401)


def _input_mfs(universe: np.ndarray, full_scale: float) -> dict[str, np.ndarray]:
    r, h = full_scale, full_scale / 2.0
    return {
        "NB": fuzz.trapmf(universe, [-r, -r, -r, -h]),    # left shoulder: 1 at -R, 0 from -R/2
        "NS": fuzz.trimf(universe, [-r, -h, 0.0]),
        "ZO": fuzz.trimf(universe, [-h, 0.0, h]),
        "PS": fuzz.trimf(universe, [0.0, h, r]),
        "PB": fuzz.trapmf(universe, [h, r, r, r]),         # right shoulder
    }


def _output_universe(peaks) -> np.ndarray:
    ps, pm, pb = peaks
    return np.linspace(2 * ps - pm, 2 * pb - pm, CFG.output_samples)


def _output_mfs(universe: np.ndarray, peaks) -> dict[str, np.ndarray]:
    ps, pm, pb = peaks
    return {
        "PS": fuzz.trimf(universe, [2 * ps - pm, ps, pm]),
        "PM": fuzz.trimf(universe, [ps, pm, pb]),
        "PB": fuzz.trimf(universe, [pm, pb, 2 * pb - pm]),
    }


@pytest.fixture(scope="module")
def tuner() -> FuzzyTuner:
    return FuzzyTuner(CFG)


@pytest.fixture(scope="module")
def gain_map(tuner) -> GainMap:
    return tuner.gain_map()


@pytest.fixture(scope="module")
def skfuzzy_system():
    """The same 25 + 25 rules built with skfuzzy.control."""
    e1 = ctrl.Antecedent(_input_universe(E), "e1")
    de1 = ctrl.Antecedent(_input_universe(D), "de1")
    for var, r in ((e1, E), (de1, D)):
        for label, mf in _input_mfs(var.universe, r).items():
            var[label] = mf
    outputs = {}
    for name, peaks in (("k1", CFG.k1_peaks), ("k2", CFG.k2_peaks)):
        var = ctrl.Consequent(_output_universe(peaks), name, defuzzify_method="centroid")
        for label, mf in _output_mfs(var.universe, peaks).items():
            var[label] = mf
        outputs[name] = var
    rules = []
    for name, table in (("k1", TABLE2_K1), ("k2", TABLE3_K2)):
        for i, row_label in enumerate(LABELS_IN):          # rows: de1
            for j, col_label in enumerate(LABELS_IN):      # columns: e1
                rules.append(ctrl.Rule(de1[row_label] & e1[col_label], outputs[name][table[i][j]]))
    assert len(rules) == 50
    return ctrl.ControlSystem(rules), outputs


def _skfuzzy_eq37(e1: float, de1: float):
    """Mamdani with skfuzzy's membership generators and fuzzy operations, Eq. 37 at the end."""
    mu = {}
    for name, x, r in (("e1", e1, E), ("de1", de1, D)):
        universe = _input_universe(r)
        # zero_outside_x=False: beyond the universe hold the edge value (the shoulders).
        mu[name] = {label: float(fuzz.interp_membership(universe, mf, x, zero_outside_x=False))
                    for label, mf in _input_mfs(universe, r).items()}
    results = []
    for table, peaks in ((TABLE2_K1, CFG.k1_peaks), (TABLE3_K2, CFG.k2_peaks)):
        x = _output_universe(peaks)
        sets = _output_mfs(x, peaks)
        aggregated = np.zeros_like(x)
        for i, row_label in enumerate(LABELS_IN):
            for j, col_label in enumerate(LABELS_IN):
                strength = np.fmin(mu["de1"][row_label], mu["e1"][col_label])           # AND = min
                clipped = np.fmin(strength, sets[table[i][j]])                           # implication
                aggregated = np.fmax(aggregated, clipped)                                # aggregation
        results.append((aggregated, float(np.sum(x * aggregated) / np.sum(aggregated))))  # Eq. 37
    return results


def _random_points(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """n points: most within 1.5x the universes, a tenth far beyond (up to 100x), some on
    breakpoints (peaks, half-way points) where the membership functions have corners."""
    e1 = rng.uniform(-1.5, 1.5, n) * E
    de1 = rng.uniform(-1.5, 1.5, n) * D
    far = rng.random(n) < 0.1
    e1[far] *= rng.uniform(1.0, 70.0, far.sum())
    de1[far] *= rng.uniform(1.0, 70.0, far.sum())
    corners = np.array([-2.0, -1.5, -1.0, -0.5, 0.0, 0.5, 1.0, 1.5, 2.0]) / 2.0
    k = n // 10
    e1[:k] = rng.choice(corners, k) * E
    de1[k:2 * k] = rng.choice(corners, k) * D
    return e1, de1


# ---------------------------------------------------------------- agreement with scikit-fuzzy

def test_matches_skfuzzy_operations_and_eq37_exactly(tuner):
    """Same sets, rules and samples through skfuzzy's own operations: agreement to rounding."""
    rng = np.random.default_rng(20230537)
    e1, de1 = _random_points(rng, 1200)
    k1, k2 = tuner.infer_array(e1, de1)
    worst_mu = worst_k = 0.0
    for n in range(e1.size):
        (mu1_ref, k1_ref), (mu2_ref, k2_ref) = _skfuzzy_eq37(e1[n], de1[n])
        mu1, mu2 = tuner.aggregate(e1[n], de1[n])
        worst_mu = max(worst_mu, np.abs(mu1 - mu1_ref).max(), np.abs(mu2 - mu2_ref).max())
        worst_k = max(worst_k, abs(k1[n] - k1_ref) / k1_ref, abs(k2[n] - k2_ref) / k2_ref)
    assert worst_mu <= 1e-12
    assert worst_k <= EXACT_RTOL


def test_matches_skfuzzy_control_system(skfuzzy_system, tuner):
    """skfuzzy.control with the same 25 + 25 rules and defuzzify_method='centroid'."""
    system, _ = skfuzzy_system
    rng = np.random.default_rng(37)
    e1, de1 = _random_points(rng, 1500)
    sim = ctrl.ControlSystemSimulation(system)     # clip_to_bounds=True: see the module docstring
    sim.input["e1"] = e1
    sim.input["de1"] = de1
    sim.compute()
    k1_ref, k2_ref = np.asarray(sim.output["k1"]), np.asarray(sim.output["k2"])
    k1, k2 = tuner.infer_array(e1, de1)
    rel = max(np.max(np.abs(k1 - k1_ref) / k1_ref), np.max(np.abs(k2 - k2_ref) / k2_ref))
    assert rel <= CENTROID_RTOL, f"max relative difference {rel:.3g}"
    # The difference is the defuzzifier's discretisation, not the inference: it shrinks as the
    # samples of Eq. 37 get finer (towards skfuzzy's own O(h^2) residual).
    fine = FuzzyTuner(FuzzyTunerConfig(output_samples=10001))
    f1, f2 = fine.infer_array(e1, de1)
    rel_fine = max(np.max(np.abs(f1 - k1_ref) / k1_ref), np.max(np.abs(f2 - k2_ref) / k2_ref))
    assert rel_fine < rel


def test_rule_activations_match_skfuzzy_control(skfuzzy_system, tuner):
    """The cut of every output set (max of its rules' min-AND strengths), in scalar mode."""
    system, outputs = skfuzzy_system
    sim = ctrl.ControlSystemSimulation(system)
    rng = np.random.default_rng(2)
    e1, de1 = _random_points(rng, 120)
    worst = 0.0
    for x, dx in zip(e1, de1):
        sim.input["e1"] = x
        sim.input["de1"] = dx
        sim.compute()
        ref = [[outputs[name].terms[label].membership_value[sim] for label in LABELS_OUT]
               for name in ("k1", "k2")]
        a1, a2 = tuner.activations(x, dx)
        worst = max(worst, np.abs(a1 - ref[0]).max(), np.abs(a2 - ref[1]).max())
    assert worst <= 1e-12


# ---------------------------------------------------------------- the lookup map

def test_map_matches_exact_inference(tuner, gain_map):
    """Bilinear interpolation error bound from the grid spacing and the surfaces' slopes.

    At a point inside a cell the interpolant is a convex combination of the four corner values
    with weights (1-fx)(1-fy), ..., so for a surface with slopes bounded by Le (along e1) and Ld
    (along de1) the error is at most Le*he*2fx(1-fx) + Ld*hd*2fy(1-fy) <= (Le*he + Ld*hd)/2.
    The slopes are measured by finite differences on a grid 4x finer than the map's.
    """
    n_e, n_d = gain_map.shape
    he, hd = 2 * E / (n_e - 1), 2 * D / (n_d - 1)
    fine = tuner.surfaces(4 * (n_e - 1) + 1, 4 * (n_d - 1) + 1)
    bounds = []
    for k in (fine.k1, fine.k2):
        slope_e = np.max(np.abs(np.diff(k, axis=1))) / (he / 4)
        slope_d = np.max(np.abs(np.diff(k, axis=0))) / (hd / 4)
        bounds.append(1.05 * (slope_e * he + slope_d * hd) / 2)

    rng = np.random.default_rng(81)
    e1 = rng.uniform(-1.3, 1.3, 3000) * E
    de1 = rng.uniform(-1.3, 1.3, 3000) * D
    k1, k2 = tuner.infer_array(e1, de1)
    got = np.array([gain_map.lookup(float(x), float(dx)) for x, dx in zip(e1, de1)])
    err1, err2 = np.abs(got[:, 0] - k1).max(), np.abs(got[:, 1] - k2).max()
    assert err1 <= bounds[0] and err2 <= bounds[1], (err1, err2, bounds)
    assert max(err1, err2) <= MAP_ATOL          # the documented accuracy (measured about 0.01)
    # on the fine grid, which holds every map node, the nodes are exact
    nodes = np.array([[gain_map.lookup(float(x), float(dx)) for x in fine.e1[::4]] for dx in fine.de1[::4]])
    assert np.allclose(nodes[..., 0], fine.k1[::4, ::4], rtol=0, atol=1e-12)
    assert np.allclose(nodes[..., 1], fine.k2[::4, ::4], rtol=0, atol=1e-12)


def test_map_clamps_outside_the_grid(tuner, gain_map):
    for x, dx in [(10 * E, 0.0), (-10 * E, 0.3 * D), (0.2 * E, 50 * D), (-3 * E, -3 * D),
                  (math.inf, -math.inf), (-math.inf, 0.1 * D)]:
        inside = (max(-E, min(E, x)), max(-D, min(D, dx)))
        assert gain_map.lookup(x, dx) == pytest.approx(gain_map.lookup(*inside), abs=1e-12)
        assert gain_map.lookup(x, dx) == pytest.approx(tuner.infer(x, dx), abs=1e-9)  # corner/edge nodes


def test_map_rejects_nan(gain_map):
    with pytest.raises(ValueError):
        gain_map.lookup(math.nan, 0.0)
    with pytest.raises(ValueError):
        gain_map.lookup(0.0, math.nan)


def test_map_lookup_returns_plain_floats(gain_map):
    """The hot path stays in Python floats (timing is a benchmark's job, not a test's)."""
    k1, k2 = gain_map.lookup(0.3 * E, -0.7 * D)
    assert type(k1) is float and type(k2) is float


# ---------------------------------------------------------------- hand checks

def test_origin_gives_the_ps_centroids(tuner, gain_map):
    # e1 = de1 = 0: only ZO is active (membership 1), so only rules (ZO, ZO) -> PS of Table 2 and
    # (.., ZO) -> PS of Table 3 fire at 1 and every other cell at 0. The aggregated set is the PS
    # triangle itself, symmetric about its peak on samples symmetric about it (the PS peak is
    # 250 steps of 0.01 from the universe's start), so Eq. 37 returns the peak: 45 and 65.
    assert tuner.infer(0.0, 0.0) == pytest.approx((45.0, 65.0), abs=1e-9)
    assert gain_map.lookup(0.0, 0.0) == pytest.approx((45.0, 65.0), abs=1e-9)


def test_half_way_points_by_hand(tuner):
    # de1 = D/4 and e1 = 0: ZO(de1) = PS(de1) = 0.5 and e1 is fully ZO, so k1's PS and PM sets are
    # both clipped at 0.5. Their union is symmetric about (45 + 47.5)/2 = 46.25 (PM is PS shifted
    # by 2.5), hence k1 = 46.25; k2 sees e1 = 0 only: PS, 65.
    assert tuner.infer(0.0, D / 4) == pytest.approx((46.25, 65.0), abs=1e-9)
    # e1 = 3E/4 and de1 = 0: PS(e1) = PB(e1) = 0.5: k2's PM and PB clipped at 0.5 -> 68.75.
    # k1: only the ZO row fires, at max_j min(1, mu_e1_j) = 0.5, clipping PS symmetrically -> 45.
    assert tuner.infer(3 * E / 4, 0.0) == pytest.approx((45.0, 68.75), abs=1e-9)


def test_large_inputs_give_the_pb_values(tuner):
    # |de1| >= D: de1 is fully NB or PB, whose rows of Table 2 are all PB; the PB triangle (clipped
    # at any level) is symmetric about 50 on the samples, so k1 = 50 whatever e1 is.
    for x in (0.0, E / 4, -0.6 * E, 3 * E, -math.inf):
        for dx in (D, -D, 5 * D, -1e6, math.inf):
            assert tuner.infer(x, dx)[0] == pytest.approx(50.0, abs=1e-9)
            assert tuner.infer(dx * E / D, x * D / E)[1] == pytest.approx(70.0, abs=1e-9)
    # and k1 approaches it as |de1| grows to D
    k1 = tuner.infer_array(0.0, np.array([0.9, 0.95, 0.99]) * D)[0]
    assert np.all(np.diff(k1) > 0) and 49.0 < k1[0] < k1[-1] < 50.0


def test_k1_independent_of_e1_and_k2_of_de1_where_the_tables_say(tuner):
    """Table 2 is constant along e1 and Table 3 along de1. With min-AND over the full tables the
    strength of every rule is capped by M = max_j mu_j of the other input, so the independence is
    exact where M = 1 (at the set peaks and beyond the universe) and only approximate between
    peaks (M down to 0.5 half-way), where k1 moves by up to about 0.14. This test pins both."""
    rng = np.random.default_rng(4)
    dx = rng.uniform(-1.3, 1.3, 400) * D
    x = rng.uniform(-1.3, 1.3, 400) * E
    k1_ref = tuner.infer_array(0.0, dx)[0]
    k2_ref = tuner.infer_array(x, 0.0)[1]
    for m in (-1.0, -0.5, 0.5, 1.0, 1.7, -40.0):            # peaks of the sets and beyond
        assert np.allclose(tuner.infer_array(m * E, dx)[0], k1_ref, rtol=0, atol=1e-12)
        assert np.allclose(tuner.infer_array(x, m * D)[1], k2_ref, rtol=0, atol=1e-12)
    grid_e = np.linspace(-1.2, 1.2, 97) * E
    grid_d = np.linspace(-1.2, 1.2, 481) * D
    s1 = tuner.infer_array(grid_e[None, :], grid_d[:, None])[0]
    spread_k1 = np.max(s1.max(axis=1) - s1.min(axis=1))     # variation of k1 along e1
    s2 = tuner.infer_array(grid_d[:, None] * E / D, grid_e[None, :] * D / E)[1]
    spread_k2 = np.max(s2.max(axis=1) - s2.min(axis=1))     # variation of k2 along de1
    assert 0.10 < spread_k1 < 0.15 and 0.10 < spread_k2 < 0.15, (spread_k1, spread_k2)


def test_symmetric_in_sign(tuner):
    rng = np.random.default_rng(5)
    x, dx = _random_points(rng, 2000)
    ref = np.array(tuner.infer_array(x, dx))
    for sx, sd in ((-1, 1), (1, -1), (-1, -1)):
        assert np.allclose(np.array(tuner.infer_array(sx * x, sd * dx)), ref, rtol=0, atol=1e-12)


def test_monotone_in_own_input(tuner):
    """k1 does not decrease as |de1| grows (any fixed e1); k2 likewise in |e1|."""
    up = np.linspace(0.0, 1.5, 3001)
    for m in (0.0, 0.13, 0.25, 0.5, 0.77, 1.0, 2.0):
        for sign in (1, -1):
            k1 = tuner.infer_array(m * E, sign * up * D)[0]
            k2 = tuner.infer_array(sign * up * E, m * D)[1]
            assert np.all(np.diff(k1) >= -1e-12) and np.all(np.diff(k2) >= -1e-12)
            assert k1[-1] - k1[0] > 4.9 and k2[-1] - k2[0] > 4.9   # the full PS -> PB swing


def test_outputs_within_remark4_ranges(tuner):
    rng = np.random.default_rng(6)
    x, dx = _random_points(rng, 5000)
    k1, k2 = tuner.infer_array(x, dx)
    assert np.all((k1 >= 45.0 - 1e-9) & (k1 <= 50.0 + 1e-9))
    assert np.all((k2 >= 65.0 - 1e-9) & (k2 <= 70.0 + 1e-9))
    assert k1.min() >= MIN_GAIN and k2.min() >= MIN_GAIN
    u1, u2 = tuner.k1_universe, tuner.k2_universe
    assert (u1[0], u1[-1], u1.size) == pytest.approx((42.5, 52.5, 1001))
    assert (u2[0], u2[-1], u2.size) == pytest.approx((62.5, 72.5, 1001))


def test_input_sets_partition_unity_with_shoulders():
    x = np.linspace(-3.0, 3.0, 6001) * E
    mu = input_memberships(x, E)
    assert np.allclose(mu.sum(axis=-1), 1.0, rtol=0, atol=1e-12)
    assert np.all((mu > 0).sum(axis=-1) <= 2)
    assert np.all(mu[x <= -E, 0] == 1.0) and np.all(mu[x >= E, 4] == 1.0)
    peaks = input_memberships(np.array([-1.0, -0.5, 0.0, 0.5, 1.0]) * E, E)
    assert np.array_equal(peaks, np.eye(5))


def test_surfaces_orientation(tuner):
    s = tuner.surfaces(n_e1=7, n_de1=5, span=1.2)
    assert s.k1.shape == s.k2.shape == (5, 7)
    assert s.e1[-1] == pytest.approx(1.2 * E) and s.de1[0] == pytest.approx(-1.2 * D)
    for i in range(5):
        for j in range(7):
            assert (s.k1[i, j], s.k2[i, j]) == pytest.approx(tuner.infer(s.e1[j], s.de1[i]), abs=1e-12)


def test_tables_are_calibratable_cell_by_cell():
    # Changing one cell of Table 2 changes the output only where that rule fires.
    table = [list(row) for row in TABLE2_K1]
    table[2][2] = "PB"                       # (de1 ZO, e1 ZO) -> PB instead of PS
    changed = FuzzyTuner(FuzzyTunerConfig(k1_table=table))
    base = FuzzyTuner(CFG)
    assert changed.infer(0.0, 0.0)[0] == pytest.approx(50.0, abs=1e-9)
    assert changed.infer(E, 0.0) == pytest.approx(base.infer(E, 0.0), abs=1e-12)   # e1 not ZO
    assert changed.infer(0.0, D) == pytest.approx(base.infer(0.0, D), abs=1e-12)   # de1 not ZO


def test_infer_rejects_nan(tuner):
    with pytest.raises(ValueError):
        tuner.infer(math.nan, 0.0)
    with pytest.raises(ValueError):
        tuner.infer_array(np.array([0.0, 1.0]), np.array([0.0, math.nan]))


# ---------------------------------------------------------------- configuration

@pytest.mark.parametrize("overrides", [
    {"e1_range_deg": 0.0},
    {"e1_range_deg": -2.0},
    {"e1_range_deg": math.nan},
    {"de1_range_deg_s": math.inf},
    {"de1_range_deg_s": True},
    {"de1_range_deg_s": "100"},
    {"k1_peaks": (45.0, 47.5)},
    {"k1_peaks": (45.0, 45.0, 50.0)},
    {"k1_peaks": (50.0, 47.5, 45.0)},
    {"k2_peaks": (65.0, math.nan, 70.0)},
    {"k1_peaks": (10.0, 15.0, 19.0)},           # below Remark 4's k1 >= 20
    {"k2_peaks": (19.0, 67.5, 70.0)},
    {"k1_peaks": "abc"},
    {"k1_table": TABLE2_K1[:4]},
    {"k1_table": [["PB"] * 4] * 5},
    {"k2_table": [["PB", "PM", "ZO", "PM", "PB"]] * 5},   # ZO is an input label, not an output
    {"k2_table": 5},
    {"output_samples": 2},
    {"output_samples": 11.0},
    {"output_samples": 5},                      # too coarse: step 2.5 is not below half-width 2.5
    {"map_points_e1": 1},
    {"map_points_de1": True},
])
def test_config_validation(overrides):
    with pytest.raises(ValueError):
        FuzzyTunerConfig(**overrides)


def test_config_overrides_from_calibration_file():
    # what a TOML [fuzzy] table gives: lists instead of tuples
    cfg = CFG.with_overrides({"k1_peaks": [46, 48, 50], "k1_table": [list(r) for r in TABLE2_K1],
                              "e1_range_deg": 3})
    assert cfg.k1_peaks == (46.0, 48.0, 50.0)
    assert cfg.k1_table == TABLE2_K1
    assert cfg.e1_range == pytest.approx(math.radians(3.0))
    assert FuzzyTuner(cfg).infer(0.0, 0.0)[0] == pytest.approx(46.0, abs=1e-9)
    with pytest.raises(ValueError, match="unknown"):
        CFG.with_overrides({"k3_peaks": (1, 2, 3)})


def test_gain_map_validation():
    with pytest.raises(ValueError):
        GainMap(E, D, np.ones((3, 3)), np.ones((3, 4)))
    with pytest.raises(ValueError):
        GainMap(E, D, np.ones((1, 3)), np.ones((1, 3)))
    with pytest.raises(ValueError):
        GainMap(0.0, D, np.ones((3, 3)), np.ones((3, 3)))
    with pytest.raises(ValueError):
        GainMap(E, D, np.full((3, 3), np.nan), np.ones((3, 3)))
