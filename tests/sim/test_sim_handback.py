"""The simulated adapter's own fallback is safe (PROTOCOL.md v1.1, "Safe hand-back").

A real check (``StandstillCheck`` with the project's preset) runs on the in-process
link and the "service" dies at a chosen phase: it stops sending anything, without a
release. The adapter holds the chambers at the deadline, hands them back to its
resting state after 0.5 s of silence, and the plant is integrated on: the true
piston must not move (≤ 5 µm) and the true force must stay within the bound of its
window-start value F0 (``static_friction_min_n − |F0 + load_n|``).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import pytest

from plant_adapter.sim.adapter_core import LinkSettings, SimActuator
from plant_adapter.sim.config import PlantConfig, reference_bench
from plant_adapter.sim.controller import Mode
from plant_adapter.sim.inprocess import SimLink
from service.core.check import StandstillCheck
from service.core.params import actuator_from_description
from service.core.presets import project_config
from service.core.types import Phase, PositionSample, PressureSample, ValveCommand, WindowState
from service.protocol import decode_window, encode_window
from service.runner import run_check

BOUND = 120.0  # the reference bench's static_friction_min_n
MM = 1e-3


@dataclass
class Killed:
    """What happened after the service died."""

    f0: float  # true force at the grant, N
    f_kill: float  # true force when the service died, N
    max_df: float  # max |F − F0| from the kill to the end, N
    max_dy: float  # max |y − y0| from the kill to the end, m
    max_df_hold: float  # max |F − F_deadline| while the adapter held (before the hand-back), N
    link: SimLink
    check: StandstillCheck


def drive_to(
    y0: float,
    phase: Phase,
    into_s: float,
    cfg: PlantConfig | None = None,
    settings: LinkSettings | None = None,
    seed: int = 4,
) -> tuple[SimLink, StandstillCheck, float]:
    """Run a check until ``into_s`` into ``phase``: (link, check, true F0 at the grant)."""
    link = SimLink(cfg or reference_bench(), y0=y0, seed=seed, settings=settings)
    params = actuator_from_description(link.describe())
    check = StandstillCheck(params, project_config(), "k", "homing")
    link.request_window("k", 20.0)
    while True:
        ev = link.next_event(0.1)
        if isinstance(ev, WindowState) and ev.granted:
            check.on_window(True, ev.load_n)
            break
        if isinstance(ev, PositionSample):
            check.on_position(ev)
    f0 = float(link.plant.force_n[0])
    t_phase: float | None = None
    while True:
        assert link.t < 20.0, f"phase {phase} not reached"
        ev = link.next_event(0.1)
        if isinstance(ev, PressureSample):
            cmd = check.on_pressure(ev)
            assert not check.finished, check.reason
            if check.phase is phase:
                t_phase = ev.t if t_phase is None else t_phase
                if ev.t - t_phase >= into_s:
                    return link, check, f0  # the service dies: nothing more is sent
            if cmd is not None:
                link.send_valves(cmd)
        elif isinstance(ev, PositionSample):
            check.on_position(ev)
        elif isinstance(ev, WindowState):
            check.on_window(ev.granted, ev.load_n)


def kill_at(
    y0: float,
    phase: Phase,
    into_s: float,
    cfg: PlantConfig | None = None,
    settings: LinkSettings | None = None,
    after_s: float = 1.0,
    seed: int = 4,
) -> Killed:
    """:func:`drive_to`, then the plant runs on until ``after_s`` past the end of the
    hand-back (and at least 1 s past its start)."""
    link, check, f0 = drive_to(y0, phase, into_s, cfg, settings, seed)
    core = link.core
    f_kill = float(link.plant.force_n[0])
    max_df = max_dy = max_hold = 0.0
    f_deadline: float | None = None
    while True:
        link.next_event(0.1)
        f = float(link.plant.force_n[0])
        max_df = max(max_df, abs(f - f0))
        max_dy = max(max_dy, abs(link.true_y - y0))
        if core.counters["holds"] and core.controller.handback_started is None:
            f_deadline = f if f_deadline is None else f_deadline
            max_hold = max(max_hold, abs(f - f_deadline))
        end = core.controller.handback_ended
        if end is not None and link.t > max(end + after_s, core.controller.handback_started + 1.0):
            break
        assert link.t < 30.0, "the hand-back never ended"
    return Killed(f0, f_kill, max_df, max_dy, max_hold, link, check)


PHASES = [
    (Phase.BASELINE, 0.05),
    (Phase.PRESSURISE, 0.1),
    (Phase.EXCITE, 0.4),
    (Phase.RESTORE, 0.05),
]


@pytest.mark.parametrize("y_mm", [-20.0, 0.0, 20.0])
@pytest.mark.parametrize(("phase", "into_s"), PHASES)
def test_service_killed_at_any_phase_the_piston_stays_put(
    y_mm: float, phase: Phase, into_s: float
) -> None:
    k = kill_at(y_mm * MM, phase, into_s)
    core = k.link.core
    assert core.released_reasons == ["no command for 0.5 s"]
    assert core.counters["holds"] == 1 and core.counters["handbacks"] == 1
    assert core.mode is Mode.VENT and not core.granted
    assert abs(k.f0) < 1.0  # the vented rest
    assert k.max_dy <= 5e-6
    assert k.max_df < BOUND
    # the hand-back itself adds little to what the service left (held, then ramped)
    assert k.max_df <= abs(k.f_kill - k.f0) + 15.0
    assert k.max_df_hold < 10.0  # from the deadline on: the hold against the leakage
    p_p, p_n = float(k.link.plant.p_p[0]), float(k.link.plant.p_n[0])
    assert abs(p_p - 1.013e5) < 200.0 and abs(p_n - 1.013e5) < 200.0  # vented again


@pytest.mark.parametrize("y_mm", [-20.0, 20.0])
@pytest.mark.parametrize(("phase", "into_s"), PHASES[1:])
def test_a_weight_held_pressurised_is_handed_back_pressurised(
    y_mm: float, phase: Phase, into_s: float
) -> None:
    """A vertical axis: a 500 N weight pulls towards −y, the controller rests at F0 = +500 N
    and declares the load; without its pressure the axis would fall (500 N > 150 N)."""
    cfg = reference_bench().with_changes(external_force_n=-500.0)
    st = LinkSettings(idle_mode="hold", rest_mean_pa=3.0e5)
    k = kill_at(y_mm * MM, phase, into_s, cfg=cfg, settings=st)
    assert k.f0 == pytest.approx(500.0, abs=3.0)
    assert k.max_dy <= 5e-6
    assert k.max_df < BOUND - abs(k.f0 - 500.0)
    assert k.link.core.mode is Mode.HOLD  # resting pressurised again
    assert float(k.link.plant.force_n[0]) == pytest.approx(500.0, abs=5.0)


def test_a_force_that_only_friction_holds_is_handed_back() -> None:
    """F0 = 80 % of the stated bound, no load: the service refuses to excite (its margin is
    24 N); killed in its baseline, the adapter keeps |F − F0| well inside that margin."""
    st = LinkSettings(idle_mode="hold", rest_mean_pa=3.0e5, rest_force_n=96.0)
    k = kill_at(20 * MM, Phase.BASELINE, 0.05, settings=st)
    assert k.f0 == pytest.approx(96.0, abs=3.0)
    assert k.max_dy == 0.0 and k.max_df < 0.25 * (BOUND - 96.0)


def test_the_hand_back_tolerates_a_wrong_position_belief() -> None:
    """The controller's volume estimates from a position 5 mm off: still safe."""
    st = LinkSettings(controller_position_error_m=-5 * MM)
    k = kill_at(20 * MM, Phase.EXCITE, 0.4, settings=st)
    assert k.max_dy <= 5e-6 and k.max_df < BOUND


