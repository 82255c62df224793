"""The fast path of sweeps: bench.inprocess.simulate's lockstep run, compiled (numba).

Per tick k (period dt = 1 ms), exactly what the plant node and the ECU do in lockstep
(plant/node.py, ecu/node/core.py, bench/inprocess.py), with the frames' quantisation and without
the frames:

1. TRUTH: the true angle at t_k, as the frame carries it (0.002 deg, offset -20);
2. PEDAL (every 2nd tick, before the TPS frame): APP voltages from the scenario's pedal and
   the pedal noise, 12-bit ADC; the ECU's target r, r', r'' (the led cubic B-spline of the 2 ms
   samples) depends on these frames only, so it is computed once per run
   (ecu.fast.target_series) and shared by the controllers; SUPPLY: round(supply, 2) V;
3. TPS: one common (white plus the unit's coloured term, plant.fast.noise_streams) and two
   electrical noise draws, each track through the unit's end-of-line gain and offset and the
   12-bit ADC; the ECU's safety monitor picks the measurement (ecu.fast.ecu_step); one
   controller step;
   duty = 100 u / supply within the duty limit, as the DutyCycle_pct signal decodes
   (0.01 %); the status target as TargetAngle decodes (0.01 deg);
4. the plant integrates [t_k, t_k + 0.25 ms] under the previous command and the rest of the
   period under the new one (the lockstep latency).

The maths is the node code's own: the plant's kernels (plant.body, plant.sensors), ecu.fast,
and for the filters the very kernels the node calls (ecu.estimation): the arithmetic is the
same for every controller, so every decoded frame equals bench.inprocess.simulate's
(tests/test_sweep.py).

Scores: :func:`quick_score` gives RMS, MAX, SSEB and TEB against the ECU's target and RMS and
MAX against the driver's demand through bench.metrics.errors, the scorer's own function (the
steady masks are computed once per run's target and demand, which the controllers share); :func:`simulate_fast` returns a :class:`bench.logs.RunLog` that bench.metrics.score
takes, for the comparisons with the scalar path.

Compilation: the kernels are compiled on first use and cached on disk by numba (``cache=True``
on the entry point; 10-30 s once, then about a second per process). numba checks
only the entry point's own file for staleness, so this module fingerprints the sources of all
compiled kernels and drops the cache when one has changed.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import hashlib
import math
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np
from numba import njit

import dbc
from bench.logs import RunLog, demand_on_steps
from bench.paper import with_protocol
from dbc import transfer
from bench.metrics import errors, scoring_start, steady_mask
from ecu import calibration
from ecu import fast as efast
from ecu.estimation import fields
from ecu.diagnostics import monitoring
from ecu import numerics
from ecu.control import kernels as control_kernels
from ecu.estimation import kf_kernels, klf_kernels
from plant import body as pbody
from plant import fast as pfast
from dbc import jit as djit
from plant import sensors as psensors
from plant.noise import GaussMarkovNoise, make_noise
from plant.params import ThrottleParams
from plant import scenarios, units
from plant.scenarios import Scenario

__all__ = ["RunInputs", "FastRun", "UnsupportedRun", "prepare", "run_loop", "run_controller", "quick_score",
           "score_run", "simulate_fast", "compiled_controller", "warm_up"]

LATENCY_S = 2.5e-4
PEDAL_EVERY = dbc.cycle_ticks(dbc.PEDAL, 1e-3)   # ticks per ETC_PEDAL frame (DBC cycle time)


class LoopPlant(NamedTuple):
    """The plant's side of :func:`closed_loop`: the body's constants and its state (plant.body;
    ``state`` changed in place), the TPS tracks (plant.sensors.TPS_TRACKS), and the run's
    noise: the common draw per tick and the two tracks' electrical draws (interleaved)."""

    body: np.ndarray
    state: np.ndarray
    tracks: np.ndarray
    common: np.ndarray
    tps_el: np.ndarray


class LoopEcu(NamedTuple):
    """The ECU's side of :func:`closed_loop`: its constants (ecu.fast.ECU_CONSTANTS), its safety
    monitor's state (ecu.fast.new_safety_state(), filled in place: ``unsupported`` names the
    branches this path does not implement), the supply as it receives it, and its target per
    tick (r, r', r'')."""

    ec: np.ndarray
    ss: np.ndarray
    supply_V: float
    r: np.ndarray
    dr: np.ndarray
    ddr: np.ndarray


