"""Loopback unless configured, no multicast unless configured, and where a session listens."""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path
from typing import Any

import pytest
import zenoh

from service.protocol.zenoh_config import (
    LOOPBACK_LISTEN,
    ZenohOptions,
    add_zenoh_arguments,
    build_config,
    listening_locators,
    log_listening,
    options_from_args,
)

from ..support.security_util import TEMPLATES, Events
from ..support.zenoh_util import free_port

ZENOH_DEFAULT_LISTEN = json.loads(zenoh.Config().get_json("listen/endpoints"))


def get(conf: zenoh.Config, key: str) -> Any:
    return json.loads(conf.get_json(key))


def test_nothing_configured_means_loopback_and_no_multicast() -> None:
    for opts, listen in (
        (None, ["tcp/127.0.0.1:0"]),
        (ZenohOptions(mode="peer"), ["tcp/127.0.0.1:0"]),
        (ZenohOptions(mode="router"), ["tcp/127.0.0.1:7447"]),
        (ZenohOptions(mode="client"), ZENOH_DEFAULT_LISTEN),  # a client listens nowhere
    ):
        conf = build_config(opts)
        assert get(conf, "listen/endpoints") == listen, opts
        assert get(conf, "scouting/multicast/enabled") is False, opts
        assert get(conf, "adminspace/enabled") is True
        assert get(conf, "adminspace/permissions/write") is False
    assert LOOPBACK_LISTEN["peer"] == ["tcp/127.0.0.1:0"]


def test_what_is_configured_is_kept(tmp_path: Path) -> None:
    cfg = tmp_path / "z.json5"
    cfg.write_text(
        '{ mode: "peer", listen: { endpoints: ["tcp/0.0.0.0:7460"] },'
        " scouting: { multicast: { enabled: true } } }"
    )
    conf = build_config(ZenohOptions(config_file=cfg))
    assert get(conf, "listen/endpoints") == ["tcp/0.0.0.0:7460"]
    assert get(conf, "scouting/multicast/enabled") is True
    conf = build_config(ZenohOptions(config_file=cfg, no_multicast_scouting=True, listen=[]))
    assert get(conf, "listen/endpoints") == []
    assert get(conf, "scouting/multicast/enabled") is False
    conf = build_config(ZenohOptions(config_file=TEMPLATES / "router.json5"))
    assert get(conf, "listen/endpoints") == ["tls/0.0.0.0:7447"]
    conf = build_config(ZenohOptions(multicast_scouting=True))
    assert get(conf, "scouting/multicast/enabled") is True
    # --cfg comes last and may undo the defaults
    ap = argparse.ArgumentParser()
    add_zenoh_arguments(ap)
    args = ap.parse_args(
        ["--cfg", 'listen/endpoints:["tcp/127.0.0.1:7461"]', "--cfg", "adminspace/enabled:false"]
    )
    conf = build_config(options_from_args(args))
    assert get(conf, "listen/endpoints") == ["tcp/127.0.0.1:7461"]
    assert get(conf, "adminspace/enabled") is False


def _listening_ports_by_address() -> dict[int, set[str]]:
    """Listening TCP sockets of this host, port → local addresses (hex, /proc/net)."""
    out: dict[int, set[str]] = {}
    for name in ("tcp", "tcp6"):
        path = Path("/proc/net") / name
        if not path.exists():
            continue
        for line in path.read_text().splitlines()[1:]:
            fields = line.split()
            if fields[3] != "0A":  # LISTEN
                continue
            addr, port = fields[1].rsplit(":", 1)
            out.setdefault(int(port, 16), set()).add(addr)
    return out


@pytest.mark.zenoh
def test_a_default_session_listens_on_loopback_and_says_where(
    caplog: pytest.LogCaptureFixture,
) -> None:
    with zenoh.open(build_config()) as ses:
        with caplog.at_level(logging.INFO, logger="service.protocol.zenoh_config"):
            locators = log_listening(ses)
        assert len(locators) == 1, locators
        proto, _, hostport = locators[0].partition("/")
        host, _, port_s = hostport.rpartition(":")
        assert (proto, host) == ("tcp", "127.0.0.1") and int(port_s) > 0
        assert f"listening on {locators[0]}" in caplog.text
        if Path("/proc/net/tcp").exists():
            addrs = _listening_ports_by_address()[int(port_s)]
            assert addrs == {"0100007F"}, addrs  # 127.0.0.1 only, no 0.0.0.0 / [::]
        # the locator is real: a client connects to it
        opened: Events[str] = Events()
        listener = ses.info.declare_transport_events_listener(
            lambda e: opened(str(e.transport.zid)) if e.kind == zenoh.SampleKind.PUT else None
        )
        conf = build_config(ZenohOptions(mode="client", connect=locators))
        with zenoh.open(conf) as client:
            assert listening_locators(client) == []
            assert opened.wait_for(lambda z: z == str(client.info.zid()))
        listener.undeclare()  # type: ignore[no-untyped-call]


@pytest.mark.zenoh
def test_an_explicit_endpoint_is_what_the_session_reports() -> None:
    port = free_port()
    conf = build_config(ZenohOptions(mode="router", listen=[f"tcp/127.0.0.1:{port}"]))
    with zenoh.open(conf) as ses:
        assert listening_locators(ses) == [f"tcp/127.0.0.1:{port}"]
