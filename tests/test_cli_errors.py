"""What bad input gets: a one-line error, a non-zero exit, no traceback, logs complete so far."""

import functools
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest

from bench import runner
from bench.logs import read_log
from dbc.bus import fresh_udp_group

pytestmark = pytest.mark.slow


def run(module, *args, timeout=60):
    return subprocess.run([sys.executable, "-m", module, *args], capture_output=True, text=True, timeout=timeout)


@pytest.fixture
def forked(tmp_path_factory):
    """``forked(NODE, *ARGS)``: ``python -m NODE ARGS`` (ecu, plant) as bench.nodes forks it for
    the bench's runs (the same main(argv) and interpreter exit, its stderr and exit code; no
    interpreter start-up and imports each), for what a node does on the bus and at its exit, as
    a CompletedProcess (stdout: empty, a forked node's is /dev/null)."""
    from bench.nodes import Node

    folder = tmp_path_factory.mktemp("forked")
    count = iter(range(1_000_000))

    def call(module, *args, timeout=60):
        node = Node(module, list(args), folder / f"{module}-{next(count)}.err")
        try:
            code = node.wait(timeout)
            if code is None:
                raise subprocess.TimeoutExpired([module, *args], timeout)
        finally:
            node.stop(grace_s=0)
        return subprocess.CompletedProcess([module, *args], code, "", node.stderr())
    return call


@pytest.fixture
def here(monkeypatch, capsys, caplog):
    """``here(MODULE, *ARGS)``: ``python -m MODULE ARGS`` (ecu, plant, bench) run in this
    process, for what fails before a node is on the bus (no interpreter start-up and imports
    each time), as a CompletedProcess for :func:`assert_one_line_error`: argparse's usage
    errors (SystemExit) are its exit code, and what the command logs at WARNING or above (the
    nodes' logging.basicConfig: WARNING to stderr as "PROG: message"; python-can's "not
    properly shut down" from a half-built bus) is on its stderr after what it printed. With
    ``collect=True`` the garbage is collected before and after the call (0.1 s or more each in a
    test process), so that a __del__ that warns does it within the call, as a process's would
    by its exit."""
    import gc
    import importlib
    import logging

    monkeypatch.setattr(signal, "signal", lambda *a: None)   # keep pytest's handlers (the CLI installs its own)

    def call(module, *args, collect=False):
        main = importlib.import_module(f"{module}.cli").main
        if collect:
            gc.collect()
        capsys.readouterr()
        caplog.clear()
        try:
            code = main(list(args))
        except SystemExit as exc:                 # argparse: 2 for a usage error
            code = exc.code
        if collect:
            gc.collect()
        out = capsys.readouterr()
        prefix = {"ecu": "ecu: ", "plant": "plant: "}.get(module, "")   # (etc-bench: python's last resort)
        logged = "".join(f"{prefix}{r.getMessage()}\n" for r in caplog.records if r.levelno >= logging.WARNING)
        return subprocess.CompletedProcess([module, *args], code, out.out, out.err + logged)
    return call


def fresh_bus():
    group, port = fresh_udp_group()
    return ["-i", "udp_multicast", "-c", group, "--port", str(port)]


def assert_one_line_error(proc, needle):
    assert proc.returncode != 0
    assert "Traceback" not in proc.stderr
    errors = [ln for ln in proc.stderr.splitlines() if "error" in ln]
    assert len(errors) == 1, proc.stderr
    assert needle in errors[0], proc.stderr


def test_unknown_controller(here):
    assert_one_line_error(here("ecu", *fresh_bus(), "--controller", "nope"), "unknown controller 'nope'")
    # etc-bench run says so itself, before it loads the kernels or starts a node
    proc = here("bench", "run", "--controller", "nope", *fresh_bus())
    assert_one_line_error(proc, "unknown controller 'nope' (choose from sbcklf,")
    assert "running" not in proc.stderr


def test_a_run_whose_ecu_refuses_to_start_is_its_error_and_no_plant_starts(tmp_path):
    from bench import runner

    spec = runner.RunSpec(controller="nope", scenario="step")
    with pytest.raises(runner.RunError) as err:
        runner.run(spec, tmp_path)
    assert "the ECU did not start" in str(err.value) and "unknown controller 'nope'" in str(err.value)
    assert not list(tmp_path.iterdir())                 # no plant ran: it would have written the log


def test_a_mistyped_command_is_named_with_the_closest(here):
    # 'etc-bench analyse LOG' was run as the experiment and refused as "unrecognized arguments:
    # analyse LOG", with no word of an unknown command
    proc = here("bench", "analyse", "run.blf")
    assert_one_line_error(proc, "unknown command 'analyse'; did you mean analyze? (choose from analyze, attack,")
    assert proc.returncode == 2                               # argparse's, as for any usage error
    assert_one_line_error(here("bench", "frobnicate"), "unknown command 'frobnicate' (choose from ")


def test_unknown_scenario(here):
    assert_one_line_error(here("plant", *fresh_bus(), "--scenario", "nope"), "unknown scenario 'nope'")


