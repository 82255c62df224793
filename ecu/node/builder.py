"""Controllers built off the control thread.

A calibration write that changes a controller's structure (a fuzzy set, a filter setting, a
calibration page switch) needs a new controller, and building one costs what starting the ECU
costs: the fuzzy gain map alone is 0.1-0.3 s of numpy. :class:`ControllerBuilder` builds it
in one worker thread (started at the first build, one build at a time), so the node's thread
goes on answering ETC_TPS frames with the old controller meanwhile and picks the new one up
when :meth:`ControllerBuilder.done` says so.

numpy releases the GIL in its loops; the build's Python-level code holds it. While a build
runs, the interpreter's switch interval (how long a thread that wants the GIL waits before
asking the holder to drop it, 5 ms by default) is lowered to :data:`SWITCH_INTERVAL_S`, so a
control step waits at most about that long for the GIL; it is restored when the last build has
ended. The worker inherits the node's scheduling (``ecu --rt-priority``: SCHED_FIFO), so on a
loaded host it is not preempted while it holds the GIL.
"""

from __future__ import annotations

import sys
import threading
from concurrent.futures import Future, ThreadPoolExecutor, wait
from typing import Callable

from ecu.calibration import Calibration
from ecu.control.base import Controller
from ecu.control.registry import make

#: The switch interval while a build runs (s).
SWITCH_INTERVAL_S = 0.0005

Build = Callable[[str, Calibration, float], Controller]


class ControllerBuilder:
    """Builds ``build(name, cal, dt)`` (default :func:`ecu.control.registry.make`) in a worker
    thread. ``cal`` must be the builder's own copy: the build reads it while the caller runs on."""

    def __init__(self, build: Build = make):
        self.build = build
        self._executor: ThreadPoolExecutor | None = None
        self._future: Future | None = None
        self._lock = threading.Lock()
        self._running = 0                     # builds not yet ended (cancelled ones included)
        self._saved_interval: float | None = None

    def __deepcopy__(self, memo) -> "ControllerBuilder":
        return ControllerBuilder(self.build)  # a copy of an ECU builds on its own, nothing under way

    @property
    def busy(self) -> bool:
        """A build was submitted and its result not yet taken."""
        return self._future is not None

    def submit(self, name: str, cal: Calibration, dt: float) -> None:
        if self._future is not None:
            raise RuntimeError("a controller build is already under way")
        if self._executor is None:
            self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="ecu-build")
        with self._lock:
            if self._running == 0:
                self._saved_interval = sys.getswitchinterval()
                sys.setswitchinterval(min(self._saved_interval, SWITCH_INTERVAL_S))
            self._running += 1
        self._future = self._executor.submit(self.build, name, cal, dt)
        self._future.add_done_callback(self._ended)

    def _ended(self, _future: Future) -> None:
        with self._lock:
            self._running -= 1
            if self._running == 0 and self._saved_interval is not None:
                sys.setswitchinterval(self._saved_interval)
                self._saved_interval = None

    def done(self, timeout_s: float | None = 0.0) -> bool:
        """Whether the build has ended (waiting up to ``timeout_s``; None: until it does)."""
        if self._future is None:
            return False
        if timeout_s == 0.0:
            return self._future.done()
        return bool(wait([self._future], timeout_s).done)

    def result(self) -> Controller:
        """The built controller of an ended build (raises what the build raised); the builder
        is free again."""
        future, self._future = self._future, None
        if future is None or not future.done():
            raise RuntimeError("no ended controller build")
        return future.result()

    def cancel(self) -> None:
        """Forget the build under way: its controller, when it ends, is never used."""
        self._future = None
