"""The recommended deployment under attack: router with TLS, mTLS and access control by CN.

One router (``service.router.Router`` on ``deploy/zenoh/router.json5``) and
three legitimate clients built from ``deploy/zenoh/{service,adapter,operator}.json5``,
with certificates made by ``deploy/pki/make-certs.sh`` at test time. The
legitimate receivers record everything they get; attackers tag what they send
with ``{"attack": <who>}``, and the tests count the tagged items.

"Nothing arrived" needs a barrier, not a sleep:

- a stranger with nothing allowed closes its session, and the router's
  transport-closed event says it has processed everything the stranger sent
  (one link, in order); an identity that may publish something sends an
  allowed *fence* after its attacks, and the router hearing the fence says
  the same while it stays connected;
- then the router's own session puts a *marker* on every protected key (and
  declares marker tokens, and asks the service's queryable): anything the
  router had let through is queued ahead of the marker on the receiver's link,
  so once every receiver has its marker the counts are final.

Besides the receivers, the router's own session watches what passes its
ingress: a ``**`` subscriber for remote publications, a liveliness subscriber
for tokens, and matching listeners for subscribers and queryables that only an
attacker's declaration would match. ``test_the_barriers_and_detectors_see_what_is_allowed``
shows each of them reporting an allowed message or declaration.
"""

from __future__ import annotations

import json
import secrets
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
import zenoh

from service.protocol.zenoh_config import ZenohOptions, build_config
from service.router import Router

from ..support.security_util import (
    Events,
    Pki,
    client_config,
    equals,
    issue_test_pki,
    payload,
    router_options,
    router_table,
)
from ..support.zenoh_util import free_port

pytestmark = pytest.mark.zenoh

WAIT_S = 5.0
# The protected keys of aid "x", by who alone may publish them (PROTOCOL.md).
SERVICE_PUTS = ("plant/x/valves", "plant/x/valves/release", "plant/x/window/request")
SERVICE_DIAG_PUTS = ("diag/x/result", "diag/x/health", "diag/x/live", "diag/x/offset")
ADAPTER_PUTS = ("plant/x/pressure", "plant/x/position", "plant/x/window")
RECEIVED_KEYS = SERVICE_PUTS + ADAPTER_PUTS + ("diag/x/health",)
API = "diag/service/diag-1/api"  # the service's own API (its REST process, other instances)


@dataclass
class Seen:
    """What the legitimate receivers and the router's own detectors recorded."""

    adapter: Events[tuple[str, dict[str, Any]]] = field(default_factory=Events)
    service: Events[tuple[str, dict[str, Any]]] = field(default_factory=Events)
    operator: Events[tuple[str, dict[str, Any]]] = field(default_factory=Events)
    service_asked: Events[tuple[str, str]] = field(default_factory=Events)
    service_tokens: Events[tuple[str, str]] = field(default_factory=Events)
    operator_tokens: Events[tuple[str, str]] = field(default_factory=Events)
    router: Events[tuple[str, dict[str, Any]]] = field(default_factory=Events)
    router_tokens: Events[tuple[str, str]] = field(default_factory=Events)
    router_transports: Events[tuple[str, str]] = field(default_factory=Events)
    router_matching: Events[tuple[str, bool]] = field(default_factory=Events)


