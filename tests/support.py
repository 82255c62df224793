"""What the test modules share without being fixtures (conftest.py wraps them as fixtures): one
codec of the packaged DBC for the whole session, the one way to build an EcuCore, and an XCP
master's commands to an EcuCore without a bus."""

from __future__ import annotations

import hashlib
import hmac
import struct

import dbc
from dbc.codec import Codec
from ecu import calibration
from ecu.control.base import Controller
from ecu.control.registry import make
from ecu.node import EcuCore

#: The packaged DBC's codec (immutable once built; cantools' database is read-only here).
CODEC = Codec(dbc.load())
DT = 1e-3


def make_core(controller: str = "pid", overrides: dict | None = None, dt: float = DT, **kwargs) -> EcuCore:
    """A fresh EcuCore of ``controller`` on the packaged calibration with ``overrides``
    (``section.key`` -> value, as ``ecu --set``); ``kwargs`` go to EcuCore (injections, secoc,
    uds_secret)."""
    cal = calibration.load(overrides=overrides or {})
    return EcuCore(CODEC, cal, make(controller, cal, dt), **kwargs)


# -- an XCP master without a bus ------------------------------------------------------------------
#: The seed & key secret of the cores the XCP tests build (ETC_XCP_SECRET set to it first).
XCP_SECRET = b"unit-test secret"


def u32(v: int) -> bytes:
    return struct.pack("<I", v)


def cmd(core: EcuCore, *parts, wait: bool = True) -> bytes | None:
    """The response to one XCP command (bytes and ints, concatenated); ``wait``: also when it
    waits for a controller's build. None: no response."""
    data = b"".join(p if isinstance(p, bytes) else bytes((p,)) for p in parts)
    out = core.xcp_request(data)
    if not out and wait and core.rebuilding:
        out = core.calibration_responses(wait_s=None)
    assert len(out) <= 1
    return out[0] if out else None


def connect_unlocked(core: EcuCore, secret: bytes = XCP_SECRET) -> None:
    """CONNECT, then GET_SEED and UNLOCK of CAL/PAG and DAQ; the key is HMAC-SHA256(secret,
    resource | seed) truncated to 6 bytes (README, "XCP"), computed here with hmac, not the ECU's code."""
    assert cmd(core, 0xFF, 0x00)[0] == 0xFF
    for resource in (0x01, 0x04):
        r = cmd(core, 0xF8, 0x00, resource)
        seed = r[2:2 + r[1]]
        key = hmac.new(secret, bytes((resource,)) + seed, hashlib.sha256).digest()[:6]
        assert cmd(core, 0xF7, len(key), key)[0] == 0xFF


def address_of(core: EcuCore, name: str) -> int:
    return core.xcp.pages.by_name(name).address


def download(core: EcuCore, address: int, data: bytes) -> bytes:
    """SET_MTA and DOWNLOADs of 6 bytes: the first negative response, or the last one."""
    assert cmd(core, 0xF6, 0, 0, 0, u32(address)) == b"\xff"
    r = None
    while data:
        part, data = data[:6], data[6:]
        r = cmd(core, 0xF0, len(part), part)
        if r[0] != 0xFF:
            return r
    return r


def clear_building_nothing(core: EcuCore, monkeypatch) -> Controller:
    """ClearDiagnosticInformation (all groups) with no controller built in the node's thread
    (ecu.node.core.make raises meanwhile, through pytest's ``monkeypatch``); the controller
    that runs after it."""
    import ecu.node.core as core_module

    def no_build(*args, **kwargs):
        raise AssertionError("the clear built a controller in the node's thread")
    with monkeypatch.context() as patch:
        patch.setattr(core_module, "make", no_build)
        assert core.diag_request(bytes((0x14, 0xFF, 0xFF, 0xFF)), 0.0) == b"\x54"
    return core.controller
