"""The tuning procedure's search space maps onto the calibration and back."""

import math

import pytest

from bench import tune
from ecu import calibration


def test_fuzzy_ps_and_ratio_become_geometric_peaks():
    out = tune.overrides({"sbcklf@k1": 20.0, "sbcklf@k1/ratio": 9.0, "klf.accel_psd": 100.0})
    assert out["sbcklf.fuzzy_k1_peaks"] == "20,60,180"            # PS, sqrt(PS PB), PB by hand
    assert out["klf.accel_psd"] == "100"
    pct = tune.overrides({"fuzzy-pid-ff@kp_pct/ratio": 4.0})
    assert pct["fuzzy-pid-ff.fuzzy_kp_pct"] == "50,100,200"


@pytest.mark.parametrize("controller", list(tune.SPACES))
def test_current_values_invert_overrides(controller):
    space = tune.SPACES[controller]
    point = {k: math.sqrt(lo * hi) for k, lo, hi in space}      # the middle of every range (log)
    cal = calibration.load(overrides=tune.overrides(point))
    back = tune.current_values(controller, cal)
    for k in point:
        assert back[k] == pytest.approx(point[k], rel=1e-5), k


def test_every_space_key_names_a_calibration_value():
    cal = calibration.load()
    for controller in tune.SPACES:
        tune.current_values(controller, cal)                     # raises KeyError on a stale key


def test_an_invalid_point_scores_the_penalty():
    # PS below Remark 4's floor of 20: the fuzzy config refuses it, the objective penalises it
    assert tune.objective("stbc", {"stbc@k1": 5.0, "stbc@k1/ratio": 2.0}) == 1e3


def test_a_start_on_a_bound_tunes_without_leaving_the_box():
    """A calibration value on (or past) a bound of the space: every evaluated point stays inside
    the box, the optimiser gets no out-of-bounds start (no OptimizeWarning), the budget is spent,
    and the minimum of a known bowl is found (its centre inside the box)."""
    import warnings

    cal = calibration.load(overrides={"pid.kp": "3000", "pid.kd": "5.0"})   # kp on, kd past its bound
    seen = []
    centre = {"pid.kp": 300.0, "pid.ki": 1000.0, "pid.kd": 0.1, "pid.derivative_filter_hz": 50.0}

    def bowl(controller, values):
        seen.append(values)
        return sum(math.log(values[k] / centre[k]) ** 2 for k in centre)

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        r = tune.tune("pid", budget=150, cal=cal, evaluate=bowl)
    bounds = {k: (lo, hi) for k, lo, hi in tune.SPACES["pid"]}
    for values in seen:
        for k, v in values.items():
            lo, hi = bounds[k]
            assert lo * (1 - 1e-12) <= v <= hi * (1 + 1e-12), (k, v)
    assert 145 <= r.evaluations <= 150          # the budget, less points the simplex revisits
    assert r.best_j < 0.05


@pytest.mark.parametrize("budget", [6, 8, 20, 150])
def test_the_whole_budget_is_spent(budget):
    """Every controller gets exactly its budget of distinct evaluations (a reviewer found one
    short each time: scipy counted each restart's cached first vertex against what was left)."""
    seen = []
    centre = {"pid.kp": 300.0, "pid.ki": 1000.0, "pid.kd": 0.1, "pid.derivative_filter_hz": 50.0}

    def bowl(controller, values):
        seen.append(values)
        return sum(math.log(values[k] / centre[k]) ** 2 for k in centre)

    r = tune.tune("pid", budget=budget, cal=calibration.load(), evaluate=bowl)
    assert r.evaluations == budget and len(seen) == budget


def test_a_sigterm_to_the_process_group_ends_tune_in_one_line(tmp_path):
    # the worker pool is forked from etc-bench and inherits its SIGTERM handler; a group's
    # SIGTERM (a CI time-out) must end the workers by its default action, not with a
    # traceback each, and etc-bench with its one line and 143
    import signal
    import time

    from support import bench_process, signalled

    with bench_process(["tune", "--controllers", "pid", "--out", str(tmp_path / "t.toml")], group=True) as proc:
        assert proc.stdout.readline().startswith("tuning pid")      # (the pool is at work)
        time.sleep(1.0)
        err = signalled(proc, signal.SIGTERM, group=True)
    assert proc.returncode == 143 and err.splitlines()[-1] == "etc-bench: terminated", err
    assert "Traceback" not in err and not (tmp_path / "t.toml").exists()


