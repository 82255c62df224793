"""What the sweeps need of the plant beyond the node's kernels: a whole run's noise, drawn ahead.

The per-tick maths is the node's own: the body's :func:`plant.body.advance` and the sensors'
:func:`plant.sensors.tps_read` and :func:`plant.sensors.pedal_read` (kernels, dbc/jit.py),
which bench/fastpath.py's compiled closed loop calls tick by tick. What the closed loop cannot
do per tick is draw noise, so:

* :func:`noise_streams` draws the run's noise streams through the very stream objects,
  generators and block size the plant node uses (``NoiseStream`` / ``GaussMarkovStream`` on
  ``rng_for(seed, name)``, blocks of 4096; ``take`` hands out a whole run's draws at once), so
  the compiled run sees the same noise realisation number for number; the
  coloured Gauss-Markov term is added to the white common draw there, once per run, as the
  node adds it (``angle + (white + coloured)``), so the per-tick kernel is unchanged by it;
* :func:`pedal_series` reads the pedal at every pedal sample of a run (the ECU's target depends
  on those frames only, so bench computes it once per run).

No bus, no clock, no ECU: the closed loop lives in ``bench``.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from plant.noise import (GaussMarkovNoise, GaussMarkovStream, NoiseModel, NoiseStream, make_noise,
                         rng_for)
from plant.sensors import (DEFAULT_PEDAL_ELECTRICAL_RMS_V, DEFAULT_TPS_ELECTRICAL_RMS_DEG,
                           PEDAL_ELECTRICAL_STREAM, TPS_COLOURED_STREAM, TPS_COMMON_STREAM,
                           TPS_ELECTRICAL_STREAM, pedal_read)

__all__ = ["noise_streams", "pedal_series", "NOISE_BLOCK"]

#: Block size of the plant's noise streams (plant.sensors: NoiseStream(..., block=4096)).
NOISE_BLOCK = 4096


def noise_streams(seed: int, noise: NoiseModel, n_ticks: int, pedal_every: int,
                  tps_electrical_rms_deg: float = DEFAULT_TPS_ELECTRICAL_RMS_DEG,
                  pedal_electrical_rms_v: float = DEFAULT_PEDAL_ELECTRICAL_RMS_V,
                  coloured: GaussMarkovNoise | None = None
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The run's noise, as ``PlantSim(seed=seed)`` draws it over ``n_ticks`` ticks.

    Returns (common (n,), tps electrical (2n,), pedal electrical (2 m,)), m the pedal samples
    (every ``pedal_every`` ticks); per tick the TPS takes one common draw and two electrical
    draws (track 1, then track 2), per pedal sample two electrical draws (APP1, APP2). With
    ``coloured`` (a Gauss-Markov model of level > 0), its path on the stream
    :data:`~plant.sensors.TPS_COLOURED_STREAM` is added to the white common draws, element
    by element (TpsSensor.read's ``white + coloured``).
    """
    n_pedal = -(-n_ticks // pedal_every)
    common = NoiseStream(noise, rng_for(seed, TPS_COMMON_STREAM), NOISE_BLOCK).take(n_ticks)
    if coloured is not None and coloured.rms > 0.0:
        common = common + GaussMarkovStream(coloured, rng_for(seed, TPS_COLOURED_STREAM),
                                            NOISE_BLOCK).take(n_ticks)
    tps_el = NoiseStream(make_noise("gaussian", tps_electrical_rms_deg),
                         rng_for(seed, TPS_ELECTRICAL_STREAM), NOISE_BLOCK).take(2 * n_ticks)
    pedal_el = NoiseStream(make_noise("gaussian", float(pedal_electrical_rms_v)),
                           rng_for(seed, PEDAL_ELECTRICAL_STREAM), NOISE_BLOCK).take(2 * n_pedal)
    return common, tps_el, pedal_el


@njit(cache=False)
def pedal_series(pedal, pedal_el, app1, app2):
    """:func:`plant.sensors.pedal_read` at every pedal sample m: positions ``pedal[m]`` (0..1)
    with the draws ``pedal_el[2 m]`` (APP1) and ``pedal_el[2 m + 1]`` (APP2); fills app1, app2
    (volts)."""
    for m in range(pedal.shape[0]):
        app1[m], app2[m] = pedal_read(pedal[m], pedal_el[2 * m], pedal_el[2 * m + 1])
