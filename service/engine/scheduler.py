"""When to run which check on which actuator: pure logic, injectable clock.

The :class:`Scheduler` knows rules (:class:`ScheduleRule`), the actuators that
are present and what became of the checks it asked for. It never starts a
check itself: :meth:`Scheduler.due` hands out :class:`DueCheck` events, the
service tries them (a check runs only inside a standstill window the plant
grants), and reports back with :meth:`Scheduler.completed`. A check that could
not run (window refused, actuator busy, aborted) is retried with exponential
backoff, until the rule's next regular time takes over.

Rules select actuators with Zenoh-style key expressions (:func:`key_matches`):
a pattern with a ``/`` is matched against ``<plant prefix>/<aid>`` (``plant/**``,
``plant/press-*``), one without against the aid alone (``press-*``, ``**``).

Spreading: each (rule, actuator) pair gets a fixed phase in ``[0, jitter_s)``
from a seeded hash, so a hundred cylinders that appear together, or that were
all due while the service was down, do not all ask for a window at once, and
the same seed gives the same plan on every run. Retries get a seeded spread too.

Times are Unix seconds; cron specs are read in UTC.
"""

from __future__ import annotations

import hashlib
import math
import re
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from functools import cache, lru_cache
from typing import Literal

__all__ = [
    "key_matches",
    "CronSpec",
    "ScheduleRule",
    "Backoff",
    "DueCheck",
    "PlannedCheck",
    "CompletedAs",
    "Scheduler",
]

CheckKindName = Literal["homing", "self_check"]
_SENSOR_FOR = {"homing": "incremental", "self_check": "absolute"}
"""The position sensor each kind of check needs."""
CompletedAs = Literal["ok", "fault", "aborted", "busy", "absent"]
"""How a due check ended: ``ok``/``fault`` ran; the others did not and are retried."""


# ----------------------------------------------------------------- key exprs
@lru_cache(maxsize=256)
def _chunk_regex(chunk: str) -> re.Pattern[str]:
    # Within one chunk, ``$*`` (Zenoh) or ``*`` (glob) matches any substring.
    parts = re.split(r"\$?\*", chunk)
    return re.compile("".join([re.escape(parts[0]), *(".*" + re.escape(p) for p in parts[1:])]))


def key_matches(pattern: str, key: str) -> bool:
    """Zenoh-style key-expression match of ``key`` against ``pattern``.

    Chunks are separated by ``/``. A ``*`` chunk matches exactly one chunk, a
    ``**`` chunk zero or more, and inside a chunk ``*`` or ``$*`` matches any
    (possibly empty) substring of that chunk. Everything else matches itself.

    >>> key_matches("plant/**", "plant/press-7")
    True
    >>> key_matches("press-*", "press-7"), key_matches("*", "a/b")
    (True, False)
    """
    pat = tuple(pattern.split("/"))
    keys = tuple(key.split("/"))

    @cache
    def match(i: int, j: int) -> bool:
        if i == len(pat):
            return j == len(keys)
        if pat[i] == "**":
            return match(i + 1, j) or (j < len(keys) and match(i, j + 1))
        if j == len(keys):
            return False
        if pat[i] == "*":
            ok = keys[j] != ""
        else:
            ok = _chunk_regex(pat[i]).fullmatch(keys[j]) is not None
        return ok and match(i + 1, j + 1)

    return match(0, 0)


# ---------------------------------------------------------------------- cron
_MONTH_NAMES = "jan feb mar apr may jun jul aug sep oct nov dec".split()
_MONTHS = {m: i + 1 for i, m in enumerate(_MONTH_NAMES)}
_DAYS = {d: i for i, d in enumerate("sun mon tue wed thu fri sat".split())}
_MONTH_DAYS = (31, 29, 31, 30, 31, 30, 31, 31, 30, 31, 30, 31)


