"""Who may do what on the OPC UA server, and over which security policies.

* **Policies.** The None policy only when the endpoint is on loopback; Basic256Sha256
  Sign & Encrypt whenever the server has a certificate, and alone off loopback
  (:func:`security_policies`; the settings refuse an endpoint off loopback without one).
* **Application certificates.** A client's application instance certificate must chain
  to a ``trust`` CA, be in its validity period, carry the OPC UA key usages and the
  client's ApplicationUri, and not be revoked (asyncua's ``CertificateValidator``);
  otherwise the session is refused (``BadCertificateUntrusted`` and kin).
* **Users.** Anonymous sessions may browse, read and subscribe; starting a check (a
  method call) needs an authenticated user: a user name and password of the settings, or
  an X.509 user token whose certificate ``trust`` vouches for (:class:`Users`,
  :class:`Permissions`). A wrong password or an untrusted user certificate is refused at
  session activation (``BadUserAccessDenied``).
"""

from __future__ import annotations

import hmac
import logging
from collections.abc import Mapping
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

from asyncua import ua
from asyncua.crypto import uacrypto
from asyncua.crypto.permission_rules import USER_TYPES, PermissionRuleset, User, UserRole
from asyncua.crypto.truststore import TrustStore
from asyncua.crypto.validator import CertificateValidator, CertificateValidatorOptions
from asyncua.server.user_managers import UserManager
from cryptography import x509

from ..settings import OpcUaSettings, is_loopback_host

__all__ = [
    "FileTrustStore",
    "Permissions",
    "UserCertificate",
    "Users",
    "endpoint_is_loopback",
    "load_trust",
    "security_policies",
    "validator",
]

log = logging.getLogger(__name__)

_CALL = ua.NodeId(ua.ObjectIds.CallRequest_Encoding_DefaultBinary)
_WRITE = ua.NodeId(ua.ObjectIds.WriteRequest_Encoding_DefaultBinary)
_USER = frozenset(ua.NodeId(t) for t in USER_TYPES) - {_WRITE}
_ANONYMOUS = _USER - {_CALL}


def endpoint_is_loopback(endpoint: str) -> bool:
    """Is the endpoint URL's host a loopback address?"""
    return is_loopback_host(urlparse(endpoint).hostname)


def security_policies(endpoint: str, has_certificate: bool) -> list[ua.SecurityPolicyType]:
    """The policies to offer (module docstring).

    Raises
    ------
    ValueError
        Off loopback without a certificate: no policy could be offered.
    """
    out: list[ua.SecurityPolicyType] = []
    if endpoint_is_loopback(endpoint):
        out.append(ua.SecurityPolicyType.NoSecurity)
    if has_certificate:
        out.append(ua.SecurityPolicyType.Basic256Sha256_SignAndEncrypt)
    if not out:
        raise ValueError(f"{endpoint}: off loopback the server needs a certificate")
    return out


class Permissions(PermissionRuleset):  # type: ignore[misc]  # asyncua is Any to mypy
    """Anonymous: read, browse, subscribe. Authenticated users: also call methods. No writes."""

    def check_validity(self, user: User, action_type_id: ua.NodeId, body: Any) -> bool:
        if user.role is UserRole.User:
            return action_type_id in _USER
        if user.role is UserRole.Anonymous:
            return action_type_id in _ANONYMOUS
        return False  # no one is an administrator of this address space


class UserCertificate(bytes):
    """The DER of a certificate presented as an X.509 *user* token (not the channel's)."""


