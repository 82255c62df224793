"""Probes of docs/security-review.md against an `ecu` and a lockstep `plant` process on a fresh
loopback udp_multicast group (hop_limit 0: nothing leaves the host).

    PYTHONPATH=. python scripts/security-probes.py clear     # 14 FF FF FF on 0x7DF at 10 Hz
    PYTHONPATH=. python scripts/security-probes.py reset     # 11 01 on 0x7DF at 10 Hz
    PYTHONPATH=. python scripts/security-probes.py none      # the same run, no requests
    PYTHONPATH=. python scripts/security-probes.py uds       # UDS / ISO-TP conformance probes

clear, reset, none: the ECU runs pid with ``--inject gain-scale=-1@0.6`` (a controller fault the
level 2 monitor latches as P2119, LimpHome, for the operation cycle); the probe counts the motor
commands with MotorEnable 1 after the first LimpHome in the plant's recording. uds: one line per
request, the ECU's raw answers on 0x7E8. Run it with PYTHONPATH set to another tree to probe that
tree (the nodes are started from it)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import can
import cantools

from dbc.bus import fresh_udp_group

TREE = Path(os.environ.get("PYTHONPATH", ".").split(os.pathsep)[0]).resolve()
DB = cantools.database.load_file(TREE / "dbc" / "etc.dbc")
REQ, RSP, FUNC = 0x7E0, 0x7E8, 0x7DF


def nodes(tmp: Path, ecu_args: list[str], plant_args: list[str], attack) -> object:
    group, port = fresh_udp_group()
    bus_args = ["-i", "udp_multicast", "-c", group, "--port", str(port)]
    env = dict(os.environ, PYTHONPATH=str(TREE))
    ecu_err = tmp / "ecu.err"
    ecu = subprocess.Popen([sys.executable, "-m", "ecu", *bus_args, *ecu_args], cwd=TREE, env=env,
                           stdout=subprocess.DEVNULL, stderr=ecu_err.open("w"))
    deadline = time.monotonic() + 180
    while "controller" not in ecu_err.read_text():
        if time.monotonic() > deadline or ecu.poll() is not None:
            raise SystemExit(ecu_err.read_text())
        time.sleep(0.2)
    bus = can.Bus(interface="udp_multicast", channel=group, port=port, hop_limit=0)
    plant = subprocess.Popen([sys.executable, "-m", "plant", *bus_args, *plant_args, "--log", str(tmp / "plant.blf")],
                             cwd=TREE, env=env, stdout=subprocess.DEVNULL, stderr=(tmp / "plant.err").open("w"))
    try:
        result = attack(bus, plant)
    finally:
        plant.wait(300)
        ecu.send_signal(signal.SIGINT)
        ecu.wait(60)
        bus.shutdown()
    print("\n".join(ecu_err.read_text().splitlines()[-2:]))
    return result


def latched_fault(mode: str) -> None:
    request = {"clear": b"\x04\x14\xff\xff\xff", "reset": b"\x02\x11\x01", "none": None}[mode]

    def attack(bus, plant):
        sent = 0
        time.sleep(2.0)
        while plant.poll() is None and request is not None:
            bus.send(can.Message(arbitration_id=FUNC, is_extended_id=False, data=request))
            sent += 1
            time.sleep(0.1)
        return sent

    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        sent = nodes(tmp, ["--controller", "pid", "--set", "safety.tps_deadline=backstop",
                           "--inject", "gain-scale=-1@0.6"],
                     ["--scenario", "test1", "--mode", "lockstep", "--duration", "8", "--seed", "4"], attack)
        limp, enabled, t0 = None, 0, None
        for m in can.LogReader(str(tmp / "plant.blf")):
            t0 = m.timestamp if t0 is None else t0
            if m.arbitration_id == 0x1A0 and DB.decode_message(0x1A0, m.data, decode_choices=False)["EcuState"] == 3:
                limp = m.timestamp - t0 if limp is None else limp
            if m.arbitration_id == 0x0A0 and limp is not None and DB.decode_message(0x0A0, m.data, decode_choices=False)["MotorEnable"]:
                enabled += 1
        print(f"{mode}: {sent} functional requests; first LimpHome at t = "
              f"{'never' if limp is None else f'{limp:.3f} s of the run'}; motor commands with MotorEnable 1 after it: {enabled}")


PROBES = [
    ("3E 00", REQ, [b"\x02\x3e\x00"], 0.3),
    ("3E 80 (suppressPosRsp)", REQ, [b"\x02\x3e\x80"], 0.3),
    ("28 00 01 CommunicationControl", REQ, [b"\x03\x28\x00\x01"], 0.3),
    ("85 02 ControlDTCSetting", REQ, [b"\x02\x85\x02"], 0.3),
    ("27 01 in the default session", REQ, [b"\x02\x27\x01"], 0.3),
    ("2E F190 in the default session", REQ, [b"\x04\x2e\xf1\x90\x41"], 0.3),
    ("FF, FF_DL 4095", REQ, [b"\x1f\xff\x22\xf1\x90\x00\x00\x00"], 0.1),
    ("SF during that reception", REQ, [b"\x02\x3e\x00"], 0.3),
    ("FF escape, FF_DL 0xFFFFFFFF", REQ, [b"\x10\x00\xff\xff\xff\xff\x22\xf1"], 0.3),
    ("FF escape, FF_DL 4096", REQ, [b"\x10\x00\x00\x00\x10\x00\x22\xf1"], 0.3),
    ("SF_DL 0", REQ, [b"\x00\x3e\x00"], 0.3),
    ("SF_DL 7 in 3 bytes", REQ, [b"\x07\x3e\x00"], 0.3),
    ("CF with no FF", REQ, [b"\x21" + bytes(7)], 0.3),
    ("FC with no transfer", REQ, [b"\x30\x00\x00"], 0.3),
    ("22 F190 (first frame), then 20 FC.WAIT", REQ, [b"\x03\x22\xf1\x90"] + [b"\x31\x00\x00"] * 20, 1.5),
    ("22 F190, FC.WAIT, then SF 3E 00", REQ, [b"\x03\x22\xf1\x90", b"\x31\x00\x00", b"\x02\x3e\x00"], 1.5),
    ("22 F190, FC STmin 0x7F", REQ, [b"\x03\x22\xf1\x90", b"\x30\x00\x7f"], 1.0),
    ("22 F190, FC STmin 0xFA (reserved)", REQ, [b"\x03\x22\xf1\x90", b"\x30\x00\xfa"], 1.0),
    ("3E 00", REQ, [b"\x02\x3e\x00"], 0.3),
]


def uds() -> None:
    def attack(bus, plant):
        out = []
        time.sleep(0.5)
        for name, fid, frames, wait in PROBES:
            for i, f in enumerate(frames):
                bus.send(can.Message(arbitration_id=fid, is_extended_id=False, data=f))
                time.sleep(0.05 if i < len(frames) - 1 else 0)
            answers, end = [], time.monotonic() + wait
            while time.monotonic() < end:
                m = bus.recv(0.02)
                if m is not None and m.arbitration_id == RSP:
                    answers.append(bytes(m.data).hex(" "))
            out.append(f"{name:40s} {answers}")
        return out

    with tempfile.TemporaryDirectory() as d:
        lines = nodes(Path(d), ["--controller", "pid", "--set", "safety.tps_deadline=backstop"],
                      ["--scenario", "test1", "--mode", "lockstep", "--duration", "20", "--seed", "4"], attack)
    print("\n".join(lines))


if __name__ == "__main__":
    what = sys.argv[1] if len(sys.argv) > 1 else ""
    if what in ("clear", "reset", "none"):
        latched_fault(what)
    elif what == "uds":
        uds()
    else:
        raise SystemExit(__doc__)
