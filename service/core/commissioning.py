r"""Self-calibration in operation, the pure part: which checks make a calibration, when it is
good enough, and when it no longer agrees with the plant.

The engine's :mod:`service.engine.selfcal` runs this on every finished check; the REST API
and the CLI show its :func:`plan` to the person commissioning an actuator; the benchmark
(``bench/accuracy.py``) calls the same functions, so its figures are the service's.

**The points.** A check is usable when it ended ok and carries its raw volume ratio
(``budget.volume_ratio_raw``: the tables' own ``V̂_P/V̂_N``, whatever calibration was
applied), its own independent σ (``budget.sigma_fit_m``) and its valves' operating points
(the flow amplitudes). A point at an end stop (the person says so during commissioning)
fixes ``e + o = ∓half_stroke``.

**The plan** (:func:`plan`). Four checks, spread so that the fit separates what one check
cannot (the valve ratio and the dead volumes from the position, eq. 6 of
:mod:`~service.core.estimator`):

* absolute sensor (trusted at commissioning: the fit's offset prior is 0): one check in each
  of four bands of the stroke, the outer two within a quarter stroke of the end stops (with
  the two-level check, ``docs/estimator.md``, within a tenth of the half-stroke measured
  better; at one level worse);
* incremental encoder: the two end stops (they give the encoder offset and the dead-volume
  split, which no check inside the stroke can tell apart) and one check in each half.

**Good enough** (:func:`acceptable`): its own contribution to the interval of a check
(:func:`contribution`) below a limit, its points consistent with it, and, for an
encoder, an end stop.

**Agreement** (:func:`disagreement`): a new check against the calibration's prediction at
its position, in standard deviations (the check's own σ and the calibration's covariance
propagated). Checks that keep disagreeing make the service re-fit; a re-fit whose valve
ratio or dead volumes moved beyond their combined uncertainty is drift
(:func:`drifted`): the valves or the seals changed, maintenance is required.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from .calibration import (
    Calibration,
    CalibrationPoint,
    CalibrationPriors,
    calibrate,
    point_log_ratio,
)
from .estimator import phi
from .params import ActuatorParams

__all__ = [
    "L_MIN_PER_KG_S",
    "Target",
    "StepStatus",
    "Plan",
    "targets",
    "point_from_result",
    "plan",
    "fit",
    "acceptable",
    "contribution",
    "disagreement",
    "drifted",
]

L_MIN_PER_KG_S = 60.0e3 / 1.185
"""kg/s → l/min (ANR, ISO 8778: ρ0 = 1.185 kg/m³)."""
MAX_CALIBRATION_M = 2.0e-4
"""The calibration's own 1-σ contribution to a check it must stay below, m (an
uncalibrated datasheet description contributes 0.3–1 mm)."""


@dataclass(frozen=True)
class Target:
    """One point of the commissioning plan.

    ``lo``, ``hi`` bound the position as fractions of the half-stroke (y/half_stroke);
    ``end_stop`` is −1 or +1 for a check at that end stop (the person moves the piston
    there), 0 inside the stroke.
    """

    name: str
    lo: float
    hi: float
    end_stop: int
    instruction: str


@dataclass(frozen=True)
class StepStatus:
    """A target and the check that covers it (None: still to do)."""

    target: Target
    check_id: str | None
    position_m: float | None


@dataclass(frozen=True)
class Plan:
    """Where commissioning stands: the targets, what is done, what to do next."""

    sensor_kind: str
    steps: tuple[StepStatus, ...]
    points: int
    complete: bool
    next_instruction: str

    def to_dict(self) -> dict[str, Any]:
        return {
            "sensor_kind": self.sensor_kind,
            "points": self.points,
            "complete": self.complete,
            "next": self.next_instruction,
            "steps": [
                {
                    "name": s.target.name,
                    "range": [s.target.lo, s.target.hi],
                    "end_stop": s.target.end_stop,
                    "instruction": s.target.instruction,
                    "check_id": s.check_id,
                    "position_m": s.position_m,
                    "done": s.check_id is not None,
                }
                for s in self.steps
            ],
        }


def targets(sensor_kind: str) -> tuple[Target, ...]:
    """The four commissioning points of an actuator with this position sensor."""
    if sensor_kind == "incremental":
        return (
            Target("end stop −", -1.0, -1.0, -1, "move the piston to its − end stop (y < 0)"),
            Target("− half", -0.8, -0.4, 0, "move the piston to 40–80 % of the − half-stroke"),
            Target("+ half", 0.4, 0.8, 0, "move the piston to 40–80 % of the + half-stroke"),
            Target("end stop +", 1.0, 1.0, 1, "move the piston to its + end stop (y > 0)"),
        )
    return (
        Target("− end", -1.0, -0.75, 0, "move the piston within a quarter stroke of the − end"),
        Target("− middle", -0.55, -0.15, 0, "move the piston to 15–55 % of the − half-stroke"),
        Target("+ middle", 0.15, 0.55, 0, "move the piston to 15–55 % of the + half-stroke"),
        Target("+ end", 0.75, 1.0, 0, "move the piston within a quarter stroke of the + end"),
    )


def _num(v: Any) -> float | None:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return None
    f = float(v)
    return f if math.isfinite(f) else None


def point_from_result(r: Mapping[str, Any], end_stop: int = 0) -> CalibrationPoint | None:
    """The calibration point of a result object (``CheckResult.to_json()``); None when the
    check cannot serve (not ok, no estimate, no sensor value, no raw ratio)."""
    if r.get("outcome") != "ok":
        return None
    y, u, e = _num(r.get("y_hat_m")), _num(r.get("uncertainty_m")), _num(r.get("sensor_value_m"))
    b = r.get("budget")
    if y is None or u is None or e is None or not isinstance(b, Mapping):
        return None
    rho = _num(b.get("volume_ratio_raw"))
    if rho is None or rho <= 0.0:
        return None
    lp, ln = _num(r.get("leak_p_l_min")), _num(r.get("leak_n_l_min"))
    leakage = r.get("leakage")
    if isinstance(leakage, Mapping) and leakage.get("baseline"):
        lp = ln = None  # a leak against a baseline is not a raw apparent leak
    return CalibrationPoint(
        y_hat_m=y,
        u95_m=u,
        encoder_m=e,
        end_stop=end_stop,
        sigma_m=_num(b.get("sigma_fit_m")),
        volume_ratio=rho,
        leak_p_kg_s=None if lp is None else lp / L_MIN_PER_KG_S,
        leak_n_kg_s=None if ln is None else ln / L_MIN_PER_KG_S,
        q_p_kg_s=_num(b.get("flow_amplitude_p_kg_s")),
        q_n_kg_s=_num(b.get("flow_amplitude_n_kg_s")),
    )


def _position(p: CalibrationPoint, params: ActuatorParams, ref: float | None) -> float:
    """Where a point is, as well as the plan can tell: the absolute sensor's reading; an
    encoder's reading against an end stop's; else the (uncalibrated) estimate."""
    if params.position_sensor.kind == "absolute":
        return p.encoder_m
    if ref is not None:
        return p.encoder_m + ref
    return p.y_hat_m


def plan(
    params: ActuatorParams,
    points: Sequence[tuple[str, CalibrationPoint]],
) -> Plan:
    """Which targets the points ``(check_id, point)`` cover (each point one target; the
    newest point of a target counts) and what to do next."""
    kind = params.position_sensor.kind
    h = params.cylinder.half_stroke_m
    tg = targets(kind)
    # an end stop's encoder reading gives the others' absolute positions
    ref = None
    for _, p in points:
        if p.end_stop in (-1, 1):
            ref = p.end_stop * h - p.encoder_m
    done: dict[int, tuple[str, float]] = {}
    for cid, p in points:
        # a point declared at an end stop is there (an absolute sensor's is its band's end)
        pos = p.end_stop * h if p.end_stop in (-1, 1) else _position(p, params, ref)
        for i, t in enumerate(tg):
            if t.end_stop:
                if p.end_stop == t.end_stop:
                    done[i] = (cid, t.end_stop * h)
            elif (p.end_stop == 0 or kind == "absolute") and t.lo * h <= pos <= t.hi * h:
                done[i] = (cid, pos)
    steps = tuple(
        StepStatus(t, done[i][0] if i in done else None, done[i][1] if i in done else None)
        for i, t in enumerate(tg)
    )
    todo = [s for s in steps if s.check_id is None]
    nxt = (
        f"{todo[0].target.instruction}, then run a "
        f"{'homing' if kind == 'incremental' else 'self-check'} there"
        if todo
        else "all points collected: the calibration is fitted"
    )
    return Plan(kind, steps, len(points), not todo, nxt)


def fit(
    params: ActuatorParams, points: Sequence[CalibrationPoint], absolute: bool | None = None
) -> Calibration:
    """The full calibration (:func:`~service.core.calibration.calibrate_full`) of ``points``
    with the description's priors; an absolute sensor is trusted at commissioning.

    Raises
    ------
    ParameterError
        From the fit (too few points, σ(r) too large).
    """
    if absolute is None:
        absolute = params.position_sensor.kind == "absolute"
    priors = CalibrationPriors.from_params(params, absolute=absolute)
    return calibrate(points, params.cylinder, priors=priors, max_sigma_ratio=0.05)


def contribution(cal: Calibration, params: ActuatorParams, p: CalibrationPoint) -> float:
    """The calibration's own 1-σ contribution to ŷ of a check like ``p`` (its position and
    its valves' flows), m: ``√(J C Jᵀ)`` with ``J = ∂y/∂(r, β_P, β_N, δ_P, δ_N)`` (eq. 6)."""
    c = params.cylinder
    s = c.piston_area_m2
    y = p.encoder_m + cal.offset_m
    vp = c.v_p0 + cal.delta_p_m3 + s * y
    vn = c.v_n0 + cal.delta_n_m3 - s * y
    vs = vp + vn
    if vp <= 0.0 or vn <= 0.0:
        return math.inf
    g = vp * vn / (s * vs)
    f = vp / vs
    fp = phi(p.q_p_kg_s, cal.qc_p) if p.q_p_kg_s is not None else 0.0
    fn = phi(p.q_n_kg_s, cal.qc_n) if p.q_n_kg_s is not None else 0.0
    jac = (g / (1.0 + cal.ratio_error), g * fp, -g * fn, -(1.0 - f) / s, f / s)
    cov = cal.budget_covariance()
    var = sum(jac[i] * cov[5 * i + j] * jac[j] for i in range(5) for j in range(5))
    return math.sqrt(max(var, 0.0))


