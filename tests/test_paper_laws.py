"""The shipped controllers' steps against the paper's equations, written out here by hand.

tests/test_backstepping.py checks Eq. 24 with the printed beta (bands 0, sgn(x2), sgn(x1 -
theta0)); tests/test_fuzzy.py checks the Mamdani inference against scikit-fuzzy. What neither
checks is the step the ECU actually runs with the packaged calibration: the fuzzy gains looked
up at (eps1, eps1') = (x1 - theta_r, x2 - theta_r') (Eqs. 15, 37, Tables 2-3), Eq. 24 with the
documented corrections (friction sign of x2d, Eq. 18; detent side of the target; their boundary
layers), Remark 5's "first" protocol (theta_r'' dropped) and the supply limit. Nor were the PID
and the fuzzy PID's feedforward (the static torques of Eq. 7) checked by hand. This module does
both, from Table 1 and the calibration file's values typed or read here (tomllib), the rule
tables typed from the paper, and scikit-fuzzy's membership generators; the ECU's code is only
called, never used as a reference.
"""

from __future__ import annotations

import itertools
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from ecu import calibration
from ecu.control.registry import make

fuzz = pytest.importorskip("skfuzzy")

DT = 1e-3
CAL_FILE = Path(__file__).resolve().parents[1] / "ecu" / "calibration.toml"
with open(CAL_FILE, "rb") as _fh:
    TOML = tomllib.load(_fh)

# Table 1 (ksp in N m/rad, TLH in N m: EQUATIONS.md)
J, Ra, n, kt, kb = 0.0021, 1.15, 20.68, 0.0185, 0.0285
ksp, Fs, TLH, B, TH0 = 0.087, 0.284, 0.396, 0.0088, math.radians(12.0)
ALPHA = (n * n * kb * kt / Ra + B) / J
BU = n * kt / (J * Ra)                      # b of Eq. 9, rad/s^2 per V
SUPPLY = 12.0
U_MAX = TOML["actuator"]["duty_limit"] * SUPPLY

# The paper's Tables 2 and 3, rows eps1' (NB..PB), columns eps1 (NB..PB), typed from the paper.
TABLE2 = [["PB"] * 5, ["PM"] * 5, ["PS"] * 5, ["PM"] * 5, ["PB"] * 5]
TABLE3 = [["PB", "PM", "PS", "PM", "PB"]] * 5
LABELS = ("NB", "NS", "ZO", "PS", "PB")


def sat(x, band):
    return max(-1.0, min(1.0, x / band)) if band > 0 else float((x > 0) - (x < 0))


def memberships(x, R):
    """NB..PB on [-R, R] (shoulders beyond), scikit-fuzzy's generators."""
    h = R / 2.0
    xs = np.array([min(max(x, -R), R)])   # the shoulders hold their edge value beyond R
    return {"NB": fuzz.trapmf(xs, [-R, -R, -R, -h])[0], "NS": fuzz.trimf(xs, [-R, -h, 0.0])[0],
            "ZO": fuzz.trimf(xs, [-h, 0.0, h])[0], "PS": fuzz.trimf(xs, [0.0, h, R])[0],
            "PB": fuzz.trapmf(xs, [h, R, R, R])[0]}


def mamdani(e1, de1, sec, samples=1001):
    """(k1, k2): min-AND, min implication, max aggregation, Eq. 37 on the output samples."""
    E = math.radians(sec["fuzzy_e1_range_deg"])
    D = math.radians(sec["fuzzy_de1_range_deg_s"])
    mu_e, mu_d = memberships(e1, E), memberships(de1, D)
    out = []
    for table, peaks in ((TABLE2, sec["fuzzy_k1_peaks"]), (TABLE3, sec["fuzzy_k2_peaks"])):
        ps, pm, pb = peaks
        x = np.linspace(2 * ps - pm, 2 * pb - pm, samples)
        sets = {"PS": fuzz.trimf(x, [2 * ps - pm, ps, pm]), "PM": fuzz.trimf(x, [ps, pm, pb]),
                "PB": fuzz.trimf(x, [pm, pb, 2 * pb - pm])}
        agg = np.zeros_like(x)
        for i, row in enumerate(LABELS):                 # eps1'
            for j, col in enumerate(LABELS):             # eps1
                w = min(mu_d[row], mu_e[col])
                agg = np.fmax(agg, np.fmin(w, sets[table[i][j]]))
        out.append(float(np.sum(x * agg) / np.sum(agg)))
    return tuple(out)


