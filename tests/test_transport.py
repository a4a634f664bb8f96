"""The networked part without a network: keys, settings, config, runner batching, adapter core."""

from __future__ import annotations

import argparse
import json
import math
from collections import deque
from collections.abc import Mapping
from typing import Any

import pytest

from plant_adapter.cli import add_plant_parser, settings_from_args, settings_from_toml
from plant_adapter.sim.adapter_core import LinkSettings, SimActuator
from plant_adapter.sim.config import reference_bench
from plant_adapter.sim.inprocess import SimLink
from service.core.presets import preset
from service.core.types import PositionSample, PressureSample, ValveCommand, WindowState
from service.link import ActuatorLink, BatchingLink, Event
from service.protocol.keys import DiagKeys, PlantKeys, validate_prefix, validate_selector
from service.protocol.zenoh_config import ZenohOptions, build_config, options_from_args
from service.runner import RunSettings, run_check
from service.serve_cli import add_serve_parser
from service.service_settings import deep_merge, settings_from_mapping


def test_keys_follow_the_protocol_and_the_prefixes() -> None:
    k = PlantKeys()
    assert k.token("press-7") == "plant/press-7"
    assert k.tokens() == "plant/*"
    assert [k.pressure("a"), k.position("a"), k.window("a")] == [
        "plant/a/pressure",
        "plant/a/position",
        "plant/a/window",
    ]
    assert [k.window_request("a"), k.valves("a"), k.release("a"), k.info("a")] == [
        "plant/a/window/request",
        "plant/a/valves",
        "plant/a/valves/release",
        "plant/a/info",
    ]
    assert k.aid_of_token("plant/press-7") == "press-7"
    assert k.aid_of_token("plant/press-7/x") is None and k.aid_of_token("other/a") is None
    d = DiagKeys("site-3/diag")
    assert d.check("a") == "site-3/diag/a/check"
    assert d.service_token("svc-1") == "site-3/diag/service/svc-1"
    assert d.aid_of("site-3/diag/a/result/latest", "result/latest") == "a"
    assert d.aid_of("site-3/diag/*/check", "check") is None
    assert PlantKeys("cell/plant").tokens("press-$*") == "cell/plant/press-$*"


@pytest.mark.parametrize("bad", ["", "a/", "/a", "a//b", "a/*", "a$", "a?b", "a#", "a b"])
def test_bad_prefixes_are_refused(bad: str) -> None:
    with pytest.raises(ValueError):
        validate_prefix(bad)


@pytest.mark.parametrize("bad", ["", "**", "a/b", "a*", "a b"])
def test_bad_selectors_are_refused(bad: str) -> None:
    with pytest.raises(ValueError):
        validate_selector(bad)


@pytest.mark.parametrize("bad", ["x y", "a" * 65, "a/b", ""])
def test_bad_actuator_ids_are_refused(bad: str) -> None:
    with pytest.raises(ValueError):
        PlantKeys().pressure(bad)


def test_service_settings_from_toml_tables() -> None:
    s = settings_from_mapping(
        {
            "instance": "diag-1",
            "keys": {"plant": "cell/plant", "diag": "cell/diag"},
            "actuators": {
                "serve": ["press-$*", "lift-2"],
                "overrides": {
                    "*": {"cylinder": {"static_friction_min_n": 100.0}},
                    "press-7": {"cylinder": {"half_stroke_m": 0.03}},
                },
            },
            "check": {
                "preset": "tuned",
                "window_timeout_s": 2,
                "config": {
                    "max_excite_s": 6,
                    "guards": {"timeout_s": 12.0},
                },
            },
            "health": {"interval_s": 5, "maintenance_after_aborts": 2},
            "live": {"rate_hz": 25},
        }
    )
    assert s.plant_keys.tokens("x") == "cell/plant/x" and s.serve == ("press-$*", "lift-2")
    cfg = s.check_config()
    assert cfg.max_excite_s == 6.0 and cfg.guards.timeout_s == 12.0
    assert (
        s.run.window_timeout_s == 2.0 and s.run.silence_timeout_s == RunSettings().silence_timeout_s
    )
    d = s.description_for("press-7", {"cylinder": {"half_stroke_m": 0.025, "piston_area_m2": 1.0}})
    assert d["cylinder"] == {
        "half_stroke_m": 0.03,
        "piston_area_m2": 1.0,
        "static_friction_min_n": 100.0,
    }
    assert s.health_interval_s == 5.0 and s.maintenance_after_aborts == 2


