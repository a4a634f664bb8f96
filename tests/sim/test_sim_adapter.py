"""The networked adapter in this process: plant-file keys for loads and resting states, its
fast command decoder against the strict one, and its ``stats`` (loop timing, per-check
accounts with late ticks, latencies at arrival and at the loop, drops) after a commanded
window."""

from __future__ import annotations

import json
import math
import queue
import threading
import time
from typing import Any

import numpy as np
import pytest
import zenoh
from hypothesis import given
from hypothesis import settings as hypothesis_settings
from hypothesis import strategies as st

from plant_adapter.cli import settings_from_toml
from plant_adapter.zenoh_adapter import ActuatorSpec, AdapterSettings, PlantAdapter, parse_valves
from service.core.errors import SampleError
from service.protocol import decode_valves

from ..support.zenoh_util import peer_config


def test_plant_file_loads_resting_states_and_old_adapters() -> None:
    st = settings_from_toml(
        {
            "active_integration_dt_s": 1e-4,
            "declare_load": True,
            "report_interval_s": 2.0,
            "actuator": [
                {"aid": "lift", "load_n": -500.0, "idle_mode": "hold", "rest_mean_pa": 3.5e5},
                {"aid": "clamp", "idle_mode": "hold", "rest_force_n": 96, "declare_load": False},
                {"aid": "plain"},
            ],
        }
    )
    lift, clamp, plain = st.actuators
    assert st.link.active_integration_dt_s == 1e-4 and st.report_interval_s == 2.0
    assert not st.measure_latency
    assert settings_from_toml({"measure_latency": True, "actuator": [{"aid": "x"}]}).measure_latency
    with pytest.raises(ValueError):
        settings_from_toml({"measure_latency": 1, "actuator": [{"aid": "x"}]})
    assert lift.plant_config().external_force_n == -500.0
    ls = lift.link_settings(st.link)
    assert ls.idle_mode == "hold" and ls.rest_mean_pa == 3.5e5 and ls.declare_load
    cs = clamp.link_settings(st.link)
    assert cs.rest_force_n == 96.0 and not cs.declare_load
    assert plain.link_settings(st.link).idle_mode == "vent"
    with pytest.raises(ValueError):
        settings_from_toml({"actuator": [{"aid": "x", "declare_load": "yes"}]})
    with pytest.raises(ValueError):
        ActuatorSpec(aid="x", idle_mode="float")  # type: ignore[arg-type]


def test_adapter_stats_after_a_commanded_window() -> None:
    specs = (
        ActuatorSpec(aid="a", y0_m=0.0, seed=1),  # equal chambers: equal commands, no force
        ActuatorSpec(aid="w", y0_m=-0.01, seed=2, load_n=-400.0, idle_mode="hold"),
    )
    settings = AdapterSettings(actuators=specs, report_interval_s=0.5, measure_latency=True)
    broken = [  # each dropped and counted, never applied
        b"{oops",
        b'{"t": 0.1, "seq": 1, "u_p": NaN, "u_n": 5.0, "valid_for_s": 0.02}',
        b'{"t": 0.1, "seq": 1, "u_p": 5.0, "valid_for_s": 0.02}',
        b'{"t": 0.1, "seq": true, "u_p": 5.0, "u_n": 5.0, "valid_for_s": 0.02}',
        b'{"t": 0.1, "seq": 1, "u_p": 1e4, "u_n": 5.0, "valid_for_s": 0.02}',
    ]
    with zenoh.open(peer_config()) as ses:
        adapter = PlantAdapter(ses, settings).open()
        stop = threading.Event()
        loop = threading.Thread(target=adapter.run, args=(stop,), daemon=True)
        windows: dict[str, queue.SimpleQueue[dict[str, Any]]] = {
            "a": queue.SimpleQueue(),
            "w": queue.SimpleQueue(),
        }
        samples: queue.SimpleQueue[tuple[float, int]] = queue.SimpleQueue()
        sub_w = ses.declare_subscriber(
            "plant/*/window",
            lambda s: windows[str(s.key_expr).split("/")[1]].put(json.loads(s.payload.to_bytes())),
        )
        sub_p = ses.declare_subscriber(
            "plant/a/pressure",
            lambda s: samples.put((json.loads(s.payload.to_bytes())["t"],
                                   json.loads(s.payload.to_bytes())["seq"])),
        )  # fmt: skip
        loop.start()
        try:
            ses.put("plant/a/window/request", json.dumps({"check_id": "c1", "duration_s": 30.0}))
            while not (grant := windows["a"].get(timeout=5.0))["granted"]:
                pass
            sent = 0
            while sent < 600:  # answer 600 samples from the grant on, as a service does
                t, seq = samples.get(timeout=5.0)
                if t >= grant["t"]:
                    du = 0.2 * math.sin(2 * math.pi * 3 * t)
                    if sent == 300:  # integers: the strict decoder's path, applied
                        cmd = {"t": t, "seq": seq, "u_p": 5, "u_n": 5, "valid_for_s": 0.02}
                    else:
                        cmd = {"t": t, "seq": seq, "u_p": 4.9 + du, "u_n": 4.9 + du,
                               "valid_for_s": 0.02}  # fmt: skip
                    ses.put("plant/a/valves", json.dumps(cmd))
                    if sent in (100, 101, 102, 103, 104):
                        ses.put("plant/a/valves", broken[sent - 100])
                    sent += 1
            ses.put(
                "plant/a/valves/release",
                json.dumps({"t": t, "check_id": "c1", "reason": "check finished"}),
            )
            deadline = time.monotonic() + 5.0
            while adapter.stats("a")["counters"]["releases"] == 0:
                assert time.monotonic() < deadline
                time.sleep(0.01)
            st = adapter.stats("a")
            win = windows["w"].get(timeout=5.0)
        finally:
            stop.set()
            loop.join(5.0)
            sub_w.undeclare()  # type: ignore[no-untyped-call]
            sub_p.undeclare()  # type: ignore[no-untyped-call]
            adapter.close()
    chk = st["checks"]["c1"]
    acc = chk["account"]
    assert chk["commands_received"] == 600 == st["received"]["valves"]
    # every command is applied or, arriving after its deadline (this host stalls the test's
    # own responder now and then), counted late and not applied (PROTOCOL.md); a release
    # drops what is still pending
    applied, late = st["counters"]["commands"], st["counters"]["late"]
    assert 595 <= applied + late <= 600, st["counters"]
    assert applied >= 300, st["counters"]  # the applied path itself works
    assert st["counters"]["clamped"] == 0  # the out-of-range one was not applied
    assert sum(st["dropped"].values()) == len(broken)
    assert all(k.startswith("plant/a/valves|") for k in st["dropped"])
    assert acc["release_reason"] == "check finished" and acc["first_command_t"] > 0.0
    assert 0 <= chk["late_ticks"] == acc["late_ticks"] <= acc["ticks"]
    assert 590 <= acc["ticks"] <= 620  # one per sample from the first command to the release
    lat, drain = chk["latency"], chk["latency_drain"]  # at arrival; when the loop took it
    assert st["measure_latency"] and lat["n"] > 500 and drain["n"] > 500
    assert 0.0 < lat["median_s"] <= drain["median_s"] < 0.05
    lp = st["loop"]
    assert lp["actuators"] == 2 and lp["ticks"] > 0 and lp["tick_us"]["median"] > 0.0
    assert st["real_time_factor"] is not None and 0.2 < st["real_time_factor"] < 1.2
    assert lp["real_time_factor_min"] <= st["real_time_factor"]
    assert st["true_y_m"] == 0.0 and st["mode"] in ("handback", "vent")
    assert win["load_n"] == -400.0  # the weighted actuator declares its load