def eq24(k1, k2, x1, x2, r, dr, ddr, sec, d=0.0):
    """u of Eq. 24 with beta of Eq. 9, its friction sign from x2d (Eq. 18) or x2 and its detent
    side from the target or x1, as the section chooses, through their boundary layers; with
    ``d`` (rad/s^2) added to beta where the section compensates a disturbance estimate."""
    e1 = x1 - r
    v = (-k1 * e1 + dr) if sec["friction_sign"] == "desired" else x2
    side = (r if sec["detent_sign"] == "target" else x1) - TH0
    beta = (ksp * TH0 - Fs * sat(v, sec["friction_band_rad_s"])
            - TLH * sat(side, math.radians(sec["detent_band_deg"]))) / J
    beta += d if sec.get("disturbance_compensation", False) else 0.0
    return (1.0 / BU) * ((ksp / J - 1 - k1 * k2) * x1 + (ALPHA - k1 - k2) * x2 - beta
                         + (1 + k1 * k2) * r + (k1 + k2) * dr + ddr)


def on_node(frac, R, nodes=81):
    """A point of the gain map's grid (81 nodes over [-R, R]), where its bilinear lookup is the
    exact inference: node round(frac * 40) + 40; beyond the universe (|frac| > 1) the point
    itself, which the lookup clamps to the edge nodes (exact there too)."""
    if abs(frac) > 1:
        return frac * R
    i = round(frac * (nodes - 1) / 2) + (nodes - 1) // 2
    return -R + i * 2 * R / (nodes - 1)


# (e1, de1) as fractions of the universes, on map nodes: each pair puts eps1 and eps1' in
# different sets, so exchanging the lookup's two inputs changes k1 and k2; the last, far beyond
# both universes, saturates the supply
POINTS = [(1.0, 0.0), (-0.5, 0.25), (0.25, -1.0), (-0.75, 0.5), (0.0, 0.75), (0.5, -0.25), (8.0, -3.0)]


@pytest.mark.parametrize("name", ["sbcklf", "kf-stbc", "sbcklf-ma"])
def test_filtered_self_tuning_step_is_eq24_with_the_tables_gains(name):
    """The kernel the node runs on the states a filter gave: gains from Tables 2-3 at (x1 -
    theta_r, x2 - theta_r'), then Eq. 24 with the section's corrections, then the supply limit;
    on a trapezium (Remark 5, reference_feedforward "first") theta_r'' is dropped. One target
    far from theta0, one inside the detent's band (the side of the target, not of x1). A
    disturbance estimate is cancelled by sbcklf-ma only: the paper's sbcklf and kf-stbc ignore it."""
    from ecu.control.kernels import backstepping_step

    sec = TOML[name]
    for ff in ("both", "first"):
        ctl = make(name, calibration.load(overrides={f"{name}.reference_feedforward": ff}), DT)
        law, g, t1, t2 = ctl._map
        E = math.radians(sec["fuzzy_e1_range_deg"])
        D = math.radians(sec["fuzzy_de1_range_deg_s"])
        saturated = 0
        for (fe, fd), r in itertools.product(POINTS, (math.radians(35.0), TH0 + math.radians(0.2))):
            e1, de1 = on_node(fe, E), on_node(fd, D)
            dr, ddr = 0.4, 30.0
            x1, x2 = r + e1, dr + de1
            k1, k2 = mamdani(e1, de1, sec)
            want = eq24(k1, k2, x1, x2, r, dr, ddr if ff == "both" else 0.0, sec, d=37.0)
            u, gk1, gk2 = backstepping_step(ctl.c, law, g, t1, t2, ctl.s, 1.0, 0.0, 0.0, x1, x2, 37.0,
                                            r, dr, ddr, SUPPLY)
            assert (gk1, gk2) == pytest.approx((k1, k2), rel=1e-9)
            assert u == pytest.approx(max(-U_MAX, min(U_MAX, want)), rel=1e-9, abs=1e-9)
            saturated += abs(want) > U_MAX
        assert 0 < saturated < 2 * len(POINTS)     # both the law and the supply limit were exercised
    # the published sbcklf's KLF is model-free (section 3.1, difference 1): no input, no observer
    assert (name == "sbcklf-ma") == bool(TOML[name].get("disturbance_compensation", False))
    if name == "sbcklf":
        assert make(name, calibration.load(), DT).model_input is False
        assert TOML["klf"]["model_input"] is False and TOML["klf"].get("disturbance_psd", 0.0) == 0.0


