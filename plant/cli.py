"""``plant``: run the throttle body, its sensors and the pedal on a CAN bus.

    plant --scenario step                                  # lockstep over udp_multicast
    plant -i socketcan -c vcan0 --scenario test1 --mode realtime --log run.blf
    plant --scenario pedal.csv --seed 7 --noise laplace --noise-level 0.8
    plant --scenario step --fault tps2-drift=5.0@1.0 --fault crc=0.1@0.5:0.7
    plant --plant nominal --scenario test1               # the ECU's own model, not the bench unit

Bus arguments are python-can's (see ``can.logger --help``); without any, python-can's config
files and environment are consulted, then udp_multicast (hop_limit=0) is used.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import sys
from typing import TYPE_CHECKING

import dbc
from dbc import secoc
from dbc.bus import add_bus_arguments, bus_config, describe, log_channel, open_bus
from dbc.cli import (Terminate, UsageError, add_node_arguments, check_distinct, check_seconds, file_name, node_main,
                     parse_assignments, settle_heap, warn_bitrate)
from plant import scenarios, units
from plant.faults import FAULTS, parse_fault
from plant.noise import add_noise_arguments, make_noise
from plant.scenarios import MODES

if TYPE_CHECKING:
    from dbc.recorder import Recorder
    from plant.node import PlantNode, PlantSim

PROG = "plant"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description="Throttle body, sensors and pedal on a CAN bus.")
    p.add_argument("--scenario", default="step", metavar="NAME",
                   help=f"{', '.join(scenarios.SCENARIOS)}, or a .csv pedal replay (default step)")
    p.add_argument("--mode", default="lockstep", choices=MODES,
                   help="lockstep: advance when the ECU has answered (deterministic, default); "
                        "realtime: send on the wall clock")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="simulated seconds (default: the scenario's length)")
    add_noise_arguments(p)
    units.add_plant_argument(p)
    p.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                   help="override a throttle-body parameter of that plant (repeatable), e.g. --set Fs=0.3 --set supply_V=13.5; "
                        "refused if the plant's frames cannot carry it (supply_V within ETC_SUPPLY's range, the stops "
                        "within ETC_PLANT_TRUTH's)")
    p.add_argument("--fault", action="append", default=[], metavar="NAME[=VALUE][@START[:END]]",
                   help="inject a fault from simulated time START (s, default 0) until END (default: "
                        "the end), repeatable: " + "; ".join(
                            f"{n}" + (f"[={d:g}]" if d is not None else ("[=V]" if u else "")) + f" ({h}"
                            + (f", {u}" if u else "") + ")" for n, (d, u, h) in FAULTS.items()))
    p.add_argument("--latency-ms", type=float, default=0.25, metavar="MS",
                   help="lockstep: sensor-to-actuator delay of the loop (default 0.25 ms)")
    p.add_argument("--peer-timeout", type=float, default=5.0, metavar="S",
                   help="give up when the ECU has not answered for S seconds (default 5)")
    p.add_argument("--log", default=None, metavar="FILE", type=file_name,
                   help="record the bus: every frame received, own transmissions included, except other senders' frames on "
                        "the plant's own IDs (counted: 'second sender'); .blf, .asc, .log; .mf4 ASAM MDF4 with the [mdf] extra")
    p.add_argument("--dbc", default=None, metavar="FILE", type=file_name,
                   help="bus database (default: the packaged etc.dbc)")
    add_node_arguments(p, "in realtime mode it keeps the 1 ms frame cycle on a loaded host")
    p.add_argument("-v", "--verbose", action="store_true", help="log at INFO")
    add_bus_arguments(p)
    return p


def main(argv: list[str] | None = None) -> int:
    return node_main(PROG, build_parser(), _run, argv)


def _run(args: argparse.Namespace) -> int:
    db = dbc.load(args.dbc)
    try:
        scenario = scenarios.get(args.scenario)
        check_seconds(args.duration, "--duration")
        check_seconds(args.peer_timeout, "--peer-timeout")
        replay = args.scenario if args.scenario.lower().endswith(".csv") else None
        check_distinct((("--log", args.log),), (("--scenario", replay), ("--plant", args.plant), ("--dbc", args.dbc),
                                                ("--key-file", args.key_file)))
        if args.duration is not None:
            scenarios.check_duration(args.duration)
            scenario = dataclasses.replace(scenario, duration_s=args.duration)
        plant = units.load(args.plant).with_overrides(parse_assignments(args.set, "--set"))
        params = plant.params
        codec = dbc.Codec(db)
        units.check_bus(params, codec)            # (else its first ETC_SUPPLY frame, with the run started)
        faults = [parse_fault(text) for text in args.fault]
        make_noise(args.noise, args.noise_level)
        key = secoc.resolve_key(args.key_file)
    except secoc.SecOCKeyError as exc:
        raise UsageError(str(exc)) from None
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    # the node's modules (numba, the kernels) load once the command line is known good: a
    # mistake is its one-line error at once
    from dbc.jit import compile_notice
    from dbc.recorder import Recorder
    from plant.node import PlantNode, PlantSim, compile_kernels

    try:
        sim = PlantSim(scenario, params, seed=args.seed, noise=args.noise, noise_rms_deg=args.noise_level,
                       faults=faults)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    with compile_notice(f"{PROG}: compiling the plant's kernels (first start only; numba caches them)"):
        compile_kernels(params)
    secoc.wait_for_fresh_epoch()
    endpoint = secoc.Endpoint(codec, key.key, "PLANT")
    config = bus_config(args, default_bitrate=dbc.bitrate(db))
    recorder = node = None
    settle_heap()                                  # (in its own process: dbc.cli.settle_heap)
    try:
        with contextlib.ExitStack() as stack:     # the bus shut down first, then the log closed
            recorder = stack.enter_context(Recorder(args.log, log_channel(config), _notice)) if args.log else None
            bus = stack.enter_context(open_bus(config))
            node = PlantNode(bus, codec, sim, args.mode, recorder, latency_s=args.latency_ms / 1e3,
                             peer_timeout_s=args.peer_timeout, secoc=endpoint)
            print(f"{PROG}: {scenario.name} ({scenario.duration_s:g} s, {args.mode}) on {describe(config)}; "
                  f"plant {plant.name}" + (" (with --set)" if args.set else "")
                  + f"; noise {sim.noise.describe()}, seed {args.seed}"
                  + "".join(f"; fault {f.describe()}" for f in sim.faults) + f"; SecOC key {key.source}",
                  file=sys.stderr)
            warn_bitrate(PROG, config, db)
            if key.development:
                print(key.warning(PROG), file=sys.stderr)
            node.run()
    except Terminate as exc:                       # a signal before the scenario's end: said so
        if node is not None and node.ticks < round(scenario.duration_s / sim.dt):
            print(f"{PROG}: stopped by {exc} at {node.ticks * sim.dt:.3f} s of the scenario's "
                  f"{scenario.duration_s:g} s: the run and its log are incomplete", file=sys.stderr)
        raise
    finally:                                       # also after a failure or SIGTERM: what was done
        if node is not None:
            _summary(node, sim, recorder)
    return 0


def _summary(node: PlantNode, sim: PlantSim, recorder: Recorder | None) -> None:
    sim_s = node.ticks * sim.dt
    speed = sim_s / node.wall_s if node.wall_s > 0 else float("nan")
    f = node.faults
    if node.secoc is not None:                     # before the run's line, which stays the last
        print(f"{PROG}: SecOC: {node.secoc.stats.describe()}", file=sys.stderr)
    print(f"{PROG}: {node.ticks} ticks, {sim_s:.3f} s simulated in {node.wall_s:.2f} s wall "
          f"({speed:.2f}x real time); faults: crc {f.checksum}, length {f.length}, sequence {f.sequence}, "
          f"repeated {f.repeated}, stale {f.stale_commands}, late {f.late_commands}, overruns {f.overruns}, "
          f"tx {f.tx_error}, bus {f.bus_error}, auth {f.auth}, bridge opened {f.bridge_opened}, "
          f"retransmissions {f.retransmissions}, second sender {f.second_sender}"
          + (f"; log {recorder.path} ({recorder.count} frames)" if recorder else ""), file=sys.stderr)


def _notice(text: str) -> None:
    print(f"{PROG}: {text}", file=sys.stderr)
