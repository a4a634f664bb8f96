"""The NE 107 health policy (``service.engine.health``), rule by rule, as pure functions."""

from __future__ import annotations

from dataclasses import replace

import pytest

from service.core.results import CheckResult, Health
from service.core.types import Outcome
from service.engine.health import (
    INITIAL,
    HealthPolicy,
    after_check,
    after_description,
    running,
)

POLICY = HealthPolicy(maintenance_after_aborts=3)


def result(
    outcome: str = "ok",
    reason: str = "",
    kind: str = "homing",
    check_id: str = "c-1",
    **changes: object,
) -> CheckResult:
    homing = kind == "homing"
    r = CheckResult(
        check_id=check_id,
        aid="press-7",
        kind="homing" if homing else "self_check",
        outcome=Outcome(outcome),
        reason=reason,
        y_hat_m=-0.00993,
        uncertainty_m=1.95e-4,
        sensor_kind="incremental" if homing else "absolute",
        sensor_value_m=-0.0173,
        offset_m=0.00737 if homing and outcome == "ok" else None,
        residual_m=None if homing else 1.2e-5,
        max_abs_force_n=30.0,
        max_displacement_m=0.0,
        duration_s=3.0,
        started_at="2026-12-15T08:00:00.000Z",
        ended_at="2026-12-15T08:00:03.000Z",
    )
    return replace(r, **changes) if changes else r  # type: ignore[arg-type]


def check(
    before: Health, r: CheckResult, n: int = 0, drove: bool = True, interrupted: bool = False,
    policy: HealthPolicy = POLICY,
) -> tuple[Health, int]:  # fmt: skip
    return after_check(before, r, n, drove=drove, interrupted=interrupted, policy=policy)


def test_a_discovered_actuator_is_normal_and_not_checked_yet() -> None:
    assert INITIAL == Health("NORMAL", "discovered; not checked yet", None)
    assert HealthPolicy().maintenance_after_aborts == 3


@pytest.mark.parametrize(("kind", "label"), [("homing", "homing"), ("self_check", "self-check")])
def test_a_check_driving_the_valves_is_check_function(kind: str, label: str) -> None:
    h = running(kind, "c-9")
    assert h.status == "CHECK_FUNCTION" and h.check_id == "c-9"
    assert h.reason == f"{label} running: the check drives the valves"


def test_a_successful_homing_is_normal_with_its_offset() -> None:
    h, n = check(Health("FAILURE", "self-check fault: x", "c-0"), result(), n=2)
    assert h == Health("NORMAL", "homed: offset +7.370 mm ± 0.195 mm", "c-1")
    assert n == 0  # the run of aborts is broken
    h2, _ = check(INITIAL, result(uncertainty_m=None))
    assert h2.reason == "homed: offset +7.370 mm ± 0.000 mm"


def test_a_passed_self_check_is_normal_with_its_residual() -> None:
    h, n = check(INITIAL, result(kind="self_check", residual_m=-2.5e-4), n=1)
    assert h == Health("NORMAL", "self-check passed: residual -0.250 mm", "c-1") and n == 0
    h2, _ = check(INITIAL, result(kind="self_check", residual_m=None))
    assert h2.reason == "self-check passed: residual +0.000 mm"


def test_a_self_check_fault_is_failure() -> None:
    r = result("fault", "residual 2.1 mm beyond 0.5 mm", kind="self_check")
    h, n = check(INITIAL, r, n=2)
    assert h == Health("FAILURE", "self-check fault: residual 2.1 mm beyond 0.5 mm", "c-1")
    assert n == 0


def test_an_aborted_check_leaves_the_status_and_says_why() -> None:
    before = Health("NORMAL", "homed: offset +1.000 mm ± 0.100 mm", "c-0")
    h, n = check(before, result("aborted", "motion: 12 µm"))
    assert h.status == "NORMAL" and h.check_id == "c-0"  # it measured nothing
    assert h.reason == "homed: offset +1.000 mm ± 0.100 mm; last check aborted: motion: 12 µm"
    assert n == 1
    # a second abort replaces the first one's words instead of piling them up
    h2, n2 = check(h, result("aborted", "timeout", check_id="c-2"), n)
    assert h2.reason == "homed: offset +1.000 mm ± 0.100 mm; last check aborted: timeout"
    assert n2 == 2 and h2.check_id == "c-0"
    # a failure stays a failure when the next check aborts
    failed = Health("FAILURE", "self-check fault: residual", "c-3")
    h3, _ = check(failed, result("aborted", "window revoked by the plant"))
    assert h3.status == "FAILURE" and h3.check_id == "c-3"


