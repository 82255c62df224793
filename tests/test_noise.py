"""Tests of plant.noise against the definitions of the models and scipy.stats.

Every model is rebuilt here from its definition (scipy.stats families and hand-written Gaussian
mixtures), never from the module's own numbers. Tolerances on sample statistics are Z = 5
standard errors (a two-sided false-alarm probability of 6e-7 per check for a correct
implementation under the central limit theorem); the standard errors come from the reference
distribution's own higher moments:

* sample mean of n draws:            SE^2 = mu2 / n
* mean(x^2), the variance about 0:   SE^2 = (mu4 - mu2^2) / n
* kurtosis g = mean(x^4)/mean(x^2)^2 (delta method, zero-mean symmetric law):
      SE^2 = [ (mu8 - mu4^2)/mu2^4 - 4 mu4 (mu6 - mu2 mu4)/mu2^5 + 4 mu4^2 (mu4 - mu2^2)/mu2^6 ] / n
  (24/n for a Gaussian).

The Student-t(5) law has no 6th or 8th moment, so its sample kurtosis has infinite variance
and no CLT tolerance exists: its shape is checked by the Kolmogorov-Smirnov test and the
histogram instead (as every model's is).
"""

from __future__ import annotations

import math
import os
import re
import subprocess
import sys
from functools import cache

import numpy as np
import pytest
from scipy import integrate, optimize, stats

from plant import noise as noise_mod
from plant.noise import (DEFAULT_NOISE, DEFAULT_RMS_DEG, NOISE_MODELS, GaussMarkovNoise,
                         GaussMarkovStream, NoiseStream, make_noise, rng_for)

SEED = 20230415
N = 200_000          # samples for the moment, KS, whiteness and histogram tests
Z = 5.0              # tolerance in standard errors (see module docstring)
S = 1.7              # a non-unit RMS level (deg), so the scaling is exercised too

ALL = ("gaussian", "uniform", "bimodal", "laplace", "student-t", "impulsive")
NON_GAUSSIAN = tuple(n for n in ALL if n != "gaussian")


def _double_factorial(k: int) -> int:
    return math.prod(range(k, 0, -2)) if k > 0 else 1


class Mixture:
    """A finite mixture of scipy.stats frozen distributions (the reference for two models)."""

    def __init__(self, weights, components):
        self.weights, self.components = weights, components

    def pdf(self, x):
        return sum(w * c.pdf(x) for w, c in zip(self.weights, self.components))

    def cdf(self, x):
        return sum(w * c.cdf(x) for w, c in zip(self.weights, self.components))

    def sf(self, x):
        return sum(w * c.sf(x) for w, c in zip(self.weights, self.components))

    def mean(self):
        return sum(w * c.mean() for w, c in zip(self.weights, self.components))

    def moment(self, k):
        # raw moment; scipy's normal moments are closed-form
        return sum(w * c.moment(k) for w, c in zip(self.weights, self.components))


def reference(name: str, s: float):
    """(distribution, raw_moment(k) for even k) for model ``name`` at RMS ``s``.

    Built from the definitions; the moments are closed forms (scipy integrates some of the
    higher ones numerically and poorly).
    """
    if name == "gaussian":
        return stats.norm(0.0, s), lambda k: s ** k * _double_factorial(k - 1)
    if name == "uniform":
        a = math.sqrt(3.0) * s
        return stats.uniform(-a, 2 * a), lambda k: a ** k / (k + 1)
    if name == "bimodal":
        m, w = 0.85 * s, s * math.sqrt(1 - 0.85 ** 2)
        mix = Mixture([0.5, 0.5], [stats.norm(-m, w), stats.norm(m, w)])
        return mix, mix.moment
    if name == "laplace":
        b = s / math.sqrt(2.0)
        return stats.laplace(0.0, b), lambda k: math.factorial(k) * b ** k
    if name == "student-t":
        nu, c = 5, s * math.sqrt(3 / 5)
        dist = stats.t(nu, 0.0, c)
        return dist, lambda k: dist.moment(k) if k < nu else math.inf
    if name == "impulsive":
        p, kappa = 0.01, 6.0
        s0 = s / math.sqrt(1 - p + p * kappa ** 2)
        weights, sigmas = [1 - p, p], [s0, kappa * s0]
        mix = Mixture(weights, [stats.norm(0.0, sd) for sd in sigmas])
        return mix, lambda k: sum(w * sd ** k for w, sd in zip(weights, sigmas)) * _double_factorial(k - 1)
    raise KeyError(name)


