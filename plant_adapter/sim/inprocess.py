"""An in-process :class:`service.link.ActuatorLink` on the simulated plant.

It behaves as PROTOCOL.md's plant adapter does, without a network and without
a wall clock: every :meth:`SimLink.next_event` advances the plant to the next
event in plant time, so a whole check runs as fast as the CPU allows.

Adapter semantics kept here (the same as the networked adapter's):

* pressure samples at ``sample_rate_hz`` (``seq`` + 1 each; lost samples skip a seq),
  position samples at ``position_rate_hz``, window state on change and at 1 Hz;
* the window is granted by a policy (``always``, ``never``, or after ``busy_s``);
* a valve command answering the sample at ``t`` reaches the valves at
  ``t + latency_s`` and is applied until ``t + valid_for_s``; then closed centre;
* commands outside ``[u_min, u_max]`` are clamped and counted; commands while
  the window is not granted are ignored and counted;
* after ``release`` (or 0.5 s without a command) the plant's own controller takes
  the valves back: it vents both chambers (``idle_u_v``) or holds them closed.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from service.core.types import PositionSample, PressureSample, ValveCommand, WindowState

from .characterise import describe
from .config import PlantConfig
from .plant import SimulatedPlant

__all__ = ["SimLink", "LinkSettings"]

Event = PressureSample | PositionSample | WindowState


@dataclass(frozen=True)
class LinkSettings:
    window_policy: Literal["always", "never", "busy"] = "always"
    busy_s: float = 2.0
    grant_delay_s: float = 0.01
    latency_s: float = 5e-4
    position_rate_hz: float = 100.0
    lost_sample_fraction: float = 0.0
    idle_mode: Literal["vent", "hold"] = "vent"
    idle_u_v: float = 2.0
    release_silence_s: float = 0.5


class SimLink:
    """Simulated plant adapter for one actuator, in plant time."""

    def __init__(
        self,
        config: PlantConfig,
        y0: float = 0.0,
        seed: int = 0,
        settings: LinkSettings | None = None,
        description: Mapping[str, Any] | None = None,
        disturbance: Callable[[SimLink], None] | None = None,
    ) -> None:
        self.config = config
        self.settings = settings or LinkSettings()
        self.plant = SimulatedPlant(config, n=1, y0=y0, seed=seed)
        self._rng = np.random.default_rng(seed + 7919)
        self._description = dict(description) if description is not None else describe(config)
        self._disturbance = disturbance
        self._dt = 1.0 / config.sample_rate_hz
        self._seq = 0
        self._events: list[tuple[float, int, Event]] = []
        self._ev_n = 0
        self._t_next_pressure = 0.0
        self._t_next_position = 0.0
        self._t_next_window = 0.0
        self.granted = False
        self._grant_at: float | None = None
        self._controlled = False
        self._cmd: ValveCommand | None = None
        self._pending: list[tuple[float, ValveCommand]] = []
        self._last_cmd_t = -math.inf
        self.counters = {
            "commands": 0,
            "clamped": 0,
            "ignored_not_granted": 0,
            "expired": 0,
            "releases": 0,
            "lost_samples": 0,
        }
        self.released_reasons: list[str] = []
        self._apply_idle()

    # ----------------------------------------------------------- plant side
    @property
    def t(self) -> float:
        return float(self.plant.t)

    @property
    def true_y(self) -> float:
        return float(self.plant.y[0])

    def _apply_idle(self) -> None:
        s = self.settings
        if s.idle_mode == "vent":
            self.plant.set_valves(s.idle_u_v, s.idle_u_v)
        else:
            self.plant.set_valves(5.0, 5.0)

    def _push(self, t: float, ev: Event) -> None:
        heapq.heappush(self._events, (t, self._ev_n, ev))
        self._ev_n += 1

    def _apply_commands_until(self, t_end: float) -> None:
        """Integrate the plant up to ``t_end``, switching commands at their arrival times."""
        while True:
            t = self.t
            if t >= t_end - 1e-12:
                return
            nxt = t_end
            if self._pending and self._pending[0][0] < nxt:
                nxt = max(self._pending[0][0], t)
            if self._cmd is not None and self._controlled:
                deadline = self._cmd.t + self._cmd.valid_for_s
                if t < deadline < nxt:
                    nxt = deadline
            if nxt > t:
                self.plant.advance(nxt - t)
            while self._pending and self._pending[0][0] <= self.t + 1e-12:
                _, cmd = self._pending.pop(0)
                self._apply(cmd)
            if self._cmd is not None and self._controlled:
                if self.t >= self._cmd.t + self._cmd.valid_for_s - 1e-12:
                    vp = self._description["valves"]["p"]["u_neutral_v"]
                    vn = self._description["valves"]["n"]["u_neutral_v"]
                    self.plant.set_valves(vp, vn)
                    self.counters["expired"] += 1
                    self._cmd = None
            if self._controlled and self.t - self._last_cmd_t > self.settings.release_silence_s:
                self._release_local("no command for 0.5 s")

    def _apply(self, cmd: ValveCommand) -> None:
        if not self.granted:
            self.counters["ignored_not_granted"] += 1
            return
        vals = []
        for u, key in ((cmd.u_p, "p"), (cmd.u_n, "n")):
            v = self._description["valves"][key]
            lo, hi = v["u_min_v"], v["u_max_v"]
            if not math.isfinite(u):
                u = v["u_neutral_v"]
                self.counters["clamped"] += 1
            elif u < lo or u > hi:
                u = min(max(u, lo), hi)
                self.counters["clamped"] += 1
            vals.append(u)
        self.counters["commands"] += 1
        self._controlled = True
        self._cmd = cmd
        self._last_cmd_t = self.t
        self.plant.set_valves(vals[0], vals[1])

    def _release_local(self, reason: str) -> None:
        self._controlled = False
        self._cmd = None
        self._pending.clear()
        self.granted = False
        self._apply_idle()
        self.counters["releases"] += 1
        self.released_reasons.append(reason)
        self._push(self.t, WindowState(t=self.t, granted=False))

    def _schedule(self) -> None:
        """Generate the next due event(s) into the queue."""
        t_next = min(self._t_next_pressure, self._t_next_position, self._t_next_window)
        if self._grant_at is not None:
            t_next = min(t_next, self._grant_at)
        self._apply_commands_until(t_next)
        if self._disturbance is not None:
            self._disturbance(self)
        t = self.t
        if self._grant_at is not None and t >= self._grant_at - 1e-12:
            self._grant_at = None
            self.granted = True
            self._last_cmd_t = t
            self._push(t, WindowState(t=t, granted=True))
        if t >= self._t_next_pressure - 1e-12:
            self._t_next_pressure += self._dt
            seq = self._seq
            self._seq += 1
            if self._rng.random() < self.settings.lost_sample_fraction:
                self.counters["lost_samples"] += 1
            else:
                pp, pn = self.plant.measure_pressures()
                self._push(t, PressureSample(t=t, seq=seq, p_p=float(pp[0]), p_n=float(pn[0])))
        if t >= self._t_next_position - 1e-12:
            self._t_next_position += 1.0 / self.settings.position_rate_hz
            kind = self.config.sensors.position_kind
            value = float(self.plant.measure_position()[0])
            self._push(t, PositionSample(t=t, kind=kind, value=value))
        if t >= self._t_next_window - 1e-12:
            self._t_next_window += 1.0
            self._push(t, WindowState(t=t, granted=self.granted))

    # ------------------------------------------------------ ActuatorLink API
    def describe(self) -> Mapping[str, Any]:
        return self._description

    def request_window(self, check_id: str, duration_s: float) -> None:
        pol = self.settings.window_policy
        if pol == "never" or self.granted:
            return
        delay = self.settings.grant_delay_s + (self.settings.busy_s if pol == "busy" else 0.0)
        self._grant_at = self.t + delay

    def next_event(self, timeout_s: float) -> Event | None:
        while not self._events:
            self._schedule()
        return heapq.heappop(self._events)[2]

    def send_valves(self, cmd: ValveCommand) -> None:
        arrival = cmd.t + self.settings.latency_s
        self._pending.append((max(arrival, self.t), cmd))
        self._pending.sort(key=lambda x: x[0])

    def release(self, check_id: str, reason: str) -> None:
        if self._controlled or self.granted:
            self._release_local(reason)
        else:
            self.released_reasons.append(reason)
