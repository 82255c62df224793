"""Getting onto the bus (dbc/bus.py): udp_multicast's safe defaults and its receive queue."""

from __future__ import annotations

import argparse
from pathlib import Path

import can
import pytest

from dbc.bus import add_bus_arguments, bus_config, describe, fresh_udp_group, open_bus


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
