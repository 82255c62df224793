"""Compiled twin of the ECU's per-step maths, for sweeps of thousands of runs (numba).

Statement for statement the scalar code, so a compiled run equals the node code's:

* :func:`tps_angle` is :meth:`ecu.sensing.TpsDecoder.angle`; :func:`target_series` runs
  :class:`ecu.sensing.PedalTarget` (pedal samples every 2 ms to the 1 kHz target with the led
  cubic B-spline, :func:`ecu.sensing.bspline_target` compiled, or the linear hold; r, r', r'') over a whole run: the target depends on the pedal
  frames only, never on the loop, so one series serves every controller;
* :func:`ctl_reset` / :func:`ctl_step` are ``Controller.reset`` / ``Controller.step`` of the six
  laws (ecu/controllers): PID, the fuzzy PID with feedforward, bc, stbc, kf-stbc and sbcklf.
  The backstepping law of Eq. 24 with its boundary layers, the fuzzy gain map's bilinear
  lookup and sat() are the kernels the node's controllers call (ecu/control/kernels.py,
  ecu/numerics.py), as the standard KF and the KLF are the estimator kernels of
  ecu/estimation; then the supply saturation of the base class;
* :func:`ecu_step` is ``EcuCore._control_step`` with the part of its safety monitor
  (ecu/safety.py) that healthy sensors can reach: per-sample track selection by the TPS fault
  bands (a sample beyond them on both tracks is a step without measurement: limp-home, motor
  off, for that step), the controller reset on the first measurement, P2101 (tracking error
  above ``tracking_error_deg`` for its debounce count: limp-home for the rest of the run),
  the level 2 function monitor (ecu/monitoring.py's :func:`~ecu.monitoring.monitor_step`
  itself, compiled here: tracking, wrong direction and oscillation latch limp-home as in the
  node); then the controller step, duty = 100 u / supply within the duty limit, and the frame
  quantisation of the answer (DutyCycle_pct 0.01 %, EstimatedAngle 0.01 deg, as cantools
  encodes and decodes them). Branches it does not implement (a TPS range or correlation DTC
  qualifying, a pedal fault, a supply below ``supply_min_control_V``, an implausible estimate:
  the node re-initialises its estimator and may change controller) are flagged, and the
  caller reruns such a run on the scalar path (bench.fastpath.UnsupportedRun). The level 3
  program-flow monitor (ecu/flow.py) supervises the node's computer and has no part here.

The constants and the kernels' records are built from the calibration by the builders the
node's controllers use (:func:`compile_controller`: ecu.controllers.backstepping.law_constants,
the fuzzy tuners' gain maps, ecu.kalman.kf_data, ecu.klf.klf_data), so the compiled laws use
the calibration exactly as the ECU does. Arithmetic is identical (IEEE, no fast-math, same
operation order) for every controller: the backstepping family and the estimators run the
node's own kernels, and the PIDs are written out statement for statement.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

import dbc
from dbc.transfer import APP1_HIGH_V, APP1_LOW_V, APP2_HIGH_V, APP2_LOW_V
from ecu.calibration import Calibration, section
from ecu.control.kernels import GAIN_MAP, GainMapData, gain_lookup, law_voltage, tuned_voltage
from ecu.estimation import record
from ecu.controllers import CONTROLLERS
from ecu.controllers.backstepping import (fuzzy_config, input_model, kf_config, klf_config, law_constants,
                                          law_record, nominal_model)
from ecu.controllers.base import lowpass_coefficient, reference_derivative_count
from ecu.controllers.fuzzy_pid import schedule_config
from ecu.estimation.kf_kernels import KFData, kf_reset, kf_step
from ecu.estimation.klf_kernels import KLFData, klf_reset, klf_step, klf_step_input
from ecu.kalman import KFConfig, kf_data
from ecu.klf import KLFConfig, klf_data
from ecu.model import NominalModel
from ecu import monitoring as mon
from ecu.fuzzy import FuzzyTuner
from ecu.numerics import sat
from ecu.sensing import PedalTarget, TpsDecoder, bspline_target

__all__ = ["KINDS", "CompiledController", "compile_controller", "ecu_constants", "tps_angle",
           "target_series", "ctl_reset", "ctl_step", "ecu_step", "new_state"]

KINDS = ("pid", "fuzzy-pid-ff", "bc", "stbc", "kf-stbc", "sbcklf")
PID, FPID, BC, STBC, KFSTBC, SBCKLF = range(6)
#: controller name -> kind (the variant sbcklf-ma is the sbcklf kind with its own sections)
KIND_OF = {**{name: i for i, name in enumerate(KINDS)}, "sbcklf-ma": SBCKLF}

# --- controller constants (p) --------------------------------------------------------------
P_DUTY_LIMIT, P_DT, P_KP, P_KI, P_KD, P_A = range(6)                 # common, PID, filters
(F_VPN, F_KSP, F_TLH, F_FS, F_TH0, F_DB, F_FB, F_FG) = range(6, 14)  # fuzzy PID feedforward
L_K1, L_K2 = 14, 15                                                   # bc: the fixed gains
L_AIDED = 16                                                          # sbcklf: model-aided KLF
P_REFDERIV = 17                                                       # Controller.reference_derivatives
P_MON = 18                                 # ecu.monitoring constants (mc) of this controller, N_C slots
N_P = P_MON + mon.N_C
# --- state (st) ------------------------------------------------------------------------------
(ST_U, ST_EST, ST_VEL, ST_K1, ST_K2, ST_INT, ST_ZPREV, ST_DZ, ST_FRESH) = range(9)
N_ST = 9
# --- ECU constants (ec) ----------------------------------------------------------------------
(E_CLOSED, E_LOW, E_HIGH, E_RPV, E_FULL, E_MIN, E_MAX, E_N, E_T, E_DERIVS, E_BSPLINE,
 E_DUTY_PCT, E_ANGLE_LO, E_ANGLE_HI,
 # the safety monitor's healthy-sensor part (ecu/safety.py, calibration [safety])
 E_SAFETY, E_TPS_LO_V, E_TPS_HI_V, E_CORR, E_TRACK_ERR, E_SUPPLY_MIN, E_APP1_LO_V, E_APP1_HI_V,
 E_APP2_LO_V, E_APP2_HI_V, E_APP_CORR, E_C_P0122, E_C_P0123, E_C_P0222, E_C_P0223, E_C_P2135,
 E_C_P2101, E_LEAD) = range(32)
N_E = 32
# --- safety monitor state (ss) and the branches the compiled path does not take (flags) --------
(SS_HAVE_Z, SS_Z, SS_P0122, SS_P0123, SS_P0222, SS_P0223, SS_P2135, SS_P2101, SS_LIMP,
 SS_FLAGS, SS_LIMP_STEPS) = range(11)
SS_MON = 11                                # ecu.monitoring state (ms), N_S slots
N_SS = SS_MON + mon.N_S
#: Flags: the scalar ECU would take a branch of its safety monitor that the compiled path does
#: not implement (a TPS range or correlation DTC qualifying, a pedal fault, a supply too low to
#: drive); a run with a flag must be rerun on the scalar path (bench.fastpath does).
FLAG_TPS_RANGE, FLAG_TPS_CORRELATION, FLAG_PEDAL, FLAG_SUPPLY, FLAG_MONITOR = 1, 2, 4, 8, 16
#: Level 2 events that latch limp-home (P2119, P1632, P1633); P1630 is FLAG_MONITOR.
_MON_LIMP = mon.EV_TRACKING | mon.EV_WRONG_DIRECTION | mon.EV_OSCILLATION

_APP1_SPAN_V = APP1_HIGH_V - APP1_LOW_V
#: math.degrees(x) is x * (180 / pi) in CPython; the same constant here
RAD_TO_DEG = 180.0 / math.pi


class CompiledController(NamedTuple):
    """Everything :func:`ctl_step` needs for one controller and calibration."""

    name: str
    kind: int
    p: np.ndarray          # constants (N_P,): PID, feedforward, the fixed gains, the monitor's
    law: np.ndarray        # the backstepping law's record (ecu.control.kernels.LAW; a zero one for the PIDs)
    gmap: GainMapData      # the fuzzy gain map (stbc and on, fuzzy-pid-ff; a placeholder otherwise)
    kf: KFData             # the standard KF's kernel data (kf-stbc; a placeholder otherwise)
    klf: KLFData           # the KLF's kernel data (sbcklf, sbcklf-ma; a placeholder otherwise)


def compile_controller(name: str, cal: Calibration, dt: float) -> CompiledController:
    """The constants and kernel data of controller ``name``, built from ``cal`` by the same
    builders the node's controllers use (ValueError for an unknown name)."""
    if name not in KIND_OF:
        raise ValueError(f"unknown controller {name!r} (choose from {', '.join(KIND_OF)})")
    CONTROLLERS[name](cal, dt)                # the node's checks of the calibration, as make() does
    kind = KIND_OF[name]
    sec = section(cal, name)
    p = np.zeros(N_P)
    p[P_DUTY_LIMIT], p[P_DT] = float(section(cal, "actuator")["duty_limit"]), float(dt)
    p[P_REFDERIV] = float(reference_derivative_count(sec["reference_feedforward"]))
    law, gmap = _PLACEHOLDER_LAW, _PLACEHOLDER_MAP
    kf = kf_data(kf_config(cal, dt), nominal_model(cal)) if kind == KFSTBC else _PLACEHOLDER_KF
    klf = _PLACEHOLDER_KLF
    if kind in (PID, FPID):
        p[P_KP], p[P_KI], p[P_KD] = float(sec["kp"]), float(sec["ki"]), float(sec["kd"])
        p[P_A] = lowpass_coefficient(float(sec["derivative_filter_hz"]), dt)
    if kind == FPID:
        m = nominal_model(cal)
        p[F_VPN], p[F_KSP], p[F_TLH], p[F_FS], p[F_TH0] = m.Ra / (m.n * m.kt), m.ksp, m.TLH, m.Fs, m.theta0
        p[F_DB] = math.radians(float(sec["detent_band_deg"]))
        p[F_FB], p[F_FG] = float(sec["friction_band_rad_s"]), float(sec["friction_sign_gain"])
        gmap = FuzzyTuner(schedule_config(sec)).gain_map().data
    if kind >= BC:
        law = law_constants(cal, name)
        p[P_A] = lowpass_coefficient(float(sec["velocity_filter_hz"]), dt) if kind <= STBC else 0.0
    if kind == BC:
        p[L_K1], p[L_K2] = float(sec["k1"]), float(sec["k2"])
    if kind >= STBC:
        gmap = FuzzyTuner(fuzzy_config(sec)).gain_map().data
    p[P_MON:] = mon.MonitorBounds.derive(cal, name).constants()
    if kind == SBCKLF:
        klf_section = CONTROLLERS[name].klf_section
        aided = bool(section(cal, klf_section)["model_input"])
        p[L_AIDED] = float(aided)
        klf = klf_data(klf_config(cal, dt, klf_section),
                       input_model(law) if aided else None)
    return CompiledController(name, kind, p, law, gmap, kf, klf)


