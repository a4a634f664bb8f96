"""No single message decides a check (issue 11): a lone forged or stale sample is dropped and
counted, never an abort; the same evidence twice in a row is believed."""

from __future__ import annotations

from dataclasses import replace

import pytest

from plant_adapter.sim.characterise import describe
from plant_adapter.sim.config import reference_bench
from plant_adapter.sim.inprocess import SimLink
from service.core.check import StandstillCheck
from service.core.params import actuator_from_description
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
        if f == "window_load":  # a load no cylinder could hold, slipped in before the event
            self.done += 1
            self._held = ev
            return WindowState(t=ev.t, granted=True, load_n=5.0e4)
        odd = self.done % 2 == 1  # (for the forgeries that alternate)
        if f.startswith("pressure") and isinstance(ev, PressureSample):
            self.done += 1
            if f == "pressure_future":
                return replace(ev, t=ev.t + 0.999)
            if f == "pressure_spike":
                return replace(ev, p_p=ev.p_p + 1.5e5)
            if f == "pressure_old":
                return replace(ev, t=ev.t - 5.0, seq=0)
            if f == "pressure_seq_jump":  # real values, a forged seq
                return replace(ev, seq=ev.seq + 10**9)
            if f == "pressure_unrelated":  # far ahead, by other amounts each time
                return replace(ev, t=ev.t + (0.5 if odd else 20.0))
            if f == "pressure_conflict":  # the real one, then a forgery with its seq
                self._held = replace(ev, p_p=ev.p_p + 1.0e3)
                return ev
        if f.startswith("position") and isinstance(ev, PositionSample):
            self.done += 1
            if f == "position_old":
                return replace(ev, t=ev.t - 23.0, value=ev.value + 0.023)
            if f == "position_future":
                return replace(ev, t=ev.t + 0.999)
            if f == "position_jump":
                return replace(ev, value=ev.value + 0.002)
            if f == "position_out_of_range":
                return replace(ev, value=1.0)
            if f == "position_both_sides":  # +2 mm, then −2 mm: no motion agrees with both
                return replace(ev, value=ev.value + (0.002 if odd else -0.002))
            if f == "position_unrelated":  # ahead of the plant clock, by other amounts
                return replace(ev, t=ev.t + (0.999 if odd else 40.0))
            if f == "position_first_future":
                return replace(ev, t=ev.t + 30.0)
            if f == "position_first_stale":
                return replace(ev, t=ev.t - 23.0)
        return ev


