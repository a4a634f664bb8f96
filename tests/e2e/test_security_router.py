"""``standstill router``: two routers linked, clients on each exchange samples.

The first test runs the command itself (``python -m service.router``) twice in
subprocesses on plain loopback TCP, as the issue asks; the second links two
routers on the recommended TLS + access-control template in this process, with
the service on one and the adapter on the other, so traffic crosses both ACLs.
"""

from __future__ import annotations

import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest
import zenoh

from service.protocol.zenoh_config import ZenohOptions, build_config
from service.router import Router

from ..support.security_util import Events, client_config, issue_test_pki, payload, router_options
from ..support.zenoh_util import ROOT, free_port

pytestmark = pytest.mark.zenoh

WAIT_S = 10.0


class RouterProcess:
    """``python -m service.router ARGS`` with its output read line by line."""

    def __init__(self, *args: str) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "service.router", *args],
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
            text=True,
        )
        self.lines: list[str] = []
        self._q: queue.Queue[str | None] = queue.Queue()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def close(self) -> int | None:
        """Stop the process (SIGTERM, then SIGKILL after 10 s); its exit status."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(WAIT_S)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(WAIT_S)
        rc = self.proc.returncode
        self._reader.join(WAIT_S)
        assert self.proc.stdout is not None
        self.proc.stdout.close()
        return rc

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self._q.put(line.rstrip("\n"))
        self._q.put(None)

    def wait_line(self, needle: str, timeout_s: float = WAIT_S) -> str:
        """The first output line containing ``needle`` (fails on timeout or exit)."""
        for line in self.lines:
            if needle in line:
                return line
        deadline = time.monotonic() + timeout_s
        while (left := deadline - time.monotonic()) > 0:
            try:
                got = self._q.get(timeout=left)
            except queue.Empty:
                break
            if got is None:
                break
            self.lines.append(got)
            if needle in got:
                return got
        raise AssertionError(f"no line with {needle!r}; output:\n" + "\n".join(self.lines))


@contextmanager
def router_process(*args: str) -> Iterator[RouterProcess]:
    r = RouterProcess(*args)
    try:
        yield r
    finally:
        r.close()


def _client(port: int) -> zenoh.Config:
    return build_config(ZenohOptions(mode="client", connect=[f"tcp/127.0.0.1:{port}"]))


def test_two_linked_routers_carry_a_sample_between_their_clients() -> None:
    pa, pb = free_port(), free_port()
    with router_process("-l", f"tcp/127.0.0.1:{pa}", "--no-multicast-scouting") as a:
        a.wait_line(f"listening on tcp/127.0.0.1:{pa}")
        with router_process(
            "-l", f"tcp/127.0.0.1:{pb}", "-e", f"tcp/127.0.0.1:{pa}", "--no-multicast-scouting"
        ) as b:
            b.wait_line(f"listening on tcp/127.0.0.1:{pb}")
            a.wait_line("link up")  # router B's link, logged by A
            got: Events[dict[str, object]] = Events()
            matched: Events[bool] = Events()
            with zenoh.open(_client(pb)) as sub_ses, zenoh.open(_client(pa)) as pub_ses:
                sub = sub_ses.declare_subscriber("demo/linked", lambda s: got(payload(s)))
                pub = pub_ses.declare_publisher("demo/linked")
                ml = pub.declare_matching_listener(lambda st: matched(bool(st.matching)))
                # a matching listener reports the current status at once when it matches
                assert matched.wait_for(lambda m: m, WAIT_S), "B's subscriber never reached A"
                pub.put(json.dumps({"n": 1}))
                assert got.wait_for(lambda o: o == {"n": 1}, WAIT_S)
                del sub, ml
            assert b.close() == 0
            b.wait_line("stopping the router")
        assert a.close() == 0


def test_a_router_refuses_another_mode_and_a_missing_config() -> None:
    for args, needle in (
        (("-m", "peer"), "router mode"),
        (("-c", "/nonexistent/router.json5"), "standstill router:"),
    ):
        r = subprocess.run(
            [sys.executable, "-m", "service.router", *args],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert r.returncode == 2, r
        assert needle in r.stdout + r.stderr


def test_linked_routers_on_the_secure_template_keep_each_acl(tmp_path: Path) -> None:
    """Service on router A, adapter on router B (B connects to A over mTLS): valves and
    pressure cross both routers; an unknown CN on B gets nothing to the adapter."""
    pki = issue_test_pki(tmp_path).main
    ca = pki / "ca.crt"
    pa, pb = free_port(), free_port()
    heard: Events[tuple[str, dict[str, object]]] = Events()
    b_opts = router_options(pki, pb)
    b_opts = ZenohOptions(
        config_file=b_opts.config_file,
        listen=b_opts.listen,
        connect=[f"tls/localhost:{pa}"],
        extra=b_opts.extra,
    )
    with (
        Router(router_options(pki, pa)) as ra,
        Router(b_opts) as rb,
        zenoh.open(client_config("service", pa, pki / "service-diag-1.crt", ca)) as svc,
        zenoh.open(client_config("adapter", pb, pki / "adapter-plant-1.crt", ca)) as ada,
        zenoh.open(client_config("operator", pb, pki / "operator-intruder.crt", ca)) as evil,
    ):
        assert "standstill-router-main" in [str(x.auth_identifier) for x in ra.session.info.links()]
        subs = [
            ada.declare_subscriber("plant/x/valves", lambda s: heard(("adapter", payload(s)))),
            svc.declare_subscriber("plant/x/pressure", lambda s: heard(("service", payload(s)))),
        ]
        matched: Events[bool] = Events()
        valves = svc.declare_publisher("plant/x/valves")
        ml = valves.declare_matching_listener(lambda st: matched(bool(st.matching)))
        assert matched.wait_for(lambda m: m, WAIT_S), "the adapter's subscriber never got to A"
        closed: Events[str] = Events()
        tl = rb.session.info.declare_transport_events_listener(
            lambda e: closed(str(e.transport.zid)) if e.kind == zenoh.SampleKind.DELETE else None
        )
        evil_zid = str(evil.info.zid())
        evil.put("plant/x/valves", json.dumps({"from": "intruder"}))
        evil.close()  # type: ignore[no-untyped-call]
        assert closed.wait_for(lambda z: z == evil_zid, WAIT_S)
        valves.put(json.dumps({"from": "service"}))
        ada.put("plant/x/pressure", json.dumps({"from": "adapter"}))
        assert heard.wait_for(lambda kv: kv == ("adapter", {"from": "service"}), WAIT_S)
        assert heard.wait_for(lambda kv: kv == ("service", {"from": "adapter"}), WAIT_S)
        # B had processed the intruder's put (then its close) before the service's put
        # reached B: had B let it through, it would be ahead on the adapter's link
        assert heard.matching(lambda kv: kv[1] == {"from": "intruder"}) == []
        del subs, ml, tl