#: The kernel data a controller without that filter carries (the same types, never stepped).
_PLACEHOLDER_KF = kf_data(KFConfig(), NominalModel())
_PLACEHOLDER_KLF = klf_data(KLFConfig(N=2, cell_width_deg=45.0))
_PLACEHOLDER_LAW = law_record(NominalModel())
_PLACEHOLDER_MAP = GainMapData(record(GAIN_MAP), np.zeros(4), np.zeros(4))


def ecu_constants(cal: Calibration, dt: float) -> np.ndarray:
    """Sensing, target and actuator constants of the calibration, read off the ECU's objects."""
    sensing = section(cal, "sensing")
    tps = TpsDecoder(sensing)
    target = PedalTarget(sensing, dt, dbc.cycle_ticks(dbc.PEDAL, dt) * dt)
    ec = np.zeros(N_E)
    ec[E_CLOSED], ec[E_LOW], ec[E_HIGH], ec[E_RPV] = tps._closed, tps._low, tps._high, tps._rad_per_V
    ec[E_FULL], ec[E_MIN], ec[E_MAX] = target._full, target._min, target._max
    ec[E_N], ec[E_T] = target._n, target._T
    ec[E_DERIVS], ec[E_BSPLINE] = float(target._derivs), float(target.mode == "bspline")
    ec[E_LEAD] = target.lead_s
    ec[E_DUTY_PCT] = 100.0 * float(section(cal, "actuator")["duty_limit"])
    ec[E_ANGLE_LO], ec[E_ANGLE_HI] = -20.0, 143.83          # ETC_ECU_STATUS angle range (DBC)
    _safety_constants(cal, ec)
    return ec