@dataclass
class PlantNet:
    """The router, the three legitimate clients and what they saw."""

    pki: Pki
    port: int
    router: Router
    service: zenoh.Session
    adapter: zenoh.Session
    operator: zenoh.Session
    seen: Seen

    @property
    def r(self) -> zenoh.Session:
        """The router's own session."""
        return self.router.session

    def client(self, role: str, cert: Path | None, ca: Path | None = None) -> zenoh.Session:
        """A client of the router from ``deploy/zenoh/<role>.json5``."""
        return zenoh.open(client_config(role, self.port, cert, ca or self.pki.main / "ca.crt"))

    def markers(self, tag: str) -> None:
        """Send the router's markers to every receiver; wait until each has its own."""
        seen, mark = self.seen, json.dumps({"marker": tag})
        tokens = [
            self.r.liveliness().declare_token(f"plant/m-{tag}"),
            self.r.liveliness().declare_token(f"diag/service/m-{tag}"),
        ]
        for key in RECEIVED_KEYS:
            self.r.put(key, mark)
        asked = [payload_of(r) for r in self.r.get(f"diag/x/check?marker={tag}", timeout=WAIT_S)]
        assert asked == [{"from": "service", "state": "queued"}]
        for events, keys in (
            (seen.adapter, SERVICE_PUTS),
            (seen.service, ADAPTER_PUTS),
            (seen.operator, ("diag/x/health",)),
        ):
            for key in keys:
                want = (key, {"marker": tag})
                assert events.wait_for(equals(want), WAIT_S), f"marker on {key} not received"
        assert seen.service_asked.wait_for(lambda kv: f"marker={tag}" in kv[1], WAIT_S)
        assert seen.service_tokens.wait_for(lambda kv: kv == (f"plant/m-{tag}", "PUT"), WAIT_S)
        assert seen.operator_tokens.wait_for(
            lambda kv: kv == (f"diag/service/m-{tag}", "PUT"), WAIT_S
        )
        for t in tokens:
            t.undeclare()  # type: ignore[no-untyped-call]

    def counts_from(self, who: str) -> dict[str, int]:
        """How many items tagged ``who`` each receiver and router detector recorded."""
        seen = self.seen

        def tagged(kv: tuple[str, Any]) -> bool:
            v = kv[1]
            return (isinstance(v, dict) and v.get("attack") == who) or f"evil-{who}" in kv[0]

        return {
            "adapter received": len(seen.adapter.matching(tagged)),
            "service received": len(seen.service.matching(tagged)),
            "operator received": len(seen.operator.matching(tagged)),
            "service queryable asked": len(
                seen.service_asked.matching(lambda kv: f"who={who}" in kv[1])
            ),
            "service saw tokens": len(seen.service_tokens.matching(tagged)),
            "operator saw tokens": len(seen.operator_tokens.matching(tagged)),
            "router ingress passed puts": len(seen.router.matching(tagged)),
            "router ingress passed tokens": len(seen.router_tokens.matching(tagged)),
            "router matched a remote declaration": len(
                seen.router_matching.matching(lambda kv: kv[1])
            ),
        }


def payload_of(reply: zenoh.Reply) -> dict[str, Any]:
    """The JSON object of an ok reply ({"error": ...} for an error reply)."""
    if reply.ok is not None:
        return payload(reply.ok)
    assert reply.err is not None
    return {"error": reply.err.payload.to_string()}


def _kind(kind: zenoh.SampleKind) -> str:
    return "PUT" if kind == zenoh.SampleKind.PUT else "DELETE"


def _samples(events: Events[tuple[str, dict[str, Any]]]) -> Any:
    return lambda s: events((str(s.key_expr), payload(s)))


def _tokens(events: Events[tuple[str, str]]) -> Any:
    return lambda s: events((str(s.key_expr), _kind(s.kind)))


def _matching(events: Events[tuple[str, bool]], what: str) -> Any:
    return lambda st: events((what, bool(st.matching)))


def watch_remote_declarations(
    r: zenoh.Session, events: Events[tuple[str, bool]], sub_key: str, queryable_key: str
) -> list[Any]:
    """Matching listeners of the router's own session: a remote subscriber of
    ``sub_key`` or a remote queryable of ``queryable_key`` entered its tables."""
    pub = r.declare_publisher(sub_key, allowed_destination=zenoh.Locality.REMOTE)
    querier = r.declare_querier(queryable_key, allowed_destination=zenoh.Locality.REMOTE)
    return [
        pub,
        pub.declare_matching_listener(_matching(events, "subscriber " + sub_key)),
        querier,
        querier.declare_matching_listener(_matching(events, "queryable " + queryable_key)),
    ]


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Pki:
    return issue_test_pki(tmp_path_factory.mktemp("security"))


