"""The OPC UA server on the real stack: a fault injected in the simulated plant, seen by a client.

The service (:func:`~service.engine.service.build_service`, with its history) runs in this
process over Zenoh; a simulated plant adapter process serves an absolute sensor 1.5 mm off
and an incremental encoder. The OPC UA server runs as in ``standstill web``: in front of
:class:`~service.engine.remote_port.RemotePort` on a Zenoh client session of its own, on
loopback. asyncua's client starts the checks with StartCheck (an authenticated user) and
subscribes to DeviceHealth; the engine's result and offset come from Zenoh subscribers.

**Must:** the client sees ``DeviceHealth = FAILURE`` within 1 s of the check's end (the
result's ``ended_at``, written by the engine when the check finished), on every run.
"""

from __future__ import annotations

import asyncio
import json
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import datetime
from typing import Any

import numpy as np
import pytest
import zenoh
from asyncua import Client

from service.engine.remote_port import RemotePort
from service.engine.service import StandstillService, build_service
from service.opcua import OpcUaServer
from service.opcua.space import DEVICE_HEALTH
from service.protocol.zenoh_config import ZenohOptions, build_config
from service.settings import Settings

from ..support.opcua_util import node, ns, read, start_check, subscribe
from ..support.zenoh_util import Collector, endpoint, free_port, peer_config, plant_process

pytestmark = pytest.mark.zenoh

RNG = np.random.default_rng(20261216)
HOME_OFFSET = float(RNG.uniform(-8e-3, 8e-3))
BIAS_M = 1.5e-3
USER, PASSWORD = "operator", "live-secret-0123"
RUNS = 3

PLANT = f"""
[[actuator]]
aid = "ua-bias"
y_m = -0.002
sensor = "absolute"
absolute_bias_m = {BIAS_M!r}
seed = 41

[[actuator]]
aid = "ua-home"
y_m = 0.004
sensor = "incremental"
incremental_offset_m = {HOME_OFFSET!r}
seed = 42
"""


@dataclass
class Env:
    svc: StandstillService
    session: zenoh.Session
    url: str


@pytest.fixture(scope="module")
def env(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Env]:
    tmp = tmp_path_factory.mktemp("opcua-live")
    sp = free_port()
    url = f"opc.tcp://127.0.0.1:{free_port()}/standstill/"
    settings = Settings(
        instance="ua-live",
        check={"window_timeout_s": 1.5},
        store={"path": tmp / "checks.sqlite3"},
        opcua={"enabled": True, "endpoint": url, "users": {USER: PASSWORD}},
    )
    web_conf = build_config(
        ZenohOptions(mode="client", connect=[endpoint(sp)], no_multicast_scouting=True)
    )
    with (
        build_service(settings, peer_config(listen=[sp])) as svc,
        plant_process(PLANT, tmp, "plant", listen=[], connect=[sp]) as proc,
    ):
        for aid in ("ua-bias", "ua-home"):
            assert svc.wait_actuator(aid, 60.0), f"{aid} not discovered ({proc.poll()=})"
        with (
            zenoh.open(web_conf) as session,
            RemotePort(session, settings) as port,
            OpcUaServer(settings, port),
        ):
            yield Env(svc, session, url)


def user_client(url: str) -> Client:
    c = Client(url)
    c.set_user(USER)
    c.set_password(PASSWORD)
    return c


def epoch(iso: str) -> float:
    return datetime.fromisoformat(iso.replace("Z", "+00:00")).timestamp()


