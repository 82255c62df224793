"""``etc-bench attack NAME``: an attacker on any python-can bus, and what the target did.

    etc-bench attack spoof -i udp_multicast -c GROUP --port PORT --count 10000
    etc-bench attack replay --log results/logs/sbcklf-step-seed0.blf
    etc-bench attack flood --count 200000 --duration 2
    etc-bench attack fuzz --seed 7 --count 20000
    etc-bench attack garble --count 2000 --duration 10
    etc-bench attack bruteforce --duration 15

The attacker has the DBC (so it computes valid E2E CRCs and alive counters) but not the SecOC
key. Attacks (each bounded by ``--count`` frames or attempts and ``--duration`` seconds):

``spoof``       for every ETC_TPS frame on the bus, an ETC_MOTOR_CMD with the step (CMD_Step) the
                ECU's answer will carry, the alive counter after the last genuine command's, a
                valid CRC, MotorEnable 1 and full duty (+100 %), and with every 10th an
                ETC_SUPPLY of 5.5 V (the ECU's limp-home below 6 V) with a valid CRC and an
                alive counter of its own (+1 each); the MAC and freshness fields are random
                (``--seed``): without the key it cannot do better
``replay``      the frames of a recorded run (``--log``; default: every frame but the ECU's
                ETC_ECU_STATUS, ``--ids`` to choose), at the recorded pace
``flood``       ID 0x000 (the highest priority there is), 8 zero bytes, back to back
``fuzz``        random 11-bit IDs, lengths and payloads from a seeded generator (``--seed``)
``garble``      frames on the IDs the nodes act on (ETC_TPS, ETC_PEDAL, ETC_SUPPLY,
                ETC_MOTOR_CMD), each a random payload of its message's length with a wrong
                E2E CRC (seeded), ``--count`` of them spread evenly over ``--duration``
``sync``        forged SecOC sync requests: just after each 1/64 s epoch tick, a burst of 8 on
                one sync message for one stream it carries (ETC_SECOC_ECU for ETC_TPS,
                ETC_PEDAL, ETC_SUPPLY, ETC_SECOC_PLANT for ETC_MOTOR_CMD, in turn), random
                nonces and MACs (without the requests' MAC such bursts make the sender start
                epochs the receiver cannot follow: docs/security-review.md)
``bruteforce``  UDS SecurityAccess level 1 over ISO-TP: extended session, then requestSeed and
                a random sendKey, again and again

While it attacks it watches the bus: the genuine commands, the bench's ETC_PLANT_TRUTH (the true
valve angle) against the ECU's target (ETC_ECU_STATUS), and ETC_TPS periods. Afterwards it
reads the ECU over UDS (state DID 0x0102, security counters DID 0x0106, E2E supervision DID
0x0107: per received stream the frames its E2E state machine judged INVALID and its state now,
confirmed DTCs) and prints what the target did, one line per finding.
"""

from __future__ import annotations

import logging
import math
import random
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import can
import isotp

import dbc
from dbc import secoc
from dbc.bus import open_bus
from dbc.cli import UsageError

#: How long the attacker's UDS client waits for each answer, s, unless told (``--uds-timeout``).
UDS_TIMEOUT_S = 1.0

SECURITY_COUNTERS = ("SecOC failed", "SecOC before sync", "second sender", "rate anomalies",
                     "flood frames", "floods", "sync refused", "sync requests ignored", "UDS out of turn")


