"""The arrest after a motion abort (``guards.Arrest``): the force pushed against the motion
until the piston stops, within its stated fraction of the margin."""

from __future__ import annotations

import pytest

from service.core.check.guards import Arrest

THR = 5e-6


def _arrest(direction: float = 1.0) -> Arrest:
    return Arrest(direction=direction, ref_t=0.0, ref_y=0.0, threshold_m=THR, still_s=0.02,
                  limit_n=30.0, rate_n_s=2000.0)  # fmt: skip


def test_it_ramps_against_the_motion_and_stops_at_its_limit() -> None:
    a = _arrest(1.0)
    assert a.step(0.001) == pytest.approx(-2.0)  # +y motion: a negative force
    for _ in range(100):
        a.step(0.001)
    assert a.df_n == pytest.approx(-30.0) and a.peak_n == pytest.approx(30.0)
    b = _arrest(-1.0)
    for _ in range(5):
        b.step(0.001)
    assert b.df_n == pytest.approx(10.0)


def test_it_holds_once_the_piston_stays_put() -> None:
    a = _arrest(1.0)
    t, y = 0.0, 0.0
    for _ in range(10):  # still moving: 10 µm per ms
        t, y = t + 0.001, y + 10e-6
        a.on_position(t, y)
        a.step(0.001)
    assert not a.still
    df = a.df_n
    for _ in range(25):  # now within the threshold of its last position
        t += 0.001
        a.on_position(t, y + 2e-6)
        a.step(0.001)
    assert a.still and a.still_at == pytest.approx(0.030, abs=1.5e-3)
    held = a.df_n
    assert held < df < 0.0  # it ramped until still, then held
    a.step(0.001)
    assert a.df_n == held


def test_a_lone_outlier_turns_nothing_and_a_confirmed_reversal_does() -> None:
    a = _arrest(1.0)
    a.on_position(0.001, -50e-6)  # one sample the other way
    a.on_position(0.002, 1e-6)
    assert a.direction == 1.0 and a.reversals == 0
    a.on_position(0.003, -20e-6)
    a.on_position(0.004, -30e-6)  # two in a row: the piston goes back
    assert a.direction == -1.0 and a.reversals == 1 and a.ref_y == -30e-6
    a.step(0.001)
    assert a.df_n > 0.0