def test_equal_vents_or_a_bare_closed_centre_would_not_be_safe() -> None:
    """The same plant state, handled the old way: the tests above can fail."""
    for how in ("vent", "closed centre"):
        k = kill_at(20 * MM, Phase.EXCITE, 0.4, after_s=0.0)
        link, _, _ = drive_to(20 * MM, Phase.EXCITE, 0.4)  # the same seeds: the same state
        plant = link.plant
        assert float(plant.force_n[0]) == pytest.approx(k.f_kill, abs=1e-6)
        u = 2.0 if how == "vent" else 5.0
        plant.set_valves(u, u)
        f_start = float(plant.force_n[0])
        y_start = float(plant.y[0])
        plant.advance(0.45 if how == "closed centre" else 1.0)
        if how == "vent":
            assert abs(float(plant.y[0]) - y_start) > 1e-3  # the piston slides
        else:  # the leakage moves the force far more than the hold does
            drift = abs(float(plant.force_n[0]) - f_start)
            assert drift > 10.0 * max(k.max_df_hold, 1.0)


def test_after_a_normal_release_the_hand_back_is_a_no_op() -> None:
    """The service restored the chambers: the hand-back is over within 0.1 s and the force
    only goes the rest of the way to F0, never further from it than at the release."""
    link = SimLink(reference_bench(), y0=-15 * MM, seed=8)
    rep = run_check(link, project_config(), "homing", "ok")
    assert rep.outcome.value == "ok"
    core = link.core
    f0 = core.accounts["ok"].true_f0_n
    assert f0 is not None
    gap = abs(float(link.plant.force_n[0]) - f0)  # what the service's restore left
    t_rel = link.t
    worst = 0.0
    while link.t < t_rel + 1.0:
        link.next_event(0.1)
        worst = max(worst, abs(float(link.plant.force_n[0]) - f0))
    hb = core.controller
    assert hb.handback_started == pytest.approx(t_rel)
    assert hb.handback_ended is not None and hb.handback_ended - t_rel < 0.1
    assert core.mode is Mode.VENT
    assert gap < 20.0 and worst <= gap + 1.0
    assert abs(float(link.plant.force_n[0]) - f0) < 2.0 and link.true_y == -15 * MM


