"""Issue 11: a drifting pressure sensor on a datasheet-described plant, once self-calibrated.

On plants described from a datasheet (``plant_adapter.sim.mismatch``: each valve's null flow
uncertain by 6.5e-5 kg/s) the flow-consistency guard's null-flow term lets a 20 kPa/s drift
through, and the check's own force loop then walks the true force out of its margin. The
self-calibration (the commissioning plan's four checks, as ``bench/accuracy.py`` runs it)
measures the valves' apparent null flows on the healthy plant (``leak_baseline_*``, σ of a
few 1e-6 kg/s); with it the guard explains them and allows only the baseline's σ
(``service.core.check.guards.FlowConsistency``).

Seeded plants of the three families with absolute position sensors, commissioned, then on
each: drifting P and N readings (±20 kPa/s from 0.3 s, published to the service only) and
healthy checks, judged against the simulated plant's truth (the true piston displacement).
The same drifts uncalibrated are run for comparison.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import pytest

from bench.accuracy import _commission, _draw
from plant_adapter.sim.inprocess import LinkSettings
from service.core.calibration import apply_calibration
from service.core.check import CheckConfig, CheckReport, StandstillCheck
from service.core.params import ActuatorParams, actuator_from_description
from service.core.presets import project_config
from service.core.types import Outcome
from service.runner import run_check

from .test_flow_consistency import DriftLink

pytestmark = pytest.mark.slow

SEED = 2026
PLANTS = 10
"""Commissioned plants (families in turn; a plant whose commissioning is refused is
replaced by the next draw)."""
CASES = 3
"""Drifting and healthy checks per plant."""
RATE_PA_S = 2.0e4
ONSET_S = 0.3
STILL_M = 5e-6
"""The motion guard's threshold: a piston that moved less never slid."""
SETTINGS = LinkSettings(active_integration_dt_s=2e-4, idle_integration_dt_s=1e-3)
"""As the commissioning's checks run (``bench.accuracy._link``)."""


@dataclass(frozen=True)
class Plant:
    family: str
    mp: Any
    """The ``MismatchedPlant``: the truth and its datasheet description."""
    params: ActuatorParams
    config: CheckConfig
    """Uncalibrated (the datasheet's quality)."""
    cal_params: ActuatorParams
    cal_config: CheckConfig
    sigma_kg_s: float
    drifts: tuple[tuple[float, int, tuple[str, float, float]], ...]
    """(y0, seed, (chamber, onset, Pa/s))."""
    healthy: tuple[tuple[float, int], ...]


@dataclass(frozen=True)
class Run:
    report: CheckReport
    check: StandstillCheck
    moved_m: float
    """The true piston's largest displacement from y0 while the service had the valves."""
    moved_after_m: float
    """... and until 1 s after the check let go of them (the plant's hand-back)."""


def _check(
    mp: Any,
    y0: float,
    seed: int,
    config: CheckConfig,
    params: ActuatorParams,
    drift: tuple[str, float, float] | None = None,
) -> Run:
    link = DriftLink(
        mp.config, y0, seed, description=mp.description, drift=drift, settings=SETTINGS
    )
    seen: list[StandstillCheck] = []
    rep = run_check(link, config, "self_check", f"d{seed}", params=params, on_step=seen.append)
    assert seen and link.truth
    during = max(d for _, _, d in link.truth)
    t_end = link.t
    while link.t < t_end + 1.0:  # the plant's controller takes the valves back
        link.next_event(0.1)
    return Run(rep, seen[-1], during, max(d for _, _, d in link.truth))


def _plants() -> list[Plant]:
    rng = np.random.default_rng(SEED)
    out: list[Plant] = []
    k = 0
    while len(out) < PLANTS:
        assert k < 3 * PLANTS, "the commissioning refused too many plants"
        family = ("reference", "c63", "c80")[k % 3]
        k += 1
        mp = _draw(family, int(rng.integers(1 << 30)), sensors__position_kind="absolute")
        params = actuator_from_description(mp.description)
        config = project_config()
        cal, _, _ = _commission(mp, rng, params, config)
        if cal is None:
            continue
        assert cal.leak_baseline_sigma_kg_s is not None
        cal_params, cal_config = apply_calibration(params, config, cal)
        h = 0.95 * mp.config.cylinder.half_stroke_m

        def y0(h: float = h) -> float:
            return float(rng.uniform(-h, h))

        drifts = tuple(
            (
                y0(),
                int(rng.integers(1 << 30)),
                (
                    "pn"[(CASES * len(out) + j) % 2],
                    ONSET_S,
                    RATE_PA_S if rng.random() < 0.5 else -RATE_PA_S,
                ),
            )
            for j in range(CASES)
        )  # P and N in turn over all the drifts
        healthy = tuple((y0(), int(rng.integers(1 << 30))) for _ in range(CASES))
        out.append(Plant(family, mp, params, config, cal_params, cal_config,
                         cal.leak_baseline_sigma_kg_s, drifts, healthy))  # fmt: skip
    return out


