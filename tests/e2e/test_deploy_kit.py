"""The deploy kit (``deploy/``): units, container file and compose file agree; the Zenoh
templates carry the fleet's needs through their access control.

No container engine runs here: the compose file is parsed and checked against the
systemd units (each compose service runs its unit's command line, signal, restart
policy, user, working and state directories, environment), the container file's
users and entry point, and the files the commands name. The Zenoh templates are
exercised for real on loopback with certificates made by ``deploy/pki/make-certs.sh``.
"""

from __future__ import annotations

import json
import re
import shlex
from contextlib import ExitStack
from pathlib import Path
from typing import Any

import pytest
import yaml
import zenoh

from service.protocol.zenoh_config import ZenohOptions, build_config
from service.router import Router

from ..support.security_util import Events, client_config, make_certs, router_options
from ..support.zenoh_util import free_port

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"
WAIT_S = 10.0

UNITS = {
    "router": "standstill-router.service",
    "diag-1": "standstill-serve@.service",
    "diag-2": "standstill-serve@.service",
    "plant": "standstill-plant.service",
}


def unit(name: str, instance: str = "") -> dict[str, list[str]]:
    """A systemd unit's ``[Service]`` keys (repeatable: a list each), ``%i`` expanded."""
    out: dict[str, list[str]] = {}
    section = ""
    for raw in (DEPLOY / name).read_text().splitlines():
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        if line.startswith("["):
            section = line
            continue
        if section == "[Service]":
            key, _, value = line.partition("=")
            out.setdefault(key, []).append(value.replace("%i", instance))
    return out


def one(u: dict[str, list[str]], key: str) -> str:
    (v,) = u[key]
    return v


def seconds(text: str) -> float:
    m = re.fullmatch(r"(\d+(?:\.\d+)?)(ms|s|m)?", str(text))
    assert m, text
    return float(m.group(1)) * {"ms": 1e-3, "s": 1.0, "m": 60.0, None: 1.0}[m.group(2)]


@pytest.fixture(scope="module")
def compose() -> dict[str, Any]:
    doc: dict[str, Any] = yaml.safe_load((DEPLOY / "compose.yaml").read_text())
    return doc


def test_the_units_restart_stop_with_sigint_and_run_as_their_own_users() -> None:
    users = set()
    for name in sorted(set(UNITS.values())):
        u = unit(name, "diag-1")
        assert one(u, "KillSignal") == "SIGINT", name
        assert one(u, "Restart") == "on-failure", name
        assert one(u, "User") not in ("root", "") and one(u, "Group") == one(u, "User"), name
        users.add(one(u, "User"))
        state = one(u, "StateDirectory")
        assert one(u, "WorkingDirectory") == f"/var/lib/{state}", name
        assert one(u, "NoNewPrivileges") == "true" and one(u, "ProtectSystem") == "strict"
    assert users == {"standstill", "standstill-router", "standstill-plant"}
    # a service instance drains its checks: longer than its 10 s abort-and-restore bound
    assert seconds(one(unit("standstill-serve@.service", "x"), "TimeoutStopSec")) >= 20


