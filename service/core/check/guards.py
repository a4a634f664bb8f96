"""The standstill guards: on the pneumatic force (pure functions of values), and on the
commanded flows' consistency with the pressures (:class:`FlowConsistency`).

The piston stays put while the net force on the seals stays below the breakaway
force. Friction already carries the part of the window-start force F0 that no
external load balances, so the change ``z1 = F − F0`` may use only the margin
(PROTOCOL.md v1.1; paper eq. 23 generalised)::

    margin = static_friction_min_n − |F0 + load_n|

Every force guard below is a fraction of that margin (:class:`~.config.GuardSettings`).

:class:`FlowConsistency` watches what the force guards cannot see: a pressure sensor the
check's own force loop follows (a drift holds the *measured* force at F0 while the true one
walks off), by comparing the pressures with what the commanded flows predict (eq. 1).
"""

from __future__ import annotations

import cmath
import math
from collections import deque
from dataclasses import dataclass, field

from ..estimator import DescriptionQuality, baseline_leaks
from ..params import ActuatorParams
from .config import CheckConfig, GuardSettings

__all__ = [
    "PositionEvidence",
    "force_margin",
    "force_trip",
    "governor_speed",
    "limit_pressurisation",
    "Arrest",
    "ConsistencyModel",
    "CheckContext",
    "FlowConsistency",
    "flow_consistency",
    "flow_floor",
]

_KG_S_PER_L_MIN = 1.185 / 60.0e3
"""l/min (ANR, ISO 8778: ρ0 = 1.185 kg/m³) → kg/s."""
_GAMMA = 1.4
"""Adiabatic index of air: a chamber's true index lies between 1 (isothermal) and this."""


def force_margin(static_friction_n: float, f0_n: float, load_n: float | None) -> float:
    """``static_friction_min_n − |F0 + load_n|`` (``load_n`` None: friction carries all of F0)."""
    return static_friction_n - abs(f0_n + (load_n or 0.0))


def force_trip(
    z1: float,
    dforce: float,
    margin: float,
    g: GuardSettings,
    fraction: float,
    reaction_s: float = 0.0,
) -> str | None:
    """Why the force guard trips, or None.

    It looks ahead: ``|z1| + |dF/dt|·force_horizon_s`` against ``fraction·margin``, and,
    when the loop's answers reach the valves later than that (``reaction_s``: a loop that
    falls behind must stop while the force still has room for its restore), also where the
    force heads over that time, ``|z1 + dF/dt·reaction_s|`` (a force coming back to F0
    does not trip it).
    """
    horizon = g.force_horizon_s
    predicted = abs(z1) + abs(dforce) * horizon
    if reaction_s > horizon:
        # at most 4 horizons: a derivative is no forecast much beyond that (after a stall
        # of 120 ms the loop's catching up reads ≈ 1000 N/s)
        reach = reaction_s if reaction_s < 4.0 * horizon else 4.0 * horizon
        ahead = abs(z1 + dforce * reach)
        if ahead > predicted:
            predicted, horizon = ahead, reach
    if predicted <= fraction * margin:
        return None
    return (
        f"force: |F - F0| = {abs(z1):.0f} N, heading for {predicted:.0f} N within "
        f"{horizon * 1e3:.0f} ms, beyond {fraction:.0%} of the {margin:.0f} N "
        "force margin"
    )


def governor_speed(z1: float, margin: float, g: GuardSettings) -> float:
    """Rate of trajectory time: 1 below ``governor_start_fraction`` of the margin, falling
    linearly to 0 at ``governor_stop_fraction``."""
    lo, hi = g.governor_start_fraction * margin, g.governor_stop_fraction * margin
    a = abs(z1)
    if a <= lo:
        return 1.0
    return max(0.0, 1.0 - (a - lo) / max(hi - lo, 1e-9))


def limit_pressurisation(
    q_t: float, z1: float, margin: float, g: GuardSettings, b2: float
) -> tuple[float, bool]:
    """The q̂_T safety limiter: ``|B2·q̂_T| ≤ max_rate·(1 − |z1|/(fraction·margin))``.

    While ŷ may be wrong, pressurising leaks into the force (eq. 26), so the allowed
    pressurisation rate shrinks to 0 as the force change approaches the abort level.
    Returns the limited q̂_T and whether the limit acted.
    """
    room = max(0.0, 1.0 - abs(z1) / (g.force_abort_fraction * margin))
    q_lim = g.max_pressurisation_rate_pa_s * room / b2
    if abs(q_t) > q_lim:
        return math.copysign(q_lim, q_t), True
    return q_t, False


