"""Simulated plant: conservation laws, heat exchange, friction, end stops, stability, sensors."""

from __future__ import annotations

import math

import numpy as np
import pytest

from plant_adapter.sim.config import PlantConfig, reference_bench
from plant_adapter.sim.plant import SimulatedPlant, real_time_factor, thermal_time_constant_s

PE = 1.013e5
S = 7.238e-3
TW = 293.15


def sealed(h: float = 20.0, **changes: float) -> PlantConfig:
    """Reference bench with perfectly closed valve centres (no leakage) and wall heat h."""
    return reference_bench().with_changes(
        valve_p__centre_leakage_l_min_anr=0.0,
        valve_n__centre_leakage_l_min_anr=0.0,
        gas__heat_transfer_w_m2k=h,
        **changes,
    )


def vented(**changes: float) -> SimulatedPlant:
    """A plant at rest, both chambers at exhaust pressure and held vented (u = 0 V)."""
    cfg = reference_bench().with_changes(**changes) if changes else reference_bench()
    return SimulatedPlant(cfg, y0=0.0, u_p0=0.0, u_n0=0.0, seed=3)


# ------------------------------------------------------------ initial state
def test_initial_state_is_vented_at_wall_temperature() -> None:
    plant = SimulatedPlant(reference_bench(), y0=-0.01)
    assert plant.t == 0.0 and plant.y[0] == -0.01 and plant.v[0] == 0.0 and plant.stuck[0]
    assert plant.p_p[0] == PE and plant.p_n[0] == PE
    np.testing.assert_allclose([plant.T_p[0], plant.T_n[0]], TW, rtol=1e-14)
    vp = S * 0.025 + 2e-5 - S * 0.01
    assert plant.volume_p[0] == pytest.approx(vp, rel=1e-14)
    assert plant.m_p[0] == pytest.approx(PE * vp / (287.0 * TW), rel=1e-14)
    assert plant.force_n[0] == 0.0
    with pytest.raises(ValueError):
        SimulatedPlant(reference_bench(), y0=0.03)


# ------------------------------------------------------------- conservation
def test_sealed_chamber_conserves_mass() -> None:
    plant = SimulatedPlant(sealed(), y0=0.0, p_p0=3e5, p_n0=3e5)
    m_p, m_n = plant.m_p[0], plant.m_n[0]
    ys = []
    for i in range(10):
        plant.set_external_force(900.0 if i % 2 == 0 else -900.0)
        plant.advance(0.05)
        ys.append(plant.y[0])
    assert max(ys) - min(ys) > 1e-3  # the piston really moved
    assert plant.m_p[0] == m_p and plant.m_n[0] == m_n  # exactly


def test_sealed_adiabatic_compression_keeps_p_v_gamma() -> None:
    plant = SimulatedPlant(sealed(h=0.0), y0=0.0, p_p0=2e5, p_n0=2e5)
    g = 1.4
    inv_p = plant.p_p[0] * plant.volume_p[0] ** g
    inv_n = plant.p_n[0] * plant.volume_n[0] ** g
    tv_p = plant.T_p[0] * plant.volume_p[0] ** (g - 1)
    plant.set_external_force(1500.0)
    y_max = 0.0
    for _ in range(40):
        plant.advance(2.5e-3)
        y_max = max(y_max, plant.y[0])
        assert plant.p_p[0] * plant.volume_p[0] ** g == pytest.approx(inv_p, rel=1e-12)
        assert plant.p_n[0] * plant.volume_n[0] ** g == pytest.approx(inv_n, rel=1e-12)
        assert plant.T_p[0] * plant.volume_p[0] ** (g - 1) == pytest.approx(tv_p, rel=1e-12)
    assert y_max > 3e-3  # a sizeable compression of N
    assert plant.T_n[0] > TW + 5.0 and plant.T_p[0] < TW - 5.0


def test_adiabatic_filling_obeys_the_energy_balance() -> None:
    """Filling a rigid adiabatic chamber: m_f·T_f − m_i·T_i = γ·T_s·(m_f − m_i)."""
    cfg = sealed(h=0.0, gas__supply_temperature_k=303.15)
    plant = SimulatedPlant(cfg, y0=0.0, u_p0=10.0, u_n0=10.0)  # equal chambers: no force
    m_i, t_i = plant.m_p[0], plant.T_p[0]
    plant.advance(0.03)
    assert plant.stuck[0] and plant.y[0] == 0.0
    m_f, t_f = plant.m_p[0], plant.T_p[0]
    assert plant.p_p[0] > 4e5
    assert m_f * t_f - m_i * t_i == pytest.approx(1.4 * 303.15 * (m_f - m_i), rel=1e-9)
    assert t_f > 340.0  # filling heats the gas well above the supply temperature


