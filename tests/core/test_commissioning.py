"""The commissioning plan and the self-calibration's pure core (:mod:`service.core.commissioning`)
on checks run in-process on the simulated plant with a known valve-pair gain error.

The plant's valves are off their tables by +3 % (P) and −3 % (N): a ratio error of
1.03/0.97 − 1 ≈ 6.2 %, which biases an uncalibrated estimate by ~0.7 mm mid-stroke. The
commissioning points are checks at the plan's targets; the truth is ``link.true_y``.
"""

from __future__ import annotations

import math
from dataclasses import replace
from datetime import UTC, datetime
from typing import Any, Literal

import pytest

from plant_adapter.sim.characterise import describe
from plant_adapter.sim.config import reference_bench
from plant_adapter.sim.inprocess import SimLink
from service.core.calibration import CalibrationPoint, apply_calibration
from service.core.commissioning import (
    L_MIN_PER_KG_S,
    MAX_CALIBRATION_M,
    acceptable,
    anchor,
    calibrated_position,
    contribution,
    disagreement,
    drifted,
    fit,
    plan,
    point_from_result,
    targets,
)
from service.core.params import actuator_from_description
from service.core.presets import project_config
from service.core.results import CheckResult
from service.runner import run_check

GAIN_P, GAIN_N = 0.03, -0.03
TRUE_R = (1 + GAIN_P) / (1 + GAIN_N) - 1.0  # ≈ 0.0619
OFFSET = 4.321e-3  # the incremental encoder's power-up offset: absolute = value + offset


def _plant(kind: str, gp: float = GAIN_P, gn: float = GAIN_N):  # type: ignore[no-untyped-def]
    cfg = reference_bench().with_valve_gain_errors(p=gp, n=gn)
    if kind == "incremental":
        return cfg.with_changes(
            sensors__position_kind="incremental", sensors__incremental_offset_m=OFFSET
        )
    return cfg.with_changes(sensors__position_kind="absolute")


def _check(cfg, y0: float, seed: int, params=None, config=None):  # type: ignore[no-untyped-def]
    """One check on the sim: its result object (as the service stores it) and the link."""
    link = SimLink(cfg, y0=y0, seed=seed)
    kind: Literal["homing", "self_check"] = (
        "homing" if cfg.sensors.position_kind == "incremental" else "self_check"
    )
    rep = run_check(link, config or project_config(), kind, f"c{seed}", params=params)
    now = datetime.now(UTC)
    res = CheckResult.from_report(rep, now, now, calibrated=config is not None).to_json()
    assert res["outcome"] == "ok", res["reason"]
    return res, link


class Commissioned:
    """The plan's four checks on one plant, and the fit from them."""

    def __init__(self, kind: str) -> None:
        self.kind = kind
        self.cfg = _plant(kind)
        self.params = actuator_from_description(describe(self.cfg))
        h = self.params.cylinder.half_stroke_m
        self.h = h
        self.points: list[tuple[str, CalibrationPoint]] = []
        # an encoder's end stops are marked first: the encoder against each (y − OFFSET)
        self.marks = {side: side * h - OFFSET for side in (-1, 1)} if kind == "incremental" else {}
        for i, t in enumerate(targets(kind)):
            res, _ = _check(self.cfg, 0.5 * (t.lo + t.hi) * h, seed=10 + i)
            p = point_from_result(res)
            assert p is not None
            p = anchor(p, self.params, self.marks, [q.end_stop for _, q in self.points])
            assert p.end_stop == t.end_stop  # the outer two anchored at their marks
            self.points.append((f"c{i}", p))
        self.cal = fit(self.params, [p for _, p in self.points])


@pytest.fixture(scope="module")
def absolute() -> Commissioned:
    return Commissioned("absolute")


@pytest.fixture(scope="module")
def incremental() -> Commissioned:
    return Commissioned("incremental")


