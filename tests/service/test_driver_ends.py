"""Every check ends, and reports its end exactly once, whatever its samples say.

In CI, one homing under the fuzz flood never ended: a forged first sample had put the
driver's lateness clock ~10³⁰⁸ s off, the ending's counters overflowed after the valves
were released, and the check stayed "running" (every later request: busy). Driven
in-process on the simulated plant, with the forgeries and defects injected.
"""

from __future__ import annotations

from dataclasses import replace

import pytest

from plant_adapter.sim.config import reference_bench
from plant_adapter.sim.inprocess import SimLink
from service.core.params import actuator_from_description
from service.core.presets import project_config
from service.core.types import (
    Outcome,
    PositionSample,
    PressureSample,
    ValveCommand,
    WindowState,
)
from service.engine.driver import CheckJob
from service.link import Event, LinkPoller
from tests.support.drive import drive, driver_for

pytestmark = pytest.mark.slow

Y0 = -0.006


class ForgedAfterGrant(SimLink):
    """The first pressure sample after the grant is preceded by a forgery with its ``seq``
    and a clock ``ahead`` s ahead (a forger listening to the adapter)."""

    def __init__(self, ahead: float) -> None:
        super().__init__(reference_bench(), y0=Y0, seed=21)
        self.ahead = ahead
        self._granted = False
        self._held: Event | None = None
        self.forged = 0

    def next_event(self, timeout_s: float) -> Event | None:
        held, self._held = self._held, None
        if held is not None:
            return held
        ev = super().next_event(timeout_s)
        if isinstance(ev, WindowState) and ev.granted:
            self._granted = True
        elif isinstance(ev, PressureSample) and self._granted and not self.forged:
            self.forged = 1
            self._held = ev
            return replace(ev, t=ev.t + self.ahead, p_p=ev.p_p + 1.0)
        return ev


class Unbelievable(SimLink):
    """From plant time ``at`` on, every pressure sample is replaced by an outlier that
    follows neither the trend nor the one before (mean pressure ±60 kPa, alternately);
    with ``positions`` False the position samples stop then too."""

    def __init__(self, at: float, positions: bool) -> None:
        super().__init__(reference_bench(), y0=Y0, seed=21)
        self.at, self.positions = at, positions
        self.n = 0

    def next_event(self, timeout_s: float) -> Event | None:
        while True:
            ev = super().next_event(timeout_s)
            if ev is None or ev.t < self.at:
                return ev
            if isinstance(ev, PressureSample):
                self.n += 1
                d = 6.0e4 if self.n % 2 else -6.0e4
                return replace(ev, p_p=ev.p_p + d, p_n=ev.p_n + d)
            if self.positions or not isinstance(ev, PositionSample):
                return ev


def _job(link: SimLink, cid: str) -> CheckJob:
    params = actuator_from_description(link.describe())
    return CheckJob(cid, params.aid, "homing", params, project_config())


def _after_release(link: SimLink, t_end: float, run_on_s: float = 1.0) -> float:
    """The plant run on after the release; the piston's largest excursion (m)."""
    y = link.true_y
    moved = 0.0
    while link.t < t_end + run_on_s:
        link.next_event(0.1)
        moved = max(moved, abs(link.true_y - y))
    return moved


@pytest.mark.parametrize("ahead", [30.0, 1.0e9])
def test_a_forged_first_sample_after_the_grant_is_forgotten_by_the_clock_too(
    ahead: float,
) -> None:
    """The forged first sample is forgotten by the check (two real ones contradict it) and
    by the driver's lateness clock: otherwise every real sample reads ``ahead`` s late, no
    command is sent and the check aborts for overload (a single forgery deciding)."""
    link = ForgedAfterGrant(ahead)
    fin = drive(LinkPoller(link), _job(link, "fa"))
    assert link.forged == 1
    r = fin.report
    assert r.outcome is Outcome.OK, r.reason
    assert r.counters["dropped_outliers"] >= 1
    assert 0 <= fin.link["lateness_max_us"] < 50_000
    assert r.offset_m is not None and r.uncertainty_m is not None
    true = link.core.config.sensors.incremental_offset_m
    assert abs(r.offset_m - true) < max(r.uncertainty_m, 3e-4)


