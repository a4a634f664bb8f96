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


@pytest.mark.parametrize("at", [0.0, 0.05])
def test_a_lone_forged_position_never_enters_the_baseline_position(at: float) -> None:
    """A forged position (+2 mm) as the very first sample or during the baseline (the grant
    comes at 0.01 s, the baseline lasts 0.1 s): pos0, and so the offset, comes from the
    samples that agree; the forged one is dropped and counted."""
    y0 = -0.008
    link = Inject("position_jump", at=at, y0=y0, seed=12)
    rep = run_check(link, project_config(), "homing", "b1")
    assert link.done == 1
    assert rep.outcome is Outcome.OK, rep.reason
    assert rep.counters["dropped_position_outlier"] >= 1
    encoder = y0 - link.core.config.sensors.incremental_offset_m
    assert rep.sensor_value_m is not None and abs(rep.sensor_value_m - encoder) < 5e-6
    assert rep.offset_m is not None and rep.uncertainty_m is not None
    assert abs(rep.offset_m - link.core.config.sensors.incremental_offset_m) < max(
        rep.uncertainty_m, 3e-4
    )


def test_a_move_believed_during_the_baseline_is_a_motion() -> None:
    link = Inject("position_jump", at=0.05, count=1000, y0=-0.008, seed=12)
    rep = run_check(link, project_config(), "homing", "b2")
    assert rep.outcome is Outcome.ABORTED and rep.offset_m is None
    assert rep.reason.startswith("motion:") and "during the baseline" in rep.reason, rep.reason
