"""``etc-bench sweep``: Monte Carlo robustness of the six controllers over plant variants.

N plant variants (bench.variants: Table 1 spread, temperature, backlash, stiction, supply,
noise model and level, run seed, TPS end-of-line errors and coloured noise; sample i depends
only on the sweep seed and i) are run with
every chosen controller on every chosen test (test 1 and test 2 by default) and scored with
bench.metrics' RMS, MAX, SSEB and TEB. The runs are bench.inprocess's lockstep runs on the
compiled fast path (bench.fastpath: the node code's maths, equal to it bit for bit on the
checked samples); a run that would take a safety-monitor branch the fast path lacks is rerun
on the scalar path (``path: "scalar"`` in its record).

Execution: tasks of ``--batch`` samples each, on a local process pool (``--jobs``, default
the CPU count) or, with ``--dask ADDRESS``, on an existing Dask distributed scheduler; the
same task function either way, results streamed as they finish (tqdm). A broken local pool
(a killed worker) is rebuilt and its unfinished tasks resubmitted, up to ``--retries`` times;
on Dask, tasks are submitted with ``retries=`` and the scheduler reschedules the tasks of a
lost worker. Records are sorted by (sample, test, controller), so two executors give the
same list. Dask workers need this project installed (they import bench.sweep to run a task);
the compiled kernels are cached by numba beside the sources, so a worker whose installation
has no cache yet compiles them once (about 15-30 s) on its first task.

Outputs (``--out DIR``): ``sweep.json`` (or ``--json FILE``): one record per run; the table
per controller and test (median, p95 and worst of RMS, MAX, SSEB; the fraction of variants
meeting the paper's SBCKLF figures), also in ``table.txt``; box plots ``box-<test>.png``; the
worst sample per controller and test as an ``etc-bench run`` command (``worst.sh``,
``worst.json``). ``--over-bus K`` reruns K samples over the bus (bench/sweep_checks.py),
``--bench`` measures runs per second on 1 and 2 workers instead of sweeping.
"""

from __future__ import annotations

import dataclasses
import json
import math
import multiprocessing
import os
import signal
import sys
import time
import uuid
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Iterator

from bench.paper import with_protocol
from bench.report import sanitize
from bench.variants import BASE_PLANT, VariantSpace, draw
from ecu import calibration

TESTS = ("test1", "test2")
SWEEP_TESTS = ("test1", "test2", "tune", "step", "test1-quick", "test2-quick")
#: The paper's SBCKLF figures (Table 4, Table 5) a variant is held against, per test.
PAPER_SBCKLF = {"test1": {"rms_deg": 0.4108, "max_deg": 1.7446, "sseb_deg": 0.9},
                "test2": {"rms_deg": 0.5158, "max_deg": 2.3497}}
J_MAX_WEIGHT = 0.25          # J = RMS + 0.25 MAX (bench/tune.py's objective)


@dataclass(frozen=True)
class SweepTask:
    """One unit of work: some samples, every controller and test on each (picklable)."""

    seed: int
    indices: tuple[int, ...]
    controllers: tuple[str, ...]
    tests: tuple[str, ...]
    space: VariantSpace = VariantSpace()
    duration_s: float | None = None
    ecu_set: tuple[tuple[str, str], ...] = ()
    #: Testing aid: the first task to find this file missing creates it and kills its own
    #: process (SIGKILL), to exercise the retry paths of both executors.
    crash_once: str | None = None


def scenario_for(test: str, duration_s: float | None = None):
    from plant import scenarios

    sc = scenarios.get(test)
    return dataclasses.replace(sc, duration_s=duration_s) if duration_s else sc


def meets_paper(test: str, rms: float, mx: float, sseb: float) -> bool | None:
    """Whether a run is at least as good as the paper's SBCKLF on every figure it gives."""
    ref = PAPER_SBCKLF.get(test.removesuffix("-quick"))
    if ref is None:
        return None
    ok = rms <= ref["rms_deg"] and mx <= ref["max_deg"]
    if "sseb_deg" in ref:
        ok = ok and math.isfinite(sseb) and sseb <= ref["sseb_deg"]
    return bool(ok)


