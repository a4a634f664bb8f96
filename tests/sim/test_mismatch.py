"""The simulator that does not know the answer: plants drawn around their descriptions, the
new physics (valve instances, leaks, sensor span and drift, gas start), and honest quality
declarations."""

from __future__ import annotations

import math

import numpy as np
import pytest

from plant_adapter.sim.characterise import describe
from plant_adapter.sim.config import LeakConfig, ValveConfig, reference_bench
from plant_adapter.sim.fleet import PlantFleet
from plant_adapter.sim.mismatch import (
    FAMILIES,
    ValveType,
    datasheet_description,
    draw_plant,
    measure_flow_quality,
)
from plant_adapter.sim.plant import SimulatedPlant
from plant_adapter.sim.valve import ValvePhysics, kg_s_to_l_min_anr
from service.core.params import actuator_from_description


@pytest.mark.parametrize("family", sorted(FAMILIES))
def test_a_drawn_plant_is_described_as_an_integrator_would(family: str) -> None:
    mp = draw_plant(family, 11)
    again = draw_plant(family, 11)
    assert again.config == mp.config and again.description == mp.description  # seeded
    params = actuator_from_description(mp.description)
    fam = FAMILIES[family]
    cyl = mp.config.cylinder
    # the description declares the family's dead volumes; the truth is within ±10 %
    assert params.cylinder.dead_volume_p_m3 == fam.dead_volume_p_m3
    assert abs(cyl.dead_volume_p_m3 / fam.dead_volume_p_m3 - 1.0) <= 0.10
    assert cyl.dead_volume_p_m3 != fam.dead_volume_p_m3
    # the valves are instances, the tables those of other instances
    assert mp.config.valve_p != mp.config.valve_p.nominal()
    own = describe(mp.config, own_valves=True)["valves"]["p"]["table"]["qm_kg_s"]
    told = mp.description["valves"]["p"]["table"]["qm_kg_s"]
    assert not np.allclose(own, told)
    # the description states its quality, and the supply temperature it believes
    assert params.valve_p.flow_uncertainty_rel > 0 and params.cylinder.dead_volume_uncertainty_rel
    assert params.gas.supply_temperature_k == 293.15
    assert 290.0 <= mp.config.gas.supply_temperature_k <= 303.0
    assert 10.0 <= mp.config.gas.heat_transfer_w_m2k <= 40.0
    assert 300.0 <= mp.config.sensors.pressure_noise_sigma_pa <= 500.0


def test_the_exact_description_claims_exactness_only_when_it_is_exact() -> None:
    exact = describe(reference_bench())
    assert exact["valves"]["p"]["flow_uncertainty_rel"] == 0.0
    assert exact["cylinder"]["dead_volume_uncertainty_rel"] == 0.0
    off = describe(reference_bench().with_valve_gain_errors(p=0.03))
    assert "flow_uncertainty_rel" not in off["valves"]["p"]  # the safe defaults apply
    assert actuator_from_description(off).valve_p.flow_uncertainty_rel == 0.03
    own = describe(reference_bench().with_valve_gain_errors(p=0.03), own_valves=True)
    assert own["valves"]["p"]["flow_uncertainty_rel"] == 0.0


def test_the_valve_types_declared_quality_covers_its_instances() -> None:
    """The declared σ(Q) = √(rel² + (a/(Q + a/κ))²) is at least what 30 pairs of instances
    measure at each flow amplitude, and the null flow's σ at least its RMS."""
    vt = ValveType()
    rms, null = measure_flow_quality(vt, pairs=30, seed=4)
    a, kn = vt.declared_flow_uncertainty_kg_s, vt.declared_flow_uncertainty_small_rel
    for q, measured in rms.items():
        declared = math.hypot(vt.declared_flow_uncertainty_rel, a / (q + a / kn))
        assert declared >= 0.85 * measured, (q, declared, measured)
        assert declared <= 3.0 * measured, (q, declared, measured)  # and not absurdly wide
    assert vt.declared_null_flow_uncertainty_kg_s >= null
    assert null > 1e-5  # a real spread: ≈ 3 l/min at 2 bar


def test_a_valve_instance_has_null_offset_gain_near_neutral_and_hysteresis() -> None:
    v = ValvePhysics.from_config(
        ValveConfig(null_offset_v=0.01, neutral_gain_error=0.1, hysteresis_v=0.02)
    )
    # the spool is at its geometric centre at u_neutral + null offset
    assert v.command_to_spool_scalar(5.01) == pytest.approx(0.0, abs=1e-12)
    # flow gain near neutral: +10 % at the centre, fading out beyond the band
    x = 0.001 / 5.0
    assert v.command_to_spool_scalar(5.01 + 0.001) == pytest.approx(1.1 * x, rel=1e-3)
    far = v.command_to_spool_scalar(9.0) - v.command_to_spool_scalar(8.0)
    assert far == pytest.approx(0.2, rel=1e-3)
    # hysteresis: the set point moves only when pushed beyond half the band
    s0 = v.play(0.01, 0.0)
    assert s0 == pytest.approx(0.01 - 0.002)
    assert v.play(0.0099, s0) == s0  # a small reversal leaves the spool where it was
    ideal = ValvePhysics.from_config(ValveConfig())
    assert ideal.play(0.3, 0.1) == 0.3


