"""The recorder both nodes log with: every frame sent and received, in python-can's formats."""

from __future__ import annotations

from pathlib import Path

import can

from dbc import mdf
from dbc.bus import BusError


#: Log formats by suffix (python-can's writers).
LOG_SUFFIXES = (".blf", ".asc", ".log", ".mf4", ".csv", ".trc", ".blf.gz", ".asc.gz", ".log.gz")


class Recorder:
    """Writes frames to a python-can log whose format the suffix names (.blf, .asc, .log, .mf4, ...).

    ``record(msg)`` is called for every frame the node sends and every frame it receives, so the
    log holds the whole bus as this node saw it, its own transmissions included.

    ASAM MDF4 (.mf4, python-can's writer on asammdf: ``pip install etc-emulator[mdf]``) costs
    about a tenth of a millisecond per frame and stalls of tens of ms in its writer
    (docs/speed.md), more than a 1 ms control step can carry; the recorder keeps the frames in
    memory and writes them in blocks of :data:`MF4_BLOCK` frames (about 40 s of this bus) and at
    :meth:`stop`.
    """

    MF4_BLOCK = 200_000

    def __init__(self, path: str | Path, channel: str = "can0"):
        path = Path(path)
        suffix = ("".join(path.suffixes[-2:]) if path.suffix == ".gz" else path.suffix).lower()
        if suffix not in LOG_SUFFIXES:
            raise BusError(f"unknown log format {path.suffix!r} for {path} (use .blf, .asc, .log or .mf4)")
        self._mf4: list[can.Message] | None = [] if suffix == ".mf4" else None
        mdf.need(path)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            kwargs = {"channel": channel} if suffix.startswith(".log") else {}
            self.writer = can.Logger(path, **kwargs)
        except (ImportError, NotImplementedError):     # python-can says NotImplementedError
            raise BusError(f"writing {path.name} needs asammdf: pip install 'etc-emulator[mdf]'") from None
        except OSError as exc:
            raise BusError(f"cannot write log {path}: {exc.strerror or exc}") from None
        self.path = path
        self.count = 0

    def record(self, msg: can.Message) -> None:
        """Write one frame (set ``msg.is_rx = False`` on frames the node sent itself)."""
        if self._mf4 is not None:
            self._mf4.append(msg)
            if len(self._mf4) >= self.MF4_BLOCK:
                self._flush()
        else:
            self.writer.on_message_received(msg)
        self.count += 1

    def _flush(self) -> None:
        for msg in self._mf4:
            self.writer.on_message_received(msg)
        self._mf4.clear()

    def stop(self) -> None:
        """Flush and close the log (once; later calls do nothing)."""
        if self.writer is not None:
            if self._mf4:
                self._flush()
            self.writer.stop()
            self.writer = None

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()
