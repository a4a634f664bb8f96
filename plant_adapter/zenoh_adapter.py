"""The plant adapter over Zenoh: simulated actuators speaking PROTOCOL.md in real time.

:class:`PlantAdapter` serves one or many simulated actuators on one session.
Each actuator is a :class:`~plant_adapter.sim.adapter_core.SimActuator` (the
same adapter semantics as the in-process :class:`~plant_adapter.sim.inprocess.SimLink`)
around a one-run :class:`~plant_adapter.sim.plant.SimulatedPlant` (the scalar
back end: about 15 simulated seconds per wall second on this host, against
0.7 for a vectorised plant of ten runs, so ten scalar plants are cheaper than
one vectorised plant of ten).

Per actuator it declares:

* liveliness token ``plant/<aid>`` (last, once everything else is ready);
* publishers ``pressure`` (REAL_TIME, BLOCK, not express: the loop's input; the
  check needs every sample, a lost one is a ``seq`` gap, and a run of them aborts it),
  ``position`` and ``window`` (INTERACTIVE_HIGH; window BLOCK, it must arrive);
* subscribers ``window/request``, ``valves`` and ``valves/release``, whose
  callbacks decode and queue (a payload that fails to decode is counted and
  dropped; no callback calls Zenoh);
* queryables ``info`` (the actuator description) and ``stats`` (extension:
  counters and measured command latencies).

Timing: one loop thread paces every actuator by a monotonic deadline schedule,
plant time ``t = wall − epoch``. After a host stall it catches up by
simulating and publishing the missed samples at once, so the plant's ``t``
stays regular; if it falls more than ``max_lag_s`` behind it rebases the epoch
(counted as an overrun) rather than chase the wall clock for ever. A command
takes effect at its arrival: its wall arrival time maps to plant time through
the newest published sample (``t_newest + arrival − published_at``, which is
``arrival − epoch`` on schedule) and the simulation integrates up to it before
switching the valves. While the loop is behind, the simulated world has not
got further than its newest sample; mapping through it keeps the simulator's
own lag from being charged to the service as late commands.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import queue
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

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
    encode_position,
    encode_window,
)
from service.protocol.handles import undeclare
from service.protocol.keys import PlantKeys, validate_aid

from .sim.adapter_core import Event, LinkSettings, SimActuator, WindowPolicy
from .sim.characterise import describe
from .sim.config import PlantConfig, SensorConfig, reference_bench

__all__ = ["ActuatorSpec", "AdapterSettings", "PlantAdapter", "describe_cached"]

log = logging.getLogger(__name__)

_RING = 8192
_MAX_REQUEST_BYTES = 4096
_KEEP_CHECKS = 32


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

    def __post_init__(self) -> None:
        validate_aid(self.aid)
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
        return cfg.with_changes(
            aid=self.aid,
            sensors__position_kind=self.sensor,
            sensors__incremental_offset_m=self.incremental_offset_m,
            sensors__absolute_bias_m=self.absolute_bias_m,
        )

    def link_settings(self, base: LinkSettings) -> LinkSettings:
        """``base`` with this actuator's window policy."""
        return dataclasses.replace(base, window_policy=self.window_policy, busy_s=self.busy_s)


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
    """

    actuators: tuple[ActuatorSpec, ...]
    prefix: str = "plant"
    link: LinkSettings = field(
        default_factory=lambda: LinkSettings(
            idle_integration_dt_s=1e-3, active_integration_dt_s=2e-4
        )
    )
    max_lag_s: float = 0.5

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
    latencies: list[float] = field(default_factory=list)
    missed: int = 0
    received: int = 0


class _Served:
    """One actuator's simulation, declarations and statistics."""

    def __init__(self, spec: ActuatorSpec, base: LinkSettings) -> None:
        self.spec = spec
        self.aid = spec.aid
        config = spec.plant_config()
        self.core = SimActuator(
            config,
            y0=spec.y0_m,
            seed=spec.seed,
            settings=spec.link_settings(base),
            description=describe_cached(config),
        )
        self.info = encode(self.core.description)
        self.drops = DropCounter()
        self.pub_seq = np.full(_RING, -1, dtype=np.int64)
        self.pub_wall = np.zeros(_RING)
        self.checks: dict[str, _CheckStats] = {}
        self.current: _CheckStats | None = None
        self.received = {"valves": 0, "window_requests": 0, "releases": 0, "unmatched": 0}
        self.last_t = -math.inf  # plant time and wall time of the newest published sample
        self.last_wall = -math.inf
        self.decls: list[Any] = []
        self.pubs: dict[str, zenoh.Publisher] = {}
        self.token: zenoh.LivelinessToken | None = None

    def stats_for(self, check_id: str) -> _CheckStats:
        st = self.checks.get(check_id)
        if st is None:
            st = self.checks[check_id] = _CheckStats(check_id)
            while len(self.checks) > _KEEP_CHECKS:
                self.checks.pop(next(iter(self.checks)))
        return st


