"""``etc-bench``: run the ECU and the plant over a bus, record it, score the log.

    etc-bench                          # the paper's experiment: six controllers x test 1, test 2
    etc-bench --tests test1,test2,step --controllers sbcklf,pid --jobs 2 --out results
    etc-bench run --controller pid --scenario step      # one run
    etc-bench analyze results/logs/sbcklf-test1-seed0.blf
    etc-bench busload                  # bus load of the DBC schedule
    etc-bench perf                     # cost of one control step per controller (--codec, --inprocess)
    etc-bench tune                     # the fair tuning procedure
    etc-bench sweep --n 500            # Monte Carlo over a production spread (local pool or --dask)
    etc-bench periods run.log          # measured message periods and bus load of a capture
    etc-bench attack spoof             # attack the nodes on a bus (spoof, replay, flood, fuzz, bruteforce)

Each subcommand is a module of bench/commands/ that registers itself (``add_subparser``).
"""

from __future__ import annotations

import argparse
import importlib
import os
import pkgutil
import re
import signal
import sys
import threading

from bench import commands, pools, tmpdirs
from bench.commands.common import PROG
from dbc.cli import Terminate, check_outputs, run_main

#: The subcommand run when the command line names none.
DEFAULT_COMMAND = "experiment"


def _build() -> tuple[argparse.ArgumentParser, argparse.Action]:
    """The parser and its subparsers action: every module of bench/commands/ that defines
    ``add_subparser`` registers its subcommand(s), in the order of the module names."""
    p = argparse.ArgumentParser(prog=PROG, description="ETC bench: ECU and plant over a CAN bus, scored from the bus log. "
                                f"Without a command: the experiment (etc-bench {DEFAULT_COMMAND} --help).")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    for info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda m: m.name):
        module = importlib.import_module(f"{commands.__name__}.{info.name}")
        if hasattr(module, "add_subparser"):
            module.add_subparser(sub)
    return p, sub


def build_parser() -> argparse.ArgumentParser:
    """The ``etc-bench`` parser with every subcommand registered."""
    return _build()[0]


def main(argv: list[str] | None = None) -> int:
    parser, sub = _build()
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and not argv[0].startswith("-") and argv[0] not in sub.choices:
        # the default command takes no positional argument: a word first is a command mistyped
        import difflib

        close = difflib.get_close_matches(argv[0], list(sub.choices), n=1)
        parser.error(f"unknown command {argv[0]!r}" + (f"; did you mean {close[0]}?" if close else "")
                     + f" (choose from {', '.join(sub.choices)})")
    if not argv or (argv[0] not in sub.choices and argv[0] not in ("-h", "--help")):
        argv = [DEFAULT_COMMAND, *argv]
    if argv[0] in sub.choices:
        argv = _negative_ranges(sub.choices[argv[0]], argv)
    args = parser.parse_args(argv)

    def body() -> int:
        check_outputs(args)                   # an unwritable --out or --json: refused before any run
        tmpdirs.remove_stale(prog=PROG)       # what a SIGKILLed etc-bench left in the temporary folder
        # SIGTERM unwinds as a Ctrl-C does; not where the caller (main() called from Python) has a
        # handler of its own, and only in the main thread, where signals go
        ours = threading.current_thread() is threading.main_thread() and \
            signal.getsignal(signal.SIGTERM) is signal.SIG_DFL
        if ours:
            signal.signal(signal.SIGTERM, _Sigterm())
        try:
            return args.func(args)
        except KeyboardInterrupt:             # a Ctrl-C: one line, the shell's 128 + SIGINT
            print(f"{PROG}: interrupted", file=sys.stderr)
            return 130
        except Terminate:                     # SIGTERM (a CI job's time-out, kill): 128 + SIGTERM,
            print(f"{PROG}: terminated", file=sys.stderr)     # after the nodes and files are cleaned up
            return 143
        finally:                              # (main() called from Python: the default back)
            if ours:
                signal.signal(signal.SIGTERM, signal.SIG_DFL)
    return run_main(PROG, body)


def _negative_ranges(command: argparse.ArgumentParser, argv: list[str]) -> list[str]:
    """``--temperature -40,125`` as ``--temperature=-40,125``: argparse takes a value that begins
    with '-' and is no number (a LOW,HIGH range of ``sweep`` whose low end is negative) for an
    option, and stops with "expected one argument"."""
    ranges = {flag for action in command._actions if action.metavar == "LOW,HIGH" for flag in action.option_strings}
    out = list(argv)
    for i in range(len(out) - 1, 0, -1):
        if out[i - 1] in ranges and re.match(r"-\.?\d", out[i]) and "--" not in out[:i]:
            out[i - 1:i + 1] = [f"{out[i - 1]}={out[i]}"]
    return out


class _Sigterm:
    """etc-bench's SIGTERM handler: raise Terminate in the main thread, which unwinds as a Ctrl-C
    does (the runs under way are ended, their nodes stopped, their temporary files removed); a
    second SIGTERM meanwhile is ignored. While a process pool forks its workers the exception
    waits until it has (bench.pools.defer). In a process forked from this one (tune's worker
    pool), which inherits the handler, SIGTERM's default action: it ends the worker."""

    def __init__(self):
        self.pid, self.fired = os.getpid(), False

    def __call__(self, _signum, _frame) -> None:
        if os.getpid() != self.pid:
            signal.signal(signal.SIGTERM, signal.SIG_DFL)
            os.kill(os.getpid(), signal.SIGTERM)
            return
        if self.fired:
            return
        self.fired = True
        if not pools.defer(Terminate("SIGTERM")):
            raise Terminate("SIGTERM")
