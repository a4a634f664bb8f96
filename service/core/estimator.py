r"""The project's estimator: a two-chamber gas pycnometer solved by least squares.

At standstill each chamber is a closed vessel fed by a known mass flow. With the
polytropic model of eq. 1 at v = 0, ``V_i·dp_i = c·dm_i`` for both chambers with one common
``c = k·r·T``. Integrating from the start of the excitation gives, with ``M_i = ∫ q_i dt``
(the valve flows the inverse model commanded) and ``Δp_i = p_i − p_i(t0)``:

.. math::

    c\,M_P - V_P\,\Delta p_P = 0, \qquad
    c\,M_N + V_P\,\Delta p_N = V_\Sigma\,\Delta p_N,
    \qquad V_\Sigma = V_P + V_N = V_{P0} + V_{N0}\ \text{(known)}

Two equations per sample, linear in the unknowns (c, V_P): a 2-parameter least-squares
problem, solved recursively with exponential forgetting. Then ``y = (V_P − V_P0)/S``.

Why this beats eqs. 50/58:

* **No derivatives.** The differentiator's noise is gone. The integrated signals average
  the sensor noise instead of amplifying it.
* **Common-mode errors cancel.** k, r, T and a common valve gain only change ĉ, which is
  estimated, not assumed. The thermal mismatch between the plant's energy equation and the
  polytropic model is mostly common to both chambers.
* **Every sample with a flow informs.** The pressurisation ramp already determines y, so
  the estimate converges before the sine starts.
* **An honest uncertainty.** The estimate is recomputed on each excitation period alone
  (batch means). Their spread gives a standard error that accounts for the strong
  autocorrelation of integrated signals, and a Student-t factor turns it into a 95 %
  half-width. A stated model floor is added in quadrature.

A differential valve gain error (P valve +ε_P, N valve +ε_N against their tables) scales
``M_P/M_N`` by ``(1+ε_P)/(1+ε_N)`` and so shifts y by about ``(V0/S)(ε_P − ε_N)/2``. No
single check can separate that from y; :mod:`service.core.calibration` removes it with
checks at several encoder-known positions.

Beyond the noise (:meth:`PycnometerEstimator.budget`, ``docs/estimator.md``):

* **Trend removal.** With ``detrend``, each signal's least-squares line over the lock-in
  period is removed before demodulation: a valve's null flow, a leak, a cooling gas or a
  drifting sensor makes a slow ramp whose Fourier coefficient over one period is not zero.
* **The uncertainty budget.** The description states its own quality
  (:class:`DescriptionQuality`); each stated uncertainty is propagated to ŷ through the
  sensitivities of ``y(ρ̂)`` (eq. (6)), the thermal model's through ŷ recomputed with the
  heat-transfer coefficient a factor ``thermal_htc_factor`` either way, and a calibration's
  through its covariance.
* **Model validity.** The spare (fourth) residual of eq. (4) and the estimated gas
  constant ĉ/c_nom say whether the model explains the data (:meth:`validity`).
* **A leak check.** A chamber's mass from its pressure and a first-order model of its gas
  temperature, against the mass the valve tables delivered: their difference grows at
  the chamber's leak rate (:meth:`leak`).
"""

from __future__ import annotations

import cmath
import math
from collections import deque
from dataclasses import dataclass
from typing import Any

from .observer import ZeroSpeedModel
from .params import ActuatorParams

__all__ = [
    "PycnometerSettings",
    "PycnometerEstimator",
    "DescriptionQuality",
    "Budget",
    "Validity",
    "ValidityLimits",
    "LeakEstimate",
    "baseline_leaks",
    "phi",
    "student_t975",
]

# Two-sided 95 % Student-t quantiles for 1..30 degrees of freedom.
_T975 = (
    12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228,
    2.201, 2.179, 2.160, 2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086,
    2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048, 2.045, 2.042,
)  # fmt: skip


class FlowHistory:
    """The chamber mass flows of the last commands, read back with the plant's delay."""

    def __init__(self, delay_samples: int) -> None:
        self.delay = max(1, delay_samples)
        self._h: deque[tuple[float, float]] = deque(maxlen=max(3, self.delay))

    def clear(self) -> None:
        self._h.clear()

    def push(self, q_p: float, q_n: float) -> None:
        self._h.append((q_p, q_n))

    def delayed(self) -> tuple[float, float]:
        """(q_P, q_N) of the command ``delay`` samples back (kg/s)."""
        h = self._h
        if not h:
            return 0.0, 0.0
        return h[-self.delay] if len(h) >= self.delay else h[0]

    def supersede_previous(self) -> None:
        """The command before the newest was never applied: the one before it stayed."""
        h = self._h
        if len(h) >= 3:
            h[-2] = h[-3]
        elif len(h) == 2:
            h[-2] = (0.0, 0.0)


_GAS_EVERY = 10
"""Samples per step of the leak check's gas model (:meth:`PycnometerEstimator._gas_step`)."""


def student_t975(dof: int) -> float:
    """The 0.975 quantile of Student's t with ``dof`` degrees of freedom."""
    if dof < 1:
        return math.inf
    return _T975[dof - 1] if dof <= len(_T975) else 1.96 + 2.4 / dof


@dataclass(frozen=True)
class PycnometerSettings:
    """Tuning of :class:`PycnometerEstimator`.

    Parameters
    ----------
    forgetting_time_s : float, s
        Time constant of the exponential forgetting of the running least squares.
    flow_delay_samples : int
        The commanded flows reach the chambers later (latency plus spool); M_i is
        integrated from the command this many samples back.
    min_mass_kg : float, kg
        The estimate is held at its start value until ``|M_P| + |M_N|`` exceeds this.
    calibration_ratio : float
        Multiplies M_P/M_N, the correction a calibration found (1 = none).
    floor_m : float, m
        Model-error floor of the 95 % interval (valve table, thermal model).
    """

    forgetting_time_s: float = 1.5
    flow_delay_samples: int = 3
    min_mass_kg: float = 2.0e-5
    calibration_ratio: float = 1.0
    floor_m: float = 3.0e-5
    scale_floor: float = 0.006
    """Model-error floor proportional to |ŷ − y_c|: off-centre the two chambers differ most
    in their wall heat exchange, which the polytropic model ignores (measured ≤ 0.45 % at
    A0 = 2 bar)."""
    lockin_omega_rad_s: float = 0.0
    """When > 0, once a whole excitation period has been seen, ŷ comes from synchronous
    (lock-in) demodulation of M_i and Δp_i at this angular frequency over the last period:
    slow effects (wall heat exchange, leak-through heating, drift) fall out of the band."""
    wall_htc_w_m2k: float | None = 20.0
    """Wall heat-transfer coefficient of the lock-in's thermal correction (None = off).
    Linearised energy equation of a chamber at fixed volume with wall exchange::

        δp/δm = (r T / V) · (γ jωτ + 1)/(jωτ + 1),   τ = p V / ((γ − 1) h A_wall T)

    Off-centre the small chamber has the shorter τ (more wall per volume), so it is less
    adiabatic at ω than the large one; without this factor ŷ is pulled towards the centre
    by ≈ 1 % of |y|."""
    gamma: float = 1.4
    """Adiabatic index of the gas (air) for the thermal correction."""
    bore_m: float | None = None
    """Bore for the barrel's wall area; None: from the piston area, assuming a rod of 28 % of
    the bore (the reference bench's proportions)."""
    lockin_every: int = 10
    """Recompute the lock-in estimate every this many samples."""
    detrend: bool = False
    """Remove each signal's least-squares line over the lock-in period before demodulating
    (eq. (3'), module docstring)."""
    thermal_htc_factor: float = 2.0
    """The thermal model's heat-transfer coefficient is known to within this factor: the
    budget's thermal term is the largest change of ŷ (and of the leak) with h divided or
    multiplied by it."""
    calibration_beta: tuple[float, float] = (0.0, 0.0)
    """A calibration's near-neutral valve errors (β_P, β_N): the tables' flows of amplitude
    Q are off by ``β·φ(Q)``, ``φ(Q) = Q_c/(Q + Q_c)`` (``calibration_qc``); the final ŷ is
    corrected by ``Δln ρ = β_P φ_P(Q_P) − β_N φ_N(Q_N)``."""
    calibration_qc: tuple[float, float] = (1.0, 1.0)
    """The Q_c of each valve's φ (kg/s)."""
    calibration_covariance: tuple[float, ...] = ()
    """Covariance of the calibration's (r, β_P, β_N, δ_P, δ_N), row-major 5×5 (δ in m³):
    the budget's calibration term is ``√(J C Jᵀ)``."""
    calibrated: bool = False
    """A calibration is applied: the description's valve gain and dead-volume terms are
    replaced by the calibration's own (``calibration_covariance``) and a residual of the
    valve model (``calibrated_valve_residual``)."""
    calibrated_valve_residual: float = 0.12
    """After a calibration, the fraction of each valve's near-neutral uncertainty the
    calibration's β·φ(Q) model leaves (the real curve is not exactly φ)."""
    calibrated_gain_residual: float = 0.002
    """After a calibration, the relative flow uncertainty left of each valve for large flows
    (1 σ)."""
    leak_baseline_kg_s: tuple[float, float] = (0.0, 0.0)
    """A calibration's apparent leak of each chamber on the healthy plant (valve null
    flows, thermal model error): ``a_i + b·V_i`` is subtracted from the leak estimate,
    kg/s (these are the a_i)."""
    leak_baseline_slope_kg_s_m3: float = 0.0
    """The baseline's b, kg/s per m³ of chamber volume."""
    leak_baseline_sigma_kg_s: float | None = None
    """Its 1-σ; None: no baseline (the valves' ``null_flow_uncertainty_kg_s`` applies)."""
    leak_thermal_residual: float = 0.3
    """Against a baseline, the fraction of the thermal model's leak uncertainty that stays
    (the baseline absorbs its bias at the plant's own heat exchange)."""
    highpass_hz: float = 0.0
    """Identical first-order high-pass on M_i and Δp_i (0 = off). It keeps the regression to
    the excitation band, where the chambers are near-adiabatic and the wall heat exchange,
    which differs between a small and a large chamber, matters least."""


