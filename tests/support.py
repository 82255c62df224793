"""What the test modules share without being fixtures (conftest.py wraps them as fixtures): one
codec of the packaged DBC for the whole session, and the one way to build an EcuCore."""

from __future__ import annotations

import dbc
from dbc.codec import Codec
from ecu import calibration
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