class Users(UserManager):  # type: ignore[misc]  # asyncua is Any to mypy
    """The settings' users, trusted user certificates, and (if allowed) anonymous sessions.

    asyncua hands :meth:`get_user` the secure channel's application certificate when the
    token is anonymous or a user name, and the token's certificate for an X.509 token;
    the server marks the latter as :class:`UserCertificate` so that a trusted *application*
    never passes for an authenticated *user*.
    """

    def __init__(
        self,
        passwords: Mapping[str, str],
        trust: TrustStore | None,
        certificate_users: bool,
        anonymous: bool,
    ) -> None:
        self._passwords = {u.encode(): p.encode() for u, p in passwords.items()}
        self._trust = trust
        self._certificate_users = certificate_users
        self._anonymous = anonymous

    def get_user(
        self,
        iserver: Any,
        username: str | None = None,
        password: str | None = None,
        certificate: Any = None,
    ) -> User | None:
        if username is not None:
            return self._password_user(username, password or "")
        if isinstance(certificate, UserCertificate):
            return self._certificate_user(bytes(certificate))
        return User(role=UserRole.Anonymous) if self._anonymous else None

    def _password_user(self, username: str, password: str) -> User | None:
        want = self._passwords.get(username.encode())
        # compare against a stand-in when the user is unknown: the same time either way
        ok = hmac.compare_digest(password.encode(), want if want is not None else b"\0" * 32)
        if want is None or not ok:
            log.warning("OPC UA: user %r refused (unknown user or wrong password)", username)
            return None
        return User(role=UserRole.User, name=username)

    def _certificate_user(self, der: bytes) -> User | None:
        if not self._certificate_users or self._trust is None:
            log.warning("OPC UA: X.509 user tokens are not accepted")
            return None
        try:
            cert = x509.load_der_x509_certificate(der)
        except ValueError:
            return None
        if not self._trust.is_trusted(cert) or self._trust.is_revoked(cert):
            log.warning("OPC UA: user certificate %s refused (not trusted)", cert.subject)
            return None
        cns = cert.subject.get_attributes_for_oid(x509.NameOID.COMMON_NAME)
        name = str(cns[0].value) if cns else cert.subject.rfc4514_string()
        return User(role=UserRole.User, name=name)


class FileTrustStore(TrustStore):  # type: ignore[misc]  # asyncua is Any to mypy
    """asyncua's trust store, whose locations may also be single files.

    In a directory, every ``*.pem``/``*.der`` that is a certificate (or a CRL) counts;
    anything else there (a private key beside its CA, say) is skipped with a warning.
    """

    async def _load_trust_location(self, location: Path) -> list[x509.Certificate]:
        files = [location] if location.is_file() else sorted(location.glob("*.*"))
        certs: list[x509.Certificate] = []
        for f in files:
            if f.suffix.lower() not in (".pem", ".der", ".crt"):
                continue
            try:
                certs.append(await uacrypto.load_certificate(f, _fmt(f)))
            except ValueError:
                if f == location:
                    raise ValueError(f"opcua: {f} is not a certificate") from None
                log.warning("opcua: %s is not a certificate; not trusted", f)
        return certs

    async def _load_crl_location(self, location: Path) -> list[x509.RevokedCertificate]:
        files = [location] if location.is_file() else sorted(location.glob("*.*"))
        revoked: list[x509.RevokedCertificate] = []
        for f in files:
            data = f.read_bytes()
            try:
                crl = (
                    x509.load_der_x509_crl(data)
                    if f.suffix.lower() == ".der"
                    else x509.load_pem_x509_crl(data)
                )
            except ValueError:
                log.warning("opcua: %s is not a certificate revocation list", f)
                continue
            revoked.extend(crl)
        return revoked


def _fmt(f: Path) -> str:
    return "der" if f.suffix.lower() == ".der" else "pem"


async def load_trust(s: OpcUaSettings) -> TrustStore | None:
    """The trust store of ``s.trust`` and ``s.crl`` (None when nothing is trusted).

    Raises
    ------
    FileNotFoundError, ValueError
        A location that does not exist, or no certificate in them all.
    """
    if not s.trust:
        return None
    for p in [*s.trust, *s.crl]:
        if not Path(p).exists():
            raise FileNotFoundError(f"opcua: {p} does not exist")
    store = FileTrustStore([Path(p) for p in s.trust], [Path(p) for p in s.crl])
    try:
        await store.load()
    except ValueError as exc:
        if "empty store" in str(exc):
            raise ValueError(f"opcua: no certificate in trust {s.trust}") from None
        raise
    return store


def validator(trust: TrustStore) -> CertificateValidator:
    """Client application certificates: trusted, in time, OPC UA key usages, URI, not revoked."""
    opts = CertificateValidatorOptions.TRUSTED_VALIDATION | CertificateValidatorOptions.PEER_CLIENT
    return CertificateValidator(opts, trust)
