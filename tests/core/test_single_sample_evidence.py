"""No single message decides a check (issue 11): a lone forged or stale sample is dropped and
counted, never an abort; the same evidence twice in a row is believed."""

from __future__ import annotations

from dataclasses import replace

import pytest

from plant_adapter.sim.config import reference_bench
from plant_adapter.sim.inprocess import SimLink
from service.core.presets import project_config
from service.core.types import Outcome, PositionSample, PressureSample, WindowState
from service.link import Event
from service.runner import run_check

pytestmark = pytest.mark.slow


class Inject(SimLink):
    """Replaces the events at given plant times with forged ones (``count`` in a row)."""

    def __init__(self, forge: str, at: float, count: int = 1, **kw: object) -> None:
        super().__init__(reference_bench(), **kw)  # type: ignore[arg-type]
        self.forge, self.at, self.count = forge, at, count
        self.done = 0
        self._held: Event | None = None

    def next_event(self, timeout_s: float) -> Event | None:
        if self._held is not None:
            ev, self._held = self._held, None
            return ev
        ev = super().next_event(timeout_s)
        if ev is None or ev.t < self.at or self.done >= self.count:
            return ev
        f = self.forge
        if f == "window_revoked":  # a revocation slipped in before the event
            self.done += 1
            self._held = ev
            return WindowState(t=ev.t, granted=False)
        if f.startswith("pressure") and isinstance(ev, PressureSample):
            self.done += 1
            if f == "pressure_future":
                return replace(ev, t=ev.t + 0.999)
            if f == "pressure_spike":
                return replace(ev, p_p=ev.p_p + 1.5e5)
            if f == "pressure_old":
                return replace(ev, t=ev.t - 5.0, seq=0)
        if f.startswith("position") and isinstance(ev, PositionSample):
            self.done += 1
            if f == "position_old":
                return replace(ev, t=ev.t - 23.0, value=ev.value + 0.023)
            if f == "position_future":
                return replace(ev, t=ev.t + 0.999)
            if f == "position_jump":
                return replace(ev, value=ev.value + 0.002)
        return ev


LONE = [
    ("pressure_future", "dropped_outliers"),
    ("pressure_spike", "dropped_outliers"),
    ("pressure_old", "dropped_out_of_order"),
    ("position_old", "dropped_position_out_of_order"),
    ("position_future", "dropped_position_ahead"),
    ("position_jump", "dropped_position_outlier"),
    ("window_revoked", "dropped_window_outlier"),
]


@pytest.mark.parametrize(("forge", "counter"), LONE)
def test_a_lone_forged_or_stale_sample_is_dropped_and_counted(forge: str, counter: str) -> None:
    y0 = -0.008
    link = Inject(forge, at=0.6, y0=y0, seed=12)  # mid-excitation
    rep = run_check(link, project_config(), "homing", "e1")
    assert link.done == 1
    assert rep.outcome is Outcome.OK, rep.reason
    assert rep.counters[counter] >= 1
    assert rep.y_hat_m is not None and abs(rep.y_hat_m - y0) < 3e-4
    assert rep.max_displacement_m < 5e-6  # the forged jump never counted as motion
    assert abs(link.true_y - y0) <= 5e-6


@pytest.mark.parametrize(
    ("forge", "reason"),
    [
        ("pressure_future", "stale"),
        ("position_future", "stale"),
        ("position_jump", "motion"),
        ("window_revoked", "window revoked by the plant"),
    ],
)
def test_the_same_evidence_twice_in_a_row_is_believed(forge: str, reason: str) -> None:
    link = Inject(forge, at=0.6, count=1000, y0=-0.008, seed=12)
    rep = run_check(link, project_config(), "homing", "e2")
    assert rep.outcome is Outcome.ABORTED
    assert rep.reason.startswith(reason), rep.reason
    assert rep.offset_m is None
