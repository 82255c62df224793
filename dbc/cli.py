"""What every command of the project (``ecu``, ``plant``, ``etc-bench``) does the same way: a
user mistake is one line on stderr and exit 1, SIGTERM/SIGINT unwind the node loop so its log
is flushed, comma lists, NAME=VALUE options, times and files to write are checked with one-line
errors, and a node may ask for real-time priority."""

from __future__ import annotations

import argparse
import contextlib
import gc
import logging
import math
import os
import signal
import sys
from pathlib import Path
from typing import Callable, Iterable


class UsageError(Exception):
    """A user mistake (bad option, unknown name, unreadable file): one line on stderr, exit 1."""


def reason(exc: BaseException) -> str:
    """A library's exception as the reason in a one-line error: its message's first line, else
    its type's name."""
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


class Terminate(BaseException):
    """Raised in the main thread by SIGTERM/SIGINT so the node loop unwinds and flushes its log.

    A BaseException, as KeyboardInterrupt is: the guards that keep a defect in one request
    from taking the ECU down (``except Exception`` around an XCP or UDS handler) must not
    swallow a signal that lands while they run."""


#: Set by a node's ``__main__`` (python -m, the console script): the node runs in a process of
#: its own, not called by another program (a test, bench.nodes' fork server, which freezes its
#: own heap before it forks).
_own_process = False


def own_process() -> None:
    """A node's ``__main__`` says the process is the node's own (see :func:`settle_heap`)."""
    global _own_process
    _own_process = True


def settle_heap() -> None:
    """A node built, its bus not open yet: in a process of its own, everything alive now (the
    imports, numba's kernels, the DBC, the controller) goes to the garbage collector's permanent
    generation (gc.freeze). The run's collections never walk those objects again, and neither
    does the interpreter's last collection at exit, which otherwise costs the ECU 0.8-0.9 s
    (0.1 s frozen). Objects made later are collected as ever. Called by another program the
    node's main leaves that program's heap alone."""
    if _own_process:
        gc.freeze()


def install_signal_handlers() -> None:
    """SIGTERM and SIGINT raise :class:`Terminate` once. A later one is ignored: the node is
    already stopping, and a second exception would cut short the log's flush in the ``finally``
    blocks it unwinds through (a Ctrl-C to the terminal, then the bench's own SIGTERM to the
    same node). SIGKILL remains for a stop that hangs."""
    def handler(signum, _frame):
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, _stopping)
        raise Terminate(signal.Signals(signum).name)

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)


def _stopping(_signum, _frame) -> None:
    """The handler after the first signal: nothing (see :func:`install_signal_handlers`)."""


def add_node_arguments(p: argparse.ArgumentParser, rt_priority_keeps: str) -> None:
    """The options both nodes take alike: ``--key-file`` (the SecOC key of the pairing) and
    ``--rt-priority`` (``rt_priority_keeps``: what real-time priority keeps for that node)."""
    from dbc.secoc import KEY_ENV

    p.add_argument("--key-file", default=None, metavar="FILE", type=file_name,
                   help=f"SecOC key of this ECU/plant pairing: 32 hex digits (default: ${KEY_ENV}; "
                        "without either the bench's development key, with a warning)")
    p.add_argument("--rt-priority", type=int, default=None, metavar="N",
                   help="run under the SCHED_FIFO real-time policy at priority N (1-99; needs root or "
                        f"CAP_SYS_NICE): {rt_priority_keeps}")


def file_name(text: str) -> str:
    """The argparse ``type`` of a FILE option: an empty name (``--log "$LOG"`` with LOG unset) is
    refused, not taken for the option not given (no log, the development key)."""
    if not text:
        raise argparse.ArgumentTypeError("an empty file name")
    return text


def check_rt_priority(priority: int | None) -> None:
    """``--rt-priority``: None (not given) or a SCHED_FIFO priority, 1..99, else a one-line error."""
    if priority is not None and not 1 <= priority <= 99:
        raise UsageError(f"--rt-priority must be in 1..99, got {priority}")


