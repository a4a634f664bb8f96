"""Per-sample cost of the core numerics, on samples recorded from closed-loop checks.

One closed-loop check per estimator runs in-process on the simulated reference bench
(``SimLink``); its event stream is recorded. Replaying it into a fresh
:class:`~service.core.check.StandstillCheck` gives exactly the same check (the check is a
pure function of its samples), and on that replay the arguments of every call into the
core objects are recorded too. Each function is then timed on its own recorded calls, on
fresh objects, in the recorded order (the stateful ones see the same state as in the
check): every call is timed on its own with ``perf_counter_ns`` less the timer's own
overhead, and the whole replay is repeated. The table gives, per function, the median
over repeats of the per-call median and of the per-call mean (µs), and the per-call 99th
percentile; the mean includes the rare heavy calls (e.g. a lock-in demodulation) that the
median hides. ``StandstillCheck.on_pressure`` is timed the same way on the whole replay.

A check's end is timed too, off the real-time path but in the same process: building
its result (``CheckResult.from_report``) and the history's record of it
(``CheckStore.record_result``: the trace downsampled, encoded and written to SQLite), in
milliseconds of the calling thread's CPU (a finished check's record used to cost
60-80 ms, and the real-time loop lost its share of the interpreter meanwhile).

Writes ``bench/out/core_speed.json``.

    python -m bench.core_speed [--repeats 7] [--out bench/out]
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import json
import platform
import statistics
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import service
from plant_adapter.sim.config import reference_bench
from plant_adapter.sim.inprocess import SimLink
from service.core.check import CheckConfig, StandstillCheck
from service.core.differentiator import LevantDifferentiator, LinearDifferentiator
from service.core.ekf import EKFEstimator
from service.core.estimator import PycnometerEstimator
from service.core.observer import PaperObserver
from service.core.params import ActuatorParams, actuator_from_description
from service.core.presets import ekf_config, paper_config, project_config, tuned_config
from service.core.results import CheckResult
from service.core.types import PositionSample, PressureSample, ValveCommand, WindowState
from service.engine.store import CheckStore
from service.link import Event
from service.runner import run_check

ROLES = ("valve_p", "valve_n", "diff_f", "diff_pt", "observer", "estimator")
"""The core objects a check owns (attribute names of StandstillCheck; the estimator was
once called ``pycnometer``)."""


def core_objects(chk: StandstillCheck) -> dict[str, Any]:
    """The check's core objects by role (None where the check has none)."""
    objs = {role: getattr(chk, role, None) for role in ROLES}
    if objs["estimator"] is None:
        objs["estimator"] = getattr(chk, "pycnometer", None)
    return objs


LOGGED: dict[type, tuple[str, ...]] = {
    PycnometerEstimator: ("update", "push_flows", "start", "end_period", "discard_periods",
                          "interval", "supersede_previous"),
    EKFEstimator: ("update", "push_flows", "start", "end_period", "discard_periods",
                   "interval", "supersede_previous"),
    PaperObserver: ("update", "push_flows"),
    LinearDifferentiator: ("update", "reset"),
    LevantDifferentiator: ("update", "reset"),
}  # fmt: skip
"""Stateful objects: every call is recorded, so that a replay rebuilds their state."""

Call = tuple[str, str, tuple[Any, ...]]


@dataclasses.dataclass
class Session:
    """One recorded closed-loop check."""

    name: str
    config: CheckConfig
    params: ActuatorParams
    events: list[Event]
    calls: list[Call]


class _Recorder:
    """An ActuatorLink that records the events it hands out."""

    def __init__(self, link: SimLink) -> None:
        self.link = link
        self.events: list[Event] = []

    def describe(self) -> Any:
        return self.link.describe()

    def request_window(self, check_id: str, duration_s: float) -> None:
        self.link.request_window(check_id, duration_s)

    def next_event(self, timeout_s: float) -> Event | None:
        ev = self.link.next_event(timeout_s)
        if ev is not None:
            self.events.append(ev)
        return ev

    def send_valves(self, cmd: ValveCommand) -> None:
        self.link.send_valves(cmd)

    def release(self, check_id: str, reason: str) -> None:
        self.link.release(check_id, reason)


