"""Run one check in-process: a :class:`~service.engine.driver.CheckDriver` over an
:class:`~service.link.ActuatorLink`, in plant time, as fast as the CPU allows.

The same driver runs every check of the real-time engine over Zenoh; here its
clock is the plant's (:class:`~service.link.LinkPoller`), so a simulated check of
several seconds takes a fraction of one. The valves are released on every path
out (the driver's end, or an exception).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass

from .core.check import CheckConfig, CheckReport, StandstillCheck
from .core.errors import ParameterError
from .core.params import ActuatorParams, actuator_from_description
from .core.types import CheckKind
from .engine.driver import CheckDriver, CheckJob, DriverEvent, SlotFinished
from .link import ActuatorLink, LinkPoller

__all__ = ["RunSettings", "run_check"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RunSettings:
    """Runner timeouts (the driver's clock: plant time while the plant talks)."""

    window_timeout_s: float = 5.0
    """Give up when the window is not granted within this time."""
    silence_timeout_s: float = 0.25
    """Abort (stale) when no event at all arrives for this long."""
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

    Parameters
    ----------
    link : ActuatorLink
        The actuator.
    config : CheckConfig
        Check settings.
    kind : {"homing", "self_check"}
        What the check is for.
    check_id : str
        Identifier carried by the window request and the release.
    settings : RunSettings, optional
        Timeouts.
    params : ActuatorParams, optional
        The actuator's parameters; parsed from ``link.describe()`` if None.
    clock : callable
        Wall clock, for silence (plant time stands still while the link is silent).
    on_step : callable, optional
        Called with the check after every processed pressure sample.
    cancel : callable, optional
        Polled before every step; a non-empty string it returns aborts the check with
        that reason: after the controlled restore when the check has driven the
        chambers and the data still flows, at once otherwise.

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
    poller = LinkPoller(link, timeout_s=min(rs.silence_timeout_s, rs.window_timeout_s), wall=clock)
    job = CheckJob(
        check_id=check_id,
        aid=params.aid,
        kind=kind,
        params=params,
        config=config,
        window_timeout_s=rs.window_timeout_s,
        silence_timeout_s=rs.silence_timeout_s,
        window_duration_s=rs.window_duration_s,
    )
    done: list[SlotFinished] = []

    def emit(ev: DriverEvent) -> None:
        if isinstance(ev, SlotFinished):
            done.append(ev)

    driver: CheckDriver | None = None
    try:
        driver = CheckDriver(poller, job, emit, poller.clock, on_step=on_step)
        cancelled = False
        while not driver.ended:
            if cancel is not None and not cancelled:
                why = cancel()
                if why:
                    cancelled = True
                    driver.cancel(why, restore=True)
            driver.step()
    except Exception as exc:  # never leave the valves driven
        log.exception("check %s crashed", check_id)
        if driver is None or not driver.ended:
            reason = f"internal error: {type(exc).__name__}: {exc}"
            link.release(check_id, reason)
            if driver is not None:
                driver.check.abort(reason, restore=False)
                return driver.check.report()
            return CheckReport.aborted(
                check_id, params.aid, kind, params.position_sensor.kind, reason
            )
    assert done
    report = done[0].report
    report.counters.update({f"link_{k}": v for k, v in done[0].link.items()})
    return report
