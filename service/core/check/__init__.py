"""A standstill check: samples in, valve commands and a report out (pure, no I/O).

* :mod:`.config` — :class:`CheckConfig` and its :class:`GuardSettings`;
* :mod:`.guards` — the force margin and the guards on it, as pure functions;
* :mod:`.trajectory` — the mean-pressure trajectory (ramps, eq. 57);
* :mod:`.machine` — :class:`StandstillCheck`, the state machine;
* :mod:`.report` — :class:`CheckReport` and the trace columns.
"""

from .config import CheckConfig, GuardSettings
from .machine import StandstillCheck
from .report import PHASE_CODES, TRACE_FIELDS, CheckReport

__all__ = [
    "CheckConfig",
    "GuardSettings",
    "StandstillCheck",
    "CheckReport",
    "TRACE_FIELDS",
    "PHASE_CODES",
]
