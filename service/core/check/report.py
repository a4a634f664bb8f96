"""What a check found: :class:`CheckReport`, and the columns of its trace."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from ..types import CheckKind, Outcome, Phase

__all__ = ["CheckReport", "TRACE_FIELDS", "PHASE_CODES"]

TRACE_FIELDS = (
    "t",
    "p_p",
    "p_n",
    "force_n",
    "p_t",
    "p_t_d",
    "y_hat",
    "criterion_n",
    "dforce_dt",
    "dpt_dt",
    "u_p",
    "u_n",
    "position",
    "phase",
)
PHASE_CODES = {p: i for i, p in enumerate(Phase)}


@dataclass
class CheckReport:
    """What a finished (or aborted) check found."""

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
    max_abs_force_n: float
    max_displacement_m: float
    duration_s: float
    converged_at_s: float | None
    counters: dict[str, int]
    trace: Mapping[str, Sequence[float]]
    """One column per :data:`TRACE_FIELDS` (float arrays from a check), a value per sample."""
    refused: bool = False
    """Ended before driving anything beyond a hold: the check could not be run safely
    (force margin too small, no window, bad description)."""
    f0_n: float | None = None
    """Pneumatic force at the window's start, N."""
    load_n: float | None = None
    """External load the plant declared at the window's start (None: not declared), N."""
    margin_n: float | None = None
    """Force margin used by the guards, ``static_friction_min_n − |F0 + load_n|``, N."""
    restore: dict[str, Any] = field(default_factory=dict)
    """How the chambers were handed back: ``{"kind": "controlled" | "arrest" | "immediate"
    | "not_needed", "completed": bool, "duration_s": float, "p_t_error_pa": float,
    "force_error_n": float}``, with ``"stopped_by"`` when a second breach cut the restore
    and, after a motion, ``"arrest": {"peak_force_n", "still", "reversals"}``."""
    reason_code: str | None = None
    """A machine-readable reason of an abort the check itself decided: ``model_invalid``
    (the model did not explain the data)."""
    budget: dict[str, Any] = field(default_factory=dict)
    """The 95 % interval's terms (:class:`~service.core.estimator.Budget`), m."""
    validity: dict[str, Any] = field(default_factory=dict)
    """The model-validity gate (:class:`~service.core.estimator.Validity`)."""
    leak: dict[str, Any] = field(default_factory=dict)
    """The leak check's fields (:class:`~service.core.results.LeakCheckResult`: ``leak_p_l_min``,
    ``leak_n_l_min``, ... l/min ANR, ``leaking``), empty when not measured."""

    @classmethod
    def aborted(
        cls,
        check_id: str,
        aid: str,
        kind: CheckKind,
        sensor_kind: str,
        reason: str,
        refused: bool = True,
    ) -> CheckReport:
        """A check that ended before it drove the valves (no window, bad description, ...)."""
        return cls(
            check_id=check_id,
            aid=aid,
            kind=kind,
            outcome=Outcome.ABORTED,
            reason=reason,
            y_hat_m=None,
            uncertainty_m=None,
            sensor_kind=sensor_kind,
            sensor_value_m=None,
            offset_m=None,
            residual_m=None,
            max_abs_force_n=0.0,
            max_displacement_m=0.0,
            duration_s=0.0,
            converged_at_s=None,
            counters={},
            trace={},
            refused=refused,
            restore={"kind": "not_needed", "completed": True},
        )

    def summary(self) -> dict[str, Any]:
        d = {k: v for k, v in self.__dict__.items() if k != "trace"}
        d["outcome"] = self.outcome.value
        return d
