"""The SecurityAccess (UDS 0x27) and XCP GET_SEED seeds must come from a cryptographically secure
generator when no ``rng_seed`` is calibrated (ISO 14229-1's seed is a challenge; CWE-338).

Before, the ECU drew them from Python's ``random.Random`` (Mersenne Twister MT19937), seeded once
from the OS: 624 consecutive 32-bit outputs give away the generator's whole state, and the UDS
seed is exactly one 32-bit output. A client asks for seeds at will (requestSeed counts no attempt
and starts no delay), so 624 of them predicted every later seed: an attacker could have a genuine
tester compute the key for the ECU's *next* seed offline, then unlock the ECU with it. The oracle
here is MT19937's published untempering (Matsumoto & Nishimura 1998), not the ECU's code."""

from __future__ import annotations

import os
import random

from ecu.diagnostics.uds import UdsConfig, UdsServer

from support import cmd, make_core


def _untemper(y: int) -> int:
    y ^= y >> 18
    y ^= (y << 15) & 0xEFC60000
    x = y
    for _ in range(5):                       # invert y ^= (y << 7) & 0x9D2C5680
        x = y ^ ((x << 7) & 0x9D2C5680)
    y = x & 0xFFFFFFFF
    x = y
    for _ in range(3):                       # invert y ^= y >> 11
        x = y ^ (x >> 11)
    return x & 0xFFFFFFFF


def _predictor(outputs: list[int]) -> random.Random:
    """A generator in the state after the 624 32-bit MT19937 ``outputs``."""
    assert len(outputs) == 624
    predictor = random.Random()
    predictor.setstate((3, tuple(_untemper(o) for o in outputs) + (624,), None))
    return predictor


def _seed(server: UdsServer) -> int:
    response = server.handle(bytes((0x27, 0x01)), 0.0)
    assert response[:2] == b"\x67\x01", response.hex()
    return int.from_bytes(response[2:6], "big")


def test_624_uds_seeds_do_not_predict_the_next():
    server = UdsServer(UdsConfig(rng_seed=0), {}, None)          # 0: the production setting
    assert server.handle(bytes((0x10, 0x03)), 0.0)[:2] == b"\x50\x03"
    observed = [_seed(server) for _ in range(624)]               # no attempt counted, no delay
    predictor = _predictor(observed)
    predicted = [predictor.getrandbits(32) for _ in range(8)]
    actual = [_seed(server) for _ in range(8)]
    assert actual != predicted


def test_the_oracle_does_predict_a_mersenne_twister():
    """The untempering above is right: against a Mersenne Twister it predicts every output."""
    mt = random.Random(int.from_bytes(os.urandom(8), "big"))
    predictor = _predictor([mt.getrandbits(32) for _ in range(624)])
    assert [predictor.getrandbits(32) for _ in range(8)] == [mt.getrandbits(32) for _ in range(8)]


def test_a_calibrated_rng_seed_still_repeats_its_seeds():
    """``[uds] rng_seed`` N (tests, reproducible benches) keeps its deterministic sequence."""
    a, b = (UdsServer(UdsConfig(rng_seed=5), {}, None) for _ in range(2))
    for s in (a, b):
        s.handle(bytes((0x10, 0x03)), 0.0)
    assert [_seed(a) for _ in range(3)] == [_seed(b) for _ in range(3)]


def test_xcp_seeds_come_from_the_os_generator(monkeypatch):
    """With ``[xcp] rng_seed`` 0 (the default) GET_SEED's 6 bytes are the operating system's
    CSPRNG's (os.urandom), drawn for each seed; before, they were a Mersenne Twister's outputs."""
    core = make_core("pid", {"xcp.rng_seed": "0"})
    assert cmd(core, 0xFF, 0x00)[0] == 0xFF                              # CONNECT
    drawn = []

    def urandom(n):
        drawn.append(bytes(range(0xA0 + len(drawn), 0xA0 + len(drawn) + n)))
        return drawn[-1]

    monkeypatch.setattr(os, "urandom", urandom)
    r = cmd(core, 0xF8, 0x00, 0x01)                                      # GET_SEED, CAL/PAG
    assert r[:2] == b"\xff\x06" and r[2:8] == bytes(range(0xA0, 0xA6))
