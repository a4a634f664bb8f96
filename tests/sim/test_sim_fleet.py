"""The vectorised fleet against the scalar plant: same physics, same trajectories, per-actuator
parameters; and the adapter core on a fleet slot behaves as on a one-run plant."""

from __future__ import annotations

import math

import numpy as np
import pytest

from plant_adapter.sim import fleet as fleet_mod
from plant_adapter.sim.adapter_core import LinkSettings, SimActuator, initial_state
from plant_adapter.sim.config import PlantConfig, reference_bench
from plant_adapter.sim.fleet import PlantFleet
from plant_adapter.sim.fleet_commands import apply_commands, apply_holds, compiled_valves
from plant_adapter.sim.plant import SimulatedPlant
from service.core.types import PositionSample, PressureSample, ValveCommand

STATES = ("y", "v", "p_p", "p_n", "m_p", "m_n", "T_p", "T_n", "spool_p", "spool_n")


def _configs() -> list[PlantConfig]:
    """Four actuators that differ in every kind of parameter."""
    base = reference_bench()
    return [
        base.with_changes(integration_dt_s=2e-4),
        base.with_changes(
            integration_dt_s=1e-4,
            valve_p__gain_error=0.03,
            valve_n__gain_error_exhaust=-0.02,
            cylinder__dead_volume_n_m3=2.2e-5,
            supply_pressure_pa=6.5e5,
            sensors__offset_p_pa=400.0,
            sensors__pressure_noise_sigma_pa=600.0,
        ),
        base.with_changes(
            integration_dt_s=5e-4,
            friction__static_n=90.0,
            friction__coulomb_n=60.0,
            gas__heat_transfer_w_m2k=35.0,
            gas__supply_temperature_k=303.15,
            valve_p__centre_leakage_l_min_anr=20.0,
            valve_n__spool_frequency_hz=80.0,
            external_force_n=-120.0,  # beyond this one's 90 N breakaway: it slides
        ),
        base.with_changes(
            integration_dt_s=2e-4,
            cylinder__moving_mass_kg=12.0,
            exhaust_pressure_pa=0.98e5,
            sensors__offset_n_pa=-250.0,
        ),
    ]


def test_fleet_follows_the_scalar_plants_to_rounding() -> None:
    cfgs = _configs()
    y0 = [-0.02, 0.0, 0.012, 0.02]
    seeds = [5, 6, 7, 8]
    fleet = PlantFleet(cfgs, y0=y0, seeds=seeds)
    singles = [SimulatedPlant(c, y0=y, seed=s) for c, y, s in zip(cfgs, y0, seeds, strict=True)]
    rng = np.random.default_rng(3)
    for pl in singles[:2]:
        pl.set_external_force(40.0)
    fleet.set_external_force_one(0, 40.0)
    fleet.set_external_force_one(1, 40.0)
    readings = []
    for tick in range(1500):
        for k, pl in enumerate(singles):
            # each actuator switches its valves at its own sub-tick instants
            cuts = np.sort(rng.uniform(0.0, 1e-3, rng.integers(0, 3)))
            t = 0.0
            for c in [*cuts, 1e-3]:
                u = 5.0 + (2.0 - k * 0.7) * math.sin(0.02 * tick + k) + rng.normal(0.0, 0.3)
                pl.set_valves(u, 10.0 - u)
                fleet.set_valves_one(k, u, 10.0 - u)
                pl.advance(c - t)
                fleet.record(k, c - t)
                t = c
        pp, pn = fleet.measure_pressures()
        for k, pl in enumerate(singles):
            sp, sn = pl.measure_pressures()
            readings.append((pp[k] - sp[0], pn[k] - sn[0]))
    for name in STATES:
        single = np.array([getattr(pl, name)[0] for pl in singles])
        np.testing.assert_allclose(getattr(fleet, name), single, rtol=1e-12, atol=1e-15)
    np.testing.assert_array_equal(fleet.stuck, [pl.stuck[0] for pl in singles])
    assert np.max(np.abs(readings)) == 0.0  # the same sensor model and noise streams
    np.testing.assert_allclose(fleet.t, 1.5, rtol=1e-12)
    # the runs really differ: the pistons moved, each its own way
    assert np.all(np.abs(fleet.y - np.array(y0)) > 1e-3)
    assert np.ptp(fleet.y - np.array(y0)) > 1e-3 and np.ptp(fleet.p_p) > 1e4


