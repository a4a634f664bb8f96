"""The plant adapter's behaviour on one simulated actuator, in plant time, without transport.

Both the in-process link (:class:`plant_adapter.sim.inprocess.SimLink`) and the
networked adapter (:mod:`plant_adapter.zenoh_adapter`) drive one
:class:`SimActuator` per actuator; they differ only in how requests reach it
and how its events leave it. The semantics are PROTOCOL.md's (v1.1):

* pressure samples at ``sample_rate_hz`` (``seq`` + 1 each; a lost sample skips a seq),
  position samples at ``position_rate_hz``, window state on change (a revocation twice)
  and at 1 Hz,
  with ``load_n`` (the external axial force the controller knows) unless the
  adapter plays an old one (``declare_load = False``);
* the window is granted by a policy (``always``, ``never``, or after ``busy_s``)
  and taken back when the requested duration has elapsed;
* a valve command is applied from its arrival (plant time) until ``t + valid_for_s``;
  one that arrives after its deadline is not applied (counted ``late``);
* at a deadline with no newer command the valves go to closed centre at once and,
  from the next sample on, the plant's controller **holds** the chambers at their
  pressures of that moment (a real closed centre leaks);
* commands outside ``[u_min, u_max]`` (or not finite) are clamped and counted;
  commands while the window is not granted are ignored and counted;
* after ``release`` (or 0.5 s without a command while granted, or the window's end)
  the plant's controller takes the valves back and **hands back** safely: it
  returns the chambers to its resting state (vented, or pressurised at F0) with
  the force going monotonically from its value then to its resting value
  (:mod:`plant_adapter.sim.controller`); and the window ends.

Requests carry the plant time at which they reach the adapter; the plant is
integrated up to that time before a command or a release takes effect. The
plant is a one-run :class:`SimulatedPlant` or one slot of a vectorised
:class:`~plant_adapter.sim.fleet.PlantFleet` (same trajectories).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

import numpy as np

from service.core.types import PositionSample, PressureSample, ValveCommand, WindowState

from ._ops import FloatArray
from .characterise import describe
from .config import PlantConfig
from .controller import ControllerSettings, Mode, PlantController, rest_pressures
from .plant import SimulatedPlant

__all__ = [
    "LinkSettings",
    "SimActuator",
    "Event",
    "WindowPolicy",
    "CheckAccount",
    "PlantLike",
    "initial_state",
]

Event = PressureSample | PositionSample | WindowState
WindowPolicy = Literal["always", "never", "busy"]
_KEEP_ACCOUNTS = 32


class PlantLike(Protocol):
    """What :class:`SimActuator` needs of a plant: a one-run :class:`SimulatedPlant`, or a
    :class:`~plant_adapter.sim.fleet.FleetSlot`."""

    config: PlantConfig

    @property
    def t(self) -> float: ...

    @property
    def y(self) -> FloatArray: ...

    @property
    def p_p(self) -> FloatArray: ...

    @property
    def p_n(self) -> FloatArray: ...

    def set_valves(self, u_p: float, u_n: float) -> None: ...

    def set_external_force(self, f: float) -> None: ...

    def advance(self, dt: float) -> None: ...

    def measure_pressures(self) -> tuple[FloatArray, FloatArray]: ...

    def measure_position(self) -> FloatArray: ...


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
        The plant controller's resting state: both chambers vented, or held
        pressurised at ``rest_force_n`` and ``rest_mean_pa`` by its pressure loops.
    idle_u_v : float, V
        Venting command of the plant's controller.
    rest_force_n : float, optional, N
        F0 of a pressurised rest, ``S·(p_P − p_N)``; None: the force that balances
        the external force (``−external_force_n``: a weight W is carried by F0 = W).
    rest_mean_pa : float, Pa abs
        Mean pressure ``p_T = (p_P + p_N)/2`` of a pressurised rest.
    declare_load : bool
        Put ``load_n`` (the plant's ``external_force_n``) in the window messages
        (PROTOCOL.md v1.1); False plays an old adapter that declares nothing.
    controller : ControllerSettings
        Tuning of the plant's hold and hand-back loops.
    controller_position_error_m : float, m
        Error of the position the plant's controller believes (for its volume
        estimates): 0 for a controller that knows where its axis is.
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
    rest_force_n: float | None = None
    rest_mean_pa: float = 3.0e5
    declare_load: bool = True
    controller: ControllerSettings = field(default_factory=ControllerSettings)
    controller_position_error_m: float = 0.0
    release_silence_s: float = 0.5
    window_rate_hz: float = 1.0
    idle_integration_dt_s: float | None = None
    active_integration_dt_s: float | None = None

    def __post_init__(self) -> None:
        for name in ("idle_integration_dt_s", "active_integration_dt_s"):
            dt = getattr(self, name)
            if dt is not None and not (0.0 < dt <= 1e-2):
                raise ValueError(f"{name} must lie in (0, 0.01] s")
        if self.idle_mode not in ("vent", "hold"):
            raise ValueError("idle_mode must be 'vent' or 'hold'")
        vals = (self.rest_mean_pa, self.controller_position_error_m, self.idle_u_v)
        if not all(math.isfinite(v) for v in vals):
            raise ValueError("rest_mean_pa, controller_position_error_m, idle_u_v must be finite")
        if self.rest_force_n is not None and not math.isfinite(self.rest_force_n):
            raise ValueError("rest_force_n must be finite")


def _rest(config: PlantConfig, st: LinkSettings) -> tuple[float, float]:
    """Chamber pressures of the resting state (exhaust for a vented rest)."""
    if st.idle_mode == "vent":
        return config.exhaust_pressure_pa, config.exhaust_pressure_pa
    f0 = -config.external_force_n if st.rest_force_n is None else st.rest_force_n
    return rest_pressures(config, f0, st.rest_mean_pa)


def initial_state(
    config: PlantConfig, settings: LinkSettings, y0: float
) -> tuple[float, float, float, float]:
    """``(p_p0, p_n0, u_p0, u_n0)``: the plant at its controller's resting state, spools settled.

    A vented plant starts vented with its spools at neutral (the first sample sets
    the venting command); a pressurised one at its resting pressures with the
    commands that hold them (zero flow).
    """
    p_p, p_n = _rest(config, settings)
    if settings.idle_mode == "vent":
        return p_p, p_n, config.valve_p.u_neutral_v, config.valve_n.u_neutral_v
    ctl = PlantController(config, y0, "hold", (p_p, p_n), settings.idle_u_v, settings.controller)
    u_p, u_n = ctl.rest_command()
    return p_p, p_n, u_p, u_n


@dataclass
class CheckAccount:
    """What the adapter saw of one check (``stats`` → ``checks[check_id]``).

    Attributes
    ----------
    check_id : str
    granted_t : float or None
        Plant time of the grant.
    f0_n : float or None
        Pneumatic force at the grant from the pressure readings, N.
    first_command_t, released_t : float or None
        Plant times of the first applied command and of the hand-back.
    ticks : int
        Pressure samples from the first command to the release.
    late_ticks : int
        Of those, the samples at which no unexpired command drove the valves.
    release_reason : str
    true_f0_n, true_y0_m : float or None
        The simulator's true force and position at the grant (test hooks).
    local_max_abs_df_n, local_max_abs_dy_m : float
        Largest true ``|F − F0|`` (N) and ``|y − y0|`` (m) seen at the samples where
        the plant's controller drove the valves (deadline hold, hand-back), until
        the hand-back ended.
    handback_end_t : float or None
        Plant time at which the hand-back reached the resting state.
    """

    check_id: str
    granted_t: float | None = None
    f0_n: float | None = None
    first_command_t: float | None = None
    released_t: float | None = None
    ticks: int = 0
    late_ticks: int = 0
    release_reason: str = ""
    true_f0_n: float | None = None
    true_y0_m: float | None = None
    local_max_abs_df_n: float = 0.0
    local_max_abs_dy_m: float = 0.0
    handback_end_t: float | None = None

    def summary(self) -> dict[str, Any]:
        """JSON-ready view."""
        return dataclasses.asdict(self)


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
    plant : PlantLike, optional
        The plant to drive, already at :func:`initial_state` (a fleet slot); by default
        a one-run :class:`SimulatedPlant` is made.
    position_phase_s : float, s
        Plant time of the first position sample (a server of many actuators staggers
        them).
    """

    def __init__(
        self,
        config: PlantConfig,
        y0: float = 0.0,
        seed: int = 0,
        settings: LinkSettings | None = None,
        description: Mapping[str, Any] | None = None,
        plant: PlantLike | None = None,
        position_phase_s: float = 0.0,
    ) -> None:
        self.config = config
        self.settings = st = settings or LinkSettings()
        rest_p = _rest(config, st)
        if plant is None:
            p_p0, p_n0, u_p0, u_n0 = initial_state(config, st, y0)
            plant = SimulatedPlant(
                config, n=1, y0=y0, seed=seed, p_p0=p_p0, p_n0=p_n0, u_p0=u_p0, u_n0=u_n0
            )
        self.plant: PlantLike = plant
        self._rng = np.random.default_rng(seed + 7919)
        self.description: dict[str, Any] = (
            dict(description) if description is not None else describe(config)
        )
        vp, vn = self.description["valves"]["p"], self.description["valves"]["n"]
        self._limits = {
            "p": (float(vp["u_min_v"]), float(vp["u_max_v"]), float(vp["u_neutral_v"])),
            "n": (float(vn["u_min_v"]), float(vn["u_max_v"]), float(vn["u_neutral_v"])),
        }
        self._neutral = (self._limits["p"][2], self._limits["n"][2])
        self._lim6 = (*self._limits["p"], *self._limits["n"])
        self.controller = PlantController(
            config,
            y0 + st.controller_position_error_m,
            st.idle_mode,
            rest_p,
            st.idle_u_v,
            st.controller,
        )
        self._load = config.external_force_n if st.declare_load else None
        self._area = config.cylinder.piston_area_m2
        self._dt = 1.0 / config.sample_rate_hz
        self._seq = 0
        self._t_next_pressure = 0.0
        self._t_next_position = position_phase_s
        self._t_next_window = 0.0
        self.granted = False
        self._grant_at: float | None = None
        self._grant_until = math.inf
        self._requested_s = math.inf
        self.check_id: str | None = None
        self._controlled = False
        self._deadline: float | None = None  # t + valid_for_s of the command in force
        self._pending: list[tuple[float, ValveCommand | _Release]] = []
        self._last_cmd_t = -math.inf
        self._p_meas = (float(np.asarray(rest_p[0])), float(np.asarray(rest_p[1])))
        self._track: CheckAccount | None = None  # true excursions while the controller acts
        self.account: CheckAccount | None = None
        """The check being served, from its grant to its release."""
        self.accounts: dict[str, CheckAccount] = {}
        """Recent checks, by id (at most 32)."""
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
            "holds": 0,
            "handbacks": 0,
        }
        self.released_reasons: list[str] = []
        self._fine = (
            dataclasses.replace(config, integration_dt_s=st.active_integration_dt_s)
            if st.active_integration_dt_s is not None
            else config
        )
        self._coarse = (
            dataclasses.replace(config, integration_dt_s=st.idle_integration_dt_s)
            if st.idle_integration_dt_s is not None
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

    @property
    def mode(self) -> Mode:
        """What drives the valves now (service, vent, hold, hand-back)."""
        return self.controller.mode

    @property
    def last_pressures(self) -> tuple[float, float]:
        """The newest pressure readings ``(p_p, p_n)``, Pa abs."""
        return self._p_meas

    def _use_substep(self, fine: bool) -> None:
        # The plant reads config.integration_dt_s at every advance.
        self.plant.config = self._fine if fine else self._coarse

    def _settle_substep(self) -> None:
        """Coarse substeps only for the vented, idle plant (the stuck piston at exhaust)."""
        busy = self._grant_at is not None or self.granted or self.controller.mode is not Mode.VENT
        self._use_substep(busy)

    def _apply_idle(self) -> None:
        """The resting command at once (vent, or the zero-flow hold of a pressurised rest)."""
        ctl = self.controller
        ctl.mode = Mode.VENT if ctl.rest == "vent" else Mode.HOLD
        if ctl.mode is Mode.HOLD:
            ctl.hold(*ctl.rest_p)
        u_p, u_n = ctl.rest_command()
        self.plant.set_valves(u_p, u_n)
        self._settle_substep()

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
        at = max(arrival_t, self.plant.t)
        pending = self._pending
        pending.append((at, cmd))
        if len(pending) > 1 and pending[-2][0] > at:
            pending.sort(key=lambda x: x[0])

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
                    self._settle_substep()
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

    def quiet_until(self) -> float:
        """Plant time before which nothing happens but integration with the held valve
        commands and pressure samples (no command, deadline, release, grant, position or
        window message, no controller loop): a real-time owner may then integrate this
        actuator in bulk and call :meth:`pressure_tick` and :meth:`position_tick`
        instead of :meth:`advance_to` and :meth:`emit_due`."""
        if self.controller.mode in (Mode.HOLD, Mode.HANDBACK) or self.settings.lost_sample_fraction:
            return -math.inf
        t = self._t_next_window  # position samples: see position_tick
        if self._grant_at is not None:
            t = min(t, self._grant_at)
        if self._pending:
            t = min(t, self._pending[0][0])
        if self._controlled or self.granted:
            t = min(t, self._grant_until, self._last_cmd_t + self.settings.release_silence_s)
            if self._deadline is not None:
                t = min(t, self._deadline)
        return t

    def command_horizon(self) -> float:
        """Plant time before which this actuator's only events are valve commands and
        integration, or −inf if a command must go through :meth:`submit`.

        While the service drives the valves (a command in force, nothing pending, no
        local loop) a real-time owner may apply a tick's commands in bulk
        (:meth:`~plant_adapter.sim.fleet.PlantFleet.apply_commands`, which is
        :meth:`advance_to` for that case) up to a tick that ends before this horizon
        and the command deadlines, then book them with :meth:`commit_commands`. The
        silence rule is taken from the last command before the tick (conservative).
        """
        if (
            self._deadline is None
            or self._pending
            or not self._controlled
            or self.controller.mode is not Mode.SERVICE
            or self._grant_at is not None
            or self.settings.lost_sample_fraction
        ):
            return -math.inf
        return min(
            self._t_next_window,
            self._grant_until,
            self._last_cmd_t + self.settings.release_silence_s,
        )

    def hold_horizon(self) -> float:
        """Plant time before which this actuator's only events are integration, pressure
        and position samples and its controller's hold loop, or −inf.

        While the plant's controller holds the chambers (after a deadline, or resting
        pressurised) with nothing pending, a real-time owner may integrate and sample
        it in bulk up to a tick before this horizon, book each sample with
        :meth:`pressure_tick`, run the loop's compiled copy
        (:func:`~plant_adapter.sim.fleet_commands.apply_holds`) on
        :meth:`hold_inputs` and book it with :meth:`hold_commit`: that is
        :meth:`advance_to` and :meth:`emit_due` for this case.
        """
        if (
            self.controller.mode is not Mode.HOLD
            or self.controller.open_loop  # a dead sensor: not the loops' compiled copy
            or self._deadline is not None
            or self._pending
            or self._grant_at is not None
            or self.settings.lost_sample_fraction
        ):
            return -math.inf
        t = self._t_next_window
        if self._controlled or self.granted:
            t = min(t, self._grant_until, self._last_cmd_t + self.settings.release_silence_s)
        return t

    def hold_inputs(self) -> tuple[float, ...]:
        """What the hold loop's compiled copy reads: the sample period, the controller's
        :attr:`~plant_adapter.sim.controller.PlantController.hold_state`, and the check's
        tracking of true excursions ``(on, F0, y0, max |F − F0|, max |y − y0|)``."""
        tr = self._track
        on = tr is not None and tr.true_f0_n is not None and tr.true_y0_m is not None
        if tr is None or not on:
            return (self._dt, *self.controller.hold_state, 0.0, 0.0, 0.0, 0.0, 0.0)
        return (
            self._dt,
            *self.controller.hold_state,
            1.0,
            tr.true_f0_n or 0.0,
            tr.true_y0_m or 0.0,
            tr.local_max_abs_df_n,
            tr.local_max_abs_dy_m,
        )

    def hold_commit(self, i_p: float, i_n: float, max_df: float, max_dy: float) -> None:
        """Book a sample of the compiled hold loop: its integrals and the tracked excursions."""
        self.controller.set_integrals(i_p, i_n)
        tr = self._track
        if tr is not None:
            tr.local_max_abs_df_n = max_df
            tr.local_max_abs_dy_m = max_dy

    @property
    def deadline(self) -> float | None:
        """Plant time at which the command in force expires (None: no command in force)."""
        return self._deadline

    @property
    def limits(self) -> tuple[float, float, float, float, float, float]:
        """``(u_min, u_max, u_neutral)`` of the P valve then the N valve, V (the description's)."""
        return self._lim6

    def commit_commands(
        self, applied: int, clamped: int, late: int, deadline: float, last_t: float
    ) -> float:
        """Book commands applied in bulk (:meth:`command_horizon`), or too late for a held
        actuator (:meth:`hold_horizon`); returns :meth:`quiet_until`.

        Parameters
        ----------
        applied, clamped, late : int
            Commands applied, of which clamped; commands that arrived after their deadline.
        deadline : float, s
            Deadline of the command in force now.
        last_t : float, s
            Plant time at which the last of them was applied (ignored if none was).
        """
        c = self.counters
        if applied:
            c["commands"] += applied
            self._deadline = deadline
            self._last_cmd_t = last_t
            if clamped:
                c["clamped"] += clamped
        if late:
            c["late"] += late
        if self._deadline is None:  # held: the loops run at every sample
            return -math.inf
        return min(
            self._t_next_window,
            self._grant_until,
            self._last_cmd_t + self.settings.release_silence_s,
            self._deadline,
        )

    def advance_to(self, t_end: float) -> None:
        """Integrate the plant to ``t_end``, switching commands and releases at their times."""
        plant = self.plant
        pending = self._pending
        while True:
            t = plant.t
            if t >= t_end - 1e-12:
                return
            nxt = t_end
            if pending and pending[0][0] < nxt:
                nxt = max(pending[0][0], t)
            deadline = self._deadline
            if deadline is not None and self._controlled:
                if t < deadline < nxt:
                    nxt = deadline
            if nxt > t:
                plant.advance(nxt - t)
                t = plant.t
            while pending and pending[0][0] <= t + 1e-12:
                _, item = pending.pop(0)
                if isinstance(item, _Release):
                    self.release(item.reason)
                else:
                    self._apply(item, t)
            deadline = self._deadline
            if deadline is not None and self._controlled:
                if t >= deadline - 1e-12:
                    # Closed centre now; the hold loop takes over at the next sample.
                    plant.set_valves(*self._neutral)
                    self.counters["expired"] += 1
                    self.counters["holds"] += 1
                    self.controller.hold(*self._p_meas)
                    self._deadline = None
            if (self._controlled or self.granted) and (
                t - self._last_cmd_t > self.settings.release_silence_s
            ):
                self._release_local("no command for 0.5 s")

    def _apply(self, cmd: ValveCommand, t: float) -> None:
        if not self.granted:
            self.counters["ignored_not_granted"] += 1
            return
        left = cmd.t + cmd.valid_for_s - t
        if left < -1e-12 or (
            left < self._dt - 1e-12 and self._controlled and self.controller.mode is Mode.HOLD
        ):
            # past its deadline; or, while the controller holds the chambers after one, with
            # less than a sample period left: it would pre-empt the hold for less than a
            # sample and expire to a closed centre that is not closed (a valve's null
            # offset). Commands that each came at their deadline (a loop 20 ms behind from
            # the start) so left the chambers without a loop: pistons slid 0.8–6.6 mm.
            self.counters["late"] += 1
            return
        lo_p, hi_p, mid_p, lo_n, hi_n, mid_n = self._lim6
        u_p, u_n = cmd.u_p, cmd.u_n
        clamped = False
        if not lo_p <= u_p <= hi_p:  # out of range or NaN
            u_p, clamped = (mid_p if not math.isfinite(u_p) else min(max(u_p, lo_p), hi_p)), True
        if not lo_n <= u_n <= hi_n:
            u_n, clamped = (mid_n if not math.isfinite(u_n) else min(max(u_n, lo_n), hi_n)), True
        if clamped:
            self.counters["clamped"] += 1
        self.counters["commands"] += 1
        if not self._controlled:
            self._controlled = True
            if self.account is not None and self.account.first_command_t is None:
                self.account.first_command_t = t
        if self.controller.mode is not Mode.SERVICE:
            self.controller.service()
            self._use_substep(True)
        self._deadline = cmd.t + cmd.valid_for_s
        self._last_cmd_t = t
        self.plant.set_valves(u_p, u_n)

    def _release_local(self, reason: str) -> None:
        """The plant's controller takes the valves back: closed centre at once, then the
        hand-back loops from the next sample on; the window ends."""
        self._controlled = False
        self._deadline = None
        self._pending.clear()
        self.granted = False
        self._grant_until = math.inf
        self.check_id = None
        t = self.t
        self.plant.set_valves(*self._neutral)
        self.controller.hand_back(t, *self._p_meas)
        self._use_substep(True)
        if self.account is not None:
            self.account.released_t = t
            self.account.release_reason = reason
            self.account = None
        self.counters["releases"] += 1
        self.counters["handbacks"] += 1
        self.released_reasons.append(reason)
        # said twice: the service believes a lone revocation only on more evidence
        # (docs/protocol.md, "No single message decides")
        revoked = WindowState(t=t, granted=False, load_n=self._load)
        self.outbox += [revoked, revoked]

    def _open_account(self, check_id: str, t: float) -> None:
        acc = CheckAccount(
            check_id,
            granted_t=t,
            f0_n=self._area * (self._p_meas[0] - self._p_meas[1]),
            true_f0_n=self._true_force(),
            true_y0_m=self.true_y,
        )
        self.account = self._track = acc
        self.accounts[check_id] = acc
        while len(self.accounts) > _KEEP_ACCOUNTS:
            self.accounts.pop(next(iter(self.accounts)))

    def _sampled(self, t: float, p_p: float, p_n: float) -> None:
        """Book-keeping of one pressure sample: the readings, the check's ticks."""
        self._p_meas = (p_p, p_n)
        acc = self.account
        if acc is not None and acc.first_command_t is not None:
            acc.ticks += 1
            if self._deadline is None:
                acc.late_ticks += 1

    @property
    def next_pressure_t(self) -> float:
        """Scheduled plant time of the next pressure sample (its ``t``)."""
        return self._t_next_pressure

    def pressure_tick(self, p_p: float, p_n: float) -> tuple[int, float, float]:
        """A sample of a quiet (:meth:`quiet_until`) or held (:meth:`hold_horizon`)
        actuator, due now, whose readings the owner measured: ``(seq, t of this sample,
        t of the next)``."""
        seq = self._seq
        self._seq = seq + 1
        t = self._t_next_pressure
        self._t_next_pressure = t + self._dt
        self._p_meas = (p_p, p_n)
        acc = self.account
        if acc is not None and acc.first_command_t is not None:
            acc.ticks += 1
            if self._deadline is None:  # held: no unexpired command drives the valves
                acc.late_ticks += 1
        return seq, t, t + self._dt

    def position_tick(self, t: float) -> float | None:
        """At a quiet tick: the position reading if a position sample is due at ``t``."""
        if t < self._t_next_position - 1e-12:
            return None
        self._t_next_position += 1.0 / self.settings.position_rate_hz
        return float(self.plant.measure_position()[0])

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
            if self.check_id is not None:
                self._open_account(self.check_id, t)
            out.append(WindowState(t=t, granted=True, load_n=self._load))
        if self.granted and t >= self._grant_until - 1e-12:
            self._release_local("window duration elapsed")
            out.extend(self.outbox)
            self.outbox.clear()
        if t >= self._t_next_pressure - 1e-12:
            t_s = self._t_next_pressure  # the sample's scheduled time: t to rounding
            self._t_next_pressure = t_s + self._dt
            seq = self._seq
            self._seq += 1
            ctl = self.controller
            lost = self._rng.random() < self.settings.lost_sample_fraction
            if lost:
                self.counters["lost_samples"] += 1
            if not lost or ctl.mode in (Mode.HOLD, Mode.HANDBACK):
                pp, pn = self.plant.measure_pressures()
                p_p, p_n = float(pp[0]), float(pn[0])
                self._sampled(t_s, p_p, p_n)
                if not lost:
                    out.append(PressureSample(t=t_s, seq=seq, p_p=p_p, p_n=p_n))
                if ctl.mode is not Mode.SERVICE:
                    self._control(t_s, p_p, p_n)
        if t >= self._t_next_position - 1e-12:
            self._t_next_position += 1.0 / self.settings.position_rate_hz
            kind = self.config.sensors.position_kind
            value = float(self.plant.measure_position()[0])
            out.append(PositionSample(t=t, kind=kind, value=value))
        if t >= self._t_next_window - 1e-12:
            self._t_next_window += 1.0 / self.settings.window_rate_hz
            out.append(WindowState(t=t, granted=self.granted, load_n=self._load))
        return out

    def _true_force(self) -> float:
        pl = self.plant
        return self._area * float(pl.p_p[0] - pl.p_n[0])

    def _control(self, t: float, p_p: float, p_n: float) -> None:
        """One sample of the plant's controller (hold, hand-back, rest)."""
        ctl = self.controller
        was = ctl.mode
        tr = self._track
        if tr is not None and was is not Mode.SERVICE:
            if tr.true_f0_n is not None and tr.true_y0_m is not None:
                df = abs(self._true_force() - tr.true_f0_n)
                dy = abs(self.true_y - tr.true_y0_m)
                tr.local_max_abs_df_n = max(tr.local_max_abs_df_n, df)
                tr.local_max_abs_dy_m = max(tr.local_max_abs_dy_m, dy)
        u = ctl.update(t, self._dt, p_p, p_n)
        if u is not None and (was is not Mode.VENT or ctl.handback_ended == t):
            self.plant.set_valves(u[0], u[1])
        if was is not ctl.mode:
            self._settle_substep()
            if was is Mode.HANDBACK and tr is not None:
                tr.handback_end_t = t
                self._track = None
