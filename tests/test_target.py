"""The ECU's target reconstruction (ecu/sensing.py PedalTarget): checked against scipy's
B-spline, hand-computed lags, and the corner and lag bounds of the honest-benchmark issue."""

import math

import numpy as np
import pytest
from scipy.interpolate import BSpline

import dbc
from ecu.sensing import PedalTarget
from plant import scenarios

DT = 1e-3
PERIOD = dbc.cycle_ticks(dbc.PEDAL, DT) * DT          # 2 ms
LEAD = 0.0015


def target(lead=LEAD, derivs=True):
    return PedalTarget({"pedal_full_deg": 90.0, "target_min_deg": 0.0, "target_max_deg": 90.0,
                        "reference_derivatives": derivs, "pedal_interpolation": "bspline",
                        "target_lead_s": lead}, DT, PERIOD)


def run(samples_deg, lead=LEAD):
    """Feed one pedal sample every PERIOD (before that step), as the plant does; per step
    (r, r', r'') in deg, deg/s, deg/s^2."""
    pt = target(lead)
    every = int(round(PERIOD / DT))
    out = []
    for k in range(len(samples_deg) * every):
        if k % every == 0:
            pt.pedal(samples_deg[k // every] / 90.0)
        out.append(tuple(math.degrees(v) for v in pt.step()))
    return np.array(out)


def test_the_unled_spline_is_scipys_uniform_cubic_bspline():
    rng = np.random.default_rng(3)
    p = 20.0 + 10.0 * rng.random(12)
    out = run(p, lead=0.0)
    every = int(round(PERIOD / DT))
    # scipy: control points P_i on the uniform knots t_j = j T, degree 3; the ECU evaluates the
    # segment between P1 and P2 while P3 is the newest: at step k (sample m = k // every newest,
    # s = (k % every + 1) / every) that is the curve at (m - 2 + s) T + 1.5 T's knot shift
    knots = np.arange(len(p) + 4) * PERIOD
    spl = BSpline(knots, p, 3)
    for k in range(3 * every, len(out)):
        m, s = k // every, (k % every + 1) / every
        x = (m + s) * PERIOD                          # segment m-2..m+1 of the spline's basis
        assert out[k, 0] == pytest.approx(float(spl(x)), abs=1e-9)
        assert out[k, 1] == pytest.approx(float(spl(x, 1)), abs=1e-6)
        assert out[k, 2] == pytest.approx(float(spl(x, 2)), rel=1e-9, abs=1e-3)


def test_on_a_ramp_the_target_lags_by_two_periods_less_a_step_less_the_lead():
    slope = 100.0                                      # deg/s
    p = 10.0 + slope * PERIOD * np.arange(40)
    for lead in (0.0, LEAD):
        out = run(p, lead)
        k = np.arange(10 * 2, 30 * 2)                  # well inside the ramp
        demand = 10.0 + slope * k * DT                 # the pedal at step k
        lag = (demand - out[k, 0]) / slope
        assert lag == pytest.approx(2 * PERIOD - DT - lead, abs=1e-9)
        assert out[k, 1] == pytest.approx(slope, abs=1e-6)
        assert out[k, 2] == pytest.approx(0.0, abs=1e-6)


def test_a_corner_overshoots_by_less_than_0_2_deg_and_the_flat_stays_flat():
    # test 1's steepest ramp, 150 deg/s, into a flat at 70 deg, corner between two samples
    t = np.arange(400) * PERIOD                        # 0.4 s of ramp, 0.4 s of flat
    p = np.minimum(10.0 + 150.0 * (t - 0.0007).clip(0.0), 70.0)
    out = run(p)
    assert out[:, 0].max() - 70.0 < 0.2
    assert out[-100:, 0] == pytest.approx(70.0, abs=1e-9)


def test_r_and_its_derivatives_have_no_jumps_at_sample_arrivals():
    p = 40.0 + 20.0 * np.sin(2 * np.pi * 3.0 * np.arange(300) * PERIOD)
    out = run(p)
    # a smooth 3 Hz sine: r' changes by at most r''max dt plus the lead's B''' term per step
    rmax1 = 20.0 * (2 * np.pi * 3.0) ** 2
    assert np.abs(np.diff(out[20:, 1])).max() < 2 * rmax1 * DT
    assert np.abs(np.diff(out[20:, 0])).max() < 2 * 20.0 * 2 * np.pi * 3.0 * DT


def lag_ms(demand, r):
    """Lag of r behind demand: the peak of the cross-correlation of their rates (numpy by hand),
    refined by a parabola through the three samples around it."""
    d, e = np.diff(demand), np.diff(r)
    lags = np.arange(-20, 41)
    c = np.array([np.dot(d[:len(d) - L], e[L:]) if L >= 0 else np.dot(d[-L:], e[:len(e) + L]) for L in lags])
    i = int(np.argmax(c))
    a, b, cc = c[i - 1], c[i], c[i + 1]
    return (lags[i] + 0.5 * (a - cc) / (a - 2 * b + cc)) * DT * 1e3


@pytest.mark.parametrize("name", ["test1", "test2"])
def test_pedal_to_target_lag_is_at_most_2_ms(name):
    sc = scenarios.get(name)
    every = int(round(PERIOD / DT))
    n = int(round(sc.duration_s / DT))
    samples = [sc.reference_deg(k * DT) for k in range(0, n, every)]
    out = run(samples)
    demand = np.array([sc.reference_deg(k * DT) for k in range(len(out))])
    assert 0.0 < lag_ms(demand, out[:, 0]) <= 2.0
    # the spline without its lead lags by about 2T - dt = 3 ms: the estimator sees the lead
    assert lag_ms(demand, run(samples, lead=0.0)[:, 0]) == pytest.approx(3.0, abs=0.3)


def test_lead_out_of_range_is_refused():
    with pytest.raises(ValueError, match="target_lead_s"):
        target(lead=3 * PERIOD)