@cache
def draws(name: str) -> np.ndarray:
    """N seeded draws of model ``name`` at RMS S (shared by several tests)."""
    return make_noise(name, S).sample(rng_for(SEED, f"test.noise.{name}"), N)


# -- the theory the module states -------------------------------------------------------------

HAND_KURTOSIS = {
    "gaussian": 3.0,
    "uniform": 1.8,
    "bimodal": 3 - 2 * 0.85 ** 4,                       # 3 (m^2+w^2)^2 - 2 m^4 over s^4
    "laplace": 6.0,
    "student-t": 9.0,                                   # 3 + 6/(nu - 4), nu = 5
    "impulsive": 3 * (0.99 + 0.01 * 6 ** 4) / (0.99 + 0.01 * 6 ** 2) ** 2,
}


def test_model_names():
    assert set(NOISE_MODELS) == set(ALL)
    assert DEFAULT_NOISE == "bimodal" and DEFAULT_RMS_DEG == 1.0


@pytest.mark.parametrize("name", ALL)
def test_theoretical_moments_match_definition(name):
    model = make_noise(name, S)
    _, mom = reference(name, S)
    assert model.name == name and model.rms == S
    assert model.mean == 0.0
    dist, _ = reference(name, S)
    assert float(dist.mean()) == pytest.approx(0.0, abs=1e-12)
    assert model.variance == pytest.approx(mom(2), rel=1e-12)
    assert model.variance == pytest.approx(S ** 2, rel=1e-12)
    assert model.kurtosis == pytest.approx(mom(4) / mom(2) ** 2, rel=1e-9)
    assert model.kurtosis == pytest.approx(HAND_KURTOSIS[name], rel=1e-12)


@pytest.mark.parametrize("name, dist", [
    ("gaussian", stats.norm),
    ("uniform", stats.uniform),
    ("laplace", stats.laplace),
    ("student-t", stats.t(5)),
])
def test_kurtosis_against_scipy(name, dist):
    # scipy reports the excess (Fisher) kurtosis
    assert make_noise(name, 1.0).kurtosis == pytest.approx(float(dist.stats(moments="k")) + 3,
                                                           rel=1e-12)


def test_mixture_kurtosis_by_quadrature():
    # the two mixtures, straight from the definition: E[x^4] / E[x^2]^2 by numerical integration
    for name in ("bimodal", "impulsive"):
        dist, _ = reference(name, 1.0)
        m2 = integrate.quad(lambda x: x ** 2 * dist.pdf(x), -np.inf, np.inf)[0]
        m4 = integrate.quad(lambda x: x ** 4 * dist.pdf(x), -np.inf, np.inf)[0]
        assert m2 == pytest.approx(1.0, rel=1e-8)
        assert make_noise(name, 1.0).kurtosis == pytest.approx(m4 / m2 ** 2, rel=1e-7)


# -- samples against the theory ---------------------------------------------------------------

@pytest.mark.parametrize("name", ALL)
def test_sample_mean_and_variance(name):
    x = draws(name)
    _, mom = reference(name, S)
    mu2, mu4 = mom(2), mom(4)
    assert abs(x.mean()) <= Z * math.sqrt(mu2 / N)
    assert abs(np.mean(x * x) - mu2) <= Z * math.sqrt((mu4 - mu2 ** 2) / N)


@pytest.mark.parametrize("name", [n for n in ALL if n != "student-t"])
def test_sample_kurtosis(name):
    x = draws(name)
    _, mom = reference(name, S)
    m2, m4, m6, m8 = (mom(k) for k in (2, 4, 6, 8))
    se = math.sqrt(((m8 - m4 ** 2) / m2 ** 4 - 4 * m4 * (m6 - m2 * m4) / m2 ** 5
                    + 4 * m4 ** 2 * (m4 - m2 ** 2) / m2 ** 6) / N)
    x2 = x * x
    g = np.mean(x2 * x2) / np.mean(x2) ** 2
    assert abs(g - m4 / m2 ** 2) <= Z * se


@pytest.mark.parametrize("name", ALL)
def test_distribution_matches_definition_ks(name):
    dist, _ = reference(name, S)
    result = stats.kstest(draws(name), dist.cdf)
    assert result.pvalue > 1e-4, f"{name}: KS D={result.statistic:.5f}"


