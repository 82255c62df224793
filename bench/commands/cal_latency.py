"""``etc-bench cal-latency``: control steps from a completed XCP write of a calibration value
(``bc.k1``, pyxcp and bench.xcp) to the first ETC_ECU_STATUS frame that carries it, on a
realtime run of ``bc``."""

from __future__ import annotations

import argparse
import os
import signal
import struct
import subprocess
import sys
import threading
import time

import dbc
from bench import xcp
from bench.runner import ecu_banner_line
from dbc.bus import fresh_udp_group
from dbc.cli import UsageError


def add_subparser(subparsers) -> None:
    p = subparsers.add_parser("cal-latency", help="control steps from an XCP calibration write to ETC_ECU_STATUS")
    p.add_argument("--writes", type=int, default=20)
    p.set_defaults(func=_do_cal_latency)


def _listen(bus, frames: list, stop: list) -> None:
    while not stop:
        msg = bus.recv(0.1)
        if msg is not None:
            frames.append((msg.arbitration_id, bytes(msg.data)))


def _do_cal_latency(args: argparse.Namespace) -> int:
    """Control steps from a completed XCP write of ``bc.k1`` to the first ETC_ECU_STATUS frame
    that carries it, over ``--writes`` writes (alternating values) to a realtime run of ``bc``."""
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
    watch_bus, frames, stop = xcp.master_bus(group, port), [], []
    thread = threading.Thread(target=_listen, args=(watch_bus, frames, stop), daemon=True)
    thread.start()
    latencies = []
    try:
        from pyxcp.master import Master

        app = xcp.master_app(group, port)
        bus = xcp.master_bus(group, port)
        with Master("can", config=app, transport_layer_interface=bus) as x:
            xcp.retry(x.connect)
            xcp.retry(x.cond_unlock)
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
                xcp.retry(once)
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
            xcp.retry(x.disconnect)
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
