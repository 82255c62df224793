"""The calibration-tool side of XCP: pyxcp (the open-source master) against a running ECU.

:func:`master_app` is the pyxcp configuration for an ``ecu`` on a udp_multicast group
(hop_limit 0, the ECU's XCP identifiers, seed & key from :mod:`ecu.xcp.security` with the
secret in ``ETC_XCP_SECRET``); :func:`daq_list` builds a pyxcp DAQ list from measurement names
of the A2L; :class:`DaqCapture` keeps every decoded sample.

``etc-bench daq`` is the DAQ goal: it runs the ECU and a realtime plant (test 1 by default),
runs the README's DAQ list at the 1 ms event for the whole run, and prints the samples received
against the control steps, gaps in the DAQ timestamp, and the measured message periods of the
run's log with and without DAQ (``etc-bench periods``).
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from bench.runner import ecu_banner_line
from dbc.bus import UsageError, fresh_udp_group

#: The README's DAQ list (PID_OFF, one CAN frame per ms): 2-byte timestamp + 3 x int16.
README_DAQ = ("target_deg", "estimate_deg", "duty_pct")

_TYPES = {"SWORD": "I16", "UWORD": "U16", "UBYTE": "U8", "SBYTE": "I8", "ULONG": "U32", "FLOAT32_IEEE": "F32"}


def master_app(group: str, port: int, pid_off: bool = False, cal: dict | None = None):
    """A pyxcp application (configuration) for the ECU on this udp_multicast group."""
    from pyxcp.config import create_application_from_config, set_application

    from ecu import calibration
    from ecu.xcp import XcpIds
    from ecu.xcp.security import seed_n_key_function

    ids = XcpIds.from_calibration((cal or calibration.load()).get("xcp", {}))
    argv, sys.argv = sys.argv, sys.argv[:1]       # pyxcp would read this program's options as its own
    try:
        app = _app(create_application_from_config, ids, group, pid_off, seed_n_key_function)
    finally:
        sys.argv = argv
    app.transport.layer = "CAN"
    app.transport.can.udp_multicast.port = port
    app.transport.can.udp_multicast.hop_limit = 0
    # pyxcp's DAQ processor reads PID_OFF from the configuration of the global application
    app.config.Transport.layer = "CAN"
    app.config.Transport.Can.pid_off = pid_off
    set_application(app)
    return app


def _app(create, ids, group, pid_off, seed_n_key_function):
    return create({
        "Transport": {"CAN": {"interface": "udp_multicast", "channel": group, "can_id_master": ids.cmd,
                              "can_id_slave": ids.res, "daq_identifier": [ids.daq] if pid_off else [],
                              "pid_off": pid_off}},
        "General": {"seed_n_key_function": seed_n_key_function, "disable_error_handling": True},
    })


#: Receive buffer of the master's udp_multicast socket: 4 MiB hold about 0.5 s of this bus (the
#: Linux default, 208 KiB, about 25 ms: a loaded host's scheduler stall longer than that loses
#: DAQ frames at the master, not on the bus).
RCVBUF_BYTES = 4 << 20


def master_bus(group: str, port: int):
    """The master's own python-can bus (hop_limit 0) with a large receive buffer, for pyxcp's
    ``transport_layer_interface``."""
    import socket

    import can

    bus = can.Bus(interface="udp_multicast", channel=group, port=port, hop_limit=0)
    sock = socket.fromfd(bus.fileno(), socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RCVBUF_BYTES)
    finally:
        sock.close()                          # a duplicate: the bus keeps its socket
    return bus


def retry(command, *args, attempts: int = 3, **kwargs):
    """Run a pyxcp command, repeating it after a timeout (the standard's remedy for a lost
    frame; udp_multicast drops frames when a process on an overloaded host does not read its
    socket in time). Only for commands that are idempotent, or groups of commands that are as
    a whole (SET_MTA + UPLOAD/DOWNLOAD, the DAQ setup that starts with FREE_DAQ)."""
    from pyxcp.types import XcpTimeoutError

    for attempt in range(attempts):
        try:
            return command(*args, **kwargs)
        except XcpTimeoutError:
            if attempt == attempts - 1:
                raise


def daq_list(names, event: int = 0, name: str = "daq"):
    """A pyxcp DAQ list of these measurements (by name, from ecu.xcp.signals) at ``event``."""
    from pyxcp.daq_stim import DaqList

    from ecu.xcp.signals import MEASUREMENTS

    by_name = {m.name: m for m in MEASUREMENTS}
    unknown = [n for n in names if n not in by_name]
    if unknown:
        raise UsageError(f"unknown measurement(s) {', '.join(unknown)} (choose from {', '.join(by_name)})")
    return DaqList(name=name, event_num=event, stim=False, enable_timestamps=True,
                   measurements=[(n, by_name[n].address, 0, _TYPES[by_name[n].type]) for n in names],
                   priority=0, prescaler=1)


def daq_frames(names, rate: int, pid_off: bool = True):
    """Bus-load rows of a DAQ list at the 1 ms event: its DTOs as the ECU sends them (2-byte
    timestamp in the first; with PID_OFF one frame on the list's own ID, else one PID byte
    per ODT, ODTs filled in order up to 8 bytes)."""
    from dbc.busload import extra_row
    from ecu import calibration
    from ecu.xcp import XcpIds
    from ecu.xcp.daq import MAX_DTO, TIMESTAMP_SIZE
    from ecu.xcp.signals import MEASUREMENTS

    by_name = {m.name: m for m in MEASUREMENTS}
    names = list(names or README_DAQ)
    unknown = [n for n in names if n not in by_name]
    if unknown:
        raise UsageError(f"unknown measurement(s) {', '.join(unknown)} (choose from {', '.join(by_name)})")
    ids = XcpIds.from_calibration(calibration.load().get("xcp", {}))
    sizes = [by_name[n].size for n in names]
    header = 0 if pid_off else 1
    odts, used = [], header + TIMESTAMP_SIZE
    for size in sizes:
        if used + size > MAX_DTO:
            odts.append(used)
            used = header
        used += size
    odts.append(used)
    if pid_off and len(odts) > 1:
        raise UsageError(f"{', '.join(names)}: {sum(sizes)} bytes need {len(odts)} frames; PID_OFF carries one "
                         f"(at most {MAX_DTO - TIMESTAMP_SIZE} bytes): use --daq-pid")
    can_id = ids.daq if pid_off else ids.res
    return [extra_row(f"XCP DAQ ODT{k}", can_id, dlc, 1.0, rate) for k, dlc in enumerate(odts)]


def capture_class():
    from pyxcp.daq_stim import DaqOnlinePolicy

    class DaqCapture(DaqOnlinePolicy):
        """Keeps (slave timestamp ns, {name: raw}) of every sample, in arrival order."""

        def __init__(self, daq_lists):
            super().__init__(daq_lists)
            self.samples: list[tuple[int, dict[str, int | float]]] = []

        def initialize(self):
            pass

        def finalize(self):
            pass

        def on_daq_list(self, daq_list: int, timestamp0: int, timestamp1: int, payload: list):
            names = [h[0] for h in self.daq_lists[daq_list].headers]
            self.samples.append((timestamp1, dict(zip(names, payload))))

    return DaqCapture


def gaps(samples, counter: str | None = None) -> tuple[int, int]:
    """(timestamp steps other than 1 ms, counter steps other than +1) between consecutive samples."""
    ts_gaps = sum(1 for (a, _), (b, _) in zip(samples, samples[1:]) if b - a != 1_000_000)
    if counter is None:
        return ts_gaps, 0
    c_gaps = sum(1 for (_, a), (_, b) in zip(samples, samples[1:]) if (b[counter] - a[counter]) & 0xFFFF != 1)
    return ts_gaps, c_gaps


def _run_once(args, with_daq: bool, out_dir: Path) -> dict:
    group, port = fresh_udp_group()
    bus = ["-i", "udp_multicast", "-c", group, "--port", str(port)]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    env.setdefault("ETC_XCP_SECRET", "etc-bench daq")
    os.environ["ETC_XCP_SECRET"] = env["ETC_XCP_SECRET"]
    prio = ["--rt-priority", str(args.rt_priority)] if args.rt_priority else []
    log = out_dir / f"daq-{'on' if with_daq else 'off'}.{args.log_format}"
    ecu = subprocess.Popen([sys.executable, "-m", "ecu", *bus, "--controller", args.controller, *prio],
                           stderr=subprocess.PIPE, text=True, env=env)
    banner = ecu_banner_line(ecu.stderr)
    if not banner.startswith("ecu: controller"):
        raise UsageError(f"ecu did not start: {banner.strip()}")
    plant = None
    result: dict = {}
    try:
        plant = subprocess.Popen([sys.executable, "-m", "plant", *bus, "--scenario", args.scenario, "--mode",
                                  "realtime", "--duration", str(args.duration), "--log", str(log), *prio],
                                 stderr=subprocess.PIPE, text=True, env=env)
        if with_daq:
            from pyxcp.master import Master

            app = master_app(group, port, pid_off=True)      # before the DAQ processor: it reads it
            capture = capture_class()([daq_list(README_DAQ)])
            bus_x = master_bus(group, port)
            with Master("can", config=app, policy=capture, transport_layer_interface=bus_x) as x:
                retry(x.connect)
                retry(x.cond_unlock)
                retry(capture.setup)
                retry(capture.start)
                plant.wait(timeout=args.duration + 60)
                retry(capture.stop)
                retry(x.disconnect)
            bus_x.shutdown()
            result["samples"] = capture.samples
        _, plant_err = plant.communicate(timeout=args.duration + 60)
        if plant.returncode != 0:
            raise UsageError(f"plant failed: {plant_err.strip().splitlines()[-1] if plant_err.strip() else plant.returncode}")
    finally:
        if plant is not None and plant.poll() is None:
            plant.kill()
        if ecu.poll() is None:
            ecu.send_signal(signal.SIGTERM)
        _, ecu_err = ecu.communicate(timeout=20)
    result["ecu"] = ecu_err.strip().splitlines()[0] if ecu_err.strip() else ""
    result["steps"] = int(result["ecu"].split()[1]) if result["ecu"].startswith("ecu: ") else 0
    result["log"] = log
    return result


def cmd_daq(args: argparse.Namespace) -> int:
    from bench.periods import analyze_periods, format_periods

    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    runs = {}
    for with_daq in (False, True):
        runs[with_daq] = _run_once(args, with_daq, out_dir)
    on = runs[True]
    samples = on["samples"]
    ts_gaps, _ = gaps(samples)
    print(f"DAQ list {', '.join(README_DAQ)} (PID_OFF, 2-byte timestamp) at the 1 ms event, "
          f"{args.duration:g} s of {args.scenario} in realtime:")
    print(f"  control steps {on['steps']}, DAQ samples received {len(samples)}, lost {on['steps'] - len(samples)} "
          f"(the samples before the list started and after it stopped included), timestamp gaps {ts_gaps}")
    for with_daq in (False, True):
        print("\nperiods with DAQ:" if with_daq else "\nperiods without DAQ:")
        print(format_periods(analyze_periods(runs[with_daq]["log"])))
    return 0


def _listen(bus, frames: list, stop: list) -> None:
    while not stop:
        msg = bus.recv(0.1)
        if msg is not None:
            frames.append((msg.arbitration_id, bytes(msg.data)))


def cmd_cal_latency(args: argparse.Namespace) -> int:
    """Control steps from a completed XCP write of ``bc.k1`` to the first ETC_ECU_STATUS frame
    that carries it, over ``--writes`` writes (alternating values) to a realtime run of ``bc``."""
    import struct
    import threading

    import dbc
    from ecu import calibration
    from ecu.xcp.memory import characteristics

    if args.writes < 1:
        raise UsageError("--writes must be >= 1")
    group, port = fresh_udp_group()
    bus_args = ["-i", "udp_multicast", "-c", group, "--port", str(port)]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    env.setdefault("ETC_XCP_SECRET", "etc-bench cal-latency")
    os.environ["ETC_XCP_SECRET"] = env["ETC_XCP_SECRET"]
    db = dbc.load()
    status_id = db.get_message_by_name(dbc.STATUS).frame_id
    k1 = next(c for c in characteristics(calibration.load()) if c.name == "bc.k1").address
    ecu = subprocess.Popen([sys.executable, "-m", "ecu", *bus_args, "--controller", "bc"],
                           stderr=subprocess.PIPE, text=True, env=env)
    if not ecu_banner_line(ecu.stderr).startswith("ecu: controller"):
        raise UsageError("ecu did not start")
    plant = subprocess.Popen([sys.executable, "-m", "plant", *bus_args, "--scenario", "test1", "--mode", "realtime",
                              "--duration", str(10 + args.writes)], stderr=subprocess.DEVNULL, env=env)
    watch_bus, frames, stop = master_bus(group, port), [], []
    thread = threading.Thread(target=_listen, args=(watch_bus, frames, stop), daemon=True)
    thread.start()
    latencies = []
    try:
        from pyxcp.master import Master

        app = master_app(group, port)
        bus = master_bus(group, port)
        with Master("can", config=app, transport_layer_interface=bus) as x:
            retry(x.connect)
            retry(x.cond_unlock)
            deadline = time.monotonic() + 20
            while not any(fid == status_id for fid, _ in frames[-50:]) and time.monotonic() < deadline:
                time.sleep(0.05)
            for n in range(args.writes):
                value = 40.0 + 10.0 * (n % 2)            # 40, 50, 40, ... exact at 0.5 per bit
                mark = len(frames)

                def once():
                    x.setMta(k1)
                    data = struct.pack("<d", value)
                    x.download(data[:6])
                    x.download(data[6:])
                retry(once)
                time.sleep(0.3)
                seen = frames[mark:]
                res = max(i for i, (fid, d) in enumerate(seen) if fid == 0x601 and d[:1] == b"\xff")
                steps = 0
                for fid, d in seen[res:]:
                    if fid == status_id:
                        steps += 1
                        if db.decode_message(status_id, d)["GainK1"] == value:
                            latencies.append(steps)
                            break
                else:
                    latencies.append(None)
            retry(x.disconnect)
        bus.shutdown()
    finally:
        stop.append(True)
        thread.join(2)
        watch_bus.shutdown()
        for proc in (plant, ecu):
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        plant.wait(timeout=20)
        ecu.communicate(timeout=20)
    shown = [k for k in latencies if k is not None]
    print(f"{args.writes} XCP writes of bc.k1 to a realtime bc run: the first ETC_ECU_STATUS carrying the "
          f"new GainK1 came {min(shown) if shown else '-'}..{max(shown) if shown else '-'} control step(s) "
          f"after the completing DOWNLOAD's response; not seen within 0.3 s: {latencies.count(None)}")
    return 0 if shown and len(shown) == len(latencies) else 1


def add_parser(sub) -> None:
    c = sub.add_parser("cal-latency", help="control steps from an XCP calibration write to ETC_ECU_STATUS")
    c.add_argument("--writes", type=int, default=20)
    c.set_defaults(func=cmd_cal_latency)
    p = sub.add_parser("daq", help="DAQ goal: the README's DAQ list over a realtime run, samples lost and periods")
    p.add_argument("--scenario", default="test1")
    p.add_argument("--duration", type=float, default=60.0, metavar="S")
    p.add_argument("--controller", default="sbcklf")
    p.add_argument("--rt-priority", type=int, default=None, metavar="N")
    p.add_argument("--out", default="results/daq", metavar="DIR")
    p.add_argument("--log-format", default="blf", choices=("blf", "asc", "log", "mf4"),
                   help="format of the two runs' bus logs (default blf)")
    p.set_defaults(func=cmd_daq)