@pytest.mark.parametrize("name", NON_GAUSSIAN)
def test_non_gaussian_models_fail_normality(name):
    # a 30 s log at 1 kHz is enough to reject normality (D'Agostino-Pearson K^2, Jarque-Bera)
    x = make_noise(name, 1.0).sample(rng_for(SEED, f"test.normality.{name}"), 30_000)
    assert stats.normaltest(x).pvalue < 1e-12
    assert stats.jarque_bera(x).pvalue < 1e-12


def test_gaussian_passes_normality():
    x = make_noise("gaussian", 1.0).sample(rng_for(SEED, "test.normality.gaussian"), 30_000)
    assert stats.normaltest(x).pvalue > 0.01
    assert stats.jarque_bera(x).pvalue > 0.01


@pytest.mark.parametrize("name", ALL)
def test_whiteness(name):
    # i.i.d. noise: sample autocorrelation at lag k is about N(0, 1/N); 4 sigma bound
    x = draws(name) - draws(name).mean()
    var = np.dot(x, x)
    bound = 4.0 / math.sqrt(N)
    for lag in range(1, 11):
        r = np.dot(x[:-lag], x[lag:]) / var
        assert abs(r) < bound, f"{name}: lag {lag} autocorrelation {r:.5f}"


# -- the density ------------------------------------------------------------------------------

@pytest.mark.parametrize("name", ALL)
def test_pdf_matches_reference(name):
    dist, _ = reference(name, S)
    x = np.linspace(-6 * S, 6 * S, 1201) + 1e-3          # avoid the uniform's edges exactly
    np.testing.assert_allclose(make_noise(name, S).pdf(x), dist.pdf(x), rtol=1e-10, atol=1e-300)


@pytest.mark.parametrize("name", ALL)
def test_pdf_integrates_to_one(name):
    pdf = make_noise(name, S).pdf
    a = math.sqrt(3.0) * S
    inner = integrate.quad(pdf, -10 * S, 10 * S, points=[-a, 0.0, a], limit=200)[0]
    tails = 2 * integrate.quad(pdf, 10 * S, np.inf)[0]
    assert inner + tails == pytest.approx(1.0, abs=1e-8)


@pytest.mark.parametrize("name", ALL)
def test_pdf_matches_histogram(name):
    model = make_noise(name, S)
    x = draws(name)
    edges = np.concatenate(([-np.inf], np.linspace(-4 * S, 4 * S, 81), [np.inf]))
    observed = np.histogram(x, edges)[0]
    a = math.sqrt(3.0) * S
    expected = np.array([
        N * integrate.quad(model.pdf, lo, hi,
                           **({} if math.isinf(lo) or math.isinf(hi)
                              else {"points": [p for p in (-a, a) if lo < p < hi] or None}))[0]
        for lo, hi in zip(edges[:-1], edges[1:])])
    assert expected.sum() == pytest.approx(N, rel=1e-6)
    big = expected >= 5
    obs, exp = list(observed[big]), list(expected[big])
    rest_obs, rest_exp = observed[~big].sum(), expected[~big].sum()
    if rest_exp >= 5:
        obs.append(rest_obs)
        exp.append(rest_exp)
    else:
        assert rest_obs <= 15          # P(Poisson(5) > 15) = 7e-5
    exp = np.array(exp) * (sum(obs) / sum(exp))          # chisquare needs equal totals
    result = stats.chisquare(obs, exp)
    assert result.pvalue > 1e-4, f"{name}: chi2={result.statistic:.1f} over {len(obs)} cells"


# -- peaks (the default level's claim and the documented table) -------------------------------

def _median_peak(name: str, n: int = 30_000) -> float:
    """Median of max |x| over n draws at RMS 1, from the reference distribution function."""
    dist, _ = reference(name, 1.0)
    target = 1.0 - 0.5 ** (1.0 / n)                      # P(|x| > peak) for the median maximum
    return optimize.brentq(lambda v: 2 * dist.sf(v) - target, 1e-6, 100.0, xtol=1e-9)


def test_default_noise_peaks_near_3_deg():
    assert 2.8 < _median_peak("bimodal") < 3.2
    x = make_noise(DEFAULT_NOISE, DEFAULT_RMS_DEG).sample(rng_for(SEED, "test.peak"), 30_000)
    assert 2.6 < np.abs(x).max() < 3.6


def test_documented_peak_table():
    rows = re.findall(r"^``([a-z-]+)``\s+(\d+\.\d+)\s+\d", noise_mod.__doc__, re.MULTILINE)
    documented = {name: float(value) for name, value in rows}
    assert set(documented) == set(ALL)
    for name, value in documented.items():
        assert value == pytest.approx(_median_peak(name), abs=0.006), name