def test_bulk_scheduling_and_sensors_equal_the_per_actuator_ones() -> None:
    cfgs = _configs()
    a = PlantFleet(cfgs, y0=0.001, seeds=11)
    b = PlantFleet(cfgs, y0=0.001, seeds=11)
    idx = np.array([0, 2, 3], dtype=np.int64)
    for tick in range(200):
        u = 5.0 + 0.8 * math.sin(0.05 * tick)
        for k in range(4):
            a.set_valves_one(k, u, 10.0 - u)
            b.set_valves_one(k, u, 10.0 - u)
        t_end = (tick + 1) * 1e-3
        a.advance_all_to(t_end, idx)
        for k in idx.tolist():
            b.record(k, t_end - (b.t[k]))
        pa = a.measure_pressures(idx)
        pb = [b.measure_pressures_one(k) for k in idx.tolist()]
        np.testing.assert_array_equal(np.column_stack(pa), np.array(pb))
    np.testing.assert_array_equal(a.p_p, b.p_p)
    assert a.t[1] == 0.0 and a.p_p[1] == cfgs[1].exhaust_pressure_pa  # left alone


def test_uncompiled_kernel_gives_the_compiled_result() -> None:
    if not fleet_mod.HAVE_NUMBA:
        pytest.skip("numba missing: the kernel runs uncompiled anyway")
    cfgs = _configs()
    f = PlantFleet(cfgs, y0=-0.005, seeds=1, u_p0=7.0, u_n0=3.0)
    prm, st, zc = f._prm.copy(), f._st.copy(), f._zc.copy()
    for k in range(4):
        f.record(k, 7e-4)
        f.record(k, 3e-4)
    seg_n, seg = f._seg_n.copy(), f._seg.copy()
    fleet_mod._run_segments.py_func(prm, st, zc, seg_n, seg)  # type: ignore[attr-defined]
    f.flush()
    np.testing.assert_array_equal(st, f._st)
    assert not np.array_equal(st[:, 4], f._prm[:, 15])  # the chambers did fill


def test_adapter_core_on_a_fleet_slot_emits_what_it_does_on_a_scalar_plant() -> None:
    cfg = reference_bench().with_changes(external_force_n=-300.0)
    settings = LinkSettings(
        grant_delay_s=0.0,
        idle_mode="hold",
        idle_integration_dt_s=1e-3,
        active_integration_dt_s=2e-4,
    )
    p_p0, p_n0, u_p0, u_n0 = initial_state(cfg, settings, 0.015)
    fleet = PlantFleet(
        [cfg, reference_bench()], y0=[0.015, 0.0], seeds=[9, 1],
        p_p0=[p_p0, 1.013e5], p_n0=[p_n0, 1.013e5], u_p0=[u_p0, 5.0], u_n0=[u_n0, 5.0],
    )  # fmt: skip
    on_slot = SimActuator(cfg, y0=0.015, seed=9, settings=settings, plant=fleet.slot(0))
    scalar = SimActuator(cfg, y0=0.015, seed=9, settings=settings)
    streams: list[list[tuple[float, ...]]] = [[], []]
    for core, out in ((on_slot, streams[0]), (scalar, streams[1])):
        core.request_window("c", 5.0)
        t = 0.0
        while t < 1.2:
            core.advance_to(core.next_due())
            for ev in core.emit_due():
                if isinstance(ev, PressureSample):
                    out.append((ev.t, ev.p_p, ev.p_n))
                    if 0.05 < ev.t < 0.6 and not 0.3 < ev.t < 0.35:  # a 50 ms gap: hold
                        du = 0.2 * math.sin(2 * math.pi * 3 * ev.t)
                        cmd = ValveCommand(ev.t, ev.seq, u_p0 + du, u_n0 - du, 0.02)
                        core.submit(cmd, ev.t + 4e-4)
            t = core.t
    assert len(streams[0]) > 1000
    assert streams[0] == streams[1]
    for core in (on_slot, scalar):  # the deadline held, the silence handed back
        assert core.counters["holds"] == 2 and core.released_reasons == ["no command for 0.5 s"]
    acc = on_slot.accounts["c"]
    assert acc.late_ticks > 0 and acc.ticks > acc.late_ticks


