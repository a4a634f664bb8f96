"""The flow-consistency guard (``service.core.check.guards.FlowConsistency``): the pressures
against what the commanded flows predict (paper eq. 1 at v = 0), so that a pressure sensor
the check's own force loop follows cannot walk the true force out of its margin.

First on a synthetic plant that obeys eq. 1 exactly (what the allowance must let through,
what it must not; with a calibration's leak baseline, the valves' null flows it explains);
then closed loop on the simulated plants: drifting sensors end the check before the piston
moves, and seeded healthy checks (the reference families described exactly and plants drawn
around their datasheet descriptions, leaks up to the 1 l/min limit) never trip it. The
closed loop on self-calibrated datasheet plants is ``test_flow_consistency_calibrated.py``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import pytest

from plant_adapter.sim.characterise import describe
from plant_adapter.sim.config import LeakConfig, PlantConfig, reference_bench
from plant_adapter.sim.inprocess import LinkSettings, SimLink
from plant_adapter.sim.mismatch import DEFAULT_MISMATCH, FAMILIES, draw_plant
from service.core.check import CheckConfig, CheckReport, StandstillCheck
from service.core.check.guards import FlowConsistency, flow_consistency
from service.core.params import ActuatorParams, actuator_from_description
from service.core.presets import project_config
from service.core.types import Outcome, PressureSample
from service.link import Event
from service.runner import run_check

L_MIN = 1.185 / 60.0e3
"""1 l/min (ANR) in kg/s."""


def _params() -> ActuatorParams:
    return actuator_from_description(describe(reference_bench()))


def _guard(params: ActuatorParams, config: CheckConfig | None = None) -> FlowConsistency:
    fc = flow_consistency(params, config or project_config())
    assert fc is not None
    fc.noise_pa = 300.0
    return fc


@dataclass
class Trip:
    t: float
    why: str
    code: str | None


def _synthetic(
    fc: FlowConsistency,
    params: ActuatorParams,
    *,
    seconds: float = 3.0,
    y: float = 0.008,
    drift: tuple[str, float, float] | None = None,
    extra_kg_s: Callable[[float, float, float], tuple[float, float]] | None = None,
    seed: int = 1,
    hold: tuple[float, float] | None = None,
) -> Trip | None:
    """Feed ``fc`` a plant that obeys eq. 1 exactly: flows ``Q_i cos ωt`` (p_T follows
    eq. 57), delayed as the guard pairs them, sensor noise 300 Pa. ``drift`` = (chamber,
    onset, Pa/s) on a reading; ``extra_kg_s(t, q_p, q_n)`` adds true flows the table does
    not know (a leak, a valve off its table)."""
    rng = np.random.default_rng(seed)
    fs = params.sample_rate_hz
    dt = 1.0 / fs
    ex = project_config().excitation
    w, amp = ex.omega_rad_s, ex.amplitude_pa
    v_p, v_n = params.cylinder.volumes(y)
    c = params.gas.krt
    q_amp = (v_p * amp * w / c, v_n * amp * w / c)
    p = [ex.a0_pa, ex.a0_pa]
    sent: list[tuple[float, float]] = []
    delay = fc.ex.delay_samples
    for k in range(int(seconds * fs)):
        t = k * dt
        if len(sent) >= delay:
            q_p, q_n = sent[-delay]
            e_p, e_n = extra_kg_s(t, q_p, q_n) if extra_kg_s else (0.0, 0.0)
            p[0] += c / v_p * (q_p + e_p) * dt
            p[1] += c / v_n * (q_n + e_n) * dt
        read = [p[0] + rng.normal(0.0, 300.0), p[1] + rng.normal(0.0, 300.0)]
        if drift is not None and t >= drift[1]:
            read["pn".index(drift[0])] += drift[2] * (t - drift[1])
        fc.update(t, t, dt, dt, read[0], read[1], y)
        trip = fc.verdict()
        if trip is not None:
            return Trip(t, *trip)
        held = hold is not None and hold[0] <= t < hold[1]
        q = (0.0, 0.0) if held else (q_amp[0] * math.cos(w * t), q_amp[1] * math.cos(w * t))
        sent.append(q)
        fc.push_flows(*q, held)
    return None


def test_a_plant_that_follows_eq_1_never_trips_it() -> None:
    params = _params()
    fc = _guard(params)
    assert _synthetic(fc, params) is None
    assert fc.evaluations > 200
    assert fc.peak_ratio < 0.2, fc.terms
    assert abs(fc.phi) < 10.0  # N/s: what the loop feeds is what the chambers show


@pytest.mark.parametrize(("chamber", "rate"), [("p", 6e4), ("p", -6e4), ("n", 6e4), ("n", -6e4)])
def test_a_drifting_reading_trips_it_within_two_periods(chamber: str, rate: float) -> None:
    params = _params()
    fc = _guard(params)
    trip = _synthetic(fc, params, drift=(chamber, 1.0, rate))
    assert trip is not None
    period = project_config().excitation.period_s
    assert 1.0 < trip.t <= 1.0 + 2.0 * period + 0.02, trip
    assert trip.why.startswith("sensor:"), trip.why
    # a chamber that reads as losing gas beyond the leak limit may be leaking: said, coded
    assert trip.code in (None, "leak_or_sensor"), trip
    assert (trip.code == "leak_or_sensor") == ("loses gas as a leak of" in trip.why)
    up = "P" if (chamber == "p") == (rate > 0) else "N"
    assert f"the {up} reading drifting up" in trip.why


def test_a_hold_of_the_valves_is_not_judged_and_a_drift_after_it_is() -> None:
    """A stall of the loop (the valves held): nothing is judged from the periods that hold
    it, nor from the two after it (the loops catch up); a drift after that still trips."""
    params = _params()
    period = project_config().excitation.period_s
    fc = _guard(params)
    hold = (1.0, 1.12)
    # a drift that would trip at once, hidden by the hold's blank-out until it settles
    trip = _synthetic(fc, params, drift=("p", 1.0, 6e4), hold=hold)
    assert trip is not None and trip.why.startswith("sensor:")
    assert hold[1] + 3.0 * period <= trip.t <= hold[1] + 4.0 * period + 0.02, trip
    fc = _guard(params)
    assert _synthetic(fc, params, hold=hold) is None  # and no trip without one


def test_a_slow_drift_within_the_allowance_does_not() -> None:
    params = _params()
    fc = _guard(params)
    assert _synthetic(fc, params, drift=("p", 0.5, 2.0e3)) is None
    assert fc.peak_ratio < 0.5


@pytest.mark.parametrize(
    ("chamber", "y", "beyond"), [("n", 0.008, 3.0), ("p", 0.008, 5.0), ("p", -0.02, 5.0)]
)
def test_a_leak_at_the_limit_is_allowed_and_one_beyond_it_is_not(
    chamber: str, y: float, beyond: float
) -> None:
    """Off centre the gas's heat exchange may differ most between the chambers, and the
    guard gives a one-chamber rate that share of the common one (``allowance``): a leak
    must exceed the limit further there before it trips."""
    params = _params()
    i = "pn".index(chamber)

    def leak(q: float) -> Callable[[float, float, float], tuple[float, float]]:
        return lambda t, q_p, q_n: (-q, 0.0) if i == 0 else (0.0, -q)

    fc = _guard(params)
    assert _synthetic(fc, params, y=y, extra_kg_s=leak(1.0 * L_MIN)) is None
    assert 0.2 < fc.peak_ratio < 1.0  # the leak term carries it
    fc = _guard(params)
    trip = _synthetic(fc, params, y=y, extra_kg_s=leak(beyond * L_MIN))
    assert trip is not None and trip.code == "leak_or_sensor", trip  # a leak, or a drift
    assert f"or {chamber.upper()} leaking: it loses gas as a leak of" in trip.why, trip.why
    lost = float(trip.why.split("as a leak of ")[1].split(" l/min")[0])
    assert 0.5 * beyond <= lost <= 1.5 * beyond, (lost, beyond)  # the loss it names


def test_a_valve_off_its_table_is_a_model_fault_not_a_sensor_fault() -> None:
    """Valve P gives 80 % of its table's flow 10 ms late and 6 l/min short: the chambers
    answer the sine differently, so the trip says the model, not a sensor."""
    params = _params()
    fc = _guard(params)
    hist: list[float] = []

    def off(t: float, q_p: float, q_n: float) -> tuple[float, float]:
        hist.append(q_p)
        late = hist[-11] if len(hist) > 10 else 0.0
        return 0.8 * late - q_p - 6.0 * L_MIN, 0.0

    trip = _synthetic(fc, params, extra_kg_s=off)
    assert trip is not None and trip.code == "model_invalid", trip
    assert trip.why.startswith("model invalid:"), trip.why


# --------------------------------------------------------------- calibrated
NULL_KG_S = (3.0e-5, -2.0e-5)
"""True flows of the valves at their tables' zero-flow command (into P, out of N) that the
tables do not know: about half the datasheet's 1-σ null-flow uncertainty."""
DATASHEET_NULL_KG_S = 6.5e-5
"""The datasheet's null-flow uncertainty (``plant_adapter.sim.mismatch``)."""


