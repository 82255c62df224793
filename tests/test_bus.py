"""Getting onto the bus (dbc/bus.py): udp_multicast's safe defaults and its receive queue."""

from __future__ import annotations

import argparse
from pathlib import Path

import can
import pytest

from dbc.bus import BusError, add_bus_arguments, bus_config, describe, fresh_udp_group, open_bus


def test_udp_multicast_stays_on_this_host_unless_told():
    parser = argparse.ArgumentParser()
    add_bus_arguments(parser)
    config = bus_config(parser.parse_args(["-i", "udp_multicast"]))
    assert config["hop_limit"] == 0
    config = bus_config(parser.parse_args(["-i", "udp_multicast", "--bus-kwargs", "hop_limit=1"]))
    assert config["hop_limit"] == 1


def test_a_node_on_the_virtual_bus_says_it_reaches_no_other_process():
    parser = argparse.ArgumentParser()
    add_bus_arguments(parser)
    text = describe(bus_config(parser.parse_args(["-i", "virtual", "-c", "x"])))
    assert text.startswith("virtual x") and "no other process is on it" in text
    assert "process" not in describe(bus_config(parser.parse_args(["-i", "udp_multicast"])))


def test_a_node_socket_queues_about_ten_times_the_kernels_default():
    # what the kernel's default queue holds is the oracle: a plain python-can bus beside ours
    rmem_max = int(Path("/proc/sys/net/core/rmem_max").read_text())
    if rmem_max < 1 << 20:
        pytest.skip(f"net.core.rmem_max is {rmem_max}: the kernel caps every queue below 1 MiB")
    group, port = fresh_udp_group()
    config = {"interface": "udp_multicast", "channel": group, "port": port, "hop_limit": 0}
    with can.Bus(**config) as plain, open_bus(config) as node, can.Bus(**config) as sender:
        sent = 4000
        for i in range(sent):
            sender.send(can.Message(arbitration_id=0x0B0, data=i.to_bytes(8, "little"), is_extended_id=False))
        held = {}
        for name, bus in (("plain", plain), ("node", node)):
            held[name] = 0
            while bus.recv(0.05) is not None:
                held[name] += 1
    assert held["plain"] < 400                       # 256 on Linux's default of 208 KiB
    assert held["node"] >= 8 * held["plain"], held   # 2,520 in 1 MiB (the kernel doubles it)


def test_a_node_on_another_bitrate_than_the_dbcs_says_so_in_one_warning_and_runs(tmp_path, monkeypatch):
    """-b/--bitrate or python-can's CAN_BITRATE other than the DBC's BA_ "Baudrate" (read here
    from the file's text): one warning line naming both rates, after the banner, and the node
    runs on (it waits for its peer, and gives up on it as it would at any rate); the DBC's own
    rate, given explicitly, is no warning. The nodes are forked by bench.nodes (what ``python -m
    ecu`` and ``python -m plant`` are, in the environment of this process when each starts),
    without an interpreter's start-up and imports each."""
    import re

    import dbc
    from bench.nodes import Node

    (declared,) = re.findall(r'^BA_ "Baudrate" (\d+);', dbc.DBC_PATH.read_text(), re.M)
    other = int(declared) // 2

    def start(module, *args, env=None):
        group, port = fresh_udp_group()
        with monkeypatch.context() as patch:
            for name, value in (env or {}).items():
                patch.setenv(name, value)
            node = Node(module, ["-i", "udp_multicast", "-c", group, "--port", str(port), "--peer-timeout", "1",
                                 *args], tmp_path / f"{module}-{len(nodes)}.err")
        nodes.append(node)
        return node
    nodes: list = []
    # a bit timing (python-can's --timing): 8 MHz / (brp (1 + tseg1 + tseg2)) bit/s, so brp 2 and
    # 1 + 5 + 2 time quanta give 500 kbit/s, brp 1 1 Mbit/s; an interface takes it over a bitrate
    assert int(declared) == 8_000_000 // (1 + 5 + 2)
    timing = ["f_clock=8000000", "tseg1=5", "tseg2=2", "sjw=1", "nof_samples=1"]
    try:
        procs = {"plant -b": start("plant", "-b", str(other)),
                 "ecu CAN_BITRATE": start("ecu", env={"CAN_BITRATE": str(other)}),
                 "ecu --timing": start("ecu", "--timing", "brp=2", *timing),
                 "plant -b declared": start("plant", "-b", declared),
                 "ecu -b declared": start("ecu", "-b", declared),
                 "plant --timing declared": start("plant", "--timing", "brp=1", *timing)}
        for proc in procs.values():
            assert proc.wait(120) is not None, proc.stderr()
    finally:
        for node in nodes:
            node.stop(grace_s=0)
    for name, proc in procs.items():
        err = proc.stderr()
        prog = name.split()[0]
        warnings = [ln for ln in err.splitlines() if "bitrate" in ln]
        lines = err.splitlines()
        assert lines[0].startswith(f"{prog}: ") and "warning" not in lines[0], err       # the banner first
        assert "is the " in lines[-1] and "running on this bus?" in lines[-1], err    # ran: gave up on its peer
        if name.endswith("declared"):
            assert warnings == [], err
        else:
            assert len(warnings) == 1 and warnings[0].startswith(f"{prog}: warning: ") \
                and f"{other} bit/s" in warnings[0] and f"{declared} bit/s" in warnings[0], err
            # (udp_multicast has no bit rate: the line says the rate is ignored there)
            assert "python-can's udp_multicast interface has no bit rate and ignores it" in warnings[0], err


def test_the_bitrate_warning_on_an_interface_with_a_bit_rate_and_on_one_without(capsys):
    """On a CAN interface (pcan here: no bus is opened) the rate matters to every node; on
    udp_multicast and virtual it is ignored, and the line says so. The DBC's rate: no line."""
    import dbc
    from dbc.cli import warn_bitrate

    db = dbc.load()
    warn_bitrate("ecu", {"interface": "pcan", "channel": "PCAN_USBBUS1", "bitrate": 500_000}, db)
    warn_bitrate("ecu", {"interface": "virtual", "channel": "x", "bitrate": 250_000}, db)
    warn_bitrate("ecu", {"interface": "pcan", "channel": "PCAN_USBBUS1", "bitrate": 1_000_000}, db)
    assert capsys.readouterr().err.splitlines() == [
        'ecu: warning: bitrate 500000 bit/s is not the 1000000 bit/s the DBC declares (BA_ "Baudrate"); '
        "every node on the bus must run the same rate",
        'ecu: warning: bitrate 250000 bit/s is not the 1000000 bit/s the DBC declares (BA_ "Baudrate"); '
        "python-can's virtual interface has no bit rate and ignores it, but on a CAN bus every node must run "
        "the DBC's"]


def test_a_bus_error_that_repeats_its_cause_says_it_once():
    # ecu -i slcan -c /dev/nonexist: "[Errno 2] could not open port /dev/nonexist: ... ([Errno 2]
    # could not open port /dev/nonexist: ...)", python-can's CanInitializationError and its cause
    pytest.importorskip("serial")
    with pytest.raises(BusError) as err:
        open_bus({"interface": "slcan", "channel": "/dev/nonexistent-tty", "bitrate": 1_000_000})
    text = str(err.value)
    assert text.startswith("cannot open slcan /dev/nonexistent-tty 1000 kbit/s: ")
    assert text.count("could not open port") == 1, text
