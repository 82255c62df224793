"""Seeded measurement-noise models for the throttle-position sensor (pure maths): white
densities, and one coloured (Gauss-Markov) component.

The paper (section 3.1, Remarks 1 and 2) measures the position-sensor noise as *white but
non-Gaussian*: its power spectral density is flat while its probability density is not normal
(its Figure 3). Every model here is i.i.d. (hence white), zero-mean and scaled to a requested
RMS level ``s`` in degrees of valve angle, and carries its theoretical mean, variance, Pearson
kurtosis (``E[x^4] / E[x^2]^2``, 3 for a Gaussian) and density, so tests can check the samples
against the definitions and plots can overlay the density on a Gaussian of the same variance.

=============  ====================================================================  ========
model          definition at RMS ``s``                                               kurtosis
=============  ====================================================================  ========
``gaussian``   N(0, s^2)                                                             3
``uniform``    U(-a, a), a = sqrt(3) s                                               1.8
``bimodal``    1/2 N(-m, w^2) + 1/2 N(+m, w^2), m = 0.85 s, w = s sqrt(1 - 0.85^2)   1.956
``laplace``    Laplace(0, b), b = s / sqrt(2)                                        6
``student-t``  t with nu = 5 degrees of freedom, scale c = s sqrt(3/5)               9
``impulsive``  (1-p) N(0, s0^2) + p N(0, (kappa s0)^2), p = 0.01, kappa = 6,         22.96
               s0 = s / sqrt(1 - p + p kappa^2) = 0.861 s (outliers 5.16 s RMS)
=============  ====================================================================  ========

The bimodal kurtosis is 3 - 2 (0.85)^4; the impulsive one 3 (1-p+p kappa^4)/(1-p+p kappa^2)^2.

The default is **bimodal at 1.0 deg RMS** (:data:`DEFAULT_NOISE`, :data:`DEFAULT_RMS_DEG`):
non-Gaussian like the paper's sensor, and over a 30 s run at 1 kHz its peaks sit near 3 deg,
where the paper's unfiltered controllers put their steady-state error bounds (2.8-3.9 deg).

Typical peak ``max |x|`` over 30,000 samples (a 30 s run at 1 kHz) at RMS 1 deg: "theory" is
the median of the maximum, the |x| quantile at 0.5^(1/30000) from the distribution function;
"measured" is the median and 5-95 % range over 200 seeds.

=============  ======  ===============================
model          theory  measured: median (5 % - 95 %)
=============  ======  ===============================
``gaussian``   4.23    4.22 (3.88 - 4.75)
``uniform``    1.73    1.73 (1.73 - 1.73)
``bimodal``    3.00    3.00 (2.82 - 3.31)
``laplace``    7.55    7.51 (6.46 - 9.35)
``student-t``  11.69   11.63 (8.68 - 19.55)
``impulsive``  15.74   15.85 (13.27 - 19.52)
=============  ======  ===============================

**Coloured component** (:class:`GaussMarkovNoise`): next to the white term, the common angle
noise may carry a first-order Gauss-Markov (Ornstein-Uhlenbeck) process of RMS ``sigma`` and
correlation time ``tau``, sampled every ``dt`` with the exact discretisation::

    x[0] = sigma w[0],   x[k+1] = a x[k] + sqrt(1 - a^2) sigma w[k+1],   a = exp(-dt / tau)

with w i.i.d. N(0, 1): stationary from the first sample, variance sigma^2 and autocorrelation
exp(-|lag| / tau) exactly (no Euler error). It is what a filter tuned for white noise cannot
remove: slow wiper/magnet wander, reference ripple, shaft vibration below the loop bandwidth.
It is drawn from its own stream (``"tps.coloured"``), so adding it shifts no other stream.

Seeding: :func:`rng_for` derives one independent :class:`numpy.random.Generator` per named
stream (``"tps.common"``, ``"tps.electrical"``, ...) from a run seed, so a run is reproduced
from its seed alone and adding a stream never shifts the numbers of another.

For the per-tick path, :class:`NoiseStream` hands out Python floats from pre-generated blocks
(about 60 ns a call); its numbers are exactly those of consecutive ``sample(rng, block)`` calls.
``take(n)`` hands out the next n as one array (the sweeps draw a whole run ahead with it).

>>> noise = make_noise("bimodal", 1.0)
>>> noise.describe(), noise.variance, round(noise.kurtosis, 4)
('bimodal 1.00 deg RMS', 1.0, 1.956)
>>> stream = NoiseStream(noise, rng_for(42, "tps.common"))
>>> isinstance(stream.next(), float)
True
>>> make_noise("gaussian", 0.0).sample(rng_for(42, "x"), 3).tolist()
[0.0, 0.0, 0.0]
"""

