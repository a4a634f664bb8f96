"""The per-sample paths of the estimators against their first implementations.

The pycnometer, the EKF and the paper's observer were rewritten for speed (plain floats,
precomputed constants, running lock-in sums). The first implementations are kept here as
slow references and both are driven with the same seeded inputs: synthetic chamber
pressures from the polytropic model of eq. 1 at v = 0 with sensor noise, a ramp and the
6 Hz injection, jittered and lost samples, superseded commands and period batches.

* the observer is exactly the reference (the same operations in the same order);
* the pycnometer differs only by the order of the additions of the sliding lock-in sums
  (a running sum instead of re-adding the whole window for every estimate): ≤ 1e-12
  relative here, ≤ 4e-14 on recorded closed-loop checks;
* the EKF differs by NumPy's own summation order in ``F P Fᵀ`` and ``inv(S)``: ≤ 1e-14 m
  (≤ 3e-11 relative while ŷ crosses zero early in the transient, ≤ 1e-14 at the end).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import replace

import numpy as np
import pytest

from plant_adapter.sim.characterise import describe
from plant_adapter.sim.config import reference_bench
from service.core.ekf import EKFEstimator, EKFSettings
from service.core.estimator import (
    FlowHistory,
    PycnometerEstimator,
    PycnometerSettings,
    _solve2,
    student_t975,
)
from service.core.observer import (
    ExcitationSettings,
    Normalisation,
    ObserverGains,
    PaperObserver,
    ZeroSpeedModel,
)
from service.core.params import actuator_from_description

KRT = 1.2 * 287.0 * 293.15
OMEGA = 2.0 * math.pi * 6.0
REL = 1e-12


@pytest.fixture(scope="module")
def model() -> ZeroSpeedModel:
    return ZeroSpeedModel.from_params(actuator_from_description(describe(reference_bench())))


# --------------------------------------------------------------------------- references
class _RefPycnometer:
    """The first implementation of PycnometerEstimator (lock-in re-summed from scratch)."""

    def __init__(self, model: ZeroSpeedModel, st: PycnometerSettings, temp: float) -> None:
        self.model, self.st, self.temp = model, st, temp
        bore = st.bore_m or math.sqrt(4.0 * model.s / (math.pi * (1.0 - 0.28**2)))
        self.perimeter = math.pi * bore
        self.vp0 = model.v0 - model.s * model.y_c
        self.vsum = 2.0 * model.v0
        self.c_nom = 2.0 * model.b2 * model.v0
        self.q_hist = FlowHistory(st.flow_delay_samples)
        self.y = 0.0
        self.p0 = (0.0, 0.0)
        self.m = [0.0, 0.0]
        self.hp_prev = [0.0] * 4
        self.hp_out = [0.0] * 4
        self.a = [0.0, 0.0, 0.0]
        self.b = [0.0, 0.0]
        self.c_hat = self.c_nom
        self.periods: list[float] = []
        self.pa = [0.0, 0.0, 0.0]
        self.pb = [0.0, 0.0]
        self.hist: deque[tuple[float, float, float, float, float, float]] = deque()
        self.n_upd = 0
        self.t = 0.0
        self.lock_y: float | None = None
        self.p_last = (0.0, 0.0)

    def start(self, p_p: float, p_n: float) -> None:
        self.p0 = self.p_last = (p_p, p_n)
        self.m = [0.0, 0.0]

    def update(self, dt: float, p_p: float, p_n: float) -> float:
        st = self.st
        q_p, q_n = self.q_hist.delayed()
        self.m[0] += q_p * dt
        self.m[1] += q_n * dt
        dpp, dpn = p_p - self.p0[0], p_n - self.p0[1]
        mp, mn = self.m[0] * st.calibration_ratio, self.m[1]
        if st.highpass_hz > 0.0:
            alpha = 1.0 / (1.0 + 2.0 * math.pi * st.highpass_hz * dt)
            raw = (mp, mn, dpp, dpn)
            for i in range(4):
                self.hp_out[i] = alpha * (self.hp_out[i] + raw[i] - self.hp_prev[i])
                self.hp_prev[i] = raw[i]
            mp, mn, dpp, dpn = self.hp_out
        k = 1.0 / (self.vsum * 1.0e5)
        r1 = (self.c_nom * mp * k, -self.vsum * dpp * k)
        r2 = (self.c_nom * mn * k, self.vsum * dpn * k)
        y2 = self.vsum * dpn * k
        self.t += dt
        if st.lockin_omega_rad_s > 0.0:
            y_lock = self._lockin(dt, mp, mn, dpp, dpn)
            if y_lock is not None:
                self.y = y_lock
        f = math.exp(-dt / st.forgetting_time_s)
        a, b = self.a, self.b
        a[0] = f * a[0] + r1[0] * r1[0] + r2[0] * r2[0]
        a[1] = f * a[1] + r1[0] * r1[1] + r2[0] * r2[1]
        a[2] = f * a[2] + r1[1] * r1[1] + r2[1] * r2[1]
        b[0] = f * b[0] + r2[0] * y2
        b[1] = f * b[1] + r2[1] * y2
        if st.lockin_omega_rad_s <= 0.0:
            pa, pb = self.pa, self.pb
            pa[0] += r1[0] * r1[0] + r2[0] * r2[0]
            pa[1] += r1[0] * r1[1] + r2[0] * r2[1]
            pa[2] += r1[1] * r1[1] + r2[1] * r2[1]
            pb[0] += r2[0] * y2
            pb[1] += r2[1] * y2
        if self.lock_y is None and abs(self.m[0]) + abs(self.m[1]) > st.min_mass_kg:
            x = _solve2(a, b)
            if x is not None:
                self.c_hat = x[0] * self.c_nom
                self.y = self.clip((x[1] * self.vsum - self.vp0) / self.model.s)
        return self.y

    def _lockin(self, dt: float, mp: float, mn: float, dpp: float, dpn: float) -> float | None:
        w = self.st.lockin_omega_rad_s
        period = 2.0 * math.pi / w
        t = self.t
        self.hist.append((t, dt, mp, mn, dpp, dpn))
        self.p_last = (self.p0[0] + dpp, self.p0[1] + dpn)
        while self.hist and self.hist[0][0] <= t - period:
            self.hist.popleft()
        if t < period:
            return None
        self.n_upd += 1
        if self.lock_y is not None and self.n_upd % self.st.lockin_every:
            return self.lock_y
        y = self.demodulate(w)
        if y is not None:
            self.lock_y = y
        return self.lock_y

    def demodulate(self, w: float) -> float | None:
        z = [0j, 0j, 0j, 0j]
        for t, dt, a, b, c, d in self.hist:
            e = complex(math.cos(w * t), -math.sin(w * t)) * dt
            z[0] += a * e
            z[1] += b * e
            z[2] += c * e
            z[3] += d * e
        mp_, mn_, pp_, pn_ = z
        st = self.st
        if st.wall_htc_w_m2k is not None and st.wall_htc_w_m2k > 0.0:
            vp = self.vp0 + self.model.s * self.y
            mp_ = mp_ * self.thermal(vp, self.p_last[0], w)
            mn_ = mn_ * self.thermal(self.vsum - vp, self.p_last[1], w)
        cn, vs = self.c_nom, self.vsum
        sc = 1.0 / max(abs(pp_) + abs(pn_), 1e-30) / vs
        rows = [
            (cn * mp_.real * sc, -cn * mp_.imag * sc, -vs * pp_.real * sc, 0.0),
            (cn * mp_.imag * sc, cn * mp_.real * sc, -vs * pp_.imag * sc, 0.0),
            (cn * mn_.real * sc, -cn * mn_.imag * sc, vs * pn_.real * sc, vs * pn_.real * sc),
            (cn * mn_.imag * sc, cn * mn_.real * sc, vs * pn_.imag * sc, vs * pn_.imag * sc),
        ]
        x = _ref_lstsq3(rows)
        if x is None:
            return None
        return self.clip((x[2] * vs - self.vp0) / self.model.s)

    def thermal(self, v: float, p: float, w: float) -> complex:
        st, s = self.st, self.model.s
        area = 2.0 * s + self.perimeter * v / s
        tau = p * v / ((st.gamma - 1.0) * (st.wall_htc_w_m2k or 0.0) * area * self.temp)
        jwt = 1j * w * tau
        return (st.gamma * jwt + 1.0) / (jwt + 1.0) / st.gamma

    def end_period(self) -> None:
        if self.st.lockin_omega_rad_s > 0.0 and self.hist:
            y = self.demodulate(self.st.lockin_omega_rad_s)
            if y is not None:
                self.periods.append(y)
            return
        x = _solve2(self.pa, self.pb)
        if x is not None:
            self.periods.append(self.clip((x[1] * self.vsum - self.vp0) / self.model.s))
        self.pa, self.pb = [0.0, 0.0, 0.0], [0.0, 0.0]

    def discard_periods(self) -> None:
        self.periods.clear()
        self.pa, self.pb = [0.0, 0.0, 0.0], [0.0, 0.0]

    def interval(self) -> tuple[float, float] | None:
        ys, n = self.periods, len(self.periods)
        if n < 2:
            return None
        mean = sum(ys) / n
        half = student_t975(n - 1) * math.sqrt(sum((v - mean) ** 2 for v in ys) / (n - 1) / n)
        floor = math.hypot(self.st.floor_m, self.st.scale_floor * (mean - self.model.y_c))
        return mean, math.hypot(half, floor)

    def clip(self, y: float) -> float:
        return min(max(y, -self.model.half_stroke), self.model.half_stroke)


def _ref_lstsq3(rows: list[tuple[float, float, float, float]]) -> list[float] | None:
    """The first implementation's 3-unknown least squares (Cramer on the normal equations)."""
    n = [[0.0] * 3 for _ in range(3)]
    v = [0.0, 0.0, 0.0]
    for a1, a2, a3, bb in rows:
        r = (a1, a2, a3)
        for i in range(3):
            v[i] += r[i] * bb
            for j in range(3):
                n[i][j] += r[i] * r[j]

    def det3(m: list[list[float]]) -> float:
        return (
            m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
            - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
        )

    det = det3(n)
    scale = n[0][0] * n[1][1] * n[2][2]
    if scale <= 0.0 or abs(det) <= 1e-12 * scale:
        return None
    cols = []
    for k in range(3):
        m = [row[:] for row in n]
        for i in range(3):
            m[i][k] = v[i]
        cols.append(det3(m) / det)
    return cols