def _parse_field(text: str, lo: int, hi: int, names: Mapping[str, int]) -> frozenset[int]:
    def value(tok: str) -> int:
        tok = tok.lower()
        if tok in names:
            return names[tok]
        if not tok.isdigit():
            raise ValueError(f"bad cron value {tok!r}")
        v = int(tok)
        if not lo <= v <= hi:
            raise ValueError(f"cron value {v} outside {lo}-{hi}")
        return v

    out: set[int] = set()
    for part in text.split(","):
        if not part:
            raise ValueError(f"empty item in cron field {text!r}")
        rng, _, step_s = part.partition("/")
        step = 1
        if step_s:
            if not step_s.isdigit() or int(step_s) < 1:
                raise ValueError(f"bad cron step {step_s!r}")
            step = int(step_s)
        if rng == "*":
            a, b = lo, hi
        elif "-" in rng:
            a_s, b_s = rng.split("-", 1)
            a, b = value(a_s), value(b_s)
            if a > b:
                raise ValueError(f"cron range {rng!r} runs backwards")
        else:
            a = value(rng)
            b = hi if step_s else a
        out.update(range(a, b + 1, step))
    return frozenset(out)


@dataclass(frozen=True)
class CronSpec:
    """A five-field cron spec: ``minute hour day-of-month month day-of-week`` (UTC).

    Each field takes ``*``, numbers, ranges ``a-b``, steps ``*/n``, ``a-b/n`` or
    ``a/n``, and comma lists; months and weekdays also take three-letter English
    names; weekday 0 and 7 are Sunday. As in Vixie cron, when both the day of
    month and the day of week are restricted, a day matching either one matches.
    """

    text: str
    minutes: frozenset[int]
    hours: frozenset[int]
    days: frozenset[int]
    months: frozenset[int]
    weekdays: frozenset[int]
    days_any: bool
    weekdays_any: bool

    @classmethod
    def parse(cls, text: str) -> CronSpec:
        """Parse a spec, or raise ValueError saying what is wrong."""
        fields = text.split()
        if len(fields) != 5:
            raise ValueError(f"a cron spec has 5 fields, {text!r} has {len(fields)}")
        wd = _parse_field(fields[4], 0, 7, _DAYS)
        spec = cls(
            text=text,
            minutes=_parse_field(fields[0], 0, 59, {}),
            hours=_parse_field(fields[1], 0, 23, {}),
            days=_parse_field(fields[2], 1, 31, {}),
            months=_parse_field(fields[3], 1, 12, _MONTHS),
            weekdays=frozenset(0 if d == 7 else d for d in wd),
            days_any=fields[2] == "*",
            weekdays_any=fields[4] == "*",
        )
        if spec.weekdays_any and not any(min(spec.days) <= _MONTH_DAYS[m - 1] for m in spec.months):
            raise ValueError(f"cron spec {text!r} names no day that exists")
        return spec

    def _day_ok(self, dt: datetime) -> bool:
        dom = dt.day in self.days
        dow = (dt.weekday() + 1) % 7 in self.weekdays  # Python: Monday = 0; cron: Sunday = 0
        if self.days_any or self.weekdays_any:
            return dom and dow
        return dom or dow

    def next_after(self, ts: float) -> float:
        """The first matching minute strictly after ``ts`` (Unix seconds)."""
        dt = datetime.fromtimestamp(ts, tz=UTC).replace(second=0, microsecond=0)
        dt += timedelta(minutes=1)
        for _ in range(20_000):
            if dt.month not in self.months:
                dt = (dt.replace(day=1, hour=0, minute=0) + timedelta(days=32)).replace(day=1)
            elif not self._day_ok(dt):
                dt = dt.replace(hour=0, minute=0) + timedelta(days=1)
            elif dt.hour not in self.hours:
                dt = dt.replace(minute=0) + timedelta(hours=1)
            else:
                later = [m for m in self.minutes if m >= dt.minute]
                if later:
                    return dt.replace(minute=min(later)).timestamp()
                dt = dt.replace(minute=0) + timedelta(hours=1)
        raise ValueError(f"cron spec {self.text!r} does not match within decades")