@pytest.fixture(scope="module")
def net(pki: Pki) -> Iterator[PlantNet]:
    port = free_port()
    seen = Seen()
    keep: list[Any] = []
    sessions: list[zenoh.Session] = []
    router = Router(router_options(pki.main, port))
    try:
        r = router.session
        keep += [
            r.info.declare_transport_events_listener(
                lambda e: seen.router_transports((_kind(e.kind), str(e.transport.zid)))
            ),
            r.declare_subscriber("**", _samples(seen.router), allowed_origin=zenoh.Locality.REMOTE),
            r.liveliness().declare_subscriber("**", _tokens(seen.router_tokens), history=True),
        ]
        # no legitimate client subscribes to plant/q/valves or answers plant/q/info
        keep += watch_remote_declarations(r, seen.router_matching, "plant/q/valves", "plant/q/info")

        def open_client(role: str, stem: str) -> zenoh.Session:
            ses = zenoh.open(
                client_config(role, port, pki.main / f"{stem}.crt", pki.main / "ca.crt")
            )
            sessions.append(ses)
            return ses

        s = open_client("service", "service-diag-1")
        a = open_client("adapter", "adapter-plant-1")
        o = open_client("operator", "operator-ops")

        def info(q: zenoh.Query) -> None:
            q.reply(q.key_expr, json.dumps({"from": "adapter"}))

        def check(q: zenoh.Query) -> None:
            seen.service_asked((str(q.key_expr), str(q.parameters)))
            q.reply(q.key_expr, json.dumps({"from": "service", "state": "queued"}))

        def latest(q: zenoh.Query) -> None:
            q.reply("diag/x/result/latest", json.dumps({"from": "service"}))

        def api(q: zenoh.Query) -> None:
            seen.service_asked((str(q.key_expr), str(q.parameters)))
            q.reply(q.key_expr, json.dumps({"from": "service", "api": True}))

        keep += [a.declare_subscriber(k, _samples(seen.adapter)) for k in SERVICE_PUTS]
        keep += [s.declare_subscriber(k, _samples(seen.service)) for k in ADAPTER_PUTS]
        keep += [
            o.declare_subscriber("diag/**", _samples(seen.operator)),
            a.declare_queryable("plant/x/info", info),
            s.declare_queryable("diag/*/check", check),
            s.declare_queryable("diag/*/result/latest", latest),
            s.declare_queryable(API + "/**", api),
            s.liveliness().declare_subscriber(
                "plant/*", _tokens(seen.service_tokens), history=True
            ),
            o.liveliness().declare_subscriber(
                "diag/service/*", _tokens(seen.operator_tokens), history=True
            ),
            a.liveliness().declare_token("plant/x"),
            s.liveliness().declare_token("diag/service/diag-1"),
        ]
        assert seen.service_tokens.wait_for(lambda kv: kv == ("plant/x", "PUT"), WAIT_S)
        assert seen.operator_tokens.wait_for(
            lambda kv: kv == ("diag/service/diag-1", "PUT"), WAIT_S
        )
        yield PlantNet(pki, port, router, s, a, o, seen)
    finally:
        del keep
        for ses in sessions:
            ses.close()  # type: ignore[no-untyped-call]
        router.close()


def attack(
    ses: zenoh.Session,
    who: str,
    *,
    puts: Sequence[str] = (),
    tokens: Sequence[str] = (),
    queryables: Sequence[str] = (),
    subscribers: Sequence[str] = (),
    gets: Sequence[str] = (),
) -> tuple[list[Any], Events[tuple[str, Any]]]:
    """Try everything listed as ``who``: the declarations (keep them) and what ``ses`` got.

    Only remote traffic counts: a session's own puts reach its own subscribers
    and its own gets its own queryables without any router.
    """
    got: Events[tuple[str, Any]] = Events()
    tag = json.dumps({"attack": who})
    remote = zenoh.Locality.REMOTE
    decls: list[Any] = [ses.liveliness().declare_token(k) for k in tokens]
    decls += [
        ses.declare_queryable(k, lambda q: q.reply(q.key_expr, tag), allowed_origin=remote)
        for k in queryables
    ]
    decls += [
        ses.declare_subscriber(k, lambda s: got(("sample", str(s.key_expr))), allowed_origin=remote)
        for k in subscribers
    ]
    for key in puts:
        ses.put(key, tag)
    for sel in gets:
        selector = f"{sel}{'&' if '?' in sel else '?'}who={who}"
        for reply in ses.get(selector, timeout=1, allowed_destination=remote):
            got(("reply", payload_of(reply)))
    return decls, got


