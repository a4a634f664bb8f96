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

**The full model** (``calibrate(..., priors=...)``, the service's self-calibration): each
dead volume has its own error (δ_P, δ_N), the description's stated uncertainties are
the priors of (r, δ_P, δ_N), and a check at an end stop fixes ``e_k + o = ∓half_stroke``:

.. math:: \log\hat\rho_k = -\log(1+r) + \log(V_{P0}+\delta_P + S(e_k+o))
                          - \log(V_{N0}+\delta_N - S(e_k+o))

Only ``V_{P0} + δ_P + S o`` and ``V_{N0} + δ_N − S o`` are seen by checks inside the
stroke: the offset and the dead-volume split are one unknown until an end stop (or an
absolute sensor trusted at commissioning) separates them; the priors keep the fit honest
meanwhile, and its covariance says what is known. The fit's own uncertainty goes into
every calibrated result's budget (:meth:`Calibration.budget_terms`). The checks' apparent
leaks on the healthy plant are the leak check's baseline.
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
    "CalibrationPriors",
    "Calibration",
    "calibrate",
    "calibrate_absolute",
    "apply_calibration",
    "calibration_from_dict",
    "ratio_of",
]


@dataclass(frozen=True)
class CalibrationPoint:
    """One check: its estimate (uncalibrated, m), its 95 % half-width and the encoder value.

    For the full model: ``end_stop`` (−1 or +1 at that end stop, 0 inside the stroke);
    ``sigma_m``, the check's own independent 1-σ (noise, the valves' amplitude-dependent
    part, thermal; default ``u95_m/1.96``); ``volume_ratio`` the raw V̂_P/V̂_N (default
    from ``y_hat_m``); and its apparent leaks (kg/s) for the leak baseline.
    """

    y_hat_m: float
    u95_m: float
    encoder_m: float
    end_stop: int = 0
    sigma_m: float | None = None
    volume_ratio: float | None = None
    leak_p_kg_s: float | None = None
    leak_n_kg_s: float | None = None
    q_p_kg_s: float | None = None
    """The check's fundamental flow amplitude of chamber P (its valve's operating point)."""
    q_n_kg_s: float | None = None
    stop_encoder_m: float | None = None
    """With ``end_stop``: the encoder's reading at that end stop, taken in the same power
    cycle with the piston against it, when the check itself ran off the stop (None: the
    check ran at the stop, its own ``encoder_m``)."""

    @property
    def stop_reading_m(self) -> float:
        """The encoder at the point's end stop: its mark, or its own reading (a check there)."""
        return self.stop_encoder_m if self.stop_encoder_m is not None else self.encoder_m


