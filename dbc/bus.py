"""Getting a node onto the bus: python-can's own CLI arguments, safe udp_multicast defaults,
a recorder that logs every frame in python-can formats, and one-line fatal errors.

Both nodes (``ecu``, ``plant``) and the bench use this, so all three accept the same bus
arguments as ``can.logger`` and ``cantools monitor``: ``-i/--interface``, ``-c/--channel``,
``-b/--bitrate``, ``--bus-kwargs KEY=VALUE ...``, plus python-can's config files
(``~/.canrc``, ``/etc/can.conf``) and environment (``CAN_INTERFACE``, ``CAN_CHANNEL``,
``CAN_BITRATE``).

udp_multicast (a cross-process bus with no root and no kernel CAN support) is always opened with
``hop_limit=0`` unless the user sets it: python-can's default of 1 sends every frame out of the
host's network interface onto the LAN; with 0 the frames stay on this host.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import socket
import sys
from pathlib import Path
from typing import Any, Callable, Iterable

import can
import can.cli
import can.util

log = logging.getLogger(__name__)

#: Fallback when neither the command line nor python-can's configuration names an interface.
DEFAULT_INTERFACE = "udp_multicast"
#: Our default udp_multicast group and port (organisation-local IPv4 scope, never routed).
DEFAULT_GROUP = "239.255.76.67"
DEFAULT_PORT = 43113


class UsageError(Exception):
    """A user mistake (bad option, unknown name, unreadable file): one line on stderr, exit 1."""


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
    try:
        config = dict(can.util.load_config(config=given))
    except can.CanInterfaceNotImplementedError as exc:
        # python-can refuses a configuration that names no interface at all: use ours
        if given.get("interface") or '"None"' not in str(exc):
            raise BusError(f"bad bus configuration: {exc}") from None
        config = dict(can.util.load_config(config={**given, "interface": DEFAULT_INTERFACE}))
    except Exception as exc:
        raise BusError(f"bad bus configuration: {exc}") from None
    if config["interface"] == "udp_multicast":
        if not config.get("channel"):
            config["channel"] = DEFAULT_GROUP
        config.setdefault("port", DEFAULT_PORT)
        config.setdefault("hop_limit", 0)
    if default_bitrate and not config.get("bitrate"):
        config["bitrate"] = default_bitrate
    return config


def describe(config: dict[str, Any]) -> str:
    text = f"{config['interface']} {config.get('channel')}"
    if config["interface"] == "udp_multicast":
        text += f" port {config['port']} hop_limit {config['hop_limit']}"
    elif config.get("bitrate"):
        text += f" {config['bitrate'] // 1000} kbit/s"
    return text


def log_channel(config: dict[str, Any]) -> str:
    """The interface name to write into candump-format logs: the SocketCAN interface itself,
    ``can0`` for buses that have no interface name (udp_multicast groups, virtual channels)."""
    if config.get("interface") == "socketcan" and config.get("channel"):
        return str(config["channel"])
    return "can0"


def open_bus(config: dict[str, Any]) -> can.BusABC:
    """Open the bus, turning every failure into a :class:`BusError` with one line of reason."""
    interface = config.get("interface")
    if interface not in can.VALID_INTERFACES:
        raise BusError(f"unknown CAN interface {interface!r} (python-can knows: "
                       f"{', '.join(sorted(can.VALID_INTERFACES))})")
    try:
        return can.Bus(**config)
    except Exception as exc:
        reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        cause = exc.__cause__
        if cause is not None and str(cause):
            reason += f" ({cause})"
        raise BusError(f"cannot open {describe(config)}: {reason}") from None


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


#: Log formats by suffix (python-can's writers).
LOG_SUFFIXES = (".blf", ".asc", ".log", ".mf4", ".csv", ".trc", ".blf.gz", ".asc.gz", ".log.gz")


class Recorder:
    """Writes frames to a python-can log whose format the suffix names (.blf, .asc, .log, .mf4, ...).

    ``record(msg)`` is called for every frame the node sends and every frame it receives, so the
    log holds the whole bus as this node saw it, its own transmissions included.

    ASAM MDF4 (.mf4, python-can's writer on asammdf: ``pip install etc-emulator[mdf]``) costs
    about 0.1 ms per frame and stalls of tens of ms in its writer, more than a 1 ms control
    step can carry; the recorder keeps the frames in memory and writes them in blocks of
    :data:`MF4_BLOCK` frames (about 40 s of this bus) and at :meth:`stop`.
    """

    MF4_BLOCK = 200_000

    def __init__(self, path: str | Path, channel: str = "can0"):
        path = Path(path)
        suffix = ("".join(path.suffixes[-2:]) if path.suffix == ".gz" else path.suffix).lower()
        if suffix not in LOG_SUFFIXES:
            raise BusError(f"unknown log format {path.suffix!r} for {path} (use .blf, .asc, .log or .mf4)")
        self._mf4: list[can.Message] | None = [] if suffix == ".mf4" else None
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            kwargs = {"channel": channel} if suffix.startswith(".log") else {}
            self.writer = can.Logger(path, **kwargs)
        except ImportError as exc:
            raise BusError(f"writing {path.name} needs asammdf ({exc}): pip install 'etc-emulator[mdf]'") from None
        except OSError as exc:
            raise BusError(f"cannot write log {path}: {exc.strerror or exc}") from None
        self.path = path
        self.count = 0

    def record(self, msg: can.Message) -> None:
        """Write one frame (set ``msg.is_rx = False`` on frames the node sent itself)."""
        if self._mf4 is not None:
            self._mf4.append(msg)
            if len(self._mf4) >= self.MF4_BLOCK:
                self._flush()
        else:
            self.writer.on_message_received(msg)
        self.count += 1

    def _flush(self) -> None:
        for msg in self._mf4:
            self.writer.on_message_received(msg)
        self._mf4.clear()

    def stop(self) -> None:
        """Flush and close the log (once; later calls do nothing)."""
        if self.writer is not None:
            if self._mf4:
                self._flush()
            self.writer.stop()
            self.writer = None

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


class Terminate(BaseException):
    """Raised in the main thread by SIGTERM/SIGINT so the node loop unwinds and flushes its log.

    A BaseException, as KeyboardInterrupt is: the guards that keep a defect in one request
    from taking the ECU down (``except Exception`` around an XCP or UDS handler) must not
    swallow a signal that lands while they run."""


def install_signal_handlers() -> None:
    def handler(signum, _frame):
        raise Terminate(signal.Signals(signum).name)

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)


def set_rt_priority(prog: str, priority: int) -> None:
    """Run this process under SCHED_FIFO at ``priority`` (1-99); a one-line warning where the
    host refuses (no root or CAP_SYS_NICE), and the node runs at normal priority."""
    if not 1 <= priority <= 99:
        raise UsageError(f"--rt-priority must be in 1..99, got {priority}")
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (AttributeError, OSError) as exc:
        print(f"{prog}: warning: cannot run at real-time priority {priority} "
              f"({getattr(exc, 'strerror', None) or exc}); running at normal priority", file=sys.stderr)


def fatal(prog: str, message: str, code: int = 1) -> None:
    """Print ``prog: error: message`` on stderr and exit (no traceback for user mistakes)."""
    print(f"{prog}: error: {message}", file=sys.stderr)
    raise SystemExit(code)


def parse_names(text: str, known: Iterable[str], what: str) -> list[str]:
    """Split a comma-separated option (``--controllers a,b``) and check every name against
    ``known``, with a one-line error naming the unknown ones and the choices."""
    known = tuple(known)
    names = [n.strip() for n in text.split(",") if n.strip()]
    bad = [n for n in names if n not in known]
    if bad:
        raise UsageError(f"unknown {what}(s) {', '.join(bad)} (choose from {', '.join(known)})")
    return names


def parse_assignments(items: Iterable[str], what: str) -> dict[str, str]:
    """Split ``NAME=VALUE`` strings into a dict, with a one-line error for a malformed one."""
    out: dict[str, str] = {}
    for item in items or ():
        name, sep, value = item.partition("=")
        if not sep or not name.strip():
            raise UsageError(f"{what} expects NAME=VALUE, got {item!r}")
        out[name.strip()] = value.strip()
    return out


def run_main(prog: str, body: Callable[[], int]) -> int:
    """Run a CLI body: known errors become one line on stderr and exit code 1, signals exit 0."""
    from dbc import DbcError

    try:
        return body()
    except Terminate:
        return 0
    except (UsageError, DbcError) as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 1
