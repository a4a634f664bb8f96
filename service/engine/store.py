"""Check history on SQLite: every check, its result and a downsampled trace.

One :class:`CheckStore` per process. It serialises every statement behind a
lock (SQLite allows one writer at a time anyway), commits each write on its own
(``synchronous=FULL`` in WAL mode), so a crash loses nothing that a method call
had returned from. A check is recorded when it starts (state ``running``) and
updated when it ends. Each row names the instance that ran the check, so several
instances may share one file: on open, a check still marked running *by this
instance* (or by a release that did not record instances) cannot be running
any more and is closed as ``aborted`` with :data:`STOPPED_REASON`; the live
checks of other instances are left alone.

Schema (``PRAGMA user_version`` = :data:`SCHEMA_VERSION`)::

    checks(check_id PK, aid, kind, state, outcome, reason, started_at, started_ts,
           ended_at, ended_ts, offset_m, result_json, trace_z, trace_points,
           trace_source_points, record_version, instance)
    calibrations(id PK, aid, kind, version, created_at, created_ts,
                 source_check_id, data_json, record_version)   UNIQUE(aid, kind, version)

``record_version`` is the version of the row's payload format (the result
object, the trace encoding, a calibration's data), so that a later release can
read old rows. Times are UTC ISO 8601 text for people and Unix seconds
(``*_ts``) for range queries.
"""

from __future__ import annotations

import json
import math
import sqlite3
import threading
import time
import zlib
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Literal

import numpy as np

__all__ = [
    "SCHEMA_VERSION",
    "RECORD_VERSION",
    "STOPPED_REASON",
    "QUEUED_STOPPED_REASON",
    "CheckRecord",
    "CheckPage",
    "CalibrationRecord",
    "Retention",
    "CheckStore",
    "StoreError",
    "downsample_trace",
    "trace_table",
    "encode_trace",
    "decode_trace",
    "iso_utc",
    "parse_iso",
]

SCHEMA_VERSION = 2
"""``PRAGMA user_version`` of a database this module created (2: ``checks.instance``;
a version-1 file is migrated on open)."""
RECORD_VERSION = 1
"""Version of the payload format written into ``record_version``."""
STOPPED_REASON = "service stopped while the check was running"
QUEUED_STOPPED_REASON = "service stopped before the check started (it was queued)"

CheckState = Literal["running", "finished"]


class StoreError(RuntimeError):
    """The database cannot be used: wrong schema version, closed store, duplicate id."""


def iso_utc(ts: float) -> str:
    """Unix seconds → UTC ISO 8601 with millisecond precision and a ``Z``."""
    dt = datetime.fromtimestamp(ts, tz=UTC)
    return dt.isoformat(timespec="milliseconds").replace("+00:00", "Z")


def parse_iso(text: str) -> float:
    """ISO 8601 (``Z`` or an offset; naive means UTC) → Unix seconds."""
    dt = datetime.fromisoformat(text.replace("Z", "+00:00"))
    if dt.tzinfo is None:
        dt = dt.replace(tzinfo=UTC)
    return dt.timestamp()


# --------------------------------------------------------------------- traces
def trace_table(trace: Mapping[str, Sequence[float]]) -> dict[str, Sequence[float]]:
    """The columns of a trace that form a table with ``t``.

    A trace's columns should all have one value per sample; a column of another
    length (one a producer left empty, say) cannot share the time base and is
    left out. Without a ``t`` column, the longest length is the reference.
    """
    if not trace:
        return {}
    n = len(trace["t"]) if "t" in trace else max(len(v) for v in trace.values())
    return {k: v for k, v in trace.items() if len(v) == n}


def downsample_trace(
    trace: Mapping[str, Sequence[float]], max_points: int = 2000
) -> dict[str, list[float]]:
    """At most ``max_points`` rows of a trace, keeping every field's extrema.

    The trace is a table: equal-length columns, one row per pressure sample,
    ``t`` among them. Rows are kept whole so that every column still shares one
    time base (plots and CSV need it). The rows are cut into buckets; in each
    bucket, the first and last row and the rows holding each column's minimum
    and maximum are kept. The number of buckets is the largest for which the
    kept rows fit in ``max_points``, so each column's envelope is exact at that
    bucket resolution and its global minimum and maximum always survive.
    Non-finite values are ignored when looking for extrema. Columns of a
    different length from the longest are cut to the shortest common length.
    """
    names, rows, _ = _downsampled(trace, max_points)
    return {k: rows[i].tolist() for i, k in enumerate(names)}