def test_a_sigterm_to_etc_bench_alone_ends_tune_and_its_workers(tmp_path):
    # its workers do not get it: the pool's exit used to wait for the running searches (here
    # hours of them) before the 143
    import os
    import signal
    import subprocess
    import time

    from support import bench_process, signalled

    # two controllers: the pool has a worker per controller, at most --jobs (2)
    with bench_process(["tune", "--controllers", "pid,bc", "--budget", "100000", "--out", str(tmp_path / "t.toml")]) as proc:
        assert proc.stdout.readline().startswith("tuning pid, bc")
        deadline, workers = time.monotonic() + 60, []
        while len(workers) < 2 and time.monotonic() < deadline:       # (--jobs 2: two workers)
            table = subprocess.run(["ps", "-eo", "pid,ppid"], capture_output=True, text=True).stdout.split()
            workers = [pid for pid, ppid in zip(table[2::2], table[3::2]) if ppid == str(proc.pid)]
            time.sleep(0.05)
        err = signalled(proc, signal.SIGTERM)
    assert proc.returncode == 143 and err.splitlines()[-1] == "etc-bench: terminated", err
    assert len(workers) == 2 and not any(os.path.exists(f"/proc/{pid}") for pid in workers)


def test_a_pools_submit_in_another_thread_does_not_hold_the_main_threads_sigterm(monkeypatch):
    # the handler runs in the main thread; only the main thread's own submit() may defer it
    import threading
    from concurrent.futures import ProcessPoolExecutor

    from bench import pools

    inside, release = threading.Event(), threading.Event()

    def slow_submit(self, fn, *args, **kwargs):
        inside.set()
        release.wait(10)
    monkeypatch.setattr(ProcessPoolExecutor, "submit", slow_submit)
    pool = pools._Pool(max_workers=1)
    thread = threading.Thread(target=pool.submit, args=(print,))
    thread.start()
    try:
        assert inside.wait(10)
        assert pools.defer(RuntimeError("SIGTERM")) is False
    finally:
        release.set()
        thread.join(10)
    assert pools._deferred == []


@pytest.mark.parametrize("controller", sorted(tune.SPACES))
def test_every_calibration_the_tuner_can_write_lies_within_the_a2l_limits(controller):
    # the ECU refuses a calibration outside the A2L limits at start (ecu.xcp.memory.check_limits):
    # a tuned file must never be one. Every derived value (a fuzzy set's PS, PM = PS sqrt(ratio),
    # PB = PS ratio; a PID schedule's 100/sqrt(ratio) .. 100 sqrt(ratio)) is monotone in the
    # search coordinates, so the space's two extreme corners hold every value's extremes.
    from ecu.xcp.memory import check_limits

    space = tune.SPACES[controller]
    for corner in (1, 2):
        point = {key: bounds[corner - 1] for key, *bounds in space}
        check_limits(calibration.load(overrides=tune.overrides(point)))


def test_an_ecu_set_is_held_in_every_evaluation_and_written_into_the_file(tmp_path, monkeypatch, capsys):
    # `etc-bench tune --ecu-set sbcklf.friction_sign=estimate`: every run of the objective gets the
    # printed friction sign beside the searched values (the runs are recorded from the forked
    # worker into a file), and the calibration written carries it and says so in its header
    from bench.cli import main

    seen = tmp_path / "seen"

    def recorded(controller, scenario, seed, ecu_set):
        with open(seen, "a") as fh:
            fh.write(f"{ecu_set.get('sbcklf.friction_sign', '-')} {'sbcklf.fuzzy_k1_peaks' in ecu_set}\n")
        raise ValueError("not run")                # the objective's penalty: nothing simulated

    monkeypatch.setattr(tune, "_run", recorded)
    out = tmp_path / "t.toml"
    assert main(["tune", "--controllers", "sbcklf", "--budget", "6", "--jobs", "1",
                 "--ecu-set", "sbcklf.friction_sign=estimate", "--out", str(out)]) == 0
    assert seen.read_text().splitlines() == ["estimate True"] * 6
    assert calibration.load(out)["sbcklf"]["friction_sign"] == "estimate"
    assert calibration.load(out)["bc"]["friction_sign"] == "desired"          # only what was set
    assert "# with --ecu-set sbcklf.friction_sign=estimate" in out.read_text().splitlines()[:6]


@pytest.mark.parametrize("setting, needle", [("sbcklf.friction_sign=sometimes", "friction_sign must be one of"),
                                             ("nope.k1=3", "unknown calibration key 'nope.k1'"),
                                             ("sbcklf.friction_sign", "expects NAME=VALUE")])
def test_a_bad_ecu_set_is_one_line_before_any_tuning(tmp_path, capsys, setting, needle):
    from bench.cli import main

    code = main(["tune", "--controllers", "sbcklf", "--budget", "6", "--ecu-set", setting,
                 "--out", str(tmp_path / "t.toml")])
    out, err = capsys.readouterr()
    assert code == 1 and len(err.splitlines()) == 1 and needle in err, err
    assert "tuning" not in out and not (tmp_path / "t.toml").exists()
