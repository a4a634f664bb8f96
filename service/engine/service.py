"""One service instance, assembled: registry, lifecycle, real-time loop, Zenoh node, history.

:func:`build_service` makes it from :class:`~service.settings.Settings`; ``standstill
serve`` and ``standstill demo`` both use it. The process is whole without HTTP:
history, calibrations and schedules live here, the REST API is a client of it.

Examples
--------
::

    with build_service(settings) as svc:
        check_id = svc.start_check("press-7", "homing")
        result = svc.wait_result(check_id, timeout_s=30)
"""

from __future__ import annotations

import contextlib
import logging
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import zenoh

from ..core.calibration import Calibration
from ..core.check import CheckConfig
from ..core.errors import CheckRefused, SampleError, UnknownCheck
from ..core.params import ActuatorParams
from ..core.results import CheckResult
from ..protocol.codec import DropCounter, decode_position
from ..protocol.zenoh_config import ZenohOptions, build_config, log_listening
from ..settings import Settings
from . import health as policy
from .driver import CheckDriver
from .events import EventBus
from .lifecycle import Admission, CheckRecord, Lifecycle
from .node import ZenohNode
from .ownership import Ownership
from .realtime import LoadReport, LoopSettings
from .registry import ActuatorStatus, Registry

__all__ = ["StandstillService", "build_service", "zenoh_options", "ServiceMetrics"]

log = logging.getLogger(__name__)


def zenoh_options(settings: Settings) -> ZenohOptions:
    """The session options of ``settings.zenoh``."""
    z = settings.zenoh
    return ZenohOptions(
        config_file=z.config_file,
        mode=z.mode,
        connect=z.connect,
        listen=z.listen,
        multicast_scouting=z.multicast_scouting,
    )


@dataclass(frozen=True)
class ServiceMetrics:
    """Counters of the engine (for ``/metrics`` and the benchmarks)."""

    active_checks: int
    queued_checks: int
    actuators_present: int
    started_total: int
    finished_total: dict[tuple[str, str], int]
    dropped_payloads: dict[str, int]
    load: LoadReport | None


