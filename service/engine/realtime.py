"""The real-time engine: one loop thread that steps every active check.

Why one loop (measured, ``docs/performance.md``): a thread per check, fed by
Zenoh callbacks through queues, spent ≈0.4 core per checked actuator on the
GIL hand-offs alone. Here each active check is a :class:`Slot` whose
subscribers use Zenoh's own FIFO channels (the Rust side queues; no Python
thread runs per sample), and one thread drains every slot in turn:

    pressure/position/window channels ─▶ decode ─▶ StandstillCheck ─▶ valves

The loop sleeps between samples until the next one is due: the plant samples
on a fixed period, so the next arrival is predicted from the plant clock
(``t_last + T`` mapped to local time through the best transport delay seen),
and the loop wakes just before it.

Real time is judged by the plant clock, never by arrival alone:

* **lateness** of a sample is how much later than the best case it was
  processed: ``(now − t) − min(now − t)`` over the check;
* a batch of samples that piled up (a host stall) is processed in order and
  only the newest command is sent (the older ones would reach the valves after
  their successor); the check is told, so its estimator integrates the flows
  the valves really kept (:meth:`~service.core.check.StandstillCheck.command_superseded`);
* a stall is ridden through while the last command sent is still within its
  deadline (``t + valid_for_s``). Once it has expired the adapter has put the
  valves at neutral, so the flows the estimator assumed were not delivered:
  the check aborts for **overload** and is never reported ok.

Nothing on the hot path allocates more than the sample it handles; live
samples are emitted at ``live_rate_hz`` and everything else (results, store,
health) happens off the loop, where :class:`EngineEvent` messages go.
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import zenoh

from ..core.check import CheckConfig, CheckReport, StandstillCheck
from ..core.errors import SampleError
from ..core.params import ActuatorParams
from ..core.types import CheckKind, PositionSample, PressureSample, ValveCommand
from ..protocol.codec import (
    DropCounter,
    decode_position,
    decode_pressure,
    decode_window,
    encode_release,
    encode_window_request,
)
from ..protocol.handles import undeclare
from ..protocol.keys import PlantKeys

__all__ = [
    "CheckJob",
    "LoopSettings",
    "Slot",
    "RealTimeLoop",
    "EngineEvent",
    "SlotStarted",
    "SlotDrove",
    "LiveSample",
    "SlotFinished",
    "LoadReport",
]

log = logging.getLogger(__name__)

_JSON = zenoh.Encoding.APPLICATION_JSON
MAX_SAMPLE_BYTES = 4096
"""Samples longer than this are dropped unparsed (a sample is ~80 bytes)."""


# ---------------------------------------------------------------- messages
@dataclass(frozen=True)
class CheckJob:
    """What the loop needs to run one check."""

    check_id: str
    aid: str
    kind: CheckKind
    params: ActuatorParams
    config: CheckConfig
    window_timeout_s: float = 5.0
    """Give up when the window is not granted within this (wall) time."""
    silence_timeout_s: float = 0.25
    """Abort (stale, no restore) after this long without any pressure sample (wall clock)."""
    window_duration_s: float = 20.0
    """Window length asked for."""


@dataclass(frozen=True)
class SlotStarted:
    """The loop took the check: subscribed and asked for the window."""

    check_id: str
    aid: str


@dataclass(frozen=True)
class SlotDrove:
    """The check sent its first valve command (health becomes CHECK_FUNCTION)."""

    check_id: str
    aid: str


@dataclass(frozen=True)
class LiveSample:
    """One ``diag/<aid>/live`` sample."""

    check_id: str
    aid: str
    t: float
    y_hat: float
    criterion: float
    force_n: float
    p_t: float
    phase: str


@dataclass(frozen=True)
class SlotFinished:
    """The check ended and its valves were released."""

    check_id: str
    aid: str
    report: CheckReport
    link: dict[str, int]
    """Transport counters: samples received, commands sent, superseded, lateness (µs)."""
    dropped: dict[str, int]
    """Payloads dropped per ``key|reason``."""


@dataclass(frozen=True)
class LoadReport:
    """How busy the loop is (over the last ``report_interval_s``)."""

    active: int
    utilisation: float
    """Fraction of wall time spent processing."""
    cost_s_per_sample: float
    """Processing time per pressure sample (whole loop, all overheads)."""
    samples_per_s: float
    lateness_p99_s: float
    lateness_max_s: float


EngineEvent = SlotStarted | SlotDrove | LiveSample | SlotFinished | LoadReport


@dataclass(frozen=True)
class LoopSettings:
    """Knobs of the loop (``engine`` section of the settings)."""

    live_rate_hz: float = 50.0
    """``diag/<aid>/live`` rate per check (PROTOCOL.md: at most 50 Hz)."""
    express_valves: bool = True
    """Write each valve command to the socket at once (lower latency, more CPU)."""
    wake_margin_s: float = 1.5e-4
    """Wake this long before a sample is due."""
    poll_s: float = 5e-5
    """Re-poll interval while a due sample has not arrived yet."""
    idle_wait_s: float = 0.05
    """Longest sleep with nothing due (control messages wake the loop at once)."""
    report_interval_s: float = 0.5
    channel_capacity: int = 8192
    """Pressure samples Zenoh holds per check before it blocks its own receive task."""


# ------------------------------------------------------------------- slot
_REQUESTED, _RUNNING, _ENDED = 0, 1, 2


class Slot:
    """One check in the loop: its channels, its :class:`StandstillCheck`, its valves.

    Built and stepped only by the loop thread.

    Parameters
    ----------
    session : zenoh.Session
        The engine's open session.
    keys : PlantKeys
        Plant key builder.
    job : CheckJob
        The check.
    settings : LoopSettings
        Loop knobs.
    emit : callable
        Where :class:`EngineEvent` messages go (must not block).
    now : float
        Wall clock at creation (monotonic s).
    """

    def __init__(
        self,
        session: zenoh.Session,
        keys: PlantKeys,
        job: CheckJob,
        settings: LoopSettings,
        emit: Callable[[EngineEvent], None],
        now: float,
    ) -> None:
        self.job = job
        self.check_id = job.check_id
        self.aid = aid = job.aid
        self._session = session
        self._keys = keys
        self._emit = emit
        self._settings = settings
        self.check = StandstillCheck(job.params, job.config, job.check_id, job.kind)
        self.period = job.params.sample_period_s
        self.drops = DropCounter()
        self.state = _REQUESTED
        self.created = now
        self._last_pressure_wall = now
        self._floor = math.inf  # min(now − t): best transport + pickup delay seen
        self._last_t = -math.inf  # plant time of the newest pressure sample processed
        self._last_sent: ValveCommand | None = None
        self._drove = False
        self._live_dt = 1.0 / settings.live_rate_hz
        self._next_live = -math.inf
        self._cancel: tuple[str, bool] | None = None
        self.release_reason = ""
        self.counters = {
            "pressure": 0,
            "position": 0,
            "window": 0,
            "commands_sent": 0,
            "commands_superseded": 0,
            "batches": 0,
            "max_batch": 0,
            "lateness_max_us": 0,
        }
        self.lateness: list[float] = []
        """Lateness of every processed pressure sample (s), drained by the loop's report."""
        self._valves = session.declare_publisher(
            keys.valves(aid),
            encoding=_JSON,
            priority=zenoh.Priority.REAL_TIME,
            congestion_control=zenoh.CongestionControl.DROP,
            express=settings.express_valves,
        )
        cap = settings.channel_capacity
        self._sub_p = session.declare_subscriber(
            keys.pressure(aid), zenoh.handlers.FifoChannel(cap)
        )
        self._sub_pos = session.declare_subscriber(
            keys.position(aid), zenoh.handlers.FifoChannel(1024)
        )
        self._sub_win = session.declare_subscriber(
            keys.window(aid), zenoh.handlers.FifoChannel(256)
        )
        self._key_p = keys.pressure(aid)
        self._key_pos = keys.position(aid)
        self._key_win = keys.window(aid)
        session.put(
            keys.window_request(aid),
            encode_window_request(job.check_id, job.window_duration_s),
            encoding=_JSON,
            priority=zenoh.Priority.REAL_TIME,
            congestion_control=zenoh.CongestionControl.BLOCK,
            express=True,
        )

    # ------------------------------------------------------------ control
    @property
    def ended(self) -> bool:
        return self.state == _ENDED

    def cancel(self, reason: str, restore: bool = True) -> None:
        """Abort at the next step: with the controlled restore if ``restore`` and the data
        still flows, else release at once."""
        if self._cancel is None:
            self._cancel = (reason, restore)

    def next_due(self) -> float:
        """Wall time the next pressure sample is expected (``-inf``: unknown, poll)."""
        if self.state != _RUNNING or self._floor == math.inf:
            return -math.inf
        return self._last_t + self.period + self._floor

    # --------------------------------------------------------------- step
    def step(self, now: float) -> int:
        """Drain the channels and step the check; return the pressure samples processed."""
        if self.state == _ENDED:
            return 0
        check = self.check
        if self._cancel is not None and not check.finished:
            reason, restore = self._cancel
            if self.state == _REQUESTED:
                check.abort(reason)
            else:
                check.abort(reason, restore=restore)
        events = self._drain_side()
        n = 0
        sub_p = self._sub_p
        first = sub_p.try_recv()
        if first is not None:
            batch = [first]
            while True:
                nxt = sub_p.try_recv()
                if nxt is None:
                    break
                batch.append(nxt)
            n = self._process(batch, events, now)
        elif events:
            self._feed_side(events, math.inf)
        if self.state == _REQUESTED:
            if check.finished:
                self._end(now)
            elif now - self.created > self.job.window_timeout_s:
                check.abort(
                    f"window not granted within {self.job.window_timeout_s:.1f} s"
                )
                self._end(now)
            return n
        if not check.finished and now - self._last_pressure_wall > self.job.silence_timeout_s:
            check.abort(
                f"stale: no pressure sample for {now - self._last_pressure_wall:.2f} s",
                restore=False,
            )
        if check.finished:
            self._end(now)
        return n

    def _drain_side(self) -> list[tuple[float, int, Any]]:
        """Position and window events waiting, decoded: (t, order, event)."""
        out: list[tuple[float, int, Any]] = []
        for sub, key, decode, name in (
            (self._sub_pos, self._key_pos, decode_position, "position"),
            (self._sub_win, self._key_win, decode_window, "window"),
        ):
            while True:
                sample = sub.try_recv()
                if sample is None:
                    break
                ev = self._decode(sample, key, decode)
                if ev is not None:
                    self.counters[name] += 1
                    out.append((ev.t, len(out), ev))
        if len(out) > 1:
            out.sort()
        return out

    def _decode(self, sample: zenoh.Sample, key: str, decode: Callable[[bytes], Any]) -> Any:
        try:
            raw = sample.payload.to_bytes()
            if len(raw) > MAX_SAMPLE_BYTES:
                raise SampleError(f"payload of {len(raw)} bytes is too large")
            if sample.kind != zenoh.SampleKind.PUT:
                raise SampleError("not a PUT sample")
            return decode(raw)
        except SampleError as exc:
            self.drops.drop(key, str(exc))
        except Exception as exc:  # noqa: BLE001 - a bad payload never stops the loop
            self.drops.drop(key, f"undecodable: {type(exc).__name__}: {exc}")
        return None

    def _feed_side(self, events: list[tuple[float, int, Any]], upto: float) -> int:
        """Feed side events with ``t <= upto``; return how many were fed."""
        check = self.check
        i = 0
        for t, _, ev in events:
            if t > upto:
                break
            i += 1
            if isinstance(ev, PositionSample):
                check.on_position(ev)
            elif self.state == _REQUESTED:
                if ev.granted:
                    self.state = _RUNNING
                    check.on_window(True, ev.load_n)
            else:
                check.on_window(ev.granted, ev.load_n)
        del events[:i]
        return i

    def _process(
        self, batch: list[zenoh.Sample], events: list[tuple[float, int, Any]], now: float
    ) -> int:
        check = self.check
        key = self._key_p
        loads = json.loads
        n_ok = 0
        cmd: ValveCommand | None = None
        last = len(batch) - 1
        self._last_pressure_wall = now
        c = self.counters
        c["batches"] += 1
        if len(batch) > c["max_batch"]:
            c["max_batch"] = len(batch)
        for i, sample in enumerate(batch):
            s = _fast_pressure(sample, loads)
            if s is None:
                ev = self._decode(sample, key, decode_pressure)
                if ev is None:
                    continue
                s = ev
            n_ok += 1
            if events:
                self._feed_side(events, s.t)
            if self.state != _RUNNING:
                continue  # before the grant the check takes only position samples
            delay = now - s.t
            if delay < self._floor:
                self._floor = delay
            late = delay - self._floor
            self.lateness.append(late)
            if s.t > self._last_t:
                self._last_t = s.t
            new = check.on_pressure(s)
            if new is not None:
                if cmd is not None:
                    c["commands_superseded"] += 1
                    check.command_superseded(cmd)
                cmd = new
            if i == last and events:
                self._feed_side(events, math.inf)
        c["pressure"] += n_ok
        if events:
            self._feed_side(events, math.inf)
        if cmd is not None and not check.finished:
            self._send(cmd, now)
        if self.state == _RUNNING and self._live_due():
            self._live()
        return n_ok

    def _send(self, cmd: ValveCommand, now: float) -> None:
        prev = self._last_sent
        # Plant time now, as well as the best transport delay lets us know it.
        t_now = now - self._floor
        if prev is not None and t_now > prev.t + prev.valid_for_s:
            # The adapter has already put the valves at neutral: the flows the estimator
            # integrated since then were not delivered.
            self.check.abort(
                f"overload: the loop fell {(t_now - prev.t) * 1e3:.0f} ms behind the plant; "
                f"the last command's {prev.valid_for_s * 1e3:.0f} ms deadline passed, so the "
                "valves went to neutral and the estimate cannot be trusted",
                restore=True,
            )
            return
        self._valves.put(
            f'{{"t":{cmd.t!r},"seq":{cmd.seq},"u_p":{cmd.u_p!r},"u_n":{cmd.u_n!r},'
            f'"valid_for_s":{cmd.valid_for_s!r}}}'
        )
        self._last_sent = cmd
        self.counters["commands_sent"] += 1
        if not self._drove:
            self._drove = True
            self._emit(SlotDrove(self.check_id, self.aid))

    def _live_due(self) -> bool:
        t = self._last_t
        if t < self._next_live:
            return False
        self._next_live = t + self._live_dt
        return True

    def _live(self) -> None:
        st = self.check.live()
        if st is None:
            return
        t, y_hat, crit, force, p_t, phase = st
        self._emit(LiveSample(self.check_id, self.aid, t, y_hat, crit, force, p_t, phase))

    def _end(self, now: float) -> None:
        check = self.check
        report = check.report()
        reason = report.reason or "check finished"
        try:
            self._session.put(
                self._keys.release(self.aid),
                encode_release(self._last_t if self._last_t > -math.inf else 0.0,
                               self.check_id, reason[:500]),
                encoding=_JSON,
                priority=zenoh.Priority.REAL_TIME,
                congestion_control=zenoh.CongestionControl.BLOCK,
                express=True,
            )
        except zenoh.ZError as exc:
            log.error("check %s: release of %s failed: %s", self.check_id, self.aid, exc)
        undeclare(self._sub_p, self._sub_pos, self._sub_win, self._valves)
        self.state = _ENDED
        self.release_reason = reason
        lat = self.lateness
        c = dict(self.counters)
        if lat:
            c["lateness_max_us"] = max(c["lateness_max_us"], int(max(lat) * 1e6))
        self._emit(
            SlotFinished(self.check_id, self.aid, report, c, self.drops.snapshot())
        )


