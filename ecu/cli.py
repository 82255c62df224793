"""``ecu``: run the throttle ECU on a CAN bus.

    ecu --controller pid                          # udp_multicast on this host (no root)
    ecu -i socketcan -c vcan0 --controller pid    # SocketCAN
    ecu -i pcan -c PCAN_USBBUS1 -b 1000000 ...    # a real adapter: same code
    ecu --dtc-file dtc.json                       # DTC memory kept over restarts
    ecu --key-file etc.key                        # the SecOC key of this pairing
    ecu --inject estimator-drift=20@1.0           # a software fault from 1 s of step time on

UDS (ISO 14229-1 over ISO-TP, can-isotp) answers on request ID 0x7E0 with response ID 0x7E8,
and functionally addressed single-frame requests on 0x7DF with the same response ID (standard
11-bit IDs; ``[uds]`` in the calibration), on the same bus as the control traffic.

Bus arguments are python-can's (see ``can.logger --help``); without any, python-can's config
files and environment are consulted, then udp_multicast (hop_limit=0) is used.
"""

from __future__ import annotations

import argparse
import contextlib
import sys
from typing import TYPE_CHECKING

import dbc
from dbc import secoc
from dbc.bus import add_bus_arguments, bus_config, describe, log_channel, open_bus
from dbc.cli import (UsageError, add_node_arguments, check_distinct, check_seconds, check_writable, file_name,
                     node_main, parse_assignments, settle_heap, warn_bitrate, write_file)
from ecu import calibration
from ecu.control.registry import CONTROLLERS, check_all, controller_class, make
from ecu.diagnostics.inject import INJECTIONS, parse_inject

if TYPE_CHECKING:
    from ecu.node import EcuCore

PROG = "ecu"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description="Electronic throttle ECU on a CAN bus: one control "
                                "step and one motor command per ETC_TPS frame.")
    p.add_argument("--controller", default="sbcklf", metavar="NAME",
                   help=f"control law: {', '.join(CONTROLLERS)} (default sbcklf)")
    p.add_argument("--dbc", default=None, metavar="FILE", type=file_name,
                   help="bus database (default: the packaged etc.dbc)")
    p.add_argument("--calibration", default=None, metavar="FILE", type=file_name,
                   help="calibration TOML (default: the packaged ecu/calibration.toml)")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override one calibration value (repeatable), e.g. --set pid.kp=50")
    p.add_argument("--log", default=None, metavar="FILE", type=file_name,
                   help="record every frame on the bus, own transmissions included (.blf, .asc, .log; .mf4 ASAM MDF4 with the [mdf] extra)")
    p.add_argument("--dtc-file", default=None, metavar="FILE", type=file_name,
                   help="keep the DTC memory in this JSON file: read at start, written on changes "
                        "(at most once a second), after a clear or an ECUReset, and on exit")
    p.add_argument("--peer-timeout", type=float, default=None, metavar="S",
                   help="exit with an error when no ETC_TPS frame arrives for S seconds (default: wait forever)")
    add_node_arguments(p, "on a loaded machine this is what keeps the 3 ms TPS-loss reaction; without it "
                          "the ECU takes whatever the scheduler gives")
    p.add_argument("--save-calibration", default=None, metavar="FILE", type=file_name,
                   help="on exit, write the XCP working page (every characteristic as calibrated) as a "
                        "calibration TOML file that --calibration loads")
    p.add_argument("--write-a2l", default=None, metavar="FILE", type=file_name,
                   help="write the A2L of this calibration (XCP: characteristics, measurements, CAN IDs) "
                        "to FILE and exit; the packaged ecu/etc.a2l is this for the packaged calibration")
    p.add_argument("--inject", action="append", default=[], metavar="NAME=VALUE[@START[:END]]",
                   help="inject a software fault (repeatable; START, END in s of the ECU's step count x "
                        "control period, simulated time in lockstep): "
                        + ", ".join(f"{n}={u or 'K'} ({h})" for n, (u, h) in INJECTIONS.items()))
    p.add_argument("-v", "--verbose", action="store_true", help="log at INFO")
    add_bus_arguments(p)
    return p


def main(argv: list[str] | None = None) -> int:
    return node_main(PROG, build_parser(), _run, argv)


def _save_calibration(core: EcuCore, path: str) -> None:
    """The working page written to ``path`` (whole or not at all: dbc.cli.write_file); a
    UsageError if it cannot be, so that the exit says so with its code too, not only a line."""
    text = ("# The XCP working page of an ecu run (ecu --save-calibration); load it with\n"
            "# ecu --calibration FILE.\n" + calibration.dump(core.working_calibration()))
    try:
        write_file(path, text)
    except OSError as exc:
        raise UsageError(f"cannot write {path}: {exc.strerror or exc}; the working page is not saved") from None
    print(f"{PROG}: working page saved to {path}", file=sys.stderr)


