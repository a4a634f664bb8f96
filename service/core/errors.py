"""Domain exceptions of the estimator core.

Every exception subclasses a builtin, so callers may catch either::

    StandstillError (Exception)
    ├── ParameterError (ValueError)        bad actuator description / gains
    ├── ObservabilityError (RuntimeError)  the excitation cannot make y observable
    └── SampleError (ValueError)           a sample that must be dropped
"""

from __future__ import annotations

__all__ = ["StandstillError", "ParameterError", "ObservabilityError", "SampleError"]


class StandstillError(Exception):
    """Base class of every error raised by the standstill core."""


class ParameterError(StandstillError, ValueError):
    """An actuator description, valve table or gain set is invalid."""


class ObservabilityError(StandstillError, RuntimeError):
    """The chosen excitation cannot make the position observable."""


class SampleError(StandstillError, ValueError):
    """A sample is malformed, non-finite or out of its physical range."""
