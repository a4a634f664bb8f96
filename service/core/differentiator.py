"""Real-time differentiators for dF_pneu/dt and dp_T/dt (paper §5, §7).

The observer of the paper needs the time derivatives of the pneumatic force and of
the mean pressure, computed on line from the measured chamber pressures ("sliding
mode based differentiator", §5 and §7). This module gives two interchangeable
per-sample differentiators behind one small protocol, :class:`Differentiator`:

* :class:`LevantDifferentiator` -- Levant's robust exact (sliding-mode) differentiator
  of order 1 (super-twisting), discretised implicitly so that it neither chatters nor
  loses stability at 1 kHz or across lost samples;
* :class:`LinearDifferentiator` -- a second-order state-variable filter
  ("dirty derivative") ``s·ωc²/(s² + 2ζωc s + ωc²)``, discretised exactly per sample,
  kept for comparison and as a fallback.

Both take the time stamp of every sample (``update(f, t)``), so irregular sampling and
gaps of several periods are handled without assuming a fixed period.

Which one (measured in ``tests/test_differentiator.py``, p_T = 3 bar + 0.5 bar·sin 6πt
at 1 kHz with 300 Pa white noise): Levant (L = 2Aω²) has a max error of 2.2e5 Pa/s on
dp_T/dt against 1.5e5 for the best linear filter (50 Hz). On a sudden change of slope
the linear filter recovers faster in that noise; without noise Levant is exact in finite
time where the linear filter only converges exponentially. The noise error of Levant
grows as √(L ε): set L from the signal, not larger.

Everything here is scalar Python float arithmetic; an ``update`` is one short straight
path (no call but ``math.sqrt``), see the class notes for its cost.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

from .errors import ParameterError, SampleError

__all__ = [
    "Differentiator",
    "DifferentiatorState",
    "DifferentiatorAccuracy",
    "LevantDifferentiator",
    "LinearDifferentiator",
    "LEVANT_LAMBDAS",
    "MIN_STEP_S",
]

#: Levant's standard gains ``(λ0, λ1)`` of the order-1 differentiator, λ0 multiplying
#: ``L`` in the second equation.
LEVANT_LAMBDAS: tuple[float, float] = (1.1, 1.5)

# Empirical accuracy constants of *this* discretisation with the standard λ. Measured
# as the worst error after convergence over seeded runs: sums of three sines with
# |f̈| ≤ L/2, uniform noise in [−ε, ε] for ε/(Lτ²) from 0 to 1e3, steps τ from 0.5 to
# 2 ms; the constants are 1.1-1.4 times the worst ratio seen (μ ≈ (1.2, 1.65),
# ν1 = 0.25). They are measurements, not proven bounds; see LevantDifferentiator.accuracy.
_MU_NOISE = (1.5, 2.2)
_NU_SAMPLING = (0.2, 0.5)


@dataclass(frozen=True, slots=True)
class DifferentiatorState:
    """A frozen snapshot of a differentiator.

    Attributes
    ----------
    t : float, s
        Time of the last sample taken (``nan`` before the first sample).
    value : float
        Estimate of the signal f at ``t`` (filtered value), unit of f.
    derivative : float
        Estimate of f'(t), unit of f per second.
    samples : int
        Samples taken since the last reset (the reset sample counts as one).
    """

    t: float
    value: float
    derivative: float
    samples: int


@dataclass(frozen=True, slots=True)
class DifferentiatorAccuracy:
    """Expected worst-case errors of a Levant differentiator after convergence.

    Attributes
    ----------
    value_error : float
        Expected bound of ``|z0 − f|``, unit of f.
    derivative_error : float
        Expected bound of ``|z1 − f'|``, unit of f per second.
    """

    value_error: float
    derivative_error: float


@runtime_checkable
class Differentiator(Protocol):
    """What the observer needs from a real-time differentiator.

    A differentiator starts uninitialised: its first :meth:`update` (or an explicit
    :meth:`reset`) sets the state from that sample with a zero derivative. Until then
    :attr:`value` and :attr:`derivative` are ``nan``.
    """

    def reset(self, f0: float, t0: float, derivative: float = 0.0) -> None:
        """Restart from the sample ``f0`` taken at ``t0`` (s) with the given derivative."""
        ...

    def update(self, f: float, t: float) -> float:
        """Take the sample ``f`` measured at time ``t`` (s); return the derivative estimate."""
        ...

    @property
    def value(self) -> float:
        """Current estimate of f."""
        ...

    @property
    def derivative(self) -> float:
        """Current estimate of f'."""
        ...

    def snapshot(self) -> DifferentiatorState:
        """Return the current state as a frozen record."""
        ...