@pytest.mark.parametrize("positions", [True, False])
def test_samples_that_are_never_believed_end_the_check_stale(positions: bool) -> None:
    """Samples keep arriving but the check believes none (each an outlier to the one
    before): aborted stale within the silence bound, released at once, never ok; the
    piston stays where it was. The position samples, ahead of every believed pressure
    sample, say it first; without them the driver does."""
    link = Unbelievable(at=1.2, positions=positions)
    job = _job(link, "nb")
    fin = drive(LinkPoller(link), job)
    r = fin.report
    assert r.outcome is Outcome.ABORTED and r.offset_m is None
    if positions:
        assert r.reason.startswith("stale: no pressure sample for"), r.reason
    else:
        assert r.reason.startswith("stale: no pressure sample believed for"), r.reason
        assert "every one held or dropped" in r.reason
    assert r.restore["kind"] == "immediate"
    assert link.t - 1.2 < job.silence_timeout_s + 0.05
    assert _after_release(link, link.t) <= 5e-6


def test_a_check_that_never_reaches_its_own_bounds_ends_on_the_wall_clock() -> None:
    """A defect that takes every sample and never moves the check on (its plant-time
    bounds are never reached): aborted past its timeout plus the overtime, restored
    where the data allows, released past the second bound; reported once."""
    link = SimLink(reference_bench(), y0=Y0, seed=21)
    job = _job(link, "wb")
    driver, done = driver_for(LinkPoller(link), job)
    check = driver.check
    real = check.on_pressure
    last: list[ValveCommand] = []

    def stuck(s: PressureSample, held: bool = False) -> ValveCommand | None:
        if s.t < 1.0:
            cmd = real(s, held)
            last[:] = [cmd] if cmd is not None else last
            return cmd
        check._last_t = s.t  # taken and answered (valves at null), nothing else: the defect
        return ValveCommand(s.t, s.seq, 0.0, 0.0, last[0].valid_for_s)

    check.on_pressure = stuck  # type: ignore[method-assign]
    while not driver.ended:
        driver.step()
    (fin,) = done
    r = fin.report
    g = job.config.guards
    assert r.outcome is Outcome.ABORTED and r.offset_m is None
    assert r.reason.startswith("timeout: still running"), r.reason
    assert "restore stopped: timeout" in r.reason, r.reason
    assert g.timeout_s + 2.0 < link.t < g.timeout_s + job.config.abort_restore_max_s + 4.0


@pytest.mark.parametrize("broken", ["release", "close"])
def test_an_ending_that_fails_is_still_reported_once(broken: str) -> None:
    """The release (a broken link) or the undeclaration after it raises at the check's end:
    the loop's handling (:meth:`CheckDriver.fail`) reports the check aborted, once; it
    tries the release again only if the release itself failed."""
    link = SimLink(reference_bench(), y0=Y0, seed=21)
    poller = LinkPoller(link)
    calls = {"release": 0, "close": 0}

    def release(t: float, check_id: str, reason: str) -> None:
        calls["release"] += 1
        if broken == "release" and calls["release"] == 1:
            raise RuntimeError("the link is gone")
        link.release(check_id, reason)

    def close() -> None:
        calls["close"] += 1
        if broken == "close" and calls["close"] == 1:
            raise RuntimeError("the link is gone")

    poller.release = release  # type: ignore[method-assign]
    poller.close = close  # type: ignore[method-assign]
    driver, done = driver_for(poller, _job(link, "ef"))
    while not driver.ended:
        try:
            driver.step()
        except RuntimeError as exc:  # what the real-time loop does with a failed step
            driver.fail(exc)
    driver.fail(RuntimeError("again"))  # a second failure reports nothing more
    (fin,) = done
    assert fin.report.outcome is Outcome.ABORTED
    assert fin.report.reason.startswith("internal error: RuntimeError: the link is gone")
    assert calls["release"] == (2 if broken == "release" else 1)
