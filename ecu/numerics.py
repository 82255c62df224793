"""Small compiled helpers that the estimator kernels (ecu/estimation) and the control-law
kernels (ecu/control/kernels.py) share: one definition each.

A leaf module (numba and nothing of ecu), so both packages can import it without a cycle.
"""

from __future__ import annotations

from numba import njit

__all__ = ["sat"]


@njit(cache=True)
def sat(x, band):
    """sat(x / band) in [-1, 1]; the sign function (sgn(0) = 0) when band is 0."""
    if band > 0.0:
        y = x / band
        return 1.0 if y > 1.0 else -1.0 if y < -1.0 else y
    return (1.0 if x > 0.0 else 0.0) - (1.0 if x < 0.0 else 0.0)
