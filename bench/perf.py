"""``etc-bench perf``: the cost of one control step of each controller, measured in one run.

Each controller runs closed loop in one process (bench.inprocess, no bus) on the first
``seconds`` of test 1 with the default noise, so its branches see realistic inputs. Two costs are
timed per step with ``time.perf_counter_ns``:

* ``step_us``: ``Controller.step`` alone (filter + fuzzy map + control law + saturation), the
  figure a step-cost goal is about (docs/kernels.md: the same step in a direct loop);
* ``frame_us``: the ECU's whole handling of one ETC_TPS frame (``EcuCore.handle``: E2E check,
  SecOC verification and decode, sensing, target, controller step, monitoring, status and
  command signals), the share of the 1 ms period the ECU spends per step before the bus;
* ``mac_us``: SecOC per frame, generation plus check: the plant's ``Endpoint.protect`` of the
  ETC_TPS frame plus the ECU's ``Endpoint.verify`` of it (dbc/secoc.py; the goal is 10 us);
* ``monitor_us``: what the level 2 and 3 monitoring adds to a step (the function monitor and
  the program-flow monitor's begin, checkpoints and end), replayed on the inputs the run's steps
  gave the monitor, in blocks of 500 steps (:func:`monitor_cost`; the goal: <= 2 us).

Reported as median and 99th percentile over all steps after the first 100 (warm-up) of every
round; the controllers are measured in interleaved rounds (see :func:`run`), and the lowest
round median is printed beside the pooled one.

Two more benchmarks (``etc-bench perf --codec``, ``--inprocess``): :func:`codec_cost`, the
DBC codec's encode and decode of each cyclic frame against cantools' generic ones, and
:func:`inprocess_speed`, whole in-process lockstep runs of test 1 as multiples of real time.
The figures, and the commands, are in docs/speed.md.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time

import numpy as np

import dbc
from dbc.codec import Codec
from ecu import calibration
from ecu.control.registry import make
from bench.inprocess import lockstep, secured_pair, simulate
from dbc import secoc
from dbc.cli import write_file
from ecu.diagnostics.flow import CP_CONTROL, CP_TARGET, FlowMonitor
from ecu.diagnostics.monitoring import FunctionMonitor
from ecu.node import EcuCore
from plant.node import PlantSim
from plant.params import ThrottleParams
from plant.scenarios import get as get_scenario


class StepClock(FlowMonitor):
    """The ECU's program-flow monitor (ecu/diagnostics/flow.py) that also keeps the wall time between its
    CP_TARGET and CP_CONTROL checkpoints: the controller step alone. The timing hook of
    :func:`measure`, put in place of the core's own flow monitor with the same budget."""

    def __init__(self, flow: FlowMonitor):
        super().__init__(flow.budget_ns / 1e9, flow.confirm, flow.dtcs)
        self.step_ns = math.nan
        self._t_target = 0

    def checkpoint(self, cp: int) -> None:
        if cp == CP_CONTROL:
            self.step_ns = time.perf_counter_ns() - self._t_target
        super().checkpoint(cp)
        if cp == CP_TARGET:
            self._t_target = time.perf_counter_ns()


def mac_cost(codec: Codec, n: int) -> np.ndarray:
    """SecOC per ETC_TPS frame, ns: the plant's ``Endpoint.protect`` plus the ECU's
    ``Endpoint.verify`` of it, on a synchronised pair (dbc/secoc.py), ``n`` frames."""
    cal = calibration.load()
    core, plant_ep = secured_pair(codec, cal, make("pid", cal, float(cal["actuator"]["control_period_s"])))
    tps_id = codec.spec(dbc.TPS).frame_id
    protect, verify, clock = plant_ep.protect, core.secoc.verify, time.perf_counter_ns
    out = np.empty(n)
    for k in range(n):
        payload = codec.encode(dbc.TPS, {"TPS1_Voltage": 1.0 + k % 7 * 0.1, "TPS2_Voltage": 3.9 - k % 5 * 0.1}, k & 0xF)
        t0 = clock()
        if verify(tps_id, protect(tps_id, payload)) != secoc.OK:
            raise RuntimeError("SecOC check failed on a synchronised pair")
        out[k] = clock() - t0
    return out


