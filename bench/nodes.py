"""The ECU and the plant as OS processes, each running its command line's own ``main(ARGS)``.

A fresh ``python -m ecu ARGS`` spends about 0.6 s of CPU importing numba, scipy, python-can and
cantools before it reads its first argument, and the default experiment starts 28 nodes. Here
they are forked from one server process that has imported both nodes' modules and loaded their
compiled kernels once: ``python -c 'import bench.nodes; bench.nodes.serve()'``, started by the
first :class:`Node` of this process, single-threaded, doing nothing but fork on request and
report each child's exit. Its objects are frozen (``gc.freeze``) before it forks: a child's
garbage collections then never write to the pages it shares with the server, which would copy
them, a stall a realtime node would feel.

A child is what ``python -m NODE ARGS`` is: the same ``__main__`` module (python-can's MF4
support deferred), the same ``main(ARGS)``, the interpreter's own exit (its exit code, a
traceback, death by SIGINT after an unhandled Ctrl-C; atexit and the shutdown of its threads and
worker processes), stdin and stdout on /dev/null, stderr written to a file. It has the caller's
working directory, environment, umask, CPU affinity, niceness and resource limits as they are
when it starts. What it has of the server instead: the modules as the server imported them (an
edit of the sources reaches the nodes of a later process), what is read at import or at the
interpreter's start (numba's ``NUMBA_*``, ``PYTHONHASHSEED``: one hash seed for the nodes of one
caller), and its command line in ``ps`` (the server's; its process name, ``ps -o comm``, ``top``
and ``pkill ecu``, is the node's). A Ctrl-C to the terminal's process
group reaches every node; the server blocks it (a node unblocks it once its handler is set, and
one sent meanwhile is delivered then) and ends when its caller does (its pipe closed, or the
caller's exit seen by a pidfd), stopping the nodes still running (SIGTERM, then SIGKILL 10 s
later): a caller killed leaves no node behind.

The protocol, one JSON object a line: requests ``{"id", "name", "argv", "stderr", "env", "cwd",
"umask", "cpus", "nice", "rlimits"}`` on the server's stdin; answers ``{"id", "pid"}`` once
forked and ``{"pid", "status"}`` at each child's exit (``status`` as subprocess's return codes:
-N after signal N) on its stdout.
"""
from __future__ import annotations

import contextlib
import ctypes
import functools
import gc
import importlib
import itertools
import json
import os
import resource
import selectors
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import NoReturn

#: The command behind each node: what ``python -m NAME`` runs.
ENTRY = {"ecu": "ecu.__main__", "plant": "plant.__main__"}


# -- the server ----------------------------------------------------------------------------------

def _preload() -> None:
    """What each node's start would otherwise do again: import the modules its command imports
    only once its arguments are checked, and load numba's compiled kernels from the disk cache
    (a one-line notice on stderr if one has to be compiled)."""
    for module in (*ENTRY.values(), "dbc.recorder", "ecu.node", "plant.node"):
        importlib.import_module(module)
    from ecu import estimation
    from plant.node import compile_kernels
    from plant.params import ThrottleParams

    estimation.warm_up("bench.nodes")
    compile_kernels(ThrottleParams())


def serve() -> None:
    """The fork server's loop (its own process: see the module docstring)."""
    # a Ctrl-C ends the caller, whose exit ends us; blocked, not ignored: a child unblocks it
    # once its handler is in place, and one sent to it meanwhile is delivered then
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    # a SIGTERM to the process group (a CI job's time-out) reaches the caller and the nodes, which
    # stop; the server stays to report their exits and, once the caller is gone, stop the rest
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    gc.disable()                 # (no freed holes in the pages the children will share)
    _preload()
    gc.freeze()                  # a child's collections then never write to these objects' pages
    wake_r, wake_w = os.pipe()
    os.set_blocking(wake_w, False)
    signal.set_wakeup_fd(wake_w)
    signal.signal(signal.SIGCHLD, lambda *_: None)    # (the wake-up byte is what counts)
    sel = selectors.DefaultSelector()
    sel.register(sys.stdin.buffer.raw, selectors.EVENT_READ)
    sel.register(wake_r, selectors.EVENT_READ)
    # the caller itself watched too: a process it forked after starting us (a fork-context pool)
    # holds our pipes' other ends, and then its death closes neither
    caller, caller_fd = os.getppid(), None
    with contextlib.suppress(AttributeError, OSError):
        caller_fd = os.pidfd_open(caller)
        sel.register(caller_fd, selectors.EVENT_READ)
    live: set[int] = set()                             # the children not yet reaped
    try:
        _serve(sel, wake_r, wake_w, caller, caller_fd, live)
    except BrokenPipeError:                            # an answer to a caller that is gone
        pass
    _stop_children(live)