def _safety_constants(cal: Calibration, ec: np.ndarray) -> None:
    """The [safety] limits and debounce counts the healthy-sensor path needs (SafetyConfig's)."""
    try:
        from ecu.safety import SafetyConfig
    except ImportError:                       # an ECU without a safety monitor
        ec[E_SAFETY] = 0.0
        return
    cfg = SafetyConfig.from_calibration(cal.get("safety", {}))
    confirm = {c.code: c.confirm_count for c in cfg.dtc_configs()}
    ec[E_SAFETY] = 1.0
    ec[E_TPS_LO_V], ec[E_TPS_HI_V] = cfg.tps_fault_low_V, cfg.tps_fault_high_V
    ec[E_CORR] = math.radians(cfg.tps_correlation_deg)
    ec[E_TRACK_ERR] = math.radians(cfg.tracking_error_deg)
    ec[E_SUPPLY_MIN] = cfg.supply_min_control_V
    ec[E_APP1_LO_V], ec[E_APP1_HI_V] = cfg.app1_fault_low_V, cfg.app1_fault_high_V
    ec[E_APP2_LO_V], ec[E_APP2_HI_V] = cfg.app2_fault_low_V, cfg.app2_fault_high_V
    ec[E_APP_CORR] = cfg.app_correlation
    for idx, code in ((E_C_P0122, "P0122"), (E_C_P0123, "P0123"), (E_C_P0222, "P0222"),
                      (E_C_P0223, "P0223"), (E_C_P2135, "P2135"), (E_C_P2101, "P2101")):
        ec[idx] = confirm[code]