def test_aborts_in_a_row_after_driving_the_valves_need_maintenance() -> None:
    h, n = INITIAL, 0
    statuses = []
    for i in range(4):
        h, n = check(h, result("aborted", f"force bound {i}", check_id=f"c-{i}"), n)
        statuses.append(h.status)
    assert statuses == ["NORMAL", "NORMAL", "MAINTENANCE_REQUIRED", "MAINTENANCE_REQUIRED"]
    assert n == 4 and h.check_id == "c-3"
    assert h.reason == "4 checks in a row aborted after driving the valves; last: force bound 3"
    # an ok check ends it
    ok, n = check(h, result(check_id="c-5"), n)
    assert ok.status == "NORMAL" and n == 0


def test_the_threshold_is_the_policys() -> None:
    h, n = check(INITIAL, result("aborted", "no convergence"), policy=HealthPolicy(1))
    assert h.status == "MAINTENANCE_REQUIRED" and n == 1
    assert h.reason.startswith("1 checks in a row aborted")


@pytest.mark.parametrize(
    ("drove", "interrupted", "refused"),
    [
        (False, False, False),  # never drove (no window): it says nothing of the actuator
        (True, True, False),  # stopped from outside: actuator gone, service shutting down
        (True, False, True),  # refused: too small a force margin, never excited
    ],
)
def test_aborts_that_do_not_count(drove: bool, interrupted: bool, refused: bool) -> None:
    r = result("aborted", "why", refused=refused)
    h, n = check(INITIAL, r, n=2, drove=drove, interrupted=interrupted)
    assert n == 2  # neither counted nor reset
    assert h.status == "NORMAL" and h.reason.endswith("; last check aborted: why")


def test_an_invalid_description_needs_maintenance_until_fixed() -> None:
    err = "bad actuator description: cylinder.piston_area_m2 must be positive"
    bad = after_description(INITIAL, err, transient=False)
    assert bad == Health("MAINTENANCE_REQUIRED", err)
    # an unreachable description is not the actuator's fault: no change
    assert after_description(INITIAL, "no actuator description: timeout", transient=True) is None
    assert after_description(bad, "no actuator description: timeout", transient=True) is None
    # a fixed description returns it to NORMAL
    assert after_description(bad, None, transient=False) == Health(
        "NORMAL", "description fixed; not checked yet"
    )
    # a valid description changes nothing else, not even a maintenance for aborts
    assert after_description(INITIAL, None, transient=False) is None
    aborts = Health("MAINTENANCE_REQUIRED", "3 checks in a row aborted ...", "c-1")
    assert after_description(aborts, None, transient=False) is None
    failed = Health("FAILURE", "self-check fault: residual", "c-1")
    assert after_description(failed, None, transient=False) is None



def test_a_check_that_found_a_leak_needs_maintenance() -> None:
    from service.core.results import LeakCheckResult

    r = LeakCheckResult.with_leak(result("ok"), {
        "leak_p_l_min": 0.1, "leak_n_l_min": 4.8, "leak_p_u95_l_min": 0.6,
        "leak_n_u95_l_min": 1.2, "leak_pressure_p_pa": 3.0e5, "leak_pressure_n_pa": 3.0e5,
        "leak_limit_l_min": 1.0, "leaking": True, "leaking_chambers": "n",
    })  # fmt: skip
    h, n = check(INITIAL, r, n=2)
    assert h.status == "MAINTENANCE_REQUIRED" and n == 0
    assert h.reason.startswith("leak: chamber N 4.80 ± 1.20 l/min (limit 1)"), h.reason


def test_a_leak_or_a_drifting_reading_needs_maintenance_at_once() -> None:
    """Stopped because a chamber lost gas beyond the leak limit, or its reading drifted
    (the pressures cannot tell them apart): either one needs a person, the first time."""
    why = "sensor: ... or N leaking: it loses gas as a leak of 4.9 l/min would ..."
    r = result("aborted", why, reason_code="leak_or_sensor")
    h, n = check(INITIAL, r, n=0)
    assert h.status == "MAINTENANCE_REQUIRED" and h.check_id == "c-1"
    assert h.reason == f"leak or drifting pressure sensor: {why}"
    assert n == 1  # it still counts as an abort after driving the valves
    before = Health("NORMAL", "homed", "c-0")
    h, n = check(before, r, interrupted=True)  # stopped from outside: it found nothing
    assert h.status == "NORMAL" and n == 0


def test_a_second_source_on_the_key_is_the_networks_not_the_actuators() -> None:
    """An ``integrity`` abort (another publisher on the pressure key) leaves the status and
    says why, but never counts towards MAINTENANCE_REQUIRED: the actuator is not at fault."""
    before = Health("NORMAL", "homed: offset +1.000 mm ± 0.100 mm", "c-0")
    r = result("aborted", "integrity: 3 pressure samples arrived twice",
               reason_code="integrity")  # fmt: skip
    h, n = check(before, r, n=2)
    assert h.status == "NORMAL" and n == 2  # the run of aborts neither grows nor breaks
    assert h.reason.endswith("last check aborted: integrity: 3 pressure samples arrived twice")
    h3, n3 = check(before, replace(r, reason_code=None), n=2)  # any other abort: counted
    assert h3.status == "MAINTENANCE_REQUIRED" and n3 == 3
