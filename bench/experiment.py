"""The paper's experiment over the CAN bus: ``etc-bench`` with no arguments.

Every chosen controller runs every chosen test with the plant and the ECU as two OS processes on
their own bus (a fresh udp_multicast group per run, hop_limit 0, unless bus arguments are given),
in lockstep by default. Each run's bus log is written to ``OUT/logs/`` and scored from the log
alone (bench.logs, bench.metrics). The output folder gets ``results.json`` (one object per run),
the figures (bench.plots) and the tables are printed with the paper's figures beside ours.

Speed: each run's lockstep speed (simulated seconds per wall second, from the plant's own
count) is printed with the speed of the same run simulated in one process without a bus
(bench.inprocess), measured on the run's first ``INPROCESS_S`` seconds; the in-process slice
must also equal the bus run step for step, which the record states.
"""

from __future__ import annotations

import dataclasses
import json
import re
import sys
import time
from concurrent.futures import as_completed
from pathlib import Path

import numpy as np

from bench import report, runner
from bench.logs import read_log
from bench.names import EXPERIMENT_TESTS as TESTS
from dbc.cli import UsageError, check_count, parse_assignments, parse_names, write_file
from plant import scenarios, units
from plant.params import ThrottleParams

INPROCESS_S = 1.0


def _speed_from_report(text: str) -> float:
    m = re.search(r"([\d.]+) s simulated in ([\d.]+) s wall", text)
    return float(m.group(1)) / float(m.group(2)) if m and float(m.group(2)) > 0 else float("nan")


def record_of(spec: runner.RunSpec, result: runner.RunResult, params: ThrottleParams, test: str) -> tuple[dict, object]:
    from bench.scoring import score_record

    run = read_log(result.log)
    if len(run) == 0:
        raise UsageError(f"{result.log}: no control steps recorded")
    rec = {"controller": spec.controller, "test": test, "seed": spec.seed, "noise": spec.noise,
           "noise_level_deg": spec.noise_level_deg}
    rec.update(score_record(run, params))
    if test != "step":
        rec.pop("settled_max_deg", None)
    rec.update({"wall_s": result.wall_s, "speed_x": _speed_from_report(result.plant_report), "mode": spec.mode,
                "plant": spec.plant, "plant_set": list(spec.plant_set), "log": str(result.log)})
    return rec, run


def inprocess_check(spec: runner.RunSpec, run, plant_set: dict) -> tuple[float, bool]:
    """Speed of the same run in one process on its first seconds, and whether it matches."""
    from bench.inprocess import simulate

    scenario = dataclasses.replace(scenarios.get(spec.scenario), duration_s=INPROCESS_S)
    ref, wall = simulate(spec.controller, scenario, seed=spec.seed, noise=spec.noise,
                         noise_rms_deg=spec.noise_level_deg, plant_set=plant_set, plant=spec.plant)
    n = min(len(ref), len(run))
    same = n > 0 and bool(np.array_equal(ref.true_deg[:n], run.true_deg[:n])
                          and np.array_equal(ref.duty_pct[:n], run.duty_pct[:n]))
    return INPROCESS_S / wall, same


