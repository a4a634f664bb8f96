"""A loop behind from its first sample (issue 8, open): the hazard, reproduced in-process.

The driver reads lateness against the best delay seen in the check, ``min(now − t)``, so
a check whose every sample is answered late from the very first reads as on time: no
hold, no command dropped, no overload. Its commands reach the valves late, and the
full-gain force loop (C1 = 80 s⁻¹) is unstable beyond ≈ 10 ms of such delay: the force
runs away faster than its guard, which looks ahead only by the lateness it can see.

Seeded mismatched plants of the three families, every sample handed to the driver 6, 12,
17 or 20 ms after the plant made it (``LagPoller``), the plant integrated 1 s past the
release. Measured: at 12 and 17 ms all 9 end aborted (force), never ok, but pistons
slide up to 0.3 and 1.8 mm: strict xfails until the service measures the loop's delay
without the plant's clock (an 8 ms command deadline stops them, and was not kept: see
``CheckConfig.valid_for_max_s``; a probe of the valves during the blind ramp is on the
branch ``probe-experiment``, at a cost on healthy checks and drifts). At 20 ms each
command comes as it expires: 6 of 9 slid 0.8–6.6 mm until the adapter stopped such
commands pre-empting its hold; now none moves.
"""

from __future__ import annotations

import numpy as np
import pytest

from bench.accuracy import _draw, _link
from service.core.params import actuator_from_description
from service.core.presets import project_config
from service.core.types import Outcome
from service.engine.driver import CheckJob, SlotFinished
from tests.service.test_riding_stalls import LagPoller
from tests.support.drive import drive

pytestmark = pytest.mark.slow


def _moved(mp: object, yf: float, lag: float) -> tuple[float, SlotFinished, float]:
    """(how far the piston moved, the check's end, its true position at the start)."""
    params = actuator_from_description(mp.description)  # type: ignore[attr-defined]
    h = mp.config.cylinder.half_stroke_m  # type: ignore[attr-defined]
    link = _link(mp, yf * h, 7)
    y0 = link.true_y
    job = CheckJob("lag", params.aid, "self_check", params, project_config())
    fin = drive(LagPoller(link, 0.0, lag), job)
    t_end = link.t
    while link.t < t_end + 1.0:  # the plant's controller takes the valves back
        link.next_event(0.1)
    return abs(link.true_y - y0), fin, y0


def _nine(lag: float) -> list[tuple[float, SlotFinished, float]]:
    """:func:`_moved` for the nine seeded checks: three families, ±0.8 and 0 of the half
    stroke."""
    rng = np.random.default_rng(3)
    plants = [_draw(f, int(rng.integers(1 << 30)), sensors__position_kind="absolute")
              for f in ("reference", "c63", "c80")]  # fmt: skip
    return [_moved(mp, yf, lag) for mp in plants for yf in (-0.8, 0.0, 0.8)]


_SLIDES = pytest.mark.xfail(
    strict=True, reason="issue 8: a loop behind from its start reads on time"
)


@pytest.mark.parametrize(
    "lag_s", [0.006, pytest.param(0.012, marks=_SLIDES), pytest.param(0.017, marks=_SLIDES)]
)
def test_a_loop_behind_from_its_start_never_moves_the_piston(lag_s: float) -> None:
    """Never ok and wrong (an ok check is within twice its interval of the truth), and
    the piston stays (at 6 ms the loop keeps its margin; at 12 and 17 ms it does not)."""
    checks = _nine(lag_s)
    for _, fin, y0 in checks:
        rep = fin.report
        if rep.outcome is Outcome.OK:  # never ok and wrong
            assert rep.y_hat_m is not None and rep.uncertainty_m is not None
            assert abs(rep.y_hat_m - y0) <= 2.0 * rep.uncertainty_m, (rep.y_hat_m, y0)
    moved = [m for m, _, _ in checks]
    assert max(moved) <= 5e-6, [round(m * 1e6) for m in moved]


def test_a_loop_behind_by_the_deadline_itself_never_moves_the_piston() -> None:
    """Every answer 20 ms late from the start, the deadline itself: each command
    reaches the adapter as it expires. The adapter, holding after the first deadline,
    takes none of them (less than a sample period left), its hold goes on and then hands
    back; no piston moves. (Before the adapter's rule, each was applied and expired at
    once to a leaking closed centre, and 6 of these 9 pistons slid 0.8–6.6 mm in the
    baseline.)"""
    checks = _nine(0.020)
    for _, fin, _ in checks:
        assert fin.report.outcome is not Outcome.OK, fin.report.reason
    moved = [m for m, _, _ in checks]
    assert max(moved) <= 5e-6, [round(m * 1e6) for m in moved]
