"""PROTOCOL.md key expressions, built from configurable prefixes.

The plant prefix (``plant`` by default) and the service prefix (``diag``) may
each be one or more key chunks (``site-3/plant``), but never contain wildcards
or the characters Zenoh reserves (``* $ ? #``). Actuator ids follow
``[A-Za-z0-9_-]{1,64}`` (PROTOCOL.md), so that an id is always one chunk.

Examples
--------
>>> k = PlantKeys()
>>> k.pressure("press-7")
'plant/press-7/pressure'
>>> k.aid_of_token("plant/press-7")
'press-7'
>>> DiagKeys("site/diag").check("press-7")
'site/diag/press-7/check'
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from service.core.params import AID_PATTERN

__all__ = [
    "AID_RE",
    "validate_aid",
    "validate_prefix",
    "validate_selector",
    "PlantKeys",
    "DiagKeys",
]

AID_RE = re.compile(AID_PATTERN)
_CHUNK_RE = re.compile(r"^[A-Za-z0-9_.~+=@:%-]+$")
_SELECTOR_RE = re.compile(r"^(\*|\*\*|[A-Za-z0-9_-]*(\$\*[A-Za-z0-9_-]*)*)$")


def validate_aid(aid: str) -> str:
    """Return ``aid`` if it is a PROTOCOL.md actuator id, else raise ``ValueError``.

    Parameters
    ----------
    aid : str
        Candidate actuator id.

    Returns
    -------
    str
        The same id.
    """
    if not isinstance(aid, str) or not AID_RE.match(aid):
        raise ValueError(f"actuator id must match {AID_PATTERN}, got {aid!r}")
    return aid


def validate_prefix(prefix: str) -> str:
    """Return ``prefix`` if it is a wildcard-free key expression, else raise ``ValueError``.

    Parameters
    ----------
    prefix : str
        One or more ``/``-separated chunks, none empty, no ``* $ ? #``.

    Returns
    -------
    str
        The same prefix.
    """
    if not isinstance(prefix, str) or not prefix:
        raise ValueError("a key prefix must be a non-empty string")
    for chunk in prefix.split("/"):
        if not _CHUNK_RE.match(chunk):
            raise ValueError(
                f"key prefix {prefix!r}: chunk {chunk!r} is empty or holds a reserved character"
            )
    return prefix


def validate_selector(selector: str) -> str:
    """Return ``selector`` if it selects actuator ids within one chunk, else raise ``ValueError``.

    Parameters
    ----------
    selector : str
        ``*`` (every actuator), an actuator id, or a chunk with ``$*`` sub-chunk
        wildcards such as ``press-$*`` (Zenoh key-expression syntax).

    Returns
    -------
    str
        The same selector.
    """
    if not isinstance(selector, str) or not selector or selector == "**":
        raise ValueError(f"actuator selector must be one key chunk, got {selector!r}")
    if not _SELECTOR_RE.match(selector):
        raise ValueError(
            f"actuator selector {selector!r} must be '*', an actuator id or a chunk with '$*'"
        )
    return selector


@dataclass(frozen=True)
class PlantKeys:
    """Keys of the plant side: ``<prefix>/<aid>/...``.

    Parameters
    ----------
    prefix : str
        The plant prefix, ``plant`` by default.
    """

    prefix: str = "plant"

    def __post_init__(self) -> None:
        validate_prefix(self.prefix)

    def _k(self, aid: str, suffix: str) -> str:
        return f"{self.prefix}/{validate_aid(aid)}/{suffix}"

    def token(self, aid: str) -> str:
        """Liveliness token of a served actuator, ``plant/<aid>``."""
        return f"{self.prefix}/{validate_aid(aid)}"

    def tokens(self, selector: str = "*") -> str:
        """Liveliness key expression matching the tokens of the selected actuators."""
        return f"{self.prefix}/{validate_selector(selector)}"

    def aid_of_token(self, key: str) -> str | None:
        """The actuator id of a liveliness token key, or None if it is not one."""
        head = self.prefix + "/"
        if not key.startswith(head):
            return None
        aid = key[len(head) :]
        return aid if AID_RE.match(aid) else None

    def pressure(self, aid: str) -> str:
        """``plant/<aid>/pressure``."""
        return self._k(aid, "pressure")

    def position(self, aid: str) -> str:
        """``plant/<aid>/position``."""
        return self._k(aid, "position")

    def window(self, aid: str) -> str:
        """``plant/<aid>/window``."""
        return self._k(aid, "window")

    def window_request(self, aid: str) -> str:
        """``plant/<aid>/window/request``."""
        return self._k(aid, "window/request")

    def valves(self, aid: str) -> str:
        """``plant/<aid>/valves``."""
        return self._k(aid, "valves")

    def release(self, aid: str) -> str:
        """``plant/<aid>/valves/release``."""
        return self._k(aid, "valves/release")

    def info(self, aid: str) -> str:
        """Queryable ``plant/<aid>/info`` (actuator description)."""
        return self._k(aid, "info")

    def stats(self, aid: str) -> str:
        """Queryable ``plant/<aid>/stats`` (extension: the adapter's counters)."""
        return self._k(aid, "stats")


@dataclass(frozen=True)
class DiagKeys:
    """Keys of the service side: ``<prefix>/<aid>/...`` and ``<prefix>/service/<instance>``.

    Parameters
    ----------
    prefix : str
        The service prefix, ``diag`` by default.
    """

    prefix: str = "diag"

    def __post_init__(self) -> None:
        validate_prefix(self.prefix)

    def _k(self, aid: str, suffix: str) -> str:
        return f"{self.prefix}/{validate_aid(aid)}/{suffix}"

    def service_token(self, instance: str) -> str:
        """Liveliness token of a service instance, ``diag/service/<instance>``."""
        return f"{self.prefix}/service/{validate_aid(instance)}"

    def services(self) -> str:
        """Key expression of every instance's liveliness token, ``diag/service/*``."""
        return f"{self.prefix}/service/*"

    def instance_of_token(self, key: str) -> str | None:
        """The instance of a ``diag/service/<instance>`` token key, or None if it is not one."""
        head = self.prefix + "/service/"
        if not key.startswith(head):
            return None
        inst = key[len(head) :]
        return inst if AID_RE.match(inst) else None

    def lease(self, aid: str, instance: str) -> str:
        """Liveliness token ``diag/lease/<aid>/<instance>``: ``instance`` holds the lease of
        ``aid`` (a token has no payload, so its holder is the last chunk)."""
        return f"{self.prefix}/lease/{validate_aid(aid)}/{validate_aid(instance)}"

    def leases(self) -> str:
        """Key expression of every lease token, ``diag/lease/*/*``."""
        return f"{self.prefix}/lease/*/*"

    def lease_of(self, key: str) -> tuple[str, str] | None:
        """``(aid, instance)`` of a ``diag/lease/<aid>/<instance>`` key, or None."""
        head = self.prefix + "/lease/"
        if not key.startswith(head):
            return None
        parts = key[len(head) :].split("/")
        if len(parts) != 2 or not all(AID_RE.match(p) for p in parts):
            return None
        return parts[0], parts[1]

    def check(self, aid: str) -> str:
        """Queryable ``diag/<aid>/check``."""
        return self._k(aid, "check")

    def live(self, aid: str) -> str:
        """``diag/<aid>/live``."""
        return self._k(aid, "live")

    def result(self, aid: str) -> str:
        """``diag/<aid>/result``."""
        return self._k(aid, "result")

    def offset(self, aid: str) -> str:
        """``diag/<aid>/offset``."""
        return self._k(aid, "offset")

    def health(self, aid: str) -> str:
        """``diag/<aid>/health``."""
        return self._k(aid, "health")

    def state(self, aid: str) -> str:
        """``diag/<aid>/state`` (extension): the actuator's check queued, running or finished."""
        return self._k(aid, "state")

    def api(self, instance: str, op: str) -> str:
        """Queryable ``diag/service/<instance>/api/<op>`` (extension): the service's own
        API for its REST process and for other instances."""
        return f"{self.prefix}/service/{validate_aid(instance)}/api/{op}"

    def api_all(self, instance: str) -> str:
        """Every API queryable of ``instance``."""
        return f"{self.prefix}/service/{validate_aid(instance)}/api/**"

    def result_latest(self, aid: str) -> str:
        """Queryable ``diag/<aid>/result/latest``."""
        return self._k(aid, "result/latest")

    def check_all(self) -> str:
        """Key expression of every actuator's check queryable."""
        return f"{self.prefix}/*/check"

    def result_latest_all(self) -> str:
        """Key expression of every actuator's latest-result queryable."""
        return f"{self.prefix}/*/result/latest"

    def aid_of(self, key: str, suffix: str) -> str | None:
        """The actuator id in ``<prefix>/<aid>/<suffix>``, or None if ``key`` is not that."""
        head, tail = self.prefix + "/", "/" + suffix
        if not (key.startswith(head) and key.endswith(tail)):
            return None
        aid = key[len(head) : -len(tail)]
        return aid if AID_RE.match(aid) else None
