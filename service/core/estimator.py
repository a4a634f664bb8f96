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
"""

from __future__ import annotations

import cmath
import math
from collections import deque
from dataclasses import dataclass

from .observer import ZeroSpeedModel

__all__ = ["PycnometerSettings", "PycnometerEstimator", "student_t975"]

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
    highpass_hz: float = 0.0
    """Identical first-order high-pass on M_i and Δp_i (0 = off). It keeps the regression to
    the excitation band, where the chambers are near-adiabatic and the wall heat exchange,
    which differs between a small and a large chamber, matters least."""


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
    ``tests/test_core_reference.py``), and solves, with a complex ``c`` (a common thermal
    and valve lag) and the chamber thermal factors θ,

    .. math:: c\,θ_P \hat M_P = V_P \hat P_P, \qquad
              c\,θ_N \hat M_N = (V_Σ - V_P)\,\hat P_N  \qquad (4)

    by real least squares in ``(Re c, Im c, V_P)``, every ``lockin_every`` samples and at
    every period end (the batch of that period, for :meth:`interval`), with

    .. math:: θ(V, p) = \frac{γ jωτ + 1}{γ (jωτ + 1)}, \qquad
              τ = \frac{p V}{(γ - 1)\, h\, A_{wall}(V)\, T_{gas}}  \qquad (5)

    at the current volume estimate. ``y = (V_P − V_P0)/S``, clipped to the stroke.
    """

    def __init__(
        self,
        model: ZeroSpeedModel,
        settings: PycnometerSettings,
        y0: float = 0.0,
        temperature_k: float = 293.15,
    ):
        self.model = model
        self.settings = settings
        st = settings
        self._temp = temperature_k
        bore = st.bore_m or math.sqrt(4.0 * model.s / (math.pi * (1.0 - 0.28**2)))
        self._perimeter = math.pi * bore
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
        self._periods: list[float] = []
        self._pa = [0.0, 0.0, 0.0]
        self._pb = [0.0, 0.0]
        # lock-in window: rows (t_k, M_P e_k, M_N e_k, Δp_P e_k, Δp_N e_k), e_k = e^{-jωt_k} dt_k
        self._hist: deque[tuple[float, complex, complex, complex, complex]] = deque()
        self._z_mp = self._z_mn = self._z_pp = self._z_pn = 0j  # their sums, eq. (3)
        self._n_upd = 0
        self._t = 0.0
        self._lock_y: float | None = None
        self._dp_last = (0.0, 0.0)  # (Δp_P, Δp_N) of the last sample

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

    def supersede_previous(self) -> None:
        """The command before the newest was never applied: the one before it stayed."""
        self._q_hist.supersede_previous()

    def push_flows(self, q_p: float, q_n: float) -> None:
        """Record the chamber mass flows commanded from now on (kg/s)."""
        self._q_hist.push(q_p, q_n)

    def start(self, p_p: float, p_n: float) -> None:
        """Begin integrating: the pressures at the start of the excitation."""
        self._started = True
        self._p0 = (p_p, p_n)
        self._dp_last = (0.0, 0.0)
        self._m_p = 0.0
        self._m_n = 0.0

    def update(self, dt: float, p_p: float, p_n: float) -> float:
        """Take one sample of the chamber pressures (Pa); return ŷ (m), eqs. (1)-(4)."""
        if not self._started:
            return self._y
        q_p, q_n = self._q_hist.delayed()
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
            if t >= period:  # eq. (4) every lockin_every samples, once a period is seen
                n_upd = self._n_upd + 1
                self._n_upd = n_upd
                if lock_y is None or not n_upd % self._lockin_every:
                    y = self._demodulate(z_mp, z_mn, z_pp, z_pn)
                    if y is not None:
                        self._lock_y = lock_y = y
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
                self._c_hat = (a22 * b1 - a12 * b2) / det * c_nom
                self._y = self._clip(
                    ((a11 * b2 - a12 * b1) / det * self._vsum - self._vp0) / self._s
                )
        return self._y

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

    def _demodulate(self, mp_: complex, mn_: complex, pp_: complex, pn_: complex) -> float | None:
        """ŷ from the complex amplitudes (eq. 3) of M_P, M_N, Δp_P, Δp_N: the 3-unknown least
        squares of eq. (4), ``x = (Re c/c_nom, Im c/c_nom, V_P/V_Σ)``."""
        vs = self._vsum
        if self._thermal_on:
            # chamber-specific thermal factor (eq. 5) at the current volume estimate (one
            # fixed-point step per call; ŷ moves little between calls)
            vp = self._vp0 + self._s * self._y
            vn = vs - vp
            p0p, p0n = self._p0
            dpp, dpn = self._dp_last
            mp_ = mp_ * self._thermal(vp, p0p + dpp)
            mn_ = mn_ * self._thermal(vn, p0n + dpn)
        cn = self._c_nom
        # rows (a1, a2, a3 | b) scaled by 1/(V_Σ·|P| scale):
        #   (cn Re M_P, −cn Im M_P, −V_Σ Re P_P | 0), (cn Im M_P, cn Re M_P, −V_Σ Im P_P | 0),
        #   (cn Re M_N, −cn Im M_N,  V_Σ Re P_N | V_Σ Re P_N), (… Im … | V_Σ Im P_N)
        sc = 1.0 / max(abs(pp_) + abs(pn_), 1e-30) / vs
        p1, p2, p3 = cn * mp_.real * sc, -cn * mp_.imag * sc, -vs * pp_.real * sc
        q1, q2, q3 = cn * mp_.imag * sc, cn * mp_.real * sc, -vs * pp_.imag * sc
        r1, r2, r3 = cn * mn_.real * sc, -cn * mn_.imag * sc, vs * pn_.real * sc
        s1, s2, s3 = cn * mn_.imag * sc, cn * mn_.real * sc, vs * pn_.imag * sc
        x3 = _lstsq3_last(p1, p2, p3, q1, q2, q3, r1, r2, r3, s1, s2, s3)
        if x3 is None:
            return None
        return self._clip((x3 * vs - self._vp0) / self._s)

    def _thermal(self, v: float, p: float) -> complex:
        """θ of eq. (5) for a chamber of volume v at pressure p."""
        s = self._s
        area = self._two_s + self._perimeter * v / s
        tau = p * v / (self._g1h * area * self._temp)
        jwt = self._jw * tau
        gamma = self.settings.gamma
        return (gamma * jwt + 1.0) / (jwt + 1.0) / gamma

    def end_period(self) -> None:
        """Close a batch (one excitation period): store its own estimate."""
        if self._lockin_on and self._hist:
            y = self._demodulate(self._z_mp, self._z_mn, self._z_pp, self._z_pn)
            if y is not None:
                self._periods.append(y)
            return
        x = _solve2(self._pa, self._pb)
        if x is not None:
            self._periods.append(self._clip((x[1] * self._vsum - self._vp0) / self.model.s))
        self._pa = [0.0, 0.0, 0.0]
        self._pb = [0.0, 0.0]

    def discard_periods(self) -> None:
        self._periods.clear()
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

    def _clip(self, y: float) -> float:
        """y projected onto the stroke [−l/2, l/2] (as ``min(max(y, −l/2), l/2)``)."""
        hs = self._half_stroke
        lo = -hs
        y = lo if lo > y else y
        return hs if hs < y else y