def test_desired_friction_sign_breaks_a_resting_valve_free():
    """Eq. 18's x2d = -k1 eps1 + theta_r' gives the friction term its sign: at rest (x2 = 0)
    below the target the law adds Fs Ra / (n kt) = 0.854 V over the printed sgn(x2) = 0, above
    it subtracts it, and within the boundary layer a proportional share."""
    from ecu.control.backstepping import BacksteppingLaw
    from ecu.model import NominalModel

    band = 0.5
    kw = dict(friction_band_rad_s=band, detent_band_rad=0.0, detent_sign="estimate")
    des = BacksteppingLaw(NominalModel(), friction_sign="desired", **kw)
    est = BacksteppingLaw(NominalModel(), friction_sign="estimate", **kw)
    k1, k2, r = 47.5, 67.5, math.radians(40.0)
    volts = Fs * Ra / (n * kt)
    assert volts == pytest.approx(0.8537, abs=1e-4)
    for e1, share in ((-0.02, 1.0), (0.02, -1.0), (-0.004, 0.38), (0.003, -0.285)):
        x1 = r + e1
        du = des.voltage(k1, k2, x1, 0.0, r, 0.0, 0.0) - est.voltage(k1, k2, x1, 0.0, r, 0.0, 0.0)
        assert du == pytest.approx(share * volts, rel=1e-9)
    # moving with the target: x2d = theta_r' decides, not the error's sign
    du = (des.voltage(k1, k2, r + 0.001, 0.0, r, 2.0, 0.0)
          - est.voltage(k1, k2, r + 0.001, 0.0, r, 2.0, 0.0))
    assert du == pytest.approx(volts, rel=1e-9)


def test_pid_steps_by_hand():
    """u = kp e + ki sum(e) dt - kd dtheta/dt (e = theta_r - theta, the derivative the
    first-order low-passed difference of the measurement, the first sample its own
    predecessor), conditional integration: no integration while saturated with the error
    pushing further out."""
    p = TOML["pid"]
    kp, ki, kd = p["kp"], p["ki"], p["kd"]
    a = math.exp(-2 * math.pi * p["derivative_filter_hz"] * DT)
    ctl = make("pid", calibration.load(), DT)
    ctl.reset(math.radians(30.0))
    r = math.radians(31.0)
    zs = [math.radians(v) for v in (30.0, 30.2, 30.5, 25.0, 25.0)]
    z_prev, dz, integral = zs[0], 0.0, 0.0
    for z in zs:
        dz += (1 - a) * ((z - z_prev) / DT - dz)
        z_prev = z
        e = r - z
        u = kp * e + integral - kd * dz
        if -U_MAX < u < U_MAX or (u >= U_MAX) != (e > 0):
            integral += ki * e * DT
        want = max(-U_MAX, min(U_MAX, u))
        assert ctl.step(z, r, 0.0, 0.0, SUPPLY) == pytest.approx(want, rel=1e-12, abs=1e-12)
    assert want == U_MAX                     # the 25 deg samples saturated it ...
    assert ctl.s["integral"][0] == pytest.approx(integral, rel=1e-12)   # ... and it stopped integrating