def _datasheet() -> ActuatorParams:
    """The reference bench as a datasheet describes its valves' null flows."""
    p = _params()
    return replace(
        p,
        valve_p=replace(p.valve_p, null_flow_uncertainty_kg_s=DATASHEET_NULL_KG_S),
        valve_n=replace(p.valve_n, null_flow_uncertainty_kg_s=DATASHEET_NULL_KG_S),
    )


def _calibrated(sigma_kg_s: float = 4.0e-6) -> CheckConfig:
    """The check's settings with the leak baseline a calibration measures on that plant:
    an apparent leak *out of* each chamber (``apply_calibration``), so minus the inflows."""
    cfg = project_config()
    py = replace(
        cfg.pycnometer,
        leak_baseline_kg_s=(-NULL_KG_S[0], -NULL_KG_S[1]),
        leak_baseline_sigma_kg_s=sigma_kg_s,
    )
    return cfg.with_(pycnometer=py)


def _null(t: float, q_p: float, q_n: float) -> tuple[float, float]:
    return NULL_KG_S


def test_a_calibration_baseline_explains_the_valves_null_flows() -> None:
    """Uncalibrated the null flows are unexplained rates ``k r T/V_i · q0_i`` (eq. 1), let
    through by the datasheet's null-flow term; against the baseline they are explained, and
    its σ alone (not scaled by the tables' or the volumes' uncertainty) makes that term."""
    params = _datasheet()
    y = 0.008
    v_p, v_n = params.cylinder.volumes(y)
    krt, s = params.gas.krt, params.cylinder.piston_area_m2
    fc = _guard(params)
    assert fc.m.baseline_kg_s is None
    assert _synthetic(fc, params, y=y, extra_kg_s=_null) is None
    assert fc.rates[0] == pytest.approx(krt / v_p * NULL_KG_S[0], rel=0.05)  # ≈ +11.6 kPa/s
    assert fc.rates[1] == pytest.approx(krt / v_n * NULL_KG_S[1], rel=0.05)  # ≈ −13.9 kPa/s
    uncalibrated = fc.terms["null_flow"]
    assert uncalibrated > 1000.0  # N/s: 4 σ of 6.5e-5 kg/s per valve

    fc = _guard(params, _calibrated(4.0e-6))
    assert fc.m.baseline_kg_s == (-NULL_KG_S[0], -NULL_KG_S[1])
    assert _synthetic(fc, params, y=y, extra_kg_s=_null) is None
    assert max(abs(r) for r in fc.rates) < 1.0e3  # Pa/s: explained
    assert abs(fc.phi) < 10.0 and fc.peak_ratio < 0.1
    n = project_config().guards.consistency_sigma
    v_p, v_n = fc.m.volumes(fc._y)  # noqa: SLF001 - the guard's last ŷ (clamped)
    expected = s * n * 4.0e-6 * math.hypot(krt / v_p, krt / v_n)
    assert fc.terms["null_flow"] == pytest.approx(expected, rel=1e-9)
    assert fc.terms["null_flow"] < 0.1 * uncalibrated


