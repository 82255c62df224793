"""Where the level 2 monitor acts over a sweep, judged against the truth it never sees.

    python -m bench.monitor_sweep --n 500 [--seed 0] [--calibration FILE] [--jobs 2] [--json FILE] [--node]
    python -m bench.monitor_sweep --records FILE [--node]      # the records of an earlier --json

The variants of ``etc-bench sweep`` (bench.variants, sample i of seed S), every controller on
test 1 and test 2, on the compiled path (bench.fastpath), which runs the node's
:func:`ecu.diagnostics.monitoring.monitor_step` and its reactions: the limp-home latches, and on an
estimator event (P1630) the node's re-initialisation of the filter on the measurement, at the
2nd in the run the fallback controller (P1631, Degraded). Per run that the monitor acts on, it
records which test fired (P2119, P1632, P1633, P2101, P1630, P1631), how often P1630 fired,
and the two explanations a trip can have, both from the bench-only truth: the true valve
outside the band (the monitor's band rebuilt on the true angle and the target the ECU used),
and the filter's estimate more than the estimator bound off the true angle in the
``EXPLAIN_WINDOWS`` x W steps before a P1630 (W the monitor's ``estimator_window_steps``: the
steps its mean is made of, the older ones weigh under 5 %), before the first P1630 for that
one and before the second (the handover) for P1631. Printed: the counts per controller and
test, and the trips no explanation covers. ``--node`` reruns each of those on the node code (bench.inprocess.lockstep,
the EcuCore the ECU runs) and prints, at each P1630, the monitor's mean of (estimate - z) the
step before and the same exponential mean of (estimate - true) and of (z - true): est - z is
(est - true) - (z - true), so the split shows how much of what the monitor saw was the filter
and how much the measurement's own error (the TPS end-of-line offset, coloured noise); with
the node's count of P1630, its state and controller at the end (a check on the compiled path).
"""

from __future__ import annotations

import argparse
import collections
import json
import math
import sys

import numpy as np

from dbc.cli import UsageError, check_count, check_distinct, check_writable, reason, run_main, write_file

CONTROLLERS = ("pid", "fuzzy-pid-ff", "bc", "stbc", "kf-stbc", "sbcklf", "sbcklf-ma")
TESTS = ("test1", "test2")
#: The estimate is judged against the truth over this many of the monitor's windows before a P1630.
EXPLAIN_WINDOWS = 3


def out_of_band_steps(bounds, true_deg: np.ndarray, target_deg: np.ndarray, supply_V: float, n_run: int) -> int:
    """Steps (of the first ``n_run``, the motor on) with the TRUE angle outside the band."""
    slew = bounds.slew(supply_V) * bounds.dt
    true = np.radians(true_deg[:n_run])
    target = np.radians(target_deg[:n_run])
    lag = rs = true[0] if n_run else 0.0
    out = 0
    for k in range(n_run):
        lag += max(-slew, min(slew, (target[k] - lag) * bounds.a_tau))
        rs += (lag - rs) * bounds.lp_a            # the reference valve: the lag through the mechanical corner
        out += abs(true[k] - target[k]) > bounds.static_band + abs(target[k] - rs)
    return int(out)


