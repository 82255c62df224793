"""The exact forward filter of the Kalman-like filter's hidden Markov chain (the reference).

Pure maths (no bus, no clock). Same cell grid, same window rule and same transition matrix phi
as ``ecu.estimation.klf`` (it uses :class:`ecu.estimation.klf.CellChain`, the motion model and the velocity tracker of
:class:`ecu.estimation.klf.CellFilter`); the difference is the measurement update, which here is Bayes'
rule with ANY measurement likelihood instead of the linear update of Eq. 11::

    prior      X(k+1|k)   = phi X(k|k)          (phi column-stochastic, so this is the
                                                 propagation by the row-stochastic phi^T)
    posterior  X(k+1|k+1) ~ X(k+1|k) * p_v(z(k+1) - H)        elementwise, normalised to sum 1
    estimate   angle      = H X(k+1|k+1)        the conditional mean

p_v is the density of the measurement noise (any callable taking an array of residuals in rad,
for instance :func:`gaussian_mixture_pdf` for a bimodal or impulsive sensor). For a chain that
really is phi with noise of density p_v, the estimate is the conditional mean E[theta | z(1..k)],
so no estimator, the KLF included, has a smaller mean-square error: this is the reference the
tests hold the KLF against, for Gaussian and non-Gaussian noise.

Default configuration: the whole travel (``KLFConfig(N=None)``, 360 cells of 0.25 deg). The
prediction is computed as a convolution (:meth:`ecu.estimation.klf.CellChain.propagate`, the same phi
without forming the 360 x 360 matrix; ``phi()`` forms it for inspection). A window (``N`` set)
also works and follows the estimate as in the KLF; the exact posterior is narrow, so its edge
cells hold next to nothing.

How close the KLF comes to it, for Gaussian and non-Gaussian noise: docs/interpretations.md.

If the likelihood is zero (or underflows) on every cell, the measurement is impossible under the
model (e.g. uniform noise and an outlier): the update is skipped, the prior kept, and
``rejected`` counted. ``log_likelihood`` accumulates log p(z(k) | z(1..k-1)), the log evidence
of the data under the model (up to the density's normalisation).

>>> f = ExactForwardFilter()
>>> f.reset(math.radians(30.0))
>>> angle, velocity = f.step(math.radians(30.0))
>>> round(math.degrees(angle), 2)
30.0
"""

from __future__ import annotations

import math
from typing import Callable, Sequence

import numpy as np

from ecu.estimation.klf import CellFilter, KLFConfig

__all__ = ["ExactForwardFilter", "gaussian_pdf", "gaussian_mixture_pdf"]

Likelihood = Callable[[np.ndarray], np.ndarray]


def gaussian_pdf(variance: float) -> Likelihood:
    """Density of N(0, variance) (rad^2), vectorised over residuals in rad."""
    if not variance > 0.0:
        raise ValueError(f"variance must be > 0, got {variance}")
    a = -0.5 / variance
    c = 1.0 / math.sqrt(2.0 * math.pi * variance)

    def pdf(r: np.ndarray) -> np.ndarray:
        return c * np.exp(a * r * r)

    return pdf


def gaussian_mixture_pdf(weights: Sequence[float], means: Sequence[float],
                         stds: Sequence[float]) -> Likelihood:
    """Density of sum_i w_i N(mu_i, s_i^2) (rad), e.g. a bimodal sensor (two means +-m) or
    impulsive noise (two zero-mean components of very different widths)."""
    w = np.asarray(weights, dtype=float)
    mu = np.asarray(means, dtype=float)
    s = np.asarray(stds, dtype=float)
    if not (w.shape == mu.shape == s.shape and w.ndim == 1 and w.size >= 1):
        raise ValueError("weights, means and stds must be 1-D sequences of the same length")
    if np.any(w < 0.0) or not math.isclose(float(w.sum()), 1.0, rel_tol=1e-9) or np.any(s <= 0.0):
        raise ValueError("weights must be >= 0 and sum to 1; stds must be > 0")
    coef = (w / (s * math.sqrt(2.0 * math.pi)))[:, None]
    mu, inv2 = mu[:, None], (-0.5 / s ** 2)[:, None]

    def pdf(r: np.ndarray) -> np.ndarray:
        d = np.asarray(r, dtype=float)[None, :] - mu
        return (coef * np.exp(inv2 * d * d)).sum(axis=0)

    return pdf


class ExactForwardFilter(CellFilter):
    """Bayes' forward recursion on the KLF's chain. ``likelihood`` is the measurement-noise
    density (default Gaussian with the config's R).

    Attributes: ``x`` (N,) the cell probabilities (prior after ``predict``, posterior after
    ``update``); ``x_prior``; ``H`` the window's cell centres; ``offset``; ``rejected``;
    ``log_likelihood``; ``angle`` (the conditional mean) and ``velocity``.
    """

    def __init__(self, config: KLFConfig = KLFConfig(N=None), likelihood: Likelihood | None = None):
        self.likelihood = likelihood if likelihood is not None else gaussian_pdf(config.R)
        super().__init__(config)

    def _allocate(self, N: int) -> None:
        self.rejected = 0
        self.log_likelihood = 0.0
        self._last = (0, 0.0, 0.0)

    def reset(self, angle_rad: float, velocity_rad_s: float = 0.0) -> None:
        super().reset(angle_rad, velocity_rad_s)
        self.rejected = 0
        self.log_likelihood = 0.0
        self._last = (self.offset, 0.0, 0.0)

    def phi(self) -> np.ndarray:
        """The transition matrix of the last prediction (built on demand)."""
        F = np.empty((self.dim_x, self.dim_x))
        self.chain.transition(*self._last, F)
        return F

    def predict(self) -> None:
        """X(k+1|k) = phi X(k|k); y(k+1|k) = H X(k+1|k)."""
        self._last = args = self._predict_args()
        xp = self._x_spare
        new = self.chain.propagate(self.x, *args, xp)
        if new != self.offset:
            self._set_offset(new)
        self._rotate(xp)
        self.y_prior = float(np.dot(self.H, xp))

    def update(self, z: float) -> None:
        """X(k+1|k+1) ~ X(k+1|k) * p_v(z - H), normalised (skipped if impossible)."""
        z = float(z)
        if not math.isfinite(z):
            raise ValueError(f"measurement must be finite, got {z!r}")
        xp = self.x
        post = np.multiply(xp, self.likelihood(z - self.H), out=self._x_spare)
        total = float(post.sum())
        if total > 0.0 and math.isfinite(total):
            post *= 1.0 / total
            self.log_likelihood += math.log(total)
            self._x_spare, self.x = xp, post
        else:
            self.rejected += 1
        self._finish_update(float(np.dot(self.H, self.x)))
