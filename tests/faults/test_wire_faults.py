"""Faults of the samples on their way to the service: loss, bursts, jitter, duplicates,
reordering, a jumping plant clock.

Each case runs the real ``CheckDriver`` and check over the simulated reference bench
behind a faulty wire (:class:`tests.faults.harness.FaultLink`), then lets the plant run
on for a second; the outcome must be the right one for the fault, and the piston's
truth must not move by more than 5 µm. The bounded form runs one seed per case; the
long form (``STANDSTILL_FAULTS=long``) five.
"""

from __future__ import annotations

from dataclasses import dataclass

import pytest

from service.core.types import Outcome

from .common import assert_safe, handback_text, outcome_text
from .conftest import LONG, Recorder
from .harness import FaultRun, WireFaults, run_faulty

pytestmark = pytest.mark.slow

SEEDS = [12, 3, 5, 8, 21] if LONG else [12]
Y0 = 0.008
ONSET = 0.8
"""Plant time of a timed fault: mid-excitation on the reference bench (the check starts
its excitation at ≈ 0.45 s and restores at ≈ 1.4 s)."""


@dataclass(frozen=True)
class Case:
    name: str
    injected: str
    wire: WireFaults
    expected: str
    ok: bool | None
    """True: must end ok; False: must abort with ``reason``; None: either, an abort with
    ``reason``."""
    reason: str = ""
    onset: float | None = None
    seeds: tuple[int, ...] = ()
    """Seeds run in the bounded form too (a reproduction)."""


CASES = [
    Case("sample loss 1 %", "1 % of the pressure and position samples dropped at random",
         WireFaults(loss=0.01), "ok; the lost samples counted", True),
    Case("sample loss 5 %", "5 % of the pressure and position samples dropped at random",
         WireFaults(loss=0.05), "ok; the lost samples counted", True),
    Case("30 ms loss bursts", "every sample lost for 30 ms, three times (0.6, 0.9, 1.2 s)",
         WireFaults(bursts=[(0.6, 0.03), (0.9, 0.03), (1.2, 0.03)]),
         "ok: ridden through (under max_gap_s = 50 ms; the adapter holds after 20 ms)", True),
    Case("50 ms loss bursts", "every sample lost for 50 ms, from 0.8 s and 1.1 s",
         WireFaults(bursts=[(ONSET, 0.05), (1.1, 0.05)]),
         "aborted stale (a 51 ms gap > max_gap_s), released at once", False, "stale:", ONSET),
    Case("jitter 5 ms", "each message delayed by U(0, 5 ms), each stream in order",
         WireFaults(jitter_s=0.005), "ok", True),
    Case("jitter 15 ms", "each message delayed by U(0, 15 ms), each stream in order",
         WireFaults(jitter_s=0.015),
         "ok, or aborted by the validity gate (the commands lag the samples by up to 15 ms "
         "of their 20 ms deadline); never a wrong offset", None, "model invalid"),
    Case("duplicates", "5 % of the pressure and position samples delivered twice",
         WireFaults(duplicate=0.05), "ok; duplicates dropped as out of order", True),
    Case("reordering", "5 % of the pressure samples overtaken by the next one",
         WireFaults(reorder=0.05), "ok; the overtaken ones dropped as out of order (or "
         "processed in order when both are off the trend)", True, seeds=(21,)),
    Case("plant clock jumps +20 ms", "from 0.8 s every t of the adapter reads 20 ms more",
         WireFaults(clock_jumps=[(ONSET, 0.02)]), "ok (one 21 ms step, under max_gap_s)", True),
    Case("plant clock jumps +1 s", "from 0.8 s every t of the adapter reads 1 s more",
         WireFaults(clock_jumps=[(ONSET, 1.0)]),
         "aborted stale (a 1 s gap, believed on two samples), released at once", False,
         "stale:", ONSET),
    Case("plant clock jumps −1 s", "from 0.8 s every t of the adapter reads 1 s less",
         WireFaults(clock_jumps=[(ONSET, -1.0)]),
         "aborted: a run of out-of-order samples, released at once", False,
         "21 consecutive bad pressure samples", ONSET),
]


def _judge(case: Case, run: FaultRun) -> None:
    rep = run.report
    if case.ok:
        assert rep.outcome is Outcome.OK, rep.reason
    elif case.ok is None and rep.outcome is Outcome.OK:
        pass
    else:
        assert rep.outcome is Outcome.ABORTED
        assert rep.reason.startswith(case.reason), rep.reason
    assert_safe(run)
    c, w = rep.counters, run.link.counts
    if case.wire.loss or case.wire.bursts:
        assert c["lost_samples"] > 0
    if case.wire.duplicate:
        assert c["dropped_out_of_order"] >= 1 and w.duplicated >= 1
    if case.wire.reorder:
        assert c["dropped_out_of_order"] >= 1 and w.reordered >= 1


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_wire_fault(case: Case, reliability: Recorder) -> None:
    seeds = SEEDS + [s for s in case.seeds if s not in SEEDS]
    runs = [run_faulty(y0=Y0, seed=s, wire=_seeded(case.wire, s), check_id=f"w{s}")
            for s in seeds]
    worst = max(runs, key=lambda r: r.max_dev_m)
    hb = max(runs, key=lambda r: (r.handback_s(case.onset) or 0.0))
    reliability(
        group="wire",
        fault=case.name,
        injected=case.injected + " (in-process, reference bench, homing at +8 mm)",
        runs=len(runs),
        outcome="; ".join(sorted({outcome_text(r).split(" (")[0] for r in runs}))
        + _counters(runs),
        expected=case.expected,
        handback=handback_text(hb, case.onset),
        motion_um=worst.max_dev_m * 1e6,
        lost=None,
    )
    for r in runs:
        _judge(case, r)


def _seeded(w: WireFaults, seed: int) -> WireFaults:
    from dataclasses import replace

    return replace(w, seed=seed)


def _counters(runs: list[FaultRun]) -> str:
    c = runs[0].report.counters
    parts = []
    for k in ("lost_samples", "dropped_out_of_order", "dropped_outliers", "held_samples"):
        n = sum(r.report.counters.get(k, 0) for r in runs)
        if n:
            parts.append(f"{k} {n}")
    del c
    return f" ({', '.join(parts)})" if parts else ""
