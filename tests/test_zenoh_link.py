"""ZenohLink on one loopback session: decode, drop and count, plant-time order, interrupt."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator

import pytest
import zenoh

from service.core.types import PositionSample, PressureSample, WindowState
from service.protocol import encode_position, encode_pressure, encode_window
from service.transport.zenoh_link import ZenohLink

from .zenoh_util import free_port, peer_config

pytestmark = pytest.mark.zenoh


@pytest.fixture()
def sessions() -> Iterator[tuple[zenoh.Session, zenoh.Session]]:
    port = free_port()
    with zenoh.open(peer_config(listen=[port])) as a, zenoh.open(peer_config(connect=[port])) as b:
        yield a, b


def _wait_matching(pub_session: zenoh.Session, key: str) -> None:
    """Wait (on the publisher's matching listener) until a subscriber matches ``key``."""
    pub = pub_session.declare_publisher(key)
    matched = threading.Event()
    listener = pub.declare_matching_listener(
        lambda status: matched.set() if status.matching else None
    )
    if pub.matching_status.matching:
        matched.set()
    assert matched.wait(5.0), f"no subscriber on {key}"
    listener.undeclare()  # type: ignore[no-untyped-call]
    pub.undeclare()  # type: ignore[no-untyped-call]


def test_link_orders_by_plant_time_and_drops_garbage(
    sessions: tuple[zenoh.Session, zenoh.Session],
) -> None:
    svc, plant = sessions
    with ZenohLink(svc, "a1") as link:
        _wait_matching(plant, "plant/a1/pressure")
        _wait_matching(plant, "plant/a1/position")
        _wait_matching(plant, "plant/a1/window")
        # the position stream overtakes the pressure stream
        plant.put("plant/a1/position", encode_position(PositionSample(0.002, "absolute", 0.0)))
        plant.put("plant/a1/window", encode_window(WindowState(0.002, True)))
        plant.put("plant/a1/pressure", b"\x00garbage")
        plant.put("plant/a1/pressure", b'{"t": NaN, "seq": 1, "p_p": 1e5, "p_n": 1e5}')
        plant.put("plant/a1/window", b'{"t": 1.0, "granted": "yes"}')
        for k in range(3):
            plant.put(
                "plant/a1/pressure", encode_pressure(PressureSample(0.001 * k, k, 1.0e5, 1.0e5))
            )
        got = []
        while len(got) < 5:
            ev = link.next_event(5.0)
            assert ev is not None, got
            got.append(ev)
        ts = [e.t for e in got]
        assert ts == sorted(ts), got
        assert isinstance(got[-1], (PositionSample, WindowState))
        # the window key has its own subscriber: its drop may land after the 5 events
        deadline = time.monotonic() + 5.0
        while len(link.drop_counts()) < 3 and time.monotonic() < deadline:
            time.sleep(0.005)
        assert link.drop_counts() == {
            "plant/a1/pressure|not UTF-8 JSON": 1,
            "plant/a1/pressure|field 't' is not finite": 1,
            "plant/a1/window|field 'granted' must be a boolean": 1,
        }
        assert link.pressure_backlog() == 0


def test_interrupt_wakes_a_waiting_next_event(
    sessions: tuple[zenoh.Session, zenoh.Session],
) -> None:
    svc, _ = sessions
    with ZenohLink(svc, "a2") as link:
        threading.Timer(0.05, link.interrupt, args=("gone",)).start()
        t0 = time.monotonic()
        assert link.next_event(5.0) is None
        assert time.monotonic() - t0 < 2.0 and link.interrupted() == "gone"
