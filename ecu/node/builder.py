"""Controllers built off the control loop, in a worker process.

A calibration write that changes a controller's structure (a fuzzy set, a filter setting, a
calibration page switch) needs a new controller, and building one costs what starting the ECU
costs (the fuzzy gain map is a large numpy computation). :class:`ControllerBuilder` builds it
in one worker process, one build at a time (of one controller, or of the running one and the
one standing by, from one calibration), so the node goes on answering ETC_TPS frames with
the old controller meanwhile and picks the new one up, unpickled, when
:meth:`ControllerBuilder.done` says so.

Why a process and not a thread: a thread shares the interpreter's lock with the control loop,
and a build holds it through whole C calls (LAPACK calls without GIL release behind the
filters' steady-state gains, the garbage collector in a large heap); in a thread the build
still stalled the realtime loop (README, "XCP", "Measured"). A process shares nothing.

The worker is spawned (a fresh interpreter, not a copy of the node's heap) at
:meth:`ControllerBuilder.start`, which the ECU node calls when an XCP master connects (the worker's
imports take a while, so it starts before the first calibration write that needs it, not at every
start of an ECU that no tool may ever calibrate: a second interpreter importing the ECU would
double the CPU of every start), or at the first build. It inherits, from the moment it exists, one BLAS thread (the
matrices are tiny: OpenBLAS's thread pool only costs time on a loaded host) and, under a
real-time policy (``ecu --rt-priority N``: SCHED_FIFO), one priority below the node (a normal
process below priority 2): the node and the plant preempt it whenever they have work, and
normal processes wait for it. It ignores SIGINT: the node ends it.
"""

from __future__ import annotations

import contextlib
import gc
import multiprocessing
import os
import signal
from concurrent.futures import Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import Callable, Iterator

from ecu.calibration import Calibration
from ecu.control.base import Controller
from ecu.control.registry import make

Build = Callable[[str, Calibration, float], Controller]

#: The worker's environment: one thread for every BLAS the wheels may bring.
WORKER_ENV = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


class ControllerBuilder:
    """Builds ``build(name, cal, dt)`` (default :func:`ecu.control.registry.make`; a picklable,
    module-level function) in the worker process; the controller comes back pickled."""

    def __init__(self, build: Build = make):
        self.build = build
        self._executor: ProcessPoolExecutor | None = None
        self._future: Future | None = None

    def __deepcopy__(self, memo) -> "ControllerBuilder":
        return ControllerBuilder(self.build)  # a copy of an ECU builds on its own, nothing under way

    def start(self) -> None:
        """Start the worker process now (it spawns at its first task, and imports the ECU),
        so that the first build does not wait for it."""
        if self._executor is None:
            with _spawning():                 # multiprocessing's resource tracker starts here too
                self._executor = ProcessPoolExecutor(
                    max_workers=1, mp_context=multiprocessing.get_context("spawn"),
                    initializer=signal.signal, initargs=(signal.SIGINT, signal.SIG_IGN))
                self._executor.submit(_warm)

    @property
    def busy(self) -> bool:
        """A build was submitted and its result not yet taken."""
        return self._future is not None

    def submit(self, names: tuple[str, ...], cal: Calibration, dt: float) -> None:
        """Build the controllers ``names`` from ``cal``, in this order, in one task."""
        if self._future is not None:
            raise RuntimeError("a controller build is already under way")
        task = (_build_each, self.build, tuple(names), cal, dt)
        self.start()
        try:
            self._future = self._executor.submit(*task)
        except BrokenProcessPool:             # the worker died: a new one for this build
            self._executor = None
            self.start()
            self._future = self._executor.submit(*task)

    def done(self, timeout_s: float | None = 0.0) -> bool:
        """Whether the build has ended (waiting up to ``timeout_s``; None: until it does)."""
        if self._future is None:
            return False
        if timeout_s == 0.0:
            return self._future.done()
        return bool(wait([self._future], timeout_s).done)

    def result(self) -> tuple[Controller, ...]:
        """The controllers of an ended build, in the order of ``names`` (raises what a build
        raised, or BrokenProcessPool if the worker died); the builder is free again."""
        future, self._future = self._future, None
        if future is None or not future.done():
            raise RuntimeError("no ended controller build")
        try:
            return future.result()
        except BrokenProcessPool:
            self._executor = None             # the next build starts a new worker
            raise

    def cancel(self) -> None:
        """Forget the build under way: its controller, when it ends, is never used."""
        self._future = None

    def close(self) -> None:
        """End the worker process (a build under way is abandoned)."""
        self._future = None
        if self._executor is not None:
            self._executor.shutdown(wait=False, cancel_futures=True)
            self._executor = None


def _build_each(build: Build, names: tuple[str, ...], cal: Calibration, dt: float) -> tuple[Controller, ...]:
    return tuple(build(name, cal, dt) for name in names)


def _warm() -> None:
    """The worker's first task: unpickling it imported this module, hence the controllers. Their
    objects are then frozen (gc.freeze): the worker's collections never walk them again, nor
    does its interpreter's last one, which otherwise held up the ECU's exit by 0.5-0.7 s (the
    ECU waits for its worker); the builds' own objects are collected as ever."""
    gc.freeze()


_REALTIME = tuple(getattr(os, name) for name in ("SCHED_FIFO", "SCHED_RR") if hasattr(os, name))


@contextlib.contextmanager
def _spawning() -> Iterator[None]:
    """What a process spawned meanwhile inherits: :data:`WORKER_ENV`, and the calling thread's
    real-time priority minus one (a normal process below 2); both restored after."""
    saved_env = {name: os.environ.get(name) for name in WORKER_ENV}
    os.environ.update(WORKER_ENV)
    try:
        policy, priority = os.sched_getscheduler(0), os.sched_getparam(0).sched_priority
    except (AttributeError, OSError):
        policy = priority = None
    lowered = False
    if policy in _REALTIME:
        try:
            if priority > 1:
                os.sched_setscheduler(0, policy, os.sched_param(priority - 1))
            else:
                os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
            lowered = True
        except OSError:
            pass
    try:
        yield
    finally:
        if lowered:
            os.sched_setscheduler(0, policy, os.sched_param(priority))
        for name, value in saved_env.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value
