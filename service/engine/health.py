"""The health policy (OPC UA ``DeviceHealthEnumeration`` / NAMUR NE 107) as pure functions.

========================  ==========================================================
``NORMAL``                discovered and not yet checked, or the last check was ok
``CHECK_FUNCTION``        a check is driving the valves (from its first command)
``FAILURE``               a self-check found the absolute sensor wrong (fault): its
                          claim of y is off by more than the 95 % uncertainty plus
                          the tolerance, so its signal is invalid now (NE 107 F)
``MAINTENANCE_REQUIRED``  the check cannot be run on this actuator: its description is
                          invalid, or ``maintenance_after_aborts`` checks in a row
                          aborted after driving the valves (force bound, motion,
                          no convergence, model invalid ...: the stated parameters
                          need attention); or the last check found a chamber
                          leaking (the leak check), or stopped on a chamber losing
                          gas beyond the leak limit or a reading drifting (they look
                          alike: ``reason_code`` ``leak_or_sensor``); or the
                          self-calibration found the plant drifted
                          (:mod:`service.engine.selfcal`)
``OFF_SPEC``              not used by this service
========================  ==========================================================

An aborted check leaves the status as it was before the check (it measured
nothing), with the abort in the reason; a refused check (it never excited,
e.g. too small a force margin), an interrupted one (the actuator went
away, the service shut down) and one ended by a second source on its pressure
key (``reason_code`` ``integrity``: the network needs a person, not the
actuator) do not count towards MAINTENANCE_REQUIRED.
"""

from __future__ import annotations

from dataclasses import dataclass

from ..core.results import CheckResult, Health
from ..core.types import Outcome

__all__ = [
    "INITIAL",
    "HealthPolicy",
    "running",
    "after_check",
    "after_description",
]

INITIAL = Health("NORMAL", "discovered; not checked yet")
_ABORT_TAG = "; last check aborted:"


@dataclass(frozen=True)
class HealthPolicy:
    """Settings of the policy."""

    maintenance_after_aborts: int = 3


def running(kind: str, check_id: str) -> Health:
    """While a check drives the valves."""
    label = "homing" if kind == "homing" else "self-check"
    return Health("CHECK_FUNCTION", f"{label} running: the check drives the valves", check_id)


def after_check(
    before: Health,
    result: CheckResult,
    aborts_in_a_row: int,
    *,
    drove: bool,
    interrupted: bool,
    policy: HealthPolicy,
) -> tuple[Health, int]:
    """Health after a check, and the new count of consecutive aborts that drove the valves.

    Parameters
    ----------
    before : Health
        The health before the check started (not CHECK_FUNCTION).
    result : CheckResult
        How the check ended.
    aborts_in_a_row : int
        Consecutive aborted checks that drove the valves, before this one.
    drove : bool
        The check sent valve commands.
    interrupted : bool
        It was stopped from outside (actuator gone, service shutting down).
    policy : HealthPolicy
        Thresholds.
    """
    cid = result.check_id
    if result.outcome is Outcome.OK and getattr(result, "leaking", False):
        return Health("MAINTENANCE_REQUIRED", f"leak: {_leak_text(result)}", cid), 0
    if result.outcome is Outcome.OK:
        if result.offset_m is not None:
            u = result.uncertainty_m or 0.0
            why = f"homed: offset {result.offset_m * 1e3:+.3f} mm ± {u * 1e3:.3f} mm"
        else:
            r = result.residual_m or 0.0
            why = f"self-check passed: residual {r * 1e3:+.3f} mm"
        return Health("NORMAL", why, cid), 0
    if result.outcome is Outcome.FAULT:
        return Health("FAILURE", f"self-check fault: {result.reason}", cid), 0
    n = aborts_in_a_row
    if drove and not interrupted and not result.refused and result.reason_code != "integrity":
        n += 1
        if result.reason_code == "leak_or_sensor":
            # a chamber losing gas beyond the leak limit, or a reading drifting: the
            # pressures cannot tell them apart, and either one needs a person
            return Health("MAINTENANCE_REQUIRED", f"leak or drifting pressure sensor: "
                          f"{result.reason}", cid), n  # fmt: skip
        if n >= policy.maintenance_after_aborts:
            return (
                Health(
                    "MAINTENANCE_REQUIRED",
                    f"{n} checks in a row aborted after driving the valves; "
                    f"last: {result.reason}",
                    cid,
                ),
                n,
            )
    base = before.reason.split(_ABORT_TAG)[0]
    return Health(before.status, f"{base}{_ABORT_TAG} {result.reason}", before.check_id), n


def _leak_text(result: CheckResult) -> str:
    """``chamber P 2.31 ± 0.62 l/min (limit 1 l/min) at 2.0 bar`` for each leaking chamber."""
    parts = []
    for side in str(getattr(result, "leaking_chambers", "") or "").split(","):
        if side not in ("p", "n"):
            continue
        q = getattr(result, f"leak_{side}_l_min", None)
        u = getattr(result, f"leak_{side}_u95_l_min", None)
        p = getattr(result, f"leak_pressure_{side}_pa", None)
        text = f"chamber {side.upper()} {q:.2f}" if isinstance(q, float) else f"chamber {side}"
        if isinstance(u, float):
            text += f" ± {u:.2f}"
        text += " l/min"
        lim = getattr(result, "leak_limit_l_min", None)
        if isinstance(lim, float):
            text += f" (limit {lim:g})"
        if isinstance(p, float):
            text += f" at {p / 1e5:.1f} bar"
        parts.append(text)
    return "; ".join(parts) or "a chamber leaks"


def after_description(current: Health, error: str | None, transient: bool) -> Health | None:
    """Health after a description fetch; None when it does not change.

    A description that is invalid (not merely unreachable) makes the actuator
    MAINTENANCE_REQUIRED; a fixed one returns it to NORMAL.
    """
    if error is not None and not transient:
        return Health("MAINTENANCE_REQUIRED", error)
    if (
        error is None
        and current.status == "MAINTENANCE_REQUIRED"
        and current.reason.startswith("bad actuator description")
    ):
        return Health("NORMAL", "description fixed; not checked yet")
    return None
