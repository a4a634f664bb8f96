"""The mean-pressure trajectory p_T^d(τ): half-cosine ramps and the sine of eq. 57.

τ is the trajectory's own time, which the excitation governor may slow down
(:func:`~service.core.check.guards.governor_speed`); each function returns
``(p_T^d, dp_T^d/dτ)``.
"""

from __future__ import annotations

import math

__all__ = ["ramp_duration", "half_cosine", "sine", "two_level_sine"]


def ramp_duration(p0: float, p1: float, peak_rate: float) -> float:
    """Duration of a half-cosine ramp from ``p0`` to ``p1`` whose peak slope is ``peak_rate``.

    ``p(x) = p0 + (p1 − p0)·(1 − cos πx)/2`` has the peak slope ``π|p1 − p0|/(2·dur)``.
    """
    return math.pi * abs(p1 - p0) / (2.0 * peak_rate)


def half_cosine(p0: float, p1: float, dur: float, tau: float) -> tuple[float, float]:
    """The half-cosine ramp from ``p0`` to ``p1`` over ``dur`` at time ``tau`` (held after)."""
    if dur <= 0.0:
        return p1, 0.0
    x = min(max(tau / dur, 0.0), 1.0)
    dp = p1 - p0
    return (
        p0 + dp * 0.5 * (1.0 - math.cos(math.pi * x)),
        dp * 0.5 * math.pi / dur * math.sin(math.pi * x) if x < 1.0 else 0.0,
    )


def sine(a0: float, amplitude: float, omega: float, te: float) -> tuple[float, float]:
    """Eq. 57: ``p_T^d = A0 + A sin(ωt)`` and its slope."""
    return a0 + amplitude * math.sin(omega * te), amplitude * omega * math.cos(omega * te)


def two_level_sine(
    a0: float, a_first: float, a_second: float, omega: float, te: float, t_switch: float | None
) -> tuple[float, float]:
    """Eq. 57 at two amplitudes: ``a_first`` until ``t_switch``, then a half-cosine blend to
    ``a_second`` over one period, ``a_second`` after (``t_switch`` None: ``a_first``
    throughout). The blend keeps p_T^d and its slope continuous."""
    period = 2.0 * math.pi / omega
    if t_switch is None or te <= t_switch:
        return sine(a0, a_first, omega, te)
    x = min((te - t_switch) / period, 1.0)
    da = a_second - a_first
    amp = a_first + da * 0.5 * (1.0 - math.cos(math.pi * x))
    damp = da * 0.5 * math.pi / period * math.sin(math.pi * x) if x < 1.0 else 0.0
    sw, cw = math.sin(omega * te), math.cos(omega * te)
    return a0 + amp * sw, amp * omega * cw + damp * sw
