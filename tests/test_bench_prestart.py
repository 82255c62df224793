"""What etc-bench checks before it starts a node, for the subcommands beside ``run``."""

import subprocess
import sys

import pytest

from dbc.bus import fresh_udp_group


def _no_node(*args, **kwargs):
    raise AssertionError("a node was started")


def _plant_error(*args):
    """The plant's own one-line error for ARGS (its command line, a process of its own)."""
    group, port = fresh_udp_group()
    proc = subprocess.run([sys.executable, "-m", "plant", "-i", "udp_multicast", "-c", group, "--port", str(port),
                           *args], capture_output=True, text=True, timeout=60)
    assert proc.returncode != 0, proc.stderr
    (line,) = proc.stderr.splitlines()
    assert line.startswith("plant: error: "), line
    return line.removeprefix("plant: error: ")


@pytest.mark.parametrize("argv, plant_args", [
    (["daq", "--scenario", "nope"], ["--scenario", "nope"]),
    (["daq", "--duration", "0"], ["--duration", "0"]),
    (["daq", "--duration", "nan"], ["--duration", "nan"]),
])
def test_daq_refuses_a_bad_plant_argument_with_the_plants_line_before_any_node(argv, plant_args, tmp_path,
                                                                               monkeypatch, capsys):
    """etc-bench daq passes --scenario and --duration to its plant: a bad one is the plant's own
    one-line error (as the plant itself words it), and no node is started for it."""
    from bench.cli import main
    from bench.commands import daq

    expected = _plant_error(*plant_args)
    monkeypatch.setattr(daq, "node_pair", _no_node)
    assert main([*argv, "--out", str(tmp_path / "daq")]) == 1
    assert capsys.readouterr().err.splitlines() == [f"etc-bench: error: {expected}"]
    assert not (tmp_path / "daq").exists()                 # nothing made for the run either


def test_cal_latency_refuses_a_plant_run_too_long_for_the_plant_before_any_node(tmp_path, monkeypatch, capsys):
    """cal-latency's plant runs 10 s + 1 s per write: a --writes whose run the plant would refuse
    is refused here, in one line, before any node starts."""
    from bench.cli import main
    from bench.commands import cal_latency

    writes = 2_000_000_000
    expected = _plant_error("--duration", str(10 + writes))
    monkeypatch.setattr(cal_latency, "node_pair", _no_node)
    assert main(["cal-latency", "--writes", str(writes), "--out", str(tmp_path / "cal")]) == 1
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"etc-bench: error: --writes {writes}") \
        and lines[0].endswith(expected), lines


def test_a_run_takes_no_bus_from_pythons_can_configuration(tmp_path, monkeypatch, capsys):
    """etc-bench run starts its nodes on a fresh udp_multicast group of their own whatever
    ~/.canrc and CAN_INTERFACE/CAN_CHANNEL say (concurrent runs must never share a bus), and its
    --help says so; given -i/-c, the nodes get exactly those."""
    import contextlib

    from bench import runner
    from bench.cli import main
    from dbc.cli import UsageError

    (tmp_path / ".canrc").write_text("[default]\ninterface = socketcan\nchannel = vcan7\n")
    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.setenv("CAN_INTERFACE", "socketcan")
    monkeypatch.setenv("CAN_CHANNEL", "vcan7")
    started = []

    @contextlib.contextmanager
    def node_pair(ecu_args, plant_args, label, **kwargs):
        started.append((ecu_args, plant_args))
        raise UsageError("not started here")
        yield

    monkeypatch.setattr(runner, "node_pair", node_pair)
    argv = ["run", "--controller", "pid", "--scenario", "step", "--out", str(tmp_path / "out")]
    assert main(argv) == 1
    assert main([*argv, "-i", "socketcan", "-c", "vcan9"]) == 1     # (virtual: refused, one process only)
    capsys.readouterr()
    (ecu_args, plant_args), (given_ecu, given_plant) = started
    for args in (ecu_args, plant_args):
        assert args[:2] == ["-i", "udp_multicast"] and "vcan7" not in args
        group = args[args.index("-c") + 1]
        assert group.startswith(("239.", "ff")), group        # a multicast group, IPv4 or IPv6
    for args in (given_ecu, given_plant):
        assert args[:4] == ["-i", "socketcan", "-c", "vcan9"]
    with pytest.raises(SystemExit):
        main(["run", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "fresh udp_multicast group" in text and "~/.canrc" in text


@pytest.mark.parametrize("command", ["daq", "cal-latency", "run"])
def test_an_unknown_controller_is_the_ecus_line_before_any_node(command, tmp_path, monkeypatch, capsys):
    """A --controller the ECU would refuse is refused in the ECU's own words (a real ``ecu``
    process says them), before any node starts."""
    from bench import runner
    from bench.cli import main
    from bench.commands import cal_latency, daq

    group, port = fresh_udp_group()
    proc = subprocess.run([sys.executable, "-m", "ecu", "-i", "udp_multicast", "-c", group, "--port", str(port),
                           "--controller", "nope"], capture_output=True, text=True, timeout=60)
    (line,) = proc.stderr.splitlines()
    assert proc.returncode != 0 and line.startswith("ecu: error: "), proc.stderr
    for module in (daq, cal_latency, runner):
        monkeypatch.setattr(module, "node_pair", _no_node)
    assert main([command, "--controller", "nope", "--out", str(tmp_path / "out")]) == 1
    assert capsys.readouterr().err.splitlines() == [f"etc-bench: error: {line.removeprefix('ecu: error: ')}"]
