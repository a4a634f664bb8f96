"""In-process fault injection: the real :class:`~service.engine.driver.CheckDriver` over a
simulated plant whose wire and physics misbehave, judged against the plant's truth.

:class:`FaultLink` is a :class:`~plant_adapter.sim.inprocess.SimLink` whose deliveries
go through :class:`WireFaults` — loss (random and in bursts), jitter (per stream, order
kept, as Zenoh keeps one publisher's order), duplicates, reordering, a jumping plant
clock — and whose plant can carry :mod:`plant_adapter.sim.faults` (a push, a creep,
sensor and valve faults). A valve command reaches the plant ``latency_s`` after the
service got the sample it answers (its delivery), so a late delivery makes a late
command, as on a network.

:func:`run_faulty` runs one check through :func:`service.runner.run_check`, lets the
plant and its controller run on for a second after the release, and returns a
:class:`FaultRun`: the report, the true piston excursion during and after the check,
and the plant's own account of the grant, the release and the end of its hand-back.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from plant_adapter.sim.adapter_core import CheckAccount, LinkSettings
from plant_adapter.sim.config import PlantConfig, reference_bench
from plant_adapter.sim.faults import FaultyPlant, PlantFault, SensorFault, SensorFaults, inject
from plant_adapter.sim.inprocess import SimLink
from plant_adapter.sim.plant import SimulatedPlant
from service.core.check import CheckConfig, CheckReport
from service.core.presets import project_config
from service.core.types import CheckKind, Outcome, PositionSample, PressureSample, ValveCommand
from service.link import Event
from service.runner import run_check

__all__ = ["WireFaults", "FaultLink", "FaultRun", "run_faulty", "RUN_ON_S", "MOTION_BOUND_M"]

RUN_ON_S = 1.0
"""The plant runs on this long after the check has ended (its controller's hand-back)."""
MOTION_BOUND_M = 5e-6
"""The true piston may move at most this much because of a check (issue 11)."""


@dataclass(frozen=True)
class WireFaults:
    """What happens to the adapter's messages on their way to the service.

    Parameters
    ----------
    loss : float
        Fraction of the pressure and position samples lost at random.
    bursts : sequence of (start_s, duration_s)
        Plant-time intervals in which every pressure and position sample is lost.
    jitter_s : float, s
        Each message is delayed by U(0, jitter_s); each stream keeps its order.
    duplicate : float
        Fraction of the pressure and position samples delivered twice.
    reorder : float
        Fraction of the pressure samples delayed by 1.5 sample periods (the next
        one overtakes them).
    clock_jumps : sequence of (at_s, jump_s)
        From plant time ``at_s`` on, the adapter's clock reads ``jump_s`` more (or less).
    sensors : sequence of SensorFault
        Faulty pressure readings that only the service gets (the plant's controller
        keeps sound sensing of its own).
    seed : int
        Seed of every random draw.
    """

    loss: float = 0.0
    bursts: Sequence[tuple[float, float]] = ()
    jitter_s: float = 0.0
    duplicate: float = 0.0
    reorder: float = 0.0
    clock_jumps: Sequence[tuple[float, float]] = ()
    sensors: Sequence[SensorFault] = ()
    seed: int = 0


@dataclass
class WireCounts:
    """What the wire did (the test's own counts)."""

    lost: int = 0
    burst_lost: int = 0
    duplicated: int = 0
    reordered: int = 0
    jumped: int = 0
    delivered: int = 0
    max_delay_s: float = 0.0


class FaultLink(SimLink):
    """A :class:`SimLink` behind a faulty wire, over a faulty plant (module docstring).

    Parameters
    ----------
    config : PlantConfig
        The true plant.
    y0 : float, m
        True piston position.
    seed : int
        Plant noise seed.
    wire : WireFaults, optional
        The wire's faults.
    plant_faults : sequence of PlantFault
        Faults of the plant itself (:mod:`plant_adapter.sim.faults`).
    description : mapping, optional
        What the adapter states (the nominal plant's, for a plant that differs from it).
    settings : LinkSettings, optional
        Adapter behaviour.
    """

    def __init__(
        self,
        config: PlantConfig,
        y0: float,
        seed: int,
        wire: WireFaults | None = None,
        plant_faults: Sequence[PlantFault] = (),
        description: Mapping[str, Any] | None = None,
        settings: LinkSettings | None = None,
    ) -> None:
        super().__init__(config, y0=y0, seed=seed, settings=settings, description=description)
        self.y0 = y0
        self.wire = wire or WireFaults()
        self.faulty: FaultyPlant | None = inject(self.core, plant_faults) if plant_faults else None
        self.counts = WireCounts()
        self._rng = np.random.default_rng(self.wire.seed + 104729)
        self._out: list[tuple[float, int, Event]] = []
        self._n = 0
        self._last_d: dict[type, float] = {}
        self._plant_t = 0.0
        self.sensor_faults = SensorFaults(self.wire.sensors)
        self.now = 0.0
        """Delivery time (plant clock) of the newest message the service got."""
        self.max_dev_m = 0.0
        """Largest true |y − y0| seen at any plant event so far."""
        self.samples: list[tuple[float, float, bool]] = []
        """(plant time, true y, piston stuck) at every pressure sample."""

    def _stuck(self) -> bool:
        plant = self.core.plant
        inner = plant.inner if isinstance(plant, FaultyPlant) else plant
        assert isinstance(inner, SimulatedPlant)
        return bool(inner.stuck[0])

    # --------------------------------------------------------------- wire
    def _jump(self, t: float) -> float:
        return sum(j for at, j in self.wire.clock_jumps if t >= at)

    def _ingest(self, ev: Event) -> None:
        w, c, rng = self.wire, self.counts, self._rng
        t = ev.t
        sample = isinstance(ev, (PressureSample, PositionSample))
        if sample:
            if any(a <= t < a + d for a, d in w.bursts):
                c.burst_lost += 1
                return
            if w.loss and rng.random() < w.loss:
                c.lost += 1
                return
        delay = float(rng.uniform(0.0, w.jitter_s)) if w.jitter_s else 0.0
        period = 1.0 / self.config.sample_rate_hz
        if isinstance(ev, PressureSample) and w.reorder and rng.random() < w.reorder:
            c.reordered += 1
            d = t + 1.5 * period  # the next sample overtakes it
        else:
            d = max(t + delay, self._last_d.get(type(ev), -math.inf))  # one stream, in order
            self._last_d[type(ev)] = d
        j = self._jump(t)
        out = ev
        if isinstance(ev, PressureSample) and self.sensor_faults.faults:
            p_p, p_n = self.sensor_faults.read(t, ev.p_p, ev.p_n)
            out = replace(ev, p_p=p_p, p_n=p_n)
        if j:
            c.jumped += 1
            out = replace(ev, t=t + j)
        self._put(d, out)
        c.max_delay_s = max(c.max_delay_s, d - t)
        if sample and w.duplicate and rng.random() < w.duplicate:
            c.duplicated += 1
            self._put(d + 0.3 * period, out)

    def _put(self, d: float, ev: Event) -> None:
        heapq.heappush(self._out, (d, self._n, ev))
        self._n += 1

    def plant_step(self) -> None:
        """Advance the plant by one of its own events (none delivered), tracking the truth."""
        ev = super().next_event(0.1)
        assert ev is not None
        self._plant_t = ev.t
        dev = abs(self.true_y - self.y0)
        if dev > self.max_dev_m:
            self.max_dev_m = dev
        if isinstance(ev, PressureSample):
            self.samples.append((ev.t, self.true_y, self._stuck()))

    def next_event(self, timeout_s: float) -> Event | None:
        while not (self._out and self._out[0][0] <= self._plant_t):
            ev = super().next_event(timeout_s)
            assert ev is not None  # the simulated plant always has a next event
            self._plant_t = ev.t
            dev = abs(self.true_y - self.y0)
            if dev > self.max_dev_m:
                self.max_dev_m = dev
            if isinstance(ev, PressureSample):
                self.samples.append((ev.t, self.true_y, self._stuck()))
            self._ingest(ev)
        d, _, out = heapq.heappop(self._out)
        self.now = max(self.now, d)
        self.counts.delivered += 1
        return out

    def send_valves(self, cmd: ValveCommand) -> None:
        j = self._jump(self.now)
        true_cmd = cmd._replace(t=cmd.t - j) if j else cmd
        self.core.submit(true_cmd, max(self.now, true_cmd.t) + self.settings.latency_s)


@dataclass
class FaultRun:
    """One check under faults, and what the plant's truth says about it."""

    report: CheckReport
    link: FaultLink
    y0: float
    account: CheckAccount | None
    max_dev_check_m: float
    """Largest true |y − y0| from the start of the check to its release."""
    max_dev_m: float
    """Largest true |y − y0| until the end of the run-on (the whole run)."""
    after_release_m: float
    """Largest true |y − y(release)| from the release to the end of the run-on."""
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def released_t(self) -> float | None:
        return self.account.released_t if self.account is not None else None

    @property
    def at_rest_t(self) -> float | None:
        """Plant time at which the plant's controller reached its resting state."""
        return self.account.handback_end_t if self.account is not None else None

    def motion_after_m(self, t0: float) -> float:
        """Largest true |y − y(t0)| over the pressure samples from plant time ``t0`` on."""
        ys = [y for t, y, _ in self.link.samples if t >= t0]
        if not ys:
            return 0.0
        return max(abs(y - ys[0]) for y in ys)

    def restuck_t(self, after: float, hold: int = 20) -> float | None:
        """Plant time of the first pressure sample from ``after`` on from which the piston is
        held by stiction for ``hold`` samples in a row (after a push or a creep: the air
        springs the fault compressed may slide it back before it stays)."""
        run = 0
        for i, (t, _, stuck) in enumerate(self.link.samples):
            if t < after:
                continue
            run = run + 1 if stuck else 0
            if run >= hold:
                return self.link.samples[i - hold + 1][0]
        return None

    def handback_s(self, since: float | None = None) -> float | None:
        """Seconds from ``since`` (the release by default) until the plant's controller
        was at rest; None if it never got there within the run-on."""
        end = self.at_rest_t
        start = self.released_t if since is None else since
        if end is None or start is None:
            return None
        return end - start

    @property
    def ok(self) -> bool:
        return self.report.outcome is Outcome.OK

    def offset_error_m(self, incremental_offset_m: float) -> float | None:
        """|offset − truth| of a homing that gave one: the encoder reads ``y − offset``, so
        the true offset is the plant's ``incremental_offset_m``."""
        off = self.report.offset_m
        if off is None:
            return None
        return abs(off - incremental_offset_m)


def run_faulty(
    *,
    y0: float = 0.008,
    seed: int = 12,
    wire: WireFaults | None = None,
    plant_faults: Sequence[PlantFault] = (),
    config: PlantConfig | None = None,
    description: Mapping[str, Any] | None = None,
    check_config: CheckConfig | None = None,
    kind: CheckKind = "homing",
    check_id: str = "fault",
    run_on_s: float = RUN_ON_S,
    link: FaultLink | None = None,
) -> FaultRun:
    """Run one check under faults, then the plant on for ``run_on_s`` (module docstring);
    on ``link`` when given (a subclass that injects more; ``y0`` must be its)."""
    cfg = config if config is not None else reference_bench()
    if link is None:
        link = FaultLink(cfg, y0, seed, wire, plant_faults, description)
    report = run_check(link, check_config or project_config(), kind, check_id)
    dev_check = link.max_dev_m
    y_rel = link.true_y
    after = 0.0
    t_end = link.t + run_on_s
    while link.t < t_end:
        link.plant_step()
        after = max(after, abs(link.true_y - y_rel))
    return FaultRun(
        report=report,
        link=link,
        y0=y0,
        account=link.core.accounts.get(check_id),
        max_dev_check_m=dev_check,
        max_dev_m=link.max_dev_m,
        after_release_m=after,
    )