def new_state() -> np.ndarray:
    return np.zeros(N_ST)


def pedal_flags(ec: np.ndarray, app1: np.ndarray, app2: np.ndarray) -> int:
    """FLAG_PEDAL if any pedal sample would trip a pedal check of the safety monitor (range
    P2122-P2128, correlation P2138): the compiled target assumes APP1 is used throughout."""
    if ec[E_SAFETY] == 0.0:
        return 0
    p1 = (app1 - APP1_LOW_V) / _APP1_SPAN_V
    p2 = (app2 - APP2_LOW_V) / (APP2_HIGH_V - APP2_LOW_V)
    bad = ((app1 < ec[E_APP1_LO_V]) | (app1 > ec[E_APP1_HI_V]) | (app2 < ec[E_APP2_LO_V])
           | (app2 > ec[E_APP2_HI_V]) | (np.abs(p1 - p2) > ec[E_APP_CORR]))
    return FLAG_PEDAL if bool(bad.any()) else 0


# ============================================================================================
@njit(cache=False)
def tps_angle(ec, v1, v2):
    """TpsDecoder.angle: the mean of the two track angles (rad)."""
    return ec[E_CLOSED] + ((v1 - ec[E_LOW]) + (ec[E_HIGH] - v2)) * 0.5 * ec[E_RPV]