def set_rt_priority(prog: str, priority: int) -> None:
    """Run this process under SCHED_FIFO at ``priority`` (1-99); a one-line warning where the
    host refuses (no root or CAP_SYS_NICE), and the node runs at normal priority."""
    check_rt_priority(priority)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (AttributeError, OSError) as exc:
        print(f"{prog}: warning: cannot run at real-time priority {priority} "
              f"({getattr(exc, 'strerror', None) or exc}); running at normal priority", file=sys.stderr)


#: python-can interfaces that carry frames without a bit rate (a bitrate given to them is ignored)
RATELESS_INTERFACES = ("udp_multicast", "virtual")


def warn_bitrate(prog: str, config: dict, db) -> None:
    """One warning line on stderr when the bus's bitrate is not the one the DBC declares (its
    ``BA_ "Baudrate"``): a node on another rate than its peers hears nothing of theirs, but a
    user may run another rate on purpose, so the node runs. The rate is the bit timing's
    (``--timing``: python-can's BitTiming, or BitTimingFd's nominal rate), which an interface
    uses instead of a bitrate, else ``-b/--bitrate``, ``CAN_BITRATE`` or a python-can config
    file's. On an interface without a bit rate (:data:`RATELESS_INTERFACES`) the line says that
    it is ignored there. Printed after the node's banner (the bench reads the banner as the first
    line)."""
    from dbc import bitrate

    timing = config.get("timing")
    rate = getattr(timing, "nom_bitrate", None) or getattr(timing, "bitrate", None)
    source = " (--timing)" if rate else ""
    rate = rate or config.get("bitrate")
    declared = bitrate(db)
    if declared and rate and rate != declared:
        interface = config.get("interface")
        why = (f"python-can's {interface} interface has no bit rate and ignores it, but on a CAN bus every node "
               "must run the DBC's" if interface in RATELESS_INTERFACES
               else "every node on the bus must run the same rate")
        print(f"{prog}: warning: bitrate {rate} bit/s{source} is not the {declared} bit/s the DBC declares "
              f"(BA_ \"Baudrate\"); {why}", file=sys.stderr)


def parse_names(text: str, known: Iterable[str], what: str) -> list[str]:
    """Split a comma-separated option (``--controllers a,b``) and check every name against
    ``known``, with a one-line error naming the unknown ones and the choices (or saying that
    none was named)."""
    known = tuple(known)
    names = [n.strip() for n in text.split(",") if n.strip()]
    bad = [n for n in names if n not in known]
    if bad:
        raise UsageError(f"unknown {what}(s) {', '.join(bad)} (choose from {', '.join(known)})")
    if not names:
        raise UsageError(f"no {what} named in {text!r} (choose from {', '.join(known)})")
    return names


def check_count(value: int | None, flag: str, minimum: int = 1) -> None:
    """A count option (``--jobs``, ``--bitrate``): None (not given) or at least ``minimum``,
    else a one-line error."""
    if value is not None and value < minimum:
        raise UsageError(f"{flag} must be at least {minimum}, got {value}")


#: The bitrates classic CAN runs at, bit/s: from ISO 11898-3's low-speed 10 kbit/s (CiA's lowest
#: standard rate) up to ISO 11898-2's 1 Mbit/s. (CAN FD's arbitration phase has the same bound;
#: only its data phase goes faster, and no command here that takes a bitrate reads FD frames.)
CLASSIC_CAN_BITRATES = (10_000, 1_000_000)


def check_bitrate(value: int | None, flag: str) -> None:
    """A classic CAN bitrate option (``etc-bench periods --bitrate``): None (not given) or in
    :data:`CLASSIC_CAN_BITRATES`, else a one-line error."""
    lo, hi = CLASSIC_CAN_BITRATES
    if value is not None and not lo <= value <= hi:
        raise UsageError(f"{flag} must be a classic CAN bitrate, {lo}..{hi} bit/s (10 kbit/s to 1 Mbit/s), "
                         f"got {value}")