def test_a_plant_command_line_mistake_loads_no_kernel():
    # the one-line error comes before the node's modules: numba and the plant's kernels
    code = ("import sys; from plant.cli import main\n"
            "for args in (['--scenario', 'nope'], ['--fault', 'nope'], ['--noise', 'pink'], ['--duration', '0']):\n"
            "    assert main(args) == 1\n"
            "print(sorted(m for m in ('numba', 'plant.node', 'plant.body') if m in sys.modules))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0 and proc.stdout.strip() == "[]", proc.stdout + proc.stderr
    assert proc.stderr.count("plant: error:") == 4 and "Traceback" not in proc.stderr


def test_unknown_noise_model_and_plant_parameter(here):
    assert_one_line_error(here("plant", *fresh_bus(), "--noise", "pink"), "pink")
    assert_one_line_error(here("plant", *fresh_bus(), "--set", "Fz=1"), "Fz")


def bench_main(capsys, *args):
    """etc-bench in this process: (exit code, stderr)."""
    from bench.cli import main

    rc = main(list(args))
    return rc, capsys.readouterr().err


def assert_one_line(rc, err, needle):
    lines = [ln for ln in err.splitlines() if "error" in ln]
    assert rc == 1 and len(lines) == 1 and needle in lines[0], err


def test_a_replay_ids_list_that_names_no_id_is_said_to(tmp_path, here):
    # attack replay --ids , (or " "): the empty set of IDs filtered every frame out and the
    # error blamed the log ("LOG: no frames to replay"), after the banner with the bus open
    log = tmp_path / "run.asc"
    with can.Logger(str(log)) as w:
        w.on_message_received(can.Message(arbitration_id=0xB0, data=bytes(8), timestamp=1.0))
    for ids in (",", " , "):
        proc = here("bench", "attack", "replay", "--log", str(log), "--ids", ids, *fresh_bus())
        assert_one_line_error(proc, f"--ids names no ID: {ids!r}")
        assert len(proc.stderr.splitlines()) == 1, proc.stderr
    # a negative or wider than 29-bit ID filtered every frame out, and the error blamed the log
    for ids, shown in (("-1", "-0x1"), ("0B0,20000000", "0x20000000")):
        proc = here("bench", "attack", "replay", "--log", str(log), "--ids", ids, *fresh_bus())
        assert_one_line_error(proc, f"--ids: {shown} is not a CAN ID")



def test_a_replay_log_that_cannot_be_read_is_refused_before_the_attack_starts(tmp_path, here):
    # a malformed --log was read after the bus was open and the attack's banner printed, so the
    # one-line error came after a line saying the attack had begun; --log or --ids given to
    # another attack were ignored without a word (spoof --log run.blf records nothing)
    bad = tmp_path / "run.blf"
    bad.write_text("not a BLF file")
    proc = here("bench", "attack", "replay", "--log", str(bad), *fresh_bus())
    assert_one_line_error(proc, f"cannot read log {bad}")
    assert len(proc.stderr.splitlines()) == 1, proc.stderr
    for extra in (("--log", str(bad)), ("--ids", "0B0")):
        proc = here("bench", "attack", "spoof", *extra, "--duration", "1", *fresh_bus())
        assert_one_line_error(proc, "--log and --ids are replay's (the recording to replay), not spoof's")
        assert len(proc.stderr.splitlines()) == 1, proc.stderr


def test_attack_help_lists_the_attacks(here):
    # the description was one paragraph of bench.attack's documentation, which ends "Attacks
    # (each bounded by ...):", and the list of attacks it introduces was left out
    proc = here("bench", "attack", "--help")
    assert proc.returncode == 0
    for name in ("spoof", "replay", "flood", "fuzz", "garble", "sync", "bruteforce"):
        assert re.search(rf"^{name} +\S", proc.stdout, re.M), proc.stdout
    assert "``" not in proc.stdout

def test_a_folder_for_a_plant_file_is_named_a_folder(tmp_path, here):
    # --plant units.toml/ (a folder): "no such file", though there is one by that name
    folder = tmp_path / "unit.toml"
    folder.mkdir()
    assert_one_line_error(here("plant", *fresh_bus(), "--plant", str(folder), "--peer-timeout", "0.3"),
                          f"plant file {folder}: is a folder, not a file")
    assert_one_line_error(here("bench", "run", "--plant", str(folder), *fresh_bus()),
                          f"plant file {folder}: is a folder, not a file")


def test_the_bench_refuses_a_bad_scenario_or_noise_before_any_node_starts(capsys, tmp_path):
    out = str(tmp_path / "out")
    for args, needle in ((("run", "--scenario", "nope"), "unknown scenario 'nope'"),
                         (("run", "--noise", "pink"), "unknown noise model 'pink'"),
                         (("run", "--noise-level", "-1"), "noise level must be a finite number >= 0"),
                         (("run", "--duration", "nan"), "--duration must be a positive number of seconds"),
                         (("run", "--seed", "-5"), "seed must be a non-negative integer, got -5"),
                         (("experiment", "--seed", "-1"), "seed must be a non-negative integer, got -1"),
                         (("sweep", "--duration", "nan"), "--duration must be a positive number of seconds"),
                         (("run", "--fault", "nope"), "--fault: unknown fault 'nope'"),
                         (("run", "--plant-set", "Fz=1"), "unknown plant parameter 'Fz'"),
                         (("run", "--ecu-set", "klf.NN=2"), "did you mean klf.N?"),
                         (("run", "--inject", "gain-scale=abc"), "--inject: bad injection"),
                         (("experiment", "--noise", "pink"), "unknown noise model 'pink'"),
                         (("experiment", "--noise-level", "nan"), "got nan"),
                         (("experiment", "--controllers", ","), "no controller named in ','"),
                         (("sweep", "--tests", " , "), "no test named in ' , '")):
        rc, err = bench_main(capsys, *args, "--out", out)
        assert_one_line(rc, err, needle)
        assert "running" not in err and " runs (" not in err             # no run announced
    for value, needle in (("nan", "--seconds must be a positive number of seconds"),
                          ("1e308", "--seconds must be at most 1e+09 s")):       # (was a traceback)
        rc, err = bench_main(capsys, "perf", "--seconds", value)
        assert_one_line(rc, err, needle)
    # and the same through the installed command (no traceback, exit 1)
    assert_one_line_error(run("bench", "run", "--noise", "pink", *fresh_bus()), "unknown noise model 'pink'")


def test_counts_and_priorities_out_of_range_are_refused_not_clamped(capsys, tmp_path, monkeypatch):
    """A count below 1 (--jobs), a bitrate no classic CAN bus runs at (--bitrate), a priority outside 1..99 (0 was taken for "not
    given"), a sweep option without --sweep, an empty list that fell back to the default, a
    negative spread, a Dask scheduler that never answers: one-line errors, nothing run."""
    import bench.sweep

    monkeypatch.setattr(bench.sweep, "DASK_CONNECT_S", 0.5)
    log = tmp_path / "x.blf"
    log.write_bytes(b"")
    for args, needle in ((("tune", "--jobs", "0"), "--jobs must be at least 1, got 0"),
                         (("tune", "--sweep-seed", "5"), "--sweep-seed and --sweep-scenario need --sweep N"),
                         (("tune", "--sweep", "3", "--sweep-seed", "-1"), "--sweep-seed >= 0"),
                         (("experiment", "--jobs", "-2"), "--jobs must be at least 1, got -2"),
                         (("perf", "--controllers", ""), "no controller named in ''"),
                         (("busload", "--daq", ""), "no measurement named in ''"),     # (was the README's list)
                         (("busload", "--daq", " , "), "no measurement named in ' , '"),
                         (("periods", str(log), "--bitrate", "0"), "--bitrate must be a classic CAN bitrate, "
                                                                    "10000..1000000 bit/s (10 kbit/s to 1 Mbit/s), got 0"),
                         (("periods", str(log), "--bitrate", "100000000000"), "--bitrate must be a classic CAN "
                                                                              "bitrate, 10000..1000000 bit/s"),
                         (("periods", str(log), "--bitrate", "9999"), "got 9999"),
                         (("periods", str(log), "--bitrate", "1000001"), "got 1000001"),
                         (("daq", "--rt-priority", "0"), "--rt-priority must be in 1..99, got 0"),
                         (("cal-latency", "--rt-priority", "0"), "--rt-priority must be in 1..99, got 0"),
                         (("run", "--rt-priority", "100"), "--rt-priority must be in 1..99, got 100"),
                         (("sweep", "--n", "1", "--theta0-spread", "-1"), "theta0 spread must be a finite"),
                         (("sweep", "--n", "1", "--no-progress", "--dask", "127.0.0.1:1"),
                          "cannot reach the Dask scheduler at 127.0.0.1:1")):
        extra = ("--out", str(tmp_path / "out")) if args[0] in ("tune", "experiment", "daq", "cal-latency",
                                                                 "sweep", "run") else ()
        if args[0] == "tune":
            extra = ("--out", str(tmp_path / "t.toml"))
        rc, err = bench_main(capsys, *args, *extra)
        assert_one_line(rc, err, needle)
        assert " runs (" not in err and "tuning" not in err


def test_a_sweep_range_with_a_negative_low_end_is_its_value(capsys, tmp_path):
    # argparse takes "-40,125" (not a negative number to it) for an option: the default of
    # --temperature, given as it is printed, was "argument --temperature: expected one argument"
    out = ("--out", str(tmp_path / "out"))
    for args, needle in ((("--temperature", "-10,-40"), "temperature_C range must be finite with low <= high, "
                                                        "got -10.0..-40.0"),
                         (("--backlash", "-1,0"), "backlash_deg range must have low >= 0 deg, got -1.0..0.0"),
                         (("--supply", "0,12"), "supply_V range must have low above 1 V, got 0.0..12.0"),
                         (("--noise-level", "-1,1"), "noise_level_deg range must have low >= 0 deg RMS"),
                         (("--temperature", "-40,125", "--n", "0"), "--n must be at least 1, got 0")):
        rc, err = bench_main(capsys, "sweep", *args, *out)
        assert_one_line(rc, err, needle)
    # an option's name is never taken for a range's value
    with pytest.raises(SystemExit):
        bench_main(capsys, "sweep", "--temperature", "--n", "1", *out)
    assert "argument --temperature: expected one argument" in capsys.readouterr().err


def test_a_count_too_large_to_hold_in_memory_is_refused_before_any_work(capsys, tmp_path, monkeypatch):
    # sweep --n 1000000000 built its billion samples' tasks until the host's memory ran out (the
    # process was killed), tune --sweep 1000000000 the same (a MemoryError traceback), perf
    # --seconds 1e8 asked numpy for 745 GiB of step costs (a traceback)
    import bench.perf
    import bench.sweep
    import bench.tune
    from bench import runner

    monkeypatch.setattr(bench.sweep, "make_tasks", lambda *a, **k: pytest.fail("tasks were made"))
    monkeypatch.setattr(bench.tune, "run", lambda *a, **k: pytest.fail("tuning ran"))
    monkeypatch.setattr(bench.perf, "run", lambda *a, **k: pytest.fail("perf timed"))
    monkeypatch.setattr(runner, "compile_node_kernels", lambda *a, **k: None)
    for args, needle in ((("sweep", "--n", "1000000000", "--out", str(tmp_path / "s")),
                          "--n must be at most 100000 variants"),
                         (("tune", "--sweep", "1000000000", "--out", str(tmp_path / "t.toml")),
                          "--sweep must be at most 100000 variants, got 1000000000"),
                         (("perf", "--seconds", "1e8"), "--seconds x --rounds must be at most 3600 s"),
                         (("perf", "--seconds", "1300", "--rounds", "3"), "got 1300 x 3"),
                         (("sweep", "--batch", "0"), "--batch must be at least 1, got 0"),   # (named, with its value)
                         (("sweep", "--over-bus", "-1"), "--over-bus must be at least 0, got -1")):
        rc, err = bench_main(capsys, *args)
        assert_one_line(rc, err, needle)
        assert " runs in " not in err and "tuning" not in err


def test_an_option_the_command_would_ignore_is_refused(capsys, monkeypatch):
    # busload --daq-pid without --daq printed the schedule without a DAQ list, perf --codec
    # --inprocess (or --controllers) timed the codec alone, attack spoof --ids 0A0 spoofed all
    # it spoofs: each silently, as if the option had been taken (and attack --uds-timeout, with
    # --no-uds, would be)
    import bench.perf

    monkeypatch.setattr(bench.perf, "print_codec_cost", lambda: pytest.fail("the codec was timed"))
    for args, needle in ((("busload", "--daq-pid"), "--daq-pid needs --daq"),
                         (("perf", "--codec", "--inprocess"), "--codec measures the codec alone: no --inprocess"),
                         (("perf", "--codec", "--controllers", "pid"), "no --controllers"),
                         (("attack", "spoof", "--ids", "0A0", *fresh_bus()), "not spoof's"),
                         (("attack", "flood", "--log", "run.blf", *fresh_bus()), "--log and --ids are replay's"),
                         (("attack", "flood", "--no-uds", "--uds-timeout", "0.2", *fresh_bus()),
                          "--uds-timeout is for the UDS reads, which --no-uds leaves out"),
                         (("attack", "flood", "--uds-timeout", "0", *fresh_bus()),
                          "--uds-timeout must be in (0, 60] s, got 0"),
                         (("attack", "flood", "--uds-timeout", "nan", *fresh_bus()),
                          "--uds-timeout must be in (0, 60] s, got nan")):
        rc, err = bench_main(capsys, *args)
        assert_one_line(rc, err, needle)
        assert "etc-bench attack:" not in err                 # no attack announced, no bus opened


def test_tune_sweep_0_and_a_quantile_without_a_sweep_are_refused(capsys, tmp_path, monkeypatch):
    # --sweep 0 was taken for "not given" and ran the whole non-sweep tuning (every controller,
    # 400 evaluations each); --quantile p95 without --sweep was ignored
    import bench.tune

    calls = []
    monkeypatch.setattr(bench.tune, "run", lambda *args: calls.append(args))
    out = str(tmp_path / "t.toml")
    for args, needle in ((("--sweep", "0"), "--sweep needs N >= 1"),
                         (("--sweep", "-2"), "--sweep needs N >= 1"),
                         (("--quantile", "p95"), "--quantile, --sweep-seed and --sweep-scenario need --sweep N")):
        rc, err = bench_main(capsys, "tune", *args, "--out", out)
        assert_one_line(rc, err, needle)
    assert calls == []
    assert bench_main(capsys, "tune", "--sweep", "3", "--out", out)[0] == 0
    assert bench_main(capsys, "tune", "--controllers", "pid", "--out", out)[0] == 0
    assert [c[4] for c in calls] == [{"n": 3, "quantile": "median", "seed": 101, "scenario": "tune"}, None]


def test_tune_starts_no_more_workers_than_controllers(capsys, tmp_path, monkeypatch):
    # tune's pool forks (Python starts a fork pool's every worker at once): --jobs 1000 forked a
    # thousand copies of the process for the one controller it tunes
    import bench.tune
    from bench import runner

    asked = []

    class Stop(Exception):
        pass

    def pool(jobs, *args, **kwargs):
        asked.append(jobs)
        raise Stop
    monkeypatch.setattr(bench.tune, "process_pool", pool)
    monkeypatch.setattr(runner, "compile_node_kernels", lambda *a: None)
    with pytest.raises(Stop):
        bench_main(capsys, "tune", "--controllers", "pid", "--jobs", "1000", "--out", str(tmp_path / "t.toml"))
    assert asked == [1]


def test_an_experiment_whose_every_run_fails_keeps_the_earlier_results(tmp_path, here):
    (tmp_path / "results.json").write_text("[]\n")
    proc = here("bench", "--controllers", "pid", "--tests", "step", "--out", str(tmp_path), "--no-progress",
               "-i", "socketcan", "-c", "nosuchcan7")        # every node fails to open its bus
    assert proc.returncode == 1 and "Traceback" not in proc.stderr
    assert "all 1 runs failed; nothing written" in proc.stderr
    assert (tmp_path / "results.json").read_text() == "[]\n"
    assert not list(tmp_path.glob("*.png"))


def test_a_plant_its_frames_cannot_carry_is_refused_with_the_command_line(capsys, tmp_path, here):
    # --plant-set supply_V=1e9 ran, and failed on the plant's first ETC_SUPPLY frame: "sbcklf-step-seed0:
    # dbc.codec.FrameError: ETC_SUPPLY.SupplyVoltage_V = 1000000000.0 is outside [0, 40.95] (its log: ...)"
    out = tmp_path / "out"
    supply = ("plant parameter supply_V=1000000000.0 cannot go on the bus: ETC_SUPPLY.SupplyVoltage_V = "
              "1000000000.0 is outside [0, 40.95]")
    stop = ("plant parameter wide_open_deg=150.0 cannot go on the bus: ETC_PLANT_TRUTH.TrueAngle_deg = 150.0 "
            "is outside [-20, 111.07]")
    for args, needle in ((("run", "--plant-set", "supply_V=1e9"), supply),
                         (("experiment", "--plant-set", "supply_V=1e9"), supply),
                         (("run", "--plant", "nominal", "--plant-set", "wide_open_deg=150"), stop),
                         (("experiment", "--plant-set", "closed_deg=-30", "--plant-set", "theta0_deg=0"),
                          "plant parameter closed_deg=-30.0 cannot go on the bus"),
                         (("sweep", "--supply", "9,50"), "--supply 9,50: plant parameter supply_V=50.0 cannot go "
                                                         "on the bus: ETC_SUPPLY.SupplyVoltage_V = 50.0 is outside")):
        rc, err = bench_main(capsys, *args, "--out", str(out))
        assert_one_line(rc, err, needle)
        assert "running" not in err and " runs (" not in err and "variants x" not in err
    assert not out.exists()
    log = tmp_path / "x.asc"
    with can.Logger(str(log)) as w:
        w.on_message_received(can.Message(arbitration_id=0x7E0, data=b"\x00", timestamp=1.0))
    assert_one_line_error(here("bench", "analyze", str(log), "--plant-set", "supply_V=1e9"), supply)
    # the plant itself, before it opens its bus or its log
    proc = here("plant", *fresh_bus(), "--set", "supply_V=1e9", "--log", str(tmp_path / "p.blf"))
    assert_one_line_error(proc, supply)
    assert not (tmp_path / "p.blf").exists()


def test_a_failed_run_leaves_the_earlier_log_of_its_name_as_it_was(tmp_path):
    # a run whose plant fails kept the earlier results.json, but its plant had written over that
    # experiment's log by the same name: the results named a log that was now an empty one. The
    # plant here fails on its first ETC_SUPPLY frame, a supply that frame cannot carry: the check
    # that refuses it with the command line (plant.units.check_bus, in the bench and in the plant)
    # is taken out by a sitecustomize, in etc-bench and in the nodes it forks
    import os

    hook = tmp_path / "hook"
    hook.mkdir()
    (hook / "sitecustomize.py").write_text("import plant.units\n\nplant.units.check_bus = lambda params, codec: None\n")
    root = str(Path(__file__).resolve().parents[1])
    env = {**os.environ, "PYTHONPATH": os.pathsep.join((str(hook), root))}
    logs = tmp_path / "logs"
    logs.mkdir()
    (tmp_path / "results.json").write_text("[]\n")
    (logs / "pid-step-seed0.blf").write_bytes(b"the earlier run's log")
    proc = subprocess.run([sys.executable, "-m", "bench", "--quick", "--controllers", "pid", "--tests", "step",
                           "--out", str(tmp_path), "--no-progress", "--plant-set", "supply_V=1e9"],
                          capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 1 and "Traceback" not in proc.stderr
    failed = logs / "pid-step-seed0.failed.blf"
    assert f"is outside [0, 40.95] (its log: {failed})" in proc.stderr
    assert (logs / "pid-step-seed0.blf").read_bytes() == b"the earlier run's log"
    assert failed.stat().st_size > 0 and (tmp_path / "results.json").read_text() == "[]\n"
    assert sorted(p.name for p in logs.iterdir()) == ["pid-step-seed0.blf", "pid-step-seed0.failed.blf"]


def test_times_and_files_to_write_are_checked(tmp_path):
    from dbc.cli import UsageError, check_folder, check_seconds, check_writable

    for value in (float("nan"), float("inf"), 0.0, -1.0):
        with pytest.raises(UsageError, match="--duration must be a positive number of seconds"):
            check_seconds(value, "--duration")
    for value in (1e9 + 1, 1e308):   # (1e308 s: duration / 1 ms is infinite, no tick count)
        with pytest.raises(UsageError, match=r"--duration must be at most 1e\+09 s \(about 31 years\), got "):
            check_seconds(value, "--duration")
    check_seconds(None, "--duration")
    check_seconds(0.5, "--duration")
    check_seconds(1e9, "--duration")
    (tmp_path / "a-file").write_text("kept")
    for call, path, needle in ((check_writable, tmp_path, "is a folder, not a file"),
                               (check_writable, "/proc/no/dtc.json", "cannot create its folder"),
                               (check_writable, "/proc/cal.toml", "cannot write it"),     # root too
                               (check_folder, tmp_path / "a-file", "is a file, not a folder"),
                               (check_folder, "/proc/res", "cannot write into it")):
        with pytest.raises(UsageError, match=needle):
            call(path, "--x")
    with pytest.raises(UsageError, match="not a regular file"):   # renamed over: /dev/null would go
        check_writable("/dev/null", "--dtc-file", replaced=True)
    check_writable("/dev/null", "--save-calibration")            # written into: fine
    check_writable(tmp_path / "a-file", "--x")                # an existing file is left as it is
    assert (tmp_path / "a-file").read_text() == "kept"
    check_writable(tmp_path / "new" / "cal.toml", "--x")       # its folder made, no file left
    assert (tmp_path / "new").is_dir() and not (tmp_path / "new" / "cal.toml").exists()
    check_folder(tmp_path / "deep" / "er", "--out")          # writable, and nothing left behind
    assert not (tmp_path / "deep").exists()
    (tmp_path / "kept").mkdir()
    check_folder(tmp_path / "kept", "--out")
    assert (tmp_path / "kept").is_dir() and not list((tmp_path / "kept").iterdir())


def test_an_experiment_json_that_is_one_of_its_own_logs_or_figures_is_refused(capsys, tmp_path):
    # etc-bench experiment --json OUT/logs/pid-step-seed0.blf: the results were written over the
    # run's bus log, which was gone (exit 0); a figure's name likewise
    out = tmp_path / "out"
    for json_path, what in ((out / "logs" / "pid-step-seed0.blf", "the bus log of pid-step-seed0"),
                            (out / "pid-step.png", "a figure")):
        rc, err = bench_main(capsys, "experiment", "--controllers", "pid", "--tests", "step", "--out", str(out),
                             "--json", str(json_path), "--no-progress")
        assert_one_line(rc, err, f"--json {json_path}: is {what}")
        assert " runs (" not in err
    rc, err = bench_main(capsys, "experiment", "--controllers", "pid", "--tests", "step", "--out", str(out),
                         "--log-format", "mf4", "--json", str(out / "logs" / "pid-step-seed0.mf4.blf"))
    assert_one_line(rc, err, "is the bus log of pid-step-seed0")


def test_a_sweep_json_that_is_one_of_its_own_outputs_is_refused(capsys, tmp_path):
    # etc-bench sweep --json OUT/table.txt: the records were written, then the table over them
    out = tmp_path / "out"
    for name, what in (("table.txt", "the sweep's table"), ("worst.sh", "the sweep's worst-sample commands"),
                       ("box-test1.png", "a figure of the sweep")):
        rc, err = bench_main(capsys, "sweep", "--n", "1", "--controllers", "pid", "--tests", "test1",
                             "--out", str(out), "--json", str(out / name), "--no-progress")
        assert_one_line(rc, err, f"--json {out / name}: is {what}")
        assert " runs in " not in err and not (out.exists() and any(out.iterdir()))   # nothing run, nothing written


def test_a_duration_shorter_than_one_tick_is_refused(capsys, here, tmp_path):
    # --duration 1e-9 rounds to no tick: the plant did its start-up handshake, said "0 ticks" and
    # exited 0, and etc-bench run scored that one step ("target lag behind the demand nan ms")
    for value in ("1e-9", "0.0004"):
        needle = f"--duration {float(value):g} s is shorter than the plant's 1 ms tick"
        assert_one_line_error(here("plant", *fresh_bus(), "--duration", value, "--peer-timeout", "0.3"), needle)
        rc, err = bench_main(capsys, "run", "--duration", value, *fresh_bus())
        assert_one_line(rc, err, needle)
        assert "running" not in err
    # the sweep ran its runs of no step, printed a table of dashes, then its box plot's
    # ValueError traceback ("Number of columns must be a positive integer, not 0")
    rc, err = bench_main(capsys, "sweep", "--duration", "1e-9", "--n", "1", "--controllers", "pid", "--tests", "step",
                         "--jobs", "1", "--no-progress", "--out", str(tmp_path / "sweep"))
    assert_one_line(rc, err, "--duration 1e-09 s is shorter than the plant's 1 ms tick")
    assert " runs in " not in err


def test_a_path_under_a_file_names_the_file_in_the_way(tmp_path):
    # mkdir's "File exists" (and open's "Not a directory") read as if the output existed
    from dbc.bus import BusError
    from dbc.cli import UsageError, check_folder, check_writable
    from dbc.recorder import Recorder

    (tmp_path / "a-file").write_text("x")
    under = tmp_path / "a-file" / "sub" / "out.json"
    for call, needle in ((check_writable, f"--x {under}: cannot create its folder: {tmp_path / 'a-file'} is a file, "
                                          "not a folder"),
                         (check_folder, f"--x {under}: cannot write into it: {tmp_path / 'a-file'} is a file, "
                                        "not a folder")):
        with pytest.raises(UsageError, match=re.escape(needle)):
            call(under, "--x")
    with pytest.raises(BusError, match=re.escape(f"cannot write log {under.with_suffix('.blf')}: "
                                                 f"{tmp_path / 'a-file'} is a file, not a folder")):
        Recorder(under.with_suffix(".blf"))
    assert (tmp_path / "a-file").read_text() == "x"


def test_a_log_format_python_can_cannot_write_is_one_line(tmp_path, here):
    # .blf.gz was on the recorder's list of formats: python-can's "The file type .blf is currently
    # incompatible with gzip" came out of both nodes as a traceback
    for node in ("ecu", "plant"):
        proc = here(node, *fresh_bus(), "--peer-timeout", "0.5", "--log", str(tmp_path / "run.blf.gz"))
        assert_one_line_error(proc, f"unknown log format '.blf.gz' for {tmp_path / 'run.blf.gz'}")
    assert not list(tmp_path.iterdir())


def test_the_nodes_check_times_and_files_before_they_start(tmp_path, here):
    for module, args, needle in (
            ("plant", ("--duration", "nan"), "--duration must be a positive number of seconds, got nan"),
            ("plant", ("--peer-timeout", "0"), "--peer-timeout must be a positive number of seconds, got 0"),
            ("plant", ("--duration", "1e308"), "--duration must be at most 1e+09 s (about 31 years), got 1e+308"),
            ("ecu", ("--peer-timeout", "-1"), "--peer-timeout must be a positive number of seconds, got -1"),
            ("ecu", ("--save-calibration", str(tmp_path)), "--save-calibration"),
            ("ecu", ("--dtc-file", "/proc/no/dtc.json"), "--dtc-file"),
            ("ecu", ("--dtc-file", "/dev/null"), "/dev/null: not a regular file")):
        proc = here(module, *args, *fresh_bus())
        assert_one_line_error(proc, needle)
        assert "controller sbcklf on" not in proc.stderr and " on udp_multicast" not in proc.stderr


def test_an_empty_file_name_is_refused_not_taken_for_none(here):
    # --log "$LOG" with LOG unset: the node ran with no log at all (the record lost), and
    # ecu --write-a2l "" started the ECU on the bus instead of writing; --key-file "" took the
    # development key
    for node, options in (("ecu", ("--log", "--write-a2l", "--key-file", "--dtc-file", "--save-calibration",
                                   "--calibration", "--dbc")),
                          ("plant", ("--log", "--key-file", "--dbc"))):
        for option in options:
            proc = here(node, *fresh_bus(), "--peer-timeout", "0.3", option, "")
            assert proc.returncode == 2, (option, proc.stderr)
            assert_one_line_error(proc, f"argument {option}: an empty file name")


def test_a_node_file_named_twice_is_refused_before_anything_is_written(tmp_path, here):
    # ecu --log run.blf --save-calibration run.blf (or --dtc-file run.blf): the log was replaced by
    # the working page at the exit; plant --scenario pedal.csv --log pedal.csv wrote the bus log
    # over the pedal replay it was reading
    pedal = tmp_path / "pedal.csv"
    pedal.write_text("time_s,pedal\n0,0.1\n1,0.2\n")
    log = str(tmp_path / "run.log")
    for node, args, needle in (
            ("ecu", ("--log", log, "--save-calibration", log), f"--log {log} and --save-calibration {log}: the same file"),
            ("ecu", ("--dtc-file", log, "--log", log), f"--log {log} and --dtc-file {log}: the same file"),
            ("ecu", ("--calibration", str(pedal), "--dtc-file", str(pedal)), "--dtc-file"),
            ("plant", ("--scenario", str(pedal), "--log", str(tmp_path / "." / "pedal.csv")),
             f"--log {tmp_path / '.' / 'pedal.csv'} and --scenario {pedal}: the same file")):
        proc = here(node, *fresh_bus(), "--peer-timeout", "0.3", *args)
        assert_one_line_error(proc, needle)
    assert pedal.read_text() == "time_s,pedal\n0,0.1\n1,0.2\n" and not Path(log).exists()


def test_every_bench_output_is_checked_before_the_command_runs(capsys, tmp_path):
    (tmp_path / "a-file").write_text("x")
    for args, needle in ((("--out", "/proc/res", "--controllers", "pid", "--tests", "step"),
                          "--out /proc/res: cannot write into it"),
                         (("--json", "/proc/r.json", "--controllers", "pid", "--out", str(tmp_path / "o")),
                          "--json /proc/r.json: cannot write it"),
                         (("run", "--out", str(tmp_path / "a-file")), "is a file, not a folder"),
                         (("sweep", "--out", "/proc/sw", "--n", "2"), "cannot write into it"),
                         (("tune", "--out", str(tmp_path)), "is a folder, not a file"),
                         (("perf", "--codec", "--json", "/proc/p.json"), "cannot write it"),
                         (("analyze", str(tmp_path / "a-file"), "--json", "/proc/a.json"), "cannot write it")):
        rc, err = bench_main(capsys, *args)
        assert_one_line(rc, err, needle)
        assert " runs (" not in err


def test_an_unknown_calibration_key_names_the_closest_and_its_section():
    from ecu import calibration

    with pytest.raises(calibration.CalibrationError) as err:
        calibration.load(overrides={"klf.NN": "3"})
    assert "'klf.NN'; did you mean klf.N? ([klf] has N, cell_width_deg," in str(err.value)
    with pytest.raises(calibration.CalibrationError) as err:
        calibration.load(overrides={"sbclf.velocity_filter_hz": "3"})     # a typo of the section
    assert "did you mean sbcklf.velocity_filter_hz or " in str(err.value)
    assert "(sections: model, sensing," in str(err.value)
    with pytest.raises(calibration.CalibrationError) as err:
        calibration.load(overrides={"nothing": "3"})
    assert "did you mean" not in str(err.value) and "a key is SECTION.KEY" in str(err.value)


def test_unknown_interface_is_refused_by_the_argument_parser(here):
    proc = here("plant", "-i", "no_such_interface")
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert "invalid choice" in proc.stderr


def test_unusable_channel(here, forked):
    proc = here("ecu", "-i", "socketcan", "-c", "nosuchcan7")
    assert_one_line_error(proc, "cannot open socketcan nosuchcan7")
    # a group that is no address, or a unicast address (the socket refuses to join it: an
    # OSError as the cause): the error line is all of stderr (python-can's "was not properly
    # shut down", from the half-built bus, came after it); the last through a real process
    # (forked as the bench's nodes are), whose exit would print a warning still pending
    in_process = functools.partial(here, collect=True)
    for node, group, why, start in (("ecu", "not-an-address", "", in_process),
                                    ("plant", "not-an-address", "", in_process),
                                    ("ecu", "10.0.0.1", "could not create or configure socket ([Errno 22]", forked)):
        proc = start(node, "-i", "udp_multicast", "-c", group, "--port", "40999")
        assert_one_line_error(proc, f"cannot open udp_multicast {group} port 40999 hop_limit 0: {why}")
        assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr


def test_a_malformed_canrc_is_one_line_naming_the_file(tmp_path, monkeypatch, here):
    # python-can's config file (~/.canrc, found through HOME, when the bus is configured):
    # configparser's three-line message was printed as it was, the file and line on the second
    # and third
    (tmp_path / ".canrc").write_text("interface = udp_multicast\n")            # no [default]
    for name in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))
    proc = here("ecu", "--peer-timeout", "0.5")
    assert_one_line_error(proc, "bad bus configuration: File contains no section headers. file: ")
    assert str(tmp_path / ".canrc") in proc.stderr and len(proc.stderr.strip().splitlines()) == 1, proc.stderr


