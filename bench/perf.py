"""``etc-bench perf``: the cost of one control step of each controller, measured in one run.

Each controller runs closed loop in one process (bench.inprocess, no bus) on the first
``seconds`` of test 1 with the default noise, so its branches see realistic inputs. Two costs are
timed per step with ``time.perf_counter_ns``:

* ``step_us``: ``Controller.step`` alone (filter + fuzzy map + control law + saturation), the
  figure the 25 us goal is about;
* ``frame_us``: the ECU's whole handling of one ETC_TPS frame (``EcuCore.handle``: E2E check
  and decode, sensing, target, controller step, status and command signals), the share of the
  1 ms period the ECU spends per step before the bus.

Reported as median and 99th percentile over all steps after the first 100 (warm-up).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

import dbc
from dbc.codec import Codec
from ecu import calibration
from ecu.controllers import CONTROLLERS, make
from ecu.node import EcuCore
from plant.node import PlantSim
from plant.params import ThrottleParams
from plant.scenarios import get as get_scenario


def measure(controller: str, seconds: float = 12.0, seed: int = 0, codec: Codec | None = None) -> dict:
    """Median and p99 step costs (microseconds) of ``controller`` over ``seconds`` of test 1."""
    codec = codec or Codec(dbc.load())
    cal = calibration.load()
    dt = float(cal["actuator"]["control_period_s"])
    core = EcuCore(codec, cal, make(controller, cal, dt))
    scenario = get_scenario("test1")
    sim = PlantSim(scenario, ThrottleParams(), seed=seed)
    n = int(round(seconds / dt))
    ctrl = core.controller
    inner = ctrl.step
    step_ns = np.empty(n)
    frame_ns = np.empty(n)
    clock = time.perf_counter_ns
    k_now = [0]

    def timed_step(*args):
        t0 = clock()
        u = inner(*args)
        step_ns[k_now[0]] = clock() - t0
        return u

    ctrl.step = timed_step
    counters = {dbc.PEDAL: 0, dbc.SUPPLY: 0}
    tps_id = codec.spec(dbc.TPS).frame_id
    try:
        for k in range(n):
            k_now[0] = k
            step_ns[k] = np.nan
            cmd = None
            for name, signals in sim.frames(k):
                if name == dbc.TRUTH:
                    continue
                if name in counters:
                    c = counters[name]
                    counters[name] = (c + 1) & 0xF
                else:
                    c = k & 0xF
                spec = codec.spec(name)
                data = codec.encode(name, signals, c)
                t0 = clock()
                out = core.handle(spec.frame_id, data)
                if spec.frame_id == tps_id:
                    frame_ns[k] = clock() - t0
                for out_name, out_signals, _ in out:
                    if out_name == dbc.MOTOR_CMD:
                        cmd = out_signals
            sim.advance(2.5e-4)
            if cmd is not None:
                sim.command(cmd)
            sim.advance(dt - 2.5e-4)
    finally:
        ctrl.step = inner
    s = step_ns[100:]
    s = s[~np.isnan(s)] / 1e3
    f = frame_ns[100:] / 1e3
    return {"step_us_median": float(np.median(s)), "step_us_p99": float(np.percentile(s, 99)),
            "frame_us_median": float(np.median(f)), "frame_us_p99": float(np.percentile(f, 99)),
            "steps": int(len(s))}


def run(controllers: list[str], seconds: float, json_path: str | None) -> dict:
    codec = Codec(dbc.load())
    results = {}
    print(f"cost of one control step, {seconds:g} s of test 1 closed loop per controller "
          f"({int(seconds * 1000)} steps), microseconds")
    print(f"{'controller':<14} {'step median':>11} {'step p99':>9} {'frame median':>12} {'frame p99':>9}")
    for name in controllers:
        r = measure(name, seconds, codec=codec)
        results[name] = r
        print(f"{name:<14} {r['step_us_median']:>11.1f} {r['step_us_p99']:>9.1f} "
              f"{r['frame_us_median']:>12.1f} {r['frame_us_p99']:>9.1f}")
    out = {"controllers": results, "seconds": seconds, "unit": "us"}
    if json_path:
        Path(json_path).write_text(json.dumps(out, indent=2) + "\n")
    return out


def add_parser(sub) -> None:
    p = sub.add_parser("perf", help="cost of one control step per controller (median and p99, microseconds)")
    p.add_argument("--controllers", default=",".join(CONTROLLERS), help="comma-separated (default: all six)")
    p.add_argument("--seconds", type=float, default=12.0, help="closed-loop seconds per controller (default 12)")
    p.add_argument("--json", default=None, metavar="FILE", help="also write the figures as JSON")
    p.set_defaults(func=_cmd)


def _cmd(args) -> int:
    from dbc.bus import UsageError

    names = [c.strip() for c in args.controllers.split(",") if c.strip()]
    unknown = [c for c in names if c not in CONTROLLERS]
    if unknown:
        raise UsageError(f"unknown controller(s) {', '.join(unknown)} (choose from {', '.join(CONTROLLERS)})")
    if args.seconds * 1000 < 10_000:
        raise UsageError("--seconds must give at least 10,000 steps (10 s)")
    run(names, args.seconds, args.json)
    return 0
