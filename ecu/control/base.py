"""The controller interface: a pure object stepped once per control period (no bus, no clock)."""

from __future__ import annotations

import math
from typing import Any, ClassVar, Mapping, NamedTuple

import numpy as np

from ecu.calibration import Calibration, section
from ecu.control.kernels import CONTROL, CONTROL_STATE, GAIN_MAP, LAW, GainMapData, control_reset
from ecu.estimation import fields, record


def motor_duty(u: float, supply_V: float, limit_pct: float) -> tuple[bool, float]:
    """The command of a step's armature voltage ``u``: duty = 100 u / supply (%) within
    +-``limit_pct``; (False, 0) for a duty that is not a number (never drive on it), else (True,
    duty). Plain arithmetic: EcuCore._control_step, and compiled in ecu.fast.ecu_step."""
    duty = 100.0 * u / supply_V
    if duty != duty:
        return False, 0.0
    return True, max(-limit_pct, min(limit_pct, duty))


class KernelData(NamedTuple):
    """A controller's constants as the kernels (ecu/control/kernels.py) take them, built from the
    calibration by ``Controller.kernel_data``: the node's controller and the compiled sweep
    step (ecu/fast.py) use the same."""

    c: np.ndarray          # CONTROL
    law: np.ndarray        # LAW (the backstepping law; a placeholder for the PIDs)
    gmap: GainMapData      # the fuzzy gain map (a placeholder without one)


class Controller:
    """Base class. ``step`` takes the raw measured angle and the reference and returns volts,
    within the supply limit |u| <= duty_limit * supply_V.

    Subclasses set ``name``, build their kernels' data from the calibration
    (:meth:`kernel_data`) and implement ``step`` with the kernels of ecu/control/kernels.py,
    which hold the maths (the supply limit included); the wrappers keep the public state
    (``estimate``, ``velocity``, ``k1``, ``k2``, ``u``) as plain floats for the node.
    """

    name: ClassVar[str] = ""
    #: The calibration sections the controller is built from (besides model, sensing, actuator).
    sections: ClassVar[tuple[str, ...]] = ()
    #: Keys of its own section that it reads from an attribute of that name every step, so a
    #: calibration write can set them in place (the others rebuild the controller).
    live_parameters: ClassVar[tuple[str, ...]] = ()
    #: The gains times this factor (1: as calibrated); the fault injection ``gain-scale``.
    gain_scale: float = 1.0

    def __init__(self, cal: Calibration, dt: float):
        self.dt = float(dt)
        self.duty_limit = float(section(cal, "actuator")["duty_limit"])
        #: How many of the target's derivatives the law gets: 2 (theta_r' and theta_r''), 1
        #: (theta_r' only, theta_r'' = 0: the paper's Remark 5 on the trapezium) or 0, from the
        #: section's ``reference_feedforward`` = "both" / "first" / "none"; [sensing]
        #: reference_derivatives = false still zeroes both for every controller
        self.reference_derivatives = reference_derivative_count(section(cal, self.name)["reference_feedforward"])
        self.data = self.kernel_data(cal, dt)
        self.c = self.data.c
        self.s = record(CONTROL_STATE)       # the kernels' state
        control_reset(self.c, self.s, 0.0)
        self.estimate = 0.0      # the angle (rad) the law used: filter estimate or raw
        self.velocity = 0.0      # the velocity (rad/s) the law used, where it uses one
        #: the backstepping law's gains: bc's calibrated (live) k1, k2; the fuzzy map's last
        #: output (times ``gain_scale``) for the self-tuning laws; 0 where the law has none
        self.k1 = 0.0
        self.k2 = 0.0
        self.u = 0.0             # last output, volts (after saturation)

    #: The law looks its gains up every step (self-tuning): k1, k2 hold the applied ones.
    tuned: ClassVar[bool] = False

    @property
    def k1_used(self) -> float:
        """The k1 the law applies (what ETC_ECU_STATUS, the live-gain DID and the XCP
        measurement report): k1 times an injected ``gain_scale``."""
        return self.k1 if self.tuned else self.k1 * self.gain_scale

    @property
    def k2_used(self) -> float:
        """The k2 the law applies (see :attr:`k1_used`)."""
        return self.k2 if self.tuned else self.k2 * self.gain_scale

    @classmethod
    def kernel_data(cls, cal: Calibration, dt: float, gain_map: bool = True) -> KernelData:
        """The kernels' constants of this controller from the calibration (no instance needed:
        ecu/fast.py builds the compiled step's data with it). ``gain_map`` False: a fuzzy
        system's settings are checked but its map is not computed (NO_MAP in its place)."""
        return KernelData(control_record(cal, cls.name, dt), NO_LAW, NO_MAP)

    @classmethod
    def check(cls, cal: Calibration, dt: float) -> None:
        """Raise (ValueError, TypeError, KeyError) what building this controller from ``cal``
        raises on its settings, without building it: the same code builds its kernel constants
        and its fuzzy systems' and filters' settings, but no gain map and no filter matrices, so
        it is cheap. The ECU checks every calibration write with it (ecu/node/core.py), also
        to a controller it runs not, so that a saved working page starts with each controller."""
        cls.kernel_data(cal, dt, gain_map=False)

    def reset(self, angle: float) -> None:
        """Start from rest at ``angle`` (rad)."""
        control_reset(self.c, self.s, angle)
        self.estimate = angle
        self.velocity = 0.0
        self.u = 0.0

    def step(self, z: float, r: float, dr: float, ddr: float, supply_V: float) -> float:
        """One control step: measurement z (rad), reference r, r', r'' -> armature voltage (V)."""
        raise NotImplementedError