def _downsampled(
    trace: Mapping[str, Sequence[float]], max_points: int
) -> tuple[list[str], np.ndarray, int]:
    """:func:`downsample_trace` as the column names, a (columns × rows) array and the
    rows it was taken from."""
    if max_points < 2:
        raise ValueError("max_points must be at least 2")
    table = trace_table(trace)
    names = list(table)
    if not names:
        return [], np.zeros((0, 0)), 0
    data = np.array([np.asarray(table[k], dtype=np.float64) for k in names])
    n = data.shape[1]
    if n <= max_points:
        return names, data, n
    # every column at once, padded once (a bucketing pads by less than a bucket, at most
    # n): each step of the search reads views of these
    finite = np.isfinite(data)
    lo_all = np.full((len(names), 2 * n), np.inf)
    hi_all = np.full((len(names), 2 * n), -np.inf)
    lo_all[:, :n] = np.where(finite, data, np.inf)
    hi_all[:, :n] = np.where(finite, data, -np.inf)

    def rows_for(buckets: int) -> np.ndarray:
        size = math.ceil(n / buckets)
        buckets = math.ceil(n / size)
        starts = np.arange(buckets) * size
        shape = (len(names), buckets, size)
        width = buckets * size
        keep = [
            starts,
            np.minimum(starts + size - 1, n - 1),
            (starts + np.argmin(lo_all[:, :width].reshape(shape), axis=2)).ravel(),
            (starts + np.argmax(hi_all[:, :width].reshape(shape), axis=2)).ravel(),
        ]
        mask = np.zeros(n, dtype=bool)
        for k in keep:
            mask[k[k < n]] = True
        return np.flatnonzero(mask)

    lo_b, hi_b = 1, max_points // 2
    best = rows_for(1)
    while lo_b <= hi_b:
        mid = (lo_b + hi_b) // 2
        idx = rows_for(mid)
        if idx.size <= max_points:
            best, lo_b = idx, mid + 1
        else:
            hi_b = mid - 1
    return names, data[:, best], n


_TRACE_MAGIC = b"SSTR"
"""The first bytes of a binary trace (:func:`encode_trace`); older rows hold JSON."""


def encode_trace(trace: Mapping[str, Sequence[float]]) -> bytes:
    """A trace table as kept in the history and sent between instances.

    zlib (level 1) of ``SSTR``, a little-endian ``uint32`` header length, the header
    (JSON: ``{"fields": [...], "rows": n}``) and each field's ``n`` float64 values,
    little-endian, one field after another. NaN and infinities stay what they are.

    Binary, not JSON: a check's 2,000-row trace took 43 ms of CPU as JSON (the float
    reprs under the GIL, then zlib level 6), and the real-time loop lost its share of
    the interpreter while a finished check's trace was stored beside the running ones
    (``docs/performance.md``); this takes ≈ 5 ms, most of it in zlib, which frees the
    GIL. Decoding it is 40× faster too. Columns of unequal length are refused.
    """
    names = list(trace)
    cols = [np.asarray(trace[k], dtype="<f8") for k in names]
    rows = len(cols[0]) if cols else 0
    if any(c.ndim != 1 or len(c) != rows for c in cols):
        raise ValueError("a trace's columns must be equal-length sequences of numbers")
    head = json.dumps({"fields": names, "rows": rows}, separators=(",", ":")).encode()
    body = b"".join(c.tobytes() for c in cols)
    return zlib.compress(_TRACE_MAGIC + len(head).to_bytes(4, "little") + head + body, 1)


