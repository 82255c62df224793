"""The ECU's XCP address space: characteristics from the calibration, measurements from code.

One source of truth for each:

* **Characteristics** are the numeric keys of the calibration's tunable sections
  (:data:`SECTIONS`: every controller's gains and fuzzy sets, the filters, the safety
  thresholds), in the order of the packaged calibration (ecu/calibration.toml, whatever the
  order of the file the ECU runs: every calibration file has its keys); each gets an address in the calibration
  segment, a type (numbers FLOAT64, lists VAL_BLK of FLOAT64, switches UBYTE 0/1), a unit from
  its name and limits from :data:`LIMITS`. Text-valued settings (friction sign, projection,
  deadline mode) are chosen in the TOML file and are not characteristics.
* **Measurements** are :data:`ecu.xcp.signals.MEASUREMENTS` (one list, with compact encodings).
* **The EPK** (:func:`epk`) identifies that layout: the A2L's MOD_PAR ``EPK``, readable by UPLOAD
  at ``ADDR_EPK`` (:data:`EPK_ADDRESS`), where GET_ID's ASAM-MC2 EPK type sets the MTA, so that
  a tool sees an A2L of another layout at CONNECT (a calibration file's list of another length
  shifts every address after it).

The calibration segment has two pages: page 0, the reference page (read-only, the calibration
the ECU started with), and page 1, the RAM working page. FLOAT64 keeps every value exactly what
the ECU uses (the calibration holds Python floats).

Byte order: Intel (little-endian), as CONNECT reports.
"""

from __future__ import annotations

import fnmatch
import math
import struct
import zlib
from dataclasses import dataclass, replace
from typing import Any, Callable

from ecu.calibration import Calibration, CalibrationError

#: Calibration sections whose numeric keys are characteristics.
SECTIONS = ("pid", "bc", "stbc", "fuzzy-pid-ff", "kf-stbc", "sbcklf", "sbcklf-ma", "klf", "klf-ma", "kf",
            "safety")

#: Base address of the calibration segment (segment 0, both pages at the same addresses).
CAL_BASE = 0x0001_0000
#: Base address of the measurement region (read-only, sampled by DAQ).
MEAS_BASE = 0x0002_0000
#: Base address of the information region (the EPK, GET_ID texts, event channel names).
INFO_BASE = 0x0003_0000
#: The EPK's address (the A2L's ADDR_EPK): the first bytes of the information region.
EPK_ADDRESS = INFO_BASE

REFERENCE_PAGE = 0
WORKING_PAGE = 1

