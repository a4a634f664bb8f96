"""The two-samples rule every position guard shares (:class:`PositionEvidence`)."""

from __future__ import annotations

from service.core.check.guards import BELIEVED, HELD, WITHIN, PositionEvidence

THR = 5e-6


def test_within_the_threshold_is_within_and_drops_a_held_reading() -> None:
    ev = PositionEvidence(THR)
    assert ev.judge(0.0, 4e-6) == WITHIN
    assert ev.judge(0.0, 2e-3) == HELD and ev.held == 2e-3
    assert ev.judge(0.0, -3e-6) == WITHIN and ev.held is None  # the lone one is gone


def test_two_beyond_on_one_side_are_believed_and_say_which_agreed() -> None:
    ev = PositionEvidence(THR)
    assert ev.judge(0.0, 20e-6) == HELD
    assert ev.judge(0.0, 35e-6) == BELIEVED
    assert ev.agreed == 20e-6 and ev.held is None


def test_two_beyond_on_opposite_sides_are_two_outliers() -> None:
    ev = PositionEvidence(THR)
    assert ev.judge(0.0, 2e-3) == HELD
    assert ev.judge(0.0, -2e-3) == HELD and ev.held == -2e-3  # held in turn
    assert ev.judge(0.0, -2.1e-3) == BELIEVED and ev.agreed == -2e-3


def test_without_a_reference_two_readings_must_agree_with_each_other() -> None:
    ev = PositionEvidence(THR)
    assert ev.judge(None, 1e-3) == HELD
    assert ev.judge(None, 3e-3) == HELD  # 2 mm apart: no agreement
    assert ev.judge(None, 3.004e-3) == BELIEVED and ev.agreed == 3e-3
    ev.judge(None, 7e-3)
    ev.forget()
    assert ev.held is None