@pytest.mark.parametrize(
    ("leaks", "chamber"),
    [
        (LeakConfig(fitting_p_l_min=2.0), "p"),
        (LeakConfig(rod_n_l_min=2.0), "n"),
    ],
)
def test_a_leak_passes_its_stated_flow_at_its_reference_pressure(
    leaks: LeakConfig, chamber: str
) -> None:
    base = reference_bench(valve_p__centre_leakage_l_min_anr=0.0,
                           valve_n__centre_leakage_l_min_anr=0.0)  # fmt: skip
    masses = []
    for lk in (LeakConfig(), leaks):
        pl = SimulatedPlant(base.with_changes(leaks=lk), p_p0=2.0e5, p_n0=2.0e5)
        m0 = float(getattr(pl, f"m_{chamber}")[0])
        pl.advance(0.002)
        masses.append((m0 - float(getattr(pl, f"m_{chamber}")[0])) / 0.002)
    assert kg_s_to_l_min_anr(masses[1] - masses[0]) == pytest.approx(2.0, rel=0.05)


def test_a_piston_seal_leak_flows_from_the_higher_pressure() -> None:
    base = reference_bench(valve_p__centre_leakage_l_min_anr=0.0,
                           valve_n__centre_leakage_l_min_anr=0.0,
                           leaks__piston_l_min=3.0)  # fmt: skip
    pl = SimulatedPlant(base, p_p0=2.0e5, p_n0=1.0e5)
    mp, mn = float(pl.m_p[0]), float(pl.m_n[0])
    pl.advance(0.001)
    out_p = (mp - float(pl.m_p[0])) / 0.001
    in_n = (float(pl.m_n[0]) - mn) / 0.001
    assert kg_s_to_l_min_anr(out_p) == pytest.approx(3.0, rel=0.05)  # 1 bar difference
    assert in_n == pytest.approx(out_p, rel=1e-3)  # what leaves P reaches N


def test_pressure_sensors_have_span_offset_and_drift() -> None:
    cfg = reference_bench(sensors__pressure_noise_sigma_pa=0.0, sensors__span_error_p=0.01,
                          sensors__offset_drift_n_pa_s=100.0)  # fmt: skip
    pl = SimulatedPlant(cfg, p_p0=3.0e5, p_n0=3.0e5, u_p0=5.0, u_n0=5.0)
    pp, pn = pl.measure_pressures()
    assert float(pp[0]) == pytest.approx(3.03e5, abs=20.0)
    pl.advance(1.0)
    pp1, pn1 = pl.measure_pressures()
    drift = float(pn1[0]) - float(pl.p_n[0])
    assert drift == pytest.approx(100.0, abs=20.0)


def test_the_gas_may_start_away_from_the_wall() -> None:
    cfg = reference_bench(gas__initial_temperature_k=303.15)
    pl = SimulatedPlant(cfg)
    assert float(pl.T_p[0]) == pytest.approx(303.15)
    assert float(SimulatedPlant(reference_bench()).T_p[0]) == pytest.approx(293.15)


def test_the_fleet_refuses_what_its_kernel_does_not_model() -> None:
    with pytest.raises(ValueError, match="leaks"):
        PlantFleet([reference_bench(leaks__fitting_p_l_min=1.0)])
    with pytest.raises(ValueError, match="span"):
        PlantFleet([reference_bench(sensors__span_error_p=0.01)])
    # instance deviations of the valves it does model, as the scalar plant does
    cfg = reference_bench(valve_p__null_offset_v=0.01, valve_p__hysteresis_v=0.01)
    fleet = PlantFleet([cfg], seeds=[1])
    single = SimulatedPlant(cfg, seed=1)
    for k in range(200):
        u = 5.0 + 0.05 * math.sin(0.1 * k)
        fleet.set_valves_one(0, u, 5.0)
        single.set_valves(u, 5.0)
        fleet.advance(1e-3)
        single.advance(1e-3)
    assert float(fleet.p_p[0]) == pytest.approx(float(single.p_p[0]), rel=1e-9)


def test_a_datasheet_description_of_any_plant_is_off_by_its_stated_tolerance() -> None:
    cfg = reference_bench()
    desc = datasheet_description(cfg, 3)
    p = actuator_from_description(desc)
    ratio = p.cylinder.dead_volume_n_m3 / cfg.cylinder.dead_volume_n_m3
    assert ratio != 1.0 and abs(ratio - 1.0) <= 0.10
    assert p.cylinder.dead_volume_uncertainty_rel == pytest.approx(0.10 / math.sqrt(3.0))
