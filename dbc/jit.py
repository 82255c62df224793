"""How the per-step maths is compiled: one decorator, a stale-cache check, a notice.

Shared by both nodes (the one thing besides the bus contract that ecu and plant have in
common): the maths of the throttle body (plant/body.py) and of its sensors (plant/sensors.py,
with the transfer functions and the ADC of dbc/transfer.py), and the ECU's estimators
(ecu/estimation), are written once, as plain functions over floats and 1-element numpy
structured arrays (named fields), and numba compiles them: nopython, no fast-math, so the IEEE
operations run in the source's order and a compiled call gives exactly what CPython gives on
the same functions. The nodes call the compiled kernels through thin wrappers (the cost per
tick, compiled and not, is in docs/kernels.md); the sweeps' compiled closed loop
(bench/fastpath.py) calls the same kernels. ``NUMBA_DISABLE_JIT=1`` runs it all as plain Python.

Kernels are cached on disk (``cache=True``). numba checks only a kernel's own source file, so a
kernel that calls a function of another file (the sensors call dbc.transfer's ADC) would keep
its old code when only that file changes, and its key leaves out the compile options set here:
:func:`drop_stale` fingerprints the sources a set of kernels take code from, and this file, and
empties their cache when one has changed. :func:`compile_notice`
prints one line while numba really compiles (a cold or dropped cache), nothing when every
kernel comes from the cache.
"""

from __future__ import annotations

import contextlib
import hashlib
import sys
from collections.abc import Callable, Iterable, Iterator, Sequence
from pathlib import Path
from typing import TextIO

from numba import njit
from numba.core import event

__all__ = ["kernel", "inner", "drop_stale", "warm", "compile_notice"]


def kernel(fn: Callable) -> Callable:
    """``fn`` compiled (numba nopython, IEEE arithmetic, cached on disk); ``.py_func`` is ``fn``."""
    return njit(cache=True)(fn)


def inner(fn: Callable) -> Callable:
    """A function of another module (dbc.transfer) compiled for use inside kernels only: not
    cached on its own (its code is linked into each caller's cache); ``fn`` itself is unchanged
    for its Python callers."""
    return njit(cache=False)(fn)


def drop_stale(kernels: Sequence, sources: Sequence[str], name: str) -> None:
    """Empty the disk cache of ``kernels`` when the files ``sources`` (every file they take code
    or constants from) or this one (the compile options, which numba's cache key leaves out)
    differ from those they were compiled from; ``name`` names the stamp."""
    path = getattr(getattr(kernels[0], "_cache", None), "_cache_path", None)
    if path is None:                     # NUMBA_DISABLE_JIT: plain functions, nothing cached
        return
    h = hashlib.sha256()
    for source in (*sources, __file__):
        h.update(Path(source).read_bytes())
    current = h.hexdigest()
    stamp = Path(path) / f"{name}.kernels.sha256"
    try:
        if stamp.exists() and stamp.read_text().strip() == current:
            return
        for fn in kernels:
            fn._cache.flush()
        stamp.parent.mkdir(parents=True, exist_ok=True)
        stamp.write_text(current + "\n")
    except OSError:
        pass                             # a read-only cache: numba compiles in memory


def warm(kernels: Iterable, exercise: Callable[[], object]) -> None:
    """Call ``exercise``, which calls the kernels ``kernels`` (so that numba loads or compiles
    them now, not on the bus). numba raises from a call whose on-disk cache it cannot read (an
    index cut short by a full disk or a writer killed mid-write, or written by another numba);
    the cache of ``kernels`` is then emptied and ``exercise`` called once more, which compiles
    them afresh. A second failure is a real one and propagates."""
    try:
        exercise()
    except Exception:
        for fn in kernels:
            cache = getattr(fn, "_cache", None)
            if cache is not None:
                cache.flush()
        exercise()


@contextlib.contextmanager
def compile_notice(message: str, file: TextIO | None = None) -> Iterator[None]:
    """Within the block, print ``message`` (one line) when numba starts compiling a function,
    once; nothing if every kernel called comes from numba's disk cache."""
    with event.install_listener("numba:compile", _Notice(message, file)):
        yield


class _Notice(event.Listener):
    """Prints one line at the first numba compile it hears of (numba fires "numba:compile"
    only after a cache miss)."""

    def __init__(self, message: str, file: TextIO | None) -> None:
        self.message, self.file, self.told = message, file, False

    def on_start(self, ev: event.Event) -> None:
        if not self.told:
            self.told = True
            print(self.message, file=sys.stderr if self.file is None else self.file, flush=True)

    def on_end(self, ev: event.Event) -> None:
        pass
