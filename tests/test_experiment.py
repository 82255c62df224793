"""etc-bench's experiment end to end (quick scenarios): results.json, figures, analyze agrees."""

import json
import math
import re
import subprocess
import sys
import time

import pytest

pytestmark = pytest.mark.slow

KEYS = {"controller", "test", "max_deg", "rms_deg", "sseb_deg", "teb_deg", "response_s", "seed",
        "noise", "raw_rms_deg", "duration_s", "wall_s", "log",
        "demand_max_deg", "demand_rms_deg", "demand_response_s", "demand_response_limit_s", "target_lag_ms"}


#: The fixture's controllers: sbcklf alone. Every check below needs a run of each test by sbcklf
#: (the paper's SBCKLF column, analyze against its test1 and test2 logs, the step and close
#: limits); a second controller (pid, until now) doubled the runs, their logs read, figures
#: drawn and in-process checks, for nothing a check asks of it. That an experiment runs every
#: controller named, two at a time, is what the Ctrl-C and SIGTERM tests below see: two logs of
#: two controllers under way.
CONTROLLERS = ("sbcklf",)
TESTS = ("test1-quick", "test2-quick", "step", "close")


@pytest.fixture(scope="module")
def experiment(tmp_path_factory):
    out = tmp_path_factory.mktemp("exp")
    proc = subprocess.run([sys.executable, "-m", "bench", "--quick", "--controllers", ",".join(CONTROLLERS),
                           "--tests", "test1,test2,step,close", "--out", str(out), "--no-progress"],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    return out, proc.stdout, json.loads((out / "results.json").read_text())


def test_results_json_has_one_object_per_run_with_the_keys(experiment):
    out, _, results = experiment
    assert isinstance(results, list) and len(results) == len(CONTROLLERS) * len(TESTS)
    for r in results:
        assert KEYS <= set(r), KEYS - set(r)
        assert r["noise"] == "bimodal" and r["seed"] == 0
        assert r["plant"] == "bench"                         # the default plant, named
        # the default noise level, measured, plus the bench unit's own sensor errors: coloured
        # 0.12 deg RMS and an EOL bias of 0.22 deg + 0.34 % of the angle (plant/units/bench.toml)
        assert 0.95 < r["raw_rms_deg"] < 1.25
        assert r["matches_inprocess"] is True               # the bus run equals the in-process run
        assert r["missing_steps"] == 0
        if r["test"] != "close":
            # measured by cross-correlation from the log alone: the lag of the ECU's target behind
            # the pedal (19 ms with the 10 ms pedal's B-spline; issue 11's goal is <= 2 ms)
            assert math.isfinite(r["target_lag_ms"]) and abs(r["target_lag_ms"]) <= 2.0
            assert r["demand_rms_deg"] >= r["rms_deg"] - 0.05
    assert {(r["controller"], r["test"]) for r in results} == {(c, t) for c in CONTROLLERS for t in TESTS}


def test_figures_are_written(experiment):
    out, _, results = experiment
    for r in results:
        assert (out / f"{r['controller']}-{r['test']}.png").stat().st_size > 10_000
    for name in ("fuzzy-surfaces.png", "noise-density.png", "overview.png"):
        assert (out / name).stat().st_size > 10_000


def test_the_figures_listed_are_the_figures_written(tmp_path):
    # etc-bench --tests step printed "figures: ..., OUT/overview.png", which it never drew (the
    # overview is of test 1 and test 2 only), or which was an earlier experiment's
    import argparse

    from bench.experiment import _figures

    step = {"controller": "pid", "test": "step", "max_deg": 30.0, "rms_deg": 4.0}
    figs = _figures([step], {}, tmp_path, argparse.Namespace(noise="bimodal", noise_level=1.0))
    assert tmp_path / "overview.png" not in figs and not (tmp_path / "overview.png").exists()
    assert all(f.exists() for f in figs if f.name != "pid-step.png")       # (the run's: drawn as it ended)


def test_the_noise_figure_of_a_run_without_white_noise_is_drawn(tmp_path):
    # etc-bench --noise-level 0: every run went, then the noise figure's model density raised
    # ValueError ("a constant zero and has no density"), a traceback, and no results.json
    import numpy as np

    from bench import plots
    from plant.noise import make_noise

    errors = np.random.default_rng(0).normal(0.3, 0.05, 5000)          # the unit's bias and the tracks' noise
    plots.noise_density(errors, make_noise("bimodal", 0.0), tmp_path / "noise-density.png")
    assert (tmp_path / "noise-density.png").stat().st_size > 10_000
    plots.noise_density(np.full(100, 0.25), make_noise("gaussian", 0.0), tmp_path / "flat.png")
    assert (tmp_path / "flat.png").exists()


def test_tables_print_ours_beside_the_paper(experiment):
    _, stdout, _ = experiment
    assert "Test 1 (trapezium)" in stdout and "Test 2 (sine" in stdout and "Step 20 -> 50 deg" in stdout
    assert stdout.count("vs ECU target (controller tracking") == 2 and stdout.count("vs driver demand (ETC_PEDAL") == 2
    assert "Closing move 88 -> 2 deg" in stdout
    assert "1.745" in stdout          # the paper's SBCKLF test 1 MAX in the adjacent column
    assert "ranking on test2-quick by RMS" in stdout


def _analyze(capsys, *args):
    """etc-bench analyze ARGS in this process (bench.cli.main, what python -m bench runs; the
    command's own process is the experiment fixture's and the signal tests'): (exit code,
    stdout, stderr)."""
    from bench.cli import main

    capsys.readouterr()
    code = main(["analyze", *args])
    out = capsys.readouterr()
    return code, out.out, out.err


def test_analyze_scores_a_log_as_the_experiment_did(experiment, capsys):
    _, _, results = experiment
    r = next(x for x in results if x["controller"] == "sbcklf" and x["test"] == "test2-quick")
    code, stdout, stderr = _analyze(capsys, r["log"])
    assert code == 0, stderr
    m = re.search(r"MAX ([\d.]+) deg\s+RMS ([\d.]+) deg", stdout)
    assert float(m.group(1)) == pytest.approx(r["max_deg"], abs=1e-4)
    assert float(m.group(2)) == pytest.approx(r["rms_deg"], abs=1e-4)


def test_analyze_json_is_the_record_the_run_wrote(experiment, tmp_path, capsys):
    _, _, results = experiment
    r = next(x for x in results if x["controller"] == "sbcklf" and x["test"] == "test1-quick")
    code, _, stderr = _analyze(capsys, r["log"], "--json", str(tmp_path / "a.json"))
    assert code == 0, stderr
    a = json.loads((tmp_path / "a.json").read_text())
    for key in ("max_deg", "rms_deg", "sseb_deg", "demand_max_deg", "demand_rms_deg", "target_lag_ms",
                "demand_response_s", "response_s", "steps", "missing_steps"):
        assert a[key] == pytest.approx(r[key]), key


def _scores_from_cantools(log) -> dict:
    """MAX, RMS, SSEB and TEB of one lockstep log against the ECU's target and the driver's
    demand, from python-can's reader, cantools' decode and the definitions as the README and
    bench/metrics.py's docstring state them, with none of the bench's code: a step is a
    millisecond of simulated time (the lockstep log's timestamps), its true angle the TRUTH
    frame of that tick, its target the STATUS frame answering it (0.25 ms later); the demand is
    APP1's pedal position (0.5..4.5 V) times 90 deg, within the target's 2..88 deg, linear
    between the ticks the ETC_PEDAL frames were sent in; scoring starts where the reference
    first differs from its first value by more than 0.5 deg; a sample is steady when the
    reference stayed within 0.25 deg of its value over the 0.3 s before it."""
    import can
    import cantools
    import numpy as np

    import dbc

    db = cantools.database.load_file(str(dbc.DBC_PATH))
    true, target, pedal = {}, {}, {}
    with can.LogReader(log) as reader:
        for msg in reader:
            name = db.get_message_by_frame_id(msg.arbitration_id).name
            if name not in ("ETC_PLANT_TRUTH", "ETC_ECU_STATUS", "ETC_PEDAL"):
                continue
            values = db.decode_message(msg.arbitration_id, msg.data, decode_choices=False)
            if name == "ETC_PLANT_TRUTH":
                true[round(msg.timestamp * 1e3)] = values["TrueAngle_deg"]
            elif name == "ETC_ECU_STATUS":
                target[round((msg.timestamp - 0.25e-3) * 1e3)] = values["TargetAngle_deg"]
            else:
                pedal[round(msg.timestamp * 1e3)] = values["APP1_Voltage"]
    ticks = np.array(sorted(set(true) & set(target)))
    assert len(ticks) == len(true) and ticks[-1] - ticks[0] == len(ticks) - 1   # every tick scored
    theta = np.array([true[k] for k in ticks])
    ks = np.array(sorted(pedal))
    demand = np.interp(ticks, ks, np.clip((np.array([pedal[k] for k in ks]) - 0.5) / 4.0 * 90.0, 2.0, 88.0))
    demand[ticks < ks[0]] = np.nan
    out = {}
    for prefix, ref in (("", np.array([target[k] for k in ticks])), ("demand_", demand)):
        ok = np.isfinite(ref)
        th, ref = theta[ok], ref[ok]
        start = np.nonzero(np.abs(ref - ref[0]) > 0.5)[0][0]
        steady = np.array([i >= 300 and np.all(np.abs(ref[i - 300:i + 1] - ref[i]) <= 0.25)
                           for i in range(len(ref))])[start:]
        eps = (th - ref)[start:]
        out[prefix + "max_deg"] = np.abs(eps).max()
        out[prefix + "rms_deg"] = np.sqrt(np.mean(eps ** 2))
        out[prefix + "sseb_deg"] = np.abs(eps[steady]).max() if steady.any() else math.nan
        out[prefix + "teb_deg"] = np.abs(eps[~steady]).max() if (~steady).any() else math.nan
    return out


def test_every_score_is_what_cantools_and_numpy_make_of_the_log(experiment):
    """Each run's MAX, RMS, SSEB and TEB against both references, recomputed from its bus log
    without the bench's reader or metrics, equal those results.json holds (null there: NaN, a
    bound without samples)."""
    _, _, results = experiment
    for r in results:
        for key, value in _scores_from_cantools(r["log"]).items():
            held = math.nan if r[key] is None else r[key]
            assert held == pytest.approx(value, rel=1e-9, abs=1e-12, nan_ok=True), (r["test"], key)


def test_close_is_scored_against_its_time_optimal_limit(experiment):
    _, _, results = experiment
    for r in (x for x in results if x["test"] == "close"):
        assert r["close_limit_s"] < r["close_settle_s"] and isinstance(r["close_pass"], bool)


def test_step_response_is_compared_with_the_time_optimal_limit(experiment):
    _, _, results = experiment
    for r in (x for x in results if x["test"] == "step"):
        assert r["rising_edges"] == 1
        assert 0 < r["response_limit_s"] < 0.05           # bang-bang 20 -> 50 deg crosses 90 % in 41 ms
        assert r["response_s"] >= r["response_limit_s"]    # nothing beats the time-optimal motion
        assert r["demand_response_s"] >= r["demand_response_limit_s"]


def test_unknown_controller_and_test_are_one_line_errors():
    for args in (["--controllers", "nope"], ["--tests", "test9"]):
        proc = subprocess.run([sys.executable, "-m", "bench", *args], capture_output=True, text=True, timeout=60)
        assert proc.returncode == 1 and "Traceback" not in proc.stderr
        assert proc.stderr.strip().count("\n") == 0 and "error" in proc.stderr


def test_the_kernels_are_compiled_once_before_the_runs_start(tmp_path, monkeypatch, capsys):
    # on a cold cache (a fresh checkout) the experiment's process compiles them, one line each,
    # so that the nodes of its parallel runs load numba's cache instead of compiling side by side
    from bench import runner
    from bench.cli import main
    from dbc.cli import UsageError
    from ecu import estimation
    import plant.node

    order = []
    monkeypatch.setattr(estimation, "warm_up", lambda prog: order.append(("ecu kernels", prog)))
    monkeypatch.setattr(plant.node, "compile_kernels", lambda params: order.append(("plant kernels", params.J)))

    def run(spec, logs):
        order.append(("run", spec.controller))
        raise UsageError("not run here")

    monkeypatch.setattr(runner, "run", run)
    code = main(["--controllers", "pid,bc", "--tests", "step", "--jobs", "1", "--out", str(tmp_path), "--no-progress"])
    assert code == 1 and "not run here" in capsys.readouterr().err
    from plant import units

    assert order == [("ecu kernels", "etc-bench"), ("plant kernels", units.load("bench").params.J),
                     ("run", "pid"), ("run", "bc")]
    # etc-bench run as well (the plant's kernels for Table 1's unit: their types, not its values)
    order.clear()
    code = main(["run", "--controller", "pid", "--scenario", "step", "--out", str(tmp_path)])
    assert code == 1 and "not run here" in capsys.readouterr().err
    assert order == [("ecu kernels", "etc-bench"), ("plant kernels", 0.0021), ("run", "pid")]


def test_perf_and_tune_compile_the_kernels_before_they_time_or_fork(tmp_path, monkeypatch, capsys):
    # perf times in-process steps and tune forks workers that run in-process simulations: both
    # compile (or load) the nodes' kernels first, with their one line on a cold cache
    from bench import perf, tune
    from bench.cli import main
    from dbc.cli import UsageError
    from ecu import estimation
    import plant.node

    order = []
    monkeypatch.setattr(estimation, "warm_up", lambda prog: order.append(("ecu kernels", prog)))
    monkeypatch.setattr(plant.node, "compile_kernels", lambda params: order.append(("plant kernels",)))

    def stop(what):
        def fn(*args, **kwargs):
            order.append((what,))
            raise UsageError("not run here")
        return fn

    monkeypatch.setattr(perf, "run", stop("perf"))
    monkeypatch.setattr(perf, "inprocess_speed", stop("inprocess"))
    monkeypatch.setattr(tune, "process_pool", stop("tune's pool"))
    for argv, last in ((["perf", "--controllers", "pid"], "perf"), (["perf", "--inprocess"], "inprocess"),
                       (["tune", "--controllers", "pid", "--out", str(tmp_path / "t.toml")], "tune's pool")):
        order.clear()
        assert main(argv) == 1 and "not run here" in capsys.readouterr().err
        assert order == [("ecu kernels", "etc-bench"), ("plant kernels",), (last,)], argv


def _nodes(bench_pid: int) -> list[str]:
    """The pids of the ecu and plant processes of the etc-bench process ``bench_pid``: the
    children of its node server (bench.nodes), from ps."""
    table = [line.split() for line in subprocess.run(["ps", "-eo", "pid,ppid,comm"], capture_output=True,
                                                      text=True).stdout.splitlines()[1:]]
    servers = {pid for pid, ppid, _ in table if ppid == str(bench_pid)}
    return [pid for pid, ppid, comm in table if ppid in servers and comm in ("ecu", "plant")]


def _two_runs_under_way(proc, logs) -> None:
    """Wait (up to 120 s) until the first two runs are under way: their two logs opened (by their
    plants, started once their ECUs were on the bus) and their four nodes running."""
    deadline = time.monotonic() + 120
    while (len(list(logs.glob("*.blf"))) < 2 or len(_nodes(proc.pid)) < 4) and time.monotonic() < deadline:
        time.sleep(0.05)


def test_a_ctrl_c_ends_the_experiment_without_starting_the_queued_runs(tmp_path):
    # three runs, two at a time: a Ctrl-C to the terminal's process group once the first two
    # have started ends those two (their nodes have it too) and starts no third; one line, 130
    import signal

    from support import bench_process, signalled

    out = tmp_path / "out"
    with bench_process(["--controllers", "pid,bc,stbc", "--tests", "test1", "--out", str(out), "--no-progress"],
                       group=True, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL)) as proc:
        _two_runs_under_way(proc, out / "logs")               # (SIGINT's default, as a shell's job)
        err = signalled(proc, signal.SIGINT, group=True)
    assert proc.returncode == 130 and err.splitlines()[-1] == "etc-bench: interrupted", err
    assert "Traceback" not in err
    assert len(list((out / "logs").glob("*.blf"))) == 2 and not (out / "results.json").exists()


def test_a_sigterm_ends_the_experiment_and_its_nodes(tmp_path):
    # SIGTERM to etc-bench alone (a CI job's time-out): its nodes do not get it, so the bench
    # stops them; no node, no temporary folder is left, the runs under way are logged, 143
    import os
    import signal

    from support import bench_process, signalled

    out, tmp = tmp_path / "out", tmp_path / "tmp"
    tmp.mkdir()
    with bench_process(["--controllers", "pid,bc,stbc", "--tests", "test1", "--out", str(out), "--no-progress"],
                       env={**os.environ, "TMPDIR": str(tmp)}) as proc:
        _two_runs_under_way(proc, out / "logs")
        nodes = _nodes(proc.pid)
        err = signalled(proc, signal.SIGTERM)
    assert proc.returncode == 143 and err.splitlines()[-1] == "etc-bench: terminated", err
    assert "Traceback" not in err
    assert len(nodes) >= 4
    assert not any(os.path.exists(f"/proc/{pid}") for pid in nodes)
    assert list(tmp.iterdir()) == []
    assert len(list((out / "logs").glob("*.blf"))) == 2 and not (out / "results.json").exists()
