"""The typed port between the service and its REST API (and any other front end).

The API speaks HTTP and nothing else: it calls a :class:`ServicePort`. The
engine offers one in-process (:class:`service.engine.local_port.LocalPort`)
and one over Zenoh for a REST process of its own
(:class:`service.engine.remote_port.RemotePort`); tests may use a fake. The
values are typed (:class:`~service.core.results.CheckResult`,
:class:`~service.core.results.Health`), and refusals are the exception types
of :mod:`service.core.errors`.

This module imports neither Zenoh nor FastAPI.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field, fields
from typing import Any, Protocol, TypeVar, cast, runtime_checkable

from .core.params import ActuatorParams
from .core.results import HEALTH_NAMES, CheckResult, CheckState, Health
from .engine.scheduler import PlannedCheck
from .engine.store import CalibrationRecord, CheckPage
from .engine.store import CheckRecord as StoredCheck

__all__ = [
    "Coverage",
    "CoveredList",
    "CoveredPage",
    "FleetAware",
    "ActuatorView",
    "CheckView",
    "Readiness",
    "PortEvent",
    "PortMetrics",
    "LiveSample",
    "Unsubscribe",
    "HistoryReader",
    "ServicePort",
    "actuator_view_to_json",
    "actuator_view_from_json",
    "check_view_to_json",
    "check_view_from_json",
]

LiveSample = Mapping[str, Any]
"""A ``diag/<aid>/live`` payload: check_id, t, y_hat, criterion, force_n, p_t, phase."""
Unsubscribe = Callable[[], None]


@dataclass(frozen=True)
class ActuatorView:
    """One actuator as the service sees it now."""

    aid: str
    present: bool
    health: Health
    sensor_kind: str | None = None
    active_check_id: str | None = None
    last_result: CheckResult | None = None
    description: Mapping[str, Any] | None = None
    service: str | None = None
    """The instance that answered for it."""


@dataclass(frozen=True)
class CheckView:
    """A check the service holds (queued, running, or finished and still in memory)."""

    check_id: str
    aid: str
    kind: str
    state: CheckState
    queued_at: str
    started_at: str | None = None
    ended_at: str | None = None
    phase: str | None = None
    position: int | None = None
    """Place in the admission queue (0: next), while queued."""
    result: CheckResult | None = None


@dataclass(frozen=True)
class PortEvent:
    """Something changed for an actuator: its health, its check's state, a result.

    ``kind`` is ``"health"`` (``health`` set), ``"state"`` (``check``: queued with its
    position, running, finished) or ``"result"`` (``result`` set).
    """

    kind: str
    aid: str
    health: Health | None = None
    check: CheckView | None = None
    result: CheckResult | None = None


@dataclass(frozen=True)
class Readiness:
    """Can the service do its job? ``reasons`` say why not."""

    ready: bool
    reasons: Sequence[str] = ()
    details: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class PortMetrics:
    """Counters of the service (exposed at ``/metrics``)."""

    active_checks: int
    queued_checks: int
    actuators_present: int
    finished: Mapping[tuple[str, str], int] = field(default_factory=dict)
    """Checks finished since start, per (kind, outcome)."""
    unrecorded: int = 0
    """Results the history could not write."""
    dropped_payloads: Mapping[str, int] = field(default_factory=dict)
    """Per ``"<key>|<reason>"``, payloads received and dropped (PROTOCOL.md)."""
    loop_utilisation: float | None = None
    loop_cost_s_per_sample: float | None = None
    loop_lateness_p99_s: float | None = None


@dataclass(frozen=True)
class Coverage:
    """Which instances of a fleet answered a question asked of all of them, in time."""

    answered: tuple[str, ...] = ()
    unanswered: tuple[str, ...] = ()
    """Live instances (liveliness) that gave no answer within ``timeout_s``."""
    timeout_s: float | None = None
    latency_s: Mapping[str, float] = field(default_factory=dict)
    """Per answering instance, the time its answer took."""


_T = TypeVar("_T")


class CoveredList(list[_T]):
    """A list merged from a fleet's answers, with their :class:`Coverage`."""

    def __init__(self, items: Iterable[_T] = (), coverage: Coverage | None = None) -> None:
        super().__init__(items)
        self.coverage = coverage


@dataclass(frozen=True)
class CoveredPage(CheckPage):
    """A history page merged from a fleet's stores, with their :class:`Coverage`."""

    coverage: Coverage | None = None


@runtime_checkable
class FleetAware(Protocol):
    """A port in front of several instances (:class:`service.engine.fleet_port.FleetPort`)."""

    def fleet(self) -> Coverage:
        """Ask every instance now: who answers, who does not."""
        ...


class HistoryReader(Protocol):
    """Read access to the check history (:class:`service.engine.store.CheckStore`)."""

    def get(self, check_id: str) -> StoredCheck | None: ...
    def trace(self, check_id: str) -> dict[str, list[float]] | None: ...
    def history(
        self,
        aid: str | None = None,
        *,
        kind: str | None = None,
        outcome: str | None = None,
        since: float | None = None,
        until: float | None = None,
        limit: int = 50,
        offset: int = 0,
    ) -> CheckPage: ...
    def latest(self, aid: str, kind: str | None = None) -> StoredCheck | None: ...
    def latest_offset(self, aid: str) -> StoredCheck | None: ...
    def actuators(self) -> list[str]: ...
    def count_by_outcome(self) -> dict[str, int]: ...