def _maybe_crash(flag: str) -> None:
    try:
        fd = os.open(flag, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
    except FileExistsError:
        return
    os.close(fd)
    os.kill(os.getpid(), signal.SIGKILL)


def run_task(task: SweepTask) -> list[dict]:
    """Run every (sample, test, controller) of the task; returns the records."""
    from bench import fastpath
    from bench.inprocess import simulate
    from bench.metrics import score

    if task.crash_once:
        _maybe_crash(task.crash_once)
    ecu_set = dict(task.ecu_set)
    cal = calibration.load(overrides=ecu_set)
    dt = float(cal["actuator"]["control_period_s"])
    compiled = {(c, test): fastpath.compiled_controller(c, with_protocol(c, test, ecu_set), dt)
                for c in task.controllers for test in task.tests}
    out = []
    for i in task.indices:
        v = draw(task.seed, i, task.space)
        params = v.params()
        for test in task.tests:
            sc = scenario_for(test, task.duration_s)
            inp = fastpath.prepare(sc, params, v.seed, v.noise, v.noise_level_deg, cal, dt, builtin=True)
            for c in task.controllers:
                run = fastpath.run_controller(compiled[c, test], inp, dt=dt)
                if run.flags:                       # a branch the compiled ECU lacks: scalar path
                    log, _ = simulate(c, sc, seed=v.seed, noise=v.noise, noise_rms_deg=v.noise_level_deg,
                                      plant=BASE_PLANT, plant_set=v.plant, ecu_set=ecu_set)
                    s = score(log)
                    rms, mx, sseb, teb = s.rms_deg, s.max_deg, s.sseb_deg, s.teb_deg
                    d_rms, d_max = s.demand.rms_deg, s.demand.max_deg
                    limp, path = int((log.state == 3).sum()), "scalar"
                    gave_up = bool(len(log) and log.state[-1] == 3)
                else:
                    q = fastpath.quick_score(inp.t, run.true_deg, inp.target_deg, inp.steady,
                                             inp.demand_deg, inp.demand_steady)
                    rms, mx, sseb, teb, d_rms, d_max = q
                    limp, path, gave_up = run.limp_steps, "compiled", run.limp_home
                rec = {"sample": i, "controller": c, "test": test, "rms_deg": rms, "max_deg": mx,
                       "sseb_deg": sseb, "teb_deg": teb, "J_deg": rms + J_MAX_WEIGHT * mx,
                       "demand_rms_deg": d_rms, "demand_max_deg": d_max,
                       "meets_paper_sbcklf": meets_paper(test, rms, mx, sseb), "limp_steps": limp,
                       "limp_home": gave_up, "path": path, "duration_s": sc.duration_s,
                       "plant": f"variant {task.seed}/{i}"}
                rec.update(v.record())
                out.append(rec)
    return out


def make_tasks(n: int, seed: int, controllers: Iterable[str], tests: Iterable[str], batch: int,
               space: VariantSpace = VariantSpace(), duration_s: float | None = None,
               ecu_set: dict | None = None, first: int = 0, crash_once: str | None = None) -> list[SweepTask]:
    """Samples first .. first + n - 1 cut into tasks of ``batch`` samples."""
    batch = max(1, int(batch))
    idx = list(range(first, first + n))
    es = tuple(sorted((ecu_set or {}).items()))
    return [SweepTask(seed, tuple(idx[k:k + batch]), tuple(controllers), tuple(tests), space,
                      duration_s, es, crash_once)
            for k in range(0, len(idx), batch)]


# --- executors --------------------------------------------------------------------------
def worker_context():
    """Workers fork from a clean server process that has imported the fast path once
    ("forkserver": no threads of this process are forked, startup is a fork, not an import)."""
    if "forkserver" not in multiprocessing.get_all_start_methods():
        return multiprocessing.get_context("spawn")      # e.g. Windows
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(["bench.sweep", "bench.fastpath"])
    return ctx


def iter_local(tasks: list[SweepTask], jobs: int, retries: int = 2,
               fn: Callable = run_task) -> Iterator[list[dict]]:
    """Results of ``tasks`` on a local process pool, as they finish. A pool broken by a dead
    worker is rebuilt and the unfinished tasks resubmitted (at most ``retries`` times)."""
    pending = list(range(len(tasks)))
    attempt = 0
    ctx = worker_context()
    while pending:
        done: set[int] = set()
        broken = False
        with ProcessPoolExecutor(max_workers=max(1, jobs), mp_context=ctx) as pool:
            futures = {pool.submit(fn, tasks[k]): k for k in pending}
            for fut in as_completed(futures):
                try:
                    result = fut.result()
                except BrokenProcessPool:
                    broken = True
                    continue
                done.add(futures[fut])
                yield result
        pending = [k for k in pending if k not in done]
        if pending:
            attempt += 1
            if attempt > retries or not broken:
                raise RuntimeError(f"{len(pending)} sweep task(s) failed after {attempt} attempt(s) "
                                   "(a worker process died each time)")
            print(f"etc-bench sweep: a worker died; resubmitting {len(pending)} task(s) "
                  f"(retry {attempt} of {retries})", file=sys.stderr)


def iter_dask(tasks: list[SweepTask], address, retries: int = 2,
              fn: Callable = run_task) -> Iterator[list[dict]]:
    """Results of ``tasks`` on the Dask scheduler at ``address``, as they finish."""
    from dbc.bus import UsageError

    try:
        from dask.distributed import Client
        from dask.distributed import as_completed as dask_completed
    except ImportError:
        raise UsageError("--dask needs dask.distributed: pip install 'etc-emulator[sweep]'") from None
    tag = uuid.uuid4().hex[:8]
    try:
        client = Client(address, set_as_default=False)
    except (OSError, ValueError) as exc:
        raise UsageError(f"cannot reach the Dask scheduler at {address}: {exc}") from None
    with client:
        futures = [client.submit(fn, t, retries=retries, pure=False, key=f"etc-sweep-{tag}-{k}")
                   for k, t in enumerate(tasks)]
        for fut in dask_completed(futures, loop=client.loop):
            yield fut.result()


def order_key(rec: dict) -> tuple:
    from bench.report import ORDER

    c = rec["controller"]
    t = rec["test"]
    return (rec["sample"], SWEEP_TESTS.index(t) if t in SWEEP_TESTS else 99, t,
            ORDER.index(c) if c in ORDER else 99, c)


def run_sweep(tasks: list[SweepTask], jobs: int = 1, dask: str | None = None, retries: int = 2,
              progress: bool = True, fn: Callable = run_task) -> list[dict]:
    """All records of ``tasks``, streamed with a progress bar, sorted by order_key."""
    from tqdm import tqdm

    total = sum(len(t.indices) * len(t.controllers) * len(t.tests) for t in tasks)
    if not dask:
        from bench import fastpath

        took = fastpath.warm_up()        # compile here once: the workers then load numba's cache
        if took > 5.0 and progress:
            print(f"etc-bench sweep: compiled the fast path in {took:.0f} s (numba caches it for the "
                  "next runs)", file=sys.stderr)
    source = iter_dask(tasks, dask, retries, fn) if dask else iter_local(tasks, jobs, retries, fn)
    records: list[dict] = []
    with tqdm(total=total, unit="run", file=sys.stderr, disable=not progress, smoothing=0.1) as bar:
        for recs in source:
            records.extend(recs)
            bar.update(len(recs))
    records.sort(key=order_key)
    return records


def calibration_overrides(path: str | None) -> dict[str, str]:
    """A calibration file as SECTION.KEY=VALUE overrides of the packaged one (what differs)."""
    if not path:
        return {}
    base, cal = calibration.load(), calibration.load(path)
    out = {}
    for sec, table in cal.items():
        for key, value in table.items():
            if sec in base and key in base[sec] and base[sec][key] != value:
                out[f"{sec}.{key}"] = (",".join(repr(float(v)) for v in value)
                                       if isinstance(value, list) else
                                       ("true" if value is True else "false" if value is False else
                                        repr(value) if isinstance(value, float) else str(value)))
    return out


# --- the command ------------------------------------------------------------------------
def _pair(text: str, name: str) -> tuple[float, float]:
    from dbc.bus import UsageError

    try:
        lo, hi = (float(v) for v in text.split(","))
    except ValueError:
        raise UsageError(f"--{name} expects LOW,HIGH, got {text!r}") from None
    return lo, hi


def add_parser(sub) -> None:
    from ecu.controllers import CONTROLLERS
    from plant.noise import NOISE_MODELS

    p = sub.add_parser("sweep", help="Monte Carlo robustness: controllers over plant variants, "
                       "noise and supply (local pool or Dask)")
    p.add_argument("--n", type=int, default=None, help="plant variants (default 100; with --bench 48)")
    p.add_argument("--seed", type=int, default=0, help="sweep seed: sample i depends on it and i only")
    p.add_argument("--controllers", default=",".join(CONTROLLERS), metavar="A,B", help="default: all six")
    p.add_argument("--tests", default=",".join(TESTS), metavar="T,..",
                   help=f"of {', '.join(SWEEP_TESTS)} (default {','.join(TESTS)})")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="shorten every test to S seconds")
    p.add_argument("--spread", type=float, default=0.2, help="relative spread of Table 1's parameters (0.2: +-20 %%)")
    p.add_argument("--temperature", default="-40,125", metavar="LOW,HIGH", help="degC (default -40,125)")
    p.add_argument("--supply", default="9,16", metavar="LOW,HIGH", help="V (default 9,16)")
    p.add_argument("--backlash", default="0,0.6", metavar="LOW,HIGH", help="deg (default 0,0.6)")
    p.add_argument("--stiction", default="1,1.3", metavar="LOW,HIGH", help="breakaway/Coulomb (default 1,1.3)")
    p.add_argument("--theta0-spread", type=float, default=1.0, metavar="DEG", help="limp-home angle 12 +- DEG")
    p.add_argument("--noise-models", default=",".join(NOISE_MODELS), metavar="M,..", help="default: all six")
    p.add_argument("--noise-level", default="0.5,1.5", metavar="LOW,HIGH", help="deg RMS (default 0.5,1.5)")
    p.add_argument("--tps-coloured", default="0,0.3", metavar="LOW,HIGH",
                   help="RMS of the TPS's coloured (Gauss-Markov) noise, deg (default 0,0.3)")
    p.add_argument("--no-sensor-errors", action="store_true",
                   help="perfect TPS tracks and no coloured noise (the TPS end-of-line errors and the "
                        "coloured term are drawn all the same, so the other draws stay as they are)")
    p.add_argument("--calibration", default=None, metavar="FILE", help="ECU calibration (default: the packaged one)")
    p.add_argument("--ecu-set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="local worker processes (default: CPUs)")
    p.add_argument("--batch", type=int, default=4, help="samples per task (default 4)")
    p.add_argument("--dask", default=None, metavar="ADDRESS", help="submit to this Dask scheduler instead")
    p.add_argument("--retries", type=int, default=2, help="resubmissions of tasks lost with a worker (default 2)")
    p.add_argument("--json", default=None, metavar="FILE", help="records file (default OUT/sweep.json)")
    p.add_argument("--out", default="results/sweep", metavar="DIR")
    p.add_argument("--over-bus", type=int, default=0, metavar="K",
                   help="also run the first K samples over the bus and compare the scores")
    p.add_argument("--log-format", default="blf", choices=("blf", "asc", "log", "mf4"),
                   help="format of the --over-bus runs' logs (mf4: ASAM MDF4, the [mdf] extra; default blf)")
    p.add_argument("--bench", action="store_true", help="measure runs per second on 1 and 2 workers, then stop")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=_cmd)


