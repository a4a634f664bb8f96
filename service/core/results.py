"""Typed results: one :class:`CheckResult` from the check to the store, Zenoh, REST and the
dashboard, and the device health of NAMUR NE 107 / OPC UA DI.

:meth:`CheckResult.to_json` is PROTOCOL.md's result object (plus the project's
extension fields); :meth:`CheckResult.from_json` reads it back (from the store
or from another instance), tolerating fields it does not know.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from datetime import UTC, datetime
from typing import Any, Literal, cast, get_args

from .check.report import CheckReport
from .drive_offset import drive_offset
from .types import CheckKind, Outcome

__all__ = [
    "HealthStatus",
    "HEALTH_NAMES",
    "Health",
    "CheckResult",
    "LeakCheckResult",
    "CheckState",
    "iso_utc",
]

HealthStatus = Literal["NORMAL", "FAILURE", "CHECK_FUNCTION", "OFF_SPEC", "MAINTENANCE_REQUIRED"]
"""OPC UA ``DeviceHealthEnumeration`` names, one to one with NAMUR NE 107."""
HEALTH_NAMES: tuple[HealthStatus, ...] = get_args(HealthStatus)
CheckState = Literal["queued", "running", "finished"]


def iso_utc(t: datetime) -> str:
    """UTC ISO 8601 with milliseconds and a ``Z``."""
    return t.astimezone(UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def _finite(v: Any) -> float | None:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return None
    try:
        f = float(v)
    except OverflowError:  # an integer beyond any float
        return None
    return f if math.isfinite(f) else None


def _int(v: Any) -> int | None:
    return v if isinstance(v, int) and not isinstance(v, bool) else None


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _clean(d: Mapping[str, Any]) -> dict[str, Any]:
    """A JSON-ready copy: non-finite numbers as None, nested mappings and lists too."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, Mapping):
            out[str(k)] = _clean(v)
        elif isinstance(v, (list, tuple)):
            out[str(k)] = [_finite(x) if _is_number(x) else x for x in v]
        elif isinstance(v, float):
            out[str(k)] = _finite(v)
        else:
            out[str(k)] = v
    return out


def _mapping(v: Any) -> dict[str, Any]:
    return _clean(v) if isinstance(v, Mapping) else {}


@dataclass(frozen=True)
class Health:
    """One actuator's device health (``diag/<aid>/health``)."""

    status: HealthStatus
    reason: str
    check_id: str | None = None

    def to_json(self, aid: str, now: datetime | None = None) -> dict[str, Any]:
        """The PROTOCOL.md payload (plus ``aid`` and ``time``)."""
        return {
            "status": self.status,
            "reason": self.reason,
            "check_id": self.check_id,
            "aid": aid,
            "time": iso_utc(now or datetime.now(UTC)),
        }


