r"""The paper's control law and position observers (§6, eqs. 42–58).

Normalisation
-------------
Eq. 44 adds ``(z1² + z2²)·V_P V_N`` (N²·m⁶, Pa²·m⁶) to ``ȳ²`` (m²), so the paper's
gains only mean something in the units it computed in, which it does not state.
This module evaluates eqs. 50 and 58 in **normalised, dimensionless variables**
in which the cylinder has ``S = 1``, ``V0 = 1`` and ``l = 2``:

=================  ==========================================  =====================
quantity           normalised                                  reference
=================  ==========================================  =====================
position           ξ = (y − y_c) / L                           L = V0 / S (= l/2)
pressure           P = p / p_ref                               p_ref = 1 bar
force              Φ = F / (S·p_ref)                           S·p_ref
mass flow          Q = q / q_ref                               q_ref (below)
time               seconds                                     —
=================  ==========================================  =====================

and ``q_ref = A·ω / (√2·B2)`` is the RMS pressurisation flow that tracking the
injection of eq. 57 needs (eq. 49 with z2 = 0). Then the normalised virtual
measurement is simply

.. math:: W_n = W / q_{ref}^4 = \bar\xi\,\frac{(\hat Q_T^2-\hat Q_A^2)^2}{v_P v_N},
          \qquad v_{P,N} = 1 \pm \xi   \quad\text{(eq. 31)}

so that with eq. 58, ``dξ̂/dt = −λ·W_n``, λ (s⁻¹) is the convergence rate per unit
of normalised excitation: tracking eq. 57 the mean of (Q̂_T²)² is 3/2, so ȳ decays
at about 1.5·λ s⁻¹; λ = 2 gives the ≈ 1.5 s of the paper's Fig. 5 from −10 mm.

Eq. 50 is evaluated literally in these units, with an optional weight ``γ`` on the
pressure-error part of the Lyapunov function (eq. 44 becomes
``V = ½(γ(Φ² + z2²) v_P v_N + ξ̄²)``; ``γ = 1`` is the paper's form), which scales
every term of eq. 50 except ``−λW``.

Discretisation: the ``−λW`` term is integrated exactly for frozen excitation
(exponential integrator, ``Δξ̂ = −λ W_n dt·(1 − e^{−x})/x`` with
``x = λ ĝ dt``), which is Euler for small gains and never overshoots for large
ones; ŷ is projected onto the stroke, a convex set that contains the truth.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Literal, NamedTuple

from .at_transform import b_coefficients
from .errors import ParameterError
from .params import ActuatorParams

__all__ = [
    "ObserverForm",
    "ObserverGains",
    "ExcitationSettings",
    "ZeroSpeedModel",
    "Normalisation",
    "control_law",
    "PaperObserver",
    "ObserverStep",
]

ObserverForm = Literal["eq50", "eq58"]


@dataclass(frozen=True)
class ObserverGains:
    """Gains of eqs. 48–50/58 (paper Table 2 by default).

    Parameters
    ----------
    c1, c2 : float, s⁻¹
        Force and mean-pressure error gains of eqs. 48, 49.
    lam : float, s⁻¹
        Observer gain λ of eq. 50/58 in the normalisation of this module.
    form : "eq50" or "eq58"
        The Lyapunov form (eq. 50) or the simplified law (eq. 58).
    lyapunov_weight : float
        γ, weight of the pressure errors in eq. 44 (1 = paper).
    q_delay_samples : int
        W (eq. 30) pairs the measured derivatives with the q̂ applied this many
        samples earlier (1 = the previous command, the paper's causal pairing).
    """

    c1: float = 10.0
    c2: float = 50.0
    lam: float = 2.0
    form: ObserverForm = "eq50"
    lyapunov_weight: float = 1.0
    q_delay_samples: int = 1

    def __post_init__(self) -> None:
        for name in ("c1", "c2", "lam"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ParameterError(f"{name} must be a finite number > 0, got {v!r}")
        if not (math.isfinite(self.lyapunov_weight) and self.lyapunov_weight >= 0):
            raise ParameterError("lyapunov_weight must be finite and >= 0")
        if self.form not in ("eq50", "eq58"):
            raise ParameterError(f"form must be 'eq50' or 'eq58', got {self.form!r}")
        if not (isinstance(self.q_delay_samples, int) and 1 <= self.q_delay_samples <= 20):
            raise ParameterError("q_delay_samples must be an integer in [1, 20]")


@dataclass(frozen=True)
class ExcitationSettings:
    """Mean-pressure trajectory p_T^d = A0 + A sin(ωt) (eq. 57) and how it is entered.

    Parameters
    ----------
    a0_pa, amplitude_pa : float, Pa
        A0 (absolute) and A of eq. 57.
    omega_rad_s : float, rad/s
        ω of eq. 57.
    ramp_rate_pa_s : float or None, Pa/s
        Peak rate of a smooth (half-cosine) ramp from the window's mean pressure
        to A0 before the sine starts. ``None`` is the paper: eq. 57 from
        activation, whatever the mean pressure then is.
    estimate_amplitude_pa : float or None, Pa
        A second, larger amplitude for the pycnometer's estimate (a two-level check,
        ``docs/estimator.md``): the sine starts at ``amplitude_pa``, whose periods give the
        leak check (the tables' error on the mean flows grows with the amplitude); once
        they are done it blends to this amplitude over one period, and the final ŷ is the
        batch of the periods after (the small chamber's valve then works further from
        neutral). ``None``: one level throughout.
    """

    a0_pa: float = 3.0e5
    amplitude_pa: float = 0.5e5
    omega_rad_s: float = 6.0 * math.pi
    ramp_rate_pa_s: float | None = None
    estimate_amplitude_pa: float | None = None

    def __post_init__(self) -> None:
        for name in ("a0_pa", "amplitude_pa", "omega_rad_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ParameterError(f"{name} must be finite and > 0, got {v!r}")
        if self.amplitude_pa >= self.a0_pa:
            raise ParameterError("amplitude_pa must be below a0_pa")
        ea = self.estimate_amplitude_pa
        if ea is not None and not (math.isfinite(ea) and 0.0 < ea < self.a0_pa):
            raise ParameterError("estimate_amplitude_pa must be None or in (0, a0_pa)")
        if self.ramp_rate_pa_s is not None and not (
            math.isfinite(self.ramp_rate_pa_s) and self.ramp_rate_pa_s > 0
        ):
            raise ParameterError("ramp_rate_pa_s must be None or finite and > 0")

    @property
    def period_s(self) -> float:
        return 2.0 * math.pi / self.omega_rad_s

    @property
    def two_level(self) -> bool:
        """The check runs a leak stage at ``amplitude_pa`` and an estimate stage at
        ``estimate_amplitude_pa``."""
        return self.estimate_amplitude_pa is not None

    @property
    def peak_amplitude_pa(self) -> float:
        """The largest amplitude of the check (for margins and floors)."""
        return max(self.amplitude_pa, self.estimate_amplitude_pa or 0.0)


@dataclass(frozen=True)
class ZeroSpeedModel:
    """Constants of the observer's zero-speed model (eqs. 21–22), from the description."""

    s: float
    v0: float
    y_c: float
    half_stroke: float
    b1: float
    b2: float

    @classmethod
    def from_params(cls, params: ActuatorParams) -> ZeroSpeedModel:
        c = params.cylinder
        b1, b2 = b_coefficients(params.gas.krt, c.piston_area_m2, c.v0)
        return cls(
            s=c.piston_area_m2,
            v0=c.v0,
            y_c=c.y_centre,
            half_stroke=c.half_stroke_m,
            b1=b1,
            b2=b2,
        )

    @property
    def length(self) -> float:
        """L = V0/S = l/2, m."""
        return self.v0 / self.s

    def centred(self, y: float) -> float:
        return y - self.y_c


@dataclass(frozen=True)
class Normalisation:
    """References of the dimensionless variables (see the module docstring)."""

    length_m: float
    pressure_pa: float
    flow_kg_s: float

    @classmethod
    def for_excitation(
        cls, model: ZeroSpeedModel, excitation: ExcitationSettings, pressure_pa: float = 1.0e5
    ) -> Normalisation:
        q_ref = excitation.amplitude_pa * excitation.omega_rad_s / (math.sqrt(2.0) * model.b2)
        return cls(length_m=model.length, pressure_pa=pressure_pa, flow_kg_s=q_ref)


def control_law(
    z1: float, z2: float, dpt_d: float, gains: ObserverGains, model: ZeroSpeedModel
) -> tuple[float, float]:
    """Estimated virtual flows (q̂_A, q̂_T), kg/s.

    ``q̂_A = −C1 z1 / B1`` (eq. 48), ``q̂_T = (dp_T^d/dt − C2 z2) / B2`` (eq. 49).
    """
    return -gains.c1 * z1 / model.b1, (dpt_d - gains.c2 * z2) / model.b2


class ObserverStep(NamedTuple):
    """Diagnostics of one observer update (filterpy-style: everything exposed).

    An immutable named tuple: it is built on every sample, and a tuple costs a third of
    a frozen dataclass to make."""

    y_hat: float
    """ŷ after the update (absolute, m)."""
    w: float
    """W of eq. 30, (kg/s)⁴ in SI."""
    w_n: float
    """W_n = W / q_ref⁴ (eq. 31 normalised)."""
    criterion: float
    """q̂_A² − q̂_T² (eq. 38), (kg/s)²."""
    criterion_n: float
    """The same in normalised flows."""
    dy_dt: float
    """dŷ/dt of the update, m/s."""


_new_step = tuple.__new__  # ObserverStep(...) without the generated __new__'s extra call


class PaperObserver:
    """The paper's position observer, eq. 50 (Lyapunov form) or eq. 58 (simplified).

    Call :meth:`update` once per sample with the measured derivatives, the
    errors z1, z2 and the trajectory slope, then feed the q̂ that the control law
    computed from the new estimate back through :meth:`push_flows`.
    """

    def __init__(
        self,
        model: ZeroSpeedModel,
        gains: ObserverGains,
        norm: Normalisation,
        y0: float = 0.0,
    ) -> None:
        self.model = model
        self.gains = gains
        self.norm = norm
        self._q4 = norm.flow_kg_s**4
        self._b1n = model.b1 * norm.flow_kg_s / (model.s * norm.pressure_pa)
        self._b2n = model.b2 * norm.flow_kg_s / norm.pressure_pa
        self._flows: deque[tuple[float, float]] = deque(maxlen=gains.q_delay_samples)
        # Constants of the per-sample path (the same products as written out in update).
        self._b1 = model.b1
        self._b2 = model.b2
        self._q_ref = norm.flow_kg_s
        self._length = norm.length_m
        self._y_c = model.y_c
        self._lam = gains.lam
        self._eq50 = gains.form == "eq50"
        self._c2 = gains.c2
        self._neg_c1 = -gains.c1
        self._b2n_c1 = self._b2n * gains.c1
        self._s_p_ref = model.s * norm.pressure_pa
        self._p_ref = norm.pressure_pa
        self._gamma = gains.lyapunov_weight
        # The stroke in ξ, as min(max(ξ, max(lo, −lim)), min(hi, lim)).
        lim = (model.half_stroke + abs(model.y_c)) / norm.length_m
        lo = (-model.half_stroke - model.y_c) / norm.length_m
        hi = (model.half_stroke - model.y_c) / norm.length_m
        self._xi_lo = max(lo, -lim)
        self._xi_hi = min(hi, lim)
        self.reset(y0)

    def reset(self, y0: float = 0.0) -> None:
        """Restart from the estimate ``y0`` (absolute, m) with no flow history."""
        self._xi = self.model.centred(y0) / self.norm.length_m
        self._flows.clear()
        self.last: ObserverStep | None = None

    @property
    def y_hat(self) -> float:
        """Current estimate ŷ (absolute, m)."""
        return self._xi * self.norm.length_m + self.model.y_c

    @property
    def y_hat_centred(self) -> float:
        return self._xi * self.norm.length_m

    def push_flows(self, q_a_hat: float, q_t_hat: float) -> None:
        """Record the (q̂_A, q̂_T) applied from now on (kg/s)."""
        self._flows.append((q_a_hat, q_t_hat))

    def paired_flows(self) -> tuple[float, float]:
        """The q̂ paired with the current derivatives (``q_delay_samples`` back)."""
        if not self._flows:
            return 0.0, 0.0
        return self._flows[0]

    def update(
        self, dt: float, dforce_dt: float, dpt_dt: float, z1: float, z2: float, dpt_d: float
    ) -> ObserverStep:
        r"""Advance ŷ by ``dt`` seconds (eq. 58 or eq. 50, normalised as in the module doc).

        With the q̂ of ``q_delay_samples`` back,

        .. math::

            W = \Big(\frac{\dot F\,\hat q_T}{B_1} - \frac{\dot p_T\,\hat q_A}{B_2}\Big)
                (\hat q_T^2 - \hat q_A^2) \ \text{(eq. 30)}, \qquad
            \hat g = \frac{(\hat Q_A^2 - \hat Q_T^2)^2}{\max((1 + ξ)(1 - ξ), 10^{-6})},

            Δξ = \Big(-λ W_n \frac{1 - e^{-x}}{x}
                 + γ\,\mathrm{lyap}\Big)\,dt, \qquad x = λ \hat g\, dt,

        where ``lyap`` (eq. 50 only) is
        ``ξ(−C1 Φ² + u2 P_2) + B̃2 C1 Φ P_2/B̃1 − B̃1 Φ u2/B̃2 − 2|P_2 Ṗ_d| sign W``,
        ``u2 = Ṗ_d − C2 P_2``, with Φ, P_2, Ṗ_d the normalised z1, z2, dp_T^d/dt; then ξ is
        projected onto the stroke.

        Parameters
        ----------
        dt : float, s
        dforce_dt, dpt_dt : float, N/s and Pa/s
            Differentiated F_pneu and p_T.
        z1, z2 : float, N and Pa
            Force and mean-pressure errors (eqs. 42, 43).
        dpt_d : float, Pa/s
            dp_T^d/dt of the trajectory (eq. 57).
        """
        flows = self._flows
        qa, qt = flows[0] if flows else (0.0, 0.0)  # paired_flows()
        # eq. 30, SI, then normalised: W_n = W / q_ref⁴
        w = (dforce_dt * qt / self._b1 - dpt_dt * qa / self._b2) * (qt * qt - qa * qa)
        w_n = w / self._q4
        q_ref = self._q_ref
        qa_n = qa / q_ref
        qt_n = qt / q_ref
        crit_n = qa_n * qa_n - qt_n * qt_n  # eq. 38
        xi = self._xi
        vv = (1.0 + xi) * (1.0 - xi)
        g_hat = crit_n * crit_n / (1e-6 if 1e-6 > vv else vv)
        lam = self._lam
        x = lam * g_hat * dt
        phi = 1.0 - x / 2.0 if x < 1e-6 else (1.0 - math.exp(-x)) / x
        dxi = -lam * w_n * phi  # eq. 58, exact for frozen excitation
        if self._eq50:
            p_ref = self._p_ref
            z1n = z1 / self._s_p_ref
            z2n = z2 / p_ref
            pdn = dpt_d / p_ref
            b1n, b2n = self._b1n, self._b2n
            u2 = pdn - self._c2 * z2n
            sign_w = 1.0 if w_n > 0 else (-1.0 if w_n < 0 else 0.0)
            lyap = (
                xi * (self._neg_c1 * z1n * z1n + u2 * z2n)
                + self._b2n_c1 * z1n * z2n / b1n
                - b1n * z1n * u2 / b2n
                - 2.0 * abs(z2n * pdn) * sign_w  # l = 2 in these units
            )
            dxi += self._gamma * lyap
        new_xi = xi + dxi * dt
        lo = self._xi_lo
        new_xi = lo if lo > new_xi else new_xi
        hi = self._xi_hi
        new_xi = hi if hi < new_xi else new_xi
        self._xi = new_xi
        length = self._length
        step: ObserverStep = _new_step(
            ObserverStep,
            (new_xi * length + self._y_c, w, w_n, qa * qa - qt * qt, crit_n, dxi * length),
        )
        self.last = step
        return step
