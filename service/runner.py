"""Drive one :class:`~service.core.check.StandstillCheck` through an :class:`ActuatorLink`.

The runner owns the check's lifecycle around the pure state machine: it asks
for the window, waits for the grant, feeds events, sends the commands, and
always releases the valves at the end, whatever happens (also on exceptions).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass

from .core.check import CheckConfig, CheckReport, StandstillCheck
from .core.errors import ParameterError
from .core.params import ActuatorParams, actuator_from_description
from .core.types import (
    CheckKind,
    PositionSample,
    PressureSample,
    ValveCommand,
    WindowState,
)
from .link import ActuatorLink, BatchingLink

__all__ = ["RunSettings", "run_check"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RunSettings:
    """Runner timeouts; plant time where the plant talks, wall time where it is silent."""

    window_timeout_s: float = 5.0
    """Give up when the window is not granted within this time."""
    silence_timeout_s: float = 0.25
    """Abort (stale) when no event at all arrives for this long (wall clock)."""
    window_duration_s: float = 20.0
    """Window length asked for."""


def run_check(
    link: ActuatorLink,
    config: CheckConfig,
    kind: CheckKind,
    check_id: str,
    settings: RunSettings | None = None,
    params: ActuatorParams | None = None,
    clock: Callable[[], float] = time.monotonic,
    on_step: Callable[[StandstillCheck], None] | None = None,
    cancel: Callable[[], str | None] | None = None,
) -> CheckReport:
    """Run one check to its end and return its report.

    The valves are released on every path out of this function.

    Parameters
    ----------
    link : ActuatorLink
        The actuator. If it is also a :class:`~service.link.BatchingLink`, a
        command is sent only when no newer pressure sample is already queued
        (every sample is still processed by the check, in order).
    config : CheckConfig
        Check settings.
    kind : {"homing", "self_check"}
        What the check is for.
    check_id : str
        Identifier carried by the window request and the release.
    settings : RunSettings, optional
        Runner timeouts.
    params : ActuatorParams, optional
        The actuator's parameters; parsed from ``link.describe()`` if None.
    clock : callable
        Wall clock for the silence and window timeouts.
    on_step : callable, optional
        Called with the check after every processed pressure sample.
    cancel : callable, optional
        Polled between events; a non-empty string it returns aborts the check
        with that reason (the link should then wake ``next_event`` promptly).

    Returns
    -------
    CheckReport
    """
    rs = settings or RunSettings()
    if params is None:
        try:
            params = actuator_from_description(link.describe())
        except ParameterError as exc:
            return CheckReport.aborted(check_id, "?", kind, "?", f"bad actuator description: {exc}")
    check = StandstillCheck(params, config, check_id, kind)
    released = False

    def release(reason: str) -> None:
        nonlocal released
        if not released:
            released = True
            link.release(check_id, reason)

    backlog = link.pressure_backlog if isinstance(link, BatchingLink) else None
    held: ValveCommand | None = None  # newest command, waiting for the queue to drain
    superseded = 0

    def cancelled() -> bool:
        why = cancel() if cancel is not None else None
        if why:
            check.abort(why)
            return True
        return False

    try:
        link.request_window(check_id, rs.window_duration_s)
        if not _await_grant(link, check, rs, clock, cancelled):
            reason = check.reason or f"window not granted within {rs.window_timeout_s:.1f} s"
            release(reason)
            return CheckReport.aborted(
                check_id, params.aid, kind, params.position_sensor.kind, reason
            )
        last_event = clock()
        while not check.finished:
            if held is not None and backlog is not None and backlog() == 0:
                link.send_valves(held)
                held = None
            ev = link.next_event(timeout_s=rs.silence_timeout_s)
            if cancelled():
                break
            now = clock()
            if ev is None:
                if now - last_event > rs.silence_timeout_s:
                    check.abort(f"stale: no sample for {now - last_event:.2f} s")
                continue
            last_event = now
            if isinstance(ev, PressureSample):
                cmd = check.on_pressure(ev)
                if cmd is not None:
                    if backlog is None:
                        link.send_valves(cmd)
                    else:
                        if held is not None:
                            superseded += 1
                            check.command_superseded(held)
                        held = cmd
                if on_step is not None:
                    on_step(check)
            elif isinstance(ev, PositionSample):
                check.on_position(ev)
            elif isinstance(ev, WindowState):
                check.on_window(ev.granted, ev.load_n)
        report = check.report()
        if backlog is not None:
            report.counters["commands_superseded"] = superseded
        release(report.reason or "check finished")
        return report
    except Exception as exc:  # never leave the valves driven
        log.exception("check %s crashed", check_id)
        check.abort(f"internal error: {type(exc).__name__}: {exc}")
        release(check.reason)
        return check.report()
    finally:
        if not released:
            release(check.reason or "runner exit")


def _await_grant(
    link: ActuatorLink,
    check: StandstillCheck,
    rs: RunSettings,
    clock: Callable[[], float],
    cancelled: Callable[[], bool],
) -> bool:
    """Wait for ``granted``; feed position samples meanwhile. Plant time bounds the wait."""
    start_wall = clock()
    first_t: float | None = None
    while True:
        ev = link.next_event(timeout_s=min(rs.silence_timeout_s, rs.window_timeout_s))
        if cancelled():
            return False
        now = clock()
        if now - start_wall > rs.window_timeout_s:
            return False
        if ev is None:
            continue
        if first_t is None:
            first_t = ev.t
        elif ev.t - first_t > rs.window_timeout_s:
            return False
        if isinstance(ev, WindowState) and ev.granted:
            return True
        if isinstance(ev, PositionSample):
            check.on_position(ev)