from __future__ import annotations

import hashlib
import math
from typing import ClassVar

import numpy as np

__all__ = [
    "NOISE_MODELS", "DEFAULT_NOISE", "DEFAULT_RMS_DEG",
    "NoiseModel", "GaussianNoise", "UniformNoise", "BimodalNoise", "LaplaceNoise",
    "StudentTNoise", "ImpulsiveNoise", "make_noise", "NoiseStream", "rng_for",
    "GaussMarkovNoise", "GaussMarkovStream",
]

#: The model used when none is chosen, and its level (deg RMS).
DEFAULT_NOISE = "bimodal"
DEFAULT_RMS_DEG = 1.0

_INV_SQRT_2PI = 1.0 / math.sqrt(2.0 * math.pi)


def _std_normal_pdf(z: np.ndarray) -> np.ndarray:
    return _INV_SQRT_2PI * np.exp(-0.5 * z * z)


class NoiseModel:
    """A zero-mean white noise of one shape at one RMS level ``rms`` (deg).

    Subclasses define the shape at unit RMS (``_unit_sample``, ``_unit_pdf``, ``kurtosis``);
    the public methods scale it. A model is immutable and holds no generator: ``sample`` takes
    the caller's :class:`numpy.random.Generator`, so one model can feed several seeded streams.
    """

    #: Registry name of the shape.
    name: ClassVar[str]
    #: Pearson kurtosis E[x^4]/E[x^2]^2 of the shape (level-independent; 3 for a Gaussian).
    kurtosis: ClassVar[float]

    __slots__ = ("rms",)

    def __init__(self, rms_deg: float) -> None:
        rms = float(rms_deg)
        if not (math.isfinite(rms) and rms >= 0.0):
            raise ValueError(f"noise level must be a finite number >= 0 deg RMS, got {rms_deg!r}")
        self.rms = rms

    # -- theory ------------------------------------------------------------------------------

    @property
    def mean(self) -> float:
        """Theoretical mean (deg): every model is zero-mean."""
        return 0.0

    @property
    def variance(self) -> float:
        """Theoretical variance (deg^2), ``rms ** 2``."""
        return self.rms * self.rms

    def pdf(self, x: np.ndarray | float) -> np.ndarray:
        """Probability density at ``x`` (deg), in 1/deg. Undefined (ValueError) at level 0."""
        if self.rms == 0.0:
            raise ValueError(f"{self.describe()} is a constant zero and has no density")
        s = self.rms
        return self._unit_pdf(np.asarray(x, dtype=float) / s) / s

    # -- sampling ----------------------------------------------------------------------------

    def sample(self, rng: np.random.Generator, size: int | tuple[int, ...]) -> np.ndarray:
        """``size`` i.i.d. draws (deg) from ``rng``; exact zeros (drawing nothing) at level 0."""
        if self.rms == 0.0:
            return np.zeros(size)
        return self.rms * self._unit_sample(rng, size)

    # -- naming ------------------------------------------------------------------------------

    def describe(self) -> str:
        """Model and level, e.g. ``"bimodal 1.00 deg RMS"``."""
        return f"{self.name} {self.rms:.2f} deg RMS"

    __str__ = describe

    def __repr__(self) -> str:
        return f"make_noise({self.name!r}, {self.rms!r})"

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, NoiseModel):
            return NotImplemented
        return (self.name, self.rms) == (other.name, other.rms)

    def __hash__(self) -> int:
        return hash((self.name, self.rms))

    # -- the shape at unit RMS (subclasses) --------------------------------------------------

    def _unit_sample(self, rng: np.random.Generator, size) -> np.ndarray:
        raise NotImplementedError

    def _unit_pdf(self, z: np.ndarray) -> np.ndarray:
        raise NotImplementedError


