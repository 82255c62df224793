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
import math
import multiprocessing
import os
import signal
import sys
import uuid
from concurrent.futures import as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from typing import Callable, Iterable, Iterator

from bench.paper import with_protocol
from bench.pools import process_pool
from bench.names import SWEEP_TESTS
from bench.report import sanitize  # noqa: F401 (re-exported: the records as sweep.json has them)
from bench.variants import BASE_PLANT, VariantSpace, draw
from ecu import calibration

#: The paper's SBCKLF figures (Table 4, Table 5) a variant is held against, per test.
PAPER_SBCKLF = {"test1": {"rms_deg": 0.4108, "max_deg": 1.7446, "sseb_deg": 0.9},
                "test2": {"rms_deg": 0.5158, "max_deg": 2.3497}}
J_MAX_WEIGHT = 0.25          # J = RMS + 0.25 MAX (bench/tune.py's objective)
DASK_CONNECT_S = 10.0        # --dask: how long the scheduler may take to answer before a one-line error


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
                    rms, mx, sseb, teb, d_rms, d_max = fastpath.score_run(inp, run)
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
        with process_pool(jobs, ctx) as pool:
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
    from dbc.cli import UsageError

    try:
        from dask.distributed import Client
        from dask.distributed import as_completed as dask_completed
    except ImportError:
        raise UsageError("--dask needs dask.distributed: pip install 'etc-emulator[sweep]'") from None
    tag = uuid.uuid4().hex[:8]
    try:
        client = Client(address, set_as_default=False, timeout=DASK_CONNECT_S)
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

        fastpath.warm_up("etc-bench sweep")   # compiled here once: the workers load numba's cache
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

