"""The real-time engine: one loop thread that steps every active check.

Why one loop (measured, ``docs/performance.md``): a thread per check, fed by
Zenoh callbacks through queues, spent ≈0.4 core per checked actuator on the
GIL hand-offs alone. Here each active check is a
:class:`~service.engine.driver.CheckDriver` over
:class:`~service.engine.zenoh_link.ZenohChannels` — subscribers on Zenoh's own
FIFO channels, so no Python thread runs per sample — and one thread drains
them in turn:

    pressure/position/window channels ─▶ decode ─▶ StandstillCheck ─▶ valves

The loop sleeps between samples until the next one is due: the plant samples on
a fixed period, so the next arrival is predicted from the plant clock
(``t_last + T`` mapped to local time through the best transport delay seen),
and the loop wakes just before it. The driver judges real time by the plant
clock (lateness, command deadlines, overload: :mod:`service.engine.driver`).

Nothing on the hot path allocates more than the sample it handles; live
samples are emitted at ``live_rate_hz`` and everything else (results, store,
health) happens off the loop, where the events go. A check's channels and driver
are built by :meth:`RealTimeLoop.submit` on the caller's thread, and each driver
reads the clock after its own drain (both measured as sources of late commands:
``docs/performance.md``).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import zenoh

from ..core.check import CheckReport
from ..protocol.keys import PlantKeys
from .driver import (
    CheckDriver,
    CheckJob,
    DriverSettings,
    LiveSample,
    SlotDrove,
    SlotFinished,
    SlotStarted,
)
from .zenoh_link import ZenohChannels

__all__ = [
    "CheckJob",
    "LoopSettings",
    "RealTimeLoop",
    "EngineEvent",
    "SlotStarted",
    "SlotDrove",
    "LiveSample",
    "SlotFinished",
    "LoadReport",
]

log = logging.getLogger(__name__)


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
    cpu_s_per_sample: float = 0.0
    """The whole process's CPU (every thread: Zenoh's, the history's, …) per sample."""
    loop_cpu_s_per_sample: float = 0.0
    """The loop thread's own CPU per sample (its wake-ups included): what admission
    weighs, since the loop is the one thread a check needs that cannot run in parallel."""
    wake_offset_s: float = 0.0
    """Where the loop aims its wake-ups, relative to the predicted arrival."""


EngineEvent = SlotStarted | SlotDrove | LiveSample | SlotFinished | LoadReport


@dataclass(frozen=True)
class LoopSettings:
    """Knobs of the loop (``engine`` section of the settings)."""

    live_rate_hz: float = 50.0
    """``diag/<aid>/live`` rate per check (PROTOCOL.md: at most 50 Hz)."""
    express_valves: bool = True
    """Write each valve command to the socket at once (lower latency, more CPU)."""
    wake_margin_s: float = 1.5e-4
    """First wake this long before a sample is due; then the wake offset adapts."""
    poll_s: float = 5e-5
    """First re-poll interval while a due sample has not arrived yet (doubles per miss)."""
    poll_max_s: float = 4e-4
    """Longest re-poll interval."""
    wake_hit_rate: float = 0.75
    """Fraction of wake-ups that should find the sample already there. Each wake-up costs
    ≈ 40 µs of CPU on a small VM: aiming every wake just before the arrival would
    re-poll ≈ 7 times per sample (measured, ``docs/performance.md``)."""
    idle_wait_s: float = 0.05
    """Longest sleep with nothing due (control messages wake the loop at once)."""
    report_interval_s: float = 0.5
    max_hold_s: float = 0.2
    """A check aborts for overload after the valves held this long without a command."""
    wedged_s: float = 5.0
    """A loop that has not turned this long is wedged (a defect, a call that never
    returns): its checks are ended by the lifecycle and the service reads not-ready. The
    adapters took the valves back long before (no command for 0.5 s, PROTOCOL.md)."""
    channel_capacity: int = 8192
    """Pressure samples Zenoh holds per check before it blocks its own receive task."""