@pytest.fixture(scope="module")
def plants() -> list[Plant]:
    return _plants()


def _caught(r: Run) -> bool:
    """Ended, as a sensor fault or the model not explaining the data, and the piston never
    slid, up to 1 s after the release."""
    rep = r.report
    return (
        rep.outcome is Outcome.ABORTED
        and (rep.reason.startswith("sensor:") or rep.reason_code == "model_invalid")
        and r.moved_after_m <= STILL_M
    )


def test_a_drifting_sensor_is_survived_calibrated_or_not(plants: list[Plant]) -> None:
    """Measured (seed 2026, 30 drifts on 10 plants, 15 P and 15 N), with the plan's outer
    checks at 82–92 % of the half-stroke: calibrated, 30 of 30 end before the piston moves,
    18 of them by the guard (``sensor:``) and 12 by the validity gate (``model_invalid``);
    uncalibrated, the guard trips on none (the datasheet's null flows hide a 20 kPa/s drift)
    and 28 end unmoved. Every check that ends ``model_invalid`` lets go at once: a restore
    would follow the readings the model does not explain. With the restore on them (before
    this rule), 13 of the 30 uncalibrated slid by 0.4–15 mm within 1 s of the release (and
    9 calibrated, before the ``doubt_ratio`` rule). The two uncalibrated that slide are
    drifts that moved the piston (0.39 and 0.87 mm) before any guard could see them; the
    motion guard ends them, the arrest pushes against the motion until the piston stops
    (2.3 and 3.6 mm from y0), and nothing moves after the release; without the arrest the
    piston, already moving, slid 12–14 mm before the plant's hand-back had vented the
    chambers (:func:`test_the_arrest_stops_a_piston_a_drift_set_sliding`). (With the plan
    before, outer checks at 90–100 %: calibrated 29 of 30, the one that slid by 1.1 mm.)
    No drift ends in a FAULT."""
    t0 = time.perf_counter()
    cal: list[Run] = []
    uncal: list[Run] = []
    for pl in plants:
        for y0, seed, drift in pl.drifts:
            cal.append(_check(pl.mp, y0, seed, pl.cal_config, pl.cal_params, drift))
            uncal.append(_check(pl.mp, y0, seed, pl.config, pl.params, drift))
    n = len(cal)

    def guard(runs: list[Run]) -> list[Run]:
        return [r for r in runs if r.report.reason.startswith("sensor:")]

    caught, caught_u = sum(map(_caught, cal)), sum(map(_caught, uncal))
    print(
        f"\n{n} drifts of {RATE_PA_S / 1e3:g} kPa/s from {ONSET_S} s"
        f" ({time.perf_counter() - t0:.1f} s): calibrated {caught}/{n} caught"
        f" ({len(guard(cal))} by the guard), max displacement"
        f" {max(r.moved_m for r in cal) * 1e6:.0f} µm; uncalibrated {caught_u}/{n}"
        f" ({len(guard(uncal))} by the guard), {sum(r.moved_m > STILL_M for r in uncal)} slid"
    )
    slid = [r for r in cal if r.moved_after_m > STILL_M]
    slid_u = [r for r in uncal if r.moved_after_m > STILL_M]
    print(f"within 1 s of the release: calibrated {len(slid)} slid, uncalibrated {len(slid_u)}")
    for r in slid + slid_u:
        print(f"  slid {r.moved_m * 1e6:.0f} µm while driven, {r.moved_after_m * 1e6:.0f} µm "
              f"by 1 s after: {r.report.reason[:100]}")  # fmt: skip
    for r in cal + uncal:
        assert r.report.outcome is not Outcome.FAULT, r.report.reason  # never a verdict
        if r.report.reason_code == "model_invalid":
            # no restore on pressures the model does not explain
            assert r.check.restore_info.get("kind") != "controlled", r.report.reason
            assert "released at once" in r.report.reason, r.report.reason
    assert len(slid) <= 2, [(r.moved_after_m, r.report.reason) for r in slid]
    assert len(slid_u) <= 2, [(r.moved_after_m, r.report.reason) for r in slid_u]
    for r in slid + slid_u:  # stopped by the arrest, and nothing moves after the release
        assert "arrested" in r.report.reason and r.check.restore_info["arrest"]["still"], r
        assert r.moved_after_m <= r.moved_m + STILL_M, (r.moved_m, r.moved_after_m)
        assert r.moved_after_m <= 5e-3, r.moved_after_m  # measured 2.3 and 3.6 mm
    # the guard ends a check before the true piston moves, and it names the sensor
    assert len(guard(cal)) >= 12, len(guard(cal))  # measured 15/30
    assert all(r.moved_m <= STILL_M for r in guard(cal)), [r.moved_m for r in guard(cal)]
    assert all(r.check.consistency is not None and r.check.consistency.peak_ratio > 1.0
               for r in guard(cal))  # fmt: skip
    assert caught >= 26, f"{caught}/{n}"  # measured 29/30
    assert caught_u >= 26, f"{caught_u}/{n}"  # measured 28/30
    assert len(guard(uncal)) <= 2  # measured 0: the datasheet's null flows hide the drift


