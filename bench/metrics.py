"""Tracking metrics of a run, computed from the per-step signals of its bus log.

The tracking error is eps(i) = theta(i) - theta_r(i): the true valve angle (bench truth frame)
minus the ECU's target, at each control step i.

Scoring window: a run starts with the valve at rest at the limp-home angle theta0 = 12 deg,
not at the scenario's first target, so the samples before the target first moves are start-up,
not tracking. Every metric is computed from the first step at which the target differs from its
initial value by more than ``move_tol_deg`` (or from ``start_s`` when given).
"""

from __future__ import annotations

import numpy as np


def scoring_start(t: np.ndarray, target_deg: np.ndarray, move_tol_deg: float = 0.5) -> float:
    """Time of the first step at which the target has moved from its initial value."""
    if len(target_deg) == 0:
        return 0.0
    moved = np.nonzero(np.abs(target_deg - target_deg[0]) > move_tol_deg)[0]
    return float(t[moved[0]]) if len(moved) else float(t[0])


def max_error(eps: np.ndarray) -> float:
    """MAX(eps) = max_i |eps(i)| (paper section 4.2)."""
    return float(np.max(np.abs(eps))) if len(eps) else float("nan")


def rms_error(eps: np.ndarray) -> float:
    """RMS(eps) = sqrt(sum_i eps(i)^2 / N_d) (paper section 4.2)."""
    return float(np.sqrt(np.mean(np.square(eps)))) if len(eps) else float("nan")