# ------------------------------------------------------------------- loop
@dataclass
class _Window:
    start: float
    cpu0: float = field(default_factory=time.process_time)
    loop_cpu0: float = 0.0  # the loop thread's time.thread_time() at the start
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
        Receives every :class:`EngineEvent`; called from the loop thread (and from
        :meth:`submit`'s caller for a check that cannot start), so it must only hand the
        event on (e.g. append to a queue).
    settings : LoopSettings, optional
        Loop knobs.
    clock : callable
        Monotonic wall clock, s.
    step_hook : callable, optional
        Called after every driver step with the driver (tests slow the loop with it).
    """

    def __init__(
        self,
        session: zenoh.Session,
        keys: PlantKeys,
        emit: Callable[[EngineEvent], None],
        settings: LoopSettings | None = None,
        clock: Callable[[], float] = time.monotonic,
        step_hook: Callable[[CheckDriver], None] | None = None,
    ) -> None:
        self.session = session
        self.keys = keys
        self.settings = settings or LoopSettings()
        self._emit = emit
        self._clock = clock
        self.step_hook = step_hook
        self._slots: dict[str, CheckDriver] = {}
        self._inbox: deque[tuple[str, Any]] = deque()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._window = _Window(clock())
        self.last_report: LoadReport | None = None
        self.wake_offset_s = -self.settings.wake_margin_s
        """Where the loop aims its wake-up, relative to the predicted arrival (adapted)."""
        self.wakes = {"hit": 0, "miss": 0, "poll": 0}
        self.turned = clock()
        """Clock time the loop last began an iteration (:meth:`wedged_for`)."""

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
        """Start ``job`` at the loop's next iteration (thread-safe).

        Its channels are declared, its window asked for and its check built here, on the
        caller's thread: 3-18 ms on this host, which in the loop held every running
        check's next command (bench.fleet: the late ticks at each admission)."""
        st = self.settings
        try:
            link = ZenohChannels(
                self.session, self.keys, job.aid, st.express_valves, st.channel_capacity
            )
            drv = DriverSettings(st.live_rate_hz, max_hold_s=st.max_hold_s)
            slot = CheckDriver(link, job, self._emit, self._clock, drv)
        except Exception as exc:  # noqa: BLE001 - a failed declaration ends that check only
            log.exception("check %s could not start", job.check_id)
            report = CheckReport.aborted(
                job.check_id, job.aid, job.kind, job.params.position_sensor.kind,
                f"cannot run: {type(exc).__name__}: {exc}",
            )
            self._emit(SlotFinished(job.check_id, job.aid, report, {}, {}))
            return
        self._inbox.append(("start", slot))
        self._wake.set()

    def submit_cancel(self, check_id: str, reason: str, restore: bool = True) -> None:
        """Abort a check (thread-safe); see :meth:`CheckDriver.cancel`."""
        self._inbox.append(("cancel", (check_id, reason, restore)))
        self._wake.set()

    def submit_cancel_all(self, reason: str) -> None:
        self._inbox.append(("cancel_all", reason))
        self._wake.set()

    def wedged_for(self) -> float | None:
        """How long the loop has not turned, once that is beyond ``wedged_s`` (else None;
        also while it is not running)."""
        if self._thread is None or self._stop.is_set():
            return None
        stalled = self._clock() - self.turned
        return stalled if stalled > self.settings.wedged_s else None

    def active(self) -> int:
        """Checks in the loop (including those not yet taken from the inbox)."""
        return len(self._slots) + sum(1 for k, _ in list(self._inbox) if k == "start")

    # --------------------------------------------------------------- loop
    def _handle(self, kind: str, arg: Any) -> None:
        if kind == "start":
            slot: CheckDriver = arg  # built by submit()
            self._slots[slot.check_id] = slot
            self._emit(SlotStarted(slot.check_id, slot.aid))
        elif kind == "cancel":
            check_id, reason, restore = arg
            s = self._slots.get(check_id)
            if s is not None:
                s.cancel(reason, restore)
        elif kind == "cancel_all":
            for s in self._slots.values():
                s.cancel(arg, True)

    def run(self) -> None:
        """The loop (runs in its own thread after :meth:`start`); a defect outside any one
        check's step is logged and the loop goes on (its checks' own bounds still hold)."""
        while not self._stop.is_set():
            try:
                self._run()
            except Exception:  # noqa: BLE001 - the loop thread must never die
                log.exception("the real-time loop failed; it goes on")
                self._stop.wait(0.01)

    def _run(self) -> None:
        clock = self._clock
        st = self.settings
        inbox = self._inbox
        slots = self._slots
        wake = self._wake
        aimed: float | None = None  # the arrival time the last sleep aimed at
        misses = 0  # consecutive empty polls since the last sample
        up = 2e-5
        rate = min(max(st.wake_hit_rate, 0.05), 0.95)
        down = up * (1.0 - rate) / rate
        period_cap = 1e-3
        self._window.loop_cpu0 = time.thread_time()
        while not self._stop.is_set():
            self.turned = now = clock()
            while inbox:
                kind, arg = inbox.popleft()
                self._handle(kind, arg)
            if not slots:
                self._report(now, force=False)
                wake.wait(st.idle_wait_s)
                wake.clear()
                continue
            t0 = now
            n = 0
            hook = self.step_hook
            for s in list(slots.values()):
                try:
                    # each driver reads the clock after its own drain: a `now` read before
                    # an earlier slot's step would make samples that arrived meanwhile look
                    # early and set the lateness floor too low (every later command then
                    # reads as too late: an overload abort with the loop on time)
                    n += s.step()
                    if hook is not None:
                        hook(s)
                except Exception as exc:  # noqa: BLE001 - one check's bug never stops the loop
                    log.exception("check %s failed in its step; released", s.check_id)
                    try:
                        s.fail(exc)
                    except Exception:  # noqa: BLE001 - the link itself is broken
                        log.exception("check %s: release after its failure failed", s.check_id)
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
            if aimed is not None:
                # The wake-up aimed at a predicted arrival: a stochastic quantile tracker
                # moves the aim so that ``wake_hit_rate`` of wake-ups find the sample there.
                if n:
                    self.wakes["hit"] += 1
                    off = self.wake_offset_s - down
                    self.wake_offset_s = off if off > -period_cap else -period_cap
                    aimed = None
                elif now >= aimed:
                    self.wakes["miss"] += 1
                    off = self.wake_offset_s + up
                    self.wake_offset_s = off if off < period_cap else period_cap
                    aimed = None
            if n:
                misses = 0
                continue
            due = min((s.next_due() for s in slots.values()), default=-math.inf)
            target = due + self.wake_offset_s
            wait = target - t1
            if wait > 0.0 and misses == 0:
                aimed = target
                if wait > st.idle_wait_s:
                    wait = st.idle_wait_s
                    aimed = None
            else:
                # nothing due yet known, or the aimed arrival missed: back off
                self.wakes["poll"] += 1
                wait = st.poll_s * (1 << misses) if misses < 16 else st.poll_max_s
                if wait > st.poll_max_s:
                    wait = st.poll_max_s
                misses += 1
            if wake.wait(wait):
                wake.clear()

    def _report(self, now: float, force: bool) -> None:
        w = self._window
        span = now - w.start
        if span < self.settings.report_interval_s and not force:
            return
        tt = time.thread_time()  # called from the loop thread only
        lat = sorted(w.lateness)
        p99 = lat[min(len(lat) - 1, int(0.99 * len(lat)))] if lat else 0.0
        rep = LoadReport(
            active=len(self._slots),
            utilisation=w.busy / span if span > 0 else 0.0,
            cost_s_per_sample=w.busy / w.samples if w.samples else 0.0,
            samples_per_s=w.samples / span if span > 0 else 0.0,
            lateness_p99_s=p99,
            lateness_max_s=lat[-1] if lat else 0.0,
            cpu_s_per_sample=(time.process_time() - w.cpu0) / w.samples if w.samples else 0.0,
            loop_cpu_s_per_sample=(tt - w.loop_cpu0) / w.samples if w.samples else 0.0,
            wake_offset_s=self.wake_offset_s,
        )
        self.last_report = rep
        self._window = _Window(now, loop_cpu0=tt)
        self._emit(rep)