def test_the_compose_file_runs_what_the_units_run(compose: dict[str, Any]) -> None:
    containerfile = (DEPLOY / "Containerfile").read_text()
    entry = json.loads(re.search(r"^ENTRYPOINT (.+)$", containerfile, re.M).group(1))  # type: ignore[union-attr]
    assert re.search(r"^STOPSIGNAL SIGINT$", containerfile, re.M)
    made_users = set(re.findall(r"useradd .*? (standstill[-a-z]*)\s*(?:\\|$)", containerfile,
                                re.M))
    services = compose["services"]
    assert set(services) == set(UNITS)
    assert [s for s in services if s.startswith("diag-")] == ["diag-1", "diag-2"]
    for name, svc in services.items():
        u = unit(UNITS[name], name)
        exec_start = shlex.split(one(u, "ExecStart"))
        assert entry + svc["command"] == exec_start, name
        assert svc["stop_signal"] == one(u, "KillSignal")
        assert svc["restart"] == one(u, "Restart")
        assert svc["user"] == one(u, "User") and svc["user"] in made_users
        assert svc["working_dir"] == one(u, "WorkingDirectory")
        assert seconds(svc["stop_grace_period"]) == seconds(one(u, "TimeoutStopSec"))
        # the state directory is a volume of its own
        state = f"/var/lib/{one(u, 'StateDirectory')}"
        targets = {v.split(":")[1]: v.split(":")[0] for v in svc["volumes"]}
        assert targets.get(state) in compose["volumes"], (name, state)
        # its environment: the unit's files and variables
        for f in u.get("EnvironmentFile", []):
            if not f.startswith("-"):
                assert Path(f).name in svc.get("env_file", []), (name, f)
                assert (DEPLOY / Path(f).name).is_file()
        for kv in u.get("Environment", []):
            k, _, v = kv.partition("=")
            assert str(svc["environment"][k]) == v, (name, k)
        # every file the command names is mounted read-only, from deploy/ or its PKI
        named = [a.split(":", 1)[1].strip('"') if a.startswith("transport/") else a
                 for a in exec_start if a.startswith(("/etc/", "transport/"))]
        for path in named:
            if path.endswith(".json5") or path.endswith(".toml") or "/pki/" in path:
                vol = next((v for v in svc["volumes"] if v.split(":")[1] == path), None)
                assert vol is not None and vol.endswith(":ro"), (name, path)
                src = vol.split(":")[0]
                if "/pki/" not in src:
                    assert (DEPLOY / src).resolve().is_file(), (name, src)
        assert svc["read_only"] is True and "no-new-privileges:true" in svc["security_opt"]


def test_the_compose_fleet_reaches_its_router_by_the_name_its_certificate_carries(
    compose: dict[str, Any],
) -> None:
    router = compose["services"]["router"]
    names = {router["hostname"], *router["networks"]["plant"]["aliases"]}
    acl = json.loads(
        zenoh.Config.from_file(str(DEPLOY / "zenoh" / "router.json5")).get_json("access_control")
    )
    cns = {s["id"]: set(s["cert_common_names"]) for s in acl["subjects"]}
    for role in ("service", "adapter"):
        conf = zenoh.Config.from_file(str(DEPLOY / "zenoh" / f"{role}.json5"))
        for ep in json.loads(conf.get_json("connect/endpoints")):
            host = ep.split("/", 1)[1].rsplit(":", 1)[0]
            assert host in names, (role, ep)
        assert json.loads(conf.get_json("transport/link/tx/lease")) <= 2000
    for name in ("diag-1", "diag-2"):
        assert f"standstill-service-{name}" in cns["services"]
    plant_cert = next(v for v in compose["services"]["plant"]["volumes"] if "adapter-" in v)
    adapter = re.search(r"adapter-([A-Za-z0-9_-]+)\.crt", plant_cert).group(1)  # type: ignore[union-attr]
    assert f"standstill-adapter-{adapter}" in cns["adapters"]


def test_the_peer_template_has_the_routers_access_control_word_for_word() -> None:
    def acl(name: str) -> Any:
        conf = zenoh.Config.from_file(str(DEPLOY / "zenoh" / name))
        return json.loads(conf.get_json("access_control"))

    assert acl("peer-tls.json5") == acl("router.json5")
    conf = zenoh.Config.from_file(str(DEPLOY / "zenoh" / "peer-tls.json5"))
    assert json.loads(conf.get_json("mode")) == "peer"
    assert json.loads(conf.get_json("transport/link/protocols")) == ["tls"]
    assert json.loads(conf.get_json("transport/link/tls/enable_mtls")) is True


