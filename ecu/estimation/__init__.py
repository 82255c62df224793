"""The estimators' per-step maths, written once: numba kernels over plain data.

- :mod:`ecu.estimation.kf_kernels`: the standard Kalman filter of ``kf-stbc`` (predict with the
  applied voltage, update in Joseph form), on the 2 x 2 model of Eq. 9;
- :mod:`ecu.estimation.klf_kernels`: the Kalman-like filter of ``sbcklf`` (paper section 3.1,
  Eqs. 10-14): the chain's kernel, the window that follows the estimate, phi, the prediction,
  the Joseph update, the projection onto probability vectors, the velocity tracker, and the
  model-aided input of ``sbcklf-ma``.

The node's filters (:class:`ecu.estimation.kalman.StandardKalmanFilter`, :class:`ecu.estimation.klf.KalmanLikeFilter`)
are thin wrappers that call these kernels, and the compiled controller step of the sweeps
(ecu/fast.py) calls the same functions, so node and sweep agree bit for bit by construction.

Data: scalar constants and scalar state are one-element numpy structured arrays with named
fields (:func:`record`; inside a kernel ``k = c[0]; k.R``, from Python :func:`fields`); vectors
and matrices are float arrays with filterpy's names (``x``, ``P``, ``F``, ``Q``, ``K``, ``G``,
...). A compiled kernel unboxes a plain structured array an order of magnitude faster than an
``np.recarray`` (docs/kernels.md measures both), so :func:`record` gives the plain array, or the
recarray view (whose elements have attribute access in plain Python) when numba's JIT is
disabled (``NUMBA_DISABLE_JIT=1``).
The constants are built from the filters' configurations (ecu/estimation/kalman.py, ecu/estimation/klf.py), never read
off another object.

Compilation: every entry point is ``njit(cache=True)``. :func:`warm_up` compiles (or loads from
numba's on-disk cache) every entry point the node calls; the ECU calls it before it opens the
bus. With a cold cache it prints one line to stderr while it compiles; with a warm one, nothing.
"""

from __future__ import annotations

import time

import numba
import numpy as np

from dbc.jit import compile_notice, drop_stale, warm

__all__ = ["record", "fields", "warm_up", "COMPILE_NOTICE"]

#: The one line a cold start prints (after "PROG: "), before the node's banner.
COMPILE_NOTICE = "compiling the estimator and control kernels (numba, once; cached for the next start)"


def record(dtype: np.dtype) -> np.ndarray:
    """A zeroed one-element structured array of ``dtype``: the kernels' argument (a recarray
    view when numba's JIT is disabled, for the kernels' attribute access in plain Python)."""
    a = np.zeros(1, dtype)
    return a.view(np.recarray) if numba.config.DISABLE_JIT else a


def fields(rec: np.ndarray) -> np.record:
    """The element of a :func:`record` with its fields as attributes (a view: writes go through)."""
    return rec.view(np.recarray)[0]


def warm_up(prog: str = "ecu") -> float:
    """Compile or load every estimator and control-law entry point the node calls
    (ecu.estimation, ecu.control); returns the seconds taken. One line on stderr when
    something is actually compiled (a cold cache), none otherwise."""
    from numba.core.registry import CPUDispatcher

    from ecu import numerics
    from ecu.control import kernels as control_kernels
    from ecu.estimation import kf_kernels, klf_kernels

    start = time.perf_counter()
    # numba's cache checks a kernel's own file only: a change to a shared helper (ecu/numerics)
    # or to another kernel module must recompile them all
    modules = (numerics, kf_kernels, klf_kernels, control_kernels)
    sources = [m.__file__ for m in modules]
    every = []
    for m in modules:
        kernels = [v for v in vars(m).values() if isinstance(v, CPUDispatcher)]
        if kernels:
            drop_stale(kernels, sources, m.__name__)
        every += kernels

    def exercise() -> None:
        kf_kernels.exercise()
        klf_kernels.exercise()
        control_kernels.exercise()

    with compile_notice(f"{prog}: {COMPILE_NOTICE}"):
        warm(every, exercise)
    return time.perf_counter() - start