def _run(args: argparse.Namespace) -> int:
    try:                                       # a typo: its one-line error before the node's modules load
        controller_class(args.controller)
        injections = [parse_inject(text) for text in args.inject]
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    check_seconds(args.peer_timeout, "--peer-timeout")
    check_distinct((("--log", args.log), ("--dtc-file", args.dtc_file), ("--save-calibration", args.save_calibration),
                    ("--write-a2l", args.write_a2l)),
                   (("--calibration", args.calibration), ("--dbc", args.dbc), ("--key-file", args.key_file)),
                   allowed=(("--save-calibration", "--calibration"),))    # (the working page saved back)
    # the files written later (on exit, on changes): refused now, not then
    check_writable(args.save_calibration, "--save-calibration")
    check_writable(args.dtc_file, "--dtc-file", replaced=True)     # dtc.save renames over it
    db = dbc.load(args.dbc)
    try:
        key = secoc.resolve_key(args.key_file)
    except secoc.SecOCKeyError as exc:
        raise UsageError(str(exc)) from None
    codec = dbc.Codec(db)
    from dbc.recorder import Recorder
    from ecu import estimation
    from ecu.node import EcuCore, EcuNode

    try:
        # (within the A2L's limits: the reference page, before anything is built from it)
        cal = calibration.load(args.calibration, parse_assignments(args.set, "--set"))
        check_all(cal, float(cal["actuator"]["control_period_s"]))
        if args.write_a2l:
            from ecu.diagnostics.dids import software_version
            from ecu.xcp import a2l, ids_in_use

            text = a2l.write(cal, software_version(), dbc.bitrate(db), ids_in_use(cal, db))
            try:
                write_file(args.write_a2l, text)
            except OSError as exc:
                raise UsageError(f"cannot write {args.write_a2l}: {exc.strerror or exc}") from None
            print(f"{PROG}: wrote {args.write_a2l}", file=sys.stderr)
            return 0
        vin = str(cal.get("uds", {}).get("vin", "1ETCEMU0000000001"))
        # the estimator kernels (numba) are compiled, or loaded from the cache, before the
        # filters are built and the bus opens: one line on stderr the first time, none after
        estimation.warm_up(PROG)
        secoc.wait_for_fresh_epoch()
        core = EcuCore(codec, cal, make(args.controller, cal, float(cal["actuator"]["control_period_s"])),
                       injections=injections,
                       secoc=secoc.Endpoint(codec, key.key, "ECU"), uds_secret=secoc.uds_secret(key.key, vin))
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    config = bus_config(args, default_bitrate=dbc.bitrate(db))
    settle_heap()                                  # (in its own process: dbc.cli.settle_heap)
    # closed in reverse order, each whatever the others do: the node (and the working page
    # saved), then the bus, then the log
    node = None
    try:
        with contextlib.ExitStack() as stack:
            recorder = stack.enter_context(Recorder(args.log, log_channel(config), _notice)) if args.log else None
            bus = stack.enter_context(open_bus(config))
            node = EcuNode(bus, core, recorder, args.peer_timeout, args.dtc_file)
            if args.save_calibration:
                stack.callback(_save_calibration, core, args.save_calibration)
            stack.callback(node.close)
            print(f"{PROG}: controller {args.controller} on {describe(config)}; UDS 0x{core.uds_request_id:03X}/"
                  f"0x{core.uds_response_id:03X} (functional 0x{core.uds_functional_id:03X}); XCP 0x{core.xcp_ids.cmd:03X}/0x{core.xcp_ids.res:03X}; "
                  f"SecOC key {key.source}", file=sys.stderr)
            if core.xcp_secret_source == "development":
                print(f"{PROG}: WARNING: XCP seed & key uses the built-in development secret: anyone can calibrate "
                      f"this ECU. Set ETC_XCP_SECRET or --set xcp.secret_file=FILE.", file=sys.stderr)
            warn_bitrate(PROG, config, db)
            if key.development:
                print(key.warning(PROG), file=sys.stderr)
            for inj in injections:
                print(f"{PROG}: injecting {inj.describe()}", file=sys.stderr)
            node.run()
    finally:                                       # also after a failure or SIGTERM: what was done
        if node is not None:
            _summary(core)
    return 0


def _summary(core: EcuCore) -> None:
    from ecu.diagnostics.dtc import CDTC, PDTC, dtc_code
    from ecu.node import STATE_NAMES

    f = core.faults
    print(f"{PROG}: {core.steps} control steps; faults: crc {f.checksum}, length {f.length}, "
          f"unknown id {f.unknown_id}, sequence {f.sequence}, repeated {f.repeated}, "
          f"timeouts {f.timeout}, tx {f.tx_error}, bus {f.bus_error}, isotp {f.isotp}, auth {f.auth}, "
          f"unsynced {f.unsynced}, retransmissions answered {f.reanswered}, software {f.software}, "
          f"E2E INVALID (data not used) tps {f.e2e_invalid_tps} pedal {f.e2e_invalid_pedal} "
          f"supply {f.e2e_invalid_supply}", file=sys.stderr)
    c = core.ids.counters
    print(f"{PROG}: intrusion detection: second sender {c.second_sender}, rate anomalies {c.rate_anomalies}, "
          f"high-priority flood frames {c.flood_frames} ({c.floods} floods), UDS frames out of turn "
          f"{c.diag_out_of_turn}", file=sys.stderr)
    if core.secoc is not None:
        print(f"{PROG}: SecOC: {core.secoc.stats.describe()}", file=sys.stderr)
    stored = [(dtc_code(n), s) for n, s in core.dtcs.by_status_mask(CDTC | PDTC)]
    print(f"{PROG}: state {STATE_NAMES[core.state]}; DTCs: "
          + (", ".join(f"{code} 0x{s:02X}" for code, s in stored) if stored else "none"), file=sys.stderr)


def _notice(text: str) -> None:
    print(f"{PROG}: {text}", file=sys.stderr)
