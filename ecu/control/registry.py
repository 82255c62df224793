"""The controllers the ECU can run, selected by name (``ecu --controller NAME``)."""

from __future__ import annotations

from ecu.calibration import Calibration
from ecu.control.base import Controller
from ecu.control.backstepping import (BcController, KfStbcController, SbcklfController,
                                         SbcklfMaController, StbcController)
from ecu.control.fuzzy_pid import FuzzyPidFfController
from ecu.control.pid import PidController

CONTROLLERS: dict[str, type[Controller]] = {
    c.name: c for c in (SbcklfController, SbcklfMaController, KfStbcController, StbcController,
                          BcController, FuzzyPidFfController, PidController)
}


def make(name: str, cal: Calibration, dt: float) -> Controller:
    """Instantiate the controller ``name`` from the calibration (ValueError for an unknown name)."""
    try:
        cls = CONTROLLERS[name]
    except KeyError:
        raise ValueError(f"unknown controller {name!r} (choose from {', '.join(CONTROLLERS)})") from None
    return cls(cal, dt)