Inbound = ValveCommand | WindowRequest | Release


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
        self.served = [_Served(spec, settings.link) for spec in settings.actuators]
        self._by_aid = {s.aid: s for s in self.served}
        self._inbox: queue.SimpleQueue[tuple[float, _Served, Inbound]] = queue.SimpleQueue()
        self._queries: queue.Queue[tuple[_Served, str, zenoh.Query] | None] = queue.Queue()
        self._lock = threading.Lock()
        self._epoch = 0.0
        self.overruns = 0
        self.max_lag_s = 0.0
        self._query_thread: threading.Thread | None = None
        self._open = False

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
            ses.declare_subscriber(
                k.valves(aid), self._callback(s, k.valves(aid), decode_valves, "valves")
            ),
            ses.declare_subscriber(
                k.window_request(aid),
                self._callback(s, k.window_request(aid), decode_window_request, "window_requests"),
            ),
            ses.declare_subscriber(
                k.release(aid), self._callback(s, k.release(aid), decode_release, "releases")
            ),
            ses.declare_queryable(k.info(aid), self._on_query(s, "info")),
            ses.declare_queryable(k.stats(aid), self._on_query(s, "stats")),
        ]

    def _on_query(self, s: _Served, what: str) -> Callable[[zenoh.Query], None]:
        def on_query(q: zenoh.Query) -> None:
            self._queries.put((s, what, q))

        return on_query

    def close(self) -> None:
        """Undeclare the tokens first (the service sees the actuators go), hand the valves
        back to the plant's controller, undeclare the rest. The session stays open."""
        if not self._open:
            return
        self._open = False
        undeclare(*(s.token for s in self.served))
        for s in self.served:
            # The withdrawn token tells the service; the valves go back to the plant.
            s.token = None
            s.core.release("adapter shutting down")
            s.core.outbox.clear()
        self._queries.put(None)
        if self._query_thread is not None:
            self._query_thread.join(2.0)
            self._query_thread = None
        for s in self.served:
            undeclare(*s.decls, *s.pubs.values())
            s.decls, s.pubs = [], {}
        log.info("adapter closed")

    def __enter__(self) -> PlantAdapter:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ----------------------------------------------------------- callbacks
    def _callback(
        self, s: _Served, key: str, decode: Callable[[bytes], Inbound], name: str
    ) -> Callable[[zenoh.Sample], None]:
        def on_sample(sample: zenoh.Sample) -> None:
            arrival = self.clock()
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
            s.received[name] += 1  # one callback thread per key writes each counter
            self._inbox.put((arrival, s, msg))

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
        """Counters and command latencies of one actuator (the ``stats`` queryable).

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
            ``overruns``, ``max_lag_s``, and per recent check ``checks[check_id]``:
            ``commands_received``, ``missed_deadlines`` and the latency summary
            (publication of the pressure sample → arrival of its command, s).
        """
        s = self._by_aid[aid]
        with self._lock:
            checks = {
                cid: {
                    "commands_received": st.received,
                    "missed_deadlines": st.missed,
                    "latency": _summary(st.latencies),
                    **({"latencies_s": list(st.latencies)} if raw else {}),
                }
                for cid, st in s.checks.items()
            }
            return {
                "aid": aid,
                "t": s.core.t,
                "counters": dict(s.core.counters),
                "received": dict(s.received),
                "dropped": s.drops.snapshot(),
                "overruns": self.overruns,
                "max_lag_s": self.max_lag_s,
                "granted": s.core.granted,
                "checks": checks,
            }

    def true_position(self, aid: str) -> float:
        """The simulated true piston position of ``aid``, m."""
        return self._by_aid[aid].core.true_y

    # ----------------------------------------------------------------- loop
    def _drain(self) -> None:
        epoch = self._epoch
        while True:
            try:
                arrival, s, msg = self._inbox.get_nowait()
            except queue.Empty:
                return
            # Plant time of arrival: the wall clock mapped through the newest sample's
            # publication. On schedule this is ``arrival - epoch``; while the loop is
            # behind it is earlier (the simulated world has not got further than its
            # newest sample), so the loop's own lag is not charged to the service.
            at = min(arrival - epoch, s.last_t + (arrival - s.last_wall))
            with self._lock:
                if isinstance(msg, ValveCommand):
                    st = s.current
                    if st is not None:
                        st.received += 1
                        i = msg.seq % _RING
                        if s.pub_seq[i] == msg.seq:
                            st.latencies.append(arrival - float(s.pub_wall[i]))
                        if at > msg.t + msg.valid_for_s:
                            st.missed += 1
                    s.core.submit(msg, at)
                elif isinstance(msg, WindowRequest):
                    s.current = s.stats_for(msg.check_id)
                    s.core.request_window(msg.check_id, msg.duration_s, at=at)
                else:
                    if s.current is None or s.current.check_id != msg.check_id:
                        s.received["unmatched"] += 1
                    s.core.release(msg.reason or "released by the service", at=at)

    def _publish(self, s: _Served, ev: Event) -> None:
        if isinstance(ev, PressureSample):
            i = ev.seq % _RING
            wall = self.clock()
            s.pub_seq[i] = ev.seq
            s.pub_wall[i] = wall
            s.last_t, s.last_wall = ev.t, wall
            # encode_pressure's JSON, written directly (repr of a finite float is JSON)
            s.pubs["pressure"].put(
                f'{{"t":{ev.t!r},"seq":{ev.seq},"p_p":{ev.p_p!r},"p_n":{ev.p_n!r}}}'.encode()
            )
        elif isinstance(ev, PositionSample):
            s.pubs["position"].put(encode_position(ev))
        else:
            s.pubs["window"].put(encode_window(ev))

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
        self._epoch = clock() - min(s.core.t for s in self.served)
        while not stop.is_set():
            t_next = min(s.core.next_due() for s in self.served)
            wall = self._epoch + t_next
            now = clock()
            if wall > now:
                if stop.wait(wall - now):
                    break
            else:
                lag = now - wall
                if lag > self.max_lag_s:
                    self.max_lag_s = lag
                if lag > max_lag:
                    self._epoch += lag
                    self.overruns += 1
                    log.warning("plant loop %.0f ms behind: rebased its clock", lag * 1e3)
            self._drain()
            for s in self.served:
                core = s.core
                if core.next_due() > t_next + 1e-12:
                    continue
                with self._lock:
                    core.advance_to(t_next)
                    events = list(core.outbox)
                    core.outbox.clear()
                    events += core.emit_due()
                    events += core.outbox
                    core.outbox.clear()
                for ev in events:
                    self._publish(s, ev)