#: (pattern on "section.key", minimum, maximum, unit). The first match wins; every numeric
#: characteristic must match one (a new calibration key without limits stops the ECU at start
#: with its name; switches are 0/1 and need none). Limits are the physically
#: meaningful range, wide enough for tuning (every point of etc-bench tune's search space,
#: bench.tune.SPACES, lies within them), narrow enough that a typo cannot hurt the bench. UDS's
#: gain DIDs (ecu.diagnostics.dids) write within the same limits.
LIMITS: tuple[tuple[str, float, float, str], ...] = (
    ("bc.k1", 1e-3, 300.0, "1/s"),          # UDS DID 0x0120
    ("bc.k2", 1e-3, 500.0, "1/s"),
    ("pid.kp", 0.0, 3000.0, "V/rad"),       # UDS DID 0x0121
    ("pid.ki", 0.0, 1e5, "V/(rad s)"),
    ("pid.kd", 0.0, 10.0, "V s/rad"),
    ("fuzzy-pid-ff.kp", 0.0, 3000.0, "V/rad"),
    ("fuzzy-pid-ff.ki", 0.0, 1e5, "V/(rad s)"),
    ("fuzzy-pid-ff.kd", 0.0, 10.0, "V s/rad"),
    ("fuzzy-pid-ff.friction_sign_gain", 0.0, 1000.0, "1/(rad/s)"),
    ("*.fuzzy_k1_peaks", 0.1, 10000.0, "1/s"),
    ("*.fuzzy_k2_peaks", 0.1, 10000.0, "1/s"),
    ("*.fuzzy_*_pct", 1.0, 1000.0, "%"),
    ("*.fuzzy_e*_range_deg", 0.01, 90.0, "deg"),
    ("*.fuzzy_de*_range_deg_s", 0.1, 10000.0, "deg/s"),
    ("*_filter_hz", 0.0, 500.0, "Hz"),       # 0: no filter; Nyquist of the 1 kHz step is 500 Hz
    ("*.friction_band_rad_s", 0.0, 10.0, "rad/s"),
    ("*.detent_band_deg", 0.0, 10.0, "deg"),
    ("klf*.N", 4.0, 64.0, "cells"),
    ("klf*.cell_width_deg", 0.005, 2.0, "deg"),
    ("*.noise_rms_deg", 0.001, 10.0, "deg"),
    ("*.accel_psd", 1e-6, 1e6, "rad^2/s^3"),
    ("*.disturbance_psd", 0.0, 1e12, "rad^2/s^5"),
    ("safety.tps_timeout_cycles", 1.0, 100.0, "cycles"),
    ("safety.tps_backstop_s", 0.01, 60.0, "s"),
    ("safety.tps_startup_s", 0.1, 600.0, "s"),
    ("safety.tps_invalid_frames", 1.0, 100.0, "frames"),
    ("safety.*_timeout_cycles", 1.0, 100.0, "cycles"),
    ("safety.tps_fault_*_V", 0.0, 5.0, "V"),
    ("safety.app*_fault_*_V", 0.0, 5.0, "V"),
    ("safety.tps_correlation_deg", 0.1, 45.0, "deg"),
    ("safety.app_correlation", 0.001, 1.0, "1"),
    ("safety.observer_*_deg", 0.01, 45.0, "deg"),
    ("safety.tracking_error_deg", 0.5, 90.0, "deg"),
    ("safety.supply_*_V", 0.0, 40.0, "V"),
    ("safety.degraded_max_deg", 0.0, 90.0, "deg"),
    ("safety.pedal_release_max", 0.0, 1.0, "1"),
    ("safety.aging_cycles", 1.0, 255.0, "cycles"),
    ("safety.wir_off_cycles", 1.0, 255.0, "cycles"),
    ("safety.debounce_*", 1.0, 10000.0, "checks"),
    ("safety.e2e_window_size", 1.0, 32.0, "frames"),       # the E2E state machine (dbc/e2e_sm.py)
    ("safety.e2e_min_ok_state_*", 1.0, 32.0, "frames"),  # (PRS: 1 <= MinOkStateValid <= Init <= Invalid)
    ("safety.e2e_*_state_*", 0.0, 32.0, "frames"),
)


def a2l_name(section: str, key: str) -> str:
    """The A2L identifier of a calibration key ("fuzzy-pid-ff", "kp" -> "fuzzy_pid_ff.kp")."""
    return f"{section.replace('-', '_')}.{key}"


@dataclass(frozen=True)
class Characteristic:
    """One calibration value in the calibration segment."""

    name: str            # A2L identifier
    section: str
    key: str
    kind: str            # "float", "bool" or "list"
    count: int           # elements (1, or the list length)
    address: int
    minimum: float
    maximum: float
    unit: str

    @property
    def size(self) -> int:
        return self.count * (1 if self.kind == "bool" else 8)

    @property
    def fmt(self) -> struct.Struct:
        return struct.Struct("<B" if self.kind == "bool" else f"<{self.count}d")

    def encode(self, value: Any) -> bytes:
        if self.kind == "bool":
            return self.fmt.pack(1 if value else 0)
        if self.kind == "list":
            return self.fmt.pack(*(float(v) for v in value))
        return self.fmt.pack(float(value))

    def decode(self, data: bytes) -> Any:
        """The value these bytes hold, as the calibration stores it."""
        values = self.fmt.unpack(data)
        if self.kind == "bool":
            return bool(values[0])
        if self.kind == "list":
            return list(values)
        return values[0]

    def check(self, data: bytes) -> bool:
        """Whether these bytes are a value inside the limits (switches: 0 or 1)."""
        values = self.fmt.unpack(data)
        if self.kind == "bool":
            return values[0] in (0, 1)
        return all(math.isfinite(v) and self.minimum <= v <= self.maximum for v in values)