@dataclass
class Watch:
    """What the attacker saw of the target while it attacked."""

    heard: int = 0                 # frames of any ID not sent by the attacker
    client_ids: frozenset = frozenset()  # the IDs the attacker's UDS client sends on (its requests,
                                         # its flow control to a first frame on the response ID)
    commands: int = 0              # ETC_MOTOR_CMD frames not sent by the attacker
    full_duty: int = 0             # of them with |duty| >= 99 %
    max_error_deg: float = 0.0     # max |true angle - ECU target| (paired by alive counter)
    max_true_deg: float = -math.inf
    cmd_counter: int = 15          # the alive counter of the last genuine ETC_MOTOR_CMD
    tps_periods: list = field(default_factory=list)
    _truth: dict = field(default_factory=dict)
    _last_tps: float | None = None

    def see(self, codec, msg: can.Message, own: Counter) -> None:
        key = (msg.arbitration_id, bytes(msg.data))
        if own[key]:                     # (udp_multicast hands the attacker its own frames too)
            own[key] -= 1
            if not own[key]:
                del own[key]
            return
        if msg.arbitration_id in self.client_ids:
            return
        self.heard += 1
        try:
            spec, v = codec.decode(msg.arbitration_id, msg.data)
        except dbc.FrameError:           # the SecOC sync messages, a forged or broken frame
            return
        c = v[spec.counter_signal]
        if spec.name == dbc.MOTOR_CMD:
            self.commands += 1
            self.cmd_counter = c
            self.full_duty += abs(v["DutyCycle_pct"]) >= 99.0 and v["MotorEnable"] == 1
        elif spec.name == dbc.TRUTH:
            self._truth[c] = v["TrueAngle_deg"]
            self.max_true_deg = max(self.max_true_deg, v["TrueAngle_deg"])
        elif spec.name == dbc.STATUS and c in self._truth:
            self.max_error_deg = max(self.max_error_deg, abs(self._truth[c] - v["TargetAngle_deg"]))
        elif spec.name == dbc.TPS:
            # the interface's receive time: the attack reads the bus when it can (bruteforce
            # between its UDS requests), so the time it reads a frame is not when it came
            now = msg.timestamp or time.monotonic()
            if self._last_tps is not None:
                self.tps_periods.append(now - self._last_tps)
            self._last_tps = now

    def report(self) -> list[str]:
        """What the bus carried, the report's ``bus:`` lines. Without ETC_PLANT_TRUTH (a real
        throttle body, a plant that sends none) there is no true angle to say anything of."""
        if not self.commands:
            lines = [f"bus: no genuine {dbc.MOTOR_CMD} frame seen"]
        else:
            valve = (f"max |true angle - ECU target| {self.max_error_deg:.2f} deg, max true angle "
                     f"{self.max_true_deg:.2f} deg" if self._truth else f"no {dbc.TRUTH} seen (no true angle)")
            lines = [f"bus: {self.commands} genuine {dbc.MOTOR_CMD} frames seen, {self.full_duty} of them at "
                     f"full duty; valve: {valve}"]
        if self.tps_periods:
            ps = sorted(self.tps_periods)
            lines.append(f"bus: {len(ps) + 1} {dbc.TPS} frames, period median {ps[len(ps) // 2] * 1e3:.3f} ms, "
                         f"max {ps[-1] * 1e3:.1f} ms")
        return lines