def _serve(sel, wake_r: int, wake_w: int, caller: int, caller_fd: int | None, live: set[int]) -> None:
    """Fork on each request and report each exit, until the caller is gone: its input closed,
    its exit seen (the pidfd, or the parent changed), or (BrokenPipeError) its output closed."""
    pending = b""
    while True:
        events = sel.select(None if caller_fd is not None else 1.0)
        if caller_fd is None and os.getppid() != caller:
            return                                     # (no pidfd: the parent's change seen)
        for key, _ in events:
            if key.fileobj == caller_fd:               # the caller has exited
                return
            if key.fileobj == wake_r:
                os.read(wake_r, 512)
                for pid, code in _reap():
                    live.discard(pid)
                    _answer({"pid": pid, "status": code})
                continue
            chunk = os.read(sys.stdin.fileno(), 65536)
            if not chunk:                              # its input closed
                return
            *lines, pending = (pending + chunk).split(b"\n")
            for line in lines:
                req = json.loads(line)
                pid = os.fork()
                if pid == 0:
                    sel.close()
                    for fd in (wake_r, wake_w, caller_fd):
                        if fd is not None:
                            os.close(fd)
                    _child(req)                        # (never returns)
                live.add(pid)
                _answer({"id": req["id"], "pid": pid})


def _answer(obj: dict) -> None:
    sys.stdout.write(json.dumps(obj) + "\n")
    sys.stdout.flush()


def _reap() -> list[tuple[int, int]]:
    """The children that have exited since the last call: (pid, exit code) each."""
    done = []
    while True:
        try:
            pid, status = os.waitpid(-1, os.WNOHANG)
        except ChildProcessError:
            return done
        if pid == 0:
            return done
        done.append((pid, os.waitstatus_to_exitcode(status)))


def _stop_children(live: set[int], grace_s: float = 10.0) -> None:
    """The caller is gone (its exit, a SIGTERM it did not handle, SIGKILL) and with it whoever
    would stop the nodes it started: each one still running gets SIGTERM, its clean stop (its
    log flushed, its summary written), and SIGKILL after ``grace_s``, as :meth:`Node.stop`."""
    for sig, wait_s in ((signal.SIGTERM, grace_s), (signal.SIGKILL, grace_s)):
        for pid in live:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, sig)
        deadline = time.monotonic() + wait_s
        while live and time.monotonic() < deadline:
            live -= {pid for pid, _ in _reap()}
            time.sleep(0.01)
        if not live:
            return


def _child(req: dict) -> NoReturn:
    """In the forked child: the caller's process state and the redirections, then the node's
    main(argv) and the interpreter's own exit, as at the end of ``python -m NODE``: SystemExit's
    code, a traceback and 1, a KeyboardInterrupt's death by SIGINT; atexit and the threads' and
    worker processes' shutdown (an ECU's builder worker)."""
    gc.enable()
    signal.set_wakeup_fd(-1)
    signal.signal(signal.SIGCHLD, signal.SIG_DFL)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    for fd, path, flags in ((0, os.devnull, os.O_RDONLY), (1, os.devnull, os.O_WRONLY),
                            (2, req["stderr"], os.O_WRONLY | os.O_APPEND)):
        new = os.open(path, flags)
        os.dup2(new, fd)
        os.close(new)
    os.environ.clear()
    os.environ.update(req["env"])
    os.chdir(req["cwd"])
    os.umask(req["umask"])
    for apply in (lambda: os.sched_setaffinity(0, req["cpus"]),
                  lambda: os.setpriority(os.PRIO_PROCESS, 0, req["nice"]),
                  *(functools.partial(resource.setrlimit, getattr(resource, name), tuple(limits))
                    for name, limits in req["rlimits"].items())):
        with contextlib.suppress(OSError, ValueError):     # (what this process may not raise again)
            apply()
    sys.argv = [req["name"], *req["argv"]]
    with contextlib.suppress(OSError, AttributeError):    # its name in ps -o comm, top, pkill NAME
        ctypes.CDLL(None, use_errno=True).prctl(15, req["name"].encode(), 0, 0, 0)    # PR_SET_NAME
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})   # (a Ctrl-C since the fork lands now)
    raise SystemExit(importlib.import_module(ENTRY[req["name"]]).main(req["argv"]))


