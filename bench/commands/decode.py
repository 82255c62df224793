"""``etc-bench decode LOG.mf4``: an MDF4 bus log to an MDF4 of physical signals by the DBC
(asammdf's ``extract_bus_logging``), for the asammdf GUI."""

from __future__ import annotations

import argparse

import dbc
from dbc.cli import UsageError
from dbc.mdf import half_built_freed


def add_subparser(subparsers) -> None:
    p = subparsers.add_parser("decode", help="MDF4 bus log -> MDF4 of physical signals by the DBC (asammdf), "
                                             "for the asammdf GUI")
    p.add_argument("log", help="an .mf4 bus log (ecu/plant --log FILE.mf4)")
    p.add_argument("-o", "--output", default=None, metavar="FILE.mf4", help="default: LOG-decoded.mf4")
    p.add_argument("--dbc", default=None, metavar="FILE")
    p.set_defaults(func=_do_decode, outputs={"output": "file"}, inputs=("log",))


def _do_decode(args: argparse.Namespace) -> int:
    from pathlib import Path

    try:
        from asammdf import MDF
    except ImportError:
        raise UsageError("decode needs asammdf: pip install 'etc-emulator[mdf]'") from None
    src = Path(args.log)
    if not src.exists():
        raise UsageError(f"log file not found: {src}")
    if src.suffix.lower() != ".mf4":
        raise UsageError(f"{src}: decode reads an .mf4 bus log (record one with --log FILE.mf4)")
    db_path = Path(args.dbc) if args.dbc else dbc.DBC_PATH
    dbc.load(db_path)                          # a one-line error for a bad DBC
    out = Path(args.output) if args.output else src.with_name(src.stem + "-decoded.mf4")
    if out.suffix != ".mf4":                   # asammdf's save() would write OUT with .mf4 instead
        raise UsageError(f"--output {out}: decode writes an .mf4 file (it would be {out.with_suffix('.mf4')})")
    try:
        with half_built_freed(), MDF(str(src)) as mdf:
            decoded = mdf.extract_bus_logging({"CAN": [(str(db_path), 0)]})
            n = sum(len(g.channels) for g in decoded.groups)
            if n:
                _save(decoded, out)
            decoded.close()
    except UsageError:
        raise
    except OSError as exc:
        raise UsageError(f"cannot decode {src}: {exc.strerror or exc}") from None
    except Exception as exc:                   # asammdf raises plain exceptions for a bad file
        raise UsageError(f"cannot decode {src}: {exc}") from None
    if not n:                                 # (a decoded file, a measurement without CAN frames)
        raise UsageError(f"{src}: no frame of the DBC's messages in it (is it a bus log? "
                         f"{db_path.name}'s CAN frames, as ecu/plant --log FILE.mf4 records them); nothing written")
    print(f"{out}: {n} channels, physical signals of {db_path.name}")
    return 0


def _save(decoded, out) -> None:
    """``decoded.save`` by :func:`dbc.cli.replace_file` (asammdf keeps only the suffix .mf4): a
    full disk or a Ctrl-C during a long save leaves no half file and an earlier ``out`` as it
    was (UsageError naming ``out`` for a write that failed)."""
    from dbc.cli import replace_file

    try:
        replace_file(out, lambda name: decoded.save(name, overwrite=True), suffix=".mf4")
    except OSError as exc:
        raise UsageError(f"cannot write {out}: {exc.strerror or exc}") from None
