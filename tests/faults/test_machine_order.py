"""A held-back sample overtaken on the wire (found by the reordering fault, seed 21).

The check holds a sample that jumps off the trend back until the next one says whether
the jump is real. When the next one arrives *older* than the held one (the held one had
overtaken it) and jumps too, both are real and must be processed in plant-time order:
the check processed the held one first, and the differentiators refused the older one
(``SampleError``: an internal-error abort of a healthy check).
"""

from __future__ import annotations

from plant_adapter.sim.characterise import describe
from plant_adapter.sim.config import reference_bench
from service.core.check import StandstillCheck
from service.core.params import actuator_from_description
from service.core.presets import project_config
from service.core.types import Outcome, PositionSample, PressureSample


def _check() -> StandstillCheck:
    params = actuator_from_description(describe(reference_bench()))
    ck = StandstillCheck(params, project_config(), "order", "homing")
    ck.on_window(True)
    ck.on_position(PositionSample(0.0, "incremental", 0.0))
    for k in range(50):
        ck.on_pressure(PressureSample(k * 1e-3, k, 1.2e5, 1.2e5))
    return ck


def test_two_real_jumps_out_of_order_are_processed_in_order() -> None:
    ck = _check()
    jump = 1.2e5 + 0.5e5  # a real step of the mean pressure: off the trend on both samples
    assert ck.on_pressure(PressureSample(0.051, 51, jump, jump)) is None  # held back
    ck.on_pressure(PressureSample(0.050, 50, jump, jump))  # the overtaken one, older
    assert ck.outcome is not Outcome.ABORTED, ck.reason
    assert ck.last_t == 0.051
    assert ck.counters["suspect_samples"] == 1


def test_the_held_sample_again_is_a_duplicate() -> None:
    ck = _check()
    jump = 1.2e5 + 0.5e5
    s = PressureSample(0.051, 51, jump, jump)
    assert ck.on_pressure(s) is None
    assert ck.on_pressure(s) is None  # the same sample twice: dropped, still held
    assert ck.counters["dropped_out_of_order"] == 1
    ck.on_pressure(PressureSample(0.052, 52, jump, jump))  # the jump is real
    assert ck.outcome is not Outcome.ABORTED, ck.reason
    assert ck.last_t == 0.052