class _RefEKF:
    """The first implementation of EKFEstimator (NumPy 4×4 matrices)."""

    def __init__(self, model: ZeroSpeedModel, st: EKFSettings) -> None:
        self.m, self.st = model, st
        self.krt = 2.0 * model.b2 * model.v0
        self.q_hist = FlowHistory(st.flow_delay_samples)
        sp = st.pressure_sigma_pa
        self.r = np.array([[(model.s * sp) ** 2 * 2.0, 0.0], [0.0, sp * sp / 2.0]])
        self.x = np.array([-model.y_c, 0.0, 0.0, 1.0])
        self.p = np.diag([st.y0_sigma_m**2, 1e4, 1e8, st.kappa_sigma**2])

    def start(self, p_p: float, p_n: float) -> None:
        self.x[1], self.x[2] = self.m.s * (p_p - p_n), 0.5 * (p_p + p_n)
        self.p[1, 1], self.p[2, 2] = self.r[0, 0], self.r[1, 1]

    def update(self, dt: float, p_p: float, p_n: float) -> float:
        m, st = self.m, self.st
        q_p, q_n = self.q_hist.delayed()
        y, kap = float(self.x[0]), float(self.x[3])
        vp, vn = m.v0 + m.s * y, m.v0 - m.s * y
        k = self.krt * kap
        fdot = self.krt * m.s * (q_p / vp - q_n / vn)
        pdot = 0.5 * self.krt * (q_p / vp + q_n / vn)
        self.x[1] += dt * kap * fdot
        self.x[2] += dt * kap * pdot
        dfdy = k * m.s * (-m.s * q_p / vp**2 - m.s * q_n / vn**2)
        dpdy = 0.5 * k * (-m.s * q_p / vp**2 + m.s * q_n / vn**2)
        f = np.eye(4)
        f[1, 0], f[1, 3], f[2, 0], f[2, 3] = dt * dfdy, dt * fdot, dt * dpdy, dt * pdot
        q = np.diag([st.q_y_m2_s * dt, st.q_force_n2_s * dt, st.q_pt_pa2_s * dt, 1e-8 * dt])
        self.p = f @ self.p @ f.T + q
        z = np.array([m.s * (p_p - p_n), 0.5 * (p_p + p_n)])
        gain = self.p[:, 1:3] @ np.linalg.inv(self.p[1:3, 1:3] + self.r)
        self.x = self.x + gain @ (z - self.x[1:3])
        obs = np.array([[0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
        self.p = (np.eye(4) - gain @ obs) @ self.p
        lim = m.half_stroke
        self.x[0] = min(max(float(self.x[0]), -lim - m.y_c), lim - m.y_c)
        return float(self.x[0]) + m.y_c


# --------------------------------------------------------------------------- inputs
def _drive(model: ZeroSpeedModel, seed: int, n: int = 2600) -> list[tuple[str, tuple[float, ...]]]:
    """A seeded check-like call sequence: (method, args) for an estimator.

    Chamber pressures from eq. 1 at v = 0 (``V dp = c dm``, c 7 % off the description)
    at a random position, for commanded flows that ramp the mean pressure and then
    inject ``A sin ωt`` with a small force loop; 300 Pa sensor noise; 5 % of the samples
    lost (dt = 2 ms); a superseded command now and then; a batch per period."""
    rng = np.random.default_rng(seed)
    y = rng.uniform(-0.9, 0.9) * model.half_stroke
    vp = model.v0 + model.s * (y - model.y_c)
    vn = model.v0 - model.s * (y - model.y_c)
    c = 2.0 * model.b2 * model.v0 * 1.07
    pp = pn = 1.013e5 + rng.uniform(0.0, 2e3)
    calls: list[tuple[str, tuple[float, ...]]] = [("start", (pp, pn))]
    t = 0.0
    period = 2.0 * math.pi / OMEGA
    next_period = 0.45 + period
    for k in range(n):
        dt = 2e-3 if rng.random() < 0.05 else 1e-3
        t += dt
        ramp = 4e-3 * math.sin(math.pi * min(t / 0.45, 1.0)) if t < 0.45 else 0.0
        qt = ramp + (3e-3 * math.sin(OMEGA * (t - 0.45)) if t >= 0.45 else 0.0)
        qa = 2e-4 * rng.normal()
        qp, qn = 0.5 * (qt + qa) * vp / model.v0, 0.5 * (qt - qa) * vn / model.v0
        calls.append(("push_flows", (qp, qn)))
        if rng.random() < 0.01:
            calls.append(("supersede_previous", ()))
        pp += c * qp * dt / vp
        pn += c * qn * dt / vn
        calls.append(("update", (dt, pp + rng.normal(0, 300.0), pn + rng.normal(0, 300.0))))
        if t >= next_period:
            calls.append(("end_period", ()))
            next_period += period
            if k == 1300:
                calls.append(("discard_periods", ()))
    calls.append(("interval", ()))
    return calls


def _rel(a: float, b: float) -> float:
    return 0.0 if a == b else abs(a - b) / max(abs(a), abs(b))


SETTINGS = {
    "project": PycnometerSettings(lockin_omega_rad_s=OMEGA),
    "no_thermal_delay1": PycnometerSettings(
        lockin_omega_rad_s=OMEGA, wall_htc_w_m2k=None, flow_delay_samples=1
    ),
    "highpass_calibrated": PycnometerSettings(
        lockin_omega_rad_s=OMEGA, highpass_hz=0.5, calibration_ratio=1.05, lockin_every=3
    ),
    "time_domain_batches": PycnometerSettings(),
}


@pytest.mark.parametrize("name", sorted(SETTINGS))
@pytest.mark.parametrize("seed", [1, 2])
def test_pycnometer_equals_its_reference(model: ZeroSpeedModel, name: str, seed: int) -> None:
    st = SETTINGS[name]
    fast = PycnometerEstimator(model, st, temperature_k=300.0)
    ref = _RefPycnometer(model, st, 300.0)
    worst = 0.0
    lock_updates = 0
    for meth, args in _drive(model, seed):
        out = getattr(fast, meth)(*args)
        expected = getattr(ref, meth)(*args) if hasattr(ref, meth) else None
        if meth == "supersede_previous":
            ref.q_hist.supersede_previous()
        elif meth == "push_flows":
            ref.q_hist.push(*args)
        elif meth == "update":
            assert isinstance(out, float) and isinstance(expected, float)
            worst = max(worst, _rel(out, expected))
            lock_updates += ref.lock_y is not None
        elif meth == "interval":
            assert out is not None and expected is not None
            assert _rel(out[0], expected[0]) <= REL and _rel(out[1], expected[1]) <= REL
    assert worst <= REL
    assert fast.c_hat == pytest.approx(ref.c_hat, rel=REL)
    assert fast._periods == pytest.approx(ref.periods, rel=REL)
    assert len(ref.periods) >= 5
    # the lock-in (where the sums differ) was used, and the estimate is right
    assert (lock_updates > 1500) == (st.lockin_omega_rad_s > 0.0)
    assert fast.y_hat != 0.0


def test_pycnometer_lockin_sums_do_not_drift(model: ZeroSpeedModel) -> None:
    """60 s of lock-in (60 000 running additions and removals, never re-summed): still the
    reference, which re-adds the whole window for each estimate."""
    st = replace(SETTINGS["project"], lockin_every=50)
    fast = PycnometerEstimator(model, st)
    ref = _RefPycnometer(model, st, 293.15)
    rng = np.random.default_rng(3)
    fast.start(2e5, 2e5)
    ref.start(2e5, 2e5)
    t, worst = 0.0, 0.0
    for k in range(60000):
        t += 1e-3
        q = 2e-3 * math.sin(OMEGA * t) + 1e-4 * rng.normal()
        fast.push_flows(q, -0.8 * q)
        ref.q_hist.push(q, -0.8 * q)
        pp = 2e5 + 3e4 * math.sin(OMEGA * t - 0.1) + rng.normal(0, 300.0)
        pn = 2e5 - 2.5e4 * math.sin(OMEGA * t - 0.1) + rng.normal(0, 300.0)
        if k % 1000 == 999:
            fast.end_period()
            ref.end_period()
        worst = max(worst, _rel(fast.update(1e-3, pp, pn), ref.update(1e-3, pp, pn)))
    assert worst <= REL


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_ekf_equals_its_reference(model: ZeroSpeedModel, seed: int) -> None:
    st = EKFSettings()
    fast = EKFEstimator(model, st)
    ref = _RefEKF(model, st)
    worst = worst_abs = 0.0
    for meth, args in _drive(model, seed):
        if meth in ("end_period", "discard_periods", "interval"):
            continue
        out = getattr(fast, meth)(*args)
        if meth == "update":
            expected = ref.update(*args)
            worst, worst_abs = max(worst, _rel(out, expected)), max(worst_abs, abs(out - expected))
        elif meth == "start":
            ref.start(*args)
        elif meth == "push_flows":
            ref.q_hist.push(*args)
        else:
            ref.q_hist.supersede_previous()
    assert worst <= 1e-10 and worst_abs <= 2e-14  # m
    assert _rel(fast.y_hat, float(ref.x[0]) + model.y_c) <= 1e-14
    assert fast.sigma_y == pytest.approx(math.sqrt(float(ref.p[0, 0])), rel=1e-12)
    assert fast._kap == pytest.approx(float(ref.x[3]), rel=REL)


# --------------------------------------------------------------------------- observer
def _ref_observer_update(
    o: PaperObserver, dt: float, df: float, dp: float, z1: float, z2: float, dpd: float
) -> tuple[float, float, float, float, float, float]:
    """The first implementation of PaperObserver.update (on o's state and flows)."""
    m, n, g = o.model, o.norm, o.gains
    qa, qt = o._flows[0] if o._flows else (0.0, 0.0)
    w = (df * qt / m.b1 - dp * qa / m.b2) * (qt * qt - qa * qa)
    w_n = w / (n.flow_kg_s**4)
    qa_n, qt_n = qa / n.flow_kg_s, qt / n.flow_kg_s
    crit_n = qa_n * qa_n - qt_n * qt_n
    xi = o._xi
    g_hat = crit_n * crit_n / max((1.0 + xi) * (1.0 - xi), 1e-6)
    x = g.lam * g_hat * dt
    phi = 1.0 - x / 2.0 if x < 1e-6 else (1.0 - math.exp(-x)) / x
    dxi = -g.lam * w_n * phi
    if g.form == "eq50":
        z1n, z2n, pdn = z1 / (m.s * n.pressure_pa), z2 / n.pressure_pa, dpd / n.pressure_pa
        b1n = m.b1 * n.flow_kg_s / (m.s * n.pressure_pa)
        b2n = m.b2 * n.flow_kg_s / n.pressure_pa
        u2 = pdn - g.c2 * z2n
        sign_w = 1.0 if w_n > 0 else (-1.0 if w_n < 0 else 0.0)
        lyap = (
            xi * (-g.c1 * z1n * z1n + u2 * z2n)
            + b2n * g.c1 * z1n * z2n / b1n
            - b1n * z1n * u2 / b2n
            - 2.0 * abs(z2n * pdn) * sign_w
        )
        dxi += g.lyapunov_weight * lyap
    new_xi = xi + dxi * dt
    lim = (m.half_stroke + abs(m.y_c)) / n.length_m
    lo = (-m.half_stroke - m.y_c) / n.length_m
    hi = (m.half_stroke - m.y_c) / n.length_m
    new_xi = min(max(new_xi, max(lo, -lim)), min(hi, lim))
    y_hat = new_xi * n.length_m + m.y_c
    return y_hat, w, w_n, qa * qa - qt * qt, crit_n, dxi * n.length_m


@pytest.mark.parametrize(
    "gains",
    [
        ObserverGains(c1=80.0, c2=50.0, lam=8.0, form="eq58", q_delay_samples=8),
        ObserverGains(c1=80.0, c2=50.0, lam=8.0, form="eq50", lyapunov_weight=0.2),
        ObserverGains(form="eq50", lam=400.0),  # large gains: the exponential integrator
    ],
)
def test_observer_equals_its_reference(model: ZeroSpeedModel, gains: ObserverGains) -> None:
    """Random derivatives, errors and flows (seeded), also driving ξ onto the stroke ends:
    every field of every step is the reference's, bit for bit."""
    rng = np.random.default_rng(11)
    norm = Normalisation.for_excitation(model, ExcitationSettings())
    obs = PaperObserver(model, gains, norm, y0=0.004)
    clipped = 0
    for _ in range(6000):
        q_a, q_t = rng.normal(0.0, 4e-3), rng.normal(0.0, 8e-3)
        obs.push_flows(q_a, q_t)
        args = (1e-3, *rng.normal(0.0, [3e4, 1e6, 30.0, 2e4, 9e5]).tolist())
        expected = _ref_observer_update(obs, *args)
        step = obs.update(*args)
        assert tuple(step) == expected
        assert step.y_hat == obs.y_hat == expected[0]
        clipped += abs(obs.y_hat) >= model.half_stroke - abs(model.y_c) - 1e-9
    assert obs.last is step
    if gains.lam == 400.0:
        assert clipped > 0