def _lstsq3_last(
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
) -> float | None:
    """x3 of the least squares ``A x = b`` with the four rows ``(p | 0), (q | 0), (r | r3),
    (s | s3)`` (the shape of eq. 4), by Cramer's rule on the normal equations; None if they
    are singular."""
    n11 = p1 * p1 + q1 * q1 + r1 * r1 + s1 * s1
    n12 = p1 * p2 + q1 * q2 + r1 * r2 + s1 * s2
    n13 = p1 * p3 + q1 * q3 + r1 * r3 + s1 * s3
    n22 = p2 * p2 + q2 * q2 + r2 * r2 + s2 * s2
    n23 = p2 * p3 + q2 * q3 + r2 * r3 + s2 * s3
    n33 = p3 * p3 + q3 * q3 + r3 * r3 + s3 * s3
    v1 = r1 * r3 + s1 * s3
    v2 = r2 * r3 + s2 * s3
    v3 = r3 * r3 + s3 * s3
    det = (
        n11 * (n22 * n33 - n23 * n23)
        - n12 * (n12 * n33 - n23 * n13)
        + n13 * (n12 * n23 - n22 * n13)
    )
    scale = n11 * n22 * n33
    if scale <= 0.0 or abs(det) <= 1e-12 * scale:
        return None
    num = n11 * (n22 * v3 - v2 * n23) - n12 * (n12 * v3 - v2 * n13) + v1 * (n12 * n23 - n22 * n13)
    return num / det


def _solve2(a: list[float], b: list[float]) -> tuple[float, float] | None:
    det = a[0] * a[2] - a[1] * a[1]
    scale = a[0] * a[2]
    if scale <= 0.0 or det <= 1e-9 * scale:
        return None
    return (a[2] * b[0] - a[1] * b[1]) / det, (a[0] * b[1] - a[1] * b[0]) / det
