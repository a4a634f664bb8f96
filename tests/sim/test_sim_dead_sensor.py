"""The plant controller's hand-back on a dead pressure sensor (its own, shared with the
service): ``plant_adapter/sim/controller.py``, "dead sensor".

Its pressure loops cannot run on a frozen or NaN reading (frozen: they chase it into an
end stop; NaN: a NaN command), so the controller stops them and vents both chambers
open loop through exhaust openings proportional to their volumes. Each case runs the
controller against the simulated plant itself (seeded, 1 ms samples) and judges it by the
plant's truth: the piston stays put (≤ 5 µm), the force goes from its value at the
fallback towards zero without a step, and the chambers end vented.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import pytest

from plant_adapter.sim.adapter_core import SimActuator
from plant_adapter.sim.config import PlantConfig, reference_bench
from plant_adapter.sim.controller import Mode, PlantController, rest_pressures
from plant_adapter.sim.faults import FaultyPlant, SensorFault, inject
from plant_adapter.sim.plant import SimulatedPlant
from service.core.types import Phase

from .test_sim_handback import drive_to

MM = 1e-3
DT = 1e-3
BOUND_M = 5e-6
PE = 1.013e5


@dataclass
class Run:
    """A hand-back by the plant's controller on a plant whose sensor fails."""

    ctl: PlantController
    plant: SimulatedPlant
    y0: float
    f_fallback: float
    """True force when the controller went open loop, N."""
    t_fallback: float
    f_min: float
    f_max: float
    """True force range from the fallback on, N."""
    max_dy: float
    """Largest true |y − y0| over the run, m."""


def hand_back(
    y0: float,
    fault: SensorFault,
    p0: tuple[float, float] = (2.6e5, 2.45e5),
    cfg: PlantConfig | None = None,
    seconds: float = 1.5,
    seed: int = 7,
) -> Run:
    """The plant at rest at ``y0`` with the chambers at ``p0``; the controller (vented
    rest) hands back from its readings at t = 0 and runs for ``seconds``."""
    cfg = cfg or reference_bench()
    inner = SimulatedPlant(cfg, y0=y0, seed=seed, p_p0=p0[0], p_n0=p0[1])
    plant = FaultyPlant(inner, [fault])
    ctl = PlantController(cfg, y0, "vent", (PE, PE), 2.0)
    pp, pn = plant.measure_pressures()
    ctl.hand_back(0.0, float(pp[0]), float(pn[0]))
    f_fb = t_fb = math.nan
    f_min, f_max, max_dy = math.inf, -math.inf, 0.0
    for k in range(round(seconds / DT)):
        t = k * DT
        pp, pn = plant.measure_pressures()
        u = ctl.update(t, DT, float(pp[0]), float(pn[0]))
        assert u is not None and math.isfinite(u[0]) and math.isfinite(u[1]), u
        plant.set_valves(*u)
        plant.advance(DT)
        f = float(inner.force_n[0])
        if ctl.open_loop or ctl.handback_ended is not None:
            if math.isnan(f_fb):
                f_fb, t_fb = f, t
            f_min, f_max = min(f_min, f), max(f_max, f)
        max_dy = max(max_dy, abs(float(inner.y[0]) - y0))
    return Run(ctl, inner, y0, f_fb, t_fb, f_min, f_max, max_dy)


FAULTS = {
    "frozen P": SensorFault(start_s=0.05, chamber="p", mode="freeze"),
    "NaN P": SensorFault(start_s=0.05, chamber="p", mode="nan"),
    "frozen N": SensorFault(start_s=0.05, chamber="n", mode="freeze"),
    "NaN from the start": SensorFault(start_s=0.0, chamber="both", mode="nan"),
    "P saturated at 2 bar": SensorFault(start_s=0.0, chamber="p", mode="saturate", value=2.0e5),
}