# --------------------------------------------------------------------- rules
@dataclass(frozen=True)
class ScheduleRule:
    """Which check to run on which actuators, and when.

    At least one of ``every_s``, ``cron`` and ``on_appear``; ``every_s`` and
    ``cron`` exclude each other. ``on_appear`` runs the check once each time a
    matching actuator appears (a reappearing adapter may have lost its encoder
    zero). A ``homing`` rule applies only to actuators with an incremental position
    sensor, a ``self_check`` rule only to those with an absolute one (an actuator
    whose sensor is not known yet gets no plan until it is).
    """

    match: str = "**"
    kind: CheckKindName = "self_check"
    every_s: float | None = None
    cron: str | None = None
    on_appear: bool = False
    jitter_s: float = 300.0
    """Each actuator's fixed phase is drawn from ``[0, jitter_s)``."""
    name: str = ""

    def __post_init__(self) -> None:
        if self.kind not in ("homing", "self_check"):
            raise ValueError(f"kind must be 'homing' or 'self_check', got {self.kind!r}")
        if self.every_s is None and self.cron is None and not self.on_appear:
            raise ValueError("a rule needs every_s, cron or on_appear")
        if self.every_s is not None and self.cron is not None:
            raise ValueError("every_s and cron exclude each other")
        if self.every_s is not None and not (math.isfinite(self.every_s) and self.every_s > 0):
            raise ValueError("every_s must be positive")
        if not (math.isfinite(self.jitter_s) and self.jitter_s >= 0):
            raise ValueError("jitter_s must be >= 0")
        if not self.match:
            raise ValueError("match must not be empty")
        if self.cron is not None:
            CronSpec.parse(self.cron)
        if not self.name:
            what = (
                f"every {self.every_s:g} s"
                if self.every_s is not None
                else f"cron {self.cron}"
                if self.cron
                else "on appear"
            )
            object.__setattr__(self, "name", f"{self.kind} {what} on {self.match}")

    def applies_to(self, aid: str, sensor_kind: str | None, prefix: str = "plant") -> bool:
        """Does this rule select the actuator (and suit its sensor)?"""
        if sensor_kind != _SENSOR_FOR[self.kind]:
            return False
        key = f"{prefix}/{aid}" if "/" in self.match else aid
        return key_matches(self.match, key)


@dataclass(frozen=True)
class Backoff:
    """Retry delays: ``min(max_s, base_s · factor^(attempt−1)) · (1 + spread·u)``."""

    base_s: float = 60.0
    factor: float = 2.0
    max_s: float = 3600.0
    spread: float = 0.2
    """Seeded spread, a fraction of the delay, so retries do not bunch up."""
    max_attempts: int | None = None
    """An on-appear check gives up after this many failed tries (None: never)."""

    def __post_init__(self) -> None:
        if not (self.base_s > 0 and self.factor >= 1 and self.max_s >= self.base_s):
            raise ValueError("backoff needs base_s > 0, factor >= 1, max_s >= base_s")
        if not 0 <= self.spread <= 1:
            raise ValueError("spread must be within [0, 1]")

    def delay(self, attempt: int, unit: float) -> float:
        """Delay before retry number ``attempt`` (from 1); ``unit`` in [0, 1)."""
        d = min(self.max_s, self.base_s * self.factor ** max(attempt - 1, 0))
        return d * (1.0 + self.spread * unit)


@dataclass(frozen=True)
class DueCheck:
    """A check the service should try now."""

    aid: str
    kind: CheckKindName
    rule: str
    due_at: float
    attempt: int
    """0 for a regular run, n for the n-th retry."""
    cause: Literal["schedule", "appeared", "retry"]
    rule_index: int = 0
    """Position of the rule in the scheduler's list."""


@dataclass(frozen=True)
class PlannedCheck:
    """A slot of the plan, for display."""

    aid: str
    kind: CheckKindName
    rule: str
    at: float | None
    attempt: int
    in_flight: bool