@dataclass(frozen=True)
class DescriptionQuality:
    """What the description says of its own quality (standard uncertainties, 1 σ).

    From :class:`~service.core.params.ActuatorParams` (``docs/protocol.md``, the optional
    quality fields, with their safe defaults) by :meth:`from_params`.
    """

    flow_rel_p: float = 0.0
    flow_rel_n: float = 0.0
    flow_abs_p_kg_s: float = 0.0
    flow_abs_n_kg_s: float = 0.0
    null_flow_p_kg_s: float = 0.0
    null_flow_n_kg_s: float = 0.0
    small_rel_p: float = 0.0
    small_rel_n: float = 0.0
    dead_volume_p_m3: float = 0.0
    """Standard uncertainty of the P dead volume, m³."""
    dead_volume_n_m3: float = 0.0
    span_rel: float = 0.0
    offset_pa: float = 0.0
    """Standard uncertainty of each pressure sensor's offset, Pa."""
    drift_pa_s: float = 0.0
    """Standard uncertainty of each pressure sensor's offset drift, Pa/s."""

    def near_neutral(self, q_p: float, q_n: float) -> tuple[float, float]:
        """Each valve's near-neutral relative uncertainty at its flow amplitude (1 σ),
        ``a/(Q + a/κ_n)`` (:meth:`ValveParams.near_neutral
        <service.core.params.ValveParams.near_neutral>`)."""
        return (
            _near(q_p, self.flow_abs_p_kg_s, self.small_rel_p),
            _near(q_n, self.flow_abs_n_kg_s, self.small_rel_n),
        )

    @classmethod
    def from_params(cls, params: ActuatorParams) -> DescriptionQuality:
        c = params.cylinder
        u = c.dead_volume_uncertainty_rel
        return cls(
            flow_rel_p=params.valve_p.flow_uncertainty_rel,
            flow_rel_n=params.valve_n.flow_uncertainty_rel,
            flow_abs_p_kg_s=params.valve_p.flow_uncertainty_kg_s,
            flow_abs_n_kg_s=params.valve_n.flow_uncertainty_kg_s,
            null_flow_p_kg_s=params.valve_p.null_flow_uncertainty_kg_s,
            null_flow_n_kg_s=params.valve_n.null_flow_uncertainty_kg_s,
            small_rel_p=params.valve_p.flow_uncertainty_small_rel,
            small_rel_n=params.valve_n.flow_uncertainty_small_rel,
            dead_volume_p_m3=u * c.dead_volume_p_m3,
            dead_volume_n_m3=u * c.dead_volume_n_m3,
            span_rel=params.pressure_sensors.span_uncertainty_rel,
            offset_pa=params.pressure_sensors.offset_uncertainty_pa,
            drift_pa_s=params.pressure_sensors.drift_uncertainty_pa_s,
        )


def _near(q: float, a: float, kn: float) -> float:
    if a <= 0.0 or kn <= 0.0:
        return 0.0
    return a / (max(q, 0.0) + a / kn)


def baseline_leaks(
    a_kg_s: tuple[float, float], slope_kg_s_m3: float, v_p: float, v_n: float
) -> tuple[float, float]:
    """A calibration's leak baseline at these chamber volumes: the healthy plant's apparent
    leak out of each chamber, ``L_i = a_i + b·V_i`` kg/s (:mod:`~service.core.calibration`)."""
    return a_kg_s[0] + slope_kg_s_m3 * v_p, a_kg_s[1] + slope_kg_s_m3 * v_n


def phi(q: float, qc: float) -> float:
    """The shape of a valve's near-neutral error: ``Q_c/(Q + Q_c)`` (1 at Q = 0)."""
    return qc / (max(q, 0.0) + qc) if qc > 0.0 else 0.0


@dataclass(frozen=True)
class Budget:
    """The 95 % interval of ŷ and its terms (m; the σ terms are 1 σ, the others 95 %).

    ``u95 = √(noise95² + (2σ_sys)² + thermal95² + floor² + settling95²)`` with
    ``σ_sys² = valves² + dead_volume² + sensors² + calibration²``.
    """

    y_hat_m: float
    u95_m: float
    noise95_m: float
    valves_m: float
    dead_volume_m: float
    sensors_m: float
    calibration_m: float
    thermal95_m: float
    floor_m: float
    calibrated: bool
    periods: int
    flow_amplitude_kg_s: tuple[float, float]
    """Fundamental flow amplitude of each chamber (the operating point of the valves)."""
    volume_ratio_raw: float
    """V̂_P/V̂_N as the tables alone give it (the calibration ratio divided out): what a
    calibration fits, whatever calibration was applied."""
    sigma_fit_m: float
    """This check's own independent 1-σ (noise, the valves' amplitude-dependent part,
    thermal, floor): its weight in a calibration."""
    sensitivity_m: float
    """∂y/∂ln ρ at ŷ (eq. 6), m."""
    settling95_m: float = 0.0
    """How far ŷ moved across the batch beyond what its noise explains (the least-squares
    line over the periods, less twice its σ): the gas still settling, whose settled value
    may lie as far again."""

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready, for the result's ``budget``."""
        return {
            "volume_ratio_raw": self.volume_ratio_raw,
            "sigma_fit_m": self.sigma_fit_m,
            "sensitivity_m": self.sensitivity_m,
            "noise95_m": self.noise95_m,
            "valves_m": self.valves_m,
            "dead_volume_m": self.dead_volume_m,
            "sensors_m": self.sensors_m,
            "calibration_m": self.calibration_m,
            "thermal95_m": self.thermal95_m,
            "floor_m": self.floor_m,
            "settling95_m": self.settling95_m,
            "u95_m": self.u95_m,
            "periods": self.periods,
            "flow_amplitude_p_kg_s": self.flow_amplitude_kg_s[0],
            "flow_amplitude_n_kg_s": self.flow_amplitude_kg_s[1],
        }


@dataclass(frozen=True)
class Validity:
    """Does the model explain the data? (:meth:`PycnometerEstimator.validity`).

    ``residual`` is the spare residual of eq. (4) relative to its right-hand side (the
    median over the batch), ``c_ratio`` and ``c_phase_rad`` the estimated ĉ against the
    description's k·r·T; ``spread_ratio`` the batch spread of ŷ against the noise the
    pressure sensors alone explain.
    """

    valid: bool
    reason: str
    residual: float
    c_ratio: float
    c_phase_rad: float
    drift_m: float = 0.0
    """How far ŷ moved across the batch (its least-squares line over the periods), m."""
    drift_sigma_m: float = 0.0
    """The 1-σ of that drift from the periods' own noise (their second differences), m."""

    def to_dict(self) -> dict[str, Any]:
        return {
            "valid": self.valid,
            "reason": self.reason,
            "residual": self.residual,
            "c_ratio": self.c_ratio,
            "c_phase_rad": self.c_phase_rad,
            "drift_m": self.drift_m,
            "drift_sigma_m": self.drift_sigma_m,
        }