def replay(
    params: ActuatorParams,
    config: CheckConfig,
    events: Sequence[Event],
    timer: Callable[[], int] | None = None,
) -> tuple[StandstillCheck, list[int]]:
    """Feed recorded events to a fresh check as the runner does; with ``timer``, return
    the time (ns, timer units) of every ``on_pressure`` call."""
    chk = StandstillCheck(params, config, "bench", "self_check")
    on_pressure, on_position = chk.on_pressure, chk.on_position
    times: list[int] = []
    granted = False
    for ev in events:
        if not granted:  # the runner's wait for the grant
            if isinstance(ev, WindowState) and ev.granted:
                granted = True
            elif isinstance(ev, PositionSample):
                on_position(ev)
            continue
        if chk.finished:
            break
        if isinstance(ev, PressureSample):
            if timer is None:
                on_pressure(ev)
            else:
                t0 = timer()
                on_pressure(ev)
                times.append(timer() - t0)
        elif isinstance(ev, PositionSample):
            on_position(ev)
        elif isinstance(ev, WindowState):
            chk.on_window(ev.granted)
    return chk, times


def _record_calls(params: ActuatorParams, config: CheckConfig, events: list[Event]) -> list[Call]:
    """Replay once with every core call of interest recorded as (role, method, args)."""
    calls: list[Call] = []
    roles: dict[int, str] = {}
    saved: list[tuple[type, str, Any]] = []

    def wrap(cls: type, name: str) -> None:
        f = getattr(cls, name)

        def logged(self: Any, *args: Any) -> Any:
            role = roles.get(id(self))
            if role is not None:
                calls.append((role, name, args))
            return f(self, *args)

        saved.append((cls, name, f))
        setattr(cls, name, logged)

    from service.core.valve_model import ValveModel

    for cls, names in LOGGED.items():
        for name in names:
            wrap(cls, name)
    wrap(ValveModel, "command")
    wrap(ValveModel, "flow")
    init = StandstillCheck.__init__

    def init_and_name(self: StandstillCheck, *a: Any, **k: Any) -> None:
        init(self, *a, **k)
        for role, obj in core_objects(self).items():
            if obj is not None:
                roles[id(obj)] = role

    StandstillCheck.__init__ = init_and_name  # type: ignore[method-assign]
    try:
        replay(params, config, events)
    finally:
        StandstillCheck.__init__ = init  # type: ignore[method-assign]
        for cls, name, f in reversed(saved):
            setattr(cls, name, f)
    return calls


def record(name: str, config: CheckConfig, y0: float, seed: int) -> Session:
    """Run one closed-loop check on the reference bench and record its samples and calls."""
    link = SimLink(reference_bench(), y0=y0, seed=seed)
    rec = _Recorder(link)
    run_check(rec, config, "self_check", "bench")
    params = actuator_from_description(link.describe())
    return Session(name, config, params, rec.events, _record_calls(params, config, rec.events))


def _timer_overhead_ns() -> float:
    clock = time.perf_counter_ns
    samples = []
    for _ in range(20000):
        t0 = clock()
        samples.append(clock() - t0)
    return float(statistics.median(samples))


def time_calls(session: Session, role: str, method: str) -> list[float]:
    """Per-call times (ns, raw) of ``role.method`` on a fresh object replaying the session's
    calls to that object."""
    chk = StandstillCheck(session.params, session.config, "bench", "self_check")
    objs = core_objects(chk)
    clock = time.perf_counter_ns
    out: list[float] = []
    obj = objs[role]
    for r, m, args in session.calls:
        if r != role:
            continue  # the core objects are independent of one another
        f = getattr(obj, m)
        if m == method:
            t0 = clock()
            f(*args)
            out.append(clock() - t0)
        else:
            f(*args)  # a call that builds the state the timed calls see
    return out


