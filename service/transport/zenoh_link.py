""":class:`ZenohLink`: an :class:`~service.link.ActuatorLink` speaking PROTOCOL.md over Zenoh.

One link serves one check on one actuator over a session the service shares
between all its checks. It subscribes to ``plant/<aid>/pressure``,
``/position`` and ``/window`` only while it is open (an idle actuator costs the
service nothing), and undeclares them when closed.

Threading: Zenoh runs the subscriber callbacks on its own Python threads, one
per subscriber, so the three streams may overtake one another. A callback here
only decodes the payload with :mod:`service.protocol` and appends the typed
event to the link's own queue (a position or window event that is ahead of
the newest pressure sample in plant time waits, at most ``HOLD_S``, for the
pressure stream to catch up, so the check sees plant-time order as the
in-process link gives it); a payload that fails to
decode is counted (:class:`~service.protocol.DropCounter`), logged rate-limited
and dropped. No callback calls Zenoh or blocks. The check's worker thread pops
the queue in :meth:`ZenohLink.next_event` and publishes the commands.

QoS of what the link publishes (reasons in ``docs/protocol.md``):

* ``valves``: priority REAL_TIME, congestion DROP, express. A command is worth
  something only until its deadline (``valid_for_s``, 20 sample periods) and is
  superseded by the next one a sample period later; BLOCK would let a congested
  link stall the check's thread, so that every later command and even the
  release would queue behind it, while the adapter's deadline already makes a
  lost command safe (closed centre). DROP keeps the loop's thread free.
* ``valves/release`` and ``window/request``: REAL_TIME, BLOCK, express: one
  message each per check that must not be lost.
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from typing import Any

import zenoh

from service.core.errors import ParameterError, SampleError
from service.core.types import PressureSample, ValveCommand
from service.link import Event
from service.protocol import (
    DropCounter,
    decode_position,
    decode_pressure,
    decode_window,
    encode_release,
    encode_valves,
    encode_window_request,
)
from service.protocol.handles import undeclare
from service.protocol.keys import PlantKeys, validate_aid

__all__ = ["ZenohLink", "LinkError", "fetch_description", "MAX_SAMPLE_BYTES"]

log = logging.getLogger(__name__)

MAX_SAMPLE_BYTES = 4096
"""Samples longer than this are dropped before parsing (a sample is ~80 bytes)."""
MAX_DESCRIPTION_BYTES = 4 * 1024 * 1024
HOLD_S = 0.02
"""A position or window event ahead of the pressure stream (in plant time) waits for it
this long at most (wall clock), so that the check sees the events in plant-time order."""


class LinkError(RuntimeError):
    """The actuator could not be reached (no reply, timeout)."""


def fetch_description(
    session: zenoh.Session, keys: PlantKeys, aid: str, timeout_s: float = 5.0
) -> dict[str, Any]:
    """Get the actuator description from ``plant/<aid>/info``.

    Parameters
    ----------
    session : zenoh.Session
        An open session.
    keys : PlantKeys
        Key builder (plant prefix).
    aid : str
        Actuator id.
    timeout_s : float, s
        Query timeout.

    Returns
    -------
    dict
        The decoded JSON object (not yet validated as a description).

    Raises
    ------
    LinkError
        No reply, or an error reply.
    ParameterError
        The reply is not a JSON object.
    """
    errors: list[str] = []
    for reply in session.get(keys.info(aid), timeout=timeout_s):
        ok = reply.ok
        if ok is None:
            err = reply.err
            errors.append(err.payload.to_string()[:200] if err is not None else "error reply")
            continue
        raw = ok.payload.to_bytes()
        if len(raw) > MAX_DESCRIPTION_BYTES:
            raise ParameterError(f"description of {aid} is {len(raw)} bytes, too large")
        try:
            obj = json.loads(raw.decode("utf-8"))
        except (UnicodeDecodeError, ValueError) as exc:
            raise ParameterError(f"description of {aid} is not UTF-8 JSON: {exc}") from None
        if not isinstance(obj, dict):
            raise ParameterError(f"description of {aid} is not a JSON object")
        return obj
    if errors:
        raise LinkError(f"{keys.info(aid)} answered with an error: {errors[0]}")
    raise LinkError(f"no reply from {keys.info(aid)} within {timeout_s:.1f} s")


class ZenohLink:
    """One actuator over Zenoh, for one check (module docstring).

    Parameters
    ----------
    session : zenoh.Session
        The service's shared, open session.
    aid : str
        Actuator id.
    keys : PlantKeys, optional
        Key builder (plant prefix ``plant`` by default).
    description : mapping, optional
        The actuator description if the caller already has it; otherwise
        :meth:`describe` fetches it.
    queue_limit : int
        Queued events beyond this drop the oldest (counted ``overflow``).
    drops : DropCounter, optional
        Where dropped payloads are counted; a fresh one by default.
    describe_timeout_s : float, s
        Timeout of the ``info`` query.

    Notes
    -----
    Use as a context manager (or :meth:`open` / :meth:`close`): the subscribers
    and publishers exist only in between.
    """

    def __init__(
        self,
        session: zenoh.Session,
        aid: str,
        keys: PlantKeys | None = None,
        description: Mapping[str, Any] | None = None,
        queue_limit: int = 8192,
        drops: DropCounter | None = None,
        describe_timeout_s: float = 5.0,
    ) -> None:
        self.session = session
        self.aid = validate_aid(aid)
        self.keys = keys or PlantKeys()
        self._description = dict(description) if description is not None else None
        self._limit = queue_limit
        self.drops = drops or DropCounter()
        self._describe_timeout = describe_timeout_s
        self._cond = threading.Condition()
        self._queue: deque[Event] = deque()
        self._held: deque[tuple[float, Event]] = deque()
        self._newest_p_t = -math.inf
        self._n_pressure = 0
        self._interrupt: str | None = None
        self._last_t = 0.0
        self.counters = {
            "pressure": 0,
            "position": 0,
            "window": 0,
            "overflow": 0,
            "commands_sent": 0,
            "commands_failed": 0,
        }
        self._subs: list[Any] = []
        self._valves: zenoh.Publisher | None = None
        self._opened = False

    # ------------------------------------------------------------ lifetime
    def open(self) -> ZenohLink:
        """Declare the subscribers and the valve publisher."""
        if self._opened:
            return self
        k, aid = self.keys, self.aid
        self._valves = self.session.declare_publisher(
            k.valves(aid),
            encoding=zenoh.Encoding.APPLICATION_JSON,
            priority=zenoh.Priority.REAL_TIME,
            congestion_control=zenoh.CongestionControl.DROP,
            express=True,
        )
        try:
            self._subs = [
                self.session.declare_subscriber(
                    k.pressure(aid), self._callback(k.pressure(aid), decode_pressure, "pressure")
                ),
                self.session.declare_subscriber(
                    k.position(aid), self._callback(k.position(aid), decode_position, "position")
                ),
                self.session.declare_subscriber(
                    k.window(aid), self._callback(k.window(aid), decode_window, "window")
                ),
            ]
        except Exception:
            self.close()
            raise
        self._opened = True
        return self

    def close(self) -> None:
        """Undeclare everything the link declared; wakes a waiting :meth:`next_event`."""
        undeclare(*self._subs, self._valves)
        self._subs = []
        self._valves = None
        self._opened = False
        with self._cond:
            self._cond.notify_all()

    def __enter__(self) -> ZenohLink:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ----------------------------------------------------------- callbacks
    def _callback(
        self, key: str, decode: Callable[[bytes], Event], name: str
    ) -> Callable[[zenoh.Sample], None]:
        def on_sample(sample: zenoh.Sample) -> None:
            try:
                raw = sample.payload.to_bytes()
                if len(raw) > MAX_SAMPLE_BYTES:
                    raise SampleError(f"payload of {len(raw)} bytes is too large")
                if sample.kind != zenoh.SampleKind.PUT:
                    raise SampleError("not a PUT sample")
                ev = decode(raw)
            except SampleError as exc:
                self.drops.drop(key, str(exc))
                return
            except Exception as exc:  # noqa: BLE001 - a callback must never raise
                self.drops.drop(key, f"undecodable: {type(exc).__name__}: {exc}")
                return
            self._put(ev, name)

        return on_sample

    def _put(self, ev: Event, name: str) -> None:
        with self._cond:
            self.counters[name] += 1
            if isinstance(ev, PressureSample):
                self._append(ev)
                if ev.t > self._newest_p_t:
                    self._newest_p_t = ev.t
                # position and window events wait for the pressure stream to catch up
                held = self._held
                while held and held[0][1].t <= self._newest_p_t:
                    self._append(held.popleft()[1])
            elif ev.t <= self._newest_p_t:
                self._append(ev)
            else:
                self._held.append((time.monotonic(), ev))
            self._cond.notify()

    def _append(self, ev: Event) -> None:
        q = self._queue
        if len(q) >= self._limit:
            old = q.popleft()
            self.counters["overflow"] += 1
            if isinstance(old, PressureSample):
                self._n_pressure -= 1
        q.append(ev)
        if isinstance(ev, PressureSample):
            self._n_pressure += 1

    def _release_held(self, now: float) -> float | None:
        """Queue held events older than ``HOLD_S``; the wall time the next one is due."""
        held = self._held
        while held and now - held[0][0] >= HOLD_S:
            self._append(held.popleft()[1])
        return held[0][0] + HOLD_S if held else None

    # ----------------------------------------------------- ActuatorLink API
    def describe(self) -> Mapping[str, Any]:
        """The actuator description (fetched once from ``plant/<aid>/info``)."""
        if self._description is None:
            self._description = fetch_description(
                self.session, self.keys, self.aid, self._describe_timeout
            )
        return self._description

    def request_window(self, check_id: str, duration_s: float) -> None:
        """Publish ``plant/<aid>/window/request``."""
        self.session.put(
            self.keys.window_request(self.aid),
            encode_window_request(check_id, duration_s),
            encoding=zenoh.Encoding.APPLICATION_JSON,
            priority=zenoh.Priority.REAL_TIME,
            congestion_control=zenoh.CongestionControl.BLOCK,
            express=True,
        )

    def next_event(self, timeout_s: float) -> Event | None:
        """Pop the next queued event, waiting up to ``timeout_s``; None on timeout or interrupt."""
        deadline = time.monotonic() + max(timeout_s, 0.0)
        with self._cond:
            while not self._queue:
                if self._interrupt is not None or not self._opened:
                    return None
                now = time.monotonic()
                due = self._release_held(now) if self._held else None
                if self._queue:
                    break
                remaining = deadline - now
                if remaining <= 0.0:
                    return None
                self._cond.wait(remaining if due is None else min(remaining, due - now))
            ev = self._queue.popleft()
            if isinstance(ev, PressureSample):
                self._n_pressure -= 1
                self._last_t = ev.t
        return ev

    def pressure_backlog(self) -> int:
        """Pressure samples queued (:class:`~service.link.BatchingLink`)."""
        return self._n_pressure

    def send_valves(self, cmd: ValveCommand) -> None:
        """Publish ``plant/<aid>/valves`` (REAL_TIME, DROP, express)."""
        pub = self._valves
        if pub is None:
            raise LinkError("link is not open")
        if not (math.isfinite(cmd.u_p) and math.isfinite(cmd.u_n)):
            self.counters["commands_failed"] += 1
            raise ValueError(f"non-finite valve command {cmd!r}")
        pub.put(encode_valves(cmd))
        self.counters["commands_sent"] += 1

    def release(self, check_id: str, reason: str) -> None:
        """Publish ``plant/<aid>/valves/release`` (REAL_TIME, BLOCK, express)."""
        self.session.put(
            self.keys.release(self.aid),
            encode_release(self._last_t, check_id, reason[:500]),
            encoding=zenoh.Encoding.APPLICATION_JSON,
            priority=zenoh.Priority.REAL_TIME,
            congestion_control=zenoh.CongestionControl.BLOCK,
            express=True,
        )

    # ------------------------------------------------------------ control
    def interrupt(self, reason: str) -> None:
        """Make the running check abort with ``reason`` (see :meth:`interrupted`)."""
        with self._cond:
            if self._interrupt is None:
                self._interrupt = reason
            self._cond.notify_all()

    def interrupted(self) -> str | None:
        """The interrupt reason, or None; pass as ``run_check(..., cancel=link.interrupted)``."""
        return self._interrupt

    def drop_counts(self) -> dict[str, int]:
        """Dropped payloads per ``key|reason``."""
        return self.drops.snapshot()
