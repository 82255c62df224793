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
    """One paragraph of a run's metrics (bench.metrics.Score), each reference labelled."""
    parts = "".join(f", TEB {k} {v:.4f}" for k, v in s.teb_parts.items())
    resp = f"{s.response_s:.4f} s over {len(s.edges)} rising edge(s)" if s.edges else "- (no rising edge)"
    out = (f"vs ECU target:    MAX {s.max_deg:.4f} deg   RMS {s.rms_deg:.4f} deg   SSEB {s.sseb_deg:.4f} deg   "
           f"TEB {s.teb_deg:.4f} deg{parts}\n                  lag at 90 % {resp}\n")
    d = s.demand
    if d.samples:
        dparts = "".join(f", TEB {k} {v:.4f}" for k, v in d.teb_parts.items())
        dresp = (f"{d.rise_s:.4f} s from the start of the rise, over {len(d.edges)} rising edge(s)"
                 if d.edges else "- (no rising edge)")
        out += (f"vs driver demand: MAX {d.max_deg:.4f} deg   RMS {d.rms_deg:.4f} deg   SSEB {d.sseb_deg:.4f} deg   "
                f"TEB {d.teb_deg:.4f} deg{dparts}\n                  response {dresp}\n"
                f"target lag behind the demand {s.target_lag_s * 1e3:.2f} ms\n")
    else:
        out += "vs driver demand: - (no ETC_PEDAL frames in the log)\n"
    return out + (f"raw sensor error RMS {s.raw_rms_deg:.4f} deg   estimate error RMS {s.est_rms_deg:.4f} deg")


def plant_name(spec: str) -> str:
    """The plant ``spec`` checked (plant.units.load: a one-line error for an unknown name or a
    bad file) and returned as the runs name it."""
    from plant import units

    try:
        units.load(spec)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    return spec


def add_plant_argument(p: argparse.ArgumentParser) -> None:
    """``--plant NAME|FILE.toml`` (run, experiment)."""
    from plant import units

    p.add_argument("--plant", default=units.DEFAULT_PLANT, metavar="NAME|FILE.toml",
                   help=f"the throttle body: {', '.join(units.NAMES)} or a plant file (default "
                        f"{units.DEFAULT_PLANT}: the frozen production unit; nominal: the ECU's own "
                        "model); --plant-set overrides parameters on top of it")


def cmd_run(args: argparse.Namespace) -> int:
    from bench import runner
    from bench.logs import read_log
    from bench.metrics import score
    from ecu.inject import parse_inject

    for text in args.inject:                  # a bad one: a one-line error before any node starts
        try:
            parse_inject(text)
        except ValueError as exc:
            raise UsageError(f"--inject: {exc}") from None
    spec = runner.RunSpec(controller=args.controller, scenario=args.scenario, seed=args.seed,
                          noise=args.noise, noise_level_deg=args.noise_level, mode=args.mode,
                          duration_s=args.duration, plant=plant_name(args.plant), plant_set=args.plant_set,
                          ecu_set=args.ecu_set, faults=args.fault, injects=args.inject, bus_args=_bus_args(args),
                          log_format=args.log_format)
    print(f"{PROG}: running {spec.controller} on {spec.scenario} ({spec.mode}, seed {spec.seed}, "
          f"plant {spec.plant}" + (f" with {' '.join(spec.plant_set)}" if spec.plant_set else "")
          + f", noise {spec.noise} {spec.noise_level_deg:g} deg RMS)", file=sys.stderr)
    result = runner.run(spec, args.out)
    run = read_log(result.log)
    if len(run) == 0:
        raise UsageError(f"{result.log}: no control steps recorded")
    print(f"{spec.controller} on {spec.scenario}, plant {spec.plant}: {len(run)} steps in {result.wall_s:.2f} s wall")
    print(format_score(score(run)))
    print(f"log: {result.log}   ({result.plant_report.removeprefix('plant: ')})")
    if result.ecu_report:
        print(result.ecu_report)              # "ecu: state ...; DTCs: ..." (its stored DTCs)
    return 0


#: analyze refuses a log with more than this percentage of its steps missing (see check_losses).
MAX_MISSING_PCT = 1.0