WITHIN, HELD, BELIEVED = 0, 1, 2
"""The verdicts of :meth:`PositionEvidence.judge`."""


@dataclass
class PositionEvidence:
    """No single position sample decides: the two-samples rule every position guard uses.

    A reading within ``threshold_m`` of the reference is ``WITHIN`` (and drops a reading
    held before it: a lone outlier). One beyond it is ``HELD`` until the next: that one is
    ``BELIEVED`` when it is beyond the reference on the same side too (a motion, or a
    piston the plant moved), otherwise it is held in turn. With no reference yet, two
    readings within ``threshold_m`` of each other are ``BELIEVED``. A held reading that
    the next one does not confirm was a lone outlier (the caller counts it); ``agreed`` is
    the held one a ``BELIEVED`` reading agreed with.
    """

    threshold_m: float
    held: float | None = None
    agreed: float | None = None

    def judge(self, ref: float | None, v: float) -> int:
        held, thr = self.held, self.threshold_m
        if ref is None:
            agrees = held is not None and abs(v - held) <= thr
        elif abs(v - ref) <= thr:
            self.held = None
            return WITHIN
        else:
            agrees = held is not None and abs(held - ref) > thr and (held - ref) * (v - ref) > 0.0
        if not agrees:
            self.held = v
            return HELD
        self.held, self.agreed = None, held
        return BELIEVED

    def forget(self) -> None:
        self.held = None


@dataclass
class Arrest:
    """After a motion abort, push the force against the motion until the piston stops.

    The position sensor is the one stream that shows the piston moves; the pressures may be
    what is wrong (a drifting reading the force loop followed). So the offset ``df`` added
    to the restore's force reference ramps at ``rate_n_s`` against the last motion seen,
    within ``±limit_n`` of F0, and holds once the piston has stayed within ``threshold_m``
    of its last position for ``still_s``. A motion is believed on two samples in a row
    beyond ``threshold_m`` (a lone outlier turns nothing); a reversal turns the ramp.
    A positive force moves the piston towards +y (eq. 4 with eq. 2's V_P = V0 + S·y).
    """

    direction: float
    """+1: the piston moves towards +y; −1: towards −y."""
    ref_t: float
    ref_y: float
    threshold_m: float
    still_s: float
    limit_n: float
    rate_n_s: float
    df_n: float = 0.0
    still: bool = False
    still_at: float | None = None
    reversals: int = 0
    peak_n: float = 0.0
    evidence: PositionEvidence = field(init=False)

    def __post_init__(self) -> None:
        self.evidence = PositionEvidence(self.threshold_m)

    def on_position(self, t: float, y: float) -> None:
        verdict = self.evidence.judge(self.ref_y, y)
        if verdict == HELD:
            return
        if verdict == BELIEVED:
            new = 1.0 if y > self.ref_y else -1.0
            if new != self.direction:
                self.reversals += 1
            self.direction, self.ref_t, self.ref_y = new, t, y
            self.still, self.still_at = False, None
            return
        if not self.still and t - self.ref_t >= self.still_s:
            self.still, self.still_at = True, t

    def step(self, dt: float) -> float:
        """The force offset for this sample, N."""
        if not self.still:
            df = self.df_n - self.direction * self.rate_n_s * dt
            lim = self.limit_n
            self.df_n = lim if df > lim else -lim if df < -lim else df
            if abs(self.df_n) > self.peak_n:
                self.peak_n = abs(self.df_n)
        return self.df_n

    def info(self) -> dict[str, object]:
        return {
            "peak_force_n": round(self.peak_n, 1),
            "still": self.still,
            "reversals": self.reversals,
        }


