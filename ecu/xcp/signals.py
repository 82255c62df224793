"""The ECU's measurements for XCP (the one list; the A2L's MEASUREMENT entries come from it).

Compact encodings, so a DAQ list at the 1 ms event fits the bus (README, "XCP"): angles int16
in 0.01 deg, gains uint16 in 0.2 1/s (up to 13107: every gain the calibration limits allow,
ecu.xcp.memory.LIMITS, reads unclipped), duty int16 in 0.01 %, supply uint16 in 0.01 V. Each
``read`` takes the :class:`ecu.node.EcuCore` and returns the physical value of the last
control step; it is called only when the value is uploaded or sampled by a DAQ list.
"""

from __future__ import annotations

import math

from ecu.diagnostics.safety import STATE_NAMES
from ecu.xcp.memory import Measurement, layout_measurements


def _deg(rad: float) -> float:
    return math.degrees(rad) if math.isfinite(rad) else math.nan


def filter_variance_deg2(controller) -> float:
    """Variance of the filter's angle estimate (deg^2): the Kalman filter's P11, the
    Kalman-like filter's H P H^T; 0 for laws without a filter."""
    kf = getattr(controller, "kf", None)
    if kf is not None:
        return math.degrees(1.0) ** 2 * float(kf.P[0, 0])
    klf = getattr(controller, "klf", None)
    if klf is not None:
        return math.degrees(1.0) ** 2 * float(klf.H @ klf.P @ klf.H)
    return 0.0


MEASUREMENTS: list[Measurement] = layout_measurements([
    Measurement("angle_deg", "SWORD", 0.01, 0.0, "deg", "measured valve angle (TPS tracks in use)",
                lambda core: _deg(core.z)),
    Measurement("target_deg", "SWORD", 0.01, 0.0, "deg", "target angle (after the degraded limit)",
                lambda core: _deg(core.target_angle)),
    Measurement("estimate_deg", "SWORD", 0.01, 0.0, "deg", "angle the controller uses (filter estimate or raw)",
                lambda core: _deg(core.estimate)),
    Measurement("k1", "UWORD", 0.2, 0.0, "1/s", "backstepping gain k1 in use (0: law without one)",
                lambda core: core.controller.k1_used),
    Measurement("k2", "UWORD", 0.2, 0.0, "1/s", "backstepping gain k2 in use (0: law without one)",
                lambda core: core.controller.k2_used),
    Measurement("duty_pct", "SWORD", 0.01, 0.0, "%", "commanded H-bridge duty (signed)",
                lambda core: core.duty_pct),
    Measurement("state", "UBYTE", 1.0, 0.0, "", "ECU state: 0 Init, 1 Normal, 2 Degraded, 3 LimpHome",
                lambda core: core.state,
                names=STATE_NAMES),   # the DBC's VAL_ of EcuState
    Measurement("supply_V", "UWORD", 0.01, 0.0, "V", "supply voltage in use",
                lambda core: core.supply_V),
    Measurement("dtc_count", "UBYTE", 1.0, 0.0, "", "confirmed, active DTCs",
                lambda core: core.dtcs.active_count()),
    Measurement("filter_var_deg2", "FLOAT32_IEEE", 1.0, 0.0, "deg^2", "variance of the filter's angle estimate",
                lambda core: filter_variance_deg2(core.controller)),
    Measurement("step_counter", "UWORD", 1.0, 0.0, "", "control steps since start, modulo 65536",
                lambda core: core.steps & 0xFFFF),
])
