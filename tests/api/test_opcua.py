"""The OPC UA server against a scripted service port, with asyncua's own client.

A real server on a loopback port (the None policy: loopback only) in front of
:class:`tests.fake_service.FakePort`, whose checks the tests end themselves. The secured
endpoint is ``test_opcua_security.py``; the real service and plant ``test_opcua_live.py``.
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any

import pytest
from asyncua import Client, ua
from asyncua.ua.uaerrors import BadUserAccessDenied, UaStatusCodeError
from pydantic import ValidationError

from service.core.errors import (
    ActuatorAbsent,
    CheckBusy,
    CheckNotApplicable,
    CheckRefused,
    ServiceUnavailable,
    UnknownActuator,
)
from service.core.results import CheckResult
from service.engine.events import CheckFinished
from service.opcua import OpcUaServer, refusal_status
from service.opcua.security import endpoint_is_loopback, security_policies
from service.opcua.space import DEVICE_HEALTH, PARAMETERS, leak_values
from service.settings import Settings

from ..support.fake_service import FakePort
from ..support.opcua_util import node, ns, read, start_check, subscribe
from ..support.zenoh_util import free_port

USER, PASSWORD = "operator", "op-secret-0123"
AIDS = {
    "home-a": "incremental",
    "home-b": "incremental",
    "abs-a": "absolute",
    "abs-b": "absolute",
    "abs-c": "absolute",
    "abs-leak": "absolute",
}


@dataclass
class Env:
    fake: FakePort
    server: OpcUaServer
    url: str


@pytest.fixture(scope="module")
def env(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Env]:
    tmp = tmp_path_factory.mktemp("opcua")
    url = f"opc.tcp://127.0.0.1:{free_port()}/standstill/"
    settings = Settings(
        instance="ua-fake",
        store={"path": tmp / "checks.sqlite3"},
        opcua={"enabled": True, "endpoint": url, "users": {USER: PASSWORD}, "resync_s": 60},
    )
    with FakePort(settings) as fake:
        for aid, kind in AIDS.items():
            fake.add(aid, kind)
        fake.add("gone-a", "incremental", present=False)
        with OpcUaServer(settings, fake) as server:
            yield Env(fake, server, url)


def run(coro: Any) -> Any:
    return asyncio.run(coro)


def user_client(url: str, password: str = PASSWORD) -> Client:
    c = Client(url)
    c.set_user(USER)
    c.set_password(password)
    return c


# ------------------------------------------------------------------ settings
def test_the_none_policy_only_on_loopback() -> None:
    for host in ("127.0.0.1", "localhost", "[::1]", "127.3.2.1"):
        assert endpoint_is_loopback(f"opc.tcp://{host}:4840/x/"), host
        assert security_policies(f"opc.tcp://{host}:4840/", False) == [
            ua.SecurityPolicyType.NoSecurity
        ]
    for host in ("0.0.0.0", "10.0.0.5", "opcua.plant.local", "[::]"):
        url = f"opc.tcp://{host}:4840/"
        assert not endpoint_is_loopback(url), host
        assert security_policies(url, True) == [
            ua.SecurityPolicyType.Basic256Sha256_SignAndEncrypt
        ]
        with pytest.raises(ValueError, match="needs a certificate"):
            security_policies(url, False)
    assert security_policies("opc.tcp://127.0.0.1:4840/", True) == [
        ua.SecurityPolicyType.NoSecurity,
        ua.SecurityPolicyType.Basic256Sha256_SignAndEncrypt,
    ]


def test_settings_refuse_an_open_endpoint_off_loopback(tmp_path: Path) -> None:
    assert Settings().opcua.enabled is False  # off unless asked
    with pytest.raises(ValidationError, match="off loopback"):
        Settings(opcua={"enabled": True, "endpoint": "opc.tcp://0.0.0.0:4840/"})
    with pytest.raises(ValidationError, match="go together"):
        Settings(opcua={"certificate": tmp_path / "c.pem"})
    with pytest.raises(ValidationError, match="opc.tcp"):
        Settings(opcua={"endpoint": "http://127.0.0.1:4840/"})
    ok = Settings(
        opcua={
            "enabled": True,
            "endpoint": "opc.tcp://10.0.0.5:4840/",
            "certificate": tmp_path / "c.pem",
            "private_key": tmp_path / "k.pem",
            "trust": [tmp_path / "ca.pem"],
        }
    )
    assert ok.opcua.enabled


def test_refusals_map_to_status_codes() -> None:
    s = ua.StatusCodes
    cases: list[tuple[CheckRefused, int]] = [
        (UnknownActuator("x"), s.BadNotFound),
        (ActuatorAbsent("x"), s.BadResourceUnavailable),
        (CheckBusy("x"), s.BadInvalidState),
        (CheckNotApplicable("x", code="wrong_sensor"), s.BadNotSupported),
        (CheckNotApplicable("x", code="bad_kind"), s.BadInvalidArgument),
        (ServiceUnavailable("x", code="queue_full"), s.BadResourceUnavailable),
        (ServiceUnavailable("x", code="service_unreachable"), s.BadCommunicationError),
    ]
    for exc, code in cases:
        assert refusal_status(exc).value == code, exc


# ------------------------------------------------------------------ browse
def test_browse_the_address_space(env: Env) -> None:
    async def body() -> None:
        async with Client(env.url) as c:
            idx = await ns(c)
            folder = await c.nodes.objects.get_child(ua.QualifiedName("Actuators", idx))
            names = {(await ch.read_browse_name()).Name for ch in await folder.get_children()}
            assert names == {*AIDS, "gone-a"}
            obj = node(c, idx, "abs-a")
            kids = {(await ch.read_browse_name()).Name for ch in await obj.get_children()}
            assert kids == {"DeviceHealth", "ParameterSet", "MethodSet"}
            params = node(c, idx, "abs-a.ParameterSet")
            pnames = {(await ch.read_browse_name()).Name for ch in await params.get_children()}
            assert pnames == {*PARAMETERS, "Leaks"}
            # DeviceHealth: the DI enumeration, NORMAL=0 ... MAINTENANCE_REQUIRED=4
            health = node(c, idx, "abs-a.DeviceHealth")
            dtype = c.get_node(await health.read_data_type())
            assert (await dtype.read_browse_name()).Name == "DeviceHealthEnumeration"
            strings = await (await dtype.get_child("0:EnumStrings")).read_value()
            assert [t.Text for t in strings] == [
                "NORMAL", "FAILURE", "CHECK_FUNCTION", "OFF_SPEC", "MAINTENANCE_REQUIRED"
            ]  # fmt: skip
            definition = await dtype.read_data_type_definition()
            assert {f.Name: f.Value for f in definition.Fields} == DEVICE_HEALTH
            assert await health.read_value() == DEVICE_HEALTH["NORMAL"]
            assert (await read(c, idx, "abs-a.ParameterSet.Present")).Value.Value is True
            assert (await read(c, idx, "gone-a.ParameterSet.Present")).Value.Value is False
            kind = await read(c, idx, "home-a.ParameterSet.SensorKind")
            assert kind.Value.Value == "incremental"
            reason = await read(c, idx, "abs-a.ParameterSet.HealthReason")
            assert reason.Value.Value == "discovered; not checked yet"
            # no check yet: no value, said so (never a made-up number)
            est = await read(c, idx, "abs-a.ParameterSet.Estimate_m")
            assert est.StatusCode.value == ua.StatusCodes.BadNoData and est.Value.Value is None
            dt = await node(c, idx, "abs-a.ParameterSet.Estimate_m").read_data_type()
            assert dt == ua.NodeId(ua.ObjectIds.Double)
            assert (await read(c, idx, "abs-a.ParameterSet.CheckState")).Value.Value == "idle"
            # the method: one input, three outputs
            m = node(c, idx, "abs-a.MethodSet.StartCheck")
            ins = await (await m.get_child("0:InputArguments")).read_value()
            outs = await (await m.get_child("0:OutputArguments")).read_value()
            assert [a.Name for a in ins] == ["Kind"]
            assert [a.Name for a in outs] == ["CheckId", "State", "QueuePosition"]
            # anonymous sessions read, and may not write
            with pytest.raises(UaStatusCodeError):
                await node(c, idx, "abs-a.ParameterSet.CheckState").write_value("queued")

    run(body())


# ------------------------------------------------------------------ health
def test_device_health_follows_an_injected_fault(env: Env) -> None:
    """A self-check that finds a biased sensor: CHECK_FUNCTION while it runs, then FAILURE."""
    latencies: list[float] = []

    async def body() -> None:
        async with Client(env.url) as c:
            idx = await ns(c)
            watch, _ = await subscribe(
                c,
                {
                    "health": node(c, idx, "abs-b.DeviceHealth"),
                    "state": node(c, idx, "abs-b.ParameterSet.CheckState"),
                    "outcome": node(c, idx, "abs-b.ParameterSet.LastOutcome"),
                    "residual": node(c, idx, "abs-b.ParameterSet.Residual_m"),
                },
            )
            first = await watch.wait_for("health", lambda ch: True, 5.0)
            assert first.value == DEVICE_HEALTH["NORMAL"]
            for _ in range(3):
                n = watch.count("health")
                cid = await asyncio.to_thread(lambda: env.fake.start_check("abs-b", "self_check"))
                await watch.wait_for(
                    "health", lambda ch: ch.value == DEVICE_HEALTH["CHECK_FUNCTION"], 5.0, n
                )
                await watch.wait_for("state", lambda ch: ch.value == "running", 5.0)
                n = watch.count("health")
                res = await asyncio.to_thread(
                    lambda cid=cid: env.fake.finish(
                        cid.check_id, "fault", "residual beyond tolerance", residual_m=1.5e-3
                    )
                )
                got = await watch.wait_for(
                    "health", lambda ch: ch.value == DEVICE_HEALTH["FAILURE"], 5.0, n
                )
                t_end = datetime.fromisoformat(res.ended_at.replace("Z", "+00:00")).timestamp()
                latencies.append(got.at - t_end)
                o = await watch.wait_for("outcome", lambda ch: ch.value == "fault", 5.0)
                assert o.status == ua.StatusCodes.Good
                r = await watch.wait_for("residual", lambda ch: ch.value == 1.5e-3, 5.0)
                assert r.value == pytest.approx(1.5e-3)
                await watch.wait_for("state", lambda ch: ch.value == "idle", 5.0)

    run(body())
    print(f"fake port: check end → DeviceHealth=FAILURE at the client: {latencies}")
    assert all(0.0 <= x < 1.0 for x in latencies), latencies


# ------------------------------------------------------------------ method
def test_start_check_needs_an_authenticated_user(env: Env) -> None:
    async def body() -> None:
        before = list(env.fake.started)
        async with Client(env.url) as c:  # anonymous
            idx = await ns(c)
            with pytest.raises(BadUserAccessDenied):
                await start_check(c, idx, "abs-c", "self_check")
        assert env.fake.started == before  # nothing was started
        with pytest.raises(BadUserAccessDenied):
            async with user_client(env.url, password="wrong-password") as c:
                pass
        async with user_client(env.url) as c:
            idx = await ns(c)
            cid, state, pos = await start_check(c, idx, "abs-c", "self_check")
            assert state == "running" and pos == -1
            assert env.fake.started[-1] == ("abs-c", "self_check")
            view = env.fake.get_check(cid)
            assert view is not None and view.aid == "abs-c"
            # refusals come back as status codes
            with pytest.raises(UaStatusCodeError) as busy:
                await start_check(c, idx, "abs-c", "self_check")
            assert busy.value.code == ua.StatusCodes.BadInvalidState
            with pytest.raises(UaStatusCodeError) as wrong:
                await start_check(c, idx, "abs-c", "homing")
            assert wrong.value.code in (ua.StatusCodes.BadInvalidState,
                                        ua.StatusCodes.BadNotSupported)  # fmt: skip
            with pytest.raises(UaStatusCodeError) as sensor:
                await start_check(c, idx, "home-b", "self_check")
            assert sensor.value.code == ua.StatusCodes.BadNotSupported
            with pytest.raises(UaStatusCodeError) as kind:
                await start_check(c, idx, "home-b", "calibrate")
            assert kind.value.code == ua.StatusCodes.BadInvalidArgument
            with pytest.raises(UaStatusCodeError) as gone:
                await start_check(c, idx, "gone-a", "homing")
            assert gone.value.code == ua.StatusCodes.BadResourceUnavailable
        await asyncio.to_thread(lambda: env.fake.finish(cid, "ok"))

    run(body())


# ------------------------------------------------------------------ hand-off
def test_a_homing_hands_off_its_offset_in_metres_and_counts(env: Env) -> None:
    async def body() -> None:
        async with Client(env.url) as c:
            idx = await ns(c)
            names = ("EncoderOffset_m", "EncoderOffsetCounts", "HomeOffsetCounts",
                     "OffsetCheckId", "Estimate_m", "LastOutcome")  # fmt: skip
            watch, _ = await subscribe(
                c, {n: node(c, idx, f"home-a.ParameterSet.{n}") for n in names}
            )
            off = await read(c, idx, "home-a.ParameterSet.HomeOffsetCounts")
            assert off.StatusCode.value == ua.StatusCodes.BadNoData  # none yet
            cid = (await asyncio.to_thread(env.fake.start_check, "home-a", "homing")).check_id
            await asyncio.to_thread(
                lambda: env.fake.finish(
                    cid, "ok", resolution_m=1e-6, offset_counts=7370, home_offset_counts=-9930
                )
            )
            h = await watch.wait_for("HomeOffsetCounts", lambda ch: ch.value is not None, 5.0)
            assert h.value == -9930
            assert (await read(c, idx, "home-a.ParameterSet.EncoderOffsetCounts")).Value.Value == (
                7370
            )
            om = await read(c, idx, "home-a.ParameterSet.EncoderOffset_m")
            assert om.Value.Value == pytest.approx(0.00737)
            assert om.SourceTimestamp is not None
            assert (await read(c, idx, "home-a.ParameterSet.OffsetCheckId")).Value.Value == cid
            # an aborted homing afterwards: no estimate, and the offset of the good one stays
            cid2 = (await asyncio.to_thread(env.fake.start_check, "home-a", "homing")).check_id
            await asyncio.to_thread(lambda: env.fake.finish(cid2, "aborted", "force bound"))
            await watch.wait_for("LastOutcome", lambda ch: ch.value == "aborted", 5.0)
            est = await read(c, idx, "home-a.ParameterSet.Estimate_m")
            assert est.StatusCode.value == ua.StatusCodes.BadNoData
            assert (await read(c, idx, "home-a.ParameterSet.OffsetCheckId")).Value.Value == cid
            assert (await read(c, idx, "home-a.ParameterSet.HomeOffsetCounts")).Value.Value == (
                -9930
            )
            last = json.loads((await read(c, idx, "home-a.ParameterSet.LastResult")).Value.Value)
            assert last["check_id"] == cid2 and last["outcome"] == "aborted"

    run(body())


# ------------------------------------------------------------------ leaks
@dataclass(frozen=True)
class LeakyResult(CheckResult):
    """A result as the leak check (issue 12) may add them: ``leak_*`` fields."""

    leak_p_l_min: float | None = None
    leak_n_l_min: float | None = None


def test_leak_flows_are_shown_when_a_result_carries_them(env: Env) -> None:
    async def body() -> None:
        async with Client(env.url) as c:
            idx = await ns(c)
            watch, _ = await subscribe(
                c, {"id": node(c, idx, "abs-leak.ParameterSet.LastCheckId")}
            )
            cid = (await asyncio.to_thread(env.fake.start_check, "abs-leak", "self_check"))
            plain = await asyncio.to_thread(lambda: env.fake.finish(cid.check_id, "ok"))
            assert leak_values(plain) == {}
            await watch.wait_for("id", lambda ch: ch.value == cid.check_id, 5.0)
            leaks = node(c, idx, "abs-leak.ParameterSet.Leaks")
            assert await _children(leaks) == set()  # nothing to show: nothing made up
            fields = {f.name: getattr(plain, f.name) for f in dataclasses.fields(plain)}
            leaky = LeakyResult(**{**fields, "check_id": "leaky1"}, leak_p_l_min=2.1)
            env.fake.bus.publish(CheckFinished(leaky, {}))  # told through the port
            await watch.wait_for("id", lambda ch: ch.value == "leaky1", 5.0)
            assert await _children(leaks) == {"leak_p_l_min", "leak_n_l_min"}
            p = await read(c, idx, "abs-leak.ParameterSet.Leaks.leak_p_l_min")
            n = await read(c, idx, "abs-leak.ParameterSet.Leaks.leak_n_l_min")
            assert p.Value.Value == pytest.approx(2.1) and p.StatusCode.value == 0
            assert n.StatusCode.value == ua.StatusCodes.BadNoData  # the result had none
            # a later result without leak fields: the variables stay, with no value
            env.fake.bus.publish(CheckFinished(plain, {}))
            await watch.wait_for("id", lambda ch: ch.value == cid.check_id, 5.0, after=2)
            p = await read(c, idx, "abs-leak.ParameterSet.Leaks.leak_p_l_min")
            assert p.StatusCode.value == ua.StatusCodes.BadNoData and p.Value.Value is None

    run(body())


async def _children(n: Any) -> set[str]:
    return {(await ch.read_browse_name()).Name for ch in await n.get_children()}


# ------------------------------------------------------------------ queue
def test_the_queue_state_and_position_follow_the_admission_queue(tmp_path: Path) -> None:
    url = f"opc.tcp://127.0.0.1:{free_port()}/standstill/"
    settings = Settings(
        instance="ua-queue",
        store={"path": tmp_path / "checks.sqlite3"},
        opcua={"enabled": True, "endpoint": url, "resync_s": 60},
    )

    async def body(fake: FakePort) -> None:
        async with Client(url) as c:
            idx = await ns(c)
            watch, _ = await subscribe(c, {
                f"{aid}.{v}": node(c, idx, f"{aid}.ParameterSet.{v}")
                for aid in ("q-1", "q-2", "q-3") for v in ("CheckState", "QueuePosition")
            })  # fmt: skip
            first = (await asyncio.to_thread(fake.start_check, "q-1", "self_check")).check_id
            second = (await asyncio.to_thread(fake.start_check, "q-2", "self_check")).check_id
            third = (await asyncio.to_thread(fake.start_check, "q-3", "self_check")).check_id
            await watch.wait_for("q-1.CheckState", lambda ch: ch.value == "running", 5.0)
            await watch.wait_for("q-3.QueuePosition", lambda ch: ch.value == 1, 5.0)
            await watch.wait_for("q-2.QueuePosition", lambda ch: ch.value == 0, 5.0)
            assert (await read(c, idx, "q-2.ParameterSet.CheckState")).Value.Value == "queued"
            active = await read(c, idx, "q-3.ParameterSet.ActiveCheckId")
            assert active.Value.Value == third
            # the first ends: the second runs, the third moves up to place 0
            await asyncio.to_thread(fake.finish, first, "ok")
            await watch.wait_for("q-2.CheckState", lambda ch: ch.value == "running", 5.0)
            await watch.wait_for("q-3.QueuePosition", lambda ch: ch.value == 0, 5.0)
            await watch.wait_for("q-1.CheckState", lambda ch: ch.value == "idle", 5.0)
            pos = await read(c, idx, "q-2.ParameterSet.QueuePosition")
            assert pos.StatusCode.value == ua.StatusCodes.BadNoData  # running: no place
            await asyncio.to_thread(fake.finish, second, "ok")
            await watch.wait_for("q-3.CheckState", lambda ch: ch.value == "running", 5.0)
            await asyncio.to_thread(fake.finish, third, "ok")

    with FakePort(settings, max_running=1) as fake:
        for aid in ("q-1", "q-2", "q-3"):
            fake.add(aid, "absolute")
        with OpcUaServer(settings, fake):
            run(body(fake))