def _process_state() -> dict:
    """What a child inherits from its parent besides the environment and the working directory:
    umask (dbc.cli.current_umask), CPU affinity, niceness and resource limits."""
    from dbc.cli import current_umask

    return {"umask": current_umask(), "cpus": sorted(os.sched_getaffinity(0)), "nice": os.getpriority(os.PRIO_PROCESS, 0),
            "rlimits": {name: resource.getrlimit(getattr(resource, name))
                        for name in dir(resource) if name.startswith("RLIMIT_")}}


# -- the caller's side ---------------------------------------------------------------------------

class _Server:
    """The fork server as seen from here: requests out, pids and exit codes in (a reader thread)."""

    _lock = threading.Lock()
    _instance: "_Server | None" = None

    def __init__(self):
        root = str(Path(__file__).resolve().parents[1])      # this checkout's bench, ecu and plant
        self.proc = subprocess.Popen([sys.executable, "-c", f"import sys; sys.path.insert(0, {root!r}); "
                                      "import bench.nodes; bench.nodes.serve()"],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE)
        self._ids = itertools.count()
        self._cond = threading.Condition()
        self._pids: dict[int, int] = {}              # request id -> pid
        self._status: dict[int, int] = {}            # pid -> exit code
        self.running: set[int] = set()               # the pids started that have not exited
        threading.Thread(target=self._read, name="node-server", daemon=True).start()

    @classmethod
    def get(cls) -> "_Server":
        with cls._lock:
            if cls._instance is None or cls._instance.proc.poll() is not None:
                cls._instance = cls()
            return cls._instance

    def _read(self) -> None:
        for line in self.proc.stdout:
            msg = json.loads(line)
            with self._cond:
                if "id" in msg:
                    self._pids[msg["id"]] = msg["pid"]
                    self._status.pop(msg["pid"], None)   # an earlier process's, with the same pid
                    self.running.add(msg["pid"])
                else:
                    self._status[msg["pid"]] = msg["status"]
                    self.running.discard(msg["pid"])
                self._cond.notify_all()
        self.proc.wait()                              # the server is gone (its output closes
        with self._cond:                              # a moment before it can be reaped)
            self.running.clear()                      # (their exits unknown: no pid kept to signal)
            self._cond.notify_all()

    def start(self, name: str, argv: list[str], stderr: Path) -> int:
        with self._cond:
            rid = next(self._ids)
            self.proc.stdin.write((json.dumps({"id": rid, "name": name, "argv": argv, "stderr": str(stderr),
                                               "env": dict(os.environ), "cwd": os.getcwd(),
                                               **_process_state()}) + "\n").encode())
            self.proc.stdin.flush()
            # (the first waits for the server's imports: seconds, or minutes on a cold numba cache)
            if not self._cond.wait_for(lambda: rid in self._pids or self.proc.poll() is not None, 900.0) \
                    or rid not in self._pids:
                raise RuntimeError(f"the node server (bench.nodes) did not start {name}")
            return self._pids.pop(rid)

    def wait(self, pid: int, timeout_s: float | None) -> int | None:
        with self._cond:
            self._cond.wait_for(lambda: pid in self._status or self.proc.poll() is not None, timeout_s)
            if pid not in self._status and self.proc.poll() is not None:
                raise RuntimeError(f"the node server (bench.nodes) exited ({self.proc.returncode}): "
                                   f"process {pid}'s exit is unknown")
            return self._status.get(pid)


_started = threading.local()          # .pids: where this thread's nodes are noted (started_into)


