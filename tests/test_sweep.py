"""Robustness sweeps (bench/sweep.py): the compiled fast path against the node code, sampling,
executors (local pool, Dask LocalCluster, killed workers), outputs, the bus.

No tolerance in the fast-path comparison. The compiled plant and the compiled laws do the
scalar code's IEEE operations in the scalar code's order (no fast-math), and both paths run the
same estimator kernels (ecu/estimation: the node's filters call them, ecu/fast.py calls them),
so every run is equal bit for bit: every decoded TRUTH angle, duty, estimate and target, and so
every score.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os

import numpy as np
import pytest

from bench import fastpath, sweep, sweep_report
from bench.inprocess import simulate
from bench.metrics import score
from bench.paper import with_protocol
from bench.variants import VariantSpace, draw
from ecu import calibration
from plant import scenarios

CONTROLLERS = ("pid", "fuzzy-pid-ff", "bc", "stbc", "kf-stbc", "sbcklf", "sbcklf-ma")
KLF_CONTROLLERS = ("sbcklf", "sbcklf-ma")


def _short(name: str, seconds: float):
    return dataclasses.replace(scenarios.get(name), duration_s=seconds)


def _compare(controller, scenario, seed, noise, level, plant_set, ecu_set=None, plant="nominal"):
    """The same run on the node code and the fast path; ``plant_set`` on top of ``plant`` (a
    sweep variant's overrides are relative to the nominal model)."""
    a, _ = simulate(controller, scenario, seed=seed, noise=noise, noise_rms_deg=level,
                    plant_set=plant_set, ecu_set=ecu_set, plant=plant)
    b, _ = fastpath.simulate_fast(controller, scenario, seed=seed, noise=noise, noise_rms_deg=level,
                                  plant_set=plant_set, ecu_set=ecu_set, plant=plant)
    sa, sb = score(a), score(b)
    np.testing.assert_array_equal(a.target_deg, b.target_deg)
    np.testing.assert_array_equal(a.demand_deg, b.demand_deg)     # the same ETC_PEDAL voltages
    np.testing.assert_array_equal(a.true_deg, b.true_deg)
    np.testing.assert_array_equal(a.duty_pct, b.duty_pct)
    np.testing.assert_array_equal(a.est_deg, b.est_deg)
    for key in ("rms_deg", "max_deg", "sseb_deg", "teb_deg"):
        x, y = getattr(sa, key), getattr(sb, key)
        assert (math.isnan(x) and math.isnan(y)) or x == y, (controller, key, x, y)
    for key in ("rms_deg", "max_deg"):
        x, y = getattr(sa.demand, key), getattr(sb.demand, key)
        assert x == y, (controller, "demand_" + key, x, y)
    return a, b


def _json(records):
    """Records as JSON has them (NaN -> None), so lists compare with ==."""
    return json.loads(json.dumps(sweep.sanitize(records)))


@pytest.fixture(scope="module", autouse=True)
def compiled():
    fastpath.warm_up()


@pytest.mark.parametrize("sample, test", [(0, "test1"), (1, "test2")])
def test_fast_path_equals_node_code_on_sweep_samples(sample, test):
    v = draw(11, sample)
    for c in CONTROLLERS:
        _compare(c, _short(test, 1.6), v.seed, v.noise, v.noise_level_deg, v.plant)


def test_fast_path_equals_node_code_on_the_bench_unit():
    # the default plant: the frozen unit, with its TPS end-of-line errors and coloured noise
    # (a run past the first 4096-sample noise block, so the coloured path's continuation too)
    from plant import units

    bench = units.load("bench").params
    assert bench.tps1_gain != 1.0 and bench.tps_gm_rms_deg > 0.0
    for c in CONTROLLERS:
        _compare(c, _short("test1", 4.5), 0, "bimodal", 1.0, {}, plant="bench")
    # a unit at the spread's corners: the largest gains, offsets and coloured level
    corner = {"tps1_gain": 1.013, "tps2_gain": 1.007, "tps1_offset_deg": 0.65,
              "tps2_offset_deg": 0.35, "tps_gm_rms_deg": 0.3, "tps_gm_tau_s": 0.02}
    _compare("stbc", _short("test2", 1.5), 5, "impulsive", 1.5, corner)


def test_fast_path_equals_node_code_in_the_safety_branches():
    # a plant too weak to follow: P2101 latches limp-home (motor off) for the backstepping laws
    # (bc with soft gains, so the branch is taken whatever the shipped calibration)
    weak = {"Ra": 2.2, "kt": 0.013, "kb": 0.02, "supply_V": 9.0, "Fs": 0.34}
    soft_bc = {"bc.k1": "20", "bc.k2": "125"}
    for c in ("pid", "bc", "sbcklf"):
        a, _ = _compare(c, _short("test1", 2.4), 13, "gaussian", 0.5, weak, soft_bc if c == "bc" else None)
        if c == "bc":
            assert (a.state == 3).sum() > 100          # the branch was taken
    # heavy impulsive noise at 10 deg: samples beyond the TPS fault bands (no measurement)
    a, b = _compare("stbc", _short("test1", 1.2), 10, "impulsive", 3.0, {})
    assert 0 < (a.state == 3).sum() < 50
    # a 30 deg step at 9 V: the duty saturates at the H-bridge limit
    a, _ = _compare("kf-stbc", _short("step", 0.8), 2, "uniform", 0.7, {"supply_V": 9.0})
    assert np.max(np.abs(a.duty_pct)) == 95.0
    # the KLF with one random-walk stage (accel_psd 100) as well as several (the calibration's)
    _compare("sbcklf", _short("test2", 1.5), 3, "bimodal", 1.0, {"backlash_deg": 0.5},
             {"klf.accel_psd": "100"})
    # the model-free KLF of sbcklf (12 cells of 0.75 deg) and the model-aided one of sbcklf-ma
    # (the acceleration of Eq. 9 in its motion model, 16 cells of 0.1 deg)
    for c in KLF_CONTROLLERS:
        _compare(c, _short("test1", 1.5), 4, "laplace", 0.8, {"Fs": 0.3})


#: sbcklf-ma without its disturbance observer, on the grid it had then (the observer keeps the
#: filter on the valve on these units, so the monitor would have nothing to act on)
NO_OBSERVER = {"klf-ma.disturbance_psd": "0", "klf-ma.N": "16", "klf-ma.cell_width_deg": "0.1",
               "sbcklf-ma.disturbance_compensation": "false"}


@pytest.mark.parametrize("controller, ecu_set, test, seconds, sample, resets", [
    # a Kalman filter that trusts its model (accel_psd 1) and a model-aided KLF that trusts it
    # more than the calibration (accel_psd 0.1), on sweep units the model does not match
    ("kf-stbc", {"kf.accel_psd": "1.0"}, "step", 3.0, 0, 1),
    ("kf-stbc", {"kf.accel_psd": "1.0"}, "step", 3.0, 14, 2),
    ("sbcklf-ma", {"klf-ma.accel_psd": "0.1", **NO_OBSERVER}, "test2", 1.0, 9, 1),
    ("sbcklf-ma", {"klf-ma.accel_psd": "0.1", **NO_OBSERVER}, "test2", 2.0, 9, 2),
])
def test_fast_path_equals_node_code_when_the_estimator_monitor_acts(monkeypatch, controller, ecu_set, test,
                                                                   seconds, sample, resets):
    # P1630: the node re-initialises the filter on the measurement (EcuCore._estimator_implausible);
    # the 2nd time (P1631) bc takes over and the ECU is Degraded, its target limited to 30 deg.
    # The compiled path must do the same, step for step (it flagged such runs for the scalar
    # path before).
    from bench import inprocess
    from ecu.diagnostics.safety import STATE_DEGRADED, STATE_NORMAL

    cores = []
    pair = inprocess.secured_pair

    def keep_core(*args, **kw):                          # the node's EcuCore, for its counts
        core, ep = pair(*args, **kw)
        cores.append(core)
        return core, ep

    monkeypatch.setattr(inprocess, "secured_pair", keep_core)
    v = draw(0, sample)
    a, _ = _compare(controller, _short(test, seconds), v.seed, v.noise, v.noise_level_deg, v.plant, ecu_set)
    core = cores[-1]
    assert core.fmon.est_violations == resets                 # the branch is taken on the node
    assert core.dtcs.failed_this_cycle("P1630")
    if resets == 1:
        assert set(a.state) == {STATE_NORMAL} and core.controller.name == controller
    else:
        k = int(np.argmax(a.state == STATE_DEGRADED))
        assert k > 0 and set(a.state[:k]) == {STATE_NORMAL} and set(a.state[k:]) == {STATE_DEGRADED}
        assert core.controller.name == "bc" and core.dtcs.failed("P1631")
        assert a.target_deg[k:].max() <= 30.0                 # safety.degraded_max_deg
    # and the compiled run counts what the node did
    es = with_protocol(controller, test, ecu_set)
    inp = fastpath.prepare(_short(test, seconds), v.params(), v.seed, v.noise, v.noise_level_deg,
                           calibration.load(overrides=es))
    run = fastpath.run_controller(fastpath.compiled_controller(controller, es), inp)
    assert (run.estimator_resets, run.degraded) == (resets, resets == 2)
    if run.degraded:
        assert run.fallback_tick + 1 == k                    # Degraded from the step after the handover


def _steady_by_hand(target, w=300, tol=0.25):
    """The steady mask of bench/metrics.py's docstring, one sample at a time."""
    out = np.zeros(len(target), dtype=bool)
    for i in range(w, len(target)):
        win = target[i - w:i + 1]
        out[i] = win.max() - target[i] <= tol and target[i] - win.min() <= tol
    return out


def _errors_by_hand(true, ref):
    """RMS, MAX, SSEB, TEB by plain numpy on the raw arrays: window from the first sample
    0.5 deg away from the first value, steady as the docstring defines it."""
    i0 = int(np.argmax(np.abs(ref - ref[0]) > 0.5))
    eps = (true - ref)[i0:]
    st = _steady_by_hand(ref)[i0:]
    return (math.sqrt(float(np.sum(eps * eps)) / len(eps)), float(np.abs(eps).max()),
            float(np.abs(eps[st]).max()) if st.any() else math.nan,
            float(np.abs(eps[~st]).max()) if (~st).any() else math.nan)


def test_quick_score_against_numpy_by_hand_and_the_scenario():
    from ecu import calibration

    v = draw(2, 4)
    for test in ("test1", "test2"):
        sc = _short(test, 4.0)
        inp = fastpath.prepare(sc, v.params(), v.seed, v.noise, v.noise_level_deg, calibration.load(),
                               builtin=True)
        # the demand is the scenario's pedal (x 90 deg, clamped 2..88) at the pedal ticks (the
        # ETC_PEDAL schedule), linearly interpolated, within the pedal's electrical noise
        # (2 mV = 0.045 deg RMS, 5 sd)
        k = np.arange(0, inp.n, fastpath.PEDAL_EVERY)
        by_hand = np.interp(np.arange(inp.n), k, np.clip([90.0 * sc.pedal(i * 1e-3) for i in k], 2.0, 88.0))
        assert np.abs(inp.demand_deg - by_hand).max() < 0.25
        for c in ("pid", "sbcklf"):
            run = fastpath.run_controller(fastpath.compiled_controller(c, with_protocol(c, test, None)), inp)
            q = fastpath.quick_score(inp.t, run.true_deg, inp.target_deg, inp.steady,
                                     inp.demand_deg, inp.demand_steady)
            assert tuple(q[:4]) == pytest.approx(_errors_by_hand(run.true_deg, inp.target_deg), rel=1e-12,
                                                 nan_ok=True)
            d = _errors_by_hand(run.true_deg, inp.demand_deg)
            assert (q.demand_rms_deg, q.demand_max_deg) == pytest.approx(d[:2], rel=1e-12)
            assert q.demand_rms_deg > q.rms_deg       # the target's lag behind the pedal costs


def test_unimplemented_safety_branch_falls_back_to_the_scalar_path(tmp_path):
    # below supply_min_control_V the ECU never drives the motor: flagged, rerun on the scalar path
    space = VariantSpace(supply_V=(4.0, 5.0), noise_models=("gaussian",))
    with pytest.raises(fastpath.UnsupportedRun):
        fastpath.simulate_fast("pid", _short("step", 0.6), plant_set={"supply_V": 4.5}, plant="nominal")
    rec = sweep.run_task(sweep.SweepTask(3, (0,), ("pid",), ("step",), space, 0.6))[0]
    assert rec["path"] == "scalar"
    v = draw(3, 0, space)
    s = score(simulate("pid", _short("step", 0.6), v.seed, v.noise, v.noise_level_deg, v.plant, plant="nominal")[0])
    assert (rec["rms_deg"], rec["max_deg"]) == (s.rms_deg, s.max_deg)
    assert (rec["demand_rms_deg"], rec["demand_max_deg"]) == (s.demand.rms_deg, s.demand.max_deg)
    assert math.isfinite(rec["demand_rms_deg"])


def test_sample_i_depends_on_seed_and_i_only():
    a = [draw(5, i) for i in range(6)]
    assert [draw(5, i) for i in (3, 1, 5)] == [a[3], a[1], a[5]]
    assert draw(6, 3) != a[3] and len({v.seed for v in a}) == 6
    for v in a:
        v.params()                                      # a valid throttle body
        for k in ("kt", "kb", "Ra", "ksp", "TLH", "Fs", "J", "B"):
            assert 0.4 < v.plant[k] / getattr(v.params().__class__(), k) < 1.7
        assert 9.0 <= v.plant["supply_V"] <= 16.0 and 0.5 <= v.noise_level_deg <= 1.5
    small = sweep.make_tasks(3, 5, ["pid"], ["test1"], 1)
    large = sweep.make_tasks(7, 5, ["pid"], ["test1"], 3)
    assert [i for t in small for i in t.indices] == [0, 1, 2]
    assert [i for t in large for i in t.indices] == list(range(7))


def test_local_pool_records_independent_of_n_jobs_and_batch():
    kw = dict(controllers=["pid", "sbcklf"], tests=["test1"], duration_s=1.5)
    one = _json(sweep.run_sweep(sweep.make_tasks(3, 9, batch=1, **kw), jobs=1, progress=False))
    two = _json(sweep.run_sweep(sweep.make_tasks(5, 9, batch=2, **kw), jobs=2, progress=False))
    assert one == [r for r in two if r["sample"] < 3] and len(two) == 10
    assert one == _json(sorted(sweep.run_task(sweep.make_tasks(3, 9, batch=3, **kw)[0]), key=sweep.order_key))


def test_local_pool_retries_a_killed_worker(tmp_path):
    kw = dict(controllers=["pid"], tests=["test1"], duration_s=1.0)
    flag = tmp_path / "crashed"
    # the records of a pool that no worker left: the tasks run in this process, which is what a
    # pool gives whatever its jobs and batch (the test above), without a second pool's workers
    ref = _json(sorted((r for t in sweep.make_tasks(4, 2, batch=1, **kw) for r in sweep.run_task(t)),
                       key=sweep.order_key))
    got = _json(sweep.run_sweep(sweep.make_tasks(4, 2, batch=1, crash_once=str(flag), **kw), jobs=2,
                                progress=False))
    assert flag.exists() and got == ref


def test_dask_local_cluster_gives_the_local_records_and_survives_a_killed_worker(tmp_path):
    distributed = pytest.importorskip("dask.distributed")
    kw = dict(controllers=["pid", "sbcklf"], tests=["test1", "test2"], duration_s=1.2)
    # the local records, the tasks run in this process: what a local pool gives, whatever its
    # jobs and batch (test_local_pool_records_independent_of_n_jobs_and_batch), without a
    # pool's workers to start and load the kernels for one comparison
    local = _json(sorted((r for t in sweep.make_tasks(6, 4, batch=2, **kw) for r in sweep.run_task(t)),
                         key=sweep.order_key))
    flag = tmp_path / "crashed"
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster:
        got = _json(sweep.run_sweep(sweep.make_tasks(6, 4, batch=2, **kw), dask=cluster.scheduler_address,
                                    progress=False))
        assert got == local
        again = _json(sweep.run_sweep(sweep.make_tasks(6, 4, batch=3, crash_once=str(flag), **kw),
                                      dask=cluster.scheduler_address, retries=2, progress=False))
    assert flag.exists() and again == local


def test_summary_quantiles_match_numpy():
    rng = np.random.default_rng(0)
    x = rng.lognormal(size=501)
    med, p95, worst = sweep_report.summary(list(x) + [None, float("nan")])
    assert (med, p95, worst) == (np.median(x), np.percentile(x, 95), np.max(x))
    assert sweep_report.summary(range(1, 101)) == (50.5, 95.05, 100.0)
    assert all(math.isnan(v) for v in sweep_report.summary([None, float("nan")]))
    recs = [{"sample": i, "controller": "pid", "test": "test1", "rms_deg": float(i), "max_deg": 2.0 * i,
             "sseb_deg": math.nan, "J_deg": 1.5 * i, "meets_paper_sbcklf": i < 25, "limp_home": i > 98,
             "demand_rms_deg": 3.0 * i, "demand_max_deg": 4.0 * i}
            for i in range(1, 101)]
    table = sweep_report.table(recs, 100, 0)
    assert ("pid           | 50.500 95.050 100.000 | 101.000 190.100 200.000 |      -      -      - "
            "| 151.500 285.150 300.000 | 202.000 380.200 400.000 |   24%     2") in table


def test_cli_writes_records_table_plots_and_a_worst_command_that_reproduces(tmp_path):
    from bench.cli import main

    out = tmp_path / "sw"
    rc = main(["sweep", "--n", "3", "--seed", "21", "--controllers", "pid,sbcklf", "--tests", "test1",
               "--duration", "1.6", "--jobs", "1", "--out", str(out), "--json", str(tmp_path / "r.json"),
               "--no-progress"])
    assert rc == 0
    records = json.loads((tmp_path / "r.json").read_text())
    assert len(records) == 6
    for key in ("sample", "controller", "test", "rms_deg", "max_deg", "sseb_deg", "limp_home", "kt", "kb", "Ra", "ksp",
                "TLH", "Fs", "J", "B", "supply_V", "backlash_deg", "temperature_C", "noise",
                "noise_level_deg", "seed"):
        assert all(key in r for r in records), key
    assert {r["sample"] for r in records} == {0, 1, 2}
    assert (out / "box-test1.png").stat().st_size > 1000 and (out / "table.txt").exists()
    worst = json.loads((out / "worst.json").read_text())
    assert [w["controller"] for w in worst] == ["sbcklf", "pid"]
    assert (out / "worst.sh").read_text().count("etc-bench run --controller") == 2
    for w in worst:
        args = sweep_report.parse_command(w["command"])
        rec = max((r for r in records if r["controller"] == w["controller"]), key=lambda r: r["J_deg"])
        assert args["seed"] == rec["seed"] and args["noise_rms_deg"] == rec["noise_level_deg"]
        log, _ = simulate(args["controller"], _short(args["scenario"], args["duration_s"]), seed=args["seed"],
                          noise=args["noise"], noise_rms_deg=args["noise_rms_deg"], plant_set=args["plant_set"],
                          plant=args["plant"])
        s = score(log)
        assert (s.rms_deg, s.max_deg) == (w["rms_deg"], w["max_deg"])


def test_a_worst_command_is_one_the_shell_passes_to_etc_bench_run_word_for_word():
    # worst.sh wrote --ecu-set KEY=VALUE unquoted: a list value, "safety.debounce_P0121=[5, 50]",
    # was two words for the shell, and the rerun stopped with "unrecognized arguments: 50]"
    import shlex

    from bench.cli import build_parser

    rec = {"controller": "pid", "test": "test1", "seed": 7, "noise": "bimodal", "noise_level_deg": 1.0, "kt": 0.02}
    ecu_set = {"safety.debounce_P0121": "[5, 50]", "pid.reference_feedforward": "first"}
    cmd = sweep_report.run_command(rec, ecu_set, 1.5)
    words = shlex.split(cmd)
    assert words[:2] == ["etc-bench", "run"]
    args = build_parser().parse_args(words[1:])
    assert sorted(args.ecu_set) == ["pid.reference_feedforward=first", "safety.debounce_P0121=[5, 50]"]
    assert args.plant_set == ["kt=0.02"] and args.duration == 1.5
    assert sweep_report.parse_command(cmd)["ecu_set"] == ecu_set


@pytest.mark.slow
def test_over_bus_scores_equal_the_sweep(tmp_path):
    from bench import sweep_checks

    space = VariantSpace()
    records = sweep.run_task(sweep.SweepTask(8, (0,), ("pid", "sbcklf"), ("test1",), space, 1.2))
    assert sweep_checks.over_bus(records, 8, space, 1, ["pid", "sbcklf"], ["test1"], 1.2, {}, tmp_path, jobs=2)
    rows = json.loads((tmp_path / "over-bus.json").read_text())
    assert len(rows) == 2 and all(r["max_abs_diff_deg"] == 0.0 for r in rows)


def test_cache_fingerprint_covers_every_kernel_source():
    import inspect

    src = inspect.getsource(fastpath._fingerprint)
    assert all(name in src for name in ("pfast", "efast", "kf_kernels", "klf_kernels", "monitoring",
                                        "transfer"))
    assert len(fastpath._fingerprint()) == 64 and os.path.exists(fastpath.__file__)


def test_tune_for_a_sweep_quantile_writes_a_calibration_the_ecu_loads(tmp_path, capsys):
    from bench.cli import main
    from bench.tune import sweep_objective
    from ecu import calibration

    out = tmp_path / "tuned.toml"
    rc = main(["tune", "--controllers", "pid", "--budget", "6", "--jobs", "1", "--sweep", "3",
               "--quantile", "p95", "--sweep-seed", "7", "--sweep-scenario", "step", "--out", str(out)])
    assert rc == 0
    text = out.read_text()
    assert "the p95 of J = RMS + 0.25 MAX over 3 sweep variants (seed 7, scenario 'step'" in text
    cal = calibration.load(out)
    printed = capsys.readouterr().out
    start, best = (float(x) for x in printed.split("pid: J ")[1].split(" deg")[0].split(" -> "))
    assert best <= start
    values = {k: float(cal["pid"][k.split(".")[1]]) for k in ("pid.kp", "pid.ki", "pid.kd",
                                                               "pid.derivative_filter_hz")}
    assert sweep_objective("pid", values, n=3, quantile="p95", seed=7, scenario="step") == \
        pytest.approx(best, rel=1e-3)


def test_warm_up_says_one_line_while_it_compiles_and_nothing_when_all_loads(monkeypatch, capsys):
    """fastpath.warm_up(prog): one line on stderr at the first numba compile, none without."""
    import numba

    def kernel():                              # never called before: its first call compiles it
        return numba.njit(cache=False)(lambda x: x + 1.0)

    calls = []
    first = kernel()
    monkeypatch.setattr(fastpath, "simulate_fast", lambda name, sc: calls.append(first(1.0)))
    fastpath.warm_up("etc-bench sweep")
    err = capsys.readouterr().err.splitlines()
    assert len(calls) == len(fastpath.efast.KINDS) > 1
    assert err == ["etc-bench sweep: compiling the sweep kernels (numba, first run only; cached)"]
    fastpath.warm_up("etc-bench sweep")       # compiled now: silent
    assert capsys.readouterr().err == ""
    second = kernel()
    monkeypatch.setattr(fastpath, "simulate_fast", lambda name, sc: calls.append(second(1.0)))
    fastpath.warm_up()                         # no prog: silent, though it compiles
    assert capsys.readouterr().err == "" and second.signatures
