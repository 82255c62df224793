"""The ECU's control step compiled in one loop (numba), for sweeps of thousands of runs.

Each computation is the node's own function or kernel, compiled here or called from here, so a
compiled run equals the node code's. What this module writes itself is the order of the healthy
step's decisions and DTC counters in place of a DtcMemory; the checks are the safety monitor's
own (ecu.diagnostics.safety: band_faults, tracks_disagree, tps_correlation, off_target, compiled):

* :func:`tps_angle` is :meth:`ecu.sensing.TpsDecoder.angle` (its function, compiled);
  :func:`target_series` runs :class:`ecu.sensing.PedalTarget` (pedal samples every 2 ms to the
  1 kHz target with the led cubic B-spline or the linear hold: its functions
  :func:`ecu.sensing.pedal_sample` and :func:`ecu.sensing.target_at`, compiled; r, r', r'')
  over a whole run: the target depends on the pedal
  frames only, never on the loop, so one series serves every controller;
* :func:`ctl_reset` / :func:`ctl_step` are ``Controller.reset`` / ``Controller.step`` of the six
  laws (ecu/control): PID, the fuzzy PID with feedforward, bc, stbc, kf-stbc and sbcklf,
  on a controller's :class:`StepData` and its state record: the kernels the node's
  controllers call (ecu/control/kernels.py: the PID steps, the backstepping law of Eq. 24
  with its boundary layers, the fuzzy gain map's lookup, the raw measurement's velocity, the
  supply limit; ecu/estimation: the standard KF and the KLF);
* :func:`ecu_step` is ``EcuCore._control_step`` with the part of its safety monitor
  (ecu/diagnostics/safety.py) that healthy sensors can reach, on the node's own functions where
  the two take the same decision (ecu.sensing.tps_measurement, ecu.control.base.motor_duty,
  ecu.diagnostics.dtc.debounce, ecu.diagnostics.monitoring.monitor_step; the node keeps its
  DTCs in a DtcMemory, this step in counters): per-sample track selection by the TPS fault
  bands (a sample beyond them on both tracks is a step without measurement: limp-home, motor
  off, for that step), the controller reset on the first measurement, P2101 (tracking error
  above ``tracking_error_deg`` for its debounce count: limp-home for the rest of the run),
  the level 2 function monitor (ecu/diagnostics/monitoring.py's :func:`~ecu.diagnostics.monitoring.monitor_step`
  itself, compiled here: tracking, wrong direction and oscillation latch limp-home as in the
  node) and its estimator reaction (EcuCore._estimator_implausible: on P1630 the running
  controller re-initialised on the measurement by :func:`ctl_reset`, the kernels
  ``Controller.reset`` calls; at the ``estimator_degrade_count``-th time the
  ``fallback_controller`` takes over, fresh and reset on the measurement, and the ECU is
  Degraded, the target limited to ``degraded_max_deg``); then the controller step, duty =
  100 u / supply within the duty limit, and the frame quantisation of the answer
  (DutyCycle_pct 0.01 %, EstimatedAngle 0.01 deg, TargetAngle 0.01 deg, as cantools encodes and
  decodes them). Branches it does not implement (a TPS range, frozen-track or correlation DTC qualifying, a
  pedal fault, a frozen pedal track among them, a supply below ``supply_min_control_V``) are flagged, and the caller reruns
  such a run on the scalar path (bench.fastpath.UnsupportedRun). The level 3 program-flow
  monitor (ecu/diagnostics/flow.py) supervises the node's computer and has no part here; neither do the
  ECU's software fault injections (ecu/diagnostics/inject.py).

The controllers' constants are built from the calibration by the builders the node's
controllers use (:func:`compile_controller`: ``Controller.kernel_data``, ecu.estimation.kalman.kf_data,
ecu.estimation.klf.klf_data), and every control step is the node's own kernels (:func:`ctl_step`), so the
compiled laws use the calibration exactly as the ECU does and compute the same IEEE operations
in the same order, for every controller.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

import dbc
from dbc.transfer import app_positions
from ecu.calibration import Calibration, section
from ecu.control.kernels import (CONTROL_STATE, GainMapData, backstepping_step, control_reset, fuzzy_pid_step,
                                 pid_step, raw_backstepping_step)
from ecu.control.base import motor_duty
from ecu.control.registry import CONTROLLERS
from ecu.control.backstepping import input_model, kf_config, klf_config, nominal_model
from ecu.estimation import fields, record
from ecu.estimation.kf_kernels import KFData, kf_reset, kf_step
from ecu.estimation.klf_kernels import KLFData, klf_reset, klf_step, klf_step_input
from ecu.estimation.kalman import KFConfig, kf_data
from ecu.estimation.klf import KLFConfig, klf_data
from ecu.model import NominalModel
from ecu.diagnostics import dtc
from ecu.diagnostics import monitoring as mon
from ecu.diagnostics.safety import SafetyConfig, band_faults, frozen, off_target, tps_correlation, tracks_disagree
from ecu.sensing import (PedalTarget, TpsDecoder, mean_track_angle, pedal_sample, target_at, tps_measurement,
                         track_angles)

__all__ = ["KINDS", "StepData", "CompiledController", "compile_controller", "ECU_CONSTANTS", "SAFETY_STATE",
           "ecu_constants", "tps_angle", "target_series", "target_frame", "estimate_frame", "ctl_reset", "ctl_step",
           "ecu_step", "handover", "new_state", "new_safety_state"]

KINDS = ("pid", "fuzzy-pid-ff", "bc", "stbc", "kf-stbc", "sbcklf")
PID, FPID, BC, STBC, KFSTBC, SBCKLF = range(6)
#: controller name -> kind (the variant sbcklf-ma is the sbcklf kind with its own sections)
KIND_OF = {**{name: i for i, name in enumerate(KINDS)}, "sbcklf-ma": SBCKLF}

#: The signals the compiled loop carries as the frames do (:func:`quantise`), a row each of
#: ECU_CONSTANTS' ``frame``: (message, signal): the ECU's answer, and the plant's true angle.
FRAME_SIGNALS = ((dbc.STATUS, "TargetAngle_deg"), (dbc.STATUS, "EstimatedAngle_deg"),
                 (dbc.MOTOR_CMD, "DutyCycle_pct"), (dbc.TRUTH, "TrueAngle_deg"))
_TARGET, _ESTIMATE, _DUTY, TRUE_ANGLE = range(4)

f8, i8 = np.float64, np.int64
#: The ECU's constants (:func:`ecu_constants`): sensing, target, actuator, and the safety
#: monitor's healthy-sensor part.
ECU_CONSTANTS = np.dtype([
    # ecu.sensing.TpsDecoder: the tracks' angle at the closed stop, their voltage ends, rad per V
    ("closed", f8), ("low_V", f8), ("high_V", f8), ("rad_per_V", f8),
    # ecu.sensing.PedalTarget: the pedal's full-travel angle, the target's range (rad), control
    # steps per pedal sample and its period, the derivatives on (1), the B-spline (1) or the
    # linear hold (0), the B-spline's lead (s)
    ("pedal_full", f8), ("target_min", f8), ("target_max", f8), ("steps_per_sample", f8), ("period_s", f8),
    ("derivatives", i8), ("bspline", i8), ("lead_s", f8),
    # the duty limit (%); the frame signals as the DBC defines them (:data:`FRAME_SIGNALS`, a
    # row each: minimum, maximum, scale, offset)
    ("duty_pct", f8), ("frame", f8, (len(FRAME_SIGNALS), 4)),
    # calibration [safety] (SafetyConfig): the TPS fault bands (V), the tracks' correlation
    # limit and the tracking error (rad), the supply floor (V), the pedal's fault bands (V) and
    # correlation limit (pedal fraction), the DTCs' debounce counts (confirm, heal), the
    # Degraded target limit (rad); the weight of P2135's mean (1 / its confirm count)
    ("tps_low_V", f8), ("tps_high_V", f8), ("tps_correlation", f8), ("corr_weight", f8),
    ("tracking_error", f8), ("supply_min_V", f8), ("app1_low_V", f8), ("app1_high_V", f8),
    ("app2_low_V", f8), ("app2_high_V", f8), ("app_correlation", f8),
    ("confirm_p0122", i8), ("confirm_p0123", i8), ("confirm_p0222", i8), ("confirm_p0223", i8),
    ("confirm_p2135", i8), ("confirm_p2101", i8), ("heal_p0122", i8), ("heal_p0123", i8),
    ("heal_p0222", i8), ("heal_p0223", i8), ("heal_p2135", i8), ("heal_p2101", i8),
    ("confirm_p0121", i8), ("confirm_p0221", i8), ("heal_p0121", i8), ("heal_p0221", i8),
    ("confirm_p2121", i8), ("confirm_p2126", i8),
    ("degraded_max", f8),
    # calibration [monitoring]: P1631 at this many P1630 events in the operation cycle
    ("degrade_count", i8),
])
#: The safety monitor's state in :func:`ecu_step` (:func:`new_safety_state`).
SAFETY_STATE = np.dtype([
    # a measurement seen (1) and the last one (rad)
    ("have_z", i8), ("z", f8),
    # the DTCs' debounce counters (ecu.diagnostics.dtc.debounce)
    ("p0122", i8), ("p0123", i8), ("p0222", i8), ("p0223", i8), ("p2135", i8), ("p2101", i8),
    # P0121/P0221 (frozen track): their counters and the voltages of the last frame (NaN: none)
    ("p0121", i8), ("p0221", i8), ("last_v1", f8), ("last_v2", f8),
    # P2135: the exponential mean of TPS1 - TPS2 (rad; ecu.diagnostics.safety.tps_correlation)
    ("corr_mean", f8),
    # limp-home latched (1); the FLAG_* branches met; the steps without the motor driven
    ("limp", i8), ("unsupported", i8), ("limp_steps", i8),
    # steps so far; P1630: estimator re-initialisations in the run and the step (1-based) of
    # the first; P1631: the step at which the fallback controller took over (Degraded from the
    # next one); 0: none
    ("steps", i8), ("est_n", i8), ("est_first", i8), ("fallback", i8),
    # ecu.diagnostics.monitoring's state (its slots)
    ("mon", f8, (mon.N_S,)),
])
#: Flags: the scalar ECU would take a branch of its safety monitor that the compiled path does
#: not implement (a TPS range, frozen-track or correlation DTC qualifying, a pedal fault, a
#: supply too low to drive); a run with a flag must be rerun on the scalar path (bench.fastpath does).
FLAG_TPS_RANGE, FLAG_TPS_CORRELATION, FLAG_PEDAL, FLAG_SUPPLY, FLAG_TPS_FROZEN = 1, 2, 4, 8, 16
#: Level 2 events that latch limp-home (P2119, P1632, P1633); P1630 re-initialises (ecu_step).
_MON_LIMP = mon.EV_TRACKING | mon.EV_WRONG_DIRECTION | mon.EV_OSCILLATION

#: math.degrees(x) is x * (180 / pi) in CPython; the same constant here
RAD_TO_DEG = 180.0 / math.pi


class StepData(NamedTuple):
    """What :func:`ctl_step` takes for one controller: its kind, its kernels' constants (the
    node's: ``Controller.kernel_data``), the level 2 monitor's constants and the filters' data
    (those of one run: :meth:`CompiledController.fresh`)."""

    kind: int
    c: np.ndarray          # ecu.control.kernels.CONTROL
    law: np.ndarray        # ecu.control.kernels.LAW (a placeholder for the PIDs)
    gmap: GainMapData      # the fuzzy gain map (a placeholder without one)
    mc: np.ndarray         # ecu.diagnostics.monitoring constants of this controller (N_C,)
    kf: KFData             # the standard KF's kernel data (kf-stbc; a placeholder otherwise)
    klf: KLFData           # the KLF's kernel data (sbcklf, sbcklf-ma; a placeholder otherwise)


class CompiledController(NamedTuple):
    """Everything :func:`ecu_step` needs for one controller and calibration: the controller's
    step data and that of the ``[monitoring] fallback_controller`` (P1631: the node's
    ``make(fallback)``; it carries the primary's monitor constants, as the node's monitor keeps
    them)."""

    name: str
    data: StepData
    fallback: StepData

    @property
    def kind(self) -> int:
        return self.data.kind

    def fresh(self) -> StepData:
        """The step data with fresh filter state (one run's own)."""
        return _fresh(self.data)

    def fresh_fallback(self) -> StepData:
        """The fallback's step data with fresh filter state (one run's own)."""
        return _fresh(self.fallback)


def _fresh(d: StepData) -> StepData:
    return d._replace(kf=d.kf.fresh(), klf=d.klf.fresh())


def compile_controller(name: str, cal: Calibration, dt: float) -> CompiledController:
    """The kernels' data of controller ``name``, built from ``cal`` by the node's builders
    (``Controller.kernel_data``, the filters' kf_data and klf_data; ValueError for an unknown
    name or an invalid calibration)."""
    mc = np.ascontiguousarray(mon.MonitorBounds.derive(cal, name).constants(), dtype=float)
    fallback = mon.MonitorConfig.from_calibration(cal.get("monitoring", {})).fallback_controller
    return CompiledController(name, _step_data(name, cal, dt, mc), _step_data(fallback, cal, dt, mc))


def _step_data(name: str, cal: Calibration, dt: float, mc: np.ndarray) -> StepData:
    if name not in KIND_OF:
        raise ValueError(f"unknown controller {name!r} (choose from {', '.join(KIND_OF)})")
    cls = CONTROLLERS[name]
    kind = KIND_OF[name]
    k = cls.kernel_data(cal, dt)
    kf = kf_data(kf_config(cal, dt), nominal_model(cal)) if kind == KFSTBC else _PLACEHOLDER_KF
    klf = _PLACEHOLDER_KLF
    if kind == SBCKLF:
        aided = bool(k.c["model_input"][0])
        klf = klf_data(klf_config(cal, dt, cls.klf_section), input_model(k.law) if aided else None)
    return StepData(kind, k.c, k.law, k.gmap, mc, kf, klf)


#: The kernel data a controller without that filter carries (the same types, never stepped).
_PLACEHOLDER_KF = kf_data(KFConfig(), NominalModel())
_PLACEHOLDER_KLF = klf_data(KLFConfig(N=2, cell_width_deg=45.0))


def ecu_constants(cal: Calibration, dt: float) -> np.ndarray:
    """The :data:`ECU_CONSTANTS` record of the calibration, read off the ECU's own objects."""
    sensing = section(cal, "sensing")
    tps = TpsDecoder(sensing)
    target = PedalTarget(sensing, dt, dbc.cycle_ticks(dbc.PEDAL, dt) * dt)
    ec = record(ECU_CONSTANTS)
    e = fields(ec)
    e.closed, e.low_V, e.high_V, e.rad_per_V = tps._closed, tps._low, tps._high, tps._rad_per_V
    e.pedal_full, e.target_min, e.target_max = target._full, target._min, target._max
    e.steps_per_sample, e.period_s, e.lead_s = target._n, target._T, target.lead_s
    e.derivatives, e.bspline = int(target._derivs), int(target.mode == "bspline")
    e.duty_pct = 100.0 * float(section(cal, "actuator")["duty_limit"])
    db = dbc.load()
    for row, (message, signal) in enumerate(FRAME_SIGNALS):
        sig = db.get_message_by_name(message).get_signal_by_name(signal)
        e.frame[row] = (sig.minimum, sig.maximum, sig.scale, sig.offset)
    _safety_constants(cal, e)
    return ec


def _safety_constants(cal: Calibration, e) -> None:
    """The [safety] limits and debounce counts the healthy-sensor path needs (SafetyConfig's)."""
    cfg = SafetyConfig.from_calibration(cal.get("safety", {}))
    dtcs = {c.code: c for c in cfg.dtc_configs()}
    e.tps_low_V, e.tps_high_V = cfg.tps_fault_low_V, cfg.tps_fault_high_V
    e.tps_correlation = math.radians(cfg.tps_correlation_deg)
    e.corr_weight = 1.0 / dtcs["P2135"].confirm_count          # SafetyMonitor.configure's
    e.tracking_error = math.radians(cfg.tracking_error_deg)
    e.supply_min_V = cfg.supply_min_control_V
    e.app1_low_V, e.app1_high_V = cfg.app1_fault_low_V, cfg.app1_fault_high_V
    e.app2_low_V, e.app2_high_V = cfg.app2_fault_low_V, cfg.app2_fault_high_V
    e.app_correlation = cfg.app_correlation
    e.degraded_max = math.radians(cfg.degraded_max_deg)        # SafetyMonitor's Degraded limit
    # MonitorBounds.degrade_count: P1631 at this many P1630 events in the operation cycle
    e.degrade_count = int(mon.MonitorConfig.from_calibration(cal.get("monitoring", {})).estimator_degrade_count)
    for code in ("P0122", "P0123", "P0222", "P0223", "P2135", "P2101", "P0121", "P0221"):
        setattr(e, f"confirm_{code.lower()}", dtcs[code].confirm_count)
        setattr(e, f"heal_{code.lower()}", dtcs[code].heal_count)
    e.confirm_p2121, e.confirm_p2126 = dtcs["P2121"].confirm_count, dtcs["P2126"].confirm_count


def new_state() -> np.ndarray:
    """A controller's state for :func:`ctl_step` (ecu.control.kernels.CONTROL_STATE)."""
    return record(CONTROL_STATE)


def new_safety_state() -> np.ndarray:
    """The safety monitor's state for :func:`ecu_step` at the start of a run (SAFETY_STATE)."""
    ss = record(SAFETY_STATE)
    ss[0]["last_v1"] = ss[0]["last_v2"] = math.nan          # SafetyMonitor: no frame yet
    return ss


def pedal_flags(ec: np.ndarray, app1: np.ndarray, app2: np.ndarray) -> int:
    """FLAG_PEDAL if any pedal sample would trip a pedal check of the safety monitor (range
    P2122-P2128, correlation P2138), or a track repeats its code for the frozen-track debounce
    (P2121/P2126 qualifying: ``confirm`` frames in a row each equal to the one before, the check
    and its consecutive count as the monitor's; the first sample has none before it): the
    compiled target assumes APP1 is used throughout. A band or correlation fault flags at its
    first sample, without its debounce (the run is rerun on the scalar path either way)."""
    e = fields(ec)
    low1, high1 = band_faults(app1, e.app1_low_V, e.app1_high_V)
    low2, high2 = band_faults(app2, e.app2_low_V, e.app2_high_V)
    bad = low1 | high1 | low2 | high2 | tracks_disagree(*app_positions(app1, app2), e.app_correlation)
    if bool(bad.any()):
        return FLAG_PEDAL
    # every sample in range here, so every one is checked (SafetyMonitor.pedal_frame)
    if _longest_run(frozen(app1[1:], app1[:-1])) >= e.confirm_p2121 \
            or _longest_run(frozen(app2[1:], app2[:-1])) >= e.confirm_p2126:
        return FLAG_PEDAL
    return 0


def _longest_run(mask: np.ndarray) -> int:
    """The longest run of consecutive True in a boolean array (0: none)."""
    if not mask.any():
        return 0
    edges = np.diff(np.concatenate(([0], mask.astype(np.int8), [0])))
    return int((np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1)).max())