class LoopSeries(NamedTuple):
    """What :func:`closed_loop` fills per tick: the angle as ETC_PLANT_TRUTH decodes it, the
    duty and the estimated angle as ETC_MOTOR_CMD and ETC_ECU_STATUS do, and the target as
    decoded, which the caller fills and the loop overwrites where the ECU limited it
    (Degraded)."""

    true: np.ndarray
    duty: np.ndarray
    est: np.ndarray
    target: np.ndarray


@njit(cache=True)
def closed_loop(plant, ecu, d, st, fb, sfb, latency_s, rest_s, out):
    """One lockstep run of n = len(out.true) ticks (:class:`LoopPlant`, :class:`LoopEcu`,
    :class:`LoopSeries`). ``d`` the controller's ecu.fast.StepData with the run's own filter
    data (changed in place), ``st`` its state (ecu.fast.new_state()), ``fb``, ``sfb`` those of
    the fallback controller, which takes over at P1631 (the ticks from there run with it)."""
    cmd = np.zeros(2)                        # PlantSim: no command yet, bridge off
    # np.int64(0), not 0: a literal 0 would compile _ticks once more for its own Literal[int] type
    k = _ticks(np.int64(0), plant, ecu, d, st, latency_s, rest_s, out, cmd)
    if ecu.ss[0].fallback != 0:              # P1631 at tick k - 1
        out.est[k - 1] = efast.handover(ecu.ec, ecu.ss, fb, sfb)
        _ticks(k, plant, ecu, fb, sfb, latency_s, rest_s, out, cmd)


@njit(cache=True)
def _ticks(k, plant, ecu, d, st, latency_s, rest_s, out, cmd):
    """Ticks k.. of :func:`closed_loop` with the controller ``d``, ``st``, up to the end of the
    run or the tick at which the fallback takes over (P1631); returns the next tick. ``cmd``
    carries the command the plant holds (duty, enable)."""
    bc, s, tc, common, tps_el = plant.body, plant.state, plant.tracks, plant.common, plant.tps_el
    ec, ss, r, dr, ddr = ecu.ec, ecu.ss, ecu.r, ecu.dr, ecu.ddr
    duty, enable = cmd[0], cmd[1] != 0.0
    watch = ss[0].fallback == 0
    plant_supply_V = bc[0]["supply_V"]
    n = out.true.shape[0]
    while k < n:
        angle = s[0]["theta"] * efast.RAD_TO_DEG      # body.angle_deg
        out.true[k] = efast.quantise(ec, efast.TRUE_ANGLE, angle)   # ETC_PLANT_TRUTH's
        v1, v2 = psensors.tps_read(angle, common[k], tps_el[2 * k], tps_el[2 * k + 1], tc, 0.0)
        run, duty_pct, est, r_used = efast.ecu_step(ec, ss, d, st, v1, v2, r[k], dr[k], ddr[k], ecu.supply_V)
        out.duty[k] = duty_pct
        out.est[k] = est
        if r_used != r[k]:
            out.target[k] = efast.target_frame(ec, r_used)
        pbody.advance(s, bc, duty, plant_supply_V, latency_s, enable)
        enable = run                         # PlantSim.command
        duty = duty_pct / 100.0 if enable else 0.0
        pbody.advance(s, bc, duty, plant_supply_V, rest_s, enable)
        k += 1
        if watch and ss[0].fallback != 0:
            break
    cmd[0], cmd[1] = duty, 1.0 if enable else 0.0
    return k


@njit(cache=True)
def _targets(ec, pedal, pedal_el, n_ticks, pedal_every, r, dr, ddr, target_out, app1, app2):
    pfast.pedal_series(pedal, pedal_el, app1, app2)
    efast.target_series(ec, app1, n_ticks, pedal_every, r, dr, ddr)
    for k in range(n_ticks):
        target_out[k] = efast.target_frame(ec, r[k])