#: The longest time option: about 31 years (a run's ticks, duration / period, stay countable).
MAX_SECONDS = 1e9


def check_seconds(value: float | None, flag: str) -> None:
    """A time option (``--duration``, ``--peer-timeout``): None (not given) or a number of
    seconds above 0 and at most :data:`MAX_SECONDS`, else a one-line error."""
    if value is not None and not (math.isfinite(value) and value > 0):
        raise UsageError(f"{flag} must be a positive number of seconds, got {value:g}")
    if value is not None and value > MAX_SECONDS:
        raise UsageError(f"{flag} must be at most {MAX_SECONDS:g} s (about 31 years), got {value:g}")


def check_writable(path: str | Path | None, flag: str, replaced: bool = False) -> None:
    """A file the program writes later (on exit, or when something changes): a one-line error
    now, not lost data then, if it could not be written: a folder, a file that cannot be opened
    for writing, or a folder that cannot be created (created here, as the recorder creates a
    log's). An existing file is left as it is. ``replaced``: the program writes a new file
    beside it and renames it over the old (an atomic write), so it must be a regular file (a
    device such as /dev/null would be replaced by a file)."""
    if path is None:
        return
    path = Path(path)
    if path.is_dir():
        raise UsageError(f"{flag} {path}: is a folder, not a file")
    if replaced and path.exists() and not path.is_file():
        raise UsageError(f"{flag} {path}: not a regular file (it is written beside it and renamed over it)")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(f"{flag} {path}: cannot create its folder: {why_not_a_folder(path.parent, exc)}") from None
    try:                                      # the real test (permission bits do not bind root)
        if path.exists():
            with open(path, "a"):             # opened for appending, nothing written
                pass
        else:
            with open(path, "x"):
                pass
            path.unlink()
    except OSError as exc:
        raise UsageError(f"{flag} {path}: cannot write it: {exc.strerror or exc}") from None


def check_distinct(outputs: Iterable[tuple[str, str | Path | None]],
                   inputs: Iterable[tuple[str, str | Path | None]] = (),
                   allowed: Iterable[tuple[str, str]] = ()) -> None:
    """The files a command writes (``outputs``: (flag, path or None)) are distinct and none is a
    file it reads (``inputs``), but for the pairs of flags in ``allowed``: one named twice
    (``ecu --log run.blf --save-calibration run.blf``) would be written over by the other, a
    one-line error now instead of the lost file at the exit."""
    def same(a, b) -> bool:
        try:
            return os.path.samefile(a, b)
        except OSError:                       # (one not there yet)
            return Path(a).resolve() == Path(b).resolve()

    outputs = [(f, p) for f, p in outputs if p]
    inputs = [(f, p) for f, p in inputs if p]
    allowed = {frozenset(pair) for pair in allowed}
    for i, (flag, path) in enumerate(outputs):
        for other, given in outputs[i + 1:] + inputs:
            if frozenset((flag, other)) not in allowed and same(path, given):
                raise UsageError(f"{flag} {path} and {other} {given}: the same file (one would be written over)")


def why_not_a_folder(folder: str | Path, exc: OSError) -> str:
    """Why ``folder`` could not be made or written into: a file where one of its folders would
    be (mkdir says "File exists", open "Not a directory"), named; else the error's own reason."""
    for p in (Path(folder), *Path(folder).parents):
        if p.exists():
            if not p.is_dir():
                return f"{p} is a file, not a folder"
            break
    return exc.strerror or str(exc)