# ------------------------------------------------------------------- the plan
def test_targets_of_each_sensor_kind() -> None:
    abs_t = targets("absolute")
    assert [(t.lo, t.hi, t.end_stop) for t in abs_t] == [
        (-0.92, -0.82, 0), (-0.5, -0.3, 0), (0.3, 0.5, 0), (0.82, 0.92, 0)
    ]  # fmt: skip
    inc_t = targets("incremental")
    assert [(t.lo, t.hi, t.end_stop) for t in inc_t] == [
        (-0.92, -0.82, -1), (-0.5, -0.3, 0), (0.3, 0.5, 0), (0.82, 0.92, 1)
    ]  # fmt: skip
    assert "end stop" in inc_t[0].instruction and "end stop" in inc_t[3].instruction


def _pt(encoder_m: float, end_stop: int = 0, y_hat_m: float | None = None) -> CalibrationPoint:
    return CalibrationPoint(
        y_hat_m if y_hat_m is not None else encoder_m, 1e-4, encoder_m, end_stop=end_stop
    )


def test_plan_progress_and_next_step_of_an_absolute_sensor(absolute: Commissioned) -> None:
    params, h = absolute.params, absolute.h  # h = 25 mm
    pl = plan(params, [])
    assert pl.sensor_kind == "absolute" and pl.points == 0 and not pl.complete
    assert pl.next_instruction == (
        "move the piston to 82–92 % of the − half-stroke, then run a self-check there"
    )
    # −21.75 mm is −0.87 h: the − end; 0 is no target; +10 mm (0.4 h) is + middle
    pts = [("a", _pt(-0.87 * h)), ("b", _pt(0.0)), ("c", _pt(0.4 * h))]
    pl = plan(params, pts)
    done = {s.target.name: (s.check_id, s.position_m) for s in pl.steps if s.check_id}
    assert done == {"− end": ("a", pytest.approx(-0.02175)), "+ middle": ("c", pytest.approx(0.01))}
    assert pl.points == 3 and not pl.complete
    assert pl.next_instruction.startswith("move the piston to 30–50 % of the − half-stroke")
    # the newest point of a target counts; at 95 % a point is in no band
    pts += [("d", _pt(-0.45 * h)), ("e", _pt(0.87 * h)), ("f", _pt(-0.9 * h)), ("g", _pt(0.95 * h))]
    pl = plan(params, pts)
    assert [s.check_id for s in pl.steps] == ["f", "d", "c", "e"]
    assert pl.complete and pl.next_instruction == "all points collected: the calibration is fitted"
    d = pl.to_dict()
    assert d["complete"] and d["points"] == 7 and d["steps"][0]["range"] == [-0.92, -0.82]
    assert [s["done"] for s in d["steps"]] == [True] * 4


def test_an_absolute_sensors_end_stop_point_counts_for_its_end(absolute: Commissioned) -> None:
    """A person may say the piston rests on the end stop (``at=end_stop_minus``) of an
    absolute actuator too: that point is the − end of the plan, at −half-stroke."""
    params, h = absolute.params, absolute.h
    pl = plan(params, [("s", _pt(-h - 2e-5, end_stop=-1)), ("t", _pt(h + 2e-5, end_stop=1))])
    by = {s.target.name: s for s in pl.steps}
    assert by["− end"].check_id == "s" and by["− end"].position_m == pytest.approx(-h)
    assert by["+ end"].check_id == "t" and by["+ end"].position_m == pytest.approx(h)


