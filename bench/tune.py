"""``etc-bench tune``: the one tuning procedure every controller gets (paper section 4.1: all
comparison controllers were tuned "through intensive testing"; here, with the same budget).

Procedure, identical for all six:

* scenario: ``tune`` (plant/scenarios.py), neither test 1 nor test 2;
* noise: the default (bimodal, 1 deg RMS), seeds 101 and 102 (the benchmark runs seed 0);
* objective: J = RMS + 0.25 MAX of the tracking error in degrees (scoring window as in
  bench/metrics.py), averaged over the two seeds;
* search space: four parameters per controller (:data:`SPACES`), each with bounds and searched
  in log scale (k1 >= 20 is Remark 4's floor, b = min(2 k1, ...) >= 40; the PID gains' bounds
  were widened after a first run in which kp and ki ended on them);
* optimiser: scipy's bounded Nelder-Mead from the calibration's current values, with the same
  budget of objective evaluations for every controller (default 80);
* runs: in one process without a bus (bench.inprocess: the same ECU and plant code, the same
  frames), so the search is fast; the bus runs are identical to in-process runs.

For the self-tuning controllers the fuzzy output sets are scaled as a whole: the searched k1
and k2 are the PM peaks, PS and PB sit at 0.95 and 1.05 of them (the paper's Remark 4 ranges
[45, 50] and [65, 70] have this width around 47.5 and 67.5).

The result is a calibration file that ``ecu --calibration FILE`` loads.

Tuning for a production spread (``--sweep N --quantile median|p95``): the objective becomes
the median or the 95th percentile of J over a fixed set of N plant variants (bench.variants:
samples 0..N-1 of the sweep seed ``--sweep-seed``, default 101, so the set differs from the
evaluation sweeps' default seed 0), each run once on the scenario ``--sweep-scenario``
(default ``tune``: neither test 1 nor test 2, as above) with its own noise model, level and
seed, on the compiled fast path of bench.sweep (the node code's maths). Same search space,
bounded Nelder-Mead and evaluation budget; the calibration file is written the same way.
"""

from __future__ import annotations

import math
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Callable

import numpy as np
from scipy.optimize import minimize

from bench.inprocess import simulate
from bench.metrics import score
from ecu import calibration
from plant import scenarios

TUNE_SEEDS = (101, 102)
FUZZY_WIDTH = 0.05

#: Per controller: (calibration key, lower bound, upper bound). Keys ending in ``@k1``/``@k2``
#: are the PM peaks of the fuzzy output sets.
SPACES: dict[str, list[tuple[str, float, float]]] = {
    "pid": [("pid.kp", 5.0, 3000.0), ("pid.ki", 10.0, 100000.0), ("pid.kd", 0.01, 3.0),
            ("pid.derivative_filter_hz", 5.0, 200.0)],
    "fuzzy-pid-ff": [("fuzzy-pid-ff.kp", 5.0, 3000.0), ("fuzzy-pid-ff.ki", 10.0, 100000.0),
                     ("fuzzy-pid-ff.kd", 0.01, 3.0), ("fuzzy-pid-ff.derivative_filter_hz", 5.0, 200.0)],
    "bc": [("bc.k1", 20.0, 200.0), ("bc.k2", 20.0, 300.0), ("bc.velocity_filter_hz", 5.0, 100.0),
           ("bc.friction_band_rad_s", 0.01, 2.0)],
    "stbc": [("stbc@k1", 20.0, 200.0), ("stbc@k2", 22.0, 300.0), ("stbc.velocity_filter_hz", 5.0, 100.0),
             ("stbc.friction_band_rad_s", 0.01, 2.0)],
    "kf-stbc": [("kf-stbc@k1", 20.0, 200.0), ("kf-stbc@k2", 22.0, 300.0), ("kf.accel_psd", 1.0, 1e4),
                ("kf-stbc.friction_band_rad_s", 0.01, 2.0)],
    "sbcklf": [("sbcklf@k1", 20.0, 200.0), ("sbcklf@k2", 22.0, 300.0), ("klf.accel_psd", 1.0, 1e4),
               ("sbcklf.friction_band_rad_s", 0.01, 2.0)],
}


def overrides(values: dict[str, float]) -> dict[str, str]:
    """Calibration overrides (``SECTION.KEY`` -> text) for a point of a search space."""
    out = {}
    for key, v in values.items():
        if "@" in key:
            sec, which = key.split("@")
            peaks = [v * (1 - FUZZY_WIDTH), v, v * (1 + FUZZY_WIDTH)]
            out[f"{sec}.fuzzy_{which}_peaks"] = ",".join(f"{p:.6g}" for p in peaks)
        else:
            out[key] = f"{v:.6g}"
    return out