@dataclass(frozen=True)
class CheckResult:
    """What a check found, as everyone downstream of the check sees it.

    The PROTOCOL.md fields first, then the project's extensions.
    """

    check_id: str
    aid: str
    kind: CheckKind
    outcome: Outcome
    reason: str
    y_hat_m: float | None
    uncertainty_m: float | None
    sensor_kind: str
    sensor_value_m: float | None
    offset_m: float | None
    residual_m: float | None
    max_abs_force_n: float | None
    max_displacement_m: float | None
    duration_s: float | None
    started_at: str
    ended_at: str
    # extensions
    converged_at_s: float | None = None
    refused: bool = False
    """Ended without exciting: it could not be run safely or at all."""
    f0_n: float | None = None
    load_n: float | None = None
    margin_n: float | None = None
    restore: Mapping[str, Any] = field(default_factory=dict)
    calibrated: bool = False
    calibration_version: int | None = None
    service: str | None = None
    """The instance that ran the check."""
    counters: Mapping[str, int] = field(default_factory=dict)
    dropped: Mapping[str, int] = field(default_factory=dict)
    resolution_m: float | None = None
    """The position sensor's declared resolution (m per count), for the counts below."""
    offset_counts: int | None = None
    """Homing: ``offset_m`` in encoder counts (:mod:`~service.core.drive_offset`)."""
    home_offset_counts: int | None = None
    """Homing: CiA 402 0x607C for method 37 at the position found (:mod:`.drive_offset`)."""
    reason_code: str | None = None
    """Why an aborted check ended, for machines: ``model_invalid`` (the model did not explain
    the data: neither ok nor a sensor fault); ``leak_or_sensor`` (a chamber lost gas beyond
    the leak limit, or its reading drifted: the pressures cannot tell which); ``integrity``
    (a second source published on the pressure key: the network, not the actuator, needs
    a person); None otherwise."""
    budget: Mapping[str, Any] = field(default_factory=dict)
    """The 95 % interval's terms, m (``noise95_m``, ``valves_m``, ``dead_volume_m``,
    ``sensors_m``, ``calibration_m`` — the calibration's own contribution —,
    ``thermal95_m``, ``floor_m``; docs/estimator.md)."""
    validity: Mapping[str, Any] = field(default_factory=dict)
    """The model-validity gate: ``valid``, ``reason``, ``residual``, ``c_ratio``,
    ``c_phase_rad``."""

    @property
    def ok(self) -> bool:
        return self.outcome is Outcome.OK

    def with_counts(self, resolution_m: float | None) -> CheckResult:
        """This result with its offset in counts, given the sensor's resolution.

        Only a homing with an offset gets them; otherwise the result is returned as it is.
        """
        d = drive_offset(self.offset_m, self.sensor_value_m, resolution_m, self.uncertainty_m)
        if d is None:
            return self
        return replace(
            self,
            resolution_m=d.resolution_m,
            offset_counts=d.offset_counts,
            home_offset_counts=d.home_offset_counts,
        )

    @classmethod
    def from_report(
        cls,
        report: CheckReport,
        started_at: datetime,
        ended_at: datetime,
        **extensions: Any,
    ) -> CheckResult:
        """The result of a core :class:`~service.core.check.CheckReport`.

        Non-finite numbers become None; homing gives ``offset_m``, a self-check
        ``residual_m``, never both.
        """
        incremental = report.sensor_kind == "incremental"
        res = cls(
            check_id=report.check_id,
            aid=report.aid,
            kind=report.kind,
            outcome=report.outcome,
            reason=report.reason,
            y_hat_m=_finite(report.y_hat_m),
            uncertainty_m=_finite(report.uncertainty_m),
            sensor_kind=report.sensor_kind,
            sensor_value_m=_finite(report.sensor_value_m),
            offset_m=_finite(report.offset_m) if incremental else None,
            residual_m=None if incremental else _finite(report.residual_m),
            max_abs_force_n=_finite(report.max_abs_force_n),
            max_displacement_m=_finite(report.max_displacement_m),
            duration_s=_finite(report.duration_s),
            started_at=iso_utc(started_at),
            ended_at=iso_utc(ended_at),
            converged_at_s=_finite(report.converged_at_s),
            refused=report.refused,
            f0_n=_finite(report.f0_n),
            load_n=_finite(report.load_n),
            margin_n=_finite(report.margin_n),
            restore={k: (_finite(v) if isinstance(v, float) else v)
                     for k, v in report.restore.items()},
            counters=dict(report.counters),
            reason_code=report.reason_code,
            budget=_clean(report.budget),
            validity=_clean(report.validity),
        )
        if report.leak:
            res = LeakCheckResult.with_leak(res, report.leak)
        return replace(res, **extensions) if extensions else res

    def to_json(self) -> dict[str, Any]:
        """PROTOCOL.md's result object with the extension fields; JSON-ready."""
        out: dict[str, Any] = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, Outcome):
                v = v.value
            elif isinstance(v, Mapping):
                v = dict(v)
            elif isinstance(v, float) and not math.isfinite(v):
                v = None
            out[f.name] = v
        return out

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> CheckResult:
        """Read a result object back (unknown fields ignored, missing ones defaulted).

        Raises
        ------
        ValueError
            A required field is missing or of the wrong type.
        """
        try:
            outcome = Outcome(str(d["outcome"]))
            kind = str(d["kind"])
            if kind not in ("homing", "self_check"):
                raise ValueError(f"kind {kind!r}")
            cv = d.get("calibration_version")
            if any(k in d for k in _LEAK_NUMBERS):
                base = CheckResult.from_json({k: v for k, v in d.items() if k not in _LEAK_ALL})
                return LeakCheckResult.with_leak(base, d)
            return cls(
                check_id=str(d["check_id"]),
                aid=str(d["aid"]),
                kind=cast(CheckKind, kind),
                outcome=outcome,
                reason=str(d.get("reason") or ""),
                y_hat_m=_finite(d.get("y_hat_m")),
                uncertainty_m=_finite(d.get("uncertainty_m")),
                sensor_kind=str(d.get("sensor_kind") or "?"),
                sensor_value_m=_finite(d.get("sensor_value_m")),
                offset_m=_finite(d.get("offset_m")),
                residual_m=_finite(d.get("residual_m")),
                max_abs_force_n=_finite(d.get("max_abs_force_n")),
                max_displacement_m=_finite(d.get("max_displacement_m")),
                duration_s=_finite(d.get("duration_s")),
                started_at=str(d.get("started_at") or ""),
                ended_at=str(d.get("ended_at") or ""),
                converged_at_s=_finite(d.get("converged_at_s")),
                refused=bool(d.get("refused", False)),
                f0_n=_finite(d.get("f0_n")),
                load_n=_finite(d.get("load_n")),
                margin_n=_finite(d.get("margin_n")),
                restore=dict(d.get("restore") or {}),
                calibrated=bool(d.get("calibrated", cv is not None)),
                calibration_version=int(cv) if isinstance(cv, int) else None,
                service=str(d["service"]) if d.get("service") is not None else None,
                counters={
                    str(k): int(v)
                    for k, v in dict(d.get("counters") or {}).items()
                    if isinstance(v, int)
                },
                dropped={
                    str(k): int(v)
                    for k, v in dict(d.get("dropped") or {}).items()
                    if isinstance(v, int)
                },
                resolution_m=_finite(d.get("resolution_m")),
                offset_counts=_int(d.get("offset_counts")),
                home_offset_counts=_int(d.get("home_offset_counts")),
                reason_code=str(d["reason_code"]) if d.get("reason_code") else None,
                budget=_mapping(d.get("budget")),
                validity=_mapping(d.get("validity")),
            )
        except (KeyError, TypeError) as exc:
            raise ValueError(f"not a result object: {exc}") from None