# ------------------------------------------------------------------ flow consistency
@dataclass(frozen=True)
class ConsistencyModel:
    """What the description says of each chamber's mass balance, and of its own quality.

    The chamber model is the paper's eq. 1 at v = 0, ``dp_i/dt = k r T/V_i(y) · q_i``
    (eq. 2 for the volumes), with the flows ``q_i`` the valve tables give for the commands.
    The description's stated quality is the estimator's :class:`DescriptionQuality`; a
    calibration's leak baseline (``baseline_kg_s``), when there is one, says what the
    valves' null flows really are on this plant.
    """

    s: float
    """Piston area S, m²."""
    k: float
    """Polytropic index of eq. 1."""
    rt: float
    """r·T of the supply air, J/kg."""
    temperature_k: float
    """T of eq. 1 (the supply temperature), K."""
    v_p0: float
    v_n0: float
    half_stroke: float
    perimeter: float
    """Wetted perimeter of barrel and rod, m (wall area ``2S + perimeter·V/S``)."""
    quality: DescriptionQuality
    """The description's stated standard uncertainties (valves, dead volumes, span)."""
    drift_pa_s: float
    """Each pressure sensor's stated drift (1 σ), Pa/s."""
    leak_kg_s: float
    """The largest leak of a chamber that is no fault (the check's leak limit), kg/s."""
    baseline_kg_s: tuple[float, float] | None = None
    """A calibration's apparent leak of each chamber on the healthy plant (out of it, as
    the leak check's): ``a_i + b·V_i`` kg/s (these are the a_i); None: no calibration."""
    baseline_slope_kg_s_m3: float = 0.0
    """The baseline's b, kg/s per m³ of chamber volume."""
    baseline_sigma_kg_s: float = 0.0
    """The baseline's 1 σ (of a prediction), kg/s: with a baseline it replaces the valves'
    ``null_flow_kg_s`` in the allowance."""

    @classmethod
    def from_params(
        cls,
        params: ActuatorParams,
        leak_limit_l_min: float,
        baseline_kg_s: tuple[float, float] | None = None,
        baseline_slope_kg_s_m3: float = 0.0,
        baseline_sigma_kg_s: float | None = None,
    ) -> ConsistencyModel:
        """From the description; with ``baseline_sigma_kg_s`` (a calibration's leak
        baseline, :func:`~service.core.calibration.apply_calibration`) the valves' null
        flows are the baseline's."""
        c, gas = params.cylinder, params.gas
        calibrated = baseline_sigma_kg_s is not None
        return cls(
            s=c.piston_area_m2,
            k=gas.polytropic_k,
            rt=gas.r_j_per_kg_k * gas.supply_temperature_k,
            temperature_k=gas.supply_temperature_k,
            v_p0=c.v_p0,
            v_n0=c.v_n0,
            half_stroke=c.half_stroke_m,
            perimeter=c.wall_perimeter_m,
            quality=DescriptionQuality.from_params(params),
            drift_pa_s=params.pressure_sensors.drift_uncertainty_pa_s,
            leak_kg_s=max(leak_limit_l_min, 0.0) * _KG_S_PER_L_MIN,
            baseline_kg_s=(baseline_kg_s or (0.0, 0.0)) if calibrated else None,
            baseline_slope_kg_s_m3=baseline_slope_kg_s_m3 if calibrated else 0.0,
            baseline_sigma_kg_s=max(baseline_sigma_kg_s or 0.0, 0.0),
        )

    @property
    def null_flow_kg_s(self) -> tuple[float, float]:
        """Each valve's stated flow uncertainty at its table's zero-flow command (1 σ)."""
        q = self.quality
        return q.null_flow_p_kg_s, q.null_flow_n_kg_s

    @property
    def flow_rel(self) -> tuple[float, float]:
        """Each valve's stated relative flow uncertainty (1 σ)."""
        return self.quality.flow_rel_p, self.quality.flow_rel_n

    @property
    def dead_volume_m3(self) -> tuple[float, float]:
        """Each dead volume's stated uncertainty (1 σ), m³."""
        return self.quality.dead_volume_p_m3, self.quality.dead_volume_n_m3

    @property
    def span_rel(self) -> float:
        """Each pressure sensor's stated span uncertainty (1 σ)."""
        return self.quality.span_rel

    def baseline_rates(self, v_p: float, v_n: float) -> tuple[float, float]:
        """The unexplained pressure rate (u_P, u_N) the calibration's baseline makes at
        these volumes, Pa/s: an apparent leak ``L_i = a_i + b·V_i`` out of chamber i is
        ``−k r T/V_i · L_i`` (eq. 1); (0, 0) without a baseline."""
        if self.baseline_kg_s is None:
            return 0.0, 0.0
        l_p, l_n = baseline_leaks(self.baseline_kg_s, self.baseline_slope_kg_s_m3, v_p, v_n)
        krt = self.krt
        return -krt / v_p * l_p, -krt / v_n * l_n

    @property
    def krt(self) -> float:
        """k·r·T, J/kg (eq. 1)."""
        return self.k * self.rt

    @property
    def polytropic_rel(self) -> float:
        """How far k r T may be off a chamber's true response to a slow change (its index
        lies between 1, isothermal, and γ, adiabatic): ``max(γ − k, k − 1)/k``."""
        return max(_GAMMA - self.k, self.k - 1.0) / self.k

    def volumes(self, y: float) -> tuple[float, float]:
        """(V_P, V_N) at y clamped to the stroke, m³ (eq. 2)."""
        h = self.half_stroke
        y = min(max(y, -h), h)
        return self.v_p0 + self.s * y, self.v_n0 - self.s * y

    def wall_per_volume(self, v: float) -> float:
        """A chamber's wall area per volume, ``(2S + perimeter·V/S)/V``, 1/m."""
        return 2.0 * self.s / v + self.perimeter / self.s

    def theta(self, v: float, p: float, h: float, omega: float) -> complex:
        """A chamber's response at ω relative to the adiabatic one, with wall heat exchange
        (the estimator's eq. (5)): ``(γjωτ + 1)/(γ(jωτ + 1))``, ``τ = pV/((γ−1)hA T)``."""
        if h <= 0.0:
            return 1.0 + 0j
        tau = p * v / ((_GAMMA - 1.0) * h * self.wall_per_volume(v) * v * self.temperature_k)
        jwt = 1j * omega * tau
        return (_GAMMA * jwt + 1.0) / (_GAMMA * (jwt + 1.0))


