"""The service's own API over Zenoh: ``diag/service/<instance>/api/<op>`` queryables.

The REST process (:class:`~service.engine.remote_port.RemotePort`) and other
instances use it. Each operation takes the query's JSON payload (an object,
possibly empty) and answers one JSON reply, or an error reply
``{"error": code, "reason": ...}`` (a refusal's :meth:`~service.core.errors.CheckRefused.to_json`).

Every reply's key is the instance's own (``diag/service/<instance>/api/<op>``), so one
wildcard get on ``diag/service/*/api/<op>`` fans an operation out to the whole fleet
and says who answered (:mod:`service.engine.fleet_port`); error replies carry
``"instance"``.

Answers are small (no actuator descriptions in lists, no traces decoded): the
trace op replies with the stored, compressed blob as it is, so the engine
spends no time on it. Every handler runs on the node's query thread, never on
the real-time loop.

==================  ==========================================  =====================
op                  payload                                     reply
==================  ==========================================  =====================
``actuators``       ``{"owned"?}``                              ``[ActuatorView]`` (``owned``:
                                                                those this instance answers for)
``actuator``        ``{"aid", "owned"?}``                       ``ActuatorView`` + description
                                                                (``owned``: null unless it answers)
``start``           ``{"aid", "kind", "check_id"?}``            ``CheckView``, or ``not_owner``
                                                                with ``owner`` (ask that one)
``ownership``       ``{}``                                      serve, pins, leases, checks
``check``           ``{"check_id"}``                            ``CheckView`` or null
``queue``           ``{}``                                      ``[CheckView]``
``readiness``       ``{}``                                      ``{"ready", "reasons", "details"}``
``metrics``         ``{}``                                      ``PortMetrics``
``history``         ``{"aid", "kind", "outcome", "since", ...}``  ``CheckPage``
``record``          ``{"check_id"}``                            stored check or null
``trace``           ``{"check_id"}``                            the stored trace blob
``latest``          ``{"aid", "kind"}``                         stored check or null
``latest_offset``   ``{"aid"}``                                 stored check or null
``store_actuators`` ``{}``                                      ``[aid]``
``count_by_outcome````{}``                                      ``{outcome: n}``
``calibrations``    ``{"aid"}``                                 ``[CalibrationRecord]``
``calibrate``       ``{"aid", "check_ids", ...}``               ``CalibrationRecord``
``revert``          ``{"aid"}``                                 ``CalibrationRecord``
``schedule``        ``{}``                                      ``[PlannedCheck]`` or null
==================  ==========================================  =====================
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Callable
from dataclasses import asdict
from typing import Any

import zenoh

from ..core.errors import CheckRefused, StandstillError, UnknownCheck
from ..port import actuator_view_to_json, check_view_to_json
from ..protocol.codec import encode
from .local_port import LocalPort
from .node import ZenohNode
from .ownership import Ownership

__all__ = ["EngineApi"]

log = logging.getLogger(__name__)

_JSON = zenoh.Encoding.APPLICATION_JSON
_BLOB = zenoh.Encoding.APPLICATION_OCTET_STREAM
MAX_PAYLOAD = 64 * 1024


class EngineApi:
    """Answers the API operations of one service through its :class:`LocalPort`."""

    def __init__(
        self, port: LocalPort, node: ZenohNode, ownership: Ownership | None = None
    ) -> None:
        self.port = port
        self.node = node
        self.ownership = ownership
        self.ops: dict[str, Callable[[dict[str, Any]], Any]] = {
            "ownership": self._ownership,
            "actuators": self._actuators,
            "actuator": self._actuator,
            "start": self._start,
            "check": self._check,
            "queue": lambda a: [check_view_to_json(v) for v in port.queue()],
            "readiness": lambda a: asdict(port.readiness()),
            "metrics": self._metrics,
            "history": self._history,
            "record": lambda a: self._stored(self._store().get(_str(a, "check_id"))),
            "latest": lambda a: self._stored(
                self._store().latest(_str(a, "aid"), _opt_str(a, "kind"))
            ),
            "latest_offset": lambda a: self._stored(self._store().latest_offset(_str(a, "aid"))),
            "store_actuators": lambda a: self._store().actuators(),
            "count_by_outcome": lambda a: self._store().count_by_outcome(),
            "calibrations": lambda a: [asdict(r) for r in port.calibrations(_str(a, "aid"))],
            "calibrate": self._calibrate,
            "revert": lambda a: asdict(port.revert_calibration(_str(a, "aid"))),
            "schedule": self._schedule,
        }

    def install(self) -> None:
        """Register the handlers on the node (before it starts)."""
        for op in self.ops:
            self.node.api_handlers[op] = self._handler(op)
        self.node.api_handlers["trace"] = self._trace

    # ------------------------------------------------------------- plumbing
    def _handler(self, op: str) -> Callable[[zenoh.Query], None]:
        fn = self.ops[op]

        key = self.node.dkeys.api(self.node.instance, op)
        me = self.node.instance

        def handle(q: zenoh.Query) -> None:
            try:
                args = _args(q)
                body = fn(args)
            except CheckRefused as exc:
                self.node.reply_err(q, {**exc.to_json(), "instance": me})
                return
            except UnknownCheck as exc:
                self.node.reply_err(
                    q, {"error": "unknown_check", "reason": str(exc), "instance": me}
                )
                return
            except (ValueError, TypeError, KeyError) as exc:
                self.node.reply_err(
                    q, {"error": "bad_request", "reason": str(exc)[:300], "instance": me}
                )
                return
            except StandstillError as exc:
                self.node.reply_err(
                    q, {"error": "refused", "reason": str(exc)[:300], "instance": me}
                )
                return
            except (RecursionError, ArithmeticError) as exc:  # nested too deep, inf → int
                self.node.reply_err(
                    q, {"error": "bad_request", "reason": type(exc).__name__, "instance": me}
                )
                return
            except Exception:  # every get is answered; the defect is logged once
                log.exception("API operation %s failed", op)
                self.node.reply_err(
                    q, {"error": "internal", "reason": "the operation failed", "instance": me}
                )
                return
            q.reply(key, encode({"ok": body}), encoding=_JSON)

        return handle

    def _store(self) -> Any:
        store = self.port.history
        if store is None:
            raise CheckRefused("the check history is not open", code="store_unavailable")
        return store

    @staticmethod
    def _stored(rec: Any) -> Any:
        return asdict(rec) if rec is not None else None

    # ----------------------------------------------------------------- ops
    def _answers(self, aid: str) -> bool:
        return self.ownership is None or self.ownership.answers(aid)

    def _actuators(self, a: dict[str, Any]) -> Any:
        owned = a.get("owned") is True
        return [
            actuator_view_to_json(v)
            for v in self.port.list_actuators()
            if not owned or self._answers(v.aid)
        ]

    def _actuator(self, a: dict[str, Any]) -> Any:
        aid = _str(a, "aid")
        if a.get("owned") is True and not self._answers(aid):
            return None
        return actuator_view_to_json(self.port.get_actuator(aid), True)

    def _start(self, a: dict[str, Any]) -> Any:
        aid, kind = _str(a, "aid"), _str(a, "kind")
        cid_in = a.get("check_id")
        if cid_in is not None:
            cid_in = _str(a, "check_id")
        self.node.refetch_if_needed(aid)
        source = "handover" if a.get("adopt") is True else "rest"
        cid = self.port.svc.start_check(aid, kind, source=source, check_id=cid_in)
        view = self.port.get_check(cid)
        return check_view_to_json(view) if view is not None else None

    def _ownership(self, a: dict[str, Any]) -> Any:
        if self.ownership is None:
            return {"instance": self.node.instance, "serve": list(self.node.serve), "pin": [],
                    "leases": [], "checks": [], "members": [self.node.instance]}
        return self.ownership.describe()

    def _check(self, a: dict[str, Any]) -> Any:
        v = self.port.get_check(_str(a, "check_id"))
        return check_view_to_json(v) if v is not None else None

    def _metrics(self, a: dict[str, Any]) -> Any:
        m = self.port.metrics()
        d = asdict(m)
        d["finished"] = [[k[0], k[1], n] for k, n in m.finished.items()]
        return d

    def _history(self, a: dict[str, Any]) -> Any:
        page = self._store().history(
            _opt_str(a, "aid"),
            kind=_opt_str(a, "kind"),
            outcome=_opt_str(a, "outcome"),
            since=_opt_float(a.get("since")),
            until=_opt_float(a.get("until")),
            limit=_int(a, "limit", 50, 1, 2**31),
            offset=_int(a, "offset", 0, 0, 2**62),
        )
        return {
            "items": [asdict(r) for r in page.items],
            "total": page.total,
            "limit": page.limit,
            "offset": page.offset,
        }

    def _calibrate(self, a: dict[str, Any]) -> Any:
        ids = a.get("check_ids")
        if not isinstance(ids, list) or not all(isinstance(i, str) for i in ids):
            raise ValueError("check_ids must be a list of strings")
        fdv = a.get("fit_dead_volume")
        rec = self.port.fit_calibration(
            _str(a, "aid"),
            ids,
            _opt_float(a.get("reference_m")),
            fdv if isinstance(fdv, bool) else None,
        )
        return asdict(rec)

    def _schedule(self, a: dict[str, Any]) -> Any:
        plan = self.port.schedule_plan()
        return [asdict(p) for p in plan] if plan is not None else None

    def _trace(self, q: zenoh.Query) -> None:
        try:
            cid = _str(_args(q), "check_id")
            store = self._store()
            blob = store.trace_blob(cid)
        except CheckRefused as exc:
            self.node.reply_err(q, exc.to_json())
            return
        except (ValueError, TypeError, ArithmeticError) as exc:
            self.node.reply_err(q, {"error": "bad_request", "reason": str(exc)[:300]})
            return
        if blob is None:
            self.node.reply_err(q, {"error": "no_trace", "reason": f"no stored trace of {cid}",
                                    "instance": self.node.instance})
            return
        q.reply(self.node.dkeys.api(self.node.instance, "trace"), blob, encoding=_BLOB)


def _args(q: zenoh.Query) -> dict[str, Any]:
    p = q.payload
    if p is None:
        return {}
    raw = p.to_bytes()
    if not raw:
        return {}
    if len(raw) > MAX_PAYLOAD:
        raise ValueError(f"payload of {len(raw)} bytes is too large")
    try:
        obj = json.loads(raw)
    except RecursionError:
        raise ValueError("the payload is nested too deep") from None
    if not isinstance(obj, dict):
        raise ValueError("the payload must be a JSON object")
    return obj


def _str(a: dict[str, Any], key: str) -> str:
    v = a.get(key)
    if not isinstance(v, str) or not v or len(v) > 256:
        raise ValueError(f"{key!r} must be a non-empty string")
    return v


def _opt_str(a: dict[str, Any], key: str) -> str | None:
    v = a.get(key)
    if v is None:
        return None
    return _str(a, key)


def _int(a: dict[str, Any], key: str, default: int, lo: int, hi: int) -> int:
    v = a.get(key, default)
    if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
        raise ValueError(f"{key!r} must be an integer in [{lo}, {hi}]")
    return v


def _opt_float(v: Any) -> float | None:
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ValueError("expected a number")
    f = float(v)
    if not math.isfinite(f):
        raise ValueError("expected a finite number")
    return f
