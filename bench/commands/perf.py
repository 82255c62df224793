"""``etc-bench perf``: the cost of one control step per controller (bench.perf)."""

from __future__ import annotations

import argparse

from dbc.cli import UsageError, parse_names
from ecu.control.registry import CONTROLLERS


def add_subparser(subparsers) -> None:
    p = subparsers.add_parser("perf", help="cost of one control step per controller (median and p99, microseconds)")
    p.add_argument("--controllers", default=",".join(CONTROLLERS), help="comma-separated (default: all six)")
    p.add_argument("--seconds", type=float, default=12.0, help="closed-loop seconds per controller (default 12)")
    p.add_argument("--rounds", type=int, default=3,
                   help="interleaved rounds, steps pooled (default 3)")
    p.add_argument("--json", default=None, metavar="FILE", help="also write the figures as JSON")
    p.set_defaults(func=_do_perf)


def _do_perf(args: argparse.Namespace) -> int:
    from bench import perf

    names = parse_names(args.controllers, CONTROLLERS, "controller")
    if args.seconds * 1000 < 10_000:
        raise UsageError("--seconds must give at least 10,000 steps (10 s)")
    if args.rounds < 1:
        raise UsageError("--rounds must be at least 1")
    perf.run(names, args.seconds, args.json, args.rounds)
    return 0