def measure(controller: str, seconds: float = 12.0, seed: int = 0, codec: Codec | None = None,
            keep_samples: bool = False) -> dict:
    """Median and p99 step costs (microseconds) of ``controller`` over ``seconds`` of test 1
    (with ``keep_samples`` also the per-step costs, as ``_step_us`` and ``_frame_us``)."""
    codec = codec or Codec(dbc.load())
    cal = calibration.load()
    dt = float(cal["actuator"]["control_period_s"])
    core, plant_ep = secured_pair(codec, cal, make(controller, cal, dt))
    core.flow = clock = StepClock(core.flow)
    sim = PlantSim(dataclasses.replace(get_scenario("test1"), duration_s=seconds), ThrottleParams(), seed=seed)
    n = sim.n_ticks
    step_ns, frame_ns = np.full(n, np.nan), np.empty(n)
    inputs = []                                # the monitor's inputs of every step, for the replay
    for tick in lockstep(core, sim, codec, plant_ep, timer=time.perf_counter_ns):
        k = tick.k
        step_ns[k], frame_ns[k] = clock.step_ns, tick.tps_ns
        clock.step_ns = math.nan
        cmd_now = core._last_cmd
        inputs.append((core.z, core.target_angle, core.controller.estimate,
                       cmd_now["DutyCycle_pct"] * 0.01 * core.supply_V, core.supply_V,
                       bool(cmd_now["MotorEnable"])))
    s = step_ns[100:]
    s = s[~np.isnan(s)] / 1e3
    f = frame_ns[100:] / 1e3
    m = mac_cost(codec, n)[100:] / 1e3
    mo = monitor_cost(core, inputs[100:])
    r = {"step_us_median": float(np.median(s)), "step_us_p99": float(np.percentile(s, 99)),
         "frame_us_median": float(np.median(f)), "frame_us_p99": float(np.percentile(f, 99)),
         "mac_us_median": float(np.median(m)), "mac_us_p99": float(np.percentile(m, 99)),
         "monitor_us_median": float(np.median(mo)), "monitor_us_p99": float(np.percentile(mo, 99)),
         "steps": int(len(s))}
    if keep_samples:
        r["_step_us"], r["_frame_us"], r["_mac_us"], r["_monitor_us"] = s, f, m, mo
    return r


def monitor_cost(core: EcuCore, inputs: list[tuple], block: int = 500) -> np.ndarray:
    """What the level 2 and 3 monitoring costs a step (us), replayed on the inputs the run's
    steps gave it: a fresh FunctionMonitor (the node's monitor_step and its DTC reports) and
    the flow monitor's begin, five checkpoints and end, in blocks of ``block`` steps; one cost
    per block (block time / steps, minus the empty loop's), so single timings' clock reads and
    a preemption do not dominate (the median of the blocks is the figure)."""
    fm = FunctionMonitor(core.mon_bounds, core.safety_cfg.memory())
    flow = FlowMonitor(core.mon_cfg.step_budget_fraction * core.dt, int(core.mon_cfg.flow_confirm),
                       core.safety_cfg.memory())
    step, begin, cp, end = fm.step, flow.begin, flow.checkpoint, flow.end
    clock = time.perf_counter_ns
    costs = []
    for i in range(0, len(inputs) - block + 1, block):
        chunk = inputs[i:i + block]
        t0 = clock()
        for args in chunk:
            pass
        t1 = clock()
        for args in chunk:
            begin()
            cp(1)
            cp(2)
            cp(3)
            step(*args)
            cp(4)
            cp(5)
            end()
        t2 = clock()
        costs.append(((t2 - t1) - (t1 - t0)) / len(chunk) / 1e3)
    return np.array(costs)