def limits(section: str, key: str) -> tuple[float, float, str]:
    """(minimum, maximum, unit) of a numeric calibration key, as the A2L publishes them."""
    name = f"{section}.{key}"
    for pattern, lo, hi, unit in LIMITS:
        if fnmatch.fnmatchcase(name, pattern):
            return lo, hi, unit
    raise ValueError(f"no limits for characteristic {name}: add it to LIMITS in ecu/xcp/memory.py")


def _packaged_order() -> dict[str, list[str]]:
    from ecu import calibration
    return {s: list(table) for s, table in calibration.load().items()}


def _characteristic(section: str, key: str, value: Any, address: int) -> Characteristic | None:
    """The characteristic a calibration value makes at ``address``; None for text, which is none."""
    if isinstance(value, bool):
        kind, count = "bool", 1
    elif isinstance(value, (int, float)):
        kind, count = "float", 1
    elif isinstance(value, list) and value and all(isinstance(v, (int, float)) for v in value):
        kind, count = "list", len(value)
    else:
        return None
    lo, hi, unit = (0.0, 1.0, "") if kind == "bool" else limits(section, key)
    return Characteristic(a2l_name(section, key), section, key, kind, count, address, lo, hi, unit)


def characteristics(cal: Calibration) -> list[Characteristic]:
    """The characteristics of a calibration, with their addresses (8-byte aligned), in the
    packaged calibration's key order (then any key it lacks, in ``cal``'s): the same key has the
    same address whatever the order of the file, as long as the lists before it are as long."""
    out: list[Characteristic] = []
    address = CAL_BASE
    order = _packaged_order()
    for section in SECTIONS:
        table = cal.get(section, {})
        keys = [k for k in order.get(section, []) if k in table] + [k for k in table if k not in order.get(section, [])]
        for key in keys:
            c = _characteristic(section, key, table[key], address)
            if c is not None:
                out.append(c)
                address += (c.size + 7) // 8 * 8
    return out


def check_limits(cal: Calibration) -> None:
    """Every characteristic's value (every element of a list) between its CHARACTERISTIC's
    LowerLimit and UpperLimit (:data:`LIMITS`, the numbers the A2L writes), as DOWNLOAD checks
    it (:meth:`Characteristic.check`; no addresses needed, so no layout); else a one-line
    CalibrationError naming the key, its value and the limits. Every calibration
    :func:`ecu.calibration.load` returns has passed it."""
    for section in SECTIONS:
        for key, value in cal.get(section, {}).items():
            c = _characteristic(section, key, value, 0)
            if c is not None and not c.check(c.encode(value)):
                unit = f" {c.unit}" if c.unit else ""
                each = " (each element)" if c.kind == "list" else ""
                raise CalibrationError(f"{section}.{key} = {value!r} is outside its A2L limits "
                                       f"[{c.minimum:g}, {c.maximum:g}]{unit}{each}")


def epk(chars: list[Characteristic], measurements: list["Measurement"]) -> str:
    """The EPK of a memory layout: ``ETC_ECU-`` and the CRC-32 (8 hex digits, XCP_CRC_32 as
    BUILD_CHECKSUM) of one ``NAME@0xADDRESS:TYPE*COUNT;`` per characteristic (TYPE FLOAT64_IEEE,
    or UBYTE for a switch: stored physical), then one ``NAME@0xADDRESS:TYPE*1=FACTOR,OFFSET;`` per
    measurement (its A2L type and linear conversion, and ``[NAME|NAME...]`` before the ``;`` for an
    enumeration's names: an A2L that reads the same bytes with another conversion shows wrong
    values, and must not pass a tool's EPK check), in order. 16 ASCII characters."""
    items = [f"{c.name}@0x{c.address:X}:{'UBYTE' if c.kind == 'bool' else 'FLOAT64_IEEE'}*{c.count};"
             for c in chars]
    items += [f"{m.name}@0x{m.address:X}:{m.type}*1={m.factor!r},{m.offset!r}"
              + (f"[{'|'.join(m.names)}]" if m.names else "") + ";" for m in measurements]
    text = "".join(items)
    return f"ETC_ECU-{zlib.crc32(text.encode('ascii')) & 0xFFFFFFFF:08X}"