def test_plan_of_an_encoder_marks_its_end_stops_and_anchors_its_outer_checks(
    incremental: Commissioned,
) -> None:
    params, h = incremental.params, incremental.h
    off = 3e-3  # encoder = absolute − off
    # before any mark the (uncalibrated) estimate places a point: −0.45 h
    mid = _pt(-0.45 * h - off - 0.3 * h, y_hat_m=-0.45 * h)
    pl = plan(params, [("m", mid)])
    assert pl.steps[1].check_id == "m" and pl.steps[1].position_m == pytest.approx(-0.45 * h)
    assert pl.next_action == "mark" and pl.next_instruction == (
        "move the piston against its − end stop and mark it there (the service reads the "
        "encoder; no check runs)"
    )
    # a mark places the points by the encoder (the estimate no longer counts) ...
    marks = {-1: -h - off}
    pl = plan(params, [("m", mid)], marks)
    assert pl.steps[1].check_id is None  # by its encoder it is at −0.75 h
    assert pl.next_action == "point" and pl.marks == (-1,)
    assert pl.next_instruction.startswith("move the piston to 82–92 % of the − half-stroke")
    # ... and anchors a check in its band, once
    near = _pt(-0.87 * h - off)
    a = anchor(near, params, marks)
    assert a.end_stop == -1 and a.stop_encoder_m == -h - off
    assert anchor(near, params, marks, taken=[-1]) == near  # the stop has its point already
    assert anchor(_pt(-0.8 * h - off), params, marks) == _pt(-0.8 * h - off)  # off the band
    assert anchor(_pt(-0.95 * h - off), params, marks) == _pt(-0.95 * h - off)  # too near
    assert anchor(near, params, {}) == near and anchor(near, absolute_params(), marks) == near
    plus = _pt(0.45 * h - off, y_hat_m=0.0)  # the estimate says 0; the encoder says +0.45 h
    pl = plan(params, [("m", mid), ("s", a), ("p", plus)], marks)
    by = {s.target.name: s for s in pl.steps}
    assert by["− end"].check_id == "s" and by["− end"].position_m == pytest.approx(-0.87 * h)
    assert by["+ middle"].check_id == "p" and by["+ middle"].position_m == pytest.approx(0.45 * h)
    assert by["− middle"].check_id is None and by["+ end"].check_id is None
    assert pl.next_instruction.startswith("move the piston to 30–50 % of the − half-stroke")
    assert plan(params, [("s", a)], marks).to_dict()["marks"] == [-1]
    # a check at the stop itself (the earlier plan) still serves as its band's point
    at_stop = _pt(h - off, end_stop=1)
    pl = plan(params, [("t", at_stop)])
    assert pl.steps[3].check_id == "t" and pl.steps[3].position_m == pytest.approx(h)


def absolute_params():  # type: ignore[no-untyped-def]
    return actuator_from_description(describe(_plant("absolute")))


# ------------------------------------------------------------- point_from_result
def _ok_result(**over: Any) -> dict[str, Any]:
    r: dict[str, Any] = {
        "outcome": "ok",
        "y_hat_m": -0.0101,
        "uncertainty_m": 1.2e-3,
        "sensor_value_m": -0.0098,
        "leak_p_l_min": 0.6,
        "leak_n_l_min": -0.3,
        "budget": {
            "volume_ratio_raw": 0.47,
            "sigma_fit_m": 6e-5,
            "flow_amplitude_p_kg_s": 1.6e-3,
            "flow_amplitude_n_kg_s": 3.4e-3,
        },
    }
    r.update(over)
    return r


def test_point_from_an_ok_result() -> None:
    p = point_from_result(_ok_result(), end_stop=1)
    assert p == CalibrationPoint(
        y_hat_m=-0.0101, u95_m=1.2e-3, encoder_m=-0.0098, end_stop=1, sigma_m=6e-5,
        volume_ratio=0.47, leak_p_kg_s=pytest.approx(0.6 / L_MIN_PER_KG_S),
        leak_n_kg_s=pytest.approx(-0.3 / L_MIN_PER_KG_S), q_p_kg_s=1.6e-3, q_n_kg_s=3.4e-3,
    )  # fmt: skip
    assert 0.6 / L_MIN_PER_KG_S == pytest.approx(1.185e-5)  # 0.6 l/min ANR in kg/s
    # a leak measured against a baseline is not a raw apparent leak
    p = point_from_result(_ok_result(leakage={"baseline": True}))
    assert p is not None and p.leak_p_kg_s is None and p.leak_n_kg_s is None
    # no σ of its own: the fit falls back on the interval
    b = dict(_ok_result()["budget"])
    del b["sigma_fit_m"]
    p = point_from_result(_ok_result(budget=b))
    assert p is not None and p.sigma_m is None and p.volume_ratio == 0.47