class GaussianNoise(NoiseModel):
    """N(0, s^2)."""

    name = "gaussian"
    kurtosis = 3.0
    __slots__ = ()

    def _unit_sample(self, rng, size):
        return rng.standard_normal(size)

    def _unit_pdf(self, z):
        return _std_normal_pdf(z)


class UniformNoise(NoiseModel):
    """U(-a, a) with a = sqrt(3) s (bounded: never beyond 1.73 s)."""

    name = "uniform"
    kurtosis = 9.0 / 5.0
    _A = math.sqrt(3.0)
    __slots__ = ()

    def _unit_sample(self, rng, size):
        return rng.uniform(-self._A, self._A, size)

    def _unit_pdf(self, z):
        return np.where(np.abs(z) <= self._A, 0.5 / self._A, 0.0)


class BimodalNoise(NoiseModel):
    """Equal mixture of N(-m, w^2) and N(+m, w^2), m = 0.85 s, w = s sqrt(1 - 0.85^2)."""

    name = "bimodal"
    #: Mode offset as a fraction of the RMS level, m / s.
    SEPARATION = 0.85
    # E[x^4] = m^4 + 6 m^2 w^2 + 3 w^4 = 3 (m^2 + w^2)^2 - 2 m^4, with m^2 + w^2 = s^2
    kurtosis = 3.0 - 2.0 * SEPARATION ** 4
    _M = SEPARATION
    _W = math.sqrt(1.0 - SEPARATION ** 2)
    __slots__ = ()

    def _unit_sample(self, rng, size):
        side = rng.integers(0, 2, size) * 2.0 - 1.0
        return self._M * side + self._W * rng.standard_normal(size)

    def _unit_pdf(self, z):
        m, w = self._M, self._W
        return 0.5 * (_std_normal_pdf((z - m) / w) + _std_normal_pdf((z + m) / w)) / w


class LaplaceNoise(NoiseModel):
    """Laplace (double exponential) with scale b = s / sqrt(2)."""

    name = "laplace"
    kurtosis = 6.0
    _B = 1.0 / math.sqrt(2.0)
    __slots__ = ()

    def _unit_sample(self, rng, size):
        return rng.laplace(0.0, self._B, size)

    def _unit_pdf(self, z):
        return np.exp(-np.abs(z) / self._B) / (2.0 * self._B)


class StudentTNoise(NoiseModel):
    """Student's t with nu = 5, scaled by c = s sqrt((nu - 2) / nu) to RMS s (heavy tails)."""

    name = "student-t"
    NU = 5
    # excess kurtosis of t(nu) is 6 / (nu - 4) for nu > 4
    kurtosis = 3.0 + 6.0 / (NU - 4)
    _C = math.sqrt((NU - 2) / NU)
    # t(nu) density: Gamma((nu+1)/2) / (sqrt(nu pi) Gamma(nu/2)) (1 + t^2/nu)^(-(nu+1)/2)
    _NORM = math.gamma((NU + 1) / 2) / (math.sqrt(NU * math.pi) * math.gamma(NU / 2))
    __slots__ = ()

    def _unit_sample(self, rng, size):
        return self._C * rng.standard_t(self.NU, size)

    def _unit_pdf(self, z):
        t = z / self._C
        return self._NORM * (1.0 + t * t / self.NU) ** (-(self.NU + 1) / 2) / self._C


class ImpulsiveNoise(NoiseModel):
    """Gaussian background, with probability P an outlier from a Gaussian KAPPA times wider.

    Background std s0 = s / sqrt(1 - P + P KAPPA^2) so the total RMS is s: at P = 0.01 and
    KAPPA = 6, s0 = 0.861 s and about one sample in a hundred is an outlier of 5.16 s RMS.
    """

    name = "impulsive"
    #: Outlier probability per sample.
    P = 0.01
    #: Outlier std as a multiple of the background std.
    KAPPA = 6.0
    _S0 = 1.0 / math.sqrt(1.0 - P + P * KAPPA ** 2)
    # E[x^4] = 3 s0^4 (1 - p + p kappa^4), E[x^2] = s0^2 (1 - p + p kappa^2)
    kurtosis = 3.0 * (1.0 - P + P * KAPPA ** 4) / (1.0 - P + P * KAPPA ** 2) ** 2
    __slots__ = ()

    def _unit_sample(self, rng, size):
        outlier = rng.random(size) < self.P
        return self._S0 * np.where(outlier, self.KAPPA, 1.0) * rng.standard_normal(size)

    def _unit_pdf(self, z):
        s0, s1 = self._S0, self._S0 * self.KAPPA
        return ((1.0 - self.P) * _std_normal_pdf(z / s0) / s0
                + self.P * _std_normal_pdf(z / s1) / s1)


