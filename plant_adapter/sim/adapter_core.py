"""The plant adapter's behaviour on one simulated actuator, in plant time, without transport.

Both the in-process link (:class:`plant_adapter.sim.inprocess.SimLink`) and the
networked adapter (:mod:`plant_adapter.zenoh_adapter`) drive one
:class:`SimActuator` per actuator; they differ only in how requests reach it
and how its events leave it. The semantics are PROTOCOL.md's:

* pressure samples at ``sample_rate_hz`` (``seq`` + 1 each; a lost sample skips a seq),
  position samples at ``position_rate_hz``, window state on change and at 1 Hz;
* the window is granted by a policy (``always``, ``never``, or after ``busy_s``)
  and taken back when the requested duration has elapsed;
* a valve command is applied from its arrival (plant time) until ``t + valid_for_s``;
  then closed centre (``u_neutral_v``, the chambers hold their mass); one that
  arrives after its deadline is not applied (counted ``late``);
* commands outside ``[u_min, u_max]`` (or not finite) are clamped and counted;
  commands while the window is not granted are ignored and counted;
* after ``release`` (or 0.5 s without a command while granted) the plant's own
  controller takes the valves back: it vents both chambers (``idle_u_v``) or
  holds them closed, and the window ends.

Requests carry the plant time at which they reach the adapter; the plant is
integrated up to that time before a command or a release takes effect.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from service.core.types import PositionSample, PressureSample, ValveCommand, WindowState

from .characterise import describe
from .config import PlantConfig
from .plant import SimulatedPlant

__all__ = ["LinkSettings", "SimActuator", "Event", "WindowPolicy"]

Event = PressureSample | PositionSample | WindowState
WindowPolicy = Literal["always", "never", "busy"]


@dataclass(frozen=True)
class LinkSettings:
    """How the simulated adapter behaves.

    Parameters
    ----------
    window_policy : {"always", "never", "busy"}
        Grant every request, none, or each after ``busy_s``.
    busy_s : float, s
        Extra grant delay of the ``busy`` policy.
    grant_delay_s : float, s
        Time the plant's controller takes to grant.
    latency_s : float, s
        Modelled command latency of the in-process link (the networked adapter
        measures the real one instead).
    position_rate_hz : float, Hz
        Position sample rate (PROTOCOL.md: at least 50 Hz).
    lost_sample_fraction : float
        Fraction of pressure samples dropped at random (seq still advances).
    idle_mode : {"vent", "hold"}
        What the plant's controller does with the valves when it has them.
    idle_u_v : float, V
        Venting command of the plant's controller.
    release_silence_s : float, s
        Without a command for this long while granted, the adapter takes the valves back.
    window_rate_hz : float, Hz
        Rate of the periodic window-state message (PROTOCOL.md: at least 1 Hz).
    idle_integration_dt_s : float, optional, s
        Integration substep while the plant's own controller has the valves and no
        window is pending (the vented, stuck piston); None keeps the plant's
        ``integration_dt_s`` throughout. From a window request until the valves
        are handed back ``active_integration_dt_s`` is used. The real-time adapter
        sets it to save CPU on idle actuators.
    active_integration_dt_s : float, optional, s
        Integration substep from a window request until the valves are handed
        back; None keeps the plant's ``integration_dt_s``.
    """

    window_policy: WindowPolicy = "always"
    busy_s: float = 2.0
    grant_delay_s: float = 0.01
    latency_s: float = 5e-4
    position_rate_hz: float = 100.0
    lost_sample_fraction: float = 0.0
    idle_mode: Literal["vent", "hold"] = "vent"
    idle_u_v: float = 2.0
    release_silence_s: float = 0.5
    window_rate_hz: float = 1.0
    idle_integration_dt_s: float | None = None
    active_integration_dt_s: float | None = None

    def __post_init__(self) -> None:
        for name in ("idle_integration_dt_s", "active_integration_dt_s"):
            dt = getattr(self, name)
            if dt is not None and not (0.0 < dt <= 1e-2):
                raise ValueError(f"{name} must lie in (0, 0.01] s")


@dataclass(frozen=True)
class _Release:
    reason: str


class SimActuator:
    """One simulated actuator as a plant adapter serves it (module docstring).

    Parameters
    ----------
    config : PlantConfig
        The simulated plant.
    y0 : float, m
        True piston position.
    seed : int
        Seed of the sensor noise and of the lost-sample draw.
    settings : LinkSettings, optional
        Adapter behaviour.
    description : mapping, optional
        The actuator description to serve; :func:`describe` of ``config`` by default.
    """

    def __init__(
        self,
        config: PlantConfig,
        y0: float = 0.0,
        seed: int = 0,
        settings: LinkSettings | None = None,
        description: Mapping[str, Any] | None = None,
    ) -> None:
        self.config = config
        self.settings = settings or LinkSettings()
        self.plant = SimulatedPlant(config, n=1, y0=y0, seed=seed)
        self._rng = np.random.default_rng(seed + 7919)
        self.description: dict[str, Any] = (
            dict(description) if description is not None else describe(config)
        )
        vp, vn = self.description["valves"]["p"], self.description["valves"]["n"]
        self._limits = {
            "p": (float(vp["u_min_v"]), float(vp["u_max_v"]), float(vp["u_neutral_v"])),
            "n": (float(vn["u_min_v"]), float(vn["u_max_v"]), float(vn["u_neutral_v"])),
        }
        self._dt = 1.0 / config.sample_rate_hz
        self._seq = 0
        self._t_next_pressure = 0.0
        self._t_next_position = 0.0
        self._t_next_window = 0.0
        self.granted = False
        self._grant_at: float | None = None
        self._grant_until = math.inf
        self._requested_s = math.inf
        self.check_id: str | None = None
        self._controlled = False
        self._cmd: ValveCommand | None = None
        self._pending: list[tuple[float, ValveCommand | _Release]] = []
        self._last_cmd_t = -math.inf
        self.outbox: list[Event] = []
        """Events the adapter produced on its own (window taken back); drained by the owner."""
        self.counters = {
            "commands": 0,
            "clamped": 0,
            "ignored_not_granted": 0,
            "expired": 0,
            "late": 0,
            "releases": 0,
            "lost_samples": 0,
            "window_requests": 0,
            "grants": 0,
        }
        self.released_reasons: list[str] = []
        st = self.settings
        self._fine = (
            dataclasses.replace(config, integration_dt_s=st.active_integration_dt_s)
            if st.active_integration_dt_s is not None
            else config
        )
        self._coarse = (
            dataclasses.replace(config, integration_dt_s=self.settings.idle_integration_dt_s)
            if self.settings.idle_integration_dt_s is not None
            else config
        )
        self._apply_idle()

    # -------------------------------------------------------------- state
    @property
    def t(self) -> float:
        """Plant time, s."""
        return float(self.plant.t)

    @property
    def true_y(self) -> float:
        """True piston position, m."""
        return float(self.plant.y[0])

    @property
    def controlled(self) -> bool:
        """True while the service's commands drive the valves."""
        return self._controlled

    def _use_substep(self, fine: bool) -> None:
        # SimulatedPlant.advance reads config.integration_dt_s at every call.
        self.plant.config = self._fine if fine else self._coarse

    def _apply_idle(self) -> None:
        self._use_substep(False)
        s = self.settings
        if s.idle_mode == "vent":
            self.plant.set_valves(s.idle_u_v, s.idle_u_v)
        else:
            self.plant.set_valves(self._limits["p"][2], self._limits["n"][2])

    # --------------------------------------------------------- requests
    def request_window(self, check_id: str, duration_s: float, at: float | None = None) -> None:
        """A window request reaching the adapter at plant time ``at`` (now if None).

        Parameters
        ----------
        check_id : str
            The requesting check.
        duration_s : float, s
            Requested window length; the plant takes the window back after it.
        at : float, optional
            Plant time of arrival.
        """
        self.counters["window_requests"] += 1
        pol = self.settings.window_policy
        if pol == "never" or self.granted or self._grant_at is not None:
            return
        t_arr = self.t if at is None else max(at, self.t)
        delay = self.settings.grant_delay_s + (self.settings.busy_s if pol == "busy" else 0.0)
        self._grant_at = t_arr + delay
        self._use_substep(True)
        self._requested_s = duration_s if duration_s > 0 else math.inf
        self.check_id = check_id

    def submit(self, cmd: ValveCommand, arrival_t: float) -> None:
        """A valve command reaching the adapter at plant time ``arrival_t``.

        Parameters
        ----------
        cmd : ValveCommand
            The command.
        arrival_t : float
            Plant time of arrival (clamped to now if in the past).
        """
        self._pending.append((max(arrival_t, self.t), cmd))
        self._pending.sort(key=lambda x: x[0])

    def release(self, reason: str, at: float | None = None) -> None:
        """A release reaching the adapter at plant time ``at`` (immediately if None).

        Parameters
        ----------
        reason : str
            Why the service released.
        at : float, optional
            Plant time of arrival.
        """
        if at is None:
            if self._controlled or self.granted:
                self._release_local(reason)
            else:
                if self._grant_at is not None:  # released before the grant: no window
                    self._grant_at = None
                    self.check_id = None
                    self._apply_idle()
                self.released_reasons.append(reason)
            return
        self._pending.append((max(at, self.t), _Release(reason)))
        self._pending.sort(key=lambda x: x[0])

    # ------------------------------------------------------ integration
    def next_due(self) -> float:
        """Plant time of the next event this actuator produces."""
        t_next = min(self._t_next_pressure, self._t_next_position, self._t_next_window)
        if self._grant_at is not None:
            t_next = min(t_next, self._grant_at)
        if self.granted:
            t_next = min(t_next, self._grant_until)
        return t_next

    def advance_to(self, t_end: float) -> None:
        """Integrate the plant to ``t_end``, switching commands and releases at their times."""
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
                _, item = self._pending.pop(0)
                if isinstance(item, _Release):
                    self.release(item.reason)
                else:
                    self._apply(item)
            if self._cmd is not None and self._controlled:
                if self.t >= self._cmd.t + self._cmd.valid_for_s - 1e-12:
                    self.plant.set_valves(self._limits["p"][2], self._limits["n"][2])
                    self.counters["expired"] += 1
                    self._cmd = None
            if (self._controlled or self.granted) and (
                self.t - self._last_cmd_t > self.settings.release_silence_s
            ):
                self._release_local("no command for 0.5 s")

    def _apply(self, cmd: ValveCommand) -> None:
        if not self.granted:
            self.counters["ignored_not_granted"] += 1
            return
        if self.t > cmd.t + cmd.valid_for_s + 1e-12:
            self.counters["late"] += 1
            return
        vals = []
        clamped = False
        for u, key in ((cmd.u_p, "p"), (cmd.u_n, "n")):
            lo, hi, mid = self._limits[key]
            if not math.isfinite(u):
                u, clamped = mid, True
            elif u < lo or u > hi:
                u, clamped = min(max(u, lo), hi), True
            vals.append(u)
        if clamped:
            self.counters["clamped"] += 1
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
        self._grant_until = math.inf
        self.check_id = None
        self._apply_idle()
        self.counters["releases"] += 1
        self.released_reasons.append(reason)
        self.outbox.append(WindowState(t=self.t, granted=False))

    def emit_due(self) -> list[Event]:
        """The events due at the current plant time (grant, pressure, position, window)."""
        out: list[Event] = []
        t = self.t
        if self._grant_at is not None and t >= self._grant_at - 1e-12:
            self._grant_at = None
            self.granted = True
            self._grant_until = t + self._requested_s
            self._last_cmd_t = t
            self.counters["grants"] += 1
            out.append(WindowState(t=t, granted=True))
        if self.granted and t >= self._grant_until - 1e-12:
            self._release_local("window duration elapsed")
            out.extend(self.outbox)
            self.outbox.clear()
        if t >= self._t_next_pressure - 1e-12:
            self._t_next_pressure += self._dt
            seq = self._seq
            self._seq += 1
            if self._rng.random() < self.settings.lost_sample_fraction:
                self.counters["lost_samples"] += 1
            else:
                pp, pn = self.plant.measure_pressures()
                out.append(PressureSample(t=t, seq=seq, p_p=float(pp[0]), p_n=float(pn[0])))
        if t >= self._t_next_position - 1e-12:
            self._t_next_position += 1.0 / self.settings.position_rate_hz
            kind = self.config.sensors.position_kind
            value = float(self.plant.measure_position()[0])
            out.append(PositionSample(t=t, kind=kind, value=value))
        if t >= self._t_next_window - 1e-12:
            self._t_next_window += 1.0 / self.settings.window_rate_hz
            out.append(WindowState(t=t, granted=self.granted))
        return out
