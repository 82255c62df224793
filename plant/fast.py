"""Compiled twin of the plant body's per-tick maths, for sweeps of thousands of runs (numba).

The same arithmetic as the scalar code, statement for statement, so that a compiled run equals
the node code's run bit for bit (tests/test_sweep.py checks whole runs); the sensor reads are
the node's own kernels (:func:`plant.sensors.tps_read`, :func:`plant.sensors.pedal_read`):

* :func:`integrate` is :meth:`plant.body.ThrottleBody._integrate` (Moreau-Jean time-stepping,
  the set-valued friction, detent, stops and backlash decided by :func:`solve_valve`, which is
  :func:`plant.body._solve_valve`), with ``_step_constants`` computed in place;
* :func:`advance` is :meth:`~plant.body.ThrottleBody.advance` for the averaged bridge (the
  compiled path has no ``pwm_ripple``: :func:`body_constants` refuses it);
* :func:`pedal_series` is :func:`plant.sensors.pedal_read` at every pedal sample of a run;
* :func:`noise_streams` draws the run's noise streams with the very generators and block
  size the plant node uses (``rng_for(seed, name)``, ``NoiseStream`` / ``GaussMarkovStream``
  blocks of 4096), so the compiled run sees the same noise realisation number for number; the
  coloured Gauss-Markov term is added to the white common draw there, once per run, as the
  node adds it (``angle + (white + coloured)``), so the per-tick kernel is unchanged by it.

The body state is a float array ``[theta, omega, gap, nu]`` (rad, rad/s, rad, rad/s); the
constants a float array filled by :func:`body_constants` from a :class:`plant.params.ThrottleParams`
through a real :class:`~plant.body.ThrottleBody` (so the derived quantities, Eqs. 7-9, are the
scalar code's own numbers). No bus, no clock, no ECU: the closed loop lives in ``bench``.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from plant.body import ThrottleBody
from plant.noise import GaussMarkovNoise, NoiseModel, make_noise, rng_for
from plant.params import ThrottleParams
from plant.sensors import (DEFAULT_PEDAL_ELECTRICAL_RMS_V, DEFAULT_TPS_ELECTRICAL_RMS_DEG,
                           PEDAL_ELECTRICAL_STREAM, TPS_COLOURED_STREAM, TPS_COMMON_STREAM,
                           TPS_ELECTRICAL_STREAM, pedal_read)

__all__ = ["body_constants", "initial_state", "solve_valve", "integrate", "advance",
           "pedal_series", "noise_streams", "NOISE_BLOCK"]

# indices of the constants vector (body_constants)
(C_TH0, C_CLOSED, C_OPEN, C_G, C_J1, C_J2, C_B1M, C_BEMF, C_B2, C_TPV, C_E, C_DUTY_LIMIT,
 C_SUBSTEP, C_KSP, C_TD, C_FS, C_FB, C_TLH, C_SUPPLY) = range(19)
N_CONSTANTS = 19

#: Block size of the plant's noise streams (plant.sensors: NoiseStream(..., block=4096)).
NOISE_BLOCK = 4096


def body_constants(params: ThrottleParams) -> np.ndarray:
    """The constants :func:`integrate` needs, read off a real ThrottleBody built from ``params``."""
    if params.pwm_ripple:
        raise ValueError("the compiled plant integrates the averaged bridge only (pwm_ripple=False)")
    body = ThrottleBody(params)
    c = np.empty(N_CONSTANTS)
    c[C_TH0] = body._theta0
    c[C_CLOSED] = body._closed
    c[C_OPEN] = body._open
    c[C_G] = body._g
    c[C_J1] = body._J1
    c[C_J2] = body._J2
    c[C_B1M] = body._B1_mech
    c[C_BEMF] = body._B_emf
    c[C_B2] = body._B2
    c[C_TPV] = body._tpv
    c[C_E] = body._e
    c[C_DUTY_LIMIT] = body._duty_limit
    c[C_SUBSTEP] = body._substep
    c[C_KSP] = params.ksp
    c[C_TD] = params.airflow_torque_Nm
    c[C_FS] = params.Fs
    c[C_FB] = params.breakaway_Nm
    c[C_TLH] = params.TLH
    c[C_SUPPLY] = body.supply_V
    return c


def initial_state(params: ThrottleParams) -> np.ndarray:
    """[theta, omega, gap, nu] of a body at rest at theta0 with the motor centred (as ThrottleBody)."""
    body = ThrottleBody(params)
    return np.array([body._th, body._om, body._gap, body._nu])


@njit(cache=False)
def solve_valve(y, M, a, c, p, lo, hi):
    """plant.body._solve_valve: the unique w with M w + a Sgn(w) + c Sgn(w - p) + N_[lo,hi](w) ∋ y."""
    if p >= 0.0:
        p1, a1, p2, a2 = 0.0, a, p, c
    else:
        p1, a1, p2, a2 = p, c, 0.0, a
    t = y + a1 + a2
    if t <= M * p1:
        w = t / M
    elif y <= M * p1 + a1 - a2:
        w = p1
    else:
        t = y - a1 + a2
        if t <= M * p2:
            w = t / M
        elif y <= M * p2 + a1 + a2:
            w = p2
        else:
            w = (y - a1 - a2) / M
    if w <= lo:
        return lo
    if w >= hi:
        return hi
    return w


@njit(cache=False)
def integrate(s, c, volts, enabled, duration_s):
    """ThrottleBody._integrate: equal substeps at constant armature voltage; updates ``s``."""
    nsub = math.ceil(duration_s / c[C_SUBSTEP] - 1e-9)
    if nsub < 1:
        nsub = 1
    h = duration_s / nsub
    # ThrottleBody._step_constants(h, enabled)
    B1 = c[C_B1M] + (c[C_BEMF] if enabled else 0.0)
    M1 = c[C_J1] + h * B1
    M2 = c[C_J2] + h * c[C_B2]
    ih = 1.0 / h
    M = M1 + M2
    iM1 = 1.0 / M1
    hk = h * c[C_KSP]
    hTd = h * c[C_TD]
    aF = h * c[C_FS]
    aB = h * c[C_FB]
    aT = h * c[C_TLH]
    hTm = h * c[C_TPV] * volts if enabled else 0.0
    J1 = c[C_J1]
    J2 = c[C_J2]
    th0, thc, tho, g, e = c[C_TH0], c[C_CLOSED], c[C_OPEN], c[C_G], c[C_E]
    th, om, gap, nu = s[0], s[1], s[2], s[3]
    for _ in range(nsub):
        # free motor speed: M1 nu_f = J1 nu + h Tm (implicit damping, Eqs. 1-2)
        nf = (J1 * nu + hTm) * iM1
        # valve impulse without the set-valued laws (Eq. 3, spring's linear part explicit)
        yv = J2 * om - hk * (th - th0) - hTd
        ws = (th0 - th) * ih
        lo = (thc - th) * ih
        hi = (tho - th) * ih
        a = aB if om == 0.0 else aF
        while True:
            w = solve_valve(yv, M2, a, aT, ws, lo, hi)     # gear open: P = 0
            gn = gap + h * (nf - w)
            if gn > g:                                       # gear closes at +g: P > 0
                wc = (g - gap) * ih
                w = solve_valve(yv + M1 * (nf - wc), M, a, aT, ws, lo, hi)
                nun = w + wc
                gn = g
            elif gn < -g:                                    # gear closes at -g: P < 0
                wc = (-g - gap) * ih
                w = solve_valve(yv + M1 * (nf - wc), M, a, aT, ws, lo, hi)
                nun = w + wc
                gn = -g
            else:
                nun = nf
            if w == 0.0 or a == aF:
                break
            a = aF                                           # broke away: kinetic Fs
        if w == ws:
            th = th0
        elif w == lo:
            if th != thc:
                w = -e * (om if om < 0.0 else 0.0)
                if gn == -g:
                    nun = w
            th = thc
        elif w == hi:
            if th != tho:
                w = -e * (om if om > 0.0 else 0.0)
                if gn == g:
                    nun = w
            th = tho
        else:
            th += h * w
        om = w
        nu = nun
        gap = gn
    s[0], s[1], s[2], s[3] = th, om, gap, nu


@njit(cache=False)
def advance(s, c, duty, duration_s, enable):
    """ThrottleBody.advance, averaged bridge: V = clip(duty, +-duty_limit) * supply_V."""
    if duration_s == 0.0:
        return
    lim = c[C_DUTY_LIMIT]
    d = lim if duty > lim else (-lim if duty < -lim else duty)
    if not enable:
        integrate(s, c, 0.0, False, duration_s)
    else:
        integrate(s, c, d * c[C_SUPPLY], True, duration_s)


def _blocks(model: NoiseModel, rng: np.random.Generator, count: int) -> np.ndarray:
    """``count`` draws exactly as a NoiseStream hands them out (consecutive blocks of 4096)."""
    n_blocks = max(1, -(-count // NOISE_BLOCK))
    return np.concatenate([model.sample(rng, NOISE_BLOCK) for _ in range(n_blocks)])[:count]


def _coloured_blocks(model: GaussMarkovNoise, rng: np.random.Generator, count: int) -> np.ndarray:
    """``count`` samples exactly as a GaussMarkovStream hands them out (blocks of 4096, each
    continuing from the last sample of the previous one)."""
    n_blocks = max(1, -(-count // NOISE_BLOCK))
    parts, last = [], None
    for _ in range(n_blocks):
        part = model.path(rng, NOISE_BLOCK, last)
        last = float(part[-1])
        parts.append(part)
    return np.concatenate(parts)[:count]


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
    common = _blocks(noise, rng_for(seed, TPS_COMMON_STREAM), n_ticks)
    if coloured is not None and coloured.rms > 0.0:
        common = common + _coloured_blocks(coloured, rng_for(seed, TPS_COLOURED_STREAM), n_ticks)
    tps_el = _blocks(make_noise("gaussian", tps_electrical_rms_deg),
                     rng_for(seed, TPS_ELECTRICAL_STREAM), 2 * n_ticks)
    pedal_el = _blocks(make_noise("gaussian", float(pedal_electrical_rms_v)),
                       rng_for(seed, PEDAL_ELECTRICAL_STREAM), 2 * n_pedal)
    return common, tps_el, pedal_el


@njit(cache=False)
def pedal_series(pedal, pedal_el, app1, app2):
    """:func:`plant.sensors.pedal_read` at every pedal sample m: positions ``pedal[m]`` (0..1)
    with the draws ``pedal_el[2 m]`` (APP1) and ``pedal_el[2 m + 1]`` (APP2); fills app1, app2
    (volts)."""
    for m in range(pedal.shape[0]):
        app1[m], app2[m] = pedal_read(pedal[m], pedal_el[2 * m], pedal_el[2 * m + 1])
