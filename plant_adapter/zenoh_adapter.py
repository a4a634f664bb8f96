"""The plant adapter over Zenoh: simulated actuators speaking PROTOCOL.md in real time.

:class:`PlantAdapter` serves one or many simulated actuators on one session.
Each actuator is a :class:`~plant_adapter.sim.adapter_core.SimActuator` (the
same adapter semantics as the in-process :class:`~plant_adapter.sim.inprocess.SimLink`,
safe hand-back included) on one slot of a
:class:`~plant_adapter.sim.fleet.PlantFleet`: the physics of every actuator is
integrated in one compiled call per tick, each with its own parameters
(≈ 0.2 µs per actuator and 0.2 ms substep, so fifty actuators checking at once
cost ≈ 50 µs of physics per 1 ms tick).

Per actuator it declares:

* liveliness token ``plant/<aid>`` (last, once everything else is ready; on stop it goes
  first, and the data flows on for ``shutdown_grace_s``);
* publishers ``pressure`` (REAL_TIME, BLOCK, not express: the loop's input; the
  check needs every sample, a lost one is a ``seq`` gap, and a run of them aborts it),
  ``position`` and ``window`` (INTERACTIVE_HIGH; window BLOCK, it must arrive);
* subscribers ``window/request``, ``valves`` and ``valves/release``, whose
  callbacks decode and queue (a payload that fails to decode is counted and
  dropped; no callback calls Zenoh);
* queryables ``info`` (the actuator description) and ``stats`` (extension:
  counters, per-check accounts and latencies, the loop's real-time factor).

Timing: one loop thread paces every actuator by a monotonic deadline schedule,
plant time ``t = wall − epoch``. After a host stall it catches up by
simulating and publishing the missed samples at once, so the plant's ``t``
stays regular; if it falls more than ``max_lag_s`` behind it rebases the epoch
(counted as an overrun) rather than chase the wall clock for ever. A command
takes effect at its arrival: its wall arrival time (with ``measure_latency``, when
Zenoh's callback took it, so that a stall of this loop does not delay a command that
came in time; otherwise when the loop drained it) maps to plant time through
the newest published sample (``t_newest + arrival − published_at``, which is
``arrival − epoch`` on schedule) and the simulation integrates up to it before
switching the valves. While the loop is behind, the simulated world has not
got further than its newest sample; mapping through it keeps the simulator's
own lag from being charged to the service as late commands.

Per tick, an actuator that is *quiet* (:meth:`SimActuator.quiet_until`: no
message, deadline, grant, position or window event and no local control loop
before the tick) costs only its pressure sample: integrated in bulk, read by
the fleet's vectorised sensor model, its payload formatted directly and put.
The others go through :meth:`SimActuator.advance_to` and
:meth:`SimActuator.emit_due`.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import queue
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from json.scanner import make_scanner
from typing import Any, Literal, cast

import numpy as np
import zenoh

from service.core.errors import SampleError
from service.core.types import PositionSample, PressureSample, ValveCommand
from service.protocol import (
    DropCounter,
    Release,
    WindowRequest,
    decode_release,
    decode_valves,
    decode_window_request,
    encode,
    encode_window,
)
from service.protocol.handles import undeclare
from service.protocol.keys import PlantKeys, validate_aid

from .sim.adapter_core import (
    CheckAccount,
    Event,
    LinkSettings,
    SimActuator,
    WindowPolicy,
    initial_state,
)
from .sim.characterise import describe
from .sim.config import PlantConfig, SensorConfig, reference_bench
from .sim.fleet import PlantFleet
from .sim.fleet_commands import apply_commands, apply_holds, compiled_valves
from .sim.fleet_commands import warm_up as _warm_up_commands

__all__ = [
    "ActuatorSpec",
    "AdapterSettings",
    "PlantAdapter",
    "LoopStats",
    "describe_cached",
    "parse_valves",
]

log = logging.getLogger(__name__)

_RING = 8192
_VALVES_FIFO = 65536  # commands queued between two ticks, at most

_MAX_REQUEST_BYTES = 4096
ANSWER_BUDGET_S = 5e-3
"""A late tick is the plant's own (``late_ticks_plant_behind``) when the service had less
than this to answer every sample whose command could have covered it: issue 8's bound on a
command's p99 latency."""
_KEEP_CHECKS = 32
_EPS = 1e-12  # plant-time tolerance of the adapter core's comparisons

# json.loads' own (C) scanner, without its wrapper (typeshed types the context too narrowly)
_SCAN = make_scanner(cast(Any, json.JSONDecoder()))

Valves = tuple[float, int, float, float, float]
"""A valve command as ``(t, seq, u_p, u_n, valid_for_s)``."""
_Command = tuple[float, float, float, float, Valves]  # (arrival, deadline, u_p, u_n, command)


def parse_valves(raw: bytes) -> Valves | None:
    """The valve command ``raw`` in its usual form, or None.

    The fast path of :func:`~service.protocol.decode_valves`: one call of the json
    module's scanner, then type and range checks, and no object built. It accepts
    a subset of what ``decode_valves`` accepts, with the same values: a JSON
    object without surrounding white space whose ``t``, ``u_p``, ``u_n`` and
    ``valid_for_s`` are JSON floats and whose ``seq`` is a JSON integer, all within
    PROTOCOL.md's ranges (``tests/sim/test_sim_adapter.py``). Anything else gives
    None, and ``decode_valves`` then decides (and says why it drops).

    Parameters
    ----------
    raw : bytes
        The payload.

    Returns
    -------
    tuple or None
        ``(t, seq, u_p, u_n, valid_for_s)``.
    """
    try:
        text = raw.decode()
        o, end = _SCAN(text, 0)
    except Exception:  # noqa: BLE001 - decode_valves says why
        return None
    if end != len(text) or type(o) is not dict:
        return None
    t, seq, u_p, u_n, vf = (o.get(k) for k in ("t", "seq", "u_p", "u_n", "valid_for_s"))
    if (
        type(t) is float
        and 0.0 <= t < math.inf  # also refuses NaN
        and type(seq) is int
        and seq >= 0
        and type(u_p) is float
        and -1e3 <= u_p <= 1e3
        and type(u_n) is float
        and -1e3 <= u_n <= 1e3
        and type(vf) is float
        and 0.0 <= vf <= 10.0
    ):
        return t, seq, u_p, u_n, vf
    return None


