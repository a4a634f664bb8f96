"""The networked adapter in this process: plant-file keys for loads and resting states, and
its ``stats`` (loop timing, per-check accounts with late ticks) after a commanded window."""

from __future__ import annotations

import json
import math
import queue
import threading
import time

import pytest
import zenoh

from plant_adapter.cli import settings_from_toml
from plant_adapter.zenoh_adapter import ActuatorSpec, AdapterSettings, PlantAdapter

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
    settings = AdapterSettings(actuators=specs, report_interval_s=0.5)
    with zenoh.open(peer_config()) as ses:
        adapter = PlantAdapter(ses, settings).open()
        stop = threading.Event()
        loop = threading.Thread(target=adapter.run, args=(stop,), daemon=True)
        windows: queue.SimpleQueue[dict[str, object]] = queue.SimpleQueue()
        samples: queue.SimpleQueue[tuple[float, int]] = queue.SimpleQueue()
        sub_w = ses.declare_subscriber(
            "plant/w/window", lambda s: windows.put(json.loads(s.payload.to_bytes()))
        )
        sub_p = ses.declare_subscriber(
            "plant/a/pressure",
            lambda s: samples.put((json.loads(s.payload.to_bytes())["t"],
                                   json.loads(s.payload.to_bytes())["seq"])),
        )  # fmt: skip
        loop.start()
        try:
            ses.put("plant/a/window/request", json.dumps({"check_id": "c1", "duration_s": 30.0}))
            sent, t_first = 0, None
            while sent < 600:  # answer 600 samples, as a service does
                t, seq = samples.get(timeout=5.0)
                t_first = t if t_first is None else t_first
                if adapter.stats("a")["granted"]:
                    du = 0.2 * math.sin(2 * math.pi * 3 * t)
                    ses.put(
                        "plant/a/valves",
                        json.dumps({"t": t, "seq": seq, "u_p": 4.9 + du, "u_n": 4.9 + du,
                                    "valid_for_s": 0.02}),
                    )  # fmt: skip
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
            win = windows.get(timeout=5.0)
        finally:
            stop.set()
            loop.join(5.0)
            sub_w.undeclare()  # type: ignore[no-untyped-call]
            sub_p.undeclare()  # type: ignore[no-untyped-call]
            adapter.close()
    chk = st["checks"]["c1"]
    acc = chk["account"]
    assert chk["commands_received"] == 600
    assert 595 <= st["counters"]["commands"] <= 600  # a release drops what is still pending
    assert acc["release_reason"] == "check finished" and acc["first_command_t"] > 0.0
    assert 0 <= chk["late_ticks"] == acc["late_ticks"] <= acc["ticks"]
    assert 590 <= acc["ticks"] <= 620  # one per sample from the first command to the release
    assert chk["latency"]["n"] > 500 and chk["latency"]["median_s"] < 0.05
    lp = st["loop"]
    assert lp["actuators"] == 2 and lp["ticks"] > 0 and lp["tick_us"]["median"] > 0.0
    assert st["real_time_factor"] is not None and 0.2 < st["real_time_factor"] < 1.2
    assert st["true_y_m"] == 0.0 and st["mode"] in ("handback", "vent")
    assert win["load_n"] == -400.0  # the weighted actuator declares its load