def decode_trace(blob: bytes) -> dict[str, list[float]]:
    """The inverse of :func:`encode_trace`; also reads the JSON traces of older rows
    (``null`` comes back as NaN)."""
    try:
        raw = zlib.decompress(blob)
        if raw[:4] != _TRACE_MAGIC:
            old: dict[str, list[float | None]] = json.loads(raw)
            return {k: [math.nan if x is None else float(x) for x in v] for k, v in old.items()}
        n = int.from_bytes(raw[4:8], "little")
        head = json.loads(raw[8 : 8 + n])
        names, rows = [str(k) for k in head["fields"]], int(head["rows"])
        data = np.frombuffer(raw, dtype="<f8", offset=8 + n)
    except (zlib.error, ValueError, KeyError, TypeError, AttributeError) as exc:
        raise ValueError(f"not a stored trace ({type(exc).__name__}: {exc})") from exc
    if rows < 0 or data.size != len(names) * rows:
        raise ValueError(f"not a stored trace: {data.size} values for {len(names)} × {rows}")
    table = data.reshape(len(names), rows)
    return {k: table[i].tolist() for i, k in enumerate(names)}


# -------------------------------------------------------------------- records
@dataclass(frozen=True)
class CheckRecord:
    """One row of the check history."""

    check_id: str
    aid: str
    kind: str
    state: CheckState
    outcome: str | None
    reason: str
    started_at: str
    ended_at: str | None
    offset_m: float | None
    result: dict[str, Any] | None
    """The PROTOCOL.md result object, once the check has ended."""
    trace_points: int
    trace_source_points: int
    record_version: int
    instance: str | None = None
    """The service instance that ran the check (None: recorded before instances were)."""


@dataclass(frozen=True)
class CheckPage:
    """A page of :class:`CheckRecord`, newest first."""

    items: list[CheckRecord]
    total: int
    limit: int
    offset: int

    @property
    def next_offset(self) -> int | None:
        nxt = self.offset + len(self.items)
        return nxt if nxt < self.total else None


@dataclass(frozen=True)
class CalibrationRecord:
    """A versioned calibration of one actuator (valve table, offset, ...)."""

    aid: str
    kind: str
    version: int
    created_at: str
    source_check_id: str | None
    data: dict[str, Any]
    record_version: int


@dataclass(frozen=True)
class Retention:
    """How much history to keep; ``None`` disables a limit."""

    max_age_s: float | None = 365 * 86400.0
    max_rows_per_actuator: int | None = 10_000

    def __post_init__(self) -> None:
        if self.max_age_s is not None and self.max_age_s <= 0:
            raise ValueError("max_age_s must be positive or None")
        if self.max_rows_per_actuator is not None and self.max_rows_per_actuator < 1:
            raise ValueError("max_rows_per_actuator must be at least 1 or None")


_SCHEMA = """
CREATE TABLE IF NOT EXISTS checks (
    check_id TEXT PRIMARY KEY,
    aid TEXT NOT NULL,
    kind TEXT NOT NULL,
    state TEXT NOT NULL CHECK (state IN ('running', 'finished')),
    outcome TEXT CHECK (outcome IS NULL OR outcome IN ('ok', 'fault', 'aborted')),
    reason TEXT NOT NULL DEFAULT '',
    started_at TEXT NOT NULL,
    started_ts REAL NOT NULL,
    ended_at TEXT,
    ended_ts REAL,
    offset_m REAL,
    result_json TEXT,
    trace_z BLOB,
    trace_points INTEGER NOT NULL DEFAULT 0,
    trace_source_points INTEGER NOT NULL DEFAULT 0,
    record_version INTEGER NOT NULL,
    instance TEXT
);
CREATE INDEX IF NOT EXISTS checks_aid_started ON checks (aid, started_ts DESC);
CREATE INDEX IF NOT EXISTS checks_started ON checks (started_ts DESC);
CREATE INDEX IF NOT EXISTS checks_state ON checks (state);
CREATE TABLE IF NOT EXISTS queued_checks (
    check_id TEXT PRIMARY KEY,
    aid TEXT NOT NULL,
    kind TEXT NOT NULL,
    queued_at TEXT NOT NULL,
    queued_ts REAL NOT NULL,
    instance TEXT
);
CREATE TABLE IF NOT EXISTS calibrations (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    aid TEXT NOT NULL,
    kind TEXT NOT NULL,
    version INTEGER NOT NULL,
    created_at TEXT NOT NULL,
    created_ts REAL NOT NULL,
    source_check_id TEXT,
    data_json TEXT NOT NULL,
    record_version INTEGER NOT NULL,
    UNIQUE (aid, kind, version)
);
"""