# -- seeding, streams, errors -----------------------------------------------------------------

def test_rng_for_reproducible_and_independent():
    a = rng_for(7, "tps.common").standard_normal(50_000)
    assert np.array_equal(a, rng_for(7, "tps.common").standard_normal(50_000))
    b = rng_for(7, "tps.electrical").standard_normal(50_000)
    c = rng_for(8, "tps.common").standard_normal(50_000)
    for other in (b, c):
        assert not np.array_equal(a, other)
        assert abs(np.corrcoef(a, other)[0, 1]) < 4 / math.sqrt(50_000)


def test_rng_for_does_not_depend_on_python_hash_seed():
    code = ("from plant.noise import rng_for; "
            "print(rng_for(2023, 'tps.common').random(3).tolist())")
    outputs = set()
    for hash_seed in ("0", "12345"):
        env = dict(os.environ, PYTHONHASHSEED=hash_seed)
        out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                             text=True, check=True, cwd=os.path.dirname(os.path.dirname(__file__)))
        outputs.add(out.stdout.strip())
    assert outputs == {str(rng_for(2023, "tps.common").random(3).tolist())}


@pytest.mark.parametrize("name", ALL)
def test_stream_equals_consecutive_samples(name):
    model = make_noise(name, S)
    stream = NoiseStream(model, rng_for(SEED, "test.stream"), block=100)
    got = [stream.next() for _ in range(350)]
    rng = rng_for(SEED, "test.stream")
    want = np.concatenate([model.sample(rng, 100) for _ in range(4)])[:350].tolist()
    assert got == want
    assert all(type(v) is float for v in got)


def test_zero_level_gives_exact_zeros():
    for name in ALL:
        model = make_noise(name, 0.0)
        x = model.sample(rng_for(SEED, "zero"), 1000)
        assert x.shape == (1000,) and not np.any(x) and not np.any(np.signbit(x))
        stream = NoiseStream(model, rng_for(SEED, "zero"), block=16)
        assert [stream.next() for _ in range(40)] == [0.0] * 40
        assert model.variance == 0.0 and model.describe() == f"{name} 0.00 deg RMS"
        with pytest.raises(ValueError):
            model.pdf(0.0)


def test_describe_names_model_and_level():
    assert make_noise("bimodal", 1.0).describe() == "bimodal 1.00 deg RMS"
    assert str(make_noise("student-t", 0.255)) == "student-t 0.26 deg RMS"


def test_unknown_name_is_a_one_line_value_error():
    with pytest.raises(ValueError) as info:
        make_noise("pink", 1.0)
    message = str(info.value)
    assert "\n" not in message and "pink" in message
    assert all(name in message for name in ALL)


@pytest.mark.parametrize("level", [-0.1, math.nan, math.inf])
def test_bad_level_is_a_value_error(level):
    with pytest.raises(ValueError, match="deg RMS"):
        make_noise("gaussian", level)


@pytest.mark.parametrize("seed, stream", [(-1, "a"), (1.5, "a"), (True, "a"), (1, ""), (1, 3)])
def test_bad_seed_or_stream_name(seed, stream):
    with pytest.raises(ValueError):
        rng_for(seed, stream)


def test_bad_block():
    with pytest.raises(ValueError):
        NoiseStream(make_noise("gaussian", 1.0), rng_for(1, "a"), block=0)


# -- the coloured (Gauss-Markov) component ----------------------------------------------------
# Oracles: the Ornstein-Uhlenbeck process's analytic variance sigma^2 and autocorrelation
# exp(-lag/tau); scipy.signal.lfilter as an independent implementation of the recursion.
# Statistical tolerances: Z = 5 standard errors of the estimators for an AR(1) sequence with
# a = exp(-dt/tau) (Bartlett): var(s^2) ~ 2 sigma^4 (1 + a^2) / ((1 - a^2) n) and
# var(rho_hat(h)) ~ [(1 + a^2)(1 - a^(2h)) / (1 - a^2) - 2 h a^(2h)] / n.

GM_N = 1_000_000


def _gm_path(rms=0.3, tau=0.05, dt=1e-3, n=GM_N, seed=SEED):
    model = GaussMarkovNoise(rms, tau, dt)
    return model, model.path(rng_for(seed, "test.gm"), n)


def _acf(x, lag):
    x = x - x.mean()
    return float(np.dot(x[:-lag], x[lag:]) / np.dot(x, x))