def current_values(controller: str, cal: calibration.Calibration) -> dict[str, float]:
    values = {}
    for key, lo, hi in SPACES[controller]:
        if "@" in key:
            sec, which = key.split("@")
            v = float(cal[sec][f"fuzzy_{which}_peaks"][1])
        else:
            sec, name = key.split(".")
            v = float(cal[sec][name])
        values[key] = min(hi, max(lo, v))
    return values


def objective(controller: str, values: dict[str, float], seeds=TUNE_SEEDS) -> float:
    """J = RMS + 0.25 MAX (deg) on the tuning scenario, averaged over the seeds."""
    scenario = scenarios.get("tune")
    js = []
    for seed in seeds:
        try:
            run, _ = simulate(controller, scenario, seed=seed, ecu_set=overrides(values))
        except ValueError:
            return 1e3                      # an invalid point of the space (e.g. k2 too small)
        s = score(run)
        j = s.rms_deg + 0.25 * s.max_deg
        js.append(j if math.isfinite(j) else 1e3)
    return float(np.mean(js))


QUANTILES = ("median", "p95")


def sweep_objective(controller: str, values: dict[str, float], n: int = 20, quantile: str = "median",
                    seed: int = 101, scenario: str = "tune") -> float:
    """The median or p95 of J = RMS + 0.25 MAX (deg) over sweep samples 0..n-1 (fast path)."""
    from bench.sweep import make_tasks, run_task

    if quantile not in QUANTILES:
        raise ValueError(f"quantile must be one of {', '.join(QUANTILES)}, got {quantile!r}")
    try:
        ecu_set = overrides(values)
        calibration.load(overrides=ecu_set)
        records = []
        for task in make_tasks(n, seed, [controller], [scenario], n, ecu_set=ecu_set):
            records += run_task(task)
    except ValueError:
        return 1e3                          # an invalid point of the space (e.g. k2 too small)
    js = np.array([r["J_deg"] if math.isfinite(r["J_deg"]) else 1e3 for r in records])
    return float(np.median(js) if quantile == "median" else np.percentile(js, 95))


@dataclass
class TuneResult:
    controller: str
    start: dict
    start_j: float
    best: dict
    best_j: float
    evaluations: int
    wall_s: float


def tune(controller: str, budget: int = 80, cal: calibration.Calibration | None = None,
         evaluate: Callable[[str, dict], float] | None = None) -> TuneResult:
    """Tune ``controller``; ``evaluate(controller, values)`` replaces :func:`objective` if given."""
    cal = cal or calibration.load()
    evaluate = evaluate or objective
    space = SPACES[controller]
    keys = [k for k, _, _ in space]
    lo = np.log([b[1] for b in space])
    hi = np.log([b[2] for b in space])
    start = current_values(controller, cal)
    x0 = np.log([start[k] for k in keys])
    cache: dict[tuple, float] = {}
    t0 = time.perf_counter()

    def f(x):
        x = np.clip(x, lo, hi)
        key = tuple(np.round(x, 9))
        if key not in cache:
            cache[key] = evaluate(controller, dict(zip(keys, np.exp(x))))
        return cache[key]

    start_j = f(x0)
    # initial simplex: each parameter 30 % up (down where that leaves the bounds)
    simplex = [x0]
    for i in range(len(x0)):
        x = x0.copy()
        x[i] = x[i] + math.log(1.3) if x[i] + math.log(1.3) <= hi[i] else x[i] - math.log(1.3)
        simplex.append(x)
    res = minimize(f, x0, method="Nelder-Mead", bounds=list(zip(lo, hi)),
                   options={"maxfev": budget - 1, "initial_simplex": np.array(simplex),
                            "xatol": 1e-3, "fatol": 1e-4})
    best_x = min(cache, key=cache.get)
    best = dict(zip(keys, np.exp(np.array(best_x))))
    return TuneResult(controller, start, start_j, best, cache[best_x], len(cache),
                      time.perf_counter() - t0)


def _tune_one(args):
    return tune(*args)


