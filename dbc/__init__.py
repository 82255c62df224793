"""The bus contract: ``etc.dbc``, a strict loader, the message names and the frame codec.

Everything that passes between the ECU and the plant is a frame of this database.
``ecu`` and ``plant`` both depend on this package and never on each other.

>>> db = load()
>>> db.get_message_by_name(TPS).frame_id
176
>>> bitrate(db)
1000000
"""

from __future__ import annotations

import collections
import functools
import logging
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import cantools.database

#: The DBC shipped with the package.
DBC_PATH = Path(str(resources.files(__package__).joinpath("etc.dbc")))

# Message names (the roles the nodes and the bench look up).
MOTOR_CMD = "ETC_MOTOR_CMD"
TPS = "ETC_TPS"
PEDAL = "ETC_PEDAL"
SUPPLY = "ETC_SUPPLY"
STATUS = "ETC_ECU_STATUS"
TRUTH = "ETC_PLANT_TRUTH"

REQUIRED_MESSAGES = (MOTOR_CMD, TPS, PEDAL, SUPPLY, STATUS, TRUTH)


class DbcError(Exception):
    """A DBC file that is missing, malformed, or lacks what the nodes need (one-line message)."""


def load(path: str | Path | None = None) -> cantools.database.can.Database:
    """Load a DBC with cantools in strict mode and check it holds the ETC messages with the
    shipped file's signals (IDs and layouts may differ), laid out as the codec needs them, and
    SecOC as the nodes run it (dbc.secoc): every message the shipped file secures secured, with
    a MAC the nodes can use, and the two sync messages laid out as in the shipped file (their
    fields are read by position and width).

    Raises :class:`DbcError` with a one-line reason for a missing or malformed file.
    """
    import cantools.database    # here, not at import: dbc.mdf must be importable before python-can

    from dbc.secoc import SYNC_MESSAGES, secured_specs

    path = Path(path) if path is not None else DBC_PATH
    cantools_log = logging.getLogger("cantools.database.can.database")
    cantools_log.addFilter(_not_overwriting)     # (the checks below say it in their one line)
    try:
        db = cantools.database.load_file(str(path), database_format="dbc", strict=True)
    except FileNotFoundError:
        raise DbcError(f"DBC file not found: {path}") from None
    except OSError as exc:
        raise DbcError(f"cannot read DBC file {path}: {exc.strerror or exc}") from None
    except Exception as exc:  # cantools raises several parser error types
        from dbc.cli import reason

        raise DbcError(f"malformed DBC file {path}: {reason(exc)}") from None
    finally:
        cantools_log.removeFilter(_not_overwriting)
    counts = collections.Counter(m.name for m in db.messages)
    names = set(counts)
    twice = sorted(n for n, c in counts.items() if c > 1)
    if twice:                            # (cantools keeps the last of two of one name, with a warning)
        raise DbcError(f"DBC file {path}: two messages named {', '.join(twice)}")
    seen: dict[tuple[int, bool], str] = {}
    for m in db.messages:                # (cantools keeps the last of two on one ID, with a warning)
        other = seen.setdefault((m.frame_id, bool(m.is_extended_frame)), m.name)
        if other != m.name:
            raise DbcError(f"DBC file {path}: {other} and {m.name} have the same ID 0x{m.frame_id:03X}")
    needed = (*REQUIRED_MESSAGES, *SYNC_MESSAGES.values())
    missing = [n for n in needed if n not in names]
    if missing:
        raise DbcError(f"DBC file {path} lacks message(s): {', '.join(missing)}")
    if path != DBC_PATH:                 # the signals the nodes read and write: the shipped file's
        shipped = _shipped()
        lacking = []
        for n in needed:
            have = {sig.name for sig in db.get_message_by_name(n).signals}
            lacking += [f"{n}.{sig.name}" for sig in shipped.get_message_by_name(n).signals if sig.name not in have]
        if lacking:
            raise DbcError(f"DBC file {path} lacks signal(s): {', '.join(lacking)}")
        for n in SYNC_MESSAGES.values():
            if _sync_layout(db, n) != _sync_layout(shipped, n):
                raise DbcError(f"DBC file {path}: {n} is not laid out as in etc.dbc (its SecOCDataID and "
                               "signals, in order, start bit and width: dbc/secoc.py reads them so)")
    if bitrate(db) is None:
        raise DbcError(f"DBC file {path} declares no bitrate (BA_ \"Baudrate\")")
    from dbc.codec import Codec

    try:
        codec = Codec(db)                # the E2E layout and the signals' ranges (dbc.codec)
        secured = {s.name for s in secured_specs(codec).values()}     # a MAC the nodes can use
    except ValueError as exc:
        raise DbcError(f"DBC file {path}: {exc}") from None
    if path != DBC_PATH:
        unsecured = [s.name for s in secured_specs(Codec(_shipped())).values() if s.name not in secured]
        if unsecured:
            raise DbcError(f"DBC file {path}: {', '.join(unsecured)} not secured (no SecOCDataID, *_FV or *_MAC): "
                           "the nodes would act on any frame there, authentic or not")
    return db


def _not_overwriting(record: logging.LogRecord) -> bool:
    """cantools' warning that a message it loads replaces one of the same name or frame ID in
    its look-up tables: :func:`load` refuses such a file itself, in its one-line error."""
    return not record.getMessage().startswith("Overwriting message ")


def _sync_layout(db: cantools.database.can.Database, name: str) -> tuple:
    """What dbc.secoc relies on in a sync message: its SecOCDataID being there, and its signals
    in order, each's start bit, width, byte order and sign."""
    m = db.get_message_by_name(name)
    has_id = m.dbc is not None and "SecOCDataID" in m.dbc.attributes
    return has_id, m.length, tuple((s.start, s.length, s.byte_order, s.is_signed) for s in m.signals)


def bitrate(db: cantools.database.can.Database) -> int | None:
    """The bitrate the DBC declares (its ``Baudrate`` attribute), in bit/s."""
    for bus in db.buses:
        if bus.baudrate:
            return int(bus.baudrate)
    return None


@functools.cache
def _shipped() -> cantools.database.can.Database:
    return load()


def cycle_ticks(name: str, dt: float) -> int:
    """Control periods ``dt`` per cycle of message ``name`` in the shipped DBC (its
    ``GenMsgCycleTime``): the plant's sending cadence and the ECU's expected sample period.

    >>> cycle_ticks(PEDAL, 1e-3), cycle_ticks(SUPPLY, 1e-3)
    (2, 10)
    """
    cycle_ms = _shipped().get_message_by_name(name).cycle_time
    if not cycle_ms:
        raise DbcError(f"message {name} declares no GenMsgCycleTime")
    return max(1, int(round(cycle_ms * 1e-3 / dt)))


def __getattr__(name: str):
    """``dbc.Codec`` and ``dbc.FrameError`` (dbc.codec's), imported on first use."""
    if name in ("Codec", "FrameError"):
        from dbc import codec

        return getattr(codec, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "DBC_PATH", "MOTOR_CMD", "TPS", "PEDAL", "SUPPLY", "STATUS", "TRUTH", "REQUIRED_MESSAGES",
    "DbcError", "load", "bitrate", "cycle_ticks", "Codec", "FrameError",
]