@pytest.mark.parametrize(
    "doc",
    [
        {"bogus": 1},
        {"check": {"config": {"no_such_field": 1}}},
        {"check": {"config": {"guards": {"timeout_s": "long"}}}},
        {"check": {"preset": "nope"}},
        {"actuators": {"serve": ["a/b"]}},
        {"health": {"interval_s": 30}},
        {"keys": {"plant": "pl*nt"}},
    ],
)
def test_service_settings_refuse_what_they_do_not_know(doc: Mapping[str, Any]) -> None:
    with pytest.raises(ValueError):
        settings_from_mapping(doc)


def test_deep_merge_leaves_its_arguments_alone() -> None:
    a = {"x": {"y": 1, "z": 2}}
    b = {"x": {"y": 3}, "w": 4}
    assert deep_merge(a, b) == {"x": {"y": 3, "z": 2}, "w": 4}
    assert a == {"x": {"y": 1, "z": 2}}


def test_zenoh_config_overrides_like_the_zenoh_examples() -> None:
    conf = build_config(
        ZenohOptions(
            mode="peer",
            connect=["tcp/127.0.0.1:7450"],
            listen=["tcp/127.0.0.1:7451"],
            no_multicast_scouting=True,
            extra=(("transport/link/tx/lease", "3000"),),
        )
    )
    assert json.loads(conf.get_json("mode")) == "peer"
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7450"]
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7451"]
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("transport/link/tx/lease")) == 3000


def test_cli_parsers_register_the_zenoh_conventions() -> None:
    ap = argparse.ArgumentParser()
    sub = ap.add_subparsers(dest="cmd")
    add_serve_parser(sub)
    add_plant_parser(sub)
    a = ap.parse_args(
        [
            "serve",
            "-m",
            "client",
            "-e",
            "tcp/10.0.0.1:7447",
            "-e",
            "tcp/10.0.0.2:7447",
            "--no-multicast-scouting",
            "--settings",
            "s.toml",
        ]
    )
    o = options_from_args(a)
    assert o.mode == "client" and list(o.connect or []) == [
        "tcp/10.0.0.1:7447",
        "tcp/10.0.0.2:7447",
    ]
    assert o.no_multicast_scouting and a.settings == "s.toml"
    p = ap.parse_args(["plant", "-l", "tcp/0.0.0.0:7447", "--count", "3", "--aid", "sim"])
    st = settings_from_args(p)
    assert [x.aid for x in st.actuators] == ["sim-0", "sim-1", "sim-2"]
    assert len({x.y0_m for x in st.actuators}) == 3  # seeded random positions


def test_plant_toml_settings() -> None:
    st = settings_from_toml(
        {
            "prefix": "cell/plant",
            "position_rate_hz": 200,
            "defaults": {"window_policy": "busy"},
            "actuator": [
                {
                    "aid": "a",
                    "y_m": -0.01,
                    "incremental_offset_m": 0.002,
                    "changes": {"valve_p": {"gain_error": 0.03}},
                },
                {
                    "aid": "b",
                    "sensor": "absolute",
                    "absolute_bias_m": 0.0015,
                    "window_policy": "never",
                },
            ],
        }
    )
    a, b = st.actuators
    assert a.window_policy == "busy" and b.window_policy == "never"
    assert a.plant_config().valve_p.gain_error == 0.03
    assert a.plant_config().sensors.incremental_offset_m == 0.002
    assert b.plant_config().sensors.position_kind == "absolute"
    assert st.link.position_rate_hz == 200.0 and st.prefix == "cell/plant"
    with pytest.raises(ValueError):
        settings_from_toml({"actuator": [{"aid": "a", "bogus": 1}]})
    with pytest.raises(ValueError):
        settings_from_toml({"actuator": [{"aid": "a"}, {"aid": "a"}]})


class _Bursty:
    """A batching link: the in-process plant, with the events handed over in bursts."""

    def __init__(self, inner: SimLink, burst: int) -> None:
        self.inner = inner
        self.burst = burst
        self.queue: deque[Event] = deque()
        self.sent: list[ValveCommand] = []
        self.processed: list[int] = []

    def describe(self) -> Mapping[str, Any]:
        return self.inner.describe()

    def request_window(self, check_id: str, duration_s: float) -> None:
        self.inner.request_window(check_id, duration_s)

    def next_event(self, timeout_s: float) -> Event | None:
        if not self.queue:
            n_p = 0
            while n_p < self.burst:
                ev = self.inner.next_event(timeout_s)
                assert ev is not None
                self.queue.append(ev)
                n_p += isinstance(ev, PressureSample)
        ev = self.queue.popleft()
        if isinstance(ev, PressureSample):
            self.processed.append(ev.seq)
        return ev

    def pressure_backlog(self) -> int:
        return sum(isinstance(e, PressureSample) for e in self.queue)

    def send_valves(self, cmd: ValveCommand) -> None:
        self.sent.append(cmd)
        self.inner.send_valves(cmd)

    def release(self, check_id: str, reason: str) -> None:
        self.inner.release(check_id, reason)


