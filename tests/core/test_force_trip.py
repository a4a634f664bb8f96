"""The force guard's look-ahead (:func:`service.core.check.guards.force_trip`)."""

from __future__ import annotations

from service.core.check.config import GuardSettings
from service.core.check.guards import force_trip

G = GuardSettings()  # force_horizon_s = 5 ms
MARGIN = 100.0
FRACTION = 0.9  # trips beyond 90 N


def test_on_time_it_looks_ahead_by_its_horizon() -> None:
    assert force_trip(80.0, 1500.0, MARGIN, G, FRACTION) is None  # 80 + 7.5
    why = force_trip(80.0, 2500.0, MARGIN, G, FRACTION)  # 80 + 12.5
    assert why is not None and "within 5 ms" in why


def test_a_late_loop_looks_further_ahead_where_the_force_heads_away() -> None:
    # 12 ms late: 80 N heading away at 1500 N/s reaches 98 N before the answer lands
    why = force_trip(80.0, 1500.0, MARGIN, G, FRACTION, reaction_s=0.012)
    assert why is not None and "heading for 98 N within 12 ms" in why
    # the same force coming back to F0 does not trip it
    assert force_trip(80.0, -1500.0, MARGIN, G, FRACTION, reaction_s=0.012) is None
    # at most four horizons: a derivative is no forecast beyond that
    assert force_trip(60.0, 1400.0, MARGIN, G, FRACTION, reaction_s=0.1) is None  # 60 + 28
    why = force_trip(60.0, 1600.0, MARGIN, G, FRACTION, reaction_s=0.1)  # 60 + 32
    assert why is not None and "within 20 ms" in why