@pytest.mark.parametrize("y0", [8 * MM, -20 * MM, 22 * MM], ids=["+8mm", "-20mm", "+22mm"])
@pytest.mark.parametrize("name", list(FAULTS))
def test_a_dead_sensor_hands_back_by_a_proportional_vent(name: str, y0: float) -> None:
    fault = FAULTS[name]
    run = hand_back(y0, fault)
    ctl = run.ctl
    chamber = "N" if fault.chamber == "n" else "P"
    assert ctl.open_loop and ctl.open_loop_reason.startswith(f"{chamber} sensor"), ctl
    # NaN is seen at its first sample; a frozen (or clipped) reading after a few equal ones.
    assert ctl.frozen_repeats == 7
    delay = run.t_fallback - fault.start_s
    assert 0.0 <= delay <= (0.0015 if fault.mode == "nan" else 0.012), delay
    # The plant's truth: no motion at all (the piston stays stuck), no force step (the
    # force stays between its value at the fallback and zero, up to the wall heat the
    # two chambers take up at different rates: ≤ 15 N at the stroke's ends).
    assert run.max_dy <= BOUND_M, f"moved {run.max_dy * 1e6:.1f} µm"
    assert run.max_dy == 0.0
    tol = 15.0 if abs(y0) > 10 * MM else 3.0
    assert min(run.f_fallback, 0.0) - tol <= run.f_min, (run.f_fallback, run.f_min)
    assert run.f_max <= max(run.f_fallback, 0.0) + tol, (run.f_fallback, run.f_max)
    assert max(abs(run.f_min), abs(run.f_max)) < reference_bench().static_friction_min_n
    # Vented: the hand-back ends with the plain venting command, both chambers at exhaust.
    assert ctl.mode is Mode.VENT and ctl.handback_ended is not None
    assert ctl.handback_ended - run.t_fallback == pytest.approx(ctl.fallback_vent_s, abs=DT)
    assert abs(float(run.plant.p_p[0]) - PE) < 1.5e3
    assert abs(float(run.plant.p_n[0]) - PE) < 1.5e3


def test_the_vent_openings_are_proportional_to_the_volumes() -> None:
    """At +8 mm V_P/V_N = 1.81: P (the larger) at full exhaust, N opened 1/1.81 as far
    (normalised openings δ − s, δ the underlap); both supply edges closed."""
    cfg = reference_bench()
    ctl = PlantController(cfg, 8 * MM, "vent", (PE, PE), 2.0)
    u_p, u_n = ctl.fallback_vent_command
    v_p, v_n = cfg.cylinder.volumes(8 * MM)
    d = ctl._vm[0].underlap  # noqa: SLF001 - the catalogue valve's underlap
    s_p, s_n = (u_p - 5.0) / 5.0, (u_n - 5.0) / 5.0
    assert s_p == -1.0
    assert (d - s_n) / (d - s_p) == pytest.approx(v_n / v_p, rel=1e-12)
    assert s_n < -d
    assert 0.2 < ctl.fallback_vent_s < 0.6  # twice the isothermal venting time from supply


def test_equal_vents_would_move_the_piston() -> None:
    """Why not the plain venting command: at −20 mm (V_N/V_P = 2.9) the N chamber empties
    last, and the force it leaves breaks the piston away (the plant's truth)."""
    cfg = reference_bench()
    plant = SimulatedPlant(cfg, y0=-20 * MM, seed=7, p_p0=2.45e5, p_n0=2.45e5)
    plant.set_valves(2.0, 2.0)
    for _ in range(1000):
        plant.advance(DT)
    assert abs(float(plant.y[0]) + 20 * MM) > 1 * MM


def test_a_live_sensor_is_never_taken_for_dead() -> None:
    """10 s of a pressurised rest held by the loops on live, noisy readings: the monitor
    stays quiet (a live reading repeats with probability ≈ 1.4 %; 7 in a row ≈ 1e-13)."""
    cfg = reference_bench()
    plant = SimulatedPlant(cfg, y0=8 * MM, seed=3, p_p0=3.0e5, p_n0=3.0e5)
    ctl = PlantController(cfg, 8 * MM, "hold", (3.0e5, 3.0e5), 2.0)
    ctl.hold(3.0e5, 3.0e5)
    for k in range(10_000):
        pp, pn = plant.measure_pressures()
        u = ctl.update(k * DT, DT, float(pp[0]), float(pn[0]))
        assert u is not None
        plant.set_valves(*u)
        plant.advance(DT)
    assert ctl.sensor_faults == (None, None) and not ctl.open_loop
    assert abs(float(plant.force_n[0])) < 5.0 and float(plant.y[0]) == 8 * MM


