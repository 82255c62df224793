"""Checks of a sweep against the real thing, and its throughput (``etc-bench sweep --over-bus K``,
``etc-bench sweep --bench``).

``over_bus``: the first K samples of the sweep rerun through the real nodes: ``ecu`` and
``plant`` as two OS processes on a fresh udp_multicast group (bench.runner), the sampled plant
as ``--set NAME=VALUE`` items and the sampled noise model, level and seed; the bus log is read
back (bench.logs.read_log) and scored (bench.metrics.score). The lockstep bus run equals
bench.inprocess.simulate step for step and the fast path equals that, so RMS, MAX and SSEB
must agree exactly; the largest difference is printed and written to ``over-bus.json``.

``benchmark``: runs per second of test-1 runs (30 s simulated each, all six controllers on
``n`` variants, one sample per task) on a process pool of 1 and of 2 workers, measured in one
call: both pools are started and their workers load the compiled kernels before the clock
starts, then ``rounds`` rounds alternate the two (a change of the machine's load hits both);
the rates are medians over the rounds and the speedup the median of the rounds' ratios. Also the cost of
one run per controller in this process (CPU time), the machine's load average, and the speedup
the machine itself gives a trivially parallel CPU-bound loop on 2 processes, since a shared
machine makes every figure smaller.
"""

from __future__ import annotations

import json
import math
import statistics
import os
import sys
import time
from concurrent.futures import as_completed
from pathlib import Path

from bench.pools import process_pool
from bench.variants import BASE_PLANT, VariantSpace, draw
from dbc.cli import write_file

#: Bus and sweep (compiled path) scores must agree to this (deg); both are the same arithmetic.
BUS_TOLERANCE_DEG = 1e-9


def over_bus(records: list[dict], seed: int, space: VariantSpace, k: int, controllers, tests,
             duration_s: float | None, ecu_set: dict, out: Path, jobs: int = 2, log_format: str = "blf") -> bool:
    from bench import runner
    from bench.logs import read_log
    from bench.metrics import score

    specs = []
    for i in range(k):
        v = draw(seed, i, space)
        for test in tests:
            for c in controllers:
                specs.append((i, test, runner.RunSpec(
                    controller=c, scenario=test, seed=v.seed, noise=v.noise, noise_level_deg=v.noise_level_deg,
                    duration_s=duration_s, plant=BASE_PLANT, plant_set=v.plant_set(),
                    ecu_set=[f"{a}={b}" for a, b in sorted(ecu_set.items())], log_format=log_format)))
    index = {(r["sample"], r["test"], r["controller"]): r for r in records}
    logs = out / "bus-logs"
    print(f"\nover the bus: {len(specs)} runs (samples 0..{k - 1}), {jobs} at a time, logs in {logs}/",
          file=sys.stderr)
    results, worst = [], 0.0
    with runner.run_pool(jobs) as pool:
        futures = {pool.submit(runner.run, spec, logs / f"sample{i}"): (i, test, spec) for i, test, spec in specs}
        for fut in as_completed(futures):
            i, test, spec = futures[fut]
            s = score(read_log(fut.result().log))
            ref = index[(i, test, spec.controller)]
            diffs = {}
            for key, bus in (("rms_deg", s.rms_deg), ("max_deg", s.max_deg), ("sseb_deg", s.sseb_deg)):
                mine = ref[key]
                if mine is None or not math.isfinite(mine):
                    diffs[key] = 0.0 if not math.isfinite(bus) else math.inf
                else:
                    diffs[key] = abs(bus - mine)
            d = max(diffs.values())
            worst = max(worst, d)
            results.append({"sample": i, "test": test, "controller": spec.controller, "bus_rms_deg": s.rms_deg,
                            "bus_max_deg": s.max_deg, "bus_sseb_deg": s.sseb_deg, "sweep_rms_deg": ref["rms_deg"],
                            "sweep_max_deg": ref["max_deg"], "sweep_sseb_deg": ref["sseb_deg"],
                            "path": ref["path"], "max_abs_diff_deg": d})
    results.sort(key=lambda r: (r["sample"], r["test"], r["controller"]))
    print(f"{'sample':>6} {'test':<8} {'controller':<13} {'RMS bus':>8} {'sweep':>8} {'MAX bus':>8} "
          f"{'sweep':>8} {'|diff|':>8}")
    for r in results:
        print(f"{r['sample']:>6} {r['test']:<8} {r['controller']:<13} {r['bus_rms_deg']:8.4f} "
              f"{r['sweep_rms_deg']:8.4f} {r['bus_max_deg']:8.4f} {r['sweep_max_deg']:8.4f} "
              f"{r['max_abs_diff_deg']:8.1e}")
    ok = worst <= BUS_TOLERANCE_DEG
    verdict = "identical" if worst == 0 else f"{'within' if ok else 'BEYOND'} the tolerance {BUS_TOLERANCE_DEG:g} deg"
    print(f"over the bus: largest |score difference| {worst:.3g} deg ({verdict})")
    from bench.report import sanitize

    write_file(out / "over-bus.json", json.dumps(sanitize(results), indent=1) + "\n")
    return ok


def _warm(_=None) -> float:
    from bench import fastpath

    t = fastpath.warm_up()
    time.sleep(0.5)                       # keep this worker busy so the others warm up too
    return t