def test_a_bitrate_that_is_not_a_number_of_bits_is_one_line(monkeypatch, here):
    # CAN_BITRATE=fast (or a config file's bitrate = 1M) stays text in python-can's configuration:
    # the ECU's bus description ('// 1000') was a TypeError traceback; -b 0 and -b -5 were taken
    with monkeypatch.context() as env:
        env.setenv("CAN_INTERFACE", "socketcan")
        env.setenv("CAN_CHANNEL", "nosuchcan7")
        env.setenv("CAN_BITRATE", "fast")
        proc = here("ecu", "--peer-timeout", "0.5")
    assert_one_line_error(proc, "bad bus configuration: bitrate 'fast' is not a number of bit/s >= 1")
    for node, value in (("ecu", "0"), ("plant", "-5")):
        assert_one_line_error(here(node, *fresh_bus(), "-b", value, "--peer-timeout", "0.5"),
                              f"bad bus configuration: bitrate {value} is not a number of bit/s >= 1")


def test_a_bad_port_without_an_interface_is_one_line(tmp_path, monkeypatch, here):
    # with no -i (nor CAN_INTERFACE, nor a config file) python-can's configuration is loaded a
    # second time with udp_multicast: its port check there was a ValueError traceback
    for name in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))
    for node, args, why in (("ecu", ("--port", "99999"), "port 99999 is not a UDP port"),
                            ("plant", ("--bus-kwargs", "port=abc"), "Port config must be a number")):
        assert_one_line_error(here(node, *args, "--peer-timeout", "0.5"), f"bad bus configuration: {why}")
    # python-can's own message for a port out of its range, "must be inside 0-65535", also for 0
    # and 65535, which it refuses
    for node, port in (("ecu", "0"), ("plant", "65535"), ("ecu", "-3")):
        proc = here(node, "-i", "udp_multicast", "--port", port, "--peer-timeout", "0.5")
        assert_one_line_error(proc, f"bad bus configuration: port {port} is not a UDP port 1..65534")


