"""Pedal scenarios: what the driver (or the test engineer) does, as a reference angle over time.

Scenarios are written as reference valve angles in degrees; the plant turns them into a pedal
position with the bench convention of ``dbc.transfer.PEDAL_FULL_DEG`` (the ECU's default pedal
map is its inverse). The paper gives neither test profile's numbers (EQUATIONS.md, "Test
protocol"), so these are our own:

``step``
    20 deg until 0.5 s, then 50 deg (1.5 s).
``test1``
    Trapezium with several amplitudes (paper section 4.3), 30 s: 10 deg for 1 s, then five
    trapezia of heights 20, 40, 60, 30 and 50 deg above 10 deg, each a 0.4 s rise, 3.0 s
    plateau, 0.4 s fall and 2.0 s at 10 deg (ramps of 50 to 150 deg/s).
``test2``
    Sine (paper section 4.4), 21 s: 40 deg for 1 s, then 40 + 20 sin(2 pi f (t - 1)) deg with
    f = 1 Hz (medium frequency) for 10 s and f = 3 Hz (high frequency) for 10 s.
``tune``
    The tuning scenario (neither test 1 nor test 2, so tuned gains are scored on profiles they
    were not fitted to), 13 s: 25 deg for 1 s; ramps 25 -> 45 (0.3 s), 45 -> 30 (0.2 s),
    30 -> 65 (0.35 s), 65 -> 15 (0.5 s), each followed by a hold of about 1.2 s; then a chirp
    40 + 12 sin(phi(t)) deg whose frequency rises linearly from 0.5 to 4 Hz over 5 s.
``close``
    The paper's minimum objective (section 3.3: full open to full closed, settled within 2 %
    within 200 ms), 1.5 s: the pedal held at the top target limit (88 deg, the ECU's default
    ``target_max_deg``) until 0.8 s, then released (0 deg: the ECU's target goes to its bottom
    limit, 2 deg).
``test1-quick``, ``test2-quick``
    Smoke-test versions: test 1 with one trapezium (40 deg, 6.8 s); test 2 with 2 s parts (5 s).
``FILE.csv``
    Pedal replay: a header row, a column ``time_s`` and exactly one of ``pedal`` (0..1),
    ``pedal_pct`` (0..100) or ``target_deg``; linear interpolation between rows, the last value held.

Every scenario also names its parts (``segments``): the time windows the metrics report on
separately (for test 2 the medium- and high-frequency parts).
"""

from __future__ import annotations

import bisect
import csv
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from dbc.transfer import PEDAL_FULL_DEG

#: How the plant plays a scenario: in lockstep with the ECU's commands, or against the wall clock.
MODES = ("lockstep", "realtime")

SCENARIOS = ("step", "test1", "test2", "tune", "close", "test1-quick", "test2-quick")


class ScenarioError(ValueError):
    """An unknown scenario or an unusable CSV file (one-line message)."""


#: The plant's tick (PlantSim's default dt): its ETC_TPS frames' period, one control step of the ECU
TICK_S = 1e-3


def check_duration(duration_s: float) -> None:
    """A ``--duration`` (already a positive number of seconds) of at least one tick: a shorter
    one rounds to none, and the run would be the start-up handshake alone."""
    if round(duration_s / TICK_S) < 1:
        raise ScenarioError(f"--duration {duration_s:g} s is shorter than the plant's {TICK_S * 1e3:g} ms tick")


@dataclass(frozen=True)
class Scenario:
    name: str
    duration_s: float
    reference_deg: Callable[[float], float]
    segments: tuple[tuple[str, float, float], ...] = field(default=())

    def pedal(self, t: float) -> float:
        """Pedal position (0..1) that makes the ECU's default pedal map aim at the reference."""
        p = self.reference_deg(t) / PEDAL_FULL_DEG
        return 0.0 if p < 0.0 else 1.0 if p > 1.0 else p


class PiecewiseLinear:
    """Linear interpolation through (t, value) breakpoints, constant outside them."""

    def __init__(self, times: list[float], values: list[float]):
        if len(times) != len(values) or not times:
            raise ScenarioError("a profile needs as many values as times, and at least one")
        if any(b < a for a, b in zip(times, times[1:])):
            raise ScenarioError("profile times must not decrease")
        self.times, self.values = list(times), list(values)

    def __call__(self, t: float) -> float:
        i = bisect.bisect_right(self.times, t)
        if i == 0:
            return self.values[0]
        if i == len(self.times):
            return self.values[-1]
        t0, t1 = self.times[i - 1], self.times[i]
        v0, v1 = self.values[i - 1], self.values[i]
        return v0 if t1 == t0 else v0 + (v1 - v0) * (t - t0) / (t1 - t0)


def step() -> Scenario:
    return Scenario("step", 1.5, PiecewiseLinear([0.0, 0.5, 0.5], [20.0, 20.0, 50.0]),
                    (("step", 0.5, 1.5),))


def close() -> Scenario:
    return Scenario("close", 1.5, PiecewiseLinear([0.0, 0.8, 0.8], [88.0, 88.0, 0.0]),
                    (("close", 0.8, 1.5),))


def test1(heights: tuple[float, ...] = (20.0, 40.0, 60.0, 30.0, 50.0), name: str = "test1") -> Scenario:
    base, rise, plateau, low = 10.0, 0.4, 3.0, 2.0
    times, values = [0.0, 1.0], [base, base]
    t = 1.0
    for height in heights:
        times += [t + rise, t + rise + plateau, t + 2 * rise + plateau, t + 2 * rise + plateau + low]
        values += [base + height, base + height, base, base]
        t += 2 * rise + plateau + low
    return Scenario(name, t, PiecewiseLinear(times, values), (("trapezium", 1.0, t),))