def flow_floor(delay_s: float, amplitude_pa: float, omega_rad_s: float, a0_pa: float) -> float:
    """The table's error on a period's mean flow, relative to the mean |q|.

    The table is read at the pressure of the command, ``delay_s`` before the flow it gives:
    while a chamber exhausts (flow ∝ p) that is ``q·ṗ·τ/p`` off, always the same way, so
    over a period of eq. 57 (``ṗ = Aω cos ωt``) the mean flow is off by
    ``τ A ω π/(8 A0)`` of the mean |q| (≈ 0.8 % on the project's excitation).
    """
    return delay_s * amplitude_pa * omega_rad_s * math.pi / (8.0 * a0_pa)


@dataclass(frozen=True)
class CheckContext:
    """What :class:`FlowConsistency` needs of the check's settings and estimator."""

    period_s: float
    """One period of eq. 57, s (trajectory time)."""
    a0_pa: float
    """Its mean pressure A0, Pa."""
    delay_samples: int
    """The flows reach the chambers this many samples after their command."""
    flow_floor_rel: float
    """:func:`flow_floor`."""
    wall_htc_w_m2k: float
    """The thermal model's wall heat-transfer coefficient ..."""
    htc_factor: float
    """... known to within this factor."""
    position_uncertainty_m: float
    """The position estimate's model-error floor (95 %), m."""
    evaluate_every: int = 10
    """The guard judges every this many samples."""


_Snapshot = tuple[float, tuple[float, ...], tuple[complex, ...]]
"""(τ, running real sums, running amplitudes at ω) at one sample."""


_HOLD_SETTLE_PERIODS = 2.0
"""Periods after a hold of the valves before :class:`FlowConsistency` judges again."""


