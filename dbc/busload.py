"""CAN bus load: exact frame lengths with bit stuffing, and the load of the DBC's cyclic schedule.

Classic CAN data frame, standard 11-bit identifier (ISO 11898-1):

    SOF 1 | ID 11 | RTR 1 | IDE 1 | r0 1 | DLC 4 | data 8n | CRC 15 || CRC delim 1 | ACK 2 | EOF 7 | IFS 3

The first 34 + 8n bits (SOF to the end of the CRC) are bit-stuffed: after five equal bits the
transmitter inserts one of the opposite level, which itself counts towards the next run. The
fixed-form tail is 13 bits (interframe space included, as bus-load figures usually count it).
Extended frames carry SRR, IDE, an 18-bit ID extension and r1: 54 + 8n stuffed bits.

* :func:`frame_bits` is the exact length of one frame (its CRC-15 computed, its stuff bits
  counted);
* :func:`worst_case_bits` is the bound of Davis, Burns, Bril and Lukkien (Real-Time Systems 35,
  2007): ``g + 8n + 13 + floor((g + 8n - 1) / 4)`` with g = 34 (standard) or 54 (extended).

>>> frame_bits(0x000, b"")        # 34 zero bits, a stuff bit after every five: 34 + 6 + 13
53
>>> worst_case_bits(8)
135
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable

CRC15_POLY = 0x4599
_TAIL_BITS = 13  # CRC delimiter, ACK slot and delimiter, EOF, interframe space


def _bits(value: int, width: int) -> list[int]:
    return [(value >> i) & 1 for i in range(width - 1, -1, -1)]


def crc15(bits: Iterable[int]) -> int:
    """CAN CRC-15 (polynomial 0x4599, initial value 0) of a bit sequence, MSB first."""
    crc = 0
    for bit in bits:
        top = ((crc >> 14) & 1) ^ bit
        crc = (crc << 1) & 0x7FFF
        if top:
            crc ^= CRC15_POLY
    return crc


def unstuffed_bits(arbitration_id: int, data: bytes, extended: bool = False) -> list[int]:
    """The bit sequence from SOF to the last CRC bit, before stuffing."""
    if extended:
        head = ([0] + _bits(arbitration_id >> 18, 11) + [1, 1] + _bits(arbitration_id & 0x3FFFF, 18)
                + [0, 0, 0])
    else:
        head = [0] + _bits(arbitration_id, 11) + [0, 0, 0]
    if len(data) > 8:
        raise ValueError("classic CAN carries at most 8 data bytes")
    body = head + _bits(len(data), 4)
    for byte in data:
        body += _bits(byte, 8)
    return body + _bits(crc15(body), 15)


def stuff_count(bits: list[int]) -> int:
    """Number of stuff bits a transmitter inserts into ``bits``."""
    count = 0
    run_bit, run = None, 0
    for bit in bits:
        if bit == run_bit:
            run += 1
        else:
            run_bit, run = bit, 1
        if run == 5:
            count += 1
            run_bit, run = 1 - bit, 1  # the stuff bit starts the next run
    return count


def frame_bits(arbitration_id: int, data: bytes, extended: bool = False) -> int:
    """Exact length in bits of one classic CAN data frame on the wire, interframe space included."""
    bits = unstuffed_bits(arbitration_id, bytes(data), extended)
    return len(bits) + stuff_count(bits) + _TAIL_BITS


def worst_case_bits(dlc: int, extended: bool = False) -> int:
    """Upper bound of a frame's length over all payloads (Davis et al. 2007)."""
    g = 54 if extended else 34
    return g + 8 * dlc + _TAIL_BITS + (g + 8 * dlc - 1) // 4


@dataclass(frozen=True)
class LoadRow:
    name: str
    frame_id: int
    dlc: int
    cycle_ms: float
    bits_nominal: int      # without stuff bits
    bits_worst: int        # with the worst-case stuff bits
    load_pct: float        # worst-case share of the bitrate


def schedule_load(db) -> tuple[list[LoadRow], int]:
    """Bus load of every cyclic message of ``db`` at its ``GenMsgCycleTime`` (worst-case stuffing).

    Returns the rows and the declared bitrate.
    """
    from dbc import bitrate as _bitrate

    rate = _bitrate(db)
    if not rate:
        raise ValueError("the DBC declares no bitrate")
    rows = []
    for m in sorted(db.messages, key=lambda m: m.frame_id):
        if not m.cycle_time:
            continue
        nominal = (54 if m.is_extended_frame else 34) + 8 * m.length + _TAIL_BITS
        worst = worst_case_bits(m.length, m.is_extended_frame)
        load = worst * (1000.0 / m.cycle_time) / rate * 100.0
        rows.append(LoadRow(m.name, m.frame_id, m.length, float(m.cycle_time), nominal, worst, load))
    return rows, rate


def extra_row(name: str, frame_id: int, dlc: int, cycle_ms: float, rate: int) -> LoadRow:
    """A row for frames the DBC does not schedule (e.g. an XCP DAQ list's DTOs)."""
    worst = worst_case_bits(dlc)
    return LoadRow(name, frame_id, dlc, float(cycle_ms), 34 + 8 * dlc + _TAIL_BITS, worst,
                   worst * (1000.0 / cycle_ms) / rate * 100.0)


def format_schedule(rows: list[LoadRow], rate: int) -> str:
    lines = [f"bus load of the DBC schedule at {rate / 1000:g} kbit/s (worst-case bit stuffing)",
             f"{'message':<18} {'ID':>5} {'DLC':>3} {'cycle':>8} {'bits':>5} {'worst':>5} {'load':>7}"]
    for r in rows:
        lines.append(f"{r.name:<18} 0x{r.frame_id:03X} {r.dlc:>3} {r.cycle_ms:>6g}ms "
                     f"{r.bits_nominal:>5} {r.bits_worst:>5} {r.load_pct:>6.2f}%")
    total = sum(r.load_pct for r in rows)
    lines.append(f"{'total':<18} {'':>5} {'':>3} {'':>8} {'':>5} {'':>5} {total:>6.2f}%")
    return "\n".join(lines)
