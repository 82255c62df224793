"""Getting a node onto the bus: python-can's own CLI arguments and configuration, the safe
udp_multicast defaults, and a bus that fails with one line of reason.

Both nodes (``ecu``, ``plant``) and the bench use this, so all three accept the same bus
arguments as ``can.logger`` and ``cantools monitor``: ``-i/--interface``, ``-c/--channel``,
``-b/--bitrate``, ``--bus-kwargs KEY=VALUE ...``, plus python-can's config files
(``~/.canrc``, ``/etc/can.conf``) and environment (``CAN_INTERFACE``, ``CAN_CHANNEL``,
``CAN_BITRATE``).

udp_multicast (a cross-process bus with no root and no kernel CAN support) is always opened with
``hop_limit=0`` unless the user sets it: python-can's default of 1 sends every frame out of the
host's network interface onto the LAN; with 0 the frames stay on this host. Its sockets also get
a receive queue of :data:`UDP_RECEIVE_QUEUE` bytes (the kernel caps it at net.core.rmem_max):
the kernel's default of 208 KiB holds 256 frames, about 55 ms of this bus (its sender's echoes
included), and a node that a busy host does not schedule for longer, or that an attacker's
flood outruns, loses frames; 1 MiB (which the kernel doubles) holds about 2,500. Deeper would
only queue a flood's frames ahead of the next genuine one for longer.
"""

from __future__ import annotations

import argparse
import logging
import socket
from typing import Any

import can
import can.cli
import can.util

from dbc.cli import UsageError, reason

log = logging.getLogger(__name__)

#: Fallback when neither the command line nor python-can's configuration names an interface.
DEFAULT_INTERFACE = "udp_multicast"
#: Our default udp_multicast group and port (organisation-local IPv4 scope, never routed).
DEFAULT_GROUP = "239.255.76.67"
DEFAULT_PORT = 43113
#: udp_multicast: the receive queue a node's socket asks the kernel for (SO_RCVBUF, bytes)
UDP_RECEIVE_QUEUE = 1 << 20


class BusError(UsageError):
    """The bus cannot be opened or used (one-line message for the user)."""


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    """python-can's bus arguments (``can.cli.add_bus_arguments``) plus ``--port`` for udp_multicast."""
    can.cli.add_bus_arguments(parser)
    group = next(g for g in parser._action_groups if g.title == "bus arguments")
    group.add_argument("--port", type=int, default=argparse.SUPPRESS,
                       help=f"udp_multicast: UDP port (default {DEFAULT_PORT}); the channel is the "
                            f"multicast group (default {DEFAULT_GROUP}). Frames never leave the host: "
                            "hop_limit=0 unless --bus-kwargs hop_limit=N says otherwise.")


def bus_config(namespace: argparse.Namespace | None = None, *, default_bitrate: int | None = None,
               **overrides: Any) -> dict[str, Any]:
    """The keyword arguments for :func:`can.Bus` from CLI arguments, config files and defaults."""
    given: dict[str, Any] = {}
    if namespace is not None:
        for key in ("channel", "interface", "bitrate", "fd", "data_bitrate", "timing", "port"):
            if key in namespace and getattr(namespace, key) is not None:
                given[key] = getattr(namespace, key)
        if "bus_kwargs" in namespace and namespace.bus_kwargs:
            given.update(namespace.bus_kwargs)
    given.update({k: v for k, v in overrides.items() if v is not None})
    port = given.get("port")
    if isinstance(port, int) and not 0 < port < 65535:      # (python-can's range, which it calls
        raise BusError(f"bad bus configuration: port {port} is not a UDP port "      # "0-65535")
                       "1..65534 (--port or --bus-kwargs port=N)")
    try:
        try:
            config = dict(can.util.load_config(config=given))
        except can.CanInterfaceNotImplementedError as exc:
            # python-can refuses a configuration that names no interface at all: use ours
            # (checked as the first: --port 0 without -i is the second load's error)
            if given.get("interface") or '"None"' not in str(exc):
                raise
            config = dict(can.util.load_config(config={**given, "interface": DEFAULT_INTERFACE}))
    except Exception as exc:
        raise BusError(f"bad bus configuration: {_one_line(exc)}") from None
    rate = config.get("bitrate")             # (python-can keeps a config file's or CAN_BITRATE's
    if rate is not None and not (isinstance(rate, int) and rate >= 1):      # "fast" as text)
        raise BusError(f"bad bus configuration: bitrate {rate!r} is not a number of bit/s >= 1 "
                       "(-b/--bitrate, CAN_BITRATE or the config file's bitrate)")
    if config["interface"] == "udp_multicast":
        if not config.get("channel"):
            config["channel"] = DEFAULT_GROUP
        config.setdefault("port", DEFAULT_PORT)
        config.setdefault("hop_limit", 0)
    if default_bitrate and not config.get("bitrate"):
        config["bitrate"] = default_bitrate
    return config