@dataclass(frozen=True)
class ActuatorSpec:
    """One simulated actuator.

    Parameters
    ----------
    aid : str
        Actuator id.
    y0_m : float, m
        True piston position (within ±half stroke).
    sensor : {"incremental", "absolute"}
        Position sensor kind.
    incremental_offset_m : float, m
        Power-up offset of an incremental encoder (``absolute = value + offset``).
    absolute_bias_m : float, m
        Bias of an absolute sensor (a fault if beyond the tolerance).
    window_policy : {"always", "never", "busy"}
        How the plant's controller answers window requests.
    busy_s : float, s
        Grant delay of the ``busy`` policy.
    seed : int
        Sensor-noise seed.
    changes : mapping
        :meth:`PlantConfig.with_changes` arguments (``section__field = value``).
    load_n : float, N
        External axial force on the piston, positive towards +y (a weight W on a
        vertical axis pulling towards −y: ``−W``); the plant's ``external_force_n``.
    idle_mode : {"vent", "hold"}, optional
        The plant controller's resting state (the adapter's default if None);
        ``hold`` rests pressurised at ``rest_force_n`` (default ``−load_n``, which
        carries the load) and ``rest_mean_pa``.
    rest_force_n : float, optional, N
        F0 of a pressurised rest.
    rest_mean_pa : float, optional, Pa abs
        Mean chamber pressure of a pressurised rest.
    declare_load : bool, optional
        Whether the window messages carry ``load_n`` (False: an old adapter).
    """

    aid: str
    y0_m: float = 0.0
    sensor: Literal["incremental", "absolute"] = "incremental"
    incremental_offset_m: float = 0.0
    absolute_bias_m: float = 0.0
    window_policy: WindowPolicy = "always"
    busy_s: float = 2.0
    seed: int = 0
    changes: Mapping[str, Any] = field(default_factory=dict)
    load_n: float = 0.0
    idle_mode: Literal["vent", "hold"] | None = None
    rest_force_n: float | None = None
    rest_mean_pa: float | None = None
    declare_load: bool | None = None

    def __post_init__(self) -> None:
        validate_aid(self.aid)
        if self.idle_mode not in (None, "vent", "hold"):
            raise ValueError(f"{self.aid}: idle_mode must be 'vent' or 'hold'")
        for o in (self.rest_force_n, self.rest_mean_pa):
            if o is not None and not math.isfinite(o):
                raise ValueError(f"{self.aid}: rest_force_n and rest_mean_pa must be finite")
        if not math.isfinite(self.load_n):
            raise ValueError(f"{self.aid}: load_n must be finite")
        if self.sensor not in ("incremental", "absolute"):
            raise ValueError(f"{self.aid}: sensor must be 'incremental' or 'absolute'")
        if self.window_policy not in ("always", "never", "busy"):
            raise ValueError(f"{self.aid}: window_policy must be always, never or busy")
        for v in (self.y0_m, self.incremental_offset_m, self.absolute_bias_m, self.busy_s):
            if not math.isfinite(v):
                raise ValueError(f"{self.aid}: positions and times must be finite")

    def plant_config(self) -> PlantConfig:
        """The simulated plant of this actuator."""
        cfg = reference_bench(**dict(self.changes)) if self.changes else reference_bench()
        extra = {} if self.load_n == 0.0 else {"external_force_n": self.load_n}
        return cfg.with_changes(
            aid=self.aid,
            sensors__position_kind=self.sensor,
            sensors__incremental_offset_m=self.incremental_offset_m,
            sensors__absolute_bias_m=self.absolute_bias_m,
            **extra,
        )

    def link_settings(self, base: LinkSettings) -> LinkSettings:
        """``base`` with this actuator's window policy and resting state."""
        own: dict[str, Any] = {"window_policy": self.window_policy, "busy_s": self.busy_s}
        for name in ("idle_mode", "rest_force_n", "rest_mean_pa", "declare_load"):
            v = getattr(self, name)
            if v is not None:
                own[name] = v
        return dataclasses.replace(base, **own)


@dataclass(frozen=True)
class AdapterSettings:
    """The whole adapter.

    Parameters
    ----------
    actuators : sequence of ActuatorSpec
        What to serve (ids must be unique).
    prefix : str
        Plant key prefix.
    link : LinkSettings
        Adapter behaviour shared by every actuator (position rate, idle mode, ...);
        the window policy comes from each :class:`ActuatorSpec`. By default the
        plant integrates with 0.2 ms substeps from a window request until the
        valves are handed back, and with 1 ms substeps otherwise (the vented,
        stuck piston at equilibrium): on the reference bench a check's estimate
        is the same to 1 µm at 0.1 and 0.2 ms, and the real-time loop has half
        the work (``docs/adapter.md``).
    max_lag_s : float, s
        Rebase the epoch when the loop falls further behind than this.
    report_interval_s : float, s
        Wall time between two real-time log lines (and the window of
        ``real_time_factor``).
    measure_latency : bool
        Time each valve command at its arrival, in a callback subscriber beside the
        FIFO channel that carries the commands to the loop: the ``latency`` of
        ``stats`` (publication of a pressure sample → arrival of its command), as a
        bare Zenoh ping-pong times it. Off, only the time at which the loop takes the
        command (``latency_drain``, up to a tick later) is measured; on, every
        command also wakes a Zenoh thread that takes the GIL.
    shutdown_grace_s : float, s
        On stop, the liveliness tokens go first and the plant goes on publishing this
        long before the adapter closes: a service sees the actuators leave while their
        data is still fresh (a check ends "disappeared", not "stale"), and its release
        reaches the adapter before the valves go back to the plant's controller.
    """

    actuators: tuple[ActuatorSpec, ...]
    prefix: str = "plant"
    link: LinkSettings = field(
        default_factory=lambda: LinkSettings(
            idle_integration_dt_s=1e-3, active_integration_dt_s=2e-4
        )
    )
    max_lag_s: float = 0.5
    report_interval_s: float = 10.0
    measure_latency: bool = False
    shutdown_grace_s: float = 0.2

    def __post_init__(self) -> None:
        PlantKeys(self.prefix)
        aids = [a.aid for a in self.actuators]
        if not aids:
            raise ValueError("the adapter needs at least one actuator")
        if len(set(aids)) != len(aids):
            raise ValueError(f"actuator ids must be unique: {aids}")
        if self.link.position_rate_hz < 50.0:
            raise ValueError("position_rate_hz must be >= 50 Hz (PROTOCOL.md)")
        if self.max_lag_s <= 0:
            raise ValueError("max_lag_s must be > 0")
        if not 0.0 <= self.shutdown_grace_s <= 5.0:
            raise ValueError("shutdown_grace_s must be within [0, 5] s")
        if not self.report_interval_s > 0:
            raise ValueError("report_interval_s must be > 0")


