r"""An extended Kalman filter on the zero-speed model: the textbook baseline.

State ``x = (y, F, p_T, κ)``: y centred, and κ a multiplier of the description's k·r·T
that the filter estimates, as the pycnometer estimates its c. With the chamber mass flows
(q_P, q_N) the valve tables say the commands deliver, the zero-speed model (eqs. 1, 4, 13
at v = 0) is

.. math::

    \dot y = 0, \quad \dot\kappa = 0, \quad
    \dot F = \kappa\,k r T S\,(q_P/V_P(y) - q_N/V_N(y)), \quad
    \dot p_T = \kappa\,\tfrac{k r T}{2}\,(q_P/V_P(y) + q_N/V_N(y))

and the measurement is ``z = (F, p_T)`` from the two pressure sensors. Euler prediction with
the Jacobian in y, the standard update, and a random walk on y (``q_y``) so that the filter
keeps listening. Process noise on F and p_T stands for the model error (thermal, valve).
The 95 % interval is ``1.96·√P_yy`` plus a stated floor: a Kalman filter is only as honest
as its noise model, which is the point of comparing it with the batch-means interval of
:mod:`service.core.estimator`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .estimator import FlowHistory
from .observer import ZeroSpeedModel

__all__ = ["EKFSettings", "EKFEstimator"]


@dataclass(frozen=True)
class EKFSettings:
    y0_sigma_m: float = 0.02
    """Prior σ of y: the whole stroke."""
    q_y_m2_s: float = 1e-12
    """Random-walk intensity on y, m²/s."""
    q_force_n2_s: float = 4.0e2
    """Process noise on F (model error), N²/s."""
    q_pt_pa2_s: float = 2.0e6
    """Process noise on p_T (model error), Pa²/s."""
    pressure_sigma_pa: float = 300.0
    """Pressure sensor noise; F and p_T noise follow from it."""
    measure_pressure_sigma: bool = False
    """Take the pressure noise from the check's own baseline (the spread of each sensor's
    readings while the chambers are held, :meth:`EKFEstimator.set_pressure_sigma`) instead
    of ``pressure_sigma_pa``: the plant's noise is not the description's to state."""
    flow_delay_samples: int = 3
    floor_m: float = 3.0e-5
    kappa_sigma: float = 0.2
    """Prior σ of κ (the effective polytropic index may lie anywhere in 1..1.4)."""


class EKFEstimator:
    r"""EKF with the estimator interface of the check (push_flows, start, update, interval).

    One step, with ``a = dt·∂Ḟ/∂y``, ``b = dt·Ḟ/κ``, ``c = dt·∂ṗ_T/∂y``, ``d = dt·ṗ_T/κ``
    at the current state and the chamber flows of ``flow_delay_samples`` back:

    .. math::

        x^- = x + dt\,κ\,(0, \dot F/κ, \dot p_T/κ, 0), \qquad
        Φ = I + \begin{bmatrix} 0&0&0&0 \\ a&0&0&b \\ c&0&0&d \\ 0&0&0&0 \end{bmatrix},
        \qquad P^- = Φ P Φ^T + Q\,dt  \qquad (1)

    .. math::

        S = H P^- H^T + R, \quad K = P^- H^T S^{-1}, \quad
        x = x^- + K (z - H x^-), \quad P = P^- - K H P^-  \qquad (2)

    with ``H`` picking (F, p_T) and ``z = (S(p_P − p_N), (p_P + p_N)/2)``; y is then
    projected onto the stroke. The covariance is kept as its 10 distinct entries (it is
    symmetric), and eqs. (1)-(2) are written out for this structure of Φ and H in plain
    floats: at this size the NumPy calls would cost several times the arithmetic.
    """

    def __init__(self, model: ZeroSpeedModel, settings: EKFSettings, y0: float = 0.0) -> None:
        self.model = model
        self.settings = settings
        self._krt = 2.0 * model.b2 * model.v0
        self._q_hist = FlowHistory(settings.flow_delay_samples)
        self.set_pressure_sigma(settings.pressure_sigma_pa)
        # constants of eqs. (1)-(2)
        self._s = model.s
        self._v0 = model.v0
        self._krt_s = self._krt * model.s
        self._lo = -model.half_stroke - model.y_c
        self._hi = model.half_stroke - model.y_c
        self.reset(y0)

    def set_pressure_sigma(self, sigma_pa: float) -> None:
        """The measurement noise R from one sensor's σ (Pa): F = S(p_P − p_N) has the
        variance 2S²σ², p_T = (p_P + p_N)/2 has σ²/2, and they are uncorrelated."""
        sp = max(float(sigma_pa), 1.0)
        f_var = (self.model.s * sp) ** 2 * 2.0
        pt_var = sp * sp / 2.0
        cov_fp = self.model.s * (sp * sp / 2.0 - sp * sp / 2.0)  # uncorrelated: 0
        self._r = ((f_var, cov_fp), (cov_fp, pt_var))

    def reset(self, y0: float = 0.0) -> None:
        s = self.settings
        # state (y centred, F, p_T, κ)
        self._y = y0 - self.model.y_c
        self._f = 0.0
        self._pt = 0.0
        self._kap = 1.0
        # covariance, upper triangle (y, F, p_T, κ)
        self._pyy, self._pyf, self._pyp, self._pyk = s.y0_sigma_m**2, 0.0, 0.0, 0.0
        self._pff, self._pfp, self._pfk = 1e4, 0.0, 0.0
        self._ppp, self._ppk = 1e8, 0.0
        self._pkk = s.kappa_sigma**2
        self._started = False
        self._q_hist.clear()

    @property
    def y_hat(self) -> float:
        return self._y + self.model.y_c

    @property
    def y_hat_centred(self) -> float:
        return self._y

    @property
    def sigma_y(self) -> float:
        return math.sqrt(max(self._pyy, 0.0))

    def supersede_previous(self) -> None:
        """The command before the newest was never applied: the one before it stayed."""
        self._q_hist.supersede_previous()

    def push_flows(self, q_p: float, q_n: float) -> None:
        self._q_hist.push(q_p, q_n)

    def start(self, p_p: float, p_n: float) -> None:
        self._started = True
        self._f = self.model.s * (p_p - p_n)
        self._pt = 0.5 * (p_p + p_n)
        self._pff = self._r[0][0]
        self._ppp = self._r[1][1]

    def update(self, dt: float, p_p: float, p_n: float, held: bool = False) -> float:
        """Take one sample of the chamber pressures (Pa); return ŷ (m), eqs. (1)-(2).
        (``held``: the filter already propagates the zero flows it was told.)"""
        if not self._started:
            return self.y_hat
        st = self.settings
        q_p, q_n = self._q_hist.delayed()
        s = self._s
        v0 = self._v0
        y = self._y
        kap = self._kap
        vp, vn = v0 + s * y, v0 - s * y
        k = self._krt * kap
        # predict (Euler) and the Jacobian of the transition, eq. (1)
        gp, gn = q_p / vp, q_n / vn
        fdot = self._krt_s * (gp - gn)
        pdot = 0.5 * self._krt * (gp + gn)
        f = self._f + dt * kap * fdot
        pt = self._pt + dt * kap * pdot
        hp, hn = s * q_p / (vp * vp), s * q_n / (vn * vn)
        a = dt * (k * s * (-hp - hn))
        c = dt * (0.5 * k * (-hp + hn))
        b = dt * fdot
        d = dt * pdot
        pyy, pyf, pyp, pyk = self._pyy, self._pyf, self._pyp, self._pyk
        pff, pfp, pfk = self._pff, self._pfp, self._pfk
        ppp, ppk, pkk = self._ppp, self._ppk, self._pkk
        # rows F and p_T of Φ P (rows y and κ are those of P) ...
        mfy = pyf + a * pyy + b * pyk
        mff = pff + a * pyf + b * pfk
        mfp = pfp + a * pyp + b * ppk
        mfk = pfk + a * pyk + b * pkk
        mpy = pyp + c * pyy + d * pyk
        mpp = ppp + c * pyp + d * ppk
        mpk = ppk + c * pyk + d * pkk
        # ... then (Φ P) Φᵀ, plus Q dt
        pyf, pyp = mfy, mpy
        pff = mff + a * mfy + b * mfk + st.q_force_n2_s * dt
        pfp = mfp + c * mfy + d * mfk
        ppp = mpp + c * mpy + d * mpk + st.q_pt_pa2_s * dt
        pfk, ppk = mfk, mpk
        pyy += st.q_y_m2_s * dt
        pkk += 1e-8 * dt
        # update with z = (F, p_T), eq. (2)
        (r11, r12), (r21, r22) = self._r
        s11, s12, s21, s22 = pff + r11, pfp + r12, pfp + r21, ppp + r22
        det = s11 * s22 - s12 * s21
        i11, i12, i21, i22 = s22 / det, -s12 / det, -s21 / det, s11 / det
        e1 = s * (p_p - p_n) - f
        e2 = 0.5 * (p_p + p_n) - pt
        # gain rows K_i = (P_iF, P_ip) S⁻¹
        kyf, kyp = pyf * i11 + pyp * i21, pyf * i12 + pyp * i22
        kff, kfp = pff * i11 + pfp * i21, pff * i12 + pfp * i22
        kpf, kpp = pfp * i11 + ppp * i21, pfp * i12 + ppp * i22
        kkf, kkp = pfk * i11 + ppk * i21, pfk * i12 + ppk * i22
        y += kyf * e1 + kyp * e2
        self._f = f + kff * e1 + kfp * e2
        self._pt = pt + kpf * e1 + kpp * e2
        self._kap = kap + kkf * e1 + kkp * e2
        # P − K H P: the rows F and p_T of P are (P_·F, P_·p)ᵀ
        self._pyy = pyy - (kyf * pyf + kyp * pyp)
        self._pyf = pyf - (kyf * pff + kyp * pfp)
        self._pyp = pyp - (kyf * pfp + kyp * ppp)
        self._pyk = pyk - (kyf * pfk + kyp * ppk)
        self._pff = pff - (kff * pff + kfp * pfp)
        self._pfp = pfp - (kff * pfp + kfp * ppp)
        self._pfk = pfk - (kff * pfk + kfp * ppk)
        self._ppp = ppp - (kpf * pfp + kpp * ppp)
        self._ppk = ppk - (kpf * pfk + kpp * ppk)
        self._pkk = pkk - (kkf * pfk + kkp * ppk)
        lo, hi = self._lo, self._hi
        y = lo if lo > y else y
        self._y = hi if hi < y else y
        return self._y + self.model.y_c

    def end_period(self) -> None:
        """Batches are not used: the EKF's own covariance gives the interval."""

    def discard_periods(self) -> None:
        """Batches are not used: the EKF's own covariance gives the interval."""

    def interval(self) -> tuple[float, float] | None:
        return self.y_hat, math.hypot(1.96 * self.sigma_y, self.settings.floor_m)