def _bulk_tick(
    cores: list[SimActuator],
    fleet: PlantFleet,
    t_end: float,
    inbox: list[list[tuple[float, ValveCommand]]],
) -> tuple[int, int]:
    """One adapter tick through the compiled command path where it applies, the core's
    elsewhere (as PlantAdapter._apply_commands does): (bulk, through the core). What
    arrives after the tick is left in ``inbox`` for the next one."""
    act, start, state, cmds, items = [], [0], [], [], []
    through_core = 0
    for i, (core, got) in enumerate(zip(cores, inbox, strict=True)):
        h, d, held = core.command_horizon(), core.deadline, 0.0
        if d is None:  # held: fits if every command comes too late
            h, d, held = core.hold_horizon(), math.inf, 1.0
        if not got:
            continue
        if h > t_end + 1e-12:
            t_i = core.t
            got.sort(key=lambda x: max(x[0], t_i))
            cmds += [(max(at, t_i), c.t + c.valid_for_s, c.u_p, c.u_n) for at, c in got]
            act.append(i)
            start.append(len(cmds))
            state.append((h, d, held))
            items.append(got)
        else:
            through_core += 1
            for at, c in got:
                core.submit(c, at)
            got.clear()
    bulk = 0
    if act:
        limits = np.array([c.limits for c in cores])
        out = apply_commands(
            fleet, t_end, np.array(act), np.array(start), np.array(state), limits,
            np.array(cmds),
        )  # fmt: skip
        for i, got, (done, applied, clamped, late, d, last_t, taken) in zip(
            act, items, out.tolist(), strict=True
        ):
            if done:
                bulk += 1
                cores[i].commit_commands(int(applied), int(clamped), int(late), d, last_t)
                del got[: int(taken)]  # the rest waits for the next tick
            else:
                through_core += 1
                for at, cmd in got:
                    cores[i].submit(cmd, at)
                got.clear()
    return bulk, through_core


