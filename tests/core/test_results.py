"""Typed results: a real check's report → :class:`CheckResult` → JSON → back, and Health."""

from __future__ import annotations

import json
import math
from dataclasses import fields, replace
from datetime import UTC, datetime, timedelta, timezone

import pytest

from plant_adapter.sim.config import reference_bench
from plant_adapter.sim.inprocess import SimLink
from service.core.check import CheckReport
from service.core.presets import project_config
from service.core.results import HEALTH_NAMES, CheckResult, Health, iso_utc
from service.core.types import Outcome
from service.runner import run_check

OFFSET = 0.0042  # the encoder's power-up offset
Y_TRUE = -0.006
T0 = datetime(2026, 12, 15, 8, 0, 0, 123456, tzinfo=UTC)


@pytest.fixture(scope="module")
def homing() -> tuple[CheckReport, float]:
    cfg = reference_bench()
    cfg = replace(cfg, sensors=replace(cfg.sensors, incremental_offset_m=OFFSET))
    link = SimLink(cfg, y0=Y_TRUE, seed=3)
    report = run_check(link, project_config(), "homing", "res-1")
    return report, link.true_y


def test_the_result_of_a_real_homing_carries_what_it_found(
    homing: tuple[CheckReport, float],
) -> None:
    report, true_y = homing
    r = CheckResult.from_report(
        report, T0, T0 + timedelta(seconds=3), service="svc-1", calibration_version=None
    )
    assert r.ok and r.outcome is Outcome.OK and r.kind == "homing"
    assert r.y_hat_m is not None and r.uncertainty_m is not None and r.offset_m is not None
    assert abs(r.y_hat_m - true_y) <= r.uncertainty_m  # within its 95 % interval
    assert abs(r.offset_m - OFFSET) <= 0.3e-3
    assert r.sensor_value_m == pytest.approx(true_y - OFFSET, abs=2e-6)
    assert r.residual_m is None  # homing: an offset, never a residual
    assert r.started_at == "2026-12-15T08:00:00.123Z" and r.ended_at == "2026-12-15T08:00:03.123Z"
    assert r.service == "svc-1" and not r.calibrated and not r.refused
    assert r.restore["kind"] == "controlled" and r.restore["completed"] is True
    assert r.f0_n is not None and r.margin_n is not None and r.margin_n > 0
    assert r.counters == report.counters and r.counters["samples"] > 1000


def test_to_json_from_json_round_trip(homing: tuple[CheckReport, float]) -> None:
    report, _ = homing
    r = CheckResult.from_report(
        report,
        T0,
        T0 + timedelta(seconds=3),
        service="svc-1",
        calibrated=True,
        calibration_version=4,
        dropped={"plant/a/pressure|not UTF-8 JSON": 2},
    )
    d = r.to_json()
    # PROTOCOL.md's fields, then the extensions, all JSON-ready
    for key in (
        "check_id", "aid", "kind", "outcome", "reason", "y_hat_m", "uncertainty_m",
        "sensor_kind", "sensor_value_m", "offset_m", "residual_m", "max_abs_force_n",
        "max_displacement_m", "duration_s", "started_at", "ended_at",
    ):  # fmt: skip
        assert key in d, key
    assert d["outcome"] == "ok" and isinstance(d["counters"], dict)
    text = json.dumps(d, allow_nan=False)
    back = CheckResult.from_json(json.loads(text))
    assert back == r
    assert [f.name for f in fields(back)] == list(d)
    # unknown fields are ignored (a newer instance), missing extensions defaulted
    assert CheckResult.from_json({**d, "future_field": [1, 2]}) == r
    minimal = {k: d[k] for k in ("check_id", "aid", "kind", "outcome")}
    m = CheckResult.from_json(minimal)
    assert m.y_hat_m is None and m.counters == {} and m.sensor_kind == "?" and not m.refused


def test_non_finite_numbers_become_none_and_homing_never_has_a_residual() -> None:
    rep = CheckReport.aborted("c", "a", "homing", "incremental", "no window")
    rep = replace(rep, y_hat_m=math.nan, uncertainty_m=math.inf, residual_m=1e-3,
                  restore={"kind": "immediate", "p_t_error_pa": math.nan})  # fmt: skip
    r = CheckResult.from_report(rep, T0, T0)
    assert r.y_hat_m is None and r.uncertainty_m is None and r.residual_m is None
    assert r.refused and r.outcome is Outcome.ABORTED and r.reason == "no window"
    assert r.restore == {"kind": "immediate", "p_t_error_pa": None}
    json.dumps(r.to_json(), allow_nan=False)  # nothing non-finite is left
    absolute = replace(rep, kind="self_check", sensor_kind="absolute", offset_m=1e-3)
    s = CheckResult.from_report(absolute, T0, T0)
    assert s.offset_m is None and s.residual_m == 1e-3


@pytest.mark.parametrize(
    "bad",
    [
        {"aid": "a", "kind": "homing", "outcome": "ok"},  # no check_id
        {"check_id": "c", "aid": "a", "kind": "homing", "outcome": "maybe"},
        {"check_id": "c", "aid": "a", "kind": "calibrate", "outcome": "ok"},
        {"check_id": "c", "aid": "a", "kind": "homing"},
    ],
)
def test_from_json_refuses_what_is_not_a_result(bad: dict[str, object]) -> None:
    with pytest.raises(ValueError):
        CheckResult.from_json(bad)


def test_health_payload_and_iso_times() -> None:
    assert HEALTH_NAMES == (
        "NORMAL", "FAILURE", "CHECK_FUNCTION", "OFF_SPEC", "MAINTENANCE_REQUIRED"
    )  # fmt: skip
    h = Health("FAILURE", "self-check fault: residual", "c-1")
    assert h.to_json("press-7", T0) == {
        "status": "FAILURE",
        "reason": "self-check fault: residual",
        "check_id": "c-1",
        "aid": "press-7",
        "time": "2026-12-15T08:00:00.123Z",
    }
    cet = datetime(2026, 12, 15, 10, 0, tzinfo=timezone(timedelta(hours=1)))
    assert iso_utc(cet) == "2026-12-15T09:00:00.000Z"
