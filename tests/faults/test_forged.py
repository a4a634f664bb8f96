"""0 checks aborted by a single forged or stale sample (issue 11, Must), at random moments.

``tests/core/test_single_sample_evidence.py`` forges one sample of each kind at one
moment; here each kind is forged once per check at a random plant time of the check
(baseline, ramp, excitation, restore), over several checks, and every one must still
end ok with its offset within its uncertainty of the truth, the forged sample dropped
and counted, and the piston still.
"""

from __future__ import annotations

import zlib
from collections.abc import Callable
from dataclasses import replace

import numpy as np
import pytest

from plant_adapter.sim.config import reference_bench
from service.core.presets import project_config
from service.core.types import Outcome, PositionSample, PressureSample, WindowState
from service.link import Event
from service.runner import run_check

from .common import assert_safe
from .conftest import LONG, Recorder
from .harness import RUN_ON_S, FaultLink, FaultRun

pytestmark = pytest.mark.slow

PER_KIND = 10 if LONG else 2

Forge = Callable[[Event], Event]


def _p(f: Callable[[PressureSample], PressureSample]) -> Forge:
    return lambda e: f(e) if isinstance(e, PressureSample) else e


def _x(f: Callable[[PositionSample], PositionSample]) -> Forge:
    return lambda e: f(e) if isinstance(e, PositionSample) else e


KINDS: dict[str, tuple[str, type, Forge]] = {
    "pressure from the future": ("t + 0.999 s", PressureSample,
                                 _p(lambda e: replace(e, t=e.t + 0.999))),
    "pressure spike": ("p_P + 1.5 bar", PressureSample,
                       _p(lambda e: replace(e, p_p=e.p_p + 1.5e5))),
    "stale pressure": ("t − 5 s, seq 0", PressureSample,
                       _p(lambda e: replace(e, t=e.t - 5.0, seq=0))),
    "stale position": ("t − 23 s, value + 23 mm", PositionSample,
                       _x(lambda e: replace(e, t=e.t - 23.0, value=e.value + 0.023))),
    "position from the future": ("t + 0.999 s", PositionSample,
                                 _x(lambda e: replace(e, t=e.t + 0.999))),
    "position jump": ("value + 2 mm", PositionSample,
                      _x(lambda e: replace(e, value=e.value + 0.002))),
    "window revocation": ("granted: false, slipped in before a pressure sample",
                          WindowState, lambda e: WindowState(t=e.t, granted=False)),
    "pressure seq jump": ("seq + 10⁹, real values", PressureSample,
                          _p(lambda e: replace(e, seq=e.seq + 10**9))),
    "position out of range": ("value 1 m", PositionSample,
                              _x(lambda e: replace(e, value=1.0))),
    "window load": ("load_n 50 kN, slipped in before a pressure sample", WindowState,
                    lambda e: WindowState(t=e.t, granted=True, load_n=5.0e4)),
}


class ForgeOnce(FaultLink):
    """Replaces the first event of ``kind`` at or after plant time ``at`` by a forged one (a
    window message, which the plant sends at 1 Hz, is slipped in before the first pressure
    sample from ``at`` on)."""

    def __init__(self, at: float, kind: type, forge: Forge, y0: float, seed: int) -> None:
        super().__init__(reference_bench(), y0, seed)
        self.at, self.kind, self.forge = at, kind, forge
        self.done = 0
        self._held: Event | None = None

    def next_event(self, timeout_s: float) -> Event | None:
        if self._held is not None:
            ev, self._held = self._held, None
            return ev
        ev = super().next_event(timeout_s)
        if self.kind is WindowState:
            if ev is not None and not self.done and ev.t >= self.at and (
                isinstance(ev, PressureSample)
            ):
                self.done, self._held = 1, ev
                return self.forge(ev)
            return ev
        if ev is not None and not self.done and ev.t >= self.at and isinstance(ev, self.kind):
            self.done = 1
            return self.forge(ev)
        return ev


@pytest.mark.parametrize("name", list(KINDS))
def test_a_single_forged_sample_never_aborts(name: str, reliability: Recorder) -> None:
    how, kind, forge = KINDS[name]
    rng = np.random.default_rng(zlib.crc32(name.encode()))
    aborted = 0
    runs: list[tuple[float, FaultRun, ForgeOnce]] = []
    for i in range(PER_KIND):
        at = float(rng.uniform(0.05, 1.55))  # anywhere in the check
        y0 = float(rng.uniform(-0.015, 0.015))
        link = ForgeOnce(at, kind, forge, y0, seed=30 + i)
        rep = run_check(link, project_config(), "homing", f"f{i}")
        y_rel = link.true_y
        t_end = link.t + RUN_ON_S
        after = 0.0
        while link.t < t_end:
            link.plant_step()
            after = max(after, abs(link.true_y - y_rel))
        run = FaultRun(rep, link, y0, link.core.accounts.get(f"f{i}"), link.max_dev_m,
                       link.max_dev_m, after)
        runs.append((at, run, link))
        aborted += rep.outcome is not Outcome.OK
    verb = "forged" if kind is WindowState else "replaced by a forged one"
    reliability(
        group="forged",
        fault=f"one forged {name}",
        injected=f"one {kind.__name__} {verb} ({how}) at a random moment of each check "
        "(in-process, random position within ±15 mm)",
        runs=PER_KIND,
        outcome=f"{PER_KIND - aborted} ok, {aborted} aborted; the forged one dropped and "
        "counted each time",
        expected="ok; the lone sample dropped and counted, never an abort",
        handback=f"≤ {max(r.handback_s() or 0.0 for _, r, _ in runs):.3f} s from the release "
        "to rest (the normal ending)",
        motion_um=max(r.max_dev_m for _, r, _ in runs) * 1e6,
        lost=None,
    )
    for at, run, forged in runs:
        assert forged.done == 1
        assert run.report.outcome is Outcome.OK, (at, run.report.reason)
        assert_safe(run)
    assert aborted == 0
