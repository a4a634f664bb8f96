"""Real-time differentiators for dF_pneu/dt and dp_T/dt (paper §5, §7).

The observer of the paper needs the time derivatives of the pneumatic force and of
the mean pressure, computed on line from the measured chamber pressures ("sliding
mode based differentiator", §5 and §7). This module gives two interchangeable
per-sample differentiators behind one small protocol, :class:`Differentiator`:

* :class:`LevantDifferentiator` -- Levant's robust exact (sliding-mode) differentiator
  of order 1 or 2, discretised implicitly so that it neither chatters nor loses
  stability at 1 kHz or across lost samples;
* :class:`LinearDifferentiator` -- a second-order state-variable filter
  ("dirty derivative") ``s·ωc²/(s² + 2ζωc s + ωc²)``, discretised exactly per sample,
  kept for comparison and as a fallback.

Both take the time stamp of every sample (``update(f, t)``), so irregular sampling and
gaps of several periods are handled without assuming a fixed period.

Which one (measured in ``tests/test_differentiator.py``, p_T = 3 bar + 0.5 bar·sin 6πt
at 1 kHz with 300 Pa white noise): order-2 Levant (L = 2Aω³) is the most accurate on
dp_T/dt (max error 9.5e4 Pa/s, 10 % of Aω) against 1.5e5 for the best linear filter
(50 Hz) and 2.2e5 for order-1 Levant (L = 2Aω²). On a sudden change of slope the
linear filter recovers faster in that noise; without noise Levant is exact in finite
time where the linear filter only converges exponentially. The noise error of Levant
grows as √(L ε) (order 1) or L^{1/3} ε^{2/3} (order 2): set L from the signal, not
larger.

Helpers derive the Lipschitz constant ``L`` (the bound on the highest derivative that
the differentiator does not estimate) from physical quantities:
:func:`sinusoid_derivative_bound`, :func:`slew_limited_second_derivative_bound`,
:func:`chamber_pressure_rate_bound` and :func:`force_rate_bound`.

Everything here is scalar Python float arithmetic with :mod:`math`; one ``update``
costs 0.5-1.5 µs on the reference machine, see the class docstrings.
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
    "sinusoid_derivative_bound",
    "slew_limited_second_derivative_bound",
    "chamber_pressure_rate_bound",
    "force_rate_bound",
]

#: Levant's standard gains λ, non-recursive form, indexed by order n:
#: ``(λ0, …, λn)`` with λ0 multiplying ``L`` in the last (highest) equation.
#: n = 1: (1.1, 1.5); n = 2: (1.1, 2.12, 2.0) (Levant 2003 recursive set (1.1, 1.5, 2)
#: rewritten non-recursively: λ̃1 = λ1·λ2^{1/2} = 1.5·√2 ≈ 2.12).
LEVANT_LAMBDAS: dict[int, tuple[float, ...]] = {
    1: (1.1, 1.5),
    2: (1.1, 2.12, 2.0),
}

# Empirical accuracy constants of *this* discretisation with the standard λ. Measured
# as the worst error after convergence over seeded runs: sums of three sines with
# |f^{(n+1)}| ≤ L/2, uniform noise in [−ε, ε] for ε/(Lτ^{n+1}) from 0 to 1e3, steps τ
# from 0.5 to 2 ms; the constants are 1.1-1.4 times the worst ratio seen (worst seen
# for order 1: μ ≈ (1.2, 1.65), ν1 = 0.25; order 2: μ ≈ (1.55, 2.9, 2.35), ν = (-, 0.17,
# 0.5)). They are measurements, not proven bounds; see LevantDifferentiator.accuracy.
_MU_NOISE: dict[int, tuple[float, ...]] = {
    1: (1.5, 2.2),
    2: (2.0, 3.5, 3.0),
}
_NU_SAMPLING: dict[int, tuple[float, ...]] = {
    1: (0.2, 0.5),
    2: (0.2, 0.4, 1.0),
}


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
    second_derivative : float or None
        Estimate of f''(t), unit of f per s², or ``None`` when the differentiator
        does not estimate it (order-1 Levant, linear filter).
    samples : int
        Samples taken since the last reset (the reset sample counts as one).
    """

    t: float
    value: float
    derivative: float
    second_derivative: float | None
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
    second_derivative_error : float or None
        Expected bound of ``|z2 − f''|`` (order 2 only), unit of f per s².
    """

    value_error: float
    derivative_error: float
    second_derivative_error: float | None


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
    r"""Levant's robust exact differentiator, order 1 or 2, implicit discretisation.

    Continuous-time form (Levant 1998, 2003; non-recursive form, σ = z0 − f)::

        order 1 (|f̈| ≤ L):                order 2 (|f'''| ≤ L):
        ż0 = −λ1 L^{1/2} ⌈σ⌋^{1/2} + z1     ż0 = −λ2 L^{1/3} ⌈σ⌋^{2/3} + z1
        ż1 = −λ0 L sign(σ)                 ż1 = −λ1 L^{2/3} ⌈σ⌋^{1/3} + z2
                                           ż2 = −λ0 L sign(σ)

    with ``⌈σ⌋^γ = |σ|^γ sign(σ)`` and the standard gains :data:`LEVANT_LAMBDAS`
    (1.1, 1.5) and (1.1, 2.12, 2). After a finite transient ``z_i = f^{(i)}`` exactly
    for noise-free continuous sampling. With bounded noise ``|η| ≤ ε`` and sampling
    step τ the errors are of order

    .. math:: |z_i − f^{(i)}| \le μ_i L^{i/(n+1)} ε^{(n+1−i)/(n+1)} + ν_i L τ^{n+1−i},

    i.e. for order 1 ``|z1 − f'| ≲ μ1 √(L ε) + ν1 L τ`` (see :meth:`accuracy`).

    **Discretisation (why implicit).** The explicit Euler step of this differentiator
    "chatters": its last state jumps by ±λ0 L τ every sample and the first equation
    over-shoots when ``λ1 √(Lτ²)`` is not small, and a lost sample (τ several periods)
    can destabilise it. On the paper's p_T sine (A = 0.5 bar, ω = 6π, L = 2Aω²) at
    1 kHz without noise, explicit Euler leaves a chattering derivative error of
    8.5e4 Pa/s (9 % of Aω); the scheme below leaves 8.9e3 Pa/s (0.9 %).

    The implicit (backward-Euler, set-valued sign) discretisation of Brogliato &
    Polyakov / Mojallizadeh, Brogliato & Acary is used instead: at each
    step the sign and the fractional powers are evaluated at the *new* error
    ``σ_{k+1}``, which gives the generalised equation (order 1)

    .. math:: σ + (τ λ1 L^{1/2} |σ|^{1/2} + τ^2 λ0 L)\,s = w, \quad s ∈ \mathrm{Sgn}(σ),
              \quad w = z0_k + τ z1_k − f_{k+1}

    solved in closed form: ``σ = 0, s = w/(τ²λ0L)`` when ``|w| ≤ τ²λ0L``, else
    ``|σ|^{1/2}`` is the positive root of a quadratic (order 1) or of a cubic (order 2,
    solved by Cardano plus one Newton polish). Properties, all tested:

    * no step-size limit: the implicit step stays bounded for any τ > 0 (not proven
      here for this variant; checked on the noisy p_T sine with random steps from
      0.1 ms to 0.1 s, both orders), so irregular sampling and gaps of several periods
      need no special case (τ is the real time between samples);
    * no numerical chattering: noise-free, the state reaches ``σ = 0`` and stays there,
      the correction ``s`` is then continuous instead of ±1;
    * on the set ``σ = 0`` the scheme is a dead-beat observer: it is exact in finite
      steps for polynomials of degree ≤ n (ramps for n = 1, parabolas for n = 2), so
      its sampling error is the interpolation error, ``|z1 − f'| ≤ |f̈| τ/2`` (n = 1),
      ``|z1 − f'| ≲ |f'''| τ²/3`` (n = 2).

    The τ² and τ³ terms of the correction (which any consistent scheme may choose)
    are set for that dead-beat property: for order 2 the correction vector is
    ``(τ k2 r² + τ² k1 r + τ³ k0, τ k1 r + 1.5 τ² k0, τ k0)·s`` with ``r = |σ|^{1/3}``
    after an exact Taylor prediction ``z0 + τ z1 + τ² z2/2``, ``z1 + τ z2``. (The
    "exact zero-order-hold" weights ``τ²/2, τ³/6`` make the dynamics on ``σ = 0``
    marginally stable for order 1 (eigenvalue −1, the derivative oscillates) and
    unstable for order 2 (eigenvalue −2 − √3); a backward-Euler prediction is dead-beat
    too but biased by ``f̈ τ/2`` on parabolas.) This choice of the higher-order terms
    is this module's, not a published scheme; for order 1 it coincides with the plain
    implicit Euler scheme.

    The "filtering differentiator" of Levant (2018), which adds integral filtering
    stages against large unbounded noise, was not chosen: the pressure noise of the
    bench is small and bounded, and the gain L can be set from the physics.

    Parameters
    ----------
    lipschitz : float
        ``L``: bound of |f^{(n+1)}| (|f̈| for order 1, |f'''| for order 2), unit of f
        per s^{n+1}. Use :meth:`from_bounds` to set it with a safety factor.
    order : {1, 2}
        Differentiation order n; order 2 also estimates f'' and is more accurate on
        f' in noise for smooth signals.
    lambdas : tuple of float, optional
        ``(λ0, …, λn)``; default :data:`LEVANT_LAMBDAS` ``[order]``.
    noise_amplitude : float, optional
        Nominal noise bound ε (unit of f) the gains were chosen for; only used as the
        default of :meth:`accuracy`.
    sample_period : float, optional
        Nominal sample period τ, s; only used as the default of :meth:`accuracy` (the
        update uses the real time stamps).

    Notes
    -----
    Cost per :meth:`update` on the reference machine (CPython 3.11, measured with
    ``perf_counter`` over 5000 calls, best of 5, see ``tests/test_differentiator.py``):
    about 0.7 µs for order 1 and 1.5 µs for order 2.

    References
    ----------
    A. Levant, "Robust exact differentiation via sliding mode technique",
    Automatica 34(3), 1998. A. Levant, "Higher-order sliding modes, differentiation and
    output-feedback control", Int. J. Control 76(9-10), 2003. M. R. Mojallizadeh,
    B. Brogliato, V. Acary, "Time-discretizations of differentiators: design of
    implicit algorithms and comparative analysis", Int. J. Robust Nonlinear Control
    31(16), 2021. B. Brogliato, A. Polyakov, "Digital implementation of sliding-mode
    control via the implicit method: a tutorial", Int. J. Robust Nonlinear Control
    31(9), 2021.
    """

    __slots__ = (
        "_order",
        "_l",
        "_lam",
        "_k0",
        "_k1",
        "_k2",
        "_z0",
        "_z1",
        "_z2",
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
        order: int = 1,
        lambdas: tuple[float, ...] | None = None,
        noise_amplitude: float = 0.0,
        sample_period: float = 1e-3,
    ) -> None:
        if order not in LEVANT_LAMBDAS:
            raise ParameterError(f"order must be 1 or 2, got {order!r}")
        lip = _positive("lipschitz", lipschitz)
        lam = LEVANT_LAMBDAS[order] if lambdas is None else tuple(float(x) for x in lambdas)
        if len(lam) != order + 1:
            raise ParameterError(f"lambdas needs {order + 1} values for order {order}, got {lam}")
        for i, x in enumerate(lam):
            _positive(f"lambdas[{i}]", x)
        self._order = order
        self._l = lip
        self._lam = lam
        # k_i = λ_i L^{(n+1-i)/(n+1)} multiplies the power |σ|^{i/(n+1)} in ż_{n−i}.
        self._k0 = lam[0] * lip
        if order == 1:
            self._k1 = lam[1] * math.sqrt(lip)
            self._k2 = 0.0
        else:
            self._k1 = lam[1] * lip ** (2.0 / 3.0)
            self._k2 = lam[2] * lip ** (1.0 / 3.0)
        self._z0 = math.nan
        self._z1 = math.nan
        self._z2 = math.nan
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
        """First-order differentiator for a signal with ``|f̈| ≤ max_abs_second_derivative``.

        Sets ``L = safety_factor · max|f̈|``. The convergence condition of the
        super-twisting algorithm needs ``L ≥ max|f̈|`` with the standard λ; the
        default factor 2 leaves room for model error (a tracking error adds to the
        nominal trajectory's curvature) and halves the convergence time versus
        ``L = max|f̈|``, at the price of √2 more noise error.

        Parameters
        ----------
        max_abs_second_derivative : float
            Bound of |f̈|, unit of f per s² (see :func:`sinusoid_derivative_bound`,
            :func:`slew_limited_second_derivative_bound`).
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
            Order 1, standard λ = (1.1, 1.5). Expected accuracy after convergence:
            ``|z1 − f'| ≲ 2.2 √(L ε) + 0.5 L τ``.
        """
        return cls._from_bound(
            max_abs_second_derivative, 1, noise_amplitude, sample_period, safety_factor
        )

    @classmethod
    def from_bounds_order2(
        cls,
        max_abs_third_derivative: float,
        *,
        noise_amplitude: float = 0.0,
        sample_period: float = 1e-3,
        safety_factor: float = 2.0,
    ) -> LevantDifferentiator:
        """Second-order differentiator for a signal with ``|f'''| ≤ max_abs_third_derivative``.

        Sets ``L = safety_factor · max|f'''|`` (same reasoning as :meth:`from_bounds`).
        Expected accuracy after convergence:
        ``|z1 − f'| ≲ 3.5 L^{1/3} ε^{2/3} + 0.4 L τ²``,
        ``|z2 − f''| ≲ 3 L^{2/3} ε^{1/3} + 1.0 L τ``.
        """
        return cls._from_bound(
            max_abs_third_derivative, 2, noise_amplitude, sample_period, safety_factor
        )

    @classmethod
    def _from_bound(
        cls, bound: float, order: int, noise: float, period: float, safety: float
    ) -> LevantDifferentiator:
        b = _positive("derivative bound", bound)
        sf = _positive("safety_factor", safety)
        if sf < 1.0:
            raise ParameterError(f"safety_factor must be >= 1, got {sf}")
        return cls(sf * b, order=order, noise_amplitude=noise, sample_period=period)

    # ------------------------------------------------------------------ properties
    @property
    def order(self) -> int:
        """Differentiation order n (1 or 2)."""
        return self._order

    @property
    def lipschitz(self) -> float:
        """The gain L, unit of f per s^{n+1}."""
        return self._l

    @property
    def lambdas(self) -> tuple[float, ...]:
        """The gains (λ0, …, λn)."""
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
    def second_derivative(self) -> float | None:
        """z2 ≈ f'' for order 2, ``None`` for order 1."""
        return self._z2 if self._order == 2 else None

    @property
    def time(self) -> float:
        """Time of the last sample, s (``nan`` before the first)."""
        return self._t

    def snapshot(self) -> DifferentiatorState:
        """Return the current state as a :class:`DifferentiatorState`."""
        return DifferentiatorState(self._t, self._z0, self._z1, self.second_derivative, self._n)

    def accuracy(
        self, noise_amplitude: float | None = None, sample_period: float | None = None
    ) -> DifferentiatorAccuracy:
        r"""Expected worst-case errors after convergence, from Levant's bounds.

        ``|z_i − f^{(i)}| ≤ μ_i L^{i/(n+1)} ε^{(n+1−i)/(n+1)} + ν_i L τ^{n+1−i}``
        with empirical constants of this discretisation and the standard λ
        (order 1: μ = (1.5, 2.2), ν = (0.2, 0.5); order 2: μ = (2.0, 3.5, 3.0),
        ν = (0.2, 0.4, 1.0)). They were measured as the worst error over seeded runs
        with uniform noise in [−ε, ε] and signals with |f^{(n+1)}| ≤ L/2; they are not
        proven bounds. For Gaussian noise use ε ≈ 3σ.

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
        n = self._order
        if self._lam != LEVANT_LAMBDAS[n]:
            raise ParameterError("accuracy constants are only known for the standard lambdas")
        lip = self._l
        mu = _MU_NOISE[n]
        nu = _NU_SAMPLING[n]
        errs = [
            mu[i] * lip ** (i / (n + 1)) * eps ** ((n + 1 - i) / (n + 1))
            + nu[i] * lip * tau ** (n + 1 - i)
            for i in range(n + 1)
        ]
        return DifferentiatorAccuracy(errs[0], errs[1], errs[2] if n == 2 else None)

    # ------------------------------------------------------------------ dynamics
    def reset(
        self,
        f0: float,
        t0: float,
        derivative: float = 0.0,
        second_derivative: float = 0.0,
    ) -> None:
        """Restart from ``z0 = f0`` at time ``t0`` (s) with the given derivatives.

        Raises
        ------
        SampleError
            If any argument is not finite.
        """
        for name, v in (
            ("f0", f0),
            ("t0", t0),
            ("derivative", derivative),
            ("second_derivative", second_derivative),
        ):
            if not math.isfinite(v):
                raise SampleError(f"reset {name} must be finite, got {v!r}")
        self._z0 = float(f0)
        self._z1 = float(derivative)
        self._z2 = float(second_derivative) if self._order == 2 else math.nan
        self._t = float(t0)
        self._n = 1
        self._init = True

    def update(self, f: float, t: float) -> float:
        """Take the sample ``f`` measured at ``t`` (s) and return z1 ≈ f'(t).

        The first sample after construction initialises the state (z0 = f, z1 = 0).

        Raises
        ------
        SampleError
            If ``f`` or ``t`` is not finite or ``t`` does not exceed the previous
            sample time by at least :data:`MIN_STEP_S`; the state is left unchanged.
        """
        if not self._init:
            self.reset(f, t)
            return self._z1
        tau = _check_sample(f, t, self._t)
        lip = self._l
        if self._order == 1:
            z1 = self._z1
            w = self._z0 + tau * z1 - f
            c = tau * tau * self._k0
            if -c <= w <= c:
                s = w / c
                sigma = 0.0
            else:
                # |σ| = (τ √L ρ)², ρ > 0 root of ρ² + λ1 ρ + λ0 = |w|/(τ² L).
                h2 = tau * tau * lip
                lam = self._lam
                x = abs(w) / h2 - lam[0]
                rho = 2.0 * x / (lam[1] + math.sqrt(lam[1] * lam[1] + 4.0 * x))
                s = 1.0 if w > 0.0 else -1.0
                sigma = s * rho * rho * h2
            self._z1 = z1 - tau * self._k0 * s
            self._z0 = f + sigma
        else:
            z1 = self._z1
            z2 = self._z2
            w = self._z0 + tau * (z1 + 0.5 * tau * z2) - f
            tau3 = tau * tau * tau
            c = tau3 * self._k0
            if -c <= w <= c:
                s = w / c
                r = 0.0
                sigma = 0.0
            else:
                # r = |σ|^{1/3} = τ L^{1/3} ρ, ρ > 0 root of ρ³ + λ2ρ² + λ1ρ + λ0 = |w|/(τ³L).
                rho = _cubic_root(self._lam, abs(w) / (tau3 * lip))
                s = 1.0 if w > 0.0 else -1.0
                r = tau * math.cbrt(lip) * rho
                sigma = s * r * r * r
            self._z2 = z2 - tau * self._k0 * s
            self._z1 = z1 + tau * z2 - (tau * self._k1 * r + 1.5 * tau * tau * self._k0) * s
            self._z0 = f + sigma
        self._t = t
        self._n += 1
        return self._z1

    def __repr__(self) -> str:
        return (
            f"LevantDifferentiator(lipschitz={self._l!r}, order={self._order}, "
            f"lambdas={self._lam!r})"
        )


def _cubic_root(lam: tuple[float, ...], big_w: float) -> float:
    """Positive root ρ of ρ³ + λ2 ρ² + λ1 ρ + λ0 − W = 0 for W > λ0.

    The cubic is strictly increasing on ℝ when λ1 > λ2²/3 (true for the standard
    set: 2.12 > 4/3), so it has one real root; Cardano in its cancellation-free form
    (``t = u − p/(3u)``) and one Newton step.
    """
    c, b, a = lam[0], lam[1], lam[2]
    a3 = a / 3.0
    p = b - a * a3
    q = a3 * (2.0 * a3 * a3 - b) + c - big_w
    half = -0.5 * q
    disc = half * half + (p / 3.0) ** 3
    if disc >= 0.0:
        u = math.cbrt(half + math.copysign(math.sqrt(disc), half))
        rho = u - p / (3.0 * u) - a3
    else:  # three real roots (non-standard λ): take the largest, trigonometric form
        m = 2.0 * math.sqrt(-p / 3.0)
        theta = math.acos(max(-1.0, min(1.0, 3.0 * q / (p * m)))) / 3.0
        rho = m * math.cos(theta) - a3
    g = ((rho + a) * rho + b) * rho + c - big_w
    dg = (3.0 * rho + 2.0 * a) * rho + b
    if dg > 0.0:
        rho -= g / dg
    return rho if rho > 0.0 else 0.0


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
    Cost per :meth:`update` on the reference machine: about 0.5 µs at a constant
    step, 1.5 µs when the step changes every sample (coefficients recomputed).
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
        return DifferentiatorState(self._t, self._x1, self._x2, None, self._n)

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
        if not self._init:
            self.reset(f, t)
            return self._x2
        tau = _check_sample(f, t, self._t)
        if abs(tau - self._tau_c) > 1e-9 * tau:
            self._coef = self._coefficients(tau)
            self._tau_c = tau
        p11, p12, p21, p22, g1, g2, l1, l2 = self._coef
        x1 = self._x1
        x2 = self._x2
        fp = self._f
        df = f - fp
        self._x1 = p11 * x1 + p12 * x2 + g1 * fp + l1 * df
        self._x2 = p21 * x1 + p22 * x2 + g2 * fp + l2 * df
        self._f = f
        self._t = t
        self._n += 1
        return self._x2

    def __repr__(self) -> str:
        return f"LinearDifferentiator(cutoff_rad_s={self._wc!r}, damping={self._zeta!r})"


# ---------------------------------------------------------------------- L helpers
def sinusoid_derivative_bound(amplitude: float, omega_rad_s: float, order: int = 2) -> float:
    """Bound of ``|d^k/dt^k (A0 + A sin(ωt + φ))| = |A| ω^k`` for ``k = order ≥ 1``.

    For the mean-pressure trajectory of the paper (eq. 57) ``p_T = A0 + A sin ωt``
    with A = 0.5 bar, ω = 6π rad/s: ``|p̈_T| ≤ Aω² ≈ 1.78e7 Pa/s²`` (order-1
    differentiator) and ``|p_T'''| ≤ Aω³ ≈ 3.35e8 Pa/s³`` (order 2). The measured
    p_T adds the tracking error of the pressure loop; the safety factor of
    :meth:`LevantDifferentiator.from_bounds` covers it as long as that error's
    own ``a_e ω_e²`` stays below ``(safety − 1)·Aω²``.

    Parameters
    ----------
    amplitude : float
        A, unit of f (sign ignored).
    omega_rad_s : float
        ω > 0, rad/s.
    order : int, optional
        k ≥ 1, the derivative to bound.
    """
    if order < 1:
        raise ParameterError(f"order must be >= 1, got {order}")
    w = _positive("omega_rad_s", omega_rad_s)
    a = abs(float(amplitude))
    if not math.isfinite(a):
        raise ParameterError(f"amplitude must be finite, got {amplitude!r}")
    return a * w**order


def slew_limited_second_derivative_bound(max_rate: float, rise_time_s: float) -> float:
    """``|f̈| ≤ max|ḟ| / T_r``: the rate can swing from 0 to its maximum within T_r.

    For the pneumatic force ``F = S_P p_P − S_N p_N`` at standstill the rate is set by
    the valve flows (:func:`force_rate_bound`) and changes as fast as the flows
    do, i.e. within the valve's response time (MPYE: T_r ≈ 1/(2π·100 Hz) ≈ 1.6 ms)
    or the control loop's, whichever is slower. Worst case example: Ḟ_max ≈ 1.6e5 N/s,
    T_r = 1.6 ms gives L ≈ 1e8 N/s². This is a ceiling; in the standstill test the
    force is held to |F| ≲ F_a at the injection frequency, for which
    :func:`sinusoid_derivative_bound` ``(F_a, ω)`` is far smaller and gives a much
    better noise accuracy (the error grows as √L).

    Parameters
    ----------
    max_rate : float
        max|ḟ|, unit of f per s.
    rise_time_s : float
        T_r > 0, s.
    """
    r = _non_negative("max_rate", abs(float(max_rate)))
    return r / _positive("rise_time_s", rise_time_s)


def chamber_pressure_rate_bound(
    max_mass_flow_kg_s: float, volume_m3: float, krt_j_per_kg: float
) -> float:
    """``|ṗ| ≤ k r T |q_m|max / V`` for a chamber at standstill (polytropic model), Pa/s.

    From ``ṗ = (k r T / V)(q_m − p V̇/(r T))`` with ``V̇ = 0``.

    Parameters
    ----------
    max_mass_flow_kg_s : float
        Largest |q_m| the valve gives, kg/s (see ``ValveModel.max_flow_in/out``).
    volume_m3 : float
        Smallest chamber volume considered, m³.
    krt_j_per_kg : float
        k·r·T, J/kg (``GasParams.krt``).
    """
    q = _non_negative("max_mass_flow_kg_s", abs(float(max_mass_flow_kg_s)))
    v = _positive("volume_m3", volume_m3)
    return _positive("krt_j_per_kg", krt_j_per_kg) * q / v


def force_rate_bound(
    area_p_m2: float,
    area_n_m2: float,
    pressure_rate_p_pa_s: float,
    pressure_rate_n_pa_s: float,
) -> float:
    """``|Ḟ| ≤ S_P |ṗ_P|max + S_N |ṗ_N|max`` for ``F = S_P p_P − S_N p_N``, N/s.

    Combine with :func:`chamber_pressure_rate_bound` for each chamber, then
    :func:`slew_limited_second_derivative_bound` for the L of the force signal.
    """
    sp = _positive("area_p_m2", area_p_m2)
    sn = _positive("area_n_m2", area_n_m2)
    rp = _non_negative("pressure_rate_p_pa_s", abs(float(pressure_rate_p_pa_s)))
    rn = _non_negative("pressure_rate_n_pa_s", abs(float(pressure_rate_n_pa_s)))
    return sp * rp + sn * rn
