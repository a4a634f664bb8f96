"""The OPC UA server's security, with asyncua's own client and the deploy kit's certificates.

``deploy/pki/make-opcua-certs.sh`` issues two PKIs: the plant's (the server trusts its CA)
and a stranger's. Over Basic256Sha256 Sign & Encrypt a client of the plant's PKI reads,
and calls StartCheck with its certificate as user token; anonymous over the same channel
reads and may not call; a stranger's application certificate, a certificate for another
ApplicationUri, and a stranger's user certificate are all refused. The server itself
refuses to start with a certificate that is not for its ApplicationUri.
"""

from __future__ import annotations

import asyncio
import shutil
import stat
import subprocess
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from asyncua import Client, ua
from asyncua.crypto.security_policies import SecurityPolicyBasic256Sha256
from asyncua.ua.uaerrors import BadUserAccessDenied, UaStatusCodeError

from service.opcua import OpcUaServer
from service.settings import Settings

from ..support.fake_service import FakePort
from ..support.opcua_util import ns, read, start_check
from ..support.zenoh_util import ROOT, free_port

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="needs openssl")

SCRIPT = ROOT / "deploy" / "pki" / "make-opcua-certs.sh"
MAKE_CERTS = ROOT / "deploy" / "pki" / "make-certs.sh"
SERVER = "diag-ua"
APP_URI = f"urn:standstill:opcua:{SERVER}"


def make(out: Path, *args: str) -> str:
    r = subprocess.run(
        ["bash", str(SCRIPT), "-o", str(out), *args], capture_output=True, text=True, check=False
    )
    assert r.returncode == 0, r.stderr
    return r.stdout


@dataclass
class Pki:
    ours: Path
    theirs: Path

    def cert(self, who: str, pki: str = "ours") -> tuple[Path, Path]:
        d = (self.ours if pki == "ours" else self.theirs) / "opcua"
        return d / f"{who}.pem", d / f"{who}-key.pem"


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Pki:
    tmp = tmp_path_factory.mktemp("opcua-pki")
    make(tmp / "ours", "-S", SERVER, "-c", "scada", "-c", "historian")
    make(tmp / "theirs", "-S", SERVER, "-c", "scada")  # same names, another CA
    return Pki(tmp / "ours", tmp / "theirs")


@dataclass
class Env:
    fake: FakePort
    url: str
    pki: Pki


@pytest.fixture(scope="module")
def env(pki: Pki, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Env]:
    tmp = tmp_path_factory.mktemp("opcua-sec")
    url = f"opc.tcp://127.0.0.1:{free_port()}/standstill/"
    cert, key = pki.cert(f"server-{SERVER}")
    settings = Settings(
        instance=SERVER,
        store={"path": tmp / "checks.sqlite3"},
        opcua={
            "enabled": True,
            "endpoint": url,
            "certificate": cert,
            "private_key": key,
            "trust": [pki.ours / "opcua" / "ca.pem"],
        },
    )
    with FakePort(settings) as fake:
        fake.add("abs-s", "absolute")
        fake.add("abs-t", "absolute")
        with OpcUaServer(settings, fake):
            yield Env(fake, url, pki)


async def secure_client(
    env: Env, who: str = "client-scada", pki: str = "ours", uri: str | None = None,
    user_cert: tuple[Path, Path] | None = None,
) -> Client:  # fmt: skip
    c = Client(env.url)
    c.application_uri = uri or f"urn:standstill:opcua:client:{who.removeprefix('client-')}"
    cert, key = env.pki.cert(who, pki)
    await c.set_security(
        SecurityPolicyBasic256Sha256, str(cert), str(key),
        mode=ua.MessageSecurityMode.SignAndEncrypt,
    )  # fmt: skip
    if user_cert is not None:
        await c.load_client_certificate(str(user_cert[0]))
        await c.load_private_key(user_cert[1])
    return c


def run(coro: Any) -> Any:
    return asyncio.run(coro)


# ------------------------------------------------------------------ the script
def mode(p: Path) -> int:
    return stat.S_IMODE(p.stat().st_mode)


def text(cert: Path) -> str:
    return subprocess.run(
        ["openssl", "x509", "-in", str(cert), "-noout", "-text"],
        check=True, capture_output=True, text=True,
    ).stdout  # fmt: skip