@dataclass(frozen=True)
class CalibrationPriors:
    """What is known before the fit (1 σ; 0 fixes the parameter at 0).

    Parameters
    ----------
    sigma_ratio : float
        Of the valve ratio error r (the description's two ``flow_uncertainty_rel`` and the
        sensors' spans, in quadrature).
    sigma_dead_volume_p_m3, sigma_dead_volume_n_m3 : float, m³
        Of each dead volume (``dead_volume_uncertainty_rel``).
    sigma_end_stop_m : float, m
        Of an end stop's position about ``±half_stroke`` (the stroke's tolerance).
    sigma_offset_m : float or None, m
        Of the offset o about 0: an absolute sensor trusted at commissioning; None for an
        incremental encoder (o unknown).
    """

    sigma_ratio: float
    sigma_dead_volume_p_m3: float
    sigma_dead_volume_n_m3: float
    sigma_end_stop_m: float = 1.0e-4
    sigma_offset_m: float | None = None
    sigma_beta_p: float = 0.0
    """Of valve P's near-neutral error β_P (its ``flow_uncertainty_small_rel``)."""
    sigma_beta_n: float = 0.0
    qc_p: float = 1.0
    """Q_c of valve P's φ(Q) = Q_c/(Q + Q_c), kg/s (``flow_uncertainty_kg_s/…small_rel``)."""
    qc_n: float = 1.0

    @classmethod
    def from_params(
        cls, params: ActuatorParams, absolute: bool = False, sigma_offset_m: float = 2e-5
    ) -> CalibrationPriors:
        """The priors the description states (:mod:`service.core.params`)."""
        c = params.cylinder
        u = c.dead_volume_uncertainty_rel
        span = params.pressure_sensors.span_uncertainty_rel
        vp, vn = params.valve_p, params.valve_n

        def qc(v: Any) -> float:
            a, kn = v.flow_uncertainty_kg_s, v.flow_uncertainty_small_rel
            return a / kn if a > 0.0 and kn > 0.0 else 1.0

        return cls(
            sigma_ratio=math.sqrt(
                params.valve_p.flow_uncertainty_rel**2
                + params.valve_n.flow_uncertainty_rel**2
                + 2.0 * span**2
            ),
            sigma_dead_volume_p_m3=u * c.dead_volume_p_m3,
            sigma_dead_volume_n_m3=u * c.dead_volume_n_m3,
            sigma_offset_m=sigma_offset_m if absolute else None,
            sigma_beta_p=vp.flow_uncertainty_small_rel if vp.flow_uncertainty_kg_s > 0 else 0.0,
            sigma_beta_n=vn.flow_uncertainty_small_rel if vn.flow_uncertainty_kg_s > 0 else 0.0,
            qc_p=qc(vp),
            qc_n=qc(vn),
        )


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
    dead_volume_error_p_m3: float | None = None
    """The full model's own error of each dead volume (None: ``dead_volume_error_m3`` on
    both)."""
    dead_volume_error_n_m3: float | None = None
    sigma_dead_volume_p_m3: float = 0.0
    sigma_dead_volume_n_m3: float = 0.0
    correlation: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Correlations (r·δ_P, r·δ_N, δ_P·δ_N) of the full model's fit."""
    end_stops: int = 0
    """Checks of the fit at an end stop."""
    leak_baseline_p_kg_s: float | None = None
    """The healthy plant's apparent leak of chamber P (the leak check's baseline), kg/s."""
    leak_baseline_n_kg_s: float | None = None
    leak_baseline_sigma_kg_s: float | None = None
    leak_baseline_slope_kg_s_m3: float = 0.0
    """The baseline's growth with the chamber's volume, kg/s per m³ (``a_i + b·V_i``)."""
    model: str = "legacy"
    """``legacy`` (o, r[, common δ]) or ``full`` (o, r, β_P, β_N, δ_P, δ_N with priors)."""
    beta_p: float = 0.0
    """Valve P's near-neutral error: its flows of amplitude Q are off its table by
    ``β_P·Q_c/(Q + Q_c)`` beyond the ratio error."""
    beta_n: float = 0.0
    qc_p: float = 1.0
    qc_n: float = 1.0
    covariance: tuple[float, ...] = ()
    """Covariance of (r, β_P, β_N, δ_P, δ_N), row-major 5×5 (δ in m³); empty for legacy."""

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, tuple):
                if not all(isinstance(x, float) and math.isfinite(x) for x in v):
                    raise ParameterError(f"calibration {f.name} must be finite, got {v!r}")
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

    @property
    def delta_p_m3(self) -> float:
        """The dead-volume correction of chamber P, m³."""
        d = self.dead_volume_error_p_m3
        return self.dead_volume_error_m3 if d is None else d

    @property
    def delta_n_m3(self) -> float:
        """The dead-volume correction of chamber N, m³."""
        d = self.dead_volume_error_n_m3
        return self.dead_volume_error_m3 if d is None else d

    def apply_to(self, c: CylinderParams) -> CylinderParams:
        """The cylinder with the identified dead-volume errors removed (each stays > 0)."""
        return replace(
            c,
            dead_volume_p_m3=max(c.dead_volume_p_m3 + self.delta_p_m3, 0.05 * c.dead_volume_p_m3),
            dead_volume_n_m3=max(c.dead_volume_n_m3 + self.delta_n_m3, 0.05 * c.dead_volume_n_m3),
        )

    def budget_covariance(self) -> tuple[float, ...]:
        """Covariance of (r, β_P, β_N, δ_P, δ_N) for the estimator's budget (row-major 5×5);
        a legacy calibration's from its σ (the common δ fully correlated)."""
        if len(self.covariance) == 25:
            return self.covariance
        sr, sd = self.sigma_ratio, self.sigma_dead_volume_m3
        c = [0.0] * 25
        c[0] = sr * sr
        for i in (3, 4):
            for j in (3, 4):
                c[5 * i + j] = sd * sd
        return tuple(c)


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
    *,
    priors: CalibrationPriors | None = None,
) -> Calibration:
    """Fit (o, r[, δ]) to checks at encoder-known positions.

    With ``priors``, the full model (module docstring, :func:`calibrate_full`).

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
    if priors is not None:
        return calibrate_full(points, cylinder, priors, max_sigma_ratio=max_sigma_ratio)
    n = len(points)
    if n < 2:
        raise ParameterError("calibration needs checks at two or more positions")
    fit_dv = (n >= 3) if fit_dead_volume is None else fit_dead_volume
    if fit_dv and n < 3:
        raise ParameterError("fitting the dead volume needs three or more positions")
    y_hat = np.array([p.y_hat_m for p in points])
    enc = np.array([p.encoder_m for p in points])
    # each check's own independent σ: its interval also holds the very bias being fitted
    sig_y = np.array(
        [max(p.u95_m / 1.96 if p.sigma_m is None else p.sigma_m, 1e-6) for p in points]
    )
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


def point_log_ratio(p: CalibrationPoint, cylinder: CylinderParams) -> tuple[float, float]:
    """``(log ρ̂, σ of log ρ̂)`` of a check: its raw volume ratio (or the one of its estimate)
    and its own 1-σ through ``d log ρ/dy`` (eq. 6 of :mod:`~service.core.estimator`)."""
    if p.volume_ratio is not None and p.volume_ratio > 0.0:
        lr = math.log(p.volume_ratio)
    else:
        lr = float(np.log(ratio_of(p.y_hat_m, cylinder)))
    sig_y = p.sigma_m if p.sigma_m is not None else p.u95_m / 1.96
    dl = float(_dlogrho_dy(np.array(p.y_hat_m), cylinder))
    return lr, max(sig_y, 1e-6) * dl


def calibrate_full(
    points: Sequence[CalibrationPoint],
    cylinder: CylinderParams,
    priors: CalibrationPriors,
    max_sigma_ratio: float = 0.02,
) -> Calibration:
    r"""The full model: (o, r, β_P, β_N, δ_P, δ_N) by weighted least squares with priors.

    Per check, with its flow amplitudes ``Q_i`` and ``φ_i(Q) = Q_ci/(Q + Q_ci)``:

    .. math:: \log\hat\rho_k = \log\frac{V_{P0}+δ_P + S(e_k+o)}{V_{N0}+δ_N - S(e_k+o)}
              - \log(1+r) - β_P φ_P(Q_{Pk}) + β_N φ_N(Q_{Nk})

    Residuals: each check's ``(log ρ̂_k − model_k)/σ_k``; an end-stop check's
    ``(e_k + o ∓ half_stroke)/σ_stop``; the priors ``r/σ_r``, ``β_i/σ_βi``, ``δ_i/σ_δi`` (a
    zero σ fixes the parameter) and, for an absolute sensor trusted at commissioning,
    ``o/σ_o``. The covariance is ``(JᵀJ)⁻¹``, inflated by the data's χ²/dof above 1.

    Raises
    ------
    ParameterError
        Fewer than two checks, or σ(r) after the fit still above ``max_sigma_ratio``.
    """
    n = len(points)
    if n < 2:
        raise ParameterError("calibration needs checks at two or more positions")
    s = cylinder.piston_area_m2
    h = cylinder.half_stroke_m
    obs = [point_log_ratio(p, cylinder) for p in points]
    lr = np.array([o[0] for o in obs])
    sig = np.array([o[1] for o in obs])
    enc = np.array([p.encoder_m for p in points])
    fp = np.array([_phi(p.q_p_kg_s, priors.qc_p) for p in points])
    fn = np.array([_phi(p.q_n_kg_s, priors.qc_n) for p in points])
    order = ("r", "bp", "bn", "dp", "dn")
    names = ["o"]
    scale = [1e-3]
    pri: dict[str, float] = {}
    for name, sd, sc in (
        ("r", priors.sigma_ratio, 1e-2),
        ("bp", priors.sigma_beta_p, 1e-2),
        ("bn", priors.sigma_beta_n, 1e-2),
        ("dp", priors.sigma_dead_volume_p_m3, 1e-6),
        ("dn", priors.sigma_dead_volume_n_m3, 1e-6),
    ):
        if sd > 0.0:
            names.append(name)
            scale.append(sc)
            pri[name] = sd
    sc_arr = np.array(scale)
    stops = [(k, p.end_stop) for k, p in enumerate(points) if p.end_stop in (-1, 1)]
    stop_enc = {k: points[k].stop_reading_m for k, _ in stops}  # the encoder at each stop

    def unpack(x: np.ndarray) -> dict[str, float]:
        v = dict.fromkeys(("o", *order), 0.0)
        for i, name in enumerate(names):
            v[name] = float(x[i] * sc_arr[i])
        return v

    def model(v: dict[str, float]) -> np.ndarray:
        y = enc + v["o"]
        vp = np.maximum(cylinder.v_p0 + v["dp"] + s * y, 1e-12)
        vn = np.maximum(cylinder.v_n0 + v["dn"] - s * y, 1e-12)
        return np.asarray(
            np.log(vp / vn) - math.log1p(v["r"]) - v["bp"] * fp + v["bn"] * fn
        )

    def resid(x: np.ndarray) -> np.ndarray:
        v = unpack(x)
        out = list((lr - model(v)) / sig)
        for k, side in stops:
            out.append((stop_enc[k] + v["o"] - side * h) / priors.sigma_end_stop_m)
        if priors.sigma_offset_m is not None:
            out.append(v["o"] / max(priors.sigma_offset_m, 1e-9))
        for name, sd in pri.items():
            out.append(v[name] / sd)
        return np.asarray(out)

    x0 = np.zeros(len(names))
    if stops:
        k, side = stops[0]
        x0[0] = (side * h - stop_enc[k]) / sc_arr[0]
    elif priors.sigma_offset_m is None:
        x0[0] = float(np.mean(np.array([p.y_hat_m for p in points]) - enc)) / sc_arr[0]
    sol = least_squares(resid, x0, method="lm")
    jac = sol.jac
    sv = np.linalg.svd(jac, compute_uv=False)
    cond = float(sv[0] / sv[-1]) if sv[-1] > 0 else math.inf
    data_chi2 = float(np.sum(sol.fun[: n + len(stops)] ** 2))
    dof = n + len(stops)
    infl = max(data_chi2 / dof, 1.0)
    try:
        cov_x = np.linalg.inv(jac.T @ jac) * infl
    except np.linalg.LinAlgError:
        raise ParameterError("ill-conditioned calibration set: spread the positions") from None
    cov = cov_x * np.outer(sc_arr, sc_arr)
    sd_x = np.sqrt(np.abs(np.diag(cov)))
    v = unpack(sol.x)
    sig_of = {name: float(sd_x[i]) for i, name in enumerate(names)}
    idx = {name: i for i, name in enumerate(names)}
    cov5 = [0.0] * 25
    for a_i, a in enumerate(order):
        for b_i, b in enumerate(order):
            if a in idx and b in idx:
                cov5[5 * a_i + b_i] = float(cov[idx[a], idx[b]])

    def rho(a: str, b: str) -> float:
        if a not in idx or b not in idx:
            return 0.0
        i, j = idx[a], idx[b]
        return float(cov[i, j] / (sd_x[i] * sd_x[j])) if sd_x[i] > 0 and sd_x[j] > 0 else 0.0

    s_r = sig_of.get("r", 0.0)
    if s_r > max_sigma_ratio:
        raise ParameterError(
            f"calibration too uncertain: σ(ratio error) = {s_r:.4f} > {max_sigma_ratio}; "
            "spread the positions further apart (end stops included) or add checks"
        )
    y = enc + v["o"]
    rms = float(np.sqrt(np.mean(((lr - model(v)) / _dlogrho_dy(y, cylinder)) ** 2)))
    base = _leak_baseline(points, cylinder, (priors.qc_p, priors.qc_n))
    return Calibration(
        ratio_error=v["r"],
        dead_volume_error_m3=0.5 * (v["dp"] + v["dn"]),
        offset_m=v["o"],
        sigma_ratio=s_r,
        sigma_dead_volume_m3=0.5 * math.hypot(sig_of.get("dp", 0.0), sig_of.get("dn", 0.0)),
        sigma_offset_m=sig_of["o"],
        points=n,
        condition=cond,
        residual_rms_m=rms,
        dead_volume_error_p_m3=v["dp"],
        dead_volume_error_n_m3=v["dn"],
        sigma_dead_volume_p_m3=sig_of.get("dp", 0.0),
        sigma_dead_volume_n_m3=sig_of.get("dn", 0.0),
        correlation=(rho("r", "dp"), rho("r", "dn"), rho("dp", "dn")),
        end_stops=len(stops),
        leak_baseline_p_kg_s=base[0],
        leak_baseline_n_kg_s=base[1],
        leak_baseline_sigma_kg_s=base[2],
        leak_baseline_slope_kg_s_m3=base[3],
        model="full",
        beta_p=v["bp"],
        beta_n=v["bn"],
        qc_p=priors.qc_p,
        qc_n=priors.qc_n,
        covariance=tuple(cov5),
    )


def _phi(q: float | None, qc: float) -> float:
    """φ(Q) = Q_c/(Q + Q_c); 0 without a flow amplitude (a legacy record)."""
    if q is None or qc <= 0.0:
        return 0.0
    return qc / (max(q, 0.0) + qc)


NEAR_NEUTRAL_PHI = 0.2
"""A chamber whose valve works this near neutral in a calibration check (``φ(Q) =
Q_c/(Q + Q_c)`` of the check's flow amplitude above it: Q below 4 Q_c at the estimate's
amplitude, 2 Q_c at the leak stage's half of it) stays out of the leak baseline's fit."""


def _leak_baseline(
    points: Sequence[CalibrationPoint],
    cylinder: CylinderParams,
    qc: tuple[float, float] = (0.0, 0.0),
) -> tuple[float | None, float | None, float | None, float]:
    """The healthy plant's apparent leak of each chamber: ``a_i + b·V_i`` fitted to the
    calibration's checks (the thermal model's and the tables' own mass-balance error grows
    with the chamber's volume; b is common to both chambers), and the σ of a prediction
    (the residual spread, with a floor of 0.05 l/min, inflated by the fit's own
    uncertainty). (None, None, None, 0) with fewer than two checks.

    A chamber whose valve worked near neutral in that check (``φ(Q_i)`` above
    :data:`NEAR_NEUTRAL_PHI` with the valves' ``qc``) is left out: the tables' error on the
    mean flow changes fastest there (a point within a tenth of the half-stroke of an end
    has it), and one such value pulls the line and doubles the residual spread that every
    check's leak interval carries."""
    rows: list[tuple[int, float, float]] = []
    s = cylinder.piston_area_m2
    for p in points:
        if p.leak_p_kg_s is None or p.leak_n_kg_s is None:
            continue
        vp, vn = cylinder.v_p0 + s * p.y_hat_m, cylinder.v_n0 - s * p.y_hat_m
        for side, v, q, leak in (
            (0, vp, p.q_p_kg_s, p.leak_p_kg_s),
            (1, vn, p.q_n_kg_s, p.leak_n_kg_s),
        ):
            if _phi(q, qc[side]) <= NEAR_NEUTRAL_PHI:
                rows.append((side, v, leak))
    n = len(rows)
    if n < 4 or {side for side, _, _ in rows} != {0, 1}:
        return None, None, None, 0.0
    a = np.zeros((n, 3))
    yv = np.zeros(n)
    for k, (side, v, q) in enumerate(rows):
        a[k, side] = 1.0
        a[k, 2] = v
        yv[k] = q
    sol, *_ = np.linalg.lstsq(a, yv, rcond=None)
    dof = n - 3
    res = yv - a @ sol
    sd = math.sqrt(float(res @ res) / dof) if dof > 0 else 0.0
    floor = 0.05 / 60.0e3 * 1.185  # 0.05 l/min (ANR) in kg/s
    sd = max(sd, floor) * math.sqrt(1.0 + 3.0 / n)
    return float(sol[0]), float(sol[1]), sd, float(sol[2])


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
    """The actuator description and check settings with ``cal`` applied: its dead volumes,
    its ratio, and its own uncertainty (and leak baseline) for the estimator's budget."""
    p = replace(params, cylinder=cal.apply_to(params.cylinder))
    base = (
        (cal.leak_baseline_p_kg_s or 0.0, cal.leak_baseline_n_kg_s or 0.0)
        if cal.leak_baseline_sigma_kg_s is not None
        else (0.0, 0.0)
    )
    c = config.with_(
        pycnometer=replace(
            config.pycnometer,
            calibration_ratio=cal.calibration_ratio,
            calibrated=True,
            calibration_beta=(cal.beta_p, cal.beta_n),
            calibration_qc=(cal.qc_p, cal.qc_n),
            calibration_covariance=cal.budget_covariance(),
            leak_baseline_kg_s=base,
            leak_baseline_slope_kg_s_m3=cal.leak_baseline_slope_kg_s_m3,
            leak_baseline_sigma_kg_s=cal.leak_baseline_sigma_kg_s,
        )
    )
    return p, c


_OPTIONAL = {
    "dead_volume_error_p_m3",
    "dead_volume_error_n_m3",
    "sigma_dead_volume_p_m3",
    "sigma_dead_volume_n_m3",
    "correlation",
    "end_stops",
    "leak_baseline_p_kg_s",
    "leak_baseline_n_kg_s",
    "leak_baseline_sigma_kg_s",
    "leak_baseline_slope_kg_s_m3",
    "model",
    "beta_p",
    "beta_n",
    "qc_p",
    "qc_n",
    "covariance",
}
"""Fields a record of an older version may lack (their defaults apply)."""


def calibration_from_dict(d: Mapping[str, Any]) -> Calibration:
    """A :class:`Calibration` from its stored form (``dataclasses.asdict``)."""
    values: dict[str, Any] = {}
    for f in fields(Calibration):
        if f.name in d:
            values[f.name] = d[f.name]
        elif f.name not in _OPTIONAL:
            raise ParameterError(f"calibration record lacks '{f.name}'")
    for k, v in values.items():
        if k in ("points", "end_stops", "model"):
            continue
        if k in ("correlation", "covariance"):
            size = 3 if k == "correlation" else 25
            if not isinstance(v, (list, tuple)) or len(v) not in (size, 0):
                raise ParameterError(f"calibration field {k} must be {size} numbers")
            if not all(isinstance(x, (int, float)) and math.isfinite(x) for x in v):
                raise ParameterError(f"calibration field {k} must be finite")
            values[k] = tuple(float(x) for x in v)
            continue
        if v is None and k in _OPTIONAL:
            continue
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ParameterError(f"calibration field {k} must be a finite number")
        values[k] = float(v)
    values["points"] = int(values["points"])
    if "end_stops" in values:
        values["end_stops"] = int(values["end_stops"])
    if "model" in values:
        values["model"] = str(values["model"])
    return Calibration(**values)