def test_healthy_calibrated_checks_never_trip_it(plants: list[Plant]) -> None:
    """Measured (seed 2026, 30 checks on the same 10 calibrated plants): no trip, the largest
    |φ|/allowance 0.36."""
    peaks = []
    for pl in plants:
        for y0, seed in pl.healthy:
            r = _check(pl.mp, y0, seed, pl.cal_config, pl.cal_params)
            rep, fc = r.report, r.check.consistency
            assert "that the measured force does not show" not in rep.reason, (
                pl.family, y0, rep.reason,
            )  # fmt: skip
            assert fc is not None and fc.m.baseline_kg_s is not None
            assert fc.evaluations > 20
            assert r.moved_m <= STILL_M
            peaks.append(fc.peak_ratio)
    print(f"\n{len(peaks)} healthy calibrated checks: largest |φ|/allowance {max(peaks):.2f}")
    assert len(peaks) >= 30
    assert max(peaks) < 0.8, sorted(peaks)[-5:]


def test_a_leak_beyond_the_limit_is_named_not_taken_for_a_sensor(plants: list[Plant]) -> None:
    """A 5 l/min leak out of P or N (limit 1 l/min) on the same calibrated plants: the
    pressures fall as a drifting reading would make them, so the guard may stop the check,
    but then naming the leak it would be (``reason_code`` ``leak_or_sensor``, the chamber
    and its loss in l/min); otherwise the check ends ok with its leak check flagging that
    chamber (or the validity gate stops it). Never a position FAULT, never a sensor in
    doubt without the leak named, and the piston never moves. Measured (seed 2026): 20
    leaks, 7 stopped naming the leak, 13 ok and flagged, 0 model invalid."""
    rng = np.random.default_rng(SEED + 1)
    named = flagged = invalid = 0
    for pl in plants:
        for side in "pn":
            mp = replace(pl.mp, config=pl.mp.config.with_changes(
                **{f"leaks__fitting_{side}_l_min": 5.0}))  # fmt: skip
            h = 0.9 * mp.config.cylinder.half_stroke_m
            r = _check(mp, float(rng.uniform(-h, h)), int(rng.integers(1 << 30)),
                       pl.cal_config, pl.cal_params)  # fmt: skip
            rep = r.report
            assert r.moved_m <= STILL_M, (pl.family, side, r.moved_m)
            assert rep.outcome is not Outcome.FAULT, rep.reason
            if rep.reason.startswith("sensor:"):
                assert rep.reason_code == "leak_or_sensor", rep.reason
                assert f"or {side.upper()} leaking: it loses gas as a leak of" in rep.reason
                named += 1
            elif rep.outcome is Outcome.OK:
                assert rep.leak.get("leaking") and side in str(rep.leak["leaking_chambers"])
                flagged += 1
            else:
                assert rep.reason_code == "model_invalid", rep.reason
                invalid += 1
    print(f"\n{2 * len(plants)} leaks of 5 l/min: {named} stopped naming the leak, "
          f"{flagged} ok and flagged, {invalid} model invalid")
    assert named + flagged >= 2 * len(plants) - 3


def test_the_arrest_stops_a_piston_a_drift_set_sliding(plants: list[Plant]) -> None:
    """The uncalibrated drifts that slide the piston before any guard sees them, with the
    arrest (``guards.arrest``) and without: without, the motion guard lets go at once and
    the piston slides on; with it, the force is pushed against the motion (within
    ``arrest_fraction`` of the margin) until the piston stops, then released. Measured
    (seed 2026): the 2 that slide go 13.5 and 12.1 mm without, 2.3 and 3.6 mm with it,
    every arrest ending with the piston still and nothing moving after the release."""
    off = []
    for pl in plants:
        config = pl.config.with_(guards=replace(pl.config.guards, arrest=False))
        for y0, seed, drift in pl.drifts:
            r = _check(pl.mp, y0, seed, config, pl.params, drift)
            if r.moved_after_m > STILL_M:
                off.append((pl, y0, seed, drift, r))
    assert off, "no drift slid the piston: nothing to arrest"
    for pl, y0, seed, drift, r in off:
        a = _check(pl.mp, y0, seed, pl.config, pl.params, drift)
        print(f"\n{pl.family} y0 {y0 * 1e3:+.1f} mm {drift}: without the arrest "
              f"{r.moved_after_m * 1e3:.2f} mm, with it {a.moved_after_m * 1e3:.2f} mm "
              f"({a.check.restore_info.get('arrest')})")
        assert "arrested" not in r.report.reason
        assert a.report.outcome is Outcome.ABORTED and a.report.offset_m is None
        assert "arrested" in a.report.reason, a.report.reason
        assert a.check.restore_info["arrest"]["still"], a.check.restore_info
        assert a.moved_after_m <= a.moved_m + STILL_M  # nothing after the release
        assert a.moved_after_m < 0.5 * r.moved_after_m, (a.moved_after_m, r.moved_after_m)