# --- numba's cache knows only this file: drop it when a kernel source changed ---------------
def _fingerprint() -> str:
    """SHA-256 of every source the compiled kernels take code or constants from."""
    h = hashlib.sha256()
    for mod in (pbody, psensors, pfast, djit, efast, kf_kernels, klf_kernels, control_kernels, numerics,
                monitoring, transfer):
        h.update(Path(mod.__file__).read_bytes())
    return h.hexdigest()


def _check_cache() -> None:
    cache = getattr(closed_loop, "_cache", None)
    path = getattr(cache, "_cache_path", None)
    if path is None:
        return
    stamp = Path(path) / "fastpath.kernels.sha256"
    current = _fingerprint()
    try:
        if stamp.exists() and stamp.read_text().strip() == current:
            return
        for fn in (closed_loop, _ticks, _targets):
            fn._cache.flush()
        stamp.parent.mkdir(parents=True, exist_ok=True)
        stamp.write_text(current + "\n")
    except OSError:
        pass                                 # a read-only cache: numba compiles in memory


_check_cache()


# --- inputs of one run --------------------------------------------------------------------
def _pedal_positions(scenario: Scenario, n_ticks: int, dt: float, cache: bool) -> np.ndarray:
    """scenario.pedal(k dt) at every pedal tick, exactly as PlantSim.frames calls it. With
    ``cache`` (a built-in scenario, by name and length) the values are kept for the next run."""
    if cache:
        return _builtin_pedal_positions(scenario.name, scenario.duration_s, n_ticks, dt)
    return np.array([scenario.pedal(k * dt) for k in range(0, n_ticks, PEDAL_EVERY)])


@functools.lru_cache(maxsize=32)
def _builtin_pedal_positions(name: str, duration_s: float, n_ticks: int, dt: float) -> np.ndarray:
    scenario = dataclasses.replace(scenarios.get(name), duration_s=duration_s)
    return _pedal_positions(scenario, n_ticks, dt, cache=False)


@functools.lru_cache(maxsize=1)
def _codec() -> dbc.Codec:
    return dbc.Codec(dbc.load())


def supply_as_received(supply_V: float) -> float:
    """The supply the ECU reads: PlantSim sends round(supply, 2) through the DBC codec."""
    codec = _codec()
    spec = codec.spec(dbc.SUPPLY)
    data = codec.encode(dbc.SUPPLY, {"SupplyVoltage_V": round(supply_V, 2)}, 0)
    return float(codec.decode(spec.frame_id, data)[1]["SupplyVoltage_V"])


class RunInputs(NamedTuple):
    """What every controller's run of one (plant, scenario, noise, seed) shares."""

    n: int
    t: np.ndarray
    bc: np.ndarray          # the body's constants (plant.body.BODY_CONSTANTS)
    tc: np.ndarray          # the TPS tracks (plant.sensors.TPS_TRACKS)
    s0: np.ndarray          # initial body state (plant.body.BODY_STATE)
    common: np.ndarray
    tps_el: np.ndarray
    supply_V: float         # as the ECU receives it
    r: np.ndarray
    dr: np.ndarray
    ddr: np.ndarray
    target_deg: np.ndarray  # as ETC_ECU_STATUS carries it
    steady: np.ndarray      # bench.metrics.steady_mask of that target
    ec: np.ndarray
    flags: int              # pedal branches of the safety monitor the compiled path lacks
    demand_deg: np.ndarray | None = None     # the driver's demand (bench.logs.demand_on_steps)
    demand_steady: np.ndarray | None = None  # bench.metrics.steady_mask of the demand


