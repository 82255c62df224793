"""E-Gas level 2: function monitoring of the throttle control, by simpler and independent means.

Level 1 is the function (target, filter, control law). This module watches it once per control
step through what it cannot fake: the **raw** TPS measurement z (the safety monitor's, never the
filter's estimate), the target r, the estimate the law used and the armature voltage applied.
Its per-step maths is one plain function, :func:`monitor_step`, over two float arrays (``mc``
constants, ``ms`` state; plain Python lists work as well): the node calls it as it is, the
compiled sweep path (ecu/fast.py) compiles the same source with numba, so there is one copy.

Checks, their DTCs and reactions (the DTCs are debounced here, so their ecu.diagnostics.dtc debounce is
[1, 1]; reactions latch for the operation cycle, as every plausibility fault, ecu/diagnostics/safety.py):

=======  =====================================================  ===================================
DTC      check                                                  reaction
=======  =====================================================  ===================================
P2119    tracking: abs(z - r) > band (below), up/down counter   LimpHome
P1630    estimator: abs(mean of (estimate - z)) > bound         the estimator is re-initialised on z
                                                                (the KLF re-centres its window)
P1631    P1630 for the ``estimator_degrade_count``-th time in   Degraded: the fallback controller on
         the operation cycle                                    the raw measurement, target <= 30 deg
P1632    controller: the drive pushes the valve away from the   LimpHome
         target (sustained)
P1633    controller: oscillation beyond a band around a         LimpHome
         constant target
=======  =====================================================  ===================================

Tracking band (P2119). A reference valve r_s follows the target as the slowest acceptable
healthy valve would: a first-order lag with the 90 % response time ``response_90_s``
(tau = response_90_s / ln 10), its rate limited to ``slew_fraction`` of the velocity the nominal
model reaches at full duty at the supply voltage now, against the spring at full travel:

    slew = slew_fraction * (b * duty_limit * supply_V - (ksp (travel_max - theta0) + TLH + Fs) / J) / alpha
    l(k)   = l(k-1) + clip((r - l(k-1)) * (1 - exp(-dt / tau)), +-slew dt)
    r_s(k) = r_s(k-1) + (l(k) - r_s(k-1)) * (1 - exp(-alpha dt))
    band   = tolerance + noise_sigmas * noise_rms + abs(r - r_s)

l is the rate-limited lag; the reference valve r_s is l seen through the valve's mechanical time
constant 1 / alpha (10.25 ms for Table 1; the coefficient of the z low-pass below): a valve
cannot take its speed at once, the nominal model at full duty from rest reaching omega_max (1 -
exp(-alpha t)), whose angle is exactly the ramp omega_max t through that low-pass. Without it
the reference valve would take its full speed in the first step and run slew / alpha ahead of
any real valve, most of the static band, so that healthy hot production units fail on a pedal
step (docs/monitoring.md has the sweep). Two first-order lags in series never overshoot a step.

so the band is the static tolerance plus the noise while the target holds, and widens by what a
valve with that response would still owe while the target moves (a step of the pedal, a ramp,
a sine). l and r_s start at the measurement whenever the motor starts (power-up, the end of
limp-home): the valve's first travel is a transient too. The test is debounced by an up/down
counter (+``tracking_up`` per step outside the band, -``tracking_down`` inside, failed at
``tracking_confirm``): a valve outside the band for more than down / (up + down) of the steps
confirms, however often it crosses the target (what P2101's consecutive count cannot do).

Estimator plausibility (P1630, P1631). m = exponential mean of (estimate - z) over
``estimator_window_steps`` W (m += (d - m) / W); the noise passes into m with a standard
deviation of noise_rms / sqrt(2 W - 1) (0.13 deg for W = 32 at 1 deg), so the bound
``estimator_sigmas`` x noise_rms (3 deg) is far above it and above the lag a healthy filter has
when the valve accelerates, and far below a filter that has lost the valve. A mean that is not
a number (a diverged filter) fails too. Every controller's estimate is checked: the KLF's, the
KF's, and the raw measurement of the laws without a filter (which can fail only by a software
fault, such as ``ecu --inject estimator-drift``).

Controller plausibility (P1632, P1633), on z_lp, z through a first-order low-pass at the
valve's mechanical corner alpha / (2 pi) (15.5 Hz for Table 1): faster than the valve can
swing it passes what it does, and it takes a single noise impulse (an impulsive sensor's
12 deg spike) down to a tenth:

* wrong direction: the error e = r - z_lp is beyond the band's static part and the drive
  u - u_hold(z_lp) (u_hold: the voltage that holds the valve at rest there against spring and
  detent, Eq. 9) points away from it by more than the friction voltage Fs Ra / (n kt) plus
  ``model_spread`` of u_hold, for ``wrong_direction_time_constants`` mechanical time constants
  1 / alpha in a row (a healthy law brakes against the error only while the valve runs into the
  target, for about 1 / alpha);
* oscillation: while the target has stayed within ``steady_band_deg`` for ``response_90_s``,
  z_lp - r swings beyond +-(tolerance + ``oscillation_sigmas`` x the noise left in z_lp)
  alternately ``oscillation_half_cycles`` times, each swing within
  ``oscillation_max_half_period_s`` of the last.

Where the monitor does not run: with the motor off (Init, LimpHome, no measurement) it holds
and restarts from the measurement with the motor.

Test completion. A test reports a pass (its DTC's testNotCompleted bits reset, ISO 14229-1
D.2, so that an operation cycle counts as completed for pendingDTC, aging and the warning lamp,
ecu.diagnostics.dtc) once it has run as long as its failure takes to confirm without failing:

* P2119 once after the motor started: from ``ceil(tracking_confirm / tracking_up)`` steps on
  (20: the fewest steps outside the band that confirm) at the first step with the up/down
  counter at 0;
* P1630 once after the motor started: at ``estimator_window_steps`` steps (the mean's window),
  or the first step after without a violation (a violation's re-initialisation is healed at the
  next step, as before); P1631 with it, while the cycle's violations are fewer than
  ``estimator_degrade_count``;
* P1632 once after the motor started: from the ``wd_confirm``-th step in which the error was
  beyond the static band on, at the first such step with no wrong-direction run counting. The
  direction of the drive is judged only there, so a valve that never leaves the band leaves
  P1632 not completed (test 1's ramps, for instance);
* P1633 once in each stretch of a steady target past its settling time: from
  (``oscillation_half_cycles`` + 1) x ``oscillation_max_half_period_s`` into it on (1.25 s: a
  sustained oscillation within the limits confirms in that time), at the first step with no
  half cycles counting; a target that never holds so long (test 2's sine) leaves P1633 not
  completed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any, Mapping

#: (code, description, warning lamp, [confirm, heal]) of the DTCs this module reports
#: (debounced here, hence [1, 1]); ecu.diagnostics.safety adds them to the ECU's fault memory.
MONITOR_DTCS = (
    ("P2119", "Throttle actuator control throttle body range/performance (tracking band)", True, (1, 1)),
    ("P1630", "Throttle position estimate implausible against the measurement", True, (1, 1)),
    ("P1631", "Throttle position estimate implausible repeatedly: controller on the raw measurement", True, (1, 1)),
    ("P1632", "Throttle controller drives the valve away from the target", True, (1, 1)),
    ("P1633", "Throttle controller oscillation around a constant target", True, (1, 1)),
)

#: Events :func:`monitor_step` returns (bits): the failures,
EV_TRACKING = 1          # P2119 qualified failed
EV_ESTIMATOR = 2         # P1630 violation: re-initialise the estimator on z
EV_WRONG_DIRECTION = 4   # P1632 qualified failed
EV_OSCILLATION = 8       # P1633 qualified failed
EV_FAILED = EV_TRACKING | EV_ESTIMATOR | EV_WRONG_DIRECTION | EV_OSCILLATION
#: and the completions without a failure (module docstring, "Test completion"): the DTC's
#: passed report
EV_TRACKING_PASSED = 16          # P2119
EV_ESTIMATOR_PASSED = 32         # P1630 (and P1631 below its count)
EV_WRONG_DIRECTION_PASSED = 64   # P1632
EV_OSCILLATION_PASSED = 128      # P1633
EV_PASSED = EV_TRACKING_PASSED | EV_ESTIMATOR_PASSED | EV_WRONG_DIRECTION_PASSED | EV_OSCILLATION_PASSED
_EARLY_PASSED = EV_TRACKING_PASSED | EV_ESTIMATOR_PASSED     # the two that count steps from the start

# --- constants (mc) -----------------------------------------------------------------------------
(C_DT, C_STATIC, C_A_TAU, C_SLEW_B, C_SLEW_LOAD, C_UP, C_DOWN, C_CONFIRM, C_EST_A, C_EST_BOUND,
 C_LP_A, C_OSC_BAND, C_OSC_GAP, C_OSC_N, C_STEADY_BAND, C_SETTLE, C_WD_CONFIRM, C_INVB, C_SPRING,
 C_SOFF, C_DETENT, C_DB, C_TH0, C_FRIC_V, C_SPREAD, C_TRACK_MIN, C_EST_MIN, C_OSC_DONE) = range(28)
N_C = 28
# --- state (ms) ---------------------------------------------------------------------------------
(S_ON, S_RS, S_CNT, S_TRACK, S_EMA, S_ZLP, S_ANCHOR, S_STILL, S_SIDE, S_NOSC, S_AGE, S_OSC, S_WD,
 S_WDQ, S_BAND, S_ERR, S_N, S_WDN, S_DONE, S_OSCP, S_RSM) = range(21)
N_S = 21


def monitor_step(mc, ms, z, r, est, u, supply_V, running):
    """One control step of the level 2 monitor (rad, V); returns the EV_* events of this step.

    ``z`` the raw measurement, ``r`` the target, ``est`` the angle the law used, ``u`` the
    armature voltage applied (after saturation), ``running`` whether the motor is driven.
    Plain arithmetic only: runs as Python and compiles with numba (ecu/fast.py)."""
    if not running:
        ms[S_ON] = 0.0
        return 0
    if ms[S_ON] == 0.0:                        # the motor starts: everything from the measurement
        ms[S_ON] = 1.0
        ms[S_RS] = z
        ms[S_RSM] = z
        ms[S_ZLP] = z
        ms[S_ANCHOR] = r
        ms[S_STILL] = 0.0
        ms[S_EMA] = 0.0
        ms[S_SIDE] = 0.0
        ms[S_NOSC] = 0.0
        ms[S_AGE] = 0.0
        ms[S_WD] = 0.0
        ms[S_N] = 0.0
        ms[S_WDN] = 0.0
        ms[S_OSCP] = 0.0
        ms[S_DONE] = 0.0
    ev = 0
    static = mc[C_STATIC]
    # -- tracking: the reference valve, the band, the up/down counter (P2119)
    lim = (mc[C_SLEW_B] * supply_V - mc[C_SLEW_LOAD]) * mc[C_DT]
    if lim < 0.0:
        lim = 0.0
    rs = ms[S_RS]
    move = (r - rs) * mc[C_A_TAU]
    if move > lim:
        move = lim
    elif move < -lim:
        move = -lim
    rs += move
    ms[S_RS] = rs
    rsm = ms[S_RSM]                            # through the valve's mechanical time constant
    rsm += mc[C_LP_A] * (rs - rsm)
    ms[S_RSM] = rsm
    band = static + abs(r - rsm)
    err = z - r
    ms[S_BAND] = band
    ms[S_ERR] = err
    if abs(err) > band:
        c = ms[S_CNT] + mc[C_UP]
        if c >= mc[C_CONFIRM]:
            c = mc[C_CONFIRM]
            if ms[S_TRACK] == 0.0:
                ms[S_TRACK] = 1.0
                ev |= EV_TRACKING
        ms[S_CNT] = c
    elif ms[S_CNT] > 0.0:
        c = ms[S_CNT] - mc[C_DOWN]
        if c <= 0.0:
            c = 0.0
            ms[S_TRACK] = 0.0
        ms[S_CNT] = c
    # -- estimator: mean of (estimate - z) against the noise bound (P1630); NaN fails
    m = ms[S_EMA]
    m += mc[C_EST_A] * ((est - z) - m)
    if not abs(m) <= mc[C_EST_BOUND]:
        ev |= EV_ESTIMATOR
        m = 0.0                                # the caller re-initialises the estimator on z
    ms[S_EMA] = m
    # -- controller: z low-passed; beyond the static band, the drive's direction (P1632)
    zlp = ms[S_ZLP]
    zlp += mc[C_LP_A] * (z - zlp)
    ms[S_ZLP] = zlp
    e = r - zlp
    if e > static or e < -static:
        side = zlp - mc[C_TH0]
        db = mc[C_DB]
        if db > 0.0:
            sd = side / db
            sd = 1.0 if sd > 1.0 else (-1.0 if sd < -1.0 else sd)
        else:
            sd = (1.0 if side > 0.0 else 0.0) - (1.0 if side < 0.0 else 0.0)
        hold = mc[C_INVB] * (mc[C_SPRING] * zlp - mc[C_SOFF] + mc[C_DETENT] * sd)
        drive = u - hold
        margin = mc[C_FRIC_V] + mc[C_SPREAD] * abs(hold)
        if (drive < -margin) if e > 0.0 else (drive > margin):
            ms[S_WD] += 1.0
            if ms[S_WD] >= mc[C_WD_CONFIRM] and ms[S_WDQ] == 0.0:
                ms[S_WDQ] = 1.0
                ev |= EV_WRONG_DIRECTION
        else:
            ms[S_WD] = 0.0
        judged = ms[S_WDN]                     # steps judged; -1: completed since the motor started
        if judged >= 0.0:
            judged += 1.0
            if judged >= mc[C_WD_CONFIRM] and ms[S_WD] == 0.0 and ms[S_WDQ] == 0.0:
                ev |= EV_WRONG_DIRECTION_PASSED    # judged as long as a failure takes, no run counting
                judged = -1.0
            ms[S_WDN] = judged
    else:
        ms[S_WD] = 0.0
    # -- oscillation around a constant target (P1633)
    if abs(r - ms[S_ANCHOR]) > mc[C_STEADY_BAND]:
        ms[S_ANCHOR] = r
        ms[S_STILL] = 0.0
        ms[S_NOSC] = 0.0
        ms[S_SIDE] = 0.0
        ms[S_AGE] = 0.0
        ms[S_OSCP] = 0.0
        still = 0.0
    else:
        still = ms[S_STILL] + 1.0              # steps the target has held
        ms[S_STILL] = still
    if still > mc[C_SETTLE]:
        age = ms[S_AGE] + 1.0
        side = ms[S_SIDE]
        if age > mc[C_OSC_GAP]:
            ms[S_NOSC] = 0.0
            side = 0.0
        h = mc[C_OSC_BAND]
        new = 1.0 if e < -h else (-1.0 if e > h else 0.0)
        if new != 0.0 and new != side:
            if side != 0.0:
                ms[S_NOSC] += 1.0
                if ms[S_NOSC] >= mc[C_OSC_N] and ms[S_OSC] == 0.0:
                    ms[S_OSC] = 1.0
                    ev |= EV_OSCILLATION
            side = new
            age = 0.0
        ms[S_SIDE] = side
        ms[S_AGE] = age
        if still >= mc[C_OSC_DONE] and ms[S_OSCP] == 0.0 and ms[S_NOSC] == 0.0 and ms[S_OSC] == 0.0:
            ev |= EV_OSCILLATION_PASSED        # steady as long as a failure takes, no swing counting
            ms[S_OSCP] = 1.0
    # -- completion of the tracking and the estimator tests, once after the motor started
    done = ms[S_DONE]
    if done < _EARLY_PASSED:
        n = ms[S_N] + 1.0
        ms[S_N] = n
        d = int(done)
        p = 0
        if not d & EV_TRACKING_PASSED and n >= mc[C_TRACK_MIN] and ms[S_CNT] == 0.0:
            p |= EV_TRACKING_PASSED
        if not d & EV_ESTIMATOR_PASSED and n >= mc[C_EST_MIN] and not ev & EV_ESTIMATOR:
            p |= EV_ESTIMATOR_PASSED
        if p:
            ms[S_DONE] = float(d | p)
            ev |= p
    return ev


@dataclass(frozen=True)
class MonitorConfig:
    """The ``[monitoring]`` section (units in the names; see the module docstring)."""

    tracking_tolerance_deg: float = 3.0
    tracking_noise_sigmas: float = 2.0
    response_90_s: float = 0.1
    slew_fraction: float = 0.5
    tracking_up: float = 2.0
    tracking_down: float = 1.0
    tracking_confirm: float = 40.0
    estimator_window_steps: float = 32.0
    estimator_sigmas: float = 3.0
    estimator_degrade_count: float = 2.0
    fallback_controller: str = "bc"
    model_spread: float = 0.2
    wrong_direction_time_constants: float = 3.0
    steady_band_deg: float = 0.25
    oscillation_sigmas: float = 4.0
    oscillation_half_cycles: float = 4.0
    oscillation_max_half_period_s: float = 0.25
    step_budget_fraction: float = 1.0
    flow_confirm: float = 3.0

    @classmethod
    def from_calibration(cls, sec: Mapping[str, Any]) -> "MonitorConfig":
        names = {f.name for f in fields(cls)}
        values: dict[str, Any] = {}
        for key, value in sec.items():
            if key not in names:
                raise ValueError(f"unknown calibration key monitoring.{key}")
            values[key] = str(value) if key == "fallback_controller" else float(value)
        cfg = cls(**values)
        for f in fields(cfg):
            v = getattr(cfg, f.name)
            if f.name != "fallback_controller" and not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"monitoring.{f.name} must be a finite number > 0, got {v!r}")
        if cfg.tracking_up < 1 or cfg.tracking_confirm < cfg.tracking_up or cfg.estimator_window_steps < 1 \
                or cfg.estimator_degrade_count < 1 or cfg.oscillation_half_cycles < 1 or cfg.flow_confirm < 1:
            raise ValueError("monitoring: counts (tracking_up, tracking_confirm >= tracking_up, "
                             "estimator_window_steps, estimator_degrade_count, oscillation_half_cycles, "
                             "flow_confirm) must be at least 1")
        if cfg.slew_fraction > 1.0:
            raise ValueError("monitoring: slew_fraction must be <= 1")
        return cfg


#: The calibration section that states the TPS noise each controller's estimator is built for.
NOISE_SECTIONS = {"sbcklf": "klf", "sbcklf-ma": "klf-ma", "kf-stbc": "kf"}


@dataclass(frozen=True)
class MonitorBounds:
    """The monitor's limits, derived from the calibration (:meth:`derive`); SI units."""

    dt: float
    noise_rms: float              # rad, the configured TPS noise
    static_band: float            # rad, tolerance + noise_sigmas * noise_rms
    tau: float                    # s, the reference valve's time constant
    a_tau: float                  # 1 - exp(-dt / tau)
    slew_per_V: float             # rad/s per volt of supply (slew_fraction b duty_limit / alpha)
    slew_load: float              # rad/s (slew_fraction * load acceleration / alpha)
    up: float
    down: float
    confirm: float
    est_a: float                  # 1 / W
    est_bound: float              # rad
    est_noise: float              # rad, noise_rms / sqrt(2 W - 1): the noise left in the mean
    lp_a: float                   # z low-pass coefficient
    lp_noise: float               # rad, noise_rms sqrt(lp_a / (2 - lp_a))
    osc_band: float               # rad
    osc_gap: float                # steps
    osc_n: float
    steady_band: float            # rad
    settle: float                 # steps
    wd_confirm: float             # steps
    inv_b: float                  # V per rad/s^2 (J Ra / (n kt))
    spring: float                 # 1/s^2 (ksp / J)
    spring_offset: float          # rad/s^2 (ksp theta0 / J)
    detent: float                 # rad/s^2 (TLH / J)
    detent_band: float            # rad
    theta0: float                 # rad
    friction_V: float             # V (Fs Ra / (n kt))
    spread: float
    degrade_count: int
    fallback: str
    track_min: float              # steps: the tracking test completes (ceil(confirm / up))
    est_min: float                # steps: the estimator test completes (the window W)
    osc_done: float               # steps of a steady target: the oscillation test completes (settle + (n + 1) gap)

    @classmethod
    def derive(cls, cal: Mapping[str, Any], controller: str, cfg: MonitorConfig | None = None) -> "MonitorBounds":
        """The bounds for ``controller`` under calibration ``cal`` (the module docstring's formulas)."""
        from ecu.calibration import section
        from ecu.control.backstepping import nominal_model

        cfg = cfg or MonitorConfig.from_calibration(cal.get("monitoring", {}))
        model = nominal_model(cal)
        act = section(cal, "actuator")
        sensing = section(cal, "sensing")
        dt = float(act["control_period_s"])
        duty_limit = float(act["duty_limit"])
        noise = math.radians(float(section(cal, NOISE_SECTIONS.get(controller, "kf"))["noise_rms_deg"]))
        static = math.radians(cfg.tracking_tolerance_deg) + cfg.tracking_noise_sigmas * noise
        tau = cfg.response_90_s / math.log(10.0)
        travel = math.radians(float(sensing["wide_open_deg"])) - model.theta0
        load = (model.ksp * travel + model.TLH + model.Fs) / model.J
        W = cfg.estimator_window_steps
        lp_a = 1.0 - math.exp(-model.alpha * dt)           # corner alpha / (2 pi)
        lp_noise = noise * math.sqrt(lp_a / (2.0 - lp_a))
        gap, settle = round(cfg.oscillation_max_half_period_s / dt), round(cfg.response_90_s / dt)
        # the detent's boundary layer of the controller's own law (bc's for the laws without one)
        own = cal.get(controller, {})
        detent_band = math.radians(float(own.get("detent_band_deg", section(cal, "bc")["detent_band_deg"])))
        return cls(
            dt=dt, noise_rms=noise, static_band=static, tau=tau, a_tau=1.0 - math.exp(-dt / tau),
            slew_per_V=cfg.slew_fraction * model.b * duty_limit / model.alpha,
            slew_load=cfg.slew_fraction * load / model.alpha,
            up=cfg.tracking_up, down=cfg.tracking_down, confirm=cfg.tracking_confirm,
            est_a=1.0 / W, est_bound=cfg.estimator_sigmas * noise, est_noise=noise / math.sqrt(2.0 * W - 1.0),
            lp_a=lp_a, lp_noise=lp_noise,
            osc_band=math.radians(cfg.tracking_tolerance_deg) + cfg.oscillation_sigmas * lp_noise,
            osc_gap=gap, osc_n=cfg.oscillation_half_cycles,
            steady_band=math.radians(cfg.steady_band_deg), settle=settle,
            wd_confirm=math.ceil(cfg.wrong_direction_time_constants / (model.alpha * dt) - 1e-9),
            inv_b=1.0 / model.b, spring=model.spring_rate, spring_offset=model.ksp * model.theta0 / model.J,
            detent=model.TLH / model.J, detent_band=detent_band, theta0=model.theta0,
            friction_V=model.Fs / model.J / model.b, spread=cfg.model_spread,
            degrade_count=int(cfg.estimator_degrade_count), fallback=cfg.fallback_controller,
            track_min=math.ceil(cfg.tracking_confirm / cfg.tracking_up - 1e-9), est_min=math.ceil(W - 1e-9),
            osc_done=settle + (cfg.oscillation_half_cycles + 1) * gap)

    def slew(self, supply_V: float) -> float:
        """The reference valve's rate limit at ``supply_V`` (rad/s, >= 0)."""
        return max(self.slew_per_V * supply_V - self.slew_load, 0.0)

    def constants(self) -> list[float]:
        """The ``mc`` array of :func:`monitor_step`."""
        mc = [0.0] * N_C
        mc[C_DT], mc[C_STATIC], mc[C_A_TAU] = self.dt, self.static_band, self.a_tau
        mc[C_SLEW_B], mc[C_SLEW_LOAD] = self.slew_per_V, self.slew_load
        mc[C_UP], mc[C_DOWN], mc[C_CONFIRM] = self.up, self.down, self.confirm
        mc[C_EST_A], mc[C_EST_BOUND] = self.est_a, self.est_bound
        mc[C_LP_A], mc[C_OSC_BAND], mc[C_OSC_GAP], mc[C_OSC_N] = self.lp_a, self.osc_band, self.osc_gap, self.osc_n
        mc[C_STEADY_BAND], mc[C_SETTLE], mc[C_WD_CONFIRM] = self.steady_band, self.settle, self.wd_confirm
        mc[C_INVB], mc[C_SPRING], mc[C_SOFF] = self.inv_b, self.spring, self.spring_offset
        mc[C_DETENT], mc[C_DB], mc[C_TH0] = self.detent, self.detent_band, self.theta0
        mc[C_FRIC_V], mc[C_SPREAD] = self.friction_V, self.spread
        mc[C_TRACK_MIN], mc[C_EST_MIN], mc[C_OSC_DONE] = self.track_min, self.est_min, self.osc_done
        return mc


