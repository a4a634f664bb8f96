r"""Multi-point self-calibration of the pycnometer estimator.

A single standstill check measures the chamber volume ratio ``ρ = V_P/V_N``. Two things
shift it that no single check can tell from the position:

* **A valve ratio error** ``r``: the valves' real flows differ from their tables by
  ``(1 + ε_P)/(1 + ε_N) = 1 + r``. The tables then undercount M_P/M_N by that factor, so
  ``ρ̂ = ρ/(1 + r)``. Near the centre that shifts ŷ by
  about ``(V0/S)·r/2``.
* **Dead-volume errors** ``δ``: a common one scales ŷ.

Checks at several positions whose *differences* an incremental encoder measures exactly
(``y_k = e_k + o``, with o unknown) separate them, because ``log ρ(y)`` is not linear in
y:

.. math:: \log\hat\rho_k = -\log(1+r) + \log(V_{P0}+\delta + S(e_k+o))
                          - \log(V_{N0}+\delta - S(e_k+o))

The unknowns are (o, r) from two or more points, and (o, r, δ) from three or more. They
are fitted by weighted least squares with each check's own uncertainty. The fit reports
its covariance and refuses an ill-conditioned set: points too close together leave r and
o indistinguishable.

With an absolute reference instead (a commissioning position, y_k known), o is known and
one point suffices for r (:func:`calibrate_absolute`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields, replace
from typing import Any

import numpy as np
from scipy.optimize import least_squares

from .check import CheckConfig
from .errors import ParameterError
from .params import ActuatorParams, CylinderParams

__all__ = [
    "CalibrationPoint",
    "Calibration",
    "calibrate",
    "calibrate_absolute",
    "apply_calibration",
    "calibration_from_dict",
    "ratio_of",
]


@dataclass(frozen=True)
class CalibrationPoint:
    """One check: its estimate (uncalibrated, m), its 95 % half-width and the encoder value."""

    y_hat_m: float
    u95_m: float
    encoder_m: float


MAX_RATIO_ERROR = 0.10
"""The largest valve-pair ratio error a calibration may correct."""


@dataclass(frozen=True)
class Calibration:
    """A fitted calibration with its 1-σ uncertainties.

    Physically plausible by construction: ``|ratio_error| ≤ MAX_RATIO_ERROR`` (a valve
    pair whose flows differ by more than 10 % is a fault to repair, not to calibrate),
    finite values, and an offset within a metre."""

    ratio_error: float
    dead_volume_error_m3: float
    offset_m: float
    sigma_ratio: float
    sigma_dead_volume_m3: float
    sigma_offset_m: float
    points: int
    condition: float
    residual_rms_m: float

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, float) and not math.isfinite(v) and f.name != "condition":
                raise ParameterError(f"calibration {f.name} must be finite, got {v!r}")
        if abs(self.ratio_error) > MAX_RATIO_ERROR:
            raise ParameterError(
                f"calibration ratio_error {self.ratio_error:+.3f} is beyond ±{MAX_RATIO_ERROR:.0%}:"
                " the valves differ too much to calibrate (inspect them)"
            )
        if abs(self.offset_m) > 1.0:
            raise ParameterError(f"calibration offset_m {self.offset_m!r} is beyond ±1 m")
        if self.points < 1:
            raise ParameterError("a calibration needs at least one point")

    @property
    def calibration_ratio(self) -> float:
        """The factor the estimator applies to M_P/M_N (``1 + r``)."""
        return 1.0 + self.ratio_error

    def apply_to(self, c: CylinderParams) -> CylinderParams:
        """The cylinder with the identified dead-volume error removed."""
        d = self.dead_volume_error_m3
        return CylinderParams(
            piston_area_m2=c.piston_area_m2,
            half_stroke_m=c.half_stroke_m,
            dead_volume_p_m3=c.dead_volume_p_m3 + d,
            dead_volume_n_m3=c.dead_volume_n_m3 + d,
            static_friction_min_n=c.static_friction_min_n,
        )


def ratio_of(y: float | np.ndarray, c: CylinderParams, delta: float = 0.0) -> np.ndarray:
    """ρ(y) = V_P/V_N with a dead-volume change δ on both sides."""
    s = c.piston_area_m2
    return np.asarray((c.v_p0 + delta + s * np.asarray(y)) / (c.v_n0 + delta - s * np.asarray(y)))


def _dlogrho_dy(y: np.ndarray, c: CylinderParams) -> np.ndarray:
    s = c.piston_area_m2
    return np.asarray(s / (c.v_p0 + s * y) + s / (c.v_n0 - s * y))


def calibrate(
    points: Sequence[CalibrationPoint],
    cylinder: CylinderParams,
    fit_dead_volume: bool | None = None,
    max_condition: float = 1e6,
    max_sigma_ratio: float = 0.02,
) -> Calibration:
    """Fit (o, r[, δ]) to checks at encoder-known positions.

    Parameters
    ----------
    points
        Two or more checks (three or more to fit δ as well).
    cylinder
        The described cylinder the estimates were computed with.
    fit_dead_volume
        Fit δ too; by default when there are at least three points.
    max_condition, max_sigma_ratio
        Refuse the set when the scaled Jacobian's condition number or σ(r) exceeds these.

    Raises
    ------
    ParameterError
        With too few points, or an ill-conditioned or too uncertain set.
    """
    n = len(points)
    if n < 2:
        raise ParameterError("calibration needs checks at two or more positions")
    fit_dv = (n >= 3) if fit_dead_volume is None else fit_dead_volume
    if fit_dv and n < 3:
        raise ParameterError("fitting the dead volume needs three or more positions")
    y_hat = np.array([p.y_hat_m for p in points])
    enc = np.array([p.encoder_m for p in points])
    sig_y = np.array([max(p.u95_m / 1.96, 1e-6) for p in points])
    log_rho_hat = np.log(ratio_of(y_hat, cylinder))
    sig = sig_y * _dlogrho_dy(y_hat, cylinder)  # σ of log ρ̂
    scale = np.array([1e-3, 1e-2, 1e-6])[: 3 if fit_dv else 2]

    def resid(x: np.ndarray) -> np.ndarray:
        o, r = x[0] * scale[0], x[1] * scale[1]
        d = x[2] * scale[2] if fit_dv else 0.0
        y = enc + o
        model = np.log(ratio_of(y, cylinder, d)) - math.log1p(r)
        return np.asarray((log_rho_hat - model) / sig)

    x0 = np.zeros(scale.size)
    x0[0] = float(np.mean(y_hat - enc)) / scale[0]
    sol = least_squares(resid, x0, method="lm")
    jac = sol.jac
    sv = np.linalg.svd(jac, compute_uv=False)
    cond = float(sv[0] / sv[-1]) if sv[-1] > 0 else math.inf
    dof = max(n - scale.size, 1)
    chi2 = float(np.sum(sol.fun**2)) / dof if n > scale.size else 1.0
    try:
        cov = np.linalg.inv(jac.T @ jac) * max(chi2, 1.0)
    except np.linalg.LinAlgError:
        cov = np.full((scale.size, scale.size), math.inf)
    sd = np.sqrt(np.abs(np.diag(cov))) * scale
    if cond > max_condition:
        raise ParameterError(
            f"ill-conditioned calibration set (condition {cond:.3g}): spread the positions "
            "further apart"
        )
    if sd[1] > max_sigma_ratio:
        raise ParameterError(
            f"calibration too uncertain: σ(ratio error) = {sd[1]:.4f} > {max_sigma_ratio}; "
            "spread the positions further apart or add checks"
        )
    x = sol.x * scale
    y_fit = enc + x[0]
    rho_fit = ratio_of(y_fit, cylinder, x[2] if fit_dv else 0.0) / (1.0 + x[1])
    y_back = (cylinder.v_n0 * rho_fit - cylinder.v_p0) / (cylinder.piston_area_m2 * (1 + rho_fit))
    rms = float(np.sqrt(np.mean((y_back - y_hat) ** 2)))
    return Calibration(
        ratio_error=float(x[1]),
        dead_volume_error_m3=float(x[2]) if fit_dv else 0.0,
        offset_m=float(x[0]),
        sigma_ratio=float(sd[1]),
        sigma_dead_volume_m3=float(sd[2]) if fit_dv else 0.0,
        sigma_offset_m=float(sd[0]),
        points=n,
        condition=cond,
        residual_rms_m=rms,
    )


def calibrate_absolute(point: CalibrationPoint, cylinder: CylinderParams) -> Calibration:
    """The ratio error from one check at a position known absolutely (``encoder_m`` = y)."""
    rho_hat = float(ratio_of(point.y_hat_m, cylinder))
    rho = float(ratio_of(point.encoder_m, cylinder))
    r = rho / rho_hat - 1.0
    sig = point.u95_m / 1.96 * float(_dlogrho_dy(np.array(point.y_hat_m), cylinder))
    return Calibration(
        ratio_error=r,
        dead_volume_error_m3=0.0,
        offset_m=0.0,
        sigma_ratio=sig * (1.0 + r),
        sigma_dead_volume_m3=0.0,
        sigma_offset_m=0.0,
        points=1,
        condition=1.0,
        residual_rms_m=0.0,
    )


def apply_calibration(
    params: ActuatorParams, config: CheckConfig, cal: Calibration
) -> tuple[ActuatorParams, CheckConfig]:
    """The actuator description and check settings with ``cal`` applied."""
    p = replace(params, cylinder=cal.apply_to(params.cylinder))
    c = config.with_(pycnometer=replace(config.pycnometer, calibration_ratio=cal.calibration_ratio))
    return p, c


def calibration_from_dict(d: Mapping[str, Any]) -> Calibration:
    """A :class:`Calibration` from its stored form (``dataclasses.asdict``)."""
    try:
        values = {f.name: d[f.name] for f in fields(Calibration)}
    except KeyError as exc:
        raise ParameterError(f"calibration record lacks {exc}") from None
    for k, v in values.items():
        if k == "points":
            continue
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ParameterError(f"calibration field {k} must be a finite number")
    values["points"] = int(values["points"])
    return Calibration(**values)