def test_heat_relaxation_time_constant_at_mid_stroke() -> None:
    cfg = sealed(h=20.0)
    plant = SimulatedPlant(cfg, y0=5e-4, p_p0=3e5, p_n0=3e5)
    plant.set_external_force(-400.0)  # compress P, then let go
    plant.advance(0.02)
    plant.set_external_force(0.0)
    while not plant.stuck[0]:
        plant.advance(1e-3)
    y_rest = plant.y[0]
    assert abs(y_rest) < 2e-3  # at mid-stroke
    t, temp = [], []
    for _ in range(200):
        plant.advance(0.01)
        assert plant.stuck[0] and plant.y[0] == y_rest  # the piston stays put while it cools
        t.append(plant.t)
        temp.append(plant.T_p[0])
    dt0 = temp[0] - TW
    assert dt0 > 1.0  # the compression heated the gas
    tau = -1.0 / np.polyfit(np.array(t), np.log(np.array(temp) - TW), 1)[0]
    assert 0.5 < tau < 2.0
    area = cfg.cylinder.wall_area_m2(plant.volume_p[0])
    expected = plant.m_p[0] * cfg.gas.cv / (cfg.gas.heat_transfer_w_m2k * area)
    assert tau == pytest.approx(expected, rel=0.01)
    assert thermal_time_constant_s(cfg, 0.0, 3e5) == pytest.approx(1.0, abs=0.05)
    assert temp[-1] - TW < 0.2 * dt0


# ------------------------------------------------------------------ friction
def test_stiction_holds_below_the_breakaway_force() -> None:
    plant = vented()
    y0 = plant.y[0]
    for f in (50.0, 100.0, 149.0, -149.9):
        plant.set_external_force(f)
        plant.advance(0.2)
        assert plant.y[0] == y0 and plant.v[0] == 0.0 and plant.stuck[0]


def test_pneumatic_force_below_breakaway_does_not_move_the_piston() -> None:
    dp = 140.0 / S
    plant = SimulatedPlant(sealed(), y0=0.004, p_p0=3e5 + dp, p_n0=3e5)
    plant.advance(0.5)
    assert plant.force_n[0] == pytest.approx(S * (plant.p_p[0] - plant.p_n[0]))
    assert plant.y[0] == 0.004 and plant.stuck[0]
    moving = SimulatedPlant(sealed(), y0=0.004, p_p0=3e5 + 160.0 / S, p_n0=3e5)
    moving.advance(0.05)
    assert moving.y[0] > 0.004


def test_breakaway_above_the_static_force_slides() -> None:
    plant = vented()
    plant.set_external_force(152.0)
    plant.advance(0.05)
    assert plant.y[0] > 1e-4 and plant.v[0] > 0.0 and not plant.stuck[0]


def test_sliding_friction_is_tustin() -> None:
    """Quasi-steady sliding against a large viscous load: F_dry = F_c + (F_s − F_c)·e^(−v/v_s)."""
    plant = vented(cylinder__viscous_n_s_per_m=6000.0, friction__stribeck_m_s=0.02)
    plant.set_external_force(-280.0)
    plant.advance(0.03)  # M/b ≈ 1 ms: steady
    v, f_pneu = plant.v[0], plant.force_n[0]
    f_dry = -(-280.0 + f_pneu - 6000.0 * v)  # M·a ≈ 0
    assert v < -0.005
    assert f_dry == pytest.approx(100.0 + 50.0 * math.exp(-abs(v) / 0.02), abs=0.5)


def test_piston_resticks_and_stays() -> None:
    plant = vented()
    plant.set_external_force(300.0)
    plant.advance(0.01)
    assert not plant.stuck[0]
    plant.set_external_force(60.0)  # below F_s: it decelerates and sticks
    plant.advance(0.1)
    assert plant.stuck[0] and plant.v[0] == 0.0
    y_stop = plant.y[0]
    assert 1e-4 < y_stop < 0.02
    plant.advance(0.3)
    assert plant.y[0] == y_stop


def test_end_stops_are_inelastic_and_never_passed() -> None:
    plant = vented()
    plant.set_external_force(3000.0)
    peak = 0.0
    for _ in range(100):
        plant.advance(1e-3)
        peak = max(peak, plant.y[0])
    assert peak == 0.025 and plant.y[0] == 0.025 and plant.v[0] == 0.0
    plant.set_external_force(-100.0)  # pulling away below F_s: stays at the stop
    plant.advance(0.05)
    assert plant.y[0] == 0.025
    plant.set_external_force(-3000.0)
    plant.advance(0.2)
    assert plant.y[0] == -0.025 and plant.v[0] == 0.0


