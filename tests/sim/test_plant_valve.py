"""Simulated plant: ISO 6358 edges, valve model, spool, characterisation and description."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg

from plant_adapter.sim._ops import VECTOR
from plant_adapter.sim.characterise import (
    characterise_valve,
    default_p_grid,
    default_u_grid,
    describe,
)
from plant_adapter.sim.config import PlantConfig, ValveConfig, reference_bench
from plant_adapter.sim.plant import SimulatedPlant
from plant_adapter.sim.valve import (
    RHO0_ANR,
    T0_ANR,
    ValvePhysics,
    bidirectional_mass_flow,
    blocked_port_leakage,
    edge_flow_into,
    iso6358_mass_flow,
    kg_s_to_l_min_anr,
    l_min_anr_to_kg_s,
    spool_transition,
)
from service.core.params import actuator_from_description

C, B, BL = 2.7e-8, 0.3, 0.99
PS, PE, TS = 7.0e5, 1.013e5, 293.15


def _q(p_up: float, p_dn: float, t_up: float = T0_ANR) -> float:
    return float(iso6358_mass_flow(p_up, p_dn, t_up, C, B, BL)[()])


# ---------------------------------------------------------------- ISO 6358 edge
def test_choked_flow_value() -> None:
    expected = C * RHO0_ANR * 5e5
    for ratio in (0.0, 0.1, 0.2, 0.3):
        assert _q(5e5, ratio * 5e5) == pytest.approx(expected, rel=1e-12)
    # temperature correction √(T0/T_up)
    assert _q(5e5, 1e5, 330.0) == pytest.approx(expected * math.sqrt(T0_ANR / 330.0), rel=1e-12)


def test_subsonic_formula() -> None:
    r = 0.6
    x = (r - B) / (1 - B)
    assert _q(5e5, r * 5e5) == pytest.approx(C * RHO0_ANR * 5e5 * math.sqrt(1 - x * x), rel=1e-12)


def test_branches_join_continuously() -> None:
    p_up = 6e5
    for r0 in (B, BL):
        below, above = _q(p_up, (r0 - 1e-10) * p_up), _q(p_up, (r0 + 1e-10) * p_up)
        assert abs(above - below) <= 1e-7 * below
    # laminar branch: linear in Δp, zero at Δp = 0, finite slope
    q1, q2 = _q(p_up, p_up - 100.0), _q(p_up, p_up - 200.0)
    assert q2 == pytest.approx(2 * q1, rel=1e-12)
    assert _q(p_up, p_up) == 0.0
    x_lam = (BL - B) / (1 - B)
    k_lam = math.sqrt(1 - x_lam**2) / (1 - BL)
    assert q1 / 100.0 == pytest.approx(C * RHO0_ANR * k_lam, rel=1e-12)


def test_flow_monotone_in_downstream_pressure_and_zero_for_reverse() -> None:
    p_dn = np.linspace(0.5e5, 6e5, 400)
    q = iso6358_mass_flow(6e5, p_dn, T0_ANR, C, B, BL)
    assert np.all(np.diff(q) <= 0)
    assert float(iso6358_mass_flow(3e5, 4e5, T0_ANR, C, B, BL)[()]) == 0.0


def test_bidirectional_is_antisymmetric() -> None:
    pa = np.array([2e5, 5e5, 7e5, 3e5])
    pb = np.array([6e5, 1e5, 6.99e5, 3e5])
    fwd = bidirectional_mass_flow(pa, 300.0, pb, 300.0, C, B, BL)
    rev = bidirectional_mass_flow(pb, 300.0, pa, 300.0, C, B, BL)
    np.testing.assert_allclose(fwd, -rev, rtol=1e-14, atol=0)
    assert fwd[0] < 0 < fwd[1] and fwd[3] == 0.0
    # the upstream temperature is used
    q_hot = bidirectional_mass_flow(1e5, 300.0, 5e5, 400.0, C, B, BL)
    assert float(q_hot[()]) == pytest.approx(-C * RHO0_ANR * 5e5 * math.sqrt(T0_ANR / 400.0))


@pytest.mark.parametrize("p_c", [1.2e5, 3.0e5, 6.0e5, 6.95e5, 7.1e5, 9.0e5])
def test_edge_slope_matches_finite_difference(p_c: float) -> None:
    xl = (BL - B) / (1 - B)
    kl = math.sqrt(1 - xl * xl) / (1 - BL)
    k0 = RHO0_ANR * math.sqrt(T0_ANR)

    def q(p: float) -> tuple[float, float]:
        qq, dq, _ = edge_flow_into(
            VECTOR, PS, TS, np.array([p]), np.array([300.0]), np.array([C]), B, BL, xl, kl, k0
        )
        return float(qq[0]), float(dq[0])

    h = 1e-3 * p_c * 1e-3
    numeric = (q(p_c + h)[0] - q(p_c - h)[0]) / (2 * h)
    assert q(p_c)[1] == pytest.approx(numeric, rel=1e-5)
    assert q(p_c)[1] <= 0.0


def test_anr_conversion() -> None:
    assert l_min_anr_to_kg_s(60.0) == pytest.approx(RHO0_ANR * 1e-3)
    assert kg_s_to_l_min_anr(l_min_anr_to_kg_s(700.0)) == pytest.approx(700.0)


# -------------------------------------------------------------- valve, leakage
def test_nominal_flow_is_about_700_l_min_anr() -> None:
    model = ValvePhysics.from_config(ValveConfig())
    q = float(model.steady_flow_into(10.0, 6e5, PS, PE, TS))
    assert kg_s_to_l_min_anr(q) == pytest.approx(700.0, rel=0.15)
    assert kg_s_to_l_min_anr(q) == pytest.approx(686.5, abs=1.0)
    # and out of the chamber through the exhaust edge at full opening, 7 → 6 bar
    q_out = float(model.steady_flow_into(0.0, 7e5, PS, 6e5, TS))
    assert q_out == pytest.approx(-q, rel=1e-12)


def test_centre_leakage_is_10_l_min_anr() -> None:
    cfg = ValveConfig()
    model = ValvePhysics.from_config(cfg)
    # blocked port: the chamber pressure where the net flow at neutral vanishes
    lo, hi = PE, PS
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        if float(model.steady_flow_into(5.0, mid, PS, PE, T0_ANR)) > 0:
            lo = mid
        else:
            hi = mid
    c_s, c_e = model.conductances(VECTOR, np.array([0.0]))
    assert float(c_s[0]) == pytest.approx(float(c_e[0]), rel=1e-12)
    p_star, q_leak = blocked_port_leakage(float(c_s[0]), PS, PE, B, BL)
    assert p_star == pytest.approx(mid, rel=1e-6)
    assert kg_s_to_l_min_anr(q_leak) == pytest.approx(10.0, rel=1e-6)
    assert 0.005 < model.underlap < 0.02  # ~0.06 V of underlap
    # the centre is closed without leakage
    closed = ValvePhysics.from_config(ValveConfig(centre_leakage_l_min_anr=0.0))
    assert float(closed.steady_flow_into(5.0, 3e5, PS, PE, TS)) == 0.0


def test_leakage_fills_a_vented_chamber_at_the_expected_rate() -> None:
    cfg = reference_bench()
    plant = SimulatedPlant(cfg, y0=0.0)  # vented, valves at neutral
    plant.advance(1e-3)
    model = ValvePhysics.from_config(cfg.valve_p)
    q_in = float(model.steady_flow_into(5.0, PE, PS, PE, TS))
    rate = cfg.gas.gamma * cfg.gas.r * TS * q_in / cfg.cylinder.v_p0
    assert (plant.p_p[0] - PE) / 1e-3 == pytest.approx(rate, rel=0.02)
    assert rate == pytest.approx(1.5e5, rel=0.1)


def test_gain_errors_scale_the_edge_flow_by_the_stated_factor() -> None:
    nominal = ValvePhysics.from_config(ValveConfig())

    def q(v: ValveConfig, u: float, p: float) -> float:
        return float(ValvePhysics.from_config(v).steady_flow_into(u, p, PS, PE, TS))

    q_sup = float(nominal.steady_flow_into(10.0, 4e5, PS, PE, TS))
    q_exh = float(nominal.steady_flow_into(0.0, 4e5, PS, PE, TS))
    sup, exh = ValveConfig(gain_error_supply=0.03), ValveConfig(gain_error_exhaust=-0.02)
    assert q(sup, 10.0, 4e5) == pytest.approx(1.03 * q_sup, rel=1e-12)
    assert q(sup, 0.0, 4e5) == pytest.approx(q_exh, rel=1e-12)
    assert q(exh, 0.0, 4e5) == pytest.approx(0.98 * q_exh, rel=1e-12)
    both = ValveConfig().with_gain_error(0.03)
    assert q(both, 10.0, 4e5) == pytest.approx(1.03 * q_sup, rel=1e-12)
    assert q(both, 0.0, 4e5) == pytest.approx(1.03 * q_exh, rel=1e-12)
    combined = ValveConfig(gain_error=0.02, gain_error_supply=0.01)
    assert q(combined, 10.0, 4e5) == pytest.approx(1.02 * 1.01 * q_sup, rel=1e-12)
    assert both.nominal() == ValveConfig()


def test_gain_error_reaches_the_plant() -> None:
    """A +3 % valve fills its chamber 3 % faster (same state, first millisecond)."""
    rates = []
    for g in (0.0, 0.03):
        cfg = reference_bench().with_valve_gain_errors(p=g, n=g)
        plant = SimulatedPlant(cfg, y0=0.0, u_p0=10.0, u_n0=10.0)
        plant.advance(2e-4)
        rates.append(plant.m_p[0] - plant.config.cylinder.v_p0 * PE / (287.0 * 293.15))
    assert rates[1] / rates[0] == pytest.approx(1.03, rel=2e-3)


# ------------------------------------------------------------------------ spool
@pytest.mark.parametrize("zeta", [0.7, 1.0, 1.6])
def test_spool_transition_is_the_exact_discretisation(zeta: float) -> None:
    f, h = 100.0, 3e-4
    w = 2 * math.pi * f
    a = np.array([[0.0, 1.0, 0.0], [-(w**2), -2 * zeta * w, w**2], [0.0, 0.0, 0.0]])
    e = scipy.linalg.expm(a * h)
    f11, f12, f21, f22, g1, g2 = spool_transition(f, zeta, h)
    np.testing.assert_allclose([f11, f12, g1], e[0], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose([f21, f22, g2], e[1], rtol=1e-9, atol=1e-9)


def test_spool_step_response_overshoot_and_settling() -> None:
    f11, f12, f21, f22, g1, g2 = spool_transition(100.0, 0.7, 1e-5)
    s, w, trace = 0.0, 0.0, []
    for _ in range(5000):
        s, w = f11 * s + f12 * w + g1, f21 * s + f22 * w + g2
        trace.append(s)
    overshoot = max(trace) - 1.0
    assert overshoot == pytest.approx(math.exp(-0.7 * math.pi / math.sqrt(1 - 0.49)), rel=1e-3)
    assert abs(trace[-1] - 1.0) < 1e-9  # 50 ms


def test_plant_spool_follows_the_command() -> None:
    plant = SimulatedPlant(reference_bench(), y0=0.0)
    plant.set_valves(7.5, 2.5)
    plant.advance(0.05)
    assert plant.spool_p[0] == pytest.approx(0.5, abs=1e-6)
    assert plant.spool_n[0] == pytest.approx(-0.5, abs=1e-6)


# ------------------------------------------------------ characterisation table
def test_default_grids() -> None:
    u = default_u_grid(ValveConfig())
    assert 80 <= u.size <= 100 and u[0] == 0.0 and u[-1] == 10.0 and 5.0 in u
    assert np.all(np.diff(u) > 0)
    assert np.max(np.diff(u[(u >= 4.0) & (u <= 6.0)])) <= 0.05 + 1e-12
    assert np.max(np.diff(u[(u >= 4.8) & (u <= 5.2)])) <= 0.01 + 1e-12  # the underlap
    p = default_p_grid(PE, PS)
    assert 35 <= p.size <= 45 and p[0] == PE and p[-1] == PS and np.all(np.diff(p) > 0)


def test_table_is_monotone_signed_and_matches_the_steady_flow() -> None:
    table = characterise_valve(ValveConfig(), PS, PE, TS)
    u, p, q = (np.asarray(table[k]) for k in ("u_v", "p_pa", "qm_kg_s"))
    assert q.shape == (u.size, p.size)
    assert np.all(np.diff(q, axis=0) >= 0)  # more command, more inflow
    assert np.all(q[u > 5.1] >= 0) and np.all(q[u < 4.9] <= 0)
    # at p_e nothing leaves, at p_s nothing enters
    assert np.all(q[:, 0] >= 0) and np.all(q[:, -1] <= 0)
    model = ValvePhysics.from_config(ValveConfig())
    steady = model.steady_flow_into(u[:, None], p[None, :], PS, PE, TS)
    np.testing.assert_allclose(q, steady, rtol=1e-9, atol=1e-12)


def test_bench_waits_for_the_spool() -> None:
    """Reading the flow before the spool settles measures less: the dynamics are simulated."""
    early = characterise_valve(
        ValveConfig(), PS, PE, TS, [5.0, 10.0], [2e5, 3e5], settle_s=1e-3, average_s=1e-3
    )
    late = characterise_valve(ValveConfig(), PS, PE, TS, [5.0, 10.0], [2e5, 3e5])
    assert early["qm_kg_s"][1][0] < 0.9 * late["qm_kg_s"][1][0]


def test_description_is_accepted_and_states_the_nominal_plant() -> None:
    true = reference_bench().with_changes(
        cylinder__dead_volume_p_m3=2.2e-5,
        valve_p__gain_error=0.03,
        valve_n__gain_error_exhaust=-0.02,
        gas__supply_temperature_k=303.15,
    )
    nominal = reference_bench()
    d = describe(true, nominal)
    params = actuator_from_description(d)
    assert params.protocol == 1 and params.aid == true.aid
    assert params.cylinder.dead_volume_p_m3 == 2.0e-5
    assert params.cylinder.static_friction_min_n == 120.0
    assert params.gas.polytropic_k == 1.2 and params.gas.supply_temperature_k == 293.15
    assert params.position_sensor.kind == "incremental"
    assert params.position_sensor.resolution_m == 1e-6
    assert params.supply_pressure_pa == PS and params.exhaust_pressure_pa == PE
    # gain errors never reach the table: it is the nominal valve's (the exact description
    # of the nominal plant adds only its quality fields: it states that it is exact)
    exact = describe(nominal)["valves"]["p"]
    assert d["valves"]["p"] == {k: exact[k] for k in d["valves"]["p"]}
    assert exact["flow_uncertainty_rel"] == 0.0 and "flow_uncertainty_rel" not in d["valves"]["p"]
    own = describe(true.with_changes(gas__supply_temperature_k=293.15))
    assert own["valves"]["p"]["table"] == d["valves"]["p"]["table"]
    assert own["cylinder"]["dead_volume_p_m3"] == 2.2e-5
    # a characterisation at another supply temperature measures another table
    hot = describe(true)["valves"]["p"]["table"]["qm_kg_s"]
    assert hot[-1][0] == pytest.approx(
        d["valves"]["p"]["table"]["qm_kg_s"][-1][0] * math.sqrt(293.15 / 303.15), rel=1e-9
    )
    t = d["valves"]["p"]["table"]
    i, j = t["u_v"].index(10.0), len(t["p_pa"]) - 1
    assert t["qm_kg_s"][i][j] == 0.0  # no inflow at supply pressure


def test_description_follows_the_sensor_and_rate() -> None:
    cfg = PlantConfig(aid="rig_2", sample_rate_hz=2000.0).with_changes(
        sensors__position_kind="absolute", sensors__position_resolution_m=5e-7
    )
    params = actuator_from_description(describe(cfg))
    assert params.aid == "rig_2" and params.sample_rate_hz == 2000.0
    assert params.position_sensor.kind == "absolute" and params.position_sensor.resolution_m == 5e-7
