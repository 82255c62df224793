"""``etc-bench tune``: the one tuning procedure every controller gets (paper section 4.1: all
comparison controllers were tuned "through intensive testing"; here, with the same budget).

Procedure, identical for all six:

* scenarios: ``tune`` (plant/scenarios.py), neither test 1 nor test 2, and ``step``;
* noise: the default (bimodal, 1 deg RMS), seeds 101 and 102 (the benchmark runs seed 0);
* objective, in degrees::

      J = mean over the seeds of (RMS + 0.25 MAX) on 'tune'
          + 0.25 * max(0, response / limit - 1) on 'step'

  (scoring as in bench/metrics.py; response is the lag at 90 % of the 20 -> 50 deg step,
  limit the time-optimal one, bench.scoring.response_limits): accuracy on tracking plus a
  quarter of a degree for every time-optimal response time the step takes beyond the
  time-optimal, since a throttle must also follow a driver's tip-in;
* search space (:data:`SPACES`), bounded and searched in log scale: four parameters for the
  fixed-gain laws (pid, bc), six for the self-tuning ones, whose fuzzy output sets are searched
  by their PS peak and their PB/PS ratio (PM the geometric mean): a ratio near 1 is the paper's
  Remark 4 design (k1 in [45, 50], k2 in [65, 70], fixed in effect), a large one lets the gains
  rise with the error as section 3.2 intends. k1 >= 20 is Remark 4's floor (b = min(2 k1, ...)
  >= 40);
* optimiser: scipy's bounded Nelder-Mead from the calibration's current values, restarted from
  the best point whenever it converges, until the same budget of objective evaluations is spent
  for every controller (default 400);
* plant: the ``nominal`` model (plant.units, :data:`TUNE_PLANT`), never the bench unit the
  benchmark is scored on (``--plant bench``, the default of every run): tuning never sees the
  unit it is evaluated on, so the benchmark's scores are out of sample for the plant and the
  seeds, and for the scenarios test 1 and test 2 (the 20 -> 50 deg ``step`` it tunes on is also
  the ``--tests step`` of etc-bench: that one is out of sample for the plant and the seed only);
* runs: on the compiled fast path (bench.fastpath, the node code's maths, equal to
  bench.inprocess and so to the bus runs), falling back to bench.inprocess where a run leaves
  the fast path's scope.

The result is a calibration file that ``ecu --calibration FILE`` loads.

Tuning for a production spread (``--sweep N --quantile median|p95``): the objective becomes
the median or the 95th percentile of J over a fixed set of N plant variants (bench.variants:
samples 0..N-1 of the sweep seed ``--sweep-seed``, default 101, so the set differs from the
evaluation sweeps' default seed 0), each run once on the scenario ``--sweep-scenario``
(default ``tune``: neither test 1 nor test 2, as above) with its own noise model, level and
seed, on the compiled fast path of bench.sweep (the node code's maths). The variants are their
own plants (the nominal model x the production spread, bench.variants), none of them the
bench unit (a frozen draw of another seed, plant/units/bench.toml). Same search space, bounded
Nelder-Mead and evaluation budget; the calibration file is written the same way.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from functools import partial
from typing import Callable, Mapping

import numpy as np
from scipy.optimize import minimize

from bench.inprocess import simulate
from bench.metrics import score
from bench.names import QUANTILES
from bench.pools import process_pool
from dbc.cli import write_file
from ecu import calibration
from plant import scenarios

TUNE_SEEDS = (101, 102)
#: The plant :func:`objective` runs on: the ECU's nominal model, explicitly, never the default
#: bench unit (plant.units.DEFAULT_PLANT) that the benchmark evaluates on.
TUNE_PLANT = "nominal"
STEP_WEIGHT = 0.25      # deg per time-optimal response time beyond the time-optimal

#: Per controller: (key, lower bound, upper bound). ``SECTION.KEY`` is a calibration value;
#: ``SECTION@k1`` / ``SECTION@k2`` the PS peak of a fuzzy output and ``SECTION@k1/ratio`` its PB/PS
#: ratio; ``SECTION@kp_pct/ratio`` the PB/PS ratio of a fuzzy PID schedule around 100 %.
def _self_tuning(sec: str, filter_key: str | None) -> list[tuple[str, float, float]]:
    """The space of a self-tuning backstepping controller: the fuzzy output sets (PS peak and
    PB/PS ratio of k1 and k2), the fuzzy input ranges (the universes of e1 and e1' in Tables
    2-3), the filter's noise PSD (or the raw differentiator's cut-off) and the friction band."""
    space = [(f"{sec}@k1", 20.0, 300.0), (f"{sec}@k1/ratio", 1.05, 20.0), (f"{sec}@k2", 21.0, 500.0),
             (f"{sec}@k2/ratio", 1.05, 20.0),
             (f"{sec}.fuzzy_e1_range_deg", 0.2, 20.0), (f"{sec}.fuzzy_de1_range_deg_s", 10.0, 2000.0)]
    space.append((filter_key, 1.0, 1e5) if filter_key else (f"{sec}.velocity_filter_hz", 5.0, 200.0))
    space.append((f"{sec}.friction_band_rad_s", 0.005, 2.0))
    return space


#: Per controller: (key, lower bound, upper bound). ``SECTION.KEY`` is a calibration value;
#: ``SECTION@k1`` / ``SECTION@k2`` the PS peak of a fuzzy output and ``SECTION@k1/ratio`` its PB/PS
#: ratio; ``SECTION@kp_pct/ratio`` the PB/PS ratio of a fuzzy PID schedule around 100 %.
#: Every parameter the paper leaves free is here but the boundary layer of the detent sign
#: (``detent_band_deg``, 0.5 deg: a smoothing of the printed sgn, not a design parameter) and
#: the KLF's grid (``N``, ``cell_width_deg``: set by the rule of ecu/estimation/klf.py from accel_psd).
#: sbcklf-ma's disturbance observer (``klf-ma.disturbance_psd``, not the paper's) is not
#: either: the plant tuned on is the model itself, where the observer has nothing to find and
#: only passes noise (the tuned J rises with its PSD), so this tuning would switch it off; it
#: is a design choice for units that are not the model (ecu/estimation/klf.py, "Calibration"; README,
#: "What to expect").
SPACES: dict[str, list[tuple[str, float, float]]] = {
    "pid": [("pid.kp", 5.0, 3000.0), ("pid.ki", 10.0, 100000.0), ("pid.kd", 0.01, 3.0),
            ("pid.derivative_filter_hz", 5.0, 200.0)],
    "fuzzy-pid-ff": [("fuzzy-pid-ff.kp", 5.0, 3000.0), ("fuzzy-pid-ff.ki", 10.0, 100000.0),
                     ("fuzzy-pid-ff.kd", 0.01, 3.0), ("fuzzy-pid-ff.derivative_filter_hz", 5.0, 200.0),
                     ("fuzzy-pid-ff@kp_pct/ratio", 1.05, 20.0), ("fuzzy-pid-ff@kid_pct/ratio", 1.05, 20.0),
                     ("fuzzy-pid-ff.friction_sign_gain", 1.0, 1000.0),
                     ("fuzzy-pid-ff.friction_band_rad_s", 0.005, 2.0)],
    "bc": [("bc.k1", 20.0, 300.0), ("bc.k2", 20.0, 500.0), ("bc.velocity_filter_hz", 5.0, 200.0),
           ("bc.friction_band_rad_s", 0.005, 2.0)],
    "stbc": _self_tuning("stbc", None),
    "kf-stbc": _self_tuning("kf-stbc", "kf.accel_psd"),
    "sbcklf": _self_tuning("sbcklf", "klf.accel_psd"),
    "sbcklf-ma": _self_tuning("sbcklf-ma", "klf-ma.accel_psd"),
}


def _fmt(peaks) -> str:
    return ",".join(f"{p:.6g}" for p in peaks)


def overrides(values: dict[str, float]) -> dict[str, str]:
    """Calibration overrides (``SECTION.KEY`` -> text) for a point of a search space."""
    out = {}
    for key, v in values.items():
        if "@" not in key:
            out[key] = f"{v:.6g}"
            continue
        sec, what = key.split("@")
        if what.endswith("_pct/ratio"):             # a fuzzy PID schedule: PS, 100 %, PB
            root = math.sqrt(v)
            out[f"{sec}.fuzzy_{what.removesuffix('/ratio')}"] = _fmt((100.0 / root, 100.0, 100.0 * root))
        elif not what.endswith("/ratio"):            # a fuzzy gain: PS and PB/PS
            ratio = values.get(f"{key}/ratio", 1.0 / 0.95 * 1.05)
            out[f"{sec}.fuzzy_{what}_peaks"] = _fmt((v, v * math.sqrt(ratio), v * ratio))
    return out


def current_values(controller: str, cal: calibration.Calibration) -> dict[str, float]:
    values = {}
    for key, lo, hi in SPACES[controller]:
        if "@" in key:
            sec, what = key.split("@")
            if what.endswith("_pct/ratio"):
                peaks = cal[sec][f"fuzzy_{what.removesuffix('/ratio')}"]
                v = float(peaks[2]) / float(peaks[0])
            elif what.endswith("/ratio"):
                peaks = cal[sec][f"fuzzy_{what.removesuffix('/ratio')}_peaks"]
                v = float(peaks[2]) / float(peaks[0])
            else:
                v = float(cal[sec][f"fuzzy_{what}_peaks"][0])
        else:
            sec, name = key.split(".")
            v = float(cal[sec][name])
        values[key] = min(hi, max(lo, v))
    return values


def _run(controller: str, scenario, seed: int, ecu_set: dict):
    """One tuning run, on :data:`TUNE_PLANT` (never the bench unit)."""
    from bench.fastpath import UnsupportedRun, simulate_fast

    try:
        return simulate_fast(controller, scenario, seed=seed, ecu_set=ecu_set, plant=TUNE_PLANT)[0]
    except UnsupportedRun:
        return simulate(controller, scenario, seed=seed, ecu_set=ecu_set, plant=TUNE_PLANT)[0]


def objective(controller: str, values: dict[str, float], seeds=TUNE_SEEDS,
              held: Mapping[str, str] | None = None) -> float:
    """J of the module docstring (deg): tracking on 'tune' plus the step's excess response time,
    on the plant :data:`TUNE_PLANT` (the nominal model, not the bench unit), with the settings
    ``held`` (``SECTION.KEY`` -> text, ``--ecu-set``) under the searched ``values``."""
    from bench.scoring import response_limits
    from plant import units

    ecu_set = {**(held or {}), **overrides(values)}
    try:
        calibration.load(overrides=ecu_set)
        js = []
        for seed in seeds:
            s = score(_run(controller, scenarios.get("tune"), seed, ecu_set))
            j = s.rms_deg + 0.25 * s.max_deg
            js.append(j if math.isfinite(j) else 1e3)
        step = score(_run(controller, scenarios.get("step"), seeds[0], ecu_set))
    except ValueError:
        return 1e3                      # an invalid point of the space
    limits = response_limits(step, units.load(TUNE_PLANT).params)
    if not limits or not math.isfinite(step.response_s):
        return 1e3
    ratio = step.response_s / max(float(np.median(limits)), 1e-3)
    return float(np.mean(js)) + STEP_WEIGHT * max(0.0, ratio - 1.0)


def sweep_objective(controller: str, values: dict[str, float], n: int = 20, quantile: str = "median",
                    seed: int = 101, scenario: str = "tune", held: Mapping[str, str] | None = None) -> float:
    """The median or p95 of J = RMS + 0.25 MAX (deg) over sweep samples 0..n-1 (fast path),
    with the settings ``held`` under the searched ``values`` as in :func:`objective`."""
    from bench.sweep import make_tasks, run_task

    if quantile not in QUANTILES:
        raise ValueError(f"quantile must be one of {', '.join(QUANTILES)}, got {quantile!r}")
    try:
        ecu_set = {**(held or {}), **overrides(values)}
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


def tune(controller: str, budget: int = 400, cal: calibration.Calibration | None = None,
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
        # rounded to 1e-9 for the cache, and clipped again: a point on a bound must not round
        # past it (the restarts below start from these keys, and scipy warns outside the box)
        key = tuple(np.clip(np.round(x, 9), lo, hi))
        if key not in cache:
            cache[key] = evaluate(controller, dict(zip(keys, np.exp(x))))
        return cache[key]

    start_j = f(x0)

    def simplex_at(x0: np.ndarray, step: float) -> np.ndarray:
        """Each parameter a factor ``step`` up (down where that leaves the bounds)."""
        points = [x0]
        for i in range(len(x0)):
            x = x0.copy()
            x[i] = x[i] + math.log(step) if x[i] + math.log(step) <= hi[i] else x[i] - math.log(step)
            points.append(x)
        return np.array(points)

    # Nelder-Mead, restarted from the best point with a fresh simplex (factor 1.3, then wider
    # and narrower in turn) whenever it converges, until the budget is spent: every controller
    # uses its whole budget (scipy counts the restart's first vertex, the best point, which is
    # cached: one evaluation more for it, or the last one of the budget was never made)
    steps = (1.3, 2.0, 1.1)
    restart = 0
    while len(cache) < budget:
        best_x = np.array(min(cache, key=cache.get))
        left = budget - len(cache)
        evals_before = len(cache)
        minimize(f, best_x, method="Nelder-Mead", bounds=list(zip(lo, hi)),
                 options={"maxfev": left + 1, "initial_simplex": simplex_at(best_x, steps[restart % 3]),
                          "xatol": 1e-3, "fatol": 1e-4})
        restart += 1
        if len(cache) == evals_before:      # nothing new to evaluate (all points cached)
            break
    best_x = min(cache, key=cache.get)
    best = dict(zip(keys, np.exp(np.array(best_x))))
    return TuneResult(controller, start, start_j, best, cache[best_x], len(cache),
                      time.perf_counter() - t0)


def _tune_one(args):
    return tune(*args)


def run(controllers: list[str], budget: int, out: str, jobs: int, sweep: dict | None = None,
        held: Mapping[str, str] | None = None) -> list[TuneResult]:
    """Tune and write the calibration. ``sweep``: the keyword arguments of
    :func:`sweep_objective` (n, quantile, seed, scenario) to tune for a sweep's quantile.
    ``held``: settings (``SECTION.KEY`` -> text, ``--ecu-set``) applied to the packaged
    calibration before tuning: held in every evaluation unless searched (a searched one is the
    search's start), and written into the file."""
    held = dict(held or {})
    cal = calibration.load(overrides=held)
    if sweep:
        from bench import fastpath

        fastpath.warm_up("etc-bench tune")  # compiled once here; the forked workers inherit it
        evaluate = partial(sweep_objective, **sweep, held=held)
        what = (f"the {sweep['quantile']} of J = RMS + 0.25 MAX over {sweep['n']} sweep variants "
                f"(seed {sweep['seed']}, scenario '{sweep['scenario']}', fast path)")
    else:
        from bench import runner

        runner.compile_node_kernels()       # for the in-process runs; the forked workers inherit them
        evaluate = partial(objective, held=held)
        what = (f"scenarios 'tune' and 'step', seeds {TUNE_SEEDS}, "
                f"J = RMS + 0.25 MAX + {STEP_WEIGHT} (step response / time-optimal - 1)")
    print(f"tuning {', '.join(controllers)}: {what}, bounded Nelder-Mead, {budget} evaluations each")
    with process_pool(min(jobs, len(controllers))) as pool:     # (a fork pool starts every worker at once)
        results = list(pool.map(_tune_one, [(c, budget, cal, evaluate) for c in controllers]))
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
    if held:
        lines.append("# with " + ", ".join(f"--ecu-set {k}={v}" for k, v in held.items()))
    if sweep:
        header = ("# ETC ECU calibration written by `etc-bench tune --sweep` (bench/tune.py): objective\n"
                  f"# {what},\n# bounded Nelder-Mead, {budget} evaluations per controller.\n"
                  + "\n".join(lines) + "\n\n")
    else:
        header = ("# ETC ECU calibration written by `etc-bench tune` (bench/tune.py): scenario 'tune', "
                  f"seeds {TUNE_SEEDS},\n# J = RMS + 0.25 MAX on tune + {STEP_WEIGHT} (step response / time-optimal - 1), bounded Nelder-Mead, {budget} evaluations per controller.\n"
                  + "\n".join(lines) + "\n\n")
    write_file(out, header + calibration.dump(cal))
    print(f"calibration written to {out} (use: ecu --calibration {out})")
    return results