def test_a_run_passes_every_bus_argument_on_to_its_nodes():
    # etc-bench run/experiment passed -i, -c, -b, --port and --bus-kwargs to the nodes, and
    # dropped --timing, --fd and --data-bitrate without a word (the nodes ran the default rate)
    from bench.cli import build_parser
    from bench.commands.common import bus_args
    from ecu.cli import build_parser as ecu_parser

    timing = ["f_clock=80000000", "nom_brp=2", "nom_tseg1=31", "nom_tseg2=8", "nom_sjw=8",
              "data_brp=2", "data_tseg1=15", "data_tseg2=4", "data_sjw=4"]
    for command in ("run", "experiment"):
        args = build_parser().parse_args([command, "-i", "socketcan", "-c", "vcan0", "--fd", "--data-bitrate",
                                          "2000000", "--timing", *timing, "--bus-kwargs", "receive_own_messages=True"])
        node = ecu_parser().parse_args(bus_args(args))
        for key in ("interface", "channel", "fd", "data_bitrate", "timing", "bus_kwargs"):
            assert getattr(node, key, None) == getattr(args, key), key


def test_a_run_with_bus_options_but_no_bus_named_is_on_a_fresh_group(tmp_path, here, monkeypatch):
    # etc-bench run -b 500000 (no -i, -c or --port) gave the nodes "-b 500000" alone: they took
    # their bus from python-can's configuration (here CAN_INTERFACE=nope: "the ECU did not
    # start") or the default group every hand-run node is on, not the fresh group the help says
    # (etc-bench in this process, its nodes forked by bench.nodes in its environment, as
    # etc-bench's own are)
    monkeypatch.setenv("CAN_INTERFACE", "nope")
    proc = here("bench", "run", "--controller", "pid", "--scenario", "step", "--duration", "0.2",
                "--out", str(tmp_path), "-b", "500000", "--bus-kwargs", "hop_limit=0")
    assert proc.returncode == 0, proc.stderr
    assert "pid on step, plant bench: 200 steps" in proc.stdout
    from bench.cli import build_parser
    from bench.commands.common import bus_args, bus_options

    args = build_parser().parse_args(["experiment", "-b", "500000", "--fd"])
    assert bus_args(args) is None and bus_options(args) == ["-b", "500000", "--fd"]
    args = build_parser().parse_args(["experiment", "-c", "239.1.2.3", "-b", "500000"])
    assert bus_args(args) == ["-c", "239.1.2.3", "-b", "500000"] and bus_options(args) == []


def test_a_run_on_the_virtual_interface_is_refused_before_it_starts(tmp_path, here):
    # python-can's virtual bus reaches no other process: a run's ECU and plant (two processes)
    # never met on it, and after 5 s the plant's "is the ECU running on this bus?" said otherwise
    for args in (("run", "--scenario", "step"), ("experiment", "--tests", "step", "--controllers", "pid"),
                 ("daq",), ("cal-latency",)):
        start = time.monotonic()
        proc = here("bench", *args, "--out", str(tmp_path / "out"), "-i", "virtual", "-c", "x")
        assert_one_line_error(proc, "-i virtual: python-can's in-process bus")
        assert "running" not in proc.stderr and time.monotonic() - start < 3, proc.stderr


def test_missing_and_malformed_dbc(tmp_path, here):
    assert_one_line_error(here("ecu", *fresh_bus(), "--dbc", str(tmp_path / "no.dbc")), "DBC file not found")
    bad = tmp_path / "bad.dbc"
    bad.write_text("BO_ x\n")
    assert_one_line_error(here("plant", *fresh_bus(), "--dbc", str(bad)), "malformed DBC")


def test_a_dbc_without_what_secoc_needs_is_one_line_at_either_node(tmp_path, here):
    # was a KeyError traceback at both nodes' start (no sync message) and, for a sync Value of
    # 32 bits, a traceback out of the ECU's loop at its first sync request
    text = Path(dbc_path()).read_text()
    nosync = tmp_path / "nosync.dbc"
    nosync.write_text(text.replace(text[text.index("BO_ 992 ETC_SECOC_ECU"):text.index("BO_ 1000 ETC_SECOC_PLANT")], ""))
    narrow = tmp_path / "narrow.dbc"
    narrow.write_text(text.replace("SYE_Value : 4|36@1+ (1,0) [0|68719476735]", "SYE_Value : 4|32@1+ (1,0) [0|4294967295]"))
    for node, path, needle in (("ecu", nosync, "lacks message(s): ETC_SECOC_ECU"),
                               ("plant", nosync, "lacks message(s): ETC_SECOC_ECU"),
                               ("ecu", narrow, "ETC_SECOC_ECU is not laid out as in etc.dbc")):
        proc = here(node, *fresh_bus(), "--peer-timeout", "0.5", "--dbc", str(path))
        assert_one_line_error(proc, needle)
        assert " on udp_multicast" not in proc.stderr            # refused before the bus


def dbc_path():
    import dbc

    return dbc.DBC_PATH


def test_missing_and_malformed_csv(tmp_path, here):
    assert_one_line_error(here("plant", *fresh_bus(), "--scenario", str(tmp_path / "none.csv")), "not found")
    bad = tmp_path / "bad.csv"
    bad.write_text("time_s,pedal\n0,0.1\n0.5,abc\n")
    assert_one_line_error(here("plant", *fresh_bus(), "--scenario", str(bad)), "bad.csv:3")
    nocol = tmp_path / "nocol.csv"
    nocol.write_text("t,x\n0,1\n")
    assert_one_line_error(here("plant", *fresh_bus(), "--scenario", str(nocol)), "no time_s column")
    from plant.scenarios import ScenarioError, from_csv
    for text, needle in (("time_s,pedal\n0,0.1\n1,1.2\n", ":3: pedal 1.2 is beyond the pedal's travel (pedal 0..1)"),
                         ("time_s,pedal_pct\n0,-1\n", ":2: pedal_pct -1 is beyond the pedal's travel (pedal_pct 0..100)"),
                         ("time_s,target_deg\n0,10\n2,91\n", "(target_deg 0..90)"),
                         # (both columns: target_deg silently won over pedal_pct)
                         ("time_s,pedal_pct,target_deg\n0,50,10\n", "not target_deg and pedal_pct"),
                         ("time_s,pedal,pedal_pct\n0,0.5,50\n", "give one of the columns pedal, pedal_pct and target_deg")):
        (tmp_path / "far.csv").write_text(text)
        with pytest.raises(ScenarioError, match=re.escape(needle)):
            from_csv(tmp_path / "far.csv")
    (tmp_path / "ends.csv").write_text("time_s,pedal\n0,0\n1,1\n")      # the travel's ends are fine
    assert from_csv(tmp_path / "ends.csv").duration_s == 1.0


def test_a_csv_row_with_more_fields_than_the_header_is_refused_and_a_bom_is_no_column(tmp_path, here):
    # a row wider than the header (a decimal comma: "0,0,5" for time 0, pedal 0.5) was read as
    # its first fields, the rest dropped: the replay drove pedal 0 without a word
    from plant.scenarios import ScenarioError, from_csv

    wide = tmp_path / "wide.csv"
    wide.write_text("time_s,pedal\n0,0,5\n1,0,7\n")
    with pytest.raises(ScenarioError, match=re.escape("wide.csv:2: 3 fields, the header has 2")):
        from_csv(wide)
    assert_one_line_error(here("plant", *fresh_bus(), "--scenario", str(wide)), "wide.csv:2: 3 fields")
    # a spreadsheet's "CSV UTF-8" begins with a byte order mark: its first column was
    # "\ufefftime_s", refused as "no time_s column (found: pedal, time_s)"
    bom = tmp_path / "bom.csv"
    bom.write_bytes("time_s,pedal\r\n0,0.25\r\n2,0.5\r\n".encode("utf-8-sig"))
    replay = from_csv(bom)
    assert replay.duration_s == 2.0


def test_a_calibration_file_is_the_packaged_ones_shape(tmp_path, here):
    from ecu import calibration

    packaged = calibration.DEFAULT_PATH.read_text()
    for edit, needle in ((lambda t: "[klf]\nN = 12.0\n", "missing [model], [sensing], [actuator]"),
                         (lambda t: t.replace("N = 12", 'N = "twelve"', 1), "klf.N must be a number"),
                         (lambda t: t + "\n[extra]\nx = 1\n", "unknown [extra]"),
                         (lambda t: t.replace("[klf]\n", "[klf]\nNN = 3\n", 1), "unknown klf.NN"),
                         (lambda t: t.replace("\nkp = ", "\nkp_old = ", 1), "missing pid.kp; unknown pid.kp_old")):
        path = tmp_path / "cal.toml"
        path.write_text(edit(packaged))
        with pytest.raises(calibration.CalibrationError, match=re.escape(needle)):
            calibration.load(path)
    path.write_text(packaged)
    assert calibration.load(path) == calibration.load()          # a complete file loads as it is
    with pytest.raises(ValueError, match=r"klf.N must be a whole number of cells, got 12.5"):
        from ecu.control.registry import make
        make("sbcklf", calibration.load(overrides={"klf.N": "12.5"}), 1e-3)   # (within 4..64)
    assert_one_line_error(here("ecu", *fresh_bus(), "--calibration", str(tmp_path / "part.toml")), "not found")
    (tmp_path / "part.toml").write_text("[klf]\nN = 12.0\n")
    assert_one_line_error(here("ecu", *fresh_bus(), "--calibration", str(tmp_path / "part.toml")), "missing [model]")


def test_a_file_that_is_not_utf8_text_is_named_in_its_error(tmp_path, here):
    # a calibration file or an XCP secret file of binary junk: the bare "'utf-8' codec can't
    # decode byte 0xff in position 0: invalid start byte", which file unsaid
    junk = tmp_path / "junk.bin"
    junk.write_bytes(b"\xff\xfe\x00\x01")
    ecu = (*fresh_bus(), "--peer-timeout", "0.3")
    for node, args, needle in (("ecu", ("--calibration", str(junk), *ecu), f"malformed calibration file {junk}: "),
                               ("bench", ("sweep", "--calibration", str(junk), "--out", str(tmp_path / "o")),
                                f"malformed calibration file {junk}: "),
                               ("ecu", ("--set", f"xcp.secret_file={junk}", *ecu), f"cannot read XCP secret file {junk}: ")):
        proc = here(node, *args)
        assert_one_line_error(proc, needle)
        assert "codec can't decode" in proc.stderr