_LEAK_NUMBERS = (
    "leak_p_l_min",
    "leak_n_l_min",
    "leak_p_u95_l_min",
    "leak_n_u95_l_min",
    "leak_pressure_p_pa",
    "leak_pressure_n_pa",
    "leak_limit_l_min",
)
_LEAK_ALL = (*_LEAK_NUMBERS, "leaking", "leaking_chambers", "leakage")


@dataclass(frozen=True)
class LeakCheckResult(CheckResult):
    """A result with the leak check's findings (a check that measured them).

    The flows are l/min (ANR, ISO 8778) out of each chamber, beyond what the valves'
    tables account for (their centre leakage included), at the mean chamber pressures
    ``leak_pressure_*_pa`` of the check; ``*_u95`` are 95 % half-widths. ``leaking``: a
    chamber's leak exceeds ``leak_limit_l_min`` and its own uncertainty (which chambers:
    ``leaking_chambers``, ``"p"``, ``"n"`` or ``"p,n"``). ``leakage``: how it was measured
    (``baseline``: against the calibration's healthy plant; ``terms``: noise, thermal
    model, valves). Only these results carry ``leak_*`` fields.
    """

    leak_p_l_min: float | None = None
    leak_n_l_min: float | None = None
    leak_p_u95_l_min: float | None = None
    leak_n_u95_l_min: float | None = None
    leak_pressure_p_pa: float | None = None
    leak_pressure_n_pa: float | None = None
    leak_limit_l_min: float | None = None
    leaking: bool = False
    leaking_chambers: str = ""
    leakage: Mapping[str, Any] = field(default_factory=dict)

    @classmethod
    def with_leak(cls, base: CheckResult, leak: Mapping[str, Any]) -> LeakCheckResult:
        """``base`` with the leak fields of a report's ``leak`` (or a result object's)."""
        values: dict[str, Any] = {f.name: getattr(base, f.name) for f in fields(CheckResult)}
        values.update({k: _finite(leak.get(k)) for k in _LEAK_NUMBERS})
        detail = leak.get("leakage")
        values["leaking"] = bool(leak.get("leaking", False))
        values["leaking_chambers"] = str(leak.get("leaking_chambers") or "")
        values["leakage"] = _clean(detail) if isinstance(detail, Mapping) else {}
        return cls(**values)