def close_and_wait(n: PlantNet, ses: zenoh.Session) -> None:
    """Close ``ses``; return once the router has processed its last message."""
    zid = str(ses.info.zid())
    ses.close()  # type: ignore[no-untyped-call]
    assert n.seen.router_transports.wait_for(lambda kv: kv == ("DELETE", zid), WAIT_S)


def fence(n: PlantNet, ses: zenoh.Session, key: str) -> None:
    """Put an allowed fence on ``key``; return once the router's ingress has passed it."""
    tag = secrets.token_hex(4)
    ses.put(key, json.dumps({"fence": tag}))
    assert n.seen.router.wait_for(lambda kv: kv == (key, {"fence": tag}), WAIT_S)


def clients_of(n: PlantNet, entry: str) -> set[str]:
    """The client zids behind ``entry`` (e.g. ``queryable/diag/*/check``) of the router's table."""
    return router_table(n.r).get(entry, set())


def test_the_roles_work_through_the_router(net: PlantNet) -> None:
    """Service → adapter valves, adapter → service pressure, operator → service check."""
    n, seen = net, net.seen
    cns = sorted(str(link.auth_identifier) for link in n.r.info.links())
    assert cns == [
        "standstill-adapter-plant-1",
        "standstill-operator-ops",
        "standstill-service-diag-1",
    ]
    assert n.router.locators and all(loc.startswith("tls/") for loc in n.router.locators)
    tag = secrets.token_hex(4)
    n.service.put("plant/x/valves", json.dumps({"u_p": 5.0, "tag": tag}))
    n.adapter.put("plant/x/pressure", json.dumps({"p_p": 1e5, "tag": tag}))
    n.service.put("diag/x/health", json.dumps({"status": "NORMAL", "tag": tag}))
    assert seen.adapter.wait_for(lambda kv: kv == ("plant/x/valves", {"u_p": 5.0, "tag": tag}))
    assert seen.service.wait_for(lambda kv: kv == ("plant/x/pressure", {"p_p": 1e5, "tag": tag}))
    assert seen.operator.wait_for(lambda kv: kv[0] == "diag/x/health" and kv[1].get("tag") == tag)
    check = [payload_of(r) for r in n.operator.get(f"diag/x/check?kind=homing&t={tag}")]
    assert check == [{"from": "service", "state": "queued"}]
    assert seen.service_asked.wait_for(lambda kv: kv[0] == "diag/x/check" and tag in kv[1])
    latest = [payload_of(r) for r in n.operator.get("diag/*/result/latest", timeout=WAIT_S)]
    assert latest == [{"from": "service"}]
    info = [payload_of(r) for r in n.service.get("plant/x/info", timeout=WAIT_S)]
    assert info == [{"from": "adapter"}]
    # a service identity (another instance, or the REST process) may start a check, call
    # the service's API and follow its results
    check = [payload_of(r) for r in n.service.get("diag/x/check?kind=self_check")]
    assert check == [{"from": "service", "state": "queued"}]
    with n.client("service", n.pki.main / "service-diag-1.crt") as web:
        reply = [payload_of(r) for r in web.get(f"{API}/status?t={tag}", timeout=WAIT_S)]
        live: Events[tuple[str, dict[str, Any]]] = Events()
        sub = web.declare_subscriber("diag/x/live", _samples(live))
        matched: Events[bool] = Events()
        pub = n.service.declare_publisher("diag/x/live")
        ml = pub.declare_matching_listener(lambda st: matched(bool(st.matching)))
        assert matched.wait_for(equals(True), WAIT_S)
        pub.put(json.dumps({"t": 1.0, "tag": tag}))
        assert live.wait_for(equals(("diag/x/live", {"t": 1.0, "tag": tag})), WAIT_S)
        del sub, ml, pub
    assert reply == [{"from": "service", "api": True}]
    assert seen.service_asked.wait_for(lambda kv: kv[0] == f"{API}/status" and tag in kv[1])
    assert clients_of(n, "queryable/diag/*/check") == {str(n.service.info.zid())}
    assert clients_of(n, "queryable/plant/x/info") == {str(n.adapter.info.zid())}


