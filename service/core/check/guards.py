"""The standstill guards on the pneumatic force, as pure functions of values.

The piston stays put while the net force on the seals stays below the breakaway
force. Friction already carries the part of the window-start force F0 that no
external load balances, so the change ``z1 = F − F0`` may use only the margin
(PROTOCOL.md v1.1; paper eq. 23 generalised)::

    margin = static_friction_min_n − |F0 + load_n|

Every guard below is a fraction of that margin (:class:`~.config.GuardSettings`).
"""

from __future__ import annotations

import math

from .config import GuardSettings

__all__ = ["force_margin", "force_trip", "governor_speed", "limit_pressurisation"]


def force_margin(static_friction_n: float, f0_n: float, load_n: float | None) -> float:
    """``static_friction_min_n − |F0 + load_n|`` (``load_n`` None: friction carries all of F0)."""
    return static_friction_n - abs(f0_n + (load_n or 0.0))


def force_trip(
    z1: float, dforce: float, margin: float, g: GuardSettings, fraction: float
) -> str | None:
    """Why the force guard trips, or None.

    It looks ahead: ``|z1| + |dF/dt|·horizon`` against ``fraction·margin``.
    """
    predicted = abs(z1) + abs(dforce) * g.force_horizon_s
    if predicted <= fraction * margin:
        return None
    return (
        f"force: |F - F0| = {abs(z1):.0f} N, heading for {predicted:.0f} N within "
        f"{g.force_horizon_s * 1e3:.0f} ms, beyond {fraction:.0%} of the {margin:.0f} N "
        "force margin"
    )


def governor_speed(z1: float, margin: float, g: GuardSettings) -> float:
    """Rate of trajectory time: 1 below ``governor_start_fraction`` of the margin, falling
    linearly to 0 at ``governor_stop_fraction``."""
    lo, hi = g.governor_start_fraction * margin, g.governor_stop_fraction * margin
    a = abs(z1)
    if a <= lo:
        return 1.0
    return max(0.0, 1.0 - (a - lo) / max(hi - lo, 1e-9))


def limit_pressurisation(
    q_t: float, z1: float, margin: float, g: GuardSettings, b2: float
) -> tuple[float, bool]:
    """The q̂_T safety limiter: ``|B2·q̂_T| ≤ max_rate·(1 − |z1|/(fraction·margin))``.

    While ŷ may be wrong, pressurising leaks into the force (eq. 26), so the allowed
    pressurisation rate shrinks to 0 as the force change approaches the abort level.
    Returns the limited q̂_T and whether the limit acted.
    """
    room = max(0.0, 1.0 - abs(z1) / (g.force_abort_fraction * margin))
    q_lim = g.max_pressurisation_rate_pa_s * room / b2
    if abs(q_t) > q_lim:
        return math.copysign(q_lim, q_t), True
    return q_t, False