@dataclass(frozen=True)
class LeakEstimate:
    """Each chamber's leak beyond the valves' tabled flows (kg/s, out of the chamber
    positive) with its 95 % half-width and the terms of it."""

    leak_p_kg_s: float
    leak_n_kg_s: float
    u95_p_kg_s: float
    u95_n_kg_s: float
    noise95_kg_s: tuple[float, float]
    thermal95_kg_s: tuple[float, float]
    valves_kg_s: tuple[float, float]
    """1 σ: the valves' null flow (no baseline), or the calibration baseline's."""
    pressure_pa: tuple[float, float]
    """The mean chamber pressures the leaks were measured at."""
    baseline: bool
    span_s: float


@dataclass
class _Record:
    """One excitation period (a batch): its estimate, its fit and its means."""

    t: float
    y: float
    resid: float
    c: complex
    q_amp: tuple[float, float]
    m_bar: tuple[float, float]
    dp_bar: tuple[float, float]
    temps: tuple[tuple[float, float], ...]
    """Model gas temperature (P, N) at the period's end, for each heat-transfer variant."""
    z: tuple[complex, complex, complex, complex]
    """The detrended amplitudes (M_P, M_N, Δp_P, Δp_N) of the period."""
    p_last: tuple[float, float]


class PycnometerEstimator:
    r"""Least squares on the two-chamber pycnometer equations (see the module doc).

    Per sample, with the flows ``q_i`` of the command ``flow_delay_samples`` back:

    .. math::

        M_i \mathrel{+}= q_i\,dt, \qquad
        r_1 = (c_{nom} M_P,\ -V_\Sigma \Delta p_P)\,k, \quad
        r_2 = (c_{nom} M_N,\ V_\Sigma \Delta p_N)\,k, \quad y_2 = V_\Sigma \Delta p_N\,k
        \qquad (1)

    (``k = 1/(V_Σ·1e5)`` scales the rows; the unknowns are ``x = (c/c_nom, V_P/V_Σ)``),
    then the recursive least squares with forgetting ``φ = e^{−dt/τ_f}``

    .. math:: A \leftarrow φA + r_1 r_1^T + r_2 r_2^T, \quad
              b \leftarrow φb + r_2 y_2, \quad x = A^{-1} b  \qquad (2)

    until the lock-in takes over. The lock-in keeps, over the last excitation period
    ``T = 2π/ω``, the sliding sums

    .. math:: \hat X = \sum_{t - T < t_k \le t} X_k\, e^{-jωt_k}\, dt_k, \qquad
              X ∈ \{M_P, M_N, Δp_P, Δp_N\}  \qquad (3)

    (one product added and one dropped per sample: a running sum, whose round-off stays
    at the level of the window sum's own: ≤ 1e-12 relative after 60 s, see
    ``tests/test_core_reference.py``). With ``detrend`` the window's least-squares line
    ``X ≈ a + b t`` (from the sliding sums of ``dt, t dt, t² dt, X dt, t X dt``) is
    removed from each amplitude,

    .. math:: \hat X' = \hat X - a\,E_0 - b\,E_1, \qquad
              E_0 = \sum e^{-jωt_k} dt_k, \quad E_1 = \sum t_k e^{-jωt_k} dt_k
              \qquad (3')

    and solves, with a complex ``c`` (a common thermal and valve lag) and the chamber
    thermal factors θ,

    .. math:: c\,θ_P \hat M_P = V_P \hat P_P, \qquad
              c\,θ_N \hat M_N = (V_Σ - V_P)\,\hat P_N  \qquad (4)

    by real least squares in ``(Re c, Im c, V_P)`` (four real equations, three unknowns:
    one residual to spare), every ``lockin_every`` samples and at every period end (the
    batch of that period, for :meth:`interval`), with

    .. math:: θ(V, p) = \frac{γ jωτ + 1}{γ (jωτ + 1)}, \qquad
              τ = \frac{p V}{(γ - 1)\, h\, A_{wall}(V)\, T_{gas}}  \qquad (5)

    at the current volume estimate. ``y = (V_P − V_P0)/S``, clipped to the stroke, and

    .. math:: \frac{\partial y}{\partial \ln ρ} = \frac{V_P V_N}{S\,V_Σ}  \qquad (6)

    carries any relative error of ``M_P/M_N`` or of ``Δp_P/Δp_N`` to ŷ (:meth:`budget`).
    """

    def __init__(
        self,
        model: ZeroSpeedModel,
        settings: PycnometerSettings,
        y0: float = 0.0,
        temperature_k: float = 293.15,
        *,
        quality: DescriptionQuality | None = None,
        wall_perimeter_m: float | None = None,
        gas_r: float = 287.0,
    ):
        self.model = model
        self.settings = settings
        st = settings
        self._temp = temperature_k
        self.quality = quality or DescriptionQuality()
        if wall_perimeter_m is not None:
            self._perimeter = wall_perimeter_m
        else:
            bore = st.bore_m or math.sqrt(4.0 * model.s / (math.pi * (1.0 - 0.28**2)))
            self._perimeter = math.pi * bore
        self._gas_r = gas_r
        s = model.s
        # V_P0, V_N0 from the symmetric form: V_P(y) = V0 + S(y - y_c)
        self._vp0 = model.v0 - s * model.y_c
        self._vsum = 2.0 * model.v0
        self._c_nom = 2.0 * model.b2 * model.v0  # k r T of the description
        self._q_hist = FlowHistory(st.flow_delay_samples)
        # Constants of the per-sample path, eqs. (1)-(5).
        self._k = 1.0 / (self._vsum * 1.0e5)
        self._neg_vsum = -self._vsum
        self._s = s
        self._half_stroke = model.half_stroke
        self._njw = -1j * st.lockin_omega_rad_s
        self._lockin_on = st.lockin_omega_rad_s > 0.0
        self._lockin_every = st.lockin_every
        self._ratio = st.calibration_ratio
        self._highpass_on = st.highpass_hz > 0.0
        self._period = 2.0 * math.pi / st.lockin_omega_rad_s if self._lockin_on else math.inf
        h = st.wall_htc_w_m2k
        self._thermal_on = h is not None and h > 0.0
        self._two_s = 2.0 * s
        self._g1h = (st.gamma - 1.0) * (h or 0.0)
        self._jw = 1j * st.lockin_omega_rad_s
        self._detrend = st.detrend and self._lockin_on
        f = max(st.thermal_htc_factor, 1.0)
        h0 = h or 0.0
        self._h_variants = (h0, h0 / f, h0 * f)
        q = self.quality
        self.wants_sensitivity = q.offset_pa > 0.0 or q.drift_pa_s > 0.0
        """The check should :meth:`push_sensitivity` (a sensor offset the description
        allows moves ŷ through the tables: :meth:`budget`)."""
        self.reset(y0)

    def reset(self, y0: float = 0.0) -> None:
        self._y = y0
        self._started = False
        self._p0 = (0.0, 0.0)
        self._m_p = 0.0
        self._m_n = 0.0
        self._hp_prev = [0.0, 0.0, 0.0, 0.0]
        self._hp_out = [0.0, 0.0, 0.0, 0.0]
        # normal matrix (a11, a12, a22) and right-hand side of eq. (2)
        self._a11 = self._a12 = self._a22 = 0.0
        self._b1 = self._b2 = 0.0
        self._dt_phi = math.nan  # the dt whose forgetting factor is cached in _phi
        self._phi = 1.0
        self._c_hat = self._c_nom
        self._q_hist.clear()
        self._periods_raw: list[float] = []
        """Each period's estimate before its projection onto the stroke (:meth:`_clip`): a
        check at an end stop may read beyond it, and its raw volume ratio keeps that for a
        calibration (:attr:`_periods` are the projected ones)."""
        self._records: list[_Record] = []
        self._all_records: list[_Record] = []
        self._pa = [0.0, 0.0, 0.0]
        self._pb = [0.0, 0.0]
        # lock-in window: rows (t_k, M_P e_k, M_N e_k, Δp_P e_k, Δp_N e_k), e_k = e^{-jωt_k} dt_k
        self._hist: deque[tuple[float, complex, complex, complex, complex]] = deque()
        self._z_mp = self._z_mn = self._z_pp = self._z_pn = 0j  # their sums, eq. (3)
        # trend sums, eq. (3'): rows (t, dt, t dt, t² dt, e, t e, X dt ×4, t X dt ×4)
        # as running totals since the start, each row keeping its own: the window's sums
        # are the newest totals less those of the last row that left it
        self._thist: deque[tuple[float, tuple[float, ...], complex, complex, complex]] = deque()
        zero = (0.0,) * 11  # dt, t dt, t² dt, X dt ×4, t X dt ×4
        self._tcum: tuple[float, ...] = zero
        self._tbase: tuple[float, ...] = zero
        self._ecum = (0j, 0j, 0j)  # Σ e dt, Σ t e dt, Σ e² dt
        self._ebase = (0j, 0j, 0j)
        self._n_upd = 0
        self._t = 0.0
        self._lock_y: float | None = None
        self._blank_until = -math.inf
        """No lock-in update before this time: the window still holds samples the valves
        held (a stall), which the one-period fit of eq. (3) does not model."""
        self._estimating = False
        self._dp_last = (0.0, 0.0)  # (Δp_P, Δp_N) of the last sample
        self._fit: tuple[float, complex] = (math.nan, complex(math.nan, math.nan))
        # gas temperature model (P, N) for each heat-transfer variant, for the leak check
        t0 = self._temp
        self._temps = [[t0, t0] for _ in self._h_variants]
        self._gq = [0.0, 0.0, 0.0, 0.0]  # Σq⁺dt, Σq⁻dt of P, then of N, since the last step
        self._gdt = 0.0
        self._gn = 0
        self._gp = (0.0, 0.0)
        self._gp0 = (0.0, 0.0)
        self._g = (0.0, 0.0)  # ∂q/∂p of each valve's table at its last command, kg/(s·Pa)
        self._sens = [0.0, 0.0, 0.0, 0.0]  # Σ g_P q_P dt, Σ q_P² dt, Σ g_N q_N dt, Σ q_N² dt

    # -- the estimator interface used by the check ---------------------------------
    @property
    def y_hat(self) -> float:
        return self._y

    @property
    def y_hat_centred(self) -> float:
        return self._y - self.model.y_c

    @property
    def c_hat(self) -> float:
        """Estimated k·r·T (J/kg); a common valve gain error shows up here."""
        return self._c_hat

    @property
    def estimating(self) -> bool:
        """ŷ comes from the data (a least-squares solution or the lock-in), not from y0."""
        return self._estimating

    def supersede_previous(self) -> None:
        """The command before the newest was never applied: the one before it stayed."""
        self._q_hist.supersede_previous()

    def push_flows(self, q_p: float, q_n: float) -> None:
        """Record the chamber mass flows commanded from now on (kg/s)."""
        self._q_hist.push(q_p, q_n)

    def push_sensitivity(self, g_p: float, g_n: float) -> None:
        """How each valve's tabled flow at its newest command changes with its chamber's
        reading, ``∂q_i/∂p_i`` (kg/(s·Pa)): a reading off by δ makes the tables count
        ``g·δ`` of flow the valve does not give (:meth:`budget`, the sensors term)."""
        self._g = (g_p, g_n)

    def start(self, p_p: float, p_n: float) -> None:
        """Begin integrating: the pressures at the start of the excitation."""
        self._started = True
        self._p0 = (p_p, p_n)
        self._gp0 = self._gp = (p_p, p_n)
        self._dp_last = (0.0, 0.0)
        self._m_p = 0.0
        self._m_n = 0.0

    def update(self, dt: float, p_p: float, p_n: float, held: bool = False) -> float:
        """Take one sample of the chamber pressures (Pa); return ŷ (m), eqs. (1)-(4).

        ``held``: the valves held the chambers over this sample (no command reached them):
        the lock-in keeps its last ŷ until this sample has left its one-period window (a
        window with a stall in it is no steady sine, and its fit can be centimetres off)."""
        if not self._started:
            return self._y
        if held:
            self._blank_until = self._t + dt + self._period
        q_p, q_n = self._q_hist.delayed()
        if self.wants_sensitivity:
            g, sn = self._g, self._sens
            sn[0] += g[0] * q_p * dt
            sn[1] += q_p * q_p * dt
            sn[2] += g[1] * q_n * dt
            sn[3] += q_n * q_n * dt
        m_p = self._m_p + q_p * dt
        m_n = self._m_n + q_n * dt
        self._m_p = m_p
        self._m_n = m_n
        p0p, p0n = self._p0
        dpp = p_p - p0p
        dpn = p_n - p0n
        mp = m_p * self._ratio
        mn = m_n
        if self._highpass_on:
            mp, mn, dpp, dpn = self._highpass(dt, mp, mn, dpp, dpn)
        t = self._t + dt
        self._t = t
        if self._detrend:
            # the gas model steps every _GAS_EVERY samples on these sums (its time
            # constants are ≥ 0.1 s); in and out flows apart, as their terms differ
            gq = self._gq
            if q_p > 0.0:
                gq[0] += q_p * dt
            else:
                gq[1] += q_p * dt
            if q_n > 0.0:
                gq[2] += q_n * dt
            else:
                gq[3] += q_n * dt
            self._gdt += dt
            self._gp = (p_p, p_n)
            self._gn += 1
            if self._gn >= _GAS_EVERY:
                self._gas_step()
        lock_y = self._lock_y
        if self._lockin_on:
            # Eq. (3): slide the one-period window by this sample. e^{-jωt} as cmath.exp of
            # (0, −ωt) is (cos ωt, −sin ωt) to the bit, at half the cost of building it.
            e = cmath.exp(self._njw * t) * dt
            zmp = mp * e
            zmn = mn * e
            zpp = dpp * e
            zpn = dpn * e
            hist = self._hist
            hist.append((t, zmp, zmn, zpp, zpn))
            z_mp = self._z_mp + zmp
            z_mn = self._z_mn + zmn
            z_pp = self._z_pp + zpp
            z_pn = self._z_pn + zpn
            self._dp_last = (dpp, dpn)
            period = self._period
            cut = t - period
            while hist[0][0] <= cut:  # never the row just added: t > t − T
                _, omp, omn, opp, opn = hist.popleft()
                z_mp -= omp
                z_mn -= omn
                z_pp -= opp
                z_pn -= opn
            self._z_mp, self._z_mn, self._z_pp, self._z_pn = z_mp, z_mn, z_pp, z_pn
            if self._detrend:
                self._trend_step(t, dt, e, mp, mn, dpp, dpn, cut)
            if t >= period:  # eq. (4) every lockin_every samples, once a period is seen
                n_upd = self._n_upd + 1
                self._n_upd = n_upd
                # (a stall in the window keeps the last ŷ)
                if t >= self._blank_until and (lock_y is None or not n_upd % self._lockin_every):
                    raw = self._demodulate(*self._amplitudes())
                    if raw is not None:
                        self._lock_y = lock_y = self._clip(raw)
                        self._estimating = True
                if lock_y is not None:
                    self._y = lock_y
                    return lock_y  # the running least squares is no longer read
        # Eq. (1): rows scaled by k = 1/(V_Σ·1e5).
        k = self._k
        c_nom = self._c_nom
        r11 = c_nom * mp * k
        r12 = self._neg_vsum * dpp * k
        r21 = c_nom * mn * k
        r22 = self._vsum * dpn * k  # = y2
        if dt != self._dt_phi:
            self._phi = math.exp(-dt / self.settings.forgetting_time_s)
            self._dt_phi = dt
        phi = self._phi
        # Eq. (2).
        a11 = phi * self._a11 + r11 * r11 + r21 * r21
        a12 = phi * self._a12 + r11 * r12 + r21 * r22
        a22 = phi * self._a22 + r12 * r12 + r22 * r22
        b1 = phi * self._b1 + r21 * r22
        b2 = phi * self._b2 + r22 * r22
        self._a11, self._a12, self._a22, self._b1, self._b2 = a11, a12, a22, b1, b2
        if not self._lockin_on:  # per-period batches of the time-domain fit
            pa, pb = self._pa, self._pb
            pa[0] += r11 * r11 + r21 * r21
            pa[1] += r11 * r12 + r21 * r22
            pa[2] += r12 * r12 + r22 * r22
            pb[0] += r21 * r22
            pb[1] += r22 * r22
        if abs(m_p) + abs(m_n) > self.settings.min_mass_kg:
            det = a11 * a22 - a12 * a12
            scale = a11 * a22
            if scale > 0.0 and det > 1e-9 * scale:
                self._estimating = True
                self._c_hat = (a22 * b1 - a12 * b2) / det * c_nom
                self._y = self._clip(
                    ((a11 * b2 - a12 * b1) / det * self._vsum - self._vp0) / self._s
                )
        return self._y

    def _trend_step(
        self,
        t: float,
        dt: float,
        e: complex,
        mp: float,
        mn: float,
        dpp: float,
        dpn: float,
        cut: float,
    ) -> None:
        """Slide the sums of eq. (3') by this sample (and drop what left the window)."""
        tdt = t * dt
        c = self._tcum
        row = (
            c[0] + dt,
            c[1] + tdt,
            c[2] + t * tdt,
            c[3] + mp * dt,
            c[4] + mn * dt,
            c[5] + dpp * dt,
            c[6] + dpn * dt,
            c[7] + mp * tdt,
            c[8] + mn * tdt,
            c[9] + dpp * tdt,
            c[10] + dpn * tdt,
        )
        e0, e1, e2 = self._ecum
        e0 += e
        e1 += t * e
        e2 += e * e / dt  # e^{-2jωt} dt
        self._tcum = row
        self._ecum = (e0, e1, e2)
        th = self._thist
        th.append((t, row, e0, e1, e2))
        if th[0][0] <= cut:
            old = th.popleft()
            while th[0][0] <= cut:
                old = th.popleft()
            self._tbase = old[1]
            self._ebase = (old[2], old[3], old[4])

    @property
    def _tsum(self) -> list[float]:
        """The window's sums of eq. (3'): dt, t dt, t² dt, X dt ×4, t X dt ×4."""
        return [a - b for a, b in zip(self._tcum, self._tbase, strict=True)]

    def _esum(self) -> tuple[complex, complex, complex]:
        """The window's Σ e dt, Σ t e dt, Σ e² dt."""
        c, b = self._ecum, self._ebase
        return c[0] - b[0], c[1] - b[1], c[2] - b[2]

    def _line(self, i: int) -> tuple[float, float]:
        """The window's least-squares line ``a + b t`` of signal ``i`` (0..3), alone."""
        acc = self._tsum
        s0, s1, s2 = acc[0], acc[1], acc[2]
        sx, stx = acc[3 + i], acc[7 + i]
        det = s0 * s2 - s1 * s1
        if s0 <= 0.0 or det <= 1e-18 * s0 * s2:
            return (sx / s0 if s0 > 0.0 else 0.0), 0.0
        b = (s0 * stx - s1 * sx) / det
        return (sx - b * s1) / s0, b

    def _amplitudes(self) -> tuple[complex, complex, complex, complex]:
        """The window's amplitudes of (M_P, M_N, Δp_P, Δp_N): eq. (3), or (3') with the
        trend removed.

        Eq. (3'): each signal is fitted over the window by ``a + b t + γ_c cos ωt + γ_s sin ωt``
        (weights dt; a line alone would take part of the sine with it, since a sine has a
        linear component over one period), and its amplitude is that of the sinusoid,
        ``(Σdt/2)(γ_c − jγ_s)``, on the scale of eq. (3)."""
        z = (self._z_mp, self._z_mn, self._z_pp, self._z_pn)
        if not self._detrend:
            return z
        acc = self._tsum
        s0, s1, s2 = acc[0], acc[1], acc[2]
        e0, e1, e2 = self._esum()
        sc, ss = e0.real, -e0.imag  # Σ cos dt, Σ sin dt
        tc, ts = e1.real, -e1.imag  # Σ t cos dt, Σ t sin dt
        cc = 0.5 * (s0 + e2.real)  # Σ cos² dt
        sn = 0.5 * (s0 - e2.real)  # Σ sin² dt
        cs = -0.5 * e2.imag  # Σ cos sin dt
        normal = [
            [s0, s1, sc, ss],
            [s1, s2, tc, ts],
            [sc, tc, cc, cs],
            [ss, ts, cs, sn],
        ]
        rhs = [[acc[3 + i], acc[7 + i], z[i].real, -z[i].imag] for i in range(4)]
        sol = _solve4(normal, rhs)
        if sol is None:
            return z
        half = 0.5 * s0
        out = [half * complex(x[2], -x[3]) for x in sol]
        return out[0], out[1], out[2], out[3]

    def _gas_step(self) -> None:
        """Step each chamber's gas temperature over the samples summed since the last step
        (first order, the leak check's model).

        At fixed volume, with inflow at the supply temperature and outflow at the gas's::

            m c_v dT/dt = q (c_p T_s − c_v T)  (q > 0),   q r T  (q < 0),   + h A (T_w − T)

        ``m = p V/(r T)``, V at the current estimate, for each heat-transfer variant. Over
        the step the flows are their means and m is held, so the equation is linear in T,
        ``m dT/dt = a − b T``, and is integrated exactly.
        """
        dt = self._gdt
        qi_p, qo_p, qi_n, qo_n = self._gq
        self._gq = [0.0, 0.0, 0.0, 0.0]
        self._gdt = 0.0
        self._gn = 0
        if dt <= 0.0:
            return
        p_p, p_n = self._gp
        s_p, s_n = self._gp0  # the pressures at the step's start
        self._gp0 = self._gp
        g = self.settings.gamma
        r = self._gas_r
        tw = self._temp
        vp = self._vp0 + self._s * self._y
        vn = self._vsum - vp
        if vp <= 0.0 or vn <= 0.0:
            return
        ap = self._two_s + self._perimeter * vp / self._s
        an = self._two_s + self._perimeter * vn / self._s
        chambers = (
            (s_p, p_p, qi_p / dt, qo_p / dt, vp, ap),
            (s_n, p_n, qi_n / dt, qo_n / dt, vn, an),
        )
        for k, h in enumerate(self._h_variants):
            tt = self._temps[k]
            for i, (p0, p1, q_in, q_out, v, area) in enumerate(chambers):
                temp = tt[i]
                if p0 <= 0.0 or p1 <= 0.0 or temp <= 0.0:
                    continue
                hc = (g - 1.0) * h * area / r
                a = q_in * g * tw + hc * tw
                b = q_in - q_out * (g - 1.0) + hc  # ≥ 0: q_out ≤ 0
                # Heun on the mass: the step once with m at the start, then again with the
                # mean of 1/m at its two ends (m = pV/(rT) moves with T and p)
                inv0 = r * temp / (p0 * v)
                t1 = _gas_exp(temp, a, b, dt * inv0)
                inv = 0.5 * (inv0 + r * t1 / (p1 * v))
                tt[i] = _gas_exp(temp, a, b, dt * inv)

    def _highpass(
        self, dt: float, mp: float, mn: float, dpp: float, dpn: float
    ) -> tuple[float, float, float, float]:
        """Identical first-order high-pass on (M_P, M_N, Δp_P, Δp_N)."""
        alpha = 1.0 / (1.0 + 2.0 * math.pi * self.settings.highpass_hz * dt)
        raw = (mp, mn, dpp, dpn)
        prev, out = self._hp_prev, self._hp_out
        for i in range(4):
            out[i] = alpha * (out[i] + raw[i] - prev[i])
            prev[i] = raw[i]
        return out[0], out[1], out[2], out[3]

    def _demodulate(
        self,
        mp_: complex,
        mn_: complex,
        pp_: complex,
        pn_: complex,
        htc_scale: float = 1.0,
        y_at: float | None = None,
        p_last: tuple[float, float] | None = None,
    ) -> float | None:
        """ŷ, not yet projected onto the stroke (:meth:`_clip`), from the complex amplitudes
        (eq. 3) of M_P, M_N, Δp_P, Δp_N: the 3-unknown least
        squares of eq. (4), ``x = (Re c/c_nom, Im c/c_nom, V_P/V_Σ)``. Its fit (the spare
        residual relative to the right-hand side, and ĉ) is kept in ``_fit``.

        ``htc_scale`` scales the thermal model's h (the budget's variants), ``y_at`` and
        ``p_last`` the position and pressures the thermal factors are evaluated at."""
        vs = self._vsum
        if self._thermal_on:
            # chamber-specific thermal factor (eq. 5) at the current volume estimate (one
            # fixed-point step per call; ŷ moves little between calls)
            vp = self._vp0 + self._s * (self._y if y_at is None else y_at)
            vn = vs - vp
            if p_last is None:
                p0p, p0n = self._p0
                dpp, dpn = self._dp_last
                p_last = (p0p + dpp, p0n + dpn)
            mp_ = mp_ * self._thermal(vp, p_last[0], htc_scale)
            mn_ = mn_ * self._thermal(vn, p_last[1], htc_scale)
        cn = self._c_nom
        # rows (a1, a2, a3 | b) scaled by 1/(V_Σ·|P| scale):
        #   (cn Re M_P, −cn Im M_P, −V_Σ Re P_P | 0), (cn Im M_P, cn Re M_P, −V_Σ Im P_P | 0),
        #   (cn Re M_N, −cn Im M_N,  V_Σ Re P_N | V_Σ Re P_N), (… Im … | V_Σ Im P_N)
        sc = 1.0 / max(abs(pp_) + abs(pn_), 1e-30) / vs
        p1, p2, p3 = cn * mp_.real * sc, -cn * mp_.imag * sc, -vs * pp_.real * sc
        q1, q2, q3 = cn * mp_.imag * sc, cn * mp_.real * sc, -vs * pp_.imag * sc
        r1, r2, r3 = cn * mn_.real * sc, -cn * mn_.imag * sc, vs * pn_.real * sc
        s1, s2, s3 = cn * mn_.imag * sc, cn * mn_.real * sc, vs * pn_.imag * sc
        if not self._detrend:
            x = _lstsq3(p1, p2, p3, q1, q2, q3, r1, r2, r3, s1, s2, s3)
            if x is None:
                return None
            return (x[2] * vs - self._vp0) / self._s
        x = _lstsq3(p1, p2, p3, q1, q2, q3, r1, r2, r3, s1, s2, s3)
        if x is None:
            return None
        x1, x2, x3 = x
        # the spare residual: eq. (4) with the fitted x, against its right-hand side
        e1 = p1 * x1 + p2 * x2 + p3 * x3
        e2 = q1 * x1 + q2 * x2 + q3 * x3
        e3 = r1 * x1 + r2 * x2 + r3 * x3 - r3
        e4 = s1 * x1 + s2 * x2 + s3 * x3 - s3
        rhs = math.hypot(r3, s3)
        resid = math.sqrt(e1 * e1 + e2 * e2 + e3 * e3 + e4 * e4) / rhs if rhs > 0 else math.inf
        self._fit = (resid, complex(x1, x2))
        return (x3 * vs - self._vp0) / self._s

    def _thermal(self, v: float, p: float, htc_scale: float = 1.0) -> complex:
        """θ of eq. (5) for a chamber of volume v at pressure p."""
        s = self._s
        area = self._two_s + self._perimeter * v / s
        tau = p * v / (self._g1h * htc_scale * area * self._temp)
        jwt = self._jw * tau
        gamma = self.settings.gamma
        return (gamma * jwt + 1.0) / (jwt + 1.0) / gamma

    def end_period(self) -> None:
        """Close a batch (one excitation period): store its own estimate."""
        if self._lockin_on and self._hist:
            z = self._amplitudes()
            raw = self._demodulate(*z)
            if raw is not None:
                self._periods_raw.append(raw)
                if self._detrend:
                    self._keep_record(self._clip(raw), z)
            return
        x = _solve2(self._pa, self._pb)
        if x is not None:
            self._periods_raw.append((x[1] * self._vsum - self._vp0) / self.model.s)
        self._pa = [0.0, 0.0, 0.0]
        self._pb = [0.0, 0.0]

    def _keep_record(self, y: float, z: tuple[complex, complex, complex, complex]) -> None:
        if self._gn:
            self._gas_step()  # the temperatures up to this sample
        acc = self._tsum
        s0 = acc[0]
        if s0 <= 0.0:
            return
        w = self.settings.lockin_omega_rad_s
        resid, c = self._fit
        p0p, p0n = self._p0
        dpp, dpn = self._dp_last
        mp_raw = acc[3] / s0 / (self._ratio or 1.0)  # the tables' own (uncalibrated)
        rec = _Record(
            t=self._t,
            y=y,
            resid=resid,
            c=c,
            q_amp=(2.0 * w * abs(z[0]) / s0 / (self._ratio or 1.0), 2.0 * w * abs(z[1]) / s0),
            m_bar=(mp_raw, acc[4] / s0),
            dp_bar=(acc[5] / s0, acc[6] / s0),
            temps=tuple((tt[0], tt[1]) for tt in self._temps),
            z=z,
            p_last=(p0p + dpp, p0n + dpn),
        )
        self._records.append(rec)
        self._all_records.append(rec)

    @property
    def _periods(self) -> list[float]:
        """The periods' estimates projected onto the stroke."""
        return [self._clip(v) for v in self._periods_raw]

    def discard_periods(self) -> None:
        self._periods_raw.clear()
        self._sens = [0.0, 0.0, 0.0, 0.0]
        self._records.clear()
        self._pa = [0.0, 0.0, 0.0]
        self._pb = [0.0, 0.0]

    def interval(self) -> tuple[float, float] | None:
        """(ŷ, 95 % half-width) from the batch means of the periods seen since the last
        :meth:`discard_periods`; None with fewer than two periods."""
        ys = self._periods
        n = len(ys)
        if n < 2:
            return None
        mean = sum(ys) / n
        var = sum((v - mean) ** 2 for v in ys) / (n - 1)
        half = student_t975(n - 1) * math.sqrt(var / n)
        st = self.settings
        floor = math.hypot(st.floor_m, st.scale_floor * (mean - self.model.y_c))
        return mean, math.hypot(half, floor)

    # -- the budget, the validity gate, the leak check -------------------------------
    def budget(self) -> Budget | None:
        """The 95 % interval with every term (:class:`Budget`); None before two periods.

        * noise: the batch means' Student-t half-width (:meth:`interval` without floor);
        * valves: ``∂y/∂ln ρ·√(u_P² + u_N²)`` (eq. 6), ``u_i² = rel_i² + (a_i/(Q_i + a_i/κ_i))²``
          at the chamber's fundamental flow amplitude ``Q_i``; calibrated, what the
          calibration's model leaves (``calibrated_gain_residual``,
          ``calibrated_valve_residual`` of the near-neutral part), and the final ŷ carries
          the calibration's near-neutral correction;
        * dead volumes: ``√(((1−f)σ_P)² + (f σ_N)²)/S`` with ``f = V_P/V_Σ`` (uncalibrated);
        * sensors: ``∂y/∂ln ρ·√2·span`` (a span error scales Δp like a valve error scales M),
          and the offsets and drifts stated, read into the tables (:meth:`_offset_term`);
        * calibration: ``√(J C Jᵀ)`` with ``J = ∂y/∂(r, β_P, β_N, δ_P, δ_N)`` and C the
          calibration's covariance;
        * thermal: the largest change of ŷ with h divided or multiplied by
          ``thermal_htc_factor`` (a 95 % bound), plus the stated floor.
        """
        ys = self._periods
        n = len(ys)
        if n < 2:
            return None
        mean = sum(ys) / n
        var = sum((v - mean) ** 2 for v in ys) / (n - 1)
        noise = student_t975(n - 1) * math.sqrt(var / n)
        st = self.settings
        q = self.quality
        s = self._s
        vp = self._vp0 + s * mean
        vn = self._vsum - vp
        g = vp * vn / (s * self._vsum)  # eq. (6)
        f = vp / self._vsum
        recs = self._records
        if recs:
            qp = sum(r.q_amp[0] for r in recs) / len(recs)
            qn = sum(r.q_amp[1] for r in recs) / len(recs)
        else:
            qp = qn = math.inf
        nn_p, nn_n = q.near_neutral(qp, qn)
        mean_fit = mean  # the batch's own estimate (the thermal variants compare with it)
        g_fit = g
        # the tables' own ratio, from the estimate before its projection onto the stroke
        mean_raw = sum(self._periods_raw) / n
        vp_raw = self._vp0 + s * mean_raw
        vn_raw = self._vsum - vp_raw
        if vp_raw <= 0.0 or vn_raw <= 0.0:
            vp_raw, vn_raw = vp, vn
        rho_raw = vp_raw / vn_raw / (st.calibration_ratio or 1.0)
        if st.calibrated:
            # the calibration's near-neutral correction at this check's flows
            bp, bn = st.calibration_beta
            qcp, qcn = st.calibration_qc
            fp, fn = phi(qp, qcp), phi(qn, qcn)
            dlr = bp * fp - bn * fn
            if dlr:
                rho = vp / vn * math.exp(dlr)
                vp = self._vsum * rho / (1.0 + rho)
                vn = self._vsum - vp
                mean = self._clip((vp - self._vp0) / s)
                vp = self._vp0 + s * mean
                vn = self._vsum - vp
                g = vp * vn / (s * self._vsum)
                f = vp / self._vsum
            res = st.calibrated_valve_residual
            gr = st.calibrated_gain_residual
            valves = g * math.sqrt(2.0 * gr**2 + (res * nn_p) ** 2 + (res * nn_n) ** 2)
            dead = 0.0
            sensors = 0.0
            # y = y(ln ρ̂ + ln(1+r) + β_P φ_P − β_N φ_N; δ_P, δ_N): J = ∂y/∂(r, β_P, β_N, δ_P, δ_N)
            jac = (g / st.calibration_ratio, g * fp, -g * fn, -(1.0 - f) / s, f / s)
            cov = st.calibration_covariance
            var_c = 0.0
            if len(cov) == 25:
                for i in range(5):
                    for j in range(5):
                        var_c += jac[i] * cov[5 * i + j] * jac[j]
            calib = math.sqrt(max(var_c, 0.0))
        else:
            u_p = math.hypot(q.flow_rel_p, nn_p)
            u_n = math.hypot(q.flow_rel_n, nn_n)
            valves = g * math.hypot(u_p, u_n)
            dead = math.hypot((1.0 - f) * q.dead_volume_p_m3, f * q.dead_volume_n_m3) / s
            sensors = g * math.sqrt(2.0) * q.span_rel
            calib = 0.0
        sensors = math.hypot(sensors, self._offset_term(g, recs, st.calibrated))
        thermal = self._thermal_bound(mean_fit) if self._thermal_on else 0.0
        # the scale floor (the thermal difference of a small and a large chamber, ∝ |y − y_c|)
        # is a scale error: a calibration's dead-volume terms absorb it
        scale = 0.0 if st.calibrated else st.scale_floor
        floor = math.hypot(st.floor_m, scale * (mean - self.model.y_c))
        sigma_sys = math.sqrt(valves**2 + dead**2 + sensors**2 + calib**2)
        # ŷ still moving across the batch beyond what its noise explains (the gas settling):
        # the settled value may lie as far again
        drift, drift_sd = _drift(recs)
        settling = math.sqrt(max(drift * drift - (2.0 * drift_sd) ** 2, 0.0))
        u95 = math.sqrt(
            noise**2 + (2.0 * sigma_sys) ** 2 + thermal**2 + floor**2 + settling**2
        )
        # what the calibration's valve model cannot follow counts as this check's own noise
        unmodelled = st.calibrated_valve_residual * g_fit * math.hypot(nn_p, nn_n)
        sigma_fit = math.sqrt(
            (noise / 2.0) ** 2
            + (thermal / 2.0) ** 2
            + (floor / 2.0) ** 2
            + (settling / 2.0) ** 2
            + unmodelled**2
        )
        return Budget(
            y_hat_m=mean,
            u95_m=u95,
            noise95_m=noise,
            valves_m=valves,
            dead_volume_m=dead,
            sensors_m=sensors,
            calibration_m=calib,
            thermal95_m=thermal,
            floor_m=floor,
            settling95_m=settling,
            calibrated=st.calibrated,
            periods=n,
            flow_amplitude_kg_s=(qp, qn),
            volume_ratio_raw=rho_raw,
            sigma_fit_m=sigma_fit,
            sensitivity_m=g,
        )

    def _offset_term(self, g: float, recs: list[_Record], calibrated: bool) -> float:
        """The sensors' offsets on ŷ, m (1 σ): the tables give each valve's flow at the
        *reading*, so a reading off by δ_i counts ``g_i δ_i`` of flow the valve does not
        give, and the flow amplitude is off by ``s_i δ_i`` with ``s_i = Σ g_i q_i dt /
        Σ q_i² dt`` over the batch: ``σ = ∂y/∂ln ρ·σ_δ·√(s_P² + s_N²)`` (eq. 6), with
        ``σ_δ² = offset² + (drift·t)²`` at the batch's mean time since the start. A
        calibration fitted with the offsets of its own checks absorbs a steady offset (its
        valve ratio): calibrated, only the drift counts. (A constant 2.3 kPa on P moved ŷ
        by 0.07–0.13 mm on the reference bench at +8 mm: ``docs/estimator.md``.)"""
        q = self.quality
        sn = self._sens
        if not self.wants_sensitivity or sn[1] <= 0.0 or sn[3] <= 0.0:
            return 0.0
        t_b = sum(r.t for r in recs) / len(recs) if recs else self._t
        drift = q.drift_pa_s * t_b
        sig = drift if calibrated else math.hypot(q.offset_pa, drift)
        return abs(g) * sig * math.hypot(sn[0] / sn[1], sn[2] / sn[3])

    def _thermal_bound(self, mean: float) -> float:
        """Largest |Δŷ| over the batch when h is divided or multiplied by the factor."""
        recs = self._records
        if not recs:
            return 0.0
        f = max(self.settings.thermal_htc_factor, 1.0)
        dev = 0.0
        for scale in (1.0 / f, f):
            ys = []
            for r in recs:
                y = self._demodulate(*r.z, htc_scale=scale, y_at=r.y, p_last=r.p_last)
                if y is not None:
                    ys.append(self._clip(y))
            if ys:
                dev = max(dev, abs(sum(ys) / len(ys) - mean))
        return dev

    def validity(self, limits: ValidityLimits | None = None) -> Validity | None:
        """Does the model of eq. (4) explain the batch? None before a batch with fits.

        Invalid when the spare residual (median over the batch) exceeds
        ``limits.max_residual`` or ĉ/c_nom leaves ``limits.c_ratio`` or its phase
        ``limits.max_c_phase_rad``: a leak, a drifting temperature or a moving piston makes
        chamber pressures that no pair (c, V_P) explains.
        """
        lim = limits or ValidityLimits()
        recs = self._records
        if not recs:
            return None
        res = sorted(r.resid for r in recs)
        resid = res[len(res) // 2]
        cs = [r.c for r in recs]
        c = sum(cs) / len(cs)
        c_ratio = abs(c)
        phase = cmath.phase(c) if c != 0 else 0.0
        why = []
        if not resid <= lim.max_residual:
            why.append(
                f"the spare residual of the lock-in fit is {resid:.2%} "
                f"(limit {lim.max_residual:.2%})"
            )
        lo, hi = lim.c_ratio
        if not lo <= c_ratio <= hi:
            why.append(
                f"the estimated gas constant k·r·T is {c_ratio:.2f}× the description's "
                f"(plausible {lo:.2f}–{hi:.2f})"
            )
        if abs(phase) > lim.max_c_phase_rad:
            why.append(
                f"the common lag of ĉ is {phase:+.3f} rad (limit ±{lim.max_c_phase_rad:.3f})"
            )
        drift, sd = _drift(recs)
        if drift > max(lim.max_drift_sigma * sd, lim.min_drift_m):
            why.append(
                f"ŷ moved by {drift * 1e3:.3f} mm across the batch (its noise explains "
                f"{sd * 1e3:.3f} mm): the piston moves or the gas is not settled"
            )
        return Validity(not why, "; ".join(why), resid, c_ratio, phase, drift, sd)

    def leak(self) -> LeakEstimate | None:
        """Each chamber's leak over the excitation periods (None with fewer than three).

        Per period k the chamber's gas mass from its mean pressure and the model's gas
        temperature, ``m_k = p̄_k V̂/(r T_k)`` (:meth:`_gas_step`), against the mass the tables
        delivered, ``M̄_k``: the least-squares slope of ``M̄_k − m_k`` over the periods is the
        leak (out of the chamber). Its 95 % half-width combines the slope's own
        (Student t), the spread over the heat-transfer variants, and the valves' null
        flow (``null_flow_uncertainty_kg_s``) or, calibrated, the baseline's σ.
        """
        recs = [r for r in self._all_records if r.t >= self._period * 1.999]
        if len(recs) < 3:
            return None
        st = self.settings
        q = self.quality
        r_gas = self._gas_r
        y = self._y
        vp = self._vp0 + self._s * y
        vols = (vp, self._vsum - vp)
        p0 = self._p0
        ts = [r.t for r in recs]
        leaks: list[list[float]] = [[], []]
        noise: list[float] = [0.0, 0.0]
        for k in range(len(self._h_variants)):
            for i in range(2):
                d = [
                    r.m_bar[i] - (p0[i] + r.dp_bar[i]) * vols[i] / (r_gas * r.temps[k][i])
                    for r in recs
                ]
                slope, se = _slope(ts, d)
                leaks[i].append(slope)
                if k == 0:
                    noise[i] = student_t975(len(recs) - 2) * se
        base = (
            baseline_leaks(st.leak_baseline_kg_s, st.leak_baseline_slope_kg_s_m3, *vols)
            if st.leak_baseline_sigma_kg_s is not None
            else (0.0, 0.0)
        )
        valve_sig = (
            (st.leak_baseline_sigma_kg_s, st.leak_baseline_sigma_kg_s)
            if st.leak_baseline_sigma_kg_s is not None
            else (q.null_flow_p_kg_s, q.null_flow_n_kg_s)
        )
        est = [leaks[i][0] - base[i] for i in range(2)]
        th = [max(abs(v - leaks[i][0]) for v in leaks[i]) for i in range(2)]
        if st.leak_baseline_sigma_kg_s is not None:
            # against a baseline the thermal model's bias is common to both: what is left
            # is its change with the conditions (the baseline's spread carries the rest)
            th = [st.leak_thermal_residual * x for x in th]
        u = [math.sqrt(noise[i] ** 2 + th[i] ** 2 + (2.0 * valve_sig[i]) ** 2) for i in range(2)]
        pbar = tuple(p0[i] + sum(r.dp_bar[i] for r in recs) / len(recs) for i in range(2))
        return LeakEstimate(
            leak_p_kg_s=est[0],
            leak_n_kg_s=est[1],
            u95_p_kg_s=u[0],
            u95_n_kg_s=u[1],
            noise95_kg_s=(noise[0], noise[1]),
            thermal95_kg_s=(th[0], th[1]),
            valves_kg_s=(valve_sig[0], valve_sig[1]),
            pressure_pa=(pbar[0], pbar[1]),
            baseline=st.leak_baseline_sigma_kg_s is not None,
            span_s=ts[-1] - ts[0],
        )

    def _clip(self, y: float) -> float:
        """y projected onto the stroke [−l/2, l/2] (as ``min(max(y, −l/2), l/2)``)."""
        hs = self._half_stroke
        lo = -hs
        y = lo if lo > y else y
        return hs if hs < y else y


@dataclass(frozen=True)
class ValidityLimits:
    """Where the model stops explaining the data (:meth:`PycnometerEstimator.validity`)."""

    max_residual: float = 0.02
    """Largest spare residual of eq. (4), relative to its right-hand side."""
    c_ratio: tuple[float, float] = (0.8, 1.6)
    """Plausible ĉ/c_nom: γ/k = 1.17 for an adiabatic gas at the described temperature,
    times a common valve gain and temperature error."""
    max_c_phase_rad: float = 0.25
    """Largest common lag of ĉ (valve dynamics, heat exchange)."""
    max_drift_sigma: float = 6.0
    """ŷ may move across the batch by at most this many of its own standard deviations ..."""
    min_drift_m: float = 1.5e-4
    """... and at least this far before the gate calls it motion. Below it the drift
    widens the interval (``Budget.settling95_m``). At 0.1 mm, healthy checks over Zenoh
    ended model invalid on 0.10–0.12 mm of settling (fleet bench, fault suite); in-process
    healthy checks move 0.002–0.07 mm, and 20 kPa/s sensor drifts on datasheet plants
    0.18–1.15 mm."""


def _gas_exp(temp: float, a: float, b: float, k: float) -> float:
    """T after a step of ``dT/dt = (a − b T)/m`` at fixed ``k = dt/m``: exactly."""
    x = b * k
    if x > 1e-9:
        t_inf = a / b
        return t_inf + (temp - t_inf) * math.exp(-x)
    return temp + k * (a - b * temp)


def _solve4(a: list[list[float]], rhs: list[list[float]]) -> list[list[float]] | None:
    """Solve the symmetric 4×4 system ``a x = b`` for each right-hand side b (Gaussian
    elimination with partial pivoting); None if it is singular."""
    m = [row[:] for row in a]
    bs = [b[:] for b in rhs]
    n = 4
    scale = max(abs(m[i][i]) for i in range(n)) or 1.0
    for k in range(n):
        piv = max(range(k, n), key=lambda i: abs(m[i][k]))
        if abs(m[piv][k]) <= 1e-15 * scale:
            return None
        if piv != k:
            m[k], m[piv] = m[piv], m[k]
            for b in bs:
                b[k], b[piv] = b[piv], b[k]
        inv = 1.0 / m[k][k]
        for i in range(k + 1, n):
            f = m[i][k] * inv
            if f == 0.0:
                continue
            row_i, row_k = m[i], m[k]
            for j in range(k, n):
                row_i[j] -= f * row_k[j]
            for b in bs:
                b[i] -= f * b[k]
    out = []
    for b in bs:
        x = [0.0] * n
        for i in range(n - 1, -1, -1):
            acc = b[i]
            for j in range(i + 1, n):
                acc -= m[i][j] * x[j]
            x[i] = acc / m[i][i]
        out.append(x)
    return out


def _drift(recs: list[_Record]) -> tuple[float, float]:
    """(|slope|·span of the periods' ŷ over time, its 1-σ from their second differences)."""
    n = len(recs)
    if n < 3:
        return 0.0, math.inf
    ts = [r.t for r in recs]
    ys = [r.y for r in recs]
    b, _ = _slope(ts, ys)
    span = ts[-1] - ts[0]
    d2 = [ys[k + 1] - 2.0 * ys[k] + ys[k - 1] for k in range(1, n - 1)]
    sig_p = math.sqrt(sum(x * x for x in d2) / len(d2) / 6.0)
    tm = sum(ts) / n
    stt = sum((t - tm) ** 2 for t in ts)
    return abs(b) * span, sig_p * span / math.sqrt(stt) if stt > 0 else math.inf


def _slope(t: list[float], d: list[float]) -> tuple[float, float]:
    """Least-squares slope of d(t) and its standard error."""
    n = len(t)
    tm = sum(t) / n
    dm = sum(d) / n
    stt = sum((a - tm) ** 2 for a in t)
    if stt <= 0.0:
        return 0.0, math.inf
    b = sum((a - tm) * (v - dm) for a, v in zip(t, d, strict=True)) / stt
    if n <= 2:
        return b, math.inf
    res = sum((v - dm - b * (a - tm)) ** 2 for a, v in zip(t, d, strict=True))
    return b, math.sqrt(res / (n - 2) / stt)


def _lstsq3(
    p1: float,
    p2: float,
    p3: float,
    q1: float,
    q2: float,
    q3: float,
    r1: float,
    r2: float,
    r3: float,
    s1: float,
    s2: float,
    s3: float,
) -> tuple[float, float, float] | None:
    """x of the least squares ``A x = b`` with the rows ``(p | 0), (q | 0), (r | r3),
    (s | s3)`` (eq. 4), by Cramer's rule on the normal equations; None if singular."""
    n11 = p1 * p1 + q1 * q1 + r1 * r1 + s1 * s1
    n12 = p1 * p2 + q1 * q2 + r1 * r2 + s1 * s2
    n13 = p1 * p3 + q1 * q3 + r1 * r3 + s1 * s3
    n22 = p2 * p2 + q2 * q2 + r2 * r2 + s2 * s2
    n23 = p2 * p3 + q2 * q3 + r2 * r3 + s2 * s3
    n33 = p3 * p3 + q3 * q3 + r3 * r3 + s3 * s3
    v1 = r1 * r3 + s1 * s3
    v2 = r2 * r3 + s2 * s3
    v3 = r3 * r3 + s3 * s3
    c11 = n22 * n33 - n23 * n23
    c12 = n12 * n33 - n23 * n13
    c13 = n12 * n23 - n22 * n13
    det = n11 * c11 - n12 * c12 + n13 * c13
    scale = n11 * n22 * n33
    if scale <= 0.0 or abs(det) <= 1e-12 * scale:
        return None
    x1 = (v1 * c11 - n12 * (v2 * n33 - n23 * v3) + n13 * (v2 * n23 - n22 * v3)) / det
    x2 = (n11 * (v2 * n33 - v3 * n23) - v1 * c12 + n13 * (n12 * v3 - v2 * n13)) / det
    x3 = (n11 * (n22 * v3 - v2 * n23) - n12 * (n12 * v3 - v2 * n13) + v1 * c13) / det
    return x1, x2, x3


def _solve2(a: list[float], b: list[float]) -> tuple[float, float] | None:
    det = a[0] * a[2] - a[1] * a[1]
    scale = a[0] * a[2]
    if scale <= 0.0 or det <= 1e-9 * scale:
        return None
    return (a[2] * b[0] - a[1] * b[1]) / det, (a[0] * b[1] - a[1] * b[0]) / det