_COLUMNS = (
    "check_id, aid, kind, state, outcome, reason, started_at, ended_at, offset_m, "
    "result_json, trace_points, trace_source_points, record_version, instance"
)


def _row_to_record(row: sqlite3.Row) -> CheckRecord:
    res = row["result_json"]
    return CheckRecord(
        check_id=row["check_id"],
        aid=row["aid"],
        kind=row["kind"],
        state=row["state"],
        outcome=row["outcome"],
        reason=row["reason"],
        started_at=row["started_at"],
        ended_at=row["ended_at"],
        offset_m=row["offset_m"],
        result=json.loads(res) if res is not None else None,
        trace_points=row["trace_points"],
        trace_source_points=row["trace_source_points"],
        record_version=row["record_version"],
        instance=row["instance"],
    )


def _json_safe(obj: Any) -> Any:
    """Non-finite floats → None, recursively (JSON has no NaN)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, Mapping):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    return obj


class CheckStore:
    """The check history and calibration records of one service instance.

    Parameters
    ----------
    path
        Database file (created with its directory), or ``":memory:"``.
    retention
        Applied after every finished check and by :meth:`prune`.
    trace_max_points
        Rows kept of each trace (:func:`downsample_trace`).
    clock
        Unix seconds, for ``started_at``/``ended_at`` defaults and retention.
    instance
        The service instance that opens it: on open, only its own checks (and those
        of no recorded instance) left running are closed as aborted. None closes
        every running check (one instance per file).
    """

    def __init__(
        self,
        path: str | Path,
        retention: Retention | None = None,
        trace_max_points: int = 2000,
        clock: Callable[[], float] = time.time,
        instance: str | None = None,
    ) -> None:
        self.path = str(path)
        self.instance = instance
        self.retention = retention or Retention()
        self.trace_max_points = trace_max_points
        self._clock = clock
        self._lock = threading.RLock()
        if self.path != ":memory:":
            Path(self.path).parent.mkdir(parents=True, exist_ok=True)
        self._db: sqlite3.Connection | None = sqlite3.connect(
            self.path, check_same_thread=False, isolation_level=None, timeout=10.0
        )
        self._db.row_factory = sqlite3.Row
        self._db.execute("PRAGMA foreign_keys = ON")
        if self.path != ":memory:":
            self._db.execute("PRAGMA journal_mode = WAL")
        self._db.execute("PRAGMA synchronous = FULL")
        self._migrate()
        self.recovered: list[str] = self._abort_running()
        """Ids of the checks found running on open and closed as aborted."""

    # ---------------------------------------------------------------- basics
    @property
    def _conn(self) -> sqlite3.Connection:
        if self._db is None:
            raise StoreError("the check store is closed")
        return self._db

    @contextmanager
    def _tx(self) -> Iterator[sqlite3.Connection]:
        with self._lock:
            db = self._conn
            db.execute("BEGIN IMMEDIATE")
            try:
                yield db
            except BaseException:
                db.execute("ROLLBACK")
                raise
            db.execute("COMMIT")

    def _migrate(self) -> None:
        with self._lock:
            version = self._conn.execute("PRAGMA user_version").fetchone()[0]
            if version > SCHEMA_VERSION:
                raise StoreError(
                    f"{self.path} has schema version {version}; this release reads "
                    f"{SCHEMA_VERSION} at most"
                )
            with self._tx() as db:
                cols = {r[1] for r in db.execute("PRAGMA table_info(checks)").fetchall()}
                if cols and "instance" not in cols:  # a version-1 file
                    db.execute("ALTER TABLE checks ADD COLUMN instance TEXT")
            self._conn.executescript(_SCHEMA)
            self._conn.execute("CREATE INDEX IF NOT EXISTS checks_instance ON checks (instance)")
            self._conn.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")

    def _abort_running(self) -> list[str]:
        now = self._clock()
        queued_ids: list[str] = []
        sql = "SELECT check_id, aid, kind, started_at FROM checks WHERE state = 'running'"
        args: tuple[Any, ...] = ()
        if self.instance is not None:
            sql += " AND (instance = ? OR instance IS NULL)"
            args = (self.instance,)
        qsql = "SELECT check_id, aid, kind, queued_at FROM queued_checks"
        if self.instance is not None:
            qsql += " WHERE instance = ? OR instance IS NULL"
        with self._tx() as db:
            # accepted checks that never started: closed, never lost (a check that ran
            # elsewhere after a hand-over has left this table)
            for q in db.execute(qsql, args).fetchall():
                known = db.execute(
                    "SELECT 1 FROM checks WHERE check_id = ?", (q["check_id"],)
                ).fetchone()
                if known is None:
                    body = {
                        "check_id": q["check_id"], "aid": q["aid"], "kind": q["kind"],
                        "outcome": "aborted", "reason": QUEUED_STOPPED_REASON,
                        "started_at": q["queued_at"], "ended_at": iso_utc(now),
                    }
                    db.execute(
                        "INSERT INTO checks (check_id, aid, kind, state, outcome, reason, "
                        "started_at, started_ts, ended_at, ended_ts, result_json, "
                        "record_version, instance) VALUES (?, ?, ?, 'finished', 'aborted', "
                        "?, ?, ?, ?, ?, ?, ?, ?)",
                        (q["check_id"], q["aid"], q["kind"], QUEUED_STOPPED_REASON,
                         q["queued_at"], parse_iso(q["queued_at"]), iso_utc(now), now,
                         json.dumps(body), RECORD_VERSION, self.instance),
                    )
                    queued_ids.append(q["check_id"])
                db.execute("DELETE FROM queued_checks WHERE check_id = ?", (q["check_id"],))
            rows = db.execute(sql, args).fetchall()
            for row in rows:
                result = {
                    "check_id": row["check_id"],
                    "aid": row["aid"],
                    "kind": row["kind"],
                    "outcome": "aborted",
                    "reason": STOPPED_REASON,
                    "started_at": row["started_at"],
                    "ended_at": iso_utc(now),
                }
                db.execute(
                    "UPDATE checks SET state = 'finished', outcome = 'aborted', reason = ?, "
                    "ended_at = ?, ended_ts = ?, result_json = ? WHERE check_id = ?",
                    (STOPPED_REASON, iso_utc(now), now, json.dumps(result), row["check_id"]),
                )
        return queued_ids + [r["check_id"] for r in rows]

    def close(self) -> None:
        """Close the connection (idempotent)."""
        with self._lock:
            if self._db is not None:
                self._db.close()
                self._db = None

    def __enter__(self) -> CheckStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---------------------------------------------------------------- writes
    def record_queued(
        self,
        check_id: str,
        aid: str,
        kind: str,
        queued_at: str,
        instance: str | None = None,
    ) -> None:
        """Record an accepted check that waits for room: if the process dies before it
        starts, the next open closes it as aborted (:data:`QUEUED_STOPPED_REASON`)
        instead of losing it. Idempotent; nothing for a check already recorded."""
        with self._tx() as db:
            if db.execute("SELECT 1 FROM checks WHERE check_id = ?", (check_id,)).fetchone():
                return
            db.execute(
                "INSERT OR IGNORE INTO queued_checks (check_id, aid, kind, queued_at, "
                "queued_ts, instance) VALUES (?, ?, ?, ?, ?, ?)",
                (check_id, aid, kind, queued_at, parse_iso(queued_at),
                 instance or self.instance),
            )

    def forget_queued(self, check_id: str) -> None:
        """A queued check left this store without running here (handed over)."""
        with self._tx() as db:
            db.execute("DELETE FROM queued_checks WHERE check_id = ?", (check_id,))

    def queued_ids(self) -> list[str]:
        """Accepted checks recorded as waiting (oldest first)."""
        with self._lock:
            return [r[0] for r in self._conn.execute(
                "SELECT check_id FROM queued_checks ORDER BY queued_ts, check_id")]

    def record_start(
        self,
        check_id: str,
        aid: str,
        kind: str,
        started_at: str | None = None,
        instance: str | None = None,
    ) -> None:
        """Record a check that has just started (state ``running``) on ``instance``
        (this store's own by default)."""
        ts = parse_iso(started_at) if started_at else self._clock()
        try:
            with self._tx() as db:
                db.execute("DELETE FROM queued_checks WHERE check_id = ?", (check_id,))
                db.execute(
                    "INSERT INTO checks (check_id, aid, kind, state, started_at, started_ts, "
                    "record_version, instance) VALUES (?, ?, ?, 'running', ?, ?, ?, ?)",
                    (check_id, aid, kind, iso_utc(ts), ts, RECORD_VERSION,
                     instance or self.instance),
                )
        except sqlite3.IntegrityError:
            raise StoreError(f"check {check_id!r} is already recorded") from None

    def record_result(
        self,
        result: Mapping[str, Any],
        trace: Mapping[str, Sequence[float]] | None = None,
    ) -> CheckRecord | None:
        """Record the end of a check with its PROTOCOL.md result object and its trace.

        A check that was never recorded as started is inserted whole (the
        service may have missed its start, or the caller records only ends).
        Retention is applied to the check's actuator afterwards; the stored
        record is returned, or None if retention removed it at once (a check
        older than ``max_age_s``).
        """
        check_id = str(result["check_id"])
        aid = str(result["aid"])
        kind = str(result["kind"])
        outcome = str(result["outcome"])
        now = self._clock()
        ended_ts = parse_iso(str(result["ended_at"])) if result.get("ended_at") else now
        if result.get("started_at"):
            started_ts = parse_iso(str(result["started_at"]))
        else:
            known = self.get(check_id)
            started_ts = parse_iso(known.started_at) if known is not None else ended_ts
        body = _json_safe(dict(result))
        body.setdefault("started_at", iso_utc(started_ts))
        body.setdefault("ended_at", iso_utc(ended_ts))
        blob: bytes | None = None
        points = source = 0
        names, rows, n = _downsampled(trace or {}, self.trace_max_points)
        if rows.size:
            source, points = n, rows.shape[1]
            blob = encode_trace(dict(zip(names, rows, strict=True)))
        offset = result.get("offset_m") if outcome == "ok" and kind == "homing" else None
        offset_f = float(offset) if isinstance(offset, (int, float)) else None
        ran_on = result.get("service")
        instance = str(ran_on) if isinstance(ran_on, str) and ran_on else self.instance
        with self._tx() as db:
            db.execute("DELETE FROM queued_checks WHERE check_id = ?", (check_id,))
            # one upsert: a check recorded at its start keeps its aid, kind and record version
            db.execute(
                "INSERT INTO checks (check_id, aid, kind, state, outcome, reason, "
                "started_at, started_ts, ended_at, ended_ts, offset_m, result_json, "
                "trace_z, trace_points, trace_source_points, record_version, instance) "
                "VALUES (?, ?, ?, 'finished', ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?) "
                "ON CONFLICT(check_id) DO UPDATE SET state = 'finished', "
                "outcome = excluded.outcome, reason = excluded.reason, "
                "started_at = excluded.started_at, started_ts = excluded.started_ts, "
                "ended_at = excluded.ended_at, ended_ts = excluded.ended_ts, "
                "offset_m = excluded.offset_m, result_json = excluded.result_json, "
                "trace_z = excluded.trace_z, trace_points = excluded.trace_points, "
                "trace_source_points = excluded.trace_source_points, "
                "instance = COALESCE(checks.instance, excluded.instance)",
                (
                    check_id,
                    aid,
                    kind,
                    outcome,
                    str(result.get("reason") or ""),
                    iso_utc(started_ts),
                    started_ts,
                    iso_utc(ended_ts),
                    ended_ts,
                    offset_f,
                    json.dumps(body),
                    blob,
                    points,
                    source,
                    RECORD_VERSION,
                    instance,
                ),
            )
        self.prune(aid)
        return self.get(check_id)

    def prune(self, aid: str | None = None) -> int:
        """Apply the retention policy (to one actuator, or all); return rows deleted.

        Running checks are never deleted.
        """
        ret = self.retention
        deleted = 0
        with self._tx() as db:
            if ret.max_age_s is not None:
                cutoff = self._clock() - ret.max_age_s
                sql = "DELETE FROM checks WHERE state = 'finished' AND started_ts < ?"
                args: tuple[Any, ...] = (cutoff,)
                if aid is not None:
                    sql += " AND aid = ?"
                    args += (aid,)
                deleted += db.execute(sql, args).rowcount
            if ret.max_rows_per_actuator is not None:
                aids = (
                    [aid]
                    if aid is not None
                    else [r[0] for r in db.execute("SELECT DISTINCT aid FROM checks")]
                )
                for a in aids:
                    deleted += db.execute(
                        "DELETE FROM checks WHERE state = 'finished' AND aid = ? AND check_id "
                        "NOT IN (SELECT check_id FROM checks WHERE aid = ? "
                        "ORDER BY started_ts DESC, rowid DESC LIMIT ?)",
                        (a, a, ret.max_rows_per_actuator),
                    ).rowcount
        return deleted

    # ----------------------------------------------------------------- reads
    def get(self, check_id: str) -> CheckRecord | None:
        """One check, or None."""
        with self._lock:
            row = self._conn.execute(
                f"SELECT {_COLUMNS} FROM checks WHERE check_id = ?", (check_id,)
            ).fetchone()
        return _row_to_record(row) if row is not None else None

    def trace(self, check_id: str) -> dict[str, list[float]] | None:
        """The stored (downsampled) trace of a check, or None if it has none."""
        blob = self.trace_blob(check_id)
        return decode_trace(blob) if blob is not None else None

    def trace_blob(self, check_id: str) -> bytes | None:
        """The stored trace as it is kept (:func:`encode_trace`), or None."""
        with self._lock:
            row = self._conn.execute(
                "SELECT trace_z FROM checks WHERE check_id = ?", (check_id,)
            ).fetchone()
        if row is None or row["trace_z"] is None:
            return None
        return bytes(row["trace_z"])

    def history(
        self,
        aid: str | None = None,
        *,
        kind: str | None = None,
        outcome: str | None = None,
        since: float | None = None,
        until: float | None = None,
        limit: int = 50,
        offset: int = 0,
    ) -> CheckPage:
        """Checks newest first, filtered; ``since``/``until`` bound ``started_at`` (Unix s).

        ``outcome="running"`` selects the checks that have not ended.
        """
        if limit < 1 or offset < 0:
            raise ValueError("limit must be >= 1 and offset >= 0")
        where: list[str] = []
        args: list[Any] = []
        if aid is not None:
            where.append("aid = ?")
            args.append(aid)
        if kind is not None:
            where.append("kind = ?")
            args.append(kind)
        if outcome == "running":
            where.append("state = 'running'")
        elif outcome is not None:
            where.append("outcome = ?")
            args.append(outcome)
        if since is not None:
            where.append("started_ts >= ?")
            args.append(since)
        if until is not None:
            where.append("started_ts < ?")
            args.append(until)
        clause = f" WHERE {' AND '.join(where)}" if where else ""
        with self._lock:
            total = self._conn.execute(f"SELECT COUNT(*) FROM checks{clause}", args).fetchone()[0]
            rows = self._conn.execute(
                f"SELECT {_COLUMNS} FROM checks{clause} "
                "ORDER BY started_ts DESC, rowid DESC LIMIT ? OFFSET ?",
                [*args, limit, offset],
            ).fetchall()
        return CheckPage([_row_to_record(r) for r in rows], total, limit, offset)

    def latest(self, aid: str, kind: str | None = None) -> CheckRecord | None:
        """The latest finished check of an actuator (of one kind if given)."""
        sql = f"SELECT {_COLUMNS} FROM checks WHERE aid = ? AND state = 'finished'"
        args: list[Any] = [aid]
        if kind is not None:
            sql += " AND kind = ?"
            args.append(kind)
        with self._lock:
            row = self._conn.execute(
                sql + " ORDER BY ended_ts DESC, rowid DESC LIMIT 1", args
            ).fetchone()
        return _row_to_record(row) if row is not None else None

    def latest_offset(self, aid: str) -> CheckRecord | None:
        """The latest successful homing of an actuator (its ``offset_m`` is set)."""
        with self._lock:
            row = self._conn.execute(
                f"SELECT {_COLUMNS} FROM checks WHERE aid = ? AND offset_m IS NOT NULL "
                "ORDER BY ended_ts DESC, rowid DESC LIMIT 1",
                (aid,),
            ).fetchone()
        return _row_to_record(row) if row is not None else None

    def last_run_times(self, aid: str) -> dict[str, float]:
        """Per kind, the end time (Unix s) of the actuator's latest finished check."""
        with self._lock:
            rows = self._conn.execute(
                "SELECT kind, MAX(ended_ts) AS ts FROM checks WHERE aid = ? AND "
                "state = 'finished' GROUP BY kind",
                (aid,),
            ).fetchall()
        return {r["kind"]: float(r["ts"]) for r in rows if r["ts"] is not None}

    def actuators(self) -> list[str]:
        """Every actuator id with at least one stored check, sorted."""
        with self._lock:
            rows = self._conn.execute("SELECT DISTINCT aid FROM checks ORDER BY aid").fetchall()
        return [r[0] for r in rows]

    def count_by_outcome(self) -> dict[str, int]:
        """Stored checks per outcome (``running`` for those not ended)."""
        with self._lock:
            rows = self._conn.execute(
                "SELECT COALESCE(outcome, 'running') AS o, COUNT(*) AS n FROM checks GROUP BY o"
            ).fetchall()
        return {r["o"]: int(r["n"]) for r in rows}

    # ---------------------------------------------------------- calibrations
    def add_calibration(
        self,
        aid: str,
        kind: str,
        data: Mapping[str, Any],
        source_check_id: str | None = None,
    ) -> CalibrationRecord:
        """Store a new version (previous + 1, from 1) of an actuator's calibration."""
        now = self._clock()
        with self._tx() as db:
            row = db.execute(
                "SELECT COALESCE(MAX(version), 0) FROM calibrations WHERE aid = ? AND kind = ?",
                (aid, kind),
            ).fetchone()
            version = int(row[0]) + 1
            db.execute(
                "INSERT INTO calibrations (aid, kind, version, created_at, created_ts, "
                "source_check_id, data_json, record_version) VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                (
                    aid,
                    kind,
                    version,
                    iso_utc(now),
                    now,
                    source_check_id,
                    json.dumps(_json_safe(dict(data))),
                    RECORD_VERSION,
                ),
            )
        return CalibrationRecord(
            aid, kind, version, iso_utc(now), source_check_id, dict(data), RECORD_VERSION
        )

    def calibrations(self, aid: str, kind: str) -> list[CalibrationRecord]:
        """Every version of an actuator's calibration, newest first."""
        with self._lock:
            rows = self._conn.execute(
                "SELECT aid, kind, version, created_at, source_check_id, data_json, "
                "record_version FROM calibrations WHERE aid = ? AND kind = ? "
                "ORDER BY version DESC",
                (aid, kind),
            ).fetchall()
        return [self._calibration_row(r) for r in rows]

    def latest_calibrations(self, kind: str) -> dict[str, CalibrationRecord]:
        """The newest version of every actuator's calibration of ``kind``."""
        with self._lock:
            aids = [
                r[0]
                for r in self._conn.execute(
                    "SELECT DISTINCT aid FROM calibrations WHERE kind = ?", (kind,)
                ).fetchall()
            ]
        out = {}
        for aid in aids:
            rec = self.calibration(aid, kind)
            if rec is not None:
                out[aid] = rec
        return out

    @staticmethod
    def _calibration_row(row: sqlite3.Row) -> CalibrationRecord:
        return CalibrationRecord(
            aid=row["aid"],
            kind=row["kind"],
            version=row["version"],
            created_at=row["created_at"],
            source_check_id=row["source_check_id"],
            data=json.loads(row["data_json"]),
            record_version=row["record_version"],
        )

    def calibration(
        self, aid: str, kind: str, version: int | None = None
    ) -> CalibrationRecord | None:
        """One version (the latest by default) of an actuator's calibration."""
        sql = (
            "SELECT aid, kind, version, created_at, source_check_id, data_json, record_version "
            "FROM calibrations WHERE aid = ? AND kind = ?"
        )
        args: list[Any] = [aid, kind]
        if version is not None:
            sql += " AND version = ?"
            args.append(version)
        with self._lock:
            row = self._conn.execute(sql + " ORDER BY version DESC LIMIT 1", args).fetchone()
        return None if row is None else self._calibration_row(row)
