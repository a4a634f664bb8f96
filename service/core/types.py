"""Plain value types exchanged between the check, its runner and the links."""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum
from typing import Literal, NamedTuple

__all__ = [
    "PressureSample",
    "PositionSample",
    "WindowState",
    "ValveCommand",
    "CheckKind",
    "Outcome",
    "Phase",
]

CheckKind = Literal["homing", "self_check"]


class Outcome(StrEnum):
    OK = "ok"
    FAULT = "fault"
    ABORTED = "aborted"


class Phase(StrEnum):
    """Phases of a check, in order."""

    BASELINE = "baseline"
    PRESSURISE = "pressurise"
    EXCITE = "excite"
    RESTORE = "restore"
    DONE = "done"
    ABORTED = "aborted"


@dataclass(frozen=True, slots=True)
class PressureSample:
    """``plant/<aid>/pressure``: plant time t (s), seq, absolute chamber pressures (Pa)."""

    t: float
    seq: int
    p_p: float
    p_n: float


@dataclass(frozen=True, slots=True)
class PositionSample:
    """``plant/<aid>/position``: sensor value (m), incremental or absolute."""

    t: float
    kind: Literal["incremental", "absolute"]
    value: float


@dataclass(frozen=True, slots=True)
class WindowState:
    """``plant/<aid>/window``; ``load_n`` (v1.1, optional) is the external axial force on the
    piston that the plant's controller knows, N, positive towards +y (None: not declared)."""

    t: float
    granted: bool
    load_n: float | None = None


class ValveCommand(NamedTuple):
    """``plant/<aid>/valves``: answers the pressure sample (t, seq).

    A named tuple: one is built per pressure sample, at a third of a frozen
    dataclass's cost."""

    t: float
    seq: int
    u_p: float
    u_n: float
    valid_for_s: float
