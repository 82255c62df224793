"""The controllers the ECU can run, selected by name (``ecu --controller NAME``).

As python-can's interface registry (``can.interfaces.BACKENDS``) does, the registry names each
controller's module and class, and imports a class only when it is looked up: a command that
only lists or checks names (``--help``, a one-line error for an unknown name) does not load the
filters and their compiled kernels.
"""

from __future__ import annotations

import importlib
import math
from collections.abc import Iterator, Mapping
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from ecu.calibration import Calibration
    from ecu.control.base import Controller

#: name -> (module, class), in the order the tables list them.
BACKENDS: dict[str, tuple[str, str]] = {
    "sbcklf": ("ecu.control.backstepping", "SbcklfController"),
    "sbcklf-ma": ("ecu.control.backstepping", "SbcklfMaController"),
    "kf-stbc": ("ecu.control.backstepping", "KfStbcController"),
    "stbc": ("ecu.control.backstepping", "StbcController"),
    "bc": ("ecu.control.backstepping", "BcController"),
    "fuzzy-pid-ff": ("ecu.control.fuzzy_pid", "FuzzyPidFfController"),
    "pid": ("ecu.control.pid", "PidController"),
}


class _Registry(Mapping):
    """name -> controller class, each imported on first lookup."""

    def __getitem__(self, name: str) -> type[Controller]:
        module, cls = BACKENDS[name]
        return getattr(importlib.import_module(module), cls)

    def __iter__(self) -> Iterator[str]:
        return iter(BACKENDS)

    def __len__(self) -> int:
        return len(BACKENDS)

    def __contains__(self, name: object) -> bool:
        return name in BACKENDS


#: The controllers by name (a read-only mapping; iterating it gives the names).
CONTROLLERS: Mapping[str, type[Controller]] = _Registry()


def controller_class(name: str) -> type[Controller]:
    """The class of the controller ``name`` (ValueError for an unknown name)."""
    try:
        return CONTROLLERS[name]
    except KeyError:
        raise ValueError(f"unknown controller {name!r} (choose from {', '.join(CONTROLLERS)})") from None


def _check_period(dt: float) -> None:
    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"the control period (actuator.control_period_s) must be a positive number of seconds, "
                         f"got {dt!r}")


def make(name: str, cal: Calibration, dt: float) -> Controller:
    """Instantiate the controller ``name`` from the calibration, stepped every ``dt`` seconds
    (``[actuator] control_period_s``). ValueError for an unknown name or a ``dt`` that is not a
    positive number of seconds (0 and -1 were a ZeroDivisionError and an OverflowError)."""
    cls = controller_class(name)
    _check_period(dt)
    return cls(cal, dt)


def check_all(cal: Calibration, dt: float) -> None:
    """Every controller's settings in ``cal`` as building it would check them
    (:meth:`Controller.check`, no gain map or filter built): a calibration is one data set, and a
    setting only another controller reads (``pid.reference_feedforward = "foo"`` on an sbcklf
    ECU) is refused at the start, not when that controller is built or a saved working page is
    loaded. A one-line ValueError naming the controller."""
    _check_period(dt)
    for name in CONTROLLERS:
        try:
            CONTROLLERS[name].check(cal, dt)
        except (ValueError, TypeError, KeyError) as exc:
            raise ValueError(f"calibration for controller {name}: {exc}") from None