def write_file(path: str | Path, text: str) -> None:
    """Write ``text`` to ``path`` (see :func:`_write_file`). A failure is the OSError of its kind
    with ``path`` as its file name (not the temporary file's) and marked as a write (the
    attribute ``written_by_write_file``), which :func:`run_main` makes the one-line error
    ``cannot write FILE: REASON`` where no caller says more (results.json on a full disk)."""
    try:
        _write_file(path, text)
    except OSError as exc:
        if exc.filename != str(path):
            exc = type(exc)(exc.errno, exc.strerror or str(exc), str(path))
        exc.written_by_write_file = True
        raise exc from None


def _write_file(path: str | Path, text: str) -> None:
    """Write ``text`` to ``path`` so that an interruption (a Ctrl-C, a SIGTERM, a crash) never
    leaves half a file: into a temporary file beside it, which gets the old file's mode, renamed
    over it (a symlink's target is replaced, the link kept). Written in place instead: a path
    that is not a regular file (``/dev/stdout``, a FIFO: a rename would replace the device), a
    file with other hard links (they would keep the old text), and a file that check_writable
    accepts but that cannot be replaced (a writable file in a read-only folder, or another
    user's in a sticky one such as /tmp). No fsync (see ecu.diagnostics.dtc.save)."""
    import stat

    path = Path(path)
    with contextlib.suppress(RuntimeError):   # (a symlink loop: open() gives its OSError below)
        if path.is_symlink():
            target = path.resolve()
            if target.exists() or not path.exists():    # (/dev/stdout on a pipe: a link to
                path = target                            # "pipe:[N]", which names no file)
    try:
        old = path.stat()
    except OSError:
        old = None
    if old is None or (stat.S_ISREG(old.st_mode) and old.st_nlink == 1):
        mode = stat.S_IMODE(old.st_mode) if old is not None else 0o666 & ~current_umask()
        if _replaced(path, lambda name: Path(name).write_text(text, encoding="utf-8"), mode):
            return
    with open(path, "w", encoding="utf-8") as out:
        out.write(text)


def replace_file(path: str | Path, write: Callable[[str], None], suffix: str = ".tmp") -> None:
    """``write(name)`` (a writer that takes a file name: matplotlib's savefig, asammdf's save)
    into a temporary file of ``suffix`` beside ``path``, with the old file's mode (a new one's
    from the umask), renamed over it once whole, as :func:`write_file` writes text: a full disk
    or a Ctrl-C leaves no half a file and an earlier one as it was. Written in place where the
    folder takes no new file or the rename is refused. OSError for a write that fails."""
    import stat

    path = Path(path)
    try:
        mode = stat.S_IMODE(path.stat().st_mode)
    except OSError:
        mode = 0o666 & ~current_umask()
    if not _replaced(path, write, mode, suffix):
        write(str(path))


def save_figure(fig, path: str | Path, **kwargs) -> None:
    """``fig.savefig(path, **kwargs)`` (matplotlib) by :func:`replace_file`; a write that fails
    is a UsageError naming ``path``, not a traceback from the image library."""
    path = Path(path)
    try:
        replace_file(path, lambda name: fig.savefig(name, **kwargs), suffix=path.suffix)
    except OSError as exc:
        raise UsageError(f"cannot write {path}: {exc.strerror or exc}") from None


def _replaced(path: Path, write: Callable[[str], None], mode: int, suffix: str = ".tmp") -> bool:
    """``write(name)`` into a temporary file of ``suffix`` beside ``path`` (``mode`` best
    effort: vfat, some CIFS mounts refuse it) renamed over it; False, nothing written, where the
    folder takes no new file or the rename is refused (EACCES, EPERM, EROFS)."""
    import errno
    import tempfile

    tmp = None
    try:
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=suffix)
        with contextlib.suppress(OSError):
            os.fchmod(fd, mode)
        os.close(fd)
        write(tmp)
        os.replace(tmp, path)
        return True
    except OSError as exc:
        if tmp is None and isinstance(exc, FileNotFoundError):        # (mkstemp's: the folder)
            raise FileNotFoundError(errno.ENOENT, "No such file or directory (its folder)", str(path)) from None
        if exc.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
            return False
        raise
    finally:
        if tmp is not None:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)