@pytest.mark.parametrize(("chamber", "rate"), [("p", 8e4), ("p", -8e4), ("n", 8e4), ("n", -8e4)])
def test_a_drift_the_datasheet_allowance_hides_trips_it_once_calibrated(
    chamber: str, rate: float
) -> None:
    """The same plant and drift: the datasheet's null flows hide it, the baseline does not."""
    params = _datasheet()
    drift = (chamber, 1.0, rate)
    fc = _guard(params)
    assert _synthetic(fc, params, drift=drift, extra_kg_s=_null) is None
    assert fc.peak_ratio < 0.5
    fc = _guard(params, _calibrated())
    trip = _synthetic(fc, params, drift=drift, extra_kg_s=_null)
    assert trip is not None and trip.code in (None, "leak_or_sensor"), trip
    assert trip.why.startswith("sensor:"), trip
    period = project_config().excitation.period_s
    assert 1.0 < trip.t <= 1.0 + 2.0 * period + 0.02, trip


def test_the_guard_is_off_without_enforcement() -> None:
    params = _params()
    cfg = project_config()
    for off in ({"enforce": False}, {"consistency": False}):
        assert flow_consistency(params, cfg.with_(guards=replace(cfg.guards, **off))) is None


# --------------------------------------------------------------- closed loop
class DriftLink(SimLink):
    """A :class:`SimLink` whose published reading of one chamber drifts (the plant's own
    controller keeps sound sensing); it records the true force at every pressure sample."""

    def __init__(
        self,
        config: PlantConfig,
        y0: float,
        seed: int,
        description: Mapping[str, Any] | None = None,
        drift: tuple[str, float, float] | None = None,
        settings: LinkSettings | None = None,
    ) -> None:
        super().__init__(config, y0=y0, seed=seed, description=description, settings=settings)
        self.drift = drift
        self.y0 = y0
        self.truth: list[tuple[float, float, float]] = []
        """(t, true force, true |y − y0|) at each pressure sample."""

    def next_event(self, timeout_s: float) -> Event | None:
        ev = super().next_event(timeout_s)
        if isinstance(ev, PressureSample):
            pl = self.plant
            force = self.config.cylinder.piston_area_m2 * float(pl.p_p[0] - pl.p_n[0])
            self.truth.append((ev.t, force, abs(self.true_y - self.y0)))
            d = self.drift
            if d is not None and ev.t >= d[1]:
                off = d[2] * (ev.t - d[1])
                ev = replace(ev, p_p=ev.p_p + off) if d[0] == "p" else replace(ev, p_n=ev.p_n + off)
        return ev


