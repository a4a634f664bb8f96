"""An in-process :class:`service.link.ActuatorLink` on the simulated plant.

It behaves as PROTOCOL.md's plant adapter does, without a network and without
a wall clock: every :meth:`SimLink.next_event` advances the plant to the next
event in plant time, so a whole check runs as fast as the CPU allows.

The adapter semantics live in :class:`~plant_adapter.sim.adapter_core.SimActuator`
and are the same as the networked adapter's (:mod:`plant_adapter.zenoh_adapter`);
here a valve command answering the sample at ``t`` reaches the valves at
``t + latency_s`` (``LinkSettings.latency_s``).
"""

from __future__ import annotations

import heapq
from collections.abc import Callable, Mapping
from typing import Any

from service.core.types import ValveCommand

from .adapter_core import Event, LinkSettings, SimActuator
from .config import PlantConfig
from .plant import SimulatedPlant

__all__ = ["SimLink", "LinkSettings"]


class SimLink:
    """Simulated plant adapter for one actuator, in plant time.

    Parameters
    ----------
    config : PlantConfig
        The simulated plant.
    y0 : float, m
        True piston position.
    seed : int
        Sensor-noise seed.
    settings : LinkSettings, optional
        Adapter behaviour.
    description : mapping, optional
        The description served; :func:`~plant_adapter.sim.characterise.describe` by default.
    disturbance : callable, optional
        Called with the link before the events of each plant instant are emitted
        (tests use it to push the piston, change the plant, ...).
    """

    def __init__(
        self,
        config: PlantConfig,
        y0: float = 0.0,
        seed: int = 0,
        settings: LinkSettings | None = None,
        description: Mapping[str, Any] | None = None,
        disturbance: Callable[[SimLink], None] | None = None,
    ) -> None:
        self.core = SimActuator(
            config, y0=y0, seed=seed, settings=settings, description=description
        )
        self.config = config
        self.settings = self.core.settings
        self._disturbance = disturbance
        self._events: list[tuple[float, int, Event]] = []
        self._ev_n = 0

    # ----------------------------------------------------------- plant side
    @property
    def plant(self) -> SimulatedPlant:
        """The simulated plant (one run)."""
        plant = self.core.plant
        assert isinstance(plant, SimulatedPlant)
        return plant

    @property
    def t(self) -> float:
        """Plant time, s."""
        return self.core.t

    @property
    def true_y(self) -> float:
        """True piston position, m."""
        return self.core.true_y

    @property
    def granted(self) -> bool:
        """Whether the window is granted."""
        return self.core.granted

    @property
    def counters(self) -> dict[str, int]:
        """The adapter's counters (commands applied, clamped, ignored, expired, ...)."""
        return self.core.counters

    @property
    def released_reasons(self) -> list[str]:
        """Reasons of every release, in order."""
        return self.core.released_reasons

    def _push(self, t: float, ev: Event) -> None:
        heapq.heappush(self._events, (t, self._ev_n, ev))
        self._ev_n += 1

    def _drain_outbox(self) -> None:
        for ev in self.core.outbox:
            self._push(ev.t, ev)
        self.core.outbox.clear()

    def _schedule(self) -> None:
        """Generate the next due event(s) into the queue."""
        self.core.advance_to(self.core.next_due())
        self._drain_outbox()
        if self._disturbance is not None:
            self._disturbance(self)
        for ev in self.core.emit_due():
            self._push(ev.t, ev)
        self._drain_outbox()

    # ------------------------------------------------------ ActuatorLink API
    def describe(self) -> Mapping[str, Any]:
        """The actuator description."""
        return self.core.description

    def request_window(self, check_id: str, duration_s: float) -> None:
        """Ask for a standstill window (granted per ``settings.window_policy``)."""
        self.core.request_window(check_id, duration_s)

    def next_event(self, timeout_s: float) -> Event | None:
        """The next event in plant time (never None: the plant always has one)."""
        while not self._events:
            self._schedule()
        return heapq.heappop(self._events)[2]

    def send_valves(self, cmd: ValveCommand) -> None:
        """Deliver a command at ``cmd.t + latency_s``."""
        self.core.submit(cmd, cmd.t + self.settings.latency_s)

    def release(self, check_id: str, reason: str) -> None:
        """Hand the valves back now."""
        self.core.release(reason)