def test_gauss_markov_variance_and_autocorrelation_at_tau():
    model, x = _gm_path()
    a, n = math.exp(-1e-3 / 0.05), len(x)
    var_se = math.sqrt(2.0 * (1 + a * a) / ((1 - a * a) * n)) * 0.3 ** 2
    assert abs(float(np.var(x)) - 0.09) <= Z * var_se
    for h in (1, 10, 50, 150):                          # lag 50 = tau: exp(-1)
        rho_se = math.sqrt(((1 + a * a) * (1 - a ** (2 * h)) / (1 - a * a) - 2 * h * a ** (2 * h)) / n)
        assert abs(_acf(x, h) - math.exp(-h / 50)) <= Z * rho_se, h
    assert abs(_acf(x, 50) - math.exp(-1.0)) < 0.03
    assert float(model.autocorrelation(0.05)) == pytest.approx(math.exp(-1.0))


def test_gauss_markov_is_not_white_and_its_spectrum_is_first_order():
    # Welch PSD against the analytic first-order spectrum 2 sigma^2 tau / (1 + (2 pi f tau)^2)
    from scipy import signal

    model, x = _gm_path(rms=0.2, tau=0.02, n=400_000)
    f, pxx = signal.welch(x, fs=1000.0, nperseg=4096)
    sel = (f > 1.0) & (f < 100.0)
    # discrete-time AR(1) spectrum (exact for the sampled process): c^2 / |1 - a e^{-jw}|^2 / fs
    w = 2 * math.pi * f[sel] / 1000.0
    theory = 2 * model.c ** 2 / np.abs(1 - model.a * np.exp(-1j * w)) ** 2 / 1000.0
    ratio = pxx[sel] / theory
    assert 0.9 < float(np.median(ratio)) < 1.1
    assert pxx[sel][0] > 50 * pxx[sel][-1]              # coloured: far from flat


def test_gauss_markov_recursion_equals_scipy_lfilter():
    from scipy import signal

    model = GaussMarkovNoise(0.25, 0.1, 1e-3)
    x = model.path(rng_for(3, "test.gm"), 5000)
    w = rng_for(3, "test.gm").standard_normal(5000)
    y = signal.lfilter([model.c], [1.0, -model.a], w[1:], zi=[model.a * 0.25 * w[0]])[0]
    assert x[0] == 0.25 * w[0]
    np.testing.assert_allclose(x[1:], y, rtol=0, atol=1e-13)
    assert model.a == math.exp(-0.01) and model.c == pytest.approx(0.25 * math.sqrt(1 - math.exp(-0.02)))


def test_gauss_markov_stream_equals_one_path():
    model = GaussMarkovNoise(0.3, 0.05, 1e-3)
    stream = GaussMarkovStream(model, rng_for(SEED, "test.gm"), block=100)
    got = [stream.next() for _ in range(350)]
    want = model.path(rng_for(SEED, "test.gm"), 400)[:350].tolist()
    assert got == want and all(type(v) is float for v in got)


def test_gauss_markov_zero_level_and_bad_parameters():
    model = GaussMarkovNoise(0.0, 0.1)
    rng = rng_for(1, "test.gm")
    assert not np.any(model.path(rng, 100))
    assert np.array_equal(rng.random(3), rng_for(1, "test.gm").random(3))     # drew nothing
    for bad in ((-0.1, 0.1), (math.nan, 0.1), (0.1, 0.0), (0.1, -1.0), (0.1, math.inf)):
        with pytest.raises(ValueError):
            GaussMarkovNoise(*bad)
    assert GaussMarkovNoise(0.12, 0.35).describe() == "gauss-markov 0.12 deg RMS, tau 350 ms"


def test_coloured_term_leaves_the_white_streams_unchanged():
    from plant import fast as pfast
    from plant.sensors import TPS_COLOURED_STREAM

    white = make_noise("bimodal", 1.0)
    gm = GaussMarkovNoise(0.2, 0.1, 1e-3)
    c0, e0, p0 = pfast.noise_streams(9, white, 9000, 10)
    c1, e1, p1 = pfast.noise_streams(9, white, 9000, 10, coloured=gm)
    assert np.array_equal(e0, e1) and np.array_equal(p0, p1)
    # the common draws are the white ones plus the coloured path of its own stream
    path = gm.path(rng_for(9, TPS_COLOURED_STREAM), 4096)
    assert np.array_equal(c1[:4096], c0[:4096] + path)
    # and the white common stream is the one it always was (its first draws, by hand)
    assert np.array_equal(c0[:4096], white.sample(rng_for(9, "tps.common"), 4096))