class FlowConsistency:
    r"""The commanded flows against the measured pressures, in real time.

    Each chamber's unexplained pressure over the excitation (eq. 1 at v = 0)::

        R_i(t) = Σ [Δp_i − k r T/V_i(ŷ) · q_i·dt]

    with ``q_i`` the flow the table gives for the command ``delay`` samples back (as the
    estimator pairs them). Over one period of eq. 57 the periodic part of ``R_i`` (a valve
    gain, a volume or a polytropic error acting on the sine) averages out, so the
    difference of its means over the last two whole periods (in trajectory time), over
    their time apart, is the chamber's sustained unexplained rate ``u_i``: a leak, a
    valve's null flow, the gas relaxing to the wall, or a drifting sensor. Its force
    (eq. 4),

    .. math:: φ = S\,(u_P - u_N) = \overline{\dot F - B_1 q_A}
              \quad\text{(eqs. 15, 21, 22)},

    is the force rate the loop's active flow makes that the measured force does not show.
    A real flow (a leak) moves the true force as the loop sees it; a drifting sensor does
    not, and the true force then leaves F0 at about φ. The guard trips when ``|φ|``
    exceeds what the description's stated quality allows (:meth:`allowance`).

    A datasheet's null-flow uncertainty alone may allow more than a drift makes. Once
    calibrated, the valves' apparent null flows on the healthy plant are known (the leak
    baseline, :meth:`ConsistencyModel.baseline_rates`): each ``u_i`` is taken net of them,
    and only the baseline's σ is allowed for them.

    The drift and a plant that does not follow its model (a sticking valve, a leak beyond
    the limit) look alike in φ; they differ in how the chambers answer the sine. Each
    chamber's ``ρ_i = R_ω/p_ω`` (amplitudes at ω of the increments) is the same model error
    in both when the valves follow their tables; a drift leaves them alike, a valve that
    does not follow its table does not (:meth:`answers_alike`). So a trip is a ``sensor``
    fault, or ``model_invalid``.
    """

    def __init__(
        self, model: ConsistencyModel, ex: CheckContext, g: GuardSettings, noise_pa: float = 0.0
    ) -> None:
        self.m = model
        self.ex = ex
        self.g = g
        self.period = ex.period_s
        self.noise_pa = noise_pa
        """Each pressure sensor's noise σ (from the baseline), Pa."""
        self._omega = 2.0 * math.pi / ex.period_s
        self._njw = -1j * self._omega
        self._q: deque[tuple[float, float]] = deque(maxlen=max(3, ex.delay_samples))
        self._delay = max(1, ex.delay_samples)
        self._started = False
        self._tau0 = 0.0
        self._p = (0.0, 0.0)
        self._r_p = 0.0
        self._r_n = 0.0
        self._y = 0.0
        self._krt = model.krt
        # running sums from the excitation's start: (count, dτ, t dτ, R_P dτ, R_N dτ,
        # p_P dτ, p_N dτ, |q_P| dτ, |q_N| dτ) and the amplitudes at ω of the increments of
        # R_P, R_N, p_P, p_N (a steady rate has none); snapshots (τ, sums...) of the last
        # two periods: the newer period's in ``_recent``, the older's in ``_older``, and
        # the one before them in ``_far``
        self._acc: tuple[float, ...] = (0.0,) * 9
        self._zacc: tuple[complex, ...] = (0j,) * 4
        self._recent: deque[_Snapshot] = deque()
        self._older: deque[_Snapshot] = deque()
        self._far: _Snapshot = (0.0, self._acc, self._zacc)
        self._tau = 0.0
        self._since = 0
        self._counts = (0.0, 0.0)
        self._z: tuple[complex, ...] = (0j,) * 4
        self.phi = 0.0
        """The latest φ, N/s."""
        self.allowed = math.inf
        """The latest allowance of |φ|, N/s."""
        self.rates = (0.0, 0.0)
        """The latest (u_P, u_N), Pa/s."""
        self.terms: dict[str, float] = {}
        """The latest allowance's terms, N/s (:meth:`allowance`)."""
        self.peak_ratio = 0.0
        """The largest |φ|/allowance seen (the guard's margin on this check)."""
        self.evaluations = 0
        self._held_tau = -math.inf  # trajectory time of the last held sample

    def push_flows(self, q_p: float, q_n: float, held: bool = False) -> None:
        """The chamber flows (kg/s) the table gives for the command just sent; ``held``: the
        sample fell in a hold of the valves (the loop fell behind: zero flow assumed)."""
        self._q.append((q_p, q_n))
        if held:
            self._held_tau = self._tau

    def supersede_previous(self) -> None:
        """The command before the newest was never applied: the one before it stayed."""
        h = self._q
        if len(h) >= 3:
            h[-2] = h[-3]
        elif len(h) == 2:
            h[-2] = (0.0, 0.0)

    def update(
        self, t: float, tau: float, dt: float, dtau: float, p_p: float, p_n: float, y: float
    ) -> None:
        """One sample of the excitation: plant time t, trajectory time τ, estimate ŷ."""
        if not self._started:
            self._started = True
            self._tau0 = tau
            self._p = (p_p, p_n)
            self._far = (tau, self._acc, self._zacc)
            return
        h = self._q
        q_p, q_n = (h[-self._delay] if len(h) >= self._delay else h[0]) if h else (0.0, 0.0)
        m = self.m
        hs = m.half_stroke
        yc = y if -hs <= y <= hs else (hs if y > 0.0 else -hs)
        v_p = m.v_p0 + m.s * yc
        v_n = m.v_n0 - m.s * yc
        self._y = yc
        krt = self._krt
        pp0, pn0 = self._p
        self._p = (p_p, p_n)
        dp_p = p_p - pp0
        dp_n = p_n - pn0
        dr_p = dp_p - krt / v_p * q_p * dt  # eq. 1 at v = 0
        dr_n = dp_n - krt / v_n * q_n * dt
        r_p = self._r_p + dr_p
        r_n = self._r_n + dr_n
        self._r_p, self._r_n = r_p, r_n
        if dtau <= 0.0:
            return  # the governor holds the trajectory: no phase to average over
        e = cmath.exp(self._njw * (tau - self._tau0))
        c, z = self._acc, self._zacc
        acc = (
            c[0] + 1.0, c[1] + dtau, c[2] + t * dtau, c[3] + r_p * dtau, c[4] + r_n * dtau,
            c[5] + p_p * dtau, c[6] + p_n * dtau, c[7] + abs(q_p) * dtau,
            c[8] + abs(q_n) * dtau,
        )  # fmt: skip
        zacc = (z[0] + dr_p * e, z[1] + dr_n * e, z[2] + dp_p * e, z[3] + dp_n * e)
        self._acc, self._zacc = acc, zacc
        self._tau = tau
        recent, older = self._recent, self._older
        recent.append((tau, acc, zacc))
        cut = tau - self.period
        while recent[0][0] <= cut:
            older.append(recent.popleft())
        cut -= self.period
        while older and older[0][0] <= cut:
            self._far = older.popleft()
        self._since += 1

    def verdict(self) -> tuple[str, str | None] | None:
        """(why, reason code) when the guard trips, else None: every ``evaluate_every``
        samples once two whole periods are in. The code is None for a sensor fault,
        ``model_invalid`` otherwise."""
        if self._since < self.ex.evaluate_every or self._tau - self._tau0 < 2.0 * self.period:
            return None
        self._since = 0
        if self._held_tau >= self._far[0] - _HOLD_SETTLE_PERIODS * self.period:
            # a hold of the valves (a stall of the loop) in either period, or just before
            # them: what the valves did then, and the loops' catching up after it, are not
            # known well enough to judge a sustained rate from
            return None
        now = self._acc
        far = self._far[1]
        mid_s = self._older[-1] if self._older else self._far
        mid = mid_s[1]
        # sums over the newer period (now − mid) and the older one (mid − far)
        wn, wo = now[1] - mid[1], mid[1] - far[1]
        if wn <= 0.0 or wo <= 0.0:
            return None
        self._counts = (now[0] - mid[0], mid[0] - far[0])

        def means(i: int) -> tuple[float, float]:
            return (now[i] - mid[i]) / wn, (mid[i] - far[i]) / wo

        tn, to = means(2)
        span = tn - to  # the two periods' mean times apart, s
        if span <= 0.0:
            return None
        rates = []
        for i in (3, 4, 5, 6):  # R_P, R_N, then the measured p_P, p_N
            a, b = means(i)
            rates.append((a - b) / span)
        u_p, u_n, dp_p, dp_n = rates
        if self.m.baseline_kg_s is not None:
            # calibrated: the valves' null flows (and the model's own mass-balance error)
            # as the healthy plant showed them are explained (eq. 1 of the baseline's L_i)
            b_p, b_n = self.m.baseline_rates(*self.m.volumes(self._y))
            u_p, u_n = u_p - b_p, u_n - b_n
        w = wn + wo
        qa_p = (now[7] - far[7]) / w  # mean |q_i| over both periods
        qa_n = (now[8] - far[8]) / w
        zm = mid_s[2]
        self._z = tuple(a - b for a, b in zip(self._zacc, zm, strict=True))
        phi = self.m.s * (u_p - u_n)
        allowed = self.allowance(phi, u_p, u_n, dp_p, dp_n, qa_p, qa_n, span)
        self.phi, self.allowed, self.rates = phi, allowed, (u_p, u_n)
        self.evaluations += 1
        ratio = abs(phi) / allowed
        if ratio > self.peak_ratio:
            self.peak_ratio = ratio
        if ratio <= 1.0:
            return None
        what = (
            f"the force loop feeds an active flow worth {phi:+.0f} N/s that the measured force "
            f"does not show (eq. 1: unexplained P {u_p / 1e3:+.1f} kPa/s, N "
            f"{u_n / 1e3:+.1f} kPa/s), beyond the {allowed:.0f} N/s a leak up to the limit, "
            "the valves' null flows"
            + (" (net of the calibration's baseline)" if self.m.baseline_kg_s is not None else "")
            + " and the heat exchange explain"
        )
        alike, diff, lim = self.answers_alike()
        if not alike:
            return (
                f"model invalid: {what}, and the chambers answer the excitation differently "
                f"(|ρ_P − ρ_N| = {diff:.2f} > {lim:.2f}): a valve off its table, or a leak",
                "model_invalid",
            )
        up, down = ("P", "N") if phi > 0.0 else ("N", "P")
        # the gas the down chamber loses, if its reading is right (eq. 1): a leak that size
        v_p, v_n = self.m.volumes(self._y)
        u_down, v_down = (u_n, v_n) if phi > 0.0 else (u_p, v_p)
        lost = -u_down * v_down / self._krt
        if lost > self.m.leak_kg_s:
            return (
                f"sensor: {what}, while both chambers answer the excitation alike: the {up} "
                f"reading drifting up or the {down} one down, or {down} leaking: it loses gas "
                f"as a leak of {lost / _KG_S_PER_L_MIN:.1f} l/min would (the limit is "
                f"{self.m.leak_kg_s / _KG_S_PER_L_MIN:g} l/min); the pressures alone cannot "
                "tell them apart, and a drifting reading would take the true force away "
                "from F0",
                "leak_or_sensor",
            )
        return (
            f"sensor: {what}, while both chambers answer the excitation alike: the {up} "
            f"reading drifting up or the {down} one down (or {down} leaking beyond the "
            "limit); the true force may be leaving F0",
            None,
        )

    def allowance(self, phi: float, u_p: float, u_n: float, dp_p: float, dp_n: float,
                  qa_p: float, qa_n: float, span: float) -> float:
        """What |φ| may be on a sound plant, N/s, from the description's stated quality.

        * a leak up to the limit out of the chamber that makes φ's sign (out of N for
          φ > 0, out of P for φ < 0: a leak only takes mass): ``S k r T q_L / V_i`` (eq. 1);
        * each valve's null flow (``null_flow_uncertainty_kg_s``), ``n`` σ;
        * both scaled by the stated flow and dead-volume uncertainties;
        * calibrated, the baseline's σ (``n`` σ, unscaled: the baseline was measured through
          the same tables and V̂_i) instead of the null flows, whose expected rates are
          already out of ``u_i`` (:meth:`ConsistencyModel.baseline_rates`);
        * the table's error on a period's mean flow (:func:`flow_floor` of the mean |q_i|),
          and the polytropic index's (:attr:`ConsistencyModel.polytropic_rel`) and the
          sensors' span on a measured pressure trend |Δp_i/Δt|;
        * the gas relaxing to the wall, in both chambers at once as ``(γ−1) h A_i ΔT/V_i``:
          its force part is at most ``|a_P − a_N|/(a_P + a_N)`` of the common part
          ``S |u_P + u_N|`` (``a_i`` the wall area per volume);
        * the sensors' stated drift, and their noise on the two periods' means.
        """
        m, n = self.m, self.g.consistency_sigma
        v_p, v_n = m.volumes(self._y)
        k_p, k_n = m.krt / v_p, m.krt / v_n
        rel_p = 1.0 + n * math.hypot(m.flow_rel[0], m.dead_volume_m3[0] / v_p)
        rel_n = 1.0 + n * math.hypot(m.flow_rel[1], m.dead_volume_m3[1] / v_n)
        leak = m.leak_kg_s * (k_n * rel_n if phi > 0.0 else k_p * rel_p)
        if m.baseline_kg_s is None:
            q0_p, q0_n = m.null_flow_kg_s
            null = n * math.hypot(k_p * rel_p * q0_p, k_n * rel_n * q0_n)
        else:  # measured through the same tables and V̂_i: their errors do not scale it
            null = n * m.baseline_sigma_kg_s * math.hypot(k_p, k_n)
        floor = self.ex.flow_floor_rel * (k_p * qa_p + k_n * qa_n)
        poly = (m.polytropic_rel + n * m.span_rel) * (abs(dp_p) + abs(dp_n))
        a_p, a_n = m.wall_per_volume(v_p), m.wall_per_volume(v_n)
        thermal = abs(a_p - a_n) / (a_p + a_n) * abs(u_p + u_n)
        drift = n * math.sqrt(2.0) * m.drift_pa_s
        c_new, c_old = self._counts
        noise = n * math.sqrt(2.0 / max(c_new, 1.0) + 2.0 / max(c_old, 1.0)) * (
            self.noise_pa / span
        )
        s = m.s
        self.terms = {
            "leak": s * leak, "null_flow": s * null, "flow_floor": s * floor,
            "polytropic": s * poly, "thermal": s * thermal, "drift": s * drift,
            "noise": s * noise,
        }  # fmt: skip
        return s * (leak + null + floor + poly + thermal + drift + noise) + 1e-9

    def answers_alike(self) -> tuple[bool, float, float]:
        """Whether both chambers answer the sine alike: ``(alike, |ρ_P − ρ_N|, limit)``.

        ``ρ_i = R_ω/p_ω = 1 − k V_i/(γ θ_i V̂_i (1 + ε_i))`` for a valve ``ε_i`` off its table
        and the wall exchange θ_i (the estimator's eq. (5)), so on a sound plant ``ρ_P − ρ_N``
        stays within the valves' stated flow uncertainty, the dead volumes' and the
        position estimate's on ``V_i/V̂_i``, and the difference of θ_P and θ_N for any heat
        exchange within the thermal model's factor.
        """
        zn, m, ex = self._z, self.m, self.ex
        if zn[2] == 0 or zn[3] == 0:
            return True, 0.0, 0.0
        diff = abs(zn[0] / zn[2] - zn[1] / zn[3])
        n = self.g.consistency_sigma
        v_p, v_n = m.volumes(self._y)
        u_y = 0.5 * n * ex.position_uncertainty_m  # a 95 % floor: ≈ 2 σ
        volume = math.hypot(
            math.hypot(m.dead_volume_m3[0], m.s * u_y) / v_p,
            math.hypot(m.dead_volume_m3[1], m.s * u_y) / v_n,
        )
        valves = math.hypot(m.flow_rel[0], m.flow_rel[1])
        h, f = ex.wall_htc_w_m2k, max(ex.htc_factor, 1.0)
        thermal = max(
            abs(1.0 / m.theta(v_p, ex.a0_pa, hh, self._omega)
                - 1.0 / m.theta(v_n, ex.a0_pa, hh, self._omega))
            for hh in (h / f, h, h * f)
        )  # fmt: skip
        lim = n * (volume + valves) + thermal
        return diff <= lim, diff, lim