def prepare(scenario: Scenario, params: ThrottleParams, seed: int, noise: str, noise_rms_deg: float,
            cal: calibration.Calibration, dt: float = 1e-3, builtin: bool = False) -> RunInputs:
    """Noise streams, the ECU's target and its steady mask for one run (bench.inprocess's).
    ``builtin``: the scenario is a built-in one (plant.scenarios.get), so its pedal profile
    may be cached by name and length."""
    if builtin and scenario.name not in scenarios.SCENARIOS:
        raise ValueError(f"{scenario.name!r} is not a built-in scenario")
    if params.pwm_ripple:
        raise ValueError("the compiled plant integrates the averaged bridge only (pwm_ripple=False)")
    n = int(round(scenario.duration_s / dt))
    ec = efast.ecu_constants(cal, dt)
    coloured = (GaussMarkovNoise(params.tps_gm_rms_deg, params.tps_gm_tau_s, dt)
                if params.tps_gm_rms_deg > 0.0 else None)
    common, tps_el, pedal_el = pfast.noise_streams(seed, make_noise(noise, noise_rms_deg), n, PEDAL_EVERY,
                                                   coloured=coloured)
    pedal = _pedal_positions(scenario, n, dt, builtin)
    r, dr, ddr, target = (np.zeros(n) for _ in range(4))
    app1, app2 = np.zeros(len(pedal)), np.zeros(len(pedal))
    _targets(ec, pedal, pedal_el, n, PEDAL_EVERY, r, dr, ddr, target, app1, app2)
    t = np.arange(n) * dt
    demand = demand_on_steps(np.arange(len(pedal)) * PEDAL_EVERY, app1, np.arange(n))
    ok = np.isfinite(demand)
    demand_steady = np.zeros(n, dtype=bool)
    demand_steady[ok] = steady_mask(t[ok], demand[ok])
    tc = psensors.tps_tracks((params.tps1_gain, params.tps2_gain),
                             (params.tps1_offset_deg, params.tps2_offset_deg))
    return RunInputs(n, t, pbody.body_constants(params), tc, pbody.rest_state(params), common, tps_el,
                     supply_as_received(params.supply_V), r, dr, ddr, target, steady_mask(t, target), ec,
                     efast.pedal_flags(ec, app1, app2), demand, demand_steady)


def compiled_controller(name: str, ecu_set: dict | None = None, dt: float = 1e-3,
                        cal_path: str | None = None) -> efast.CompiledController:
    """The compiled constants of controller ``name`` under the calibration overrides (cached)."""
    return _compiled_controller(name, tuple(sorted((ecu_set or {}).items())), dt, cal_path)


@functools.lru_cache(maxsize=64)
def _compiled_controller(name: str, ecu_set: tuple, dt: float, cal_path: str | None) -> efast.CompiledController:
    return efast.compile_controller(name, calibration.load(cal_path, dict(ecu_set)), dt)


class FastRun(NamedTuple):
    true_deg: np.ndarray     # per tick, as ETC_PLANT_TRUTH decodes
    duty_pct: np.ndarray     # as ETC_MOTOR_CMD decodes
    est_deg: np.ndarray      # as ETC_ECU_STATUS decodes
    flags: int               # ecu.fast FLAG_*: branches the compiled ECU does not implement
    limp_steps: int          # steps the safety monitor held the motor off
    limp_home: bool          # a limp-home reaction latched (P2101, P2119, P1632, P1633)
    target_deg: np.ndarray   # as ETC_ECU_STATUS decodes (limited from P1631 on)
    estimator_resets: int    # P1630 events: the estimator re-initialised on the measurement
    first_reset_tick: int    # the tick of the first (-1: none)
    fallback_tick: int       # P1631: the tick the fallback controller took over at (Degraded
                             # from the next one, the target limited); -1: it did not

    @property
    def degraded(self) -> bool:
        return self.fallback_tick >= 0


def run_outputs(ss: np.ndarray, inp: RunInputs, true: np.ndarray, duty: np.ndarray, est: np.ndarray,
                target: np.ndarray) -> FastRun:
    """A :class:`FastRun` from :func:`closed_loop`'s series and the safety state it filled."""
    m = fields(ss)
    return FastRun(true, duty, est, int(m.unsupported) | inp.flags, int(m.limp_steps), bool(m.limp), target,
                   int(m.est_n), int(m.est_first) - 1, int(m.fallback) - 1)


def run_loop(c: efast.CompiledController, inp: RunInputs, latency_s: float = LATENCY_S,
             dt: float = 1e-3) -> tuple[np.ndarray, FastRun]:
    """One compiled run on prepared inputs: (the safety monitor's final state, the run)."""
    true, duty, est = np.empty(inp.n), np.empty(inp.n), np.empty(inp.n)
    target = inp.target_deg.copy()
    ss = efast.new_safety_state()
    closed_loop(LoopPlant(inp.bc, inp.s0.copy(), inp.tc, inp.common, inp.tps_el),
                LoopEcu(inp.ec, ss, inp.supply_V, inp.r, inp.dr, inp.ddr),
                c.fresh(), efast.new_state(), c.fresh_fallback(), efast.new_state(), latency_s, dt - latency_s,
                LoopSeries(true, duty, est, target))
    return ss, run_outputs(ss, inp, true, duty, est, target)


