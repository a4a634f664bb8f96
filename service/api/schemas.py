"""Wire models of the REST API (kept apart from the service's own types)."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

__all__ = [
    "NE107",
    "Ne107Out",
    "HealthOut",
    "ResultOut",
    "ActuatorOut",
    "ActuatorList",
    "StartCheckIn",
    "CheckAccepted",
    "CheckLinks",
    "CheckOut",
    "CheckPageOut",
    "OffsetOut",
    "TraceOut",
    "LivenessOut",
    "ReadinessOut",
    "PlannedCheckOut",
    "ScheduleOut",
]

NE107: dict[str, tuple[str, str, str, int]] = {
    "FAILURE": ("F", "Failure", "#d7191c", 1),
    "CHECK_FUNCTION": ("C", "Function check", "#f28e2b", 2),
    "MAINTENANCE_REQUIRED": ("M", "Maintenance required", "#2b83ba", 3),
    "OFF_SPEC": ("S", "Out of specification", "#f2cf1d", 4),
    "NORMAL": ("N", "Normal", "#1a9641", 5),
}
"""Health name → (NE 107 letter, label, colour, priority; 1 is the most urgent)."""

_RESULT_EXAMPLE: dict[str, Any] = {
    "check_id": "3f9c0a1b2d4e",
    "aid": "press-7",
    "kind": "homing",
    "outcome": "ok",
    "reason": "",
    "y_hat_m": -0.00993,
    "uncertainty_m": 0.000195,
    "sensor_kind": "incremental",
    "sensor_value_m": -0.0173,
    "offset_m": 0.00737,
    "residual_m": None,
    "max_abs_force_n": 36.9,
    "max_displacement_m": 0.0,
    "duration_s": 3.13,
    "started_at": "2026-11-02T08:00:00.000Z",
    "ended_at": "2026-11-02T08:00:03.130Z",
}


class Ne107Out(BaseModel):
    """The NAMUR NE 107 status signal of a health name."""

    letter: Literal["N", "F", "C", "S", "M"]
    label: str
    colour: str = Field(description="CSS colour the dashboard uses.")
    priority: int = Field(description="1 (failure) is the most urgent; 5 is normal.")


class HealthOut(BaseModel):
    """``diag/<aid>/health``, with its NE 107 rendering."""

    status: Literal["NORMAL", "FAILURE", "CHECK_FUNCTION", "OFF_SPEC", "MAINTENANCE_REQUIRED"]
    reason: str = ""
    check_id: str | None = None
    ne107: Ne107Out

    @classmethod
    def of(cls, status: str, reason: str = "", check_id: str | None = None) -> HealthOut:
        """Build from a health name (unknown names count as FAILURE, said in the reason)."""
        if status not in NE107:
            reason = f"unknown health {status!r}" + (f": {reason}" if reason else "")
            status = "FAILURE"
        letter, label, colour, prio = NE107[status]
        return cls.model_validate(
            {
                "status": status,
                "reason": reason,
                "check_id": check_id,
                "ne107": {"letter": letter, "label": label, "colour": colour, "priority": prio},
            }
        )


class ResultOut(BaseModel):
    """The PROTOCOL.md result object of a check (further fields pass through)."""

    model_config = ConfigDict(extra="allow", json_schema_extra={"examples": [_RESULT_EXAMPLE]})

    check_id: str
    aid: str
    kind: str
    outcome: Literal["ok", "fault", "aborted"]
    reason: str = ""
    y_hat_m: float | None = None
    uncertainty_m: float | None = Field(default=None, description="Half-width of a 95 % interval.")
    sensor_kind: str | None = None
    sensor_value_m: float | None = None
    offset_m: float | None = Field(default=None, description="Homing: absolute = value + offset.")
    residual_m: float | None = Field(default=None, description="Absolute sensor: value − estimate.")
    max_abs_force_n: float | None = None
    max_displacement_m: float | None = None
    duration_s: float | None = None
    started_at: str | None = None
    ended_at: str | None = None
    calibrated: bool = Field(default=False, description="A calibration was in force.")
    calibration_version: int | None = None
    refused: bool = Field(
        default=False, description="Ended without exciting: it could not be run safely."
    )
    resolution_m: float | None = Field(
        default=None, description="Homing: the position sensor's declared resolution, m/count."
    )
    offset_counts: int | None = Field(
        default=None,
        description="Homing: the offset in encoder counts (absolute counts = encoder counts + "
        "offset_counts).",
    )
    home_offset_counts: int | None = Field(
        default=None,
        description="Homing: CiA 402 home offset (0x607C) for homing method 37 with the piston "
        "where the check found it (docs/integration.md).",
    )


class ActuatorOut(BaseModel):
    """An actuator: presence, health, sensor, latest result."""

    aid: str
    present: bool = Field(description="Its adapter's liveliness token is there.")
    health: HealthOut
    sensor_kind: str | None = None
    active_check_id: str | None = None
    active_check_state: Literal["queued", "running"] | None = Field(
        default=None, description="The active check waits for room in the engine, or runs."
    )
    queue_position: int | None = Field(
        default=None, description="While queued: place in the admission queue (0 is next)."
    )
    last_result: ResultOut | None = None
    links: dict[str, str] = Field(default_factory=dict)
    service: str | None = Field(
        default=None,
        description="The service instance that answered for it: in a fleet, the holder of "
        "its lease (the one that drives it).",
    )


class FleetOut(BaseModel):
    """Which instances of the fleet answered, within ``timeout_s``."""

    answered: list[str] = Field(default_factory=list)
    unanswered: list[str] = Field(
        default_factory=list,
        description="Live instances that gave no answer in time: what only they hold is "
        "missing, or shown as another instance last saw it.",
    )
    timeout_s: float | None = None
    latency_ms: dict[str, float] = Field(
        default_factory=dict, description="Per answering instance, how long its answer took."
    )


class ActuatorList(BaseModel):
    """Every actuator the service (in a fleet: any instance of it) has seen."""

    items: list[ActuatorOut]
    count: int
    fleet: FleetOut | None = Field(
        default=None, description="In a fleet: the instances that answered for this list."
    )


class StartCheckIn(BaseModel):
    """What to check."""

    model_config = ConfigDict(
        extra="forbid", json_schema_extra={"examples": [{"kind": "homing"}, {"kind": "self_check"}]}
    )

    kind: Literal["homing", "self_check"] = Field(
        description="`homing` finds an incremental encoder's offset; `self_check` compares an "
        "absolute sensor with the estimate."
    )


class CheckLinks(BaseModel):
    """Where to find more about a check."""

    self: str
    trace: str
    trace_csv: str
    report_png: str
    live: str


class CheckAccepted(BaseModel):
    """A check was queued; follow ``url`` (also in ``Location``)."""

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "check_id": "3f9c0a1b2d4e",
                    "aid": "press-7",
                    "kind": "homing",
                    "state": "queued",
                    "url": "/api/v1/checks/3f9c0a1b2d4e",
                    "links": {
                        "self": "/api/v1/checks/3f9c0a1b2d4e",
                        "trace": "/api/v1/checks/3f9c0a1b2d4e/trace",
                        "trace_csv": "/api/v1/checks/3f9c0a1b2d4e/trace.csv",
                        "report_png": "/api/v1/checks/3f9c0a1b2d4e/report.png",
                        "live": "/api/v1/checks/3f9c0a1b2d4e/live",
                    },
                }
            ]
        }
    )

    check_id: str
    aid: str
    kind: str
    state: Literal["queued", "running", "finished"] = "queued"
    position: int | None = Field(
        default=None, description="Place in the admission queue (0 is next); None once running."
    )
    url: str
    links: CheckLinks


class CheckOut(BaseModel):
    """A check, running or finished."""

    check_id: str
    aid: str
    kind: str
    state: Literal["queued", "running", "finished"]
    phase: str | None = Field(default=None, description="While running: baseline, excite, ...")
    position: int | None = Field(
        default=None, description="While queued: place in the admission queue (0 is next)."
    )
    outcome: Literal["ok", "fault", "aborted"] | None = None
    reason: str = ""
    queued_at: str | None = None
    started_at: str
    ended_at: str | None = None
    result: ResultOut | None = None
    trace_points: int = Field(default=0, description="Rows of the stored (downsampled) trace.")
    links: CheckLinks


class CheckPageOut(BaseModel):
    """A page of checks, newest first."""

    items: list[CheckOut]
    total: int
    limit: int
    offset: int
    next_offset: int | None = Field(default=None, description="Offset of the next page, if any.")
    fleet: FleetOut | None = Field(
        default=None, description="In a fleet: the instances whose history this page merges."
    )


class OffsetOut(BaseModel):
    """The latest homing offset of an actuator (``diag/<aid>/offset``)."""

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [
                {
                    "aid": "press-7",
                    "check_id": "3f9c0a1b2d4e",
                    "offset_m": 0.00737,
                    "uncertainty_m": 0.000195,
                    "sensor_value_m": -0.0173,
                    "y_hat_m": -0.00993,
                    "ended_at": "2026-11-02T08:00:03.130Z",
                    "resolution_m": 1e-6,
                    "offset_counts": 7370,
                    "home_offset_counts": -9930,
                    "uncertainty_counts": 195.0,
                    "sensor_counts": -17300,
                }
            ]
        }
    )

    aid: str
    check_id: str
    offset_m: float = Field(description="Absolute position = sensor value + offset_m, m.")
    uncertainty_m: float | None = Field(
        default=None, description="Half-width of a 95 % interval of the offset, m."
    )
    sensor_value_m: float | None = None
    y_hat_m: float | None = None
    ended_at: str | None = None
    resolution_m: float | None = Field(
        default=None, description="The position sensor's declared resolution, m per count."
    )
    offset_counts: int | None = Field(
        default=None,
        description="The offset in encoder counts: absolute counts = encoder counts + "
        "offset_counts (nearest count of offset_m / resolution_m).",
    )
    home_offset_counts: int | None = Field(
        default=None,
        description="CiA 402 home offset (0x607C, INTEGER32) for homing method 37 (on the "
        "current position) with the piston still where the check found it: the drive then "
        "reports the absolute position in counts. Homing later, at encoder count n: "
        "n + offset_counts. See docs/integration.md.",
    )
    uncertainty_counts: float | None = Field(default=None, description="uncertainty_m in counts.")
    sensor_counts: int | None = Field(
        default=None, description="The encoder's count during the check (sensor_value_m / r)."
    )


class TraceOut(BaseModel):
    """A check's trace: equal-length columns sharing ``t`` (plant time, s)."""

    check_id: str
    source: Literal["memory", "store"] = Field(
        description="`memory`: the full trace; `store`: the downsampled stored one."
    )
    points: int
    fields: list[str]
    trace: dict[str, list[float | None]] = Field(description="NaN is sent as null.")


class LivenessOut(BaseModel):
    """The process answers."""

    status: Literal["ok"] = "ok"


class ReadinessOut(BaseModel):
    """Can the service do its job now?"""

    ready: bool
    reasons: list[str] = Field(default_factory=list)
    details: dict[str, Any] = Field(default_factory=dict)


class PlannedCheckOut(BaseModel):
    """One slot of the schedule."""

    aid: str
    kind: str
    rule: str
    at: str | None = Field(default=None, description="UTC ISO 8601; null: nothing planned.")
    attempt: int
    in_flight: bool


class ScheduleOut(BaseModel):
    """The schedule's plan for the actuators present."""

    items: list[PlannedCheckOut]