def test_a_noise_free_frozen_sensor_is_told_by_the_loops_own_flows() -> None:
    """Without noise a steady reading repeats: frozen is then a reading that does not move
    while the loops' commanded flows should have moved it by ``frozen_move_pa``."""
    cfg = reference_bench(sensors__pressure_noise_sigma_pa=0.0)
    fault = SensorFault(start_s=0.05, chamber="p", mode="freeze")
    run = hand_back(8 * MM, fault, p0=(4.0e5, 3.85e5), cfg=cfg)
    assert run.ctl.frozen_repeats is None
    assert run.ctl.open_loop_reason.startswith("P sensor frozen"), run.ctl.open_loop_reason
    assert run.max_dy == 0.0
    assert run.ctl.mode is Mode.VENT


def test_a_weight_on_a_dead_sensor_is_held_open_loop() -> None:
    """A 500 N weight carried at a pressurised rest (F0 = +500 N): venting would drop it,
    so the controller puts each valve at its catalogue zero-flow spool for the pressure it
    held. With valves that match their catalogue the force stays within 3 N of F0 for 3 s
    (best effort only: a valve's null offset moves that equilibrium)."""
    cfg = reference_bench(external_force_n=-500.0)
    rest = rest_pressures(cfg, 500.0, 3.0e5)
    ctl = PlantController(cfg, 20 * MM, "hold", rest, 2.0)
    assert not ctl.vent_is_safe
    u0 = ctl.rest_command()
    inner = SimulatedPlant(cfg, y0=20 * MM, seed=3, p_p0=rest[0], p_n0=rest[1],
                           u_p0=u0[0], u_n0=u0[1])  # fmt: skip
    plant = FaultyPlant(inner, [SensorFault(start_s=0.2, chamber="p", mode="nan")])
    ctl.hold(*rest)
    f_dev = 0.0
    for k in range(3000):
        pp, pn = plant.measure_pressures()
        u = ctl.update(k * DT, DT, float(pp[0]), float(pn[0]))
        assert u is not None and math.isfinite(u[0]) and math.isfinite(u[1])
        plant.set_valves(*u)
        plant.advance(DT)
        f_dev = max(f_dev, abs(float(inner.force_n[0]) - 500.0))
    assert ctl.open_loop and ctl.mode is Mode.HOLD
    assert ctl.fallback_vent_command != (float(inner.u_p[0]), float(inner.u_n[0]))
    assert f_dev < 3.0 and float(inner.y[0]) == 20 * MM


def test_a_dead_sensor_in_the_deadline_hold_after_the_service_died() -> None:
    """Through the adapter: a real check runs to mid-excitation, the service dies and the P
    sensor goes NaN at once. The deadline hold goes open loop at its first sample (the
    proportional vent), the silence rule's hand-back carries on with it, the plant rests
    vented; no NaN command ever reaches the valves."""
    link, _check, _f0 = drive_to(8 * MM, Phase.EXCITE, 0.3)
    core: SimActuator = link.core
    y0 = link.true_y
    faulty = inject(core, [SensorFault(start_s=link.t, chamber="p", mode="nan")])
    max_dy = 0.0
    saw_open_hold = False
    while core.controller.handback_ended is None or link.t < core.controller.handback_ended + 1:
        link.next_event(0.1)
        max_dy = max(max_dy, abs(float(faulty.inner.y[0]) - y0))
        ctl = core.controller
        saw_open_hold |= ctl.mode is Mode.HOLD and ctl.open_loop
        assert link.t < 5.0, "the hand-back never ended"
    assert saw_open_hold and core.counters["holds"] == 1 and core.counters["handbacks"] == 1
    assert core.released_reasons == ["no command for 0.5 s"]
    assert core.controller.open_loop_reason == "P sensor not finite"
    assert max_dy == 0.0
    assert abs(float(faulty.inner.p_p[0]) - PE) < 1.5e3
    assert abs(float(faulty.inner.p_n[0]) - PE) < 1.5e3
