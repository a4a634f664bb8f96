"""One check driven over a :class:`~service.link.PollingLink`, by whoever owns the clock.

:class:`CheckDriver` is what both paths share: the real-time loop steps one per
active check against the wall clock over Zenoh channels
(:mod:`service.engine.zenoh_link`), and :func:`service.runner.run_check` steps one
in plant time over the in-process simulated plant. Around the pure
:class:`~service.core.check.StandstillCheck` it owns the window wait, the
timeouts, the batching of samples that piled up, the command deadlines and the
release.

Real time is judged by the plant clock, never by arrival alone:

* **lateness** of a sample is how much later than the best case it was
  processed: ``(now − t) − min(now − t)`` over the check;
* a batch of samples that piled up (a host stall) is processed in order and
  only the newest command is sent (the older ones would reach the valves after
  their successor); the check is told, so its estimator integrates the flows
  the valves really kept (:meth:`~service.core.check.StandstillCheck.command_superseded`);
* a stall is ridden through by the plant clock and the command deadlines: over
  the samples after the last sent command's deadline (``t + valid_for_s``) the
  adapter held the chambers (PROTOCOL.md: closed centre, they hold their mass),
  so the check integrates zero flow there whatever it computes; a command that
  would reach the plant after its own deadline is not sent (the hold goes on);
* the check aborts for **overload** (with the controlled restore, never ok)
  when the holds no longer look like stalls: one longer than ``max_hold_s``, or
  more than ``max_held_fraction`` of the recent samples held — the loop cannot
  keep real time.

A pressure sensor that **freezes or saturates** repeats one reading bit for bit.
While the check drives the chambers (pressurise, excite, restore) their pressures
move by design, and a live sensor's noise makes two readings differ; so a chamber
whose reading stays identical for ``frozen_s`` is a dead sensor, and the check ends
at once, without a restore (its loop would chase the dead reading and push the true
force out of its margin: on the reference bench a frozen P sensor moved the piston
0.55 mm before the force guard fired, 50 ms after the freeze). During an abort's
restore it stops the restore (a second breach).

No check outlives its **wall-clock bound**, whatever its samples say: the check's own
bounds (its timeout, its restore's) run on the plant clock that the samples carry, and
samples that keep arriving without ever being believed never reach them. From the grant,
after the check's timeout plus ``overtime_s`` of wall time it is aborted (with the
controlled restore the data allows), and ``overtime_s`` past the restore's bound it is
released at once.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

from ..core.check import CheckConfig, CheckReport, StandstillCheck
from ..core.params import ActuatorParams
from ..core.types import (
    CheckKind,
    Phase,
    PositionSample,
    PressureSample,
    ValveCommand,
    WindowState,
)
from ..link import PollingLink

__all__ = [
    "CheckJob",
    "DriverSettings",
    "CheckDriver",
    "DriverEvent",
    "SlotStarted",
    "SlotDrove",
    "LiveSample",
    "SlotFinished",
]


@dataclass(frozen=True)
class CheckJob:
    """What a driver needs to run one check."""

    check_id: str
    aid: str
    kind: CheckKind
    params: ActuatorParams
    config: CheckConfig
    window_timeout_s: float = 5.0
    """Give up when the window is not granted within this time (the driver's clock)."""
    silence_timeout_s: float = 0.25
    """Abort (stale, no restore) after this long without any pressure sample, or without
    one the check believed (all held as outliers or dropped: the data is in doubt)."""
    window_duration_s: float = 20.0
    """Window length asked for."""


@dataclass(frozen=True)
class DriverSettings:
    live_rate_hz: float = 50.0
    """``diag/<aid>/live`` rate per check (PROTOCOL.md: at most 50 Hz)."""
    max_hold_s: float = 0.2
    """Abort (overload) when the valves have held this long without a live command."""
    max_held_fraction: float = 0.25
    """Abort (overload) when more than this fraction of the last ``held_window`` samples
    fell in holds."""
    held_window: int = 1000
    """Judged once this many samples are in (judging from 200 stopped checks behind from
    their start sooner, but read a plant clock behind the wall as holds: docs/performance.md)."""
    handback_silence_s: float = 0.5
    """PROTOCOL.md: with no command for this long the adapter hands the valves back. A
    driver not stepped this long (a stopped or starved process) aborts stale before it
    judges the samples that piled up (the adapter drove them, not the check)."""
    frozen_s: float = 0.02
    """Abort (sensor) when one chamber's reading stays bit-for-bit the same this long while
    the check drives the chambers (at least 3 samples)."""
    overtime_s: float = 1.0
    """Wall-clock slack past the check's plant-time bounds (module docstring)."""


@dataclass(frozen=True)
class SlotStarted:
    """The driver took the check: subscribed and asked for the window."""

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
    """Transport counters: samples, commands sent and superseded, lateness (µs)."""
    dropped: dict[str, int]
    """Payloads dropped per ``key|reason``."""


DriverEvent = SlotStarted | SlotDrove | LiveSample | SlotFinished

_REQUESTED, _RUNNING, _ENDED = 0, 1, 2
_DRIVING = (Phase.PRESSURISE, Phase.EXCITE, Phase.RESTORE)


class CheckDriver:
    """One check over one link (module docstring).

    Parameters
    ----------
    link : PollingLink
        The actuator, opened by the driver (subscribed, window asked for).
    job : CheckJob
        The check.
    emit : callable
        Where :data:`DriverEvent` messages go (must not block).
    clock : callable
        The driver's clock: the wall in the loop, plant time in-process. :meth:`step`
        takes its ``now`` from it unless the caller passes one.
    settings : DriverSettings, optional
        Knobs.
    on_step : callable, optional
        Called with the check after every processed pressure sample (in-process runs).
    """

    def __init__(
        self,
        link: PollingLink,
        job: CheckJob,
        emit: Callable[[DriverEvent], None],
        clock: Callable[[], float],
        settings: DriverSettings | None = None,
        on_step: Callable[[StandstillCheck], None] | None = None,
    ) -> None:
        self.link = link
        self.job = job
        self.check_id = job.check_id
        self.aid = job.aid
        self._emit = emit
        self._on_step = on_step
        st = self._settings = settings or DriverSettings()
        self._held_ring: deque[bool] = deque()
        self._held_n = 0
        self._held_window = st.held_window
        self.check = StandstillCheck(job.params, job.config, job.check_id, job.kind)
        self.period = job.params.sample_period_s
        self._frozen_n = max(3, math.ceil(st.frozen_s / self.period - 1e-9))
        self._same = [0, 0]  # consecutive accepted samples repeating each chamber's reading
        self._prev_p = (math.nan, math.nan)
        self.state = _REQUESTED
        self._clock = clock
        link.open(job.check_id, job.window_duration_s)
        self.created = now = clock()
        self._last_pressure = now
        self._floor = math.inf  # min(now − t): best transport + pickup delay seen
        self._last_poll = now
        self._late_max = 0.0
        self._own_lag = 0.0  # longest gap between two polls that found samples waiting
        self._last_t = -math.inf  # plant time of the newest pressure sample processed
        self._last_sent: ValveCommand | None = None
        self._drove = False
        self._live_dt = 1.0 / st.live_rate_hz
        self._next_live = -math.inf
        self._cancel: tuple[str, bool] | None = None
        self._cancelled = False
        self._released = False
        self._rebases = 0  # the check's first-sample rebases seen (its clock restarted)
        g, cfg = job.config.guards, job.config
        self._overtime = (g.timeout_s + st.overtime_s,
                          g.timeout_s + cfg.abort_restore_max_s + 2.0 * st.overtime_s)
        """Wall time from the grant to the abort, and to the release at once."""
        self._granted_at = math.inf
        self._last_believed = math.inf  # clock time of the last sample the check took
        self._overdue = 0  # wall-clock bounds passed (module docstring)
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
            "own_lag_max_us": 0,
            "overload_aborts": 0,
            "commands_too_late": 0,
            "sensor_aborts": 0,
        }
        self.lateness: list[float] = []
        """Lateness of every processed pressure sample (s); the loop drains it."""

    # ------------------------------------------------------------ control
    @property
    def ended(self) -> bool:
        return self.state == _ENDED

    def cancel(self, reason: str, restore: bool = True) -> None:
        """Abort at the next step: with the controlled restore if ``restore`` and the data
        still flows, else release at once. A later cancel without restore still cuts a
        restore short (the data is gone); one with restore is ignored."""
        if self._cancelled and restore:
            return
        self._cancel = (reason, restore)

    def next_due(self) -> float:
        """Clock time the next pressure sample is expected (``-inf``: unknown, poll)."""
        if self.state != _RUNNING or self._floor == math.inf:
            return -math.inf
        return self._last_t + self.period + self._floor

    # --------------------------------------------------------------- step
    def step(self, now: float | None = None) -> int:
        """Drain the link and step the check; return the pressure samples processed."""
        if self.state == _ENDED:
            return 0
        check = self.check
        if self._cancel is not None:
            reason, restore = self._cancel
            self._cancel = None  # once: a second abort would cut the restore short
            self._cancelled = True
            check.abort(reason, restore=restore if self.state == _RUNNING else False)
        pressure, side = self.link.drain()
        if now is None:
            now = self._clock()
        stalled = now - self._last_poll
        if (
            self.state == _RUNNING
            and not check.finished
            and stalled >= self._settings.handback_silence_s
        ):
            # the driver itself was not stepped (the process stopped or starved): its commands
            # stopped as long, and the adapter has taken the valves back; the samples that
            # piled up are no longer the check's to judge
            check.abort(
                f"stale: the service was not stepped for {stalled:.2f} s (its commands "
                "stopped; the adapter takes the valves back after "
                f"{self._settings.handback_silence_s:.1f} s)",
                restore=False,
            )
        n = 0
        if pressure:
            n = self._process(pressure, side, now)
        elif side:
            self._feed_side(side, math.inf)
        self._last_poll = now
        if self.state == _REQUESTED:
            if check.finished:
                self._end()
            elif now - self.created > self.job.window_timeout_s:
                check.abort(f"window not granted within {self.job.window_timeout_s:.1f} s")
                self._end()
            return n
        if not check.finished and now - self._last_pressure > self.job.silence_timeout_s:
            check.abort(
                f"stale: no pressure sample for {now - self._last_pressure:.2f} s",
                restore=False,
            )
        elif not check.finished and now - self._last_believed > self.job.silence_timeout_s:
            check.abort(
                f"stale: no pressure sample believed for {now - self._last_believed:.2f} s "
                "(samples arrived, every one held or dropped)",
                restore=False,
            )
        ot = self._overtime
        if (not check.finished and self._overdue < len(ot)
                and now - self._granted_at > ot[self._overdue]):
            self._overdue += 1
            check.abort(
                f"timeout: still running {now - self._granted_at:.1f} s after the grant "
                "(its samples never reached the check's own bounds)",
                restore=self._overdue == 1,  # past the second bound: released at once
            )
        if check.finished:
            self._end()
        return n

    def _feed_side(self, events: list[PositionSample | WindowState], upto: float) -> None:
        """Feed side events with ``t <= upto`` (they are in plant-time order)."""
        check = self.check
        i = 0
        c = self.counters
        for ev in events:
            if ev.t > upto:
                break
            i += 1
            if isinstance(ev, PositionSample):
                c["position"] += 1
                check.on_position(ev)
            else:
                c["window"] += 1
                if self.state == _REQUESTED:
                    if ev.granted:
                        self.state = _RUNNING
                        self._granted_at = self._last_believed = self._clock()
                        check.on_window(True, ev.load_n, ev.t)
                else:
                    check.on_window(ev.granted, ev.load_n, ev.t)
        del events[:i]

    def _process(
        self,
        batch: list[PressureSample],
        side: list[PositionSample | WindowState],
        now: float,
    ) -> int:
        check = self.check
        cmd_late = 0.0
        cmd: ValveCommand | None = None
        # The loop's own share of the delay: the samples arrived after the previous poll.
        gap = now - self._last_poll
        if gap > self._own_lag:
            self._own_lag = gap
        self._last_pressure = now
        c = self.counters
        c["batches"] += 1
        nb = len(batch)
        c["pressure"] += nb
        if nb > c["max_batch"]:
            c["max_batch"] = nb
        lateness = self.lateness
        on_step = self._on_step
        last_sent = self._last_sent
        expiry = last_sent.t + last_sent.valid_for_s if last_sent is not None else math.inf
        cmd_held = False
        held_ring = self._held_ring
        for s in batch:
            if side:
                self._feed_side(side, s.t)
            if self.state != _RUNNING:
                continue  # before the grant the check takes only position samples
            held = s.t >= expiry
            new = check.on_pressure(s, held=held)
            if check.rebases != self._rebases:
                # the check forgot its first sample (a forged one): so does the clock
                self._rebases = check.rebases
                self._floor, self._last_t = math.inf, -math.inf
            if check.last_t == s.t:
                # accepted (a sample the check drops — replayed, out of order, malformed —
                # says nothing about the plant's clock)
                self._last_believed = now
                delay = now - s.t
                if delay < self._floor:
                    self._floor = delay
                late = delay - self._floor
                lateness.append(late)
                # the force guard's look-ahead: how late this sample's answer will be
                check.reaction_s = late + self.period
                if late > self._late_max:
                    self._late_max = late
                if s.t > self._last_t:
                    self._last_t = s.t
                held_ring.append(held)
                if held:
                    self._held_n += 1
                if len(held_ring) > self._held_window and held_ring.popleft():
                    self._held_n -= 1
                if new is not None:
                    cmd_late = late
                self._watch_sensors(s)
            if new is not None:
                if cmd is not None and not cmd_held:
                    c["commands_superseded"] += 1
                    check.command_superseded(cmd)
                cmd, cmd_held = new, held
            if on_step is not None:
                on_step(check)
        if self.state == _RUNNING and not check.finished:
            self._watch_holds(expiry)
        if side:
            self._feed_side(side, math.inf)
        if cmd is not None and not check.finished:
            self._send(cmd, cmd_late)
        if self.state == _RUNNING and self._last_t >= self._next_live:
            self._next_live = self._last_t + self._live_dt
            st = check.live()
            if st is not None:
                self._emit(LiveSample(self.check_id, self.aid, *st))
        return nb

    def _send(self, cmd: ValveCommand, late: float) -> None:
        """Send ``cmd`` unless it would reach the plant after its own deadline.

        Judged against the plant clock as the best transport delay lets us know it: a
        command whose sample is ``late`` by about its whole deadline reaches a plant
        whose clock runs with the wall after that deadline; the adapter would drop it.
        It is not sent, and the hold goes on (the next samples are integrated as held)."""
        if late > cmd.valid_for_s - self.period:
            self.counters["commands_too_late"] += 1
            return
        self.link.send_valves(cmd)
        self._last_sent = cmd
        self.counters["commands_sent"] += 1
        if not self._drove:
            self._drove = True
            self._emit(SlotDrove(self.check_id, self.aid))

    def _watch_sensors(self, s: PressureSample) -> None:
        """Abort when a chamber's reading has repeated bit for bit for ``frozen_s`` while
        the check drives the chambers (module docstring)."""
        same, prev = self._same, self._prev_p
        same[0] = same[0] + 1 if s.p_p == prev[0] else 0
        same[1] = same[1] + 1 if s.p_n == prev[1] else 0
        self._prev_p = (s.p_p, s.p_n)
        n = self._frozen_n - 1  # repeats after the first of the identical readings
        if same[0] < n and same[1] < n:
            return
        check = self.check
        if check.finished or check.phase not in _DRIVING:
            return
        side, value = ("P", s.p_p) if same[0] >= n else ("N", s.p_n)
        self.counters["sensor_aborts"] += 1
        check.abort(
            f"sensor: the {side} chamber's pressure reading stayed at {value:.0f} Pa for "
            f"{self._frozen_n} samples while the check drove it (frozen or saturated)",
            restore=False,
        )

    def _watch_holds(self, expiry: float) -> None:
        """Abort for overload when the holds are no stalls any more (module docstring)."""
        st = self._settings
        why = None
        hold = self._last_t - expiry if self._last_t > expiry else 0.0
        if hold > st.max_hold_s:
            why = (
                f"the valves held the chambers for {hold * 1e3:.0f} ms without a live command "
                f"(limit {st.max_hold_s * 1e3:.0f} ms)"
            )
        elif (
            len(self._held_ring) >= self._held_window
            and self._held_n > st.max_held_fraction * self._held_window
        ):
            why = (
                f"{self._held_n} of the last {self._held_window} samples fell in holds "
                f"(limit {st.max_held_fraction:.0%})"
            )
        if why is None:
            return
        self.counters["overload_aborts"] += 1
        self.check.abort(
            f"overload: {why}; real time is not kept (the loop's own longest wait "
            f"{self._own_lag * 1e3:.0f} ms)",
            restore=True,
        )

    def fail(self, exc: BaseException) -> None:
        """End after an unexpected error of this check's step (or of its ending): release
        at once unless released (its state is not to be trusted for a restore), report it
        aborted, free the loop for the rest. Every check reports its end exactly once."""
        if self.state == _ENDED:  # reported already: state ENDED is set only to report
            return
        reason = f"internal error: {type(exc).__name__}: {exc}"[:500]
        try:
            if not self._released:
                self._released = True
                self.link.release(
                    self._last_t if self._last_t > -math.inf else 0.0, self.check_id, reason
                )
        finally:
            self.link.close()
            self.state = _ENDED
            self.release_reason = reason
            job = self.job
            report = CheckReport.aborted(
                job.check_id, job.aid, job.kind, job.params.position_sensor.kind, reason,
                refused=not self._drove,
            )
            self._emit(SlotFinished(self.check_id, self.aid, report, dict(self.counters), {}))

    def _end(self) -> None:
        report = self.check.report()
        reason = report.reason or "check finished"
        c = dict(self.counters)
        c["lateness_max_us"] = _us(self._late_max)
        c["own_lag_max_us"] = _us(self._own_lag)
        self.link.release(
            self._last_t if self._last_t > -math.inf else 0.0, self.check_id, reason[:500]
        )
        self._released = True
        self.link.close()
        self.state = _ENDED
        self.release_reason = reason
        self._emit(SlotFinished(self.check_id, self.aid, report, c, self.link.drops.snapshot()))


def _us(s: float) -> int:
    """Seconds as whole microseconds for a counter (−1: not a finite time)."""
    return int(s * 1e6) if math.isfinite(s) else -1