def acceptable(
    cal: Calibration, params: ActuatorParams, points: Sequence[CalibrationPoint] = ()
) -> tuple[bool, str]:
    """Is ``cal`` good enough to apply? (and why not): for an encoder, an end stop; its
    own contribution to the checks it was fitted on (:func:`contribution`, their median)
    below ``MAX_CALIBRATION_M``; its points consistent with it (none beyond 4 σ)."""
    if params.position_sensor.kind == "incremental" and cal.end_stops < 1:
        return False, "an encoder's calibration needs a check at an end stop"
    inside = [p for p in points if p.end_stop == 0]
    if inside:
        u = sorted(contribution(cal, params, p) for p in inside)[len(inside) // 2]
        if u > MAX_CALIBRATION_M:
            return False, (
                f"the calibration would add {u * 1e3:.3f} mm (1 σ) to a check, above "
                f"{MAX_CALIBRATION_M * 1e3:.3f} mm: add points further apart"
            )
        worst = max(disagreement(cal, params, p) for p in inside)
        if worst > 4.0:
            return False, f"a point disagrees with the fit by {worst:.1f} σ: check it again"
    return True, ""


def disagreement(cal: Calibration, params: ActuatorParams, p: CalibrationPoint) -> float:
    """How far a check's raw volume ratio is from the calibration's prediction at its
    position, in standard deviations (its own σ and the calibration's, in quadrature).

    The position is the sensor's reading plus the calibration's offset (an absolute
    sensor trusted by the calibration; an encoder within one power cycle)."""
    c = params.cylinder
    s = c.piston_area_m2
    y = p.encoder_m + cal.offset_m
    vp = c.v_p0 + cal.delta_p_m3 + s * y
    vn = c.v_n0 + cal.delta_n_m3 - s * y
    if vp <= 0.0 or vn <= 0.0:
        return math.inf
    fp = phi(p.q_p_kg_s or 0.0, cal.qc_p) if p.q_p_kg_s is not None else 0.0
    fn = phi(p.q_n_kg_s or 0.0, cal.qc_n) if p.q_n_kg_s is not None else 0.0
    model = math.log(vp / vn) - math.log1p(cal.ratio_error) - cal.beta_p * fp + cal.beta_n * fn
    lr, sig = point_log_ratio(p, c)
    # ∂ model/∂(r, β_P, β_N, δ_P, δ_N)
    jac = np.array([-1.0 / (1.0 + cal.ratio_error), -fp, fn, 1.0 / vp, -1.0 / vn])
    cov = np.array(cal.budget_covariance(), dtype=float).reshape(5, 5)
    var = sig * sig + float(jac @ cov @ jac)
    return abs(lr - model) / math.sqrt(max(var, 1e-30))


def drifted(old: Calibration, new: Calibration, z: float = 3.0) -> str:
    """Why a re-fit says the plant changed ('' if not): the valve ratio or a dead volume
    moved by more than ``z`` combined standard deviations."""
    why = []
    dr = new.ratio_error - old.ratio_error
    sr = math.hypot(new.sigma_ratio, old.sigma_ratio)
    if sr > 0 and abs(dr) > z * sr:
        why.append(f"the valve ratio moved by {dr:+.2%} (±{sr:.2%})")
    for side, a, b, sa, sb in (
        ("P", old.delta_p_m3, new.delta_p_m3, old.sigma_dead_volume_p_m3,
         new.sigma_dead_volume_p_m3),
        ("N", old.delta_n_m3, new.delta_n_m3, old.sigma_dead_volume_n_m3,
         new.sigma_dead_volume_n_m3),
    ):  # fmt: skip
        sd = math.hypot(sa, sb)
        if sd > 0 and abs(b - a) > z * sd:
            why.append(
                f"the {side} dead volume moved by {(b - a) * 1e6:+.2f} cm³ (±{sd * 1e6:.2f})"
            )
    return "; ".join(why)
