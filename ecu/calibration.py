"""The ECU's calibration: one TOML file (``ecu/calibration.toml`` by default) plus overrides.

A calibration is a mapping ``section -> {key: value}``. Overrides come from the command line as
``SECTION.KEY=VALUE`` and must name an existing key; the value is converted to that key's type.
Every number, from the file or an override, and every number of a list, must be finite: NaN and
infinity (TOML ``nan``, ``inf``; ``float()`` takes "nan", "inf", "infinity") are refused here, for
every key at once, with a one-line :class:`CalibrationError` (a NaN gain compares false with
every limit a controller checks, so it would start and command nothing).

>>> cal = load(overrides={"pid.kp": "55"})
>>> cal["pid"]["kp"], cal["model"]["n"]
(55.0, 20.68)
"""

from __future__ import annotations

import math
import tomllib
from importlib import resources
from pathlib import Path
from typing import Any, Mapping

DEFAULT_PATH = Path(str(resources.files(__package__).joinpath("calibration.toml")))

Calibration = dict[str, dict[str, Any]]


class CalibrationError(ValueError):
    """A calibration file or override that cannot be used (one-line message)."""


def _convert(text: str, like: Any, name: str) -> Any:
    if isinstance(like, bool):
        low = text.strip().lower()
        if low in ("1", "true", "yes", "on"):
            return True
        if low in ("0", "false", "no", "off"):
            return False
        raise CalibrationError(f"{name} expects true or false, got {text!r}")
    if isinstance(like, (int, float)):
        try:
            value = float(text)
        except ValueError:
            try:                              # a whole number in hex, octal or binary, as TOML
                value = float(int(text, 0))   # writes one (request_id = 0x7E0)
            except ValueError:
                raise CalibrationError(f"{name} expects a number, got {text!r}") from None
        if not math.isfinite(value):
            raise CalibrationError(f"{name} expects a finite number, got {text!r}")
        return value
    if isinstance(like, list):
        try:
            values = [float(v) for v in text.strip("[]").split(",") if v.strip()]
        except ValueError:
            raise CalibrationError(f"{name} expects a comma-separated list of numbers, got {text!r}") from None
        if not all(math.isfinite(v) for v in values):
            raise CalibrationError(f"{name} expects a comma-separated list of finite numbers, got {text!r}")
        return values
    return text