def test2(part: float = 10.0, name: str = "test2") -> Scenario:
    centre, amp, settle = 40.0, 20.0, 1.0
    f_med, f_high = 1.0, 3.0

    def ref(t: float) -> float:
        if t < settle:
            return centre
        if t < settle + part:
            return centre + amp * math.sin(2 * math.pi * f_med * (t - settle))
        return centre + amp * math.sin(2 * math.pi * f_high * (t - settle - part))

    return Scenario(name, settle + 2 * part, ref,
                    (("medium", settle, settle + part), ("high", settle + part, settle + 2 * part)))


def tune() -> Scenario:
    ramps = PiecewiseLinear([0.0, 1.0, 1.3, 2.5, 2.7, 3.9, 4.25, 5.45, 5.95, 7.15],
                            [25.0, 25.0, 45.0, 45.0, 30.0, 30.0, 65.0, 65.0, 15.0, 15.0])
    chirp_start, chirp_len, f0, f1 = 7.15, 5.0, 0.5, 4.0
    hold_to = chirp_start + 0.85        # 15 -> 40 deg ramp into the chirp's mid level

    def ref(t: float) -> float:
        if t < chirp_start:
            return ramps(t)
        if t < hold_to:
            return 15.0 + 25.0 * (t - chirp_start) / (hold_to - chirp_start)
        tau = t - hold_to
        if tau > chirp_len:
            return 40.0
        phase = 2 * math.pi * (f0 * tau + 0.5 * (f1 - f0) / chirp_len * tau * tau)
        return 40.0 + 12.0 * math.sin(phase)

    return Scenario("tune", hold_to + chirp_len + 0.0, ref,
                    (("ramps", 1.0, chirp_start), ("chirp", hold_to, hold_to + chirp_len)))


def from_csv(path: str | Path) -> Scenario:
    """A pedal replay from a CSV file (see the module docstring for the columns)."""
    path = Path(path)
    try:
        # utf-8-sig: a spreadsheet's "CSV UTF-8" begins with a byte order mark, which would
        # otherwise be part of the first column's name
        with open(path, newline="", encoding="utf-8-sig") as fh:
            reader = csv.DictReader(fh)
            rows = list(reader)
            header = reader.fieldnames or []
    except FileNotFoundError:
        raise ScenarioError(f"scenario file not found: {path}") from None
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise ScenarioError(f"cannot read scenario file {path}: {exc}") from None
    if not rows:
        raise ScenarioError(f"{path}: no data rows (a header with time_s and pedal/pedal_pct/target_deg, then rows)")
    columns = set(rows[0])
    if "time_s" not in columns:
        raise ScenarioError(f"{path}: no time_s column (found: {', '.join(sorted(c for c in columns if c))})")
    given = [(c, to_deg) for c, to_deg in (("target_deg", 1.0), ("pedal", PEDAL_FULL_DEG),
                                           ("pedal_pct", PEDAL_FULL_DEG / 100.0)) if c in columns]
    if not given:
        raise ScenarioError(f"{path}: needs a pedal, pedal_pct or target_deg column")
    if len(given) > 1:                    # (which one drives the pedal would be a silent choice)
        raise ScenarioError(f"{path}: give one of the columns pedal, pedal_pct and target_deg, "
                            f"not {' and '.join(c for c, _ in given)}")
    (col, to_deg), = given
    times, values = [], []
    for line, row in enumerate(rows, start=2):
        if None in row:                   # more fields than the header (a decimal comma?): csv
            raise ScenarioError(          # would drop the extra ones without a word
                f"{path}:{line}: {len(header) + len(row[None])} fields, the header has {len(header)} "
                "(a decimal comma? the separator is ',' and the decimal point '.')")
        try:
            t, v = float(row["time_s"]), float(row[col])
        except (TypeError, ValueError):
            raise ScenarioError(f"{path}:{line}: not a number in time_s or {col}") from None
        if not (math.isfinite(t) and math.isfinite(v)):
            raise ScenarioError(f"{path}:{line}: not a finite number")
        if not 0.0 <= v * to_deg <= PEDAL_FULL_DEG:          # beyond the pedal's travel
            raise ScenarioError(f"{path}:{line}: {col} {v:g} is beyond the pedal's travel "
                                f"({col} 0..{PEDAL_FULL_DEG / to_deg:g})")
        times.append(t)
        values.append(v * to_deg)
    if any(b < a for a, b in zip(times, times[1:])):
        raise ScenarioError(f"{path}: time_s must not decrease")
    if times[0] < 0:
        raise ScenarioError(f"{path}: time_s must start at 0 or later")
    return Scenario(path.stem, max(times[-1], 0.001), PiecewiseLinear(times, values),
                    (("replay", 0.0, max(times[-1], 0.001)),))


def get(name: str) -> Scenario:
    """A named scenario, or a CSV pedal replay when ``name`` ends in .csv."""
    if name.lower().endswith(".csv"):
        return from_csv(name)
    builders = {"step": step, "test1": test1, "test2": test2, "tune": tune, "close": close,
                "test1-quick": lambda: test1((40.0,), "test1-quick"),
                "test2-quick": lambda: test2(2.0, "test2-quick")}
    try:
        return builders[name]()
    except KeyError:
        raise ScenarioError(f"unknown scenario {name!r} (choose from {', '.join(SCENARIOS)}, or a .csv pedal file)") from None