def _cmd(args) -> int:
    from bench import sweep_report
    from dbc.bus import UsageError, parse_assignments, parse_names
    from ecu.controllers import CONTROLLERS

    controllers = parse_names(args.controllers, CONTROLLERS, "controller")
    tests = parse_names(args.tests, SWEEP_TESTS, "test")
    if not controllers or not tests:
        raise UsageError("--controllers and --tests need at least one name each")
    n = args.n if args.n is not None else (48 if args.bench else 100)
    if n < 1 or args.jobs < 1 or args.batch < 1 or args.retries < 0 or args.over_bus < 0:
        raise UsageError("--n, --jobs and --batch must be >= 1; --retries and --over-bus >= 0")
    if args.duration is not None and args.duration <= 0:
        raise UsageError("--duration must be positive")
    if args.over_bus > n:
        raise UsageError(f"--over-bus {args.over_bus} exceeds the {n} variants of the sweep")
    try:
        space = VariantSpace(args.spread, args.theta0_spread, _pair(args.backlash, "backlash"),
                             _pair(args.stiction, "stiction"), _pair(args.temperature, "temperature"),
                             _pair(args.supply, "supply"),
                             tuple(m.strip() for m in args.noise_models.split(",") if m.strip()),
                             _pair(args.noise_level, "noise-level"),
                             tps_gm_rms_deg=_pair(args.tps_coloured, "tps-coloured"),
                             sensor_errors=not args.no_sensor_errors)
        ecu_set = calibration_overrides(args.calibration)
        ecu_set.update(parse_assignments(args.ecu_set, "--ecu-set"))
        calibration.load(overrides=ecu_set)
        draw(args.seed, 0, space)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    out = Path(args.out)
    if args.bench:
        from bench import sweep_checks

        sweep_checks.benchmark(args.seed, space, ecu_set, n=n, out=out)
        return 0
    tasks = make_tasks(n, args.seed, controllers, tests, args.batch, space, args.duration, ecu_set)
    where = f"Dask scheduler {args.dask}" if args.dask else f"{args.jobs} local process(es)"
    print(f"etc-bench sweep: {n} variants x {len(controllers)} controllers x {len(tests)} tests = "
          f"{n * len(controllers) * len(tests)} runs in {len(tasks)} tasks on {where}; seed {args.seed}; "
          f"{space.describe()}", file=sys.stderr)
    start = time.perf_counter()
    records = run_sweep(tasks, args.jobs, args.dask, args.retries, not args.no_progress)
    wall = time.perf_counter() - start
    out.mkdir(parents=True, exist_ok=True)
    json_path = Path(args.json) if args.json else out / "sweep.json"
    json_path.parent.mkdir(parents=True, exist_ok=True)
    json_path.write_text(json.dumps(sanitize(records), indent=1) + "\n")
    table = sweep_report.table(records, n, args.seed, space)
    print(table)
    (out / "table.txt").write_text(table + "\n")
    figures = sweep_report.box_plots(records, out)
    worst = sweep_report.worst_samples(records, ecu_set, args.duration, out)
    print("\nworst sample per controller and test (J = RMS + 0.25 MAX), rerun alone over the bus with:")
    for w in worst:
        print(f"  # {w['controller']} {w['test']}: sample {w['sample']}, RMS {w['rms_deg']:.3f}, "
              f"MAX {w['max_deg']:.3f} deg\n  {w['command']}")
    scalar = sum(1 for r in records if r["path"] == "scalar")
    print(f"\n{len(records)} runs in {wall:.1f} s ({len(records) / wall:.1f} runs/s; {scalar} on the scalar path); "
          f"records {json_path}; figures {', '.join(str(f) for f in figures)}; worst {out / 'worst.sh'}")
    if args.over_bus:
        from bench import sweep_checks

        ok = sweep_checks.over_bus(records, args.seed, space, args.over_bus, controllers, tests, args.duration,
                                   ecu_set, out, jobs=min(2, args.jobs), log_format=args.log_format)
        if not ok:
            print("etc-bench sweep: error: the bus runs do not score as the in-process runs", file=sys.stderr)
            return 1
    return 0
