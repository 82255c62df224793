"""The recorder both nodes log with: every frame sent and received, in python-can's formats."""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from pathlib import Path

import can

from dbc import mdf
from dbc.bus import BusError
from dbc.cli import reason, why_not_a_folder


#: Log formats by suffix (python-can's writers; it gzips the text formats, not BLF, which
#: compresses itself).
LOG_SUFFIXES = (".blf", ".asc", ".log", ".mf4", ".csv", ".trc", ".asc.gz", ".log.gz")


class Recorder:
    """Writes frames to a python-can log whose format the suffix names (.blf, .asc, .log, .mf4, ...).

    ``record(msg)`` is called for every frame the node sends and every frame it receives, so the
    log holds the whole bus as this node saw it, its own transmissions included.

    ASAM MDF4 (.mf4, python-can's writer on asammdf: ``pip install etc-emulator[mdf]``) costs
    about a tenth of a millisecond per frame and stalls of tens of ms in its writer
    (docs/speed.md), more than a 1 ms control step can carry. For an .mf4 log the recorder
    writes a BLF spool beside it (:attr:`spool`, ``FILE.mf4.blf``: python-can's BLF writer, a
    few microseconds a frame, on disk, so the memory stays bounded) and :meth:`stop` converts
    the spool into the .mf4 with python-can's MF4 writer (about 30 us a frame), then deletes it;
    ``notice`` (the nodes: a line on stderr) is told before it starts, so that the seconds a long
    run's conversion takes are not a silent node.
    A node that never reached :meth:`stop` (SIGKILL) leaves the spool, all but its last
    container, which ``python -m can.logconvert`` turns into the .mf4.
    """

    #: Frames the conversion hands asammdf at a time (python-can's writer gives it one each).
    MF4_BATCH = 10_000
    #: The BLF writer's settings, for a .blf log and for an .mf4 log's spool: containers of
    #: 32 KiB at zlib level 1 are compressed in about 0.25 ms each (128 KiB at level 6,
    #: python-can's default, about 1 ms, a stall a 1 ms loop feels: docs/speed.md), the file is
    #: hardly larger, and a SIGKILL loses at most one (about 600 frames, a tenth of a second of
    #: this bus).
    BLF = {"compression_level": 1, "max_container_size": 32 * 1024}

    def __init__(self, path: str | Path, channel: str = "can0", notice: Callable[[str], None] | None = None):
        path = Path(path)
        self._notice = notice
        suffix = ("".join(path.suffixes[-2:]) if path.suffix == ".gz" else path.suffix).lower()
        if suffix not in LOG_SUFFIXES:
            raise BusError(f"unknown log format {suffix!r} for {path} (use .blf, .asc, .log or .mf4)")
        mdf.need(path)
        self.spool: Path | None = path.with_name(path.name + ".blf") if suffix == ".mf4" else None
        if self.spool is not None and self.spool.exists():     # (it would be written over, then deleted)
            raise BusError(f"{self.spool} is there: the frames of an earlier {path.name} whose node never reached "
                           f"its exit (python -m can.logconvert {self.spool} {path}); move it away first")
        self._mf4 = None
        self._lock = None
        written = self.spool or path
        made = not written.exists()
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            self._lock = _lock(written)
            kwargs = {"channel": channel} if suffix.startswith(".log") else {}
            if self.spool is not None:
                # opened now: the file's start time is the recorder's, and a missing asammdf
                # is an error at the start, not at the end of a run
                self._mf4 = _batched_mf4_writer(path, self.MF4_BATCH)
                self.writer = can.BLFWriter(self.spool, **self.BLF)
                # times from the epoch, not from the first frame's millisecond: python-can's BLF
                # writer clamps a frame stamped before its start to the start, and a frame
                # received before the first one recorded (recorded after it) is
                self.writer.start_timestamp = 0.0
            elif suffix == ".blf":
                self.writer = can.BLFWriter(path, **self.BLF)
            else:
                self.writer = can.Logger(path, **kwargs)
        except (ImportError, NotImplementedError):     # python-can says NotImplementedError
            self._unlock(written if made else None)
            raise BusError(f"writing {path.name} needs asammdf: pip install 'etc-emulator[mdf]'") from None
        except OSError as exc:
            if self._mf4 is not None:
                self._mf4.stop()
            self._unlock(written if made else None)
            raise BusError(f"cannot write log {path}: {why_not_a_folder(path.parent, exc)}") from None
        self.path = path
        self.count = 0

    def _unlock(self, made: Path | None) -> None:
        """A failed start: the lock released, and the file it made (an empty spool would
        be taken for an earlier run's) removed."""
        if self._lock is not None:
            self._lock.close()
        if made is not None:
            with contextlib.suppress(OSError):
                made.unlink()

    def record(self, msg: can.Message) -> None:
        """Write one frame (set ``msg.is_rx = False`` on frames the node sent itself). A write
        that fails (a full disk, an I/O error) is a :class:`BusError` naming the log: the node
        stops, the frames written before kept."""
        try:
            self.writer.on_message_received(msg)
        except OSError as exc:
            self.failed = exc
            raise self._write_error(exc) from None
        self.count += 1

    failed: OSError | None = None      # the write that failed (record): stop() then only closes

    def _write_error(self, exc: OSError) -> BusError:
        kept = self.spool or self.path
        return BusError(f"cannot write log {self.path}: {exc.strerror or reason(exc)} "
                        f"(the frames before it are in {kept}, cut)")

    def stop(self) -> None:
        """Close the log (once; later calls do nothing); for an .mf4 one, convert the spool. A
        close that cannot write (a full disk) is a :class:`BusError` naming the log, and so is
        one after :meth:`record` failed only where it was not said already (the node's error
        is that one)."""
        if self.writer is not None:
            writer, self.writer = self.writer, None
            try:
                writer.stop()
            except OSError as exc:
                with contextlib.suppress(OSError):          # (the descriptor closed all the same)
                    writer.file.close()
                if self._mf4 is not None:
                    with contextlib.suppress(Exception):
                        self._mf4.stop()
                    self._mf4 = None
                if self.failed is None:
                    self.failed = exc
                    raise self._write_error(exc) from None
                return
            finally:
                self._lock.close()            # (the spool's: no other writer of it meanwhile)
            if self.failed is not None:
                return
            if self._mf4 is not None:
                mf4, self._mf4 = self._mf4, None
                if self._notice is not None:          # (seconds for a long run: say why it waits)
                    self._notice(f"converting {self.count} frames to {self.path}")
                try:
                    with can.BLFReader(self.spool) as reader:
                        for msg in reader:
                            mf4.on_message_received(msg)
                    mf4.stop()
                except Exception as exc:      # asammdf, python-can: never the frames lost
                    raise BusError(f"converting {self.spool} to {self.path.name} failed ({reason(exc)}); "
                                   f"its frames are kept there (python -m can.logconvert)") from None
                self.spool.unlink()

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def _lock(path: Path):
    """An exclusive advisory lock (flock) on the file a recorder writes during the run, held
    until it stops: a second node told to log the same file (``ecu --log run.blf`` beside
    ``plant --log run.blf``) is refused instead of both writing into it. The file is opened
    for appending (created if need be), so a file another node is writing is not cut. Where
    there is no flock (not a POSIX system) the file is written unlocked, as before."""
    fh = open(path, "ab")
    try:
        import fcntl
    except ImportError:
        return fh
    try:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        fh.close()
        raise BusError(f"cannot write log {path}: another process is writing it (another node's --log?)") from None
    except OSError:                           # a file system without locks: written as before
        pass
    return fh


