"""A homing's offset in a drive's terms: encoder counts and CiA 402's home offset.

A homing finds ``offset_m`` with PROTOCOL.md's convention for an incremental sensor:

    y = value + offset_m                      (m; ``value`` counts from the encoder's power-up zero)

With the sensor's declared resolution ``r`` (``position_sensor.resolution_m``), the
encoder reports ``value = n·r`` for an integer count ``n``, and the same in counts is

    y_counts = n + offset_counts,             offset_counts = round(offset_m / r)

CiA 402 (IEC 61800-7-201) object 0x607C *home offset* (INTEGER32, position units) is the
difference between the application's zero and the home position found by homing. Homing
method 37 (the same as the older 35) homes *on the current position*: nothing moves, the
current position is the home position, and when homing is attained the drive sets its
*position actual value* (0x6064) to the home offset there. From then on::

    position_actual = (n − n_home) + home_offset

so the drive reports ``y`` in counts exactly when ``home_offset = n_home + offset_counts``,
``n_home`` being the encoder count at the homing instant (:func:`home_offset_at`). When
the drive homes with the piston still where the check found it (standstill), ``n_home``
is the count the check read, and the home offset is :attr:`DriveOffset.home_offset_counts`
(``≈ y_hat / r``). Drives that instead place the application's zero *at* home + home offset
(position actual = −home offset at home) need the value negated; ``docs/integration.md``
says how to tell which one a drive is.

Pure arithmetic: no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["DriveOffset", "drive_offset", "home_offset_at", "INT32_MIN", "INT32_MAX"]

INT32_MIN = -(2**31)
INT32_MAX = 2**31 - 1


@dataclass(frozen=True)
class DriveOffset:
    """A homing's offset in encoder counts (module docstring)."""

    resolution_m: float
    """The sensor's declared resolution: metres per count."""
    offset_counts: int
    """``y_counts = encoder_counts + offset_counts`` (nearest count of ``offset_m / r``)."""
    home_offset_counts: int
    """CiA 402 0x607C for homing method 37 at the position the check found (standstill)."""
    uncertainty_counts: float | None
    """The offset's uncertainty (95 % half-width) in counts."""


def _counts(x_m: float, resolution_m: float) -> int | None:
    q = x_m / resolution_m
    if not math.isfinite(q):
        return None
    n = round(q)
    return n if INT32_MIN <= n <= INT32_MAX else None


def drive_offset(
    offset_m: float | None,
    sensor_value_m: float | None,
    resolution_m: float | None,
    uncertainty_m: float | None = None,
) -> DriveOffset | None:
    """The counts of a homing's offset, or None if a value is missing or out of INTEGER32.

    Parameters
    ----------
    offset_m : float or None
        The homing's offset, m (``y = value + offset_m``).
    sensor_value_m : float or None
        The incremental sensor's value during the check, m (a whole number of counts).
    resolution_m : float or None
        The sensor's declared resolution, m per count (> 0).
    uncertainty_m : float, optional
        The offset's uncertainty, m.
    """
    if offset_m is None or sensor_value_m is None or resolution_m is None:
        return None
    if not (math.isfinite(resolution_m) and resolution_m > 0.0):
        return None
    off = _counts(offset_m, resolution_m)
    n = _counts(sensor_value_m, resolution_m)
    if off is None or n is None:
        return None
    home = home_offset_at(n, off)
    if home is None:
        return None
    u = None
    if uncertainty_m is not None and math.isfinite(uncertainty_m):
        u = uncertainty_m / resolution_m
    return DriveOffset(resolution_m, off, home, u)


def home_offset_at(encoder_counts: int, offset_counts: int) -> int | None:
    """CiA 402 0x607C for homing method 37 when the encoder reads ``encoder_counts``.

    The drive then sets its position actual value to this at the current position, which
    is ``y`` in counts there; None if it does not fit in INTEGER32.
    """
    h = encoder_counts + offset_counts
    return h if INT32_MIN <= h <= INT32_MAX else None