def test_a_calibration_number_that_is_not_finite_is_a_one_line_error(tmp_path, here):
    from ecu import calibration

    for name, text in (("bc.k1", "nan"), ("pid.kp", "inf"), ("uds.security_delay_s", "inf"),
                       ("model.J", "-inf"), ("bc.k2", "-Infinity")):
        with pytest.raises(calibration.CalibrationError, match=re.escape(f"{name} expects a finite number, got {text!r}")):
            calibration.load(overrides={name: text})
    with pytest.raises(calibration.CalibrationError, match=re.escape("stbc.fuzzy_k1_peaks expects a comma-separated "
                                                                     "list of finite numbers, got '30,nan,60'")):
        calibration.load(overrides={"stbc.fuzzy_k1_peaks": "30,nan,60"})
    packaged = calibration.DEFAULT_PATH.read_text()
    path = tmp_path / "cal.toml"
    # the first k1 / kp / fuzzy_k1_peaks at a line's start are [bc]'s, [pid]'s, [stbc]'s
    for line, value, needle in ((r"k1 = \S+", "k1 = nan", "bc.k1 must be a finite number, got nan"),
                                (r"kp = \S+", "kp = inf", "pid.kp must be a finite number, got inf"),
                                (r"security_delay_s = \S+", "security_delay_s = -inf",
                                 "uds.security_delay_s must be a finite number, got -inf"),
                                (r"fuzzy_k1_peaks = \[", "fuzzy_k1_peaks = [nan, ",
                                 "stbc.fuzzy_k1_peaks must be a finite number, got nan in [nan, ")):
        path.write_text(re.sub("(?m)^" + line, lambda m: value, packaged, count=1))
        with pytest.raises(calibration.CalibrationError, match=re.escape(f"calibration file {path}: {needle}")):
            calibration.load(path)
    # and from the command line: the ECU does not start
    assert_one_line_error(here("ecu", *fresh_bus(), "--controller", "bc", "--set", "bc.k1=nan"),
                          "bc.k1 expects a finite number, got 'nan'")
    assert_one_line_error(here("ecu", *fresh_bus(), "--calibration", str(path)), "stbc.fuzzy_k1_peaks must be a finite")


def _a2l_limits(name):
    """CHARACTERISTIC ``name``'s LowerLimit and UpperLimit in the packaged A2L, as pya2l reads them."""
    from pya2l.parser import A2lParser

    from ecu import calibration

    with A2lParser() as parser:
        tree = parser.tree_from_a2l((calibration.DEFAULT_PATH.parent / "etc.a2l").read_bytes())
    (c,) = [c for c in tree.PROJECT.MODULE[0].CHARACTERISTIC if c.Name.Value == name]
    return c.LowerLimit.Value, c.UpperLimit.Value


def test_a_calibration_value_outside_its_a2l_limits_is_refused_at_start(tmp_path, here, forked):
    """The reference page is the calibration the ECU starts from: a value of it outside the
    limits the packaged A2L gives a calibration tool (pya2l: bc.k1 0.001 .. 300 1/s, the first
    ``k1 =`` of ecu/calibration.toml being [bc]'s) stops the ECU before it is on the bus, with
    one line naming the key, the value and the limits; so does a list with one element outside
    (stbc.fuzzy_k1_peaks, from --set). At a limit it starts (then waits for a plant in vain)."""
    from ecu import calibration

    lo, hi = _a2l_limits("bc.k1")
    assert (lo, hi) == (0.001, 300.0)
    packaged = calibration.DEFAULT_PATH.read_text()
    path = tmp_path / "cal.toml"
    for value in (300.5, 0.0):
        path.write_text(re.sub(r"(?m)^k1 = \S+", f"k1 = {value!r}", packaged, count=1))
        proc = here("ecu", *fresh_bus(), "--controller", "bc", "--calibration", str(path), "--peer-timeout", "1")
        assert_one_line_error(proc, f"bc.k1 = {value!r} is outside its A2L limits [0.001, 300] 1/s")
        assert "ecu: controller" not in proc.stderr                  # never on the bus
    assert _a2l_limits("stbc.fuzzy_k1_peaks") == (0.1, 10000.0)
    proc = here("ecu", *fresh_bus(), "--controller", "stbc", "--set", "stbc.fuzzy_k1_peaks=0.05,20,30",
               "--peer-timeout", "1")
    assert_one_line_error(proc, "stbc.fuzzy_k1_peaks = [0.05, 20.0, 30.0] is outside its A2L limits [0.1, 10000] 1/s")
    path.write_text(re.sub(r"(?m)^k1 = \S+", "k1 = 300.0", packaged, count=1))
    proc = forked("ecu", *fresh_bus(), "--controller", "bc", "--calibration", str(path), "--peer-timeout", "0.5")
    assert "ecu: controller bc on" in proc.stderr
    assert_one_line_error(proc, "is the plant running on this bus?")


def test_a_control_period_that_is_not_positive_is_a_one_line_error(here):
    # 0 was a ZeroDivisionError traceback (the monitor's bounds), -1 an OverflowError (a filter's
    # coefficient), at the ECU and through etc-bench run ("the ECU did not start: Traceback")
    from ecu import calibration
    from ecu.control.registry import make

    for value in ("0", "-1"):
        with pytest.raises(ValueError, match=re.escape("the control period (actuator.control_period_s) must be a "
                                                       f"positive number of seconds, got {float(value)!r}")):
            make("pid", calibration.load(overrides={"actuator.control_period_s": value}), float(value))
    assert_one_line_error(here("ecu", *fresh_bus(), "--controller", "pid", "--set", "actuator.control_period_s=0"),
                          "the control period (actuator.control_period_s) must be a positive number of seconds")


def test_a_control_period_far_too_long_is_a_one_line_error_not_a_memory_error(here):
    # --set actuator.control_period_s=10 with a KLF controller: its random walk per step spanned
    # 1e11 cells, and the filter's kernel buffer (860 GiB) was a numpy MemoryError traceback,
    # before the check that the pedal period is at least the control period (pid's one line)
    for controller in ("sbcklf", "sbcklf-ma"):
        assert_one_line_error(here("ecu", *fresh_bus(), "--controller", controller,
                                   "--set", "actuator.control_period_s=10"),
                              "is wider than its whole travel")


def test_an_e2e_state_machine_calibration_the_prs_forbids_is_a_one_line_error(here):
    # [safety] e2e_*: min_ok + max_error of a state at most the window (ecu/calibration.toml);
    # the ECU stops before it is on the bus
    proc = here("ecu", *fresh_bus(), "--controller", "pid", "--set", "safety.e2e_min_ok_state_invalid=11",
                "--peer-timeout", "1")
    assert_one_line_error(proc, "safety.e2e_min_ok_state_invalid + safety.e2e_max_error_state_invalid (11 + 0) "
                                "must be <= safety.e2e_window_size (10)")
    assert "ecu: controller" not in proc.stderr


def refused_with_no_a2l(here, out, cases):
    """Each ``--set`` of ``cases`` ((setting, needle), ...) a one-line error of ``ecu --write-a2l
    OUT`` naming it, and nothing written."""
    for setting, needle in cases:
        assert_one_line_error(here("ecu", "--set", setting, "--write-a2l", str(out)), needle)
        assert not out.exists(), setting


def test_xcp_ids_are_11_bit_distinct_and_used_by_nothing_else(tmp_path, here):
    """Every XCP identifier (CMD, RES and each of the 4 DAQ lists' daq_id + n) is an 11-bit ID,
    all distinct, none the DBC's or UDS's: else a one-line error naming the key, nothing written.
    The IDs by hand: master 0x600 = 1536, ETC_TPS 0xB0 = 176 (dbc/etc.dbc), UDS 0x7E0 = 2016 and
    0x7E8 (ecu/calibration.toml [uds])."""
    out = tmp_path / "x.a2l"
    refused_with_no_a2l(here, out, (
                            ("xcp.daq_id=2046", "xcp.daq_id 0x7FE: its 4 DAQ lists would use 0x7FE..0x801"),
                            ("xcp.cmd_id=2048", "xcp.cmd_id must be an 11-bit identifier"),
                            ("xcp.cmd_id=1536.5", "xcp.cmd_id must be an 11-bit identifier"),
                            ("xcp.daq_id=1536", "xcp.daq_id 0x600 (DAQ lists on 0x600..0x603) clashes with xcp.cmd_id"),
                            ("xcp.res_id=1536", "xcp.res_id 0x600 clashes with xcp.cmd_id on 0x600"),
                            ("xcp.daq_id=1535", "xcp.daq_id 0x5FF (DAQ lists on 0x5FF..0x602) clashes with xcp.cmd_id"),
                            ("xcp.cmd_id=2016", "xcp.cmd_id 0x7E0 clashes with uds.request_id on 0x7E0"),
                            ("xcp.daq_id=2021", "clashes with uds.response_id on 0x7E8"),
                            ("xcp.res_id=176", "xcp.res_id 0xB0 clashes with the DBC's ETC_TPS on 0xB0")))
    # nor does the ECU start
    assert_one_line_error(here("ecu", *fresh_bus(), "--set", "xcp.daq_id=1536"), "xcp.daq_id 0x600")
    # the highest that fits: the last DAQ list on 0x7FF
    proc = here("ecu", "--set", "xcp.daq_id=2044", "--write-a2l", str(out))
    assert proc.returncode == 0, proc.stderr
    assert "DAQ_LIST_CAN_ID 3 FIXED 0x7FF" in out.read_text()


@pytest.mark.parametrize("line, message", [
    ("res_id = 0xB0", "xcp.res_id 0xB0 clashes with the DBC's ETC_TPS on 0xB0"),          # dbc/etc.dbc
    ("cmd_id = 0x7E0", "xcp.cmd_id 0x7E0 clashes with uds.request_id on 0x7E0"),          # [uds]
])
def test_the_bench_master_refuses_the_xcp_ids_the_ecu_refuses(tmp_path, monkeypatch, capsys, here, line, message):
    """A calibration whose [xcp] identifier clashes with the DBC's or UDS's: ``ecu`` does not
    start, with one line; etc-bench daq and cal-latency (whose ECU runs the packaged
    calibration, here that file) give the same line before any node starts, and busload
    --daq too."""
    from bench.cli import main
    from bench.commands import cal_latency, daq
    from ecu import calibration

    packaged = calibration.DEFAULT_PATH.read_text()
    key = line.split()[0]
    path = tmp_path / "cal.toml"
    path.write_text(re.sub(rf"(?m)^{key} = \S+", line, packaged, count=1))
    proc = here("ecu", *fresh_bus(), "--calibration", str(path), "--peer-timeout", "1")
    assert_one_line_error(proc, message)
    (ecu_line,) = [ln for ln in proc.stderr.splitlines() if "error" in ln]
    assert ecu_line == f"ecu: error: {message}"

    def no_node(*args, **kwargs):
        raise AssertionError("a node was started")
    monkeypatch.setattr(calibration, "DEFAULT_PATH", path)
    monkeypatch.setattr(daq, "node_pair", no_node)
    monkeypatch.setattr(cal_latency, "node_pair", no_node)
    for argv in (["daq", "--duration", "1"], ["cal-latency", "--writes", "1"]):
        assert main([*argv, "--out", str(tmp_path / argv[0])]) == 1, argv
        assert capsys.readouterr().err.splitlines() == [f"etc-bench: error: {message}"], argv
    assert main(["busload", "--daq"]) == 1
    assert capsys.readouterr().err.splitlines() == [f"etc-bench: error: {message}"]


def test_uds_ids_are_11_bit_distinct_and_used_by_nothing_else(tmp_path, here):
    """The UDS identifiers (physical request, response, functional request) are checked as the
    XCP ones are: 11-bit, distinct, none the DBC's or XCP's; else a one-line error naming the
    key, nothing written, the ECU not started. The IDs by hand: functional 0x7DF = 2015,
    request 0x7E0 = 2016, response 0x7E8 = 2024, ETC_TPS 0xB0 = 176, XCP master 0x600 = 1536."""
    out = tmp_path / "x.a2l"
    refused_with_no_a2l(here, out, (
                            ("uds.functional_id=2048", "uds.functional_id must be an 11-bit identifier"),
                            ("uds.functional_id=2015.5", "uds.functional_id must be an 11-bit identifier"),
                            ("uds.functional_id=2016", "uds.functional_id 0x7E0 clashes with uds.request_id on 0x7E0"),
                            ("uds.functional_id=2024", "uds.functional_id 0x7E8 clashes with uds.response_id on 0x7E8"),
                            ("uds.functional_id=176", "uds.functional_id 0xB0 clashes with the DBC's ETC_TPS on 0xB0"),
                            ("uds.functional_id=1536", "xcp.cmd_id 0x600 clashes with uds.functional_id on 0x600"),
                            ("xcp.res_id=2015", "xcp.res_id 0x7DF clashes with uds.functional_id on 0x7DF"),
                            ("uds.request_id=4096", "uds.request_id must be an 11-bit identifier (0..0x7FF), "
                                                    "got 4096 (0x1000)"),
                            ("uds.response_id=176", "uds.response_id 0xB0 clashes with the DBC's ETC_TPS on 0xB0")))
    assert_one_line_error(here("ecu", *fresh_bus(), "--set", "uds.functional_id=2016"),
                          "uds.functional_id 0x7E0 clashes with uds.request_id")
    proc = here("ecu", "--set", "uds.functional_id=2047", "--write-a2l", str(out))   # any other free one
    assert proc.returncode == 0, proc.stderr


