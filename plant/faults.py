"""The faults the plant can inject (``plant --fault``, ``etc-bench run --fault``): their names,
defaults and units, and the parser of ``NAME[=VALUE][@START[:END]]``. Plain data: the plant's
command line checks a fault before the node's modules (numba among them) load."""

from __future__ import annotations

import functools

from dbc.timed import Timed, parse_timed

__all__ = ["FAULTS", "Fault", "parse_fault"]

#: Fault name -> (default value, unit, help).
FAULTS = {
    "tps2-drift": (5.0, "deg", "TPS track 2 offset"),
    "tps2-intermittent": (20.0, "deg", "TPS track 2 offset in 9 of every 10 frames (an intermittent contact)"),
    "tps1-stuck": (None, "V", "TPS track 1 frozen (default: at its reading at START)"),
    "tps2-stuck": (None, "V", "TPS track 2 frozen (default: at its reading at START)"),
    "app1-stuck": (None, "V", "pedal track APP1 frozen (default: at its reading at START)"),
    "app2-stuck": (None, "V", "pedal track APP2 frozen (default: at its reading at START)"),
    "pedal-stuck": (None, "", "both pedal tracks frozen at their readings at START (a frozen pedal or gateway)"),
    "pedal-drop": (None, "", "no ETC_PEDAL frames"),
    "crc": (1.0, "", "fraction of ETC_TPS frames with a wrong CRC"),
    "supply-sag": (9.0, "V", "supply voltage"),
}


class Fault(Timed):
    """One injected fault, active for start_s <= t < end_s (simulated time)."""

    def describe(self) -> str:
        return self._describe(FAULTS[self.name][1])


@functools.cache
def _supply_range() -> tuple[float, float]:
    """ETC_SUPPLY's voltage range as the packaged DBC declares it, V."""
    import dbc

    signal = dbc.load().get_message_by_name(dbc.SUPPLY).get_signal_by_name("SupplyVoltage_V")
    return float(signal.minimum), float(signal.maximum)


def parse_fault(text: str) -> Fault:
    """``NAME[=VALUE][@START[:END]]`` -> :class:`Fault` (ValueError with a one-line reason;
    the syntax is dbc.timed's, shared with ``ecu --inject``).

    >>> parse_fault("tps2-drift=5.0@1.0")
    Fault(name='tps2-drift', value=5.0, start_s=1.0, end_s=inf)
    >>> parse_fault("pedal-drop@0.5:0.8").end_s
    0.8
    """
    name, v, start_s, end_s = parse_timed(text, {n: d for n, (d, _, _) in FAULTS.items()}, "fault",
                                          example="tps2-drift=5.0@1.0", valueless=("pedal-drop", "pedal-stuck"))
    if name == "crc" and not 0.0 < v <= 1.0:
        raise ValueError(f"bad fault {text!r}: the crc fraction must be in (0, 1]")
    if name == "supply-sag":
        low, high = _supply_range()
        if not low <= v <= high:
            raise ValueError(f"bad fault {text!r}: the supply must be within {low:g}..{high:g} V "
                             "(the ETC_SUPPLY range)")
    if name.endswith("-stuck") and v is not None and not 0.0 <= v <= 5.0:
        raise ValueError(f"bad fault {text!r}: a stuck track reads 0..5 V")
    return Fault(name, v, start_s, end_s)