#: Shortest accepted step between samples, s; closer time stamps are duplicates.
MIN_STEP_S = 1e-9


def _check_sample(f: float, t: float, t_prev: float) -> float:
    """Validate one sample and return the step ``t − t_prev`` (s); raises SampleError."""
    if not math.isfinite(f):
        raise SampleError(f"differentiator input must be finite, got {f!r}")
    if not math.isfinite(t):
        raise SampleError(f"sample time must be finite, got {t!r}")
    tau = t - t_prev
    if not tau >= MIN_STEP_S:
        raise SampleError(
            f"sample times must increase by >= {MIN_STEP_S} s: t = {t!r} after {t_prev!r}"
        )
    return tau


def _positive(name: str, value: float) -> float:
    v = float(value)
    if not (math.isfinite(v) and v > 0.0):
        raise ParameterError(f"{name} must be finite and > 0, got {value!r}")
    return v


def _non_negative(name: str, value: float) -> float:
    v = float(value)
    if not (math.isfinite(v) and v >= 0.0):
        raise ParameterError(f"{name} must be finite and >= 0, got {value!r}")
    return v


class LevantDifferentiator:
    r"""Levant's robust exact differentiator of order 1, implicit discretisation.

    Continuous-time form (Levant 1998, the super-twisting differentiator; σ = z0 − f)::

        ż0 = −λ1 L^{1/2} ⌈σ⌋^{1/2} + z1          (|f̈| ≤ L)
        ż1 = −λ0 L sign(σ)

    with ``⌈σ⌋^γ = |σ|^γ sign(σ)`` and the standard gains :data:`LEVANT_LAMBDAS`
    (1.1, 1.5). After a finite transient ``z_i = f^{(i)}`` exactly for noise-free
    continuous sampling. With bounded noise ``|η| ≤ ε`` and sampling step τ the errors
    are of order

    .. math:: |z_i − f^{(i)}| \le μ_i L^{i/2} ε^{(2−i)/2} + ν_i L τ^{2−i},

    i.e. ``|z1 − f'| ≲ μ1 √(L ε) + ν1 L τ`` (see :meth:`accuracy`).

    **Discretisation (why implicit).** The explicit Euler step of this differentiator
    "chatters": its last state jumps by ±λ0 L τ every sample and the first equation
    over-shoots when ``λ1 √(Lτ²)`` is not small, and a lost sample (τ several periods)
    can destabilise it. On the paper's p_T sine (A = 0.5 bar, ω = 6π, L = 2Aω²) at
    1 kHz without noise, explicit Euler leaves a chattering derivative error of
    8.5e4 Pa/s (9 % of Aω); the scheme below leaves 8.9e3 Pa/s (0.9 %).

    The implicit (backward-Euler, set-valued sign) discretisation of Brogliato &
    Polyakov / Mojallizadeh, Brogliato & Acary is used instead: at each step the sign
    and the square root are evaluated at the *new* error ``σ_{k+1}``, which gives the
    generalised equation

    .. math:: σ + (τ λ1 L^{1/2} |σ|^{1/2} + τ^2 λ0 L)\,s = w, \quad s ∈ \mathrm{Sgn}(σ),
              \quad w = z0_k + τ z1_k − f_{k+1}
              \qquad (1)

    solved in closed form: ``σ = 0, s = w/(τ²λ0L)`` when ``|w| ≤ τ²λ0L``, else
    ``|σ| = (τ √L ρ)²`` with ρ > 0 the root of ``ρ² + λ1 ρ + λ0 = |w|/(τ² L)`` (2),
    taken in its cancellation-free form ``ρ = 2x/(λ1 + √(λ1² + 4x))``,
    ``x = |w|/(τ²L) − λ0``. Then ``z1 ← z1 − τ λ0 L s`` and ``z0 ← f + σ`` (3).
    Properties, all tested:

    * no step-size limit: the implicit step stays bounded for any τ > 0 (checked on the
      noisy p_T sine with random steps from 1 to 10 ms), so irregular sampling and gaps
      of several periods need no special case (τ is the real time between samples);
    * no numerical chattering: noise-free, the state reaches ``σ = 0`` and stays there,
      the correction ``s`` is then continuous instead of ±1;
    * on the set ``σ = 0`` the scheme is a dead-beat observer: it is exact in finite
      steps for ramps, so its sampling error is the interpolation error,
      ``|z1 − f'| ≤ |f̈| τ/2``.

    The "filtering differentiator" of Levant (2018), which adds integral filtering
    stages against large unbounded noise, was not chosen: the pressure noise of the
    bench is small and bounded, and the gain L can be set from the physics.

    Parameters
    ----------
    lipschitz : float
        ``L``: bound of |f̈|, unit of f per s². Use :meth:`from_bounds` to set it with a
        safety factor.
    lambdas : tuple of float, optional
        ``(λ0, λ1)``; default :data:`LEVANT_LAMBDAS`.
    noise_amplitude : float, optional
        Nominal noise bound ε (unit of f) the gains were chosen for; only used as the
        default of :meth:`accuracy`.
    sample_period : float, optional
        Nominal sample period τ, s; only used as the default of :meth:`accuracy` (the
        update uses the real time stamps).

    Notes
    -----
    Cost per :meth:`update` (CPython 3.11, ``python -m bench.core_speed``): about
    0.4 µs; the constants of (1)-(3) that do not depend on τ are precomputed.

    References
    ----------
    A. Levant, "Robust exact differentiation via sliding mode technique",
    Automatica 34(3), 1998. M. R. Mojallizadeh, B. Brogliato, V. Acary,
    "Time-discretizations of differentiators: design of implicit algorithms and
    comparative analysis", Int. J. Robust Nonlinear Control 31(16), 2021. B. Brogliato,
    A. Polyakov, "Digital implementation of sliding-mode control via the implicit
    method: a tutorial", Int. J. Robust Nonlinear Control 31(9), 2021.
    """

    __slots__ = (
        "_l",
        "_lam",
        "_lam0",
        "_lam1",
        "_lam1_sq",
        "_k0",
        "_z0",
        "_z1",
        "_t",
        "_n",
        "_init",
        "_eps",
        "_tau0",
    )

    def __init__(
        self,
        lipschitz: float,
        *,
        lambdas: tuple[float, ...] | None = None,
        noise_amplitude: float = 0.0,
        sample_period: float = 1e-3,
    ) -> None:
        lip = _positive("lipschitz", lipschitz)
        lam = LEVANT_LAMBDAS if lambdas is None else tuple(float(x) for x in lambdas)
        if len(lam) != 2:
            raise ParameterError(f"lambdas needs 2 values (λ0, λ1), got {lam}")
        for i, x in enumerate(lam):
            _positive(f"lambdas[{i}]", x)
        self._l = lip
        self._lam = lam
        self._lam0 = lam[0]
        self._lam1 = lam[1]
        self._lam1_sq = lam[1] * lam[1]
        self._k0 = lam[0] * lip  # λ0 L of eq. (1)
        self._z0 = math.nan
        self._z1 = math.nan
        self._t = math.nan
        self._n = 0
        self._init = False
        self._eps = _non_negative("noise_amplitude", noise_amplitude)
        self._tau0 = _positive("sample_period", sample_period)

    # ------------------------------------------------------------------ factories
    @classmethod
    def from_bounds(
        cls,
        max_abs_second_derivative: float,
        *,
        noise_amplitude: float = 0.0,
        sample_period: float = 1e-3,
        safety_factor: float = 2.0,
    ) -> LevantDifferentiator:
        """Differentiator for a signal with ``|f̈| ≤ max_abs_second_derivative``.

        Sets ``L = safety_factor · max|f̈|``. The convergence condition of the
        super-twisting algorithm needs ``L ≥ max|f̈|`` with the standard λ; the
        default factor 2 leaves room for model error (a tracking error adds to the
        nominal trajectory's curvature) and halves the convergence time versus
        ``L = max|f̈|``, at the price of √2 more noise error.

        Parameters
        ----------
        max_abs_second_derivative : float
            Bound of |f̈|, unit of f per s² (for a sine ``A sin ωt``: ``|A| ω²``).
        noise_amplitude : float, optional
            Bound ε of the measurement noise, unit of f (≈ 3σ for Gaussian noise);
            kept as the default of :meth:`accuracy`.
        sample_period : float, optional
            Nominal sample period τ, s; kept as the default of :meth:`accuracy`.
        safety_factor : float, optional
            ``L / max|f̈|``, ≥ 1.

        Returns
        -------
        LevantDifferentiator
            Standard λ = (1.1, 1.5). Expected accuracy after convergence:
            ``|z1 − f'| ≲ 2.2 √(L ε) + 0.5 L τ``.
        """
        b = _positive("derivative bound", max_abs_second_derivative)
        sf = _positive("safety_factor", safety_factor)
        if sf < 1.0:
            raise ParameterError(f"safety_factor must be >= 1, got {sf}")
        return cls(sf * b, noise_amplitude=noise_amplitude, sample_period=sample_period)

    # ------------------------------------------------------------------ properties
    @property
    def lipschitz(self) -> float:
        """The gain L, unit of f per s²."""
        return self._l

    @property
    def lambdas(self) -> tuple[float, ...]:
        """The gains (λ0, λ1)."""
        return self._lam

    @property
    def initialized(self) -> bool:
        """True once a sample (or :meth:`reset`) has set the state."""
        return self._init

    @property
    def value(self) -> float:
        """z0 ≈ f at the last sample (``nan`` before the first)."""
        return self._z0

    @property
    def derivative(self) -> float:
        """z1 ≈ f' at the last sample (``nan`` before the first)."""
        return self._z1

    @property
    def time(self) -> float:
        """Time of the last sample, s (``nan`` before the first)."""
        return self._t

    def snapshot(self) -> DifferentiatorState:
        """Return the current state as a :class:`DifferentiatorState`."""
        return DifferentiatorState(self._t, self._z0, self._z1, self._n)

    def accuracy(
        self, noise_amplitude: float | None = None, sample_period: float | None = None
    ) -> DifferentiatorAccuracy:
        r"""Expected worst-case errors after convergence, from Levant's bounds.

        ``|z_i − f^{(i)}| ≤ μ_i L^{i/2} ε^{(2−i)/2} + ν_i L τ^{2−i}`` with empirical
        constants of this discretisation and the standard λ (μ = (1.5, 2.2),
        ν = (0.2, 0.5)). They were measured as the worst error over seeded runs with
        uniform noise in [−ε, ε] and signals with |f̈| ≤ L/2; they are not proven
        bounds. For Gaussian noise use ε ≈ 3σ.

        Parameters
        ----------
        noise_amplitude : float, optional
            ε, bound of the measurement noise, unit of f; default: the nominal one
            given at construction.
        sample_period : float, optional
            τ, s; default: the nominal one given at construction.

        Raises
        ------
        ParameterError
            For a negative ε, a non-positive τ, or non-standard λ.
        """
        eps = self._eps if noise_amplitude is None else noise_amplitude
        eps = _non_negative("noise_amplitude", eps)
        tau = _positive("sample_period", self._tau0 if sample_period is None else sample_period)
        if self._lam != LEVANT_LAMBDAS:
            raise ParameterError("accuracy constants are only known for the standard lambdas")
        lip = self._l
        mu, nu = _MU_NOISE, _NU_SAMPLING
        return DifferentiatorAccuracy(
            mu[0] * eps + nu[0] * lip * tau**2,
            mu[1] * lip**0.5 * eps**0.5 + nu[1] * lip * tau,
        )

    # ------------------------------------------------------------------ dynamics
    def reset(self, f0: float, t0: float, derivative: float = 0.0) -> None:
        """Restart from ``z0 = f0`` at time ``t0`` (s) with the given derivative.

        Raises
        ------
        SampleError
            If any argument is not finite.
        """
        for name, v in (("f0", f0), ("t0", t0), ("derivative", derivative)):
            if not math.isfinite(v):
                raise SampleError(f"reset {name} must be finite, got {v!r}")
        self._z0 = float(f0)
        self._z1 = float(derivative)
        self._t = float(t0)
        self._n = 1
        self._init = True

    def update(self, f: float, t: float) -> float:
        """Take the sample ``f`` measured at ``t`` (s) and return z1 ≈ f'(t), eqs. (1)-(3).

        The first sample after construction initialises the state (z0 = f, z1 = 0).

        Raises
        ------
        SampleError
            If ``f`` or ``t`` is not finite or ``t`` does not exceed the previous
            sample time by at least :data:`MIN_STEP_S`; the state is left unchanged.
        """
        tau = t - self._t  # nan before the first sample
        if not (tau >= MIN_STEP_S and f - f == 0.0 and t - t == 0.0):  # x − x: nan if ±inf
            if not self._init:
                self.reset(f, t)
                return self._z1
            _check_sample(f, t, self._t)  # raises
        z1 = self._z1
        k0 = self._k0
        w = self._z0 + tau * z1 - f
        tt = tau * tau
        c = tt * k0
        if -c <= w <= c:
            s = w / c
            sigma = 0.0
        else:
            h2 = tt * self._l
            x = abs(w) / h2 - self._lam0
            lam1 = self._lam1
            rho = 2.0 * x / (lam1 + math.sqrt(self._lam1_sq + 4.0 * x))  # eq. (2)
            s = 1.0 if w > 0.0 else -1.0
            sigma = s * rho * rho * h2
        z1 = z1 - tau * k0 * s
        self._z1 = z1
        self._z0 = f + sigma
        self._t = t
        self._n += 1
        return z1

    def __repr__(self) -> str:
        return f"LevantDifferentiator(lipschitz={self._l!r}, lambdas={self._lam!r})"