_DESCRIPTIONS: dict[PlantConfig, dict[str, Any]] = {}


def describe_cached(config: PlantConfig) -> dict[str, Any]:
    """:func:`~plant_adapter.sim.characterise.describe`, reusing the valve tables of
    actuators that differ only in their id and position sensor."""
    key = dataclasses.replace(config, aid="x", sensors=SensorConfig())
    base = _DESCRIPTIONS.get(key)
    if base is None:
        base = _DESCRIPTIONS[key] = describe(key)
    out = dict(base)
    out["aid"] = config.aid
    out["position_sensor"] = {
        "kind": config.sensors.position_kind,
        "resolution_m": config.sensors.position_resolution_m,
    }
    return out


@dataclass
class _CheckStats:
    check_id: str
    latencies: list[float] = field(default_factory=list)  # at arrival (measure_latency)
    drain_latencies: list[float] = field(default_factory=list)  # when the loop took it
    missed: int = 0
    received: int = 0
    late_seen: int = 0  # the core's late_ticks of this check at the last look
    plant_late: int = 0  # of them, the plant's own (:meth:`PlantAdapter._late_tick`)


class _Served:
    """One actuator's simulation, declarations and statistics."""

    def __init__(self, spec: ActuatorSpec, base: LinkSettings, index: int) -> None:
        self.spec = spec
        self.aid = spec.aid
        self.index = index
        self.config = spec.plant_config()
        self.link = spec.link_settings(base)
        self.core: SimActuator
        self.info = b""
        self.drops = DropCounter()
        self.pub_seq = [-1] * _RING  # seq and wall time of the recent publications
        self.pub_wall = [0.0] * _RING
        self.arr_seq = [-1] * _RING  # seq and wall time of the commands' arrivals, as
        self.arr_wall = [0.0] * _RING  # the measure_latency callback saw them
        self.checks: dict[str, _CheckStats] = {}
        self.current: _CheckStats | None = None
        self.received = {
            "valves": 0,
            "window_requests": 0,
            "releases": 0,
            "unmatched": 0,
            "second_source": 0,
        }
        self.cmd_seq = -1  # newest seq commanded (the double-drive detector in _drain)
        self.last_vf = 0.02  # valid_for_s of the newest command
        self.period = 1.0 / self.config.sample_rate_hz
        self.last_t = -math.inf  # plant time and wall time of the newest published sample
        self.last_wall = -math.inf
        self.decls: list[Any] = []
        self.pubs: dict[str, zenoh.Publisher] = {}
        self.put_pressure: Callable[[str], None] | None = None
        self.token: zenoh.LivelinessToken | None = None
        self.position_head = f',"kind":"{self.config.sensors.position_kind}","value":'

    def attach(self, fleet: PlantFleet) -> None:
        """The adapter core on this actuator's fleet slot."""
        self.core = SimActuator(
            self.config,
            y0=self.spec.y0_m,
            seed=self.spec.seed,
            settings=self.link,
            description=describe_cached(self.config),
            plant=fleet.slot(self.index),
            # position samples of neighbouring actuators fall on different ticks
            position_phase_s=(self.index % 10) / self.config.sample_rate_hz,
        )
        self.info = encode(self.core.description)

    def stats_for(self, check_id: str) -> _CheckStats:
        st = self.checks.get(check_id)
        if st is None:
            st = self.checks[check_id] = _CheckStats(check_id)
            while len(self.checks) > _KEEP_CHECKS:
                self.checks.pop(next(iter(self.checks)))
        return st


@dataclass
class LoopStats:
    """Timing of the real-time loop.

    Attributes
    ----------
    real_time_factor : float or None
        Simulated seconds per wall second over the last report window (1.0 when the
        loop keeps up; less when it lags or rebases).
    real_time_factor_min : float or None
        The smallest ``real_time_factor`` of any report window so far.
    busy_fraction : float or None
        Share of the wall time the loop spent working (not waiting) in that window.
    capacity : float or None
        Simulated seconds per second of work: how much faster than real time the
        loop could run (``real_time_factor / busy_fraction``).
    tick_us : dict
        Median, p99 and max of the work per tick in that window, µs.
    loop_cpu, process_cpu : float or None
        CPU seconds per wall second in that window of the loop thread and of the
        whole process (Zenoh's threads included). Work that is not CPU (a put
        blocked by a slow subscriber, a host that gives the loop no core) is busy
        time but not loop CPU.
    """

    real_time_factor: float | None = None
    real_time_factor_min: float | None = None
    busy_fraction: float | None = None
    capacity: float | None = None
    tick_us: dict[str, float | None] = field(default_factory=dict)
    loop_cpu: float | None = None
    process_cpu: float | None = None
    ticks: int = 0
    window_s: float = 0.0

    def as_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


Inbound = WindowRequest | Release


def _first(x: tuple[float, ...]) -> float:
    return x[0]


def _summary(lat: Sequence[float]) -> dict[str, float | int | None]:
    if not lat:
        return {"n": 0, "median_s": None, "p99_s": None, "max_s": None}
    a = np.asarray(lat)
    return {
        "n": int(a.size),
        "median_s": float(np.median(a)),
        "p99_s": float(np.percentile(a, 99)),
        "max_s": float(a.max()),
    }