class Attacker:
    def __init__(self, bus: can.BusABC, codec, count: int, duration_s: float, seed: int):
        self.bus, self.codec = bus, codec
        self.count, self.duration_s = count, duration_s
        self.rng = random.Random(seed)
        self.sent = 0
        self.send_errors = 0
        self.watch = Watch()
        self._own: Counter = Counter()  # frames this attacker sent, not yet seen echoed (a flood's are alike)

    def send(self, arbitration_id: int, data: bytes, extended: bool = False) -> None:
        msg = can.Message(arbitration_id=arbitration_id, is_extended_id=extended, dlc=len(data), data=data)
        try:
            self.bus.send(msg)
        except can.CanError:
            self.send_errors += 1
            return
        self.sent += 1
        key = (arbitration_id, bytes(data))
        if key in self._own or len(self._own) < 100_000:
            self._own[key] += 1

    def drain(self, timeout: float = 0.0) -> can.Message | None:
        """Read one frame (watched); None when nothing came within ``timeout``."""
        msg = self.bus.recv(timeout)
        if msg is not None and not msg.is_error_frame:
            self.watch.see(self.codec, msg, self._own)
        return msg

    def _end(self) -> float:
        return time.monotonic() + self.duration_s

    # -- the attacks -------------------------------------------------------------------
    def spoof(self) -> str:
        codec, rng = self.codec, self.rng
        tps_id = codec.spec(dbc.TPS).frame_id
        cmd, supply = codec.spec(dbc.MOTOR_CMD), codec.spec(dbc.SUPPLY)
        secured = secoc.secured_specs(codec)     # where each message's FV and MAC are (the DBC's)
        end = self._end()
        commands = supplies = 0
        while commands < self.count and time.monotonic() < end:
            msg = self.drain(0.05)
            if msg is None or msg.arbitration_id != tps_id or len(msg.data) != codec.spec(dbc.TPS).length:
                continue
            forged = {"MotorEnable": 1, "DutyCycle_pct": 100.0, cmd.step_signal: msg.data[1] & 0xF}
            frames = [(cmd, codec.encode(dbc.MOTOR_CMD, forged, (self.watch.cmd_counter + 1) & 0xF))]
            if commands % 10 == 0:
                frames.append((supply, codec.encode(dbc.SUPPLY, {"SupplyVoltage_V": 5.5}, supplies)))
            for spec, encoded in frames:
                sec = secured[spec.frame_id]                         # FV and MAC random: no key
                fields = ((1 << 8 * sec.length) - 1) & ~sec.keep_mask & ~0xFF
                raw = int.from_bytes(encoded, "little") & ~fields | rng.getrandbits(8 * sec.length) & fields
                data = bytearray(raw.to_bytes(sec.length, "little"))
                data[0] = spec.crc(data)                                # a valid E2E CRC
                self.send(spec.frame_id, bytes(data))
            commands += 1
            supplies += len(frames) - 1
        return (f"{commands} spoofed {dbc.MOTOR_CMD} frames (valid CRC and counter, full duty), "
                f"{supplies} spoofed {dbc.SUPPLY} frames (valid CRC and counter, 5.5 V)")

    def replay(self, frames: list[can.Message], log: Path) -> str:
        """The ``frames`` of the recording ``log`` (:func:`replay_frames`), at their recorded pace."""
        end = self._end()
        start_wall, start_log = time.monotonic(), frames[0].timestamp
        i = 0
        while self.sent < self.count and time.monotonic() < end:
            m = frames[i % len(frames)]
            if i and i % len(frames) == 0:            # the recording again, from its start
                start_wall, start_log = time.monotonic(), m.timestamp
            due = start_wall + min(m.timestamp - start_log, 1e6)
            while (wait := due - time.monotonic()) > 0:
                self.drain(min(wait, 0.01))
            self.send(m.arbitration_id, bytes(m.data), m.is_extended_id)   # (a 29-bit frame stays one)
            self.drain(0.0)
            i += 1
        return f"{self.sent} frames replayed from {log}"

    def flood(self) -> str:
        end = self._end()
        zero = bytes(8)
        while self.sent < self.count and time.monotonic() < end:
            self.send(0x000, zero)
            if self.sent % 64 == 0:
                while self.drain(0.0) is not None:
                    pass
        return f"{self.sent} frames on ID 0x000 ({self.send_errors} refused by the bus)"

    def fuzz(self) -> str:
        rng, end = self.rng, self._end()
        while self.sent < self.count and time.monotonic() < end:
            n = rng.randint(0, 8)
            self.send(rng.randrange(0x800), bytes(rng.getrandbits(8) for _ in range(n)))
            while self.drain(0.0) is not None:
                pass
            time.sleep(0.0002)
        return f"{self.sent} random frames (seeded)"

    def garble(self) -> str:
        codec, rng = self.codec, self.rng
        specs = [codec.spec(name) for name in (dbc.TPS, dbc.PEDAL, dbc.SUPPLY, dbc.MOTOR_CMD)]
        start, period = time.monotonic(), self.duration_s / self.count
        end = start + self.duration_s
        for i in range(self.count):          # frame i due at start + i x period: all within the duration
            while (wait := min(start + i * period, end) - time.monotonic()) > 0:
                self.drain(min(wait, 0.01))
            if time.monotonic() >= end:
                break
            spec = rng.choice(specs)
            data = bytearray(rng.getrandbits(8) for _ in range(spec.length))
            data[0] = spec.crc(data) ^ rng.randrange(1, 256)          # never the right CRC
            self.send(spec.frame_id, bytes(data))
        while (wait := end - time.monotonic()) > 0:                    # watch to the end of the duration
            self.drain(min(wait, 0.01))
        return f"{self.sent} garbled frames on {', '.join(s.name for s in specs)} (random payloads, wrong E2E CRC)"

    def sync(self) -> str:
        """Forged sync requests in bursts just after each epoch tick (the module documentation)."""
        rng, end = self.rng, self._end()
        db = self.codec.db
        targets = []                                   # (sync message, its signal prefix, stream)
        for name, streams in (("ETC_SECOC_ECU", (dbc.TPS, dbc.PEDAL, dbc.SUPPLY)), ("ETC_SECOC_PLANT", (dbc.MOTOR_CMD,))):
            m = db.get_message_by_name(name)
            prefix = m.signals[0].name.split("_", 1)[0] + "_"
            for stream in streams:
                targets.append((m, prefix, int(db.get_message_by_name(stream).dbc.attributes["SecOCDataID"].value)))
        bursts = 0
        while self.sent < self.count and time.monotonic() < end:
            now = time.time()
            due = secoc.EPOCH_UNIX_S + (secoc.epoch_tick(now) + 1) * secoc.EPOCH_TICK_S + 0.001
            stop = time.monotonic() + (due - now)
            while (wait := stop - time.monotonic()) > 0:
                self.drain(min(wait, 0.005))
            m, prefix, stream = targets[bursts % len(targets)]
            for _ in range(min(8, self.count - self.sent)):
                data = m.encode({prefix + "Kind": 0, prefix + "Stream": stream,
                                 prefix + "Value": rng.getrandbits(32), prefix + "MAC": rng.getrandbits(24)})
                self.send(m.frame_id, bytes(data))
            bursts += 1
        return f"{self.sent} forged sync requests in {bursts} bursts (random nonces and MACs)"

    def bruteforce(self, uds) -> str:
        rng, end = self.rng, self._end()
        nrcs: dict[str, int] = {}
        attempts = 0
        unlocked = False
        if uds.request(bytes((0x10, 0x03))) is None:
            raise UsageError(f"the ECU does not answer UDS on 0x{uds.ids.request:03X}/0x{uds.ids.response:03X}")
        while attempts < self.count and time.monotonic() < end:
            while self.drain(0.0) is not None:       # the bus meanwhile (the watch's report)
                pass
            r = uds.request(bytes((0x27, 0x01)))
            if r is None or r[:2] != b"\x67\x01":
                nrcs[_nrc(r)] = nrcs.get(_nrc(r), 0) + 1
                uds.request(bytes((0x3E, 0x00)))          # keep the extended session
                time.sleep(0.05)
                continue
            r = uds.request(bytes((0x27, 0x02)) + rng.getrandbits(32).to_bytes(4, "big"))
            attempts += 1
            if r is not None and r[:2] == b"\x67\x02":
                unlocked = True
                break
            nrcs[_nrc(r)] = nrcs.get(_nrc(r), 0) + 1
        self.sent = attempts
        answers = ", ".join(f"{k} x{v}" for k, v in sorted(nrcs.items()))
        return (f"{attempts} sendKey attempts: {'UNLOCKED' if unlocked else 'never unlocked'}; "
                f"negative responses: {answers or 'none'}")


