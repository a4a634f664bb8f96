"""The networked part without a network: keys, config, CLI parsers, the driver's batching,
the in-process runner, adapter core. (The settings are tested in ``test_settings.py``.)"""

from __future__ import annotations

import argparse
import json
import math

import pytest

from plant_adapter.cli import add_plant_parser, settings_from_toml
from plant_adapter.cli import settings_from_args as plant_settings_from_args
from plant_adapter.sim.adapter_core import LinkSettings, SimActuator
from plant_adapter.sim.config import reference_bench
from plant_adapter.sim.inprocess import SimLink
from service.cli.serve import add_serve_parser, settings_from_args
from service.core.check import CheckReport
from service.core.params import actuator_from_description
from service.core.presets import preset
from service.core.types import PositionSample, PressureSample, ValveCommand, WindowState
from service.engine.driver import CheckJob
from service.link import ActuatorLink, Event, LinkPoller, PollingLink, SideEvent
from service.protocol.keys import DiagKeys, PlantKeys, validate_prefix, validate_selector
from service.protocol.zenoh_config import ZenohOptions, build_config, options_from_args
from service.runner import RunSettings, run_check
from tests.support.drive import drive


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
    # the flags land in the settings' sections, over the file and the environment
    b = ap.parse_args(["serve", "-m", "client", "-e", "tcp/127.0.0.1:7447", "--instance",
                       "svc-9", "--http-port", "0", "--no-http"])  # fmt: skip
    s = settings_from_args(b)
    assert s.zenoh.mode == "client" and s.zenoh.connect == ["tcp/127.0.0.1:7447"]
    assert s.instance == "svc-9" and s.http.port == 0 and not s.http.enabled
    p = ap.parse_args(["plant", "-l", "tcp/0.0.0.0:7447", "--count", "3", "--aid", "sim"])
    st = plant_settings_from_args(p)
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


class _Bursty(LinkPoller):
    """The in-process plant, drained in bursts: what the loop finds after a host stall."""

    def __init__(self, link: SimLink, burst: int) -> None:
        super().__init__(link)
        self.burst = burst
        self.sent: list[ValveCommand] = []
        self.processed: list[int] = []

    def drain(self) -> tuple[list[PressureSample], list[SideEvent]]:
        pressure: list[PressureSample] = []
        side: list[SideEvent] = []
        while len(pressure) < self.burst:
            p, s = super().drain()
            if not p and not s:
                break  # silent
            pressure += p
            side += s
        self.processed += [s.seq for s in pressure]
        return pressure, side

    def send_valves(self, cmd: ValveCommand) -> None:
        self.sent.append(cmd)
        super().send_valves(cmd)


def test_driver_processes_every_sample_of_a_burst_but_commands_only_the_newest() -> None:
    link = SimLink(reference_bench(), y0=-4e-3, seed=3)
    poller = _Bursty(link, burst=4)
    assert isinstance(poller, PollingLink)
    params = actuator_from_description(link.describe())
    job = CheckJob("burst", params.aid, "homing", params, preset("project", "eq58"))
    fin = drive(poller, job)
    rep: CheckReport = fin.report
    assert rep.outcome.value == "ok", rep.reason
    assert rep.y_hat_m is not None and abs(rep.y_hat_m - link.true_y) <= 0.3e-3
    assert rep.counters["samples"] == rep.counters["commands"] > 1000
    assert fin.link["commands_superseded"] > 0.5 * rep.counters["commands"]
    assert fin.link["max_batch"] == 4 and fin.link["commands_sent"] == len(poller.sent)
    assert len(poller.sent) + fin.link["commands_superseded"] <= rep.counters["commands"]
    # each command answers the newest sample of its burst, unless that one was held back
    # as suspect (off its one-step prediction: it waits for the next sample, in the next
    # burst; two-level checks meet a few where the holds of a burst bend the pressures)
    sent = {c.seq for c in poller.sent}
    seqs = poller.processed
    newest = {seqs[i] for i in range(3, len(seqs), 4)}
    held_back = sorted(sent - newest)
    assert all(s + 1 in newest for s in held_back), held_back
    assert len(held_back) <= rep.counters["suspect_samples"], (held_back, rep.counters)
    assert isinstance(link, ActuatorLink) and not isinstance(link, PollingLink)


def test_runner_in_process_answers_every_sample() -> None:
    link = SimLink(reference_bench(), y0=-4e-3, seed=3)
    sent: list[int] = []
    send = link.send_valves

    def record(cmd: ValveCommand) -> None:
        sent.append(cmd.seq)
        send(cmd)

    link.send_valves = record  # type: ignore[method-assign]
    rep = run_check(link, preset("project", "eq58"), "homing", "plain")
    assert rep.outcome.value == "ok" and rep.y_hat_m is not None
    assert abs(rep.y_hat_m - link.true_y) <= 0.3e-3
    assert rep.counters["link_max_batch"] == 1 and rep.counters["link_commands_superseded"] == 0
    # one command per sample, in order; none skipped but those the check held back itself
    c = rep.counters
    assert len(sent) == c["link_commands_sent"] > 1000
    assert sent == sorted(set(sent))
    skipped = (sent[-1] - sent[0] + 1) - len(sent)
    assert skipped <= c.get("suspect_samples", 0) + c.get("held_samples", 0), (skipped, c)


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


@pytest.mark.parametrize(
    "raw",
    [
        b"[" * 100_000 + b"]" * 100_000,  # nested beyond the JSON module's recursion
        b'{"t": 1.0, "seq": 1, "p_p": ' + b"9" * 400 + b', "p_n": 1e5}',  # int → float
        b'{"t": ' + b"9" * 400 + b', "seq": 1, "p_p": 1e5, "p_n": 1e5}',
        b'{"t": 1.7e308, "seq": 1, "p_p": 1e5, "p_n": 1e5}',  # a float, but no clock
    ],
    ids=["deep", "huge p_p", "huge t", "t beyond any clock"],
)
def test_every_bad_payload_is_a_sample_error(raw: bytes) -> None:
    """One error tree: the decoders raise SampleError (dropped and counted) and nothing
    else, so no bad payload is an 'undecodable' surprise."""
    from service.core.errors import SampleError
    from service.protocol import decode_pressure

    with pytest.raises(SampleError):
        decode_pressure(raw)
