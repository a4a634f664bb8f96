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

import math
from collections import deque
from dataclasses import dataclass

from .observer import ObserverStep, ZeroSpeedModel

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
    """Recursive least squares on the two-chamber pycnometer equations (see module doc)."""

    def __init__(
        self,
        model: ZeroSpeedModel,
        settings: PycnometerSettings,
        y0: float = 0.0,
        temperature_k: float = 293.15,
    ):
        self.model = model
        self.settings = settings
        self._temp = temperature_k
        bore = settings.bore_m or math.sqrt(4.0 * model.s / (math.pi * (1.0 - 0.28**2)))
        self._perimeter = math.pi * bore
        s = model.s
        # V_P0, V_N0 from the symmetric form: V_P(y) = V0 + S(y - y_c)
        self._vp0 = model.v0 - s * model.y_c
        self._vsum = 2.0 * model.v0
        self._c_nom = 2.0 * model.b2 * model.v0  # k r T of the description
        self._q_hist = FlowHistory(settings.flow_delay_samples)
        self._y0 = y0
        self.reset(y0)

    def reset(self, y0: float = 0.0) -> None:
        self._y0 = y0
        self._y = y0
        self._started = False
        self._p0 = (0.0, 0.0)
        self._m = [0.0, 0.0]
        self._hp_prev = [0.0, 0.0, 0.0, 0.0]
        self._hp_out = [0.0, 0.0, 0.0, 0.0]
        self._a = [0.0, 0.0, 0.0]  # normal matrix (a11, a12, a22)
        self._b = [0.0, 0.0]
        self._c_hat = self._c_nom
        self._q_hist.clear()
        self._periods: list[float] = []
        self._pa = [0.0, 0.0, 0.0]
        self._pb = [0.0, 0.0]
        self._hist: deque[tuple[float, float, float, float, float, float]] = deque()
        self._n_upd = 0
        self._t = 0.0
        self._lock_y: float | None = None
        self._p_last = (0.0, 0.0)
        self.last: ObserverStep | None = None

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
        self._p_last = (p_p, p_n)
        self._m = [0.0, 0.0]

    def update(self, dt: float, p_p: float, p_n: float) -> float:
        """Take one sample of the chamber pressures (Pa); return ŷ (m)."""
        if not self._started:
            return self._y
        st = self.settings
        q_p, q_n = self._q_hist.delayed()
        self._m[0] += q_p * dt
        self._m[1] += q_n * dt
        dpp = p_p - self._p0[0]
        dpn = p_n - self._p0[1]
        mp = self._m[0] * st.calibration_ratio
        mn = self._m[1]
        if st.highpass_hz > 0.0:
            alpha = 1.0 / (1.0 + 2.0 * math.pi * st.highpass_hz * dt)
            raw = (mp, mn, dpp, dpn)
            prev, out = self._hp_prev, self._hp_out
            for i in range(4):
                out[i] = alpha * (out[i] + raw[i] - prev[i])
                prev[i] = raw[i]
            mp, mn, dpp, dpn = out
        # Scaled unknowns x = (c/c_nom, V_P/V_Σ); rows divided by V_Σ·1e5.
        k = 1.0 / (self._vsum * 1.0e5)
        r1 = (self._c_nom * mp * k, -self._vsum * dpp * k)
        r2 = (self._c_nom * mn * k, self._vsum * dpn * k)
        y2 = self._vsum * dpn * k
        self._t += dt
        if st.lockin_omega_rad_s > 0.0:
            y_lock = self._lockin(dt, mp, mn, dpp, dpn)
            if y_lock is not None:
                self._y = y_lock
        f = math.exp(-dt / st.forgetting_time_s)
        a, b = self._a, self._b
        a[0] = f * a[0] + r1[0] * r1[0] + r2[0] * r2[0]
        a[1] = f * a[1] + r1[0] * r1[1] + r2[0] * r2[1]
        a[2] = f * a[2] + r1[1] * r1[1] + r2[1] * r2[1]
        b[0] = f * b[0] + r2[0] * y2
        b[1] = f * b[1] + r2[1] * y2
        if st.lockin_omega_rad_s <= 0.0:  # per-period batches of the time-domain fit
            self._accumulate_batch(r1, r2, y2)
        if self._lock_y is None and abs(self._m[0]) + abs(self._m[1]) > st.min_mass_kg:
            x = _solve2(a, b)
            if x is not None:
                self._c_hat = x[0] * self._c_nom
                self._y = self._clip((x[1] * self._vsum - self._vp0) / self.model.s)
        return self._y

    def _accumulate_batch(
        self, r1: tuple[float, float], r2: tuple[float, float], y2: float
    ) -> None:
        pa, pb = self._pa, self._pb
        pa[0] += r1[0] * r1[0] + r2[0] * r2[0]
        pa[1] += r1[0] * r1[1] + r2[0] * r2[1]
        pa[2] += r1[1] * r1[1] + r2[1] * r2[1]
        pb[0] += r2[0] * y2
        pb[1] += r2[1] * y2

    def _lockin(self, dt: float, mp: float, mn: float, dpp: float, dpn: float) -> float | None:
        """Sliding one-period lock-in estimate (None until a period has been seen)."""
        st = self.settings
        w = st.lockin_omega_rad_s
        period = 2.0 * math.pi / w
        t = self._t
        self._hist.append((t, dt, mp, mn, dpp, dpn))
        self._p_last = (self._p0[0] + dpp, self._p0[1] + dpn)
        while self._hist and self._hist[0][0] <= t - period:
            self._hist.popleft()
        if t < period:
            return None
        self._n_upd += 1
        if self._lock_y is not None and self._n_upd % st.lockin_every:
            return self._lock_y
        y = self._demodulate(self._hist, w)
        if y is not None:
            self._lock_y = y
        return self._lock_y

    def _demodulate(
        self, rows: deque[tuple[float, float, float, float, float, float]], w: float
    ) -> float | None:
        """Complex amplitudes at ω of M_P, M_N, Δp_P, Δp_N and the 3-unknown least squares
        ``c·M̂_P = V_P·P̂_P``, ``c·M̂_N = (V_Σ − V_P)·P̂_N`` with complex c (thermal lag)."""
        z = [0j, 0j, 0j, 0j]
        for t, dt, a, b, c, d in rows:
            e = complex(math.cos(w * t), -math.sin(w * t)) * dt
            z[0] += a * e
            z[1] += b * e
            z[2] += c * e
            z[3] += d * e
        mp_, mn_, pp_, pn_ = z
        st = self.settings
        if st.wall_htc_w_m2k is not None and st.wall_htc_w_m2k > 0.0:
            # chamber-specific thermal factor at the current volume estimate (one fixed-point
            # step per call; ŷ moves little between calls)
            vp = self._vp0 + self.model.s * self._y
            vn = self._vsum - vp
            p_p, p_n = self._p_last
            mp_ = mp_ * self._thermal(vp, p_p, w)
            mn_ = mn_ * self._thermal(vn, p_n, w)
        cn = self._c_nom
        # unknowns x = (c_r/cn, c_i/cn, V_P/V_Σ); rows scaled by 1/(V_Σ·|P| scale)
        vs = self._vsum
        sc = 1.0 / max(abs(pp_) + abs(pn_), 1e-30) / vs
        rows_a = [
            (cn * mp_.real * sc, -cn * mp_.imag * sc, -vs * pp_.real * sc, 0.0),
            (cn * mp_.imag * sc, cn * mp_.real * sc, -vs * pp_.imag * sc, 0.0),
            (cn * mn_.real * sc, -cn * mn_.imag * sc, vs * pn_.real * sc, vs * pn_.real * sc),
            (cn * mn_.imag * sc, cn * mn_.real * sc, vs * pn_.imag * sc, vs * pn_.imag * sc),
        ]
        x = _lstsq3(rows_a)
        if x is None:
            return None
        return self._clip((x[2] * vs - self._vp0) / self.model.s)

    def _thermal(self, v: float, p: float, w: float) -> complex:
        """(γ jωτ + 1)/(jωτ + 1)/γ for a chamber of volume v at pressure p."""
        st = self.settings
        s = self.model.s
        area = 2.0 * s + self._perimeter * v / s
        h = st.wall_htc_w_m2k or 0.0
        tau = p * v / ((st.gamma - 1.0) * h * area * self._temp)
        jwt = 1j * w * tau
        return (st.gamma * jwt + 1.0) / (jwt + 1.0) / st.gamma

    def end_period(self) -> None:
        """Close a batch (one excitation period): store its own estimate."""
        if self.settings.lockin_omega_rad_s > 0.0 and self._hist:
            y = self._demodulate(self._hist, self.settings.lockin_omega_rad_s)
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
        m = self.model
        return min(max(y, -m.half_stroke), m.half_stroke)