class FunctionMonitor:
    """The level 2 monitor of one operation cycle: :func:`monitor_step` on Python lists (the
    node runs it interpreted: in band it costs what numba's call from Python would, and needs no
    compiler in the ECU's start-up; ``etc-bench perf`` prints its cost, ``monitor_us``), the DTC
    reports, and the counts the DID shows. :meth:`step` returns the events; the node reacts
    (re-initialises the estimator, changes to the fallback controller)."""

    def __init__(self, bounds: MonitorBounds, dtcs):
        self.bounds = bounds
        self.dtcs = dtcs
        self.mc = bounds.constants()
        self.ms = [0.0] * N_S
        #: P1630 violations (estimator re-initialisations) in this operation cycle
        self.est_violations = 0
        self.est_failed = False
        self.fallback_active = False

    def step(self, z: float, r: float, est: float, u: float, supply_V: float, running: bool) -> int:
        """:func:`monitor_step` for this control step, with its DTC reports; the events."""
        ev = monitor_step(self.mc, self.ms, z, r, est, u, supply_V, running)
        if ev or self.est_failed:
            self.report(ev)
        return ev

    def report(self, ev: int) -> None:
        """The DTC reports of this step's events ``ev`` (called when there are events, or
        while P1630 is failed: the first step without a violation heals it)."""
        rep = self.dtcs.report
        if self.est_failed and not ev & EV_ESTIMATOR:
            self.est_failed = False
            rep("P1630", False)
        if ev & EV_PASSED:
            if ev & EV_TRACKING_PASSED:
                rep("P2119", False)
            if ev & EV_ESTIMATOR_PASSED:
                rep("P1630", False)
                if self.est_violations < self.bounds.degrade_count:
                    rep("P1631", False)
            if ev & EV_WRONG_DIRECTION_PASSED:
                rep("P1632", False)
            if ev & EV_OSCILLATION_PASSED:
                rep("P1633", False)
        if ev & EV_TRACKING:
            rep("P2119", True)
        if ev & EV_ESTIMATOR:
            self.est_violations += 1
            self.est_failed = True
            rep("P1630", True)
            if self.est_violations >= self.bounds.degrade_count and not self.fallback_active:
                rep("P1631", True)
        if ev & EV_WRONG_DIRECTION:
            rep("P1632", True)
        if ev & EV_OSCILLATION:
            rep("P1633", True)