# ----------------------------------------------------------------- stability
def _vent_trace(dt: float, step: float) -> np.ndarray:
    cfg = reference_bench().with_changes(integration_dt_s=dt)
    # P at its smallest volume (dead volume only), vented through the fully open
    # exhaust edge; N pressurised holds the piston against the stop.
    plant = SimulatedPlant(cfg, y0=-0.025, p_p0=3e5, p_n0=4e5, u_p0=0.0, u_n0=5.0)
    out = []
    for _ in range(round(0.2 / step)):
        plant.advance(step)
        out.append(plant.p_p[0])
        assert plant.y[0] == -0.025
    return np.array(out)


def test_vented_stiff_chamber_is_stable() -> None:
    ref = _vent_trace(1e-5, 1e-3)
    for dt in (1e-4, 1e-3):  # default, and ten times coarser
        tr = _vent_trace(dt, 1e-3)
        assert np.all(np.isfinite(tr))
        assert np.all(np.diff(tr) <= 1e-6)  # monotone: no oscillation
        assert tr.min() > PE - 1.0  # no undershoot below the exhaust pressure
        assert abs(tr[-1] - PE) < 50.0
        assert np.max(np.abs(tr - ref)) < (5e-3 if dt == 1e-4 else 4e-2) * 3e5
    coarse = _vent_trace(1e-2, 1e-2)  # even 10 ms steps stay bounded and settle
    assert np.all(np.isfinite(coarse)) and coarse.min() > PE - 1.0 and abs(coarse[-1] - PE) < 100.0


def test_default_substep_is_accurate_for_a_held_piston() -> None:
    """A check-like excitation about 3 bar: the default substep is within 100 Pa of 10 µs steps."""

    def run(dt: float) -> np.ndarray:
        cfg = reference_bench().with_changes(
            integration_dt_s=dt, friction__static_n=1e5, friction__coulomb_n=1e5
        )
        plant = SimulatedPlant(cfg, y0=-0.01, p_p0=3e5, p_n0=3e5, u_p0=4.85, u_n0=4.85)
        out = []
        for i in range(500):
            u = 4.85 + 0.3 * math.sin(2 * math.pi * 3 * i * 1e-3)
            plant.set_valves(u, u)
            plant.advance(1e-3)
            out.append((plant.p_p[0], plant.p_n[0]))
        return np.array(out)

    ref, default = run(1e-5), run(reference_bench().integration_dt_s)
    assert np.ptp(ref[:, 0]) > 3e4
    assert np.max(np.abs(default - ref)) < 100.0


# ------------------------------------------------------------------- sensors
def test_pressure_noise_sigma_offset_and_quantisation() -> None:
    cfg = reference_bench().with_changes(sensors__offset_p_pa=500.0, sensors__offset_n_pa=-300.0)
    plant = SimulatedPlant(cfg, n=4000, y0=0.0, u_p0=0.0, u_n0=0.0, seed=11)
    pp, pn = plant.measure_pressures()
    lsb = cfg.sensors.pressure_lsb_pa
    assert lsb == pytest.approx(1e6 / 65535)
    sigma = math.sqrt(300.0**2 + lsb**2 / 12)
    for x, off in ((pp, 500.0), (pn, -300.0)):
        assert np.std(x) == pytest.approx(sigma, rel=0.05)
        assert abs(np.mean(x) - (PE + off)) < 4 * sigma / math.sqrt(x.size)
        np.testing.assert_allclose(x / lsb, np.round(x / lsb), atol=1e-6)
    assert abs(np.corrcoef(pp, pn)[0, 1]) < 0.06  # independent sensors


def test_noiseless_pressure_is_quantised_and_clipped() -> None:
    cfg = sealed().with_changes(sensors__pressure_noise_sigma_pa=0.0, sensors__offset_p_pa=5e3)
    plant = SimulatedPlant(cfg, y0=0.0, p_p0=9.99e5, p_n0=3.3333e5)
    pp, pn = plant.measure_pressures()
    assert pp[0] == 1e6  # clipped to the range
    lsb = cfg.sensors.pressure_lsb_pa
    assert abs(pn[0] - 3.3333e5) <= lsb / 2 and pn[0] != 3.3333e5
    assert pn[0] / lsb == pytest.approx(round(pn[0] / lsb), abs=1e-9)


def test_incremental_position_sensor() -> None:
    cfg = reference_bench().with_changes(sensors__incremental_offset_m=0.004)
    plant = SimulatedPlant(cfg, y0=0.0123456789)
    value = plant.measure_position()[0]
    assert abs(value - (0.0123456789 - 0.004)) <= 0.5e-6 + 1e-15
    assert value / 1e-6 == pytest.approx(round(value / 1e-6), abs=1e-6)
    assert value + 0.004 == pytest.approx(plant.y[0], abs=0.5e-6)