def test_a_set_takes_a_number_in_hex_as_the_calibration_file_writes_it(tmp_path, here):
    # ecu/calibration.toml writes its CAN IDs in hex (request_id = 0x7E0); --set uds.request_id=0x7E1
    # was "uds.request_id expects a number, got '0x7E1'"
    from ecu import calibration

    cal = calibration.load(overrides={"uds.functional_id": "0x7FF", "xcp.cmd_id": "0X610", "uds.tx_padding": "0b1010"})
    assert (cal["uds"]["functional_id"], cal["xcp"]["cmd_id"], cal["uds"]["tx_padding"]) == (2047.0, 1552.0, 10.0)
    out = tmp_path / "x.a2l"
    refused_with_no_a2l(here, out, (("uds.functional_id=0x7E0", "uds.functional_id 0x7E0 clashes with uds.request_id"),
                                    ("uds.request_id=0x7G0", "uds.request_id expects a number, got '0x7G0'"),
                                    ("pid.kp=0xnan", "pid.kp expects a number, got '0xnan'")))
    proc = here("ecu", "--set", "uds.functional_id=0x7FF", "--write-a2l", str(out))
    assert proc.returncode == 0, proc.stderr


def test_plant_whose_ecu_never_answers(tmp_path, forked):
    log = tmp_path / "silent.blf"
    proc = forked("plant", *fresh_bus(), "--peer-timeout", "0.6", "--log", str(log))
    assert_one_line_error(proc, "is the ECU running on this bus?")
    # the log is complete up to that point: the plant's SecOC sync requests for ETC_MOTOR_CMD,
    # one per 0.2 s (it sends no tick before the ECU has answered one)
    with can.LogReader(log) as reader:
        frames = list(reader)
    assert len(frames) >= 3 and {m.arbitration_id for m in frames} == {0x3E8}
    assert all(m.data[0] & 1 == 0 for m in frames)          # Kind 0: requests


def test_ecu_whose_plant_never_sends(forked):
    proc = forked("ecu", *fresh_bus(), "--peer-timeout", "1", "--set", "safety.tps_startup_s=0.2")
    assert_one_line_error(proc, "is the plant running on this bus?")
    # before it gave up, its own judgement of the silent throttle body: the safe command once
    # (0.2 s after its first tick), U0107 confirmed after 10 more cycles of 1 ms (debounce 10):
    # test failed, this cycle, pending, confirmed, since the last clear, and the warning lamp it
    # requests (0x01|0x02|0x04|0x08|0x20|0x80)
    assert ", timeouts 1, " in proc.stderr
    assert "ecu: state LimpHome; DTCs: U0107 0xAF" in proc.stderr.splitlines()


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signals_end_both_nodes_cleanly_with_logs_flushed(tmp_path, sig, reap):
    bus = fresh_bus()
    ecu_log, plant_log = tmp_path / "ecu.asc", tmp_path / "plant.blf"
    # this process listens on the nodes' group (a receiver only): the ECU's answers counted
    listener = can.Bus(interface="udp_multicast", channel=bus[3], port=int(bus[5]), hop_limit=0)
    ecu = reap(subprocess.Popen([sys.executable, "-m", "ecu", *bus, "--log", str(ecu_log)],
                                stderr=subprocess.PIPE, text=True))
    # the plant starts once the ECU is on the bus (its banner), as bench.runner starts them: the
    # ECU's start-up (imports, the estimator kernels from numba's cache) can outlast the 2 s
    ecu_first = ecu.stderr.readline()
    assert ecu_first.startswith("ecu: controller"), ecu_first
    plant = reap(subprocess.Popen([sys.executable, "-m", "plant", *bus, "--scenario", "test1", "--mode", "realtime",
                                   "--log", str(plant_log)], stderr=subprocess.PIPE, text=True))
    first = plant.stderr.readline()            # the plant is up (handlers installed) ...
    assert first.startswith("plant: test1")
    try:                                       # ... and running: 250 control steps on the bus
        answers, deadline = 0, time.monotonic() + 60
        while answers < 250 and time.monotonic() < deadline:
            msg = listener.recv(0.5)
            answers += msg is not None and msg.arbitration_id == 0x1A0        # ETC_ECU_STATUS
    finally:
        listener.shutdown()
    plant.send_signal(sig)
    _, plant_err = plant.communicate(timeout=20)
    plant_err = first + plant_err
    ecu.send_signal(sig)
    _, ecu_err = ecu.communicate(timeout=20)
    ecu_err = ecu_first + ecu_err
    assert plant.returncode == 0 and ecu.returncode == 0, (plant_err, ecu_err)
    assert "Traceback" not in plant_err + ecu_err
    # flushed: every frame each node reports having sent is in its log
    ticks = int(re.search(r"plant: (\d+) ticks", plant_err).group(1))
    steps = int(re.search(r"ecu: (\d+) control steps", ecu_err).group(1))
    assert ticks > 100 and steps > 100
    # the plant says its run was cut short, where (its tick count at 1 ms) and of what (test 1's
    # 30 s); the ECU, whose stop a signal is, says nothing of the kind
    stopped = re.search(r"plant: stopped by (\w+) at ([\d.]+) s of the scenario's 30 s: the run and its log "
                        r"are incomplete", plant_err)
    assert stopped and stopped.group(1) == sig.name and float(stopped.group(2)) == pytest.approx(ticks * 1e-3)
    assert "stopped by" not in ecu_err
    # the line the bench's daq and cal-latency read, found among the warnings (the SecOC
    # development key's came first and was read as the count)
    assert runner.ecu_steps_line(ecu_err).split()[1] == str(steps)
    with can.LogReader(plant_log) as reader:
        tps = sum(1 for m in reader if m.arbitration_id == 0xB0 and not m.is_rx)
    with can.LogReader(ecu_log) as reader:
        status = sum(1 for m in reader if m.arbitration_id == 0x1A0 and not m.is_rx)
    assert ticks <= tps <= ticks + 30          # + the start-up handshake's repeats of tick 0
    # one per step, and one per authenticated repeat of a tick it had answered (the handshake)
    assert status == steps + int(re.search(r"retransmissions answered (\d+)", ecu_err).group(1))
    assert len(read_log(plant_log)) > 100


@pytest.mark.skipif(not Path("/dev/full").exists(), reason="needs Linux's /dev/full")
def test_a_log_the_disk_cannot_take_is_a_one_line_error_not_a_traceback(tmp_path, reap, forked):
    # a full disk under a node's --log (/dev/full: every write ENOSPC) ended the node with two
    # chained tracebacks: python-can's writer raised OSError in record() during the run, and
    # again as the ExitStack closed it (BLFWriter.stop seeks to write the header)
    bus = fresh_bus()
    plant_log = tmp_path / "plant.blf"
    plant_log.symlink_to("/dev/full")
    ecu = reap(subprocess.Popen([sys.executable, "-m", "ecu", *bus, "--set", "safety.tps_deadline=backstop"],
                                stderr=subprocess.PIPE, text=True))
    assert ecu.stderr.readline().startswith("ecu: controller")
    proc = forked("plant", *bus, "--scenario", "step", "--log", str(plant_log))
    assert_one_line_error(proc, f"cannot write log {plant_log}: No space left on device")
    ecu.send_signal(signal.SIGTERM)
    assert ecu.wait(30) == 0
    # a log whose last frames fail only as it is closed (an ECU that stops): its one line too
    ecu_log = tmp_path / "ecu.asc"
    ecu_log.symlink_to("/dev/full")
    proc = forked("ecu", *fresh_bus(), "--log", str(ecu_log), "--peer-timeout", "0.5")
    assert_one_line_error(proc, f"cannot write log {ecu_log}: No space left on device")


def test_a_dtc_memory_the_disk_cannot_take_at_the_exit_is_a_non_zero_exit(tmp_path, here, monkeypatch):
    # --dtc-file on a full disk: the last write, at the exit, failed with a line like the ones
    # during the run and exit 0, the DTC memory of the run lost (--save-calibration's is exit 1)
    import errno

    from ecu.diagnostics import dtc

    def full(image, path):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(dtc, "save", full)
    memory = tmp_path / "dtc.json"
    proc = here("ecu", *fresh_bus(), "--dtc-file", str(memory), "--peer-timeout", "0.3")
    assert_one_line_error(proc, f"cannot write DTC memory {memory}: No space left on device; "
                                "this run's DTC memory is not saved")


def test_analyze_bad_input_is_one_line(tmp_path, here):
    assert_one_line_error(here("bench", "analyze", str(tmp_path / "none.blf")), "log file not found")
    empty = tmp_path / "empty.asc"
    with can.Logger(str(empty)) as w:
        w.on_message_received(can.Message(arbitration_id=0x123, data=b"\x00", timestamp=1.0))
    assert_one_line_error(here("bench", "analyze", str(empty)), "no control steps")
    assert_one_line_error(here("bench", "analyze", str(empty), "--plant-set", "Fz=1"), "Fz")
    # a log whose frames this DBC rejects, all of them (recorded under another DBC's E2E data
    # IDs or layout): "no ETC_ECU_STATUS frames answering ..." alone, as if there were none
    import dbc

    codec = dbc.Codec(dbc.load())
    other = tmp_path / "other-dbc.blf"
    with can.Logger(str(other)) as w:
        for k in range(20):
            for name in (dbc.TRUTH, dbc.TPS, dbc.STATUS):
                spec = codec.spec(name)
                w.on_message_received(can.Message(arbitration_id=spec.frame_id, is_extended_id=False,
                                                  data=bytes([0x5A, k & 0xF]) + bytes(spec.length - 2),
                                                  timestamp=1.0 + k * 1e-3))
    proc = here("bench", "analyze", str(other))
    assert_one_line_error(proc, "no control steps in this log (no ETC_ECU_STATUS frames answering a ETC_PLANT_TRUTH "
                                "frame); rejected frames: checksum ")
    assert "(recorded under another DBC?)" in proc.stderr
    # a folder for the log: python-can's 'No read support for unknown log format ""' (analyze),
    # and the replay attack's after its banner, with the bus open
    for folder in (tmp_path / "logs.blf", tmp_path / "logs"):
        folder.mkdir()
        for args in (("analyze", str(folder)), ("periods", str(folder)),
                     ("attack", "replay", "--log", str(folder), *fresh_bus())):
            proc = here("bench", *args)
            assert_one_line_error(proc, f"cannot read log {folder}: it is a directory")
            assert len(proc.stderr.splitlines()) == 1, proc.stderr


def test_analyze_of_a_log_of_another_dbc_names_the_dbc_and_what_it_read(tmp_path, here):
    # "no control steps in this log (no ETC_ECU_STATUS frames answering a ETC_PLANT_TRUTH frame)"
    # alone, for a log that holds not one frame of the DBC: as if the run had failed
    import dbc

    other = tmp_path / "other.asc"
    with can.Logger(str(other)) as w:
        for k in range(30):
            for fid in (0x123, 0x124, 0x7E0):
                w.on_message_received(can.Message(arbitration_id=fid, is_extended_id=False, data=b"\x00",
                                                  timestamp=1.0 + k * 1e-3))
    proc = here("bench", "analyze", str(other))
    assert_one_line_error(proc, f"the log holds none of the frames {dbc.TRUTH}, {dbc.TPS}, {dbc.PEDAL}, "
                                f"{dbc.STATUS}, {dbc.MOTOR_CMD} of {dbc.DBC_PATH} (90 frame(s) read, 90 of them "
                                "on 3 ID(s) that DBC does not know: 0x123, 0x124, 0x7E0); recorded under another DBC?")
    assert len(proc.stderr.splitlines()) == 1, proc.stderr
    # with a malformed line among them: what was read is told, not "no frame in it could be read"
    text = other.read_text().splitlines(keepends=True)
    broken = tmp_path / "broken.asc"
    broken.write_text("".join(text[:8] + ["this line is no frame\n"] + text[8:]))
    proc = here("bench", "analyze", str(broken))
    assert_one_line_error(proc, "the log holds none of the frames")
    assert "could be read" not in proc.stderr and "90 frame(s) read" in proc.stderr
    # frames of the DBC, but only those analyze does not read: none of its frames, no unknown ID
    codec = dbc.Codec(dbc.load())
    supply = tmp_path / "supply.blf"
    with can.Logger(str(supply)) as w:
        for k in range(5):
            w.on_message_received(codec.message(dbc.SUPPLY, bytes(codec.spec(dbc.SUPPLY).length), 1.0 + k * 1e-2))
    proc = here("bench", "analyze", str(supply))
    assert_one_line_error(proc, f"none of the frames {dbc.TRUTH}, ")
    assert f"of {dbc.DBC_PATH} (5 frame(s) read)" in proc.stderr and "does not know" not in proc.stderr