def control_record(cal: Calibration, name: str, dt: float, **values: float) -> np.ndarray:
    """The :data:`ecu.control.kernels.CONTROL` record of controller ``name``: the supply limit
    ([actuator] duty_limit), the period, the section's ``reference_feedforward``, and
    ``values`` for the controller's own fields."""
    c = record(CONTROL)
    k = fields(c)
    k.duty_limit = float(section(cal, "actuator")["duty_limit"])
    k.dt = float(dt)
    k.reference_derivatives = reference_derivative_count(section(cal, name)["reference_feedforward"])
    for key, value in values.items():
        setattr(k, key, value)
    return c


class LiveConstant:
    """A constant the kernels read from the controller's CONTROL record every step, exposed as
    an attribute so a calibration write (``live_parameters``) sets it in place."""

    def __set_name__(self, owner, name: str) -> None:
        self.name = name

    def __get__(self, obj, owner=None):
        if obj is None:
            return self
        return float(obj.c[self.name][0])

    def __set__(self, obj, value: float) -> None:
        obj.c[self.name][0] = float(value)


#: ``reference_feedforward`` settings and how many of theta_r', theta_r'' each passes
REFERENCE_FEEDFORWARD = {"both": 2, "first": 1, "none": 0}


def reference_derivative_count(value: str) -> int:
    """2, 1 or 0 for a ``reference_feedforward`` of "both", "first" or "none"."""
    try:
        return REFERENCE_FEEDFORWARD[value]
    except KeyError:
        raise ValueError(f"reference_feedforward must be one of {', '.join(REFERENCE_FEEDFORWARD)}, got {value!r}") from None


def lowpass_coefficient(cutoff_hz: float, dt: float) -> float:
    """Pole of a first-order low-pass discretised exactly: y += (1 - a) (x - y), a = exp(-2 pi f dt)."""
    return math.exp(-2.0 * math.pi * cutoff_hz * dt) if cutoff_hz > 0 else 0.0


def params(cal: Calibration, name: str, keys: tuple[str, ...]) -> Mapping[str, Any]:
    sec = section(cal, name)
    missing = [k for k in keys if k not in sec]
    if missing:
        raise ValueError(f"calibration [{name}] lacks {', '.join(missing)}")
    return sec


#: The kernel data of a controller without a law or a map (the same types, never read).
NO_LAW = record(LAW)
NO_MAP = GainMapData(record(GAIN_MAP), np.zeros(4), np.zeros(4))


class PidGains(Controller):
    """The PIDs' kp, ki, kd: live constants of the CONTROL record, each a calibration write's
    target (``live_parameters``)."""

    live_parameters = ("kp", "ki", "kd")
    kp = LiveConstant()
    ki = LiveConstant()
    kd = LiveConstant()