def _burn(n: int) -> float:
    """A CPU-bound loop with no memory traffic: what the machine gives two processes."""
    x = 0.0
    for i in range(n):
        x += (i % 7) * 1e-9
    return x


def _machine_speedup(ctx, n: int = 12_000_000) -> float:
    """Speedup of two copies of _burn on two processes over one, on this machine now."""
    with process_pool(2, ctx) as pool:
        list(pool.map(_burn, [1000, 1000]))
        t0 = time.perf_counter()
        pool.submit(_burn, n).result()
        one = time.perf_counter() - t0
        t0 = time.perf_counter()
        list(pool.map(_burn, [n, n]))
        two = time.perf_counter() - t0
    return 2.0 * one / two


def _per_controller(seed: int, space: VariantSpace, ecu_set: dict) -> dict[str, float]:
    """CPU seconds of one test-1 run per controller (best of 3), in this process."""
    from bench import fastpath
    from bench.sweep import scenario_for
    from ecu import calibration
    from ecu.control.registry import CONTROLLERS

    fastpath.warm_up()
    cal = calibration.load(overrides=ecu_set)
    v = draw(seed, 0, space)
    inp = fastpath.prepare(scenario_for("test1"), v.params(), v.seed, v.noise, v.noise_level_deg, cal,
                           builtin=True)
    costs = {}
    for c in CONTROLLERS:
        cc = fastpath.compiled_controller(c, ecu_set)
        best = math.inf
        for _ in range(3):
            t0 = time.process_time()
            fastpath.run_controller(cc, inp)
            best = min(best, time.process_time() - t0)
        costs[c] = best
    return costs


def benchmark(seed: int, space: VariantSpace, ecu_set: dict, n: int, out: Path, rounds: int = 3) -> dict:
    from bench.sweep import make_tasks, run_task, worker_context
    from ecu.control.registry import CONTROLLERS

    tasks = make_tasks(n, seed, list(CONTROLLERS), ["test1"], 1, space, None, ecu_set)
    runs = n * len(CONTROLLERS)
    load0 = os.getloadavg()
    print(f"benchmark: {runs} test-1 runs (30 s simulated each; {n} variants x {len(CONTROLLERS)} "
          f"controllers, one variant per task) on 1 and on 2 worker processes; load average "
          f"{load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f} on {os.cpu_count()} CPUs", file=sys.stderr)
    ctx = worker_context()
    walls: dict[int, list[float]] = {1: [], 2: []}
    with process_pool(1, ctx) as one, process_pool(2, ctx) as two:
        pools = {1: one, 2: two}
        for jobs, pool in pools.items():
            list(pool.map(_warm, range(2 * jobs)))
        for rnd in range(rounds):                # alternate, so a change of the load hits both
            for jobs, pool in pools.items():
                t0 = time.perf_counter()
                done = sum(len(f.result()) for f in as_completed([pool.submit(run_task, t) for t in tasks]))
                walls[jobs].append(time.perf_counter() - t0)
                r = done / walls[jobs][-1]
                print(f"  round {rnd + 1}, {jobs} worker{'s' if jobs > 1 else ' '}: {done} runs in "
                      f"{walls[jobs][-1]:6.2f} s = {r:6.2f} runs/s = {r / jobs:6.2f} runs/s per worker = "
                      f"{30.0 * r / jobs:5.0f}x real time per worker")
    rates = {j: runs / statistics.median(w) for j, w in walls.items()}
    ratios = [a / b for a, b in zip(walls[1], walls[2])]
    speedup = statistics.median(ratios)
    reference = _machine_speedup(ctx)
    costs = _per_controller(seed, space, ecu_set)
    load1 = os.getloadavg()
    print(f"  medians of {rounds} rounds: 1 worker {rates[1]:.1f} runs/s ({30.0 * rates[1]:.0f}x real time), "
          f"2 workers {rates[2]:.1f} runs/s ({15.0 * rates[2]:.0f}x real time per worker)")
    print(f"  speedup 2 vs 1 worker: {speedup:.2f}x (median of the rounds' ratios "
          f"{', '.join(f'{x:.2f}' for x in ratios)}; goal 1.8x); one worker {rates[1]:.1f} runs/s "
          f"(goal 20 test-1 runs/s per core = 600x real time)")
    print(f"  the machine's own speedup for a CPU-bound loop on 2 processes, measured just after: "
          f"{reference:.2f}x")
    print("  one test-1 run per controller, CPU time in one process: "
          + ", ".join(f"{c} {1e3 * t:.1f} ms" for c, t in costs.items())
          + f" (mean {1e3 * sum(costs.values()) / len(costs):.1f} ms = "
          f"{len(costs) / sum(costs.values()):.1f} runs/s per core)")
    print(f"  load average after: {load1[0]:.2f} {load1[1]:.2f} {load1[2]:.2f}")
    result = {"runs": runs, "rounds": rounds, "wall_s": walls, "runs_per_s": rates, "speedup": speedup,
              "speedup_per_round": ratios, "machine_speedup": reference,
              "x_real_time_per_worker": {j: 30.0 * r / j for j, r in rates.items()},
              "cpu_s_per_run": costs, "load_average": [load0, load1]}
    out.mkdir(parents=True, exist_ok=True)
    write_file(out / "bench.json", json.dumps(result, indent=1) + "\n")
    return result