def check_losses(run, log, max_missing_pct: float = MAX_MISSING_PCT) -> None:
    """Warn (one line on stderr, with the count) on any missing step; refuse (UsageError) above
    ``max_missing_pct`` per cent of the steps. Why 1 %: a missing step can hold any error up to
    MAX, so with a fraction f missing the RMS is uncertain by up to sqrt(RMS^2 + f MAX^2) - RMS,
    and MAX itself may be the lost sample; at f = 1 % and today's test-1 figures (RMS 0.10,
    MAX 0.36 deg) that bound is 6 % of the RMS, the same order as the difference between two
    controllers worth ranking; above it the table would rank noise."""
    missing, expected = run.missing_steps, max(run.steps_expected, len(run))
    if not missing:
        return
    pct = 100.0 * missing / expected
    longest = max((n for _, n in run.gaps), default=0)
    print(f"{PROG}: warning: {log}: {missing} of {expected} steps missing ({pct:.2f} %; "
          f"{len(run.gaps)} gap(s) of TRUTH frames, longest {longest} steps)", file=sys.stderr)
    if pct > max_missing_pct:
        raise UsageError(f"{log}: {missing} of {expected} steps missing ({pct:.2f} %), more than "
                         f"{max_missing_pct:g} %: refusing to score (--max-missing PCT to change)")


