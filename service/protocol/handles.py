"""Undeclaring Zenoh entities safely (the stubs leave ``undeclare`` untyped)."""

from __future__ import annotations

import logging
from typing import Any

import zenoh

__all__ = ["undeclare"]

log = logging.getLogger(__name__)


def undeclare(*entities: Any) -> None:
    """Undeclare each of ``entities`` (None is skipped), ignoring a closed session.

    Parameters
    ----------
    *entities : zenoh.Subscriber, zenoh.Publisher, zenoh.Queryable, zenoh.LivelinessToken or None
        What to undeclare, in order.
    """
    for e in entities:
        if e is None:
            continue
        try:
            e.undeclare()
        except zenoh.ZError as exc:  # already undeclared or the session is closed
            log.debug("undeclare %r: %s", e, exc)