# ------------------------------------------------------------- on the wire
@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("kit") / "pki"
    make_certs(d, "-r", "main", "-s", "diag-1", "-s", "diag-2", "-a", "plant-1", "-p", "ops",
               "-p", "intruder")
    return d


@pytest.fixture(scope="module")
def peer_pki(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("kit") / "peer"
    make_certs(d, "--peer", "-s", "diag-1", "-a", "plant-1", "-p", "intruder")
    return d


def _tokens(ev: Events[tuple[str, str]]) -> Any:
    return lambda s: ev((str(s.key_expr), "PUT" if s.kind == zenoh.SampleKind.PUT else "DEL"))


@pytest.mark.zenoh
def test_through_the_router_a_fleet_sees_its_leases_and_asks_each_other(pki: Path) -> None:
    """What ownership needs crosses the router's ACL: the instances' tokens and leases, the
    API between instances (one get and a fan-out); an operator sees leases but cannot
    declare one, nor reach an instance's API."""
    port = free_port()
    ca = pki / "ca.crt"
    with ExitStack() as st:
        r = st.enter_context(Router(router_options(pki, port)))
        s1 = st.enter_context(zenoh.open(client_config("service", port,
                                                       pki / "service-diag-1.crt", ca)))
        s2 = st.enter_context(zenoh.open(client_config("service", port,
                                                       pki / "service-diag-2.crt", ca)))
        op = st.enter_context(zenoh.open(client_config("operator", port,
                                                       pki / "operator-ops.crt", ca)))
        seen1: Events[tuple[str, str]] = Events()
        seen_op: Events[tuple[str, str]] = Events()
        asked: Events[str] = Events()

        def api(inst: str) -> Any:
            def on_query(q: zenoh.Query) -> None:
                asked(f"{inst} {q.key_expr}")
                q.reply(f"diag/service/{inst}/api/ownership", json.dumps({"ok": inst}))
            return on_query

        decls = [
            s1.liveliness().declare_subscriber("diag/lease/*/*", _tokens(seen1), history=True),
            op.liveliness().declare_subscriber("diag/lease/*/*", _tokens(seen_op), history=True),
            s1.declare_queryable("diag/service/diag-1/api/**", api("diag-1")),
            s2.declare_queryable("diag/service/diag-2/api/**", api("diag-2")),
            s2.liveliness().declare_token("diag/lease/ax-1/diag-2"),
            s2.liveliness().declare_token("diag/service/diag-2"),
        ]
        closed: Events[str] = Events()
        tl = r.session.info.declare_transport_events_listener(
            lambda e: closed(str(e.transport.zid)) if e.kind == zenoh.SampleKind.DELETE else None
        )
        evil = zenoh.open(client_config("operator", port, pki / "operator-ops.crt", ca))
        evil_zid = str(evil.info.zid())
        evil.liveliness().declare_token("diag/lease/ax-2/ops")  # refused at the router
        evil.close()  # type: ignore[no-untyped-call]
        # barrier: the router has processed all it got from that session once it closed it
        assert closed.wait_for(lambda z: z == evil_zid, WAIT_S)
        assert seen1.wait_for(lambda kv: kv == ("diag/lease/ax-1/diag-2", "PUT"), WAIT_S)
        assert seen_op.wait_for(lambda kv: kv == ("diag/lease/ax-1/diag-2", "PUT"), WAIT_S)
        # a get from diag-2 to diag-1's API, and a fan-out to both
        one_reply = [json.loads(x.ok.payload.to_bytes()) for x in
                     s2.get("diag/service/diag-1/api/ownership", timeout=WAIT_S) if x.ok]
        assert one_reply == [{"ok": "diag-1"}]
        fan = sorted(str(x.ok.key_expr) for x in s1.get(
            "diag/service/*/api/ownership", target=zenoh.QueryTarget.ALL, timeout=WAIT_S)
            if x.ok)
        assert fan == ["diag/service/diag-1/api/ownership", "diag/service/diag-2/api/ownership"]
        # the operator: no answer from an instance's API
        assert [x for x in op.get("diag/service/*/api/ownership", timeout=2.0) if x.ok] == []
        # then the router's own token: had the operator's lease passed, it would be ahead
        marker = r.session.liveliness().declare_token("diag/lease/zz/marker")
        assert seen1.wait_for(lambda kv: kv[0] == "diag/lease/zz/marker", WAIT_S)
        assert seen1.matching(lambda kv: kv[0] == "diag/lease/ax-2/ops") == []
        assert sorted(asked.items) == ["diag-1 diag/service/*/api/ownership",
                                       "diag-1 diag/service/diag-1/api/ownership",
                                       "diag-2 diag/service/*/api/ownership"]
        del decls, marker, tl


@pytest.mark.zenoh
def test_peers_on_tls_enforce_the_access_control_themselves(peer_pki: Path) -> None:
    """deploy/zenoh/peer-tls.json5: the service listens, the adapter connects; valves and
    pressure flow; a peer without a certificate has no session; a listed CA's certificate
    with an unknown CN connects and gets nothing through."""
    port = free_port()
    ca = peer_pki / "ca.crt"

    def peer(stem: str | None, listen: bool) -> zenoh.Config:
        tls: dict[str, str | None] = {"root_ca_certificate": str(ca)}
        for side in ("listen", "connect"):
            tls[f"{side}_certificate"] = str(peer_pki / f"{stem}.crt") if stem else None
            tls[f"{side}_private_key"] = str(peer_pki / f"{stem}.key") if stem else None
        return build_config(ZenohOptions(
            config_file=DEPLOY / "zenoh" / "peer-tls.json5",
            listen=[f"tls/127.0.0.1:{port}"] if listen else [],
            connect=[] if listen else [f"tls/localhost:{port}"],
            extra=tuple((f"transport/link/tls/{k}", json.dumps(v)) for k, v in tls.items()),
        ))

    got: Events[tuple[str, str]] = Events()
    closed: Events[str] = Events()
    with ExitStack() as st:
        svc = st.enter_context(zenoh.open(peer("service-diag-1", listen=True)))
        ada = st.enter_context(zenoh.open(peer("adapter-plant-1", listen=False)))
        tl = svc.info.declare_transport_events_listener(
            lambda e: closed(str(e.transport.zid)) if e.kind == zenoh.SampleKind.DELETE else None
        )
        subs = [
            ada.declare_subscriber("plant/x/valves",
                                   lambda s: got(("adapter", s.payload.to_string()))),
            svc.declare_subscriber("plant/x/pressure",
                                   lambda s: got(("service", s.payload.to_string()))),
        ]
        matched: Events[bool] = Events()
        valves = svc.declare_publisher("plant/x/valves")
        ml = valves.declare_matching_listener(lambda m: matched(bool(m.matching)))
        assert matched.wait_for(lambda m: m, WAIT_S), "the adapter's subscriber never came"
        evil = zenoh.open(peer("operator-intruder", listen=False))
        evil_zid = str(evil.info.zid())
        evil.put("plant/x/valves", "intruder")
        evil.close()  # type: ignore[no-untyped-call]
        assert closed.wait_for(lambda z: z == evil_zid, WAIT_S)
        valves.put("service")
        ada.put("plant/x/pressure", "adapter")
        assert got.wait_for(lambda kv: kv == ("adapter", "service"), WAIT_S)
        assert got.wait_for(lambda kv: kv == ("service", "adapter"), WAIT_S)
        assert got.matching(lambda kv: kv[1] == "intruder") == []
        # no certificate: no session with the listening peer at all
        bare = peer(None, listen=False)
        bare.insert_json5("connect/exit_on_failure", "true")
        bare.insert_json5("connect/timeout_ms", "3000")
        with pytest.raises(zenoh.ZError):
            zenoh.open(bare)
        del subs, ml, tl