_bspline_target = njit(cache=False)(bspline_target)
_monitor_step = njit(cache=False)(mon.monitor_step)


@njit(cache=False)
def target_series(ec, app1, n_ticks, pedal_every, r, dr, ddr):
    """PedalTarget over a run: pedal sample m (APP1 volts ``app1[m]``) arrives before the
    control step of tick m * pedal_every; fills r, r', r'' (rad, rad/s, rad/s^2) per tick."""
    p = np.zeros(4)
    since = 0
    n = ec[E_N]
    T = ec[E_T]
    target = ec[E_MIN]
    for k in range(n_ticks):
        if k % pedal_every == 0:
            position = (app1[k // pedal_every] - APP1_LOW_V) / _APP1_SPAN_V   # app_positions()[0]
            angle = min(ec[E_MAX], max(ec[E_MIN], position * ec[E_FULL]))
            if k == 0:
                p[:] = angle
                target = angle
            elif ec[E_BSPLINE] == 0.0:
                p[2], p[3] = target, angle
            else:
                p[0], p[1], p[2], p[3] = p[1], p[2], p[3], angle
            since = 0
        since += 1
        if since > n:
            s, moving = 1.0, False
        else:
            s, moving = since / n, True
        if ec[E_BSPLINE] == 0.0:
            a, b = p[2], p[3]
            target = a + (b - a) * s
            d1, d2 = (b - a) / T, 0.0
        else:
            target, d1, d2 = _bspline_target(p[0], p[1], p[2], p[3], s, T, ec[E_LEAD])
        r[k] = target
        if moving and ec[E_DERIVS] != 0.0:
            dr[k], ddr[k] = d1, d2
        else:
            dr[k], ddr[k] = 0.0, 0.0


@njit(cache=False)
def ctl_reset(kind, p, kf, klf, st, angle):
    """Controller.reset(angle) of each law (and its filter's reset; ``kf``, ``klf`` the filters'
    kernel data, ecu.estimation)."""
    st[ST_EST] = angle
    st[ST_VEL] = 0.0
    st[ST_U] = 0.0
    st[ST_INT] = 0.0
    st[ST_FRESH] = 1.0                        # PID: z_prev is None
    st[ST_DZ] = 0.0
    st[ST_ZPREV] = angle                      # _RawDifferentiator.reset
    if kind == KFSTBC:
        kf_reset(kf.c, kf.x, kf.P, angle, 0.0)
    elif kind == SBCKLF:
        klf_reset(klf.c, klf.s, klf.centres, klf.x, klf.P, klf.x_prior, klf.G, klf.work, angle, 0.0)


@njit(cache=False)
def _pid_derivative(p, st, z):
    if st[ST_FRESH] != 0.0:
        st[ST_ZPREV] = z
        st[ST_FRESH] = 0.0
    st[ST_DZ] += (1.0 - p[P_A]) * ((z - st[ST_ZPREV]) / p[P_DT] - st[ST_DZ])
    st[ST_ZPREV] = z
    return st[ST_DZ]


@njit(cache=False, inline='always')
def ctl_step(kind, p, law, gmap, kf, klf, st, z, r, dr, ddr, supply_V):
    """Controller.step: the law's _step, then |u| <= duty_limit * supply_V. Returns u (V).
    ``law`` the backstepping law's record, ``gmap`` the fuzzy gain map (ecu.control.kernels)."""
    u_max = p[P_DUTY_LIMIT] * supply_V
    if p[P_REFDERIV] < 2.0:
        ddr = 0.0
        if p[P_REFDERIV] < 1.0:
            dr = 0.0
    if kind == PID or kind == FPID:
        dz = _pid_derivative(p, st, z)
        st[ST_EST], st[ST_VEL] = z, dz
        e = r - z
        if kind == PID:
            ki = p[P_KI]
            u = p[P_KP] * e + st[ST_INT] - p[P_KD] * dz
        else:
            kp_pct, kid_pct = gain_lookup(gmap.c, gmap.k1, gmap.k2, e, dr - dz)
            ki = p[P_KI] * kid_pct * 0.01
            x2d = dr + p[F_FG] * e                # FuzzyPidFfController.feedforward
            ff = p[F_VPN] * (p[F_KSP] * (r - p[F_TH0]) + p[F_TLH] * sat(r - p[F_TH0], p[F_DB])
                             + p[F_FS] * sat(x2d, p[F_FB]))
            u = (ff + p[P_KP] * kp_pct * 0.01 * e + st[ST_INT] - p[P_KD] * kid_pct * 0.01 * dz)
        # conditional integration
        if -u_max < u < u_max or (u >= u_max) != (e > 0.0):
            st[ST_INT] += ki * e * p[P_DT]
    else:
        if kind == BC or kind == STBC:        # _RawDifferentiator
            st[ST_DZ] += (1.0 - p[P_A]) * ((z - st[ST_ZPREV]) / p[P_DT] - st[ST_DZ])
            st[ST_ZPREV] = z
            x1, x2 = z, st[ST_DZ]
        elif kind == KFSTBC:                  # predicted with the voltage applied last
            x1, x2 = kf_step(kf.c, kf.s, kf.F, kf.B, kf.B_beta, kf.Q, kf.x, kf.P, kf.K, z, st[ST_U])
        elif p[L_AIDED] != 0.0:               # the model-aided KLF (sbcklf-ma)
            x1, x2 = klf_step_input(klf.c, klf.s, klf.centres, klf.x, klf.P, klf.x_prior, klf.G,
                                    klf.work, klf.model, z, st[ST_U])
        else:
            x1, x2 = klf_step(klf.c, klf.s, klf.centres, klf.x, klf.P, klf.x_prior, klf.G, klf.work,
                              z, 0.0)
        st[ST_EST], st[ST_VEL] = x1, x2
        if kind == BC:                        # fixed gains, Eq. 24
            k1, k2 = p[L_K1], p[L_K2]
            u = law_voltage(law, k1, k2, x1, x2, r, dr, ddr)
        else:                                 # fuzzy gains, then Eq. 24 (gain scale 1)
            u, k1, k2 = tuned_voltage(law, gmap.c, gmap.k1, gmap.k2, 1.0, x1, x2, r, dr, ddr)
        st[ST_K1], st[ST_K2] = k1, k2
    if u > u_max:
        u = u_max
    elif u < -u_max:
        u = -u_max
    st[ST_U] = u
    return u


@njit(cache=False)
def quantise(value, scale, offset):
    """A DBC signal through cantools: raw = round((v - offset) / scale), v' = raw scale + offset."""
    return np.rint((value - offset) / scale) * scale + offset


@njit(cache=False)
def _report(ss, idx, failed, confirm):
    """A DTC's test result (ecu.dtc debounce): the run of consecutive failed checks; True when
    it reaches the confirm count (the DTC qualifies, its reaction latches for the cycle)."""
    if failed:
        ss[idx] = ss[idx] + 1.0 if ss[idx] > 0.0 else 1.0
        return ss[idx] >= confirm
    ss[idx] = 0.0
    return False


@njit(cache=False, inline='always')
def ecu_step(ec, ss, kind, p, law, gmap, kf, klf, st, v1, v2, r, dr, ddr, supply_V):
    """EcuCore._control_step for one TPS frame (TPS1, TPS2 volts as decoded), with the safety
    monitor's healthy-sensor part: per-sample track selection by the fault bands (both tracks:
    their mean; one: its angle; none: no measurement, limp-home for the step), the controller
    reset on the first measurement, P2101 (tracking error, latching limp-home) and the supply
    floor. Returns (MotorEnable, DutyCycle_pct and EstimatedAngle_deg as decoded); branches it
    does not implement set ss[SS_FLAGS]."""
    z = 0.0
    have = True
    if ec[E_SAFETY] != 0.0:
        # SafetyMonitor.tps_frame: range checks (P0122/3, P0222/3), correlation (P2135)
        lo, hi = ec[E_TPS_LO_V], ec[E_TPS_HI_V]
        low1, high1, low2, high2 = v1 < lo, v1 > hi, v2 < lo, v2 > hi
        if (_report(ss, SS_P0122, low1, ec[E_C_P0122]) | _report(ss, SS_P0123, high1, ec[E_C_P0123])
                | _report(ss, SS_P0222, low2, ec[E_C_P0222]) | _report(ss, SS_P0223, high2, ec[E_C_P0223])):
            ss[SS_FLAGS] = float(int(ss[SS_FLAGS]) | FLAG_TPS_RANGE)
        a1 = ec[E_CLOSED] + (v1 - ec[E_LOW]) * ec[E_RPV]        # TpsDecoder.angles
        a2 = ec[E_CLOSED] + (ec[E_HIGH] - v2) * ec[E_RPV]
        in1 = not (low1 or high1)
        in2 = not (low2 or high2)
        if in1 and in2:
            if _report(ss, SS_P2135, abs(a1 - a2) > ec[E_CORR], ec[E_C_P2135]):
                ss[SS_FLAGS] = float(int(ss[SS_FLAGS]) | FLAG_TPS_CORRELATION)
            z = tps_angle(ec, v1, v2)
        elif in1:
            z = a1
        elif in2:
            z = a2
        else:
            have = False
        if supply_V < ec[E_SUPPLY_MIN]:
            ss[SS_FLAGS] = float(int(ss[SS_FLAGS]) | FLAG_SUPPLY)
        run = have and ss[SS_LIMP] == 0.0                       # SafetyMonitor.step
    else:
        z = tps_angle(ec, v1, v2)
        run = supply_V > 1.0
    if have:
        if ss[SS_HAVE_Z] == 0.0:
            ctl_reset(kind, p, kf, klf, st, z)
            ss[SS_HAVE_Z] = 1.0
        ss[SS_Z] = z
    duty = 0.0
    if run:
        u = ctl_step(kind, p, law, gmap, kf, klf, st, ss[SS_Z], r, dr, ddr, supply_V)
        duty = 100.0 * u / supply_V
        if duty != duty:                      # not a number: never drive on it
            run, duty = False, 0.0
        else:
            lim = ec[E_DUTY_PCT]
            duty = max(-lim, min(lim, duty))
    if ec[E_SAFETY] != 0.0:
        if run and have:                      # SafetyMonitor.after_step: P2101
            if _report(ss, SS_P2101, abs(z - r) > ec[E_TRACK_ERR], ec[E_C_P2101]):
                ss[SS_LIMP] = 1.0
        if run:                               # EcuCore: the level 2 function monitor
            ev = _monitor_step(p[P_MON:], ss[SS_MON:], ss[SS_Z], r, st[ST_EST], duty * 0.01 * supply_V,
                               supply_V, True)
            if ev & _MON_LIMP:
                ss[SS_LIMP] = 1.0
            if ev & mon.EV_ESTIMATOR:
                ss[SS_FLAGS] = float(int(ss[SS_FLAGS]) | FLAG_MONITOR)
        else:
            ss[SS_MON + mon.S_ON] = 0.0
        if not run:
            ss[SS_LIMP_STEPS] += 1.0
    if run:
        est = st[ST_EST]
    else:
        est = ss[SS_Z] if ss[SS_HAVE_Z] != 0.0 else 0.0
    if not math.isfinite(est):
        est = 0.0
    est_deg = min(ec[E_ANGLE_HI], max(ec[E_ANGLE_LO], est * RAD_TO_DEG))
    return run, quantise(duty, 0.01, 0.0), quantise(est_deg, 0.01, -20.0)
