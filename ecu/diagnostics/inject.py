"""Software fault injection in the ECU (``ecu --inject NAME=VALUE[@START[:END]]``), for tests and users.

Each injection acts from START to END (default: from 0 to the end of the run), in the ECU's own
time: its control-step count times the control period (``[actuator] control_period_s``), i.e.
simulated time in lockstep, where a step is one ETC_TPS frame (in realtime mode the same, as
long as no frame is lost). The syntax is the plant's ``--fault`` one (dbc.timed).

========================  =====================================================================
``estimator-drift=D``     the estimator's angle drifts away from the truth at D deg/s: the
                          controller's input carries an offset growing by D deg per second
                          (the controller's estimate, filter or raw, follows it); a
                          re-initialisation of the estimator (ecu.diagnostics.monitoring, P1630) starts
                          the drift again from zero
``gain-scale=K``          the controller's gains times K (the backstepping k1, k2 after the
                          fuzzy map; the PID's kp, ki, kd): K = 1 is the healthy controller
``step-overrun=MS``       each control step runs MS milliseconds longer (busy, inside the
                          controller step: MS of the thread's CPU time, as a runaway loop
                          takes it)
========================  =====================================================================

The injections act on the controller running at START (the primary one); the fallback
controller of ecu.diagnostics.monitoring is another software path and has none of them.
"""

from __future__ import annotations

import math
import time

from dbc.timed import Timed, parse_timed

#: name -> (unit, help)
INJECTIONS = {
    "estimator-drift": ("deg/s", "the estimate drifts away from the truth at this rate"),
    "gain-scale": ("", "the controller's gains times this factor"),
    "step-overrun": ("ms", "each control step takes this much longer"),
}


class Injection(Timed):
    """One injected software fault, active for start_s <= t < end_s (the ECU's step time); its
    value is always given (``NAME=VALUE``)."""

    def describe(self) -> str:
        return self._describe(INJECTIONS[self.name][0])


def parse_inject(text: str) -> Injection:
    """``NAME=VALUE[@START[:END]]`` -> :class:`Injection` (ValueError with a one-line reason).

    >>> parse_inject("gain-scale=3@1.0:1.5")
    Injection(name='gain-scale', value=3.0, start_s=1.0, end_s=1.5)
    """
    name, value, start_s, end_s = parse_timed(text, dict.fromkeys(INJECTIONS), "injection",
                                              example="estimator-drift=20@1.0")
    if value is None:
        raise ValueError(f"bad injection {text!r}: {name} needs a value ({name}={INJECTIONS[name][0] or 'K'})")
    if name == "step-overrun" and not 0.0 < value <= 1000.0:
        raise ValueError(f"bad injection {text!r}: the overrun must be in (0, 1000] ms")
    return Injection(name, value, start_s, end_s)


class Injector:
    """The injections of one ECU run, applied per control step by :class:`ecu.node.EcuCore`."""

    def __init__(self, injections: tuple[Injection, ...] | list[Injection], dt: float):
        self.injections = tuple(injections)
        self.dt = float(dt)
        #: rad added to the controller's input now (estimator-drift)
        self.offset = 0.0
        self.gain_scale = 1.0
        self.overrun_s = 0.0

    def begin_step(self, step: int) -> None:
        """The injections in force for control step ``step`` (its time is step * dt)."""
        t = step * self.dt
        rate, gain, over = 0.0, 1.0, 0.0
        for inj in self.injections:
            if inj.active(t):
                if inj.name == "estimator-drift":
                    rate += math.radians(inj.value)
                elif inj.name == "gain-scale":
                    gain *= inj.value
                else:
                    over += inj.value * 1e-3
        self.gain_scale, self.overrun_s = gain, over
        if rate:
            self.offset += rate * self.dt
        else:
            self.offset = 0.0

    def estimator_reset(self) -> None:
        """The estimator was re-initialised on the measurement: the drift starts again from 0."""
        self.offset = 0.0

    def overrun(self) -> None:
        """Spend the injected overrun as CPU time of this thread (busy: a longer computation,
        not a sleep; on a loaded host the step then takes at least as long in wall time)."""
        if self.overrun_s > 0.0:
            end = time.thread_time_ns() + int(self.overrun_s * 1e9)
            while time.thread_time_ns() < end:
                pass