def _stats(raw: Sequence[Sequence[float]], overhead: float) -> dict[str, float]:
    """Median over repeats of the per-call median, mean and p99 (µs), overhead removed."""
    med, mean, p99 = [], [], []
    for r in raw:
        xs = sorted(x - overhead for x in r)
        med.append(xs[len(xs) // 2])
        mean.append(sum(xs) / len(xs))
        p99.append(xs[min(len(xs) - 1, int(0.99 * len(xs)))])
    return {
        "median_us": statistics.median(med) / 1e3,
        "mean_us": statistics.median(mean) / 1e3,
        "p99_us": statistics.median(p99) / 1e3,
        "calls": float(len(raw[0])),
    }


TARGETS_US = {
    "PycnometerEstimator.update": 3.0,
    "ValveModel.command": 1.2,
    "ValveModel.flow": 0.6,
    "LinearDifferentiator.update": 0.7,
    "LevantDifferentiator.update": 0.7,
    "PaperObserver.update (eq58)": 3.0,
    "PaperObserver.update (eq50)": 3.0,
}


def end_cost(session: Session, repeats: int) -> dict[str, dict[str, float]]:
    """CPU (ms, the calling thread's) of a finished check's result and its history
    record, median and max over ``repeats``."""
    chk, _ = replay(session.params, session.config, session.events)
    report = chk.report()
    out: dict[str, list[float]] = {"CheckResult.from_report": [], "CheckStore.record_result": []}
    with tempfile.TemporaryDirectory() as d:
        store = CheckStore(Path(d) / "bench.sqlite3")
        for i in range(repeats):
            now = datetime.now(UTC)
            t0 = time.thread_time()
            result = CheckResult.from_report(report, now, now, service="bench")
            t1 = time.thread_time()
            body = {**result.to_json(), "check_id": f"bench-{i}"}
            t2 = time.thread_time()
            store.record_result(body, report.trace)
            t3 = time.thread_time()
            out["CheckResult.from_report"].append((t1 - t0) * 1e3)
            out["CheckStore.record_result"].append((t3 - t2) * 1e3)
        store.close()
    rows = len(report.trace["t"])
    return {
        k: {"median_ms": statistics.median(v), "max_ms": max(v), "trace_rows": rows}
        for k, v in out.items()
    }


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=7, help="replays per function (median)")
    ap.add_argument("--out", type=Path, default=Path("bench/out"))
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    sessions = {
        "project": record("project", project_config(), -12e-3, 1),
        "eq58": record("eq58", tuned_config("eq58"), -12e-3, 2),
        "eq50": record("eq50", tuned_config("eq50"), 8e-3, 3),
        "levant": record("levant", paper_config("eq58"), 4e-3, 4),
        "ekf": record("ekf", ekf_config(), -12e-3, 5),
    }
    # (label, session, role, method)
    rows: list[tuple[str, str, str, str]] = [
        ("PycnometerEstimator.update", "project", "estimator", "update"),
        ("PycnometerEstimator.push_flows", "project", "estimator", "push_flows"),
        ("ValveModel.command", "project", "valve_p", "command"),
        ("ValveModel.flow", "project", "valve_p", "flow"),
        ("LinearDifferentiator.update", "project", "diff_f", "update"),
        ("LevantDifferentiator.update", "levant", "diff_pt", "update"),
        ("PaperObserver.update (eq58)", "eq58", "observer", "update"),
        ("PaperObserver.update (eq50)", "eq50", "observer", "update"),
        ("PaperObserver.push_flows", "eq58", "observer", "push_flows"),
        ("EKFEstimator.update", "ekf", "estimator", "update"),
    ]
    overhead = _timer_overhead_ns()
    checks = ("project", "eq58", "eq50", "ekf")
    raw: dict[str, list[list[float]]] = {label: [] for label, *_ in rows}
    raw.update({f"StandstillCheck.on_pressure ({c})": [] for c in checks})
    gc_was = gc.isenabled()
    try:
        gc.disable()  # no collector pauses inside a timed call
        for _ in range(args.repeats):  # interleaved, so that a slow spell hits all alike
            for label, sname, role, method in rows:
                raw[label].append(time_calls(sessions[sname], role, method))
            for c in checks:
                s = sessions[c]
                times = replay(s.params, s.config, s.events, time.perf_counter_ns)[1]
                raw[f"StandstillCheck.on_pressure ({c})"].append([float(x) for x in times])
    finally:
        if gc_was:
            gc.enable()
    results = {label: _stats(r, overhead) for label, r in raw.items()}
    ends = end_cost(sessions["project"], args.repeats)

    print(f"core speed, median of {args.repeats} replays; µs per call "
          f"(timer overhead {overhead:.0f} ns removed)")  # fmt: skip
    print(f"{'function':40s} {'median':>8s} {'mean':>8s} {'p99':>8s} {'target':>7s} {'calls':>7s}")
    for label, r in results.items():
        tgt = TARGETS_US.get(label)
        ts = f"{tgt:.1f}" if tgt is not None else "-"
        print(
            f"{label:40s} {r['median_us']:8.2f} {r['mean_us']:8.2f} {r['p99_us']:8.2f} "
            f"{ts:>7s} {int(r['calls']):7d}"
        )
    rows_n = int(ends["CheckStore.record_result"]["trace_rows"])
    print(f"\na check's end (the project's check, {rows_n} trace rows); ms of CPU")
    for label, r in ends.items():
        print(f"{label:40s} {r['median_ms']:8.2f} median {r['max_ms']:8.2f} max")
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / "core_speed.json"
    payload = {
        "repeats": args.repeats,
        "timer_overhead_ns": overhead,
        "python": sys.version,
        "machine": platform.machine(),
        "service_path": str(Path(service.__file__).parent),
        "targets_us": TARGETS_US,
        "results": results,
        "check_end_ms": ends,
        "wall_s": time.perf_counter() - t_start,
    }
    path.write_text(json.dumps(payload, indent=2) + "\n")
    print(f"wrote {path} ({payload['wall_s']:.1f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