class _Batches:
    """An asammdf MDF that takes python-can's one-record ``extend`` calls and hands them on in
    batches of ``size`` records (per channel group, in order): the writer's cost per frame is
    asammdf's per call. Everything else goes to the MDF itself."""

    def __init__(self, mdf_file, size: int):
        self._mdf, self._size, self._pending = mdf_file, size, {}

    def extend(self, index: int, signals) -> None:
        (timestamps, _), (records, _) = signals     # the writer builds fresh arrays for each call
        pending = self._pending.setdefault(index, ([], []))
        pending[0].append(timestamps)
        pending[1].append(records)
        if len(pending[0]) >= self._size:
            self._flush(index)

    def _flush(self, index: int) -> None:
        import numpy as np

        timestamps, records = self._pending.pop(index)
        self._mdf.extend(index, [(np.concatenate(timestamps), None), (np.concatenate(records), None)])

    def save(self, *args, **kwargs):
        for index in sorted(self._pending):
            self._flush(index)
        return self._mdf.save(*args, **kwargs)

    def __getattr__(self, name):
        return getattr(self._mdf, name)


def _batched_mf4_writer(path: Path, batch: int) -> can.io.mf4.MF4Writer:
    """python-can's MF4 writer (its file, its records), its asammdf calls batched."""
    from can.io.mf4 import MF4Writer      # after mdf.need(): the module with asammdf

    writer = MF4Writer(path)
    writer._mdf = _Batches(writer._mdf, batch)
    return writer