def _strict(raw: bytes) -> tuple[float, int, float, float, float] | None:
    try:
        return tuple(decode_valves(raw))  # type: ignore[return-value]
    except SampleError:
        return None


def _agrees(raw: bytes) -> tuple[float, int, float, float, float] | None:
    """parse_valves takes a subset of what decode_valves takes, with the same values."""
    fast = parse_valves(raw)
    if fast is not None:
        assert repr(fast) == repr(_strict(raw)), raw  # repr: -0.0, int against float
    return fast


VALID = b'{"t":12.345,"seq":12345,"u_p":5.123456789012345,"u_n":4.87654321,"valid_for_s":0.02}'

_value = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(min_value=-2e3, max_value=2e3),
    st.integers(min_value=-(2**70), max_value=2**70),
    st.booleans(),
    st.none(),
    st.text(max_size=4),
    st.lists(st.integers(), max_size=2),
)


@hypothesis_settings(max_examples=600, deadline=None, derandomize=True)
@given(
    fields=st.dictionaries(
        st.sampled_from(["t", "seq", "u_p", "u_n", "valid_for_s", "x"]), _value, max_size=6
    ),
    pad=st.sampled_from(["", " ", "\n"]),
)
def test_fast_command_decoder_takes_a_subset_of_the_strict_one(
    fields: dict[str, object], pad: str
) -> None:
    base: dict[str, object] = {"t": 1.5, "seq": 7, "u_p": 5.1, "u_n": 4.9, "valid_for_s": 0.02}
    raw = (pad + json.dumps({**base, **fields}, allow_nan=True) + pad).encode()
    _agrees(raw)


def test_fast_command_decoder_on_the_usual_form_and_broken_ones() -> None:
    assert _agrees(VALID) == (12.345, 12345, 5.123456789012345, 4.87654321, 0.02)
    # the strict decoder takes these, the fast one leaves them to it
    for ok in (
        b' {"t":1.0,"seq":1,"u_p":5.0,"u_n":5.0,"valid_for_s":0.02}',
        b'{"t":1,"seq":1,"u_p":5,"u_n":5.0,"valid_for_s":0.02}',
        b'{"t":1.0,"seq":1.0,"u_p":5.0,"u_n":5.0,"valid_for_s":0.02}',
    ):
        assert parse_valves(ok) is None and _strict(ok) is not None
    rng = np.random.default_rng(5)
    for _ in range(3000):  # byte-level damage: never a value the strict decoder does not give
        b = bytearray(VALID)
        for _ in range(int(rng.integers(1, 4))):
            k = int(rng.integers(0, len(b)))
            op = rng.integers(0, 3)
            if op == 0:
                b[k] = int(rng.integers(0, 256))
            elif op == 1:
                del b[k]
            else:
                b.insert(k, int(rng.choice(list(b'0123456789.,:{}"eE-+ NaInfity'))))
        _agrees(bytes(b))
    for bad in (b"", b"[]", b"{", VALID + b"x", VALID[:-1], b'{"t":NaN' + VALID[11:]):
        assert parse_valves(bad) is None
