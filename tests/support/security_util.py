"""Helpers of the security tests: certificates from deploy/pki, configs from deploy/zenoh.

Every session is built from the deployment templates themselves (the same
files docs/operations.md installs), with only the certificate paths and the
loopback endpoints overridden, as ``--cfg KEY:VALUE`` would.
"""

from __future__ import annotations

import json
import subprocess
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Generic, TypeVar

import zenoh

from service.protocol.zenoh_config import ZenohOptions, build_config

ROOT = Path(__file__).resolve().parents[2]
MAKE_CERTS = ROOT / "deploy" / "pki" / "make-certs.sh"
TEMPLATES = ROOT / "deploy" / "zenoh"

T = TypeVar("T")


def make_certs(out: Path, *args: str) -> subprocess.CompletedProcess[str]:
    """Run ``deploy/pki/make-certs.sh -o out args...``; raise if it fails."""
    return subprocess.run(
        ["bash", str(MAKE_CERTS), "-o", str(out), *args],
        check=True,
        capture_output=True,
        text=True,
        timeout=60,
    )


@dataclass(frozen=True)
class Pki:
    """The plant's CA with the identities of the router template, and a rogue CA.

    ``main`` holds ``router-main``, ``service-diag-1``, ``adapter-plant-1`` and
    ``operator-ops`` (the CNs listed in ``deploy/zenoh/router.json5``) and
    ``operator-intruder`` (signed by the plant's CA, CN not listed). ``rogue``
    is another CA that issued ``service-diag-1`` and ``adapter-plant-1``: the
    right CNs from the wrong CA.
    """

    main: Path
    rogue: Path


def issue_test_pki(base: Path) -> Pki:
    """Generate :class:`Pki` under ``base`` with the project's script."""
    main, rogue = base / "pki", base / "rogue"
    make_certs(main, "-r", "main", "-s", "diag-1", "-a", "plant-1", "-p", "ops", "-p", "intruder")
    make_certs(rogue, "-s", "diag-1", "-a", "plant-1")
    return Pki(main, rogue)


def _tls(**paths: str | None) -> tuple[tuple[str, str], ...]:
    return tuple((f"transport/link/tls/{k}", json.dumps(v)) for k, v in paths.items())


def router_options(pki: Path, port: int) -> ZenohOptions:
    """``deploy/zenoh/router.json5`` on ``tls/127.0.0.1:<port>``, certificates from ``pki``."""
    return ZenohOptions(
        config_file=TEMPLATES / "router.json5",
        listen=[f"tls/127.0.0.1:{port}"],
        extra=_tls(
            root_ca_certificate=str(pki / "ca.crt"),
            listen_certificate=str(pki / "router-main.crt"),
            listen_private_key=str(pki / "router-main.key"),
            connect_certificate=str(pki / "router-main.crt"),
            connect_private_key=str(pki / "router-main.key"),
        ),
    )


def client_config(
    role: str,
    port: int,
    cert: Path | None,
    ca: Path,
    host: str = "localhost",
) -> zenoh.Config:
    """``deploy/zenoh/<role>.json5`` connecting to ``tls/<host>:<port>``.

    Parameters
    ----------
    role : {"service", "adapter", "operator"}
        Which template.
    port : int
        The router's port.
    cert : Path, optional
        ``<stem>.crt`` with its ``<stem>.key`` beside it; None for no client
        certificate at all.
    ca : Path
        The CA certificate the client trusts (the router's).
    host : str
        The router's name as the client knows it (checked against its SANs).
    """
    paths: dict[str, str | None] = {"root_ca_certificate": str(ca)}
    paths["connect_certificate"] = None if cert is None else str(cert)
    paths["connect_private_key"] = None if cert is None else str(cert.with_suffix(".key"))
    return build_config(
        ZenohOptions(
            config_file=TEMPLATES / f"{role}.json5",
            connect=[f"tls/{host}:{port}"],
            extra=_tls(**paths),
        )
    )


class Events(Generic[T]):
    """A thread-safe record of callback arguments; wait for one without sleeping."""

    def __init__(self) -> None:
        self.items: list[T] = []
        self._cond = threading.Condition()

    def __call__(self, item: T) -> None:
        with self._cond:
            self.items.append(item)
            self._cond.notify_all()

    def wait_for(self, pred: Callable[[T], bool], timeout_s: float = 5.0) -> T | None:
        """The first recorded item matching ``pred``, waiting up to ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                for item in self.items:
                    if pred(item):
                        return item
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cond.wait(left)

    def matching(self, pred: Callable[[T], bool]) -> list[T]:
        """Every recorded item matching ``pred``."""
        with self._cond:
            return [x for x in self.items if pred(x)]


def equals(want: object) -> Callable[[object], bool]:
    """A predicate for :meth:`Events.wait_for`: the item equals ``want``."""
    return lambda item: item == want


def payload(sample: zenoh.Sample) -> dict[str, Any]:
    """A sample's JSON object payload ({} if it is not one)."""
    try:
        obj = json.loads(sample.payload.to_bytes())
    except ValueError:
        return {}
    return obj if isinstance(obj, dict) else {}


def router_table(router: zenoh.Session) -> dict[str, set[str]]:
    """The router's routing table from its admin space: ``kind/key`` → client zids.

    E.g. ``{"queryable/diag/*/check": {"<zid of the service>"}}``: what the
    router accepted and routes to, whoever declared it.
    """
    rzid = str(router.info.zid())
    head = f"@/{rzid}/router/"
    out: dict[str, set[str]] = {}
    for reply in router.get(f"@/{rzid}/router/**", timeout=5.0):
        if reply.ok is None:
            continue
        key = str(reply.ok.key_expr)
        kind = key[len(head) :].split("/", 1)[0]
        if kind not in ("subscriber", "queryable", "token"):
            continue
        doc = json.loads(reply.ok.payload.to_bytes())
        out[key[len(head) :]] = set(doc.get("clients", [])) | set(doc.get("peers", []))
    return out
