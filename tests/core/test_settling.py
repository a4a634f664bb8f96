"""A gas still settling moves ŷ across the batch: below the validity gate's floor it widens
the interval (``Budget.settling95_m``) instead of ending the check model invalid.

Seeded as ``python -m bench.accuracy`` draws its "gas 40 K off the wall" plants (the three
families, three each): the gas starts 40 K above the wall, so it cools through the check.
Measured: 9 of 9 end ok, each 95 % interval holding the truth, and the settling term widens
three of them by 0.08–0.13 mm (with the gate at 0.1 mm and no settling term, one of the 9
ended model invalid). The gate still ends a check whose ŷ moves further: 20 kPa/s sensor
drifts on datasheet plants (``test_flow_consistency_calibrated``, 0.18–1.15 mm).
"""

from __future__ import annotations

import argparse

import pytest

from bench.accuracy import _jobs, _validity_job
from service.core.estimator import ValidityLimits

pytestmark = pytest.mark.slow


def test_a_settling_gas_widens_the_interval_and_the_check_ends_ok() -> None:
    jobs = [
        j for j in _jobs(argparse.Namespace(seed=12, quick=False))
        if j["job"] == "validity" and j["case"] == "gas 40 K off the wall"
    ]  # fmt: skip
    assert len(jobs) == 9
    rows = [r for j in jobs for r in _validity_job(j)]
    for r in rows:
        assert r["outcome"] == "ok", r["reason"]
        assert r["covered"], (r["error_m"], r["u95_m"])  # against the simulated truth
        drift = r["validity"]["drift_m"]
        assert drift <= ValidityLimits().min_drift_m
    settling = [r["budget"]["settling95_m"] for r in rows]
    assert sum(s > 0.0 for s in settling) >= 1, settling
    # the term is what ŷ moved beyond its noise, never more than the drift itself
    assert all(s <= r["validity"]["drift_m"] + 1e-12 for s, r in zip(settling, rows, strict=True))