def test_a_log_python_can_cannot_read_says_why_in_words(tmp_path, here):
    # python-can's own reasons alone: an empty .blf was 'unpack requires a buffer of 72 bytes', a
    # candump .log of junk lines 'not enough values to unpack (expected 3, got 2)'
    empty, junk, text = tmp_path / "empty.blf", tmp_path / "junk.log", tmp_path / "text.blf"
    empty.write_bytes(b"")
    junk.write_text("junk line\nmore junk\n")
    text.write_text("this is not a BLF file, but long enough for its header to be read from it\n" * 4)
    for args in (("analyze",), ("periods",), ("attack", "replay", *fresh_bus(), "--log")):
        assert_one_line_error(here("bench", *args, str(empty)), f"cannot read log {empty}: the file is empty")
        assert_one_line_error(here("bench", *args, str(junk)),
                              f"cannot read log {junk}: no frame in it could be read (the first: ")
        assert_one_line_error(here("bench", *args, str(text)), f"cannot read log {text}: not a .blf log python-can "
                                                                "can read (")


def test_a_truncated_mf4_log_is_one_line_and_nothing_else(tmp_path):
    # asammdf leaves a half-built MDF4 behind when a cut file fails to open; its __del__ printed
    # "Exception ignored in ... MDF4.__del__" and a traceback after the one-line error
    pytest.importorskip("asammdf")
    whole = tmp_path / "whole.mf4"
    with can.Logger(str(whole)) as w:
        for i in range(2000):
            w.on_message_received(can.Message(arbitration_id=0x3F0, data=bytes((i & 0xFF, 0, 1, 2)),
                                              timestamp=i * 1e-3))
    cut = tmp_path / "cut.mf4"
    cut.write_bytes(whole.read_bytes()[: whole.stat().st_size // 2])
    for args, needle in ((("analyze", str(cut)), f"cannot read log {cut}: "),
                         (("periods", str(cut)), f"cannot read log {cut}: "),
                         (("decode", str(cut), "-o", str(tmp_path / "d.mf4")), f"cannot decode {cut}: ")):
        proc = run("bench", *args)
        assert_one_line_error(proc, needle)
        assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert not (tmp_path / "d.mf4").exists()


def scorable_log(path, steps=1000):
    """A log analyze scores: a TRUTH and an ECU_STATUS frame per step (E2E-valid), the target
    stepping from 10 to 30 deg at step 200, the valve 0.5 deg below it."""
    import dbc

    codec = dbc.Codec(dbc.load())
    with can.Logger(str(path)) as w:
        for k in range(steps):
            target = 10.0 if k < 200 else 30.0
            w.on_message_received(can.Message(timestamp=k * 1e-3, arbitration_id=0x3F0, is_extended_id=False,
                                              data=codec.encode(dbc.TRUTH, {"TrueAngle_deg": target - 0.5}, k & 15)))
            status = {"EcuState": 1, "ActiveDtcCount": 0, "TargetAngle_deg": target, "EstimatedAngle_deg": target,
                      "GainK1": 10, "GainK2": 10}
            w.on_message_received(can.Message(timestamp=k * 1e-3 + 2e-4, arbitration_id=0x1A0, is_extended_id=False,
                                              data=codec.encode(dbc.STATUS, status, k & 15)))
    return path


def test_an_output_that_is_the_input_log_is_refused(capsys, tmp_path):
    # analyze LOG --json LOG wrote the score over the recording, decode LOG.mf4 -o LOG.mf4 the
    # decoded signals over the bus log: the log was gone, exit 0
    log = scorable_log(tmp_path / "run.blf")
    before = log.read_bytes()
    (tmp_path / "link.blf").symlink_to(log)
    for args, needle in ((("analyze", str(log), "--json", str(log)), f"--json {log}: is the input {log} itself"),
                         (("analyze", str(log), "--json", str(tmp_path / "link.blf")), "is the input")):
        rc, err = bench_main(capsys, *args)
        assert_one_line(rc, err, needle)
        assert log.read_bytes() == before
    rc, err = bench_main(capsys, "analyze", str(log), "--json", str(tmp_path / "score.json"))
    assert rc == 0 and '"rms_deg": 0.5' in (tmp_path / "score.json").read_text()
    pytest.importorskip("asammdf")
    mf4 = scorable_log(tmp_path / "run.mf4", 200)
    before = mf4.read_bytes()
    rc, err = bench_main(capsys, "decode", str(mf4), "-o", str(mf4))
    assert_one_line(rc, err, f"--output {mf4}: is the input {mf4} itself")
    assert mf4.read_bytes() == before


def test_an_asc_log_cut_at_a_line_end_is_said_to_be_cut(capsys, tmp_path):
    # a node killed while it writes an .asc log leaves it without the End TriggerBlock its writer
    # puts last: analyze scored the part before the cut as the whole run and said nothing
    whole = scorable_log(tmp_path / "whole.asc")
    lines = whole.read_text().splitlines(keepends=True)
    assert lines[-1].strip() == "End TriggerBlock"
    cut = tmp_path / "cut.asc"
    cut.write_text("".join(lines[: len(lines) // 2]))
    from bench.cli import main

    needle = "cut: no 'End TriggerBlock' at its end"
    for log, warned in ((whole, False), (cut, True)):
        rc, err = bench_main(capsys, "analyze", str(log))
        assert rc == 0 and (f"warning: {log}: {needle}" in err) == warned, err
        assert main(["periods", str(log)]) == 0
        assert (needle in capsys.readouterr().out) == warned


def test_a_blf_log_whose_writer_never_closed_it_is_said_to_be_cut(capsys, tmp_path):
    # python-can's BLF writer puts the object count and the file size into the header only as
    # it closes the file: a node killed, or stopped by a full disk (etc-bench run --out on a full
    # file system kept LABEL.failed.blf), leaves a header that lists no object, and analyze
    # scored the frames before the cut as the whole run and said nothing
    whole = scorable_log(tmp_path / "whole.blf")
    cut = tmp_path / "cut.blf"
    writer = can.BLFWriter(str(tmp_path / "open.blf"), max_container_size=4096)
    for msg in list(can.LogReader(str(whole)))[:1200]:
        writer.on_message_received(msg)
    writer.file.flush()
    cut.write_bytes((tmp_path / "open.blf").read_bytes())    # what a kill leaves
    writer.stop()
    assert can.BLFReader(str(cut)).object_count == 0
    from bench.cli import main

    needle = "cut: its header lists no object (its writer never closed it)"
    for log, warned in ((whole, False), (tmp_path / "open.blf", False), (cut, True)):
        rc, err = bench_main(capsys, "analyze", str(log))
        assert rc == 0 and (f"warning: {log}: {needle}" in err) == warned, err
        assert main(["periods", str(log)]) == 0
        assert (needle in capsys.readouterr().out) == warned


def test_decode_writes_only_the_mf4_file_it_names(capsys, tmp_path):
    # asammdf saves under the .mf4 suffix whatever -o says: decode -o out.blf wrote out.mf4
    # (over any file of that name) and printed "out.blf: N channels", a file that did not exist
    pytest.importorskip("asammdf")
    mf4 = scorable_log(tmp_path / "run.mf4", 200)
    before = mf4.read_bytes()
    other = tmp_path / "out.mf4"
    other.write_text("someone else's")
    for name in ("out.blf", "out.MF4"):
        rc, err = bench_main(capsys, "decode", str(mf4), "-o", str(tmp_path / name))
        assert_one_line(rc, err, f"--output {tmp_path / name}: decode writes an .mf4 file (it would be {other})")
    assert other.read_text() == "someone else's" and mf4.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.mf4", "run.mf4"]
    rc, err = bench_main(capsys, "decode", str(mf4))
    assert rc == 0 and (tmp_path / "run-decoded.mf4").stat().st_size > 0


def test_decode_that_cannot_finish_its_output_leaves_the_earlier_one_whole(capsys, tmp_path, monkeypatch):
    # asammdf saved straight into --output: a full disk (or a Ctrl-C during a long save) left
    # half an MDF4 file there, over the earlier decode, and the error blamed the input
    # ("cannot decode run.mf4: No space left on device")
    import errno

    asammdf = pytest.importorskip("asammdf")
    mf4 = scorable_log(tmp_path / "run.mf4", 200)
    out = tmp_path / "run-decoded.mf4"
    out.write_bytes(b"the earlier decode")
    save = asammdf.MDF.save

    def full_disk(self, dst, *args, **kwargs):
        Path(dst).write_bytes(b"half an MDF4 file")
        raise OSError(errno.ENOSPC, "No space left on device")

    for failure in (full_disk, lambda *a, **k: (_ for _ in ()).throw(KeyboardInterrupt())):
        monkeypatch.setattr(asammdf.MDF, "save", failure)
        rc, err = bench_main(capsys, "decode", str(mf4))
        assert out.read_bytes() == b"the earlier decode"
        assert sorted(p.name for p in tmp_path.iterdir()) == ["run-decoded.mf4", "run.mf4"]
        if failure is full_disk:
            assert_one_line(rc, err, f"cannot write {out}: No space left on device")
        else:
            assert rc == 130
    monkeypatch.setattr(asammdf.MDF, "save", save)
    rc, err = bench_main(capsys, "decode", str(mf4))
    assert rc == 0 and out.read_bytes()[:3] == b"MDF"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run-decoded.mf4", "run.mf4"]


def test_decode_of_an_mf4_without_bus_frames_is_an_error_and_writes_nothing(capsys, tmp_path):
    # decode of a decoded file (physical signals, no CAN frames) wrote an MDF4 of 0 channels,
    # over the -o file if there was one, and exit 0
    pytest.importorskip("asammdf")
    decoded = tmp_path / "run-decoded.mf4"
    assert bench_main(capsys, "decode", str(scorable_log(tmp_path / "run.mf4", 200)))[0] == 0
    other = tmp_path / "out.mf4"
    other.write_text("someone else's")
    rc, err = bench_main(capsys, "decode", str(decoded), "-o", str(other))
    assert_one_line(rc, err, f"{decoded}: no frame of the DBC's messages in it (is it a bus log?")
    assert other.read_text() == "someone else's"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.mf4", "run-decoded.mf4", "run.mf4"]


def test_a_signal_inside_a_guarded_handler_still_ends_the_node(new_core, monkeypatch):
    # SIGTERM raises Terminate wherever the main thread is; inside the XCP or UDS handlers'
    # defect guards (which answer ERR_GENERIC / NRC 0x10 to any Exception) it must go through
    from dbc.cli import Terminate

    core = new_core("pid")

    def signalled(*_args):
        raise Terminate("SIGTERM")

    monkeypatch.setattr(core.xcp, "handle", signalled)
    with pytest.raises(Terminate):
        core.xcp_request(bytes((0xFF, 0x00)))
    monkeypatch.setitem(core.uds._handlers, 0x22, signalled)
    with pytest.raises(Terminate):
        core.diag_request(bytes((0x22, 0xF1, 0x90)), 0.0)


def test_the_plant_summary_reports_every_fault_counter(capsys):
    """Every counter of PlantFaults is on the plant's summary line, with its own value."""
    import dataclasses
    from types import SimpleNamespace

    from plant import cli
    from plant.node import PlantFaults

    names = [f.name for f in dataclasses.fields(PlantFaults)]
    faults = PlantFaults(**{n: 101 + i for i, n in enumerate(names)})
    node = SimpleNamespace(ticks=10, wall_s=0.01, faults=faults, secoc=secoc_with_counters())
    cli._summary(node, SimpleNamespace(dt=1e-3), None)
    secoc_line, line = capsys.readouterr().err.splitlines()      # the run's line stays the last
    shown = sorted(int(v) for v in re.findall(r"\b(1\d\d)\b", line))
    assert shown == [101 + i for i in range(len(names))], line
    assert_every_secoc_counter(secoc_line, "plant")


def secoc_with_counters():
    """An endpoint stand-in whose SecOCStats counters are 201, 202, ... in field order."""
    import dataclasses
    from types import SimpleNamespace

    from dbc.secoc import SecOCStats

    names = [f.name for f in dataclasses.fields(SecOCStats)]
    return SimpleNamespace(stats=SecOCStats(**{n: 201 + i for i, n in enumerate(names)}))


def assert_every_secoc_counter(line: str, prog: str) -> None:
    import dataclasses

    from dbc.secoc import SecOCStats

    assert line.startswith(f"{prog}: SecOC: "), line
    shown = sorted(int(v) for v in re.findall(r"\b(2\d\d)\b", line))
    assert shown == [201 + i for i in range(len(dataclasses.fields(SecOCStats)))], line


def test_the_ecu_summary_reports_every_fault_counter(capsys):
    """Every counter of the ECU's Faults is on its summary's first line, with its own value."""
    import dataclasses
    from types import SimpleNamespace

    from ecu import cli
    from ecu.diagnostics.ids import IdsCounters
    from ecu.node.core import Faults

    names = [f.name for f in dataclasses.fields(Faults)]
    core = SimpleNamespace(steps=7, faults=Faults(**{n: 101 + i for i, n in enumerate(names)}),
                           ids=SimpleNamespace(counters=IdsCounters()), state=0,
                           dtcs=SimpleNamespace(by_status_mask=lambda mask: []), secoc=secoc_with_counters())
    cli._summary(core)
    lines = capsys.readouterr().err.splitlines()
    line = lines[0]
    shown = sorted(int(v) for v in re.findall(r"\b(1\d\d)\b", line))
    assert shown == [101 + i for i in range(len(names))], line
    assert_every_secoc_counter(lines[2], "ecu")
    assert lines[-1].startswith("ecu: state ")


def test_an_output_file_is_never_left_half_written(tmp_path, monkeypatch):
    # results.json, sweep.json, a tuned calibration, the DTC image: an interruption while the
    # new one is written (a Ctrl-C, a SIGTERM) leaves the old one whole and no stray file
    import os
    import threading

    from dbc.cli import write_file

    path = tmp_path / "results.json"
    path.write_text("the previous run's\n")
    real = os.replace

    def interrupted(src, dst):
        assert Path(src).read_text() == "x" * 100_000        # (the whole new text, beside it)
        raise KeyboardInterrupt
    monkeypatch.setattr(os, "replace", interrupted)
    with pytest.raises(KeyboardInterrupt):
        write_file(path, "x" * 100_000)
    assert path.read_text() == "the previous run's\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["results.json"]
    monkeypatch.setattr(os, "replace", real)
    write_file(path, "new\n")
    assert path.read_text() == "new\n" and sorted(p.name for p in tmp_path.iterdir()) == ["results.json"]
    # a symlink keeps pointing at its file, which gets the new text
    target = tmp_path / "real.json"
    target.write_text("old")
    link = tmp_path / "link.json"
    link.symlink_to(target)
    write_file(link, "via the link")
    assert link.is_symlink() and target.read_text() == "via the link"
    # a FIFO (as /dev/stdout): written into, not replaced by a file
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    got = []
    reader = threading.Thread(target=lambda: got.append(fifo.read_text()), daemon=True)
    reader.start()
    write_file(fifo, "through the pipe")
    reader.join(10)
    assert got == ["through the pipe"] and fifo.is_fifo()


@pytest.mark.skipif(not Path("/dev/full").exists(), reason="needs Linux's /dev/full")
def test_a_results_file_the_disk_cannot_take_is_one_line(capsys, tmp_path):
    # sweep.json, results.json, a tuned calibration, perf --json on a full disk: an OSError
    # traceback out of dbc.cli.write_file (its temporary file's name in it)
    rc, err = bench_main(capsys, "sweep", "--n", "1", "--controllers", "pid", "--jobs", "1",
                         "--out", str(tmp_path / "sweep"), "--json", "/dev/full")
    assert_one_line(rc, err, "cannot write /dev/full: No space left on device")
    assert "Traceback" not in err


def test_a_figure_the_disk_cannot_take_is_one_line_and_leaves_the_earlier_one(tmp_path, monkeypatch):
    # etc-bench sweep --out on a full disk: sweep.json and table.txt were written, then the box
    # plot's savefig was a 60-line traceback out of PIL, half a PNG left (the experiment's
    # figures alike)
    import errno

    import matplotlib.figure

    from bench import plots
    from dbc.cli import UsageError
    from ecu import calibration

    png = tmp_path / "fuzzy-surfaces.png"
    png.write_bytes(b"the earlier figure")
    savefig = matplotlib.figure.Figure.savefig

    def full_disk(self, fname, *args, **kwargs):
        Path(fname).write_bytes(b"half a PNG")
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", full_disk)
    with pytest.raises(UsageError, match=re.escape(f"cannot write {png}: No space left on device")):
        plots.fuzzy_surfaces(calibration.load(), png)
    assert png.read_bytes() == b"the earlier figure"
    assert [p.name for p in tmp_path.iterdir()] == ["fuzzy-surfaces.png"]
    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", savefig)
    plots.fuzzy_surfaces(calibration.load(), png)
    assert png.read_bytes()[:4] == b"\x89PNG" and [p.name for p in tmp_path.iterdir()] == ["fuzzy-surfaces.png"]


def test_an_output_file_in_a_folder_that_takes_no_new_file_is_written_in_place(tmp_path, monkeypatch):
    # a writable file in a read-only folder (which check_writable accepts): the atomic write's
    # temporary file cannot be made there, so the file is written in place
    import errno
    import tempfile

    from dbc.cli import write_file

    path = tmp_path / "results.json"
    path.write_text("old")

    def no_new_file(*args, **kwargs):
        raise PermissionError(errno.EACCES, "Permission denied")
    monkeypatch.setattr(tempfile, "mkstemp", no_new_file)
    write_file(path, "new")
    monkeypatch.undo()
    assert path.read_text() == "new" and sorted(p.name for p in tmp_path.iterdir()) == ["results.json"]


def test_an_output_to_dev_stdout_on_a_pipe_is_written_to_the_pipe():
    # /dev/stdout on a pipe is a link to "pipe:[N]", no file: the write resolved it to a path in
    # /proc/PID/fd/ that does not exist, and 'ecu --write-a2l /dev/stdout | less' was "cannot
    # write /dev/stdout: No such file or directory (its folder)"
    proc = run("ecu", "--write-a2l", "/dev/stdout")
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith("ASAP2_VERSION"), proc.stdout[:200]


def test_an_output_file_keeps_its_mode_and_its_hard_links(tmp_path):
    import os
    import stat

    from dbc.cli import current_umask, write_file

    script = tmp_path / "worst.sh"
    script.write_text("old")
    script.chmod(0o750)
    write_file(script, "new")
    assert stat.S_IMODE(script.stat().st_mode) == 0o750 and script.read_text() == "new"
    linked = tmp_path / "linked.json"
    linked.write_text("old")
    os.link(linked, tmp_path / "other-name.json")
    write_file(linked, "new")
    assert (tmp_path / "other-name.json").read_text() == "new"       # written in place
    fresh = tmp_path / "fresh.json"                                   # a new file: as open() makes it
    write_file(fresh, "new")
    assert stat.S_IMODE(fresh.stat().st_mode) == 0o666 & ~current_umask()


def test_an_output_file_that_cannot_be_replaced_or_chmodded_is_still_written(tmp_path, monkeypatch):
    # another user's writable file in a sticky folder (/tmp): the rename is refused (EPERM); a
    # filesystem without modes (vfat) refuses the chmod: the text is written all the same
    import errno
    import os

    from dbc.cli import write_file

    path = tmp_path / "shared.txt"
    path.write_text("old")
    real_replace = os.replace

    def refused(*args):
        raise PermissionError(errno.EPERM, "Operation not permitted")
    monkeypatch.setattr(os, "replace", refused)
    write_file(path, "new")
    assert path.read_text() == "new" and sorted(p.name for p in tmp_path.iterdir()) == ["shared.txt"]
    monkeypatch.setattr(os, "replace", real_replace)
    monkeypatch.setattr(os, "fchmod", refused)
    write_file(path, "newer")
    assert path.read_text() == "newer" and sorted(p.name for p in tmp_path.iterdir()) == ["shared.txt"]
    with pytest.raises(FileNotFoundError) as err:
        write_file(tmp_path / "no-such-folder" / "x.toml", "x")
    assert err.value.filename == str(tmp_path / "no-such-folder" / "x.toml")


def test_a_working_page_that_cannot_be_saved_at_the_exit_is_an_error_and_a_non_zero_exit(tmp_path):
    from bench.nodes import Node

    # the save runs at the stop (a SIGTERM, a clean exit 0 otherwise): its folder made a file in
    # the meantime, it was a line on stderr and exit 0, as if the page had been saved
    for broken in (False, True):
        folder = tmp_path / f"broken{broken}"
        target = folder / "cal.toml"
        # forked by bench.nodes as the bench's nodes are (what python -m ecu is, its exit code
        # and stderr, without an interpreter's start-up and imports each)
        ecu = Node("ecu", [*fresh_bus(), "--save-calibration", str(target)], tmp_path / f"ecu-{broken}.err")
        try:
            assert ecu.first_line(120).startswith("ecu: controller"), ecu.stderr()
            if broken:
                folder.rmdir()                                # (check_writable made it at the start)
                folder.write_text("in the way\n")
            ecu.stop(grace_s=30)                              # SIGTERM
        finally:
            ecu.stop(grace_s=0)
        err = ecu.stderr()
        if broken:
            assert ecu.returncode == 1 and "Traceback" not in err
            assert err.splitlines()[-1] == (f"ecu: error: cannot write {target}: Not a directory; "
                                            "the working page is not saved")
        else:
            assert ecu.returncode == 0, err
            assert target.read_text().startswith("# The XCP working page of an ecu run")
            assert f"ecu: working page saved to {target}" in err.splitlines()


def test_uds_settings_out_of_range_are_named_and_the_padding_is_a_byte(here):
    # uds.tx_padding=300 was can-isotp's ValueError's traceback once the bus had opened, 1.5 padded
    # with 0x01; p2_ms=1e9 and the others out of range were one line naming none of them
    from ecu.diagnostics.uds import UdsConfig

    for setting, needle in (("uds.tx_padding=300", "uds.tx_padding must be a byte (0..0xFF; negative: no padding), got 300"),
                            ("uds.tx_padding=1.5", "uds.tx_padding must be a whole number >= 0, got 1.5"),
                            ("uds.p2_ms=1e9", "uds.p2_ms must be within 0..65535 ms, got 1000000000"),
                            ("uds.p2_star_ms=7e6", "uds.p2_star_ms must be within 0..655359 ms, got 7000000"),
                            ("uds.s3_timeout_s=0", "uds.s3_timeout_s must be above 0 s, got 0"),
                            ("uds.security_max_attempts=0", "uds.security_max_attempts must be 1 or more, got 0"),
                            ("uds.security_delay_s=-1", "uds.security_delay_s must be 0 s or more, got -1")):
        assert_one_line_error(here("ecu", "-i", "virtual", "--peer-timeout", "0.5", "--set", setting), needle)
    assert UdsConfig.from_calibration({"tx_padding": -1}).tx_padding is None        # (unpadded frames)
    assert UdsConfig.from_calibration({"tx_padding": 204.0}).tx_padding == 0xCC     # (calibration-p95.toml's)


def test_whole_numbers_of_uds_and_xcp_are_never_truncated(here):
    # uds.rng_seed = 1.5 ran on the seed 1, uds.security_max_attempts = 2.9 on 2 attempts
    for setting, needle in (("uds.rng_seed=1.5", "uds.rng_seed must be a whole number >= 0, got 1.5"),
                            ("uds.security_max_attempts=2.9", "uds.security_max_attempts must be a whole number"),
                            ("uds.p2_ms=-50", "uds.p2_ms must be a whole number >= 0, got -50.0"),
                            ("xcp.rng_seed=0.5", "xcp.rng_seed must be a whole number >= 0, got 0.5")):
        assert_one_line_error(here("ecu", "-i", "virtual", "--peer-timeout", "0.5", "--set", setting),
                              needle)


@pytest.mark.parametrize("command", ["daq", "cal-latency"])
def test_an_xcp_command_without_pyxcp_is_a_one_line_error(command):
    # pyxcp is the [xcp] extra: without it `etc-bench daq` was a ModuleNotFoundError traceback
    # from bench.xcp, after both nodes had started
    code = ("import sys; sys.modules['pyxcp'] = None\n"          # as if it were not installed
            "from bench.__main__ import main\n"
            f"sys.exit(main([{command!r}, '-i', 'virtual', '-c', 'x']))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0, proc.stderr
    assert proc.stderr.count("\n") == 1 and "needs pyxcp" in proc.stderr and "[xcp]" in proc.stderr, proc.stderr
    assert "Traceback" not in proc.stderr
