"""``etc-bench busload``: bus load of the DBC's cyclic schedule (worst-case bit stuffing),
optionally with an XCP DAQ list at the 1 ms event."""

from __future__ import annotations

import argparse

import dbc
from dbc.busload import format_schedule, schedule_load
from dbc.cli import UsageError, parse_names


def add_subparser(subparsers) -> None:
    p = subparsers.add_parser("busload", help="bus load of the DBC's cyclic schedule (worst-case bit stuffing)")
    p.add_argument("--dbc", default=None, metavar="FILE")
    p.add_argument("--daq", nargs="?", const=True, default=None, metavar="NAMES",
                   help="add an XCP DAQ list at the 1 ms event (comma-separated measurements of ecu/etc.a2l; "
                        "without NAMES the README's list), as its DTOs go on the bus: 2-byte timestamp, "
                        "PID_OFF unless --daq-pid")
    p.add_argument("--daq-pid", action="store_true", help="DTOs with a PID (one byte each, ODTs as pyxcp packs them)")
    p.set_defaults(func=_do_busload)


def _do_busload(args: argparse.Namespace) -> int:
    if args.daq_pid and args.daq is None:
        raise UsageError("--daq-pid needs --daq (it sets how the DAQ list's DTOs are packed)")
    db = dbc.load(args.dbc)
    rows, rate = schedule_load(db)
    if args.daq is not None:
        from bench.xcp import daq_frames
        from ecu.xcp.signals import MEASUREMENTS

        # --daq alone: the README's list; --daq '' names none (it was taken for the README's list)
        names = None if args.daq is True else parse_names(args.daq, (m.name for m in MEASUREMENTS), "measurement")
        rows += daq_frames(names, rate, pid_off=not args.daq_pid, db=db)
    print(format_schedule(rows, rate))
    return 0