def _lstsq3(rows: list[tuple[float, float, float, float]]) -> tuple[float, float, float] | None:
    """Least squares of ``A x = b`` for 3 unknowns; rows are (a1, a2, a3, b)."""
    n = [[0.0] * 3 for _ in range(3)]
    v = [0.0, 0.0, 0.0]
    for a1, a2, a3, bb in rows:
        r = (a1, a2, a3)
        for i in range(3):
            v[i] += r[i] * bb
            for j in range(3):
                n[i][j] += r[i] * r[j]
    det = (
        n[0][0] * (n[1][1] * n[2][2] - n[1][2] * n[2][1])
        - n[0][1] * (n[1][0] * n[2][2] - n[1][2] * n[2][0])
        + n[0][2] * (n[1][0] * n[2][1] - n[1][1] * n[2][0])
    )
    scale = n[0][0] * n[1][1] * n[2][2]
    if scale <= 0.0 or abs(det) <= 1e-12 * scale:
        return None

    def col(k: int) -> float:
        m = [row[:] for row in n]
        for i in range(3):
            m[i][k] = v[i]
        return (
            m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
            - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
        )

    return col(0) / det, col(1) / det, col(2) / det


def _solve2(a: list[float], b: list[float]) -> tuple[float, float] | None:
    det = a[0] * a[2] - a[1] * a[1]
    scale = a[0] * a[2]
    if scale <= 0.0 or det <= 1e-9 * scale:
        return None
    return (a[2] * b[0] - a[1] * b[1]) / det, (a[0] * b[1] - a[1] * b[0]) / det