def current_umask() -> int:
    """The process's umask, read from /proc without changing it (os.umask would change it for
    the other threads meanwhile); 0o022 where there is no /proc."""
    with contextlib.suppress(OSError):
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    return 0o022


def check_folder(path: str | Path | None, flag: str) -> None:
    """A folder the program writes into later (results, logs, figures): a one-line error now if
    it cannot be made or written into. A folder made for the test is removed again (the command
    makes it when it writes), so a command line refused for another reason leaves nothing."""
    if path is None:
        return
    import tempfile

    path = Path(path)
    if path.exists() and not path.is_dir():
        raise UsageError(f"{flag} {path}: is a file, not a folder")
    made = [p for p in (path, *path.parents) if not p.exists()]
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=path):
            pass
    except OSError as exc:
        raise UsageError(f"{flag} {path}: cannot write into it: {why_not_a_folder(path, exc)}") from None
    finally:
        for folder in made:                   # the deepest first
            with contextlib.suppress(OSError):
                folder.rmdir()


def check_outputs(args: argparse.Namespace) -> None:
    """The outputs a command declared (``set_defaults(outputs={"out": "folder", "json": "file"})``:
    argument name -> what it names) checked with :func:`check_folder` and :func:`check_writable`
    before the command runs, so that nothing is lost at its end; an output file that is one of
    the files the command reads (``set_defaults(inputs=("log",))``, argument names) is refused:
    written over, the input would be gone (``analyze run.blf --json run.blf``)."""
    inputs = [p for p in (getattr(args, n, None) for n in getattr(args, "inputs", ())) if p is not None]
    for name, kind in getattr(args, "outputs", {}).items():
        flag = "--" + name.replace("_", "-")
        value = getattr(args, name, None)
        (check_folder if kind == "folder" else check_writable)(value, flag)
        for given in inputs if kind == "file" and value is not None else ():
            with contextlib.suppress(OSError):
                if os.path.samefile(value, given):
                    raise UsageError(f"{flag} {value}: is the input {given} itself (it would be written over)")


def parse_assignments(items: Iterable[str], what: str) -> dict[str, str]:
    """Split ``NAME=VALUE`` strings into a dict, with a one-line error for a malformed one."""
    out: dict[str, str] = {}
    for item in items or ():
        name, sep, value = item.partition("=")
        if not sep or not name.strip():
            raise UsageError(f"{what} expects NAME=VALUE, got {item!r}")
        out[name.strip()] = value.strip()
    return out


def node_main(prog: str, parser: argparse.ArgumentParser, run: Callable[[argparse.Namespace], int],
              argv: list[str] | None = None) -> int:
    """A node's entry point: parse ``argv`` with ``parser`` (which has ``-v/--verbose`` and
    ``--rt-priority``), log at INFO or WARNING with the node's name, then, under :func:`run_main`,
    install the signal handlers, take the real-time priority asked for and ``run(args)``."""
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, format=f"{prog}: %(message)s")

    def body() -> int:
        install_signal_handlers()
        if args.rt_priority is not None:
            set_rt_priority(prog, args.rt_priority)
        return run(args)
    return run_main(prog, body)


def run_main(prog: str, body: Callable[[], int]) -> int:
    """Run a CLI body: known errors become one line on stderr and exit code 1, signals exit 0."""
    from dbc import DbcError

    try:
        return body()
    except Terminate:
        return 0
    except (UsageError, DbcError) as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 1
    except OSError as exc:                    # (results.json, sweep.json, ... on a full disk)
        if not getattr(exc, "written_by_write_file", False):
            raise
        print(f"{prog}: error: cannot write {exc.filename}: {exc.strerror or exc}", file=sys.stderr)
        return 1
