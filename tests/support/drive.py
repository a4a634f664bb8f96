"""Drive one check to its end in plant time over a test's own poller (a link that stalls,
lags or bursts): what :func:`service.runner.run_check` does over its plain
:class:`~service.link.LinkPoller`."""

from __future__ import annotations

from collections.abc import Callable

from service.core.check import StandstillCheck
from service.engine.driver import CheckDriver, CheckJob, DriverEvent, SlotFinished
from service.link import LinkPoller

__all__ = ["drive", "driver_for"]


def driver_for(
    poller: LinkPoller,
    job: CheckJob,
    on_step: Callable[[StandstillCheck], None] | None = None,
) -> tuple[CheckDriver, list[SlotFinished]]:
    """A :class:`CheckDriver` over ``poller`` in plant time, and the list its
    ``SlotFinished`` events go to (for a test that steps it itself)."""
    done: list[SlotFinished] = []

    def emit(ev: DriverEvent) -> None:
        if isinstance(ev, SlotFinished):
            done.append(ev)

    return CheckDriver(poller, job, emit, poller.clock, on_step=on_step), done


def drive(
    poller: LinkPoller,
    job: CheckJob,
    on_step: Callable[[StandstillCheck], None] | None = None,
) -> SlotFinished:
    """Step a :class:`CheckDriver` over ``poller`` until it ends; its one ``SlotFinished``."""
    driver, done = driver_for(poller, job, on_step)
    while not driver.ended:
        driver.step()
    (fin,) = done
    return fin
