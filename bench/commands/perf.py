"""``etc-bench perf``: the cost of one control step per controller (bench.perf); with
``--codec`` the DBC codec's cost per frame, with ``--inprocess`` whole in-process runs."""

from __future__ import annotations

import argparse

from dbc.cli import UsageError, check_seconds, parse_names
from ecu.control.registry import CONTROLLERS


#: The most closed-loop seconds perf times per controller, --seconds x --rounds: it keeps every
#: step's costs and the monitor's inputs (a few hundred bytes a step), and --seconds 1e8 asked numpy
#: for 745 GiB (a traceback).
MAX_STEP_SECONDS = 3600.0


def add_subparser(subparsers) -> None:
    p = subparsers.add_parser("perf", help="cost of one control step per controller (median and p99, microseconds)")
    p.add_argument("--controllers", default=None, help="comma-separated (default: all seven; with --inprocess sbcklf)")
    p.add_argument("--seconds", type=float, default=12.0,
                   help=f"closed-loop seconds per controller and round (default 12, at least 10; --seconds x "
                        f"--rounds at most {MAX_STEP_SECONDS:g})")
    p.add_argument("--rounds", type=int, default=3,
                   help="interleaved rounds, steps pooled (default 3)")
    p.add_argument("--json", default=None, metavar="FILE", help="also write the figures as JSON")
    p.add_argument("--codec", action="store_true",
                   help="instead: the per-frame cost of the DBC codec's encode and decode, against cantools'")
    p.add_argument("--inprocess", action="store_true",
                   help="instead: whole in-process lockstep runs of test 1 (both nodes, no bus), as x real time, "
                        "with every frame through the codec and SecOC and in the sweeps' compiled loop "
                        "(--rounds runs per controller, default controller sbcklf)")
    p.set_defaults(func=_do_perf, outputs={"json": "file"})


def _do_perf(args: argparse.Namespace) -> int:
    from bench import perf

    if args.codec and (args.inprocess or args.controllers is not None):
        raise UsageError(f"--codec measures the codec alone: no {'--inprocess' if args.inprocess else '--controllers'}")
    if args.codec:
        perf.write_json(args.json, {"codec": perf.print_codec_cost(), "unit": "us"})
        return 0
    if args.rounds < 1:
        raise UsageError("--rounds must be at least 1")
    default = "sbcklf" if args.inprocess else ",".join(CONTROLLERS)
    names = parse_names(default if args.controllers is None else args.controllers, CONTROLLERS, "controller")
    check_seconds(args.seconds, "--seconds")
    if not args.inprocess and args.seconds * 1000 < 10_000:
        raise UsageError("--seconds must give at least 10,000 steps (10 s)")
    if not args.inprocess and args.seconds * args.rounds > MAX_STEP_SECONDS:
        raise UsageError(f"--seconds x --rounds must be at most {MAX_STEP_SECONDS:g} s of steps per controller "
                         f"(every step's cost is kept), got {args.seconds:g} x {args.rounds}")
    from bench import runner

    runner.compile_node_kernels()      # before any timing: one line each on a cold cache
    if args.inprocess:
        perf.write_json(args.json, {"inprocess": perf.inprocess_speed(names, args.rounds)})
        return 0
    perf.run(names, args.seconds, args.json, args.rounds)
    return 0