def test_the_script_issues_opc_ua_application_certificates(pki: Pki, tmp_path: Path) -> None:
    d = pki.ours / "opcua"
    server = text(d / f"server-{SERVER}.pem")
    assert f"URI:{APP_URI}" in server and "DNS:localhost" in server
    assert "Public-Key: (2048 bit)" in server and "sha256WithRSAEncryption" in server
    assert "Digital Signature, Non Repudiation, Key Encipherment, Data Encipherment" in server
    assert "TLS Web Server Authentication, TLS Web Client Authentication" in server
    client = text(d / "client-scada.pem")
    assert "URI:urn:standstill:opcua:client:scada" in client
    assert "TLS Web Client Authentication" in client and "Server Authentication" not in client
    assert "CA:TRUE" in text(d / "ca.pem")
    for key in d.glob("*-key.pem"):
        assert mode(key) == 0o600, key
    assert mode(d) == 0o700 and mode(d / "ca.pem") == 0o644
    assert (d / "client-scada.der").read_bytes()[:1] == b"\x30"  # DER too, for other tools
    r = subprocess.run(
        ["openssl", "verify", "-CAfile", str(d / "ca.pem"), str(d / "client-historian.pem")],
        capture_output=True, text=True,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    # a second run reuses the CA and leaves what exists
    before = (d / "ca.pem").read_bytes(), (d / "client-scada.pem").read_bytes()
    out = make(pki.ours, "-c", "scada")
    assert "exists" in out
    assert ((d / "ca.pem").read_bytes(), (d / "client-scada.pem").read_bytes()) == before
    # beside make-certs.sh in one directory: each keeps to its own files
    both = tmp_path / "pki"
    make(both, "-S", "x")
    subprocess.run(["bash", str(MAKE_CERTS), "-o", str(both), "-s", "x"], check=True,
                   capture_output=True)  # fmt: skip
    assert (both / "ca.crt").is_file() and (both / "service-x.crt").is_file()
    assert (both / "opcua" / "ca.pem").is_file() and (both / "opcua" / "server-x.pem").is_file()
    assert "ASN1 OID: prime256v1" in text(both / "service-x.crt")  # the Zenoh PKI unchanged
    bad = subprocess.run(["bash", str(SCRIPT), "-o", str(both), "-S", "no spaces"],
                         capture_output=True, text=True)  # fmt: skip
    assert bad.returncode == 2 and "must match" in bad.stderr


# ------------------------------------------------------------------ the server
def test_the_endpoints_offer_none_on_loopback_and_sign_and_encrypt(env: Env) -> None:
    async def body() -> None:
        async with Client(env.url) as c:
            eps = await c.get_endpoints()
        modes = {(e.SecurityPolicyUri.rsplit("#", 1)[-1], e.SecurityMode) for e in eps}
        assert modes == {
            ("None", ua.MessageSecurityMode.None_),
            ("Basic256Sha256", ua.MessageSecurityMode.SignAndEncrypt),
        }
        secure = next(e for e in eps if e.SecurityMode == ua.MessageSecurityMode.SignAndEncrypt)
        tokens = {t.TokenType for t in secure.UserIdentityTokens}
        assert tokens == {ua.UserTokenType.Anonymous, ua.UserTokenType.Certificate}
        assert secure.Server.ApplicationUri == APP_URI

    run(body())


def test_a_trusted_client_reads_and_starts_a_check_with_its_certificate(env: Env) -> None:
    async def body() -> None:
        me = env.pki.cert("client-scada")
        c = await secure_client(env, user_cert=me)
        async with c:
            idx = await ns(c)
            assert (await read(c, idx, "abs-s.ParameterSet.SensorKind")).Value.Value == "absolute"
            cid, state, _ = await start_check(c, idx, "abs-s", "self_check")
            assert state == "running" and env.fake.started[-1] == ("abs-s", "self_check")
        await asyncio.to_thread(lambda: env.fake.finish(cid, "ok"))

    run(body())


def test_anonymous_on_a_secure_channel_reads_and_may_not_call(env: Env) -> None:
    async def body() -> None:
        before = list(env.fake.started)
        async with await secure_client(env, "client-historian") as c:  # a trusted app, no user
            idx = await ns(c)
            assert (await read(c, idx, "abs-t.DeviceHealth")).Value.Value == 0
            with pytest.raises(BadUserAccessDenied):
                await start_check(c, idx, "abs-t", "self_check")
        assert env.fake.started == before

    run(body())


@pytest.mark.parametrize(
    ("who", "issuer", "uri", "why"),
    [
        ("client-scada", "theirs", None, ua.StatusCodes.BadCertificateUntrusted),
        ("server-diag-ua", "theirs", APP_URI, ua.StatusCodes.BadCertificateUntrusted),
        ("client-scada", "ours", "urn:somebody:else", ua.StatusCodes.BadCertificateUriInvalid),
    ],
    ids=["stranger-ca", "stranger-server-cert", "uri-mismatch"],
)
def test_a_wrong_application_certificate_is_refused(
    env: Env, who: str, issuer: str, uri: str | None, why: int
) -> None:
    async def body() -> None:
        c = await secure_client(env, who, issuer, uri)
        with pytest.raises(UaStatusCodeError) as refused:
            async with c:
                await ns(c)
        assert refused.value.code == why

    run(body())


def test_a_strangers_user_certificate_is_refused(env: Env) -> None:
    async def body() -> None:
        stranger = env.pki.cert("client-scada", "theirs")
        c = await secure_client(env, "client-historian", user_cert=stranger)
        with pytest.raises(BadUserAccessDenied):
            async with c:
                await ns(c)

    run(body())


def test_the_server_refuses_a_certificate_for_another_uri(pki: Pki, tmp_path: Path) -> None:
    cert, key = pki.cert(f"server-{SERVER}")
    settings = Settings(
        instance="another-name",
        store={"path": tmp_path / "c.sqlite3"},
        opcua={
            "enabled": True,
            "endpoint": f"opc.tcp://127.0.0.1:{free_port()}/",
            "certificate": cert,
            "private_key": key,
            "trust": [pki.ours / "opcua" / "ca.pem"],
        },
    )
    with FakePort(settings) as fake, pytest.raises(RuntimeError, match="not for the Appli"):
        OpcUaServer(settings, fake).start()