def test_runner_processes_every_queued_sample_but_commands_only_the_newest() -> None:
    link = _Bursty(SimLink(reference_bench(), y0=-4e-3, seed=3), burst=4)
    assert isinstance(link, BatchingLink) and isinstance(link, ActuatorLink)
    rep = run_check(link, preset("project", "eq58"), "homing", "burst")
    assert rep.counters["samples"] == rep.counters["commands"] > 1000
    assert rep.counters["commands_superseded"] > 0.5 * rep.counters["commands"]
    assert len(link.sent) + rep.counters["commands_superseded"] <= rep.counters["commands"]
    # each command answers the newest sample of its burst
    sent = {c.seq for c in link.sent}
    seqs = link.processed
    newest = {seqs[i] for i in range(3, len(seqs), 4)}
    assert sent <= newest
    assert not isinstance(SimLink(reference_bench()), BatchingLink)  # in-process: unchanged


def test_runner_cancel_aborts_with_the_reason_and_releases() -> None:
    link = SimLink(reference_bench(), y0=0.0, seed=1)
    n = {"calls": 0}

    def cancel() -> str | None:
        n["calls"] += 1
        return "actuator gone" if n["calls"] > 300 else None

    rep = run_check(link, preset("project", "eq58"), "homing", "c", cancel=cancel)
    assert rep.outcome.value == "aborted" and rep.reason == "actuator gone"
    assert link.released_reasons == ["actuator gone"] and not link.granted


def test_run_settings_window_timeout_with_cancel_before_grant() -> None:
    link = SimLink(reference_bench(), settings=LinkSettings(window_policy="never"))
    rep = run_check(
        link,
        preset("project", "eq58"),
        "homing",
        "w",
        settings=RunSettings(window_timeout_s=0.2),
        cancel=lambda: "stop",
    )
    assert rep.outcome.value == "aborted" and rep.reason == "stop"


def _cmd(t: float, seq: int, u: float = 5.5, valid: float = 0.02) -> ValveCommand:
    return ValveCommand(t=t, seq=seq, u_p=u, u_n=u, valid_for_s=valid)


def test_adapter_core_deadline_late_clamp_and_duration() -> None:
    core = SimActuator(reference_bench(), settings=LinkSettings(grant_delay_s=0.0))
    core.request_window("c", 0.5)
    core.advance_to(0.001)
    evs = core.emit_due()
    assert any(isinstance(e, WindowState) and e.granted for e in evs) and core.granted
    core.submit(_cmd(0.001, 1, u=12.0), 0.0015)  # clamped
    core.submit(_cmd(0.0, 0, valid=0.001), 0.003)  # arrives after its deadline
    core.advance_to(0.004)
    assert core.counters["commands"] == 1 and core.counters["clamped"] == 1
    assert core.counters["late"] == 1
    assert math.isclose(float(core.plant.u_p[0]), 10.0)
    core.advance_to(0.03)  # past the deadline: closed centre
    assert core.counters["expired"] == 1 and math.isclose(float(core.plant.u_p[0]), 5.0)
    events: list[Event] = []
    while core.granted:  # the requested 0.5 s end the window
        core.advance_to(core.next_due())
        events += core.outbox + core.emit_due()
        core.outbox.clear()
    assert core.released_reasons and not core.controlled
    assert any(isinstance(e, WindowState) and not e.granted for e in events)


def test_adapter_core_idle_and_active_substeps() -> None:
    core = SimActuator(
        reference_bench(),
        settings=LinkSettings(idle_integration_dt_s=1e-3, active_integration_dt_s=2e-4),
    )
    assert core.plant.config.integration_dt_s == 1e-3
    core.request_window("c", 1.0)
    assert core.plant.config.integration_dt_s == 2e-4
    core.release("done")
    assert core.plant.config.integration_dt_s == 1e-3


def test_samples_decoded_by_the_plant_side_helpers_roundtrip() -> None:
    s = PressureSample(t=0.1 + 0.2, seq=3, p_p=101325.0, p_n=1.0e5)
    raw = f'{{"t":{s.t!r},"seq":{s.seq},"p_p":{s.p_p!r},"p_n":{s.p_n!r}}}'.encode()
    from service.protocol import decode_pressure

    assert decode_pressure(raw) == s
    assert isinstance(PositionSample(t=0.0, kind="absolute", value=0.0), PositionSample)