def test_compiled_commands_follow_the_core_bit_for_bit() -> None:
    """Commands applied in one compiled call per tick give the adapter core's samples, states
    and counters exactly: one or a burst of commands per tick (more segments than a flush
    holds), late ones, clamped ones, arrivals before the actuator's clock and after the
    tick (they wait for the next, as in the core's pending list), and a silence that lets
    the deadline fall due (hold, then the core again)."""
    cfgs = [c for c in _configs() if c.integration_dt_s == 2e-4][:2] + [reference_bench()]
    settings = LinkSettings(
        grant_delay_s=0.0, idle_integration_dt_s=1e-3, active_integration_dt_s=2e-4
    )
    y0 = [0.004, -0.012, 0.0]

    def build() -> tuple[PlantFleet, list[SimActuator]]:
        init = [initial_state(c, settings, y) for c, y in zip(cfgs, y0, strict=True)]
        fleet = PlantFleet(
            cfgs, y0=y0, seeds=[3, 4, 5], p_p0=[a[0] for a in init], p_n0=[a[1] for a in init],
            u_p0=[a[2] for a in init], u_n0=[a[3] for a in init],
        )  # fmt: skip
        cores = [
            SimActuator(c, y0=y, seed=s, settings=settings, plant=fleet.slot(i))
            for i, (c, y, s) in enumerate(zip(cfgs, y0, [3, 4, 5], strict=True))
        ]
        for k, core in enumerate(cores):
            core.request_window(f"c{k}", 30.0)
        return fleet, cores

    fa, ref = build()
    fb, bulk = build()
    assert compiled_valves(fb).all()
    rng = np.random.default_rng(17)
    pending: list[list[tuple[float, ValveCommand]]] = [[] for _ in cfgs]
    waiting: list[list[tuple[float, ValveCommand]]] = [[] for _ in cfgs]
    n_bulk = n_core = n_waited = 0
    for tick in range(1, 1300):
        t_end = tick * 1e-3
        for k in range(len(cfgs)):  # what has arrived by the end of the tick (or just after)
            got = [x for x in pending[k] if x[0] <= t_end + 3e-4]
            pending[k] = [x for x in pending[k] if x[0] > t_end + 3e-4]
            for at, c in got:
                ref[k].submit(c, at)
            n_waited += bool(waiting[k])
            waiting[k] += got
        b, c = _bulk_tick(bulk, fb, t_end, waiting)
        n_bulk, n_core = n_bulk + b, n_core + c
        for k, (a, b_) in enumerate(zip(ref, bulk, strict=True)):
            a.advance_to(t_end)
            b_.advance_to(t_end)
            ea, eb = a.emit_due(), b_.emit_due()
            assert ea == eb, (tick, k)
            for ev in ea:
                if not isinstance(ev, PressureSample) or 0.60 < ev.t < 0.63:
                    continue  # 30 ms without commands: the deadline falls due
                burst = 1 + int(rng.integers(0, 12)) if rng.random() < 0.03 else 1
                for _ in range(burst):
                    du = 0.4 * math.sin(2 * math.pi * 3 * ev.t) + rng.normal(0.0, 0.05)
                    u_p = 12.0 if rng.random() < 0.02 else cfgs[k].valve_p.u_neutral_v + du
                    valid = 5e-4 if rng.random() < 0.03 else 0.02  # some arrive too late
                    lat = rng.uniform(-2e-4, 2.6e-3)  # < 1 ms: before the clock; > 2: after
                    cmd = ValveCommand(ev.t, ev.seq, u_p, cfgs[k].valve_n.u_neutral_v - du, valid)
                    pending[k].append((ev.t + lat, cmd))
    np.testing.assert_array_equal(fa._st, fb._st)
    np.testing.assert_array_equal(fa._t, fb._t)
    np.testing.assert_array_equal(fa.u_p, fb.u_p)
    for a, b_ in zip(ref, bulk, strict=True):
        assert a.counters == b_.counters
        assert [x.summary() for x in a.accounts.values()] == [
            x.summary() for x in b_.accounts.values()
        ]
        assert a.counters["holds"] >= 1 and a.counters["late"] > 0 and a.counters["clamped"] > 0
    assert n_bulk > 0.9 * 3 * 1200 and n_core >= 3  # mostly compiled; the core after the holds
    assert n_waited > 100  # commands that arrived after their tick waited for the next


def _held_tick(
    cores: list[SimActuator], fleet: PlantFleet, t_end: float
) -> tuple[list[list[object]], int]:
    """The rest of an adapter tick: held actuators (SimActuator.hold_horizon) integrated and
    sampled in bulk and their loops in one compiled call, as PlantAdapter.step does; the
    others through their cores. Returns each actuator's events and how many were held."""
    events: list[list[object]] = [[] for _ in cores]
    held = [
        i
        for i, c in enumerate(cores)
        if c.next_pressure_t <= t_end + 1e-12 and c.hold_horizon() > t_end + 1e-12
    ]
    for i, core in enumerate(cores):
        if i not in held:
            core.advance_to(t_end)
            events[i] = list(core.emit_due())
    if held:
        idx = np.array(held, dtype=np.int64)
        fleet.advance_all_to(t_end, idx)
        pp, pn = fleet.measure_pressures(idx)
        params = np.array([cores[i].controller.hold_params() for i in held])
        inputs = np.array([cores[i].hold_inputs() for i in held])
        out = apply_holds(fleet, idx, np.column_stack((pp, pn)), params, inputs)
        for k, i in enumerate(held):
            cores[i].hold_commit(*out[k].tolist())
            seq, t_s, _ = cores[i].pressure_tick(float(pp[k]), float(pn[k]))
            events[i].append(PressureSample(t=t_s, seq=seq, p_p=float(pp[k]), p_n=float(pn[k])))
            y = cores[i].position_tick(t_end)
            if y is not None:
                kind = cores[i].config.sensors.position_kind
                events[i].append(PositionSample(t=t_end, kind=kind, value=y))
    return events, len(held)