def run_controller(c: efast.CompiledController, inp: RunInputs, latency_s: float = LATENCY_S,
                   dt: float = 1e-3) -> FastRun:
    """One compiled run on prepared inputs."""
    return run_loop(c, inp, latency_s, dt)[1]


class UnsupportedRun(RuntimeError):
    """The run takes a branch of the ECU's safety monitor the compiled path does not implement."""

    def __init__(self, flags: int):
        super().__init__(f"the compiled path does not implement this run's safety-monitor branch "
                         f"(flags {flags:#x}): rerun it on the scalar path")
        self.flags = flags


def score_run(inp: RunInputs, run: FastRun) -> "QuickScore":
    """:func:`quick_score` of a run against the target the ECU reported (the Degraded limit
    included: the steady mask is then that of the limited target) and the driver's demand."""
    steady = steady_mask(inp.t, run.target_deg) if run.degraded else inp.steady
    return quick_score(inp.t, run.true_deg, run.target_deg, steady, inp.demand_deg, inp.demand_steady)


class QuickScore(NamedTuple):
    rms_deg: float
    max_deg: float
    sseb_deg: float
    teb_deg: float
    demand_rms_deg: float = math.nan
    demand_max_deg: float = math.nan


def quick_score(t: np.ndarray, true_deg: np.ndarray, target_deg: np.ndarray,
                steady: np.ndarray, demand_deg: np.ndarray | None = None,
                demand_steady: np.ndarray | None = None) -> QuickScore:
    """RMS, MAX, SSEB, TEB against the ECU's target and RMS, MAX against the demand, through
    bench.metrics.errors with bench.metrics.score's windows and masks."""
    target = errors(t, true_deg, target_deg, steady, scoring_start(t, target_deg))
    if demand_deg is None:
        return QuickScore(*target)
    ok = np.isfinite(demand_deg)
    d = errors(t[ok], true_deg[ok], demand_deg[ok], demand_steady[ok], scoring_start(t[ok], demand_deg[ok]))
    return QuickScore(*target, d[0], d[1])


def simulate_fast(controller: str, scenario: Scenario, seed: int = 0, noise: str = "bimodal",
                  noise_rms_deg: float = 1.0, plant_set: dict | None = None, ecu_set: dict | None = None,
                  latency_s: float = LATENCY_S, plant: str | ThrottleParams | units.Plant | None = None
                  ) -> tuple[RunLog, float]:
    """bench.inprocess.simulate on the fast path: (log, wall seconds). The log has the signals
    the scores use (t, true, target, estimate, duty); the others are NaN. ``plant`` as there
    (default the bench unit)."""
    ecu_set = with_protocol(controller, scenario.name, ecu_set)
    cal = calibration.load(overrides=ecu_set)
    dt = float(cal["actuator"]["control_period_s"])
    params = units.load(plant).params.with_overrides(plant_set or {})
    start = time.perf_counter()
    inp = prepare(scenario, params, seed, noise, noise_rms_deg, cal, dt)
    c = compiled_controller(controller, ecu_set, dt)
    run = run_controller(c, inp, latency_s, dt)
    wall = time.perf_counter() - start
    if run.flags:
        raise UnsupportedRun(run.flags)
    nan = np.full(inp.n, np.nan)
    return RunLog(inp.t, run.true_deg, run.target_deg, run.est_deg, nan, nan, nan, nan,
                  run.duty_pct, demand_deg=inp.demand_deg), wall


def warm_up(prog: str | None = None) -> float:
    """Compile (or load from the cache) the kernels; returns the seconds it took. With ``prog``,
    one line on stderr as the first of them compiles (a cold cache), none when all load."""
    from dbc.jit import compile_notice

    start = time.perf_counter()
    sc = dataclasses.replace(scenarios.get("step"), duration_s=0.02)
    with compile_notice(f"{prog}: compiling the sweep kernels (numba, first run only; cached)") if prog \
            else contextlib.nullcontext():
        for name in efast.KINDS:
            simulate_fast(name, sc)
    return time.perf_counter() - start
