"""The ``NAME[=VALUE][@START[:END]]`` syntax of timed fault injections, shared by the nodes.

``plant --fault`` and ``ecu --inject`` both name a fault, an optional value and an optional
active interval START <= t < END in simulated seconds (default: from 0 to the end of the run).
The two nodes never import each other, so the syntax lives here, beside the bus contract.

>>> parse_timed("tps2-drift=5.0@1.0", {"tps2-drift": 5.0}, "fault")
('tps2-drift', 5.0, 1.0, inf)
>>> parse_timed("gain-scale=3@0.5:0.8", {"gain-scale": None}, "inject")
('gain-scale', 3.0, 0.5, 0.8)
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping


def parse_timed(text: str, defaults: Mapping[str, float | None], what: str,
                example: str = "NAME=1.0@1.0", valueless: tuple[str, ...] = ()) -> tuple[str, float | None, float, float]:
    """``NAME[=VALUE][@START[:END]]`` -> (name, value, start_s, end_s); ValueError with a
    one-line reason. ``defaults`` maps each known name to the value it has without ``=VALUE``
    (None: no value); names in ``valueless`` take no ``=VALUE`` at all."""
    spec, _, when = text.strip().partition("@")
    name, sep, value = spec.partition("=")
    name = name.strip()
    if name not in defaults:
        raise ValueError(f"unknown {what} {name!r} (choose from {', '.join(defaults)})")
    try:
        if sep:
            if name in valueless:
                raise ValueError
            v = float(value)
        else:
            v = defaults[name]
        start, _, end = when.partition(":")
        start_s = float(start) if start.strip() else 0.0
        end_s = float(end) if end.strip() else math.inf
    except ValueError:
        raise ValueError(f"bad {what} {text!r}: expected NAME[=VALUE][@START[:END]], e.g. {example}") from None
    if v is not None and not math.isfinite(v):
        raise ValueError(f"bad {what} {text!r}: the value must be a finite number")
    if not (math.isfinite(start_s) and start_s >= 0.0 and end_s > start_s):
        raise ValueError(f"bad {what} {text!r}: need 0 <= START < END")
    return name, v, start_s, end_s


@dataclass(frozen=True)
class Timed:
    """One timed fault as parsed: ``name``, ``value`` (None: none), active for start_s <= t < end_s."""

    name: str
    value: float | None = None
    start_s: float = 0.0
    end_s: float = math.inf

    def active(self, t: float) -> bool:
        return self.start_s <= t < self.end_s

    def _describe(self, unit: str) -> str:
        """``name[=value unit] from START s[ to END s]``."""
        text = self.name + ("" if self.value is None else f"={self.value:g}{' ' + unit if unit else ''}")
        return text + f" from {self.start_s:g} s" + ("" if math.isinf(self.end_s) else f" to {self.end_s:g} s")