def _cmd(t: float, seq: int) -> ValveCommand:
    return ValveCommand(t=t, seq=seq, u_p=4.9, u_n=4.9, valid_for_s=0.02)


def _samples(core: SimActuator, n: int) -> Iterator[PressureSample]:
    """The core's pressure samples until ``n`` are out (the plant integrated between them:
    whatever the caller submits on one takes effect from there)."""
    k = 0
    while k < n:
        core.advance_to(core.next_due())
        for ev in core.emit_due():
            if isinstance(ev, PressureSample):
                k += 1
                yield ev


def test_late_ticks_count_the_samples_without_an_unexpired_command() -> None:
    core = SimActuator(reference_bench(), settings=LinkSettings(grant_delay_s=0.0))
    core.request_window("c", 10.0)
    gap = range(300, 341)  # no command answers these 41 samples
    for ev in _samples(core, 600):
        if ev.seq not in gap:
            core.submit(_cmd(ev.t, ev.seq), ev.t + 4e-4)
    core.release("done")
    acc = core.accounts["c"]
    # the command of sample 299 expires at sample 319; samples 319..340 and 341 (whose
    # own command arrives after it) have none
    assert acc.late_ticks == 341 - 319 + 1
    assert acc.ticks == 600 - 1  # from the first command (after sample 0) to the release
    assert core.counters["holds"] == 1 and core.counters["expired"] == 1


def test_window_messages_declare_the_load_unless_an_old_adapter() -> None:
    cfg = reference_bench().with_changes(external_force_n=-500.0)
    for declare, want in ((True, -500.0), (False, None)):
        core = SimActuator(
            cfg, settings=LinkSettings(idle_mode="hold", declare_load=declare, grant_delay_s=0.0)
        )
        core.request_window("c", 1.0)
        core.advance_to(core.next_due())
        wins = [e for e in core.emit_due() if isinstance(e, WindowState)]
        assert wins and all(w.load_n == want for w in wins)
        assert decode_window(encode_window(wins[0])).load_n == want
        assert float(core.plant.force_n[0]) == pytest.approx(500.0, abs=1.0)


def test_a_command_that_comes_as_it_expires_does_not_preempt_the_hold() -> None:
    """Each command arriving with less than a sample period left, while the controller
    holds after a deadline, is late and not applied: the hold's loops go on. (Applied, each
    expired as it came, to a closed centre a valve's null offset keeps open, and the hold
    was latched again at every sample: with every answer 20 ms late from the start,
    pistons slid 0.8–6.6 mm in a baseline.)"""
    core = SimActuator(reference_bench(), settings=LinkSettings(grant_delay_s=0.0))
    core.request_window("c", 10.0)
    modes: list[Mode] = []
    for ev in _samples(core, 400):
        if ev.seq < 100:  # on time, then a gap: the deadline hold from sample 119
            core.submit(_cmd(ev.t, ev.seq), ev.t + 4e-4)
        elif ev.seq >= 150:  # each arrives 0.5 ms before it expires
            core.submit(_cmd(ev.t, ev.seq), ev.t + 0.02 - 5e-4)
        modes.append(core.controller.mode)
    assert core.counters["holds"] == 1 and core.counters["expired"] == 1
    assert core.counters["late"] == 400 - 150 - 20  # the last 20 arrive after the loop
    assert core.counters["commands"] == 100
    assert set(modes[130:]) == {Mode.HOLD}
    # with 2 ms left a command is in time: the service has the valves again
    t = core.t
    core.submit(_cmd(t, 9999), t + 1e-4)
    core.advance_to(t + 2e-4)
    assert core.controller.mode is Mode.SERVICE and core.counters["commands"] == 101
