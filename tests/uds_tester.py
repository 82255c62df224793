"""A UDS tester for the tests: udsoncan's client over can-isotp on any python-can bus.

The DID codecs and the key algorithm are written here from the README's description of the
ECU's identifiers and of SecurityAccess level 1, not imported from the ECU, so the tests check
the ECU against its documentation. The secret is that of an ECU on the bench's development key
(README: K_SA = AES-CMAC(key, "ETC-UDS-SA-L1" || VIN); the key of a seed the first 4 bytes of
AES-CMAC(K_SA, seed), both computed here with the crypto library directly).
"""

from __future__ import annotations

import contextlib
import struct

import can
import isotp
import udsoncan
from cryptography.hazmat.primitives import cmac
from cryptography.hazmat.primitives.ciphers import algorithms
from udsoncan.client import Client
from udsoncan.connections import PythonIsoTpConnection

REQUEST_ID, RESPONSE_ID = 0x7E0, 0x7E8
DEV_KEY = b"ETC-BENCH-DEVKEY"          # README: the documented development key
VIN = "1ETCEMU0000000001"


def aes_cmac(key: bytes, data: bytes) -> bytes:
    """AES-128-CMAC (RFC 4493), the crypto library's."""
    c = cmac.CMAC(algorithms.AES(key))
    c.update(data)
    return c.finalize()


def secret_of(key: bytes = DEV_KEY, vin: str = VIN) -> bytes:
    return aes_cmac(key, b"ETC-UDS-SA-L1" + vin.encode("ascii"))


SECRET = secret_of()


def key_of(seed: int, secret: bytes = SECRET) -> int:
    """README: key = the first 4 bytes of AES-CMAC(K_SA, seed), big-endian."""
    return int.from_bytes(aes_cmac(secret, seed.to_bytes(4, "big"))[:4], "big")


def security_algo(level, seed, params=None):
    return key_of(int.from_bytes(seed, "big")).to_bytes(4, "big")


DIDS = {
    0xF195: udsoncan.AsciiCodec(16),
    0xF190: udsoncan.AsciiCodec(17),
    0xF186: "B",
    0x0100: ">h",
    0x0101: ">h",
    0x0102: "B",
    0x0103: ">4B",
    0x0104: ">7H",
    0x0105: ">H",
    0x0106: ">9H",
    0x0107: ">3B3H",
    0x0110: udsoncan.AsciiCodec(12),
    0x0111: ">2f",
    0x0120: ">2f",
    0x0121: ">3f",
}


def config(**overrides) -> dict:
    cfg = dict(udsoncan.configs.default_client_config)
    # use_server_timing False: udsoncan would otherwise adopt the P2 the server announces in its
    # DiagnosticSessionControl answer (50 ms), a real-time limit a loaded 2-core test host misses
    # (tests/test_uds.py checks the announced value itself)
    cfg.update({"data_identifiers": DIDS, "security_algo": security_algo, "request_timeout": 5,
                "p2_timeout": 2, "use_server_timing": False, "exception_on_negative_response": True})
    cfg.update(overrides)
    return cfg


@contextlib.contextmanager
def uds_client(bus: can.BusABC, **overrides):
    """A connected udsoncan Client on ``bus`` (physical addressing 0x7E0 -> 0x7E8)."""
    stack = isotp.CanStack(bus, address=isotp.Address(isotp.AddressingMode.Normal_11bits,
                                                      txid=REQUEST_ID, rxid=RESPONSE_ID),
                           params={"tx_padding": 0x00, "blocking_send": False})
    conn = PythonIsoTpConnection(stack)
    with Client(conn, config=config(**overrides)) as client:
        yield client


def raw(client: Client, payload: bytes, timeout: float = 5.0) -> bytes:
    """Send a payload as it is and return the response payload (no interpretation)."""
    client.conn.empty_rxqueue()
    client.conn.send(payload)
    return client.conn.wait_frame(timeout=timeout, exception=True)


def nrc(exc_info) -> int:
    return exc_info.value.response.code


def angle(raw_value: int) -> float:
    return raw_value * 0.01


def floats(data: bytes) -> tuple[float, ...]:
    return struct.unpack(f">{len(data) // 4}f", data)