_MODELS: dict[str, type[NoiseModel]] = {
    cls.name: cls
    for cls in (GaussianNoise, UniformNoise, BimodalNoise, LaplaceNoise, StudentTNoise,
                ImpulsiveNoise)
}

#: Names accepted by :func:`make_noise`.
NOISE_MODELS: tuple[str, ...] = tuple(_MODELS)


def add_noise_arguments(parser, seed_help: str = "seed of all noise (default 0)") -> None:
    """``--seed``, ``--noise MODEL`` and ``--noise-level DEG`` on an argparse parser (the plant's
    command line, and etc-bench's run and experiment, which pass them on to it)."""
    parser.add_argument("--seed", type=int, default=0, help=seed_help)
    parser.add_argument("--noise", default="bimodal", metavar="MODEL",
                        help=f"white sensor noise model: {', '.join(NOISE_MODELS)} (default bimodal)")
    parser.add_argument("--noise-level", type=float, default=1.0, metavar="DEG",
                        help="RMS of the white sensor angle noise, degrees (default 1.0)")


def make_noise(name: str, rms_deg: float) -> NoiseModel:
    """The noise model ``name`` (one of :data:`NOISE_MODELS`) at ``rms_deg`` deg RMS.

    Raises ValueError with a one-line message for an unknown name or a negative/non-finite level.
    """
    try:
        cls = _MODELS[name]
    except (KeyError, TypeError):
        raise ValueError(
            f"unknown noise model {name!r}; valid: {', '.join(NOISE_MODELS)}") from None
    return cls(rms_deg)


class _BlockStream:
    """Per-tick source that draws ``block`` numbers at a time (:meth:`_draw`, in subclasses) and
    hands them out one by one (:meth:`next`, a Python float: a list-iterator step, not a numpy
    scalar) or many at once (:meth:`take`, the same numbers as an array)."""

    __slots__ = ("rng", "block", "_it")

    def __init__(self, rng: np.random.Generator, block: int) -> None:
        if not isinstance(block, int) or isinstance(block, bool) or block < 1:
            raise ValueError(f"block must be a positive integer, got {block!r}")
        self.rng = rng
        self.block = block
        self._it = iter(())

    def _draw(self) -> np.ndarray:
        raise NotImplementedError

    def next(self) -> float:
        """The next draw (deg)."""
        try:
            return next(self._it)
        except StopIteration:
            self._it = iter(self._draw().tolist())
            return next(self._it)

    __next__ = next

    def __iter__(self) -> _BlockStream:
        return self

    def take(self, count: int) -> np.ndarray:
        """The next ``count`` draws as one array: the numbers ``count`` calls of :meth:`next`
        would return (the sweeps draw a whole run's noise at once with it)."""
        parts = [np.array(list(self._it), dtype=float)]
        have = parts[0].size
        while have < count:
            parts.append(self._draw())
            have += parts[-1].size
        values = np.concatenate(parts)
        self._it = iter(values[count:].tolist())
        return values[:count]


class NoiseStream(_BlockStream):
    """Per-tick noise source: ``next()`` returns one draw of ``model`` as a Python float.

    Draws ``block`` samples at a time with ``model.sample(rng, block)`` and converts them with
    ``.tolist()``, so the numbers are exactly those of consecutive ``sample`` calls on ``rng``
    and a call costs a list-iterator step, not a numpy scalar.
    """

    __slots__ = ("model",)

    def __init__(self, model: NoiseModel, rng: np.random.Generator, block: int = 4096) -> None:
        super().__init__(rng, block)
        self.model = model

    def _draw(self) -> np.ndarray:
        return self.model.sample(self.rng, self.block)

    def __repr__(self) -> str:
        return f"NoiseStream({self.model!r}, block={self.block})"