def load(path: str | Path | None = None, overrides: Mapping[str, str] | None = None) -> Calibration:
    """Read a calibration file and apply ``SECTION.KEY=VALUE`` overrides; every value within
    the limits the A2L gives a calibration tool (:func:`ecu.xcp.memory.check_limits`), as the
    ECU takes no other (a one-line CalibrationError otherwise)."""
    path = Path(path) if path is not None else DEFAULT_PATH
    try:
        with open(path, "rb") as fh:
            data = tomllib.load(fh)
    except FileNotFoundError:
        raise CalibrationError(f"calibration file not found: {path}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:      # (TOML is UTF-8 text)
        raise CalibrationError(f"malformed calibration file {path}: {exc}") from None
    except OSError as exc:
        raise CalibrationError(f"cannot read calibration file {path}: {exc.strerror or exc}") from None
    cal: Calibration = {}
    for section, table in data.items():
        if not isinstance(table, dict):
            raise CalibrationError(f"{path}: top-level key {section!r} must be a [section]")
        cal[section] = {k: (float(v) if isinstance(v, int) and not isinstance(v, bool) else v)
                        for k, v in table.items()}
    if path != DEFAULT_PATH:
        _check_like(cal, load(), path)
    _check_finite(cal, path)
    for name, text in (overrides or {}).items():
        section, _, key = name.partition(".")
        if section not in cal or key not in cal[section]:
            raise CalibrationError(_unknown_key(cal, name, section, key))
        cal[section][key] = _convert(text, cal[section][key], name)
    from ecu.xcp.memory import check_limits      # (the A2L's limits: ecu.xcp.memory.LIMITS)
    check_limits(cal)
    return cal


def _kind(value: Any) -> str:
    if isinstance(value, bool):
        return "true or false"
    if isinstance(value, (int, float)):
        return "a number"
    if isinstance(value, list):
        return "a list"
    return "a string"


def _check_like(cal: Calibration, packaged: Calibration, path: Path) -> None:
    """A calibration file has the packaged calibration's sections and keys, each value of the
    same kind (the packaged file is the schema; ecu --save-calibration writes one): else a
    one-line CalibrationError naming what is missing, unknown or of the wrong kind."""
    missing = [f"[{s}]" for s in packaged if s not in cal]
    missing += [f"{s}.{k}" for s in packaged if s in cal for k in packaged[s] if k not in cal[s]]
    unknown = [f"[{s}]" for s in cal if s not in packaged]
    unknown += [f"{s}.{k}" for s in cal if s in packaged for k in cal[s] if k not in packaged[s]]
    wrong = [f"{s}.{k} must be {_kind(v)}" for s in packaged if s in cal for k, v in packaged[s].items()
             if k in cal[s] and _kind(cal[s][k]) != _kind(v)]

    def some(names: list[str]) -> str:
        return ", ".join(names[:6]) + (f" and {len(names) - 6} more" if len(names) > 6 else "")
    problems = ([f"missing {some(missing)}"] if missing else []) + ([f"unknown {some(unknown)}"] if unknown else []) \
        + ([some(wrong)] if wrong else [])
    if problems:
        raise CalibrationError(f"calibration file {path}: {'; '.join(problems)} (ecu/calibration.toml has every "
                               "key; ecu --save-calibration writes a complete file)")


def _check_finite(cal: Calibration, path: Path) -> None:
    """Every number of a calibration file, alone or in a list, is finite: else a one-line
    CalibrationError naming the first key that is not."""
    for name, table in cal.items():
        for key, value in table.items():
            values = value if isinstance(value, list) else [value]
            for v in values:
                if isinstance(v, float) and not math.isfinite(v):
                    raise CalibrationError(f"calibration file {path}: {name}.{key} must be a finite number, "
                                           f"got {v!r}" + (f" in {value!r}" if isinstance(value, list) else ""))


def _unknown_key(cal: Calibration, name: str, section_name: str, key: str) -> str:
    """The one-line error for an override of a key the calibration does not have: the closest
    names, and the keys of its section (or the sections, for an unknown one)."""
    import difflib

    if section_name in cal:
        close = [f"{section_name}.{k}" for k in difflib.get_close_matches(key, list(cal[section_name]), n=3)]
        where = f"[{section_name}] has {', '.join(cal[section_name])}"
    else:
        close = [f"{s}.{key}" for s in difflib.get_close_matches(section_name, list(cal), n=3)
                 if key in cal[s]]
        where = f"sections: {', '.join(cal)}; a key is SECTION.KEY"
    hint = f"; did you mean {' or '.join(close)}?" if close else ""
    return f"unknown calibration key {name!r}{hint} ({where})"


#: The highest 11-bit (base format, ISO 11898-1) CAN identifier.
MAX_BASE_ID = 0x7FF


def check_can_ids(section_name: str, values: Mapping[str, Any], taken: Mapping[int, str] | None = None,
                  blocks: Mapping[str, tuple[int, str]] | None = None) -> dict[int, str]:
    """Check the CAN identifiers of calibration section ``section_name`` (``values``: key ->
    value, in the order they are checked): each an 11-bit identifier (a whole number
    0..0x7FF), all distinct, none of ``taken`` (ID -> its user, e.g. "the DBC's ETC_TPS"). A
    key of ``blocks`` (key -> (count, what)) holds the first of ``count`` consecutive
    identifiers, ``what`` naming them ("DAQ lists"). Returns ``taken`` with these added (ID ->
    "section.key"); else a one-line :class:`CalibrationError` naming the key.

    >>> check_can_ids("uds", {"request_id": 0x7E0, "response_id": 0x7E8})[0x7E8]
    'uds.response_id'
    >>> check_can_ids("uds", {"request_id": 0x7E0, "functional_id": 0x7E0})
    Traceback (most recent call last):
    ...
    ecu.calibration.CalibrationError: uds.functional_id 0x7E0 clashes with uds.request_id on 0x7E0
    """
    blocks = blocks or {}
    for key, value in values.items():
        whole = _is_whole(value)
        if not (whole and 0 <= value <= MAX_BASE_ID):
            # (a --set value comes as a float: shown 5000 (0x1388), not 5000.0)
            shown = (f"{int(value)}" + (f" (0x{int(value):X})" if value >= 0 else "")) if whole else repr(value)
            raise CalibrationError(f"{section_name}.{key} must be an 11-bit identifier (0..0x{MAX_BASE_ID:X}), "
                                   f"got {shown}")
    spans = {}
    for key, value in values.items():
        first = int(value)
        count, what = blocks.get(key, (1, ""))
        last = first + count - 1
        if last > MAX_BASE_ID:
            raise CalibrationError(f"{section_name}.{key} 0x{first:X}: its {count} {what} would use 0x{first:X}.."
                                   f"0x{last:X}, beyond the 11-bit 0x{MAX_BASE_ID:X} (at most "
                                   f"0x{MAX_BASE_ID + 1 - count:X})")
        spans[key] = (first, last, what)
    used = dict(taken or {})
    for key, (first, last, what) in spans.items():
        for value in range(first, last + 1):
            other = used.get(value)
            if other is not None:
                shown = f"0x{first:X}" if first == last else f"0x{first:X} ({what} on 0x{first:X}..0x{last:X})"
                raise CalibrationError(f"{section_name}.{key} {shown} clashes with {other} on 0x{value:X}")
            used[value] = f"{section_name}.{key}"
    return used


def _is_whole(value: Any) -> bool:
    if isinstance(value, bool):
        return False
    try:
        return float(value).is_integer()
    except (TypeError, ValueError):
        return False


def whole_number(section_name: str, key: str, value: Any) -> int:
    """A count, seed or time in whole units of a calibration section: the int it is, never a
    truncation (``uds.rng_seed = 1.5`` is an error, not 1), else a one-line CalibrationError."""
    if not (_is_whole(value) and float(value) >= 0):
        raise CalibrationError(f"{section_name}.{key} must be a whole number >= 0, got {value!r}")
    return int(float(value))


def section(cal: Calibration, name: str) -> dict[str, Any]:
    try:
        return cal[name]
    except KeyError:
        raise CalibrationError(f"the calibration has no [{name}] section") from None


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(float(value))
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    text = str(value).replace("\\", "\\\\").replace('"', '\\"')
    return f'"{text}"'


def dump(cal: Calibration) -> str:
    """TOML text of a calibration (what :func:`load` reads back unchanged).

    >>> cal = load()
    >>> import tomllib
    >>> tomllib.loads(dump(cal)) == cal
    True
    """
    lines = []
    for name, table in cal.items():
        lines.append(f"[{name}]")
        lines += [f"{key} = {_toml_value(value)}" for key, value in table.items()]
        lines.append("")
    return "\n".join(lines)
