"""The arrest after a motion abort (``guards.Arrest``): the force pushed against the motion
until the piston stops, within its stated fraction of the margin."""

from __future__ import annotations

import pytest

from plant_adapter.sim.faults import Creep
from service.core.check.guards import Arrest
from service.core.check.report import PHASE_CODES
from service.core.presets import project_config
from service.core.types import Outcome, Phase

from ..faults.harness import run_faulty

THR = 5e-6


def _arrest(direction: float = 1.0) -> Arrest:
    return Arrest(direction=direction, ref_t=0.0, ref_y=0.0, threshold_m=THR, still_s=0.02,
                  limit_n=30.0, rate_n_s=2000.0)  # fmt: skip


def test_it_ramps_against_the_motion_and_stops_at_its_limit() -> None:
    a = _arrest(1.0)
    assert a.step(0.001) == pytest.approx(-2.0)  # +y motion: a negative force
    for _ in range(100):
        a.step(0.001)
    assert a.df_n == pytest.approx(-30.0) and a.peak_n == pytest.approx(30.0)
    b = _arrest(-1.0)
    for _ in range(5):
        b.step(0.001)
    assert b.df_n == pytest.approx(10.0)


def test_it_holds_once_the_piston_stays_put() -> None:
    a = _arrest(1.0)
    t, y = 0.0, 0.0
    for _ in range(10):  # still moving: 10 µm per ms
        t, y = t + 0.001, y + 10e-6
        a.on_position(t, y)
        a.step(0.001)
    assert not a.still
    df = a.df_n
    for _ in range(25):  # now within the threshold of its last position
        t += 0.001
        a.on_position(t, y + 2e-6)
        a.step(0.001)
    assert a.still and a.still_at == pytest.approx(0.030, abs=1.5e-3)
    held = a.df_n
    assert held < df < 0.0  # it ramped until still, then held
    a.step(0.001)
    assert a.df_n == held


def test_a_lone_outlier_turns_nothing_and_a_confirmed_reversal_does() -> None:
    a = _arrest(1.0)
    a.on_position(0.001, -50e-6)  # one sample the other way
    a.on_position(0.002, 1e-6)
    assert a.direction == 1.0 and a.reversals == 0
    a.on_position(0.003, -20e-6)
    a.on_position(0.004, -30e-6)  # two in a row: the piston goes back
    assert a.direction == -1.0 and a.reversals == 1 and a.ref_y == -30e-6
    a.step(0.001)
    assert a.df_n > 0.0


@pytest.mark.slow
@pytest.mark.parametrize("speed", [50e-6, -50e-6])
def test_a_creeping_piston_is_pushed_against_then_released_once_still(speed: float) -> None:
    """The piston carried at ±50 µm/s for 150 ms mid-excitation (the plant's ``Creep``):
    the motion guard aborts, and the restore pushes the force against the creep (a
    negative F − F0 for a +y creep), never beyond ``arrest_fraction`` of the margin (plus
    the loop's tracking), and lets go only once the piston is still."""
    cfg = project_config()
    creep = Creep(start_s=0.8, speed_m_s=speed, duration_s=0.15)
    r = run_faulty(y0=0.008, seed=12, check_config=cfg, check_id="creep", plant_faults=(creep,))
    rep = r.report
    assert rep.outcome is Outcome.ABORTED and rep.reason.startswith("motion:"), rep.reason
    assert "arrested" in rep.reason and rep.offset_m is None
    arrest = rep.restore["arrest"]
    assert arrest["still"] and arrest["peak_force_n"] > 5.0, arrest
    tr = rep.trace
    assert rep.f0_n is not None and rep.margin_n is not None
    restore = [f - rep.f0_n for f, ph in zip(tr["force_n"], tr["phase"], strict=True)
               if ph == PHASE_CODES[Phase.RESTORE]]  # fmt: skip
    assert restore
    pushed = min(restore) if speed > 0 else max(restore)
    assert pushed * speed < 0.0 and abs(pushed) > 5.0, pushed  # against the creep
    assert max(map(abs, restore)) < cfg.guards.restore_force_fraction * rep.margin_n
    # the creep ended at 0.95 s: the release comes after the piston stuck again
    assert r.released_t is not None and r.released_t > 0.95
    assert r.motion_after_m(r.released_t) <= 5e-6
