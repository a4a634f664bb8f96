"""Multi-point calibration identifies an injected valve ratio error and removes its bias."""

from __future__ import annotations

import pytest

from plant_adapter.sim.characterise import describe
from plant_adapter.sim.config import reference_bench
from plant_adapter.sim.inprocess import SimLink
from service.core.calibration import (
    CalibrationPoint,
    apply_calibration,
    calibrate,
    calibrate_absolute,
)
from service.core.errors import ParameterError
from service.core.params import actuator_from_description
from service.core.presets import project_config
from service.core.types import Outcome
from service.runner import run_check

OFFSET = 4.321e-3  # the incremental encoder's power-up offset: absolute = value + offset


def _plant(gp: float, gn: float):  # type: ignore[no-untyped-def]
    cfg = reference_bench().with_valve_gain_errors(p=gp, n=gn)
    return cfg.with_changes(
        sensors__position_kind="incremental", sensors__incremental_offset_m=OFFSET
    )


def _check(cfg, y0: float, seed: int, params=None, config=None):  # type: ignore[no-untyped-def]
    link = SimLink(cfg, y0=y0, seed=seed)
    rep = run_check(link, config or project_config(), "homing", "cal", params=params)
    assert rep.outcome is Outcome.OK, rep.reason
    assert rep.y_hat_m is not None and rep.uncertainty_m is not None
    assert rep.sensor_value_m is not None
    return rep, link


def test_three_point_calibration_removes_a_differential_valve_error() -> None:
    cfg = _plant(0.03, -0.03)
    points = []
    for k, y0 in enumerate((-0.019, 0.001, 0.019)):
        rep, _ = _check(cfg, y0, seed=100 + k)
        sd = rep.budget["sigma_fit_m"]  # the check's own σ (its interval holds the bias too)
        points.append(
            CalibrationPoint(rep.y_hat_m, rep.uncertainty_m, rep.sensor_value_m, sigma_m=sd)
        )
    params = actuator_from_description(describe(cfg))
    cal = calibrate(points, params.cylinder)
    true_r = 1.03 / 0.97 - 1.0
    assert cal.ratio_error == pytest.approx(true_r, abs=0.01)
    assert abs(cal.offset_m - OFFSET) < 0.3e-3  # homing comes out of the fit as well
    p_cal, c_cal = apply_calibration(params, project_config(), cal)
    # a fresh check elsewhere, uncalibrated vs calibrated
    raw, link = _check(cfg, -0.009, seed=200)
    fixed, link2 = _check(cfg, -0.009, seed=200, params=p_cal, config=c_cal)
    err_raw = abs(raw.y_hat_m - link.true_y)  # type: ignore[operator]
    err_cal = abs(fixed.y_hat_m - link2.true_y)  # type: ignore[operator]
    assert err_raw > 0.5e-3  # the ±3 % pair really biases the estimate
    assert err_cal < 0.15e-3
    assert err_cal < 0.25 * err_raw


def test_close_points_are_refused() -> None:
    cfg = _plant(0.0, 0.0)
    params = actuator_from_description(describe(cfg))
    pts = [CalibrationPoint(y, 1e-4, y - OFFSET) for y in (0.0, 0.0005)]
    with pytest.raises(ParameterError, match="ill-conditioned|too uncertain"):
        calibrate(pts, params.cylinder)
    with pytest.raises(ParameterError, match="two or more"):
        calibrate(pts[:1], params.cylinder)


def test_absolute_reference_point() -> None:
    cfg = _plant(0.02, -0.02)
    rep, link = _check(cfg, 0.007, seed=300)
    params = actuator_from_description(describe(cfg))
    cal = calibrate_absolute(
        CalibrationPoint(rep.y_hat_m, rep.uncertainty_m, link.true_y),
        params.cylinder,  # type: ignore[arg-type]
    )
    assert cal.ratio_error == pytest.approx(1.02 / 0.98 - 1.0, abs=0.01)


def test_calibration_record_round_trip_and_validation() -> None:
    from dataclasses import asdict

    from service.core.calibration import Calibration, calibration_from_dict

    cal = Calibration(0.02, 1e-6, 3e-3, 1e-3, 1e-7, 1e-4, 3, 40.0, 1e-6)
    assert calibration_from_dict(asdict(cal)) == cal
    bad = asdict(cal)
    bad["ratio_error"] = float("nan")
    with pytest.raises(ParameterError, match="finite"):
        calibration_from_dict(bad)
    del bad["offset_m"]
    with pytest.raises(ParameterError, match="lacks"):
        calibration_from_dict(bad)


def test_leak_baseline_leaves_out_a_chamber_near_neutral() -> None:
    """A chamber whose valve worked near neutral (φ(Q) above NEAR_NEUTRAL_PHI) does not pull
    the baseline: a line a_i + b·V_i through the others, with their own spread."""
    from service.core.calibration import NEAR_NEUTRAL_PHI, _leak_baseline

    cyl = actuator_from_description(describe(reference_bench())).cylinder
    s = cyl.piston_area_m2
    qc = 1.6e-4
    a_p, a_n, b = 1.0e-5, -0.5e-5, 0.02  # kg/s, kg/s, kg/s per m³

    def pt(y: float, kink: float = 0.0) -> CalibrationPoint:
        vp, vn = cyl.v_p0 + s * y, cyl.v_n0 - s * y
        # flow amplitudes ∝ the chamber's volume: the small chamber's valve nears neutral
        qp, qn = 2e-3 * vp / (vp + vn) * 2, 2e-3 * vn / (vp + vn) * 2
        near = qc / (qp + qc) > NEAR_NEUTRAL_PHI
        return CalibrationPoint(
            y, 1e-4, y, leak_p_kg_s=a_p + b * vp + (kink if near else 0.0),
            leak_n_kg_s=a_n + b * vn, q_p_kg_s=qp, q_n_kg_s=qn,
        )  # fmt: skip

    ys = (-0.0245, -0.01, 0.01, 0.02)
    pts = [pt(y, kink=4e-5) for y in ys]
    qs = [p.q_p_kg_s for p in pts]
    near = [q is not None and qc / (q + qc) > NEAR_NEUTRAL_PHI for q in qs]
    assert near == [True, False, False, False]  # the − end: valve P near neutral
    bp, bn, sd, slope = _leak_baseline(pts, cyl, (qc, qc))
    assert bp == pytest.approx(a_p, abs=1e-9) and bn == pytest.approx(a_n, abs=1e-9)
    assert slope == pytest.approx(b, rel=1e-6)
    floor = 0.05 / 60.0e3 * 1.185 * (1.0 + 3.0 / 7.0) ** 0.5  # 0.05 l/min, 7 values
    assert sd is not None and sd == pytest.approx(floor, rel=0.05)  # the kink is not in it
    # without the valves' Q_c every value counts, and the kink shows in the spread
    bp0, _, sd0, _ = _leak_baseline(pts, cyl)
    assert sd0 is not None and sd0 > 5.0 * sd and bp0 != pytest.approx(a_p, abs=1e-7)