def run(controllers: list[str], seconds: float, json_path: str | None, rounds: int = 3) -> dict:
    """Measure every controller ``rounds`` times, interleaved (a, b, .., a, b, ..), and pool the
    steps: a burst of load from elsewhere on the host then spreads over all controllers instead
    of landing on one. Medians and p99 are of the pooled steps; ``round_medians`` shows the
    spread between rounds and ``step_us_best_round`` the lowest of them (timeit's convention: on
    a shared host the least disturbed round is closest to the machine's own speed)."""
    codec = Codec(dbc.load())
    per_round: dict[str, list[dict]] = {name: [] for name in controllers}
    print(f"cost of one control step, {seconds:g} s of test 1 closed loop per controller and round, "
          f"{rounds} interleaved round(s) ({int(seconds * 1000) * rounds} steps), microseconds")
    for _ in range(rounds):
        for name in controllers:
            per_round[name].append(measure(name, seconds, codec=codec, keep_samples=True))
    print(f"{'controller':<14} {'step median':>11} {'step p99':>9} {'frame median':>12} {'frame p99':>9}"
          f" {'MAC gen+check':>13} {'monitor median':>14} {'monitor p99':>11} {'best round':>10}  round medians")
    results = {}
    for name in controllers:
        rs = per_round[name]
        s = np.concatenate([r.pop("_step_us") for r in rs])
        f = np.concatenate([r.pop("_frame_us") for r in rs])
        m = np.concatenate([r.pop("_mac_us") for r in rs])
        mo = np.concatenate([r.pop("_monitor_us") for r in rs])
        r = {"step_us_median": float(np.median(s)), "step_us_p99": float(np.percentile(s, 99)),
             "frame_us_median": float(np.median(f)), "frame_us_p99": float(np.percentile(f, 99)),
             "mac_us_median": float(np.median(m)), "mac_us_p99": float(np.percentile(m, 99)),
             "monitor_us_median": float(np.median(mo)), "monitor_us_p99": float(np.percentile(mo, 99)),
             "steps": int(len(s)), "round_step_us_median": [round(x["step_us_median"], 2) for x in rs],
             "step_us_best_round": min(x["step_us_median"] for x in rs)}
        results[name] = r
        spread = " ".join(f"{x:.1f}" for x in r["round_step_us_median"])
        print(f"{name:<14} {r['step_us_median']:>11.1f} {r['step_us_p99']:>9.1f} "
              f"{r['frame_us_median']:>12.1f} {r['frame_us_p99']:>9.1f} {r['mac_us_median']:>13.1f} "
              f"{r['monitor_us_median']:>14.2f} {r['monitor_us_p99']:>11.2f} "
              f"{r['step_us_best_round']:>10.1f}  {spread}")
    pooled = np.concatenate([np.array([results[n]["mac_us_median"]]) for n in controllers])
    print(f"SecOC per ETC_TPS frame (AES-128 CMAC, 24-bit MAC: the plant's generation + the ECU's "
          f"check): median {float(np.median(pooled)):.1f} us (goal <= 10 us)")
    out = {"controllers": results, "seconds": seconds, "rounds": rounds, "unit": "us"}
    write_json(json_path, out)
    return out


def write_json(path: str | None, figures: dict) -> None:
    """Write ``figures`` as JSON to ``path`` (nothing without one)."""
    if path:
        write_file(path, json.dumps(figures, indent=2) + "\n")



#: Physical values of each cyclic frame for :func:`codec_cost` (mid-range, nothing special).
CODEC_SAMPLES = {
    dbc.TPS: {"TPS1_Voltage": 1.5, "TPS2_Voltage": 3.5},
    dbc.PEDAL: {"APP1_Voltage": 1.2, "APP2_Voltage": 0.6},
    dbc.SUPPLY: {"SupplyVoltage_V": 13.5},
    dbc.TRUTH: {"TrueAngle_deg": 12.3},
    dbc.MOTOR_CMD: {"MotorEnable": 1, "DutyCycle_pct": 23.45, "CMD_Step": 5},
    dbc.STATUS: {"EcuState": 1, "ActiveDtcCount": 0, "TargetAngle_deg": 30.0, "EstimatedAngle_deg": 29.5,
                 "GainK1": 40.0, "GainK2": 60.0},
}


