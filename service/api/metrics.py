"""Prometheus text exposition (format 0.0.4), written by hand.

Metrics:

* ``standstill_checks_total{kind,outcome}`` counter — checks finished since start;
* ``standstill_checks_stored{outcome}`` gauge — rows in the history database;
* ``standstill_active_checks`` gauge — checks in the real-time loop;
* ``standstill_queued_checks`` gauge — checks waiting for room;
* ``standstill_actuators_present`` gauge — adapters with a liveliness token;
* ``standstill_dropped_payloads_total{key,reason}`` counter — PROTOCOL.md drops;
* ``standstill_loop_utilisation`` gauge — busy fraction of the real-time loop;
* ``standstill_loop_cost_seconds_per_sample`` gauge — loop time per pressure sample;
* ``standstill_loop_lateness_p99_seconds`` gauge — sample lateness against the plant clock;
* ``standstill_checks_unrecorded_total`` counter — results the store missed;
* ``standstill_http_requests_total{method,route,status}`` counter.
"""

from __future__ import annotations

import math
import threading
from collections import Counter
from collections.abc import Iterable, Mapping

from ..port import PortMetrics

__all__ = ["CONTENT_TYPE", "METHODS", "STATUSES", "HttpCounter", "render_metrics"]

CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"


def _esc(value: str) -> str:
    return value.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n")


def _labels(labels: Mapping[str, str]) -> str:
    if not labels:
        return ""
    return "{" + ",".join(f'{k}="{_esc(v)}"' for k, v in labels.items()) + "}"


def _num(v: float) -> str:
    if math.isinf(v):
        return "+Inf" if v > 0 else "-Inf"
    if math.isnan(v):
        return "NaN"
    return repr(float(v)) if not float(v).is_integer() else str(int(v))


class _Writer:
    def __init__(self) -> None:
        self.lines: list[str] = []

    def family(self, name: str, kind: str, help_text: str) -> None:
        self.lines.append(f"# HELP {name} {help_text}")
        self.lines.append(f"# TYPE {name} {kind}")

    def sample(self, name: str, value: float, labels: Mapping[str, str] | None = None) -> None:
        self.lines.append(f"{name}{_labels(labels or {})} {_num(value)}")

    def text(self) -> str:
        return "\n".join(self.lines) + "\n"


METHODS = frozenset({"GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS"})
"""Methods counted under their own name; any other is ``other``."""
STATUSES = frozenset(
    {200, 201, 202, 204, 304, 400, 401, 403, 404, 405, 406, 409, 413, 415, 422, 429, 500, 503}
)
"""Statuses counted under their own code; any other under its class (``5xx``)."""


class HttpCounter:
    """Thread-safe count of HTTP requests by (method, route template, status).

    Every label has a fixed set of values: a method outside :data:`METHODS` is
    ``other``, a status outside :data:`STATUSES` its class, and the route is a template
    of the app's own (or ``unmatched``), so no request can add a series of its own.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._counts: Counter[tuple[str, str, str]] = Counter()

    def add(self, method: str, route: str, status: int) -> None:
        """Count one request; ``route`` must be a template (or ``unmatched``)."""
        m = method if method in METHODS else "other"
        s = str(status) if status in STATUSES else f"{status // 100}xx"
        with self._lock:
            self._counts[(m, route, s)] += 1

    def items(self) -> list[tuple[tuple[str, str, str], int]]:
        """((method, route, status), count), sorted."""
        with self._lock:
            return sorted(self._counts.items())


def render_metrics(
    service: PortMetrics,
    stored: Mapping[str, int],
    http: Iterable[tuple[tuple[str, str, str], int]],
) -> str:
    """The whole exposition text."""
    w = _Writer()
    w.family("standstill_checks_total", "counter", "Checks finished since start.")
    for (kind, outcome), n in sorted(service.finished.items()):
        w.sample("standstill_checks_total", n, {"kind": kind, "outcome": outcome})
    w.family("standstill_checks_stored", "gauge", "Checks in the history database.")
    for outcome, n in sorted(stored.items()):
        w.sample("standstill_checks_stored", n, {"outcome": outcome})
    w.family("standstill_active_checks", "gauge", "Checks in the real-time loop.")
    w.sample("standstill_active_checks", service.active_checks)
    w.family("standstill_queued_checks", "gauge", "Checks waiting for room in the loop.")
    w.sample("standstill_queued_checks", service.queued_checks)
    w.family("standstill_actuators_present", "gauge", "Actuators whose adapter is present.")
    w.sample("standstill_actuators_present", service.actuators_present)
    w.family(
        "standstill_dropped_payloads_total", "counter", "Payloads received and dropped, by reason."
    )
    for key_reason, n in sorted(service.dropped_payloads.items()):
        key, _, reason = key_reason.partition("|")
        w.sample("standstill_dropped_payloads_total", n, {"key": key, "reason": reason})
    for name, value, text in (
        ("standstill_loop_utilisation", service.loop_utilisation, "Busy fraction of the loop."),
        (
            "standstill_loop_cost_seconds_per_sample",
            service.loop_cost_s_per_sample,
            "Loop time per pressure sample.",
        ),
        (
            "standstill_loop_lateness_p99_seconds",
            service.loop_lateness_p99_s,
            "99th percentile of sample lateness against the plant clock.",
        ),
    ):
        if value is not None:
            w.family(name, "gauge", text)
            w.sample(name, value)
    w.family(
        "standstill_checks_unrecorded_total", "counter", "Check events the store did not record."
    )
    w.sample("standstill_checks_unrecorded_total", service.unrecorded)
    w.family("standstill_http_requests_total", "counter", "HTTP requests served.")
    for (method, route, status), n in http:
        w.sample(
            "standstill_http_requests_total",
            n,
            {"method": method, "route": route, "status": status},
        )
    return w.text()
