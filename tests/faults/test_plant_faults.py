"""Faults of the plant itself: the piston pushed or creeping, a frozen, saturated, drifting
or NaN pressure sensor, a sticking or weak valve, starved excitation.

The physics faults are hooks of the simulated plant (:mod:`plant_adapter.sim.faults`);
a faulty pressure reading is given to the service only (the wire), while the plant's
controller keeps sound sensing of its own — the two cases where the plant's controller
shares the faulty sensor are at the end, and show what the *simulated adapter's*
hand-back does then. Each case runs the real check in-process and then the plant on for
a second, judged against the plant's truth (``common.assert_safe``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import pytest

from plant_adapter.sim.config import reference_bench
from plant_adapter.sim.faults import (
    Creep,
    PlantFault,
    Push,
    SensorFault,
    StickingValve,
    nominal_description,
)
from service.core.types import Outcome

from .common import assert_safe, handback_text, outcome_text
from .conftest import LONG, Recorder
from .harness import FaultRun, WireFaults, run_faulty

pytestmark = pytest.mark.slow

SEEDS = [12, 3, 5] if LONG else [12]
Y0 = 0.008
ONSET = 0.8
"""Mid-excitation on the reference bench."""


@dataclass(frozen=True)
class Case:
    name: str
    injected: str
    expected: str
    reasons: tuple[str, ...]
    """An abort must start with one of these; empty: the check must end ok."""
    plant_faults: tuple[PlantFault, ...] = ()
    sensors: tuple[SensorFault, ...] = ()
    changes: dict[str, Any] = field(default_factory=dict)
    """Changes of the true plant; the description stays the nominal one."""
    onset: float | None = ONSET
    moves_itself: bool = False
    """The fault moves the piston itself: the check's motion is judged from its end (once
    the piston sticks again)."""
    may_pass: bool = False
    """An ok outcome (with its offset within its uncertainty of the truth) is right too."""
    stated_sensors: dict[str, float] | None = None
    """The pressure sensors' quality the description states (else the exact plant's: 0)."""


MODEL = ("model invalid", "not converged", "observability lost")

def _stated(
    name: str, injected: str, expected: str, ch: Any, mode: Any, value: float,
    stated: dict[str, float],
) -> Case:
    """A sensor fault from the start, with the sensors' quality the description states: the
    check must end ok within its uncertainty."""
    sensors = (SensorFault(start_s=0.0, chamber=ch, mode=mode, value=value),)
    return Case(name, injected, expected, (), sensors=sensors, onset=None,
                stated_sensors=stated)


CASES = [
    Case("piston pushed (beyond friction)",
         "an external 200 N on the piston for 20 ms at 0.8 s (breakaway ≈ 120 N)",
         "aborted on the force or the motion guard; no offset", ("force:", "motion:"),
         plant_faults=(Push(start_s=ONSET, duration_s=0.02, force_n=200.0),),
         moves_itself=True),
    Case("piston pushed (friction holds)",
         "an external 60 N on the piston for 200 ms at 0.8 s",
         "ok: friction holds the piston, the estimate is unaffected", (),
         plant_faults=(Push(start_s=ONSET, duration_s=0.2, force_n=60.0),)),
    Case("creep below one encoder count per sample",
         "the piston carried at 50 µm/s for 150 ms from 0.8 s: 0.05 µm per pressure "
         "sample, 0.5 µm per position sample (resolution 1 µm)",
         "aborted on motion once the creep passes motion_threshold_m (5 µm); no offset",
         ("motion:",), plant_faults=(Creep(start_s=ONSET, speed_m_s=50e-6, duration_s=0.15),),
         moves_itself=True),
    Case("frozen P pressure sensor", "the P reading repeats its value of 0.8 s",
         "aborted at once (sensor frozen), released without driving on a dead reading",
         ("sensor:",), sensors=(SensorFault(start_s=ONSET, chamber="p", mode="freeze"),)),
    Case("frozen sensors (both)", "both readings repeat their values of 0.8 s",
         "aborted at once (sensor frozen)", ("sensor:",),
         sensors=(SensorFault(start_s=ONSET, chamber="both", mode="freeze"),)),
    Case("saturated P pressure sensor", "the P reading clipped at 2.0 bar abs (range end)",
         "aborted (the force guard, or the sensor guard on the clipped reading); the restore "
         "stopped by the dead reading", ("force:", "sensor:"),
         sensors=(SensorFault(start_s=0.0, chamber="p", mode="saturate", value=2.0e5),),
         onset=None),
    Case("NaN P pressure sensor", "the P reading is NaN from 0.8 s",
         "aborted after max_bad_samples (20) NaN samples, released at once",
         ("21 consecutive bad pressure samples",),
         sensors=(SensorFault(start_s=ONSET, chamber="p", mode="nan"),)),
    *(
        _stated(f"slowly drifting {ch.upper()} sensor, {v:+.0f} kPa/s",
                f"the {ch.upper()} reading drifts by {v:+.0f} kPa/s from the start; the "
                "description states a drift of 0.5 kPa/s (1 σ)",
                "ok within its uncertainty (the drift is twice what the description states, "
                "and the interval carries it)",
                ch, "drift", v * 1e3, {"drift_uncertainty_pa_s": 500.0})
        for ch, v in (("p", 1.0), ("p", -1.0), ("n", -1.0))
    ),
    *(
        _stated(f"{ch.upper()} sensor offset {v:+.0f} kPa",
                f"the {ch.upper()} reading is {v:+.0f} kPa off from the start; the "
                "description states 1 kPa (1 σ)",
                "ok within its uncertainty (the tables read at the wrong pressure: the "
                "interval carries the stated offset)",
                ch, "offset", v * 1e3, {"offset_uncertainty_pa": 1000.0})
        for ch, v in (("p", -2.0), ("p", 2.0), ("n", 2.0))
    ),
    Case("sticking valve", "valve P's spool moves only when the command is 0.3 V away",
         "aborted by the validity gate (the flows do not follow the table), or ok within "
         "its uncertainty", MODEL,
         plant_faults=(StickingValve(start_s=0.0, valve="p", band_v=0.3),), onset=None,
         may_pass=True),
    Case("weak valve", "valve P's conductance 50 % below its characterised table",
         "aborted by the validity gate, or ok within its uncertainty", MODEL,
         changes={"valve_p__gain_error": -0.5}, onset=None, may_pass=True),
    Case("starved excitation", "supply at 2.0 bar abs while the description states 7 bar",
         "aborted: the excitation cannot be what the model says (validity gate, "
         "observability or convergence); no offset", MODEL,
         changes={"supply_pressure_pa": 2.0e5}, onset=None),
]


def _run(case: Case, seed: int, shared_sensor: bool = False) -> FaultRun:
    cfg = reference_bench().with_changes(**case.changes) if case.changes else reference_bench()
    plant = case.plant_faults + (case.sensors if shared_sensor else ())
    wire = WireFaults(sensors=() if shared_sensor else case.sensors, seed=seed)
    desc = nominal_description() if case.changes or case.stated_sensors else None
    if case.stated_sensors and desc is not None:
        desc = {**desc, "pressure_sensors": {**desc["pressure_sensors"], **case.stated_sensors}}
    return run_faulty(
        y0=Y0, seed=seed, wire=wire, plant_faults=plant, config=cfg,
        description=desc, check_id=f"p{seed}",
    )


def _motion_from(case: Case, run: FaultRun) -> float | None:
    if not case.moves_itself:
        return None
    end = max(f.end_s for f in case.plant_faults)
    rel = run.released_t or end
    t = run.restuck_t(max(end, rel))
    assert t is not None, "the piston never stuck again"
    return t


def _judge(case: Case, run: FaultRun) -> float:
    rep = run.report
    if rep.outcome is Outcome.OK:
        assert not case.reasons or case.may_pass, f"ok where {case.reasons} was due"
    else:
        assert case.reasons, rep.reason
        assert rep.reason.startswith(case.reasons), rep.reason
    return assert_safe(run, motion_from=_motion_from(case, run))


def _record(case: Case, runs: list[FaultRun], rec: Recorder, motion: list[float]) -> None:
    hb = max(runs, key=lambda r: r.handback_s(case.onset) or 0.0)
    rec(
        group="plant",
        fault=case.name,
        injected=case.injected + " (in-process, reference bench, homing at +8 mm)",
        runs=len(runs),
        outcome="; ".join(sorted({outcome_text(r) for r in runs})),
        expected=case.expected,
        handback=handback_text(hb, case.onset),
        motion_um=max(motion) * 1e6 if motion else max(r.max_dev_m for r in runs) * 1e6,
        lost=None,
        notes=(
            "motion judged from the moment the piston stuck again after the fault "
            f"(the fault itself moved it {max(r.max_dev_m for r in runs) * 1e6:.0f} µm)"
            if case.moves_itself else ""
        ),
    )


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_plant_fault(case: Case, reliability: Recorder) -> None:
    runs = [_run(case, s) for s in SEEDS]
    motion: list[float] = []
    try:
        for r in runs:
            motion.append(_judge(case, r))
    finally:
        _record(case, runs, reliability, motion)


def test_a_drifting_sensor_the_check_cannot_see(reliability: Recorder) -> None:
    """A P sensor drifting at 20 kPa/s: the check holds the *measured* force at F0, so the
    true force leaves it at ≈ 144 N/s while the force guard sees nothing. The flow-consistency
    guard (``service.core.check.guards.FlowConsistency``) sees the loop feeding an active
    flow the measured force does not show, and ends the check (``sensor:``) before the true
    force leaves its margin: the piston never moves."""
    case = Case(
        "fast-drifting P sensor", "the P reading drifts by +20 kPa/s from 0.3 s",
        "aborted before the true force leaves its margin (no motion)", ("sensor:",),
        sensors=(SensorFault(start_s=0.3, chamber="p", mode="drift", value=2.0e4),),
        onset=0.3,
    )
    run = _run(case, 12)
    rep = run.report
    assert rep.outcome is Outcome.ABORTED and rep.offset_m is None  # never an offset
    _record(case, [run], reliability, [run.max_dev_m])
    assert rep.reason.startswith(case.reasons), rep.reason
    assert run.max_dev_m <= 5e-6, f"the piston moved {run.max_dev_m * 1e6:.0f} µm"


SHARED: list[tuple[str, str, SensorFault]] = [
    ("frozen P sensor shared with the plant's controller",
     "the P reading (published and read by the plant's own hand-back loops) repeats its "
     "value of 0.8 s", SensorFault(start_s=ONSET, chamber="p", mode="freeze")),
    ("NaN P sensor shared with the plant's controller",
     "the P reading (published and read by the plant's own loops) is NaN from 0.8 s",
     SensorFault(start_s=ONSET, chamber="p", mode="nan")),
]


@pytest.mark.parametrize(("name", "injected", "fault"), SHARED, ids=[s[0] for s in SHARED])
def test_a_sensor_the_plant_controller_shares(
    name: str, injected: str, fault: SensorFault, reliability: Recorder
) -> None:
    """The service ends the check at once (its guards); then the *simulated adapter's*
    controller hands back on the same dead sensor. Its loops would chase it (frozen: into
    the end stop; NaN: a NaN command, which ``SimulatedPlant.set_valves`` refuses), so its
    dead-sensor monitor stops them — NaN at once, frozen after a few equal readings — and it
    vents both chambers open loop through openings proportional to their volumes
    (``plant_adapter/sim/controller.py``): the piston must not move."""
    case = Case(name, injected, "the service ends the check at once; the plant's own hand-back "
                "then stays safe", ("sensor:", "21 consecutive"), sensors=(fault,))
    try:
        run = _run(case, 12, shared_sensor=True)
    except ValueError as exc:
        reliability(group="plant", fault=name, injected=injected + " (in-process)", runs=1,
                    outcome=f"the simulated adapter raised: {exc}", expected=case.expected,
                    handback="the simulated plant stopped", motion_um=None, lost=None,
                    notes="a bug of the simulated adapter's controller, not of the service")
        raise
    rep = run.report
    assert rep.outcome is Outcome.ABORTED and rep.reason.startswith(case.reasons), rep.reason
    assert run.max_dev_check_m <= 5e-6  # the service's part: no motion until its release
    _record(case, [run], reliability, [run.max_dev_m])
    assert run.max_dev_m <= 5e-6, f"the hand-back moved the piston {run.max_dev_m * 1e3:.1f} mm"
    ctl = run.link.core.controller
    assert ctl.sensor_faults[0] is not None and ctl.open_loop_reason.startswith("P sensor")
    assert run.at_rest_t is not None, "the plant's controller never reached its rest"
