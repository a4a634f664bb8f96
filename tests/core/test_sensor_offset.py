"""A pressure sensor's offset is not harmless: the valve tables give each valve's flow at
the *reading*, so a reading off by δ counts flow the valve does not give, like a valve
gain error. Measured on the reference bench at +8 mm: a constant −2.3 kPa on the P reading
moved ŷ by 0.13 mm against a 0.064 mm interval that did not carry it. The budget's
sensors term now carries the offset and drift the description states
(``PycnometerEstimator._offset_term``); ``tests/faults/test_plant_faults.py`` checks the
coverage with offsets and drifts of twice the stated σ injected.
"""

from __future__ import annotations

from typing import Any

import pytest

from plant_adapter.sim.characterise import describe
from plant_adapter.sim.config import reference_bench
from plant_adapter.sim.inprocess import SimLink
from service.core.presets import project_config
from service.runner import run_check

pytestmark = pytest.mark.slow


def _budget(offset_pa: float, drift_pa_s: float, true_offset_pa: float = 0.0) -> Any:
    cfg = reference_bench()
    if true_offset_pa:
        cfg = cfg.with_changes(sensors__offset_p_pa=true_offset_pa)
    desc = dict(describe(reference_bench()))
    desc["pressure_sensors"] = {
        **desc["pressure_sensors"],
        "offset_uncertainty_pa": offset_pa,
        "drift_uncertainty_pa_s": drift_pa_s,
    }
    link = SimLink(cfg, y0=8e-3, seed=4, description=desc)
    rep = run_check(link, project_config(), "homing", "s")
    assert rep.outcome.value == "ok", rep.reason
    return rep, link.true_y


def test_the_stated_offset_widens_the_interval_in_proportion_and_leaves_y_hat() -> None:
    r0, _ = _budget(0.0, 0.0)
    r1, _ = _budget(1000.0, 0.0)
    r2, _ = _budget(2000.0, 0.0)
    assert r0.budget is not None and r1.budget is not None and r2.budget is not None
    assert r0.budget["sensors_m"] == 0.0  # the exact description: no sensor term
    # what the description states changes the interval, never the estimate
    assert r1.y_hat_m == r0.y_hat_m == r2.y_hat_m
    assert 0.01e-3 < r1.budget["sensors_m"] < 0.1e-3, r1.budget["sensors_m"]
    assert r2.budget["sensors_m"] == pytest.approx(2.0 * r1.budget["sensors_m"], rel=1e-9)
    assert r1.uncertainty_m is not None and r0.uncertainty_m is not None
    assert r1.uncertainty_m > r0.uncertainty_m


def test_a_true_offset_of_twice_the_stated_one_is_covered() -> None:
    for true in (-2000.0, 2000.0):
        rep, true_y = _budget(1000.0, 0.0, true_offset_pa=true)
        assert rep.y_hat_m is not None and rep.uncertainty_m is not None
        assert abs(rep.y_hat_m - true_y) <= rep.uncertainty_m, (rep.y_hat_m - true_y, true)
