"""Tests of service.core.differentiator on analytic signals (seeded, < 10 s).

Reference signal: the paper's mean-pressure trajectory p_T = 3e5 + 0.5e5·sin(6πt) Pa
(eq. 57), sampled at 1 kHz; its derivative amplitude is Aω ≈ 9.42e5 Pa/s and its
|p̈_T| ≤ Aω² ≈ 1.78e7 Pa/s².
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from numpy.typing import NDArray

from service.core.differentiator import (
    LEVANT_LAMBDAS,
    Differentiator,
    DifferentiatorState,
    LevantDifferentiator,
    LinearDifferentiator,
)
from service.core.errors import ParameterError, SampleError

Array = NDArray[np.floating[Any]]

A0 = 3.0e5
AMP = 0.5e5
OMEGA = 6.0 * math.pi
TAU = 1e-3
D1_AMP = AMP * OMEGA  # 9.42e5 Pa/s
D2_MAX = AMP * OMEGA**2  # 1.78e7 Pa/s²


def p_t(t: Array) -> tuple[Array, Array, Array]:
    """p_T, its first and second derivatives at the times t."""
    s = np.sin(OMEGA * t)
    return A0 + AMP * s, D1_AMP * np.cos(OMEGA * t), -D2_MAX * s


def run(d: Differentiator, f: Array, t: Array, d0: float | None = None) -> tuple[Array, Array]:
    """Feed (f, t); the first sample resets (with derivative d0 if given).

    Returns the value and derivative estimates after each sample.
    """
    if d0 is None:
        d.update(float(f[0]), float(t[0]))
    else:
        d.reset(float(f[0]), float(t[0]), d0)
    z0 = np.empty(f.size)
    z1 = np.empty(f.size)
    z0[0], z1[0] = d.value, d.derivative
    up = d.update
    for k, (x, tk) in enumerate(zip(f[1:].tolist(), t[1:].tolist(), strict=True), start=1):
        z1[k] = up(x, tk)
        z0[k] = d.value
    return z0, z1


def levant1() -> LevantDifferentiator:
    return LevantDifferentiator.from_bounds(D2_MAX)  # |p̈_T| ≤ Aω²


# --------------------------------------------------------------------------- sine
def test_levant_sine_noise_free() -> None:
    t = np.arange(2000) * TAU
    f, df, _ = p_t(t)
    z0, z1 = run(levant1(), f, t, d0=float(df[0]))
    m = t >= 0.5
    err = np.abs(z1 - df)[m]
    # Dead-beat on σ = 0: z1 is the backward difference, error ≤ |p̈|·τ/2 = 8.88e3 Pa/s.
    assert err.max() <= 0.5 * D2_MAX * TAU * 1.001
    assert err.max() / D1_AMP < 0.0095  # < 0.95 % of Aω = 9.42e5 Pa/s
    assert np.abs(z0 - f)[m].max() < 1e-6  # the value is exact once σ = 0 is reached


def test_linear_sine_matches_continuous_filter() -> None:
    """The exact (FOH) discretisation reproduces the continuous-time frequency response."""
    wc = 2.0 * math.pi * 50.0
    zeta = 1.0 / math.sqrt(2.0)
    t = np.arange(2000) * TAU
    f, df, _ = p_t(t)
    _, z1 = run(LinearDifferentiator(wc, damping=zeta), f, t)
    h = wc**2 / complex(wc**2 - OMEGA**2, 2.0 * zeta * wc * OMEGA)  # X2/(jω F)
    expected = abs(h - 1.0) * D1_AMP  # amplitude of z1 − f' in steady state: 8.0e4 Pa/s
    measured = np.abs(z1 - df)[t >= 1.0].max()
    assert measured == pytest.approx(expected, rel=2e-3)
    assert 7.9e4 < measured < 8.1e4  # 8.5 % of Aω: the phase lag 2ζω/ωc ≈ 0.085 rad


# --------------------------------------------------------------------------- ramp
def test_levant_ramp_exact_after_finite_time() -> None:
    slope = 2.0e5
    t = np.arange(300) * TAU
    f = A0 + slope * t
    _, z1 = run(levant1(), f, t, d0=0.0)  # starts with the wrong slope 0
    bad = np.flatnonzero(np.abs(z1 - slope) > 1e-6 * slope)
    settle = t[bad[-1] + 1]
    # Finite-time: exact slope (to 1e-6) from 7 ms on.
    assert settle <= 0.008
    assert np.abs(z1[bad[-1] + 1 :] - slope).max() <= 1e-6 * slope


def test_linear_ramp_slope_exact_but_only_asymptotically() -> None:
    slope = 2.0e5
    t = np.arange(1000) * TAU
    f = A0 + slope * t
    d = LinearDifferentiator.from_bandwidth(50.0)
    z0, z1 = run(d, f, t)
    # After 8 ms (when Levant is exact) the linear filter is still 13 % off ...
    assert abs(z1[8] - slope) > 0.12 * slope
    # ... and exact only asymptotically; its value lags by 2ζ/ωc · slope = 900 Pa.
    assert abs(z1[-1] - slope) < 1e-6 * slope
    lag = 2.0 * d.damping / d.cutoff_rad_s * slope
    assert float(f[-1] - z0[-1]) == pytest.approx(lag, rel=1e-6)


def test_levant_converges_from_wrong_state_on_sine() -> None:
    t = np.arange(1000) * TAU
    f, df, _ = p_t(t)
    # Start at the steepest point with the derivative of the wrong sign (error 2Aω).
    _, z1 = run(levant1(), f, t, d0=-float(df[0]))
    err = np.abs(z1 - df)
    bound = 0.5 * D2_MAX * TAU * 1.001
    late = np.flatnonzero(err > bound)
    # Reaches the dead-beat regime in finite time (measured 68 ms) and stays in it.
    assert t[late[-1] + 1] < 0.075
    assert err[late[-1] + 1 :].max() <= bound


# --------------------------------------------------------------------------- noise
def test_levant_noise_gaussian_within_theory() -> None:
    rng = np.random.default_rng(20240601)
    sigma = 300.0
    t = np.arange(3000) * TAU
    f, df, _ = p_t(t)
    noisy = f + rng.normal(0.0, sigma, t.size)
    m = t >= 1.0
    d1 = levant1()
    _, z1 = run(d1, noisy, t, d0=float(df[0]))
    e1 = (z1 - df)[m]
    acc1 = d1.accuracy(3.0 * sigma, TAU)
    # L = 3.55e7: measured max 2.15e5, rms 7.2e4 Pa/s (23 % / 7.7 % of Aω);
    # Levant-type bound 2.2·√(L·3σ) + 0.5·L·τ = 4.1e5 Pa/s.
    assert acc1.derivative_error == pytest.approx(4.11e5, rel=0.01)
    assert np.abs(e1).max() < 0.6 * acc1.derivative_error
    assert float(np.sqrt(np.mean(e1**2))) < 8.0e4


def test_levant_bounded_noise_scales_like_theory() -> None:
    """Uniform noise in [−ε, ε]: the error stays below accuracy() and grows like √ε."""
    rng = np.random.default_rng(8)
    t = np.arange(2500) * TAU
    f, df, _ = p_t(t)
    u = rng.uniform(-1.0, 1.0, t.size)
    m = t >= 1.0
    worst = []
    for eps in (100.0, 1000.0):
        d = levant1()
        _, z1 = run(d, f + eps * u, t, d0=float(df[0]))
        e = float(np.abs(z1 - df)[m].max())
        assert e < d.accuracy(eps, TAU).derivative_error
        worst.append(e)
    # Ten times the noise: √10 = 3.2 times the error.
    ratio = worst[1] / worst[0]
    expected = 10.0**0.5
    assert 0.6 * expected < ratio < 1.3 * expected


def test_linear_noise_gain_matches_formula() -> None:
    rng = np.random.default_rng(99)
    sigma = 300.0
    t = np.arange(20000) * TAU
    f = np.full(t.size, A0) + rng.normal(0.0, sigma, t.size)
    d = LinearDifferentiator.from_bandwidth(50.0)
    _, z1 = run(d, f, t)
    std = float(np.std(z1[500:]))
    # σ·√(τωc³/(4ζ)) = 300 · 104.7 = 3.14e4 Pa/s for the continuous filter; the FOH
    # input averages the noise between samples a little: measured 2.77e4.
    assert d.noise_gain(TAU) * sigma == pytest.approx(3.14e4, rel=0.01)
    assert 0.8 * d.noise_gain(TAU) * sigma < std < 1.05 * d.noise_gain(TAU) * sigma


@pytest.mark.parametrize("zeta", [0.3, 1.0, 1.0 / math.sqrt(2.0), 2.0])
def test_linear_damping_cases_and_long_gap(zeta: float) -> None:
    """Under-, critically and over-damped coefficients; a 100 s gap neither overflows
    nor keeps stale state (Φ(100 s) ≈ 0: the filter restarts on the new ramp)."""
    d = LinearDifferentiator(2.0 * math.pi * 30.0, damping=zeta)
    slope = 1.0e4
    t = np.arange(2000) * TAU
    _, z1 = run(d, A0 + slope * t, t)
    assert abs(z1[-1] - slope) < 1e-6 * slope
    t2 = 100.0 + np.arange(2000) * TAU
    z_after = [d.update(A0 - slope * tk, tk) for tk in t2.tolist()]
    assert all(math.isfinite(z) for z in z_after)
    assert abs(z_after[-1] + slope) < 1e-6 * slope


# --------------------------------------------------------------------------- irregular
def irregular_times(rng: np.random.Generator, n: int) -> Array:
    """1 kHz with ±0.2 ms jitter, 5 % of the samples lost, plus one 10-sample gap at 1.2 s."""
    t = np.arange(n) * TAU + rng.uniform(-2e-4, 2e-4, n)
    t[0] = 0.0
    keep = rng.random(n) > 0.05
    keep[1200:1210] = False
    keep[0] = True
    return t[keep]


def test_irregular_sampling_and_lost_samples() -> None:
    rng = np.random.default_rng(5)
    t = irregular_times(rng, 2000)
    f, df, _ = p_t(t)
    steps = np.diff(t, prepend=-TAU)
    assert steps.max() > 0.011  # the long gap is there
    m = t >= 0.5
    gap = (t > 1.2) & (t < 1.25)
    # Levant: outside the gap the error keeps the dead-beat bound |p̈|·τ_k/2 of its own
    # step (measured max 2.3e4 Pa/s, 2.5 % of Aω); right after the 11.6 ms gap it is the
    # chord error 6.8e4 Pa/s, back under 1e4 three samples later.
    _, z1 = run(levant1(), f, t, d0=float(df[0]))
    err = np.abs(z1 - df)
    assert np.all(err[m & ~gap] <= 0.5 * D2_MAX * np.maximum(steps, np.roll(steps, 1))[m & ~gap])
    assert err[m & ~gap].max() < 0.03 * D1_AMP
    assert err[gap].max() < 0.08 * D1_AMP
    # Linear: same phase-lag error as with regular sampling (8.0e4 Pa/s), not worse.
    _, z3 = run(LinearDifferentiator.from_bandwidth(50.0), f, t)
    assert np.abs(z3 - df)[t >= 1.0].max() < 8.1e4


def test_large_random_steps_stay_bounded() -> None:
    """Steps drawn in [1, 10] ms (100 to 1000 Hz), 300 Pa uniform noise: no blow-up."""
    rng = np.random.default_rng(22)
    t = np.concatenate(([0.0], np.cumsum(rng.uniform(1e-3, 1e-2, 1500))))
    f, df, _ = p_t(t)
    _, z1 = run(levant1(), f + rng.uniform(-300.0, 300.0, t.size), t, d0=float(df[0]))
    err = np.abs(z1 - df)[t > 2.0]
    # measured: 0.19 Aω, the interpolation errors of the long steps (|p̈|·τ/2 = 0.16 Aω
    # for τ = 10 ms).
    assert err.max() < 0.25 * D1_AMP


def test_irregular_sampling_with_noise() -> None:
    rng = np.random.default_rng(11)
    t = irregular_times(rng, 3000)
    f, df, _ = p_t(t)
    eps = 900.0
    noisy = f + rng.uniform(-eps, eps, t.size)
    d = levant1()
    _, z1 = run(d, noisy, t, d0=float(df[0]))
    err = np.abs(z1 - df)[t >= 1.0]
    assert err.max() < d.accuracy(eps, 2.0 * TAU).derivative_error


# --------------------------------------------------------------------------- slope step
def test_step_in_slope_levant_vs_linear() -> None:
    """A slope change of Aω = 9.42e5 Pa/s at 0.5 s, 300 Pa white noise, 10 seeds.

    Both are tuned for the p_T sine: Levant from its bound (L = 2Aω²), the linear filter
    at 50 Hz (the best max error on the noisy sine among 30-90 Hz). Measured, honestly:
    noise-free, Levant is exact (1e-6) 34 ms after the kink while the linear filter is
    still 0.07 % off then and needs 63 ms; with 300 Pa noise the linear filter is
    *better* here: mean |error| over the 100 ms after the kink 6.1e4 (linear) vs
    1.4e5 Pa/s (Levant), and
    2.2e4 vs 3.7e4 Pa/s in steady state. Levant's noise error grows as √(L ε) and this
    L is set by the sine's curvature, not by the slope step.
    """
    slope = D1_AMP
    t = np.arange(1000) * TAU
    kink = 500
    f = A0 + np.where(t > t[kink], slope * (t - t[kink]), 0.0)
    truth = np.where(t > t[kink], slope, 0.0)
    # Noise-free: finite-time exactness versus exponential convergence.
    _, zl = run(levant1(), f, t)
    _, zf = run(LinearDifferentiator.from_bandwidth(50.0), f, t)
    after = kink + 34
    assert np.abs(zl[after:] - slope).max() < 1e-6 * slope
    assert abs(zf[after] - slope) > 5e-4 * slope
    assert np.flatnonzero(np.abs(zf - slope) > 1e-6 * slope)[-1] - kink > 55
    # With noise.
    trans_l, trans_f, steady_l, steady_f = [], [], [], []
    for seed in range(10):
        noise = np.random.default_rng(100 + seed).normal(0.0, 300.0, t.size)
        _, zl = run(levant1(), f + noise, t)
        _, zf = run(LinearDifferentiator.from_bandwidth(50.0), f + noise, t)
        el, ef = np.abs(zl - truth), np.abs(zf - truth)
        trans_l.append(el[kink + 1 : kink + 101].mean())
        trans_f.append(ef[kink + 1 : kink + 101].mean())
        steady_l.append(el[kink + 101 :].mean())
        steady_f.append(ef[kink + 101 :].mean())
    assert np.mean(trans_f) < 0.6 * np.mean(trans_l)
    assert np.mean(steady_f) < 0.8 * np.mean(steady_l)
    assert 1.2e5 < np.mean(trans_l) < 1.6e5
    assert 5.0e4 < np.mean(trans_f) < 7.0e4


# --------------------------------------------------------------------------- reset / errors
@pytest.mark.parametrize(
    "make",
    [levant1, lambda: LinearDifferentiator.from_bandwidth(40.0)],
    ids=["levant", "linear"],
)
def test_reset_and_initialisation(make: Callable[[], Differentiator]) -> None:
    d = make()
    assert isinstance(d, Differentiator)
    assert math.isnan(d.value) and math.isnan(d.derivative)
    assert d.update(1.0e5, 10.0) == 0.0  # the first sample initialises
    assert d.value == 1.0e5
    s0 = d.snapshot()
    assert isinstance(s0, DifferentiatorState) and s0.samples == 1 and s0.t == 10.0
    with pytest.raises(AttributeError):
        s0.value = 0.0  # type: ignore[misc]
    d.reset(2.0e5, 3.0, 1.0e4)
    assert (d.value, d.derivative, d.snapshot().t, d.snapshot().samples) == (2.0e5, 1.0e4, 3.0, 1)
    # After a reset the history is gone: identical output to a fresh instance.
    t = 3.0 + np.arange(1, 200) * TAU
    f = 2.0e5 + 1.0e4 * (t - 3.0) + 50.0 * np.sin(40.0 * t)
    out = [d.update(x, tk) for x, tk in zip(f.tolist(), t.tolist(), strict=True)]
    fresh = make()
    fresh.reset(2.0e5, 3.0, 1.0e4)
    out2 = [fresh.update(x, tk) for x, tk in zip(f.tolist(), t.tolist(), strict=True)]
    assert out == out2
    assert d.snapshot().samples == 200


@pytest.mark.parametrize(
    "make",
    [levant1, lambda: LinearDifferentiator.from_bandwidth(40.0)],
    ids=["levant", "linear"],
)
def test_bad_samples_raise_and_leave_state(make: Callable[[], Differentiator]) -> None:
    d = make()
    d.reset(1.0e5, 0.0)
    d.update(1.001e5, 1e-3)
    before = d.snapshot()
    for f, t in [
        (math.nan, 2e-3),
        (math.inf, 2e-3),
        (-math.inf, 2e-3),
        (1.0e5, math.nan),
        (1.0e5, math.inf),
        (1.0e5, 1e-3),  # repeated time
        (1.0e5, 1e-3 + 1e-12),  # a duplicate (step < MIN_STEP_S = 1 ns)
        (1.0e5, 0.5e-3),  # time going back
    ]:
        with pytest.raises(SampleError):
            d.update(f, t)
        assert d.snapshot() == before
    with pytest.raises(SampleError):
        d.reset(math.nan, 0.0)
    with pytest.raises(ValueError):  # SampleError is a ValueError
        d.update(math.nan, 3e-3)
    d.update(1.002e5, 2e-3)
    assert d.snapshot().samples == before.samples + 1


# --------------------------------------------------------------------------- gains
def test_from_bounds_gains_and_accuracy() -> None:
    d = LevantDifferentiator.from_bounds(D2_MAX, noise_amplitude=900.0, sample_period=TAU)
    assert d.lambdas == LEVANT_LAMBDAS == (1.1, 1.5)
    assert d.lipschitz == pytest.approx(2.0 * D2_MAX)
    d3 = LevantDifferentiator.from_bounds(D2_MAX, safety_factor=3.0)
    assert d3.lipschitz == pytest.approx(3.0 * D2_MAX)
    # accuracy() defaults to the nominal noise and period given to from_bounds.
    assert d.accuracy() == d.accuracy(900.0, TAU)
    assert d.accuracy().derivative_error == pytest.approx(
        2.2 * math.sqrt(2.0 * D2_MAX * 900.0) + 0.5 * 2.0 * D2_MAX * TAU
    )
    acc = d.accuracy(0.0, TAU)  # noise-free: only the sampling term 0.5·L·τ
    assert acc.derivative_error == pytest.approx(0.5 * 2.0 * D2_MAX * TAU)
    assert acc.value_error == pytest.approx(0.2 * 2.0 * D2_MAX * TAU**2)
    for bad in (
        lambda: LevantDifferentiator.from_bounds(-1.0),
        lambda: LevantDifferentiator.from_bounds(math.nan),
        lambda: LevantDifferentiator.from_bounds(1.0, safety_factor=0.5),
        lambda: LevantDifferentiator.from_bounds(1.0, noise_amplitude=-1.0),
        lambda: LevantDifferentiator.from_bounds(1.0, sample_period=0.0),
        lambda: LevantDifferentiator(1.0, lambdas=(1.1,)),
        lambda: LevantDifferentiator(1.0, lambdas=(1.1, 2.12, 2.0)),
        lambda: LevantDifferentiator(1.0, lambdas=(1.1, -1.0)),
        lambda: LinearDifferentiator(0.0),
        lambda: LinearDifferentiator.from_bandwidth(10.0, damping=-1.0),
        lambda: LevantDifferentiator(1.0, lambdas=(1.2, 1.6)).accuracy(1.0),
    ):
        with pytest.raises(ParameterError):
            bad()


# --------------------------------------------------------------------------- cost
def _cost_us(d: Differentiator, jitter: bool) -> float:
    n = 5000
    rng = np.random.default_rng(0)
    ts = (np.arange(1, n + 1) * TAU + (rng.uniform(0, 1e-4, n) if jitter else 0.0)).tolist()
    fs = (A0 + AMP * np.sin(OMEGA * np.asarray(ts)) + rng.normal(0, 300.0, n)).tolist()
    best = math.inf
    for _ in range(5):
        d.reset(A0, 0.0)
        up = d.update
        t0 = time.perf_counter()
        for x, tk in zip(fs, ts, strict=True):
            up(x, tk)
        best = min(best, (time.perf_counter() - t0) / n * 1e6)
    return best


def test_cost_per_update() -> None:
    """Budget 5 µs per update; measured ~0.4 (Levant), 0.3 (linear, constant step) and
    1.0 µs (linear, a new step every sample: its coefficients are recomputed)."""
    assert _cost_us(levant1(), jitter=True) < 5.0
    assert _cost_us(LinearDifferentiator.from_bandwidth(50.0), jitter=False) < 5.0
    assert _cost_us(LinearDifferentiator.from_bandwidth(50.0), jitter=True) < 5.0


# --------------------------------------------------------------------------- equivalence
class _SlowLevant:
    """The update of the first implementation (before the per-sample path was trimmed),
    kept as the reference: the fast one must give the same numbers, bit for bit."""

    def __init__(self, lip: float) -> None:
        self.lip, self.lam = lip, (1.1, 1.5)
        self.k0 = self.lam[0] * lip
        self.z0 = self.z1 = self.t = math.nan

    def update(self, f: float, t: float) -> float:
        if math.isnan(self.t):
            self.z0, self.z1, self.t = f, 0.0, t
            return self.z1
        tau = t - self.t
        z1 = self.z1
        w = self.z0 + tau * z1 - f
        c = tau * tau * self.k0
        if -c <= w <= c:
            s = w / c
            sigma = 0.0
        else:
            h2 = tau * tau * self.lip
            x = abs(w) / h2 - self.lam[0]
            rho = 2.0 * x / (self.lam[1] + math.sqrt(self.lam[1] * self.lam[1] + 4.0 * x))
            s = 1.0 if w > 0.0 else -1.0
            sigma = s * rho * rho * h2
        self.z1 = z1 - tau * self.k0 * s
        self.z0 = f + sigma
        self.t = t
        return self.z1


class _SlowLinear:
    """Reference update of the linear filter (first implementation, same coefficients)."""

    def __init__(self, fast: LinearDifferentiator) -> None:
        self.coefficients = fast._coefficients  # the closed-form Φ, Γ, Λ are not at issue
        self.x1 = self.x2 = self.f = self.t = math.nan
        self.tau_c = -1.0
        self.coef: tuple[float, ...] = ()

    def update(self, f: float, t: float) -> float:
        if math.isnan(self.t):
            self.x1, self.x2, self.f, self.t = f, 0.0, f, t
            return self.x2
        tau = t - self.t
        if abs(tau - self.tau_c) > 1e-9 * tau:
            self.coef = self.coefficients(tau)
            self.tau_c = tau
        p11, p12, p21, p22, g1, g2, l1, l2 = self.coef
        x1, x2, fp = self.x1, self.x2, self.f
        df = f - fp
        self.x1 = p11 * x1 + p12 * x2 + g1 * fp + l1 * df
        self.x2 = p21 * x1 + p22 * x2 + g2 * fp + l2 * df
        self.f, self.t = f, t
        return self.x2


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_fast_updates_equal_the_reference(seed: int) -> None:
    """Seeded jittered, lossy, noisy p_T and force-like signals with steps, 2 ns to 0.2 s
    time steps and repeated τ: the per-sample paths give exactly the reference numbers."""
    rng = np.random.default_rng(seed)
    n = 4000
    steps = np.where(rng.random(n) < 0.6, TAU, rng.choice([2e-9, 1e-4, 2e-3, 0.05, 0.2], n))
    t = np.cumsum(steps * (1.0 + rng.uniform(-0.2, 0.2, n) * (rng.random(n) < 0.3)))
    f = A0 + AMP * np.sin(OMEGA * t) + rng.normal(0.0, 300.0, n) + 2e4 * (t > t[n // 2])
    ts, fs = t.tolist(), f.tolist()
    for fast, slow in (
        (levant1(), _SlowLevant(2.0 * D2_MAX)),
        (LevantDifferentiator(5.0e3), _SlowLevant(5.0e3)),  # mostly outside σ = 0
    ):
        assert [fast.update(x, tk) for x, tk in zip(fs, ts, strict=True)] == [
            slow.update(x, tk) for x, tk in zip(fs, ts, strict=True)
        ]
        assert fast.value == slow.z0
    lin = LinearDifferentiator.from_bandwidth(30.0)
    ref = _SlowLinear(lin)
    assert [lin.update(x, tk) for x, tk in zip(fs, ts, strict=True)] == [
        ref.update(x, tk) for x, tk in zip(fs, ts, strict=True)
    ]
    assert lin.value == ref.x1
