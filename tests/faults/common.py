"""Shared judgement of the in-process fault runs: the bounds every fault test asserts, and
the words of its row in ``docs/reliability.md``."""

from __future__ import annotations

from datetime import UTC, datetime

from service.core.results import CheckResult, Health
from service.core.types import Outcome
from service.engine import health as policy

from .harness import MOTION_BOUND_M, FaultRun

__all__ = ["assert_safe", "outcome_text", "handback_text", "health_after", "ACCURACY_M"]

ACCURACY_M = 0.3e-3
"""An ok homing's offset may miss the truth by its uncertainty, and never by more than this
(the project's accuracy on the reference bench)."""

_BEFORE = Health("FAILURE", "self-check fault before this check", "before")


def health_after(run: FaultRun) -> Health:
    """The health the service's policy gives after this check, from a FAILURE before it
    (so a NORMAL can only come from this check)."""
    now = datetime.now(UTC)
    result = CheckResult.from_report(run.report, now, now)
    h, _ = policy.after_check(
        _BEFORE, result, 0, drove=True, interrupted=False, policy=policy.HealthPolicy()
    )
    return h


def assert_safe(
    run: FaultRun,
    incremental_offset_m: float = 0.0,
    motion_from: float | None = None,
    hand_back: bool = True,
) -> float:
    """The bounds of every fault (issue 11); returns the true motion judged, m.

    * an ok homing's offset is within its uncertainty (and :data:`ACCURACY_M`) of the
      truth; any other ending gives no offset, and the health policy does not make the
      actuator NORMAL from it;
    * the valves were released, and the plant's controller reached its resting state
      within the run-on (``hand_back``);
    * the true piston moved at most 5 µm: over the whole run, or from plant time
      ``motion_from`` on (a fault that moves the piston itself: from its end).
    """
    rep = run.report
    h = health_after(run)
    if rep.outcome is Outcome.OK:
        err = run.offset_error_m(incremental_offset_m)
        assert err is not None and rep.uncertainty_m is not None, rep
        assert err <= rep.uncertainty_m, (err, rep.uncertainty_m)
        assert err <= ACCURACY_M, err
        assert h.status == "NORMAL"
    else:
        assert rep.offset_m is None, rep
        assert h.status != "NORMAL", h
    assert run.account is not None and run.released_t is not None, "never released"
    assert run.link.released_reasons, "no release reached the plant"
    if hand_back:
        assert run.at_rest_t is not None, "the plant's controller never reached its rest"
    motion = run.max_dev_m if motion_from is None else run.motion_after_m(motion_from)
    assert motion <= MOTION_BOUND_M, f"the piston moved {motion * 1e6:.1f} µm"
    return motion


def outcome_text(run: FaultRun) -> str:
    """``ok (offset error 12 µm ± 96 µm)`` or ``aborted: <reason>``."""
    rep = run.report
    if rep.outcome is Outcome.OK:
        err = run.offset_error_m(run.extra.get("incremental_offset_m", 0.0))
        u = rep.uncertainty_m or 0.0
        if err is not None:
            return f"ok (offset off the truth by {err * 1e6:.0f} µm, u95 {u * 1e6:.0f} µm)"
        return "ok"
    reason = rep.reason
    if len(reason) > 160:
        reason = reason[:157] + "..."
    return f"{rep.outcome.value}: {reason}"


def handback_text(run: FaultRun, onset: float | None) -> str:
    """From ``onset`` (plant time; None: the release) to the plant's controller at rest."""
    rel, rest = run.released_t, run.at_rest_t
    if rel is None:
        return "never released"
    if rest is None:
        return "released; not at rest within the run-on"
    if onset is None:
        return f"{rest - rel:.3f} s from the release to rest"
    return f"{rest - onset:.3f} s from the onset (released after {rel - onset:.3f} s)"