def run_experiment(args) -> int:
    start = time.perf_counter()
    from ecu.control.registry import CONTROLLERS
    controllers = parse_names(args.controllers, CONTROLLERS, "controller")
    tests = parse_names(args.tests, TESTS, "test")
    plant_set = parse_assignments(args.plant_set, "--plant-set")
    plant = getattr(args, "plant", units.DEFAULT_PLANT)
    try:
        params = units.load(plant).params.with_overrides(plant_set)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    out = Path(args.out)
    logs = out / "logs"
    bus_args = args.bus_args
    check_count(args.jobs, "--jobs")
    jobs = args.jobs
    if bus_args is not None and jobs > 1:
        print("etc-bench: explicit bus arguments: runs share that bus, so they run one at a time", file=sys.stderr)
        jobs = 1
    scenario_of = {t: (f"{t}-quick" if args.quick and t not in ("step", "close") else t) for t in tests}
    specs = [(runner.RunSpec(controller=c, scenario=scenario_of[t], seed=args.seed, noise=args.noise,
                             noise_level_deg=args.noise_level, mode=args.mode, plant=plant,
                             plant_set=list(args.plant_set),
                             bus_args=bus_args, bus_options=list(getattr(args, "bus_options", [])),
                             log_format=getattr(args, "log_format", "blf")), t)
             for t in tests for c in controllers]
    runner.check(specs[0][0])               # the noise the plant will refuse (every run has the same)
    if args.json:
        _check_json_path(Path(args.json), out, logs, specs)
    print(f"etc-bench: {len(specs)} runs ({', '.join(controllers)} x {', '.join(scenario_of[t] for t in tests)}), "
          f"{args.mode}, plant {plant}, noise {args.noise} {args.noise_level:g} deg RMS, seed {args.seed}, {jobs} at a time, "
          f"logs in {logs}/", file=sys.stderr)
    # the heavy imports after the arguments are known good (a typo is a quick one-line error)
    from tqdm import tqdm

    from bench import plots

    runner.compile_node_kernels(params)

    records, runs, failures = [], {}, []
    with runner.run_pool(jobs) as pool, \
            tqdm(total=len(specs), unit="run", file=sys.stderr, disable=args.no_progress) as bar:
        futures = {pool.submit(runner.run, spec, logs): (spec, test) for spec, test in specs}
        for fut in as_completed(futures):
            spec, test = futures[fut]
            try:
                rec, run = record_of(spec, fut.result(), params, scenario_of[test])
            except UsageError as exc:
                failures.append(str(exc))
                bar.write(f"etc-bench: error: {exc}", file=sys.stderr)
            else:
                # the run's figure is drawn now, while the other runs are still going (it fills
                # the core the last runs leave idle)
                plots.run_figure(rec, run, _run_figure_path(out, rec))
                records.append(rec)
                runs[(rec["controller"], rec["test"])] = run
                bar.set_postfix_str(f"{spec.controller} {scenario_of[test]}: RMS {rec['rms_deg']:.3f} deg")
            bar.update()
    if args.mode == "lockstep":
        # after the bus runs, one at a time: the in-process speed is measured on a quiet machine
        for rec in records:
            spec = next(s for s, t in specs if s.controller == rec["controller"] and scenario_of[t] == rec["test"])
            rec["inprocess_speed_x"], rec["matches_inprocess"] = inprocess_check(
                spec, runs[(rec["controller"], rec["test"])], plant_set)
            rec["bus_to_inprocess_speed"] = rec["speed_x"] / rec["inprocess_speed_x"]
    for table in (report.test1_table(records), report.test2_table(records), report.step_table(records),
                  report.close_table(records)):
        if table:
            print(table)
            print()
    if records:
        print(report.ranking(records))
        print()
        print(report.goals(records))
        print()
    if not records:                           # nothing to write: an earlier results.json stays
        print(f"etc-bench: error: all {len(specs)} runs failed; nothing written to {out}", file=sys.stderr)
        return 1
    figures = _figures(records, runs, out, args)
    _speed_table(records)
    out.mkdir(parents=True, exist_ok=True)
    results_path = Path(args.json) if args.json else out / "results.json"
    write_file(results_path, json.dumps(report.sanitize(records), indent=2) + "\n")
    wall = time.perf_counter() - start
    print(f"results: {results_path}; figures: {', '.join(str(f) for f in figures)}")
    print(f"wall time {wall:.1f} s for {len(records)} runs")
    if failures:
        print(f"etc-bench: error: {len(failures)} of {len(specs)} runs failed", file=sys.stderr)
        return 1
    return 0


def _check_json_path(path: Path, out: Path, logs: Path, specs) -> None:
    """--json must not name a file the experiment writes itself: a run's bus log (or an .mf4
    log's spool) would be written over by the results, a figure would write over them."""
    mine = {}
    for spec, test in specs:
        log = logs / f"{spec.label}.{spec.log_format}"
        mine[log] = mine[Path(f"{log}.blf")] = f"the bus log of {spec.label}"
        mine[out / f"{spec.controller}-{test}.png"] = "a figure of the experiment"
    for name in ("fuzzy-surfaces.png", "noise-density.png", "overview.png"):
        mine[out / name] = "a figure of the experiment"
    what = {p.resolve(): w for p, w in mine.items()}.get(path.resolve())
    if what is not None:
        raise UsageError(f"--json {path}: is {what} (written by the experiment too)")


def _run_figure_path(out: Path, rec: dict) -> Path:
    return out / f"{rec['controller']}-{rec['test']}.png"


def _figures(records, runs, out: Path, args) -> list[Path]:
    from bench import plots
    from ecu import calibration
    from plant.noise import make_noise

    figs = [_run_figure_path(out, rec) for rec in report._sorted(records)]    # drawn as each run ended
    path = out / "fuzzy-surfaces.png"
    plots.fuzzy_surfaces(calibration.load(), path)
    figs.append(path)
    raw = [run.raw_deg - run.true_deg for run in runs.values()]
    if raw:
        path = out / "noise-density.png"
        plots.noise_density(np.concatenate(raw), make_noise(args.noise, args.noise_level), path)
        figs.append(path)
    path = out / "overview.png"
    if plots.overview(records, path):         # (not drawn for --tests step,close: not listed either)
        figs.append(path)
    return figs


def _speed_table(records) -> None:
    if not records:
        return
    print("lockstep speed (simulated s per wall s): over the bus | in one process without a bus | ratio")
    for rec in report._sorted(records):
        inproc = rec.get("inprocess_speed_x", float("nan"))
        same = rec.get("matches_inprocess")
        print(f"  {rec['controller']:<13} {rec['test']:<12} {rec['speed_x']:6.2f}x | {inproc:6.2f}x | "
              f"{rec['speed_x'] / inproc if inproc == inproc else float('nan'):5.2f}"
              + ("" if same is None else ("  (identical step for step)" if same else "  (DIFFERS from the bus run)")))
    print()

