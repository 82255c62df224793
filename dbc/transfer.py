"""Nominal sensor characteristics behind the voltage signals of ``etc.dbc``.

These are datasheet facts of the bus contract (the comments of ``ETC_TPS`` and ``ETC_PEDAL``
state them): the plant's sensor models produce voltages with them and the ECU's default
calibration inverts them. A calibration may carry its own end-of-line values instead.

Angles here are in degrees (the edge of the system); the maths inside uses radians.

>>> tps_voltages(0.0), tps_voltages(90.0)
((0.5, 4.5), (4.5, 0.5))
>>> tps_angles_deg(*tps_voltages(33.0))
(33.0, 33.0)
>>> app_voltages(0.5)
(2.5, 1.25)
"""

from __future__ import annotations

#: Valve angle at the closed and wide-open mechanical stops, degrees.
CLOSED_DEG = 0.0
WIDE_OPEN_DEG = 90.0

#: TPS track 1 rises and track 2 falls between these voltages over the mechanical travel.
TPS_LOW_V = 0.5
TPS_HIGH_V = 4.5

#: Pedal track 1: 0.5 V released .. 4.5 V fully pressed; track 2 at half the slope.
APP1_LOW_V, APP1_HIGH_V = 0.5, 4.5
APP2_LOW_V, APP2_HIGH_V = 0.25, 2.25

#: The ADC that digitises all sensor voltages: 12 bit against a 5 V reference (the DBC scale).
ADC_BITS = 12
ADC_REF_V = 5.0
ADC_LSB_V = ADC_REF_V / (1 << ADC_BITS)

_TPS_SPAN_V = TPS_HIGH_V - TPS_LOW_V
_TRAVEL_DEG = WIDE_OPEN_DEG - CLOSED_DEG


def tps_voltages(angle_deg: float) -> tuple[float, float]:
    """Ideal (noise-free, unquantised) TPS1 and TPS2 voltages at a valve angle."""
    frac = (angle_deg - CLOSED_DEG) / _TRAVEL_DEG
    return TPS_LOW_V + _TPS_SPAN_V * frac, TPS_HIGH_V - _TPS_SPAN_V * frac


def tps_angles_deg(v1: float, v2: float) -> tuple[float, float]:
    """The valve angle each TPS track indicates (inverse of :func:`tps_voltages`)."""
    a1 = CLOSED_DEG + (v1 - TPS_LOW_V) / _TPS_SPAN_V * _TRAVEL_DEG
    a2 = CLOSED_DEG + (TPS_HIGH_V - v2) / _TPS_SPAN_V * _TRAVEL_DEG
    return a1, a2


#: Degrees of valve angle per volt of one TPS track.
TPS_DEG_PER_V = _TRAVEL_DEG / _TPS_SPAN_V


def app_voltages(pedal: float) -> tuple[float, float]:
    """Ideal APP1 and APP2 voltages at a pedal position (0 released .. 1 fully pressed)."""
    return (APP1_LOW_V + (APP1_HIGH_V - APP1_LOW_V) * pedal,
            APP2_LOW_V + (APP2_HIGH_V - APP2_LOW_V) * pedal)


def app_positions(v1: float, v2: float) -> tuple[float, float]:
    """The pedal position (0..1) each APP track indicates (inverse of :func:`app_voltages`)."""
    return ((v1 - APP1_LOW_V) / (APP1_HIGH_V - APP1_LOW_V),
            (v2 - APP2_LOW_V) / (APP2_HIGH_V - APP2_LOW_V))


def adc(volts: float) -> float:
    """Quantise a voltage as the 12-bit ADC does (round to the nearest code, clip to the range)."""
    code = round(volts / ADC_LSB_V)
    if code < 0:
        code = 0
    elif code > (1 << ADC_BITS) - 1:
        code = (1 << ADC_BITS) - 1
    return code * ADC_LSB_V


#: Bench convention for the pedal map: the ECU's default calibration maps pedal position p
#: (0..1) linearly to the target angle p * PEDAL_FULL_DEG, and the plant's scenarios, which are
#: written as reference angles, drive the pedal with the inverse. A calibration may use its own
#: map; the scenarios then still say what the pedal does.
PEDAL_FULL_DEG = 90.0
