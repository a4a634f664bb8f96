"""Bearer-token authorisation: who may read, who may start checks.

Tokens come from the settings (``tokens`` may read and write, ``read_tokens``
read only) and from a token file, re-read whenever its modification time or
size changes, so tokens can be rotated without a restart. A token file that other
users may read (or its group write) is logged as a warning each time it is read. No
token is ever logged: messages name the file, never its contents. Comparison uses
:func:`hmac.compare_digest` against every configured token, so neither the
match nor its position leaks through timing.

Refusals (all with the API's error body):

* 401 ``auth_required`` — no ``Authorization: Bearer`` header;
* 401 ``invalid_token`` — a token that is not configured;
* 403 ``insufficient_scope`` — a read-only token on a mutating call;
* 403 ``writes_disabled`` — a mutating call while no write token is configured;
* 403 ``reads_disabled`` — a read while no token at all is configured (and reads are not
  anonymous).
"""

from __future__ import annotations

import hmac
import logging
import os
import stat
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from .errors import ApiError

__all__ = ["Scope", "TokenRegistry", "exposed_mode", "parse_token_file"]

Scope = Literal["read", "write"]
log = logging.getLogger(__name__)


def parse_token_file(text: str) -> tuple[list[str], list[str]]:
    """(write tokens, read tokens) of a token file's text.

    One token a line; blank lines and lines starting with ``#`` are ignored; a
    line ``read:<token>`` is a read-only token, ``write:<token>`` or a bare
    token may read and write.
    """
    write: list[str] = []
    read: list[str] = []
    for raw in text.splitlines():
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        if line.startswith("read:"):
            tok = line[len("read:") :].strip()
            if tok:
                read.append(tok)
        else:
            tok = line[len("write:") :].strip() if line.startswith("write:") else line
            if tok:
                write.append(tok)
    return write, read


def exposed_mode(mode: int) -> str:
    """How a token file's mode exposes it; "" if it does not.

    Other users may read (or write) it, or its group may write it (and add a token of its
    own). A group that may only read is how a service's group is meant to reach it.
    """
    what = []
    if mode & (stat.S_IROTH | stat.S_IWOTH):
        what.append("readable or writable by other users")
    if mode & stat.S_IWGRP:
        what.append("writable by its group")
    return " and ".join(what)


@dataclass(frozen=True)
class _Tokens:
    write: tuple[bytes, ...]
    read: tuple[bytes, ...]


class TokenRegistry:
    """The configured tokens, with the token file kept fresh."""

    def __init__(
        self,
        write_tokens: Sequence[str] = (),
        read_tokens: Sequence[str] = (),
        token_file: Path | None = None,
    ) -> None:
        self._static = _Tokens(
            tuple(t.encode() for t in write_tokens if t),
            tuple(t.encode() for t in read_tokens if t),
        )
        self._file = token_file
        self._file_sig: tuple[int, int] | None = None
        self._from_file = _Tokens((), ())
        self._file_error_logged = False
        self._lock = threading.Lock()
        self._refresh()

    def _refresh(self) -> None:
        if self._file is None:
            return
        try:
            st = os.stat(self._file)
        except OSError as exc:
            with self._lock:
                if not self._file_error_logged:
                    log.warning("token file %s unreadable: %s", self._file, exc)
                    self._file_error_logged = True
                self._file_sig, self._from_file = None, _Tokens((), ())
            return
        sig = (st.st_mtime_ns, st.st_size)
        with self._lock:
            if sig == self._file_sig:
                return
            loose = exposed_mode(st.st_mode)
            if loose:
                log.warning(
                    "token file %s is %s (mode %04o): chmod 600 it, or 640 with the "
                    "service's group",
                    self._file,
                    loose,
                    stat.S_IMODE(st.st_mode),
                )
            try:
                write, read = parse_token_file(self._file.read_text(encoding="utf-8"))
            except (OSError, UnicodeDecodeError) as exc:
                log.warning("token file %s unreadable: %s", self._file, exc)
                write, read = [], []
            self._from_file = _Tokens(
                tuple(t.encode() for t in write), tuple(t.encode() for t in read)
            )
            self._file_sig = sig
            self._file_error_logged = False

    def _current(self) -> _Tokens:
        self._refresh()
        with self._lock:
            f = self._from_file
        return _Tokens(self._static.write + f.write, self._static.read + f.read)

    @property
    def any_configured(self) -> bool:
        """Is any token (read or write) configured?"""
        t = self._current()
        return bool(t.write or t.read)

    @property
    def writes_enabled(self) -> bool:
        """Is any token allowed to start checks?"""
        return bool(self._current().write)

    def scope_of(self, token: str) -> Scope | None:
        """The scope of a presented token, or None if it is not configured."""
        tokens = self._current()
        presented = token.encode()
        is_write = False
        is_read = False
        for t in tokens.write:
            is_write |= hmac.compare_digest(presented, t)
        for t in tokens.read:
            is_read |= hmac.compare_digest(presented, t)
        if is_write:
            return "write"
        if is_read:
            return "read"
        return None

    def authorise(self, authorization: str | None, need: Scope) -> Scope:
        """Check an ``Authorization`` header for the scope ``need``; raise ApiError if not."""
        tokens = self._current()
        if need == "read" and not tokens.write and not tokens.read:
            raise ApiError(
                403,
                "reads_disabled",
                "no API token is configured, so nothing can be read over HTTP; set "
                "[http] tokens or token_file (STANDSTILL_HTTP__TOKEN_FILE), or anonymous_read",
            )
        if need == "write" and not tokens.write:
            raise ApiError(
                403,
                "writes_disabled",
                "no write token is configured, so checks cannot be started over HTTP; "
                "set [http] tokens or token_file (STANDSTILL_HTTP__TOKEN_FILE)",
            )
        if not authorization:
            raise ApiError(
                401,
                "auth_required",
                "this call needs an 'Authorization: Bearer <token>' header",
                headers={"WWW-Authenticate": 'Bearer realm="standstill"'},
            )
        scheme, _, token = authorization.partition(" ")
        if scheme.lower() != "bearer" or not token.strip():
            raise ApiError(
                401,
                "auth_required",
                "the Authorization header must be 'Bearer <token>'",
                headers={"WWW-Authenticate": 'Bearer realm="standstill", error="invalid_request"'},
            )
        scope = self.scope_of(token.strip())
        if scope is None:
            raise ApiError(
                401,
                "invalid_token",
                "the bearer token is not valid",
                headers={"WWW-Authenticate": 'Bearer realm="standstill", error="invalid_token"'},
            )
        if need == "write" and scope != "write":
            raise ApiError(
                403,
                "insufficient_scope",
                "this token may read but not start checks",
                details={"required_scope": "write", "token_scope": scope},
                headers={
                    "WWW-Authenticate": 'Bearer realm="standstill", error="insufficient_scope"'
                },
            )
        return scope