def run_samples(indices, seed: int, cal_path: str | None) -> list[dict]:
    from bench import fastpath, sweep
    from bench.variants import draw
    from ecu import calibration
    from ecu import fast as efast
    from ecu.diagnostics import monitoring as mon

    cal = calibration.load(cal_path)
    dt = float(cal["actuator"]["control_period_s"])
    compiled = {c: fastpath.compiled_controller(c, None, dt, cal_path) for c in CONTROLLERS}
    bounds = {c: mon.MonitorBounds.derive(cal, c) for c in CONTROLLERS}
    p2101 = int(efast.ecu_constants(cal, dt)[0]["confirm_p2101"])
    out = []
    for i in indices:
        v = draw(seed, i)
        for test in TESTS:
            inp = fastpath.prepare(sweep.scenario_for(test), v.params(), v.seed, v.noise, v.noise_level_deg,
                                   cal, dt, builtin=True)
            for c in CONTROLLERS:
                ss, run = fastpath.run_loop(compiled[c], inp, fastpath.LATENCY_S, dt)
                limp = run.limp_home
                m = ss[0]["mon"]
                fired = [code for code, on in (("P2119", m[mon.S_TRACK] and limp), ("P1632", m[mon.S_WDQ]),
                                                ("P1633", m[mon.S_OSC]), ("P2101", ss[0]["p2101"] >= p2101),
                                                ("P1630", run.estimator_resets), ("P1631", run.degraded)) if on]
                rec = {"sample": i, "test": test, "controller": c, "flags": run.flags, "limp_home": limp,
                       "fired": fired, "estimator_resets": run.estimator_resets}
                if fired:
                    n_run = inp.n - run.limp_steps if limp else inp.n
                    rec["valve_out_of_band_steps"] = out_of_band_steps(bounds[c], run.true_deg, run.target_deg,
                                                                        inp.supply_V, n_run)
                    # the filter's estimate before each P1630 (that of the re-initialising step is
                    # the measurement itself, that of the fallback the raw measurement)
                    err = np.abs(run.est_deg - run.true_deg)
                    span = int(round(EXPLAIN_WINDOWS / bounds[c].est_a))
                    first = run.first_reset_tick if run.estimator_resets else inp.n
                    second = run.fallback_tick if run.degraded else inp.n
                    rec["estimate_error_max_deg"] = _max(err[max(0, first - span):first])
                    rec["estimate_error_2nd_max_deg"] = _max(err[max(first + 1, second - span):second])
                    rec["p1630_first_step"], rec["p1631_step"] = run.first_reset_tick, run.fallback_tick
                    rec["estimator_bound_deg"] = math.degrees(bounds[c].est_bound)
                    rec["noise"], rec["noise_level_deg"] = v.noise, v.noise_level_deg
                out.append(rec)
    return out


def _max(x: np.ndarray) -> float:
    return float(x.max()) if x.size else 0.0


def _task(args):
    return run_samples(*args)


def explained(rec: dict) -> bool:
    """A trip is explained by the truth: the valve outside the band (any test), or, for
    estimator events only, the estimate more than the bound off the true angle before the
    first P1630, and (P1631) again before the second."""
    if rec.get("valve_out_of_band_steps", 0) > 0:
        return True
    bound = rec["estimator_bound_deg"]
    fired = set(rec["fired"])
    if not fired <= {"P1630", "P1631"} or rec["estimate_error_max_deg"] <= bound:
        return False
    return "P1631" not in fired or rec["estimate_error_2nd_max_deg"] > bound


def node_rerun(rec: dict, seed: int, cal_path: str | None) -> dict:
    """``rec``'s run on the node code: its P1630 count, state and controller at the end, and
    per P1630 (step, mean of est - z, mean of est - true, mean of z - true, max |est - true|
    over the W and the EXPLAIN_WINDOWS x W steps before, after the start or the last
    re-initialisation), degrees."""
    import dbc
    from bench import inprocess, sweep
    from bench.variants import BASE_PLANT, draw
    from ecu import calibration
    from ecu.control.registry import make
    from ecu.diagnostics.monitoring import S_EMA
    from plant import units
    from plant.node import PlantSim

    codec = dbc.Codec(dbc.load())
    cal = calibration.load(cal_path)
    dt = float(cal["actuator"]["control_period_s"])
    v = draw(seed, rec["sample"])
    core, ep = inprocess.secured_pair(codec, cal, make(rec["controller"], cal, dt))
    sim = PlantSim(sweep.scenario_for(rec["test"]), units.load(BASE_PLANT).params.with_overrides(v.plant),
                   seed=v.seed, noise=v.noise, noise_rms_deg=v.noise_level_deg, dt=dt)
    a = core.fmon.bounds.est_a
    w = int(round(1.0 / a))
    m_t = m_zt = 0.0
    before = (0.0, 0.0, 0.0)
    errs: list[float] = []
    events = []
    for tick in inprocess.lockstep(core, sim, codec, ep):
        fm = core.fmon
        if fm.est_violations > len(events):      # this step fired: the means up to the step before
            events.append((tick.k, *before, max(errs[-w:], default=0.0), max(errs[-EXPLAIN_WINDOWS * w:], default=0.0)))
            m_t = m_zt = 0.0
            errs = []
            before = (0.0, 0.0, 0.0)
            continue
        if not fm.ms[0]:                         # the monitor holds with the motor off
            continue
        est, z = math.degrees(core.controller.estimate), math.degrees(core.z)
        m_t += a * ((est - tick.true_deg) - m_t)
        m_zt += a * ((z - tick.true_deg) - m_zt)
        errs.append(abs(est - tick.true_deg))
        before = (math.degrees(fm.ms[S_EMA]), m_t, m_zt)
    from ecu.diagnostics.safety import STATE_NAMES

    return {"resets": core.fmon.est_violations, "state": STATE_NAMES[core.state],
            "controller": core.controller.name, "events": events}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.monitor_sweep", description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=500)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--calibration", default=None, metavar="FILE")
    p.add_argument("--jobs", type=int, default=2)
    p.add_argument("--json", default=None, metavar="FILE")
    p.add_argument("--records", default=None, metavar="FILE",
                   help="the records of an earlier --json instead of sweeping (with the same --seed, --calibration)")
    p.add_argument("--node", action="store_true", help="rerun the unexplained runs on the node code")
    args = p.parse_args(argv)
    return run_main("python -m bench.monitor_sweep", lambda: _main(args))