class StandstillService:
    """One service instance (module docstring).

    Parameters
    ----------
    settings : Settings
        The settings.
    zenoh_config : zenoh.Config, optional
        Session configuration; from ``settings.zenoh`` if None.
    check_config : CheckConfig, optional
        Overrides ``settings.check.check_config()`` (tests, benchmarks).
    step_hook : callable, optional
        Called by the real-time loop after each slot step (tests slow it down).
    """

    def __init__(
        self,
        settings: Settings | None = None,
        zenoh_config: zenoh.Config | None = None,
        check_config: CheckConfig | None = None,
        step_hook: Callable[[CheckDriver], None] | None = None,
    ) -> None:
        self.settings = s = settings or Settings()
        self._zconf = zenoh_config
        self.config = check_config or s.check.check_config()
        self.bus = EventBus()
        self.registry = Registry()
        self._step_hook = step_hook
        self._session: zenoh.Session | None = None
        self._stack = contextlib.ExitStack()
        self.node: ZenohNode | None = None
        self.lifecycle: Lifecycle | None = None
        self.ownership: Ownership | None = None
        """Which actuators this instance drives in its fleet (``diag/lease/<aid>/*``)."""
        self.extensions: list[Any] = []
        """Parts started after the node and closed before it (history, scheduler, ...)."""

    # ------------------------------------------------------------ lifetime
    @property
    def session(self) -> zenoh.Session:
        if self._session is None:
            raise RuntimeError("the service is not started")
        return self._session

    def start(self) -> StandstillService:
        """Open the session and start every part."""
        if self._session is not None:
            return self
        s = self.settings
        self._stack = contextlib.ExitStack()
        if s.engine.switch_interval_s is not None:
            self._stack.callback(sys.setswitchinterval, sys.getswitchinterval())
            sys.setswitchinterval(s.engine.switch_interval_s)
        conf = self._zconf if self._zconf is not None else build_config(zenoh_options(s))
        self._session = self._stack.enter_context(zenoh.open(conf))
        log_listening(self._session, log, f"standstill service {s.instance}")
        try:
            self._build()
        except Exception:
            self.close()
            raise
        log.info("standstill service %s started", s.instance)
        return self

    def _build(self) -> None:
        s = self.settings
        node_ref: list[ZenohNode] = []

        class _LoopPort:
            def submit(self, job: Any) -> None:
                node_ref[0].loop.submit(job)

            def submit_cancel(self, check_id: str, reason: str, restore: bool = True) -> None:
                node_ref[0].loop.submit_cancel(check_id, reason, restore)

        self.lifecycle = Lifecycle(
            self.registry,
            _LoopPort(),
            self.bus,
            s.instance,
            self.config,
            {
                "window_timeout_s": s.check.window_timeout_s,
                "silence_timeout_s": s.check.silence_timeout_s,
                "window_duration_s": s.check.window_duration_s,
            },
            Admission(
                max_active=s.engine.max_active,
                utilisation_limit=s.engine.utilisation_limit,
                cost_s_per_sample=s.engine.cost_s_per_sample,
                max_queued=s.engine.max_queued,
                ramp_s=s.engine.ramp_s,
                cpu_cores=s.engine.cpu_cores or float(len(os.sched_getaffinity(0))),
            ),
            policy.HealthPolicy(s.health.maintenance_after_aborts),
        )
        self.node = ZenohNode(
            self.session,
            s.instance,
            s.plant_keys,
            s.diag_keys,
            self.registry,
            self.lifecycle,
            self.bus,
            serve=s.actuators.serve,
            describe=s.actuators.description_for,
            describe_timeout_s=s.actuators.describe_timeout_s,
            health_interval_s=s.health.interval_s,
            loop_settings=LoopSettings(
                live_rate_hz=s.engine.live_rate_hz,
                express_valves=s.engine.express_valves,
                max_hold_s=s.engine.max_hold_s,
            ),
            step_hook=self._step_hook,
        )
        node_ref.append(self.node)
        from .api_server import EngineApi
        from .local_port import LocalPort
        from .ownership import MemberInfo, Ownership

        self.ownership = Ownership(
            self.session,
            MemberInfo(s.instance, tuple(s.actuators.serve), tuple(s.fleet.pin)),
            s.plant_keys,
            s.diag_keys,
            self.registry,
            self.lifecycle,
            self.bus,
            settle_s=s.fleet.settle_s,
            api_timeout_s=max(2.0, s.fleet.timeout_s),
            health_policy=self.lifecycle.health_policy,
        )
        self.lifecycle.gate = self.ownership
        self.node.answers = self.ownership.answers
        self.node.on_appeared = self.ownership.poke
        EngineApi(LocalPort(self), self.node, self.ownership).install()
        for ext in self.extensions:
            if hasattr(ext, "attach"):
                ext.attach(self)
        self.node.start()
        self.ownership.start()
        for ext in self.extensions:
            if hasattr(ext, "start"):
                ext.start()

    def close(self, timeout_s: float = 10.0) -> None:
        """Abort the checks (their chambers restored and released), close everything."""
        if self._session is None:
            return
        if self.node is not None:
            self.node.close(timeout_s, before_undeclare=self._close_ownership)
        for ext in reversed(self.extensions):
            if hasattr(ext, "close"):
                try:
                    ext.close()
                except Exception:
                    log.exception("closing %r failed", ext)
        self.node = None
        self._session = None
        self._stack.close()
        log.info("standstill service %s closed", self.settings.instance)

    def _close_ownership(self) -> None:
        if self.ownership is not None:
            self.ownership.close()

    def __enter__(self) -> StandstillService:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------- checks
    def _lc(self) -> Lifecycle:
        if self.lifecycle is None or self.node is None:
            raise RuntimeError("the service is not started")
        return self.lifecycle

    def start_check(
        self, aid: str, kind: str, source: str = "local", check_id: str | None = None
    ) -> str:
        """Queue a check; return its id (the result comes on ``diag/<aid>/result``).

        ``check_id`` keeps the id of a check another instance hands over.

        Raises
        ------
        CheckRefused
            Why not (one subclass per reason; ``not_owner`` names the instance that
            serves the actuator in a fleet).
        """
        lc = self._lc()
        assert self.node is not None
        self.node.refetch_if_needed(aid)
        cid = lc.request(aid, kind, source=source, check_id=check_id).check_id
        self.node.wait_accepted(cid)  # answered once a crash can no longer lose it
        return cid

    def serves(self, aid: str) -> bool:
        """This instance speaks for ``aid`` in its fleet (it holds the lease, or it is the
        owner and nobody holds it); always True on its own."""
        return self.ownership.answers(aid) if self.ownership is not None else True

    def check(self, check_id: str) -> CheckRecord:
        """A check held in memory (queued, running or recently finished)."""
        rec = self._lc().get(check_id)
        if rec is None:
            raise UnknownCheck(f"no check {check_id!r} is held")
        return rec

    def result(self, check_id: str) -> CheckResult | None:
        rec = self._lc().get(check_id)
        return rec.result if rec is not None else None

    def wait_result(self, check_id: str, timeout_s: float) -> CheckResult | None:
        """Wait for the result of ``check_id``; None on timeout."""
        return self._lc().wait_result(check_id, timeout_s)

    def cancel(self, check_id: str, reason: str = "cancelled") -> bool:
        return self._lc().cancel(check_id, reason)

    def queue(self) -> list[CheckRecord]:
        return self._lc().queue()

    def active_checks(self) -> list[CheckRecord]:
        return self._lc().active()

    # ---------------------------------------------------------- actuators
    def actuators(self) -> dict[str, ActuatorStatus]:
        return self.registry.statuses()

    def actuator_params(self, aid: str) -> ActuatorParams | None:
        a = self.registry.get(aid)
        return a.params if a is not None else None

    def wait_actuator(
        self, aid: str, timeout_s: float, present: bool = True, described: bool = True
    ) -> bool:
        return self.registry.wait_actuator(aid, timeout_s, present, described)

    def read_position(
        self, aid: str, samples: int = 10, timeout_s: float = 1.0, steady_m: float = 5e-6
    ) -> float:
        """The actuator's position sensor now, m: the median of ``samples`` readings of
        ``plant/<aid>/position`` (PROTOCOL.md: at least 50 Hz). Commissioning marks an end
        stop with it.

        Raises
        ------
        CheckRefused
            ``no_position``: fewer than 3 valid readings within ``timeout_s``; ``moving``:
            they spread by more than ``steady_m`` or two of the sensor's counts (the
            description's ``resolution_m``), whichever is larger: the piston is not at rest.
        """
        assert self.node is not None
        params = self.actuator_params(aid)
        if params is not None:
            steady_m = max(steady_m, 2.0 * params.position_sensor.resolution_m)
        key = self.node.pkeys.position(aid)
        sub = self.session.declare_subscriber(key, zenoh.handlers.FifoChannel(256))
        vals: list[float] = []
        deadline = time.monotonic() + timeout_s
        try:
            while len(vals) < samples and time.monotonic() < deadline:
                smp = sub.try_recv()
                if smp is None:
                    time.sleep(0.01)
                    continue
                try:
                    vals.append(decode_position(smp.payload.to_bytes()).value)
                except SampleError:
                    self.drops.drop(key, "bad position sample")
        finally:
            sub.undeclare()  # type: ignore[no-untyped-call]
        if len(vals) < 3:
            raise CheckRefused(
                f"{aid}: {len(vals)} position readings within {timeout_s:.1f} s",
                code="no_position",
            )
        if max(vals) - min(vals) > steady_m:
            raise CheckRefused(
                f"{aid}: the position readings spread by {(max(vals) - min(vals)) * 1e6:.0f} µm "
                "(the piston is not at rest)",
                code="moving",
            )
        vals.sort()
        return vals[len(vals) // 2]

    # -------------------------------------------------------- calibration
    def set_calibration(self, aid: str, version: int | None, cal: Calibration | None) -> None:
        self._lc().set_calibration(aid, version, cal)

    def calibration(self, aid: str) -> tuple[int, Calibration] | None:
        return self._lc().calibration(aid)

    # ------------------------------------------------------------ metrics
    @property
    def drops(self) -> DropCounter:
        return self._lc().drops

    def metrics(self) -> ServiceMetrics:
        lc = self._lc()
        return ServiceMetrics(
            active_checks=lc.running_count(),
            queued_checks=len(lc.queue()),
            actuators_present=sum(1 for a in self.registry.records() if a.present),
            started_total=lc.started_total,
            finished_total=dict(lc.finished_total),
            dropped_payloads=lc.drops.snapshot(),
            load=lc.last_load,
        )


def build_service(
    settings: Settings,
    zenoh_config: zenoh.Config | None = None,
    *,
    with_history: bool = True,
    check_config: CheckConfig | None = None,
) -> StandstillService:
    """The service of ``settings``, with its history, calibrations and schedule."""
    svc = StandstillService(settings, zenoh_config, check_config=check_config)
    if with_history:
        from .history import History

        svc.extensions.append(History(settings))
        from .selfcal import SelfCalibration

        svc.extensions.append(SelfCalibration(settings))  # after History: it uses its store
        from .schedule import ScheduleDriver

        driver = ScheduleDriver.from_settings(settings)
        if driver is not None:
            svc.extensions.append(driver)
    return svc