def _fast_pressure(sample: zenoh.Sample, loads: Callable[[bytes], Any]) -> PressureSample | None:
    """The common case of ``decode_pressure`` without its per-field error reporting.

    Returns None when anything is unusual; the caller then decodes it the slow way,
    which says why it is dropped (or accepts it).
    """
    try:
        raw = sample.payload.to_bytes()
        if len(raw) > MAX_SAMPLE_BYTES:
            return None
        o = loads(raw)
        t = o["t"]
        seq = o["seq"]
        p_p = o["p_p"]
        p_n = o["p_n"]
    except Exception:  # noqa: BLE001 - the slow path reports it
        return None
    if (
        type(t) is float
        and type(p_p) is float
        and type(p_n) is float
        and type(seq) is int
        and seq >= 0
        and 0.0 <= t < math.inf
        and 0.0 <= p_p <= 5.0e6
        and 0.0 <= p_n <= 5.0e6
        and sample.kind == zenoh.SampleKind.PUT
    ):
        return PressureSample(t, seq, p_p, p_n)
    return None


# ------------------------------------------------------------------- loop
@dataclass
class _Window:
    start: float
    busy: float = 0.0
    samples: int = 0
    lateness: list[float] = field(default_factory=list)


class RealTimeLoop:
    """Steps every active check in one thread (module docstring).

    Parameters
    ----------
    session : zenoh.Session
        The engine's open session.
    keys : PlantKeys
        Plant key builder.
    emit : callable
        Receives every :class:`EngineEvent`; called from the loop thread, so it must
        only hand the event on (e.g. append to a queue).
    settings : LoopSettings, optional
        Loop knobs.
    clock : callable
        Monotonic wall clock, s.
    step_hook : callable, optional
        Called after every slot step with the slot (tests slow the loop with it).
    """

    def __init__(
        self,
        session: zenoh.Session,
        keys: PlantKeys,
        emit: Callable[[EngineEvent], None],
        settings: LoopSettings | None = None,
        clock: Callable[[], float] = time.monotonic,
        step_hook: Callable[[Slot], None] | None = None,
    ) -> None:
        self.session = session
        self.keys = keys
        self.settings = settings or LoopSettings()
        self._emit = emit
        self._clock = clock
        self.step_hook = step_hook
        self._slots: dict[str, Slot] = {}
        self._inbox: deque[tuple[str, Any]] = deque()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._window = _Window(clock())
        self.last_report: LoadReport | None = None

    # ------------------------------------------------------------ control
    def start(self) -> RealTimeLoop:
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self.run, name="rt-loop", daemon=True)
            self._thread.start()
        return self

    def stop(self, timeout_s: float = 5.0) -> None:
        """Cancel every check (with restore), wait for them to end, stop the thread."""
        self.submit_cancel_all("service shutting down")
        deadline = time.monotonic() + timeout_s
        while self.active() and time.monotonic() < deadline:
            time.sleep(0.01)
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None

    def submit(self, job: CheckJob) -> None:
        """Start ``job`` at the loop's next iteration (thread-safe)."""
        self._inbox.append(("start", job))
        self._wake.set()

    def submit_cancel(self, check_id: str, reason: str, restore: bool = True) -> None:
        """Abort a check (thread-safe); see :meth:`Slot.cancel`."""
        self._inbox.append(("cancel", (check_id, reason, restore)))
        self._wake.set()

    def submit_cancel_all(self, reason: str) -> None:
        self._inbox.append(("cancel_all", reason))
        self._wake.set()

    def active(self) -> int:
        """Checks in the loop (including those not yet taken from the inbox)."""
        return len(self._slots) + sum(1 for k, _ in list(self._inbox) if k == "start")

    # --------------------------------------------------------------- loop
    def _handle(self, kind: str, arg: Any, now: float) -> None:
        if kind == "start":
            job: CheckJob = arg
            try:
                slot = Slot(self.session, self.keys, job, self.settings, self._emit, now)
            except Exception as exc:  # noqa: BLE001 - a failed declaration ends that check only
                log.exception("check %s could not start", job.check_id)
                report = CheckReport.aborted(
                    job.check_id, job.aid, job.kind, job.params.position_sensor.kind,
                    f"cannot run: {type(exc).__name__}: {exc}",
                )
                self._emit(SlotFinished(job.check_id, job.aid, report, {}, {}))
                return
            self._slots[job.check_id] = slot
            self._emit(SlotStarted(job.check_id, job.aid))
        elif kind == "cancel":
            check_id, reason, restore = arg
            s = self._slots.get(check_id)
            if s is not None:
                s.cancel(reason, restore)
        elif kind == "cancel_all":
            for s in self._slots.values():
                s.cancel(arg, True)

    def run(self) -> None:
        """The loop (runs in its own thread after :meth:`start`)."""
        clock = self._clock
        st = self.settings
        inbox = self._inbox
        slots = self._slots
        wake = self._wake
        while not self._stop.is_set():
            now = clock()
            while inbox:
                kind, arg = inbox.popleft()
                self._handle(kind, arg, now)
            if not slots:
                self._report(now, force=False)
                wake.wait(st.idle_wait_s)
                wake.clear()
                continue
            t0 = now
            n = 0
            hook = self.step_hook
            for s in list(slots.values()):
                n += s.step(now)
                if hook is not None:
                    hook(s)
                if s.ended:
                    del slots[s.check_id]
                    self._window.lateness.extend(s.lateness)
                    s.lateness = []
            t1 = clock()
            w = self._window
            if n:
                w.busy += t1 - t0
                w.samples += n
                for s in slots.values():
                    if s.lateness:
                        w.lateness.extend(s.lateness)
                        s.lateness = []
            self._report(t1, force=False)
            if n == 0:
                due = min((s.next_due() for s in slots.values()), default=-math.inf)
                wait = due - st.wake_margin_s - t1
                if wait < st.poll_s:
                    wait = st.poll_s
                elif wait > st.idle_wait_s:
                    wait = st.idle_wait_s
                if wake.wait(wait):
                    wake.clear()

    def _report(self, now: float, force: bool) -> None:
        w = self._window
        span = now - w.start
        if span < self.settings.report_interval_s and not force:
            return
        lat = sorted(w.lateness)
        p99 = lat[min(len(lat) - 1, int(0.99 * len(lat)))] if lat else 0.0
        rep = LoadReport(
            active=len(self._slots),
            utilisation=w.busy / span if span > 0 else 0.0,
            cost_s_per_sample=w.busy / w.samples if w.samples else 0.0,
            samples_per_s=w.samples / span if span > 0 else 0.0,
            lateness_p99_s=p99,
            lateness_max_s=lat[-1] if lat else 0.0,
        )
        self.last_report = rep
        self._window = _Window(now)
        self._emit(rep)