def test_the_barriers_and_detectors_see_what_is_allowed(net: PlantNet) -> None:
    """What an allowed identity does shows up in every count the attack tests assert zero."""
    n, seen = net, Seen()
    keep = watch_remote_declarations(n.r, seen.router_matching, "plant/q2/valves", "plant/q2/info")
    ses = n.client("adapter", n.pki.main / "adapter-plant-1.crt")
    decls, _ = attack(
        ses,
        "allowed",
        puts=["plant/x/pressure"],
        tokens=["plant/evil-allowed"],
        queryables=["plant/q2/info"],
        subscribers=["plant/q2/valves"],
    )
    assert seen.router_matching.wait_for(lambda kv: kv == ("queryable plant/q2/info", True))
    assert seen.router_matching.wait_for(lambda kv: kv == ("subscriber plant/q2/valves", True))
    info = [payload_of(r) for r in n.service.get("plant/q2/info", timeout=WAIT_S)]
    assert info == [{"attack": "allowed"}]
    close_and_wait(n, ses)
    n.markers(secrets.token_hex(4))
    counts = n.counts_from("allowed")
    assert counts["service received"] == 1
    assert counts["router ingress passed puts"] == 1
    assert counts["service saw tokens"] == 2  # PUT, then DELETE when the session closed
    assert counts["router ingress passed tokens"] == 2
    for what in ("queryable plant/q2/info", "subscriber plant/q2/valves"):
        assert seen.router_matching.wait_for(equals((what, False)))
    assert len(seen.router_matching.items) == 4
    del decls, keep


@pytest.mark.parametrize(
    ("case", "scheme", "cert", "ca"),
    [
        ("plain TCP", "tcp", None, None),
        ("TLS without a client certificate", "tls", None, "main"),
        ("the service's CN from another CA", "tls", "rogue/service-diag-1", "main"),
        ("the adapter's CN from another CA", "tls", "rogue/adapter-plant-1", "main"),
        ("a client that trusts another CA", "tls", "rogue/service-diag-1", "rogue"),
    ],
)
def test_no_session_without_a_certificate_of_the_plant_ca(
    net: PlantNet, case: str, scheme: str, cert: str | None, ca: str | None
) -> None:
    """mTLS stops these at the handshake: the router never opens a transport for them."""
    n = net
    base = n.pki.main.parent
    transports = len(n.seen.router_transports.items)
    if scheme == "tcp":
        conf = build_config(ZenohOptions(mode="client", connect=[f"tcp/127.0.0.1:{n.port}"]))
    else:
        assert ca is not None
        crt = None if cert is None else base / f"{cert}.crt"
        conf = client_config(
            "service", n.port, crt, base / ("pki" if ca == "main" else ca) / "ca.crt"
        )
    with pytest.raises(zenoh.ZError):
        zenoh.open(conf)
    assert len(n.r.info.transports()) == 3
    assert len(n.seen.router_transports.items) == transports, case


def test_a_certificate_with_an_unknown_cn_gets_nothing_through(net: PlantNet) -> None:
    """The plant's CA, CN standstill-operator-intruder (not in the ACL): connected, but mute."""
    n = net
    ses = n.client("operator", n.pki.main / "operator-intruder.crt")
    assert "standstill-operator-intruder" in [str(x.auth_identifier) for x in n.r.info.links()]
    decls, got = attack(
        ses,
        "intruder",
        puts=SERVICE_PUTS + SERVICE_DIAG_PUTS + ADAPTER_PUTS,
        tokens=["plant/evil-intruder", "diag/service/evil-intruder"],
        queryables=["plant/*/info", "diag/*/check", "diag/*/result/latest", API + "/**"],
        subscribers=["**", "plant/*/valves", "diag/**"],
        gets=["diag/x/check?kind=homing", "diag/*/result/latest", "plant/x/info", API + "/x"],
    )
    close_and_wait(n, ses)
    n.markers(secrets.token_hex(4))
    assert n.counts_from("intruder") == dict.fromkeys(n.counts_from("intruder"), 0)
    assert got.items == []
    del decls


