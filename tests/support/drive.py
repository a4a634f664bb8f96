"""Drive one check to its end in plant time over a test's own poller (a link that stalls,
lags or bursts): what :func:`service.runner.run_check` does over its plain
:class:`~service.link.LinkPoller`."""

from __future__ import annotations

from collections.abc import Callable

from service.core.check import StandstillCheck
from service.engine.driver import CheckDriver, CheckJob, DriverEvent, SlotFinished
from service.link import LinkPoller

__all__ = ["drive"]


def drive(
    poller: LinkPoller,
    job: CheckJob,
    on_step: Callable[[StandstillCheck], None] | None = None,
) -> SlotFinished:
    """Step a :class:`CheckDriver` over ``poller`` until it ends; its one ``SlotFinished``."""
    done: list[SlotFinished] = []

    def emit(ev: DriverEvent) -> None:
        if isinstance(ev, SlotFinished):
            done.append(ev)

    driver = CheckDriver(poller, job, emit, poller.clock, on_step=on_step)
    while not driver.ended:
        driver.step()
    (fin,) = done
    return fin
