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
  of four bands of the stroke, the outer two at 82–92 % of each half-stroke (where the
  small chamber's valve works near neutral and the valves' error on ŷ changes fastest, but
  not within the last tenth, where that error no longer follows the fit's model), the
  inner two at 30–50 % of each half;
* incremental encoder: the same four bands, the outer two *anchored* at their end stops:
  the person moves the piston against the stop and the service reads the encoder there (a
  mark, no check), then the check runs at 82–92 % of that half-stroke. The marks give the
  encoder offset and the dead-volume split, which no check inside the stroke can tell
  apart, while the checks stay off the stops, where the small chamber's valve works
  deepest near neutral (``docs/estimator.md``: checks at the stops themselves left the
  incremental plants' calibrated p95 at 0.22 mm, anchored 0.11 mm). A check at the stop
  itself (the earlier plan) still serves as the anchored point of its band.

**Good enough** (:func:`acceptable`): its own contribution to the interval of a check
(:func:`contribution`) below a limit, its points consistent with it, and, for an
encoder, an end stop (a check there, or a mark).

**Agreement** (:func:`disagreement`): a new check against the calibration's prediction at
its position, in standard deviations (the check's own σ and the calibration's covariance
propagated). Checks that keep disagreeing make the service re-fit; a re-fit whose valve
ratio or dead volumes moved beyond their combined uncertainty is drift
(:func:`drifted`): the valves or the seals changed, maintenance is required.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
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
    "anchor",
    "plan",
    "fit",
    "acceptable",
    "contribution",
    "disagreement",
    "calibrated_position",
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
    ``end_stop`` is −1 or +1 for a point anchored at that end stop (an encoder: the stop is
    marked, then the check runs in the band), 0 otherwise.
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
    next_action: str = "point"
    """What the next step asks of the person: ``mark`` an end stop, or run a ``point``."""
    marks: tuple[int, ...] = ()
    """The end stops (−1, +1) marked in this session."""

    def to_dict(self) -> dict[str, Any]:
        return {
            "sensor_kind": self.sensor_kind,
            "points": self.points,
            "complete": self.complete,
            "next": self.next_instruction,
            "next_action": self.next_action,
            "marks": list(self.marks),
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


OUTER = (0.82, 0.92)
"""The outer bands, as fractions of the half-stroke from the centre (either side).
Off the end stops: within the last tenth of the stroke the small chamber's valve works so
near neutral that its error no longer follows the fit's model (on 108 mismatched plants
with checks on a grid of positions, inner points at 40 %: outer points at 97 % left a
calibrated p95 of 0.113 mm, at 90 % 0.083 mm, at 80 % 0.088 mm; ``bench.plan_grid``)."""
INNER = (0.3, 0.5)
"""The inner bands (fractions of the half-stroke from the centre)."""
_OUT = f"{OUTER[0] * 100:.0f}–{OUTER[1] * 100:.0f} %"
_IN = f"{INNER[0] * 100:.0f}–{INNER[1] * 100:.0f} %"


def targets(sensor_kind: str) -> tuple[Target, ...]:
    """The four commissioning points of an actuator with this position sensor."""
    inc = sensor_kind == "incremental"
    out: list[Target] = []
    for name, side, frac, pct in (
        ("− end", -1, OUTER, _OUT),
        ("− middle", -1, INNER, _IN),
        ("+ middle", 1, INNER, _IN),
        ("+ end", 1, OUTER, _OUT),
    ):
        lo, hi = sorted((side * frac[0], side * frac[1]))
        outer = frac is OUTER
        sign = "−" if side < 0 else "+"
        text = f"move the piston to {pct} of the {sign} half-stroke"
        if inc and outer:
            text += f" (the marked {sign} end stop at 100 %)"
        out.append(Target(name, lo, hi, side if inc and outer else 0, text))
    return tuple(out)


def _num(v: Any) -> float | None:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return None
    f = float(v)
    return f if math.isfinite(f) else None


def point_from_result(
    r: Mapping[str, Any], end_stop: int = 0, stop_encoder_m: float | None = None
) -> CalibrationPoint | None:
    """The calibration point of a result object (``CheckResult.to_json()``); None when the
    check cannot serve (not ok, no estimate, no sensor value, no raw ratio). ``end_stop``
    with ``stop_encoder_m``: the point is anchored at that stop's mark (None: the check ran
    at the stop)."""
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
        stop_encoder_m=stop_encoder_m if end_stop in (-1, 1) else None,
    )


def anchor(
    p: CalibrationPoint,
    params: ActuatorParams,
    marks: Mapping[int, float],
    taken: Sequence[int] = (),
) -> CalibrationPoint:
    """``p`` anchored at a marked end stop when it lies in that stop's band of the plan
    (82–92 % of the half-stroke from the centre, by the encoder and the mark) and no point of the
    session is anchored there yet (``taken``); else ``p`` as it is. ``marks``: end stop
    (−1, +1) → the encoder read with the piston against it, this power cycle."""
    if p.end_stop or params.position_sensor.kind != "incremental":
        return p
    h = params.cylinder.half_stroke_m
    for t in targets("incremental"):
        side = t.end_stop
        if not side or side in taken or side not in marks:
            continue
        pos = p.encoder_m + (side * h - marks[side])  # where the mark says it is
        if t.lo * h <= pos <= t.hi * h:
            return replace(p, end_stop=side, stop_encoder_m=marks[side])
    return p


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
    marks: Mapping[int, float] | None = None,
) -> Plan:
    """Which targets the points ``(check_id, point)`` cover (each point one target; the
    newest point of a target counts) and what to do next; ``marks`` are the session's
    end-stop marks (:func:`anchor`)."""
    kind = params.position_sensor.kind
    h = params.cylinder.half_stroke_m
    tg = targets(kind)
    marks = dict(marks or {})
    # an end stop's encoder reading gives the others' absolute positions
    ref = None
    for side, e in marks.items():
        ref = side * h - e
    for _, p in points:
        if p.end_stop in (-1, 1):
            ref = p.end_stop * h - p.stop_reading_m
    done: dict[int, tuple[str, float]] = {}
    outer = {-1: 0, 1: len(tg) - 1}  # the targets run from the − end to the + end
    for cid, p in points:
        # a point declared at an end stop is there (an absolute sensor's is its band's end);
        # one anchored at a mark is where the mark says
        if p.end_stop in (-1, 1):
            pos = p.end_stop * h + (p.encoder_m - p.stop_reading_m)
        else:
            pos = _position(p, params, ref)
        for i, t in enumerate(tg):
            if t.end_stop:
                if p.end_stop == t.end_stop:
                    done[i] = (cid, pos)
            elif p.end_stop == 0 and t.lo * h <= pos <= t.hi * h:
                done[i] = (cid, pos)
            elif p.end_stop and i == outer[p.end_stop]:
                done[i] = (cid, pos)  # an absolute sensor's check at a stop: its end's point
    steps = tuple(
        StepStatus(t, done[i][0] if i in done else None, done[i][1] if i in done else None)
        for i, t in enumerate(tg)
    )
    todo = [s for s in steps if s.check_id is None]
    action = "point"
    if not todo:
        nxt = "all points collected: the calibration is fitted"
    elif kind == "incremental" and todo[0].target.end_stop and todo[0].target.end_stop not in marks:
        sign = "−" if todo[0].target.end_stop < 0 else "+"
        nxt = (f"move the piston against its {sign} end stop and mark it there (the service "
               "reads the encoder; no check runs)")
        action = "mark"
    else:
        nxt = (f"{todo[0].target.instruction}, then run a "
               f"{'homing' if kind == 'incremental' else 'self-check'} there")
    return Plan(kind, steps, len(points), not todo, nxt, action, tuple(sorted(marks)))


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
        return False, "an encoder's calibration needs an end stop (a check there, or a mark)"
    # every point but a check at an end stop itself (an anchored one is inside the stroke)
    inside = [p for p in points if p.end_stop == 0 or p.stop_encoder_m is not None]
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


def calibrated_position(cal: Calibration, params: ActuatorParams, p: CalibrationPoint) -> float:
    r"""Where ``cal`` places a check with this raw volume ratio and these valve operating
    points, m: the inverse of the fit's model,

    .. math:: \frac{V_{P0}+δ_P+S\,y}{V_{N0}+δ_N-S\,y} = \hat\rho\,(1+r)\,
              e^{β_P φ_P(Q_P) - β_N φ_N(Q_N)}

    (``calibrate_full``; eq. 6). What a calibrated check reports, less the thermal
    re-evaluation at the new volumes (within a few µm): used to try plans offline."""
    c = params.cylinder
    lr, _ = point_log_ratio(p, c)
    fp = phi(p.q_p_kg_s, cal.qc_p) if p.q_p_kg_s is not None else 0.0
    fn = phi(p.q_n_kg_s, cal.qc_n) if p.q_n_kg_s is not None else 0.0
    e = math.exp(lr + math.log1p(cal.ratio_error) + cal.beta_p * fp - cal.beta_n * fn)
    vp0, vn0 = c.v_p0 + cal.delta_p_m3, c.v_n0 + cal.delta_n_m3
    return (e * vn0 - vp0) / (c.piston_area_m2 * (1.0 + e))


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