class PlantAdapter:
    """Simulated actuators on one Zenoh session (module docstring).

    Parameters
    ----------
    session : zenoh.Session
        An open session, owned by the caller.
    settings : AdapterSettings
        What to serve and how.
    clock : callable
        Monotonic wall clock (seconds).

    Examples
    --------
    ::

        with zenoh.open(conf) as session, PlantAdapter(session, settings) as adapter:
            adapter.run(stop_event)
    """

    def __init__(
        self,
        session: zenoh.Session,
        settings: AdapterSettings,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.session = session
        self.settings = settings
        self.keys = PlantKeys(settings.prefix)
        self.clock = clock
        self.served = [_Served(spec, settings.link, i) for i, spec in enumerate(settings.actuators)]
        init = [initial_state(x.config, x.link, x.spec.y0_m) for x in self.served]
        self.fleet = PlantFleet(
            [x.config for x in self.served],
            y0=[x.spec.y0_m for x in self.served],
            seeds=[x.spec.seed for x in self.served],
            p_p0=[a[0] for a in init],
            p_n0=[a[1] for a in init],
            u_p0=[a[2] for a in init],
            u_n0=[a[3] for a in init],
        )
        for x in self.served:
            x.attach(self.fleet)
        self._compiled = compiled_valves(self.fleet).tolist()  # may take the compiled path
        self._limits = np.array([x.core.limits for x in self.served])
        self._hold_params = np.array([x.core.controller.hold_params() for x in self.served])
        _warm_up_commands()
        n = len(self.served)
        self._quiet = np.full(n, -math.inf)  # SimActuator.quiet_until of each actuator
        self._due = np.zeros(n)  # SimActuator.next_due of each actuator
        self._tp = np.zeros(n)  # SimActuator.next_pressure_t of each actuator
        self._by_aid = {s.aid: s for s in self.served}
        self._inbox: queue.SimpleQueue[tuple[_Served, Inbound]] = queue.SimpleQueue()
        self._queries: queue.Queue[tuple[_Served, str, zenoh.Query] | None] = queue.Queue()
        self._lock = threading.Lock()
        self._epoch = 0.0
        self.overruns = 0
        self.max_lag_s = 0.0
        self._query_thread: threading.Thread | None = None
        self._decls: list[Any] = []
        self._valves_sub: Any = None
        self._valves_key = (len(self.keys.prefix) + 1, -len("/valves"))  # aid = key[a:b]
        # this tick's commands of each actuator: (plant time of arrival, deadline, u_p, u_n,
        # the command)
        self._commands: dict[int, list[_Command]] = {}
        self._open = False
        self.loop = LoopStats()
        self._ticks_us: list[float] = []

    # ------------------------------------------------------------ lifetime
    def open(self) -> PlantAdapter:
        """Declare publishers, subscribers and queryables, then the liveliness tokens."""
        if self._open:
            return self
        self._open = True
        self._query_thread = threading.Thread(
            target=self._query_loop, name="plant-queries", daemon=True
        )
        self._query_thread.start()
        try:
            for s in self.served:
                self._declare(s)
            self._declare_inbound()
            for s in self.served:
                s.token = self.session.liveliness().declare_token(self.keys.token(s.aid))
        except Exception:
            self.close()
            raise
        log.info("serving %s", ", ".join(s.aid for s in self.served))
        return self

    def _declare(self, s: _Served) -> None:
        k, aid, ses = self.keys, s.aid, self.session
        json_enc = zenoh.Encoding.APPLICATION_JSON
        # Not express: an express put writes to the socket in the calling thread
        # (~50 µs median, 0.6 ms p99 here, against ~9 µs queued), which at 1 kHz and
        # several actuators would eat the loop's budget; Zenoh's tx task sends a
        # queued message at once when the link is idle (batching only under load).
        # BLOCK, not DROP: a starved host made DROP lose runs of 50 samples (a gap
        # that aborts a check); blocking only delays this loop, and its lag is not
        # charged to the service (see _drain).
        s.pubs["pressure"] = ses.declare_publisher(
            k.pressure(aid),
            encoding=json_enc,
            priority=zenoh.Priority.REAL_TIME,
            congestion_control=zenoh.CongestionControl.BLOCK,
        )
        s.put_pressure = s.pubs["pressure"].put
        s.pubs["position"] = ses.declare_publisher(
            k.position(aid),
            encoding=json_enc,
            priority=zenoh.Priority.INTERACTIVE_HIGH,
            congestion_control=zenoh.CongestionControl.DROP,
        )
        s.pubs["window"] = ses.declare_publisher(
            k.window(aid),
            encoding=json_enc,
            priority=zenoh.Priority.INTERACTIVE_HIGH,
            congestion_control=zenoh.CongestionControl.BLOCK,
            express=True,
        )
        s.decls += [
            ses.declare_queryable(k.info(aid), self._on_query(s, "info")),
            ses.declare_queryable(k.stats(aid), self._on_query(s, "stats")),
        ]

    def _declare_inbound(self) -> None:
        """One wildcard subscriber per inbound key (``<prefix>/*/valves`` ...) for every
        served actuator: one callback thread each, rather than one per actuator and key
        (fifty actuators would otherwise make 150 threads contend for the GIL)."""
        pre, ses = self.keys.prefix, self.session
        # Valve commands (one per actuator and sample) wait in a FIFO channel that the
        # loop drains at each tick: no Python callback thread wakes and takes the GIL
        # per command.
        self._valves_sub = ses.declare_subscriber(
            f"{pre}/*/valves", zenoh.handlers.FifoChannel(_VALVES_FIFO)
        )
        self._decls.append(self._valves_sub)
        if self.settings.measure_latency:
            self._decls.append(ses.declare_subscriber(f"{pre}/*/valves", self._on_arrival()))
        for suffix, decode, name in (
            ("window/request", decode_window_request, "window_requests"),
            ("valves/release", decode_release, "releases"),
        ):
            key = f"{pre}/*/{suffix}"
            self._decls.append(ses.declare_subscriber(key, self._callback(suffix, decode, name)))

    def _on_query(self, s: _Served, what: str) -> Callable[[zenoh.Query], None]:
        def on_query(q: zenoh.Query) -> None:
            self._queries.put((s, what, q))

        return on_query

    def close(self) -> None:
        """Undeclare the tokens first (the service sees the actuators go), hand the valves
        back to the plant's controller, undeclare the rest. The session stays open."""
        if not self._open:
            return
        self.withdraw()
        self._open = False
        for s in self.served:
            # The withdrawn token told the service; the valves go back to the plant.
            s.core.release("adapter shutting down")
            s.core.outbox.clear()
        self._queries.put(None)
        if self._query_thread is not None:
            self._query_thread.join(2.0)
            self._query_thread = None
        undeclare(*self._decls)
        self._decls, self._valves_sub = [], None
        for s in self.served:
            undeclare(*s.decls, *s.pubs.values())
            s.decls, s.pubs, s.put_pressure = [], {}, None
        log.info("adapter closed")

    def withdraw(self) -> None:
        """Undeclare the liveliness tokens (the service sees the actuators go), and nothing
        else: the plant still publishes and still takes commands until :meth:`close`."""
        undeclare(*(s.token for s in self.served))
        for s in self.served:
            s.token = None

    def __enter__(self) -> PlantAdapter:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ----------------------------------------------------------- callbacks
    def _callback(
        self, suffix: str, decode: Callable[[bytes], Inbound], name: str
    ) -> Callable[[zenoh.Sample], None]:
        """A sample handler: decode (count and drop what fails), then queue ``(actuator,
        message)`` for the loop."""
        head = len(self.keys.prefix) + 1
        tail = len(suffix) + 1
        by_aid = self._by_aid
        inbox = self._inbox

        def on_sample(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            s = by_aid.get(key[head:-tail])
            if s is None:
                return  # another adapter's actuator
            try:
                raw = sample.payload.to_bytes()
                if len(raw) > _MAX_REQUEST_BYTES:
                    raise SampleError(f"payload of {len(raw)} bytes is too large")
                msg = decode(raw)
            except SampleError as exc:
                s.drops.drop(key, str(exc))
                return
            except Exception as exc:  # noqa: BLE001 - a callback must never raise
                s.drops.drop(key, f"undecodable: {type(exc).__name__}: {exc}")
                return
            s.received[name] += 1  # one thread per key writes each counter
            inbox.put((s, msg))

        return on_sample

    def _on_arrival(self) -> Callable[[zenoh.Sample], None]:
        """The ``measure_latency`` handler: the time from the publication of a pressure
        sample to the arrival of its command, taken first thing in Zenoh's callback.
        It only times (the FIFO channel carries the command; the loop decodes, counts
        and applies it); a payload that does not parse is not timed."""
        a, b = self._valves_key
        by_aid = self._by_aid
        clock = self.clock

        def on_sample(sample: zenoh.Sample) -> None:
            arrival = clock()
            try:
                s = by_aid.get(str(sample.key_expr)[a:b])
                st = None if s is None else s.current
                if s is None or st is None:
                    return
                raw = sample.payload.to_bytes()
                v = parse_valves(raw)
                seq = v[1] if v is not None else decode_valves(raw).seq
                i = seq % _RING
                s.arr_wall[i] = arrival
                s.arr_seq[i] = seq
                if s.pub_seq[i] == seq:  # written before the sample was put
                    st.latencies.append(arrival - s.pub_wall[i])
            except Exception:  # noqa: BLE001, S110 - a callback must never raise; not timed
                pass

        return on_sample

    # -------------------------------------------------------------- queries
    def _query_loop(self) -> None:
        while True:
            item = self._queries.get()
            if item is None:
                return
            s, what, q = item
            del item  # the query is answered (finalised) when its last reference goes
            try:
                with q:
                    if what == "info":
                        q.reply(
                            self.keys.info(s.aid), s.info, encoding=zenoh.Encoding.APPLICATION_JSON
                        )
                    else:
                        raw = q.parameters.get("raw") in ("1", "true")
                        q.reply(
                            self.keys.stats(s.aid),
                            encode(self.stats(s.aid, raw=raw)),
                            encoding=zenoh.Encoding.APPLICATION_JSON,
                        )
            except zenoh.ZError as exc:
                log.warning("could not answer %s of %s: %s", what, s.aid, exc)
            del q

    def stats(self, aid: str, raw: bool = False) -> dict[str, Any]:
        """Counters, per-check accounts, latencies and loop timing of one actuator
        (the ``stats`` queryable).

        Parameters
        ----------
        aid : str
            Actuator id.
        raw : bool
            Also give every latency (``latencies_s``; the query parameter ``raw=1``).

        Returns
        -------
        dict
            ``counters`` (the adapter core's), ``received``, ``dropped``,
            ``overruns``, ``max_lag_s``, ``real_time_factor`` and ``loop``
            (:class:`LoopStats`), the simulator's ``true_y_m`` and ``true_force_n``
            (test hooks), ``mode`` (what drives the valves), ``measure_latency``, and
            per recent check ``checks[check_id]``: ``commands_received``,
            ``missed_deadlines``, ``late_ticks`` and ``ticks`` (pressure samples from
            the first command to the release without / with an unexpired command),
            ``late_ticks_plant_behind`` (of the late ticks, those the service had less
            than :data:`ANSWER_BUDGET_S` to answer: the simulator's own lag),
            the force at the grant, the hand-back's true excursions, and two latency
            summaries from the publication of a pressure sample: ``latency`` to the
            arrival of its command (with ``measure_latency``; else ``n`` is 0) and
            ``latency_drain`` to the moment the loop took it (up to a tick later).
            ``raw`` adds ``latencies_s`` and ``drain_latencies_s``.
        """
        s = self._by_aid[aid]
        with self._lock:
            core = s.core
            checks: dict[str, dict[str, Any]] = {}
            for cid, st in s.checks.items():
                acc = core.accounts.get(cid)
                checks[cid] = {
                    "commands_received": st.received,
                    "missed_deadlines": st.missed,
                    "late_ticks": acc.late_ticks if acc is not None else 0,
                    "late_ticks_plant_behind": st.plant_late,
                    "latency": _summary(st.latencies),
                    "latency_drain": _summary(st.drain_latencies),
                    **({"account": acc.summary()} if acc is not None else {}),
                    **(
                        {
                            "latencies_s": list(st.latencies),
                            "drain_latencies_s": list(st.drain_latencies),
                        }
                        if raw
                        else {}
                    ),
                }
            return {
                "aid": aid,
                "t": core.t,
                "counters": dict(core.counters),
                "received": dict(s.received),
                "dropped": s.drops.snapshot(),
                "overruns": self.overruns,
                "max_lag_s": self.max_lag_s,
                "real_time_factor": self.loop.real_time_factor,
                "loop": {**self.loop.as_dict(), "actuators": len(self.served)},
                "measure_latency": self.settings.measure_latency,
                "granted": core.granted,
                "mode": core.mode.value,
                "true_y_m": core.true_y,
                "true_force_n": core._true_force(),
                "checks": checks,
            }

    def true_position(self, aid: str) -> float:
        """The simulated true piston position of ``aid``, m."""
        return self._by_aid[aid].core.true_y

    # ----------------------------------------------------------------- loop
    def _drain(self) -> None:
        """Take what arrived since the last tick.

        Valve commands come from the FIFO channel, decoded strictly
        (:func:`parse_valves`, else :func:`~service.protocol.decode_valves`; what
        fails is dropped and counted, never applied) and wait in ``_commands`` for
        :meth:`step`. Window requests and releases go to their cores at once, after
        the commands of the same actuator. Everything is stamped when the loop takes
        it (plant time of arrival: see below).
        """
        epoch = self._epoch
        clock = self.clock
        inbox = self._inbox
        cmds: list[tuple[float, float, _Served, Valves]] = []  # (arrival, drained, ...)
        sub = self._valves_sub
        if sub is not None:
            a, b = self._valves_key
            by_aid = self._by_aid
            while (smp := sub.try_recv()) is not None:
                drained = clock()
                key = str(smp.key_expr)
                s = by_aid.get(key[a:b])
                if s is None:
                    continue  # another adapter's actuator
                raw = smp.payload.to_bytes()
                v = parse_valves(raw) if len(raw) <= _MAX_REQUEST_BYTES else None
                if v is None and (v := self._decode_valves(s, key, raw)) is None:
                    continue
                i = v[1] % _RING
                # its arrival as the measure_latency callback took it, if it did: a loop of
                # ours that stalled does not delay a command that came in time
                arrival = s.arr_wall[i] if s.arr_seq[i] == v[1] else drained
                cmds.append((min(arrival, drained), drained, s, v))
        others: list[tuple[_Served, Inbound]] = []
        while not inbox.empty():
            others.append(inbox.get_nowait())
        if not cmds and not others:
            return
        commands = self._commands
        with self._lock:
            touched = {s.index for s, _ in others}
            for j in touched:  # their cores take everything, commands waiting from before first
                for waiting in commands.pop(j, ()):
                    self._submit(j, waiting)
            for arrival, drained, s, v in cmds:
                t, seq, u_p, u_n, vf = v
                s.received["valves"] += 1
                s.last_vf = vf
                # One publisher's commands arrive in seq order (one reliable stream); a
                # command that answers no newer sample than the last is a second driver's.
                if seq <= s.cmd_seq:
                    s.received["second_source"] += 1
                else:
                    s.cmd_seq = seq
                # Plant time of arrival: the wall clock mapped through the newest sample's
                # publication. On schedule this is ``arrival - epoch``; while the loop is
                # behind it is earlier (the simulated world has not got further than its
                # newest sample), so the loop's own lag is not charged to the service.
                at = min(arrival - epoch, s.last_t + (arrival - s.last_wall))
                dl = t + vf
                st = s.current
                if st is not None:
                    st.received += 1
                    i = seq % _RING
                    if s.pub_seq[i] == seq:
                        st.drain_latencies.append(drained - s.pub_wall[i])
                    if at > dl:
                        st.missed += 1
                j = s.index
                item = (at, dl, u_p, u_n, v)
                if j in touched:
                    self._submit(j, item)
                elif (lst := commands.get(j)) is None:
                    commands[j] = [item]
                else:
                    lst.append(item)
            # Stamped when the loop takes them, as the commands drained before them: a
            # release never overtakes the commands sent before it.
            now = clock()
            for s, msg in others:
                at = min(now - epoch, s.last_t + (now - s.last_wall))
                core = s.core
                if isinstance(msg, WindowRequest):
                    s.current = s.stats_for(msg.check_id)
                    core.request_window(msg.check_id, msg.duration_s, at=at)
                else:
                    if s.current is None or s.current.check_id != msg.check_id:
                        s.received["unmatched"] += 1
                    core.release(msg.reason or "released by the service", at=at)
                j = s.index
                self._quiet[j] = core.quiet_until()
                self._due[j] = core.next_due()
                self._tp[j] = core.next_pressure_t

    def _decode_valves(self, s: _Served, key: str, raw: bytes) -> Valves | None:
        """:func:`~service.protocol.decode_valves` of a payload :func:`parse_valves`
        did not take; what fails is counted and dropped (None)."""
        try:
            if len(raw) > _MAX_REQUEST_BYTES:
                raise SampleError(f"payload of {len(raw)} bytes is too large")
            c = decode_valves(raw)
        except SampleError as exc:
            s.drops.drop(key, str(exc))
            return None
        except Exception as exc:  # noqa: BLE001 - never let a payload stop the loop
            s.drops.drop(key, f"undecodable: {type(exc).__name__}: {exc}")
            return None
        return c.t, c.seq, c.u_p, c.u_n, c.valid_for_s

    def _submit(self, j: int, item: _Command) -> None:
        """A command through actuator ``j``'s core (:meth:`SimActuator.submit`)."""
        at = item[0]
        self.served[j].core.submit(ValveCommand(*item[4]), at)
        if self._quiet[j] > at:  # a pending command ends the quiet at its arrival
            self._quiet[j] = at

    def _publish(self, s: _Served, ev: Event) -> None:
        if isinstance(ev, PressureSample):
            self._put_pressure(s, f'{{"t":{ev.t!r},"seq":', ev.t, ev.seq, ev.p_p, ev.p_n)
        elif isinstance(ev, PositionSample):
            s.pubs["position"].put(f'{{"t":{ev.t!r}{s.position_head}{ev.value!r}}}')
        else:
            s.pubs["window"].put(encode_window(ev))

    def _put_pressure(
        self, s: _Served, head: str, t: float, seq: int, p_p: float, p_n: float
    ) -> None:
        """Publish a pressure sample (``head`` = ``'{"t":<t>,"seq":'``) and note when."""
        i = seq % _RING
        wall = self.clock()
        s.pub_seq[i] = seq
        s.pub_wall[i] = wall
        s.last_t, s.last_wall = t, wall
        put = s.put_pressure
        if put is not None:
            # encode_pressure's JSON, written directly (repr of a finite float is JSON)
            put(f'{head}{seq},"p_p":{p_p!r},"p_n":{p_n!r}}}')
        if (acc := s.core.account) is not None and (st := s.current) is not None:
            if acc.late_ticks != st.late_seen:
                self._late_tick(s, st, acc, seq, wall)

    @staticmethod
    def _late_tick(
        s: _Served, st: _CheckStats, acc: CheckAccount, seq: int, wall: float
    ) -> None:
        """The core counted sample ``seq`` late (no unexpired command drove the valves):
        the plant's own if the service had less than :data:`ANSWER_BUDGET_S` to answer
        the oldest sample whose command could still have covered it (published at
        ``seq − valid_for_s / period``) — the simulator catching up after its own stall,
        publishing a run of samples at once; a real plant's time does not stall."""
        if st.check_id != acc.check_id:
            return
        st.late_seen = acc.late_ticks
        k = seq - int(s.last_vf / s.period + 1e-9)
        i = k % _RING
        if k >= 0 and s.pub_seq[i] == k and wall - s.pub_wall[i] < ANSWER_BUDGET_S:
            st.plant_late += 1

    def _apply_commands(self, t_next: float) -> None:
        """This tick's valve commands (:meth:`_drain`): in one compiled call
        (:func:`~plant_adapter.sim.fleet_commands.apply_commands`) for the actuators due
        now whose only events before ``t_next`` are commands
        (:meth:`SimActuator.command_horizon`), which then join the bulk path, and for
        held ones (:meth:`SimActuator.hold_horizon`) whose commands all come too late;
        through their cores for the others."""
        commands = self._commands
        served = self.served
        plant_t = self.fleet._t
        tp = self._tp
        compiled = self._compiled
        act: list[int] = []
        start = [0]
        state: list[tuple[float, float, float]] = []
        cmds: list[tuple[float, float, float, float]] = []
        for j, items in commands.items():
            core = served[j].core
            h, d, held = core.command_horizon(), core.deadline, 0.0
            if d is None:  # held: only commands that come too late (counted) fit
                h, d, held = core.hold_horizon(), math.inf, 1.0
            if h > t_next + _EPS and tp[j] <= t_next + _EPS and compiled[j]:
                t_j = float(plant_t[j])
                # SimActuator.submit: arrival clamped to the plant's time, then by arrival
                if len(items) > 1:
                    items.sort(key=lambda x: t_j if t_j > x[0] else x[0])
                for at, dl, u_p, u_n, _ in items:
                    cmds.append((t_j if t_j > at else at, dl, u_p, u_n))
                act.append(j)
                start.append(len(cmds))
                state.append((h, d, held))
            else:
                for item in items:
                    self._submit(j, item)
        if act:
            out = apply_commands(
                self.fleet,
                t_next,
                np.array(act, dtype=np.int64),
                np.array(start, dtype=np.int64),
                np.array(state),
                self._limits,
                np.array(cmds),
            ).tolist()
            quiet = self._quiet
            later: dict[int, list[_Command]] = {}
            for j, (done, applied, clamped, late, dl, last_t, taken) in zip(act, out, strict=True):
                if done:
                    quiet[j] = served[j].core.commit_commands(
                        int(applied), int(clamped), int(late), dl, last_t
                    )
                    if taken < len(commands[j]):  # arrive after the tick: wait, in order
                        later[j] = commands[j][int(taken) :]
                else:  # a deadline falls due, or one comes in time for a held actuator
                    for item in commands[j]:
                        self._submit(j, item)
            commands.clear()
            commands.update(later)
        else:
            commands.clear()

    def step(self, t_next: float) -> None:
        """Serve every actuator due at plant time ``t_next`` (one tick of :meth:`run`).

        Quiet actuators (:meth:`SimActuator.quiet_until` beyond ``t_next``) whose only
        event is their pressure sample, once this tick's commands are applied
        (:meth:`_apply_commands`), are integrated in bulk and sampled by the fleet's
        vectorised sensor model, and so are held ones (:meth:`SimActuator.hold_horizon`),
        whose controller's loops then run in one compiled call
        (:func:`~plant_adapter.sim.fleet_commands.apply_holds`); the others go through
        the adapter core.
        """
        eps = _EPS
        served = self.served
        fleet = self.fleet
        quiet = self._quiet
        slow_events = []
        with self._lock:
            if self._commands:
                self._apply_commands(t_next)
            due = self._due <= t_next + eps
            fast = due & (quiet > t_next + eps) & (self._tp <= t_next + eps)
            slow = np.flatnonzero(due & ~fast).tolist()
            # Actuators with events: integrate up to the tick through the core (commands
            # switch at their arrival); those left with nothing but their pressure
            # sample join the bulk path.
            emit: list[int] = []
            joined: list[int] = []
            held: list[int] = []
            compiled, tp = self._compiled, self._tp
            for i in slow:
                core = served[i].core
                if compiled[i] and tp[i] <= t_next + eps and core.hold_horizon() > t_next + eps:
                    held.append(i)
                    continue
                core.advance_to(t_next)
                q = core.quiet_until()
                quiet[i] = q
                quiet_now = q > t_next + eps and core.next_pressure_t <= t_next + eps
                (joined if quiet_now else emit).append(i)
            fast_idx = np.flatnonzero(fast)
            if joined or held:
                fast_idx = np.concatenate((fast_idx, np.array(joined + held, dtype=np.int64)))
            if fast_idx.size:
                fleet.advance_all_to(t_next, fast_idx)
                pp, pn = fleet.measure_pressures(fast_idx)
                p_ps, p_ns = pp.tolist(), pn.tolist()
            if held:  # the controller's loops at this sample, then the valves they set
                h_idx = fast_idx[-len(held) :]
                out = apply_holds(
                    fleet,
                    h_idx,
                    np.column_stack((pp[-len(held) :], pn[-len(held) :])),
                    self._hold_params[h_idx],
                    np.array([served[i].core.hold_inputs() for i in held]),
                )
                for i, (i_p, i_n, max_df, max_dy) in zip(held, out.tolist(), strict=True):
                    served[i].core.hold_commit(i_p, i_n, max_df, max_dy)
            for i in emit:
                core = served[i].core
                events = list(core.outbox)
                core.outbox.clear()
                events += core.emit_due()
                events += core.outbox
                core.outbox.clear()
                slow_events.append((served[i], events))
                quiet[i] = core.quiet_until()
                self._due[i] = core.next_due()
                self._tp[i] = core.next_pressure_t
        if fast_idx.size:
            head = f'{{"t":{t_next!r},"seq":'
            nxt = []
            clock = self.clock
            t_rep = repr(t_next)
            for i, p_p, p_n in zip(fast_idx.tolist(), p_ps, p_ns, strict=True):
                s = served[i]
                core = s.core
                seq, t_s, t_p = core.pressure_tick(p_p, p_n)
                nxt.append(t_p)
                h = head if t_s == t_next else f'{{"t":{t_s!r},"seq":'  # same tick, rounded
                # _put_pressure, inline
                r = seq % _RING
                wall = clock()
                s.pub_seq[r] = seq
                s.pub_wall[r] = wall
                s.last_t = t_s
                s.last_wall = wall
                if (put := s.put_pressure) is not None:
                    put(f'{h}{seq},"p_p":{p_p!r},"p_n":{p_n!r}}}')
                if (acc := core.account) is not None and (st := s.current) is not None:
                    if acc.late_ticks != st.late_seen:
                        self._late_tick(s, st, acc, seq, wall)
                y = core.position_tick(t_next)
                if y is not None:
                    s.pubs["position"].put(f'{{"t":{t_rep}{s.position_head}{y!r}}}')
            # a quiet actuator's next event: its next sample, or what ends its quiet
            self._tp[fast_idx] = nxt
            self._due[fast_idx] = np.minimum(nxt, self._quiet[fast_idx])
            for i in held:  # no quiet: the next event of the core
                self._due[i] = served[i].core.next_due()
        for s, events in slow_events:
            for ev in events:
                self._publish(s, ev)

    def _report(self, sim_s: float, wall_s: float, busy_s: float, cpu: tuple[float, float]) -> None:
        lp = self.loop
        lp.window_s = wall_s
        lp.loop_cpu = cpu[0] / wall_s if wall_s > 0 else None
        lp.process_cpu = cpu[1] / wall_s if wall_s > 0 else None
        lp.real_time_factor = sim_s / wall_s if wall_s > 0 else None
        if lp.real_time_factor is not None:
            lo = lp.real_time_factor_min
            lp.real_time_factor_min = min(lp.real_time_factor, lo if lo is not None else math.inf)
        lp.busy_fraction = busy_s / wall_s if wall_s > 0 else None
        lp.capacity = sim_s / busy_s if busy_s > 0 else None
        ticks = np.asarray(self._ticks_us)
        lp.ticks = int(ticks.size)
        lp.tick_us = (
            {
                "median": float(np.median(ticks)),
                "p99": float(np.percentile(ticks, 99)),
                "max": float(ticks.max()),
            }
            if ticks.size
            else {}
        )
        self._ticks_us = []
        active = sum(1 for s in self.served if s.core.granted or s.core.controlled)
        log.info(
            "plant loop: %d actuators (%d in a window), real-time factor %.3f, busy %.0f %% "
            "(capacity %.1f× real time), CPU %.2f core (loop %.2f), tick median %.0f µs "
            "p99 %.0f µs, max lag %.1f ms, overruns %d",
            len(self.served),
            active,
            lp.real_time_factor or 0.0,
            100.0 * (lp.busy_fraction or 0.0),
            lp.capacity or 0.0,
            lp.process_cpu or 0.0,
            lp.loop_cpu or 0.0,
            lp.tick_us.get("median") or 0.0,
            lp.tick_us.get("p99") or 0.0,
            self.max_lag_s * 1e3,
            self.overruns,
        )

    def run(self, stop: threading.Event) -> None:
        """Serve in real time until ``stop`` is set (call from one thread).

        Parameters
        ----------
        stop : threading.Event
            Set it to return.
        """
        if not self._open:
            self.open()
        clock, max_lag = self.clock, self.settings.max_lag_s
        interval = self.settings.report_interval_s
        for s in self.served:
            self._quiet[s.index] = s.core.quiet_until()
            self._due[s.index] = s.core.next_due()
            self._tp[s.index] = s.core.next_pressure_t
        t_sim0 = float(self._due.min())
        self._epoch = clock() - t_sim0
        win_wall, win_sim, busy = clock(), t_sim0, 0.0
        win_cpu = (time.thread_time(), time.process_time())
        ticks = self._ticks_us
        grace_end: float | None = None  # set on stop: the tokens are gone, data still flows
        while True:
            if grace_end is None and stop.is_set():
                self.withdraw()
                grace_end = clock() + self.settings.shutdown_grace_s
            if grace_end is not None and clock() >= grace_end:
                break
            t_next = float(self._due.min())
            wall = self._epoch + t_next
            now = clock()
            if wall > now:
                if grace_end is None:
                    if stop.wait(wall - now):
                        continue
                else:
                    time.sleep(wall - now)
                now = clock()
            else:
                lag = now - wall
                if lag > self.max_lag_s:
                    self.max_lag_s = lag
                if lag > max_lag:
                    self._epoch += lag
                    self.overruns += 1
                    log.warning("plant loop %.0f ms behind: rebased its clock", lag * 1e3)
            self._drain()
            self.step(float(self._due.min()))
            done = clock()
            busy += done - now
            ticks.append((done - now) * 1e6)
            if done - win_wall >= interval:
                sim = float(self._due.min())
                cpu = (time.thread_time(), time.process_time())
                self._report(
                    sim - win_sim, done - win_wall, busy, (cpu[0] - win_cpu[0], cpu[1] - win_cpu[1])
                )
                win_wall, win_sim, busy, win_cpu = done, sim, 0.0, cpu
                ticks = self._ticks_us