def _check(link: SimLink) -> tuple[CheckReport, StandstillCheck]:
    seen: list[StandstillCheck] = []
    rep = run_check(link, project_config(), "homing", "fc", on_step=lambda c: seen.append(c))
    assert seen
    return rep, seen[-1]


@pytest.mark.slow
@pytest.mark.parametrize(("chamber", "rate"), [("p", 2e4), ("p", -2e4), ("n", 2e4), ("n", -2e4)])
def test_a_sensor_drifting_under_the_loop_ends_the_check_before_the_true_force_moves(
    chamber: str, rate: float
) -> None:
    """20 kPa/s from 0.3 s on the reference bench at +8 mm: the measured force stays at F0,
    the true one walks off at ≈ 144 N/s; the guard ends the check and releases at once,
    with the true force still well inside the margin and the piston where it was."""
    link = DriftLink(reference_bench(), 0.008, seed=12, drift=(chamber, 0.3, rate))
    rep, chk = _check(link)
    assert rep.outcome is Outcome.ABORTED and rep.reason.startswith("sensor:"), rep.reason
    assert rep.offset_m is None and rep.restore == {"kind": "immediate", "completed": False}
    t_end = rep.duration_s
    assert t_end < 0.95, t_end  # ≤ 0.65 s after the onset
    f_on = next(f for t, f, _ in link.truth if t >= 0.3)
    moved = max(abs(f - f_on) for t, f, _ in link.truth if t <= t_end + 0.01)
    assert rep.margin_n is not None and moved < 0.7 * rep.margin_n, (moved, rep.margin_n)
    assert max(d for _, _, d in link.truth) == 0.0  # stiction held it
    assert chk.consistency is not None and chk.consistency.peak_ratio > 1.0


@pytest.mark.slow
def test_a_slowly_drifting_sensor_within_the_allowance_leaves_the_check_ok() -> None:
    link = DriftLink(reference_bench(), 0.008, seed=12, drift=("p", 0.0, 1.0e3))
    rep, chk = _check(link)
    assert rep.outcome is Outcome.OK, rep.reason
    assert chk.consistency is not None and chk.consistency.peak_ratio < 0.5


def _healthy_plants(n: int, seed: int) -> list[tuple[str, PlantConfig, dict[str, object], float]]:
    """Seeded healthy plants: the reference families described exactly, and plants drawn
    around their datasheet descriptions (valves ±3 %, dead volumes ±10 %, sensors, thermal
    mismatch); each with a leak of up to 1 l/min (the limit) in one chamber, at a position
    uniform over ±95 % of the stroke."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        fam = ("reference", "c63", "c80")[i % 3]
        side = "p" if rng.random() < 0.5 else "n"
        leaks = LeakConfig(**{f"fitting_{side}_l_min": float(rng.uniform(0.0, 1.0))})
        if i % 2:
            nominal = FAMILIES[fam].config()
            cfg, desc = nominal.with_changes(leaks=leaks), describe(nominal)
        else:
            mp = draw_plant(fam, int(rng.integers(1 << 30)), DEFAULT_MISMATCH, leaks=leaks)
            cfg, desc = mp.config, dict(mp.description)
        h = cfg.cylinder.half_stroke_m
        out.append((fam, cfg, desc, float(rng.uniform(-0.95 * h, 0.95 * h))))
    return out


@pytest.mark.slow
def test_fifty_healthy_checks_never_trip_it() -> None:
    """The Monte-Carlo of the guard's false aborts: none, and a margin (the largest
    |φ|/allowance on a check) well below 1."""
    peaks = []
    for k, (fam, cfg, desc, y0) in enumerate(_healthy_plants(50, seed=20260)):
        link = DriftLink(cfg, y0, seed=1000 + k, description=desc)
        rep, chk = _check(link)
        assert "that the measured force does not show" not in rep.reason, (fam, y0, rep.reason)
        assert chk.consistency is not None and chk.consistency.evaluations > 20
        peaks.append(chk.consistency.peak_ratio)
    assert max(peaks) < 0.8, sorted(peaks)[-5:]