def test_an_adapter_cannot_act_as_the_service(net: PlantNet) -> None:
    """The adapter's certificate on service-only keys: drive valves, start checks, forge results."""
    n = net
    ses = n.client("adapter", n.pki.main / "adapter-plant-1.crt")
    decls, got = attack(
        ses,
        "adapter",
        puts=SERVICE_PUTS + SERVICE_DIAG_PUTS,
        tokens=["diag/service/evil-adapter"],
        queryables=["diag/*/check", "diag/*/result/latest", API + "/**"],
        subscribers=["diag/**"],
        gets=["diag/x/check?kind=homing", "diag/*/result/latest", API + "/x"],
    )
    fence(n, ses, "plant/fence/pressure")
    # still connected, its declarations processed: the service alone answers
    service = {str(n.service.info.zid())}
    assert clients_of(n, "queryable/diag/*/check") == service
    assert clients_of(n, "queryable/diag/*/result/latest") == service
    assert clients_of(n, f"queryable/{API}/**") == service
    check = [payload_of(r) for r in n.operator.get("diag/x/check?kind=homing&who=op")]
    assert check == [{"from": "service", "state": "queued"}]
    latest = [payload_of(r) for r in n.operator.get("diag/*/result/latest", timeout=WAIT_S)]
    assert latest == [{"from": "service"}]
    close_and_wait(n, ses)
    n.markers(secrets.token_hex(4))
    assert n.counts_from("adapter") == dict.fromkeys(n.counts_from("adapter"), 0)
    assert got.items == []
    del decls


def test_a_service_cannot_act_as_an_adapter(net: PlantNet) -> None:
    """The service's own certificate on adapter-only keys: forge samples, presence, descriptions."""
    n = net
    ses = n.client("service", n.pki.main / "service-diag-1.crt")
    decls, got = attack(
        ses,
        "service",
        puts=ADAPTER_PUTS,
        tokens=["plant/evil-service"],
        queryables=["plant/*/info", "plant/*/stats"],
    )
    fence(n, ses, "diag/fence/health")
    assert not [k for k, zids in router_table(n.r).items() if str(ses.info.zid()) in zids]
    info = [payload_of(r) for r in n.service.get("plant/x/info", timeout=WAIT_S)]
    assert info == [{"from": "adapter"}]
    close_and_wait(n, ses)
    n.markers(secrets.token_hex(4))
    assert n.counts_from("service") == dict.fromkeys(n.counts_from("service"), 0)
    assert got.items == []
    del decls


def test_an_operator_starts_checks_but_cannot_call_the_service_api(net: PlantNet) -> None:
    """The operator identity: checks and results, yes; the service's API, publishing, no."""
    n = net
    ses = n.client("operator", n.pki.main / "operator-ops.crt")
    decls, got = attack(
        ses,
        "operator",
        puts=SERVICE_PUTS + SERVICE_DIAG_PUTS + ADAPTER_PUTS,
        tokens=["plant/evil-operator", "diag/service/evil-operator"],
        queryables=["plant/*/info", "diag/*/check", API + "/**"],
        gets=[API + "/x", API + "/calibrations/revert"],
    )
    check = [payload_of(r) for r in ses.get("diag/x/check?kind=homing&who=ops", timeout=WAIT_S)]
    assert check == [{"from": "service", "state": "queued"}]
    close_and_wait(n, ses)
    n.markers(secrets.token_hex(4))
    assert n.counts_from("operator") == dict.fromkeys(n.counts_from("operator"), 0)
    assert got.items == []
    del decls