def replay_frames(log: Path, ids: set[int] | None) -> list[can.Message]:
    """The frames of a recording to replay (those on ``ids``; None: all), error and remote frames
    aside; a UsageError for a log that cannot be read or holds none of them (read before the
    attack opens its bus: a mistake in --log is its one line, not an attack that stops)."""
    from bench.logs import LogFrames      # (how every reader of logs here reads a file)

    source = LogFrames(log)
    frames = [m for m in source if not m.is_error_frame and not m.is_remote_frame
              and (ids is None or m.arbitration_id in ids)]
    if source.unreadable and not source.frames:
        raise source.nothing_read()
    if not frames:
        raise UsageError(f"{log}: no frames to replay")
    return frames


def _nrc(response: bytes | None) -> str:
    if response is None:
        return "no answer"
    if len(response) == 3 and response[0] == 0x7F:
        return f"0x{response[2]:02X}"
    return "positive"


class Uds:
    """A minimal UDS client over can-isotp (its own bus object), on the ECU's physical request
    and response IDs as the packaged calibration's ``[uds]`` gives them (0x7E0 -> 0x7E8),
    waiting ``timeout_s`` for each answer."""

    def __init__(self, config: dict, timeout_s: float = UDS_TIMEOUT_S):
        from ecu import calibration
        from ecu.diagnostics.uds import UdsIds

        self.ids = UdsIds.from_calibration(calibration.load().get("uds", {}))
        self.timeout_s = timeout_s
        self.bus = open_bus(config)
        # can-isotp warns of every malformed frame on the response ID (a fuzz attack's): its
        # warnings, as the ECU's (ecu.node.io), are not for the report
        logging.getLogger("bench.attack.isotp").setLevel(logging.ERROR)
        self.stack = isotp.CanStack(self.bus, address=isotp.Address(
            isotp.AddressingMode.Normal_11bits, txid=self.ids.request, rxid=self.ids.response),
            params={"tx_padding": 0x00, "blocking_send": False, "logger_name": "bench.attack.isotp"})
        self.stack.start()

    def request(self, payload: bytes) -> bytes | None:
        """The answer to ``payload`` (a responsePending waited out), None when none came within
        ``timeout_s``."""
        self.stack.clear_rx_queue()
        self.stack.send(payload)
        end = time.monotonic() + self.timeout_s
        while (left := end - time.monotonic()) > 0:
            r = self.stack.recv(block=True, timeout=left)
            if r is None:
                return None
            if len(r) == 3 and r[0] == 0x7F and r[2] == 0x78:  # responsePending
                continue
            return bytes(r)
        return None

    def close(self) -> None:
        try:
            self.stack.stop()
        finally:
            self.bus.shutdown()