LONE = [
    ("pressure_future", "dropped_outliers"),
    ("pressure_spike", "dropped_outliers"),
    ("pressure_old", "dropped_out_of_order"),
    ("position_old", "dropped_position_out_of_order"),
    ("position_future", "dropped_position_ahead"),
    ("position_jump", "dropped_position_outlier"),
    ("window_revoked", "dropped_window_outlier"),
    ("pressure_seq_jump", "dropped_outliers"),
    ("pressure_conflict", "conflicting_samples"),
    ("position_out_of_range", "dropped_position_out_of_range"),
    ("window_load", "dropped_window_out_of_range"),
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


@pytest.mark.parametrize(
    ("forge", "counter"),
    [
        ("pressure_unrelated", "dropped_outliers"),
        ("position_unrelated", "dropped_position_ahead"),
        ("position_both_sides", "dropped_position_outlier"),
    ],
)
def test_two_forged_samples_that_disagree_are_no_evidence(forge: str, counter: str) -> None:
    """Two forgeries in a row that do not follow each other (clocks 19.5 s apart, or a
    motion of +2 mm then −2 mm) are two lone outliers, not a change: dropped, counted."""
    y0 = -0.008
    link = Inject(forge, at=0.6, count=2, y0=y0, seed=12)
    rep = run_check(link, project_config(), "homing", "e3")
    assert link.done == 2
    assert rep.outcome is Outcome.OK, rep.reason
    assert rep.counters[counter] >= 2
    assert rep.y_hat_m is not None and abs(rep.y_hat_m - y0) < 3e-4


@pytest.mark.parametrize(
    "forge", ["position_first_future", "position_first_stale", "pressure_future",
              "pressure_seq_jump"],
)  # fmt: skip
def test_a_forged_first_sample_never_stops_the_real_ones(forge: str) -> None:
    """The very first position sample with a forged clock (30 s ahead, 23 s behind),
    before any pressure sample gives the plant's clock, or a first pressure sample 0.999 s
    ahead or with a forged seq (no trend yet to judge it by): the real ones still count."""
    y0 = -0.008
    link = Inject(forge, at=0.0, y0=y0, seed=12)
    rep = run_check(link, project_config(), "homing", "e4")
    assert link.done == 1
    assert rep.outcome is Outcome.OK, rep.reason
    assert rep.offset_m is not None and rep.uncertainty_m is not None
    assert abs(rep.offset_m - link.core.config.sensors.incremental_offset_m) < max(
        rep.uncertainty_m, 3e-4
    )


def test_a_second_source_on_the_pressure_key_ends_the_check() -> None:
    """Samples that reuse taken seqs with other values, beyond
    ``guards.max_conflicting_samples``: aborted ``integrity``, released at once (the
    readings are in doubt), never ok; the piston stays where it was."""
    y0 = -0.008
    link = Inject("pressure_conflict", at=0.6, count=3, y0=y0, seed=12)
    rep = run_check(link, project_config(), "homing", "e5")
    assert rep.outcome is Outcome.ABORTED and rep.offset_m is None
    assert rep.reason.startswith("integrity: 3 pressure samples"), rep.reason
    assert rep.counters["conflicting_samples"] == 3 and rep.reason_code == "integrity"
    assert rep.restore["kind"] == "immediate"
    t_end = link.t
    while link.t < t_end + 1.0:  # the plant's controller takes the valves back
        link.next_event(0.1)
    assert abs(link.true_y - y0) <= 5e-6


def _margin_after_baseline(loads: dict[int, float]) -> StandstillCheck:
    """A check whose baseline reads F0 = +100 N, with window messages declaring ``loads``
    (sample index → load_n) during it."""
    params = actuator_from_description(describe(reference_bench()))
    ck = StandstillCheck(params, project_config(), "load", "homing")
    ck.on_window(True)
    for k in range(2):
        ck.on_position(PositionSample(k * 1e-3, "incremental", 0.0))
    dp = 100.0 / params.cylinder.piston_area_m2
    for k in range(int(project_config().baseline_s * 1e3) + 20):
        if k in loads:
            ck.on_window(True, loads[k], k * 1e-3)
        ck.on_pressure(PressureSample(k * 1e-3, k, 1.5e5 + dp, 1.5e5))
    return ck


def test_the_least_favourable_load_declared_decides_the_margin() -> None:
    """A weight held by F0 = +100 N, declared −100 N: the whole friction is margin. One
    window message with another load (0 N) narrows it to what friction then carries: a
    forged load can refuse a check, never widen its force bound."""
    fs = actuator_from_description(describe(reference_bench())).cylinder.static_friction_min_n
    held = _margin_after_baseline({0: -100.0, 30: -100.0})
    assert held.load_n == -100.0 and abs(held.margin - fs) < 1.0 and not held.refused
    forged = _margin_after_baseline({0: -100.0, 30: 0.0, 60: -100.0})
    assert forged.load_n == 0.0 and abs(forged.margin - (fs - 100.0)) < 1.0
    assert forged.refused and forged.outcome is Outcome.ABORTED, forged.reason


@pytest.mark.parametrize(("t", "seq"), [(30.0, 1), (0.0005, 10**9)])
def test_a_forged_first_pressure_sample_is_forgotten(t: float, seq: int) -> None:
    """The check's first pressure sample has no trend to be judged by: two later ones that
    contradict it and follow on from each other make it the outlier. A forged one (30 s
    ahead, or a seq 10⁹ ahead) first would otherwise put every real sample out of order.
    (The one 30 s ahead reuses seq 1: the real seq 1 is then a conflicting sample.)"""
    params = actuator_from_description(describe(reference_bench()))
    ck = StandstillCheck(params, project_config(), "first", "homing")
    ck.on_window(True)
    for k in range(2):
        ck.on_position(PositionSample(k * 1e-3, "incremental", 0.0))
    ck.on_pressure(PressureSample(t, seq, 1.5e5, 1.5e5))
    for k in range(50):
        ck.on_pressure(PressureSample(k * 1e-3, k, 1.2e5, 1.2e5))
    assert ck.outcome is None, ck.reason
    assert ck.last_t == 0.049 and ck.counters["samples"] == (50 if seq > 50 else 48)
    assert ck.counters["dropped_outliers"] == 1
    assert ck.counters["conflicting_samples"] == (0 if seq > 50 else 1)


def test_a_baseline_that_believes_no_position_says_so() -> None:
    """Every position of the baseline forged to alternate ±2 mm: none is confirmed by the
    next, so the check cannot take pos0; its reason says the positions were seen but not
    believed (not that none came)."""
    link = Inject("position_both_sides", at=0.0, count=10**6, y0=-0.008, seed=12)
    rep = run_check(link, project_config(), "homing", "e6")
    assert rep.outcome is Outcome.ABORTED and rep.offset_m is None
    assert rep.reason.startswith("no position sample believed during the baseline ("), (
        rep.reason
    )