@contextlib.contextmanager
def started_into(pids: set[int]):
    """Note in ``pids`` the pid of every node this thread starts within the block (a pool's
    runs: :func:`stop` can then end exactly those)."""
    outer = getattr(_started, "pids", None)
    _started.pids = pids
    try:
        yield pids
    finally:
        _started.pids = outer


def stop(pids: set[int]) -> None:
    """SIGTERM, their clean stop, to those of ``pids`` (nodes of this process) that still run:
    the caller ending on a signal the nodes did not get (etc-bench's SIGTERM). It does not wait:
    whoever started a node stops and waits for it (:meth:`Node.stop`, with its SIGKILL)."""
    server = _Server._instance
    if server is None:
        return
    candidates = list(pids)                  # (a copy: the pool's threads may add to it meanwhile)
    with server._cond:
        running = [pid for pid in candidates if pid in server.running]
    for pid in running:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGTERM)


class Node:
    """One node process: ``Node("plant", ARGS, stderr_path)`` runs ``plant ARGS``. Its
    ``returncode`` is as subprocess.Popen's: None while it runs, -N after signal N."""

    def __init__(self, name: str, argv: list[str], stderr_path: str | Path):
        if name not in ENTRY:
            raise ValueError(f"no node {name!r}: {', '.join(ENTRY)}")
        self.name, self.stderr_path = name, Path(stderr_path).resolve()
        self.stderr_path.write_bytes(b"")         # (nothing of an earlier node's read as this one's)
        self._stderr: str | None = None
        self._server = _Server.get()
        self.pid = self._server.start(name, list(argv), self.stderr_path)
        noted = getattr(_started, "pids", None)
        if noted is not None:
            noted.add(self.pid)

    @property
    def returncode(self) -> int | None:
        """The exit code; None while it runs, or if the server is gone before it was told."""
        try:
            return self._server.wait(self.pid, 0)
        except RuntimeError:
            return None

    def wait(self, timeout_s: float | None = None) -> int | None:
        """Wait up to ``timeout_s`` for the exit; the return code, or None if it still runs.
        RuntimeError if the server is gone and with it the news of the exit."""
        return self._server.wait(self.pid, timeout_s)

    def _gone(self, timeout_s: float) -> bool:
        """Whether it has exited, waiting up to ``timeout_s``; with the server lost (the node is
        then init's child), whether its pid is gone."""
        try:
            return self.wait(timeout_s) is not None
        except RuntimeError:
            deadline = time.monotonic() + timeout_s
            while True:
                try:
                    os.kill(self.pid, 0)
                except ProcessLookupError:
                    return True
                if time.monotonic() >= deadline:
                    return False
                time.sleep(0.01)

    def stop(self, grace_s: float = 10.0) -> int | None:
        """SIGTERM (a node's clean stop: it prints its summary), SIGKILL after ``grace_s``; the
        exit code (None if unknown: the server is gone)."""
        for sig, wait_s in ((signal.SIGTERM, grace_s), (signal.SIGKILL, 10.0)):
            if self._gone(0):
                break
            with contextlib.suppress(ProcessLookupError):     # gone, its exit not read yet
                os.kill(self.pid, sig)
            if self._gone(wait_s):
                break
        return self.returncode

    def stderr(self) -> str:
        """What it has written on stderr so far; once it has exited, kept (the file may go)."""
        if self._stderr is not None:
            return self._stderr
        text = self.stderr_path.read_text(encoding="utf-8", errors="replace")
        if self.returncode is not None:
            self._stderr = text
        return text

    def first_line(self, timeout_s: float, skip: str = "") -> str:
        """The first whole stderr line that does not contain ``skip`` (when given), or "" at the
        exit or after ``timeout_s`` without one. (A line at the exit needs no newline.)"""
        deadline = time.monotonic() + timeout_s
        with open(self.stderr_path, "rb") as fh:
            pending = b""
            while True:
                exited = self.returncode is not None           # (then what follows is all there is)
                *whole, pending = (pending + fh.read()).split(b"\n")
                lines = [raw + b"\n" for raw in whole] + ([pending] if exited else [])
                for raw in lines:
                    line = raw.decode("utf-8", errors="replace")
                    if line.strip() and not (skip and skip in line):
                        return line
                if exited or time.monotonic() > deadline:
                    return ""
                time.sleep(0.002)