@pytest.mark.parametrize(
    "over",
    [
        {"outcome": "fault"},
        {"outcome": "aborted"},
        {"y_hat_m": None},
        {"uncertainty_m": float("nan")},
        {"sensor_value_m": None},
        {"sensor_value_m": True},  # a bool is not a number
        {"budget": None},
        {"budget": {"sigma_fit_m": 6e-5}},  # no raw volume ratio
        {"budget": {"volume_ratio_raw": 0.0}},
        {"budget": {"volume_ratio_raw": -1.0}},
        {"budget": {"volume_ratio_raw": "0.5"}},
    ],
)
def test_point_from_result_refuses_what_cannot_serve(over: dict[str, Any]) -> None:
    assert point_from_result(_ok_result(**over)) is None


def test_point_from_a_simulated_check(absolute: Commissioned) -> None:
    _, p = absolute.points[1]  # − middle: −10 mm (the band's middle, −0.4 h)
    assert p.encoder_m == pytest.approx(-0.01)
    assert p.volume_ratio is not None and 0.3 < p.volume_ratio < 0.7
    assert p.sigma_m is not None and 1e-5 < p.sigma_m < 2e-4
    assert p.q_p_kg_s is not None and p.q_n_kg_s is not None and p.q_n_kg_s > p.q_p_kg_s


# ------------------------------------------------------ the fit from the plan
def _fresh(c: Commissioned, y0: float, seed: int) -> tuple[float, float, float, float, Any]:
    """A check elsewhere, uncalibrated and calibrated: (raw error, raw u95, calibrated
    error, calibrated u95, calibrated result)."""
    raw, link = _check(c.cfg, y0, seed)
    pc, cc = apply_calibration(c.params, project_config(), c.cal)
    fixed, link2 = _check(c.cfg, y0, seed, params=pc, config=cc)
    assert link.true_y == link2.true_y
    return (
        raw["y_hat_m"] - link.true_y, raw["uncertainty_m"],
        fixed["y_hat_m"] - link2.true_y, fixed["uncertainty_m"], (raw, fixed),
    )  # fmt: skip


def test_the_absolute_plan_fits_the_valve_ratio_and_removes_its_bias(
    absolute: Commissioned,
) -> None:
    c = absolute
    cal, pts = c.cal, [p for _, p in c.points]
    assert plan(c.params, c.points).complete
    assert cal.model == "full" and cal.points == 4 and cal.end_stops == 0
    assert abs(cal.ratio_error - TRUE_R) < 2.0 * cal.sigma_ratio, (cal.ratio_error, TRUE_R)
    assert 0.005 < cal.sigma_ratio < 0.03
    assert abs(cal.offset_m) < 3 * cal.sigma_offset_m + 1e-6  # trusted sensor: prior o = 0
    ok, why = acceptable(cal, c.params, pts)
    assert ok and why == ""
    contribs = [contribution(cal, c.params, p) for p in pts]
    assert all(2e-5 < u < MAX_CALIBRATION_M for u in contribs), contribs
    assert max(disagreement(cal, c.params, p) for p in pts) < 1.0  # its own points agree

    err_raw, u_raw, err_cal, u_cal, (raw, fixed) = _fresh(c, -0.3 * c.h, seed=99)
    assert abs(err_raw) > 0.5e-3  # the ±3 % pair really biases the estimate
    assert abs(err_raw) < u_raw  # and the uncalibrated interval covers it
    assert abs(err_cal) < 0.1e-3 and abs(err_cal) < 0.25 * abs(err_raw)
    assert abs(err_cal) < u_cal < u_raw  # calibrated: smaller, and still honest
    # the check's budget carries the calibration's contribution as contribution() has it
    fresh = point_from_result(raw)
    assert fresh is not None
    assert fixed["budget"]["calibration_m"] == pytest.approx(
        contribution(cal, c.params, fresh), rel=0.02
    )
    # the raw ratio of a calibrated check is still raw: it agrees with the calibration
    again = point_from_result(fixed)
    assert again is not None and again.volume_ratio == pytest.approx(fresh.volume_ratio, rel=1e-3)
    assert disagreement(cal, c.params, again) < 1.0
    # the calibration placing the uncalibrated check offline is the calibrated check's ŷ
    y_off = calibrated_position(cal, c.params, fresh)
    assert y_off == pytest.approx(fixed["y_hat_m"], abs=5e-6)
    # and it inverts the model that disagreement() measures against
    assert disagreement(cal, c.params, replace(fresh, encoder_m=y_off - cal.offset_m)) < 1e-6