def codec_cost(number: int = 20_000, repeat: int = 7) -> dict:
    """Per-frame cost (us, best of ``repeat`` rounds of ``number`` calls) of the codec's encode
    and decode of each cyclic frame, against cantools' generic ``Message.encode``/``decode``
    doing the same E2E work (range check, counter, CRC): what the codec did before its layouts."""
    import timeit

    codec = Codec(dbc.load())

    def cantools_encode(spec, values, counter):
        for sig, lo, hi in spec.ranges:
            if not lo <= values[sig] <= hi:
                raise ValueError(sig)
        full = {**values, spec.counter_signal: counter, spec.crc_signal: 0, **dict.fromkeys(spec.security_signals, 0)}
        data = bytearray(spec.message.encode(full, scaling=True, strict=False))
        data[0] = spec.crc(data)
        return bytes(data)

    def cantools_decode(spec, data):
        if len(data) != spec.length or spec.crc(data) != data[0]:
            raise ValueError(spec.name)
        return spec.message.decode(bytes(data), decode_choices=False, scaling=True)

    def best(fn):
        return min(timeit.repeat(fn, number=number, repeat=repeat)) / number * 1e6

    out = {}
    for name, values in CODEC_SAMPLES.items():
        spec = codec.spec(name)
        data = codec.encode(name, values, 5)
        if data != cantools_encode(spec, values, 5) or codec.decode(spec.frame_id, data)[1] != cantools_decode(spec, data):
            raise RuntimeError(f"{name}: the codec and cantools disagree")
        fid = spec.frame_id
        out[name] = {"encode_us": best(lambda: codec.encode(name, values, 5)),
                     "cantools_encode_us": best(lambda: cantools_encode(spec, values, 5)),
                     "decode_us": best(lambda: codec.decode(fid, data)),
                     "cantools_decode_us": best(lambda: cantools_decode(spec, data))}
    return out


def print_codec_cost() -> dict:
    r = codec_cost()
    print("codec per frame, E2E included (best of 7 rounds of 20,000 calls), microseconds")
    print(f"{'message':<16} {'encode':>7} {'cantools':>9} {'decode':>7} {'cantools':>9}")
    for name, c in r.items():
        print(f"{name:<16} {c['encode_us']:>7.2f} {c['cantools_encode_us']:>9.2f} {c['decode_us']:>7.2f} "
              f"{c['cantools_decode_us']:>9.2f}")
    return r


def inprocess_speed(controllers: list[str], rounds: int = 2, scenario: str = "test1") -> dict:
    """Wall and CPU time (``time.process_time``: what a loaded host disturbs less) of a whole
    in-process lockstep run of ``scenario`` per controller, best of ``rounds`` after a 1 s warm-up
    run, printed as multiples of real time: bench.inprocess.simulate (both nodes' frame handling,
    E2E and SecOC, no bus) and bench.fastpath.simulate_fast (the sweeps' compiled loop: the same
    kernels and the frames' quantisation, no codec, E2E or SecOC; ``compiled_*``)."""
    from bench import fastpath

    sc = get_scenario(scenario)
    codec = Codec(dbc.load())
    out = {}
    print(f"in-process lockstep, {scenario} ({sc.duration_s:g} s simulated), best of {rounds} run(s)")
    fastpath.warm_up("etc-bench perf")
    for name in controllers:
        warm = dataclasses.replace(sc, duration_s=1.0)
        simulate(name, warm, codec=codec)
        fastpath.simulate_fast(name, warm)
        walls, cpus, fast_walls, same = [], [], [], True
        for _ in range(rounds):
            c0 = time.process_time()
            log, wall = simulate(name, sc, codec=codec)
            walls.append(wall)
            cpus.append(time.process_time() - c0)
            fast, wall = fastpath.simulate_fast(name, sc)
            fast_walls.append(wall)
            same = same and all(np.array_equal(getattr(log, f), getattr(fast, f), equal_nan=True) for f in
                                ("t", "true_deg", "target_deg", "est_deg", "duty_pct", "demand_deg"))
        out[name] = {"wall_s": min(walls), "cpu_s": min(cpus), "x_real_time": sc.duration_s / min(walls),
                     "x_real_time_cpu": sc.duration_s / min(cpus), "walls_s": walls, "cpus_s": cpus,
                     "compiled_wall_s": min(fast_walls), "compiled_x_real_time": sc.duration_s / min(fast_walls),
                     "compiled_walls_s": fast_walls, "compiled_identical": same}
        print(f"{name:<14} {min(walls):6.2f} s wall {sc.duration_s / min(walls):6.1f}x real time;"
              f"  {min(cpus):6.2f} s CPU {sc.duration_s / min(cpus):6.1f}x"
              f"   (rounds: {', '.join(f'{w:.2f}' for w in walls)} s wall)")
        print(f"{'':<14} {min(fast_walls):6.3f} s wall {sc.duration_s / min(fast_walls):6.0f}x real time in the "
              f"sweeps' compiled loop (the same kernels, no codec, E2E or SecOC; "
              f"{'identical step for step' if same else 'NOT identical'})")
    return out
