"""Process pools that end with their caller: a Ctrl-C or etc-bench's SIGTERM leaves one at once.

``concurrent.futures.ProcessPoolExecutor``'s own exit waits for every task submitted, so an
exception that leaves its ``with`` block (a SIGTERM to etc-bench alone, which its workers do not
get) ran the whole sweep or every running Nelder-Mead search first and then threw their results
away. :func:`process_pool` cancels the queued tasks and ends the workers instead.

A signal handler's exception can land anywhere, also in the middle of ``submit`` forking a
worker, after the fork and before the pool has recorded the child: that worker would be known
to no one, and the pool's shutdown would wait for its task. So etc-bench's SIGTERM handler asks
:func:`defer` first: while a pool of this module submits, the exception waits until ``submit``
returns.
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Iterator
from concurrent.futures import Future, ProcessPoolExecutor

_submitting = 0                        # the main thread's submit() calls under way
_deferred: list[BaseException] = []    # what a signal handler raised meanwhile


def defer(exc: BaseException) -> bool:
    """For a signal handler (which runs in the main thread): True if the main thread is inside a
    pool's submit (forking workers) now; ``exc`` is then raised as soon as that has returned."""
    if _submitting:
        _deferred.append(exc)
        return True
    return False


class _Pool(ProcessPoolExecutor):
    def submit(self, fn, /, *args, **kwargs) -> Future:
        global _submitting
        if threading.current_thread() is not threading.main_thread():   # (signals go to the main
            return super().submit(fn, *args, **kwargs)                   # thread: only its count)
        _submitting += 1
        try:
            return super().submit(fn, *args, **kwargs)
        finally:
            _submitting -= 1
            if _deferred and not _submitting:
                raise _deferred.pop()


@contextlib.contextmanager
def process_pool(jobs: int, mp_context=None) -> Iterator[ProcessPoolExecutor]:
    """``with ProcessPoolExecutor(max_workers=max(1, jobs), mp_context=mp_context) as pool``,
    but left by an exception, the tasks not started are cancelled and the workers get SIGTERM,
    then the pool is shut down and the exception goes on."""
    pool = _Pool(max_workers=max(1, jobs), mp_context=mp_context)
    try:
        yield pool
    except BaseException:
        workers = list((getattr(pool, "_processes", None) or {}).values())   # (shutdown drops it)
        pool.shutdown(wait=False, cancel_futures=True)
        for proc in workers:
            with contextlib.suppress(OSError, ValueError, AttributeError):
                proc.terminate()                       # (multiprocessing's: SIGTERM)
        pool.shutdown(wait=True)
        raise
    pool.shutdown(wait=True)