def test_compiled_hold_loops_follow_the_core() -> None:
    """The controller's hold loops in one compiled call give the core's samples, states,
    integrals, valves and tracked excursions bit for bit: a pressurised rest under a weight,
    a check's hold after its commands come too late (counted in bulk), then stop (the
    silence, the hand-back through the core, the rest), and a vented rest beside them."""
    weight = reference_bench().with_changes(external_force_n=-300.0)
    cfgs = [weight, reference_bench(), reference_bench().with_changes(valve_p__gain_error=0.02)]
    y0 = [0.012, -0.015, 0.004]
    modes = ["hold", "vent", "vent"]

    def build() -> tuple[PlantFleet, list[SimActuator]]:
        sts = [
            LinkSettings(grant_delay_s=0.0, idle_mode=m, idle_integration_dt_s=1e-3,
                         active_integration_dt_s=2e-4)
            for m in modes
        ]  # fmt: skip
        init = [initial_state(c, s, y) for c, s, y in zip(cfgs, sts, y0, strict=True)]
        fleet = PlantFleet(
            cfgs, y0=y0, seeds=[7, 8, 9], p_p0=[a[0] for a in init], p_n0=[a[1] for a in init],
            u_p0=[a[2] for a in init], u_n0=[a[3] for a in init],
        )  # fmt: skip
        cores = [
            SimActuator(c, y0=y, seed=s, settings=st, plant=fleet.slot(i))
            for i, (c, y, s, st) in enumerate(zip(cfgs, y0, [7, 8, 9], sts, strict=True))
        ]
        cores[1].request_window("c1", 30.0)
        return fleet, cores

    fa, ref = build()
    fb, bulk = build()
    assert compiled_valves(fb).all()
    n_held = n_late = 0
    for tick in range(1, 1800):
        t_end = tick * 1e-3
        # commands until 0.3 s, then only late ones (counted, the hold goes on) until 0.5 s,
        # then silence: the hand-back
        inbox: list[list[tuple[float, ValveCommand]]] = [[], [], []]
        if 0.01 < t_end <= 0.5 and ref[1].granted:
            u0 = cfgs[1].valve_p.u_neutral_v
            du = 0.2 * math.sin(2 * math.pi * 3 * t_end)
            valid = 0.02 if t_end <= 0.3 else 5e-4
            at = ref[1].t + (3e-4 if t_end <= 0.3 else 7e-4)
            inbox[1] = [(at, ValveCommand(t_end - 1e-3, tick, u0 + du, u0 + du, valid))]
        for at, c in inbox[1]:
            ref[1].submit(c, at)
        n_late += bool(inbox[1]) and bulk[1].hold_horizon() > -math.inf
        _bulk_tick(bulk, fb, t_end, inbox)
        ea = []
        for core in ref:
            core.advance_to(t_end)
            ea.append(list(core.emit_due()))
        eb, h = _held_tick(bulk, fb, t_end)
        n_held += h
        assert ea == eb, tick
    np.testing.assert_array_equal(fa._st, fb._st)
    np.testing.assert_array_equal(fa.u_p, fb.u_p)
    np.testing.assert_array_equal(fa.u_n, fb.u_n)
    for a, b_ in zip(ref, bulk, strict=True):
        assert a.counters == b_.counters and a.mode is b_.mode
        assert a.controller.hold_state == b_.controller.hold_state
        assert [x.summary() for x in a.accounts.values()] == [
            x.summary() for x in b_.accounts.values()
        ]
    acc = bulk[1].accounts["c1"]
    assert bulk[1].counters["holds"] == 1 and acc.released_t is not None and acc.late_ticks > 400
    assert acc.local_max_abs_df_n > 0.0 and acc.handback_end_t is not None
    assert bulk[1].counters["late"] > 150 and n_late > 150  # held, with late commands, in bulk
    assert n_held > 1799 + 400  # the weighted rest all along, the check's hold for 0.48 s