@dataclass(frozen=True)
class Measurement:
    """One measured quantity: raw = round((physical - offset) / factor), saturated to the type.

    ``read`` returns the physical value from the ECU (SI at the edges as the A2L says: degrees,
    percent, volts); the A2L COMPU_METHOD is ``physical = factor * raw + offset``.
    """

    name: str
    type: str            # A2L datatype: UBYTE, SBYTE, UWORD, SWORD, ULONG, FLOAT32_IEEE
    factor: float
    offset: float
    unit: str
    description: str
    read: Callable[[Any], float]   # core -> physical value
    address: int = 0
    #: names of the raw values 0, 1, ... (an enumeration: the A2L's TAB_VERB conversion and
    #: COMPU_VTAB instead of the linear one); () for a quantity
    names: tuple[str, ...] = ()

    @property
    def code(self) -> str:
        return _TYPES[self.type][0]

    @property
    def size(self) -> int:
        return struct.calcsize("<" + self.code)

    @property
    def raw_limits(self) -> tuple[float, float]:
        return _TYPES[self.type][1]

    @property
    def limits(self) -> tuple[float, float]:
        lo, hi = self.raw_limits
        a, b = self.factor * lo + self.offset, self.factor * hi + self.offset
        return (min(a, b), max(a, b))

    def raw(self, value: float) -> float | int:
        """The stored raw value of a physical one (saturating; a value that is not a number: 0)."""
        if self.type == "FLOAT32_IEEE":
            return value if math.isfinite(value) else 0.0
        if not math.isfinite(value):
            return 0
        lo, hi = self.raw_limits
        r = round((value - self.offset) / self.factor)
        return int(lo if r < lo else hi if r > hi else r)


_TYPES = {
    "UBYTE": ("B", (0, 255)),
    "SBYTE": ("b", (-128, 127)),
    "UWORD": ("H", (0, 65535)),
    "SWORD": ("h", (-32768, 32767)),
    "ULONG": ("I", (0, 4294967295)),
    "FLOAT32_IEEE": ("f", (-3.4e38, 3.4e38)),
}


def layout_measurements(measurements: list[Measurement]) -> list[Measurement]:
    """The measurements with their addresses in the measurement region (naturally aligned)."""
    out = []
    address = MEAS_BASE
    for m in measurements:
        address = (address + m.size - 1) // m.size * m.size
        out.append(replace(m, address=address))
        address += m.size
    return out


class CalibrationPages:
    """The calibration segment: the read-only reference page and the RAM working page.

    ``reference`` is the image of the calibration the ECU started with; ``working`` a copy that
    DOWNLOAD writes. :meth:`write` stages bytes; a characteristic is *complete* once the write
    that covers its last byte arrives, and only then is it checked and handed on (whole
    characteristics only: atomic per characteristic).
    """

    def __init__(self, chars: list[Characteristic], cal: Calibration):
        self.chars = chars
        self.base = CAL_BASE
        end = max((c.address + c.size for c in chars), default=CAL_BASE)
        self.size = end - CAL_BASE
        image = bytearray(self.size)
        for c in chars:
            image[c.address - CAL_BASE:c.address - CAL_BASE + c.size] = c.encode(cal[c.section][c.key])
        self.reference = bytes(image)
        self.working = bytearray(image)
        self._by_name = {c.name: c for c in chars}

    def contains(self, address: int, length: int) -> bool:
        return self.base <= address and address + length <= self.base + self.size

    def page(self, number: int) -> bytes | bytearray:
        return self.reference if number == REFERENCE_PAGE else self.working

    def read(self, page: int, address: int, length: int) -> bytes:
        off = address - self.base
        return bytes(self.page(page)[off:off + length])

    def value(self, char: Characteristic, page: int = WORKING_PAGE) -> Any:
        return char.decode(self.read(page, char.address, char.size))

    def completed(self, address: int, length: int) -> list[Characteristic]:
        """The characteristics whose last byte lies in [address, address + length)."""
        return [c for c in self.chars if address < c.address + c.size <= address + length]

    def by_name(self, name: str) -> Characteristic:
        return self._by_name[name]

    def set_value(self, char: Characteristic, value: Any) -> None:
        """Put a value on the working page (a UDS write, a page copy)."""
        off = char.address - self.base
        self.working[off:off + char.size] = char.encode(value)