def flow_consistency(params: ActuatorParams, config: CheckConfig) -> FlowConsistency | None:
    """The check's flow-consistency guard (None when ``guards.consistency`` or
    ``guards.enforce`` is off)."""
    g = config.guards
    if not (g.consistency and g.enforce):
        return None
    ex, py = config.excitation, config.pycnometer
    delay = py.flow_delay_samples
    fs = params.sample_rate_hz
    return FlowConsistency(
        ConsistencyModel.from_params(
            params,
            config.leak_limit_l_min,
            baseline_kg_s=py.leak_baseline_kg_s,
            baseline_slope_kg_s_m3=py.leak_baseline_slope_kg_s_m3,
            baseline_sigma_kg_s=py.leak_baseline_sigma_kg_s,
        ),
        CheckContext(
            period_s=ex.period_s,
            a0_pa=ex.a0_pa,
            delay_samples=delay,
            flow_floor_rel=flow_floor(delay / fs, ex.amplitude_pa, ex.omega_rad_s, ex.a0_pa),
            wall_htc_w_m2k=py.wall_htc_w_m2k or 0.0,
            htc_factor=py.thermal_htc_factor,
            position_uncertainty_m=config.systematic_uncertainty_m,
            evaluate_every=max(1, round(0.01 * fs)),
        ),
        g,
    )