def run(controllers: list[str], budget: int, out: str, jobs: int, sweep: dict | None = None) -> list[TuneResult]:
    """Tune and write the calibration. ``sweep``: the keyword arguments of
    :func:`sweep_objective` (n, quantile, seed, scenario) to tune for a sweep's quantile."""
    cal = calibration.load()
    evaluate = None
    if sweep:
        from bench import fastpath

        fastpath.warm_up()                  # compiled once here; the forked workers inherit it
        evaluate = partial(sweep_objective, **sweep)
        what = (f"the {sweep['quantile']} of J = RMS + 0.25 MAX over {sweep['n']} sweep variants "
                f"(seed {sweep['seed']}, scenario '{sweep['scenario']}', fast path)")
    else:
        what = f"scenario 'tune', seeds {TUNE_SEEDS}, J = RMS + 0.25 MAX"
    print(f"tuning {', '.join(controllers)}: {what}, bounded Nelder-Mead, {budget} evaluations each")
    with ProcessPoolExecutor(max_workers=max(1, jobs)) as pool:
        results = list(pool.map(_tune_one, [(c, budget, cal) + ((evaluate,) if evaluate else ())
                                            for c in controllers]))
    lines = []
    for r in results:
        print(f"{r.controller}: J {r.start_j:.4f} -> {r.best_j:.4f} deg in {r.evaluations} evaluations "
              f"({r.wall_s:.0f} s)")
        for k in r.best:
            print(f"    {k:<36} {r.start[k]:>10.4g} -> {r.best[k]:.4g}")
        for key, text in overrides(r.best).items():
            sec, name = key.split(".", 1)
            value = [float(v) for v in text.split(",")] if "," in text else float(text)
            cal[sec][name] = value
        lines.append(f"# {r.controller}: J {r.start_j:.4f} -> {r.best_j:.4f} deg ({r.evaluations} evaluations)")
    if sweep:
        header = ("# ETC ECU calibration written by `etc-bench tune --sweep` (bench/tune.py): objective\n"
                  f"# {what},\n# bounded Nelder-Mead, {budget} evaluations per controller.\n"
                  + "\n".join(lines) + "\n\n")
    else:
        header = ("# ETC ECU calibration written by `etc-bench tune` (bench/tune.py): scenario 'tune', "
                  f"seeds {TUNE_SEEDS},\n# J = RMS + 0.25 MAX, bounded Nelder-Mead, {budget} evaluations per controller.\n"
                  + "\n".join(lines) + "\n\n")
    Path(out).write_text(header + calibration.dump(cal))
    print(f"calibration written to {out} (use: ecu --calibration {out})")
    return results


def add_parser(sub) -> None:
    from ecu.controllers import CONTROLLERS

    p = sub.add_parser("tune", help="tune controllers with the one fair procedure; writes a calibration file")
    p.add_argument("--controllers", default=",".join(CONTROLLERS), help="comma-separated (default: all six)")
    p.add_argument("--budget", type=int, default=80, help="objective evaluations per controller (default 80)")
    p.add_argument("--jobs", type=int, default=2, help="controllers tuned in parallel (default 2)")
    p.add_argument("--out", default="tuned-calibration.toml", metavar="FILE")
    p.add_argument("--sweep", type=int, default=0, metavar="N",
                   help="tune for a quantile of J over N sweep variants instead (fast path; default off)")
    p.add_argument("--quantile", default="median", choices=QUANTILES, help="with --sweep: median or p95")
    p.add_argument("--sweep-seed", type=int, default=101, metavar="S", help="with --sweep: the variants' seed")
    p.add_argument("--sweep-scenario", default="tune", metavar="NAME", help="with --sweep: default 'tune'")
    p.set_defaults(func=_cmd)


def _cmd(args) -> int:
    from dbc.bus import UsageError

    names = [c.strip() for c in args.controllers.split(",") if c.strip()]
    unknown = [c for c in names if c not in SPACES]
    if unknown:
        raise UsageError(f"unknown controller(s) {', '.join(unknown)} (choose from {', '.join(SPACES)})")
    if args.budget < 6:
        raise UsageError("--budget must be at least 6 evaluations")
    sweep = None
    if getattr(args, "sweep", 0):
        from bench.sweep import SWEEP_TESTS

        if args.sweep < 1 or args.sweep_scenario not in SWEEP_TESTS:
            raise UsageError(f"--sweep needs N >= 1 and --sweep-scenario one of {', '.join(SWEEP_TESTS)}")
        sweep = {"n": args.sweep, "quantile": args.quantile, "seed": args.sweep_seed,
                 "scenario": args.sweep_scenario}
    run(names, args.budget, args.out, args.jobs, sweep)
    return 0