@dataclass
class _Slot:
    aid: str
    rule_index: int
    rule: ScheduleRule
    phase_s: float
    next_at: float | None
    regular_at: float | None
    cause: Literal["schedule", "appeared", "retry"]
    attempt: int = 0
    in_flight: bool = False


def _unit(seed: int, *parts: object) -> float:
    """A deterministic number in [0, 1) from the seed and the parts."""
    h = hashlib.blake2b(repr((seed, *parts)).encode(), digest_size=8).digest()
    return int.from_bytes(h, "big") / 2.0**64


class Scheduler:
    """The plan of checks for the actuators present.

    Parameters
    ----------
    rules
        Applied in order; one actuator may match several.
    seed
        Seeds the phases and retry spreads (same seed, same plan).
    clock
        Unix seconds; tests pass a fake.
    backoff
        Retry policy for checks that could not run.
    max_in_flight
        At most this many due checks handed out and not yet completed (None: no cap).
    prefix
        Plant key prefix for patterns with a ``/``.
    """

    def __init__(
        self,
        rules: Sequence[ScheduleRule],
        *,
        seed: int = 0,
        clock: Callable[[], float] = time.time,
        backoff: Backoff | None = None,
        max_in_flight: int | None = None,
        prefix: str = "plant",
    ) -> None:
        self.rules = list(rules)
        self.seed = seed
        self.clock = clock
        self.backoff = backoff or Backoff()
        self.max_in_flight = max_in_flight
        self.prefix = prefix
        self._crons = [CronSpec.parse(r.cron) if r.cron else None for r in self.rules]
        self._slots: dict[str, list[_Slot]] = {}
        self._sensor: dict[str, str | None] = {}

    # ------------------------------------------------------------ presence
    def actuator_present(
        self,
        aid: str,
        sensor_kind: str | None,
        last_runs: Mapping[str, float] | None = None,
    ) -> None:
        """An actuator is (still) there. Idempotent while its sensor kind is unchanged.

        ``last_runs`` maps a check kind to the end time of the actuator's latest
        check of that kind (from the store), so that a restart does not rerun
        checks that are not due yet.
        """
        if aid in self._slots and self._sensor.get(aid) == sensor_kind:
            return
        now = self.clock()
        runs = last_runs or {}
        slots: list[_Slot] = []
        for i, rule in enumerate(self.rules):
            if not rule.applies_to(aid, sensor_kind, self.prefix):
                continue
            phase = rule.jitter_s * _unit(self.seed, "phase", i, aid)
            regular = self._regular_after(i, now, phase, runs.get(rule.kind))
            if rule.on_appear:
                slots.append(_Slot(aid, i, rule, phase, now + phase, regular, "appeared"))
            else:
                slots.append(_Slot(aid, i, rule, phase, regular, regular, "schedule"))
        self._slots[aid] = slots
        self._sensor[aid] = sensor_kind

    def actuator_absent(self, aid: str) -> None:
        """An actuator went away: forget its plan (it is rebuilt when it reappears)."""
        self._slots.pop(aid, None)
        self._sensor.pop(aid, None)

    def present(self) -> list[str]:
        """Actuators the scheduler currently plans for."""
        return sorted(self._slots)

    def sync(
        self,
        present: Iterable[tuple[str, str | None]],
        last_runs: Callable[[str], Mapping[str, float]] | None = None,
    ) -> None:
        """Make the set of present actuators exactly ``present`` ((aid, sensor kind) pairs)."""
        seen: dict[str, str | None] = dict(present)
        for aid in list(self._slots):
            if aid not in seen:
                self.actuator_absent(aid)
        for aid, kind in seen.items():
            if aid not in self._slots or self._sensor.get(aid) != kind:
                self.actuator_present(aid, kind, last_runs(aid) if last_runs else None)

    # ---------------------------------------------------------------- plan
    def _regular_after(
        self, i: int, now: float, phase: float, last_run: float | None
    ) -> float | None:
        rule = self.rules[i]
        cron = self._crons[i]
        if cron is not None:
            return cron.next_after(now - phase) + phase
        if rule.every_s is not None:
            if last_run is None:
                return now + phase
            return max(last_run + rule.every_s, now + phase)
        return None

    def _next_regular(self, slot: _Slot, now: float) -> float | None:
        rule = slot.rule
        cron = self._crons[slot.rule_index]
        if cron is not None:
            return cron.next_after(now - slot.phase_s) + slot.phase_s
        if rule.every_s is not None:
            base = slot.regular_at if slot.regular_at is not None else now
            if base > now:
                return base
            periods = math.floor((now - base) / rule.every_s) + 1
            return base + periods * rule.every_s
        return None

    def due(self) -> list[DueCheck]:
        """Checks to try now, oldest first; each is handed out once until completed.

        An actuator gets at most one check in flight at a time.
        """
        now = self.clock()
        busy = {aid for aid, slots in self._slots.items() if any(s.in_flight for s in slots)}
        in_flight = sum(1 for slots in self._slots.values() for s in slots if s.in_flight)
        ready = sorted(
            (
                s
                for slots in self._slots.values()
                for s in slots
                if not s.in_flight and s.next_at is not None and s.next_at <= now
            ),
            key=lambda s: (s.next_at, s.aid, s.rule_index),
        )
        out: list[DueCheck] = []
        for s in ready:
            if s.aid in busy:
                continue
            if self.max_in_flight is not None and in_flight >= self.max_in_flight:
                break
            assert s.next_at is not None
            s.in_flight = True
            busy.add(s.aid)
            in_flight += 1
            out.append(
                DueCheck(
                    s.aid, s.rule.kind, s.rule.name, s.next_at, s.attempt, s.cause, s.rule_index
                )
            )
        return out

    def completed(self, due: DueCheck, outcome: CompletedAs) -> None:
        """Report what became of a due check; plans its next run or its retry."""
        slot = self._find(due)
        if slot is None:  # the actuator went away meanwhile
            return
        now = self.clock()
        slot.in_flight = False
        if outcome in ("ok", "fault"):
            slot.attempt = 0
            nxt = self._next_regular(slot, now)
            slot.regular_at = nxt
            slot.next_at = nxt
            slot.cause = "schedule"
            return
        slot.attempt += 1
        retry_at = now + self.backoff.delay(
            slot.attempt, _unit(self.seed, "retry", slot.rule_index, slot.aid, slot.attempt)
        )
        regular = self._next_regular(slot, now)
        if regular is not None and regular <= retry_at:
            slot.attempt, slot.regular_at, slot.next_at = 0, regular, regular
            slot.cause = "schedule"
            return
        mx = self.backoff.max_attempts
        if mx is not None and slot.attempt >= mx:
            slot.attempt, slot.next_at, slot.cause = 0, regular, "schedule"
            return
        slot.next_at, slot.cause = retry_at, "retry"

    def _find(self, due: DueCheck) -> _Slot | None:
        for s in self._slots.get(due.aid, []):
            if s.rule_index == due.rule_index and s.in_flight:
                return s
        return None

    def next_wakeup(self) -> float | None:
        """The earliest time something becomes due (None: nothing planned)."""
        times = [
            s.next_at
            for slots in self._slots.values()
            for s in slots
            if not s.in_flight and s.next_at is not None
        ]
        return min(times) if times else None

    def plan(self) -> list[PlannedCheck]:
        """Every slot, soonest first (unplanned last)."""
        rows = [
            PlannedCheck(s.aid, s.rule.kind, s.rule.name, s.next_at, s.attempt, s.in_flight)
            for slots in self._slots.values()
            for s in slots
        ]
        return sorted(rows, key=lambda p: (p.at is None, p.at or 0.0, p.aid, p.rule))