#: What every record of a ``--json`` file has (run_samples writes them).
RECORD_KEYS = ("sample", "controller", "test", "fired")


def _main(args: argparse.Namespace) -> int:
    """Sweep (or read ``--records``) and print; every mistake in the command line a one-line
    error before the first run: an unreadable --calibration, a negative --seed, an --n beyond
    the sweep's, a --json that cannot be written (it was written after the whole sweep)."""
    from bench.names import MAX_VARIANTS
    from bench.variants import draw
    from ecu import calibration

    check_count(args.n, "--n")
    check_count(args.jobs, "--jobs")
    if args.n > MAX_VARIANTS:
        raise UsageError(f"--n must be at most {MAX_VARIANTS} variants, got {args.n}")
    try:
        draw(args.seed, 0)                    # (a negative seed: its one line)
        calibration.load(args.calibration)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    check_distinct([("--json", args.json)], [("--records", args.records)])
    check_writable(args.json, "--json")
    if args.records:
        try:
            with open(args.records) as f:
                records = json.load(f)
        except (OSError, ValueError) as exc:
            raise UsageError(f"--records {args.records}: {reason(exc)}") from None
        if not (isinstance(records, list)
                and all(isinstance(r, dict) and all(k in r for k in RECORD_KEYS) for r in records)):
            raise UsageError(f"--records {args.records}: not the records of python -m bench.monitor_sweep --json "
                             f"(a list of runs with {', '.join(RECORD_KEYS)})")
        n = len({r["sample"] for r in records})
    else:
        from bench.sweep import worker_context

        n = args.n
        chunks = [(list(range(k, min(k + 10, n))), args.seed, args.calibration) for k in range(0, n, 10)]
        with worker_context().Pool(args.jobs) as pool:
            records = [r for part in pool.imap(_task, chunks) for r in part]
    if args.json:
        write_file(args.json, json.dumps(records))
    acted = [r for r in records if r["fired"]]
    print(f"{n} variants (seed {args.seed}), {len(records)} runs, calibration "
          f"{args.calibration or 'packaged'}: the monitor acts on {len(acted)}")
    counts = collections.Counter((r["controller"], r["test"], "+".join(r["fired"])) for r in acted)
    for (c, t, fired), n in sorted(counts.items()):
        n_ok = sum(explained(r) for r in acted if (r["controller"], r["test"], "+".join(r["fired"])) == (c, t, fired))
        print(f"  {c:<13} {t:<6} {fired:<12} {n:4d} runs, {n_ok} explained by the truth")
    bad = [r for r in acted if not explained(r)]
    print(f"unexplained: {len(bad)}")
    for r in bad:
        print(f"  sample {r['sample']} {r['test']} {r['controller']}: {'+'.join(r['fired'])}, estimate off the "
              f"truth by {r['estimate_error_max_deg']:.2f} deg at most before the first P1630, "
              f"{r['estimate_error_2nd_max_deg']:.2f} before the second, valve out of band "
              f"{r['valve_out_of_band_steps']} steps, noise {r['noise']} {r['noise_level_deg']:.2f} deg")
        if args.node:
            node = node_rerun(r, args.seed, args.calibration)
            print(f"    node: P1630 x{node['resets']}, {node['state']} on {node['controller']} at the end")
            for k, mz, mt, mzt, mx32, mx in node["events"]:
                print(f"    P1630 at step {k}: mean(est - z) {mz:+.2f} = mean(est - true) {mt:+.2f} - mean(z - true) "
                      f"{mzt:+.2f} deg; |est - true| at most {mx32:.2f} over the window before, {mx:.2f} over "
                      f"{EXPLAIN_WINDOWS} windows")
    return 0


if __name__ == "__main__":
    sys.exit(main())