def cmd_analyze(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from bench.experiment import score_record
    from bench.logs import read_log
    from bench.metrics import score
    from bench.report import sanitize
    from dbc.bus import parse_assignments
    from plant import units

    try:
        plant = units.load(args.plant)
        params = plant.params.with_overrides(parse_assignments(args.plant_set, "--plant-set"))
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    run = read_log(args.log)
    if len(run) == 0:
        raise UsageError(f"{args.log}: no control steps in this log (no {dbc.STATUS} frames answering a {dbc.TRUTH} frame)")
    check_losses(run, args.log, args.max_missing)
    s = score(run, args.start)
    print(f"{args.log}: {len(run)} steps ({run.t[-1] - run.t[0] + 1e-3:.3f} s), scored from {s.start_s:.3f} s")
    print(format_score(s))
    if run.bad_frames:
        print("rejected frames: " + ", ".join(f"{k} {v}" for k, v in sorted(run.bad_frames.items())))
    if args.json:
        rec = {"controller": None, "test": None, "seed": None, "noise": None, "noise_level_deg": None}
        rec.update(score_record(run, params, args.start))
        rec.update({"log": str(args.log), "plant": plant.name, "plant_set": list(args.plant_set),
                    "bad_frames": dict(run.bad_frames)})
        try:
            Path(args.json).write_text(json.dumps(sanitize(rec), indent=2) + "\n")
        except OSError as exc:
            raise UsageError(f"cannot write {args.json}: {exc}") from None
    return 0


LOG_FORMATS = ("blf", "asc", "log", "mf4")


def add_log_format(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--log-format", default="blf", choices=LOG_FORMATS,
                        help="format of the recorded bus logs (mf4: ASAM MDF4, needs the [mdf] extra; default blf)")


def cmd_decode(args: argparse.Namespace) -> int:
    from pathlib import Path

    try:
        from asammdf import MDF
    except ImportError:
        raise UsageError("decode needs asammdf: pip install 'etc-emulator[mdf]'") from None
    src = Path(args.log)
    if not src.exists():
        raise UsageError(f"log file not found: {src}")
    if src.suffix.lower() != ".mf4":
        raise UsageError(f"{src}: decode reads an .mf4 bus log (record one with --log FILE.mf4)")
    db_path = Path(args.dbc) if args.dbc else dbc.DBC_PATH
    dbc.load(db_path)                          # a one-line error for a bad DBC
    out = Path(args.output) if args.output else src.with_name(src.stem + "-decoded.mf4")
    try:
        with MDF(str(src)) as mdf:
            decoded = mdf.extract_bus_logging({"CAN": [(str(db_path), 0)]})
            decoded.save(str(out), overwrite=True)
            n = sum(len(g.channels) for g in decoded.groups)
            decoded.close()
    except OSError as exc:
        raise UsageError(f"cannot decode {src}: {exc.strerror or exc}") from None
    except Exception as exc:                   # asammdf raises plain exceptions for a bad file
        raise UsageError(f"cannot decode {src}: {exc}") from None
    print(f"{out}: {n} channels, physical signals of {db_path.name}")
    return 0


def cmd_busload(args: argparse.Namespace) -> int:
    rows, rate = schedule_load(dbc.load(args.dbc))
    if args.daq is not None:
        from bench.xcp import daq_frames

        names = [n.strip() for n in args.daq.split(",") if n.strip()] if args.daq else None
        rows += daq_frames(names, rate, pid_off=not args.daq_pid)
    print(format_schedule(rows, rate))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description="ETC bench: ECU and plant over a CAN bus, scored from the bus log. "
                                "Without a command: the experiment (etc-bench experiment --help).")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    from bench import experiment
    e = sub.add_parser("experiment", help="the paper's experiment over the bus (the default command)")
    experiment.add_arguments(e)
    add_plant_argument(e)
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
    add_plant_argument(r)
    r.add_argument("--plant-set", action="append", default=[], metavar="NAME=VALUE")
    r.add_argument("--ecu-set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    r.add_argument("--fault", action="append", default=[], metavar="NAME[=VALUE][@START[:END]]",
                   help="inject a plant fault (repeatable), e.g. --fault tps2-drift=5@1.0 (see plant --help)")
    r.add_argument("--inject", action="append", default=[], metavar="NAME=VALUE[@START[:END]]",
                   help="inject an ECU software fault (repeatable), e.g. --inject gain-scale=-1@1.0 "
                        "(see ecu --help)")
    r.add_argument("--out", default="results", metavar="DIR")
    add_log_format(r)
    add_bus_arguments(r)
    r.set_defaults(func=cmd_run)

    d = sub.add_parser("decode", help="MDF4 bus log -> MDF4 of physical signals by the DBC (asammdf), "
                                      "for the asammdf GUI")
    d.add_argument("log", help="an .mf4 bus log (ecu/plant --log FILE.mf4)")
    d.add_argument("-o", "--output", default=None, metavar="FILE", help="default: LOG-decoded.mf4")
    d.add_argument("--dbc", default=None, metavar="FILE")
    d.set_defaults(func=cmd_decode)

    a = sub.add_parser("analyze", help="score a recorded log (.blf, .asc, candump .log, .mf4)")
    a.add_argument("log")
    a.add_argument("--start", type=float, default=None, metavar="S",
                   help="score from S seconds (default: from the first move of each reference)")
    a.add_argument("--json", default=None, metavar="FILE", help="write the score as one results.json record")
    a.add_argument("--max-missing", type=float, default=MAX_MISSING_PCT, metavar="PCT",
                   help=f"refuse a log with more than PCT %% of its steps missing (default {MAX_MISSING_PCT:g})")
    a.add_argument("--plant", default=None, metavar="bench|nominal|FILE.toml",
                   help="the plant the time-optimal limits are computed on (default: the bench unit)")
    a.add_argument("--plant-set", action="append", default=[], metavar="NAME=VALUE",
                   help="a throttle-body parameter of that plant (repeatable)")
    a.set_defaults(func=cmd_analyze)

    b = sub.add_parser("busload", help="bus load of the DBC's cyclic schedule (worst-case bit stuffing)")
    b.add_argument("--dbc", default=None, metavar="FILE")
    b.add_argument("--daq", nargs="?", const="", default=None, metavar="NAMES",
                   help="add an XCP DAQ list at the 1 ms event (comma-separated measurements of ecu/etc.a2l; "
                        "without NAMES the README's list), as its DTOs go on the bus: 2-byte timestamp, "
                        "PID_OFF unless --daq-pid")
    b.add_argument("--daq-pid", action="store_true", help="DTOs with a PID (one byte each, ODTs as pyxcp packs them)")
    b.set_defaults(func=cmd_busload)

    from bench import attack, perf, periods, sweep, tune, xcp
    attack.add_parser(sub)
    perf.add_parser(sub)
    xcp.add_parser(sub)
    periods.add_parser(sub)
    tune.add_parser(sub)
    sweep.add_parser(sub)
    return p


COMMANDS = ("experiment", "run", "analyze", "busload", "perf", "tune", "periods", "sweep", "daq", "decode", "cal-latency",
            "attack")


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or (argv[0] not in COMMANDS and argv[0] not in ("-h", "--help")):
        argv = ["experiment", *argv]
    args = parser.parse_args(argv)
    return run_main(PROG, lambda: args.func(args))
