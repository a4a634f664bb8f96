"""The two-level check: a leak stage at the small amplitude, then ŷ at the larger one."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest

from plant_adapter.sim.config import reference_bench
from plant_adapter.sim.inprocess import SimLink
from service.core.check.trajectory import sine, two_level_sine
from service.core.errors import ParameterError
from service.core.observer import ExcitationSettings
from service.core.presets import project_config
from service.core.types import Outcome
from service.runner import run_check


def test_two_level_sine_is_continuous_and_reaches_the_second_amplitude() -> None:
    a0, a1, a2, w = 2.0e5, 0.35e5, 0.7e5, 2.0 * math.pi * 6.0
    period = 2.0 * math.pi / w
    ts = 4.0 * period
    # before the switch: the first amplitude; one period after: the second
    assert two_level_sine(a0, a1, a2, w, 1.3 * period, ts) == sine(a0, a1, w, 1.3 * period)
    assert two_level_sine(a0, a1, a2, w, 1.3 * period, None) == sine(a0, a1, w, 1.3 * period)
    te = ts + 2.25 * period
    assert two_level_sine(a0, a1, a2, w, te, ts) == pytest.approx(sine(a0, a2, w, te))
    # p_T^d and its slope continuous at both ends of the blend
    eps = 1e-9
    for edge in (ts, ts + period):
        lo = two_level_sine(a0, a1, a2, w, edge - eps, ts)
        hi = two_level_sine(a0, a1, a2, w, edge + eps, ts)
        assert hi[0] == pytest.approx(lo[0], abs=1e-2)
        assert hi[1] == pytest.approx(lo[1], rel=1e-6, abs=1e-2)
    # the slope is the derivative of the value inside the blend
    te, h = ts + 0.37 * period, 1e-7
    num = (
        two_level_sine(a0, a1, a2, w, te + h, ts)[0] - two_level_sine(a0, a1, a2, w, te - h, ts)[0]
    )
    assert two_level_sine(a0, a1, a2, w, te, ts)[1] == pytest.approx(num / (2 * h), rel=1e-5)


def test_estimate_amplitude_is_validated() -> None:
    ex = ExcitationSettings(a0_pa=2e5, amplitude_pa=0.35e5, estimate_amplitude_pa=0.7e5)
    assert ex.two_level and ex.peak_amplitude_pa == 0.7e5
    assert not ExcitationSettings().two_level
    for bad in (0.0, -1.0, 2e5, math.nan):
        with pytest.raises(ParameterError):
            ExcitationSettings(a0_pa=2e5, amplitude_pa=0.35e5, estimate_amplitude_pa=bad)


def test_project_check_estimates_at_the_larger_amplitude_and_keeps_the_leak_stage() -> None:
    """The project's check: the leak is the small-amplitude stage's (as a one-level check's
    at that amplitude), ŷ comes from the batch at the larger amplitude (its valves' flow
    amplitudes ≈ twice), and the check lasts about five periods more."""
    two = project_config()
    assert two.excitation.two_level
    one = two.with_(excitation=replace(two.excitation, estimate_amplitude_pa=None))
    y0 = -0.015
    reps = {}
    for name, cfg in (("one", one), ("two", two)):
        link = SimLink(reference_bench(), y0=y0, seed=3)
        rep = run_check(link, cfg, "self_check", "t")
        assert rep.outcome is Outcome.OK, rep.reason
        assert rep.y_hat_m is not None and rep.uncertainty_m is not None
        assert abs(rep.y_hat_m - link.true_y) <= rep.uncertainty_m
        reps[name] = rep
    b1, b2 = reps["one"].budget, reps["two"].budget
    for k in ("flow_amplitude_p_kg_s", "flow_amplitude_n_kg_s"):
        assert b2[k] == pytest.approx(2.0 * b1[k], rel=0.15)
    l1, l2 = reps["one"].leak, reps["two"].leak
    assert l2["leak_p_l_min"] == pytest.approx(l1["leak_p_l_min"], abs=1e-9)
    assert l2["leak_n_l_min"] == pytest.approx(l1["leak_n_l_min"], abs=1e-9)
    period = two.excitation.period_s
    extra = reps["two"].duration_s - reps["one"].duration_s
    assert 4.5 * period <= extra <= 6.5 * period
    assert reps["two"].max_abs_force_n < 50.0
