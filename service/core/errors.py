"""Domain exceptions of the estimator core.

Every exception subclasses a builtin, so callers may catch either::

    StandstillError (Exception)
    ├── ParameterError (ValueError)        bad actuator description / gains
    ├── ObservabilityError (RuntimeError)  the excitation cannot make y observable
    ├── SampleError (ValueError)           a sample that must be dropped
    ├── CheckRefused                       a check cannot start (one subclass per reason)
    └── UnknownCheck (LookupError)         no check of that id
"""

from __future__ import annotations

__all__ = [
    "StandstillError",
    "ParameterError",
    "ObservabilityError",
    "SampleError",
    "CheckRefused",
    "UnknownActuator",
    "ActuatorAbsent",
    "CheckBusy",
    "CheckNotApplicable",
    "ServiceUnavailable",
    "UnknownCheck",
    "REFUSALS",
    "refusal_from_json",
]


class StandstillError(Exception):
    """Base class of every error raised by the standstill core."""


class ParameterError(StandstillError, ValueError):
    """An actuator description, valve table or gain set is invalid."""


class ObservabilityError(StandstillError, RuntimeError):
    """The chosen excitation cannot make the position observable."""


class SampleError(StandstillError, ValueError):
    """A sample is malformed, non-finite or out of its physical range."""


# ------------------------------------------------------------ refusals
class CheckRefused(StandstillError):
    """A check could not be started; ``code`` is machine-readable, ``details`` structured.

    The service's refusals, one type per reason::

        CheckRefused
        ├── UnknownActuator       never seen
        ├── ActuatorAbsent        seen, but its adapter is gone (no liveliness)
        ├── CheckBusy             a check of that actuator is queued or running
        ├── CheckNotApplicable    wrong kind for its sensor, bad description, bad id
        └── ServiceUnavailable    shutting down, queue full, store gone

    The REST API maps each type to one status code; Zenoh replies carry ``code``.
    """

    code = "refused"

    def __init__(self, message: str, *, code: str | None = None, **details: object) -> None:
        super().__init__(message)
        self.message = message
        self.details = details
        if code is not None:
            self.code = code

    def to_json(self) -> dict[str, object]:
        return {"error": self.code, "reason": self.message, **self.details}


class UnknownActuator(CheckRefused):
    """No actuator of that id has been seen."""

    code = "unknown_actuator"


class ActuatorAbsent(CheckRefused):
    """The actuator is known but its adapter is not there now (no liveliness token)."""

    code = "absent"


class CheckBusy(CheckRefused):
    """A check of that actuator is queued or running; ``details['check_id']`` names it."""

    code = "busy"


class CheckNotApplicable(CheckRefused):
    """The check does not suit the actuator (``code``: wrong_sensor, bad_description,
    bad_kind, bad_aid)."""

    code = "check_not_applicable"


class ServiceUnavailable(CheckRefused):
    """The service cannot take checks now (``code``: shutting_down, queue_full, ...)."""

    code = "service_unavailable"


class UnknownCheck(StandstillError, LookupError):
    """No check of that id is known."""


REFUSALS: dict[str, type[CheckRefused]] = {
    "unknown_actuator": UnknownActuator,
    "absent": ActuatorAbsent,
    "busy": CheckBusy,
    "wrong_sensor": CheckNotApplicable,
    "bad_description": CheckNotApplicable,
    "bad_kind": CheckNotApplicable,
    "bad_aid": CheckNotApplicable,
    "check_not_applicable": CheckNotApplicable,
    "shutting_down": ServiceUnavailable,
    "queue_full": ServiceUnavailable,
    "service_unavailable": ServiceUnavailable,
}
"""A refusal code (a Zenoh error reply's ``error``) back to its type."""


def refusal_from_json(d: dict[str, object]) -> CheckRefused:
    """The refusal of a Zenoh error reply ``{"error", "reason", ...}``."""
    code = str(d.get("error", "refused"))
    cls = REFUSALS.get(code, ServiceUnavailable)
    details = {k: v for k, v in d.items() if k not in ("error", "reason")}
    return cls(str(d.get("reason", code)), code=code, **details)
