"""Whose late tick is it: the networked adapter charges to itself the ticks its own lag made.

A late tick (no unexpired command drove the valves) after the simulator's loop stalled
comes from its catch-up, a run of samples published at once that no service could have
answered in time; a late tick while the plant keeps time is the service's. The adapter's
stats say which (``late_ticks_plant_behind``, what ``bench.fleet`` prints in brackets).
And with ``measure_latency`` a command applies from its arrival, not from when a stalled
loop of the adapter took it.
Here a responder answers every sample 3 ms after it came (within the 5 ms the adapter
grants a service): on actuator ``a`` the plant's clock jumps 100 ms (its loop stalled),
on ``b`` the responder is silent for 60 ms.
"""

from __future__ import annotations

import json
import math
import queue
import threading
import time
from typing import Any

import pytest
import zenoh

from plant_adapter.zenoh_adapter import ActuatorSpec, AdapterSettings, PlantAdapter

from ..support.zenoh_util import peer_config

pytestmark = pytest.mark.zenoh

ANSWER_AFTER_S = 3e-3
"""The responder answers each sample 3 ms after it came: on time while the plant keeps
time (commands are valid 20 ms), too slow for a catch-up run of samples."""


def _check(
    ses: zenoh.Session, adapter: PlantAdapter, aid: str, stall: list[float], fault: str
) -> dict[str, Any]:
    windows: queue.SimpleQueue[dict[str, Any]] = queue.SimpleQueue()
    samples: queue.SimpleQueue[tuple[float, int, float]] = queue.SimpleQueue()
    subs = [
        ses.declare_subscriber(
            f"plant/{aid}/window", lambda s: windows.put(json.loads(s.payload.to_bytes()))
        ),
        ses.declare_subscriber(
            f"plant/{aid}/pressure",
            lambda s: samples.put(
                (lambda o: (o["t"], o["seq"], time.monotonic()))(
                    json.loads(s.payload.to_bytes())
                )
            ),
        ),
    ]
    pub = ses.declare_publisher(f"plant/{aid}/valves", express=True)
    try:
        ses.put(f"plant/{aid}/window/request", json.dumps({"check_id": aid, "duration_s": 30.0}))
        while not (grant := windows.get(timeout=5.0))["granted"]:
            pass
        answered, t_fault = 0, math.inf
        while answered < 900:
            t, seq, arrived = samples.get(timeout=5.0)
            if t < grant["t"]:
                continue
            if (wait := arrived + ANSWER_AFTER_S - time.monotonic()) > 0.0:
                time.sleep(wait)
            if answered == 300 and t_fault == math.inf:
                t_fault = t
                if fault == "plant stalls":
                    stall[0] += 0.1  # the plant's loop finds itself 100 ms behind
            if fault == "service silent" and t_fault <= t < t_fault + 0.06:
                continue
            du = 0.2 * math.sin(2 * math.pi * 3 * t)
            pub.put(json.dumps({"t": t, "seq": seq, "u_p": 4.9 + du, "u_n": 4.9 + du,
                                "valid_for_s": 0.02}))  # fmt: skip
            answered += 1
        ses.put(f"plant/{aid}/valves/release",
                json.dumps({"t": t, "check_id": aid, "reason": "check finished"}))  # fmt: skip
        deadline = time.monotonic() + 5.0
        while adapter.stats(aid)["checks"][aid]["account"]["released_t"] is None:
            assert time.monotonic() < deadline
            time.sleep(0.01)
        out: dict[str, Any] = adapter.stats(aid)["checks"][aid]
        return out
    finally:
        pub.undeclare()  # type: ignore[no-untyped-call]
        for sub in subs:
            sub.undeclare()  # type: ignore[no-untyped-call]


def test_the_adapter_charges_its_own_lag_and_not_the_service_silence() -> None:
    stall = [0.0]
    specs = (ActuatorSpec(aid="a", y0_m=0.0, seed=1), ActuatorSpec(aid="b", y0_m=0.0, seed=2))
    settings = AdapterSettings(actuators=specs, report_interval_s=0.5)
    with zenoh.open(peer_config()) as ses:
        adapter = PlantAdapter(ses, settings, clock=lambda: time.monotonic() + stall[0]).open()
        stop = threading.Event()
        loop = threading.Thread(target=adapter.run, args=(stop,), daemon=True)
        loop.start()
        try:
            stalled = _check(ses, adapter, "a", stall, "plant stalls")
            silent = _check(ses, adapter, "b", stall, "service silent")
        finally:
            stop.set()
            loop.join(5.0)
            adapter.close()
    # the catch-up: 100 samples published in a few ms, answered 3 ms after each; the plant
    # runs past their deadlines before the answers come: its own late ticks
    assert 0 <= stalled["late_ticks_plant_behind"] <= stalled["late_ticks"]
    assert stalled["late_ticks_plant_behind"] >= 20, stalled
    # 60 ms without a command, the plant on time: ≈ 40 ticks past the deadline, the
    # service's (a stall of this host's own may excuse a few)
    assert silent["late_ticks"] - silent["late_ticks_plant_behind"] >= 25, silent


class _Sample:
    """What the adapter reads of a Zenoh sample: its key and payload."""

    def __init__(self, key: str, raw: bytes) -> None:
        self.key_expr = key
        self._raw = raw

    @property
    def payload(self) -> _Sample:
        return self

    def to_bytes(self) -> bytes:
        return self._raw


class _Fifo:
    def __init__(self, items: list[_Sample]) -> None:
        self.items = items

    def try_recv(self) -> _Sample | None:
        return self.items.pop(0) if self.items else None


@pytest.mark.parametrize("stamped", [True, False])
def test_a_command_applies_from_its_arrival_not_from_a_stalled_loop(stamped: bool) -> None:
    """With ``measure_latency`` the adapter applies a command from the arrival Zenoh's
    callback stamped: a command that came 1 ms after its sample, taken by a loop that
    stalled 30 ms meanwhile, is in time (its deadline is 20 ms); without the stamp it would
    read as 30 ms late and be dropped."""
    wall = [100.0]
    settings = AdapterSettings(
        actuators=(ActuatorSpec(aid="a", y0_m=0.0, seed=1),), measure_latency=True
    )
    with zenoh.open(peer_config()) as ses:
        adapter = PlantAdapter(ses, settings, clock=lambda: wall[0]).open()
        try:
            s = adapter._by_aid["a"]
            st = s.current = s.stats_for("c")
            adapter._epoch = 0.0  # plant time = wall time, on schedule
            s.last_t = s.last_wall = 100.0  # sample 41 published at 100.0
            s.pub_seq[41], s.pub_wall[41] = 41, 100.0
            cmd = _Sample(
                "plant/a/valves",
                b'{"t":100.0,"seq":41,"u_p":5.0,"u_n":5.0,"valid_for_s":0.02}',
            )
            wall[0] = 100.001
            if stamped:
                adapter._on_arrival()(cmd)  # type: ignore[arg-type]
            wall[0] = 100.031  # the loop stalled; it takes the command now
            adapter._valves_sub = _Fifo([cmd])
            adapter._drain()
            (at, deadline, *_), = adapter._commands[s.index]
        finally:
            adapter.close()
    assert deadline == pytest.approx(100.02)
    assert st.drain_latencies == [pytest.approx(0.031)]  # when the loop took it
    if stamped:
        assert at == pytest.approx(100.001) and st.missed == 0
        assert st.latencies == [pytest.approx(0.001)]
    else:
        assert at == pytest.approx(100.031) and st.missed == 1