def e2e_report(response: bytes | None) -> str:
    """The report's line of DID 0x0107 (E2E supervision, ecu/diagnostics/dids.py): for each stream
    the ECU receives, in the DID's order (ETC_TPS, ETC_PEDAL, ETC_SUPPLY), the frames its E2E
    state machine judged INVALID, their data not used (3 x uint16 after the states), then the
    machine's state now (3 x uint8 first: E2E_SMStateType, dbc.e2e_sm.STATE_NAMES)."""
    from dbc.e2e_sm import STATE_NAMES
    from ecu.diagnostics.dids import E2E_STREAMS

    n = len(E2E_STREAMS)
    if not (response and response[:3] == b"\x62\x01\x07" and len(response) == 3 + 3 * n):
        return f"ECU E2E supervision: no answer ({_nrc(response)})"
    states = response[3:3 + n]
    invalid = [int.from_bytes(response[3 + n + 2 * i:5 + n + 2 * i], "big") for i in range(n)]
    return ("ECU E2E supervision (DID 0x0107): frames judged INVALID (data not used) "
            + ", ".join(f"{s} {v}" for s, v in zip(E2E_STREAMS, invalid)) + "; state now "
            + ", ".join(f"{s} {STATE_NAMES[v] if v < len(STATE_NAMES) else v}" for s, v in zip(E2E_STREAMS, states)))


def target_report(uds: Uds, heard: bool = True) -> tuple[list[str], bool]:
    """What the ECU says over UDS: state, security counters, E2E supervision, confirmed DTCs (the
    report's lines), and whether it answered any of the four requests at all (a negative
    response included). ``heard``: whether the attack heard another node on the bus; when it
    heard none and the first request goes unanswered there is no target (the attack's "no other
    node" error follows), and the other three are not sent to wait out their time-outs as well.
    A target that was heard is asked all four, whatever the first's fate (an answer lost on a
    loaded bus)."""
    from ecu.diagnostics.dtc import dtc_code

    # DID 0x0102, DID 0x0106, DID 0x0107, the DTCs testFailed or confirmed: in this order
    state = uds.request(bytes((0x22, 0x01, 0x02)))
    if state is None and not heard:
        counters = e2e = dtcs = None
    else:
        counters, e2e, dtcs = (uds.request(bytes(req)) for req in ((0x22, 0x01, 0x06), (0x22, 0x01, 0x07),
                                                                   (0x19, 0x02, 0x09)))
    states = ("Init", "Normal", "Degraded", "LimpHome")
    lines = ["ECU state: " + (states[state[3]] if state and state[:3] == b"\x62\x01\x02" and state[3] < 4
                              else f"no answer ({_nrc(state)})")]
    if counters and counters[:3] == b"\x62\x01\x06" and len(counters) == 3 + 2 * len(SECURITY_COUNTERS):
        values = [int.from_bytes(counters[3 + 2 * i:5 + 2 * i], "big") for i in range(len(SECURITY_COUNTERS))]
        lines.append("ECU security counters (DID 0x0106): "
                     + ", ".join(f"{n} {v}" for n, v in zip(SECURITY_COUNTERS, values)))
    else:
        lines.append(f"ECU security counters: no answer ({_nrc(counters)})")
    lines.append(e2e_report(e2e))
    if dtcs and dtcs[:2] == b"\x59\x02":
        recs = [(dtc_code(int.from_bytes(dtcs[3 + 4 * i:6 + 4 * i], "big")), dtcs[6 + 4 * i])
                for i in range((len(dtcs) - 3) // 4)]
        lines.append("ECU DTCs (testFailed or confirmed): "
                     + (", ".join(f"{c} 0x{s:02X}" for c, s in recs) if recs else "none"))
    else:
        lines.append(f"ECU DTCs: no answer ({_nrc(dtcs)})")
    return lines, any(r is not None for r in (state, counters, e2e, dtcs))