# ============================================================================================
_mean_track_angle = njit(cache=False)(mean_track_angle)
_track_angles = njit(cache=False)(track_angles)


@njit(cache=False)
def tps_angle(ec, v1, v2):
    """TpsDecoder.angle (ecu.sensing.mean_track_angle): the mean of the two track angles (rad)."""
    e = ec[0]
    return _mean_track_angle(e.closed, e.low_V, e.high_V, e.rad_per_V, v1, v2)


_pedal_sample = njit(cache=False)(pedal_sample)
_tps_measurement = njit(cache=False)(tps_measurement)
_motor_duty = njit(cache=False)(motor_duty)
_target_at = njit(cache=False)(target_at)
_monitor_step = njit(cache=False)(mon.monitor_step)
_app_positions = njit(cache=False)(app_positions)
_band_faults = njit(cache=False)(band_faults)
_tps_correlation = njit(cache=False)(tps_correlation)
_frozen = njit(cache=False)(frozen)
_off_target = njit(cache=False)(off_target)


@njit(cache=False)
def target_series(ec, app1, n_ticks, pedal_every, r, dr, ddr):
    """PedalTarget over a run (its own functions, ecu.sensing.pedal_sample and target_at):
    pedal sample m (APP1 volts ``app1[m]``) arrives before the control step of tick
    m * pedal_every; fills r, r', r'' (rad, rad/s, rad/s^2) per tick."""
    e = ec[0]
    p = np.zeros(4)
    since = 0
    linear = e.bspline == 0
    derivatives = e.derivatives != 0
    target = e.target_min
    for k in range(n_ticks):
        if k % pedal_every == 0:
            position, _ = _app_positions(app1[k // pedal_every], 0.0)   # APP1's (APP2 unused)
            angle = min(e.target_max, max(e.target_min, position * e.pedal_full))
            if k == 0:
                p[:] = angle
                target = angle
            else:
                _pedal_sample(p, angle, target, linear)
            since = 0
        since += 1
        target, dr[k], ddr[k] = _target_at(p, since, e.steps_per_sample, e.period_s, e.lead_s, linear, derivatives)
        r[k] = target


@njit(cache=False)
def ctl_reset(d, s, angle):
    """Controller.reset(angle) of each law (the kernels' ``control_reset``) and its filter's
    reset; ``d`` the :class:`StepData`, ``s`` the controller's state."""
    control_reset(d.c, s, angle)
    if d.kind == KFSTBC:
        kf = d.kf
        kf_reset(kf.c, kf.x, kf.P, angle, 0.0)
    elif d.kind == SBCKLF:
        klf = d.klf
        klf_reset(klf.c, klf.s, klf.centres, klf.x, klf.P, klf.x_prior, klf.G, klf.work, angle, 0.0)


@njit(cache=False, inline='always')
def ctl_step(d, s, z, r, dr, ddr, supply_V):
    """Controller.step of each law: the node's kernels (ecu/control/kernels.py: the law, the
    gains, the supply limit; ecu/estimation: the filters) at gain scale 1. Returns u (V)."""
    kind = d.kind
    g = d.gmap
    if kind == PID:
        u, _ = pid_step(d.c, s, 1.0, z, r, supply_V)
    elif kind == FPID:
        u, _, _ = fuzzy_pid_step(d.c, g.c, g.k1, g.k2, s, 1.0, z, r, dr, supply_V)
    elif kind == BC or kind == STBC:          # the states from the raw measurement
        c = d.c[0]
        u, _, _, _ = raw_backstepping_step(d.c, d.law, g.c, g.k1, g.k2, s, 1.0, c.k1, c.k2, z, r, dr, ddr,
                                           supply_V)
    else:
        dist = 0.0
        if kind == KFSTBC:                    # predicted with the voltage applied last
            kf = d.kf
            x1, x2 = kf_step(kf.c, kf.s, kf.F, kf.B, kf.B_beta, kf.Q, kf.x, kf.P, kf.K, z, s[0].u)
        elif d.c[0].model_input != 0:         # the model-aided KLF (sbcklf-ma), its disturbance estimate
            klf = d.klf
            x1, x2, dist = klf_step_input(klf.c, klf.s, klf.centres, klf.x, klf.P, klf.x_prior, klf.G,
                                          klf.work, klf.model, z, s[0].u)
        else:
            klf = d.klf
            x1, x2 = klf_step(klf.c, klf.s, klf.centres, klf.x, klf.P, klf.x_prior, klf.G, klf.work,
                              z, 0.0)
        u, _, _ = backstepping_step(d.c, d.law, g.c, g.k1, g.k2, s, 1.0, 0.0, 0.0, x1, x2, dist, r, dr, ddr,
                                    supply_V)
    return u


@njit(cache=False)
def quantise(ec, row, value):
    """A value of signal ``row`` (FRAME_SIGNALS) as its frame carries it: within
    the signal's DBC range, then through cantools' linear conversion, raw = round((v - offset)
    / scale), and back, v' = raw scale + offset (the codec's Layout computes the same)."""
    f = ec[0].frame
    scale, offset = f[row, 2], f[row, 3]
    return np.rint((min(f[row, 1], max(f[row, 0], value)) - offset) / scale) * scale + offset


@njit(cache=False)
def target_frame(ec, r):
    """The target r (rad) as ETC_ECU_STATUS carries it: TargetAngle_deg, decoded."""
    return quantise(ec, _TARGET, r * RAD_TO_DEG)


#: A DTC's test result (ecu.diagnostics.dtc.debounce, compiled): the DTC qualifies when its
#: counter reaches the confirm count, and its reaction here latches for the run.
_debounce = njit(cache=False)(dtc.debounce)


@njit(cache=False, inline='always')
def ecu_step(ec, ss, d, st, v1, v2, r, dr, ddr, supply_V):
    """EcuCore._control_step for one TPS frame (TPS1, TPS2 volts as decoded), with the safety
    monitor's healthy-sensor part: per-sample track selection by the fault bands (both tracks:
    their mean; one: its angle; none: no measurement, limp-home for the step), the controller
    reset on the first measurement, P2101 (tracking error, latching limp-home), the supply
    floor, and the level 2 monitor with its reactions (EcuCore._estimator_implausible on P1630:
    the running controller re-initialised on the measurement by ``ctl_reset``, the kernels of
    ``Controller.reset``; at the ``estimator_degrade_count``-th time the state's ``fallback`` is set:
    the caller hands over to the fallback controller, reset on the measurement
    (:func:`handover`), and from the next step on the ECU is Degraded, the target limited to
    ``degraded_max_deg``). ``d``, ``st`` the running controller's step data and state. Returns
    (MotorEnable, DutyCycle_pct and EstimatedAngle_deg as decoded, the target r used);
    branches it does not implement set the state's ``unsupported`` (FLAG_* bits)."""
    e = ec[0]
    m = ss[0]
    m.steps += 1
    # SafetyMonitor.tps_frame: range checks (P0122/3, P0222/3), frozen tracks (P0121, P0221),
    # correlation (P2135)
    low1, high1 = _band_faults(v1, e.tps_low_V, e.tps_high_V)
    low2, high2 = _band_faults(v2, e.tps_low_V, e.tps_high_V)
    m.p0122 = _debounce(m.p0122, low1, e.confirm_p0122, e.heal_p0122)
    m.p0123 = _debounce(m.p0123, high1, e.confirm_p0123, e.heal_p0123)
    m.p0222 = _debounce(m.p0222, low2, e.confirm_p0222, e.heal_p0222)
    m.p0223 = _debounce(m.p0223, high2, e.confirm_p0223, e.heal_p0223)
    if (m.p0122 >= e.confirm_p0122 or m.p0123 >= e.confirm_p0123 or m.p0222 >= e.confirm_p0222
            or m.p0223 >= e.confirm_p0223):
        m.unsupported |= FLAG_TPS_RANGE
    a1, a2 = _track_angles(e.closed, e.low_V, e.high_V, e.rad_per_V, v1, v2)   # TpsDecoder.angles
    in1 = not (low1 or high1)
    in2 = not (low2 or high2)
    if in1:                                   # a frozen track (P0121/P0221), in range only
        m.p0121 = _debounce(m.p0121, _frozen(v1, m.last_v1), e.confirm_p0121, e.heal_p0121)
    if in2:
        m.p0221 = _debounce(m.p0221, _frozen(v2, m.last_v2), e.confirm_p0221, e.heal_p0221)
    m.last_v1 = v1
    m.last_v2 = v2
    if m.p0121 >= e.confirm_p0121 or m.p0221 >= e.confirm_p0221:
        m.unsupported |= FLAG_TPS_FROZEN
    if in1 and in2:
        m.corr_mean, disagree = _tps_correlation(m.corr_mean, a1, a2, e.corr_weight, e.tps_correlation)
        m.p2135 = _debounce(m.p2135, disagree, e.confirm_p2135, e.heal_p2135)
        if m.p2135 >= e.confirm_p2135:
            m.unsupported |= FLAG_TPS_CORRELATION
    else:
        m.corr_mean = 0.0                     # (SafetyMonitor.tps_frame: not judged)
    z, tracks = _tps_measurement(in1, in2, a1, a2, tps_angle(ec, v1, v2))
    have = tracks != 0
    if supply_V < e.supply_min_V:
        m.unsupported |= FLAG_SUPPLY
    run = have and m.limp == 0                                  # SafetyMonitor.step
    if m.fallback != 0 and run and r > e.degraded_max:
        r, dr, ddr = e.degraded_max, 0.0, 0.0   # Degraded: SafetyMonitor's Decision.target_max
    if have:
        if m.have_z == 0:
            ctl_reset(d, st, z)
            m.have_z = 1
        m.z = z
    duty = 0.0
    if run:
        run, duty = _motor_duty(ctl_step(d, st, m.z, r, dr, ddr, supply_V), supply_V, e.duty_pct)
    if run and have:                          # SafetyMonitor.after_step: P2101
        m.p2101 = _debounce(m.p2101, _off_target(z, r, e.tracking_error), e.confirm_p2101, e.heal_p2101)
        if m.p2101 >= e.confirm_p2101:
            m.limp = 1
    if run:                                   # EcuCore: the level 2 function monitor
        ev = _monitor_step(d.mc, m.mon, m.z, r, st[0].estimate, duty * 0.01 * supply_V, supply_V, True)
        if ev & _MON_LIMP:
            m.limp = 1
        if ev & mon.EV_ESTIMATOR:             # P1630: EcuCore._estimator_implausible
            m.est_n += 1
            if m.est_first == 0:
                m.est_first = m.steps
            if m.est_n >= e.degrade_count and m.fallback == 0:
                m.fallback = m.steps          # P1631: the caller's handover()
            ctl_reset(d, st, m.z)
    else:
        m.mon[mon.S_ON] = 0.0
        m.limp_steps += 1
    if run:
        est = st[0].estimate
    else:
        est = m.z if m.have_z != 0 else 0.0
    return run, quantise(ec, _DUTY, duty), estimate_frame(ec, est), r


@njit(cache=False)
def estimate_frame(ec, est):
    """The estimate (rad) as ETC_ECU_STATUS carries it: EstimatedAngle_deg (0 for a value that
    is not finite), decoded."""
    if not math.isfinite(est):
        est = 0.0
    return quantise(ec, _ESTIMATE, est * RAD_TO_DEG)


@njit(cache=False)
def handover(ec, ss, fb, sfb):
    """P1631 (EcuCore._estimator_implausible): the fallback controller ``fb`` (its fresh state
    ``sfb``: the node's ``make(fallback)``) reset on the measurement; returns the estimate the
    step reports, as decoded (the new controller's)."""
    ctl_reset(fb, sfb, ss[0].z)
    return estimate_frame(ec, sfb[0].estimate)
