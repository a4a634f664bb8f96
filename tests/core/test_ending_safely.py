"""Every ending is safe: an aborted check hands the chambers back as it found them.

The simulated plant runs on for a second after every release; the piston must
stay within 5 µm of where the window found it, at ±20 mm and mid-stroke, from
every phase the check can be stopped in.
"""

from __future__ import annotations

import pytest

from plant_adapter.sim.config import reference_bench
from plant_adapter.sim.inprocess import SimLink
from service.core.presets import project_config
from service.core.types import Outcome, Phase
from service.runner import run_check

pytestmark = pytest.mark.slow


def _run_on(link: SimLink, seconds: float) -> float:
    """Let the plant (and its controller) run on for ``seconds``; the largest |y − y(now)|."""
    y = link.true_y
    worst = 0.0
    t_end = link.t + seconds
    while link.t < t_end:
        link.next_event(0.1)
        worst = max(worst, abs(link.true_y - y))
    return worst


def _run_cancelled(y0: float, phase: Phase, after_s: float) -> tuple[SimLink, object]:
    link = SimLink(reference_bench(), y0=y0, seed=3)
    state: dict[str, float] = {}

    def cancel() -> str | None:
        check = state.get("check")
        if check is None:
            return None
        ck = check  # type: ignore[assignment]
        if ck.phase is phase:  # type: ignore[attr-defined]
            state.setdefault("since", link.t)
            if link.t - state["since"] >= after_s:
                return f"operator cancelled during {phase.value}"
        return None

    def on_step(check: object) -> None:
        state["check"] = check  # type: ignore[assignment]

    report = run_check(link, project_config(), "homing", "c1", on_step=on_step, cancel=cancel)
    return link, report


@pytest.mark.parametrize("y0", [-0.020, 0.0, 0.020])
@pytest.mark.parametrize(
    ("phase", "after_s"),
    [(Phase.PRESSURISE, 0.05), (Phase.EXCITE, 0.02), (Phase.EXCITE, 0.4), (Phase.RESTORE, 0.05)],
)
def test_cancel_restores_then_releases_without_motion(
    y0: float, phase: Phase, after_s: float
) -> None:
    link, report = _run_cancelled(y0, phase, after_s)
    assert report.outcome is Outcome.ABORTED  # type: ignore[attr-defined]
    assert "cancelled" in report.reason  # type: ignore[attr-defined]
    restore = report.restore  # type: ignore[attr-defined]
    assert restore["kind"] == "controlled"
    assert restore["completed"] is True
    # p_T back at its window-start value, the force at F0, within the margin throughout
    assert abs(restore["p_t_error_pa"]) < 0.05e5
    assert abs(restore["force_error_n"]) < 10.0
    assert report.max_abs_force_n < 0.9 * report.margin_n  # type: ignore[attr-defined]
    assert report.offset_m is None  # type: ignore[attr-defined]
    assert abs(link.true_y - y0) <= 5e-6  # at the release
    assert _run_on(link, 1.0) <= 5e-6  # and for a second after it
    assert abs(link.true_y - y0) <= 5e-6
    assert link.released_reasons and "cancelled" in link.released_reasons[-1]


@pytest.mark.parametrize("y0", [-0.020, 0.020])
def test_restore_has_a_time_bound(y0: float) -> None:
    """A restore that cannot finish is cut at ``abort_restore_max_s`` and released anyway."""
    cfg = project_config().with_(abort_restore_max_s=0.05, abort_restore_rate_pa_s=1.0e5)
    link = SimLink(reference_bench(), y0=y0, seed=4)
    seen: dict[str, object] = {}

    def cancel() -> str | None:
        ck = seen.get("check")
        if ck is not None and ck.phase is Phase.EXCITE:  # type: ignore[attr-defined]
            return "cancelled in the excitation"
        return None

    report = run_check(
        link, cfg, "homing", "c2", on_step=lambda c: seen.update(check=c), cancel=cancel
    )
    assert report.outcome is Outcome.ABORTED
    assert report.restore["completed"] is False
    assert "restore cut" in report.reason
    assert report.duration_s < 15.0


def test_abort_before_driving_needs_no_restore() -> None:
    """A check refused or cancelled in its baseline has only held the chambers."""
    link = SimLink(reference_bench(), y0=0.01, seed=5)
    report = run_check(link, project_config(), "homing", "c3", cancel=lambda: "stop at once")
    assert report.outcome is Outcome.ABORTED
    assert report.restore.get("kind") == "not_needed"
    assert _run_on(link, 1.0) <= 5e-6
    assert abs(link.true_y - 0.01) <= 5e-6
