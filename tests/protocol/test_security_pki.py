"""``deploy/pki/make-certs.sh``: what it issues, the file modes, reuse and rotation."""

from __future__ import annotations

import shutil
import stat
import subprocess
from pathlib import Path

import pytest

from ..support.security_util import MAKE_CERTS, make_certs

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="needs openssl")


def x509(cert: Path, *opts: str) -> str:
    """``openssl x509 -noout OPTS`` of ``cert``."""
    return subprocess.run(
        ["openssl", "x509", "-in", str(cert), "-noout", *opts],
        check=True,
        capture_output=True,
        text=True,
    ).stdout


def verifies(cert: Path, ca: Path) -> bool:
    r = subprocess.run(
        ["openssl", "verify", "-CAfile", str(ca), str(cert)], capture_output=True, text=True
    )
    return r.returncode == 0


def expires_within(cert: Path, days: int) -> bool:
    r = subprocess.run(
        ["openssl", "x509", "-in", str(cert), "-noout", "-checkend", str(days * 86400)],
        capture_output=True,
    )
    return r.returncode != 0


def mode(p: Path) -> int:
    return stat.S_IMODE(p.stat().st_mode)


def test_it_issues_a_ca_a_router_and_one_client_per_role(tmp_path: Path) -> None:
    out = tmp_path / "pki"
    make_certs(
        out,
        *("-r", "main", "-H", "zenohd.plant.local", "-H", "10.0.0.5"),
        *("-s", "diag-1", "-a", "press-line", "-p", "alice", "--days", "30"),
    )
    ca = out / "ca.crt"
    assert "CA:TRUE" in x509(ca, "-ext", "basicConstraints")
    expect = {
        "router-main": ("standstill-router-main", "TLS Web Server Authentication"),
        "service-diag-1": ("standstill-service-diag-1", None),
        "adapter-press-line": ("standstill-adapter-press-line", None),
        "operator-alice": ("standstill-operator-alice", None),
    }
    for stem, (cn, server) in expect.items():
        crt, key = out / f"{stem}.crt", out / f"{stem}.key"
        assert verifies(crt, ca), stem
        assert x509(crt, "-subject", "-nameopt", "multiline").splitlines()[-1].split("= ")[-1] == cn
        ext = x509(crt, "-ext", "basicConstraints,extendedKeyUsage")
        assert "CA:FALSE" in ext and "TLS Web Client Authentication" in ext
        assert (server in ext) if server else ("Server Authentication" not in ext), stem
        assert mode(key) == 0o600 and mode(crt) == 0o644, stem
        assert "BEGIN PRIVATE KEY" in key.read_text()  # PKCS#8, as rustls reads it
        assert expires_within(crt, 31) and not expires_within(crt, 29), stem  # --days 30
    san = x509(out / "router-main.crt", "-ext", "subjectAltName")
    for name in ("DNS:localhost", "IP Address:127.0.0.1", "DNS:zenohd.plant.local", "10.0.0.5"):
        assert name in san
    assert "subjectAltName" not in x509(out / "service-diag-1.crt", "-ext", "subjectAltName")
    assert mode(out) == 0o700 and mode(out / "ca.key") == 0o600


def test_a_second_run_reuses_the_ca_and_force_rotates_a_certificate(tmp_path: Path) -> None:
    out = tmp_path / "pki"
    make_certs(out, "-s", "diag-1")
    ca, crt, key = (out / n for n in ("ca.crt", "service-diag-1.crt", "service-diag-1.key"))
    ca0, crt0, key0 = ca.read_bytes(), crt.read_bytes(), key.read_bytes()
    r = make_certs(out, "-s", "diag-1", "-a", "plant-1")
    assert "exists" in r.stdout
    assert (ca.read_bytes(), crt.read_bytes(), key.read_bytes()) == (ca0, crt0, key0)
    assert verifies(out / "adapter-plant-1.crt", ca)
    make_certs(out, "-s", "diag-1", "--force")
    assert ca.read_bytes() == ca0
    assert crt.read_bytes() != crt0 and key.read_bytes() != key0
    old = tmp_path / "old.crt"
    old.write_bytes(crt0)
    assert x509(crt, "-serial") != x509(old, "-serial")
    assert verifies(crt, ca)


def test_another_ca_does_not_vouch_for_the_same_cn(tmp_path: Path) -> None:
    make_certs(tmp_path / "a", "-s", "diag-1")
    make_certs(tmp_path / "b", "-s", "diag-1")
    crt_b = tmp_path / "b" / "service-diag-1.crt"
    assert verifies(crt_b, tmp_path / "b" / "ca.crt")
    assert not verifies(crt_b, tmp_path / "a" / "ca.crt")


@pytest.mark.parametrize(
    "args",
    [
        ("-s", "a b"),
        ("-a", "../etc"),
        ("-p", ""),
        ("-H", "zenohd.plant.local"),  # without -r
        ("-r", "main", "-H", "bad host!"),
        ("--days", "ten"),
        ("--frobnicate",),
    ],
)
def test_bad_arguments_are_refused(tmp_path: Path, args: tuple[str, ...]) -> None:
    r = subprocess.run(
        ["bash", str(MAKE_CERTS), "-o", str(tmp_path / "pki"), *args],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2, r
    assert "make-certs.sh:" in r.stderr
    assert not (tmp_path / "pki").exists()  # refused before touching anything
