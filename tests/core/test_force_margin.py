"""PROTOCOL v1.1: the force margin counts what friction already carries.

``margin = static_friction_min_n − |F0 + load_n|``: the guards, the limiter and
the governor use it, and a check whose margin is below a useful excitation is
refused. On the simulated plant, whose true breakaway force is the stated
bound's, the piston must never move.
"""

from __future__ import annotations

import pytest

from plant_adapter.sim.adapter_core import LinkSettings
from plant_adapter.sim.config import reference_bench
from plant_adapter.sim.inprocess import SimLink
from service.core.check import GuardSettings
from service.core.check.guards import force_margin, governor_speed, limit_pressurisation
from service.core.presets import project_config
from service.core.types import Outcome
from service.runner import run_check

pytestmark = pytest.mark.slow

def _stated_bound(link: SimLink) -> float:
    return float(link.describe()["cylinder"]["static_friction_min_n"])


def _still(link: SimLink, y0: float, seconds: float = 1.0) -> float:
    worst = abs(link.true_y - y0)
    t_end = link.t + seconds
    while link.t < t_end:
        link.next_event(0.1)
        worst = max(worst, abs(link.true_y - y0))
    return worst


def test_margin_is_the_bound_less_what_friction_carries() -> None:
    assert force_margin(120.0, 0.0, None) == 120.0
    assert force_margin(120.0, 96.0, None) == pytest.approx(24.0)  # friction carries F0
    assert force_margin(120.0, 96.0, -96.0) == pytest.approx(120.0)  # a load balances it
    assert force_margin(120.0, 200.0, -200.0) == pytest.approx(120.0)  # a weight held
    assert force_margin(120.0, 60.0, None) < 70.0  # the case: 60 N on a 70 N bound
    assert force_margin(70.0, 60.0, None) == pytest.approx(10.0)


def test_guards_scale_with_the_margin() -> None:
    g = GuardSettings(governor_start_fraction=0.2, governor_stop_fraction=0.45)
    assert governor_speed(10.0, 120.0, g) == 1.0
    assert governor_speed(10.0, 40.0, g) < 1.0  # the same force is later in a small margin
    assert governor_speed(18.0, 40.0, g) == 0.0
    q, limited = limit_pressurisation(1.0, 30.0, 40.0, g, 1e6)
    assert limited and q < 1.0
    q2, limited2 = limit_pressurisation(1.0, 30.0, 120.0, g, 1e6)
    assert q2 > q


def _pressurised(
    y0: float, rest_force: float, external: float, declare: bool, seed: int = 7
) -> SimLink:
    cfg = reference_bench().with_changes(external_force_n=external)
    st = LinkSettings(
        idle_mode="hold", rest_force_n=rest_force, rest_mean_pa=3.0e5, declare_load=declare
    )
    link = SimLink(cfg, y0=y0, seed=seed, settings=st)
    link.core.advance_to(0.5)  # the plant's controller settles its pressurised rest
    return link


@pytest.mark.parametrize("y0", [-0.015, 0.010])
def test_f0_at_80_percent_of_the_bound_without_a_load_is_refused(y0: float) -> None:
    """Friction carries all of F0 (nothing else does): 24 N left of 120 N is too little."""
    link = _pressurised(y0, rest_force=0.8 * 120.0, external=0.0, declare=True)
    bound = _stated_bound(link)
    rep = run_check(link, project_config(), "homing", "m1")
    assert rep.outcome is Outcome.ABORTED
    assert rep.refused
    assert rep.reason.startswith("refused: force margin")
    assert rep.f0_n == pytest.approx(0.8 * bound, abs=3.0)
    assert rep.margin_n == pytest.approx(0.2 * bound, abs=3.0)
    assert rep.offset_m is None
    assert rep.max_abs_force_n < 5.0  # it only held the chambers
    assert _still(link, y0) <= 5e-6


@pytest.mark.parametrize("y0", [-0.015, 0.010])
def test_the_same_f0_balanced_by_a_declared_load_uses_the_full_margin(y0: float) -> None:
    link = _pressurised(y0, rest_force=0.8 * 120.0, external=-0.8 * 120.0, declare=True)
    bound = _stated_bound(link)
    rep = run_check(link, project_config(), "homing", "m2")
    assert rep.outcome is Outcome.OK, rep.reason
    assert rep.load_n == pytest.approx(-0.8 * 120.0)
    assert rep.margin_n == pytest.approx(bound, abs=3.0)
    assert rep.y_hat_m is not None and abs(rep.y_hat_m - y0) < 1e-3
    assert rep.max_abs_force_n < 0.9 * rep.margin_n
    assert _still(link, y0) <= 5e-6


def test_a_vertical_axis_with_a_weight_is_checked_and_stays_put() -> None:
    """A 250 N weight pulls towards −y; the rest holds it with F0 ≈ +250 N, more than the
    stiction bound: only the declared load makes the margin, and the check runs."""
    y0 = 0.005
    link = _pressurised(y0, rest_force=250.0, external=-250.0, declare=True)
    rep = run_check(link, project_config(), "homing", "m3")
    assert rep.outcome is Outcome.OK, rep.reason
    assert rep.f0_n == pytest.approx(250.0, abs=5.0)
    assert rep.margin_n == pytest.approx(_stated_bound(link), abs=5.0)
    assert _still(link, y0) <= 5e-6


def test_an_old_adapter_that_declares_no_load_is_refused_safely() -> None:
    """Without ``load_n`` the service takes friction to carry all of F0 = 250 N: no margin."""
    y0 = 0.005
    link = _pressurised(y0, rest_force=250.0, external=-250.0, declare=False)
    rep = run_check(link, project_config(), "homing", "m4")
    assert rep.outcome is Outcome.ABORTED and rep.refused
    assert rep.load_n is None
    assert "none declared" in rep.reason
    assert rep.margin_n is not None and rep.margin_n < 0.0
    assert _still(link, y0) <= 5e-6


def test_the_vented_default_is_unchanged() -> None:
    link = SimLink(reference_bench(), y0=-0.01, seed=9)
    rep = run_check(link, project_config(), "homing", "m5")
    assert rep.outcome is Outcome.OK
    assert rep.f0_n is not None and abs(rep.f0_n) < 15.0  # vented: sensor offsets only
    assert rep.load_n in (None, 0.0)  # the simulated adapter declares its (zero) load
    assert rep.margin_n == pytest.approx(_stated_bound(link) - abs(rep.f0_n))