@runtime_checkable
class ServicePort(Protocol):
    """The service, as the REST API uses it."""

    instance: str

    def list_actuators(self) -> Sequence[ActuatorView]:
        """Every actuator seen since start, present or not."""
        ...

    def get_actuator(self, aid: str) -> ActuatorView:
        """One actuator, or :class:`~service.core.errors.UnknownActuator`."""
        ...

    def start_check(self, aid: str, kind: str) -> CheckView:
        """Queue a check; its view (state ``queued`` with its position).

        Raises a :class:`~service.core.errors.CheckRefused` subclass.
        """
        ...

    def get_check(self, check_id: str) -> CheckView | None:
        """A check the service holds in memory, or None."""
        ...

    def queue(self) -> Sequence[CheckView]:
        """The checks waiting for room, in order."""
        ...

    def subscribe_live(
        self,
        check_id: str,
        on_sample: Callable[[LiveSample], None],
        on_end: Callable[[CheckResult], None],
    ) -> Unsubscribe:
        """Receive a running check's live samples, then its result once.

        If the check has already ended, ``on_end`` is called at once. Raises
        :class:`~service.core.errors.UnknownCheck` if the service does not hold it.
        """
        ...

    def readiness(self) -> Readiness: ...

    def metrics(self) -> PortMetrics: ...

    def actuator_params(self, aid: str) -> ActuatorParams | None: ...

    @property
    def history(self) -> HistoryReader | None:
        """The check history, or None while it is not open."""
        ...

    def calibrations(self, aid: str) -> list[CalibrationRecord]: ...

    def fit_calibration(
        self,
        aid: str,
        check_ids: Sequence[str],
        reference_m: float | None = None,
        fit_dead_volume: bool | None = None,
    ) -> CalibrationRecord: ...

    def revert_calibration(self, aid: str) -> CalibrationRecord: ...

    def schedule_plan(self) -> list[PlannedCheck] | None:
        """The planned checks, or None when no schedule is configured."""
        ...

    def subscribe_events(self, on_event: Callable[[PortEvent], None]) -> Unsubscribe:
        """Be told of every health change, check state change and result (any thread)."""
        ...


# ------------------------------------------------------------ wire forms
def actuator_view_to_json(v: ActuatorView, with_description: bool = False) -> dict[str, Any]:
    """The JSON form of a view (the description only when asked: it is large)."""
    return {
        "aid": v.aid,
        "present": v.present,
        "health": {"status": v.health.status, "reason": v.health.reason,
                   "check_id": v.health.check_id},
        "sensor_kind": v.sensor_kind,
        "active_check_id": v.active_check_id,
        "last_result": v.last_result.to_json() if v.last_result is not None else None,
        "description": dict(v.description) if with_description and v.description else None,
        "service": v.service,
    }


def actuator_view_from_json(d: Mapping[str, Any]) -> ActuatorView:
    """The inverse of :func:`actuator_view_to_json` (``ValueError`` if it is not one)."""
    try:
        h = d["health"]
        status = str(h["status"])
        if status not in HEALTH_NAMES:
            raise ValueError(f"unknown health {status!r}")
        last = d.get("last_result")
        return ActuatorView(
            aid=str(d["aid"]),
            present=bool(d["present"]),
            health=Health(status, str(h.get("reason") or ""), h.get("check_id")),
            sensor_kind=d.get("sensor_kind"),
            active_check_id=d.get("active_check_id"),
            last_result=CheckResult.from_json(last) if isinstance(last, Mapping) else None,
            description=d.get("description"),
            service=d.get("service"),
        )
    except (KeyError, TypeError) as exc:
        raise ValueError(f"not an actuator view: {exc}") from None


def check_view_to_json(v: CheckView) -> dict[str, Any]:
    out = {f.name: getattr(v, f.name) for f in fields(v)}
    out["result"] = v.result.to_json() if v.result is not None else None
    return out


def check_view_from_json(d: Mapping[str, Any]) -> CheckView:
    try:
        state = str(d["state"])
        if state not in ("queued", "running", "finished"):
            raise ValueError(f"unknown state {state!r}")
        res = d.get("result")
        pos = d.get("position")
        return CheckView(
            check_id=str(d["check_id"]),
            aid=str(d["aid"]),
            kind=str(d["kind"]),
            state=cast(CheckState, state),
            queued_at=str(d["queued_at"]),
            started_at=d.get("started_at"),
            ended_at=d.get("ended_at"),
            phase=d.get("phase"),
            position=int(pos) if isinstance(pos, int) else None,
            result=CheckResult.from_json(res) if isinstance(res, Mapping) else None,
        )
    except (KeyError, TypeError) as exc:
        raise ValueError(f"not a check view: {exc}") from None