def _one_line(exc: BaseException) -> str:
    """A configuration error's whole message on one line: configparser's for a malformed
    ~/.canrc puts the file and the line on the lines after the first."""
    return " ".join(str(exc).split()) or type(exc).__name__


def describe(config: dict[str, Any]) -> str:
    """The bus in a few words, for a node's banner and errors; python-can's ``virtual`` interface
    says that it reaches no other process (a node on it sees only buses of its own process)."""
    text = f"{config['interface']} {config.get('channel')}"
    if config["interface"] == "udp_multicast":
        text += f" port {config['port']} hop_limit {config['hop_limit']}"
    elif config.get("bitrate"):
        text += f" {config['bitrate'] // 1000} kbit/s"
    if config["interface"] == "virtual":
        text += " (python-can's in-process bus: no other process is on it; udp_multicast or socketcan reach one)"
    return text


def log_channel(config: dict[str, Any]) -> str:
    """The interface name to write into candump-format logs: the SocketCAN interface itself,
    ``can0`` for buses that have no interface name (udp_multicast groups, virtual channels)."""
    if config.get("interface") == "socketcan" and config.get("channel"):
        return str(config["channel"])
    return "can0"


def _half_built(record: logging.LogRecord) -> bool:
    """python-can's warning that a bus was "not properly shut down", from the __del__ of one whose
    __init__ raised: the open's one-line error already says so."""
    return "not properly shut down" not in record.getMessage()


def open_bus(config: dict[str, Any], receive_queue: int = UDP_RECEIVE_QUEUE) -> can.BusABC:
    """Open the bus, turning every failure into a :class:`BusError` with one line of reason;
    a udp_multicast socket gets a receive queue of ``receive_queue`` bytes."""
    interface = config.get("interface")
    if interface not in can.VALID_INTERFACES:
        raise BusError(f"unknown CAN interface {interface!r} (python-can knows: "
                       f"{', '.join(sorted(can.VALID_INTERFACES))})")
    error = None
    can_log = logging.getLogger("can.bus")
    can_log.addFilter(_half_built)
    try:
        try:
            bus = can.Bus(**config)
        except Exception as exc:
            why = reason(exc)
            cause = str(exc.__cause__ or "")
            if cause and cause not in why:            # (slcan's error repeats its cause's)
                why += f" ({cause})"
            error = BusError(f"cannot open {describe(config)}: {why}")
        # (the exception gone, the half-built bus it held is freed: its __del__ warns; no name
        # may keep its cause, whose traceback's frames hold the half-built bus's __init__)
    finally:
        can_log.removeFilter(_half_built)
    if error is not None:
        raise error
    if interface == "udp_multicast":
        # python-can's socket, through its public fileno(); the duplicate shares the socket
        with socket.fromfd(bus.fileno(), socket.AF_INET, socket.SOCK_DGRAM) as sock:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, receive_queue)
    return bus


def fresh_udp_group(seed: int | None = None) -> tuple[str, int]:
    """A multicast group and a free UDP port for one run, so concurrent runs never cross-talk.

    Linux delivers a multicast datagram to every socket bound to its port that joined *any*
    group on the host, so the port is what isolates runs; the group is varied as well.
    """
    import random

    rnd = random.Random(seed)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("", 0))
        port = s.getsockname()[1]
    return f"239.255.{rnd.randrange(1, 255)}.{rnd.randrange(1, 255)}", port