class LinearDifferentiator:
    r"""Second-order state-variable filter: a band-limited ("dirty") derivative.

    .. math::
        \frac{X_1}{F}(s) = \frac{ω_c^2}{s^2 + 2ζω_c s + ω_c^2}, \qquad
        \frac{X_2}{F}(s) = \frac{ω_c^2\, s}{s^2 + 2ζω_c s + ω_c^2},

    i.e. ``ẋ1 = x2``, ``ẋ2 = ωc²(f − x1) − 2ζωc x2``; ``x1`` is the filtered value
    and ``x2`` the derivative estimate. It is discretised *exactly* for an input that
    is linear between samples (first-order hold) with the real step τ of each sample:
    ``x_{k+1} = Φ(τ) x_k + Γ(τ) f_k + Λ(τ) (f_{k+1} − f_k)/τ`` with the closed-form
    2×2 matrix exponential. Consequences: a ramp gives exactly its slope after the
    transient (x1 then lags by ``2ζ/ωc · slope``), irregular steps and gaps are
    handled exactly for piecewise-linear inputs, and the coefficients are cached
    while the step stays the same (relative tolerance 1e-9).

    Accuracy, for reference (continuous-time approximations):

    * sine ``A sin ωt``: derivative gain ``|H(jω)|/ω`` and phase lag
      ``≈ 2ζω/ωc`` rad for ``ω ≪ ωc``; the error is ``≈ 2ζ Aω²/ωc`` in amplitude;
    * white noise of standard deviation σ sampled at period τ gives a derivative
      noise of standard deviation ``σ √(τ ωc³ / (4ζ))``.

    Parameters
    ----------
    cutoff_rad_s : float
        ωc, rad/s; should stay well below the Nyquist frequency π/τ.
    damping : float, optional
        ζ > 0; default 1/√2 (Butterworth).

    Notes
    -----
    Cost per :meth:`update` (CPython 3.11, ``python -m bench.core_speed``): about
    0.3 µs at a constant step; about 1 µs when the step changes every sample (the
    coefficients are then recomputed).
    """

    __slots__ = (
        "_wc",
        "_zeta",
        "_x1",
        "_x2",
        "_f",
        "_t",
        "_n",
        "_init",
        "_tau_c",
        "_coef",
    )

    def __init__(self, cutoff_rad_s: float, *, damping: float = 1.0 / math.sqrt(2.0)) -> None:
        self._wc = _positive("cutoff_rad_s", cutoff_rad_s)
        self._zeta = _positive("damping", damping)
        self._x1 = math.nan
        self._x2 = math.nan
        self._f = math.nan
        self._t = math.nan
        self._n = 0
        self._init = False
        self._tau_c = -1.0
        self._coef: tuple[float, ...] = ()

    @classmethod
    def from_bandwidth(
        cls, bandwidth_hz: float, *, damping: float = 1.0 / math.sqrt(2.0)
    ) -> LinearDifferentiator:
        """Build from the cutoff frequency in Hz (``ωc = 2π·bandwidth_hz``)."""
        return cls(2.0 * math.pi * _positive("bandwidth_hz", bandwidth_hz), damping=damping)

    @property
    def cutoff_rad_s(self) -> float:
        """ωc, rad/s."""
        return self._wc

    @property
    def damping(self) -> float:
        """ζ."""
        return self._zeta

    @property
    def initialized(self) -> bool:
        """True once a sample (or :meth:`reset`) has set the state."""
        return self._init

    @property
    def value(self) -> float:
        """x1, the low-pass filtered f (``nan`` before the first sample)."""
        return self._x1

    @property
    def derivative(self) -> float:
        """x2 ≈ f' (``nan`` before the first sample)."""
        return self._x2

    @property
    def time(self) -> float:
        """Time of the last sample, s (``nan`` before the first)."""
        return self._t

    def noise_gain(self, sample_period: float) -> float:
        """Derivative noise std per unit input noise std: ``√(τ ωc³ / (4ζ))``, 1/s."""
        tau = _positive("sample_period", sample_period)
        return math.sqrt(tau * self._wc**3 / (4.0 * self._zeta))

    def snapshot(self) -> DifferentiatorState:
        """Return the current state as a :class:`DifferentiatorState`."""
        return DifferentiatorState(self._t, self._x1, self._x2, self._n)

    def reset(self, f0: float, t0: float, derivative: float = 0.0) -> None:
        """Restart at rest on ``f0`` at ``t0`` (s): ``x1 = f0``, ``x2 = derivative``.

        Raises
        ------
        SampleError
            If any argument is not finite.
        """
        for name, v in (("f0", f0), ("t0", t0), ("derivative", derivative)):
            if not math.isfinite(v):
                raise SampleError(f"reset {name} must be finite, got {v!r}")
        self._x1 = float(f0)
        self._x2 = float(derivative)
        self._f = float(f0)
        self._t = float(t0)
        self._n = 1
        self._init = True

    def _coefficients(self, tau: float) -> tuple[float, ...]:
        r"""Φ, and the input vectors of the exact FOH discretisation for step τ.

        With ``A = [[0, 1], [−ωc², −2ζωc]]``, ``B = (0, ωc²)``:
        ``Φ = e^{Aτ}``, ``M0 = A⁻¹(Φ − I)``, ``M1 = A⁻¹(τΦ − M0)``,
        ``Γ = M0 B`` (held part), ``Λ = (τ M0 − M1) B`` (ramp part).
        """
        wc = self._wc
        zeta = self._zeta
        a = zeta * wc
        disc = zeta * zeta - 1.0
        # ec = e^{−aτ}·cos(h)(ω_d τ), es = e^{−aτ}·sin(h)(ω_d τ)/ω_d, overflow-free.
        if disc < -1e-12:
            wd = wc * math.sqrt(-disc)
            e = math.exp(-a * tau)
            ec = e * math.cos(wd * tau)
            es = e * math.sin(wd * tau) / wd
        elif disc > 1e-12:
            wd = wc * math.sqrt(disc)  # < a, so both exponents below are ≤ 0
            ep = math.exp((wd - a) * tau)
            em = math.exp(-(wd + a) * tau)
            ec = 0.5 * (ep + em)
            es = 0.5 * (ep - em) / wd
        else:
            e = math.exp(-a * tau)
            ec = e
            es = e * tau
        w2 = wc * wc
        p11 = ec + a * es
        p12 = es
        p21 = -w2 * es
        p22 = ec - a * es
        # A⁻¹ = [[−2ζ/ωc, −1/ωc²], [1, 0]]
        i11 = -2.0 * zeta / wc
        i12 = -1.0 / w2
        # M0 = A⁻¹ (Φ − I)
        d12, d22 = p12, p22 - 1.0
        m0_12 = i11 * d12 + i12 * d22
        m0_22 = d12
        # M1 = A⁻¹ (τΦ − M0); only its second column is needed.
        e12 = tau * p12 - m0_12
        e22 = tau * p22 - m0_22
        m1_12 = i11 * e12 + i12 * e22
        m1_22 = e12
        # Γ = M0 B, Λ = (τ M0 − M1) B, with B = (0, ωc²)
        g1 = m0_12 * w2
        g2 = m0_22 * w2
        l1 = (tau * m0_12 - m1_12) * w2
        l2 = (tau * m0_22 - m1_22) * w2
        return (p11, p12, p21, p22, g1, g2, l1 / tau, l2 / tau)

    def update(self, f: float, t: float) -> float:
        """Take the sample ``f`` measured at ``t`` (s) and return x2 ≈ f'(t).

        The first sample after construction initialises the state at rest on it.

        Raises
        ------
        SampleError
            If ``f`` or ``t`` is not finite or ``t`` does not exceed the previous
            sample time by at least :data:`MIN_STEP_S`; the state is left unchanged.
        """
        tau = t - self._t  # nan before the first sample
        if not (tau >= MIN_STEP_S and f - f == 0.0 and t - t == 0.0):  # x − x: nan if ±inf
            if not self._init:
                self.reset(f, t)
                return self._x2
            _check_sample(f, t, self._t)  # raises
        dtc = tau - self._tau_c
        tol = 1e-9 * tau
        if dtc > tol or dtc < -tol:  # |τ − τ_cached| > 1e-9 τ
            self._coef = self._coefficients(tau)
            self._tau_c = tau
        p11, p12, p21, p22, g1, g2, l1, l2 = self._coef
        x1 = self._x1
        x2 = self._x2
        fp = self._f
        df = f - fp
        self._x1 = p11 * x1 + p12 * x2 + g1 * fp + l1 * df
        x2 = p21 * x1 + p22 * x2 + g2 * fp + l2 * df
        self._x2 = x2
        self._f = f
        self._t = t
        self._n += 1
        return x2

    def __repr__(self) -> str:
        return f"LinearDifferentiator(cutoff_rad_s={self._wc!r}, damping={self._zeta!r})"