def test_device_health_is_failure_within_1_s_of_a_biased_self_checks_end(env: Env) -> None:
    latencies: list[float] = []
    results = Collector(env.session, "diag/ua-bias/result")

    async def body() -> None:
        async with user_client(env.url) as c:
            idx = await ns(c)
            watch, _ = await subscribe(
                c,
                {
                    "health": node(c, idx, "ua-bias.DeviceHealth"),
                    "id": node(c, idx, "ua-bias.ParameterSet.LastCheckId"),
                },
                period_ms=100,
            )
            await watch.wait_for("health", lambda ch: True, 10.0)  # the initial value
            done = attempts = 0
            while done < RUNS:
                attempts += 1
                assert attempts <= RUNS + 2, "too many aborted checks on this host"
                n = watch.count("health")
                cid, state, _ = await start_check(c, idx, "ua-bias", "self_check")
                assert state in ("queued", "running")
                running = await watch.wait_for(
                    "health", lambda ch: ch.value == DEVICE_HEALTH["CHECK_FUNCTION"], 30.0, n
                )
                n = watch.changes["health"].index(running) + 1
                after = await watch.wait_for("health", lambda ch: True, 60.0, n)
                result = await asyncio.to_thread(
                    results.wait_for, lambda k, o, cid=cid: o.get("check_id") == cid, 10.0
                )
                assert result is not None, "no result on diag/ua-bias/result"
                if result["outcome"] == "aborted":  # a loaded host: the engine's business
                    continue
                assert result["outcome"] == "fault", result
                assert abs(result["residual_m"] - BIAS_M) <= 0.3e-3, result
                assert after.value == DEVICE_HEALTH["FAILURE"], after
                latencies.append(after.at - epoch(result["ended_at"]))
                await watch.wait_for("id", lambda ch, cid=cid: ch.value == cid, 5.0)
                last = await read(c, idx, "ua-bias.ParameterSet.LastResult")
                assert json.loads(last.Value.Value)["residual_m"] == result["residual_m"]
                done += 1

    try:
        asyncio.run(body())
    finally:
        results.close()
    print(  # the figure the issue asks for
        "OPC UA client: check end → DeviceHealth=FAILURE, s: "
        + ", ".join(f"{x:.3f}" for x in latencies)
    )
    assert len(latencies) == RUNS
    assert all(0.0 <= x < 1.0 for x in latencies), latencies


def test_a_homing_hands_off_the_same_counts_over_opc_ua_and_zenoh(env: Env) -> None:
    offsets = Collector(env.session, "diag/ua-home/offset")
    results = Collector(env.session, "diag/ua-home/result")

    async def body() -> dict[str, Any]:
        async with user_client(env.url) as c:
            idx = await ns(c)
            watch, _ = await subscribe(
                c, {"id": node(c, idx, "ua-home.ParameterSet.OffsetCheckId")}, period_ms=100
            )
            got = None
            for _ in range(2):  # one retry of an abort on a loaded host
                cid, _, _ = await start_check(c, idx, "ua-home", "homing")
                result = await asyncio.to_thread(
                    results.wait_for, lambda k, o, cid=cid: o.get("check_id") == cid, 60.0
                )
                assert result is not None, "no result on diag/ua-home/result"
                if result["outcome"] == "ok":
                    got = await asyncio.to_thread(
                        offsets.wait_for, lambda k, o, cid=cid: o.get("check_id") == cid, 10.0
                    )
                    break
            assert got is not None, "no successful homing with an offset"
            await watch.wait_for("id", lambda ch: ch.value == cid, 5.0)
            vals = {}
            for name in ("EncoderOffset_m", "EncoderOffsetCounts", "HomeOffsetCounts",
                         "EncoderResolution_m"):  # fmt: skip
                vals[name] = (await read(c, idx, f"ua-home.ParameterSet.{name}")).Value.Value
            return {"zenoh": got, "opcua": vals}

    try:
        out = asyncio.run(body())
    finally:
        offsets.close()
        results.close()
    z, u = out["zenoh"], out["opcua"]
    res = z["resolution_m"]
    assert res == pytest.approx(1e-6)
    assert z["offset_counts"] == round(z["offset_m"] / res)
    assert z["home_offset_counts"] == round(z["sensor_value_m"] / res) + z["offset_counts"]
    assert abs(z["offset_counts"] * res - HOME_OFFSET) <= 0.3e-3, (z, HOME_OFFSET)
    # a method-37 drive homed now reports the piston's position, 4 mm, in counts
    assert abs(z["home_offset_counts"] * res - 0.004) <= 0.3e-3, z
    assert u["EncoderOffsetCounts"] == z["offset_counts"]
    assert u["HomeOffsetCounts"] == z["home_offset_counts"]
    assert u["EncoderOffset_m"] == pytest.approx(z["offset_m"])
    assert u["EncoderResolution_m"] == pytest.approx(res)


def test_anonymous_clients_browse_the_real_service(env: Env) -> None:
    async def body() -> None:
        async with Client(env.url) as c:
            idx = await ns(c)
            assert (await read(c, idx, "ua-bias.ParameterSet.Present")).Value.Value is True
            kind = (await read(c, idx, "ua-home.ParameterSet.SensorKind")).Value.Value
            assert kind == "incremental"
            assert (await read(c, idx, "ua-home.ParameterSet.CheckState")).Value.Value in (
                "idle", "queued", "running"
            )  # fmt: skip

    asyncio.run(body())
