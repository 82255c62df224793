"""``etc-bench``: run the ECU and the plant over a bus, record it, score the log.

    etc-bench                          # the paper's experiment: six controllers x test 1, test 2
    etc-bench --tests test1,test2,step --controllers sbcklf,pid --jobs 2 --out results
    etc-bench run --controller pid --scenario step      # one run
    etc-bench analyze results/logs/sbcklf-test1-seed0.blf
    etc-bench busload                  # bus load of the DBC schedule
    etc-bench perf                     # cost of one control step per controller
    etc-bench tune                     # the fair tuning procedure
    etc-bench sweep --n 500            # Monte Carlo over a production spread (local pool or --dask)
    etc-bench periods run.log          # measured message periods and bus load of a capture
    etc-bench attack spoof             # attack the nodes on a bus (spoof, replay, flood, fuzz, bruteforce)
"""

from __future__ import annotations

import argparse
import sys

import dbc
from dbc.bus import UsageError, add_bus_arguments, run_main
from dbc.busload import format_schedule, schedule_load

PROG = "etc-bench"


def _bus_args(args: argparse.Namespace) -> list[str] | None:
    """Explicit bus arguments to pass to the nodes, or None for a fresh udp_multicast group."""
    out: list[str] = []
    for key, flag in (("interface", "-i"), ("channel", "-c"), ("bitrate", "-b"), ("port", "--port")):
        if key in args and getattr(args, key) is not None:
            out += [flag, str(getattr(args, key))]
    if "bus_kwargs" in args and args.bus_kwargs:
        out += ["--bus-kwargs", *(f"{k}={v}" for k, v in args.bus_kwargs.items())]
    return out or None


def cmd_experiment(args: argparse.Namespace) -> int:
    from bench import experiment

    args.bus_args = _bus_args(args)
    return experiment.run_experiment(args)


def format_score(s) -> str:
    """One paragraph of a run's metrics (bench.metrics.Score)."""
    parts = "".join(f", TEB {k} {v:.4f}" for k, v in s.teb_parts.items())
    resp = f"{s.response_s:.4f} s over {len(s.edges)} rising edge(s)" if s.edges else "- (no rising edge)"
    return (f"MAX {s.max_deg:.4f} deg   RMS {s.rms_deg:.4f} deg   SSEB {s.sseb_deg:.4f} deg   "
            f"TEB {s.teb_deg:.4f} deg{parts}\nresponse {resp}   raw sensor error RMS {s.raw_rms_deg:.4f} deg   "
            f"estimate error RMS {s.est_rms_deg:.4f} deg")


def cmd_run(args: argparse.Namespace) -> int:
    from bench import runner
    from bench.logs import read_log
    from bench.metrics import score

    spec = runner.RunSpec(controller=args.controller, scenario=args.scenario, seed=args.seed,
                          noise=args.noise, noise_level_deg=args.noise_level, mode=args.mode,
                          duration_s=args.duration, plant_set=args.plant_set, ecu_set=args.ecu_set,
                          faults=args.fault, bus_args=_bus_args(args))
    print(f"{PROG}: running {spec.controller} on {spec.scenario} ({spec.mode}, seed {spec.seed}, "
          f"noise {spec.noise} {spec.noise_level_deg:g} deg RMS)", file=sys.stderr)
    result = runner.run(spec, args.out)
    run = read_log(result.log)
    if len(run) == 0:
        raise UsageError(f"{result.log}: no control steps recorded")
    print(f"{spec.controller} on {spec.scenario}: {len(run)} steps in {result.wall_s:.2f} s wall")
    print(format_score(score(run)))
    print(f"log: {result.log}   ({result.plant_report.removeprefix('plant: ')})")
    return 0


def cmd_analyze(args: argparse.Namespace) -> int:
    from bench.logs import read_log
    from bench.metrics import score

    run = read_log(args.log)
    if len(run) == 0:
        raise UsageError(f"{args.log}: no control steps in this log (no {dbc.STATUS} frames answering a {dbc.TRUTH} frame)")
    s = score(run, args.start)
    print(f"{args.log}: {len(run)} steps ({run.t[-1] - run.t[0] + 1e-3:.3f} s), scored from {s.start_s:.3f} s")
    print(format_score(s))
    if run.bad_frames:
        print("rejected frames: " + ", ".join(f"{k} {v}" for k, v in sorted(run.bad_frames.items())))
    return 0


def cmd_busload(args: argparse.Namespace) -> int:
    rows, rate = schedule_load(dbc.load(args.dbc))
    print(format_schedule(rows, rate))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description="ETC bench: ECU and plant over a CAN bus, scored from the bus log. "
                                "Without a command: the experiment (etc-bench experiment --help).")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    from bench import experiment
    e = sub.add_parser("experiment", help="the paper's experiment over the bus (the default command)")
    experiment.add_arguments(e)
    add_bus_arguments(e)
    e.set_defaults(func=cmd_experiment)

    r = sub.add_parser("run", help="run one controller on one scenario over the bus and score it")
    r.add_argument("--controller", default="sbcklf")
    r.add_argument("--scenario", default="step", help="step, test1, test2 or a .csv pedal replay")
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--noise", default="bimodal")
    r.add_argument("--noise-level", type=float, default=1.0, metavar="DEG")
    r.add_argument("--mode", default="lockstep", choices=("lockstep", "realtime"))
    r.add_argument("--duration", type=float, default=None, metavar="S")
    r.add_argument("--plant-set", action="append", default=[], metavar="NAME=VALUE")
    r.add_argument("--ecu-set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    r.add_argument("--fault", action="append", default=[], metavar="NAME[=VALUE][@START[:END]]",
                   help="inject a plant fault (repeatable), e.g. --fault tps2-drift=5@1.0 (see plant --help)")
    r.add_argument("--out", default="results", metavar="DIR")
    add_bus_arguments(r)
    r.set_defaults(func=cmd_run)

    a = sub.add_parser("analyze", help="score a recorded log (.blf, .asc, candump .log)")
    a.add_argument("log")
    a.add_argument("--start", type=float, default=None, metavar="S",
                   help="score from S seconds (default: from the first move of the target)")
    a.set_defaults(func=cmd_analyze)

    b = sub.add_parser("busload", help="bus load of the DBC's cyclic schedule (worst-case bit stuffing)")
    b.add_argument("--dbc", default=None, metavar="FILE")
    b.set_defaults(func=cmd_busload)

    from bench import attack, perf, periods, sweep, tune
    attack.add_parser(sub)
    perf.add_parser(sub)
    periods.add_parser(sub)
    tune.add_parser(sub)
    sweep.add_parser(sub)
    return p


COMMANDS = ("experiment", "run", "analyze", "busload", "perf", "tune", "periods", "sweep", "attack")


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or (argv[0] not in COMMANDS and argv[0] not in ("-h", "--help")):
        argv = ["experiment", *argv]
    args = parser.parse_args(argv)
    return run_main(PROG, lambda: args.func(args))