def test_the_encoder_plan_fits_the_offset_from_its_end_stops(incremental: Commissioned) -> None:
    c = incremental
    cal, pts = c.cal, [p for _, p in c.points]
    pl = plan(c.params, c.points)
    assert pl.complete
    assert [s.position_m for s in pl.steps][::3] == pytest.approx([-0.87 * c.h, 0.87 * c.h])
    assert cal.end_stops == 2 and cal.points == 4
    assert abs(cal.ratio_error - TRUE_R) < 2.0 * cal.sigma_ratio
    assert abs(cal.offset_m - OFFSET) < max(3 * cal.sigma_offset_m, 0.1e-3), cal.offset_m
    assert acceptable(cal, c.params, pts) == (True, "")
    err_raw, _, err_cal, u_cal, _ = _fresh(c, 0.25 * c.h, seed=77)
    assert abs(err_raw) > 0.3e-3
    assert abs(err_cal) < 0.1e-3 and abs(err_cal) < 0.25 * abs(err_raw) and abs(err_cal) < u_cal


def test_acceptable_refuses_what_would_not_serve(
    absolute: Commissioned, incremental: Commissioned
) -> None:
    # an encoder's fit without an end stop: its offset and dead volumes are not separable
    inside = [p for _, p in incremental.points if p.end_stop == 0]
    cal = fit(incremental.params, inside)
    ok, why = acceptable(cal, incremental.params, inside)
    assert not ok and why == "an encoder's calibration needs an end stop (a check there, or a mark)"
    # two points close together: the calibration would add too much to a check
    c = absolute
    close = [p for _, p in c.points[1:3]]
    squeezed = [replace(p, sigma_m=8 * (p.sigma_m or 0.0)) for p in close]
    cal2 = fit(c.params, squeezed)
    u = sorted(contribution(cal2, c.params, p) for p in squeezed)[1]
    assert u > MAX_CALIBRATION_M
    ok, why = acceptable(cal2, c.params, squeezed)
    assert not ok and f"{u * 1e3:.3f} mm (1 σ)" in why and "further apart" in why
    # a point that disagrees with the fit: its ratio 10 % off
    pts = [p for _, p in c.points]
    bad = replace(pts[1], volume_ratio=(pts[1].volume_ratio or 0.0) * 1.10)
    z = disagreement(c.cal, c.params, bad)
    assert z > 4.0
    ok, why = acceptable(c.cal, c.params, [*pts, bad])
    assert not ok and why == f"a point disagrees with the fit by {z:.1f} σ: check it again"


def test_a_changed_valve_disagrees_and_a_refit_says_it_drifted(absolute: Commissioned) -> None:
    """The same actuator after its P valve lost 8 % of its flow: its checks disagree with
    the calibration; a re-fit from them moved the ratio beyond the combined σ."""
    c = absolute
    worn = _plant("absolute", gp=GAIN_P - 0.08)
    new_pts = []
    for i, t in enumerate(targets("absolute")):
        res, _ = _check(worn, 0.5 * (t.lo + t.hi) * c.h, seed=40 + i)
        p = point_from_result(res)
        assert p is not None
        new_pts.append(p)
    zs = [disagreement(c.cal, c.params, p) for p in new_pts]
    # the inner points by far; the outer ones, within a tenth of the half-stroke of the
    # ends where ŷ is least sensitive to the ratio (measured 2.8-2.9 σ), still beyond 2.5 σ
    assert min(zs[1], zs[2]) > 10.0 and min(zs) > 2.5, zs
    refit = fit(c.params, new_pts)
    true_new = (1 + GAIN_P - 0.08) / (1 + GAIN_N) - 1.0  # ≈ −0.021
    assert abs(refit.ratio_error - true_new) < 2.0 * refit.sigma_ratio
    why = drifted(c.cal, refit)
    dr = refit.ratio_error - c.cal.ratio_error
    sr = math.hypot(refit.sigma_ratio, c.cal.sigma_ratio)
    assert why == f"the valve ratio moved by {dr:+.2%} (±{sr:.2%})"
    assert drifted(c.cal, c.cal) == ""