def test_absolute_position_sensor_bias_and_drift() -> None:
    cfg = reference_bench().with_changes(
        sensors__position_kind="absolute",
        sensors__absolute_bias_m=1e-4,
        sensors__absolute_drift_m_per_s=1e-5,
    )
    plant = SimulatedPlant(cfg, y0=-0.01, u_p0=0.0, u_n0=0.0)
    assert plant.measure_position()[0] == pytest.approx(-0.01 + 1e-4, abs=0.5e-6)
    plant.advance(2.0)
    assert plant.y[0] == -0.01
    assert plant.measure_position()[0] == pytest.approx(-0.01 + 1e-4 + 2e-5, abs=0.5e-6)


def test_seeded_runs_are_deterministic() -> None:
    def run(seed: int) -> list[float]:
        plant = SimulatedPlant(reference_bench(), y0=0.002, seed=seed)
        out = []
        for i in range(200):
            plant.set_valves(5.0 + 0.5 * math.sin(0.05 * i), 5.0 - 0.5 * math.sin(0.05 * i))
            plant.advance(1e-3)
            pp, pn = plant.measure_pressures()
            out += [pp[0], pn[0], plant.measure_position()[0]]
        return out

    assert run(7) == run(7)
    assert run(7) != run(8)


# ------------------------------------------------------------ vectorisation
def test_vectorised_runs_match_single_runs() -> None:
    cfg = reference_bench()
    y0 = np.array([-0.01, 0.0, 0.015])
    many = SimulatedPlant(cfg, n=3, y0=y0, seed=5)
    singles = [SimulatedPlant(cfg, y0=float(y), seed=5) for y in y0]
    forced = SimulatedPlant(cfg, n=1, y0=0.0, seed=5, vectorised=True)
    for i in range(300):
        u = 5.0 + np.array([2.0, -1.5, 0.7]) * math.sin(0.03 * i)
        many.set_valves(u, 10.0 - u)
        many.set_external_force(np.array([0.0, 50.0, -50.0]))
        for k, pl in enumerate(singles):
            pl.set_valves(float(u[k]), float(10.0 - u[k]))
            pl.set_external_force([0.0, 50.0, -50.0][k])
        forced.set_valves(float(u[1]), float(10.0 - u[1]))
        forced.set_external_force(50.0)
        for pl in (many, forced, *singles):
            pl.advance(1e-3)
    for name in ("y", "v", "p_p", "p_n", "m_p", "m_n", "T_p", "T_n"):
        single = np.array([getattr(pl, name)[0] for pl in singles])
        np.testing.assert_allclose(getattr(many, name), single, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(getattr(forced, name), single[1:2], rtol=1e-9, atol=1e-12)
    assert np.ptp(many.y) > 1e-3  # the runs did move, differently
    np.testing.assert_array_equal(many.stuck, [pl.stuck[0] for pl in singles])


def test_valve_commands_are_clamped_and_counted_per_run() -> None:
    plant = SimulatedPlant(reference_bench(), n=2)
    plant.set_valves(np.array([12.0, 5.0]), np.array([5.0, 5.0]))
    plant.set_valves(np.array([-1.0, 5.0]), np.array([11.0, 5.0]))
    plant.set_valves(np.array([5.0, 10.0]), np.array([0.0, 10.5]))
    np.testing.assert_array_equal(plant.clamp_count, [2, 1])
    np.testing.assert_array_equal(plant.u_n, [0.0, 10.0])
    one = SimulatedPlant(reference_bench())
    one.set_valves(10.5, 5.0)
    one.set_valves(5.0, 5.0)
    assert one.clamp_count[0] == 1 and one.u_p[0] == 5.0
    one.set_valves(-3.0, 4.0)
    assert one.clamp_count[0] == 2 and one.u_p[0] == 0.0
    with pytest.raises(ValueError):
        one.set_valves(float("nan"), 5.0)


def test_advance_splits_into_substeps_and_keeps_time() -> None:
    a = SimulatedPlant(reference_bench(), y0=0.0)
    b = SimulatedPlant(reference_bench(), y0=0.0)
    a.set_valves(7.0, 3.0)
    b.set_valves(7.0, 3.0)
    a.advance(0.01)
    for _ in range(20):
        b.advance(5e-4)
    assert a.t == pytest.approx(0.01) and b.t == pytest.approx(0.01)
    np.testing.assert_allclose(a.p_p, b.p_p, rtol=1e-12)
    a.advance(0.0)
    with pytest.raises(ValueError):
        a.advance(-1e-3)


def test_real_time_factor_is_measured() -> None:
    assert real_time_factor(reference_bench(), n=1, seconds=0.2) > 1.0