class GaussMarkovNoise:
    """First-order Gauss-Markov (Ornstein-Uhlenbeck) noise: RMS ``rms_deg``, correlation time
    ``tau_s``, sampled every ``dt_s`` (the module docstring's exact discretisation).

    Immutable and holds no generator, like :class:`NoiseModel`; ``path`` continues a path
    from a given last value, so a path drawn in blocks equals the path drawn at once (given
    the same normal draws).
    """

    __slots__ = ("rms", "tau_s", "dt_s", "a", "c")

    def __init__(self, rms_deg: float, tau_s: float, dt_s: float = 1e-3) -> None:
        rms, tau, dt = float(rms_deg), float(tau_s), float(dt_s)
        if not (math.isfinite(rms) and rms >= 0.0):
            raise ValueError(f"coloured noise level must be a finite number >= 0 deg RMS, got {rms_deg!r}")
        if not (math.isfinite(tau) and tau > 0.0):
            raise ValueError(f"coloured noise correlation time must be > 0 s, got {tau_s!r}")
        if not (math.isfinite(dt) and dt > 0.0):
            raise ValueError(f"coloured noise sample period must be > 0 s, got {dt_s!r}")
        self.rms, self.tau_s, self.dt_s = rms, tau, dt
        #: One-step correlation a = exp(-dt / tau) and innovation gain sqrt(1 - a^2) sigma.
        self.a = math.exp(-dt / tau)
        self.c = math.sqrt(1.0 - self.a * self.a) * rms

    @property
    def variance(self) -> float:
        """Stationary variance (deg^2), ``rms ** 2``."""
        return self.rms * self.rms

    def autocorrelation(self, lag_s: float | np.ndarray) -> np.ndarray:
        """Theoretical autocorrelation coefficient exp(-|lag| / tau)."""
        return np.exp(-np.abs(np.asarray(lag_s, dtype=float)) / self.tau_s)

    def path(self, rng: np.random.Generator, size: int, last: float | None = None) -> np.ndarray:
        """``size`` consecutive samples (deg) continuing from the sample ``last`` (None: a fresh
        stationary start, x[0] = sigma w[0]); zeros, drawing nothing, at level 0."""
        if self.rms == 0.0:
            return np.zeros(size)
        w = rng.standard_normal(size)
        out = np.empty(size)
        a, c = self.a, self.c
        x = self.rms * float(w[0]) if last is None else a * last + c * float(w[0])
        out[0] = x
        for k in range(1, size):
            x = a * x + c * float(w[k])
            out[k] = x
        return out

    def describe(self) -> str:
        return f"gauss-markov {self.rms:.2f} deg RMS, tau {self.tau_s * 1e3:g} ms"

    __str__ = describe

    def __repr__(self) -> str:
        return f"GaussMarkovNoise({self.rms!r}, {self.tau_s!r}, {self.dt_s!r})"

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, GaussMarkovNoise):
            return NotImplemented
        return (self.rms, self.tau_s, self.dt_s) == (other.rms, other.tau_s, other.dt_s)

    def __hash__(self) -> int:
        return hash((self.rms, self.tau_s, self.dt_s))


class GaussMarkovStream(_BlockStream):
    """Per-tick source of a :class:`GaussMarkovNoise` path: ``next()`` is one sample (float),
    drawn ``block`` at a time; the numbers are those of one ``path(rng, n)`` call cut into
    blocks (each block continues from the last sample of the previous one)."""

    __slots__ = ("model", "_last")

    def __init__(self, model: GaussMarkovNoise, rng: np.random.Generator, block: int = 4096) -> None:
        super().__init__(rng, block)
        self.model = model
        self._last: float | None = None

    def _draw(self) -> np.ndarray:
        values = self.model.path(self.rng, self.block, self._last)
        self._last = float(values[-1])
        return values


def rng_for(seed: int, stream_name: str) -> np.random.Generator:
    """An independent Generator for the stream ``stream_name`` of the run ``seed``.

    ``SeedSequence(seed, spawn_key=K(stream_name))`` where K is the eight 32-bit words of the
    SHA-256 of the UTF-8 name: stable across processes and Python versions (no ``hash()``),
    and different names give statistically independent, non-overlapping PCG64 streams.
    """
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    if not isinstance(stream_name, str) or not stream_name:
        raise ValueError(f"stream name must be a non-empty string, got {stream_name!r}")
    digest = hashlib.sha256(stream_name.encode("utf-8")).digest()
    key = tuple(int.from_bytes(digest[i:i + 4], "little") for i in range(0, 32, 4))
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence(int(seed), spawn_key=key)))