@pytest.mark.parametrize("angle_deg", [6.0, 12.0, 40.0, 80.0])
def test_fuzzy_pid_feedforward_is_the_static_balance_of_eq7(angle_deg):
    """With the feedback gains scaled to 0 the fuzzy PID's output is its feedforward alone:
    at theta_r' = 0 and no error, the voltage for which Eq. 7 gives theta'' = 0 at rest,
    n kt u / Ra = ksp (theta - theta0) + TLH sgn(theta - theta0) (through the detent band)."""
    sec = TOML["fuzzy-pid-ff"]
    ctl = make("fuzzy-pid-ff", calibration.load(), DT)
    ctl.gain_scale = 0.0
    th = math.radians(angle_deg)
    ctl.reset(th)
    u = ctl.step(th, th, 0.0, 0.0, SUPPLY)
    hold = Ra / (n * kt) * (ksp * (th - TH0) + TLH * sat(th - TH0, math.radians(sec["detent_band_deg"])))
    assert u == pytest.approx(hold, rel=1e-12, abs=1e-12)
    # Eq. 7 at rest with that voltage: no acceleration (friction and D aside)
    acc = (n * kt * u / Ra - ksp * (th - TH0) - TLH * np.sign(th - TH0)) / J
    assert abs(acc) < 1e-9
    # the friction term takes the side of the desired motion theta_r' + g (theta_r - theta):
    # a valve below its target is pushed up by Fs, one above it down
    for dz_sign in (-1.0, 1.0):
        ctl.reset(th)
        z = th + dz_sign * math.radians(1.0)
        x2d = sec["friction_sign_gain"] * (th - z)
        u = ctl.step(z, th, 0.0, 0.0, SUPPLY)
        want = hold + Ra / (n * kt) * Fs * sat(x2d, sec["friction_band_rad_s"])
        assert u == pytest.approx(want, rel=1e-12)
        assert math.copysign(1.0, u - hold) == -dz_sign


@pytest.mark.parametrize("x1_deg,x2", [(40.0, 3.0), (40.0, -3.0), (8.0, 2.0), (8.0, -2.0)])
def test_kf_prediction_is_eq9_with_beta_from_table1(x1_deg, x2):
    """kf-stbc's Kalman filter predicts with Eq. 9 from Table 1 (typed here), beta as a second
    input held over the period at x(k|k), both discretised with scipy's zero-order hold: the
    signs of its spring offset, friction and limp-home terms on both sides of theta0 and for
    both directions of motion (tests/test_kalman.py takes the model's own beta)."""
    from scipy.signal import cont2discrete

    from ecu.control.backstepping import kf_config, nominal_model
    from ecu.estimation.kalman import StandardKalmanFilter

    cal = calibration.load()
    kf = StandardKalmanFilter(kf_config(cal, DT), nominal_model(cal))
    A = np.array([[0.0, 1.0], [-ksp / J, -ALPHA]])
    Bin = np.array([[0.0, 0.0], [BU, 1.0]])
    Fd, Bd, *_ = cont2discrete((A, Bin, np.eye(2), np.zeros((2, 2))), DT, method="zoh")
    x1 = math.radians(x1_deg)
    beta = (ksp * TH0 - Fs * np.sign(x2) - TLH * np.sign(x1 - TH0)) / J
    u = 2.5
    kf.reset(x1, x2)
    kf.predict(u)
    np.testing.assert_allclose(kf.x, Fd @ [x1, x2] + Bd @ [u, beta], rtol=1e-10, atol=1e-13)
