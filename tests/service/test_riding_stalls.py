"""Real-time code rides through host stalls by the plant clock and the command deadlines,
and a loop that cannot keep real time aborts (never ok).

A stalled service sends nothing: the adapter applies the last command until its
deadline, then holds the chambers (PROTOCOL.md). The driver sees the stall's samples
arrive as one late batch, integrates zero flow over those past the deadline, sends the
newest command only, and goes on. Driven in-process on the simulated plant, with stalls
injected between the plant and the driver.
"""

from __future__ import annotations

from collections.abc import Callable

import pytest

from plant_adapter.sim.config import reference_bench
from plant_adapter.sim.inprocess import SimLink
from service.core.params import actuator_from_description
from service.core.presets import project_config
from service.core.types import Outcome, PressureSample
from service.engine.driver import CheckDriver, CheckJob, SlotFinished
from service.link import LinkPoller, SideEvent
from tests.support.drive import drive

pytestmark = pytest.mark.slow


class StallPoller(LinkPoller):
    """Withholds everything during the stalls ``stalled(t)`` says, then delivers it at once."""

    def __init__(self, link: SimLink, stalled: Callable[[float], bool]) -> None:
        super().__init__(link)
        self.stalled = stalled
        self.bursts: list[int] = []

    def drain(self) -> tuple[list[PressureSample], list[SideEvent]]:
        pressure, side = super().drain()
        if not pressure or not self.stalled(pressure[0].t):
            return pressure, side
        while True:  # the service is stalled: the plant goes on, nothing is answered
            p, s = super().drain()
            pressure += p
            side += s
            if p and not self.stalled(p[-1].t):
                break
        self.bursts.append(len(pressure))
        return pressure, side


def _run(y0: float, stalled: Callable[[float], bool]) -> tuple[SimLink, SlotFinished, StallPoller]:
    link = SimLink(reference_bench(), y0=y0, seed=21)
    params = actuator_from_description(link.describe())
    job = CheckJob("st", params.aid, "homing", params, project_config())
    poller = StallPoller(link, stalled)
    return link, drive(poller, job), poller


@pytest.mark.parametrize("stall_ms", [10, 40, 120])
def test_a_stall_is_ridden_through(stall_ms: int) -> None:
    y0 = 0.012
    t0 = 0.7  # mid-excitation
    link, fin, poller = _run(y0, lambda t: t0 <= t < t0 + stall_ms * 1e-3)
    rep = fin.report
    assert rep.outcome is Outcome.OK, rep.reason
    assert poller.bursts and max(poller.bursts) >= stall_ms - 1
    held = rep.counters["held_samples"]
    assert held == pytest.approx(max(stall_ms - 20, 0), abs=3)  # past the 20 ms deadline
    assert rep.y_hat_m is not None and abs(rep.y_hat_m - y0) < 3e-4
    assert rep.uncertainty_m is not None and abs(rep.y_hat_m - y0) < 2 * rep.uncertainty_m
    # only the newest command went out: the others were superseded or fell in the hold
    assert fin.link["commands_superseded"] + held >= stall_ms - 2
    assert rep.max_abs_force_n < 0.9 * (rep.margin_n or 0.0)
    assert abs(link.true_y - y0) <= 5e-6
    # the lock-in keeps its ŷ while the stall is in its window (a window with a stall in
    # it once read −10 mm for +12 mm, and the A-T split at that ŷ kicked the force 76 N)
    y_after = [y for t, y in zip(rep.trace["t"], rep.trace["y_hat"], strict=True) if t >= t0]
    assert max(abs(y - y0) for y in y_after) < 1e-3


def test_a_stall_beyond_the_hold_limit_aborts_for_overload() -> None:
    y0 = -0.01
    link, fin, _ = _run(y0, lambda t: 0.7 <= t < 0.95)  # 250 ms > max_hold_s
    rep = fin.report
    assert rep.outcome is Outcome.ABORTED
    assert rep.reason.startswith("overload: the valves held"), rep.reason
    assert rep.offset_m is None
    assert rep.restore.get("kind") == "controlled"
    assert abs(link.true_y - y0) <= 5e-6


def test_a_loop_that_cannot_keep_up_aborts_for_overload() -> None:
    """Stalls of 60 ms every 100 ms: 40 % of the samples fall in holds."""
    y0 = 0.005
    link, fin, _ = _run(y0, lambda t: t > 0.5 and (t % 0.1) < 0.06)
    rep = fin.report
    assert rep.outcome is Outcome.ABORTED
    assert "overload" in rep.reason and "holds" in rep.reason, rep.reason
    assert rep.offset_m is None
    assert abs(link.true_y - y0) <= 5e-6


class LagPoller(LinkPoller):
    """On time until ``onset``, then every sample handed over ``lag_s`` after the plant
    made it (the loop fallen behind for good: its answers reach the valves late)."""

    def __init__(self, link: SimLink, onset: float, lag_s: float) -> None:
        super().__init__(link)
        self.onset, self.lag_s = onset, lag_s
        self._held: list[PressureSample] = []
        self._side: list[SideEvent] = []

    def drain(self) -> tuple[list[PressureSample], list[SideEvent]]:
        while True:
            p, side = super().drain()
            self._held += p
            self._side += side
            if not self._held:
                out_s, self._side = self._side, []
                return [], out_s
            newest = self._held[-1].t
            if newest < self.onset or newest - self._held[0].t >= self.lag_s or not p:
                break
        cut = newest if newest < self.onset else newest - self.lag_s
        out = [x for x in self._held if x.t <= cut]
        self._held = [x for x in self._held if x.t > cut]
        out_s, self._side = self._side, []
        return out, out_s


def test_a_loop_behind_from_the_start_aborts_before_the_force_uses_its_margin() -> None:
    """From 0.35 s on (early in the excitation) every sample is answered 17 ms late: none
    past its 20 ms deadline, so the adapter never holds. The check is stopped (the
    estimator's validity gate sees the lag), never ok, with the force well inside its
    margin and the piston still. (Counting such samples as held was tried: on a plant
    whose clock runs behind the wall, every sample reads late, and healthy checks
    aborted.)"""
    y0 = 0.012
    link = SimLink(reference_bench(), y0=y0, seed=21)
    params = actuator_from_description(link.describe())
    job = CheckJob("lag", params.aid, "homing", params, project_config())
    poller = LagPoller(link, 0.35, 0.017)
    done: list[SlotFinished] = []
    driver = CheckDriver(poller, job, lambda ev: done.append(ev) if isinstance(
        ev, SlotFinished) else None, poller.clock)  # fmt: skip
    while not driver.ended:
        driver.step()
    rep = done[0].report
    assert rep.outcome is Outcome.ABORTED and rep.offset_m is None
    assert rep.reason.startswith(("overload: ", "model invalid: ")), rep.reason
    assert rep.max_abs_force_n < 0.9 * (rep.margin_n or 0.0)
    assert abs(link.true_y - y0) <= 5e-6
