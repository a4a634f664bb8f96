"""Hostile samples mixed into a real adapter's stream, in-process (issue 11).

``test_fuzz.py`` floods the Zenoh keys of a running service; there a stranger's samples
race the adapter's on the wire, and which one the check takes first is the scheduler's
choice. Here the same generator (:class:`~tests.faults.hostile.Hostile`), decoded by the
service's own codec, is interleaved with the simulated plant's events deterministically:
each forged sample carries the plant time and ``seq`` of the adapter's sample before it,
as a forger listening to the adapter would. Whatever the rate, no check is ever ok and
wrong, and the piston never moves; a forger that reuses the adapter's ``seq`` with other
values is a second source, and the check ends ``integrity`` rather than being steered.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import replace

import numpy as np
import pytest

from plant_adapter.sim.config import reference_bench
from service.core.errors import StandstillError
from service.core.types import Outcome, PositionSample, PressureSample
from service.link import Event
from service.protocol.codec import decode_position, decode_pressure, decode_window

from .common import assert_safe
from .conftest import LONG, Recorder
from .harness import FaultLink, run_faulty
from .hostile import Hostile

pytestmark = pytest.mark.slow

SEEDS = range(12 if LONG else 4)
RATES = (0.01, 0.05, 0.2)
"""Chance per key and adapter pressure sample of a hostile payload (most fail to decode)."""


class FloodLink(FaultLink):
    """The adapter's events, each pressure sample preceded by hostile ones (module
    docstring); ``racer``: also a copy of every pressure sample from ``at`` on, right
    after it, with ``p_P`` 1 kPa off (a second publisher on the key)."""

    def __init__(self, y0: float, seed: int, rate: float, racer_at: float | None = None):
        super().__init__(reference_bench(), y0, seed)
        self.h = Hostile(seed)
        self.rng = np.random.default_rng(seed + 7)
        self.rate, self.racer_at = rate, racer_at
        self.queue: list[Event] = []
        self.last: PressureSample | None = None
        self.value: float | None = None
        self.sent = 0

    def _hostile(self) -> list[Event]:
        out: list[Event] = []
        last = self.last
        if last is None:
            return out
        for key in ("pressure", "position", "window"):
            if self.rng.random() >= self.rate:
                continue
            try:
                if key == "pressure":
                    out.append(decode_pressure(self.h.pressure(last.t, last.seq)[1]))
                elif key == "position" and self.value is not None:
                    out.append(decode_position(self.h.position(last.t, self.value)[1]))
                elif key == "window":
                    out.append(decode_window(self.h.window(last.t)[1]))
            except StandstillError:
                continue  # dropped at decoding, as the service's link would
        self.sent += len(out)
        return out

    def next_event(self, timeout_s: float) -> Event | None:
        if self.queue:
            return self.queue.pop(0)
        ev = super().next_event(timeout_s)
        if isinstance(ev, PositionSample):
            self.value = ev.value
        if not isinstance(ev, PressureSample):
            return ev
        self.queue = [*self._hostile(), ev]
        if self.racer_at is not None and ev.t >= self.racer_at:
            self.queue.append(replace(ev, p_p=ev.p_p + 1.0e3))
            self.sent += 1
        self.last = ev
        return self.queue.pop(0)


@pytest.mark.parametrize("rate", RATES)
def test_hostile_samples_in_the_stream_are_never_ok_and_wrong(
    rate: float, reliability: Recorder
) -> None:
    outcomes: Counter[str] = Counter()
    runs, sent, moved = [], 0, 0.0
    for seed in SEEDS:
        rng = np.random.default_rng(seed)
        y0 = float(rng.uniform(-0.015, 0.015))
        link = FloodLink(y0, seed, rate)
        run = run_faulty(y0=y0, link=link, check_id=f"h{seed}")
        runs.append(run)
        sent += link.sent
        moved = max(moved, run.max_dev_m)
        r = run.report
        outcomes["ok" if r.outcome is Outcome.OK else r.reason.split(":")[0]] += 1
    reliability(
        group="forged",
        fault=f"hostile samples among the adapter's ({rate:.0%} per key and sample)",
        injected=f"{sent} decodable hostile pressure, position and window samples "
        "(tests/faults/hostile.py, carrying the adapter's last t and seq) interleaved "
        "with a simulated plant's events (in-process, random position within ±15 mm)",
        runs=len(runs),
        outcome=", ".join(f"{n}× {w}" for w, n in sorted(outcomes.items())),
        expected="never ok and wrong; aborted with the reason otherwise; piston still",
        handback="the normal ending's, or released at once",
        motion_um=moved * 1e6,
        lost=None,
    )
    for run in runs:
        assert_safe(run)  # an ok is right; otherwise no offset; released; piston still


def test_a_second_source_racing_the_adapter_ends_the_check(reliability: Recorder) -> None:
    """A copy of every adapter sample with ``p_P`` 1 kPa off, right after it, from a
    random moment: the check ends ``integrity`` within three samples, released at once."""
    runs, ends = [], []
    for seed in SEEDS:
        rng = np.random.default_rng(100 + seed)
        y0, at = float(rng.uniform(-0.015, 0.015)), float(rng.uniform(0.05, 1.5))
        link = FloodLink(y0, seed, 0.0, racer_at=at)
        run = run_faulty(y0=y0, link=link, check_id=f"r{seed}")
        runs.append(run)
        assert run.report.outcome is Outcome.ABORTED, run.report.reason
        assert run.report.reason.startswith("integrity: 3 pressure samples"), run.report.reason
        assert run.report.reason_code == "integrity"
        assert run.report.restore["kind"] in ("immediate", "not_needed")
        assert run.released_t is not None and run.released_t - at < 0.01
        ends.append(run.released_t - at)
        assert_safe(run)
    reliability(
        group="forged",
        fault="a second source on the pressure key",
        injected="from a random moment, every adapter pressure sample followed by a copy "
        "with p_P + 1 kPa (in-process, random position within ±15 mm)",
        runs=len(runs),
        outcome=f"{len(runs)} aborted: integrity (3 samples reused a seq with other "
        f"values), released ≤ {max(ends) * 1e3:.1f} ms after the first copy",
        expected="aborted integrity, released at once; never ok",
        handback="released at once; the plant's controller hands back",
        motion_um=max(r.max_dev_m for r in runs) * 1e6,
        lost=None,
    )
