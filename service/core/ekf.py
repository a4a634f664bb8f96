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

import numpy as np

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
    flow_delay_samples: int = 3
    floor_m: float = 3.0e-5
    kappa_sigma: float = 0.2
    """Prior σ of κ (the effective polytropic index may lie anywhere in 1..1.4)."""


class EKFEstimator:
    """EKF with the estimator interface of the check (push_flows, start, update, interval)."""

    def __init__(self, model: ZeroSpeedModel, settings: EKFSettings, y0: float = 0.0) -> None:
        self.model = model
        self.settings = settings
        self._krt = 2.0 * model.b2 * model.v0
        self._q_hist = FlowHistory(settings.flow_delay_samples)
        s = settings
        sp = s.pressure_sigma_pa
        f_var = (model.s * sp) ** 2 * 2.0
        pt_var = sp * sp / 2.0
        cov_fp = model.s * (sp * sp / 2.0 - sp * sp / 2.0)  # F and p_T noises are uncorrelated
        self._r = np.array([[f_var, cov_fp], [cov_fp, pt_var]])
        self._y_init = y0
        self.reset(y0)

    def reset(self, y0: float = 0.0) -> None:
        self._x = np.array([y0 - self.model.y_c, 0.0, 0.0, 1.0])
        s = self.settings
        self._p = np.diag([s.y0_sigma_m**2, 1e4, 1e8, s.kappa_sigma**2])
        self._started = False
        self._q_hist.clear()

    @property
    def y_hat(self) -> float:
        return float(self._x[0]) + self.model.y_c

    @property
    def y_hat_centred(self) -> float:
        return float(self._x[0])

    @property
    def sigma_y(self) -> float:
        return math.sqrt(max(float(self._p[0, 0]), 0.0))

    def supersede_previous(self) -> None:
        """The command before the newest was never applied: the one before it stayed."""
        self._q_hist.supersede_previous()

    def push_flows(self, q_p: float, q_n: float) -> None:
        self._q_hist.push(q_p, q_n)

    def start(self, p_p: float, p_n: float) -> None:
        self._started = True
        self._x[1] = self.model.s * (p_p - p_n)
        self._x[2] = 0.5 * (p_p + p_n)
        self._p[1, 1] = self._r[0, 0]
        self._p[2, 2] = self._r[1, 1]

    def update(self, dt: float, p_p: float, p_n: float) -> float:
        if not self._started:
            return self.y_hat
        m, st = self.model, self.settings
        q_p, q_n = self._q_hist.delayed()
        y = float(self._x[0])
        vp, vn = m.v0 + m.s * y, m.v0 - m.s * y
        kap = float(self._x[3])
        k = self._krt * kap
        # predict (Euler) and the Jacobian of the transition
        fdot = self._krt * m.s * (q_p / vp - q_n / vn)
        pdot = 0.5 * self._krt * (q_p / vp + q_n / vn)
        self._x[1] += dt * kap * fdot
        self._x[2] += dt * kap * pdot
        dfdy = k * m.s * (-m.s * q_p / vp**2 - m.s * q_n / vn**2)
        dpdy = 0.5 * k * (-m.s * q_p / vp**2 + m.s * q_n / vn**2)
        f = np.array(
            [
                [1.0, 0.0, 0.0, 0.0],
                [dt * dfdy, 1.0, 0.0, dt * fdot],
                [dt * dpdy, 0.0, 1.0, dt * pdot],
                [0.0, 0.0, 0.0, 1.0],
            ]
        )
        q = np.diag([st.q_y_m2_s * dt, st.q_force_n2_s * dt, st.q_pt_pa2_s * dt, 1e-8 * dt])
        self._p = f @ self._p @ f.T + q
        # update with z = (F, p_T)
        z = np.array([m.s * (p_p - p_n), 0.5 * (p_p + p_n)])
        innov = z - self._x[1:3]
        s_mat = self._p[1:3, 1:3] + self._r
        gain = self._p[:, 1:3] @ np.linalg.inv(s_mat)
        self._x = self._x + gain @ innov
        obs = np.array([[0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
        self._p = (np.eye(4) - gain @ obs) @ self._p
        lim = m.half_stroke
        lo, hi = -lim - m.y_c, lim - m.y_c
        self._x[0] = min(max(float(self._x[0]), lo), hi)
        return self.y_hat

    def end_period(self) -> None:
        """Batches are not used: the EKF's own covariance gives the interval."""

    def discard_periods(self) -> None:
        """Batches are not used: the EKF's own covariance gives the interval."""

    def interval(self) -> tuple[float, float] | None:
        return self.y_hat, math.hypot(1.96 * self.sigma_y, self.settings.floor_m)
